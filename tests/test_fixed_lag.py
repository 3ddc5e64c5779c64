"""Tests of posegraph_lesson.analysis.fixed_lag: the sliding-window smoother and first-estimate Jacobians.

Oracles: the batch solver (the window reproduces it when linearized at the batch optimum, or when it holds
every pose), the invariance of the between-error under a common rigid motion (the gauge directions are null
directions of every edge linearized at one point), and the eigenvalues of the window's information matrix.
"""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_lesson import solvers, synthetic
from posegraph_lesson.analysis import fixed_lag as FL
from posegraph_lesson.core import se2
from posegraph_lesson.core.graph import PoseGraph
from posegraph_lesson.optimize.linearize import normal_equations

TIGHT = {"rate_tol": 0.0, "cost_tol": 1e-15, "step_tol": 1e-12}


def arc_with_extra_closure(i: int = 2, n: int = 30) -> PoseGraph:
    """The lesson's arc with one more loop closure i -> n-1 (measured from the truth)."""
    g, truth = synthetic.lesson_arc(n=n)
    z = synthetic.measure(truth, np.array([i]), np.array([n - 1]), 0.02, 0.01, np.random.default_rng(1))
    return PoseGraph(g.poses, np.r_[g.i, i], np.r_[g.j, n - 1], np.r_[g.z, z], np.r_[g.info, g.info[:1]])


def multi_hop_world(seed: int, n: int = 40, sigma_xy: float = 0.1, sigma_theta: float = 0.05) -> PoseGraph:
    """An arc measured by edges k -> k+1, k+2, k+3 (poses keep moving after they are marginalized)."""
    k = np.arange(n)
    truth = np.c_[np.r_[0.0, np.cumsum(0.5 * np.cos(0.1 * k[1:]))], np.r_[0.0, np.cumsum(0.5 * np.sin(0.1 * k[1:]))],
                  se2.wrap(0.1 * k)]
    ei = np.concatenate([np.arange(n - h) for h in (1, 2, 3)])
    ej = np.concatenate([np.arange(h, n) for h in (1, 2, 3)])
    g = synthetic.make_graph(truth, ei, ej, sigma_xy, sigma_theta, np.random.default_rng(seed))
    g.poses = synthetic.odometry_chain(g.z[: n - 1])
    return g


@pytest.fixture(scope="module")
def arc():
    g, _ = synthetic.lesson_arc()
    return g, solvers.gauss_newton(g, **TIGHT).poses


@pytest.mark.parametrize("window", [1, 3, 10])
def test_sliding_window_equals_batch_when_linearized_at_the_optimum(arc, window):
    g, x = arc
    res = FL.sliding_window(g, window, linearize_at=x)
    assert res.dropped_edges.size == 0
    np.testing.assert_allclose(res.poses[res.window], x[res.window], atol=1e-9)


def test_frozen_linearization_points_cost_accuracy(arc):
    g, x = arc
    res = FL.sliding_window(g, 5)
    assert res.dropped_edges.size == 0
    gap = np.abs(res.poses[res.window] - x[res.window]).max()
    assert 1e-5 < gap < 0.05
    full = FL.sliding_window(g, g.n_poses - 1)  # the window holds every free pose: batch
    np.testing.assert_allclose(full.poses, x, atol=1e-9)


def test_an_edge_into_the_marginalized_past_is_dropped():
    g = arc_with_extra_closure(2)
    x = solvers.gauss_newton(g, **TIGHT).poses
    res = FL.sliding_window(g, 5, linearize_at=x)
    np.testing.assert_array_equal(res.dropped_edges, [g.n_edges - 1])
    assert np.abs(res.poses[res.window] - x[res.window]).max() > 1e-4
    wide = FL.sliding_window(g, 28, linearize_at=x)
    assert wide.dropped_edges.size == 0
    np.testing.assert_allclose(wide.poses[wide.window], x[wide.window], atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gauge_basis_spans_the_null_space_of_a_free_graph(seed):
    g = multi_hop_world(seed, n=12)
    x = g.poses + np.random.default_rng(seed).normal(0.0, 0.3, g.poses.shape)  # any point, not an optimum
    H = normal_equations(g, x, fixed=np.array([], np.int64))[0].toarray()  # no pose fixed: the gauge is free
    N = FL.gauge_basis(x)
    np.testing.assert_allclose(N.T @ N, np.eye(3), atol=1e-12)
    assert np.abs(H @ N).max() < 1e-10 * np.abs(H).max()
    assert np.sort(np.linalg.eigvalsh(H))[3] > 1e-6 * np.abs(H).max()  # and nothing else is null


def _third_smallest(res):
    """lambda_3 / lambda_max of the window's H at every step with at least two poses."""
    out = []
    for s in res.steps:
        if len(s.rows) >= 2:
            ev = np.linalg.eigvalsh(s.H)
            out.append((ev[:2].max() / ev[-1], ev[2] / ev[-1]))
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 3])
def test_first_estimate_jacobians_keep_the_gauge_null_and_relinearizing_does_not(seed):
    g = multi_hop_world(seed)
    fej = _third_smallest(FL.sliding_window(g, 6, anchor=None, jacobians="first"))
    cur = _third_smallest(FL.sliding_window(g, 6, anchor=None, jacobians="current"))
    assert np.abs(fej).max() < 1e-12  # three null directions at every step
    assert np.abs(cur[:, 0]).max() < 1e-12  # the translations stay null either way (additive coordinates)
    assert cur[-1, 1] > 1e-5  # the global heading gains information no measurement carries


@pytest.mark.slow
def test_first_estimate_jacobians_keep_the_heading_uncertainty_of_the_batch_solution():
    g = multi_hop_world(0, n=40)
    prior = np.diag([1e4, 1e4, 1e4])

    def heading_sd(**kw):
        res = FL.sliding_window(g, kw.pop("window", 4), anchor=None, prior_info=prior, step_tol=1e-8, **kw)
        return np.sqrt(np.linalg.inv(res.steps[-1].H)[-1, -1])

    batch = heading_sd(window=g.n_poses)
    assert abs(heading_sd(jacobians="first") / batch - 1.0) < 1e-3
    assert heading_sd(jacobians="current") < batch * (1.0 - 1e-3)  # overconfident


def test_a_window_without_anchor_that_holds_every_pose_is_the_batch_solution():
    g = multi_hop_world(1, n=15)
    res = FL.sliding_window(g, g.n_poses, anchor=None, iterations=30)
    batch = solvers.gauss_newton(g, **TIGHT)
    e_win = normal_equations(g, res.poses)[2]
    assert abs(e_win - batch.cost) < 1e-9 * batch.cost  # the same cost; the frame is free


def test_bad_options_are_refused(arc):
    g, x = arc
    with pytest.raises(ValueError, match="at least one"):
        FL.sliding_window(g, 0)
    with pytest.raises(ValueError, match="'current' or 'first'"):
        FL.sliding_window(g, 3, jacobians="fej")
    with pytest.raises(ValueError, match="anchor=None"):
        FL.sliding_window(g, 3, prior_info=np.eye(3))
    with pytest.raises(ValueError, match="linearize_at"):
        FL.sliding_window(g, 3, linearize_at=x, jacobians="first")
