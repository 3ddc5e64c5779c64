"""The one iteration loop of Gauss-Newton, Levenberg-Marquardt and Powell's dogleg.

An iteration linearizes F at the held estimate (H, g) and tries steps until one is kept or the method
gives up. What differs between the methods is only the step rule (a :class:`StepRule`): which step
to try next (:meth:`StepRule.propose`, with the decrease its model predicts) and what to change after a
kept or a rejected step (LM's damping, dogleg's radius). Everything else is written here once: the
set-up from the :class:`~posegraph_lesson.optimize.problem.Problem`, the gain ratio

    rho = (F - F_new) / (F - L(dx)),   L(dx) = F + 2 g^T dx + dx^T H dx,

the test that keeps a step (F decreases; Gauss-Newton keeps every step), the Gauss-Newton lookahead
after a rejected Gauss-Newton step, the :class:`~posegraph_lesson.optimize.result.IterationRecord` log
and its ``verbose`` line, the stopping test (:class:`~posegraph_lesson.optimize.stopping.StoppingTest`),
the iteration cap and the count of linear solves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from .objective import Objective
from .problem import Problem
from .result import IterationRecord, SolverResult, log_line
from .stopping import StoppingTest

Array = NDArray[np.float64]

__all__ = ["GaussNewtonTrials", "Proposal", "StepRule", "Tolerances", "lookahead", "run"]


@dataclass(frozen=True)
class Tolerances:
    """When a run stops: the iteration cap and the criteria of the stopping test.

    Attributes
    ----------
    max_iterations : int
        Cap on the iterations (linearizations at a held estimate, each with every step it tries).
    step_tol, cost_tol, rate_tol : float
        See :class:`~posegraph_lesson.optimize.stopping.StoppingTest`.
    """

    max_iterations: int = 50
    step_tol: float = 1e-8
    cost_tol: float = 1e-12
    rate_tol: float = 1e-10


@dataclass
class Proposal:
    """A step a rule proposes at the held estimate.

    Attributes
    ----------
    dx : ndarray, shape (n,)
        The step on the free poses.
    predicted : float
        The decrease the quadratic model predicts, ``F - L(dx)``.
    undamped : bool
        True for the Gauss-Newton step ``-H^-1 g``: only those feed the rate rule and may start a lookahead.
    lam, radius : float
        What the record says (:class:`~posegraph_lesson.optimize.result.IterationRecord`).
    solves : int
        Linear solves made for it (0 when a factorization is reused).
    trial : bool
        A try outside the rule's own schedule (LM's Gauss-Newton trial): its rejection is not a small-step stop.
    """

    dx: Array
    predicted: float
    undamped: bool
    lam: float
    radius: float = float("nan")
    solves: int = 1
    trial: bool = False


class StepRule(Protocol):
    """What a method supplies to :func:`run`: its step and how it adapts."""

    method: str
    #: Keep every step (Gauss-Newton) instead of only those that lower F.
    keeps_every_step: bool
    #: Gauss-Newton steps the lookahead may take beyond a rejected Gauss-Newton step (0: none).
    lookahead: int

    def needs_gauge(self, problem: Problem) -> bool:
        """Whether H must be regular (a gauge fixed)."""

    def propose(self, obj: Objective, H, g: Array) -> Proposal:
        """The next step to try at the held estimate, whose H (upper triangle) and g are given."""

    def lookahead_due(self) -> bool:
        """After a rejected Gauss-Newton step: whether to continue Gauss-Newton from there."""

    def after_lookahead(self, found: bool) -> None:
        """What the lookahead came to (``found``: a point below the held F)."""

    def accepted(self, p: Proposal, rho: float, step: float, by_lookahead: bool) -> None:
        """A step was kept (``rho``, ``step``: of the point kept); adapt for the next iteration."""

    def rejected(self, p: Proposal, step: float) -> str | None:
        """A step was rejected; adapt for the next try. Returns a stop reason (``"lambda"``) or None."""


@dataclass
class GaussNewtonTrials:
    """When a descent method tries a Gauss-Newton excursion (LM: the undamped trial; dogleg: the lookahead).

    One is due after every accepted step (and at the start); after a failed one the method waits
    1, 2, 4, ... accepted steps of its own before the next, so that where Gauss-Newton fails the
    trials cost few solves, and where it works every step is one.
    """

    enabled: bool = True
    wait: int = 0
    backoff: int = 0

    def due(self) -> bool:
        """True when the next try should be the Gauss-Newton one."""
        return self.enabled and self.wait <= 0

    def succeeded(self) -> None:
        self.wait = self.backoff = 0

    def failed(self) -> None:
        self.backoff = max(1, 2 * self.backoff)
        self.wait = self.backoff

    def own_step_accepted(self) -> None:
        self.wait -= 1


def gain_ratio(F: float, F_new: float, predicted: float) -> float:
    """``(F - F_new) / predicted``, the actual over the predicted decrease; ``-inf`` when none was predicted."""
    return float((F - F_new) / predicted) if predicted > 0 else -np.inf


class _Run:
    """The state of one run: the objective, the held estimate with its H, g and F, the log."""

    def __init__(self, problem: Problem, rule: StepRule, tol: Tolerances, linear_solver: str, verbose: bool):
        self.rule, self.verbose = rule, verbose
        self.obj = Objective(problem, linear_solver, require_gauge=rule.needs_gauge(problem))
        self.stop = StoppingTest(tol.step_tol, tol.cost_tol, tol.rate_tol)
        self.x = problem.initial_poses.copy()
        self.e = self.obj.residuals(self.x)  # residuals at x, kept with it
        self.H, self.g, self.F = self.obj.assemble(self.x, self.e)
        self.F0 = self.obj.edge_cost(self.x, self.F)
        self.history: list[IterationRecord] = []
        self.solves = 0
        self.g_fresh = True  # g is the gradient at x

    def record(self, k: int, F: float, step: float, F_new: float, rho: float, lam: float, radius: float,
               accepted: bool) -> None:
        rec = IterationRecord(iteration=k, cost=F, step_norm=step, new_cost=F_new, gain_ratio=rho, lam=lam,
                              radius=radius, accepted=accepted)
        self.history.append(rec)
        if self.verbose:
            print(log_line(rec, self.rule.method))

    def iteration(self, k: int) -> str | None:
        """Try steps from the held estimate until one is kept; the stop reason, or None to go on."""
        while True:
            p = self.rule.propose(self.obj, self.H, self.g)
            self.solves += p.solves
            step = float(np.linalg.norm(p.dx))
            x_new = self.obj.retract(self.x, p.dx)
            e_new = self.obj.residuals(x_new)
            F_new = self.obj.cost(x_new, e_new)
            rho = gain_ratio(self.F, F_new, p.predicted)
            kept = self.rule.keeps_every_step or bool(np.isfinite(F_new) and F_new < self.F)
            self.record(k, self.F, step, F_new, rho, p.lam, p.radius, kept)
            undamped, by_lookahead = p.undamped, False
            if not kept and p.undamped and np.isfinite(F_new) and self.rule.lookahead_due():
                found = lookahead(self, k, x_new, e_new)
                self.rule.after_lookahead(found is not None)
                if found is not None:
                    (x_new, F_new, step, rho, e_new), kept, undamped, by_lookahead = found, True, False, True
            if kept:
                return self.keep(p, x_new, F_new, e_new, step, rho, undamped, by_lookahead)
            if not p.trial and self.stop.small_step(step):
                return "step"
            reason = self.rule.rejected(p, step)
            if reason:
                return reason

    def keep(self, p: Proposal, x_new: Array, F_new: float, e_new: Array, step: float, rho: float,
             undamped: bool, by_lookahead: bool) -> str | None:
        """Move to the kept point; the stop test comes before the assembly there (a last H is not needed)."""
        F, self.x, self.F, self.e = self.F, x_new, F_new, e_new
        if not np.isfinite(F_new):  # only Gauss-Newton keeps such a step
            self.g = np.full_like(self.g, np.nan)
            return "diverged"
        reason = self.stop.after_accepted(step, F, F_new, rho, undamped=undamped)
        if reason:
            self.g_fresh = False
            return reason
        self.H, self.g, _ = self.obj.assemble(x_new, e_new)
        self.rule.accepted(p, rho, step, by_lookahead)
        return None


def lookahead(run_: _Run, k: int, y: Array, e_y: Array) -> tuple[Array, float, float, float, Array] | None:
    """Continue Gauss-Newton from a rejected Gauss-Newton point ``y`` for up to ``rule.lookahead`` steps (a watchdog).

    A Gauss-Newton step that raises F is often the first of a few that end far below where they
    started (a rotation of a whole trajectory, linearized, overshoots its positions; the next step
    puts them back). The solver holds its iterate meanwhile and accepts the first point below the F
    it holds, so its accepted iterates still decrease monotonically; if none is found the excursion is
    dropped. Each step is one record of iteration ``k`` (accepted only for the point that is taken) and
    one linear solve.

    Returns
    -------
    (poses, F, step_norm, gain_ratio, residuals) of the accepted point, or None.
    """
    obj, F_ref = run_.obj, run_.F
    for _ in range(run_.rule.lookahead):
        H, g, F = obj.assemble(y, e_y)
        try:
            dx = obj.solve(H, g, "H")
        except ValueError:
            return None
        run_.solves += 1
        step = float(np.linalg.norm(dx))
        y = obj.retract(y, dx)
        e_y = obj.residuals(y)
        F_new = obj.cost(y, e_y)
        rho = gain_ratio(F, F_new, -float(g @ dx))  # F - L(dx) = -g^T dx, since H dx = -g
        found = bool(np.isfinite(F_new) and F_new < F_ref)
        run_.record(k, F, step, F_new, rho, 0.0, float("nan"), found)
        if found:
            return y, F_new, step, rho, e_y
        if not np.isfinite(F_new):
            return None
    return None


def run(problem: Problem, rule: StepRule, tol: Tolerances, linear_solver: str = "auto",
        verbose: bool = False) -> SolverResult:
    """Minimise the problem's F from its initial guess with ``rule``'s steps (see the module docstring).

    Parameters
    ----------
    problem : Problem
    rule : StepRule
        The method's step rule (fresh: it carries the run's damping or radius).
    tol : Tolerances
    linear_solver : str
        ``"auto"`` or a name from :data:`posegraph_lesson.optimize.linalg.SOLVERS`.
    verbose : bool
        Print the lesson's ``iter=00 chi2=... |dx|=...`` line per step tried.

    Returns
    -------
    SolverResult
    """
    t0 = time.perf_counter()
    r = _Run(problem, rule, tol, linear_solver, verbose)
    reason, iterations = "max_iterations", 0
    for k in range(tol.max_iterations):
        iterations = k + 1
        found = r.iteration(k)
        if found:
            reason = found
            break
    g = r.g if r.g_fresh else None
    grad = float(np.max(np.abs(g), initial=0.0)) if g is not None else r.obj.gradient_norm(r.x, r.e)
    return SolverResult(
        poses=r.x, cost=r.obj.edge_cost(r.x, r.F), initial_cost=r.F0, iterations=iterations, stop_reason=reason,
        history=r.history, method=rule.method, problem=problem, gradient_norm=grad, solves=r.solves,
        time=time.perf_counter() - t0, weights=r.obj.edge_weights(r.x),
    )
