"""Dataset writer: ``python -m pipeline simulate --scene home-0 --out DATASET``.

Writes the dataset directory contract of DESIGN.md for one generated world:

    DATASET/images/n{node:04d}_k{k}.jpg      mapping photos (2 of the K headings per node)
    DATASET/images.parquet                  'dataset_images': image_id, file, node_id, x_m, y_m, yaw_rad
    DATASET/nodes.parquet                   'nodes': node_id, x_m, y_m, junction
    DATASET/gt_edges.parquet                'gt_edges': node_a < node_b, geodesic_m
    DATASET/occupancy.npy + occupancy.json  2D slice, uint8, 1 = blocked, [row = y, col = x]
    DATASET/camera.json                     PINHOLE intrinsics (see pipeline.sim.render)
    DATASET/world.json                      scene, family, seed, scale, counts, rooms, lights, textures
    DATASET/world_mesh.npz + textures/*.png the mesh and textures, to re-render the world later
    DATASET/streams/<name>/images/*.jpg + frames.parquet   recorded trajectories
    DATASET/floorplan.png, contact_sheet.png figures

Benchmark worlds (scale 1) are sized so their mapping-image count lands near the paper's
number for that world (home 540, 226, 332, 216, 342; commercial 474, 398, 298, 388, 380) and
always inside the paper's range 216..540: the generator's size knob is searched (a few tries,
each a layout + ground truth, ~1 s) for the seed. Re-running with the same config skips the
work (world.json is written last and records the config hash).
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.artifacts import DatasetLayout, is_fresh, write_json, write_table
from pipeline.config import SimConfig, config_hash, to_dict
from pipeline.errors import UserError
from pipeline.log import progress
from pipeline.sim import groundtruth
from pipeline.sim.worlds import World, default_seed, default_units, generate, nearest_rect, parse_scene

if TYPE_CHECKING:
    from pipeline.sim.streams import StreamPlan

__all__ = ["GENERATOR_VERSION", "PAPER_IMAGES", "build_world", "main", "room_lookup", "save_jpg", "write_frames"]

log = logging.getLogger(__name__)

GENERATOR_VERSION = "sim-2"  # bump when the generator or recipe changes what a seed produces (sim-2: surface wear)
PAPER_IMAGES = {
    "home": (540, 226, 332, 216, 342),
    "commercial": (474, 398, 298, 388, 380),
}
PAPER_RANGE = (216, 540)


def build_world(
    scene: str, seed: int, scale: float, images_per_node: int = 2, robot_radius_m: float = 0.2, clutter: float = 0.0
) -> tuple[World, groundtruth.GroundTruth]:
    """Generate the world and its ground truth; at scale 1 search the size knob so the image count
    lands near the paper's count for the size class (and inside 216..540)."""
    family, k = parse_scene(scene)
    if seed < 0:
        seed = default_seed(family, k)
    params = groundtruth.GTParams(robot_radius_m=robot_radius_m)
    units = default_units(family, k, scale)
    if abs(scale - 1.0) > 1e-9:
        world = generate(scene, seed, scale, units, clutter)
        return world, groundtruth.compute(world, params)
    target = PAPER_IMAGES[family][k % 5]
    lo, hi = max(PAPER_RANGE[0], int(0.8 * target)), min(PAPER_RANGE[1], int(1.2 * target))
    tried: dict[int, tuple[World, groundtruth.GroundTruth, int]] = {}
    for _ in range(8):
        world = generate(scene, seed, scale, units, clutter)
        gt = groundtruth.compute(world, params)
        n_img = len(gt.nodes_xy) * images_per_node
        tried[units] = (world, gt, n_img)
        log.info("%s seed %d: size knob %d -> %d images (target %d)", scene, seed, units, n_img, target)
        if lo <= n_img <= hi:
            return world, gt
        nxt = units - 1 if n_img > hi else units + 1
        if nxt < 1 or nxt in tried:
            break
        units = nxt
    # closest to the target among the tries that are inside the paper's range, else closest overall
    inside = {u: v for u, v in tried.items() if PAPER_RANGE[0] <= v[2] <= PAPER_RANGE[1]}
    pool = inside or tried
    best = min(pool, key=lambda u: (abs(pool[u][2] - target), u))
    return pool[best][0], pool[best][1]


