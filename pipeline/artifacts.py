"""Artifacts: every table's schema defined once, atomic writers, validating readers, run layout.

Each Parquet file carries one namespaced key-value entry ``ulvn`` in its file metadata (modelled
on GeoParquet's ``geo`` key) holding JSON::

    {"table": "edges", "schema_version": 1, "producer": "pipeline 0.1.0", "git_commit": "...",
     "config_hash": "...", "created_at": "2026-12-13T12:00:00Z", "input_fingerprint": "...",
     "extra": {...}}

so a data engineer reading the file with DuckDB or pandas can tell where it came from. Writes go
to a temporary file in the same folder and are renamed into place (atomic on POSIX), so a writer
killed half-way leaves either the old file or none, never a partial one.

``docs/schemas.md`` is generated from :data:`TABLES` by ``python -m pipeline.artifacts``
(``make docs``); a test fails when it is stale.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import subprocess
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import __version__
from pipeline.errors import UserError

__all__ = [
    "META_KEY",
    "TABLES",
    "Column",
    "DatasetLayout",
    "RunLayout",
    "Table",
    "atomic_path",
    "file_fingerprint",
    "fingerprint",
    "git_commit",
    "is_fresh",
    "iter_batches",
    "read_json",
    "read_meta",
    "read_table",
    "write_json",
    "write_table",
]

META_KEY = b"ulvn"


@dataclass(frozen=True)
class Column:
    """One column: name (with its unit as suffix, e.g. ``x_m``), Arrow type, description."""

    name: str
    type: pa.DataType
    description: str
    nullable: bool = False


# Marker for "fixed_size_list<float32> of any length": descriptors have a per-run dimension.
FLOAT_VECTOR = pa.list_(pa.float32())


@dataclass(frozen=True)
class Table:
    """A Parquet table contract. Bump ``version`` when a column changes meaning or type."""

    name: str
    version: int
    description: str
    columns: tuple[Column, ...]
    where: str = "RUN"  # which folder holds it (RUN, DATASET, ...)

    def schema(self, vector_dim: int | None = None) -> pa.Schema:
        fields = []
        for c in self.columns:
            t = c.type
            if t == FLOAT_VECTOR and vector_dim is not None:
                t = pa.list_(pa.float32(), vector_dim)
            fields.append(pa.field(c.name, t, nullable=c.nullable))
        return pa.schema(fields)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.columns]


def _t(name: str, version: int, description: str, *cols: Column, where: str = "RUN") -> Table:
    return Table(name, version, description, tuple(cols), where)


C = Column
TABLES: dict[str, Table] = {
    t.name: t
    for t in [
        _t(
            "images",
            1,
            "Every file found under the input folder, accepted or rejected, in sorted path order. Join key: "
            "`image_id` within one RUN (stable across its nightly builds; docs/nightly.md); `path` or `sha256` "
            "across RUNs (a fresh rebuild numbers its images afresh).",
            C(
                "image_id",
                pa.int32(),
                "Stable id: kept across builds of one RUN (new files get new ids, ids of removed files are "
                "retired); 0..N-1 in sorted path order on a fresh RUN. The key the RUN's other tables join on.",
            ),
            C("path", pa.string(), "Path relative to the input images folder (POSIX separators)."),
            C("sha256", pa.string(), "SHA-256 of the file bytes (hex); caches of features are keyed on it."),
            C("width", pa.int32(), "Width after EXIF orientation, px (0 when unreadable)."),
            C("height", pa.int32(), "Height after EXIF orientation, px (0 when unreadable)."),
            C("status", pa.string(), "'ok' or 'rejected'."),
            C("reason", pa.string(), "Why the file was rejected (null when ok).", nullable=True),
            C("duplicate_of", pa.int32(), "image_id of the first identical file (null when unique).", nullable=True),
        ),
        _t(
            "ingest_state",
            1,
            "Ingest's cheap change test (RUN/ingest_state.parquet): size and mtime of every file at the last "
            "build; a file whose stat still matches is not read again.",
            C("path", pa.string(), "Path relative to the input images folder (as in images.parquet)."),
            C("size_bytes", pa.int64(), "File size at the last build, bytes (-1 when it could not be read)."),
            C("mtime_ns", pa.int64(), "Modification time at the last build, ns since the epoch (-1 when unknown)."),
            C("sha256", pa.string(), "SHA-256 of the bytes that stat belonged to (empty when not hashed)."),
        ),
        _t(
            "history",
            1,
            "One row per finished build of a RUN (RUN/history.parquet), oldest first.",
            C("build", pa.int32(), "Build number in this RUN, from 1."),
            C("started_at", pa.string(), "UTC start, ISO 8601."),
            C("finished_at", pa.string(), "UTC end, ISO 8601."),
            C("images", pa.int32(), "Accepted images after the build."),
            C("added", pa.int32(), "New files (new path, content not seen under a removed path)."),
            C("changed", pa.int32(), "Files whose content changed under the same path (they keep their id)."),
            C("renamed", pa.int32(), "Files moved or renamed (same content, new path; they keep their id)."),
            C("removed", pa.int32(), "Files gone since the last build (their ids are retired)."),
            C("touched", pa.int32(), "Files whose stat changed but not their content (one hash each, nothing else)."),
            C("pairs_verified", pa.int32(), "Pairs matched by this build (calibration anchors included)."),
            C("pairs_reused", pa.int32(), "Candidate pairs whose verification was reused from earlier builds."),
            C("calibration", pa.string(), "'computed', 'kept' or 'pinned' (from --calibration FILE)."),
            C("calibration_reason", pa.string(), "Why calibration was computed or kept."),
            C("stage_seconds", pa.string(), "JSON object stage -> wall time of this build, s (0 when up to date)."),
            C("wall_time_s", pa.float64(), "Wall time of the whole build, s."),
        ),
        _t(
            "dataset_images",
            1,
            "Dataset contract (DATASET/images.parquet): mapping photos and their poses when known.",
            C("image_id", pa.int32(), "Id of the photo inside the dataset."),
            C("file", pa.string(), "Path relative to DATASET/images/."),
            C("node_id", pa.int32(), "Ground-truth node the photo was taken at (null if unknown).", nullable=True),
            C("x_m", pa.float64(), "Camera position x in the world frame, m.", nullable=True),
            C("y_m", pa.float64(), "Camera position y in the world frame, m.", nullable=True),
            C(
                "yaw_rad",
                pa.float64(),
                "Camera heading in the world frame, counter-clockwise from +x, rad.",
                nullable=True,
            ),
            where="DATASET",
        ),
        _t(
            "nodes",
            1,
            "Dataset contract: ground-truth topological nodes.",
            C("node_id", pa.int32(), "Node id."),
            C("x_m", pa.float64(), "Node position x, m."),
            C("y_m", pa.float64(), "Node position y, m."),
            C("junction", pa.bool_(), "True when the node lies at a skeleton junction (degree >= 3)."),
            where="DATASET",
        ),
        _t(
            "gt_edges",
            1,
            "Dataset contract: ground-truth topology (undirected, node_a < node_b).",
            C("node_a", pa.int32(), "Smaller node id."),
            C("node_b", pa.int32(), "Larger node id."),
            C("geodesic_m", pa.float64(), "Geodesic distance along the skeleton, m."),
            where="DATASET",
        ),
        _t(
            "frames",
            1,
            "Dataset contract (DATASET/streams/<name>/frames.parquet): one recorded trajectory.",
            C("t", pa.float64(), "Time since the stream start, s."),
            C("file", pa.string(), "Path relative to the stream's images/ folder."),
            C("x_m", pa.float64(), "Camera position x, m.", nullable=True),
            C("y_m", pa.float64(), "Camera position y, m.", nullable=True),
            C("yaw_rad", pa.float64(), "Camera heading, rad.", nullable=True),
            C("node_id", pa.int32(), "Nearest ground-truth node (the localization target).", nullable=True),
            C("difficult", pa.bool_(), "Junction, loop closure or aliasing zone.", nullable=True),
            where="DATASET",
        ),
        _t(
            "descriptors",
            1,
            "Global image descriptors, L2-normalised, one row per accepted image.",
            C("image_id", pa.int32(), "Image id (images.parquet)."),
            C("descriptor", FLOAT_VECTOR, "fixed_size_list<float32>[D], unit L2 norm."),
        ),
        _t(
            "whitening",
            1,
            "PCA-whitening of the global descriptors (descriptors.pca_dim > 0; RUN/vocabulary.whitening.parquet): "
            "y = matrix @ x + bias, then L2-normalised; fitted on the collection, applied to queries too.",
            C("component", pa.int32(), "Output dimension 0..D_out-1, by decreasing variance."),
            C(
                "row",
                FLOAT_VECTOR,
                "fixed_size_list<float32>[D_in]: the component's row of the matrix (eigenvalue^-1/2 scaled).",
            ),
            C("bias", pa.float32(), "Offset of the component: -row . mean."),
            C("eigenvalue", pa.float64(), "Variance of the fitted descriptors along the component, before whitening."),
        ),
        _t(
            "calibration_samples",
            1,
            "Anchor-vs-all matches used to calibrate tau and d_VPR.",
            C("anchor", pa.int32(), "image_id of the anchor (q0 or qf)."),
            C("image_id", pa.int32(), "image_id matched against the anchor."),
            C("distance", pa.float32(), "L2 distance between the two global descriptors."),
            C("num_matches", pa.int32(), "Tentative local matches."),
            C("inliers", pa.int32(), "RANSAC inliers."),
            C("cluster", pa.string(), "'high' or 'low' (2-means on pooled inliers), 'none' on fallback."),
        ),
        _t(
            "candidates",
            1,
            "Retrieval candidates (radius search at d_VPR or top-k), i < j, deduplicated.",
            C("i", pa.int32(), "Smaller image_id."),
            C("j", pa.int32(), "Larger image_id."),
            C("distance", pa.float32(), "L2 distance between global descriptors."),
        ),
        _t(
            "neighbours",
            1,
            "Exact retrieval's stored neighbour lists (RUN/neighbours.parquet), one row per accepted image in "
            "path order: what the next build updates instead of searching everything again "
            "(pipeline/mapping/neighbours.py). Its extra names the descriptor settings the lists hold for.",
            C("image_id", pa.int32(), "The query image."),
            C("sha256", pa.string(), "Its content when the list was computed (a changed file is searched again)."),
            C("path", pa.string(), "Its path then (a renamed file is searched again: ties fall in path order)."),
            C("complete", pa.bool_(), "True when the list holds every other image."),
            C("neighbours", pa.list_(pa.int32()), "Nearest other images (image_id), nearest first, ties by path."),
            C("distances", pa.list_(pa.float32()), "Their L2 distances between global descriptors."),
        ),
        _t(
            "verified",
            1,
            "Geometric verification of every candidate pair (verified.parquet). bridge.parquet holds the pairs "
            "the bridge pass (retrieval.bridge_k) verified, in the same table; its extra says what the pass did.",
            C("i", pa.int32(), "Smaller image_id."),
            C("j", pa.int32(), "Larger image_id."),
            C("distance", pa.float32(), "L2 distance between global descriptors."),
            C("num_matches", pa.int32(), "Tentative local matches (LightGlue or MNN)."),
            C("inliers", pa.int32(), "Inliers of the robust two-view model."),
            C("model", pa.string(), "'fundamental', 'essential', 'homography', 'none' (too few matches)."),
        ),
        _t(
            "verify_index",
            1,
            "Index of the verification cache (RUN/verify_chunks/<verify_hash>/index.parquet): one row per pair "
            "of every finished chunk, sorted by (chunk, row), so a lookup opens only the chunks it needs. "
            "Rebuilt from the chunks when absent; chunks it does not list are added and listed chunks that "
            "are gone are dropped on the next read (pipeline/mapping/verify.py).",
            C("lo", pa.string(), "SHA-256 of the pair's image with the smaller hash."),
            C("hi", pa.string(), "SHA-256 of the other image (lo <= hi)."),
            C("num_matches", pa.int32(), "Tentative local matches."),
            C("inliers", pa.int32(), "Inliers of the robust two-view model."),
            C("model", pa.string(), "'fundamental', 'essential', 'homography' or 'none'."),
            C("chunk", pa.string(), "Name of the chunk files without suffix (chunk-<k>-<digest>), in the same folder."),
            C("row", pa.int32(), "Row of the pair in the chunk's parquet (and its slice of the .npz offsets)."),
            where="RUN/verify_chunks/<verify_hash>",
        ),
        _t(
            "edges",
            1,
            "The map: pruned graph edges (undirected, i < j). Written by the bridge pass, its extra also holds "
            "'bridge' (what the pass did) and 'pruned' (the prune output it extended).",
            C("i", pa.int32(), "Smaller image_id."),
            C("j", pa.int32(), "Larger image_id."),
            C("weight", pa.float32(), "Edge weight W_ij: verified inliers (or similarity for unverified baselines)."),
            C("kind", pa.string(), "'msf' (spanning forest), 'loop' (strong-loop reinsertion) or 'raw' (no MSF)."),
        ),
        _t(
            "metrics",
            1,
            "Evaluation of a run against ground truth, one row per level.",
            C("level", pa.string(), "'image' or 'node'."),
            C("tp", pa.int64(), "True positive pairs."),
            C("fp", pa.int64(), "False positive pairs."),
            C("fn", pa.int64(), "False negative pairs."),
            C("tn", pa.int64(), "True negative pairs (all unordered pairs minus the others)."),
            C("precision", pa.float64(), "tp / (tp + fp)."),
            C("recall", pa.float64(), "tp / (tp + fn)."),
            C("f1", pa.float64(), "Harmonic mean of precision and recall."),
            C("accuracy", pa.float64(), "(tp + tn) / all pairs."),
        ),
        _t(
            "localization",
            1,
            "BPL replay of one stream (RUN/localization/<stream>.parquet), one row per frame.",
            C("t", pa.float64(), "Frame time, s."),
            C("frame", pa.int32(), "Frame index in the stream."),
            C("estimate", pa.int32(), "MAP vertex (image_id)."),
            C("estimate_node", pa.int32(), "GT node of the MAP vertex (null without GT).", nullable=True),
            C("map_prob", pa.float64(), "Posterior probability of the MAP vertex."),
            C("entropy", pa.float64(), "Normalised entropy of the belief used for the fusion weight."),
            C("w_p", pa.float64(), "Prediction weight of the fusion."),
            C("top5", pa.list_(pa.int32()), "Five most probable vertices."),
            C("true_node", pa.int32(), "Ground-truth node (null without GT).", nullable=True),
            C("correct", pa.bool_(), "estimate_node == true_node (null without GT).", nullable=True),
        ),
        _t(
            "verified_queries",
            1,
            "Cache of the verified likelihood (RUN/localization/queries/<stream>-<condition>-verify<M>.parquet):"
            " each frame's M nearest map vertices and their inlier counts.",
            C("frame", pa.int32(), "Frame index in the stream."),
            C(
                "candidates",
                pa.list_(pa.int32()),
                "The M map vertices nearest to the frame's descriptor (image_id), nearest first.",
            ),
            C("inliers", pa.list_(pa.int32()), "Verified inliers of each candidate: the best over the query scales."),
        ),
        _t(
            "episodes",
            2,
            "BASS navigation rollouts (`pipeline navigate`), one row per episode.",
            C("episode", pa.int32(), "Episode index."),
            C("start_x_m", pa.float64(), "Start position x, m."),
            C("start_y_m", pa.float64(), "Start position y, m."),
            C("start_yaw_rad", pa.float64(), "Start heading, rad."),
            C("goal_x_m", pa.float64(), "Goal pose x, m."),
            C("goal_y_m", pa.float64(), "Goal pose y, m."),
            C("goal_yaw_rad", pa.float64(), "Goal heading, rad."),
            C("goal_kind", pa.string(), "'map' (a map image) or 'render' (a novel render at a free pose)."),
            C("goal_image", pa.int32(), "image_id of the map vertex BASS identified as the goal."),
            C("goal_is_true_vertex", pa.bool_(), "Map goals: the identified vertex is the goal image itself."),
            C("kidnapped", pa.bool_(), "The robot was teleported mid-run."),
            C("kidnap_step", pa.int32(), "Step of the teleport (-1 = none)."),
            C("success", pa.bool_(), "Belief on the goal vertex exceeded the threshold within the success radius."),
            C("reason", pa.string(), "How it ended: success, stopped-away, unreachable, step-limit."),
            C("spl", pa.float64(), "Success weighted by (geodesic / max(path, geodesic))."),
            C("path_length_m", pa.float64(), "Distance travelled, m."),
            C("geodesic_m", pa.float64(), "Shortest free-space distance start -> goal (occupancy grid), m."),
            C("final_goal_distance_m", pa.float64(), "Geodesic distance to the goal at the end, m."),
            C("collisions", pa.int32(), "Steps whose motion the occupancy grid blocked."),
            C("replans", pa.int32(), "Replanning events."),
            C("steps", pa.int32(), "Steps taken."),
            C("max_steps", pa.int32(), "Step limit (from the geodesic)."),
            C("step_s_mean", pa.float64(), "Mean wall time per step (render, features, BPL, BASS, control), s."),
        ),
        _t(
            "trajectories",
            3,
            "BASS rollouts, one row per step.",
            C("episode", pa.int32(), "Episode index."),
            C("step", pa.int32(), "Step index."),
            C("x_m", pa.float64(), "Position x, m."),
            C("y_m", pa.float64(), "Position y, m."),
            C("yaw_rad", pa.float64(), "Heading, rad."),
            C("map_vertex", pa.int32(), "image_id of the MAP vertex of the belief."),
            C("subgoal", pa.int32(), "image_id of BASS's subgoal P[k* + Delta]."),
            C("target", pa.int32(), "image_id of the image the controller drove to (subgoal or a nearer path vertex)."),
            C("replanned", pa.bool_(), "A replan happened at this step."),
            C("reason", pa.string(), "Why it replanned (start, off-path, far-from-subgoal, low-mass, no-path) or ''."),
            C("goal_prob", pa.float64(), "Belief on the goal vertex."),
            C("goal_distance_m", pa.float64(), "Geodesic distance to the goal, m."),
            C("path_hops", pa.int32(), "Edges on the current plan."),
            C("path", pa.list_(pa.int32()), "image_ids of the new plan at a replan (empty otherwise)."),
            C("loc_error_m", pa.float64(), "Distance from the robot to the MAP vertex's recorded pose, m."),
            C(
                "status",
                pa.string(),
                "Controller state: drive, align, arrived, turn, search, blocked, kidnapped, idle, no-path; "
                "look-around (turning in place, navigate.lookaround_hops).",
            ),
            C("matches", pa.int32(), "Inlier matches with the target image (-1: privileged controller)."),
            C(
                "bearing_rad",
                pa.float64(),
                "Direction the controller steers to, robot frame, left positive (NaN: none).",
            ),
            C("parallax_deg", pa.float64(), "Image controller: derotated parallax to the target (NaN: none)."),
            C("v_mps", pa.float64(), "Commanded speed, m/s."),
            C("omega_radps", pa.float64(), "Commanded turn rate, rad/s."),
            C("collided", pa.bool_(), "The occupancy grid blocked this step's motion."),
            C("step_s", pa.float64(), "Wall time of the step, s."),
        ),
        _t(
            "bass_replay",
            1,
            "BASS on a recorded stream (`pipeline navigate RUN --stream DIR --goal-image FILE`), one row per frame.",
            C("frame", pa.int32(), "Frame index in the stream."),
            C("map_vertex", pa.int32(), "image_id of the MAP vertex."),
            C("subgoal", pa.int32(), "image_id of the subgoal BASS would drive to."),
            C("replanned", pa.bool_(), "BASS would replan at this frame."),
            C("reason", pa.string(), "Why (start, off-path, far-from-subgoal, low-mass, no-path) or ''."),
            C("goal_prob", pa.float64(), "Belief on the goal vertex."),
            C("on_path_mass", pa.float64(), "Belief mass on the current plan."),
            C("path_hops", pa.int32(), "Edges on the current plan."),
            C("done", pa.bool_(), "The belief on the goal exceeds the success threshold."),
        ),
        _t(
            "workflow_jobs",
            1,
            "Snakemake jobs of a workflow folder (`pipeline timings WORKDIR --out DIR`), one row per job.",
            C("rule", pa.string(), "Snakemake rule."),
            C("output", pa.string(), "First output file of the job (sorted), relative to the workflow folder."),
            C("start_unix_s", pa.float64(), "Job start, seconds since 1970-01-01 UTC."),
            C("end_unix_s", pa.float64(), "Job end, seconds since 1970-01-01 UTC."),
            C("seconds", pa.float64(), "Job wall time, s."),
            C("incomplete", pa.bool_(), "Snakemake marked the output incomplete (the job was interrupted)."),
            where="WORKDIR/timings",
        ),
    ]
}
del C


def git_commit() -> str | None:
    """The project's git commit (with '-dirty' when the tree has changes), or None outside git."""
    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


