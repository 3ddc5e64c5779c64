"""Robust kernels: the cost ``rho(s)`` of an edge's squared Mahalanobis error and its IRLS weight.

The lesson's objective sums ``s_k = e_k^T Omega_k e_k`` over the edges; a wrong loop closure has a
huge ``s_k`` and, squared, dominates the sum. A robust kernel replaces ``s_k`` by ``rho(s_k)``, which
is ``s`` near zero (``rho(0) = 0``, ``rho'(0) = 1``) and grows more slowly (or not at all) far out::

    F_rho(x) = sum_k rho(s_k(x))            (the robust cost; no factor 1/2, as in the lesson)

Its gradient is ``sum_k rho'(s_k) 2 J_k^T Omega_k e_k``: the least-squares gradient with each edge's
information scaled by the weight ``w_k = rho'(s_k)``. Iteratively reweighted least squares (IRLS)
therefore solves the lesson's normal equations with ``Omega_k`` replaced by ``w_k Omega_k``, the
weights recomputed at every linearization point. :class:`RobustNormalEquations` does exactly that,
on top of :class:`~posegraph_lesson.optimize.linearize.NormalEquations`.

Scales follow GTSAM's ``noiseModel.mEstimator`` (and g2o's kernels): for Huber, Cauchy and
Geman-McClure ``kernel_scale`` is ``c`` in units of the Mahalanobis distance ``sqrt(s)``; for DCS it is
Agarwal et al.'s ``Phi`` in units of ``s`` (chi-square).

========================  ====================================  =================================
kernel                    rho(s)                                weight rho'(s)
========================  ====================================  =================================
``"huber"``               s if s <= c^2, else 2 c sqrt(s) - c^2  1, else c / sqrt(s)
``"cauchy"``              c^2 log(1 + s / c^2)                   c^2 / (c^2 + s)
``"geman_mcclure"``       c^2 s / (c^2 + s)                      c^4 / (c^2 + s)^2
``"dcs"``                 s if s <= Phi, else 3 Phi - 4 Phi^2 /  min(1, 2 Phi / (Phi + s))^2
                          (Phi + s)
========================  ====================================  =================================

DCS (dynamic covariance scaling) is defined by its weight, the square of the closed-form scale
``min(1, 2 Phi / (Phi + s))`` that Agarwal et al. (2013) derive from switchable constraints; the
``rho`` above is the cost whose derivative that weight is (continuous with slope 1 at ``s = Phi``,
bounded by ``3 Phi``), so the solvers' acceptance tests compare costs that IRLS really descends.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.graph import PoseGraph
from .linearize import prior_cost

Array = NDArray[np.float64]

#: The kernels' default scales: Huber's and Cauchy's ``c`` at the 95% quantile of a 3-dof chi-square's
#: square root (``sqrt(7.81)``), Geman-McClure's ``c = 1`` and DCS's ``Phi = 1`` (Agarwal et al.'s choice).
DEFAULT_SCALES = {"huber": 2.7955, "cauchy": 2.7955, "geman_mcclure": 1.0, "dcs": 1.0}


def _huber(s: Array, c: float) -> tuple[Array, Array]:
    r = np.sqrt(s)
    inside = r <= c
    rho = np.where(inside, s, 2.0 * c * r - c * c)
    w = np.where(inside, 1.0, c / np.where(inside, 1.0, r))
    return rho, w


def _cauchy(s: Array, c: float) -> tuple[Array, Array]:
    c2 = c * c
    return c2 * np.log1p(s / c2), c2 / (c2 + s)


def _geman_mcclure(s: Array, c: float) -> tuple[Array, Array]:
    c2 = c * c
    d = c2 + s
    return c2 * s / d, (c2 / d) ** 2


def _dcs(s: Array, phi: float) -> tuple[Array, Array]:
    inside = s <= phi
    rho = np.where(inside, s, 3.0 * phi - 4.0 * phi * phi / (phi + s))
    return rho, dcs_scale(s, phi) ** 2


def dcs_scale(s: ArrayLike, phi: float) -> Array:
    """Agarwal et al.'s closed-form scale of each edge's error, ``min(1, 2 Phi / (Phi + s))``, shape like ``s``."""
    s = np.asarray(s, dtype=float)
    return np.minimum(1.0, 2.0 * phi / (phi + s))


def _gnc_tls(s: Array, c: float, mu: float) -> tuple[Array, Array]:
    """Yang et al.'s (2020) surrogate of the truncated quadratic ``min(s, c^2)`` at control parameter ``mu``.

    Quadratic for ``s <= mu / (mu + 1) c^2``, flat (``c^2``) for ``s >= (mu + 1) / mu c^2``, and in
    between ``2 c sqrt(mu (mu + 1) s) - mu (c^2 + s)``, whose weight is ``c sqrt(mu (mu + 1) / s) - mu``.
    Small ``mu``: nearly convex over the residuals at hand; ``mu -> inf``: the truncated quadratic.
    """
    c2 = c * c
    lo, hi = mu / (mu + 1.0) * c2, (mu + 1.0) / mu * c2
    r = np.sqrt(np.maximum(s, lo))
    k = c * np.sqrt(mu * (mu + 1.0))
    rho = np.where(s <= lo, s, np.where(s >= hi, c2, 2.0 * k * r - mu * (c2 + s)))
    w = np.where(s <= lo, 1.0, np.where(s >= hi, 0.0, k / r - mu))
    return rho, w


_KERNELS: dict[str, Callable[[Array, float], tuple[Array, Array]]] = {
    "huber": _huber,
    "cauchy": _cauchy,
    "geman_mcclure": _geman_mcclure,
    "dcs": _dcs,
}
#: The kernel names the solvers' ``kernel=`` takes.
KERNELS = tuple(_KERNELS)
#: Kernels with a control parameter ``mu`` besides the scale (:mod:`posegraph_lesson.optimize.gnc`).
_SCHEDULED: dict[str, Callable[[Array, float, float], tuple[Array, Array]]] = {"gnc_tls": _gnc_tls}


@dataclass(frozen=True)
class Kernel:
    """A robust kernel with its scale.

    Attributes
    ----------
    name : {"huber", "cauchy", "geman_mcclure", "dcs", "gnc_tls"}
    scale : float
        ``c`` (Mahalanobis-distance units) or, for DCS, ``Phi`` (chi-square units); see the module docstring.
    mu : float, optional
        The control parameter of a graduated kernel (``"gnc_tls"``; required there, refused elsewhere).
    """

    name: str
    scale: float
    mu: float | None = None

    def __post_init__(self) -> None:
        if self.name not in _KERNELS and self.name not in _SCHEDULED:
            raise ValueError(f"unknown kernel {self.name!r}; use one of {', '.join(map(repr, KERNELS))}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"kernel_scale must be a positive number, got {self.scale!r}")
        if (self.name in _SCHEDULED) != (self.mu is not None):
            raise ValueError(f"kernel {self.name!r}: mu is required by a graduated kernel and only there")
        if self.mu is not None and not (np.isfinite(self.mu) and self.mu > 0):
            raise ValueError(f"mu must be a positive number, got {self.mu!r}")

    def rho_and_weight(self, s: ArrayLike) -> tuple[Array, Array]:
        """``rho(s)`` and ``rho'(s)`` for squared errors ``s >= 0`` of any shape."""
        s = np.asarray(s, dtype=float)
        if np.any(s < 0):
            raise ValueError("squared errors s = e^T Omega e must be >= 0")
        if self.mu is not None:
            return _SCHEDULED[self.name](s, float(self.scale), float(self.mu))
        return _KERNELS[self.name](s, float(self.scale))

    def rho(self, s: ArrayLike) -> Array:
        """The robust cost of squared errors ``s`` (shape like ``s``)."""
        return self.rho_and_weight(s)[0]

    def weight(self, s: ArrayLike) -> Array:
        """The IRLS weight ``rho'(s)`` (in (0, 1]) of squared errors ``s`` (shape like ``s``)."""
        return self.rho_and_weight(s)[1]


