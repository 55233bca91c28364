"""Stage 7 (optional): the verified graph as a COLMAP database, and SfM on it with pycolmap.

:func:`main` writes ``RUN/colmap/database.db`` through the ``pycolmap.Database`` API (no raw SQL):

* cameras: one per image; when the dataset has a ``camera.json`` (a known single camera) one per image
  size, with its focal as a prior (``has_prior_focal_length = True``, so COLMAP uses the calibrated
  path). Otherwise, with ``export.exif_focal``, the focal from the photo's EXIF
  (:mod:`pipeline.mapping.exif`) is the prior, model ``cfg.export.camera_model``; without EXIF the
  focal is guessed as 1.2 * max(w, h) with no prior (COLMAP's own guess);
* a rig per camera (the camera is its reference sensor) and a frame per image: pycolmap 4.x registers
  nothing in ``incremental_mapping`` without these records;
* keypoints (original-image pixels, centre of the top-left pixel at (0.5, 0.5) as COLMAP wants);
* for every exported pair: the inlier matches of its verification as matches, and a two-view
  geometry re-estimated on those inliers with ``pycolmap.estimate_two_view_geometry`` (config, F/E/H,
  inlier matches). A pair whose two images (same content) and inlier matches are already in the
  previous database of the RUN, written under the same export settings and camera, takes its
  geometry from there instead of estimating it again (:class:`_Previous`: what a nightly build of a
  grown archive re-estimates is its new pairs; the result is the same as a fresh export, tested).
  The matches come from the verification cache (the ``.npz`` beside each chunk, see
  :mod:`pipeline.mapping.verify`); pairs without stored matches are matched again from the feature store.

It streams: images and keypoints are written in one pass and not kept; the pairs are then written
grouped by verification chunk (:func:`pipeline.mapping.verify.iter_matches`: one chunk's matches in
memory at a time), each pair's keypoints read again from the feature store through a small LRU of
:data:`KEYPOINT_CACHE_IMAGES` images; the store keeps :data:`OPEN_SHARDS` shards memory-mapped (the
pages read of a mapped shard count in the process's RSS until it is closed). What stays in memory is per image, not per keypoint or match: the
database ids, the cameras (one per image without camera.json) and the SHA-256 of each image.

Which pairs are exported is ``export.pairs`` (:func:`export_pairs`): ``edges`` = the map's edges
(edges.parquet, the spanning forest and strong loops: a tree-like subset), ``above_tau`` = every
verified pair with more than tau inliers, ``verified`` (default, from docs/real.md's measurements) =
every verified pair with a two-view model and at least ``export.min_inliers`` inliers. The map
(edges.parquet) is not changed by this: only what SfM is given.

:func:`reconstruct` runs ``pycolmap.incremental_mapping`` on it and writes a short summary.
Image ids in the database are COLMAP's (1-based); image names are the ``path`` of images.parquet.
"""

from __future__ import annotations

import collections
import logging
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import (
    DatasetLayout,
    RunLayout,
    file_fingerprint,
    fingerprint,
    read_json,
    read_table,
    write_json,
)
from pipeline.config import BuildConfig, ExportPairs, ReconstructConfig, config_hash
from pipeline.errors import UserError
from pipeline.log import progress

__all__ = ["KEYPOINT_CACHE_IMAGES", "export_pairs", "known_camera", "main", "map_database", "reconstruct"]

log = logging.getLogger(__name__)

KEYPOINT_CACHE_IMAGES = 256  # images whose keypoints the pair pass keeps (least recently used dropped), count
OPEN_SHARDS = 4  # feature shards the export keeps memory-mapped: both passes walk them in order, count


def known_camera(run: RunLayout) -> dict[str, float] | None:
    """Intrinsics from the dataset's camera.json when there is one: {fx, fy, cx, cy, width, height}.

    Accepted keys: ``fx`` (and optionally ``fy``, ``cx``, ``cy``), or ``focal_px``, or ``hfov_deg`` with
    ``width``; ``cx``/``cy`` default to the image centre.
    """
    try:
        root = run.dataset_root()
    except UserError:
        return None
    if root is None:
        return None
    path = DatasetLayout(root).camera_json
    if not path.is_file():
        return None
    cam = read_json(path)
    cam = cam.get("camera", cam) if isinstance(cam, dict) else {}
    w = cam.get("width")
    fx = cam.get("fx", cam.get("focal_px"))
    if fx is None and cam.get("hfov_deg") is not None and w:
        fx = 0.5 * float(w) / math.tan(math.radians(float(cam["hfov_deg"])) / 2)
    if fx is None:
        log.warning("%s has no focal length (fx, focal_px or hfov_deg); ignoring it", path)
        return None
    out = {"fx": float(fx), "fy": float(cam.get("fy", fx))}
    for k in ("cx", "cy", "width", "height"):
        if cam.get(k) is not None:
            out[k] = float(cam[k])
    return out


