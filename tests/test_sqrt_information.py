"""Tests of posegraph_lesson.analysis.sqrt_information: whitening, QR against Cholesky, the fill count.

Oracles: the normal equations of linearize (J_w^T J_w = H, J_w^T r_w = g, |r_w|^2 = F), dense QR and
Cholesky of small systems, the dense SVD of J, and SuiteSparseQR's own R where installed.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_linearize import random_graph, rel_err

from posegraph_lesson import sqrt_information as S
from posegraph_lesson import synthetic
from posegraph_lesson.optimize.gauge import gauge_fix
from posegraph_lesson.optimize.linearize import normal_equations

needs_spqr = pytest.mark.skipif(not S.sparse_qr_available(), reason="pyspqr (the qr extra) is not installed")


@pytest.mark.parametrize("options", [{}, {"gauge": "prior"}, {"update": "manifold"}, {"error": "logmap", "anchor": 3}])
def test_whitened_system_reproduces_the_normal_equations(options):
    graph = random_graph(11)
    w = S.whitened_system(graph, **options)
    fixed, priors = gauge_fix(graph, graph.poses, options.get("gauge", "anchor"), options.get("anchor"))
    H, g, F = normal_equations(graph, fixed=fixed, priors=priors, error=options.get("error", "lesson"),
                               update=options.get("update", "additive"))
    assert rel_err(H, w.J.T @ w.J) < 1e-12
    assert rel_err(g, w.J.T @ w.r) < 1e-12
    assert abs(w.r @ w.r - F) < 1e-10 * F


def test_whiten_rejects_an_indefinite_information_matrix():
    with pytest.raises(ValueError, match="positive definite"):
        S.whiten(np.diag([1.0, -1.0, 1.0]))


def test_condition_number_of_H_is_the_square_of_J():
    graph, _ = synthetic.lesson_arc()
    w = S.whitened_system(graph)
    s = np.linalg.svd(w.J.toarray(), compute_uv=False)
    lam = np.linalg.eigvalsh((w.J.T @ w.J).toarray())
    assert abs((lam[-1] / lam[0]) / (s[0] / s[-1]) ** 2 - 1.0) < 1e-6


@pytest.mark.parametrize("method", ["dense", pytest.param("spqr", marks=needs_spqr)])
def test_R_is_the_cholesky_factor_up_to_row_signs(method):
    graph, _ = synthetic.lesson_arc()
    w = S.whitened_system(graph, gauge="prior")
    f = S.qr_factor(w.J, "natural", method)
    H = (w.J.T @ w.J).toarray()[np.ix_(f.perm, f.perm)]
    R = f.R.toarray()
    assert np.abs(R.T @ R - H).max() < 1e-12 * np.abs(H).max()
    L = np.linalg.cholesky(H)
    assert np.abs(S.same_up_to_row_signs(R, L.T) - L.T).max() < 1e-9 * np.abs(L).max()


@pytest.mark.parametrize("ordering", ["natural", pytest.param("colamd", marks=needs_spqr),
                                      pytest.param("amd", marks=needs_spqr)])
def test_qr_step_is_the_gauss_newton_step(ordering):
    graph = random_graph(12)
    w = S.whitened_system(graph)
    H, g, _ = normal_equations(graph)
    dx = S.qr_factor(w.J, ordering).solve(w.r)
    np.testing.assert_allclose(dx, -np.linalg.solve(H.toarray(), g), rtol=1e-8, atol=1e-10)


def test_dense_qr_refuses_a_fill_reducing_ordering_and_short_systems():
    graph, _ = synthetic.lesson_arc()
    w = S.whitened_system(graph)
    with pytest.raises(ValueError, match="natural"):
        S.qr_factor(w.J, "amd", "dense")
    with pytest.raises(ValueError, match="unknown ordering"):
        S.qr_factor(w.J, "rcm")
    with pytest.raises(ValueError, match="fewer measurements"):
        S.qr_factor(w.J[:10], "natural", "dense")


def test_factor_nonzeros_counts_the_cholesky_pattern():
    graph = random_graph(13)
    w = S.whitened_system(graph)
    H = (w.J.T @ w.J).tocsc()
    rng = np.random.default_rng(0)
    for perm in (None, rng.permutation(H.shape[0])):
        Hp = H.toarray() if perm is None else H.toarray()[np.ix_(perm, perm)]
        L = np.linalg.cholesky(Hp)
        numeric = int((np.abs(L) > 1e-12 * np.abs(L).max()).sum())
        assert S.factor_nonzeros(H, perm) == numeric


@needs_spqr
def test_factor_nonzeros_predicts_suitesparse_qr_fill():
    graph = synthetic.manhattan_world(300, seed=1)[0]
    w = S.whitened_system(graph)
    H = (w.J.T @ w.J).tocsc()
    for ordering in ("colamd", "amd"):
        f = S.qr_factor(w.J, ordering)
        big = int((np.abs(f.R.data) > 1e-10 * np.abs(f.R.data).max()).sum())
        assert abs(big - S.factor_nonzeros(H, f.perm)) <= 0.02 * big


def test_a_result_carries_its_problem_into_the_square_root_system():
    """``whitened_system(result)`` is the graph's with the run's options, at the run's optimum; for a robust
    run ``J_w^T J_w`` is the information its covariances use (each edge's Omega scaled by its final weight)."""
    from posegraph_lesson import covariance, solvers

    graph = random_graph(11)
    plain = solvers.gauss_newton(graph, gauge="prior", error="logmap")
    by_result = S.whitened_system(plain)
    by_graph = S.whitened_system(graph, plain.poses, gauge="prior", error="logmap")
    gap = max(abs(by_result.J - by_graph.J).max(), np.abs(by_result.r - by_graph.r).max())
    print(f"result vs graph with the same options: largest difference {gap:.1e}")
    assert gap == 0.0
    with pytest.raises(ValueError, match="problem"):
        S.whitened_system(plain, gauge="anchor")  # the options come from the result

    robust = solvers.levenberg_marquardt(graph, kernel="cauchy", robust_edges="all")
    w = S.whitened_system(robust)
    H, _ = covariance.posterior_information(robust)
    err = rel_err(H, w.J.T @ w.J)
    weights = robust.weights
    print(f"robust: weights in [{weights.min():.3f}, {weights.max():.3f}]; J_w^T J_w vs H: {err:.1e}")
    assert weights.min() < 0.99 and err < 1e-12
