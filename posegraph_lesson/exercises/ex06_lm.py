"""Exercise 6: Levenberg-Marquardt (Problem 5 and the damped loop).

Tasks: the damped step, the gain ratio, the lambda update and the whole loop from a poor initial
guess; Problem 5 is graded by hand.
"""

from __future__ import annotations

import numpy as np

from ..core import se2
from ..core.graph import PoseGraph
from ..core.synthetic import random_graph
from ..optimize import linearize, solvers
from .case_inputs import random_system
from .comparisons import close, count_failed, scalar_outputs, shape_line
from .hints import Mistake, recognise
from .judging import Case, Exercise, Line, Manual, Output, Task


def _cases_lm_step(rng: np.random.Generator) -> list[Case]:
    cases = []
    for lam in (1e-9, 1.0, 10.0, 1e8):
        cases.append(Case((*random_system(rng), lam), "spd", {"lam": lam}))
    n = 6  # a singular (gauge-like) H: only the damping makes the system solvable
    M = rng.normal(size=(n, n - 3))
    cases.append(Case((M @ M.T, rng.normal(size=n), 0.1), "singular", {"lam": 0.1}))
    return cases


_STEP_MISTAKES = (
    Mistake("your step goes uphill: it solves (H + lambda I) dx = +g; the damped step solves it for -g",
            lambda H, g, lam: np.linalg.solve(H + lam * np.eye(len(g)), g)),
    Mistake("lambda is not used: that is the Gauss-Newton step; the damped step solves (H + lambda I) dx = -g",
            lambda H, g, lam: np.linalg.solve(H, -g)),
    Mistake("you damped with lambda diag(H) (Marquardt's scaling); this exercise's step uses lambda I",
            lambda H, g, lam: np.linalg.solve(H + lam * np.diag(np.diag(H)), -g)),
)


def _judge_lm_step(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[c.args[1].shape] for c in cases], "returns a step dx of the size of g")]
    if not lines[0].ok:
        return lines
    ok = []
    for c, o in zip(cases, outputs, strict=True):
        H, g, lam = c.args
        ok.append(close(o[0], np.linalg.solve(H + lam * np.eye(len(g)), -g), 1e-7, 1e-12))
    why = "" if all(ok) else (recognise(_STEP_MISTAKES, cases, outputs) or
                              f"dx does not solve the damped normal equations ({count_failed(ok)} cases)")
    lines.append(Line("solves (H + lambda I) dx = -g (also for a singular H)", all(ok), why))
    small = [close(o[0], np.linalg.solve(c.args[0], -c.args[1]), 1e-6, 1e-12)
             for c, o in zip(cases, outputs, strict=True) if c.meta["lam"] < 1e-6]
    lines.append(Line("a tiny lambda gives the Gauss-Newton step", all(small), "lambda -> 0 must recover H dx = -g"))
    big = []
    for c, o in zip(cases, outputs, strict=True):
        if c.meta["lam"] >= 1e6:
            H, g, lam = c.args
            big.append(close(o[0], -g / lam, 1e-4, 1e-14))
    lines.append(Line("a huge lambda gives a short step along -g (Problem 5)", all(big),
                      "with lambda >> ||H||, dx should approach -g / lambda"))
    return lines


