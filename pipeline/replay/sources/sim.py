"""Streams of simulated worlds, and fully synthetic maps + streams for tests and benchmarks.

Simulated datasets (``python -m pipeline simulate``) already follow the dataset contract, so
their streams need no conversion: :func:`streams` lists them and :func:`kidnapped` writes a
kidnapped variant (two segments spliced, ``kidnap.json``) next to the original.

:func:`synthetic_graph`, :func:`synthetic_descriptors` and :func:`synthetic_walk` generate a
small graph world without images: GT nodes on a loop or a grid with shortcuts, ``images_per_node``
map vertices per node with random unit descriptors, perceptual aliasing (a share of the nodes
copies most of another node's appearance) and noisy query descriptors along a random walk.
:func:`write_synthetic` writes them as a RUN directory plus a DATASET directory whose stream
ships its query descriptors (``descriptors.parquet``), so ``localize`` runs end to end without
an encoder.

    python -m pipeline.replay.sources.sim DATASET_DIR --kidnap 40:80,150:200   # kidnapped stream
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.artifacts import DatasetLayout, RunLayout, write_json, write_table
from pipeline.errors import UserError
from pipeline.replay.sources import run_cli

__all__ = [
    "SyntheticWorld",
    "kidnapped",
    "main",
    "make_world",
    "streams",
    "synthetic_descriptors",
    "synthetic_graph",
    "synthetic_walk",
    "write_synthetic",
]


def streams(dataset: Path) -> list[Path]:
    """Stream directories of a dataset (those with a frames.parquet)."""
    ds = DatasetLayout(Path(dataset))
    return [ds.stream(n) for n in ds.stream_names()]


def kidnapped(stream_dir: Path, first: tuple[int, int], second: tuple[int, int], name: str | None = None) -> Path:
    """Write ``<stream>-kidnap`` (or ``name``) beside ``stream_dir``: ``first`` then ``second``."""
    from pipeline.replay.metrics import kidnap_stream

    stream_dir = Path(stream_dir)
    out = stream_dir.parent / (name or f"{stream_dir.name}-kidnap")
    return kidnap_stream(stream_dir, out, first, second)


@dataclass
class SyntheticWorld:
    """A synthetic map + stream.

    node_edges: [E x 2] GT node pairs (a < b); node_xy: [Nn x 2] node positions, m;
    vertex_node: [N] GT node of each map vertex; map_edges: [Em x 2] vertex pairs (i < j);
    descriptors: [N x D] float32 unit rows; walk: [F] true node per frame; queries: [F x D].
    """

    node_edges: np.ndarray
    node_xy: np.ndarray
    vertex_node: np.ndarray
    map_edges: np.ndarray
    descriptors: np.ndarray
    walk: np.ndarray
    queries: np.ndarray

    def true_vertices(self) -> list[set[int]]:
        """Per frame: the vertices whose node is the frame's true node."""
        by_node: dict[int, set[int]] = {}
        for v, n in enumerate(self.vertex_node.tolist()):
            by_node.setdefault(n, set()).add(v)
        return [by_node[int(n)] for n in self.walk]


def synthetic_graph(
    kind: str, size: int, rng: np.random.Generator, shortcuts: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """GT node graph: ``loop`` of ``size`` nodes or ``grid`` of size x size; plus random shortcuts.

    Returns (edges [E x 2] int64 with a < b, positions [Nn x 2] float64 in m, 1 m spacing).
    """
    if kind == "loop":
        n = size
        a = np.arange(n)
        edges = np.stack([a, (a + 1) % n], 1)
        ang = 2 * np.pi * a / n
        xy = np.stack([np.cos(ang), np.sin(ang)], 1) * n / (2 * np.pi)
    elif kind == "grid":
        n = size * size
        idx = np.arange(n).reshape(size, size)
        edges = np.concatenate(
            [np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1), np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1)]
        )
        xy = np.stack(np.divmod(np.arange(n), size)[::-1], 1).astype(np.float64)
    else:
        raise ValueError(f"unknown graph kind {kind!r}")
    if shortcuts:
        extra = rng.integers(0, n, size=(shortcuts, 2))
        edges = np.concatenate([edges, extra[extra[:, 0] != extra[:, 1]]])
    edges = np.sort(edges, axis=1)
    edges = np.unique(edges, axis=0)
    return edges.astype(np.int64), xy


