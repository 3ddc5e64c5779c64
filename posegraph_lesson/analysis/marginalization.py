r"""Marginalization and the Schur complement: pose marginals, conditionals and fill-in.

Near the optimum the posterior is Gaussian with information H (:mod:`posegraph_lesson.analysis.covariance`).
Split the state into kept entries ``k`` and marginalized ones ``m``::

    H = [[H_kk, H_km],      the marginal of x_k has information   S = H_kk - H_km H_mm^-1 H_mk
         [H_mk, H_mm]]      (the Schur complement of H_mm), and    S^-1 = (H^-1)_kk.

The same elimination applied to the Gauss-Newton system ``H dx = -g`` gives the reduced system
``S dx_k = -(g_k - H_km H_mm^-1 g_m)`` whose solution is exactly the kept part of the full step. Eliminating
a pose joins every pair of its neighbours (``H_km H_mm^-1 H_mk`` is dense over them): the **fill-in**.

Conventions: the lesson's additive ``[x, y, theta]`` coordinates, its objective ``F = sum e^T Omega e``
(no 1/2), so a quadratic model reads ``F0 + 2 g^T d + d^T H d``; states are pose-major (3 entries per pose).
Dense linear algebra on the blocks: meant for a few hundred poses or a small set of kept poses. The
sliding-window smoother built on the Schur complement is :mod:`posegraph_lesson.analysis.fixed_lag`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray

from ..core.graph import PoseGraph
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
        Equals the inverse of the ``a`` block of the joint information: conditioning reads the information,
        marginalizing the covariance.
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
