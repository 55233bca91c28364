"""`pipeline timings`: per-rule and per-group sums on a hand-made job table (the real Snakemake
records are read in tests/test_workflow.py::test_real_run_matches_build)."""

from __future__ import annotations

import pyarrow as pa
import pytest

from pipeline import timings
from pipeline.artifacts import TABLES
from pipeline.errors import UserError


def _jobs() -> pa.Table:
    rows = [  # rule, output, start, seconds
        ("shared_features", "data/cache/home-0-clean/features-run/images.parquet", 0.0, 200.0),
        ("map_verify", "data/runs/home-0/clean/ravel/verified.parquet", 200.0, 30.0),
        ("map_verify", "data/runs/home-0/noise/ravel/verified.parquet", 230.0, 10.0),
        ("map_verify", "data/runs/home-1/clean/top2/verified.parquet", 200.0, 20.0),
        ("paper", "reports/paper/README.md", 250.0, 5.0),
    ]
    spec = TABLES["workflow_jobs"]
    return pa.table(
        {
            "rule": [r[0] for r in rows],
            "output": [r[1] for r in rows],
            "start_unix_s": [r[2] for r in rows],
            "end_unix_s": [r[2] + r[3] for r in rows],
            "seconds": [r[3] for r in rows],
            "incomplete": [False] * len(rows),
        },
        schema=spec.schema(),
    )


def test_per_rule_and_per_group_sums() -> None:
    jobs = _jobs()
    rules = {r.rule: r for r in timings.per_rule(jobs)}
    assert [r.rule for r in timings.per_rule(jobs)] == ["shared_features", "map_verify", "paper"]
    assert rules["map_verify"].jobs == 3 and rules["map_verify"].seconds == 60.0
    assert rules["map_verify"].mean_s == 20.0 and rules["map_verify"].max_s == 30.0
    assert timings.per_group(jobs, r"runs/[^/]+/([^/]+)/") == [
        ("(other)", 2, 205.0),
        ("clean", 2, 50.0),
        ("noise", 1, 10.0),
    ]
    assert timings.per_group(jobs, r"runs/([^/]+)/")[1:] == [("home-0", 2, 40.0), ("home-1", 1, 20.0)]
    text = timings.render_markdown(jobs, "T", group=r"runs/([^/]+)/")
    assert "span **4 min 15 s**" in text  # 0 s .. 255 s
    assert "Summed job time: 4 min 25 s" in text and "at once on average: 1.04" in text
    assert "| map_verify | 3 | 1 min 00 s | 22.6% | 20.0 s | 30.0 s |" in text
    assert "| home-1 | 1 | 0 min 20 s | 7.5% |" in text
    for bad in ("runs/", "runs/(["):
        with pytest.raises(UserError, match="--group"):
            timings.per_group(jobs, bad)
