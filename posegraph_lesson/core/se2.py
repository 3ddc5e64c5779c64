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


def as_poses(x: ArrayLike, *, rows: bool = False, n: int | None = None, name: str = "poses") -> Array:
    """``x`` as a float array of poses ``[x, y, theta]``: the one check of a pose array in the package.

    Parameters
    ----------
    x : array_like
        One pose (3,) or a stack (..., 3); with ``rows``, a list of poses (N, 3).
    rows : bool
        Require shape (N, 3) (``N = n`` when given) and finite entries, as for a graph's estimate or a truth.
    n, name : int, str
        The number of rows required, and the name the error gives the array.

    Raises
    ------
    ValueError
        Naming the shape expected and the shape got, or the first row that holds NaN or inf.
    """
    a = np.asarray(x, dtype=float)
    if not rows:
        if a.shape[-1:] != (3,):
            raise ValueError(f"a pose has 3 entries [x, y, theta]; got an array of shape {a.shape}")
        return a
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and len(a) != n):
        raise ValueError(f"{name} must have shape ({'N' if n is None else n}, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contain NaN or inf (pose row {int(np.argwhere(~np.isfinite(a))[0, 0])})")
    return a


def _edge_shape(*poses: Array) -> tuple[int, ...]:
    """Common leading shape of pose stacks ((3,) or (M, 3) each), or a ValueError naming the shapes."""
    try:
        return np.broadcast_shapes(*(p.shape for p in poses))[:-1]
    except ValueError:
        shapes = ", ".join(str(p.shape) for p in poses)
        raise ValueError(f"pose arrays of shapes {shapes} do not match: give (3,) or (M, 3) with one M") from None


def _edge(xi: ArrayLike, xj: ArrayLike, z: ArrayLike) -> tuple:
    """What every between-error formula starts from: ``(shape, xi, xj, z, ci, si, cz, sz, ux, uy)``.

    The common leading shape, the checked poses, cos and sin of ``theta_i`` and of ``dtheta``, and
    ``u = R(theta_i)^T (t_j - t_i)`` (z_hat's translation), written out entry by entry (no stacks of 2x2
    rotations): the solvers evaluate the error and its Jacobians at every iteration on every edge.
    """
    pi_, pj, pz = as_poses(xi), as_poses(xj), as_poses(z)
    shape = _edge_shape(pi_, pj, pz)
    ci, si = np.cos(pi_[..., 2]), np.sin(pi_[..., 2])
    dx, dy = pj[..., 0] - pi_[..., 0], pj[..., 1] - pi_[..., 1]
    return (shape, pi_, pj, pz, ci, si, np.cos(pz[..., 2]), np.sin(pz[..., 2]),
            ci * dx + si * dy, -si * dx + ci * dy)


def to_matrix(x: ArrayLike) -> Array:
    """Homogeneous 3x3 matrices ``[[R, t], [0, 1]]`` of poses ``(..., 3)``."""
    p = as_poses(x)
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
    pa, pb = as_poses(a), as_poses(b)
    _edge_shape(pa, pb)
    t = pa[..., :2] + np.einsum("...ij,...j->...i", rot(pa[..., 2]), pb[..., :2])
    return np.concatenate([t, wrap(pa[..., 2] + pb[..., 2])[..., None]], axis=-1)


def inverse(a: ArrayLike) -> Array:
    """Pose inverse ``[-R(theta)^T t ; -theta]``, so ``compose(a, inverse(a)) == 0``."""
    pa = as_poses(a)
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
    pi_, pj = as_poses(xi), as_poses(xj)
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
    shape, pi_, pj, pz, _, _, cz, sz, ux, uy = _edge(xi, xj, z)
    ax, ay = ux - pz[..., 0], uy - pz[..., 1]  # u - [dx, dy]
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
    shape, _, _, _, ci, si, cz, sz, ux, uy = _edge(xi, xj, z)
    c, s = cz * ci - sz * si, sz * ci + cz * si  # cos, sin of dtheta + theta_i: M = R(dtheta + theta_i)^T
    A = np.zeros(shape + (3, 3))
    B = np.zeros(shape + (3, 3))
    B[..., 0, 0], B[..., 0, 1], B[..., 1, 0], B[..., 1, 1] = c, s, -s, c
    A[..., :2, :2] = -B[..., :2, :2]
    A[..., 0, 2] = cz * uy - sz * ux  # -R(dtheta)^T S u, with S u = [-u_y, u_x]
    A[..., 1, 2] = -sz * uy - cz * ux
    A[..., 2, 2] = -1.0
    B[..., 2, 2] = 1.0
    return A, B


# --------------------------------------------------------------------------------------------------
# Updates on the manifold: the exponential, the logarithm, x ⊞ dx = x ∘ Exp(dx) and its Jacobians
# --------------------------------------------------------------------------------------------------

#: Below this ``|phi|`` the exponential uses Taylor series (exact to double precision).
_SERIES_ANGLE = 1e-3