def room_lookup(world_json: dict[str, Any]) -> tuple[Any, np.ndarray]:
    """``(lookup(xy [T x 2]) -> room index [T], aliasing [R] bool)`` from a world.json payload."""
    rooms = world_json["rooms"]
    rects = np.array([r["rect_m"] for r in rooms], np.float64)
    counts: dict[int, int] = {}
    for r in rooms:
        if r["kind"] not in ("corridor", "connector"):
            counts[r["texture_set"]] = counts.get(r["texture_set"], 0) + 1
    alias = np.array(
        [r["kind"] not in ("corridor", "connector") and counts.get(r["texture_set"], 0) > 1 for r in rooms], bool
    )

    def lookup(xy: np.ndarray) -> np.ndarray:
        return nearest_rect(rects, xy)

    return lookup, alias


def _choose_views(cfg: SimConfig, n_nodes: int, rng: np.random.Generator) -> np.ndarray:
    """``[N x images_per_node]`` heading indices k per node.

    ``views = tangent``: k = 0 (along the tangent) and k = K/2 (its opposite), then the others
    in the order K/4, 3K/4, ...; ``views = random``: a seeded choice without replacement.
    """
    K, m = cfg.headings, cfg.images_per_node
    if m > K:
        raise UserError("sim.images_per_node", f"{m} views per node but only {K} headings")
    if cfg.views == "tangent":
        order = [0, K // 2] + [k for k in range(K) if k not in (0, K // 2)]
        order = list(dict.fromkeys(order))[:m]
        return np.tile(np.array(order, np.int64), (n_nodes, 1))
    if cfg.views == "random":
        return np.stack([rng.choice(K, size=m, replace=False) for _ in range(n_nodes)]).astype(np.int64)
    raise UserError("sim.views", f"unknown view choice '{cfg.views}' (tangent | random)")


def save_jpg(path: Path, img: np.ndarray, quality: int) -> None:
    import cv2

    if not cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]):
        raise OSError(f"could not write {path}")


def write_frames(path: Path, plan: StreamPlan, files: list[str], chash: str, fp: str, extra: dict[str, Any]) -> Path:
    """Write a stream's ``frames.parquet`` (schema ``frames``) from its plan and image file names."""
    return write_table(
        path,
        "frames",
        {
            "t": plan.t,
            "file": files,
            "x_m": plan.xy[:, 0],
            "y_m": plan.xy[:, 1],
            "yaw_rad": plan.yaw,
            "node_id": plan.node_id.astype(np.int32),
            "difficult": plan.difficult,
        },
        config_hash=chash,
        input_fingerprint=fp,
        extra={**extra, "difficult_fraction": float(plan.difficult.mean())},
    )


def dataset_hash(cfg: SimConfig, scene: str, seed: int) -> str:
    """The config hash a dataset is written (and found up to date) under. ``sim.clutter`` came
    later than the other settings: at 0 it is left out, so worlds without clutter keep the hash
    they had before the option existed and are not rendered again."""
    settings = to_dict(cfg)
    if not cfg.clutter:
        settings.pop("clutter")
    return config_hash(settings, scene, seed)


