"""The optimization problem: a pose graph and the options that define what is minimised.

A :class:`Problem` is built once (by the solvers, or by hand) and carried on every
:class:`~posegraph_lesson.optimize.solvers.SolverResult`, so that whatever comes next (covariances, diagnostics,
another solver run) uses the same error model and gauge without repeating the options::

    result = levenberg_marquardt(graph, error="logmap", gauge="prior")
    cov = marginal_covariances(result)          # same error model and prior as the solve

The fields are what define the objective ``F(x) = sum e^T Omega e (+ prior terms)`` and where the
search starts; how the minimum is searched for (method, damping, tolerances, linear solver) is not
part of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.graph import PoseGraph

Array = NDArray[np.float64]

#: The error models of :func:`posegraph_lesson.optimize.linearize.error_model`.
ERRORS = ("lesson", "logmap")
#: The ways of fixing the global frame (:func:`posegraph_lesson.optimize.gauge.gauge_fix`).
GAUGES = ("anchor", "prior", "none")
#: How a step is applied to the poses: the lesson's ``x + dx``; "manifold" is ``x ⊞ dx`` where available.
UPDATES = ("additive", "manifold")


@dataclass(frozen=True)
class Problem:
    """A pose graph with the options that define its least-squares objective.

    Attributes
    ----------
    graph : PoseGraph
    error : {"lesson", "logmap"}
        The between-error model.
    gauge : {"anchor", "prior", "none"}
        How the global frame is fixed.
    anchors : ndarray of int, shape (K,)
        Pose rows anchored (``gauge="anchor"``) or given a prior (``gauge="prior"``); resolved from the
        ``anchor`` option (default: the file's FIX poses, else pose 0).
    prior_info : ndarray, shape (3, 3) or None
        Information of each prior (``gauge="prior"``; None means the identity).
    init_name : str
        Name of the initial guess (``"file"``, ``"odometry"``, ...; ``"given"`` when poses were passed).
    initial_poses : ndarray, shape (N, 3)
        The initial guess itself (priors are centred on it).
    update : {"additive", "manifold"}
        How a step is applied to the poses.
    kernel : str, Kernel or None
        A robust kernel (:mod:`posegraph_lesson.optimize.robust`): F is then ``sum rho(s_k)`` over the
        robust edges, minimised by iteratively reweighted least squares. None: plain least squares.
    kernel_scale : float or None
        The kernel's scale (its default, :data:`posegraph_lesson.optimize.robust.DEFAULT_SCALES`, when None).
    robust_edges : {"loop_closures", "all"} or ndarray of bool, shape (M,)
        Which edges get the kernel (odometry stays quadratic by default).
    """

    graph: PoseGraph
    initial_poses: Array
    error: str = "lesson"
    gauge: str = "anchor"
    anchors: NDArray[np.int64] = field(default_factory=lambda: np.zeros(1, np.int64))
    prior_info: Array | None = None
    init_name: str = "file"
    update: str = "additive"
    kernel: object = None
    kernel_scale: float | None = None
    robust_edges: object = "loop_closures"

    def __post_init__(self) -> None:
        for name, value, allowed in (("error", self.error, ERRORS), ("gauge", self.gauge, GAUGES),
                                     ("update", self.update, UPDATES)):
            if value not in allowed:
                raise ValueError(f"unknown {name} {value!r}; use one of {', '.join(map(repr, allowed))}")
        self.graph.checked_poses(self.initial_poses)  # the one pose check: shape (N, 3), finite

    @classmethod
    def build(
        cls,
        graph: PoseGraph,
        *,
        poses: ArrayLike | None = None,
        init: str = "file",
        error: str = "lesson",
        gauge: str = "anchor",
        anchor: int | Sequence[int] | None = None,
        prior_info: ArrayLike | None = None,
        update: str = "additive",
        kernel: object = None,
        kernel_scale: float | None = None,
        robust_edges: str | ArrayLike = "loop_closures",
    ) -> Problem:
        """The problem of ``graph`` with the solvers' keyword options.

        ``poses`` (N, 3), when given, is the initial guess (``init_name`` is then ``"given"``);
        otherwise ``init`` names one of :func:`posegraph_lesson.optimize.initial.initial_guess`'s guesses.
        """
        if poses is not None:
            x, init = np.array(poses, dtype=float), "given"
        elif init == "file":
            x = graph.poses.copy()
        else:
            from .initial import initial_guess  # the guesses need the package's linear algebra: built on demand

            x = initial_guess(graph, init)
        info = None if prior_info is None else np.array(prior_info, dtype=float)
        return cls(graph=graph, initial_poses=x, error=error, gauge=gauge, anchors=default_anchors(graph, anchor),
                   prior_info=info, init_name=init, update=update, kernel=kernel, kernel_scale=kernel_scale,
                   robust_edges=robust_edges)

    def with_options(self, **changes) -> Problem:
        """A copy with some fields changed (e.g. ``problem.with_options(error="logmap")``)."""
        return replace(self, **changes)

    @property
    def anchor(self) -> int | NDArray[np.int64]:
        """The anchors as the solvers' ``anchor=`` keyword takes them."""
        return int(self.anchors[0]) if self.anchors.size == 1 else self.anchors

    def options(self) -> dict:
        """The keyword options that rebuild this problem's objective (everything but the graph and the guess)."""
        return {"error": self.error, "gauge": self.gauge, "anchor": self.anchor, "prior_info": self.prior_info,
                "update": self.update, "kernel": self.kernel, "kernel_scale": self.kernel_scale,
                "robust_edges": self.robust_edges}


def default_anchors(graph: PoseGraph, anchor: int | Sequence[int] | ArrayLike | None = None) -> NDArray[np.int64]:
    """The pose rows that fix the frame (K,): :meth:`PoseGraph.default_anchors` (``anchor``, else FIX, else 0)."""
    return graph.default_anchors(anchor)


def problem_at(source: object, poses: ArrayLike | None = None, **options) -> tuple[Problem, Array]:
    """The problem a consumer works on and the poses to linearize at: how the analyses (covariances, the
    square-root system, degrees of freedom) take "a result, a problem or a graph" without re-listing options.

    Parameters
    ----------
    source : SolverResult, Problem or PoseGraph
        A result carries its problem and its optimum (``result.poses``, unless ``poses`` is given). A
        Problem needs ``poses``. A graph takes the solvers' keywords ``gauge, anchor, prior_info,
        error`` (their defaults when None) and ``poses`` (default ``graph.poses``).
    poses : array_like, shape (N, 3), optional
    **options
        ``gauge``, ``anchor``, ``prior_info``, ``error``: only with a graph; a result or a Problem
        already holds them (change them with ``problem.with_options(...)``).

    Returns
    -------
    problem : Problem
    poses : ndarray, shape (N, 3)
    """
    given = {k: v for k, v in options.items() if v is not None}
    if isinstance(source, PoseGraph):
        x = source.checked_poses(poses)
        return Problem.build(source, poses=x, **given), x
    problem = source if isinstance(source, Problem) else getattr(source, "problem", None)
    if not isinstance(problem, Problem):
        raise TypeError(f"expected a SolverResult, a Problem or a PoseGraph, got {type(source).__name__}")
    if given:
        raise ValueError(
            f"{', '.join(sorted(given))}: the options come from the {type(source).__name__}'s problem; "
            "pass a problem.with_options(...) instead of repeating them"
        )
    if poses is None:
        if source is problem:
            raise ValueError("with a Problem, give the poses to linearize at (normally the optimum)")
        poses = source.poses
    return problem, problem.graph.checked_poses(poses)
