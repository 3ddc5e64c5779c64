"""Synthetic pose graphs: the lesson's arc (section 5), a seeded M3500-like Manhattan world, two laps of a circle.

Every generator returns ``(graph, truth)``: a :class:`~posegraph_lesson.core.graph.PoseGraph` whose
``poses`` are the initial guess (odometry chained from the first pose, as in the lesson) and the
ground-truth poses, shape ``(N, 3)``. Measurements are made in one place, :func:`measure`:
``z = relative_pose(truth_i, truth_j) + N(0, diag(s_xy^2, s_xy^2, s_th^2))``, angle wrapped.
:func:`add_outliers` (from :mod:`posegraph_lesson.core.outliers`) appends wrong loop closures to any graph.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import se2
from .graph import PoseGraph
from .outliers import OUTLIER_KINDS, add_outliers  # noqa: F401  (the generators' public names)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
RngLike = np.random.Generator | int | None


def information_matrix(sigma_xy: float, sigma_theta: float) -> Array:
    """``Omega = Sigma^-1 = diag(1/s_xy^2, 1/s_xy^2, 1/s_th^2)``, shape (3, 3).

    A zero sigma (noise-free data) gets weight 1 instead of infinity.
    """
    sig = np.array([sigma_xy, sigma_xy, sigma_theta], dtype=float)
    if np.any(sig < 0):
        raise ValueError(f"noise standard deviations must be >= 0, got {sigma_xy}, {sigma_theta}")
    if np.all(sig > 0):
        return np.linalg.inv(np.diag(sig**2))  # the lesson's np.linalg.inv(Sigma)
    w = np.ones(3)
    np.divide(1.0, sig**2, out=w, where=sig > 0)
    return np.diag(w)


def measure(
    truth: ArrayLike,
    edges_i: ArrayLike,
    edges_j: ArrayLike,
    sigma_xy: float,
    sigma_theta: float,
    rng: RngLike = None,
) -> Array:
    """Noisy relative-pose measurements of the edges ``i -> j`` of a ground truth.

    One draw of 3 normals per edge, in edge order (the stream of the lesson's per-edge
    ``rng.normal(0.0, [s_xy, s_xy, s_th])`` calls), then the angle is wrapped.

    Parameters
    ----------
    truth : array_like, shape (N, 3)
    edges_i, edges_j : array_like of int, shape (M,)
    sigma_xy, sigma_theta : float
        Noise standard deviations (0 allowed).
    rng : numpy Generator, int seed or None

    Returns
    -------
    z : ndarray, shape (M, 3)
    """
    x = np.asarray(truth, dtype=float).reshape(-1, 3)
    i = np.asarray(edges_i, dtype=np.int64).reshape(-1)
    j = np.asarray(edges_j, dtype=np.int64).reshape(-1)
    gen = np.random.default_rng(rng)
    z = se2.relative_pose(x[i], x[j])
    z = z + gen.normal(0.0, [sigma_xy, sigma_xy, sigma_theta], size=(len(i), 3))
    z[:, 2] = se2.wrap(z[:, 2])
    return z


def make_graph(
    truth: ArrayLike,
    edges_i: ArrayLike,
    edges_j: ArrayLike,
    sigma_xy: float,
    sigma_theta: float,
    rng: RngLike = None,
    *,
    poses: ArrayLike | None = None,
    name: str = "",
) -> PoseGraph:
    """A pose graph measuring ``edges_i -> edges_j`` on ``truth`` with Gaussian noise.

    Parameters
    ----------
    truth : array_like, shape (N, 3)
        Ground-truth poses.
    edges_i, edges_j : array_like of int, shape (M,)
        Edge ends (row indices).
    sigma_xy, sigma_theta : float
        Noise standard deviations; every edge gets ``Omega = inv(diag(s_xy^2, s_xy^2, s_th^2))``
        (:func:`information_matrix`).
    rng : numpy Generator, int seed or None
        Source of the noise (:func:`measure`).
    poses : array_like, shape (N, 3), optional
        The graph's estimate; default: a copy of ``truth``.
    name : str

    Returns
    -------
    PoseGraph
    """
    x = np.asarray(truth, dtype=float).reshape(-1, 3)
    z = measure(x, edges_i, edges_j, sigma_xy, sigma_theta, rng)
    info = np.broadcast_to(information_matrix(sigma_xy, sigma_theta), (len(z), 3, 3))
    est = x.copy() if poses is None else poses
    return PoseGraph(est, edges_i, edges_j, z, info, name=name)


def odometry_chain(z: ArrayLike, start: ArrayLike = (0.0, 0.0, 0.0)) -> Array:
    """Chain relative poses: ``x_0 = start``, ``x_{k+1} = x_k (+) z_k`` (the lesson's initial guess).

    Vectorized: headings by a cumulative sum, then positions by a cumulative sum of the steps
    rotated into the world frame.

    Parameters
    ----------
    z : array_like, shape (K, 3)
        Odometry ``z_k`` from pose k to pose k+1, in the frame of pose k.
    start : array_like, shape (3,)

    Returns
    -------
    ndarray, shape (K + 1, 3)
        Angles wrapped to ``(-pi, pi]``.
    """
    u = np.asarray(z, dtype=float).reshape(-1, 3)
    s = np.asarray(start, dtype=float).reshape(3)
    theta = s[2] + np.concatenate([[0.0], np.cumsum(u[:, 2])])
    c, sn = np.cos(theta[:-1]), np.sin(theta[:-1])
    steps = np.stack([c * u[:, 0] - sn * u[:, 1], sn * u[:, 0] + c * u[:, 1]], axis=-1)
    t = s[:2] + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    return np.concatenate([t, se2.wrap(theta)[:, None]], axis=1)


def lesson_arc(
    n: int = 30, noise_xy: float = 0.02, noise_theta: float = 0.01, seed: int = 7
) -> tuple[PoseGraph, Array]:
    """The lesson's ``make_synthetic_pose_graph`` (section 5): an arc, odometry and one loop closure.

    Truth: ``x_k = x_{k-1} + 0.5 cos(0.1 k)``, ``y_k = y_{k-1} + 0.5 sin(0.1 k)``,
    ``theta_k = wrap(0.05 k)``. Edges: odometry ``k -> k+1`` for ``k = 0..n-2``, then the loop
    closure ``0 -> n-1``; noise drawn from ``np.random.default_rng(seed)`` edge by edge in that
    order (so the defaults reproduce the lesson's run, ``N=30``); ``Omega = inv(diag(s_xy^2,
    s_xy^2, s_th^2))`` on every edge. Noise 0 gives exact measurements (and unit weights).

    Parameters
    ----------
    n : int
        Number of poses (>= 2).
    noise_xy, noise_theta : float
        Noise standard deviations (metres, radians).
    seed : int

    Returns
    -------
    graph : PoseGraph
        ``n`` poses, ``n`` edges; ``poses`` is the odometry-chained initial guess ``X0``.
    truth : ndarray, shape (n, 3)
    """
    if n < 2:
        raise ValueError(f"lesson_arc needs n >= 2 poses, got {n}")
    k = np.arange(1, n)
    truth = np.zeros((n, 3))
    truth[1:, 0] = np.cumsum(0.5 * np.cos(0.1 * k))
    truth[1:, 1] = np.cumsum(0.5 * np.sin(0.1 * k))
    truth[:, 2] = se2.wrap(0.05 * np.arange(n))
    ei = np.concatenate([np.arange(n - 1), [0]])
    ej = np.concatenate([np.arange(1, n), [n - 1]])
    name = f"lesson_arc(n={n}, noise_xy={noise_xy}, noise_theta={noise_theta}, seed={seed})"
    graph = make_graph(truth, ei, ej, noise_xy, noise_theta, np.random.default_rng(seed), name=name)
    graph.poses = odometry_chain(graph.z[: n - 1])
    return graph, truth


# Unit steps along the four Manhattan headings 0, 90, 180, 270 degrees.
_DIRS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int64)


def _fold(p: IntArray, size: int) -> IntArray:
    """Reflect integer coordinates into ``[0, size]`` (a triangle wave; unit steps stay unit steps)."""
    return size - np.abs(np.mod(p, 2 * size) - size)


def manhattan_world(
    n_poses: int,
    *,
    seed: int = 0,
    loop_probability: float = 0.4,
    max_closures: int = 2,
    noise_xy: float = 0.05,
    noise_theta: float = 0.01,
    turn_probability: float = 0.3,
    grid_size: int | None = None,
) -> tuple[PoseGraph, Array]:
    """A seeded M3500-like world: a random walk on a unit grid with loop closures at revisited cells.

    The robot drives 1 m forward, then turns by 0 or +-90 degrees (``turn_probability`` for a
    turn, left and right alike), inside a square of ``grid_size`` cells a side (default about
    ``sqrt(n_poses / 4)``); at a wall it turns back (the walk is reflected). Odometry
    edges ``k -> k+1`` measure ``(1, 0, turn)``. A pose standing on a cell visited before gets up to
    ``max_closures`` loop closures, each with probability ``loop_probability``, to earlier visits
    chosen uniformly (duplicates merged); edge ``i -> j`` with ``i`` the earlier pose. With the
    defaults the graph has about 1.5 edges per pose (M3500: 5453 / 3500 = 1.56).

    Everything is vectorized (a stable sort groups the visits of each cell), so a world of 100,000
    poses stays cheap to make.

    Parameters
    ----------
    n_poses : int
        Number of poses N (>= 2).
    seed : int
        Seeds the walk, the closure choice and the noise; equal seeds give equal graphs.
    loop_probability : float
        Probability of each of the ``max_closures`` closure draws at a revisiting pose.
    max_closures : int
        Cap on loop closures per pose.
    noise_xy, noise_theta : float
        Measurement noise standard deviations (metres, radians), odometry and closures alike;
        ``Omega = diag(1/s_xy^2, 1/s_xy^2, 1/s_th^2)``. 0 allowed (exact data, unit weights).
    turn_probability : float
        Probability of a 90-degree turn after each step.
    grid_size : int, optional
        Side of the square world, in cells.

    Returns
    -------
    graph : PoseGraph
        ``poses`` is the odometry-chained initial guess from ``truth[0] = (0, 0, 0)``; the first
        ``N - 1`` edges are the odometry in order, then the loop closures sorted by ``(j, i)``.
    truth : ndarray, shape (N, 3)
        Grid positions (pose 0 at the origin), headings multiples of pi/2.
    """
    n = int(n_poses)
    if n < 2:
        raise ValueError(f"manhattan_world needs n_poses >= 2, got {n_poses}")
    if not 0.0 <= loop_probability <= 1.0 or not 0.0 <= turn_probability <= 1.0:
        raise ValueError("loop_probability and turn_probability must be in [0, 1]")
    size = int(grid_size) if grid_size is not None else max(2, int(round(np.sqrt(n / 4.0))))
    if size < 1:
        raise ValueError(f"grid_size must be >= 1, got {grid_size}")
    rng = np.random.default_rng(seed)

    # Unfolded walk: heading h_k is the direction of step k -> k+1 (k = 0..n-2).
    u = rng.random(n - 2)
    turns = np.where(u < turn_probability / 2, 1, np.where(u < turn_probability, -1, 0))
    h = np.mod(np.concatenate([[0], np.cumsum(turns)]), 4)
    centre = size // 2
    walk = centre + np.concatenate([np.zeros((1, 2), np.int64), np.cumsum(_DIRS[h], axis=0)])
    cells_xy = _fold(walk, size)  # (n, 2) grid cells inside [0, size]^2

    # Headings in the folded (reflected) world: the direction of each actual step.
    d = np.diff(cells_xy, axis=0)
    g = np.where(d[:, 0] == 1, 0, np.where(d[:, 1] == 1, 1, np.where(d[:, 0] == -1, 2, 3)))
    g = np.concatenate([g, g[-1:]])
    truth = np.empty((n, 3))
    truth[:, :2] = cells_xy - cells_xy[0]
    truth[:, 2] = se2.wrap(g * (np.pi / 2))

    # Loop closures: group the visits of each cell (time order inside a group) by a stable sort.
    cell = cells_xy[:, 0] * (size + 1) + cells_xy[:, 1]
    order = np.argsort(cell, kind="stable")
    sc = cell[order]
    new = np.concatenate([[True], sc[1:] != sc[:-1]])
    start = np.flatnonzero(new)[np.cumsum(new) - 1]  # group start of each sorted position
    rank = np.arange(n) - start  # number of earlier visits of the same cell
    take = rng.random((n, max_closures)) < loop_probability
    pick = np.floor(rng.random((n, max_closures)) * rank[:, None]).astype(np.int64)
    ok = take & (rank[:, None] > 0)
    rows, _ = np.nonzero(ok)
    lc_i = order[start[rows] + pick[ok]]
    lc_j = order[rows]
    key = np.unique(lc_j * n + lc_i)  # merge duplicates; sorted by (j, i)
    lc_j, lc_i = key // n, key % n

    ei = np.concatenate([np.arange(n - 1), lc_i])
    ej = np.concatenate([np.arange(1, n), lc_j])
    name = f"manhattan_world(n_poses={n}, seed={seed})"
    graph = make_graph(truth, ei, ej, noise_xy, noise_theta, rng, name=name)
    graph.poses = odometry_chain(graph.z[: n - 1], start=truth[0])
    return graph, truth


def loop_world(n_loops: int, *, n_per_lap: int = 40, radius: float = 5.0,
               odometry_sigma: tuple[float, float] = (0.05, 0.02),
               closure_sigma: tuple[float, float] = (0.02, 0.005), seed: int = 4) -> tuple[PoseGraph, Array]:
    """A robot driving two laps of a circle, with ``n_loops`` loop closures from lap 2 back to lap 1.

    Truth: ``2 n_per_lap`` poses evenly spaced on a circle of ``radius`` metres, heading along the
    tangent. Odometry edges ``k -> k+1`` (noise ``odometry_sigma`` = (metres, radians)) are measured
    first, so the odometry and hence the initial guess are the same for every ``n_loops``; then the
    closures ``k -> k + n_per_lap`` (noise ``closure_sigma``, a scan matcher more precise than the
    wheels) for ``n_loops`` values of ``k`` spread evenly over the first lap, starting at ``k = 0``.
    Each edge's information is ``Omega = Sigma^-1`` of its own noise (:func:`information_matrix`).

    Returns
    -------
    graph : PoseGraph
        ``poses`` is the odometry-chained guess from the true first pose.
    truth : ndarray, shape (2 n_per_lap, 3)
    """
    n_loops = int(n_loops)
    if not 0 <= n_loops <= n_per_lap:
        raise ValueError(f"n_loops must be between 0 and n_per_lap={n_per_lap}, got {n_loops}")
    n = 2 * n_per_lap
    phi = 2.0 * np.pi * np.arange(n) / n_per_lap
    truth = np.stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi)), se2.wrap(phi)], axis=1)
    k = np.unique(np.round(np.linspace(0, n_per_lap - 1, n_loops)).astype(np.int64))
    rng = np.random.default_rng(seed)
    z_odo = measure(truth, np.arange(n - 1), np.arange(1, n), *odometry_sigma, rng)
    z_lc = measure(truth, k, k + n_per_lap, *closure_sigma, rng)
    info = np.concatenate([
        np.broadcast_to(information_matrix(*odometry_sigma), (n - 1, 3, 3)),
        np.broadcast_to(information_matrix(*closure_sigma), (len(k), 3, 3)),
    ])
    graph = PoseGraph(
        odometry_chain(z_odo, start=truth[0]),
        np.concatenate([np.arange(n - 1), k]), np.concatenate([np.arange(1, n), k + n_per_lap]),
        np.concatenate([z_odo, z_lc]), info, name=f"loop_world(n_loops={n_loops})",
    )
    return graph, truth


def random_information(rng: np.random.Generator, m: int, scale: float = 20.0) -> Array:
    """Random symmetric positive definite 3x3 information matrices with off-diagonal terms.

    Returns
    -------
    ndarray, shape (m, 3, 3)
        ``scale`` times ``L L^T + 0.2 I`` with ``L = I + 0.4 N(0, 1)``, each scaled by U(0.5, 2).
    """
    L = np.eye(3) + 0.4 * rng.normal(size=(m, 3, 3))
    info = np.einsum("mij,mkj->mik", L, L) + 0.2 * np.eye(3)
    return scale * info * rng.uniform(0.5, 2.0, size=(m, 1, 1))


def random_graph(rng: np.random.Generator, n: int = 6, loops: int = 2, *, noise: float = 1.0,
                 offset: float = 1.0) -> tuple[PoseGraph, Array]:
    """A small random pose graph with full (non-diagonal) information matrices.

    Truth: a random walk of ``n`` poses (steps 0.5-1.5 m, turns up to 0.8 rad, random start).
    Edges: the odometry chain plus ``loops`` random loop closures, measured from the truth with
    noise (``noise`` times 0.05 m / 0.02 rad); the estimate is the truth perturbed by ``offset``
    times 0.1 m / 0.05 rad.

    Returns
    -------
    graph : PoseGraph
        ``poses`` is the perturbed estimate; ``info`` from :func:`random_information`.
    truth : ndarray, shape (n, 3)
    """
    truth = np.zeros((n, 3))
    truth[0, :] = rng.uniform(-2.0, 2.0, size=3)
    truth[0, 2] = rng.uniform(-np.pi, np.pi)
    for k in range(1, n):
        step = np.array([rng.uniform(0.5, 1.5), rng.uniform(-0.3, 0.3), rng.uniform(-0.8, 0.8)])
        truth[k] = se2.compose(truth[k - 1], step)
    ei, ej = list(range(n - 1)), list(range(1, n))
    pairs = [(a, b) for a in range(n) for b in range(a + 2, n)]
    for idx in rng.permutation(len(pairs))[: min(loops, len(pairs))]:
        ei.append(pairs[idx][0])
        ej.append(pairs[idx][1])
    ei_a, ej_a = np.array(ei), np.array(ej)
    z = se2.relative_pose(truth[ei_a], truth[ej_a]) + noise * rng.normal(0.0, [0.05, 0.05, 0.02], (len(ei), 3))
    z[:, 2] = se2.wrap(z[:, 2])
    est = truth + offset * rng.normal(0.0, [0.1, 0.1, 0.05], (n, 3))
    est[:, 2] = se2.wrap(est[:, 2])
    return PoseGraph(est, ei_a, ej_a, z, random_information(rng, len(ei))), truth
