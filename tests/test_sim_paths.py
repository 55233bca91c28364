"""Node-path query streams: the planner on a hand-made graph, and `pipeline paths` on a tiny world."""

import itertools
import math

import numpy as np
import pytest

from pipeline.artifacts import DatasetLayout, read_meta, read_table
from pipeline.config import PathsConfig, SimConfig
from pipeline.errors import UserError
from pipeline.sim import dataset, paths
from pipeline.sim.streams import plan_node_path


def _ladder():
    """Two parallel chains of 6 nodes 0.5 m apart joined at both ends (a loop); node 0 a junction."""
    xy = np.array([[0.5 * i, 0.0] for i in range(6)] + [[0.5 * i, 1.0] for i in range(6)])
    edges = [(i, i + 1) for i in range(5)] + [(6 + i, 7 + i) for i in range(5)] + [(0, 6), (5, 11)]
    e = np.array(edges)
    length = np.hypot(*(xy[e[:, 0]] - xy[e[:, 1]]).T)
    junction = np.zeros(12, bool)
    junction[[0, 5, 6, 11]] = True
    return xy, e, length, junction


def test_node_path_walks_gt_edges():
    xy, e, length, junction = _ladder()
    adjacent = {tuple(sorted(x)) for x in e.tolist()}
    plan = plan_node_path(
        np.random.default_rng(3), xy, junction, e, length, 30, jitter_m=0.0, jitter_yaw_rad=0.0, min_goal_m=1.5
    )
    route = plan.node_id.tolist()
    assert len(route) == 30 and np.allclose(plan.xy, xy[route])  # no jitter: frames stand on nodes
    assert all(tuple(sorted(p)) in adjacent for p in itertools.pairwise(route))
    for i in range(29):  # facing the next node
        d = xy[route[i + 1]] - xy[route[i]]
        assert math.isclose(plan.yaw[i], math.atan2(d[1], d[0]), abs_tol=1e-9)
    seen: set[int] = set()
    for i, v in enumerate(route):  # difficult = junction or revisit
        assert plan.difficult[i] == (bool(junction[v]) or v in seen)
        seen.add(v)
    assert np.allclose(plan.t, np.arange(30.0))


def test_node_path_jitter_views_and_seed():
    xy, e, length, junction = _ladder()
    views = [np.array([0.0, math.pi]) if i < 6 else np.array([math.pi / 2]) for i in range(12)]
    kw = dict(jitter_m=0.1, jitter_yaw_rad=math.radians(5.0), min_goal_m=1.5, view_yaw=views)
    a = plan_node_path(np.random.default_rng(8), xy, junction, e, length, 40, **kw)
    b = plan_node_path(np.random.default_rng(8), xy, junction, e, length, 40, **kw)
    assert np.array_equal(a.xy, b.xy) and np.array_equal(a.yaw, b.yaw)
    assert np.all(np.hypot(*(a.xy - xy[a.node_id]).T) <= 0.1 + 1e-9)  # within the disc, same nearest node
    for v, yaw in zip(a.node_id, a.yaw, strict=True):  # one of the node's views, +- 3 sigma
        off = np.abs(np.angle(np.exp(1j * (views[v] - yaw)))).min()
        assert off <= 3 * math.radians(5.0) + 1e-9
    with pytest.raises(ValueError):
        plan_node_path(np.random.default_rng(0), xy[:1], junction[:1], e[:0], length[:0], 5)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    cfg = SimConfig(width=64, height=48, scale=0.3, streams=1, stream_frames=4, seed=5, figures=False)
    return DatasetLayout(dataset.main(cfg, "home-1", tmp_path_factory.mktemp("w") / "ds"))


def test_paths_writes_streams(world):
    cfg = PathsConfig(paths=2, nodes=6)
    everything = paths.main(cfg, world.root)
    assert [p.name for p in everything] == ["path00", "path01", "view00", "view01"]
    assert world.stream_names() == ["path00", "path01", "stream00", "view00", "view01"]
    out, views = everything[:2], everything[2:]
    nodes = read_table(world.nodes, "nodes").to_pydict()
    nxy = np.stack([nodes["x_m"], nodes["y_m"]], axis=1)
    images = read_table(world.images, "dataset_images").to_pydict()
    for sdir in out:
        f = read_table(sdir / "frames.parquet", "frames").to_pydict()
        assert len(f["file"]) == 6 and all((sdir / "images" / n).is_file() for n in f["file"])
        fxy = np.stack([f["x_m"], f["y_m"]], axis=1)
        near = np.argmin(np.hypot(nxy[None, :, 0] - fxy[:, None, 0], nxy[None, :, 1] - fxy[:, None, 1]), axis=1)
        assert near.tolist() == list(f["node_id"])
        for v, yaw in zip(f["node_id"], f["yaw_rad"], strict=True):  # looks along a mapping heading
            own = [y for n, y in zip(images["node_id"], images["yaw_rad"], strict=True) if n == v]
            assert np.abs(np.angle(np.exp(1j * (np.array(own) - yaw)))).min() <= math.radians(15.0) + 1e-6
        assert read_meta(sdir / "frames.parquet")["extra"]["protocol"] == "node-path"
    gt = read_table(world.gt_edges, "gt_edges").to_pydict()
    adjacent = {frozenset(e) for e in zip(gt["node_a"], gt["node_b"], strict=True)}
    for sdir, twin in zip(out, views, strict=True):  # the map-view twin: the map's own photos
        f = read_table(twin / "frames.parquet", "frames").to_pydict()
        meta = read_meta(twin / "frames.parquet")["extra"]
        assert meta["protocol"] == "map-view" and len(meta["image_ids"]) == len(f["file"]) == 6
        for name, node, yaw, iid in zip(f["file"], f["node_id"], f["yaw_rad"], meta["image_ids"], strict=True):
            k = images["image_id"].index(iid)
            assert images["node_id"][k] == node and images["yaw_rad"][k] == yaw
            assert (twin / "images" / name).read_bytes() == (world.images_dir / images["file"][k]).read_bytes()
        route = f["node_id"]
        assert all(frozenset((a, b)) in adjacent for a, b in itertools.pairwise(route))  # shortest-path legs
        rendered = read_table(sdir / "frames.parquet", "frames").to_pydict()["node_id"]
        assert np.mean(np.equal(rendered, route)) >= 0.8  # the same route (jitter may cross to a neighbour)
    before = [(p / "frames.parquet").stat().st_mtime_ns for p in everything]
    paths.main(cfg, world.root)  # fresh: skipped
    assert [(p / "frames.parquet").stat().st_mtime_ns for p in everything] == before
    again = paths.main(PathsConfig(paths=1, nodes=6, seed=1), world.root)  # new seed: rewritten
    assert (again[0] / "frames.parquet").stat().st_mtime_ns != before[0]


def test_paths_bad_input(tmp_path, cli):
    with pytest.raises(UserError):
        paths.main(PathsConfig(), tmp_path / "nope")
    r = cli("paths", str(tmp_path / "nope"))
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "world.json" in r.stderr
