r"""Re-eliminate the top of the factor tree at once: one dense Cholesky instead of one frontal matrix per row.

The top a change reaches is ancestor-closed, so the structure of each of its rows lies inside it: its part of
the normal equations is a small dense system. It is assembled with one scatter (the measurements assigned to
the top's rows and the new ones, plus the update matrices of the orphans hanging from it), in the top's
constrained order, and factored ``F = R^T R`` by one LAPACK Cholesky; ``c`` and the top's ``delta`` are two
triangular solves. Each row's structure is read from the block pattern of R (entries that are structurally zero
stay exactly zero in a dense Cholesky), its parent is its first off-diagonal block. The order is replaced by a
postorder of the top's elimination tree (the same factor, permuted), so that each subtree is a range of rows and
an update matrix can later be computed from this factor (:class:`~posegraph_lesson.factor_block.Block`).

For a few rows the per-row path of :class:`~posegraph_lesson.factor_tree.FactorTree` is cheaper (no LAPACK call
overhead); for more than a few, one dense factorization costs less than as many per-row calls with their Python
bookkeeping.
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from .back_substitution import solve_in_order
from .factor_block import Orphans, postorder, store_block
from .factor_tree import _A3, FactorTree, clique_entries

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def _orphan_entries(tree: FactorTree, pos: IntArray, orphans: list[int]) -> Orphans:
    """The orphans' update matrices as scalar entries at the top's positions ``pos`` (owners unsorted)."""
    if not orphans:
        return Orphans.none()
    seps = [tree.struct[q][1:] for q in orphans]
    sizes = 3 * np.array([len(a) for a in seps])
    sc = (3 * pos[np.concatenate(seps)][:, None] + _A3).reshape(-1)
    r, col = clique_entries(sc, sizes)  # each U's entries, row-major
    owner = pos[tree.parent[np.asarray(orphans)]]
    return Orphans(np.repeat(owner, sizes * sizes), r, col, np.concatenate([tree.U[q].reshape(-1) for q in orphans]),
                   np.repeat(owner, sizes), sc, np.concatenate([tree.u[q] for q in orphans]))


@numba.njit(cache=True)
def _scatter(n3: int, slot: IntArray, ends: IntArray, H: Array, b: Array, edges: IntArray, r: IntArray,
             col: IntArray, val: Array, vr: IntArray, vval: Array) -> tuple[Array, Array]:
    """``F`` (n3, n3) and ``f`` (n3,): the measurements ``edges`` at ``slot`` - 3 of their ends (an anchored end,
    slot 0, dropped), then the orphans' entries ``F[r, col] += val``, ``f[vr] += vval``."""
    F, f = np.zeros((n3, n3)), np.zeros(n3)
    for k in edges:
        s0, s1 = slot[ends[k, 0]] - 3, slot[ends[k, 1]] - 3  # slot[-1] = 0: an anchored end
        for a in range(6):
            sa = s0 if a < 3 else s1
            if sa < 0:
                continue
            ra = sa + a % 3
            f[ra] += b[k, a]
            for c in range(6):
                sc = s0 if c < 3 else s1
                if sc >= 0:
                    F[ra, sc + c % 3] += H[k, a, c]
    for t in range(len(r)):
        F[r[t], col[t]] += val[t]
    for t in range(len(vr)):
        f[vr[t]] += vval[t]
    return F, f


def _assemble(tree: FactorTree, order: IntArray, edges: IntArray, orph: Orphans) -> tuple[Array, Array]:
    """``F`` (3n, 3n) and ``f`` (3n,) of the top, poses at their positions in ``order``."""
    slot = tree._slot
    slot[order] = np.arange(3, 3 * len(order) + 3, 3)
    return _scatter(3 * len(order), slot, tree.ends, tree.H, tree.b, edges, orph.r, orph.col, orph.val, orph.vr,
                    orph.vval)


