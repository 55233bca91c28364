"""Image loading shared by every stage that looks at pixels: EXIF orientation, colour modes, resizing.

The rule is the same for the map images, the calibration anchors and the replayed stream frames, so
a query frame is seen exactly as a map image would have been:

1. decode with Pillow, first frame only for multi-frame files (GIF, TIFF);
2. apply the EXIF orientation tag (``ImageOps.exif_transpose``); the *original size* reported is the
   size after this step, which is what ``images.parquet`` records;
3. convert to 8-bit RGB: greyscale is replicated, 16-bit and 32-bit integer data is scaled from its
   full range, float data from [0, 1], CMYK and palette images go through Pillow's converter, and an
   alpha channel is composited over mid-grey (a transparent area reads as flat, textureless grey);
4. shrink (bilinear, antialiased) so that the long side is at most ``long_side`` (``0`` keeps the
   original size). Smaller images are never enlarged: upsampling adds no detail for the extractor,
   only compute (a 320x240 render at long side 640 costs 4x the pixels for the same keypoints).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import UserError

__all__ = ["load_image", "resize_long_side", "resized_size", "to_rgb8"]

_ALPHA_BACKGROUND = 128  # grey level that transparent pixels are composited over


def resized_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    """(width, height) after shrinking so that the long side is at most ``long_side`` px (0 = unchanged)."""
    if long_side <= 0 or max(width, height) <= long_side:
        return int(width), int(height)
    scale = long_side / max(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def resize_long_side(rgb: np.ndarray, long_side: int) -> np.ndarray:
    """Shrink an RGB image ``[H x W x 3] uint8`` so that its long side is at most ``long_side`` px (0 = no-op)."""
    from PIL import Image

    h, w = rgb.shape[:2]
    new_w, new_h = resized_size(w, h, long_side)
    if (new_w, new_h) == (w, h):
        return np.ascontiguousarray(rgb)
    img = Image.fromarray(np.ascontiguousarray(rgb))
    return np.asarray(img.resize((new_w, new_h), Image.Resampling.BILINEAR), dtype=np.uint8)


def to_rgb8(img: object) -> np.ndarray:
    """Convert a Pillow image of any mode to an RGB array ``[H x W x 3] uint8``."""
    from PIL import Image

    assert isinstance(img, Image.Image)
    mode = img.mode
    if mode in ("RGBA", "LA", "PA", "RGBa", "La") or (mode == "P" and "transparency" in img.info):
        rgba = img.convert("RGBA")
        background = Image.new("RGBA", rgba.size, (_ALPHA_BACKGROUND,) * 3 + (255,))
        return np.asarray(Image.alpha_composite(background, rgba).convert("RGB"), dtype=np.uint8)
    if mode.startswith("I") or mode == "F":
        arr = np.asarray(img)
        if arr.ndim == 3:  # e.g. 16-bit RGB decoded as an array
            arr = arr[..., :3]
        if mode == "F" or np.issubdtype(arr.dtype, np.floating):
            grey = np.clip(arr.astype(np.float64), 0.0, 1.0) * 255.0
        else:
            top = 65535.0 if arr.max(initial=0) > 255 or "16" in mode else 255.0
            if arr.max(initial=0) > 65535:
                top = float(arr.max())
            grey = np.clip(arr.astype(np.float64), 0.0, top) * (255.0 / top)
        grey8 = np.round(grey).astype(np.uint8)
        return np.ascontiguousarray(np.repeat(grey8[..., None], 3, axis=2) if grey8.ndim == 2 else grey8)
    if mode != "RGB":
        img = img.convert("RGB")
    return np.asarray(img, dtype=np.uint8)


def load_image(path: str | Path, long_side: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Read an image as the extractors see it.

    Returns ``(rgb, (orig_w, orig_h))``: ``rgb`` is ``[H x W x 3] uint8`` resized so that its long
    side is ``long_side`` px (0 = original size), and ``(orig_w, orig_h)`` is the size of the
    EXIF-oriented original, the frame that stored keypoint coordinates refer to. An unreadable file
    raises :class:`~pipeline.errors.UserError`.
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    p = Path(path)
    try:
        with Image.open(p) as img:
            img.seek(0)
            oriented = ImageOps.exif_transpose(img)
            oriented.load()
            rgb = to_rgb8(oriented)
    except FileNotFoundError:
        raise UserError(p, "image file not found") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise UserError(p, f"cannot decode image ({type(exc).__name__}: {exc})") from None
    orig_h, orig_w = rgb.shape[:2]
    return resize_long_side(rgb, long_side), (int(orig_w), int(orig_h))
