"""GTSAM's Levenberg-Marquardt and Dogleg on a PoseGraph, for the benchmark (optional: the ``peers`` extra).

Conventions, and where they differ from the lesson's:

* each edge becomes ``BetweenFactorPose2(i, j, Pose2(dx, dy, dtheta), noiseModel.Gaussian.Information(Omega))``;
  GTSAM's residual is the SE(2) log-map ``Logmap(z^-1 (x_i^-1 x_j))`` (``error="logmap"`` in this package),
  not the lesson's rotated difference, so its optimum differs slightly; the benchmark scores every result
  with the lesson's F. The tangent order of Pose2 is ``(x, y, theta)``, the g2o order, so Omega is used as is.
* GTSAM minimises ``1/2 sum ||e||^2_Omega`` (the lesson's F has no 1/2).
* the gauge: a ``PriorFactorPose2`` on pose 0 at its initial value with sigma 1e-6 (our solvers anchor
  pose 0 exactly); its cost is negligible.
* parameters: GTSAM's defaults. LM: lambda 1e-5, factor 10, relative and absolute error tolerance 1e-5,
  100 iterations, COLAMD ordering, multifrontal Cholesky. Dogleg: initial radius 1, the same tolerances
  and iteration cap.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from posegraph_lesson import peers
from posegraph_lesson.core.graph import PoseGraph


def import_gtsam():
    """The ``gtsam`` module, or None when it is not installed."""
    return peers.gtsam_module() if peers.have_gtsam() else None


@dataclass
class GtsamRun:
    poses: np.ndarray | None  # (N, 3), None when GTSAM failed
    iterations: int
    seconds: float  # wall time of the optimizer's construction + optimize() only
    error: str = ""  # GTSAM's exception text when it failed


def build(graph: PoseGraph, poses: np.ndarray | None = None):
    """GTSAM's factor graph and initial Values (from ``poses``, default the graph's) (not timed)."""
    return peers.gtsam_problem(graph, poses, prior_sigma=1e-6)


def optimize(graph: PoseGraph, built=None, method: str = "lm") -> GtsamRun:
    """Run GTSAM's LM (``method="lm"``) or Dogleg (``"dogleg"``) with its default parameters."""
    gtsam = import_gtsam()
    fg, values = built if built is not None else build(graph)
    t0 = time.perf_counter()
    try:
        if method == "lm":
            opt = gtsam.LevenbergMarquardtOptimizer(fg, values, gtsam.LevenbergMarquardtParams())
        elif method == "dogleg":
            opt = gtsam.DoglegOptimizer(fg, values, gtsam.DoglegParams())
        else:
            raise ValueError(f"unknown GTSAM method {method!r}")
        result = opt.optimize()
    except RuntimeError as exc:  # e.g. "Indeterminant linear system"
        first = next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)
        return GtsamRun(None, 0, time.perf_counter() - t0, first[:80])
    seconds = time.perf_counter() - t0
    return GtsamRun(peers.gtsam_poses(result, graph.n_poses), int(opt.iterations()), seconds)


def levenberg_marquardt(graph: PoseGraph, built=None) -> GtsamRun:
    """GTSAM's LM with its default parameters from the initial Values of ``built`` (default the file's poses)."""
    return optimize(graph, built, "lm")
