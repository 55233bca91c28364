"""BASS: Belief-Aware Subgoal Search on the topological map (planning only).

Planning (paper §BASS, appendix Alg. 2):

- goal identification: ``v_g = argmax_i z_g . z_i`` over the map descriptors;
- global plan: the *widest* path from the MAP vertex to ``v_g``, i.e. the path maximising its
  weakest edge weight (``conf(P) = min W_ij``), ties broken by fewer hops (:func:`widest_path`);
  the ablations plan the fewest hops or the smallest sum of 1 / W_ij (:func:`cheapest_path`,
  ``navigate.path_mode``);
- subgoal: ``k* = argmax_k b_t(P_k)``, subgoal ``P_{min(k* + Delta, |P| - 1)}``
  (``navigate.progress_ratchet``, not the paper's rule: ``k*`` never decreases between replans);
- deviation and replanning: replan from the MAP vertex when it is not on the path, when its
  hop distance to the current subgoal exceeds ``D_thres`` (3), or when the belief *mass* on the
  path drops below ``on_path_min_prob`` (the appendix takes the *maximum* belief on the path;
  with flat beliefs on large maps that would replan at every step, the mass is what the config
  names); ``navigate.replan = false`` (ablation) keeps the first plan;
- termination: the belief on ``v_g`` exceeds ``success_prob`` (0.5).

The closed loop (local controllers, episodes, metrics) is :mod:`pipeline.replay.navigation` and
:mod:`pipeline.replay.control`.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.config import NavigateConfig
from pipeline.errors import UserError

if TYPE_CHECKING:
    from pipeline.replay.bpl import Localizer, StepResult
    from pipeline.replay.mapdata import MapData

__all__ = [
    "Adjacency",
    "BASSPlanner",
    "Decision",
    "bottleneck",
    "build_adjacency",
    "cheapest_path",
    "components",
    "hop_distance",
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


def cheapest_path(adj: Adjacency, source: int, target: int, mode: str = "hops") -> list[int]:
    """Shortest path under an additive cost: ``hops`` (every edge costs 1: the shortest-hop
    baseline) or ``inverse`` (an edge costs 1 / W_ij: the 1/w baseline). Dijkstra (heapq); ties
    broken by vertex order. Returns [] when unreachable, ``[source]`` when they coincide."""
    n = len(adj)
    if not (0 <= source < n and 0 <= target < n):
        return []
    if source == target:
        return [source]
    dist = [math.inf] * n
    parent = [-1] * n
    dist[source] = 0.0
    heap = [(0.0, source)]
    while heap:
        d, v = heapq.heappop(heap)
        if d > dist[v]:
            continue
        if v == target:
            break
        for u, c in adj[v]:
            nd = d + (1.0 if mode == "hops" else 1.0 / max(c, 1e-9))
            if nd < dist[u]:
                dist[u], parent[u] = nd, v
                heapq.heappush(heap, (nd, u))
    if not math.isfinite(dist[target]):
        return []
    path = [target]
    while path[-1] != source:
        path.append(parent[path[-1]])
    return path[::-1]


def components(adj: Adjacency) -> np.ndarray:
    """Connected-component label [N] of every vertex (labels 0.., in order of the smallest vertex)."""
    label = np.full(len(adj), -1, dtype=np.int64)
    k = 0
    for s in range(len(adj)):
        if label[s] >= 0:
            continue
        label[s] = k
        queue = deque([s])
        while queue:
            v = queue.popleft()
            for u, _ in adj[v]:
                if label[u] < 0:
                    label[u] = k
                    queue.append(u)
        k += 1
    return label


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
        self._deviated = 0
        self._k = 0  # progress index on the plan (navigate.progress_ratchet: never decreases until a replan)

    def set_goal(self, goal_descriptor: np.ndarray) -> int:
        """Goal identification: the vertex whose descriptor is most similar to the goal image's."""
        self.goal = int(np.argmax(self.descriptors @ np.asarray(goal_descriptor, dtype=np.float32)))
        return self.goal

    def _plan(self, start: int) -> list[int]:
        mode = self.cfg.path_mode
        if mode == "widest":
            return widest_path(self.adj, start, self.goal)
        if mode in ("hops", "inverse"):
            return cheapest_path(self.adj, start, self.goal, mode)
        raise UserError("navigate.path_mode", f"unknown path mode '{mode}' (widest, hops, inverse)")

    def start(self, descriptor: np.ndarray) -> Decision:
        """Reset the belief, localize on the first observation and make the first plan."""
        if self.goal < 0:
            raise RuntimeError("call set_goal() first")
        self.filter.reset()
        self.replans = 0
        self._deviated = 0
        self._k = 0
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
        if v not in self.path and not self._near_path(v):
            reason = "off-path"
        elif hop_distance(self.adj, v, self._subgoal(b), self.cfg.deviation_hops) > self.cfg.deviation_hops:
            reason = "far-from-subgoal"
        elif mass < self.cfg.on_path_min_prob:
            reason = "low-mass"
        if reason and not self.cfg.replan:
            reason = ""  # ablation: follow the first plan whatever the belief says
        self._deviated = self._deviated + 1 if reason else 0
        if reason and self._deviated < self.cfg.replan_dwell:
            reason = ""  # a deviation must persist replan_dwell steps (1 = the paper: replan at once)
        if reason:
            path = self._plan(v)
            if path:
                self.path = path
                self.replans += 1
                self._k = 0
            else:
                reason = "no-path"  # MAP vertex in another component: keep the old plan
        return self._decide(r, replanned=bool(reason) and reason != "no-path", reason=reason)

    def _near_path(self, v: int) -> bool:
        """MAP vertex within ``off_path_hops`` hops of the plan (0 = on it, the paper's test)."""
        tol = self.cfg.off_path_hops
        if tol <= 0:
            return False
        on = set(self.path)
        seen, frontier = {v}, [v]
        for _ in range(tol):
            nxt = []
            for a in frontier:
                for u, _ in self.adj[a]:
                    if u in on:
                        return True
                    if u not in seen:
                        seen.add(u)
                        nxt.append(u)
            frontier = nxt
        return False

    def _subgoal(self, belief: np.ndarray) -> int:
        """``P[min(k* + Delta, |P| - 1)]`` with ``k* = argmax_k b(P_k)``; with ``progress_ratchet``,
        ``k*`` is at least the previous step's (progress along a plan is not undone by a belief that
        flickers back to an earlier vertex; a replan resets it)."""
        return self.path[min(self._progress(belief) + self.cfg.lookahead, len(self.path) - 1)]

    def _progress(self, belief: np.ndarray) -> int:
        """``k*`` on the current plan (never below the stored progress with ``progress_ratchet``)."""
        k = int(np.argmax(belief[self.path]))
        return max(k, self._k) if self.cfg.progress_ratchet else k

    def _decide(self, r: StepResult, replanned: bool, reason: str) -> Decision:
        b = r.belief
        path = self.path or [r.estimate]
        subgoal = self._subgoal(b) if self.path else int(r.estimate)
        if self.path:
            self._k = self._progress(b)  # only read back with progress_ratchet
        goal_prob = float(b[self.goal])
        return Decision(
            map_vertex=int(r.estimate),
            subgoal=subgoal,
            path=list(path),
            replanned=replanned,
            reason=reason,
            on_path_mass=float(b[path].sum()),
            goal_prob=goal_prob,
            done=goal_prob > self.cfg.success_prob,
            step=r,
        )
