"""Stage 6: the map graph: threshold at tau, maximum spanning forest, strong-loop reinsertion (RAVEL).

W_ij = inliers_ij when inliers_ij > tau (tau from calibration.json, or ``cfg.graph.fixed_tau`` >= 0).
The maximum spanning forest of the thresholded graph is Kruskal's (:func:`maximum_spanning_forest`):
edges by weight, descending, equal weights by the pairs' path ranks (smaller pair first; == (i, j) on
a fresh RUN), so ties go to the smaller pair and the result is the same for the same images on every
machine, whatever ids the images got.

Strong-loop reinsertion puts back non-forest edges with W > tau_add:

* ``factor`` (appendix): tau_add = tau_add_factor * tau;
* ``kmeans`` (main text): 1-D k-means (faiss, seeded) with k = kmeans_k (reduced to the number of
  distinct weights when there are fewer) over ALL thresholded edge weights; tau_add = the smallest
  weight in the ``kmeans_top`` clusters with the highest centroids;
* ``none``: the plain forest.

``cfg.graph.msf = False`` keeps every thresholded edge (kind 'raw'). Unverified baselines (verification
disabled, model 'unverified') keep every candidate with weight = 2 - distance (a similarity in [0, 2])
and kind 'raw'. Every 'ok' image is a vertex, isolated ones included.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.artifacts import (
    RunLayout,
    file_fingerprint,
    fingerprint,
    is_fresh,
    read_json,
    read_meta,
    read_table,
    write_json,
    write_table,
)
from pipeline.config import ALGORITHM_VERSIONS, BuildConfig, GraphConfig, LoopRule, config_hash
from pipeline.errors import UserError
from pipeline.mapping.faults import fault_point

__all__ = [
    "bridged_on",
    "build_graph",
    "graph_stats",
    "kmeans_1d",
    "kmeans_tau_add",
    "log_graph",
    "main",
    "maximum_spanning_forest",
    "prune",
    "stage_key",
    "write_graph",
]

log = logging.getLogger(__name__)

_EXACT_PATHS_MAX = 2000  # above this many vertices, path statistics are estimated from sampled BFS sources
_PATH_SAMPLES = 256


def maximum_spanning_forest(i: np.ndarray, j: np.ndarray, w: np.ndarray, order: np.ndarray | None = None) -> np.ndarray:
    """Boolean mask [E] of the edges in the maximum spanning forest (Kruskal, ties by (i, j)).

    i, j: [E] vertex ids with i < j, unique pairs; w: [E] weights; ``order``: the edge order that
    breaks ties (default: by (i, j)). The edges are ranked by weight (descending), equal weights in
    ``order``; the ranks 1..E are distinct, so the minimum spanning forest of the ranks
    (``scipy.sparse.csgraph.minimum_spanning_tree``, on a sparse matrix over the vertices that occur)
    is unique and is exactly Kruskal's maximum spanning forest with those ties (networkx's Kruskal,
    used before, visits equal weights in its adjacency order, which follows the vertex ids).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    n = len(i)
    mask = np.zeros(n, bool)
    if n == 0:
        return mask
    if order is None:
        order = np.lexsort((j, i))
    pos = np.empty(n, np.int64)
    pos[np.asarray(order, np.int64)] = np.arange(n)
    seq = np.lexsort((pos, -np.asarray(w, np.float64)))
    rank = np.empty(n, np.float64)
    rank[seq] = np.arange(1, n + 1)  # 1 = the heaviest edge; distinct, exact in float64 up to 2^53 edges
    verts, inv = np.unique(np.concatenate([i, j]), return_inverse=True)
    a, b = inv[:n], inv[n:]
    m = len(verts)
    tree = minimum_spanning_tree(coo_matrix((rank, (a, b)), shape=(m, m)).tocsr()).tocoo()
    mask[seq[tree.data.astype(np.int64) - 1]] = True  # rank r is the edge seq[r - 1]
    return mask