def _make_camera(cfg: BuildConfig, w: int, h: int, known: dict[str, float] | None, focal: float | None = None) -> Any:
    """A COLMAP camera for a w x h image: the known intrinsics, else ``focal`` (EXIF) as a prior, else a guess."""
    import pycolmap

    if known is not None:
        sx = w / known["width"] if known.get("width") else 1.0
        sy = h / known["height"] if known.get("height") else 1.0
        fx, fy = known["fx"] * sx, known["fy"] * sy
        cx = known["cx"] * sx if "cx" in known else w / 2
        cy = known["cy"] * sy if "cy" in known else h / 2
        cam = pycolmap.Camera.create_from_model_name(0, "PINHOLE", fx, w, h)
        cam.params = [fx, fy, cx, cy]
        cam.has_prior_focal_length = True
        return cam
    cam = pycolmap.Camera.create_from_model_name(0, cfg.export.camera_model, focal or 1.2 * max(w, h), w, h)
    cam.has_prior_focal_length = focal is not None
    return cam


def export_pairs(cfg: BuildConfig, run: RunLayout) -> tuple[Any, list[Any]]:
    """The pairs (DataFrame i, j) given to SfM under ``cfg.export.pairs``, and the inputs they depend on.

    ``edges``: edges.parquet. ``above_tau``: verified pairs with inliers > tau (the tau of
    graph_stats.json, the one the map was pruned at). ``verified``: verified pairs with a model and at
    least ``min_inliers`` inliers. Unverified runs (no inlier counts) export their edges in every mode.
    """
    import pandas as pd

    mode = ExportPairs(cfg.export.pairs)
    edges = read_table(run.edges, "edges").to_pandas()
    parts: list[Any] = [file_fingerprint(run.edges)]
    if mode == ExportPairs.EDGES:
        return edges[["i", "j"]].reset_index(drop=True), parts
    from pipeline.mapping.verify import read_verified

    ver, modelled, unverified = read_verified(run, ["i", "j", "inliers"])
    if not cfg.verify.enabled or unverified:
        log.warning("export.pairs = %s needs verified pairs; verification is off, exporting the edges", mode)
        return edges[["i", "j"]].reset_index(drop=True), parts
    parts.append(file_fingerprint(run.verified))
    if mode == ExportPairs.ABOVE_TAU:
        if not run.graph_stats.is_file() or read_json(run.graph_stats).get("tau") is None:
            raise UserError(run.graph_stats, "has no 'tau'; run the prune stage before export.pairs = above_tau")
        tau = float(read_json(run.graph_stats)["tau"])
        parts.append(tau)
        keep = ver["inliers"] > tau
    else:
        keep = modelled & (ver["inliers"] >= max(1, int(cfg.export.min_inliers)))
    kept = pd.DataFrame({"i": ver["i"][keep], "j": ver["j"][keep]})
    out = pd.concat([kept, edges[["i", "j"]]]).drop_duplicates()
    return out.sort_values(["i", "j"], kind="stable").reset_index(drop=True), parts


def _geometry(cam_a: Any, kp_a: np.ndarray, cam_b: Any, kp_b: np.ndarray, inl: np.ndarray) -> Any:
    """Two-view geometry on the inlier matches [K x 2]; an uncalibrated F when COLMAP finds no model."""
    import cv2
    import pycolmap

    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.random_seed = 0
    geom = pycolmap.estimate_two_view_geometry(cam_a, kp_a, cam_b, kp_b, inl.astype(np.uint32), opts)
    cfg = pycolmap.TwoViewGeometryConfiguration(int(geom.config))
    bad = (pycolmap.TwoViewGeometryConfiguration.DEGENERATE, pycolmap.TwoViewGeometryConfiguration.UNDEFINED)
    if cfg not in bad and len(geom.inlier_matches) > 0:
        return geom
    geom = pycolmap.TwoViewGeometry()
    if len(inl) >= 8:
        F, _ = cv2.findFundamentalMat(kp_a[inl[:, 0]], kp_b[inl[:, 1]], cv2.FM_8POINT)
        if F is not None and F.shape == (3, 3):
            geom.F = F
            geom.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
            geom.inlier_matches = inl.astype(np.uint32)
    return geom


