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
    builds the CSC pattern of H (full and upper triangle; the diagonal is always stored) and, for
    each of the 36 entries of every edge's 6x6 block ``J^T Omega J`` (``J = [A B]``, shape 3x6), the
    slot of H's data array it adds into. :meth:`assemble` then fills H with one ``np.bincount`` and
    no Python loop over edges; entries that belong to an anchored pose (or, for the upper triangle,
    to the lower one) go to a spare slot past the end that is cut off.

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
        The sparsity pattern of H (values are ones), both triangles.
    upper_pattern : csc_matrix, shape (n, n)
        The pattern of the upper triangle with the diagonal (what a Cholesky/LDL^T factorization reads).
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
        self._build_pattern(graph, idx)
        # g entries: per edge 3 rows for i and 3 for j, (M, 6); anchored rows go to a spare slot n.
        vij = np.stack([idx[graph.i], idx[graph.j]], axis=1)[:, :, None]  # (M, 2, 1)
        self._g_rows = np.where(vij >= 0, vij + np.arange(3), n).reshape(-1)
        self._cache: tuple[Array, Array] | None = None  # (poses, residuals) of the last cost() call

    def _build_pattern(self, graph: PoseGraph, idx: NDArray[np.int64]) -> None:
        """CSC patterns of H (full and upper) and the slot of every edge/prior entry, from the pose graph.

        H is made of dense 3x3 blocks, one per pair of free poses joined by an edge (and one on the
        diagonal per free pose), so the pattern is found at the pose level (one sort of ~4M block
        keys, not 36M entry keys) and expanded: block column Q with ``nb`` blocks gives scalar columns
        ``3Q + b`` with ``3 nb`` rows each; in the upper triangle, ``3 (nb_up - 1)`` rows from the blocks
        above the diagonal plus ``b + 1`` from the diagonal block.
        """
        nf = self.n // 3
        a3 = np.arange(3)
        pose = np.where(idx >= 0, idx // 3, -1)  # free rank of each pose, -1 if anchored
        pi, pj = pose[graph.i], pose[graph.j]
        # The 4 blocks of each edge, (s_r, s_c) in {i, j}^2: block row P and block column Q, (M, 2, 2).
        P = np.stack([np.stack([pi, pi], 1), np.stack([pj, pj], 1)], 1)
        Q = np.stack([np.stack([pi, pj], 1), np.stack([pi, pj], 1)], 1)
        ok = (P >= 0) & (Q >= 0)
        prior_pose = np.array([pose[pr.pose] for pr in self.priors], dtype=np.int64)
        self._prior_rows = [int(idx[pr.pose]) for pr in self.priors]
        diag = np.arange(nf, dtype=np.int64)
        bkeys = np.where(ok, Q.astype(np.int64) * nf + P, -1).reshape(-1)
        ub, binv = np.unique(np.concatenate([bkeys, diag * (nf + 1)]), return_inverse=True)
        binv = binv.reshape(-1)[: bkeys.size]
        if bkeys.size and not ok.all():  # key -1 (blocks of anchored poses) sorts first: drop it
            ub, binv = ub[1:], binv - 1
        bP, bQ = (ub % nf, ub // nf) if nf else (ub, ub)
        nb = np.bincount(bQ, minlength=nf)  # blocks per block column
        bstart = np.concatenate([[0], np.cumsum(nb)])[:-1]
        rank = np.arange(len(ub)) - bstart[bQ]  # position of each block within its column

        # Per block k: entry (3P + a, 3Q + b) sits at fbase[k] + a + fstride[k] b in the full data.
        K = len(ub)
        fbase = 9 * bstart[bQ] + 3 * rank
        fstride = 3 * nb[bQ]
        nnz = 9 * K
        a_, b_ = a3[None, :, None], a3[None, None, :]
        self._nnz = nnz
        self._indptr = np.concatenate([[0], np.cumsum(np.repeat(3 * nb, 3))]).astype(np.int32)

        def full_positions() -> NDArray[np.int64]:
            return (fbase[:, None, None] + a_ + fstride[:, None, None] * b_).reshape(-1)  # (K*9,), (a, b) order

        def full_indices() -> NDArray[np.int32]:
            indices = np.empty(nnz, np.int32)
            indices[self._fpos] = np.broadcast_to(3 * bP[:, None, None] + a_, (K, 3, 3)).reshape(-1)
            return indices

        def full_pattern() -> sp.csc_matrix:
            return sp.csc_matrix((np.ones(nnz), self._indices, self._indptr), shape=(self.n, self.n))

        # Upper pattern. In block column Q the off = nbu - 1 blocks above the diagonal come first (rows
        # sorted), then the diagonal block's rows a <= b: column 3Q + b starts at
        # ubase[Q] + 3 off b + b (b + 1) / 2, and entry (3P + a, 3Q + b) sits at
        # ustart[k] + a + 3 off b + b (b + 1) / 2 with ustart = column start + 3 rank (P < Q) or + 3 off (P = Q).
        nbu = np.bincount(bQ[bP <= bQ], minlength=nf)
        off = nbu - 1
        col0 = np.concatenate([[0], np.cumsum(9 * off + 6)])[:-1]
        kind = np.sign(bQ - bP)  # 1 above the diagonal, 0 on it, -1 below
        ustart = col0[bQ] + np.where(kind > 0, 3 * rank, 3 * off[bQ])
        ustride = 3 * off[bQ]
        tri = b_ * (b_ + 1) // 2
        upos = ustart[:, None, None] + a_ + ustride[:, None, None] * b_ + tri  # (K, 3, 3)
        uok = (kind[:, None, None] > 0) | ((kind[:, None, None] == 0) & (a_ <= b_))
        nnz_up = int((9 * off + 6).sum())
        up_indices = np.empty(nnz_up, np.int32)
        up_indices[upos[uok]] = np.broadcast_to(3 * bP[:, None, None] + a_, (K, 3, 3))[uok]
        self._nnz_up, self._up_indices = nnz_up, up_indices
        up_counts = np.stack([3 * off + 1, 3 * off + 2, 3 * off + 3], 1).reshape(-1)
        self._up_indptr = np.concatenate([[0], np.cumsum(up_counts)]).astype(np.int32)
        self.upper_pattern = sp.csc_matrix((np.ones(nnz_up), up_indices, self._up_indptr), shape=(self.n, self.n))

        #: Positions of the diagonal in the data arrays of :meth:`assemble` / :meth:`assemble_upper` output.
        kd = np.searchsorted(ub, diag * (nf + 1))
        self.diagonal_slots = (fbase[kd][:, None] + a3 + fstride[kd][:, None] * a3).reshape(-1)
        self.upper_diagonal_slots = self._up_indptr[1:].astype(np.int64) - 1  # last entry of each upper column

        # Slots of the 36 entries of every edge's 6x6 block (row-major: (s_r, a, s_c, b)), (M*36,), in
        # the upper data; entries of anchored poses and of the lower triangle go to the spare slot.
        # An edge's block (s_r, s_c) is block kb of H (K, a spare all-cut-off block, for anchored poses):
        # its 9 slots are that block's, gathered in one go, (M, 2, 2, 3, 3) -> (M, s_r, a, s_c, b).
        M = graph.n_edges
        kb = np.where(ok, binv.reshape(M, 2, 2), K)
        spare = np.full((1, 3, 3), nnz_up, np.int64)
        up_blocks = np.concatenate([np.where(uok, upos, nnz_up), spare])  # (K + 1, 3, 3)
        e_up = up_blocks[kb].transpose(0, 1, 3, 2, 4).reshape(-1)
        # Priors: a 3x3 block on their pose's diagonal (9 values each, row-major (a, b)).
        pk = np.searchsorted(ub, prior_pose[prior_pose >= 0] * (nf + 1))
        self._up_slot = np.concatenate([e_up] + [up_blocks[k].reshape(-1) for k in pk]).astype(np.int64)

        def full_slots() -> NDArray[np.int64]:
            # The same for the full data (both triangles): built on first use, the fast path never needs it.
            full_blocks = np.concatenate([self._fpos.reshape(K, 3, 3), np.full((1, 3, 3), nnz, np.int64)])
            fslot = full_blocks[kb].transpose(0, 1, 3, 2, 4).reshape(-1)
            return np.concatenate([fslot] + [full_blocks[k].reshape(-1) for k in pk]).astype(np.int64)

        def full_from_up() -> NDArray[np.int64]:
            # Where each full entry reads its value in the upper data: itself above the diagonal, the
            # entry (b, a) below the diagonal of a diagonal block, entry (b, a) of the mirror block (Q, P)
            # below the diagonal.
            mirror = np.searchsorted(ub, np.maximum(bP, bQ) * nf + np.minimum(bP, bQ)) if nf else ub
            src = np.where(uok, upos, 0)
            lo = np.broadcast_to(kind[:, None, None] < 0, (K, 3, 3))
            src = np.where(lo, np.swapaxes(upos[mirror], 1, 2), src)
            dg = np.broadcast_to((kind == 0)[:, None, None], (K, 3, 3)) & ~uok
            src = np.where(dg, np.swapaxes(upos, 1, 2), src)
            out = np.empty(nnz, np.int64)
            out[self._fpos] = src.reshape(-1)
            return out

        # The full H's index arrays are built on first use: the fast (upper-triangle) path never needs them.
        self._lazy = {
            "_fpos": full_positions, "_indices": full_indices, "pattern": full_pattern,
            "_slot": full_slots, "_full_from_up": full_from_up,
        }

    def __getattr__(self, name: str):
        # Lazily built index arrays of the full H (see _build_pattern); called only for missing attributes.
        lazy = self.__dict__.get("_lazy")
        if lazy is not None and name in lazy:
            value = lazy.pop(name)()
            setattr(self, name, value)
            return value
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def linearize(self, poses: ArrayLike) -> tuple[Array, Array, Array]:
        """Residuals e (M, 3) and Jacobian blocks A, B (M, 3, 3) at ``poses`` (N, 3)."""
        x = np.asarray(poses, dtype=float)
        xi, xj, z = x[self.graph.i], x[self.graph.j], self.graph.z
        c = self._cache
        if c is not None and c[0].shape == x.shape and np.array_equal(c[0], x):
            e = c[1]  # residuals already computed by cost() at these very poses
            self._cache = None  # used once: the caller owns e now
        else:
            e = self._fun(xi, xj, z)
        A, B = self._jac(xi, xj, z)
        return e, A, B

    def _values(
        self, poses: ArrayLike, symmetrize: bool = True, weights: Array | None = None
    ) -> tuple[Array, Array, float]:
        """Per-entry values (36 M + 9 P,) of H in slot order, g (n,) and F, priors included.

        ``symmetrize=False`` leaves each edge block ``J^T Omega J`` as computed (symmetric up to
        rounding): enough when only one triangle of it is read, as :meth:`assemble_upper` does.
        ``weights`` (M,) scales each edge's information (``w_k Omega_k``: IRLS for robust kernels).
        """
        x = np.asarray(poses, dtype=float)
        e, A, B = self.linearize(x)
        Om = self.graph.info if weights is None else self.graph.info * np.asarray(weights, dtype=float)[:, None, None]
        J = np.concatenate([A, B], axis=2)  # (M, 3, 6)
        JtO = np.swapaxes(J, 1, 2) @ Om  # J^T Omega, (M, 6, 3)
        blocks = JtO @ J  # J^T Omega J = [[Hii, Hij], [Hji, Hjj]], (M, 6, 6)
        if symmetrize:
            # Symmetric to the last bit, so H == H^T exactly (SuperLU's pivoting and fill follow those bits).
            blocks = 0.5 * (blocks + np.swapaxes(blocks, 1, 2))
        Oe = np.einsum("mij,mj->mi", Om, e)
        F = float(np.einsum("mi,mi->", e, Oe))
        gvals = np.einsum("mki,mk->mi", J, Oe)  # J^T Omega e, (M, 6)
        g = np.bincount(self._g_rows, weights=gvals.reshape(-1), minlength=self.n + 1)[: self.n]
        vals = blocks.reshape(-1)
        if self.priors:
            pvals = []
            for pr, v in zip(self.priors, self._prior_rows, strict=True):
                r = pr.residual(x)
                F += float(r @ pr.info @ r)
                if v >= 0:
                    pvals.append(np.asarray(pr.info, dtype=float).reshape(-1))
                    g[v : v + 3] += pr.info @ r
            if pvals:
                vals = np.concatenate([vals] + pvals)
        return vals, g, F

    def assemble(self, poses: ArrayLike, weights: Array | None = None) -> tuple[sp.csc_matrix, Array, float]:
        """H (csc, full symmetric), g (n,) and the cost F (priors included) at ``poses`` (N, 3).

        ``weights`` (M,), optional, scales each edge's information (F is then the weighted sum).
        """
        vals, g, F = self._values(poses, weights=weights)
        data = np.bincount(self._slot, weights=vals, minlength=self._nnz + 1)[: self._nnz]
        H = sp.csc_matrix((data, self._indices, self._indptr), shape=(self.n, self.n))
        return H, g, F

    def assemble_upper(self, poses: ArrayLike, weights: Array | None = None) -> tuple[sp.csc_matrix, Array, float]:
        """Like :meth:`assemble`, but H as its upper triangle with the diagonal (csc, pattern :attr:`upper_pattern`).

        Half the scatter work of the full H; what the Cholesky and LDL^T solvers of :mod:`posegraph_lesson.linalg` read.
        """
        vals, g, F = self._values(poses, symmetrize=False, weights=weights)
        data = np.bincount(self._up_slot, weights=vals, minlength=self._nnz_up + 1)[: self._nnz_up]
        U = sp.csc_matrix((data, self._up_indices, self._up_indptr), shape=(self.n, self.n))
        return U, g, F

    def full_from_upper(self, U: sp.csc_matrix) -> sp.csc_matrix:
        """The full symmetric H from :meth:`assemble_upper`'s U (one gather, same pattern as :attr:`pattern`)."""
        data = np.asarray(U.data)[self._full_from_up]
        return sp.csc_matrix((data, self._indices, self._indptr), shape=(self.n, self.n))

    def edge_costs(self, poses: ArrayLike) -> Array:
        """Per-edge ``e^T Omega e`` (M,) at ``poses``; the residuals are kept for the next assembly there."""
        x = np.asarray(poses, dtype=float)
        c = self._cache
        if c is not None and c[0].shape == x.shape and np.array_equal(c[0], x):
            e = c[1]
        else:
            e = self._fun(x[self.graph.i], x[self.graph.j], self.graph.z)
            self._cache = (x.copy(), e)  # LM assembles at this point next if the step is kept
        return np.einsum("mi,mij,mj->m", e, self.graph.info, e)

    def cost(self, poses: ArrayLike) -> float:
        """F at ``poses`` with the priors, without assembling H."""
        x = np.asarray(poses, dtype=float)
        return float(self.edge_costs(x).sum()) + prior_cost(self.priors, x)


def _indptr(col_of_entry: NDArray[np.int64], n: int) -> NDArray[np.int32]:
    """CSC column pointer (n + 1,) from the (sorted) column of each stored entry."""
    counts = np.bincount(col_of_entry, minlength=n) if n else np.zeros(0, np.int64)
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)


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
