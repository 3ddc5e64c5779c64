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

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..core.graph import PoseGraph
from .engine import GaussNewtonTrials, Proposal, Tolerances, run
from .objective import Objective, resolve_problem
from .problem import Problem
from .result import SolverResult

Array = NDArray[np.float64]

__all__ = ["DoglegStep", "cauchy_point", "dogleg", "dogleg_step"]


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


@dataclass
class DoglegStep:
    """Dogleg's step rule: the step inside the trust radius, the radius steered by the gain ratio.

    One factorization per point gives both ends of the path (:attr:`h_gn`, :attr:`h_sd`); a rejected
    step halves the radius and reuses them. The Gauss-Newton step is taken whenever it fits the radius;
    :attr:`excursions` schedules the lookahead after one that raised F.
    """

    radius: float | None = None
    radius_min: float = 1e-12
    lookahead: int = 2
    excursions: GaussNewtonTrials = field(default_factory=GaussNewtonTrials)
    h_gn: Array | None = None
    h_sd: Array | None = None
    method: str = "dogleg"
    keeps_every_step: bool = False

    def needs_gauge(self, problem: Problem) -> bool:
        return True

    def propose(self, obj: Objective, H: sp.csc_matrix, g: Array) -> Proposal:
        solves = 0
        if self.h_gn is None:  # a new point: one factorization gives both ends of the path
            self.h_gn, self.h_sd = obj.solve(H, g, "H"), cauchy_point(g, obj.matvec(H, g))
            solves = 1
            if self.radius is None:  # the first: the Gauss-Newton step's length
                self.radius = float(np.linalg.norm(self.h_gn))
        h, kind = dogleg_step(self.h_gn, self.h_sd, self.radius)
        gn = kind == "gauss_newton"
        # F - L(h) = -(2 g^T h + h^T H h); for the Gauss-Newton step H h = -g makes it -g^T h.
        predicted = -float(g @ h) if gn else -(2.0 * float(g @ h) + float(h @ obj.matvec(H, h)))
        return Proposal(h, predicted, undamped=gn, lam=0.0 if gn else float("nan"), radius=self.radius,
                        solves=solves)

    def lookahead_due(self) -> bool:
        return self.lookahead > 0 and self.excursions.due()

    def after_lookahead(self, found: bool) -> None:
        self.excursions.succeeded() if found else self.excursions.failed()

    def accepted(self, p: Proposal, rho: float, step: float, by_lookahead: bool) -> None:
        if not by_lookahead:
            self.excursions.succeeded() if p.undamped else self.excursions.own_step_accepted()
        self.h_gn = None
        if rho > 0.75:
            self.radius = max(self.radius, 3.0 * step)
        elif rho < 0.25:
            self.radius *= 0.5

    def rejected(self, p: Proposal, step: float) -> str | None:
        self.radius = 0.5 * min(self.radius, step)
        return "lambda" if self.radius < self.radius_min else None


def dogleg(
    graph: PoseGraph | None = None,
    *,
    radius_init: float | None = None,
    radius_min: float = 1e-12,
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
    """Powell's dogleg (see the module docstring): keep a step only if F decreases.

    An iteration tries radii at one point (one factorization) until a step is kept.

    Parameters
    ----------
    radius_init : float, optional
        The first trust radius; default: the length of the first Gauss-Newton step, so the
        first try is the Gauss-Newton step (GTSAM starts at 1, Ceres at 1e4).
    radius_min : float
        Give up (stop reason ``"lambda"``) when the radius shrinks below this.
    lookahead : int
        When a Gauss-Newton step (taken whenever it fits the radius) raises F, up to this many further
        Gauss-Newton steps are tried from there and the first point below the current F is kept
        (:func:`posegraph_lesson.optimize.engine.lookahead`); a lookahead that fails waits 1, 2, 4, ...
        accepted steps before the next. ``0`` turns the lookahead off (not the Gauss-Newton steps).
    max_iterations : int
        Cap on the iterations; ``result.solves`` counts the factorizations (lookahead steps included).

    The other parameters (the problem options included) are as for
    :func:`posegraph_lesson.optimize.solvers.gauss_newton`; ``gauge="none"``
    is refused (the Gauss-Newton point needs H to be regular).

    Returns
    -------
    SolverResult
        ``history[k].radius`` is the trust radius of step k.
    """
    problem = resolve_problem(graph, problem, **problem_options)
    rule = DoglegStep(radius_init, radius_min, lookahead)
    return run(problem, rule, Tolerances(max_iterations, step_tol, cost_tol, rate_tol), linear_solver, verbose)
