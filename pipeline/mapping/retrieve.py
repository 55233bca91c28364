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
With a cap (``max_per_image > 0``, the default) the
capped radius search is a k-NN search with k = cap + 1 (+ the superset margin) whose hits are then
filtered by the radius, so the output is at most N * cap directed hits whatever the radius, the
paper's fallback 1.7 included. Without a cap (``max_per_image = 0``) it is a batched range search
(memory O(batch * N)), which only the exact index supports. No N x N array is ever built.

Index by N (:func:`choose_index`, ``retrieval.index``): ``auto`` (default) searches exactly
(``IndexFlatL2``) up to ``exact_max_images`` images and with an approximate index
(``retrieval.approximate``: ``hnsw`` = ``IndexHNSWFlat``, M 32, ``hnsw_ef_construction`` 40 and
efSearch ``hnsw_ef_search`` (0 = max(64, 2 k)), the default;
or ``ivf`` = ``IndexIVFFlat`` with ``ivf_nlist`` lists (0 = 4 sqrt(N)) and ``ivf_nprobe`` probes) above; ``flat``, ``ivf`` and ``hnsw`` force
one. An approximate search is checked at build time: ``recall_sample`` seeded images are searched
exactly as well and the recall of their final (radius-filtered, capped) neighbour lists is logged
and stored in the candidates' metadata (:func:`approximate_recall`). Approximate indexes are built
by several threads (IVF's k-means, HNSW's graph), so their result may vary slightly between runs:
use ``flat`` where tables must be bit-for-bit reproducible.

Small collections (radius mode, fewer than ``retrieval.exhaustive_below`` images): every pair is a
candidate (:func:`exhaustive_pairs`), as COLMAP and hloc advise for small sets: N(N-1)/2 pairs cost
about as much as the radius search's capped N * max_per_image there, and no true overlap is lost to a
radius calibrated on few samples or to a vocabulary fitted on few images (docs/real.md).

Nightly builds: exact capped retrieval (index ``flat``, radius with a cap or top-k) keeps every image's
nearest neighbours in ``RUN/neighbours.parquet`` and reads the candidates off those lists; the next
build searches only the new (changed, renamed) images against all and the old ones against the new,
with the same candidates as a fresh search (:mod:`pipeline.mapping.neighbours`).

Output ``candidates.parquet``: i < j, deduplicated, sorted by (i, j), with the L2 ``distance``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.artifacts import (
    RunLayout,
    file_fingerprint,
    fingerprint,
    is_fresh,
    iter_batches,
    read_json,
    read_meta,
    read_table,
    write_table,
)
from pipeline.config import ALGORITHM_VERSIONS, BuildConfig, RetrievalConfig, RetrievalMode, config_hash, to_dict
from pipeline.errors import UserError
from pipeline.log import progress
from pipeline.mapping import neighbours
from pipeline.mapping.neighbours import SUPERSET_K as _SUPERSET_K
from pipeline.mapping.neighbours import exact_distances
from pipeline.mapping.neighbours import rank_hits as _neighbour_lists

_SUPERSET_RADIUS = 1e-4  # relative widening of the squared radius FAISS searches (exact test after)

__all__ = [
    "approximate_recall",
    "choose_index",
    "degree_stats",
    "exhaustive_pairs",
    "knn",
    "knn_outside",
    "load_descriptors",
    "main",
    "radius_pairs",
    "stage_hash",
    "topk_pairs",
]

log = logging.getLogger(__name__)

_MAX_BATCH_RESULTS = 4_000_000  # cap on range-search results held at once (batch rows * N)


