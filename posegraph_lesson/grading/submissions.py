"""Reading submissions: which files, which exercise, which cells the grader runs.

The exercise is told from the cells' metadata (``posegraph_lesson.exercise``) and cell ids
(``ex02_between_error-...``), never from the file name: students rename files. A notebook without
either (functions pasted into a new notebook) is identified by the names of the functions it
defines, when they point to one exercise only.
"""

from __future__ import annotations

import errno
import json
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..exercises.catalogue import EXERCISES


@dataclass
class Submission:
    """One notebook found in the submissions folder.

    Attributes
    ----------
    name : its path relative to the folder, ``/``-separated (undecodable bytes as surrogate escapes)
    path : where it is
    refused : why it is not graded (a symbolic link, a special file, too large), or ``""``
    copy : the grader's private copy (set by :func:`find_submissions` when it copies)
    """

    name: str
    path: Path
    refused: str = ""
    copy: Path | None = None


def snapshot(path: str | os.PathLike, limit: int) -> bytes | str:
    """The bytes of the regular file ``path`` (never through a symbolic link), or why it cannot be read."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "it is a symbolic link (links are not followed: hand in the notebook itself)"
        return f"cannot read the file ({type(exc).__name__}: {exc.strerror})"
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            return "it is not a regular file"
        if st.st_size > limit:
            return f"the file has {st.st_size} bytes, over the limit of {limit}"
        data = f.read(limit + 1)
    return data if len(data) <= limit else f"the file grew past the limit of {limit} bytes"


def _walk(root: Path) -> list[Submission]:
    """Every ``*.ipynb`` below ``root`` (links to files and folders listed as refused, never followed)."""
    found = []
    for top, dirs, files in os.walk(root, followlinks=False):
        rel = Path(top).relative_to(root).parts
        for d in list(dirs):
            if (Path(top) / d).is_symlink():
                dirs.remove(d)
                found.append(Submission("/".join((*rel, d)) + "/", Path(top) / d,
                                        "it is a symbolic link to a folder (links are not followed)"))
            elif d.startswith("."):
                dirs.remove(d)  # .ipynb_checkpoints, .git, ...
        for f in files:
            if f.endswith(".ipynb"):
                found.append(Submission("/".join((*rel, f)), Path(top) / f))
    return sorted(found, key=lambda s: s.name)


def find_submissions(folder: str | Path, copies: str | Path | None = None,
                     limit: int = 32 * 2**20) -> list[Submission]:
    """Every ``*.ipynb`` under ``folder`` (recursively), sorted by name; hidden folders skipped.

    With ``copies`` (a new folder, created mode 0700) each notebook is read once, never through a
    link, and copied there; a link, a special file or a file over ``limit`` bytes gets ``refused``.
    """
    subs = _walk(Path(folder))
    if copies is None:
        return subs
    dest = Path(copies)
    dest.mkdir(mode=0o700)
    for k, sub in enumerate(subs):
        if sub.refused:
            continue
        data = snapshot(sub.path, limit)
        if isinstance(data, str):
            sub.refused = data
            continue
        sub.copy = dest / f"{k:05d}.ipynb"
        sub.copy.write_bytes(data)
    return subs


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


def _upgraded(nb: dict) -> tuple[dict | None, str]:
    """A notebook of an older format converted to nbformat 4 (with a note), or None and why not."""
    import nbformat

    version = nb.get("nbformat")
    if not isinstance(version, int) or not 1 <= version <= 3:
        return None, f"unsupported notebook format {version!r} (need nbformat 4, or 1 to 3 to upgrade)"
    try:
        new = nbformat.convert(nbformat.from_dict(nb), 4)
    except Exception as exc:  # noqa: BLE001 - nbformat raises many kinds on a malformed old notebook
        return None, f"nbformat {version} notebook that cannot be upgraded ({type(exc).__name__}: {exc})"
    return json.loads(json.dumps(new)), f"upgraded from nbformat {version} to 4 before grading"


def read_notebook(data: bytes, limit: int = 32 * 2**20) -> tuple[dict | None, str]:
    """The notebook JSON of a submission's bytes (older formats upgraded), or None and what is wrong.

    The second value is a note when the notebook was upgraded, else ``""``.
    """
    if len(data) > limit:
        return None, f"the file has {len(data)} bytes, over the limit of {limit}"
    if not data:
        return None, "the file is empty"
    try:
        nb = json.loads(data.decode("utf-8-sig"))
    except UnicodeDecodeError as exc:
        return None, f"cannot read the file: not UTF-8 ({exc.reason} at byte {exc.start})"
    except json.JSONDecodeError as exc:
        return None, f"not valid notebook JSON ({exc})"
    except RecursionError:
        return None, "not a notebook: its JSON is nested too deeply"
    if not isinstance(nb, dict):
        return None, "not a Jupyter notebook (the JSON is not an object)"
    note = ""
    if nb.get("nbformat") != 4:
        nb, note = _upgraded(nb)
        if nb is None:
            return None, note
    if not isinstance(nb.get("cells"), list):
        return None, "not a Jupyter notebook (no list of cells)"
    return nb, note