def exp(v: ArrayLike) -> Array:
    """The SE(2) exponential of tangent vectors ``v = [v_x, v_y, w]`` (in the pose's own frame).

    ``Exp(v) = [V(w) [v_x, v_y] ; wrap(w)]`` with
    ``V(w) = [[sin w / w, -(1 - cos w) / w], [(1 - cos w) / w, sin w / w]]``: the pose reached by moving
    along a circular arc with constant body velocity ``v`` for unit time. ``Exp(0) = 0`` and its
    derivative there is the identity.

    Parameters
    ----------
    v : array_like, shape (3,) or (M, 3)

    Returns
    -------
    ndarray, shape (3,) or (M, 3)
    """
    u = as_poses(v)
    w = u[..., 2]
    small = np.abs(w) < _SERIES_ANGLE
    q = np.where(small, 1.0, w)
    w2 = w * w
    a = np.where(small, 1.0 - w2 / 6.0 + w2 * w2 / 120.0, np.sin(q) / q)  # sin w / w
    # (1 - cos w) / w, written with sin^2(w/2): no cancellation for small w
    b = np.where(small, w / 2.0 - w * w2 / 24.0 + w * w2 * w2 / 720.0, 2.0 * np.sin(0.5 * q) ** 2 / q)
    out = np.empty(u.shape)
    out[..., 0] = a * u[..., 0] - b * u[..., 1]
    out[..., 1] = b * u[..., 0] + a * u[..., 1]
    out[..., 2] = wrap(w)
    return out


def log(x: ArrayLike) -> Array:
    """The SE(2) logarithm, the inverse of :func:`exp` for headings in ``(-pi, pi]``.

    ``Log(t, theta) = [V(theta)^-1 t ; theta]`` with ``V^-1 = alpha(theta) I - (theta / 2) S`` and
    ``alpha(theta) = (theta / 2) cot(theta / 2)`` (:func:`log_alpha`). The heading is wrapped first.

    Parameters
    ----------
    x : array_like, shape (3,) or (M, 3)

    Returns
    -------
    ndarray, shape (3,) or (M, 3)
    """
    p = as_poses(x)
    th = wrap(p[..., 2])
    a = log_alpha(th)
    out = np.empty(p.shape)
    out[..., 0] = a * p[..., 0] + 0.5 * th * p[..., 1]
    out[..., 1] = a * p[..., 1] - 0.5 * th * p[..., 0]
    out[..., 2] = th
    return out


#: Below this ``|phi|``, ``alpha`` and ``alpha'`` use their Taylor series (the closed forms cancel there).
LOG_SERIES_ANGLE = 0.1

#: Taylor coefficients of ``alpha(phi) = sum_k c_k phi^(2k)``: ``c_k = (-1)^k B_2k / (2k)!`` (exact to double
#: precision for ``|phi| <`` :data:`LOG_SERIES_ANGLE`).
ALPHA_SERIES: tuple[float, ...] = (1.0, -1.0 / 12, -1.0 / 720, -1.0 / 30240, -1.0 / 1209600, -1.0 / 47900160)


def _poly_even(t2: Array, coeffs: tuple[float, ...] | list[float]) -> Array:
    out = np.full_like(t2, coeffs[-1])
    for c in coeffs[-2::-1]:
        out = out * t2 + c
    return out


def log_alpha(phi: ArrayLike) -> Array:
    """``alpha(phi) = (phi/2) / tan(phi/2)``, the diagonal of ``V(phi)^-1``; shape of ``phi``."""
    p = np.asarray(phi, dtype=float)
    small = np.abs(p) < LOG_SERIES_ANGLE
    half = 0.5 * np.where(small, 1.0, p)
    return np.where(small, _poly_even(p * p, ALPHA_SERIES), half / np.tan(half))


def log_alpha_prime(phi: ArrayLike) -> Array:
    """``alpha'(phi) = (sin(phi) - phi) / (4 sin^2(phi/2))``, the derivative of :func:`log_alpha`."""
    p = np.asarray(phi, dtype=float)
    small = np.abs(p) < LOG_SERIES_ANGLE
    q = np.where(small, 1.0, p)
    closed = (np.sin(q) - q) / (4.0 * np.sin(0.5 * q) ** 2)
    dcoeffs = [2 * k * c for k, c in enumerate(ALPHA_SERIES)][1:]  # d/dphi of sum c_k phi^2k
    return np.where(small, p * _poly_even(p * p, dcoeffs), closed)


def logmap_error(xi: ArrayLike, xj: ArrayLike, z: ArrayLike) -> Array:
    """The log-map edge error ``Log(z^-1 (x_i^-1 x_j))`` (GTSAM's ``BetweenFactor<Pose2>``).

    The lesson's :func:`between_error` is the ``(x, y, theta)`` coordinates of the same relative pose
    ``E``; this is ``Log(E)``. The two agree to first order.

    Parameters
    ----------
    xi, xj, z : array_like, shape (3,) or (M, 3)

    Returns
    -------
    ndarray, shape (3,) or (M, 3)
        Heading in ``(-pi, pi]``.
    """
    return log(between_error(xi, xj, z))


