"""Edge classification of a predicted map against ground-truth topology, at image and node level.

Every count is derived from edge lists and per-node image counts; no N x N matrix is formed, so
the cost is O(N + E + |GT|) in time and memory. The definitions (also in docs/evaluation.md):

* **Universe.** The run images with ``status == 'ok'`` whose ``path`` equals a dataset ``file``
  and whose dataset ``node_id`` is known. Edges touching any other image are dropped and counted.
* **Image level.** An unordered pair of distinct universe images ``(a, b)`` is *true* when
  ``node(a) == node(b)`` or ``{node(a), node(b)}`` is a ground-truth edge (rule
  ``same-or-adjacent``; with ``adjacent`` only the ground-truth edge counts). Predicted pairs are
  the rows of ``edges.parquet`` (deduplicated). Negatives are all ``N (N - 1) / 2`` pairs that are
  not true, so ``tn`` is what remains of the full pair count.
* **Node level.** Predicted image edges are mapped to node pairs; pairs inside one node are dropped
  and the rest deduplicated. True node pairs are the ground-truth edges between nodes that hold at
  least one universe image; negatives are the remaining pairs of such nodes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.errors import UserError

__all__ = [
    "TRUE_EDGE_RULES",
    "Universe",
    "confusion",
    "count_true_image_pairs",
    "dedupe_pairs",
    "false_edge_hops",
    "image_level",
    "join_images",
    "node_level",
    "pair_keys",
]

log = logging.getLogger(__name__)

TRUE_EDGE_RULES = ("same-or-adjacent", "adjacent")


@dataclass(frozen=True)
class Universe:
    """The images an evaluation counts, in increasing run ``image_id`` order.

    image_id: [N] run image ids; node: [N] ground-truth node of each image;
    xy_m: [N x 2] camera positions in the world frame (x, y on the floor), m, NaN when unknown;
    yaw_rad: [N] camera headings, rad (NaN when unknown); excluded: counts of dropped run images by reason.
    """

    image_id: np.ndarray
    node: np.ndarray
    xy_m: np.ndarray
    yaw_rad: np.ndarray
    excluded: dict[str, int] = field(default_factory=dict)

    @property
    def size(self) -> int:
        return int(self.image_id.size)

    def index_of(self, ids: np.ndarray) -> np.ndarray:
        """Position in the universe of each run image id ([E] int64), -1 for images outside it."""
        ids = np.asarray(ids, dtype=np.int64)
        if self.image_id.size == 0:
            return np.full(ids.shape, -1, dtype=np.int64)
        pos = np.searchsorted(self.image_id, ids)
        pos = np.clip(pos, 0, self.image_id.size - 1)
        return np.where(self.image_id[pos] == ids, pos, -1).astype(np.int64)


def join_images(run_images: pa.Table, dataset_images: pa.Table) -> Universe:
    """Join run images (``images``) to dataset images (``dataset_images``) on ``path == file``."""
    run = run_images.to_pydict()
    ds = dataset_images.to_pydict()
    by_file: dict[str, int] = {}
    for row, f in enumerate(ds["file"]):
        by_file[str(f).replace("\\", "/")] = row
    excluded = {"rejected": 0, "not_in_dataset": 0, "no_node": 0}
    ids: list[int] = []
    rows: list[int] = []
    for image_id, path, status in zip(run["image_id"], run["path"], run["status"]):
        if status != "ok":
            excluded["rejected"] += 1
            continue
        row = by_file.get(str(path).replace("\\", "/"))
        if row is None:
            excluded["not_in_dataset"] += 1
            continue
        if ds["node_id"][row] is None:
            excluded["no_node"] += 1
            continue
        ids.append(int(image_id))
        rows.append(row)
    if excluded["not_in_dataset"]:
        log.warning("%d accepted run images have no match in the dataset (ignored)", excluded["not_in_dataset"])
    if not ids:
        raise UserError(
            None,
            "no accepted run image matches a dataset image with a node id (run path == dataset file): "
            "was the run built from this dataset's images/ folder?",
        )
    order = np.argsort(np.asarray(ids, dtype=np.int64), kind="stable")
    idx = np.asarray(rows, dtype=np.int64)[order]

    def col(name: str) -> np.ndarray:
        values = ds.get(name)
        if values is None:
            return np.full(idx.size, np.nan)
        arr = np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)
        return arr[idx]

    node = np.asarray([int(ds["node_id"][r]) for r in idx], dtype=np.int64)
    xy = np.stack([col("x_m"), col("y_m")], axis=1)
    return Universe(
        image_id=np.asarray(ids, dtype=np.int64)[order],
        node=node,
        xy_m=xy,
        yaw_rad=col("yaw_rad"),
        excluded=excluded,
    )


def confusion(tp: int, fp: int, fn: int, tn: int) -> dict[str, Any]:
    """Counts plus precision, recall, F1 and accuracy (0.0 where a denominator is 0)."""
    tp, fp, fn, tn = int(tp), int(fp), int(fn), int(tn)
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    total = tp + fp + fn + tn
    accuracy = (tp + tn) / total if total else 0.0
    return {
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "tn": tn,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "accuracy": accuracy,
    }


def pair_keys(a: np.ndarray, b: np.ndarray, base: int) -> np.ndarray:
    """One int64 key per unordered pair of dense ids in [0, base): ``min * base + max``."""
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    return np.minimum(a, b) * np.int64(base) + np.maximum(a, b)


def dedupe_pairs(a: np.ndarray, b: np.ndarray, base: int) -> np.ndarray:
    """Sorted unique keys of the unordered pairs (a, b) with a != b (self pairs dropped)."""
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    keep = a != b
    return np.unique(pair_keys(a[keep], b[keep], base))


class _NodeIndex:
    """Dense indices for arbitrary node ids (universe nodes and ground-truth edge endpoints)."""

    def __init__(self, *arrays: np.ndarray) -> None:
        self.ids = np.unique(np.concatenate([np.asarray(x, dtype=np.int64).ravel() for x in arrays]))

    def __call__(self, ids: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.ids, np.asarray(ids, dtype=np.int64))

    @property
    def size(self) -> int:
        return max(int(self.ids.size), 1)


def count_true_image_pairs(
    node_of_image: np.ndarray, gt_a: np.ndarray, gt_b: np.ndarray, same_node: bool = True
) -> int:
    """Number of true unordered image pairs: sum_v C(n_v, 2) + sum over GT edges n_a * n_b.

    node_of_image: [N] node id of each image; gt_a, gt_b: [G] ground-truth edges (deduplicated
    by the caller, no self loops). ``same_node=False`` leaves out the first sum.
    """
    nodes, counts = np.unique(np.asarray(node_of_image, dtype=np.int64), return_counts=True)
    counts = counts.astype(np.int64)
    total = int(np.sum(counts * (counts - 1) // 2)) if same_node else 0
    if len(gt_a) and nodes.size:

        def images_at(ids: np.ndarray) -> np.ndarray:
            ids = np.asarray(ids, dtype=np.int64)
            pos = np.clip(np.searchsorted(nodes, ids), 0, nodes.size - 1)
            return np.where(nodes[pos] == ids, counts[pos], 0)

        total += int(np.sum(images_at(gt_a) * images_at(gt_b)))
    return total


def _gt_node_keys(index: _NodeIndex, gt_a: np.ndarray, gt_b: np.ndarray) -> np.ndarray:
    return dedupe_pairs(index(gt_a), index(gt_b), index.size)


def _clean_gt(gt_a: np.ndarray, gt_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected GT edges without self loops, as (min, max) arrays."""
    a = np.asarray(gt_a, dtype=np.int64)
    b = np.asarray(gt_b, dtype=np.int64)
    keep = a != b
    pairs = np.unique(np.stack([np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])], axis=1), axis=0)
    if pairs.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return pairs[:, 0], pairs[:, 1]


