r"""Marginalization and the Schur complement: pose marginals, fill-in, and a sliding-window smoother.

Near the optimum the posterior is Gaussian with information H (:mod:`posegraph_lesson.analysis.covariance`).
Split the state into kept entries ``k`` and marginalized ones ``m``::

    H = [[H_kk, H_km],      the marginal of x_k has information   S = H_kk - H_km H_mm^-1 H_mk
         [H_mk, H_mm]]      (the Schur complement of H_mm), and    S^-1 = (H^-1)_kk.

The same elimination applied to the Gauss-Newton system ``H dx = -g`` gives the reduced system
``S dx_k = -(g_k - H_km H_mm^-1 g_m)`` whose solution is exactly the kept part of the full step. Eliminating
a pose joins every pair of its neighbours (``H_km H_mm^-1 H_mk`` is dense over them): the **fill-in**.

Conventions: the lesson's additive ``[x, y, theta]`` coordinates, its objective ``F = sum e^T Omega e``
(no 1/2), so a quadratic model reads ``F0 + 2 g^T d + d^T H d``; states are pose-major (3 entries per pose).
Dense linear algebra on the blocks: meant for a few hundred poses or a small set of kept poses.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray

from ..core import se2
from ..core.graph import PoseGraph
from ..optimize.linearize import error_model
from .covariance import posterior_information

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def state_indices(index: IntArray, rows: Sequence[int] | ArrayLike) -> IntArray:
    """State-vector entries ``(3K,)`` of pose ``rows`` (K,), from a pose index (N,) as :func:`linearize.variable_index`.

    Raises
    ------
    ValueError
        When a row is anchored (index -1): an anchored pose is not a variable.
    """
    r = np.atleast_1d(np.asarray(rows, dtype=np.int64))
    first = np.asarray(index)[r]
    if np.any(first < 0):
        raise ValueError(f"pose rows {r[first < 0].tolist()} are anchored: they are not variables of H")
    return (first[:, None] + np.arange(3)).reshape(-1)


def schur_complement(
    H: sp.spmatrix | ArrayLike, keep: ArrayLike, g: ArrayLike | None = None
) -> tuple[Array, Array | None]:
    """Eliminate every state entry not in ``keep``: ``S = H_kk - H_km H_mm^-1 H_mk`` and ``g_k - H_km H_mm^-1 g_m``.

    Parameters
    ----------
    H : sparse or dense, shape (n, n)
        Symmetric positive definite information matrix.
    keep : array_like of int, shape (k,)
        State entries kept, in the order wanted for ``S``.
    g : array_like, shape (n,), optional
        Gradient to reduce alongside.

    Returns
    -------
    S : ndarray, shape (k, k)
        The information of the marginal of the kept entries (dense).
    g_s : ndarray, shape (k,), or None
    """
    n = H.shape[0]
    k = np.asarray(keep, dtype=np.int64).reshape(-1)
    mask = np.ones(n, bool)
    mask[k] = False
    m = np.flatnonzero(mask)
    Hs = sp.csc_matrix(H)
    H_kk = Hs[k][:, k].toarray()
    g_s = None if g is None else np.asarray(g, dtype=float)[k].copy()
    if m.size == 0:
        return H_kk, g_s
    H_mm = Hs[m][:, m].tocsc()
    H_mk = Hs[m][:, k].toarray()
    lu = spla.splu(H_mm)
    X = lu.solve(H_mk)  # H_mm^-1 H_mk, (|m|, k)
    S = H_kk - H_mk.T @ X
    if g_s is not None:
        g_s -= X.T @ np.asarray(g, dtype=float)[m]
    return 0.5 * (S + S.T), g_s


def marginal_information(
    graph: PoseGraph, poses: ArrayLike | None = None, rows: Sequence[int] | ArrayLike = (), **options
) -> Array:
    """The information (3K, 3K) of the joint marginal of pose ``rows``: the Schur complement of the rest of H.

    ``options`` are those of :func:`posegraph_lesson.analysis.covariance.posterior_information` (gauge, anchor,
    prior_info, error). Its inverse is the poses' block of ``H^-1`` (for one pose,
    :func:`posegraph_lesson.analysis.covariance.marginal_covariances`).
    """
    H, index = posterior_information(graph, poses, **options)
    S, _ = schur_complement(H, state_indices(index, rows))
    return S


def joint_marginal_covariance(
    graph: PoseGraph, poses: ArrayLike | None = None, rows: Sequence[int] | ArrayLike = (), **options
) -> Array:
    """The covariance (3K, 3K) of poses ``rows`` together: the inverse of :func:`marginal_information`.

    For two poses a and b it holds the cross-covariance ``Cov(x_a, x_b)``: what is needed to judge whether
    a measured relative pose between them (a loop closure candidate) is plausible.
    """
    return np.linalg.inv(marginal_information(graph, poses, rows, **options))


def conditional_covariance(cov: ArrayLike, given: ArrayLike) -> Array:
    """``Cov(a | b) = C_aa - C_ab C_bb^-1 C_ba`` of the entries of a joint covariance not in ``given``.

    Parameters
    ----------
    cov : array_like, shape (n, n)
        A joint covariance (e.g. :func:`joint_marginal_covariance` of two poses, n = 6).
    given : array_like of int
        Entries conditioned on (e.g. ``[3, 4, 5]``: pose b known exactly).

    Returns
    -------
    ndarray, shape (n - len(given),) * 2
        Equals the inverse of the ``a`` block of the joint information: conditioning reads H, marginalizing reads H^-1.
    """
    C = np.asarray(cov, dtype=float)
    b = np.asarray(given, dtype=np.int64).reshape(-1)
    a = np.setdiff1d(np.arange(len(C)), b)
    C_ab = C[np.ix_(a, b)]
    return C[np.ix_(a, a)] - C_ab @ np.linalg.solve(C[np.ix_(b, b)], C_ab.T)


def neighbours(graph: PoseGraph, rows: Sequence[int] | ArrayLike) -> IntArray:
    """Poses joined by an edge to any of ``rows`` (its Markov blanket), excluding ``rows``, sorted."""
    r = np.atleast_1d(np.asarray(rows, dtype=np.int64))
    hit_i, hit_j = np.isin(graph.i, r), np.isin(graph.j, r)
    nb = np.concatenate([graph.j[hit_i], graph.i[hit_j]])
    return np.setdiff1d(nb, r)


def fill_in_pairs(graph: PoseGraph, rows: Sequence[int] | ArrayLike) -> IntArray:
    """Pairs of poses (P, 2), ``a < b``, that marginalizing ``rows`` joins and no edge joined before.

    Eliminating the poses makes their neighbours one clique: these are the new nonzero blocks of the
    reduced information matrix (its fill-in).
    """
    r = np.atleast_1d(np.asarray(rows, dtype=np.int64))
    nb = neighbours(graph, r)
    a, b = np.triu_indices(len(nb), 1)
    pairs = np.stack([nb[a], nb[b]], 1) if len(nb) > 1 else np.zeros((0, 2), np.int64)
    lo, hi = np.minimum(graph.i, graph.j), np.maximum(graph.i, graph.j)
    existing = set(zip(lo.tolist(), hi.tolist(), strict=True))
    new = [p for p in pairs.tolist() if tuple(p) not in existing]
    return np.array(new, dtype=np.int64).reshape(-1, 2)


# --------------------------------------------------------------------------------------------------
# A sliding-window smoother with a marginalization prior
# --------------------------------------------------------------------------------------------------


@dataclass
class LinearPrior:
    """A dense Gaussian factor on some poses, left by marginalization: ``2 g^T d + d^T H d`` (+ const).

    ``d = x[rows] - x0`` stacked pose-major, headings wrapped. Additive coordinates, so re-centring it
    at another point is exact (:meth:`at`).

    Attributes
    ----------
    rows : ndarray of int, shape (K,)
    x0 : ndarray, shape (K, 3)
        Where it was linearized (frozen).
    H : ndarray, shape (3K, 3K)
    g : ndarray, shape (3K,)
    """

    rows: IntArray
    x0: Array
    H: Array
    g: Array

    def offset(self, poses: Array) -> Array:
        d = np.asarray(poses, dtype=float)[self.rows] - self.x0
        d[:, 2] = se2.wrap(d[:, 2])
        return d.reshape(-1)

    def at(self, poses: Array) -> tuple[Array, Array]:
        """``H`` and the gradient ``g + H d`` of the factor at ``poses`` (N, 3)."""
        return self.H, self.g + self.H @ self.offset(poses)


@dataclass
class SlidingWindowResult:
    """What :func:`sliding_window` returns.

    Attributes
    ----------
    poses : ndarray, shape (N, 3)
        Window poses at their final estimate; earlier poses at their estimate when they were marginalized.
    window : ndarray of int
        Pose rows in the final window.
    dropped_edges : ndarray of int
        Edges that arrived when one of their poses was already marginalized (lost information).
    prior : LinearPrior or None
        The final marginalization prior.
    """

    poses: Array
    window: IntArray
    dropped_edges: IntArray
    prior: LinearPrior | None = None
    prior_sizes: list[int] = field(default_factory=list)


def _window_system(graph, x, edges, var, prior, fun, jac):
    """Dense H (n, n), g (n,) and F over the window's variables ``var`` (pose row -> first index, -1 if not)."""
    n = 3 * int((var >= 0).sum())
    H, g = np.zeros((n, n)), np.zeros(n)
    i, j = graph.i[edges], graph.j[edges]
    e = fun(x[i], x[j], graph.z[edges])
    A, B = jac(x[i], x[j], graph.z[edges])
    Om = graph.info[edges]
    F = float(np.einsum("mi,mij,mj->", e, Om, e))
    for k in range(len(edges)):
        for p, Jp in ((i[k], A[k]), (j[k], B[k])):
            if var[p] < 0:
                continue
            sp_ = slice(var[p], var[p] + 3)
            g[sp_] += Jp.T @ Om[k] @ e[k]
            for q, Jq in ((i[k], A[k]), (j[k], B[k])):
                if var[q] >= 0:
                    H[sp_, var[q] : var[q] + 3] += Jp.T @ Om[k] @ Jq
    if prior is not None:
        Hp, gp = prior.at(x)
        s = state_indices(var, prior.rows)
        H[np.ix_(s, s)] += Hp
        g[s] += gp
        d = prior.offset(x)
        F += float(2 * prior.g @ d + d @ prior.H @ d)
    return H, g, F


