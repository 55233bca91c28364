"""COLMAP export read back with pycolmap, and incremental mapping on a synthetic rigid scene.

The scene: random 3D points seen by cameras on an arc; each image's features are the projections
(plus noise) with a per-point random descriptor (plus noise), shuffled and mixed with clutter, so MNN +
MAGSAC verification and COLMAP's SfM see a well-posed problem without any image content.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.artifacts import RunLayout, read_table, write_json, write_table
from pipeline.config import build_config
from pipeline.errors import UserError
from pipeline.mapping.features.store import LocalFeatures

W, H, F = 640, 480, 420.0


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def scene_run(
    root: Path,
    n_cams: int = 6,
    known_camera: bool = True,
    seed: int = 0,
    graph: dict | None = None,
    exif_35mm: float | None = None,
) -> tuple[RunLayout, object]:
    """A run directory holding the scene's features; ``exif_35mm`` writes JPEGs with that EXIF focal."""
    from PIL import Image

    g = {"fixed_tau": 15, "msf": False, **(graph or {})}
    cfg = build_config("sift", {"verify": {"workers": 1, "chunk_size": 8}, "graph": g})
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(-2, 2, 400), rng.uniform(-1.5, 1.5, 400), rng.uniform(5, 8, 400)]
    desc = rng.normal(size=(400, 32))
    dataset = root / "dataset"
    img_dir = dataset / "images"
    img_dir.mkdir(parents=True)
    if known_camera:
        (dataset / "camera.json").write_text(
            json.dumps({"width": W, "height": H, "fx": F, "fy": F, "cx": W / 2, "cy": H / 2})
        )
    run = RunLayout(root / "run")
    run.root.mkdir()
    run.run_json.write_text(json.dumps({"images_root": str(img_dir), "dataset_root": str(dataset)}))
    from pipeline.mapping.matching import feature_store

    store = feature_store(cfg, run.features_dir)
    rows: dict[str, list] = {
        k: [] for k in ("image_id", "path", "sha256", "width", "height", "status", "reason", "duplicate_of")
    }
    for k in range(n_cams):
        a = np.radians(-12 + 24 * k / max(n_cams - 1, 1))
        centre = np.array([6.5 * np.sin(a), 0.0, 6.5 - 6.5 * np.cos(a)])  # on a circle around the point cloud
        R = rot_y(-a)  # cam_from_world rotation, looking at the cloud centre
        pc = (pts - centre) @ R.T
        uv = F * pc[:, :2] / pc[:, 2:3] + np.array([W / 2, H / 2])
        vis = (pc[:, 2] > 0) & (uv[:, 0] > 1) & (uv[:, 0] < W - 1) & (uv[:, 1] > 1) & (uv[:, 1] < H - 1)
        kp = uv[vis] + rng.normal(scale=0.3, size=(vis.sum(), 2))
        d = desc[vis] + 0.05 * rng.normal(size=(vis.sum(), 32))
        clutter = 60
        kp = np.r_[kp, rng.uniform([0, 0], [W, H], (clutter, 2))]
        d = np.r_[d, rng.normal(size=(clutter, 32))]
        order = rng.permutation(len(kp))
        kp, d = kp[order].astype(np.float32), d[order]
        d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
        picture = Image.fromarray(np.full((H, W, 3), 40 * k % 255, np.uint8))
        if exif_35mm is None:
            name = f"cam_{k:02d}.png"
            picture.save(img_dir / name)
        else:
            name = f"cam_{k:02d}.jpg"
            exif = Image.Exif()
            exif.get_ifd(0x8769)[0xA405] = int(exif_35mm)  # FocalLengthIn35mmFilm
            picture.save(img_dir / name, exif=exif)
        sha = hashlib.sha256((img_dir / name).read_bytes()).hexdigest()
        store.write(sha, LocalFeatures(kp, np.ones(len(kp), np.float32), d, (W, H), (W, H), "sift"))
        for key, v in zip(rows, (k, name, sha, W, H, "ok", None, None)):
            rows[key].append(v)
    write_table(run.images, "images", rows)
    g = np.ones((n_cams, 8), np.float32) / np.sqrt(8)
    write_table(run.descriptors, "descriptors", {"image_id": np.arange(n_cams, dtype=np.int32), "descriptor": g})
    ii, jj = np.triu_indices(n_cams, 1)
    write_table(
        run.candidates,
        "candidates",
        {"i": ii.astype(np.int32), "j": jj.astype(np.int32), "distance": np.zeros(len(ii), np.float32)},
    )
    write_json(run.calibration, {"tau": 15.0, "d_vpr": 1.0})
    return run, cfg


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory):
    from pipeline.mapping import export, prune, verify

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    run, cfg = scene_run(tmp_path_factory.mktemp("colmap"))
    verify.main(cfg, run)
    prune.main(cfg, run)
    export.main(cfg, run)
    return run, cfg


