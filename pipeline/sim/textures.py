"""Texture library of the simulated worlds: procedural materials and photographs.

Every texture is a square ``[S x S x 3]`` uint8 RGB image (``S = TEXTURE_SIZE``) that tiles by
wrapping (the renderer takes texture coordinates modulo 1). Two kinds:

- procedural materials drawn from a seed: plaster, wallpaper (stripes, dots, damask-like noise),
  brick, tiles, wood planks, parquet, carpet, marble, concrete, fabric;
- photographs that ship inside scikit-image (``skimage.data``: astronaut, coffee, chelsea,
  rocket, brick, grass, gravel, ...), used as posters, pictures and shop signs, and (the
  grey-scale ones, tinted) as wall and floor materials.

Nothing is downloaded: only images bundled in the scikit-image wheel are used. The dataset
writer saves every texture a world uses as ``DATASET/textures/<name>.png``, so a dataset can be
re-rendered later without this module.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = [
    "MATERIAL_KINDS",
    "PHOTO_NAMES",
    "TEXTURE_SIZE",
    "draw",
    "make_material",
    "mip_levels",
    "photo",
]

TEXTURE_SIZE = 256  # side of every texture, px

# Photographs bundled with scikit-image (loaded offline).
PHOTO_NAMES: tuple[str, ...] = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "camera",
    "coins",
    "text",
    "moon",
    "page",
    "clock",
    "horse",
    "hubble_deep_field",
    "immunohistochemistry",
    "colorwheel",
    "retina",
    "cat",
    "logo",
    "cell",
)

MATERIAL_KINDS: tuple[str, ...] = (
    "plaster",
    "stripes",
    "dots",
    "damask",
    "brick",
    "photo_brick",
    "tiles",
    "wood",
    "parquet",
    "carpet",
    "marble",
    "concrete",
    "fabric",
    "grass",
    "gravel",
)


def _value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth tileable value noise in [0, 1]: ``[size x size]`` float32."""
    import cv2

    grid = rng.random((cells, cells)).astype(np.float32)
    # bicubic upsampling of a 3x3 tiling, keeping the centre tile, so the result tiles
    tiled = np.tile(grid, (3, 3))
    up = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
    out = up[size : 2 * size, size : 2 * size]
    return np.clip(out, 0.0, 1.0)


def _fractal(rng: np.random.Generator, size: int, octaves: int = 4, base: int = 4) -> np.ndarray:
    """Sum of value-noise octaves, normalised to [0, 1]: ``[size x size]``."""
    acc = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        acc += amp * _value_noise(rng, size, base * 2**o)
        total += amp
        amp *= 0.5
    acc /= total
    acc -= acc.min()
    return acc / max(float(acc.max()), 1e-6)


