"""Closed-loop navigation: the image controller's signs and stop, short episodes with each
controller in a tiny rendered world, an unreachable goal, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from pipeline.artifacts import DatasetLayout, read_table
from pipeline.config import BuildConfig, LocalizeConfig, NavigateConfig, SimConfig
from pipeline.errors import UserError
from pipeline.mapping.descriptors.encode import encode_collection
from pipeline.mapping.features.extract import extract
from pipeline.replay.bpl import BPLFilter, StepResult
from pipeline.replay.control import ImageController, Observation, PrivilegedController, Target
from pipeline.replay.navigation import (
    EpisodeSpec,
    LookAround,
    OracleLocalizer,
    beams,
    intrinsics,
    run_episode,
    step_limit,
)
from pipeline.replay.plan import BASSPlanner, Decision
from pipeline.replay.transition import TransitionModel
from pipeline.sim import dataset
from pipeline.sim.rollout import Agent

SIM = SimConfig(width=320, height=240, scale=0.3, streams=1, stream_frames=4, seed=3, figures=False)
FEATURES = BuildConfig().features


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> DatasetLayout:
    return DatasetLayout(dataset.main(SIM, "home-1", tmp_path_factory.mktemp("nav") / "ds"))


@pytest.fixture(scope="module")
def agent(world) -> Agent:
    return Agent.from_dataset(world, robot_radius_m=0.15)


def _features(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kp, _, desc = extract(FEATURES, rgb)
    return kp, desc


def _route(world: DatasetLayout, agent: Agent, hops: int = 3) -> list[tuple[float, float, float]]:
    """Poses along a GT-graph path of ``hops`` edges whose straight segments are collision free,
    each facing the next node."""
    nodes = read_table(world.nodes, "nodes").to_pydict()
    edges = read_table(world.gt_edges, "gt_edges").to_pydict()
    xy = {n: (x, y) for n, x, y in zip(nodes["node_id"], nodes["x_m"], nodes["y_m"])}
    g = nx.Graph()
    for a, b in zip(edges["node_a"], edges["node_b"]):
        pa, pb = np.array(xy[a]), np.array(xy[b])
        if all(not agent.collides(*(pa + s * (pb - pa))) for s in np.linspace(0, 1, 20)):
            g.add_edge(a, b)
    for src in sorted(g.nodes):
        lengths = nx.single_source_shortest_path(g, src, cutoff=hops)
        far = [p for p in lengths.values() if len(p) == hops + 1]
        if far:
            path = far[0]
            break
    else:
        pytest.skip("no collision-free GT path in this tiny world")
    out = []
    for k, n in enumerate(path):
        a = xy[path[min(k, len(path) - 2)]]
        b = xy[path[min(k + 1, len(path) - 1)]]
        out.append((xy[n][0], xy[n][1], math.atan2(b[1] - a[1], b[0] - a[0])))
    return out


def _obs(agent: Agent, pose: tuple[float, float, float]) -> Observation:
    agent.reset(*pose)
    kp, desc = _features(agent.observe())
    return Observation(kp, desc, agent.ranges(beams()), beams(), agent.pose)


def _target(agent: Agent, pose: tuple[float, float, float]) -> Target:
    agent.reset(*pose)
    kp, desc = _features(agent.observe())
    return Target(kp, desc, pose)


def test_image_controller_turns_towards_the_subgoal_and_stops_there(world, agent) -> None:
    ctrl = ImageController(intrinsics(world), robot_radius_m=0.15)
    x, y, yaw = _route(world, agent)[0]
    here = _obs(agent, (x, y, yaw))
    left = ctrl.act(here, _target(agent, (x, y, yaw + 0.5)))
    right = ctrl.act(here, _target(agent, (x, y, yaw - 0.5)))
    assert left.matches >= ctrl.min_matches and right.matches >= ctrl.min_matches
    assert left.omega > 0.1, left  # subgoal view turned to the left: turn left (counter-clockwise)
    assert right.omega < -0.1, right
    assert left.status == right.status == "align"  # same place: turn in place, no driving
    assert left.v == right.v == 0.0
    same = ctrl.act(here, _target(agent, (x, y, yaw)))
    assert same.status == "arrived" and same.v == 0.0 and same.omega == 0.0


def test_image_controller_steers_to_a_subgoal_ahead_left_or_right(world, agent) -> None:
    ctrl = ImageController(intrinsics(world), robot_radius_m=0.15)
    route = _route(world, agent)
    (x0, y0, yaw), (x1, y1, _) = route[0], route[1]
    d = math.hypot(x1 - x0, y1 - y0)
    here = _obs(agent, (x0, y0, yaw))
    ahead = ctrl.act(here, _target(agent, (x1, y1, yaw)))
    assert ahead.status == "drive" and ahead.v > 0.0
    assert abs(ahead.bearing_rad) < 0.35, ahead  # the next node is straight ahead
    # the robot turned away from the route: it steers back towards the subgoal, with the right sign
    for turn, sign in ((0.6, -1.0), (-0.6, 1.0)):
        cmd = ctrl.act(_obs(agent, (x0, y0, yaw + turn)), _target(agent, (x1, y1, yaw)))
        assert cmd.matches >= ctrl.min_matches and d > 0.3
        assert sign * cmd.bearing_rad > 0.2, (turn, cmd)
        assert sign * cmd.omega > 0.0, (turn, cmd)


def test_a_subgoal_far_to_the_side_is_turned_to_in_the_direction_first_chosen(world, agent) -> None:
    ctrl = ImageController(intrinsics(world), robot_radius_m=0.15, commit_turn_rad=0.8)
    route = _route(world, agent)
    (x0, y0, yaw), (x1, y1, _) = route[0], route[1]
    target = _target(agent, (x1, y1, yaw))
    right = ctrl.act(_obs(agent, (x0, y0, yaw + 1.1)), target)  # turned 1.1 rad left: the subgoal is to the right
    assert right.status == "turn" and right.v == 0.0 and right.omega < 0.0 and right.bearing_rad < -0.8, right
    # the same subgoal now estimated to the left (as a flickering estimate would): keep turning right
    left_view = _obs(agent, (x0, y0, yaw - 1.1))
    again = ctrl.act(left_view, target)
    assert again.status == "turn" and again.bearing_rad > 0.8 and again.omega < 0.0, again
    ctrl.reset()  # a new episode chooses again
    fresh = ctrl.act(left_view, target)
    assert fresh.status == "turn" and fresh.omega > 0.0, fresh


def test_no_overlap_turns_in_place(world, agent) -> None:
    ctrl = ImageController(intrinsics(world), robot_radius_m=0.15)
    x, y, yaw = _route(world, agent)[0]
    cmd = ctrl.act(_obs(agent, (x, y, yaw)), Target(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)))
    assert cmd.status == "search" and cmd.v == 0.0 and cmd.omega != 0.0


class _Graph:
    def __init__(self, descriptors: np.ndarray, edges: list[tuple[int, int]]) -> None:
        self.n = len(descriptors)
        self.descriptors = descriptors
        self.edge_i = np.array([a for a, _ in edges], dtype=np.int64)
        self.edge_j = np.array([b for _, b in edges], dtype=np.int64)
        self.edge_weight = np.full(len(edges), 40.0)


@pytest.mark.parametrize("which", ["image", "privileged"])
def test_short_episode_succeeds_with_each_controller(world, agent, which) -> None:
    route = _route(world, agent, hops=3)
    # map: one image per route pose (facing along the route), chain graph, VLAD fitted on them
    rgbs = []
    for p in route:
        agent.reset(*p)
        rgbs.append(agent.observe())
    z, vocab = encode_collection(BuildConfig(), rgbs)
    feats = [_features(r) for r in rgbs]
    g = _Graph(z.astype(np.float32), [(k, k + 1) for k in range(len(route) - 1)])
    loc = LocalizeConfig(lambda_mode="fixed")
    cfg = NavigateConfig(max_steps=120, controller=which, success_radius_m=0.6)
    bpl = BPLFilter(TransitionModel.from_edges(g.n, g.edge_i, g.edge_j, loc.hops), g.descriptors, loc)
    planner = BASSPlanner(g, bpl, cfg)
    priv = PrivilegedController(agent, noise_v=0.05, noise_w=0.15, seed=1)
    ctrl = ImageController(intrinsics(world), robot_radius_m=0.15) if which == "image" else priv

    def sense():
        rgb = agent.observe()
        kp, desc = _features(rgb)
        return vocab.encode(desc), Observation(kp, desc, agent.ranges(beams()), beams(), agent.pose)

    targets = [Target(kp, d, p, k) for k, ((kp, d), p) in enumerate(zip(feats, route))]
    start, goal = route[0], route[-1]
    geo = priv.distance(start[0], start[1], goal[0], goal[1])
    spec = EpisodeSpec(0, start, goal, "map", len(route) - 1, geo, min(120, step_limit(geo, cfg)))
    agent.reset(*start)
    ep, rows = run_episode(
        planner, agent, ctrl, sense, lambda v: targets[v], targets[-1], z[-1], spec, priv.distance, cfg
    )
    assert ep["success"], (ep, [(r["status"], r["map_vertex"], round(r["goal_distance_m"], 2)) for r in rows])
    assert ep["reason"] == "success" and 0.3 < ep["spl"] <= 1.0
    assert ep["goal_vertex"] == len(route) - 1
    assert len(rows) == ep["steps"] and all(r["step_s"] > 0 for r in rows)
    if which == "image":
        assert any(r["matches"] >= ctrl.min_matches for r in rows)


@pytest.mark.parametrize("width_m", [0.5, 0.8, 1.2])
@pytest.mark.parametrize("dt_s", [0.2, 0.5])
def test_privileged_controller_turns_an_l_corner_without_touching_the_walls(width_m, dt_s) -> None:
    # an L-shaped corridor (bottom row, then up the right side) for a 0.4 m robot; the goal is round
    # the corner, so the geodesic's look-ahead points lie beyond the inner corner of the walls
    res = 0.05
    occ = np.ones((120, 120), np.uint8)
    lo, w = round(0.5 / res), round(width_m / res)
    occ[lo : lo + w, lo : round(5.5 / res)] = 0
    occ[lo : round(5.5 / res), round(5.5 / res) - w : round(5.5 / res)] = 0
    agent = Agent(None, occ, (0.0, 0.0), res, np.zeros((0, 2)), robot_radius_m=0.2)
    ctrl = PrivilegedController(agent, step_s=dt_s)
    goal = (5.5 - width_m / 2, 5.0, math.pi / 2)
    agent.reset(1.0, 0.5 + width_m / 2, 0.0)
    none = np.zeros((0, 2))
    collisions, status = 0, ""
    for _ in range(round(200 / dt_s)):
        cmd = ctrl.act(Observation(none, none, np.zeros(0), np.zeros(0), agent.pose), Target(none, none, goal))
        status = cmd.status
        if status == "arrived":
            break
        collisions += agent.step(cmd.v, cmd.omega, dt_s)
    x, y, _ = agent.pose
    assert status == "arrived" and math.hypot(x - goal[0], y - goal[1]) <= ctrl.reached + 0.05, (x, y, status)
    assert collisions == 0


def test_unreachable_goal_ends_the_episode_with_a_reason() -> None:
    # two map components (0-1-2 and 3-4); the goal is in the other one: no path, no exception
    occ = np.zeros((30, 60), np.uint8)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = 1
    pts = np.array([(0.5 + 1.0 * k, 1.5) for k in range(5)])
    agent = Agent(None, occ, (0.0, 0.0), 0.1, pts, robot_radius_m=0.15)
    z = np.eye(5, dtype=np.float32)
    g = _Graph(z, [(0, 1), (1, 2), (3, 4)])
    loc = LocalizeConfig(lambda_mode="fixed")
    cfg = NavigateConfig(controller="privileged", no_path_patience=5)
    planner = BASSPlanner(g, BPLFilter(TransitionModel.from_edges(5, g.edge_i, g.edge_j, 3), z, loc), cfg)
    ctrl = PrivilegedController(agent)

    def sense():
        x, _, _ = agent.pose
        v = int(np.argmin(np.abs(pts[:, 0] - x)))
        return z[v], Observation(np.zeros((0, 2)), np.zeros((0, 128)), agent.ranges(beams()), beams(), agent.pose)

    poses = np.column_stack([pts, np.zeros(5)])
    targets = [Target(np.zeros((0, 2)), np.zeros((0, 128)), tuple(p), k) for k, p in enumerate(poses)]
    goal = tuple(poses[4])
    spec = EpisodeSpec(0, tuple(poses[0]), goal, "map", 4, 4.0, 60)
    agent.reset(*poses[0])
    ep, rows = run_episode(
        planner, agent, ctrl, sense, lambda v: targets[v], targets[4], z[4], spec, ctrl.distance, cfg
    )
    assert not ep["success"] and ep["reason"] == "unreachable"
    assert ep["steps"] == cfg.no_path_patience and ep["spl"] == 0.0
    assert all(r["path_hops"] == 0 for r in rows)


def _decision(path: list[int], replanned: bool) -> Decision:
    return Decision(
        path[0], path[min(2, len(path) - 1)], path, replanned, "off-path" if replanned else "", 1.0, 0.0, False
    )


def test_look_around_turns_once_when_the_plan_gets_longer_and_stops_at_a_shorter_one() -> None:
    cfg = NavigateConfig(lookaround_hops=3, lookaround_max=2, dt_s=0.5)
    look = LookAround(cfg, max_w=1.5)
    assert look.turn_steps == math.ceil(2 * math.pi / 0.75)  # one full turn at the top turn rate
    assert not look.update(_decision([0, 1, 2, 3], True), True)  # the first plan: 3 hops, the best so far
    assert not look.update(_decision([1, 2, 3], True), True)  # shorter: best 2
    assert not look.update(_decision([1, 2, 3, 4, 5], True), True)  # 4 hops: not 3 longer than 2
    assert look.update(_decision([9, 8, 7, 6, 5, 4, 3], True), True)  # 6 hops >= 2 + 3: turn
    turned = 1
    while look.update(_decision([9, 8, 7, 6, 5, 4, 3], False), True):
        turned += 1
    assert turned == look.turn_steps and look.count == 1  # a whole turn, nothing shorter seen
    assert look.update(_decision([8, 7, 6, 5, 4, 3], True), True)  # still >= best + 3: the second turn
    assert look.update(_decision([8, 7, 6, 5, 4, 3], False), True)
    assert not look.update(_decision([2, 3], True), True)  # a view with a shorter plan ends the turn
    assert look.best == 1
    assert not look.update(_decision(list(range(10)), True), True)  # limit of 2 turns reached
    assert look.count == 2
    look.reset()  # a kidnap: the record of plans starts again
    assert not look.update(_decision(list(range(10)), True), True) and look.best == 9
    off = LookAround(NavigateConfig(), max_w=1.5)  # lookaround_hops = 0: the paper, never turns
    assert not off.update(_decision([0, 1], True), True) and not off.update(_decision(list(range(20)), True), True)


class _AliasOnce(OracleLocalizer):
    """The oracle, except that the first time the robot is within ``near`` of the goal view it
    reports a view of the other chain (perceptual aliasing: a view whose plan runs round the loop)."""

    def __init__(self, poses, agent, goal: int, alias: int, near: float) -> None:
        super().__init__(poses, agent)
        self.goal, self.alias, self.near, self.fired = goal, alias, near, False

    def update(self, descriptor):
        r = super().update(descriptor)
        x, y, _ = self.agent.pose
        if not self.fired and math.hypot(self.poses[self.goal, 0] - x, self.poses[self.goal, 1] - y) < self.near:
            self.fired = True
            b = np.zeros(len(self.poses))
            b[self.alias] = 1.0
            return type(r)(self.alias, 1.0, 0.0, 0.0, r.top5, b)
        return r


def _corridor_episode(rows_cells, poses, edges, cfg, make_localizer, start, goal, geodesic_m, max_steps):
    """One privileged episode in a walled rectangle (0.1 m cells) over a map of one-hot views at
    ``poses``: (episode, rows, localizer, controller)."""
    occ = np.zeros(rows_cells, np.uint8)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = 1
    agent = Agent(None, occ, (0.0, 0.0), 0.1, poses[:, :2], robot_radius_m=0.15)
    z = np.eye(len(poses), dtype=np.float32)
    loc = make_localizer(agent)
    planner = BASSPlanner(_Graph(z, edges), loc, cfg)
    ctrl = PrivilegedController(agent, noise_v=0.0, noise_w=0.0)
    none, desc = np.zeros((0, 2)), np.zeros((0, 128))

    def sense():
        return z[0], Observation(none, desc, agent.ranges(beams()), beams(), agent.pose)

    targets = [Target(none, desc, tuple(p), k) for k, p in enumerate(poses)]
    spec = EpisodeSpec(0, start, tuple(poses[goal]), "map", goal, geodesic_m, max_steps)
    agent.reset(*start)
    ep, rows = run_episode(
        planner, agent, ctrl, sense, lambda v: targets[v], targets[goal], z[goal], spec, ctrl.distance, cfg
    )
    return ep, rows, loc, ctrl


@pytest.mark.parametrize("lookaround", [0, 2])
def test_a_look_around_recovers_from_a_view_whose_plan_leads_away(lookaround) -> None:
    # a corridor with east-facing views 0..4 and west-facing views 5..9 at x = 0.5..4.5, the two
    # chains joined only at the ends (an image graph links no opposite views); goal: view 3
    xs = 0.5 + np.arange(5.0)
    poses = np.array([(x, 1.5, 0.0) for x in xs] + [(x, 1.5, math.pi) for x in xs])
    edges = [(k, k + 1) for k in range(4)] + [(5 + k, 6 + k) for k in range(4)] + [(0, 5), (4, 9)]
    cfg = NavigateConfig(controller="privileged", lookaround_hops=lookaround, success_radius_m=0.5, replan_dwell=1)
    ep, rows, loc, ctrl = _corridor_episode(
        (30, 60),
        poses,
        edges,
        cfg,
        lambda agent: _AliasOnce(poses, agent, goal=3, alias=6, near=1.2),
        (0.6, 1.5, 0.0),
        3,
        2.4,
        80,
    )  # alias 6: 5 hops from the goal, the start 3
    assert loc.fired and ep["success"], (ep, [(r["status"], r["map_vertex"], r["path_hops"]) for r in rows])
    turning = [r for r in rows if r["status"] == "look-around"]
    if lookaround:
        assert ep["lookarounds"] == 1 and 0 < len(turning) < LookAround(cfg, ctrl.max_w).turn_steps
    else:
        assert ep["lookarounds"] == 0 and not turning


class _AliasWhileAligning(OracleLocalizer):
    """The nearest view facing within 45 degrees of the robot, except that once the robot has turned
    0.3 rad away from east within ``near`` of the goal view's place it reports view ``alias`` (a
    replan while the controller aligns at the goal, as when a turn at the place shows other views)."""

    def __init__(self, poses, agent, goal: int, alias: int, near: float) -> None:
        super().__init__(poses, agent)
        self.goal, self.alias, self.near = goal, alias, near

    def update(self, descriptor):
        x, y, yaw = self.agent.pose
        v = self.alias
        if math.hypot(self.poses[self.goal, 0] - x, self.poses[self.goal, 1] - y) >= self.near or abs(yaw) < 0.3:
            d = np.hypot(self.poses[:, 0] - x, self.poses[:, 1] - y)
            v = int(np.argmin(np.where(np.cos(self.poses[:, 2] - yaw) >= math.cos(math.pi / 4), d, np.inf)))
        b = np.zeros(len(self.poses))
        b[v] = 1.0
        return StepResult(v, 1.0, 0.0, 0.0, np.array([v] * 5), b)


@pytest.mark.parametrize("lock", [False, True])
def test_the_goal_lock_finishes_the_turn_at_the_goal_whatever_a_replan_says(lock) -> None:
    # east-facing views 0..2 at x = 0.5..2.5, the goal view 3 at x = 3.5 facing north (+y), a loop of
    # west-facing views 4..8 at x = 0.5..4.5 joined at the left end: view 8 is 8 hops from the goal
    poses = np.array(
        [(0.5, 1.5, 0.0), (1.5, 1.5, 0.0), (2.5, 1.5, 0.0), (3.5, 1.5, math.pi / 2)]
        + [(0.5 + k, 1.5, math.pi) for k in range(5)]
    )
    edges = [(0, 1), (1, 2), (2, 3), (4, 5), (5, 6), (6, 7), (7, 8), (0, 4)]
    cfg = NavigateConfig(controller="privileged", goal_lock=lock, success_radius_m=0.5)
    ep, rows, _, _ = _corridor_episode(
        (40, 60),
        poses,
        edges,
        cfg,
        lambda agent: _AliasWhileAligning(poses, agent, goal=3, alias=8, near=0.35),
        (0.6, 1.5, 0.0),
        3,
        2.9,
        50,
    )
    trace = [(r["status"], r["map_vertex"], r["target"], round(r["goal_distance_m"], 2)) for r in rows]
    assert any(r["status"] == "align" and r["target"] == 3 for r in rows), trace  # it reached the goal's place
    assert any(r["map_vertex"] == 8 for r in rows), trace  # ... and the alias replanned while it turned there
    if lock:
        assert ep["success"] and rows[-1]["status"] == "arrived", trace
    else:
        assert not ep["success"], trace  # the replan took it away from the goal it had reached


def test_missing_goal_image_is_a_user_error(tmp_path: Path) -> None:
    from pipeline.artifacts import RunLayout
    from pipeline.replay.navigation import main

    with pytest.raises(UserError, match="goal image not found"):
        main(
            NavigateConfig(),
            LocalizeConfig(),
            RunLayout(tmp_path / "run"),
            DatasetLayout(tmp_path / "w"),
            1,
            goal_image=tmp_path / "nope.jpg",
        )


def test_cli_bad_navigation_input_is_one_line(tmp_path: Path) -> None:
    from tests.conftest import run_cli

    r = run_cli("navigate", str(tmp_path), "--stream", str(tmp_path))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --stream: ") and "--goal-image" in lines[0]
