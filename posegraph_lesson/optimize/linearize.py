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

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ..core import se2
from ..core.graph import PoseGraph

Array = NDArray[np.float64]
ErrorFn = Callable[[Array, Array, Array], Array]
JacobianFn = Callable[[Array, Array, Array], tuple[Array, Array]]


def error_model(error: str = "lesson", update: str = "additive") -> tuple[ErrorFn, JacobianFn]:
    """The residual function and its Jacobians for an error definition and an update rule.

    Parameters
    ----------
    error : {"lesson", "logmap"}
        ``"lesson"``: the lesson's between-error (:func:`se2.between_error`, g2o's EDGE_SE2).
        ``"logmap"``: the SE(2) log-map of the relative error (GTSAM's BetweenFactor<Pose2>).
    update : {"additive", "manifold"}
        What the Jacobians differentiate with respect to: ``"additive"``, the global ``[x, y, theta]``
        of the lesson's ``x + dx``; ``"manifold"``, the local perturbation ``d`` of ``x ⊞ d = x ∘ Exp(d)``.
        This is the one place the local linearization lives: by the chain rule it is the global
        Jacobian times :func:`se2.retract_jacobian` of each end (written out for the lesson's error,
        :func:`se2.between_jacobians_local`).
    """
    if error == "lesson":
        fun, jac = se2.between_error, se2.between_jacobians
        if update == "manifold":
            return fun, se2.between_jacobians_local
    elif error == "logmap":
        fun, jac = se2.logmap_error, se2.logmap_jacobians
    else:
        raise ValueError(f"unknown error definition {error!r}; use 'lesson' or 'logmap'")
    if update == "additive":
        return fun, jac
    if update != "manifold":
        raise ValueError(f"unknown update {update!r}; use 'additive' or 'manifold'")

    def local_jacobians(xi: Array, xj: Array, z: Array) -> tuple[Array, Array]:
        A, B = jac(xi, xj, z)
        return A @ se2.retract_jacobian(np.asarray(xi)[..., 2]), B @ se2.retract_jacobian(np.asarray(xj)[..., 2])

    return fun, local_jacobians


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