def _colour(rng: np.random.Generator, lo: float = 0.3, hi: float = 0.9) -> np.ndarray:
    """A random RGB colour in [lo, hi] per channel, float32 [3]."""
    return rng.uniform(lo, hi, size=3).astype(np.float32)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-pixel blend of two colours by ``t`` ``[S x S]`` -> ``[S x S x 3]``."""
    return a[None, None, :] * (1.0 - t[..., None]) + b[None, None, :] * t[..., None]


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _gray_photo(name: str, size: int) -> np.ndarray:
    """A grey scikit-image photo resized to ``[size x size]`` float in [0, 1]."""
    return photo(name, size).astype(np.float32).mean(axis=2) / 255.0


def make_material(kind: str, seed: int, size: int = TEXTURE_SIZE) -> np.ndarray:
    """Draw one procedural material.

    Args:
        kind: one of :data:`MATERIAL_KINDS`.
        seed: the material's seed (same seed -> identical pixels).
        size: texture side, px.

    Returns:
        ``[size x size x 3]`` uint8 RGB, tileable.
    """
    rng = np.random.default_rng(seed)
    s = size
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32) / s
    n = _fractal(rng, s, 5, 4)
    if kind == "plaster":
        base = _colour(rng, 0.55, 0.9)
        img = base[None, None, :] * (0.8 + 0.35 * n[..., None])
        fine = _value_noise(rng, s, 64)
        img *= 0.92 + 0.16 * fine[..., None]
    elif kind == "stripes":
        a, b = _colour(rng, 0.4, 0.9), _colour(rng, 0.2, 0.8)
        k = int(rng.integers(4, 12))
        phase = np.sin(2 * np.pi * k * xx + 0.6 * np.sin(2 * np.pi * 2 * yy))
        t = (phase > rng.uniform(-0.3, 0.3)).astype(np.float32)
        img = _mix(a, b, ndimage.uniform_filter(t, 3, mode="wrap"))
        img *= 0.85 + 0.25 * n[..., None]
    elif kind == "dots":
        a, b = _colour(rng, 0.5, 0.95), _colour(rng, 0.1, 0.6)
        k = int(rng.integers(4, 9))
        fx = (xx * k) % 1.0 - 0.5
        fy = (yy * k + 0.5 * (np.floor(xx * k) % 2)) % 1.0 - 0.5
        r = np.sqrt(fx**2 + fy**2)
        t = (r < rng.uniform(0.15, 0.3)).astype(np.float32)
        img = _mix(a, b, ndimage.uniform_filter(t, 3, mode="wrap"))
        img *= 0.85 + 0.25 * n[..., None]
    elif kind == "damask":
        a, b = _colour(rng, 0.4, 0.9), _colour(rng, 0.2, 0.7)
        m = _fractal(rng, s, 3, 8)
        t = ((np.sin(12 * m) + 1) / 2).astype(np.float32)
        img = _mix(a, b, t)
    elif kind in ("brick", "photo_brick"):
        mortar = np.array([0.75, 0.73, 0.7], np.float32) * rng.uniform(0.8, 1.05)
        rows, cols = int(rng.integers(6, 10)), int(rng.integers(3, 5))
        by = yy * rows
        row = np.floor(by).astype(int)
        bx = xx * cols + 0.5 * (row % 2)
        col = np.floor(bx).astype(int) % cols
        brick_id = (row % rows) * cols + col
        tints = rng.uniform(0.75, 1.15, size=rows * cols).astype(np.float32)
        base = _colour(rng, 0.35, 0.75) * np.array([1.2, 0.75, 0.6], np.float32)
        img = base[None, None, :] * tints[brick_id][..., None]
        gap = ((by % 1.0) < 0.08) | ((bx % 1.0) < 0.04)
        img[gap] = mortar
        if kind == "photo_brick":
            img *= 0.6 + 0.6 * _gray_photo("brick", s)[..., None]
        else:
            img *= 0.8 + 0.35 * n[..., None]
    elif kind == "tiles":
        k = int(rng.integers(3, 7))
        a, b = _colour(rng, 0.5, 0.95), _colour(rng, 0.2, 0.8)
        tx, ty = np.floor(xx * k).astype(int), np.floor(yy * k).astype(int)
        checker = ((tx + ty) % 2).astype(np.float32) if rng.random() < 0.5 else np.zeros_like(xx)
        img = _mix(a, b, checker * 0.8)
        jitter = rng.uniform(0.85, 1.1, size=(k, k)).astype(np.float32)
        img *= jitter[ty % k, tx % k][..., None]
        grout = ((xx * k) % 1.0 < 0.05) | ((yy * k) % 1.0 < 0.05)
        img[grout] = np.array([0.35, 0.35, 0.35], np.float32)
        img *= 0.9 + 0.15 * n[..., None]
    elif kind in ("wood", "parquet"):
        base = np.array([0.55, 0.36, 0.2], np.float32) * rng.uniform(0.7, 1.3)
        planks = int(rng.integers(4, 8))
        pid = np.floor(yy * planks).astype(int)
        offs = rng.random(planks).astype(np.float32)
        grain_n = _fractal(rng, s, 4, 4)
        if kind == "parquet":
            block = ((np.floor(xx * 4) + np.floor(yy * 4)) % 2).astype(bool)
            u = np.where(block, xx, yy)
            v = np.where(block, yy, xx)
            pid = np.floor(v * planks).astype(int)
        else:
            u, v = xx, yy
        grain = np.sin(2 * np.pi * (u * 3 + offs[pid % planks] * 5) * 6 + 6 * grain_n)
        t = 0.8 + 0.15 * grain + 0.1 * grain_n
        img = base[None, None, :] * t[..., None]
        img *= rng.uniform(0.85, 1.15, size=planks).astype(np.float32)[pid % planks][..., None]
        seam = (v * planks) % 1.0 < 0.04
        img[seam] *= 0.55
    elif kind == "carpet":
        base = _colour(rng, 0.2, 0.7)
        fine = _value_noise(rng, s, 128)
        img = base[None, None, :] * (0.7 + 0.3 * fine[..., None] + 0.3 * n[..., None])
    elif kind == "marble":
        base = _colour(rng, 0.75, 0.95)
        vein = np.abs(np.sin(2 * np.pi * (xx + yy) * 2 + 8 * n))
        img = base[None, None, :] * (0.6 + 0.4 * vein[..., None] ** 0.3)
    elif kind == "concrete":
        g = rng.uniform(0.45, 0.7)
        fine = _value_noise(rng, s, 96)
        img = np.full((s, s, 3), g, np.float32) * (0.75 + 0.25 * n[..., None] + 0.2 * fine[..., None])
        spots = rng.random((s, s)) < 0.004
        img[ndimage.binary_dilation(spots, iterations=1)] *= 0.6
    elif kind == "fabric":
        a, b = _colour(rng, 0.3, 0.85), _colour(rng, 0.1, 0.6)
        k = int(rng.integers(8, 20))
        weave = (np.sin(2 * np.pi * k * xx) * np.sin(2 * np.pi * k * yy) > 0).astype(np.float32)
        img = _mix(a, b, 0.3 * weave + 0.4 * n)
    elif kind in ("grass", "gravel"):
        g = _gray_photo(kind, s)
        tint = _colour(rng, 0.5, 1.0)
        img = tint[None, None, :] * (0.3 + 0.9 * g[..., None])
    else:
        raise ValueError(f"unknown material kind '{kind}'")
    return _to_u8(img)


_PHOTO_CACHE: dict[tuple[str, int], np.ndarray] = {}


def photo(name: str, size: int = TEXTURE_SIZE) -> np.ndarray:
    """A scikit-image photograph, centre-cropped to a square and resized: ``[size x size x 3]`` uint8."""
    key = (name, size)
    if key in _PHOTO_CACHE:
        return _PHOTO_CACHE[key]
    import cv2
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3]
    if img.dtype != np.uint8:
        img = np.clip(img.astype(np.float64) / max(float(img.max()), 1e-9) * 255, 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    m = min(h, w)
    y0, x0 = (h - m) // 2, (w - m) // 2
    img = img[y0 : y0 + m, x0 : x0 + m]
    out = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    _PHOTO_CACHE[key] = out
    return out


def mip_levels(tex: np.ndarray, levels: int) -> list[np.ndarray]:
    """Box-filtered mip pyramid of one texture: ``[S x S x 3]`` -> list of ``[S/2^l x S/2^l x 3]`` float32."""
    out = [tex.astype(np.float32)]
    for _ in range(1, levels):
        t = out[-1]
        h, w = t.shape[:2]
        if h < 2:
            break
        out.append(t.reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3)))
    return out


def draw(kind: str, seed: int = 0, photo_name: str = "", size: int = TEXTURE_SIZE) -> np.ndarray:
    """Draw the texture described by a world's texture entry (``kind='photo'`` uses ``photo_name``)."""
    if kind == "photo":
        return photo(photo_name, size)
    return make_material(kind, seed, size)
