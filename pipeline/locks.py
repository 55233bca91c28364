"""The one file-lock helper of the project: an exclusive advisory ``fcntl.flock`` on a lock file.

Two uses, one mechanism:

- a **run lock** (``wait=False``): a build, ``reconstruct`` or ``evaluate`` holds RUN/.lock for
  its whole duration; a second process on the same run is refused at once with a
  :class:`LockBusy`, which the caller turns into a one-line error;
- a **cache lock** (``wait=True``): replays that share one cached result (query descriptors,
  verified inlier counts) wait for the process that computes it, then read its output.

``flock`` locks belong to the open file description, so the kernel releases them when the
holder exits, also after ``kill -9``: a stale lock file never blocks a later run. The holder's
PID is written into the file for people who look (``cat RUN/.lock``); nothing reads it back.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

__all__ = ["LockBusy", "file_lock"]


class LockBusy(RuntimeError):
    """Raised by :func:`file_lock` with ``wait=False`` when another process holds the lock."""

    def __init__(self, path: Path) -> None:
        super().__init__(f"{path} is held by another process")
        self.path = path


@contextlib.contextmanager
def file_lock(path: Path, *, wait: bool = True, record_pid: bool = False) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``path`` (created with its parents) for the block.

    wait: block until the lock is free (True) or raise :class:`LockBusy` at once (False);
    record_pid: write this process's PID into the file once the lock is held.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            raise LockBusy(path) from None
        try:
            if record_pid:
                fh.seek(0)
                fh.truncate()
                fh.write(f"{os.getpid()}\n")
                fh.flush()
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
