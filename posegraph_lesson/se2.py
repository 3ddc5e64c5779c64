"""SE(2) maths in the lesson's conventions.

A pose is ``x = [x, y, theta]``: position in the world frame and heading in radians.
Every function accepts one pose, shape ``(3,)``, or a stack of ``M`` poses, shape
``(M, 3)``, and returns arrays with the same leading shape. Angles are wrapped to
the half-open interval ``(-pi, pi]``.

The between-error is the lesson's (section 2)::

    z_hat_ij = [ R(theta_i)^T (t_j - t_i) ;  wrap(theta_j - theta_i) ]
    e_ij     = [ R(dtheta)^T (z_hat_t - [dx, dy]) ;  wrap(theta_j - theta_i - dtheta) ]

with analytic Jacobians ``A = de/dx_i`` and ``B = de/dx_j``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

#: The 2D "cross product" matrix S = R(pi/2); d R(theta)/d theta = R(theta) S.
S = np.array([[0.0, -1.0], [1.0, 0.0]])


def wrap(angle: ArrayLike) -> Array:
    """Wrap angles to ``(-pi, pi]`` (so ``wrap(pi) == wrap(-pi) == pi``).

    Parameters
    ----------
    angle : array_like, any shape
        Angles in radians.

    Returns
    -------
    ndarray, same shape (a NumPy scalar for a scalar input)
        Angles already in ``(-pi, pi]`` are returned unchanged, bit for bit.
    """
    a = np.asarray(angle, dtype=float)
    w = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    # np.mod rounds up to exactly 2 pi for angles a few ulp above pi (or an odd multiple of pi),
    # which would give -pi, outside the range: fold that back to pi. In-range angles are kept
    # exactly (the formula alone is not idempotent in floating point).
    w = np.where(w <= -np.pi, w + 2.0 * np.pi, w)
    return np.where((a > -np.pi) & (a <= np.pi), a, w)[()]


def rot(theta: ArrayLike) -> Array:
    """Rotation matrices ``R(theta)``, shape ``theta.shape + (2, 2)``."""
    t = np.asarray(theta, dtype=float)
    c, s = np.cos(t), np.sin(t)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _as_poses(x: ArrayLike) -> Array:
    a = np.asarray(x, dtype=float)
    if a.shape[-1:] != (3,):
        raise ValueError(f"a pose has 3 entries [x, y, theta]; got an array of shape {a.shape}")
    return a


def _edge_shape(*poses: Array) -> tuple[int, ...]:
    """Common leading shape of pose stacks ((3,) or (M, 3) each), or a ValueError naming the shapes."""
    try:
        return np.broadcast_shapes(*(p.shape for p in poses))[:-1]
    except ValueError:
        shapes = ", ".join(str(p.shape) for p in poses)
        raise ValueError(f"pose arrays of shapes {shapes} do not match: give (3,) or (M, 3) with one M") from None


def to_matrix(x: ArrayLike) -> Array:
    """Homogeneous 3x3 matrices ``[[R, t], [0, 1]]`` of poses ``(..., 3)``."""
    p = _as_poses(x)
    T = np.zeros(p.shape[:-1] + (3, 3))
    T[..., :2, :2] = rot(p[..., 2])
    T[..., :2, 2] = p[..., :2]
    T[..., 2, 2] = 1.0
    return T


def from_matrix(T: ArrayLike) -> Array:
    """Poses ``(..., 3)`` from homogeneous matrices ``(..., 3, 3)``."""
    m = np.asarray(T, dtype=float)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"a homogeneous SE(2) matrix is 3x3; got an array of shape {m.shape}")
    theta = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.concatenate([m[..., :2, 2], wrap(theta)[..., None]], axis=-1)


def compose(a: ArrayLike, b: ArrayLike) -> Array:
    """Pose composition ``a (+) b = [t_a + R(theta_a) t_b ; wrap(theta_a + theta_b)]``."""
    pa, pb = _as_poses(a), _as_poses(b)
    _edge_shape(pa, pb)
    t = pa[..., :2] + np.einsum("...ij,...j->...i", rot(pa[..., 2]), pb[..., :2])
    return np.concatenate([t, wrap(pa[..., 2] + pb[..., 2])[..., None]], axis=-1)


def inverse(a: ArrayLike) -> Array:
    """Pose inverse ``[-R(theta)^T t ; -theta]``, so ``compose(a, inverse(a)) == 0``."""
    pa = _as_poses(a)
    Rt = np.swapaxes(rot(pa[..., 2]), -1, -2)
    t = -np.einsum("...ij,...j->...i", Rt, pa[..., :2])
    return np.concatenate([t, wrap(-pa[..., 2])[..., None]], axis=-1)


def relative_pose(xi: ArrayLike, xj: ArrayLike) -> Array:
    """The lesson's predicted measurement ``z_hat_ij = inverse(x_i) (+) x_j``.

    Parameters
    ----------
    xi, xj : array_like, shape (3,) or (M, 3)

    Returns
    -------
    ndarray, shape (3,) or (M, 3)
        ``[R(theta_i)^T (t_j - t_i) ; wrap(theta_j - theta_i)]``.
    """
    pi_, pj = _as_poses(xi), _as_poses(xj)
    _edge_shape(pi_, pj)
    Rt = np.swapaxes(rot(pi_[..., 2]), -1, -2)
    t = np.einsum("...ij,...j->...i", Rt, pj[..., :2] - pi_[..., :2])
    return np.concatenate([t, wrap(pj[..., 2] - pi_[..., 2])[..., None]], axis=-1)


def between_error(xi: ArrayLike, xj: ArrayLike, z: ArrayLike) -> Array:
    """The lesson's between-error ``e_ij`` (section 2).

    Parameters
    ----------
    xi, xj : array_like, shape (3,) or (M, 3)
        Poses of the edge's two ends.
    z : array_like, shape (3,) or (M, 3)
        Measured relative pose ``[dx, dy, dtheta]`` of j in the frame of i.

    Returns
    -------
    ndarray, shape (3,) or (M, 3)
        ``[R(dtheta)^T (R(theta_i)^T (t_j - t_i) - [dx, dy]) ; wrap(theta_j - theta_i - dtheta)]``.
    """
    e = unwrapped_between_error(xi, xj, z)
    e[..., 2] = wrap(e[..., 2])
    return e


def unwrapped_between_error(xi: ArrayLike, xj: ArrayLike, z: ArrayLike) -> Array:
    """:func:`between_error` with the angle row **not** wrapped: ``theta_j - theta_i - dtheta``.

    What a residual without the wrap sees: across the ``+-pi`` seam of the stored headings its angle
    row jumps by ``2 pi`` although the poses did not move (the pitfall the lesson's wrap avoids).
    Shapes as for :func:`between_error`.
    """
    pi_, pj, pz = _as_poses(xi), _as_poses(xj), _as_poses(z)
    shape = _edge_shape(pi_, pj, pz)
    # Written out entry by entry (no stacks of 2x2 rotations): the solvers call this at every
    # iteration on every edge. u = R(theta_i)^T (t_j - t_i) is z_hat's translation.
    ci, si = np.cos(pi_[..., 2]), np.sin(pi_[..., 2])
    cz, sz = np.cos(pz[..., 2]), np.sin(pz[..., 2])
    dx, dy = pj[..., 0] - pi_[..., 0], pj[..., 1] - pi_[..., 1]
    ax = ci * dx + si * dy - pz[..., 0]  # u - [dx, dy]
    ay = -si * dx + ci * dy - pz[..., 1]
    e = np.empty(shape + (3,))
    e[..., 0] = cz * ax + sz * ay  # R(dtheta)^T (u - [dx, dy])
    e[..., 1] = -sz * ax + cz * ay
    e[..., 2] = pj[..., 2] - pi_[..., 2] - pz[..., 2]
    return e


def between_jacobians(xi: ArrayLike, xj: ArrayLike, z: ArrayLike) -> tuple[Array, Array]:
    """Analytic Jacobians ``A = de_ij/dx_i`` and ``B = de_ij/dx_j`` of :func:`between_error`.

    With ``M = R(dtheta)^T R(theta_i)^T`` and ``dt = t_j - t_i``::

        A = [[-M, -R(dtheta)^T S R(theta_i)^T dt], [0, 0, -1]]
        B = [[ M,  0],                              [0, 0,  1]]

    (``d R(theta)^T / d theta = -S R(theta)^T``; in 2D S commutes with rotations, so this
    equals the lesson's ``-R_i^T S dt``.)

    Returns
    -------
    A, B : ndarray, shape (3, 3) or (M, 3, 3)
    """
    pi_, pj, pz = _as_poses(xi), _as_poses(xj), _as_poses(z)
    shape = _edge_shape(pi_, pj, pz)
    ci, si = np.cos(pi_[..., 2]), np.sin(pi_[..., 2])
    cz, sz = np.cos(pz[..., 2]), np.sin(pz[..., 2])
    c, s = cz * ci - sz * si, sz * ci + cz * si  # cos, sin of dtheta + theta_i: M = R(dtheta + theta_i)^T
    dx, dy = pj[..., 0] - pi_[..., 0], pj[..., 1] - pi_[..., 1]
    ux, uy = ci * dx + si * dy, -si * dx + ci * dy  # u = R(theta_i)^T dt
    A = np.zeros(shape + (3, 3))
    B = np.zeros(shape + (3, 3))
    B[..., 0, 0], B[..., 0, 1], B[..., 1, 0], B[..., 1, 1] = c, s, -s, c
    A[..., :2, :2] = -B[..., :2, :2]
    A[..., 0, 2] = cz * uy - sz * ux  # -R(dtheta)^T S u, with S u = [-u_y, u_x]
    A[..., 1, 2] = -sz * uy - cz * ux
    A[..., 2, 2] = -1.0
    B[..., 2, 2] = 1.0
    return A, B


def retract_jacobian(theta: ArrayLike) -> Array:
    """``M(theta) = d(global [x, y, theta]) / d(xi)`` at ``xi = 0`` for a right perturbation ``x * Retract(xi)``.

    ``Retract = Exp`` (GTSAM) and the ``(x, y, theta)`` chart (g2o) have the same derivative at
    ``xi = 0`` (``dExp(0) = I``): ``[[R(theta), 0], [0, 1]]``.

    Parameters
    ----------
    theta : array_like, shape (...)

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    th = np.asarray(theta, dtype=float)
    M = np.zeros(th.shape + (3, 3))
    M[..., :2, :2] = rot(th)
    M[..., 2, 2] = 1.0
    return M
