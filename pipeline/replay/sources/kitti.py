"""A KITTI odometry drive -> a dataset directory: map = every k-th frame, stream = the others.

Input (e.g. ``../shared/data/kitti_seq1``)::

    SRC/image_l/000000.png ...   grey frames (``image_0``/``image_2`` are accepted too)
    SRC/poses.txt                one 3x4 row-major matrix per line: world_from_cam of frame k

KITTI's camera frame is x right, y down, z forward, and its world frame is the first camera's.
On the floor plane we keep ``x_m = t_x`` and ``y_m = t_z``: with ``-y`` (up) as the third axis,
(x, z, -y) is right-handed, so ``yaw_rad = atan2(f_z, f_x)`` of the optical axis ``f`` (third
column of the rotation) is counter-clockwise from +x, as the project convention wants.

Map frames are frames ``0, k, 2k, ...`` (``--map-every k``, default 2), each its own GT node,
with GT edges between consecutive map frames along the drive (geodesic = distance between their
positions). Every other frame is a query (stream ``query``); its ``node_id`` is the nearest map
frame by position. The map frames themselves, in drive order, are the map-view stream ``view``
(the protocol of the paper's perturbation table, :func:`~.folder_csv.write_view_stream`).
Frames without a pose line are skipped.

    python -m pipeline.replay.sources.kitti SRC OUT [--map-every 2]
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from pipeline.artifacts import DatasetLayout
from pipeline.errors import UserError
from pipeline.replay.sources import run_cli
from pipeline.replay.sources.folder_csv import nearest, write_dataset

__all__ = ["convert", "floor_pose", "main", "read_poses"]

log = logging.getLogger(__name__)
FRAME_RATE_HZ = 10.0  # KITTI odometry


def read_poses(path: Path) -> np.ndarray:
    """world_from_cam poses [F x 3 x 4] from a KITTI poses.txt."""
    path = Path(path)
    if not path.is_file():
        raise UserError(path, "poses.txt not found")
    try:
        flat = np.loadtxt(path, ndmin=2)
    except ValueError as exc:
        raise UserError(path, f"not a KITTI pose file ({exc})") from None
    if flat.shape[1] != 12:
        raise UserError(path, f"expected 12 numbers per line, got {flat.shape[1]}")
    return flat.reshape(-1, 3, 4)


def floor_pose(world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Floor-plane positions [F x 2] (x, z), m, and yaw [F], rad, of world_from_cam poses [F x 3 x 4]."""
    xy = world_from_cam[:, [0, 2], 3]
    fwd = world_from_cam[:, :, 2]
    yaw = np.arctan2(fwd[:, 2], fwd[:, 0])
    return xy, yaw


def _frames_dir(src: Path) -> Path:
    for name in ("image_l", "image_0", "image_2"):
        if (src / name).is_dir():
            return src / name
    raise UserError(src, "no image_l/ (or image_0/, image_2/) folder of frames")


def convert(src: Path, out: Path, map_every: int = 2, link: bool = True) -> DatasetLayout:
    """Write the dataset directory ``out`` from a KITTI drive ``src`` (see the module docstring)."""
    src = Path(src)
    if map_every < 2:
        raise UserError("--map-every", "must be >= 2 (some frames must remain as queries)")
    frames = sorted(p for p in _frames_dir(src).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    poses = read_poses(src / "poses.txt")
    usable = frames[: len(poses)]
    if len(usable) < len(frames):
        log.warning("%d frames without a pose line skipped", len(frames) - len(usable))
    if len(usable) < map_every + 1:
        raise UserError(src, "too few frames with poses")
    xy, yaw = floor_pose(poses[: len(usable)])
    idx = np.arange(len(usable))
    is_map = idx % map_every == 0
    mi, qi = idx[is_map], idx[~is_map]
    node_edges = np.stack([np.arange(mi.size - 1), np.arange(1, mi.size)], 1)
    node, _ = nearest(xy[mi], xy[qi])
    return write_dataset(
        out,
        [usable[k] for k in mi],
        [usable[k].name for k in mi],
        xy[mi],
        yaw[mi].tolist(),
        node_edges,
        [usable[k] for k in qi],
        [usable[k].name for k in qi],
        xy[qi],
        yaw[qi].tolist(),
        node,
        (qi / FRAME_RATE_HZ).tolist(),
        link=link,
        source=f"kitti {src}",
        view_t=(mi / FRAME_RATE_HZ).tolist(),
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pipeline.replay.sources.kitti", description=__doc__.splitlines()[0])
    p.add_argument("src", type=Path, help="KITTI drive folder (image_l/ + poses.txt)")
    p.add_argument("out", type=Path, help="dataset directory to write")
    p.add_argument("--map-every", type=int, default=2, help="every k-th frame goes into the map")
    p.add_argument("--copy", action="store_true", help="copy images instead of hard-linking")
    args = p.parse_args(argv)
    return run_cli(lambda: print(convert(args.src, args.out, args.map_every, not args.copy).root))


if __name__ == "__main__":
    raise SystemExit(main())
