"""Adapters that turn real or synthetic data into dataset directories for ``build`` + ``localize``.

- :mod:`.kitti`: a KITTI odometry drive (grey PNGs + poses.txt): map = every other frame, stream =
  the rest, truth = nearest map frame by pose;
- :mod:`.corridor`: the corridor reference/query traversals with their valid-reference sets;
- :mod:`.folder_csv`: any folder of photos + a CSV of positions (``file,x_m,y_m[,yaw_rad]``);
- :mod:`.sim`: streams of simulated worlds (kidnapped variants) and synthetic graph worlds.

Each is runnable as ``python -m pipeline.replay.sources.<name> SRC OUT``.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from pipeline.errors import UserError

__all__ = ["corridor", "folder_csv", "kitti", "run_cli", "sim"]


def run_cli(body: Callable[[], object]) -> int:
    """Run an adapter's command-line body: a UserError becomes one line on stderr and exit code 2."""
    try:
        body()
    except UserError as exc:
        print(f"error: {exc.one_line()}", file=sys.stderr)
        return 2
    return 0
