"""The grader's results: one row of the CSV and one feedback file per submission.

The CSV has ``submission, exercise, <one column per task>, <one per hand-graded question>, total,
max, status``; a task column holds the points earned, a question column the word ``manual`` (its
points are left out of ``total`` and ``max``). The feedback text files go to ``<csv stem>_feedback/``
beside the CSV. Status values: ``ok``, ``error`` (a cell raised; earned points kept), ``timeout``,
``kernel died``, ``invalid`` (not notebook JSON, or no known exercise).
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ..exercises.catalogue import CATALOGUE
from ..exercises.judging import TaskResult

STATUS_PRIORITY = ("invalid", "kernel died", "timeout", "error", "ok")
MANUAL = "manual"


@dataclass
class GradeResult:
    """One row of the CSV plus the feedback text."""

    submission: str
    exercise: str = ""
    points: dict[str, int] = field(default_factory=dict)
    max: int = 0
    flags: set[str] = field(default_factory=set)
    notes: list[str] = field(default_factory=list)
    tasks: list[TaskResult] = field(default_factory=list)
    seed: int | None = None
    seconds: float = 0.0
    sandbox: str = ""

    @property
    def total(self) -> int:
        return sum(self.points.values())

    @property
    def status(self) -> str:
        for s in STATUS_PRIORITY:
            if s in self.flags:
                return s
        return "ok"

    def note(self, flag: str, text: str) -> None:
        """Raise a status flag (``""`` for none) and add a feedback note once."""
        if flag:
            self.flags.add(flag)
        if text not in self.notes:
            self.notes.append(text)

    def feedback(self) -> str:
        lines = [
            f"submission: {self.submission}",
            f"exercise:   {self.exercise or '(unknown)'}",
            f"status:     {self.status}",
            f"points:     {self.total} / {self.max}" + (" (automatic; the questions below are graded by hand)"
                                                         if self.exercise and CATALOGUE[self.exercise].manual else ""),
        ]
        if self.seed is not None:
            lines.append(f"test cases: drawn with seed {self.seed} (new cases for every grading run)")
        if self.sandbox:
            lines.append(f"sandbox:    {self.sandbox}")
        if self.notes:
            lines += ["", "notes:"] + [f"  - {n}" for n in self.notes]
        for t in self.tasks:
            lines += ["", t.report()]
        if self.exercise:
            for m in CATALOGUE[self.exercise].manual:
                lines += ["", f"{self.exercise} / {m.name}: answer cell {m.cell_id} "
                          f"({m.points} point{'s' if m.points != 1 else ''}): graded by hand"]
        return "\n".join(lines) + "\n"


def columns(results: Sequence[GradeResult]) -> list[str]:
    """The task and question columns of the exercises present, in catalogue order."""
    seen = {r.exercise for r in results if r.exercise}
    cols: list[str] = []
    for name, ex in CATALOGUE.items():
        if name in seen:
            cols += [t.column for t in ex.tasks] + [m.column for m in ex.manual]
    return cols


def feedback_dir(out_csv: str | Path) -> Path:
    """Where the feedback files go: ``<csv stem>_feedback/`` beside the CSV."""
    out = Path(out_csv)
    return out.with_name(out.stem + "_feedback")


def feedback_name(submission: str) -> str:
    """File name of a submission's feedback (its relative path with ``/`` as ``__``)."""
    return submission.replace("/", "__") + ".txt"


def write_outputs(results: Sequence[GradeResult], out_csv: str | Path) -> None:
    """Write the CSV and the feedback files."""
    out = Path(out_csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    cols = columns(results)
    with open(out, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["submission", "exercise", *cols, "total", "max", "status"])
        for r in results:
            manual = {m.column for m in CATALOGUE[r.exercise].manual} if r.exercise else set()
            row = [r.submission, r.exercise] + [MANUAL if c in manual else r.points.get(c, "") for c in cols]
            w.writerow(row + [r.total, r.max if r.exercise else "", r.status])
    fb = feedback_dir(out)
    fb.mkdir(exist_ok=True)
    for r in results:
        (fb / feedback_name(r.submission)).write_text(r.feedback(), encoding="utf-8")
