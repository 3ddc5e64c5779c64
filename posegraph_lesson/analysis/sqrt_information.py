r"""Square-root information: the whitened Jacobian and its QR factorization.

Gauss-Newton's normal equations square the problem: ``H = J^T Omega J``. Write each information matrix as
``Omega = L L^T`` (Cholesky) and whiten the rows, ``J_w = L^T J``, ``r_w = L^T e``; then

    F = |r_w|^2,   H = J_w^T J_w,   g = J_w^T r_w,   kappa(H) = kappa(J_w)^2,

and the step solves the least-squares problem ``min |J_w dx + r_w|`` directly: with ``J_w P = Q R``
(P a column ordering), ``R (P^T dx) = -(Q^T r_w)[:n]``. Since ``R^T R = P^T H P``, R is the Cholesky
factor of H in the same ordering, up to the signs of its rows, but it is computed from J_w without
ever forming H, so it sees the condition number of J_w, not its square (Dellaert & Kaess, Square Root SAM).

Sparse QR comes from SuiteSparseQR through the optional ``pyspqr`` package; without it, dense QR
(:func:`scipy.linalg.qr`), fine for a few hundred poses.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ..optimize.gauge import gauge_fix
from ..optimize.linearize import error_model, variable_index
from ..optimize.problem import problem_at
from ..optimize.robust import irls_weights

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Column orderings :func:`qr_factor` accepts (SuiteSparseQR's names; dense QR takes "natural" or an array).
ORDERINGS = ("natural", "colamd", "amd", "metis")


def sparse_qr_available() -> bool:
    """True when the optional ``pyspqr`` (SuiteSparseQR) package can be imported."""
    try:
        import pyspqr  # noqa: F401
    except ImportError:
        return False
    return True


def whiten(info: ArrayLike) -> Array:
    """``Omega^{1/2} = L^T`` with ``Omega = L L^T`` (Cholesky), shape (..., 3, 3): ``e^T Omega e = |L^T e|^2``.

    Raises
    ------
    ValueError
        When an information matrix is not positive definite.
    """
    try:
        L = np.linalg.cholesky(np.asarray(info, dtype=float))
    except np.linalg.LinAlgError:
        raise ValueError("an information matrix is not positive definite: it has no square root") from None
    return np.swapaxes(L, -1, -2)


@dataclass
class WhitenedSystem:
    """The whitened least-squares problem at a linearization point.

    Attributes
    ----------
    J : csc_matrix, shape (m, n)
        ``Omega^{1/2} J`` stacked over edges (3 rows each, in edge order), then the priors (3 rows each).
    r : ndarray, shape (m,)
        ``Omega^{1/2} e``, the whitened residuals: ``F = r @ r``.
    index : ndarray of int, shape (N,)
        First column of each pose, -1 for anchored poses.
    """

    J: sp.csc_matrix
    r: Array
    index: IntArray


def whitened_system(source: object, poses: ArrayLike | None = None, **options) -> WhitenedSystem:
    """``J_w = Omega^{1/2} J`` and ``r_w = Omega^{1/2} e`` at ``poses``.

    ``source`` is a solver's result (its problem, at its optimum unless ``poses`` is given), a
    :class:`~posegraph_lesson.optimize.problem.Problem` with ``poses``, or a graph with the solvers' problem
    keywords (``gauge``, ``anchor``, ``prior_info``, ``error``, ``update``; poses default ``graph.poses``):
    see :func:`~posegraph_lesson.optimize.problem.problem_at`. ``J_w^T J_w`` and ``J_w^T r_w`` are the H and
    g of :class:`linearize.NormalEquations`. A robust problem's edges are whitened with their IRLS weights
    at ``poses`` (``Omega_k`` scaled by ``rho'(s_k)``), so ``J_w^T J_w`` is the H its covariances use.
    """
    problem, x = problem_at(source, poses, **options)
    graph = problem.graph
    fixed, priors = gauge_fix(problem, x, require=problem.gauge != "none")
    fun, jac = error_model(problem.error, problem.update)
    index = variable_index(graph.n_poses, fixed)
    e = fun(x[graph.i], x[graph.j], graph.z)
    A, B = jac(x[graph.i], x[graph.j], graph.z)
    W = whiten(graph.info)
    if problem.kernel is not None:  # sqrt(w_k) Omega_k^{1/2}: its square is the IRLS information w_k Omega_k
        W = W * np.sqrt(irls_weights(problem, np.einsum("mi,mij,mj->m", e, graph.info, e)))[:, None, None]
    blocks = [(W @ A, graph.i), (W @ B, graph.j)]
    residuals = [np.einsum("mij,mj->mi", W, e).reshape(-1)]
    row0 = 3 * graph.n_edges
    if priors:
        Wp = whiten(np.stack([p.info for p in priors]))
        Jp = np.stack([p.jacobian(x, problem.update) for p in priors])
        rp = np.stack([p.residual(x) for p in priors])
        residuals.append(np.einsum("mij,mj->mi", Wp, rp).reshape(-1))
    rows, cols, vals = [], [], []
    a3 = np.arange(3)
    for Jb, ends in blocks:
        ok = index[ends] >= 0
        r = 3 * np.flatnonzero(ok)[:, None, None] + a3[None, :, None]
        c = index[ends][ok][:, None, None] + a3[None, None, :]
        rows.append(np.broadcast_to(r, (len(r), 3, 3)).reshape(-1))
        cols.append(np.broadcast_to(c, (len(c), 3, 3)).reshape(-1))
        vals.append(Jb[ok].reshape(-1))
    for k, p in enumerate(priors):
        if index[p.pose] >= 0:
            rows.append(np.repeat(row0 + 3 * k + a3, 3))
            cols.append(np.tile(index[p.pose] + a3, 3))
            vals.append((Wp[k] @ Jp[k]).reshape(-1))
    m, n = row0 + 3 * len(priors), 3 * int((index >= 0).sum())
    J = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, n))
    return WhitenedSystem(J, np.concatenate(residuals), index)


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level writes to stdout (SuiteSparseQR prints its matrices' statistics)."""
    try:
        fd = os.dup(1)
    except OSError:  # no file descriptor 1 to redirect
        yield
        return
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(fd, 1)
            os.close(fd)


@dataclass
class QRFactor:
    """``J[:, perm] = Q R`` (R: n x n upper triangular), and ``Q^T`` applied to a right-hand side.

    Attributes
    ----------
    R : csc_matrix, shape (n, n)
    perm : ndarray of int, shape (n,)
        Column ordering: column k of R belongs to unknown ``perm[k]``.
    method : str
        ``"spqr"`` (SuiteSparseQR) or ``"dense"``.
    """

    R: sp.csc_matrix
    perm: IntArray
    method: str
    _qt: object = None

    def solve(self, r: ArrayLike) -> Array:
        """The least-squares step ``dx = argmin |J dx + r|``, shape (n,), from R alone and ``Q^T r``."""
        n = self.R.shape[0]
        qtr = np.asarray(self._qt(np.asarray(r, dtype=float)))[:n]
        y = sp.linalg.spsolve_triangular(self.R.tocsr(), -qtr, lower=False)
        dx = np.empty(n)
        dx[self.perm] = y
        return dx


def _ordering(name: str) -> str:
    if name not in ORDERINGS:
        raise ValueError(f"unknown ordering {name!r}; use one of {', '.join(map(repr, ORDERINGS))}")
    return name.upper()


def qr_factor(J: sp.spmatrix | ArrayLike, ordering: str = "colamd", method: str = "auto") -> QRFactor:
    """QR factorization of a whitened Jacobian ``J`` (m, n), m >= n, with a fill-reducing column ordering.

    Parameters
    ----------
    J : sparse or dense, shape (m, n)
    ordering : {"natural", "colamd", "amd", "metis"}
        The column ordering (SuiteSparseQR's). Dense QR supports only ``"natural"``.
    method : {"auto", "spqr", "dense"}
        ``"auto"``: SuiteSparseQR when ``pyspqr`` is installed, else dense QR.

    Returns
    -------
    QRFactor

    Raises
    ------
    ValueError
        Unknown ordering or method, dense QR asked for a fill-reducing ordering, or J rank deficient.
    """
    Js = sp.csc_matrix(J)
    m, n = Js.shape
    if m < n:
        raise ValueError(f"J has {m} rows and {n} columns: fewer measurements than unknowns (fix the gauge)")
    name = _ordering(ordering)
    if method == "auto":
        method = "spqr" if sparse_qr_available() else "dense"
    if method == "spqr":
        import pyspqr

        with _quiet_stdout():
            Q, R, E = pyspqr.qr(Js, ordering=name)
        perm = np.asarray(getattr(E, "permutation", np.arange(n)), dtype=np.int64)
        R = sp.csc_matrix(R)[:n, :]
        qt = Q.rmatvec if hasattr(Q, "rmatvec") else Q.T.matvec
    elif method == "dense":
        if name != "NATURAL":
            raise ValueError("dense QR keeps the natural column order; install pyspqr for fill-reducing orderings")
        Qd, Rd = sla.qr(Js.toarray(), mode="economic")
        perm = np.arange(n, dtype=np.int64)
        R = sp.csc_matrix(np.triu(Rd))
        qt = Qd.T.__matmul__
    else:
        raise ValueError(f"unknown method {method!r}; use 'auto', 'spqr' or 'dense'")
    if np.any(np.abs(R.diagonal()) <= 1e-300):
        raise ValueError("R has a zero on its diagonal: J is rank deficient (is the gauge fixed?)")
    return QRFactor(R.tocsc(), perm, method, qt)


def same_up_to_row_signs(R: ArrayLike, L_T: ArrayLike) -> Array:
    """``R`` with its rows' signs flipped so that its diagonal is positive (to compare with a Cholesky factor)."""
    Rd = R.toarray() if sp.issparse(R) else np.asarray(R, dtype=float)
    s = np.sign(np.diag(Rd))
    s[s == 0] = 1.0
    return s[:, None] * Rd


def factor_nonzeros(H: sp.spmatrix, perm: ArrayLike | None = None) -> int:
    """Structural nonzeros of the Cholesky factor of ``H[perm][:, perm]``: an upper bound on those of R from QR.

    For a Jacobian of full column rank, R's pattern is contained in the Cholesky factor's pattern of
    ``P^T J^T J P`` (George and Heath), and equals it when ``J P`` has the strong Hall property (Coleman,
    Edenbrandt and Gilbert). The pattern is found here by symbolic elimination along the elimination tree:
    column j of the factor holds the nonzeros of ``H[j:, j]`` and those of its children's columns. No
    arithmetic, so the count is the same on every machine.

    Parameters
    ----------
    H : sparse, shape (n, n)
        The (symmetric) pattern of ``J^T J``.
    perm : array_like of int, shape (n,), optional
        Elimination order (default natural).

    Returns
    -------
    int
        Nonzeros of the upper triangular factor, diagonal included.
    """
    A = sp.csc_matrix(H, copy=True)
    A.data = np.ones_like(A.data)  # the stored pattern, whatever the values (an entry that rounds to 0 still counts)
    n = A.shape[0]
    if perm is not None:
        p = np.asarray(perm, dtype=np.int64)
        A = A[p][:, p].tocsc()
    A = (A + A.T).tocsc()
    struct: list[set[int]] = [set() for _ in range(n)]
    total = 0
    for j in range(n):
        rows = A.indices[A.indptr[j] : A.indptr[j + 1]]
        s = struct[j]
        s.update(int(r) for r in rows if r > j)
        total += len(s) + 1
        if s:
            parent = min(s)
            s.discard(parent)
            struct[parent] |= s
            s.add(parent)
        struct[j] = set()  # no longer needed: keeps memory at the frontier
    return total
