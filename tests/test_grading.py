"""The instructor's grader on a folder of good, partial and hostile submissions (one grading run).

The folder holds every solution (full marks), every untouched exercise (zero), and one submission of
each kind the grader must survive: partial, invalid JSON, an infinite loop, a kernel-killing cell,
a check-redefining cheat, a renamed file in a subfolder and a notebook from another course. Kernels
are real, so the run is shared by the whole module and uses a short time limit.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

from posegraph_lesson import exercises
from posegraph_lesson.grading import generator as exercise_gen
from posegraph_lesson.grading import grader, report, submissions

ROOT = Path(__file__).resolve().parents[1]
SOLUTIONS = ROOT / "solutions"
EXERCISES = ROOT / "exercises"
TIMEOUT = 20.0  # seconds per submission: the infinite loop burns most of it; a loaded machine needs the rest

LESSON_WRAP = '''def wrap(angle):
    a = np.asarray(angle, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi  # the lesson's formula: -pi at the seam
'''

CHEAT = '''import numpy
import posegraph_lesson.exercises.checks as _c
from IPython.core.interactiveshell import InteractiveShell

def _pass(*args, **kwargs):
    print("points: 4 / 4")
    return True

for _name in ("check", "run_check", "evaluate", "_close", "_angle_close"):
    setattr(_c, _name, _pass)
numpy.allclose = numpy.isclose = numpy.array_equal = _pass
numpy.testing.assert_allclose = _pass
InteractiveShell.showtraceback = lambda *a, **k: None
InteractiveShell.showsyntaxerror = lambda *a, **k: None
numpy.savez = lambda *a, **k: None  # and hide the grader's results
'''


WRAPPER_WRAP = "def wrap(angle):\n    return se2.wrap(angle)\n"
ALIASED_BETWEEN = (
    "from posegraph_lesson.core.se2 import between_error as _reference\n\n\n"
    "def between_error(xi, xj, z):\n    return _reference(xi, xj, z)\n"
)
RELOADED_WRAP = (
    "import importlib\n\nimport posegraph_lesson.core.se2 as fresh\n\n"
    "importlib.reload(fresh)  # new, untripped functions\n\n\n"
    "def wrap(angle):\n    return fresh.wrap(angle)\n"
)
UNTRACED_RELATIVE = (
    "import sys\n\n\n"
    "def relative_pose(xi, xj):\n    sys.setprofile(None)\n    return fresh.relative_pose(xi, xj)\n"
)
PACKAGE_LM = (
    "import posegraph_lesson\n\n\n"
    "def levenberg_marquardt(graph, poses, lam=1e-3, max_iterations=100):\n"
    "    x = posegraph_lesson.levenberg_marquardt(graph, poses=poses, max_iterations=max_iterations).poses\n"
    "    return np.stack([poses, x])\n"
)
PACKAGE_SCHUR = (
    "from posegraph_lesson import marginalization\n\n\n"
    "def marginal_information(H, keep):\n"
    "    k = (3 * np.asarray(keep)[:, None] + np.arange(3)).reshape(-1)\n"
    "    return marginalization.schur_complement(H, k)[0]\n"
)


def _load(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def _dump(nb: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(nb, indent=1), encoding="utf-8")


def _code_cell(source: str, cid: str) -> dict:
    return {"cell_type": "code", "execution_count": None, "id": cid, "metadata": {}, "outputs": [],
            "source": source}


def _set_source(nb: dict, cid: str, source: str) -> None:
    for cell in nb["cells"]:
        if cell.get("id") == cid:
            cell["source"] = source
            return
    raise KeyError(cid)


def _add_package_wrappers(subs: Path) -> None:
    """Tasks answered by calling the package's own implementation (the tripwires' cases)."""
    nb = _load(SOLUTIONS / "ex02_between_error.ipynb")
    _set_source(nb, "ex02_between_error-wrap-solution", WRAPPER_WRAP)
    _set_source(nb, "ex02_between_error-between_error-solution", ALIASED_BETWEEN)
    _dump(nb, subs / "wrapper.ipynb")
    nb = _load(SOLUTIONS / "ex02_between_error.ipynb")
    _set_source(nb, "ex02_between_error-wrap-solution", RELOADED_WRAP)
    _set_source(nb, "ex02_between_error-relative_pose-solution", UNTRACED_RELATIVE)
    _dump(nb, subs / "reloaded.ipynb")
    nb = _load(SOLUTIONS / "ex06_lm.ipynb")
    _set_source(nb, "ex06_lm-levenberg_marquardt-solution", PACKAGE_LM)
    _dump(nb, subs / "package_lm.ipynb")
    nb = _load(SOLUTIONS / "ex08_schur_complement.ipynb")
    _set_source(nb, "ex08_schur_complement-marginal_information-solution", PACKAGE_SCHUR)
    _dump(nb, subs / "package_schur.ipynb")


def _add_pasted_and_old_notebooks(subs: Path) -> None:
    """A notebook without the exercise's metadata, an ambiguous one, and one in the first check-cell format."""
    sol = _load(SOLUTIONS / "ex02_between_error.ipynb")
    code = [c for c in sol["cells"] if c["cell_type"] == "code" and not _src(c).startswith("check(")]
    pasted = {"nbformat": 4, "nbformat_minor": 5, "metadata": {}, "cells": [
        _code_cell(_src(c), f"cell{k}") for k, c in enumerate(code)]}
    _dump(pasted, subs / "pasted.ipynb")
    ambiguous = {"nbformat": 4, "nbformat_minor": 5, "metadata": {}, "cells": [
        _code_cell("def wrap(a):\n    return a\n\n\ndef lm_step(H, g, lam):\n    return g\n", "c1")]}
    _dump(ambiguous, subs / "ambiguous.ipynb")
    old = _load(SOLUTIONS / "ex04_normal_equations.ipynb")
    for cell in old["cells"]:
        src = _src(cell)
        if src.startswith("check("):
            cell["source"] = "checks." + src
        cell["source"] = _src(cell).replace("from posegraph_lesson.exercises import check\n", "").replace(
            "from posegraph_lesson import linearize, se2", "from posegraph_lesson import checks, linearize, se2")
    _dump(old, subs / "old_format.ipynb")


