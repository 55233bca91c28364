"""The paper's "+noise" mapping condition: a perturbed copy of a dataset directory.

``python -m pipeline perturb DATASET --out DATASET_NOISE [--seed S]`` copies the dataset's tables
(poses, nodes, ground truth, occupancy, camera, streams untouched) and writes every mapping photo
through :func:`pipeline.perturb.mapping_noise` (brightness, colour shift, contrast, low-light
noise, motion blur) with a generator seeded by ``(seed, image_id)``, so the copy is identical on
every machine and independent of processing order.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np

from pipeline.artifacts import DatasetLayout, read_table
from pipeline.errors import UserError
from pipeline.log import progress

__all__ = ["main"]

log = logging.getLogger(__name__)


def main(source: Path, out: Path, seed: int = 0) -> Path:
    """Write the +noise copy of ``source`` to ``out``; returns ``out``."""
    from PIL import Image

    from pipeline.perturb import mapping_noise

    src, dst = DatasetLayout(source), DatasetLayout(out)
    if not src.images.is_file():
        raise UserError(src.images, "not a dataset directory (no images.parquet)")
    if dst.root.resolve() == src.root.resolve():
        raise UserError(dst.root, "output must differ from the input dataset")
    rows = read_table(src.images, "dataset_images").to_pylist()
    dst.root.mkdir(parents=True, exist_ok=True)
    for item in sorted(src.root.iterdir()):
        if item.name == "images" or item.name == "images.parquet":
            continue
        target = dst.root / item.name
        if item.is_dir():
            if target.exists():
                shutil.rmtree(target)
            shutil.copytree(item, target, symlinks=True)
        else:
            shutil.copy2(item, target)
    for row in progress(rows, desc="perturb", total=len(rows), unit="img"):
        src_file = src.images_dir / row["file"]
        dst_file = dst.images_dir / row["file"]
        dst_file.parent.mkdir(parents=True, exist_ok=True)
        with Image.open(src_file) as im:
            rgb = np.asarray(im.convert("RGB"))
        rng = np.random.default_rng([seed, int(row["image_id"])])
        noisy = mapping_noise(rgb, rng)
        options = {"quality": 95} if dst_file.suffix.lower() in (".jpg", ".jpeg") else {}
        Image.fromarray(noisy).save(dst_file, **options)
    shutil.copy2(src.images, dst.images)  # last: its presence marks the copy complete
    log.info("perturb: %d images of %s -> %s (seed %d)", len(rows), src.root, dst.root, seed)
    return dst.root
