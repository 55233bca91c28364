"""Ground truth from camera poses, for real collections: which image pairs truly overlap.

Rule (documented in docs/evaluation.md): images ``a`` and ``b`` overlap when the distance between
their camera centres is below ``cfg.pose_max_distance_m`` **and** the angle between their optical
axes is below ``cfg.pose_max_angle_deg``. For a COLMAP model an optional co-visibility test adds
the condition that the two images observe at least ``min_shared_points`` common 3D points (the
model's triangulated depth stands in for a frustum test). The radius part is a
``scipy.spatial.cKDTree.query_pairs`` search, so no N x N distance matrix is formed.

The result is written as a dataset directory (the contract of DESIGN.md) in which every image is
its own node, so ``evaluate`` scores a map of a real collection without code changes::

    OUT/images/...          symlinks to (or copies of) the source photos
    OUT/images.parquet      image_id, file, node_id (= image_id), x_m, y_m, yaw_rad
    OUT/nodes.parquet       node_id, x_m, y_m, junction (False)
    OUT/gt_edges.parquet    node_a, node_b, geodesic_m (straight-line distance of the centres, m)
    OUT/posegt.json         the rule, its parameters, the source and the counts

Poses: ``world_from_cam`` is the camera-to-world transform (KITTI ``poses.txt`` rows), the camera
frame is OpenCV's (x right, y down, z forward), so the camera centre is ``world_from_cam[:, 3]``
and the optical axis ``world_from_cam[:3, 2]``. COLMAP stores ``cam_from_world`` and is inverted
explicitly. The floor plane of ``x_m, y_m`` is found from the cameras: ``up`` is minus the mean
camera y axis (cameras held upright), ``x_m`` follows the world x axis projected on the floor, and
``y_m = up x x_m`` (right-handed, z up); ``yaw_rad`` is the optical axis' heading in that plane.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import write_json, write_table
from pipeline.config import EvaluateConfig, config_hash, to_dict
from pipeline.errors import UserError

__all__ = [
    "IMAGE_SUFFIXES",
    "floor_frame",
    "from_poses",
    "main_colmap",
    "main_csv",
    "main_kitti",
    "read_kitti_poses",
    "shared_point_pairs",
    "write_dataset",
]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
_KITTI_IMAGE_DIRS = ("image_l", "image_0", "image_2", "images", "image")


def from_poses(centres: np.ndarray, axes: np.ndarray, cfg: EvaluateConfig) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping pairs (i < j) under the distance-and-angle rule.

    centres: [N x 3] camera centres in the world frame, m; axes: [N x 3] optical axes (any norm).
    Returns (i [P], j [P]) int64, sorted by (i, j).
    """
    from scipy.spatial import cKDTree

    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    if c.shape != v.shape:
        raise ValueError(f"centres {c.shape} and axes {v.shape} differ in shape")
    if c.shape[0] < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    norms = np.linalg.norm(v, axis=1, keepdims=True)
    v = v / np.where(norms > 0, norms, 1.0)
    pairs = cKDTree(c).query_pairs(cfg.pose_max_distance_m, output_type="ndarray").astype(np.int64)
    if pairs.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    i, j = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])
    dist = np.linalg.norm(c[i] - c[j], axis=1)
    cos = np.einsum("ij,ij->i", v[i], v[j])
    keep = (dist < cfg.pose_max_distance_m) & (cos > np.cos(np.deg2rad(cfg.pose_max_angle_deg)))
    i, j = i[keep], j[keep]
    order = np.lexsort((j, i))
    return i[order], j[order]


