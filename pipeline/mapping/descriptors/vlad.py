"""VLAD global descriptors aggregated from the stored local features, with a collection vocabulary.

No VPR-trained weights can be downloaded here, so the default global descriptor is built from the
local features the map already has (ALIKED/DISK/SIFT, all unit-norm 128-D), with a vocabulary of
K visual words fitted by k-means on the collection itself.

Aggregation (Jégou et al. 2010, with the normalisations of Arandjelović & Zisserman 2013):

1. every local descriptor ``x`` is L2-normalised and hard-assigned to its nearest centroid ``c_k``;
2. residuals are summed per word: ``v_k = sum_{x -> k} (x - c_k)``  ->  ``[K x D]``;
3. power normalisation: signed square root ``sign(v) * sqrt(|v|)`` element-wise, which damps the
   bursts of near-identical descriptors (repeated texture);
4. intra-normalisation: each ``v_k`` is L2-normalised on its own, so that no single word dominates
   (words with no descriptor stay zero);
5. the ``K*D`` vector is flattened and L2-normalised;
6. optional PCA-whitening to ``pca_dim`` dims (:mod:`pipeline.mapping.descriptors.whiten`: faiss
   ``PCAMatrix``, eigenvalue power -0.5, fitted on the collection's own VLAD vectors), then
   L2-normalised again.

An image with no keypoint gets the fixed unit vector ``1 / sqrt(D)`` in every dimension (logged by
the stage): it is far from no descriptor in particular and keeps every row unit-norm.

Vocabulary files: ``RUN/vocabulary.npy`` (float32 ``[K x D]``), ``RUN/vocabulary.json`` (sidecar
with the vocabulary key, the features hash and the settings it was fitted with) and, with PCA,
``RUN/vocabulary.whitening.parquet`` (table ``whitening``: ``matrix [D_out x D_in]`` row by row and
``bias [D_out]``; apply as ``matrix @ x + bias``). No pickles.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import UserError

from .whiten import Whitening, fit_whitening

__all__ = [
    "PCA",
    "Vocabulary",
    "assign",
    "empty_descriptor",
    "fit_pca",
    "fit_vocabulary",
    "l2_normalise",
    "sample_indices",
    "vlad",
]

log = logging.getLogger(__name__)

# PCA-whitening lives in whiten.py; the old names stay importable from here.
PCA = Whitening
fit_pca = fit_whitening


def l2_normalise(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Rows of ``x [N x D]`` (or a single ``[D]`` vector) scaled to unit L2 norm; zero rows stay zero."""
    x = np.asarray(x, dtype=np.float32)
    norms = np.linalg.norm(x, axis=-1, keepdims=True)
    return (x / np.maximum(norms, eps)).astype(np.float32)


def empty_descriptor(dim: int) -> np.ndarray:
    """The fixed unit vector ``[D]`` given to images without any local feature."""
    return np.full(dim, 1.0 / np.sqrt(dim), dtype=np.float32)


