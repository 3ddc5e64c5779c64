"""How far an estimate is from the ground truth: position RMS and the absolute trajectory error.

Both compare poses ``(N, 3)`` row by row with ground-truth poses of the same shape, positions in
metres. :func:`position_rms` compares them as they are, which is right when both share a frame
(the anchored first pose sits at the truth, as in the course's synthetic worlds).
:func:`absolute_trajectory_error` first moves the estimate by the rigid motion that fits it best
to the truth, which is right for a real map, whose frame is the first pose's and not the truth's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import se2

Array = NDArray[np.float64]


def _pair(poses: ArrayLike, truth: ArrayLike) -> tuple[Array, Array]:
    x = se2.as_poses(poses, rows=True)
    return x, se2.as_poses(truth, rows=True, n=len(x), name="truth")


def position_rms(poses: ArrayLike, truth: ArrayLike) -> float:
    """Root-mean-square position error ``sqrt(mean_k |t_k - t_k^true|^2)`` of poses (N, 3), in metres."""
    x, t = _pair(poses, truth)
    return float(np.sqrt(np.mean(np.sum((x[:, :2] - t[:, :2]) ** 2, axis=1))))


def heading_rms(poses: ArrayLike, truth: ArrayLike) -> float:
    """Root-mean-square heading error ``sqrt(mean_k wrap(theta_k - theta_k^true)^2)`` of poses (N, 3), in radians."""
    x, t = _pair(poses, truth)
    return float(np.sqrt(np.mean(se2.wrap(x[:, 2] - t[:, 2]) ** 2)))


def best_alignment(poses: ArrayLike, truth: ArrayLike) -> Array:
    """The rigid motion ``T = [tx, ty, phi]`` minimising ``sum_k |R(phi) t_k + [tx, ty] - t_k^true|^2``.

    Closed form (Horn's method in 2D): with centred positions ``p_k`` (estimate) and ``q_k``
    (truth), ``phi = atan2(sum p_k x q_k, sum p_k . q_k)`` and the translation matches the centroids.

    Returns
    -------
    ndarray, shape (3,)
        Apply it with ``se2.compose(T, poses)`` (or :func:`aligned`).
    """
    x, t = _pair(poses, truth)
    p = x[:, :2] - x[:, :2].mean(axis=0)
    q = t[:, :2] - t[:, :2].mean(axis=0)
    phi = np.arctan2(np.sum(p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]), np.sum(p * q))
    shift = t[:, :2].mean(axis=0) - se2.rot(phi) @ x[:, :2].mean(axis=0)
    return np.array([shift[0], shift[1], float(se2.wrap(phi))])


def aligned(poses: ArrayLike, truth: ArrayLike) -> Array:
    """The poses (N, 3) moved by :func:`best_alignment` onto the truth (headings rotated too)."""
    x, _ = _pair(poses, truth)
    return se2.compose(np.broadcast_to(best_alignment(poses, truth), x.shape), x)


def absolute_trajectory_error(poses: ArrayLike, truth: ArrayLike, *, align: bool = True) -> float:
    """The absolute trajectory error (ATE): position RMS after the best rigid alignment, in metres.

    Parameters
    ----------
    poses, truth : array_like, shape (N, 3)
        Estimate and ground truth, row k for the same pose.
    align : bool
        Align first (:func:`best_alignment`); ``False`` gives :func:`position_rms`.
    """
    return position_rms(aligned(poses, truth) if align else poses, truth)


#: Short name of :func:`absolute_trajectory_error`.
ate = absolute_trajectory_error
