"""PCA-whitening of global descriptors: compact rows for large collections (issue 31, item 1).

``descriptors.pca_dim = D_out > 0`` projects every global descriptor ``x [D_in]`` (the 8192-D VLAD
vector of 64 words x 128 dims) to ``y = matrix @ x + bias`` and L2-normalises it again, where
``matrix [D_out x D_in]`` holds the D_out leading principal directions of the collection's own
descriptors, each scaled by ``eigenvalue ** -0.5`` (whitening: every kept direction gets unit
variance, so the dominant, mostly shared directions stop drowning the discriminative ones), and
``bias = -matrix @ mean``. It is fitted with ``faiss.PCAMatrix(D_in, D_out, eigen_power=-0.5)``,
eigenvalues + ``1e-6`` before the power, on at most ``descriptors.pca_max_images`` images (a
seeded sample above that: an exact PCA of 10^6 x 8192 would need 33 GB), with faiss' OpenMP
threads pinned as for the vocabulary, so the same images, settings and thread count give the same
projection. Fitting needs ``D_out < images``.

Stored as ``RUN/vocabulary.whitening.parquet`` (table ``whitening``, docs/schemas.md: one row per
output dimension with its ``row`` of the matrix, its ``bias`` and the ``eigenvalue``), keyed by
the vocabulary key; no pickles. The map's descriptors and every localization query
(:class:`~pipeline.mapping.descriptors.encode.QueryEncoder`, through the run's vocabulary) use the
same stored projection. Bytes per image: 4 * D_out (256 -> 1 KiB, against 32 KiB at 8192-D).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import UserError

__all__ = ["PCA_EPSILON", "Whitening", "fit_sample", "fit_whitening"]

PCA_EPSILON = 1e-6  # added to the eigenvalues before the -0.5 power (keeps tiny variances finite)


@dataclass
class Whitening:
    """A fitted linear map ``y = matrix @ x + bias``: ``matrix [D_out x D_in]``, ``bias [D_out]``."""

    matrix: np.ndarray
    bias: np.ndarray
    eigenvalues: np.ndarray

    @property
    def dim_in(self) -> int:
        return int(self.matrix.shape[1])

    @property
    def dim_out(self) -> int:
        return int(self.matrix.shape[0])

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``x [N x D_in]`` -> ``[N x D_out]`` float32 (not normalised)."""
        return (np.asarray(x, np.float32) @ self.matrix.T + self.bias).astype(np.float32)

    def save(self, path: str | Path, key: str) -> Path:
        """Write the ``whitening`` table (atomic), ``key`` as its config hash."""
        from pipeline.artifacts import write_table

        return write_table(
            path,
            "whitening",
            {
                "component": np.arange(self.dim_out, dtype=np.int32),
                "row": np.ascontiguousarray(self.matrix, np.float32),
                "bias": self.bias.astype(np.float32),
                "eigenvalue": self.eigenvalues.astype(np.float64),
            },
            config_hash=key,
            extra={"dim_in": self.dim_in, "dim_out": self.dim_out, "eigen_power": -0.5, "epsilon": PCA_EPSILON},
        )

    @classmethod
    def load(cls, path: str | Path, key: str | None = None) -> Whitening | None:
        """Read a saved projection; None when absent or stored for another key."""
        from pipeline.artifacts import read_meta, read_table

        p = Path(path)
        if not p.is_file():
            return None
        if key is not None and read_meta(p).get("config_hash") != key:
            return None
        t = read_table(p, "whitening")
        rows = t.column("row").combine_chunks()
        dim_out = t.num_rows
        matrix = np.asarray(rows.flatten().to_numpy(zero_copy_only=False), np.float32).reshape(dim_out, -1)
        order = np.argsort(t.column("component").to_numpy(), kind="stable")
        return cls(
            matrix=np.ascontiguousarray(matrix[order]),
            bias=np.asarray(t.column("bias").to_numpy(), np.float32)[order],
            eigenvalues=np.asarray(t.column("eigenvalue").to_numpy(), np.float64)[order],
        )


def fit_sample(n: int, max_images: int, seed: int) -> np.ndarray:
    """Sorted positions [<= max_images] of the images the projection is fitted on (all when n <= max_images)."""
    if max_images <= 0 or n <= max_images:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_images, replace=False))


def fit_whitening(x: np.ndarray, dim: int) -> Whitening:
    """PCA-whitening of ``x [N x D_in]`` to ``dim`` dimensions (faiss PCAMatrix, eigen power -0.5)."""
    import faiss

    from pipeline.mapping.features.extract import pin_faiss_threads

    n, d_in = x.shape
    if dim >= n or dim > d_in:
        raise UserError(
            "descriptors.pca_dim",
            f"cannot whiten to {dim} dims from {n} images of {d_in}-D descriptors "
            f"(needs pca_dim < images and <= {d_in}); lower descriptors.pca_dim or set it to 0",
        )
    pin_faiss_threads()
    pca = faiss.PCAMatrix(d_in, dim, -0.5, False)
    pca.epsilon = PCA_EPSILON
    pca.train(np.ascontiguousarray(x, dtype=np.float32))
    matrix = faiss.vector_to_array(pca.A).reshape(-1, d_in)[:dim].astype(np.float32)
    bias = faiss.vector_to_array(pca.b)[:dim].astype(np.float32)
    eig = faiss.vector_to_array(pca.eigenvalues)[:dim].astype(np.float64)
    return Whitening(matrix=np.ascontiguousarray(matrix), bias=bias, eigenvalues=eig)
