"""Convergence: LM and dogleg take Gauss-Newton's steps where it converges and stay descent methods where
it does not; Powell's dogleg step; the auto start of ``solve``."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import needs_data

from posegraph_lesson import auto, datasets, se2, synthetic
from posegraph_lesson import linearize as L
from posegraph_lesson.core.datasets import OPTIMA
from posegraph_lesson.optimize.solvers import SolverResult, gauss_newton, levenberg_marquardt
from posegraph_lesson.optimize.trust_region import cauchy_point, dogleg, dogleg_step

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from variants import load_variant, with_heading_noise  # noqa: E402

DESCENT = {"lm": levenberg_marquardt, "dogleg": dogleg}


def assert_descent(r: SolverResult) -> None:
    """Every kept point is below the one kept before it; the held F never rises."""
    held = r.costs()
    assert np.all(np.diff(held) <= 0.0), held
    kept = [h.new_cost for h in r.history if h.accepted]
    assert np.all(np.diff([r.history[0].cost, *kept]) < 0.0)


def random_world(seed: int):
    graph, _ = synthetic.manhattan_world(300 + 100 * seed, seed=seed, noise_xy=0.05, noise_theta=0.03)
    return graph.with_poses(synthetic.odometry_chain(graph.z[: graph.n_poses - 1]))


# --------------------------------------------------------------------------------------------------
# Where Gauss-Newton converges: the same F, at most 3 more solves
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", sorted(DESCENT))
@pytest.mark.parametrize("seed", range(5))
def test_descent_methods_match_gauss_newton_on_random_worlds(method, seed):
    graph = random_world(seed)
    gn = gauss_newton(graph)
    assert gn.converged
    r = DESCENT[method](graph)
    assert r.converged and abs(r.cost - gn.cost) <= 1e-9 * gn.cost, (r.summary(), gn.summary())
    assert r.solves <= gn.solves + 3
    assert_descent(r)
    assert r.gradient_norm <= 1e-5 * float(np.abs(L.normal_equations(graph, fixed=(0,))[1]).max())


@needs_data
@pytest.mark.parametrize("method", sorted(DESCENT))
@pytest.mark.parametrize("init", ["file", "orientation_first", "chordal"])
@pytest.mark.parametrize("name", ["intel", "ring", "m3500", "csail", "fr079"])
def test_descent_methods_match_gauss_newton_on_real_maps(name, init, method):
    graph = datasets.load(name)
    gn = gauss_newton(graph, init=init)
    assert gn.converged and gn.cost == pytest.approx(OPTIMA[name], rel=1e-6)
    r = DESCENT[method](graph, init=init)
    assert abs(r.cost - gn.cost) <= 1e-9 * gn.cost, (r.summary(), gn.summary())
    assert r.solves <= gn.solves + 3, (r.summary(), gn.summary())
    assert_descent(r)


@needs_data
def test_intel_from_the_file_follows_gauss_newton_uphill_and_back():
    """GN's first step on intel raises F 30x; the lookahead keeps LM's iterate until GN has come back below it."""
    r = levenberg_marquardt(datasets.load("intel"))
    assert r.cost == pytest.approx(OPTIMA["intel"], rel=1e-9) and r.solves <= 20
    first = r.history[0]
    assert first.lam == 0.0 and not first.accepted and first.new_cost > 10 * first.cost
    assert_descent(r)
    classic = levenberg_marquardt(datasets.load("intel"), lookahead=0, max_iterations=40)
    assert classic.cost > 2 * r.cost  # without the lookahead LM creeps along the valley


# --------------------------------------------------------------------------------------------------
# Where Gauss-Newton diverges: still descent, stopped at a minimum
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", sorted(DESCENT))
@pytest.mark.parametrize("seed", range(4))
def test_descent_where_gauss_newton_diverges(method, seed):
    graph, truth = synthetic.lesson_arc(n=40, seed=seed)
    rng = np.random.default_rng(seed)
    bad = truth + rng.normal(0, 1.5, truth.shape)
    bad[:, 2] = se2.wrap(bad[:, 2])
    gn = gauss_newton(graph, poses=bad, max_iterations=30)
    climbs = max(h.new_cost / h.cost for h in gn.history) > 1.0
    r = DESCENT[method](graph, poses=bad)
    assert_descent(r)
    assert r.converged and r.cost < r.initial_cost
    if climbs:
        assert any(not h.accepted for h in r.history)
    # At a minimum: the gradient is small next to the one at the start, and it is what the result says.
    _, g, _ = L.normal_equations(graph, r.poses, fixed=(0,))
    _, g0, _ = L.normal_equations(graph, bad, fixed=(0,))
    assert r.gradient_norm == pytest.approx(np.abs(g).max(), rel=1e-6, abs=1e-12)
    assert r.gradient_norm <= 1e-5 * np.abs(g0).max()


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(DESCENT))
def test_descent_on_m3500_with_heavy_heading_noise_from_odometry(method):
    graph = load_variant("m3500_h020")
    gn = gauss_newton(graph, max_iterations=30)
    assert not gn.converged or gn.cost > 1e6  # GN diverges here
    r = DESCENT[method](graph)
    assert_descent(r)
    assert r.converged and r.cost < 1e-3 * r.initial_cost
    assert r.gradient_norm <= 1e-6 * r.cost


def test_heading_noise_variant_is_seeded_and_adds_the_variance():
    g, _ = synthetic.manhattan_world(200, seed=1)
    a, b = with_heading_noise(g, 0.2, 5), with_heading_noise(g, 0.2, 5)
    np.testing.assert_array_equal(a.z, b.z)
    d = se2.wrap(a.z[:, 2] - g.z[:, 2])
    assert 0.15 < d.std() < 0.25 and np.array_equal(a.z[:, :2], g.z[:, :2])
    cov = np.linalg.inv(a.info)
    np.testing.assert_allclose(cov[:, 2, 2], np.linalg.inv(g.info)[:, 2, 2] + 0.04, rtol=1e-12)
    np.testing.assert_allclose(a.poses, synthetic.odometry_chain(a.z[: g.n_poses - 1]), atol=1e-9)
    assert not np.array_equal(with_heading_noise(g, 0.2, 6).z, a.z)


# --------------------------------------------------------------------------------------------------
# Powell's dogleg step
# --------------------------------------------------------------------------------------------------


def _spd(n: int, seed: int):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    return A @ A.T + 0.1 * np.eye(n), rng.normal(size=n)


@pytest.mark.parametrize("seed", range(5))
def test_dogleg_step_follows_the_path_and_minimises_the_model_on_it(seed):
    H, g = _spd(6, seed)
    h_gn = -np.linalg.solve(H, g)
    h_sd = cauchy_point(g, H @ g)
    # The Cauchy point minimises the model along -g.
    model = lambda h: 2 * g @ h + h @ H @ h  # noqa: E731
    for t in (0.9, 1.1):
        assert model(h_sd) <= model(t * h_sd)
    assert dogleg_step(h_gn, h_sd, 2 * np.linalg.norm(h_gn)) == (pytest.approx(h_gn), "gauss_newton")
    r = 0.5 * np.linalg.norm(h_sd)
    h, kind = dogleg_step(h_gn, h_sd, r)
    assert kind == "steepest_descent" and np.linalg.norm(h) == pytest.approx(r)
    np.testing.assert_allclose(h / np.linalg.norm(h), -g / np.linalg.norm(g))
    lo, hi = np.linalg.norm(h_sd), np.linalg.norm(h_gn)
    if lo < hi:
        r = 0.5 * (lo + hi)
        h, kind = dogleg_step(h_gn, h_sd, r)
        assert kind == "dogleg" and np.linalg.norm(h) == pytest.approx(r, rel=1e-12)
        beta = (h - h_sd) @ (h_gn - h_sd) / ((h_gn - h_sd) @ (h_gn - h_sd))
        np.testing.assert_allclose(h, h_sd + beta * (h_gn - h_sd), atol=1e-12)
        assert 0 <= beta <= 1
        # The model decreases along the dogleg path (Powell): the step beats the Cauchy point.
        assert model(h) <= model(h_sd) + 1e-12


def test_dogleg_reuses_the_factorization_after_a_rejected_step():
    graph, truth = synthetic.lesson_arc(n=40, seed=2)
    bad = truth + np.random.default_rng(2).normal(0, 1.5, truth.shape)
    r = dogleg(graph, poses=bad, lookahead=0)
    rejected = sum(not h.accepted for h in r.history)
    assert rejected >= 1 and r.solves == len(r.history) - rejected and r.iterations == len(r.history) - rejected
    radii = [h.radius for h in r.history]
    for a, b, h in zip(radii, radii[1:], r.history, strict=False):
        if not h.accepted:
            assert b < a  # a rejected step only shrinks the radius


def test_dogleg_refuses_no_gauge():
    with pytest.raises(ValueError, match="no gauge fix"):
        dogleg(synthetic.lesson_arc()[0], gauge="none")


# --------------------------------------------------------------------------------------------------
# solve(init="auto")
# --------------------------------------------------------------------------------------------------


@needs_data
def test_auto_solve_reaches_912_on_m3500a_and_the_best_on_the_variants():
    r = auto.solve(datasets.load("m3500a"))
    assert r.cost <= 912.2 and r.init_name in auto.AUTO_INITS
    for name in ("m3500_h010", "m3500_h020"):
        graph = load_variant(name)
        best = auto.solve(graph)
        for init in ("file", "orientation_first", "chordal"):
            for fn in (gauss_newton, levenberg_marquardt):
                other = fn(graph, init=init)
                assert best.cost <= other.cost * (1 + 1e-9) or not np.isfinite(other.cost), (init, other.summary())


def test_auto_runs_each_start_and_keeps_the_lowest():
    graph, _ = synthetic.manhattan_world(300, seed=3, noise_xy=0.05, noise_theta=0.05)
    runs = auto.solve_from_each(graph)
    assert [r.init_name for r in runs][:2] == list(auto.AUTO_INITS)
    best = auto.solve(graph)
    assert best.cost == min(r.cost for r in runs)
    assert best.solves == sum(r.solves for r in runs)
    one = auto.solve(graph, init="file", method="gauss_newton")
    assert one.init_name == "file" and one.method == "gauss_newton"
    for other in ("newton", "gn", "lm"):  # one vocabulary: result.method's
        with pytest.raises(ValueError, match="unknown method"):
            auto.solve(graph, method=other)


@pytest.mark.parametrize("method", sorted(DESCENT))
@pytest.mark.parametrize("options", [{"gauge": "prior"}, {"error": "logmap"}, {"anchor": [3, 17]},
                                     {"gauge": "prior", "prior_info": 1e4 * np.eye(3), "error": "logmap"}])
def test_descent_methods_take_the_objective_options(method, options):
    graph, _ = synthetic.lesson_arc()
    gn = gauss_newton(graph, **options)
    r = DESCENT[method](graph, **options)
    assert r.converged and abs(r.cost - gn.cost) <= 1e-9 * gn.cost
    assert r.problem.error == gn.problem.error and r.problem.gauge == gn.problem.gauge
    np.testing.assert_allclose(r.poses, gn.poses, atol=1e-7)