_GIT: list[str | None] = []


def _commit_cached() -> str | None:
    if not _GIT:
        _GIT.append(git_commit())
    return _GIT[0]


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def fingerprint(*parts: Any) -> str:
    """Stable 16-hex fingerprint of JSON-able parts (strings, numbers, lists, dicts)."""
    blob = json.dumps(parts, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def file_fingerprint(path: str | Path) -> str:
    """Fingerprint of an artifact: its recorded metadata fingerprint+config, else its bytes."""
    p = Path(path)
    if p.suffix == ".parquet":
        try:
            m = read_meta(p)
            return fingerprint(m.get("table"), m.get("config_hash"), m.get("input_fingerprint"), m.get("content"))
        except UserError:
            pass
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


class atomic_path:
    """Context manager yielding a temp path next to ``final``; renamed into place on success."""

    def __init__(self, final: str | Path, suffix: str = "") -> None:
        self.final = Path(final)
        self.tmp: Path | None = None
        self.suffix = suffix or self.final.suffix

    def __enter__(self) -> Path:
        self.final.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{self.final.name}.", suffix=".tmp" + self.suffix, dir=self.final.parent)
        os.close(fd)
        self.tmp = Path(name)
        return self.tmp

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        assert self.tmp is not None
        if exc_type is None:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self.tmp, 0o666 & ~umask)  # mkstemp makes 0600; artifacts are for everyone to read
            os.replace(self.tmp, self.final)
        else:
            self.tmp.unlink(missing_ok=True)


