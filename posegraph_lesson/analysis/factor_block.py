r"""A block of the factor tree factored at once (a rebuild, or a dense top): its rows, and their update matrices.

When many rows are factored together (by one sparse Cholesky of the whole H, or one dense Cholesky of a top),
their update matrices are not formed: most are never needed. A row's update matrix is needed when it becomes
an orphan, hanging from a later top; it is then computed from the block's factor alone. In a postorder of the
block's elimination tree the subtree ``T`` of a row o is the range of positions ``first[o] .. o``, and

    U_o = F_AA(T) - R_TA^T R_TA,   u_o = f_A(T) - R_TA^T c_T   (A: o's separator),

where ``F(T)`` sums what was assembled into T's rows and reaches A: the A-end blocks of the measurements from T
to A, and the A parts of the update matrices of the orphans that hung below T when the block was factored
(unchanged as long as o is: a change below o re-eliminates o). That sum, the postorder and the subtrees' first
positions are loops over single poses and 3x3 blocks, compiled (:mod:`~posegraph_lesson.analysis.block_kernels`).

:func:`store_block` copies a block's rows into the tree from R's nonzero 3x3 blocks, row by row in the order
(block-sparse rows, the diagonal block first), with the vectorized products back-substitution uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from . import block_kernels
from .factor_tree import FactorTree

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def postorder(parent: IntArray) -> IntArray:
    """A postorder of the forest ``parent`` (-1: root), children in increasing index; shape (n,)."""
    return block_kernels.postorder(np.ascontiguousarray(parent, np.int64))


def first_descendants(parent: IntArray) -> IntArray:
    """In a postorder with ``parent`` positions (-1: root), the first position of each position's subtree."""
    return block_kernels.first_descendants(np.ascontiguousarray(parent, np.int64))


@dataclass
class Orphans:
    """The update matrices a block's rows were assembled from, as scalar entries at block positions.

    ``owner`` is the block position each orphan hangs from (sorted); ``r, col, val`` the entries of U and
    ``vr, vval`` those of u, with ``owner``/``vowner`` per entry.
    """

    owner: IntArray
    r: IntArray
    col: IntArray
    val: Array
    vowner: IntArray
    vr: IntArray
    vval: Array

    @classmethod
    def none(cls) -> Orphans:
        z = np.zeros(0, np.int64)
        return cls(z, z, z, np.zeros(0), z, z, np.zeros(0))


@dataclass
class Block:
    """A factored block in postorder: R's nonzero blocks by rows, c, and what its update matrices need.

    Attributes
    ----------
    pos : ndarray of int, shape (N,)
        Block position of each pose (meaningful for the block's rows only).
    parent, first : ndarray of int, shape (n,)
        Parent position of each position (-1: a root) and the first position of its subtree.
    ip, cols, data : ndarray, shapes (n + 1,), (nb,), (nb, 3, 3)
        R's nonzero blocks: row p's are ``data[ip[p]:ip[p+1]]`` at block columns ``cols[...]``, diagonal first.
    c : ndarray, shape (3n,)
    edge_ids, lo, hi, hi_end : ndarray of int, shape (M',)
        The measurements with two free ends, their earlier and later end's positions (sorted by ``lo``), and
        which end (0 or 1) is the later one.
    orphans : Orphans
    """

    pos: IntArray
    parent: IntArray
    first: IntArray
    ip: IntArray
    cols: IntArray
    data: Array
    c: Array
    edge_ids: IntArray
    lo: IntArray
    hi: IntArray
    hi_end: IntArray
    orphans: Orphans
    _packed: tuple | None = None

    def _kernel_arrays(self) -> tuple:
        """The block's arrays as the update-matrix kernel takes them (int64, contiguous), with the column index.

        Made once, the first time an update matrix is asked for (most blocks never are).
        """
        if self._packed is None:
            ints = [np.ascontiguousarray(a, np.int64) for a in (self.ip, self.cols, self.first, self.pos)]
            ip, cols, first, pos = ints
            by, ptr, row_of = block_kernels.column_index(ip, cols, len(ip) - 1)
            edges = tuple(np.ascontiguousarray(a, np.int64) for a in (self.edge_ids, self.lo, self.hi, self.hi_end))
            o = self.orphans
            orphans = (*(np.ascontiguousarray(a, np.int64) for a in (o.owner, o.r, o.col)),
                       np.ascontiguousarray(o.val, np.float64),
                       *(np.ascontiguousarray(a, np.int64) for a in (o.vowner, o.vr)),
                       np.ascontiguousarray(o.vval, np.float64))
            self._packed = (first, pos, by, ptr, row_of, np.ascontiguousarray(self.data, np.float64),
                            np.ascontiguousarray(self.c, np.float64), edges, orphans)
        return self._packed

    def row(self, v: int) -> Array:
        """Row v of R over its structure (3, 3 len(struct(v)))."""
        p = int(self.pos[v])
        return self.data[self.ip[p] : self.ip[p + 1]].transpose(1, 0, 2).reshape(3, -1)

    def update_matrix(self, tree: FactorTree, o: int) -> tuple[Array, Array]:
        """``U_o`` (3m, 3m) and ``u_o`` (3m,) on o's separator (m poses, in ``struct[o][1:]``'s order)."""
        first, pos, by, ptr, row_of, data, c, edges, orphans = self._kernel_arrays()
        p = int(pos[o])
        sep_pos = pos[tree.struct[o][1:]]
        return block_kernels.update_matrix(p, int(first[p]), sep_pos, by, ptr, row_of, data, c, edges,
                                           tree.H, tree.b, orphans)


