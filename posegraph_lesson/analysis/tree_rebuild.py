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
later from the rebuild's factor alone (:meth:`Snapshot.update_matrix`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from ..optimize.hessian_layout import edge_layout
from .constrained_ordering import constrained_order
from .factor_tree import _A3, FactorTree, _scalar

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def cholesky_method() -> str:
    """The sparse Cholesky a rebuild uses here: ``"cholmod"`` (cvxopt installed) or ``"superlu"``."""
    try:
        import cvxopt.cholmod  # noqa: F401
    except ImportError:
        return "superlu"
    return "cholmod"


def cholesky_lower(U: sp.csc_matrix) -> sp.csc_matrix:
    """L with ``L L^T = H`` in the natural order, from H's upper triangle U (n, n, CSC, sorted)."""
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
    L.eliminate_zeros()  # CHOLMOD's supernodes store explicit zeros: keep the true structure
    return L


def _postorder(parent: IntArray) -> IntArray:
    """A postorder of the forest ``parent`` (-1: root), children in increasing index; shape (n,)."""
    n = len(parent)
    kids: list[list[int]] = [[] for _ in range(n)]
    for v, p in enumerate(parent.tolist()):
        if p >= 0:
            kids[p].append(v)
    out: list[int] = []
    for root in np.flatnonzero(parent < 0).tolist():
        stack = [(root, 0)]
        while stack:
            v, i = stack.pop()
            if i < len(kids[v]):
                stack.append((v, i + 1))
                stack.append((kids[v][i], 0))
            else:
                out.append(v)
    return np.asarray(out, np.int64)


def _assemble(tree: FactorTree, edges: IntArray, pos: IntArray, n: int) -> tuple[sp.csc_matrix, Array]:
    """H's upper triangle (3n, 3n) and b (3n,) from the factors' cached blocks, poses at block ``pos``."""
    e = tree.ends[edges]
    at = np.where(e >= 0, pos[np.maximum(e, 0)], -1)
    layout = edge_layout(at[:, 0], at[:, 1], n)
    return layout.hessian(tree.H[edges]), layout.vector(tree.b[edges])


@dataclass
class Snapshot:
    """A factored block (a rebuild, or a dense top) in its postorder, for update matrices computed on demand.

    Attributes
    ----------
    pos : ndarray of int, shape (N,)
        Block position of each pose in the block's order (meaningful for its rows only).
    first : ndarray of int, shape (n,)
        First position of each position's subtree (the subtree is ``first[p] .. p``).
    R : csc_matrix or ndarray, shape (3n, 3n)
        The block's rows of R in its order (sparse for a rebuild, dense for a top).
    c : ndarray, shape (3n,)
    edge_ids, lo, hi : ndarray of int, shape (M',)
        The block's measurements with two free ends, their earlier and later end's positions, sorted by ``lo``.
    hi_end : ndarray of int, shape (M',)
        Which end (0 or 1) is the later one.
    orphans, orphan_at : list of int, ndarray of int
        The rows below the block that pass it their update matrices, and the position each hangs from (sorted).
    """

    pos: IntArray
    first: IntArray
    R: sp.csc_matrix | Array
    c: Array
    edge_ids: IntArray
    lo: IntArray
    hi: IntArray
    hi_end: IntArray
    orphans: list[int] = field(default_factory=list)
    orphan_at: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))

    def _rows(self, lo: int, p: int, s: IntArray) -> tuple[Array, Array]:
        """``R[T, s]`` and ``c[T]`` over the rows ``T`` of positions ``lo .. p`` (only rows with a nonzero in s)."""
        if isinstance(self.R, np.ndarray):
            return self.R[3 * lo : 3 * p + 3][:, s], self.c[3 * lo : 3 * p + 3]
        ip, ind = self.R.indptr, self.R.indices
        starts, lens = ip[s], ip[s + 1] - ip[s]
        shift = np.repeat(starts - np.cumsum(lens) + lens, lens)
        at = shift + np.arange(len(shift))  # every stored entry of the columns s
        rows, col = ind[at], np.repeat(np.arange(len(s)), lens)
        keep = (rows >= 3 * lo) & (rows < 3 * p + 3)
        rows, col, vals = rows[keep], col[keep], self.R.data[at[keep]]
        used, row = np.unique(rows, return_inverse=True)
        X = np.zeros((len(used), len(s)))
        X[row, col] = vals
        return X, self.c[used]

    def update_matrix(self, tree: FactorTree, o: int) -> tuple[Array, Array]:
        r"""``U_o, u_o`` of a row untouched since the block was factored: what its subtree T passes to its separator A.

        ``U_o = F_AA(T) - R_TA^T R_TA`` and ``u_o = f_A(T) - R_TA^T c_T``, where ``F(T)`` sums what was assembled
        into T's rows: the A-end blocks of the measurements from T to A and the A parts of the update matrices of
        the orphans hanging below T (unchanged while o is).
        """
        p = int(self.pos[o])
        lo = int(self.first[p])
        sep = tree.struct[o][1:]
        X, cT = self._rows(lo, p, _scalar(self.pos[sep]))
        U = -(X.T @ X)
        u = -(X.T @ cT)
        where = tree._where
        where[sep] = np.arange(len(sep))
        a, b = np.searchsorted(self.lo, [lo, p + 1])  # the measurements whose earlier end is in the subtree ...
        cross = a + np.flatnonzero(self.hi[a:b] > p)  # ... and whose later end is above it (in the separator)
        if len(cross):
            k, j = self.edge_ids[cross], self.hi_end[cross]
            blocks = tree.H[k].reshape(-1, 2, 3, 2, 3)[np.arange(len(k)), j, :, j, :]
            s = 3 * where[tree.ends[k, j]][:, None] + _A3  # (m, 3) rows of U each block adds to
            np.add.at(U, (s[:, :, None], s[:, None, :]), blocks)
            np.add.at(u, s, tree.b[k].reshape(-1, 2, 3)[np.arange(len(k)), j])
        a, b = np.searchsorted(self.orphan_at, [lo, p + 1])
        if a < b:
            mark = tree._mark
            mark[sep] = True
            for q in self.orphans[a:b]:
                sq = tree.struct[q][1:]
                inside = np.flatnonzero(mark[sq])
                src, dst = _scalar(inside), _scalar(where[sq[inside]])
                U[np.ix_(dst, dst)] += tree.U[q][np.ix_(src, src)]
                u[dst] += tree.u[q][src]
            mark[sep] = False
        return U, u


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
    L = cholesky_lower(U)
    Rb = sp.bsr_matrix(L.T.tocsr(), blocksize=(3, 3))
    Rb.sort_indices()
    has_parent = np.diff(Rb.indptr) > 1
    parent = np.where(has_parent, Rb.indices[np.minimum(Rb.indptr[:-1] + 1, len(Rb.indices) - 1)], -1)
    post = _postorder(parent.astype(np.int64))
    if not np.array_equal(post, np.arange(n)):
        sc = _scalar(post)
        L = L[sc][:, sc].tocsc()
        b = b[sc]
        order = order[post]
        pos[order] = np.arange(n)
        Rb = sp.bsr_matrix(L.T.tocsr(), blocksize=(3, 3))
        Rb.sort_indices()
    R = L.T.tocsr()
    c = spla.spsolve_triangular(L.tocsr(), b, lower=True)
    lo_hi = np.sort(pos[e[both]], axis=1)
    hi_end = (pos[e[both, 1]] > pos[e[both, 0]]).astype(np.int64)
    by_lo = np.argsort(lo_hi[:, 0], kind="stable")
    block = Snapshot(pos, np.zeros(0, np.int64), L.T.tocsc(), c, edges[both][by_lo], lo_hi[by_lo, 0],
                     lo_hi[by_lo, 1], hi_end[by_lo])
    _store(tree, order, Rb, c, block)
    block.first = _first_descendants(tree.parent, order, pos)
    tree._assign(edges)
    tree.delta[order] = spla.spsolve_triangular(R, c, lower=False).reshape(-1, 3)
    return cholesky_method()