def load_descriptors(run: RunLayout, ok_only: bool = True, path_order: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Global descriptors of the run: (image_ids [N] int64, descriptors [N x D] float32, unit L2 norm).

    With ``ok_only`` only images whose status in images.parquet is 'ok' are returned. Rows are in
    image_id order, or with ``path_order`` in the images' path rank (== image_id order on a fresh RUN).
    The table is read one row group at a time into the one [N x D] array returned: it is never held twice.
    """
    ids = read_table(run.descriptors, "descriptors", columns=["image_id"]).column("image_id").to_numpy()
    ids = np.asarray(ids, np.int64)
    rows = np.arange(len(ids))
    if ok_only and run.images.exists():
        img = read_table(run.images, "images", columns=["image_id", "status"])
        ok = set(
            np.asarray(img.column("image_id").to_numpy())[np.asarray(img.column("status").to_pylist()) == "ok"].tolist()
        )
        rows = rows[np.array([i in ok for i in ids], bool)]
    rows = rows[np.argsort(ids[rows], kind="stable")]
    if path_order:
        from pipeline.mapping.ingest import path_rank

        rank = path_rank(read_table(run.images, "images", columns=["image_id", "path"]))
        rows = rows[np.argsort(np.array([rank[int(i)] for i in ids[rows]], np.int64), kind="stable")]
    dest = np.full(len(ids), -1, np.int64)  # output row of each table row (-1: left out)
    dest[rows] = np.arange(len(rows))
    x = np.zeros((0, 0), np.float32)
    start = 0
    for b in iter_batches(run.descriptors, "descriptors", columns=["descriptor"]):
        col = b.column("descriptor")
        if start == 0:
            dim = col.type.list_size if pa.types.is_fixed_size_list(col.type) else (len(col[0]) if len(col) else 0)
            x = np.empty((len(rows), dim), np.float32)
        part = np.asarray(col.flatten().to_numpy(zero_copy_only=False), np.float32).reshape(len(col), x.shape[1])
        to = dest[start : start + len(col)]
        keep = to >= 0
        if not np.all(np.isfinite(part[keep])):
            raise UserError(run.descriptors, "holds non-finite descriptor values")
        x[to[keep]] = part[keep]
        start += len(col)
    return ids[rows], x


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


def _cap_sorted(
    x: np.ndarray, q: int, idx: np.ndarray, cap: int, r2: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Neighbours of query q among FAISS hits ``idx`` and their exact L2 distances, without q itself:
    within squared radius ``r2`` when given, nearest first (ties by index), at most ``cap`` (0 = all)."""
    _, c, d = _neighbour_lists(x, np.array([q]), np.asarray(idx).reshape(1, -1), cap, r2)
    return c, d


_INDEXES = ("auto", "flat", "ivf", "hnsw")
_KNN_BATCH = 16_384  # queries per FAISS search call (progress and bounded result memory)


def choose_index(n: int, index: str = "auto", exact_max_images: int = 50_000, approximate: str = "hnsw") -> str:
    """The FAISS index retrieval uses for ``n`` images: ``flat`` (exact), ``ivf`` or ``hnsw``.

    ``index = 'auto'``: exact up to ``exact_max_images`` images, ``approximate`` above; any other
    value is returned as it is (after checking it).
    """
    if index not in _INDEXES:
        raise UserError("retrieval.index", f"'{index}' is not one of: {', '.join(_INDEXES)}")
    if approximate not in ("ivf", "hnsw"):
        raise UserError("retrieval.approximate", f"'{approximate}' is not one of: ivf, hnsw")
    if index != "auto":
        return index
    return "flat" if n <= exact_max_images else approximate


def _build_index(
    x: np.ndarray,
    kind: str,
    k: int,
    nlist: int = 0,
    nprobe: int = 16,
    seed: int = 0,
    ef_search: int = 0,
    ef_construction: int = 40,
):
    """A FAISS index over ``x`` [N x D] of ``kind`` flat | ivf | hnsw, ready to search for k neighbours
    (HNSW: M 32, ``ef_construction``, efSearch ``ef_search`` or, when 0, max(64, 2 k))."""
    import faiss

    n, dim = x.shape
    if kind == "flat":
        index = faiss.IndexFlatL2(dim)
    elif kind == "hnsw":
        index = faiss.IndexHNSWFlat(dim, 32)
        index.hnsw.efConstruction = max(1, int(ef_construction))
        index.hnsw.efSearch = int(ef_search) if ef_search > 0 else max(64, 2 * k)
    elif kind == "ivf":
        lists = int(nlist) if nlist > 0 else round(4 * float(np.sqrt(n)))
        lists = max(1, min(lists, n // 39))  # faiss wants >= 39 training points per list
        quantizer = faiss.IndexFlatL2(dim)
        index = faiss.IndexIVFFlat(quantizer, dim, lists, faiss.METRIC_L2)
        index.cp.seed = int(seed)
        train = min(n, 64 * lists)
        rows = np.sort(np.random.default_rng(seed).choice(n, size=train, replace=False)) if train < n else slice(None)
        index.train(np.ascontiguousarray(x[rows]))
        index.nprobe = max(1, min(int(nprobe), lists))
    else:
        raise UserError("retrieval.index", f"'{kind}' is not one of: flat, ivf, hnsw")
    index.add(x)
    return index


def knn(
    x: np.ndarray,
    k: int,
    kind: str = "flat",
    nlist: int = 0,
    nprobe: int = 16,
    seed: int = 0,
    queries=None,
    ef_search: int = 0,
    ef_construction: int = 40,
) -> np.ndarray:
    """FAISS neighbour labels ``[Q x k]`` (-1 = none) of the rows ``queries`` (default: all) of ``x`` among all of ``x``.

    ``kind`` flat (exact), ivf or hnsw; batched so the result is the only O(N * k) array.
    """
    import faiss

    n = len(x)
    k = max(1, min(int(k), n))
    q = np.arange(n) if queries is None else np.asarray(queries, np.int64)
    out = np.empty((len(q), k), np.int64)
    base = np.ascontiguousarray(x, np.float32)
    # flat: faiss.knn searches x in place, the labels of IndexFlatL2.search without the index's copy of N x D
    index = None if kind == "flat" else _build_index(base, kind, k, nlist, nprobe, seed, ef_search, ef_construction)

    def search(rows: np.ndarray) -> np.ndarray:
        xq = np.ascontiguousarray(base[rows])
        return faiss.knn(xq, base, k)[1] if index is None else index.search(xq, k)[1]

    starts = range(0, len(q), _KNN_BATCH)
    for s in progress(starts, desc=f"retrieval ({kind})", total=len(starts), unit="batch"):
        out[s : s + _KNN_BATCH] = search(q[s : s + _KNN_BATCH])
    return out


def knn_outside(
    x: np.ndarray,
    groups: np.ndarray,
    queries: np.ndarray,
    k: int,
    kind: str = "flat",
    nlist: int = 0,
    nprobe: int = 16,
    seed: int = 0,
    ef_search: int = 0,
    ef_construction: int = 40,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each query row's ``k`` nearest rows of ``x`` [N x D] in another group (``groups`` [N], e.g. map
    components): (query rows, neighbour rows, exact L2 distances), nearest first, ties by row.

    One FAISS index of ``kind`` over all rows; the queries of each group search it with an ID selector
    that leaves out the group's own rows, asking for the superset margin on top of k, and the hits are
    re-scored exactly like every other retrieval (:func:`exact_distances`).
    """
    import faiss

    n = len(x)
    groups = np.asarray(groups, np.int64)
    queries = np.asarray(queries, np.int64)
    empty = np.zeros(0, np.int64)
    if n < 2 or k <= 0 or len(queries) == 0:
        return empty, empty, np.zeros(0, np.float32)
    kk = max(1, min(int(k) + _SUPERSET_K, n))
    index = _build_index(x, kind, kk, nlist, nprobe, seed, ef_search, ef_construction)
    rows, cols, dists = [], [], []
    for g in np.unique(groups[queries]):
        q = queries[groups[queries] == g]
        own = np.ascontiguousarray(np.flatnonzero(groups == g).astype(np.int64))
        inner = faiss.IDSelectorBatch(len(own), faiss.swig_ptr(own))
        sel = faiss.IDSelectorNot(inner)
        if kind == "ivf":
            params = faiss.SearchParametersIVF(sel=sel, nprobe=int(index.nprobe))
        elif kind == "hnsw":
            params = faiss.SearchParametersHNSW(sel=sel, efSearch=int(index.hnsw.efSearch))
        else:
            params = faiss.SearchParameters(sel=sel)
        for s in range(0, len(q), _KNN_BATCH):
            part = q[s : s + _KNN_BATCH]
            _, lab = index.search(np.ascontiguousarray(x[part]), kk, params=params)
            a, c, d = _neighbour_lists(x, part, lab, int(k))
            rows.append(a)
            cols.append(c)
            dists.append(d)
        del inner, sel, params, own  # the selectors point into own: keep it alive until here
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(dists)


def stage_hash(rc: RetrievalConfig) -> str:
    """Config hash of candidates.parquet: the retrieval settings without the bridge pass's
    (``bridge_*``, read by :mod:`pipeline.mapping.bridge`), so turning the second pass on or off
    leaves the first pass's candidates, and everything built on them, as they are."""
    d = {k: v for k, v in to_dict(rc).items() if not k.startswith("bridge_")}
    return config_hash(d, ALGORITHM_VERSIONS["retrieval"])


def _search_k(cap: int) -> int:
    """FAISS neighbours asked for to keep ``cap``: the query itself and the superset margin on top."""
    return cap + 1 + _SUPERSET_K


def approximate_recall(
    x: np.ndarray, labels: np.ndarray, cap: int, r2: float | None, sample: int, seed: int = 0
) -> dict[str, float | int]:
    """Recall of approximate neighbour lists against exact search on ``sample`` seeded query images.

    ``labels`` [N x k]: the approximate FAISS hits of every row. For each sampled query the final list
    (radius ``r2`` when given, at most ``cap``) is computed from its approximate hits and from an exact
    flat search of the same k; recall = kept exact neighbours also kept approximately / kept exact ones.
    """
    n = len(x)
    m = min(n, max(0, int(sample)))
    if m == 0:
        return {"sample": 0, "recall": float("nan"), "exact_neighbours": 0}
    rows = np.sort(np.random.default_rng(seed).choice(n, size=m, replace=False))
    exact = knn(x, labels.shape[1], "flat", queries=rows)
    qa, ca, _ = _neighbour_lists(x, rows, labels[rows], cap, r2)
    qe, ce, _ = _neighbour_lists(x, rows, exact, cap, r2)
    found = np.isin(qe * n + ce, qa * n + ca)
    total = len(qe)
    return {"sample": m, "recall": float(found.mean()) if total else 1.0, "exact_neighbours": int(total)}


def _pairs_from_labels(
    x: np.ndarray, labels: np.ndarray, cap: int, r2: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undirected pairs (a < b, unique, sorted) of every row's kept neighbours among ``labels`` [N x k]."""
    rows, cols, dists = [], [], []
    for s in range(0, len(x), _KNN_BATCH):
        q, c, d = _neighbour_lists(x, np.arange(s, min(s + _KNN_BATCH, len(x))), labels[s : s + _KNN_BATCH], cap, r2)
        rows.append(q)
        cols.append(c)
        dists.append(d)
    return _finish(rows, cols, dists)


def _radius_r2(radius: float) -> float:
    # The radius is inclusive (s_ij <= d_VPR, as in the paper) while faiss' range search is strict and
    # works in float32: widen the squared radius by a relative 1e-5 so the pair that defined d_VPR stays in.
    return float(radius) ** 2 * (1 + 1e-5) + 1e-7


def radius_pairs(
    x: np.ndarray, radius: float, max_per_image: int = 0, index: str = "flat", **index_args
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All pairs within L2 ``radius`` of each other, capped per image.

    x: [N x D] float32 descriptors; ``index`` flat | ivf | hnsw (``index_args``: nlist, nprobe, seed
    for :func:`knn`). Returns (a [P], b [P], distance [P]) as row indices into x with a < b, unique,
    sorted by (a, b); distance is plain L2.
    """
    import faiss

    n = len(x)
    if n < 2:
        return _finish([], [], [])
    r2 = _radius_r2(radius)
    cap = max(0, int(max_per_image))
    if cap > 0:
        return _pairs_from_labels(x, knn(x, _search_k(cap), index, **index_args), cap, r2)
    if index != "flat":
        raise UserError("retrieval.max_per_image", f"0 (no cap) needs the exact index 'flat', not '{index}'")
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    dists: list[np.ndarray] = []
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


def topk_pairs(x: np.ndarray, k: int, index: str = "flat", **index_args) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k nearest neighbours of every row (union of both directions): (a, b, distance), a < b."""
    n = len(x)
    if n < 2 or k <= 0:
        return _finish([], [], [])
    return _pairs_from_labels(x, knn(x, _search_k(k), index, **index_args), k, None)


def exhaustive_pairs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair of rows of ``x`` [N x D]: (a, b, distance), a < b, sorted by (a, b). For small N only."""
    a, b = np.triu_indices(len(x), 1)
    a, b = a.astype(np.int64), b.astype(np.int64)
    return a, b, exact_distances(x, a, b)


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


def _retrieve(
    x: np.ndarray, rc: RetrievalConfig, d_vpr: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, float | None, dict[str, Any]]:
    """The stage's pairs (a, b, distance), a description, the radius and the search record (index, recall).

    One FAISS k-NN search serves both the capped radius neighbours and the ``min_per_image`` nearest
    ones; an approximate index is checked against exact search on ``rc.recall_sample`` images.
    """
    n = len(x)
    kind = choose_index(n, rc.index, rc.exact_max_images, rc.approximate)
    index_args = {
        "nlist": rc.ivf_nlist,
        "nprobe": rc.ivf_nprobe,
        "seed": rc.seed,
        "ef_search": rc.hnsw_ef_search,
        "ef_construction": rc.hnsw_ef_construction,
    }
    search: dict[str, Any] = {"index": kind, "images": n}
    radius = None
    if rc.mode == RetrievalMode.RADIUS:
        assert d_vpr is not None
        radius = d_vpr * float(rc.radius_scale)
        cap = max(0, int(rc.max_per_image))
        keep_near = max(0, int(rc.min_per_image))
        if cap == 0 and kind != "flat":
            log.warning("retrieval: max_per_image = 0 (no cap) searches exactly over all %d images", n)
            kind = search["index"] = "flat"
        what = f"radius {radius:.4f} (d_VPR {d_vpr:.4f} x {rc.radius_scale}), cap {cap}, index {kind}"
        if cap == 0 or n < 2:
            a, b, d = radius_pairs(x, radius, cap, "flat")
            if keep_near > 0:
                a, b, d = _union(a, b, d, *topk_pairs(x, keep_near))
        else:
            labels = knn(x, _search_k(max(cap, keep_near)), kind, **index_args)
            r2 = _radius_r2(radius)
            a, b, d = _pairs_from_labels(x, labels, cap, r2)
            if keep_near > 0:
                a, b, d = _union(a, b, d, *_pairs_from_labels(x, labels, keep_near, None))
            if kind != "flat":
                search.update(approximate_recall(x, labels, cap, r2, rc.recall_sample, rc.seed))
        if keep_near > 0:
            # A calibrated radius can be tight when the anchors' strong matches are all near copies;
            # keeping each image's nearest neighbours stops that from fragmenting the map.
            what += f", plus the {keep_near} nearest per image"
    else:
        labels = knn(x, _search_k(rc.k), kind, **index_args) if n >= 2 and rc.k > 0 else np.zeros((0, 0), np.int64)
        a, b, d = _pairs_from_labels(x, labels, rc.k, None) if labels.size else _finish([], [], [])
        what = f"top-{rc.k}, index {kind}"
        if kind != "flat" and labels.size:
            search.update(approximate_recall(x, labels, rc.k, None, rc.recall_sample, rc.seed))
    if "recall" in search:
        log.info(
            "retrieval: approximate index %s, recall %.4f against exact search on %d sampled images (%d exact neighbours)",
            kind,
            search["recall"],
            search["sample"],
            search["exact_neighbours"],
        )
    return a, b, d, what, radius, search


def _needed(rc: RetrievalConfig) -> int:
    """The longest neighbour list the candidates take: max(cap, min_per_image) or k."""
    if rc.mode == RetrievalMode.RADIUS:
        return max(int(rc.max_per_image), int(rc.min_per_image))
    return int(rc.k)


def _keeps_lists(n: int, rc: RetrievalConfig) -> bool:
    """Exact capped retrieval keeps neighbour lists a later build updates (pipeline/mapping/neighbours.py)."""
    capped = rc.max_per_image > 0 if rc.mode == RetrievalMode.RADIUS else rc.k > 0
    return capped and choose_index(n, rc.index, rc.exact_max_images, rc.approximate) == "flat"


def _select(lists: neighbours.Lists, cap: int, r2: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undirected pairs (a < b) of each list's first ``cap`` entries within squared radius ``r2``."""
    q, c, d = neighbours.within_radius(lists.q, lists.c, lists.d, r2)
    q, c, d = neighbours.sorted_capped(q, c, d, cap, presorted=True)  # a filter keeps the order
    return _finish([q], [c], [d])


def _retrieve_from_lists(
    run: RunLayout, ids: np.ndarray, x: np.ndarray, rc: RetrievalConfig, d_vpr: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, float | None, dict[str, Any]]:
    """:func:`_retrieve` for exact capped retrieval, from the stored neighbour lists brought up to date
    (only new images are searched against all, old ones against the new; pipeline/mapping/neighbours.py)."""
    meta = read_meta(run.descriptors)
    identity = {
        "descriptors_config_hash": meta.get("config_hash"),
        "encoder_fingerprint": meta.get("extra", {}).get("encoder_fingerprint"),
        "algorithm": ALGORITHM_VERSIONS["retrieval"],
    }
    images = read_table(run.images, "images", columns=["image_id", "sha256", "path"]).to_pydict()
    by_id = {int(i): (sha, p) for i, sha, p in zip(images["image_id"], images["sha256"], images["path"])}
    keys = [(int(i), *by_id[int(i)]) for i in ids]
    previous = neighbours.load(run.neighbours, identity)
    lists, counts = neighbours.update(x, keys, _needed(rc), previous)
    neighbours.save(run.neighbours, lists, keys, identity)
    log.info(
        "retrieval: %d images searched against all, %d against the %d new ones only, %d lists searched again "
        "(cut short by removals), %d images left the stored lists",
        counts["searched"],
        counts["against_new"],
        counts["searched"],
        counts["re_searched"],
        counts["removed"],
    )
    search: dict[str, Any] = {"index": "flat", "images": len(ids), "lists": counts}
    radius = None
    if rc.mode == RetrievalMode.RADIUS:
        assert d_vpr is not None
        radius = d_vpr * float(rc.radius_scale)
        cap, keep_near = int(rc.max_per_image), max(0, int(rc.min_per_image))
        what = f"radius {radius:.4f} (d_VPR {d_vpr:.4f} x {rc.radius_scale}), cap {cap}, index flat"
        a, b, d = _select(lists, cap, _radius_r2(radius))
        if keep_near > 0:
            a, b, d = _union(a, b, d, *_select(lists, keep_near, None))
            what += f", plus the {keep_near} nearest per image"
    else:
        a, b, d = _select(lists, int(rc.k), None)
        what = f"top-{rc.k}, index flat"
    return a, b, d, what, radius, search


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
    cfg_hash = stage_hash(rc)
    fp = fingerprint(*parts)
    if is_fresh(run.candidates, cfg_hash, fp):
        log.info("candidates.parquet is up to date; skipping")
        return run.candidates
    ids, x = load_descriptors(run, path_order=True)  # ties by row then fall as in a fresh build of the same images
    mode_name = str(rc.mode)
    exhaustive = radius_mode and len(ids) < rc.exhaustive_below
    keeps_lists = not exhaustive and _keeps_lists(len(ids), rc)
    if exhaustive:
        mode_name = "exhaustive"
        a, b, d = exhaustive_pairs(x)
        radius, search = None, {"index": "exhaustive", "images": len(ids)}
        what = f"exhaustive ({len(ids)} images < retrieval.exhaustive_below = {rc.exhaustive_below})"
    elif keeps_lists:
        a, b, d, what, radius, search = _retrieve_from_lists(run, ids, x, rc, d_vpr)
    else:
        a, b, d, what, radius, search = _retrieve(x, rc, d_vpr)
    if not keeps_lists:
        run.neighbours.unlink(missing_ok=True)  # lists of an earlier build: they would name removed images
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
        extra={"mode": mode_name, "radius": radius, "per_image": st, "images": len(ids), "search": search},
    )
