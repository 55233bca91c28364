"""The verified likelihood (pipeline.replay.verified; methods bpl-verify, vpr-verify)."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
from PIL import Image

from pipeline.artifacts import RunLayout, read_json, read_meta, read_table, write_table
from pipeline.config import LocalizeConfig, build_config
from pipeline.errors import UserError
from pipeline.mapping import build
from pipeline.replay import localize, verified
from pipeline.replay.baselines import VPRLocalizer, make_localizer, method_config
from pipeline.replay.bpl import BPLFilter
from pipeline.replay.sources import folder_csv
from pipeline.replay.transition import TransitionModel


def test_log_bonus_by_hand() -> None:
    inl = np.array([[0, 10, 40], [3, 6, 0]])
    got = verified.log_bonus(inl, weight=10.0, min_inliers=15)
    # row 0: the best (40) earns the full weight; row 1: its best (6) is under 15, so 6 / 15 of it
    np.testing.assert_allclose(got, [[0.0, 2.5, 10.0], [2.0, 4.0, 0.0]])
    with pytest.raises(UserError, match="verify_weight"):
        verified.log_bonus(inl, weight=-1.0, min_inliers=15)
    with pytest.raises(UserError, match="verify_min_inliers"):
        verified.log_bonus(inl, weight=1.0, min_inliers=0)


def _map(n: int = 30, dim: int = 16, seed: int = 0) -> tuple[np.ndarray, TransitionModel]:
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, dim)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    i = np.arange(n - 1)
    return z, TransitionModel.from_edges(n, i, i + 1, hops=2)


@pytest.mark.parametrize("shortlist", [0, 5])
def test_bonus_adds_to_the_log_likelihood_at_its_vertices(shortlist: int) -> None:
    z, tm = _map()
    cfg = LocalizeConfig(shortlist=shortlist)
    flt = BPLFilter(tm, z, cfg)
    q = z[3] + 0.1 * z[4]
    q /= np.linalg.norm(q)
    d = ((z - q) ** 2).sum(1)
    far = int(np.argmax(d))  # never in a top-5 shortlist: the bonus makes it exact there too
    bonus = (np.array([3, far]), np.array([1.5, 4.0]))
    plain, lam = flt.log_likelihood(q)
    plain = plain.copy()
    with_bonus, _ = flt.log_likelihood(q, bonus=bonus)
    assert lam == cfg.lambda_fixed
    assert with_bonus[3] == pytest.approx(plain[3] + 1.5)
    assert with_bonus[far] == pytest.approx(-lam * d[far] + 4.0, rel=1e-5)
    others = np.setdiff1d(np.arange(z.shape[0]), [3, far])
    np.testing.assert_allclose(with_bonus[others], plain[others])


@pytest.mark.parametrize("belief_support", [0, 8])
def test_a_strong_bonus_moves_the_estimate(belief_support: int) -> None:
    z, tm = _map()
    cfg = LocalizeConfig(shortlist=5 if belief_support else 0, belief_support=belief_support)
    q = z[3]
    plain = BPLFilter(tm, z, cfg).update(q)
    assert plain.estimate == 3
    moved = BPLFilter(tm, z, cfg).update(q, (np.array([20]), np.array([100.0])))
    assert moved.estimate == 20
    vpr = VPRLocalizer(z, cfg)
    assert vpr.update(q).estimate == 3
    assert vpr.update(q, (np.array([20, 3]), np.array([100.0, 0.0]))).estimate == 20


def test_verify_methods_and_their_limits() -> None:
    cfg = LocalizeConfig()
    assert cfg.verify_top == 0
    assert method_config("bpl-verify", cfg).verify_top == 10
    assert method_config("vpr-verify-pyr2", cfg).query_pyramid == 2
    assert method_config("bpl-verify", dataclasses.replace(cfg, verify_top=4)).verify_top == 4
    with pytest.raises(UserError, match="BPL and VPR only"):
        make_localizer("seq", dataclasses.replace(cfg, verify_top=5), None)  # type: ignore[arg-type]


SCENES = ("astronaut", "camera", "chelsea", "page", "coins", "hubble_deep_field", "immunohistochemistry", "clock")


def _scene(name: str, size: tuple[int, int] = (192, 144)) -> np.ndarray:
    """One of scikit-image's sample photos (shipped in the package) as [H x W x 3] uint8."""
    from skimage import data, transform

    img = getattr(data, name)()
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    out = transform.resize(img[..., :3], (size[1], size[0]), anti_aliasing=True, preserve_range=True)
    return out.astype(np.uint8)