def logmap_jacobians(xi: ArrayLike, xj: ArrayLike, z: ArrayLike) -> tuple[Array, Array]:
    """Jacobians of :func:`logmap_error` w.r.t. the global ``[x, y, theta]`` of ``x_i`` and ``x_j``.

    The chain rule through ``E`` (the wrapped lesson error, ``E = (p_x, p_y, phi)``): ``A_log = L A``,
    ``B_log = L B``, with ``A, B`` of :func:`between_jacobians` and ::

        L = dLog/dE = [[ alpha,  phi/2, alpha' p_x + p_y/2],
                       [-phi/2,  alpha, alpha' p_y - p_x/2],
                       [ 0,      0,     1                 ]]

    (derived and checked against SymPy in :mod:`posegraph_lesson.teach.symbolic`). Smooth through
    ``phi = 0``; like ``Log`` they jump across ``phi = +-pi``. At ``E = 0``, ``L = I``.

    Returns
    -------
    A, B : ndarray, shape (3, 3) or (M, 3, 3)
    """
    E = between_error(xi, xj, z)
    A, B = between_jacobians(xi, xj, z)
    px, py, ph = E[..., 0], E[..., 1], E[..., 2]
    a, da = log_alpha(ph), log_alpha_prime(ph)
    L = np.zeros(E.shape[:-1] + (3, 3))
    L[..., 0, 0] = L[..., 1, 1] = a
    L[..., 0, 1], L[..., 1, 0] = 0.5 * ph, -0.5 * ph
    L[..., 0, 2] = da * px + 0.5 * py
    L[..., 1, 2] = da * py - 0.5 * px
    L[..., 2, 2] = 1.0
    return L @ A, L @ B


def boxplus(x: ArrayLike, dx: ArrayLike) -> Array:
    """The right-perturbation update ``x ⊞ dx = x ∘ Exp(dx)``, ``dx`` in the frame of ``x``.

    Parameters
    ----------
    x, dx : array_like, shape (3,) or (M, 3)

    Returns
    -------
    ndarray, shape (3,) or (M, 3)
        ``[t + R(theta) V(w) [dx_x, dx_y] ; wrap(theta + w)]``.
    """
    return compose(x, exp(dx))


def boxminus(y: ArrayLike, x: ArrayLike) -> Array:
    """The inverse of :func:`boxplus`: ``y ⊟ x = Log(x^-1 ∘ y)``, so ``x ⊞ (y ⊟ x) = y``."""
    return log(relative_pose(x, y))


def retract_jacobian(theta: ArrayLike) -> Array:
    """``M(theta) = d(global [x, y, theta]) / d(xi)`` at ``xi = 0`` for a right perturbation ``x * Retract(xi)``.

    ``Retract = Exp`` (GTSAM) and the ``(x, y, theta)`` chart (g2o) have the same derivative at
    ``xi = 0`` (``dExp(0) = I``): ``[[R(theta), 0], [0, 1]]``.

    Parameters
    ----------
    theta : array_like, shape (...)
        Headings.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    th = np.asarray(theta, dtype=float)
    M = np.zeros(th.shape + (3, 3))
    M[..., :2, :2] = rot(th)
    M[..., 2, 2] = 1.0
    return M


def between_jacobians_local(xi: ArrayLike, xj: ArrayLike, z: ArrayLike) -> tuple[Array, Array]:
    """Jacobians of :func:`between_error` with respect to right perturbations ``x_i ⊞ d_i``, ``x_j ⊞ d_j``.

    With ``u = R(theta_i)^T (t_j - t_i)`` and the error's heading ``e_theta``::

        A = [[-R(dtheta)^T, -R(dtheta)^T S u], [0, 0, -1]]
        B = [[ R(e_theta),   0],               [0, 0,  1]]

    (the global :func:`between_jacobians` times :func:`retract_jacobian`: ``R(dtheta)^T R(theta_i)^T R(theta_i)``
    and ``R(dtheta)^T R(theta_i)^T R(theta_j) = R(e_theta)``). ``A`` does not depend on ``theta_i``:
    the error does not change when the whole edge is rotated, and a local perturbation rotates with the pose.

    Returns
    -------
    A, B : ndarray, shape (3, 3) or (M, 3, 3)
    """
    shape, pi_, pj, pz, _, _, cz, sz, ux, uy = _edge(xi, xj, z)
    et = pj[..., 2] - pi_[..., 2] - pz[..., 2]
    ce, se = np.cos(et), np.sin(et)
    A = np.zeros(shape + (3, 3))
    B = np.zeros(shape + (3, 3))
    A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1] = -cz, -sz, sz, -cz
    A[..., 0, 2] = cz * uy - sz * ux
    A[..., 1, 2] = -sz * uy - cz * ux
    A[..., 2, 2] = -1.0
    B[..., 0, 0], B[..., 0, 1], B[..., 1, 0], B[..., 1, 1] = ce, -se, se, ce
    B[..., 2, 2] = 1.0
    return A, B
