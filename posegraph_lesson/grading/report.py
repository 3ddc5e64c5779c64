"""What the grader says about one submission: its points, its status and its feedback text.

:class:`GradeResult` is built while a submission is graded; :meth:`GradeResult.graded` turns it into
a :class:`Graded`, the small picklable record (the CSV row's values and the feedback text) that
:class:`~posegraph_lesson.grading.results.ResultsWriter` writes. Status values: ``ok``, ``error``
(a cell raised; earned points kept), ``timeout``, ``kernel died``, ``invalid`` (not a notebook, or no
known exercise), ``refused`` (a symbolic link, a special file, or a file over the size limit).

Feedback is plain text: every line the student's notebook can influence (error messages, names) is
shown with control characters and escape sequences made visible, on one line, inside a grader line,
so no student text can start a line of its own or look like a grader line.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..exercises.catalogue import CATALOGUE
from ..exercises.judging import TaskResult
from ..exercises.plaintext import readable, visible

STATUS_PRIORITY = ("refused", "invalid", "kernel died", "timeout", "error", "ok")


@dataclass(frozen=True)
class Graded:
    """One graded submission, as the results writer needs it (picklable: plain values only).

    Attributes
    ----------
    submission : the display name (a ``/``-separated relative path; may hold surrogate escapes)
    exercise : the exercise it was graded as (``""`` when unknown)
    points : points per task column (``ex02.wrap``)
    total, max : automatic points earned and possible
    status : see the module docstring
    feedback : the feedback file's text
    seconds : wall time spent on it
    seed : seed of its test cases (None when no case was drawn)
    """

    submission: str
    exercise: str
    points: dict[str, int]
    total: int
    max: int
    status: str
    feedback: str
    seconds: float = 0.0
    seed: int | None = None


@dataclass
class GradeResult:
    """One row of the CSV plus the feedback text, while it is being built."""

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
        manual = CATALOGUE[self.exercise].manual if self.exercise else ()
        lines = [
            f"submission: {readable(self.submission)}",  # as in the CSV: a backslash shown as \\
            f"exercise:   {self.exercise or '(unknown)'}",
            f"status:     {self.status}",
            f"points:     {self.total} / {self.max}" + (" (automatic; the questions below are graded by hand)"
                                                         if manual else ""),
        ]
        if self.seed is not None:
            lines.append(f"test cases: drawn with seed {self.seed} (new cases for every grading run)")
        if self.sandbox:
            lines.append(f"sandbox:    {self.sandbox}")
        if self.notes:
            lines += ["", "notes:"] + [f"  - {n}" for n in self.notes]
        for t in self.tasks:
            lines += ["", t.report()]
        for m in manual:
            lines += ["", f"{self.exercise} / {m.name}: answer cell {m.cell_id} "
                      f"({m.points} point{'s' if m.points != 1 else ''}): graded by hand"]
        # Last line of defence: whatever reached a line, no control character or escape sequence survives.
        return "\n".join(visible(line) for line in "\n".join(lines).split("\n")) + "\n"

    def graded(self) -> Graded:
        """The picklable record of this result."""
        return Graded(self.submission, self.exercise, dict(self.points), self.total,
                      self.max if self.exercise else 0, self.status, self.feedback(), self.seconds, self.seed)
