"""Tests of posegraph_lesson.optimize.solvers: Gauss-Newton and Levenberg-Marquardt.

The real maps must reach their best known optima from each file's own initial guess;
the lesson's synthetic arc must converge as the lesson says; the gauge, weighting and stopping
behaviour are checked on small synthetic graphs.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import needs_data

from posegraph_lesson import SolverResult, datasets, gauss_newton, levenberg_marquardt, linalg, se2, synthetic
from posegraph_lesson import linearize as L
from posegraph_lesson.core.datasets import OPTIMA
from posegraph_lesson.core.graph import PoseGraph
from posegraph_lesson.optimize.problem import Problem

SOLVERS = {"gn": gauss_newton, "lm": levenberg_marquardt}
STOP_REASONS = {"step", "cost", "rate", "max_iterations", "lambda", "diverged"}
LOG_LINE = re.compile(r"^iter=\d\d chi2=\S+ \|dx\|=\S+")


@pytest.fixture(scope="module")
def arc():
    return synthetic.lesson_arc()


def two_arcs() -> PoseGraph:
    """Two copies of the lesson's arc with no edge between them: two connected pieces."""
    g, _ = synthetic.lesson_arc(n=10)
    n = g.n_poses
    return PoseGraph(
        np.r_[g.poses, g.poses + [5.0, 0.0, 0.0]], np.r_[g.i, g.i + n], np.r_[g.j, g.j + n],
        np.r_[g.z, g.z], np.r_[g.info, g.info], name="two arcs",
    )


def assert_lm_monotone(result: SolverResult) -> None:
    """A descent method keeps a point only if F falls: the held estimate's F never rises.

    Records of a Gauss-Newton lookahead start from points above the held F (that is what a
    lookahead is); every kept point is below the one kept before it.
    """
    held = result.costs()
    assert np.all(np.diff(held) <= 0.0)
    accepted = [result.history[0].cost] + [h.new_cost for h in result.history if h.accepted]
    assert np.all(np.diff(accepted) < 0.0)
    assert held[-1] == accepted[-1]
    for h in result.history:
        if h.accepted:
            assert h.new_cost < h.cost


def assert_valid_result(result: SolverResult, graph: PoseGraph) -> None:
    assert result.poses.shape == graph.poses.shape
    assert np.all(np.isfinite(result.poses))
    assert np.all((result.poses[:, 2] > -np.pi) & (result.poses[:, 2] <= np.pi))
    assert result.stop_reason in STOP_REASONS
    # Each iteration holds the steps it tried: the records' iterations run 0, 1, ... without a gap.
    its = [h.iteration for h in result.history]
    assert sorted(set(its)) == list(range(result.iterations)) and its == sorted(its)
    if result.method != "dogleg":  # one linear solve per step tried (dogleg reuses its factorization)
        assert result.solves == len(result.history)
    assert abs(result.cost - L.cost(graph, result.poses)) <= 1e-12 * max(result.cost, 1.0)
    assert abs(result.initial_cost - L.cost(graph)) <= 1e-12 * result.initial_cost
    assert result.costs().shape == (result.iterations + 1,)


# --------------------------------------------------------------------------------------------------
# Real maps: the best known optima
# --------------------------------------------------------------------------------------------------


@needs_data
class TestRealMaps:
    """Both solvers reach the optimum of every real map from the file's own guess (about 20 s of CPU)."""

    @pytest.mark.parametrize("method", ["gn", "lm"])
    @pytest.mark.parametrize("name", sorted(OPTIMA))
    def test_reaches_the_optimum(self, name, method):
        graph = datasets.load(name)
        result = SOLVERS[method](graph)
        assert_valid_result(result, graph)
        assert result.converged, result.summary()
        assert abs(result.cost - OPTIMA[name]) <= 1e-6 * OPTIMA[name], result.summary()
        # The anchor (the file's FIX pose, else pose 0) did not move.
        anchor = graph.fixed if len(graph.fixed) else [0]
        np.testing.assert_array_equal(result.poses[anchor], graph.poses[anchor])
        if method == "lm":
            assert_lm_monotone(result)

    @pytest.mark.parametrize("name", ["intel", "m3500", "csail"])
    def test_gauss_newton_with_superlu(self, name):
        """The SciPy-only linear solver (what a fresh `make test` without extras uses) reaches the optima too."""
        result = gauss_newton(datasets.load(name), linear_solver="splu")
        assert abs(result.cost - OPTIMA[name]) <= 1e-6 * OPTIMA[name], result.summary()

    def test_gauss_newton_climbs_first_on_intel(self):
        """The lesson's warning, seen on intel: the first GN step raises F (30x), GN still converges."""
        result = gauss_newton(datasets.load("intel"))
        h0 = result.history[0]
        assert h0.new_cost > 10 * h0.cost
        assert abs(result.cost - OPTIMA["intel"]) <= 1e-6 * OPTIMA["intel"]


