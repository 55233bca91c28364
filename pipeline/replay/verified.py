"""Verified likelihood: the frame's nearest map vertices re-scored by geometric verification.

Our addition to the paper's BPL (off by default; methods ``bpl-verify`` and ``vpr-verify``,
``LocalizeConfig.verify_top = M > 0``). The global descriptor alone cannot tell a node's photo
from the one taken a step further along when the query is a magnified crop
(docs/localization.md, "Verified likelihood"). The map already holds what can: the local
features RAVEL verified its edges with. For every query frame:

1. the M map vertices nearest to the frame's global descriptor (scale 1) are the candidates;
2. the frame's local features are extracted at the scales :data:`VERIFY_SCALES` (1, 2^-1/2, 1/2
   of its size: a magnified crop shrunk back to the map photo's scale matches it best) and
   matched to each candidate's stored features with the map's own matcher and robust model
   (:func:`pipeline.mapping.matching.match_pair`); a candidate's count is its best over the scales;
3. candidate i gets the log-likelihood bonus ``verify_weight * n_i / max(n_max, verify_min_inliers)``
   (n_max: the frame's best count), every other vertex none (:func:`log_bonus`).

The counts depend on the map, the stream, the condition and the seed only, not on the filter's
state, so they are computed once per stream and condition and cached in
``RUN/localization/queries/<stream>-<condition>-verify<M>.parquet`` (table 'verified_queries':
frame, candidates [M] vertex image ids, inliers [M]) for every method that uses them.

Guided verification (``verify_guided = G > 0``, method ``bpl-verify-guided``; BPL only): the
descriptor's M nearest can miss the true place when the descriptor is what fails (a magnified
crop). The filter knows where the robot probably is, so before each update the G vertices its
prediction ``b_{t-1} T`` ranks highest are verified too, where the M nearest do not hold them,
and the frame's bonus is computed over all its candidates. Which vertices those are depends on
the filter's state, but a count depends only on the frame and the vertex, so the added counts
are cached per frame and vertex in ``<stream>-<condition>-verify-extra.parquet`` (same table)
and grow with each method or setting that asks for new ones. When the M nearest's counts are not
cached yet, the guided replay computes them too, from the features it extracts for the frame
anyway, and writes their cache for ``bpl-verify`` / ``vpr-verify`` (one extraction a frame, not two).
"""

from __future__ import annotations

import hashlib
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.artifacts import file_fingerprint, fingerprint, is_fresh, read_meta, read_table, write_table
from pipeline.config import config_hash
from pipeline.errors import UserError
from pipeline.locks import file_lock
from pipeline.log import progress
from pipeline.replay.queries import shrink

if TYPE_CHECKING:
    from collections.abc import Callable

    from pipeline.config import BuildConfig, LocalizeConfig
    from pipeline.mapping.features.store import LocalFeatures
    from pipeline.replay.bpl import BPLFilter
    from pipeline.replay.mapdata import MapData

__all__ = [
    "VERIFY_SCALES",
    "GuidedVerification",
    "log_bonus",
    "nearest_candidates",
    "verified_bonus",
    "verified_inliers",
]

log = logging.getLogger(__name__)

VERIFY_SCALES: tuple[float, ...] = (1.0, 2.0**-0.5, 0.5)  # query scales matched against each candidate


def log_bonus(inliers: np.ndarray, weight: float, min_inliers: int) -> np.ndarray:
    """Log-likelihood bonus [.. x M] of candidates with verified ``inliers`` [.. x M] (one row per
    frame): ``weight * n_i / max(n_max, min_inliers)``, so the frame's best-verified candidate
    gains ``weight`` when it has at least ``min_inliers`` inliers, and a frame whose candidates
    all verify poorly moves the likelihood little."""
    n = np.asarray(inliers, dtype=np.float64)
    if weight < 0:
        raise UserError("localize.verify_weight", f"must be >= 0, got {weight}")
    if min_inliers < 1:
        raise UserError("localize.verify_min_inliers", f"must be >= 1, got {min_inliers}")
    ref = np.maximum(n.max(axis=-1, keepdims=True) if n.size else n, float(min_inliers))
    return weight * n / ref


def nearest_candidates(queries: np.ndarray, md: MapData, top: int, distance: str) -> np.ndarray:
    """[F x M] vertex indices: the ``top`` map vertices nearest to each frame's scale-1 descriptor
    (``queries`` [F x D], or [F x S x D] for a query pyramid, whose first scale is 1), nearest first."""
    from pipeline.replay.likelihood import distances_to

    q = np.asarray(queries, dtype=np.float32)
    q = q[:, 0] if q.ndim == 3 else q
    m = min(int(top), md.n)
    z = md.descriptors
    sq = np.einsum("ij,ij->i", z, z)
    out = np.empty((q.shape[0], m), np.int64)
    for t in range(q.shape[0]):
        d = distances_to(q[t], z, sq, distance)
        part = np.argpartition(d, m - 1)[:m] if m < md.n else np.arange(md.n)
        out[t] = part[np.lexsort((part, d[part]))]
    return out


