"""Gauss-Newton and Levenberg-Marquardt for SE(2) pose graphs (lesson sections 3 and 4).

Both minimise the lesson's ``F(x) = sum e^T Omega e`` from an initial guess, anchored at the
first pose (or the file's FIX poses) unless told otherwise, and stop on the lesson's criteria:
a small step ``||dx|| < step_tol``, a small relative decrease ``|F_k - F_k+1| / F_k < cost_tol``,
or the iteration cap. Each returns a :class:`SolverResult` with a per-iteration history.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import linalg, robust
from .gauge import gauge_fix
from .graph import PoseGraph
from .linearize import NormalEquations, apply_increment, cost

Array = NDArray[np.float64]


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
        LM damping used for this step (0 for Gauss-Newton).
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
        ``"lambda"`` (LM damping grew past its cap without finding a better point) or ``"diverged"``
        (the cost became non-finite).
    history : list of IterationRecord
    method : str
        ``"gauss_newton"`` or ``"levenberg_marquardt"``.
    init : str
        Which initial guess was used.
    time : float
        Wall time in seconds (for display; never asserted).
    weights : ndarray, shape (M,), or None
        With a robust ``kernel``: each edge's final IRLS weight ``rho'(s)`` (1 on quadratic edges);
        None for plain least squares.
    """

    poses: Array
    cost: float
    initial_cost: float
    iterations: int
    stop_reason: str
    history: list[IterationRecord] = field(default_factory=list)
    method: str = ""
    init: str = "file"
    time: float = 0.0
    weights: Array | None = None

    @property
    def converged(self) -> bool:
        """True when a tolerance (not the cap or a failure) ended the run."""
        return self.stop_reason in ("step", "cost", "rate")

    def costs(self) -> Array:
        """F at the start of each iteration followed by the final F, shape (iterations + 1,)."""
        return np.array([h.cost for h in self.history] + [self.cost_with_priors])

    @property
    def cost_with_priors(self) -> float:
        return self.history[-1].new_cost if self.history and self.history[-1].accepted else (
            self.history[-1].cost if self.history else self.initial_cost
        )

    def summary(self) -> str:
        return (
            f"{self.method}: F {self.initial_cost:.6f} -> {self.cost:.6f} in {self.iterations} "
            f"iterations (stopped: {self.stop_reason})"
        )


def _initial_poses(graph: PoseGraph, poses: ArrayLike | None, init: str) -> Array:
    if poses is not None:
        x = np.array(poses, dtype=float)
        if x.shape != graph.poses.shape:
            raise ValueError(f"initial poses must have shape {graph.poses.shape}, got {x.shape}")
        return x
    if init == "file":
        return graph.poses.copy()
    from . import initial  # the initial-guess builders

    return initial.initial_guess(graph, init)


def _log(verbose: bool, k: int, F: float, step: float, lam: float | None) -> None:
    if verbose:
        extra = f" lambda={lam:.3e}" if lam is not None else ""
        print(f"iter={k:02d} chi2={F:.6f} |dx|={step:.3e}{extra}")


def _setup(graph, poses, init, gauge, anchor, prior_info, error, linear_solver, require_gauge, robust_opts):
    x = _initial_poses(graph, poses, init)
    if not np.all(np.isfinite(x)):
        raise ValueError("the initial guess contains NaN or inf")
    fixed, priors = gauge_fix(graph, x, gauge, anchor, prior_info, require=require_gauge)
    ne = robust.robustify(NormalEquations(graph, fixed, priors, error), *robust_opts)
    return x, fixed, ne, linalg.make_solver(linear_solver)


def _edge_cost(ne: NormalEquations, x: Array, F: float) -> float:
    """F of the edges alone at x (what SolverResult reports), from ``F`` (priors included) when there are none."""
    if not ne.priors:
        return F
    return ne.edge_cost(x) if hasattr(ne, "edge_cost") else cost(ne.graph, x, error=ne.error)


