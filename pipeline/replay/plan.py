"""BASS: Belief-Aware Subgoal Search on the topological map, and simulated navigation rollouts.

Planning (paper §BASS, appendix Alg. 2):

- goal identification: ``v_g = argmax_i z_g . z_i`` over the map descriptors;
- global plan: the *widest* path from the MAP vertex to ``v_g``, i.e. the path maximising its
  weakest edge weight (``conf(P) = min W_ij``), ties broken by fewer hops (:func:`widest_path`);
- subgoal: ``k* = argmax_k b_t(P_k)``, subgoal ``P_{min(k* + Delta, |P| - 1)}``;
- deviation and replanning: replan from the MAP vertex when it is not on the path, when its
  hop distance to the current subgoal exceeds ``D_thres`` (3), or when the belief *mass* on the
  path drops below ``on_path_min_prob`` (the appendix takes the *maximum* belief on the path;
  with flat beliefs on large maps that would replan at every step, the mass is what the config
  names);
- termination: success when the belief on ``v_g`` exceeds ``success_prob`` (0.5) *and* the robot
  is within ``success_radius_m`` of the goal image's pose (so a confidently wrong belief fails).

Execution: the paper drives towards each subgoal image with a learned image-goal controller
(ViNT / NoMaD), which we do not have. :class:`OracleController` is an honest stand-in: it is
*privileged*, driving towards the recorded pose of the subgoal image (from the dataset's
images.parquet) along the free-space geodesic of the occupancy grid. Localization, subgoal
choice, deviation detection and replanning stay purely visual (BPL on the rendered views); only
the low-level "go to that image" skill is idealised, so success rates here bound what a learned
controller would reach and are not comparable with the paper's absolute numbers.

Poses follow the project convention: ``x_m``, ``y_m`` on the floor, ``yaw_rad`` counter-clockwise
from +x; the agent's pose is world_from_robot.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.artifacts import DatasetLayout, RunLayout, fingerprint, read_table, write_json, write_table
from pipeline.config import LocalizeConfig, NavigateConfig, config_hash, to_dict
from pipeline.errors import UserError
from pipeline.log import progress

if TYPE_CHECKING:
    from pipeline.replay.bpl import Localizer, StepResult
    from pipeline.replay.mapdata import MapData

__all__ = [
    "Adjacency",
    "BASSPlanner",
    "Decision",
    "OracleController",
    "bottleneck",
    "build_adjacency",
    "hop_distance",
    "main",
    "run_episode",
    "widest_path",
]

log = logging.getLogger(__name__)

Adjacency = list[list[tuple[int, float]]]  # vertex -> [(neighbour, weight)], neighbours sorted


def build_adjacency(n: int, i: np.ndarray, j: np.ndarray, w: np.ndarray) -> Adjacency:
    """Undirected weighted adjacency lists (parallel edges keep their largest weight)."""
    best: dict[tuple[int, int], float] = {}
    for a, b, c in zip(np.asarray(i).tolist(), np.asarray(j).tolist(), np.asarray(w, dtype=float).tolist()):
        if a == b:
            continue
        key = (a, b) if a < b else (b, a)
        best[key] = max(best.get(key, -math.inf), c)
    adj: Adjacency = [[] for _ in range(n)]
    for (a, b), c in best.items():
        adj[a].append((b, c))
        adj[b].append((a, c))
    for row in adj:
        row.sort()
    return adj


def _as_adjacency(edges: Adjacency | np.ndarray | Sequence[tuple[int, int, float]]) -> Adjacency:
    if isinstance(edges, list) and (not edges or isinstance(edges[0], list)):
        return edges  # already adjacency lists
    arr = np.asarray(edges, dtype=float).reshape(-1, 3)
    i, j = arr[:, 0].astype(np.int64), arr[:, 1].astype(np.int64)
    n = int(max(i.max(initial=-1), j.max(initial=-1)) + 1)
    return build_adjacency(n, i, j, arr[:, 2])


def widest_path(
    edges: Adjacency | np.ndarray | Sequence[tuple[int, int, float]], source: int, target: int
) -> list[int]:
    """Max-min (bottleneck) path from ``source`` to ``target``; ties broken by fewer hops.

    edges: adjacency lists (:func:`build_adjacency`) or an [E x 3] array / list of (i, j, weight).
    Two passes, both O(E log V) or better: a modified Dijkstra (heapq, max-heap on the
    bottleneck) finds the best bottleneck B*; a breadth-first search over edges of weight >= B*
    then returns the fewest-hop path among the paths achieving it (a single lexicographic
    Dijkstra would not be exact: a wider prefix can force a longer path to the same bottleneck).
    Returns [] when ``target`` is unreachable, ``[source]`` when they coincide.
    """
    adj = _as_adjacency(edges)
    n = len(adj)
    if not (0 <= source < n and 0 <= target < n):
        return []
    if source == target:
        return [source]
    width = [-math.inf] * n
    width[source] = math.inf
    heap = [(-math.inf, source)]
    done = [False] * n
    while heap:
        neg, v = heapq.heappop(heap)
        if done[v]:
            continue
        done[v] = True
        if v == target:
            break
        wv = -neg
        for u, c in adj[v]:
            cand = min(wv, c)
            if cand > width[u]:
                width[u] = cand
                heapq.heappush(heap, (-cand, u))
    best = width[target]
    if best == -math.inf:
        return []
    parent = [-1] * n
    parent[source] = source
    queue = deque([source])
    while queue:
        v = queue.popleft()
        if v == target:
            break
        for u, c in adj[v]:
            if c >= best and parent[u] < 0:
                parent[u] = v
                queue.append(u)
    path = [target]
    while path[-1] != source:
        path.append(parent[path[-1]])
    return path[::-1]


def bottleneck(adj: Adjacency, path: Sequence[int]) -> float:
    """The smallest edge weight along ``path`` (inf for a single vertex)."""
    out = math.inf
    for a, b in itertools.pairwise(path):
        out = min(out, max((c for u, c in adj[a] if u == b), default=-math.inf))
    return out


def hop_distance(adj: Adjacency, source: int, target: int, limit: int) -> int:
    """Hop distance from ``source`` to ``target``, or ``limit + 1`` when it exceeds ``limit``."""
    if source == target:
        return 0
    seen = {source}
    frontier = [source]
    for d in range(1, limit + 1):
        nxt = []
        for v in frontier:
            for u, _ in adj[v]:
                if u == target:
                    return d
                if u not in seen:
                    seen.add(u)
                    nxt.append(u)
        frontier = nxt
    return limit + 1


@dataclass
class Decision:
    """What BASS decided after one observation.

    map_vertex: MAP vertex of the belief; subgoal: vertex to drive to; path: current global plan;
    replanned / reason: whether (and why: 'start', 'off-path', 'far-from-subgoal', 'low-mass',
    'no-path') the plan was recomputed; on_path_mass: belief mass on the plan; goal_prob: belief
    on the goal vertex; done: the belief on the goal exceeds the success threshold.
    """

    map_vertex: int
    subgoal: int
    path: list[int]
    replanned: bool
    reason: str
    on_path_mass: float
    goal_prob: float
    done: bool
    step: StepResult | None = field(default=None, repr=False)


class BASSPlanner:
    """Belief-aware subgoal search over a map (vertices = map images).

    graph: anything with ``n``, ``edge_i``, ``edge_j``, ``edge_weight`` and ``descriptors``
    [N x D] (e.g. :class:`pipeline.replay.mapdata.MapData`); filter: a localizer (BPL) over the same
    vertices; cfg: :class:`NavigateConfig`.
    """

    def __init__(self, graph: MapData | Any, filter: Localizer, cfg: NavigateConfig) -> None:
        self.cfg = cfg
        self.filter = filter
        self.descriptors = np.asarray(graph.descriptors, dtype=np.float32)
        self.adj = build_adjacency(int(graph.n), graph.edge_i, graph.edge_j, graph.edge_weight)
        self.goal: int = -1
        self.path: list[int] = []
        self.replans = 0

    def set_goal(self, goal_descriptor: np.ndarray) -> int:
        """Goal identification: the vertex whose descriptor is most similar to the goal image's."""
        self.goal = int(np.argmax(self.descriptors @ np.asarray(goal_descriptor, dtype=np.float32)))
        return self.goal

    def _plan(self, start: int) -> list[int]:
        return widest_path(self.adj, start, self.goal)

    def start(self, descriptor: np.ndarray) -> Decision:
        """Reset the belief, localize on the first observation and make the first plan."""
        if self.goal < 0:
            raise RuntimeError("call set_goal() first")
        self.filter.reset()
        self.replans = 0
        r = self.filter.update(descriptor)
        self.path = self._plan(r.estimate)
        return self._decide(r, replanned=True, reason="start" if self.path else "no-path")

    def step(self, descriptor: np.ndarray) -> Decision:
        """One closed-loop step: BPL update, deviation check (replan), look-ahead subgoal."""
        if not self.path:
            return self.start(descriptor)
        r = self.filter.update(descriptor)
        b, v = r.belief, r.estimate
        reason = ""
        mass = float(b[self.path].sum())
        if v not in self.path:
            reason = "off-path"
        elif hop_distance(self.adj, v, self._subgoal(b), self.cfg.deviation_hops) > self.cfg.deviation_hops:
            reason = "far-from-subgoal"
        elif mass < self.cfg.on_path_min_prob:
            reason = "low-mass"
        if reason:
            path = self._plan(v)
            if path:
                self.path = path
                self.replans += 1
            else:
                reason = "no-path"  # MAP vertex in another component: keep the old plan
        return self._decide(r, replanned=bool(reason) and reason != "no-path", reason=reason)

    def _subgoal(self, belief: np.ndarray) -> int:
        k = int(np.argmax(belief[self.path]))
        return self.path[min(k + self.cfg.lookahead, len(self.path) - 1)]

    def _decide(self, r: StepResult, replanned: bool, reason: str) -> Decision:
        b = r.belief
        path = self.path or [r.estimate]
        goal_prob = float(b[self.goal])
        return Decision(
            map_vertex=int(r.estimate),
            subgoal=self._subgoal(b) if self.path else int(r.estimate),
            path=list(path),
            replanned=replanned,
            reason=reason,
            on_path_mass=float(b[path].sum()),
            goal_prob=goal_prob,
            done=goal_prob > self.cfg.success_prob,
            step=r,
        )


