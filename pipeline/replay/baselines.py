"""Localization baselines and BPL ablations, all on the same query and map descriptors.

Selectable by name (``pipeline localize --method NAME``):

==================  ===========================================================================
name                what
==================  ===========================================================================
``bpl``             BPL with the given :class:`LocalizeConfig` (defaults: appendix variant)
``bpl-k0..bpl-k9``  BPL with K = 0..9 hops (ablation of the propagation depth)
``bpl-fixed``       BPL without adaptive fusion: ``w_p = fixed_w_p`` (ablation)
``bpl-entropy``     BPL with the main text's fusion ``w_p = 1 - H_n(b_{t-1})``
``bpl-lambda-fixed`` BPL with the fixed lambda (``lambda_fixed``, the default)
``bpl-lambda-adaptive`` BPL with the appendix's adaptive lambda ``ln(delta) / (q97.5 - q2.5)``
``bpl-main``        the main text's variant: entropy fusion, fixed lambda = 5, squared L2
``bpl-nojump``      BPL without the jump share (``jump = 0``: the paper's filter as written)
``bpl-jump-lik``    BPL with the jump share spread by the frame's likelihood (``jump_spread =
                    likelihood``, sensor resetting) instead of uniformly
``bpl-verify``      BPL with the verified likelihood (our addition): the frame's 10 nearest map
                    vertices re-scored by geometric verification of local features at three
                    query scales (``verify_top``, :mod:`pipeline.replay.verified`)
``bpl-verify-guided`` ``bpl-verify`` whose candidates also include the 5 vertices the filter's
                    prediction ranks highest that the descriptor's 10 nearest miss
                    (``verify_guided``): the filter tells the verification where to look
``vpr``             single-frame VPR: the nearest map descriptor (the MegaLoc row of the paper)
``vpr-verify``      single-frame VPR re-ranked by the same verification (hloc-style two stages)
``seq``/``seq-wN``  graph sequence matching (SeqSLAM family) over a window of N frames (default 5)
``seq-avg[-wN]``    JIST-style: the mean of the last N query descriptors (default 3) vs the map
``placenav``        PlaceNav-style discrete Bayes filter with a 1-hop transition
``<name>-pyrN``     any of the above with a query pyramid of N scales (``query_pyramid = N``):
                    each frame is encoded at 1, 2^-1/2, 1/2, ... of its size and a vertex is as
                    far as the nearest of those descriptors (robustness to zoom / a nearer view)
==================  ===========================================================================

The map is **unordered**, so "sequences" of map images do not exist: ``seq`` defines them with
the graph. The score of vertex ``v`` at frame ``t`` is the smallest mean descriptor distance
along any graph walk that ends at ``v`` and moves at most one edge per frame over the last W
frames (a min-sum dynamic programme, SeqSLAM's trajectory search with the graph in place of
the constant-velocity line). ``seq-avg`` is the cheaper descriptor-window variant: the mean of
the last W query descriptors is matched against the single map descriptors (averaging map
descriptors over graph neighbourhoods as well was tried and matched worse: a neighbourhood is
symmetric, a trajectory window is not). ``placenav`` multiplies prediction and likelihood (``w_p = w_o = 1``,
the textbook Bayes filter PlaceNav runs along its 1D route) with the transition restricted to
one hop; a tiny uniform floor (1e-12 of the mass) keeps far vertices reachable after a jump.

Baselines report a pseudo-probability (softmax of ``-lambda_fixed * score``) in ``map_prob`` and
its normalised entropy, with ``w_p = 0``, so the output table has the same shape for every method.
"""

from __future__ import annotations

import dataclasses
import re
from collections import deque
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from pipeline.config import LocalizeConfig
from pipeline.errors import UserError
from pipeline.replay.bpl import Bonus, BPLFilter, Localizer, StepResult, normalized_entropy, top_k
from pipeline.replay.likelihood import distances_to
from pipeline.replay.transition import TransitionModel, adjacency_matrix

if TYPE_CHECKING:
    from pipeline.replay.mapdata import MapData

