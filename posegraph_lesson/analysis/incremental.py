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
  and re-attach. With the newest poses at the root an odometry arrival re-eliminates two block rows (the
  previous pose and the new one), and a loop closure the rows on the path from its old pose to the root;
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
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core import se2
from ..core.graph import PoseGraph
from ..optimize import robust
from ..optimize.edge_terms import LessonTerms
from ..optimize.gauge import gauge_fix
from ..optimize.linearize import NormalEquations, edge_blocks, error_model
from ..optimize.objective import resolve_problem
from ..optimize.problem import Problem
from .arrivals import arrival_steps, chained_pose
from .dense_top import factor_top
from .factor_tree import FactorTree
from .tree_rebuild import rebuild

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = ["IncrementalSmoother", "StepRecord"]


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


@numba.njit(cache=True)
def _lesson_edge_into(H: Array, b: Array, k: int, xi: Array, xj: Array, z: Array, info: Array, a: float) -> None:
    """``H[k] = J^T Omega J`` and ``b[k] = -J^T Omega e`` of one edge whose heading error is ``a``, wrapped.

    See :func:`lesson_edge_blocks`; ``a`` comes from :func:`_heading_error` (the one wrap, :func:`se2.wrap`).
    """
    ci, si, cz, sz = math.cos(xi[2]), math.sin(xi[2]), math.cos(z[2]), math.sin(z[2])
    dx, dy = xj[0] - xi[0], xj[1] - xi[1]
    ux, uy = ci * dx + si * dy, -si * dx + ci * dy
    ax, ay = ux - z[0], uy - z[1]
    e = np.array([cz * ax + sz * ay, -sz * ax + cz * ay, a])
    c, s = cz * ci - sz * si, sz * ci + cz * si
    J = np.array([[-c, -s, cz * uy - sz * ux, c, s, 0.0], [s, -c, -sz * uy - cz * ux, -s, c, 0.0],
                  [0.0, 0.0, -1.0, 0.0, 0.0, 1.0]])
    JtO = np.zeros((6, 3))
    for p in range(6):
        for q in range(3):
            JtO[p, q] = J[0, p] * info[0, q] + J[1, p] * info[1, q] + J[2, p] * info[2, q]
    for p in range(6):
        for q in range(6):
            H[k, p, q] = JtO[p, 0] * J[0, q] + JtO[p, 1] * J[1, q] + JtO[p, 2] * J[2, q]
        b[k, p] = -(JtO[p, 0] * e[0] + JtO[p, 1] * e[1] + JtO[p, 2] * e[2])


def _heading_error(hi: float, hj: float, hz: float) -> float:
    """The lesson's heading error ``hj - hi - hz`` wrapped into ``(-pi, pi]``."""
    a = hj - hi - hz
    return a if -math.pi < a <= math.pi else float(se2.wrap(a))


def lesson_edge_blocks(xi: Sequence[float], xj: Sequence[float], z: Sequence[float],
                       info: Array) -> tuple[Array, Array]:
    """``J^T Omega J`` (6, 6) and ``J^T Omega e`` (6,) of one edge: the lesson's error, additive update.

    :func:`~posegraph_lesson.se2.between_error` and :func:`~posegraph_lesson.se2.between_jacobians` written out
    for a single edge and compiled (Numba): the common arrival is one odometry edge, where the vectorized
    functions' per-call cost would be most of the work. The smoother calls the compiled function directly,
    writing into its arrays of every measurement's blocks.
    """
    H, b = np.zeros((1, 6, 6)), np.zeros((1, 6))
    xi, xj, z = np.asarray(xi, float), np.asarray(xj, float), np.asarray(z, float)
    _lesson_edge_into(H, b, 0, xi, xj, z, np.ascontiguousarray(info, dtype=float),
                      _heading_error(float(xi[2]), float(xj[2]), float(z[2])))
    return H[0], -b[0]


@numba.njit(cache=True)
def _past_threshold(delta: Array, rank: IntArray, threshold: Array) -> IntArray:
    """The poses in the tree (``rank >= 0``) with some ``|delta[v, c]| > threshold[c]``, ascending."""
    out = np.empty(len(rank), np.int64)
    n = 0
    for v in range(len(rank)):
        if rank[v] >= 0 and (abs(delta[v, 0]) > threshold[0] or abs(delta[v, 1]) > threshold[1]
                             or abs(delta[v, 2]) > threshold[2]):
            out[n] = v
            n += 1
    return out[:n]


def _thresholds(value: float | tuple[float, float]) -> Array:
    """(metres, metres, radians) from one number for both or a pair ``(metres, radians)``."""
    m, rad = (value, value) if np.ndim(value) == 0 else value
    return np.array([m, m, rad], dtype=float)


