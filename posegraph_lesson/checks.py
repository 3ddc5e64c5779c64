"""Property checks for the exercises: the students' self-checks and the grader's judge, in one place.

Every exercise task is a :class:`Task`: the name of the function the student writes, how many values
it returns, a generator of test cases (arguments chosen from a seeded random generator) and a
``judge`` that turns the function's outputs on those cases into a list of :class:`Line` verdicts.
The judge checks *properties* (finite differences, zero residual at the truth, ``theta`` vs
``theta + 2 pi``, cost invariance under a global transform, the minimiser unchanged when every
Omega is scaled, ...) and compares with the package's reference implementation, but its messages
say what went wrong, never the expected numbers.

Two callers:

* a notebook's check cell calls :func:`check` (``checks.check("ex02_between_error", "wrap", wrap)``):
  it runs the student's function on cases from a fixed seed and prints what it checked and the points
  (:func:`run_check` returns the :class:`TaskResult` instead). It does **not** raise on a failed check, so an untouched
  exercise runs top to bottom; set ``POSEGRAPH_LESSON_STRICT=1`` (or run under nbgrader's
  autograder, which sets ``NBGRADER_EXECUTION``) to make a failure raise ``AssertionError``;
* the grader (:mod:`posegraph_lesson.grading`) makes cases from a secret seed, has the student's
  kernel evaluate the function on them (:data:`RUNNER_SRC`), and judges the raw outputs here, in its
  own process, where the student's code cannot reach.

Outputs are normalised the same way on both paths (:data:`RUNNER_SRC`): each return value becomes a
float ndarray (sparse matrices are densified); a case whose call raised is recorded as the message.
"""

from __future__ import annotations

import copy
import os
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import linearize, se2
from .graph import PoseGraph

Array = NDArray[np.float64]
#: One case's output: the list of return values as float arrays, or the error message of the call.
Output = list[Array] | str

#: Source of the output normaliser, executed both here and in the grader's cells inside the student's
#: kernel (one definition for both).
RUNNER_SRC = r'''
def _pgl_parts(out, n_out):
    """Return values of one call as a list of float ndarrays (sparse matrices densified)."""
    import numpy as _np
    vals = (out,) if n_out == 1 else out
    if n_out != 1 and (not isinstance(vals, (tuple, list)) or len(vals) != n_out):
        raise TypeError(f"expected {n_out} return values, got {type(out).__name__}")
    parts = []
    for v in vals:
        if hasattr(v, "toarray"):
            v = v.toarray()
        parts.append(_np.array(v, dtype=float))
    return parts


def _pgl_call(fn, args, n_out):
    """Call fn(*args); return (parts, None) or (None, error message)."""
    if not callable(fn):
        return None, "is not defined (or not a function)"
    if str(getattr(fn, "__module__", "")).startswith("posegraph_lesson"):
        return None, "is the package's own implementation: write the function yourself"
    try:
        return _pgl_parts(fn(*args), n_out), None
    except BaseException as exc:  # noqa: BLE001 - the student's code may raise anything
        if isinstance(exc, KeyboardInterrupt):
            raise
        return None, f"raised {type(exc).__name__}: {str(exc)[:200]}"
'''
_runner_ns: dict[str, Any] = {}
exec(compile(RUNNER_SRC, "<posegraph_lesson.checks.RUNNER_SRC>", "exec"), _runner_ns)


@dataclass
class Case:
    """One call of the student's function.

    Attributes
    ----------
    args : tuple
        Positional arguments (sent to the student's kernel).
    kind : str
        What the case probes (the judge groups cases by kind).
    meta : dict
        Grader-side data never sent to the kernel (e.g. the graph behind a pose array).
    """

    args: tuple
    kind: str = "random"
    meta: dict = field(default_factory=dict)


@dataclass
class Line:
    """One verdict: what was checked, whether it held, and (if not) what went wrong."""

    what: str
    ok: bool
    why: str = ""


@dataclass(frozen=True)
class Task:
    """An exercise task: the student's function, its points, its cases and its judge."""

    exercise: str
    name: str
    function: str
    points: int
    n_out: int
    make_cases: Callable[[np.random.Generator], list[Case]]
    judge: Callable[[list[Case], list[Output]], list[Line]]

    @property
    def column(self) -> str:
        """CSV column name, e.g. ``ex02.wrap``."""
        return f"{self.exercise.split('_')[0]}.{self.name}"


@dataclass
class TaskResult:
    """The verdicts on one task and the points they earn (all checks must hold)."""

    task: Task
    lines: list[Line]

    @property
    def passed(self) -> bool:
        return bool(self.lines) and all(line.ok for line in self.lines)

    @property
    def points(self) -> int:
        return self.task.points if self.passed else 0

    def report(self) -> str:
        """The feedback text: one line per check, the reason for a failure, the points."""
        t = self.task
        out = [f"{t.exercise} / {t.name}: {t.function}() ({t.points} point{'s' if t.points != 1 else ''})"]
        for line in self.lines:
            out.append(f"  [{'ok' if line.ok else 'FAIL'}] {line.what}")
            if not line.ok and line.why:
                out.append(f"         -> {line.why}")
        out.append(f"  points: {self.points} / {t.points}" + ("" if self.passed else " (every check must pass)"))
        return "\n".join(out)


# --------------------------------------------------------------------------------------------------
# Running and judging
# --------------------------------------------------------------------------------------------------


def run_cases(fn: Callable[..., Any], cases: Sequence[Case], n_out: int) -> list[Output]:
    """Call ``fn`` on every case (on copies of the arguments) and normalise the outputs."""
    outs: list[Output] = []
    for case in cases:
        parts, err = _runner_ns["_pgl_call"](fn, copy.deepcopy(case.args), n_out)
        outs.append(err if parts is None else parts)
    return outs


def evaluate(task: Task, cases: Sequence[Case], outputs: Sequence[Output]) -> TaskResult:
    """Judge the outputs of ``task``'s function on ``cases`` (a judge that trips counts as a failure)."""
    if len(outputs) != len(cases):
        return TaskResult(task, [Line("the function was evaluated on every case", False,
                                      f"got {len(outputs)} results for {len(cases)} cases")])
    try:
        lines = task.judge(list(cases), list(outputs))
    except Exception as exc:  # noqa: BLE001 - odd outputs must give a verdict, not a crash
        lines = [Line("the outputs could be checked", False, f"checking them failed ({type(exc).__name__}: {exc})")]
    return TaskResult(task, lines)


def default_seed(exercise: str, name: str) -> int:
    """The fixed seed of a notebook's self-check (the grader uses a secret one)."""
    return zlib.crc32(f"{exercise}/{name}".encode())


def _strict() -> bool:
    return os.environ.get("POSEGRAPH_LESSON_STRICT", "") not in ("", "0") or bool(os.environ.get("NBGRADER_EXECUTION"))


