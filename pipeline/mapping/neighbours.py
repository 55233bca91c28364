"""Stored neighbour lists of exact retrieval, brought up to date at the cost of what changed (nightly builds).

Exact retrieval (index ``flat``) keeps, for every image, its ``length`` nearest other images: exact L2
between the global descriptors (:func:`exact_distances`, which retrieval uses too), nearest first,
ties by path order, in ``RUN/neighbours.parquet``. ``length`` is the longest neighbour list retrieval
takes from it (``max(max_per_image, min_per_image)`` in radius mode, ``k`` in top-k mode) plus a
margin (:func:`list_length`), so that images leaving the collection shorten a list without making it
useless. Candidates are then read off the lists (first ``max_per_image`` within the radius, first
``min_per_image``, or first ``k``), which is why the radius, and a recalibrated d_VPR, need no new
search.

On the next build only what changed is searched (:func:`update`):

- every image whose (image_id, sha256, path) is not in the stored lists (added, changed content,
  renamed) is searched against all images, exactly as in a fresh build;
- every other image is searched against those new images only, and its list is merged with the hits;
- removed (and changed, renamed) images are dropped from every stored list.

A merged list is exact up to a bound: stored entries are exact up to the stored list's last entry
(everything nearer was in it), the new hits up to their last one when more new images exist than the
list holds. Entries beyond the nearer of the two bounds are cut; a list left with fewer than the
entries retrieval takes (and not holding every other image) is searched again in full. So the lists
retrieval reads are the ones a fresh build computes, and candidates.parquet equals a full rebuild's
(tests/test_incremental_retrieval.py). The cost of a night is O(new x N x D) for the searches plus
O(removed-affected x N x D) for the rare lists cut too short, instead of O(N^2 x D).

Only exact retrieval keeps lists: approximate indexes (above ``retrieval.exact_max_images``) and the
uncapped radius search recompute every night (docs/nightly.md says what that costs).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.artifacts import read_meta, read_table, write_table
from pipeline.errors import UserError

__all__ = [
    "SUPERSET_K",
    "Lists",
    "exact_distances",
    "list_length",
    "load",
    "rank_hits",
    "save",
    "search",
    "sorted_capped",
    "update",
    "within_radius",
]

log = logging.getLogger(__name__)

_MARGIN_MIN = 8  # extra entries stored beyond what retrieval takes: at least this many ...
_MARGIN_FRACTION = 0.5  # ... or this fraction of it, whichever is more


def list_length(needed: int) -> int:
    """Entries stored per image when retrieval takes the first ``needed``."""
    needed = max(1, int(needed))
    return needed + max(_MARGIN_MIN, int(np.ceil(_MARGIN_FRACTION * needed)))


@dataclass
class Lists:
    """Neighbour lists over the rows of a descriptor matrix (rows in path order).

    ``q``, ``c``, ``d``: query row, neighbour row, exact L2 distance of every entry, sorted by
    (q, d, c), at most ``length`` per query. ``complete`` [N]: the query's list holds every other image.
    """

    q: np.ndarray
    c: np.ndarray
    d: np.ndarray
    complete: np.ndarray
    length: int


SUPERSET_K = 8  # extra neighbours asked of FAISS before the exact re-ranking keeps what was wanted
_BATCH = 16_384  # queries per FAISS search call (progress and bounded result memory)


def exact_distances(x: np.ndarray, a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """L2 distances [P] of the pairs (a, b) of rows of ``x`` [N x D], in chunks of ``chunk`` pairs.

    numpy's fixed-order reduction: the same bits whatever the thread count (unlike FAISS/BLAS).
    """
    out = np.empty(len(a), np.float32)
    for s in range(0, len(a), chunk):
        diff = x[a[s : s + chunk]] - x[b[s : s + chunk]]
        out[s : s + chunk] = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    return out


def sorted_capped(
    q: np.ndarray, c: np.ndarray, d: np.ndarray, cap: int, presorted: bool = False
) -> tuple[np.ndarray, ...]:
    """Entries (query, neighbour, distance) sorted by (q, d, c), at most ``cap`` per query (0 = all).

    ``presorted``: the entries are in that order already (only the cap is applied)."""
    if not presorted:
        order = np.lexsort((c, d, q))
        q, c, d = q[order], c[order], d[order]
    if cap > 0 and len(q):
        first = np.ones(len(q), bool)
        first[1:] = q[1:] != q[:-1]
        start = np.maximum.accumulate(np.where(first, np.arange(len(q)), 0))
        keep = np.arange(len(q)) - start < cap
        q, c, d = q[keep], c[keep], d[keep]
    return q, c, d


def rank_hits(
    x: np.ndarray, rows: np.ndarray, labels: np.ndarray, cap: int, r2: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kept neighbours of the queries ``rows`` [B] among their FAISS hits ``labels`` [B x k] (-1 = none).

    Every hit is re-scored exactly (:func:`exact_distances`); the query itself and -1 are dropped, then
    the hits within squared radius ``r2`` (when given) are kept, nearest first (ties by row), at most
    ``cap`` per query (0 = all). Returns (query rows, neighbour rows, L2 distances), grouped by query.
    """
    k = labels.shape[1] if labels.ndim == 2 else 0
    q = np.repeat(np.asarray(rows, np.int64), k)
    c = np.asarray(labels, np.int64).reshape(-1)
    ok = (c >= 0) & (c != q)
    q, c = q[ok], c[ok]
    q, c, d = within_radius(q, c, exact_distances(x, q, c), r2)
    return sorted_capped(q, c, d, cap)


