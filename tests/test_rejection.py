"""Tests of the pairwise consistency test (posegraph_lesson.analysis.consistency) and robust_solve.

Oracles: the cycle of two closures composed pose by pose and linearized by finite differences of every
measurement on it (independent of the prefix sums and adjoints); the chi-square law on a world whose
information is the true noise; brute force for the independent-set vote on small graphs; and, for
robust_solve, the least-squares optimum of the graph without its wrong closures; for the innovation
statistic, the rise of the optimal cost when the edge is added; for the sampled leverage correction, the
exact one.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import needs_data

import posegraph_lesson
from posegraph_lesson import datasets, se2, synthetic
from posegraph_lesson.analysis.consistency import ClosureSet, evidence, heaviest_consistent_set, noise_scale
from posegraph_lesson.analysis.diagnostics import standardized_chi2
from posegraph_lesson.analysis.rejection import block_noise, predicted_chi2, sampled_corrected_chi2
from posegraph_lesson.optimize.solvers import levenberg_marquardt


@pytest.fixture(scope="module")
def world():
    return synthetic.manhattan_world(400, seed=3)[0]


def _cycle(graph, z_odo, zp, zq, p, q):
    """Log(G_q^-1 G_p) with the odometry chain rebuilt from measurements z_odo (N-1, 3), pose by pose."""
    x = [np.zeros(3)]
    for z in z_odo:
        x.append(se2.compose(x[-1], z))
    g = [se2.compose(se2.compose(x[graph.i[e]], z), se2.inverse(x[graph.j[e]])) for e, z in ((p, zp), (q, zq))]
    return se2.log(se2.compose(se2.inverse(g[1]), g[0]))


def _oracle_pair_covariance(graph, p, q, h=1e-6):
    """J Sigma J^T of the cycle, J by finite differences of every measurement (right perturbations)."""
    odo = np.flatnonzero(graph.j == graph.i + 1)
    z_odo = graph.z[odo][np.argsort(graph.i[odo])]
    r0 = _cycle(graph, z_odo, graph.z[p], graph.z[q], p, q)
    cols, covs = [], []
    for k in range(len(z_odo)):
        for d in range(3):
            zz = z_odo.copy()
            zz[k] = se2.boxplus(zz[k], h * np.eye(3)[d])
            cols.append((_cycle(graph, zz, graph.z[p], graph.z[q], p, q) - r0) / h)
        covs.append(np.linalg.inv(graph.info[odo[k]]))
    for e, which in ((p, 0), (q, 1)):
        for d in range(3):
            z = se2.boxplus(graph.z[e], h * np.eye(3)[d])
            args = (z, graph.z[q]) if which == 0 else (graph.z[p], z)
            cols.append((_cycle(graph, z_odo, *args, p, q) - r0) / h)
        covs.append(np.linalg.inv(graph.info[e]))
    J = np.array(cols).T
    S = np.zeros((J.shape[1], J.shape[1]))
    for b, c in enumerate(covs):
        S[3 * b:3 * b + 3, 3 * b:3 * b + 3] = c
    return J @ S @ J.T


@pytest.mark.slow
def test_pair_covariance_matches_the_linearized_cycle():
    """Noise-free measurements (every cycle the identity), information of varied size per edge."""
    graph, truth = synthetic.manhattan_world(40, seed=5, loop_probability=0.8, noise_xy=0.0, noise_theta=0.0)
    rng = np.random.default_rng(0)
    graph.info = synthetic.random_information(rng, graph.n_edges)
    lc = np.flatnonzero(graph.is_loop_closure)
    cs = ClosureSet.from_graph(graph, lc)
    for a, b in rng.choice(len(lc), size=(4, 2), replace=False):
        ours = cs.pair_covariance(np.array([a]), np.array([b]))[0]
        oracle = _oracle_pair_covariance(graph, lc[a], lc[b])
        np.testing.assert_allclose(ours, oracle, rtol=1e-4, atol=1e-6 * np.abs(oracle).max())
    np.testing.assert_allclose(cs.pair_chi2(np.arange(len(lc) - 1), np.arange(1, len(lc))), 0.0, atol=1e-12)


def test_right_pairs_follow_the_chi_square_law(world):
    """The world's information is the true noise: pair statistics of right closures are chi2 with 3 dof."""
    lc = np.flatnonzero(world.is_loop_closure)
    cs = ClosureSet.from_graph(world, lc)
    rng = np.random.default_rng(1)
    p, q = rng.integers(0, len(lc), (2, 4000))
    chi2 = cs.pair_chi2(p[p != q], q[p != q])
    # Pairs share closures and odometry, so the sample is correlated: bounds for that, not for 4000 draws.
    assert 2.2 < np.mean(chi2) < 3.6
    assert 0.9 < np.mean(chi2 < 7.815) < 0.99
    assert 0.5 < noise_scale(cs.unary_chi2()) < 2.0  # calibrated information: scale near 1