def shared_point_pairs(tracks: list[np.ndarray], n_images: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image pairs that observe common 3D points, and how many.

    tracks: one array per 3D point with the (0-based) image indices that observe it.
    Returns (i [P], j [P], shared [P]) with i < j. Memory is linear in the sum of C(track length, 2).
    """
    keys: list[np.ndarray] = []
    base = np.int64(max(n_images, 1))
    for t in tracks:
        t = np.unique(np.asarray(t, dtype=np.int64))
        if t.size < 2:
            continue
        a, b = np.triu_indices(t.size, k=1)
        keys.append(t[a] * base + t[b])
    if not keys:
        z = np.zeros(0, np.int64)
        return z, z, z
    uniq, counts = np.unique(np.concatenate(keys), return_counts=True)
    return uniq // base, uniq % base, counts.astype(np.int64)


def floor_frame(world_from_cam: np.ndarray) -> np.ndarray:
    """[3 x 3] rows (e_x, e_y, up) of the floor frame of a camera set (see the module docstring).

    world_from_cam: [N x 3 x 3] (or [N x 3 x 4]) camera-to-world rotations.
    """
    R = np.asarray(world_from_cam, dtype=np.float64)[:, :3, :3]
    down = R[:, :, 1].mean(axis=0)
    if np.linalg.norm(down) < 1e-6:
        up = np.array([0.0, 0.0, 1.0])
    else:
        up = -down / np.linalg.norm(down)
    ex = np.array([1.0, 0.0, 0.0])
    ex = ex - up * (ex @ up)
    if np.linalg.norm(ex) < 1e-3:
        ex = np.array([0.0, 0.0, 1.0]) - up * up[2]
    ex /= np.linalg.norm(ex)
    ey = np.cross(up, ex)
    return np.stack([ex, ey, up])


def read_kitti_poses(path: Path) -> np.ndarray:
    """KITTI poses file: one row-major 3x4 ``world_from_cam`` per line -> [N x 3 x 4] float64."""
    path = Path(path)
    if not path.is_file():
        raise UserError(path, "poses file not found")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(x) for x in line.split()]
        except ValueError:
            raise UserError(path, f"line {lineno}: not numbers") from None
        if len(values) != 12:
            raise UserError(path, f"line {lineno}: expected 12 numbers (3x4 pose), got {len(values)}")
        rows.append(values)
    if not rows:
        raise UserError(path, "no poses")
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)


def _link_images(sources: list[Path], files: list[str], images_dir: Path) -> None:
    """Symlink each source photo to images_dir/file (copy where symlinks are not possible)."""
    images_dir.mkdir(parents=True, exist_ok=True)
    for src, rel in zip(sources, files):
        dst = images_dir / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.is_symlink() or dst.exists():
            if dst.is_symlink() and Path(os.readlink(dst)) == src.resolve():
                continue
            dst.unlink()
        try:
            dst.symlink_to(src.resolve())
        except OSError:
            shutil.copy2(src, dst)


def write_dataset(
    out: Path,
    sources: list[Path],
    files: list[str],
    world_from_cam: np.ndarray,
    cfg: EvaluateConfig,
    *,
    source: str,
    covisible: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    min_shared_points: int = 0,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write the dataset directory of a posed collection (see the module docstring); return ``out``.

    sources: [N] photo paths; files: [N] their names relative to OUT/images/;
    world_from_cam: [N x 3 x 4] camera-to-world poses; covisible: optional (i, j, shared) pairs from
    :func:`shared_point_pairs` used with ``min_shared_points``.
    """
    out = Path(out)
    T = np.asarray(world_from_cam, dtype=np.float64)
    n = len(files)
    if T.shape != (n, 3, 4):
        raise ValueError(f"world_from_cam must be [{n} x 3 x 4], got {T.shape}")
    centres = T[:, :, 3]
    axes = T[:, :, 2]
    i, j = from_poses(centres, axes, cfg)
    pose_pairs = int(i.size)
    if covisible is not None and min_shared_points > 0:
        ci, cj, shared = covisible
        strong = np.unique(ci[shared >= min_shared_points] * max(n, 1) + cj[shared >= min_shared_points])
        keep = np.isin(i * max(n, 1) + j, strong)
        i, j = i[keep], j[keep]
    frame = floor_frame(T)
    xy = centres @ frame[:2].T
    heading = axes @ frame[:2].T
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    _link_images(sources, files, out / "images")
    ids = np.arange(n, dtype=np.int32)
    cfg_hash = config_hash(cfg, {"posegt": source, "min_shared_points": min_shared_points})
    write_table(
        out / "images.parquet",
        "dataset_images",
        {"image_id": ids, "file": files, "node_id": ids, "x_m": xy[:, 0], "y_m": xy[:, 1], "yaw_rad": yaw},
        config_hash=cfg_hash,
    )
    write_table(
        out / "nodes.parquet",
        "nodes",
        {"node_id": ids, "x_m": xy[:, 0], "y_m": xy[:, 1], "junction": np.zeros(n, dtype=bool)},
        config_hash=cfg_hash,
    )
    write_table(
        out / "gt_edges.parquet",
        "gt_edges",
        {
            "node_a": i.astype(np.int32),
            "node_b": j.astype(np.int32),
            "geodesic_m": np.linalg.norm(centres[i] - centres[j], axis=1),
        },
        config_hash=cfg_hash,
    )
    summary = {
        "source": source,
        "images": n,
        "rule": "|c_a - c_b| < pose_max_distance_m and angle(axis_a, axis_b) < pose_max_angle_deg"
        + (" and shared 3D points >= min_shared_points" if covisible is not None and min_shared_points > 0 else ""),
        "config": to_dict(cfg),
        "min_shared_points": min_shared_points,
        "pairs_distance_and_angle": pose_pairs,
        "pairs": int(i.size),
        "floor_frame_rows_world": frame.tolist(),
        "geodesic_m": "straight-line distance between camera centres (no floor plan for real collections)",
        **(extra or {}),
    }
    write_json(out / "posegt.json", summary, config_hash=cfg_hash)
    log.info("pose ground truth: %d images, %d overlapping pairs -> %s", n, i.size, out)
    return out


def _list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def main_kitti(src_dir: Path, out: Path, cfg: EvaluateConfig) -> Path:
    """KITTI-style folder (poses.txt + a folder of frames named by index) -> dataset directory ``out``.

    Frames are looked up in ``image_l/``, ``image_0/``, ``image_2/``, ``images/`` or ``image/``
    (else ``src_dir`` itself). A frame named by a number uses that line of poses.txt; otherwise the
    frames in sorted order take the lines in order.
    """
    src_dir = Path(src_dir)
    if not src_dir.is_dir():
        raise UserError(src_dir, "KITTI folder not found")
    poses_path = src_dir / "poses.txt"
    poses = read_kitti_poses(poses_path)
    folder = next((src_dir / d for d in _KITTI_IMAGE_DIRS if (src_dir / d).is_dir()), src_dir)
    images = _list_images(folder)
    if not images:
        raise UserError(folder, "no image files found")
    if all(p.stem.isdigit() for p in images):
        index = [int(p.stem) for p in images]
    else:
        index = list(range(len(images)))
    if max(index) >= len(poses):
        raise UserError(poses_path, f"has {len(poses)} poses but frame index {max(index)} needs one")
    files = [p.relative_to(folder).as_posix() for p in images]
    return write_dataset(
        Path(out), images, files, poses[index], cfg, source=f"kitti:{src_dir.resolve()}", extra={"frames": index}
    )


def main_colmap(
    model_dir: Path, images_dir: Path, out: Path, cfg: EvaluateConfig, *, min_shared_points: int = 0
) -> Path:
    """A COLMAP model (read with pycolmap.Reconstruction) + its photos -> dataset directory ``out``.

    Only registered images whose file exists under ``images_dir`` are kept. With
    ``min_shared_points > 0`` a pair must also share that many triangulated 3D points.
    """
    import pycolmap

    model_dir, images_dir = Path(model_dir), Path(images_dir)
    if not model_dir.is_dir():
        raise UserError(model_dir, "COLMAP model folder not found")
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises plain RuntimeError/ValueError on unreadable models
        raise UserError(model_dir, f"not a readable COLMAP model ({exc})") from None
    items = []
    for image_id, image in rec.images.items():
        if not image.has_pose:
            continue
        path = images_dir / image.name
        if not path.is_file():
            log.warning("COLMAP image %s not found under %s (skipped)", image.name, images_dir)
            continue
        items.append((image.name, image_id, path))
    if not items:
        raise UserError(model_dir, f"no registered image of the model exists under {images_dir}")
    items.sort()
    row_of = {image_id: k for k, (_, image_id, _) in enumerate(items)}
    poses = []
    for _, image_id, _ in items:
        cam_from_world = rec.images[image_id].cam_from_world()
        poses.append(cam_from_world.inverse().matrix())
    covisible = None
    if min_shared_points > 0:
        tracks = []
        for point in rec.points3D.values():
            rows = [row_of[e.image_id] for e in point.track.elements if e.image_id in row_of]
            tracks.append(np.asarray(rows, dtype=np.int64))
        covisible = shared_point_pairs(tracks, len(items))
    return write_dataset(
        Path(out),
        [p for _, _, p in items],
        [name for name, _, _ in items],
        np.asarray(poses),
        cfg,
        source=f"colmap:{model_dir.resolve()}",
        covisible=covisible,
        min_shared_points=min_shared_points,
    )


CSV_COLUMNS = ("file", "fx", "fy", "cx", "cy", "qw", "qx", "qy", "qz", "tx", "ty", "tz")


def main_csv(csv_path: Path, images_dir: Path, out: Path, cfg: EvaluateConfig) -> Path:
    """A CSV of per-image intrinsics + extrinsics -> dataset directory ``out``.

    Columns: ``file`` (relative to images_dir), ``fx, fy, cx, cy`` (px), and ``cam_from_world`` as
    a unit quaternion ``qw, qx, qy, qz`` plus translation ``tx, ty, tz`` (m), the convention of
    COLMAP's images.txt. The intrinsics are validated and recorded in posegt.json; the overlap rule
    uses the poses only.
    """
    import pandas as pd
    from scipy.spatial.transform import Rotation

    csv_path, images_dir = Path(csv_path), Path(images_dir)
    if not csv_path.is_file():
        raise UserError(csv_path, "pose CSV not found")
    try:
        df = pd.read_csv(csv_path)
    except (ValueError, pd.errors.ParserError) as exc:
        raise UserError(csv_path, f"not a readable CSV ({exc})") from None
    missing = [c for c in CSV_COLUMNS if c not in df.columns]
    if missing:
        raise UserError(csv_path, f"missing column(s) {', '.join(missing)} (needs {', '.join(CSV_COLUMNS)})")
    df = df.sort_values("file").reset_index(drop=True)
    numeric = df[list(CSV_COLUMNS[1:])].to_numpy(dtype=np.float64)
    if not np.isfinite(numeric).all():
        raise UserError(csv_path, "non-numeric or missing pose/intrinsics values")
    sources = [images_dir / str(f) for f in df["file"]]
    absent = [str(p) for p in sources if not p.is_file()]
    if absent:
        raise UserError(absent[0], f"image listed in {csv_path.name} not found ({len(absent)} missing)")
    quat = df[["qx", "qy", "qz", "qw"]].to_numpy(dtype=np.float64)  # scipy: scalar last
    if np.any(np.linalg.norm(quat, axis=1) < 1e-9):
        raise UserError(csv_path, "zero quaternion")
    R_cw = Rotation.from_quat(quat).as_matrix()
    t_cw = df[["tx", "ty", "tz"]].to_numpy(dtype=np.float64)
    R_wc = np.transpose(R_cw, (0, 2, 1))
    centre = -np.einsum("nij,nj->ni", R_wc, t_cw)
    world_from_cam = np.concatenate([R_wc, centre[:, :, None]], axis=2)
    intr = df[["fx", "fy", "cx", "cy"]].to_numpy(dtype=np.float64)
    return write_dataset(
        Path(out),
        sources,
        [str(f) for f in df["file"]],
        world_from_cam,
        cfg,
        source=f"csv:{csv_path.resolve()}",
        extra={"intrinsics_px": {"fx_median": float(np.median(intr[:, 0])), "fy_median": float(np.median(intr[:, 1]))}},
    )