def _content_hash(table: pa.Table) -> str:
    """Hash of the table's values (not its metadata): two runs that agree give the same hash."""
    h = hashlib.sha256()
    for batch in table.to_batches(max_chunksize=65536):
        for col in batch.columns:
            for buf in col.buffers():
                if buf is not None:
                    h.update(buf)
    return h.hexdigest()[:16]


def write_table(
    path: str | Path,
    spec: Table | str,
    data: pa.Table | Mapping[str, Any],
    *,
    config_hash: str = "",
    input_fingerprint: str = "",
    extra: Mapping[str, Any] | None = None,
    vector_dim: int | None = None,
) -> Path:
    """Validate ``data`` against ``spec`` and write it atomically with the ``ulvn`` metadata."""
    spec = TABLES[spec] if isinstance(spec, str) else spec
    if vector_dim is None and not isinstance(data, pa.Table):
        vector_dim = _infer_vector_dim(spec, data)
    if isinstance(data, pa.Table):
        table = data.select(spec.names)
    else:
        missing = [n for n in spec.names if n not in data]
        if missing:
            raise ValueError(f"{spec.name}: missing columns {missing}")
        arrays = {}
        schema = spec.schema(vector_dim)
        for f in schema:
            arrays[f.name] = pa.array(_as_list_or_array(data[f.name]), type=f.type)
        table = pa.table(arrays, schema=schema)
    if vector_dim is None:
        for f in table.schema:
            if pa.types.is_fixed_size_list(f.type):
                vector_dim = f.type.list_size
    target = spec.schema(vector_dim)
    table = table.cast(target)
    meta = {
        "table": spec.name,
        "schema_version": spec.version,
        "producer": f"pipeline {__version__}",
        "git_commit": _commit_cached(),
        "config_hash": config_hash,
        "created_at": _now(),
        "input_fingerprint": input_fingerprint,
        "content": _content_hash(table),
        "rows": table.num_rows,
        "extra": dict(extra or {}),
    }
    table = table.replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", row_group_size=100_000)
    return Path(path)