def within_radius(
    q: np.ndarray, c: np.ndarray, d: np.ndarray, r2: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The entries whose L2 distance ``d`` is within squared radius ``r2`` (None = all), order kept."""
    if r2 is None:
        return q, c, d
    keep = d.astype(np.float64) ** 2 <= r2  # exact: a float32 squares without rounding in float64
    return q[keep], c[keep], d[keep]


def _exact_knn(x: np.ndarray, queries: np.ndarray, among: np.ndarray | None, length: int, desc: str):
    """Exact lists of the rows ``queries`` among the rows ``among`` (None = all rows of ``x``):
    FAISS brute force for ``length`` + the superset margin, then :func:`rank_hits`."""
    import faiss

    from pipeline.log import progress

    empty = np.zeros(0, np.int64)
    pool = np.arange(len(x)) if among is None else np.asarray(among, np.int64)
    if len(queries) == 0 or len(pool) == 0:
        return empty, empty, np.zeros(0, np.float32)
    k = min(length + 1 + SUPERSET_K, len(pool))
    base = np.ascontiguousarray(x if among is None else x[pool], np.float32)
    parts = []
    starts = range(0, len(queries), _BATCH)
    for s in progress(starts, desc=desc, total=len(starts), unit="batch"):
        rows = queries[s : s + _BATCH]
        _, lab = faiss.knn(np.ascontiguousarray(x[rows], np.float32), base, k)
        if among is not None:
            lab = np.where(lab >= 0, pool[np.clip(lab, 0, None)], -1)
        parts.append(rank_hits(x, rows, lab, length))
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))


def search(x: np.ndarray, rows: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact lists of the query ``rows`` among all rows of ``x``: (q, c, d) sorted by (q, d, c)."""
    return _exact_knn(x, np.asarray(rows, np.int64), None, length, "retrieval (flat)")


def _last_per_query(q: np.ndarray, values: list[np.ndarray], n: int, fill: list[Any]) -> list[np.ndarray]:
    """Per row 0..n-1, the value of each array at the query's last entry (``fill`` where it has none)."""
    out = [np.full(n, f, dtype=v.dtype) for v, f in zip(values, fill)]
    if len(q):
        last = np.ones(len(q), bool)
        last[:-1] = q[1:] != q[:-1]
        for o, v in zip(out, values):
            o[q[last]] = v[last]
    return out


def _within(d: np.ndarray, c: np.ndarray, bd: np.ndarray, bc: np.ndarray) -> np.ndarray:
    """(d, c) <= (bd, bc) in the lists' order (distance, then row)."""
    return (d < bd) | ((d == bd) & (c <= bc))


def update(
    x: np.ndarray, keys: list[tuple[int, str, str]], needed: int, previous: dict[str, Any] | None
) -> tuple[Lists, dict[str, int]]:
    """The lists of the rows of ``x`` (keys: (image_id, sha256, path) per row, rows in path order).

    ``previous``: what :func:`load` read (None = search everything). Returns the lists and counts of
    what was done (searched in full, searched against the new images only, re-searched, removed).
    """
    n = len(x)
    length = list_length(needed)
    row_of = {k: r for r, k in enumerate(keys)}
    stats = {"images": n, "searched": 0, "against_new": 0, "re_searched": 0, "removed": 0, "length": length}
    old_q = old_c = np.zeros(0, np.int64)
    old_d = np.zeros(0, np.float32)
    known = np.zeros(n, bool)
    complete_old = np.zeros(n, bool)
    last_d = np.full(n, np.inf, np.float32)
    last_c = np.full(n, -1, np.int64)
    if previous is not None and previous["length"] == length:
        prev_keys = previous["keys"]
        to_row = np.array([row_of.get(k, -1) for k in prev_keys], np.int64)
        stats["removed"] = int((to_row < 0).sum())
        pq_, pc_, pd_ = previous["q"], previous["c"], previous["d"]  # indices into prev_keys
        q_row, c_row = to_row[pq_], to_row[pc_]
        # the stored bound of each kept query: its last stored entry, before any removal
        kept_query = to_row >= 0
        known[to_row[kept_query]] = True
        complete_old[to_row[kept_query]] = previous["complete"][kept_query]
        if len(pq_):
            lq = np.ones(len(pq_), bool)
            lq[:-1] = pq_[1:] != pq_[:-1]
            src = pq_[lq]
            dst = to_row[src]
            ok = dst >= 0
            last_d[dst[ok]] = pd_[lq][ok]
            last_c[dst[ok]] = c_row[lq][ok]  # -1 when that entry left: then ties at its distance are out
        live = (q_row >= 0) & (c_row >= 0)
        old_q, old_c, old_d = q_row[live], c_row[live], pd_[live]
    new_rows = np.flatnonzero(~known)
    old_rows = np.flatnonzero(known)
    # old images against the new ones, merged into their stored lists
    aq, ac, ad = _exact_knn(x, old_rows, new_rows, length, "retrieval (old vs new)")
    stats["against_new"] = len(old_rows) if len(new_rows) else 0
    a_truncated = len(new_rows) > length
    bd, bc = np.where(complete_old, np.inf, last_d).astype(np.float32), np.where(complete_old, n, last_c)
    if a_truncated:
        ald, alc = _last_per_query(aq, [ad, ac], n, [np.inf, n])
        nearer = _within(ald, alc, bd, bc)
        bd, bc = np.where(nearer, ald, bd), np.where(nearer, alc, bc)
    mq = np.concatenate([old_q, aq])
    mc = np.concatenate([old_c, ac])
    md = np.concatenate([old_d, ad]).astype(np.float32)
    whole = np.isinf(bd) & (np.bincount(mq, minlength=n) <= length)  # nothing cut: every other image
    exact = _within(md, mc, bd[mq], bc[mq])
    mq, mc, md = sorted_capped(mq[exact], mc[exact], md[exact], length)
    count = np.bincount(mq, minlength=n)
    complete = np.zeros(n, bool)
    complete[old_rows] = whole[old_rows]
    short = old_rows[(count[old_rows] < min(needed, n - 1)) & ~complete[old_rows]]
    stats["re_searched"] = len(short)
    redo = np.union1d(new_rows, short)
    stats["searched"] = len(new_rows)
    drop = np.isin(mq, redo)
    fq, fc, fd = search(x, redo, length)
    q, c, d = np.concatenate([mq[~drop], fq]), np.concatenate([mc[~drop], fc]), np.concatenate([md[~drop], fd])
    order = np.argsort(q, kind="stable")  # each query's entries come from one of the two, already in order
    q, c, d = q[order], c[order], d[order]
    complete[redo] = n - 1 <= length
    return Lists(q, c, d.astype(np.float32), complete, length), stats


def save(path: Path, lists: Lists, keys: list[tuple[int, str, str]], identity: dict[str, Any]) -> Path:
    """Write ``lists`` as RUN/neighbours.parquet (one row per image, in path order)."""
    n = len(keys)
    ids = np.array([k[0] for k in keys], np.int64)
    offsets = np.zeros(n + 1, np.int32)
    np.cumsum(np.bincount(lists.q, minlength=n), out=offsets[1:])
    table = pa.table(
        {
            "image_id": pa.array(ids, pa.int32()),
            "sha256": pa.array([k[1] for k in keys], pa.string()),
            "path": pa.array([k[2] for k in keys], pa.string()),
            "complete": pa.array(lists.complete, pa.bool_()),
            "neighbours": pa.ListArray.from_arrays(pa.array(offsets), pa.array(ids[lists.c], pa.int32())),
            "distances": pa.ListArray.from_arrays(pa.array(offsets), pa.array(lists.d, pa.float32())),
        }
    )
    return write_table(path, "neighbours", table, extra={**identity, "length": lists.length})


def load(path: Path, identity: dict[str, Any]) -> dict[str, Any] | None:
    """The stored lists when ``path`` holds lists of the same identity (descriptor settings and
    encoder), else None: {keys, q, c, d (indices into keys), complete, length}."""
    if not path.is_file():
        return None
    try:
        meta = read_meta(path)
        extra = meta.get("extra", {})
        if any(extra.get(k) != v for k, v in identity.items()):
            log.info("neighbours: stored lists were computed with other settings; searching everything")
            return None
        t = read_table(path, "neighbours")
    except UserError as exc:
        log.warning("neighbours: %s; searching everything", exc)
        return None
    ids = np.asarray(t.column("image_id").to_numpy(), np.int64)
    keys = list(zip(ids.tolist(), t.column("sha256").to_pylist(), t.column("path").to_pylist()))
    nb = t.column("neighbours").combine_chunks()
    dist = t.column("distances").combine_chunks()
    sizes = np.diff(np.asarray(nb.offsets.to_numpy(), np.int64))
    c_ids = np.asarray(nb.flatten().to_numpy(), np.int64)
    sorter = np.argsort(ids, kind="stable")
    pos = np.clip(np.searchsorted(ids[sorter], c_ids), 0, max(len(ids) - 1, 0))
    c = sorter[pos] if len(ids) else np.zeros(0, np.int64)
    if len(c_ids) and not np.array_equal(ids[c], c_ids):
        log.warning("neighbours: %s names images it has no row for; searching everything", path)
        return None
    return {
        "keys": keys,
        "q": np.repeat(np.arange(len(ids)), sizes),
        "c": c,
        "d": np.asarray(dist.flatten().to_numpy(), np.float32),
        "complete": np.asarray(t.column("complete").to_numpy(zero_copy_only=False), bool),
        "length": int(extra.get("length", -1)),
    }