def make_kernel(kernel: str | Kernel, scale: float | None = None) -> Kernel:
    """A :class:`Kernel` from a name and an optional scale (default :data:`DEFAULT_SCALES`)."""
    if isinstance(kernel, Kernel):
        return kernel if scale is None else Kernel(kernel.name, float(scale), kernel.mu)
    if kernel not in _KERNELS:
        raise ValueError(f"unknown kernel {kernel!r}; use one of {', '.join(map(repr, KERNELS))}")
    return Kernel(kernel, float(DEFAULT_SCALES[kernel] if scale is None else scale))


def robust_edge_mask(graph: PoseGraph, robust_edges: str | ArrayLike = "loop_closures") -> NDArray[np.bool_]:
    """Which edges get the kernel, shape (M,).

    Parameters
    ----------
    robust_edges : {"loop_closures", "all"} or array_like of bool, shape (M,)
        ``"loop_closures"`` (odometry stays quadratic: a robot rarely mis-measures its own motion, and
        a kernel on the chain could cut the graph apart), ``"all"``, or an explicit mask.
    """
    if isinstance(robust_edges, str):
        if robust_edges == "loop_closures":
            return graph.is_loop_closure
        if robust_edges == "all":
            return np.ones(graph.n_edges, dtype=bool)
        raise ValueError(f"unknown robust_edges {robust_edges!r}; use 'loop_closures', 'all' or a boolean mask")
    mask = np.asarray(robust_edges)
    if mask.dtype != bool or mask.shape != (graph.n_edges,):
        raise ValueError(
            f"robust_edges must be a boolean mask of shape ({graph.n_edges},), got {mask.dtype} {mask.shape}"
        )
    return mask.copy()


