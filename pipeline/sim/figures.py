"""Figures of a simulated world: floor plan with the ground truth, and a contact sheet of views."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["contact_sheet", "floorplan"]


def floorplan(
    path: str | Path,
    occupancy: np.ndarray,
    origin_m: tuple[float, float],
    resolution_m: float,
    skeleton: np.ndarray,
    nodes_xy: np.ndarray,
    junction: np.ndarray,
    edges: np.ndarray,
    tangent_rad: np.ndarray,
    inflated: np.ndarray | None = None,
    streams: list[np.ndarray] | None = None,
    title: str = "",
) -> Path:
    """Floor plan PNG: occupancy (black), robot-inflated margin (grey), skeleton (light blue),
    GT edges (green), nodes (orange; junctions red) with their tangent heading ticks, and the
    recorded stream trajectories (thin coloured lines) when given.

    Args:
        occupancy: ``[ny x nx]`` 1 = blocked; skeleton: ``[ny x nx]`` bool.
        nodes_xy: ``[N x 2]`` m; junction: ``[N]`` bool; edges: ``[E x 2]`` node indices;
        tangent_rad: ``[N]``; streams: list of ``[T x 2]`` positions, m.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    ny, nx = occupancy.shape
    ext = (origin_m[0], origin_m[0] + nx * resolution_m, origin_m[1], origin_m[1] + ny * resolution_m)
    img = np.ones((ny, nx, 3))
    if inflated is not None:
        img[inflated.astype(bool)] = (0.82, 0.82, 0.82)
    img[occupancy.astype(bool)] = (0.1, 0.1, 0.1)
    img[skeleton.astype(bool)] = (0.55, 0.75, 1.0)
    w_in = max(6.0, min(16.0, nx * resolution_m * 0.55))
    fig, ax = plt.subplots(figsize=(w_in, w_in * ny / nx + 0.6), dpi=110)
    ax.imshow(img, origin="lower", extent=ext, interpolation="nearest")
    if len(edges):
        segs = np.stack([nodes_xy[edges[:, 0]], nodes_xy[edges[:, 1]]], axis=1)
        ax.add_collection(LineCollection(segs, colors="tab:green", linewidths=1.0))
    for i, s in enumerate(streams or []):
        ax.plot(s[:, 0], s[:, 1], lw=0.8, color=f"C{(i + 4) % 10}", alpha=0.8)
    if len(nodes_xy):
        L = 0.25
        tx = np.stack([nodes_xy[:, 0], nodes_xy[:, 0] + L * np.cos(tangent_rad)], axis=1)
        ty = np.stack([nodes_xy[:, 1], nodes_xy[:, 1] + L * np.sin(tangent_rad)], axis=1)
        ax.add_collection(LineCollection(np.stack([tx, ty], axis=2), colors="tab:purple", linewidths=0.7))
        ax.scatter(nodes_xy[~junction, 0], nodes_xy[~junction, 1], s=7, c="tab:orange", zorder=3)
        ax.scatter(nodes_xy[junction, 0], nodes_xy[junction, 1], s=12, c="tab:red", zorder=4)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_title(title or f"{len(nodes_xy)} nodes, {len(edges)} GT edges")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def contact_sheet(path: str | Path, images: list[np.ndarray], labels: list[str] | None = None, cols: int = 4) -> Path:
    """Grid of sample views (``[H x W x 3]`` uint8 each, same size) with small labels, as a PNG."""
    import cv2

    if not images:
        raise ValueError("no images for the contact sheet")
    h, w = images[0].shape[:2]
    rows = math.ceil(len(images) / cols)
    sheet = np.full((rows * (h + 4), cols * (w + 4), 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        tile = np.ascontiguousarray(im[..., ::-1])
        if labels:
            cv2.putText(tile, labels[i], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        sheet[r * (h + 4) : r * (h + 4) + h, c * (w + 4) : c * (w + 4) + w] = tile
    cv2.imwrite(str(path), sheet)
    return Path(path)