def run_check(exercise: str, name: str, fn: Callable[..., Any], *, seed: int | None = None) -> TaskResult:
    """Judge the student's function on a task's cases (seeded) without printing.

    Parameters
    ----------
    exercise : str
        Exercise name, e.g. ``"ex02_between_error"``.
    name : str
        Task name, e.g. ``"between_error"``.
    fn : callable
        The student's function.
    seed : int, optional
        Seed of the test cases (default: fixed per task, so the printout is reproducible).

    Returns
    -------
    TaskResult
    """
    task = get_task(exercise, name)
    rng = np.random.default_rng(default_seed(exercise, name) if seed is None else seed)
    cases = task.make_cases(rng)
    return evaluate(task, cases, run_cases(fn, cases, task.n_out))


def check(exercise: str, name: str, fn: Callable[..., Any], *, seed: int | None = None) -> None:
    """A notebook's check cell: run the task's property checks on ``fn`` and print verdicts and points.

    Prints what was checked, ``[ok]`` or ``[FAIL]`` with the reason, and the points. Returns nothing
    (so a check cell shows only the printout); use :func:`run_check` for the result object.

    Raises
    ------
    AssertionError
        Only in strict mode (``POSEGRAPH_LESSON_STRICT=1``, or under nbgrader's autograder, which sets
        ``NBGRADER_EXECUTION``), when a check fails. Otherwise a failure never stops the notebook.
    """
    result = run_check(exercise, name, fn, seed=seed)
    print(result.report())
    if _strict() and not result.passed:
        raise AssertionError(result.report())


# --------------------------------------------------------------------------------------------------
# Helpers for the judges
# --------------------------------------------------------------------------------------------------


def _shape_line(outputs: Sequence[Output], shapes: Sequence[Sequence[tuple[int, ...]]], what: str) -> Line:
    """All outputs exist and have the expected shapes (one tuple of shapes per case)."""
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


def _close(a: Array, b: Array, rtol: float = 1e-6, atol: float = 1e-9) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= atol + rtol * np.abs(b)))


def _angle_close(a: Array, b: Array, atol: float = 1e-9) -> bool:
    return bool(np.all(np.abs(se2.wrap(np.asarray(a, float) - np.asarray(b, float))) <= atol))


def _count(flags: Sequence[bool]) -> str:
    return f"{len(flags) - sum(flags)} of {len(flags)}"


def _select(cases: Sequence[Case], outputs: Sequence[Output], kind: str) -> list[tuple[Case, list[Array]]]:
    return [(c, o) for c, o in zip(cases, outputs, strict=True) if c.kind == kind and not isinstance(o, str)]


def _compare_line(what: str, pairs: Sequence[tuple[Array, Array]], why: str, rtol: float = 1e-6,
                  atol: float = 1e-9) -> Line:
    flags = [_close(got, want, rtol, atol) for got, want in pairs]
    return Line(what, all(flags), "" if all(flags) else f"{why} ({_count(flags)} cases disagree)")


def _random_pose(rng: np.random.Generator, n: int | None = None, spread: float = 3.0) -> Array:
    shape = (3,) if n is None else (n, 3)
    p = rng.uniform(-spread, spread, size=shape)
    p[..., 2] = rng.uniform(-np.pi, np.pi, size=shape[:-1])
    return p


def _random_info(rng: np.random.Generator, m: int, scale: float = 20.0) -> Array:
    """Random symmetric positive definite 3x3 information matrices (m, 3, 3), condition ~10."""
    L = np.eye(3) + 0.4 * rng.normal(size=(m, 3, 3))
    info = np.einsum("mij,mkj->mik", L, L) + 0.2 * np.eye(3)
    return scale * info * rng.uniform(0.5, 2.0, size=(m, 1, 1))


def random_graph(rng: np.random.Generator, n: int = 6, loops: int = 2, *, noise: float = 1.0,
                 offset: float = 1.0) -> tuple[PoseGraph, Array]:
    """A small random pose graph with full (non-diagonal) information matrices.

    Truth: a random walk of ``n`` poses (steps 0.5-1.5 m, turns up to 0.8 rad, random start).
    Edges: the odometry chain plus ``loops`` random loop closures, measured from the truth with
    noise (``noise`` times 0.05 m / 0.02 rad); the estimate is the truth perturbed by ``offset``
    times 0.1 m / 0.05 rad.

    Returns
    -------
    graph : PoseGraph
        ``poses`` is the perturbed estimate.
    truth : ndarray, shape (n, 3)
    """
    truth = np.zeros((n, 3))
    truth[0] = _random_pose(rng, spread=2.0)
    for k in range(1, n):
        step = np.array([rng.uniform(0.5, 1.5), rng.uniform(-0.3, 0.3), rng.uniform(-0.8, 0.8)])
        truth[k] = se2.compose(truth[k - 1], step)
    ei, ej = list(range(n - 1)), list(range(1, n))
    pairs = [(a, b) for a in range(n) for b in range(a + 2, n)]
    for idx in rng.permutation(len(pairs))[: min(loops, len(pairs))]:
        ei.append(pairs[idx][0])
        ej.append(pairs[idx][1])
    ei_a, ej_a = np.array(ei), np.array(ej)
    z = se2.relative_pose(truth[ei_a], truth[ej_a]) + noise * rng.normal(0.0, [0.05, 0.05, 0.02], (len(ei), 3))
    z[:, 2] = se2.wrap(z[:, 2])
    est = truth + offset * rng.normal(0.0, [0.1, 0.1, 0.05], (n, 3))
    est[:, 2] = se2.wrap(est[:, 2])
    return PoseGraph(est, ei_a, ej_a, z, _random_info(rng, len(ei))), truth


def _H_g(graph: PoseGraph, poses: Array, fixed: Sequence[int]) -> tuple[Array, Array]:
    H, g, _ = linearize.normal_equations(graph, poses, fixed=sorted(set(int(f) for f in fixed)))
    return H.toarray(), g


# --------------------------------------------------------------------------------------------------
# ex01_map_objective: Problem 1
# --------------------------------------------------------------------------------------------------


def _nll_scipy(graph: PoseGraph, poses: Array) -> float:
    """-sum_ij log N(e_ij; 0, Sigma_ij) with scipy.stats (the reference for Problem 1)."""
    from scipy.stats import multivariate_normal

    e = linearize.residuals(graph, poses)
    return -float(sum(multivariate_normal(mean=np.zeros(3), cov=np.linalg.inv(graph.info[k])).logpdf(e[k])
                      for k in range(graph.n_edges)))


def _graph_cases(rng: np.random.Generator, n_graphs: int = 3) -> list[Case]:
    cases = []
    for g in range(n_graphs):
        graph, truth = random_graph(rng, n=int(rng.integers(4, 8)), loops=int(rng.integers(1, 3)))
        other = truth + rng.normal(0.0, [0.2, 0.2, 0.1], truth.shape)
        cases.append(Case((graph, graph.poses.copy()), "random", {"graph": g}))
        cases.append(Case((graph, other), "other", {"graph": g}))
    return cases


