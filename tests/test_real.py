"""Real-photo paths (issue 33): the three COLMAP export modes, the EXIF focal prior, exhaustive retrieval below a size.

The export modes run on the synthetic rigid scene of tests/test_colmap.py (projected 3D points, so
MNN + MAGSAC and COLMAP see a well-posed problem); the EXIF test writes JPEGs with EXIF tags; the
retrieval switch runs on warped copies of scikit-image pictures (tests/test_verify.py).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.artifacts import read_meta, read_table, write_json
from pipeline.config import build_config
from tests.test_colmap import W, scene_run


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory):
    """8 cameras on an arc, verified and pruned with the MSF (no loops); tau = the 30 % quantile of the inliers."""
    from pipeline.mapping import prune, verify

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    run, cfg = scene_run(tmp_path_factory.mktemp("modes"), n_cams=8, graph={"msf": True, "loop_rule": "factor"})
    verify.main(cfg, run)
    ver = read_table(run.verified, "verified").to_pandas()
    tau = float(np.quantile(ver["inliers"], 0.3))
    cfg = dataclasses.replace(cfg, graph=dataclasses.replace(cfg.graph, fixed_tau=tau, tau_add_factor=100.0))
    prune.main(cfg, run)
    return run, cfg, ver, tau


@pytest.mark.parametrize("mode", ["edges", "above_tau", "verified"])
def test_export_modes_read_back_and_reconstruct(scene, mode: str) -> None:
    import pycolmap

    from pipeline.mapping import export

    run, cfg, ver, tau = scene
    cfg = dataclasses.replace(cfg, export=dataclasses.replace(cfg.export, pairs=mode))
    export.main(cfg, run)
    edges = read_table(run.edges, "edges").to_pandas()
    expected = {
        "edges": set(zip(edges["i"], edges["j"])),
        "above_tau": set(zip(ver.loc[ver["inliers"] > tau, "i"], ver.loc[ver["inliers"] > tau, "j"])),
        "verified": set(zip(ver.loc[ver["inliers"] >= 15, "i"], ver.loc[ver["inliers"] >= 15, "j"])),
    }[mode]
    nodes = set(edges["i"]) | set(edges["j"])
    assert (edges["kind"] == "msf").all() and len(edges) == len(nodes) - 1  # a tree, whatever the mode
    db = pycolmap.Database.open(str(run.colmap_db))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        ids = {int(Path(n).stem.split("_")[1]): k for k, n in names.items()}
        got = {(i, j) for i in ids for j in ids if i < j and db.exists_two_view_geometry(ids[i], ids[j])}
    finally:
        db.close()
    assert got == {(int(i), int(j)) for i, j in expected}
    stamp = json.loads((run.colmap_dir / "export.json").read_text())
    assert stamp["pairs_mode"] == mode and stamp["pairs"] == len(expected)
    export.reconstruct(run)
    summary = json.loads((run.sparse_dir / "summary.json").read_text())
    assert summary["registered_images"] >= 3 and summary["points"] > 100
    assert summary["mean_reprojection_error_px"] < 2.0


def test_export_modes_nest(scene) -> None:
    """edges (the tree) < above_tau < verified on this scene: each mode gives SfM more geometry."""
    from pipeline.mapping.export import export_pairs

    run, cfg, ver, _ = scene
    counts = {}
    for mode in ("edges", "above_tau", "verified"):
        c = dataclasses.replace(cfg, export=dataclasses.replace(cfg.export, pairs=mode))
        pairs, _ = export_pairs(c, run)
        counts[mode] = set(zip(pairs["i"], pairs["j"]))
    assert counts["edges"] < counts["above_tau"] < counts["verified"]
    assert len(counts["verified"]) == int((ver["inliers"] >= 15).sum())


def test_exif_focal_becomes_the_camera_prior(tmp_path: Path) -> None:
    import pycolmap

    from pipeline.mapping import export, prune, verify

    run, cfg = scene_run(tmp_path / "exif", n_cams=3, known_camera=False, exif_35mm=28)
    verify.main(cfg, run)
    prune.main(cfg, run)
    export.main(cfg, run)
    db = pycolmap.Database.open(str(run.colmap_db))
    try:
        cams = db.read_all_cameras()
    finally:
        db.close()
    assert len(cams) == 3 and all(c.has_prior_focal_length for c in cams)
    for c in cams:
        assert c.focal_length == pytest.approx(28 / 36 * W)  # 35 mm equivalent on the long side
    stamp = json.loads((run.colmap_dir / "export.json").read_text())
    assert stamp["focal_priors"]["35mm"] == 3
    # switched off: the guessed focal (1.2 x long side) without a prior
    off = dataclasses.replace(cfg, export=dataclasses.replace(cfg.export, exif_focal=False))
    export.main(off, run)
    db = pycolmap.Database.open(str(run.colmap_db))
    try:
        cams = db.read_all_cameras()
    finally:
        db.close()
    assert not any(c.has_prior_focal_length for c in cams)
    assert all(c.focal_length == pytest.approx(1.2 * W) for c in cams)


def test_exif_focal_plane_and_missing_tags(tmp_path: Path) -> None:
    from PIL import Image
    from PIL.TiffImagePlugin import IFDRational

    from pipeline.mapping.exif import exif_focal

    picture = Image.fromarray(np.zeros((300, 400, 3), np.uint8))
    exif = Image.Exif()
    sub = exif.get_ifd(0x8769)
    sub[0x920A] = IFDRational(50, 10)  # FocalLength 5 mm
    sub[0xA20E] = IFDRational(250, 1)  # FocalPlaneXResolution: 250 px per ...
    sub[0xA210] = 4  # ... mm
    sub[0xA002] = 1600  # the camera's picture was 1600 px wide, this copy is 400: a quarter
    picture.save(tmp_path / "plane.jpg", exif=exif)
    got = exif_focal(tmp_path / "plane.jpg", 400, 300)
    assert got is not None and got.source == "focal_plane"
    assert got.focal_px == pytest.approx(5 * 250 / 4)
    picture.save(tmp_path / "bare.jpg")
    assert exif_focal(tmp_path / "bare.jpg", 400, 300) is None
    absurd = Image.Exif()
    absurd.get_ifd(0x8769)[0xA405] = 5000  # a 5000 mm equivalent: not a photo's focal
    picture.save(tmp_path / "absurd.jpg", exif=absurd)
    assert exif_focal(tmp_path / "absurd.jpg", 400, 300) is None
    (tmp_path / "broken.jpg").write_bytes(b"not an image")
    assert exif_focal(tmp_path / "broken.jpg", 400, 300) is None


def test_exhaustive_below_size_switches_retrieval(tmp_path: Path) -> None:
    from pipeline.mapping import retrieve
    from tests.test_verify import table, warped_images, write_run

    base = build_config("sift", {"retrieval": {"max_per_image": 1, "exhaustive_below": 0}})
    run = write_run(tmp_path, base, warped_images(per_group=3))  # 9 images
    write_json(run.calibration, {"tau": 20.0, "d_vpr": 0.2})
    n = 9
    # at the threshold (9 images, exhaustive below 9): the calibrated radius, capped
    at = build_config("sift", {"retrieval": {"max_per_image": 1, "exhaustive_below": n}})
    retrieve.main(at, run)
    radius = table(run.candidates, "candidates")
    assert 0 < len(radius) < n * (n - 1) // 2 and (radius["distance"] <= 0.2 + 1e-6).all()
    assert read_meta(run.candidates)["extra"]["mode"] == "radius"
    # above it: every pair, whatever the radius and cap
    above = build_config("sift", {"retrieval": {"max_per_image": 1, "exhaustive_below": n + 1}})
    retrieve.main(above, run)
    every = table(run.candidates, "candidates")
    assert len(every) == n * (n - 1) // 2 and (every["i"] < every["j"]).all()
    assert (every["distance"] > 0.2).any()
    assert read_meta(run.candidates)["extra"]["mode"] == "exhaustive"
    # the switch is radius mode's only: top-k baselines keep their k
    topk = build_config("sift", {"retrieval": {"mode": "topk", "k": 1, "exhaustive_below": n + 1}})
    retrieve.main(topk, run)
    assert len(table(run.candidates, "candidates")) < n * (n - 1) // 2