def kmeans_1d(values: np.ndarray, k: int, seed: int, nredo: int) -> tuple[np.ndarray, np.ndarray]:
    """faiss k-means of 1-D ``values`` [n]: (labels [n] in 0..k-1, centroids [k]); deterministic for a seed."""
    import faiss

    from pipeline.mapping.features.extract import pin_faiss_threads

    pin_faiss_threads()
    v = np.asarray(values, np.float32).reshape(-1, 1)
    km = faiss.Kmeans(
        1,
        int(k),
        niter=50,
        nredo=int(nredo),
        seed=int(seed),
        verbose=False,
        min_points_per_centroid=1,
        max_points_per_centroid=1 << 30,
    )
    km.train(v)
    _, lab = km.index.search(v, 1)
    return lab.reshape(-1), km.centroids.reshape(-1).astype(np.float64)


def kmeans_tau_add(w: np.ndarray, k: int, top: int, seed: int = 0) -> float | None:
    """tau_add of the k-means loop rule: min weight within the ``top`` highest-centroid clusters of w [E]."""
    v = np.asarray(w, np.float32).reshape(-1, 1)
    if len(v) == 0:
        return None
    k = max(1, min(int(k), len(np.unique(v))))
    if k == 1:
        return float(v.min())
    lab, cent = kmeans_1d(v, k, seed, nredo=10)
    used = np.unique(lab)
    best = used[np.argsort(-cent[used], kind="stable")][: max(1, int(top))]
    return float(v[np.isin(lab, best), 0].min())


def prune(
    i: np.ndarray,
    j: np.ndarray,
    inliers: np.ndarray,
    tau: float,
    gc: GraphConfig,
    rank: dict[int, int] | None = None,
) -> tuple[pd.DataFrame, float | None]:
    """Threshold, forest and loop reinsertion on verified pairs; returns (edges i, j, weight, kind, tau_add).

    ``rank``: image_id -> path rank (:func:`pipeline.mapping.ingest.path_rank`); ties between equal
    weights, and the order the k-means rule sees the weights in, follow the pairs' ranks instead of
    their ids, so a RUN grown over many builds prunes exactly as a fresh build of its images.
    """
    keep = inliers > tau
    i, j, w = i[keep], j[keep], inliers[keep].astype(np.float64)
    order = np.lexsort((j, i))
    i, j, w = i[order], j[order], w[order]
    if not gc.msf:
        return pd.DataFrame({"i": i, "j": j, "weight": w, "kind": "raw"}), None
    tie = None
    if rank is not None:
        ri = np.array([rank[int(v)] for v in i], np.int64)
        rj = np.array([rank[int(v)] for v in j], np.int64)
        tie = np.lexsort((np.maximum(ri, rj), np.minimum(ri, rj)))
    in_forest = maximum_spanning_forest(i, j, w, tie)
    tau_add: float | None = None
    if gc.loop_rule == LoopRule.FACTOR:
        tau_add = float(gc.tau_add_factor) * float(tau)
    elif gc.loop_rule == LoopRule.KMEANS:
        tau_add = kmeans_tau_add(w if tie is None else w[tie], gc.kmeans_k, gc.kmeans_top, gc.seed)
    loop = ~in_forest & (w > tau_add) if tau_add is not None else np.zeros(len(w), bool)
    kind = np.where(in_forest, "msf", "loop")
    sel = in_forest | loop
    return pd.DataFrame({"i": i[sel], "j": j[sel], "weight": w[sel], "kind": kind[sel]}), tau_add


def graph_stats(vertices: np.ndarray, edges: pd.DataFrame, seed: int = 0) -> dict[str, Any]:
    """Connectivity and path statistics; paths are unweighted hops inside the largest component."""
    import networkx as nx

    g = nx.Graph()
    g.add_nodes_from(int(v) for v in vertices)
    g.add_edges_from(zip(edges["i"].astype(int), edges["j"].astype(int)))
    n = g.number_of_nodes()
    comps = sorted(nx.connected_components(g), key=lambda c: (-len(c), min(c))) if n else []
    largest = comps[0] if comps else set()
    isolated = sorted(v for v in g.nodes if g.degree(v) == 0)
    stats: dict[str, Any] = {
        "vertices": n,
        "edges": g.number_of_edges(),
        "components": len(comps),
        "largest_component": len(largest),
        "largest_component_share": (len(largest) / n) if n else 0.0,
        "isolated_vertices": len(isolated),
        "isolated_vertex_ids": isolated[:1000],
        "mean_degree": (2.0 * g.number_of_edges() / n) if n else 0.0,
    }
    sub = g.subgraph(largest)
    m = sub.number_of_nodes()
    if m <= 1:
        stats.update(avg_shortest_path=0.0, diameter=0, paths_estimated=False)
        return stats
    nodes = sorted(sub.nodes)
    if m <= _EXACT_PATHS_MAX:
        sources, estimated = nodes, False
    else:
        rng = np.random.default_rng(seed)
        sources, estimated = sorted(rng.choice(nodes, size=_PATH_SAMPLES, replace=False).tolist()), True
    total, count, ecc = 0, 0, 0
    for dist in _hop_distances(sub, nodes, sources):
        total += int(dist.sum())
        count += dist.shape[0] * (m - 1)
        ecc = max(ecc, int(dist.max()))
    stats.update(avg_shortest_path=total / count if count else 0.0, diameter=int(ecc), paths_estimated=estimated)
    if estimated:
        stats["paths_note"] = f"estimated from {len(sources)} seeded BFS sources (diameter is a lower bound)"
    return stats


