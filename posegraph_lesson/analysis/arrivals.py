"""A pose graph as a stream: which measurements arrive with each pose, and the guess for a new pose.

Poses arrive in row order. A measurement arrives with its later end, so a loop closure arrives with the pose
that closes it; a measurement to an anchored pose (known from the start) arrives with its other end. A new pose
is guessed by chaining the file's relative guess (from the previous pose to it) onto the current estimate of the
previous pose. The incremental smoother, the fixed-lag smoother and the benchmarks share these rules.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core import se2
from ..core.graph import PoseGraph

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def arrival_steps(graph: PoseGraph, anchor: int | Sequence[int] | ArrayLike = 0) -> IntArray:
    """The step (pose row) at which each measurement arrives, shape (M,).

    A measurement arrives with its later end; one to an anchored pose (``anchor``: one row or several) with its
    other end.
    """
    anchors = np.atleast_1d(np.asarray(anchor, np.int64))
    i, j = graph.i, graph.j
    fixed_i, fixed_j = np.isin(i, anchors), np.isin(j, anchors)
    later = np.maximum(i, j)
    return np.where(fixed_i & ~fixed_j, j, np.where(fixed_j & ~fixed_i, i, later)).astype(np.int64)


def chained_pose(previous: ArrayLike, guess: Array, t: int) -> Array:
    """The guess for pose ``t`` (3,): the relative pose from ``guess[t - 1]`` to ``guess[t]`` put onto ``previous``.

    Parameters
    ----------
    previous : array_like, shape (3,)
        The current estimate of pose ``t - 1``.
    guess : ndarray, shape (N, 3)
        The initial guess the relative motion is read from (the file's poses).
    t : int
        The arriving pose, ``t >= 1``.
    """
    (x0, y0, h0), (x1, y1, h1) = guess[t - 1].tolist(), guess[t].tolist()
    c0, s0 = math.cos(h0), math.sin(h0)
    dx, dy = c0 * (x1 - x0) + s0 * (y1 - y0), -s0 * (x1 - x0) + c0 * (y1 - y0)  # in the frame of pose t - 1
    x, y, h = (float(v) for v in previous)
    c, s = math.cos(h), math.sin(h)
    h = h + h1 - h0
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, h if -math.pi < h <= math.pi else float(se2.wrap(h))])


def prefix_graph(graph: PoseGraph, n_poses: int, anchor: int | Sequence[int] | ArrayLike = 0) -> PoseGraph:
    """The graph as it stands after ``n_poses`` arrivals: the first poses and the measurements come with them."""
    keep = arrival_steps(graph, anchor) < n_poses
    keep &= (graph.i < n_poses) & (graph.j < n_poses)
    return PoseGraph(graph.poses[:n_poses].copy(), graph.i[keep], graph.j[keep], graph.z[keep], graph.info[keep],
                     graph.vertex_ids[:n_poses].copy(), graph.fixed[graph.fixed < n_poses].copy(), graph.name)
