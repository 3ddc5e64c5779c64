"""Exercises are generated from the solutions (one source) and both follow the cell conventions.

``solutions/`` is committed executed (strict nbval in ``make test``), ``exercises/`` committed
stripped and identical to what ``python -m posegraph_lesson.grading.generator solutions exercises``
writes. Whether each solution scores full marks and each untouched exercise zero through the real
grader is tested in ``test_grading.py`` (one shared grading run).
"""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import nbformat
import pytest

from posegraph_lesson import exercises
from posegraph_lesson.grading import generator as exercise_gen

ROOT = Path(__file__).resolve().parents[1]
SOLUTIONS = ROOT / "solutions"
EXERCISES = ROOT / "exercises"
NAMES = sorted(p.name for p in SOLUTIONS.glob("*.ipynb"))


def _nb(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def _src(cell: dict) -> str:
    return "".join(cell["source"]) if isinstance(cell["source"], list) else cell["source"]


def _role(cell: dict) -> str:
    return cell["metadata"].get("posegraph_lesson", {}).get("role", "")


def test_one_solution_per_exercise():
    assert NAMES == [f"{ex}.ipynb" for ex in exercises.EXERCISES]


def test_committed_exercises_match_the_generator():
    expected = exercise_gen.expected_exercises(SOLUTIONS)
    committed = {p.name: p.read_text(encoding="utf-8") for p in EXERCISES.glob("*.ipynb")}
    assert sorted(committed) == sorted(expected), "exercises/ and solutions/ hold different notebooks"
    stale = [name for name in expected if committed[name] != expected[name]]
    assert not stale, f"exercises out of date with solutions: {stale}; run `make exercises`"


@pytest.mark.parametrize("name", NAMES)
def test_solution_cell_conventions(name):
    nb = _nb(SOLUTIONS / name)
    ex = name[: -len(".ipynb")]
    spec = exercises.get_exercise(ex)
    assert nb["metadata"]["posegraph_lesson"] == {"exercise": ex, "max_points": spec.auto_points,
                                                  "manual_points": spec.manual_points}
    ids = [c["id"] for c in nb["cells"]]
    assert len(ids) == len(set(ids)) and all(i.startswith(ex + "-") for i in ids)
    seen: dict[str, list[str]] = {}
    for cell in nb["cells"]:
        nbg, ours = cell["metadata"]["nbgrader"], cell["metadata"]["posegraph_lesson"]
        assert nbg["schema_version"] == 3 and nbg["grade_id"] == cell["id"]
        assert ours["exercise"] == ex
        role = ours["role"]
        if role in ("solution", "check", "answer"):
            seen.setdefault(ours["task"], []).append(role)
        if role == "solution":
            src = _src(cell)
            assert nbg["solution"] and not nbg["grade"] and not nbg["locked"]
            assert "### BEGIN SOLUTION" in src and "### END SOLUTION" in src and "### STUB:" in src
            assert f"def {exercises.get_task(ex, ours['task']).function}(" in src
        elif role == "check":
            t = exercises.get_task(ex, ours["task"])
            assert nbg["grade"] and nbg["locked"] and not nbg["solution"] and nbg["points"] == t.points
            assert _src(cell) == f'check("{ex}", "{t.name}", {t.function})'
        elif role == "answer":
            m = next(m for m in spec.manual if m.name == ours["task"])
            assert cell["cell_type"] == "markdown" and cell["id"] == m.cell_id
            assert nbg["solution"] and nbg["grade"] and not nbg["locked"] and nbg["points"] == m.points
        else:
            assert nbg["locked"] and not nbg["solution"] and not nbg["grade"]
    assert seen == {**{t.name: ["solution", "check"] for t in spec.tasks}, **{m.name: ["answer"] for m in spec.manual}}


@pytest.mark.parametrize("name", NAMES)
def test_points_come_from_the_catalogue(name):
    """The generator writes the metadata from the exercise modules; the committed notebooks agree with it."""
    nb = nbformat.read(SOLUTIONS / name, as_version=4)
    assert not exercise_gen.sync_metadata(nb, name), "solution metadata out of date: run `make exercises`"
    ex = name[: -len(".ipynb")]
    for t in exercises.get_exercise(ex).tasks:  # the task's heading states its points
        heading = next(c for c in nb.cells if c.id == f"{ex}-{t.name}-task").source
        assert f"({t.points} point" in heading.split("\n")[0]
    for m in exercises.get_exercise(ex).manual:  # and each question's
        heading = next(c for c in nb.cells if c.id == f"{ex}-{m.name}").source
        assert f"({m.points} point" in heading.split("\n")[0] and "graded by hand" in heading.split("\n")[0]
    wrong = copy.deepcopy(nb)
    check_cell = next(c for c in wrong.cells if c.metadata["posegraph_lesson"]["role"] == "check")
    check_cell.metadata["nbgrader"]["points"] = 99
    assert exercise_gen.sync_metadata(wrong, name) and check_cell.metadata["nbgrader"]["points"] != 99


@pytest.mark.parametrize("name", NAMES)
def test_solutions_are_committed_executed_with_full_marks(name):
    nb = _nb(SOLUTIONS / name)
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert [c["execution_count"] for c in code] == list(range(1, len(code) + 1))
    for cell in code:
        if _role(cell) == "check":
            text = "".join("".join(o.get("text", "")) for o in cell["outputs"])
            points = cell["metadata"]["posegraph_lesson"]["points"]
            assert f"points: {points} / {points}" in text and "[FAIL]" not in text


@pytest.mark.parametrize("name", NAMES)
def test_exercises_are_stripped(name):
    nb = _nb(EXERCISES / name)
    for cell in nb["cells"]:
        src = _src(cell)
        assert "### BEGIN SOLUTION" not in src and "### STUB" not in src
        if cell["cell_type"] == "code":
            assert cell["outputs"] == [] and cell["execution_count"] is None
            if _role(cell) == "solution":
                assert "# YOUR CODE HERE" in src
        if _role(cell) == "answer":
            assert src == exercise_gen.ANSWER_STUB


@pytest.mark.parametrize("name", NAMES)
def test_untouched_exercise_runs_top_to_bottom_and_scores_zero(name, capsys, monkeypatch):
    monkeypatch.delenv("POSEGRAPH_LESSON_STRICT", raising=False)
    monkeypatch.chdir(EXERCISES)
    ns: dict = {}
    for cell in _nb(EXERCISES / name)["cells"]:
        if cell["cell_type"] == "code":
            exec(compile(_src(cell), name, "exec"), ns)  # no cell may raise
    out = capsys.readouterr().out
    ex = name[: -len(".ipynb")]
    for t in exercises.EXERCISES[ex]:
        assert f"points: 0 / {t.points} (every check must pass)" in out


# --- the generator --------------------------------------------------------------------------------


def test_stub_replaces_the_block_at_its_indentation():
    src = (
        "def f(n):\n"
        "    \"\"\"doc\"\"\"\n"
        "    ### BEGIN SOLUTION\n"
        "    ### STUB: m = 3 * n\n"
        "    ### STUB: return np.zeros((m, m))\n"
        "    secret = 42\n"
        "    return secret\n"
        "    ### END SOLUTION\n"
        "x = 1"
    )
    assert exercise_gen.strip_source(src) == (
        "def f(n):\n    \"\"\"doc\"\"\"\n    m = 3 * n  # YOUR CODE HERE\n    return np.zeros((m, m))\nx = 1"
    )


@pytest.mark.parametrize(("src", "match"), [
    ("### BEGIN SOLUTION\nx = 1\n### END SOLUTION", "no '### STUB:"),
    ("### BEGIN SOLUTION\n### STUB: x = 0\nx = 1", "never closed"),
    ("### END SOLUTION", "without"),
    ("### BEGIN SOLUTION\n### BEGIN SOLUTION\n", "nested"),
])
def test_malformed_blocks_are_errors(src, match):
    with pytest.raises(ValueError, match=match):
        exercise_gen.strip_source(src, "nb.ipynb: cell c1")


def test_make_exercise_clears_outputs_drops_solution_only_cells_and_keeps_metadata():
    nb = nbformat.read(SOLUTIONS / NAMES[0], as_version=4)
    extra = nbformat.v4.new_markdown_cell("instructors only", id="x-solution-only",
                                          metadata={"posegraph_lesson": {"role": "solution_only"}})
    nb.cells.append(extra)
    ex = exercise_gen.make_exercise(nb)
    assert "x-solution-only" not in [c.id for c in ex.cells]
    assert [c.metadata for c in ex.cells] == [c.metadata for c in nb.cells[:-1]]
    assert nb.cells[-1].id == "x-solution-only"  # the source object is untouched
    assert exercise_gen.render(ex) == exercise_gen.render(exercise_gen.make_exercise(nb))  # deterministic


def test_generate_writes_and_removes_stale(tmp_path):
    out = tmp_path / "ex"
    out.mkdir()
    (out / "old.ipynb").write_text("{}", encoding="utf-8")
    assert exercise_gen.main([str(SOLUTIONS), str(out)]) == 0
    assert sorted(p.name for p in out.glob("*.ipynb")) == NAMES
    assert (out / NAMES[1]).read_text(encoding="utf-8") == (EXERCISES / NAMES[1]).read_text(encoding="utf-8")
    with pytest.raises(ValueError, match="must differ"):
        exercise_gen.generate(SOLUTIONS, SOLUTIONS)
    assert exercise_gen.main([str(tmp_path / "missing"), str(out)]) == 2


@pytest.mark.parametrize("name", NAMES)
def test_solution_outputs_carry_no_rounding_noise(name):
    """Strict nbval compares these outputs on every CPU: verdicts and points only, no digits of a float."""
    for cell in _nb(SOLUTIONS / name)["cells"]:
        for out in cell.get("outputs", []):
            text = "".join(out.get("text", "")) + "".join(out.get("data", {}).get("text/plain", ""))
            assert not re.search(r"\d\.\d{4,}|\de[+-]?\d", text), (cell["id"], text)
            for line in text.splitlines():
                assert re.fullmatch(r"(ex\d\d_\w+ / \w+: .*|  \[ok\] .*|  points: \d+ / \d+)", line), line
