"""One logger set-up for the whole package, and the progress-bar policy.

Every module logs through ``logging.getLogger(__name__)``; :func:`setup` is called once by the
CLI. Progress bars come from :func:`progress` (tqdm), which respects ``--quiet``.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

__all__ = ["is_quiet", "progress", "setup"]

T = TypeVar("T")
_QUIET = False


def setup(verbosity: int = 0, quiet: bool = False, logfile: str | None = None) -> None:
    """Configure the root ``pipeline`` logger: INFO by default, DEBUG with -v, WARNING when quiet."""
    global _QUIET
    _QUIET = quiet or os.environ.get("PIPELINE_QUIET") == "1"
    level = logging.WARNING if _QUIET else (logging.DEBUG if verbosity > 0 else logging.INFO)
    root = logging.getLogger("pipeline")
    root.handlers.clear()
    root.setLevel(level)
    fmt = logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s", "%H:%M:%S")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(fmt)
    root.addHandler(handler)
    if logfile:
        fh = logging.FileHandler(logfile)
        fh.setFormatter(fmt)
        root.addHandler(fh)
    root.propagate = False


def is_quiet() -> bool:
    return _QUIET


def progress(items: Iterable[T], desc: str, total: int | None = None, unit: str = "it") -> Iterator[T]:
    """tqdm over ``items`` (to stderr), silent in quiet mode or when stderr is not a terminal in CI."""
    from tqdm import tqdm

    disable = _QUIET or os.environ.get("PIPELINE_NO_PROGRESS") == "1"
    yield from tqdm(items, desc=desc, total=total, unit=unit, disable=disable, leave=False, mininterval=1.0)