def _solve(solver: linalg.LinearSolver, H, g: Array, what: str, upper: bool = False) -> Array:
    try:
        solver.factor(H, upper=upper)
        dx = -solver.solve(g)
    except linalg.SingularSystemError as exc:
        raise ValueError(f"{what} is singular ({exc}); check the gauge fix and that every pose has an edge") from None
    if not np.all(np.isfinite(dx)):
        raise ValueError(f"{what} could not be solved: the step contains NaN or inf (singular or ill-posed system)")
    return dx


def remaining_decrease(previous: float, current: float) -> float:
    """Estimated relative decrease still to come after two Gauss-Newton steps, ``d_k^2 / (d_{k-1} - d_k)``.

    ``previous`` and ``current`` are the relative decreases ``d = (F_k - F_{k+1}) / F_k`` of two
    consecutive accepted undamped steps. If the decreases shrink geometrically with ratio
    ``c = d_k / d_{k-1}`` (Gauss-Newton's linear rate on a problem with residuals; faster than that
    is quadratic convergence, for which this overestimates), the decreases still to come add up to
    ``d_k c / (1 - c)``. Returns ``inf`` when the decreases do not shrink or one is unknown (inf).
    """
    if not (0.0 <= current < previous < np.inf):
        return np.inf
    return current * current / (previous - current)


def _well_modelled(rho: float) -> bool:
    # The quadratic model predicted the decrease (rho near 1): the rate estimate can be trusted.
    return 0.5 <= rho <= 1.5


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


