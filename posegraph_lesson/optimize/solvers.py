"""Gauss-Newton and Levenberg-Marquardt for SE(2) pose graphs (lesson sections 3 and 4).

Both minimise the lesson's ``F(x) = sum e^T Omega e`` from an initial guess, anchored at the
first pose (or the file's FIX poses) unless told otherwise, and stop on the lesson's criteria
(:mod:`posegraph_lesson.optimize.stopping`): a small step ``||dx|| < step_tol``, a small relative decrease
``|F_k - F_k+1| / F_k < cost_tol``, a rate rule, or the iteration cap. Each returns a
:class:`~posegraph_lesson.optimize.result.SolverResult` that carries its
:class:`~posegraph_lesson.optimize.problem.Problem` and a log of every step tried.

Both run the one iteration loop of :mod:`posegraph_lesson.optimize.engine`; what is here is each
method's step rule. Powell's dogleg is in :mod:`posegraph_lesson.optimize.trust_region`.

The problem options, taken by every solver as keywords (or all at once as ``problem=``), are those of
:meth:`Problem.build <posegraph_lesson.optimize.problem.Problem.build>`: ``poses`` (the initial guess,
(N, 3)) or ``init`` (the name of one, default ``"file"``), ``error`` (``"lesson"`` or ``"logmap"``),
``gauge`` (``"anchor"`` or ``"prior"``), ``anchor``, ``prior_info``, ``update`` (``"additive"`` or
``"manifold"``), and a robust ``kernel`` with ``kernel_scale`` and ``robust_edges``
(:mod:`posegraph_lesson.optimize.robust`: iteratively reweighted least squares; every cost reported is
then the robust cost and ``result.weights`` holds each edge's final weight).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ..core.graph import PoseGraph
from . import linalg
from .engine import GaussNewtonTrials, Proposal, Tolerances, run
from .objective import Objective, resolve_problem
from .problem import Problem
from .result import IterationRecord, SolverResult, history_lines, log_line
from .stopping import remaining_decrease

Array = NDArray[np.float64]

__all__ = [
    "GaussNewtonStep",
    "IterationRecord",
    "LevenbergMarquardtStep",
    "SolverResult",
    "damped_step",
    "damping_diagonal",
    "gauss_newton",
    "history_lines",
    "levenberg_marquardt",
    "log_line",
    "remaining_decrease",
]


def damping_diagonal(diag_H: ArrayLike, damping: str) -> Array:
    """The diagonal of D in LM's ``(H + lambda D) dx = -g``, shape (n,).

    ``"identity"``: ``D = I`` (the lesson's ``H + lambda I``). ``"diagonal"``: ``D = diag(H)``
    (Marquardt's scale-invariant form; floored at 1e-12 so D stays positive definite).
    """
    d = np.asarray(diag_H, dtype=float)
    if damping == "identity":
        return np.ones_like(d)
    if damping == "diagonal":
        return np.maximum(d, 1e-12)
    raise ValueError(f"unknown damping {damping!r}; use 'identity' or 'diagonal'")


def damped_step(
    H: sp.spmatrix, g: ArrayLike, lam: float, damping: str = "identity", linear_solver: str = "auto"
) -> Array:
    """The LM step: solve ``(H + lam D) dx = -g`` with ``D = I`` (the lesson's) or ``D = diag(H)``.

    Parameters
    ----------
    H : sparse matrix, shape (n, n)
        Gauss-Newton Hessian approximation (anchored: positive definite), both triangles.
    g : array_like, shape (n,)
        Gradient vector ``sum J^T Omega e``.
    lam : float
        Damping ``lambda >= 0`` (0 gives the Gauss-Newton step).
    damping : {"identity", "diagonal"}
    linear_solver : str
        ``"auto"`` or a name from :data:`posegraph_lesson.optimize.linalg.SOLVERS`.

    Returns
    -------
    dx : ndarray, shape (n,)
    """
    if not lam >= 0.0:
        raise ValueError(f"lambda must be >= 0, got {lam}")
    D = sp.diags(damping_diagonal(H.diagonal(), damping), format="csc")
    solver = linalg.make_solver(linear_solver)
    solver.factor(sp.csc_matrix(H + lam * D))
    return -solver.solve(np.asarray(g, dtype=float))


@dataclass
class GaussNewtonStep:
    """Gauss-Newton's step rule: solve ``H dx = -g`` and keep the full step."""

    method: str = "gauss_newton"
    keeps_every_step: bool = True
    lookahead: int = 0

    def needs_gauge(self, problem: Problem) -> bool:
        return True

    def propose(self, obj: Objective, H: sp.csc_matrix, g: Array) -> Proposal:
        dx = obj.solve(H, g, "H")
        # F - L(dx) = -(2 g^T dx + dx^T H dx) = -g^T dx, since H dx = -g.
        return Proposal(dx, -float(g @ dx), undamped=True, lam=0.0)

    def lookahead_due(self) -> bool:
        return False

    def after_lookahead(self, found: bool) -> None:
        pass

    def accepted(self, p: Proposal, rho: float, step: float, by_lookahead: bool) -> None:
        pass

    def rejected(self, p: Proposal, step: float) -> str | None:
        raise AssertionError("Gauss-Newton keeps every step")


def gauss_newton(
    graph: PoseGraph | None = None,
    *,
    max_iterations: int = 50,
    step_tol: float = 1e-8,
    cost_tol: float = 1e-12,
    rate_tol: float = 1e-10,
    linear_solver: str = "auto",
    verbose: bool = False,
    problem: Problem | None = None,
    **problem_options,
) -> SolverResult:
    """Gauss-Newton: solve ``H dx = -g`` and take the full step, until a stopping criterion holds.

    Parameters
    ----------
    graph : PoseGraph
    max_iterations : int
        Cap on the iterations (one linear solve each).
    step_tol : float
        Stop when ``||dx|| < step_tol``.
    cost_tol : float
        Stop when ``|F_k - F_{k+1}| / F_k < cost_tol``.
    rate_tol : float
        Stop when two consecutive Gauss-Newton steps, each decreasing F as the quadratic model
        predicted (gain ratio in [0.5, 1.5]), show a rate at which the decrease still to come,
        :func:`~posegraph_lesson.optimize.stopping.remaining_decrease`, is below ``rate_tol`` (relative to
        F). This saves the one or two iterations that ``cost_tol`` needs to confirm a converged
        run. ``0`` turns it off.
    linear_solver : str
        ``"auto"`` or a name from :data:`posegraph_lesson.optimize.linalg.SOLVERS`.
    verbose : bool
        Print the lesson's ``iter=00 chi2=... |dx|=...`` line per step.
    problem : Problem, optional
        The problem itself, instead of ``graph`` and the problem options.
    **problem_options
        The problem options (see the module docstring: ``poses, init, error, gauge, anchor, prior_info,
        update, kernel, kernel_scale, robust_edges``).

    Returns
    -------
    SolverResult
    """
    problem = resolve_problem(graph, problem, **problem_options)
    return run(problem, GaussNewtonStep(), Tolerances(max_iterations, step_tol, cost_tol, rate_tol),
               linear_solver, verbose)


@dataclass
class LevenbergMarquardtStep:
    """LM's step rule: the damped step ``(H + lambda D) dx = -g``, with Nielsen's damping schedule.

    On a kept step ``lambda *= max(1/3, 1 - (2 rho - 1)^3)``; on a rejected one ``lambda *= nu`` and
    ``nu`` doubles. The undamped Gauss-Newton step is tried first when :attr:`trials` says so.
    """

    damping: str = "diagonal"
    lam: float = 1e-5
    lambda_max: float = 1e16
    lookahead: int = 2
    trials: GaussNewtonTrials = field(default_factory=GaussNewtonTrials)
    nu: float = 2.0
    method: str = "levenberg_marquardt"
    keeps_every_step: bool = False

    def __post_init__(self) -> None:
        damping_diagonal(np.zeros(0), self.damping)  # reject an unknown damping before any work
        self.lam = float(self.lam)

    def needs_gauge(self, problem: Problem) -> bool:
        if problem.gauge == "none":  # the damping makes the system solvable; H itself is singular
            self.trials.enabled = False
            return False
        return True

    def propose(self, obj: Objective, H: sp.csc_matrix, g: Array) -> Proposal:
        if self.trials.due():
            try:
                dx = obj.solve(H, g, "H")
                return Proposal(dx, -float(g @ dx), undamped=True, lam=0.0, trial=True)
            except ValueError:
                self.trials.enabled = False  # H itself is singular here: damp from now on
        d = damping_diagonal(obj.diagonal(H), self.damping)
        dx = obj.solve(obj.plus_diagonal(H, self.lam * d), g, "H + lambda D")
        # F - L(dx) = -(2 g^T dx + dx^T H dx) = -g^T dx + lambda dx^T D dx, since (H + lambda D) dx = -g.
        return Proposal(dx, -float(g @ dx) + self.lam * float(dx @ (d * dx)), undamped=False, lam=self.lam)

    def lookahead_due(self) -> bool:
        return self.lookahead > 0  # the trial was due, or there would have been none

    def after_lookahead(self, found: bool) -> None:
        pass  # the trial's own outcome decides: accepted() or rejected()

    def accepted(self, p: Proposal, rho: float, step: float, by_lookahead: bool) -> None:
        if p.trial:
            self.trials.succeeded()
            return
        r = min(max(rho, 0.0), 1.0)  # a kept step whose model predicted no decrease: r = 0
        self.lam *= max(1.0 / 3.0, 1.0 - (2.0 * r - 1.0) ** 3)
        self.nu = 2.0
        self.trials.own_step_accepted()

    def rejected(self, p: Proposal, step: float) -> str | None:
        if p.trial:
            self.trials.failed()  # solve the damped system at the same point next
            return None
        self.lam *= self.nu
        self.nu *= 2.0
        return "lambda" if self.lam > self.lambda_max else None


def levenberg_marquardt(
    graph: PoseGraph | None = None,
    *,
    damping: str = "diagonal",
    lambda_init: float = 1e-5,
    lambda_max: float = 1e16,
    try_gauss_newton: bool = True,
    lookahead: int = 2,
    max_iterations: int = 1000,
    step_tol: float = 1e-8,
    cost_tol: float = 1e-12,
    rate_tol: float = 1e-10,
    linear_solver: str = "auto",
    verbose: bool = False,
    problem: Problem | None = None,
    **problem_options,
) -> SolverResult:
    """Levenberg-Marquardt: solve ``(H + lambda D) dx = -g``, keep the step only if F decreases.

    The damping follows the gain ratio ``rho = (F - F_new) / (F - L(dx))`` of the actual to the
    predicted decrease, with ``L(dx) = F + 2 g^T dx + dx^T H dx`` (Nielsen's rule): on success
    ``lambda *= max(1/3, 1 - (2 rho - 1)^3)``; on failure ``lambda *= nu`` and ``nu`` doubles. An
    iteration tries dampings at one point until a step is kept (or lambda passes ``lambda_max``), as
    GTSAM's LM counts them.

    With ``try_gauss_newton`` (the default), the first try of an iteration after an accepted Gauss-Newton
    step (and of the first iteration) is the undamped Gauss-Newton step (``lambda = 0``, recorded with
    ``lam=0``), kept if it lowers F; if it raises F, up to ``lookahead`` further Gauss-Newton steps are
    taken from there and the first point below the current F is kept
    (:func:`posegraph_lesson.optimize.engine.lookahead`); otherwise the damped system is solved at the
    same point, and the next trial waits (:class:`~posegraph_lesson.optimize.engine.GaussNewtonTrials`).
    Every kept point has a lower F than the one before, so this is still a monotone (descent) method,
    and where Gauss-Newton converges it takes Gauss-Newton's steps. ``try_gauss_newton=False`` is
    classic LM; ``lookahead=0`` keeps the trials but only those that lower F at once. The trials are
    skipped with ``gauge="none"`` (H is singular then).

    Parameters
    ----------
    damping : {"diagonal", "identity"}
        ``D = diag(H)`` (Marquardt's scale-invariant form, the default) or ``D = I`` (the lesson's
        ``H + lambda I``), which suits maps whose information matrices span many orders of
        magnitude less well.
    lambda_init : float
        Damping of the first damped solve (GTSAM's default, 1e-5).
    lambda_max : float
        Give up (stop reason ``"lambda"``) when lambda exceeds this.
    try_gauss_newton : bool
        Try the undamped step first (see above).
    lookahead : int
        Gauss-Newton steps to try beyond a trial that raised F (0: none).
    max_iterations : int
        Cap on the iterations; ``result.solves`` counts the linear solves (every try is one).
    rate_tol : float
        As for :func:`gauss_newton`, from consecutive accepted Gauss-Newton trials only: damped
        steps say nothing about how far the minimum is.
    **problem_options
        As for :func:`gauss_newton`; ``gauge="none"`` is allowed here (the damping makes the system
        solvable, but the gauge drifts).

    The other parameters are as for :func:`gauss_newton`.

    Returns
    -------
    SolverResult
        Its history has one record per linear solve, rejected steps (and Gauss-Newton trials) included.
    """
    problem = resolve_problem(graph, problem, **problem_options)
    rule = LevenbergMarquardtStep(damping, lambda_init, lambda_max, lookahead, GaussNewtonTrials(try_gauss_newton))
    return run(problem, rule, Tolerances(max_iterations, step_tol, cost_tol, rate_tol), linear_solver, verbose)
