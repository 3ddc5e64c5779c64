"""Classic mistakes: the wrong answers a judge recognises, and the hint that names each one.

A judge lists a task's classic mistakes as :class:`Mistake` objects, each a small *wrong* implementation
(the transpose of a rotation, a flipped sign, the other wrap interval, a missing Omega, ...). When a
check fails, :func:`recognise` returns the hint of the first mistake that reproduces the student's
output on every case, so the feedback says what is wrong rather than only that it is; an output no
mistake reproduces gets the judge's general reason. Hints name the mistake, never the expected numbers.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .comparisons import close
from .judging import Array, Case, Output, parts


@dataclass(frozen=True)
class Mistake:
    """One classic wrong answer of a task.

    Attributes
    ----------
    hint : str
        What is wrong, said to the student.
    answer : callable
        The wrong answer for one case's arguments (same return values as the task's function).
    """

    hint: str
    answer: Callable[..., Any]


def _parts(mistake: Mistake, case: Case, n_out: int) -> list[Array] | None:
    try:
        return parts(mistake.answer(*copy.deepcopy(case.args)), n_out)
    except Exception:  # noqa: BLE001 - a mistake that cannot run on this case does not explain it
        return None


def same(got: Sequence[Array], want: Sequence[Array], rtol: float = 1e-6, atol: float = 1e-9) -> bool:
    """Every return value close (shapes equal)."""
    return len(got) == len(want) and all(close(g, w, rtol, atol) for g, w in zip(got, want, strict=True))


def recognise(mistakes: Sequence[Mistake], cases: Sequence[Case], outputs: Sequence[Output], n_out: int = 1,
              compare: Callable[[Sequence[Array], Sequence[Array]], bool] = same) -> str:
    """The hint of the first mistake that reproduces the output of every case, or ``""``.

    Parameters
    ----------
    mistakes : the task's classic mistakes, most specific first
    cases, outputs : the cases and the student's outputs (a case that raised explains nothing)
    n_out : number of return values
    compare : ``compare(got, want) -> bool`` on the lists of return values (default :func:`same`)
    """
    if not outputs or any(isinstance(o, str) for o in outputs):
        return ""
    for mistake in mistakes:
        ok = True
        for case, out in zip(cases, outputs, strict=True):
            want = _parts(mistake, case, n_out)
            if want is None or not compare(out, want):
                ok = False
                break
        if ok:
            return mistake.hint
    return ""


def with_angle(got: Sequence[Array], want: Sequence[Array]) -> bool:
    """:func:`same` for pose-like 3-vectors whose last entry is an angle (equal up to whole turns)."""
    g, w = np.asarray(got[0], float), np.asarray(want[0], float)
    if g.shape != w.shape:
        return False
    d = np.abs(np.mod(g[..., 2] - w[..., 2] + np.pi, 2 * np.pi) - np.pi)
    return close(g[..., :2], w[..., :2]) and bool(np.all(d <= 1e-9))
