"""``evaluate``: score a map (RUN/edges.parquet) against a dataset's ground-truth topology.

Writes ``RUN/metrics.parquet`` (table ``metrics``, one row per level: ``image`` and ``node``) and
``RUN/evaluation.json`` (the same numbers, structural statistics of the predicted and the
ground-truth graphs, the wall-crossing share of the predicted edges, the definitions used and the
fingerprints of every input). The definitions are in :mod:`pipeline.evaluate.metrics` and
docs/evaluation.md. The stage is skipped when both outputs are fresh.

Submodules: ``metrics`` (confusion counts), ``structure`` (graph statistics, wall crossings),
``posegt`` (ground truth from camera poses for real collections), ``correlation`` (Pearson r of
descriptor similarity vs inliers).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import (
    DatasetLayout,
    RunLayout,
    file_fingerprint,
    fingerprint,
    is_fresh,
    read_table,
    write_json,
    write_table,
)
from pipeline.config import EvaluateConfig, config_hash, to_dict
from pipeline.errors import UserError

__all__ = ["DEFINITIONS", "EVALUATION_VERSION", "evaluate", "main"]

log = logging.getLogger(__name__)

EVALUATION_VERSION = 2  # bump when a definition below changes (invalidates cached evaluations)

DEFINITIONS = {
    "universe": "run images with status 'ok' whose path equals a dataset file with a known node_id",
    "image_true_pair": "unordered pair of distinct universe images whose nodes are equal or joined by a GT edge "
    "(rule same-or-adjacent; rule adjacent: GT edge only)",
    "image_predicted_pair": "a row of edges.parquet between two universe images (deduplicated)",
    "image_negatives": "all N(N-1)/2 universe pairs minus the true pairs; tn = pairs - tp - fp - fn",
    "node_true_pair": "a GT edge between two nodes that each hold at least one universe image",
    "node_predicted_pair": "a predicted image edge mapped to its two nodes; same-node edges are dropped, "
    "the rest deduplicated",
    "node_negatives": "all K(K-1)/2 pairs of observed nodes minus the true node pairs",
    "precision_recall_f1": "tp/(tp+fp), tp/(tp+fn), harmonic mean; 0 when the denominator is 0",
    "accuracy": "(tp+tn)/pairs",
    "structure": "hop-count statistics on the largest connected component; exact up to 2000 vertices, "
    "sampled BFS sources above (diameter is then a lower bound)",
    "false_node_edges_by_gt_hops": "false positive node pairs counted by the GT-graph hop distance between "
    "their nodes: 2 (a near miss: they share a GT neighbour), 3-5, 6+ (farther, or not connected)",
    "wall_crossing": "share of predicted edges whose straight segment between the two camera positions "
    "passes a cell of the raw occupancy grid equal to 1, sampled every resolution/2 (end points excluded)",
}


def _inputs(run: RunLayout, gt: DatasetLayout) -> dict[str, str]:
    """Fingerprints of every file the evaluation reads (absent optional files are left out)."""
    paths = {
        "edges": run.edges,
        "run_images": run.images,
        "dataset_images": gt.images,
        "gt_edges": gt.gt_edges,
        "nodes": gt.nodes,
        "occupancy": gt.occupancy,
        "occupancy_json": gt.occupancy_json,
    }
    return {k: file_fingerprint(p) for k, p in paths.items() if p.is_file()}


def _require(path: Path, what: str) -> None:
    if not Path(path).is_file():
        raise UserError(path, f"not found ({what})")


def evaluate(cfg: EvaluateConfig, run: RunLayout, gt: DatasetLayout) -> dict[str, Any]:
    """Compute the evaluation (nothing written): the dict that goes into evaluation.json."""
    from pipeline.evaluate import metrics as em
    from pipeline.evaluate import structure as es

    _require(run.edges, "the map; run build first")
    _require(run.images, "run build first")
    _require(gt.images, "dataset images table")
    _require(gt.gt_edges, "ground-truth topology; real collections get one from posegt")
    universe = em.join_images(read_table(run.images, "images"), read_table(gt.images, "dataset_images"))
    edges = read_table(run.edges, "edges", columns=["i", "j", "weight", "kind"])
    pi = edges.column("i").to_numpy().astype(np.int64)
    pj = edges.column("j").to_numpy().astype(np.int64)
    gte = read_table(gt.gt_edges, "gt_edges", columns=["node_a", "node_b"])
    ga = gte.column("node_a").to_numpy().astype(np.int64)
    gb = gte.column("node_b").to_numpy().astype(np.int64)

    image_m, a, b, is_true = em.image_level(universe, ga, gb, pi, pj, cfg.true_edge)
    node_m, pred_keys, true_keys = em.node_level(universe, ga, gb, pi, pj)
    observed = np.unique(universe.node)
    k = max(int(observed.size), 1)
    structure = {
        "image_graph": es.graph_structure(universe.size, a, b),
        "node_graph": es.graph_structure(int(observed.size), pred_keys // k, pred_keys % k),
        "gt_node_graph": es.graph_structure(int(observed.size), true_keys // k, true_keys % k),
    }

    walls: dict[str, Any] = {"available": False}
    occ = es.load_occupancy(gt.occupancy, gt.occupancy_json)
    if occ is not None:
        blocked, resolution, origin = occ
        p0, p1 = universe.xy_m[a], universe.xy_m[b]
        known = np.isfinite(p0).all(axis=1) & np.isfinite(p1).all(axis=1)
        crossing = es.wall_crossings(p0[known], p1[known], blocked, resolution, origin)
        n_cross = int(np.count_nonzero(crossing))
        n_eval = int(np.count_nonzero(known))
        walls = {
            "available": True,
            "edges_tested": n_eval,
            "crossing": n_cross,
            "share": n_cross / n_eval if n_eval else 0.0,
            "crossing_true_edges": int(np.count_nonzero(crossing & is_true[known])),
            "crossing_false_edges": int(np.count_nonzero(crossing & ~is_true[known])),
            "resolution_m": resolution,
        }
    kinds: dict[str, int] = {}
    for kind in edges.column("kind").to_pylist():
        kinds[kind] = kinds.get(kind, 0) + 1
    return {
        "evaluation_version": EVALUATION_VERSION,
        "image": image_m,
        "node": node_m,
        "universe": {"images": universe.size, "nodes": int(observed.size), "excluded": universe.excluded},
        "predicted_edges": {"rows": int(edges.num_rows), "by_kind": kinds},
        "structure": structure,
        "wall_crossing": walls,
        "definitions": DEFINITIONS,
        "config": to_dict(cfg),
        "run": str(run.root),
        "dataset": str(Path(gt.root).resolve()),
    }


def main(cfg: EvaluateConfig, run: RunLayout, gt: DatasetLayout) -> Path:
    """Evaluate ``run`` against ``gt``; write run.metrics and run.evaluation; return run.evaluation."""
    inputs = _inputs(run, gt)
    cfg_hash = config_hash(cfg, {"evaluation_version": EVALUATION_VERSION})
    input_fp = fingerprint(inputs, str(Path(gt.root).resolve()))
    if is_fresh(run.metrics, cfg_hash, input_fp) and is_fresh(run.evaluation, cfg_hash, input_fp):
        log.info("evaluation is up to date: %s", run.evaluation)
        return run.evaluation
    result = evaluate(cfg, run, gt)
    result["inputs"] = inputs
    rows: dict[str, list[Any]] = {
        name: [] for name in ("level", "tp", "fp", "fn", "tn", "precision", "recall", "f1", "accuracy")
    }
    for level in ("image", "node"):
        rows["level"].append(level)
        for name in ("tp", "fp", "fn", "tn", "precision", "recall", "f1", "accuracy"):
            rows[name].append(result[level][name])
    write_table(run.metrics, "metrics", rows, config_hash=cfg_hash, input_fingerprint=input_fp)
    write_json(run.evaluation, result, config_hash=cfg_hash, input_fingerprint=input_fp)
    im, nm = result["image"], result["node"]
    log.info(
        "image level P=%.4f R=%.4f F1=%.4f Acc=%.4f; node level P=%.4f R=%.4f F1=%.4f",
        im["precision"],
        im["recall"],
        im["f1"],
        im["accuracy"],
        nm["precision"],
        nm["recall"],
        nm["f1"],
    )
    return run.evaluation
