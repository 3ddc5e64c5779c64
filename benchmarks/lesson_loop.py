"""The lesson's own Python listing (``Chapter12_Lesson3.py``, section 5), ported faithfully for timing.

This is the *competitor* in the benchmark, not part of the package: one edge at a time, NumPy on 3x3
arrays, a ``lil_matrix`` scatter-add of every block entry, ``spsolve`` on the CSR result, and a
Python loop to apply the increment. The functions below are the listing's, with its indentation
restored and type hints added; only the driver changed (it takes a :class:`PoseGraph`, returns the
history, and does not print). The package's own teaching copy of this loop is
:func:`posegraph_lesson.optimize.linearize.normal_equations_loop`; the benchmark checks that both give the same F.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix, lil_matrix
from scipy.sparse.linalg import spsolve

from posegraph_lesson.core.graph import PoseGraph


def wrap_angle(a: float) -> float:
    """Wrap angle to [-pi, pi) (the listing's formula)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def rot2(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]], dtype=float)


@dataclass
class EdgeSE2:
    i: int
    j: int
    z: np.ndarray  # measurement [dx, dy, dtheta] from i to j (in i-frame)
    Omega: np.ndarray  # information matrix (3x3)


def predict_relative(xi: np.ndarray, xj: np.ndarray) -> np.ndarray:
    ti, tj = xi[:2], xj[:2]
    Ri = rot2(xi[2])
    dt = Ri.T @ (tj - ti)
    dtheta = wrap_angle(xj[2] - xi[2])
    return np.array([dt[0], dt[1], dtheta], dtype=float)


def se2_error(xi: np.ndarray, xj: np.ndarray, z: np.ndarray) -> np.ndarray:
    zhat = predict_relative(xi, xj)
    Rz = rot2(z[2])
    terr = Rz.T @ (zhat[:2] - z[:2])
    therr = wrap_angle(zhat[2] - z[2])
    return np.array([terr[0], terr[1], therr], dtype=float)


def se2_jacobians(xi: np.ndarray, xj: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ti, tj = xi[:2], xj[:2]
    Ri = rot2(xi[2])
    Rz = rot2(z[2])
    A2 = Rz.T @ Ri.T
    S = np.array([[0.0, -1.0], [1.0, 0.0]])
    dt = tj - ti
    A = np.zeros((3, 3), dtype=float)
    B = np.zeros((3, 3), dtype=float)
    A[0:2, 0:2] = -A2
    B[0:2, 0:2] = A2
    dti_dtheta = Rz.T @ (-Ri.T @ (S @ dt))
    A[0:2, 2] = dti_dtheta
    A[2, 2] = -1.0
    B[2, 2] = 1.0
    return A, B


def build_normal_equations(
    X: np.ndarray, edges: list[EdgeSE2], anchor_first_pose: bool = True
) -> tuple[csr_matrix, np.ndarray, float]:
    N = X.shape[0]
    dim = 3 * (N - 1) if anchor_first_pose else 3 * N
    H = lil_matrix((dim, dim), dtype=float)
    b = np.zeros(dim, dtype=float)
    chi2 = 0.0

    def idx(pose_id: int) -> int:
        if anchor_first_pose:
            return 3 * (pose_id - 1)
        return 3 * pose_id

    for e in edges:
        xi, xj = X[e.i], X[e.j]
        r = se2_error(xi, xj, e.z)
        A, B = se2_jacobians(xi, xj, e.z)
        Omega = e.Omega
        chi2 += float(r.T @ Omega @ r)
        AtOmega = A.T @ Omega
        BtOmega = B.T @ Omega
        Hii = AtOmega @ A
        Hij = AtOmega @ B
        Hji = BtOmega @ A
        Hjj = BtOmega @ B
        bi = AtOmega @ r
        bj = BtOmega @ r
        for p, q, Hpq in [(e.i, e.i, Hii), (e.i, e.j, Hij), (e.j, e.i, Hji), (e.j, e.j, Hjj)]:
            if anchor_first_pose and (p == 0 or q == 0):
                continue
            ip, iq = idx(p), idx(q)
            for a in range(3):
                for bb in range(3):
                    H[ip + a, iq + bb] += Hpq[a, bb]
        if not (anchor_first_pose and e.i == 0):
            ii = idx(e.i)
            b[ii : ii + 3] += bi
        if not (anchor_first_pose and e.j == 0):
            jj = idx(e.j)
            b[jj : jj + 3] += bj
    return H.tocsr(), b, chi2


def apply_increment(X: np.ndarray, dx: np.ndarray, anchor_first_pose: bool = True) -> np.ndarray:
    X_new = X.copy()
    start = 1 if anchor_first_pose else 0
    for k in range(start, X.shape[0]):
        d = dx[3 * (k - start) : 3 * (k - start) + 3]
        X_new[k, 0] += d[0]
        X_new[k, 1] += d[1]
        X_new[k, 2] = wrap_angle(X_new[k, 2] + d[2])
    return X_new


def edges_of(graph: PoseGraph) -> list[EdgeSE2]:
    """The listing's edge list from a PoseGraph (conversion, not timed)."""
    return [
        EdgeSE2(int(i), int(j), np.array(z, dtype=float), np.array(om, dtype=float))
        for i, j, z, om in zip(graph.i, graph.j, graph.z, graph.info, strict=True)
    ]


@dataclass
class LoopRun:
    poses: np.ndarray
    chi2: list[float]  # chi2 at the start of each iteration (the listing's printed value)
    iterations: int
    seconds: float  # wall time of the iterations run
    converged: bool  # |dx| < 1e-8 was reached (the listing's only stopping test)


def gauss_newton(
    X0: np.ndarray, edges: list[EdgeSE2], iters: int = 10, stop_cost_tol: float | None = None
) -> LoopRun:
    """The listing's ``gauss_newton`` (anchored pose 0, no damping), without the print.

    ``stop_cost_tol`` adds the lesson's relative-decrease test (section 4), which the listing itself
    leaves out; the benchmark uses the package's default 1e-12 so both run the same iterations.
    """
    t0 = time.perf_counter()
    X = X0.copy()
    chi2s: list[float] = []
    converged = False
    for _ in range(iters):
        H, b, chi2 = build_normal_equations(X, edges, anchor_first_pose=True)
        if stop_cost_tol is not None and chi2s and abs(chi2s[-1] - chi2) <= stop_cost_tol * chi2s[-1]:
            converged = True
            break
        chi2s.append(chi2)
        dx = spsolve(H, -b)
        X = apply_increment(X, dx, anchor_first_pose=True)
        if np.linalg.norm(dx) < 1e-8:
            converged = True
            break
    return LoopRun(X, chi2s, len(chi2s), time.perf_counter() - t0, converged)