def _universe_pairs(universe: Universe, pred_i: np.ndarray, pred_j: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Predicted edges as unique (a, b) universe positions, a < b; also the number of dropped rows."""
    pi = universe.index_of(pred_i)
    pj = universe.index_of(pred_j)
    inside = (pi >= 0) & (pj >= 0)
    keys = dedupe_pairs(pi[inside], pj[inside], max(universe.size, 1))
    base = np.int64(max(universe.size, 1))
    return keys // base, keys % base, int(np.count_nonzero(~inside))


def image_level(
    universe: Universe,
    gt_a: np.ndarray,
    gt_b: np.ndarray,
    pred_i: np.ndarray,
    pred_j: np.ndarray,
    true_edge: str = "same-or-adjacent",
) -> tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray]:
    """Image-level confusion counts.

    gt_a, gt_b: [G] ground-truth node edges; pred_i, pred_j: [E] predicted edges (run image ids).
    Returns (metrics dict, a [E'] , b [E'] universe positions of the evaluated predicted edges,
    is_true [E'] bool) so callers can draw or inspect the classified edges.
    """
    if true_edge not in TRUE_EDGE_RULES:
        raise UserError("evaluate.true_edge", f"'{true_edge}' is not one of: {', '.join(TRUE_EDGE_RULES)}")
    same_node = true_edge == "same-or-adjacent"
    ga, gb = _clean_gt(gt_a, gt_b)
    a, b, dropped = _universe_pairs(universe, pred_i, pred_j)
    index = _NodeIndex(universe.node, ga, gb)
    gt_keys = _gt_node_keys(index, ga, gb)
    na = index(universe.node[a])
    nb = index(universe.node[b])
    is_true = np.isin(pair_keys(na, nb, index.size), gt_keys)
    if same_node:
        is_true |= na == nb
    n = universe.size
    positives = count_true_image_pairs(universe.node, ga, gb, same_node=same_node)
    tp = int(np.count_nonzero(is_true))
    fp = int(is_true.size - tp)
    fn = positives - tp
    tn = n * (n - 1) // 2 - tp - fp - fn
    out = confusion(tp, fp, fn, tn)
    out.update({"images": n, "pairs": n * (n - 1) // 2, "positives": positives, "edges_outside_universe": dropped})
    return out, a, b, is_true


def node_level(
    universe: Universe, gt_a: np.ndarray, gt_b: np.ndarray, pred_i: np.ndarray, pred_j: np.ndarray
) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """Node-level confusion counts over the nodes that hold at least one universe image, and where
    the false node edges land in the GT graph (``false_edges_by_gt_hops``, :func:`false_edge_hops`).

    Returns (metrics dict, keys of the predicted node pairs [P] and of the true node pairs [T]) with
    keys ``min * K + max`` over positions in ``np.unique(universe.node)`` (K observed nodes).
    """
    ga, gb = _clean_gt(gt_a, gt_b)
    observed = np.unique(universe.node)
    k = int(observed.size)
    seen = np.isin(ga, observed) & np.isin(gb, observed)
    unobservable = int(np.count_nonzero(~seen))
    ta = np.searchsorted(observed, ga[seen])
    tb = np.searchsorted(observed, gb[seen])
    width = max(k, 1)  # key = min * width + max
    true_keys = dedupe_pairs(ta, tb, width)
    a, b, _ = _universe_pairs(universe, pred_i, pred_j)
    na = np.searchsorted(observed, universe.node[a])
    nb = np.searchsorted(observed, universe.node[b])
    same = int(np.count_nonzero(na == nb))
    pred_keys = dedupe_pairs(na, nb, width)
    is_true = np.isin(pred_keys, true_keys)
    tp = int(np.count_nonzero(is_true))
    fp = int(pred_keys.size - tp)
    fn = int(true_keys.size - tp)
    tn = k * (k - 1) // 2 - tp - fp - fn
    out = confusion(tp, fp, fn, tn)
    out.update(
        {
            "nodes": k,
            "pairs": k * (k - 1) // 2,
            "positives": int(true_keys.size),
            "same_node_edges_dropped": same,
            "gt_edges_unobservable": unobservable,
        }
    )
    fp_keys = pred_keys[~is_true]
    out["false_edges_by_gt_hops"] = false_edge_hops(observed[fp_keys // width], observed[fp_keys % width], ga, gb)
    return out, pred_keys, true_keys


FALSE_EDGE_HOP_BINS = ("2", "3-5", "6+")  # GT hops between the two nodes of a false node edge


def false_edge_hops(fp_a: np.ndarray, fp_b: np.ndarray, gt_a: np.ndarray, gt_b: np.ndarray) -> dict[str, int]:
    """How far apart in the GT graph the two nodes of each false node edge are.

    fp_a, fp_b: [F] node ids of the false positive node pairs; gt_a, gt_b: [E] GT edges (node ids).
    Returns counts per bin of :data:`FALSE_EDGE_HOP_BINS`: 2 hops (a near miss: the nodes share a
    neighbour), 3-5, and 6+ (farther, or not connected at all). A breadth-first search of depth 5
    (networkx) per distinct source node; no node x node matrix.
    """
    import networkx as nx

    gt = nx.Graph()
    gt.add_edges_from((a, b) for a, b in zip(np.asarray(gt_a).tolist(), np.asarray(gt_b).tolist()) if a != b)
    depth_from: dict[int, dict[int, int]] = {}

    def depths(src: int) -> dict[int, int]:
        if src not in depth_from:
            depth_from[src] = nx.single_source_shortest_path_length(gt, src, cutoff=5) if src in gt else {src: 0}
        return depth_from[src]

    counts = dict.fromkeys(FALSE_EDGE_HOP_BINS, 0)
    for a, b in zip(np.asarray(fp_a).tolist(), np.asarray(fp_b).tolist()):
        h = depths(a).get(b)
        counts["6+" if h is None else "2" if h <= 2 else "3-5"] += 1
    return counts
