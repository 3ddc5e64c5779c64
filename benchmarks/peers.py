"""GTSAM's Levenberg-Marquardt on a PoseGraph, for the benchmark (optional: the ``peers`` extra).

Conventions, and where they differ from the lesson's:

* each edge becomes ``BetweenFactorPose2(i, j, Pose2(dx, dy, dtheta), noiseModel.Gaussian.Information(Omega))``;
  GTSAM's residual is the SE(2) log-map ``Logmap(z^-1 (x_i^-1 x_j))`` (``error="logmap"`` in this package),
  not the lesson's rotated difference, so its optimum differs slightly; the benchmark scores every result
  with the lesson's F. The tangent order of Pose2 is ``(x, y, theta)``, the g2o order, so Omega is used as is.
* GTSAM minimises ``1/2 sum ||e||^2_Omega`` (the lesson's F has no 1/2).
* the gauge: a ``PriorFactorPose2`` on pose 0 at its initial value with sigma 1e-6 (our solvers anchor
  pose 0 exactly); its cost is negligible.
* parameters: GTSAM's defaults (lambda 1e-5, factor 10, relative and absolute error tolerance 1e-5,
  100 iterations, COLAMD ordering, multifrontal Cholesky).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from posegraph_lesson import peers
from posegraph_lesson.graph import PoseGraph


def import_gtsam():
    """The ``gtsam`` module, or None when it is not installed."""
    return peers.gtsam_module() if peers.have_gtsam() else None


@dataclass
class GtsamRun:
    poses: np.ndarray | None  # (N, 3), None when GTSAM failed
    iterations: int
    seconds: float  # wall time of LevenbergMarquardtOptimizer(...) + optimize() only
    error: str = ""  # GTSAM's exception text when it failed


def build(graph: PoseGraph):
    """GTSAM's factor graph and initial Values from a PoseGraph (not timed): the package's builder."""
    return peers.gtsam_problem(graph, prior_sigma=1e-6)


def levenberg_marquardt(graph: PoseGraph, built=None) -> GtsamRun:
    """Run GTSAM's LM with its default parameters from the file's poses."""
    gtsam = import_gtsam()
    fg, values = built if built is not None else build(graph)
    params = gtsam.LevenbergMarquardtParams()
    t0 = time.perf_counter()
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
        result = opt.optimize()
    except RuntimeError as exc:  # e.g. "Indeterminant linear system"
        return GtsamRun(None, 0, time.perf_counter() - t0, str(exc).splitlines()[0][:80])
    seconds = time.perf_counter() - t0
    return GtsamRun(peers.gtsam_poses(result, graph.n_poses), int(opt.iterations()), seconds)
