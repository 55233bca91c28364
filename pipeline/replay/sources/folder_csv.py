"""A folder of photos + a CSV of positions -> a dataset directory (map + one query stream).

The generic format for real data (documented in data/README.md)::

    MAP_DIR/...images...        MAP_CSV: file,x_m,y_m[,yaw_rad]          (file relative to MAP_DIR)
    QUERY_DIR/...images...      QUERY_CSV: file,x_m,y_m[,yaw_rad][,t][,difficult]

Every map photo becomes its own ground-truth node at its position; GT edges join map photos
closer than ``--edge-radius-m`` (a sparse KD-tree pair query, geodesic = straight-line distance,
the best a CSV of positions can give); each query frame's ``node_id`` is the nearest map photo.
Query rows keep the CSV order (it is the stream's time order); ``t`` defaults to the row index.
With ``--map-views`` the map CSV is in recording order too, and the map photos also become the
map-view stream ``view`` (:func:`write_view_stream`).

    python -m pipeline.replay.sources.folder_csv MAP_DIR MAP_CSV OUT --query-dir Q --query-csv Q.csv

The shared writer :func:`write_dataset` is also what the KITTI and corridor adapters use.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import DatasetLayout, write_json, write_table
from pipeline.errors import UserError
from pipeline.replay.sources import run_cli

__all__ = ["convert", "main", "nearest", "radius_edges", "read_positions_csv", "write_dataset"]


def read_positions_csv(path: Path, root: Path) -> dict[str, list]:
    """Rows of a ``file,x_m,y_m[,yaw_rad][,t][,difficult]`` CSV; files must exist under ``root``."""
    path = Path(path)
    if not path.is_file():
        raise UserError(path, "CSV file not found")
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        missing = [c for c in ("file", "x_m", "y_m") if c not in cols]
        if missing:
            raise UserError(path, f"missing column(s) {', '.join(missing)} (need file,x_m,y_m[,yaw_rad])")
        out: dict[str, list] = {"file": [], "x_m": [], "y_m": [], "yaw_rad": [], "t": [], "difficult": []}
        for k, row in enumerate(reader, start=2):
            try:
                out["x_m"].append(float(row["x_m"]))
                out["y_m"].append(float(row["y_m"]))
                yaw = row.get("yaw_rad")
                out["yaw_rad"].append(float(yaw) if yaw not in (None, "") else None)
                t = row.get("t")
                out["t"].append(float(t) if t not in (None, "") else float(len(out["t"])))
            except ValueError:
                raise UserError(path, f"line {k}: x_m, y_m, yaw_rad and t must be numbers") from None
            diff = (row.get("difficult") or "").strip().lower()
            out["difficult"].append(diff in ("1", "true", "yes"))
            f = row["file"].strip()
            if not (Path(root) / f).is_file():
                raise UserError(path, f"line {k}: image '{f}' not found under {root}")
            out["file"].append(f)
    if not out["file"]:
        raise UserError(path, "the CSV has no rows")
    return out


def nearest(map_xy: np.ndarray, query_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index [F] of the nearest map position for each query position, and its distance [F], m."""
    from scipy.spatial import cKDTree

    d, idx = cKDTree(map_xy).query(query_xy)
    return idx.astype(np.int64), d


