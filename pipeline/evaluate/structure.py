"""Structural statistics of a graph given as an edge list, and the wall-crossing share of its edges.

``graph_structure`` works on a scipy.sparse adjacency (never a dense matrix). Shortest paths are
hop counts (unweighted), computed on the largest connected component by breadth-first search from
a block of source vertices at a time (a [64 x n] block, never [n x n]). Up to ``exact_limit``
vertices every vertex is a source and the numbers are exact; above it ``sample_sources`` seeded
random sources estimate the average path length, and the diameter is the largest eccentricity
found from them plus one double sweep (a lower bound, flagged ``paths_sampled``).

``wall_crossings`` samples the straight segment between two camera positions every
``resolution / 2`` metres and reports whether any interior sample falls in a blocked cell of the
raw occupancy grid (value 1; grid rows = y, columns = x, ``origin_m`` = world position of the
outer corner of cell (0, 0)). The two end points are not tested, so a camera standing on a cell
that the rasterisation marked blocked does not count as a crossing.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["graph_structure", "load_occupancy", "wall_crossings"]

_BLOCK = 64  # BFS sources per block, count


def graph_structure(
    n: int,
    i: np.ndarray,
    j: np.ndarray,
    *,
    exact_limit: int = 2000,
    sample_sources: int = 256,
    seed: int = 0,
) -> dict[str, Any]:
    """Components, largest component, mean degree, diameter and average shortest path (hops).

    n: vertex count (vertices are 0..n-1); i, j: [E] edge end points (duplicates and self loops are
    ignored). Path statistics are over the largest connected component.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components, shortest_path

    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    keep = i != j
    i, j = np.minimum(i[keep], j[keep]), np.maximum(i[keep], j[keep])
    if i.size:
        uniq = np.unique(i * max(n, 1) + j)
        i, j = uniq // max(n, 1), uniq % max(n, 1)
    edges = int(i.size)
    out: dict[str, Any] = {"vertices": int(n), "edges": edges}
    if n == 0:
        out.update(
            components=0,
            largest_component=0,
            largest_component_share=0.0,
            mean_degree=0.0,
            isolated=0,
            diameter=0,
            avg_shortest_path=0.0,
            paths_sampled=False,
            path_sources=0,
        )
        return out
    adj = sp.coo_matrix((np.ones(edges, dtype=np.int8), (i, j)), shape=(n, n)).tocsr()
    adj = (adj + adj.T).tocsr()
    ncomp, labels = connected_components(adj, directed=False)
    sizes = np.bincount(labels)
    big = int(np.argmax(sizes))
    members = np.flatnonzero(labels == big)
    degree = np.diff(adj.indptr)
    out.update(
        components=int(ncomp),
        largest_component=int(sizes[big]),
        largest_component_share=float(sizes[big] / n),
        mean_degree=float(2.0 * edges / n),
        isolated=int(np.count_nonzero(degree == 0)),
    )
    sub = adj[members][:, members].tocsr()
    m = members.size
    if m < 2:
        out.update(diameter=0, avg_shortest_path=0.0, paths_sampled=False, path_sources=m)
        return out
    exact = m <= exact_limit
    if exact:
        sources = np.arange(m)
    else:
        rng = np.random.default_rng(seed)
        sources = np.sort(rng.choice(m, size=min(sample_sources, m), replace=False))
    total = 0.0
    count = 0
    diameter = 0
    far_vertex, far_dist = 0, -1
    for start in range(0, sources.size, _BLOCK):
        block = sources[start : start + _BLOCK]
        dist = shortest_path(sub, method="D", directed=False, unweighted=True, indices=block)
        total += float(dist.sum())
        count += block.size * (m - 1)
        ecc = dist.max(axis=1)
        diameter = max(diameter, int(ecc.max()))
        row = int(np.argmax(ecc))
        if ecc[row] > far_dist:
            far_dist = ecc[row]
            far_vertex = int(np.argmax(dist[row]))
    if not exact:  # double sweep from the farthest vertex seen: a better lower bound
        dist = shortest_path(sub, method="D", directed=False, unweighted=True, indices=[far_vertex])
        diameter = max(diameter, int(dist.max()))
    out.update(
        diameter=diameter,
        avg_shortest_path=total / count,
        paths_sampled=not exact,
        path_sources=int(sources.size),
    )
    return out


def load_occupancy(occupancy_npy: Any, occupancy_json: Any) -> tuple[np.ndarray, float, tuple[float, float]] | None:
    """(blocked [H x W] bool, resolution_m, origin_m) of a dataset, or None when it has no floor plan."""
    from pathlib import Path

    from pipeline.artifacts import read_json
    from pipeline.errors import UserError

    npy, js = Path(occupancy_npy), Path(occupancy_json)
    if not npy.is_file() or not js.is_file():
        return None
    info = read_json(js)
    try:
        resolution = float(info["resolution_m"])
        origin = (float(info["origin_m"][0]), float(info["origin_m"][1]))
    except (KeyError, TypeError, IndexError, ValueError):
        raise UserError(js, "needs resolution_m and origin_m [x0, y0]") from None
    if resolution <= 0:
        raise UserError(js, f"resolution_m must be > 0, got {resolution}")
    grid = np.load(npy, allow_pickle=False)
    if grid.ndim != 2:
        raise UserError(npy, f"occupancy must be a 2-D grid, got shape {grid.shape}")
    return grid == 1, resolution, origin


def wall_crossings(
    p0: np.ndarray,
    p1: np.ndarray,
    blocked: np.ndarray,
    resolution_m: float,
    origin_m: tuple[float, float],
    *,
    max_samples: int = 1_000_000,
) -> np.ndarray:
    """For each segment p0[e] -> p1[e] ([E x 2] world x, y, m): True when it passes a blocked cell.

    blocked: [H x W] bool, rows = y, columns = x. Segments are processed in chunks of at most
    ``max_samples`` sample points, so memory stays bounded for long edges and large maps.
    """
    p0 = np.asarray(p0, dtype=np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(p0.shape[0], dtype=bool)
    if p0.shape[0] == 0:
        return out
    step = resolution_m / 2.0
    length = np.linalg.norm(p1 - p0, axis=1)
    # interior samples at t = k / n, k = 1..n-1, spacing <= step
    n_seg = np.maximum(np.ceil(length / step).astype(np.int64), 1)
    interior = n_seg - 1
    h, w = blocked.shape
    x0, y0 = origin_m
    bounds = np.concatenate([[0], np.cumsum(interior)])
    start = 0
    while start < p0.shape[0]:
        stop = int(np.searchsorted(bounds, bounds[start] + max_samples, side="right")) - 1
        stop = min(max(stop, start + 1), p0.shape[0])
        counts = interior[start:stop]
        total = int(counts.sum())
        if total:
            seg = np.repeat(np.arange(start, stop), counts)
            first = np.repeat(bounds[start:stop] - bounds[start], counts)
            k = np.arange(total) - first + 1
            t = k / n_seg[seg]
            pts = p0[seg] + (p1[seg] - p0[seg]) * t[:, None]
            col = np.clip(np.floor((pts[:, 0] - x0) / resolution_m).astype(np.int64), 0, w - 1)
            row = np.clip(np.floor((pts[:, 1] - y0) / resolution_m).astype(np.int64), 0, h - 1)
            hit = blocked[row, col]
            out[start:stop] = np.bincount(seg[hit] - start, minlength=stop - start) > 0
        start = stop
    return out
