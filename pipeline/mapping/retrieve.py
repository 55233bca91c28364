"""Stage 4: candidate pairs from global descriptors (FAISS radius search at the calibrated d_VPR, or top-k).

Radius mode (RAVEL): every image's neighbours within ``d_VPR * radius_scale`` (plain L2 between the
L2-normalised descriptors; ``d_VPR`` is read from ``calibration.json``), nearest first, at most
``max_per_image`` per image (0 = no cap). A pair is kept when EITHER image keeps the other, so an image
may end up with more than ``max_per_image`` candidates. Top-k mode (baselines): the k nearest of each
image, union of both directions.

FAISS finds the neighbours, numpy decides: FAISS/BLAS sums distances in an order that depends on the
thread count, so its low bits can differ between machines and ``OMP_NUM_THREADS`` settings. Every hit is
therefore re-scored with numpy's fixed-order reduction (:func:`exact_distances`), and the radius test,
the nearest-first cap and the stored distance all use that exact value. FAISS only has to return a
superset: ``range_search`` runs at a radius widened by a relative 1e-4, top-k asks for 8 more neighbours
than it keeps. ``IndexFlatL2`` works in SQUARED L2; the exact radius test is ``d**2 <= r**2`` widened by a
relative 1e-5 (inclusive, ``distance <= r``, despite float32 rounding) and stored distances are plain L2.
Queries run in batches so memory stays O(batch * N) even when the radius covers everything; no N x N
array is ever built. ``index = 'hnsw'``
(approximate, for large collections) searches ``IndexHNSWFlat`` with k = cap + 1 and keeps the hits
within the radius; its graph is built by several threads, so its (approximate) result may vary
slightly between runs: use ``flat`` where tables must be bit-for-bit reproducible.

Output ``candidates.parquet``: i < j, deduplicated, sorted by (i, j), with the L2 ``distance``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pipeline.artifacts import RunLayout, file_fingerprint, fingerprint, is_fresh, read_json, read_table, write_table
from pipeline.config import ALGORITHM_VERSIONS, BuildConfig, RetrievalMode, config_hash
from pipeline.errors import UserError
from pipeline.log import progress

__all__ = ["degree_stats", "load_descriptors", "main", "radius_pairs", "topk_pairs"]

log = logging.getLogger(__name__)

_MAX_BATCH_RESULTS = 4_000_000  # cap on range-search results held at once (batch rows * N)


def load_descriptors(run: RunLayout, ok_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Global descriptors of the run: (image_ids [N] int64, descriptors [N x D] float32, unit L2 norm).

    With ``ok_only`` only images whose status in images.parquet is 'ok' are returned.
    """
    t = read_table(run.descriptors, "descriptors")
    ids = t.column("image_id").to_numpy().astype(np.int64)
    col = t.column("descriptor").combine_chunks()
    dim = len(col[0]) if len(col) else 0
    x = np.asarray(col.flatten().to_numpy(zero_copy_only=False), np.float32).reshape(len(ids), dim)
    if ok_only and run.images.exists():
        img = read_table(run.images, "images", columns=["image_id", "status"])
        ok = set(
            np.asarray(img.column("image_id").to_numpy())[np.asarray(img.column("status").to_pylist()) == "ok"].tolist()
        )
        keep = np.array([i in ok for i in ids], bool)
        ids, x = ids[keep], x[keep]
    order = np.argsort(ids, kind="stable")
    ids, x = ids[order], np.ascontiguousarray(x[order])
    if len(ids) and not np.all(np.isfinite(x)):
        raise UserError(run.descriptors, "holds non-finite descriptor values")
    return ids, x