__all__ = [
    "DISTINCT_METHODS",
    "METHODS",
    "GraphSeqLocalizer",
    "PlaceNavFilter",
    "VPRLocalizer",
    "WindowAverageLocalizer",
    "make_localizer",
    "method_config",
    "split_hops",
    "split_pyramid",
]

METHODS = (
    "bpl",
    "bpl-k0",
    "bpl-k1",
    "bpl-k2",
    "bpl-k3",
    "bpl-k4",
    "bpl-fixed",
    "bpl-entropy",
    "bpl-lambda-fixed",
    "bpl-lambda-adaptive",
    "bpl-main",
    "bpl-nojump",
    "bpl-jump-lik",
    "bpl-verify",
    "bpl-verify-guided",
    "vpr",
    "vpr-verify",
    "seq",
    "seq-avg",
    "placenav",
)
# METHODS without the names that only restate the defaults (bpl-k3 = bpl-lambda-fixed = bpl).
DISTINCT_METHODS = tuple(m for m in METHODS if m not in ("bpl-k3", "bpl-lambda-fixed"))
DEFAULT_WINDOW = 5
VERIFY_TOP = 10  # candidates re-scored by the -verify methods when the config sets no verify_top
VERIFY_GUIDED = 5  # prediction candidates added by bpl-verify-guided when the config sets no verify_guided
_PYRAMID = re.compile(r"(?P<base>.+)-pyr(?P<levels>\d)")
_HOPS = re.compile(r"(?P<base>bpl(?:-[a-z-]+?)?)-k(?P<hops>\d)")


def split_pyramid(method: str) -> tuple[str, int]:
    """``(base method, query_pyramid)`` of a method name: ``bpl-k2-pyr3`` -> ``("bpl-k2", 3)``,
    a name without the ``-pyrS`` suffix -> ``(method, 1)``."""
    m = _PYRAMID.fullmatch(method)
    return (m["base"], int(m["levels"])) if m else (method, 1)


def split_hops(method: str) -> tuple[str, int] | None:
    """``(base BPL method, K)`` of a name with the ``-kN`` suffix: ``bpl-verify-k1`` ->
    ``("bpl-verify", 1)``, ``bpl-k2`` -> ``("bpl", 2)``; None for any other name."""
    m = _HOPS.fullmatch(method)
    return (m["base"], int(m["hops"])) if m else None


def method_config(method: str, cfg: LocalizeConfig) -> LocalizeConfig:
    """The effective config of a method (BPL ablations override fields of ``cfg``)."""
    rep = dataclasses.replace
    base, levels = split_pyramid(method)
    if base != method:
        return rep(method_config(base, cfg), query_pyramid=levels)
    if method in ("bpl", "vpr", "placenav") or re.fullmatch(r"seq(-avg)?(-w\d+)?", method):
        return cfg
    hops = split_hops(method)
    if hops is not None:  # any BPL method with K hops: bpl-k1, bpl-verify-k1, ...
        return rep(method_config(hops[0], cfg), hops=hops[1])
    if method == "bpl-fixed":
        return rep(cfg, fusion="fixed")
    if method == "bpl-entropy":
        return rep(cfg, fusion="entropy")
    if method == "bpl-lambda-fixed":
        return rep(cfg, lambda_mode="fixed")
    if method == "bpl-lambda-adaptive":
        return rep(cfg, lambda_mode="adaptive")
    if method == "bpl-nojump":
        return rep(cfg, jump=0.0)
    if method == "bpl-jump-lik":
        return rep(cfg, jump_spread="likelihood")
    if method in ("bpl-verify", "vpr-verify"):
        return rep(cfg, verify_top=cfg.verify_top or VERIFY_TOP)
    if method == "bpl-verify-guided":
        return rep(cfg, verify_top=cfg.verify_top or VERIFY_TOP, verify_guided=cfg.verify_guided or VERIFY_GUIDED)
    if method == "bpl-main":
        return rep(cfg, fusion="entropy", lambda_mode="fixed", lambda_fixed=5.0, distance="l2sq")
    raise UserError(
        "--method",
        f"unknown method '{method}' (known: {', '.join(METHODS)}, seq-wN, seq-avg-wN, bpl-kN, <bpl name>-kN, <name>-pyrN)",
    )


