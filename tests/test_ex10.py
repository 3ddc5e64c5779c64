"""Exercise 10's judges: the reference answers pass, each classic slip fails with its own hint, on several seeds."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_not_written, judged

from posegraph_lesson.exercises import ex10_stopping_rules as ex

TASKS, result, hints = judged(ex.EXERCISE)
CAP, STEP, COST = ex.CAP, ex.STEP, ex.COST


def step_test(norm):
    return lambda dx, tol: bool(norm(np.ravel(dx)) < tol)


def decrease_test(absolute=False, signed=False, zero=True):
    def small_decrease(F_old, F_new, tol):
        if zero and F_old <= 0.0:
            return True
        change = F_old - F_new if signed else abs(F_old - F_new)
        return bool(change < tol * (1.0 if absolute else F_old))
    return small_decrease


def loop(absolute=False, signed=False, stale=False, before=False, extra=0, count_from_zero=False):
    small_decrease = decrease_test(absolute, signed)

    def run_until_stopped(step, cost, x0, max_iterations, step_tol, cost_tol):
        x = np.array(x0, dtype=float)
        F0 = F = cost(x)
        for k in range(max_iterations + extra):
            dx = step(x)
            x_new = x + dx
            F_new = cost(x_new)
            n = k if count_from_zero else k + 1
            if np.linalg.norm(dx) < step_tol:
                return (x if before else x_new), n, STEP
            if small_decrease(F0 if stale else F, F_new, cost_tol):
                return (x if before else x_new), n, COST
            x, F = x_new, F_new
        return x, max_iterations + extra - (1 if count_from_zero else 0), CAP
    return run_until_stopped


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_reference_answers_score_full_marks(seed):
    assert result("small_step", step_test(np.linalg.norm), seed).points == 1
    assert result("small_decrease", decrease_test(), seed).points == 1
    assert result("run_until_stopped", loop(), seed).points == 2


@pytest.mark.parametrize("seed", [0, 1])
def test_step_slips_score_nothing_with_their_hint(seed):
    assert "largest entry" in hints("small_step", step_test(lambda v: np.abs(v).max()), seed)
    assert "||dx||^2" in hints("small_step", step_test(lambda v: v @ v), seed)
    assert "sum of |dx_i|" in hints("small_step", step_test(lambda v: np.abs(v).sum()), seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_decrease_slips_score_nothing_with_their_hint(seed):
    assert "relative" in hints("small_decrease", decrease_test(absolute=True), seed)
    assert "absolute value" in hints("small_decrease", decrease_test(signed=True), seed)
    assert "both 0" in hints("small_decrease", decrease_test(zero=False), seed)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(("slip", "hint"), [
    ({"absolute": True}, "the lesson's test is relative"),
    ({"signed": True}, "takes the absolute value"),
    ({"stale": True}, "the first cost"),
    ({"before": True}, "without keeping the last step"),
    ({"extra": 1}, "one iteration too many"),
    ({"count_from_zero": True}, "one short"),
])
def test_loop_slips_score_nothing_with_their_hint(seed, slip, hint):
    assert hint in hints("run_until_stopped", loop(**slip), seed)


@pytest.mark.parametrize(("task", "stub"), [
    ("small_step", lambda dx, tol: False), ("small_decrease", lambda a, b, tol: False),
    ("run_until_stopped", lambda step, cost, x0, m, st, ct: (np.zeros(len(x0)), 0, 0))])
def test_untouched_stub_is_not_written_yet(task, stub):
    assert_not_written(result(task, stub, 0))