def _map_features(md: MapData) -> tuple[BuildConfig, Callable[[int], LocalFeatures]]:
    """Reader of the stored local features of a map vertex (the run's feature store)."""
    from pipeline.mapping.descriptors.encode import run_build_config
    from pipeline.mapping.matching import feature_store
    from pipeline.mapping.verify import load_image_table

    cfg = run_build_config(md.run)
    store = feature_store(cfg, md.run.features_dir)
    table = load_image_table(md.run).set_index("image_id")
    cache: dict[int, LocalFeatures] = {}

    def read(v: int) -> LocalFeatures:
        if v not in cache:
            image_id = int(md.vertex_ids[v])
            sha = str(table.loc[image_id, "sha256"])
            if not store.has(sha):
                raise UserError(store.path(sha), f"local features of map image {image_id} are missing: rebuild the map")
            cache[v] = store.read(sha)
        return cache[v]

    return cfg, read


def _frame_features(cfg: BuildConfig, rgb: np.ndarray) -> list[LocalFeatures]:
    """The local features of one perturbed frame at each of :data:`VERIFY_SCALES`."""
    from pipeline.mapping.features.extract import features_of
    from pipeline.mapping.features.image import resize_long_side

    h, w = rgb.shape[:2]
    out = []
    for s in VERIFY_SCALES:
        small = resize_long_side(np.ascontiguousarray(shrink(rgb, s)), cfg.features.resize_long_side)
        out.append(features_of(cfg.features, small, (w, h)))
    return out


def _best_inliers(
    cfg: BuildConfig, read: Callable[[int], LocalFeatures], scales: list[LocalFeatures], cand: np.ndarray
) -> np.ndarray:
    """Best inlier count over the frame's scales (:func:`_frame_features`) against each candidate."""
    from pipeline.mapping.matching import match_pair

    best = np.zeros(cand.size, np.int32)
    for feats in scales:
        for k, v in enumerate(cand.tolist()):
            best[k] = max(best[k], match_pair(cfg, feats, read(v)).inliers)
    return best


def _frame_inliers(
    cfg: BuildConfig, read: Callable[[int], LocalFeatures], rgb: np.ndarray, cand: np.ndarray
) -> np.ndarray:
    """Best inlier count over :data:`VERIFY_SCALES` of one perturbed frame against each candidate."""
    return _best_inliers(cfg, read, _frame_features(cfg, rgb), cand)


def _query_fingerprint(md: MapData, stream_dir: Path, *extra: str) -> str:
    """What a cached count depends on: the stream's frames and the map (descriptors, images, run)."""
    return fingerprint(
        file_fingerprint(Path(stream_dir) / "frames.parquet"),
        md.descriptors_fp,
        file_fingerprint(md.run.images),
        file_fingerprint(md.run.run_json),
        *extra,
    )


def _base_cache(
    md: MapData, stream_dir: Path, condition: str, seed: int, cand_ids: np.ndarray
) -> tuple[Path, str, str]:
    """Path, config hash and input fingerprint of the counts of a stream's nearest candidates."""
    m = cand_ids.shape[1]
    cache = md.run.localization_dir / "queries" / f"{Path(stream_dir).name}-{condition}-verify{m}.parquet"
    chash = config_hash("query-verify", condition, seed, m, list(VERIFY_SCALES))
    fp = _query_fingerprint(md, stream_dir, hashlib.sha256(np.ascontiguousarray(cand_ids).tobytes()).hexdigest())
    return cache, chash, fp


def _read_base(cache: Path, chash: str, fp: str, shape: tuple[int, int]) -> tuple[np.ndarray, float | None] | None:
    """The cached counts [F x M] and their seconds per frame, or None when missing or stale."""
    if not is_fresh(cache, chash, fp):
        return None
    t = read_table(cache, "verified_queries")
    flat = t.column("inliers").combine_chunks().flatten().to_numpy(zero_copy_only=False)
    seconds = read_meta(cache).get("extra", {}).get("seconds_per_frame")
    return np.asarray(flat, np.int32).reshape(shape), seconds


def _write_base(
    cache: Path,
    chash: str,
    fp: str,
    cand_ids: np.ndarray,
    inliers: np.ndarray,
    stream_dir: Path,
    condition: str,
    seconds: float,
) -> None:
    write_table(
        cache,
        "verified_queries",
        {
            "frame": np.arange(inliers.shape[0], dtype=np.int32),
            "candidates": list(cand_ids.astype(np.int32)),
            "inliers": list(inliers.astype(np.int32)),
        },
        config_hash=chash,
        input_fingerprint=fp,
        extra={
            "stream": str(stream_dir),
            "condition": condition,
            "scales": list(VERIFY_SCALES),
            "seconds_per_frame": seconds,
        },
    )