def test_database_reads_back(exported) -> None:
    import pycolmap

    run, cfg = exported
    edges = read_table(run.edges, "edges").to_pandas()
    assert len(edges) == 15
    db = pycolmap.Database.open(str(run.colmap_db))
    try:
        assert db.num_images() == 6 and db.num_frames() == 6 and db.num_rigs() >= 1
        assert db.num_cameras() == 1  # camera.json: one shared camera with a prior focal
        cam = db.read_all_cameras()[0]
        assert cam.has_prior_focal_length and cam.focal_length_x == pytest.approx(F)
        images = {im.name: im.image_id for im in db.read_all_images()}
        from pipeline.mapping.matching import feature_store

        store = feature_store(cfg, run.features_dir)
        meta = read_table(run.images, "images").to_pandas()
        for name, sha in zip(meta["path"], meta["sha256"]):
            kp = db.read_keypoints(images[name])
            np.testing.assert_allclose(kp[:, :2], store.read(sha).keypoints, atol=1e-4)
        assert db.num_matched_image_pairs() == 15 and db.num_verified_image_pairs() == 15
        ver = read_table(run.verified, "verified").to_pandas()
        a, b = images["cam_00.png"], images["cam_01.png"]
        m = db.read_matches(a, b)
        assert len(m) == int(ver.loc[(ver["i"] == 0) & (ver["j"] == 1), "inliers"].iloc[0])
        geom = db.read_two_view_geometry(a, b)
        assert len(geom.inlier_matches) > 100
    finally:
        db.close()


def test_incremental_mapping_registers_images(exported) -> None:
    from pipeline.mapping import export

    run, _ = exported
    export.reconstruct(run)
    summary = json.loads((run.sparse_dir / "summary.json").read_text())
    assert summary["registered_images"] >= 3
    assert summary["points"] > 100 and summary["mean_reprojection_error_px"] < 2.0
    # one mapper thread (the default) is repeatable: bundle adjustment sums in a fixed order
    export.reconstruct(run)
    again = json.loads((run.sparse_dir / "summary.json").read_text())
    assert again.pop("_meta")["created_at"] and summary.pop("_meta")  # provenance differs in time only
    assert again == summary
    with pytest.raises(UserError, match="--threads"):
        export.reconstruct(run, threads=0)


def test_unknown_camera_gives_one_camera_per_image(tmp_path: Path) -> None:
    import pycolmap

    from pipeline.mapping import export, prune, verify

    run, cfg = scene_run(tmp_path, n_cams=3, known_camera=False)
    verify.main(cfg, run)
    prune.main(cfg, run)
    # drop the stored matches: the export matches the pairs again from the feature store
    for p in run.verify_chunks.rglob("*.npz"):
        p.unlink()
    export.main(cfg, run)
    db = pycolmap.Database.open(str(run.colmap_db))
    try:
        cams = db.read_all_cameras()
        assert len(cams) == 3 and not any(c.has_prior_focal_length for c in cams)
        assert db.num_verified_image_pairs() == 3
    finally:
        db.close()
    stamp = json.loads((run.colmap_dir / "export.json").read_text())
    assert stamp["rematched_pairs"] == 3


