"""RAVEL stage 1: local features, extracted once per distinct image content and stored.

``main(cfg, run)`` fills ``RUN/features/<features_hash>/`` (see :mod:`pipeline.mapping.features.store`)
for every accepted, non-duplicate image of ``RUN/images.parquet`` that is not stored yet, so a
re-run on a grown folder extracts only the new photos. Importing this package is cheap: torch,
pycolmap and the models load on first use.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.config import BuildConfig
from pipeline.mapping.features.image import load_image, resize_long_side
from pipeline.mapping.features.store import FeatureStore, LocalFeatures, features_hash, open_store

if TYPE_CHECKING:
    from pipeline.artifacts import RunLayout

__all__ = [
    "FeatureStore",
    "LocalFeatures",
    "features_hash",
    "load_image",
    "main",
    "open_store",
    "resize_long_side",
]


def main(cfg: BuildConfig, run: RunLayout) -> Path:
    """Extract the local features of every accepted image of ``run`` not stored yet; returns the store root.

    Reads ``run.images`` (images with ``status == 'ok'`` and no ``duplicate_of``), loads each from
    ``run.images_root() / path`` and packs them into the store's Arrow shards, keyed by sha256
    (keypoints in original-image px, COLMAP convention). Images without keypoints are stored with M = 0 and logged.
    """
    from pipeline.mapping.features.extract import run_stage

    return run_stage(cfg, run)
