"""``timings WORKDIR``: where a Snakemake run's time went, from Snakemake's own job records.

Snakemake keeps one record per output file in ``WORKDIR/.snakemake/metadata`` (the file name is
the output path in URL-safe base64; the JSON holds the rule, start and end time of the job that
last wrote it). This command turns those records into

- ``workflow_jobs.parquet`` (one row per job: rule, first output, start, end, seconds), for DuckDB
  or pandas, and
- ``timings.md``: per rule the number of jobs, the summed job time, mean and longest job, and the
  share of all job time; above it the run's span (first start to last end), the summed job time and
  their ratio (how many jobs ran at once on average); with ``--group REGEX`` also the job time per
  first capture group of the regex in the output path (per world, condition, method, ...).

A job with several outputs has one record per output; they share the job's rule and hash, their
end times differ by milliseconds, and they count once. Records are those of the *last* time each
output was made: for a run resumed after a stop, the span covers every part and includes the
pause, so the report says which window it covers.
"""

from __future__ import annotations

import base64
import json
import logging
import re
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa

from pipeline.artifacts import TABLES, atomic_path, write_table
from pipeline.errors import UserError

__all__ = ["RuleTime", "collect", "main", "per_group", "per_rule", "render_markdown"]

log = logging.getLogger(__name__)

SAME_JOB_S = 1.0  # records of one rule and job hash whose end times are this close are one job


@dataclass(frozen=True)
class RuleTime:
    rule: str
    jobs: int
    seconds: float  # summed job wall time
    mean_s: float
    max_s: float


def _output_name(record_file: Path) -> str:
    name = record_file.name
    try:
        return base64.urlsafe_b64decode(name + "=" * (-len(name) % 4)).decode()
    except (ValueError, UnicodeDecodeError):
        return name


def collect(workdir: str | Path) -> pa.Table:
    """One row per Snakemake job recorded under ``workdir/.snakemake/metadata`` (sorted by start)."""
    meta_dir = Path(workdir) / ".snakemake" / "metadata"
    if not meta_dir.is_dir():
        raise UserError(meta_dir, "no Snakemake job records here (run Snakemake in this folder first)")
    records: list[dict] = []
    unreadable = 0
    for f in sorted(meta_dir.iterdir()):
        if not f.is_file():
            continue
        try:
            rec = json.loads(f.read_text())
            rule, start, end = str(rec["rule"]), float(rec["starttime"]), float(rec["endtime"])
        except (OSError, ValueError, KeyError, TypeError):
            unreadable += 1
            continue
        output = _output_name(f)
        records.append(
            {
                "key": (rule, str(rec.get("job_hash", "")) or output),
                "rule": rule,
                "output": output,
                "start_unix_s": start,
                "end_unix_s": end,
                "incomplete": bool(rec.get("incomplete", False)),
            }
        )
    # The outputs of one job share its rule and hash; their times differ by milliseconds. The hash
    # is an object id, which another Snakemake invocation may reuse: records of one key whose end
    # times lie more than SAME_JOB_S apart are different jobs.
    jobs: list[dict] = []
    for r in sorted(records, key=lambda r: (r["key"], r["end_unix_s"])):
        job = jobs[-1] if jobs else None
        if job is not None and job["key"] == r["key"] and r["end_unix_s"] - job["end_unix_s"] <= SAME_JOB_S:
            job["output"] = min(job["output"], r["output"])
            job["start_unix_s"] = min(job["start_unix_s"], r["start_unix_s"])
            job["end_unix_s"] = max(job["end_unix_s"], r["end_unix_s"])
            job["incomplete"] = job["incomplete"] or r["incomplete"]
        else:
            jobs.append(dict(r))
    if unreadable:
        log.warning("%s: %d job record(s) could not be read and were left out", meta_dir, unreadable)
    if not jobs:
        raise UserError(meta_dir, "holds no readable Snakemake job records")
    rows = sorted(jobs, key=lambda r: (r["start_unix_s"], r["output"]))
    for r in rows:
        r["seconds"] = max(0.0, r["end_unix_s"] - r["start_unix_s"])
    spec = TABLES["workflow_jobs"]
    return pa.table({c: [r[c] for r in rows] for c in spec.names}, schema=spec.schema())


