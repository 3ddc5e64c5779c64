"""What the check cell tells a student: the grader's tripwire, "not written yet", the line that raised, the hints.

- The check cell runs the student's function under the grader's own call tracer (one implementation,
  ``judging.RUNNER_SRC``): a function that reaches the package's implementation of its task fails there with
  the grader's feedback line, however it was reached.
- Every untouched placeholder (the stubs of ``exercises/``) gets the one line "not written yet".
- An exception inside the student's function is reported with the student's line.
- Each classic mistake of a task gets its own hint (below, one test per mistake).
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from posegraph_lesson import exercises, se2
from posegraph_lesson.exercises import generator, judging

ROOT = Path(__file__).resolve().parents[1]
ALL_TASKS = [(ex, t.name) for ex, tasks in exercises.EXERCISES.items() for t in tasks]


def namespace(exercise: str, *, stub: bool = False) -> dict:
    """The functions a notebook defines (its non-check code cells run in one namespace)."""
    nb = json.loads((ROOT / "solutions" / f"{exercise}.ipynb").read_text(encoding="utf-8"))
    ns: dict = {}
    for cell in nb["cells"]:
        meta = cell["metadata"].get("posegraph_lesson", {})
        if cell["cell_type"] != "code" or meta.get("role") == "check":
            continue
        src = "".join(cell["source"]) if isinstance(cell["source"], list) else cell["source"]
        exec(compile(generator.strip_source(src) if stub else src, exercise, "exec"), ns)
    return ns


@pytest.fixture(scope="module")
def solved() -> dict[str, dict]:
    return {ex: namespace(ex) for ex in exercises.EXERCISES}


@pytest.fixture(scope="module")
def stubs() -> dict[str, dict]:
    return {ex: namespace(ex, stub=True) for ex in exercises.EXERCISES}


def student(source: str, tmp_path: Path, name: str, **env) -> object:
    """A function defined in a file of its own (as a notebook cell is), so tracebacks have its lines."""
    path = tmp_path / "cell.py"
    path.write_text(textwrap.dedent(source).lstrip("\n"), encoding="utf-8")
    ns = {"np": np, "se2": se2, **env}
    exec(compile(path.read_text(), str(path), "exec"), ns)
    return ns[name]


def why(result: judging.TaskResult) -> str:
    """The reasons of the failed lines, one string."""
    return " | ".join(line.why for line in result.lines if not line.ok)


# --- the tripwire, in the check cell -------------------------------------------------------------------------


@pytest.mark.parametrize("source", [
    "def wrap(a):\n    return se2.wrap(a)\n",
    "from posegraph_lesson.core import se2 as other\n\ndef wrap(a):\n    return other.wrap(a)\n"
    if __import__("importlib").util.find_spec("posegraph_lesson.core") else
    "from posegraph_lesson import se2 as other\n\ndef wrap(a):\n    return other.wrap(a)\n",
    "import posegraph_lesson\n\ndef wrap(a):\n    f = getattr(posegraph_lesson.se2, 'wr' + 'ap')\n    return f(a)\n",
])
def test_check_cell_flags_a_wrapper_of_the_reference(source, tmp_path):
    fn = student(source, tmp_path, "wrap")
    r = exercises.run_check("ex02_between_error", "wrap", fn)
    assert not r.passed and len(r.lines) == 1
    assert r.lines[0].why == judging.tripwire_line(r.task, ["posegraph_lesson.se2.wrap"]).why
    assert "posegraph_lesson.se2.wrap, the package's implementation of this task" in r.report()


def test_check_cell_flags_a_reference_reached_indirectly(tmp_path):
    fn = student("""
        from posegraph_lesson import linearize
        from posegraph_lesson.graph import PoseGraph

        def between_error(xi, xj, z):
            g = PoseGraph(np.stack([xi, xj]), [0], [1], [z], np.eye(3)[None])
            return linearize.residuals(g, g.poses)[0]
        """, tmp_path, "between_error")
    r = exercises.run_check("ex02_between_error", "between_error", fn)
    assert not r.passed and "posegraph_lesson.linearize.residuals" in why(r)


def test_check_cell_notices_tracing_switched_off(tmp_path):
    fn = student("""
        import sys

        def wrap(a):
            sys.setprofile(None)
            return np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)
        """, tmp_path, "wrap")
    r = exercises.run_check("ex02_between_error", "wrap", fn)
    assert not r.passed and "switched off the call tracing" in why(r)


def test_check_cell_restores_a_profiler_it_found():
    import sys

    def mine(frame, event, arg):
        return None

    sys.setprofile(mine)
    try:
        exercises.run_check("ex02_between_error", "wrap", lambda a: np.asarray(a, float))
        assert sys.getprofile() is mine
    finally:
        sys.setprofile(None)


def test_own_code_is_not_flagged(solved):
    r = exercises.run_check("ex02_between_error", "between_error", solved["ex02_between_error"]["between_error"])
    assert r.passed


# --- an untouched placeholder ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("exercise", "name"), ALL_TASKS)
def test_untouched_stub_is_not_written_yet(stubs, exercise, name):
    fn = stubs[exercise][exercises.get_task(exercise, name).function]
    r = exercises.run_check(exercise, name, fn)
    assert [(line.ok, line.why) for line in r.lines] == [(False, judging.not_written_line(r.task).why)], r.report()


@pytest.mark.parametrize(("exercise", "name"), ALL_TASKS)
def test_a_solution_is_never_taken_for_the_stub(solved, exercise, name):
    task = exercises.get_task(exercise, name)
    for seed in (None, 7):
        cases = task.make_cases(np.random.default_rng(seed))
        outs = judging.run_cases(solved[exercise][task.function], cases, task.n_out)
        assert not judging.is_stub(task, cases, outs)


# --- an exception in the student's code ------------------------------------------------------------------------


def test_an_exception_names_the_students_line(tmp_path):
    fn = student("""
        def helper(x):
            return x[5]


        def relative_pose(xi, xj):
            d = xj - xi
            return helper(d)
        """, tmp_path, "relative_pose")
    r = exercises.run_check("ex02_between_error", "relative_pose", fn)
    text = why(r)
    assert "raised IndexError" in text and "in helper(), line 2 of cell.py: return x[5]" in text


def test_an_exception_inside_numpy_names_the_students_call(tmp_path):
    fn = student("""
        def relative_pose(xi, xj):
            R = se2.rot(xi[2])
            return np.linalg.solve(R, xj)
        """, tmp_path, "relative_pose")
    r = exercises.run_check("ex02_between_error", "relative_pose", fn)
    assert "in relative_pose(), line 3 of cell.py: return np.linalg.solve(R, xj)" in why(r)
