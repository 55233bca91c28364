"""RAVEL stage 2: one global descriptor per accepted image, and the matching query encoder.

``main(cfg, run)`` writes ``RUN/descriptors.parquet`` (table ``descriptors``: ``image_id``,
``descriptor`` fixed_size_list<float32>[D], unit L2 norm) with one row per ``status == 'ok'``
image, duplicates included (they share the stored features of the content they duplicate).

Encoders (``descriptors.encoder``):

* ``vlad`` (default): VLAD over the stored local features (:mod:`pipeline.mapping.descriptors.vlad`). The
  vocabulary ``RUN/vocabulary.npy`` is fitted once and then REUSED while its key (features hash +
  vocabulary settings) matches, so the descriptors of a nightly growing collection stay comparable
  from one night to the next; only a config change refits it.
* ``checkpoint``: a user VPR checkpoint (:mod:`pipeline.mapping.descriptors.checkpoint`). The network
  encoders read the images themselves and ignore ``pca_dim`` (PCA-whitening is part of VLAD only).
* ``cnn-gem``: torchvision CNN + GeM (:mod:`pipeline.mapping.descriptors.cnn`), random weights unless
  ``descriptors.checkpoint`` names a local torchvision state dict.

:class:`QueryEncoder` rebuilds the encoder of an existing run from ``run.json`` so that stream
frames are described exactly as the map images were.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.config import BuildConfig, Encoder, from_dict, to_dict
from pipeline.errors import UserError
from pipeline.mapping.features import features_hash
from pipeline.mapping.features.image import load_image, resize_long_side
from pipeline.mapping.features.store import FeatureStore, as_stored

from .vlad import Vocabulary, fit_pca, fit_vocabulary, l2_normalise, sample_indices
from .whiten import fit_sample

if TYPE_CHECKING:
    from pipeline.artifacts import RunLayout

__all__ = ["QueryEncoder", "descriptors_hash", "encode_collection", "main", "vocabulary_key"]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------- hashes
def vocabulary_key(cfg: BuildConfig) -> str:
    """Key of the VLAD vocabulary: the features hash and the settings that shape the vocabulary."""
    from pipeline.config import ALGORITHM_VERSIONS, config_hash

    d = cfg.descriptors
    return config_hash(
        "vlad-vocabulary",
        ALGORITHM_VERSIONS["descriptors"],
        features_hash(cfg.features),
        d.vocabulary_size,
        d.kmeans_iterations,
        d.kmeans_max_points,
        d.pca_dim,
        d.seed,
        *([d.pca_max_images] if d.pca_dim > 0 else []),  # keeps the keys of runs without PCA
    )


def descriptors_hash(cfg: BuildConfig) -> str:
    """Config hash of the descriptors table: encoder settings (+ features hash for VLAD)."""
    from pipeline.config import ALGORITHM_VERSIONS, config_hash

    d = to_dict(cfg.descriptors)
    if cfg.descriptors.encoder == Encoder.VLAD:
        for unused in ("checkpoint", "cnn_arch", "image_size"):
            d.pop(unused, None)
        if not cfg.descriptors.pca_dim:
            d.pop("pca_max_images", None)  # no PCA: the hash of runs from before the field existed
        return config_hash("descriptors", ALGORITHM_VERSIONS["descriptors"], d, features_hash(cfg.features))
    for unused in ("vocabulary_size", "kmeans_iterations", "kmeans_max_points", "pca_dim", "pca_max_images"):
        d.pop(unused, None)
    return config_hash("descriptors", ALGORITHM_VERSIONS["descriptors"], d)


# ------------------------------------------------------------------------------------- encoders
def _rgb3(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[..., None], 3, axis=2)
    if rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
        raise ValueError(f"expected an H x W x 3 image, got shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise ValueError(f"expected uint8 pixels, got {rgb.dtype}")
    return np.ascontiguousarray(rgb[..., :3])


class _VladQuery:
    """VLAD of freshly extracted local features, with the run's vocabulary."""

    def __init__(self, cfg: BuildConfig, vocabulary: Vocabulary) -> None:
        self.cfg = cfg
        self.vocabulary = vocabulary
        self.dim = vocabulary.dim

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        from pipeline.mapping.features.extract import extract

        image = resize_long_side(_rgb3(rgb), self.cfg.features.resize_long_side)
        _, _, desc = extract(self.cfg.features, image)
        # at the precision the feature store keeps, so a map image encodes as the stage encoded it
        return self.vocabulary.encode(as_stored(desc))