def main(cfg: SimConfig, scene: str, out: Path) -> Path:
    """Generate world ``scene`` and write its dataset directory to ``out``; returns ``out``.

    Args:
        cfg: the simulation settings (image size, FOV, views, streams, seed; -1 = scene default).
        scene: ``home-K`` or ``commercial-K`` (K >= 0); anything else raises UserError.
        out: the dataset directory (created; an existing one written by the same config is kept).
    """
    import cv2

    from pipeline.sim import render, streams, textures

    family, k = parse_scene(scene)
    if cfg.width < 16 or cfg.height < 16:
        raise UserError("sim.width/height", f"image size {cfg.width}x{cfg.height} is too small (>= 16 px)")
    if not (10.0 <= cfg.hfov_deg < 170.0):
        raise UserError("sim.hfov_deg", f"horizontal FOV must be in [10, 170) degrees, got {cfg.hfov_deg}")
    seed = cfg.seed if cfg.seed >= 0 else default_seed(family, k)
    out = Path(out)
    layout = DatasetLayout(out)
    chash = dataset_hash(cfg, scene, seed)
    fp = GENERATOR_VERSION
    if is_fresh(layout.world_json, chash, fp):
        log.info("%s: dataset is up to date, skipping", out)
        return out
    if out.exists() and not out.is_dir():
        raise UserError(out, "exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    for stale in (layout.images_dir, layout.streams_dir, out / render.TEXTURES_DIR):
        if stale.exists():
            shutil.rmtree(stale)
    rng = np.random.default_rng([seed, k, 7])

    world, gt = build_world(scene, seed, cfg.scale, cfg.images_per_node, cfg.robot_radius_m, cfg.clutter)
    wj = world.to_json()
    # textures, mesh
    tex_dir = out / render.TEXTURES_DIR
    tex_dir.mkdir(parents=True, exist_ok=True)
    tex_imgs = []
    for t in world.textures:
        img = textures.draw(t.kind, t.seed, t.photo)
        tex_imgs.append(img)
        cv2.imwrite(str(tex_dir / f"{t.name}.png"), np.ascontiguousarray(img[..., ::-1]))
    mesh = render.build_mesh(world)
    mesh.save(out / render.MESH_FILE)
    camera = render.Camera(cfg.width, cfg.height, cfg.hfov_deg)
    renderer = render.Renderer(mesh, tex_imgs, wj["rooms"], camera, surface_detail=cfg.surface_detail, detail_seed=seed)
    write_json(layout.camera_json, camera.to_json(), config_hash=chash, input_fingerprint=fp)
    # occupancy
    p = gt.params
    np.save(layout.occupancy, gt.occupancy.astype(np.uint8), allow_pickle=False)
    write_json(
        layout.occupancy_json,
        {
            "resolution_m": p.resolution_m,
            "origin_m": list(gt.origin_m),
            "shape": list(gt.occupancy.shape),
            "layout": "row = y index, col = x index; cell (0,0) lower-left corner at origin_m; 1 = blocked",
            "height_slice_m": [p.z_min_m, p.z_max_m],
            "robot_radius_m": p.robot_radius_m,
            "recipe": {k2: v for k2, v in to_dict(p).items()},
            "stats": gt.stats,
        },
        config_hash=chash,
        input_fingerprint=fp,
    )
    # nodes and edges
    n = len(gt.nodes_xy)
    write_table(
        layout.nodes,
        "nodes",
        {
            "node_id": np.arange(n, dtype=np.int32),
            "x_m": gt.nodes_xy[:, 0],
            "y_m": gt.nodes_xy[:, 1],
            "junction": gt.junction,
        },
        config_hash=chash,
        input_fingerprint=fp,
    )
    write_table(
        layout.gt_edges,
        "gt_edges",
        {
            "node_a": gt.edges[:, 0].astype(np.int32),
            "node_b": gt.edges[:, 1].astype(np.int32),
            "geodesic_m": gt.edge_geodesic_m,
        },
        config_hash=chash,
        input_fingerprint=fp,
    )
    # mapping images
    headings = gt.headings(cfg.headings)
    views = _choose_views(cfg, n, rng)
    layout.images_dir.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[Any]] = {"image_id": [], "file": [], "node_id": [], "x_m": [], "y_m": [], "yaw_rad": []}
    sample_imgs: list[np.ndarray] = []
    sample_labels: list[str] = []
    pick = set(np.linspace(0, max(n - 1, 0), num=min(12, n)).astype(int).tolist()) if n else set()
    for node in progress(range(n), desc=f"{scene} mapping images", total=n, unit="node"):
        x, y = gt.nodes_xy[node]
        for kk in views[node]:
            yaw = float(headings[node, kk])
            img = renderer.render(float(x), float(y), yaw)
            name = f"n{node:04d}_k{int(kk)}.jpg"
            save_jpg(layout.images_dir / name, img, cfg.jpeg_quality)
            rows["image_id"].append(len(rows["file"]))
            rows["file"].append(name)
            rows["node_id"].append(node)
            rows["x_m"].append(float(x))
            rows["y_m"].append(float(y))
            rows["yaw_rad"].append(yaw)
            if node in pick and kk == views[node][0]:
                sample_imgs.append(img)
                sample_labels.append(f"node {node} k{int(kk)}")
    write_table(layout.images, "dataset_images", rows, config_hash=chash, input_fingerprint=fp)
    # streams
    lookup, alias = room_lookup(wj)
    free = ~gt.inflated
    stream_xy: list[np.ndarray] = []
    stream_counts: dict[str, int] = {}
    for si in range(cfg.streams):
        name = f"stream{si:02d}"
        plan = streams.plan_stream(
            np.random.default_rng([seed, k, 100 + si]),
            gt.nodes_xy,
            gt.junction,
            gt.edges,
            gt.edge_geodesic_m,
            free,
            gt.origin_m,
            p.resolution_m,
            cfg.stream_frames,
            cfg.stream_dt_s,
            room_alias=alias,
            room_lookup=lookup,
        )
        sdir = layout.stream(name) / "images"
        sdir.mkdir(parents=True, exist_ok=True)
        files = []
        for i in progress(range(len(plan.t)), desc=f"{scene} {name}", total=len(plan.t), unit="frame"):
            img = renderer.render(float(plan.xy[i, 0]), float(plan.xy[i, 1]), float(plan.yaw[i]))
            fname = f"{i:06d}.jpg"
            save_jpg(sdir / fname, img, cfg.jpeg_quality)
            files.append(fname)
            if si == 0 and i in (len(plan.t) // 3, 2 * len(plan.t) // 3):
                sample_imgs.append(img)
                sample_labels.append(f"{name} t={plan.t[i]:.1f}s")
        write_frames(layout.stream(name) / "frames.parquet", plan, files, chash, fp, {"dt_s": cfg.stream_dt_s})
        stream_xy.append(plan.xy)
        stream_counts[name] = len(plan.t)
    # figures
    if cfg.figures:
        from pipeline.sim import figures

        figures.floorplan(
            out / "floorplan.png",
            gt.occupancy,
            gt.origin_m,
            p.resolution_m,
            gt.skeleton,
            gt.nodes_xy,
            gt.junction,
            gt.edges,
            gt.tangent_rad,
            inflated=gt.inflated,
            streams=stream_xy,
            title=f"{scene} (seed {seed}): {n} nodes, {len(gt.edges)} GT edges, {len(rows['file'])} images",
        )
        if sample_imgs:
            figures.contact_sheet(out / "contact_sheet.png", sample_imgs, sample_labels, cols=4)
    # world.json last: it marks the dataset as complete
    wj.update(
        {
            "generator": GENERATOR_VERSION,
            "config": to_dict(cfg),
            "counts": {
                "nodes": n,
                "junction_nodes": int(gt.junction.sum()),
                "gt_edges": len(gt.edges),
                "images": len(rows["file"]),
                "streams": len(stream_counts),
                "frames": stream_counts,
                "rooms": len(world.rooms),
                "boxes": len(world.boxes),
                "triangles": len(mesh.triangles),
                "textures": len(world.textures),
            },
            "aliasing_texture_sets": sorted(world.aliasing_sets()),
            "mesh_file": render.MESH_FILE,
            "textures_dir": render.TEXTURES_DIR,
        }
    )
    write_json(layout.world_json, wj, config_hash=chash, input_fingerprint=fp)
    log.info(
        "%s: %d nodes, %d GT edges, %d images, %d streams -> %s",
        scene,
        n,
        len(gt.edges),
        len(rows["file"]),
        len(stream_counts),
        out,
    )
    return out