# --------------------------------------------------------------------------------------------------
# The lesson's synthetic arc
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["gn", "lm"])
def test_lesson_arc_converges_as_the_lesson_says(arc, method):
    graph, truth = arc
    result = SOLVERS[method](graph)
    assert_valid_result(result, graph)
    assert result.stop_reason in ("step", "cost", "rate")
    assert result.iterations <= (6 if method == "gn" else 10)
    costs = result.costs()
    # chi2 falls by orders of magnitude in the first step, then settles at its minimum.
    assert costs[1] < costs[0] / 50
    assert abs(costs[2] - result.cost) <= 1e-2 * result.cost
    # The minimum is below the cost at the truth (the noisy measurements are fitted, not the truth).
    assert result.cost < L.cost(graph, truth)
    # Gradient zero at the minimum.
    _, g, _ = L.normal_equations(graph, result.poses, fixed=(0,))
    _, g0, _ = L.normal_equations(graph, graph.poses, fixed=(0,))
    assert np.linalg.norm(g) <= 1e-6 * np.linalg.norm(g0)


def test_gauss_newton_lesson_arc_chi2_log(arc, capsys):
    graph, _ = arc
    result = gauss_newton(graph, verbose=True)
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == result.iterations
    assert all(LOG_LINE.match(line) for line in lines), lines
    assert lines[0].startswith("iter=00 chi2=395.08")  # F at the odometry guess of the lesson's run
    chi2 = [float(re.search(r"chi2=(\S+)", line).group(1)) for line in lines]
    np.testing.assert_allclose(chi2, [h.cost for h in result.history], rtol=1e-6)


def test_levenberg_marquardt_verbose_and_silent(arc, capsys):
    graph, _ = arc
    levenberg_marquardt(graph)
    gauss_newton(graph)
    assert capsys.readouterr().out == ""  # silent by default
    result = levenberg_marquardt(graph, verbose=True)
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == result.iterations
    assert all(LOG_LINE.match(line) and "lambda=" in line for line in lines), lines


def test_lm_cost_monotone_on_a_hard_start(arc):
    """From a scrambled guess GN's F rises at some step; LM rejects such steps and F never rises."""
    graph, truth = arc
    rng = np.random.default_rng(4)
    bad = truth + rng.normal(0, 1.0, truth.shape)
    result = levenberg_marquardt(graph, poses=bad)
    assert_lm_monotone(result)
    assert sum(not h.accepted for h in result.history) >= 3  # the case really exercises rejections
    assert result.cost < result.initial_cost
    gn = gauss_newton(graph, poses=bad)
    assert max(h.new_cost / h.cost for h in gn.history) > 1.0  # GN alone climbs here


# --------------------------------------------------------------------------------------------------
# Gauge
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["gn", "lm"])
def test_prior_gauge_reaches_the_same_F_as_the_anchor(arc, method):
    graph, _ = arc
    anchored = SOLVERS[method](graph)
    prior = SOLVERS[method](graph, gauge="prior")
    assert abs(prior.cost - anchored.cost) <= 1e-8 * anchored.cost
    # The relative geometry is the same: every residual agrees.
    np.testing.assert_allclose(L.residuals(graph, prior.poses), L.residuals(graph, anchored.poses), atol=1e-7)
    strong = SOLVERS[method](graph, gauge="prior", prior_info=1e6 * np.eye(3))
    assert abs(strong.cost - anchored.cost) <= 1e-8 * anchored.cost


