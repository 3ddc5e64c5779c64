r"""One block row of the factor tree from its frontal matrix: assembled and eliminated by one compiled call.

Row v's frontal matrix ``[F | f]`` sums the blocks of the measurements assigned to v and the update matrices of
its children, on the front's poses (v first, then its separator A). Eliminating v,

    K = F_vv^-1 [F_vA | f_v],   [U | u] = [F_AA | f_A] - F_Av K,

gives the back-substitution product ``[-K_A | k_v 0 0]`` of the row (``delta_v = -K_A delta_A + k_v``) and the
update matrix ``U_v, u_v`` its parent receives. ``F_vv = R_vv^T R_vv`` is inverted through its Cholesky factor in
closed form. The common arrival (an odometry edge) eliminates two such rows, so the few NumPy calls a row would
otherwise take are most of its cost: here a row is one call.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@numba.njit(cache=True)
def _inverse_spd3(A: Array) -> tuple[Array, bool]:
    """``A^-1`` of a symmetric 3x3 block through its Cholesky factor; ``False`` if a pivot is not positive."""
    out = np.zeros((3, 3))
    a00, a10, a11, a20, a21, a22 = A[0, 0], A[1, 0], A[1, 1], A[2, 0], A[2, 1], A[2, 2]
    if not a00 > 0.0:
        return out, False
    l00 = np.sqrt(a00)
    l10, l20 = a10 / l00, a20 / l00
    d1 = a11 - l10 * l10
    if not d1 > 0.0:
        return out, False
    l11 = np.sqrt(d1)
    l21 = (a21 - l20 * l10) / l11
    d2 = a22 - l20 * l20 - l21 * l21
    if not d2 > 0.0:
        return out, False
    i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / np.sqrt(d2)  # L^-1, lower triangular
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = -(l20 * i00 + l21 * i10) * i22
    out[0, 0] = i00 * i00 + i10 * i10 + i20 * i20  # A^-1 = L^-T L^-1
    out[1, 0] = out[0, 1] = i11 * i10 + i21 * i20
    out[2, 0] = out[0, 2] = i22 * i20
    out[1, 1] = i11 * i11 + i21 * i21
    out[2, 1] = out[1, 2] = i22 * i21
    out[2, 2] = i22 * i22
    return out, True


@numba.njit(cache=True)
def _slot_of(front: IntArray, pose: int) -> int:
    """3 x the index of ``pose`` in ``front`` (n,), or -1 (an anchored end, -1, is not in any front)."""
    for k in range(len(front)):
        if front[k] == pose:
            return 3 * k
    return -1


@numba.njit(cache=True)
def _assemble(front: IntArray, ends: IntArray, H: Array, b: Array, edges: IntArray, kid_sep: IntArray,
              kid_size: IntArray, kid_U: Array, kid_u: Array) -> Array:
    """``[F | f]`` (3n, 3n + 1) on ``front`` (n,): the measurements ``edges`` (their cached ``H``, ``b``, an anchored
    end's entries dropped), then each child's update matrix on its separator (``kid_size`` poses of ``kid_sep``,
    its ``U`` row-major in ``kid_U``, its ``u`` in ``kid_u``)."""
    n3 = 3 * len(front)
    F = np.zeros((n3, n3 + 1))
    for k in edges:
        s = (_slot_of(front, ends[k, 0]), _slot_of(front, ends[k, 1]))
        for a in range(6):
            ra = s[a // 3]
            if ra < 0:
                continue
            ra += a % 3
            F[ra, n3] += b[k, a]
            for c in range(6):
                rc = s[c // 3]
                if rc >= 0:
                    F[ra, rc + c % 3] += H[k, a, c]
    p = q = 0  # the current child's first separator pose and first entry of U
    for m in kid_size:
        m3 = 3 * m
        for i in range(m3):
            ri = _slot_of(front, kid_sep[p + i // 3]) + i % 3
            F[ri, n3] += kid_u[p * 3 + i]
            for j in range(m3):
                F[ri, _slot_of(front, kid_sep[p + j // 3]) + j % 3] += kid_U[q + i * m3 + j]
        p += m
        q += m3 * m3
    return F


@numba.njit(cache=True)
def eliminate_row(front: IntArray, ends: IntArray, H: Array, b: Array, edges: IntArray, kid_sep: IntArray,
                  kid_size: IntArray, kid_U: Array, kid_u: Array) -> tuple[Array, Array, Array, Array, bool]:
    """Assemble the front's ``[F | f]`` (see :func:`_assemble`) and eliminate its first pose.

    Returns ``F_vv`` (3, 3), the row's product ``[-K_A | k_v 0 0]`` (3, 3m + 3), its update matrix ``U`` (3m, 3m)
    and ``u`` (3m,) on the separator ``front[1:]`` (m poses), and ``False`` if ``F_vv`` is not positive definite.
    """
    F = _assemble(front, ends, H, b, edges, kid_sep, kid_size, kid_U, kid_u)
    m3 = F.shape[0] - 3
    Fvv = F[:3, :3].copy()
    inv, ok = _inverse_spd3(Fvv)
    Kk = np.zeros((3, m3 + 3))
    U, u = np.empty((m3, m3)), np.empty(m3)
    if not ok:
        return Fvv, Kk, U, u, False
    K = np.zeros((3, m3 + 1))  # F_vv^-1 [F_vA | f_v]
    for r in range(3):
        for j in range(m3 + 1):
            K[r, j] = inv[r, 0] * F[0, 3 + j] + inv[r, 1] * F[1, 3 + j] + inv[r, 2] * F[2, 3 + j]
    for i in range(m3):
        for j in range(m3 + 1):
            x = F[3 + i, 3 + j] - F[0, 3 + i] * K[0, j] - F[1, 3 + i] * K[1, j] - F[2, 3 + i] * K[2, j]
            if j < m3:
                U[i, j] = x
            else:
                u[i] = x
    for r in range(3):
        for j in range(m3):
            Kk[r, j] = -K[r, j]
        Kk[r, m3] = K[r, m3]
    return Fvv, Kk, U, u, True
