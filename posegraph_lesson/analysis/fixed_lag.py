r"""A fixed-lag (sliding-window) smoother with a marginalization prior, and first-estimate Jacobians.

Poses arrive in row order; the last ``window`` of them stay in the window between arrivals (an arrival's
Gauss-Newton runs on them and the new pose), older ones are eliminated by the Schur complement
(:func:`posegraph_lesson.analysis.marginalization.schur_complement`), and what they told the rest stays as
a dense quadratic prior ``2 g^T d + d^T H d`` on their neighbours. The prior's ``H`` is frozen: it holds
Jacobians evaluated where the eliminated factors were linearized.

**Consistency** (Huang, Mourikis and Roumeliotis 2009/2010; Leutenegger et al. 2015, OKVIS). With only
relative measurements the objective does not change under a common rigid motion of every pose: at any point
``x`` the three global-frame (gauge) directions :func:`gauge_basis` ``N(x)`` are in the null space of every
edge's linearization *at x*. A frozen prior has the null space ``N(x0)`` of the point it was built at; edges
relinearized at the current ``x`` have ``N(x)``. Their sum has neither once ``x`` moved: the window gains
information along the global heading that no measurement carries (the two translations stay null, because
in the lesson's additive coordinates their direction does not depend on ``x``). **First-estimate
Jacobians** (``jacobians="first"``) evaluate every Jacobian of a pose that entered a prior at the estimate it
had then, while residuals use the current estimate: all the factors then share one linearization point per
pose, and ``N`` of those points stays in the null space of the window's ``H``.

Conventions: the lesson's additive ``[x, y, theta]``, ``F = sum e^T Omega e`` (no 1/2), pose-major states.
Dense linear algebra: meant for windows of a few dozen poses.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core import se2
from ..core.graph import PoseGraph
from ..optimize.linearize import error_model
from .arrivals import arrival_steps, chained_pose
from .marginalization import schur_complement, state_indices

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def gauge_basis(poses: ArrayLike) -> Array:
    """Orthonormal basis (3K, 3) of the global-frame directions at poses (K, 3), in additive coordinates.

    Columns: a common x translation, a common y translation, and a common rotation about the poses'
    centroid (pose k moves by ``[-(y_k - ȳ), x_k - x̄, 1]``). Every edge's error is unchanged by these
    motions, so each lies in the null space of its linearization at ``poses``.
    """
    x = np.asarray(poses, dtype=float).reshape(-1, 3)
    c = x[:, :2] - x[:, :2].mean(0)
    N = np.zeros((len(x), 3, 3))
    N[:, 0, 0] = N[:, 1, 1] = 1.0
    N[:, :, 2] = np.c_[-c[:, 1], c[:, 0], np.ones(len(x))]
    q, _ = np.linalg.qr(N.reshape(-1, 3))
    return q


@dataclass
class LinearPrior:
    """A dense Gaussian factor on some poses, left by marginalization: ``2 g^T d + d^T H d`` (+ const).

    ``d = x[rows] - x0`` stacked pose-major, headings wrapped. Quadratic in additive coordinates, so
    re-centring it at another point is exact (:meth:`at`).

    Attributes
    ----------
    rows : ndarray of int, shape (K,)
    x0 : ndarray, shape (K, 3)
        The expansion point of the quadratic.
    H : ndarray, shape (3K, 3K)
    g : ndarray, shape (3K,)
    """

    rows: IntArray
    x0: Array
    H: Array
    g: Array

    def offset(self, poses: Array) -> Array:
        d = np.asarray(poses, dtype=float)[self.rows] - self.x0
        d[:, 2] = se2.wrap(d[:, 2])
        return d.reshape(-1)

    def at(self, poses: Array) -> tuple[Array, Array]:
        """``H`` and the gradient ``g + H d`` of the factor at ``poses`` (N, 3)."""
        return self.H, self.g + self.H @ self.offset(poses)


@dataclass
class WindowStep:
    """The window after one arrival's Gauss-Newton: its pose rows (K,), their estimate (K, 3), its H (3K, 3K)."""

    rows: IntArray
    poses: Array
    H: Array


@dataclass
class SlidingWindowResult:
    """What :func:`sliding_window` returns.

    Attributes
    ----------
    poses : ndarray, shape (N, 3)
        Window poses at their final estimate; earlier poses at their estimate when they were marginalized.
    window : ndarray of int
        Pose rows in the final window.
    dropped_edges : ndarray of int
        Edges that arrived when one of their poses was already marginalized (lost information).
    prior : LinearPrior or None
        The final marginalization prior.
    steps : list of WindowStep
        The window after every arrival (its information matrix includes the prior).
    """

    poses: Array
    window: IntArray
    dropped_edges: IntArray
    prior: LinearPrior | None = None
    steps: list[WindowStep] = field(default_factory=list)


