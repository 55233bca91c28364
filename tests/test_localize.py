"""BPL filter: transition model, likelihood, fusion schedules, tracking, kidnap, shortlist."""

from __future__ import annotations

import dataclasses
import math

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp

from pipeline.config import LocalizeConfig
from pipeline.errors import UserError
from pipeline.replay.bpl import BPLFilter, normalized_entropy, piecewise_w_p
from pipeline.replay.likelihood import adaptive_lambda, distances_to, match_scales
from pipeline.replay.sources.sim import make_world
from pipeline.replay.transition import TransitionModel


def _random_graph(seed: int, n: int = 25, p: float = 0.12) -> nx.Graph:
    g = nx.gnp_random_graph(n, p, seed=seed)
    g.add_edge(0, n - 1)
    return g


@pytest.mark.parametrize("hops", [0, 1, 2, 3, 4])
def test_transition_rows_sum_to_one_and_respect_k_hop_reachability(hops: int) -> None:
    g = _random_graph(hops)
    n = g.number_of_nodes()
    e = np.array(g.edges())
    tm = TransitionModel.from_edges(n, e[:, 0], e[:, 1], hops=hops)
    t = tm.matrix
    assert sp.issparse(t)
    np.testing.assert_allclose(np.asarray(t.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    dist = dict(nx.all_pairs_shortest_path_length(g))
    for a in range(n):
        for b in range(n):
            reachable = dist[a].get(b, math.inf) <= hops
            assert (t[a, b] > 0) == reachable, (a, b, hops)


def test_transition_values_match_hand_computed_chain() -> None:
    # path 0-1-2, K=1: C = I + A -> rows [1,1,0], [1,1,1], [0,1,1]
    tm = TransitionModel.from_edges(3, np.array([0, 1]), np.array([1, 2]), hops=1)
    expected = np.array([[0.5, 0.5, 0], [1 / 3, 1 / 3, 1 / 3], [0, 0.5, 0.5]])
    np.testing.assert_allclose(tm.matrix.toarray(), expected)
    # K=2: A^2 = [[1,0,1],[0,2,0],[1,0,1]] -> C = [[2,1,1],[1,3,1],[1,1,2]]
    tm2 = TransitionModel.from_edges(3, np.array([0, 1]), np.array([1, 2]), hops=2)
    c = np.array([[2, 1, 1], [1, 3, 1], [1, 1, 2]], float)
    np.testing.assert_allclose(tm2.matrix.toarray(), c / c.sum(1, keepdims=True))


def test_factored_prediction_equals_matrix_prediction() -> None:
    g = _random_graph(7, n=60, p=0.05)
    e = np.array(g.edges())
    tm = TransitionModel.from_edges(60, e[:, 0], e[:, 1], hops=3)
    b = np.random.default_rng(0).random(60)
    b /= b.sum()
    np.testing.assert_allclose(tm.predict(b, "matrix"), tm.predict(b, "factored"), atol=1e-14)
    np.testing.assert_allclose(tm.predict(b).sum(), 1.0)


def test_transition_cache_roundtrip(tmp_path) -> None:
    e = np.array([[0, 1], [1, 2], [2, 3]])
    a = TransitionModel.cached(tmp_path, "abc", 4, e[:, 0], e[:, 1], hops=2)
    files = list(tmp_path.glob("transition-K2-abc.npz"))
    assert len(files) == 1
    b = TransitionModel.cached(tmp_path, "abc", 4, e[:, 0], e[:, 1], hops=2)
    assert (a.matrix != b.matrix).nnz == 0


def test_piecewise_schedule_values() -> None:
    assert piecewise_w_p(0.0) == 0.6
    assert piecewise_w_p(0.29) == 0.6
    assert piecewise_w_p(0.3) == pytest.approx(0.6)
    assert piecewise_w_p(0.5) == pytest.approx(0.45)
    assert piecewise_w_p(0.7) == pytest.approx(0.3)
    assert piecewise_w_p(0.95) == 0.3


def test_adaptive_lambda_and_guard() -> None:
    d = np.linspace(0.0, 2.0, 401)  # q2.5 = 0.05, q97.5 = 1.95
    assert adaptive_lambda(d, 5.0, 10.0) == pytest.approx(math.log(5.0) / 1.9)
    assert adaptive_lambda(np.full(10, 0.7), 5.0, 10.0) == 10.0  # zero spread -> fallback
    assert adaptive_lambda(np.array([0.3]), 5.0, 7.0) == 7.0


def test_distances_l2_and_l2sq() -> None:
    z = np.eye(3, dtype=np.float32)
    q = np.array([1, 0, 0], np.float32)
    np.testing.assert_allclose(distances_to(q, z, kind="l2sq"), [0, 2, 2], atol=1e-6)
    np.testing.assert_allclose(distances_to(q, z, kind="l2"), [0, math.sqrt(2), math.sqrt(2)], atol=1e-6)


def test_distances_of_a_query_pyramid_are_scale_matched_then_the_minimum() -> None:
    rng = np.random.default_rng(4)
    z = rng.normal(size=(200, 8)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    rows = rng.normal(size=(3, 8)).astype(np.float32)
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    single = np.stack([distances_to(r, z) for r in rows])
    lo, med, hi = np.percentile(single, [2.5, 50, 97.5], axis=1)
    gain = (hi[0] - lo[0]) / (hi - lo)
    matched = (single - med[:, None]) * gain[:, None] + med[0]
    np.testing.assert_allclose(distances_to(rows, z), matched.min(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(distances_to(rows[:1], z), single[0], rtol=1e-6)
    # a row whose distances are an affine map of row 0's (a shorter copy of it) matches row 0 exactly
    np.testing.assert_allclose(distances_to(np.stack([rows[0], 0.5 * rows[0]]), z), single[0], atol=1e-5)
    # a match computed elsewhere (a vertex sample) is applied as given
    g, o = match_scales(np.stack([distances_to(r, z[:100]) for r in rows]))
    np.testing.assert_allclose(
        distances_to(rows, z[100:], scale_match=(g, o)), (single[:, 100:] * g[:, None] + o[:, None]).min(0), atol=1e-5
    )


def test_filter_with_a_query_pyramid() -> None:
    """One row is the plain filter, and so is a pyramid whose second row is a shorter copy of
    the first; a second row that is the true vertex's descriptor rescues a frame whose first
    row points elsewhere."""
    world = make_world("loop", size=20, steps=40, query_noise=2.0, seed=8)
    tm = TransitionModel.from_edges(20, world.map_edges[:, 0], world.map_edges[:, 1], 3)
    for cfg in (LocalizeConfig(), LocalizeConfig(shortlist=6)):
        plain, one, copy = (BPLFilter(tm, world.descriptors, cfg) for _ in range(3))
        for q in world.queries:
            a = plain.update(q)
            np.testing.assert_allclose(one.update(q[None, :]).belief, a.belief, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(copy.update(np.stack([q, 0.5 * q])).belief, a.belief, rtol=1e-4, atol=1e-9)
        rng = np.random.default_rng(1)
        wrong = world.descriptors[5] + 0.3 * rng.normal(size=world.descriptors.shape[1]).astype(np.float32)
        wrong /= np.linalg.norm(wrong)
        assert BPLFilter(tm, world.descriptors, cfg).update(wrong).estimate != 12
        assert BPLFilter(tm, world.descriptors, cfg).update(np.stack([wrong, world.descriptors[12]])).estimate == 12
    with pytest.raises(ValueError):
        BPLFilter(tm, world.descriptors, LocalizeConfig()).update(np.ones((2, 3), np.float32))


def _three_vertex_filter(
    fusion: str, lambda_mode: str = "fixed", jump: float = 0.0
) -> tuple[BPLFilter, np.ndarray, np.ndarray]:
    # K = 0 (T = I): the prediction equals the prior (jump = 0, the paper's filter), so
    # posteriors are easy to compute by hand
    tm = TransitionModel.from_edges(3, np.array([0]), np.array([1]), hops=0)
    z = np.eye(3, dtype=np.float32)
    cfg = LocalizeConfig(hops=0, fusion=fusion, lambda_mode=lambda_mode, lambda_fixed=2.0, fixed_w_p=0.25, jump=jump)
    f = BPLFilter(tm, z, cfg)
    prior = np.array([0.5, 0.3, 0.2])
    f.reset(prior)
    q = np.array([0.8, 0.6, 0.0], np.float32)
    d = ((z - q) ** 2).sum(1).astype(np.float64)
    return f, prior, d


def _fuse(prior: np.ndarray, loglik: np.ndarray, w_p: float) -> np.ndarray:
    post = prior**w_p * np.exp(loglik) ** (1 - w_p)
    return post / post.sum()


@pytest.mark.parametrize("fusion", ["entropy", "piecewise", "fixed"])
def test_fusion_schedules_against_hand_computation(fusion: str) -> None:
    f, prior, d = _three_vertex_filter(fusion)
    h = -(prior * np.log(prior)).sum() / math.log(3)  # prior == prediction with K = 0
    w_p = {"entropy": 1 - h, "piecewise": 0.6 - 0.75 * (h - 0.3) if h <= 0.7 else 0.3, "fixed": 0.25}[fusion]
    r = f.update(np.array([0.8, 0.6, 0.0], np.float32))
    assert r.w_p == pytest.approx(w_p)
    assert r.entropy == pytest.approx(h)
    np.testing.assert_allclose(r.belief, _fuse(prior, -2.0 * d, w_p), rtol=1e-6)
    assert r.estimate == int(np.argmax(r.belief))
    assert r.top5[0] == r.estimate


@pytest.mark.parametrize("spread", ["likelihood", "uniform"])
def test_jump_share_against_hand_computation(spread: str) -> None:
    # the prediction is (1 - eps) b T + eps s, s = L / sum(L) (likelihood) or 1 / N (uniform);
    # with K = 0, b T = b
    f, prior, d = _three_vertex_filter("fixed", jump=0.3)
    f.cfg = dataclasses.replace(f.cfg, jump_spread=spread)
    lik = np.exp(-2.0 * d)
    pred = 0.7 * prior + 0.3 * (lik / lik.sum() if spread == "likelihood" else 1 / 3)
    r = f.update(np.array([0.8, 0.6, 0.0], np.float32))
    np.testing.assert_allclose(r.belief, _fuse(pred, -2.0 * d, 0.25), rtol=1e-6)
    with pytest.raises(UserError, match=r"localize\.jump"):
        _three_vertex_filter("fixed", jump=1.0)
    with pytest.raises(UserError, match=r"localize\.jump_spread"):
        BPLFilter(f.transition, np.eye(3, dtype=np.float32), LocalizeConfig(jump_spread="even"))


def test_jump_share_reaches_an_unconnected_vertex() -> None:
    # two components {0-1-2} and {3-4}: the belief sits on vertex 0 and the queries show vertex 4.
    # Without the jump share vertex 4 has prediction 0 (log-posterior -inf) and is never the
    # estimate; with it the filter moves there within two frames.
    tm = TransitionModel.from_edges(5, np.array([0, 1, 3]), np.array([1, 2, 4]), hops=1)
    z = np.eye(5, dtype=np.float32)
    start = np.array([0.96, 0.02, 0.02, 0.0, 0.0])  # no mass on the second component (as after many frames)
    estimates = {}
    for jump in (0.0, 0.05):
        f = BPLFilter(tm, z, LocalizeConfig(hops=1, jump=jump))
        f.reset(start)
        estimates[jump] = [f.update(z[4]).estimate for _ in range(3)]
    assert 4 not in estimates[0.0]
    assert estimates[0.05][1:] == [4, 4]


def test_likelihood_spread_jump_follows_a_weak_observation_sooner() -> None:
    # the same two components, but the frames prefer vertex 4 only mildly (squared distance 0.2 to
    # every other vertex): the uniform share gives vertex 4 eps / N, the likelihood-spread share
    # most of eps, so only the latter moves the estimate there at the first frame
    tm = TransitionModel.from_edges(5, np.array([0, 1, 3]), np.array([1, 2, 4]), hops=1)
    z = np.eye(5, dtype=np.float32) * math.sqrt(0.1)
    start = np.array([0.96, 0.02, 0.02, 0.0, 0.0])
    first, mass = {}, {}
    for spread in ("uniform", "likelihood"):
        f = BPLFilter(tm, z, LocalizeConfig(hops=1, jump=0.05, jump_spread=spread))
        f.reset(start)
        steps = [f.update(z[4]) for _ in range(3)]
        first[spread] = [r.estimate for r in steps]
        mass[spread] = [float(r.belief[4]) for r in steps]
    assert first["uniform"][0] != 4 and first["uniform"][1:] == [4, 4]
    assert first["likelihood"] == [4, 4, 4]
    assert all(b > a for a, b in zip(mass["uniform"], mass["likelihood"]))


def test_entropy_fusion_uses_prior_and_piecewise_uses_prediction() -> None:
    # on a chain with K = 1 the prediction is flatter than the prior: the two schedules differ
    tm = TransitionModel.from_edges(4, np.array([0, 1, 2]), np.array([1, 2, 3]), hops=1)
    z = np.eye(4, dtype=np.float32)
    prior = np.array([0.85, 0.05, 0.05, 0.05])
    jump = LocalizeConfig().jump
    q = z[0]
    pred = (1 - jump) * tm.predict(prior) + jump / 4  # the default spread: uniform
    for fusion, expected_eta in (("entropy", normalized_entropy(prior)), ("piecewise", normalized_entropy(pred))):
        f = BPLFilter(tm, z, LocalizeConfig(hops=1, fusion=fusion, lambda_mode="fixed"))
        f.reset(prior)
        assert f.update(q).entropy == pytest.approx(expected_eta)


def test_adaptive_lambda_in_filter_matches_formula() -> None:
    f, prior, d = _three_vertex_filter("fixed", lambda_mode="adaptive")
    lo, hi = np.quantile(d, [0.025, 0.975])
    lam = math.log(5.0) / (hi - lo)
    r = f.update(np.array([0.8, 0.6, 0.0], np.float32))
    np.testing.assert_allclose(r.belief, _fuse(prior, -lam * d, 0.25), rtol=1e-6)


def test_zero_prior_entries_stay_zero_without_nan() -> None:
    # the paper's filter (jump = 0): two components, all mass on component {0, 1}: vertex 2 is
    # unreachable (log prior -inf)
    tm = TransitionModel.from_edges(3, np.array([0]), np.array([1]), hops=1)
    z = np.eye(3, dtype=np.float32)
    f = BPLFilter(tm, z, LocalizeConfig(hops=1, fusion="piecewise", lambda_mode="fixed", jump=0.0))
    f.reset(np.array([0.5, 0.5, 0.0]))
    r = f.update(z[2])
    assert np.isfinite(r.belief).all()
    assert r.belief[2] == 0.0 and r.belief.sum() == pytest.approx(1.0)
    # w_p = 0 (observation only): the zero prior no longer matters and nothing is nan
    f0 = BPLFilter(tm, z, LocalizeConfig(hops=1, fusion="fixed", fixed_w_p=0.0, lambda_mode="fixed"))
    f0.reset(np.array([0.5, 0.5, 0.0]))
    assert f0.update(z[2]).estimate == 2


def _track(world, cfg: LocalizeConfig) -> np.ndarray:
    return _track_beliefs(world, cfg)[0]


def _track_beliefs(world, cfg: LocalizeConfig) -> tuple[np.ndarray, np.ndarray]:
    """GT node of the MAP vertex [F] and the posteriors [F x N] of a replay."""
    tm = TransitionModel.from_edges(world.descriptors.shape[0], world.map_edges[:, 0], world.map_edges[:, 1], cfg.hops)
    f = BPLFilter(tm, world.descriptors, cfg)
    steps = [f.update(q) for q in world.queries]
    return np.array([world.vertex_node[r.estimate] for r in steps]), np.array([r.belief for r in steps])


def test_filter_tracks_a_walk_and_recovers_after_a_kidnap() -> None:
    world = make_world("loop", size=40, steps=140, query_noise=2.2, seed=3, kidnap_at=70, alias_share=0.3)
    vpr = world.vertex_node[np.argmin(((world.queries[:, None] - world.descriptors[None]) ** 2).sum(-1), 1)]
    for cfg in (LocalizeConfig(lambda_mode="adaptive"), LocalizeConfig(lambda_mode="fixed")):
        est = _track(world, cfg)
        acc = (est == world.walk).mean()
        assert acc > 0.8, acc
        assert acc > (vpr == world.walk).mean() + 0.05
        after = np.flatnonzero(est[70:] == world.walk[70:])
        assert after.size and after[0] <= 5  # correct again within a few frames of the jump
        assert (est[90:] == world.walk[90:]).mean() > 0.8


@pytest.mark.parametrize("lambda_mode", ["adaptive", "fixed"])
def test_shortlist_map_sequence_equals_exact_filter_on_small_maps(lambda_mode: str) -> None:
    world = make_world("grid", size=7, steps=100, query_noise=2.0, seed=5, shortcuts=4)
    n = world.descriptors.shape[0]
    cfg = LocalizeConfig(lambda_mode=lambda_mode)
    exact, b_exact = _track_beliefs(world, cfg)
    approx, b_approx = _track_beliefs(world, dataclasses.replace(cfg, shortlist=n // 2))
    assert np.abs(b_exact - b_approx).max() < 0.01
    # the same MAP node on every frame but exact ties (top two of the exact posterior within 1 %)
    top2 = np.sort(b_exact, axis=1)[:, -2:]
    decided = top2[:, 1] - top2[:, 0] > 0.01 * top2[:, 1]
    assert decided.mean() > 0.95
    np.testing.assert_array_equal(exact[decided], approx[decided])
    floor = _track(world, dataclasses.replace(cfg, shortlist=n // 2, shortlist_fill="floor"))
    assert (floor == world.walk).mean() > 0.7  # the brief's floor variant still tracks


def test_shortlist_not_smaller_than_map_is_exact() -> None:
    world = make_world("loop", size=20, steps=30, seed=1)
    cfg = LocalizeConfig()
    np.testing.assert_array_equal(_track(world, cfg), _track(world, dataclasses.replace(cfg, shortlist=500)))


def test_bad_configs_and_inputs() -> None:
    tm = TransitionModel.from_edges(2, np.array([0]), np.array([1]))
    z = np.eye(2, dtype=np.float32)
    with pytest.raises(UserError, match="fusion"):
        BPLFilter(tm, z, LocalizeConfig(fusion="average"))
    with pytest.raises(UserError, match="lambda_mode"):
        BPLFilter(tm, z, LocalizeConfig(lambda_mode="auto"))
    with pytest.raises(UserError, match="distance"):
        BPLFilter(tm, z, LocalizeConfig(distance="cosine"))
    with pytest.raises(ValueError):
        BPLFilter(tm, np.eye(3, dtype=np.float32), LocalizeConfig())
    f = BPLFilter(tm, z, LocalizeConfig())
    with pytest.raises(ValueError):
        f.update(np.ones(5, np.float32))
    with pytest.raises(ValueError):
        TransitionModel.from_edges(2, np.array([0]), np.array([2]))


@pytest.mark.parametrize("lambda_mode", ["adaptive", "fixed"])
def test_sparse_belief_mode_tracks_like_the_exact_filter(lambda_mode: str) -> None:
    world = make_world("grid", size=10, steps=150, query_noise=2.0, seed=5, shortcuts=4, kidnap_at=75)
    n = world.descriptors.shape[0]
    cfg = LocalizeConfig(lambda_mode=lambda_mode)
    exact = _track(world, cfg)
    sparse = _track(world, dataclasses.replace(cfg, shortlist=n // 4, belief_support=n // 8))
    assert (sparse == exact).mean() > 0.9
    assert (sparse == world.walk).mean() >= (exact == world.walk).mean() - 0.05


def test_sparse_belief_state_is_a_distribution() -> None:
    world = make_world("loop", size=50, steps=20, seed=2)
    tm = TransitionModel.from_edges(50, world.map_edges[:, 0], world.map_edges[:, 1], 3)
    f = BPLFilter(tm, world.descriptors, LocalizeConfig(shortlist=10, belief_support=8))
    assert f.sparse
    for q in world.queries:
        r = f.update(q)
        assert r.belief.sum() == pytest.approx(1.0)
        assert r.belief[r.estimate] == pytest.approx(r.map_prob)
        assert 0.0 <= r.entropy <= 1.0
