"""Dataset writer (determinism, contract), streams and the rollout Agent on a tiny world."""

import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.artifacts import DatasetLayout, read_json, read_table
from pipeline.config import SimConfig
from pipeline.errors import UserError
from pipeline.sim import dataset
from pipeline.sim.rollout import Agent

CFG = SimConfig(width=96, height=72, scale=0.3, streams=1, stream_frames=12, seed=11, figures=False)


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    a = dataset.main(CFG, "home-2", tmp_path_factory.mktemp("a") / "ds")
    b = dataset.main(CFG, "home-2", tmp_path_factory.mktemp("b") / "ds")
    return DatasetLayout(a), DatasetLayout(b)


def test_contract_files(two_runs):
    lay, _ = two_runs
    for p in (lay.images, lay.nodes, lay.gt_edges, lay.occupancy, lay.occupancy_json, lay.camera_json, lay.world_json):
        assert p.is_file(), p
    imgs = read_table(lay.images, "dataset_images").to_pydict()
    assert len(imgs["file"]) == 2 * len(read_table(lay.nodes, "nodes"))
    for f in imgs["file"][:3]:
        assert (lay.images_dir / f).is_file()
    cam = read_json(lay.camera_json)
    assert cam["model"] == "PINHOLE" and cam["width"] == 96 and cam["height"] == 72
    occ = np.load(lay.occupancy)
    meta = read_json(lay.occupancy_json)
    assert occ.dtype == np.uint8 and set(np.unique(occ)) <= {0, 1}
    assert meta["resolution_m"] == 0.05 and len(meta["origin_m"]) == 2
    assert lay.stream_names() == ["stream00"]


def test_deterministic(two_runs):
    a, b = two_runs
    for name in ("images.parquet", "nodes.parquet", "gt_edges.parquet", "streams/stream00/frames.parquet"):
        ta, tb = pq.read_table(a.root / name), pq.read_table(b.root / name)
        assert ta.equals(tb), name
    files = read_table(a.images, "dataset_images").column("file").to_pylist()
    for f in files[:: max(1, len(files) // 8)]:
        assert (a.images_dir / f).read_bytes() == (b.images_dir / f).read_bytes()
    assert np.array_equal(np.load(a.occupancy), np.load(b.occupancy))


def test_stream_node_is_nearest(two_runs):
    lay, _ = two_runs
    fr = read_table(lay.stream("stream00") / "frames.parquet", "frames").to_pydict()
    nodes = read_table(lay.nodes, "nodes").to_pydict()
    nxy = np.stack([nodes["x_m"], nodes["y_m"]], axis=1)
    mapping = read_table(lay.images, "dataset_images").to_pydict()
    for x, y, _yaw, nid in zip(fr["x_m"], fr["y_m"], fr["yaw_rad"], fr["node_id"], strict=True):
        d = np.hypot(nxy[:, 0] - x, nxy[:, 1] - y)
        assert nid == int(np.argmin(d))
    # stream poses are not the mapping poses
    mp = {
        (round(x, 3), round(y, 3), round(w, 3))
        for x, y, w in zip(mapping["x_m"], mapping["y_m"], mapping["yaw_rad"], strict=True)
    }
    sp = {(round(x, 3), round(y, 3), round(w, 3)) for x, y, w in zip(fr["x_m"], fr["y_m"], fr["yaw_rad"], strict=True)}
    assert not (mp & sp)
    assert np.all(np.diff(fr["t"]) > 0)


def test_resume_skips(two_runs):
    lay, _ = two_runs
    before = lay.world_json.stat().st_mtime_ns
    dataset.main(CFG, "home-2", lay.root)
    assert lay.world_json.stat().st_mtime_ns == before


def test_unknown_scene(tmp_path):
    with pytest.raises(UserError):
        dataset.main(CFG, "castle-1", tmp_path / "x")


def test_agent(two_runs):
    lay, _ = two_runs
    agent = Agent.from_dataset(lay, width=48, height=36)
    nodes = read_table(lay.nodes, "nodes").to_pydict()
    x0, y0 = nodes["x_m"][0], nodes["y_m"][0]
    agent.reset(x0, y0, 0.0)
    assert agent.pose == (x0, y0, 0.0)
    assert agent.nearest_node() == 0
    img = agent.observe()
    assert img.shape == (36, 48, 3) and img.dtype == np.uint8
    assert agent.geodesic_to(x0, y0) == 0.0
    x1, y1 = nodes["x_m"][-1], nodes["y_m"][-1]
    g = agent.geodesic_to(x1, y1)
    assert math.isfinite(g) and g >= math.hypot(x1 - x0, y1 - y0) - 0.1
    # drive straight until something is hit: the agent stops before the obstacle and stays put
    hit = False
    for _ in range(400):
        before = agent.pose
        if agent.step(0.5, 0.0, 0.2):
            hit = True
            assert agent.pose == before
            break
    assert hit
    assert not agent.collides(*agent.pose[:2])
    agent.kidnap(x1, y1, 1.0)
    assert agent.pose[:2] == (x1, y1)


def test_reloaded_renderer_reproduces_the_images(two_runs):
    """load_renderer (node paths, rollouts) renders with the dataset's own surface wear."""
    import cv2

    from pipeline.sim.render import load_renderer

    lay, _ = two_runs
    assert read_json(lay.world_json)["config"]["surface_detail"] == CFG.surface_detail > 0
    r = load_renderer(lay.root)
    assert r.surface_detail == CFG.surface_detail
    imgs = read_table(lay.images, "dataset_images").to_pydict()
    i = len(imgs["file"]) // 2
    again = r.render(imgs["x_m"][i], imgs["y_m"][i], imgs["yaw_rad"][i]).astype(np.float64)
    stored = cv2.imread(str(lay.images_dir / imgs["file"][i]))[..., ::-1].astype(np.float64)
    assert np.abs(again - stored).mean() < 3.0  # JPEG (quality 92) round trip only
    r.surface_detail = 0.0  # without the wear the picture differs
    plain = r.render(imgs["x_m"][i], imgs["y_m"][i], imgs["yaw_rad"][i]).astype(np.float64)
    assert np.abs(plain - stored).mean() > np.abs(again - stored).mean() + 1.0
