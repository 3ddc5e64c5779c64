"""The one-call solve: start from several initial guesses, keep the lowest optimum.

Gauss-Newton and LM end in the minimum of the basin they start in (lesson, section 4), and on
maps with noisy headings the file's odometry guess is in a poor basin. The two global linear
guesses of :mod:`posegraph_lesson.optimize.initial` (``"chordal"`` and ``"orientation_first"``) cost one or
two sparse solves each and start in the global basin on most maps; neither is best on every map
(chordal resolves the turns of the loop closures without a tree; orientation-first, where its
tree resolves them right, solves the headings exactly in the lesson's angle differences). The
rule ``init="auto"``: run the solver from both, and from the file's poses too when those start
lower than both; keep the run with the lowest final F.
"""

from __future__ import annotations

from collections.abc import Callable

from ..core.graph import PoseGraph
from .gauge import gauge_fix
from .linearize import cost
from .problem import Problem
from .result import METHODS, SolverResult, best_run
from .solvers import gauss_newton, levenberg_marquardt
from .trust_region import dogleg

__all__ = ["AUTO_INITS", "SOLVERS", "auto_initial_guesses", "solve", "solve_from_each"]

#: The guesses ``init="auto"`` always starts from.
AUTO_INITS = ("chordal", "orientation_first")
#: Solvers by name (:data:`posegraph_lesson.optimize.result.METHODS`, what ``result.method`` says), for
#: :func:`solve` and the command line.
SOLVERS: dict[str, Callable[..., SolverResult]] = dict(zip(METHODS, (gauss_newton, levenberg_marquardt, dogleg),
                                                           strict=True))


def auto_initial_guesses(graph: PoseGraph, error: str = "lesson", **options) -> list[Problem]:
    """The problems ``init="auto"`` solves: one per guess of :data:`AUTO_INITS`, then ``"file"`` if it starts lower.

    ``options`` are the objective's keywords (``gauge, anchor, prior_info, update``), the same for all.
    """
    file = Problem.build(graph, init="file", error=error, **options)
    # A graph the solvers would refuse (a piece without anchor) is refused before any guess is built.
    gauge_fix(graph, file.initial_poses, file.gauge, file.anchors, file.prior_info, require=file.gauge != "none")
    problems = [Problem.build(graph, init=name, error=error, **options) for name in AUTO_INITS]
    start = [cost(graph, p.initial_poses, error=error) for p in problems]
    if cost(graph, graph.poses, error=error) < min(start):
        problems.append(file)
    return problems


def solve(graph: PoseGraph, *, init: str = "auto", method: str = "levenberg_marquardt", error: str = "lesson",
          **options) -> SolverResult:
    """Solve ``graph`` with ``method`` from ``init``; ``init="auto"`` keeps the best of several starts.

    Parameters
    ----------
    graph : PoseGraph
    init : str
        ``"auto"`` (see the module docstring) or one name of :data:`posegraph_lesson.optimize.initial.INITS`.
    method : {"gauss_newton", "levenberg_marquardt", "dogleg"}
    error : {"lesson", "logmap"}
    **options
        Further keywords of the solver (``gauge``, ``anchor``, ``max_iterations``, ...).

    Returns
    -------
    SolverResult
        The run with the lowest final F (``result.init_name`` names its start); ``time`` and ``solves``
        add up all the runs made.
    """
    runs = solve_from_each(graph, init=init, method=method, error=error, **options)
    best = best_run(runs)
    best.time = sum(r.time for r in runs)
    best.solves = sum(r.solves for r in runs)
    return best


def solve_from_each(graph: PoseGraph, *, init: str = "auto", method: str = "levenberg_marquardt", error: str = "lesson",
                    **options) -> list[SolverResult]:
    """The runs :func:`solve` makes, one per start (one run unless ``init="auto"``), in the order made."""
    if method not in SOLVERS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(SOLVERS)}")
    fn = SOLVERS[method]
    objective = {k: options.pop(k) for k in ("gauge", "anchor", "prior_info", "update") if k in options}
    if init != "auto":
        return [fn(graph, init=init, error=error, **objective, **options)]
    return [fn(problem=p, **options) for p in auto_initial_guesses(graph, error, **objective)]
