"""Exercise 12's judges: the reference answers pass, each classic slip fails with its own hint, on several seeds."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_not_written, judged

from posegraph_lesson import se2
from posegraph_lesson.exercises import ex12_manifold_jacobians as ex

TASKS, result, hints = judged(ex.EXERCISE)


def exp_with(kind):
    def exp_se2(v):
        vx, vy, w = np.asarray(v, dtype=float)
        if kind == "chart":
            return np.array([vx, vy, w])
        if kind == "rotate":
            return np.r_[se2.rot(w) @ [vx, vy], w]
        if kind == "halfway":
            return np.r_[se2.rot(0.5 * w) @ [vx, vy], w]
        if abs(w) < 1e-6 and kind != "naive":
            a, b = 1.0 - w * w / 6.0, w / 2.0
        else:
            with np.errstate(invalid="ignore", divide="ignore"):  # the naive slip divides by w = 0
                a, b = np.sin(w) / w, (1.0 - np.cos(w)) / w
        V = np.array([[a, -b], [b, a]])
        return np.r_[(V.T if kind == "transpose" else V) @ [vx, vy], w]
    return exp_se2


def local_with(kind):
    def local_jacobians(xi, xj, z):
        A, B = se2.between_jacobians(xi, xj, z)
        Mi, Mj = se2.retract_jacobian(xi[2]), se2.retract_jacobian(xj[2])
        if kind == "global":
            return A, B
        if kind == "transpose":
            return A @ Mi.T, B @ Mj.T
        if kind == "left":
            return ex._left_fd(xi, xj, z)
        if kind == "own_frame_only":  # A rotated, B left global
            return A @ Mi, B
        return A @ Mi, B @ Mj
    return local_jacobians


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_reference_answers_score_full_marks(seed):
    assert result("exp_se2", exp_with("right"), seed).points == 1
    assert result("local_jacobians", local_with("right"), seed).points == 2


@pytest.mark.parametrize("seed", [0, 1])
def test_exp_slips_score_nothing_with_their_hint(seed):
    assert "first-order part" in hints("exp_se2", exp_with("chart"), seed)
    assert "transposed" in hints("exp_se2", exp_with("transpose"), seed)
    assert "straight along the final heading" in hints("exp_se2", exp_with("rotate"), seed)
    assert "chord is shorter" in hints("exp_se2", exp_with("halfway"), seed)
    assert "NaN" in hints("exp_se2", exp_with("naive"), seed)  # sin(w) / w at w = 0


@pytest.mark.parametrize("seed", [0, 1])
def test_local_slips_score_nothing_with_their_hint(seed):
    assert "global Jacobians" in hints("local_jacobians", local_with("global"), seed)
    assert "not by M^T" in hints("local_jacobians", local_with("transpose"), seed)
    assert "on the left" in hints("local_jacobians", local_with("left"), seed)
    assert "global Jacobians" in hints("local_jacobians", local_with("own_frame_only"), seed)


@pytest.mark.parametrize(("task", "stub"), [
    ("exp_se2", lambda v: np.zeros(3)), ("local_jacobians", lambda xi, xj, z: (np.zeros((3, 3)), np.zeros((3, 3))))])
def test_untouched_stub_is_not_written_yet(task, stub):
    assert_not_written(result(task, stub, 0))
