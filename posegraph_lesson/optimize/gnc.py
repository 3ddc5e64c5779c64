"""Graduated non-convexity (Yang, Antonante, Tzoumas and Carlone 2020): GNC-GM and GNC-TLS.

A redescending kernel started far from the optimum switches the right closures off with the wrong ones
(chapter 13's ring). GNC replaces the kernel by a family of surrogates ``rho_mu`` that starts nearly
convex over the residuals at hand and ends at the kernel itself, and solves a sequence of IRLS problems,
each from the solution of the one before:

* **GNC-GM**: ``rho_mu(s) = mu cbar^2 s / (mu cbar^2 + s)``: Geman-McClure with ``c^2 = mu cbar^2``;
  ``mu`` starts at ``2 s_max / cbar^2`` and is divided by ``mu_step`` down to 1 (plain GM at ``cbar``).
* **GNC-TLS**: the surrogate of the truncated quadratic ``min(s, cbar^2)``
  (:func:`posegraph_lesson.optimize.robust._gnc_tls`); ``mu`` starts at ``cbar^2 / (2 s_max - cbar^2)`` and is
  multiplied by ``mu_step`` until every weight is 0 or 1.

``cbar^2`` is the largest squared Mahalanobis error a right edge may have (chi-square units, the same
as DCS's ``Phi``): by default the 0.99 quantile of a 3-dof chi-square, GTSAM's
``setInlierCostThresholdsAtProbability(0.99)``. Like every fixed threshold it assumes the information
matrices describe the noise; on a map whose information is conservative it is too wide.
Each step is a few iterations of LM with the surrogate as the kernel (IRLS), so every step descends the
surrogate it is at.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from ..core.graph import PoseGraph
from .initial import initial_guess
from .linearize import edge_costs
from .robust import Kernel, robust_edge_mask
from .solvers import SolverResult, levenberg_marquardt

#: The losses :func:`gnc` takes.
LOSSES = ("tls", "gm")


def _kernel(loss: str, cbar2: float, mu: float) -> Kernel:
    if loss == "gm":
        return Kernel("geman_mcclure", float(np.sqrt(mu * cbar2)))
    return Kernel("gnc_tls", float(np.sqrt(cbar2)), mu)


def _first_mu(loss: str, cbar2: float, s_max: float) -> float:
    if loss == "gm":
        return max(1.0, 2.0 * s_max / cbar2)
    return cbar2 / max(2.0 * s_max - cbar2, 1e-12 * cbar2) if 2.0 * s_max > cbar2 else 1e6


def gnc(
    graph: PoseGraph,
    *,
    loss: str = "tls",
    noise_bound: float | None = None,
    poses: ArrayLike | None = None,
    init: str = "odometry",
    robust_edges: str | ArrayLike = "loop_closures",
    mu_step: float = 1.4,
    max_steps: int = 100,
    inner_iterations: int = 10,
    error: str = "lesson",
    anchor: int | Sequence[int] | None = None,
) -> SolverResult:
    """Graduated non-convexity with the Geman-McClure (``"gm"``) or truncated-quadratic (``"tls"``) loss.

    Parameters
    ----------
    graph : PoseGraph
    loss : {"tls", "gm"}
    noise_bound : float, optional
        ``cbar^2`` in chi-square units (default ``chi2_3(0.99)`` = 11.34).
    poses : array_like (N, 3), optional
        Start; default the ``init`` guess.
    init : str
        Initial guess when ``poses`` is not given (default the odometry).
    robust_edges : {"loop_closures", "all"} or bool mask (M,)
        Edges that get the loss; the others stay quadratic.
    mu_step : float
        Factor between consecutive ``mu`` (Yang et al.'s 1.4).
    max_steps : int
        Cap on the number of ``mu`` values.
    inner_iterations : int
        LM iterations per ``mu``.

    Returns
    -------
    SolverResult
        Of the last step (its ``cost`` the last surrogate's), ``method="gnc_" + loss``, ``weights`` the
        final weights, ``iterations`` and ``solves`` summed over the steps; ``rejected`` marks the robust
        edges whose final weight is below 0.5 (for TLS the weights end at 0 or 1).
    """
    if loss not in LOSSES:
        raise ValueError(f"unknown GNC loss {loss!r}; use one of {', '.join(map(repr, LOSSES))}")
    if not mu_step > 1.0:
        raise ValueError(f"mu_step must be > 1, got {mu_step}")
    cbar2 = float(stats.chi2.ppf(0.99, 3)) if noise_bound is None else float(noise_bound)
    if not cbar2 > 0:
        raise ValueError(f"noise_bound must be positive, got {noise_bound}")
    mask = robust_edge_mask(graph, robust_edges)
    opts = {"robust_edges": mask, "error": error, "anchor": anchor, "max_iterations": inner_iterations}
    x = np.asarray(poses, dtype=float) if poses is not None else initial_guess(graph, init)
    s = edge_costs(graph, x, error=error)[mask]
    mu = _first_mu(loss, cbar2, float(s.max(initial=0.0)))
    iterations = solves = 0
    for _ in range(max_steps):
        res = levenberg_marquardt(graph, poses=x, kernel=_kernel(loss, cbar2, mu), **opts)
        x, iterations, solves = res.poses, iterations + res.iterations, solves + res.solves
        w = res.weights[mask]
        if loss == "gm" and mu <= 1.0:
            break
        if loss == "tls" and np.all((w < 1e-6) | (w > 1.0 - 1e-6)):
            break
        mu = max(1.0, mu / mu_step) if loss == "gm" else mu * mu_step
    res.method, res.iterations, res.solves = f"gnc_{loss}", iterations, solves
    res.rejected = mask & (res.weights < 0.5)
    return res