def gauss_newton(
    graph: PoseGraph,
    *,
    poses: ArrayLike | None = None,
    init: str = "file",
    gauge: str = "anchor",
    anchor: int | Sequence[int] | None = None,
    prior_info: ArrayLike | None = None,
    error: str = "lesson",
    max_iterations: int = 50,
    step_tol: float = 1e-8,
    cost_tol: float = 1e-12,
    rate_tol: float = 1e-10,
    linear_solver: str = "auto",
    verbose: bool = False,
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
    init : {"file", "odometry", "spanning_tree", "orientation_first"}
        Which initial guess to build (``"file"``: the poses as read).
    gauge : {"anchor", "prior"}
        How the global frame is fixed (see :func:`posegraph_lesson.gauge.gauge_fix`).
    anchor : int or sequence of int, optional
        Anchored (or prior) pose rows; default the file's FIX poses, else pose 0.
    prior_info : array_like (3, 3), optional
        Information of the prior when ``gauge="prior"`` (default identity).
    error : {"lesson", "logmap"}
        Residual definition.
    max_iterations : int
    step_tol : float
        Stop when ``||dx|| < step_tol``.
    cost_tol : float
        Stop when ``|F_k - F_{k+1}| / F_k < cost_tol``.
    rate_tol : float
        Stop when two consecutive Gauss-Newton steps, each decreasing F as the quadratic model
        predicted (gain ratio in [0.5, 1.5]), show a rate at which the decrease still to come,
        :func:`remaining_decrease`, is below ``rate_tol`` (relative to F). This saves the one or two
        iterations that ``cost_tol`` needs to confirm a converged run (M3500: 6 solves, not 8).
        ``0`` turns it off.
    linear_solver : str
        ``"auto"`` or a name from :data:`posegraph_lesson.linalg.SOLVERS`.
    verbose : bool
        Print the lesson's ``iter=00 chi2=... |dx|=...`` line per iteration.
    kernel : {"huber", "cauchy", "geman_mcclure", "dcs"}, optional
        A robust kernel (:mod:`posegraph_lesson.robust`), applied by iteratively reweighted least
        squares: each assembly scales edge k's information by ``rho'(s_k)`` at the current poses.
        With a kernel every cost reported (history, ``cost``, ``initial_cost``) is the robust cost
        ``sum rho(s_k)``, and ``result.weights`` holds each edge's final weight.
    kernel_scale : float, optional
        The kernel's scale (:data:`posegraph_lesson.robust.DEFAULT_SCALES` by default).
    robust_edges : {"loop_closures", "all"} or bool array (M,)
        Edges that get the kernel; by default the loop closures (``|i - j| != 1``), odometry stays quadratic.

    Returns
    -------
    SolverResult
    """
    t0 = time.perf_counter()
    x, fixed, ne, solver = _setup(graph, poses, init, gauge, anchor, prior_info, error, linear_solver, True,
                                  (kernel, kernel_scale, robust_edges))
    upper = bool(getattr(solver, "prefers_upper", False))
    assemble = ne.assemble_upper if upper else ne.assemble
    H, g, F = assemble(x)
    F0 = _edge_cost(ne, x, F)
    history: list[IterationRecord] = []
    reason = "max_iterations"
    last_decrease = np.inf  # relative decrease of the previous well-modelled step
    for k in range(max_iterations):
        dx = _solve(solver, H, g, "H", upper)
        step = float(np.linalg.norm(dx))
        _log(verbose, k, F, step, None)
        x = apply_increment(x, dx, fixed)
        H_new, g_new, F_new = assemble(x)
        # Model decrease F - L(dx) = -(2 g^T dx + dx^T H dx) = -g^T dx, since H dx = -g.
        predicted = -float(g @ dx)
        rho = (F - F_new) / predicted if predicted > 0 else np.nan
        history.append(IterationRecord(k, F, step, F_new, float(rho), 0.0, True))
        if not np.isfinite(F_new):
            reason = "diverged"
            break
        F_old, (H, g, F) = F, (H_new, g_new, F_new)
        if step < step_tol:
            reason = "step"
            break
        if F_old <= 0.0 or abs(F_old - F_new) <= cost_tol * F_old:
            reason = "cost"
            break
        decrease = (F_old - F_new) / F_old if _well_modelled(rho) else np.inf
        if remaining_decrease(last_decrease, decrease) < rate_tol:
            reason = "rate"
            break
        last_decrease = decrease
    return SolverResult(
        x, _edge_cost(ne, x, F_new if history else F), F0, len(history), reason, history, "gauss_newton", init,
        time.perf_counter() - t0, robust.final_weights(ne, x),
    )


def levenberg_marquardt(
    graph: PoseGraph,
    *,
    poses: ArrayLike | None = None,
    init: str = "file",
    gauge: str = "anchor",
    anchor: int | Sequence[int] | None = None,
    prior_info: ArrayLike | None = None,
    error: str = "lesson",
    damping: str = "diagonal",
    lambda_init: float = 1e-5,
    lambda_max: float = 1e16,
    max_iterations: int = 1000,
    step_tol: float = 1e-8,
    cost_tol: float = 1e-12,
    rate_tol: float = 1e-10,
    linear_solver: str = "auto",
    verbose: bool = False,
    kernel: str | None = None,
    kernel_scale: float | None = None,
    robust_edges: str | ArrayLike = "loop_closures",
    try_gauss_newton: bool = True,
) -> SolverResult:
    """Levenberg-Marquardt: solve ``(H + lambda D) dx = -g``, keep the step only if F decreases.

    The damping follows the gain ratio ``rho = (F - F_new) / (F - L(dx))`` of the actual to the
    predicted decrease, with ``L(dx) = F + 2 g^T dx + dx^T H dx`` (Nielsen's rule): on success
    ``lambda *= max(1/3, 1 - (2 rho - 1)^3)``; on failure ``lambda *= nu`` and ``nu`` doubles.

    With ``try_gauss_newton`` (the default), the first solve after each accepted step tries the
    undamped Gauss-Newton step (``lambda = 0``, recorded with ``lam=0``) and keeps it if it lowers F;
    otherwise the damped system is solved at the same point. Every kept step still lowers F, so this
    is still a monotone (descent) LM, but near the optimum it takes Gauss-Newton's quadratically
    convergent steps instead of waiting for lambda to shrink: on M3500 it needs about as many solves
    as GN (8, not 15). It does not help on intel, where the damped steps crawl along a curved valley
    for ~590 solves either way (GN, which accepts its first, uphill step, needs 7).
    ``try_gauss_newton=False`` is classic LM. The GN trial is skipped with ``gauge="none"`` (H is
    singular then).

    Parameters
    ----------
    damping : {"diagonal", "identity"}
        ``D = diag(H)`` (Marquardt's scale-invariant form, the default) or ``D = I`` (the lesson's
        ``H + lambda I``). On intel.g2o, whose information matrices span twelve orders of magnitude,
        classic LM with ``D = I`` started at ``lambda_init=1`` stalls near F = 6241, while ``D = diag(H)``
        reaches F = 215.83 (from the default ``lambda_init`` both reach it, ``D = I`` in more solves).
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
        steps say nothing about how far the minimum is (on intel they creep along a valley with small
        relative decreases, and ``cost_tol=1e-5`` stops there 1.2e-4 above the optimum).

    Other parameters (``kernel``, ``kernel_scale``, ``robust_edges`` included) are as for :func:`gauss_newton`.

    Returns
    -------
    SolverResult
        Its history has one record per linear solve, rejected steps (and GN trials) included.
    """
    t0 = time.perf_counter()
    x, fixed, ne, solver = _setup(
        graph, poses, init, gauge, anchor, prior_info, error, linear_solver, gauge != "none",
        (kernel, kernel_scale, robust_edges),
    )
    damping_diagonal(np.zeros(0), damping)  # reject an unknown damping before any work
    upper = bool(getattr(solver, "prefers_upper", False))
    assemble = ne.assemble_upper if upper else ne.assemble
    dslots = ne.upper_diagonal_slots if upper else ne.diagonal_slots
    H, g, F = assemble(x)
    F_x = F  # F at x, priors included
    F0 = _edge_cost(ne, x, F)
    lam = float(lambda_init)
    nu = 2.0
    history: list[IterationRecord] = []
    reason = "max_iterations"
    gn_trial = False  # the first solve is damped; after accepted steps GN is tried first
    allow_gn = try_gauss_newton and gauge != "none"
    gn_wait, gn_backoff = 0, 0  # accepted damped steps to wait before the next GN trial, and its growth
    last_decrease = np.inf  # relative decrease of the previous accepted, well-modelled GN step
    for k in range(max_iterations):
        # H + lambda D has H's pattern: only the diagonal entries change (the factorization's
        # ordering and symbolic analysis are reused by solvers that cache them).
        if gn_trial:
            lam_k, A = 0.0, H
        else:
            d = damping_diagonal(H.data[dslots], damping)
            data = H.data.copy()
            data[dslots] += lam * d
            lam_k, A = lam, type(H)((data, H.indices, H.indptr), shape=H.shape)
        try:
            dx = _solve(solver, A, g, "H + lambda D", upper)
        except ValueError:
            if not gn_trial:
                raise
            allow_gn = gn_trial = False  # H itself is singular here: damp from now on
            continue
        step = float(np.linalg.norm(dx))
        _log(verbose, k, F, step, lam_k)
        x_new = apply_increment(x, dx, fixed)
        F_new = ne.cost(x_new)
        # F - L(dx) = -(2 g^T dx + dx^T H dx) = -g^T dx + lambda dx^T D dx, since (H + lambda D) dx = -g.
        predicted = -float(g @ dx) + (lam_k * float(dx @ (d * dx)) if lam_k else 0.0)
        rho = (F - F_new) / predicted if predicted > 0 else -np.inf
        accepted = bool(np.isfinite(F_new) and F_new < F)
        history.append(IterationRecord(k, F, step, F_new, float(rho), lam_k, accepted))
        if accepted:
            F_old, x, F_x = F, x_new, F_new
            # The stopping tests come before the assembly at the new point: a last H is not needed.
            if step < step_tol:
                reason = "step"
                break
            if F_old <= 0.0 or abs(F_old - F_new) <= cost_tol * F_old:
                reason = "cost"
                break
            decrease = (F_old - F_new) / F_old if gn_trial and _well_modelled(rho) else np.inf
            if remaining_decrease(last_decrease, decrease) < rate_tol:
                reason = "rate"
                break
            last_decrease = decrease
            H, g, F = assemble(x)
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
            if step < step_tol:
                reason = "step"
                break
            lam *= nu
            nu *= 2.0
            if lam > lambda_max:
                reason = "lambda"
                break
    return SolverResult(
        x, _edge_cost(ne, x, F_x), F0, len(history), reason, history, "levenberg_marquardt", init,
        time.perf_counter() - t0, robust.final_weights(ne, x),
    )
