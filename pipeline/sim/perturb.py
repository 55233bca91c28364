"""Image perturbations: the paper's "+noise" mapping suite and the four localization conditions.

All functions take and return ``[H x W x 3]`` uint8 RGB images and draw every random choice
from the ``numpy.random.Generator`` they are given (same generator state -> same output).

+noise (mapping), :func:`mapping_noise`, in this order:
    brightness x U[0.75, 1.25]; per-channel RGB shift x U[0.95, 1.05] (+-5 %);
    contrast x U[0.85, 1.15] around the image mean; Gaussian noise with sigma ~ U[3, 10]
    (intensity levels) only when the brightness factor < 0.9 (low light); motion blur with a line
    kernel of length {3, 5, 7, 9, 11} px at {0, 45, 90, 135} degrees (``cv2.filter2D``).

Localization conditions, :func:`apply_condition` (``CONDITIONS``):
    ``clean``       the image unchanged;
    ``rotation``    what "Rotation" means for a 2D image here: the camera is rolled and yawed a
                    little. In-plane rotation by U[-8, 8] degrees about the image centre, plus a
                    yaw-like horizontal shift of U[-6, 6] % of the width; the result is then
                    cropped to the central 85 % (removing the undefined borders) and resized
                    back to the input size;
    ``rot+gauss``   rotation, then additive Gaussian noise sigma ~ U[5, 15] levels;
    ``rot+poisson`` rotation, then shot noise: Poisson(img * peak / 255) * 255 / peak with
                    peak ~ U[20, 60] photons at full scale;
    ``rot+crop``    rotation, then a random crop keeping U[60, 80] % of each side (aspect kept)
                    at a random position, resized back to the input size.

The ``perturb`` command, :func:`main`: ``python -m pipeline perturb DATASET --out DATASET_NOISE
[--seed S]`` copies a dataset directory's tables (poses, nodes, ground truth, occupancy, camera,
streams untouched) and writes every mapping photo through :func:`mapping_noise` with a generator
seeded by ``(seed, image_id)``, so the copy is identical on every machine and independent of
processing order.
"""

from __future__ import annotations

import logging
import math
import shutil
from pathlib import Path

import numpy as np

from pipeline.artifacts import DatasetLayout, read_table
from pipeline.errors import UserError
from pipeline.log import progress

__all__ = ["CONDITIONS", "apply_condition", "main", "mapping_noise", "motion_blur_kernel", "rotate_shift"]

log = logging.getLogger(__name__)

CONDITIONS: tuple[str, ...] = ("clean", "rotation", "rot+gauss", "rot+poisson", "rot+crop")

BLUR_LENGTHS = (3, 5, 7, 9, 11)  # motion-blur kernel lengths, px
BLUR_ANGLES = (0, 45, 90, 135)  # motion-blur directions, degrees


def _check(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 uint8 image, got {a.dtype} {a.shape}")
    return a


def motion_blur_kernel(length: int, angle_deg: float) -> np.ndarray:
    """Normalised line kernel ``[L x L]`` float32 of ``length`` px along ``angle_deg``."""
    k = np.zeros((length, length), np.float32)
    c = (length - 1) / 2.0
    dx, dy = math.cos(math.radians(angle_deg)), -math.sin(math.radians(angle_deg))  # image rows go down
    m = max(abs(dx), abs(dy))  # the line spans the whole kernel box (diagonals too)
    t = np.linspace(-c / m, c / m, 4 * length)
    cols = np.clip(np.rint(c + t * dx).astype(int), 0, length - 1)
    rows = np.clip(np.rint(c + t * dy).astype(int), 0, length - 1)
    k[rows, cols] = 1.0
    return k / k.sum()


def mapping_noise(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The paper's +noise perturbation of one mapping photo (see the module docstring)."""
    import cv2

    a = _check(img).astype(np.float32)
    brightness = float(rng.uniform(0.75, 1.25))
    shift = rng.uniform(0.95, 1.05, size=3).astype(np.float32)
    contrast = float(rng.uniform(0.85, 1.15))
    a = a * brightness
    a = a * shift[None, None, :]
    mean = float(a.mean())
    a = (a - mean) * contrast + mean
    if brightness < 0.9:
        sigma = float(rng.uniform(3.0, 10.0))
        a = a + rng.normal(0.0, sigma, size=a.shape).astype(np.float32)
    length = int(BLUR_LENGTHS[int(rng.integers(len(BLUR_LENGTHS)))])
    angle = float(BLUR_ANGLES[int(rng.integers(len(BLUR_ANGLES)))])
    a = np.clip(a, 0, 255)
    a = cv2.filter2D(a, -1, motion_blur_kernel(length, angle), borderType=cv2.BORDER_REFLECT)
    return np.clip(a + 0.5, 0, 255).astype(np.uint8)


def rotate_shift(img: np.ndarray, angle_deg: float, shift_frac: float, keep: float = 0.85) -> np.ndarray:
    """In-plane rotation by ``angle_deg`` + horizontal shift by ``shift_frac`` of the width, then
    a central crop of ``keep`` of each side, resized back to the input size."""
    import cv2

    a = _check(img)
    h, w = a.shape[:2]
    M = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), angle_deg, 1.0)
    M[0, 2] += shift_frac * w
    rot = cv2.warpAffine(a, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    cw, ch = round(w * keep), round(h * keep)
    x0, y0 = (w - cw) // 2, (h - ch) // 2
    return cv2.resize(rot[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)


def apply_condition(img: np.ndarray, condition: str, rng: np.random.Generator) -> np.ndarray:
    """Apply one localization condition of :data:`CONDITIONS` (see the module docstring)."""
    import cv2

    a = _check(img)
    if condition not in CONDITIONS:
        raise ValueError(f"unknown condition '{condition}' (known: {', '.join(CONDITIONS)})")
    if condition == "clean":
        return a.copy()
    out = rotate_shift(a, float(rng.uniform(-8.0, 8.0)), float(rng.uniform(-0.06, 0.06)))
    if condition == "rot+gauss":
        sigma = float(rng.uniform(5.0, 15.0))
        out = np.clip(out.astype(np.float32) + rng.normal(0.0, sigma, size=out.shape), 0, 255)
        out = (out + 0.5).astype(np.uint8)
    elif condition == "rot+poisson":
        peak = float(rng.uniform(20.0, 60.0))
        lam = out.astype(np.float64) * (peak / 255.0)
        out = np.clip(rng.poisson(lam) * (255.0 / peak), 0, 255)
        out = (out + 0.5).astype(np.uint8)
    elif condition == "rot+crop":
        h, w = out.shape[:2]
        keep = float(rng.uniform(0.6, 0.8))
        cw, ch = max(2, round(w * keep)), max(2, round(h * keep))
        x0 = int(rng.integers(0, w - cw + 1))
        y0 = int(rng.integers(0, h - ch + 1))
        out = cv2.resize(out[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
    return out


def main(source: Path, out: Path, seed: int = 0) -> Path:
    """Write the +noise copy of ``source`` to ``out``; returns ``out``."""
    from PIL import Image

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
