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
    """Histograms of the calibration samples: inliers with tau marked, distance with d_VPR marked.

    Inlier counts span decades (0 for most anchor pairs, hundreds for the few that overlap), so the
    inlier axis is logarithmic above 1 (symlog: 0 keeps its own bin) and both count axes are
    logarithmic: the small high cluster that sets tau stays visible beside the large low one.
    """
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
    top = float(inliers.max()) if inliers.size else 1.0
    # bin 0 on its own, then log-spaced bins from 1 to the largest count
    bins_i = np.concatenate([[-0.5, 0.5], np.geomspace(1.0, max(top, 1.0) + 1.0, 30)[1:]]) if top >= 1 else 10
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
    ax1.set_xscale("symlog", linthresh=1.0)
    ax1.set_xlabel("RANSAC inliers vs anchor (log above 1)")
    ax2.set_xlabel("descriptor L2 distance to anchor")
    for ax in (ax1, ax2):
        ax.set_yscale("log")
        ax.set_ylabel("images (log)")
        ax.legend(fontsize=7)
    fallback = " (fallback values)" if cal.get("fallback_used") else ""
    fig.suptitle((title or run.root.name) + fallback, fontsize=10)
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def _series(records: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Records with node-level metrics grouped by the method's table name (+noise apart)."""
    from pipeline.report.markdown import method_label

    out: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        if not r.get("node"):
            continue
        name = method_label(r.get("method_key") or "ravel") + (" +noise" if r.get("noise") else "")
        out.setdefault(name, []).append(r)
    return out


def per_world_bars(records: Sequence[dict[str, Any]], out_png: Path, *, metric: str = "f1") -> Path | None:
    """Node-level ``metric`` (the headline level) per method: one row per method as the tables name
    it, one dot per simulated world, an open square per real collection, a diamond at the mean over
    the simulated worlds (the tables' mean; all runs when a method has no simulated one), written at
    the right; clean runs first, best first. A dot plot rather than grouped bars, so that ten worlds
    x ten methods stay readable at 100 %.
    """
    series = _series(records)
    if not series:
        return None

    def mean_of(rs: list[dict[str, Any]]) -> float:
        sim = [r for r in rs if r.get("generator")] or rs
        return float(np.mean([float(r["node"][metric]) for r in sim]))

    means = {k: mean_of(rs) for k, rs in series.items()}
    names = sorted(series, key=lambda k: (k.endswith("+noise"), -means[k]))
    worlds = sorted({r["world"] for rs in series.values() for r in rs})
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 1.6 + 0.3 * len(names)))
    cmap = plt.get_cmap("tab10" if len(worlds) <= 10 else "tab20")
    colour = {w: cmap(i % cmap.N) for i, w in enumerate(worlds)}
    real = {r["world"] for rs in series.values() for r in rs if not r.get("generator")}
    simulated = len(real) < len(worlds)
    for y, name in enumerate(names):
        for r in series[name]:
            x, c = float(r["node"][metric]), colour[r["world"]]
            if r["world"] in real and simulated:
                ax.scatter(x, y, s=22, marker="s", facecolors="none", edgecolors=c, zorder=2)
            else:
                ax.scatter(x, y, s=14, color=c, alpha=0.8, zorder=2)
        ax.scatter(means[name], y, s=50, marker="D", color="k", zorder=3)
        ax.text(1.01, y, f"{means[name]:.3f}", transform=ax.get_yaxis_transform(), va="center", fontsize=7)
    ax.text(1.01, -1, "mean", transform=ax.get_yaxis_transform(), va="center", fontsize=7, weight="bold")
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=8)
    ax.set_ylim(len(names) - 0.5, -1.5)
    ax.set_xlim(0, 1.0)
    what = "mean over the simulated worlds" if simulated and real else "mean"
    ax.set_xlabel(f"node-level {metric.upper() if metric == 'f1' else metric} (dots: worlds, diamond: {what})")
    ax.grid(axis="x", alpha=0.3)
    handles = [
        plt.Line2D(
            [],
            [],
            marker="s" if w in real and simulated else "o",
            ls="",
            markersize=4,
            label=w,
            color=colour[w],
            markerfacecolor="none" if w in real and simulated else colour[w],
        )
        for w in worlds[:20]
    ]
    ax.legend(
        handles=handles,
        fontsize=6,
        ncol=min(6, len(handles)),
        loc="upper center",
        frameon=False,
        bbox_to_anchor=(0.5, -0.12),
    )
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def pr_scatter(records: Sequence[dict[str, Any]], out_png: Path) -> Path | None:
    """Precision vs recall at node level, one colour per method (named as the tables do), one point per run."""
    series = _series(records)
    if not series:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    for name in sorted(series):
        pts = np.array([[r["node"]["recall"], r["node"]["precision"]] for r in series[name]])
        ax.scatter(pts[:, 0], pts[:, 1], s=22, label=name, alpha=0.85, marker="x" if name.endswith("+noise") else "o")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("node-level recall")
    ax.set_ylabel("node-level precision")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png