@pytest.fixture(scope="module")
def photo_map(tmp_path_factory):
    """A real map: eight photos of different scenes along a line (folder + CSV adapter with its map-view stream),
    built with the fast preset."""
    root = tmp_path_factory.mktemp("verified")
    photos = root / "photos"
    photos.mkdir()
    rows = ["file,x_m,y_m,yaw_rad"]
    for k, name in enumerate(SCENES):
        Image.fromarray(_scene(name)).save(photos / f"p{k}.png")
        rows.append(f"p{k}.png,{2.0 * k},0,0")
    (root / "map.csv").write_text("\n".join(rows) + "\n")
    ds = folder_csv.convert(photos, root / "map.csv", root / "ds", query_csv=root / "map.csv", map_views=True)
    cfg = build_config("fast", {"features": {"max_keypoints": 256}, "descriptors": {"vocabulary_size": 8}})
    run = RunLayout(root / "run")
    build.main(cfg, ds.root, run.root)
    return ds, run


def test_verified_replay_on_a_real_map(photo_map) -> None:
    ds, run = photo_map
    stream = ds.stream("view")
    cfg = LocalizeConfig(verify_top=4)
    outs = {m: localize.main(cfg, run, stream, "rot+crop", m) for m in ("vpr", "vpr-verify", "bpl-verify")}
    cache = run.localization_dir / "queries" / "view-rot+crop-verify4.parquet"
    t = read_table(cache, "verified_queries").to_pydict()
    assert t["frame"] == list(range(8))
    assert all(len(c) == 4 and len(n) == 4 for c, n in zip(t["candidates"], t["inliers"]))
    # a map view is a crop of the vertex's own photo: whenever that photo is a candidate, it
    # verifies with more inliers than any other candidate
    own = {k: row.index(k) for k, row in enumerate(t["candidates"]) if k in row}
    assert len(own) >= 7
    for k, pos in own.items():
        n = t["inliers"][k]
        assert n[pos] == max(n) > 0, (k, t["candidates"][k], n)
    acc = {m: read_json(p.with_suffix(".json"))["accuracy"] for m, p in outs.items()}
    assert acc["vpr-verify"] >= acc["vpr"] and acc["vpr-verify"] >= 7 / 8, acc
    assert acc["bpl-verify"] >= 7 / 8, acc
    summary = read_json(outs["vpr-verify"].with_suffix(".json"))
    assert summary["verify_s_per_frame"] is not None and summary["verify_s_per_frame"] > 0
    # every method of a stream + condition reads the one cache: not verified again
    stamp = read_meta(cache)["created_at"]
    localize.main(cfg, run, stream, "rot+crop", "bpl-verify-pyr2")
    assert read_meta(cache)["created_at"] == stamp


def test_missing_map_features_name_the_file(photo_map, tmp_path) -> None:
    import shutil

    ds, run = photo_map
    copy = RunLayout(tmp_path / "run")
    shutil.copytree(run.root, copy.root, ignore=shutil.ignore_patterns("localization"))
    shutil.rmtree(copy.features_dir)
    with pytest.raises(UserError, match="local features of map image"):
        localize.main(LocalizeConfig(), copy, ds.stream("view"), "rotation", "vpr-verify")


def test_predicted_top_ranks_the_prediction() -> None:
    z, tm = _map()
    flt = BPLFilter(tm, z, LocalizeConfig())
    flt.update(z[10])
    pred = tm.predict(flt._b)
    top = flt.predicted_top(4)
    assert top.size == 4 and 10 in top
    np.testing.assert_array_equal(top, np.argsort(-pred, kind="stable")[:4])
    assert np.all(np.diff(pred[top]) <= 0)  # most first
    assert flt.predicted_top(1000).size == z.shape[0]


def test_guided_methods_and_their_limits() -> None:
    cfg = LocalizeConfig()
    assert cfg.verify_guided == 0
    g = method_config("bpl-verify-guided", cfg)
    assert (g.verify_top, g.verify_guided) == (10, 5)
    with pytest.raises(UserError, match="BPL only"):
        make_localizer("vpr", dataclasses.replace(cfg, verify_top=5, verify_guided=2), None)  # type: ignore[arg-type]
    with pytest.raises(UserError, match="verify_top > 0"):
        make_localizer("bpl", dataclasses.replace(cfg, verify_guided=2), None)  # type: ignore[arg-type]
    with pytest.raises(UserError, match="dense belief"):
        make_localizer("bpl", dataclasses.replace(cfg, verify_top=5, verify_guided=2, belief_support=4), None)  # type: ignore[arg-type]


