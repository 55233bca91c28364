"""Localization metrics: accuracy, within-k-hop accuracy, difficult frames, kidnap recovery,
and how much of a route the map's transition can carry.

A frame is *correct* when the GT node of the MAP vertex is the frame's true node (stream
frames record ``node_id`` = the nearest GT node), or, when the stream ships a per-frame set of
valid nodes (``valid_nodes.json``, e.g. the corridor data), when it lies in that set.
*Within 1 hop*: the estimated node is a true (or valid) node or GT-adjacent to one.

:func:`kidnap_stream` splices two segments of a stream into a new stream directory and records
the splice index in ``kidnap.json``; :func:`reconverge_frames` counts the frames from a kidnap
until the estimate is correct again.

:func:`route_support` is a property of the map, not of a localizer: of the route's steps (two
consecutive frames whose true nodes differ), the share where some map vertex of the new node lies
within K map edges of a map vertex of the previous node. BPL's prediction ``b T`` (K-hop
transition) puts prior mass on the new node only on such steps; on the others the observation
alone has to pull the belief there, against a prior that points elsewhere.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from pipeline.artifacts import read_table, write_json, write_table
from pipeline.errors import UserError

__all__ = [
    "correct_frames",
    "kidnap_indices",
    "kidnap_stream",
    "reconverge_frames",
    "route_support",
    "summarize",
    "within_hops",
]


def truth_sets(true_node: Sequence[int | None], valid: Sequence[set[int]] | None) -> list[set[int] | None]:
    """Per frame, the nodes that count as correct: the stream's ``valid`` sets where it has them,
    else the frame's one true node (None where the frame has no truth)."""
    if valid is not None:
        return [set(v) for v in valid]
    return [None if t is None else {int(t)} for t in true_node]


def correct_frames(
    estimate_node: np.ndarray, true_node: Sequence[int | None], valid: Sequence[set[int]] | None = None
) -> list[bool | None]:
    """Per frame: estimated node in the truth set (None where the frame has no truth).

    estimate_node: [F] GT node of each MAP vertex (-1 when that vertex has no GT node).
    """
    out: list[bool | None] = []
    for e, truth in zip(np.asarray(estimate_node).tolist(), truth_sets(true_node, valid)):
        out.append(None if not truth else (e >= 0 and e in truth))
    return out


def within_hops(
    estimate_node: np.ndarray,
    true_node: Sequence[int | None],
    adjacency: dict[int, set[int]],
    hops: int = 1,
    valid: Sequence[set[int]] | None = None,
) -> list[bool | None]:
    """Per frame: the estimated node is within ``hops`` GT-graph hops of a true node."""
    import networkx as nx

    gt = nx.Graph(adjacency)
    out: list[bool | None] = []
    cache: dict[int, set[int]] = {}
    for e, truth in zip(np.asarray(estimate_node).tolist(), truth_sets(true_node, valid)):
        if not truth:
            out.append(None)
            continue
        if e < 0:
            out.append(False)
            continue
        if e not in cache:
            cache[e] = set(nx.single_source_shortest_path_length(gt, e, cutoff=hops)) if e in gt else {e}
        out.append(bool(cache[e] & truth))
    return out


def _share(flags: Sequence[bool | None]) -> float | None:
    vals = [bool(f) for f in flags if f is not None]
    return float(np.mean(vals)) if vals else None


def summarize(
    estimate_node: np.ndarray,
    true_node: Sequence[int | None],
    correct: Sequence[bool | None],
    *,
    valid: Sequence[set[int]] | None = None,
    gt_adjacency: dict[int, set[int]] | None = None,
    difficult: Sequence[bool] | None = None,
) -> dict[str, Any]:
    """Accuracy, within-1-hop accuracy (GT graph) and accuracy on difficult frames."""
    scored = sum(c is not None for c in correct)
    out: dict[str, Any] = {"accuracy": _share(correct), "scored_frames": scored}
    if gt_adjacency:
        out["accuracy_within_1_hop"] = _share(within_hops(estimate_node, true_node, gt_adjacency, 1, valid))
    else:
        out["accuracy_within_1_hop"] = None
    if difficult is not None:
        hard = [c for c, d in zip(correct, difficult) if d]
        out["difficult_frames"] = sum(1 for d in difficult if d)
        out["accuracy_difficult"] = _share(hard)
    return out


def reconverge_frames(correct: Sequence[bool | None], kidnap_at: int) -> int | None:
    """Frames from the kidnap at index ``kidnap_at`` until the first correct frame (0 = at once).

    None when the estimate never becomes correct again.
    """
    for t in range(max(int(kidnap_at), 0), len(correct)):
        if correct[t]:
            return t - int(kidnap_at)
    return None


