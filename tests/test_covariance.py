"""Marginal covariances from H (posegraph_lesson.analysis.covariance)."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_lesson import covariance as cv
from posegraph_lesson import linalg, linearize, se2, solvers, synthetic
from posegraph_lesson.core.graph import PoseGraph
from posegraph_lesson.optimize.problem import Problem


def _dense_blocks(graph, poses, *, fixed=(0,), priors=(), error="lesson"):
    """Oracle: the 3x3 diagonal blocks of the dense inverse of H (zero for anchored poses)."""
    H, _, _ = linearize.normal_equations(graph, poses, fixed=fixed, priors=priors, error=error)
    Hinv = np.linalg.inv(H.toarray())
    idx = linearize.variable_index(graph.n_poses, fixed)
    out = np.zeros((graph.n_poses, 3, 3))
    for k, v in enumerate(idx):
        if v >= 0:
            out[k] = Hinv[v : v + 3, v : v + 3]
    return out


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def arc():
    graph, truth = synthetic.lesson_arc()
    res = solvers.gauss_newton(graph)
    return graph, res.poses


@pytest.fixture(scope="module")
def arc_open():
    """The lesson's arc without its loop closure (the last edge), solved."""
    graph, _ = synthetic.lesson_arc()
    chain = graph.without_edges(graph.n_edges - 1)
    return chain, solvers.gauss_newton(chain).poses


@pytest.fixture(scope="module")
def manhattan():
    graph, _ = synthetic.manhattan_world(60, seed=3)
    return graph, solvers.gauss_newton(graph).poses


# ----------------------------------------------------------------------------- equal to the dense inverse


@pytest.mark.parametrize("error", ["lesson", "logmap"])
def test_blocks_equal_dense_inverse_on_arc(arc, error):
    graph, x = arc
    C = cv.marginal_covariances(graph, x, error=error)
    ref = _dense_blocks(graph, x, error=error)
    assert C.shape == (graph.n_poses, 3, 3)
    assert _rel(C, ref) < 1e-10
    for k in range(1, graph.n_poses):
        assert _rel(C[k], ref[k]) < 1e-10


def test_blocks_equal_dense_inverse_on_manhattan(manhattan):
    graph, x = manhattan
    C = cv.marginal_covariances(graph, x)
    ref = _dense_blocks(graph, x)
    for k in range(1, graph.n_poses):
        assert _rel(C[k], ref[k]) < 1e-10


def test_blocks_with_prior_gauge_equal_dense_inverse(manhattan):
    graph, x = manhattan
    P = np.diag([4.0, 4.0, 9.0])
    C = cv.marginal_covariances(graph, x, gauge="prior", prior_info=P)
    ref = _dense_blocks(graph, x, fixed=(), priors=[linearize.Prior(0, x[0].copy(), P)])
    for k in range(graph.n_poses):
        assert _rel(C[k], ref[k]) < 1e-10


def test_subset_and_batches_agree_with_all(manhattan, monkeypatch):
    graph, x = manhattan
    full = cv.marginal_covariances(graph, x)
    rows = [17, 3, 0, 59, 17]
    np.testing.assert_allclose(cv.marginal_covariances(graph, x, poses_wanted=rows), full[rows], rtol=1e-12, atol=0)
    monkeypatch.setattr(cv, "BATCH", 6)  # two poses per solve: many batches
    np.testing.assert_allclose(cv.marginal_covariances(graph, x), full, rtol=1e-10, atol=1e-18)
    assert cv.marginal_covariances(graph, x, poses_wanted=5).shape == (1, 3, 3)


def test_covariances_are_symmetric_positive_definite(arc):
    graph, x = arc
    C = cv.marginal_covariances(graph, x)[1:]
    np.testing.assert_array_equal(C, np.swapaxes(C, 1, 2))
    assert np.linalg.eigvalsh(C).min() > 0


@pytest.mark.parametrize("name", linalg.available_solvers())
def test_every_linear_solver_gives_the_same(manhattan, name):
    graph, x = manhattan
    ref = _dense_blocks(graph, x)
    assert _rel(cv.marginal_covariances(graph, x, linear_solver=name), ref) < 1e-10


# ----------------------------------------------------------------------------- what the numbers mean


