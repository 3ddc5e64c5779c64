r"""Refactor the whole factor tree by one sparse Cholesky of ``H`` in a constrained order.

A rebuild relinearizes nothing by itself: it takes every measurement's cached ``J^T Omega J`` and
``-J^T Omega e`` (:class:`~posegraph_lesson.factor_tree.FactorTree`), assembles ``H`` and ``b`` in a
constrained minimum-degree order (the given recent poses last, :mod:`posegraph_lesson.constrained_ordering`),
and factors ``H = L L^T``: ``R = L^T`` is the square-root factor, the same as QR of the whitened Jacobian
would give up to the signs of its rows, at the cost of one sparse Cholesky. CHOLMOD (the ``fast`` extra's
cvxopt) factors in the given order; without it SciPy's SuperLU in the natural order of the permuted ``H``
(no pivoting: ``H`` is positive definite, so ``U = D L^T``).

The order is then replaced by a postorder of its elimination tree (same factor, rows and columns permuted),
in which every subtree is a contiguous range of rows. That is what lets an orphan's update matrix be computed
later from the rebuild's factor alone (:meth:`~posegraph_lesson.factor_block.Block.update_matrix`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from ..optimize.hessian_layout import edge_layout
from .constrained_ordering import constrained_order
from .factor_block import Orphans, postorder, store_block
from .factor_tree import FactorTree, _scalar

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def cholesky_method() -> str:
    """The sparse Cholesky a rebuild uses here: ``"cholmod"`` (cvxopt installed) or ``"superlu"``."""
    try:
        import cvxopt.cholmod  # noqa: F401
    except ImportError:
        return "superlu"
    return "cholmod"


def cholesky_lower(U: sp.csc_matrix, b: Array) -> tuple[sp.csc_matrix, Array, Array]:
    """L with ``L L^T = H`` in the natural order, from H's upper triangle U (n, n, CSC, sorted), and the solves.

    Returns ``(L, c, x)`` with ``L c = b`` and ``L^T x = c`` (so ``H x = b``), b of shape (n,).
    """
    n = U.shape[0]
    if cholesky_method() == "cholmod":
        import cvxopt
        import cvxopt.cholmod

        ints = np.asarray(cvxopt.matrix(0, (1, 1), "i")).dtype
        A = cvxopt.spmatrix(cvxopt.matrix(U.data), cvxopt.matrix(U.indices.astype(ints)),
                            cvxopt.matrix(np.repeat(np.arange(n), np.diff(U.indptr)).astype(ints)), (n, n))
        saved = dict(cvxopt.cholmod.options)
        cvxopt.cholmod.options.clear()
        cvxopt.cholmod.options.update({"supernodal": 2, "nmethods": 1, "postorder": False})
        try:
            F = cvxopt.cholmod.symbolic(A, p=cvxopt.matrix(np.arange(n, dtype=ints)), uplo="U")
            cvxopt.cholmod.numeric(A, F)
            c = cvxopt.matrix(np.asarray(b, float).copy())
            cvxopt.cholmod.solve(F, c, sys=4)  # L c = b
            x = cvxopt.matrix(c)
            cvxopt.cholmod.solve(F, x, sys=5)  # L^T x = c
            c, x = np.asarray(c).reshape(-1), np.asarray(x).reshape(-1)
        except ArithmeticError as exc:
            raise ValueError(f"H is not positive definite (pivot {exc}): some pose is undetermined") from None
        finally:
            cvxopt.cholmod.options.clear()
            cvxopt.cholmod.options.update(saved)
        L = cvxopt.cholmod.getfactor(F)
        L = sp.csc_matrix((np.asarray(L.V).reshape(-1), (np.asarray(L.I).reshape(-1), np.asarray(L.J).reshape(-1))),
                          shape=(n, n))
    else:
        full = (U + sp.triu(U, k=1).T).tocsc()
        lu = spla.splu(full, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        d = lu.U.diagonal()
        if np.any(d <= 0) or not np.all(np.isfinite(d)):
            raise ValueError("H is not positive definite: some pose is undetermined")
        L = sp.csc_matrix(lu.U.T @ sp.diags(1.0 / np.sqrt(d)))
        c = spla.spsolve_triangular(L.tocsr(), b, lower=True)
        x = spla.spsolve_triangular(L.T.tocsr(), c, lower=False)
    L.eliminate_zeros()  # CHOLMOD's supernodes store explicit zeros: keep the true structure
    return L, c, x


def _assemble(tree: FactorTree, edges: IntArray, pos: IntArray, n: int) -> tuple[sp.csc_matrix, Array]:
    """H's upper triangle (3n, 3n) and b (3n,) from the factors' cached blocks, poses at block ``pos``."""
    e = tree.ends[edges]
    at = np.where(e >= 0, pos[np.maximum(e, 0)], -1)
    layout = edge_layout(at[:, 0], at[:, 1], n)
    return layout.hessian(tree.H[edges]), layout.vector(tree.b[edges])


def rebuild(tree: FactorTree, nodes: IntArray, edges: IntArray, last: IntArray) -> str:
    """Refactor the tree over ``nodes`` with ``edges`` (cached blocks), ``last`` eliminated last; returns the method."""
    nodes, edges = np.asarray(nodes, np.int64), np.asarray(edges, np.int64)
    n, N = len(nodes), len(tree.rank)
    local = np.full(N, -1, np.int64)
    local[nodes] = np.arange(n)
    e = tree.ends[edges]
    both = (e >= 0).all(1)
    order = nodes[constrained_order(n, local[e[both, 0]], local[e[both, 1]], local[np.asarray(last, np.int64)])]
    pos = np.full(N, -1, np.int64)
    pos[order] = np.arange(n)
    U, b = _assemble(tree, edges, pos, n)
    L, c, x = cholesky_lower(U, b)
    Rb = sp.bsr_matrix(L.T.tocsr(), blocksize=(3, 3))
    Rb.sort_indices()
    has_parent = np.diff(Rb.indptr) > 1
    parent = np.where(has_parent, Rb.indices[np.minimum(Rb.indptr[:-1] + 1, len(Rb.indices) - 1)], -1)
    post = postorder(parent.astype(np.int64))
    if not np.array_equal(post, np.arange(n)):
        sc = _scalar(post)
        L = L[sc][:, sc].tocsc()  # the same factor, rows and columns permuted: so are c and x
        c, x = c[sc], x[sc]
        order = order[post]
        Rb = sp.bsr_matrix(L.T.tocsr(), blocksize=(3, 3))
        Rb.sort_indices()
    tree.rank[:] = -1
    tree.rank[order] = tree.next_rank + np.arange(n)
    tree.next_rank += n
    tree.parent[:] = -1
    for v in order.tolist():
        tree.children[v] = set()
        tree.assigned[v] = []
    store_block(tree, order, Rb.indptr.astype(np.int64), Rb.indices.astype(np.int64), Rb.data, c, edges,
                Orphans.none())
    tree._assign(edges)
    tree.delta[order] = x.reshape(-1, 3)
    return cholesky_method()
