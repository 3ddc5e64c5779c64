"""Exercise 10: stopping rules (notebook 06): the lesson's three criteria and the loop that applies them.

Tasks: ``small_step`` (``||dx|| < step_tol``), ``small_decrease`` (``|F_k - F_k+1| / F_k < cost_tol``) and
``run_until_stopped`` (an iteration loop that applies both after every step, and the iteration cap). Judged on
synthetic problems (:class:`Trace`: steps that shrink the distance to a minimum by a fixed rate, a cost that may
rise on the first step) whose tolerances are placed between two consecutive iterations, so that the iteration
and the criterion that stop a correct loop are never a matter of rounding.
"""

from __future__ import annotations

import numpy as np

from .comparisons import close, count_failed, shape_line
from .hints import Mistake, recognise
from .judging import Array, Case, Exercise, Line, Output, Task

#: Stop reasons returned by ``run_until_stopped``.
CAP, STEP, COST = 0, 1, 2
_REASONS = {CAP: "the iteration cap", STEP: "the small step", COST: "the small decrease"}


class Trace:
    """A synthetic least-squares run: each step moves ``x`` to ``center + rate (x - center)``.

    ``cost(x) = F_min + scale ||x - center||^2`` plus, optionally, a bump of height ``bump`` around the
    distance ``bump_at`` (a first step that lands there raises the cost, as a Gauss-Newton step from a poor
    guess can).

    Parameters
    ----------
    center : ndarray, shape (n,)
    rate : float
        In (0, 1): the factor by which every step shrinks the distance to ``center``.
    F_min, scale, bump, bump_at : float
    """

    def __init__(self, center: Array, rate: float, F_min: float, scale: float, bump: float = 0.0,
                 bump_at: float = 1.0) -> None:
        self.center, self.rate, self.F_min, self.scale = np.asarray(center, float), rate, F_min, scale
        self.bump, self.bump_at = bump, bump_at

    def step(self, x: Array) -> Array:
        """The step dx (n,) from x."""
        return (self.rate - 1.0) * (np.asarray(x, float) - self.center)

    def cost(self, x: Array) -> float:
        """F(x)."""
        r = float(np.linalg.norm(np.asarray(x, float) - self.center))
        return self.F_min + self.scale * r * r + self.bump * float(np.exp(-(((r - self.bump_at) / (0.05 * self.bump_at))
                                                                            ** 2)))


def _run(trace: Trace, x0: Array, cap: int, step_tol: float, cost_tol: float, absolute: bool = False,
         signed: bool = False, stale: bool = False, before: bool = False, extra: int = 0,
         count_from_zero: bool = False) -> tuple[Array, int, int]:
    """The reference loop (the keywords make the classic slips, for the hints)."""
    x = np.asarray(x0, float).copy()
    F0 = F = trace.cost(x)
    for k in range(cap + extra):
        dx = trace.step(x)
        x_new = x + dx
        F_new = trace.cost(x_new)
        n = k if count_from_zero else k + 1
        if np.linalg.norm(dx) < step_tol:
            return (x if before else x_new), n, STEP
        ref = F0 if stale else F
        change = ref - F_new if signed else abs(ref - F_new)
        if ref <= 0.0 or change < cost_tol * (1.0 if absolute else ref):
            return (x if before else x_new), n, COST
        x, F = x_new, F_new
    return x, (cap + extra) if not count_from_zero else cap + extra - 1, CAP


def _history(trace: Trace, x0: Array, n: int) -> tuple[Array, Array]:
    """Step norms s_k and relative decreases d_k of the first n steps (k = 1..n)."""
    x, F, s, d = np.asarray(x0, float), trace.cost(x0), [], []
    for _ in range(n):
        dx = trace.step(x)
        x = x + dx
        F_new = trace.cost(x)
        s.append(float(np.linalg.norm(dx)))
        d.append(abs(F - F_new) / F)
        F = F_new
    return np.array(s), np.array(d)


def _robust(trace: Trace, x0: Array, cap: int, step_tol: float, cost_tol: float) -> bool:
    """The outcome does not move when either tolerance moves by 30 % (no rounding can decide it)."""
    want = _run(trace, x0, cap, step_tol, cost_tol)[1:]
    return all(_run(trace, x0, cap, step_tol * a, cost_tol * b)[1:] == want
               for a in (0.7, 1.0, 1.3) for b in (0.7, 1.0, 1.3))