class OracleController:
    """Privileged local controller: drive to a pose along the free-space geodesic.

    A stand-in for the paper's learned image-goal controller (see the module docstring). It reads
    the agent's occupancy grid (``occupancy``, ``clearance_m``, ``robot_radius_m``, ``origin_m``,
    ``resolution_m`` of :class:`pipeline.sim.rollout.Agent`), computes one geodesic distance field
    per goal cell (skimage MCP, cached) and steers towards the lowest-distance point on a circle of
    ``lookahead_m`` around the robot; at the goal it turns in place to the goal's heading so the
    view matches the subgoal image.
    """

    def __init__(
        self, agent: Any, max_speed_mps: float = 0.5, max_turn_radps: float = 1.5, lookahead_m: float = 0.4
    ) -> None:
        self.agent = agent
        self.max_v = float(max_speed_mps)
        self.max_w = float(max_turn_radps)
        self.lookahead = float(lookahead_m)
        self.free = np.asarray(agent.clearance_m) >= float(agent.robot_radius_m)
        self.origin = agent.origin_m
        self.res = float(agent.resolution_m)
        self._fields: dict[tuple[int, int], np.ndarray] = {}

    def _cell(self, x: float, y: float) -> tuple[int, int] | None:
        c = math.floor((x - self.origin[0]) / self.res)
        r = math.floor((y - self.origin[1]) / self.res)
        if 0 <= r < self.free.shape[0] and 0 <= c < self.free.shape[1]:
            return r, c
        return None

    def _nearest_free(self, cell: tuple[int, int]) -> tuple[int, int]:
        if self.free[cell]:
            return cell
        rows, cols = np.nonzero(self.free)
        k = int(np.argmin((rows - cell[0]) ** 2 + (cols - cell[1]) ** 2))
        return int(rows[k]), int(cols[k])

    def field(self, x: float, y: float) -> np.ndarray:
        """Geodesic distance field [ny x nx] (m, inf where unreachable) to the free cell nearest (x, y)."""
        from skimage.graph import MCP_Geometric

        r = min(max(0, math.floor((y - self.origin[1]) / self.res)), self.free.shape[0] - 1)
        c = min(max(0, math.floor((x - self.origin[0]) / self.res)), self.free.shape[1] - 1)
        cell = self._nearest_free((r, c))
        if cell not in self._fields:
            cost = np.where(self.free, 1.0, np.inf)
            cum, _ = MCP_Geometric(cost, fully_connected=True).find_costs([cell])
            self._fields[cell] = cum * self.res
        return self._fields[cell]

    def distance(self, x: float, y: float, goal_x: float, goal_y: float) -> float:
        cell = self._cell(x, y)
        if cell is None:
            return math.inf
        return float(self.field(goal_x, goal_y)[cell])

    def command(self, goal: tuple[float, float, float], reached_m: float = 0.25) -> tuple[float, float]:
        """(v m/s, omega rad/s) towards ``goal`` = (x, y, yaw)."""
        x, y, yaw = self.agent.pose
        gx, gy, gyaw = goal
        f = self.field(gx, gy)
        here = self._cell(x, y)
        d_here = float(f[here]) if here is not None else math.inf
        if d_here <= reached_m or math.hypot(gx - x, gy - y) <= reached_m:
            err = math.atan2(math.sin(gyaw - yaw), math.cos(gyaw - yaw))
            return 0.0, float(np.clip(2.0 * err, -self.max_w, self.max_w))
        best, heading = d_here, math.atan2(gy - y, gx - x)
        for a in np.linspace(-math.pi, math.pi, 24, endpoint=False):
            c = self._cell(x + self.lookahead * math.cos(a), y + self.lookahead * math.sin(a))
            if c is not None and float(f[c]) < best:
                best, heading = float(f[c]), float(a)
        err = math.atan2(math.sin(heading - yaw), math.cos(heading - yaw))
        omega = float(np.clip(2.0 * err, -self.max_w, self.max_w))
        v = self.max_v * max(0.0, math.cos(err)) ** 2
        return v, omega


