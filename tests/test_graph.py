"""MSF + strong-loop reinsertion on hand-made graphs against networkx; graph statistics; the stage."""

from __future__ import annotations

import json
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from pipeline.config import GraphConfig, LoopRule
from pipeline.mapping.prune import graph_stats, kmeans_tau_add, maximum_spanning_forest, prune


def arrays(edges: list[tuple[int, int, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e = np.array(edges, dtype=np.float64)
    return e[:, 0].astype(np.int64), e[:, 1].astype(np.int64), e[:, 2]


def test_msf_matches_networkx_on_random_forest() -> None:
    rng = np.random.default_rng(0)
    pairs = {(int(a), int(b)) for a, b in rng.integers(0, 40, (150, 2)) if a < b}
    edges = [(a, b, float(rng.integers(16, 200))) for a, b in sorted(pairs)]
    edges += [(50, 51, 30.0), (51, 52, 40.0)]  # a second component
    i, j, w = arrays(edges)
    mask = maximum_spanning_forest(i, j, w)
    g = nx.Graph()
    g.add_weighted_edges_from(edges)
    ref = nx.maximum_spanning_tree(g)
    assert mask.sum() == ref.number_of_edges() == g.number_of_nodes() - nx.number_connected_components(g)
    assert w[mask].sum() == pytest.approx(ref.size(weight="weight"))


def test_msf_ties_go_to_smallest_pair_whatever_the_input_order() -> None:
    # a 4-cycle of equal weights: the forest drops the largest (i, j) edge
    edges = [(2, 3, 50.0), (0, 1, 50.0), (1, 2, 50.0), (0, 3, 50.0)]
    for perm in ([0, 1, 2, 3], [3, 2, 1, 0], [1, 3, 0, 2]):
        i, j, w = arrays([edges[k] for k in perm])
        mask = maximum_spanning_forest(i, j, w)
        kept = {(int(a), int(b)) for a, b in zip(i[mask], j[mask])}
        assert kept == {(0, 1), (0, 3), (1, 2)}


def kruskal_oracle(i: np.ndarray, j: np.ndarray, w: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Textbook Kruskal: edges by weight descending, equal weights in ``order``, union-find."""
    pos = np.empty(len(i), np.int64)
    pos[order] = np.arange(len(i))
    parent: dict[int, int] = {}

    def root(v: int) -> int:
        while parent.setdefault(v, v) != v:
            v = parent[v]
        return v

    mask = np.zeros(len(i), bool)
    for k in sorted(range(len(i)), key=lambda e: (-w[e], pos[e])):
        a, b = root(int(i[k])), root(int(j[k]))
        if a != b:
            parent[a] = b
            mask[k] = True
    return mask


def test_msf_equals_kruskal_with_ties_in_any_order() -> None:
    # few distinct weights (many ties), sparse non-contiguous vertex ids, several components
    rng = np.random.default_rng(3)
    for trial in range(120):
        nv = int(rng.integers(2, 50))
        a, b = rng.integers(0, nv, (2, int(rng.integers(1, 150)))) * 7 + 3
        pairs = np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], 1), axis=0)
        pairs = pairs[pairs[:, 0] < pairs[:, 1]]
        if len(pairs) == 0:
            continue
        i, j = pairs[:, 0], pairs[:, 1]
        w = rng.integers(1, 4, len(i)).astype(np.float64)
        order = rng.permutation(len(i)) if trial % 2 else np.lexsort((j, i))
        got = maximum_spanning_forest(i, j, w, order if trial % 2 else None)
        assert (got == kruskal_oracle(i, j, w, order)).all(), trial


def hand_graph() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # square 0-1-2-3 with a strong diagonal, a weak chord and an edge below tau
    return arrays([(0, 1, 100.0), (1, 2, 90.0), (2, 3, 80.0), (0, 3, 40.0), (0, 2, 95.0), (1, 3, 60.0), (3, 4, 10.0)])


def test_factor_rule_reinserts_only_strong_non_forest_edges() -> None:
    i, j, w = hand_graph()
    edges, tau_add = prune(i, j, w, tau=20.0, gc=GraphConfig(loop_rule=LoopRule.FACTOR, tau_add_factor=3.0))
    assert tau_add == 60.0
    got = {(a, b): k for a, b, k in zip(edges["i"], edges["j"], edges["kind"])}
    # networkx reference: MSF of the thresholded graph, plus non-MSF edges with W > 60
    g = nx.Graph()
    g.add_weighted_edges_from((a, b, c) for a, b, c in zip(i, j, w) if c > 20)
    ref = {tuple(sorted(e)) for e in nx.maximum_spanning_tree(g).edges()}
    loops = {(a, b) for a, b, c in zip(i.tolist(), j.tolist(), w) if c > 60 and (a, b) not in ref and c > 20}
    assert {e for e, k in got.items() if k == "msf"} == ref == {(0, 1), (0, 2), (2, 3)}
    assert {e for e, k in got.items() if k == "loop"} == loops == {(1, 2)}
    assert (3, 4) not in got  # below tau


def test_kmeans_rule_on_clear_clusters() -> None:
    w = np.array([10, 11, 12, 50, 51, 100, 101], float)
    assert kmeans_tau_add(w, k=3, top=2) == 50.0
    assert kmeans_tau_add(w, k=3, top=1) == 100.0
    assert kmeans_tau_add(np.array([30.0, 30.0, 70.0]), k=10, top=2) == 30.0  # k reduced to 2 distinct weights
    i, j, wg = hand_graph()
    edges, tau_add = prune(i, j, wg, tau=20.0, gc=GraphConfig(loop_rule=LoopRule.KMEANS, kmeans_k=3, kmeans_top=1))
    # weights above tau: 40, 60, 80, 90, 95, 100 -> clusters {40}, {60}, {80..100}: tau_add = 80
    assert tau_add == 80.0
    assert set(zip(edges["i"], edges["j"], edges["kind"])) == {
        (0, 1, "msf"),
        (0, 2, "msf"),
        (2, 3, "msf"),
        (1, 2, "loop"),
    }


def test_none_rule_and_no_msf() -> None:
    i, j, w = hand_graph()
    edges, tau_add = prune(i, j, w, 20.0, GraphConfig(loop_rule=LoopRule.NONE))
    assert tau_add is None and (edges["kind"] == "msf").all() and len(edges) == 3
    raw, _ = prune(i, j, w, 20.0, GraphConfig(msf=False))
    assert (raw["kind"] == "raw").all() and len(raw) == 6


def test_stats_against_networkx(monkeypatch: pytest.MonkeyPatch) -> None:
    import pandas as pd

    from pipeline.mapping import prune

    e = pd.DataFrame({"i": [0, 1, 2, 5], "j": [1, 2, 3, 6]})
    s = graph_stats(np.arange(8), e)
    assert s["components"] == 4 and s["largest_component"] == 4 and s["isolated_vertices"] == 2
    assert s["isolated_vertex_ids"] == [4, 7]
    path = nx.path_graph(4)
    assert s["avg_shortest_path"] == pytest.approx(nx.average_shortest_path_length(path))
    assert s["diameter"] == nx.diameter(path) and s["mean_degree"] == pytest.approx(1.0)
    monkeypatch.setattr(prune, "_EXACT_PATHS_MAX", 200)
    monkeypatch.setattr(prune, "_PATH_SAMPLES", 20)
    big = nx.path_graph(300)
    s = graph_stats(np.arange(300), pd.DataFrame({"i": [a for a, _ in big.edges()], "j": [b for _, b in big.edges()]}))
    assert s["paths_estimated"] and 150 <= s["diameter"] <= 299 and s["avg_shortest_path"] > 50
    assert "estimated from 20" in s["paths_note"]


def test_stage_image_without_keypoints_is_isolated(tmp_path: Path) -> None:
    from tests.test_verify import build_graph, mnn_cfg, warped_images, write_run

    cfg = mnn_cfg()
    run = write_run(tmp_path, cfg, warped_images(per_group=3), empty=(4,))
    edges = build_graph(cfg, run)
    stats = json.loads(run.graph_stats.read_text())
    assert 4 not in set(edges["i"]) | set(edges["j"])
    assert stats["isolated_vertex_ids"] == [4] and stats["isolated_without_keypoints"] == [4]
    assert stats["vertices"] == 9 and stats["tau"] > 0 and stats["loop_rule"] == cfg.graph.loop_rule.value
    assert stats["msf_edges"] + stats["loop_edges"] == stats["edges"] == len(edges)


def test_msf_ties_follow_path_rank_whatever_the_ids() -> None:
    """A RUN grown over nightly builds has ids out of path order: equal weights must still be
    decided by the path rank, as in a fresh build of the same images (ids == ranks)."""

    cycle = [(0, 1), (1, 2), (2, 3), (0, 3)]  # a 4-cycle of equal weights, in ranks
    gc = GraphConfig(loop_rule=LoopRule.NONE)
    for id_of in ([0, 1, 2, 3], [3, 1, 0, 2], [2, 0, 3, 1], [13, 11, 10, 12]):
        rank = {id_of[r]: r for r in range(4)}
        i = np.array([min(id_of[a], id_of[b]) for a, b in cycle])
        j = np.array([max(id_of[a], id_of[b]) for a, b in cycle])
        edges, _ = prune(i, j, np.full(4, 50.0), 10.0, gc, rank)
        kept = {tuple(sorted((rank[int(a)], rank[int(b)]))) for a, b in zip(edges["i"], edges["j"])}
        assert kept == {(0, 1), (0, 3), (1, 2)}
