"""BPL: Belief Propagation Localization of an image stream on the topological map.

The filter keeps a belief ``b_t`` over the map's vertices (the accepted images of a run) and
runs one prediction-correction cycle per query frame:

1. likelihood ``L_i = exp(-lambda d_i)`` of the query descriptor ``z_t`` against every vertex
   descriptor ``z_i`` (or a FAISS shortlist of them on large maps);
2. prediction ``bbar_t = (1 - eps) b_{t-1} T + eps / N`` with ``T`` the row-normalised K-hop
   reachability ``C = sum_{m=0..K} A^m`` of the binary map adjacency ``A`` (sparse, never
   dense) and ``eps = cfg.jump`` (our addition, see below; ``eps L / sum(L)`` instead of
   ``eps / N`` with ``jump_spread = likelihood``);
3. fusion weights ``w_p`` / ``w_o = 1 - w_p`` from the normalised entropy of a belief;
4. posterior ``b_t ∝ bbar_t^w_p L^w_o``, computed in log space, and the MAP vertex.

Where the paper's main text and its appendix disagree, both variants are implemented and
:class:`pipeline.config.LocalizeConfig` picks one (the defaults are marked *default*):

=================  ===========================================  ==============================================
choice             main text (§BPL)                             appendix (Alg. 1 + derivation)
=================  ===========================================  ==============================================
distance           squared L2 ``||z_t - z_i||^2`` (*default*)   Alg. 1: squared L2; prose: "Euclidean" (``l2``)
lambda             fixed, 5; impl. details: 10 (*default*, 10)  adaptive ``ln(delta) / (q97.5(d) - q2.5(d))``,
                                                                delta = 5 (``lambda_mode = adaptive``)
fusion weight      ``w_p = 1 - H_n(b_{t-1})`` of the PRIOR      piecewise in ``eta = H_n(bbar_t)`` of the
                   belief (``fusion = entropy``)                PREDICTED belief (*default*, ``piecewise``)
=================  ===========================================  ==============================================

``lambda_fixed`` defaults to 10 (implementation details); the main text's 5 is one config
value away. ``fusion = fixed`` is the ablation "without adaptive fusion".

**The jump share** ``eps`` (``cfg.jump``, default 0.05; 0 = the paper's filter, method
``bpl-nojump``) is not in the paper. Without it a vertex farther than K map edges from every
vertex the belief holds has prediction 0, hence log-posterior -inf whatever its likelihood: a
step the map lacks an edge for (or a kidnap) leaves the filter on the wrong place until the
diffusion creeps back. ``eps`` of the predicted mass is therefore spread over the vertices:
uniformly (``jump_spread = uniform``, default; the classic kidnapped-robot prior), or in
proportion to the current frame's likelihood (``likelihood``, method ``bpl-jump-lik``; "sensor
resetting" in Monte Carlo localization, Lenser & Veloso 2000). The uniform share gives the
vertex the frame points at only ``eps / N``, so after a missing map edge the prior outvotes a
clear observation for a frame or two; the likelihood-spread share puts most of ``eps`` there,
but just as much on a far place that looks the same. The value 0.05 was chosen with the uniform
spread on the ``paper-small`` worlds' node paths; the comparison of the two spreads is in
docs/localization.md (the likelihood spread gains 0.01 there and loses 0.04 on the aliased
synthetic worlds, so the default stays uniform).

Poses are not used here; where they appear (ground truth), they follow the project convention:
``x_m``, ``y_m`` on the floor plane, ``yaw_rad`` counter-clockwise from +x, camera poses named by
direction (``cam_from_world`` maps world points into the camera frame, ``world_from_cam`` back).
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import scipy.sparse as sp

from pipeline.artifacts import (
    DatasetLayout,
    RunLayout,
    file_fingerprint,
    fingerprint,
    is_fresh,
    read_json,
    read_table,
    write_json,
    write_table,
)
from pipeline.config import LocalizeConfig, config_hash, to_dict
from pipeline.errors import UserError
from pipeline.log import progress

if TYPE_CHECKING:
    import faiss

__all__ = [
    "BPLFilter",
    "Localizer",
    "MapData",
    "ReplayInputs",
    "StepResult",
    "TransitionModel",
    "adaptive_lambda",
    "adjacency_matrix",
    "cache_fill_order",
    "distances_to",
    "load_map",
    "main",
    "normalized_entropy",
    "output_path",
    "piecewise_w_p",
    "query_descriptors",
    "query_images",
    "query_scales",
    "replay",
    "replay_inputs",
]

log = logging.getLogger(__name__)

IVF_FROM = 5000  # 'auto' shortlist index: exact flat search below this many vertices, IVF above
IVF_PCA_DIM = 64  # the IVF shortlist searches PCA-reduced descriptors (exact distances follow)
IVF_PROBES = 16  # inverted lists visited per query


# --------------------------------------------------------------------------------------------
# Transition model
# --------------------------------------------------------------------------------------------


def adjacency_matrix(n: int, i: np.ndarray, j: np.ndarray) -> sp.csr_matrix:
    """Binary symmetric adjacency [N x N] (float64 CSR) without self loops."""
    i = np.asarray(i, dtype=np.int64).ravel()
    j = np.asarray(j, dtype=np.int64).ravel()
    if i.shape != j.shape:
        raise ValueError("edge endpoint arrays differ in length")
    if i.size and (min(i.min(), j.min()) < 0 or max(i.max(), j.max()) >= n):
        raise ValueError(f"edge endpoint outside 0..{n - 1}")
    keep = i != j
    i, j = i[keep], j[keep]
    rows = np.concatenate([i, j])
    cols = np.concatenate([j, i])
    a = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n), dtype=np.float64)
    a.sum_duplicates()
    a.data[:] = 1.0  # parallel edges count once
    return a


class TransitionModel:
    """Row-stochastic K-hop transition ``T = rownorm(sum_{m=0..K} A^m)`` on a sparse graph.

    ``matrix`` is ``T`` [N x N] (CSR, float64): ``T[i, j] > 0`` exactly when the hop distance
    between ``i`` and ``j`` is at most K. :meth:`predict` computes ``bbar = b T`` either with
    ``T`` or, when cheaper, in factored form ``C (b / r)`` (``r`` = row sums of ``C``, ``C``
    symmetric) by K sparse products with ``A`` (Horner's scheme): both are exact.
    """

    def __init__(self, adjacency: sp.csr_matrix, hops: int, matrix: sp.csr_matrix | None = None) -> None:
        if hops < 0:
            raise ValueError("hops must be >= 0")
        self.adjacency = sp.csr_matrix(adjacency, dtype=np.float64)
        self.hops = int(hops)
        self.n = int(self.adjacency.shape[0])
        self.row_sums = self._horner(np.ones(self.n))  # [N] sum_j C_ij (number of <=K walks)
        self._matrix = matrix

    @classmethod
    def from_edges(cls, n_vertices: int, i: np.ndarray, j: np.ndarray, hops: int = 3) -> TransitionModel:
        """Build from an undirected edge list (``i[k]``-``j[k]``, vertex indices 0..N-1)."""
        a = adjacency_matrix(int(n_vertices), i, j)
        model = cls(a, hops)
        model._matrix = model._build_matrix()
        return model

    @classmethod
    def cached(
        cls, cache_dir: Path, key: str, n_vertices: int, i: np.ndarray, j: np.ndarray, hops: int = 3
    ) -> TransitionModel:
        """Like :meth:`from_edges`, reusing ``cache_dir/transition-K{hops}-{key}.npz`` when present.

        ``key`` must identify the edge list (e.g. the edges file fingerprint). The file holds the
        CSR arrays of ``T`` (``scipy.sparse.save_npz``, no pickle).
        """
        path = Path(cache_dir) / f"transition-K{hops}-{key}.npz"
        a = adjacency_matrix(int(n_vertices), i, j)
        if path.is_file():
            try:
                t = sp.load_npz(path).tocsr()
                if t.shape == (n_vertices, n_vertices):
                    log.debug("transition loaded from %s", path)
                    return cls(a, hops, t)
            except (OSError, ValueError) as exc:
                log.warning("ignoring unreadable transition cache %s (%s)", path, exc)
        model = cls(a, hops)
        model._matrix = model._build_matrix()
        model.save(path)
        return model

    def save(self, path: Path) -> Path:
        """Write ``T`` as a CSR .npz (atomic)."""
        from pipeline.artifacts import atomic_path

        with atomic_path(path, suffix=".npz") as tmp:
            sp.save_npz(tmp, self.matrix, compressed=False)
        return Path(path)

    def _build_matrix(self) -> sp.csr_matrix:
        n = self.n
        eye = sp.identity(n, dtype=np.float64, format="csr")
        c = eye.copy()
        power = eye
        for _ in range(self.hops):
            power = (power @ self.adjacency).tocsr()  # walk counts grow fast: float64
            c = c + power
        c = c.tocsr()
        c.sum_duplicates()
        t = sp.diags(1.0 / np.asarray(c.sum(axis=1)).ravel()) @ c
        return sp.csr_matrix(t)

    @property
    def matrix(self) -> sp.csr_matrix:
        """``T`` [N x N] CSR float64, rows sum to 1."""
        if self._matrix is None:
            self._matrix = self._build_matrix()
        return self._matrix

    def _horner(self, x: np.ndarray) -> np.ndarray:
        y = x
        for _ in range(self.hops):
            y = x + self.adjacency @ y
        return y

    @property
    def factored_cost(self) -> int:
        return self.hops * int(self.adjacency.nnz) + (self.hops + 1) * self.n

    def predict(self, belief: np.ndarray, how: str = "auto") -> np.ndarray:
        """``bbar = b T`` for a belief [N] (float64); ``how`` = auto | matrix | factored."""
        if how == "auto":
            how = "matrix" if self._matrix is not None and self._matrix.nnz <= self.factored_cost else "factored"
        if how == "matrix":
            return self.matrix.T @ belief
        return self._horner(belief / self.row_sums)

    def neighbours(self, vertex: int) -> np.ndarray:
        """Vertices within K hops of ``vertex`` (including itself)."""
        t = self.matrix
        return t.indices[t.indptr[vertex] : t.indptr[vertex + 1]]


# --------------------------------------------------------------------------------------------
# Filter pieces
# --------------------------------------------------------------------------------------------


def distances_to(
    query: np.ndarray,
    descriptors: np.ndarray,
    sq_norms: np.ndarray | None = None,
    kind: str = "l2sq",
    scale_match: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Distances [N] from ``query`` [D] to ``descriptors`` [N x D] without an N x N anything.

    ``kind = 'l2sq'``: squared L2 (range [0, 4] for unit vectors); ``'l2'``: plain L2 ([0, 2]).

    A query pyramid [S x D] (one row per scale, :func:`query_scales`) is as far from a vertex as
    its nearest row, after each row's distances are put in the units of row 0: a shrunk frame
    has fewer keypoints, so its descriptor is farther from every vertex and a raw minimum would
    mostly keep row 0. Row s is mapped affinely so that its median and its 2.5-97.5 %
    spread over the vertices equal row 0's (the quantiles of the adaptive lambda);
    ``scale_match`` passes that (gain, offset) map in, computed on other vertices (the
    shortlist's sample), otherwise it comes from ``descriptors`` themselves.
    """
    q = np.asarray(query, dtype=np.float32)
    if sq_norms is None:
        sq_norms = np.einsum("ij,ij->i", descriptors, descriptors)
    if q.ndim == 2 and q.shape[0] > 1:
        rows = _row_distances(q, descriptors, sq_norms, kind)
        return _matched_min(rows, scale_match if scale_match is not None else _scale_match(rows))
    q = q.ravel()
    d = sq_norms + float(q @ q) - 2.0 * (descriptors @ q)
    d = np.maximum(d.astype(np.float64), 0.0)
    if kind == "l2":
        return np.sqrt(d)
    if kind != "l2sq":
        raise UserError("localize.distance", f"'{kind}' is not one of: l2sq, l2")
    return d


def _row_distances(q: np.ndarray, descriptors: np.ndarray, sq_norms: np.ndarray, kind: str) -> np.ndarray:
    """Distances [S x N] of each query row [S x D] to every descriptor."""
    return np.stack([distances_to(r, descriptors, sq_norms, kind) for r in q])


def _scale_match(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-row gain and offset [S] mapping each row of distances [S x N] to row 0's median and
    2.5-97.5 % spread (identity for row 0, and for a row whose spread is zero)."""
    stats = np.array([_quantiles(r, (0.025, 0.5, 0.975)) for r in rows])  # [S x 3]
    spread = stats[:, 2] - stats[:, 0]
    gain = np.where(spread > 1e-12, spread[0] / np.maximum(spread, 1e-12), 1.0)
    offset = stats[0, 1] - gain * stats[:, 1]
    return gain, offset


def _matched_min(rows: np.ndarray, match: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Per vertex, the smallest of the rows of distances [S x N] after the (gain, offset) map."""
    gain, offset = match
    return (rows * gain[:, None] + offset[:, None]).min(axis=0)


def _quantiles(d: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    """Quantiles with linear interpolation (numpy's default method) from one ``np.partition``."""
    n = d.size
    pos = [q * (n - 1) for q in qs]
    ks = sorted({k for p in pos for k in (math.floor(p), min(math.floor(p) + 1, n - 1))})
    part = np.partition(d, ks)
    out = []
    for p in pos:
        k = math.floor(p)
        frac = p - k
        lo = float(part[k])
        out.append(lo if frac == 0.0 else lo + frac * (float(part[min(k + 1, n - 1)]) - lo))
    return out


def adaptive_lambda(d: np.ndarray, delta: float, fallback: float) -> float:
    """Appendix: ``lambda = ln(delta) / (q_0.975(d) - q_0.025(d))``.

    Guard: when the 95 % spread is (numerically) zero the likelihood would be flat anyway and
    the formula divides by zero: ``fallback`` (the fixed lambda) is returned.
    """
    if d.size < 2:
        return float(fallback)
    lo, hi = _quantiles(d, (0.025, 0.975))
    spread = float(hi - lo)
    if not math.isfinite(spread) or spread <= 1e-12:
        return float(fallback)
    return float(math.log(delta) / spread)


def piecewise_w_p(eta: float) -> float:
    """Appendix schedule: 0.6 below eta 0.3, linear 0.6 - 0.75 (eta - 0.3) up to 0.7, then 0.3."""
    if eta < 0.3:
        return 0.6
    if eta <= 0.7:
        return 0.6 - 0.75 * (eta - 0.3)
    return 0.3


def normalized_entropy(p: np.ndarray, log_p: np.ndarray | None = None) -> float:
    """``H_n(p) = -sum p ln p / ln N`` in [0, 1] (0 for N = 1); zero entries contribute 0."""
    n = p.size
    if n <= 1:
        return 0.0
    if log_p is None:
        with np.errstate(divide="ignore"):
            log_p = np.log(p)
    with np.errstate(invalid="ignore"):
        s = float(np.dot(p, log_p))
    if not math.isfinite(s):  # zero entries: 0 * -inf
        s = float(np.dot(p, np.where(p > 0, log_p, 0.0)))
    h = -s / math.log(n)
    return min(max(h, 0.0), 1.0)


@dataclass(frozen=True)
class StepResult:
    """One filter update.

    estimate: MAP vertex (row index into the map descriptors); map_prob: its posterior;
    entropy: normalised entropy of the belief that set the fusion weight (prior for 'entropy',
    predicted for 'piecewise' and 'fixed'); w_p: prediction weight; top5: [5] most probable
    vertices (best first); belief: [N] float64 posterior (the filter's state: copy to keep).
    """

    estimate: int
    map_prob: float
    entropy: float
    w_p: float
    top5: np.ndarray
    belief: np.ndarray


class Localizer(Protocol):
    """What :func:`replay` drives: BPL and every baseline. Those that take a verified likelihood
    (``verify_top > 0``: BPL and single-frame VPR) accept ``update(descriptor, bonus)``."""

    def reset(self, belief: np.ndarray | None = None) -> None: ...

    def update(self, descriptor: np.ndarray) -> StepResult: ...


# A frame's verified-likelihood bonus: (vertex indices [M], unique; log-likelihood bonus [M]).
Bonus = tuple[np.ndarray, np.ndarray]


def _top(values: np.ndarray, k: int = 5) -> np.ndarray:
    """Indices of the k largest values, largest first (k argmax passes: cheaper than a partition)."""
    k = min(k, values.size)
    if values.size <= 4096:
        idx = np.argpartition(-values, k - 1)[:k]
        return idx[np.argsort(-values[idx], kind="stable")]
    work = values.copy() if not values.flags.writeable else values
    picked, saved = [], []
    for _ in range(k):
        i = int(np.argmax(work))
        picked.append(i)
        saved.append(work[i])
        work[i] = -np.inf
    work[picked] = saved  # restore
    return np.array(picked, dtype=np.int64)


class BPLFilter:
    """The BPL filter over N map vertices.

    transition: :class:`TransitionModel` on the N vertices; map_descriptors: [N x D] float32
    (L2-normalised global descriptors, row = vertex); cfg: :class:`LocalizeConfig`.

    With ``cfg.shortlist = M`` (0 < M < N) the likelihood is evaluated exactly only on the union
    of a FAISS top-M shortlist of the query and the support of the prediction around the
    previous estimate: the K-hop neighbourhoods of the previous posterior's five most probable
    vertices, where the predicted belief concentrates (a threshold on the predicted belief
    itself selects almost every vertex when the belief is flat). The adaptive lambda takes
    its quantiles over a fixed seeded sample of ``cfg.lambda_sample`` vertices (all of them on
    maps that small), not over the shortlist, whose distances are the smallest ones and would
    inflate lambda. Every other vertex gets one shared log-likelihood: ``shortlist_fill =
    'sample'`` (default) uses ``-lambda`` times the median sampled distance beyond the
    shortlist's worst (an estimate of a typical far vertex, which keeps the entropy, hence the
    fusion weight, close to the exact filter's); ``'floor'`` uses the shortlist's worst
    log-likelihood plus ``cfg.floor_log_likelihood`` (far vertices are all but excluded).
    """

    def __init__(self, transition: TransitionModel, map_descriptors: np.ndarray, cfg: LocalizeConfig) -> None:
        z = np.ascontiguousarray(map_descriptors, dtype=np.float32)
        if z.ndim != 2 or z.shape[0] != transition.n:
            raise ValueError(f"map_descriptors must be [N x D] with N = {transition.n}, got {z.shape}")
        if cfg.lambda_mode not in ("adaptive", "fixed"):
            raise UserError("localize.lambda_mode", f"'{cfg.lambda_mode}' is not one of: adaptive, fixed")
        if cfg.fusion not in ("piecewise", "entropy", "fixed"):
            raise UserError("localize.fusion", f"'{cfg.fusion}' is not one of: piecewise, entropy, fixed")
        if cfg.distance not in ("l2sq", "l2"):
            raise UserError("localize.distance", f"'{cfg.distance}' is not one of: l2sq, l2")
        if cfg.shortlist_fill not in ("sample", "floor"):
            raise UserError("localize.shortlist_fill", f"'{cfg.shortlist_fill}' is not one of: sample, floor")
        if not 0.0 <= cfg.fixed_w_p <= 1.0:
            raise UserError("localize.fixed_w_p", "must lie in [0, 1]")
        if not 0.0 <= cfg.jump < 1.0:
            raise UserError("localize.jump", f"must lie in [0, 1), got {cfg.jump}")
        if cfg.jump_spread not in ("likelihood", "uniform"):
            raise UserError("localize.jump_spread", f"'{cfg.jump_spread}' is not one of: likelihood, uniform")
        self.transition = transition
        self.cfg = cfg
        self.descriptors = z
        self.n, self.dim = z.shape
        self.sq_norms = np.einsum("ij,ij->i", z, z)
        self.use_shortlist = 0 < cfg.shortlist < self.n
        self.sparse = self.use_shortlist and 0 < cfg.belief_support < self.n
        self._index: faiss.Index | None = None
        self._sample: np.ndarray | None = None
        if self.use_shortlist:
            self._index = self._build_index()
            if self.n > cfg.lambda_sample:
                rng = np.random.default_rng(cfg.seed)
                self._sample = np.sort(rng.choice(self.n, size=cfg.lambda_sample, replace=False))
                self._sample_z = np.ascontiguousarray(z[self._sample])
                self._sample_sq = self.sq_norms[self._sample]
        self.reset()

    def _build_index(self) -> faiss.Index:
        """The shortlist index: exact flat search, or IVF (PCA to 64 dims first) / HNSW for large maps."""
        import faiss

        kind = self.cfg.shortlist_index
        if kind == "auto":
            kind = "ivf" if self.n >= IVF_FROM else "flat"
        if kind == "flat":
            index = faiss.IndexFlatL2(self.dim)
        elif kind == "ivf":
            nlist = int(min(4096, max(16, 2 ** round(math.log2(4 * math.sqrt(self.n))))))
            pca = f"PCA{IVF_PCA_DIM}," if self.dim > IVF_PCA_DIM else ""
            index = faiss.index_factory(self.dim, f"{pca}IVF{nlist},Flat")
            rng = np.random.default_rng(self.cfg.seed)
            take = min(self.n, 40 * nlist)
            train = self.descriptors[np.sort(rng.choice(self.n, size=take, replace=False))]
            index.train(train)
            faiss.extract_index_ivf(index).nprobe = IVF_PROBES
        elif kind == "hnsw":
            index = faiss.IndexHNSWFlat(self.dim, 32)
            index.hnsw.efConstruction = 64
            index.hnsw.efSearch = max(2 * self.cfg.shortlist, 64)
        else:
            raise UserError("localize.shortlist_index", f"'{kind}' is not one of: auto, flat, ivf, hnsw")
        index.add(self.descriptors)
        return index

    # -- state ------------------------------------------------------------------------------

    def reset(self, belief: np.ndarray | None = None) -> None:
        """Start from ``belief`` [N] (normalised here) or the uniform belief."""
        if belief is None:
            b = np.full(self.n, 1.0 / self.n)
        else:
            b = np.asarray(belief, dtype=np.float64).ravel()
            if b.size != self.n or np.any(b < 0) or not np.isfinite(b).all() or b.sum() <= 0:
                raise ValueError("belief must be a non-negative finite [N] vector with positive mass")
            b = b / b.sum()
        with np.errstate(divide="ignore"):
            self._log_b = np.log(b)
        self._b = b
        self._entropy = normalized_entropy(b, self._log_b)
        self._top5 = np.zeros(0, np.int64)
        if self.sparse:  # explicit vertices + uniform background (a given belief: its top S)
            s = self.cfg.belief_support
            keep = np.sort(np.argpartition(-b, s - 1)[:s]) if belief is not None else np.zeros(0, np.int64)
            self._rows, self._vals = keep, b[keep]
            rest = self.n - keep.size
            self._bg = max(1.0 - float(self._vals.sum()), 0.0) / rest if rest else 0.0
            return
        self._log_pred = np.empty(self.n)  # work buffers, reused by every update
        self._log_l = np.empty(self.n)

    @property
    def belief(self) -> np.ndarray:
        """Current posterior [N] (a view: copy to keep)."""
        return self._b

    # -- likelihood -------------------------------------------------------------------------

    def _lambda(self, d_for_quantiles: np.ndarray) -> float:
        if self.cfg.lambda_mode == "fixed":
            return float(self.cfg.lambda_fixed)
        return adaptive_lambda(d_for_quantiles, self.cfg.delta, self.cfg.lambda_fixed)

    def _support(self, bonus: Bonus | None = None) -> np.ndarray:
        """Vertices within K hops of the previous posterior's five most probable ones, plus the
        vertices of a verified-likelihood ``bonus`` (so the shortlist evaluates them exactly)."""
        t = self.transition.matrix
        parts = [t.indices[t.indptr[v] : t.indptr[v + 1]] for v in self._top5.tolist()]
        if bonus is not None:
            parts.append(np.asarray(bonus[0], dtype=self._top5.dtype))
        return np.concatenate(parts) if parts else self._top5

    def _query(self, descriptor: np.ndarray) -> np.ndarray:
        """A query as rows [S x D]: one descriptor [D], or one per scale of a query pyramid."""
        q = np.asarray(descriptor, dtype=np.float32)
        if q.shape[-1] != self.dim or q.ndim > 2:
            raise ValueError(f"query descriptor has shape {q.shape}, the map's descriptors {self.dim} dims")
        return np.ascontiguousarray(q.reshape(-1, self.dim))

    def log_likelihood(
        self, descriptor: np.ndarray, out: np.ndarray | None = None, bonus: Bonus | None = None
    ) -> tuple[np.ndarray, float]:
        """Log-likelihood [N] ``-lambda d_i`` of a query descriptor [D] (or [S x D], see
        :func:`distances_to`), plus ``bonus`` (vertices [M], log-likelihood bonus [M]: the
        verified likelihood, :mod:`pipeline.replay.verified`) at its vertices; and the lambda used."""
        q = self._query(descriptor)
        if out is None:
            out = np.empty(self.n)
        if not self.use_shortlist:
            d = distances_to(q, self.descriptors, self.sq_norms, self.cfg.distance)
            lam = self._lambda(d)
            np.multiply(d, -lam, out=out)
        else:
            cand, ll_cand, fill, lam = self._shortlist_terms(q, self._support(bonus))
            out.fill(fill)
            out[cand] = ll_cand
        if bonus is not None:
            out[bonus[0]] += bonus[1]
        return out, lam

    def _shortlist_terms(self, q: np.ndarray, support: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        """Shortlist likelihood: candidates [C] (may repeat), their log-likelihoods [C], fill, lambda."""
        assert self._index is not None
        _, ids = self._index.search(q, self.cfg.shortlist)
        short = np.unique(ids[ids >= 0]) if q.shape[0] > 1 else ids[0][ids[0] >= 0]
        cand = np.concatenate([short, support])  # duplicates are harmless
        ref_z, ref_sq = (self.descriptors, self.sq_norms) if self._sample is None else (self._sample_z, self._sample_sq)
        match = None
        if q.shape[0] > 1:  # a query pyramid: scales matched on the sample, then applied to the candidates
            ref_rows = _row_distances(q, ref_z, ref_sq, self.cfg.distance)
            match = _scale_match(ref_rows)
            d_sample = _matched_min(ref_rows, match)
        else:
            d_sample = distances_to(q, ref_z, ref_sq, self.cfg.distance)
        d_cand = distances_to(q, self.descriptors[cand], self.sq_norms[cand], self.cfg.distance, match)
        lam = self._lambda(d_sample)
        d_worst = float(d_cand[: short.size].max()) if short.size else float(d_cand.max())
        beyond = d_sample[d_sample > d_worst]
        if self.cfg.shortlist_fill == "sample" and beyond.size:
            fill = -lam * _quantiles(beyond, (0.5,))[0]
        else:
            fill = -lam * d_worst + self.cfg.floor_log_likelihood
        return cand, -lam * d_cand, fill, lam

    # -- update -----------------------------------------------------------------------------

    def _w_p(self, eta_prior: float, eta_pred: float) -> tuple[float, float]:
        if self.cfg.fusion == "entropy":  # main text: prior belief b_{t-1}
            return 1.0 - eta_prior, eta_prior
        if self.cfg.fusion == "piecewise":  # appendix: predicted belief bbar_t
            return piecewise_w_p(eta_pred), eta_pred
        return float(self.cfg.fixed_w_p), eta_pred

    def _jumped(self, pred: Any, share: Any = None) -> Any:
        """``(1 - eps) pred + eps share``: a prediction (array, or one background value) with the
        jump share, so every vertex stays reachable; ``share`` is the frame's normalised
        likelihood at the same vertices (``jump_spread = likelihood``; None = uniform ``1 / N``).
        Unchanged when ``cfg.jump = 0``."""
        eps = self.cfg.jump
        if eps <= 0.0:
            return pred
        return (1.0 - eps) * pred + eps * (1.0 / self.n if share is None else share)

    def _spread_by_likelihood(self) -> bool:
        return self.cfg.jump > 0.0 and self.cfg.jump_spread == "likelihood"

    def predicted_top(self, g: int) -> np.ndarray:
        """The ``g`` vertices the next update's prediction ``b_{t-1} T`` holds most mass on, most
        first (ties by index; the uniform jump share does not change the order). Dense belief only."""
        if self.sparse:
            raise UserError("localize.verify_guided", "needs the dense belief (belief_support = 0)")
        pred = self.transition.predict(self._b)
        g = min(int(g), self.n)
        part = np.argpartition(-pred, g - 1)[:g] if g < self.n else np.arange(self.n)
        return part[np.lexsort((part, -pred[part]))]

    def update(self, descriptor: np.ndarray, bonus: Bonus | None = None) -> StepResult:
        """One prediction-correction cycle for a query descriptor [D] (and the frame's verified
        likelihood bonus, see :meth:`log_likelihood`); returns the new state."""
        if self.sparse:
            return self._update_sparse(descriptor, bonus)
        log_l, _ = self.log_likelihood(descriptor, out=self._log_l, bonus=bonus)
        share = None
        if self._spread_by_likelihood():
            share = np.exp(log_l - log_l.max())
            share /= share.sum()
        pred = self._jumped(self.transition.predict(self._b), share)
        log_pred = self._log_pred
        with np.errstate(divide="ignore"):
            np.log(pred, out=log_pred)  # -inf where unreachable
        eta_pred = normalized_entropy(pred, log_pred) if self.cfg.fusion != "entropy" else 0.0
        w_p, eta = self._w_p(self._entropy, eta_pred)
        w_o = 1.0 - w_p
        # b ∝ bbar^w_p L^w_o in log space; a zero weight drops its term (0 * -inf would be nan)
        post = log_l  # reuse the likelihood buffer for the log posterior
        if w_p <= 0.0:
            post *= w_o
        elif w_o <= 0.0:
            np.multiply(log_pred, w_p, out=post)
        else:
            post *= w_o
            post += np.multiply(log_pred, w_p, out=log_pred)
        post -= post.max()
        b = np.exp(post)
        total = float(b.sum())
        b /= total
        post -= math.log(total)
        self._b = b
        self._log_b, self._log_l = post, self._log_b  # the two work buffers swap roles
        if self.cfg.fusion == "entropy":
            self._entropy = normalized_entropy(b, post)
        est = int(np.argmax(b))
        self._top5 = _top(b)
        return StepResult(est, float(b[est]), float(eta), float(w_p), self._top5, b)

    # -- sparse belief (large maps) ----------------------------------------------------------

    def _ball(self, rows: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``T[rows].T @ weights`` as (sorted support [G], values [G]), without any [N] vector."""
        t = self.transition.matrix
        starts = t.indptr[rows]
        lens = t.indptr[rows + 1] - starts
        total = int(lens.sum())
        offs = np.repeat(starts - np.cumsum(lens) + lens, lens) + np.arange(total)
        cols = t.indices[offs]
        vals = t.data[offs] * np.repeat(weights, lens)
        support, inv = np.unique(cols, return_inverse=True)
        return support, np.bincount(inv, weights=vals, minlength=support.size)

    def _update_sparse(self, descriptor: np.ndarray, bonus: Bonus | None = None) -> StepResult:
        """Update with the belief kept as S explicit vertices plus one uniform background value.

        The prediction of the background is approximated as staying uniform (exact when T is
        doubly stochastic, e.g. on regular graphs); vertices dropped from the S explicit ones
        merge into the background. Cost per update depends on S, K and M, not on N.
        """
        q = self._query(descriptor)
        n, rows, vals, bg = self.n, self._rows, self._vals, self._bg
        # prediction: bbar = bg + T.T (f - bg) on the K-hop ball of the explicit vertices
        if rows.size:
            ball, excess = self._ball(rows, vals - bg)
        else:
            ball, excess = rows, vals
        cand, ll_cand, fill, _ = self._shortlist_terms(q, self._support(bonus))
        g = np.union1d(ball, cand)
        pred = np.full(g.size, bg)
        pred[np.searchsorted(g, ball)] += excess
        n_bg = n - g.size
        ll = np.full(g.size, fill)
        ll[np.searchsorted(g, cand)] = ll_cand
        if bonus is not None:
            ll[np.searchsorted(g, bonus[0])] += bonus[1]
        share = share_bg = None
        if self._spread_by_likelihood():  # the normalised likelihood: explicit vertices + background
            top_l = max(float(ll.max()), fill if n_bg else -math.inf)
            share = np.exp(ll - top_l)
            share_bg = math.exp(fill - top_l) if n_bg else 0.0
            z_l = float(share.sum()) + n_bg * share_bg
            share /= z_l
            share_bg /= z_l
        pred, bg = self._jumped(pred, share), self._jumped(bg, share_bg)  # explicit vertices, background
        np.maximum(pred, 1e-300, out=pred)
        log_pred = np.log(pred)
        log_bg = math.log(bg) if bg > 0 else -math.inf
        bg_plogp = n_bg * bg * log_bg if bg > 0 else 0.0
        eta_pred = 0.0
        if n > 1 and self.cfg.fusion != "entropy":
            eta_pred = min(max(-(float(np.dot(pred, log_pred)) + bg_plogp) / math.log(n), 0.0), 1.0)
        w_p, eta = self._w_p(self._entropy, eta_pred)
        w_o = 1.0 - w_p
        post = w_o * ll + (w_p * log_pred if w_p > 0 else 0.0)
        post_bg = w_o * fill + (w_p * log_bg if w_p > 0 else 0.0)
        top = max(float(post.max()), post_bg if n_bg else -math.inf)
        e = np.exp(post - top)
        e_bg = math.exp(post_bg - top) if n_bg and math.isfinite(post_bg) else 0.0
        z = float(e.sum()) + n_bg * e_bg
        e /= z
        e_bg /= z
        # keep the S most probable vertices explicit; the rest becomes the new background
        s = min(self.cfg.belief_support, g.size)
        keep = np.argpartition(-e, s - 1)[:s] if s < g.size else np.arange(g.size)
        keep.sort()
        self._rows, self._vals = g[keep], e[keep]
        rest = n - keep.size
        self._bg = max(1.0 - float(self._vals.sum()), 0.0) / rest if rest else 0.0
        if self.cfg.fusion == "entropy" and n > 1:
            v = self._vals[self._vals > 0]
            h = -float(np.dot(v, np.log(v)))
            if self._bg > 0:
                h -= rest * self._bg * math.log(self._bg)
            self._entropy = min(max(h / math.log(n), 0.0), 1.0)
        order = _top(e)
        self._top5 = g[order]
        est = int(self._top5[0])
        belief = np.full(n, self._bg)
        belief[self._rows] = self._vals
        self._b = belief
        return StepResult(est, float(e[order[0]]), float(eta), float(w_p), self._top5, belief)


# --------------------------------------------------------------------------------------------
# Map + ground truth loading
# --------------------------------------------------------------------------------------------


@dataclass
class MapData:
    """A run's map as the replay sees it.

    vertex_ids: [N] image_id of each vertex (descriptor rows, sorted); descriptors: [N x D]
    float32; edge_i, edge_j: [E] vertex indices (not image ids), edge_weight: [E];
    vertex_node: [N] GT node of each vertex (-1 unknown); gt_adjacency: node -> set of
    GT-adjacent nodes (empty without GT); dataset: the dataset the GT came from (or None).
    """

    run: RunLayout
    vertex_ids: np.ndarray
    descriptors: np.ndarray
    edge_i: np.ndarray
    edge_j: np.ndarray
    edge_weight: np.ndarray
    vertex_node: np.ndarray
    gt_adjacency: dict[int, set[int]]
    dataset: DatasetLayout | None
    edges_fp: str
    descriptors_fp: str

    @property
    def n(self) -> int:
        return int(self.vertex_ids.size)

    def index_of(self, image_ids: np.ndarray) -> np.ndarray:
        """Vertex index of each image_id (-1 when not a vertex)."""
        ids = np.asarray(image_ids)
        pos = np.searchsorted(self.vertex_ids, ids)
        pos = np.clip(pos, 0, max(self.n - 1, 0))
        ok = self.vertex_ids[pos] == ids if self.n else np.zeros(ids.shape, bool)
        return np.where(ok, pos, -1)

    def transition(self, hops: int) -> TransitionModel:
        """The K-hop transition of this map, cached under RUN/cache/."""
        key = fingerprint(self.edges_fp, self.descriptors_fp)
        return TransitionModel.cached(self.run.root / "cache", key, self.n, self.edge_i, self.edge_j, hops)


def _dataset_for(run: RunLayout, stream_dir: Path | None) -> DatasetLayout | None:
    root: Path | None = None
    if run.run_json.is_file():
        try:
            root = run.dataset_root()
        except (UserError, KeyError):
            root = None
    if root is None and stream_dir is not None:
        cand = Path(stream_dir).resolve().parent.parent
        if (cand / "images.parquet").is_file():
            root = cand
    if root is None or not (root / "images.parquet").is_file():
        return None
    return DatasetLayout(root)


def load_map(run: RunLayout, stream_dir: Path | None = None) -> MapData:
    """Read a run's vertices, descriptors, edges and (when known) the GT node of each vertex.

    GT comes from the dataset the run was built from (``run.json`` ``dataset_root``), else from
    the dataset holding ``stream_dir`` (``DATASET/streams/<name>``); RUN/images.parquet ``path``
    is joined to DATASET/images.parquet ``file``.
    """
    for p in (run.edges, run.descriptors):
        if not p.is_file():
            raise UserError(run.root, f"not a map run: {p.name} is missing (run `build` first)")
    dt = read_table(run.descriptors, "descriptors")
    vertex_ids = dt.column("image_id").to_numpy().astype(np.int64)
    desc = dt.column("descriptor").combine_chunks().flatten().to_numpy(zero_copy_only=False)
    if vertex_ids.size == 0:
        raise UserError(run.descriptors, "the map has no vertices")
    desc = np.ascontiguousarray(desc.reshape(vertex_ids.size, -1), dtype=np.float32)
    order = np.argsort(vertex_ids, kind="stable")
    vertex_ids, desc = vertex_ids[order], desc[order]
    et = read_table(run.edges, "edges")
    ei = et.column("i").to_numpy().astype(np.int64)
    ej = et.column("j").to_numpy().astype(np.int64)
    ew = et.column("weight").to_numpy().astype(np.float64)
    md = MapData(
        run=run,
        vertex_ids=vertex_ids,
        descriptors=desc,
        edge_i=ei,
        edge_j=ej,
        edge_weight=ew,
        vertex_node=np.full(vertex_ids.size, -1, dtype=np.int64),
        gt_adjacency={},
        dataset=None,
        edges_fp=file_fingerprint(run.edges),
        descriptors_fp=file_fingerprint(run.descriptors),
    )
    pi, pj = md.index_of(ei), md.index_of(ej)
    ok = (pi >= 0) & (pj >= 0)
    if not ok.all():
        log.warning("%d edges reference images without a descriptor; dropped", int((~ok).sum()))
    md.edge_i, md.edge_j, md.edge_weight = pi[ok], pj[ok], ew[ok]
    ds = _dataset_for(run, stream_dir)
    if ds is not None and run.images.is_file():
        md.dataset = ds
        _attach_gt(md, ds)
    return md


def _attach_gt(md: MapData, ds: DatasetLayout) -> None:
    imgs = read_table(md.run.images, "images", columns=["image_id", "path"]).to_pydict()
    dimg = read_table(ds.images, "dataset_images", columns=["file", "node_id"]).to_pydict()
    node_of_file = {f: n for f, n in zip(dimg["file"], dimg["node_id"]) if n is not None}
    node_of_image = {i: node_of_file.get(p, -1) for i, p in zip(imgs["image_id"], imgs["path"])}
    vn = np.array([node_of_image.get(int(v), -1) for v in md.vertex_ids], dtype=np.int64)
    md.vertex_node = vn
    if (vn < 0).all():
        log.warning("no map image matched %s by path: no node-level ground truth", ds.images)
    if ds.gt_edges.is_file():
        ge = read_table(ds.gt_edges, "gt_edges", columns=["node_a", "node_b"]).to_pydict()
        adj: dict[int, set[int]] = {}
        for a, b in zip(ge["node_a"], ge["node_b"]):
            adj.setdefault(a, set()).add(b)
            adj.setdefault(b, set()).add(a)
        md.gt_adjacency = adj


# --------------------------------------------------------------------------------------------
# Query descriptors
# --------------------------------------------------------------------------------------------


def _read_rgb(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except (OSError, UnidentifiedImageError) as exc:
        raise UserError(path, f"not a readable image ({exc})") from None


def query_scales(levels: int) -> tuple[float, ...]:
    """The scales of a query pyramid of ``levels`` levels: 1, 2^-1/2, 1/2, ... (half octaves)."""
    if levels < 1:
        raise UserError("localize.query_pyramid", f"must be >= 1, got {levels}")
    return tuple(2.0 ** (-k / 2) for k in range(levels))


def _shrink(rgb: np.ndarray, scale: float) -> np.ndarray:
    """``rgb`` shrunk by ``scale`` (area filter); unchanged at scale 1."""
    if scale == 1.0:
        return rgb
    import cv2

    h, w = rgb.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def query_images(files: list[Path], condition: str, seed: int, scale: float = 1.0) -> Iterator[np.ndarray]:
    """The replay's query images, in order: each frame read, perturbed under ``condition`` (one
    seeded generator for the whole stream) and shrunk by ``scale``. The perturbation draws do not
    depend on ``scale``, so every scale of a pyramid sees the same perturbed frames."""
    apply = None
    if condition != "clean":
        from pipeline.perturb import apply_condition

        apply = apply_condition
    rng = np.random.default_rng(seed)
    for f in files:
        rgb = _read_rgb(f)
        if apply is not None:
            rgb = apply(rgb, condition, rng)
        yield _shrink(rgb, scale)


def frame_paths(stream_dir: Path, files: list[str]) -> list[Path]:
    """The image path of each frame of a stream (``images/<file>``); a missing one is a UserError."""
    paths = [Path(stream_dir) / "images" / f for f in files]
    for p in paths:
        if not p.is_file():
            raise UserError(p, "frame image listed in frames.parquet is missing")
    return paths


def _encode_frames(run: RunLayout, files: list[Path], condition: str, seed: int, scale: float = 1.0) -> np.ndarray:
    """Encode stream frames [F x D] with the map's encoder (the images of :func:`query_images`)."""
    from pipeline.descriptors import QueryEncoder

    encoder = QueryEncoder(run)
    desc = f"encode {condition}" + ("" if scale == 1.0 else f" x{scale:.2f}")
    images = query_images(files, condition, seed, scale)
    out = [
        np.asarray(encoder.encode(im), dtype=np.float32)
        for im in progress(images, desc=desc, total=len(files), unit="frame")
    ]
    return np.stack(out)


def _read_descriptor_table(path: Path) -> tuple[np.ndarray, np.ndarray]:
    t = read_table(path, "descriptors")
    ids = t.column("image_id").to_numpy().astype(np.int64)
    flat = t.column("descriptor").combine_chunks().flatten().to_numpy(zero_copy_only=False)
    return ids, np.ascontiguousarray(flat.reshape(ids.size, -1) if ids.size else flat.reshape(0, 0), np.float32)


@contextlib.contextmanager
def _exclusive(lock_path: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock (``fcntl.flock``) on ``lock_path`` for the block (blocks)."""
    import fcntl

    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def query_descriptors(
    md: MapData, stream_dir: Path, n_frames: int, files: list[str], condition: str, seed: int, pyramid: int = 1
) -> np.ndarray:
    """Query descriptors of a stream under a condition: [F x D], or [F x S x D] for a query
    pyramid of S = ``pyramid`` > 1 scales (:func:`query_scales`), each cached on its own.

    A stream may ship ``descriptors.parquet`` (table 'descriptors', image_id = frame row), used
    as-is for the condition 'clean' (e.g. descriptors of an external VPR model that also made
    the map; no pyramid). Otherwise frames are perturbed, shrunk to the scale, encoded with the
    map's encoder and cached in ``RUN/localization/queries/<stream>-<condition>[-x<scale>].parquet``
    so baselines and ablations reuse them.
    """
    scales = query_scales(pyramid)
    if len(scales) > 1:
        return np.stack(
            [_query_descriptors_at(md, stream_dir, n_frames, files, condition, seed, s) for s in scales], axis=1
        )
    return _query_descriptors_at(md, stream_dir, n_frames, files, condition, seed, 1.0)


def _query_descriptors_at(
    md: MapData, stream_dir: Path, n_frames: int, files: list[str], condition: str, seed: int, scale: float
) -> np.ndarray:
    """Query descriptors [F x D] of a stream under a condition at one scale (see :func:`query_descriptors`)."""
    stream_dir = Path(stream_dir)
    shipped = stream_dir / "descriptors.parquet"
    if condition == "clean" and shipped.is_file():
        if scale != 1.0:
            raise UserError(shipped, "a stream that ships its descriptors has no query pyramid (query_pyramid = 1)")
        ids, q = _read_descriptor_table(shipped)
        if ids.size != n_frames or not np.array_equal(np.sort(ids), np.arange(n_frames)):
            raise UserError(shipped, f"holds {ids.size} rows, expected one per frame (0..{n_frames - 1})")
        q = q[np.argsort(ids)]
        source = shipped
    else:
        frames_fp = file_fingerprint(stream_dir / "frames.parquet")
        suffix = "" if scale == 1.0 else f"-x{scale:.3f}"
        cache = md.run.localization_dir / "queries" / f"{stream_dir.name}-{condition}{suffix}.parquet"
        # scale 1 keeps the hash the single-scale cache always had, so existing caches stay valid
        chash = config_hash("query-descriptors", condition, seed, *([] if scale == 1.0 else [round(scale, 6)]))
        vocab_fp = file_fingerprint(md.run.vocabulary) if md.run.vocabulary.is_file() else ""
        fp = fingerprint(frames_fp, md.descriptors_fp, vocab_fp)
        # Replays of one stream + condition (one per method, run in parallel by the workflow) share
        # the encoding: the first takes an exclusive lock and encodes, the others wait on the lock
        # and then read its cache instead of encoding the same frames again.
        with _exclusive(cache.with_suffix(".lock")):
            if is_fresh(cache, chash, fp):
                _, q = _read_descriptor_table(cache)
            else:
                paths = frame_paths(stream_dir, files)
                q = _encode_frames(md.run, paths, condition, seed, scale)
                write_table(
                    cache,
                    "descriptors",
                    {"image_id": np.arange(n_frames, dtype=np.int32), "descriptor": q},
                    vector_dim=q.shape[1],
                    config_hash=chash,
                    input_fingerprint=fp,
                    extra={"stream": str(stream_dir), "condition": condition, "scale": scale},
                )
        source = cache
    if q.ndim != 2 or q.shape[1] != md.descriptors.shape[1]:
        raise UserError(
            source, f"query descriptors have {q.shape[-1]} dims but the map's have {md.descriptors.shape[1]}"
        )
    return q


# --------------------------------------------------------------------------------------------
# Replay
# --------------------------------------------------------------------------------------------


def replay(
    localizer: Localizer,
    queries: np.ndarray,
    desc: str = "localize",
    bonus_fn: Callable[[int, Localizer], Bonus] | None = None,
) -> dict[str, np.ndarray]:
    """Run a localizer over query descriptors [F x D] from a fresh reset; ``bonus_fn(t, localizer)``:
    frame t's verified-likelihood bonus (candidates, log-likelihood bonus), asked just before its
    update (guided verification asks the filter's prediction where to look), or None.

    Returns arrays: estimate [F] (vertex index), map_prob [F], entropy [F], w_p [F],
    top5 [F x 5] (vertex indices, -1 padded), latency_ms [F] (per update).
    """
    localizer.reset()
    f = queries.shape[0]
    est = np.empty(f, np.int64)
    prob = np.empty(f)
    ent = np.empty(f)
    wp = np.empty(f)
    top5 = np.full((f, 5), -1, np.int64)
    lat = np.empty(f)
    for t in progress(range(f), desc=desc, total=f, unit="frame"):
        # before the clock: the update's latency leaves the matching out
        frame_bonus = None if bonus_fn is None else bonus_fn(t, localizer)
        t0 = time.perf_counter()
        r = localizer.update(queries[t]) if frame_bonus is None else localizer.update(queries[t], frame_bonus)  # type: ignore[call-arg]
        lat[t] = (time.perf_counter() - t0) * 1e3
        est[t], prob[t], ent[t], wp[t] = r.estimate, r.map_prob, r.entropy, r.w_p
        top5[t, : r.top5.size] = r.top5[:5]
    return {"estimate": est, "map_prob": prob, "entropy": ent, "w_p": wp, "top5": top5, "latency_ms": lat}


def output_path(run: RunLayout, stream_dir: Path, condition: str, method: str) -> Path:
    """RUN/localization/<stream>[-<condition>][-<method>].parquet (clean / bpl omitted)."""
    name = Path(stream_dir).name
    if condition != "clean":
        name += f"-{condition}"
    if method != "bpl":
        name += f"-{method}"
    return run.localization_dir / f"{name}.parquet"


def _read_stream(stream_dir: Path) -> dict[str, Any]:
    frames = stream_dir / "frames.parquet"
    if not frames.is_file():
        raise UserError(frames, "stream has no frames.parquet")
    data = read_table(frames, "frames").to_pydict()
    if not data["t"]:
        raise UserError(frames, "stream has no frames")
    return data


def _valid_sets(stream_dir: Path, n_frames: int) -> list[set[int]] | None:
    """Optional ``valid_nodes.json`` ({"valid": [[node, ...] per frame]}): every node that counts as correct."""
    p = stream_dir / "valid_nodes.json"
    if not p.is_file():
        return None
    valid = read_json(p).get("valid")
    if not isinstance(valid, list) or len(valid) != n_frames:
        raise UserError(p, f"'valid' must list one set of nodes per frame ({n_frames})")
    return [{int(v) for v in row} for row in valid]


@dataclass
class ReplayInputs:
    """Everything a replay of one stream needs (:func:`replay_inputs`)."""

    map: MapData
    stream: dict[str, Any]  # the stream's frames table, column -> list
    cfg: LocalizeConfig  # the method's configuration (``method_config``)
    queries: np.ndarray  # [F x D] query descriptors under the condition
    true_node: list[int | None]  # GT node of each frame (None: unknown)
    valid: list[set[int]] | None  # per frame, every node that counts as correct (valid_nodes.json)


def _map_and_stream(run: RunLayout, stream_dir: Path) -> tuple[MapData, dict[str, Any]]:
    """The map of ``run`` and the frames table of ``stream_dir`` (the stream first: its errors come first)."""
    data = _read_stream(stream_dir)
    return load_map(run, stream_dir), data


def replay_inputs(
    cfg: LocalizeConfig,
    run: RunLayout,
    stream_dir: Path,
    condition: str = "clean",
    method: str = "bpl",
    *,
    loaded: tuple[MapData, dict[str, Any]] | None = None,
) -> ReplayInputs:
    """Read the map, the stream and its truth, and encode the stream's queries under ``condition``.

    ``loaded``: the map (:func:`load_map`) and the stream's frames table, already read for this
    run and stream (:func:`main_methods` reads them once for all its methods).
    """
    from pipeline.replay.baselines import method_config

    stream_dir = Path(stream_dir)
    md, data = loaded if loaded is not None else _map_and_stream(run, stream_dir)
    mcfg = method_config(method, cfg)  # validates the method name
    n_frames = len(data["t"])
    queries = query_descriptors(md, stream_dir, n_frames, data["file"], condition, mcfg.seed, mcfg.query_pyramid)
    true_node = [None if v is None else int(v) for v in data["node_id"]]
    return ReplayInputs(md, data, mcfg, queries, true_node, _valid_sets(stream_dir, n_frames))


def cache_fill_order(methods: list[str], cfg: LocalizeConfig) -> list[str]:
    """The order in which the replays of one stream + condition fill the run's caches: as given,
    except that guided-verification methods go first (stable). They verify the nearest candidates
    with the features they extract anyway and write the counts the other verified methods read.
    :func:`main_methods` and the workflow's job waits (workflows/common.smk) both follow it.
    Raises on an unknown method name."""
    from pipeline.replay.baselines import method_config

    guided = {m: method_config(m, cfg).verify_guided > 0 for m in methods}
    return sorted(methods, key=lambda m: not guided[m])


def main_methods(
    cfg: LocalizeConfig,
    run: RunLayout,
    stream_dir: Path,
    condition: str,
    methods: list[str],
    out_pattern: str | None = None,
) -> list[Path]:
    """Replay one stream under one condition with several methods, in one process (:func:`main`
    for each, in order, except that guided-verification methods go first); returns the outputs
    in the order of ``methods``.

    ``out_pattern`` names each output with ``{method}`` in it (for example
    ``RUN/localization/stream00__clean__{method}.parquet``); without it every method goes to its
    :func:`output_path`. Every method name is checked before the first replay, so a typo does
    not stop the list half-way; each finished output stays (and is skipped when fresh on a rerun).
    The query descriptors of each pyramid scale are encoded once, by the first method that needs
    them, and read from the run's cache by the others.
    """
    if not methods:
        raise UserError("--method", "no method given")
    if len(set(methods)) != len(methods):
        raise UserError("--method", f"a method is listed twice: {','.join(methods)}")
    if out_pattern is not None and len(methods) > 1 and "{method}" not in out_pattern:
        raise UserError("--output", "several methods need '{method}' in the output name")
    order = cache_fill_order(methods, cfg)  # raises on an unknown name, before any reading
    loaded = _map_and_stream(run, Path(stream_dir))  # read once, shared by every method
    outs: dict[str, Path] = {}
    for m in order:
        out = None if out_pattern is None else Path(out_pattern.replace("{method}", m))
        outs[m] = main(cfg, run, stream_dir, condition, m, out, loaded=loaded)
    return [outs[m] for m in methods]


def main(
    cfg: LocalizeConfig,
    run: RunLayout,
    stream_dir: Path,
    condition: str = "clean",
    method: str = "bpl",
    out: Path | None = None,
    *,
    loaded: tuple[MapData, dict[str, Any]] | None = None,
) -> Path:
    """Replay ``stream_dir`` against the map of ``run`` and write the localization table.

    Writes ``out`` (default :func:`output_path`) with table 'localization' and a JSON summary
    next to it (same name, ``.json``): accuracy, within-1-hop accuracy on the GT graph, accuracy
    on difficult frames, frames to re-converge after kidnaps (``kidnap.json`` in the stream),
    mean update latency. Skips when the output is fresh. ``loaded``: as in :func:`replay_inputs`.
    """
    from pipeline.replay import metrics
    from pipeline.replay.baselines import make_localizer

    start = time.perf_counter()
    stream_dir = Path(stream_dir)
    inp = replay_inputs(cfg, run, stream_dir, condition, method, loaded=loaded)
    md, data, mcfg, queries, true_node = inp.map, inp.stream, inp.cfg, inp.queries, inp.true_node
    out = Path(out) if out is not None else output_path(run, stream_dir, condition, method)
    n_frames = len(data["t"])
    chash = config_hash(mcfg, method, condition)
    fp = fingerprint(md.edges_fp, md.descriptors_fp, file_fingerprint(stream_dir / "frames.parquet"), len(queries))
    summary_path = out.with_suffix(".json")
    if is_fresh(out, chash, fp) and summary_path.is_file():
        log.info("%s is fresh; skipping", out)
        return out

    localizer = make_localizer(method, mcfg, md)
    bonus_fn, verify_s, guided = None, None, None
    if mcfg.verify_top > 0:
        from pipeline.replay.verified import GuidedVerification, nearest_candidates, verified_bonus

        cand = nearest_candidates(queries, md, mcfg.verify_top, mcfg.distance)
        if mcfg.verify_guided > 0:  # verifies the nearest itself when uncached, sharing each frame's features
            guided = GuidedVerification(md, stream_dir, data["file"], condition, mcfg, cand)
            bonus_fn = guided.bonus
        else:
            gain, verify_s = verified_bonus(md, stream_dir, data["file"], condition, mcfg, cand)

            def bonus_fn(t: int, _localizer: Localizer) -> Bonus:
                return cand[t], gain[t]

    try:
        res = replay(localizer, queries, desc=f"{method} {stream_dir.name}", bonus_fn=bonus_fn)
    finally:
        if guided is not None:
            guided.save()  # what was verified is kept even when the replay stops
            verify_s = guided.base_seconds
    est_node = md.vertex_node[res["estimate"]]
    has_gt = (md.vertex_node >= 0).any() and any(v is not None for v in true_node)
    correct = metrics.correct_frames(est_node, true_node, inp.valid) if has_gt else [None] * n_frames
    top5_ids = [[int(md.vertex_ids[v]) for v in row if v >= 0] for row in res["top5"]]
    write_table(
        out,
        "localization",
        {
            "t": np.asarray(data["t"], dtype=np.float64),
            "frame": np.arange(n_frames, dtype=np.int32),
            "estimate": md.vertex_ids[res["estimate"]].astype(np.int32),
            "estimate_node": [int(v) if v >= 0 else None for v in est_node],
            "map_prob": res["map_prob"],
            "entropy": res["entropy"],
            "w_p": res["w_p"],
            "top5": top5_ids,
            "true_node": true_node,
            "correct": correct,
        },
        config_hash=chash,
        input_fingerprint=fp,
        extra={"method": method, "condition": condition, "stream": stream_dir.name},
    )
    kidnaps: list[int] = []
    kp = stream_dir / "kidnap.json"
    if kp.is_file():
        kidnaps = [int(k) for k in read_json(kp).get("kidnap_frames", [])]
    summary: dict[str, Any] = {
        "stream": stream_dir.name,
        "condition": condition,
        "method": method,
        "frames": n_frames,
        "vertices": md.n,
        "edges": int(md.edge_i.size),
        "mean_update_ms": float(res["latency_ms"].mean()),
        "p95_update_ms": float(np.percentile(res["latency_ms"], 95)),
        "verify_s_per_frame": verify_s,  # the verified likelihood's matching (once per stream + condition), s
        "verify_guided_per_frame": None
        if guided is None
        else guided.added / max(n_frames, 1),  # candidates added, count
        "verify_guided_s_per_frame": None if guided is None else guided.seconds / max(n_frames, 1),  # their matching, s
        "config": to_dict(mcfg),
    }
    if has_gt:
        difficult = [bool(x) for x in data.get("difficult", [None] * n_frames)]
        summary.update(
            metrics.summarize(
                est_node, true_node, correct, valid=inp.valid, gt_adjacency=md.gt_adjacency, difficult=difficult
            )
        )
        summary["reconverge_frames"] = [metrics.reconverge_frames(correct, k) for k in kidnaps]
    summary["wall_s"] = time.perf_counter() - start
    write_json(summary_path, summary, config_hash=chash, input_fingerprint=fp)
    acc = summary.get("accuracy")
    log.info(
        "%s %s/%s: %d frames, accuracy %s, %.2f ms/update",
        stream_dir.name,
        condition,
        method,
        n_frames,
        "n/a" if acc is None else f"{acc:.3f}",
        summary["mean_update_ms"],
    )
    return out
