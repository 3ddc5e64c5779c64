"""Generate the student exercises from the solution notebooks (``make exercises``).

Usage: ``python -m posegraph_lesson.grading.generator solutions exercises``

``solutions/`` is the single source of the text and code; the exercise modules
(:mod:`posegraph_lesson.exercises.catalogue`) are the single source of the points. First the
metadata of every solution cell is written from the catalogue (:func:`sync_metadata`; a solution
whose metadata changed is rewritten in place, outputs kept):

* every cell: ``nbgrader`` (schema 3, ``grade_id`` = the cell id) and ``posegraph_lesson.exercise``;
* a task's solution cell ``<ex>-<task>-solution``: an nbgrader solution cell with the task's points;
* its check cell ``<ex>-<task>-check``: a locked nbgrader test cell with the task's points, whose
  source is written too (``check("<ex>", "<task>", <function>)``);
* a question's answer cell ``<ex>-<question>-answer`` (Markdown): a manually graded nbgrader
  solution cell with the question's points;
* the notebook: ``posegraph_lesson = {exercise, max_points (automatic), manual_points}`` and the
  kernelspec of the course's kernel (:data:`KERNELSPEC`, so a notebook does not open as modified).

Then each ``solutions/*.ipynb`` becomes ``exercises/<same name>``:

* outputs and execution counts cleared; cell ids and all metadata kept (nbgrader's and ours);
* in code cells, every block from a ``### BEGIN SOLUTION`` line to its ``### END SOLUTION`` line is
  replaced by the block's **stub**: the lines inside it written ``### STUB: <code>``, with the
  ``### STUB: `` prefix removed, at the indentation of the ``### BEGIN SOLUTION`` line, the first
  one followed by ``  # YOUR CODE HERE``. A block without a ``### STUB:`` line is an error (an
  exercise must still run top to bottom, so every placeholder is written by hand, well shaped);
* Markdown answer cells (``posegraph_lesson.role == "answer"``) become ``YOUR ANSWER HERE``;
* cells with ``posegraph_lesson.role == "solution_only"`` are dropped;
* the JSON is written by :func:`nbformat.writes` (sorted keys, one-space indent) plus a final newline,
  so the output depends on the source only; never reformat the generated files (nbgrader checksums cells).

Stale ``.ipynb`` files in the output folder with no source are removed. nbgrader's own
``generate_assignment`` gives the same student version when its ``ClearSolutions`` step is
:class:`posegraph_lesson.grading.nbgrader_stubs.ClearSolutionsWithStubs` (the same stubs).
"""

from __future__ import annotations

import argparse
import copy
import sys
from collections.abc import Sequence
from pathlib import Path

import nbformat

from ..exercises.catalogue import get_exercise
from ..exercises.judging import Exercise

BEGIN = "### BEGIN SOLUTION"
END = "### END SOLUTION"
STUB = "### STUB:"
CODE_MARK = "  # YOUR CODE HERE"
ANSWER_STUB = "YOUR ANSWER HERE"
#: The kernel ``make`` registers (``ipykernel install --name python3 --display-name ...``). Every committed
#: notebook stores it: JupyterLab rewrites a differing stored kernelspec on opening, which marks the notebook
#: modified. ``tools/execute_notebooks.py`` writes it too.
KERNELSPEC = {"display_name": "Python 3 (posegraph-lesson)", "language": "python", "name": "python3"}


def _role(cell: nbformat.NotebookNode) -> str:
    return str(cell.get("metadata", {}).get("posegraph_lesson", {}).get("role", ""))


def strip_source(source: str, where: str = "cell") -> str:
    """Replace every solution block of a code cell's source by its stub.

    Parameters
    ----------
    source : str
        The cell's source.
    where : str
        Names the cell in error messages.

    Raises
    ------
    ValueError
        For an unterminated or nested block, an END without BEGIN, or a block without a stub.
    """
    out: list[str] = []
    block: list[str] | None = None
    indent = ""
    for n, line in enumerate(source.split("\n"), start=1):
        s = line.strip()
        if s == BEGIN:
            if block is not None:
                raise ValueError(f"{where}, line {n}: nested {BEGIN!r}")
            block, indent = [], line[: len(line) - len(line.lstrip())]
        elif s == END:
            if block is None:
                raise ValueError(f"{where}, line {n}: {END!r} without {BEGIN!r}")
            stubs = [b.lstrip()[len(STUB):] for b in block if b.lstrip().startswith(STUB)]
            stubs = [st[1:] if st.startswith(" ") else st for st in stubs]
            if not stubs:
                raise ValueError(f"{where}, line {n}: solution block has no '{STUB} <code>' line; write the "
                                 "well-shaped placeholder the exercise should run with")
            out.extend(indent + st + (CODE_MARK if k == 0 else "") for k, st in enumerate(stubs))
            block = None
        elif block is not None:
            block.append(line)
        else:
            out.append(line)
    if block is not None:
        raise ValueError(f"{where}: {BEGIN!r} is never closed by {END!r}")
    return "\n".join(out)