def test_a_wrong_closure_conflicts_with_the_right_ones(world):
    g, out = synthetic.add_outliers(world, 1, kind="random", seed=2)
    lc = np.flatnonzero(g.is_loop_closure)
    cs = ClosureSet.from_graph(g, lc)
    p, q, _ = cs.conflicts(16.27)
    bad = np.flatnonzero(out[lc])[0]
    assert np.count_nonzero((p == bad) | (q == bad)) > 5


@pytest.mark.parametrize("seed", range(5))
def test_vote_is_conflict_free_maximal_and_near_the_heaviest(seed):
    rng = np.random.default_rng(seed)
    n = 9
    pairs = np.array([(a, b) for a, b in itertools.combinations(range(n), 2) if rng.random() < 0.3])
    p, q = (pairs[:, 0], pairs[:, 1]) if pairs.size else (np.zeros(0, int), np.zeros(0, int))
    w = rng.uniform(0.5, 2.0, n)
    keep = heaviest_consistent_set(n, p, q, w)
    assert not np.any(keep[p] & keep[q])  # no conflicting pair kept
    for v in np.flatnonzero(~keep):  # maximal: every dropped closure conflicts with a kept one
        assert np.any((p == v) & keep[q]) or np.any((q == v) & keep[p])
    best = max(sum(w[list(s)]) for r in range(n + 1) for s in itertools.combinations(range(n), r)
               if not any(a in s and b in s for a, b in zip(p, q, strict=True)))
    assert w[keep].sum() >= 0.7 * best


def test_evidence_is_largest_for_closures_that_agree_with_the_odometry():
    w = evidence(np.array([0.1, 3.0, 10.0, 30.0]), 1.0, 25.0)
    assert np.all(np.diff(w) < 0) and w[-1] == 0.0


def _rms(a, b):
    return float(np.sqrt(np.mean(np.sum((a[:, :2] - b[:, :2]) ** 2, axis=1))))


def _check_robust_solve(graph, reference, kind, count, group_size, seed):
    bad, out = synthetic.add_outliers(graph, count, kind=kind, seed=seed, group_size=group_size)
    res = posegraph_lesson.robust_solve(bad)
    assert res.rejected.shape == out.shape and res.weights.shape == out.shape
    assert np.all(res.rejected[out]), f"wrong closures kept: {np.flatnonzero(out & ~res.rejected)}"
    assert not np.any(res.rejected & ~bad.is_loop_closure)  # odometry is never rejected
    assert _rms(res.poses, reference) < 0.05


@pytest.mark.parametrize(("kind", "count", "group_size", "seed"), [
    ("random", 20, 10, 0), ("random", 60, 10, 1), ("consistent", 10, 10, 2), ("consistent", 30, 30, 3),
    ("consistent", 40, 20, 4), ("repeated", 20, 10, 5),
])
def test_robust_solve_on_a_calibrated_world(world, kind, count, group_size, seed):
    reference = levenberg_marquardt(world, init="odometry").poses
    _check_robust_solve(world, reference, kind, count, group_size, seed)


@needs_data
@pytest.mark.parametrize("name", ["ring", "intel"])
@pytest.mark.parametrize(("kind", "count", "group_size", "seed"), [
    ("random", 30, 10, 11), ("random", 100, 10, 12), ("consistent", 10, 10, 13), ("consistent", 20, 20, 14),
    ("consistent", 30, 30, 15), ("consistent", 30, 15, 16),
])
def test_robust_solve_on_small_real_maps(name, kind, count, group_size, seed):
    graph = datasets.load(name)
    reference = levenberg_marquardt(graph, init="odometry").poses
    _check_robust_solve(graph, reference, kind, count, group_size, seed)


@needs_data
@pytest.mark.parametrize("count", [300, 1000])
def test_robust_solve_when_wrong_closures_outnumber_the_right_ones(count):
    """Ring has 26 true closures: the vote must not be won by hundreds of mutually unrelated wrong ones."""
    graph = datasets.load("ring")
    reference = levenberg_marquardt(graph, init="odometry").poses
    _check_robust_solve(graph, reference, "random", count, 10, seed=31)


@needs_data
def test_robust_solve_leaves_out_what_the_clean_estimate_contradicts():
    """On intel, DCS over every closure kept some wrong ones at small weights that still bent the map by
    3 cm (seed 5); tested against the stage-2 estimate before the last solve, they get weight 0 and the
    result is the outlier-free optimum itself."""
    graph = datasets.load("intel")
    reference = levenberg_marquardt(graph, init="odometry").poses
    bad, out = synthetic.add_outliers(graph, 100, kind="random", seed=5)
    res = posegraph_lesson.robust_solve(bad)
    assert np.all(res.weights[out] == 0.0)
    assert _rms(res.poses, reference) < 1e-3


