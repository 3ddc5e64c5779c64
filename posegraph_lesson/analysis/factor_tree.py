r"""The square-root factor kept along its elimination tree, re-eliminated only where a change reaches.

The normal equations ``H delta = b`` (``b = -g``) of a pose graph are factored as ``H = R^T R`` in an
elimination order. Row ``v`` of R (three scalar rows, one pose) has nonzero blocks in the columns of
``struct(v)``: pose v itself and some poses eliminated after it. Its **parent** in the elimination tree is
the first of those to be eliminated.

Each block row is computed from a dense **frontal matrix** (multifrontal Cholesky): the measurements
assigned to v (those whose other end is eliminated later) plus the **update matrices** of its children.
Eliminating v gives its block row ``[R_vv R_vA]``, ``c_v`` (``R delta = c``) and its own update matrix,
the Schur complement its subtree passes up,

    U_v = F_AA - R_vA^T R_vA,   u_v = f_A - R_vA^T c_v,

which is what iSAM2's Bayes tree caches in each clique (here one pose per clique). A change (a new
measurement, a relinearized pose) alters the frontal matrices of its poses and of all their ancestors,
and nothing below: :meth:`FactorTree.reeliminate` redoes exactly that top of the tree, in a new order,
from the measurements assigned there and the cached update matrices of the subtrees hanging from it
(the **orphans**), which are re-attached unchanged: row by row for a small top, by one dense Cholesky of the
whole top for a larger one (:mod:`posegraph_lesson.dense_top`). A rebuild refactors everything by one sparse
Cholesky (:mod:`posegraph_lesson.tree_rebuild`). The rows of a dense top or a rebuild get their update matrices
the first time an orphan needs one, from the block's factor (:attr:`FactorTree.block`).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from .back_substitution import BackRows, solve_in_order, wildfire
from .constrained_ordering import constrained_order
from .frontal import eliminate_row

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
_A3 = np.arange(3)
_NO_INTS, _NO_FLOATS = np.zeros(0, np.int64), np.zeros(0)


def _scalar(blocks: IntArray) -> IntArray:
    """Scalar positions ``3 b + (0, 1, 2)`` of block positions b, shape (3 len(b),)."""
    return (3 * np.asarray(blocks)[:, None] + _A3).reshape(-1)


@numba.njit(cache=True)
def _clique_entries(values: IntArray, sizes: IntArray) -> tuple[IntArray, IntArray]:
    total = 0
    for m in sizes:
        total += m * m
    rows, cols = np.empty(total, np.int64), np.empty(total, np.int64)
    k = base = 0
    for m in sizes:
        for a in range(m):
            for b in range(m):
                rows[k], cols[k] = values[base + a], values[base + b]
                k += 1
        base += m
    return rows, cols


def clique_entries(values: IntArray, sizes: IntArray) -> tuple[IntArray, IntArray]:
    """Every ordered pair within each group: ``values`` concatenates groups of ``sizes``; returns (rows, cols).

    Group g contributes ``sizes[g]**2`` pairs, row-major (the entries of a dense square block on the group).
    """
    return _clique_entries(np.asarray(values, np.int64), np.asarray(sizes, np.int64))


class FactorTree:
    """R by block rows along the elimination tree, with each row's update matrix and ``delta``.

    Each row's back-substitution product lives in :attr:`back` (:class:`~posegraph_lesson.back_substitution.BackRows`).

    Parameters
    ----------
    n_poses : int
        Poses of the whole graph (rows of the per-pose arrays).
    n_edges : int
        Measurements of the whole graph.

    Attributes
    ----------
    ends : ndarray of int, shape (M, 2)
        The free poses of each measurement, -1 for an anchored end.
    H, b : ndarray, shapes (M, 6, 6) and (M, 6)
        Each measurement's ``J^T Omega J`` and ``-J^T Omega e`` at its linearization point.
    rank : ndarray of int, shape (N,)
        Elimination rank of each pose in the tree (larger: later), -1 outside.
    delta : ndarray, shape (N, 3)
        The current solution of ``R delta = c`` (kept by partial back-substitution).
    struct, parent, children
        Each row's block columns (the pose first), its parent in the elimination tree (-1: a root), its children.
    """

    def __init__(self, n_poses: int, n_edges: int) -> None:
        N = n_poses
        self.ends = np.full((n_edges, 2), -1, np.int64)
        self.H = np.zeros((n_edges, 6, 6))
        self.b = np.zeros((n_edges, 6))
        self.rank = np.full(N, -1, np.int64)
        self.next_rank = 0
        self.parent = np.full(N, -1, np.int64)
        self.struct: list[IntArray | None] = [None] * N
        self.R: list[Array | None] = [None] * N
        self.U: list[Array | None] = [None] * N
        self.u: list[Array | None] = [None] * N
        # Back-substitution is one product per row: delta_v = Kk_v @ flat[at_v] with Kk_v = [-R_vv^-1 R_vA | k_v 0 0]
        # and at_v the flat positions of the separator's deltas followed by a constant (1, 0, 0).
        self.back = BackRows(self.rank)
        self.children: list[set[int]] = [set() for _ in range(N)]
        self.assigned: list[list[int]] = [[] for _ in range(N)]
        self.top_order, self.top_solved = np.zeros(0, np.int64), False
        self.block: list = [None] * N  # the factored block (rebuild or dense top) a row's U can be computed from
        self._flat = np.zeros(3 * N + 3)
        self._flat[3 * N] = 1.0
        self.delta = self._flat[: 3 * N].reshape(N, 3)  # a view: back-substitution works on the flat array
        self._t3 = np.arange(3 * N + 3).reshape(N + 1, 3)  # flat positions of each pose's delta (row N: the constant)
        self._mark = np.zeros(N, bool)
        self._where = np.zeros(N, np.int64)
        self._slot = np.zeros(N + 1, np.int64)  # a front's block of each pose; slot[-1] (anchored end) is 0

    @property
    def nodes(self) -> IntArray:
        """The poses in the tree, in elimination order (the root last)."""
        inside = np.flatnonzero(self.rank >= 0)
        return inside[np.argsort(self.rank[inside], kind="stable")]

    # ------------------------------------------------------------------------------------------
    # The top of the tree a change reaches
    # ------------------------------------------------------------------------------------------

    def top(self, seeds) -> list[int]:
        """The seeds and all their ancestors (each once): the block rows a change at the seeds alters."""
        mark, parent, out = self._mark, self.parent, []
        for v in seeds:
            while v >= 0 and not mark[v]:
                mark[v] = True
                out.append(v)
                v = int(parent[v])
        mark[out] = False
        return out

    def order_top(self, top: list[int], new_edges: IntArray, last: IntArray) -> IntArray:
        """A constrained order of the top: minimum degree on its graph, ``last`` last.

        The top's graph: its measurements (with ``new_edges``) and a clique on each orphan's separator.
        """
        if len(top) - len(last) <= 1:  # nothing to choose: the one free pose (if any), then ``last``
            last_list = np.asarray(last).tolist()
            chosen = set(last_list)
            return np.array([v for v in top if v not in chosen] + last_list, np.int64)
        top_arr = np.asarray(top, np.int64)
        where = self._where
        where[top_arr] = np.arange(len(top_arr))
        edges = [k for v in top for k in self.assigned[v]] + list(new_edges)
        e = self.ends[np.asarray(edges, np.int64)] if edges else np.zeros((0, 2), np.int64)
        both = (e >= 0).all(1)
        rows, cols = [where[e[both, 0]]], [where[e[both, 1]]]
        self._mark[top_arr] = True
        seps = [self.struct[o][1:] for v in top for o in self.children[v] if not self._mark[o]]
        self._mark[top_arr] = False
        if seps:  # a clique on each orphan's separator
            r, c = clique_entries(where[np.concatenate(seps)], np.array([len(a) for a in seps]))
            rows.append(r)
            cols.append(c)
        local = constrained_order(len(top_arr), np.concatenate(rows), np.concatenate(cols), where[last])
        return top_arr[local]

    def reeliminate(self, order: IntArray, new_edges: IntArray, factor=None) -> list[int]:
        """Re-eliminate the top ``order`` (pose ids, ancestor-closed, in the new order); returns the orphans.

        The top's measurements are those assigned to its poses and ``new_edges``; the subtrees hanging from
        it keep their rows and pass up their cached update matrices. Row by row from each row's frontal matrix,
        or by ``factor(tree, order, edges, orphans)``, which factors the whole top at once, solves its ``delta``
        and returns its order (possibly permuted; :func:`posegraph_lesson.dense_top.factor_top`). The order
        used is left in :attr:`top_order`, and :attr:`top_solved` says whether ``delta`` is solved on it.
        """
        order = np.asarray(order, np.int64)
        top = order.tolist()
        mark = self._mark
        mark[order] = True
        edges = [k for v in top for k in self.assigned[v]] + [int(k) for k in new_edges]
        orphans = [o for v in top for o in self.children[v] if not mark[o]]
        mark[order] = False
        for v in top:
            self.assigned[v] = []
            self.children[v] = set()
        self.rank[order] = self.next_rank + np.arange(len(order))
        self.next_rank += len(order)
        edges_arr = np.asarray(edges, np.int64)
        self._assign(edges_arr)
        for o in orphans:
            if self.U[o] is None:
                self.U[o], self.u[o] = self.block[o].update_matrix(self, o)
            sep = self.struct[o][1:]
            p = int(sep[0]) if len(sep) == 1 else int(sep[np.argmin(self.rank[sep])])
            self.parent[o] = p
            self.children[p].add(o)
        self.top_order, self.top_solved = order, factor is not None
        if factor is not None:
            self.top_order = factor(self, order, edges_arr, orphans)
        else:
            for v in top:
                self._eliminate(v)
        return orphans

    def extend_root(self, root: int, new: int, edge: int) -> list[int]:
        """Re-eliminate the top ``[root, new]``: ``edge`` joins a root of the tree to a pose not yet in it.

        The rows :meth:`reeliminate` gives for that top (its order is forced, the new pose last), without the general
        path's bookkeeping: the root keeps its measurements and gains ``edge``, its children (the orphans, whose
        separator is the root alone) stay its children. The common arrival, one odometry edge. Returns the orphans.
        """
        orphans = list(self.children[root])  # the same order as reeliminate's, so the same sums
        self.children[root], self.children[new] = set(), set()
        self.rank[root], self.rank[new] = self.next_rank, self.next_rank + 1
        self.next_rank += 2
        self.assigned[root].append(edge)  # the root is eliminated first of the edge's two ends
        for o in orphans:
            if self.U[o] is None:
                self.U[o], self.u[o] = self.block[o].update_matrix(self, o)
            self.children[root].add(o)
        self.top_order, self.top_solved = np.array([root, new], np.int64), False
        self._eliminate(root)
        self._eliminate(new)
        return orphans

    def _assign(self, edges: IntArray) -> None:
        """Give each measurement to its free end eliminated first."""
        if len(edges) <= 2:  # the common arrival: a few measurements, cheaper in Python
            rank, assigned = self.rank, self.assigned
            for k, (a, b) in zip(edges.tolist(), self.ends[edges].tolist(), strict=True):
                assigned[a if b < 0 or (a >= 0 and rank[a] < rank[b]) else b].append(k)
            return
        e = self.ends[edges]
        r = np.where(e >= 0, self.rank[np.maximum(e, 0)], np.iinfo(np.int64).max)
        first = e[np.arange(len(e)), np.argmin(r, axis=1)]
        for k, v in zip(edges.tolist(), first.tolist(), strict=True):
            self.assigned[v].append(k)

    def _eliminate(self, v: int) -> None:
        """Eliminate pose v from its frontal matrix: its block row of R, ``c_v`` and its update matrix.

        The front: v, then its separator (the other ends of its measurements, the separators of its children).
        """
        ek, kids = self.assigned[v], self.children[v]
        members = set(self.ends[ek].reshape(-1).tolist()) if ek else set()
        for c in kids:
            members.update(self.struct[c][1:].tolist())
        members.discard(v)
        members.discard(-1)
        sep = sorted(members)
        idx = np.array([v, *sep, len(self.rank)], np.int64)  # the front, then the constant's flat position
        front = idx[:-1]
        if kids:
            kid_sep = np.concatenate([self.struct[c][1:] for c in kids])
            kid_size = np.array([len(self.struct[c]) - 1 for c in kids], np.int64)
            kid_U = np.concatenate([self.U[c].reshape(-1) for c in kids])
            kid_u = np.concatenate([self.u[c] for c in kids])
        else:
            kid_sep = kid_size = _NO_INTS
            kid_U = kid_u = _NO_FLOATS
        Fvv, Kk, self.U[v], self.u[v], ok = eliminate_row(front, self.ends, self.H, self.b, np.array(ek, np.int64),
                                                          kid_sep, kid_size, kid_U, kid_u)
        if not ok:
            raise ValueError(f"pose {v} is not determined by the measurements so far (singular H)")
        self.R[v] = Fvv  # F_vv = R_vv^T R_vv (R_vv itself only for dense_R)
        self.back.set_row(v, Kk, self._t3[idx[1:]].reshape(-1))
        self.block[v] = None
        self.struct[v] = front
        rank = self.rank
        p = min(sep, key=rank.__getitem__) if sep else -1  # the first of the separator to be eliminated
        self.parent[v] = p
        if p >= 0:
            self.children[p].add(v)

    # ------------------------------------------------------------------------------------------
    # Back-substitution
    # ------------------------------------------------------------------------------------------

    def back_substitute(self, order: IntArray, orphans: list[int], tol: float) -> int:
        """``delta`` of the re-eliminated rows (root first), then down the orphans' subtrees while it changes.

        Descends into a row's children only when its ``delta`` moved by more than ``tol`` (iSAM2's partial,
        "wildfire" back-substitution). After a dense top (:attr:`top_solved`) its rows are solved already.
        Returns the number of block rows solved.
        """
        b = self.back
        if not self.top_solved:
            solve_in_order(self._flat, b.K, b.at, b.off, b.width, np.ascontiguousarray(np.asarray(order)[::-1]))
        if not orphans:
            return len(order)
        starts = np.asarray(orphans, np.int64)
        return len(order) + wildfire(self._flat, b.K, b.at, b.off, b.width, self.parent, starts, tol)

    def solve_all(self, store: bool = True) -> Array:
        """The exact ``delta`` (N, 3) of every row, root first.

        With ``store`` it replaces :attr:`delta` (the partial solution that relinearization and the next
        partial back-substitution read) and is returned as that array; without, it is computed in a copy and
        the tree is left as it was.
        """
        flat, b = (self._flat if store else self._flat.copy()), self.back
        solve_in_order(flat, b.K, b.at, b.off, b.width, np.ascontiguousarray(self.nodes[::-1]))
        return self.delta if store else flat[: len(self.delta) * 3].reshape(-1, 3)

    def dense_R(self) -> tuple[IntArray, Array]:
        """(poses in elimination order, R as a dense (3n, 3n) array in that order): for checks on small graphs."""
        nodes = self.nodes
        pos = np.full(len(self.rank), -1, np.int64)
        pos[nodes] = np.arange(len(nodes))
        R = np.zeros((3 * len(nodes), 3 * len(nodes)))
        for k, v in enumerate(nodes.tolist()):
            if self.R[v] is None:
                row = self.block[v].row(v)
            else:  # a row eliminated by itself keeps F_vv and K_v: R_vv = chol(F_vv)^T, R_vA = R_vv K_v
                Rvv = np.linalg.cholesky(self.R[v]).T
                row = np.hstack([Rvv, -Rvv @ self.back.row(v)[0][:, :-3]])
            R[3 * k : 3 * k + 3, _scalar(pos[self.struct[v]])] = row
        return nodes, R