def _hop_distances(sub: Any, nodes: list[int], sources: list[int], chunk: int = 256):
    """Hop counts from ``sources`` to every vertex of the connected graph ``sub`` (vertices ``nodes``),
    ``chunk`` sources at a time as [chunk x m] arrays (scipy's breadth-first shortest paths)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import shortest_path

    pos = {v: k for k, v in enumerate(nodes)}
    e = np.array([(pos[a], pos[b]) for a, b in sub.edges()], np.int64).reshape(-1, 2)
    m = len(nodes)
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m)).tocsr()
    src = np.array([pos[v] for v in sources], np.int64)
    for s in range(0, len(src), chunk):
        yield shortest_path(adj, directed=False, unweighted=True, indices=src[s : s + chunk]).astype(np.int64)


def _no_keypoints(cfg: BuildConfig, run: RunLayout, images: pd.DataFrame, isolated: list[int]) -> list[int]:
    """The isolated vertices whose stored features have no keypoints (read only those feature files)."""
    from pipeline.mapping.matching import feature_store

    try:
        store = feature_store(cfg, run.features_dir)
    except Exception:  # pragma: no cover - features package broken; stats stay without it
        return []
    sha = dict(zip(images["image_id"].astype(int), images["sha256"]))
    out = []
    for v in isolated[:10_000]:
        s = sha.get(v)
        if s is None:
            continue
        if not store.has(s) or store.num_keypoints(s) == 0:
            out.append(v)
    return out


def stage_key(cfg: BuildConfig, run: RunLayout, ver: pd.DataFrame) -> tuple[str, str, float | None, bool]:
    """(config hash, input fingerprint, tau, unverified) of this stage for the verified pairs ``ver``."""
    gc = cfg.graph
    unverified = (not cfg.verify.enabled) or (len(ver) > 0 and bool((ver["model"] == "unverified").all()))
    tau: float | None = None
    parts: list[Any] = [file_fingerprint(run.images), file_fingerprint(run.verified)]
    if not unverified:
        if gc.fixed_tau >= 0:
            tau = float(gc.fixed_tau)
        else:
            if not run.calibration.exists():
                raise UserError(run.calibration, "file not found; run calibration first (or set graph.fixed_tau)")
            calib = read_json(run.calibration)
            if "tau" not in calib:
                raise UserError(run.calibration, "has no 'tau'")
            tau = float(calib["tau"])
        parts.append(tau)
    cfg_hash = config_hash("graph", ALGORITHM_VERSIONS["graph"], gc, unverified)
    return cfg_hash, fingerprint(*parts), tau, unverified


def build_graph(
    cfg: BuildConfig, run: RunLayout, ver: pd.DataFrame, images: pd.DataFrame, tau: float | None, unverified: bool
) -> tuple[pd.DataFrame, dict[str, Any], dict[str, Any]]:
    """The map of the verified pairs ``ver`` over the 'ok' images of ``images``: (edges, graph stats,
    the edges table's metadata). What :func:`main` writes; the bridge pass re-runs it on a longer table."""
    gc = cfg.graph
    vertices = np.sort(images.loc[images["status"] == "ok", "image_id"].to_numpy().astype(np.int64))
    i = ver["i"].to_numpy().astype(np.int64)
    j = ver["j"].to_numpy().astype(np.int64)
    known = np.isin(i, vertices) & np.isin(j, vertices)
    tau_add = None
    if unverified:
        w = 2.0 - ver["distance"].to_numpy().astype(np.float64)
        order = np.lexsort((j[known], i[known]))
        edges = pd.DataFrame({"i": i[known][order], "j": j[known][order], "weight": w[known][order], "kind": "raw"})
        rule = "none (unverified: weight = 2 - distance)"
    else:
        assert tau is not None
        from pipeline.mapping.ingest import path_rank

        rank = path_rank(images)
        edges, tau_add = prune(i[known], j[known], ver["inliers"].to_numpy()[known], tau, gc, rank)
        rule = str(gc.loop_rule) if gc.msf else "none (msf disabled)"
    stats = graph_stats(vertices, edges, gc.seed)
    stats.update(
        msf_edges=int((edges["kind"] == "msf").sum()),
        loop_edges=int((edges["kind"] == "loop").sum()),
        raw_edges=int((edges["kind"] == "raw").sum()),
        tau=tau,
        tau_add=tau_add,
        loop_rule=rule,
        verified_pairs=len(ver),
        pairs_above_tau=int((ver["inliers"] > tau).sum()) if tau is not None else None,
    )
    stats["isolated_without_keypoints"] = _no_keypoints(cfg, run, images, stats["isolated_vertex_ids"])
    return edges, stats, {"tau": tau, "tau_add": tau_add, "loop_rule": rule}


def log_graph(stats: dict[str, Any]) -> None:
    """One log line on the map (and a warning on images without keypoints)."""
    log.info(
        "graph: %d vertices, %d edges (%d msf, %d loop, %d raw), %d components, largest %d (%.0f%%), %d isolated",
        stats["vertices"],
        stats["edges"],
        stats["msf_edges"],
        stats["loop_edges"],
        stats["raw_edges"],
        stats["components"],
        stats["largest_component"],
        100 * stats["largest_component_share"],
        stats["isolated_vertices"],
    )
    if stats["isolated_without_keypoints"]:
        log.warning("%d images have no keypoints and stay isolated vertices", len(stats["isolated_without_keypoints"]))


def write_graph(
    run: RunLayout,
    edges: pd.DataFrame,
    stats: dict[str, Any],
    extra: dict[str, Any],
    cfg_hash: str,
    fp: str,
) -> Path:
    """Write run.edges (table 'edges', metadata ``extra``) and run.graph_stats."""
    write_table(
        run.edges,
        "edges",
        {
            "i": edges["i"].to_numpy(),
            "j": edges["j"].to_numpy(),
            "weight": edges["weight"].to_numpy(),
            "kind": edges["kind"].tolist(),
        },
        config_hash=cfg_hash,
        input_fingerprint=fp,
        extra=extra,
    )
    write_json(run.graph_stats, stats, config_hash=cfg_hash, input_fingerprint=fp)
    return run.edges


def bridged_on(cfg: BuildConfig, run: RunLayout, cfg_hash: str, fp: str) -> bool:
    """True when run.edges is the bridge pass's map (retrieval.bridge_k > 0) built on this stage's
    output for ``cfg_hash`` and ``fp`` (recorded as ``extra.pruned``): this stage is then up to date."""
    if cfg.retrieval.bridge_k <= 0 or not run.edges.is_file():
        return False
    try:
        pruned = read_meta(run.edges).get("extra", {}).get("pruned")
    except UserError:
        return False
    return pruned == {"config_hash": cfg_hash, "input_fingerprint": fp}


def main(cfg: BuildConfig, run: RunLayout) -> Path:
    """Write run.edges and run.graph_stats from verified.parquet and calibration.json."""
    ver = read_table(run.verified, "verified").to_pandas()
    cfg_hash, fp, tau, unverified = stage_key(cfg, run, ver)
    fresh = is_fresh(run.edges, cfg_hash, fp) or bridged_on(cfg, run, cfg_hash, fp)
    if fresh and run.graph_stats.exists():
        log.info("edges.parquet is up to date; skipping")
        return run.edges
    images = read_table(run.images, "images").to_pandas()
    edges, stats, extra = build_graph(cfg, run, ver, images, tau, unverified)
    fault_point("prune")
    log_graph(stats)
    return write_graph(run, edges, stats, extra, cfg_hash, fp)
