"""Report figures (matplotlib, Agg backend, PNG): the map on the floor plan, calibration histograms,
per-world bars and a precision-recall scatter of methods.

Every function returns the PNG path, or None when its inputs are absent (a run without ground
truth, without calibration samples, ...), so a report shows what exists and says what does not.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import DatasetLayout, RunLayout, read_json, read_table

__all__ = ["calibration_histograms", "floorplan_graph", "per_world_bars", "pr_scatter", "pyplot"]

log = logging.getLogger(__name__)

COLOURS = {"tp": "#2a9d3a", "fp": "#d62728", "missed": "#ff9f1c", "camera": "#1f3b73", "wall": "#9a9a9a"}


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def floorplan_graph(
    run: RunLayout, gt: DatasetLayout, out_png: Path, *, title: str = "", true_edge: str = "same-or-adjacent"
) -> Path | None:
    """Predicted edges on the floor plan: true positives, false positives, missed GT node edges.

    Image edges are drawn between the two camera positions of the dataset; missed edges are the
    ground-truth node edges no predicted edge covers (node level), drawn between node positions.
    """
    from matplotlib.collections import LineCollection

    from pipeline.evaluate import metrics as em
    from pipeline.evaluate import structure as es

    if not (run.edges.is_file() and run.images.is_file() and gt.images.is_file() and gt.gt_edges.is_file()):
        return None
    universe = em.join_images(read_table(run.images, "images"), read_table(gt.images, "dataset_images"))
    if not np.isfinite(universe.xy_m).all():
        log.info("no camera positions in %s: no floor-plan figure", gt.images)
        return None
    edges = read_table(run.edges, "edges", columns=["i", "j"])
    pi = edges.column("i").to_numpy().astype(np.int64)
    pj = edges.column("j").to_numpy().astype(np.int64)
    gte = read_table(gt.gt_edges, "gt_edges", columns=["node_a", "node_b"])
    ga = gte.column("node_a").to_numpy().astype(np.int64)
    gb = gte.column("node_b").to_numpy().astype(np.int64)
    _, a, b, is_true = em.image_level(universe, ga, gb, pi, pj, true_edge)
    _, pred_keys, true_keys = em.node_level(universe, ga, gb, pi, pj)
    observed = np.unique(universe.node)
    k = max(int(observed.size), 1)
    node_xy = np.zeros((observed.size, 2))
    pos = np.searchsorted(observed, universe.node)
    np.add.at(node_xy, pos, universe.xy_m)
    node_xy /= np.bincount(pos, minlength=observed.size)[:, None]
    if gt.nodes.is_file():
        nodes = read_table(gt.nodes, "nodes", columns=["node_id", "x_m", "y_m"]).to_pydict()
        lookup = {n: (x, y) for n, x, y in zip(nodes["node_id"], nodes["x_m"], nodes["y_m"])}
        for idx, n in enumerate(observed.tolist()):
            if n in lookup:
                node_xy[idx] = lookup[n]
    missed = true_keys[~np.isin(true_keys, pred_keys)]

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 6.0))
    occ = es.load_occupancy(gt.occupancy, gt.occupancy_json)
    if occ is not None:
        blocked, res, (x0, y0) = occ
        h, w = blocked.shape
        ax.imshow(
            np.where(blocked, 0.55, 1.0),
            cmap="gray",
            vmin=0,
            vmax=1,
            origin="lower",
            extent=(x0, x0 + w * res, y0, y0 + h * res),
            interpolation="nearest",
        )
    xy = universe.xy_m
    seg = np.stack([xy[a], xy[b]], axis=1)
    miss = np.stack([node_xy[missed // k], node_xy[missed % k]], axis=1) if missed.size else np.zeros((0, 2, 2))
    ax.add_collection(LineCollection(miss, colors=COLOURS["missed"], linewidths=1.2, linestyles="--", zorder=2))
    ax.add_collection(LineCollection(seg[is_true], colors=COLOURS["tp"], linewidths=0.9, alpha=0.8, zorder=3))
    ax.add_collection(LineCollection(seg[~is_true], colors=COLOURS["fp"], linewidths=0.9, alpha=0.8, zorder=4))
    ax.scatter(xy[:, 0], xy[:, 1], s=6, c=COLOURS["camera"], zorder=5)
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color=COLOURS["tp"], label=f"true positive ({int(is_true.sum())})"),
        Line2D([], [], color=COLOURS["fp"], label=f"false positive ({int((~is_true).sum())})"),
        Line2D([], [], color=COLOURS["missed"], ls="--", label=f"missed GT node edge ({missed.size})"),
    ]
    ax.legend(handles=handles, loc="best", fontsize=8, framealpha=0.9)
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")  # widen the short side rather than shrink the axes
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or run.root.name, fontsize=10)
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def calibration_histograms(run: RunLayout, out_png: Path, *, title: str = "") -> Path | None:
    """Histograms of the calibration samples: inliers with tau marked, distance with d_VPR marked."""
    if not run.calibration_samples.is_file():
        return None
    t = read_table(run.calibration_samples, "calibration_samples").to_pydict()
    cal = read_json(run.calibration) if run.calibration.is_file() else {}
    inliers = np.asarray(t["inliers"], dtype=np.float64)
    dist = np.asarray(t["distance"], dtype=np.float64)
    cluster = np.asarray(t["cluster"], dtype=object)
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9.0, 3.4))
    groups = [("high", "tab:green"), ("low", "tab:gray"), ("none", "tab:blue")]
    bins_i = np.histogram_bin_edges(inliers, bins=30) if inliers.size else 10
    bins_d = np.histogram_bin_edges(dist, bins=30) if dist.size else 10
    for name, colour in groups:
        m = cluster == name
        if m.any():
            ax1.hist(inliers[m], bins=bins_i, color=colour, alpha=0.7, label=name)
            ax2.hist(dist[m], bins=bins_d, color=colour, alpha=0.7, label=name)
    tau, d_vpr = cal.get("tau"), cal.get("d_vpr")
    if tau is not None:
        ax1.axvline(float(tau), color="k", ls="--", label=f"tau = {float(tau):.1f}")
    if d_vpr is not None:
        ax2.axvline(float(d_vpr), color="k", ls="--", label=f"d_VPR = {float(d_vpr):.3f}")
    ax1.set_xlabel("RANSAC inliers vs anchor")
    ax2.set_xlabel("descriptor L2 distance to anchor")
    for ax in (ax1, ax2):
        ax.set_ylabel("images")
        ax.legend(fontsize=7)
    fallback = " (fallback values)" if cal.get("fallback_used") else ""
    fig.suptitle((title or run.root.name) + fallback, fontsize=10)
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def per_world_bars(records: Sequence[dict[str, Any]], out_png: Path, *, metric: str = "f1") -> Path | None:
    """Grouped bars of one image-level metric: one group per world, one bar per method."""
    rows = [r for r in records if r.get("metrics")]
    if not rows:
        return None
    worlds = sorted({r["world"] for r in rows})
    methods = sorted({r["method"] for r in rows})
    value = {(r["world"], r["method"]): [] for r in rows}
    for r in rows:
        value[(r["world"], r["method"])].append(float(r["metrics"][metric]))
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(5.0, 1.0 + 0.9 * len(worlds) * max(1, len(methods)) * 0.4), 3.6))
    width = 0.8 / len(methods)
    x = np.arange(len(worlds))
    for m, method in enumerate(methods):
        ys = [np.mean(value[(w, method)]) if (w, method) in value else np.nan for w in worlds]
        ax.bar(x + (m - (len(methods) - 1) / 2) * width, ys, width, label=method)
    ax.set_xticks(x)
    ax.set_xticklabels(worlds, rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel(f"image-level {metric}")
    ax.legend(fontsize=7, ncol=min(len(methods), 4))
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def pr_scatter(records: Sequence[dict[str, Any]], out_png: Path) -> Path | None:
    """Precision vs recall (image level), one colour per method, one point per run."""
    rows = [r for r in records if r.get("metrics")]
    if not rows:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4.8, 4.2))
    for method in sorted({r["method"] for r in rows}):
        pts = np.array([[r["metrics"]["recall"], r["metrics"]["precision"]] for r in rows if r["method"] == method])
        ax.scatter(pts[:, 0], pts[:, 1], s=28, label=method, alpha=0.85)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png
