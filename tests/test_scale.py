"""Issue 31: retrieval index chosen by N, approximate recall logged, sampled calibration, PCA-whitening."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.config import CalibrationConfig, RetrievalConfig
from pipeline.errors import UserError
from pipeline.mapping import calibrate
from pipeline.mapping.retrieve import _retrieve, choose_index, degree_stats, radius_pairs


def planted(n: int = 3000, dim: int = 32, route: int = 100, rho: float = 0.9, seed: int = 0) -> np.ndarray:
    """Unit rows on routes of ``route`` images: neighbours along a route are near (AR(1) place signal)."""
    rng = np.random.default_rng(seed)
    x = np.empty((n, dim), np.float32)
    for r in range(0, n, route):
        p = rng.normal(size=dim)
        for t in range(r, min(n, r + route)):
            p = rho * p + np.sqrt(1 - rho * rho) * rng.normal(size=dim)
            x[t] = p + 0.5 * rng.normal(size=dim)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def oracle(route: int = 100, overlap: int = 3):
    """Synthetic verifier: images <= overlap apart on one route get many inliers, others 0."""

    def match(pairs: pd.DataFrame) -> pd.DataFrame:
        i, j = pairs["i"].to_numpy(), pairs["j"].to_numpy()
        gap = np.abs(i - j)
        inl = np.where((i // route == j // route) & (gap <= overlap), 100 // np.maximum(gap, 1), 0)
        return pd.DataFrame({"num_matches": 2 * inl, "inliers": inl})

    return match


# ------------------------------------------------------------------------------------- retrieval
def test_index_choice_by_n() -> None:
    assert choose_index(10, "auto", exact_max_images=100) == "flat"
    assert choose_index(100, "auto", exact_max_images=100) == "flat"
    assert choose_index(101, "auto", exact_max_images=100) == "hnsw"
    assert choose_index(101, "auto", exact_max_images=100, approximate="ivf") == "ivf"
    assert choose_index(101, RetrievalConfig().index, 100, RetrievalConfig().approximate) == "hnsw"
    assert choose_index(10**6, "flat") == "flat" and choose_index(5, "hnsw") == "hnsw"
    assert choose_index(RetrievalConfig().exact_max_images, RetrievalConfig().index) == "flat"
    with pytest.raises(UserError, match=r"retrieval\.index"):
        choose_index(10, "annoy")
    with pytest.raises(UserError, match=r"retrieval\.approximate"):
        choose_index(10, "auto", approximate="lsh")


@pytest.mark.parametrize("approximate", ["ivf", "hnsw"])
def test_approximate_index_above_threshold_logs_recall_against_exact(caplog, approximate: str) -> None:
    x = planted()
    rc = RetrievalConfig(exact_max_images=1000, approximate=approximate, recall_sample=300)
    with caplog.at_level(logging.INFO, logger="pipeline.mapping.retrieve"):
        a, b, _, what, _, search = _retrieve(x, rc, 1.0)
    assert search["index"] == approximate and f"index {approximate}" in what
    assert search["sample"] == 300 and search["exact_neighbours"] > 0
    assert 0.9 <= search["recall"] <= 1.0
    logged = [r.getMessage() for r in caplog.records if "recall" in r.getMessage()]
    assert logged and f"{search['recall']:.4f}" in logged[0] and "300 sampled images" in logged[0]
    # the recall measured on the sample is the recall of the kept pairs against the exact index
    ea, eb, _, _, _, exact = _retrieve(x, replace(rc, index="flat"), 1.0)
    assert exact["index"] == "flat" and "recall" not in exact
    got, want = set(zip(a.tolist(), b.tolist())), set(zip(ea.tolist(), eb.tolist()))
    assert len(got & want) / len(want) >= 0.9


def test_hnsw_search_and_construction_breadth_come_from_the_config() -> None:
    from pipeline.mapping.retrieve import _build_index

    x = planted(n=1500)
    index = _build_index(x, "hnsw", 17, ef_search=160, ef_construction=80)
    assert (index.hnsw.efSearch, index.hnsw.efConstruction) == (160, 80)
    assert _build_index(x, "hnsw", 17).hnsw.efSearch == 64  # 0 = max(64, 2 k)
    narrow = RetrievalConfig(exact_max_images=100, approximate="hnsw", recall_sample=500, hnsw_ef_search=1)
    wide = replace(narrow, hnsw_ef_search=400, hnsw_ef_construction=200)
    low, high = _retrieve(x, narrow, 1.0)[5], _retrieve(x, wide, 1.0)[5]
    assert high["recall"] >= low["recall"] and high["recall"] >= 0.99


def test_cap_bounds_output_even_at_the_fallback_radius() -> None:
    x = planted(n=2000)
    n, cap = len(x), 4
    for index in ("flat", "ivf", "hnsw"):
        a, b, _ = radius_pairs(x, CalibrationConfig().fallback_d_vpr, max_per_image=cap, index=index)
        assert 0 < len(a) <= n * cap  # the radius 1.7 holds nearly every pair; the cap holds the output
        assert degree_stats(n, a, b)["mean"] <= 2 * cap
    with pytest.raises(UserError, match="max_per_image"):
        radius_pairs(x, 1.7, max_per_image=0, index="ivf")


def test_exact_index_is_unchanged_below_threshold() -> None:
    """auto below exact_max_images gives the flat index's pairs, bit for bit."""
    x = planted(n=800)
    rc = RetrievalConfig()
    a, b, d, _, _, search = _retrieve(x, rc, 0.9)
    fa, fb, fd, _, _, _ = _retrieve(x, replace(rc, index="flat"), 0.9)
    assert search["index"] == "flat"
    assert np.array_equal(a, fa) and np.array_equal(b, fb) and np.array_equal(d, fd)


