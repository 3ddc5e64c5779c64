"""Gauss-Newton and Levenberg-Marquardt for SE(2) pose graphs (lesson sections 3 and 4).

Both minimise the lesson's ``F(x) = sum e^T Omega e`` from an initial guess, anchored at the
first pose (or the file's FIX poses) unless told otherwise, and stop on the lesson's criteria
(:mod:`posegraph_lesson.optimize.stopping`): a small step ``||dx|| < step_tol``, a small relative decrease
``|F_k - F_k+1| / F_k < cost_tol``, a rate rule, or the iteration cap. Each returns a
:class:`SolverResult` that carries its :class:`~posegraph_lesson.optimize.problem.Problem` and a
per-iteration history.

The objective is built once per run from the problem (:class:`~posegraph_lesson.optimize.objective.Objective`):
every solver assembles H and g, evaluates F and applies a step through it. Powell's dogleg is in
:mod:`posegraph_lesson.optimize.trust_region`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ..core.graph import PoseGraph
from . import linalg
from .objective import Objective, resolve_problem
from .problem import Problem
from .stopping import StoppingTest, remaining_decrease

Array = NDArray[np.float64]

__all__ = [
    "GaussNewtonTrials",
    "IterationRecord",
    "Objective",
    "SolverResult",
    "damped_step",
    "damping_diagonal",
    "gauss_newton",
    "gauss_newton_lookahead",
    "history_lines",
    "log_line",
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
        F at the point the step was taken from (the lesson's printed ``chi2``), priors included: the
        solver's current estimate, or a Gauss-Newton lookahead point (see :func:`gauss_newton_lookahead`).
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
        Number of iterations run (records in ``history``).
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
    solves : int
        Number of linear solves (factorizations of H): ``iterations`` for Gauss-Newton and LM;
        dogleg tries a smaller step after a rejected one without a new factorization.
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
    def init(self) -> str:
        """Which initial guess was used (``"given"`` for poses passed in)."""
        return self.problem.init if self.problem is not None else "file"

    @property
    def converged(self) -> bool:
        """True when a tolerance (not the cap or a failure) ended the run."""
        return self.stop_reason in ("step", "cost", "rate")

    def costs(self) -> Array:
        """F of the estimate held at the start of each iteration, then the final F, shape (iterations + 1,).

        For Gauss-Newton every step is kept, so this is each record's ``cost``; for the descent
        methods it is the F of the last accepted point (non-increasing), priors included.
        """
        return np.array(self._held_costs())

    def _held_costs(self) -> list[float]:
        held = self.history[0].cost if self.history else self.initial_cost
        out = []
        for h in self.history:
            out.append(held)
            if h.accepted:
                held = h.new_cost
        return out + [held]

    @property
    def cost_with_priors(self) -> float:
        """F at ``poses`` with the prior terms (equals :attr:`cost` for an anchored problem)."""
        return self._held_costs()[-1]

    def summary(self) -> str:
        """One line: method, F at the start and the end (6 significant digits), iterations, stop reason.

        The count is exact up to 20 iterations (or at the cap); a longer run says "more than 20",
        since its exact length moves with rounding.
        """
        its = (str(self.iterations) if self.iterations <= 20 or self.stop_reason == "max_iterations"
               else "more than 20")
        return (f"{self.method}: F {self.initial_cost:.6g} -> {self.cost:.6g} in {its} iterations "
                f"(stopped: {self.stop_reason})")


def log_line(k: int, F: float, step: float, lam: float | None, name: str = "lambda") -> str:
    """The lesson's per-iteration line ``iter=00 chi2=... |dx|=...`` (with the damping or radius if given)."""
    extra = f" {name}={lam:.3e}" if lam is not None else ""
    return f"iter={k:02d} chi2={F:.6f} |dx|={step:.3e}{extra}"


def history_lines(result: SolverResult) -> list[str]:
    """The lines a ``verbose=True`` run printed, rebuilt from ``result.history``."""
    name, lam = ("radius", True) if result.method == "dogleg" else ("lambda", result.method != "gauss_newton")
    return [log_line(h.iteration, h.cost, h.step_norm, h.lam if lam else None, name) for h in result.history]


