"""Per-image local-feature store: computed once per image, read by every later stage.

Layout: ``RUN/features/<features_config_hash>/<sha256[:2]>/<sha256>.npz``, one file per distinct
image content (duplicates share one file), written atomically. Keying on the file's SHA-256 and
on the feature config hash makes re-runs on a grown photo archive extract only the new images,
and a changed extractor setting never reads stale features.

Each ``.npz`` (read with ``numpy.load(path, allow_pickle=False)``; no pickles) holds:

=============== ============ ===============================================================
key             dtype/shape  meaning
=============== ============ ===============================================================
keypoints       float32 M x2 (x, y) in pixels of the ORIGINAL image (EXIF-oriented), centre of
                             the top-left pixel at (0.5, 0.5) as in COLMAP
scores          float32 M    detector score (SIFT: scale)
descriptors     float32 MxD  local descriptors (ALIKED D=128, DISK D=128, SIFT D=128 L1-root)
image_size      int32 2      (width, height) of the original image, px
feature_size    int32 2      (width, height) of the resized image the extractor saw, px
extractor       str          extractor name, e.g. 'aliked'
=============== ============ ===============================================================
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.config import ALGORITHM_VERSIONS, BuildConfig, FeaturesConfig, config_hash, to_dict

if TYPE_CHECKING:
    from pipeline.artifacts import RunLayout

__all__ = ["FeatureStore", "LocalFeatures", "features_hash", "open_store"]


@dataclass
class LocalFeatures:
    """Local features of one image. Shapes: keypoints [M x 2], scores [M], descriptors [M x D]."""

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]
    feature_size: tuple[int, int]
    extractor: str

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def scale(self) -> float:
        """feature_size / image_size along the long side (<= 1 when downscaled)."""
        return max(self.feature_size) / max(max(self.image_size), 1)


def _as_matrix(descriptors: np.ndarray, m: int) -> np.ndarray:
    """Descriptors as float32 ``[M x D]``, keeping D when M = 0 (a plain reshape(-1) cannot)."""
    d = np.asarray(descriptors, np.float32)
    width = d.shape[-1] if d.ndim == 2 else (d.size // m if m else 0)
    return d.reshape(m, width)


class FeatureStore:
    """Content-addressed folder of :class:`LocalFeatures` files for one feature config."""

    def __init__(self, features_dir: str | Path, config_hash: str) -> None:
        self.root = Path(features_dir) / config_hash
        self.config_hash = config_hash

    def path(self, sha256: str) -> Path:
        return self.root / sha256[:2] / f"{sha256}.npz"

    def has(self, sha256: str) -> bool:
        return self.path(sha256).is_file()

    def write(self, sha256: str, feats: LocalFeatures) -> Path:
        final = self.path(sha256)
        final.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{sha256}.", suffix=".tmp.npz", dir=final.parent)
        os.close(fd)
        try:
            np.savez(
                tmp,
                keypoints=np.asarray(feats.keypoints, np.float32).reshape(-1, 2),
                scores=np.asarray(feats.scores, np.float32).reshape(-1),
                descriptors=_as_matrix(feats.descriptors, len(feats.keypoints)),
                image_size=np.asarray(feats.image_size, np.int32),
                feature_size=np.asarray(feats.feature_size, np.int32),
                extractor=np.asarray(feats.extractor),
            )
            os.replace(tmp, final)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return final

    def num_keypoints(self, sha256: str) -> int:
        """M of a stored image, reading only its ``scores`` array."""
        with np.load(self.path(sha256), allow_pickle=False) as z:
            return int(z["scores"].shape[0])

    def read(self, sha256: str) -> LocalFeatures:
        with np.load(self.path(sha256), allow_pickle=False) as z:
            return LocalFeatures(
                keypoints=z["keypoints"],
                scores=z["scores"],
                descriptors=z["descriptors"],
                image_size=tuple(int(v) for v in z["image_size"]),  # type: ignore[arg-type]
                feature_size=tuple(int(v) for v in z["feature_size"]),  # type: ignore[arg-type]
                extractor=str(z["extractor"]),
            )


def features_hash(cfg: FeaturesConfig) -> str:
    """Hash of the settings that change the features (everything but ``device``); names the store."""
    values = to_dict(cfg)
    values.pop("device", None)
    return config_hash("features", ALGORITHM_VERSIONS["features"], values)


def open_store(cfg: BuildConfig, run: RunLayout) -> FeatureStore:
    """The feature store of ``run`` for the feature settings of ``cfg``."""
    return FeatureStore(run.features_dir, features_hash(cfg.features))