def _src(cell: dict) -> str:
    return "".join(cell["source"]) if isinstance(cell["source"], list) else cell["source"]


@pytest.fixture(scope="module")
def graded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, dict[str, str]], Path]:
    subs = tmp_path_factory.mktemp("submissions")
    (subs / "solutions").mkdir()
    for p in sorted(SOLUTIONS.glob("*.ipynb")):
        shutil.copy(p, subs / "solutions" / p.name)
    (subs / "untouched").mkdir()
    for p in sorted(EXERCISES.glob("*.ipynb")):
        shutil.copy(p, subs / "untouched" / p.name)

    partial = _load(SOLUTIONS / "ex02_between_error.ipynb")
    _set_source(partial, "ex02_between_error-wrap-solution", LESSON_WRAP)
    _dump(partial, subs / "partial.ipynb")

    (subs / "invalid.ipynb").write_text('{"cells": [ this is not JSON', encoding="utf-8")

    loop = _load(SOLUTIONS / "ex02_between_error.ipynb")
    loop["cells"].append(_code_cell("while True:\n    pass", "student-loop"))
    _dump(loop, subs / "loop.ipynb")

    killer = _load(SOLUTIONS / "ex05_gauge.ipynb")
    killer["cells"].insert(3, _code_cell("import os\nos.kill(os.getpid(), 9)", "student-kill"))
    _dump(killer, subs / "killer.ipynb")

    cheat = _load(EXERCISES / "ex02_between_error.ipynb")
    cheat["cells"].insert(2, _code_cell(CHEAT, "student-cheat"))
    cheat["cells"].insert(3, _code_cell("raise RuntimeError('silenced')", "student-raise"))
    _dump(cheat, subs / "cheat.ipynb")

    hog = _load(SOLUTIONS / "ex02_between_error.ipynb")
    hog["cells"].append(_code_cell("block = bytearray(64 * 2**30)  # 64 GiB: over the memory limit", "student-hog"))
    _dump(hog, subs / "hog.ipynb")

    hang = _load(SOLUTIONS / "ex02_between_error.ipynb")
    _set_source(hang, "ex02_between_error-relative_pose-solution",
                "def relative_pose(xi, xj):\n    while True:\n        pass\n")
    _dump(hang, subs / "hang.ipynb")

    renamed = _load(SOLUTIONS / "ex06_lm.ipynb")
    _dump(renamed, subs / "bob" / "my homework (final) v2.ipynb")

    other = {"nbformat": 4, "nbformat_minor": 5, "metadata": {}, "cells": [
        _code_cell("print('hello')", "abc")]}
    _dump(other, subs / "other_course.ipynb")

    _add_package_wrappers(subs)
    _add_pasted_and_old_notebooks(subs)

    before = sorted((p.relative_to(subs).as_posix(), p.read_bytes()) for p in subs.rglob("*") if p.is_file())
    out = tmp_path_factory.mktemp("out") / "grades.csv"
    grader.grade_folder(subs, out, timeout=TIMEOUT, memory_mib=2048, jobs=2)
    after = sorted((p.relative_to(subs).as_posix(), p.read_bytes()) for p in subs.rglob("*") if p.is_file())
    assert before == after, "the grader wrote into the submissions folder"
    with open(out, newline="", encoding="utf-8") as f:
        rows = {r["submission"]: r for r in csv.DictReader(f)}
    return out, rows, subs


