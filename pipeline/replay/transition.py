"""BPL's transition model: the K-hop diffusion ``T = rownorm(sum_{m=0..K} A^m)`` on the map's
sparse adjacency (never dense), cached per map under RUN/cache/."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

if TYPE_CHECKING:
    pass

__all__ = ["TransitionModel", "adjacency_matrix"]

log = logging.getLogger(__name__)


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
