"""Corridor clutter (``sim.clutter``): it only adds boxes, only in corridors and halls, keeps the
corridor passable, and leaves worlds without it (and their dataset hash) as they were."""

import dataclasses

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.config import SimConfig, config_hash, to_dict
from pipeline.errors import UserError
from pipeline.sim import groundtruth as gtm
from pipeline.sim.dataset import dataset_hash
from pipeline.sim.worlds import WALL_THICKNESS_M, generate


@pytest.fixture(scope="module", params=["home-1", "commercial-1"])
def pair(request):
    plain = generate(request.param, scale=0.6)
    return plain, generate(request.param, scale=0.6, clutter=0.5)


def test_clutter_only_adds_boxes(pair):
    plain, cluttered = pair
    assert generate(plain.name, scale=0.6, clutter=0.0).boxes == plain.boxes  # 0 is the default world
    n = len(plain.boxes)
    assert cluttered.boxes[:n] == plain.boxes  # same rooms, materials, furniture, pictures
    assert cluttered.rooms == plain.rooms
    assert len(cluttered.boxes) > n
    assert cluttered.textures[: len(plain.textures)] == plain.textures


def test_clutter_stands_in_corridors_and_keeps_them_passable(pair):
    plain, cluttered = pair
    open_rooms = [r for r in cluttered.rooms if r.kind in ("corridor", "connector", "hall")]
    half = WALL_THICKNESS_M / 2 + 1e-6
    for box in cluttered.boxes[len(plain.boxes) :]:
        (x0, y0, _), (x1, y1, _) = box.lo, box.hi
        inside = [
            r for r in open_rooms if x0 >= r.x0 - half and x1 <= r.x1 + half and y0 >= r.y0 - half and y1 <= r.y1 + half
        ]
        assert inside, box  # a corridor, connector or hall holds it
        room = inside[0]
        # it sticks out from a wall by at most 0.5 m ...
        reach = min(x1 - room.x0, room.x1 - x0, y1 - room.y0, room.y1 - y0)
        assert reach <= 0.5 + half, box
    # ... and the robot still gets through: the GT graph has as many components as without it
    gt_plain, gt_clutter = gtm.compute(plain), gtm.compute(cluttered)
    assert _components(gt_clutter) == _components(gt_plain)
    assert abs(len(gt_clutter.nodes_xy) - len(gt_plain.nodes_xy)) <= 0.15 * len(gt_plain.nodes_xy)


def _components(gt) -> int:
    n = len(gt.nodes_xy)
    adj = coo_matrix((np.ones(len(gt.edges)), (gt.edges[:, 0], gt.edges[:, 1])), shape=(n, n))
    return connected_components(adj, directed=False)[0]


def test_clutter_is_deterministic_and_validated():
    a = generate("commercial-1", scale=0.6, clutter=0.7)
    assert a.boxes == generate("commercial-1", scale=0.6, clutter=0.7).boxes
    assert len(a.boxes) > len(generate("commercial-1", scale=0.6, clutter=0.2).boxes)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(UserError, match="clutter"):
            generate("home-1", scale=0.6, clutter=bad)


def test_dataset_hash_without_clutter_is_the_old_one():
    cfg = SimConfig()
    old = {k: v for k, v in to_dict(cfg).items() if k != "clutter"}  # the settings before the option
    assert dataset_hash(cfg, "home-1", 1001) == config_hash(old, "home-1", 1001)
    assert dataset_hash(dataclasses.replace(cfg, clutter=0.5), "home-1", 1001) != dataset_hash(cfg, "home-1", 1001)