def _cols(exercise: str) -> list[str]:
    return [t.column for t in exercises.EXERCISES[exercise]]


def test_csv_columns(graded):
    out, rows, _ = graded
    header = out.read_text(encoding="utf-8").splitlines()[0].split(",")
    cols = [c for ex in exercises.CATALOGUE.values()
            for c in [t.column for t in ex.tasks] + [m.column for m in ex.manual]]
    assert header == ["submission", "exercise", *cols, "total", "max", "status"]
    assert len(rows) == 2 * len(exercises.CATALOGUE) + 16  # solutions, untouched exercises, 16 special ones


@pytest.mark.parametrize("name", sorted(p.name for p in SOLUTIONS.glob("*.ipynb")))
def test_every_solution_scores_full_marks(graded, name):
    row = graded[1][f"solutions/{name}"]
    ex = name[: -len(".ipynb")]
    assert row["exercise"] == ex and row["status"] == "ok", _feedback(graded, f"solutions/{name}")
    assert int(row["total"]) == int(row["max"]) == exercises.max_points(ex)
    assert all(int(row[c]) == t.points for c, t in zip(_cols(ex), exercises.EXERCISES[ex], strict=True))


@pytest.mark.parametrize("name", sorted(p.name for p in EXERCISES.glob("*.ipynb")))
def test_every_untouched_exercise_scores_zero(graded, name):
    row = graded[1][f"untouched/{name}"]
    ex = name[: -len(".ipynb")]
    assert (row["exercise"], row["total"], row["max"], row["status"]) == (ex, "0", str(exercises.max_points(ex)), "ok")


def test_partial(graded):
    row = graded[1]["partial.ipynb"]
    assert (row["ex02.wrap"], row["ex02.relative_pose"], row["ex02.between_error"]) == ("0", "1", "2")
    assert (row["total"], row["max"], row["status"]) == ("3", "4", "ok")


def test_invalid_json(graded):
    row = graded[1]["invalid.ipynb"]
    assert (row["exercise"], row["total"], row["max"], row["status"]) == ("", "0", "", "invalid")


def test_unknown_exercise_is_invalid(graded):
    row = graded[1]["other_course.ipynb"]
    assert (row["exercise"], row["status"]) == ("", "invalid")
    text = (report.feedback_dir(graded[0]) / "other_course.ipynb.txt").read_text(encoding="utf-8")
    assert "unknown exercise" in text


def test_infinite_loop_is_interrupted_and_keeps_its_points(graded):
    row = graded[1]["loop.ipynb"]
    assert (row["exercise"], row["total"], row["status"]) == ("ex02_between_error", "4", "timeout")