def make_localizer(method: str, cfg: LocalizeConfig, md: MapData) -> Localizer:
    """A ready localizer for ``method`` on map ``md`` (``cfg`` from :func:`method_config`)."""
    method, _ = split_pyramid(method)  # the pyramid is in cfg.query_pyramid
    if cfg.verify_top > 0 and not (method.startswith("bpl") or method.startswith("vpr")):
        raise UserError("localize.verify_top", f"the verified likelihood applies to BPL and VPR only, not '{method}'")
    if cfg.verify_guided > 0 and not method.startswith("bpl"):
        raise UserError(
            "localize.verify_guided", f"guided verification needs the filter's prediction: BPL only, not '{method}'"
        )
    if cfg.verify_guided > 0 and cfg.verify_top <= 0:
        raise UserError("localize.verify_guided", "needs the verified likelihood on (verify_top > 0)")
    if cfg.verify_guided > 0 and cfg.belief_support > 0:
        raise UserError("localize.verify_guided", "needs the dense belief (belief_support = 0)")
    if method.startswith("bpl"):
        return BPLFilter(md.transition(cfg.hops), md.descriptors, cfg)
    if method in ("vpr", "vpr-verify"):
        return VPRLocalizer(md.descriptors, cfg)
    m = re.fullmatch(r"seq-avg(?:-w(\d+))?", method)
    if m:
        return WindowAverageLocalizer(md.descriptors, cfg, window=int(m.group(1)) if m.group(1) else 3)
    if method == "placenav":
        return PlaceNavFilter(TransitionModel.from_edges(md.n, md.edge_i, md.edge_j, hops=1), md.descriptors, cfg)
    m = re.fullmatch(r"seq(?:-w(\d+))?", method)
    if m:
        window = int(m.group(1)) if m.group(1) else DEFAULT_WINDOW
        return GraphSeqLocalizer(md.descriptors, md.n, md.edge_i, md.edge_j, cfg, window=window)
    raise UserError("--method", f"unknown method '{method}'")


def _pseudo_result(score: np.ndarray, lam: float) -> StepResult:
    """StepResult from a score [N] (lower = better) with a softmax pseudo-probability."""
    logit = -lam * (score - score.min())
    p = np.exp(logit)
    p /= p.sum()
    est = int(np.argmin(score))
    return StepResult(est, float(p[est]), normalized_entropy(p), 0.0, top_k(-score), p)


class VPRLocalizer:
    """Single-frame VPR: every frame is matched on its own against all map descriptors [N x D]."""

    def __init__(self, map_descriptors: np.ndarray, cfg: LocalizeConfig) -> None:
        self.z = np.ascontiguousarray(map_descriptors, dtype=np.float32)
        self.sq = np.einsum("ij,ij->i", self.z, self.z)
        self.cfg = cfg

    def reset(self, belief: np.ndarray | None = None) -> None:
        return None

    def update(self, descriptor: np.ndarray, bonus: Bonus | None = None) -> StepResult:
        """The nearest map descriptor; with a verified-likelihood ``bonus`` (vertices [M], log bonus
        [M]) the best of ``-lambda_fixed d + bonus`` (a re-ranking of the M nearest)."""
        d = distances_to(descriptor, self.z, self.sq, self.cfg.distance)
        if bonus is not None:
            d = d.astype(np.float64, copy=True)
            d[bonus[0]] -= bonus[1] / self.cfg.lambda_fixed
        return _pseudo_result(d, self.cfg.lambda_fixed)


def _closed_neighbourhood(n: int, i: np.ndarray, j: np.ndarray) -> sp.csr_matrix:
    a = adjacency_matrix(n, i, j) + sp.identity(n, format="csr")
    a = sp.csr_matrix(a)
    a.sort_indices()
    return a