@numba.njit(cache=True)
def _block_rows(R: Array) -> tuple[IntArray, IntArray, Array, IntArray]:
    """R's nonzero 3x3 blocks by rows ``(ip, cols, data)`` and the parent position of each row (-1: a root).

    R (3n, 3n) is upper triangular: the blocks at and right of the diagonal are scanned.
    """
    n = R.shape[0] // 3
    nonzero = np.zeros((n, n), np.bool_)
    ip = np.zeros(n + 1, np.int64)
    for i in range(n):
        for j in range(i, n):
            for a in range(9):
                if R[3 * i + a // 3, 3 * j + a % 3] != 0.0:
                    nonzero[i, j] = True
                    ip[i + 1] += 1
                    break
    for i in range(n):
        ip[i + 1] += ip[i]
    cols, data = np.empty(ip[n], np.int64), np.empty((ip[n], 3, 3))
    parent = np.full(n, -1, np.int64)
    k = 0
    for i in range(n):
        for j in range(i, n):
            if nonzero[i, j]:
                cols[k] = j
                data[k] = R[3 * i : 3 * i + 3, 3 * j : 3 * j + 3]
                if k == ip[i] + 1:
                    parent[i] = j
                k += 1
    return ip, cols, data, parent


@numba.njit(cache=True)
def _permuted_blocks(ip: IntArray, cols: IntArray, data: Array,
                     post: IntArray) -> tuple[IntArray, IntArray, Array, IntArray]:
    """The block rows of ``P R P^T`` for the postorder ``post`` (n,) of R's elimination tree (still upper triangular:
    a row's blocks are its ancestors), as :func:`_block_rows` returns them."""
    n = len(post)
    new = np.empty(n, np.int64)
    for k in range(n):
        new[post[k]] = k
    ip2 = np.zeros(n + 1, np.int64)
    for k in range(n):
        ip2[k + 1] = ip2[k] + ip[post[k] + 1] - ip[post[k]]
    cols2, data2 = np.empty(len(cols), np.int64), np.empty_like(data)
    parent = np.full(n, -1, np.int64)
    for k in range(n):
        a, m = ip[post[k]], ip[post[k] + 1] - ip[post[k]]
        keys = new[cols[a : a + m]]
        by = np.argsort(keys)
        for t in range(m):
            cols2[ip2[k] + t] = keys[by[t]]
            data2[ip2[k] + t] = data[a + by[t]]
        if m > 1:
            parent[k] = cols2[ip2[k] + 1]
    return ip2, cols2, data2, parent


def factor_top(tree: FactorTree, order: IntArray, edges: IntArray, orphans: list[int]) -> IntArray:
    """Factor the top ``order`` (ranks, assignments and orphans' parents already set) and solve its ``delta``.

    Stores every row (structure, parent, back-substitution product, the block for its update matrix) and returns
    the top's order after the postorder permutation (ranks renumbered to it).
    """
    n, N = len(order), len(tree.rank)
    pos = np.full(N, -1, np.int64)
    pos[order] = np.arange(n)
    orph = _orphan_entries(tree, pos, orphans)
    F, f = _assemble(tree, order, edges, orph)
    try:
        R = sla.cholesky(F, lower=False, check_finite=False)
    except np.linalg.LinAlgError:  # the per-row path names the pose that is not determined, or succeeds
        for v in order.tolist():
            tree._eliminate(v)
        b = tree.back
        solve_in_order(tree._flat, b.K, b.at, b.off, b.width, np.ascontiguousarray(order[::-1]))
        return order
    c = sla.solve_triangular(R, f, trans="T", check_finite=False)
    x = sla.solve_triangular(R, c, check_finite=False)
    ip, cols, data, parent = _block_rows(R)
    post = postorder(parent)
    if not np.array_equal(post, np.arange(n)):  # the same factor with rows and columns permuted
        sc = (3 * post[:, None] + _A3).reshape(-1)
        c, x, order = c[sc], x[sc], order[post]
        new3 = np.empty(3 * n, np.int64)
        new3[sc] = np.arange(3 * n)
        orph = Orphans(orph.owner, new3[orph.r], new3[orph.col], orph.val, orph.vowner, new3[orph.vr], orph.vval)
        ip, cols, data, parent = _permuted_blocks(ip, cols, data, post)
    tree.rank[order] = np.sort(tree.rank[order])
    tree.delta[order] = x.reshape(n, 3)
    pos[order] = np.arange(n)
    if len(orphans):
        owner = pos[tree.parent[np.asarray(orphans)]]
        sizes = 3 * np.array([len(tree.struct[q]) - 1 for q in orphans])
        by = np.argsort(np.repeat(owner, sizes * sizes), kind="stable")
        vby = np.argsort(np.repeat(owner, sizes), kind="stable")
        orph = Orphans(np.repeat(owner, sizes * sizes)[by], orph.r[by], orph.col[by], orph.val[by],
                       np.repeat(owner, sizes)[vby], orph.vr[vby], orph.vval[vby])
    block = store_block(tree, order, ip, cols, data, c, edges, orph)
    for o in tree.children[int(order[-1])]:  # the next arrival's orphans (its top: the root and the new pose)
        if tree.block[o] is block:
            tree.U[o], tree.u[o] = block.update_matrix(tree, o)
    return order