def _log(verbose: bool, k: int, F: float, step: float, lam: float | None, name: str = "lambda") -> None:
    if verbose:
        print(log_line(k, F, step, lam, name))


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
    kernel: str | None = None,
    kernel_scale: float | None = None,
    robust_edges: str | ArrayLike = "loop_closures",
) -> SolverResult:
    """Gauss-Newton: solve ``H dx = -g`` and take the full step, until a stopping criterion holds.

    Parameters
    ----------
    graph : PoseGraph
    poses : array_like, shape (N, 3), optional
        Initial guess; overrides ``init``.
    init : str
        Which initial guess to build (a name of :data:`posegraph_lesson.optimize.initial.INITS`;
        ``"file"``: the poses as read).
    gauge : {"anchor", "prior"}
        How the global frame is fixed (see :func:`posegraph_lesson.optimize.gauge.gauge_fix`).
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
        :func:`~posegraph_lesson.optimize.stopping.remaining_decrease`, is below ``rate_tol`` (relative to
        F). This saves the one or two iterations that ``cost_tol`` needs to confirm a converged
        run. ``0`` turns it off.
    linear_solver : str
        ``"auto"`` or a name from :data:`posegraph_lesson.optimize.linalg.SOLVERS`.
    verbose : bool
        Print the lesson's ``iter=00 chi2=... |dx|=...`` line per iteration.
    problem : Problem, optional
        The problem itself, instead of ``graph`` and the options that define it
        (``poses, init, gauge, anchor, prior_info, error, update``).
    kernel : {"huber", "cauchy", "geman_mcclure", "dcs"}, optional
        A robust kernel (:mod:`posegraph_lesson.optimize.robust`), applied by iteratively reweighted least
        squares: each assembly scales edge k's information by ``rho'(s_k)`` at the current poses.
        With a kernel every cost reported (history, ``cost``, ``initial_cost``) is the robust cost
        ``sum rho(s_k)``, and ``result.weights`` holds each edge's final weight.
    kernel_scale : float, optional
        The kernel's scale (:data:`posegraph_lesson.optimize.robust.DEFAULT_SCALES` by default).
    robust_edges : {"loop_closures", "all"} or bool array (M,)
        Edges that get the kernel; by default the loop closures (``|i - j| != 1``), odometry stays quadratic.

    Returns
    -------
    SolverResult
    """
    t0 = time.perf_counter()
    problem = resolve_problem(graph, problem, poses=poses, init=init, error=error, gauge=gauge, anchor=anchor,
                              prior_info=prior_info, update=update, kernel=kernel, kernel_scale=kernel_scale,
                              robust_edges=robust_edges)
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
    if reason == "diverged":
        g = np.full_like(g, np.nan)
    return _result(obj, x, F_new if history else F, F0, reason, history, "gauss_newton", None, g, t0)


@dataclass
class GaussNewtonTrials:
    """When a damped or trust-region solver tries the undamped Gauss-Newton step.

    A trial is due after every accepted step (and at the start); after a failed trial the solver
    waits 1, 2, 4, ... accepted steps of its own before the next one, so that where Gauss-Newton
    fails the trials cost few solves, and where it works every step is one.
    """

    enabled: bool = True
    wait: int = 0
    backoff: int = 0

    def due(self) -> bool:
        """True when the next step should be the Gauss-Newton step."""
        return self.enabled and self.wait <= 0

    def succeeded(self) -> None:
        self.wait = self.backoff = 0

    def failed(self) -> None:
        self.backoff = max(1, 2 * self.backoff)
        self.wait = self.backoff

    def own_step_accepted(self) -> None:
        self.wait -= 1


