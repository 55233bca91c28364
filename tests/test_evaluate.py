"""evaluate: confusion counts on hand-made graphs, node vs image level, structure, wall crossings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.artifacts import DatasetLayout, RunLayout, read_json, read_table, write_json, write_table
from pipeline.config import EvaluateConfig
from pipeline.errors import UserError
from pipeline.evaluate import main as evaluate_main
from pipeline.evaluate import metrics as em
from pipeline.evaluate import structure as es

# A corridor of 4 nodes at x = 0, 2, 4, 6 m (y = 1 m), GT edges 0-1, 1-2, 2-3, two images per node.
# A wall at x = 5 m separates node 3 from the rest (the GT edge 2-3 passes a door we do not draw).
NODE_X = [0.0, 2.0, 4.0, 6.0]
GT_EDGES = [(0, 1), (1, 2), (2, 3)]
# predicted: same node (TP), 0-1 (TP), 1-2 (TP), 0-3 (FP, crosses wall), 1-3 (FP, crosses wall),
# a duplicate of (1, 2) given reversed, and an edge to the rejected image 8 (dropped).
PRED = [(0, 1), (1, 2), (3, 4), (0, 7), (2, 6), (2, 1), (5, 8)]


def make_dataset(root: Path, with_occupancy: bool = True) -> DatasetLayout:
    gt = DatasetLayout(root)
    files = [f"n{k // 2}_{k % 2}.png" for k in range(8)] + ["extra.png"]
    write_table(
        gt.images,
        "dataset_images",
        {
            "image_id": list(range(9)),
            "file": files,
            "node_id": [k // 2 for k in range(8)] + [None],
            "x_m": [NODE_X[k // 2] for k in range(8)] + [None],
            "y_m": [1.0] * 8 + [None],
            "yaw_rad": [0.0, np.pi] * 4 + [None],
        },
    )
    write_table(
        gt.nodes,
        "nodes",
        {"node_id": [0, 1, 2, 3], "x_m": NODE_X, "y_m": [1.0] * 4, "junction": [False] * 4},
    )
    write_table(
        gt.gt_edges,
        "gt_edges",
        {"node_a": [a for a, _ in GT_EDGES], "node_b": [b for _, b in GT_EDGES], "geodesic_m": [2.0] * 3},
    )
    if with_occupancy:
        occ = np.zeros((20, 80), dtype=np.uint8)  # 0.1 m cells, x in [0, 8), y in [0, 2)
        occ[:, 50] = 1  # wall at x in [5.0, 5.1)
        np.save(gt.occupancy, occ)
        gt.occupancy_json.write_text(json.dumps({"resolution_m": 0.1, "origin_m": [0.0, 0.0]}))
    return gt


def make_run(root: Path, pred: list[tuple[int, int]] = PRED) -> RunLayout:
    run = RunLayout(root)
    paths = [f"n{k // 2}_{k % 2}.png" for k in range(8)] + ["n0_0_copy.png", "not_in_dataset.png"]
    status = ["ok"] * 8 + ["rejected", "ok"]
    write_table(
        run.images,
        "images",
        {
            "image_id": list(range(10)),
            "path": paths,
            "sha256": [f"{k:064x}" for k in range(10)],
            "width": [64] * 10,
            "height": [48] * 10,
            "status": status,
            "reason": [None] * 8 + ["too small", None],
            "duplicate_of": [None] * 10,
        },
    )
    write_table(
        run.edges,
        "edges",
        {
            "i": [a for a, _ in pred],
            "j": [b for _, b in pred],
            "weight": [100.0] * len(pred),
            "kind": ["msf"] * len(pred),
        },
    )
    return run


def test_image_and_node_level_counts(tmp_path: Path) -> None:
    gt = make_dataset(tmp_path / "ds")
    run = make_run(tmp_path / "run")
    out = evaluate_main(EvaluateConfig(), run, gt)
    assert out == run.evaluation
    ev = read_json(out)
    im = ev["image"]
    # N = 8 -> 28 pairs; positives = 4 same-node pairs + 3 GT edges x 2 x 2 images = 16
    assert (im["images"], im["pairs"], im["positives"]) == (8, 28, 16)
    assert (im["tp"], im["fp"], im["fn"], im["tn"]) == (3, 2, 13, 10)
    assert im["precision"] == pytest.approx(3 / 5)
    assert im["recall"] == pytest.approx(3 / 16)
    assert im["f1"] == pytest.approx(2 * 0.6 * (3 / 16) / (0.6 + 3 / 16))
    assert im["accuracy"] == pytest.approx(13 / 28)
    assert im["edges_outside_universe"] == 1
    nd = ev["node"]
    # node pairs predicted: 0-1, 1-2, 0-3, 1-3 (the same-node edge is dropped); true: 0-1, 1-2, 2-3
    assert (nd["tp"], nd["fp"], nd["fn"], nd["tn"]) == (2, 2, 1, 1)
    assert nd["same_node_edges_dropped"] == 1
    # the false node edges 0-3 (3 GT hops along the chain 0-1-2-3) and 1-3 (2 hops)
    assert nd["false_edges_by_gt_hops"] == {"2": 1, "3-5": 1, "6+": 0}
    assert ev["universe"]["excluded"] == {"rejected": 1, "not_in_dataset": 1, "no_node": 0}
    # the metrics table holds the same numbers
    t = read_table(run.metrics, "metrics").to_pylist()
    assert [r["level"] for r in t] == ["image", "node"]
    assert t[0]["tp"] == 3 and t[1]["fp"] == 2
    assert t[0]["accuracy"] == pytest.approx(13 / 28)
    # wall crossing: (0, 7) and (2, 6) cross x = 5 m, 2 of the 5 evaluated edges
    wc = ev["wall_crossing"]
    assert wc["available"] and wc["edges_tested"] == 5 and wc["crossing"] == 2
    assert wc["share"] == pytest.approx(0.4)
    assert wc["crossing_false_edges"] == 2
    # structure of the predicted image graph: 8 vertices, 5 edges
    ig = ev["structure"]["image_graph"]
    assert ig["vertices"] == 8 and ig["edges"] == 5
    assert ig["mean_degree"] == pytest.approx(10 / 8)
    assert ev["structure"]["gt_node_graph"]["diameter"] == 3
    assert "image_true_pair" in ev["definitions"] and "edges" in ev["inputs"]


def test_adjacent_rule_and_resume(tmp_path: Path) -> None:
    gt = make_dataset(tmp_path / "ds", with_occupancy=False)
    run = make_run(tmp_path / "run")
    ev = read_json(evaluate_main(EvaluateConfig(true_edge="adjacent"), run, gt))
    # same-node pairs are negatives now: positives 12, the same-node edge (0, 1) is a false positive
    assert ev["image"]["positives"] == 12
    assert (ev["image"]["tp"], ev["image"]["fp"]) == (2, 3)
    assert ev["wall_crossing"] == {"available": False}
    stamp = run.evaluation.stat().st_mtime_ns
    evaluate_main(EvaluateConfig(true_edge="adjacent"), run, gt)  # fresh: skipped
    assert run.evaluation.stat().st_mtime_ns == stamp
    with pytest.raises(UserError):
        evaluate_main(EvaluateConfig(true_edge="within-3-hops"), run, gt)


def test_perfect_map_scores_one(tmp_path: Path) -> None:
    gt = make_dataset(tmp_path / "ds", with_occupancy=False)
    every_true = [(a, b) for a in range(8) for b in range(a + 1, 8) if abs(a // 2 - b // 2) <= 1]
    run = make_run(tmp_path / "run", every_true)
    ev = read_json(evaluate_main(EvaluateConfig(), run, gt))
    assert ev["image"]["precision"] == 1.0 and ev["image"]["recall"] == 1.0 and ev["image"]["accuracy"] == 1.0
    assert ev["node"]["f1"] == 1.0


def test_errors_on_missing_or_foreign_inputs(tmp_path: Path) -> None:
    gt = make_dataset(tmp_path / "ds", with_occupancy=False)
    run = RunLayout(tmp_path / "empty")
    with pytest.raises(UserError, match=r"edges\.parquet"):
        evaluate_main(EvaluateConfig(), run, gt)
    other = make_run(tmp_path / "run")
    write_table(
        gt.images,
        "dataset_images",
        {"image_id": [0], "file": ["elsewhere.png"], "node_id": [0], "x_m": [0.0], "y_m": [0.0], "yaw_rad": [0.0]},
    )
    with pytest.raises(UserError, match="no accepted run image"):
        evaluate_main(EvaluateConfig(), other, gt)


def test_false_edge_hops_bins() -> None:
    from pipeline.evaluate.metrics import false_edge_hops

    # GT: chain 0-1-...-7 and a separate pair 10-11
    ga, gb = np.array([0, 1, 2, 3, 4, 5, 6, 10]), np.array([1, 2, 3, 4, 5, 6, 7, 11])
    fp_a, fp_b = np.array([0, 0, 0, 2, 0, 3]), np.array([2, 5, 6, 7, 10, 99])
    # 0-2: 2 hops; 0-5: 5; 0-6: 6 (beyond the cutoff); 2-7: 5; 0-10: not connected; 3-99: unknown node
    assert false_edge_hops(fp_a, fp_b, ga, gb) == {"2": 1, "3-5": 2, "6+": 3}
    assert false_edge_hops(np.array([], int), np.array([], int), ga, gb) == {"2": 0, "3-5": 0, "6+": 0}


def test_count_true_pairs_matches_brute_force() -> None:
    rng = np.random.default_rng(3)
    node = rng.integers(0, 12, size=40)
    ga, gb = rng.integers(0, 15, size=20), rng.integers(0, 15, size=20)
    keep = ga != gb
    pairs = {(min(a, b), max(a, b)) for a, b in zip(ga[keep], gb[keep])}
    ca = np.array([p[0] for p in pairs])
    cb = np.array([p[1] for p in pairs])
    brute = sum(
        1
        for x in range(40)
        for y in range(x + 1, 40)
        if node[x] == node[y] or (min(node[x], node[y]), max(node[x], node[y])) in pairs
    )
    assert em.count_true_image_pairs(node, ca, cb) == brute


def test_graph_structure_path_graph() -> None:
    # path 0-1-2-3-4 plus the isolated vertex 5; a duplicate and a self loop are ignored
    i = np.array([0, 1, 2, 3, 1, 2])
    j = np.array([1, 2, 3, 4, 0, 2])
    s = es.graph_structure(6, i, j)
    assert s["edges"] == 4 and s["components"] == 2 and s["isolated"] == 1
    assert s["largest_component"] == 5 and s["largest_component_share"] == pytest.approx(5 / 6)
    assert s["diameter"] == 4 and s["avg_shortest_path"] == pytest.approx(2.0)
    assert s["mean_degree"] == pytest.approx(8 / 6)
    assert not s["paths_sampled"]
    sampled = es.graph_structure(6, i, j, exact_limit=2, sample_sources=3, seed=1)
    assert sampled["paths_sampled"] and sampled["path_sources"] == 3
    assert sampled["diameter"] == 4  # the double sweep finds the true diameter of a path
    empty = es.graph_structure(3, np.zeros(0), np.zeros(0))
    assert empty["components"] == 3 and empty["diameter"] == 0


def test_wall_crossings_with_door() -> None:
    res = 0.1
    blocked = np.zeros((40, 40), dtype=bool)  # 4 m x 4 m, origin (-2, -2)
    blocked[:, 20] = True  # wall at x in [0, 0.1)
    blocked[18:22, 20] = False  # a 0.4 m door at y in [-0.2, 0.2)
    p0 = np.array([[-1.0, -1.5], [-1.0, 0.0], [-1.0, -1.5], [-1.0, 1.0], [0.5, 0.5]])
    p1 = np.array([[1.0, -1.5], [1.0, 0.0], [1.0, -0.5], [-1.5, -1.0], [0.5, 0.5]])
    got = es.wall_crossings(p0, p1, blocked, res, (-2.0, -2.0))
    # through the wall, through the door, diagonal through the wall, same side, zero length
    assert got.tolist() == [True, False, True, False, False]
    # chunking does not change the answer
    again = es.wall_crossings(p0, p1, blocked, res, (-2.0, -2.0), max_samples=7)
    assert again.tolist() == got.tolist()


def test_occupancy_json_errors(tmp_path: Path) -> None:
    np.save(tmp_path / "occupancy.npy", np.zeros((2, 2), dtype=np.uint8))
    write_json(tmp_path / "occupancy.json", {"resolution_m": 0.1})
    with pytest.raises(UserError, match="origin_m"):
        es.load_occupancy(tmp_path / "occupancy.npy", tmp_path / "occupancy.json")
    assert es.load_occupancy(tmp_path / "missing.npy", tmp_path / "occupancy.json") is None


def _exact_r_similarity(x: np.ndarray, r: float, rng: np.random.Generator) -> np.ndarray:
    """y with sample Pearson r(x, y) == r exactly (noise orthogonalised against x)."""
    xc = (x - x.mean()) / np.linalg.norm(x - x.mean())
    e = rng.normal(size=x.size)
    e -= e.mean()
    e -= (e @ xc) * xc
    e /= np.linalg.norm(e)
    return r * xc + np.sqrt(1 - r * r) * e


def test_pearson_descriptor_inliers_known_r(tmp_path: Path) -> None:
    from pipeline.evaluate import correlation as ec

    rng = np.random.default_rng(7)
    run = RunLayout(tmp_path / "run")
    # verified pairs (k, k + 1), k = 1..30, and (0, 41): similarity is an affine function of inliers -> r = 1
    vi = np.concatenate([np.arange(1, 31), [0]])
    vj = np.concatenate([np.arange(2, 32), [41]])
    inl_v = rng.integers(20, 400, size=31)
    sim_v = 0.2 + 0.7 * (inl_v - inl_v.min()) / np.ptp(inl_v)
    write_table(
        run.verified,
        "verified",
        {
            "i": vi,
            "j": vj,
            "distance": np.sqrt(2 * (1 - sim_v)),
            "num_matches": inl_v + 10,
            "inliers": inl_v,
            "model": ["fundamental"] * 31,
        },
    )
    # calibration samples: anchor 0 vs 0..41; 1..40 have an exact r = 0.6 against inliers, the self row
    # and the row of the verified pair (0, 41) are dropped
    inl_c = rng.integers(0, 300, size=40).astype(np.float64)
    y = _exact_r_similarity(inl_c, 0.6, rng)
    sim_c = 0.5 * y / np.abs(y).max()  # affine map keeps r, stays inside [-1, 1]
    write_table(
        run.calibration_samples,
        "calibration_samples",
        {
            "anchor": [0] * 42,
            "image_id": np.arange(0, 42),
            "distance": np.sqrt(2 * (1 - np.concatenate([[1.0], sim_c, [-0.9]]))),
            "num_matches": np.concatenate([[500], inl_c + 5, [3]]).astype(int),
            "inliers": np.concatenate([[500], inl_c, [999]]).astype(int),
            "cluster": ["high"] * 42,
        },
    )
    res = ec.pearson_descriptor_inliers(run)
    assert res["verified"]["r"] == pytest.approx(1.0, abs=1e-5)
    assert res["calibration"]["r"] == pytest.approx(0.6, abs=1e-4)
    assert res["calibration"]["pairs"] == 40  # self row dropped, (0, 41) kept as verified
    assert res["pairs"] == 71
    s = ec.pair_samples(run)
    assert res["r"] == pytest.approx(float(np.corrcoef(s["similarity"], s["inliers"])[0, 1]), abs=1e-9)
    out = ec.main([run.root], tmp_path / "corr")
    data = read_json(out)
    assert data["runs"][0]["r"] == pytest.approx(res["r"])
    assert "unknown" in data["by_encoder"]
    assert (tmp_path / "corr" / "correlation.png").stat().st_size > 1000
    assert ec.pearson(np.ones(5), np.arange(5))["r"] is None


def test_empty_map(tmp_path: Path) -> None:
    gt = make_dataset(tmp_path / "ds")
    run = make_run(tmp_path / "run", [])
    ev = read_json(evaluate_main(EvaluateConfig(), run, gt))
    assert (ev["image"]["tp"], ev["image"]["fp"], ev["image"]["fn"], ev["image"]["tn"]) == (0, 0, 16, 12)
    assert ev["image"]["precision"] == 0.0 and ev["image"]["f1"] == 0.0
    assert ev["structure"]["image_graph"]["components"] == 8
    assert ev["wall_crossing"]["edges_tested"] == 0 and ev["wall_crossing"]["share"] == 0.0