class GraphSeqLocalizer:
    """SeqSLAM-style sequence matching on the graph over a window of W query frames.

    score_t(v) = min over walks (v_{t-W+1}, ..., v_t = v), each step staying or moving one edge,
    of the mean distance d_k(v_k); computed by W - 1 min-pooling passes over the closed 1-hop
    neighbourhoods (CSR ``reduceat``), O(W (N D + E)) per frame, no N x N matrix.
    """

    def __init__(
        self, map_descriptors: np.ndarray, n: int, i: np.ndarray, j: np.ndarray, cfg: LocalizeConfig, window: int = 5
    ) -> None:
        if window < 1:
            raise UserError("--method", "sequence window must be >= 1")
        self.z = np.ascontiguousarray(map_descriptors, dtype=np.float32)
        self.sq = np.einsum("ij,ij->i", self.z, self.z)
        self.nb = _closed_neighbourhood(n, i, j)
        self.cfg = cfg
        self.window = window
        self._recent: deque[np.ndarray] = deque(maxlen=window)

    def reset(self, belief: np.ndarray | None = None) -> None:
        self._recent.clear()

    def _minpool(self, c: np.ndarray) -> np.ndarray:
        return np.minimum.reduceat(c[self.nb.indices], self.nb.indptr[:-1])

    def update(self, descriptor: np.ndarray) -> StepResult:
        self._recent.append(distances_to(descriptor, self.z, self.sq, self.cfg.distance))
        frames = list(self._recent)
        cost = frames[0]
        for d in frames[1:]:
            cost = d + self._minpool(cost)
        return _pseudo_result(cost / len(frames), self.cfg.lambda_fixed)


class WindowAverageLocalizer:
    """JIST-style: the mean of the last W query descriptors vs the map descriptors [N x D]."""

    def __init__(self, map_descriptors: np.ndarray, cfg: LocalizeConfig, window: int = 3) -> None:
        if window < 1:
            raise UserError("--method", "sequence window must be >= 1")
        self.z = np.ascontiguousarray(map_descriptors, dtype=np.float32)
        self.sq = np.einsum("ij,ij->i", self.z, self.z)
        self.cfg = cfg
        self._recent: deque[np.ndarray] = deque(maxlen=window)

    def reset(self, belief: np.ndarray | None = None) -> None:
        self._recent.clear()

    def update(self, descriptor: np.ndarray) -> StepResult:
        self._recent.append(np.asarray(descriptor, dtype=np.float64))
        q = np.mean(self._recent, axis=0)  # [D], or [S x D] for a query pyramid
        q /= np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
        d = distances_to(q, self.z, self.sq, self.cfg.distance)
        return _pseudo_result(d, self.cfg.lambda_fixed)


class PlaceNavFilter:
    """Discrete Bayes filter ``b_t ∝ (b_{t-1} T1) * exp(-lambda_fixed d)`` with a 1-hop ``T1``."""

    FLOOR = 1e-12

    def __init__(self, transition: TransitionModel, map_descriptors: np.ndarray, cfg: LocalizeConfig) -> None:
        self.t = transition
        self.z = np.ascontiguousarray(map_descriptors, dtype=np.float32)
        self.sq = np.einsum("ij,ij->i", self.z, self.z)
        self.cfg = cfg
        self.n = self.z.shape[0]
        self.reset()

    def reset(self, belief: np.ndarray | None = None) -> None:
        self._b = np.full(self.n, 1.0 / self.n) if belief is None else np.asarray(belief, float) / np.sum(belief)

    def update(self, descriptor: np.ndarray) -> StepResult:
        pred = self.t.predict(self._b)
        pred = (1.0 - self.FLOOR) * pred + self.FLOOR / self.n
        d = distances_to(descriptor, self.z, self.sq, self.cfg.distance)
        log_post = np.log(pred) - self.cfg.lambda_fixed * d
        log_post -= log_post.max()
        b = np.exp(log_post)
        b /= b.sum()
        self._b = b
        est = int(np.argmax(b))
        h = normalized_entropy(b)
        return StepResult(est, float(b[est]), h, 1.0, top_k(b), b)