@pytest.mark.parametrize("method", ["gn", "lm"])
def test_disconnected_graph_names_the_pieces(method):
    graph = two_arcs()
    with pytest.raises(ValueError, match=r"falls into 2 disconnected pieces"):
        SOLVERS[method](graph)
    with pytest.raises(ValueError, match=r"falls into 2 disconnected pieces"):
        SOLVERS[method](graph, gauge="prior")
    # One anchor per piece fixes it.
    result = SOLVERS[method](graph, anchor=[0, 10])
    assert result.converged


def test_three_pieces_counted():
    g, _ = synthetic.lesson_arc(n=6)
    n = g.n_poses
    graph = PoseGraph(
        np.r_[g.poses, g.poses, np.zeros((1, 3))], np.r_[g.i, g.i + n], np.r_[g.j, g.j + n],
        np.r_[g.z, g.z], np.r_[g.info, g.info],
    )  # two arcs and an isolated pose
    with pytest.raises(ValueError, match=r"falls into 3 disconnected pieces and 2 of them"):
        gauss_newton(graph)


def test_gauss_newton_refuses_no_gauge(arc):
    with pytest.raises(ValueError, match="no gauge fix"):
        gauss_newton(arc[0], gauge="none")


def test_unknown_gauge_raises(arc):
    for fn in SOLVERS.values():
        with pytest.raises(ValueError, match="unknown gauge"):
            fn(arc[0], gauge="free")


def test_levenberg_marquardt_runs_without_gauge(arc):
    graph, _ = arc
    free = levenberg_marquardt(graph, gauge="none")
    anchored = levenberg_marquardt(graph)
    assert_valid_result(free, graph)
    assert free.converged
    assert abs(free.cost - anchored.cost) <= 1e-6 * anchored.cost


def test_fix_pose_of_the_file_is_respected(arc):
    graph = arc[0].copy()
    graph.fixed = np.array([12])
    for fn in SOLVERS.values():
        result = fn(graph)
        np.testing.assert_array_equal(result.poses[12], graph.poses[12])
        assert not np.allclose(result.poses[0], graph.poses[0])  # pose 0 is free now
        assert abs(result.cost - gauss_newton(arc[0]).cost) <= 1e-8 * result.cost


def test_explicit_anchors_are_respected(arc):
    graph, _ = arc
    for fn in SOLVERS.values():
        result = fn(graph, anchor=[3, 20])
        np.testing.assert_array_equal(result.poses[[3, 20]], graph.poses[[3, 20]])
        assert result.converged
    with pytest.raises(ValueError, match="outside"):
        gauss_newton(graph, anchor=99)


# --------------------------------------------------------------------------------------------------
# Weights
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["gn", "lm"])
def test_scaling_every_omega_keeps_the_minimizer(arc, method):
    graph, _ = arc
    base = SOLVERS[method](graph)
    for c in (1e-3, 37.0):
        scaled = graph.copy()
        scaled.info = c * graph.info
        result = SOLVERS[method](scaled)
        np.testing.assert_allclose(result.poses[:, :2], base.poses[:, :2], atol=1e-7)
        np.testing.assert_allclose(se2.wrap(result.poses[:, 2] - base.poses[:, 2]), 0.0, atol=1e-8)
        assert abs(result.cost - c * base.cost) <= 1e-6 * c * base.cost


@pytest.mark.parametrize("method", ["gn", "lm"])
def test_raising_one_weight_pulls_toward_its_measurement(arc, method):
    """The loop closure (the last edge) weighted 100x more: its residual shrinks, the others grow."""
    graph, _ = arc
    k = graph.n_edges - 1
    base = SOLVERS[method](graph)
    heavy = graph.copy()
    heavy.info[k] *= 100.0
    result = SOLVERS[method](heavy)
    e_base = L.residuals(graph, base.poses)
    e_heavy = L.residuals(graph, result.poses)

    def weighted(e, m):
        return float(e[m] @ graph.info[m] @ e[m])

    assert weighted(e_heavy, k) < 0.5 * weighted(e_base, k)
    others = [m for m in range(graph.n_edges) if m != k]
    assert sum(weighted(e_heavy, m) for m in others) > sum(weighted(e_base, m) for m in others)
    # The original objective can only be worse at the re-weighted minimizer.
    assert L.cost(graph, result.poses) >= base.cost


