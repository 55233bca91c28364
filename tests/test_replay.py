"""Replay main, baselines, metrics, kidnapped streams and the real-stream adapters."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.artifacts import RunLayout, read_table, write_table
from pipeline.config import LocalizeConfig
from pipeline.errors import UserError
from pipeline.locks import file_lock
from pipeline.replay import driver, localize, mapdata, metrics, queries, transition
from pipeline.replay.baselines import METHODS, method_config
from pipeline.replay.sources import corridor, folder_csv, kitti
from pipeline.replay.sources.sim import make_world, write_synthetic

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    world = make_world("loop", size=30, steps=80, query_noise=2.2, seed=11, alias_share=0.3)
    run, ds = write_synthetic(world, tmp_path_factory.mktemp("syn"))
    return world, run, ds


def _summary(out: Path) -> dict:
    return json.loads(out.with_suffix(".json").read_text())


def test_main_writes_table_and_summary_and_skips_when_fresh(synthetic) -> None:
    world, run, ds = synthetic
    out = localize.main(LocalizeConfig(), run, ds.stream("walk"))
    assert out == run.localization_dir / "walk.parquet"
    t = read_table(out, "localization").to_pydict()
    assert len(t["frame"]) == 80
    assert all(len(x) == 5 for x in t["top5"])
    assert t["true_node"] == world.walk.tolist()
    assert t["correct"] == [e == n for e, n in zip(t["estimate_node"], t["true_node"])]
    s = _summary(out)
    assert s["frames"] == 80 and s["accuracy"] > 0.6
    assert s["accuracy_within_1_hop"] >= s["accuracy"]
    assert s["mean_update_ms"] > 0
    mtime = out.stat().st_mtime_ns
    localize.main(LocalizeConfig(), run, ds.stream("walk"))
    assert out.stat().st_mtime_ns == mtime  # fresh: skipped


@pytest.mark.parametrize("method", [m for m in METHODS if "-verify" not in m])  # -verify*: test_verified.py
def test_every_method_beats_chance(synthetic, method: str) -> None:
    _world, run, ds = synthetic
    out = localize.main(LocalizeConfig(), run, ds.stream("walk"), method=method)
    assert out.name == ("walk.parquet" if method == "bpl" else f"walk-{method}.parquet")
    acc = _summary(out)["accuracy"]
    assert acc > 3.0 / 30, (method, acc)  # chance is 1/30


def test_main_methods_replays_a_list_in_one_call(synthetic, tmp_path, monkeypatch) -> None:
    _world, run, ds = synthetic
    pattern = str(tmp_path / "walk__clean__{method}.parquet")
    loads = []
    real_load = mapdata.load_map
    monkeypatch.setattr(driver, "load_map", lambda *a, **k: loads.append(a) or real_load(*a, **k))
    outs = localize.main_methods(LocalizeConfig(), run, ds.stream("walk"), "clean", ["vpr", "bpl-k1"], pattern)
    assert len(loads) == 1  # the map is read once for the whole list
    monkeypatch.undo()
    assert [p.name for p in outs] == ["walk__clean__vpr.parquet", "walk__clean__bpl-k1.parquet"]
    for out, method in zip(outs, ["vpr", "bpl-k1"]):
        one = localize.main(LocalizeConfig(), run, ds.stream("walk"), method=method, out=tmp_path / f"{method}.parquet")
        assert read_table(out, "localization").to_pydict() == read_table(one, "localization").to_pydict()
    # default names without a pattern; errors before anything is replayed
    assert localize.main_methods(LocalizeConfig(), run, ds.stream("walk"), "clean", ["seq"]) == [
        run.localization_dir / "walk-seq.parquet"
    ]
    for methods, out, msg in [
        (["vpr", "magic"], pattern, "unknown method 'magic'"),
        (["vpr", "vpr"], pattern, "listed twice"),
        (["vpr", "seq"], str(tmp_path / "one.parquet"), "need '{method}'"),
        ([], None, "no method"),
    ]:
        with pytest.raises(UserError, match=msg):
            localize.main_methods(LocalizeConfig(), run, ds.stream("walk"), "clean", methods, out)
    assert not (tmp_path / "one.parquet").exists()


def test_method_configs() -> None:
    cfg = LocalizeConfig()
    assert method_config("bpl-k2", cfg).hops == 2
    assert method_config("bpl-fixed", cfg).fusion == "fixed"
    assert method_config("bpl-lambda-fixed", cfg).lambda_mode == "fixed"
    assert method_config("bpl-lambda-adaptive", cfg).lambda_mode == "adaptive"
    assert cfg.jump > 0 and method_config("bpl-nojump", cfg).jump == 0.0
    assert cfg.jump_spread == "uniform" and method_config("bpl-jump-lik", cfg).jump_spread == "likelihood"
    main = method_config("bpl-main", cfg)
    assert (main.fusion, main.lambda_mode, main.lambda_fixed) == ("entropy", "fixed", 5.0)
    assert method_config("seq-w3", cfg) == cfg
    # -kN on any BPL method sets its hops and keeps the rest of that method's config
    assert method_config("bpl-verify-k1", cfg) == dataclasses.replace(method_config("bpl-verify", cfg), hops=1)
    assert method_config("bpl-jump-lik-k0-pyr2", cfg) == dataclasses.replace(
        method_config("bpl-jump-lik", cfg), hops=0, query_pyramid=2
    )
    for bad in ("vpr-k1", "bpl-magic-k1"):
        with pytest.raises(UserError, match="unknown method"):
            method_config(bad, cfg)


def test_user_errors(synthetic, tmp_path) -> None:
    _world, run, ds = synthetic
    with pytest.raises(UserError, match="unknown method"):
        localize.main(LocalizeConfig(), run, ds.stream("walk"), method="magic")
    with pytest.raises(UserError, match=r"frames\.parquet"):
        localize.main(LocalizeConfig(), run, tmp_path / "nostream")
    with pytest.raises(UserError, match="not a map run"):
        localize.main(LocalizeConfig(), RunLayout(tmp_path / "norun"), ds.stream("walk"))
    empty = tmp_path / "empty"
    cols = {"t": [], "file": [], "x_m": [], "y_m": [], "yaw_rad": [], "node_id": [], "difficult": []}
    write_table(empty / "frames.parquet", "frames", cols)
    with pytest.raises(UserError, match="no frames") as info:
        localize.main(LocalizeConfig(), run, empty)
    assert "\n" not in str(info.value)
    bad = tmp_path / "baddim"
    frames = read_table(ds.stream("walk") / "frames.parquet", "frames")
    write_table(bad / "frames.parquet", "frames", frames)
    q = np.ones((frames.num_rows, 7), np.float32)
    write_table(
        bad / "descriptors.parquet",
        "descriptors",
        {"image_id": np.arange(frames.num_rows), "descriptor": q},
        vector_dim=7,
    )
    with pytest.raises(UserError, match="7 dims"):
        localize.main(LocalizeConfig(), run, bad)


def test_encoder_path_caches_query_descriptors(synthetic, tmp_path, monkeypatch) -> None:
    world, run, ds = synthetic
    stream = tmp_path / "cam"
    frames = read_table(ds.stream("walk") / "frames.parquet", "frames")
    write_table(stream / "frames.parquet", "frames", frames)
    (stream / "images").mkdir()
    for f in frames.column("file").to_pylist():
        Image.new("RGB", (8, 6)).save(stream / "images" / f)
    calls = []

    def fake_encode(run_, files, condition, seed, scale=1.0):
        calls.append(condition if scale == 1.0 else (condition, round(scale, 3)))
        return world.queries[: len(files)] * scale  # scale-dependent, so the pyramid's rows differ

    monkeypatch.setattr(queries, "_encode_frames", fake_encode)
    localize.main(LocalizeConfig(), run, stream, condition="rotation")
    localize.main(LocalizeConfig(), run, stream, condition="rotation", method="vpr")
    assert calls == ["rotation"]  # the second method reused the cached descriptors
    assert (run.localization_dir / "queries" / "cam-rotation.parquet").is_file()
    assert (run.localization_dir / "cam-rotation-vpr.parquet").is_file()

    # concurrent replays of one stream + condition: the second waits for the first's encoding
    import threading

    lock = run.localization_dir / "queries" / "cam-rot+gauss.lock"
    results = []
    with file_lock(lock):  # another replay is encoding
        worker = threading.Thread(
            target=lambda: results.append(localize.main(LocalizeConfig(), run, stream, condition="rot+gauss"))
        )
        worker.start()
        worker.join(timeout=1.0)
        assert worker.is_alive() and not results  # blocked on the lock, nothing encoded yet
        assert calls == ["rotation"]
    worker.join(timeout=60)
    assert results and calls == ["rotation", "rot+gauss"]

    # a query pyramid reuses the scale-1 cache and caches each smaller scale on its own
    localize.main(LocalizeConfig(), run, stream, condition="rotation", method="vpr-pyr3")
    assert calls[2:] == [("rotation", 0.707), ("rotation", 0.5)]
    assert (run.localization_dir / "queries" / "cam-rotation-x0.500.parquet").is_file()
    localize.main(LocalizeConfig(), run, stream, condition="rotation", method="bpl-pyr2")
    assert len(calls) == 4  # both scales cached
    q = queries.query_descriptors(
        mapdata.load_map(run, stream), stream, 80, frames.column("file").to_pylist(), "rotation", 0, pyramid=3
    )
    assert q.shape == (80, 3, world.queries.shape[1])
    assert np.allclose(q[:, 1], world.queries[:80] * 2**-0.5, atol=1e-6)


def test_query_pyramid_configs_and_scales() -> None:
    cfg = LocalizeConfig()
    assert cfg.query_pyramid == 1
    assert method_config("bpl-pyr3", cfg).query_pyramid == 3
    k2 = method_config("bpl-k2-pyr2", cfg)
    assert (k2.hops, k2.query_pyramid) == (2, 2)
    assert method_config("vpr-pyr2", cfg).query_pyramid == 2
    assert queries.query_scales(1) == (1.0,)
    assert np.allclose(queries.query_scales(3), (1.0, 0.70710678, 0.5))
    with pytest.raises(UserError, match="query_pyramid"):
        queries.query_scales(0)
    with pytest.raises(UserError, match="unknown method"):
        method_config("magic-pyr2", cfg)


def test_query_images_share_the_perturbation_draws_across_scales(tmp_path) -> None:
    rng = np.random.default_rng(3)
    files = []
    for i in range(3):
        files.append(tmp_path / f"{i}.png")
        Image.fromarray(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)).save(files[-1])
    full = list(queries.query_images(files, "rot+crop", seed=7))
    small = list(queries.query_images(files, "rot+crop", seed=7, scale=0.5))
    assert [im.shape for im in full] == [(48, 64, 3)] * 3
    assert [im.shape for im in small] == [(24, 32, 3)] * 3
    # the same perturbed frames, only shrunk: the draws do not depend on the scale
    assert all(np.array_equal(queries.shrink(f, 0.5), s) for f, s in zip(full, small))
    assert not np.array_equal(full[0], np.asarray(Image.open(files[0])))  # perturbed
    clean = next(queries.query_images(files, "clean", seed=7))
    assert np.array_equal(clean, np.asarray(Image.open(files[0])))


def test_kidnapped_stream_reports_reconvergence(synthetic, tmp_path) -> None:
    world, run, ds = synthetic
    src = ds.stream("walk")
    # kidnap: frames 0..40 then 60..80 (the stream ships descriptors: they are spliced too)
    out_dir = ds.streams_dir / "walk-kidnap"
    metrics.kidnap_stream(src, out_dir, (0, 40), (60, 80))
    rows, k = metrics.kidnap_indices(80, (0, 40), (60, 80))
    assert k == 40
    _, q = queries.read_descriptor_table(out_dir / "descriptors.parquet")
    np.testing.assert_array_equal(q, world.queries[rows])
    f = read_table(out_dir / "frames.parquet", "frames").to_pydict()
    assert len(f["t"]) == 60 and np.all(np.diff(f["t"]) > 0)
    assert f["node_id"][40] == world.walk[60]
    out = localize.main(LocalizeConfig(), run, out_dir)
    s = _summary(out)
    assert len(s["reconverge_frames"]) == 1
    assert s["reconverge_frames"][0] is not None and s["reconverge_frames"][0] <= 5


def test_metrics_by_hand() -> None:
    est = np.array([1, 2, 5, -1])
    true = [1, 1, 1, 1]
    assert metrics.correct_frames(est, true) == [True, False, False, False]
    assert metrics.correct_frames(est, true, valid=[{1}, {1, 2}, {9}, {1}]) == [True, True, False, False]
    adj = {1: {2}, 2: {1, 3}, 3: {2}}
    assert metrics.within_hops(est, true, adj, 1) == [True, True, False, False]
    assert metrics.within_hops(np.array([3]), [1], adj, 2) == [True]
    s = metrics.summarize(est, true, [True, False, False, None], gt_adjacency=adj, difficult=[True, True, False, False])
    assert s["accuracy"] == pytest.approx(1 / 3) and s["accuracy_difficult"] == 0.5
    assert metrics.reconverge_frames([True, False, False, True], 1) == 2
    assert metrics.reconverge_frames([True, False], 1) is None


def test_route_support_by_hand() -> None:
    # map: vertices 0-1-2-3-4 in a chain, vertex 5 isolated; nodes: 0->10, 1->10, 2->11, 3->12, 4->13, 5->14
    adjacency = transition.adjacency_matrix(6, np.array([0, 1, 2, 3]), np.array([1, 2, 3, 4]))
    vertex_node = np.array([10, 10, 11, 12, 13, 14])
    # steps: 10->11 (1 hop from vertex 1), 11->13 (2 hops), 13->14 (isolated), 14->15 (no vertex);
    # repeated nodes and unknown frames are not steps
    route = [10, 10, 11, None, 11, 13, 13, 14, 15]
    assert metrics.route_support(adjacency, vertex_node, route, hops=1) == (4, 1)
    assert metrics.route_support(adjacency, vertex_node, route, hops=2) == (4, 2)
    assert metrics.route_support(adjacency, vertex_node, route, hops=0) == (4, 0)
    assert metrics.route_support(adjacency, vertex_node, [10, 10], hops=3) == (0, 0)


def _png(path: Path, value: int, size=(24, 16)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full(size[::-1], value, np.uint8)).save(path)


def test_kitti_adapter(tmp_path) -> None:
    src = tmp_path / "drive"
    lines = []
    for k in range(9):
        _png(src / "image_l" / f"{k:06d}.png", k * 20)
        pose = np.hstack([np.eye(3), [[0.1 * k], [0.0], [1.0 * k]]])
        lines.append(" ".join(f"{v:e}" for v in pose.ravel()))
    (src / "poses.txt").write_text("\n".join(lines) + "\n")
    ds = kitti.convert(src, tmp_path / "out", map_every=3)
    imgs = read_table(ds.images, "dataset_images").to_pydict()
    assert imgs["file"] == ["000000.png", "000003.png", "000006.png"]
    assert imgs["y_m"] == pytest.approx([0.0, 3.0, 6.0])  # KITTI z -> y_m
    assert imgs["yaw_rad"] == pytest.approx([np.pi / 2] * 3)  # optical axis +z -> +y_m
    fr = read_table(ds.stream("query") / "frames.parquet", "frames").to_pydict()
    assert fr["file"][:2] == ["000001.png", "000002.png"]
    assert fr["node_id"] == [0, 1, 1, 2, 2, 2]
    ge = read_table(ds.gt_edges, "gt_edges").to_pydict()
    assert list(zip(ge["node_a"], ge["node_b"])) == [(0, 1), (1, 2)]
    assert (ds.images_dir / "000003.png").is_file()
    _check_view_stream(ds, imgs, t=[0.0, 0.3, 0.6])  # the map frames in drive order, 10 Hz


def _check_view_stream(ds, imgs: dict, t: list[float]) -> None:
    """The map-view stream: the map photos themselves (same bytes), in order, frame k = node k."""
    from pipeline.artifacts import read_meta
    from pipeline.report.localization import protocol_of

    table = read_table(ds.stream("view") / "frames.parquet", "frames")
    fr = table.to_pydict()
    assert fr["file"] == imgs["file"] and fr["node_id"] == imgs["node_id"] == list(range(len(imgs["file"])))
    assert fr["t"] == pytest.approx(t)
    assert fr["x_m"] == pytest.approx(imgs["x_m"]) and fr["y_m"] == pytest.approx(imgs["y_m"])
    for name in fr["file"]:
        assert (ds.stream("view") / "images" / name).read_bytes() == (ds.images_dir / name).read_bytes()
    meta = read_meta(ds.stream("view") / "frames.parquet")
    assert meta["extra"]["protocol"] == "map-view" and meta["extra"]["image_ids"] == fr["node_id"]
    assert protocol_of("view") == "map-view" and protocol_of("query") == "continuous"


def test_corridor_adapter(tmp_path) -> None:
    src = tmp_path / "corr"
    for k in range(6):
        _png(src / "ref" / f"{k:07d}.jpg".replace(".jpg", ".png"), k)
        _png(src / "query" / f"{k:07d}.png", k)
    gt = np.empty((6, 2), dtype=object)
    for k in range(6):
        gt[k, 0] = k
        gt[k, 1] = [v for v in (k - 1, k, k + 1) if 0 <= v < 6]
    np.save(src / "ground_truth_new.npy", gt, allow_pickle=True)
    ds = corridor.convert(src, tmp_path / "out")
    fr = read_table(ds.stream("query") / "frames.parquet", "frames").to_pydict()
    assert fr["node_id"] == [0, 1, 2, 3, 4, 5]
    valid = json.loads((ds.stream("query") / "valid_nodes.json").read_text())["valid"]
    assert valid[0] == [0, 1] and valid[3] == [2, 3, 4]
    imgs = read_table(ds.images, "dataset_images").to_pydict()
    _check_view_stream(ds, imgs, t=[0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    assert not (ds.stream("view") / "valid_nodes.json").exists()  # a map view is scored on its own node


def test_folder_csv_adapter_and_errors(tmp_path) -> None:
    src = tmp_path / "photos"
    rows = ["file,x_m,y_m,yaw_rad"]
    for k in range(5):
        _png(src / f"m{k}.png", k)
        rows.append(f"m{k}.png,{k * 1.0},0,0")
    (tmp_path / "map.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "q.csv").write_text("file,x_m,y_m\nm1.png,1.2,0.1\nm3.png,3.9,0\n")
    ds = folder_csv.convert(
        src, tmp_path / "map.csv", tmp_path / "out", query_csv=tmp_path / "q.csv", edge_radius_m=1.5
    )
    fr = read_table(ds.stream("query") / "frames.parquet", "frames").to_pydict()
    assert fr["node_id"] == [1, 4] and fr["t"] == [0.0, 1.0]
    ge = read_table(ds.gt_edges, "gt_edges").to_pydict()
    assert sorted(zip(ge["node_a"], ge["node_b"])) == [(0, 1), (1, 2), (2, 3), (3, 4)]
    assert not ds.stream("view").exists()  # an unordered map CSV has no map-view stream ...
    ds = folder_csv.convert(src, tmp_path / "map.csv", tmp_path / "out-v", query_csv=tmp_path / "q.csv", map_views=True)
    _check_view_stream(ds, read_table(ds.images, "dataset_images").to_pydict(), t=[0.0, 1.0, 2.0, 3.0, 4.0])
    (tmp_path / "bad.csv").write_text("name,x\nm0.png,1\n")
    with pytest.raises(UserError, match="missing column"):
        folder_csv.convert(src, tmp_path / "bad.csv", tmp_path / "o2", query_csv=tmp_path / "q.csv")
    (tmp_path / "gone.csv").write_text("file,x_m,y_m\nnothere.png,1,2\n")
    with pytest.raises(UserError, match="not found"):
        folder_csv.convert(src, tmp_path / "gone.csv", tmp_path / "o3", query_csv=tmp_path / "q.csv")
    assert (
        folder_csv.main(
            [str(src), str(tmp_path / "bad.csv"), str(tmp_path / "o4"), "--query-csv", str(tmp_path / "q.csv")]
        )
        == 2
    )


@pytest.mark.shared_data
@pytest.mark.skipif(not (SHARED / "kitti_seq1" / "poses.txt").is_file(), reason="shared data absent")
def test_kitti_adapter_on_shared_data(tmp_path) -> None:
    ds = kitti.convert(SHARED / "kitti_seq1", tmp_path / "kitti")
    imgs = read_table(ds.images, "dataset_images").to_pydict()
    fr = read_table(ds.stream("query") / "frames.parquet", "frames").to_pydict()
    assert len(imgs["file"]) + len(fr["file"]) == len(os.listdir(SHARED / "kitti_seq1" / "image_l"))


def _oracle_module():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / "oracle_prior.py"
    spec = importlib.util.spec_from_file_location("oracle_prior", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_oracle_prior_script(tmp_path, capsys) -> None:
    """scripts/oracle_prior.py: exact queries are always placed right from a perfect prior; noisy
    ones are scored per step as right / one GT hop off / farther, and the table adds up; its own-
    belief and single-frame columns are the replays of the filter and of VPR on the same steps."""
    oracle = _oracle_module()
    exact = make_world("loop", size=20, steps=30, query_noise=0.0, seed=3, alias_share=0.0)
    run, ds = write_synthetic(exact, tmp_path / "exact")
    steps = oracle.oracle_steps(run, ds.stream("walk"), "clean", "bpl", LocalizeConfig())
    assert steps == [(0, 0, 0)] * 29  # every step t >= 1 of a stream whose frames all have truth
    noisy = make_world("loop", size=30, steps=80, query_noise=2.2, seed=11, alias_share=0.3)
    run, ds = write_synthetic(noisy, tmp_path / "noisy")
    steps = oracle.oracle_steps(run, ds.stream("walk"), "clean", "bpl", LocalizeConfig())
    perfect = [s[1] for s in steps]
    assert len(steps) == 79 and {g for s in steps for g in s} <= {0, 1, 2} and 0 < perfect.count(0) < 79
    assert oracle.main([str(run.root), "--streams", "walk", "--conditions", "clean"]) == 0
    out = capsys.readouterr().out
    assert "- git commit:" in out and "- machine:" in out and "wall time" in out
    row = next(line for line in out.splitlines() if line.startswith("| clean |"))
    own, right, hop, farther, alone = (float(c) for c in row.strip("|").split("|")[2:])
    assert row.startswith("| clean | 79 |") and abs(right + hop + farther - 1.0) < 2e-3
    assert right == pytest.approx(perfect.count(0) / 79, abs=1e-3)
    for method, share in (("bpl", own), ("vpr", alone)):
        out_path = localize.main(LocalizeConfig(), run, ds.stream("walk"), method=method)
        replayed = read_table(out_path, "localization").to_pydict()
        assert share == pytest.approx(sum(replayed["correct"][1:]) / 79, abs=1e-3)
