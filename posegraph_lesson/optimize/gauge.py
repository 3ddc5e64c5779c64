"""Gauge freedom: what fixes the global frame, and how to see it in H.

Relative measurements do not see a global rigid motion of all poses (Proposition 2 of the lesson),
so without an anchor or a prior H has a null space: three directions (global x, y, yaw) for each
connected piece of the graph.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import connected_components

from ..core.graph import PoseGraph
from ..core.se2 import as_poses, compose
from .linearize import Prior
from .problem import Problem, default_anchors

Array = NDArray[np.float64]


def connected_pieces(graph: PoseGraph) -> tuple[int, NDArray[np.int64]]:
    """Number of connected pieces of the graph and the piece label of each pose (N,)."""
    n = graph.n_poses
    adj = sp.coo_matrix((np.ones(graph.n_edges), (graph.i, graph.j)), shape=(n, n))
    k, labels = connected_components(adj, directed=False)
    return int(k), labels.astype(np.int64)


def gauge_fix(
    graph: PoseGraph | Problem,
    poses: ArrayLike | None = None,
    gauge: str | None = None,
    anchor: int | Sequence[int] | None = None,
    prior_info: ArrayLike | None = None,
    require: bool = True,
) -> tuple[NDArray[np.int64], list[Prior]]:
    """The anchored poses and priors that fix the global frame.

    ``gauge_fix(problem)`` takes everything from a :class:`~posegraph_lesson.optimize.problem.Problem`
    (priors centred on ``poses``, default the problem's initial guess); the keyword form
    ``gauge_fix(graph, poses, gauge, anchor, prior_info)`` says it all explicitly.

    Parameters
    ----------
    graph : PoseGraph or Problem
    poses : array_like, shape (N, 3), optional
        Where a prior is centred (the initial guess; default ``graph.poses`` or ``problem.initial_poses``).
    gauge : {"anchor", "prior", "none"}, optional
        With a graph (default "anchor"). ``"anchor"`` holds poses fixed (left out of the state vector);
        ``"prior"`` adds a Gaussian prior with information ``prior_info`` (default the identity) on
        each of those poses; ``"none"`` fixes nothing (H is then singular; only LM's damping makes it
        solvable).
    anchor : int or sequence of int, optional
        With a graph: row indices to anchor. Default :func:`~posegraph_lesson.optimize.problem.default_anchors`
        (the file's ``FIX`` poses, else pose 0).
    prior_info : array_like (3, 3), optional
        With a graph: the prior's information.
    require : bool
        Raise when some connected piece of the graph is left without an anchor or prior.

    Returns
    -------
    fixed : ndarray of int
        Rows held fixed (empty unless ``gauge="anchor"``).
    priors : list of Prior

    Raises
    ------
    ValueError
        With ``require``, when the system would be singular, saying why; options given with a Problem.
    """
    if isinstance(graph, Problem):
        if gauge is not None or anchor is not None or prior_info is not None:
            raise ValueError("gauge_fix(problem): the gauge, anchor and prior_info come from the problem")
        problem = graph
        x = problem.graph.checked_poses(problem.initial_poses if poses is None else poses)
        return _gauge_fix(problem.graph, x, problem.gauge, problem.anchors, problem.prior_info, require)
    x = graph.checked_poses(poses)
    return _gauge_fix(graph, x, gauge or "anchor", default_anchors(graph, anchor), prior_info, require)


def _gauge_fix(graph: PoseGraph, x: Array, gauge: str, anchors: NDArray[np.int64], prior_info: ArrayLike | None,
               require: bool) -> tuple[NDArray[np.int64], list[Prior]]:
    if gauge == "anchor" and len(np.unique(anchors)) >= graph.n_poses:
        raise ValueError(f"all {graph.n_poses} poses are anchored: nothing is left to optimize")
    if gauge == "none":
        if require:
            raise ValueError(
                "no gauge fix: relative measurements leave a global x, y and yaw free, so H has a "
                "3-dimensional null space (per connected piece) and H dx = -g has no unique solution; "
                "anchor a pose (gauge='anchor') or add a prior (gauge='prior')"
            )
        return np.zeros(0, np.int64), []
    if gauge == "anchor":
        fixed, priors = np.unique(anchors), []
    elif gauge == "prior":
        info = np.eye(3) if prior_info is None else _prior_information(prior_info)
        fixed, priors = np.zeros(0, np.int64), [Prior(int(a), x[int(a)].copy(), info) for a in anchors]
    else:
        raise ValueError(f"unknown gauge {gauge!r}; use 'anchor', 'prior' or 'none'")
    if require:
        _check_every_piece_held(graph, anchors)
    return fixed, priors


def _check_every_piece_held(graph: PoseGraph, anchors: NDArray[np.int64]) -> None:
    """A ValueError naming the connected pieces of the graph that no anchor or prior holds."""
    k, labels = connected_pieces(graph)
    held = set(labels[anchors].tolist())
    loose = [p for p in range(k) if p not in held]
    if loose:
        first = [int(np.flatnonzero(labels == p)[0]) for p in loose[:5]]
        raise ValueError(
            f"H is singular: the graph falls into {k} disconnected pieces and "
            f"{'one of them has' if len(loose) == 1 else f'{len(loose)} of them have'} no anchor or prior "
            f"(each leaves a 3-dimensional null space); pieces without one "
            f"start at pose rows {first}{' ...' if len(loose) > 5 else ''}. Join them with edges or "
            f"anchor one pose in each (anchor=[...])"
        )


def _prior_information(prior_info: ArrayLike) -> Array:
    """``prior_info`` as a (3, 3) array, or a ValueError unless it is finite, symmetric and positive definite."""
    info = np.array(prior_info, dtype=float)
    if info.shape != (3, 3):
        raise ValueError(f"prior_info must be a 3x3 information matrix, got shape {info.shape}")
    if not np.all(np.isfinite(info)):
        raise ValueError("prior_info contains NaN or inf")
    if not np.allclose(info, info.T, rtol=1e-9, atol=0.0):
        raise ValueError("prior_info must be symmetric")
    # A singular prior (e.g. zero yaw weight) leaves part of the gauge free: H stays singular.
    if np.linalg.eigvalsh(info).min() <= 0.0:
        raise ValueError(
            "prior_info must be positive definite: a zero or singular prior leaves part of the gauge free"
        )
    return info


def gauge_directions(poses: ArrayLike) -> Array:
    """The three gauge directions of an unanchored graph at ``poses`` (N, 3), as columns (3N, 3).

    Global x and y translations move every position by the same amount; a global yaw about the
    origin rotates every position (dx = -y dtheta, dy = x dtheta) and adds dtheta to every heading.
    These span the null space of H (they change no relative measurement to first order).
    """
    x = as_poses(poses, rows=True)
    n = len(x)
    D = np.zeros((n, 3, 3))
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 0, 2] = -x[:, 1]
    D[:, 1, 2] = x[:, 0]
    D[:, 2, 2] = 1.0
    return D.reshape(3 * n, 3)


def null_space(H: sp.spmatrix | ArrayLike, tol: float = 1e-8) -> tuple[Array, Array]:
    """Eigenvalues of H (ascending) and an orthonormal basis of its numerical null space.

    Dense eigen-decomposition: for small graphs (a few hundred poses). An eigenvalue counts as zero
    when it is below ``tol`` times the largest.

    Returns
    -------
    eigenvalues : ndarray, shape (n,)
    basis : ndarray, shape (n, k)
    """
    Hd = H.toarray() if sp.issparse(H) else np.asarray(H, dtype=float)
    w, V = np.linalg.eigh(0.5 * (Hd + Hd.T))
    zero = np.abs(w) <= tol * max(float(np.abs(w).max()), 1e-300)
    return w, V[:, zero]


def apply_global_transform(poses: ArrayLike, transform: ArrayLike) -> Array:
    """Left-multiply every pose by one SE(2) transform ``[tx, ty, phi]``: ``T (+) x_k`` for all k."""
    x = as_poses(poses, rows=True)
    T = np.asarray(transform, dtype=float)
    if T.shape != (3,):
        raise ValueError(f"the global transform is one pose [tx, ty, phi], shape (3,); got shape {T.shape}")
    return compose(np.broadcast_to(T, x.shape), x)


