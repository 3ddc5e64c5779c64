"""posegraph_lesson: the helper package of the course "Pose Graph Optimization (nonlinear least squares view)".

The stable public API (used by the notebooks, the exercises and outside scripts)::

    read_graph(path) -> PoseGraph              # g2o or TORO, detected from the content
    write_g2o(graph, path, poses=None)
    cost(graph, poses) -> float                # F(x) = sum e^T Omega e
    gauss_newton(graph, **options) -> SolverResult
    levenberg_marquardt(graph, **options) -> SolverResult   # .poses .cost .iterations .stop_reason .history
    dogleg(graph, **options) -> SolverResult                 # Powell's dogleg, the same options
    solve(graph) -> SolverResult               # the best optimum from several initial guesses
    robust_solve(graph) -> SolverResult        # wrong loop closures rejected (.weights, .rejected), no scale to tune
    marginal_covariances(result) -> (N, 3, 3)                # with the result's own error model and gauge

Submodules hold the rest, one role each (the README's package section lists them): se2, graph, io,
datasets, synthetic, metrics, problem, linearize, linalg, gauge, solvers, stopping, initial,
covariance, symbolic, peers, plotting, widgets, claims, and the exercise machinery.
"""

from . import auto, covariance, datasets, gauge, initial, io, linearize, metrics, peers, se2, solvers, synthetic
from .auto import solve
from .covariance import marginal_covariances, to_pose_frame
from .graph import PoseGraph
from .initial import initial_guess
from .io import GraphFileError, read_graph, write_g2o
from .linearize import cost
from .rejection import robust_solve
from .solvers import IterationRecord, SolverResult, gauss_newton, levenberg_marquardt
from .trust_region import dogleg

__version__ = "0.1.0"

__all__ = [
    "GraphFileError",
    "IterationRecord",
    "PoseGraph",
    "SolverResult",
    "auto",
    "cost",
    "covariance",
    "datasets",
    "dogleg",
    "gauge",
    "gauss_newton",
    "initial",
    "initial_guess",
    "io",
    "levenberg_marquardt",
    "linearize",
    "marginal_covariances",
    "metrics",
    "peers",
    "read_graph",
    "robust_solve",
    "se2",
    "solve",
    "solvers",
    "synthetic",
    "to_pose_frame",
    "write_g2o",
]
