"""One readable line per claim in the notebooks: show the value, then check it.

A notebook cell that demonstrates a statement of the lesson prints the number a student should see
and raises if the statement does not hold::

    claim("F after the step as a fraction of F before", F_after / F_before, below=0.5)
    # [ok] F after the step as a fraction of F before: 0.227 (below 0.5)

The printed value is rounded to the precision the claim needs (``digits`` significant digits), so the
line reads the same on every CPU. Two kinds of value have digits that differ between CPUs: round-off (a
difference of 3e-16 between two ways of computing one matrix) and the end state of a long iterative run.
For those, ``show="bound"`` prints only the bound they satisfy; keep it within a few orders of magnitude
of the value, so that the line still tells its size.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ClaimError", "claim"]


class ClaimError(AssertionError):
    """A claim of the course that the computation does not support."""


def _fmt(value: float, digits: int) -> str:
    if not math.isfinite(value):
        return str(value)
    if value != 0 and (abs(value) < 1e-3 or abs(value) >= 1e6):
        return f"{value:.{max(digits - 1, 0)}e}"
    return f"{value:.{digits}g}"


def claim(
    statement: str,
    value: float | int | bool | np.ndarray,
    *,
    below: float | None = None,
    above: float | None = None,
    equals: float | int | None = None,
    rtol: float = 0.0,
    atol: float = 0.0,
    digits: int = 3,
    show: str = "value",
    unit: str = "",
) -> float:
    """Print ``[ok] statement: value (condition)`` and raise :class:`ClaimError` if the condition fails.

    Parameters
    ----------
    statement : str
        What is claimed, in the words of the course.
    value : float, int, bool or array
        The measured value (an array is reduced to its largest absolute entry).
    below, above : float, optional
        Strict bounds the value must satisfy (both may be given).
    equals : float or int, optional
        The value must equal this, to ``rtol`` (relative) or ``atol`` (absolute).
    digits : int
        Significant digits printed (three by default; costs use six).
    show : {"value", "bound"}
        ``"bound"`` prints only the satisfied bound (for round-off level values, which differ between CPUs).
    unit : str
        Appended to the printed value.

    Returns
    -------
    float
        The value, so a cell can go on computing with it.
    """
    if isinstance(value, bool | np.bool_):
        if below is not None or above is not None:
            raise TypeError("a boolean claim takes no bounds")
        if not value:
            raise ClaimError(f"[FAIL] {statement}")
        print(f"[ok] {statement}")
        return 1.0
    v = float(np.max(np.abs(value))) if np.ndim(value) else float(value)
    checks = []
    ok = math.isfinite(v)
    if below is not None:
        checks.append(f"below {below:g}")
        ok &= v < below
    if above is not None:
        checks.append(f"above {above:g}")
        ok &= v > above
    if equals is not None:
        tol = max(atol, rtol * abs(equals))
        checks.append(f"= {_fmt(float(equals), digits)}" + (f" to {tol:g}" if tol else ""))
        ok &= abs(v - equals) <= tol
    shown = _fmt(v, digits) + (f" {unit}" if unit else "")
    cond = " and ".join(checks)
    text = f"{statement}: {cond}" if show == "bound" and checks else (
        f"{statement}: {shown}" + (f" ({cond})" if cond else ""))
    if not ok:
        raise ClaimError(f"[FAIL] {statement}: {_fmt(v, digits)}" + (f" is not {cond}" if cond else " is not finite"))
    print(f"[ok] {text}")
    return v
