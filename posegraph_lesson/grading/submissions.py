"""Reading submissions: which files, which exercise, which cells the grader runs.

The exercise is told from the cells' metadata (``posegraph_lesson.exercise``) and cell ids
(``ex02_between_error-...``), never from the file name: students rename files. A notebook without
either (functions pasted into a new notebook) is identified by the names of the functions it
defines, when they point to one exercise only.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from ..exercises.catalogue import EXERCISES


def find_submissions(folder: str | Path) -> list[Path]:
    """Every ``*.ipynb`` under ``folder`` (recursively), sorted; checkpoint and hidden folders skipped."""
    root = Path(folder)
    out = []
    for p in sorted(root.rglob("*.ipynb")):
        rel = p.relative_to(root).parts
        if any(part.startswith(".") for part in rel[:-1]) or not p.is_file():
            continue
        out.append(p)
    return out


def _cell_source(cell: dict) -> str:
    src = cell.get("source", "")
    return "".join(str(s) for s in src) if isinstance(src, list) else str(src)


def identify(nb: dict) -> str | None:
    """The exercise a notebook belongs to, from its metadata and cell ids (None if unknown).

    Each cell votes with its ``posegraph_lesson.exercise`` metadata and with the exercise prefix of its
    id; the notebook's own metadata votes too. The most voted known exercise wins.
    """
    votes: dict[str, int] = {}

    def vote(name: Any) -> None:
        if isinstance(name, str) and name in EXERCISES:
            votes[name] = votes.get(name, 0) + 1

    meta = nb.get("metadata", {}) if isinstance(nb, dict) else {}
    if isinstance(meta, dict) and isinstance(meta.get("posegraph_lesson"), dict):
        vote(meta["posegraph_lesson"].get("exercise"))
    for cell in nb.get("cells", []) if isinstance(nb, dict) else []:
        if not isinstance(cell, dict):
            continue
        cm = cell.get("metadata", {})
        if isinstance(cm, dict) and isinstance(cm.get("posegraph_lesson"), dict):
            vote(cm["posegraph_lesson"].get("exercise"))
        cid = cell.get("id")
        if isinstance(cid, str) and "-" in cid:
            vote(cid.split("-", 1)[0])
    if not votes:
        return None
    return max(votes.items(), key=lambda kv: kv[1])[0]


_DEF = re.compile(r"^def\s+([A-Za-z_]\w*)\s*\(", re.M)


def identify_by_functions(nb: dict) -> tuple[str | None, str]:
    """The one exercise whose task functions the notebook defines most of, and a sentence saying why.

    Returns ``(None, reason)`` when no exercise's function is defined, or when two exercises tie.
    """
    defined = set()
    for cell in nb.get("cells", []):
        if isinstance(cell, dict) and cell.get("cell_type") == "code":
            defined.update(_DEF.findall(_cell_source(cell)))
    hits = {ex: [t.function for t in tasks if t.function in defined] for ex, tasks in EXERCISES.items()}
    best = max((len(v) for v in hits.values()), default=0)
    if best == 0:
        return None, "unknown exercise: no cell carries this course's exercise metadata or cell ids, and no " \
                     "code cell defines a function of an exercise"
    top = [ex for ex, v in hits.items() if len(v) == best]
    if len(top) > 1:
        return None, f"unknown exercise: no exercise metadata, and the functions it defines fit {' and '.join(top)} " \
                     "equally well"
    ex = top[0]
    return ex, (f"no exercise metadata: graded as {ex} because it defines {', '.join(hits[ex])}")


def _is_check_cell(cell: dict, exercise: str) -> bool:
    meta = cell.get("metadata")
    meta = meta.get("posegraph_lesson") if isinstance(meta, dict) else None
    if isinstance(meta, dict) and meta.get("role") == "check":
        return True
    cid = cell.get("id", "")
    return isinstance(cid, str) and cid.startswith(exercise + "-") and cid.endswith("-check")


def student_cells(nb: dict, exercise: str) -> list[tuple[int, str, str]]:
    """(position, id, source) of the code cells the grader runs: every code cell but the check cells."""
    out = []
    for k, cell in enumerate(nb.get("cells", [])):
        if not isinstance(cell, dict) or cell.get("cell_type") != "code" or _is_check_cell(cell, exercise):
            continue
        out.append((k, str(cell.get("id", "")), _cell_source(cell)))
    return out


def read_notebook(data: bytes) -> tuple[dict | None, str]:
    """The notebook JSON of a submission's bytes, or None and what is wrong with it."""
    try:
        nb = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        return None, f"cannot read the file ({type(exc).__name__}: {exc})"
    except json.JSONDecodeError as exc:
        return None, f"not valid notebook JSON ({exc})"
    if not isinstance(nb, dict) or not isinstance(nb.get("cells"), list):
        return None, "not a Jupyter notebook (no list of cells)"
    if nb.get("nbformat") != 4:
        return None, f"unsupported notebook format {nb.get('nbformat')!r} (need nbformat 4)"
    return nb, ""