def test_anchored_pose_has_zero_covariance(arc):
    graph, x = arc
    C = cv.marginal_covariances(graph, x)
    np.testing.assert_array_equal(C[0], np.zeros((3, 3)))
    C10 = cv.marginal_covariances(graph, x, anchor=10)
    np.testing.assert_array_equal(C10[10], np.zeros((3, 3)))
    assert np.all(np.trace(C10[[0, 29]], axis1=1, axis2=2) > 0)
    assert np.all(cv.marginal_covariances(graph, x, poses_wanted=[0, 0]) == 0)


def test_covariance_grows_along_an_odometry_chain(arc_open):
    chain, x = arc_open
    C = cv.marginal_covariances(chain, x)
    pos = np.trace(C[:, :2, :2], axis1=1, axis2=2)
    assert np.all(np.diff(pos) > 0)  # every step adds uncertainty
    assert np.all(np.diff(C[:, 2, 2]) > 0)  # heading variance grows linearly: k * s_th^2
    s_th = 0.01
    np.testing.assert_allclose(C[:, 2, 2], s_th**2 * np.arange(chain.n_poses), rtol=1e-9)


def test_loop_closure_shrinks_covariance(arc, arc_open):
    graph, x = arc
    chain, x_open = arc_open
    with_loop = cv.marginal_covariances(graph, x)
    without = cv.marginal_covariances(chain, x_open)
    pos_with = np.trace(with_loop[:, :2, :2], axis1=1, axis2=2)
    pos_without = np.trace(without[:, :2, :2], axis1=1, axis2=2)
    assert np.all(pos_with[1:] < pos_without[1:])
    assert pos_with[-1] < 0.05 * pos_without[-1]  # the closed end is pulled back to the anchor
    # at one linearization point, more information can only shrink: C_without - C_with is PSD
    same = cv.marginal_covariances(chain, x)
    assert np.linalg.eigvalsh(same - with_loop).min() > -1e-15
    # with the loop closed the largest uncertainty sits half way round, not at the end
    assert 10 < int(np.argmax(pos_with)) < 20


def test_prior_gauge_adds_the_anchor_uncertainty(arc):
    graph, x = arc
    P = np.diag([1e2, 1e2, 1e3])
    anchored = cv.marginal_covariances(graph, x)
    prior = cv.marginal_covariances(graph, x, gauge="prior", prior_info=P)
    # the anchor keeps exactly its prior covariance
    np.testing.assert_allclose(prior[0], np.linalg.inv(P), rtol=1e-9, atol=1e-12)
    # exact identity: Cov_prior = Cov_anchor + G P^-1 G^T
    assert _rel(prior, cv.anchor_to_prior(anchored, x, 0, P)) < 1e-10
    # so the prior covariances are larger (Loewner order), by more far from the anchor
    assert np.linalg.eigvalsh(prior - anchored).min() > -1e-15
    extra = np.trace((prior - anchored)[:, :2, :2], axis1=1, axis2=2)
    far = int(np.argmax(np.linalg.norm(x[:, :2] - x[0, :2], axis=1)))
    assert extra[far] > extra[1]
    # and a very strong prior gives back the anchored covariances
    strong = cv.marginal_covariances(graph, x, gauge="prior", prior_info=1e12 * np.eye(3))
    assert _rel(strong[1:], anchored[1:]) < 1e-6


def test_anchor_to_prior_about_another_anchor(manhattan):
    graph, x = manhattan
    P = np.diag([3.0, 5.0, 7.0])
    anchored = cv.marginal_covariances(graph, x, anchor=12)
    prior = cv.marginal_covariances(graph, x, gauge="prior", anchor=12, prior_info=P)
    assert _rel(prior, cv.anchor_to_prior(anchored, x, 12, P)) < 1e-9


@pytest.mark.slow
def test_monte_carlo_matches_inverse_hessian():
    """Laplace: re-measured, re-solved estimates scatter with covariance H^-1 (not 2 H^-1 or H^-1 / 2)."""
    graph, _ = synthetic.lesson_arc()
    x = solvers.gauss_newton(graph).poses
    C = cv.marginal_covariances(graph, x, poses_wanted=[15, 29])
    n = 300
    samples = cv.monte_carlo_estimates(lambda s: synthetic.lesson_arc(seed=s)[0], range(100, 100 + n), [15, 29])
    assert samples.shape == (n, 2, 3)
    for k in range(2):
        S = cv.sample_covariance(samples[:, k])
        L = np.linalg.cholesky(C[k])
        w = np.linalg.eigvalsh(np.linalg.solve(L, np.linalg.solve(L, S).T))  # eig of L^-1 S L^-T
        tol = 4.0 * np.sqrt(2.0 / n)
        assert np.all(np.abs(w - 1.0) < tol), w
        assert not np.all(np.abs(w - 2.0) < tol) and not np.all(np.abs(w - 0.5) < tol)


