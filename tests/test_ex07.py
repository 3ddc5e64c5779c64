"""Exercise 7's judges: the reference answers pass, the classic slips (swapped kernels, no weights,
weights outside Omega) fail, on several seeds."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from posegraph_lesson import linearize
from posegraph_lesson.core.graph import PoseGraph
from posegraph_lesson.exercises import ex07_robust_kernels as ex
from posegraph_lesson.exercises.judging import evaluate, run_cases

TASKS = {t.name: t for t in ex.EXERCISE.tasks}


def huber(s, c):
    s = np.asarray(s, dtype=float)
    r = np.sqrt(s)
    return np.where(r <= c, 1.0, c / np.where(r <= c, 1.0, r))


def cauchy(s, c):
    s = np.asarray(s, dtype=float)
    return c * c / (c * c + s)


def step_with(weight):
    def irls_step(graph, poses, c):
        e = linearize.residuals(graph, poses)
        s = np.einsum("mi,mij,mj->m", e, graph.info, e)
        w = weight(s, c)
        scaled = PoseGraph(poses, graph.i, graph.j, graph.z, graph.info * w[:, None, None])
        H, g, _ = linearize.normal_equations(scaled, poses, fixed=[0])
        return linearize.apply_increment(poses, spla.spsolve(H.tocsc(), -g), [0])
    return irls_step


def points(task: str, fn, seed: int) -> int:
    cases = TASKS[task].make_cases(np.random.default_rng(seed))
    return evaluate(TASKS[task], cases, run_cases(fn, cases, TASKS[task].n_out)).points


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reference_answers_score_full_marks(seed):
    assert points("huber_weight", huber, seed) == 1
    assert points("cauchy_weight", cauchy, seed) == 1
    assert points("irls_step", step_with(cauchy), seed) == 2


@pytest.mark.parametrize("seed", [0, 1])
def test_classic_slips_score_nothing(seed):
    assert points("huber_weight", cauchy, seed) == 0
    assert points("cauchy_weight", huber, seed) == 0
    assert points("huber_weight", lambda s, c: huber(s, 1.0), seed) == 0  # the scale ignored
    assert points("cauchy_weight", lambda s, c: 1.0 / (1.0 + np.asarray(s) / c), seed) == 0  # c, not c^2
    assert points("irls_step", step_with(lambda s, c: np.ones_like(s)), seed) == 0  # plain least squares
    assert points("irls_step", step_with(huber), seed) == 0  # another kernel
