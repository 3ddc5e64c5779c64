r"""Incremental smoothing: update the square-root factor as poses and measurements arrive (iSAM-style).

Poses arrive in row order, each with the edges whose later end it is (a loop closure arrives with the
pose that closes it). Instead of re-solving the whole graph after every arrival, the smoother keeps the
QR factor ``R`` of the whitened Jacobian (:mod:`posegraph_lesson.analysis.sqrt_information`) at a linearization
point ``theta`` and the right-hand side ``c`` with ``R delta = c``:

* a **new pose** appends three columns (an empty block row of R) at the end of the ordering;
* a **new measurement** appends three whitened rows ``[W A, W B | -W e(theta)]``, which are eliminated
  into R block by block with small dense QR steps (Givens/Householder updates): only the block rows on the
  row's elimination path change, so an odometry edge touches the last two block rows and a loop closure the
  rows between its old pose and the end of the ordering that the fill connects;
* the estimate is ``theta + delta`` (additive, headings wrapped), with ``delta`` from back-substitution;
* **relinearization** happens only when some pose's ``|delta|`` exceeds a threshold (checked every few steps),
  and **reordering** periodically: both rebuild R by one sparse QR of the relinearized system with a fresh
  fill-reducing block ordering (SuiteSparseQR through ``pyspqr`` when installed; otherwise by pushing every
  measurement through the same block updates in a band ordering).

This is iSAM (Kaess, Ranganathan and Dellaert 2008) with batch steps for relinearization. iSAM2's Bayes tree
goes further: it relinearizes only the variables whose change crossed the threshold, re-eliminates only the
cliques on their paths to the root, reorders only that affected part (constrained COLAMD, recent variables last),
and stops back-substitution where the change in delta falls below a tolerance; no periodic batch step is needed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import reverse_cuthill_mckee

from ..core import se2
from ..core.graph import PoseGraph
from ..optimize.linearize import error_model
from .sqrt_information import _quiet_stdout, sparse_qr_available, whiten

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def arrival_steps(graph: PoseGraph, anchor: int = 0) -> IntArray:
    """The step (pose row) at which each edge arrives, shape (M,).

    An edge arrives with its later end; an edge to the anchor (known from the start) with its other end.
    """
    i, j = graph.i, graph.j
    return np.where(i == anchor, j, np.where(j == anchor, i, np.maximum(i, j))).astype(np.int64)


@dataclass
class StepRecord:
    """One arrival: the pose, the edges it brought, the block rows of R they changed, a rebuild, wall time (s)."""

    pose: int
    edges: int
    touched: int
    relinearized: bool
    seconds: float


@dataclass
class IncrementalSmoother:
    """An iSAM-style incremental smoother over a pose graph whose poses arrive in row order.

    Parameters
    ----------
    graph : PoseGraph
        The whole graph; ``graph.poses`` is only used for the relative initial guess of each new pose
        (chained onto the current estimate of the previous pose).
    anchor : int
        The pose held fixed (it arrives first).
    relinearize_threshold : float
        Relinearize (and rebuild R) when some pose's ``max |delta|`` exceeds this (m and rad).
    check_every : int
        Steps between full back-substitutions that test the threshold.
    reorder_every : int
        Steps between periodic rebuilds with a fresh ordering (fill grows as poses are appended).
    error : {"lesson", "logmap"}
    """

    graph: PoseGraph
    anchor: int = 0
    relinearize_threshold: float = 0.25
    check_every: int = 50
    reorder_every: int = 1000
    error: str = "lesson"
    history: list[StepRecord] = field(default_factory=list)

    def __post_init__(self) -> None:
        g = self.graph
        if not 0 <= self.anchor < g.n_poses:
            raise ValueError(f"anchor {self.anchor} is outside the {g.n_poses} poses")
        self._fun, self._jac = error_model(self.error)
        self._W = whiten(g.info)
        self._arrival = arrival_steps(g, self.anchor)
        self._by_step = np.argsort(self._arrival, kind="stable")
        self._starts = np.searchsorted(self._arrival[self._by_step], np.arange(g.n_poses + 1))
        self.theta = g.poses.copy()  # linearization point (rows of arrived poses are meaningful)
        self.pos = np.full(g.n_poses, -1, np.int64)  # block position of each arrived free pose
        self.order: list[int] = []  # pose row at each block position
        self.edges: list[int] = []  # edges in the problem
        self._cols: list[IntArray | None] = []  # block row k: its block columns (sorted, first == k) ...
        self._vals: list[Array | None] = []  # ... its values (3, 3 * len(cols)) ...
        self._rhs: list[Array | None] = []  # ... and its right-hand side (3,)
        self.next_pose = 0
        self.rebuilds = 0

    # ------------------------------------------------------------------------------------------
    # The square-root factor
    # ------------------------------------------------------------------------------------------

    def _factor_rows(self, k: int) -> tuple[IntArray, Array, Array]:
        """The three whitened rows of edge k at theta: block columns (sorted), values (3, 3w), rhs (3,)."""
        g, x = self.graph, self.theta
        i, j = int(g.i[k]), int(g.j[k])
        e = self._fun(x[i], x[j], g.z[k])
        A, B = self._jac(x[i], x[j], g.z[k])
        W = self._W[k]
        blocks = [(self.pos[p], W @ J) for p, J in ((i, A), (j, B)) if p != self.anchor]
        blocks.sort(key=lambda b: b[0])
        cols = np.array([b[0] for b in blocks], np.int64)
        return cols, np.hstack([b[1] for b in blocks]), -(W @ e)

    def _eliminate(self, cols: IntArray, vals: Array, rhs: Array) -> int:
        """Fold three new rows into R: a small dense QR with each block row on their elimination path.

        Returns the number of block rows of R changed.
        """
        touched = 0
        while cols.size:
            touched += 1
            k = int(cols[0])
            if self._cols[k] is None:  # an empty block row (a new pose): the rows become it
                M = np.column_stack([vals, rhs])
                _householder(M, 3)
                self._cols[k], self._vals[k], self._rhs[k] = cols, M[:, :-1], M[:, -1]
                return touched
            rc, rv = self._cols[k], self._vals[k]
            union = np.union1d(rc, cols)
            M = np.zeros((6, 3 * union.size + 1))
            for row0, c, v, b in ((0, rc, rv, self._rhs[k]), (3, cols, vals, rhs)):
                at = (3 * np.searchsorted(union, c)[:, None] + np.arange(3)).reshape(-1)
                M[row0 : row0 + 3, at] = v
                M[row0 : row0 + 3, -1] = b
            _householder(M, 3)  # rows 3-5 are now zero in block column k
            self._cols[k], self._vals[k], self._rhs[k] = union, M[:3, :-1], M[:3, -1]
            if union.size == 1:
                return touched  # the new rows are absorbed (only their residual is left)
            cols, vals, rhs = union[1:], M[3:, 3:-1], M[3:, -1]
        return touched

    def delta(self) -> Array:
        """``delta`` (n_positions, 3) by back-substitution ``R delta = c`` over every block row."""
        n = len(self._cols)
        if n == 0:
            return np.zeros((0, 3))
        widths = np.array([c.size for c in self._cols])
        a3 = np.arange(3)
        cols = np.concatenate([np.repeat((3 * c[:, None] + a3).reshape(1, -1), 3, 0).reshape(-1) for c in self._cols])
        rows = np.repeat(np.arange(3 * n), np.repeat(3 * widths, 3))
        R = sp.csr_matrix((np.concatenate([v.reshape(-1) for v in self._vals]), (rows, cols)), shape=(3 * n, 3 * n))
        c = np.concatenate(self._rhs)
        return sp.linalg.spsolve_triangular(R, c, lower=False).reshape(n, 3)

    def _last_delta(self) -> Array:
        """``delta`` of the last block row alone (it depends on no later one)."""
        vals = self._vals[-1]
        return sla.solve_triangular(vals[:, :3], self._rhs[-1]) if vals is not None else np.zeros(3)

    def estimate(self) -> Array:
        """The current estimate ``theta + delta`` of every arrived pose (N, 3); later rows keep theta."""
        x = self.theta.copy()
        if self.order:
            rows = np.array(self.order)
            x[rows] += self.delta()
            x[rows, 2] = se2.wrap(x[rows, 2])
        return x

    def _rebuild(self, x: Array) -> None:
        """Relinearize every edge at x and refactor from scratch with a new fill-reducing block ordering."""
        self.theta[np.array(self.order)] = x[np.array(self.order)]
        poses = np.array(self.order, np.int64)
        ordering = self._block_ordering(poses)
        self.order = poses[ordering].tolist()
        self.pos[poses] = -1
        self.pos[self.order] = np.arange(len(self.order))
        n = len(self.order)
        if sparse_qr_available():
            self._rebuild_spqr(n)
        else:
            self._cols, self._vals, self._rhs = [None] * n, [None] * n, [None] * n
            for k in self.edges:
                self._eliminate(*self._factor_rows(k))
        self.rebuilds += 1

    def _block_ordering(self, poses: IntArray) -> IntArray:
        """A fill-reducing order of the poses (AMD through SuiteSparseQR, else reverse Cuthill-McKee)."""
        g, e = self.graph, np.array(self.edges, np.int64)
        local = np.full(g.n_poses, -1, np.int64)
        local[poses] = np.arange(len(poses))
        ends = np.concatenate([local[g.i[e]], local[g.j[e]]])
        rows = np.concatenate([np.arange(len(e)), np.arange(len(e))])
        ok = ends >= 0
        P = sp.csc_matrix((np.ones(int(ok.sum())), (rows[ok], ends[ok])), shape=(len(e), len(poses)))
        if sparse_qr_available():
            import pyspqr

            with _quiet_stdout():
                _, _, E = pyspqr.qr(P, ordering="AMD")
            return np.asarray(getattr(E, "permutation", np.arange(len(poses))), np.int64)
        return reverse_cuthill_mckee((P.T @ P).tocsr(), symmetric_mode=True).astype(np.int64)

    def _rebuild_spqr(self, n: int) -> None:
        import pyspqr

        g, x, e_ids = self.graph, self.theta, np.array(self.edges, np.int64)
        i, j = g.i[e_ids], g.j[e_ids]
        e = self._fun(x[i], x[j], g.z[e_ids])
        A, B = self._jac(x[i], x[j], g.z[e_ids])
        W = self._W[e_ids]
        a3 = np.arange(3)
        rows, cols, vals = [], [], []
        for J, ends in ((W @ A, i), (W @ B, j)):
            ok = ends != self.anchor
            r = 3 * np.flatnonzero(ok)[:, None, None] + a3[None, :, None]
            c = 3 * self.pos[ends[ok]][:, None, None] + a3[None, None, :]
            rows.append(np.broadcast_to(r, (len(r), 3, 3)).reshape(-1))
            cols.append(np.broadcast_to(c, (len(c), 3, 3)).reshape(-1))
            vals.append(J[ok].reshape(-1))
        Jw = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(3 * len(e_ids), 3 * n))
        with _quiet_stdout():
            Q, R, _ = pyspqr.qr(Jw, ordering="FIXED")
        c = np.asarray(Q.rmatvec(-np.einsum("mij,mj->mi", W, e).reshape(-1)))[: 3 * n]
        R = sp.csr_matrix(R)[: 3 * n]
        R.sum_duplicates()
        self._cols, self._vals, self._rhs = [], [], []
        for k in range(n):
            lo, hi = R.indptr[3 * k], R.indptr[3 * k + 3]
            idx, dat = R.indices[lo:hi], R.data[lo:hi]
            row = np.repeat(np.arange(3), np.diff(R.indptr[3 * k : 3 * k + 4]))
            bc = np.unique(idx // 3)
            dense = np.zeros((3, 3 * bc.size))
            dense[row, 3 * np.searchsorted(bc, idx // 3) + idx % 3] = dat
            self._cols.append(bc)
            self._vals.append(dense)
            self._rhs.append(c[3 * k : 3 * k + 3])

    # ------------------------------------------------------------------------------------------
    # The stream
    # ------------------------------------------------------------------------------------------

    def step(self) -> StepRecord:
        """Add the next pose with the edges that arrive with it; relinearize or reorder when due."""
        t0 = time.perf_counter()
        t = self.next_pose
        g = self.graph
        if t >= g.n_poses:
            raise ValueError("every pose has arrived")
        self.next_pose += 1
        arriving = self._by_step[self._starts[t] : self._starts[t + 1]].tolist()
        relinearized = False
        if t != self.anchor:
            prev = t - 1 if t >= 1 else None
            if prev is not None:
                x_prev = self.theta[prev].copy()
                if self.pos[prev] >= 0:
                    x_prev += self._last_delta() if self.pos[prev] == len(self.order) - 1 else 0.0
                self.theta[t] = se2.compose(x_prev, se2.relative_pose(g.poses[prev], g.poses[t]))
            self.pos[t] = len(self.order)
            self.order.append(t)
            self._cols.append(None)
            self._vals.append(None)
            self._rhs.append(None)
        touched = 0
        for k in arriving:
            self.edges.append(k)
            touched += self._eliminate(*self._factor_rows(k))
        n_steps = len(self.history) + 1
        if self.order and n_steps % self.reorder_every == 0:
            self._rebuild(self.estimate())
            relinearized = True
        elif self.order and n_steps % self.check_every == 0:
            d = self.delta()
            if np.abs(d).max() > self.relinearize_threshold:
                self._rebuild(self.estimate())
                relinearized = True
        rec = StepRecord(t, len(arriving), touched, relinearized, time.perf_counter() - t0)
        self.history.append(rec)
        return rec

    def run(self, steps: int | None = None) -> Array:
        """Process ``steps`` more arrivals (default all) and return the estimate (N, 3)."""
        stop = self.graph.n_poses if steps is None else min(self.graph.n_poses, self.next_pose + steps)
        while self.next_pose < stop:
            self.step()
        return self.estimate()

    def finish(self, tol: float = 1e-8, max_rebuilds: int = 10) -> Array:
        """Relinearize until the step ``delta`` is below ``tol`` everywhere; return the estimate (N, 3).

        Between relinearizations the estimate carries the linearization error of a ``delta`` up to the
        threshold; at the end of a stream (or whenever an exact answer is wanted) a few rebuilds, which are
        Gauss-Newton iterations on the whole factor, remove it.
        """
        for _ in range(max_rebuilds):
            if not self.order or np.abs(self.delta()).max() < tol:
                break
            self._rebuild(self.estimate())
        return self.estimate()

    def step_times(self) -> Array:
        """Wall time of each step so far (s), shape (steps,)."""
        return np.array([h.seconds for h in self.history])


def _householder(M: Array, columns: int) -> None:
    """Triangularize the first ``columns`` columns of M (rows x cols) in place by Householder reflections.

    The reflections are applied to every column (the right-hand side rides along as the last one), so
    M becomes ``Q^T M`` with zeros below the diagonal of its leading block: a QR step without forming Q.
    """
    for c in range(columns):
        x = M[c:, c]
        norm = float(np.sqrt(x @ x))
        if norm == 0.0:
            continue
        v = x.copy()
        v[0] += np.copysign(norm, x[0])
        M[c:] -= np.outer(v * (2.0 / (v @ v)), v @ M[c:])
        M[c + 1 :, c] = 0.0


def prefix_graph(graph: PoseGraph, n_poses: int, anchor: int = 0) -> PoseGraph:
    """The graph as it stands after ``n_poses`` arrivals: the first poses and the edges that arrived with them."""
    keep = arrival_steps(graph, anchor) < n_poses
    keep &= (graph.i < n_poses) & (graph.j < n_poses)
    return PoseGraph(graph.poses[:n_poses].copy(), graph.i[keep], graph.j[keep], graph.z[keep], graph.info[keep],
                     graph.vertex_ids[:n_poses].copy(), graph.fixed[graph.fixed < n_poses].copy(), graph.name)