@pytest.mark.slow
@pytest.mark.shared_data
def test_sacre_coeur_real_photos(tmp_path: Path) -> None:
    """Optional: SIFT + MNN + MAGSAC + COLMAP on the real photos in ../shared/data (skipped when absent)."""
    import cv2

    from tests.test_verify import sift_features

    src = (
        Path(os.environ.get("ULVN_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
        / "sacre_coeur"
    )
    files = sorted(src.glob("*.jpg"))
    if len(files) < 5:
        pytest.skip("../shared/data/sacre_coeur is not available")
    from pipeline.mapping import export, prune, verify
    from pipeline.mapping.matching import feature_store

    cfg = build_config(
        "sift", {"verify": {"workers": 1, "mnn_max_ratio": 0.95}, "graph": {"fixed_tau": 20, "msf": False}}
    )
    run = RunLayout(tmp_path / "run")
    run.root.mkdir()
    run.run_json.write_text(json.dumps({"images_root": str(src), "dataset_root": None}))
    store = feature_store(cfg, run.features_dir)
    rows: dict[str, list] = {
        k: [] for k in ("image_id", "path", "sha256", "width", "height", "status", "reason", "duplicate_of")
    }
    for k, p in enumerate(files):
        img = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
        sha = hashlib.sha256(p.read_bytes()).hexdigest()
        store.write(sha, sift_features(img, n=2000))
        for key, v in zip(rows, (k, p.name, sha, img.shape[1], img.shape[0], "ok", None, None)):
            rows[key].append(v)
    write_table(run.images, "images", rows)
    ii, jj = np.triu_indices(len(files), 1)
    write_table(
        run.candidates,
        "candidates",
        pd.DataFrame(
            {"i": ii.astype(np.int32), "j": jj.astype(np.int32), "distance": np.zeros(len(ii), np.float32)}
        ).to_dict("list"),
    )
    verify.main(cfg, run)
    prune.main(cfg, run)
    export.main(cfg, run)
    export.reconstruct(run)
    summary = json.loads((run.sparse_dir / "summary.json").read_text())
    assert summary["registered_images"] >= 3


def forward_drive_run(root: Path, n_cams: int = 8, step: float = 0.3) -> RunLayout:
    """A COLMAP database of a camera driving straight ahead (KITTI-like: far points, no sideways motion).

    Exact projections (plus 0.3 px noise) of 1,500 points 15-60 m ahead, matched between frames one and
    two apart, with the two-view geometry the export writes. Every pair's triangulation angle is a few
    degrees and its motion is along the optical axis: COLMAP's default initial-pair limits reject it.
    """
    import pycolmap

    from pipeline.mapping import export

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-6, 6, 1500), rng.uniform(-3, 3, 1500), rng.uniform(15, 60, 1500)]
    run = RunLayout(root / "run")
    run.colmap_dir.mkdir(parents=True)
    (root / "images").mkdir()
    run.run_json.write_text(json.dumps({"images_root": str(root / "images")}))
    db = pycolmap.Database.open(str(run.colmap_db))
    try:
        cam = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[F, F, W / 2, H / 2])
        cam.has_prior_focal_length = True
        cam.camera_id = db.write_camera(cam)
        rig = pycolmap.Rig()
        rig.add_ref_sensor(cam.sensor_id)
        rig_id = db.write_rig(rig)
        ids, kps, seen = [], [], []
        for c in range(n_cams):
            p = pts - np.array([0.0, 0.0, step * c])
            uv = F * p[:, :2] / p[:, 2:3] + [W / 2, H / 2]
            seen.append((uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H))
            kps.append(uv + rng.normal(0, 0.3, uv.shape))
            ids.append(db.write_image(pycolmap.Image(name=f"{c:03d}.png", camera_id=cam.camera_id)))
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(pycolmap.data_t(sensor_id=cam.sensor_id, id=ids[-1]))
            db.write_frame(frame)
            db.write_keypoints(ids[-1], kps[-1].astype(np.float32))
        for a in range(n_cams):
            for b in range(a + 1, min(n_cams, a + 3)):
                both = np.flatnonzero(seen[a] & seen[b])
                m = np.c_[both, both]
                db.write_matches(ids[a], ids[b], m.astype(np.uint32))
                db.write_two_view_geometry(ids[a], ids[b], export._geometry(cam, kps[a], cam, kps[b], m))
    finally:
        db.close()
    return run


