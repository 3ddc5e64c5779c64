"""The instructor's grader on a folder of good, partial and hostile submissions (one grading run).

The folder holds every solution (full marks), every untouched exercise (zero), and one submission of
each kind the grader must survive: partial, invalid JSON, an infinite loop, a kernel-killing cell,
a check-redefining cheat, a renamed file in a subfolder and a notebook from another course. Kernels
are real, so the run is shared by the whole module and uses a short time limit.
"""

from __future__ import annotations

import copy
import csv
import json
import shutil
from pathlib import Path

import pytest

from posegraph_lesson import exercises
from posegraph_lesson.grading import generator as exercise_gen
from posegraph_lesson.grading import grader, results, submissions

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
    assert header == ["submission", "exercise", *cols, "total", "max", "manual_max", "awaiting_hand_grading",
                      "status"]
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
    text = (results.feedback_dir(graded[0]) / "other_course.ipynb.txt").read_text(encoding="utf-8")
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
    text = (results.feedback_dir(graded[0]) / "cheat.ipynb.txt").read_text(encoding="utf-8")
    assert "RuntimeError: silenced" in text


def test_memory_limit_turns_a_hog_into_an_error(graded):
    row = graded[1]["hog.ipynb"]
    assert (row["total"], row["status"]) == ("4", "error")
    text = (results.feedback_dir(graded[0]) / "hog.ipynb.txt").read_text(encoding="utf-8")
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
    fb = results.feedback_dir(out)
    assert fb.parent == out.parent
    files = sorted(p.relative_to(fb).as_posix() for p in fb.rglob("*.txt"))
    assert files == sorted(results.feedback_relpath(s).as_posix() for s in rows)
    assert (fb / "bob" / "my homework (final) v2.ipynb.txt").is_file()  # grades_feedback/<submission>.txt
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
    return (results.feedback_dir(graded[0]) / results.feedback_relpath(name)).read_text(encoding="utf-8")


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
    ex04 = exercises.get_exercise("ex04_normal_equations")
    assert int(row["manual_max"]) == ex04.manual_points > 0
    assert row["awaiting_hand_grading"] == "; ".join(f"{m.column} ({m.points})" for m in ex04.manual)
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


def test_grade_submission_never_raises_and_its_result_pickles(monkeypatch):
    import pickle

    g = grader.grade_submission("alice/caf\udce9.ipynb", b"{not json", grader.GradeOptions(timeout=5))
    assert (g.status, g.exercise, g.total) == ("invalid", "", 0)
    assert pickle.loads(pickle.dumps(g)) == g
    assert "submission: alice/caf\\xe9.ipynb" in g.feedback

    def broken(*args, **kwargs):
        raise RuntimeError("a bug\npoints: 9 / 9")

    monkeypatch.setattr(grader, "_grade", broken)
    g = grader.grade_submission("bob.ipynb", b"{}", grader.GradeOptions(fork=False))
    assert g.status == "error" and "a bug\\npoints: 9 / 9" in g.feedback
    assert not any(line.startswith("points: 9") for line in g.feedback.splitlines())


