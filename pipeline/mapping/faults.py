"""Fault injection for the resume tests: ``PIPELINE_FAULT=point:n`` kills this process with
SIGKILL at the n-th time :func:`fault_point` is called with that ``point`` (n defaults to 1).

The points are placed inside the stages that must survive a ``kill -9`` (ingest, describe,
verify, prune). Unset, the check costs one dictionary lookup. Only the resume tests set it.
"""

from __future__ import annotations

import os
import signal

__all__ = ["fault_point"]

_calls: dict[str, int] = {}


def fault_point(point: str) -> None:
    """SIGKILL this process when ``PIPELINE_FAULT`` names ``point`` and its count is reached."""
    spec = os.environ.get("PIPELINE_FAULT")
    if not spec:
        return
    name, _, count = spec.partition(":")
    if name != point:
        return
    _calls[point] = _calls.get(point, 0) + 1
    if _calls[point] >= int(count or 1):
        os.kill(os.getpid(), signal.SIGKILL)