def _finish(
    rows: list[np.ndarray], cols: list[np.ndarray], dists: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Union of directed hits -> unique undirected pairs (row indices, i < j) with L2 distance."""
    if not rows:
        z = np.zeros(0, np.int64)
        return z, z, np.zeros(0, np.float32)
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    d = np.concatenate(dists).astype(np.float32)
    a, b = np.minimum(r, c), np.maximum(r, c)
    keep = a != b
    a, b, d = a[keep], b[keep], d[keep]
    order = np.lexsort((d, b, a))
    a, b, d = a[order], b[order], d[order]
    first = np.ones(len(a), bool)
    first[1:] = (a[1:] != a[:-1]) | (b[1:] != b[:-1])
    return a[first], b[first], d[first]


def _in_path_order(run: RunLayout, ids: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows reordered by the images' path rank (== image_id order on a fresh RUN)."""
    from pipeline.mapping.ingest import path_rank

    rank = path_rank(read_table(run.images, "images", columns=["image_id", "path"]))
    order = np.argsort(np.array([rank[int(i)] for i in ids], np.int64), kind="stable")
    return ids[order], np.ascontiguousarray(x[order])


def exact_distances(x: np.ndarray, a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """L2 distances [P] of the pairs (a, b) of rows of ``x`` [N x D], in chunks of ``chunk`` pairs.

    numpy's fixed-order reduction: the same bits whatever the thread count (unlike FAISS/BLAS).
    """
    out = np.empty(len(a), np.float32)
    for s in range(0, len(a), chunk):
        diff = x[a[s : s + chunk]] - x[b[s : s + chunk]]
        out[s : s + chunk] = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    return out


_SUPERSET_RADIUS = 1e-4  # relative widening of the squared radius FAISS searches (exact test after)
_SUPERSET_K = 8  # extra neighbours top-k asks FAISS for before the exact re-ranking


def _cap_sorted(
    x: np.ndarray, q: int, idx: np.ndarray, cap: int, r2: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Neighbours of query q among FAISS hits ``idx`` and their exact L2 distances, without q itself:
    within squared radius ``r2`` when given, nearest first (ties by index), at most ``cap`` (0 = all)."""
    idx = idx[(idx != q) & (idx >= 0)].astype(np.int64)
    d = exact_distances(x, np.full(len(idx), q, np.int64), idx)
    if r2 is not None:
        keep = d.astype(np.float64) ** 2 <= r2  # exact: a float32 squares without rounding in float64
        idx, d = idx[keep], d[keep]
    order = np.lexsort((idx, d))
    if cap > 0:
        order = order[:cap]
    return idx[order], d[order]


def radius_pairs(
    x: np.ndarray, radius: float, max_per_image: int = 0, index: str = "flat"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All pairs within L2 ``radius`` of each other, capped per image.

    x: [N x D] float32 descriptors. Returns (a [P], b [P], distance [P]) as row indices into x with
    a < b, unique, sorted by (a, b); distance is plain L2.
    """
    import faiss

    n = len(x)
    if n < 2:
        return _finish([], [], [])
    # The radius is inclusive (s_ij <= d_VPR, as in the paper) while faiss' range search is strict and
    # works in float32: widen the squared radius by a relative 1e-5 so the pair that defined d_VPR stays in.
    r2 = float(radius) ** 2 * (1 + 1e-5) + 1e-7
    cap = max(0, int(max_per_image))
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    dists: list[np.ndarray] = []
    if index == "hnsw":
        k = min(n, (cap if cap > 0 else 256) + 1)
        hnsw = faiss.IndexHNSWFlat(x.shape[1], 32)
        hnsw.hnsw.efSearch = max(64, 2 * k)
        hnsw.add(x)
        _, idx = hnsw.search(x, k)
        for q in range(n):
            nb, nd = _cap_sorted(x, q, idx[q], cap, r2)
            rows.append(np.full(len(nb), q, np.int64))
            cols.append(nb.astype(np.int64))
            dists.append(nd)
        return _finish(rows, cols, dists)
    if index != "flat":
        raise UserError("retrieval.index", f"'{index}' is not one of: flat, hnsw")
    flat = faiss.IndexFlatL2(x.shape[1])
    flat.add(x)
    batch = max(1, min(n, _MAX_BATCH_RESULTS // n))
    starts = range(0, n, batch)
    for s in progress(starts, desc="retrieval", total=len(starts), unit="batch"):
        lims, _, idx = flat.range_search(x[s : s + batch], r2 * (1 + _SUPERSET_RADIUS) + 1e-6)
        for qq in range(len(lims) - 1):
            q = s + qq
            nb, nd = _cap_sorted(x, q, idx[lims[qq] : lims[qq + 1]], cap, r2)
            rows.append(np.full(len(nb), q, np.int64))
            cols.append(nb.astype(np.int64))
            dists.append(nd)
    return _finish(rows, cols, dists)


def topk_pairs(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k nearest neighbours of every row (union of both directions): (a, b, distance), a < b."""
    import faiss

    n = len(x)
    if n < 2 or k <= 0:
        return _finish([], [], [])
    flat = faiss.IndexFlatL2(x.shape[1])
    flat.add(x)
    kk = min(n, k + 1 + _SUPERSET_K)
    _, idx = flat.search(x, kk)
    rows, cols, dists = [], [], []
    for q in range(n):
        nb, nd = _cap_sorted(x, q, idx[q], k)
        rows.append(np.full(len(nb), q, np.int64))
        cols.append(nb.astype(np.int64))
        dists.append(nd)
    return _finish(rows, cols, dists)


def _union(
    a1: np.ndarray, b1: np.ndarray, d1: np.ndarray, a2: np.ndarray, b2: np.ndarray, d2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Union of two pair lists (a < b in both), sorted by (a, b), without duplicates."""
    a = np.concatenate([a1, a2]).astype(np.int64)
    b = np.concatenate([b1, b2]).astype(np.int64)
    d = np.concatenate([d1, d2]).astype(np.float32)
    order = np.lexsort((b, a))
    a, b, d = a[order], b[order], d[order]
    keep = np.ones(len(a), bool)
    keep[1:] = (a[1:] != a[:-1]) | (b[1:] != b[:-1])
    return a[keep], b[keep], d[keep]


def degree_stats(n: int, a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """min / mean / max number of candidates per image over n images."""
    if n == 0:
        return {"min": 0, "mean": 0.0, "max": 0}
    deg = np.bincount(np.concatenate([a, b]).astype(np.int64), minlength=n)
    return {"min": int(deg.min()), "mean": float(deg.mean()), "max": int(deg.max())}


def main(cfg: BuildConfig, run: RunLayout) -> Path:
    """Write ``run.candidates`` from the run's descriptors (and calibration.json in radius mode)."""
    rc = cfg.retrieval
    radius_mode = rc.mode == RetrievalMode.RADIUS
    parts = [file_fingerprint(run.descriptors), file_fingerprint(run.images)]
    d_vpr = None
    if radius_mode:
        if not run.calibration.exists():
            raise UserError(run.calibration, "file not found; run calibration before radius retrieval")
        calib = read_json(run.calibration)
        if "d_vpr" not in calib:
            raise UserError(run.calibration, "has no 'd_vpr'")
        d_vpr = float(calib["d_vpr"])
        parts.append(d_vpr)
    cfg_hash = config_hash(rc, ALGORITHM_VERSIONS["retrieval"])
    fp = fingerprint(*parts)
    if is_fresh(run.candidates, cfg_hash, fp):
        log.info("candidates.parquet is up to date; skipping")
        return run.candidates
    ids, x = load_descriptors(run)
    ids, x = _in_path_order(run, ids, x)  # ties by row then fall as in a fresh build of the same images
    if radius_mode:
        assert d_vpr is not None
        radius = d_vpr * float(rc.radius_scale)
        a, b, d = radius_pairs(x, radius, rc.max_per_image, rc.index)
        what = f"radius {radius:.4f} (d_VPR {d_vpr:.4f} x {rc.radius_scale}), cap {rc.max_per_image}, index {rc.index}"
        if rc.min_per_image > 0:
            # A calibrated radius can be tight when the anchors' strong matches are all near copies;
            # keeping each image's nearest neighbours stops that from fragmenting the map.
            a, b, d = _union(a, b, d, *topk_pairs(x, rc.min_per_image))
            what += f", plus the {rc.min_per_image} nearest per image"
    else:
        a, b, d = topk_pairs(x, rc.k)
        radius = None
        what = f"top-{rc.k}"
    st = degree_stats(len(ids), a, b)
    log.info(
        "retrieval %s: %d candidate pairs over %d images; per image min %d / mean %.1f / max %d",
        what,
        len(a),
        len(ids),
        st["min"],
        st["mean"],
        st["max"],
    )
    i, j = np.minimum(ids[a], ids[b]), np.maximum(ids[a], ids[b])
    order = np.lexsort((j, i))
    return write_table(
        run.candidates,
        "candidates",
        {"i": i[order].astype(np.int32), "j": j[order].astype(np.int32), "distance": d[order]},
        config_hash=cfg_hash,
        input_fingerprint=fp,
        extra={"mode": str(rc.mode), "radius": radius, "per_image": st, "images": len(ids)},
    )