def run_episode(
    planner: BASSPlanner,
    agent: Any,
    controller: OracleController,
    observe: Callable[[], np.ndarray],
    goal_descriptor: np.ndarray,
    goal_pose: tuple[float, float, float],
    vertex_pose: np.ndarray,
    cfg: NavigateConfig,
    kidnap: tuple[int, tuple[float, float, float]] | None = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """One closed-loop BASS rollout from the agent's current pose.

    observe: returns the descriptor [D] of the current view (render + encode); vertex_pose:
    [N x 3] recorded (x, y, yaw) of every map vertex (NaN when unknown); kidnap: optional
    (step, pose) teleport. Returns the episode metrics and one row per step.
    """
    planner.set_goal(goal_descriptor)
    x0, y0, _ = agent.pose
    geodesic = controller.distance(x0, y0, goal_pose[0], goal_pose[1])
    decision = planner.start(observe())
    rows: list[dict[str, Any]] = []
    length, collisions, success, steps = 0.0, 0, False, 0
    target_vertex, last_seen = decision.subgoal, decision.subgoal
    for step in range(cfg.max_steps):
        x, y, yaw = agent.pose
        row = {"step": step, "x_m": x, "y_m": y, "yaw_rad": yaw}
        row.update(map_vertex=decision.map_vertex, subgoal=decision.subgoal, replanned=decision.replanned)
        rows.append(row)
        steps = step + 1
        if decision.done:
            success = controller.distance(x, y, goal_pose[0], goal_pose[1]) <= cfg.success_radius_m
            break
        if kidnap is not None and step == kidnap[0]:
            agent.kidnap(*kidnap[1])
        else:
            target_vertex = _commit(target_vertex, decision.subgoal, last_seen, planner.goal, vertex_pose, agent)
            last_seen = decision.subgoal
            sub = vertex_pose[target_vertex]
            target = goal_pose if target_vertex == planner.goal or not np.isfinite(sub).all() else tuple(sub)
            v, omega = controller.command(target)
            if agent.step(v, omega, cfg.dt_s):
                collisions += 1
                agent.step(0.0, controller.max_w, cfg.dt_s)  # turn away in place
            nx_, ny_, _ = agent.pose
            length += math.hypot(nx_ - x, ny_ - y)
        decision = planner.step(observe())
    spl = float(success) * (geodesic / max(length, geodesic) if geodesic > 0 and math.isfinite(geodesic) else 1.0)
    episode = {
        "success": bool(success),
        "spl": spl,
        "path_length_m": length,
        "geodesic_m": geodesic if math.isfinite(geodesic) else float("nan"),
        "collisions": collisions,
        "replans": planner.replans,
        "steps": steps,
        "goal_vertex": planner.goal,
    }
    return episode, rows


def _commit(current: int, proposed: int, last: int, goal: int, vertex_pose: np.ndarray, agent: Any) -> int:
    """The subgoal the controller drives to: BASS's proposal, debounced.

    A one-step flicker of the MAP vertex between two places makes BASS alternate between two
    subgoals, and a controller that obeys each one turns back and forth on the spot. The target
    therefore changes only when the proposal is the same two steps in a row, when the current
    target is reached, or when the proposal is the goal; an intermediate subgoal the robot
    already stands on is skipped in favour of keeping the current target.
    """
    x, y, _ = agent.pose
    pose = vertex_pose[proposed]
    at_proposed = np.isfinite(pose).all() and math.hypot(pose[0] - x, pose[1] - y) <= 0.3
    cur = vertex_pose[current]
    reached = not np.isfinite(cur).all() or math.hypot(cur[0] - x, cur[1] - y) <= 0.3
    if proposed == goal or (proposed == last and not at_proposed) or reached:
        return proposed
    return current


def _vertex_poses(md: MapData, world: DatasetLayout) -> np.ndarray:
    """Recorded (x, y, yaw) [N x 3] of every map vertex, joined by image path (NaN when unknown)."""
    imgs = read_table(md.run.images, "images", columns=["image_id", "path"]).to_pydict()
    dimg = read_table(world.images, "dataset_images").to_pydict()
    pose_of = {f: (x, y, w) for f, x, y, w in zip(dimg["file"], dimg["x_m"], dimg["y_m"], dimg["yaw_rad"])}
    path_of = dict(zip(imgs["image_id"], imgs["path"]))
    out = np.full((md.n, 3), np.nan)
    for k, v in enumerate(md.vertex_ids.tolist()):
        p = pose_of.get(path_of.get(v, ""))
        if p is not None:
            out[k] = [np.nan if c is None else c for c in p]
    return out


def _valid_start(
    agent: Any, controller: OracleController, pose: np.ndarray, goal: tuple[float, float], cfg: NavigateConfig
) -> bool:
    if agent.collides(float(pose[0]), float(pose[1])):
        return False
    d = controller.distance(float(pose[0]), float(pose[1]), goal[0], goal[1])
    return cfg.min_start_goal_m <= d < math.inf


def main(cfg: NavigateConfig, loc_cfg: LocalizeConfig, run: RunLayout, world: DatasetLayout, episodes: int) -> Path:
    """Simulated BASS rollouts in ``world`` on the map of ``run``.

    Writes RUN/navigation/episodes.parquet, trajectories.parquet and summary.json (SR, SPL,
    collisions, replans). Episodes: a seeded goal map image and a start at another map image's
    pose at least ``min_start_goal_m`` away (geodesic); the goal image is a fresh render at the
    goal pose, encoded like the stream frames.
    """
    from pipeline.mapping.descriptors import QueryEncoder
    from pipeline.replay.bpl import BPLFilter
    from pipeline.replay.mapdata import load_map
    from pipeline.sim.rollout import Agent

    if episodes < 1:
        raise UserError("--episodes", "must be >= 1")
    if not world.occupancy.is_file():
        raise UserError(world.occupancy, "missing: navigation needs a simulated world")
    md = load_map(run)
    poses = _vertex_poses(md, world)
    known = np.flatnonzero(np.isfinite(poses).all(axis=1))
    if known.size < 2:
        raise UserError(world.images, "fewer than two map images have a recorded pose in this world")
    agent = Agent.from_dataset(world, robot_radius_m=cfg.robot_radius_m)
    encoder = QueryEncoder(run)
    if encoder.dim != md.descriptors.shape[1]:
        raise UserError(run.descriptors, f"descriptors have {md.descriptors.shape[1]} dims, the encoder {encoder.dim}")
    controller = OracleController(agent, max_speed_mps=cfg.max_speed_mps)
    planner = BASSPlanner(md, BPLFilter(md.transition(loc_cfg.hops), md.descriptors, loc_cfg), cfg)
    rng = np.random.default_rng(cfg.seed)

    def observe() -> np.ndarray:
        return encoder.encode(agent.observe())

    from pipeline.artifacts import TABLES

    ep_rows: dict[str, list] = {c: [] for c in TABLES["episodes"].names}
    traj: dict[str, list] = {c: [] for c in TABLES["trajectories"].names}
    for e in progress(range(episodes), desc="navigate", total=episodes, unit="episode"):
        goal_v = int(rng.choice(known))
        gx, gy, gyaw = (float(c) for c in poses[goal_v])
        starts = [int(v) for v in rng.permutation(known) if v != goal_v]
        start_v = next((v for v in starts if _valid_start(agent, controller, poses[v], (gx, gy), cfg)), None)
        if start_v is None:
            raise UserError(world.root, "no start pose reachable at the minimum distance from the goal")
        agent.reset(gx, gy, gyaw)
        goal_desc = encoder.encode(agent.observe())
        agent.reset(*(float(c) for c in poses[start_v]))
        result, rows = run_episode(planner, agent, controller, observe, goal_desc, (gx, gy, gyaw), poses, cfg)
        ep_rows["episode"].append(e)
        ep_rows["start_node"].append(agent.nearest_node(float(poses[start_v, 0]), float(poses[start_v, 1])))
        ep_rows["goal_image"].append(int(md.vertex_ids[goal_v]))
        for k in ("success", "spl", "path_length_m", "geodesic_m", "collisions", "replans", "steps"):
            ep_rows[k].append(result[k])
        for r in rows:
            traj["episode"].append(e)
            for k in ("step", "x_m", "y_m", "yaw_rad", "replanned"):
                traj[k].append(r[k])
            traj["map_vertex"].append(int(md.vertex_ids[r["map_vertex"]]))
            traj["subgoal"].append(int(md.vertex_ids[r["subgoal"]]))
        log.info("episode %d: success %s, SPL %.2f, %d replans", e, result["success"], result["spl"], result["replans"])
    chash = config_hash(cfg, loc_cfg, episodes)
    fp = fingerprint(md.edges_fp, md.descriptors_fp, str(world.root))
    out = run.navigation_dir / "episodes.parquet"
    write_table(out, "episodes", ep_rows, config_hash=chash, input_fingerprint=fp)
    write_table(
        run.navigation_dir / "trajectories.parquet", "trajectories", traj, config_hash=chash, input_fingerprint=fp
    )
    summary = {
        "episodes": episodes,
        "success_rate": float(np.mean(ep_rows["success"])),
        "spl": float(np.mean(ep_rows["spl"])),
        "collisions_mean": float(np.mean(ep_rows["collisions"])),
        "replans_mean": float(np.mean(ep_rows["replans"])),
        "controller": "oracle geodesic controller (privileged stand-in for an image-goal policy)",
        "navigate": to_dict(cfg),
        "localize": to_dict(loc_cfg),
    }
    write_json(run.navigation_dir / "summary.json", summary, config_hash=chash, input_fingerprint=fp)
    return out