def _cases_weighted(rng: np.random.Generator) -> list[Case]:
    cases = _graph_cases(rng, 3)
    graph, truth = random_graph(rng, n=5, loops=1, noise=0.0)
    cases.append(Case((graph, truth), "truth"))
    return cases


def _judge_weighted(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[()]] * len(cases), "returns one number per graph")]
    if not lines[0].ok:
        return lines
    got = [float(o[0]) for o in outputs]
    ref = [linearize.cost(c.args[0], c.args[1]) for c in cases]
    ok = [_close(a, b, 1e-8, 1e-9) for a, b in zip(got, ref, strict=True)]
    why = ""
    if not all(ok):
        k = ok.index(False)
        graph, poses = cases[k].args
        e = linearize.residuals(graph, poses)
        plain = float(np.sum(e * e))
        if _close(got[k], 0.5 * ref[k], 1e-6):
            why = "your value is half of F: this course's F has no factor 1/2"
        elif _close(got[k], plain, 1e-6):
            why = "your value ignores the information matrices Omega_ij"
        else:
            why = "your value is not sum_ij e_ij^T Omega_ij e_ij"
    lines.append(Line("equals sum_ij e_ij^T Omega_ij e_ij on 3 random graphs with full information matrices",
                      all(ok), why))
    truth = [g for c, g in zip(cases, got, strict=True) if c.kind == "truth"]
    lines.append(Line("is zero at the truth when the measurements are exact", all(abs(v) < 1e-9 for v in truth),
                      "the residuals vanish there, so F must be 0"))
    return lines


def _judge_nll(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[()]] * len(cases), "returns one number per graph and pose set")]
    if not lines[0].ok:
        return lines
    got = [float(o[0]) for o in outputs]
    ref = [_nll_scipy(*c.args) for c in cases]
    F = [linearize.cost(*c.args) for c in cases]
    ok = [_close(a, b, 1e-8, 1e-8) for a, b in zip(got, ref, strict=True)]
    why = ""
    if not all(ok):
        k = ok.index(False)
        if _close(got[k], 0.5 * F[k], 1e-6):
            why = "your value is F/2: the Gaussian's normalising constant is missing"
        elif _close(got[k], F[k], 1e-6):
            why = "your value is F: the negative log-density has a factor 1/2 and a normalising constant"
        elif _close(got[k] - 0.5 * F[k], -(ref[k] - 0.5 * F[k]), 1e-6):
            why = "the sign of the normalising constant is wrong"
        else:
            why = "your value differs from -sum_ij log N(e_ij; 0, Sigma_ij)"
    lines.append(Line("equals -sum_ij log N(e_ij; 0, Sigma_ij) from scipy.stats.multivariate_normal", all(ok), why))
    # Problem 1: the NLL minus F/2 does not depend on the poses.
    diffs = []
    for g in {c.meta["graph"] for c in cases if "graph" in c.meta}:
        ks = [k for k, c in enumerate(cases) if c.meta.get("graph") == g]
        a, b = ks[0], ks[1]
        diffs.append(_close(got[a] - got[b], 0.5 * (F[a] - F[b]), 1e-6, 1e-8))
    lines.append(Line("changes with the poses exactly as F/2 does (weighted least-squares form)", all(diffs),
                      "" if all(diffs) else
                      f"NLL(X1) - NLL(X2) differs from (F(X1) - F(X2))/2 ({_count(diffs)} graphs)"))
    return lines


def _cases_constant(rng: np.random.Generator) -> list[Case]:
    return [Case((random_graph(rng, n=int(rng.integers(3, 8)), loops=1)[0],)) for _ in range(4)]


def _judge_constant(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[()]] * len(cases), "returns one number per graph")]
    if not lines[0].ok:
        return lines
    pairs = []
    for c, o in zip(cases, outputs, strict=True):
        graph = c.args[0]
        pairs.append((o[0], np.array(_nll_scipy(graph, graph.poses) - 0.5 * linearize.cost(graph, graph.poses))))
    lines.append(_compare_line("NLL(X) = constant + F(X)/2 with your constant (checked against scipy.stats)", pairs,
                               "your constant does not make up the difference between the NLL and F/2", 1e-8, 1e-8))
    return lines


# --------------------------------------------------------------------------------------------------
# ex02_between_error
# --------------------------------------------------------------------------------------------------


def _cases_wrap(rng: np.random.Generator) -> list[Case]:
    seam = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, 0.0, np.pi - 1e-9, -np.pi + 1e-9])
    return [
        Case((rng.uniform(-20, 20, 25),)),
        Case((rng.uniform(-3, 3, (4, 3)),)),
        Case((seam,), "seam"),
        Case((float(rng.uniform(4, 9)),), "scalar"),
    ]


def _judge_wrap(cases: list[Case], outputs: list[Output]) -> list[Line]:
    shapes = [[np.shape(c.args[0])] for c in cases]
    lines = [_shape_line(outputs, shapes, "returns an array of the input's shape (a 0-d array for a number)")]
    if not lines[0].ok:
        return lines
    got = [o[0] for o in outputs]
    inside = [bool(np.all((g > -np.pi) & (g <= np.pi))) for g in got]
    lines.append(Line("every result lies in (-pi, pi]", all(inside),
                      "some results are outside (-pi, pi] (note: -pi itself is outside; it wraps to +pi)"))
    turns = [np.asarray(c.args[0], float) - g for c, g in zip(cases, got, strict=True)]
    mult = [bool(np.all(np.abs(t / (2 * np.pi) - np.round(t / (2 * np.pi))) < 1e-9)) for t in turns]
    lines.append(Line("every result differs from its input by a whole number of turns (2 pi k)", all(mult),
                      "wrapping may only add or subtract multiples of 2 pi"))
    seam = [g for c, g in zip(cases, got, strict=True) if c.kind == "seam"]
    ok = bool(seam) and bool(np.isclose(seam[0][0], np.pi) and np.isclose(seam[0][1], np.pi))
    lines.append(Line("pi and -pi both wrap to +pi", ok, "the interval is closed at +pi and open at -pi"))
    return lines


def _cases_relative(rng: np.random.Generator) -> list[Case]:
    cases = [Case((_random_pose(rng), _random_pose(rng))) for _ in range(6)]
    for _ in range(2):
        p = _random_pose(rng)
        cases.append(Case((p, p.copy()), "same"))
    for s in (1.0, -1.0):  # headings on either side of the seam: the difference must be wrapped
        a, b = _random_pose(rng), _random_pose(rng)
        a[2], b[2] = s * 3.0, -s * 3.0
        cases.append(Case((a, b), "seam"))
    return cases