def synthetic_descriptors(
    n_nodes: int,
    dim: int,
    rng: np.random.Generator,
    images_per_node: int = 1,
    view_noise: float = 0.3,
    alias_share: float = 0.2,
    alias_strength: float = 0.8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Node appearances [Nn x D], map vertex descriptors [N x D] and vertex_node [N].

    A random ``alias_share`` of the nodes take ``alias_strength`` of their appearance from another
    random node (perceptual aliasing); each vertex adds ``view_noise`` of fresh noise.
    """
    app = rng.normal(size=(n_nodes, dim))
    app /= np.linalg.norm(app, axis=1, keepdims=True)
    n_alias = round(alias_share * n_nodes)
    if n_alias:
        src = rng.choice(n_nodes, n_alias, replace=False)
        dst = rng.choice(n_nodes, n_alias, replace=False)
        for s, d in zip(src, dst):
            if s != d:
                app[d] = alias_strength * app[s] + np.sqrt(1 - alias_strength**2) * app[d]
    app /= np.linalg.norm(app, axis=1, keepdims=True)
    vertex_node = np.repeat(np.arange(n_nodes), images_per_node)
    z = app[vertex_node] + view_noise * rng.normal(size=(vertex_node.size, dim)) / np.sqrt(dim)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    return app.astype(np.float32), z.astype(np.float32), vertex_node.astype(np.int64)


def synthetic_walk(
    node_edges: np.ndarray, n_nodes: int, steps: int, rng: np.random.Generator, stay: float = 0.3, start: int = -1
) -> np.ndarray:
    """Random walk [steps] over GT nodes: stay with probability ``stay``, else move one edge."""
    nbrs: list[list[int]] = [[] for _ in range(n_nodes)]
    for a, b in node_edges.tolist():
        nbrs[a].append(b)
        nbrs[b].append(a)
    v = int(rng.integers(n_nodes)) if start < 0 else start
    out = np.empty(steps, np.int64)
    prev = -1
    for t in range(steps):
        out[t] = v
        if rng.random() >= stay and nbrs[v]:
            options = [u for u in nbrs[v] if u != prev] or nbrs[v]  # prefer not to turn back
            prev, v = v, int(options[rng.integers(len(options))])
    return out


def make_world(
    kind: str = "loop",
    size: int = 40,
    dim: int = 64,
    steps: int = 120,
    query_noise: float = 1.0,
    seed: int = 0,
    images_per_node: int = 1,
    shortcuts: int = 0,
    alias_share: float = 0.2,
    kidnap_at: int = -1,
) -> SyntheticWorld:
    """A complete synthetic world; ``kidnap_at >= 0`` restarts the walk at a random node there."""
    rng = np.random.default_rng(seed)
    node_edges, xy = synthetic_graph(kind, size, rng, shortcuts)
    n_nodes = xy.shape[0]
    app, z, vertex_node = synthetic_descriptors(n_nodes, dim, rng, images_per_node, alias_share=alias_share)
    walk = synthetic_walk(node_edges, n_nodes, steps, rng)
    if 0 <= kidnap_at < steps:
        far = int((walk[kidnap_at] + n_nodes // 2) % n_nodes)
        walk[kidnap_at:] = synthetic_walk(node_edges, n_nodes, steps - kidnap_at, rng, start=far)
    q = app[walk] + query_noise * rng.normal(size=(steps, dim)) / np.sqrt(dim)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    # map edges: every vertex pair of the same node or of GT-adjacent nodes
    by_node = [np.flatnonzero(vertex_node == k) for k in range(n_nodes)]
    pairs = []
    for a, b in np.concatenate([node_edges, np.stack([np.arange(n_nodes)] * 2, 1)]).tolist():
        for u in by_node[a]:
            for v in by_node[b]:
                if u < v:
                    pairs.append((u, v))
                elif v < u:
                    pairs.append((v, u))
    map_edges = np.unique(np.array(pairs, np.int64).reshape(-1, 2), axis=0)
    return SyntheticWorld(node_edges, xy, vertex_node, map_edges, z, walk, q.astype(np.float32))


def write_synthetic(world: SyntheticWorld, root: Path, stream: str = "walk") -> tuple[RunLayout, DatasetLayout]:
    """Write ``root/run`` (images, descriptors, edges, run.json) and ``root/dataset`` (GT + stream).

    Map image ``k`` is the (absent) file ``v{k:05d}.png``; the stream ships its query
    descriptors, so no image is read.
    """
    root = Path(root)
    run, ds = RunLayout(root / "run"), DatasetLayout(root / "dataset")
    n = world.descriptors.shape[0]
    files = [f"v{k:05d}.png" for k in range(n)]
    write_table(
        run.images,
        "images",
        {
            "image_id": np.arange(n, dtype=np.int32),
            "path": files,
            "sha256": [f"{k:064x}" for k in range(n)],
            "width": np.full(n, 64, np.int32),
            "height": np.full(n, 48, np.int32),
            "status": ["ok"] * n,
            "reason": [None] * n,
            "duplicate_of": [None] * n,
        },
    )
    write_table(
        run.descriptors,
        "descriptors",
        {"image_id": np.arange(n, dtype=np.int32), "descriptor": world.descriptors},
        vector_dim=world.descriptors.shape[1],
    )
    e = world.map_edges
    write_table(
        run.edges,
        "edges",
        {
            "i": e[:, 0].astype(np.int32),
            "j": e[:, 1].astype(np.int32),
            "weight": np.full(len(e), 50.0),
            "kind": ["msf"] * len(e),
        },
    )
    write_json(run.run_json, {"images_root": str(ds.images_dir), "dataset_root": str(ds.root)})
    xy = world.node_xy
    vn = world.vertex_node
    write_table(
        ds.images,
        "dataset_images",
        {
            "image_id": np.arange(n, dtype=np.int32),
            "file": files,
            "node_id": vn.astype(np.int32),
            "x_m": xy[vn, 0],
            "y_m": xy[vn, 1],
            "yaw_rad": np.zeros(n),
        },
    )
    write_table(
        ds.nodes,
        "nodes",
        {
            "node_id": np.arange(len(xy), dtype=np.int32),
            "x_m": xy[:, 0],
            "y_m": xy[:, 1],
            "junction": np.zeros(len(xy), bool),
        },
    )
    ne = world.node_edges
    write_table(
        ds.gt_edges,
        "gt_edges",
        {
            "node_a": ne[:, 0].astype(np.int32),
            "node_b": ne[:, 1].astype(np.int32),
            "geodesic_m": np.linalg.norm(xy[ne[:, 0]] - xy[ne[:, 1]], axis=1),
        },
    )
    sdir = ds.stream(stream)
    f = world.walk.size
    w = world.walk
    write_table(
        sdir / "frames.parquet",
        "frames",
        {
            "t": np.arange(f) * 0.5,
            "file": [f"{t:06d}.png" for t in range(f)],
            "x_m": xy[w, 0],
            "y_m": xy[w, 1],
            "yaw_rad": np.zeros(f),
            "node_id": w.astype(np.int32),
            "difficult": np.zeros(f, bool),
        },
    )
    write_table(
        sdir / "descriptors.parquet",
        "descriptors",
        {"image_id": np.arange(f, dtype=np.int32), "descriptor": world.queries},
        vector_dim=world.queries.shape[1],
    )
    return run, ds


def _parse_range(text: str) -> tuple[int, int]:
    try:
        a, b = text.split(":")
        return int(a), int(b)
    except ValueError:
        raise UserError("--kidnap", f"'{text}' is not START:STOP") from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pipeline.replay.sources.sim", description=__doc__.splitlines()[0])
    p.add_argument("dataset", type=Path, help="simulated DATASET directory")
    p.add_argument("--stream", help="stream name (default: every stream)")
    p.add_argument("--kidnap", required=True, metavar="A:B,C:D", help="frame ranges of the two segments")
    args = p.parse_args(argv)

    def body() -> None:
        first, second = (_parse_range(x) for x in args.kidnap.split(","))
        targets = [DatasetLayout(args.dataset).stream(args.stream)] if args.stream else streams(args.dataset)
        if not targets:
            raise UserError(args.dataset, "no streams found")
        for s in targets:
            print(kidnapped(s, first, second))

    return run_cli(body)


if __name__ == "__main__":
    raise SystemExit(main())