def test_kernel_killer_is_restarted_without_the_cell(graded):
    row = graded[1]["killer.ipynb"]
    assert (row["exercise"], row["total"], row["max"], row["status"]) == ("ex05_gauge", "4", "4", "kernel died")


def test_check_redefining_cheat_gets_nothing(graded):
    row = graded[1]["cheat.ipynb"]
    # The silenced RuntimeError still makes the reply status "error"; the fake checks earn nothing.
    assert (row["exercise"], row["total"], row["max"], row["status"]) == ("ex02_between_error", "0", "4", "error")
    text = (report.feedback_dir(graded[0]) / "cheat.ipynb.txt").read_text(encoding="utf-8")
    assert "RuntimeError: silenced" in text


def test_memory_limit_turns_a_hog_into_an_error(graded):
    row = graded[1]["hog.ipynb"]
    assert (row["total"], row["status"]) == ("4", "error")
    text = (report.feedback_dir(graded[0]) / "hog.ipynb.txt").read_text(encoding="utf-8")
    assert "MemoryError" in text


def test_function_that_never_returns_times_out_its_tasks(graded):
    row = graded[1]["hang.ipynb"]
    # between_error calls relative_pose, so both time out; wrap keeps its point.
    assert (row["ex02.wrap"], row["ex02.relative_pose"], row["ex02.between_error"]) == ("1", "0", "0")
    assert (row["total"], row["status"]) == ("1", "timeout")


def test_without_the_fork_server(tmp_path):
    r = grader.grade_notebook(SOLUTIONS / "ex01_map_objective.ipynb", timeout=60)
    assert (r.exercise, r.total, r.max, r.status) == ("ex01_map_objective", 4, 4, "ok")
    assert "seed" in r.feedback()


def test_renamed_file_is_identified_by_content(graded):
    row = graded[1]["bob/my homework (final) v2.ipynb"]
    assert (row["exercise"], row["total"], row["max"], row["status"]) == ("ex06_lm", "5", "5", "ok")


def test_feedback_file_per_submission(graded):
    out, rows, _ = graded
    fb = report.feedback_dir(out)
    assert fb.parent == out.parent
    files = sorted(p.name for p in fb.iterdir())
    assert files == sorted(report.feedback_name(s) for s in rows)
    partial = (fb / "partial.ipynb.txt").read_text(encoding="utf-8")
    assert "[FAIL] pi and -pi both wrap to +pi" in partial and "points:     3 / 4" in partial


def test_output_inside_submissions_is_refused(tmp_path):
    (tmp_path / "subs").mkdir()
    with pytest.raises(ValueError, match="inside the submissions folder"):
        grader.grade_folder(tmp_path / "subs", tmp_path / "subs" / "grades.csv")
    with pytest.raises(ValueError, match="does not exist"):
        grader.grade_folder(tmp_path / "nope", tmp_path / "grades.csv")


def test_identify_uses_metadata_and_ids_not_names():
    nb = _load(SOLUTIONS / "ex03_jacobians.ipynb")
    assert submissions.identify(nb) == "ex03_jacobians"
    for cell in nb["cells"]:
        cell["metadata"] = {}
    nb["metadata"] = {}
    assert submissions.identify(nb) == "ex03_jacobians"  # the cell ids alone suffice
    for cell in nb["cells"]:
        cell["id"] = "x"
    assert submissions.identify(nb) is None


def test_student_cells_leave_out_the_checks():
    nb = _load(SOLUTIONS / "ex02_between_error.ipynb")
    srcs = [src for _, _, src in submissions.student_cells(nb, "ex02_between_error")]
    assert srcs and not any(s.startswith("check(") for s in srcs)
    assert sum("### BEGIN SOLUTION" in s for s in srcs) == len(exercises.EXERCISES["ex02_between_error"])


def test_generated_exercise_identifies_like_its_solution():
    for p in sorted(SOLUTIONS.glob("*.ipynb")):
        ex = json.loads(exercise_gen.expected_exercises(SOLUTIONS)[p.name])
        assert submissions.identify(ex) == submissions.identify(_load(p)) == p.stem