def _judge_relative(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[(3,)]] * len(cases), "returns a 3-vector [dx, dy, dtheta]")]
    if not lines[0].ok:
        return lines
    same = [o[0] for c, o in zip(cases, outputs, strict=True) if c.kind == "same"]
    lines.append(Line("a pose relative to itself is [0, 0, 0]", all(_close(s, np.zeros(3)) for s in same),
                      "inverse(x) (+) x must be the identity"))
    heading = [float(o[0][2]) for o in outputs]
    lines.append(Line("the heading difference is wrapped to (-pi, pi]", all(-np.pi < h <= np.pi for h in heading),
                      "the heading difference must be wrapped"))
    refs = [se2.relative_pose(*c.args) for c in cases]
    ok_t = [_close(o[0][:2], r[:2]) for o, r in zip(outputs, refs, strict=True)]
    ok_a = [_angle_close(o[0][2], r[2]) for o, r in zip(outputs, refs, strict=True)]
    lines.append(Line("the translation is t_j - t_i expressed in the frame of pose i", all(ok_t),
                      "" if all(ok_t) else f"the translation part is wrong ({_count(ok_t)} cases)"))
    lines.append(Line("the heading part is theta_j - theta_i", all(ok_a),
                      "" if all(ok_a) else f"the heading part is wrong ({_count(ok_a)} cases)"))
    return lines


def _cases_between(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(6):
        xi, xj = _random_pose(rng), _random_pose(rng)
        z = se2.relative_pose(xi, xj) + rng.normal(0.0, [0.3, 0.3, 0.2])
        z[2] = se2.wrap(z[2])
        cases.append(Case((xi, xj, z)))
    for _ in range(3):
        xi, xj = _random_pose(rng), _random_pose(rng)
        cases.append(Case((xi, xj, se2.relative_pose(xi, xj)), "truth"))
    for p in range(3):
        xi, xj = _random_pose(rng), _random_pose(rng)
        z = se2.relative_pose(xi, xj) + rng.normal(0.0, [0.3, 0.3, 0.2])
        turn = np.array([0.0, 0.0, 2 * np.pi])
        cases.append(Case((xi, xj, z), "turn_a", {"pair": p}))
        cases.append(Case((xi + turn, xj - turn, z + turn), "turn_b", {"pair": p}))
    for s in (1.0, -1.0):  # error angle just inside the seam
        xi, z = _random_pose(rng), _random_pose(rng, spread=1.0)
        xj = _random_pose(rng)
        xj[2] = se2.wrap(xi[2] + z[2] + s * (np.pi - 1e-3))
        cases.append(Case((xi, xj, z), "seam"))
    return cases


def _judge_between(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[(3,)]] * len(cases), "returns a 3-vector for one edge")]
    if not lines[0].ok:
        return lines
    truth = [o[0] for c, o in zip(cases, outputs, strict=True) if c.kind == "truth"]
    ok = [_close(t, np.zeros(3), 0, 1e-9) for t in truth]
    lines.append(Line("the residual is zero at the truth (z = z_hat)", all(ok),
                      "" if all(ok) else f"nonzero residual with an exact measurement ({_count(ok)} edges)"))
    a = {c.meta["pair"]: o[0] for c, o in zip(cases, outputs, strict=True) if c.kind == "turn_a"}
    b = {c.meta["pair"]: o[0] for c, o in zip(cases, outputs, strict=True) if c.kind == "turn_b"}
    ok = [_close(a[p], b[p], 1e-9, 1e-9) for p in a]
    lines.append(Line("theta and theta + 2 pi (in x_i, x_j or z) give the same residual", all(ok),
                      "" if all(ok) else
                      "adding full turns to the headings changed the residual: wrap the angle error"))
    ang = [float(o[0][2]) for o in outputs]
    lines.append(Line("the angle error is wrapped to (-pi, pi]", all(-np.pi < v <= np.pi for v in ang),
                      "some angle errors lie outside (-pi, pi]"))
    refs = [se2.between_error(*c.args) for c in cases]
    ok_t = [_close(o[0][:2], r[:2]) for o, r in zip(outputs, refs, strict=True)]
    why = ""
    if not all(ok_t):
        zhat = [se2.relative_pose(c.args[0], c.args[1]) for c in cases]
        naive = [_close(o[0][:2], zh[:2] - c.args[2][:2]) for o, zh, c in zip(outputs, zhat, cases, strict=True)]
        if all(naive):
            why = "your translation error is not expressed in the measurement's frame (look at R(dtheta)^T)"
        else:
            why = f"the translation part differs from the lesson's e_ij ({_count(ok_t)} edges)"
    lines.append(Line("the translation part matches the lesson's e_ij at random edges", all(ok_t), why))
    ok_a = [_angle_close(o[0][2], r[2]) for o, r in zip(outputs, refs, strict=True)]
    lines.append(Line("the angle part matches the lesson's e_ij, also next to the +-pi seam", all(ok_a),
                      "" if all(ok_a) else f"the angle part is wrong ({_count(ok_a)} edges)"))
    return lines


# --------------------------------------------------------------------------------------------------
# ex03_jacobians
# --------------------------------------------------------------------------------------------------


