"""Shared fixtures: the real maps are read from POSEGRAPH_LESSON_DATA (the Makefile sets it)."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")

DATA = os.environ.get("POSEGRAPH_LESSON_DATA")
HAVE_DATA = bool(DATA) and Path(DATA, "m3500.g2o").is_file()
needs_data = pytest.mark.skipif(not HAVE_DATA, reason="real maps need POSEGRAPH_LESSON_DATA (make test sets it)")


def judged(exercise):
    """``(tasks, result, hints)`` for an exercise, judged as the notebook's self-check judges it.

    ``tasks`` maps each task's name to the task; ``result(task, fn, seed)`` is the TaskResult of ``fn`` on the
    cases the task draws at ``seed``; ``hints(task, fn, seed)`` asserts that ``fn`` scores nothing there and
    returns the reasons of its failed lines (what a student reads).
    """
    import numpy as np

    from posegraph_lesson.exercises.judging import evaluate, run_cases

    tasks = {t.name: t for t in exercise.tasks}

    def result(task: str, fn, seed: int):
        cases = tasks[task].make_cases(np.random.default_rng(seed))
        return evaluate(tasks[task], cases, run_cases(fn, cases, tasks[task].n_out))

    def hints(task: str, fn, seed: int) -> str:
        r = result(task, fn, seed)
        assert r.points == 0
        return " ".join(line.why for line in r.lines if not line.ok)

    return tasks, result, hints


def assert_not_written(r) -> None:
    """An untouched placeholder scores 0 with the one line "not written yet"."""
    assert r.points == 0 and len(r.lines) == 1 and r.lines[0].why.startswith("not written yet")


# --------------------------------------------------------------------------------------------------
# `make check`: the inner-loop suite. Two markers are set here rather than in each module, so a new test
# lands in the right group by where it lives and what it reads:
#   integration  the module starts kernels, the grader, nbgrader, a Dask cluster, a book build or a browser;
#   realmap      the test reads a real map (it carries `needs_data`).
INTEGRATION_MODULES = frozenset({
    "test_blas_kernel", "test_book", "test_book_reader", "test_browser", "test_cli", "test_cluster", "test_feedback",
    "test_grading", "test_kernelspec", "test_nbgrader", "test_readme_commands", "test_sandbox",
    "test_student_setup", "test_notebook_structure", "test_notebook_outputs", "test_notebook_size", "test_exercises",
})


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in INTEGRATION_MODULES:
            item.add_marker(pytest.mark.integration)
        if any(mark.kwargs.get("reason") == needs_data.kwargs["reason"] for mark in item.iter_markers("skipif")):
            item.add_marker(pytest.mark.realmap)
