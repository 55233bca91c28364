"""`pipeline timings`: per-rule and per-group sums on a hand-made job table (the real Snakemake
records are read in tests/test_workflow.py::test_real_run_matches_build)."""

from __future__ import annotations

import base64
import json

import pyarrow as pa
import pytest

from pipeline.artifacts import TABLES
from pipeline.errors import UserError
from pipeline.report import timings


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


def _record(meta, output: str, **rec) -> None:
    name = base64.urlsafe_b64encode(output.encode()).decode().rstrip("=")
    (meta / name).write_text(json.dumps(rec))


def test_collect_counts_a_job_once_across_its_outputs(tmp_path) -> None:
    """Snakemake writes one record per output: one job's records (same rule and hash, end times a few
    ms apart, as in the real `make paper` run) are one row; the same hash much later (an object id
    reused by another invocation) is another job; a record without a hash is its own job."""
    meta = tmp_path / ".snakemake" / "metadata"
    meta.mkdir(parents=True)
    for i, out in enumerate(["runs/a/edges.parquet", "runs/a/images.parquet", "runs/a/verified.parquet"]):
        _record(meta, out, rule="map_build", job_hash=42, starttime=100.0 + i * 1e-4, endtime=110.0 + i * 0.004)
    _record(meta, "runs/b/edges.parquet", rule="map_build", job_hash=42, starttime=300.0, endtime=330.0)
    _record(meta, "runs/a/metrics.parquet", rule="evaluate", job_hash=42, starttime=110.0, endtime=111.5)
    _record(meta, "reports/x/README.md", rule="paper", starttime=331.0, endtime=333.0)
    (meta / "broken").write_text("{not json")
    jobs = timings.collect(tmp_path).to_pylist()
    assert [(j["rule"], j["output"]) for j in jobs] == [
        ("map_build", "runs/a/edges.parquet"),
        ("evaluate", "runs/a/metrics.parquet"),
        ("map_build", "runs/b/edges.parquet"),
        ("paper", "reports/x/README.md"),
    ]
    assert jobs[0]["start_unix_s"] == 100.0 and jobs[0]["seconds"] == pytest.approx(10.008)
    assert [round(j["seconds"], 3) for j in jobs[1:]] == [1.5, 30.0, 2.0]