def _store(tree: FactorTree, order: IntArray, Rb: sp.bsr_matrix, c: Array, block: Snapshot) -> None:
    """Copy R's block rows (postorder ``order``) into the tree: structure, values, parents, children."""
    n = len(order)
    tree.rank[:] = -1
    tree.rank[order] = tree.next_rank + np.arange(n)
    tree.next_rank += n
    tree.parent[:] = -1
    for v in order.tolist():
        tree.children[v] = set()
        tree.assigned[v] = []
    ip, blocks, data = Rb.indptr, order[Rb.indices], Rb.data
    diag_inv = np.linalg.inv(data[ip[:-1]])  # R_vv^-1 of every row, (n, 3, 3)
    k_all = np.einsum("nij,nj->ni", diag_inv, c.reshape(-1, 3))
    t3, sentinel = tree._t3, len(tree.rank)
    for k, v in enumerate(order.tolist()):
        lo, hi = ip[k], ip[k + 1]
        tree.struct[v] = struct = blocks[lo:hi]
        tree.R[v] = row = data[lo:hi].transpose(1, 0, 2).reshape(3, -1)
        tree.c[v] = c[3 * k : 3 * k + 3]
        Kk = np.zeros((3, row.shape[1]))
        Kk[:, :-3] = -(diag_inv[k] @ row[:, 3:])
        Kk[:, -3] = k_all[k]
        tree.Kk[v], tree.at[v] = Kk, t3[np.append(struct[1:], sentinel)].reshape(-1)
        tree.U[v] = tree.u[v] = None
        tree.block[v] = block
        if hi - lo > 1:
            p = int(struct[1])
            tree.parent[v] = p
            tree.children[p].add(v)


def _first_descendants(parent: IntArray, order: IntArray, pos: IntArray) -> IntArray:
    """In a postorder, the first position of each position's subtree, shape (n,)."""
    n = len(order)
    size = np.ones(n, np.int64)
    ppos = np.where(parent[order] >= 0, pos[np.maximum(parent[order], 0)], -1)
    for k in range(n):  # children come before their parent in a postorder
        if ppos[k] >= 0:
            size[ppos[k]] += size[k]
    return np.arange(n) - size + 1
