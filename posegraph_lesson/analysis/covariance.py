r"""Pose uncertainty from H: marginal covariances, their frames, and what the gauge does to them.

At the optimum the negative log posterior is ``F(x) / 2`` (the lesson's ``F = sum e^T Omega e`` has
no factor 1/2). Its Gauss-Newton Hessian is ``J^T Omega J = H``, the very matrix the solver factors,
so the Laplace approximation of the posterior is ``N(x*, H^-1)``: H is the **information matrix** of
the estimate and the 3x3 diagonal blocks of ``H^-1`` are the marginal covariances of the poses.

Conventions
-----------
* Covariances are in the lesson's **global additive** coordinates ``[x, y, theta]`` (world frame), the
  ones its update ``x <- x + dx`` uses, unless converted with :func:`to_pose_frame`.
* GTSAM perturbs a pose on the right, ``x (+) xi = x * Retract(xi)``, with ``xi`` in the pose's own frame
  (GTSAM 4.3: ``Pose2.retract(v) == Pose2.Expmap(v)``). g2o's ``VertexSE2::oplusImpl`` instead adds the step
  to the world-frame translation and heading: the lesson's additive update, whose covariances need no
  conversion. GTSAM's right perturbation relates to the global coordinates by::

      d(global) = M(theta) d(xi),   M(theta) = [[R(theta), 0], [0, 1]]      (exact to first order)

  (:func:`posegraph_lesson.core.se2.retract_jacobian`; ``dExp/dxi (0) = I``). Retractions that share this first
  derivative differ only at second order, which a covariance (a first-order object) does not see. Hence
  ``Cov_pose = M^T Cov_global M``: the x, y block rotated by ``R(theta)^T``, theta untouched (:func:`to_pose_frame`).
* An anchored pose is known exactly: its covariance is zero, and every other covariance is relative
  to it. A prior with information ``P`` on the anchor instead adds the anchor's own uncertainty,
  carried to each pose through a global rigid motion (:func:`anchor_to_prior`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ..core import se2
from ..core.graph import PoseGraph
from ..optimize import linalg, robust
from ..optimize.gauge import gauge_directions, gauge_fix
from ..optimize.linearize import NormalEquations
from ..optimize.problem import Problem, problem_at
from ..optimize.solvers import SolverResult, gauss_newton

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
#: What the covariance functions take: a solver's result, a Problem (with the poses), or a graph (with keywords).
Source = SolverResult | Problem | PoseGraph

#: Right-hand sides per batched solve (3 per pose): bounds the dense workspace to n x BATCH floats.
BATCH = 768


def _rows(graph: PoseGraph, poses_wanted: int | Sequence[int] | ArrayLike | None) -> IntArray:
    if poses_wanted is None:
        return np.arange(graph.n_poses, dtype=np.int64)
    rows = np.atleast_1d(np.asarray(poses_wanted))
    if rows.size and not np.issubdtype(rows.dtype, np.integer):
        raise ValueError(f"poses_wanted must be integer pose rows, got dtype {rows.dtype}")
    rows = rows.astype(np.int64).reshape(-1)
    bad = rows[(rows < 0) | (rows >= graph.n_poses)]
    if bad.size:
        raise ValueError(f"poses_wanted rows {bad[:5].tolist()} are outside the {graph.n_poses} poses")
    return rows


def _normal_equations(problem: Problem, x: Array) -> NormalEquations:
    if problem.gauge == "none":
        raise ValueError(
            "gauge='none' leaves H singular (a 3-dimensional null space per connected piece): the "
            "covariances are infinite along the global x, y, yaw directions; use 'anchor' or 'prior'"
        )
    fixed, priors = gauge_fix(problem, x, require=True)
    # The problem's robust kernel, if any: H at the optimum with each edge's final IRLS weight rho'(s).
    # Covariances stay in the global [x, y, theta] coordinates whatever the problem's update.
    return robust.robustify(NormalEquations(problem.graph, fixed, priors, problem.error),
                            problem.kernel, problem.kernel_scale, problem.robust_edges)


def posterior_information(
    source: Source,
    poses: ArrayLike | None = None,
    *,
    gauge: str | None = None,
    anchor: int | Sequence[int] | None = None,
    prior_info: ArrayLike | None = None,
    error: str | None = None,
) -> tuple[sp.csc_matrix, IntArray]:
    """The information matrix H of the (Laplace-approximated) posterior at ``poses``.

    Parameters
    ----------
    source : SolverResult, Problem or PoseGraph
        What was solved (see :func:`problem_at`): ``posterior_information(result)`` uses the
        result's error model and gauge at its optimum.
    poses : array_like, shape (N, 3), optional
        Linearization point, normally the optimum (a result's own poses by default).
    gauge : {"anchor", "prior"}, optional
        With a graph only (default "anchor"). How the global frame is fixed
        (:func:`posegraph_lesson.optimize.gauge.gauge_fix`); ``"none"`` is refused (H is singular: the
        covariance of an unanchored map is infinite along the gauge directions).
    anchor : int or sequence of int, optional
        With a graph only. Anchored / prior poses (default the file's FIX poses, else pose 0).
    prior_info : array_like (3, 3), optional
        With a graph only. Information of the prior for ``gauge="prior"`` (default identity), in
        global coordinates.
    error : {"lesson", "logmap"}, optional
        With a graph only (default "lesson").

    Returns
    -------
    H : csc_matrix, shape (n, n)
        ``sum J^T Omega J`` (+ prior information), n = 3 * free poses.
    index : ndarray of int, shape (N,)
        First state-vector index of each pose, -1 for anchored poses.
    """
    problem, x = problem_at(source, poses, gauge=gauge, anchor=anchor, prior_info=prior_info, error=error)
    ne = _normal_equations(problem, x)
    H, _, _ = ne.assemble(x)
    return H, ne.var


def marginal_covariances(
    source: Source,
    poses: ArrayLike | None = None,
    *,
    poses_wanted: int | Sequence[int] | ArrayLike | None = None,
    gauge: str | None = None,
    anchor: int | Sequence[int] | None = None,
    prior_info: ArrayLike | None = None,
    error: str | None = None,
    linear_solver: str = "auto",
) -> Array:
    """The 3x3 marginal covariance blocks of ``H^-1`` for some poses, without forming ``H^-1``.

    H is factored once; then ``H X = E`` is solved for the 3 unit columns of each wanted pose, in
    batches of :data:`BATCH` right-hand sides, and the pose's diagonal block of X is kept. The cost is
    one factorization plus ``3 K`` triangular solves for ``K`` poses; memory stays ``O(n * BATCH)``.

    ``marginal_covariances(result)`` takes the error model and gauge of the run that produced
    ``result``; with a graph, the keywords say them (as for the solvers).

    Parameters
    ----------
    source : SolverResult, Problem or PoseGraph
        See :func:`problem_at`.
    poses : array_like, shape (N, 3), optional
        The optimum (default: the result's poses, or ``graph.poses``). The covariance is the Laplace
        approximation there.
    poses_wanted : int or sequence of int, optional
        Pose rows to return (default all, in row order).
    gauge, anchor, prior_info, error
        With a graph only, as for :func:`posterior_information`.
    linear_solver : str
        A name for :func:`posegraph_lesson.optimize.linalg.make_solver` (default the fastest installed).

    Returns
    -------
    ndarray, shape (K, 3, 3)
        Covariances in global ``[x, y, theta]`` (symmetric); zero for anchored poses.

    Raises
    ------
    ValueError
        Bad shapes or rows, ``gauge="none"``, a disconnected piece without an anchor, or a singular H.
    """
    problem, x = problem_at(source, poses, gauge=gauge, anchor=anchor, prior_info=prior_info, error=error)
    rows = _rows(problem.graph, poses_wanted)
    ne = _normal_equations(problem, x)
    index = ne.var
    out = np.zeros((len(rows), 3, 3))
    free = np.flatnonzero(index[rows] >= 0)
    if free.size == 0:
        return out
    U, _, _ = ne.assemble(x, upper=True)
    solver = linalg.make_solver(linear_solver)
    try:
        solver.factor(U, upper=True)
    except linalg.SingularSystemError as exc:
        raise ValueError(f"H is singular ({exc}); is every pose connected to an anchored one?") from None
    per = max(1, BATCH // 3)
    a3 = np.arange(3)
    for start in range(0, free.size, per):
        chunk = free[start : start + per]
        cols = index[rows[chunk]]  # first state index of each pose in this batch
        B = np.zeros((ne.n, 3 * chunk.size))
        B[(cols[:, None] + a3).ravel(), np.arange(3 * chunk.size)] = 1.0
        try:
            X = solver.solve(B).reshape(ne.n, chunk.size, 3)  # every linear solver takes several columns
        except linalg.SingularSystemError as exc:
            raise ValueError(f"H is singular ({exc}); is every pose connected to an anchored one?") from None
        # block t: rows cols[t] .. cols[t]+2 of the 3 columns of pose t
        out[chunk] = X[cols[:, None] + a3, np.arange(chunk.size)[:, None], :]
    if not np.all(np.isfinite(out)):
        raise ValueError("the covariance contains NaN or inf: H is singular or too ill-conditioned")
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def to_pose_frame(cov: ArrayLike, theta: ArrayLike) -> Array:
    """Global ``[x, y, theta]`` covariances -> the pose's own tangent frame: ``M^T C M``.

    The x, y block is rotated by ``R(theta)^T`` (x along the robot's heading, y to its left); the
    heading variance is unchanged. This is how GTSAM's ``Marginals`` states a Pose2 covariance.

    Parameters
    ----------
    cov : array_like, shape (..., 3, 3)
    theta : array_like, shape (...)
        Heading of each pose.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    C = np.asarray(cov, dtype=float)
    M = se2.retract_jacobian(theta)
    if C.shape[-2:] != (3, 3) or M.shape[:-2] != C.shape[:-2]:
        raise ValueError(f"cov must have shape (..., 3, 3) matching theta {np.shape(theta)}, got {C.shape}")
    return np.swapaxes(M, -1, -2) @ C @ M


def to_global_frame(cov: ArrayLike, theta: ArrayLike) -> Array:
    """The inverse of :func:`to_pose_frame`: ``M C M^T``, shapes as there."""
    C = np.asarray(cov, dtype=float)
    M = se2.retract_jacobian(theta)
    if C.shape[-2:] != (3, 3) or M.shape[:-2] != C.shape[:-2]:
        raise ValueError(f"cov must have shape (..., 3, 3) matching theta {np.shape(theta)}, got {C.shape}")
    return M @ C @ np.swapaxes(M, -1, -2)


def anchor_to_prior(cov_anchor: ArrayLike, poses: ArrayLike, anchor: int, prior_info: ArrayLike) -> Array:
    """Covariances under a prior on ``anchor`` from those with ``anchor`` held fixed (exact, linearized).

    With a Gaussian prior of information ``P`` (global coordinates) on the anchor instead of holding
    it, the relative measurements still say nothing about where the whole map is. The anchor keeps
    exactly its prior covariance ``P^-1``, and every pose k also moves with it through a global rigid
    motion about the anchor's position::

        Cov_prior(k) = Cov_anchor(k) + G_k P^-1 G_k^T,
        G_k = [[1, 0, -(y_k - y_a)], [0, 1, x_k - x_a], [0, 0, 1]]

    (``G_k`` are the gauge directions of :func:`posegraph_lesson.optimize.gauge.gauge_directions` about the
    anchor). So a prior only ever **adds** uncertainty, most far from the anchor (the lever arm of
    the heading uncertainty), and the anchored covariances are the prior ones in the limit ``P -> inf``.

    Parameters
    ----------
    cov_anchor : array_like, shape (N, 3, 3)
        Covariances of all poses with the anchor held fixed (row ``anchor`` is zero).
    poses : array_like, shape (N, 3)
    anchor : int
    prior_info : array_like, shape (3, 3)

    Returns
    -------
    ndarray, shape (N, 3, 3)
    """
    C = np.asarray(cov_anchor, dtype=float)
    x = np.asarray(poses, dtype=float)
    if C.shape != (len(x), 3, 3) or x.shape[-1:] != (3,):
        raise ValueError(f"cov_anchor must have shape (N, 3, 3) for poses (N, 3); got {C.shape} and {x.shape}")
    if not 0 <= int(anchor) < len(x):
        raise ValueError(f"anchor {anchor} is outside the {len(x)} poses")
    P_inv = np.linalg.inv(np.asarray(prior_info, dtype=float).reshape(3, 3))
    rel = x - np.array([x[anchor, 0], x[anchor, 1], 0.0])
    G = gauge_directions(rel).reshape(len(x), 3, 3)
    return C + G @ P_inv @ np.swapaxes(G, 1, 2)


def sample_covariance(samples: ArrayLike) -> Array:
    """Empirical covariance of pose estimates, shape (S, 3) -> (3, 3); heading differences wrapped.

    The heading deviations from the first sample's mean are wrapped to (-pi, pi] so that estimates on
    both sides of the +-pi seam are not 2 pi apart.
    """
    s = np.asarray(samples, dtype=float)
    if s.ndim != 2 or s.shape[1] != 3 or len(s) < 2:
        raise ValueError(f"samples must have shape (S, 3) with S >= 2, got {s.shape}")
    ref = s[0]
    d = s - ref
    d[:, 2] = se2.wrap(d[:, 2])
    d -= d.mean(axis=0)
    return d.T @ d / (len(s) - 1)


def monte_carlo_estimates(
    make_graph: Callable[[int], PoseGraph],
    seeds: Iterable[int],
    rows: int | Sequence[int] | ArrayLike,
    **solver_options: object,
) -> Array:
    """Re-measure, re-solve, collect: the sampling distribution of the estimate, for checking ``H^-1``.

    Parameters
    ----------
    make_graph : callable
        ``make_graph(seed) -> PoseGraph``: a fresh noisy graph (same truth, new noise) whose poses are
        the initial guess, e.g. ``lambda s: synthetic.lesson_arc(seed=s)[0]``.
    seeds : iterable of int
    rows : int or sequence of int
        Pose rows to keep.
    **solver_options
        Passed to :func:`posegraph_lesson.optimize.solvers.gauss_newton`.

    Returns
    -------
    ndarray, shape (S, K, 3)
        The optimized poses ``rows`` of each sample.

    Raises
    ------
    ValueError
        When a sample's solve does not converge (the statistics would be wrong).
    """
    out = []
    for s in seeds:
        g = make_graph(int(s))
        res = gauss_newton(g, **solver_options)
        if not res.converged:
            raise ValueError(f"sample {s}: Gauss-Newton stopped with {res.stop_reason!r}")
        out.append(res.poses[_rows(g, rows)])
    if not out:
        raise ValueError("no seeds given")
    return np.stack(out)