def test_each_result_is_on_disk_as_soon_as_it_is_added(tmp_path):
    from posegraph_lesson.grading.report import Graded

    out = tmp_path / "grades.csv"
    writer = results.ResultsWriter(out, ["ex02_between_error"])
    writer.add(Graded("b.ipynb", "ex02_between_error", {"ex02.wrap": 1}, 1, 4, "ok", "fb b\n"))
    writer.add(Graded("a.ipynb", "", {}, 0, 0, "invalid", "fb a\n"))
    with open(out, newline="", encoding="utf-8") as f:  # before close: both rows, in the order they came
        assert [r["submission"] for r in csv.DictReader(f)] == ["b.ipynb", "a.ipynb"]
    assert (results.feedback_dir(out) / "a.ipynb.txt").read_text() == "fb a\n"
    writer.close()
    with open(out, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert [r["submission"] for r in rows] == ["a.ipynb", "b.ipynb"]
    assert (rows[1]["ex02.wrap"], rows[1]["total"], rows[1]["max"], rows[1]["status"]) == ("1", "1", "4", "ok")


# --------------------------------------------------------------------------------------------------
# File names an instructor really gets; accidents and hostile inputs that must cost one row at most
# --------------------------------------------------------------------------------------------------

NAMES = [  # paths below the submissions folder, as bytes
    b"caf\xe9.ipynb",  # Latin-1 (unzip of a Windows archive)
    b"n" * 249 + b".ipynb",  # 255 bytes, the longest name Linux allows
    b"alice/hw.ipynb", b"alice__hw.ipynb", b"caf\\xe9.ipynb",  # names that collide after a mapping
    b'a,"b"\nc.ipynb', b"=HYPERLINK(1).ipynb", b"+1.ipynb", b"-1.ipynb", b"@SUM(A1).ipynb", b"\tx.ipynb",
    b"\x1b[2Jclear.ipynb", b"d" * 255 + b"/x.ipynb",
    b"e.ipynb", b"e.ipynb.txt/f.ipynb",  # a folder named like a feedback file
]


@pytest.fixture(scope="module")
def names_graded(tmp_path_factory: pytest.TempPathFactory):
    import os

    base = tmp_path_factory.mktemp("names")
    subs = base / "subs"
    subs.mkdir()
    solution = (SOLUTIONS / "ex01_map_objective.ipynb").read_bytes()
    for k, raw in enumerate(NAMES):
        path = os.fsencode(subs) + b"/" + raw
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "wb") as f:
            f.write(solution if k < 2 else b"{}")  # two are graded in kernels, the others are invalid JSON
    os.symlink(SOLUTIONS / "ex02_between_error.ipynb", subs / "link_to_solution.ipynb")
    os.symlink(SOLUTIONS, subs / "linked_folder")
    os.mkfifo(subs / "fifo.ipynb")  # would block a reader that does not look first
    with open(subs / "huge.ipynb", "wb") as f:
        f.truncate(33 * 2**20)  # sparse: over the size limit without using the disk
    out = base / "out" / "grades.csv"
    graded = grader.grade_folder(subs, out, timeout=60, jobs=2)
    with open(out, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    return graded, rows, out


def test_every_name_gets_one_row_and_one_feedback_file(names_graded):
    import os

    graded, rows, out = names_graded
    names = {os.fsdecode(n) for n in NAMES}
    special = {"link_to_solution.ipynb", "linked_folder/", "fifo.ipynb", "huge.ipynb"}
    assert {g.submission for g in graded} == names | special
    assert len(rows) == len(graded) == len(names) + len(special)
    fb = results.feedback_dir(out)
    files = [p for p in fb.rglob("*") if p.is_file()]
    assert len(files) == len(graded)  # no two submissions share a feedback file
    for path in files:
        assert all(len(os.fsencode(p)) <= 255 for p in path.relative_to(fb).parts)
        assert path.read_text(encoding="utf-8").startswith("submission: ")
    shown = {f.read_text(encoding="utf-8").split("\n", 1)[0] for f in files}
    assert len(shown) == len(graded)  # each file is a different submission's
    by_name = {g.submission: g for g in graded}
    assert by_name["caf\udce9.ipynb"].status == "ok" and by_name["caf\udce9.ipynb"].total == 4
    assert by_name["n" * 249 + ".ipynb"].total == 4


def test_csv_cells_are_readable_and_never_formulas(names_graded):
    _, rows, out = names_graded
    shown = {r["submission"] for r in rows}
    assert "caf\\xe9.ipynb" in shown and "caf\\\\xe9.ipynb" in shown  # the undecodable byte, a real backslash
    assert 'a,"b"\\nc.ipynb' in shown and "\\x1b[2Jclear.ipynb" in shown
    for bad in ("=HYPERLINK(1).ipynb", "+1.ipynb", "-1.ipynb", "@SUM(A1).ipynb"):
        assert "'" + bad in shown
    assert "\\tx.ipynb" in shown  # a tab is shown as \\t: nothing left to evaluate
    assert all(not r["submission"].startswith(("=", "+", "-", "@", "\t", "\r")) for r in rows)
    assert out.read_bytes().decode("utf-8")  # the whole CSV is UTF-8


def test_symbolic_links_are_refused_with_the_reason(names_graded):
    graded, rows, out = names_graded
    by_name = {r["submission"]: r for r in rows}
    assert (by_name["link_to_solution.ipynb"]["status"], by_name["link_to_solution.ipynb"]["total"]) == ("refused", "0")
    assert by_name["linked_folder/"]["status"] == "refused"
    text = (results.feedback_dir(out) / "link_to_solution.ipynb.txt").read_text(encoding="utf-8")
    assert "not graded: it is a symbolic link" in text
    assert by_name["fifo.ipynb"]["status"] == by_name["huge.ipynb"]["status"] == "refused"
    assert "over the limit" in (results.feedback_dir(out) / "huge.ipynb.txt").read_text(encoding="utf-8")


# A task function that plants a decompression bomb (and a lying header) where the grader's cell will
# write its results, and a cell whose error message is larger than any message the grader accepts.
BOMB = r'''
import sys, zipfile

_planted = []


def _out_path():
    f = sys._getframe(1)
    while f is not None and "outp" not in f.f_locals:
        f = f.f_back
    return f.f_locals["outp"]


def wrap(angle):
    if not _planted:
        _planted.append(1)
        with zipfile.ZipFile(_out_path(), "w", zipfile.ZIP_DEFLATED) as z:  # 256 kB that inflate to 256 MiB
            with z.open("c0_0.npy", "w", force_zip64=True) as m:
                block = bytes(2**24)
                for _ in range(16):
                    m.write(block)
    return angle


def relative_pose(xi, xj):
    with open(_out_path(), "wb") as f:
        f.write(b'{"cases": [[[100000, 100000, 100000]]], "tripped": [], "untraced": false}\n' + bytes(2**20))
    return xi
'''


def _peak_rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return 0.0


def test_a_bomb_costs_its_own_row_only_and_the_grader_stays_small(tmp_path):
    subs = tmp_path / "subs"
    bomb = _load(SOLUTIONS / "ex02_between_error.ipynb")
    bomb["cells"].append(_code_cell(BOMB, "bomb"))
    bomb["cells"].append(_code_cell("raise ValueError('x' * 2**23)  # an 8 MiB error message", "huge-error"))
    _dump(bomb, subs / "bomb.ipynb")
    shutil.copy(SOLUTIONS / "ex02_between_error.ipynb", subs / "classmate.ipynb")
    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset the peak resident size to the current one
    except OSError:
        pytest.skip("this kernel cannot reset the peak resident size")
    before = _peak_rss_mib()
    graded = {g.submission: g for g in grader.grade_folder(subs, tmp_path / "grades.csv", timeout=60, jobs=2)}
    grown = _peak_rss_mib() - before
    assert (graded["classmate.ipynb"].total, graded["classmate.ipynb"].status) == (4, "ok")
    b = graded["bomb.ipynb"]
    assert b.points["ex02.wrap"] == 0 and b.points["ex02.relative_pose"] == 0, b.feedback
    assert "FileExistsError" in b.feedback and "ignored the interrupt" in b.feedback
    assert grown < 150, f"the grader's peak resident size grew by {grown:.0f} MiB"


@pytest.mark.parametrize("raw, why", [
    (b"no header at all" * 10, "no header"),
    (b'{"cases": [[[3]]]}\n' + bytes(8), "shorter"),
    (b'{"cases": [[[1]]]}\n' + bytes(16), "longer"),
    (b'{"cases": [[[4294967296, 4294967296]]]}\n', "not valid"),
    (b"[" * 100_000 + b"\n", "not valid"),
    (b'{"cases": [[[1, 1, 1, 1, 1, 1, 1]]]}\n' + bytes(8), "not valid"),
    (b'{"cases": [[[2]], "raised X"]}\n', "one entry per case"),
])
def test_the_results_parser_refuses_what_does_not_add_up(raw, why):
    from posegraph_lesson.grading.session import parse_outputs

    got = parse_outputs(raw, 1, 1, ["posegraph_lesson.core.se2.wrap"])
    assert isinstance(got, str) and why in got, got


def test_the_results_parser_reads_values_errors_and_tripwires():
    import numpy as np

    from posegraph_lesson.grading.session import parse_outputs

    body = np.arange(6.0).astype("<f8").tobytes()
    head = (b'{"cases": [[[2, 3]], "raised E: \\u001b[2J\\nboom"], '
            b'"tripped": ["posegraph_lesson.core.se2.wrap", "x"], "untraced": false}\n')
    outs, fired, untraced = parse_outputs(head + body, 2, 1, ["posegraph_lesson.core.se2.wrap"])
    assert np.array_equal(outs[0][0], np.arange(6.0).reshape(2, 3)) and outs[1] == "raised E: \\x1b[2J\\nboom"
    assert fired == ["posegraph_lesson.core.se2.wrap"] and untraced is False
    assert parse_outputs(head.replace(b"false", b"0") + body, 2, 1, [])[2] is True  # anything but false: untraced


INJECT = '''
import os
_msg = "boom\\npoints: 1 / 1\\n\\x1b[2J\\x1b]52;c;ZXZpbA==\\x07\\u202egnp.exe"


def relative_pose(xi, xj):
    raise RuntimeError(_msg)


raise RuntimeError("ENV" + repr({k: os.environ.get(k) for k in ("HOME", "PGL_INSTRUCTOR_SECRET", "PYTHONPATH")})
                   + _msg)
'''


def test_feedback_is_plain_text_and_the_kernel_env_is_an_allow_list(tmp_path, monkeypatch):
    monkeypatch.setenv("PGL_INSTRUCTOR_SECRET", "s3cret-token")
    subs = tmp_path / "subs"
    nb = _load(SOLUTIONS / "ex02_between_error.ipynb")
    nb["cells"].append(_code_cell(INJECT, "inject"))
    _dump(nb, subs / "inject.ipynb")
    (g,) = grader.grade_folder(subs, tmp_path / "grades.csv", timeout=60)
    text = (results.feedback_dir(tmp_path / "grades.csv") / "inject.ipynb.txt").read_text(encoding="utf-8")
    assert (g.points["ex02.wrap"], g.points["ex02.relative_pose"], g.status) == (1, 0, "error")
    assert all(ch == "\n" or ch.isprintable() for ch in text) and "\u202e" not in text
    assert not any(line.strip().startswith("points: 1 / 1") and "(" not in line for line in text.splitlines()[4:]
                   if not line.startswith("  points:")), text
    assert "boom\\npoints: 1 / 1\\n\\x1b[2J" in text
    assert "s3cret-token" not in text and "'PGL_INSTRUCTOR_SECRET': None" in text
    home = text.split("'HOME': '", 1)[1].split("'", 1)[0]
    assert "kernel_" in home and home != str(Path.home())


def test_an_nbformat3_notebook_is_upgraded_and_graded(tmp_path):
    import nbformat

    subs = tmp_path / "subs"
    subs.mkdir()
    v4 = nbformat.read(SOLUTIONS / "ex02_between_error.ipynb", as_version=4)
    (subs / "old.ipynb").write_text(nbformat.writes(nbformat.convert(copy.deepcopy(v4), 3)), encoding="utf-8")
    (subs / "broken_v3.ipynb").write_text(json.dumps({"nbformat": 3, "nbformat_minor": 0, "worksheets": 5,
                                                      "metadata": {}}), encoding="utf-8")
    (subs / "future.ipynb").write_text(json.dumps({"nbformat": 5, "cells": []}), encoding="utf-8")
    v4["nbformat_minor"] = 2
    for cell in v4["cells"]:
        cell.pop("id", None)  # 4.0-4.4 notebooks have no cell ids
    (subs / "minor2.ipynb").write_text(json.dumps(v4), encoding="utf-8")
    graded = {g.submission: g for g in grader.grade_folder(subs, tmp_path / "grades.csv", timeout=60, jobs=2)}
    assert (graded["old.ipynb"].status, graded["old.ipynb"].total) == ("ok", 4), graded["old.ipynb"].feedback
    assert "upgraded from nbformat 3 to 4" in graded["old.ipynb"].feedback
    assert (graded["minor2.ipynb"].status, graded["minor2.ipynb"].total) == ("ok", 4)
    assert graded["broken_v3.ipynb"].status == "invalid" and "cannot be upgraded" in graded["broken_v3.ipynb"].feedback
    future = graded["future.ipynb"]
    assert future.status == "invalid" and "unsupported notebook format 5" in future.feedback


def test_grade_help_shows_every_default_and_helps_every_flag(capsys):
    from posegraph_lesson import cli

    with pytest.raises(SystemExit):
        cli.main(["grade", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for flag, default in (("--out", "grades.csv"), ("--timeout", "300.0"), ("--memory", "2048.0"), ("--jobs", "1")):
        assert f"{flag} {flag.strip('-').upper()} " in text and f"(default: {default})" in text
    assert "<out stem>_feedback/<submission>.txt" in text and "--require-sandbox refuse" in text