def verified_inliers(
    md: MapData, stream_dir: Path, files: list[str], condition: str, seed: int, candidates: np.ndarray
) -> tuple[np.ndarray, float | None]:
    """Inliers [F x M] of every frame against its ``candidates`` [F x M] (vertex indices), cached
    in the run (module docstring), and the seconds per frame the verification took when it ran
    (read back from the cache otherwise; None if it does not say); the frames are perturbed as the
    replay's queries are (:func:`pipeline.replay.queries.query_images`, same seed)."""
    from pipeline.replay.queries import frame_paths, query_images

    stream_dir = Path(stream_dir)
    f, m = candidates.shape
    cand_ids = md.vertex_ids[candidates].astype(np.int64)
    cache, chash, fp = _base_cache(md, stream_dir, condition, seed, cand_ids)
    with file_lock(cache.with_suffix(".lock")):
        cached = _read_base(cache, chash, fp, (f, m))
        if cached is not None:
            return cached
        paths = frame_paths(stream_dir, files)
        cfg, read = _map_features(md)
        out = np.zeros((f, m), np.int32)
        start = time.perf_counter()
        images = query_images(paths, condition, seed)
        for t, rgb in enumerate(progress(images, desc=f"verify {condition}", total=f, unit="frame")):
            out[t] = _frame_inliers(cfg, read, rgb, candidates[t])
        seconds = (time.perf_counter() - start) / max(f, 1)
        _write_base(cache, chash, fp, cand_ids, out, stream_dir, condition, seconds)
        log.info("verified %d frames x %d candidates (%s, %s): %.2f s/frame", f, m, stream_dir.name, condition, seconds)
    return out, seconds


def verified_bonus(
    md: MapData, stream_dir: Path, files: list[str], condition: str, cfg: LocalizeConfig, candidates: np.ndarray
) -> tuple[np.ndarray, float | None]:
    """The log-likelihood bonus [F x M] of every frame's ``candidates`` (:func:`log_bonus` of the
    counts of :func:`verified_inliers`, cached in the run) and the verification's seconds per frame."""
    inliers, seconds = verified_inliers(md, stream_dir, files, condition, cfg.seed, candidates)
    return log_bonus(inliers, cfg.verify_weight, cfg.verify_min_inliers), seconds


