"""What a solver run returns: its per-step log, its result, the lesson's log line, the best of several runs.

Every solver (:mod:`posegraph_lesson.optimize.solvers`, :mod:`posegraph_lesson.optimize.trust_region`) runs
the one iteration loop of :mod:`posegraph_lesson.optimize.engine`, which writes one
:class:`IterationRecord` per step it tries and returns a :class:`SolverResult`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .problem import Problem

Array = NDArray[np.float64]

__all__ = ["METHODS", "IterationRecord", "SolverResult", "best_run", "history_lines", "log_line"]

#: The solvers' names: what ``result.method`` says and what :func:`posegraph_lesson.optimize.auto.solve`
#: and the command line's ``--method`` take.
METHODS = ("gauss_newton", "levenberg_marquardt", "dogleg")


@dataclass
class IterationRecord:
    """One step tried: the cost where it started, the step, and what became of it.

    An iteration linearizes at the held estimate and tries steps until one is kept (or the method gives
    up), so it holds one record per step tried: one for Gauss-Newton, one per damping tried for LM, one per
    radius tried for dogleg, plus the Gauss-Newton lookahead steps (see
    :func:`posegraph_lesson.optimize.engine.lookahead`).

    Attributes
    ----------
    iteration : int
        The iteration the step belongs to (``max_iterations`` caps these).
    cost : float
        F at the point the step was taken from (the lesson's printed ``chi2``), priors included: the
        solver's held estimate, or a Gauss-Newton lookahead point.
    step_norm : float
        ``||dx||`` of the step.
    new_cost : float
        F after the step (whether or not it was kept).
    gain_ratio : float
        Actual over predicted decrease, ``(F - F_new) / (F - L(dx))``; ``-inf`` when the model predicted no
        decrease (in every method).
    lam : float
        The damping of the step: 0 for an undamped Gauss-Newton step (in every method), LM's lambda for a
        damped step, nan for dogleg's steps along the steepest descent.
    radius : float
        Dogleg's trust radius for the step; nan in the other methods and for lookahead steps.
    accepted : bool
        Whether the step was kept (always True for Gauss-Newton).
    """

    iteration: int
    cost: float
    step_norm: float
    new_cost: float
    gain_ratio: float
    lam: float
    radius: float
    accepted: bool


@dataclass
class SolverResult:
    """What a solver returns.

    Attributes
    ----------
    poses : ndarray, shape (N, 3)
        The final estimate.
    cost : float
        F at ``poses`` (edges only: the lesson's objective, comparable across gauges).
    initial_cost : float
        F at the initial guess.
    iterations : int
        Number of iterations run: linearizations at a held estimate, each with the steps it tried.
    stop_reason : str
        ``"step"`` (||dx|| < step_tol), ``"cost"`` (relative decrease < cost_tol), ``"rate"`` (the
        decrease still to come, estimated from two Gauss-Newton steps, < rate_tol), ``"max_iterations"``,
        ``"lambda"`` (LM damping grew past its cap without finding a better point; for dogleg, the
        trust radius shrank below its floor) or ``"diverged"`` (the cost became non-finite).
    history : list of IterationRecord
        One record per step tried (see :class:`IterationRecord`).
    method : str
        One of :data:`METHODS` (``"gnc_<loss>"`` for graduated non-convexity).
    problem : Problem or None
        The problem solved: graph, initial guess, error model and gauge (what covariances and
        further runs reuse).
    gradient_norm : float
        ``max |g|`` at ``poses``, with ``g = J^T Omega e`` (half the gradient of F, priors included,
        anchored poses left out): near zero at a minimum (nan when the run diverged).
    solves : int
        Number of linear solves (factorizations): one per step for Gauss-Newton and LM; dogleg tries a
        smaller step after a rejected one without a new factorization.
    time : float
        Wall time in seconds (for display; never asserted).
    weights : ndarray, shape (M,), or None
        With a robust ``kernel``: each edge's final IRLS weight ``rho'(s)`` (1 on quadratic edges);
        None for plain least squares.
    rejected : ndarray of bool, shape (M,), or None
        From the outlier-rejecting solvers (:func:`posegraph_lesson.analysis.rejection.robust_solve`,
        :func:`posegraph_lesson.optimize.gnc.gnc`): the loop closures judged wrong; None elsewhere.
    details : dict or None
        What a multi-stage solver found on the way (``robust_solve``: its stages).
    """

    poses: Array
    cost: float
    initial_cost: float
    iterations: int
    stop_reason: str
    history: list[IterationRecord] = field(default_factory=list)
    method: str = ""
    problem: Problem | None = None
    gradient_norm: float = float("nan")
    solves: int = -1
    time: float = 0.0
    weights: Array | None = None
    rejected: NDArray[np.bool_] | None = None
    details: dict | None = None

    def __post_init__(self) -> None:
        if self.solves < 0:
            self.solves = self.iterations

    @property
    def init_name(self) -> str:
        """Which initial guess was used (``"given"`` for poses passed in)."""
        return self.problem.init_name if self.problem is not None else "file"

    @property
    def converged(self) -> bool:
        """True when a tolerance (not the cap or a failure) ended the run."""
        return self.stop_reason in ("step", "cost", "rate")

    def costs(self) -> Array:
        """F of the held estimate at the start of each iteration, then the final F, shape (iterations + 1,).

        Non-increasing for the descent methods (LM, dogleg); priors included.
        """
        starts: dict[int, float] = {}
        held = self.history[0].cost if self.history else self.initial_cost
        for h in self.history:
            starts.setdefault(h.iteration, h.cost)
            if h.accepted:
                held = h.new_cost
        return np.array([*starts.values(), held])

    def summary(self) -> str:
        """One line: method, F at the start and the end (6 significant digits), iterations, solves, stop reason.

        A count is exact up to 20; a longer run says "more than 20", since its exact length moves with
        rounding. At the cap the iterations are exact (the solves within them still move).
        """
        capped = self.stop_reason == "max_iterations"
        its = str(self.iterations) if self.iterations <= 20 or capped else "more than 20"
        solves = str(self.solves) if self.solves <= 20 else "more than 20"
        return (f"{self.method}: F {self.initial_cost:.6g} -> {self.cost:.6g} in {its} iterations, "
                f"{solves} linear solves (stopped: {self.stop_reason})")


def log_line(record: IterationRecord, method: str) -> str:
    """The lesson's per-step line ``iter=00 chi2=... |dx|=...``, with LM's lambda or dogleg's radius."""
    extra = {"levenberg_marquardt": f" lambda={record.lam:.3e}", "dogleg": f" radius={record.radius:.3e}"}
    return (f"iter={record.iteration:02d} chi2={record.cost:.6f} |dx|={record.step_norm:.3e}"
            + extra.get(method, ""))


def history_lines(result: SolverResult) -> list[str]:
    """The lines a ``verbose=True`` run printed, rebuilt from ``result.history``."""
    return [log_line(h, result.method) for h in result.history]


def best_run(runs: Sequence[SolverResult]) -> SolverResult:
    """The run with the lowest final F (a NaN cost counts as worst; the first of equals)."""
    return min(runs, key=lambda r: r.cost if r.cost == r.cost else float("inf"))
