"""Localization on the real streams (KITTI drive, corridor): adapters -> build -> localize, all methods.

Every step is the public command line (``python -m pipeline.replay.sources.<name>``, ``pipeline
build``, ``pipeline localize``), so the numbers are what a user gets. Each dataset has two
streams: ``query`` (the frames the map does not hold: every other KITTI frame, the corridor's
second traversal) and ``view`` (the map's own frames in recording order, the protocol of the
paper's perturbation table: original frames = nodes, perturbed frames = queries). Builds and
query descriptors are resumable: re-running only replays the filters. Writes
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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.replay.baselines import DISTINCT_METHODS  # noqa: E402
from pipeline.report.localization import PAPER_LOCALIZATION  # noqa: E402
from pipeline.sim.perturb import CONDITIONS  # noqa: E402

METHODS = [*DISTINCT_METHODS, "bpl-pyr2", "vpr-pyr2"]  # every method that differs from plain BPL
SOURCES = {"kitti": "kitti_seq1", "corr": "corridor"}
ADAPTER = {"kitti": "kitti", "corr": "corridor"}
STREAMS = {"query": "held-out frames", "view": "map views (the paper's perturbation protocol)"}
PAPER_MEAN = PAPER_LOCALIZATION["conditions"]["average"]  # method -> (mean, std) over its four datasets
PAPER_NAME = {m: row[0] for m, row in PAPER_LOCALIZATION["main"].items()}


def _run(cmd: list[str], env: dict[str, str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env=env, cwd=ROOT)


def _machine() -> str:
    """One line of the report's machine facts (pipeline.report.machine_info)."""
    from pipeline.report import machine_info

    m = machine_info()
    return f"{m['nproc']} cores ({m['cpu'] or m['platform']}), {m['ram_gib']} GiB RAM"


def _summary_lines(rows: list[dict], datasets: list[str], streams: list[str]) -> list[str]:
    """Mean accuracy over the four perturbations per dataset, stream and method, with the paper's rows."""
    acc = {(r["dataset"], r["stream"], r["condition"], r["method"]): r["accuracy"] for r in rows}
    lines: list[str] = []
    for name in datasets:
        for stream in streams:
            have = [c for c in CONDITIONS if any(k[:3] == (name, stream, c) for k in acc)]
            if not have:
                continue
            pert = [c for c in have if c != "clean"]
            lines += [
                "",
                f"### {name}, {stream}: {STREAMS[stream]}",
                "",
                "| method | "
                + " | ".join(have)
                + (" | mean of the perturbations | paper (mean)" if pert else "")
                + " |",
                "|---|" + "---:|" * (len(have) + (2 if pert else 0)),
            ]
            for m in dict.fromkeys(k[3] for k in acc if k[:2] == (name, stream)):
                vals = [acc.get((name, stream, c, m)) for c in have]
                cells = ["n/a" if v is None else f"{v:.3f}" for v in vals]
                if pert:
                    pv = [acc.get((name, stream, c, m)) for c in pert]
                    ok = [v for v in pv if v is not None]
                    cells.append(f"{sum(ok) / len(ok):.3f}" if len(ok) == len(pv) else "n/a")
                    cells.append(f"{PAPER_NAME[m]} {PAPER_MEAN[m][0]:.3f}" if m in PAPER_MEAN else "")
                lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="folder holding kitti_seq1/ and corridor/")
    p.add_argument("--work", type=Path, default=ROOT / "data" / "real", help="datasets and runs go here")
    p.add_argument("--datasets", nargs="+", default=list(SOURCES), choices=list(SOURCES))
    p.add_argument("--streams", nargs="+", default=list(STREAMS), choices=list(STREAMS))
    p.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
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
        if not all((ds / "streams" / s / "frames.parquet").is_file() for s in args.streams):
            _run([py, "-m", f"pipeline.replay.sources.{ADAPTER[name]}", str(args.data / SOURCES[name]), str(ds)], env)
        if not (args.reuse and (run / "edges.parquet").is_file()):
            _run([py, "-m", "pipeline", "--quiet", "build", str(ds), "--out", str(run), "--preset", args.preset], env)
        for stream in args.streams:
            for cond in args.conditions:
                # every method in one process: the query descriptors are encoded once per scale
                pattern = run / "localization" / f"{stream}__{cond}__{{method}}.parquet"
                cmd = [py, "-m", "pipeline", "--quiet", "localize", str(run), "--stream", str(ds / "streams" / stream)]
                _run([*cmd, "--condition", cond, "--method", ",".join(args.methods), "--output", str(pattern)], env)
                for m in args.methods:
                    out = Path(str(pattern).replace("{method}", m))
                    s = json.loads(out.with_suffix(".json").read_text())
                    rows.append(
                        {
                            "dataset": name,
                            "stream": stream,
                            "condition": cond,
                            "method": m,
                            "frames": s["frames"],
                            "vertices": s["vertices"],
                            "accuracy": s.get("accuracy"),
                            "within_1_hop": s.get("accuracy_within_1_hop"),
                            "mean_update_ms": s["mean_update_ms"],
                        }
                    )
    from pipeline.artifacts import git_commit

    res = {
        "command": "python benchmarks/replay_real.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "git_commit": git_commit(),
        "machine": _machine(),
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
        f"- machine: {res['machine']}",
        f"- wall time: {res['wall_s']:.0f} s (includes building the maps when not already built)",
        f"- map preset: `{args.preset}`; localization config: the defaults of `LocalizeConfig` plus each method's override",
        "- streams: `query` = " + STREAMS["query"] + " (KITTI: every other frame of the drive, truth = nearest map "
        "frame by pose; corridor: the second traversal, truth = its valid-reference window); `view` = "
        + STREAMS["view"]
        + ", truth = the frame's own node, so a clean map view checks the replay",
        "- accuracy = share of frames whose MAP estimate is the true node; the paper's numbers are the means over "
        "its four real datasets (RECON, SCAND, GoStanford, SACSoN), not these",
        "",
        "## Mean over the four perturbations",
        *_summary_lines(rows, args.datasets, args.streams),
        "",
        "## Every run",
        "",
        "| dataset | stream | condition | method | frames | map vertices | accuracy | within 1 hop | ms / update |",
        "|---|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        acc = "n/a" if r["accuracy"] is None else f"{r['accuracy']:.3f}"
        hop = "n/a" if r["within_1_hop"] is None else f"{r['within_1_hop']:.3f}"
        lines.append(
            f"| {r['dataset']} | {r['stream']} | {r['condition']} | {r['method']} | {r['frames']} | {r['vertices']} | "
            f"{acc} | {hop} | {r['mean_update_ms']:.2f} |"
        )
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