def _edge_cases(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(6):
        cases.append(Case((_random_pose(rng), _random_pose(rng), _random_pose(rng, spread=1.0))))
    for s in (1.0, -1.0):
        xi, z = _random_pose(rng), _random_pose(rng, spread=1.0)
        xj = _random_pose(rng)
        xj[2] = se2.wrap(xi[2] + z[2] + s * (np.pi - 1e-3))
        cases.append(Case((xi, xj, z), "seam"))
    for _ in range(2):
        cases.append(Case((_random_pose(rng, spread=100.0), _random_pose(rng, spread=100.0),
                           _random_pose(rng, spread=5.0)), "far"))
    return cases


_PARTIALS = ("x", "y", "theta")


def _judge_jacobian(which: int, cases: list[Case], outputs: list[Output]) -> list[Line]:
    from . import symbolic

    label = "A = de/dx_i" if which == 0 else "B = de/dx_j"
    sub = "i" if which == 0 else "j"
    lines = [_shape_line(outputs, [[(3, 3)]] * len(cases), f"returns a 3x3 matrix {label}")]
    if not lines[0].ok:
        return lines
    got = [o[0] for o in outputs]
    fd = [symbolic.finite_difference_jacobians(se2.between_error, *c.args)[which] for c in cases]
    bad_cols = set()
    flags = []
    for g, f in zip(got, fd, strict=True):
        col_ok = [bool(np.all(np.abs(g[:, k] - f[:, k]) <= 1e-5 * (1.0 + np.abs(f[:, k])))) for k in range(3)]
        bad_cols.update(k for k in range(3) if not col_ok[k])
        flags.append(all(col_ok))
    why = ""
    if bad_cols:
        names = ", ".join(f"d/d{_PARTIALS[k]}_{sub}" for k in sorted(bad_cols))
        why = f"column(s) {names} disagree with central finite differences ({_count(flags)} edges)"
    lines.append(Line(f"matches central finite differences at {len(cases)} seeded random edges "
                      "(also next to the +-pi seam and far from the origin)", all(flags), why))
    sym = symbolic.lambdify_jacobians()
    ref = [sym(*c.args)[which] for c in cases]
    lines.append(_compare_line("matches the SymPy derivative of the lesson's e_ij (lambdified)",
                               list(zip(got, ref, strict=True)), "differs from the symbolic Jacobian", 1e-8, 1e-9))
    return lines


def _cases_edge_jacobian(rng: np.random.Generator) -> list[Case]:
    cases = []
    for k in range(6):
        n = int(rng.integers(3, 7))
        i, j = (int(v) for v in rng.choice(n, size=2, replace=False))
        if k == 0:
            i, j = max(i, j), min(i, j)  # an edge pointing "backwards"
        cases.append(Case((_random_pose(rng), _random_pose(rng), _random_pose(rng, spread=1.0), i, j, n)))
    return cases


def _judge_edge_jacobian(cases: list[Case], outputs: list[Output]) -> list[Line]:
    shapes = [[(3, 3 * c.args[5])] for c in cases]
    lines = [_shape_line(outputs, shapes, "returns the 3 x 3N block row J_ij")]
    if not lines[0].ok:
        return lines
    zero_ok, blocks_ok = [], []
    for c, o in zip(cases, outputs, strict=True):
        xi, xj, z, i, j, n = c.args
        A, B = se2.between_jacobians(xi, xj, z)
        J = o[0]
        mask = np.ones(3 * n, bool)
        mask[3 * i : 3 * i + 3] = mask[3 * j : 3 * j + 3] = False
        zero_ok.append(bool(np.all(J[:, mask] == 0.0)))
        blocks_ok.append(_close(J[:, 3 * i : 3 * i + 3], A) and _close(J[:, 3 * j : 3 * j + 3], B))
    lines.append(Line("is zero outside the column blocks of poses i and j (sparsity)", all(zero_ok),
                      "" if all(zero_ok) else f"nonzeros outside the two blocks ({_count(zero_ok)} edges)"))
    lines.append(Line("holds A in the block of pose i and B in the block of pose j", all(blocks_ok),
                      "" if all(blocks_ok) else f"the blocks are misplaced or wrong ({_count(blocks_ok)} edges; "
                      "the state vector is [x_0, y_0, theta_0, x_1, ...])"))
    return lines


# --------------------------------------------------------------------------------------------------
# ex04_normal_equations: assembly, Problem 2, Problem 4
# --------------------------------------------------------------------------------------------------


def _scaled(graph: PoseGraph, factor: float | Array) -> PoseGraph:
    g = graph.copy()
    g.info = g.info * np.asarray(factor, float).reshape(-1, 1, 1)
    return g


def _cases_assemble(rng: np.random.Generator) -> list[Case]:
    graph, _ = random_graph(rng, n=6, loops=2)
    x = graph.poses.copy()
    heavy = np.ones(graph.n_edges)
    loop = graph.n_edges - 1  # the last edge is a loop closure
    heavy[loop] = 1000.0
    cases = [
        Case((graph, x, [0]), "base"),
        Case((graph, x, [0, 0]), "duplicate"),
        Case((graph, x, [3]), "other_anchor"),
        Case((graph, x, []), "free"),
        Case((_scaled(graph, 10.0), x, [0]), "scaled"),
        Case((_scaled(graph, heavy), x, [0]), "heavy", {"edge": loop}),
    ]
    big, _ = random_graph(rng, n=9, loops=4)
    cases.append(Case((big, big.poses.copy(), [0]), "random"))
    return cases


def _free_size(case: Case) -> int:
    graph, _, fixed = case.args
    return 3 * (graph.n_poses - len(set(int(f) for f in fixed)))


def _gn_step(H: Array, g: Array) -> Array:
    return np.linalg.lstsq(H, -g, rcond=None)[0]


def _judge_assemble(cases: list[Case], outputs: list[Output]) -> list[Line]:
    shapes = [[(_free_size(c), _free_size(c)), (_free_size(c),)] for c in cases]
    lines = [_shape_line(outputs, shapes, "returns H (n x n) and g (n,), n = 3 x (number of free poses), "
                         "anchored poses left out")]
    if not lines[0].ok:
        return lines
    by = {c.kind: (c, o) for c, o in zip(cases, outputs, strict=True)}
    refs = [_H_g(c.args[0], c.args[1], c.args[2]) for c in cases]
    sym = [_close(o[0], o[0].T, 1e-10, 1e-9) for o in outputs]
    lines.append(Line("H is symmetric", all(sym), "H must equal its transpose (sum of J^T Omega J)"))
    okH = [_close(o[0], r[0], 1e-7, 1e-8) for o, r in zip(outputs, refs, strict=True)]
    whyH = ""
    if not all(okH):
        k = okH.index(False)
        Hs, Hr = outputs[k][0], refs[k][0]
        yaw = np.zeros(Hr.shape, bool)
        yaw[2::3, 2::3] = True
        if _close(Hs[~yaw], Hr[~yaw], 1e-7, 1e-8) and _close(Hs[yaw], 2 * Hr[yaw], 1e-7, 1e-8):
            whyH = "the heading-heading entries are counted twice"
        else:
            whyH = f"H differs from sum_ij J_ij^T Omega_ij J_ij ({_count(okH)} cases)"
    lines.append(Line("H = sum_ij J_ij^T Omega_ij J_ij (free, anchored at pose 0 or 3, and scaled graphs)",
                      all(okH), whyH))
    okg = [_close(o[1], r[1], 1e-7, 1e-8) for o, r in zip(outputs, refs, strict=True)]
    whyg = ""
    if not all(okg):
        k = okg.index(False)
        graph, x, fixed = cases[k].args
        unweighted = graph.copy()
        unweighted.info = np.broadcast_to(np.eye(3), graph.info.shape).copy()
        plain = _H_g(unweighted, x, fixed)[1]
        whyg = ("g ignores the information matrices Omega_ij" if _close(outputs[k][1], plain, 1e-7, 1e-8)
                else f"g differs from sum_ij J_ij^T Omega_ij e_ij ({_count(okg)} cases)")
    lines.append(Line("g = sum_ij J_ij^T Omega_ij e_ij", all(okg), whyg))
    # Problem 2: 2 g is the gradient of F (finite differences on the free poses).
    c, o = by["base"]
    graph, x, fixed = c.args
    free = np.flatnonzero(linearize.variable_index(graph.n_poses, fixed) >= 0)
    h, grad = 1e-6, []
    for p in free:
        for d in range(3):
            step = np.zeros_like(x)
            step[p, d] = h
            grad.append((linearize.cost(graph, x + step) - linearize.cost(graph, x - step)) / (2 * h))
    ok = _close(2 * o[1], np.array(grad), 1e-4, 1e-5)
    lines.append(Line("2 g is the gradient of F (central differences; Problem 2)", ok,
                      "" if ok else "2 g does not match the numerical gradient of F"))
    ok = _close(by["duplicate"][1][0], by["base"][1][0], 1e-12, 1e-12) and _close(
        by["duplicate"][1][1], by["base"][1][1], 1e-12, 1e-12)
    lines.append(Line("listing the anchor twice changes nothing (no duplicated anchor node)", ok,
                      "" if ok else "anchoring pose 0 twice gave a different H or g"))
    step_base = _gn_step(*by["base"][1])
    step_scaled = _gn_step(*by["scaled"][1])
    ok = _close(step_scaled, step_base, 1e-6, 1e-9)
    lines.append(Line("scaling every Omega by 10 leaves the Gauss-Newton step (the minimiser) unchanged", ok,
                      "" if ok else "the step H^-1 g changed: H and g must scale alike (is Omega in both?)"))
    c_h, o_h = by["heavy"]
    k = c_h.meta["edge"]
    graph, x0, fixed = c.args
    i, j = int(graph.i[k]), int(graph.j[k])
    e = se2.between_error(x0[i], x0[j], graph.z[k])
    A, B = se2.between_jacobians(x0[i], x0[j], graph.z[k])
    idx = linearize.variable_index(graph.n_poses, fixed)
    res = []
    for step in (step_base, _gn_step(*o_h)):
        d = np.zeros((graph.n_poses, 3))
        d[idx >= 0] = step.reshape(-1, 3)
        r = e + A @ d[i] + B @ d[j]  # the edge's linearized residual after the step
        res.append(float(r @ graph.info[k] @ r))
    # A clear margin, not a rounding-level difference: weights that never reach the step leave the two
    # residuals equal up to the last bits, which then decide a bare "<" either way.
    ok = res[1] < 0.5 * res[0]
    lines.append(Line("raising one loop closure's weight 1000x pulls the step toward satisfying it", ok,
                      "" if ok else "the heavier edge is not fitted better: the weights do not reach the step"))
    return lines


def _spd(rng: np.random.Generator, n: int) -> Array:
    M = rng.normal(size=(n, n))
    return M @ M.T + n * np.eye(n)


def _cases_model(rng: np.random.Generator) -> list[Case]:
    cases = []
    for k in range(5):
        n = int(rng.integers(3, 9))
        H, g = _spd(rng, n), rng.normal(size=n)
        F = float(rng.uniform(1.0, 50.0))
        cases.append(Case((F, g, H, rng.normal(size=n)), "random", {"group": k}))
        star = -np.linalg.solve(H, g)
        cases.append(Case((F, g, H, star), "star", {"group": k}))
        for _ in range(2):
            cases.append(Case((F, g, H, star + 1e-3 * rng.normal(size=n)), "near", {"group": k}))
    return cases


def _judge_model(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[()]] * len(cases), "returns one number")]
    if not lines[0].ok:
        return lines
    got = [float(o[0]) for o in outputs]
    refs = [F + 2 * g @ dx + dx @ H @ dx for F, g, H, dx in (c.args for c in cases)]
    ok = [_close(a, b, 1e-9, 1e-9) for a, b in zip(got, refs, strict=True)]
    why = ""
    if not all(ok):
        half = [F + g @ dx + 0.5 * dx @ H @ dx for F, g, H, dx in (c.args for c in cases)]
        if all(_close(a, b, 1e-9, 1e-9) for a, b in zip(got, half, strict=True)):
            why = "that is the model of F/2; this course's F = sum e^T Omega e has no factor 1/2"
        else:
            why = f"your model differs from F(x + dx) expanded to second order ({_count(ok)} cases)"
    lines.append(Line("equals sum_ij ||e_ij + J_ij dx||^2_Omega written with F, g and H", all(ok), why))
    groups = {c.meta["group"] for c in cases}
    mins = []
    for grp in groups:
        star = [v for c, v in zip(cases, got, strict=True) if c.meta["group"] == grp and c.kind == "star"]
        near = [v for c, v in zip(cases, got, strict=True) if c.meta["group"] == grp and c.kind == "near"]
        mins.append(all(star[0] <= v + 1e-12 for v in near))
    lines.append(Line("is smallest at the solution of H dx = -g", all(mins),
                      "" if all(mins) else "nearby steps give a smaller model value"))
    return lines