class _Previous:
    """The RUN's previous COLMAP database, when its two-view geometries can be reused: written under
    the same export config hash and camera (``camera`` of export.json), with each image's SHA-256
    recorded. :meth:`geometry` gives a pair's stored geometry when both images have the same content
    as then and the stored inlier matches are exactly ``inl``; None otherwise (estimate it)."""

    def __init__(self, db: Any, ids: dict[int, int], sha: dict[int, str]) -> None:
        self.db, self.ids, self.sha, self.reused = db, ids, sha, 0

    @classmethod
    def open(cls, run: RunLayout, stamp: Path, cfg_hash: str, known: dict[str, float] | None) -> _Previous | None:
        import pycolmap

        if not (run.colmap_db.is_file() and stamp.is_file()):
            return None
        try:
            old = read_json(stamp)
        except UserError:
            return None
        if old.get("_meta", {}).get("config_hash") != cfg_hash or "image_sha" not in old or old.get("camera") != known:
            return None
        ids = {int(k): int(v) for k, v in old.get("image_ids", {}).items()}
        sha = {int(k): str(v) for k, v in old["image_sha"].items()}
        return cls(pycolmap.Database.open(str(run.colmap_db)), ids, sha)

    def geometry(self, i: int, j: int, sha_i: str, sha_j: str, inl: np.ndarray) -> Any:
        if self.sha.get(i) != sha_i or self.sha.get(j) != sha_j or i not in self.ids or j not in self.ids:
            return None
        a, b = self.ids[i], self.ids[j]
        if not (self.db.exists_matches(a, b) and self.db.exists_two_view_geometry(a, b)):
            return None
        if not np.array_equal(np.asarray(self.db.read_matches(a, b), np.int64), inl):
            return None
        self.reused += 1
        return self.db.read_two_view_geometry(a, b)

    def close(self) -> None:
        self.db.close()