def per_rule(jobs: pa.Table) -> list[RuleTime]:
    """Summed, mean and longest job time per rule, the most expensive rule first."""
    by_rule = _seconds_by(jobs, jobs.column("rule").to_pylist())
    out = [RuleTime(r, len(v), sum(v), sum(v) / len(v), max(v)) for r, v in by_rule.items()]
    return sorted(out, key=lambda t: (-t.seconds, t.rule))


def per_group(jobs: pa.Table, pattern: str) -> list[tuple[str, int, float]]:
    """(group, jobs, summed seconds) by the first capture group of ``pattern`` searched in each
    job's output path (e.g. ``runs/[^/]+/([^/]+)/`` groups the map stages by condition); jobs
    whose output does not match are the group '(other)'. Most expensive first."""
    try:
        rx = re.compile(pattern)
    except re.error as exc:
        raise UserError("--group", f"not a regular expression: {exc}") from None
    if rx.groups < 1:
        raise UserError("--group", f"the pattern '{pattern}' needs a capture group, e.g. 'runs/([^/]+)/'")
    keys = [m.group(1) if m else "(other)" for m in map(rx.search, jobs.column("output").to_pylist())]
    acc = _seconds_by(jobs, keys)
    return sorted(((g, len(v), sum(v)) for g, v in acc.items()), key=lambda t: (-t[2], t[0]))


def _seconds_by(jobs: pa.Table, keys: list[str]) -> dict[str, list[float]]:
    """The jobs' seconds grouped by ``keys`` (one key per job)."""
    acc: dict[str, list[float]] = {}
    for key, s in zip(keys, jobs.column("seconds").to_pylist(), strict=True):
        acc.setdefault(key, []).append(s)
    return acc


def _utc(ts: float) -> str:
    return datetime.fromtimestamp(ts, tz=UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _hms(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600} h {s % 3600 // 60:02d} min {s % 60:02d} s" if s >= 3600 else f"{s // 60} min {s % 60:02d} s"


def render_markdown(jobs: pa.Table, title: str = "Workflow timings", group: str | None = None) -> str:
    start = min(jobs.column("start_unix_s").to_pylist())
    end = max(jobs.column("end_unix_s").to_pylist())
    span = max(end - start, 1e-9)
    rules = per_rule(jobs)
    total = sum(r.seconds for r in rules)
    lines = [
        f"# {title}",
        "",
        f"- Jobs: {jobs.num_rows} ({sum(jobs.column('incomplete').to_pylist())} marked incomplete)",
        f"- Window: {_utc(start)} – {_utc(end)}, span **{_hms(span)}** (first job start to last job end;"
        " a resumed run's pauses are inside it)",
        f"- Summed job time: {_hms(total)}; jobs running at once on average: {total / span:.2f}",
        "",
        "| rule | jobs | job time | share | mean job | longest job |",
        "|---|---|---|---|---|---|",
    ]
    for r in rules:
        share = r.seconds / total if total > 0 else 0.0
        lines.append(f"| {r.rule} | {r.jobs} | {_hms(r.seconds)} | {share:.1%} | {r.mean_s:.1f} s | {r.max_s:.1f} s |")
    if group:
        lines += [
            "",
            f"By group (`{group}` on the output path):",
            "",
            "| group | jobs | job time | share |",
            "|---|---|---|---|",
        ]
        for g, n, sec in per_group(jobs, group):
            lines.append(f"| {g} | {n} | {_hms(sec)} | {sec / total if total > 0 else 0.0:.1%} |")
    return "\n".join(lines) + "\n"


def main(
    workdir: str | Path, out_dir: str | Path | None = None, title: str = "Workflow timings", group: str | None = None
) -> str:
    """Collect the job records of ``workdir``; write the table and Markdown into ``out_dir`` if given."""
    jobs = collect(workdir)
    text = render_markdown(jobs, title, group)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_table(out / "workflow_jobs.parquet", "workflow_jobs", jobs)
        with atomic_path(out / "timings.md") as tmp:
            Path(tmp).write_text(text)
        log.info("wrote %s and %s (%d jobs)", out / "workflow_jobs.parquet", out / "timings.md", jobs.num_rows)
    return text
