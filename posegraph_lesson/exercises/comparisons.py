"""The verdicts the exercises' judges share: shapes and finiteness, closeness, counts of failed cases.

A judge (see :mod:`posegraph_lesson.exercises.judging`) turns the outputs of a student's function into
:class:`~posegraph_lesson.exercises.judging.Line` verdicts; these are the pieces most of them start from.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..core import se2
from .judging import Array, Line, Output

__all__ = ["angle_close", "close", "compare_line", "count_failed", "scalar_outputs", "shape_line"]


def shape_line(outputs: Sequence[Output], shapes: Sequence[Sequence[tuple[int, ...]]], what: str) -> Line:
    """All outputs exist, are finite and have the expected shapes (one tuple of shapes per case)."""
    for k, (out, want) in enumerate(zip(outputs, shapes, strict=True)):
        if isinstance(out, str):
            return Line(what, False, f"on case {k + 1} the function {out}")
        for m, (part, shp) in enumerate(zip(out, want, strict=True)):
            if part.shape != tuple(shp):
                name = "the result" if len(want) == 1 else f"return value {m + 1}"
                return Line(what, False, f"on case {k + 1} {name} has shape {part.shape}, expected {tuple(shp)}")
            if not np.all(np.isfinite(part)):
                return Line(what, False, f"on case {k + 1} the result contains NaN or inf")
    return Line(what, True)


def close(a: Array, b: Array, rtol: float = 1e-6, atol: float = 1e-9) -> bool:
    """Same shape and ``|a - b| <= atol + rtol |b|`` everywhere."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= atol + rtol * np.abs(b)))


def angle_close(a: Array, b: Array, atol: float = 1e-9) -> bool:
    """Angles equal up to whole turns."""
    return bool(np.all(np.abs(se2.wrap(np.asarray(a, float) - np.asarray(b, float))) <= atol))


def count_failed(flags: Sequence[bool]) -> str:
    """``"2 of 7"``: how many of the flags are False."""
    return f"{len(flags) - sum(flags)} of {len(flags)}"


def compare_line(what: str, pairs: Sequence[tuple[Array, Array]], why: str, rtol: float = 1e-6,
                 atol: float = 1e-9) -> Line:
    """One verdict on (got, want) pairs, counting the disagreeing cases in the reason."""
    flags = [close(got, want, rtol, atol) for got, want in pairs]
    return Line(what, all(flags), "" if all(flags) else f"{why} ({count_failed(flags)} cases disagree)")


def scalar_outputs(outputs: Sequence[Output], what: str) -> tuple[list[Line], list[float] | None]:
    """The judge's first verdict, that every case returned one finite number, and the numbers (None if not)."""
    line = shape_line(outputs, [[()]] * len(outputs), what)
    return [line], ([float(o[0]) for o in outputs] if line.ok else None)