def main(cfg: BuildConfig, run: RunLayout) -> Path:
    """Write run.colmap_db for the pairs of :func:`export_pairs`; returns its path."""
    import pandas as pd
    import pycolmap

    from pipeline.mapping.exif import exif_focal
    from pipeline.mapping.matching import feature_store, match_pair
    from pipeline.mapping.verify import iter_matches, load_image_table, verify_hash

    if not cfg.export.enabled:
        log.info("COLMAP export disabled (export.enabled = false)")
        return run.colmap_db
    images = load_image_table(run)
    images = images[images["status"] == "ok"].sort_values("image_id").reset_index(drop=True)
    edges, parts = export_pairs(cfg, run)
    cfg_hash = config_hash("colmap-export", cfg.export, verify_hash(cfg))
    fp = fingerprint(file_fingerprint(run.images), *parts)
    stamp = run.colmap_dir / "export.json"
    if run.colmap_db.is_file() and stamp.is_file():
        meta = read_json(stamp).get("_meta", {})
        if meta.get("config_hash") == cfg_hash and meta.get("input_fingerprint") == fp:
            log.info("colmap/database.db is up to date; skipping")
            return run.colmap_db
    store = feature_store(cfg, run.features_dir, open_shards=OPEN_SHARDS)
    known = known_camera(run)
    previous = _Previous.open(run, stamp, cfg_hash, known)
    image_root = run.images_root()
    run.colmap_dir.mkdir(parents=True, exist_ok=True)
    tmp_db = run.colmap_dir / ".database.db.tmp"
    tmp_db.unlink(missing_ok=True)
    db = pycolmap.Database.open(str(tmp_db))
    db_id: dict[int, int] = {}
    cams: dict[int, Any] = {}
    shared: dict[tuple[int, int], tuple[Any, int]] = {}
    sha_of: dict[int, str] = {}  # images with stored features
    priors: dict[str, int] = {"known": 0, "35mm": 0, "focal_plane": 0, "guessed": 0}
    kp_cache: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()

    def keypoints(iid: int) -> np.ndarray:
        """Keypoints [M x 2] float64 of an exported image, through the LRU."""
        kp = kp_cache.get(iid)
        if kp is not None:
            kp_cache.move_to_end(iid)
            return kp
        sha = sha_of.get(iid)
        kp = np.zeros((0, 2), np.float64) if sha is None else np.asarray(store.read_keypoints(sha)[0], np.float64)
        kp_cache[iid] = kp
        if len(kp_cache) > KEYPOINT_CACHE_IMAGES:
            kp_cache.popitem(last=False)
        return kp

    try:
        for row in progress(images.itertuples(index=False), desc="colmap images", total=len(images)):
            iid = int(row.image_id)
            if not store.has(row.sha256):
                log.warning("image %d has no stored features; exported without keypoints", iid)
                kp32, size = np.zeros((0, 2), np.float32), None
            else:
                kp32, size = store.read_keypoints(row.sha256)
            w, h = (int(row.width), int(row.height)) if size is None else size
            key = (w, h)
            if known is not None and key in shared:
                cam, rig_id = shared[key]
            else:
                focal = None
                if known is None and cfg.export.exif_focal:
                    ex = exif_focal(image_root / str(row.path), w, h)
                    focal = ex.focal_px if ex is not None else None
                    priors[ex.source if ex is not None else "guessed"] += 1
                cam = _make_camera(cfg, w, h, known, focal)
                cam.camera_id = db.write_camera(cam)
                rig = pycolmap.Rig()
                rig.add_ref_sensor(cam.sensor_id)
                rig_id = db.write_rig(rig)
                if known is not None:
                    shared[key] = (cam, rig_id)
            if known is not None:
                priors["known"] += 1
            elif not cfg.export.exif_focal:
                priors["guessed"] += 1
            image_id = db.write_image(pycolmap.Image(name=str(row.path), camera_id=cam.camera_id))
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(pycolmap.data_t(sensor_id=cam.sensor_id, id=image_id))
            db.write_frame(frame)
            db.write_keypoints(image_id, np.asarray(kp32, np.float32))
            db_id[iid], cams[iid] = image_id, cam
            if size is not None:
                sha_of[iid] = row.sha256
        rematched = 0
        written = 0
        exported = list(db_id)
        pairs = edges[edges["i"].isin(exported) & edges["j"].isin(exported)]
        for i, j, matches, mask in progress(iter_matches(cfg, run, pairs), desc="colmap pairs", total=len(pairs)):
            if matches is None or mask is None:
                if i not in sha_of or j not in sha_of:
                    continue
                r = match_pair(cfg, store.read(sha_of[i]), store.read(sha_of[j]))
                matches, mask = r.matches, r.inlier_mask
                rematched += 1
            inl = np.asarray(matches, np.int64)[np.asarray(mask, bool)]
            if len(inl) == 0:
                continue
            db.write_matches(db_id[i], db_id[j], inl.astype(np.uint32))
            geom = previous.geometry(i, j, sha_of.get(i, ""), sha_of.get(j, ""), inl) if previous is not None else None
            if geom is None:
                geom = _geometry(cams[i], keypoints(i), cams[j], keypoints(j), inl)
            db.write_two_view_geometry(db_id[i], db_id[j], geom)
            written += 1
        n_images = db.num_images()
    finally:
        db.close()
        if previous is not None:
            previous.close()
    tmp_db.replace(run.colmap_db)
    reused = previous.reused if previous is not None else 0
    log.info(
        "COLMAP database: %d images (focal: %s), %d verified pairs (export.pairs = %s; %d re-matched, "
        "the rest from the verification cache; %d two-view geometries from the previous database)",
        n_images,
        ", ".join(f"{v} {k}" for k, v in priors.items() if v),
        written,
        cfg.export.pairs,
        rematched,
        reused,
    )
    write_json(
        stamp,
        {
            "images": n_images,
            "pairs": written,
            "pairs_mode": str(cfg.export.pairs),
            "rematched_pairs": rematched,
            "reused_geometries": reused,
            "known_camera": known is not None,
            "camera": known,
            "focal_priors": priors,
            "image_ids": pd.Series(db_id).to_dict(),
            "image_sha": {str(k): v for k, v in sha_of.items()},
        },
        config_hash=cfg_hash,
        input_fingerprint=fp,
    )
    return run.colmap_db


def _map(db: Path, image_root: Path, out: Path, threads: int, relax: ReconstructConfig | None) -> dict[int, Any]:
    """One pycolmap.incremental_mapping of ``db`` into ``out``; with ``relax``, its initial-pair limits."""
    import pycolmap

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = 0
    opts.num_threads = threads
    opts.extract_colors = image_root.is_dir()
    if relax is not None:
        opts.mapper.init_min_tri_angle = float(relax.relaxed_min_tri_angle_deg)
        opts.mapper.init_max_forward_motion = float(relax.relaxed_max_forward_motion)
    return pycolmap.incremental_mapping(str(db), str(image_root), str(out), opts)