def _window_system(graph, x, x_jac, edges, var, prior, fun, jac):
    """Dense H (n, n), g (n,) over the variables ``var`` (pose row -> first index, -1 if none).

    Residuals at ``x``, Jacobians at ``x_jac`` (the same array unless first-estimate Jacobians are used).
    """
    n = 3 * int((var >= 0).sum())
    H, g = np.zeros((n, n)), np.zeros(n)
    i, j = graph.i[edges], graph.j[edges]
    e = fun(x[i], x[j], graph.z[edges])
    A, B = jac(x_jac[i], x_jac[j], graph.z[edges])
    Om = graph.info[edges]
    ends, J = (i, j), (A, B)
    for a in (0, 1):
        va = var[ends[a]]
        hit = va >= 0  # edges whose end ``a`` is a variable
        ra = va[hit, None] + np.arange(3)
        JtO = np.einsum("mki,mkl->mil", J[a][hit], Om[hit])  # J_a^T Omega, (m, 3, 3)
        np.add.at(g, ra, np.einsum("mil,ml->mi", JtO, e[hit]))
        for b in (0, 1):
            vb = var[ends[b]][hit]
            both = vb >= 0
            rb = vb[both, None] + np.arange(3)
            blocks = np.einsum("mil,mlj->mij", JtO[both], J[b][hit][both])
            np.add.at(H, (ra[both][:, :, None], rb[:, None, :]), blocks)
    if prior is not None:
        Hp, gp = prior.at(x)
        s = state_indices(var, prior.rows)
        H[np.ix_(s, s)] += Hp
        g[s] += gp
    return H, g


@dataclass
class _Window:
    """The smoother's state between arrivals."""

    graph: PoseGraph
    x: Array
    anchor: int | None
    first: Array  # first estimates (N, 3), used for Jacobians where ``frozen`` is set
    frozen: NDArray[np.bool_]
    prior: LinearPrior | None
    model: tuple
    active: list[int] = field(default_factory=list)
    live: list[int] = field(default_factory=list)

    def jacobian_points(self) -> Array:
        return np.where(self.frozen[:, None], self.first, self.x)

    def solve(self, iterations: int, step_tol: float) -> Array:
        """Gauss-Newton on the window; minimum-norm steps when no anchor or prior holds the frame."""
        var = -np.ones(self.graph.n_poses, np.int64)
        var[self.active] = 3 * np.arange(len(self.active))
        for _ in range(iterations):
            H, g = _window_system(self.graph, self.x, self.jacobian_points(), np.array(self.live, np.int64), var,
                                  self.prior, *self.model)
            dx = -np.linalg.solve(H, g) if self.anchor is not None else -np.linalg.lstsq(H, g, rcond=1e-10)[0]
            self.x[self.active] += dx.reshape(-1, 3)
            self.x[self.active, 2] = se2.wrap(self.x[self.active, 2])
            if np.linalg.norm(dx) < step_tol:
                break
        return _window_system(self.graph, self.x, self.jacobian_points(), np.array(self.live, np.int64), var,
                              self.prior, *self.model)[0]

    def eliminate(self, lin: Array | None, fej: bool) -> None:
        """Eliminate the oldest window pose; its live edges and the prior become a prior on the rest."""
        r = self.active.pop(0)
        touching = [k for k in self.live if r in (int(self.graph.i[k]), int(self.graph.j[k]))]
        self.live = [k for k in self.live if k not in touching]
        rows = {int(self.graph.i[k]) for k in touching} | {int(self.graph.j[k]) for k in touching}
        if self.prior is not None:
            rows |= set(self.prior.rows.tolist())
        rows -= {r, self.anchor}  # the anchor is known exactly: not a variable of the prior
        order = [r] + sorted(rows)
        if fej:  # a pose entering a prior keeps this estimate for its Jacobians from now on
            new = np.array([p for p in order if not self.frozen[p]], np.int64)
            self.first[new], self.frozen[new] = self.x[new], True
        x_res = self.x if lin is None else lin
        x_jac = self.jacobian_points() if lin is None else lin
        var = -np.ones(self.graph.n_poses, np.int64)
        var[order] = 3 * np.arange(len(order))
        H, g = _window_system(self.graph, x_res, x_jac, np.array(touching, np.int64), var, self.prior, *self.model)
        S, g_s = schur_complement(H, np.arange(3, 3 * len(order)), g)
        kept = np.array(order[1:], np.int64)
        self.prior = LinearPrior(kept, np.asarray(x_res, dtype=float)[kept].copy(), S, g_s)


