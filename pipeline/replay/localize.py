"""The ``localize`` command: replay a stream against a map with one method (:func:`main`) or
several (:func:`main_methods`, one process, caches filled in :func:`cache_fill_order`), and write
``RUN/localization/<stream>[-<condition>][-<method>].parquet`` with a JSON summary beside it.

The filter is :mod:`pipeline.replay.bpl`, its transition :mod:`pipeline.replay.transition`,
its likelihood :mod:`pipeline.replay.likelihood`; the baselines :mod:`pipeline.replay.baselines`.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.artifacts import (
    RunLayout,
    file_fingerprint,
    fingerprint,
    is_fresh,
    read_json,
    write_json,
    write_table,
)
from pipeline.config import LocalizeConfig, config_hash, to_dict
from pipeline.errors import UserError
from pipeline.replay.bpl import Bonus, Localizer
from pipeline.replay.driver import map_and_stream, output_path, replay, replay_inputs
from pipeline.replay.mapdata import MapData

if TYPE_CHECKING:
    pass

__all__ = ["cache_fill_order", "main", "main_methods"]

log = logging.getLogger(__name__)


def cache_fill_order(methods: list[str], cfg: LocalizeConfig) -> list[str]:
    """The order in which the replays of one stream + condition fill the run's caches: as given,
    except that guided-verification methods go first (stable). They verify the nearest candidates
    with the features they extract anyway and write the counts the other verified methods read.
    :func:`main_methods` and the workflow's job waits (workflows/common.smk) both follow it.
    Raises on an unknown method name."""
    from pipeline.replay.baselines import method_config

    guided = {m: method_config(m, cfg).verify_guided > 0 for m in methods}
    return sorted(methods, key=lambda m: not guided[m])


def main_methods(
    cfg: LocalizeConfig,
    run: RunLayout,
    stream_dir: Path,
    condition: str,
    methods: list[str],
    out_pattern: str | None = None,
) -> list[Path]:
    """Replay one stream under one condition with several methods, in one process (:func:`main`
    for each, in order, except that guided-verification methods go first); returns the outputs
    in the order of ``methods``.

    ``out_pattern`` names each output with ``{method}`` in it (for example
    ``RUN/localization/stream00__clean__{method}.parquet``); without it every method goes to its
    :func:`output_path`. Every method name is checked before the first replay, so a typo does
    not stop the list half-way; each finished output stays (and is skipped when fresh on a rerun).
    The query descriptors of each pyramid scale are encoded once, by the first method that needs
    them, and read from the run's cache by the others.
    """
    if not methods:
        raise UserError("--method", "no method given")
    if len(set(methods)) != len(methods):
        raise UserError("--method", f"a method is listed twice: {','.join(methods)}")
    if out_pattern is not None and len(methods) > 1 and "{method}" not in out_pattern:
        raise UserError("--output", "several methods need '{method}' in the output name")
    order = cache_fill_order(methods, cfg)  # raises on an unknown name, before any reading
    loaded = map_and_stream(run, Path(stream_dir))  # read once, shared by every method
    outs: dict[str, Path] = {}
    for m in order:
        out = None if out_pattern is None else Path(out_pattern.replace("{method}", m))
        outs[m] = main(cfg, run, stream_dir, condition, m, out, loaded=loaded)
    return [outs[m] for m in methods]


def main(
    cfg: LocalizeConfig,
    run: RunLayout,
    stream_dir: Path,
    condition: str = "clean",
    method: str = "bpl",
    out: Path | None = None,
    *,
    loaded: tuple[MapData, dict[str, Any]] | None = None,
) -> Path:
    """Replay ``stream_dir`` against the map of ``run`` and write the localization table.

    Writes ``out`` (default :func:`output_path`) with table 'localization' and a JSON summary
    next to it (same name, ``.json``): accuracy, within-1-hop accuracy on the GT graph, accuracy
    on difficult frames, frames to re-converge after kidnaps (``kidnap.json`` in the stream),
    mean update latency. Skips when the output is fresh. ``loaded``: as in :func:`replay_inputs`.
    """
    from pipeline.replay import metrics
    from pipeline.replay.baselines import make_localizer

    start = time.perf_counter()
    stream_dir = Path(stream_dir)
    inp = replay_inputs(cfg, run, stream_dir, condition, method, loaded=loaded)
    md, data, mcfg, queries, true_node = inp.map, inp.stream, inp.cfg, inp.queries, inp.true_node
    out = Path(out) if out is not None else output_path(run, stream_dir, condition, method)
    n_frames = len(data["t"])
    chash = config_hash(mcfg, method, condition)
    fp = fingerprint(md.edges_fp, md.descriptors_fp, file_fingerprint(stream_dir / "frames.parquet"), len(queries))
    summary_path = out.with_suffix(".json")
    if is_fresh(out, chash, fp) and summary_path.is_file():
        log.info("%s is fresh; skipping", out)
        return out

    localizer = make_localizer(method, mcfg, md)
    bonus_fn, verify_s, guided = None, None, None
    if mcfg.verify_top > 0:
        from pipeline.replay.verified import GuidedVerification, nearest_candidates, verified_bonus

        cand = nearest_candidates(queries, md, mcfg.verify_top, mcfg.distance)
        if mcfg.verify_guided > 0:  # verifies the nearest itself when uncached, sharing each frame's features
            guided = GuidedVerification(md, stream_dir, data["file"], condition, mcfg, cand)
            bonus_fn = guided.bonus
        else:
            gain, verify_s = verified_bonus(md, stream_dir, data["file"], condition, mcfg, cand)

            def bonus_fn(t: int, _localizer: Localizer) -> Bonus:
                return cand[t], gain[t]

    try:
        res = replay(localizer, queries, desc=f"{method} {stream_dir.name}", bonus_fn=bonus_fn)
    finally:
        if guided is not None:
            guided.save()  # what was verified is kept even when the replay stops
            verify_s = guided.base_seconds
    est_node = md.vertex_node[res["estimate"]]
    has_gt = (md.vertex_node >= 0).any() and any(v is not None for v in true_node)
    correct = metrics.correct_frames(est_node, true_node, inp.valid) if has_gt else [None] * n_frames
    top5_ids = [[int(md.vertex_ids[v]) for v in row if v >= 0] for row in res["top5"]]
    write_table(
        out,
        "localization",
        {
            "t": np.asarray(data["t"], dtype=np.float64),
            "frame": np.arange(n_frames, dtype=np.int32),
            "estimate": md.vertex_ids[res["estimate"]].astype(np.int32),
            "estimate_node": [int(v) if v >= 0 else None for v in est_node],
            "map_prob": res["map_prob"],
            "entropy": res["entropy"],
            "w_p": res["w_p"],
            "top5": top5_ids,
            "true_node": true_node,
            "correct": correct,
        },
        config_hash=chash,
        input_fingerprint=fp,
        extra={"method": method, "condition": condition, "stream": stream_dir.name},
    )
    kidnaps: list[int] = []
    kp = stream_dir / "kidnap.json"
    if kp.is_file():
        kidnaps = [int(k) for k in read_json(kp).get("kidnap_frames", [])]
    summary: dict[str, Any] = {
        "stream": stream_dir.name,
        "condition": condition,
        "method": method,
        "frames": n_frames,
        "vertices": md.n,
        "edges": int(md.edge_i.size),
        "mean_update_ms": float(res["latency_ms"].mean()),
        "p95_update_ms": float(np.percentile(res["latency_ms"], 95)),
        "verify_s_per_frame": verify_s,  # the verified likelihood's matching (once per stream + condition), s
        "verify_guided_per_frame": None
        if guided is None
        else guided.added / max(n_frames, 1),  # candidates added, count
        "verify_guided_s_per_frame": None if guided is None else guided.seconds / max(n_frames, 1),  # their matching, s
        "config": to_dict(mcfg),
    }
    if has_gt:
        difficult = [bool(x) for x in data.get("difficult", [None] * n_frames)]
        summary.update(
            metrics.summarize(
                est_node, true_node, correct, valid=inp.valid, gt_adjacency=md.gt_adjacency, difficult=difficult
            )
        )
        summary["reconverge_frames"] = [metrics.reconverge_frames(correct, k) for k in kidnaps]
    summary["wall_s"] = time.perf_counter() - start
    write_json(summary_path, summary, config_hash=chash, input_fingerprint=fp)
    acc = summary.get("accuracy")
    log.info(
        "%s %s/%s: %d frames, accuracy %s, %.2f ms/update",
        stream_dir.name,
        condition,
        method,
        n_frames,
        "n/a" if acc is None else f"{acc:.3f}",
        summary["mean_update_ms"],
    )
    return out
