"""Localization on the real streams (KITTI drive, corridor): adapters -> build -> localize, all methods.

Every step is the public command line (``python -m pipeline.replay.sources.<name>``, ``pipeline
build``, ``pipeline localize``), so the numbers are what a user gets. Builds and query
descriptors are resumable: re-running only replays the filters. Writes
``reports/localization/real_streams.{md,json}`` with the command, commit, machine and wall time.

    python benchmarks/replay_real.py --data ../shared/data --work data/real
    python benchmarks/replay_real.py --data ../shared/data --work data/real --conditions clean rot+gauss
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from pipeline.replay.baselines import DISTINCT_METHODS

ROOT = Path(__file__).resolve().parent.parent
METHODS = list(DISTINCT_METHODS)  # every method that differs from plain BPL
SOURCES = {"kitti": "kitti_seq1", "corr": "corridor"}
ADAPTER = {"kitti": "kitti", "corr": "corridor"}


def _run(cmd: list[str], env: dict[str, str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env=env, cwd=ROOT)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="folder holding kitti_seq1/ and corridor/")
    p.add_argument("--work", type=Path, default=ROOT / "data" / "real", help="datasets and runs go here")
    p.add_argument("--datasets", nargs="+", default=list(SOURCES), choices=list(SOURCES))
    p.add_argument("--conditions", nargs="+", default=["clean"])
    p.add_argument("--methods", nargs="+", default=METHODS)
    p.add_argument("--preset", default="fast")
    p.add_argument("--reuse", action="store_true", help="keep an existing map (RUN/edges.parquet) instead of `build`")
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "localization" / "real_streams")
    args = p.parse_args(argv)
    start = time.time()
    env = dict(os.environ, PIPELINE_NO_PROGRESS="1")
    py = sys.executable
    rows = []
    for name in args.datasets:
        ds, run = args.work / name, args.work / f"{name}_run"
        if not (ds / "images.parquet").is_file():
            _run([py, "-m", f"pipeline.replay.sources.{ADAPTER[name]}", str(args.data / SOURCES[name]), str(ds)], env)
        if not (args.reuse and (run / "edges.parquet").is_file()):
            _run([py, "-m", "pipeline", "--quiet", "build", str(ds), "--out", str(run), "--preset", args.preset], env)
        stream = ds / "streams" / "query"
        for cond in args.conditions:
            for m in args.methods:
                _run(
                    [
                        py,
                        "-m",
                        "pipeline",
                        "--quiet",
                        "localize",
                        str(run),
                        "--stream",
                        str(stream),
                        "--condition",
                        cond,
                        "--method",
                        m,
                    ],
                    env,
                )
                stem = "query" + ("" if cond == "clean" else f"-{cond}") + ("" if m == "bpl" else f"-{m}")
                s = json.loads((run / "localization" / f"{stem}.json").read_text())
                rows.append(
                    {
                        "dataset": name,
                        "condition": cond,
                        "method": m,
                        "frames": s["frames"],
                        "vertices": s["vertices"],
                        "accuracy": s.get("accuracy"),
                        "within_1_hop": s.get("accuracy_within_1_hop"),
                        "mean_update_ms": s["mean_update_ms"],
                    }
                )
    sys.path.insert(0, str(ROOT))
    from pipeline.artifacts import git_commit

    res = {
        "command": "python benchmarks/replay_real.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "git_commit": git_commit(),
        "wall_s": time.time() - start,
        "preset": args.preset,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    lines = [
        "# Localization on real streams",
        "",
        f"- command: `{res['command']}`",
        f"- git commit: `{res['git_commit']}`",
        f"- wall time: {res['wall_s']:.0f} s (includes building the maps when not already built)",
        f"- map preset: `{args.preset}`; localization config: the defaults of `LocalizeConfig` plus each method's override",
        "",
        "| dataset | condition | method | frames | map vertices | accuracy | within 1 hop | ms / update |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        acc = "n/a" if r["accuracy"] is None else f"{r['accuracy']:.3f}"
        hop = "n/a" if r["within_1_hop"] is None else f"{r['within_1_hop']:.3f}"
        lines.append(
            f"| {r['dataset']} | {r['condition']} | {r['method']} | {r['frames']} | {r['vertices']} | {acc} | {hop} | "
            f"{r['mean_update_ms']:.2f} |"
        )
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
