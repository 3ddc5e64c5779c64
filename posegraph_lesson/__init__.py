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

The modules live in sub-packages by role (the README's package section lists them)::

    core/       poses and graphs: se2, graph, io, datasets, synthetic, metrics
    optimize/   the least-squares machinery and the solvers
    analysis/   what a solution tells: covariance, diagnostics, square-root information, marginalization, ...
    teach/      the notebooks' helpers: plotting, widgets, claims, the symbolic derivations
    exercises/  what a student imports: the exercises and their self-check
    grading/    the instructor's grader and the exercise generator (the ``grader`` extra)

Every module is also reachable by its short name (``from posegraph_lesson import se2, solvers``), and
every name above from the top level; both are imported on first use, so ``import posegraph_lesson``
itself loads neither SymPy nor Matplotlib.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: Each module's short name -> the sub-package holding it.
_MODULES = {
    **dict.fromkeys(("se2", "graph", "trees", "io", "file_records", "datasets", "synthetic", "outliers", "metrics"),
                    "core"),
    **dict.fromkeys(("problem", "linearize", "edge_terms", "hessian_layout", "linalg", "nested_dissection", "gauge",
                     "objective", "stopping", "result", "engine", "solvers", "trust_region", "robust", "gnc", "initial",
                     "auto"),
                    "optimize"),
    **dict.fromkeys(("covariance", "diagnostics", "consistency", "rejection", "sqrt_information",
                     "marginalization", "fixed_lag", "arrivals", "incremental", "factor_tree", "tree_rebuild",
                     "constrained_ordering", "peers"), "analysis"),
    **dict.fromkeys(("plotting", "widgets", "claims", "symbolic", "lambdified", "robust_demo"), "teach"),
    **dict.fromkeys(("catalogue", "judging", "comparisons", "case_inputs", "checks"), "exercises"),
    **dict.fromkeys(("grader", "kernel", "sandbox", "submissions", "report", "generator", "nbgrader_stubs"),
                    "grading"),
}
_SUBPACKAGES = ("core", "optimize", "analysis", "teach", "exercises", "grading")

#: Each public name -> the module defining it.
_NAMES = {
    "GraphFileError": "core.io",
    "read_graph": "core.io",
    "write_g2o": "core.io",
    "PoseGraph": "core.graph",
    "cost": "optimize.linearize",
    "initial_guess": "optimize.initial",
    "IterationRecord": "optimize.result",
    "SolverResult": "optimize.result",
    "gauss_newton": "optimize.solvers",
    "levenberg_marquardt": "optimize.solvers",
    "dogleg": "optimize.trust_region",
    "solve": "optimize.auto",
    "robust_solve": "analysis.rejection",
    "marginal_covariances": "analysis.covariance",
    "to_pose_frame": "analysis.covariance",
}

__all__ = sorted(_NAMES) + sorted(_MODULES)


def __getattr__(name: str) -> Any:
    """Import a public name or a module by its short name on first use (PEP 562)."""
    if name in _NAMES:
        value = getattr(importlib.import_module(f"{__name__}.{_NAMES[name]}"), name)
    elif name in _MODULES:
        value = importlib.import_module(f"{__name__}.{_MODULES[name]}.{name}")
    elif name in _SUBPACKAGES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # found once: later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__) | set(_SUBPACKAGES))


if TYPE_CHECKING:  # what static checkers and editors see; at run time __getattr__ imports these on demand
    from .analysis.covariance import marginal_covariances, to_pose_frame  # noqa: F401
    from .analysis.rejection import robust_solve  # noqa: F401
    from .core.graph import PoseGraph  # noqa: F401
    from .core.io import GraphFileError, read_graph, write_g2o  # noqa: F401
    from .optimize.auto import solve  # noqa: F401
    from .optimize.initial import initial_guess  # noqa: F401
    from .optimize.linearize import cost  # noqa: F401
    from .optimize.result import IterationRecord, SolverResult  # noqa: F401
    from .optimize.solvers import gauss_newton, levenberg_marquardt  # noqa: F401
    from .optimize.trust_region import dogleg  # noqa: F401