def apply_increment(
    poses: ArrayLike, dx: ArrayLike, fixed: Sequence[int] | ArrayLike = (), update: str = "additive"
) -> Array:
    """Apply the step ``dx`` (3 * free poses,) to the free poses; headings wrapped.

    ``update="additive"``: the lesson's ``x_k + dx_k``. ``update="manifold"``: ``x_k ⊞ dx_k =
    x_k ∘ Exp(dx_k)`` (:func:`se2.boxplus`), ``dx_k`` in the frame of pose k.
    Returns a new (N, 3) array; anchored poses are unchanged.
    """
    x = np.array(poses, dtype=float)
    idx = variable_index(len(x), fixed)
    free = idx >= 0
    step = np.asarray(dx, dtype=float).reshape(-1, 3)
    if update == "manifold":
        x[free] = se2.boxplus(x[free], step)
    elif update == "additive":
        x[free] += step
        x[:, 2] = se2.wrap(x[:, 2])
    else:
        raise ValueError(f"unknown update {update!r}; use 'additive' or 'manifold'")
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

    def jacobian(self, poses: Array, update: str = "additive") -> Array:
        """d residual / d step, (3, 3): the identity, or :func:`se2.retract_jacobian` for a manifold step."""
        if update == "manifold":
            return se2.retract_jacobian(float(poses[self.pose][2]))
        return np.eye(3)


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
    update: str = "additive",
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
    update : {"additive", "manifold"}
        The Jacobians' parameterization (:func:`error_model`); a prior's Jacobian follows it.

    Returns
    -------
    H : csr_matrix, shape (n, n), n = 3 * free poses
    g : ndarray, shape (n,)
    F : float
        Cost at ``poses``, priors included.
    """
    x = graph.poses if poses is None else np.asarray(poses, dtype=float)
    fun, jac = error_model(error, update)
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
            Jp = pr.jacobian(x, update)
            g[s] += Jp.T @ pr.info @ r
            H[s, s] = H[s, s] + sp.lil_matrix(Jp.T @ pr.info @ Jp)
    return H.tocsr(), g, F


class UpperPattern(NamedTuple):
    """Where H's upper triangle (with the diagonal) stores its entries, as CSC arrays.

    H is made of dense 3x3 blocks: one on the diagonal per free pose, and one above the diagonal per
    pair of free poses joined by at least one edge. Block column ``Q`` (the pose of rank ``Q``) holds
    its ``above[Q]`` off-diagonal blocks first, by row, then the upper part of its diagonal block, so
    scalar column ``3 Q + b`` stores ``3 above[Q] + b + 1`` entries.

    Attributes
    ----------
    indptr : ndarray of int32, shape (n + 1,)
    indices : ndarray of int32, shape (nnz,)
        Row of each stored entry.
    block_slots : ndarray of int64, shape (K, 3, 3)
        Data position of entry ``(a, b)`` of each of the K off-diagonal blocks.
    diagonal_block_slots : ndarray of int64, shape (N_free, 3, 3)
        Data position of entry ``(a, b)`` of each diagonal block; ``nnz`` (a spare slot) for ``a > b``.
    """

    indptr: NDArray[np.int32]
    indices: NDArray[np.int32]
    block_slots: NDArray[np.int64]
    diagonal_block_slots: NDArray[np.int64]


def _off_diagonal_blocks(
    rank_i: NDArray[np.int64], rank_j: NDArray[np.int64], n_free: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """The distinct blocks above H's diagonal that the edges fill, and each edge's block.

    Parameters
    ----------
    rank_i, rank_j : ndarray of int, shape (M,)
        Rank of each edge's end among the free poses, -1 for an anchored one.

    Returns
    -------
    block_row, block_col : ndarray of int, shape (K,)
        Pose ranks of each block (``block_row < block_col``), sorted by column, then row.
    edge_block : ndarray of int, shape (M,)
        Index of each edge's block, -1 when an end is anchored.
    """
    both_free = (rank_i >= 0) & (rank_j >= 0)
    lo, hi = np.minimum(rank_i, rank_j), np.maximum(rank_i, rank_j)
    keys = hi[both_free] * max(n_free, 1) + lo[both_free]  # column-major order of the blocks
    unique_keys, which = np.unique(keys, return_inverse=True)
    edge_block = np.full(len(rank_i), -1, np.int64)
    edge_block[both_free] = which.reshape(-1)
    return unique_keys % max(n_free, 1), unique_keys // max(n_free, 1), edge_block


def _upper_pattern(block_row: NDArray[np.int64], block_col: NDArray[np.int64], n_free: int) -> UpperPattern:
    """The CSC layout of H's upper triangle from its off-diagonal blocks (see :class:`UpperPattern`)."""
    a, b = np.arange(3)[:, None], np.arange(3)[None, :]  # entry (a, b) of a block
    above = np.bincount(block_col, minlength=n_free)  # off-diagonal blocks per block column
    column_nnz = 3 * above[:, None] + np.arange(1, 4)  # (N_free, 3): entries of scalar columns 3Q + b
    indptr = np.concatenate([[0], np.cumsum(column_nnz.reshape(-1))]).astype(np.int32)
    column_start = indptr[:-1].astype(np.int64).reshape(n_free, 3)  # (N_free, 3): start of column 3Q + b
    first_of_column = np.concatenate([[0], np.cumsum(above)])[:-1]
    rank_in_column = np.arange(len(block_col)) - first_of_column[block_col]
    block_slots = column_start[block_col][:, None, :] + 3 * rank_in_column[:, None, None] + a
    nnz = int(indptr[-1])
    diagonal = column_start[:, None, :] + 3 * above[:, None, None] + a
    diagonal_block_slots = np.where(a <= b, diagonal, nnz)
    indices = np.empty(nnz, np.int32)
    indices[block_slots.reshape(-1)] = np.broadcast_to(3 * block_row[:, None, None] + a, block_slots.shape).reshape(-1)
    upper = a <= b
    rows_of_diagonal = np.broadcast_to(3 * np.arange(n_free)[:, None, None] + a, diagonal.shape)
    indices[diagonal[:, upper].reshape(-1)] = rows_of_diagonal[:, upper].reshape(-1)
    return UpperPattern(indptr, indices, block_slots.astype(np.int64), diagonal_block_slots.astype(np.int64))


