"""The slider demos: each interactive has described sliders and its .result moves as the lesson says."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest

from posegraph_lesson import metrics, solvers, synthetic, widgets
from posegraph_lesson.optimize.linearize import NormalEquations


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _sliders(w):
    """The slider widgets of an interactive, by description (its last child is the output area)."""
    return {c.description: c for c in w.children[:-1]}


def _set(w, description, value):
    _sliders(w)[description].value = value
    return w.result


def test_every_widget_has_described_sliders_and_an_initial_result():
    for build, names in [
        (widgets.noise_widget, {"noise xy [m]", "noise theta [rad]"}),
        (widgets.loop_closures_widget, {"loop closures"}),
        (widgets.lambda_widget, {"log10 lambda"}),
        (widgets.gn_step_widget, {"GN iteration"}),
    ]:
        w = build()
        assert set(_sliders(w)) == names
        assert isinstance(w.result, dict) and w.result
        assert all(np.isfinite(v) for v in w.result.values())


def test_more_noise_gives_a_larger_error_at_the_optimum():
    w = widgets.noise_widget()
    _set(w, "noise theta [rad]", 0.01)
    errs = [_set(w, "noise xy [m]", v)["final_rms"] for v in (0.01, 0.05, 0.15)]
    assert errs[0] < errs[1] < errs[2]
    # Optimization always beats the odometry guess it starts from.
    r = w.result
    assert r["final_rms"] < r["initial_rms"]


def test_noise_free_data_is_solved_exactly():
    out = widgets.noise_demo(0.0, 0.0)
    assert out["final_rms"] < 1e-9 and out["cost"] < 1e-12


def test_more_loop_closures_give_less_drift():
    w = widgets.loop_closures_widget()
    res = [_set(w, "loop closures", k) for k in (0, 1, 3, 10, 40)]
    rms = [r["final_rms"] for r in res]
    assert rms[0] > rms[1] > rms[2] > rms[3]
    assert rms[4] <= rms[3] + 1e-3
    # Without a closure nothing contradicts the odometry: the optimum is the odometry itself (F = 0).
    assert res[0]["cost"] < 1e-12 and abs(res[0]["final_rms"] - res[0]["initial_rms"]) < 1e-9
    # The odometry (initial guess) does not depend on the number of closures.
    assert len({round(r["initial_rms"], 12) for r in res}) == 1


def test_loop_world_rejects_too_many_closures():
    with pytest.raises(ValueError, match="n_loops"):
        synthetic.loop_world(41)


@pytest.mark.slow
def test_larger_lambda_gives_a_shorter_step_closer_to_the_gradient():
    w = widgets.lambda_widget()
    res = [_set(w, "log10 lambda", v) for v in (-4.0, 0.0, 2.0, 4.0, 8.0)]
    norms = [r["step_norm"] for r in res]
    ang_g = [r["angle_to_gradient"] for r in res]
    ang_gn = [r["angle_to_gn"] for r in res]
    assert all(a > b for a, b in zip(norms, norms[1:], strict=False))
    assert all(a > b for a, b in zip(ang_g, ang_g[1:], strict=False))
    assert all(a < b for a, b in zip(ang_gn, ang_gn[1:], strict=False))
    assert ang_gn[0] < 0.01  # tiny lambda: the Gauss-Newton step
    assert ang_g[-1] < 0.1  # huge lambda: the negative gradient direction


def test_huge_lambda_step_is_minus_gradient_over_lambda():
    graph, _ = synthetic.lesson_arc()
    H, g, _ = NormalEquations(graph, fixed=(0,)).assemble(graph.poses)
    # lam dx = -g - H dx, so the gap shrinks like ||H|| / lam.
    gaps = []
    for lam in (1e8, 1e10, 1e12):
        dx = solvers.damped_step(H, g, lam)
        gaps.append(np.linalg.norm(lam * dx + g) / np.linalg.norm(g))
    assert gaps[0] > gaps[1] > gaps[2] and gaps[2] < 1e-5


def test_damped_step_rejects_bad_arguments():
    graph, _ = synthetic.lesson_arc()
    H, g, _ = NormalEquations(graph, fixed=(0,)).assemble(graph.poses)
    with pytest.raises(ValueError, match="lambda"):
        solvers.damped_step(H, g, -1.0)
    with pytest.raises(ValueError, match="damping"):
        solvers.damped_step(H, g, 1.0, damping="trace")


def test_more_gauss_newton_iterations_lower_the_cost():
    w = widgets.gn_step_widget()
    res = [_set(w, "GN iteration", k) for k in range(0, 6)]
    costs = [r["cost"] for r in res]
    assert all(b <= a * (1 + 1e-12) for a, b in zip(costs, costs[1:], strict=False))
    assert costs[0] > 100 * costs[-1]
    assert res[0]["step_norm"] == 0.0 and res[1]["step_norm"] > 0.0
    assert res[-1]["rms"] < res[0]["rms"]


def test_gn_step_demo_rejects_negative_iterations():
    with pytest.raises(ValueError, match="iteration"):
        widgets.gn_step_demo(-1)


def test_position_rms_checks_shapes():
    with pytest.raises(ValueError, match="shape"):
        metrics.position_rms(np.zeros((3, 3)), np.zeros((4, 3)))
    assert metrics.position_rms(np.array([[3.0, 4.0, 0.0]]), np.zeros((1, 3))) == pytest.approx(5.0)
