"""BASS: widest path vs brute force, subgoal look-ahead, deviation replanning, a closed-loop rollout."""

from __future__ import annotations

import itertools
import math

import networkx as nx
import numpy as np
import pytest

from pipeline.config import LocalizeConfig, NavigateConfig
from pipeline.replay.bpl import BPLFilter
from pipeline.replay.control import Observation, PrivilegedController, Target
from pipeline.replay.navigation import EpisodeSpec, run_episode
from pipeline.replay.plan import (
    BASSPlanner,
    bottleneck,
    build_adjacency,
    cheapest_path,
    components,
    hop_distance,
    widest_path,
)
from pipeline.replay.transition import TransitionModel


@pytest.mark.parametrize("seed", range(12))
def test_widest_path_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    g = nx.gnp_random_graph(8, 0.45, seed=seed)
    for a, b in g.edges():
        g[a][b]["weight"] = float(rng.integers(1, 5))  # few distinct weights: many ties
    edges = np.array([(a, b, g[a][b]["weight"]) for a, b in g.edges()]).reshape(-1, 3)
    adj = build_adjacency(8, edges[:, 0].astype(int), edges[:, 1].astype(int), edges[:, 2])
    for s in range(8):
        for t in range(8):
            path = widest_path(adj, s, t)
            if s == t:
                assert path == [s]
                continue
            if not nx.has_path(g, s, t):
                assert path == []
                continue
            # brute force: best bottleneck, then fewest hops among the paths achieving it
            paths = list(nx.all_simple_paths(g, s, t))
            widths = [min(g[a][c]["weight"] for a, c in itertools.pairwise(p)) for p in paths]
            best = max(widths)
            hops = min(len(p) - 1 for p, w in zip(paths, widths) if w == best)
            assert path[0] == s and path[-1] == t
            assert all(g.has_edge(a, c) for a, c in itertools.pairwise(path))
            assert bottleneck(adj, path) == best
            assert len(path) - 1 == hops


def test_widest_path_prefers_the_strong_detour() -> None:
    # direct 0-3 is weak (1); the detour 0-1-2-3 is strong (9): the widest path takes the detour
    edges = [(0, 3, 1.0), (0, 1, 9.0), (1, 2, 9.0), (2, 3, 9.0)]
    assert widest_path(edges, 0, 3) == [0, 1, 2, 3]
    assert widest_path(np.array(edges), 3, 0) == [3, 2, 1, 0]
    assert widest_path(edges, 0, 7) == []


def test_hop_distance() -> None:
    adj = build_adjacency(5, np.array([0, 1, 2, 3]), np.array([1, 2, 3, 4]), np.ones(4))
    assert hop_distance(adj, 0, 3, 5) == 3
    assert hop_distance(adj, 0, 4, 2) == 3  # beyond the limit


class _Graph:
    """Chain 0..9 with a branch 3-10-11-12; one-hot descriptors (perfectly distinct places)."""

    def __init__(self) -> None:
        e = [(k, k + 1) for k in range(9)] + [(3, 10), (10, 11), (11, 12)]
        self.n = 13
        self.edge_i = np.array([a for a, _ in e])
        self.edge_j = np.array([b for _, b in e])
        self.edge_weight = np.full(len(e), 50.0)
        self.descriptors = np.eye(13, dtype=np.float32)


def _planner(cfg: NavigateConfig | None = None) -> tuple[BASSPlanner, _Graph]:
    g = _Graph()
    loc = LocalizeConfig(lambda_mode="fixed")
    f = BPLFilter(TransitionModel.from_edges(g.n, g.edge_i, g.edge_j, loc.hops), g.descriptors, loc)
    return BASSPlanner(g, f, cfg or NavigateConfig()), g


def test_bass_follows_the_path_and_replans_on_a_deviation() -> None:
    planner, g = _planner()
    assert planner.set_goal(g.descriptors[9] + 0.1) == 9
    d = planner.start(g.descriptors[0])
    assert d.path == list(range(10)) and d.reason == "start"
    for v in (1, 2):
        d = planner.step(g.descriptors[v])
        assert not d.replanned and d.map_vertex == v
        assert d.subgoal == v + 2  # look-ahead Delta = 2
    # the robot ends up in the side branch: MAP off the path -> replan from there
    seen = []
    for v in (10, 11, 11):
        d = planner.step(g.descriptors[v])
        seen.append((d.map_vertex, d.replanned, d.reason))
    assert any(r and reason in ("off-path", "far-from-subgoal", "low-mass") for _, r, reason in seen)
    assert d.path[0] == 11 and d.path[:3] == [11, 10, 3] and d.path[-1] == 9
    assert planner.replans >= 1
    for v in (10, 3, 4, 5, 6, 7, 8, 9, 9, 9, 9):
        d = planner.step(g.descriptors[v])
    assert d.map_vertex == 9 and d.done and d.goal_prob > 0.5


