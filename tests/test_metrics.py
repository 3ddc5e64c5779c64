"""Trajectory metrics (posegraph_lesson.core.metrics): position RMS and the aligned absolute trajectory error.

Oracles: a hand computation, a known rigid motion applied to the truth, and a numerical minimisation
of the alignment cost over (tx, ty, phi).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from posegraph_lesson import metrics, se2


def random_trajectory(seed: int, n: int = 40) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-10, 10, (n, 2)), rng.uniform(-np.pi, np.pi, n)]


def test_heading_rms_by_hand_wraps_the_difference():
    truth = np.array([[0.0, 0.0, 3.0], [5.0, 1.0, 0.0]])
    est = np.array([[9.0, 9.0, 3.0 + 0.3 - 2 * np.pi], [5.0, 1.0, -0.4]])  # errors 0.3 (a turn apart) and -0.4
    assert metrics.heading_rms(est, truth) == pytest.approx(np.sqrt((0.09 + 0.16) / 2))
    with pytest.raises(ValueError, match="shape"):
        metrics.heading_rms(est, truth[:1])


def test_position_rms_by_hand():
    truth = np.zeros((2, 3))
    est = np.array([[3.0, 4.0, 1.0], [0.0, 0.0, -2.0]])  # errors 5 and 0; headings do not count
    assert metrics.position_rms(est, truth) == pytest.approx(np.sqrt(25.0 / 2))


@pytest.mark.parametrize("seed", range(4))
def test_ate_undoes_a_rigid_motion(seed):
    truth = random_trajectory(seed)
    T = np.array([4.0, -7.0, 2.5]) * (seed + 1) / 3
    moved = se2.compose(np.broadcast_to(T, truth.shape), truth)
    assert metrics.position_rms(moved, truth) > 1.0
    assert metrics.ate(moved, truth) < 1e-10
    back = metrics.aligned(moved, truth)
    np.testing.assert_allclose(back[:, :2], truth[:, :2], atol=1e-10)
    np.testing.assert_allclose(se2.wrap(back[:, 2] - truth[:, 2]), 0.0, atol=1e-12)
    np.testing.assert_allclose(se2.compose(metrics.best_alignment(moved, truth), T), 0.0, atol=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_alignment_is_the_least_squares_optimum(seed):
    truth = random_trajectory(seed)
    rng = np.random.default_rng(10 + seed)
    est = se2.compose(np.broadcast_to([1.0, 2.0, 0.7], truth.shape), truth) + rng.normal(0, 0.5, truth.shape)

    def misfit(p):
        return np.sum((se2.compose(np.broadcast_to(p, est.shape), est)[:, :2] - truth[:, :2]) ** 2)

    best = min((minimize(misfit, [0.0, 0.0, phi0], method="BFGS") for phi0 in np.linspace(-3, 3, 7)),
               key=lambda r: r.fun)
    ate = metrics.absolute_trajectory_error(est, truth)
    assert ate == pytest.approx(np.sqrt(best.fun / len(est)), rel=1e-6)
    assert ate <= metrics.absolute_trajectory_error(est, truth, align=False)
    assert metrics.absolute_trajectory_error(est, truth, align=False) == metrics.position_rms(est, truth)


def test_bad_input():
    with pytest.raises(ValueError, match="shape"):
        metrics.position_rms(np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="shape"):
        metrics.ate(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        metrics.ate(np.full((3, 3), np.nan), np.zeros((3, 3)))