# --------------------------------------------------------------------------------------------------
# Error models, options, stopping
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["gn", "lm"])
def test_logmap_error_reaches_a_cost_near_the_lessons(arc, method):
    graph, _ = arc
    lesson = SOLVERS[method](graph)
    logmap = SOLVERS[method](graph, error="logmap")
    assert logmap.converged
    assert abs(logmap.cost - L.cost(graph, logmap.poses, error="logmap")) <= 1e-12 * logmap.cost
    assert abs(logmap.cost - lesson.cost) <= 1e-4 * lesson.cost
    assert abs(L.cost(graph, logmap.poses) - lesson.cost) <= 1e-4 * lesson.cost


def test_iteration_cap(arc):
    graph, _ = arc
    for fn in SOLVERS.values():
        result = fn(graph, max_iterations=1)
        assert result.stop_reason == "max_iterations"
        assert result.iterations == 1
        assert not result.converged


@pytest.mark.parametrize("solver", ["splu", "spsolve", "dense", "qdldl", "cholmod"])
def test_linear_solvers_agree(arc, solver):
    if solver not in linalg.available_solvers():
        pytest.skip(f"{solver}'s package is not installed")
    graph, _ = arc
    ref = gauss_newton(graph)
    result = gauss_newton(graph, linear_solver=solver)
    assert abs(result.cost - ref.cost) <= 1e-9 * ref.cost
    np.testing.assert_allclose(result.poses, ref.poses, atol=1e-8)


def test_identity_damping_runs(arc):
    result = levenberg_marquardt(arc[0], damping="identity")
    assert result.converged
    assert abs(result.cost - gauss_newton(arc[0]).cost) <= 1e-6 * result.cost
    with pytest.raises(ValueError, match="unknown damping"):
        levenberg_marquardt(arc[0], damping="trust")


def test_bad_initial_guess_raises(arc):
    graph, _ = arc
    with pytest.raises(ValueError, match="shape"):
        gauss_newton(graph, poses=np.zeros((3, 3)))
    bad = graph.poses.copy()
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        levenberg_marquardt(graph, poses=bad)


def test_explicit_initial_guess_and_input_untouched(arc):
    graph, truth = arc
    before = graph.poses.copy()
    result = gauss_newton(graph, poses=truth)
    np.testing.assert_array_equal(graph.poses, before)
    assert abs(result.initial_cost - L.cost(graph, truth)) <= 1e-12 * result.initial_cost
    assert abs(result.cost - gauss_newton(graph).cost) <= 1e-8 * result.cost


def test_result_summary_and_history_fields(arc):
    result = levenberg_marquardt(arc[0])
    assert result.method == "levenberg_marquardt"
    assert "levenberg_marquardt" in result.summary() and result.stop_reason in result.summary()
    h = result.history[0]
    assert h.iteration == 0 and h.lam == 0.0 and h.step_norm > 0 and np.isfinite(h.gain_ratio)  # GN tried first
    assert levenberg_marquardt(arc[0], try_gauss_newton=False).history[0].lam == 1e-5  # classic LM: lambda_init
    assert gauss_newton(arc[0]).history[0].lam == 0.0


# --------------------------------------------------------------------------------------------------
# The rate stopping rule (rate_tol)
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ratio", [1e-4, 0.01, 0.3, 0.7])
def test_remaining_decrease_sums_a_geometric_tail(ratio):
    """For decreases d, d c, d c^2, ... the estimate after two of them is the sum of all that follow."""
    from posegraph_lesson.optimize.solvers import remaining_decrease

    d0 = 1e-3
    tail = sum(d0 * ratio ** k for k in range(2, 400))
    assert remaining_decrease(d0, d0 * ratio) == pytest.approx(tail, rel=1e-9)


def test_remaining_decrease_is_infinite_without_two_shrinking_decreases():
    from posegraph_lesson.optimize.solvers import remaining_decrease

    assert remaining_decrease(np.inf, 1e-9) == np.inf  # no previous Gauss-Newton step
    assert remaining_decrease(1e-6, 1e-6) == np.inf  # not shrinking
    assert remaining_decrease(1e-6, 2e-6) == np.inf
    assert remaining_decrease(1e-6, np.inf) == np.inf


