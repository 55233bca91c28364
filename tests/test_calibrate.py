"""Calibration of tau and d_VPR: synthetic inlier distributions, fallbacks, anchors, the stage end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import CalibrationConfig, build_config
from pipeline.errors import UserError
from pipeline.mapping.calibrate import choose_anchors, derive_thresholds, two_means


def test_two_well_separated_groups_give_midpoint_tau_and_max_distance() -> None:
    rng = np.random.default_rng(0)
    low = rng.integers(0, 12, 40)
    high = rng.integers(80, 200, 10)
    d_low = rng.uniform(0.9, 1.4, 40)
    d_high = rng.uniform(0.2, 0.6, 10)
    th = derive_thresholds(np.r_[low, high], np.r_[d_low, d_high], CalibrationConfig())
    assert not th["fallback_used"]
    assert th["tau"] == pytest.approx((high.min() + low.max()) / 2)
    assert th["d_vpr"] == pytest.approx(d_high.max())
    assert th["cluster_sizes"] == {"high": 10, "low": 40}
    assert list(th["labels"]) == [0] * 40 + [1] * 10


def test_two_means_is_seeded_and_orders_centroids() -> None:
    v = np.r_[np.zeros(5), np.full(5, 100.0)]
    a = two_means(v, seed=3)
    b = two_means(v, seed=3)
    assert np.array_equal(a[0], b[0]) and np.allclose(a[1], [0, 100])


@pytest.mark.parametrize(
    ("inliers", "cc", "why"),
    [
        (np.full(20, 7), CalibrationConfig(), "same inlier count"),
        (np.r_[np.zeros(19), 90], CalibrationConfig(), "smaller than min_cluster_size"),
        (np.r_[np.zeros(10), np.ones(10)], CalibrationConfig(), "closer than min_cluster_gap"),
        (np.array([0, 50]), CalibrationConfig(), "too few samples"),
        (np.r_[np.zeros(10), np.full(10, 90)], CalibrationConfig(enabled=False), "disabled"),
    ],
)
def test_degenerate_clustering_falls_back(inliers: np.ndarray, cc: CalibrationConfig, why: str) -> None:
    th = derive_thresholds(inliers, np.linspace(0.1, 1.5, len(inliers)), cc)
    assert th["fallback_used"] and why in th["fallback_reason"]
    assert th["tau"] == 15.0 and th["d_vpr"] == 1.7


def test_high_cluster_of_anchor_copies_falls_back() -> None:
    inl = np.r_[np.zeros(10), np.full(3, 500)]
    dist = np.r_[np.full(10, 1.2), np.zeros(3)]  # the strong matches are byte-identical copies (distance 0)
    th = derive_thresholds(inl, dist, CalibrationConfig())
    assert th["fallback_used"] and "copies" in th["fallback_reason"]


def test_anchors_farthest_neighbour_matches_brute_force() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 8)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    ids = np.arange(100, 140)
    q0, qf = choose_anchors(ids, x, CalibrationConfig(anchor=117))
    assert q0 == 117
    d = np.linalg.norm(x - x[17], axis=1)
    assert qf == ids[np.argmax(d)]
    r0, _ = choose_anchors(ids, x, CalibrationConfig(seed=5))
    assert r0 == choose_anchors(ids, x, CalibrationConfig(seed=5))[0]
    from pipeline.errors import UserError

    with pytest.raises(UserError):
        choose_anchors(ids, x, CalibrationConfig(anchor=3))


def test_stage_writes_json_samples_and_plot(tmp_path: Path) -> None:
    from pipeline.mapping import calibrate
    from tests.test_verify import mnn_cfg, table, warped_images, write_run

    cfg = mnn_cfg()
    imgs = warped_images(per_group=3)
    run = write_run(tmp_path, cfg, imgs)
    calibrate.main(cfg, run)
    c = json.loads(run.calibration.read_text())
    assert c["distance_metric"] == "l2" and not c["fallback_used"] and len(c["anchors"]) == 2
    s = table(run.calibration_samples, "calibration_samples")
    assert len(s) == c["num_samples"] == 2 * (len(imgs) - 1)
    assert not ((s["anchor"] == s["image_id"]).any())
    groups = [g for g, _ in imgs]
    high = s[s["cluster"] == "high"]
    assert all(groups[a] == groups[b] for a, b in zip(high["anchor"], high["image_id"]))
    assert c["d_vpr"] == pytest.approx(float(high["distance"].max()), rel=1e-6)
    low_max, high_min = s.loc[s["cluster"] == "low", "inliers"].max(), high["inliers"].min()
    assert c["tau"] == pytest.approx((low_max + high_min) / 2)
    assert run.calibration_png.read_bytes()[:4] == b"\x89PNG"
    before = run.calibration.stat().st_mtime_ns
    calibrate.main(cfg, run)  # fresh: skipped
    assert run.calibration.stat().st_mtime_ns == before
    off = build_config("sift+no-msf-avp", {"verify": {"workers": 1}})
    calibrate.main(off, run)
    c = json.loads(run.calibration.read_text())
    assert c["fallback_used"] and c["tau"] == 15.0 and c["d_vpr"] == 1.7 and c["num_samples"] == 0
    ann = build_config("sift+topk-ann", {"verify": {"workers": 1}})
    calibrate.main(ann, run)
    c = json.loads(run.calibration.read_text())
    assert c["fallback_used"] and c["num_samples"] == 0 and "not needed" in c["fallback_reason"]


def test_log_space_split_keeps_ordinary_overlaps_in_the_high_cluster() -> None:
    """Two near-duplicates (111, 238 inliers) must not push every ordinary overlap into S_l."""
    from pipeline.config import CalibrationConfig
    from pipeline.mapping.calibrate import derive_thresholds

    inliers = np.array([0] * 60 + [1, 2] + [9, 10, 14, 15, 15, 21, 25] + [111, 238], np.float64)
    distances = np.where(inliers > 5, 1.0 + inliers / 1000.0, 1.5)
    lin = derive_thresholds(inliers, distances, CalibrationConfig(cluster_space="linear", min_cluster_size=2))
    log = derive_thresholds(inliers, distances, CalibrationConfig(cluster_space="log", min_cluster_size=2))
    assert lin["cluster_sizes"]["high"] == 2 and lin["tau"] == pytest.approx((111 + 25) / 2)
    assert log["cluster_sizes"]["high"] == 9 and log["tau"] == pytest.approx((9 + 2) / 2)
    assert log["d_vpr"] == pytest.approx(distances[inliers > 5].max())


def test_zero_inlier_pairs_can_be_left_out_of_the_clustering() -> None:
    # 0 = "too few tentative matches": 40 of them, 6 weak aliased pairs (5-9) and 4 true overlaps (60-90)
    inliers = np.r_[np.zeros(40), [5, 6, 7, 7, 8, 9], [60, 70, 80, 90]]
    dist = np.r_[np.full(40, 1.3), np.full(6, 1.2), [0.5, 0.6, 0.7, 0.8]]
    with_zeros = derive_thresholds(inliers, dist, CalibrationConfig())
    assert with_zeros["tau"] == pytest.approx((5 + 0) / 2)  # S_h = every pair with any geometry
    assert with_zeros["d_vpr"] == pytest.approx(1.2)
    nonzero = derive_thresholds(inliers, dist, CalibrationConfig(cluster_zeros=False))
    assert not nonzero["fallback_used"]
    assert nonzero["tau"] == pytest.approx((60 + 9) / 2) and nonzero["d_vpr"] == pytest.approx(0.8)
    assert nonzero["cluster_sizes"] == {"high": 4, "low": 6, "zeros_not_clustered": 40}
    assert list(nonzero["labels"]) == [0] * 46 + [1] * 4  # the zeros are labelled S_l
    assert nonzero["centroids"]["low"] == pytest.approx(7.0)


def test_too_few_nonzero_pairs_fall_back() -> None:
    inliers = np.r_[np.zeros(30), [40, 50, 60]]
    th = derive_thresholds(inliers, np.linspace(0.2, 1.4, 33), CalibrationConfig(cluster_zeros=False))
    assert th["fallback_used"] and "samples with >= 1 inlier" in th["fallback_reason"]
    assert th["tau"] == 15.0


def test_degenerate_anchors_are_retried_with_another_pair(tmp_path: Path, monkeypatch) -> None:
    from dataclasses import replace

    from pipeline.mapping import calibrate
    from tests.test_verify import mnn_cfg, table, warped_images, write_run

    imgs = warped_images(per_group=3)
    cfg = mnn_cfg()
    run = write_run(tmp_path, cfg, imgs, empty=(0, 1))  # images 0 and 1 have no keypoints
    real = calibrate.choose_anchors
    seeds = []

    def first_blank(ids, x, cc):  # the first pair drawn: the two blank images, which verify nothing
        seeds.append(cc.seed)
        return (0, 1) if len(seeds) == 1 else real(ids, x, cc)

    monkeypatch.setattr(calibrate, "choose_anchors", first_blank)
    one = replace(cfg, calibration=replace(cfg.calibration, attempts=1))
    calibrate.main(one, run)
    c = json.loads(run.calibration.read_text())
    assert c["fallback_used"] and c["attempts"] == 1 and c["anchors"] == [0, 1]  # the paper's one shot
    assert "same inlier count" in c["fallback_reason"]
    seeds.clear()
    calibrate.main(cfg, run)  # default: retried
    c = json.loads(run.calibration.read_text())
    assert not c["fallback_used"] and c["attempts"] == 2 and seeds == [0, 1]
    assert c["anchors"][:2] == [0, 1] and len(c["anchors"]) == 4
    s = table(run.calibration_samples, "calibration_samples")
    assert len(s) == c["num_samples"] == 4 * (len(imgs) - 1)  # both pairs' samples, pooled
    assert (s.loc[s["anchor"].isin([0, 1]), "inliers"] == 0).all()
    with pytest.raises(UserError, match="attempts"):
        calibrate.main(replace(cfg, calibration=replace(cfg.calibration, attempts=0, seed=5)), run)
