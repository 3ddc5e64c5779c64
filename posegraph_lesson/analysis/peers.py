"""The same pose graph in GTSAM and g2o (the optional ``peers`` extra), solved and compared with ours.

* **GTSAM** (``pip install gtsam``, 4.3): one ``BetweenFactorPose2`` per edge with a Gaussian noise
  model of information ``Omega``, and a ``PriorFactorPose2`` on the anchor pose to fix the gauge.
  Its error is the SE(2) log-map of the relative error (our ``error="logmap"``, see
  :mod:`posegraph_lesson.teach.symbolic`). GTSAM's reported error is ``0.5 * sum e^T Omega e``, so its cost in
  the lesson's convention is twice that.
* **g2o** (the official bindings ``pip install g2opy``, module ``g2opy``, or the older ``g2o-python``
  wheel, module ``g2o``): one ``VertexSE2`` per pose (the anchor ``fixed``) and one ``EdgeSE2`` per
  edge. Its error is the lesson's (``(x, y, theta)`` of ``z^-1 x_i^-1 x_j``) and its ``chi2`` is the
  lesson's ``F`` (no 1/2). ``g2o-python`` 0.0.12 was built before NumPy 2. Under NumPy 2 every call
  that passes an array into C++ (``set_information``) crashes the interpreter. So it is used only
  after a probe in a child process has shown that it works.

Every function raises :class:`PeerUnavailable` (an ``ImportError``) with what to install when the
library is missing; :func:`status` says, without raising, what is there.
"""

from __future__ import annotations

import functools
import importlib
import subprocess
import sys
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from types import ModuleType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.graph import PoseGraph
from ..core.se2 import logmap_error, logmap_jacobians, retract_jacobian, wrap
from ..optimize.problem import default_anchors

Array = NDArray[np.float64]

#: What to install for this module.
INSTALL_HINT = "pip install 'posegraph-lesson[peers]'  (or: pip install gtsam g2opy)"

#: Convergence threshold for "tight" runs: relative decrease of the cost per iteration.
TIGHT_RELATIVE_DECREASE = 1e-12
#: The same tight rule for this package's solvers (keyword arguments): the relative-decrease test alone,
#: without the rate rule, which judges F only and may stop while the poses still move (ring).
TIGHT = {"cost_tol": TIGHT_RELATIVE_DECREASE, "step_tol": 0.0, "rate_tol": 0.0}


class PeerUnavailable(ImportError):
    """The optional library is not installed (or cannot be used in this environment)."""


_G2O_PROBE = (
    "import numpy as np, g2o\n"
    "e = g2o.EdgeSE2(); e.set_information(np.diag([1.0, 2.0, 3.0]))\n"
    "assert abs(float(e.information()[1, 1]) - 2.0) < 1e-12\n"
)


@functools.cache
def _gtsam() -> tuple[ModuleType | None, str]:
    try:
        return importlib.import_module("gtsam"), "gtsam " + _version("gtsam")
    except ImportError as exc:
        return None, f"gtsam is not installed ({exc}); {INSTALL_HINT}"


@functools.cache
def _g2o() -> tuple[ModuleType | None, str]:
    try:
        return importlib.import_module("g2opy"), "g2opy " + _version("g2opy")
    except ImportError:
        pass
    try:
        importlib.import_module("g2o")
    except ImportError as exc:
        return None, f"g2o is not installed ({exc}); {INSTALL_HINT}"
    # g2o-python: probe in a child process, because a failure is a segmentation fault, not an exception.
    probe = subprocess.run([sys.executable, "-c", _G2O_PROBE], capture_output=True, timeout=120)
    if probe.returncode != 0:
        return None, (
            f"g2o-python {_version('g2o-python')} is installed but crashes when given a matrix "
            f"(built before NumPy 2; exit code {probe.returncode}); install the official bindings: pip install g2opy"
        )
    return importlib.import_module("g2o"), "g2o-python " + _version("g2o-python")


def _version(dist: str) -> str:
    try:
        return version(dist)
    except PackageNotFoundError:
        return "(unknown version)"


def status() -> dict[str, str]:
    """``{"gtsam": ..., "g2o": ...}``: the library and version in use, or why it is not available."""
    return {"gtsam": _gtsam()[1], "g2o": _g2o()[1]}


