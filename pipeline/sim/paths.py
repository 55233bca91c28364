"""Node-path query streams of a simulated world (``pipeline paths WORLD``).

The paper localizes its robot along random paths through each scene and scores the MAP estimate
at every node the path visits ("Nodes / Success / Fail" of its BPL table). This stage writes that
protocol as ordinary streams, ``WORLD/streams/path00 ..``, so ``pipeline localize`` and the replay
workflow treat them like the continuous trajectories: each path visits ``nodes`` GT nodes along
shortest-path legs (:func:`pipeline.sim.streams.plan_node_path`) and renders one view per node,
from a pose a few centimetres and degrees off the node, looking along the node's mapping heading
nearest to the direction of travel (the paper's nodes carry two views each, along and against the
skeleton tangent; a heading the map never saw from a node cannot be recognised there by any
retrieval). The mapping images stay untouched (a path is rendered afresh with the world's camera,
so a query is never a copy of a map image).

With ``views`` (default) each path also has a *map-view* twin, ``viewNN``: the same route, but
the query at each node is the world's own mapping photo of that node with the heading the path
looks along (a copy of the file; pose and node from ``images.parquet``). That is the protocol of
the paper's perturbation table (its appendix: "the processed images were treated as robot
observations, while the original images served as the node images in the topological graph"):
the replay perturbs the photo the map holds, so the conditions measure robustness to the
perturbation alone, without the novel pose of a rendered path on top.

Freshness: a path's ``frames.parquet`` carries the hash of the PathsConfig and the world's
``world.json`` fingerprint; a re-run with both unchanged skips it.
"""

from __future__ import annotations

import logging
import math
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.artifacts import DatasetLayout, file_fingerprint, is_fresh, read_json, read_table
from pipeline.config import PathsConfig, config_hash
from pipeline.errors import UserError
from pipeline.log import progress

if TYPE_CHECKING:
    from pipeline.sim.streams import StreamPlan

__all__ = ["PATH_PREFIX", "VIEW_PREFIX", "main", "path_name", "view_name"]

log = logging.getLogger(__name__)

PATH_PREFIX = "path"  # stream names path00, path01, ...
VIEW_PREFIX = "view"  # their map-view twins view00, view01, ...


def path_name(i: int) -> str:
    return f"{PATH_PREFIX}{i:02d}"


def view_name(i: int) -> str:
    return f"{VIEW_PREFIX}{i:02d}"


