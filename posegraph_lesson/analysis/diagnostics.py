"""Chi-square diagnostics: is the optimum consistent with the noise model, and which edges are not?

Under the lesson's Gaussian model each edge's squared Mahalanobis error at the truth,
``s_k = e_k^T Omega_k e_k``, is chi-square distributed with 3 degrees of freedom (one per residual
component). At the least-squares optimum ``F* = sum_k s_k`` (priors included) is, to first order,
chi-square with ``dof = (number of residual components) - (number of parameters the data determine)``:
``3M - 3(N - 1)`` for one connected graph anchored at one pose. So

* ``F* / dof`` far above 1: the measurements disagree more than their information claims
  (information too confident, or wrong edges);
* ``F* / dof`` far below 1: they agree better than claimed (information conservative: the
  covariances of the file are larger than the real noise, so the reported uncertainty is pessimistic);
* an edge whose ``s_k`` exceeds the chi-square quantile ``chi2_3(0.95) = 7.81`` is suspicious
  (5% of good edges exceed it too: a flag, not a verdict).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from ..core import se2
from ..core.graph import PoseGraph
from ..optimize.gauge import connected_pieces
from ..optimize.linearize import edge_costs
from ..optimize.problem import Problem, problem_at

Array = NDArray[np.float64]

#: Residual components per edge (an SE(2) between-error).
EDGE_DIM = 3


def edge_chi2(graph: PoseGraph, poses: ArrayLike | None = None, *, error: str = "lesson") -> Array:
    """Each edge's ``chi2_k = e_k^T Omega_k e_k`` at ``poses`` (default ``graph.poses``), shape (M,)."""
    return edge_costs(graph, poses, error=error)


