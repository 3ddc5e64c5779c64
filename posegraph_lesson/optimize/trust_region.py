"""Powell's dogleg: a trust-region method on the Gauss-Newton model, one factorization per point.

The method of GTSAM's ``DoglegOptimizer`` and of Ceres' ``DOGLEG`` strategy. At the current
estimate the quadratic model ``L(h) = F + 2 g^T h + h^T H h`` has two minimisers worth knowing:
the Gauss-Newton point ``h_gn = -H^-1 g`` (one solve) and the Cauchy point
``h_sd = -(g^T g / g^T H g) g``, the model's minimum along the steepest descent (one product
``H g``). Inside a trust radius ``Delta`` the step is ``h_gn`` if it fits, else the point where
the path ``0 -> h_sd -> h_gn`` leaves the ball. The gain ratio ``rho`` of the actual to the
predicted decrease steers the radius (Madsen, Nielsen and Tingleff, "Methods for non-linear least
squares problems", 2004, section 3.3): ``rho > 0.75`` grows it to ``max(Delta, 3 ||h||)``,
``rho < 0.25`` halves it. A rejected step only shrinks the radius: both points are reused, so
the next trial needs no new factorization.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.graph import PoseGraph
from .objective import Objective, resolve_problem
from .problem import Problem
from .solvers import GaussNewtonTrials, IterationRecord, SolverResult, _log, _result, gauss_newton_lookahead
from .stopping import StoppingTest

Array = NDArray[np.float64]

__all__ = ["cauchy_point", "dogleg", "dogleg_step"]


def cauchy_point(g: Array, Hg: Array) -> Array:
    """The minimiser of the model along ``-g``: ``-(g^T g / g^T H g) g`` (n,), given ``H g`` (n,)."""
    gHg = float(g @ Hg)
    if not gHg > 0.0:
        return np.zeros_like(g)
    return -(float(g @ g) / gHg) * g


def dogleg_step(h_gn: Array, h_sd: Array, radius: float) -> tuple[Array, str]:
    """Powell's dogleg step inside ``radius`` and which part of the path it is on.

    Parameters
    ----------
    h_gn : ndarray, shape (n,)
        The Gauss-Newton step.
    h_sd : ndarray, shape (n,)
        The Cauchy point (:func:`cauchy_point`).
    radius : float
        The trust radius ``Delta > 0``.

    Returns
    -------
    h : ndarray, shape (n,)
        ``h_gn`` when ``||h_gn|| <= Delta``; else ``Delta h_sd / ||h_sd||`` when the Cauchy point is
        outside; else ``h_sd + beta (h_gn - h_sd)`` with ``beta`` in [0, 1] such that ``||h|| = Delta``.
    kind : {"gauss_newton", "steepest_descent", "dogleg"}
    """
    if float(np.linalg.norm(h_gn)) <= radius:
        return h_gn, "gauss_newton"
    n_sd = float(np.linalg.norm(h_sd))
    if n_sd >= radius or n_sd == 0.0:
        return (radius / n_sd) * h_sd if n_sd > 0.0 else h_sd, "steepest_descent"
    # ||h_sd + beta d||^2 = radius^2 with d = h_gn - h_sd: the positive root of a quadratic in beta.
    d = h_gn - h_sd
    a, b, c = float(d @ d), float(h_sd @ d), n_sd * n_sd - radius * radius
    beta = (-b + np.sqrt(b * b - a * c)) / a if b <= 0.0 else -c / (b + np.sqrt(b * b - a * c))
    return h_sd + beta * d, "dogleg"


def dogleg(
    graph: PoseGraph | None = None,
    *,
    poses: ArrayLike | None = None,
    init: str = "file",
    gauge: str = "anchor",
    anchor: int | Sequence[int] | None = None,
    prior_info: ArrayLike | None = None,
    error: str = "lesson",
    update: str = "additive",
    radius_init: float | None = None,
    max_iterations: int = 1000,
    step_tol: float = 1e-8,
    cost_tol: float = 1e-12,
    rate_tol: float = 1e-10,
    lookahead: int = 2,
    linear_solver: str = "auto",
    verbose: bool = False,
    problem: Problem | None = None,
    kernel: str | None = None,
    kernel_scale: float | None = None,
    robust_edges: str | ArrayLike = "loop_closures",
) -> SolverResult:
    """Powell's dogleg (see the module docstring): keep a step only if F decreases.

    Parameters
    ----------
    radius_init : float, optional
        The first trust radius; default: the length of the first Gauss-Newton step, so the
        first trial is the Gauss-Newton step (GTSAM starts at 1, Ceres at 1e4).
    max_iterations : int
        Cap on the number of trial steps (history records).
    lookahead : int
        When a Gauss-Newton step that fits the radius raises F, up to this many further
        Gauss-Newton steps are tried from there and the first point below the current F is kept
        (:func:`posegraph_lesson.optimize.solvers.gauss_newton_lookahead`); trials that fail wait 1, 2, 4, ...
        accepted steps before the next. ``0`` turns it off.

    The other parameters (the robust ``kernel`` options included) are as for
    :func:`posegraph_lesson.optimize.solvers.gauss_newton`; ``gauge="none"``
    is refused (the Gauss-Newton point needs H to be regular).

    Returns
    -------
    SolverResult
        ``history[k].lam`` is the trust radius of trial k; ``solves`` counts the factorizations.
    """
    t0 = time.perf_counter()
    problem = resolve_problem(graph, problem, poses=poses, init=init, error=error, gauge=gauge, anchor=anchor,
                              prior_info=prior_info, update=update, kernel=kernel, kernel_scale=kernel_scale,
                              robust_edges=robust_edges)
    obj = Objective(problem, linear_solver, require_gauge=True)
    stop = StoppingTest(step_tol, cost_tol, rate_tol)
    trials = GaussNewtonTrials(enabled=lookahead > 0)
    x = problem.initial.copy()
    H, g, F = obj.assemble(x)
    F0 = obj.edge_cost(x)
    radius = np.inf if radius_init is None else float(radius_init)
    history: list[IterationRecord] = []
    reason, solves, h_gn, fresh = "max_iterations", 0, None, True  # fresh: g is the gradient at x
    while len(history) < max_iterations:
        if h_gn is None:  # a new point: one factorization gives both ends of the path
            h_gn, h_sd = obj.solve(H, g, "H"), cauchy_point(g, obj.matvec(H, g))
            solves += 1
            if not history and radius_init is None:
                radius = float(np.linalg.norm(h_gn))
        h, kind = dogleg_step(h_gn, h_sd, radius)
        step = float(np.linalg.norm(h))
        _log(verbose, len(history), F, step, radius, "radius")
        x_new = obj.retract(x, h)
        e_new = obj.residuals(x_new)
        F_new = obj.cost(x_new, e_new)
        predicted = -float(g @ h) if kind == "gauss_newton" else -(2.0 * float(g @ h) + float(h @ obj.matvec(H, h)))
        rho = (F - F_new) / predicted if predicted > 0 else -np.inf
        accepted = bool(np.isfinite(F_new) and F_new < F)
        history.append(IterationRecord(iteration=len(history), cost=F, step_norm=step, new_cost=F_new,
                                       gain_ratio=float(rho), lam=radius, accepted=accepted))
        undamped = kind == "gauss_newton"
        if undamped and not accepted and trials.due() and np.isfinite(F_new):
            n0 = len(history)
            found = gauss_newton_lookahead(obj, x_new, F, lookahead, history, max_iterations, verbose, e_new)
            solves += len(history) - n0
            if found is None:
                trials.failed()
            else:
                (x_new, F_new, step, rho, e_new), accepted, undamped = found, True, False
                trials.succeeded()
        elif accepted:
            trials.succeeded() if undamped else trials.own_step_accepted()
        if accepted:
            found_reason = stop.after_accepted(step, F, F_new, float(rho), undamped=undamped)
            x, F = x_new, F_new
            if found_reason:
                reason, fresh = found_reason, False
                break
            H, g, _ = obj.assemble(x, e_new)
            h_gn = None
            radius = max(radius, 3.0 * step) if rho > 0.75 else (0.5 * radius if rho < 0.25 else radius)
        else:
            if stop.small_step(step):
                reason = "step"
                break
            radius = 0.5 * min(radius, step)
    return _result(obj, x, F, F0, reason, history, "dogleg", solves, g if fresh else None, t0)