def _cases_anchored(rng: np.random.Generator) -> list[Case]:
    cases = []
    for k in range(6):
        x0, x1 = _random_pose(rng), _random_pose(rng)
        forward = k % 2 == 0
        i, j = (0, 1) if forward else (1, 0)
        truth = np.stack([x0, x1])
        z = se2.relative_pose(truth[i], truth[j]) + rng.normal(0.0, [0.2, 0.2, 0.1])
        z[2] = se2.wrap(z[2])
        est = truth + rng.normal(0.0, [0.05, 0.05, 0.02], (2, 3))
        graph = PoseGraph(est, [i], [j], [z], _random_info(rng, 1))
        cases.append(Case((graph, est.copy()), "forward" if forward else "backward", {"pair": k}))
        cases.append(Case((_scaled(graph, 100.0), est.copy()), "scaled", {"pair": k}))
    return cases


def _judge_anchored(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[(3,)]] * len(cases), "returns dx_1, a 3-vector")]
    if not lines[0].ok:
        return lines
    lin, ref = [], []
    for c, o in zip(cases, outputs, strict=True):
        graph, x = c.args
        e = linearize.residuals(graph, x)[0]
        A, B = se2.between_jacobians(x[graph.i[0]], x[graph.j[0]], graph.z[0])
        J1 = B if graph.j[0] == 1 else A
        lin.append(float(np.linalg.norm(e + J1 @ o[0])) <= 1e-8 * (1 + float(np.linalg.norm(e))))
        H, g = _H_g(graph, x, [0])
        ref.append(_close(o[0], np.linalg.solve(H, -g), 1e-7, 1e-10))
    fwd = [ok for c, ok in zip(cases, lin, strict=True) if c.kind != "backward"]
    bwd = [ok for c, ok in zip(cases, lin, strict=True) if c.kind == "backward"]
    lines.append(Line("the step zeroes the linearized residual e + J_1 dx_1 for an edge 0 -> 1", all(fwd),
                      "" if all(fwd) else "e + J_1 dx_1 is not zero: J_1 is the Jacobian with respect to pose 1"))
    lines.append(Line("... and for an edge 1 -> 0 (pose 1 is then the edge's first pose)", all(bwd),
                      "" if all(bwd) else "for an edge 1 -> 0, pose 1 enters through the other Jacobian"))
    lines.append(Line("solves (J_1^T Omega J_1) dx_1 = -J_1^T Omega e, with pose 0 anchored", all(ref),
                      "" if all(ref) else f"not the Gauss-Newton step ({_count(ref)} graphs)"))
    return lines


# --------------------------------------------------------------------------------------------------
# ex05_gauge: Problem 3
# --------------------------------------------------------------------------------------------------


