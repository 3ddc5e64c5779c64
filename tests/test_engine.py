"""Tests of the one iteration loop (posegraph_lesson.optimize.engine) that the three solvers share.

What an iteration is (a linearization and the steps it tries), that ``max_iterations`` caps those in
every method without changing the path, how the linear solves are counted, what the records say,
and the one vocabulary of method names.
"""

from __future__ import annotations

from dataclasses import astuple

import numpy as np
import pytest

from posegraph_lesson import auto, cli, dogleg, gauss_newton, levenberg_marquardt, synthetic
from posegraph_lesson.optimize.engine import gain_ratio
from posegraph_lesson.optimize.problem import Problem
from posegraph_lesson.optimize.result import METHODS, best_run, history_lines

SOLVERS = {"gauss_newton": gauss_newton, "levenberg_marquardt": levenberg_marquardt, "dogleg": dogleg}


def hard_start(seed: int = 1):
    """The lesson's arc from a noisy guess: LM and dogleg reject steps there, Gauss-Newton wanders."""
    graph, truth = synthetic.lesson_arc(n=40, seed=seed)
    return graph, truth + np.random.default_rng(seed).normal(0, 1.5, truth.shape)


def test_the_method_names_are_one_vocabulary():
    assert tuple(SOLVERS) == METHODS == tuple(auto.SOLVERS) == tuple(cli.METHOD_NAMES)
    graph, _ = synthetic.lesson_arc(n=10)
    for name, fn in SOLVERS.items():
        assert fn(graph).method == name
        assert auto.solve(graph, init="file", method=name).method == name


def records(history) -> list[tuple]:
    return [astuple(h) for h in history]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("lookahead", [2, 0])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_max_iterations_caps_iterations_and_keeps_the_path(method, lookahead, seed):
    """A capped run is the first k iterations of the free run, record for record; each ends in a kept step."""
    graph, start = hard_start(seed)
    options = {} if method == "gauss_newton" else {"lookahead": lookahead}
    free = SOLVERS[method](graph, poses=start, max_iterations=200, **options)
    assert free.iterations >= 4 and len(free.history) >= free.iterations
    for k in (1, 3, free.iterations - 1):
        capped = SOLVERS[method](graph, poses=start, max_iterations=k, **options)
        assert capped.iterations == k and capped.stop_reason == "max_iterations"
        assert {h.iteration for h in capped.history} == set(range(k))
        np.testing.assert_equal(records(capped.history), records(h for h in free.history if h.iteration < k))
        # An iteration ends with the step it keeps: k kept steps.
        assert sum(h.accepted for h in capped.history) == k
        kept = [h for h in capped.history if h.accepted]
        np.testing.assert_array_equal(capped.costs(), [free.history[0].cost] + [h.new_cost for h in kept])
        assert capped.solves >= k


def test_descent_methods_reject_steps_inside_one_iteration():
    """On the hard start LM and dogleg try more steps than they make iterations; Gauss-Newton never does."""
    graph, start = hard_start()
    for method, fn in SOLVERS.items():
        r = fn(graph, poses=start, max_iterations=200)
        if method == "gauss_newton":
            assert len(r.history) == r.iterations == r.solves
        else:
            assert len(r.history) > r.iterations


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_linear_solves_are_counted(seed):
    """LM: one solve per step tried. Dogleg: one per point it linearizes at, plus one per lookahead step."""
    graph, start = hard_start(seed)
    lm = levenberg_marquardt(graph, poses=start)
    assert lm.solves == len(lm.history)
    dl = dogleg(graph, poses=start)
    lookahead_steps = sum(1 for h in dl.history if np.isnan(h.radius))
    assert dl.solves == dl.iterations + lookahead_steps <= len(dl.history)
    if seed == 1:  # here dogleg rejects steps of its own too, and solves again only at a new point
        assert dl.solves < len(dl.history)
    capped = dogleg(graph, poses=start, max_iterations=5)  # the summary's counts are exact at the cap
    assert f"in 5 iterations, {capped.solves} linear solves (stopped: max_iterations)" in capped.summary()