def sliding_window(
    graph: PoseGraph,
    window: int,
    *,
    anchor: int | None = 0,
    prior_info: ArrayLike | None = None,
    jacobians: str = "current",
    linearize_at: ArrayLike | None = None,
    iterations: int = 10,
    step_tol: float = 1e-10,
    error: str = "lesson",
) -> SlidingWindowResult:
    """A fixed-lag smoother: poses arrive in row order, the last ``window`` are kept, older ones marginalized.

    At step t pose t arrives (initialized by chaining the file's relative guess onto pose t-1) with the
    edges whose later end is t. Gauss-Newton runs on the window with the marginalization prior; then the
    oldest window pose is eliminated: its edges and the prior are linearized, the pose is removed by the
    Schur complement, and a new dense prior on its neighbours and the old prior's poses is left. An edge that
    arrives after one of its poses was eliminated cannot be used: it is dropped (and reported).

    Parameters
    ----------
    graph : PoseGraph
        Poses in arrival order (row order).
    window : int
        Number of poses kept between arrivals (>= 1): an arrival's Gauss-Newton runs on these and the new
        pose, then the oldest leaves when there are more than ``window``.
    anchor : int or None
        The pose held fixed (known exactly; edges to it are never dropped). None: no pose is fixed, pose 0
        is a variable like the others and only ``prior_info`` (if given) holds the global frame.
    prior_info : array_like, shape (3, 3), optional
        With ``anchor=None``: a Gaussian prior on pose 0 at ``graph.poses[0]`` with this information.
    jacobians : {"current", "first"}
        Where the Jacobians of a pose that entered a marginalization prior are evaluated: at the current
        estimate (relinearized against the frozen prior), or at its first estimate, the one it had when it
        entered (first-estimate Jacobians, consistent).
    linearize_at : array_like, shape (N, 3), optional
        Linearize the eliminated factors here instead of at the current estimate (e.g. at the batch
        optimum: then, with no dropped edge, the final window equals the batch solution).
    iterations, step_tol : Gauss-Newton per step.
    error : {"lesson", "logmap"}

    Returns
    -------
    SlidingWindowResult
    """
    if window < 1:
        raise ValueError(f"window must hold at least one pose, got {window}")
    if jacobians not in ("current", "first"):
        raise ValueError(f"jacobians must be 'current' or 'first', got {jacobians!r}")
    if prior_info is not None and anchor is not None:
        raise ValueError("prior_info is a prior on pose 0 for anchor=None; with an anchor pose 0 is known exactly")
    if linearize_at is not None and jacobians == "first":
        raise ValueError("linearize_at fixes every linearization point already; it takes no jacobians='first'")
    N, lin = graph.n_poses, None if linearize_at is None else np.asarray(linearize_at, dtype=float)
    w = _Window(graph, graph.poses.copy(), anchor, np.zeros((N, 3)), np.zeros(N, bool), None, error_model(error))
    if prior_info is not None:
        w.prior = LinearPrior(np.array([0]), graph.poses[:1].copy(), np.asarray(prior_info, float), np.zeros(3))
        w.first[0], w.frozen[0] = graph.poses[0], jacobians == "first"
    arrival, eliminated = arrival_steps(graph, [] if anchor is None else anchor), np.zeros(N, bool)
    dropped: list[int] = []
    steps: list[WindowStep] = []
    for t in range(N):
        if t == anchor:
            continue
        if t >= 1:  # chain the file's relative guess onto the current estimate of t-1
            w.x[t] = chained_pose(w.x[t - 1], graph.poses, t)
        w.active.append(t)
        for k in np.flatnonzero(arrival == t).tolist():
            (dropped if eliminated[graph.i[k]] or eliminated[graph.j[k]] else w.live).append(k)
        H = w.solve(iterations, step_tol)
        steps.append(WindowStep(np.array(w.active, np.int64), w.x[w.active].copy(), H))
        if len(w.active) > window:
            eliminated[w.active[0]] = True
            w.eliminate(lin, jacobians == "first")
    return SlidingWindowResult(w.x, np.array(w.active, np.int64), np.array(sorted(dropped), np.int64), w.prior, steps)