def edge_arrays(tree: FactorTree, edges: IntArray, pos: IntArray) -> tuple[IntArray, ...]:
    """``(edge_ids, lo, hi, hi_end)`` of the measurements with two free ends, sorted by ``lo`` (see :class:`Block`)."""
    e = tree.ends[edges]
    both = (e >= 0).all(1)
    at = pos[e[both]]
    lo_hi = np.sort(at, axis=1)
    by_lo = np.argsort(lo_hi[:, 0], kind="stable")
    return edges[both][by_lo], lo_hi[by_lo, 0], lo_hi[by_lo, 1], (at[:, 1] > at[:, 0]).astype(np.int64)[by_lo]


@numba.njit(cache=True)
def _inverse_upper3(R: Array) -> Array:
    """The inverse of an upper triangular 3x3 block (a diagonal block of R), in closed form."""
    a, b, c, d, e, f = R[0, 0], R[0, 1], R[0, 2], R[1, 1], R[1, 2], R[2, 2]
    out = np.zeros((3, 3))
    out[0, 0], out[1, 1], out[2, 2] = 1.0 / a, 1.0 / d, 1.0 / f
    out[0, 1] = -b / (a * d)
    out[1, 2] = -e / (d * f)
    out[0, 2] = (b * e - c * d) / (a * d * f)
    return out


@numba.njit(cache=True)
def _back_products(ip: IntArray, cols: IntArray, data: Array, c: Array, order: IntArray,
                   N: int) -> tuple[Array, IntArray]:
    """Each row's ``[-R_vv^-1 R_vA | R_vv^-1 c_v 0 0]`` as pool entries (3 nb, 3), and their flat positions (3 nb,).

    Row i's entries are ``3 ip[i] .. 3 ip[i+1]``: its off-diagonal blocks in order, then the constant's block.
    """
    n = len(ip) - 1
    K, at = np.zeros((3 * ip[n], 3)), np.empty(3 * ip[n], np.int64)
    for i in range(n):
        D = _inverse_upper3(data[ip[i]])  # R_vv^-1
        for k in range(ip[i] + 1, ip[i + 1]):
            e = 3 * (k - 1)  # the diagonal block's slot moves last: block k sits one slot earlier
            for j in range(3):  # column j of -R_vv^-1 R_vk
                for r in range(3):
                    K[e + j, r] = -(D[r, 0] * data[k, 0, j] + D[r, 1] * data[k, 1, j] + D[r, 2] * data[k, 2, j])
                at[e + j] = 3 * order[cols[k]] + j
        e = 3 * (ip[i + 1] - 1)
        for r in range(3):
            K[e, r] = D[r, 0] * c[3 * i] + D[r, 1] * c[3 * i + 1] + D[r, 2] * c[3 * i + 2]
        for j in range(3):
            at[e + j] = 3 * N + j
    return K, at


def store_block(tree: FactorTree, order: IntArray, ip: IntArray, cols: IntArray, data: Array, c: Array,
                edges: IntArray, orphans: Orphans) -> Block:
    """Copy the block's rows into the tree (ranks already set, ``order`` a postorder) and return the block.

    ``ip, cols, data``: R's nonzero 3x3 blocks by rows (see :class:`Block`); ``c`` (3n,); ``edges`` the
    measurements assembled into the block. Each row gets its structure, parent, children and the product
    ``[-R_vv^-1 R_vA | k_v 0 0]`` of its back-substitution.
    """
    n, N, nb = len(order), len(tree.rank), len(cols)
    starts = ip[:-1]
    tree.back.set_rows(order, *_back_products(ip, cols, data, c, order, N), 3 * ip)
    parent = np.where(np.diff(ip) > 1, cols[np.minimum(starts + 1, nb - 1)], -1)
    pos = np.full(N, -1, np.int64)
    pos[order] = np.arange(n)
    block = Block(pos, parent, first_descendants(parent), ip, cols, data, c, *edge_arrays(tree, edges, pos),
                  orphans)
    p_ids = np.where(parent >= 0, order[np.maximum(parent, 0)], -1)
    tree.parent[order] = p_ids
    struct, R, U, u, owner, children = tree.struct, tree.R, tree.U, tree.u, tree.block, tree.children
    blocks_of = order[cols]
    for v, a, b, p in zip(order.tolist(), ip[:-1].tolist(), ip[1:].tolist(), p_ids.tolist(), strict=True):
        struct[v] = blocks_of[a:b]
        R[v] = U[v] = u[v] = None
        owner[v] = block
        if p >= 0:
            children[p].add(v)
    return block
