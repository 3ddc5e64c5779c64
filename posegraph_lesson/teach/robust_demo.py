"""The outliers slider demo of notebook 13: wrong loop closures, a kernel and its scale.

:func:`outliers_demo` is a plain function of the slider values (testable without a browser): it adds
wrong loop closures to a seeded Manhattan world, solves from the odometry guess with the chosen kernel,
draws the result with the edges it turned off, prints one line and returns a dict of numbers.
:func:`outliers_widget` wraps it in ``ipywidgets.interactive``; its return value is ``widget.result``.
"""

from __future__ import annotations

from functools import lru_cache

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from numpy.typing import NDArray

from ..core import metrics, synthetic
from ..core.graph import PoseGraph
from ..optimize import robust
from ..optimize.solvers import levenberg_marquardt
from . import plotting

Array = NDArray[np.float64]

#: The kernel choices of the widget ("none" is least squares).
CHOICES = ("none", *robust.KERNELS)


@lru_cache(maxsize=2)
def outlier_world(n_poses: int = 400, seed: int = 1) -> tuple[PoseGraph, Array]:
    """The demo's world (a seeded :func:`synthetic.manhattan_world`) and its outlier-free optimum (N, 3)."""
    graph, _ = synthetic.manhattan_world(n_poses, seed=seed)
    return graph, levenberg_marquardt(graph, init="odometry").poses


def outliers_demo(n_outliers: int = 10, kernel: str = "dcs", log10_scale: float = 0.9, *,
                  kind: str = "random", seed: int = 0, ax: Axes | None = None) -> dict[str, float]:
    """Solve the demo world with ``n_outliers`` wrong closures and ``kernel`` at scale ``10**log10_scale``.

    Parameters
    ----------
    n_outliers : int
        Wrong loop closures (:func:`synthetic.add_outliers`).
    kernel : {"none", "huber", "cauchy", "geman_mcclure", "dcs"}
        ``"none"``: least squares.
    log10_scale : float
        ``kernel_scale = 10**log10_scale`` (ignored for least squares). The default, ``10**0.9 ~ 7.9``,
        is about ``chi2_3(0.95)``: this world's information is the true noise's.
    kind : {"random", "local", "repeated", "consistent"}
    seed : int
        Seed of the outliers.

    Returns
    -------
    dict
        ``rms`` (position RMS [m] against the outlier-free optimum), ``precision``, ``recall`` (of the
        closures with weight < 0.1; NaN for least squares), ``iterations``, ``cost`` (the robust cost).
    """
    if kernel not in CHOICES:
        raise ValueError(f"unknown kernel {kernel!r}; use one of {', '.join(map(repr, CHOICES))}")
    graph, optimum = outlier_world()
    bad, out = synthetic.add_outliers(graph, int(n_outliers), kind=kind, seed=seed)
    kern = None if kernel == "none" else kernel
    res = levenberg_marquardt(bad, init="odometry", kernel=kern,
                              kernel_scale=None if kern is None else 10.0 ** float(log10_scale))
    rms = metrics.position_rms(res.poses, optimum)
    precision, recall = (np.nan, np.nan) if res.weights is None else robust.rejection_scores(res.weights, out)
    shown = "below 1 mm" if rms < 1e-3 else f"{rms:.3f} m"  # below a millimetre the digits are round-off
    ax = ax if ax is not None else plt.subplots(figsize=(6.4, 5.0))[1]
    plotting.plot_trajectory(optimum, ax, label="outlier-free optimum", color=plotting.COLORS["truth"], lw=2.5)
    plotting.plot_trajectory(res.poses, ax, label=f"{kernel} (RMS {shown})", color=plotting.COLORS["optimized"])
    w = np.ones(bad.n_edges) if res.weights is None else res.weights
    for sel, colour, label in ((out & (w >= 0.1), plotting.COLORS["loop"], "wrong closures kept"),
                               (out & (w < 0.1), "0.6", "wrong closures turned off (w < 0.1)")):
        if sel.any():
            segs = np.stack([res.poses[bad.i[sel], :2], res.poses[bad.j[sel], :2]], axis=1)
            ax.plot(*np.transpose(segs, (2, 1, 0)), color=colour, lw=0.8)
            ax.plot([], [], color=colour, lw=0.8, label=f"{label} ({int(sel.sum())})")
    # Below the axes: a map fills its panel, and a legend inside would cover part of it.
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, fontsize=8)
    ax.set_title(f"{int(n_outliers)} {kind} wrong closures, {kernel}: RMS {shown} from the optimum")
    print(f"{int(n_outliers)} {kind} outliers, {kernel}"
          + ("" if kern is None else f" (scale {10.0 ** float(log10_scale):.3g})")
          + f": RMS {shown}, precision {precision:.2f}, recall {recall:.2f}")
    return {"rms": rms, "precision": float(precision), "recall": float(recall),
            "iterations": float(res.iterations), "cost": float(res.cost)}


def outliers_widget():
    """``interactive(outliers_demo)``: sliders "outliers" and "log10 scale", a "kernel" dropdown."""
    from ipywidgets import Dropdown, FloatSlider, IntSlider, fixed, interactive

    return interactive(
        outliers_demo,
        n_outliers=IntSlider(value=10, min=0, max=100, step=1, description="outliers", continuous_update=False),
        kernel=Dropdown(options=list(CHOICES), value="dcs", description="kernel"),
        log10_scale=FloatSlider(value=0.9, min=-1.0, max=3.0, step=0.1, description="log10 scale",
                                continuous_update=False),
        kind=fixed("random"), seed=fixed(0), ax=fixed(None),
    )