def _net_encoder(cfg: BuildConfig) -> Any:
    """The CNN/checkpoint encoder of ``cfg`` (a :class:`~pipeline.mapping.descriptors.cnn.NetEncoder`)."""
    from .checkpoint import load_checkpoint
    from .cnn import NetEncoder, build_cnn_gem

    if cfg.descriptors.encoder == Encoder.CHECKPOINT:
        if not cfg.descriptors.checkpoint:
            raise UserError("descriptors.checkpoint", "encoder 'checkpoint' needs the path of a checkpoint file")
        model, meta = load_checkpoint(cfg.descriptors.checkpoint)
        return NetEncoder(model, image_size=int(meta["image_size"]), device=cfg.features.device, **meta["norm"])
    model = build_cnn_gem(
        cfg.descriptors.cnn_arch, weights=cfg.descriptors.checkpoint or None, seed=cfg.descriptors.seed
    )
    return NetEncoder(model, image_size=cfg.descriptors.image_size, device=cfg.features.device)


def run_build_config(run: RunLayout) -> BuildConfig:
    """The build config a run was made with (``run.json``, key ``config``)."""
    info = run.run_info()
    if "config" not in info:
        raise UserError(run.run_json, "has no 'config' entry: not written by 'build'")
    return from_dict(BuildConfig, info["config"], "run.json config")


class QueryEncoder:
    """Global descriptors for new images (stream frames), consistent with a built map.

    Reads the build config from ``run.json`` (key ``config``) and, for VLAD, the run's vocabulary;
    ``encode(rgb [H x W x 3] uint8) -> [D] float32`` applies the same resizing, extractor and
    normalisation as the map. ``dim`` is D.
    """

    def __init__(self, run: RunLayout | str | Path) -> None:
        from pipeline.artifacts import RunLayout

        self.run = run if isinstance(run, RunLayout) else RunLayout(Path(run))
        self.cfg: BuildConfig = run_build_config(self.run)
        if self.cfg.descriptors.encoder == Encoder.VLAD:
            vocabulary = Vocabulary.load(self.run.vocabulary, vocabulary_key(self.cfg))
            if vocabulary is None:
                raise UserError(
                    self.run.vocabulary, "missing or fitted for other settings: run 'build' to (re)create it"
                )
            self._impl: Any = _VladQuery(self.cfg, vocabulary)
        else:
            self._impl = _net_encoder(self.cfg)
        self.dim: int = int(self._impl.dim)

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        """Descriptor ``[D] float32`` (unit norm) of one RGB image ``[H x W x 3] uint8`` of any size."""
        return self._impl.encode(rgb)

    def encode_many(self, rgbs: Sequence[np.ndarray]) -> np.ndarray:
        """Descriptors ``[N x D] float32`` of a list of RGB images."""
        out = np.zeros((len(rgbs), self.dim), dtype=np.float32)
        for i, rgb in enumerate(rgbs):
            out[i] = self.encode(rgb)
        return out


def encode_collection(cfg: BuildConfig, rgbs: Sequence[np.ndarray]) -> tuple[np.ndarray, Vocabulary | None]:
    """Describe an in-memory collection on its own (tests, simulations): ``([N x D] float32, vocabulary)``.

    For VLAD the vocabulary (and PCA) is fitted on these images, as ``main`` would; for the network
    encoders the returned vocabulary is None.
    """
    if cfg.descriptors.encoder != Encoder.VLAD:
        enc = _net_encoder(cfg)
        return np.stack([enc.encode(_rgb3(r)) for r in rgbs]) if len(rgbs) else np.zeros((0, enc.dim)), None
    from pipeline.mapping.features.extract import extract

    descs = [
        as_stored(extract(cfg.features, resize_long_side(_rgb3(r), cfg.features.resize_long_side))[2]) for r in rgbs
    ]
    vocabulary = _fit(cfg, descs, counts=[len(d) for d in descs], info={"source": "in-memory collection"})
    return _encode_vlad(vocabulary, descs), vocabulary