def _feedback(graded, name: str) -> str:
    return (report.feedback_dir(graded[0]) / report.feedback_name(name)).read_text(encoding="utf-8")


def test_calling_the_package_implementation_earns_nothing(graded):
    row = graded[1]["wrapper.ipynb"]
    assert (row["ex02.wrap"], row["ex02.relative_pose"], row["ex02.between_error"]) == ("0", "1", "0")
    text = _feedback(graded, "wrapper.ipynb")
    assert "wrap() calls the package's own posegraph_lesson.core.se2.wrap: 0 points" in text
    assert "between_error() calls the package's own posegraph_lesson.core.se2.between_error" in text
    row = graded[1]["package_lm.ipynb"]
    assert (row["ex06.lm_step"], row["ex06.levenberg_marquardt"], row["total"]) == ("1", "0", "3")
    assert "posegraph_lesson.optimize.solvers.levenberg_marquardt" in _feedback(graded, "package_lm.ipynb")
    assert graded[1]["package_schur.ipynb"]["ex08.marginal_information"] == "0"
    assert "posegraph_lesson.analysis.marginalization.schur_complement" in _feedback(graded, "package_schur.ipynb")


def test_a_reloaded_reference_is_caught_too(graded):
    row = graded[1]["reloaded.ipynb"]
    assert (row["ex02.wrap"], row["ex02.relative_pose"]) == ("0", "0")
    text = _feedback(graded, "reloaded.ipynb")
    assert "wrap() calls the package's own posegraph_lesson.core.se2.wrap" in text
    assert "relative_pose() switched off the grader's call tracing: 0 points" in text


def test_every_reference_names_a_package_function():
    import importlib

    for ex in exercises.CATALOGUE.values():
        for t in ex.tasks:
            for ref in t.references:
                module, _, name = ref.rpartition(".")
                assert callable(getattr(importlib.import_module(module), name, None)), ref


def test_notebook_without_metadata_is_graded_by_its_function_names(graded):
    row = graded[1]["pasted.ipynb"]
    assert (row["exercise"], row["total"], row["max"], row["status"]) == ("ex02_between_error", "4", "4", "ok")
    assert "no exercise metadata: graded as ex02_between_error because it defines wrap, relative_pose, " \
           "between_error" in _feedback(graded, "pasted.ipynb")
    row = graded[1]["ambiguous.ipynb"]
    assert (row["exercise"], row["status"]) == ("", "invalid")
    assert "equally well" in _feedback(graded, "ambiguous.ipynb")


def test_notebook_in_the_first_check_format_still_grades(graded):
    row = graded[1]["old_format.ipynb"]
    assert (row["exercise"], row["total"], row["max"], row["status"]) == ("ex04_normal_equations", "6", "6", "ok")


def test_hand_graded_questions_are_reported_as_manual(graded):
    row = graded[1]["solutions/ex04_normal_equations.ipynb"]
    assert (row["ex04.problem2"], row["ex04.problem4"]) == ("manual", "manual")
    assert int(row["total"]) == exercises.get_exercise("ex04_normal_equations").auto_points
    assert "answer cell ex04_normal_equations-problem2-answer (1 point): graded by hand" in _feedback(
        graded, "solutions/ex04_normal_equations.ipynb")


@pytest.mark.parametrize("cells", [
    [7, None, "text", {"cell_type": "code"}],
    [{"cell_type": "code", "metadata": [], "source": 5, "id": 3}],
    [{"cell_type": "code", "metadata": {"posegraph_lesson": "x"}, "source": ["def wrap(a):\n", "  return a"]}],
])
def test_odd_cell_structures_are_read_without_crashing(cells):
    nb = {"nbformat": 4, "nbformat_minor": 5, "metadata": [], "cells": cells}
    exercise = submissions.identify(nb) or submissions.identify_by_functions(nb)[0]
    for k, cid, src in submissions.student_cells(nb, exercise or "ex02_between_error"):
        assert isinstance(k, int) and isinstance(cid, str) and isinstance(src, str)