def _cases_transform(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(4):
        graph, _ = random_graph(rng, n=int(rng.integers(3, 8)), loops=1)
        T = _random_pose(rng, spread=5.0)
        cases.append(Case((graph.poses.copy(), T), "random", {"graph": graph}))
    graph, _ = random_graph(rng, n=4, loops=1)
    cases.append(Case((graph.poses.copy(), np.zeros(3)), "identity", {"graph": graph}))
    return cases


def _judge_transform(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[c.args[0].shape] for c in cases], "returns poses of the input's shape (N, 3)")]
    if not lines[0].ok:
        return lines
    ident = [_close(o[0], c.args[0], 1e-12, 1e-12) for c, o in zip(cases, outputs, strict=True) if c.kind == "identity"]
    lines.append(Line("the identity transform [0, 0, 0] changes nothing", all(ident), "T = 0 moved the poses"))
    ok = []
    for c, o in zip(cases, outputs, strict=True):
        ref = se2.compose(np.broadcast_to(c.args[1], c.args[0].shape), c.args[0])
        ok.append(_close(o[0][:, :2], ref[:, :2], 1e-9, 1e-9) and _angle_close(o[0][:, 2], ref[:, 2]))
    lines.append(Line("every pose is mapped to T (+) x_k (positions rotated, then shifted; headings offset)", all(ok),
                      "" if all(ok) else f"some poses are not T (+) x_k ({_count(ok)} cases)"))
    wrapped = [bool(np.all((o[0][:, 2] > -np.pi) & (o[0][:, 2] <= np.pi))) for o in outputs]
    lines.append(Line("headings stay wrapped to (-pi, pi]", all(wrapped), "wrap the new headings"))
    inv = []
    for c, o in zip(cases, outputs, strict=True):
        graph = c.meta["graph"]
        inv.append(_close(linearize.cost(graph, o[0]), linearize.cost(graph, c.args[0]), 1e-9, 1e-9))
    lines.append(Line("the cost F is unchanged by the transform (Problem 3, Proposition 2)", all(inv),
                      "" if all(inv) else "F changed: a global rigid motion must leave every relative pose alone"))
    return lines


def _cases_basis(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(4):
        graph, _ = random_graph(rng, n=int(rng.integers(3, 9)), loops=int(rng.integers(0, 3)))
        cases.append(Case((graph.poses.copy(),), "random", {"graph": graph}))
    return cases


def _judge_basis(cases: list[Case], outputs: list[Output]) -> list[Line]:
    shapes = [[(3 * c.args[0].shape[0], 3)] for c in cases]
    lines = [_shape_line(outputs, shapes, "returns a 3N x 3 matrix (three columns)")]
    if not lines[0].ok:
        return lines
    rank, null = [], []
    for c, o in zip(cases, outputs, strict=True):
        D = o[0]
        norms = np.linalg.norm(D, axis=0)
        if np.any(norms == 0):
            rank.append(False)
            null.append(False)
            continue
        s = np.linalg.svd(D / norms, compute_uv=False)
        rank.append(bool(s[-1] > 1e-6 * s[0]))
        H, _ = _H_g(c.meta["graph"], c.args[0], [])
        null.append(bool(np.linalg.norm(H @ (D / norms)) <= 1e-8 * np.linalg.norm(H)))
    lines.append(Line("the three columns are linearly independent", all(rank),
                      "" if all(rank) else "a zero or repeated column: the null space is 3-dimensional"))
    lines.append(Line("H d = 0 for every column d (H of the unanchored graph at these poses)", all(null),
                      "" if all(null) else f"some columns are not in the null space of H ({_count(null)} graphs; "
                      "think of what a global rotation does to the positions)"))
    return lines


def _block_diag(a: Array, b: Array) -> Array:
    """H of two disconnected graphs side by side."""
    out = np.zeros((a.shape[0] + b.shape[0],) * 2)
    out[: a.shape[0], : a.shape[0]] = a
    out[a.shape[0] :, a.shape[0] :] = b
    return out


def _cases_nulldim(rng: np.random.Generator) -> list[Case]:
    graph, _ = random_graph(rng, n=5, loops=1)
    H_free, _ = _H_g(graph, graph.poses, [])
    H_anch, _ = _H_g(graph, graph.poses, [0])
    cases = [Case((H_free,), "free", {"dim": 3}), Case((H_anch,), "anchored", {"dim": 0})]
    H_prior, _, _ = linearize.normal_equations(
        graph, graph.poses, fixed=(), priors=[linearize.Prior(2, graph.poses[2].copy(), np.eye(3))])
    cases.append(Case((H_prior.toarray(),), "prior", {"dim": 0}))
    other, _ = random_graph(rng, n=4, loops=1)
    Hb, _ = _H_g(other, other.poses, [])
    cases.append(Case((_block_diag(H_free, Hb),), "two_pieces", {"dim": 6}))
    cases.append(Case((_block_diag(H_anch, Hb),), "one_anchored", {"dim": 3}))
    return cases


_NULL_WHAT = {
    "free": "no anchor: 3 (global x, y, yaw)",
    "anchored": "pose 0 anchored: 0",
    "prior": "a prior on one pose: 0",
    "two_pieces": "two disconnected pieces, no anchor: 6",
    "one_anchored": "two pieces, one anchored: 3",
}


def _judge_nulldim(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[()]] * len(cases), "returns one integer")]
    if not lines[0].ok:
        return lines
    for c, o in zip(cases, outputs, strict=True):
        ok = float(o[0]) == c.meta["dim"]
        lines.append(Line(f"null-space dimension with {_NULL_WHAT[c.kind]}", ok,
                          "" if ok else
                          f"you found {float(o[0]):g}; use a tolerance relative to the largest eigenvalue"))
    return lines


# --------------------------------------------------------------------------------------------------
# ex06_lm: Problem 5 and the LM loop
# --------------------------------------------------------------------------------------------------


def _cases_lm_step(rng: np.random.Generator) -> list[Case]:
    cases = []
    for lam in (1e-9, 1.0, 10.0, 1e8):
        n = int(rng.integers(3, 9))
        cases.append(Case((_spd(rng, n), rng.normal(size=n), lam), "spd", {"lam": lam}))
    n = 6  # a singular (gauge-like) H: only the damping makes the system solvable
    M = rng.normal(size=(n, n - 3))
    cases.append(Case((M @ M.T, rng.normal(size=n), 0.1), "singular", {"lam": 0.1}))
    return cases


def _judge_lm_step(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[c.args[1].shape] for c in cases], "returns a step dx of the size of g")]
    if not lines[0].ok:
        return lines
    ok = []
    for c, o in zip(cases, outputs, strict=True):
        H, g, lam = c.args
        ok.append(_close(o[0], np.linalg.solve(H + lam * np.eye(len(g)), -g), 1e-7, 1e-12))
    lines.append(Line("solves (H + lambda I) dx = -g (also for a singular H)", all(ok),
                      "" if all(ok) else f"dx does not solve the damped normal equations ({_count(ok)} cases)"))
    small = [_close(o[0], np.linalg.solve(c.args[0], -c.args[1]), 1e-6, 1e-12)
             for c, o in zip(cases, outputs, strict=True) if c.meta["lam"] < 1e-6]
    lines.append(Line("a tiny lambda gives the Gauss-Newton step", all(small), "lambda -> 0 must recover H dx = -g"))
    big = []
    for c, o in zip(cases, outputs, strict=True):
        if c.meta["lam"] >= 1e6:
            H, g, lam = c.args
            big.append(_close(o[0], -g / lam, 1e-4, 1e-14))
    lines.append(Line("a huge lambda gives a short step along -g (Problem 5)", all(big),
                      "with lambda >> ||H||, dx should approach -g / lambda"))
    return lines