def chi2_threshold(confidence: float = 0.95, dim: int = EDGE_DIM) -> float:
    """The ``confidence`` quantile of a chi-square with ``dim`` degrees of freedom (0.95, 3: 7.81)."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return float(stats.chi2.ppf(confidence, dim))


def flag_edges(chi2: ArrayLike, confidence: float = 0.95, dim: int = EDGE_DIM) -> NDArray[np.bool_]:
    """Edges whose chi2 (M,) exceeds :func:`chi2_threshold`, a boolean mask (M,)."""
    return np.asarray(chi2, dtype=float) > chi2_threshold(confidence, dim)


def degrees_of_freedom(source: object, **options) -> int:
    """Residual components minus the parameters the data determine.

    ``3 M + 3 P - (3 N_free - 3 L)``: ``M`` edges, ``P`` priors (``gauge="prior"``: one per anchor
    row), ``N_free`` poses not held fixed (``gauge="anchor"``), ``L`` connected pieces with neither an
    anchor nor a prior (their three gauge directions cost nothing and fit nothing). One connected
    piece anchored at one pose gives the lesson's ``3M - 3(N - 1)``; a prior instead of the anchor adds
    three residuals and three parameters and gives the same number.

    Parameters
    ----------
    source : SolverResult, Problem or PoseGraph
        What was solved: a result or a Problem carries its gauge and anchors; a graph takes the solvers'
        ``gauge`` ({"anchor", "prior", "none"}, default "anchor") and ``anchor`` keywords (default the
        file's FIX poses, else pose 0). See :func:`~posegraph_lesson.optimize.problem.problem_at`.
    """
    poses = source.initial_poses if isinstance(source, Problem) else None  # the count does not depend on them
    problem, _ = problem_at(source, poses, **options)
    graph, gauge = problem.graph, problem.gauge
    rows = np.unique(problem.anchors) if gauge != "none" else np.zeros(0, np.int64)
    k, labels = connected_pieces(graph)
    loose = k - len(np.unique(labels[rows]))
    n_free = graph.n_poses - (len(rows) if gauge == "anchor" else 0)
    n_priors = len(rows) if gauge == "prior" else 0
    return int(EDGE_DIM * graph.n_edges + 3 * n_priors - (3 * n_free - 3 * loose))


@dataclass(frozen=True)
class GlobalTest:
    """The chi-square test of an optimum's cost against its degrees of freedom.

    Attributes
    ----------
    cost : float
        ``F*`` (priors included).
    dof : int
    ratio : float
        ``F* / dof`` (1 for a model that describes the noise).
    lower, upper : float
        The two-sided acceptance interval of ``F*`` at the test's confidence.
    p_low, p_high : float
        ``P(chi2_dof <= F*)`` and ``P(chi2_dof >= F*)``.
    verdict : {"consistent", "too small", "too large"}
        ``"too small"``: the information matrices are conservative (the data are better than claimed);
        ``"too large"``: over-confident information or wrong edges.
    """

    cost: float
    dof: int
    ratio: float
    lower: float
    upper: float
    p_low: float
    p_high: float
    verdict: str

    def summary(self) -> str:
        return (f"F* = {self.cost:.6g} against {self.dof} degrees of freedom (F*/dof = {self.ratio:.3g}; "
                f"accepted range [{self.lower:.6g}, {self.upper:.6g}]): {self.verdict}")


def global_test(cost: float, dof: int, confidence: float = 0.95) -> GlobalTest:
    """Two-sided chi-square test of ``F*`` against ``dof`` degrees of freedom.

    Parameters
    ----------
    cost : float
        The optimum's ``F*`` (the lesson's sum, no factor 1/2).
    dof : int
        From :func:`degrees_of_freedom` (> 0).
    confidence : float
        Probability mass of the accepted interval.
    """
    if dof <= 0:
        raise ValueError(f"the test needs dof > 0 (more residuals than parameters), got {dof}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    a = 0.5 * (1.0 - confidence)
    lo, hi = (float(v) for v in stats.chi2.ppf([a, 1.0 - a], dof))
    p_low, p_high = float(stats.chi2.cdf(cost, dof)), float(stats.chi2.sf(cost, dof))
    verdict = "too small" if cost < lo else "too large" if cost > hi else "consistent"
    return GlobalTest(float(cost), int(dof), float(cost) / dof, lo, hi, p_low, p_high, verdict)



def standardized_chi2(result, edges: ArrayLike, *, chunk: int = 300) -> Array:
    """Leverage-corrected chi2 of edges of the solved graph: ``e^T (Sigma_k - J_k H^-1 J_k^T)^-1 e`` (K,).

    At an optimum an edge's own pull has moved the poses towards it, so its plain chi2 is deflated, the
    more the larger its leverage (how much of the information about its two poses it carries alone): a
    wrong closure between two loosely tied places can end with a small chi2 and still bend the map.
    Dividing by the covariance the residual really has at the optimum, ``Sigma_k - J_k H^-1 J_k^T``,
    undoes that, so the statistic is again chi-square with 3 dof for a right edge.

    Parameters
    ----------
    result : SolverResult
        A least-squares solve (its problem's graph, error model and gauge).
    edges : array_like of int, shape (K,)
        Edges of that graph.
    chunk : int
        Edges per block of right-hand sides (memory: ``3 chunk`` vectors of the state's size).
    """
    return residual_chi2(result, result.problem.graph, edges, leverage=-1.0, chunk=chunk)


def residual_chi2(result, graph: PoseGraph, edges: ArrayLike, *, leverage: float,
                  chunk: int = 300) -> Array:
    """``e_k^T (Sigma_k + leverage J_k H^-1 J_k^T)^-1 e_k`` (K,) of edges of ``graph`` at ``result.poses``.

    H is ``result``'s information (:func:`~posegraph_lesson.analysis.covariance.posterior_information`) and
    ``J_k`` the edge's Jacobian in its state. ``leverage=-1`` is the covariance a residual of the solved graph
    has at its optimum (:func:`standardized_chi2`); ``+1`` that of an edge the solve did not use, its noise
    plus its poses' uncertainty (the innovation test of :func:`posegraph_lesson.analysis.rejection.predicted_chi2`).
    ``graph`` has ``result``'s poses (its own graph, or one with more edges). ``chunk`` edges share a block of
    right-hand sides (memory: ``3 chunk`` vectors of the state's size).
    """
    from ..optimize.linalg import make_solver
    from ..optimize.linearize import residuals as edge_residuals
    from .covariance import posterior_information

    x = result.poses
    k = np.asarray(edges, dtype=np.int64).reshape(-1)
    H, var = posterior_information(result)
    solver = make_solver("auto")
    solver.factor(H)
    e = edge_residuals(graph, x, error=result.problem.error)[k]
    A, B = se2.between_jacobians(x[graph.i[k]], x[graph.j[k]], graph.z[k])
    out = np.empty(len(k))
    for c0 in range(0, len(k), chunk):
        rows = np.arange(c0, min(c0 + chunk, len(k)))
        J = np.zeros((3 * len(rows), H.shape[0]))
        for blk, ends in ((A, graph.i[k]), (B, graph.j[k])):
            for r, m in enumerate(rows):
                if var[ends[m]] >= 0:
                    J[3 * r:3 * r + 3, var[ends[m]]:var[ends[m]] + 3] = blk[m]
        X = solver.solve(J.T) if J.size else np.zeros((H.shape[0], 0))
        for r, m in enumerate(rows):
            JHJ = J[3 * r:3 * r + 3] @ X[:, 3 * r:3 * r + 3]
            S = np.linalg.inv(graph.info[k[m]]) + leverage * 0.5 * (JHJ + JHJ.T)
            # lstsq: with leverage -1 an edge that alone fixes its poses leaves S (near) singular.
            out[m] = float(e[m] @ np.linalg.lstsq(S, e[m], rcond=1e-12)[0])
    return out