def test_guided_replay_verifies_the_predicted_vertices(photo_map) -> None:
    ds, run = photo_map
    stream = ds.stream("view")
    cfg = LocalizeConfig(verify_top=1, verify_guided=2)
    out = localize.main(cfg, run, stream, "rot+crop", "bpl-verify-guided")
    summary = read_json(out.with_suffix(".json"))
    assert summary["accuracy"] >= 7 / 8, summary["accuracy"]
    assert 0 < summary["verify_guided_per_frame"] <= 2
    near = read_table(
        run.localization_dir / "queries" / "view-rot+crop-verify1.parquet", "verified_queries"
    ).to_pydict()
    cache = run.localization_dir / "queries" / "view-rot+crop-verify-extra.parquet"
    extra = read_table(cache, "verified_queries").to_pydict()
    assert extra["frame"] == list(range(8))
    counted = 0
    for k in range(8):
        assert len(extra["candidates"][k]) == len(extra["inliers"][k]) <= 2
        assert near["candidates"][k][0] not in extra["candidates"][k]  # only what the nearest missed
        counted += len(extra["candidates"][k])
    assert counted == round(summary["verify_guided_per_frame"] * 8)
    # a replay with another weight reads the counts back: nothing is verified again
    stamp = read_meta(cache)["created_at"]
    localize.main(dataclasses.replace(cfg, verify_weight=50.0), run, stream, "rot+crop", "bpl-verify-guided")
    assert read_meta(cache)["created_at"] == stamp


def test_guided_replay_computes_the_nearest_counts_once(photo_map) -> None:
    """With no cached counts for the nearest, the guided replay computes them from the same
    extracted features as its own candidates, and writes the cache bpl-verify then reads: the
    counts equal those of the batch verification."""
    from pipeline.replay.driver import replay_inputs
    from pipeline.replay.verified import nearest_candidates, verified_inliers

    ds, run = photo_map
    stream = ds.stream("view")
    cfg = LocalizeConfig(verify_top=2, verify_guided=2)
    cache = run.localization_dir / "queries" / "view-rot+gauss-verify2.parquet"
    assert not cache.exists()
    out = localize.main(cfg, run, stream, "rot+gauss", "bpl-verify-guided")
    summary = read_json(out.with_suffix(".json"))
    assert summary["verify_s_per_frame"] is not None and summary["verify_s_per_frame"] > 0
    shared = read_table(cache, "verified_queries").to_pydict()
    assert shared["frame"] == list(range(8))
    stamp = read_meta(cache)["created_at"]
    localize.main(cfg, run, stream, "rot+gauss", "bpl-verify")  # reads the cache the guided replay wrote
    assert read_meta(cache)["created_at"] == stamp
    inp = replay_inputs(cfg, run, stream, "rot+gauss", "bpl-verify-guided")
    cand = nearest_candidates(inp.queries, inp.map, 2, cfg.distance)
    np.testing.assert_array_equal(np.asarray(shared["candidates"]), inp.map.vertex_ids[cand])
    cache.unlink()
    batch, _ = verified_inliers(inp.map, stream, inp.stream["file"], "rot+gauss", cfg.seed, cand)
    np.testing.assert_array_equal(batch, np.asarray(shared["inliers"]))


def test_bass_replay_on_a_recorded_stream(photo_map, tmp_path) -> None:
    """`navigate --stream`: which subgoal BASS would pick and when it would replan, one row per frame."""
    from pipeline.config import NavigateConfig
    from pipeline.replay.navigation import replay_stream

    ds, built = photo_map
    # the photos are of different scenes (no verified edge): give a copy of the map the chain
    # 0-1-...-7 of the line they were placed on, so that BASS has a path to plan
    run = RunLayout(tmp_path / "run")
    shutil.copytree(built.root, run.root, symlinks=True)
    write_table(
        run.edges,
        "edges",
        {
            "i": np.arange(7, dtype=np.int32),
            "j": np.arange(1, 8, dtype=np.int32),
            "weight": np.full(7, 50.0),
            "kind": ["msf"] * 7,
        },
    )
    goal = ds.images_dir / "p7.png"
    out = replay_stream(NavigateConfig(), LocalizeConfig(), run, ds.stream("view"), goal, tmp_path / "bass.parquet")
    t = read_table(out, "bass_replay").to_pandas()
    ids = set(read_table(run.images, "images", columns=["image_id"]).column("image_id").to_pylist())
    assert t["frame"].tolist() == list(range(8))
    assert read_meta(out)["extra"]["goal_vertex"] == 7  # the goal photo is the map's own p7
    assert bool(t["replanned"].iloc[0]) and t["reason"].iloc[0] == "start"
    assert set(t["map_vertex"]) <= ids and set(t["subgoal"]) <= ids
    assert set(t["reason"]) <= {"", "start", "off-path", "far-from-subgoal", "low-mass", "no-path"}
    assert (t["map_vertex"] == t["frame"]).sum() >= 6  # the view of photo k localizes at vertex k
    assert bool(t["done"].iloc[-1]) and t["goal_prob"].iloc[-1] > 0.5  # standing at the goal's view
    assert not t["done"].iloc[:4].any()  # ... and not at the far end of the line
    assert (t["path_hops"] >= 0).all()