def _cases_gain(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(6):
        n = int(rng.integers(3, 8))
        H, g = _spd(rng, n), rng.normal(size=n)
        dx = -np.linalg.solve(H + rng.uniform(0.1, 5.0) * np.eye(n), g)
        F = float(rng.uniform(5.0, 50.0))
        F_new = F + float(rng.uniform(-2.0, 1.0))
        cases.append(Case((F, F_new, g, H, dx)))
    return cases


def _judge_gain(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[()]] * len(cases), "returns one number rho")]
    if not lines[0].ok:
        return lines
    got = [float(o[0]) for o in outputs]
    ref = [(F - Fn) / -(2 * g @ dx + dx @ H @ dx) for F, Fn, g, H, dx in (c.args for c in cases)]
    ok = [_close(a, b, 1e-9, 1e-12) for a, b in zip(got, ref, strict=True)]
    why = ""
    if not all(ok):
        half = [(F - Fn) / -(g @ dx + 0.5 * dx @ H @ dx) for F, Fn, g, H, dx in (c.args for c in cases)]
        if all(_close(a, b, 1e-9, 1e-12) for a, b in zip(got, half, strict=True)):
            why = "your predicted decrease uses the 1/2 convention; here L(dx) = F + 2 g^T dx + dx^T H dx"
        elif all(_close(a, -b, 1e-9, 1e-12) for a, b in zip(got, ref, strict=True)):
            why = "the sign is flipped: rho > 0 must mean the cost went down"
        else:
            why = f"rho differs from actual / predicted decrease ({_count(ok)} cases)"
    lines.append(Line("rho = (F - F_new) / (F - L(dx)), the actual over the predicted decrease", all(ok), why))
    return lines


def _cases_lambda(rng: np.random.Generator) -> list[Case]:
    return [Case((lam, rho)) for lam in (1e-4, 1.0, 1e3) for rho in (-5.0, -0.5, 0.0, 0.3, 0.8, 0.95, 1.0)]


def _judge_lambda(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[()]] * len(cases), "returns one number, the new lambda")]
    if not lines[0].ok:
        return lines
    got = [float(o[0]) for o in outputs]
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


def lm_start(rng: np.random.Generator, n: int = 12) -> PoseGraph:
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
        g = lm_start(rng)
        cases.append(Case((g, g.poses.copy(), 1e-3, 100), "poor_start"))
    g, _ = random_graph(rng, n=8, loops=2)
    cases.append(Case((g, g.poses.copy(), 1e-3, 100), "easy"))
    return cases


def _judge_lm(cases: list[Case], outputs: list[Output]) -> list[Line]:
    from . import solvers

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
    first = [_close(o[0][0], c.args[1], 0, 1e-12) for c, o in zip(cases, outputs, strict=True)]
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
                      "" if all(reach) else f"the final cost is above the minimum ({_count(reach)} graphs): "
                      "stopping too early, or lambda never shrinks?"))
    return lines


# --------------------------------------------------------------------------------------------------
# The catalogue
# --------------------------------------------------------------------------------------------------


def _judge_A(cases: list[Case], outputs: list[Output]) -> list[Line]:
    return _judge_jacobian(0, cases, outputs)


def _judge_B(cases: list[Case], outputs: list[Output]) -> list[Line]:
    return _judge_jacobian(1, cases, outputs)


_E1, _E2, _E3 = "ex01_map_objective", "ex02_between_error", "ex03_jacobians"
_E4, _E5, _E6 = "ex04_normal_equations", "ex05_gauge", "ex06_lm"

#: Every task, by exercise, in notebook order.
EXERCISES: dict[str, tuple[Task, ...]] = {
    _E1: (
        Task(_E1, "weighted_squared_error", "weighted_squared_error", 1, 1, _cases_weighted, _judge_weighted),
        Task(_E1, "negative_log_likelihood", "negative_log_likelihood", 2, 1, _graph_cases, _judge_nll),
        Task(_E1, "nll_constant", "nll_constant", 1, 1, _cases_constant, _judge_constant),
    ),
    _E2: (
        Task(_E2, "wrap", "wrap", 1, 1, _cases_wrap, _judge_wrap),
        Task(_E2, "relative_pose", "relative_pose", 1, 1, _cases_relative, _judge_relative),
        Task(_E2, "between_error", "between_error", 2, 1, _cases_between, _judge_between),
    ),
    _E3: (
        Task(_E3, "jacobian_A", "jacobian_A", 2, 1, _edge_cases, _judge_A),
        Task(_E3, "jacobian_B", "jacobian_B", 1, 1, _edge_cases, _judge_B),
        Task(_E3, "edge_jacobian", "edge_jacobian", 1, 1, _cases_edge_jacobian, _judge_edge_jacobian),
    ),
    _E4: (
        Task(_E4, "assemble", "assemble", 3, 2, _cases_assemble, _judge_assemble),
        Task(_E4, "quadratic_model", "quadratic_model", 1, 1, _cases_model, _judge_model),
        Task(_E4, "anchored_step", "anchored_step", 2, 1, _cases_anchored, _judge_anchored),
    ),
    _E5: (
        Task(_E5, "global_transform", "global_transform", 1, 1, _cases_transform, _judge_transform),
        Task(_E5, "gauge_basis", "gauge_basis", 2, 1, _cases_basis, _judge_basis),
        Task(_E5, "null_space_dimension", "null_space_dimension", 1, 1, _cases_nulldim, _judge_nulldim),
    ),
    _E6: (
        Task(_E6, "lm_step", "lm_step", 1, 1, _cases_lm_step, _judge_lm_step),
        Task(_E6, "gain_ratio", "gain_ratio", 1, 1, _cases_gain, _judge_gain),
        Task(_E6, "update_lambda", "update_lambda", 1, 1, _cases_lambda, _judge_lambda),
        Task(_E6, "levenberg_marquardt", "levenberg_marquardt", 2, 1, _cases_lm, _judge_lm),
    ),
}


def get_task(exercise: str, name: str) -> Task:
    """The task ``name`` of ``exercise``; ValueError naming the known ones otherwise."""
    if exercise not in EXERCISES:
        raise ValueError(f"unknown exercise {exercise!r}; known: {', '.join(EXERCISES)}")
    for t in EXERCISES[exercise]:
        if t.name == name:
            return t
    raise ValueError(f"exercise {exercise!r} has no task {name!r}; its tasks: "
                     f"{', '.join(t.name for t in EXERCISES[exercise])}")


def max_points(exercise: str) -> int:
    """Total points of an exercise."""
    return sum(t.points for t in EXERCISES[exercise])