def test_forward_motion_maps_with_the_relaxed_initial_pair(tmp_path: Path) -> None:
    from pipeline.config import ReconstructConfig
    from pipeline.mapping import export

    run = forward_drive_run(tmp_path)
    export.reconstruct(run, cfg=ReconstructConfig(relaxed_init=False))
    plain = json.loads((run.sparse_dir / "summary.json").read_text())
    assert plain["initialization"] == "default" and plain["registered_images"] < 4  # COLMAP's limits: no map
    export.reconstruct(run)  # default config: a second try with the relaxed limits, kept as it registers more
    relaxed = json.loads((run.sparse_dir / "summary.json").read_text())
    assert relaxed["initialization"] == "relaxed" and relaxed["registered_images"] == 8
    assert relaxed["registered_per_try"] == {"default": plain["registered_images"], "relaxed": 8}
    assert relaxed["points"] > 500 and relaxed["mean_reprojection_error_px"] < 1.0
    assert not (run.sparse_dir.parent / "sparse.relaxed").exists()
    with pytest.raises(UserError, match="relaxed_below"):
        export.reconstruct(run, cfg=ReconstructConfig(relaxed_below=1.5))


def test_streamed_export_writes_what_the_eager_pieces_give(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The export streams the pairs chunk by chunk (here chunks hold pairs in shuffled order) with a
    two-image keypoint LRU; for every exported pair the database holds the inliers ``load_matches``
    gives and the geometry ``_geometry`` finds on the store's keypoints, and each chunk is read once."""
    from dataclasses import replace

    import pycolmap

    from pipeline.mapping import export, prune, verify
    from pipeline.mapping.matching import feature_store

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    run, cfg = scene_run(tmp_path, n_cams=7)
    cfg = replace(cfg, verify=replace(cfg.verify, chunk_size=3))
    cand = read_table(run.candidates, "candidates").to_pandas()
    verify.verify_pairs(cfg, run, cand.sample(frac=1.0, random_state=3), tag="pre-")
    verify.main(cfg, run)
    prune.main(cfg, run)
    opened: list[str] = []
    real = verify._open_chunk_matches
    monkeypatch.setattr(verify, "_open_chunk_matches", lambda p: opened.append(Path(p).name) or real(p))
    monkeypatch.setattr(export, "KEYPOINT_CACHE_IMAGES", 2)
    export.main(cfg, run)
    assert len(opened) == len(set(opened)) == 7 and opened == sorted(opened)

    pairs, _ = export.export_pairs(cfg, run)
    stored = verify.load_matches(cfg, run, pairs)
    meta = read_table(run.images, "images").to_pandas().set_index("image_id")
    store = feature_store(cfg, run.features_dir)
    db = pycolmap.Database.open(str(run.colmap_db))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        cams = {im.image_id: db.read_camera(im.camera_id) for im in db.read_all_images()}
        assert db.num_matched_image_pairs() == len(pairs) == 21
        for i, j in zip(pairs["i"], pairs["j"]):
            a, b = ids[meta.loc[i, "path"]], ids[meta.loc[j, "path"]]
            m, mask = stored[(i, j)]
            inl = m.astype(np.int64)[mask]
            np.testing.assert_array_equal(db.read_matches(a, b), inl)
            kp = [np.asarray(store.read(meta.loc[k, "sha256"]).keypoints, np.float64) for k in (i, j)]
            want = export._geometry(cams[a], kp[0], cams[b], kp[1], inl)
            got = db.read_two_view_geometry(a, b)
            assert int(got.config) == int(want.config)
            np.testing.assert_array_equal(got.inlier_matches, want.inlier_matches)
    finally:
        db.close()
