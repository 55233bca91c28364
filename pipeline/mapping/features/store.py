"""Local-feature store: computed once per image content, read one image at a time by every later stage.

Layout: ``RUN/features/<features_config_hash>/shards/<uuid>.arrow``: packed shards, each an Arrow
IPC file (``pyarrow.ipc``, no pickles) of up to :data:`SHARD_IMAGES` images with **one record
batch per image**, so a reader memory-maps the shard and decodes just the batch it needs. The
shard's schema metadata lists the SHA-256 of its images in batch order (key ``sha256``, a JSON
list): opening a store reads only those lists to know where every image is. Keying on the image
content and on the feature config hash makes re-runs on a grown archive extract only the new
images, and a changed extractor setting never reads stale features. A shard is written to a
temporary name and renamed into place, so concurrent writers (Snakemake jobs sharing one
``--feature-cache``) never see half a shard; an image two writers both extracted is read from the
first shard that holds it.

Why Arrow shards and not one ``.npz`` per image (the layout before features version 2): at 10^5 -
10^6 photos, one file per image is 10^5 - 10^6 files and float32 descriptors are ~520 KB per
ALIKED image; shards of 256 images are 4 files per 1,000 images and float16 descriptors ~268 KB
(reports/bench/store.md). HDF5 (hloc's choice) is not in the locked environment and does not
take concurrent writers; Arrow IPC is, and does.

Columns of each one-row batch:

=============== ================== =========================================================
column          type               meaning
=============== ================== =========================================================
sha256          string             content hash of the image (the key)
keypoints       list<float32> 2M   (x, y) pairs in pixels of the ORIGINAL image (EXIF-oriented),
                                   centre of the top-left pixel at (0.5, 0.5) as in COLMAP
scores          list<float32> M    detector score (SIFT: scale)
descriptors     list<float16> M*D  local descriptors, row-major (ALIKED/DISK/SIFT D = 128);
                                   read back as float32 [M x D]
dim             int32              D
image_w/_h      int32              size of the original image, px
feature_w/_h    int32              size of the resized image the extractor saw, px
extractor       string             extractor name, e.g. 'aliked'
=============== ================== =========================================================
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from pipeline.config import ALGORITHM_VERSIONS, BuildConfig, FeaturesConfig, config_hash, to_dict

if TYPE_CHECKING:
    from pipeline.artifacts import RunLayout

__all__ = ["SHARD_IMAGES", "FeatureStore", "LocalFeatures", "as_stored", "features_hash", "open_store"]

SHARD_IMAGES = 256  # images per shard written by an extraction (a killed one redoes at most this many), count
OPEN_SHARDS = 64  # memory-mapped shards a store keeps open at once (least recently used closed first), count

_SCHEMA = pa.schema(
    [
        ("sha256", pa.string()),
        ("keypoints", pa.list_(pa.float32())),
        ("scores", pa.list_(pa.float32())),
        ("descriptors", pa.list_(pa.float16())),
        ("dim", pa.int32()),
        ("image_w", pa.int32()),
        ("image_h", pa.int32()),
        ("feature_w", pa.int32()),
        ("feature_h", pa.int32()),
        ("extractor", pa.string()),
    ]
)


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


def _one_list(values: np.ndarray) -> pa.ListArray:
    """A one-row list column over the contiguous float16/float32 ``values``, wrapping their buffer
    (``pa.array`` converts float16 element by element: 10x the cost of the whole write)."""
    kind = pa.float16() if values.dtype == np.float16 else pa.float32()
    flat = pa.Array.from_buffers(kind, values.size, [None, pa.py_buffer(np.ascontiguousarray(values))])
    return pa.ListArray.from_arrays(pa.array([0, values.size], pa.int32()), flat)


def as_stored(descriptors: np.ndarray) -> np.ndarray:
    """Local descriptors at the precision the store keeps them (float16), as float32 again: what a
    reader of the store gets for them. Query encoders use it so that a map image described from
    scratch gets the descriptor the ``describe`` stage gave it from the store."""
    return np.asarray(descriptors, np.float32).astype(np.float16).astype(np.float32)


def _batch(sha256: str, feats: LocalFeatures) -> pa.RecordBatch:
    m = len(feats.keypoints)
    desc = _as_matrix(feats.descriptors, m)
    columns = [
        pa.array([sha256]),
        _one_list(np.ascontiguousarray(feats.keypoints, np.float32).reshape(-1)),
        _one_list(np.ascontiguousarray(feats.scores, np.float32).reshape(-1)),
        _one_list(desc.astype(np.float16).reshape(-1)),
        pa.array([desc.shape[1]], pa.int32()),
        *(pa.array([int(v)], pa.int32()) for v in (*feats.image_size, *feats.feature_size)),
        pa.array([str(feats.extractor)]),
    ]
    return pa.RecordBatch.from_arrays(columns, schema=_SCHEMA)


def _shard_contents(shard: Path) -> list[str]:
    """The SHA-256 of a shard's images in batch order, from its schema metadata (no batch is read)."""
    with pa.memory_map(str(shard)) as source:
        meta = pa.ipc.open_file(source).schema.metadata or {}
    return json.loads(meta.get(b"sha256", b"[]"))