def _cases_gain(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(6):
        H, g = random_system(rng, 8)
        n = len(g)
        dx = -np.linalg.solve(H + rng.uniform(0.1, 5.0) * np.eye(n), g)
        F = float(rng.uniform(5.0, 50.0))
        F_new = F + float(rng.uniform(-2.0, 1.0))
        cases.append(Case((F, F_new, g, H, dx)))
    return cases


def _judge_gain(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines, got = scalar_outputs(outputs, "returns one number rho")
    if got is None:
        return lines
    ref = [(F - Fn) / -(2 * g @ dx + dx @ H @ dx) for F, Fn, g, H, dx in (c.args for c in cases)]
    ok = [close(a, b, 1e-9, 1e-12) for a, b in zip(got, ref, strict=True)]
    why = ""
    if not all(ok):
        half = [(F - Fn) / -(g @ dx + 0.5 * dx @ H @ dx) for F, Fn, g, H, dx in (c.args for c in cases)]
        if all(close(a, b, 1e-9, 1e-12) for a, b in zip(got, half, strict=True)):
            why = "your predicted decrease uses the 1/2 convention; here L(dx) = F + 2 g^T dx + dx^T H dx"
        elif all(close(a, -b, 1e-9, 1e-12) for a, b in zip(got, ref, strict=True)):
            why = "the sign is flipped: rho > 0 must mean the cost went down"
        else:
            why = f"rho differs from actual / predicted decrease ({count_failed(ok)} cases)"
    lines.append(Line("rho = (F - F_new) / (F - L(dx)), the actual over the predicted decrease", all(ok), why))
    return lines


def _cases_lambda(rng: np.random.Generator) -> list[Case]:
    return [Case((lam, rho)) for lam in (1e-4, 1.0, 1e3) for rho in (-5.0, -0.5, 0.0, 0.3, 0.8, 0.95, 1.0)]


def _judge_lambda(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines, got = scalar_outputs(outputs, "returns one number, the new lambda")
    if got is None:
        return lines
    pos = [v > 0 for v in got]
    lines.append(Line("lambda stays positive", all(pos), "a zero or negative damping is not a trust region"))
    up = [v > c.args[0] for c, v in zip(cases, got, strict=True) if c.args[1] <= 0.0]
    lines.append(Line("a rejected step (rho <= 0) increases lambda", all(up),
                      "" if all(up) else
                      "after a failed step the damping must grow (shorter, more gradient-like step)"))
    down = [v < c.args[0] for c, v in zip(cases, got, strict=True) if c.args[1] >= 0.75]
    lines.append(Line("a very good step (rho >= 0.75) decreases lambda", all(down),
                      "" if all(down) else "when the model predicts well, trust it more: shrink lambda"))
    return lines


def _poor_start(rng: np.random.Generator, n: int = 12) -> PoseGraph:
    """A small loop (chain plus 3 loop closures) with a poor initial guess for the LM task.

    Headings off by up to 1.2 rad and positions by about 0.8 m (pose 0, the anchor, is exact).
    """
    graph, truth = random_graph(rng, n=n, loops=3, noise=1.0, offset=0.0)
    x = truth.copy()
    x[:, 2] = se2.wrap(x[:, 2] + rng.uniform(-1.2, 1.2, n))
    x[0] = truth[0]
    x[1:, :2] += rng.normal(0.0, 0.8, (n - 1, 2))
    return graph.with_poses(x)


def _cases_lm(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(2):
        g = _poor_start(rng)
        cases.append(Case((g, g.poses.copy(), 1e-3, 100), "poor_start"))
    g, _ = random_graph(rng, n=8, loops=2)
    cases.append(Case((g, g.poses.copy(), 1e-3, 100), "easy"))
    return cases


def _judge_lm(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = []
    for k, (c, o) in enumerate(zip(cases, outputs, strict=True)):
        if isinstance(o, str):
            return [Line("returns the accepted iterates, shape (K + 1, N, 3)", False,
                         f"on case {k + 1} the function {o}")]
        it = o[0]
        N = c.args[0].n_poses
        if it.ndim != 3 or it.shape[1:] != (N, 3) or it.shape[0] < 2 or not np.all(np.isfinite(it)):
            return [Line("returns the accepted iterates, shape (K + 1, N, 3)", False,
                         f"on case {k + 1} the result has shape {it.shape} (expected (K + 1, {N}, 3), K >= 1, finite)")]
    lines.append(Line("returns the accepted iterates, shape (K + 1, N, 3)", True))
    first = [close(o[0][0], c.args[1], 0, 1e-12) for c, o in zip(cases, outputs, strict=True)]
    lines.append(Line("the first iterate is the initial guess", all(first), "start the list with the initial poses"))
    anchor = [bool(np.all(o[0][:, 0] == c.args[1][0])) for c, o in zip(cases, outputs, strict=True)]
    lines.append(Line("pose 0 (the anchor) never moves", all(anchor), "pose 0 is anchored: leave it out of dx"))
    count = [o[0].shape[0] - 1 <= c.args[3] for c, o in zip(cases, outputs, strict=True)]
    lines.append(Line("stops within max_iterations", all(count), "more iterates than max_iterations"))
    mono, reach = [], []
    for c, o in zip(cases, outputs, strict=True):
        graph = c.args[0]
        F = np.array([linearize.cost(graph, x) for x in o[0]])
        mono.append(bool(np.all(np.diff(F) <= 1e-9 * F[:-1])))
        ref = solvers.levenberg_marquardt(graph, poses=c.args[1]).cost
        # Reaching the reference minimum, or any other stationary point, counts.
        _, g, _ = linearize.normal_equations(graph, o[0][-1], fixed=[0])
        reach.append(bool(F[-1] <= ref * (1 + 1e-6) + 1e-9 or np.linalg.norm(g) <= 1e-6 * max(1.0, F[-1])))
    lines.append(Line("the cost never rises from one accepted iterate to the next", all(mono),
                      "" if all(mono) else "keep a step only if it lowers F; otherwise raise lambda and retry"))
    lines.append(Line("reaches a minimum (the gradient vanishes), also from a poor initial guess", all(reach),
                      "" if all(reach) else f"the final cost is above the minimum ({count_failed(reach)} graphs): "
                      "stopping too early, or lambda never shrinks?"))
    return lines


def _stub_lambda(lam: float, rho: float) -> float:
    """The notebook's placeholder: lambda unchanged."""
    return lam


def _stub_lm(graph: PoseGraph, poses: np.ndarray, *options: object) -> np.ndarray:
    """The notebook's placeholder: the initial guess twice."""
    return np.array([poses, poses])


_LOOPS = ("posegraph_lesson.optimize.solvers.levenberg_marquardt", "posegraph_lesson.optimize.solvers.gauss_newton")

EXERCISE = Exercise("ex06_lm", (
    Task("lm_step", 1, 1, _cases_lm_step, _judge_lm_step,
         references=("posegraph_lesson.optimize.solvers.damped_step",)),
    Task("gain_ratio", 1, 1, _cases_gain, _judge_gain),
    Task("update_lambda", 1, 1, _cases_lambda, _judge_lambda, stub=_stub_lambda),
    Task("levenberg_marquardt", 2, 1, _cases_lm, _judge_lm, references=_LOOPS, stub=_stub_lm),
), manual=(Manual("problem5", 1),))
