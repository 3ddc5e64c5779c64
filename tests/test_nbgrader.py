"""The solutions are nbgrader source notebooks: a whole nbgrader round trip in a temporary course folder.

``nbgrader generate_assignment`` (with the course's stubs) must release exactly ``exercises/`` (cell
types, ids and sources); ``autograde`` must give the solution every task's points and the untouched
release zero, with the points of the exercise modules, the pen-and-paper answers as manually graded
cells; ``export`` must write one row per student and exercise.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from posegraph_lesson import exercises

pytest.importorskip("nbgrader")

ROOT = Path(__file__).resolve().parents[1]
NAMES = list(exercises.CATALOGUE)
CONFIG = '''from posegraph_lesson.grading.nbgrader_stubs import generate_assignment_preprocessors

c = get_config()
c.CourseDirectory.course_id = "posegraph"
c.GenerateAssignment.preprocessors = generate_assignment_preprocessors()
c.ExecutePreprocessor.timeout = 300
'''


# nbgrader's own error lines ("[AutogradeApp | ERROR] ..."). The kernels it starts share its stderr and log as
# "[IPKernelApp] ..."; what they print there is not a verdict (the grades below are), so it is only reported.
_APP_ERROR = re.compile(r"^\[\w+App \| (ERROR|CRITICAL)\]")


def _nbgrader(course: Path, *args: str) -> None:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # nbgrader calls `alembic`
    res = subprocess.run([sys.executable, "-m", "nbgrader", *args], cwd=course, env=env, capture_output=True,
                         text=True, timeout=900)
    (course / f"nbgrader-{args[0]}.log").write_text(res.stderr, encoding="utf-8")
    lines = res.stderr.splitlines()
    flagged = [n for n, line in enumerate(lines) if "ERROR" in line or "CRITICAL" in line]
    failed = res.returncode != 0 or any(_APP_ERROR.match(lines[n]) for n in flagged)
    # the flagged lines with their context last, where a truncated CI log still shows them
    context = ["\n".join(lines[max(0, n - 3) : n + 4]) for n in flagged[:8]]
    report = f"nbgrader {args[0]}: exit {res.returncode}\n{res.stderr[-1500:]}\n--- ERROR lines:\n"
    assert not failed, report + "\n...\n".join(context)


def _cells(path: Path) -> list[tuple[str, str, str]]:
    nb = json.loads(path.read_text(encoding="utf-8"))
    src = ["".join(c["source"]) if isinstance(c["source"], list) else c["source"] for c in nb["cells"]]
    return [(c["cell_type"], c.get("id", ""), s) for c, s in zip(nb["cells"], src, strict=True)]


@pytest.fixture(scope="module")
def course(tmp_path_factory: pytest.TempPathFactory) -> Path:
    course = tmp_path_factory.mktemp("course")
    (course / "nbgrader_config.py").write_text(CONFIG, encoding="utf-8")
    for name in NAMES:
        (course / "source" / name).mkdir(parents=True)
        shutil.copy(ROOT / "solutions" / f"{name}.ipynb", course / "source" / name)
    _nbgrader(course, "generate_assignment", "*")
    for student, folder in (("alice", "source"), ("bob", "release")):
        _nbgrader(course, "db", "student", "add", student)
        for name in NAMES:
            (course / "submitted" / student / name).mkdir(parents=True)
            shutil.copy(course / folder / name / f"{name}.ipynb", course / "submitted" / student / name)
    _nbgrader(course, "autograde", "*")
    _nbgrader(course, "export")
    return course


@pytest.mark.parametrize("name", NAMES)
def test_release_equals_our_exercises(course, name):
    released = course / "release" / name / f"{name}.ipynb"
    assert _cells(released) == _cells(ROOT / "exercises" / f"{name}.ipynb")


@pytest.mark.parametrize("name", NAMES)
def test_autograde_scores_with_the_catalogues_points(course, name):
    from nbgrader.api import Gradebook

    ex = exercises.get_exercise(name)
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}", "posegraph") as gb:
        for student, full in (("alice", True), ("bob", False)):
            nb = gb.find_submission_notebook(name, name, student)
            grades = {g.cell.name: g for g in nb.grades}
            for t in ex.tasks:
                g = grades[f"{name}-{t.name}-check"]
                assert (g.max_score, g.auto_score) == (t.points, t.points if full else 0), (student, t.name)
            for m in ex.manual:
                g = grades[m.cell_id]
                assert g.max_score == m.points and not g.auto_score
                assert g.needs_manual_grade == full  # an unchanged answer needs no reading
            assert len(grades) == len(ex.tasks) + len(ex.manual)


def test_export_has_every_student_and_exercise(course):
    with open(course / "grades.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    got = {(r["student_id"], r["assignment"]): float(r["score"]) for r in rows}
    for name in NAMES:
        ex = exercises.get_exercise(name)
        assert got[("alice", name)] == ex.auto_points and got[("bob", name)] == 0
    assert {float(r["max_score"]) for r in rows if r["assignment"] == "ex04_normal_equations"} == {
        exercises.get_exercise("ex04_normal_equations").auto_points
        + exercises.get_exercise("ex04_normal_equations").manual_points}
