"""Stage 6b: a second retrieval pass when the map falls apart (``retrieval.bridge_k``, 0 = off).

The calibrated radius d_VPR and the cap ``retrieval.max_per_image`` can leave the true overlaps
between two parts of a place unretrieved, and then the pruned map has several components. With
``bridge_k > 0`` this stage, after prune:

1. rebuilds prune's map from verified.parquet (:func:`pipeline.mapping.prune.build_graph`, the same
   function and input, so the same map) and finds its components, ordered by size (ties: the one
   holding the image first in path order comes first);
2. takes as **border images** every image outside the largest component. A break can sit anywhere
   in a piece (not only at its degree-1 ends), so every image of the smaller pieces asks; the
   largest component's images nearest to them are reached as their neighbours, not as queries,
   which keeps the cost at most ``bridge_k`` x (images outside the largest) pairs;
3. retrieves for each border image its ``bridge_k`` nearest global descriptors among the images of
   OTHER components (FAISS, no radius, no cap; :func:`pipeline.mapping.retrieve.knn_outside`, the
   same index choice and exact re-scoring as the retrieve stage);
4. verifies the pairs that verified.parquet does not hold yet through the verification cache
   (:func:`pipeline.mapping.verify.verify_pairs`: a rerun, or a pair another run verified, costs
   nothing) and prunes the longer table again (threshold tau, forest, loops: the same rule);
5. repeats from 1 on the new map at most ``retrieval.bridge_rounds`` times (default once), stopping
   early when the map is one component or a round finds no new pair.

Outputs: ``bridge.parquet`` (table ``verified``: the pairs this pass verified, sorted by (i, j);
its ``extra`` says what the pass did and cost: components and largest component before and after,
pairs retrieved / already verified / verified / matched / accepted, seconds, per round), and, when
a bridge pair passed tau, ``edges.parquet`` and ``graph_stats.json`` again (graph_stats gains a
``bridge`` block, the edges' ``extra`` the same block and ``pruned``: the config hash and input
fingerprint of the prune output it started from, so prune stays up to date under it). When no pair
passed, the map is prune's and its files are left as prune wrote them. verified.parquet is never
changed: the first pass's tables are the same with and without this stage.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.artifacts import RunLayout, file_fingerprint, fingerprint, is_fresh, read_meta, read_table, write_table
from pipeline.config import BuildConfig, config_hash
from pipeline.errors import UserError

__all__ = ["BRIDGE_VERSION", "bridge_pairs", "check_config", "components", "main", "stage_key"]

log = logging.getLogger(__name__)

BRIDGE_VERSION = 1  # bump when a code change alters what this stage writes for the same settings


def check_config(cfg: BuildConfig) -> None:
    """UserError (one line) for bridge settings out of range; ``build`` checks before any stage runs."""
    rc = cfg.retrieval
    if rc.bridge_k < 0:
        raise UserError("retrieval.bridge_k", f"must be >= 0 (0 = off), got {rc.bridge_k}")
    if rc.bridge_rounds < 1:
        raise UserError("retrieval.bridge_rounds", f"must be >= 1, got {rc.bridge_rounds}")


def components(vertices: np.ndarray, pairs: pd.DataFrame, tau: float, rank: dict[int, int]) -> list[list[int]]:
    """Connected components of the map of the verified ``pairs`` (image ids, each sorted), largest
    first; equal sizes are ordered by the path rank of their first image, so a grown RUN orders them
    as a fresh build. The map's components are those of the pairs above ``tau`` between vertices
    (the spanning forest spans each of them; loop edges join nothing), so no forest is needed here."""
    import networkx as nx

    keep = (
        (pairs["inliers"].to_numpy() > tau)
        & pairs["i"].isin(vertices).to_numpy()
        & pairs["j"].isin(vertices).to_numpy()
    )
    g = nx.Graph()
    g.add_nodes_from(int(v) for v in vertices)
    g.add_edges_from(zip(pairs["i"].to_numpy()[keep].astype(int), pairs["j"].to_numpy()[keep].astype(int)))
    comps = [sorted(c) for c in nx.connected_components(g)]
    return sorted(comps, key=lambda c: (-len(c), min(rank[v] for v in c)))


def bridge_pairs(cfg: BuildConfig, ids: np.ndarray, x: np.ndarray, comps: list[list[int]]) -> tuple[pd.DataFrame, int]:
    """Candidate pairs of one bridge round: (pairs i < j with their exact L2 distance, sorted by (i, j);
    number of border images that asked). ``ids`` [N] / ``x`` [N x D]: the descriptors in path order."""
    from pipeline.mapping.retrieve import choose_index, knn_outside

    rc = cfg.retrieval
    label = {v: c for c, comp in enumerate(comps) for v in comp}
    groups = np.array([label.get(int(v), -1) for v in ids], np.int64)
    queries = np.flatnonzero(groups > 0)  # every image outside the largest component (0)
    kind = choose_index(len(ids), rc.index, rc.exact_max_images, rc.approximate)
    q, c, d = knn_outside(
        x,
        groups,
        queries,
        rc.bridge_k,
        kind,
        nlist=rc.ivf_nlist,
        nprobe=rc.ivf_nprobe,
        seed=rc.seed,
        ef_search=rc.hnsw_ef_search,
        ef_construction=rc.hnsw_ef_construction,
    )
    a, b = ids[q], ids[c]
    pairs = pd.DataFrame({"i": np.minimum(a, b), "j": np.maximum(a, b), "distance": d.astype(np.float32)})
    pairs = pairs.drop_duplicates(["i", "j"]).sort_values(["i", "j"], kind="stable").reset_index(drop=True)
    return pairs, len(queries)


def stage_key(cfg: BuildConfig, run: RunLayout, prune_hash: str, prune_fp: str) -> tuple[str, str]:
    """(config hash, input fingerprint) of this stage on top of prune's (``prune_hash``, ``prune_fp``)."""
    from pipeline.mapping.verify import stage_hash as verify_stage_hash

    rc = cfg.retrieval
    search = (rc.index, rc.exact_max_images, rc.approximate, rc.ivf_nlist, rc.ivf_nprobe, rc.seed)
    h = config_hash("bridge", BRIDGE_VERSION, rc.bridge_k, rc.bridge_rounds, search, prune_hash, verify_stage_hash(cfg))
    return h, fingerprint(prune_fp, file_fingerprint(run.descriptors))


