"""Focal length in pixels from a photo's EXIF tags, for COLMAP's camera prior (used by the export).

Two sources, tried in this order (as COLMAP's own importer does, with our own code on PIL's EXIF reader):

1. ``FocalLengthIn35mmFilm`` (tag 0xA405): the focal a 36 x 24 mm frame would need for the same field
   of view, so ``f_px = f35 / 36 mm * long side``. The long side of the picture is matched to the 36 mm
   side of the frame; a picture with another aspect ratio than 3:2 gets a few per cent of error from
   that, which bundle adjustment refines (the prior only starts it).
2. ``FocalLength`` (0x920A, mm) with ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit``
   (0xA20E / 0xA210): the sensor's pixels per mm, so ``f_px = f_mm * pixels_per_mm``. The focal plane
   resolution is given for the camera's full-size picture (``ExifImageWidth``, 0xA002, when present);
   a photo that was scaled down afterwards is scaled to match.

A photo without these tags (or with zero, negative or absurd values) gives ``None``, and the export
falls back to its guess of 1.2 * long side without a prior. Sizes are those of the oriented image (EXIF
orientation applied), as the feature extractor sees it; the long side does not depend on orientation.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ExifFocal", "exif_focal"]

log = logging.getLogger(__name__)

_EXIF_IFD = 0x8769
_FOCAL_MM = 0x920A
_FOCAL_35MM = 0xA405
_PLANE_X_RES = 0xA20E
_PLANE_UNIT = 0xA210
_EXIF_WIDTH = 0xA002
_EXIF_HEIGHT = 0xA003
_MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # inch, cm, mm, micrometre (EXIF 2.3 units)
_FULL_FRAME_LONG_MM = 36.0
# A focal outside this range of the long side is not a plausible photo (fisheye ~0.3, 1000 mm tele ~28).
_PLAUSIBLE = (0.2, 40.0)


@dataclass(frozen=True)
class ExifFocal:
    focal_px: float  # focal length in pixels of the image as stored (oriented), px
    source: str  # "35mm" or "focal_plane"


def _number(v: object) -> float | None:
    try:
        x = float(v)  # type: ignore[arg-type]  # PIL's IFDRational and ints convert
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return x if x == x and x > 0 else None  # drop NaN (0/0 rationals) and non-positive values


def exif_focal(path: str | Path, width: int, height: int) -> ExifFocal | None:
    """The focal in pixels of the ``width`` x ``height`` image at ``path`` from its EXIF, or None."""
    from PIL import Image, UnidentifiedImageError

    long_side = float(max(width, height))
    if long_side <= 0:
        return None
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(_EXIF_IFD)
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as e:
        log.debug("%s: no EXIF read (%s)", path, e)
        return None

    def tag(t: int) -> float | None:
        return _number(sub.get(t, exif.get(t)))

    out: ExifFocal | None = None
    f35 = tag(_FOCAL_35MM)
    if f35 is not None:
        out = ExifFocal(f35 / _FULL_FRAME_LONG_MM * long_side, "35mm")
    else:
        f_mm, res = tag(_FOCAL_MM), tag(_PLANE_X_RES)
        unit = int(tag(_PLANE_UNIT) or 2)  # EXIF default unit: inch
        if f_mm is not None and res is not None and unit in _MM_PER_UNIT:
            px_per_mm = res / _MM_PER_UNIT[unit]
            full_w, full_h = tag(_EXIF_WIDTH), tag(_EXIF_HEIGHT)
            scale = long_side / max(full_w, full_h or 0.0) if full_w is not None else 1.0
            out = ExifFocal(f_mm * px_per_mm * scale, "focal_plane")
    if out is not None and not (_PLAUSIBLE[0] <= out.focal_px / long_side <= _PLAUSIBLE[1]):
        log.warning(
            "%s: EXIF focal %.0f px is implausible for a %d px image; ignoring it", path, out.focal_px, long_side
        )
        return None
    return out
