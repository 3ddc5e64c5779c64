"""Tests of the updates on the manifold: se2.exp / log / boxplus and the local-perturbation Jacobians.

Oracles: the SymPy derivation from ``e(x_i ⊞ d_i, x_j ⊞ d_j)`` (:func:`symbolic.local_jacobians_expr`),
central finite differences through :func:`se2.boxplus`, the existing log-map helpers of
:mod:`posegraph_lesson.teach.symbolic`, and the lesson's per-edge loop assembly.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_linearize import priors_for, random_graph, rel_err

from posegraph_lesson import linalg, se2, symbolic
from posegraph_lesson import linearize as L


def random_edges(seed: int, m: int = 200, seam: bool = False):
    rng = np.random.default_rng(seed)
    xi = np.c_[rng.uniform(-20, 20, (m, 2)), rng.uniform(-np.pi, np.pi, m)]
    xj = np.c_[rng.uniform(-20, 20, (m, 2)), rng.uniform(-np.pi, np.pi, m)]
    z = np.c_[rng.uniform(-3, 3, (m, 2)), rng.uniform(-np.pi, np.pi, m)]
    if seam:  # headings just either side of +-pi, and an error heading near the seam
        xi[:, 2] = np.pi - rng.uniform(0, 1e-3, m) * rng.choice([-1, 1], m)
        xj[:, 2] = se2.wrap(xi[:, 2] + z[:, 2] + np.pi - 1e-2)
    return xi, xj, z


def fd_local(fun, xi, xj, z, h=1e-6):
    """Central differences of ``fun`` along the local perturbations of each end, (M, 3, 3) twice."""
    out = []
    for which in (0, 1):
        cols = []
        for k in range(3):
            d = np.zeros_like(xi)
            d[:, k] = h
            if which == 0:
                diff = fun(se2.boxplus(xi, d), xj, z) - fun(se2.boxplus(xi, -d), xj, z)
            else:
                diff = fun(xi, se2.boxplus(xj, d), z) - fun(xi, se2.boxplus(xj, -d), z)
            diff[:, 2] = se2.wrap(diff[:, 2])
            cols.append(diff / (2 * h))
        out.append(np.stack(cols, axis=-1))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exp_log_are_inverse(seed):
    rng = np.random.default_rng(seed)
    v = np.c_[rng.normal(0, 5, (500, 2)), rng.uniform(-3.1, 3.1, 500)]
    np.testing.assert_allclose(se2.log(se2.exp(v)), v, atol=1e-12)
    x = np.c_[rng.normal(0, 5, (500, 2)), rng.uniform(-np.pi, np.pi, 500)]
    np.testing.assert_allclose(se2.exp(se2.log(x)), x, atol=1e-12)
    # the series branch and the closed form meet smoothly
    small = np.c_[rng.normal(0, 1, (500, 2)), rng.uniform(-2e-3, 2e-3, 500)]
    np.testing.assert_allclose(se2.log(se2.exp(small)), small, atol=1e-15, rtol=1e-14)


def test_exp_matches_the_matrix_exponential():
    from scipy.linalg import expm

    rng = np.random.default_rng(3)
    for v in np.c_[rng.normal(0, 2, (20, 2)), rng.uniform(-3, 3, 20)]:
        xi_hat = np.array([[0.0, -v[2], v[0]], [v[2], 0.0, v[1]], [0.0, 0.0, 0.0]])
        np.testing.assert_allclose(se2.to_matrix(se2.exp(v)), expm(xi_hat), atol=1e-12)


def test_boxplus_boxminus():
    rng = np.random.default_rng(4)
    x = np.c_[rng.normal(0, 5, (300, 2)), rng.uniform(-np.pi, np.pi, 300)]
    d = np.c_[rng.normal(0, 1, (300, 2)), rng.uniform(-3, 3, 300)]
    y = se2.boxplus(x, d)
    np.testing.assert_allclose(se2.boxminus(y, x), d, atol=1e-11)
    np.testing.assert_allclose(se2.boxplus(x, np.zeros(3)), x, atol=1e-15)
    # a pure local x-step moves the pose along its own heading
    step = se2.boxplus(x, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(step[:, :2] - x[:, :2], np.c_[np.cos(x[:, 2]), np.sin(x[:, 2])], atol=1e-14)


@pytest.mark.slow
@pytest.mark.parametrize("seam", [False, True])
def test_local_jacobians_match_sympy_and_finite_differences(seam):
    xi, xj, z = random_edges(5, seam=seam)
    A, B = se2.between_jacobians_local(xi, xj, z)
    SA, SB = symbolic.lambdify_local_jacobians()(xi, xj, z)
    np.testing.assert_allclose(A, SA, atol=1e-12)
    np.testing.assert_allclose(B, SB, atol=1e-12)
    FA, FB = fd_local(se2.between_error, xi, xj, z)
    np.testing.assert_allclose(A, FA, atol=1e-7)
    np.testing.assert_allclose(B, FB, atol=1e-7)
    # chain rule: global Jacobians times d(x ⊞ d)/dd
    GA, GB = se2.between_jacobians(xi, xj, z)
    np.testing.assert_allclose(A, GA @ se2.retract_jacobian(xi[:, 2]), atol=1e-12)
    np.testing.assert_allclose(B, GB @ se2.retract_jacobian(xj[:, 2]), atol=1e-12)


def test_local_jacobians_differ_from_global():
    xi, xj, z = random_edges(6, m=50)
    A, _ = se2.between_jacobians_local(xi, xj, z)
    GA, _ = se2.between_jacobians(xi, xj, z)
    assert np.abs(A - GA).max() > 0.1  # the test above can tell the two apart


def test_logmap_error_model_local_jacobians_match_finite_differences():
    xi, xj, z = random_edges(7, m=100)
    fun, jac = L.error_model("logmap", "manifold")
    A, B = jac(xi, xj, z)
    FA, FB = fd_local(fun, xi, xj, z)
    np.testing.assert_allclose(A, FA, atol=2e-6)
    np.testing.assert_allclose(B, FB, atol=2e-6)


def test_error_model_rejects_unknown_update():
    with pytest.raises(ValueError, match="unknown update"):
        L.error_model("lesson", "multiplicative")
    with pytest.raises(ValueError, match="unknown update"):
        L.apply_increment(np.zeros((2, 3)), np.zeros(3), (0,), update="left")


@pytest.mark.parametrize("error", ["lesson", "logmap"])
def test_manifold_assembly_matches_the_loop(error):
    graph = random_graph(8)
    priors = priors_for(graph)
    for fixed, pri in (((0,), ()), ((), priors), ((3, 5), priors[:1])):
        H1, g1, F1 = L.normal_equations_loop(graph, fixed=fixed, priors=pri, error=error, update="manifold")
        ne = L.NormalEquations(graph, fixed, pri, error, update="manifold")
        H2, g2, F2 = ne.assemble(graph.poses)
        assert rel_err(H1, H2) <= 1e-10 and rel_err(g1, g2) <= 1e-10 and abs(F1 - F2) <= 1e-10 * F1
        U, _, _ = ne.assemble_upper(graph.poses)
        assert rel_err(linalg.symmetric_from_upper(U), H2) <= 1e-10


def test_manifold_gradient_is_the_derivative_along_local_steps():
    """2 g = dF/dd along x ⊞ d (the lesson's F has no factor 1/2), priors included."""
    graph = random_graph(9)
    priors = priors_for(graph)
    ne = L.NormalEquations(graph, (4,), priors, update="manifold")
    _, g, _ = ne.assemble(graph.poses)
    rng = np.random.default_rng(9)
    for _ in range(3):
        d = rng.normal(size=ne.n)
        h = 1e-6
        Fp = ne.cost(L.apply_increment(graph.poses, h * d, (4,), update="manifold"))
        Fm = ne.cost(L.apply_increment(graph.poses, -h * d, (4,), update="manifold"))
        assert abs((Fp - Fm) / (2 * h) - 2 * g @ d) <= 1e-6 * max(1.0, abs(2 * g @ d))


def test_manifold_and_additive_hessians_are_congruent():
    """H_local = M^T H_global M with M = blockdiag of retract_jacobian: same eigen-structure up to rotation."""
    graph = random_graph(10)
    Hg, gg, _ = L.normal_equations(graph, fixed=(0,))
    Hl, gl, _ = L.normal_equations(graph, fixed=(0,), update="manifold")
    from scipy.linalg import block_diag

    M = block_diag(*se2.retract_jacobian(graph.poses[1:, 2]))
    np.testing.assert_allclose(Hl.toarray(), M.T @ Hg.toarray() @ M, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(gl, M.T @ gg, rtol=1e-10, atol=1e-9)


# --------------------------------------------------------------------------------------------------
# The solvers with update="manifold"
# --------------------------------------------------------------------------------------------------

from conftest import needs_data  # noqa: E402

from posegraph_lesson import datasets, solvers, synthetic, trust_region  # noqa: E402
from posegraph_lesson.core.datasets import OPTIMA  # noqa: E402

TIGHT = {"rate_tol": 1e-14, "cost_tol": 1e-15, "step_tol": 1e-10}


def _methods():
    return [solvers.gauss_newton, solvers.levenberg_marquardt, trust_region.dogleg]


@pytest.mark.parametrize("gauge", ["anchor", "prior"])
def test_manifold_update_reaches_the_additive_optimum_on_the_lesson_arc(gauge):
    graph, _ = synthetic.lesson_arc(n=40, noise_xy=0.05, noise_theta=0.03, seed=3)
    for method in _methods():
        a = method(graph, gauge=gauge, **TIGHT)
        m = method(graph, gauge=gauge, update="manifold", **TIGHT)
        assert a.converged and m.converged
        assert abs(a.cost - m.cost) <= 1e-12 * a.cost
        np.testing.assert_allclose(m.poses, a.poses, atol=1e-7)


def test_manifold_and_additive_gauss_newton_steps_differ_at_second_order():
    """Same linear system up to coordinates, different retraction: the first steps differ by O(|dx|^2)."""
    graph, _ = synthetic.lesson_arc(n=20, noise_xy=0.0, noise_theta=0.0)  # exact: the optimum is the truth
    gaps = []
    for scale in (0.02, 0.04, 0.08):
        rng = np.random.default_rng(0)
        x0 = graph.poses + scale * rng.normal(size=graph.poses.shape) * np.array([0.1, 0.1, 1.0])
        a = solvers.gauss_newton(graph, poses=x0, max_iterations=1)
        m = solvers.gauss_newton(graph, poses=x0, update="manifold", max_iterations=1)
        gaps.append(float(np.abs(a.poses - m.poses).max()))
    assert gaps[0] > 0
    assert 3.0 < gaps[1] / gaps[0] < 5.0 and 3.0 < gaps[2] / gaps[1] < 5.0  # quadratic: x2 scale -> x4 gap


@needs_data
@pytest.mark.parametrize("name", sorted(OPTIMA))
def test_manifold_update_reaches_the_same_optimum_on_real_maps(name):
    graph = datasets.load(name)
    for method in _methods():
        extra = {"max_iterations": 5000} if method is not solvers.gauss_newton else {}
        a = method(graph, **TIGHT, **extra)
        m = method(graph, update="manifold", **TIGHT, **extra)
        assert a.converged and m.converged, (method.__name__, a.stop_reason, m.stop_reason)
        assert abs(a.cost - m.cost) <= 1e-9 * a.cost, (method.__name__, a.cost, m.cost)
        assert abs(a.cost - OPTIMA[name]) <= 1e-6 * OPTIMA[name]


@needs_data
def test_manifold_update_on_m3500a_from_a_good_initial_guess():
    """m3500a's odometry guess is too poor for either update (different stationary points); from the
    orientation-first guess both reach the same optimum."""
    graph = datasets.load("m3500a")
    for method in _methods():
        a = method(graph, init="orientation_first", **TIGHT)
        m = method(graph, init="orientation_first", update="manifold", **TIGHT)
        assert a.converged and m.converged
        assert abs(a.cost - m.cost) <= 1e-9 * a.cost
