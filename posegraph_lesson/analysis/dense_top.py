r"""Re-eliminate the top of the factor tree at once: one dense Cholesky instead of one frontal matrix per row.

The top a change reaches is ancestor-closed, so the structure of each of its rows lies inside it: its part of
the normal equations is a small dense system. It is assembled with one scatter (the measurements assigned to
the top's rows and the new ones, plus the update matrices of the orphans hanging from it), in the top's
constrained order, and factored ``F = R^T R`` by one LAPACK Cholesky; ``c`` and the top's ``delta`` are two
triangular solves. Each row's structure is read from the block pattern of R (entries that are structurally zero
stay exactly zero in a dense Cholesky), its parent is its first off-diagonal block. The order is replaced by a
postorder of the top's elimination tree (the same factor, permuted), so that each subtree is a range of rows and
an update matrix can later be computed from this factor (:class:`~posegraph_lesson.tree_rebuild.Snapshot`).

For a few rows the per-row path of :class:`~posegraph_lesson.factor_tree.FactorTree` is cheaper (no LAPACK call
overhead); for more than a few, one dense factorization costs far less than as many Python-level eliminations.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from .factor_tree import _A3, FactorTree
from .tree_rebuild import Snapshot, _first_descendants, _postorder

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def _assemble(tree: FactorTree, order: IntArray, edges: IntArray, orphans: list[int]) -> tuple[Array, Array]:
    """``F`` (3n, 3n) and ``f`` (3n,) of the top, poses at their positions in ``order``, by one ``np.bincount``.

    Rows and columns ``0 .. 2`` of the scatter take an anchored end's entries (then dropped).
    """
    n3 = 3 * len(order)
    W = n3 + 4
    slot = tree._slot
    slot[order] = np.arange(3, n3 + 3, 3)
    flat, values = [np.zeros(0, np.int64)], [np.zeros(0)]
    if len(edges):
        rows = (slot[tree.ends[edges]][:, :, None] + _A3).reshape(-1, 6)
        flat += [(rows[:, :, None] * W + rows[:, None, :]).reshape(-1), (rows * W + (n3 + 3)).reshape(-1)]
        values += [tree.H[edges].reshape(-1), tree.b[edges].reshape(-1)]
    for q in orphans:
        rows = (slot[tree.struct[q][1:]][:, None] + _A3).reshape(-1)
        flat += [(rows[:, None] * W + rows).reshape(-1), rows * W + (n3 + 3)]
        values += [tree.U[q].reshape(-1), tree.u[q]]
    Ff = np.bincount(np.concatenate(flat), np.concatenate(values), W * W).reshape(W, W)
    return Ff[3 : n3 + 3, 3 : n3 + 3], Ff[3 : n3 + 3, n3 + 3]


def _postordered(R: Array, order: IntArray) -> tuple[Array, IntArray, Array, IntArray, IntArray]:
    """The block pattern of R, parents, and the permutation to a postorder of the top's elimination tree.

    Returns ``(nz, parent, post, R, order)`` after the permutation: ``nz`` (n, n) bool, ``parent`` (n,) positions
    (-1: the root), ``post`` (n,) the permutation applied (old position at each new one).
    """
    n = len(order)
    nz = np.any(R.reshape(n, 3, n, 3) != 0.0, axis=(1, 3))
    off = np.triu(nz, 1)
    parent = np.where(off.any(1), off.argmax(1), -1)
    post = _postorder(parent)
    if not np.array_equal(post, np.arange(n)):
        new = np.empty(n, np.int64)
        new[post] = np.arange(n)
        sc = (3 * post[:, None] + _A3).reshape(-1)
        R, nz, order = R[np.ix_(sc, sc)], nz[np.ix_(post, post)], order[post]
        parent = np.where(parent[post] >= 0, new[np.maximum(parent[post], 0)], -1)
    return nz, parent, post, R, order


def factor_top(tree: FactorTree, order: IntArray, edges: IntArray, orphans: list[int]) -> IntArray:
    """Factor the top ``order`` (ranks, assignments and orphans' parents already set) and solve its ``delta``.

    Stores every row (structure, parent, back-substitution product, the block for its update matrix) and returns
    the top's order after the postorder permutation (ranks renumbered to it).
    """
    F, f = _assemble(tree, order, edges, orphans)
    try:
        R = sla.cholesky(F, lower=False, check_finite=False)
    except np.linalg.LinAlgError:  # the per-row path names the pose that is not determined, or succeeds
        for v in order.tolist():
            tree._eliminate(v)
        for v in order[::-1].tolist():
            tree._flat[3 * v : 3 * v + 3] = tree.Kk[v] @ tree._flat[tree.at[v]]
        return order
    n, N = len(order), len(tree.rank)
    c = sla.solve_triangular(R, f, trans="T", check_finite=False)
    nz, parent, post, R, order = _postordered(R, order)
    c = c[(3 * post[:, None] + _A3).reshape(-1)]
    tree.rank[order] = np.sort(tree.rank[order])
    tree.delta[order] = sla.solve_triangular(R, c, check_finite=False).reshape(n, 3)
    _store_rows(tree, order, R, c, nz, parent)
    pos = np.full(N, -1, np.int64)
    pos[order] = np.arange(n)
    e = tree.ends[edges]
    both = (e >= 0).all(1)
    lo_hi = np.sort(pos[e[both]], axis=1)
    by_lo = np.argsort(lo_hi[:, 0], kind="stable")
    hi_end = (pos[e[both, 1]] > pos[e[both, 0]]).astype(np.int64)[by_lo]
    at = np.array([pos[tree.parent[q]] for q in orphans], np.int64)
    by_at = np.argsort(at, kind="stable")
    block = Snapshot(pos, _first_descendants(tree.parent, order, pos), R, c, edges[both][by_lo], lo_hi[by_lo, 0],
                     lo_hi[by_lo, 1], hi_end, [orphans[i] for i in by_at.tolist()], at[by_at])
    for v in order.tolist():
        tree.block[v] = block
    return order


def _store_rows(tree: FactorTree, order: IntArray, R: Array, c: Array, nz: Array, parent: IntArray) -> None:
    """Each row's structure, R and c, back-substitution product ``[-K | k 0 0]``, parent and children."""
    n, N = len(order), len(tree.rank)
    ar = np.arange(n)
    rows = R.reshape(n, 3, 3 * n)
    diag_inv = np.linalg.inv(rows.reshape(n, 3, n, 3)[ar, :, ar, :])  # R_vv^-1 of every row, (n, 3, 3)
    Kk = np.zeros((n, 3, 3 * n + 3))
    Kk[:, :, : 3 * n] = -(diag_inv @ rows)
    Kk[:, :, 3 * n] = np.einsum("nij,nj->ni", diag_inv, c.reshape(n, 3))
    pattern = np.c_[nz, np.ones(n, bool)]  # each row's blocks, then the constant's column
    s3 = np.arange(3 * n + 3).reshape(n + 1, 3)
    ext = np.r_[order, N]
    t3, struct, R_of, c_of, Kk_of, at_of, U, u = (tree._t3, tree.struct, tree.R, tree.c, tree.Kk, tree.at, tree.U,
                                                   tree.u)
    for i, v in enumerate(order.tolist()):
        blocks = np.flatnonzero(pattern[i])
        cols = s3[blocks].reshape(-1)
        struct[v] = ext[blocks[:-1]]
        R_of[v] = rows[i][:, cols[:-3]]
        c_of[v] = c[3 * i : 3 * i + 3]
        Kk_of[v] = Kk[i][:, cols[3:]]
        at_of[v] = t3[ext[blocks[1:]]].reshape(-1)
        U[v] = u[v] = None
    p_ids = np.where(parent >= 0, order[np.maximum(parent, 0)], -1)
    tree.parent[order] = p_ids
    children = tree.children
    for v, p in zip(order.tolist(), p_ids.tolist(), strict=True):
        if p >= 0:
            children[p].add(v)
