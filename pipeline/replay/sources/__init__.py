"""Adapters that turn real or synthetic data into dataset directories for ``build`` + ``localize``.

- :mod:`.kitti`: a KITTI odometry drive (grey PNGs + poses.txt): map = every other frame, stream =
  the rest, truth = nearest map frame by pose;
- :mod:`.corridor`: the corridor reference/query traversals with their valid-reference sets;
- :mod:`.folder_csv`: any folder of photos + a CSV of positions (``file,x_m,y_m[,yaw_rad]``);
- :mod:`.sim`: streams of simulated worlds (kidnapped variants) and synthetic graph worlds.

Each is runnable as ``python -m pipeline.replay.sources.<name> SRC OUT``.
"""

__all__ = ["corridor", "folder_csv", "kitti", "sim"]
