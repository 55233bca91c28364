"""Compact descriptors and sampled calibration on benchmark worlds (issue 31 items 1 and 3; not a test).

For each world (generated beforehand with ``python -m pipeline simulate``, as workflows/sim.smk does
with workflows/config/paper.yaml's sim settings) it builds the ``fast`` RAVEL map once per descriptor
dimension (``descriptors.pca_dim``: 0 = the 8192-D VLAD, else PCA-whitened to that many dims), all
on one feature cache and one verification cache, and evaluates each against the world's ground
truth (node-level F1, as reports/paper). Beside that it measures, on the 8192-D run:

* retrieval recall of each compact map against 8192-D: the share of the 8192-D candidate pairs that
  the compact run's candidates also hold;
* sampled calibration against the full one: calibrate again with ``calibration.sample_above = 0``
  and ``calibration.sample_size = M`` (same anchors: the pairs are a subset of the full run's, so
  the verification cache answers them) and compare tau and d_VPR.

    python benchmarks/scale_worlds.py --data data/scale --worlds home-0,commercial-0 --dims 0,256,128
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PIPELINE = [sys.executable, "-m", "pipeline"]


def _run(cmd: list[str], log: Path) -> float:
    t0 = time.perf_counter()
    with log.open("a") as fh:
        fh.write("$ " + " ".join(cmd) + "\n")
        fh.flush()
        subprocess.run(cmd, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, check=True)
    return time.perf_counter() - t0


def _pairs(path: Path) -> set[tuple[int, int]]:
    import pyarrow.parquet as pq

    t = pq.read_table(path, columns=["i", "j"])
    return set(zip(t.column("i").to_pylist(), t.column("j").to_pylist()))


def _node(run: Path) -> dict[str, Any]:
    from pipeline.artifacts import RunLayout, read_json

    data = read_json(RunLayout(run).evaluation)
    return {k: data.get("node", {}).get(k) for k in ("precision", "recall", "f1")}


def world(
    data: Path, name: str, dims: list[int], samples: list[int], log: Path, out: dict[str, Any], save: Any
) -> dict[str, Any]:
    """Fill ``out`` for one world; ``save()`` after every run so a stopped benchmark keeps what it measured."""

    import pyarrow.parquet as pq

    from pipeline.artifacts import RunLayout, read_json

    gt = data / "worlds" / name
    out.update({"world": name, "runs": {}})
    common = ["--config", "workflows/config/paper.yaml", "--preset", "fast", "-q"]
    caches = ["--feature-cache", str(data / "cache" / name / "features")]
    caches += ["--verify-cache", str(data / "cache" / name / "verify")]
    for dim in dims:
        run = data / "runs" / name / f"pca{dim}"
        cmd = [*PIPELINE, "build", str(gt), "--out", str(run), *common, *caches]
        cmd += ["--set", f"build.descriptors.pca_dim={dim}"]
        secs = _run(cmd, log)
        _run([*PIPELINE, "evaluate", str(run), "--gt", str(gt), "-q"], log)
        info = json.loads((run / "run.json").read_text())
        cal = read_json(RunLayout(run).calibration)
        meta = json.loads(pq.read_schema(run / "descriptors.parquet").metadata[b"ulvn"])
        out["runs"][dim] = {
            "build_s": round(secs, 1),
            "stages_s": {k: v.get("wall_time_s") for k, v in info.get("stages", {}).items()},
            "dim": meta.get("extra", {}).get("dim"),
            "node": _node(run),
            "tau": cal["tau"],
            "d_vpr": cal["d_vpr"],
            "candidates": len(_pairs(run / "candidates.parquet")),
        }
        base_path = data / "runs" / name / "pca0" / "candidates.parquet"
        if base_path.is_file():
            base, got = _pairs(base_path), _pairs(run / "candidates.parquet")
            out["runs"][dim]["candidate_recall_vs_8192"] = round(len(base & got) / max(1, len(base)), 4)
        if dim == 0:
            _sampled_calibration(data, name, samples, out)
        save()
    return out


def _sampled_calibration(data: Path, name: str, samples: list[int], out: dict[str, Any]) -> None:
    """Sampled calibration vs the full one, on the 8192-D run (its anchor pairs are all cached)."""
    from dataclasses import replace

    from pipeline.artifacts import RunLayout, read_json
    from pipeline.config import build_config
    from pipeline.mapping import calibrate
    from pipeline.mapping.retrieve import load_descriptors

    run = RunLayout(data / "runs" / name / "pca0")
    full = read_json(run.calibration)
    cfg0 = build_config("fast", {"export": {"enabled": False}})
    ids, x = load_descriptors(run)
    out["calibration_full"] = {"tau": full["tau"], "d_vpr": full["d_vpr"], "pairs": full["num_samples"]}
    out["calibration_sampled"] = {}
    anchors = [int(a) for a in full["anchors"][:2]]
    for m in samples:
        cc = replace(cfg0.calibration, sample_above=0, sample_size=m)
        cfg = replace(cfg0, calibration=cc)
        pool = calibrate._anchor_samples(cfg, run, ids, x, anchors)
        th = calibrate.derive_thresholds(pool["inliers"].to_numpy(), pool["distance"].to_numpy(), cc)
        out["calibration_sampled"][m] = {
            "tau": th["tau"],
            "d_vpr": th["d_vpr"],
            "pairs": len(pool),
            "fallback_used": th["fallback_used"],
        }


def _markdown(res: dict[str, Any]) -> str:
    lines = [
        "# Compact descriptors and sampled calibration on benchmark worlds",
        "",
        f"Command: `{res['command']}`  ",
        f"Commit: `{res['commit']}`; machine: {res['cpu']}, {os.cpu_count()} cores, shared with other "
        f"sessions' jobs (load average at start {res['load_start']}, at end {res['load_end']}); wall "
        f"time {res['wall_s']:.0f} s. Maps: preset `fast` with workflows/config/paper.yaml's build "
        "settings on worlds simulated at 320 x 240 (paper.yaml's sim settings).",
        "",
        "| world | descriptor | bytes/image | node P | node R | node F1 | tau | d_VPR | candidates | "
        "candidate recall vs 8192-D |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for w in res["worlds"]:
        for dim, r in w["runs"].items():
            n = r["node"]
            label = "VLAD 8192-D" if int(dim) == 0 else f"PCA-whitened {r['dim']}-D"
            lines.append(
                f"| {w['world']} | {label} | {4 * int(r['dim'] or 0):,} | {n['precision']:.3f} | {n['recall']:.3f} | "
                f"**{n['f1']:.3f}** | {r['tau']:g} | {r['d_vpr']:.4f} | {r['candidates']} | "
                f"{r.get('candidate_recall_vs_8192', float('nan')):.3f} |"
            )
    dims = sorted({int(d) for w in res["worlds"] for d in w["runs"]})
    lines += ["", "Mean node F1 over these worlds:", ""]
    for dim in dims:
        f1 = [w["runs"][dim]["node"]["f1"] for w in res["worlds"] if dim in w["runs"]]
        label = "VLAD 8192-D" if dim == 0 else f"PCA-whitened {dim}-D"
        lines.append(f"- {label}: {sum(f1) / len(f1):.3f} ({len(f1)} worlds)")
    lines += [
        "",
        "Calibration sampled (each anchor against M images: its nearest half + seeded random) vs full "
        "(against every image), same two anchors, on the 8192-D map:",
        "",
        "| world | M | tau | d_VPR | pairs | full tau | full d_VPR | full pairs |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for w in res["worlds"]:
        f = w.get("calibration_full")
        for m, s in w.get("calibration_sampled", {}).items():
            lines.append(
                f"| {w['world']} | {m} | {s['tau']:g} | {s['d_vpr']:.4f} | {s['pairs']} | {f['tau']:g} | "
                f"{f['d_vpr']:.4f} | {f['pairs']} |"
            )
    lines += ["", "Raw numbers: `scale-worlds.json` beside this file."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data/scale", help="folder with worlds/<name>/ (runs and caches go here)")
    ap.add_argument("--worlds", default="home-0,commercial-0")
    ap.add_argument("--dims", default="0,256,128", help="descriptors.pca_dim values (0 = 8192-D VLAD)")
    ap.add_argument("--samples", default="64,128,256", help="calibration sample sizes M to compare")
    ap.add_argument("--out", default="reports/bench")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    data = Path(args.data).resolve()
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = data / "scale_worlds.log"
    t0 = time.perf_counter()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    lines = Path("/proc/cpuinfo").read_text().splitlines()
    cpu = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), "")
    res: dict[str, Any] = {
        "command": "python benchmarks/scale_worlds.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "commit": commit.strip(),
        "cpu": cpu,
        "load_start": " ".join(f"{v:.2f}" for v in os.getloadavg()),
        "worlds": [],
    }
    dims = [int(d) for d in args.dims.split(",")]
    samples = [int(m) for m in args.samples.split(",")]

    def save() -> None:
        res["wall_s"] = time.perf_counter() - t0
        res["load_end"] = " ".join(f"{v:.2f}" for v in os.getloadavg())
        (out_dir / "scale-worlds.json").write_text(json.dumps(res, indent=2) + "\n")
        (out_dir / "scale-worlds.md").write_text(_markdown(res))

    for name in args.worlds.split(","):
        res["worlds"].append({})
        world(data, name, dims, samples, log, res["worlds"][-1], save)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
