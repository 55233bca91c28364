"""A run's map as the replay sees it (:class:`MapData`): vertices, descriptors, edges and, when
the dataset the run was built from is known, the ground-truth node of each vertex."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.artifacts import (
    DatasetLayout,
    RunLayout,
    file_fingerprint,
    fingerprint,
    read_table,
)
from pipeline.errors import UserError
from pipeline.replay.transition import TransitionModel

if TYPE_CHECKING:
    pass

__all__ = ["MapData", "dataset_for", "load_map"]

log = logging.getLogger(__name__)


@dataclass
class MapData:
    """A run's map as the replay sees it.

    vertex_ids: [N] image_id of each vertex (descriptor rows, sorted); descriptors: [N x D]
    float32; edge_i, edge_j: [E] vertex indices (not image ids), edge_weight: [E];
    vertex_node: [N] GT node of each vertex (-1 unknown); gt_adjacency: node -> set of
    GT-adjacent nodes (empty without GT); dataset: the dataset the GT came from (or None).
    """

    run: RunLayout
    vertex_ids: np.ndarray
    descriptors: np.ndarray
    edge_i: np.ndarray
    edge_j: np.ndarray
    edge_weight: np.ndarray
    vertex_node: np.ndarray
    gt_adjacency: dict[int, set[int]]
    dataset: DatasetLayout | None
    edges_fp: str
    descriptors_fp: str

    @property
    def n(self) -> int:
        return int(self.vertex_ids.size)

    def index_of(self, image_ids: np.ndarray) -> np.ndarray:
        """Vertex index of each image_id (-1 when not a vertex)."""
        ids = np.asarray(image_ids)
        pos = np.searchsorted(self.vertex_ids, ids)
        pos = np.clip(pos, 0, max(self.n - 1, 0))
        ok = self.vertex_ids[pos] == ids if self.n else np.zeros(ids.shape, bool)
        return np.where(ok, pos, -1)

    def transition(self, hops: int) -> TransitionModel:
        """The K-hop transition of this map, cached under RUN/cache/."""
        key = fingerprint(self.edges_fp, self.descriptors_fp)
        return TransitionModel.cached(self.run.root / "cache", key, self.n, self.edge_i, self.edge_j, hops)


def dataset_for(run: RunLayout, stream_dir: Path | None) -> DatasetLayout | None:
    root: Path | None = None
    if run.run_json.is_file():
        try:
            root = run.dataset_root()
        except (UserError, KeyError):
            root = None
    if root is None and stream_dir is not None:
        cand = Path(stream_dir).resolve().parent.parent
        if (cand / "images.parquet").is_file():
            root = cand
    if root is None or not (root / "images.parquet").is_file():
        return None
    return DatasetLayout(root)


def load_map(run: RunLayout, stream_dir: Path | None = None) -> MapData:
    """Read a run's vertices, descriptors, edges and (when known) the GT node of each vertex.

    GT comes from the dataset the run was built from (``run.json`` ``dataset_root``), else from
    the dataset holding ``stream_dir`` (``DATASET/streams/<name>``); RUN/images.parquet ``path``
    is joined to DATASET/images.parquet ``file``.
    """
    for p in (run.edges, run.descriptors):
        if not p.is_file():
            raise UserError(run.root, f"not a map run: {p.name} is missing (run `build` first)")
    dt = read_table(run.descriptors, "descriptors")
    vertex_ids = dt.column("image_id").to_numpy().astype(np.int64)
    desc = dt.column("descriptor").combine_chunks().flatten().to_numpy(zero_copy_only=False)
    if vertex_ids.size == 0:
        raise UserError(run.descriptors, "the map has no vertices")
    desc = np.ascontiguousarray(desc.reshape(vertex_ids.size, -1), dtype=np.float32)
    order = np.argsort(vertex_ids, kind="stable")
    vertex_ids, desc = vertex_ids[order], desc[order]
    et = read_table(run.edges, "edges")
    ei = et.column("i").to_numpy().astype(np.int64)
    ej = et.column("j").to_numpy().astype(np.int64)
    ew = et.column("weight").to_numpy().astype(np.float64)
    md = MapData(
        run=run,
        vertex_ids=vertex_ids,
        descriptors=desc,
        edge_i=ei,
        edge_j=ej,
        edge_weight=ew,
        vertex_node=np.full(vertex_ids.size, -1, dtype=np.int64),
        gt_adjacency={},
        dataset=None,
        edges_fp=file_fingerprint(run.edges),
        descriptors_fp=file_fingerprint(run.descriptors),
    )
    pi, pj = md.index_of(ei), md.index_of(ej)
    ok = (pi >= 0) & (pj >= 0)
    if not ok.all():
        log.warning("%d edges reference images without a descriptor; dropped", int((~ok).sum()))
    md.edge_i, md.edge_j, md.edge_weight = pi[ok], pj[ok], ew[ok]
    ds = dataset_for(run, stream_dir)
    if ds is not None and run.images.is_file():
        md.dataset = ds
        _attach_gt(md, ds)
    return md


def _attach_gt(md: MapData, ds: DatasetLayout) -> None:
    imgs = read_table(md.run.images, "images", columns=["image_id", "path"]).to_pydict()
    dimg = read_table(ds.images, "dataset_images", columns=["file", "node_id"]).to_pydict()
    node_of_file = {f: n for f, n in zip(dimg["file"], dimg["node_id"]) if n is not None}
    node_of_image = {i: node_of_file.get(p, -1) for i, p in zip(imgs["image_id"], imgs["path"])}
    vn = np.array([node_of_image.get(int(v), -1) for v in md.vertex_ids], dtype=np.int64)
    md.vertex_node = vn
    if (vn < 0).all():
        log.warning("no map image matched %s by path: no node-level ground truth", ds.images)
    if ds.gt_edges.is_file():
        ge = read_table(ds.gt_edges, "gt_edges", columns=["node_a", "node_b"]).to_pydict()
        adj: dict[int, set[int]] = {}
        for a, b in zip(ge["node_a"], ge["node_b"]):
            adj.setdefault(a, set()).add(b)
            adj.setdefault(b, set()).add(a)
        md.gt_adjacency = adj