# ----------------------------------------------------------------------------------- calibration
def test_sample_targets_are_nearest_plus_random_and_grow_as_supersets() -> None:
    x = planted(n=1000)
    ids = np.arange(1000, 2000)
    small = calibrate.sample_targets(ids, x, 1500, 40, 0.5, seed=3)
    big = calibrate.sample_targets(ids, x, 1500, 160, 0.5, seed=3)
    assert len(small) == 40 and len(big) == 160 and set(small) <= set(big)
    assert 500 not in small  # never the anchor itself
    nearest = np.argsort(np.linalg.norm(x - x[500], axis=1), kind="stable")[1:21]
    assert set(nearest) <= set(small)
    assert np.array_equal(small, calibrate.sample_targets(ids, x, 1500, 40, 0.5, seed=3))  # seeded
    assert len(calibrate.sample_targets(ids, x, 1500, 0, 0.5)) == 999  # 0 = every other image


def test_sampled_calibration_matches_full_and_records_the_sample() -> None:
    x = planted(n=3000)
    ids = np.arange(3000)
    full_cc = CalibrationConfig()  # 3000 <= sample_above: every image
    cc = replace(full_cc, sample_above=1000, sample_size=200)
    anchors = list(calibrate.choose_anchors(ids, x, cc))
    full = calibrate.anchor_pool(ids, x, anchors, full_cc, oracle())
    sampled = calibrate.anchor_pool(ids, x, anchors, cc, oracle())
    assert len(full) == 2 * 2999 and len(sampled) == 2 * 200
    th_full = calibrate.derive_thresholds(full["inliers"].to_numpy(), full["distance"].to_numpy(), full_cc)
    th = calibrate.derive_thresholds(sampled["inliers"].to_numpy(), sampled["distance"].to_numpy(), cc)
    assert not th["fallback_used"] and not th_full["fallback_used"]
    assert th["tau"] == th_full["tau"] and th["d_vpr"] == pytest.approx(th_full["d_vpr"], abs=1e-6)
    rec = calibrate.sampling_record(cc, 3000, sampled)
    assert rec["sampled"] and rec["sample_size"] == 200 and sorted(rec["pairs_per_anchor"].values()) == [200, 200]
    assert not calibrate.sampling_record(full_cc, 3000, full)["sampled"]


def test_degenerate_sample_is_widened_and_says_so(caplog) -> None:
    x = planted(n=3000)
    ids = np.arange(3000)
    # no nearest share: a random sample of 20 images per anchor holds no overlap of it (2-means degenerate)
    cc = CalibrationConfig(sample_above=1000, sample_size=20, sample_nearest=0.0)
    with caplog.at_level(logging.WARNING, logger="pipeline.mapping.calibrate"):
        pool = calibrate.anchor_pool(ids, x, [0, 1500], cc, oracle())
    widened = [r.getMessage() for r in caplog.records if "widening" in r.getMessage()]
    assert widened and "sample of 20 images per anchor gave no clustering" in widened[0]
    assert len(pool) > 2 * 20 and not pool.duplicated(["anchor", "image_id"]).any()
    th = calibrate.derive_thresholds(pool["inliers"].to_numpy(), pool["distance"].to_numpy(), cc)
    assert not th["fallback_used"]