def assign(desc: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Index ``[M]`` of the nearest centroid (L2) of each row of ``desc [M x D]`` among ``centroids [K x D]``."""
    if len(desc) == 0:
        return np.zeros(0, dtype=np.int64)
    # squared L2 up to the per-row constant ||x||^2, which does not change the argmin
    scores = desc @ centroids.T * -2.0 + np.sum(centroids * centroids, axis=1)[None, :]
    return np.argmin(scores, axis=1)


def vlad(desc: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """VLAD vector ``[K*D]`` of local descriptors ``desc [M x D]`` for ``centroids [K x D]``.

    Steps 1-5 of the module docstring: L2-normalised inputs, hard assignment, residual sums,
    signed square root, intra-normalisation, final L2. With M = 0 it returns zeros (callers
    substitute :func:`empty_descriptor`).
    """
    centroids = np.asarray(centroids, dtype=np.float32)
    k, d = centroids.shape
    desc = np.asarray(desc, dtype=np.float32).reshape(-1, d)
    if len(desc) == 0:
        return np.zeros(k * d, dtype=np.float32)
    x = l2_normalise(desc)
    words = assign(x, centroids)
    # Residual sums per word with numpy's own (single-threaded, fixed-order) reduction, not a BLAS
    # product: BLAS sums in an order that depends on its thread count, and the descriptors must be
    # bit-identical whatever OMP_NUM_THREADS says (docs/mapping.md, "Determinism and threads").
    order = np.argsort(words, kind="stable")
    used, starts, counts = np.unique(words[order], return_index=True, return_counts=True)
    v = np.zeros((k, d), dtype=np.float32)
    v[used] = np.add.reduceat(x[order], starts, axis=0) - counts[:, None].astype(np.float32) * centroids[used]
    v = np.sign(v) * np.sqrt(np.abs(v))
    v = l2_normalise(v)  # intra-normalisation (row by row)
    return l2_normalise(v.reshape(-1))


def sample_indices(counts: list[int] | np.ndarray, max_points: int, seed: int) -> list[np.ndarray]:
    """Choose at most ``max_points`` local descriptors uniformly over the collection.

    ``counts[i]`` is the number of keypoints of the i-th image (image_id order). Returns, per image,
    the sorted row indices to take. All rows when the collection has at most ``max_points``.
    """
    counts = np.asarray(counts, dtype=np.int64)
    total = int(counts.sum())
    offsets = np.concatenate([[0], np.cumsum(counts)])
    if total <= max_points:
        return [np.arange(c, dtype=np.int64) for c in counts]
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(total, size=max_points, replace=False))
    bounds = np.searchsorted(chosen, offsets)
    return [chosen[bounds[i] : bounds[i + 1]] - offsets[i] for i in range(len(counts))]


def fit_vocabulary(points: np.ndarray, k: int, iterations: int, seed: int) -> np.ndarray:
    """k-means centroids ``[K x D] float32`` of ``points [P x D]`` (faiss, seeded, deterministic)."""
    import faiss

    from pipeline.mapping.features.extract import pin_faiss_threads

    x = np.ascontiguousarray(l2_normalise(points), dtype=np.float32)
    if len(x) < k:
        raise UserError(
            "descriptors.vocabulary_size",
            f"the collection has only {len(x)} local descriptors, fewer than the {k} VLAD clusters asked for; "
            "lower descriptors.vocabulary_size or add images",
        )
    pin_faiss_threads()
    km = faiss.Kmeans(x.shape[1], k, niter=iterations, seed=seed, verbose=False)
    km.cp.max_points_per_centroid = max(256, -(-len(x) // k))  # we sampled already: use every point
    km.cp.min_points_per_centroid = 1
    km.train(x)
    return np.ascontiguousarray(km.centroids, dtype=np.float32)


@dataclass
class Vocabulary:
    """VLAD vocabulary of a run: ``centroids [K x D]``, optional PCA, and the key it was fitted for."""

    centroids: np.ndarray
    key: str
    info: dict[str, Any]
    pca: Whitening | None = None

    @property
    def dim(self) -> int:
        """Dimension of the final descriptor."""
        return int(self.pca.matrix.shape[0]) if self.pca is not None else int(self.centroids.size)

    def raw(self, desc: np.ndarray) -> np.ndarray:
        """VLAD vector ``[K*D]`` before PCA (zeros when ``desc`` is empty)."""
        return vlad(desc, self.centroids)

    def finish(self, raw: np.ndarray, empty: np.ndarray | None = None) -> np.ndarray:
        """Apply PCA (if any) and L2 to raw VLAD rows ``[N x K*D]``; rows flagged ``empty`` get the fixed vector."""
        raw = np.atleast_2d(np.asarray(raw, dtype=np.float32))
        out = l2_normalise(self.pca.apply(raw)) if self.pca is not None else l2_normalise(raw)
        if empty is not None and np.any(empty):
            out[np.asarray(empty, bool)] = empty_descriptor(out.shape[1])
        return out

    def encode(self, desc: np.ndarray) -> np.ndarray:
        """Final descriptor ``[dim]`` of one image's local descriptors ``[M x D]``."""
        return self.finish(self.raw(desc)[None], np.array([len(desc) == 0]))[0]

    # -- files ------------------------------------------------------------------------------------
    @staticmethod
    def paths(npy: str | Path) -> tuple[Path, Path, Path]:
        """(centroids .npy, sidecar .json, whitening .parquet) next to each other."""
        npy = Path(npy)
        return npy, npy.with_suffix(".json"), npy.with_suffix(".whitening.parquet")

    def save(self, npy: str | Path) -> Path:
        """Write the centroids, the PCA (when fitted) and, last, the sidecar (atomic each)."""
        from pipeline.artifacts import atomic_path, write_json

        npy_path, sidecar, pca_path = self.paths(npy)
        with atomic_path(npy_path) as tmp:
            np.save(tmp, self.centroids.astype(np.float32))
        if self.pca is not None:
            self.pca.save(pca_path, self.key)
        else:
            pca_path.unlink(missing_ok=True)
        write_json(
            sidecar, {**self.info, "vocabulary_key": self.key, "pca": self.pca is not None}, config_hash=self.key
        )
        return npy_path

    @classmethod
    def load(cls, npy: str | Path, expected_key: str | None = None) -> Vocabulary | None:
        """Read a saved vocabulary; None when absent, incomplete or fitted for another key."""
        npy_path, sidecar, pca_path = cls.paths(npy)
        if not (npy_path.is_file() and sidecar.is_file()):
            return None
        try:
            info = json.loads(sidecar.read_text())
            centroids = np.load(npy_path, allow_pickle=False)
        except (OSError, ValueError):
            log.warning("%s: unreadable vocabulary, it will be refitted", npy_path)
            return None
        key = info.get("vocabulary_key")
        if expected_key is not None and key != expected_key:
            return None
        pca = None
        if info.get("pca"):
            pca = Whitening.load(pca_path, key)
            if pca is None:
                return None
        info.pop("_meta", None)
        return cls(centroids=centroids.astype(np.float32), key=str(key), info=info, pca=pca)