def _edge_entry_slots(
    pattern: UpperPattern, rank_i: NDArray[np.int64], rank_j: NDArray[np.int64], edge_block: NDArray[np.int64], nnz: int
) -> NDArray[np.int64]:
    """Data slot of each of the 36 entries of every edge's ``J^T Omega J``, shape (M * 36,).

    The edge block ``[[Hii, Hij], [Hji, Hjj]]`` is taken row-major, ``(s_r, a, s_c, b)`` with
    ``s in {i, j}``. Entries that H's upper triangle does not store (the lower triangle, anchored
    poses) go to the spare slot ``nnz``, which the assembly cuts off.
    """
    spare = np.full((1, 3, 3), nnz, np.int64)
    diagonal = np.concatenate([pattern.diagonal_block_slots, spare])  # row -1 -> spare
    off = np.concatenate([pattern.block_slots, spare])[edge_block]  # edge_block -1 -> spare
    ii, jj = diagonal[rank_i], diagonal[rank_j]
    ij = np.where((rank_i < rank_j)[:, None, None], off, nnz)  # rows of pose i above columns of pose j
    ji = np.where((rank_j < rank_i)[:, None, None], off, nnz)
    blocks = np.stack([np.stack([ii, ij], 1), np.stack([ji, jj], 1)], 1)  # (M, s_r, s_c, a, b)
    return blocks.transpose(0, 1, 3, 2, 4).reshape(-1)


