"""Workflow benchmark: one Snakemake job per stage (default) vs one job per map (``map_jobs: run``).

    .venv/bin/python -m benchmarks.bench_workflow [--config workflows/config/paper-small.yaml]
        [--worlds home-1] [--out reports/bench] [--work data/bench/workflow]

Runs the ``paper`` target of the same config twice from scratch, in two fresh work folders (worlds,
features, every map, evaluation, report), once with ``map_jobs: stage`` and once with
``map_jobs: run``, on ``--cores 2``. Records each run's wall time, its job count and summed job time
per rule (``pipeline timings``), and checks that both produced the same maps (the content hash of
every ``edges.parquet``). Writes ``OUT/workflow.json`` and ``OUT/workflow.md``; the speed-up is the
ratio of the two wall times measured in the same invocation.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.artifacts import git_commit, read_meta  # noqa: E402
from pipeline.report import machine_info, timings  # noqa: E402

MODES = ("stage", "run")


def run_mode(mode: str, base: dict[str, Any], work: Path) -> dict[str, Any]:
    folder = work / mode
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    cfg = dict(base, map_jobs=mode, datadir="data", reports_dir="reports")
    cfg.pop("report_summary", None)
    cfg_path = folder / "config.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    snakemake = str(Path(sys.executable).parent / "snakemake")
    cmd = [snakemake, "-s", str(ROOT / "Snakefile"), "--configfile", str(cfg_path), "--directory", str(folder)]
    cmd += ["--cores", "2", "--quiet", "--", "paper"]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"error: {cfg_path}: snakemake failed ({proc.returncode}): {proc.stderr[-2000:]}")
    jobs = timings.collect(folder)
    edges = {
        str(p.relative_to(folder / "data" / "runs")): read_meta(p)["content"]
        for p in sorted((folder / "data" / "runs").rglob("edges.parquet"))
    }
    return {
        "mode": mode,
        "wall_s": round(wall, 1),
        "jobs": jobs.num_rows,
        "job_seconds": round(sum(jobs.column("seconds").to_pylist()), 1),
        "per_rule": [{"rule": r.rule, "jobs": r.jobs, "seconds": round(r.seconds, 1)} for r in timings.per_rule(jobs)],
        "maps": len(edges),
        "edges_content": edges,
        "load_before": [round(x, 2) for x in load0],
        "load_after": [round(x, 2) for x in os.getloadavg()],
    }


def render(result: dict[str, Any]) -> str:
    stage, run = (result["modes"][m] for m in MODES)
    lines = [
        "# Workflow benchmark: one job per stage vs one job per map",
        "",
        f"- Command: `{result['command']}`",
        f"- Git commit: `{result['git_commit']}`; machine: {result['machine']['nproc']} CPU(s), "
        f"{result['machine']['ram_gib']} GiB RAM, {result['machine']['cpu']}",
        f"- Generated: {result['generated']}; config {result['config']} with worlds {result['worlds']}, "
        "`paper` target from scratch, `--cores 2`",
        "",
        "| map_jobs | wall | jobs | summed job time | maps | load avg before / after |",
        "|---|---|---|---|---|---|",
    ]
    for r in (stage, run):
        lines.append(
            f"| {r['mode']} | {r['wall_s']:.0f} s | {r['jobs']} | {r['job_seconds']:.0f} s | {r['maps']} | "
            f"{r['load_before'][0]:.2f} / {r['load_after'][0]:.2f} |"
        )
    lines += [
        "",
        f"- Wall time, run / stage: **{result['wall_ratio']:.2f}** (jobs {run['jobs']} vs {stage['jobs']}).",
        f"- Same maps: {'yes' if result['same_maps'] else 'NO'} (content hash of all {stage['maps']} edges.parquet).",
        "",
        "Job time per rule:",
        "",
        "| rule | stage: jobs | stage: job time | run: jobs | run: job time |",
        "|---|---|---|---|---|",
    ]
    rules = {r["rule"]: r for r in stage["per_rule"]}
    rules_run = {r["rule"]: r for r in run["per_rule"]}
    for name in sorted(set(rules) | set(rules_run), key=lambda n: -(rules.get(n) or rules_run[n])["seconds"]):
        a, b = rules.get(name), rules_run.get(name)
        cells = [
            f"{a['jobs']} | {a['seconds']:.0f} s" if a else "– | –",
            f"{b['jobs']} | {b['seconds']:.0f} s" if b else "– | –",
        ]
        lines.append(f"| {name} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=ROOT / "workflows" / "config" / "paper-small.yaml")
    p.add_argument("--worlds", default="home-1", help="comma-separated subset of the config's worlds")
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "bench")
    p.add_argument("--work", type=Path, default=ROOT / "data" / "bench" / "workflow")
    args = p.parse_args(argv)
    base = yaml.safe_load(args.config.read_text())
    base["worlds"] = args.worlds.split(",")
    base.pop("posed_collections", None)  # the simulated worlds only
    modes = {m: run_mode(m, base, args.work.resolve()) for m in MODES}
    result = {
        "command": "python -m benchmarks.bench_workflow " + " ".join(argv if argv is not None else sys.argv[1:]),
        "git_commit": git_commit(),
        "machine": machine_info(),
        "python": platform.python_version(),
        "generated": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "config": str(args.config.relative_to(ROOT) if args.config.is_relative_to(ROOT) else args.config),
        "worlds": base["worlds"],
        "modes": modes,
        "wall_ratio": round(modes["run"]["wall_s"] / modes["stage"]["wall_s"], 3),
        "same_maps": modes["run"]["edges_content"] == modes["stage"]["edges_content"],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "workflow.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "workflow.md").write_text(render(result))
    print(render(result))
    return 0 if result["same_maps"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