class IncrementalSmoother:
    """An iSAM2-style incremental smoother over a pose graph whose poses arrive in row order.

    What is minimised is the batch solvers' problem (:class:`~posegraph_lesson.optimize.problem.Problem`): give
    the graph with the solvers' keywords ``error, gauge, anchor, prior_info, update, kernel, kernel_scale,
    robust_edges``, or ``problem=`` itself. With a robust kernel each measurement's information is weighted by
    ``rho'(s)`` at its linearization point (iteratively reweighted least squares, as the batch solvers do), so
    relinearizing also re-weighs.

    Parameters
    ----------
    graph : PoseGraph, optional
        The whole graph; its poses (the problem's initial guess) are only used for the relative guess of each
        new pose (chained onto the current estimate of the previous pose).
    problem : Problem, optional
        Instead of ``graph`` and the options.
    relinearize_threshold : float or (float, float)
        A pose is relinearized when ``|delta_x|`` or ``|delta_y|`` exceeds the first number (metres) or
        ``|delta_theta|`` the second (radians); one number for both.
    relinearize_skip : int
        Arrivals between relinearization checks.
    wildfire : float
        Partial back-substitution stops below a row whose ``delta`` changed by at most this.
    rebuild_fraction, rebuild_min : float, int
        Refactor the whole tree by sparse Cholesky when the top to re-eliminate holds at least this
        fraction of the poses in the tree and at least ``rebuild_min`` of them; ``np.inf``: never.
    dense_from : int
        A top of at least this many poses is factored at once by one dense Cholesky; a smaller one row by row.
    error, gauge, anchor, prior_info, update, kernel, kernel_scale, robust_edges
        The problem's options, as the batch solvers take them (``gauge="none"`` leaves H singular: refused).
    """

    def __init__(self, graph: PoseGraph | None = None, *, problem: Problem | None = None,
                 relinearize_threshold: float | tuple[float, float] = (0.1, 0.1), relinearize_skip: int = 10,
                 wildfire: float = 1e-3, rebuild_fraction: float = 0.1, rebuild_min: int = 200,
                 dense_from: int = 6, error: str = "lesson",
                 gauge: str = "anchor", anchor: int | Sequence[int] | None = None, prior_info: ArrayLike | None = None,
                 update: str = "additive", kernel: object = None, kernel_scale: float | None = None,
                 robust_edges: str | ArrayLike = "loop_closures") -> None:
        self.problem = p = resolve_problem(graph, problem, poses=None, init="file", error=error, gauge=gauge,
                                           anchor=anchor, prior_info=prior_info, update=update, kernel=kernel,
                                           kernel_scale=kernel_scale, robust_edges=robust_edges)
        if p.gauge == "none":
            gauge_fix(p, require=True)  # raises, saying why
        self.graph = g = p.graph
        self.relinearize_threshold, self.relinearize_skip = relinearize_threshold, relinearize_skip
        self.wildfire, self.rebuild_fraction = wildfire, rebuild_fraction
        self.rebuild_min, self.dense_from = rebuild_min, dense_from
        self._threshold = _thresholds(relinearize_threshold)
        fixed, self.priors = gauge_fix(p, require=False)
        self.anchor = fixed  # anchored pose rows (empty with priors)
        self._fun, self._jac = error_model(p.error, p.update)
        self._kernel = None if p.kernel is None else robust.make_kernel(p.kernel, p.kernel_scale)
        self._robust_mask = None if p.kernel is None else robust.robust_edge_mask(g, p.robust_edges)
        # the closed form stands for the package's own error and Jacobians only (a stand-in goes the general way)
        self._one_edge_path = p.update == "additive" and p.kernel is None and LessonTerms.applies(self._fun, self._jac)
        n_factors = g.n_edges + len(self.priors)  # the measurements, then the priors (unary factors)
        self._arrival = np.r_[arrival_steps(g, fixed), [pr.pose for pr in self.priors]].astype(np.int64)
        self._by_step = np.argsort(self._arrival, kind="stable")
        self._starts = np.searchsorted(self._arrival[self._by_step], np.arange(g.n_poses + 1))
        self._fixed = np.zeros(g.n_poses, bool)
        self._fixed[fixed] = True
        self.theta = p.initial_poses.copy()  # linearization point (rows of arrived poses are meaningful)
        self.tree = FactorTree(g.n_poses, n_factors)
        self.edges: list[int] = []  # factors in the problem, in arrival order (priors numbered after the edges)
        self._edges_of: list[list[int]] = [[] for _ in range(g.n_poses)]
        self.next_pose = 0
        self._in_tree = 0  # free poses arrived (all of them are in the tree)
        self.rebuilds = 0
        self.relinearizations = 0  # poses relinearized, counted once per relinearization
        self.history: list[StepRecord] = []
        self._pair_path = True  # the common arrival's shortcut (FactorTree.extend_root); False: the general path

    # ------------------------------------------------------------------------------------------
    # Linearization
    # ------------------------------------------------------------------------------------------

    def _retract(self, poses: Array, delta: Array) -> Array:
        """``poses ⊕ delta`` (K, 3) by the problem's update (the lesson's ``x + dx`` or ``x ⊞ dx``)."""
        if self.problem.update == "manifold":
            return se2.boxplus(poses, delta)
        out = poses + delta
        out[..., 2] = se2.wrap(out[..., 2])
        return out

    def _linearize(self, factors: IntArray) -> None:
        """Cache each factor's ``J^T Omega J`` (6, 6) and ``-J^T Omega e`` (6,) at theta, and its free ends."""
        g, x, t = self.graph, self.theta, self.tree
        if self._one_edge_path and len(factors) == 1 and factors[0] < g.n_edges:
            k = int(factors[0])
            i, j = int(g.i[k]), int(g.j[k])
            xi, xj, zk = x[i], x[j], g.z[k]
            _lesson_edge_into(t.H, t.b, k, xi, xj, zk, g.info[k], _heading_error(xi[2], xj[2], zk[2]))
            t.ends[k] = (-1 if self._fixed[i] else i, -1 if self._fixed[j] else j)
            return
        edges, priors = factors[factors < g.n_edges], factors[factors >= g.n_edges]
        if len(edges):
            i, j = g.i[edges], g.j[edges]
            e = self._fun(x[i], x[j], g.z[edges])
            A, B = self._jac(x[i], x[j], g.z[edges])
            info = g.info[edges]
            if self._kernel is not None:  # IRLS: the weight rho'(s) at this linearization point
                s = np.einsum("mi,mij,mj->m", e, info, e)
                w = np.ones(len(edges))
                mask = self._robust_mask[edges]
                w[mask] = self._kernel.weight(s[mask])
                info = info * w[:, None, None]
            t.H[edges], JtOe = edge_blocks(e, A, B, info)
            t.b[edges] = -JtOe
            ends = np.stack([i, j], 1)
            t.ends[edges] = np.where(self._fixed[ends], -1, ends)
        for k in priors.tolist():
            pr = self.priors[k - g.n_edges]
            Jp = pr.jacobian(x, self.problem.update)
            t.H[k] = 0.0
            t.b[k] = 0.0
            t.H[k, :3, :3] = Jp.T @ pr.info @ Jp
            t.b[k, :3] = -Jp.T @ pr.info @ pr.residual(x)
            t.ends[k] = (pr.pose, -1)

    def _relinearize(self) -> tuple[IntArray, list[int]]:
        """Move theta to theta + delta for the poses past the threshold; relinearize their factors.

        Returns the poses moved and the free ends of the factors relinearized: the rows those factors are
        assigned to are among them, so those and their ancestors are the rows to re-eliminate.
        """
        moved = _past_threshold(self.tree.delta, self.tree.rank, self._threshold)
        if not len(moved):
            return moved, []
        self.theta[moved] = self._retract(self.theta[moved], self.tree.delta[moved])
        self.tree.delta[moved] = 0.0
        factors = np.unique(np.concatenate([self._edges_of[v] for v in moved.tolist()])).astype(np.int64)
        self._linearize(factors)
        self.relinearizations += len(moved)
        ends = np.unique(self.tree.ends[factors])
        return moved, ends[ends >= 0].tolist()

    # ------------------------------------------------------------------------------------------
    # The stream
    # ------------------------------------------------------------------------------------------

    def step(self) -> StepRecord:
        """Add the next pose with the factors that arrive with it; relinearize when due; update R and delta."""
        t0 = time.perf_counter()
        t, tree = self.next_pose, self.tree
        if t >= self.graph.n_poses:
            raise ValueError("every pose has arrived")
        self.next_pose += 1
        arriving = self._by_step[self._starts[t] : self._starts[t + 1]].astype(np.int64)
        free = not self._fixed[t]
        if free and t >= 1:  # chained onto the current estimate theta ⊕ delta of the previous pose
            previous = self.theta[t - 1]
            if tree.rank[t - 1] >= 0 and self.problem.update == "manifold":
                previous = self._retract(previous[None], tree.delta[t - 1][None])[0]
            elif tree.rank[t - 1] >= 0:  # x + dx, the angle wrapped (by chained_pose)
                previous = (previous + tree.delta[t - 1]).tolist()
            self.theta[t] = chained_pose(previous, self.problem.initial_poses, t)
        self._linearize(arriving)
        members = set()
        for k, ends_k in zip(arriving.tolist(), tree.ends[arriving].tolist(), strict=True):
            self.edges.append(k)
            for p in ends_k:
                if p >= 0:
                    self._edges_of[p].append(k)
                    members.add(p)
        new_vars = sorted(members - {t}) + ([t] if free else [])
        seeds = list(new_vars)
        self._in_tree += free
        moved = np.zeros(0, np.int64)
        if (len(self.history) + 1) % self.relinearize_skip == 0:
            moved, reached = self._relinearize()
            seeds.extend(reached)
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
        recent = np.asarray(sorted(set(last), key=lambda v: (v == self.next_pose - 1, v)), np.int64)
        if len(top) >= max(self.rebuild_min, self.rebuild_fraction * self._in_tree):
            nodes = np.union1d(np.flatnonzero(tree.rank >= 0), np.asarray(top, np.int64))
            path = rebuild(tree, nodes, np.asarray(self.edges, np.int64), recent)
            self.rebuilds += 1
            return len(nodes), path
        if (self._pair_path and len(top) == 2 and top == last and len(arriving) == 1 and self.dense_from > 2
                and tree.rank[top[1]] < 0):  # an edge from a root to the new pose: the top is those two rows
            orphans = tree.extend_root(top[0], top[1], int(arriving[0]))
        else:
            order = tree.order_top(top, arriving, recent)
            orphans = tree.reeliminate(order, arriving, factor_top if len(order) >= self.dense_from else None)
        tree.back_substitute(tree.top_order, orphans, self.wildfire)
        return len(top), ""

    def run(self, steps: int | None = None) -> Array:
        """Process ``steps`` more arrivals (default all) and return the estimate (N, 3)."""
        stop = self.graph.n_poses if steps is None else min(self.graph.n_poses, self.next_pose + steps)
        while self.next_pose < stop:
            self.step()
        return self.estimate()

    def delta(self) -> Array:
        """The exact ``delta`` (N, 3) of ``R delta = c`` by a full back-substitution (zero for poses not arrived).

        Computed in a new array: the smoother's own ``delta``, kept by partial back-substitution and read by
        the relinearization check, is left as it is, so looking at the solution does not change the stream.
        """
        return self.tree.solve_all(store=False)

    def estimate(self) -> Array:
        """The current estimate ``theta ⊕ delta`` of every arrived pose (N, 3); later rows keep theta."""
        x = self.theta.copy()
        nodes = self.tree.nodes
        if len(nodes):
            x[nodes] = self._retract(x[nodes], self.delta()[nodes])
        return x

    def finish(self, tol: float = 1e-8, max_rebuilds: int = 10) -> Array:
        """Relinearize every pose until ``delta`` is below ``tol`` everywhere; return the estimate (N, 3).

        During the stream the estimate carries the linearization error of a ``delta`` up to the threshold;
        at the end (or whenever an exact answer is wanted) a few whole-factor rebuilds, which are Gauss-Newton
        iterations (with a kernel, reweighted ones), remove it.
        """
        tree = self.tree
        for _ in range(max_rebuilds):
            nodes = tree.nodes
            if not len(nodes) or np.abs(tree.solve_all()[nodes]).max() < tol:  # exact delta, kept for the step
                break
            self.theta[nodes] = self._retract(self.theta[nodes], tree.delta[nodes])
            self._linearize(np.asarray(self.edges, np.int64))
            rebuild(tree, nodes, np.asarray(self.edges, np.int64), nodes[-1:])
            self.rebuilds += 1
        return self.estimate()

    def cost(self, poses: ArrayLike | None = None) -> float:
        """The problem's objective (robust cost with a kernel, priors included) at ``poses`` (default the estimate)."""
        x = self.estimate() if poses is None else self.graph.checked_poses(poses)
        p = self.problem
        equations = NormalEquations(self.graph, self.anchor, self.priors, p.error, p.update)
        return float(robust.robustify(equations, p.kernel, p.kernel_scale, p.robust_edges).cost(x))

    def step_times(self) -> Array:
        """Wall time of each step so far (s), shape (steps,)."""
        return np.array([h.seconds for h in self.history])

    def elimination_order(self) -> IntArray:
        """The poses in the current elimination order (the root, the newest pose, last)."""
        return self.tree.nodes