def _infer_vector_dim(spec: Table, data: Mapping[str, Any]) -> int | None:
    import numpy as np

    for c in spec.columns:
        if c.type == FLOAT_VECTOR and c.name in data:
            v = data[c.name]
            if isinstance(v, np.ndarray) and v.ndim == 2:
                return int(v.shape[1])
            if len(v) and hasattr(v[0], "__len__"):
                return len(v[0])
    return None


def _as_list_or_array(v: Any) -> Any:
    import numpy as np

    if isinstance(v, np.ndarray) and v.ndim == 2:
        return list(v)
    return v


def read_meta(path: str | Path) -> dict[str, Any]:
    """The ``ulvn`` metadata of a Parquet artifact (UserError when absent or unreadable)."""
    p = Path(path)
    if not p.is_file():
        raise UserError(p, "file not found")
    try:
        md = pq.read_schema(p).metadata or {}
    except (pa.ArrowInvalid, OSError) as exc:
        raise UserError(p, f"not a readable Parquet file ({exc})") from None
    if META_KEY not in md:
        raise UserError(p, "no 'ulvn' metadata: not written by this pipeline")
    return json.loads(md[META_KEY])


def _checked(path: str | Path, spec: Table | str) -> tuple[Path, Table]:
    """The artifact's path and spec after checking its metadata: right table, compatible version."""
    spec = TABLES[spec] if isinstance(spec, str) else spec
    p = Path(path)
    meta = read_meta(p)
    if meta.get("table") != spec.name:
        raise UserError(p, f"holds table '{meta.get('table')}', expected '{spec.name}'")
    if meta.get("schema_version") != spec.version:
        raise UserError(
            p,
            f"schema version {meta.get('schema_version')} of '{spec.name}' is incompatible with this "
            f"pipeline (expects {spec.version}, producer {meta.get('producer')}); rebuild it",
        )
    return p, spec