# ----------------------------------------------------------------------------- frames


@pytest.mark.parametrize("theta", [0.0, 0.7, -2.9, np.pi])
def test_retract_jacobian_is_first_order_map_of_both_retractions(theta):
    x = np.array([1.3, -0.4, theta])
    h = 1e-6
    J_exp = np.zeros((3, 3))
    J_chart = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        plus_e, minus_e = se2.compose(x, se2.exp(d)), se2.compose(x, se2.exp(-d))
        plus_c, minus_c = se2.compose(x, d), se2.compose(x, -d)
        for J, p, m in ((J_exp, plus_e, minus_e), (J_chart, plus_c, minus_c)):
            diff = p - m
            diff[2] = se2.wrap(diff[2])
            J[:, k] = diff / (2 * h)
    M = se2.retract_jacobian(theta)
    np.testing.assert_allclose(J_exp, M, atol=1e-9)
    np.testing.assert_allclose(J_chart, M, atol=1e-9)
    # the two retractions differ at second order only
    v = np.array([1e-3, 2e-3, 3e-3])
    gap = np.abs(se2.compose(x, se2.exp(v)) - se2.compose(x, v)).max()
    assert 1e-7 < gap < 1e-5


def test_to_pose_frame_rotates_xy_only(arc):
    graph, x = arc
    C = cv.marginal_covariances(graph, x)
    L = cv.to_pose_frame(C, x[:, 2])
    np.testing.assert_allclose(L[:, 2, 2], C[:, 2, 2], rtol=1e-14)
    np.testing.assert_allclose(np.trace(L[:, :2, :2], axis1=1, axis2=2), np.trace(C[:, :2, :2], axis1=1, axis2=2),
                               rtol=1e-12)
    k = 20
    R = se2.rot(x[k, 2])
    np.testing.assert_allclose(L[k, :2, :2], R.T @ C[k, :2, :2] @ R, rtol=1e-12)
    np.testing.assert_allclose(cv.to_global_frame(L, x[:, 2]), C, rtol=1e-12, atol=1e-20)
    # at theta = 0 the frames coincide
    np.testing.assert_allclose(cv.to_pose_frame(C[3], 0.0), C[3], rtol=0, atol=0)


def test_pose_frame_covariance_is_the_information_in_local_coordinates(arc):
    """Cov_pose = (M^T H M)^-1 blockwise: H re-expressed for the right perturbation."""
    graph, x = arc
    H, _, _ = linearize.normal_equations(graph, x, fixed=[0])
    Mb = np.zeros_like(H.toarray())
    for r in range(1, graph.n_poses):
        Mb[3 * (r - 1) : 3 * r, 3 * (r - 1) : 3 * r] = se2.retract_jacobian(x[r, 2])
    local = np.linalg.inv(Mb.T @ H.toarray() @ Mb)
    L = cv.to_pose_frame(cv.marginal_covariances(graph, x), x[:, 2])
    for r in (1, 14, 29):
        assert _rel(L[r], local[3 * (r - 1) : 3 * r, 3 * (r - 1) : 3 * r]) < 1e-10


# ----------------------------------------------------------------------------- bad input