# -------------------------------------------------------------------------------------- VLAD fit
def _fit(
    cfg: BuildConfig, descs: Sequence[np.ndarray] | Any, counts: Sequence[int], info: dict[str, Any]
) -> Vocabulary:
    """Fit centroids (and PCA) from per-image descriptors; ``descs`` is indexable by image position."""
    d = cfg.descriptors
    picks = sample_indices(counts, d.kmeans_max_points, d.seed)
    sample = [descs[i][rows] for i, rows in enumerate(picks) if len(rows)]
    points = np.concatenate(sample) if sample else np.zeros((0, 128), np.float32)
    t0 = time.perf_counter()
    centroids = fit_vocabulary(points, d.vocabulary_size, d.kmeans_iterations, d.seed)
    log.info(
        "VLAD vocabulary: %d words from %d local descriptors of %d images (%.2f s)",
        d.vocabulary_size,
        len(points),
        sum(1 for c in counts if c),
        time.perf_counter() - t0,
    )
    vocabulary = Vocabulary(
        centroids=centroids,
        key=vocabulary_key(cfg),
        info={
            **info,
            "features_hash": features_hash(cfg.features),
            "descriptors_config": to_dict(d),
            "num_points": len(points),
            "num_images": sum(1 for c in counts if c),
        },
    )
    if d.pca_dim > 0:
        fit_rows = fit_sample(len(counts), d.pca_max_images, d.seed)  # a seeded sample for large collections
        raw = np.stack([vocabulary.raw(descs[i]) for i in fit_rows if counts[i]])
        vocabulary.pca = fit_pca(raw, d.pca_dim)
        log.info("PCA-whitening %d -> %d dims fitted on %d images", raw.shape[1], d.pca_dim, len(raw))
    return vocabulary


def _encode_vlad(vocabulary: Vocabulary, descs: Sequence[np.ndarray]) -> np.ndarray:
    if not descs:
        return np.zeros((0, vocabulary.dim), np.float32)
    raw = np.stack([vocabulary.raw(x) for x in descs])
    return vocabulary.finish(raw, np.array([len(x) == 0 for x in descs]))


class _StoreDescriptors:
    """Lazy per-image local descriptors from the feature store (a sequence indexed like ``shas``)."""

    def __init__(self, store: FeatureStore, shas: list[str]) -> None:
        self.store = store
        self.shas = shas

    def __len__(self) -> int:
        return len(self.shas)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.store.read(self.shas[i]).descriptors


# -------------------------------------------------------------------------------------- the stage
def _vocabulary_fingerprint(run: RunLayout) -> str:
    from pipeline.artifacts import file_fingerprint

    npy, _, pca = Vocabulary.paths(run.vocabulary)
    return ",".join(file_fingerprint(p) if p.is_file() else "-" for p in (npy, pca))


def _select_vocabulary(
    cfg: BuildConfig, run: RunLayout, store: FeatureStore, unique: list[str], decision: Any
) -> Vocabulary:
    """The vocabulary this build encodes with (:mod:`pipeline.mapping.pinning`): the pinned one,
    the RUN's existing one (fitted by its first build), or a new fit on ``unique`` (distinct
    contents in path order) when there is none or the calibration is recomputed with a new
    vocabulary (``--recalibrate``, growth). A fit records the digest of the contents it saw, so a
    rerun of a killed recalibrating build reuses it instead of fitting again."""
    import shutil

    from pipeline.artifacts import fingerprint
    from pipeline.mapping import pinning

    key = vocabulary_key(cfg)
    if decision.action == pinning.PINNED and (run.calibration_pin / "vocabulary.npy").is_file():
        src = run.calibration_pin / "vocabulary.npy"
        if pinning.vocabulary_digest(src) != pinning.vocabulary_digest(run.vocabulary):
            for f in Vocabulary.paths(run.vocabulary):
                f.unlink(missing_ok=True)
            for f in pinning.vocabulary_files(src):
                shutil.copyfile(f, run.root / f.name)
        vocabulary = Vocabulary.load(run.vocabulary, key)
        if vocabulary is None:
            raise UserError(src, "the pinned vocabulary was fitted for other feature or descriptor settings")
        log.info("VLAD vocabulary: the pinned one (%s)", decision.reason)
        return vocabulary
    vocabulary = Vocabulary.load(run.vocabulary, key)
    if not decision.refit_vocabulary and vocabulary is not None:
        log.info("VLAD vocabulary kept (%s, key %s); calibration %s", run.vocabulary, key, decision.reason)
        return vocabulary
    seen = fingerprint(sorted(unique))
    if vocabulary is not None and vocabulary.info.get("fitted_on_contents") == seen:
        log.info("VLAD vocabulary reused: fitted on exactly these %d images", len(unique))
        return vocabulary
    log.info("VLAD vocabulary: fitting (%s)", decision.reason)
    counts = [store.num_keypoints(sha) for sha in unique]
    vocabulary = _fit(
        cfg, _StoreDescriptors(store, unique), counts, info={"fitted_on": "collection", "fitted_on_contents": seen}
    )
    vocabulary.save(run.vocabulary)
    return vocabulary


