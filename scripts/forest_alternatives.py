"""Could another pruning rule lift RAVEL's node F1? An analysis on built maps, not a test.

For each clean RAVEL run it recomputes, from the run's own verified pairs and calibrated tau
(nothing is re-matched), the node-level F1 of:

* ``ravel``: the run's rule (spanning forest + k-means loop reinsertion), as a check;
* ``ceiling R``: the node-level recall of *every* verified pair above tau (no pruning): the
  recall no rule on these pairs can exceed;
* ``loop L>=a, n>=b``: the spanning forest plus every non-forest pair with at least ``b`` inliers
  whose two images are at least ``a`` forest edges apart (a rule meant to keep long loop
  closures and drop the short near-miss triangles);
* ``w = ...``: the spanning forest under another edge weight (inliers x descriptor similarity,
  inliers^2 / matches, similarity alone);
* ``oracle ...``: the forest with the *true* relative heading of the two cameras (from the
  dataset, which a real collection does not have): weight inliers x cos(heading change), or
  pairs turning more than 45 degrees left out. An upper bound for a rotation-aware weight that
  an essential-matrix decomposition could estimate;
* ``oracle w = -camera distance``: the forest with the *true* distance between the two cameras
  as the weight (nearest pairs first), the best any baseline-length estimate could give the
  forest, and the share of its false image edges that join parts of the map which no chain of
  true verified pairs (same or GT-adjacent nodes) connects;
* ``oracle pairs >= 1 m apart left out``: the forest (inlier weights) on the pairs whose cameras
  stand closer than the ground truth's own d_max (1 m);
* ``oracle triangle skips left out``: the forest without the pairs (a, c) that have a common
  verified neighbour b whose camera stands between theirs (angle a-b-c over 120 degrees, true
  positions), the bound of a three-view ordering test;
* ``GT edges unverified``: the share of GT edges with no verified pair above tau at all, and of
  those the share whose two nodes' view axes differ by more than 45 degrees and the share that
  touch a junction node (beside the same shares over all GT edges).

    .venv/bin/python scripts/forest_alternatives.py data/paper [home-0 home-1 ...]

prints one column per world and their mean, rows as above.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import networkx as nx
import numpy as np
import pandas as pd

from pipeline.artifacts import DatasetLayout, RunLayout, read_json, read_table
from pipeline.evaluate import metrics as em
from pipeline.mapping.descriptors.encode import run_build_config
from pipeline.mapping.prune import maximum_spanning_forest, prune

LOOP_RULES = ((2, 60), (4, 30), (6, 20), (8, 10))  # (forest hops apart >=, inliers >=)


def node_f1(universe: em.Universe, gt: pd.DataFrame, i: np.ndarray, j: np.ndarray) -> dict:
    m, _, _ = em.node_level(universe, gt["node_a"].to_numpy(), gt["node_b"].to_numpy(), np.asarray(i), np.asarray(j))
    return m


def world_rows(root: Path, world: str, method: str = "ravel") -> dict[str, float | str]:
    run, ds = RunLayout(root / "runs" / world / "clean" / method), DatasetLayout(root / "worlds" / world)
    ver = read_table(run.verified, "verified").to_pandas()
    tau = float(read_json(run.calibration)["tau"])
    uni = em.join_images(read_table(run.images, "images"), read_table(ds.images, "dataset_images"))
    gt = read_table(ds.gt_edges, "gt_edges", columns=["node_a", "node_b"]).to_pandas()
    i, j = ver["i"].to_numpy(np.int64), ver["j"].to_numpy(np.int64)
    n, d = ver["inliers"].to_numpy(np.float64), ver["distance"].to_numpy(np.float64)
    matches = np.maximum(ver["num_matches"].to_numpy(np.float64), 1.0)
    keep = n > tau
    i, j, n, d, matches = i[keep], j[keep], n[keep], d[keep], matches[keep]
    edges, _ = prune(i, j, n, tau, run_build_config(run).graph)  # the run's own rule
    out = {"tau": tau, "ravel": node_f1(uni, gt, edges["i"], edges["j"])["f1"]}
    out["ceiling R"] = node_f1(uni, gt, i, j)["recall"]

    in_forest = maximum_spanning_forest(i, j, n)
    forest = nx.Graph()
    forest.add_edges_from(zip(i[in_forest].tolist(), j[in_forest].tolist()))
    rest = np.flatnonzero(~in_forest)
    # a non-forest pair always lies inside one tree of the forest, so the path exists
    apart = np.array([nx.shortest_path_length(forest, int(i[k]), int(j[k])) for k in rest])
    for hops, inl in LOOP_RULES:
        add = rest[(apart >= hops) & (n[rest] >= inl)]
        sel = np.r_[np.flatnonzero(in_forest), add]
        out[f"loop L>={hops}, n>={inl}"] = node_f1(uni, gt, i[sel], j[sel])["f1"]

    yaw = pd.Series(uni.yaw_rad, index=uni.image_id)
    turn = np.abs((yaw.reindex(i).to_numpy() - yaw.reindex(j).to_numpy() + np.pi) % (2 * np.pi) - np.pi)
    for name, w in (
        ("w = inliers x similarity", n * (2.0 - d)),
        ("w = inliers^2 / matches", n * n / matches),
        ("w = similarity", 2.0 - d),
        ("oracle w = inliers x cos(turn)", n * np.cos(turn)),
    ):
        sel = maximum_spanning_forest(i, j, w)
        out[name] = node_f1(uni, gt, i[sel], j[sel])["f1"]
    small = turn < np.radians(45.0)
    sel = maximum_spanning_forest(i[small], j[small], n[small])
    out["oracle turn < 45 deg"] = node_f1(uni, gt, i[small][sel], j[small][sel])["f1"]

    xy = pd.DataFrame(uni.xy_m, index=uni.image_id, columns=["x", "y"])
    dist = np.hypot(*(xy.reindex(i).to_numpy() - xy.reindex(j).to_numpy()).T)
    sel = maximum_spanning_forest(i, j, -dist)
    out["oracle w = -camera distance"] = node_f1(uni, gt, i[sel], j[sel])["f1"]
    node_of = pd.Series(uni.node, index=uni.image_id)
    na, nb = node_of.reindex(i).to_numpy(), node_of.reindex(j).to_numpy()
    gt_pairs = set(zip(gt["node_a"].tolist(), gt["node_b"].tolist()))
    true = np.array([a == b or (min(a, b), max(a, b)) in gt_pairs for a, b in zip(na.tolist(), nb.tolist())])
    true_pairs = nx.Graph(list(zip(i[true].tolist(), j[true].tolist())))
    part = {v: c for c, members in enumerate(nx.connected_components(true_pairs)) for v in members}
    false = np.flatnonzero(sel & ~true)
    apart = [part.get(int(i[k]), -1 - int(i[k])) != part.get(int(j[k]), -1 - int(j[k])) for k in false]
    out["  its false edges joining parts no true chain joins"] = float(np.mean(apart)) if len(false) else 0.0
    near = dist < 1.0
    sel = maximum_spanning_forest(i[near], j[near], n[near])
    out["oracle pairs >= 1 m apart left out"] = node_f1(uni, gt, i[near][sel], j[near][sel])["f1"]

    nbr: dict[int, set[int]] = {}
    for a, c in zip(i.tolist(), j.tolist()):
        nbr.setdefault(a, set()).add(c)
        nbr.setdefault(c, set()).add(a)
    pos = xy.to_numpy()
    row = pd.Series(np.arange(len(xy)), index=xy.index)
    skip = np.zeros(i.size, dtype=bool)
    for k, (a, c) in enumerate(zip(i.tolist(), j.tolist())):
        for b in nbr[a] & nbr[c]:
            u, v = pos[row[a]] - pos[row[b]], pos[row[c]] - pos[row[b]]
            nu, nv = np.linalg.norm(u), np.linalg.norm(v)
            if nu > 0.1 and nv > 0.1 and u @ v < -0.5 * nu * nv:
                skip[k] = True
                break
    sel = maximum_spanning_forest(i[~skip], j[~skip], n[~skip])
    out["oracle triangle skips left out"] = node_f1(uni, gt, i[~skip][sel], j[~skip][sel])["f1"]

    # which GT edges no verified pair covers at all
    covered = set(zip(np.minimum(na, nb).tolist(), np.maximum(na, nb).tolist()))
    ga, gb = gt["node_a"].to_numpy(), gt["node_b"].to_numpy()
    miss = np.array([(min(a, b), max(a, b)) not in covered for a, b in zip(ga.tolist(), gb.tolist())])
    axis = pd.Series(uni.yaw_rad, index=uni.node).groupby(level=0).first()  # the two views are opposite
    d = np.abs((axis.reindex(ga).to_numpy() - axis.reindex(gb).to_numpy()) % np.pi)
    turned = np.minimum(d, np.pi - d) > np.radians(45.0)
    nodes = read_table(ds.nodes, "nodes", columns=["node_id", "junction"]).to_pandas()
    junction = set(nodes["node_id"][nodes["junction"].astype(bool)].tolist())
    at_junction = np.array([a in junction or b in junction for a, b in zip(ga.tolist(), gb.tolist())])
    out["GT edges unverified"] = miss.mean()
    out["  of them turning > 45 deg (of all GT)"] = f"{turned[miss].mean():.2f} ({turned.mean():.2f})"
    out["  of them at a junction (of all GT)"] = f"{at_junction[miss].mean():.2f} ({at_junction.mean():.2f})"
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="benchmark data root (data/paper): runs/WORLD/clean/ravel, worlds/WORLD")
    ap.add_argument("worlds", nargs="*", help="worlds (default: every runs/*/clean/METHOD with a map)")
    ap.add_argument("--method", default="ravel", help="the map's method directory (default: ravel)")
    args = ap.parse_args(argv)
    worlds = args.worlds or sorted(
        p.parts[-3] for p in (args.root / "runs").glob(f"*/clean/{args.method}") if (p / "edges.parquet").is_file()
    )
    if not worlds:
        print(f"{args.root}: no clean {args.method} maps under runs/", file=sys.stderr)
        return 2
    table = pd.DataFrame({w: world_rows(args.root, w, args.method) for w in worlds})
    numeric = table.apply(pd.to_numeric, errors="coerce")
    table["mean"] = numeric.mean(axis=1).round(3).astype(object).where(numeric.notna().all(axis=1), "")
    print(table.map(lambda v: round(v, 3) if isinstance(v, float) else v).to_markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
