"""Experiment: single-frame VPR accuracy on node paths for VLAD vocabularies of several sizes.

For each map RUN (a VLAD run with its feature store), every vocabulary size K of ``--sizes`` is
fitted on the map's own local features by the descriptors stage's own fit (same sampling, seed,
k-means and PCA setting), the map's images and the node-path queries are encoded with it as the
stage encodes them, and each query
is given the GT node of its nearest map descriptor (the ``vpr`` baseline). Queries are perturbed
per condition with the replay's seeded generator, so the frames are the replay's own; with
``--pyramid`` the query is also encoded shrunk to 2^-1/2 and a vertex is as far as the nearer
of the two scales after the scale match of :func:`pipeline.replay.likelihood.distances_to` (``vpr-pyr2``).
Prints a Markdown table: accuracy per condition (frames of all paths pooled per world, then the
mean over the worlds) and the mean of the four perturbations.

    .venv/bin/python scripts/vlad_vocabulary.py RUN [RUN ...] --sizes 32,64,128 [--pyramid] \
        --cache-dir /tmp/vlad-queries

Query frames' local features are cached in ``CACHE_DIR/<world>-<stream>-<condition>[-x<scale>].npz``
(the extraction is the slow part; the vocabularies are refitted every time). Not a pipeline
feature: docs/localization.md records what it measured and the default it led to.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline.artifacts import RunLayout, read_table
from pipeline.config import LocalizeConfig
from pipeline.mapping.descriptors import QueryEncoder
from pipeline.mapping.descriptors.encode import _encode_vlad, _fit
from pipeline.mapping.features import features_hash
from pipeline.mapping.features.extract import extract
from pipeline.mapping.features.image import resize_long_side
from pipeline.mapping.features.store import FeatureStore
from pipeline.replay import driver, likelihood, mapdata, metrics
from pipeline.replay.queries import query_images, query_scales
from pipeline.sim.perturb import CONDITIONS


def query_features(
    enc: QueryEncoder, stream_dir: Path, condition: str, seed: int, scale: float, cache: Path
) -> list[np.ndarray]:
    """Local descriptors of every frame of a stream under ``condition``, shrunk by ``scale`` (cached)."""
    suffix = "" if scale == 1.0 else f"-x{scale:.3f}"
    path = cache / f"{stream_dir.parents[1].name}-{stream_dir.name}-{condition}{suffix}.npz"
    if path.is_file():
        z = np.load(path)
        return [z[k] for k in sorted(z.files, key=int)]
    frames = read_table(stream_dir / "frames.parquet", "frames").to_pydict()
    files = [stream_dir / "images" / name for name in frames["file"]]
    size = enc.cfg.features.resize_long_side
    out = [
        extract(enc.cfg.features, resize_long_side(im, size))[2] for im in query_images(files, condition, seed, scale)
    ]
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, **{str(i): d for i, d in enumerate(out)})
    return out


def world_accuracy(run: RunLayout, sizes: list[int], conditions: list[str], pyramid: bool, cache: Path) -> dict:
    """{K: {condition: accuracy}} of single-frame VPR over the run's dataset's node paths."""
    streams = sorted(run.dataset_root().glob("streams/path*"))
    md = mapdata.load_map(run, streams[0])
    enc = QueryEncoder(run)
    store = FeatureStore(run.features_dir, features_hash(enc.cfg.features))
    images = read_table(run.images, "images").to_pydict()
    sha = dict(zip(images["image_id"], images["sha256"]))
    local = [store.read(sha[int(v)]).descriptors for v in md.vertex_ids]
    seed = LocalizeConfig().seed
    scales = query_scales(2 if pyramid else 1)
    queries = {
        (sd, c): [query_features(enc, sd, c, seed, s, cache) for s in scales] for sd in streams for c in conditions
    }
    truth = {}
    for sd in streams:
        frames = read_table(sd / "frames.parquet", "frames").to_pydict()
        truth[sd] = (
            [None if v is None else int(v) for v in frames["node_id"]],
            driver.valid_sets(sd, len(frames["t"])),
        )
    out = {}
    for k in sizes:
        cfg = replace(enc.cfg, descriptors=replace(enc.cfg.descriptors, vocabulary_size=k))
        vocabulary = _fit(cfg, local, [len(x) for x in local], info={"source": "scripts/vlad_vocabulary.py"})
        mapdesc = _encode_vlad(vocabulary, local)
        acc = {}
        for c in conditions:
            correct = []
            for sd in streams:
                per_scale = [_encode_vlad(vocabulary, q) for q in queries[(sd, c)]]
                q = np.stack(per_scale, axis=1)  # [F x S x D]
                nearest = [
                    int(np.argmin(likelihood.distances_to(row if len(scales) > 1 else row[0], mapdesc))) for row in q
                ]
                correct += metrics.correct_frames(md.vertex_node[nearest], *truth[sd])
            acc[c] = float(np.mean([bool(x) for x in correct if x is not None]))
        out[k] = acc
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN")
    p.add_argument("--sizes", default="32,64,128", help="vocabulary sizes K, comma-separated")
    p.add_argument("--conditions", default=",".join(CONDITIONS))
    p.add_argument("--pyramid", action="store_true", help="two-scale query pyramid (vpr-pyr2)")
    p.add_argument("--cache-dir", type=Path, required=True)
    args = p.parse_args(argv)
    logging.disable(logging.WARNING)
    sizes, conds = [int(k) for k in args.sizes.split(",")], args.conditions.split(",")
    per_world = [world_accuracy(RunLayout(r), sizes, conds, args.pyramid, args.cache_dir) for r in args.runs]
    method = "vpr-pyr2" if args.pyramid else "vpr"
    print(f"| K | method | {' | '.join(conds)} | mean of the perturbed |")
    print("|---|---|" + "---|" * (len(conds) + 1))
    for k in sizes:
        acc = [float(np.mean([w[k][c] for w in per_world])) for c in conds]
        pert = [a for c, a in zip(conds, acc, strict=True) if c != "clean"]
        print(f"| {k} | {method} | {' | '.join(f'{a:.3f}' for a in acc)} | {np.mean(pert):.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
