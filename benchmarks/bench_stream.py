"""Peak memory of the COLMAP export, eager (before the streaming change) against streamed (issue 31, item 5).

    .venv/bin/python -m benchmarks.bench_stream [--images 2000 --keypoints 4000 --pairs-per-image 4]
        [--before adaf437] [--out reports/bench] [--work data/bench/stream]

A synthetic run: ``--images`` images of ``--keypoints`` keypoints each, the projections of random 3D
points seen by cameras on a line (so every pair has a well-posed two-view geometry), written with the
real feature store; every image verified against its next ``--pairs-per-image`` images, the matches
(300 inliers and 100 outliers per pair) written with verify's own chunk writer in chunks of 64 pairs;
``verified.parquet`` and ``edges.parquet`` beside them. No image files: export.exif_focal is off.

The export then runs in child processes on that same run, each in a fresh interpreter: the code of
``--before`` (``git archive`` of its ``pipeline/``), then this checkout twice (the first rebuilds the
verification cache's index from the chunks, as on a run written before the index existed; the second
finds it). Peak RSS is the child's ``ru_maxrss`` (``os.wait4``); a child that only imports what the
export imports gives the baseline, so "above imports" is the export's own memory. The databases are
compared table by table (every row, sorted), so "identical" means same contents.

Writes ``OUT/stream.json`` and ``OUT/stream.md`` (command, commit, machine, load average, wall time).
Memory numbers are also given as ratios to the eager export of the same invocation.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import shutil
import sqlite3
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.bench_mapping import machine_info  # noqa: E402

__all__ = ["main", "make_run"]

BEFORE = "adaf437"  # the last commit with the eager export (every keypoint and every pair's matches in memory)
CHUNK = 64  # pairs per verification chunk (cfg.verify.chunk_size's default)
OVERRIDES = {"export": {"exif_focal": False}, "verify": {"workers": 1}}

_EXPORT = """
import resource, sys, time
from pipeline.artifacts import RunLayout
from pipeline.config import build_config
from pipeline.mapping import export
t0 = time.perf_counter()
if sys.argv[2] == "export":
    export.main(build_config("sift", {overrides}), RunLayout(sys.argv[1]))
else:  # what the export imports on its way
    import cv2, pandas, pycolmap, pyarrow.parquet
    from pipeline.mapping import exif, matching, verify
    from pipeline.mapping.features import store
