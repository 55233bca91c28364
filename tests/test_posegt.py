"""Ground truth from poses: the distance-and-angle rule, KITTI / CSV / COLMAP inputs, evaluate on top."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.artifacts import DatasetLayout, RunLayout, read_json, read_table, write_table
from pipeline.config import EvaluateConfig
from pipeline.errors import UserError
from pipeline.evaluate import main as evaluate_main
from pipeline.evaluate import posegt


def _rot_y(deg: float) -> np.ndarray:
    """world_from_cam rotation of a camera yawed by ``deg`` about the KITTI y (down) axis."""
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


# cameras in KITTI's frame (x right, y down, z forward): centre, yaw about -y
CAMS = [
    ((0, 0, 0), 0),  # 0
    ((1, 0, 0), 0),  # 1: 1 m from 0, same direction -> overlaps 0
    ((0, 0, 2), 180),  # 2: 2 m from 0 but looking back -> no overlap with anything
    ((10, 0, 0), 0),  # 3: too far from everything
    ((2, 0, 0), 45),  # 4: 2 m from 0 and 1 m from 1, 45 degrees -> overlaps 0 and 1
    ((0, 0, 3), 0),  # 5: exactly 3 m from 0 (the rule is strict) -> no overlap
]
EXPECTED = [(0, 1), (0, 4), (1, 4)]


def _poses() -> np.ndarray:
    out = []
    for c, yaw in CAMS:
        out.append(np.concatenate([_rot_y(yaw), np.asarray(c, float)[:, None]], axis=1))
    return np.asarray(out)


def test_from_poses_rule() -> None:
    T = _poses()
    i, j = posegt.from_poses(T[:, :, 3], T[:, :, 2], EvaluateConfig(pose_max_distance_m=3.0, pose_max_angle_deg=60.0))
    assert list(zip(i.tolist(), j.tolist())) == EXPECTED
    i, j = posegt.from_poses(T[:, :, 3], T[:, :, 2], EvaluateConfig(pose_max_distance_m=3.0, pose_max_angle_deg=30.0))
    assert list(zip(i.tolist(), j.tolist())) == [(0, 1)]
    none = posegt.from_poses(np.zeros((1, 3)), np.ones((1, 3)), EvaluateConfig())
    assert none[0].size == 0


def test_from_poses_matches_brute_force_random() -> None:
    rng = np.random.default_rng(0)
    c = rng.uniform(0, 10, size=(120, 3))
    v = rng.normal(size=(120, 3))
    cfg = EvaluateConfig(pose_max_distance_m=2.5, pose_max_angle_deg=70.0)
    i, j = posegt.from_poses(c, v, cfg)
    vn = v / np.linalg.norm(v, axis=1, keepdims=True)
    brute = [
        (a, b)
        for a in range(120)
        for b in range(a + 1, 120)
        if np.linalg.norm(c[a] - c[b]) < 2.5 and np.degrees(np.arccos(np.clip(vn[a] @ vn[b], -1, 1))) < 70.0
    ]
    assert list(zip(i.tolist(), j.tolist())) == brute


def _write_kitti(src: Path) -> None:
    (src / "image_l").mkdir(parents=True)
    for k in range(len(CAMS)):
        Image.fromarray(np.full((8, 12), 40 * k, dtype=np.uint8)).save(src / "image_l" / f"{k:06d}.png")
    T = _poses()
    (src / "poses.txt").write_text("\n".join(" ".join(f"{x:.9e}" for x in t.ravel()) for t in T) + "\n")


def test_main_kitti_writes_a_dataset_that_evaluate_reads(tmp_path: Path) -> None:
    src, out = tmp_path / "kitti", tmp_path / "ds"
    _write_kitti(src)
    posegt.main_kitti(src, out, EvaluateConfig())
    gt = DatasetLayout(out)
    imgs = read_table(gt.images, "dataset_images").to_pydict()
    assert imgs["file"] == [f"{k:06d}.png" for k in range(6)]
    assert imgs["node_id"] == list(range(6))
    # floor frame: x_m = KITTI x, y_m = KITTI z (forward), z up = -y
    assert np.allclose(imgs["x_m"], [c[0] for c, _ in CAMS], atol=1e-9)
    assert np.allclose(imgs["y_m"], [c[2] for c, _ in CAMS], atol=1e-9)
    # yaw: a camera looking along +z (forward) has heading +90 degrees in the floor frame
    assert imgs["yaw_rad"][0] == pytest.approx(np.pi / 2)
    assert imgs["yaw_rad"][4] == pytest.approx(np.pi / 4)  # rotated 45 degrees towards +x
    edges = read_table(gt.gt_edges, "gt_edges").to_pydict()
    assert list(zip(edges["node_a"], edges["node_b"])) == EXPECTED
    assert edges["geodesic_m"][0] == pytest.approx(1.0)
    assert (out / "images" / "000003.png").is_file()
    assert read_json(out / "posegt.json")["pairs"] == 3
    # a run built from OUT/images is evaluated without code changes
    run = RunLayout(tmp_path / "run")
    write_table(
        run.images,
        "images",
        {
            "image_id": list(range(6)),
            "path": imgs["file"],
            "sha256": ["0" * 64] * 6,
            "width": [12] * 6,
            "height": [8] * 6,
            "status": ["ok"] * 6,
            "reason": [None] * 6,
            "duplicate_of": [None] * 6,
        },
    )
    write_table(run.edges, "edges", {"i": [0, 2], "j": [1, 3], "weight": [50.0, 20.0], "kind": ["msf", "msf"]})
    ev = read_json(evaluate_main(EvaluateConfig(), run, gt))
    assert (ev["image"]["tp"], ev["image"]["fp"], ev["image"]["fn"]) == (1, 1, 2)
    assert ev["image"]["tn"] == 15 - 4
    assert ev["node"]["tp"] == 1  # one image per node: both levels agree


def test_main_kitti_errors(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="not found"):
        posegt.main_kitti(tmp_path / "nope", tmp_path / "out", EvaluateConfig())
    src = tmp_path / "k"
    _write_kitti(src)
    (src / "poses.txt").write_text("1 2 3\n")
    with pytest.raises(UserError, match="12 numbers"):
        posegt.main_kitti(src, tmp_path / "out", EvaluateConfig())


def test_main_csv_cam_from_world(tmp_path: Path) -> None:
    from scipy.spatial.transform import Rotation

    images = tmp_path / "photos"
    images.mkdir()
    T = _poses()
    lines = ["file,fx,fy,cx,cy,qw,qx,qy,qz,tx,ty,tz"]
    for k, t in enumerate(T):
        Image.fromarray(np.zeros((4, 4), dtype=np.uint8)).save(images / f"p{k}.jpg")
        R_cw = t[:, :3].T
        t_cw = -R_cw @ t[:, 3]
        qx, qy, qz, qw = Rotation.from_matrix(R_cw).as_quat()
        lines.append(f"p{k}.jpg,100,100,2,2,{qw},{qx},{qy},{qz},{t_cw[0]},{t_cw[1]},{t_cw[2]}")
    (tmp_path / "poses.csv").write_text("\n".join(lines) + "\n")
    out = posegt.main_csv(tmp_path / "poses.csv", images, tmp_path / "ds", EvaluateConfig())
    edges = read_table(DatasetLayout(out).gt_edges, "gt_edges").to_pydict()
    assert list(zip(edges["node_a"], edges["node_b"])) == EXPECTED
    (tmp_path / "bad.csv").write_text("file,fx\np0.jpg,1\n")
    with pytest.raises(UserError, match="missing column"):
        posegt.main_csv(tmp_path / "bad.csv", images, tmp_path / "ds2", EvaluateConfig())


def test_main_colmap_with_covisibility(tmp_path: Path) -> None:
    import pycolmap

    images = tmp_path / "photos"
    images.mkdir()
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="SIMPLE_PINHOLE", width=8, height=8, params=[10.0, 4.0, 4.0], camera_id=1)
    )
    T = _poses()
    for k, t in enumerate(T):
        Image.fromarray(np.zeros((8, 8), dtype=np.uint8)).save(images / f"c{k}.png")
        R_cw = t[:, :3].T
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R_cw), -R_cw @ t[:, 3])
        kp = np.tile([[4.0, 4.0]], (3, 1))
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"c{k}.png", keypoints=kp, camera_id=1, image_id=k + 1), pose
        )
    # images 0 and 1 share 3 points, 1 and 4 share 1 point, 0 and 4 none
    for p in range(3):
        track = pycolmap.Track()
        track.add_element(1, p)
        track.add_element(2, p)
        if p == 0:
            track.add_element(5, p)
        rec.add_point3D(np.array([0.5, 0.0, 5.0]), track)
    model = tmp_path / "model"
    model.mkdir()
    rec.write(str(model))
    out = posegt.main_colmap(model, images, tmp_path / "ds", EvaluateConfig())
    edges = read_table(DatasetLayout(out).gt_edges, "gt_edges").to_pydict()
    assert list(zip(edges["node_a"], edges["node_b"])) == EXPECTED
    out2 = posegt.main_colmap(model, images, tmp_path / "ds2", EvaluateConfig(), min_shared_points=2)
    edges = read_table(DatasetLayout(out2).gt_edges, "gt_edges").to_pydict()
    assert list(zip(edges["node_a"], edges["node_b"])) == [(0, 1)]


def test_shared_point_pairs() -> None:
    i, j, n = posegt.shared_point_pairs([np.array([0, 2, 1]), np.array([2, 0]), np.array([3])], 4)
    assert list(zip(i.tolist(), j.tolist(), n.tolist())) == [(0, 1, 1), (0, 2, 2), (1, 2, 1)]


def test_posegt_command_line(tmp_path: Path, cli) -> None:
    src, out = tmp_path / "kitti", tmp_path / "ds"
    _write_kitti(src)
    res = cli("posegt", "kitti", str(src), "--out", str(out), "--set", "evaluate.pose_max_distance_m=100")
    assert res.returncode == 0, res.stderr
    assert read_json(out / "posegt.json")["config"]["pose_max_distance_m"] == 100.0
    res = cli("posegt", "csv", str(tmp_path / "poses.csv"), "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and "--images" in res.stderr
