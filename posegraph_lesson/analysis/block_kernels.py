r"""Compiled loops of a factored block (:mod:`posegraph_lesson.analysis.factor_block`): its tree and update matrices.

The work of a block is many small steps per pose (walk the elimination tree, gather a few 3x3 blocks of R,
multiply them): in NumPy each step is a call whose overhead outweighs its arithmetic. Numba compiles these
loops once (``cache=True`` keeps the machine code on disk for later sessions), on plain NumPy arrays:
integer arrays are int64 and every array is C-contiguous (the callers convert), so that one compiled
version serves every call.

In a postorder of a block's elimination tree the subtree ``T`` of a row o is the range ``first[o] .. o``, and
its update matrix on the separator A (m poses, 3m scalars) is

    U_o = F_AA(T) - R_TA^T R_TA,   u_o = f_A(T) - R_TA^T c_T,

with ``F(T)`` what was assembled into T's rows and reaches A: the A-end blocks of the measurements from T to A,
and the A parts of the orphans' update matrices that hung below T.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@numba.njit(cache=True)
def children_lists(parent: IntArray) -> tuple[IntArray, IntArray]:
    """Each node's children in increasing index, as ``(ptr, kids)``: node v's are ``kids[ptr[v]:ptr[v+1]]``.

    ``parent`` (n,), -1 for a root; returns shapes (n + 1,) and (number of non-roots,).
    """
    n = len(parent)
    ptr = np.zeros(n + 1, np.int64)
    for v in range(n):
        if parent[v] >= 0:
            ptr[parent[v] + 1] += 1
    for v in range(n):
        ptr[v + 1] += ptr[v]
    fill = ptr[:-1].copy()
    kids = np.empty(ptr[n], np.int64)
    for v in range(n):  # v increasing: each list comes out sorted
        p = parent[v]
        if p >= 0:
            kids[fill[p]] = v
            fill[p] += 1
    return ptr, kids


@numba.njit(cache=True)
def postorder(parent: IntArray) -> IntArray:
    """A postorder of the forest ``parent`` (n,) (-1: a root): roots and children in increasing index; (n,).

    Depth first with an explicit stack (a deep tree, such as a chain of odometry, would overflow recursion).
    """
    n = len(parent)
    ptr, kids = children_lists(parent)
    out = np.empty(n, np.int64)
    stack = np.empty(n, np.int64)  # the path from the current root
    nxt = np.empty(n, np.int64)  # the next child to visit of each node on the path
    k = 0
    for root in range(n):
        if parent[root] >= 0:
            continue
        depth = 0
        stack[0], nxt[0] = root, ptr[root]
        while depth >= 0:
            v = stack[depth]
            if nxt[depth] < ptr[v + 1]:
                child = kids[nxt[depth]]
                nxt[depth] += 1
                depth += 1
                stack[depth], nxt[depth] = child, ptr[child]
            else:
                out[k] = v
                k += 1
                depth -= 1
    return out[:k]


@numba.njit(cache=True)
def first_descendants(parent: IntArray) -> IntArray:
    """The first position of each position's subtree, ``parent`` (n,) given in postorder positions (-1: a root).

    In a postorder children come before their parent, so one pass in order accumulates the subtree sizes; (n,).
    """
    n = len(parent)
    size = np.ones(n, np.int64)
    for k in range(n):
        if parent[k] >= 0:
            size[parent[k]] += size[k]
    out = np.empty(n, np.int64)
    for k in range(n):
        out[k] = k - size[k] + 1
    return out


@numba.njit(cache=True)
def column_index(ip: IntArray, cols: IntArray, n: int) -> tuple[IntArray, IntArray, IntArray]:
    """R's nonzero blocks by column: ``(by, ptr, row_of)``, column j's entries ``by[ptr[j]:ptr[j+1]]`` in row order.

    ``ip`` (n + 1,) and ``cols`` (nb,) are the blocks by rows; ``row_of`` (nb,) is the row of each entry.
    """
    nb = len(cols)
    row_of = np.empty(nb, np.int64)
    ptr = np.zeros(n + 1, np.int64)
    for r in range(n):
        for t in range(ip[r], ip[r + 1]):
            row_of[t] = r
            ptr[cols[t] + 1] += 1
    for j in range(n):
        ptr[j + 1] += ptr[j]
    fill = ptr[:-1].copy()
    by = np.empty(nb, np.int64)
    for t in range(nb):  # entries in row order: each column's list comes out sorted by row
        by[fill[cols[t]]] = t
        fill[cols[t]] += 1
    return by, ptr, row_of


@numba.njit(cache=True)
def _subtree_entries(p: int, lo: int, sep_pos: IntArray, by: IntArray, ptr: IntArray,
                     row_of: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """R's blocks in the rows ``lo .. p`` and the separator's columns, grouped by row: ``(start, entry, s)``.

    Row ``lo + r``'s are ``entry[start[r]:start[r+1]]``, at separator index ``s`` (increasing within a row).
    """
    span = p - lo + 1
    start = np.zeros(span + 1, np.int64)
    for s in range(len(sep_pos)):
        j = sep_pos[s]
        for t in range(ptr[j], ptr[j + 1]):
            q = row_of[by[t]]
            if lo <= q <= p:
                start[q - lo + 1] += 1
    for r in range(span):
        start[r + 1] += start[r]
    fill = start[:-1].copy()
    entry = np.empty(start[span], np.int64)
    sidx = np.empty(start[span], np.int64)
    for s in range(len(sep_pos)):  # s increasing: sorted within each row
        j = sep_pos[s]
        for t in range(ptr[j], ptr[j + 1]):
            q = row_of[by[t]] - lo
            if 0 <= q < span:
                entry[fill[q]], sidx[fill[q]] = by[t], s
                fill[q] += 1
    return start, entry, sidx


@numba.njit(cache=True)
def _minus_gram(lo: int, start: IntArray, entry: IntArray, sidx: IntArray, data: Array, c: Array,
                m: int) -> tuple[Array, Array]:
    """``-R_TA^T R_TA`` (3m, 3m) and ``-R_TA^T c_T`` (3m,) from the entries of :func:`_subtree_entries`.

    Row by row over the pairs of its blocks (R_TA is sparse: a product of dense arrays would mostly add
    zeros); the upper block triangle, then mirrored.
    """
    U = np.zeros((3 * m, 3 * m))
    u = np.zeros(3 * m)
    for r in range(len(start) - 1):
        q3 = 3 * (lo + r)
        for x in range(start[r], start[r + 1]):
            ex, sx = entry[x], 3 * sidx[x]
            for i in range(3):
                u[sx + i] -= data[ex, 0, i] * c[q3] + data[ex, 1, i] * c[q3 + 1] + data[ex, 2, i] * c[q3 + 2]
            for y in range(x, start[r + 1]):
                ey, sy = entry[y], 3 * sidx[y]
                for i in range(3):
                    a0, a1, a2 = data[ex, 0, i], data[ex, 1, i], data[ex, 2, i]
                    for j in range(3):
                        U[sx + i, sy + j] -= a0 * data[ey, 0, j] + a1 * data[ey, 1, j] + a2 * data[ey, 2, j]
    for a in range(m):
        for b in range(a + 1, m):
            for i in range(3):
                for j in range(3):
                    U[3 * b + j, 3 * a + i] = U[3 * a + i, 3 * b + j]
    return U, u


@numba.njit(cache=True)
def update_matrix(p: int, lo: int, sep_pos: IntArray, by: IntArray, ptr: IntArray, row_of: IntArray, data: Array,
                  c: Array, edges: tuple, H: Array, b: Array, orphans: tuple) -> tuple[Array, Array]:
    """``U_o`` (3m, 3m) and ``u_o`` (3m,) of the row at block position ``p`` whose subtree starts at ``lo``.

    Parameters
    ----------
    sep_pos : ndarray of int, shape (m,)
        The block positions of o's separator, in the order of U's blocks.
    by, ptr, row_of : ndarray of int
        R's blocks by column (:func:`column_index`); ``data`` (nb, 3, 3) the blocks, ``c`` (3n,).
    edges : tuple of ndarray of int
        ``(edge_ids, lo, hi, hi_end)``, each (M',): the measurements with two free ends in the block, sorted by
        their earlier end's position ``lo`` (see :class:`~posegraph_lesson.analysis.factor_block.Block`).
    H, b : ndarray, shapes (M, 6, 6) and (M, 6)
        Every measurement's cached blocks.
    orphans : tuple of ndarray
        ``(owner, r, col, val, vowner, vr, vval)`` of :class:`~posegraph_lesson.analysis.factor_block.Orphans`.
    """
    m = len(sep_pos)
    start, entry, sidx = _subtree_entries(p, lo, sep_pos, by, ptr, row_of)
    U, u = _minus_gram(lo, start, entry, sidx, data, c, m)
    w = np.full(len(ptr), -1, np.int64)  # separator index of each block position (-1: not in A)
    for s in range(m):
        w[sep_pos[s]] = s
    edge_ids, e_lo, e_hi, hi_end = edges
    for t in range(np.searchsorted(e_lo, lo), np.searchsorted(e_lo, p + 1)):
        if e_hi[t] > p:  # from the subtree to above it: the later end is in A
            k, j, s = edge_ids[t], 3 * hi_end[t], 3 * w[e_hi[t]]
            for i in range(3):
                u[s + i] += b[k, j + i]
                for jj in range(3):
                    U[s + i, s + jj] += H[k, j + i, j + jj]
    owner, r, col, val, vowner, vr, vval = orphans
    for t in range(np.searchsorted(owner, lo), np.searchsorted(owner, p + 1)):
        sr, sc = w[r[t] // 3], w[col[t] // 3]
        if sr >= 0 and sc >= 0:
            U[3 * sr + r[t] % 3, 3 * sc + col[t] % 3] += val[t]
    for t in range(np.searchsorted(vowner, lo), np.searchsorted(vowner, p + 1)):
        sr = w[vr[t] // 3]
        if sr >= 0:
            u[3 * sr + vr[t] % 3] += vval[t]
    return U, u
