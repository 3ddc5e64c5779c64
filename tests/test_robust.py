"""Tests of posegraph_lesson.optimize.robust and the solvers' ``kernel=`` option.

Oracles: finite differences of rho (the weight is its derivative), GTSAM's mEstimators (same scale
conventions) where installed, the lesson's loop assembly on a graph whose information is scaled by
the weights, and the least-squares optimum when no edge is an outlier.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import needs_data

from posegraph_lesson import datasets, peers, robust, se2, synthetic
from posegraph_lesson import linearize as L
from posegraph_lesson.core.graph import PoseGraph
from posegraph_lesson.optimize.solvers import gauss_newton, levenberg_marquardt
from posegraph_lesson.optimize.trust_region import dogleg

RNG = np.random.default_rng(2024)


def random_squared_errors(n: int = 400) -> np.ndarray:
    return 10.0 ** RNG.uniform(-3, 4, n)


@pytest.mark.parametrize("name", robust.KERNELS)
def test_weight_is_the_derivative_of_rho(name):
    for scale in (0.3, 1.0, 2.7955, 12.0):
        k = robust.make_kernel(name, scale)
        s = random_squared_errors()
        kink = scale**2 if name in ("huber",) else scale if name == "dcs" else None
        if kink is not None:
            s = s[np.abs(s - kink) > 1e-3 * kink]  # rho'' jumps at the kink: central differences straddle it
        h = 1e-6 * s
        fd = (k.rho(s + h) - k.rho(s - h)) / (2 * h)
        np.testing.assert_allclose(k.weight(s), fd, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("name", robust.KERNELS)
def test_kernel_properties(name):
    k = robust.make_kernel(name, 1.7)
    s = np.sort(np.concatenate([[0.0], random_squared_errors()]))
    rho, w = k.rho_and_weight(s)
    assert rho[0] == 0.0 and w[0] == 1.0  # quadratic near zero: rho(s) ~ s
    assert np.all(np.diff(rho) >= 0)  # a larger error never costs less
    assert np.all(np.diff(w) <= 1e-15)  # ... but weighs less
    assert np.all((w > 0) & (w <= 1))
    assert np.all(rho <= s * (1 + 1e-12))  # never more than least squares
    np.testing.assert_allclose(rho[s < 1e-3], s[s < 1e-3], rtol=2e-3)


def test_dcs_closed_form_and_bounded_cost():
    phi = 1.3
    s = random_squared_errors()
    k = robust.make_kernel("dcs", phi)
    scale = np.where(s <= phi, 1.0, 2 * phi / (phi + s))  # Agarwal et al.'s min(1, 2 Phi / (Phi + chi2))
    np.testing.assert_allclose(k.weight(s), scale**2, rtol=1e-14)
    np.testing.assert_allclose(robust.dcs_scale(s, phi), scale, rtol=1e-14)
    assert np.all(k.rho(s) < 3 * phi)  # a wrong closure costs at most 3 Phi, however far off
    big = k.rho(np.array([1e12]))[0]
    assert big == pytest.approx(3 * phi, rel=1e-9)


def test_huber_is_quadratic_inside_and_linear_in_the_distance_outside():
    k = robust.make_kernel("huber", 2.0)
    np.testing.assert_allclose(k.rho([1.0, 3.9]), [1.0, 3.9])
    r = np.array([3.0, 10.0])
    np.testing.assert_allclose(k.rho(r**2), 2 * 2.0 * r - 4.0)


@pytest.mark.skipif(not peers.have_gtsam(), reason="GTSAM not installed")
@pytest.mark.parametrize(("name", "gname"), [("huber", "Huber"), ("cauchy", "Cauchy"),
                                            ("geman_mcclure", "GemanMcClure"), ("dcs", "DCS")])
def test_weights_match_gtsam_mestimators(name, gname):
    gtsam = peers.gtsam_module()
    for scale in (0.5, 1.0, 3.0):
        est = getattr(gtsam.noiseModel.mEstimator, gname).Create(scale)
        s = random_squared_errors(50)
        ours = robust.make_kernel(name, scale)
        theirs = np.array([est.weight(float(np.sqrt(v))) for v in s])
        np.testing.assert_allclose(ours.weight(s), theirs, rtol=1e-12)
        # GTSAM's rho is half ours (its cost has the 1/2); its DCS loss, too, is the integral of its weight.
        loss = np.array([est.loss(float(np.sqrt(v))) for v in s])
        np.testing.assert_allclose(ours.rho(s), 2 * loss, rtol=1e-10)


def test_bad_kernel_options_are_refused():
    with pytest.raises(ValueError, match="unknown kernel"):
        robust.make_kernel("tukey")
    with pytest.raises(ValueError, match="positive"):
        robust.make_kernel("huber", -1.0)
    with pytest.raises(ValueError, match=">= 0"):
        robust.make_kernel("huber").weight([-1.0])
    g, _ = synthetic.lesson_arc(n=10)
    with pytest.raises(ValueError, match="boolean mask"):
        robust.robust_edge_mask(g, np.ones(3, bool))
    with pytest.raises(ValueError, match="unknown robust_edges"):
        robust.robust_edge_mask(g, "odometry")
    with pytest.raises(ValueError, match="without a kernel"):
        levenberg_marquardt(g, kernel_scale=2.0)
    with pytest.raises(ValueError, match="unknown kernel"):
        gauss_newton(g, kernel="l1")


def test_loop_closures_are_the_non_adjacent_edges():
    g, _ = synthetic.manhattan_world(200, seed=3)
    mask = robust.robust_edge_mask(g)
    np.testing.assert_array_equal(mask, np.abs(g.i - g.j) != 1)
    np.testing.assert_array_equal(mask, g.is_loop_closure)
    assert mask[: g.n_poses - 1].sum() == 0 and mask[g.n_poses - 1 :].all()
    assert robust.robust_edge_mask(g, "all").all()


def scaled_graph(g: PoseGraph, w: np.ndarray) -> PoseGraph:
    return PoseGraph(g.poses, g.i, g.j, g.z, g.info * w[:, None, None])


@pytest.mark.parametrize("name", robust.KERNELS)
def test_irls_assembly_is_the_loop_assembly_with_scaled_information(name):
    g, _ = synthetic.manhattan_world(150, seed=5, noise_xy=0.3, noise_theta=0.1)
    g, _ = synthetic.add_outliers(g, 5, seed=1)
    x = g.poses + RNG.normal(0, 0.2, g.poses.shape)
    rne = robust.robustify(L.NormalEquations(g, (0,)), name, 1.0, "all")
    H, grad, F = rne.assemble(x)
    s = L.edge_costs(g, x)
    k = robust.make_kernel(name, 1.0)
    w = k.weight(s)
    H0, g0, _ = L.normal_equations_loop(scaled_graph(g, w), x, fixed=(0,))
    np.testing.assert_allclose(H.toarray(), H0.toarray(), rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(grad, g0, rtol=1e-10, atol=1e-8)
    assert F == pytest.approx(float(k.rho(s).sum()), rel=1e-12)
    assert rne.cost(x) == pytest.approx(F, rel=1e-12)
    # The IRLS g is the gradient of the robust cost (half of it: F has no factor 1/2).
    direction = RNG.normal(size=H.shape[0])
    t = 1e-6
    up, down = (rne.cost(L.apply_increment(x, sign * t * direction, (0,))) for sign in (1, -1))
    fd = (up - down) / (2 * t)
    assert fd == pytest.approx(2 * float(grad @ direction), rel=1e-5)
    U, gu, Fu = rne.assemble_upper(x)
    np.testing.assert_allclose(np.triu(H.toarray()), U.toarray(), rtol=1e-12, atol=1e-9)
    assert Fu == pytest.approx(F, rel=1e-12)


def test_prior_gauge_keeps_the_prior_quadratic():
    g, _ = synthetic.manhattan_world(120, seed=2)
    g, _ = synthetic.add_outliers(g, 3, seed=0)
    r = levenberg_marquardt(g, gauge="prior", kernel="dcs")
    k = robust.make_kernel("dcs")
    s = L.edge_costs(g, r.poses)
    mask = g.is_loop_closure
    assert r.cost == pytest.approx(float(s[~mask].sum() + k.rho(s[mask]).sum()), rel=1e-10)


@pytest.mark.parametrize("solver", [gauss_newton, levenberg_marquardt, dogleg])
@pytest.mark.parametrize("name", robust.KERNELS)
def test_no_outliers_exact_data_every_kernel_finds_the_truth(solver, name):
    g, truth = synthetic.manhattan_world(200, seed=1, noise_xy=0.0, noise_theta=0.0)
    start = truth + RNG.normal(0, 0.02, truth.shape) * [1, 1, 0.2]
    start[0] = truth[0]  # the anchor
    r = solver(g, poses=start, kernel=name, robust_edges="all")
    d = r.poses - truth
    d[:, 2] = se2.wrap(d[:, 2])
    np.testing.assert_allclose(d, 0.0, atol=1e-7)
    np.testing.assert_allclose(r.weights, 1.0, atol=1e-10)


def test_no_outliers_kernel_optimum_approaches_least_squares_as_the_scale_grows():
    g, _ = synthetic.manhattan_world(300, seed=4)
    ls = levenberg_marquardt(g)
    s_max = float(L.edge_costs(g, ls.poses).max())
    # Huber with c^2 above every edge's chi2 is exactly least squares near the optimum.
    hub = levenberg_marquardt(g, kernel="huber", kernel_scale=1.01 * np.sqrt(s_max), robust_edges="all")
    np.testing.assert_allclose(hub.poses, ls.poses, atol=1e-6)  # the stopping tolerances, not the kernel
    assert hub.cost == pytest.approx(ls.cost, rel=1e-9)
    # The redescending kernels move the optimum by less as the scale grows.
    for name in ("cauchy", "geman_mcclure", "dcs"):
        moves = [np.abs(levenberg_marquardt(g, kernel=name, kernel_scale=c).poses - ls.poses).max()
                 for c in (1.0, 10.0, 100.0)]
        assert moves[0] > moves[1] > moves[2], (name, moves)
        assert moves[2] < 1e-4


@pytest.mark.parametrize("solver", [gauss_newton, levenberg_marquardt, dogleg])
def test_a_planted_outlier_is_turned_off(solver):
    g, truth = synthetic.manhattan_world(300, seed=7)
    ref = levenberg_marquardt(g)
    go, out = synthetic.add_outliers(g, 3, seed=11)
    ls = solver(go)
    # This world's information is the true noise's (chi2 ~ 3 per edge): Phi at the 95% quantile keeps the inliers.
    r = solver(go, kernel="dcs", kernel_scale=7.81)
    err_ls = np.abs(ls.poses[:, :2] - ref.poses[:, :2]).max()
    err = np.abs(r.poses[:, :2] - ref.poses[:, :2]).max()
    assert err_ls > 1.0 and err < 1e-3
    assert r.weights.shape == (go.n_edges,)
    assert np.all(r.weights[out] < 1e-2) and np.all(r.weights[~out] > 0.5)
    np.testing.assert_array_equal(r.weights[~go.is_loop_closure], 1.0)  # odometry stays quadratic
    assert ls.weights is None
    # The reported cost is the robust one.
    k = robust.make_kernel("dcs", 7.81)
    s = L.edge_costs(go, r.poses)
    lc = go.is_loop_closure
    assert r.cost == pytest.approx(float(s[~lc].sum() + k.rho(s[lc]).sum()), rel=1e-10)


def test_a_mask_chooses_the_robust_edges():
    g, _ = synthetic.manhattan_world(200, seed=9)
    go, out = synthetic.add_outliers(g, 2, seed=3)
    only_one = out.copy()
    only_one[np.flatnonzero(out)[0]] = False
    r = levenberg_marquardt(go, kernel="dcs", robust_edges=only_one)
    assert r.weights[np.flatnonzero(out)[0]] == 1.0  # left quadratic
    assert r.weights[np.flatnonzero(out)[1]] < 0.1


def rms_against(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a[:, :2] - b[:, :2]) ** 2, axis=1))))


@needs_data
@pytest.mark.parametrize("seed", [0, 1])
def test_m3500_ten_random_outliers_from_odometry(seed):
    g = datasets.load("m3500")
    ref = levenberg_marquardt(g, init="odometry")
    go, out = synthetic.add_outliers(g, 10, kind="random", seed=seed)
    ls = levenberg_marquardt(go, init="odometry")
    assert rms_against(ls.poses, ref.poses) > 1.0
    r = levenberg_marquardt(go, init="odometry", kernel="dcs")
    assert rms_against(r.poses, ref.poses) < 0.05
    assert r.weights[out].max() < 0.1 and r.weights[~out].min() > 0.5


@needs_data
@pytest.mark.slow
def test_city10000_hundred_random_outliers_from_odometry():
    g = datasets.load("city10000")
    ref = levenberg_marquardt(g, init="odometry")
    go, out = synthetic.add_outliers(g, 100, kind="random", seed=0)
    ls = levenberg_marquardt(go, init="odometry", max_iterations=100)
    assert rms_against(ls.poses, ref.poses) > 1.0
    r = levenberg_marquardt(go, init="odometry", kernel="dcs")
    assert rms_against(r.poses, ref.poses) < 0.05
    assert r.weights[out].max() < 0.1 and r.weights[~out].min() > 0.5


def test_rejection_scores():
    w = np.array([1.0, 0.05, 0.01, 0.9, 0.02])
    out = np.array([False, True, True, True, False])
    p, r = robust.rejection_scores(w, out)
    assert p == pytest.approx(2 / 3) and r == pytest.approx(2 / 3)
    assert robust.rejection_scores(np.ones(3), np.zeros(3, bool)) == (1.0, 1.0)
    assert robust.rejection_scores(np.ones(3), np.array([True, False, False])) == (0.0, 0.0)
    with pytest.raises(ValueError, match="shape"):
        robust.rejection_scores(np.ones(3), np.ones(2, bool))
