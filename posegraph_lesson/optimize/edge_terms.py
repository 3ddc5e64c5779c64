"""Each measurement's cost and normal-equation terms, entry by entry with the edge index last.

Outside the sparse factorization, the batch assembly (:class:`~posegraph_lesson.optimize.linearize.NormalEquations`)
spends its time on per-edge algebra, so that algebra is written here as a few element-wise passes over arrays of
length M, one per entry (``Omega[:, a, b]`` is a row of :func:`information_rows`), not as batches of tiny matrix
products.

For the lesson's between-error with the additive update (:func:`~posegraph_lesson.core.se2.between_error`,
:func:`~posegraph_lesson.core.se2.between_jacobians`) the Jacobians have a structure that leaves little to
compute (:class:`LessonTerms`). With ``phi = theta_i + dtheta``, ``Q = R(phi)^T`` and ``t_j - t_i = (d_x, d_y)``::

    B = [[Q, 0], [0, 1]],    A = -B + [w; 0] e_3^T,    w = Q w',  w' = (d_y, -d_x),

so with ``P = B^T Omega B`` (Omega turned by phi: a double-angle rotation of its translation block),
``u = P [w'; 0]`` and ``s = u_0 w'_0 + u_1 w'_1``::

    Hjj = P,   Hij = -P + e_3 u^T,   Hii = P - u e_3^T - e_3 u^T + s e_3 e_3^T,
    gj = q = B^T Omega e,            gi = -q + e_3 (w'_0 q_0 + w'_1 q_1).

Every other error model and update goes through the general Jacobians and :func:`edge_blocks`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..core import se2
from ..core.graph import PoseGraph

Array = NDArray[np.float64]

#: The entries of a symmetric 3x3 Omega that :func:`information_rows` keeps, in its row order.
_OMEGA = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def information_rows(info: Array, weights: Array | None = None) -> Array:
    """The 6 distinct entries of each (symmetrized) Omega (M, 3, 3), times its weight (M,) if given: shape (6, M).

    Rows: ``Omega_00, Omega_01, Omega_02, Omega_11, Omega_12, Omega_22`` (an off-diagonal one is the mean of
    the two triangles, which is Omega's own entry for a symmetric matrix).
    """
    info = np.asarray(info, dtype=float)
    rows = np.array([0.5 * (info[:, a, b] + info[:, b, a]) for a, b in _OMEGA])
    return rows if weights is None else rows * weights


def weighted_residuals(O: Array, e: Array) -> tuple[Array, float]:
    """``Omega e`` (3, M) and the cost ``sum e^T Omega e`` for information rows O (6, M) and residuals e (M, 3)."""
    e0, e1, e2 = e[:, 0], e[:, 1], e[:, 2]
    o00, o01, o02, o11, o12, o22 = O
    Oe = np.empty((3, len(e0)))
    Oe[0] = o00 * e0 + o01 * e1 + o02 * e2
    Oe[1] = o01 * e0 + o11 * e1 + o12 * e2
    Oe[2] = o02 * e0 + o12 * e1 + o22 * e2
    return Oe, float(Oe[0] @ e0 + Oe[1] @ e1 + Oe[2] @ e2)


def edge_blocks(e: Array, A: Array, B: Array, info: Array) -> tuple[Array, Array]:
    """Each measurement's ``J^T Omega J`` (M, 6, 6) and ``J^T Omega e`` (M, 6), with ``J = [A B]`` (M, 3, 6).

    ``e`` (M, 3), ``A``, ``B`` (M, 3, 3), ``info`` (M, 3, 3): the residuals, Jacobians and (possibly weighted)
    information matrices. Summed into H and g these are the normal equations; the incremental smoother, and the
    batch assembly for every model but the lesson's error with the additive update, take their blocks from here.
    """
    J = np.concatenate([A, B], axis=2)
    JtO = np.swapaxes(J, 1, 2) @ info
    return JtO @ J, np.einsum("mij,mj->mi", JtO, e)


class LessonTerms:
    """The lesson's between-error, its cost and its normal-equation terms, per edge with the edge index last.

    Built once per graph: the ends ``i``, ``j`` and the measurement's entries (with ``cos`` and ``sin`` of its
    angle) as contiguous arrays of length M. Formulas in the module docstring. It stands for exactly the functions
    :attr:`MODEL` (as the package defines them); any other error function, a student's or a stand-in, goes the
    general way (:meth:`applies`).

    Parameters
    ----------
    graph : PoseGraph
    """

    #: The error and Jacobian functions these terms are written out for (the package's own, taken at import).
    MODEL = (se2.between_error, se2.between_jacobians)

    @classmethod
    def applies(cls, fun, jac) -> bool:
        """Whether ``fun``, ``jac`` (:func:`~posegraph_lesson.optimize.linearize.error_model`'s) are :attr:`MODEL`."""
        return fun is cls.MODEL[0] and jac is cls.MODEL[1]

    def __init__(self, graph: PoseGraph) -> None:
        self.i, self.j = graph.i.astype(np.intp), graph.j.astype(np.intp)
        self.zx, self.zy, self.zt = (np.ascontiguousarray(graph.z[:, k]) for k in range(3))
        self.cz, self.sz = np.cos(self.zt), np.sin(self.zt)
        self._memo: tuple[Array, Array] | None = None  # poses and their frame, from the last evaluation

    def residuals(self, poses: Array) -> Array:
        """``se2.between_error`` of every edge at ``poses`` (N, 3): shape (M, 3), the same arithmetic."""
        x = np.asarray(poses, dtype=float)
        X, Y, T = x[:, 0], x[:, 1], x[:, 2]
        ti = T[self.i]
        ci, si = np.cos(T)[self.i], np.sin(T)[self.i]  # per pose, then per edge: fewer poses than edges
        dx, dy = X[self.j] - X[self.i], Y[self.j] - Y[self.i]
        ax = ci * dx + si * dy - self.zx  # u - [dx, dy], u = R(theta_i)^T (t_j - t_i)
        ay = -si * dx + ci * dy - self.zy
        E = np.empty((3, len(ti)))
        E[0] = self.cz * ax + self.sz * ay
        E[1] = -self.sz * ax + self.cz * ay
        E[2] = se2.wrap(T[self.j] - ti - self.zt)
        # cos, sin of phi = theta_i + dtheta as se2.between_jacobians has them, and w' = (d_y, -d_x).
        frame = np.array([self.cz * ci - self.sz * si, self.sz * ci + self.cz * si, dy, -dx])
        self._memo = (x.copy(), frame)
        return E.T

    def _frame(self, x: Array) -> Array:
        """``cos phi``, ``sin phi`` and ``w' = (d_y, -d_x)`` (4, M) at poses x (N, 3).

        Taken from the last :meth:`residuals` when they were evaluated at the same poses (checked entry by entry:
        the engine asks for the residuals, then the terms, at each point it keeps).
        """
        if self._memo is None or self._memo[0].shape != x.shape or not np.array_equal(self._memo[0], x):
            self.residuals(x)  # evaluates the frame with them
        return self._memo[1]

    @staticmethod
    def _gradient_rows(out: Array, c: Array, s: Array, w0: Array, w1: Array, Oe: Array) -> None:
        """``gi`` and ``gj`` (6, M) into out: ``q = B^T Omega e``, ``gj = q``, ``gi = -q + e_3 (w' . q)``."""
        np.subtract(c * Oe[0], s * Oe[1], out=out[3])
        np.add(s * Oe[0], c * Oe[1], out=out[4])
        out[5] = Oe[2]
        np.negative(out[3:5], out=out[0:2])
        out[2] = w0 * out[3] + w1 * out[4] - out[5]

    def gradient(self, poses: Array, e: Array, O: Array) -> tuple[Array, float]:
        """Each edge's ``J^T Omega e`` (6, M: pose i's 3, then pose j's) and the cost, residuals e (M, 3) at poses."""
        c, s, w0, w1 = self._frame(np.asarray(poses, dtype=float))
        Oe, F = weighted_residuals(O, e)
        vec = np.empty((6, len(c)))
        self._gradient_rows(vec, c, s, w0, w1, Oe)
        return vec, F

    def terms(self, poses: Array, e: Array, O: Array) -> tuple[Array, Array, float]:
        """The :data:`~posegraph_lesson.optimize.hessian_layout.STORED` entries (21, M) of each ``J^T Omega J``,
        each ``J^T Omega e`` (6, M) and the cost, for residuals e (M, 3) at poses (N, 3) and information rows O.
        """
        c, s, w0, w1 = self._frame(np.asarray(poses, dtype=float))
        o00, o01, o02, o11, o12, o22 = O
        cos2, sin2 = c * c - s * s, 2.0 * (c * s)
        out = np.empty((21, len(c)))
        P00, P01, P02, P11, P12, P22 = out[15:21]  # Hjj = P, upper part, row-major
        np.add(0.5 * (o00 + o11), 0.5 * (o00 - o11) * cos2 - o01 * sin2, out=P00)
        np.add(0.5 * (o00 - o11) * sin2, o01 * cos2, out=P01)
        np.subtract(c * o02, s * o12, out=P02)
        np.subtract(o00 + o11, P00, out=P11)  # the trace is invariant
        np.add(s * o02, c * o12, out=P12)
        P22[:] = o22
        u0, u1, u2 = P00 * w0 + P01 * w1, P01 * w0 + P11 * w1, P02 * w0 + P12 * w1
        np.negative(out[[15, 16, 17, 16, 18, 19]], out=out[6:12])  # Hij rows 0, 1: -P
        np.subtract(u0, P02, out=out[12])  # Hij row 2: -P[2] + u
        np.subtract(u1, P12, out=out[13])
        np.subtract(u2, P22, out=out[14])
        out[[0, 1, 3]] = out[[15, 16, 18]]  # Hii = P - u e3^T - e3 u^T + s e3 e3^T
        np.subtract(P02, u0, out=out[2])
        np.subtract(P12, u1, out=out[4])
        out[5] = P22 - 2.0 * u2 + (u0 * w0 + u1 * w1)
        vec = np.empty((6, len(c)))
        Oe, F = weighted_residuals(O, e)
        self._gradient_rows(vec, c, s, w0, w1, Oe)
        return out, vec, F
