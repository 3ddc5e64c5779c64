"""Gauss-Newton and Levenberg-Marquardt for SE(2) pose graphs (lesson sections 3 and 4).

Both minimise the lesson's ``F(x) = sum e^T Omega e`` from an initial guess, anchored at the
first pose (or the file's FIX poses) unless told otherwise, and stop on the lesson's criteria
(:mod:`posegraph_lesson.stopping`): a small step ``||dx|| < step_tol``, a small relative decrease
``|F_k - F_k+1| / F_k < cost_tol``, a rate rule, or the iteration cap. Each returns a
:class:`SolverResult` that carries its :class:`~posegraph_lesson.problem.Problem` and a
per-iteration history.

The objective is built once per run from the problem (:class:`Objective`): every solver assembles
H and g, evaluates F and applies a step through it, so a change of what is minimised (per-edge
weights) or of how a step moves the poses (an update on the manifold) is made there alone.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from . import linalg
from .gauge import gauge_fix
from .graph import PoseGraph
from .linearize import NormalEquations, apply_increment, cost
from .problem import Problem
from .stopping import StoppingTest, remaining_decrease

Array = NDArray[np.float64]

__all__ = [
    "IterationRecord",
    "Objective",
    "SolverResult",
    "damped_step",
    "damping_diagonal",
    "gauss_newton",
    "levenberg_marquardt",
    "remaining_decrease",
    "resolve_problem",
]


@dataclass
class IterationRecord:
    """One iteration: the cost where it started, the step it tried, and what became of it.

    Attributes
    ----------
    iteration : int
    cost : float
        F at the start of the iteration (the lesson's printed ``chi2``), priors included.
    step_norm : float
        ``||dx||`` of the step solved for.
    new_cost : float
        F after the step (whether or not it was kept).
    gain_ratio : float
        Actual over predicted decrease, ``(F - F_new) / (F - L(dx))``.
    lam : float
        LM damping used for this step (0 for Gauss-Newton); the trust radius for dogleg.
    accepted : bool
        Whether the step was kept (always True for Gauss-Newton).
    """

    iteration: int
    cost: float
    step_norm: float
    new_cost: float
    gain_ratio: float
    lam: float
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
        Number of iterations run (linear solves).
    stop_reason : str
        ``"step"`` (||dx|| < step_tol), ``"cost"`` (relative decrease < cost_tol), ``"rate"`` (the
        decrease still to come, estimated from two Gauss-Newton steps, < rate_tol), ``"max_iterations"``,
        ``"lambda"`` (LM damping grew past its cap without finding a better point; for dogleg, the
        trust radius shrank below its floor) or ``"diverged"`` (the cost became non-finite).
    history : list of IterationRecord
    method : str
        ``"gauss_newton"``, ``"levenberg_marquardt"`` or ``"dogleg"``.
    problem : Problem or None
        The problem solved: graph, initial guess, error model and gauge (what covariances and
        further runs reuse).
    gradient_norm : float
        ``max |g|`` at ``poses``, with ``g = J^T Omega e`` (half the gradient of F, priors included,
        anchored poses left out): near zero at a minimum (nan when the run diverged).
    time : float
        Wall time in seconds (for display; never asserted).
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
    time: float = 0.0

    @property
    def init(self) -> str:
        """Which initial guess was used (``"given"`` for poses passed in)."""
        return self.problem.init if self.problem is not None else "file"

    @property
    def converged(self) -> bool:
        """True when a tolerance (not the cap or a failure) ended the run."""
        return self.stop_reason in ("step", "cost", "rate")

    def costs(self) -> Array:
        """F at the start of each iteration followed by the final F, shape (iterations + 1,)."""
        return np.array([h.cost for h in self.history] + [self.cost_with_priors])

    @property
    def cost_with_priors(self) -> float:
        """F at ``poses`` with the prior terms (equals :attr:`cost` for an anchored problem)."""
        return self.history[-1].new_cost if self.history and self.history[-1].accepted else (
            self.history[-1].cost if self.history else self.initial_cost
        )

    def summary(self) -> str:
        return (
            f"{self.method}: F {self.initial_cost:.6f} -> {self.cost:.6f} in {self.iterations} "
            f"iterations (stopped: {self.stop_reason})"
        )


def resolve_problem(
    graph: PoseGraph | None,
    problem: Problem | None,
    **options,
) -> Problem:
    """The problem a solver works on: ``problem`` itself, or ``Problem.build(graph, **options)``.

    ``options`` are the solvers' keywords ``poses, init, error, gauge, anchor, prior_info, update``;
    with ``problem`` given they must keep their defaults (the problem already says them).
    """
    if problem is None:
        if graph is None:
            raise ValueError("give a pose graph (or problem=)")
        return Problem.build(graph, **options)
    if graph is not None and graph is not problem.graph:
        raise ValueError("problem= already holds a graph; pass one or the other")
    defaults = {"init": "file", "error": "lesson", "gauge": "anchor", "update": "additive"}  # others: None
    changed = [k for k, v in options.items() if (v != defaults[k] if k in defaults else v is not None)]
    if changed:
        raise ValueError(f"problem= already sets the objective; do not pass {', '.join(changed)} as well")
    return problem


def _log(verbose: bool, k: int, F: float, step: float, lam: float | None, name: str = "lambda") -> None:
    if verbose:
        extra = f" {name}={lam:.3e}" if lam is not None else ""
        print(f"iter={k:02d} chi2={F:.6f} |dx|={step:.3e}{extra}")


class Objective:
    """A problem's objective as the solvers use it: H, g and F at a point, a linear solve, a step.

    Built once per run: the gauge fix (anchored rows, priors) from the problem, the sparsity
    pattern of H (:class:`~posegraph_lesson.linearize.NormalEquations`) and the linear solver.
    :meth:`assemble` and :meth:`cost` are where what is minimised is evaluated (per-edge weights
    enter there), :meth:`retract` is where a step moves the poses.

    Parameters
    ----------
    problem : Problem
    linear_solver : str
        ``"auto"`` or a name from :data:`posegraph_lesson.linalg.SOLVERS`.
    require_gauge : bool
        Raise when the problem leaves H singular (no anchor or prior on some piece).
    """

    def __init__(self, problem: Problem, linear_solver: str = "auto", require_gauge: bool = True) -> None:
        self.problem = problem
        self.fixed, priors = gauge_fix(problem.graph, problem.initial, problem.gauge, problem.anchors,
                                       problem.prior_info, require=require_gauge)
        self.has_priors = bool(priors)
        self.equations = NormalEquations(problem.graph, self.fixed, priors, problem.error, problem.update)
        self.solver = linalg.make_solver(linear_solver)
        #: True when H is kept as its upper triangle (what the Cholesky solvers read).
        self.upper = bool(getattr(self.solver, "prefers_upper", False))
        self._diagonal = self.equations.upper_diagonal_slots if self.upper else self.equations.diagonal_slots

    def assemble(self, x: Array) -> tuple[sp.csc_matrix, Array, float]:
        """H (full or upper triangle, see :attr:`upper`), g (n,) and F (priors included) at x (N, 3)."""
        ne = self.equations
        return ne.assemble_upper(x) if self.upper else ne.assemble(x)

    def cost(self, x: Array) -> float:
        """F at x (N, 3), priors included, without assembling H."""
        return self.equations.cost(x)

    def edge_cost(self, x: Array, F: float | None = None) -> float:
        """F of the edges alone at x (what SolverResult reports); ``F`` (priors included) is it when there are none."""
        if F is None or self.has_priors:
            return cost(self.problem.graph, x, error=self.problem.error)
        return F

    def retract(self, x: Array, dx: Array) -> Array:
        """The poses (N, 3) after the step dx (n,) on the free poses."""
        return apply_increment(x, dx, self.fixed, self.problem.update)

    def diagonal(self, H: sp.csc_matrix) -> Array:
        """The diagonal of H (n,), read from :meth:`assemble`'s output."""
        return H.data[self._diagonal]

    def plus_diagonal(self, H: sp.csc_matrix, d: Array) -> sp.csc_matrix:
        """``H + diag(d)`` with H's pattern (only the diagonal entries change, so the ordering is reused)."""
        data = H.data.copy()
        data[self._diagonal] += d
        return type(H)((data, H.indices, H.indptr), shape=H.shape)

    def solve(self, A: sp.csc_matrix, g: Array, what: str = "H") -> Array:
        """The step ``dx = -A^{-1} g`` (n,), or a ValueError saying why A could not be solved."""
        try:
            self.solver.factor(A, upper=self.upper)
            dx = -self.solver.solve(g)
        except linalg.SingularSystemError as exc:
            raise ValueError(
                f"{what} is singular ({exc}); check the gauge fix and that every pose has an edge"
            ) from None
        if not np.all(np.isfinite(dx)):
            raise ValueError(f"{what} could not be solved: the step contains NaN or inf (singular or ill-posed system)")
        return dx

    def gradient_norm(self, x: Array) -> float:
        """``max |g|`` at x (one assembly; nan when F is not finite there)."""
        _, g, F = self.assemble(x)
        return float(np.max(np.abs(g), initial=0.0)) if np.isfinite(F) else float("nan")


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
        ``"auto"`` or a name from :data:`posegraph_lesson.linalg.SOLVERS`.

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


def gauss_newton(
    graph: PoseGraph | None = None,
    *,
    poses: ArrayLike | None = None,
    init: str = "file",
    gauge: str = "anchor",
    anchor: int | Sequence[int] | None = None,
    prior_info: ArrayLike | None = None,
    error: str = "lesson",
    update: str = "additive",
    max_iterations: int = 50,
    step_tol: float = 1e-8,
    cost_tol: float = 1e-12,
    rate_tol: float = 1e-10,
    linear_solver: str = "auto",
    verbose: bool = False,
    problem: Problem | None = None,
) -> SolverResult:
    """Gauss-Newton: solve ``H dx = -g`` and take the full step, until a stopping criterion holds.

    Parameters
    ----------
    graph : PoseGraph
    poses : array_like, shape (N, 3), optional
        Initial guess; overrides ``init``.
    init : str
        Which initial guess to build (a name of :data:`posegraph_lesson.initial.INITS`;
        ``"file"``: the poses as read).
    gauge : {"anchor", "prior"}
        How the global frame is fixed (see :func:`posegraph_lesson.gauge.gauge_fix`).
    anchor : int or sequence of int, optional
        Anchored (or prior) pose rows; default the file's FIX poses, else pose 0.
    prior_info : array_like (3, 3), optional
        Information of the prior when ``gauge="prior"`` (default identity).
    error : {"lesson", "logmap"}
        Residual definition.
    update : {"additive", "manifold"}
        How a step moves the poses: the lesson's ``x + dx``, or ``x ⊞ dx = x ∘ Exp(dx)`` with ``dx`` in each
        pose's own frame (the Jacobians are then taken with respect to that local perturbation).
    max_iterations : int
    step_tol : float
        Stop when ``||dx|| < step_tol``.
    cost_tol : float
        Stop when ``|F_k - F_{k+1}| / F_k < cost_tol``.
    rate_tol : float
        Stop when two consecutive Gauss-Newton steps, each decreasing F as the quadratic model
        predicted (gain ratio in [0.5, 1.5]), show a rate at which the decrease still to come,
        :func:`~posegraph_lesson.stopping.remaining_decrease`, is below ``rate_tol`` (relative to
        F). This saves the one or two iterations that ``cost_tol`` needs to confirm a converged
        run. ``0`` turns it off.
    linear_solver : str
        ``"auto"`` or a name from :data:`posegraph_lesson.linalg.SOLVERS`.
    verbose : bool
        Print the lesson's ``iter=00 chi2=... |dx|=...`` line per iteration.
    problem : Problem, optional
        The problem itself, instead of ``graph`` and the options that define it
        (``poses, init, gauge, anchor, prior_info, error, update``).

    Returns
    -------
    SolverResult
    """
    t0 = time.perf_counter()
    problem = resolve_problem(graph, problem, poses=poses, init=init, error=error, gauge=gauge, anchor=anchor,
                              prior_info=prior_info, update=update)
    obj = Objective(problem, linear_solver, require_gauge=True)
    stop = StoppingTest(step_tol, cost_tol, rate_tol)
    x = problem.initial.copy()
    H, g, F = obj.assemble(x)
    F0 = obj.edge_cost(x)
    history: list[IterationRecord] = []
    reason = "max_iterations"
    for k in range(max_iterations):
        dx = obj.solve(H, g, "H")
        step = float(np.linalg.norm(dx))
        _log(verbose, k, F, step, None)
        x = obj.retract(x, dx)
        H_new, g_new, F_new = obj.assemble(x)
        # Model decrease F - L(dx) = -(2 g^T dx + dx^T H dx) = -g^T dx, since H dx = -g.
        predicted = -float(g @ dx)
        rho = (F - F_new) / predicted if predicted > 0 else np.nan
        history.append(IterationRecord(iteration=k, cost=F, step_norm=step, new_cost=F_new, gain_ratio=float(rho),
                                       lam=0.0, accepted=True))
        if not np.isfinite(F_new):
            reason = "diverged"
            break
        F_old, (H, g, F) = F, (H_new, g_new, F_new)
        reason = stop.after_accepted(step, F_old, F_new, float(rho), undamped=True) or reason
        if reason != "max_iterations":
            break
    return SolverResult(
        poses=x, cost=obj.edge_cost(x, F_new if history else F), initial_cost=F0, iterations=len(history),
        stop_reason=reason, history=history, method="gauss_newton", problem=problem,
        gradient_norm=float(np.max(np.abs(g), initial=0.0)) if reason != "diverged" else float("nan"),
        time=time.perf_counter() - t0,
    )


def levenberg_marquardt(
    graph: PoseGraph | None = None,
    *,
    poses: ArrayLike | None = None,
    init: str = "file",
    gauge: str = "anchor",
    anchor: int | Sequence[int] | None = None,
    prior_info: ArrayLike | None = None,
    error: str = "lesson",
    update: str = "additive",
    damping: str = "diagonal",
    lambda_init: float = 1e-5,
    lambda_max: float = 1e16,
    max_iterations: int = 1000,
    step_tol: float = 1e-8,
    cost_tol: float = 1e-12,
    rate_tol: float = 1e-10,
    linear_solver: str = "auto",
    verbose: bool = False,
    try_gauss_newton: bool = True,
    problem: Problem | None = None,
) -> SolverResult:
    """Levenberg-Marquardt: solve ``(H + lambda D) dx = -g``, keep the step only if F decreases.

    The damping follows the gain ratio ``rho = (F - F_new) / (F - L(dx))`` of the actual to the
    predicted decrease, with ``L(dx) = F + 2 g^T dx + dx^T H dx`` (Nielsen's rule): on success
    ``lambda *= max(1/3, 1 - (2 rho - 1)^3)``; on failure ``lambda *= nu`` and ``nu`` doubles.

    With ``try_gauss_newton`` (the default), the first solve after each accepted step tries the
    undamped Gauss-Newton step (``lambda = 0``, recorded with ``lam=0``) and keeps it if it lowers F;
    otherwise the damped system is solved at the same point. Every kept step still lowers F, so this
    is still a monotone (descent) LM, but near the optimum it takes Gauss-Newton's quadratically
    convergent steps instead of waiting for lambda to shrink. ``try_gauss_newton=False`` is classic
    LM. The GN trial is skipped with ``gauge="none"`` (H is singular then).

    Parameters
    ----------
    damping : {"diagonal", "identity"}
        ``D = diag(H)`` (Marquardt's scale-invariant form, the default) or ``D = I`` (the lesson's
        ``H + lambda I``), which suits maps whose information matrices span many orders of
        magnitude less well.
    lambda_init : float
        Starting damping (GTSAM's default, 1e-5); the first solve always uses it.
    lambda_max : float
        Give up (stop reason ``"lambda"``) when lambda exceeds this.
    gauge : {"anchor", "prior", "none"}
        ``"none"`` is allowed here: the damping makes the system solvable, but the gauge drifts.
    max_iterations : int
        Cap on the number of linear solves (history records), GN trials included.
    try_gauss_newton : bool
        Try the undamped step first after each accepted step (see above).
    rate_tol : float
        As for :func:`gauss_newton`, from consecutive accepted Gauss-Newton trials only: damped
        steps say nothing about how far the minimum is.

    Other parameters are as for :func:`gauss_newton`.

    Returns
    -------
    SolverResult
        Its history has one record per linear solve, rejected steps (and GN trials) included.
    """
    t0 = time.perf_counter()
    problem = resolve_problem(graph, problem, poses=poses, init=init, error=error, gauge=gauge, anchor=anchor,
                              prior_info=prior_info, update=update)
    damping_diagonal(np.zeros(0), damping)  # reject an unknown damping before any work
    obj = Objective(problem, linear_solver, require_gauge=problem.gauge != "none")
    stop = StoppingTest(step_tol, cost_tol, rate_tol)
    x = problem.initial.copy()
    H, g, F = obj.assemble(x)
    F_x, F0 = F, obj.edge_cost(x)  # F at x, priors included; the edges' F at the start
    lam, nu = float(lambda_init), 2.0
    history: list[IterationRecord] = []
    reason = "max_iterations"
    gn_trial = False  # the first solve is damped; after accepted steps GN is tried first
    allow_gn = try_gauss_newton and problem.gauge != "none"
    gn_wait, gn_backoff = 0, 0  # accepted damped steps to wait before the next GN trial, and its growth
    fresh = True  # g is the gradient at x (no stop between the last accepted step and its assembly)
    for k in range(max_iterations):
        if gn_trial:
            lam_k, d, A = 0.0, None, H
        else:
            d = damping_diagonal(obj.diagonal(H), damping)
            lam_k, A = lam, obj.plus_diagonal(H, lam * d)
        try:
            dx = obj.solve(A, g, "H + lambda D")
        except ValueError:
            if not gn_trial:
                raise
            allow_gn = gn_trial = False  # H itself is singular here: damp from now on
            continue
        step = float(np.linalg.norm(dx))
        _log(verbose, k, F, step, lam_k)
        x_new = obj.retract(x, dx)
        F_new = obj.cost(x_new)
        # F - L(dx) = -(2 g^T dx + dx^T H dx) = -g^T dx + lambda dx^T D dx, since (H + lambda D) dx = -g.
        predicted = -float(g @ dx) + (lam_k * float(dx @ (d * dx)) if lam_k else 0.0)
        rho = (F - F_new) / predicted if predicted > 0 else -np.inf
        accepted = bool(np.isfinite(F_new) and F_new < F)
        history.append(IterationRecord(iteration=k, cost=F, step_norm=step, new_cost=F_new, gain_ratio=float(rho),
                                       lam=lam_k, accepted=accepted))
        if accepted:
            F_old, x, F_x = F, x_new, F_new
            # The stopping test comes before the assembly at the new point: a last H is not needed.
            found = stop.after_accepted(step, F_old, F_new, float(rho), undamped=gn_trial)
            if found:
                reason, fresh = found, False
                break
            H, g, F = obj.assemble(x)
            if gn_trial:
                gn_backoff = 0  # GN works here: try it again after the next step too
            else:
                r = min(max(rho, 0.0), 1.0)  # a kept step whose model predicted no decrease: r = 0
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * r - 1.0) ** 3)
                nu = 2.0
                gn_wait -= 1
            gn_trial = allow_gn and gn_wait <= 0
        elif gn_trial:
            # The GN step failed: solve the damped system at the same point, and wait longer
            # (1, 2, 4, ... accepted steps) before the next trial, so failing trials cost few solves.
            gn_trial = False
            gn_backoff = max(1, 2 * gn_backoff)
            gn_wait = gn_backoff
        else:
            if stop.small_step(step):
                reason = "step"
                break
            lam *= nu
            nu *= 2.0
            if lam > lambda_max:
                reason = "lambda"
                break
    grad = float(np.max(np.abs(g), initial=0.0)) if fresh else obj.gradient_norm(x)
    return SolverResult(
        poses=x, cost=obj.edge_cost(x, F_x), initial_cost=F0, iterations=len(history), stop_reason=reason,
        history=history, method="levenberg_marquardt", problem=problem, gradient_norm=grad,
        time=time.perf_counter() - t0,
    )
