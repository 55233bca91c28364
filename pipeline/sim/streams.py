"""Recorded streams: continuous camera trajectories through a world, away from the mapping poses.

A stream follows a route on the ground-truth graph (shortest paths between random far-apart
goals, so it crosses junctions and closes loops), smoothed into a curve, with a varying speed,
a smooth lateral offset from the skeleton (bounded by the free space) and a smooth heading
jitter around the direction of travel. Every frame records its pose, its nearest GT node
(Euclidean, ties to the smaller id) and a ``difficult`` flag: near a junction node (< 0.75 m),
on a loop closure (within 1 m of a place this stream passed >= 15 s earlier) or inside an
aliasing zone (a room whose texture set is shared with another room).

A node path (:func:`plan_node_path`, the paper's localization protocol) visits GT nodes instead:
consecutive frames stand at GT-adjacent nodes of random shortest-path legs, each frame a small
position/heading error away from its node and facing the next node.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from pipeline.sim.worlds import wrap_angle

__all__ = ["StreamPlan", "nearest_node", "plan_node_path", "plan_stream"]

_JUNCTION_NEAR_M = 0.75
_LOOP_NEAR_M = 1.0
_LOOP_AGO_S = 15.0


@dataclass
class StreamPlan:
    """Poses of one stream: ``t [T]`` s, ``xy [T x 2]`` m, ``yaw [T]`` rad, ``node_id [T]``, ``difficult [T]``."""

    t: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    node_id: np.ndarray
    difficult: np.ndarray


def nearest_node(nodes_xy: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Nearest node of each point (Euclidean; ties go to the smaller node id): ``[T]`` int.

    Uses a KD-tree for candidates, then breaks exact ties by id.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(nodes_xy)
    k = min(4, len(nodes_xy))
    d, idx = tree.query(xy, k=k)
    d = np.asarray(d).reshape(len(xy), k)
    idx = np.asarray(idx).reshape(len(xy), k)
    out = np.empty(len(xy), np.int64)
    for i in range(len(xy)):
        best = d[i].min()
        out[i] = int(np.min(idx[i][d[i] <= best + 1e-12]))
    return out


def _free_at(p: np.ndarray, free: np.ndarray, origin_m: tuple[float, float], resolution_m: float) -> np.ndarray:
    """Whether each point of ``p [N x 2]`` (m) falls on a True cell of the grid ``free`` (cell (0, 0)
    at ``origin_m``, ``resolution_m`` per cell; outside the grid = not free): ``[N]`` bool."""
    c = np.floor((p[:, 0] - origin_m[0]) / resolution_m).astype(np.int64)
    r = np.floor((p[:, 1] - origin_m[1]) / resolution_m).astype(np.int64)
    ok = (r >= 0) & (r < free.shape[0]) & (c >= 0) & (c < free.shape[1])
    out = np.zeros(len(p), bool)
    out[ok] = free[r[ok], c[ok]]
    return out


def _lowpass_noise(rng: np.random.Generator, n: int, sigma_samples: float) -> np.ndarray:
    """Smooth noise with unit-ish standard deviation, ``[n]``."""
    x = ndimage.gaussian_filter1d(rng.standard_normal(n + 64), sigma_samples, mode="wrap")[32 : 32 + n]
    return x / max(float(x.std()), 1e-9)


def plan_stream(
    rng: np.random.Generator,
    nodes_xy: np.ndarray,
    junction: np.ndarray,
    edges: np.ndarray,
    edge_len: np.ndarray,
    free: np.ndarray,
    origin_m: tuple[float, float],
    resolution_m: float,
    frames: int,
    dt_s: float = 0.2,
    room_alias: np.ndarray | None = None,
    room_lookup: object | None = None,
) -> StreamPlan:
    """Plan one stream of ``frames`` poses (see the module docstring).

    Args:
        nodes_xy: ``[N x 2]`` GT node positions, m; junction: ``[N]`` bool.
        edges: ``[E x 2]`` GT edges; edge_len: ``[E]`` their geodesic lengths, m.
        free: ``[ny x nx]`` bool, cells where the robot centre may be (inflated free space).
        room_alias / room_lookup: ``room_lookup(xy [T x 2]) -> room index [T]`` and a per-room bool
            "in an aliasing zone" array, for the difficult flag.
    """
    import networkx as nx

    G = _graph(len(nodes_xy), edges, edge_len)
    comp = max(nx.connected_components(G), key=len)
    members = sorted(comp)
    speed_mean = 0.5  # m/s
    need = frames * dt_s * speed_mean * 1.3 + 2.0
    cur = members[int(rng.integers(len(members)))]
    route = [cur]
    length = 0.0
    tries = 0
    while length < need and tries < 200:
        tries += 1
        dist = nx.single_source_dijkstra_path_length(G, cur, weight="weight")
        far = [n for n in members if dist.get(n, 0.0) >= 4.0 and n != route[-1]]
        if not far:
            far = [n for n in members if n != cur]
        if not far:
            break
        goal = far[int(rng.integers(len(far)))]
        path = nx.dijkstra_path(G, cur, goal, weight="weight")
        for a, b in itertools.pairwise(path):
            length += float(np.hypot(*(nodes_xy[b] - nodes_xy[a])))
        route += path[1:]
        cur = goal
    poly = nodes_xy[route]
    # resample the polyline every 5 cm, smooth it, keep smoothed points only where free
    seg = np.hypot(*np.diff(poly, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    poly = poly[keep]
    seg = np.hypot(*np.diff(poly, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] <= 0.0:
        poly = np.vstack([poly[0], poly[0] + 1e-3])
        arc = np.array([0.0, 1e-3])
    s = np.arange(0.0, arc[-1], 0.05)
    path = np.stack([np.interp(s, arc, poly[:, 0]), np.interp(s, arc, poly[:, 1])], axis=1)

    def is_free(p: np.ndarray) -> np.ndarray:
        return _free_at(p, free, origin_m, resolution_m)

    smooth = ndimage.gaussian_filter1d(path, 6.0, axis=0, mode="nearest")
    bad = ~is_free(smooth)
    smooth[bad] = path[bad]
    # tangent and a smooth lateral offset (<= 0.15 m), halved until the point is free
    tang = np.gradient(smooth, axis=0)
    tn = np.linalg.norm(tang, axis=1, keepdims=True)
    tang = tang / np.maximum(tn, 1e-9)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    offset = 0.12 * _lowpass_noise(rng, len(smooth), 40.0)
    offset = np.clip(offset, -0.15, 0.15)
    moved = smooth + normal * offset[:, None]
    for _ in range(4):
        bad = ~is_free(moved)
        if not bad.any():
            break
        offset[bad] *= 0.5
        moved = smooth + normal * offset[:, None]
    moved[~is_free(moved)] = smooth[~is_free(moved)]
    s2 = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(moved, axis=0).T))])
    # speed varies smoothly in [0.25, 0.75] m/s
    speed = np.clip(speed_mean + 0.15 * _lowpass_noise(rng, frames, 8.0), 0.25, 0.75)
    pos = np.concatenate([[0.0], np.cumsum(speed[:-1] * dt_s)])
    pos = np.minimum(pos, s2[-1])
    xy = np.stack([np.interp(pos, s2, moved[:, 0]), np.interp(pos, s2, moved[:, 1])], axis=1)
    # heading: direction of travel (looked ahead 0.3 m) + smooth jitter (std ~ 8 deg, <= 20 deg)
    ahead = np.minimum(pos + 0.3, s2[-1])
    xa = np.stack([np.interp(ahead, s2, moved[:, 0]), np.interp(ahead, s2, moved[:, 1])], axis=1)
    d = xa - xy
    yaw = np.arctan2(d[:, 1], d[:, 0])
    still = np.hypot(d[:, 0], d[:, 1]) < 1e-6
    if still.any():
        yaw[still] = yaw[~still][-1] if (~still).any() else 0.0
    jitter = np.clip(math.radians(8.0) * _lowpass_noise(rng, frames, 5.0), -math.radians(20), math.radians(20))
    yaw = wrap_angle(yaw + jitter)
    t = np.arange(frames) * dt_s
    node_id = nearest_node(nodes_xy, xy)
    # difficult flags
    jn = nodes_xy[junction]
    difficult = np.zeros(frames, bool)
    if len(jn):
        from scipy.spatial import cKDTree

        dj, _ = cKDTree(jn).query(xy)
        difficult |= dj < _JUNCTION_NEAR_M
    lag = round(_LOOP_AGO_S / dt_s)
    for i in range(lag, frames):
        past = xy[: i - lag + 1]
        if np.min(np.hypot(past[:, 0] - xy[i, 0], past[:, 1] - xy[i, 1])) < _LOOP_NEAR_M:
            difficult[i] = True
    if room_alias is not None and room_lookup is not None:
        rooms = room_lookup(xy)  # type: ignore[operator]
        difficult |= room_alias[rooms]
    return StreamPlan(t=t, xy=xy, yaw=yaw, node_id=node_id, difficult=difficult)


def _graph(n: int, edges: np.ndarray, edge_len: np.ndarray):  # -> networkx.Graph
    import networkx as nx

    G = nx.Graph()
    G.add_nodes_from(range(n))
    for (a, b), w in zip(edges.tolist(), edge_len.tolist(), strict=True):
        G.add_edge(a, b, weight=w)
    return G


def plan_node_path(
    rng: np.random.Generator,
    nodes_xy: np.ndarray,
    junction: np.ndarray,
    edges: np.ndarray,
    edge_len: np.ndarray,
    n_nodes: int,
    free: np.ndarray | None = None,
    origin_m: tuple[float, float] = (0.0, 0.0),
    resolution_m: float = 0.05,
    jitter_m: float = 0.1,
    jitter_yaw_rad: float = math.radians(5.0),
    min_goal_m: float = 4.0,
    dt_s: float = 1.0,
    view_yaw: list[np.ndarray] | None = None,
) -> StreamPlan:
    """A random walk of ``n_nodes`` frames over GT nodes: legs are shortest paths to random goals at
    least ``min_goal_m`` away (geodesic) inside the largest GT component, so a path crosses junctions
    and may revisit places.

    Frame i stands near route node r_i: position r_i + a uniform offset in a disc of ``jitter_m``
    (redrawn, then dropped, where it would leave ``free``), heading towards r_{i+1} (the last frame
    keeps the previous heading) or, with ``view_yaw``, the capture heading of r_i nearest to that
    direction (the robot looks where the map looked from this node), + normal noise of std
    ``jitter_yaw_rad`` clipped at 3 std.
    ``node_id`` is the nearest GT node of the frame's position (as for continuous streams), which is
    r_i unless the offset crosses half the node spacing. ``difficult``: junction nodes, and nodes the
    path has visited before (loops).

    Args:
        nodes_xy: ``[N x 2]`` GT node positions, m; junction: ``[N]`` bool.
        edges: ``[E x 2]`` GT edges; edge_len: ``[E]`` their geodesic lengths, m.
        free: ``[ny x nx]`` bool grid of allowed positions (None: no check); origin_m and
            resolution_m place its cell (0, 0).
        view_yaw: per node, the headings (rad) of its mapping images (``[k]`` each; empty = none).
    """
    import networkx as nx

    if n_nodes < 1:
        raise ValueError(f"a node path needs at least one node, got {n_nodes}")
    G = _graph(len(nodes_xy), edges, edge_len)
    members = sorted(max(nx.connected_components(G), key=len))
    if len(members) < 2:
        raise ValueError("the ground-truth graph has no edge: no node path to walk")
    route = [members[int(rng.integers(len(members)))]]
    while len(route) < n_nodes:
        cur = route[-1]
        dist = nx.single_source_dijkstra_path_length(G, cur, weight="weight")
        far = [v for v in members if dist.get(v, 0.0) >= min_goal_m]
        if not far:
            far = [v for v in members if v != cur]
        goal = far[int(rng.integers(len(far)))]
        route += nx.dijkstra_path(G, cur, goal, weight="weight")[1:]
    route = route[:n_nodes]

    def is_free(p: np.ndarray) -> bool:
        return free is None or bool(_free_at(p[None, :], free, origin_m, resolution_m)[0])

    xy = np.empty((n_nodes, 2))
    yaw = np.empty(n_nodes)
    for i, v in enumerate(route):
        base = nodes_xy[v]
        xy[i] = base
        for _ in range(8):
            rad = jitter_m * math.sqrt(float(rng.random()))
            ang = 2.0 * math.pi * float(rng.random())
            cand = base + rad * np.array([math.cos(ang), math.sin(ang)])
            if is_free(cand):
                xy[i] = cand
                break
        if i + 1 < n_nodes:
            d = nodes_xy[route[i + 1]] - base
            yaw[i] = math.atan2(d[1], d[0])
        else:
            yaw[i] = yaw[i - 1] if i else 0.0
    if view_yaw is not None:
        for i, v in enumerate(route):
            views = np.asarray(view_yaw[v], np.float64)
            if views.size:
                yaw[i] = views[np.argmin(np.abs(wrap_angle(views - yaw[i])))]
    noise = np.clip(rng.standard_normal(n_nodes), -3.0, 3.0) * jitter_yaw_rad
    yaw = wrap_angle(yaw + noise)
    seen: set[int] = set()
    revisit = np.zeros(n_nodes, bool)
    for i, v in enumerate(route):
        revisit[i] = v in seen
        seen.add(v)
    difficult = np.asarray(junction, bool)[route] | revisit
    return StreamPlan(
        t=np.arange(n_nodes) * dt_s,
        xy=xy,
        yaw=yaw,
        node_id=nearest_node(nodes_xy, xy),
        difficult=difficult,
    )
