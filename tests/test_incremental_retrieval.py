"""Incremental exact retrieval (issue 30): stored neighbour lists brought up to date after adds, content
changes, removals and renames give the lists and candidates.parquet a fresh search gives, while only
the new images are searched against all (real FAISS searches, real RUN tables)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.artifacts import RunLayout, read_meta, read_table, write_json, write_table
from pipeline.config import build_config
from pipeline.mapping import neighbours, retrieve

D = 8


def _pool(seed: int, n: int = 300) -> np.ndarray:
    """Unit descriptors with many exact duplicates (ties the lists must order by path)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, D)).astype(np.float32)
    v[rng.integers(0, n, n // 6)] = v[rng.integers(0, n, n // 6)]
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _firsts(lists: neighbours.Lists, keys, take: int) -> dict[int, list[tuple[int, float]]]:
    out: dict[int, list[tuple[int, float]]] = {keys[r][0]: [] for r in range(len(keys))}
    for q, c, d in zip(lists.q, lists.c, lists.d):
        out[keys[q][0]].append((keys[c][0], float(d)))
    return {k: v[:take] for k, v in out.items()}


def _stored(lists: neighbours.Lists, keys) -> dict:
    return {"keys": keys, "q": lists.q, "c": lists.c, "d": lists.d, "complete": lists.complete, "length": lists.length}


def _night(rng, items, pool, next_id):
    """One night's changes: removals, additions (new ids), a content change, a rename."""
    items = list(items)
    for _ in range(min(int(rng.integers(0, len(items) // 3 + 1)), len(items) - 1)):
        items.pop(int(rng.integers(0, len(items))))
    for _ in range(int(rng.integers(0, 15))):
        name = f"p{int(rng.integers(0, 9999)):04d}-{next_id}"
        items.append((next_id, f"sha{next_id}", name, pool[int(rng.integers(0, len(pool)))]))
        next_id += 1
    if rng.random() < 0.5:
        k = int(rng.integers(0, len(items)))
        i, sha, path, _ = items[k]
        items[k] = (i, sha + "-changed", path, pool[int(rng.integers(0, len(pool)))])
    if rng.random() < 0.5:
        k = int(rng.integers(0, len(items)))
        i, sha, path, v = items[k]
        items[k] = (i, sha, "renamed/" + path, v)
    return items, next_id


def test_updated_lists_are_the_lists_a_fresh_search_gives():
    totals = {"re_searched": 0, "against_new": 0, "removed": 0}
    for trial in range(60):
        rng = np.random.default_rng(trial)
        pool = _pool(trial)
        needed = int(rng.integers(1, 9))
        n0 = int(rng.integers(1, 50))
        items = [(i, f"sha{i}", f"p{int(rng.integers(0, 9999)):04d}-{i}", pool[i]) for i in range(n0)]
        next_id, stored = n0, None
        for night in range(4):
            if night:
                items, next_id = _night(rng, items, pool, next_id)
            items.sort(key=lambda t: t[2])
            keys = [(i, sha, path) for i, sha, path, _ in items]
            x = np.stack([t[3] for t in items])
            got, stats = neighbours.update(x, keys, needed, stored)
            want, _ = neighbours.update(x, keys, needed, None)
            full_got, full_want = _firsts(got, keys, 10**6), _firsts(want, keys, 10**6)
            for k, lst in full_got.items():  # every stored list is an exact prefix of the fresh one ...
                assert lst == full_want[k][: len(lst)], (trial, night, k)
                assert len(lst) >= min(needed, len(keys) - 1)  # ... long enough for what retrieval takes
            assert _firsts(got, keys, needed) == _firsts(want, keys, needed)
            for key in totals:
                totals[key] += stats[key]
            stored = _stored(got, keys)
    # the cases the bounds exist for happened: lists searched again, merges, removals
    assert totals["re_searched"] > 0 and totals["against_new"] > 0 and totals["removed"] > 0


# ------------------------------------------------------------------------ the retrieval stage
def _write_run(run: Path, items, pool: np.ndarray, d_vpr: float) -> RunLayout:
    lay = RunLayout(run)
    run.mkdir(parents=True, exist_ok=True)
    items = sorted(items, key=lambda t: t[2])
    write_table(
        lay.images,
        "images",
        {
            "image_id": [t[0] for t in items],
            "path": [t[2] for t in items],
            "sha256": [t[1] for t in items],
            "width": [64] * len(items),
            "height": [48] * len(items),
            "status": ["ok"] * len(items),
            "reason": [None] * len(items),
            "duplicate_of": [None] * len(items),
        },
    )
    by_id = sorted(items)
    write_table(
        lay.descriptors,
        "descriptors",
        {"image_id": np.array([t[0] for t in by_id], np.int32), "descriptor": np.stack([pool[t[3]] for t in by_id])},
        config_hash="descriptor-settings",
        extra={"encoder_fingerprint": "vocabulary-bytes"},
    )
    write_json(lay.calibration, {"tau": 10.0, "d_vpr": d_vpr})
    return lay


def _candidates(lay: RunLayout) -> pd.DataFrame:
    """candidates.parquet keyed on paths (ids differ between a grown RUN and a fresh one)."""
    t = read_table(lay.candidates, "candidates").to_pandas()
    img = read_table(lay.images, "images").to_pandas()
    path = dict(zip(img["image_id"], img["path"]))
    a, b = t["i"].map(path), t["j"].map(path)
    t["a"], t["b"] = np.where(a < b, a, b), np.where(a < b, b, a)
    return t.drop(columns=["i", "j"]).sort_values(["a", "b"]).reset_index(drop=True)


@pytest.mark.parametrize("mode", ["radius", "topk"])
def test_a_grown_run_retrieves_the_candidates_of_a_fresh_one(tmp_path, mode):
    pool = _pool(7, 400)
    cfg = build_config("fast", {"retrieval": {"mode": mode, "exhaustive_below": 0, "k": 5, "index": "flat"}})
    items = [(i, f"sha{i}", f"img{i:03d}.jpg", i) for i in range(120)]
    lay = _write_run(tmp_path / "grown", items, pool, d_vpr=0.9)
    retrieve.main(cfg, lay)
    first = read_meta(lay.candidates)["extra"]["search"]["lists"]
    assert first["searched"] == 120 and first["against_new"] == 0

    items = [t for t in items if t[0] % 17 != 3]  # removed
    items += [(200 + k, f"sha{200 + k}", f"a{k:02d}.jpg", 150 + k) for k in range(6)]  # added, sort first
    items[10] = (items[10][0], "sha-changed", items[10][2], 300)  # changed content, same id
    items[20] = (items[20][0], items[20][1], "moved/" + items[20][2], items[20][3])  # renamed
    lay = _write_run(tmp_path / "grown", items, pool, d_vpr=0.9)
    retrieve.main(cfg, lay)
    night = read_meta(lay.candidates)["extra"]["search"]["lists"]
    assert night["searched"] == 6 + 1 + 1  # the new, the changed and the renamed image only ...
    assert night["against_new"] == len(items) - 8  # ... the others against those 8
    assert night["removed"] == 7 + 2  # 7 removed, plus the old keys of the changed and renamed images

    fresh = [(k, sha, path, v) for k, (_, sha, path, v) in enumerate(sorted(items, key=lambda t: t[2]))]
    full = _write_run(tmp_path / "full", fresh, pool, d_vpr=0.9)
    retrieve.main(cfg, full)
    pd.testing.assert_frame_equal(_candidates(lay), _candidates(full), check_exact=True)
    assert len(_candidates(full)) > len(items)


def _first_build(tmp_path: Path, seed: int, images: int, d_vpr: float):
    """The first retrieval of ``images`` images on ``tmp_path/run``: (config, pool, items, layout)."""
    pool = _pool(seed, 2 * images + 20)
    cfg = build_config("fast", {"retrieval": {"exhaustive_below": 0, "index": "flat"}})
    items = [(i, f"sha{i}", f"img{i:03d}.jpg", i) for i in range(images)]
    lay = _write_run(tmp_path / "run", items, pool, d_vpr=d_vpr)
    retrieve.main(cfg, lay)
    return cfg, pool, items, lay


def test_a_new_radius_reuses_the_lists_without_searching(tmp_path):
    cfg, _, _, lay = _first_build(tmp_path, seed=3, images=80, d_vpr=0.8)
    write_json(lay.calibration, {"tau": 10.0, "d_vpr": 1.1})  # recalibrated
    retrieve.main(cfg, lay)
    lists = read_meta(lay.candidates)["extra"]["search"]["lists"]
    assert lists["searched"] == 0 and lists["against_new"] == 0
    other = tmp_path / "fresh"
    shutil.copytree(tmp_path / "run", other)
    RunLayout(other).neighbours.unlink()
    retrieve.main(cfg, RunLayout(other))
    pd.testing.assert_frame_equal(_candidates(lay), _candidates(RunLayout(other)), check_exact=True)


def test_lists_of_other_descriptor_settings_are_not_reused(tmp_path):
    cfg, pool, items, lay = _first_build(tmp_path, seed=4, images=40, d_vpr=0.9)
    other = [(i, sha, path, v + 50) for i, sha, path, v in items]  # same images, other descriptors
    lay = _write_run(tmp_path / "run", other, pool, d_vpr=0.9)
    t = read_table(lay.descriptors, "descriptors")
    write_table(lay.descriptors, "descriptors", t, config_hash="other-settings", extra={"encoder_fingerprint": "x"})
    retrieve.main(cfg, lay)
    assert read_meta(lay.candidates)["extra"]["search"]["lists"]["searched"] == 40