def _fresh(run: RunLayout, h: str, fp: str) -> bool:
    """bridge.parquet is from these settings and inputs, and edges.parquet is the one it left."""
    if not (is_fresh(run.bridge, h, fp) and run.edges.is_file() and run.graph_stats.is_file()):
        return False
    try:
        left = read_meta(run.bridge).get("extra", {}).get("edges")
        now = read_meta(run.edges)
    except UserError:
        return False
    return left == {"config_hash": now.get("config_hash"), "input_fingerprint": now.get("input_fingerprint")}


def _write_pairs(run: RunLayout, pairs: pd.DataFrame, summary: dict[str, Any], h: str, fp: str) -> Path:
    pairs = pairs.sort_values(["i", "j"], kind="stable")
    data = {c: pairs[c].to_numpy() for c in ("i", "j", "distance", "num_matches", "inliers")}
    data["model"] = pairs["model"].astype(str).tolist()
    return write_table(run.bridge, "verified", data, config_hash=h, input_fingerprint=fp, extra=summary)


def main(cfg: BuildConfig, run: RunLayout) -> Path:
    """Join the map's pieces where they share verified overlap; writes run.bridge (and run.edges)."""
    from pipeline.mapping import prune
    from pipeline.mapping.ingest import path_rank
    from pipeline.mapping.retrieve import load_descriptors
    from pipeline.mapping.verify import verify_pairs

    rc = cfg.retrieval
    check_config(cfg)
    if rc.bridge_k == 0:
        log.info("bridge pass off (retrieval.bridge_k = 0)")
        return run.edges
    ver = read_table(run.verified, "verified").to_pandas()
    prune_hash, prune_fp, tau, unverified = prune.stage_key(cfg, run, ver)
    h, fp = stage_key(cfg, run, prune_hash, prune_fp)
    if _fresh(run, h, fp):
        log.info("bridge.parquet is up to date; skipping")
        return run.bridge
    t_all = time.perf_counter()
    cols = ["i", "j", "distance", "num_matches", "inliers", "model"]
    empty = pd.DataFrame({c: pd.Series(dtype=object if c == "model" else np.int64) for c in cols})
    summary: dict[str, Any] = {"bridge_k": rc.bridge_k, "bridge_rounds": rc.bridge_rounds, "tau": tau, "rounds": []}
    if unverified:
        log.warning("bridge pass skipped: it needs geometric verification (verify.enabled = false)")
        summary["skipped"] = "unverified map"
        summary["edges"] = {"config_hash": prune_hash, "input_fingerprint": prune_fp}
        _write_pairs(run, empty, summary, h, fp)
        return run.bridge
    images = read_table(run.images, "images").to_pandas()
    rank = path_rank(images)
    vertices = np.sort(images.loc[images["status"] == "ok", "image_id"].to_numpy().astype(np.int64))
    ids, x = load_descriptors(run)
    order = np.argsort(np.array([rank[int(i)] for i in ids], np.int64), kind="stable")
    ids, x = ids[order], np.ascontiguousarray(x[order])

    assert tau is not None
    comps = components(vertices, ver, tau, rank)
    summary.update(components_before=len(comps), largest_component_before=len(comps[0]) if comps else 0)
    seen = set(zip(ver["i"].astype(int), ver["j"].astype(int)))
    found: list[pd.DataFrame] = []
    accepted = 0
    for r in range(rc.bridge_rounds):
        if len(comps) <= 1:
            break
        t0 = time.perf_counter()
        cand, asked = bridge_pairs(cfg, ids, x, comps)
        t_retrieve = time.perf_counter() - t0
        known = np.array([(int(a), int(b)) in seen for a, b in zip(cand["i"], cand["j"])], bool)
        new = cand[~known].reset_index(drop=True)
        row: dict[str, Any] = {
            "round": r + 1,
            "components_before": len(comps),
            "largest_component_before": len(comps[0]),
            "border_images": asked,
            "pairs_retrieved": len(cand),
            "pairs_already_verified": int(known.sum()),
            "retrieval_seconds": round(t_retrieve, 3),
        }
        if new.empty:
            row.update(pairs_verified=0, pairs_matched=0, pairs_reused=0, pairs_accepted=0)
            row.update(components_after=len(comps), largest_component_after=len(comps[0]), verify_seconds=0.0)
            summary["rounds"].append(row)
            break
        t1 = time.perf_counter()
        done, vstats = verify_pairs(cfg, run, new, tag="bridge-")
        t_verify = time.perf_counter() - t1
        found.append(done)
        seen |= set(zip(done["i"].astype(int), done["j"].astype(int)))
        ok = int((done["inliers"] > tau).sum())
        accepted += ok
        if ok:
            comps = components(vertices, pd.concat([ver, *found], ignore_index=True), tau, rank)
        row.update(
            pairs_verified=len(done),
            pairs_matched=int(vstats["computed_pairs"]),
            pairs_reused=int(vstats["reused_pairs"]),
            pairs_accepted=ok,
            components_after=len(comps),
            largest_component_after=len(comps[0]),
            verify_seconds=round(t_verify, 3),
        )
        summary["rounds"].append(row)
        log.info(
            "bridge round %d: %d border images, %d pairs retrieved (%d already verified), %d verified "
            "(%d matched, %d from the cache), %d above tau; components %d -> %d, largest %d -> %d",
            r + 1,
            asked,
            len(cand),
            row["pairs_already_verified"],
            len(done),
            row["pairs_matched"],
            row["pairs_reused"],
            ok,
            row["components_before"],
            row["components_after"],
            row["largest_component_before"],
            row["largest_component_after"],
        )
    rounds = summary["rounds"]
    pairs = pd.concat(found, ignore_index=True) if found else empty
    t_prune = time.perf_counter()
    if accepted:  # prune again, on the longer table: the map this stage writes
        edges, stats, extra = prune.build_graph(
            cfg, run, pd.concat([ver, pairs], ignore_index=True), images, tau, False
        )
    elif not is_fresh(run.edges, prune_hash, prune_fp):  # an earlier pass's map is on disk: put prune's back
        edges, stats, extra = prune.build_graph(cfg, run, ver, images, tau, False)
        prune.write_graph(run, edges, stats, extra, prune_hash, prune_fp)
    else:
        edges = read_table(run.edges, "edges", columns=["i", "j"]).to_pandas()
    summary["prune_seconds"] = round(time.perf_counter() - t_prune, 3)
    bridge_set = set(zip(pairs["i"].astype(int), pairs["j"].astype(int)))
    summary.update(
        components_after=len(comps),
        largest_component_after=len(comps[0]) if comps else 0,
        border_images=sum(rw["border_images"] for rw in rounds),
        pairs_retrieved=sum(rw["pairs_retrieved"] for rw in rounds),
        pairs_already_verified=sum(rw["pairs_already_verified"] for rw in rounds),
        pairs_verified=len(pairs),
        pairs_matched=sum(rw["pairs_matched"] for rw in rounds),
        pairs_reused=sum(rw["pairs_reused"] for rw in rounds),
        pairs_accepted=accepted,
        bridge_edges=int(sum((int(a), int(b)) in bridge_set for a, b in zip(edges["i"], edges["j"]))),
        retrieval_seconds=round(sum(rw["retrieval_seconds"] for rw in rounds), 3),
        verify_seconds=round(sum(rw["verify_seconds"] for rw in rounds), 3),
        seconds=round(time.perf_counter() - t_all, 3),
    )
    if accepted:
        stats["bridge"] = summary
        pruned = {"config_hash": prune_hash, "input_fingerprint": prune_fp}
        prune.log_graph(stats)
        prune.write_graph(run, edges, stats, {**extra, "bridge": summary, "pruned": pruned}, h, fp)
        summary["edges"] = {"config_hash": h, "input_fingerprint": fp}
    else:
        summary["edges"] = {"config_hash": prune_hash, "input_fingerprint": prune_fp}
    log.info(
        "bridge pass (k = %d): components %d -> %d, largest %d -> %d; %d pairs retrieved, %d verified "
        "(%d matched), %d above tau, %d in the map; %.1f s",
        rc.bridge_k,
        summary["components_before"],
        summary["components_after"],
        summary["largest_component_before"],
        summary["largest_component_after"],
        summary["pairs_retrieved"],
        summary["pairs_verified"],
        summary["pairs_matched"],
        accepted,
        summary["bridge_edges"],
        summary["seconds"],
    )
    return _write_pairs(run, pairs, summary, h, fp)