def test_bad_input_raises_clear_errors(arc):
    graph, x = arc
    with pytest.raises(ValueError, match="gauge='none'"):
        cv.marginal_covariances(graph, x, gauge="none")
    with pytest.raises(ValueError, match="outside"):
        cv.marginal_covariances(graph, x, poses_wanted=[0, 30])
    with pytest.raises(ValueError, match="integer"):
        cv.marginal_covariances(graph, x, poses_wanted=[1.5])
    with pytest.raises(ValueError, match="shape"):
        cv.marginal_covariances(graph, x[:-1])
    with pytest.raises(ValueError, match="NaN"):
        cv.marginal_covariances(graph, np.full_like(x, np.nan))
    with pytest.raises(ValueError, match="unknown gauge"):
        cv.marginal_covariances(graph, x, gauge="weird")
    with pytest.raises(ValueError, match="shape"):
        cv.to_pose_frame(np.zeros((2, 3, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="outside"):
        graph.without_edges([99])
    with pytest.raises(ValueError, match="shape"):
        cv.sample_covariance(np.zeros((1, 3)))


def test_disconnected_graph_is_refused():
    truth = np.array([[0, 0, 0], [1, 0, 0], [5, 5, 0], [6, 5, 0]], dtype=float)
    g = PoseGraph(truth, np.array([0, 2]), np.array([1, 3]), np.zeros((2, 3)), np.broadcast_to(np.eye(3), (2, 3, 3)))
    with pytest.raises(ValueError, match="disconnected"):
        cv.marginal_covariances(g, truth)


def test_without_edges_keeps_everything_else(arc):
    graph, _ = arc
    g = graph.without_edges(np.arange(graph.n_edges) == 3)
    assert g.n_edges == graph.n_edges - 1 and g.n_poses == graph.n_poses
    assert not np.any((g.i == 3) & (g.j == 4))
    assert graph.n_edges == 30  # the original is untouched
    h = graph.without_edges([3])  # the graph's own method, which the alias forwards to
    np.testing.assert_array_equal(h.i, g.i)
    np.testing.assert_array_equal(h.info, g.info)


# ----------------------------------------------------------------------------- from a problem or a result


@pytest.mark.parametrize(("error", "gauge"), [("logmap", "prior"), ("lesson", "anchor"), ("lesson", "prior")])
def test_problem_form_equals_the_options_spelled_out(manhattan, error, gauge):
    graph, x = manhattan
    info = np.diag([4.0, 2.0, 9.0]) if gauge == "prior" else None
    problem = Problem.build(graph, error=error, gauge=gauge, anchor=5, prior_info=info)
    C = cv.marginal_covariances(problem, x)
    ref = cv.marginal_covariances(graph, x, error=error, gauge=gauge, anchor=5, prior_info=info)
    np.testing.assert_array_equal(C, ref)
    H, index = cv.posterior_information(problem, x)
    H2, index2 = cv.posterior_information(graph, x, error=error, gauge=gauge, anchor=5, prior_info=info)
    assert (H != H2).nnz == 0 and np.array_equal(index, index2)
    # The options matter: the defaults give another answer.
    assert _rel(cv.marginal_covariances(graph, x), C) > 1e-3


def test_options_are_not_repeated_with_a_problem(manhattan):
    graph, x = manhattan
    problem = Problem.build(graph, gauge="prior")
    with pytest.raises(ValueError, match="come from"):
        cv.marginal_covariances(problem, x, gauge="anchor")
    with pytest.raises(ValueError, match="give the poses"):
        cv.marginal_covariances(problem)
    with pytest.raises(TypeError, match="SolverResult, a Problem or a PoseGraph"):
        cv.marginal_covariances(x)
    with pytest.raises(ValueError, match="gauge='none'"):
        cv.marginal_covariances(problem.with_options(gauge="none"), x)


def test_result_carries_its_options_to_the_covariance(manhattan):
    """``marginal_covariances(levenberg_marquardt(g, error="logmap", gauge="prior"))`` uses the run's options."""
    graph, _ = manhattan
    result = solvers.levenberg_marquardt(graph, error="logmap", gauge="prior")
    C = cv.marginal_covariances(result)
    ref = cv.marginal_covariances(graph, result.poses, error="logmap", gauge="prior")
    np.testing.assert_array_equal(C, ref)
    assert _rel(cv.marginal_covariances(graph, result.poses), C) > 1e-3  # the defaults would differ
    H, _ = cv.posterior_information(result)
    H2, _ = cv.posterior_information(graph, result.poses, error="logmap", gauge="prior")
    assert (H != H2).nnz == 0
    with pytest.raises(ValueError, match="come from"):
        cv.marginal_covariances(result, error="lesson")


def test_covariances_of_a_robust_result_use_its_final_weights():
    """The kernel travels on the result's Problem: H at the optimum has each edge's Omega scaled by rho'(s)."""
    from posegraph_lesson.core import synthetic as syn
    from posegraph_lesson.core.outliers import add_outliers

    graph, _ = syn.manhattan_world(80, seed=3)
    bad, _ = add_outliers(graph, 3, seed=4)
    res = solvers.levenberg_marquardt(bad, kernel="cauchy", kernel_scale=1.0)
    assert res.problem.kernel == "cauchy" and np.min(res.weights) < 0.5  # some edge really down-weighted
    spelled = PoseGraph(poses=bad.poses, i=bad.i, j=bad.j, z=bad.z, info=bad.info * res.weights[:, None, None])
    expected = cv.marginal_covariances(spelled, res.poses)
    got = cv.marginal_covariances(res)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)
    plain = cv.marginal_covariances(bad, res.poses)
    assert np.max(np.abs(plain - got)) > 1e-6  # without the weights the answer differs