def test_bass_replans_when_far_from_subgoal() -> None:
    planner, g = _planner(NavigateConfig(deviation_hops=1, lookahead=3))
    planner.set_goal(g.descriptors[9])
    planner.start(g.descriptors[0])
    d = planner.step(g.descriptors[0])
    # subgoal is 3 hops ahead > D_thres = 1: replanning from the MAP vertex
    assert d.replanned and d.reason == "far-from-subgoal"


def test_closed_loop_rollout_reaches_the_goal() -> None:
    from pipeline.sim.rollout import Agent

    # 6 m x 4 m room with a wall; map vertices along an L-shaped route around it
    occ = np.zeros((40, 60), np.uint8)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = 1
    occ[:28, 30] = 1  # wall from the bottom, gap at the top
    pts = [(0.5 + 0.5 * k, 3.3) for k in range(10)] + [(5.0, 3.3 - 0.5 * k) for k in range(1, 6)]
    pts = np.array(pts)
    n = len(pts)
    agent = Agent(None, occ, (0.0, 0.0), 0.1, pts, robot_radius_m=0.15)
    rng = np.random.default_rng(0)
    z = rng.normal(size=(n, 32)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)

    class G:
        pass

    g = G()
    g.n, g.descriptors = n, z
    g.edge_i, g.edge_j = np.arange(n - 1), np.arange(1, n)
    g.edge_weight = np.full(n - 1, 40.0)
    loc = LocalizeConfig(lambda_mode="fixed")
    planner = BASSPlanner(g, BPLFilter(TransitionModel.from_edges(n, g.edge_i, g.edge_j, 3), z, loc), NavigateConfig())
    ctrl = PrivilegedController(agent, max_speed_mps=0.5)

    def sense():
        x, y, _ = agent.pose
        v = int(np.argmin(np.hypot(pts[:, 0] - x, pts[:, 1] - y)))
        q = z[v] + 0.05 * rng.normal(size=32).astype(np.float32)
        empty = np.zeros((0, 2))
        return q / np.linalg.norm(q), Observation(empty, empty, pose=agent.pose)

    poses = np.column_stack([pts, np.zeros(n)])
    poses[-1, 2] = -math.pi / 2
    targets = [Target(np.zeros((0, 2)), np.zeros((0, 2)), tuple(p), k) for k, p in enumerate(poses)]
    goal = tuple(poses[-1])
    geo = ctrl.distance(0.5, 3.3, goal[0], goal[1])
    spec = EpisodeSpec(0, (0.5, 3.3, 0.0), goal, "map", n - 1, geo, 200)
    agent.reset(0.5, 3.3, 0.0)
    cfg = NavigateConfig(controller="privileged")
    ep, rows = run_episode(
        planner, agent, ctrl, sense, lambda v: targets[v], targets[-1], z[-1], spec, ctrl.distance, cfg
    )
    assert ep["success"], ep
    assert ep["goal_vertex"] == n - 1
    assert 0.5 < ep["spl"] <= 1.0
    assert ep["collisions"] == 0
    assert len(rows) == ep["steps"]


def test_path_modes_and_the_widest_bottleneck() -> None:
    # 0-1-2 direct but weak (1, 1); the strong detour 0-3-4-2 (9, 9, 9); 1/w prefers the detour too
    edges = [(0, 1, 1.0), (1, 2, 1.0), (0, 3, 9.0), (3, 4, 9.0), (4, 2, 9.0)]
    adj = build_adjacency(5, *(np.array(c) for c in zip(*edges)))
    assert cheapest_path(adj, 0, 2, "hops") == [0, 1, 2]
    assert cheapest_path(adj, 0, 2, "inverse") == [0, 3, 4, 2]  # 3 x 1/9 < 2 x 1
    assert widest_path(adj, 0, 2) == [0, 3, 4, 2]
    rng = np.random.default_rng(3)
    for seed in range(20):  # the widest path's bottleneck is never below the shortest-hop path's
        g = nx.gnp_random_graph(12, 0.3, seed=seed)
        e = np.array([(a, b, rng.uniform(1, 50)) for a, b in g.edges()]).reshape(-1, 3)
        if len(e) == 0:
            continue
        adj = build_adjacency(12, e[:, 0].astype(int), e[:, 1].astype(int), e[:, 2])
        for t in range(1, 12):
            w, h = widest_path(adj, 0, t), cheapest_path(adj, 0, t, "hops")
            assert bool(w) == bool(h)
            if w:
                assert bottleneck(adj, w) >= bottleneck(adj, h)
    label = components(build_adjacency(5, np.array([0, 3]), np.array([1, 4]), np.ones(2)))
    assert label.tolist() == [0, 0, 1, 2, 2]


