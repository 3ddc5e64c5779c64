r"""Incremental smoothing: keep the square-root factor of a growing pose graph up to date (iSAM2-style).

Poses arrive in row order, each with the edges whose later end it is (a loop closure arrives with the pose
that closes it). Instead of re-solving the whole graph after every arrival, the smoother keeps the factor
``H = R^T R`` of the normal equations at a linearization point ``theta``, with ``R delta = c``, stored along
its elimination tree (:class:`~posegraph_lesson.factor_tree.FactorTree`). At each arrival:

* the new pose is chained onto the current estimate ``theta + delta`` of the previous one, and the new
  measurements are linearized at ``theta``;
* every ``relinearize_skip`` arrivals, **fluid relinearization**: the poses whose ``delta`` passed the threshold
  (metres for x and y, radians for the heading, apart) move their ``theta`` to ``theta + delta``, and the
  measurements on them are linearized again;
* the rows of R that those changes reach, their poses and all their ancestors in the elimination tree (the top
  of the tree, iSAM2's top of the Bayes tree), are **re-eliminated** in a new constrained order (minimum degree,
  the poses of the new measurements last, the newest pose at the root); the subtrees below keep their rows
  and re-attach. With the newest poses at the root an odometry arrival re-eliminates two or three block rows,
  and a loop closure the rows on the path from its old pose to the root;
* ``delta`` is updated from the root down, stopping in a subtree where it no longer changes (partial
  back-substitution).

When the top would be most of the tree, one sparse Cholesky of the whole ``H`` in a constrained order is
faster (:mod:`posegraph_lesson.tree_rebuild`: CHOLMOD when installed, else SciPy's SuperLU); :meth:`finish`
relinearizes everything that way until ``delta`` vanishes. This is iSAM2 (Kaess et al. 2012) with one pose per
clique of its Bayes tree and Cholesky (not QR) on each front.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..core import se2
from ..core.graph import PoseGraph
from ..optimize.linearize import error_model
from .factor_tree import FactorTree
from .tree_rebuild import rebuild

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
    """One arrival: the pose, its edges, the block rows of R re-eliminated, the poses relinearized, wall time (s).

    ``rebuilt`` names the whole-factor path when one ran (``"cholmod"`` or ``"superlu"``), else ``""``.
    """

    pose: int
    edges: int
    touched: int
    relinearized: int
    rebuilt: str
    seconds: float


def _thresholds(value: float | tuple[float, float]) -> Array:
    """(metres, metres, radians) from one number for both or a pair ``(metres, radians)``."""
    m, rad = (value, value) if np.ndim(value) == 0 else value
    return np.array([m, m, rad], dtype=float)


@dataclass
class IncrementalSmoother:
    """An iSAM2-style incremental smoother over a pose graph whose poses arrive in row order.

    Parameters
    ----------
    graph : PoseGraph
        The whole graph; ``graph.poses`` is only used for the relative initial guess of each new pose
        (chained onto the current estimate of the previous pose).
    anchor : int
        The pose held fixed (it arrives first).
    relinearize_threshold : float or (float, float)
        A pose is relinearized when ``|delta_x|`` or ``|delta_y|`` exceeds the first number (metres) or
        ``|delta_theta|`` the second (radians); one number for both.
    relinearize_skip : int
        Arrivals between relinearization checks.
    wildfire : float
        Partial back-substitution stops below a row whose ``delta`` changed by at most this.
    rebuild_fraction : float
        Refactor the whole tree by sparse Cholesky when the top to re-eliminate holds more than this
        fraction of the poses (and at least 200).
    error : {"lesson", "logmap"}
    """

    graph: PoseGraph
    anchor: int = 0
    relinearize_threshold: float | tuple[float, float] = (0.1, 0.1)
    relinearize_skip: int = 10
    wildfire: float = 1e-3
    rebuild_fraction: float = 0.1
    error: str = "lesson"
    history: list[StepRecord] = field(default_factory=list)

    def __post_init__(self) -> None:
        g = self.graph
        if not 0 <= self.anchor < g.n_poses:
            raise ValueError(f"anchor {self.anchor} is outside the {g.n_poses} poses")
        self._threshold = _thresholds(self.relinearize_threshold)
        self._fun, self._jac = error_model(self.error)
        self._arrival = arrival_steps(g, self.anchor)
        self._by_step = np.argsort(self._arrival, kind="stable")
        self._starts = np.searchsorted(self._arrival[self._by_step], np.arange(g.n_poses + 1))
        self.theta = g.poses.copy()  # linearization point (rows of arrived poses are meaningful)
        self._odometry = np.zeros((g.n_poses, 3))  # the file's guess of each pose relative to the one before
        if g.n_poses > 1:
            self._odometry[1:] = se2.relative_pose(g.poses[:-1], g.poses[1:])
        self.tree = FactorTree(g.n_poses, g.n_edges)
        self.edges: list[int] = []  # edges in the problem, in arrival order
        self._edges_of: list[list[int]] = [[] for _ in range(g.n_poses)]
        self.next_pose = 0
        self.rebuilds = 0
        self.relinearizations = 0  # poses relinearized, counted once per relinearization

    # ------------------------------------------------------------------------------------------
    # Linearization
    # ------------------------------------------------------------------------------------------

    def _linearize(self, edges: IntArray) -> None:
        """Cache each edge's ``J^T Omega J`` (6, 6) and ``-J^T Omega e`` (6,) at theta, and its free ends."""
        if not len(edges):
            return
        g, x, t = self.graph, self.theta, self.tree
        i, j = g.i[edges], g.j[edges]
        e = self._fun(x[i], x[j], g.z[edges])
        A, B = self._jac(x[i], x[j], g.z[edges])
        J = np.concatenate([A, B], axis=2)
        JtO = np.swapaxes(J, 1, 2) @ g.info[edges]
        t.H[edges] = JtO @ J
        t.b[edges] = -np.einsum("mij,mj->mi", JtO, e)
        t.ends[edges] = np.where(np.stack([i, j], 1) == self.anchor, -1, np.stack([i, j], 1))

    def _relinearize(self) -> IntArray:
        """Move theta to theta + delta for the poses past the threshold; relinearize their edges. Returns them."""
        nodes = np.flatnonzero(self.tree.rank >= 0)
        d = self.tree.delta[nodes]
        moved = nodes[np.any(np.abs(d) > self._threshold, axis=1)]
        if len(moved):
            self.theta[moved] += self.tree.delta[moved]
            self.theta[moved, 2] = se2.wrap(self.theta[moved, 2])
            self.tree.delta[moved] = 0.0
            self._linearize(np.unique(np.concatenate([self._edges_of[v] for v in moved.tolist()])).astype(np.int64))
            self.relinearizations += len(moved)
        return moved

    # ------------------------------------------------------------------------------------------
    # The stream
    # ------------------------------------------------------------------------------------------

    def step(self) -> StepRecord:
        """Add the next pose with the edges that arrive with it; relinearize when due; update R and delta."""
        t0 = time.perf_counter()
        t, g, tree = self.next_pose, self.graph, self.tree
        if t >= g.n_poses:
            raise ValueError("every pose has arrived")
        self.next_pose += 1
        arriving = self._by_step[self._starts[t] : self._starts[t + 1]].astype(np.int64)
        if t != self.anchor and t >= 1:  # chained onto the estimate theta + delta of the previous pose
            x, y, h = (self.theta[t - 1] + (tree.delta[t - 1] if tree.rank[t - 1] >= 0 else 0.0)).tolist()
            dx, dy, dh = self._odometry[t].tolist()
            c, s = math.cos(h), math.sin(h)
            self.theta[t] = (x + c * dx - s * dy, y + s * dx + c * dy, float(se2.wrap(h + dh)))
        for k in arriving.tolist():
            self.edges.append(k)
            for p in (int(g.i[k]), int(g.j[k])):
                self._edges_of[p].append(k)
        self._linearize(arriving)
        ends = tree.ends[arriving].reshape(-1)
        new_vars = [v for v in np.unique(ends[ends >= 0]).tolist() if v != t] + ([t] if t != self.anchor else [])
        seeds = list(new_vars)
        moved = np.zeros(0, np.int64)
        if (len(self.history) + 1) % self.relinearize_skip == 0:
            moved = self._relinearize()
            for v in moved.tolist():
                seeds.extend(tree.users[v])
                seeds.append(v)
        touched, rebuilt = self._update(seeds, arriving, new_vars)
        rec = StepRecord(t, len(arriving), touched, len(moved), rebuilt, time.perf_counter() - t0)
        self.history.append(rec)
        return rec

    def _update(self, seeds: list[int], arriving: IntArray, last: list[int]) -> tuple[int, str]:
        """Re-eliminate the top the seeds reach (or rebuild all); returns (block rows refactored, rebuild path)."""
        tree = self.tree
        if not seeds:
            return 0, ""
        top = tree.top(seeds)
        in_tree = int((tree.rank >= 0).sum()) + sum(1 for v in top if tree.rank[v] < 0)
        recent = np.asarray(sorted(set(last), key=lambda v: (v == self.next_pose - 1, v)), np.int64)
        if len(top) >= max(200, self.rebuild_fraction * in_tree):
            nodes = np.union1d(np.flatnonzero(tree.rank >= 0), np.asarray(top, np.int64))
            path = rebuild(tree, nodes, np.asarray(self.edges, np.int64), recent)
            self.rebuilds += 1
            return len(nodes), path
        order = tree.order_top(top, arriving, recent)
        orphans = tree.reeliminate(order, arriving)
        tree.back_substitute(order, orphans, self.wildfire)
        return len(top), ""

    def run(self, steps: int | None = None) -> Array:
        """Process ``steps`` more arrivals (default all) and return the estimate (N, 3)."""
        stop = self.graph.n_poses if steps is None else min(self.graph.n_poses, self.next_pose + steps)
        while self.next_pose < stop:
            self.step()
        return self.estimate()

    def delta(self) -> Array:
        """The exact ``delta`` (N, 3) of ``R delta = c`` by a full back-substitution (zero for poses not arrived)."""
        return self.tree.solve_all().copy()

    def estimate(self) -> Array:
        """The current estimate ``theta + delta`` of every arrived pose (N, 3); later rows keep theta."""
        x = self.theta.copy()
        nodes = self.tree.nodes
        if len(nodes):
            x[nodes] += self.delta()[nodes]
            x[nodes, 2] = se2.wrap(x[nodes, 2])
        return x

    def finish(self, tol: float = 1e-8, max_rebuilds: int = 10) -> Array:
        """Relinearize every pose until ``delta`` is below ``tol`` everywhere; return the estimate (N, 3).

        During the stream the estimate carries the linearization error of a ``delta`` up to the threshold;
        at the end (or whenever an exact answer is wanted) a few whole-factor rebuilds, which are Gauss-Newton
        iterations, remove it.
        """
        tree = self.tree
        for _ in range(max_rebuilds):
            nodes = tree.nodes
            if not len(nodes) or np.abs(self.delta()[nodes]).max() < tol:
                break
            self.theta[nodes] += tree.delta[nodes]
            self.theta[nodes, 2] = se2.wrap(self.theta[nodes, 2])
            self._linearize(np.asarray(self.edges, np.int64))
            rebuild(tree, nodes, np.asarray(self.edges, np.int64), nodes[-1:])
            self.rebuilds += 1
        return self.estimate()

    def step_times(self) -> Array:
        """Wall time of each step so far (s), shape (steps,)."""
        return np.array([h.seconds for h in self.history])

    def elimination_order(self) -> IntArray:
        """The poses in the current elimination order (the root, the newest pose, last)."""
        return self.tree.nodes


def prefix_graph(graph: PoseGraph, n_poses: int, anchor: int = 0) -> PoseGraph:
    """The graph as it stands after ``n_poses`` arrivals: the first poses and the edges that arrived with them."""
    keep = arrival_steps(graph, anchor) < n_poses
    keep &= (graph.i < n_poses) & (graph.j < n_poses)
    return PoseGraph(graph.poses[:n_poses].copy(), graph.i[keep], graph.j[keep], graph.z[keep], graph.info[keep],
                     graph.vertex_ids[:n_poses].copy(), graph.fixed[graph.fixed < n_poses].copy(), graph.name)