def _largest(recs: dict[int, Any]) -> int:
    return max((int(r.num_reg_images()) for r in recs.values()), default=0)


def map_database(
    db: Path, image_root: Path, out: Path, total: int, threads: int = 1, cfg: ReconstructConfig | None = None
) -> tuple[dict[int, Any], str, dict[str, int]]:
    """Incremental mapping of the COLMAP database ``db`` (``total`` images) into ``out`` with the
    initial-pair policy of :func:`reconstruct`: COLMAP's defaults, then the relaxed limits of ``cfg``
    when the largest model holds fewer than ``cfg.relaxed_below`` of the images; the try with more
    registered images is kept in ``out``. Returns (models, 'default' | 'relaxed', registered images of
    the largest model per try).
    """
    cfg = cfg or ReconstructConfig()
    if not 0.0 <= cfg.relaxed_below <= 1.0:
        raise UserError("reconstruct.relaxed_below", f"must be a share in [0, 1], got {cfg.relaxed_below}")
    recs = _map(db, image_root, out, threads, None)
    init = "default"
    tries = {"default": _largest(recs)}
    if cfg.relaxed_init and total and tries["default"] < cfg.relaxed_below * total:
        log.info(
            "SfM: %d of %d images registered with COLMAP's initial-pair limits; mapping again with "
            "init_min_tri_angle %.1f deg, init_max_forward_motion %.2f",
            tries["default"],
            total,
            cfg.relaxed_min_tri_angle_deg,
            cfg.relaxed_max_forward_motion,
        )
        relaxed_dir = out.parent / (out.name + ".relaxed")
        relaxed = _map(db, image_root, relaxed_dir, threads, cfg)
        tries["relaxed"] = _largest(relaxed)
        if tries["relaxed"] > tries["default"]:
            shutil.rmtree(out)
            relaxed_dir.replace(out)
            recs, init = relaxed, "relaxed"
        else:
            shutil.rmtree(relaxed_dir)
    return recs, init, tries


def reconstruct(run: RunLayout, threads: int = 1, cfg: ReconstructConfig | None = None) -> Path:
    """pycolmap.incremental_mapping on run.colmap_db; writes the models and run.sparse_dir/summary.json.

    ``threads = 1`` (default) makes the reconstruction repeatable: COLMAP's RANSAC is seeded
    (``random_seed = 0``) but its bundle adjustment (Ceres) sums in thread order, so with more
    threads two runs on the same database can register different images. More threads (-1 = all
    cores) is faster on large collections, not repeatable.

    COLMAP's defaults come first. When their largest model holds fewer than ``cfg.relaxed_below`` of
    the images and ``cfg.relaxed_init`` is on, the mapping runs again with the relaxed initial-pair
    limits of ``cfg`` (small triangulation angle, forward motion allowed: what a drive or a walk
    matched by retrieval needs, see :class:`pipeline.config.ReconstructConfig`), and the try with
    more registered images is kept (:func:`map_database`). ``summary.json`` says which (``initialization``).
    """
    if threads == 0 or threads < -1:
        raise UserError("--threads", f"must be a positive count or -1 (all cores), got {threads}")
    import pycolmap

    if not run.colmap_db.is_file():
        raise UserError(run.colmap_db, "file not found; run the COLMAP export first")
    db = pycolmap.Database.open(str(run.colmap_db))
    try:
        total = db.num_images()
    finally:
        db.close()
    recs, init, tries = map_database(run.colmap_db, run.images_root(), run.sparse_dir, total, threads, cfg)
    models = []
    for idx in sorted(recs):
        rec = recs[idx]
        models.append(
            {
                "model": int(idx),
                "registered_images": int(rec.num_reg_images()),
                "points": int(rec.num_points3D()),
                "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error())
                if rec.num_points3D()
                else None,
            }
        )
    best = max(models, key=lambda m: m["registered_images"], default=None)
    summary = {
        "images_in_database": int(total),
        "models": models,
        "registered_images": best["registered_images"] if best else 0,
        "points": best["points"] if best else 0,
        "mean_reprojection_error_px": best["mean_reprojection_error_px"] if best else None,
        "initialization": init,
        "registered_per_try": tries,
    }
    log.info(
        "SfM: %d of %d images registered in the largest of %d models, %d points (%s initialization)",
        summary["registered_images"],
        total,
        len(models),
        summary["points"],
        init,
    )
    return write_json(run.sparse_dir / "summary.json", summary)
