"""The exercises of the course, found by module name, and the notebooks' self-check.

Every module ``exNN_<name>.py`` of this package defines ``EXERCISE`` (an
:class:`~posegraph_lesson.exercises.judging.Exercise`); :data:`EXERCISES` maps each exercise name to
its tasks, in module order. The points of the tasks and of the hand-graded questions live there only:
the generator writes them into the notebooks' metadata.

A notebook's check cell calls :func:`check` (``check("ex02_between_error", "wrap", wrap)``): it runs
the student's function on cases from a fixed seed, under the grader's call tracer (a function that
reaches the package's implementation of its task scores 0, with the grader's feedback line), and
prints what it checked and the points
(:func:`run_check` returns the :class:`~posegraph_lesson.exercises.judging.TaskResult` instead). It
does **not** raise on a failed check, so an untouched exercise runs top to bottom; set
``POSEGRAPH_LESSON_STRICT=1`` (or run under nbgrader's autograder, which sets ``NBGRADER_EXECUTION``)
to make a failure raise ``AssertionError``.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import re
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .judging import Exercise, Task, TaskResult, evaluate, reference_codes, run_traced, tripwire_line

_MODULE_NAME = re.compile(r"^ex\d\d_[a-z0-9_]+$")


def _discover() -> dict[str, Exercise]:
    found: dict[str, Exercise] = {}
    for info in sorted(pkgutil.iter_modules([str(Path(__file__).parent)]), key=lambda m: m.name):
        if not _MODULE_NAME.match(info.name):
            continue
        module = importlib.import_module(f"{__package__}.{info.name}")
        exercise = getattr(module, "EXERCISE", None)
        if not isinstance(exercise, Exercise) or exercise.name != info.name:
            raise ImportError(f"{module.__file__}: must define EXERCISE = Exercise({info.name!r}, ...)")
        found[exercise.name] = exercise
    return found


#: Every exercise, by name, in notebook order.
CATALOGUE: dict[str, Exercise] = _discover()
#: Every task, by exercise, in notebook order.
EXERCISES: dict[str, tuple[Task, ...]] = {name: ex.tasks for name, ex in CATALOGUE.items()}


def get_exercise(exercise: str) -> Exercise:
    """The exercise ``exercise``; ValueError naming the known ones otherwise."""
    if exercise not in CATALOGUE:
        raise ValueError(f"unknown exercise {exercise!r}; known: {', '.join(CATALOGUE)}")
    return CATALOGUE[exercise]


def get_task(exercise: str, name: str) -> Task:
    """The task ``name`` of ``exercise``; ValueError naming the known ones otherwise."""
    for t in get_exercise(exercise).tasks:
        if t.name == name:
            return t
    raise ValueError(f"exercise {exercise!r} has no task {name!r}; its tasks: "
                     f"{', '.join(t.name for t in EXERCISES[exercise])}")


def max_points(exercise: str) -> int:
    """Points of an exercise's automatically judged tasks (the hand-graded questions not included)."""
    return get_exercise(exercise).auto_points


def default_seed(exercise: str, name: str) -> int:
    """The fixed seed of a notebook's self-check (the grader uses a secret one)."""
    return zlib.crc32(f"{exercise}/{name}".encode())


def _strict() -> bool:
    return os.environ.get("POSEGRAPH_LESSON_STRICT", "") not in ("", "0") or bool(os.environ.get("NBGRADER_EXECUTION"))


def run_check(exercise: str, name: str, fn: Callable[..., Any], *, seed: int | None = None) -> TaskResult:
    """Judge the student's function on a task's cases (seeded) without printing.

    Parameters
    ----------
    exercise : str
        Exercise name, e.g. ``"ex02_between_error"``.
    name : str
        Task name, e.g. ``"between_error"``.
    fn : callable
        The student's function.
    seed : int, optional
        Seed of the test cases (default: fixed per task, so the printout is reproducible).
    """
    task = get_task(exercise, name)
    rng = np.random.default_rng(default_seed(exercise, name) if seed is None else seed)
    cases = task.make_cases(rng)
    outputs, tripped, untraced = run_traced(fn, cases, task.n_out, reference_codes(task))
    tripwire = tripwire_line(task, tripped, untraced)
    return TaskResult(task, [tripwire]) if tripwire else evaluate(task, cases, outputs)


def check(exercise: str, name: str, fn: Callable[..., Any], *, seed: int | None = None) -> None:
    """A notebook's check cell: run the task's property checks on ``fn`` and print verdicts and points.

    Prints what was checked, ``[ok]`` or ``[FAIL]`` with the reason, and the points. Returns nothing
    (so a check cell shows only the printout); use :func:`run_check` for the result object.

    Raises
    ------
    AssertionError
        Only in strict mode (``POSEGRAPH_LESSON_STRICT=1``, or under nbgrader's autograder, which sets
        ``NBGRADER_EXECUTION``), when a check fails. Otherwise a failure never stops the notebook.
    """
    result = run_check(exercise, name, fn, seed=seed)
    # One write with its newline, flushed: a kernel under load otherwise may send the text and the newline that
    # print() writes separately as two output messages.
    print(result.report() + "\n", end="", flush=True)
    if _strict() and not result.passed:
        raise AssertionError(result.report())