@needs_data
def test_robust_solve_tests_translation_and_rotation_on_one_noise_level():
    """Seed 4 draws a closure 585 -> 581 whose heading agrees with the odometry to 0.04 rad and whose
    translation is 1.8 m off. Intel's translation information is about ten times more conservative than
    its rotation information, so on one noise level its innovation statistic (2 Phi) is within what
    right closures reach (1.5 Phi); on each block's own level it is far above them."""
    graph = datasets.load("intel")
    reference = levenberg_marquardt(graph, init="odometry").poses
    bad, out = synthetic.add_outliers(graph, 100, kind="random", seed=4)
    wrong = np.flatnonzero(out & (bad.i == 585) & (bad.j == 581))
    assert wrong.size == 1
    res = posegraph_lesson.robust_solve(bad)
    assert np.all(res.weights[out] == 0.0)
    assert _rms(res.poses, reference) < 1e-3
    first = res.details["initial"]
    kept = res.details["consistency"]["kept_after_check"]
    s_t, s_r = block_noise(first, np.flatnonzero(bad.is_loop_closure[kept]))
    assert s_r > 5 * s_t


@pytest.mark.parametrize(("t", "r"), [(1.0, 1.0), (0.25, 0.25), (1.0, 0.1), (10.0, 1.0)])
def test_block_noise_finds_the_scale_of_each_block(world, t, r):
    """On a world whose information is the true noise the levels are 1; information multiplied by ``t``
    on translation and ``r`` on rotation shows levels near ``t`` and ``r`` (exactly ``c`` times the
    calibrated ones for one factor ``c``: the optimum does not move)."""
    scaled = world.copy()
    d = np.sqrt([t, t, r])
    scaled.info = world.info * d[:, None] * d[None, :]
    closures = np.flatnonzero(world.is_loop_closure)
    base = block_noise(levenberg_marquardt(world, init="odometry"), closures)
    levels = block_noise(levenberg_marquardt(scaled, init="odometry"), closures)
    assert base == pytest.approx((1.0, 1.0), abs=0.2)
    if t == r:
        assert levels == pytest.approx((t * base[0], r * base[1]), rel=1e-6)
    assert levels[0] / levels[1] == pytest.approx(t / r, rel=0.5)


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize(("kind", "count", "group_size"), [("random", 50, 10), ("consistent", 30, 30)])
def test_robust_solve_on_m3500(kind, count, group_size):
    graph = datasets.load("m3500")
    reference = levenberg_marquardt(graph, init="odometry").poses
    _check_robust_solve(graph, reference, kind, count, group_size, seed=21)


@needs_data
@pytest.mark.slow
def test_robust_solve_finds_a_wrong_closure_that_only_long_chains_contradict():
    """Seed 4 draws a closure 3487 -> 883 that no closure pair contradicts (every cycle through it is long)
    and that the joint optimum satisfies by bending the map (plain chi2 near 0): only its leverage gives it away."""
    graph = datasets.load("m3500")
    reference = levenberg_marquardt(graph, init="odometry").poses
    _check_robust_solve(graph, reference, "random", 100, 10, seed=4)


def test_predicted_chi2_is_the_rise_of_the_optimal_cost(world):
    """Adding one measurement to a least-squares problem raises its optimum by the innovation statistic."""
    full = levenberg_marquardt(world, init="odometry", max_iterations=200)
    closures = np.flatnonzero(world.is_loop_closure)
    for k in np.random.default_rng(0).choice(closures, 4, replace=False):
        without = levenberg_marquardt(world.without_edges([k]), poses=full.poses, max_iterations=200)
        pred = predicted_chi2(without, world, np.array([k]))[0]
        assert pred == pytest.approx(full.cost - without.cost, rel=0.02, abs=1e-6)


@pytest.mark.slow
def test_sampled_corrected_chi2_converges_to_the_exact_one(world):
    res = levenberg_marquardt(world, init="odometry")
    closures = np.flatnonzero(world.is_loop_closure)
    exact = standardized_chi2(res, closures)
    errors = [np.abs(sampled_corrected_chi2(res, closures, samples=s, seed=1) / exact - 1) for s in (250, 4000)]
    assert np.median(errors[1]) < 0.05 and errors[1].max() < 0.3
    assert np.median(errors[1]) < 0.5 * np.median(errors[0])  # error ~ 1/sqrt(samples)


def test_robust_solve_without_outliers_is_least_squares(world):
    res = posegraph_lesson.robust_solve(world)
    reference = levenberg_marquardt(world, init="odometry").poses
    assert _rms(res.poses, reference) < 1e-3
    assert res.rejected.sum() <= 2  # a right closure judged wrong by chance is rare


def test_robust_solve_needs_the_odometry_chain():
    arc, _ = synthetic.lesson_arc(n=30)
    with pytest.raises(ValueError, match="no odometry edge between poses 3 and 4"):
        posegraph_lesson.robust_solve(arc.without_edges([3]))
