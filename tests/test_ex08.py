"""Exercise 8 enforces what it states: no inverse function, above all none of all of H (the call tracer's tripwires).

The check cell runs the grader's own tracer (``catalogue.run_check``), so these verdicts are the grader's too.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from posegraph_lesson.exercises.catalogue import run_check

EX = "ex08_schur_complement"


def entries(rows):
    return (3 * np.asarray(rows, dtype=int)[:, None] + np.arange(3)).reshape(-1)


def blocks(H, keep):
    k = entries(keep)
    m = np.setdiff1d(np.arange(H.shape[0]), k)
    return H[np.ix_(k, k)], H[np.ix_(k, m)], H[np.ix_(m, m)]


def schur_by_solve(H, keep):
    A, B, C = blocks(H, keep)
    S = A - B @ np.linalg.solve(C, B.T) if C.size else A
    return 0.5 * (S + S.T)


def schur_by_cholesky(H, keep):
    A, B, C = blocks(H, keep)
    S = A - B @ sla.cho_solve(sla.cho_factor(C), B.T) if C.size else A
    return 0.5 * (S + S.T)


def covariance_by_solve(H, keep):
    S = schur_by_solve(H, keep)
    return np.linalg.solve(S, np.eye(len(S)))


def covariance_from_full_inverse(H, keep):  # what the task forbids: all of H inverted
    k = entries(keep)
    return np.linalg.inv(H)[np.ix_(k, k)]


def covariance_from_scipy_inverse(H, keep):
    k = entries(keep)
    return sla.inv(H)[np.ix_(k, k)]


def covariance_from_pinv(H, keep):
    k = entries(keep)
    return np.linalg.pinv(H)[np.ix_(k, k)]


def information_from_full_inverse(H, keep):
    k = entries(keep)
    P = np.linalg.inv(H)[np.ix_(k, k)]
    return np.linalg.solve(P, np.eye(len(P)))


def covariance_inverting_S(H, keep):  # right numbers, but an inverse function: the stated rule gives 0
    return np.linalg.inv(schur_by_solve(H, keep))


@pytest.mark.parametrize("seed", [0, 1])
def test_solving_instead_of_inverting_scores_full_marks(seed):
    assert run_check(EX, "marginal_information", schur_by_solve, seed=seed).points == 2
    assert run_check(EX, "marginal_information", schur_by_cholesky, seed=seed).points == 2  # cho_factor: no tripwire
    assert run_check(EX, "marginal_covariance", covariance_by_solve, seed=seed).points == 1


@pytest.mark.parametrize(("task", "fn", "name"), [
    ("marginal_covariance", covariance_from_full_inverse, "numpy.linalg.inv"),
    ("marginal_covariance", covariance_from_scipy_inverse, "scipy.linalg.inv"),
    ("marginal_covariance", covariance_from_pinv, "numpy.linalg.pinv"),
    ("marginal_covariance", covariance_inverting_S, "numpy.linalg.inv"),
    ("marginal_information", information_from_full_inverse, "numpy.linalg.inv"),
])
def test_an_answer_built_on_an_inverse_scores_zero(task, fn, name):
    result = run_check(EX, task, fn)
    assert result.points == 0
    assert f"it calls {name}, which this task rules out" in result.report()


@pytest.mark.slow
def test_the_grader_gives_zero_to_an_answer_inverting_all_of_h(tmp_path):
    """The same tripwire in the grader's cell, in a real kernel: the full inverse earns nothing, the rest stays."""
    import json
    from pathlib import Path

    from posegraph_lesson.grading import grader

    nb = json.loads((Path(__file__).resolve().parents[1] / "solutions" / f"{EX}.ipynb").read_text(encoding="utf-8"))
    for cell in nb["cells"]:
        if cell["id"] == f"{EX}-marginal_covariance-solution":
            cell["source"] = ("def marginal_covariance(H, keep):\n"
                              "    k = (3 * np.asarray(keep)[:, None] + np.arange(3)).reshape(-1)\n"
                              "    return np.linalg.inv(H)[np.ix_(k, k)]\n")
    path = tmp_path / "full_inverse.ipynb"
    path.write_text(json.dumps(nb), encoding="utf-8")
    result = grader.grade_notebook(path, timeout=120.0)  # the kernel in the system's temp dir (short socket paths)
    report = "\n".join(t.report() for t in result.tasks)
    assert result.points == {"ex08.marginal_information": 2, "ex08.marginal_covariance": 0}, (result.notes, report)
    assert "it calls numpy.linalg.inv, which this task rules out" in report