def _check_columns(p: Path, spec: Table, schema: pa.Schema, columns: list[str] | None) -> None:
    for c in spec.columns:
        if columns is not None and c.name not in columns:
            continue
        if c.name not in schema.names:
            raise UserError(p, f"column '{c.name}' is missing")
        got = schema.field(c.name).type
        ok = got == c.type or (c.type == FLOAT_VECTOR and (pa.types.is_fixed_size_list(got) or pa.types.is_list(got)))
        if not ok:
            raise UserError(p, f"column '{c.name}' has type {got}, expected {c.type}")


def read_table(path: str | Path, spec: Table | str, columns: list[str] | None = None) -> pa.Table:
    """Read and validate an artifact: right table, compatible version, expected columns and types."""
    p, spec = _checked(path, spec)
    table = pq.read_table(p, columns=columns)
    _check_columns(p, spec, table.schema, columns)
    return table


def iter_batches(
    path: str | Path, spec: Table | str, columns: list[str] | None = None, batch_size: int = 65_536
) -> Iterator[pa.RecordBatch]:
    """The artifact's rows as record batches of at most ``batch_size`` rows, one row group read at a
    time (``write_table`` writes groups of 100,000 rows); validated like :func:`read_table` before it
    returns, so a bad file raises here and not at the first batch."""
    p, spec = _checked(path, spec)
    pf = pq.ParquetFile(p)
    _check_columns(p, spec, pf.schema_arrow, columns)
    return pf.iter_batches(batch_size=batch_size, columns=columns)


