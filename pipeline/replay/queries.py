"""Query frames of a stream: read, perturbed under a condition, shrunk to a pyramid scale, encoded
with the map's encoder and cached under RUN/localization/queries/ (one encoder per stream and
condition; the others wait on a lock and read its cache)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.artifacts import (
    RunLayout,
    file_fingerprint,
    fingerprint,
    is_fresh,
    read_table,
    write_table,
)
from pipeline.config import config_hash
from pipeline.errors import UserError
from pipeline.locks import file_lock
from pipeline.log import progress
from pipeline.replay.mapdata import MapData

if TYPE_CHECKING:
    pass

__all__ = [
    "frame_paths",
    "query_descriptors",
    "query_images",
    "query_scales",
    "read_descriptor_table",
    "read_rgb",
    "shrink",
]

log = logging.getLogger(__name__)


def read_rgb(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except (OSError, UnidentifiedImageError) as exc:
        raise UserError(path, f"not a readable image ({exc})") from None


def query_scales(levels: int) -> tuple[float, ...]:
    """The scales of a query pyramid of ``levels`` levels: 1, 2^-1/2, 1/2, ... (half octaves)."""
    if levels < 1:
        raise UserError("localize.query_pyramid", f"must be >= 1, got {levels}")
    return tuple(2.0 ** (-k / 2) for k in range(levels))


def shrink(rgb: np.ndarray, scale: float) -> np.ndarray:
    """``rgb`` shrunk by ``scale`` (area filter); unchanged at scale 1."""
    if scale == 1.0:
        return rgb
    import cv2

    h, w = rgb.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def query_images(files: list[Path], condition: str, seed: int, scale: float = 1.0) -> Iterator[np.ndarray]:
    """The replay's query images, in order: each frame read, perturbed under ``condition`` (one
    seeded generator for the whole stream) and shrunk by ``scale``. The perturbation draws do not
    depend on ``scale``, so every scale of a pyramid sees the same perturbed frames."""
    apply = None
    if condition != "clean":
        from pipeline.sim.perturb import apply_condition

        apply = apply_condition
    rng = np.random.default_rng(seed)
    for f in files:
        rgb = read_rgb(f)
        if apply is not None:
            rgb = apply(rgb, condition, rng)
        yield shrink(rgb, scale)


def frame_paths(stream_dir: Path, files: list[str]) -> list[Path]:
    """The image path of each frame of a stream (``images/<file>``); a missing one is a UserError."""
    paths = [Path(stream_dir) / "images" / f for f in files]
    for p in paths:
        if not p.is_file():
            raise UserError(p, "frame image listed in frames.parquet is missing")
    return paths


def _encode_frames(run: RunLayout, files: list[Path], condition: str, seed: int, scale: float = 1.0) -> np.ndarray:
    """Encode stream frames [F x D] with the map's encoder (the images of :func:`query_images`)."""
    from pipeline.mapping.descriptors import QueryEncoder

    encoder = QueryEncoder(run)
    desc = f"encode {condition}" + ("" if scale == 1.0 else f" x{scale:.2f}")
    images = query_images(files, condition, seed, scale)
    out = [
        np.asarray(encoder.encode(im), dtype=np.float32)
        for im in progress(images, desc=desc, total=len(files), unit="frame")
    ]
    return np.stack(out)


def read_descriptor_table(path: Path) -> tuple[np.ndarray, np.ndarray]:
    t = read_table(path, "descriptors")
    ids = t.column("image_id").to_numpy().astype(np.int64)
    flat = t.column("descriptor").combine_chunks().flatten().to_numpy(zero_copy_only=False)
    return ids, np.ascontiguousarray(flat.reshape(ids.size, -1) if ids.size else flat.reshape(0, 0), np.float32)


def query_descriptors(
    md: MapData, stream_dir: Path, n_frames: int, files: list[str], condition: str, seed: int, pyramid: int = 1
) -> np.ndarray:
    """Query descriptors of a stream under a condition: [F x D], or [F x S x D] for a query
    pyramid of S = ``pyramid`` > 1 scales (:func:`query_scales`), each cached on its own.

    A stream may ship ``descriptors.parquet`` (table 'descriptors', image_id = frame row), used
    as-is for the condition 'clean' (e.g. descriptors of an external VPR model that also made
    the map; no pyramid). Otherwise frames are perturbed, shrunk to the scale, encoded with the
    map's encoder and cached in ``RUN/localization/queries/<stream>-<condition>[-x<scale>].parquet``
    so baselines and ablations reuse them.
    """
    scales = query_scales(pyramid)
    if len(scales) > 1:
        return np.stack(
            [_query_descriptors_at(md, stream_dir, n_frames, files, condition, seed, s) for s in scales], axis=1
        )
    return _query_descriptors_at(md, stream_dir, n_frames, files, condition, seed, 1.0)


def _query_descriptors_at(
    md: MapData, stream_dir: Path, n_frames: int, files: list[str], condition: str, seed: int, scale: float
) -> np.ndarray:
    """Query descriptors [F x D] of a stream under a condition at one scale (see :func:`query_descriptors`)."""
    stream_dir = Path(stream_dir)
    shipped = stream_dir / "descriptors.parquet"
    if condition == "clean" and shipped.is_file():
        if scale != 1.0:
            raise UserError(shipped, "a stream that ships its descriptors has no query pyramid (query_pyramid = 1)")
        ids, q = read_descriptor_table(shipped)
        if ids.size != n_frames or not np.array_equal(np.sort(ids), np.arange(n_frames)):
            raise UserError(shipped, f"holds {ids.size} rows, expected one per frame (0..{n_frames - 1})")
        q = q[np.argsort(ids)]
        source = shipped
    else:
        frames_fp = file_fingerprint(stream_dir / "frames.parquet")
        suffix = "" if scale == 1.0 else f"-x{scale:.3f}"
        cache = md.run.localization_dir / "queries" / f"{stream_dir.name}-{condition}{suffix}.parquet"
        # scale 1 keeps the hash the single-scale cache always had, so existing caches stay valid
        chash = config_hash("query-descriptors", condition, seed, *([] if scale == 1.0 else [round(scale, 6)]))
        vocab_fp = file_fingerprint(md.run.vocabulary) if md.run.vocabulary.is_file() else ""
        fp = fingerprint(frames_fp, md.descriptors_fp, vocab_fp)
        # Replays of one stream + condition (one per method, run in parallel by the workflow) share
        # the encoding: the first takes an exclusive lock and encodes, the others wait on the lock
        # and then read its cache instead of encoding the same frames again.
        with file_lock(cache.with_suffix(".lock")):
            if is_fresh(cache, chash, fp):
                _, q = read_descriptor_table(cache)
            else:
                paths = frame_paths(stream_dir, files)
                q = _encode_frames(md.run, paths, condition, seed, scale)
                write_table(
                    cache,
                    "descriptors",
                    {"image_id": np.arange(n_frames, dtype=np.int32), "descriptor": q},
                    vector_dim=q.shape[1],
                    config_hash=chash,
                    input_fingerprint=fp,
                    extra={"stream": str(stream_dir), "condition": condition, "scale": scale},
                )
        source = cache
    if q.ndim != 2 or q.shape[1] != md.descriptors.shape[1]:
        raise UserError(
            source, f"query descriptors have {q.shape[-1]} dims but the map's have {md.descriptors.shape[1]}"
        )
    return q
