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

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ..core import se2
from ..core.graph import PoseGraph
from .edge_terms import LessonTerms, edge_blocks, information_rows, weighted_residuals
from .hessian_layout import edge_layout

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
    step = np.asarray(dx, dtype=float).reshape(-1, 3)
    if update == "manifold":
        free = variable_index(len(x), fixed) >= 0
        x[free] = se2.boxplus(x[free], step)
    elif update == "additive":
        anchored = np.unique(np.asarray(fixed, dtype=np.int64))
        x += np.insert(step, anchored - np.arange(len(anchored)), 0.0, axis=0)  # zero rows at the anchored poses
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


class NormalEquations:
    """Vectorized assembly of H and g, with the sparsity pattern of H computed once per graph.

    The graph's structure (which poses each edge joins, which are anchored, which carry a prior)
    fixes where H has nonzeros; only the values change between iterations. The constructor lays
    out H's upper triangle and the slot of its data array that each entry of every edge's 6x6 block
    ``J^T Omega J`` adds into (:func:`~posegraph_lesson.optimize.hessian_layout.edge_layout`).
    :meth:`assemble` then fills the upper triangle with one ``np.bincount`` and no Python loop over
    edges; the full symmetric H is a gather from it. The per-edge terms are computed entry by entry
    (:mod:`~posegraph_lesson.optimize.edge_terms`): for the lesson's error with the additive update
    from the structure of its Jacobians, otherwise from the Jacobians and :func:`edge_blocks`.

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
        Positions of H's diagonal in the data of the upper triangle (``assemble(..., upper=True)``).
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
        self._lesson = LessonTerms(graph) if LessonTerms.applies(self._fun, self._jac) else None
        self._omega = information_rows(graph.info)
        self.var = variable_index(graph.n_poses, self.fixed)
        self.n = n = 3 * int((self.var >= 0).sum())
        rank = np.where(self.var >= 0, self.var // 3, -1)  # rank of each pose among the free ones
        self._layout = edge_layout(rank[graph.i], rank[graph.j], n // 3)
        pattern = self._layout.pattern
        self.upper_pattern = pattern.matrix(np.ones(pattern.nnz))
        self.upper_diagonal_slots = pattern.indptr[1:].astype(np.int64) - 1  # the last entry of each column
        self._prior_rows = [int(self.var[pr.pose]) for pr in self.priors]
        self._prior_slots = [pattern.diagonal_block_slots[:, :, v // 3].reshape(-1) if v >= 0 else None
                             for v in self._prior_rows]

    @functools.cached_property
    def _full_layout(self) -> tuple[NDArray[np.int64], NDArray[np.int32], NDArray[np.int32]]:
        """The full H's CSC arrays: for each entry, its source in the upper data; indices; indptr."""
        pattern = self._layout.pattern
        position = pattern.matrix(np.arange(1.0, pattern.nnz + 1))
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
        if self._lesson is not None:
            return self._lesson.residuals(x)
        return self._fun(x[self.graph.i], x[self.graph.j], self.graph.z)

    def _checked_residuals(self, poses: Array, residuals: ArrayLike | None) -> Array:
        if residuals is None:
            return self.residuals(poses)
        e = np.asarray(residuals, dtype=float)
        if e.shape != (self.graph.n_edges, 3):
            raise ValueError(f"residuals must have shape ({self.graph.n_edges}, 3), got {e.shape}")
        return e

    def _weights(self, weights: ArrayLike | None) -> Array | None:
        if weights is None:
            return None
        w = np.asarray(weights, dtype=float)
        if w.shape != (self.graph.n_edges,) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"weights must be {self.graph.n_edges} finite values >= 0, got shape {w.shape}")
        return w

    def linearize(self, poses: ArrayLike, residuals: ArrayLike | None = None) -> tuple[Array, Array, Array]:
        """Residuals e (M, 3) and Jacobian blocks A, B (M, 3, 3) at ``poses`` (N, 3).

        ``residuals``, when given, are the ones at these poses (from :meth:`residuals`) and are not
        computed again.
        """
        x = np.asarray(poses, dtype=float)
        e = self._checked_residuals(x, residuals)
        A, B = self._jac(x[self.graph.i], x[self.graph.j], self.graph.z)
        return e, A, B

    def edge_cost(self, poses: ArrayLike, residuals: ArrayLike | None = None, *,
                  weights: ArrayLike | None = None) -> float:
        """F of the edges alone at ``poses`` (``residuals``, ``weights``: see :meth:`assemble`)."""
        x = np.asarray(poses, dtype=float)
        e = self._checked_residuals(x, residuals)
        w = self._weights(weights)
        return weighted_residuals(self._omega if w is None else self._omega * w, e)[1]

    def cost(self, poses: ArrayLike, residuals: ArrayLike | None = None, *,
             weights: ArrayLike | None = None) -> float:
        """F at ``poses`` with the priors, without assembling H (``residuals``, ``weights``: see :meth:`assemble`)."""
        return self.edge_cost(poses, residuals, weights=weights) + prior_cost(self.priors, np.asarray(poses, float))

    def _edge_terms(self, x: Array, e: Array, w: Array | None, hessian: bool) -> tuple[Array | None, Array, float]:
        """The STORED entries of each ``J^T Omega J`` (21, M; None without ``hessian``), ``J^T Omega e`` (6, M), F."""
        O = self._omega if w is None else self._omega * w
        if self._lesson is not None:
            if hessian:
                return self._lesson.terms(x, e, O)
            return None, *self._lesson.gradient(x, e, O)
        _, A, B = self.linearize(x, e)
        if hessian:
            JtOJ, JtOe = edge_blocks(e, A, B, self.graph.info if w is None else self.graph.info * w[:, None, None])
            return self._layout.stored(JtOJ), JtOe.T, weighted_residuals(O, e)[1]
        Oe, F = weighted_residuals(O, e)
        return None, np.concatenate([np.einsum("mki,km->im", A, Oe), np.einsum("mki,km->im", B, Oe)]), F

    def _add_priors(self, x: Array, g: Array, data: Array | None) -> float:
        """Add the priors' terms to g (n,) and, if given, to H's upper data (nnz + 1,); their cost."""
        F = 0.0
        for pr, v, slots in zip(self.priors, self._prior_rows, self._prior_slots, strict=True):
            r = pr.residual(x)
            F += float(r @ pr.info @ r)
            if v >= 0:
                Jp = pr.jacobian(x, self.update)
                g[v : v + 3] += Jp.T @ pr.info @ r
                if data is not None:
                    np.add.at(data, slots, (Jp.T @ pr.info @ Jp).reshape(-1))  # a > b: the spare slot
        return F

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
        stored, vec, F = self._edge_terms(x, self._checked_residuals(x, residuals), self._weights(weights), True)
        g = self._layout.vector(vec.T)
        data = self._layout.hessian_data(stored)
        F += self._add_priors(x, g, data)
        data = data[: self._layout.pattern.nnz]
        return (self._layout.pattern.matrix(data) if upper else self._full(data)), g, F

    def gradient(self, poses: ArrayLike, residuals: ArrayLike | None = None, *,
                 weights: ArrayLike | None = None) -> tuple[Array, float]:
        """g (n,) and F (priors included) at ``poses``, without H: :meth:`assemble`'s g and F for less work."""
        x = np.asarray(poses, dtype=float)
        _, vec, F = self._edge_terms(x, self._checked_residuals(x, residuals), self._weights(weights), False)
        g = self._layout.vector(vec.T)
        return g, F + self._add_priors(x, g, None)

    def _full(self, upper_data: Array) -> sp.csc_matrix:
        """The full symmetric H from the data of its upper triangle (one gather; H == H^T bit for bit)."""
        source, indices, indptr = self._full_layout
        return sp.csc_matrix((upper_data[source], indices, indptr), shape=(self.n, self.n))

    def assemble_upper(self, poses: ArrayLike, residuals: ArrayLike | None = None, *,
                       weights: ArrayLike | None = None) -> tuple[sp.csc_matrix, Array, float]:
        """``assemble(poses, ..., upper=True)``: H as its upper triangle with the diagonal."""
        return self.assemble(poses, residuals, weights=weights, upper=True)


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