def radius_edges(xy: np.ndarray, radius_m: float) -> np.ndarray:
    """Pairs [E x 2] (a < b) of positions closer than ``radius_m`` (sparse, KD-tree)."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(xy).query_pairs(radius_m, output_type="ndarray")
    return np.sort(pairs, axis=1).astype(np.int64) if len(pairs) else np.zeros((0, 2), np.int64)


def _place(src: Path, dst: Path, link: bool) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        dst.unlink()
    if link:
        try:
            os.link(src, dst)
            return
        except OSError:
            pass
    shutil.copy2(src, dst)


def _write_stream(
    ds: DatasetLayout,
    name: str,
    sources: Sequence[Path],
    files: Sequence[str],
    columns: dict[str, Any],
    link: bool,
    extra: dict[str, Any],
) -> Path:
    """``streams/<name>``: its frames placed under ``images/`` (hard-linked or copied) and
    ``frames.parquet`` (table ``frames``: ``file`` plus ``columns``) written last."""
    sdir = ds.stream(name)
    for src, fname in zip(sources, files):
        _place(Path(src), sdir / "images" / fname, link)
    write_table(sdir / "frames.parquet", "frames", {"file": list(files), **columns}, extra=extra)
    return sdir


def write_dataset(
    out: Path,
    map_sources: Sequence[Path],
    map_files: Sequence[str],
    map_xy: np.ndarray,
    map_yaw: Sequence[float | None],
    node_edges: np.ndarray,
    query_sources: Sequence[Path],
    query_files: Sequence[str],
    query_xy: np.ndarray | None,
    query_yaw: Sequence[float | None],
    query_node: np.ndarray,
    query_t: Sequence[float],
    difficult: Sequence[bool] | None = None,
    valid: Sequence[Sequence[int]] | None = None,
    stream: str = "query",
    link: bool = True,
    source: str = "",
    view_t: Sequence[float] | None = None,
) -> DatasetLayout:
    """Write a dataset directory where map photo k is GT node k.

    map_xy: [N x 2] m (rows may be NaN when unknown); node_edges: [E x 2] node pairs (a < b);
    query_xy: [F x 2] or None; query_node: [F] true node per frame; valid: optional per-frame
    lists of nodes that count as correct (written to ``valid_nodes.json``); view_t: [N]
    recording times of the map photos, when they were recorded in this order: then the map-view
    stream ``streams/view`` is written too (:func:`write_view_stream`). Images are hard-linked
    when possible, else copied.
    """
    ds = DatasetLayout(Path(out))
    n, f = len(map_files), len(query_files)
    for src, name in zip(map_sources, map_files):
        _place(Path(src), ds.images_dir / name, link)
    mx = np.asarray(map_xy, dtype=np.float64).reshape(n, 2)
    known = np.isfinite(mx).all(axis=1)
    write_table(
        ds.images,
        "dataset_images",
        {
            "image_id": np.arange(n, dtype=np.int32),
            "file": list(map_files),
            "node_id": np.arange(n, dtype=np.int32),
            "x_m": [float(x) if k else None for x, k in zip(mx[:, 0], known)],
            "y_m": [float(y) if k else None for y, k in zip(mx[:, 1], known)],
            "yaw_rad": list(map_yaw),
        },
        extra={"source": source},
    )
    write_table(
        ds.nodes,
        "nodes",
        {
            "node_id": np.arange(n, dtype=np.int32),
            "x_m": np.nan_to_num(mx[:, 0]),
            "y_m": np.nan_to_num(mx[:, 1]),
            "junction": np.zeros(n, bool),
        },
        extra={"source": source},
    )
    e = np.asarray(node_edges, dtype=np.int64).reshape(-1, 2)
    geo = np.linalg.norm(mx[e[:, 0]] - mx[e[:, 1]], axis=1) if len(e) else np.zeros(0)
    write_table(
        ds.gt_edges,
        "gt_edges",
        {
            "node_a": e[:, 0].astype(np.int32),
            "node_b": e[:, 1].astype(np.int32),
            "geodesic_m": np.nan_to_num(geo, nan=1.0),
        },
        extra={"source": source},
    )
    qx = None if query_xy is None else np.asarray(query_xy, dtype=np.float64).reshape(f, 2)
    columns = {
        "t": np.asarray(query_t, dtype=np.float64),
        "x_m": [None] * f if qx is None else qx[:, 0],
        "y_m": [None] * f if qx is None else qx[:, 1],
        "yaw_rad": list(query_yaw),
        "node_id": np.asarray(query_node, dtype=np.int32),
        "difficult": list(difficult) if difficult is not None else [False] * f,
    }
    sdir = _write_stream(ds, stream, query_sources, query_files, columns, link, {"source": source})
    if valid is not None:
        write_json(sdir / "valid_nodes.json", {"valid": [sorted(int(v) for v in row) for row in valid]})
    if view_t is not None:
        write_view_stream(ds, map_sources, map_files, mx, map_yaw, view_t, link=link, source=source)
    return ds


def write_view_stream(
    ds: DatasetLayout,
    map_sources: Sequence[Path],
    map_files: Sequence[str],
    map_xy: np.ndarray,
    map_yaw: Sequence[float | None],
    t: Sequence[float],
    name: str = "view",
    link: bool = True,
    source: str = "",
) -> Path:
    """The map-view stream ``streams/<name>``: the map photos themselves, in recording order, as
    the queries (frame k = map photo k = GT node k).

    That is the protocol of the paper's perturbation table (its appendix: the original frames of
    a recorded clip are the graph's nodes and their perturbed copies the observations), so
    ``pipeline localize --condition ...`` on it measures what a perturbation alone costs, with no
    change of viewpoint. Clean, every frame's nearest map photo is itself: a check of the replay.
    ``frames.parquet`` carries ``extra.protocol = "map-view"`` and ``extra.image_ids``.
    """
    n = len(map_files)
    times = np.asarray(t, dtype=np.float64)
    if times.shape != (n,):
        raise UserError(ds.root, f"view stream: {times.size} times for {n} map photos")
    if n > 1 and not (np.diff(times) > 0).all():
        raise UserError(ds.root, "view stream: the map photos' times must increase (recording order)")
    mx = np.asarray(map_xy, dtype=np.float64).reshape(n, 2)
    columns = {
        "t": times,
        "x_m": [float(x) if np.isfinite(x) else None for x in mx[:, 0]],
        "y_m": [float(y) if np.isfinite(y) else None for y in mx[:, 1]],
        "yaw_rad": list(map_yaw),
        "node_id": np.arange(n, dtype=np.int32),
        "difficult": [False] * n,
    }
    extra = {"source": source, "protocol": "map-view", "image_ids": list(range(n))}
    return _write_stream(ds, name, map_sources, map_files, columns, link, extra)


def convert(
    map_dir: Path,
    map_csv: Path,
    out: Path,
    query_dir: Path | None = None,
    query_csv: Path | None = None,
    edge_radius_m: float = 3.0,
    stream: str = "query",
    link: bool = True,
    map_views: bool = False,
) -> DatasetLayout:
    """The generic adapter (see the module docstring); query frames default to MAP_DIR.
    ``map_views``: the map CSV's rows are in recording order (``t`` column or row index), so the
    map photos also become the map-view stream ``view``."""
    m = read_positions_csv(map_csv, map_dir)
    mxy = np.stack([m["x_m"], m["y_m"]], 1)
    edges = radius_edges(mxy, edge_radius_m)
    if query_csv is None:
        raise UserError(map_csv, "a query stream is needed: pass --query-dir and --query-csv")
    qdir = Path(query_dir) if query_dir is not None else Path(map_dir)
    q = read_positions_csv(query_csv, qdir)
    qxy = np.stack([q["x_m"], q["y_m"]], 1)
    node, _ = nearest(mxy, qxy)
    return write_dataset(
        out,
        [Path(map_dir) / f for f in m["file"]],
        m["file"],
        mxy,
        m["yaw_rad"],
        edges,
        [qdir / f for f in q["file"]],
        q["file"],
        qxy,
        q["yaw_rad"],
        node,
        q["t"],
        difficult=q["difficult"],
        stream=stream,
        link=link,
        source=f"folder_csv {map_csv}",
        view_t=m["t"] if map_views else None,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m pipeline.replay.sources.folder_csv", description=__doc__.splitlines()[0]
    )
    p.add_argument("map_dir", type=Path)
    p.add_argument("map_csv", type=Path)
    p.add_argument("out", type=Path, help="dataset directory to write")
    p.add_argument("--query-dir", type=Path, help="folder of the query frames (default MAP_DIR)")
    p.add_argument("--query-csv", type=Path, required=True)
    p.add_argument("--edge-radius-m", type=float, default=3.0, help="GT edge between map photos closer than this, m")
    p.add_argument("--stream", default="query", help="stream name")
    p.add_argument("--copy", action="store_true", help="copy images instead of hard-linking")
    p.add_argument(
        "--map-views",
        action="store_true",
        help="the map CSV is in recording order: also write the map photos as the map-view stream 'view'",
    )
    args = p.parse_args(argv)
    return run_cli(
        lambda: print(
            convert(
                args.map_dir,
                args.map_csv,
                args.out,
                args.query_dir,
                args.query_csv,
                args.edge_radius_m,
                args.stream,
                not args.copy,
                args.map_views,
            ).root
        )
    )


if __name__ == "__main__":
    raise SystemExit(main())