class RobustNormalEquations:
    """IRLS normal equations: :class:`~posegraph_lesson.optimize.linearize.NormalEquations` with kernel weights.

    At each linearization point the squared errors ``s_k`` give the weights ``w_k = rho'(s_k)`` (1 on
    the edges outside the mask), and H and g are the lesson's with ``Omega_k`` scaled by ``w_k``:
    one per-edge weight array handed to the one assembly (``NormalEquations.assemble(..., weights=w)``),
    no loop over edges. The cost it reports, :meth:`cost`, is the robust cost ``sum_k rho(s_k)``
    (quadratic edges count ``s_k``), priors included.

    It offers what the solvers use of a ``NormalEquations`` (``assemble``, ``cost``, ``residuals``,
    the diagonal slots, ``graph``, ``priors``, ``error``; the rest is forwarded), so a solver takes either.

    Parameters
    ----------
    ne : NormalEquations
        The least-squares assembly (anchors, priors and error model).
    kernel : Kernel
    mask : ndarray of bool, shape (M,)
        Edges that get the kernel.
    """

    def __init__(self, ne, kernel: Kernel, mask: NDArray[np.bool_]) -> None:
        self.ne = ne
        self.kernel = kernel
        self.mask = np.asarray(mask, dtype=bool)
        if self.mask.shape != (ne.graph.n_edges,):
            raise ValueError(f"mask must have shape ({ne.graph.n_edges},), got {self.mask.shape}")

    def __getattr__(self, name: str):
        # graph, priors, error, n, residuals, diagonal slots, patterns, ...: the least-squares assembly's.
        if name == "ne":
            raise AttributeError(name)
        return getattr(self.ne, name)

    def rho_and_weight(self, s: Array) -> tuple[Array, Array]:
        """Per-edge robust cost and weight (M,) of the squared errors ``s`` (M,)."""
        return self.weights_of(self.kernel, self.mask, s)

    @staticmethod
    def weights_of(kernel: Kernel, mask: NDArray[np.bool_], s: Array) -> tuple[Array, Array]:
        """``rho(s_k)`` and ``rho'(s_k)`` (M,) on the ``mask`` edges; ``s_k`` and 1 (quadratic) elsewhere."""
        rho, w = s.copy(), np.ones_like(s)
        rho[mask], w[mask] = kernel.rho_and_weight(s[mask])
        return rho, w

    def _squared_errors(self, poses: Array, residuals: ArrayLike | None) -> tuple[Array, Array]:
        e = self.ne.residuals(poses) if residuals is None else np.asarray(residuals, dtype=float)
        return e, np.einsum("mi,mij,mj->m", e, self.ne.graph.info, e)

    def edge_weights(self, poses: ArrayLike, residuals: ArrayLike | None = None) -> Array:
        """The IRLS weights ``rho'(s_k)`` at ``poses`` (M,); 1 on quadratic edges."""
        return self.rho_and_weight(self._squared_errors(np.asarray(poses, dtype=float), residuals)[1])[1]

    def assemble(self, poses: ArrayLike, residuals: ArrayLike | None = None, *, upper: bool = False):
        """Weighted H (csc; its upper triangle with ``upper``), g (n,) and the robust cost at ``poses``."""
        x = np.asarray(poses, dtype=float)
        e, s = self._squared_errors(x, residuals)
        rho, w = self.rho_and_weight(s)
        H, g, _ = self.ne.assemble(x, e, weights=w, upper=upper)
        return H, g, float(rho.sum()) + self.prior_cost(x)

    def assemble_upper(self, poses: ArrayLike, residuals: ArrayLike | None = None):
        """:meth:`assemble` with ``upper=True``."""
        return self.assemble(poses, residuals, upper=True)

    def cost(self, poses: ArrayLike, residuals: ArrayLike | None = None) -> float:
        """The robust cost ``sum_k rho(s_k)`` at ``poses``, priors included."""
        x = np.asarray(poses, dtype=float)
        return self.edge_cost(x, residuals) + self.prior_cost(x)

    def edge_cost(self, poses: ArrayLike, residuals: ArrayLike | None = None) -> float:
        """The robust cost of the edges alone (what a solver result reports)."""
        s = self._squared_errors(np.asarray(poses, dtype=float), residuals)[1]
        return float(self.rho_and_weight(s)[0].sum())

    def prior_cost(self, poses: ArrayLike) -> float:
        """The prior terms at ``poses`` (they stay quadratic)."""
        return prior_cost(self.ne.priors, np.asarray(poses, dtype=float)) if self.ne.priors else 0.0


