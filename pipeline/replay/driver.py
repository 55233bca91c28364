"""The replay loop (:func:`replay`) and what it needs: a stream's frames, its ground truth and its
query descriptors under a condition (:func:`replay_inputs`), and where each replay's table goes."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.artifacts import (
    RunLayout,
    read_json,
    read_table,
)
from pipeline.config import LocalizeConfig
from pipeline.errors import UserError
from pipeline.log import progress
from pipeline.replay.bpl import Bonus, Localizer
from pipeline.replay.mapdata import MapData, load_map
from pipeline.replay.queries import query_descriptors

if TYPE_CHECKING:
    pass

__all__ = ["ReplayInputs", "map_and_stream", "output_path", "read_stream", "replay", "replay_inputs", "valid_sets"]

log = logging.getLogger(__name__)


def replay(
    localizer: Localizer,
    queries: np.ndarray,
    desc: str = "localize",
    bonus_fn: Callable[[int, Localizer], Bonus] | None = None,
) -> dict[str, np.ndarray]:
    """Run a localizer over query descriptors [F x D] from a fresh reset; ``bonus_fn(t, localizer)``:
    frame t's verified-likelihood bonus (candidates, log-likelihood bonus), asked just before its
    update (guided verification asks the filter's prediction where to look), or None.

    Returns arrays: estimate [F] (vertex index), map_prob [F], entropy [F], w_p [F],
    top5 [F x 5] (vertex indices, -1 padded), latency_ms [F] (per update).
    """
    localizer.reset()
    f = queries.shape[0]
    est = np.empty(f, np.int64)
    prob = np.empty(f)
    ent = np.empty(f)
    wp = np.empty(f)
    top5 = np.full((f, 5), -1, np.int64)
    lat = np.empty(f)
    for t in progress(range(f), desc=desc, total=f, unit="frame"):
        # before the clock: the update's latency leaves the matching out
        frame_bonus = None if bonus_fn is None else bonus_fn(t, localizer)
        t0 = time.perf_counter()
        r = localizer.update(queries[t]) if frame_bonus is None else localizer.update(queries[t], frame_bonus)  # type: ignore[call-arg]
        lat[t] = (time.perf_counter() - t0) * 1e3
        est[t], prob[t], ent[t], wp[t] = r.estimate, r.map_prob, r.entropy, r.w_p
        top5[t, : r.top5.size] = r.top5[:5]
    return {"estimate": est, "map_prob": prob, "entropy": ent, "w_p": wp, "top5": top5, "latency_ms": lat}


def output_path(run: RunLayout, stream_dir: Path, condition: str, method: str) -> Path:
    """RUN/localization/<stream>[-<condition>][-<method>].parquet (clean / bpl omitted)."""
    name = Path(stream_dir).name
    if condition != "clean":
        name += f"-{condition}"
    if method != "bpl":
        name += f"-{method}"
    return run.localization_dir / f"{name}.parquet"


def read_stream(stream_dir: Path) -> dict[str, Any]:
    frames = stream_dir / "frames.parquet"
    if not frames.is_file():
        raise UserError(frames, "stream has no frames.parquet")
    data = read_table(frames, "frames").to_pydict()
    if not data["t"]:
        raise UserError(frames, "stream has no frames")
    return data


def valid_sets(stream_dir: Path, n_frames: int) -> list[set[int]] | None:
    """Optional ``valid_nodes.json`` ({"valid": [[node, ...] per frame]}): every node that counts as correct."""
    p = stream_dir / "valid_nodes.json"
    if not p.is_file():
        return None
    valid = read_json(p).get("valid")
    if not isinstance(valid, list) or len(valid) != n_frames:
        raise UserError(p, f"'valid' must list one set of nodes per frame ({n_frames})")
    return [{int(v) for v in row} for row in valid]


@dataclass
class ReplayInputs:
    """Everything a replay of one stream needs (:func:`replay_inputs`)."""

    map: MapData
    stream: dict[str, Any]  # the stream's frames table, column -> list
    cfg: LocalizeConfig  # the method's configuration (``method_config``)
    queries: np.ndarray  # [F x D] query descriptors under the condition
    true_node: list[int | None]  # GT node of each frame (None: unknown)
    valid: list[set[int]] | None  # per frame, every node that counts as correct (valid_nodes.json)


def map_and_stream(run: RunLayout, stream_dir: Path) -> tuple[MapData, dict[str, Any]]:
    """The map of ``run`` and the frames table of ``stream_dir`` (the stream first: its errors come first)."""
    data = read_stream(stream_dir)
    return load_map(run, stream_dir), data


def replay_inputs(
    cfg: LocalizeConfig,
    run: RunLayout,
    stream_dir: Path,
    condition: str = "clean",
    method: str = "bpl",
    *,
    loaded: tuple[MapData, dict[str, Any]] | None = None,
) -> ReplayInputs:
    """Read the map, the stream and its truth, and encode the stream's queries under ``condition``.

    ``loaded``: the map (:func:`load_map`) and the stream's frames table, already read for this
    run and stream (:func:`main_methods` reads them once for all its methods).
    """
    from pipeline.replay.baselines import method_config

    stream_dir = Path(stream_dir)
    md, data = loaded if loaded is not None else map_and_stream(run, stream_dir)
    mcfg = method_config(method, cfg)  # validates the method name
    n_frames = len(data["t"])
    queries = query_descriptors(md, stream_dir, n_frames, data["file"], condition, mcfg.seed, mcfg.query_pyramid)
    true_node = [None if v is None else int(v) for v in data["node_id"]]
    return ReplayInputs(md, data, mcfg, queries, true_node, valid_sets(stream_dir, n_frames))