def main(cfg: PathsConfig, world: Path) -> list[Path]:
    """Write ``cfg.paths`` node-path streams into ``world/streams/`` (and their map-view twins
    with ``cfg.views``); returns their directories, the paths first.

    Args:
        cfg: number of paths, nodes per path, pose jitter and seed (see PathsConfig).
        world: a simulated dataset directory (``pipeline simulate``); a real dataset, a missing
            world or one without a rendered mesh raises UserError.
    """
    from pipeline.sim import streams
    from pipeline.sim.dataset import save_jpg, write_frames
    from pipeline.sim.render import load_renderer

    if cfg.paths < 0 or cfg.nodes < 1:
        raise UserError("paths", f"paths must be >= 0 and nodes >= 1 (got {cfg.paths} and {cfg.nodes})")
    if cfg.jitter_m < 0 or cfg.jitter_yaw_deg < 0:
        raise UserError("paths", "jitter_m and jitter_yaw_deg must be >= 0")
    layout = DatasetLayout(Path(world))
    if not layout.world_json.is_file():
        raise UserError(layout.world_json, "missing: not a simulated world (run `pipeline simulate` first)")
    info = read_json(layout.world_json)
    nodes = read_table(layout.nodes, "nodes").to_pydict()
    gt = read_table(layout.gt_edges, "gt_edges").to_pydict()
    occ_info = read_json(layout.occupancy_json)
    occupancy = np.load(layout.occupancy, allow_pickle=False).astype(bool)
    nodes_xy = np.stack([np.asarray(nodes["x_m"]), np.asarray(nodes["y_m"])], axis=1)
    edges = np.stack([np.asarray(gt["node_a"]), np.asarray(gt["node_b"])], axis=1).astype(np.int64)
    if len(edges) == 0:
        raise UserError(layout.gt_edges, "has no edge: no node path to walk")
    images = read_table(layout.images, "dataset_images").to_pydict()
    view_yaw: list[list[float]] = [[] for _ in range(len(nodes_xy))]
    for node, yaw in zip(images["node_id"], images["yaw_rad"], strict=True):
        view_yaw[int(node)].append(float(yaw))
    chash = config_hash(cfg)
    fp = file_fingerprint(layout.world_json)
    scene = str(info.get("scene") or layout.root.name)
    k = int(info.get("seed", 0))
    renderer = None
    out: list[Path] = []
    views: list[Path] = []

    def plan(i: int, jitter_m: float, jitter_yaw_deg: float) -> StreamPlan:
        # the route is drawn before the jitter, so a path and its map-view twin visit the same nodes
        return streams.plan_node_path(
            np.random.default_rng([cfg.seed, k, 500 + i]),
            nodes_xy,
            np.asarray(nodes["junction"], bool),
            edges,
            np.asarray(gt["geodesic_m"], np.float64),
            cfg.nodes,
            free=~occupancy,
            origin_m=(float(occ_info["origin_m"][0]), float(occ_info["origin_m"][1])),
            resolution_m=float(occ_info["resolution_m"]),
            jitter_m=jitter_m,
            jitter_yaw_rad=math.radians(jitter_yaw_deg),
            min_goal_m=cfg.min_goal_m,
            dt_s=cfg.dt_s,
            view_yaw=[np.asarray(v) for v in view_yaw],
        )

    for i in range(cfg.paths):
        sdir = layout.stream(path_name(i))
        frames = sdir / "frames.parquet"
        out.append(sdir)
        if cfg.views:
            vdir = layout.stream(view_name(i))
            views.append(vdir)
            if is_fresh(vdir / "frames.parquet", chash, fp):
                log.info("%s: up to date, skipping", vdir)
            else:
                _write_view(vdir, layout, plan(i, 0.0, 0.0), images, chash, fp, cfg.dt_s)
        if is_fresh(frames, chash, fp):
            log.info("%s: up to date, skipping", sdir)
            continue
        if renderer is None:
            renderer = load_renderer(layout.root)
        p = plan(i, cfg.jitter_m, cfg.jitter_yaw_deg)
        if sdir.exists():
            shutil.rmtree(sdir)
        (sdir / "images").mkdir(parents=True)
        files = []
        for j in progress(range(cfg.nodes), desc=f"{scene} {path_name(i)}", total=cfg.nodes, unit="node"):
            img = renderer.render(float(p.xy[j, 0]), float(p.xy[j, 1]), float(p.yaw[j]))
            fname = f"{j:06d}.jpg"
            save_jpg(sdir / "images" / fname, img, int(info.get("config", {}).get("jpeg_quality", 92)))
            files.append(fname)
        # frames.parquet last: it marks the path as complete
        write_frames(frames, p, files, chash, fp, {"protocol": "node-path", "dt_s": cfg.dt_s})
        log.info("%s: %d nodes (%d difficult) -> %s", scene, cfg.nodes, int(p.difficult.sum()), sdir)
    return out + views


def _write_view(
    sdir: Path, layout: DatasetLayout, plan: StreamPlan, images: dict, chash: str, fp: str, dt_s: float
) -> None:
    """Write ``sdir``, the map-view twin of a node path: at each route node (``plan`` without
    jitter) a copy of the node's mapping photo whose heading is the one the path looks along."""
    from pipeline.sim.dataset import write_frames
    from pipeline.sim.streams import StreamPlan
    from pipeline.sim.worlds import wrap_angle

    node = np.asarray(images["node_id"], dtype=np.int64)
    yaw = np.asarray(images["yaw_rad"], dtype=np.float64)
    picks = []
    for v, heading in zip(plan.node_id, plan.yaw, strict=True):
        own = np.flatnonzero(node == int(v))
        if own.size == 0:
            raise UserError(layout.images, f"node {int(v)} has no mapping photo: no map-view stream")
        picks.append(int(own[np.argmin(np.abs(wrap_angle(yaw[own] - heading)))]))
    if sdir.exists():
        shutil.rmtree(sdir)
    (sdir / "images").mkdir(parents=True)
    files = []
    for j, r in enumerate(picks):
        src = layout.images_dir / images["file"][r]
        fname = f"{j:06d}{src.suffix}"
        shutil.copyfile(src, sdir / "images" / fname)
        files.append(fname)
    xy = np.stack([np.asarray(images["x_m"], np.float64)[picks], np.asarray(images["y_m"], np.float64)[picks]], axis=1)
    own_plan = StreamPlan(t=plan.t, xy=xy, yaw=yaw[picks], node_id=node[picks], difficult=plan.difficult)
    extra = {"protocol": "map-view", "dt_s": dt_s, "image_ids": [int(images["image_id"][r]) for r in picks]}
    # frames.parquet last: it marks the view stream as complete
    write_frames(sdir / "frames.parquet", own_plan, files, chash, fp, extra)
    log.info("%s: %d nodes, the map's own photos -> %s", layout.root.name, len(picks), sdir)