def robustify(ne, kernel: str | Kernel | None, kernel_scale: float | None = None,
              robust_edges: str | ArrayLike = "loop_closures"):
    """The solvers' hook: ``ne`` itself without a kernel, else its :class:`RobustNormalEquations`.

    Parameters
    ----------
    ne : NormalEquations
    kernel : {"huber", "cauchy", "geman_mcclure", "dcs"}, Kernel or None
    kernel_scale : float, optional
        Default :data:`DEFAULT_SCALES` of the kernel.
    robust_edges : {"loop_closures", "all"} or bool mask (M,)
        See :func:`robust_edge_mask`.
    """
    if kernel is None:
        if kernel_scale is not None:
            raise ValueError("kernel_scale was given without a kernel")
        return ne
    return RobustNormalEquations(ne, make_kernel(kernel, kernel_scale), robust_edge_mask(ne.graph, robust_edges))


def irls_weights(problem, s: ArrayLike) -> Array:
    """The IRLS weights ``rho'(s_k)`` (M,) of a :class:`~posegraph_lesson.optimize.problem.Problem`'s kernel at
    the squared errors ``s`` (M,): 1 on the edges it keeps quadratic, and everywhere without a kernel."""
    s = np.asarray(s, dtype=float)
    if problem.kernel is None:
        return np.ones_like(s)
    kernel = make_kernel(problem.kernel, problem.kernel_scale)
    return RobustNormalEquations.weights_of(kernel, robust_edge_mask(problem.graph, problem.robust_edges), s)[1]


def final_weights(ne, poses: ArrayLike) -> Array | None:
    """Each edge's IRLS weight at the solution (M,), or None for plain least squares."""
    return ne.edge_weights(poses) if isinstance(ne, RobustNormalEquations) else None


def rejection_scores(weights: ArrayLike, outliers: ArrayLike, threshold: float = 0.1) -> tuple[float, float]:
    """Precision and recall of the edges a kernel turned off (weight below ``threshold``) as outlier detection.

    Parameters
    ----------
    weights : array_like, shape (M,)
        Final IRLS weights (``SolverResult.weights``).
    outliers : array_like of bool, shape (M,)
        Which edges are wrong (``synthetic.add_outliers``' mask).

    Returns
    -------
    precision : float
        Share of the turned-off edges that are wrong (1 when none is turned off and none is wrong, else 0).
    recall : float
        Share of the wrong edges turned off (1 when there are none).
    """
    w, out = np.asarray(weights, dtype=float), np.asarray(outliers, dtype=bool)
    if w.shape != out.shape:
        raise ValueError(f"weights {w.shape} and outlier mask {out.shape} differ in shape")
    off = w < threshold
    hit = int((off & out).sum())
    precision = hit / int(off.sum()) if off.any() else float(not out.any())
    recall = hit / int(out.sum()) if out.any() else 1.0
    return precision, recall