def have_gtsam() -> bool:
    return _gtsam()[0] is not None


def have_g2o() -> bool:
    return _g2o()[0] is not None


def _required(found: tuple[ModuleType | None, str]) -> ModuleType:
    mod, why = found
    if mod is None:
        raise PeerUnavailable(why)
    return mod


def gtsam_module() -> ModuleType:
    """The ``gtsam`` module, or :class:`PeerUnavailable` saying what to install."""
    return _required(_gtsam())


def g2o_module() -> ModuleType:
    """The usable g2o bindings (``g2opy``, else a working ``g2o``), or :class:`PeerUnavailable`."""
    return _required(_g2o())


@dataclass
class PeerResult:
    """A peer library's solution, in the lesson's terms.

    Attributes
    ----------
    poses : ndarray, shape (N, 3)
        Optimized ``[x, y, theta]`` per pose row.
    cost : float
        The library's own objective in the lesson's convention ``sum e^T Omega e`` (no 1/2; edges
        only, the prior excluded), with its own error definition.
    iterations : int
    library : str
    error : str
        Which residual the library minimizes: ``"logmap"`` (GTSAM) or ``"lesson"`` (g2o).
    final_lambda : float
        GTSAM Levenberg-Marquardt's damping when it stopped (its upper bound, 1e5 by default, when it gave
        up); NaN for the other solvers.
    """

    poses: Array
    cost: float
    iterations: int
    library: str
    error: str
    final_lambda: float = float("nan")


def _anchor(graph: PoseGraph, anchor: int | None) -> int:
    """The pose the peers anchor: ``anchor``, else the first of
    :func:`~posegraph_lesson.optimize.problem.default_anchors`."""
    return int(default_anchors(graph, anchor)[0])


# --------------------------------------------------------------------------------------------------
# GTSAM
# --------------------------------------------------------------------------------------------------


def _exact_between_factor(gtsam: ModuleType, graph: PoseGraph, m: int):
    """A ``CustomFactor`` with GTSAM's between error but our Jacobians (exact at small angles too)."""
    z = graph.z[m].copy()

    def error(this, values, H):
        ki, kj = this.keys()
        pi, pj = values.atPose2(ki), values.atPose2(kj)
        xi = np.array([pi.x(), pi.y(), pi.theta()])
        xj = np.array([pj.x(), pj.y(), pj.theta()])
        if H is not None:  # GTSAM wants d e / d xi for its right perturbation x Exp(xi): chain through M
            A, B = logmap_jacobians(xi, xj, z)
            H[0] = A @ retract_jacobian(xi[2])
            H[1] = B @ retract_jacobian(xj[2])
        return logmap_error(xi, xj, z)

    noise = gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(graph.info[m]))
    return gtsam.CustomFactor(noise, [int(graph.i[m]), int(graph.j[m])], error)


def gtsam_problem(
    graph: PoseGraph,
    poses: ArrayLike | None = None,
    *,
    anchor: int | None = None,
    prior_sigma: float = 1e-2,
    exact_jacobians: bool = False,
):
    """The graph as a GTSAM ``NonlinearFactorGraph`` and initial ``Values`` (keys = pose rows).

    Parameters
    ----------
    graph : PoseGraph
    poses : array_like, shape (N, 3), optional
        Initial guess (default ``graph.poses``); the prior is centred on the anchor's entry.
    anchor : int, optional
        Pose row of the prior (default the file's first FIX pose, else 0).
    prior_sigma : float
        Standard deviation of the isotropic prior (m and rad): information ``I / prior_sigma^2``, the
        same in GTSAM's pose frame and in our global coordinates (an isotropic x, y block is rotation
        invariant), so ``gauge="prior", prior_info=np.eye(3) / prior_sigma**2`` is the same problem.
    exact_jacobians : bool
        ``False``: GTSAM's own ``BetweenFactorPose2``. ``True``: a ``CustomFactor`` (Python callback,
        slow) with the same error but the Jacobians of :func:`posegraph_lesson.core.se2.logmap_jacobians`
        (GTSAM 4.3's ``Pose2::LogmapDerivative`` is inaccurate for small rotation errors).

    Returns
    -------
    factor_graph : gtsam.NonlinearFactorGraph
        Factor ``m`` (``m < M``) is edge ``m``; the last factor is the prior.
    values : gtsam.Values
    """
    gtsam = gtsam_module()
    x = graph.checked_poses(poses)
    a = _anchor(graph, anchor)
    fg = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, (px, py, pt) in enumerate(x.tolist()):
        values.insert(k, gtsam.Pose2(px, py, pt))
    for m in range(graph.n_edges):
        if exact_jacobians:
            fg.add(_exact_between_factor(gtsam, graph, m))
            continue
        zx, zy, zt = graph.z[m].tolist()
        noise = gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(graph.info[m]))
        fg.add(gtsam.BetweenFactorPose2(int(graph.i[m]), int(graph.j[m]), gtsam.Pose2(zx, zy, zt), noise))
    fg.add(gtsam.PriorFactorPose2(a, gtsam.Pose2(*x[a].tolist()), gtsam.noiseModel.Isotropic.Sigma(3, prior_sigma)))
    return fg, values