class GuidedVerification:
    """The per-frame bonus of guided verification (module docstring), for ``replay(bonus_fn=...)``.

    ``candidates`` [F x M]: the descriptor's nearest vertices. Their counts are read from the
    cache of :func:`verified_inliers` when it is fresh; otherwise each frame's are computed in
    :meth:`bonus` from the same extracted features as its guided candidates (one extraction a
    frame, not two), and :meth:`save` writes that cache too once every frame has them.
    :meth:`bonus` adds the filter's G most predicted vertices that the M nearest miss, verifies
    those it has no count for, and returns the frame's bonus over all its candidates; :meth:`save`
    writes the counts added this run to the extra cache.
    """

    def __init__(
        self,
        md: MapData,
        stream_dir: Path,
        files: list[str],
        condition: str,
        cfg: LocalizeConfig,
        candidates: np.ndarray,
    ) -> None:
        from pipeline.replay.queries import frame_paths

        self.md, self.cfg, self.condition = md, cfg, condition
        self.stream_dir = Path(stream_dir)
        self.candidates = np.asarray(candidates, np.int64)
        self.paths = frame_paths(self.stream_dir, files)
        f, m = self.candidates.shape
        self._cand_ids = md.vertex_ids[self.candidates].astype(np.int64)
        self._base = _base_cache(md, self.stream_dir, condition, cfg.seed, self._cand_ids)
        with file_lock(self._base[0].with_suffix(".lock")):
            cached = _read_base(*self._base, (f, m))
        self.base_cached = cached is not None
        # the nearest's counts (-1: not yet computed) and the seconds per frame they took
        self.inliers, self.base_seconds = cached if cached is not None else (np.full((f, m), -1, np.int32), None)
        self._base_spent = 0.0
        self.cache = md.run.localization_dir / "queries" / f"{self.stream_dir.name}-{condition}-verify-extra.parquet"
        self.chash = config_hash("query-verify-extra", condition, cfg.seed, list(VERIFY_SCALES))
        self.fp = _query_fingerprint(md, self.stream_dir)
        self.known: list[dict[int, int]] = []  # per frame: vertex index -> inliers
        self._load()
        self.added = 0  # prediction candidates added to frames' candidate sets, this replay
        self.verified = 0  # of those, counts computed (not in the cache), this replay
        # time spent matching them, s (a frame's extraction counts to the nearest when it is shared)
        self.seconds = 0.0
        self._images: list[np.ndarray] | None = None
        self._features: tuple[BuildConfig, Callable[[int], LocalFeatures]] | None = None

    def _read_cache(self) -> list[dict[int, int]]:
        """The cached counts per frame (empty when the cache is missing or stale); hold the lock."""
        known: list[dict[int, int]] = [{} for _ in self.paths]
        if not is_fresh(self.cache, self.chash, self.fp):
            return known
        t = read_table(self.cache, "verified_queries").to_pydict()
        row_of = {int(v): k for k, v in enumerate(self.md.vertex_ids.tolist())}
        for f, ids, counts in zip(t["frame"], t["candidates"], t["inliers"], strict=True):
            if 0 <= f < len(known):
                known[f].update({row_of[int(i)]: int(n) for i, n in zip(ids, counts, strict=True) if int(i) in row_of})
        return known

    def _load(self) -> None:

        with file_lock(self.cache.with_suffix(".lock")):
            self.known = self._read_cache()

    def _frame(self, t: int) -> np.ndarray:
        from pipeline.replay.queries import query_images

        if self._images is None:  # one seeded draw for the whole stream, as the replay's queries
            self._images = list(query_images(self.paths, self.condition, self.cfg.seed))
        return self._images[t]

    def bonus(self, t: int, localizer: BPLFilter) -> tuple[np.ndarray, np.ndarray]:
        """Candidates and log-likelihood bonus of frame ``t``, asked just before its update."""
        near = self.candidates[t]
        top = localizer.predicted_top(self.cfg.verify_guided)
        extra = top[~np.isin(top, near)]
        todo = np.array([v for v in extra.tolist() if v not in self.known[t]], np.int64)
        need_base = bool(self.inliers[t, 0] < 0)
        if todo.size or need_base:
            if self._features is None:
                self._features = _map_features(self.md)
            cfg, read = self._features
            start = time.perf_counter()
            scales = _frame_features(cfg, self._frame(t))
            if need_base:
                self.inliers[t] = _best_inliers(cfg, read, scales, near)
                self._base_spent += time.perf_counter() - start
                start = time.perf_counter()
            if todo.size:
                counts = _best_inliers(cfg, read, scales, todo)
                self.known[t].update(zip(todo.tolist(), counts.tolist(), strict=True))
                self.verified += int(todo.size)
            self.seconds += time.perf_counter() - start
        self.added += int(extra.size)
        cand = np.concatenate([near, extra])
        n = np.concatenate([self.inliers[t], np.array([self.known[t][v] for v in extra.tolist()], np.int32)])
        return cand, log_bonus(n, self.cfg.verify_weight, self.cfg.verify_min_inliers)

    def _save_base(self) -> None:
        """Write the nearest's counts computed here to the cache of :func:`verified_inliers`, once
        every frame has them (so ``bpl-verify`` / ``vpr-verify`` reuse them)."""

        if self.base_cached or (self.inliers < 0).any():
            return
        f = self.inliers.shape[0]
        self.base_seconds = self._base_spent / max(f, 1)
        with file_lock(self._base[0].with_suffix(".lock")):
            if _read_base(*self._base, self.inliers.shape) is None:  # another replay may have written it
                _write_base(
                    *self._base, self._cand_ids, self.inliers, self.stream_dir, self.condition, self.base_seconds
                )
        self.base_cached = True
        log.info(
            "verified %d frames x %d candidates with the guided ones: %.2f s/frame",
            f,
            self.inliers.shape[1],
            self.base_seconds,
        )

    def save(self) -> None:
        """Merge the counts known now into the extra cache (another replay may have added some),
        and write the nearest's counts when this replay computed them all."""
        self._save_base()
        if not self.verified:
            return

        with file_lock(self.cache.with_suffix(".lock")):
            merged = self._read_cache()  # keep what another replay wrote meanwhile
            for f, d in enumerate(self.known):
                merged[f].update(d)
            self.known = merged
            ids = self.md.vertex_ids
            write_table(
                self.cache,
                "verified_queries",
                {
                    "frame": np.arange(len(self.known), dtype=np.int32),
                    "candidates": [np.array([int(ids[v]) for v in sorted(d)], np.int32) for d in self.known],
                    "inliers": [np.array([d[v] for v in sorted(d)], np.int32) for d in self.known],
                },
                config_hash=self.chash,
                input_fingerprint=self.fp,
                extra={"condition": self.condition, "scales": list(VERIFY_SCALES)},
            )
        log.info("guided verification: %d counts added to %s", self.verified, self.cache.name)
