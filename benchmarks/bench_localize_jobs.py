"""Replay-job benchmark: one Snakemake job per localization method (default) vs one job per stream
and query condition (``localize_jobs: stream``).

    .venv/bin/python -m benchmarks.bench_localize_jobs [--config workflows/config/demo.yaml]
        [--paths 5] [--nodes 10] [--out reports/bench] [--work data/bench/localize-jobs]

Builds one world's map and node paths once (``--config``'s first world, with the methods and query
conditions of workflows/config/paper.yaml), copies that folder twice, and runs the replay target
(``localization_report``) in each copy, once per layout, on ``--cores 2``: every query encoding
and every replay runs in both, only the job layout differs. Records each run's wall time, its
job count and summed job time per rule (``pipeline timings``), checks that both made the same
decisions (MAP estimate, top 5, correct of every frame) and says whether the tables are
bit-identical. Writes ``OUT/localize-jobs.json`` and ``OUT/localize-jobs.md``; the speed-up is
the ratio of the two wall times measured in the same invocation.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import yaml

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.artifacts import git_commit, read_meta  # noqa: E402
from pipeline.report import machine_info, timings  # noqa: E402

MODES = ("method", "stream")
REPLAY_RULES = ("localize", "localize_clean", "localize_perturbed")
# the columns that hold a replay's decisions (MAP estimate, top 5, correct); the probabilities beside
# them can differ in their last digits between the layouts (see render)
DECISIONS = ("estimate", "estimate_node", "top5", "correct")
REPLAY_KEYS = ("localize_conditions", "localize_methods", "localize_perturbed_methods")


def _snakemake(folder: Path, cfg: dict[str, Any], targets: list[str]) -> float:
    cfg_path = folder / "config.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    cmd = [str(Path(sys.executable).parent / "snakemake"), "-s", str(ROOT / "Snakefile")]
    cmd += ["--configfile", str(cfg_path), "--directory", str(folder), "--cores", "2", "--quiet", "--", *targets]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"error: {cfg_path}: snakemake failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return wall


def prepare(base: dict[str, Any], work: Path) -> Path:
    """The world, its map and node paths, in work/prepared (the replays' inputs)."""
    folder = work / "prepared"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    scene = base["worlds"][0]
    method = next(iter(base["methods"]))
    targets = [f"data/runs/{scene}/clean/{method}/edges.parquet"]
    targets += [f"data/worlds/{scene}/streams/path{k:02d}/frames.parquet" for k in range(base["paths"]["paths"])]
    _snakemake(folder, dict(base, localize_jobs="method"), targets)
    return folder


def run_mode(mode: str, base: dict[str, Any], prepared: Path, work: Path) -> dict[str, Any]:
    folder = work / mode
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(prepared, folder)  # copy2 keeps the mtimes: Snakemake sees the inputs as done
    load0 = os.getloadavg()
    wall = _snakemake(folder, dict(base, localize_jobs=mode), ["localization_report"])
    jobs = timings.collect(folder)
    # the copy holds the prepared folder's job records too: keep the replays
    replays = [r for r in timings.per_rule(jobs) if r.rule in REPLAY_RULES]
    outputs, decisions = {}, {}
    for p in sorted((folder / "data" / "runs").rglob("localization/*.parquet")):
        key = str(p.relative_to(folder / "data" / "runs"))
        outputs[key] = read_meta(p)["content"]
        cols = pq.read_table(p, columns=list(DECISIONS)).to_pydict()
        decisions[key] = hashlib.sha256(json.dumps(cols, sort_keys=True).encode()).hexdigest()[:16]
    return {
        "mode": mode,
        "wall_s": round(wall, 1),
        "replay_jobs": sum(r.jobs for r in replays),
        "replay_job_seconds": round(sum(r.seconds for r in replays), 1),
        "per_rule": [{"rule": r.rule, "jobs": r.jobs, "seconds": round(r.seconds, 1)} for r in replays],
        "replays": len(outputs),
        "outputs_content": outputs,
        "outputs_decisions": decisions,
        "load_before": [round(x, 2) for x in load0],
        "load_after": [round(x, 2) for x in os.getloadavg()],
    }


def render(result: dict[str, Any]) -> str:
    one, grouped = (result["modes"][m] for m in MODES)
    lines = [
        "# Replay-job benchmark: one job per method vs one job per stream and query condition",
        "",
        f"- Command: `{result['command']}`",
        f"- Git commit: `{result['git_commit']}`; machine: {result['machine']['nproc']} CPU(s), "
        f"{result['machine']['ram_gib']} GiB RAM, {result['machine']['cpu']}",
        f"- Generated: {result['generated']}; config {result['config']}, world {result['world']}, "
        f"{result['paths']} node paths of {result['nodes']} nodes, the query conditions and localization methods "
        "of workflows/config/paper.yaml; map and node paths built once, then `localization_report` in a copy per "
        "layout (every query encoding and replay in both), `--cores 2`",
        "",
        "| localize_jobs | wall | replay jobs | summed replay-job time | replays | load avg before / after |",
        "|---|---|---|---|---|---|",
    ]
    for r in (one, grouped):
        lines.append(
            f"| {r['mode']} | {r['wall_s']:.0f} s | {r['replay_jobs']} | {r['replay_job_seconds']:.0f} s | "
            f"{r['replays']} | {r['load_before'][0]:.2f} / {r['load_after'][0]:.2f} |"
        )
    lines += [
        "",
        f"- Wall time, stream / method: **{result['wall_ratio']:.2f}** "
        f"(replay jobs {grouped['replay_jobs']} vs {one['replay_jobs']}).",
        f"- Same decisions: {'yes' if result['same_decisions'] else 'NO'} (estimate, estimate_node, top5 and "
        f"correct of all {one['replays']} outputs).",
        f"- Bit-identical tables: {'yes' if result['same_outputs'] else 'no'} (content hash). Snakemake sets each "
        "job's BLAS threads to its `threads:` (OMP_NUM_THREADS, ...): in the per-method layout every replay but a "
        "scale's encoder is a 1-thread job, in the grouped one every replay runs in a 2-thread job, and OpenBLAS's "
        "matrix-vector products (the descriptor distances) sum in a different order, which moves MAP probabilities "
        "and entropies in their last digits.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=ROOT / "workflows" / "config" / "demo.yaml")
    p.add_argument("--paths", type=int, default=5, help="node paths of the world")
    p.add_argument("--nodes", type=int, default=10, help="GT nodes per path")
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "bench")
    p.add_argument("--work", type=Path, default=ROOT / "data" / "bench" / "localize-jobs")
    args = p.parse_args(argv)
    base = yaml.safe_load(args.config.read_text())
    paper = yaml.safe_load((ROOT / "workflows" / "config" / "paper.yaml").read_text())
    base["worlds"] = base["worlds"][:1]
    base["methods"] = dict([next(iter(base["methods"].items()))])
    base.update({k: paper[k] for k in REPLAY_KEYS})
    base.update(datadir="data", reports_dir="reports", replay_streams=["path"])
    base["paths"] = {"paths": args.paths, "nodes": args.nodes}
    for key in ("posed_collections", "report_summary", "localization_summary", "replay_maps", "conditions"):
        base.pop(key, None)
    work = args.work.resolve()
    prepared = prepare(base, work)
    modes = {m: run_mode(m, base, prepared, work) for m in MODES}
    result = {
        "command": "python -m benchmarks.bench_localize_jobs " + " ".join(argv if argv is not None else sys.argv[1:]),
        "git_commit": git_commit(),
        "machine": machine_info(),
        "python": platform.python_version(),
        "generated": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "config": str(args.config.relative_to(ROOT) if args.config.is_relative_to(ROOT) else args.config),
        "world": base["worlds"][0],
        "paths": args.paths,
        "nodes": args.nodes,
        "modes": modes,
        "wall_ratio": round(modes["stream"]["wall_s"] / modes["method"]["wall_s"], 3),
        "same_outputs": modes["stream"]["outputs_content"] == modes["method"]["outputs_content"],
        "same_decisions": modes["stream"]["outputs_decisions"] == modes["method"]["outputs_decisions"],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "localize-jobs.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "localize-jobs.md").write_text(render(result))
    print(render(result))
    return 0 if result["same_decisions"] and modes["stream"]["replays"] > 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
