"""Tests of posegraph_lesson.analysis.marginalization.

Oracles: dense inverses of H (the Schur complement is the inverse of the marginal covariance block),
covariance.marginal_covariances, the full Gauss-Newton step (the reduced system gives its kept part),
and the fill-in predicted from the graph.
"""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_lesson import covariance, solvers, synthetic
from posegraph_lesson import marginalization as M
from posegraph_lesson.core.graph import PoseGraph
from posegraph_lesson.optimize.linearize import normal_equations

TIGHT = {"rate_tol": 0.0, "cost_tol": 1e-15, "step_tol": 1e-12}


def arc_with_extra_closure(i: int = 2, n: int = 30) -> PoseGraph:
    """The lesson's arc with one more loop closure i -> n-1 (measured from the truth)."""
    g, truth = synthetic.lesson_arc(n=n)
    z = synthetic.measure(truth, np.array([i]), np.array([n - 1]), 0.02, 0.01, np.random.default_rng(1))
    return PoseGraph(g.poses, np.r_[g.i, i], np.r_[g.j, n - 1], np.r_[g.z, z], np.r_[g.info, g.info[:1]])


@pytest.fixture(scope="module")
def arc():
    g, _ = synthetic.lesson_arc()
    return g, solvers.gauss_newton(g, **TIGHT).poses


@pytest.mark.parametrize("rows", [[10], [0, 29], [3, 4, 17]])
def test_schur_complement_is_the_inverse_of_the_covariance_block(arc, rows):
    g, x = arc
    H, index = covariance.posterior_information(g, x, gauge="prior")
    Hinv = np.linalg.inv(H.toarray())
    s = M.state_indices(index, rows)
    S = M.marginal_information(g, x, rows, gauge="prior")
    block = Hinv[np.ix_(s, s)]
    tol = 1e-9 * np.abs(block).max()  # entry-wise relative would compare round-off of the tiny entries
    np.testing.assert_allclose(np.linalg.inv(S), block, atol=tol)
    C = covariance.marginal_covariances(g, x, poses_wanted=rows, gauge="prior")
    for t in range(len(rows)):
        np.testing.assert_allclose(np.linalg.inv(S)[3 * t : 3 * t + 3, 3 * t : 3 * t + 3], C[t], atol=tol)


def test_reduced_system_gives_the_kept_part_of_the_full_step(arc):
    g, _ = arc
    H, grad, _ = normal_equations(g)  # at the odometry guess, anchored at 0
    keep = np.arange(30, 60)
    S, g_s = M.schur_complement(H, keep, grad)
    full = -np.linalg.solve(H.toarray(), grad)
    np.testing.assert_allclose(-np.linalg.solve(S, g_s), full[keep], rtol=1e-9, atol=1e-12)


def test_conditional_covariance_is_the_inverse_of_the_joint_information_block(arc):
    g, x = arc
    C = M.joint_marginal_covariance(g, x, [5, 20])
    cond = M.conditional_covariance(C, [3, 4, 5])
    info = np.linalg.inv(C)
    np.testing.assert_allclose(cond, np.linalg.inv(info[:3, :3]), rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(C[:3, :3] - cond) > -1e-15)  # knowing b never adds uncertainty


def test_anchored_pose_is_not_a_variable(arc):
    g, x = arc
    with pytest.raises(ValueError, match="anchored"):
        M.marginal_information(g, x, [0])


def test_fill_in_joins_the_neighbours():
    g, _ = synthetic.lesson_arc()
    np.testing.assert_array_equal(M.neighbours(g, [0]), [1, 29])
    np.testing.assert_array_equal(M.fill_in_pairs(g, [0]), [[1, 29]])
    np.testing.assert_array_equal(M.fill_in_pairs(g, [10]), [[9, 11]])
    # the Schur complement really is nonzero where the fill-in is predicted
    H, index = covariance.posterior_information(g, gauge="prior")
    keep = np.setdiff1d(np.arange(H.shape[0]), M.state_indices(index, [10]))
    S, _ = M.schur_complement(H, keep)
    a, b = M.state_indices(index, [9])[0], M.state_indices(index, [11])[0]
    ka, kb = np.searchsorted(keep, a), np.searchsorted(keep, b)
    assert H.toarray()[a, b] == 0 and abs(S[ka, kb]) > 1e-3