def _previous_rows(run: RunLayout, cfg_hash: str, encoder_fp: str) -> dict[str, np.ndarray]:
    """sha256 -> stored descriptor of the last descriptors.parquet, when it was computed with the
    same settings and the same vocabulary/checkpoint (else empty: everything is encoded again)."""
    from pipeline import artifacts

    if not run.descriptors.is_file():
        return {}
    try:
        meta = artifacts.read_meta(run.descriptors)
        extra = meta.get("extra", {})
        if meta.get("config_hash") != cfg_hash or extra.get("encoder_fingerprint") != encoder_fp:
            return {}
        shas = extra.get("row_sha256")
        if not isinstance(shas, list):
            return {}
        t = artifacts.read_table(run.descriptors, "descriptors")
    except UserError:
        return {}
    col = t.column("descriptor").combine_chunks()
    if len(shas) != len(col):
        return {}
    dim = col.type.list_size
    x = np.asarray(col.flatten().to_numpy(zero_copy_only=False), np.float32).reshape(len(col), dim)
    return {sha: x[k] for k, sha in enumerate(shas)}


def main(cfg: BuildConfig, run: RunLayout) -> Path:
    """Write ``run.descriptors`` for every accepted image of ``run``; returns its path (skips when fresh).

    Incremental: descriptors of contents the last table already holds (same settings, same
    vocabulary or checkpoint) are copied; only new contents are encoded.
    """
    import pyarrow as pa

    from pipeline import artifacts
    from pipeline.log import progress
    from pipeline.mapping.faults import fault_point

    images = artifacts.read_table(run.images, "images").to_pydict()
    rows = [
        (int(i), sha, path)
        for i, sha, path, status in zip(images["image_id"], images["sha256"], images["path"], images["status"])
        if status == "ok"
    ]
    rows.sort()
    encoder = Encoder(cfg.descriptors.encoder)
    cfg_hash = descriptors_hash(cfg)
    store = FeatureStore(run.features_dir, features_hash(cfg.features))
    unique = list(dict.fromkeys(sha for _, sha, _ in sorted(rows, key=lambda r: r[2])))  # distinct, path order
    vocabulary: Vocabulary | None = None
    shared = None
    if encoder == Encoder.VLAD:
        from pipeline.mapping import pinning
        from pipeline.mapping.calibrate import calibration_hash

        missing = [sha for sha in unique if not store.has(sha)]
        if missing:
            raise UserError(store.root, f"no local features for {len(missing)} image(s): run the features stage first")
        decision = pinning.decide(cfg, run, calibration_hash(cfg))
        # another run of one feature cache described exactly these images with these settings: copy
        # (not when a pin or a refit decides the vocabulary)
        shared = _shared_entry(run, cfg_hash, rows)
        if (
            shared is not None
            and decision.action != pinning.PINNED
            and not decision.refit_vocabulary
            and not run.descriptors.is_file()
            and _copy_from_shared(shared, run)
        ):
            log.info("descriptors: copied from the shared cache %s (same config and images)", shared)
        vocabulary = _select_vocabulary(cfg, run, store, unique, decision)

    def input_fp() -> str:
        parts: list[Any] = [artifacts.file_fingerprint(run.images)]
        if encoder == Encoder.VLAD:
            parts.append(_vocabulary_fingerprint(run))
        elif cfg.descriptors.checkpoint and Path(cfg.descriptors.checkpoint).is_file():
            parts.append(artifacts.file_fingerprint(cfg.descriptors.checkpoint))
        return artifacts.fingerprint(*parts)

    if artifacts.is_fresh(run.descriptors, cfg_hash, input_fp()):
        log.info("descriptors: up to date (%s)", run.descriptors)
        return Path(run.descriptors)

    encoder_fp = _encoder_fingerprint(cfg, run)
    known = _previous_rows(run, cfg_hash, encoder_fp)
    todo = [sha for sha in unique if sha not in known]
    ids = np.array([r[0] for r in rows], dtype=np.int32)
    t0 = time.perf_counter()
    extra: dict[str, Any] = {"encoder": encoder.value}
    fresh: dict[str, np.ndarray] = {}
    if encoder == Encoder.VLAD:
        assert vocabulary is not None
        empty = 0
        for sha in progress(todo, desc="descriptors", total=len(todo), unit="img"):
            fault_point("describe")
            desc = store.read(sha).descriptors
            empty += len(desc) == 0
            fresh[sha] = vocabulary.encode(desc)
        if empty:
            log.warning("descriptors: %d image(s) without keypoints got the fixed fallback descriptor", empty)
        dim = vocabulary.dim
        extra.update({"vocabulary_key": vocabulary_key(cfg), "empty_images": int(empty)})
    else:
        net = _net_encoder(cfg)
        root = run.images_root()
        first_path = {}
        for _, sha, path in rows:
            first_path.setdefault(sha, path)
        for sha in progress(todo, desc="descriptors", total=len(todo), unit="img"):
            fault_point("describe")
            rgb, _ = load_image(root / first_path[sha], 0)
            fresh[sha] = net.encode(rgb)
        dim = net.dim
        extra.update({"checkpoint": cfg.descriptors.checkpoint, "arch": cfg.descriptors.cnn_arch})
    if fresh:  # each row is normalised on its own: a reused row is bit-identical to a recomputed one
        normed = l2_normalise(np.stack([fresh[sha] for sha in todo]))
        fresh = {sha: normed[k] for k, sha in enumerate(todo)}
    by_sha = {**known, **fresh}
    matrix = np.stack([by_sha[sha] for _, sha, _ in rows]) if rows else np.zeros((0, dim), np.float32)
    dim = int(matrix.shape[1])
    elapsed = time.perf_counter() - t0
    log.info(
        "descriptors: %d images, D = %d; %d contents encoded (%.4f s/image), %d reused",
        len(rows),
        dim,
        len(todo),
        elapsed / max(len(todo), 1),
        len(unique) - len(todo),
    )
    table = pa.table(
        {
            "image_id": pa.array(ids, pa.int32()),
            "descriptor": pa.FixedSizeListArray.from_arrays(pa.array(matrix.reshape(-1), pa.float32()), dim),
        }
    )
    extra.update(
        dim=dim,
        encoder_fingerprint=encoder_fp,
        row_sha256=[sha for _, sha, _ in rows],
        encoded=len(todo),
        reused=len(unique) - len(todo),
    )
    artifacts.write_table(
        run.descriptors, "descriptors", table, config_hash=cfg_hash, input_fingerprint=input_fp(), extra=extra
    )
    if shared is not None:
        _publish_to_shared(run, shared)
    return Path(run.descriptors)


