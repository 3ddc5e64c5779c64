"""A problem's objective as the solvers evaluate it: H, g and F at a point, a linear solve, a step.

The iteration loop (:mod:`posegraph_lesson.optimize.engine`) builds one
:class:`Objective` per run from its :class:`~posegraph_lesson.optimize.problem.Problem` and goes through it
for everything it evaluates, so a change of what is minimised (per-edge weights: in
:meth:`Objective.assemble` and :meth:`Objective.cost`) or of how a step moves the poses (an update
on the manifold: :meth:`Objective.retract`) is made here alone.
"""

from __future__ import annotations

import inspect

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..core.graph import PoseGraph
from . import linalg, robust
from .gauge import gauge_fix
from .linearize import NormalEquations, apply_increment
from .problem import Problem

Array = NDArray[np.float64]

__all__ = ["PROBLEM_OPTIONS", "Objective", "resolve_problem"]


def _build_defaults() -> dict:
    """The keyword options of :meth:`Problem.build` and their defaults."""
    params = inspect.signature(Problem.build).parameters
    return {k: p.default for k, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY}


#: The problem options the solvers take as keywords, with their defaults.
PROBLEM_OPTIONS = _build_defaults()


def resolve_problem(graph: PoseGraph | None, problem: Problem | None, **options) -> Problem:
    """The problem a solver works on: ``problem`` itself, or ``Problem.build(graph, **options)``.

    ``options`` are the problem options (:data:`PROBLEM_OPTIONS`: ``poses, init, error, gauge, anchor,
    prior_info, update, kernel, kernel_scale, robust_edges``); with ``problem`` given they must keep their
    defaults (the problem already says them). Any other keyword is refused.
    """
    unknown = sorted(set(options) - set(PROBLEM_OPTIONS))
    if unknown:
        raise TypeError(f"unknown option {', '.join(map(repr, unknown))}; the problem options are "
                        f"{', '.join(PROBLEM_OPTIONS)}")
    if problem is None:
        if graph is None:
            raise ValueError("give a pose graph (or problem=)")
        return Problem.build(graph, **options)
    if graph is not None and graph is not problem.graph:
        raise ValueError("problem= already holds a graph; pass one or the other")
    changed = [k for k, v in options.items()
               if not (v is PROBLEM_OPTIONS[k] or (isinstance(v, str) and v == PROBLEM_OPTIONS[k]))]
    if changed:
        raise ValueError(f"problem= already sets the objective; do not pass {', '.join(changed)} as well")
    return problem


class Objective:
    """A problem's objective as the solvers use it: H, g and F at a point, a linear solve, a step.

    Built once per run: the gauge fix (anchored rows, priors) from the problem, the sparsity
    pattern of H (:class:`~posegraph_lesson.optimize.linearize.NormalEquations`) and the linear solver.
    :meth:`assemble` and :meth:`cost` are where what is minimised is evaluated (per-edge weights
    enter there), :meth:`retract` is where a step moves the poses.

    Parameters
    ----------
    problem : Problem
    linear_solver : str
        ``"auto"`` or a name from :data:`posegraph_lesson.optimize.linalg.SOLVERS`.
    require_gauge : bool
        Raise when the problem leaves H singular (no anchor or prior on some piece).

    With a robust kernel on the problem (:func:`posegraph_lesson.optimize.robust.robustify`), H, g and F are
    IRLS's: each edge's information scaled by its weight ``rho'(s)``, and F the robust cost.
    """

    def __init__(self, problem: Problem, linear_solver: str = "auto", require_gauge: bool = True) -> None:
        self.problem = problem
        self.fixed, priors = gauge_fix(problem.graph, problem.initial_poses, problem.gauge, problem.anchors,
                                       problem.prior_info, require=require_gauge)
        self.has_priors = bool(priors)
        self.equations = robust.robustify(
            NormalEquations(problem.graph, self.fixed, priors, problem.error, problem.update),
            problem.kernel, problem.kernel_scale, problem.robust_edges)
        self.solver = linalg.make_solver(linear_solver)
        self._diagonal = self.equations.upper_diagonal_slots

    def residuals(self, x: Array) -> Array:
        """Edge residuals (M, 3) at x (N, 3), for :meth:`cost` and :meth:`assemble` at the same point."""
        return self.equations.residuals(x)

    def assemble(self, x: Array, e: Array | None = None) -> tuple[sp.csc_matrix, Array, float]:
        """H (its upper triangle), g (n,) and F (priors included) at x (N, 3); ``e``: its residuals if at hand."""
        return self.equations.assemble(x, e, upper=True)

    def cost(self, x: Array, e: Array | None = None) -> float:
        """F at x (N, 3), priors included, without assembling H; ``e``: its residuals if at hand."""
        return self.equations.cost(x, e)

    def edge_cost(self, x: Array, F: float | None = None) -> float:
        """F of the edges alone at x (what SolverResult reports); ``F`` (priors included) is it when there are none."""
        return self.equations.edge_cost(x) if F is None or self.has_priors else F

    def edge_weights(self, x: Array) -> Array | None:
        """Each edge's IRLS weight at x (M,) with a robust kernel, else None."""
        return robust.final_weights(self.equations, x)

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
        out = type(H)((data, H.indices, H.indptr), shape=H.shape)
        out.has_sorted_indices = H.has_sorted_indices  # the same pattern: no O(nnz) check for the solver
        return out

    def matvec(self, H: sp.csc_matrix, v: Array) -> Array:
        """``H v`` (n,) for :meth:`assemble`'s H (the upper triangle stands for the symmetric whole)."""
        return H @ v + H.T @ v - self.diagonal(H) * v

    def solve(self, A: sp.csc_matrix, g: Array, what: str = "H") -> Array:
        """The step ``dx = -A^{-1} g`` (n,), or a ValueError saying why A could not be solved."""
        try:
            self.solver.factor(A, upper=True)  # assemble() keeps H as its upper triangle
            dx = -self.solver.solve(g)
        except linalg.SingularSystemError as exc:
            raise ValueError(
                f"{what} is singular ({exc}); check the gauge fix and that every pose has an edge"
            ) from None
        if not np.all(np.isfinite(dx)):
            raise ValueError(f"{what} could not be solved: the step contains NaN or inf (singular or ill-posed system)")
        return dx

    def gradient_norm(self, x: Array, e: Array | None = None) -> float:
        """``max |g|`` at x (nan when F is not finite there); ``e``: its residuals if at hand.

        Without a robust kernel only g is computed (no H); with one, through the reweighted assembly.
        """
        if isinstance(self.equations, robust.RobustNormalEquations):
            _, g, F = self.assemble(x, e)
        else:
            g, F = self.equations.gradient(x, e)
        return float(np.max(np.abs(g), initial=0.0)) if np.isfinite(F) else float("nan")