print("WALL", time.perf_counter() - t0)
print("MAXRSS_KIB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def make_run(root: Path, n: int, m: int, per_image: int, seed: int = 0) -> dict[str, Any]:
    """Write the synthetic run under ``root`` (see the module docstring); returns its sizes."""
    import hashlib

    import numpy as np

    from pipeline.artifacts import RunLayout, write_json, write_table
    from pipeline.config import build_config
    from pipeline.mapping.features.store import LocalFeatures
    from pipeline.mapping.matching import feature_store
    from pipeline.mapping.verify import verify_hash, write_chunk

    cfg = build_config("sift", OVERRIDES)
    rng = np.random.default_rng(seed)
    w, h, f = 1024, 768, 800.0
    step = max(1, m // (2 * per_image))  # image k sees world points k*step ... k*step + m - 1
    g = step * (n - 1) + m
    world = np.c_[rng.uniform(-12, 12, g), rng.uniform(-9, 9, g), rng.uniform(6, 20, g)]
    run = RunLayout(root / "run")
    run.root.mkdir(parents=True)
    write_json(run.run_json, {"images_root": str(root / "images")})
    store = feature_store(cfg, run.features_dir)
    shas = [hashlib.sha256(f"synthetic image {k}".encode()).hexdigest() for k in range(n)]

    def keypoints(k: int) -> np.ndarray:
        p = world[k * step : k * step + m] - np.array([0.01 * k * step, 0.0, 0.0])
        uv = f * p[:, :2] / p[:, 2:3] + np.array([w / 2, h / 2])
        return (uv + np.random.default_rng(k).normal(scale=0.3, size=uv.shape)).astype(np.float32)

    with store.batch():
        for k in range(n):
            d = rng.normal(size=(m, 8)).astype(np.float32)
            store.write(shas[k], LocalFeatures(keypoints(k), np.ones(m, np.float32), d, (w, h), (w, h), "sift"))
    vhash = verify_hash(cfg)
    folder = run.verify_chunks / vhash
    folder.mkdir(parents=True)
    pairs = [(a, b) for a in range(n) for b in range(a + 1, min(n, a + per_image + 1))]
    inl, outl = 300, 100
    ver: dict[str, list[Any]] = {k: [] for k in ("i", "j", "distance", "num_matches", "inliers", "model")}
    for c in range(0, len(pairs), CHUNK):
        rows: dict[str, list[Any]] = {k: [] for k in ver}
        offsets, matches, masks, sha_of = [0], [], [], {}
        for a, b in pairs[c : c + CHUNK]:
            shift = (b - a) * step  # keypoint t of b is world point b*step + t = keypoint t + shift of a
            t = np.sort(rng.choice(m - shift, size=inl, replace=False))
            good = np.c_[t + shift, t]
            bad = np.c_[rng.integers(0, m, outl), rng.integers(0, m, outl)]
            mm = np.r_[good, bad].astype(np.int32)
            mask = np.r_[np.ones(inl, bool), np.zeros(outl, bool)]
            if shas[a] > shas[b]:  # stored in SHA-256 order
                mm = mm[:, ::-1]
            for key, v in zip(rows, (a, b, 0.5, inl + outl, inl, "fundamental")):
                rows[key].append(v)
            offsets.append(offsets[-1] + len(mm))
            matches.append(np.ascontiguousarray(mm))
            masks.append(mask)
            sha_of[str(a)], sha_of[str(b)] = shas[a], shas[b]
        write_chunk(str(folder / f"chunk-{c // CHUNK:06d}-bench"), rows, sha_of, offsets, matches, masks, vhash)
        for key in ver:
            ver[key] += rows[key]
    ids = np.arange(n, dtype=np.int32)
    names = [f"img_{k:07d}.jpg" for k in range(n)]
    images = {"image_id": ids, "path": names, "sha256": shas, "width": np.full(n, w, np.int32)}
    images |= {"height": np.full(n, h, np.int32), "status": ["ok"] * n, "reason": [None] * n}
    write_table(run.images, "images", {**images, "duplicate_of": [None] * n})
    write_table(run.verified, "verified", ver)
    msf = {"i": ids[:-1], "j": ids[1:], "weight": np.full(n - 1, float(inl)), "kind": ["msf"] * (n - 1)}
    write_table(run.edges, "edges", msf)
    return {"images": n, "keypoints_per_image": m, "pairs": len(pairs), "chunks": -(-len(pairs) // CHUNK)}


def _child(code_root: Path, run: Path, what: str) -> dict[str, Any]:
    """One export (or only its imports) in a fresh interpreter on ``code_root``'s pipeline."""
    env = {**os.environ, "PYTHONPATH": str(code_root), "OMP_NUM_THREADS": "1"}
    script = _EXPORT.replace("{overrides}", repr(OVERRIDES))
    t0 = time.perf_counter()
    child = subprocess.Popen(
        [sys.executable, "-c", script, str(run), what], cwd=code_root, env=env, stdout=subprocess.PIPE, text=True
    )
    out = child.stdout.read() if child.stdout else ""
    _, status, usage = os.wait4(child.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"export child failed ({status}) on {code_root}")
    values = dict(line.split(" ", 1) for line in out.splitlines() if line.startswith(("WALL", "MAXRSS")))
    return {
        "peak_rss_mib": round(usage.ru_maxrss / 1024, 1),
        "export_s": round(float(values["WALL"]), 2),
        "child_wall_s": round(time.perf_counter() - t0, 2),
    }


def _db_contents(path: Path) -> dict[str, list[Any]]:
    con = sqlite3.connect(str(path))
    try:
        names = [n for (n,) in con.execute("select name from sqlite_master where type='table' order by name")]
        return {n: sorted(con.execute(f"select * from {n}").fetchall(), key=repr) for n in names}
    finally:
        con.close()


def _commit(root: Path) -> str:
    try:
        return subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=2000)
    ap.add_argument("--keypoints", type=int, default=4000)
    ap.add_argument("--pairs-per-image", type=int, default=4)
    ap.add_argument("--before", default=BEFORE, help="git revision of the eager export")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench")
    ap.add_argument("--work", type=Path, default=ROOT / "data" / "bench" / "stream")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    load_before = [round(x, 2) for x in os.getloadavg()]
    if args.work.exists():
        shutil.rmtree(args.work)
    args.work.mkdir(parents=True)
    sizes = make_run(args.work, args.images, args.keypoints, args.pairs_per_image)
    make_s = time.perf_counter() - t0
    old = args.work / "before"
    old.mkdir()
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", args.before, "pipeline"], capture_output=True, check=True
    ).stdout
    with tempfile.TemporaryFile() as fh:
        fh.write(archive)
        fh.seek(0)
        with tarfile.open(fileobj=fh) as tar:
            tar.extractall(old, filter="data")
    run = args.work / "run"
    colmap = run / "colmap"
    rows: dict[str, dict[str, Any]] = {}
    dbs: dict[str, Any] = {}
    rows["imports only"] = _child(ROOT, run, "imports")
    for name, code in (("eager", old), ("streamed, index rebuilt", ROOT), ("streamed", ROOT)):
        if colmap.exists():
            shutil.rmtree(colmap)
        rows[name] = _child(code, run, "export")
        dbs[name] = _db_contents(colmap / "database.db")
    base = rows["imports only"]["peak_rss_mib"]
    eager = rows["eager"]["peak_rss_mib"] - base
    for r in rows.values():
        r["above_imports_mib"] = round(r["peak_rss_mib"] - base, 1)
        r["above_imports_vs_eager"] = round(r["above_imports_mib"] / eager, 3) if eager > 0 else None
    identical = all(dbs[k] == dbs["eager"] for k in dbs)
    matched = len(dbs["eager"].get("matches", []))
    result = {
        "command": "python -m benchmarks.bench_stream " + " ".join(argv if argv is not None else sys.argv[1:]),
        "commit": _commit(ROOT),
        "before": args.before,
        "machine": machine_info(),
        "load_average_before": load_before,
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "sizes": {**sizes, "exported_pairs": matched},
        "synthetic_run_s": round(make_s, 1),
        "wall_s": round(time.perf_counter() - t0, 1),
        "rows": rows,
        "databases_identical": identical,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "stream.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "stream.md").write_text(_markdown(result))
    print(_markdown(result))
    return result


def _markdown(r: dict[str, Any]) -> str:
    m, s = r["machine"], r["sizes"]
    kp_mib = s["images"] * s["keypoints_per_image"] * 2 * 8 / 2**20
    lines = [
        "# Streaming COLMAP export: peak memory (issue 31, item 5)",
        "",
        f"Command: `{r['command']}` at commit `{r['commit']}` ({r['date']}); eager export = `pipeline/` of "
        f"`{r['before']}`. Machine: {m['nproc']} CPUs ({m.get('cpus_usable')} usable), {m['ram_gib']} GiB, "
        f"{m['cpu_model']}, {m['platform']}, Python {m['python']}. The machine was shared with other jobs: "
        f"load average {r['load_average_before']} before, {r['load_average_after']} after; memory does not "
        f"depend on the load, times do. Wall time of the benchmark: {r['wall_s']} s (of which "
        f"{r['synthetic_run_s']} s writing the synthetic run).",
        "",
        f"Synthetic run: {s['images']:,} images x {s['keypoints_per_image']:,} keypoints, {s['pairs']:,} verified "
        f"pairs in {s['chunks']} chunks (400 matches, 300 inliers each), {s['exported_pairs']:,} exported. "
        f"All keypoints as the eager export held them (float64): {kp_mib:.0f} MiB.",
        "",
        "| export | peak RSS, MiB | above imports, MiB | above imports / eager | export wall, s |",
        "|---|---|---|---|---|",
    ]
    for name, row in r["rows"].items():
        ratio = row["above_imports_vs_eager"]
        lines.append(
            f"| {name} | {row['peak_rss_mib']} | {row['above_imports_mib']} | "
            f"{'' if ratio is None else f'{ratio:.3f}'} | {row['export_s']} |"
        )
    lines += [
        "",
        'Peak RSS is the child process\'s `ru_maxrss`; "imports only" is a child that imports what the export '
        'imports and exits, so "above imports" is what the export itself holds at its peak. '
        f"Databases identical to the eager export's (every table, every row): **{r['databases_identical']}**.",
        "",
        "What the streamed peak still holds: the pages read from its memory-mapped feature shards (at most "
        "`export.OPEN_SHARDS` = 4 shards of 256 images are mapped at once; file-backed pages, which the kernel "
        "can drop, but `ru_maxrss` counts them), what SQLite and pycolmap buffer, and one row per image (ids, "
        "cameras, the store's index). None of it grows with the number of keypoints or matches of the collection "
        "beyond one chunk and the keypoint LRU (`export.KEYPOINT_CACHE_IMAGES` images); the eager export held "
        "every image's keypoints and every exported pair's matches at once.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