def _encoder_fingerprint(cfg: BuildConfig, run: RunLayout) -> str:
    """What a stored descriptor depends on besides the settings: the vocabulary's bytes (VLAD) or
    the checkpoint file's (network encoders)."""
    from pipeline.artifacts import file_fingerprint

    if Encoder(cfg.descriptors.encoder) == Encoder.VLAD:
        return _vocabulary_fingerprint(run)
    ck = cfg.descriptors.checkpoint
    return file_fingerprint(ck) if ck and Path(ck).is_file() else "-"


# VLAD vocabulary + descriptors shared by the runs of one feature cache (every method of a benchmark
# on one world encodes the same images with the same vocabulary). Only when RUN/features is a link
# to a shared store (``build --feature-cache DIR``): the entry is DIR/vlad/<key>/, key = hash of the
# descriptors config, the images table's fingerprint and the (image_id, sha256) list, so a run reuses
# an entry only for exactly its own images and settings; a copied table still has to pass the
# stage's own freshness check, else the stage computes as usual.
def _shared_entry(run: RunLayout, cfg_hash: str, rows: list[tuple[int, str, str]]) -> Path | None:
    from pipeline.artifacts import file_fingerprint, fingerprint

    if not run.features_dir.is_symlink():
        return None
    key = fingerprint(cfg_hash, file_fingerprint(run.images), [(i, sha) for i, sha, _ in rows])
    return run.features_dir.resolve() / "vlad" / key


def _shareable(run: RunLayout) -> list[Path]:
    """The run's files an entry holds, under the same names: the descriptors table and the vocabulary's files."""
    return [Path(run.descriptors), *Vocabulary.paths(run.vocabulary)]


def _copy_from_shared(entry: Path, run: RunLayout) -> bool:
    import shutil

    if not (entry / run.descriptors.name).is_file():
        return False
    for dst in _shareable(run):
        if (entry / dst.name).is_file():
            shutil.copyfile(entry / dst.name, dst)
    return True


def _publish_to_shared(run: RunLayout, entry: Path) -> None:
    """Copy this run's vocabulary and descriptors into ``entry`` (a temporary folder renamed into place)."""
    import shutil
    import tempfile

    if entry.exists():
        return
    entry.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=entry.parent, prefix=".tmp-"))
    try:
        for src in _shareable(run):
            if src.is_file():
                shutil.copyfile(src, tmp / src.name)
        os.replace(tmp, entry)
    except OSError:  # another run published the same entry first
        shutil.rmtree(tmp, ignore_errors=True)