def kidnap_indices(n_frames: int, first: tuple[int, int], second: tuple[int, int]) -> tuple[np.ndarray, int]:
    """Frame rows of a spliced stream (``first`` then ``second``, half-open ranges) and the kidnap index."""
    for a, b in (first, second):
        if not 0 <= a < b <= n_frames:
            raise UserError(None, f"segment {a}..{b} is not inside the stream's 0..{n_frames}")
    rows = np.concatenate([np.arange(*first), np.arange(*second)])
    return rows, first[1] - first[0]


def kidnap_stream(
    stream_dir: Path, out_dir: Path, first: tuple[int, int], second: tuple[int, int], link: bool = True
) -> Path:
    """Write a kidnapped copy of a stream: frames ``first`` then ``second`` (a jump between them).

    Times are made continuous (the second segment keeps the first one's frame period); images are
    hard-linked (or copied), shipped query descriptors and ``valid_nodes.json`` are spliced the same
    way; ``kidnap.json`` records the frame index of the jump. Returns ``out_dir``.
    """
    stream_dir, out_dir = Path(stream_dir), Path(out_dir)
    frames = read_table(stream_dir / "frames.parquet", "frames").to_pydict()
    n = len(frames["t"])
    rows, k = kidnap_indices(n, first, second)
    t = np.asarray(frames["t"], dtype=np.float64)
    dt = float(np.median(np.diff(t))) if n > 1 else 1.0
    new = {key: [frames[key][r] for r in rows] for key in frames}
    new["t"] = (t[rows[0]] + dt * np.arange(rows.size)).tolist()
    shipped = stream_dir / "descriptors.parquet"
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    for f in sorted(set(new["file"])):
        src, dst = stream_dir / "images" / f, out_dir / "images" / f
        if not src.is_file():
            if shipped.is_file():
                continue  # a descriptor-only stream: frames need no image
            raise UserError(src, "frame image listed in frames.parquet is missing")
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.exists():
            continue
        try:
            if not link:
                raise OSError
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
    if shipped.is_file():
        d = read_table(shipped, "descriptors")
        ids = d.column("image_id").to_numpy()
        vec = d.column("descriptor").combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(ids.size, -1)
        vec = vec[np.argsort(ids)][rows]
        write_table(
            out_dir / "descriptors.parquet",
            "descriptors",
            {"image_id": np.arange(rows.size, dtype=np.int32), "descriptor": vec},
            vector_dim=vec.shape[1],
        )
    write_table(out_dir / "frames.parquet", "frames", new, extra={"kidnap_of": str(stream_dir)})
    valid = stream_dir / "valid_nodes.json"
    if valid.is_file():
        import json

        rows_valid = json.loads(valid.read_text())["valid"]
        write_json(out_dir / "valid_nodes.json", {"valid": [rows_valid[r] for r in rows]})
    write_json(out_dir / "kidnap.json", {"kidnap_frames": [k], "first": list(first), "second": list(second)})
    return out_dir


def route_support(
    adjacency: sp.spmatrix, vertex_node: np.ndarray, true_node: Sequence[int | None], hops: int
) -> tuple[int, int]:
    """(route steps, steps the K-hop map transition reaches) of one stream.

    adjacency: [N x N] sparse map adjacency over vertices; vertex_node: [N] GT node of each vertex
    (-1 unknown); true_node: per frame (None unknown). A step is a pair of consecutive frames with
    known, different true nodes; it is *reached* when a vertex of the new node is within ``hops``
    edges of a vertex of the previous node (a node without map vertices is never reached).
    """
    a = sp.csr_matrix(adjacency, dtype=np.float64)
    vertices: dict[int, np.ndarray] = {}
    for v, n in enumerate(np.asarray(vertex_node).tolist()):
        if n >= 0:
            vertices.setdefault(int(n), []).append(v)
    vertices = {n: np.asarray(v, dtype=np.int64) for n, v in vertices.items()}
    balls: dict[int, np.ndarray] = {}

    def ball(node: int) -> np.ndarray:
        if node not in balls:
            x = np.zeros(a.shape[0], dtype=np.float64)
            x[vertices.get(node, np.zeros(0, dtype=np.int64))] = 1.0
            for _ in range(hops):
                x = np.minimum(x + a @ x, 1.0)  # one more hop, kept as 0/1
            balls[node] = x > 0
        return balls[node]

    steps = reached = 0
    for prev, cur in zip(list(true_node)[:-1], list(true_node)[1:]):
        if prev is None or cur is None or int(prev) == int(cur):
            continue
        steps += 1
        reached += int(int(cur) in vertices and ball(int(prev))[vertices[int(cur)]].any())
    return steps, reached