def gtsam_poses(values, n_poses: int) -> Array:
    """``[x, y, theta]`` (N, 3) of keys ``0 .. n_poses - 1`` of a GTSAM ``Values``."""
    out = np.empty((n_poses, 3))
    for k in range(n_poses):
        p = values.atPose2(k)
        out[k] = (p.x(), p.y(), p.theta())
    return out


def gtsam_edge_cost(factor_graph, values, n_edges: int) -> float:
    """GTSAM's objective over the first ``n_edges`` factors, in the lesson's convention (2 x error)."""
    return float(sum(2.0 * factor_graph.at(m).error(values) for m in range(n_edges)))


def gtsam_optimize(
    graph: PoseGraph,
    poses: ArrayLike | None = None,
    *,
    tight: bool = True,
    anchor: int | None = None,
    prior_sigma: float = 1e-2,
    max_iterations: int = 1000,
    exact_jacobians: bool = False,
) -> PeerResult:
    """Solve with GTSAM's Levenberg-Marquardt from ``poses`` (default ``graph.poses``).

    Parameters
    ----------
    tight : bool
        ``True``: stop only when the relative decrease falls below :data:`TIGHT_RELATIVE_DECREASE`
        (absolute threshold 0). ``False``: GTSAM's defaults (relative and absolute decrease 1e-5, at
        most 100 iterations).
    anchor, prior_sigma, exact_jacobians
        As for :func:`gtsam_problem`.

    Raises
    ------
    RuntimeError
        GTSAM's "Indeterminate linear system" when its elimination meets a (numerically) singular
        pivot (GTSAM's Gauss-Newton raises it; its LM may instead stop at iteration 0).
    """
    gtsam = gtsam_module()
    fg, values = gtsam_problem(graph, poses, anchor=anchor, prior_sigma=prior_sigma, exact_jacobians=exact_jacobians)
    params = gtsam.LevenbergMarquardtParams()
    if tight:
        params.setRelativeErrorTol(TIGHT_RELATIVE_DECREASE)
        params.setAbsoluteErrorTol(0.0)
        params.setMaxIterations(int(max_iterations))
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
    result = opt.optimize()
    return PeerResult(
        gtsam_poses(result, graph.n_poses), gtsam_edge_cost(fg, result, graph.n_edges), int(opt.iterations()),
        "gtsam", "logmap", float(opt.lambda_()),
    )


def gtsam_gauss_newton(graph: PoseGraph, poses: ArrayLike | None = None, *, anchor: int | None = None,
                       prior_sigma: float = 1e-2) -> PeerResult:
    """One run of GTSAM's Gauss-Newton with its default parameters (raises GTSAM's errors as they are)."""
    gtsam = gtsam_module()
    fg, values = gtsam_problem(graph, poses, anchor=anchor, prior_sigma=prior_sigma)
    opt = gtsam.GaussNewtonOptimizer(fg, values)
    result = opt.optimize()
    return PeerResult(
        gtsam_poses(result, graph.n_poses), gtsam_edge_cost(fg, result, graph.n_edges), int(opt.iterations()),
        "gtsam", "logmap",
    )


