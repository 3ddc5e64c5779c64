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
overhead); for more than a few, one dense factorization costs far less than as many Python-level eliminations.
"""

from __future__ import annotations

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


def _assemble(tree: FactorTree, order: IntArray, edges: IntArray, orph: Orphans) -> tuple[Array, Array]:
    """``F`` (3n, 3n) and ``f`` (3n,) of the top, poses at their positions in ``order``, by one ``np.bincount``.

    Rows and columns ``0 .. 2`` of the scatter take an anchored end's entries (then dropped).
    """
    n3 = 3 * len(order)
    W = n3 + 4
    slot = tree._slot
    slot[order] = np.arange(3, n3 + 3, 3)
    rows = (slot[tree.ends[edges]][:, :, None] + _A3).reshape(-1, 6)
    flat = [(rows[:, :, None] * W + rows[:, None, :]).reshape(-1), (rows * W + (n3 + 3)).reshape(-1),
            (orph.r + 3) * W + orph.col + 3, (orph.vr + 3) * W + (n3 + 3)]
    values = [tree.H[edges].reshape(-1), tree.b[edges].reshape(-1), orph.val, orph.vval]
    Ff = np.bincount(np.concatenate(flat), np.concatenate(values), W * W).reshape(W, W)
    return Ff[3 : n3 + 3, 3 : n3 + 3], Ff[3 : n3 + 3, n3 + 3]


def _block_rows(R: Array) -> tuple[IntArray, IntArray, Array, IntArray]:
    """R's nonzero 3x3 blocks by rows ``(ip, cols, data)`` and the parent position of each row (-1: a root)."""
    n = R.shape[0] // 3
    nz = R != 0.0
    rows = nz[0::3] | nz[1::3] | nz[2::3]
    pattern = rows[:, 0::3] | rows[:, 1::3] | rows[:, 2::3]  # (n, n): block (i, j) has a nonzero
    ii, jj = np.nonzero(pattern)
    ip = np.r_[0, np.cumsum(np.bincount(ii, minlength=n))]
    has = np.diff(ip) > 1
    parent = np.where(has, jj[np.minimum(ip[:-1] + 1, len(jj) - 1)], -1)
    return ip, jj, R.reshape(n, 3, n, 3)[ii, :, jj, :], parent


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
    ip, cols, data, parent = _block_rows(R)
    post = postorder(parent)
    if not np.array_equal(post, np.arange(n)):  # the same factor with rows and columns permuted
        sc = (3 * post[:, None] + _A3).reshape(-1)
        R, c, order = R[np.ix_(sc, sc)], c[sc], order[post]
        new3 = np.empty(3 * n, np.int64)
        new3[sc] = np.arange(3 * n)
        orph = Orphans(orph.owner, new3[orph.r], new3[orph.col], orph.val, orph.vowner, new3[orph.vr], orph.vval)
        ip, cols, data, parent = _block_rows(R)
    tree.rank[order] = np.sort(tree.rank[order])
    tree.delta[order] = sla.solve_triangular(R, c, check_finite=False).reshape(n, 3)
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
