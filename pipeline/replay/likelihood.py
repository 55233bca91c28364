"""BPL's observation model: descriptor distances from a query (or a query pyramid) to the map's
vertices, the quantiles behind the adaptive lambda, and the lambda itself (appendix)."""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

import numpy as np

from pipeline.errors import UserError

if TYPE_CHECKING:
    pass

__all__ = ["adaptive_lambda", "distances_to", "match_scales", "matched_min", "quantiles", "row_distances"]

log = logging.getLogger(__name__)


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
        rows = row_distances(q, descriptors, sq_norms, kind)
        return matched_min(rows, scale_match if scale_match is not None else match_scales(rows))
    q = q.ravel()
    d = sq_norms + float(q @ q) - 2.0 * (descriptors @ q)
    d = np.maximum(d.astype(np.float64), 0.0)
    if kind == "l2":
        return np.sqrt(d)
    if kind != "l2sq":
        raise UserError("localize.distance", f"'{kind}' is not one of: l2sq, l2")
    return d


def row_distances(q: np.ndarray, descriptors: np.ndarray, sq_norms: np.ndarray, kind: str) -> np.ndarray:
    """Distances [S x N] of each query row [S x D] to every descriptor."""
    return np.stack([distances_to(r, descriptors, sq_norms, kind) for r in q])


def match_scales(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-row gain and offset [S] mapping each row of distances [S x N] to row 0's median and
    2.5-97.5 % spread (identity for row 0, and for a row whose spread is zero)."""
    stats = np.array([quantiles(r, (0.025, 0.5, 0.975)) for r in rows])  # [S x 3]
    spread = stats[:, 2] - stats[:, 0]
    gain = np.where(spread > 1e-12, spread[0] / np.maximum(spread, 1e-12), 1.0)
    offset = stats[0, 1] - gain * stats[:, 1]
    return gain, offset


def matched_min(rows: np.ndarray, match: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Per vertex, the smallest of the rows of distances [S x N] after the (gain, offset) map."""
    gain, offset = match
    return (rows * gain[:, None] + offset[:, None]).min(axis=0)


def quantiles(d: np.ndarray, qs: tuple[float, ...]) -> list[float]:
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
    lo, hi = quantiles(d, (0.025, 0.975))
    spread = float(hi - lo)
    if not math.isfinite(spread) or spread <= 1e-12:
        return float(fallback)
    return float(math.log(delta) / spread)