def sliding_window(
    graph: PoseGraph,
    window: int,
    *,
    anchor: int = 0,
    linearize_at: ArrayLike | None = None,
    iterations: int = 10,
    step_tol: float = 1e-10,
    error: str = "lesson",
) -> SlidingWindowResult:
    """A fixed-lag smoother: poses arrive in row order, the last ``window`` are optimized, older ones marginalized.

    At step t pose t arrives (initialized by chaining the file's relative guess onto pose t-1) with the
    edges whose later end is t. Gauss-Newton runs on the window with the marginalization prior; then the
    oldest window pose is eliminated: its edges and the prior are linearized, the pose is removed by the
    Schur complement, and a new dense prior on its neighbours and the old prior's poses is left. An edge that
    arrives after one of its poses was eliminated cannot be used: it is dropped (and reported).

    Parameters
    ----------
    graph : PoseGraph
        Poses in arrival order (row order).
    window : int
        Number of poses optimized at once (>= 1).
    anchor : int
        The pose held fixed (known exactly; edges to it are never dropped).
    linearize_at : array_like, shape (N, 3), optional
        Linearize the eliminated factors here instead of at the current estimate (e.g. at the batch
        optimum: then, with no dropped edge, the final window equals the batch solution; the difference
        with the default is what freezing the linearization points costs).
    iterations, step_tol : Gauss-Newton per step.
    error : {"lesson", "logmap"}

    Returns
    -------
    SlidingWindowResult
    """
    if window < 1:
        raise ValueError(f"window must hold at least one pose, got {window}")
    fun, jac = error_model(error)
    N = graph.n_poses
    x = graph.poses.copy()
    lin = None if linearize_at is None else np.asarray(linearize_at, dtype=float)
    # An edge arrives with its later pose; an edge to the anchor arrives with its other pose.
    arrival = np.where(graph.i == anchor, graph.j, np.where(graph.j == anchor, graph.i, np.maximum(graph.i, graph.j)))
    eliminated = np.zeros(N, bool)
    active: list[int] = []
    live: list[int] = []  # edges in the window problem
    dropped: list[int] = []
    prior: LinearPrior | None = None
    sizes: list[int] = []
    for t in range(N):
        if t == anchor:
            continue
        if t >= 1:  # chain the file's relative guess onto the current estimate of t-1
            x[t] = se2.compose(x[t - 1], se2.relative_pose(graph.poses[t - 1], graph.poses[t]))
        active.append(t)
        for k in np.flatnonzero(arrival == t).tolist():
            (dropped if eliminated[graph.i[k]] or eliminated[graph.j[k]] else live).append(k)
        var = -np.ones(N, np.int64)
        var[active] = 3 * np.arange(len(active))
        for _ in range(iterations):
            H, g, _ = _window_system(graph, x, np.array(live, np.int64), var, prior, fun, jac)
            dx = -np.linalg.solve(H, g)
            x[active] += dx.reshape(-1, 3)
            x[active, 2] = se2.wrap(x[active, 2])
            if np.linalg.norm(dx) < step_tol:
                break
        if len(active) > window:
            r = active.pop(0)
            prior, live = _eliminate(graph, x if lin is None else lin, r, anchor, live, prior, fun, jac)
            eliminated[r] = True
            sizes.append(len(prior.rows))
    return SlidingWindowResult(x, np.array(active, np.int64), np.array(sorted(dropped), np.int64), prior, sizes)


def _eliminate(graph, lin, r, anchor, live, prior, fun, jac):
    """Eliminate pose ``r``: its live edges and the prior, linearized at ``lin``, become a prior on the rest."""
    touching = [k for k in live if r in (int(graph.i[k]), int(graph.j[k]))]
    rest = [k for k in live if k not in touching]
    rows = {int(graph.i[k]) for k in touching} | {int(graph.j[k]) for k in touching}
    if prior is not None:
        rows |= set(prior.rows.tolist())
    rows -= {r, anchor}  # the anchor is known exactly: not a variable of the prior
    order = [r] + sorted(rows)
    var = -np.ones(graph.n_poses, np.int64)
    var[order] = 3 * np.arange(len(order))
    # The prior is re-centred at the linearization point (exact: it is quadratic in additive coordinates).
    H, g, _ = _window_system(graph, lin, np.array(touching, np.int64), var, prior, fun, jac)
    S, g_s = schur_complement(H, np.arange(3, 3 * len(order)), g)
    kept = np.array(order[1:], np.int64)
    return LinearPrior(kept, np.asarray(lin, dtype=float)[kept].copy(), S, g_s), rest
