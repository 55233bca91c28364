"""``RUN/history.parquet``: one row per finished build (table ``history``, :mod:`pipeline.artifacts`).

:func:`append` adds the row of a build that just finished (rewriting the small table atomically);
:func:`read` returns the rows, oldest first. A build that was killed leaves no row; its rerun
writes one for the work it finished.
"""

from __future__ import annotations

import json
from typing import Any

from pipeline.artifacts import RunLayout, read_table, write_table
from pipeline.errors import UserError

__all__ = ["append", "read"]

COLUMNS = [
    "build",
    "started_at",
    "finished_at",
    "images",
    "added",
    "changed",
    "renamed",
    "removed",
    "touched",
    "pairs_verified",
    "pairs_reused",
    "calibration",
    "calibration_reason",
    "stage_seconds",
    "wall_time_s",
]


def read(run: RunLayout) -> list[dict[str, Any]]:
    """Rows of RUN/history.parquet, oldest first (``stage_seconds`` decoded to a dict); [] when none."""
    if not run.history.is_file():
        return []
    try:
        rows = read_table(run.history, "history").to_pylist()
    except UserError:
        return []
    for r in rows:
        r["stage_seconds"] = json.loads(r["stage_seconds"] or "{}")
    return rows


def append(run: RunLayout, row: dict[str, Any]) -> dict[str, Any]:
    """Append ``row`` (every column but ``build``, which is numbered here) and return it."""
    rows = read(run)
    row = {**row, "build": (rows[-1]["build"] + 1) if rows else 1}
    rows.append(row)
    data = {c: [r.get(c) for r in rows] for c in COLUMNS}
    data["stage_seconds"] = [json.dumps(r.get("stage_seconds") or {}, sort_keys=True) for r in rows]
    write_table(run.history, "history", data)
    return row
