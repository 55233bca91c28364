#!/usr/bin/env bash
# `make bench`: the speed and memory benchmarks, each writing its report under reports/bench/.
# Every timing is compared against a baseline measured in the same run (see benchmarks/README.md).
# About 30 min on the 2-core VM, as last measured: BPL update latency 17 s, RAVEL vs hloc-style
# mapping 4 min, one Snakemake job per stage vs one per map on a paper-small world 24 min; the
# replay-job layouts on the demo world: see reports/bench/localize-jobs.md.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${VENV:-.venv}/bin/python
echo "== BPL update latency (reports/bench/localize.md)"
"$PY" benchmarks/bench_localize.py
echo "== mapping: RAVEL vs hloc-style baseline (reports/bench/mapping.md)"
"$PY" -m benchmarks.bench_mapping
echo "== workflow: one job per stage vs one job per map (reports/bench/workflow.md)"
"$PY" -m benchmarks.bench_workflow
echo "== replays: one job per method vs one job per stream and condition (reports/bench/localize-jobs.md)"
"$PY" -m benchmarks.bench_localize_jobs