def write_json(
    path: str | Path, payload: Mapping[str, Any], *, config_hash: str = "", input_fingerprint: str = ""
) -> Path:
    """Write a JSON artifact atomically; a ``_meta`` block carries the same provenance as Parquet."""
    body = dict(payload)
    body["_meta"] = {
        "producer": f"pipeline {__version__}",
        "git_commit": _commit_cached(),
        "config_hash": config_hash,
        "created_at": _now(),
        "input_fingerprint": input_fingerprint,
    }
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(body, indent=2, sort_keys=True, default=_json_default) + "\n")
    return Path(path)


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def read_json(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise UserError(p, "file not found")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(p, f"not valid JSON ({exc.msg} at line {exc.lineno})") from None


def is_fresh(path: str | Path, config_hash: str, input_fingerprint: str) -> bool:
    """True when ``path`` exists and was written from the same config and inputs (skip the stage)."""
    p = Path(path)
    if not p.exists():
        return False
    try:
        meta = read_meta(p) if p.suffix == ".parquet" else read_json(p).get("_meta", {})
    except UserError:
        return False
    return meta.get("config_hash") == config_hash and meta.get("input_fingerprint") == input_fingerprint


@dataclass(frozen=True)
class RunLayout:
    """Every path of a run directory (what ``build`` writes). Use these, never literal names."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    run_json = property(lambda s: s.root / "run.json")  # build config, preset, source, hashes
    lock = property(lambda s: s.root / ".lock")
    images = property(lambda s: s.root / "images.parquet")
    ingest_state = property(lambda s: s.root / "ingest_state.parquet")  # stat of every file at the last ingest
    history = property(lambda s: s.root / "history.parquet")  # one row per finished build
    calibration_pin = property(lambda s: s.root / "calibration_pin")  # build --calibration FILE: what is reused
    features_dir = property(lambda s: s.root / "features")  # per-image local features (see features/store.py)
    vocabulary = property(lambda s: s.root / "vocabulary.npy")  # VLAD centroids [K x D] float32
    descriptors = property(lambda s: s.root / "descriptors.parquet")
    calibration = property(lambda s: s.root / "calibration.json")
    calibration_samples = property(lambda s: s.root / "calibration_samples.parquet")
    calibration_png = property(lambda s: s.root / "calibration.png")
    candidates = property(lambda s: s.root / "candidates.parquet")
    neighbours = property(lambda s: s.root / "neighbours.parquet")  # exact retrieval's stored k-NN lists
    verify_chunks = property(lambda s: s.root / "verify_chunks")  # resumable chunk files
    verified = property(lambda s: s.root / "verified.parquet")
    edges = property(lambda s: s.root / "edges.parquet")
    graph_stats = property(lambda s: s.root / "graph_stats.json")
    bridge = property(lambda s: s.root / "bridge.parquet")  # the bridge pass's verified pairs (retrieval.bridge_k)
    colmap_dir = property(lambda s: s.root / "colmap")
    colmap_db = property(lambda s: s.root / "colmap" / "database.db")
    sparse_dir = property(lambda s: s.root / "colmap" / "sparse")
    metrics = property(lambda s: s.root / "metrics.parquet")
    evaluation = property(lambda s: s.root / "evaluation.json")
    localization_dir = property(lambda s: s.root / "localization")
    navigation_dir = property(lambda s: s.root / "navigation")
    logs_dir = property(lambda s: s.root / "logs")

    def run_info(self) -> dict[str, Any]:
        """Contents of run.json (written by ``build`` before any stage runs)."""
        return read_json(self.run_json)

    def images_root(self) -> Path:
        """The folder the images.parquet ``path`` column is relative to."""
        return Path(self.run_info()["images_root"])

    def dataset_root(self) -> Path | None:
        """The dataset directory the run was built from (None for a plain image folder)."""
        value = self.run_info().get("dataset_root")
        return Path(value) if value else None


@dataclass(frozen=True)
class DatasetLayout:
    """Paths of a dataset directory (simulated or real), the contract of DESIGN.md."""

    root: Path
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    images_dir = property(lambda s: s.root / "images")
    images = property(lambda s: s.root / "images.parquet")
    nodes = property(lambda s: s.root / "nodes.parquet")
    gt_edges = property(lambda s: s.root / "gt_edges.parquet")
    occupancy = property(lambda s: s.root / "occupancy.npy")
    occupancy_json = property(lambda s: s.root / "occupancy.json")
    camera_json = property(lambda s: s.root / "camera.json")
    world_json = property(lambda s: s.root / "world.json")
    streams_dir = property(lambda s: s.root / "streams")

    def stream(self, name: str) -> Path:
        return self.streams_dir / name

    def stream_names(self) -> list[str]:
        if not self.streams_dir.is_dir():
            return []
        return sorted(p.name for p in self.streams_dir.iterdir() if (p / "frames.parquet").is_file())


def render_schema_docs(tables: Iterable[Table] | None = None) -> str:
    """Markdown for docs/schemas.md, generated from :data:`TABLES`."""
    tables = list(tables or TABLES.values())
    out = [
        "# Artifact schemas",
        "",
        "Generated from `pipeline/artifacts.py` by `python -m pipeline.artifacts > docs/schemas.md`;"
        " `tests/test_artifacts.py` fails when this file is stale. Do not edit by hand.",
        "",
        "Every Parquet file carries the key `ulvn` in its file metadata: JSON with `table`, "
        "`schema_version`, `producer`, `git_commit`, `config_hash`, `created_at`, "
        "`input_fingerprint`, `content` (hash of the values), `rows` and `extra`. Read it with "
        "`pyarrow.parquet.read_schema(path).metadata[b'ulvn']`, or in DuckDB with "
        "`SELECT decode(value) FROM parquet_kv_metadata('edges.parquet') WHERE decode(key) = 'ulvn'`.",
        "",
    ]
    for t in tables:
        out += [
            f"## `{t.name}` (v{t.version}, in {t.where})",
            "",
            t.description,
            "",
            "| column | type | description |",
            "|---|---|---|",
        ]
        for c in t.columns:
            typ = "fixed_size_list<float32>[D]" if c.type == FLOAT_VECTOR else str(c.type)
            null = " (nullable)" if c.nullable else ""
            out.append(f"| `{c.name}` | {typ}{null} | {c.description} |")
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    print(render_schema_docs(), end="")