def _draw(rng: np.random.Generator, kind: str) -> Case:
    """One loop case of ``kind`` (redrawn until its outcome has a clear margin)."""
    while True:
        n = int(rng.integers(3, 7))
        center = rng.normal(0.0, 3.0, n)
        x0 = center + rng.normal(0.0, 2.0, n)
        rate = float(rng.uniform(0.15, 0.45))
        F_min = {"huge": 1e7, "tiny": 1e-7}.get(kind, float(10 ** rng.uniform(-1.0, 2.0)))
        r0 = float(np.linalg.norm(x0 - center))
        scale = float(10 ** rng.uniform(-0.5, 1.0))
        bump = 50.0 * (F_min + scale * r0 * r0) if kind == "rise" else 0.0  # the first step lands on it
        trace = Trace(center, rate, F_min, scale, bump, rate * r0)
        s, d = _history(trace, x0, 40)
        series = s if kind in ("step", "cap_before", "cap_at", "rise") else d
        # a stopping iteration where the series drops by 2x or more: a tolerance between the two has a margin
        drops = [k for k in range(3, 31) if series[k - 1] < 0.5 * series[k - 2]]
        if not drops:
            continue
        at = int(rng.choice(drops[:6]))
        tol = float(np.sqrt(series[at - 2] * series[at - 1]))
        step_tol, cost_tol, cap = (tol, 0.0, 60) if series is s else (0.0, tol, 60)
        if kind == "rise":
            cost_tol = 1e-3 * float(d[1:at].min())
        if kind in ("cap_before", "cap_at"):
            cap = at - 1 if kind == "cap_before" else at
        if kind == "zero_cap":
            cap = 0
        if (step_tol or cost_tol or kind == "zero_cap") and _robust(trace, x0, cap, step_tol, cost_tol):
            if kind != "rise" or trace.cost(x0 + trace.step(x0)) > 5.0 * trace.cost(x0):
                return Case((trace.step, trace.cost, x0, cap, step_tol, cost_tol), kind)


_LOOP_KINDS = ("step", "step", "cost", "cost", "huge", "tiny", "cap_before", "cap_at", "rise", "zero_cap")


def _cases_run(rng: np.random.Generator) -> list[Case]:
    return [_draw(rng, kind) for kind in _LOOP_KINDS]


_LOOP_HINTS = {
    "absolute": "|F_k - F_k+1| is compared with cost_tol itself: the lesson's test is relative, divided by F_k",
    "signed": "a rise of F counts as a small decrease: the test takes the absolute value |F_k - F_k+1|",
    "stale": "the decrease is measured from the first cost: compare each F_k+1 with the F_k just before it",
    "before": "the loop stops without keeping the last step: return x + dx, the point the test judged",
    "extra": "one iteration too many: at most max_iterations steps",
    "count_from_zero": "the count is one short: return the number of steps taken",
}


def _loop_with(flag: dict):
    """The reference loop with one classic slip (``flag``), called like the student's function."""
    def run(step, cost, x0, cap, step_tol, cost_tol):  # step.__self__, the trace, also holds the cost
        return _run(step.__self__, x0, cap, step_tol, cost_tol, **flag)
    return run


_LOOP_MISTAKES = tuple(Mistake(hint, _loop_with({"extra": 1} if name == "extra" else {name: True}))
                       for name, hint in _LOOP_HINTS.items())


def _judge_run(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[(len(c.args[2]),), (), ()] for c in cases],
                        "returns x (n,), the number of steps and the stop reason")]
    if not lines[0].ok:
        return lines
    refs = [_run(c.args[0].__self__, *c.args[2:]) for c in cases]
    mistake = None
    what = {"step": "stops at the first step with ||dx|| < step_tol (reason STEP)",
            "cost": "stops at the first relative decrease below cost_tol (reason COST)",
            "huge": "the cost test is relative: F near ten million ...", "tiny": "... and F near one ten-millionth",
            "cap_before": "stops at the cap, max_iterations steps (reason CAP)",
            "cap_at": "a criterion met on the last allowed step is reported as that criterion, not the cap",
            "rise": "a first step that raises F many times over does not stop the loop",
            "zero_cap": "max_iterations = 0 takes no step"}
    for kind, text in what.items():
        ks = [k for k, c in enumerate(cases) if c.kind == kind]
        ok = [close(outputs[k][0], refs[k][0], 1e-9, 1e-12) and outputs[k][1] == refs[k][1]
              and outputs[k][2] == refs[k][2] for k in ks]
        why = ""
        if not all(ok):
            k = ks[ok.index(False)]
            got = outputs[k]
            if mistake is None:
                mistake = recognise(_LOOP_MISTAKES, cases, outputs, n_out=3)
            why = mistake or (
                f"{count_failed(ok)} runs: stopped after {int(got[1])} steps by "
                f"{_REASONS.get(int(got[2]), 'an unknown reason code')}, not as the rules say")
        lines.append(Line(text, all(ok), why))
    return lines


