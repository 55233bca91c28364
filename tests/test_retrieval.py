"""Radius and top-k retrieval against brute force (the brute force N x N lives only in the test)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.artifacts import write_json
from pipeline.mapping.retrieve import degree_stats, radius_pairs, topk_pairs


@pytest.fixture
def x() -> np.ndarray:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 8)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def brute(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x[:, None] - x[None], axis=2)


def as_set(a, b) -> set[tuple[int, int]]:
    return set(zip(a.tolist(), b.tolist()))


@pytest.mark.parametrize("index", ["flat", "hnsw"])
def test_radius_equals_brute_force(x: np.ndarray, index: str) -> None:
    d = brute(x)
    r = float(np.quantile(d[np.triu_indices(50, 1)], 0.2))
    a, b, dist = radius_pairs(x, r, max_per_image=0 if index == "flat" else 49, index=index)
    ii, jj = np.nonzero(np.triu(d <= r, 1))
    assert as_set(a, b) == as_set(ii, jj)
    assert np.all(a < b)
    np.testing.assert_allclose(dist, d[a, b], atol=1e-5)
    assert len(as_set(a, b)) == len(a)  # deduplicated
    assert list(zip(a, b)) == sorted(zip(a, b))


def test_radius_is_inclusive_at_the_boundary(x: np.ndarray) -> None:
    d = brute(x)
    r = float(d[3, 7])
    a, b, _ = radius_pairs(x, r)
    assert (3, 7) in as_set(a, b)


def test_cap_per_image_keeps_nearest_and_union(x: np.ndarray) -> None:
    d = brute(x)
    np.fill_diagonal(d, np.inf)
    r, cap = 1.2, 3
    expected = set()
    for q in range(50):
        nb = [j for j in np.argsort(d[q], kind="stable") if d[q, j] <= r][:cap]
        expected |= {(min(q, j), max(q, j)) for j in nb}
    a, b, _ = radius_pairs(x, r, max_per_image=cap)
    assert as_set(a, b) == expected
    deg = degree_stats(50, a, b)
    assert deg["min"] <= cap <= deg["max"]  # union of both directions: some images exceed the cap


def test_topk_union(x: np.ndarray) -> None:
    d = brute(x)
    np.fill_diagonal(d, np.inf)
    expected = set()
    for q in range(50):
        expected |= {(min(q, j), max(q, j)) for j in np.argsort(d[q], kind="stable")[:2]}
    a, b, _ = topk_pairs(x, 2)
    assert as_set(a, b) == expected


def test_selection_and_distances_are_the_exact_numpy_ones() -> None:
    """Ties in the exact distance are broken by index, the same with 1 or 2 FAISS threads."""
    import faiss

    from pipeline.mapping.retrieve import exact_distances

    rng = np.random.default_rng(3)
    v = rng.normal(size=(400, 64)).astype(np.float32)
    x = np.concatenate([v, v[:100]])  # exact duplicates: many neighbours at identical distances
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    r = float(np.quantile(brute(x[:60])[np.triu_indices(60, 1)], 0.3))
    out, before = {}, faiss.omp_get_max_threads()
    try:
        for threads in (1, 2):
            faiss.omp_set_num_threads(threads)
            out[threads] = (radius_pairs(x, r, max_per_image=3), topk_pairs(x, 4))
    finally:
        faiss.omp_set_num_threads(before)
    for (a1, b1, d1), (a2, b2, d2) in zip(out[1], out[2]):
        assert np.array_equal(a1, a2) and np.array_equal(b1, b2) and np.array_equal(d1, d2)
        assert np.array_equal(d1, exact_distances(x, a1, b1))  # stored = numpy's fixed-order distance
    d = out[1][0][2]
    assert np.all(d <= r * (1 + 1e-5))


def test_stage_uses_calibrated_radius(tmp_path: Path) -> None:
    from pipeline.config import build_config
    from pipeline.mapping import retrieve
    from tests.test_verify import table, warped_images, write_run

    cfg = build_config("sift", {"retrieval": {"max_per_image": 1, "exhaustive_below": 0}})
    run = write_run(tmp_path, cfg, warped_images(per_group=3))
    write_json(run.calibration, {"tau": 20.0, "d_vpr": 0.2})
    retrieve.main(cfg, run)
    c = table(run.candidates, "candidates")
    assert len(c) > 0 and (c["i"] < c["j"]).all() and (c["distance"] <= 0.2 + 1e-6).all()
    assert (c["j"] // 3 == c["i"] // 3).all()  # only images of the same picture are within the radius
    write_json(run.calibration, {"tau": 20.0, "d_vpr": 2.0})
    wide = build_config("sift", {"retrieval": {"max_per_image": 0, "exhaustive_below": 0}})
    retrieve.main(wide, run)
    assert len(table(run.candidates, "candidates")) == 9 * 8 // 2
    meta = json.loads(__import__("pyarrow.parquet", fromlist=["x"]).read_schema(run.candidates).metadata[b"ulvn"])
    assert meta["extra"]["per_image"]["max"] == 8


def test_min_per_image_keeps_nearest_beyond_a_tight_radius(tmp_path: Path) -> None:
    from pipeline.config import build_config
    from pipeline.mapping import retrieve
    from tests.test_verify import table, warped_images, write_run

    cfg = build_config("sift", {"retrieval": {"min_per_image": 2, "exhaustive_below": 0}})
    run = write_run(tmp_path, cfg, warped_images(per_group=3))
    write_json(run.calibration, {"tau": 20.0, "d_vpr": 1e-6})  # a radius that holds nothing
    retrieve.main(cfg, run)
    c = table(run.candidates, "candidates")
    deg = np.bincount(np.concatenate([c["i"], c["j"]]), minlength=9)
    assert (deg >= 2).all() and len(c) <= 9 * 2
    paper = build_config("sift", {"retrieval": {"min_per_image": 0, "exhaustive_below": 0}})
    retrieve.main(paper, run)
    assert len(table(run.candidates, "candidates")) == 0


def test_load_descriptors_reads_row_groups_into_one_array(tmp_path: Path) -> None:
    """Three row groups of a shuffled table with rejected images: the rows, filtered and ordered by id
    or by path, equal what an eager read of the whole table gives."""
    import pyarrow.parquet as pq

    from pipeline.artifacts import RunLayout, write_table
    from pipeline.mapping.retrieve import load_descriptors

    n, dim = 230_000, 4
    rng = np.random.default_rng(0)
    ids = rng.permutation(n).astype(np.int32)
    desc = rng.normal(size=(n, dim)).astype(np.float32)
    run = RunLayout(tmp_path)
    write_table(run.descriptors, "descriptors", {"image_id": ids, "descriptor": desc})
    status = np.where(rng.random(n) < 0.1, "rejected", "ok")
    names = [f"p{v:07d}.jpg" for v in rng.permutation(n)]  # path order differs from id order
    rows = {"image_id": np.arange(n, dtype=np.int32), "path": names, "sha256": names, "status": status.tolist()}
    rows |= {"width": np.ones(n, np.int32), "height": np.ones(n, np.int32), "reason": [None] * n}
    write_table(run.images, "images", {**rows, "duplicate_of": [None] * n})
    assert pq.ParquetFile(run.descriptors).num_row_groups == 3
    ok = status[ids] == "ok"
    by_id = np.argsort(ids[ok], kind="stable")
    got_ids, got = load_descriptors(run)
    np.testing.assert_array_equal(got_ids, ids[ok][by_id])
    np.testing.assert_array_equal(got, desc[ok][by_id])
    rank = np.array([names[i] for i in got_ids])
    by_path = np.argsort(rank, kind="stable")
    got_ids2, got2 = load_descriptors(run, path_order=True)
    np.testing.assert_array_equal(got_ids2, got_ids[by_path])
    np.testing.assert_array_equal(got2, got[by_path])
    all_ids, everything = load_descriptors(run, ok_only=False)
    np.testing.assert_array_equal(all_ids, np.arange(n))
    np.testing.assert_array_equal(everything, desc[np.argsort(ids)])
    assert got.flags.c_contiguous and got.dtype == np.float32