class NormalEquations:
    """Vectorized assembly of H and g, with the sparsity pattern of H computed once per graph.

    The graph's structure (which poses each edge joins, which are anchored, which carry a prior)
    fixes where H has nonzeros; only the values change between iterations. The constructor lays
    out H's upper triangle (:class:`UpperPattern`) and, for each of the 36 entries of every edge's
    6x6 block ``J^T Omega J`` (``J = [A B]``, 3x6), the slot of the data array it adds into.
    :meth:`assemble` then fills the upper triangle with one ``np.bincount`` and no Python loop over
    edges; the full symmetric H is a gather from it.

    Parameters
    ----------
    graph : PoseGraph
    fixed : sequence of int
        Row indices of anchored poses (left out of the state vector).
    priors : sequence of Prior
    error : {"lesson", "logmap"}
    update : {"additive", "manifold"}
        The Jacobians' parameterization (:func:`error_model`); a prior's Jacobian follows it.

    Attributes
    ----------
    n : int
        Size of the state vector (3 * free poses).
    var : ndarray of int, shape (N,)
        First state index of each pose, -1 if anchored (:func:`variable_index`).
    upper_pattern : csc_matrix, shape (n, n)
        The pattern of the upper triangle with the diagonal (values are ones).
    upper_diagonal_slots : ndarray of int, shape (n,)
        Positions of H's diagonal in the data of the upper triangle (``assemble(..., upper=True)``);
        :attr:`diagonal_slots` are those in the full H's data.
    """

    def __init__(
        self,
        graph: PoseGraph,
        fixed: Sequence[int] = (0,),
        priors: Sequence[Prior] = (),
        error: str = "lesson",
        update: str = "additive",
    ) -> None:
        self.graph = graph
        self.fixed = np.asarray(fixed, dtype=np.int64)
        self.priors = list(priors)
        self.error = error
        self.update = update
        self._fun, self._jac = error_model(error, update)
        self.var = variable_index(graph.n_poses, self.fixed)
        self.n = n = 3 * int((self.var >= 0).sum())
        rank = np.where(self.var >= 0, self.var // 3, -1)  # rank of each pose among the free ones
        rank_i, rank_j = rank[graph.i], rank[graph.j]
        block_row, block_col, edge_block = _off_diagonal_blocks(rank_i, rank_j, n // 3)
        self._upper = _upper_pattern(block_row, block_col, n // 3)
        self._nnz = nnz = int(self._upper.indptr[-1])
        self.upper_pattern = sp.csc_matrix((np.ones(nnz), self._upper.indices, self._upper.indptr), shape=(n, n))
        self.upper_diagonal_slots = self._upper.indptr[1:].astype(np.int64) - 1  # the last entry of each column
        self._prior_rows = [int(self.var[pr.pose]) for pr in self.priors]
        prior_slots = [self._upper.diagonal_block_slots[rank[pr.pose]].reshape(-1)
                       for pr in self.priors if rank[pr.pose] >= 0]
        self._slots = np.concatenate([_edge_entry_slots(self._upper, rank_i, rank_j, edge_block, nnz)] + prior_slots)
        # g: 3 rows for pose i and 3 for pose j per edge, (M * 6,); anchored rows go to a spare row n.
        ends = np.stack([self.var[graph.i], self.var[graph.j]], axis=1)[:, :, None]
        self._g_rows = np.where(ends >= 0, ends + np.arange(3), n).reshape(-1)

    @functools.cached_property
    def diagonal_slots(self) -> NDArray[np.int64]:
        """Positions of H's diagonal (n,) in the data of the full H (what :meth:`assemble` returns by default)."""
        _, indices, indptr = self._full_layout
        column = np.repeat(np.arange(self.n), np.diff(indptr))
        return np.flatnonzero(indices == column).astype(np.int64)

    @functools.cached_property
    def _full_layout(self) -> tuple[NDArray[np.int64], NDArray[np.int32], NDArray[np.int32]]:
        """The full H's CSC arrays: for each entry, its source in the upper data; indices; indptr."""
        position = sp.csc_matrix((np.arange(1.0, self._nnz + 1), self._upper.indices, self._upper.indptr),
                                 shape=(self.n, self.n))
        full = sp.csc_matrix(position + sp.triu(position, k=1).T)  # disjoint supports: nothing adds up
        full.sort_indices()
        return full.data.astype(np.int64) - 1, full.indices, full.indptr

    @property
    def pattern(self) -> sp.csc_matrix:
        """The sparsity pattern of the full H (values are ones), shape (n, n)."""
        source, indices, indptr = self._full_layout
        return sp.csc_matrix((np.ones(len(source)), indices, indptr), shape=(self.n, self.n))

    def residuals(self, poses: ArrayLike) -> Array:
        """Edge residuals ``e_ij``, shape (M, 3), at ``poses`` (N, 3)."""
        x = np.asarray(poses, dtype=float)
        return self._fun(x[self.graph.i], x[self.graph.j], self.graph.z)

    def _checked_residuals(self, poses: Array, residuals: ArrayLike | None) -> Array:
        if residuals is None:
            return self.residuals(poses)
        e = np.asarray(residuals, dtype=float)
        if e.shape != (self.graph.n_edges, 3):
            raise ValueError(f"residuals must have shape ({self.graph.n_edges}, 3), got {e.shape}")
        return e

    def _information(self, weights: ArrayLike | None) -> Array:
        """Each edge's Omega, scaled by its weight when weights (M,) are given (IRLS)."""
        if weights is None:
            return self.graph.info
        w = np.asarray(weights, dtype=float)
        if w.shape != (self.graph.n_edges,) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"weights must be {self.graph.n_edges} finite values >= 0, got shape {w.shape}")
        return self.graph.info * w[:, None, None]

    def linearize(self, poses: ArrayLike, residuals: ArrayLike | None = None) -> tuple[Array, Array, Array]:
        """Residuals e (M, 3) and Jacobian blocks A, B (M, 3, 3) at ``poses`` (N, 3).

        ``residuals``, when given, are the ones at these poses (from :meth:`residuals`) and are not
        computed again.
        """
        x = np.asarray(poses, dtype=float)
        e = self._checked_residuals(x, residuals)
        A, B = self._jac(x[self.graph.i], x[self.graph.j], self.graph.z)
        return e, A, B

    def cost(self, poses: ArrayLike, residuals: ArrayLike | None = None, *,
             weights: ArrayLike | None = None) -> float:
        """F at ``poses`` with the priors, without assembling H (``residuals``, ``weights``: see :meth:`assemble`)."""
        x = np.asarray(poses, dtype=float)
        e = self._checked_residuals(x, residuals)
        Oe = np.einsum("mij,mj->mi", self._information(weights), e)
        return float(np.einsum("mi,mi->", e, Oe)) + prior_cost(self.priors, x)

    def assemble(self, poses: ArrayLike, residuals: ArrayLike | None = None, *, weights: ArrayLike | None = None,
                 upper: bool = False) -> tuple[sp.csc_matrix, Array, float]:
        """H, g and the cost F (priors included) at ``poses`` (N, 3).

        Parameters
        ----------
        poses : array_like, shape (N, 3)
            The linearization point.
        residuals : array_like, shape (M, 3), optional
            The residuals at ``poses`` when already computed (:meth:`residuals`), e.g. by the cost of
            a trial step that is then accepted.
        weights : array_like, shape (M,), optional
            Per-edge factors ``w_ij >= 0``: each ``Omega_ij`` is replaced by ``w_ij Omega_ij`` in H, g
            and F (iteratively reweighted least squares). None (the default) costs nothing.
        upper : bool
            Return H as its upper triangle with the diagonal (pattern :attr:`upper_pattern`), which is
            what the Cholesky and LDL^T solvers read; by default the full symmetric matrix.

        Returns
        -------
        H : csc_matrix, shape (n, n)
        g : ndarray, shape (n,)
        F : float
        """
        x = np.asarray(poses, dtype=float)
        e, A, B = self.linearize(x, residuals)
        Om = self._information(weights)
        J = np.concatenate([A, B], axis=2)  # (M, 3, 6)
        JtO = np.swapaxes(J, 1, 2) @ Om  # J^T Omega, (M, 6, 3)
        values = [(JtO @ J).reshape(-1)]  # J^T Omega J = [[Hii, Hij], [Hji, Hjj]], one triangle is read
        Oe = np.einsum("mij,mj->mi", Om, e)
        F = float(np.einsum("mi,mi->", e, Oe))
        g_values = np.einsum("mki,mk->mi", J, Oe)  # J^T Omega e, (M, 6)
        g = np.bincount(self._g_rows, weights=g_values.reshape(-1), minlength=self.n + 1)[: self.n]
        for pr, v in zip(self.priors, self._prior_rows, strict=True):
            r = pr.residual(x)
            F += float(r @ pr.info @ r)
            if v >= 0:
                Jp = pr.jacobian(x, self.update)
                values.append((Jp.T @ pr.info @ Jp).reshape(-1))
                g[v : v + 3] += Jp.T @ pr.info @ r
        vals = values[0] if len(values) == 1 else np.concatenate(values)
        data = np.bincount(self._slots, weights=vals, minlength=self._nnz + 1)[: self._nnz]
        if upper:
            return sp.csc_matrix((data, self._upper.indices, self._upper.indptr), shape=(self.n, self.n)), g, F
        return self._full(data), g, F

    def gradient(self, poses: ArrayLike, residuals: ArrayLike | None = None, *,
                 weights: ArrayLike | None = None) -> tuple[Array, float]:
        """g (n,) and F (priors included) at ``poses``, without H: :meth:`assemble`'s g and F for less work."""
        x = np.asarray(poses, dtype=float)
        e, A, B = self.linearize(x, residuals)
        Oe = np.einsum("mij,mj->mi", self._information(weights), e)
        F = float(np.einsum("mi,mi->", e, Oe))
        g_values = np.concatenate([np.einsum("mki,mk->mi", A, Oe), np.einsum("mki,mk->mi", B, Oe)], axis=1)
        g = np.bincount(self._g_rows, weights=g_values.reshape(-1), minlength=self.n + 1)[: self.n]
        for pr, v in zip(self.priors, self._prior_rows, strict=True):
            r = pr.residual(x)
            F += float(r @ pr.info @ r)
            if v >= 0:
                g[v : v + 3] += pr.jacobian(x, self.update).T @ pr.info @ r
        return g, F

    def _full(self, upper_data: Array) -> sp.csc_matrix:
        """The full symmetric H from the data of its upper triangle (one gather; H == H^T bit for bit)."""
        source, indices, indptr = self._full_layout
        return sp.csc_matrix((upper_data[source], indices, indptr), shape=(self.n, self.n))

    def assemble_upper(self, poses: ArrayLike, residuals: ArrayLike | None = None, *,
                       weights: ArrayLike | None = None) -> tuple[sp.csc_matrix, Array, float]:
        """``assemble(poses, ..., upper=True)``: H as its upper triangle with the diagonal."""
        return self.assemble(poses, residuals, weights=weights, upper=True)

    def full_from_upper(self, U: sp.csc_matrix) -> sp.csc_matrix:
        """The full symmetric H from :meth:`assemble`'s upper triangle ``U`` (pattern :attr:`pattern`)."""
        return self._full(np.asarray(U.data))


def normal_equations(
    graph: PoseGraph,
    poses: ArrayLike | None = None,
    *,
    fixed: Sequence[int] = (0,),
    priors: Sequence[Prior] = (),
    error: str = "lesson",
    update: str = "additive",
) -> tuple[sp.csc_matrix, Array, float]:
    """Vectorized H (full), g and F in one call (see :class:`NormalEquations`; same results as the loop)."""
    x = graph.poses if poses is None else poses
    return NormalEquations(graph, fixed, priors, error, update).assemble(x)