# --------------------------------------------------------------------------------------------------
# The two tests on their own
# --------------------------------------------------------------------------------------------------


def _cases_step(rng: np.random.Generator) -> list[Case]:
    cases = []
    for tol in (1e-8, float(10 ** rng.uniform(-6.0, -3.0))):
        n = int(rng.integers(4, 30))
        for kind, v in (("two_norm_small", 0.8 * tol / np.sqrt(n) / np.sqrt(3)), ("inf_small", 0.8 * tol),
                        ("tiny", 1e-3 * tol / np.sqrt(3 * n)), ("large", 3.0 * tol), ("squared", 30.0 * tol)):
            dx = v * rng.choice([-1.0, 1.0], size=(n, 3)) * (1.0 + 0.01 * rng.uniform(size=(n, 3)))
            cases.append(Case((dx if kind != "large" else dx[:, 0], tol), kind))
    return cases


_STEP_MISTAKES = (
    Mistake("the largest entry |dx_i| is not the step's length: use the 2-norm ||dx|| of all entries",
            lambda dx, tol: bool(np.abs(dx).max() < tol)),
    Mistake("||dx||^2 is compared, not ||dx||", lambda dx, tol: bool(np.sum(np.square(dx)) < tol)),
    Mistake("the sum of |dx_i| is not the step's length: use the 2-norm", lambda dx, tol: bool(np.abs(dx).sum() < tol)),
)


def _judge_step(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[()]] * len(cases), "returns True or False")]
    if not lines[0].ok:
        return lines
    got = [bool(o[0]) for o in outputs]
    want = [bool(np.linalg.norm(c.args[0]) < c.args[1]) for c in cases]
    ok = [a == b for a, b in zip(got, want, strict=True)]
    why = "" if all(ok) else (recognise(_STEP_MISTAKES, cases, outputs)
                              or f"wrong verdict on {count_failed(ok)} steps")
    lines.append(Line("True exactly when the 2-norm of all entries of dx is below step_tol", all(ok), why))
    return lines


def _cases_decrease(rng: np.random.Generator) -> list[Case]:
    tol = float(10 ** rng.uniform(-9.0, -5.0))
    F = float(10 ** rng.uniform(0.0, 3.0))
    return [
        Case((F, F * (1 - 0.1 * tol), tol), "small"), Case((F, F * (1 - 10 * tol), tol), "large"),
        Case((1e9 * F, 1e9 * F * (1 - 0.1 * tol), tol), "absolute_big"),  # change 1e8 tol, relative 0.1 tol
        Case((1e-3 * tol, 0.5e-3 * tol, tol), "absolute_tiny"),  # change far below tol, relative 0.5
        Case((F, 30.0 * F, tol), "rise"), Case((F, F * (1 + 0.1 * tol), tol), "small_rise"),
        Case((F, F, tol), "equal"), Case((0.0, 0.0, tol), "zero"),
    ]


def _judge_decrease(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[()]] * len(cases), "returns True or False")]
    if not lines[0].ok:
        return lines
    got = {c.kind: bool(o[0]) for c, o in zip(cases, outputs, strict=True)}
    want = {"small": True, "large": False, "absolute_big": True, "absolute_tiny": False, "rise": False,
            "small_rise": True, "equal": True, "zero": True}
    groups = [("True below cost_tol, False above it", ("small", "large"), ""),
              ("relative: F_k a billion times the usual size, or far below cost_tol",
               ("absolute_big", "absolute_tiny"), "|F_k - F_k+1| must be divided by F_k: the test is relative"),
              ("a cost that rose thirtyfold is no small decrease", ("rise",),
               "a rise gives a negative F_k - F_k+1: take its absolute value"),
              ("no change at all, or F_k = 0 (a perfect fit), stops", ("equal", "zero", "small_rise"),
               "with F_k = F_k+1 (or both 0) nothing is left to decrease: True")]
    for what, kinds, why in groups:
        ok = all(got[k] == want[k] for k in kinds)
        lines.append(Line(what, ok, "" if ok else (why or "wrong verdict")))
    return lines


EXERCISE = Exercise("ex10_stopping_rules", (
    Task("small_step", 1, 1, _cases_step, _judge_step),
    Task("small_decrease", 1, 1, _cases_decrease, _judge_decrease),
    Task("run_until_stopped", 2, 3, _cases_run, _judge_run,
         references=("posegraph_lesson.optimize.solvers.gauss_newton",
                     "posegraph_lesson.optimize.solvers.levenberg_marquardt")),
))