def test_the_records_say_lambda_and_radius_apart():
    graph, start = hard_start()
    gn = gauss_newton(graph, poses=start, max_iterations=5)
    assert all(h.lam == 0.0 and np.isnan(h.radius) for h in gn.history)
    lm = levenberg_marquardt(graph, poses=start)
    assert all(np.isnan(h.radius) for h in lm.history)
    assert {h.lam == 0.0 for h in lm.history} == {True, False}  # Gauss-Newton trials and damped steps
    dl = dogleg(graph, poses=start)
    own = [h for h in dl.history if not np.isnan(h.radius)]
    assert own and all(h.radius > 0 for h in own)
    # lam = 0 marks the undamped Gauss-Newton step (it fits the radius), nan the steps along the gradient.
    assert all(h.lam == 0.0 or np.isnan(h.lam) for h in dl.history)
    assert any(np.isnan(h.lam) for h in dl.history)


def test_the_gain_ratio_is_recorded_alike():
    """Where the model predicts no decrease every method records -inf (never nan)."""
    assert gain_ratio(2.0, 1.0, 0.0) == -np.inf and gain_ratio(2.0, 1.0, -1.0) == -np.inf
    assert gain_ratio(2.0, 1.0, 2.0) == 0.5
    graph, start = hard_start()
    for fn in SOLVERS.values():
        assert not any(np.isnan(h.gain_ratio) for h in fn(graph, poses=start, max_iterations=30).history)


def test_lookahead_and_gauss_newton_trials_are_separate_options():
    graph, start = hard_start(1)
    # Dogleg without the lookahead still takes the Gauss-Newton step wherever it fits the radius.
    dl = dogleg(graph, poses=start, lookahead=0)
    assert any(h.lam == 0.0 for h in dl.history) and not any(np.isnan(h.radius) for h in dl.history)
    # LM: lookahead=0 keeps the trials, try_gauss_newton=False drops them.
    assert any(h.lam == 0.0 for h in levenberg_marquardt(graph, poses=start, lookahead=0).history)
    assert not any(h.lam == 0.0 for h in levenberg_marquardt(graph, poses=start, try_gauss_newton=False).history)


def test_verbose_prints_the_records(capsys):
    graph, start = hard_start()
    for method, fn in SOLVERS.items():
        r = fn(graph, poses=start, max_iterations=6, verbose=True)
        printed = capsys.readouterr().out.splitlines()
        assert printed == history_lines(r) and len(printed) == len(r.history)
        assert [int(line[5:7]) for line in printed] == [h.iteration for h in r.history]
        word = {"gauss_newton": None, "levenberg_marquardt": "lambda=", "dogleg": "radius="}[method]
        assert all((word in line) if word else ("=" not in line.split("|dx|=")[1]) for line in printed)


def test_zero_iterations_return_the_start():
    graph, start = hard_start()
    for fn in SOLVERS.values():
        r = fn(graph, poses=start, max_iterations=0)
        assert r.iterations == r.solves == 0 and not r.history and r.stop_reason == "max_iterations"
        np.testing.assert_array_equal(r.poses, start)
        assert r.cost == r.initial_cost and r.costs().tolist() == [r.initial_cost]


def test_problem_names_its_guess_and_holds_its_poses():
    graph, start = hard_start()
    p = Problem.build(graph, poses=start)
    assert p.init_name == "given" and not hasattr(p, "init") and not hasattr(p, "initial")
    np.testing.assert_array_equal(p.initial_poses, start)
    assert levenberg_marquardt(problem=p).init_name == "given"


def test_unknown_or_doubled_options_are_refused():
    graph, _ = synthetic.lesson_arc(n=10)
    with pytest.raises(TypeError, match="unknown option 'gauge_fix'"):
        gauss_newton(graph, gauge_fix="anchor")
    p = Problem.build(graph)
    with pytest.raises(ValueError, match="do not pass error"):
        dogleg(problem=p, error="logmap")
    assert dogleg(problem=p, error="lesson").cost == dogleg(graph).cost  # a default restated is fine


def test_best_run_puts_nan_last():
    graph, _ = synthetic.lesson_arc(n=10)
    a, b, c = (gauss_newton(graph, max_iterations=k) for k in (1, 5, 2))
    c.cost = float("nan")
    assert best_run([c, a, b]) is b and best_run([a]) is a