def test_too_few_samples_fall_back_and_say_so() -> None:
    x = planted(n=12, route=100)
    ids = np.arange(12)
    cc = CalibrationConfig(min_cluster_size=8)
    pool = calibrate.anchor_pool(ids, x, [0], cc, oracle())
    th = calibrate.derive_thresholds(pool["inliers"].to_numpy(), pool["distance"].to_numpy(), cc)
    assert th["fallback_used"] and "too few samples" in th["fallback_reason"]
    assert th["tau"] == cc.fallback_tau and th["d_vpr"] == cc.fallback_d_vpr


# ----------------------------------------------------------------------------------- whitening
def test_whitening_is_deterministic_stored_and_round_trips(tmp_path: Path) -> None:
    from pipeline.artifacts import read_meta
    from pipeline.mapping.descriptors.whiten import Whitening, fit_sample, fit_whitening

    rng = np.random.default_rng(0)
    x = (rng.normal(size=(300, 16)) @ rng.normal(size=(16, 128))).astype(np.float32)
    w1, w2 = fit_whitening(x, 12), fit_whitening(x, 12)
    assert np.array_equal(w1.matrix, w2.matrix) and np.array_equal(w1.bias, w2.bias)
    y = w1.apply(x)
    np.testing.assert_allclose(y.mean(axis=0), 0, atol=1e-3)
    var = y.var(axis=0)
    np.testing.assert_allclose(var / var.mean(), 1, rtol=1e-2)  # whitened: equal variance per dim
    path = w1.save(tmp_path / "w.parquet", "key-1")
    assert read_meta(path)["table"] == "whitening" and read_meta(path)["extra"]["dim_out"] == 12
    back = Whitening.load(path, "key-1")
    assert back is not None and np.array_equal(back.matrix, w1.matrix) and np.array_equal(back.apply(x), y)
    assert Whitening.load(path, "key-2") is None
    assert np.array_equal(fit_sample(10, 20, 0), np.arange(10))
    s = fit_sample(1000, 50, 0)
    assert len(s) == 50 and np.array_equal(s, fit_sample(1000, 50, 0)) and np.all(np.diff(s) > 0)


def test_stage_and_query_encoder_apply_the_stored_projection(tmp_path: Path) -> None:
    from pipeline.mapping.descriptors import QueryEncoder, main
    from pipeline.mapping.features import load_image
    from pipeline.mapping.features import main as features_main
    from tests.test_descriptors import make_run, read_descriptors, small_cfg, views

    cfg = small_cfg(pca_dim=3)
    imgs = views()
    run = make_run(tmp_path, {f"{k}.png": im for k, im in enumerate(imgs)}, cfg)
    features_main(cfg, run)
    main(cfg, run)
    assert run.vocabulary.with_suffix(".whitening.parquet").is_file()
    _, desc = read_descriptors(run)
    assert desc.shape == (5, 3)
    enc = QueryEncoder(run)
    rgb, _ = load_image(tmp_path / "images" / "1.png", 0)
    assert enc.dim == 3
    np.testing.assert_allclose(enc.encode(rgb), desc[1], atol=1e-5)


def test_calibration_stage_records_its_sample(tmp_path: Path) -> None:
    """The stage matches each anchor against the sample only and says so in calibration.json."""
    import json

    from pipeline.mapping.calibrate import main as calibrate_main
    from tests.test_verify import mnn_cfg, table, warped_images, write_run

    imgs = warped_images(per_group=4)  # 12 images
    base = mnn_cfg()
    cfg = replace(base, calibration=replace(base.calibration, sample_above=5, sample_size=6, attempts=1))
    run = write_run(tmp_path, cfg, imgs)
    calibrate_main(cfg, run)
    c = json.loads(run.calibration.read_text())
    s = table(run.calibration_samples, "calibration_samples")
    assert c["sampling"]["sampled"] and c["sampling"]["sample_size"] == 6 and c["sampling"]["images"] == 12
    per_anchor = s.groupby("anchor").size()
    assert per_anchor.to_dict() == {int(k): v for k, v in c["sampling"]["pairs_per_anchor"].items()}
    assert not c["fallback_used"] and (per_anchor == 6).all()  # 6 of the 11 other images per anchor, not all
    assert len(s) == c["num_samples"]