@pytest.mark.parametrize("method", ["gn", "lm"])
@pytest.mark.parametrize("seed", range(6))
def test_rate_rule_stops_at_the_tight_optimum_with_fewer_solves(method, seed):
    """On random worlds, stopping by rate ends within 1e-9 (relative) of a run to cost_tol=1e-14, sooner."""
    graph, _ = synthetic.manhattan_world(400 + 150 * seed, seed=seed, noise_xy=0.05, noise_theta=0.02)
    poses = synthetic.odometry_chain(graph.z[: graph.n_poses - 1])
    fast = SOLVERS[method](graph, poses=poses)
    tight = SOLVERS[method](graph, poses=poses, rate_tol=0.0, cost_tol=1e-14)
    assert tight.converged and fast.converged
    assert abs(fast.cost - tight.cost) <= 1e-9 * tight.cost, (fast.summary(), tight.summary())
    assert fast.iterations <= tight.iterations
    if fast.stop_reason == "rate":
        assert fast.iterations < tight.iterations


def test_rate_rule_needs_gauss_newton_steps(arc):
    """Classic LM (damped steps only) never stops by rate: a damped step's decrease says nothing of the minimum."""
    result = levenberg_marquardt(arc[0], try_gauss_newton=False)
    assert result.converged and result.stop_reason != "rate"
    assert all(h.lam > 0 for h in result.history)


@needs_data
@pytest.mark.parametrize("name", ["m3500", "city10000", "csail"])
def test_rate_rule_saves_the_confirming_solves_on_real_maps(name):
    graph = datasets.load(name)
    fast = levenberg_marquardt(graph)
    slow = levenberg_marquardt(graph, rate_tol=0.0)
    assert fast.stop_reason == "rate" and fast.iterations < slow.iterations
    assert abs(fast.cost - OPTIMA[name]) <= 1e-8 * OPTIMA[name]


# --------------------------------------------------------------------------------------------------
# The result carries its problem
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["gn", "lm"])
def test_result_carries_the_problem_it_solved(arc, method):
    graph, truth = arc
    result = SOLVERS[method](graph, poses=truth, error="logmap", gauge="prior", prior_info=4 * np.eye(3), anchor=2)
    p = result.problem
    assert p.graph is graph and p.error == "logmap" and p.gauge == "prior" and p.anchors.tolist() == [2]
    np.testing.assert_array_equal(p.initial_poses, truth)
    np.testing.assert_array_equal(p.prior_info, 4 * np.eye(3))
    assert result.init_name == "given"
    # The same problem passed back in gives the same run.
    again = SOLVERS[method](problem=p)
    np.testing.assert_array_equal(again.poses, result.poses)
    assert again.problem is p


def test_problem_and_its_options_are_not_given_twice(arc):
    p = Problem.build(arc[0])
    with pytest.raises(ValueError, match="error"):
        gauss_newton(problem=p, error="logmap")
    with pytest.raises(ValueError, match="graph"):
        levenberg_marquardt(synthetic.lesson_arc(n=8)[0], problem=p)
    with pytest.raises(ValueError, match="graph"):
        gauss_newton()
    assert gauss_newton(arc[0], problem=p).problem is p  # the same graph twice is fine


@pytest.mark.parametrize("method", ["gn", "lm"])
def test_gradient_norm_is_the_final_max_gradient(arc, method):
    graph, _ = arc
    result = SOLVERS[method](graph)
    _, g, _ = L.normal_equations(graph, result.poses, fixed=(0,))
    assert result.gradient_norm == pytest.approx(np.abs(g).max(), rel=1e-6, abs=1e-12)
    _, g0, _ = L.normal_equations(graph, graph.poses, fixed=(0,))
    assert result.gradient_norm <= 1e-6 * np.abs(g0).max()
    capped = SOLVERS[method](graph, max_iterations=1)
    assert capped.gradient_norm > 1e3 * result.gradient_norm


def test_damped_step_lives_with_the_solvers():
    from posegraph_lesson import solvers

    graph, _ = synthetic.lesson_arc()
    H, g, _ = L.normal_equations(graph, graph.poses, fixed=(0,))
    for damping in ("identity", "diagonal"):
        D = np.diag(solvers.damping_diagonal(H.diagonal(), damping))
        dense = -np.linalg.solve(H.toarray() + 0.3 * D, g)
        np.testing.assert_allclose(solvers.damped_step(H, g, 0.3, damping), dense, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(solvers.damped_step(H, g, 0.3, damping, linear_solver="splu"), dense,
                                   rtol=1e-9, atol=1e-12)
