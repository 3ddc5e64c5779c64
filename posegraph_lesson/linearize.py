"""Residuals, the cost F(x) and the sparse normal equations H dx = -g.

Conventions (the lesson's, section 3):

* the state vector stacks the free poses in row order, pose-major:
  ``[x_0, y_0, theta_0, x_1, y_1, theta_1, ...]`` (anchored poses are left out);
* ``F(x) = sum_ij e_ij^T Omega_ij e_ij`` (no factor 1/2);
* ``H = sum_ij J_ij^T Omega_ij J_ij`` and ``g = sum_ij J_ij^T Omega_ij e_ij``, so the
  quadratic model is ``F(x + dx) ~ F + 2 g^T dx + dx^T H dx`` and Gauss-Newton solves ``H dx = -g``.

Two assemblies compute the same H and g: :func:`normal_equations_loop` is the lesson's
per-edge loop (readable, the oracle in tests) and :class:`NormalEquations` is vectorized, with the
sparsity pattern of H computed once per graph and reused at every iteration.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from . import se2
from .graph import PoseGraph

Array = NDArray[np.float64]
ErrorFn = Callable[[Array, Array, Array], Array]
JacobianFn = Callable[[Array, Array, Array], tuple[Array, Array]]


def _logmap_model() -> tuple[ErrorFn, JacobianFn]:
    from . import symbolic

    return symbolic.logmap_error, symbolic.logmap_jacobians


def error_model(error: str = "lesson") -> tuple[ErrorFn, JacobianFn]:
    """The residual function and its Jacobians for an error definition.

    Parameters
    ----------
    error : {"lesson", "logmap"}
        ``"lesson"``: the lesson's between-error (:func:`se2.between_error`, g2o's EDGE_SE2).
        ``"logmap"``: the SE(2) log-map of the relative error (GTSAM's BetweenFactor<Pose2>).
    """
    if error == "lesson":
        return se2.between_error, se2.between_jacobians
    if error == "logmap":
        return _logmap_model()
    raise ValueError(f"unknown error definition {error!r}; use 'lesson' or 'logmap'")


def residuals(graph: PoseGraph, poses: ArrayLike | None = None, *, error: str = "lesson") -> Array:
    """Edge residuals ``e_ij``, shape (M, 3), at ``poses`` (default: ``graph.poses``)."""
    x = graph.poses if poses is None else np.asarray(poses, dtype=float)
    fun, _ = error_model(error)
    return fun(x[graph.i], x[graph.j], graph.z)


def edge_costs(graph: PoseGraph, poses: ArrayLike | None = None, *, error: str = "lesson") -> Array:
    """Per-edge terms ``e_ij^T Omega_ij e_ij``, shape (M,)."""
    e = residuals(graph, poses, error=error)
    return np.einsum("mi,mij,mj->m", e, graph.info, e)


def cost(graph: PoseGraph, poses: ArrayLike | None = None, *, error: str = "lesson") -> float:
    """The lesson's objective ``F(x) = sum_ij e_ij^T Omega_ij e_ij`` (no factor 1/2, no prior)."""
    return float(edge_costs(graph, poses, error=error).sum())


def variable_index(n_poses: int, fixed: Sequence[int] | ArrayLike = ()) -> NDArray[np.int64]:
    """First state-vector index of each pose, or -1 for an anchored (fixed) pose.

    Returns
    -------
    ndarray of int, shape (N,)
        ``3 * (rank of the pose among the free poses)``, or -1.
    """
    free = np.ones(n_poses, dtype=bool)
    free[np.asarray(fixed, dtype=np.int64)] = False
    idx = np.full(n_poses, -1, dtype=np.int64)
    idx[free] = 3 * np.arange(int(free.sum()))
    return idx


def apply_increment(poses: ArrayLike, dx: ArrayLike, fixed: Sequence[int] | ArrayLike = ()) -> Array:
    """Add the increment ``dx`` (3 * free poses,) to the free poses; headings wrapped.

    Returns a new (N, 3) array; anchored poses are unchanged.
    """
    x = np.array(poses, dtype=float)
    idx = variable_index(len(x), fixed)
    free = idx >= 0
    x[free] += np.asarray(dx, dtype=float).reshape(-1, 3)
    x[:, 2] = se2.wrap(x[:, 2])
    return x


@dataclass
class Prior:
    """A Gaussian prior on one pose: residual ``[x - m_x, y - m_y, wrap(theta - m_theta)]``.

    Attributes
    ----------
    pose : int
        Row index of the pose.
    mean : ndarray, shape (3,)
    info : ndarray, shape (3, 3)
        Information matrix of the prior (its Jacobian is the identity).
    """

    pose: int
    mean: Array
    info: Array

    def residual(self, poses: Array) -> Array:
        d = np.asarray(poses[self.pose], dtype=float) - self.mean
        d[2] = se2.wrap(d[2])
        return d

    def cost(self, poses: Array) -> float:
        r = self.residual(poses)
        return float(r @ self.info @ r)


def prior_cost(priors: Sequence[Prior], poses: Array) -> float:
    """Sum of the prior terms ``r^T Omega_p r``."""
    return float(sum(p.cost(poses) for p in priors))


def normal_equations_loop(
    graph: PoseGraph,
    poses: ArrayLike | None = None,
    *,
    fixed: Sequence[int] = (0,),
    priors: Sequence[Prior] = (),
    error: str = "lesson",
) -> tuple[sp.csr_matrix, Array, float]:
    """The lesson's assembly: one edge at a time, scattered into a ``lil_matrix``.

    Parameters
    ----------
    graph : PoseGraph
    poses : array_like, shape (N, 3), optional
        Linearization point (default ``graph.poses``).
    fixed : sequence of int
        Row indices of anchored poses (their blocks are skipped).
    priors : sequence of Prior
    error : {"lesson", "logmap"}

    Returns
    -------
    H : csr_matrix, shape (n, n), n = 3 * free poses
    g : ndarray, shape (n,)
    F : float
        Cost at ``poses``, priors included.
    """
    x = graph.poses if poses is None else np.asarray(poses, dtype=float)
    fun, jac = error_model(error)
    idx = variable_index(len(x), fixed)
    n = 3 * int((idx >= 0).sum())
    H = sp.lil_matrix((n, n))
    g = np.zeros(n)
    F = 0.0
    for k in range(graph.n_edges):
        i, j = int(graph.i[k]), int(graph.j[k])
        e = fun(x[i], x[j], graph.z[k])
        A, B = jac(x[i], x[j], graph.z[k])
        Om = graph.info[k]
        F += float(e @ Om @ e)
        for p, Jp in ((i, A), (j, B)):
            if idx[p] < 0:
                continue
            g[idx[p] : idx[p] + 3] += Jp.T @ Om @ e
            for q, Jq in ((i, A), (j, B)):
                if idx[q] < 0:
                    continue
                block = Jp.T @ Om @ Jq
                for a in range(3):
                    for b in range(3):
                        H[idx[p] + a, idx[q] + b] += block[a, b]
    for pr in priors:
        r = pr.residual(x)
        F += float(r @ pr.info @ r)
        if idx[pr.pose] >= 0:
            s = slice(idx[pr.pose], idx[pr.pose] + 3)
            g[s] += pr.info @ r
            H[s, s] = H[s, s] + sp.lil_matrix(pr.info)
    return H.tocsr(), g, F


class NormalEquations:
    """Vectorized assembly of H and g with the sparsity pattern computed once.

    The graph's structure (which poses each edge joins, which poses are anchored, which carry a
    prior) fixes where H has nonzeros; only the values change between iterations. The constructor
    builds the CSC pattern of H and, for every entry of every edge block, the position it adds
    into; :meth:`assemble` then fills H with one ``np.bincount`` and no Python loop over edges.

    Parameters
    ----------
    graph : PoseGraph
    fixed : sequence of int
        Row indices of anchored poses (left out of the state vector).
    priors : sequence of Prior
    error : {"lesson", "logmap"}

    Attributes
    ----------
    n : int
        Size of the state vector (3 * free poses).
    pattern : csc_matrix, shape (n, n)
        The sparsity pattern of H (values are ones).
    """

    def __init__(
        self,
        graph: PoseGraph,
        fixed: Sequence[int] = (0,),
        priors: Sequence[Prior] = (),
        error: str = "lesson",
    ) -> None:
        self.graph = graph
        self.fixed = np.asarray(fixed, dtype=np.int64)
        self.priors = list(priors)
        self.error = error
        self._fun, self._jac = error_model(error)
        idx = variable_index(graph.n_poses, self.fixed)
        self.var = idx
        self.n = n = 3 * int((idx >= 0).sum())
        a3 = np.arange(3)

        # H entries: per edge the blocks (i,i), (i,j), (j,i), (j,j), each 3x3 -> (M, 4, 3, 3).
        vi, vj = idx[graph.i], idx[graph.j]
        bp = np.stack([vi, vi, vj, vj], axis=1)  # block row owner, (M, 4)
        bq = np.stack([vi, vj, vi, vj], axis=1)  # block column owner
        shape = (graph.n_edges, 4, 3, 3)
        rows = np.broadcast_to(bp[:, :, None, None] + a3[None, None, :, None], shape).ravel()
        cols = np.broadcast_to(bq[:, :, None, None] + a3[None, None, None, :], shape).ravel()
        ok = np.broadcast_to(((bp >= 0) & (bq >= 0))[:, :, None, None], shape).ravel()
        # Priors add a 3x3 block on their pose's diagonal.
        prow, pcol = [], []
        for pr in self.priors:
            v = idx[pr.pose]
            if v >= 0:
                prow.append(np.repeat(v + a3, 3))
                pcol.append(np.tile(v + a3, 3))
        self._edge_sel = np.flatnonzero(ok)
        keys = cols[self._edge_sel] * n + rows[self._edge_sel]  # column-major: CSC order
        if prow:
            keys = np.concatenate([keys, np.concatenate(pcol) * n + np.concatenate(prow)])
        ukeys, self._slot = np.unique(keys, return_inverse=True)
        self._nnz = len(ukeys)
        indices = (ukeys % n).astype(np.int32) if n else np.zeros(0, np.int32)
        colcount = np.bincount(ukeys // n, minlength=n) if n else np.zeros(0, np.int64)
        self._indptr = np.concatenate([[0], np.cumsum(colcount)]).astype(np.int32)
        self._indices = indices
        self.pattern = sp.csc_matrix((np.ones(self._nnz), indices, self._indptr), shape=(n, n))

        # g entries: per edge 3 rows for i and 3 for j -> (M, 2, 3).
        vij = np.stack([vi, vj], axis=1)
        grow = vij[:, :, None] + a3
        gok = np.broadcast_to((vij >= 0)[:, :, None], grow.shape)
        self._g_sel = np.flatnonzero(gok.ravel())
        self._g_rows = grow.ravel()[self._g_sel]

    def linearize(self, poses: ArrayLike) -> tuple[Array, Array, Array]:
        """Residuals e (M, 3) and Jacobian blocks A, B (M, 3, 3) at ``poses`` (N, 3)."""
        x = np.asarray(poses, dtype=float)
        xi, xj, z = x[self.graph.i], x[self.graph.j], self.graph.z
        e = self._fun(xi, xj, z)
        A, B = self._jac(xi, xj, z)
        return e, A, B

    def assemble(self, poses: ArrayLike) -> tuple[sp.csc_matrix, Array, float]:
        """H (csc, full symmetric), g (n,) and the cost F (priors included) at ``poses`` (N, 3)."""
        x = np.asarray(poses, dtype=float)
        e, A, B = self.linearize(x)
        Om = self.graph.info
        AtO = np.einsum("mki,mkl->mil", A, Om)  # A^T Omega, (M, 3, 3)
        BtO = np.einsum("mki,mkl->mil", B, Om)
        Hii, Hij, Hjj = AtO @ A, AtO @ B, BtO @ B
        blocks = np.stack([Hii, Hij, np.swapaxes(Hij, 1, 2), Hjj], axis=1)  # (M, 4, 3, 3)
        vals = blocks.reshape(-1)[self._edge_sel]
        gvals = np.stack([np.einsum("mij,mj->mi", AtO, e), np.einsum("mij,mj->mi", BtO, e)], axis=1)
        F = float(np.einsum("mi,mij,mj->", e, Om, e))
        g = np.bincount(self._g_rows, weights=gvals.reshape(-1)[self._g_sel], minlength=self.n)
        if self.priors:
            pvals, extra = [], 0.0
            for pr in self.priors:
                r = pr.residual(x)
                extra += float(r @ pr.info @ r)
                v = self.var[pr.pose]
                if v >= 0:
                    pvals.append(pr.info.reshape(-1))
                    g[v : v + 3] += pr.info @ r
            F += extra
            if pvals:
                vals = np.concatenate([vals, np.concatenate(pvals)])
        data = np.bincount(self._slot, weights=vals, minlength=self._nnz)
        H = sp.csc_matrix((data, self._indices, self._indptr), shape=(self.n, self.n))
        return H, g, F

    def cost(self, poses: ArrayLike) -> float:
        """F at ``poses`` with the priors, without assembling H."""
        x = np.asarray(poses, dtype=float)
        e = self._fun(x[self.graph.i], x[self.graph.j], self.graph.z)
        return float(np.einsum("mi,mij,mj->", e, self.graph.info, e)) + prior_cost(self.priors, x)


def normal_equations(
    graph: PoseGraph,
    poses: ArrayLike | None = None,
    *,
    fixed: Sequence[int] = (0,),
    priors: Sequence[Prior] = (),
    error: str = "lesson",
) -> tuple[sp.csc_matrix, Array, float]:
    """Vectorized H, g and F in one call (see :class:`NormalEquations`; same results as the loop)."""
    x = graph.poses if poses is None else poses
    return NormalEquations(graph, fixed, priors, error).assemble(x)