def test_no_replanning_ablation_keeps_the_first_plan() -> None:
    planner, g = _planner(NavigateConfig(replan=False))
    planner.set_goal(g.descriptors[9])
    d = planner.start(g.descriptors[0])
    for v in (10, 11, 12, 12):
        d = planner.step(g.descriptors[v])
        assert not d.replanned
    assert d.path == list(range(10)) and planner.replans == 0


def test_off_path_tolerance_and_dwell_hold_the_plan() -> None:
    # chain 0..9 with the branch 3-10-11-12: vertex 10 is one hop off the plan 0..9
    planner, g = _planner(NavigateConfig(off_path_hops=1, deviation_hops=5, on_path_min_prob=0.0))
    planner.set_goal(g.descriptors[9])
    planner.start(g.descriptors[3])
    d = planner.step(g.descriptors[10])
    assert d.map_vertex == 10 and not d.replanned  # within one hop of the plan: no replan
    planner, g = _planner(NavigateConfig(replan_dwell=3))
    planner.set_goal(g.descriptors[9])
    planner.start(g.descriptors[3])
    seen = []
    for v in (10, 11, 12, 12, 12):
        d = planner.step(g.descriptors[v])
        seen.append(d.replanned)
    assert planner.replans >= 1 and not any(seen[:2])  # only once the deviation persisted 3 steps


class _Robot:
    """Just a true pose, as the oracle localizer reads it from the simulated agent."""

    def __init__(self, x: float, y: float = 0.0, yaw: float = 0.0) -> None:
        self.pose = (x, y, yaw)


def test_oracle_localizer_takes_the_nearest_vertex_facing_the_same_way() -> None:
    from pipeline.errors import UserError
    from pipeline.replay.navigation import OracleLocalizer

    # two views per place, facing +x (even vertices) and -x (odd vertices), places 1 m apart
    poses = np.array([(k // 2, 0.0, 0.0 if k % 2 == 0 else np.pi) for k in range(8)], dtype=float)
    robot = _Robot(2.2, 0.1, 0.3)
    loc = OracleLocalizer(poses, robot)
    r = loc.update(np.zeros(4))
    assert r.estimate == 4 and r.belief[4] == 1.0 and r.belief.sum() == 1.0
    robot.pose = (2.2, 0.1, np.pi - 0.2)  # turned around: the other view of the same place
    assert loc.update(np.zeros(4)).estimate == 5
    with pytest.raises(UserError, match="oracle"):
        OracleLocalizer(np.full((3, 3), np.nan), robot)


def test_progress_ratchet_keeps_the_subgoal_when_the_belief_flickers_back() -> None:
    from pipeline.replay.navigation import OracleLocalizer

    g = _Graph()
    poses = np.array([(float(k), 0.0, 0.0) for k in range(10)] + [(3.0, float(k), 0.0) for k in (1, 2, 3)])
    subgoals = {}
    for ratchet in (False, True):
        robot = _Robot(0.0)
        cfg = NavigateConfig(progress_ratchet=ratchet, deviation_hops=5, on_path_min_prob=0.0)
        planner = BASSPlanner(g, OracleLocalizer(poses, robot), cfg)
        planner.set_goal(g.descriptors[9])
        planner.start(g.descriptors[0])
        seen = []
        for x in (2.0, 4.0, 2.0, 4.0, 5.0):  # the estimate flickers back to vertex 2, then moves on
            robot.pose = (x, 0.0, 0.0)
            d = planner.step(g.descriptors[0])
            assert not d.replanned
            seen.append(d.subgoal)
        subgoals[ratchet] = seen
    assert subgoals[False] == [4, 6, 4, 6, 7]  # the paper's rule follows every flicker
    assert subgoals[True] == [4, 6, 6, 6, 7]  # the ratchet keeps the progress made
    # a replan starts the ratchet again on the new plan
    robot = _Robot(0.0)
    planner = BASSPlanner(g, OracleLocalizer(poses, robot), NavigateConfig(progress_ratchet=True))
    planner.set_goal(g.descriptors[12])
    planner.start(g.descriptors[0])
    robot.pose = (6.0, 0.0, 0.0)
    d = planner.step(g.descriptors[0])
    assert d.replanned and d.path[:3] == [6, 5, 4] and d.path[-1] == 12
    assert d.subgoal == 4  # progress restarts at the new plan's first vertex (index 0 + Delta 2)