def _cell_meta(cell: nbformat.NotebookNode, ex: Exercise, where: str) -> tuple[dict, dict]:
    """The (nbgrader, posegraph_lesson) metadata of one cell, from its id and the catalogue."""
    cid = str(cell.get("id", ""))
    ours = {"exercise": ex.name, "role": _role(cell) or "text"}
    nbg = {"grade": False, "grade_id": cid, "locked": True, "schema_version": 3, "solution": False}
    tasks = {f"{ex.name}-{t.name}-{kind}": (t, kind) for t in ex.tasks for kind in ("solution", "check")}
    questions = {m.cell_id: m for m in ex.manual}
    if cid in tasks:
        task, kind = tasks[cid]
        ours.update(role=kind, task=task.name, points=task.points)
        if kind == "solution":
            nbg.update(locked=False, solution=True)
        else:
            nbg.update(grade=True, points=task.points)
    elif cid in questions:
        if cell.cell_type != "markdown":
            raise ValueError(f"{where}: an answer cell must be Markdown")
        m = questions[cid]
        ours.update(role="answer", task=m.name, points=m.points)
        nbg.update(grade=True, locked=False, solution=True, points=m.points)
    elif ours["role"] in ("solution", "check", "answer"):
        raise ValueError(f"{where}: role {ours['role']!r} but no task or question of {ex.name} has this cell id")
    return nbg, ours


def sync_metadata(nb: nbformat.NotebookNode, name: str = "notebook") -> bool:
    """Write the points and roles of the catalogue into a solution notebook; True if anything changed.

    Raises
    ------
    ValueError
        For a notebook of no known exercise, a task or question without its cells, or a cell whose
        role does not match its id.
    """
    ex = get_exercise(str(nb.metadata.get("posegraph_lesson", {}).get("exercise", "")))
    before = copy.deepcopy(nb)
    ids = set()
    for cell in nb.cells:
        nbg, ours = _cell_meta(cell, ex, f"{name}: cell {cell.get('id', '?')}")
        cell.metadata["nbgrader"], cell.metadata["posegraph_lesson"] = nbg, ours
        if ours["role"] == "check":
            task = next(t for t in ex.tasks if t.name == ours["task"])
            cell.source = f'check("{ex.name}", "{task.name}", {task.function})'
        ids.add(cell.get("id"))
    wanted = {f"{ex.name}-{t.name}-{k}" for t in ex.tasks for k in ("solution", "check")}
    wanted |= {m.cell_id for m in ex.manual}
    if wanted - ids:
        raise ValueError(f"{name}: cells missing for the catalogue's tasks and questions: {sorted(wanted - ids)}")
    nb.metadata["posegraph_lesson"] = {"exercise": ex.name, "max_points": ex.auto_points,
                                       "manual_points": ex.manual_points}
    nb.metadata["kernelspec"] = dict(KERNELSPEC)
    return nb != before


def make_exercise(nb: nbformat.NotebookNode, name: str = "notebook") -> nbformat.NotebookNode:
    """The student version of a solution notebook (a new object; ``nb`` is not modified)."""
    ex = copy.deepcopy(nb)
    cells = []
    for cell in ex.cells:
        role = _role(cell)
        if role == "solution_only":
            continue
        where = f"{name}: cell {cell.get('id', '?')}"
        if cell.cell_type == "code":
            cell.outputs = []
            cell.execution_count = None
            cell.source = strip_source(cell.source, where)
        elif cell.cell_type == "markdown" and role == "answer":
            cell.source = ANSWER_STUB
        elif BEGIN in cell.source:
            cell.source = strip_source(cell.source, where)
        for key in ("execution", "collapsed", "scrolled", "ExecuteTime"):
            cell.metadata.pop(key, None)
        cells.append(cell)
    ex.cells = cells
    ex.metadata.pop("widgets", None)
    return ex


def render(nb: nbformat.NotebookNode) -> str:
    """The exact text written for a notebook (deterministic)."""
    text = nbformat.writes(nb)
    return text if text.endswith("\n") else text + "\n"


def expected_exercises(src_dir: str | Path) -> dict[str, str]:
    """File name -> text of every exercise generated from ``src_dir/*.ipynb``."""
    out = {}
    for path in sorted(Path(src_dir).glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        sync_metadata(nb, path.name)
        out[path.name] = render(make_exercise(nb, path.name))
    return out


def sync_solutions(src_dir: str | Path) -> list[Path]:
    """Rewrite the solutions whose metadata disagrees with the catalogue (outputs kept); those paths."""
    changed = []
    for path in sorted(Path(src_dir).glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        if sync_metadata(nb, path.name):
            nbformat.write(nb, path)
            changed.append(path)
    return changed


def generate(src_dir: str | Path, out_dir: str | Path) -> list[Path]:
    """Write the exercises of ``src_dir`` into ``out_dir``; returns the paths written."""
    src, dst = Path(src_dir), Path(out_dir)
    if not src.is_dir():
        raise ValueError(f"solutions folder {src} does not exist")
    if src.resolve() == dst.resolve():
        raise ValueError("the exercises folder must differ from the solutions folder")
    sync_solutions(src)
    texts = expected_exercises(src)
    if not texts:
        raise ValueError(f"no .ipynb files in {src}")
    dst.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in texts.items():
        path = dst / name
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
        written.append(path)
    for stale in dst.glob("*.ipynb"):
        if stale.name not in texts:
            stale.unlink()
    return written


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m posegraph_lesson.grading.generator",
                                description=__doc__.split("\n")[0])
    p.add_argument("solutions")
    p.add_argument("exercises")
    args = p.parse_args(argv)
    try:
        paths = generate(args.solutions, args.exercises)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