def gtsam_marginals(
    graph: PoseGraph,
    poses: ArrayLike,
    rows: ArrayLike | None = None,
    *,
    anchor: int | None = None,
    prior_sigma: float = 1e-2,
) -> Array:
    """GTSAM's ``Marginals(...).marginalCovariance`` at ``poses`` (normally the optimum), shape (K, 3, 3).

    In GTSAM's convention: the tangent space of each pose with a right perturbation, i.e. x, y along
    and across the pose's heading (compare with :func:`posegraph_lesson.analysis.covariance.to_pose_frame`).
    The gauge is the prior of :func:`gtsam_problem` (``prior_sigma``).
    """
    gtsam = gtsam_module()
    fg, values = gtsam_problem(graph, poses, anchor=anchor, prior_sigma=prior_sigma)
    marg = gtsam.Marginals(fg, values)
    keys = np.arange(graph.n_poses) if rows is None else np.atleast_1d(np.asarray(rows, dtype=np.int64))
    return np.array([marg.marginalCovariance(int(k)) for k in keys])


# --------------------------------------------------------------------------------------------------
# g2o
# --------------------------------------------------------------------------------------------------


def g2o_optimize(
    graph: PoseGraph,
    poses: ArrayLike | None = None,
    *,
    tight: bool = True,
    iterations: int = 10,
    method: str = "gauss_newton",
    anchor: int | None = None,
    max_iterations: int = 1000,
) -> PeerResult:
    """Solve with g2o (``VertexSE2`` / ``EdgeSE2``, the anchor vertex fixed) from ``poses``.

    Parameters
    ----------
    tight : bool
        ``True``: iterate until the relative decrease of chi2 falls below
        :data:`TIGHT_RELATIVE_DECREASE` (g2o's ``SparseOptimizerTerminateAction``, at most
        ``max_iterations``). ``False``: exactly ``iterations`` iterations. ``optimize(n)`` has no
        convergence test of its own: a fixed budget is g2o's default behaviour.
    method : {"gauss_newton", "levenberg_marquardt"}
    """
    g2o = g2o_module()
    x = graph.checked_poses(poses)
    a = _anchor(graph, anchor)
    opt = g2o.SparseOptimizer()
    block = g2o.BlockSolverSE2(g2o.LinearSolverEigenSE2())
    if method == "gauss_newton":
        opt.set_algorithm(g2o.OptimizationAlgorithmGaussNewton(block))
    elif method == "levenberg_marquardt":
        opt.set_algorithm(g2o.OptimizationAlgorithmLevenberg(block))
    else:
        raise ValueError(f"unknown method {method!r}; use 'gauss_newton' or 'levenberg_marquardt'")
    for k, (px, py, pt) in enumerate(x.tolist()):
        v = g2o.VertexSE2()
        v.set_id(k)
        v.set_estimate(g2o.SE2(px, py, pt))
        v.set_fixed(k == a)
        opt.add_vertex(v)
    for m in range(graph.n_edges):
        e = g2o.EdgeSE2()
        e.set_vertex(0, opt.vertex(int(graph.i[m])))
        e.set_vertex(1, opt.vertex(int(graph.j[m])))
        e.set_measurement(g2o.SE2(*graph.z[m].tolist()))
        e.set_information(np.ascontiguousarray(graph.info[m]))
        opt.add_edge(e)
    opt.initialize_optimization()
    if tight:
        stop = g2o.SparseOptimizerTerminateAction()
        stop.set_gain_threshold(TIGHT_RELATIVE_DECREASE)
        stop.set_max_iterations(int(max_iterations))
        opt.add_post_iteration_action(stop)
        n = opt.optimize(int(max_iterations))
    else:
        n = opt.optimize(int(iterations))
    opt.compute_active_errors()
    out = np.array([opt.vertex(k).estimate().to_vector() for k in range(graph.n_poses)], dtype=float)
    return PeerResult(out, float(opt.active_chi2()), int(n), "g2o", "lesson")


def pose_difference(a: ArrayLike, b: ArrayLike) -> tuple[float, float]:
    """Largest position difference (m, Euclidean) and heading difference (rad, wrapped) of two (N, 3)."""
    p, q = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if p.shape != q.shape or p.shape[-1:] != (3,):
        raise ValueError(f"pose arrays must have equal shapes (N, 3), got {p.shape} and {q.shape}")
    dpos = float(np.max(np.linalg.norm(p[:, :2] - q[:, :2], axis=1))) if len(p) else 0.0
    dth = float(np.max(np.abs(wrap(p[:, 2] - q[:, 2])))) if len(p) else 0.0
    return dpos, dth