def gauss_newton_lookahead(
    obj: Objective, y: Array, F_ref: float, depth: int, history: list[IterationRecord], max_solves: int,
    verbose: bool = False, residuals: Array | None = None,
) -> tuple[Array, float, float, float, Array] | None:
    """Continue Gauss-Newton from a rejected trial point ``y`` for up to ``depth`` steps (a watchdog).

    A Gauss-Newton step that raises F is often the first of a few that end far below where they
    started (a rotation of a whole trajectory, linearized, overshoots its positions; the next step
    puts them back). The solver holds its iterate meanwhile and accepts the first point below
    ``F_ref`` (the F it holds), so its accepted iterates still decrease monotonically; if none is
    found the excursion is dropped. Each step is one record in ``history`` (accepted only for the
    point that is taken).

    Returns
    -------
    (poses, F, step_norm, gain_ratio, residuals) of the accepted point, or None.
    """
    e_y = residuals  # of y, when the caller has them
    for _ in range(depth):
        if len(history) >= max_solves:
            return None
        H, g, F = obj.assemble(y, e_y)
        try:
            dx = obj.solve(H, g, "H")
        except ValueError:
            return None
        step = float(np.linalg.norm(dx))
        _log(verbose, len(history), F, step, 0.0)
        y = obj.retract(y, dx)
        e_y = obj.residuals(y)
        F_new = obj.cost(y, e_y)
        predicted = -float(g @ dx)
        rho = (F - F_new) / predicted if predicted > 0 else -np.inf
        found = bool(np.isfinite(F_new) and F_new < F_ref)
        history.append(IterationRecord(iteration=len(history), cost=F, step_norm=step, new_cost=F_new,
                                       gain_ratio=float(rho), lam=0.0, accepted=found))
        if found:
            return y, F_new, step, float(rho), e_y
        if not np.isfinite(F_new):
            return None
    return None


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
    lookahead: int = 2,
    problem: Problem | None = None,
    kernel: str | None = None,
    kernel_scale: float | None = None,
    robust_edges: str | ArrayLike = "loop_closures",
) -> SolverResult:
    """Levenberg-Marquardt: solve ``(H + lambda D) dx = -g``, keep the step only if F decreases.

    The damping follows the gain ratio ``rho = (F - F_new) / (F - L(dx))`` of the actual to the
    predicted decrease, with ``L(dx) = F + 2 g^T dx + dx^T H dx`` (Nielsen's rule): on success
    ``lambda *= max(1/3, 1 - (2 rho - 1)^3)``; on failure ``lambda *= nu`` and ``nu`` doubles.

    With ``try_gauss_newton`` (the default), the first solve, and the first after each accepted
    step, tries the undamped Gauss-Newton step (``lambda = 0``, recorded with ``lam=0``) and keeps
    it if it lowers F; if it raises F, up to ``lookahead`` further Gauss-Newton steps are taken from
    there and the first point below the current F is kept (:func:`gauss_newton_lookahead`);
    otherwise the damped system is solved at the same point, and the next trial waits
    (:class:`GaussNewtonTrials`). Every kept point has a lower F than the one before, so this is
    still a monotone (descent) method, and where Gauss-Newton converges it takes Gauss-Newton's
    steps. ``try_gauss_newton=False`` is classic LM; ``lookahead=0`` keeps only trials that lower F
    at once. The trials are skipped with ``gauge="none"`` (H is singular then).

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
    gauge : {"anchor", "prior", "none"}
        ``"none"`` is allowed here: the damping makes the system solvable, but the gauge drifts.
    max_iterations : int
        Cap on the number of linear solves (history records), Gauss-Newton trials included.
    try_gauss_newton : bool
        Try the undamped step first (see above).
    lookahead : int
        Gauss-Newton steps to try beyond a trial that raised F (0: none).
    rate_tol : float
        As for :func:`gauss_newton`, from consecutive accepted Gauss-Newton trials only: damped
        steps say nothing about how far the minimum is.

    Other parameters (``kernel``, ``kernel_scale``, ``robust_edges`` included) are as for :func:`gauss_newton`.

    Returns
    -------
    SolverResult
        Its history has one record per linear solve, rejected steps (and Gauss-Newton trials) included.
    """
    t0 = time.perf_counter()
    problem = resolve_problem(graph, problem, poses=poses, init=init, error=error, gauge=gauge, anchor=anchor,
                              prior_info=prior_info, update=update, kernel=kernel, kernel_scale=kernel_scale,
                              robust_edges=robust_edges)
    damping_diagonal(np.zeros(0), damping)  # reject an unknown damping before any work
    obj = Objective(problem, linear_solver, require_gauge=problem.gauge != "none")
    stop = StoppingTest(step_tol, cost_tol, rate_tol)
    trials = GaussNewtonTrials(enabled=try_gauss_newton and problem.gauge != "none")
    x = problem.initial.copy()
    H, g, F = obj.assemble(x)
    F0 = obj.edge_cost(x)
    lam, nu = float(lambda_init), 2.0
    history: list[IterationRecord] = []
    reason, fresh = "max_iterations", True  # fresh: g is the gradient at x
    while len(history) < max_iterations:
        gn = trials.due()
        d = None if gn else damping_diagonal(obj.diagonal(H), damping)
        try:
            dx = obj.solve(H if gn else obj.plus_diagonal(H, lam * d), g, "H" if gn else "H + lambda D")
        except ValueError:
            if not gn:
                raise
            trials.enabled = False  # H itself is singular here: damp from now on
            continue
        step = float(np.linalg.norm(dx))
        _log(verbose, len(history), F, step, 0.0 if gn else lam)
        x_new = obj.retract(x, dx)
        e_new = obj.residuals(x_new)
        F_new = obj.cost(x_new, e_new)
        # F - L(dx) = -(2 g^T dx + dx^T H dx) = -g^T dx + lambda dx^T D dx, since (H + lambda D) dx = -g.
        predicted = -float(g @ dx) + (0.0 if gn else lam * float(dx @ (d * dx)))
        rho = (F - F_new) / predicted if predicted > 0 else -np.inf
        accepted = bool(np.isfinite(F_new) and F_new < F)
        history.append(IterationRecord(iteration=len(history), cost=F, step_norm=step, new_cost=F_new,
                                       gain_ratio=float(rho), lam=0.0 if gn else lam, accepted=accepted))
        undamped = gn
        if gn and not accepted and lookahead > 0 and np.isfinite(F_new):
            found = gauss_newton_lookahead(obj, x_new, F, lookahead, history, max_iterations, verbose, e_new)
            if found is not None:
                (x_new, F_new, step, rho, e_new), accepted, undamped = found, True, False
        if accepted:
            # The stopping test comes before the assembly at the new point: a last H is not needed.
            found_reason = stop.after_accepted(step, F, F_new, float(rho), undamped=undamped)
            x, F = x_new, F_new
            if found_reason:
                reason, fresh = found_reason, False
                break
            H, g, _ = obj.assemble(x, e_new)
            if gn:
                trials.succeeded()
            else:
                r = min(max(rho, 0.0), 1.0)  # a kept step whose model predicted no decrease: r = 0
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * r - 1.0) ** 3)
                nu = 2.0
                trials.own_step_accepted()
        elif gn:
            trials.failed()  # solve the damped system at the same point next
        else:
            if stop.small_step(step):
                reason = "step"
                break
            lam *= nu
            nu *= 2.0
            if lam > lambda_max:
                reason = "lambda"
                break
    return _result(obj, x, F, F0, reason, history, "levenberg_marquardt", None, g if fresh else None, t0)


def _result(obj: Objective, x: Array, F: float, F0: float, reason: str, history: list[IterationRecord],
            method: str, solves: int | None, g: Array | None, t0: float) -> SolverResult:
    """The SolverResult of a run that ended at x with F (priors included); g: the gradient at x if at hand."""
    grad = float(np.max(np.abs(g), initial=0.0)) if g is not None else obj.gradient_norm(x)
    return SolverResult(
        poses=x, cost=obj.edge_cost(x, F), initial_cost=F0, iterations=len(history), stop_reason=reason,
        history=history, method=method, problem=obj.problem, gradient_norm=grad,
        solves=len(history) if solves is None else solves, time=time.perf_counter() - t0, weights=obj.edge_weights(x),
    )
