"""Benchmark: the retrieval stage of a nightly build at the exact-search limit (issue 30; not a test).

The retrieval stage (:func:`pipeline.mapping.retrieve.main`, exact index, default ``fast`` retrieval
settings) runs on a synthetic RUN of ``--images`` images (images.parquet, descriptors.parquet and
calibration.json written directly; planted descriptors as in bench_scale.py) for three builds in
one process:

1. **full**: no stored neighbour lists, every image searched against all;
2. **+5 %**: ``--grow`` of the images are new (withheld from the first build, spread over the routes
   and over the path order), the stored lists are updated;
3. **-2 %**: ``--shrink`` of the images are removed;

then a **fresh** search of the final images (the lists deleted) whose candidates.parquet must equal the
incremental one. Each build is timed (wall and CPU) with the stage's own counts (images searched
against all, against the new ones only, lists searched again) and the process's peak RSS.

    python benchmarks/bench_nightly_retrieval.py                  # 50,000 images -> reports/bench/nightly-retrieval.{md,json}
    python benchmarks/bench_nightly_retrieval.py --images 5000 --out /tmp/b
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.bench_localize import _machine
from benchmarks.bench_scale import _git, _rss_mib, planted_descriptors

ROOT = Path(__file__).resolve().parent.parent


def _write_run(run: Path, ids, paths, x, d_vpr: float) -> None:
    import numpy as np

    from pipeline.artifacts import RunLayout, write_json, write_table

    lay = RunLayout(run)
    run.mkdir(parents=True, exist_ok=True)
    order = np.argsort(np.asarray(paths))
    n = len(ids)
    write_table(
        lay.images,
        "images",
        {
            "image_id": ids[order],
            "path": np.asarray(paths)[order].tolist(),
            "sha256": [f"{int(i):064x}" for i in ids[order]],
            "width": [320] * n,
            "height": [240] * n,
            "status": ["ok"] * n,
            "reason": [None] * n,
            "duplicate_of": [None] * n,
        },
    )
    by_id = np.argsort(ids)
    write_table(
        lay.descriptors,
        "descriptors",
        {"image_id": ids[by_id].astype(np.int32), "descriptor": x[by_id]},
        config_hash="bench",
        extra={"encoder_fingerprint": "bench"},
    )
    write_json(lay.calibration, {"tau": 10.0, "d_vpr": d_vpr})


def _stage(cfg, run: Path) -> dict[str, Any]:
    from pipeline.artifacts import RunLayout, read_meta
    from pipeline.mapping import retrieve

    lay = RunLayout(run)
    t, c = time.perf_counter(), time.process_time()
    retrieve.main(cfg, lay)
    out = {"seconds": round(time.perf_counter() - t, 2), "cpu_s": round(time.process_time() - c, 2)}
    meta = read_meta(lay.candidates)
    out.update(candidates=meta["rows"], lists=meta["extra"]["search"].get("lists"), rss_mib=round(_rss_mib(), 1))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=50_000, help="images of the first build")
    ap.add_argument("--dim", type=int, default=256, help="descriptor dimension")
    ap.add_argument("--grow", type=float, default=0.05, help="fraction of images new on the second build")
    ap.add_argument("--shrink", type=float, default=0.02, help="fraction of images removed on the third build")
    ap.add_argument("--route", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--commit", default="", help="commit being measured (default: git HEAD)")
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench"))
    args = ap.parse_args(argv)

    import numpy as np
    import pandas as pd

    from pipeline.artifacts import RunLayout, read_table
    from pipeline.config import build_config

    t_all = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    n_new = round(args.images * args.grow)
    total = args.images + n_new
    x_all = planted_descriptors(total, args.dim, args.route, 0.9, 0.5, args.seed)
    ids_all = np.arange(total, dtype=np.int64)
    paths_all = np.array([f"{int(rng.integers(0, 10**9)):09d}-{i}.jpg" for i in ids_all])  # spread over path order
    new = np.zeros(total, bool)
    new[rng.choice(total, size=n_new, replace=False)] = True
    sample = rng.choice(total, size=min(1000, total), replace=False)
    d = np.linalg.norm(x_all[sample, None] - x_all[None, sample], axis=2)  # a sample only: 1000 x 1000
    d_vpr = float(np.median(np.sort(d, axis=1)[:, 4]))  # the 4th neighbour's median distance in the sample
    cfg = build_config("fast", {"retrieval": {"index": "flat", "exhaustive_below": 0}})
    res: dict[str, Any] = {
        "images": args.images,
        "dim": args.dim,
        "grow": args.grow,
        "shrink": args.shrink,
        "d_vpr": round(d_vpr, 4),
        "retrieval": {"max_per_image": cfg.retrieval.max_per_image, "min_per_image": cfg.retrieval.min_per_image},
        "builds": {},
    }
    with tempfile.TemporaryDirectory(prefix="nightly-retrieval-") as tmp:
        run = Path(tmp) / "run"
        keep = ~new
        _write_run(run, ids_all[keep], paths_all[keep], x_all[keep], d_vpr)
        res["builds"]["full"] = _stage(cfg, run)
        print("full", res["builds"]["full"], flush=True)
        _write_run(run, ids_all, paths_all, x_all, d_vpr)
        res["builds"]["grow"] = _stage(cfg, run)
        print("grow", res["builds"]["grow"], flush=True)
        keep = np.ones(total, bool)
        keep[rng.choice(total, size=round(total * args.shrink), replace=False)] = False
        _write_run(run, ids_all[keep], paths_all[keep], x_all[keep], d_vpr)
        res["builds"]["shrink"] = _stage(cfg, run)
        print("shrink", res["builds"]["shrink"], flush=True)
        fresh = Path(tmp) / "fresh"
        shutil.copytree(run, fresh)
        RunLayout(fresh).neighbours.unlink()
        RunLayout(fresh).candidates.unlink()
        res["builds"]["fresh"] = _stage(cfg, fresh)
        print("fresh", res["builds"]["fresh"], flush=True)
        a = read_table(RunLayout(run).candidates, "candidates").to_pandas()
        b = read_table(RunLayout(fresh).candidates, "candidates").to_pandas()
        res["identical_to_fresh"] = bool(a.equals(b))
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    full = res["builds"]["full"]["seconds"]
    res["grow_vs_full"] = round(res["builds"]["grow"]["seconds"] / full, 4)
    res["shrink_vs_full"] = round(res["builds"]["shrink"]["seconds"] / full, 4)
    res["wall_s"] = round(time.perf_counter() - t_all, 1)
    res["machine"] = _machine()
    res["commit"] = args.commit or _git("rev-parse", "--short", "HEAD")
    res["command"] = "python benchmarks/bench_nightly_retrieval.py " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "nightly-retrieval.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "nightly-retrieval.md").write_text(_markdown(res))
    print(_markdown(res))
    return 0


def _markdown(r: dict[str, Any]) -> str:
    rows = []
    names = {"full": "full (no lists)", "grow": f"+{r['grow']:.0%} new", "shrink": f"-{r['shrink']:.0%} removed"}
    names["fresh"] = "fresh search of the final images"
    for key, label in names.items():
        b = r["builds"][key]
        lists = b["lists"] or {}
        rows.append(
            f"| {label} | {lists.get('images', '')} | {b['seconds']} | {b['cpu_s']} | {lists.get('searched', '')} | "
            f"{lists.get('against_new', '')} | {lists.get('re_searched', '')} | {b['candidates']} | {b['rss_mib']} |"
        )
    m = r["machine"]
    return "\n".join(
        [
            "# Nightly retrieval at the exact-search limit",
            "",
            f"Command `{r['command']}`, commit {r['commit']}, machine {m}, wall time {r['wall_s']} s.",
            f"{r['images']:,} planted {r['dim']}-D descriptors (bench_scale.py's routes), exact index, "
            f"cap {r['retrieval']['max_per_image']} + {r['retrieval']['min_per_image']} nearest, "
            f"d_VPR {r['d_vpr']} (a sample's median 4th-neighbour distance).",
            "",
            "| build | images | wall s | CPU s | searched vs all | searched vs new only | lists searched again | "
            "candidates | peak RSS MiB |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
            *rows,
            "",
            f"+{r['grow']:.0%} night / full: **{r['grow_vs_full']:.1%}**; -{r['shrink']:.0%} night / full: "
            f"**{r['shrink_vs_full']:.1%}**. The incremental candidates.parquet equals the fresh search's: "
            f"{r['identical_to_fresh']}.",
            "",
        ]
    )


if __name__ == "__main__":
    raise SystemExit(main())
