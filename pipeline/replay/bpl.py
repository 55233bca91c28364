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

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from pipeline.config import LocalizeConfig
from pipeline.errors import UserError
from pipeline.replay.likelihood import (
    adaptive_lambda,
    distances_to,
    match_scales,
    matched_min,
    quantiles,
    row_distances,
)
from pipeline.replay.transition import TransitionModel

if TYPE_CHECKING:
    import faiss

__all__ = ["BPLFilter", "Bonus", "Localizer", "StepResult", "normalized_entropy", "piecewise_w_p", "top_k"]

log = logging.getLogger(__name__)


IVF_FROM = 5000  # 'auto' shortlist index: exact flat search below this many vertices, IVF above
IVF_PCA_DIM = 64  # the IVF shortlist searches PCA-reduced descriptors (exact distances follow)
IVF_PROBES = 16  # inverted lists visited per query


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


def top_k(values: np.ndarray, k: int = 5) -> np.ndarray:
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
            ref_rows = row_distances(q, ref_z, ref_sq, self.cfg.distance)
            match = match_scales(ref_rows)
            d_sample = matched_min(ref_rows, match)
        else:
            d_sample = distances_to(q, ref_z, ref_sq, self.cfg.distance)
        d_cand = distances_to(q, self.descriptors[cand], self.sq_norms[cand], self.cfg.distance, match)
        lam = self._lambda(d_sample)
        d_worst = float(d_cand[: short.size].max()) if short.size else float(d_cand.max())
        beyond = d_sample[d_sample > d_worst]
        if self.cfg.shortlist_fill == "sample" and beyond.size:
            fill = -lam * quantiles(beyond, (0.5,))[0]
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
        self._top5 = top_k(b)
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
        order = top_k(e)
        self._top5 = g[order]
        est = int(self._top5[0])
        belief = np.full(n, self._bg)
        belief[self._rows] = self._vals
        self._b = belief
        return StepResult(est, float(e[order[0]]), float(eta), float(w_p), self._top5, belief)
