"""Experiment: a cropped second view of every map image for the localization likelihood.

A ``rot+crop`` query shows 50-70 % of a view, magnified, and its descriptor lands nearer the next
place ahead (docs/localization.md). This script gives every map vertex a second descriptor, its
image's central ``--keep`` crop resized back to full size (encoded with the map's own encoder,
like a query), and replays the node paths with a vertex's distance = the smaller of its two
views, the crop view's distances put in the units of the full view's (median and 2.5-97.5 %
spread over the vertices, as for the query pyramid) plus ``margin`` x that spread (a handicap
for the crop view; 0 = plain minimum). Prints accuracy per condition for each margin.

    .venv/bin/python scripts/map_crop_views.py RUN [RUN ...] --keep 0.65 --margins 0,0.1,0.2 \
        --methods bpl,vpr --cache-dir /tmp/crops

The crop descriptors are cached as ``CACHE_DIR/<run name hash>-<keep>.npy``. Not a pipeline
feature: docs/localization.md records the result on the development set and why it stays out.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
from pathlib import Path

import numpy as np

from pipeline.artifacts import RunLayout, read_table
from pipeline.config import LocalizeConfig
from pipeline.replay import baselines, bpl, driver, likelihood, mapdata, metrics, queries
from pipeline.sim.perturb import CONDITIONS

ORIGINAL = likelihood.distances_to


def crop_descriptors(run: RunLayout, md: mapdata.MapData, keep: float, cache_dir: Path) -> np.ndarray:
    """[N x D] descriptors of the central ``keep`` crop of every map vertex's image (cached)."""
    import cv2

    from pipeline.mapping.descriptors import QueryEncoder

    key = hashlib.sha256(str(run.root.resolve()).encode()).hexdigest()[:12]
    path = cache_dir / f"{key}-{keep:g}.npy"
    if path.is_file():
        return np.load(path)
    images = read_table(run.images, "images").to_pandas().set_index("image_id")
    root = run.dataset_root() / "images"
    enc = QueryEncoder(run)
    out = []
    for vid in md.vertex_ids.tolist():
        rgb = queries.read_rgb(root / images.loc[int(vid), "path"])
        h, w = rgb.shape[:2]
        cw, ch = round(w * keep), round(h * keep)
        x0, y0 = (w - cw) // 2, (h - ch) // 2
        crop = cv2.resize(rgb[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
        out.append(np.asarray(enc.encode(crop), dtype=np.float32))
    arr = np.stack(out)
    cache_dir.mkdir(parents=True, exist_ok=True)
    np.save(path, arr)
    return arr


class TwoViewDistances:
    """Stands in for ``distances_to`` while a replay runs: the full-map call gets both views."""

    def __init__(self, crop: np.ndarray, margin: float) -> None:
        self.crop, self.margin, self.orig = crop, margin, ORIGINAL

    def __call__(self, query, descriptors, sq_norms=None, kind="l2sq", scale_match=None):
        if descriptors.shape[0] != self.crop.shape[0]:
            return self.orig(query, descriptors, sq_norms, kind, scale_match)
        q = np.asarray(query, dtype=np.float32).reshape(-1, descriptors.shape[1])
        rows = np.stack(
            [self.orig(r, descriptors, None, kind) for r in q] + [self.orig(r, self.crop, None, kind) for r in q]
        )
        gain, offset = likelihood.match_scales(rows)
        lo, hi = likelihood.quantiles(rows[0], (0.025, 0.975))
        offset = offset.copy()
        offset[q.shape[0] :] += self.margin * (hi - lo)
        return likelihood.matched_min(rows, (gain, offset))


def accuracy(run: RunLayout, stream_dir: Path, condition: str, method: str) -> float:
    inp = driver.replay_inputs(LocalizeConfig(), run, stream_dir, condition, method)
    res = driver.replay(baselines.make_localizer(method, inp.cfg, inp.map), inp.queries, desc=method)
    correct = metrics.correct_frames(inp.map.vertex_node[res["estimate"]], inp.true_node, inp.valid)
    return float(np.mean([bool(c) for c in correct if c is not None]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN")
    p.add_argument("--keep", type=float, default=0.65, help="side share of the central crop")
    p.add_argument("--margins", default="0,0.1,0.2", help="handicaps of the crop view, in 2.5-97.5 %% spreads")
    p.add_argument("--methods", default="bpl,vpr")
    p.add_argument("--conditions", default=",".join(CONDITIONS))
    p.add_argument("--streams", default="path*")
    p.add_argument("--cache-dir", type=Path, required=True)
    args = p.parse_args(argv)
    logging.disable(logging.WARNING)
    conds, methods = args.conditions.split(","), args.methods.split(",")
    runs = [RunLayout(r) for r in args.runs]
    crops = {}
    for run in runs:
        first = sorted(run.dataset_root().glob(f"streams/{args.streams}"))[0]
        crops[run.root] = crop_descriptors(run, mapdata.load_map(run, first), args.keep, args.cache_dir)
    print(f"| views | margin | method | {' | '.join(conds)} | mean of the perturbed |")
    print("|---|---|---|" + "---|" * (len(conds) + 1))
    for margin in [None, *[float(m) for m in args.margins.split(",")]]:
        for method in methods:
            per_cond = []
            for cond in conds:
                per_world = []
                for run in runs:
                    if margin is not None:
                        likelihood.distances_to = bpl.distances_to = baselines.distances_to = TwoViewDistances(
                            crops[run.root], margin
                        )
                    try:
                        streams = sorted(run.dataset_root().glob(f"streams/{args.streams}"))
                        per_world.append(np.mean([accuracy(run, sd, cond, method) for sd in streams]))
                    finally:
                        likelihood.distances_to = bpl.distances_to = baselines.distances_to = ORIGINAL
                per_cond.append(float(np.mean(per_world)))
            pert = [a for c, a in zip(conds, per_cond, strict=True) if c != "clean"]
            views = "full" if margin is None else f"full + crop {args.keep:g}"
            cells = " | ".join(f"{a:.3f}" for a in per_cond)
            print(f"| {views} | {'' if margin is None else f'{margin:g}'} | {method} | {cells} | {np.mean(pert):.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