def _values(column: pa.Array) -> np.ndarray:
    """The values of a one-row list column as a numpy array."""
    return column.values.to_numpy(zero_copy_only=False)


class FeatureStore:
    """Content-addressed packed shards of :class:`LocalFeatures` for one feature config.

    ``write`` stores one image (a shard of its own) unless it runs inside :meth:`batch`, which
    packs up to :data:`SHARD_IMAGES` images per shard. ``has`` / ``read`` / ``read_keypoints`` /
    ``num_keypoints`` read one image (at most ``open_shards`` shards stay memory-mapped); the index of where each image is comes from the shards' metadata, read on
    first use and again when an image is not found (another process may have added a shard).
    """

    def __init__(
        self,
        features_dir: str | Path,
        config_hash: str,
        shard_images: int = SHARD_IMAGES,
        open_shards: int = OPEN_SHARDS,
    ) -> None:
        self.root = Path(features_dir) / config_hash
        self.config_hash = config_hash
        self.shard_images = max(1, int(shard_images))
        self.open_shards = max(1, int(open_shards))  # a mapped shard's pages count in the RSS once read
        self._index: dict[str, tuple[Path, int]] | None = None
        self._loaded: tuple[int | None, int] = (None, 0)  # shards folder mtime and time of the index read
        self._pending: list[tuple[str, LocalFeatures]] | None = None
        self._open: collections.OrderedDict[Path, pa.ipc.RecordBatchFileReader] = collections.OrderedDict()

    @property
    def shards_dir(self) -> Path:
        return self.root / "shards"

    def shards(self) -> list[Path]:
        """The shard files, in name order."""
        return sorted(self.shards_dir.glob("*.arrow")) if self.shards_dir.is_dir() else []

    def _stamp(self) -> int | None:
        """The shards folder's mtime (a shard renamed into it changes it), None when there is none."""
        try:
            return self.shards_dir.stat().st_mtime_ns
        except FileNotFoundError:
            return None

    def _load_index(self) -> dict[str, tuple[Path, int]]:
        self._loaded = (self._stamp(), time.time_ns())
        index: dict[str, tuple[Path, int]] = {}
        for shard in self.shards():
            for k, sha in enumerate(_shard_contents(shard)):
                index.setdefault(sha, (shard, k))
        return index

    def _may_be_stale(self) -> bool:
        """Whether a shard may have appeared since the index was read: the folder changed since, or it
        changed so shortly before that a coarse filesystem clock cannot tell (2 s)."""
        stamp, loaded_at = self._loaded
        now = self._stamp()
        return now != stamp or (now is not None and loaded_at - now < 2_000_000_000)

    def _locate(self, sha256: str) -> tuple[Path, int] | None:
        if self._index is None:
            self._index = self._load_index()
        where = self._index.get(sha256)
        # a miss re-reads the shards only when another process may have added one: checking N new
        # images of a large store must not read every shard's metadata N times
        if where is None and self._may_be_stale():
            self._index = self._load_index()
            where = self._index.get(sha256)
        return where

    def contents(self) -> list[str]:
        """The SHA-256 of every stored image (sorted)."""
        self._index = self._load_index()
        return sorted(self._index)

    def retain(self, live: set[str], dry_run: bool = False) -> tuple[int, int]:
        """Drop every stored image whose SHA-256 is not in ``live``: a shard with no live image is
        deleted, one with some is rewritten with only those (the new shard is in place before the
        old one goes, so a stop in between leaves both, which read as one). Returns (files
        removed, bytes freed); ``dry_run`` only counts."""
        removed, freed = 0, 0
        for shard in self.shards():
            shas = _shard_contents(shard)
            keep = [s for s in shas if s in live]
            if len(keep) == len(shas):
                continue
            size = shard.stat().st_size
            kept = size * len(keep) // max(len(shas), 1)  # estimate for a dry run
            if not dry_run:
                if keep:
                    with pa.memory_map(str(shard)) as source:
                        reader = pa.ipc.open_file(source)
                        items = [(s, self._decode(reader.get_batch(shas.index(s)))) for s in keep]
                    kept = self._write_shard(items).stat().st_size
                self._open.pop(shard, None)
                shard.unlink()
                self._index = None
            removed += 1
            freed += size - kept
        return removed, freed

    def has(self, sha256: str) -> bool:
        if self._pending is not None and any(s == sha256 for s, _ in self._pending):
            return True
        return self._locate(sha256) is not None

    def path(self, sha256: str) -> Path:
        """The shard that holds ``sha256`` (the shards folder when none does): for messages."""
        where = self._locate(sha256)
        return where[0] if where is not None else self.shards_dir

    def write(self, sha256: str, feats: LocalFeatures) -> Path:
        """Store one image's features: in a shard of its own, or with the batch when inside :meth:`batch`."""
        if self._pending is not None:
            self._pending.append((sha256, feats))
            if len(self._pending) >= self.shard_images:
                return self._flush()
            return self.shards_dir
        return self._write_shard([(sha256, feats)])

    @contextlib.contextmanager
    def batch(self) -> Iterator[FeatureStore]:
        """Pack the writes of the block into shards of up to ``shard_images`` images. What the block
        wrote before an exception is kept (the last, partial shard is written too)."""
        if self._pending is not None:
            yield self
            return
        self._pending = []
        try:
            yield self
        finally:
            self._flush()
            self._pending = None

    def _flush(self) -> Path:
        items = self._pending or []
        if self._pending is not None:
            self._pending = []
        return self._write_shard(items) if items else self.shards_dir

    def _write_shard(self, items: list[tuple[str, LocalFeatures]]) -> Path:
        self.shards_dir.mkdir(parents=True, exist_ok=True)
        final = self.shards_dir / f"{uuid.uuid4().hex}.arrow"
        tmp = final.with_name(f".{final.name}.tmp")
        schema = _SCHEMA.with_metadata({"sha256": json.dumps([s for s, _ in items])})
        try:
            with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, schema) as writer:
                for sha, feats in items:
                    writer.write_batch(_batch(sha, feats))
            os.replace(tmp, final)
        finally:
            if tmp.exists():
                tmp.unlink()
        if self._index is not None:
            for k, (sha, _) in enumerate(items):
                self._index.setdefault(sha, (final, k))
        return final

    def _record(self, sha256: str) -> pa.RecordBatch:
        where = self._locate(sha256)
        if where is None:
            raise KeyError(f"no local features for image content {sha256} in {self.root}")
        shard, k = where
        reader = self._open.get(shard)
        if reader is None:
            reader = pa.ipc.open_file(pa.memory_map(str(shard)))
            self._open[shard] = reader
            if len(self._open) > self.open_shards:
                self._open.popitem(last=False)
        else:
            self._open.move_to_end(shard)
        return reader.get_batch(k)

    def num_keypoints(self, sha256: str) -> int:
        """M of a stored image."""
        return len(self._record(sha256).column("scores").values)

    def read(self, sha256: str) -> LocalFeatures:
        return self._decode(self._record(sha256))

    def read_keypoints(self, sha256: str) -> tuple[np.ndarray, tuple[int, int]]:
        """Keypoints [M x 2] float32 and image size (w, h) of a stored image, without decoding its
        descriptors (the COLMAP export needs nothing else)."""
        b = self._record(sha256)
        m = len(b.column("scores").values)
        size = (int(b.column("image_w")[0].as_py()), int(b.column("image_h")[0].as_py()))
        return _values(b.column("keypoints")).reshape(m, 2), size

    @staticmethod
    def _decode(b: pa.RecordBatch) -> LocalFeatures:
        col = {name: b.column(name) for name in b.schema.names}
        m = len(col["scores"].values)
        dim = int(col["dim"][0].as_py())
        return LocalFeatures(
            keypoints=_values(col["keypoints"]).reshape(m, 2),
            scores=_values(col["scores"]),
            descriptors=_values(col["descriptors"]).astype(np.float32).reshape(m, dim),
            image_size=(int(col["image_w"][0].as_py()), int(col["image_h"][0].as_py())),
            feature_size=(int(col["feature_w"][0].as_py()), int(col["feature_h"][0].as_py())),
            extractor=str(col["extractor"][0].as_py()),
        )


def features_hash(cfg: FeaturesConfig) -> str:
    """Hash of the settings that change the features (all but ``device`` and ``workers``); names the store."""
    values = to_dict(cfg)
    values.pop("device", None)
    values.pop("workers", None)
    return config_hash("features", ALGORITHM_VERSIONS["features"], values)


def open_store(cfg: BuildConfig, run: RunLayout) -> FeatureStore:
    """The feature store of ``run`` for the feature settings of ``cfg``."""
    return FeatureStore(run.features_dir, features_hash(cfg.features))
