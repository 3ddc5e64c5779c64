"""Writing the grader's results as each submission finishes: one CSV row and one feedback file each.

The CSV (``grades.csv``) has ``submission, exercise, <one column per task>, <one per hand-graded
question>, total, max, manual_max, awaiting_hand_grading, status``. A task column holds the points
earned, a question column the word ``manual``; ``total`` and ``max`` count the automatic points,
``manual_max`` the points of the hand-graded questions and ``awaiting_hand_grading`` names those
questions with their points (``ex01.problem1 (2); ex01.problem2 (1)``).

Rows are appended (and flushed to disk) as submissions finish, so a crash loses nothing graded; when
the run ends the file is rewritten sorted by submission. The feedback of submission ``alice/hw.ipynb``
goes to ``<csv stem>_feedback/alice/hw.ipynb.txt`` beside the CSV. File names are kept as they are
where the file system allows; a name that is not valid UTF-8, holds control characters or would grow
past the 255-byte limit is written in a readable form (``\\xe9`` for an undecodable byte) with a short
hash of the original name appended (``...~3f9a0c12d4.txt``), so two names never share a file. CSV
cells that a spreadsheet would evaluate (starting with ``= + - @``, a tab or a carriage return) get a
leading ``'``, as OWASP recommends for CSV injection.
"""

from __future__ import annotations

import csv
import hashlib
import io
import os
import threading
from collections.abc import Iterable, Sequence
from pathlib import Path

from ..exercises.catalogue import CATALOGUE
from ..exercises.plaintext import readable

MANUAL = "manual"
NAME_MAX = 255  # bytes per file-name component (Linux, macOS, Windows)
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_cell(value: object) -> object:
    """A CSV cell that no spreadsheet evaluates: strings made readable and neutralised (OWASP)."""
    if not isinstance(value, str):
        return value
    text = readable(value)
    return "'" + text if text.startswith(_FORMULA_START) else text


def _fits(text: str, limit: int) -> str:
    """The longest prefix of ``text`` whose UTF-8 encoding has at most ``limit`` bytes."""
    raw = text.encode("utf-8")[:limit]
    return raw.decode("utf-8", errors="ignore")


def safe_component(name: str, suffix: str = "", force_tag: bool = False, key: str | None = None) -> str:
    """A file-name component for ``name + suffix`` that any file system accepts and no other name maps to.

    The hash, when one is added, is that of ``key`` (default: ``name``).
    """
    shown = readable(name)
    if not force_tag and shown == name and len(os.fsencode(name + suffix)) <= NAME_MAX and name not in ("", ".", ".."):
        return name + suffix
    tag = "~" + hashlib.sha256(os.fsencode(name if key is None else key)).hexdigest()[:10]
    return _fits(shown, NAME_MAX - len(tag) - len(suffix.encode("utf-8"))) + tag + suffix


def feedback_dir(out_csv: str | os.PathLike) -> Path:
    """Where the feedback files go: ``<csv stem>_feedback/`` beside the CSV."""
    out = Path(out_csv)
    return out.with_name(out.stem + "_feedback")


def feedback_relpath(submission: str) -> Path:
    """The feedback file of ``submission`` (a ``/``-separated relative path), relative to the feedback folder.

    A folder's name (a refused link to a folder, ending in ``/``) always gets the hash, so that it never
    meets the feedback of a notebook.
    """
    parts = [p for p in submission.split("/") if p] or ["submission"]
    last = safe_component(parts[-1], ".txt", force_tag=submission.endswith("/"))
    return Path(*[safe_component(p) for p in parts[:-1]], last)


def columns(exercises: Iterable[str] | None = None) -> list[str]:
    """The task and question columns of ``exercises`` (default: all), in catalogue order."""
    wanted = set(CATALOGUE) if exercises is None else set(exercises)
    cols: list[str] = []
    for name, ex in CATALOGUE.items():
        if name in wanted:
            cols += [t.column for t in ex.tasks] + [m.column for m in ex.manual]
    return cols


def header(cols: Sequence[str]) -> list[str]:
    return ["submission", "exercise", *cols, "total", "max", "manual_max", "awaiting_hand_grading", "status"]


def _durable_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename (never half a file, never a link)."""
    tmp = path.with_name(f".{path.name[:200]}.{os.getpid()}.{threading.get_ident()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        os.replace(tmp, path)
    except OSError:
        os.unlink(tmp)
        raise


class ResultsWriter:
    """Appends each submission's CSV row and writes its feedback file as soon as it is graded; thread safe.

    Parameters
    ----------
    out_csv : path of the CSV (its folder is created; an existing CSV is replaced)
    exercises : the exercises whose columns the CSV has (default: every exercise of the course)

    Use as a context manager, or call :meth:`close` (which rewrites the CSV sorted by submission).
    """

    def __init__(self, out_csv: str | os.PathLike, exercises: Iterable[str] | None = None) -> None:
        self.path = Path(out_csv)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.feedback = feedback_dir(self.path)
        self.feedback.mkdir(exist_ok=True)
        self.cols = columns(exercises)
        self._rows: list[list[object]] = []
        self._lock = threading.Lock()
        self._file = open(self.path, "w", newline="", encoding="utf-8")  # noqa: SIM115 - kept open for appends
        self._csv = csv.writer(self._file)
        self._csv.writerow(header(self.cols))
        self._sync()

    def _sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def row(self, graded) -> list[object]:  # graded: grader.Graded
        """The CSV cells of one graded submission (neutralised)."""
        ex = CATALOGUE.get(graded.exercise)
        manual = {m.column: m.points for m in ex.manual} if ex else {}
        cells = [graded.submission, graded.exercise]
        cells += [MANUAL if c in manual else graded.points.get(c, "") for c in self.cols]
        awaiting = "; ".join(f"{c} ({p})" for c, p in manual.items())
        cells += [graded.total, graded.max if ex else "", sum(manual.values()) if ex else "", awaiting, graded.status]
        return [csv_cell(c) for c in cells]

    def add(self, graded) -> Path:
        """Append the row of ``graded`` (a :class:`~posegraph_lesson.grading.report.Graded`), write its
        feedback file; the feedback file's path."""
        cells = self.row(graded)
        path = self.feedback / feedback_relpath(graded.submission)
        data = graded.feedback.encode("utf-8", errors="backslashreplace")
        with self._lock:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                _durable_write(path, data)
            except (IsADirectoryError, NotADirectoryError, FileExistsError):
                # A folder of the submissions is named like another submission's feedback file: this one goes
                # to the top of the feedback folder, under its full name and hash.
                flat = graded.submission.replace("/", "__")
                path = self.feedback / safe_component(flat, ".txt", force_tag=True, key=graded.submission)
                _durable_write(path, data)
            self._rows.append(cells)
            self._csv.writerow(cells)
            self._sync()
        return path

    def close(self) -> None:
        """Rewrite the CSV sorted by submission (atomically) and close it."""
        with self._lock:
            if self._file.closed:
                return
            self._file.close()
            buf = io.StringIO(newline="")
            w = csv.writer(buf)
            w.writerow(header(self.cols))
            w.writerows(sorted(self._rows, key=lambda r: str(r[0])))
            _durable_write(self.path, buf.getvalue().encode("utf-8"))

    def __enter__(self) -> ResultsWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
