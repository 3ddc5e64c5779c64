"""Slider demos for the notebooks: plain callbacks (testable without a browser) and ipywidgets builders.

Each ``*_demo`` function is an ordinary function of the slider values: it draws one labelled
matplotlib figure, prints a one-line summary (so the widget's output visibly changes) and returns
a small dict of numbers. Each ``*_widget`` builder wraps its demo in ``ipywidgets.interactive``
with described sliders; the demo's return value is then ``widget.result``::

    w = widgets.noise_widget()
    w.children[0].value = 0.1      # move the first slider
    w.result["final_rms"]          # the callback ran again; read its summary

Position errors are root-mean-square distances to the ground truth, in metres, with pose 0
anchored at the truth (so no alignment is needed).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
from ipywidgets import FloatSlider, IntSlider, fixed, interactive
from matplotlib.axes import Axes
from numpy.typing import NDArray

from ..core import metrics, synthetic
from ..core.graph import PoseGraph
from ..optimize import solvers
from ..optimize.linearize import NormalEquations, apply_increment, cost
from ..optimize.solvers import gauss_newton
from . import plotting

Array = NDArray[np.float64]

__all__ = [
    "gn_step_demo",
    "gn_step_widget",
    "lambda_demo",
    "lambda_widget",
    "loop_closures_demo",
    "loop_closures_widget",
    "noise_demo",
    "noise_widget",
]


def _truth_axes(ax: Axes | None, truth: Array, figsize: tuple[float, float] = (6.4, 5.0), **style: Any) -> Axes:
    """The demo's axes (a new figure when None) with the ground truth drawn, thick, under what follows."""
    ax = ax if ax is not None else plt.subplots(figsize=figsize)[1]
    plotting.plot_trajectory(truth, ax, label="truth", color=plotting.COLORS["truth"], lw=2.5, **style)
    return ax


def _angle_deg(a: Array, b: Array) -> float:
    c = float(a @ b) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-300)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# --------------------------------------------------------------------------------------------------
# Noise level


def noise_demo(noise_xy: float = 0.02, noise_theta: float = 0.01, *, n: int = 30, seed: int = 7,
               ax: Axes | None = None) -> dict[str, float]:
    """The lesson's arc (:func:`synthetic.lesson_arc`) at a chosen noise level, optimized by Gauss-Newton.

    The same seed draws the same standard normals, so the noise scales with the sliders and
    more noise means a larger error of both the odometry guess and the optimum.

    Returns
    -------
    dict
        ``initial_rms``, ``final_rms`` (metres, against the truth), ``cost`` (F at the optimum),
        ``iterations``.
    """
    graph, truth = synthetic.lesson_arc(n=n, noise_xy=noise_xy, noise_theta=noise_theta, seed=seed)
    res = gauss_newton(graph)
    out = {
        "initial_rms": metrics.position_rms(graph.poses, truth),
        "final_rms": metrics.position_rms(res.poses, truth),
        "cost": float(res.cost),
        "iterations": float(res.iterations),
    }
    ax = _truth_axes(ax, truth, (6.4, 4.4))
    plotting.plot_trajectory(graph.poses, ax, label=f"odometry guess (RMS {out['initial_rms']:.3f} m)",
                             color=plotting.COLORS["initial"])
    plotting.plot_trajectory(res.poses, ax, label=f"Gauss-Newton optimum (RMS {out['final_rms']:.3f} m)",
                             color=plotting.COLORS["optimized"], marker=".")
    ax.set_title(f"noise: {noise_xy:.3f} m, {noise_theta:.3f} rad  ->  F* = {out['cost']:.2f}")
    ax.legend(loc="upper left")
    print(f"noise_xy={noise_xy:.3f} m noise_theta={noise_theta:.3f} rad: odometry RMS {out['initial_rms']:.3f} m, "
          f"optimum RMS {out['final_rms']:.3f} m")
    return out


def noise_widget():
    """``interactive(noise_demo)`` with sliders "noise xy [m]" and "noise theta [rad]"."""
    style = {"description_width": "initial"}
    return interactive(
        noise_demo,
        noise_xy=FloatSlider(value=0.02, min=0.0, max=0.2, step=0.01, description="noise xy [m]",
                             readout_format=".2f", continuous_update=False, style=style),
        noise_theta=FloatSlider(value=0.01, min=0.0, max=0.1, step=0.005, description="noise theta [rad]",
                                readout_format=".3f", continuous_update=False, style=style),
        n=fixed(30), seed=fixed(7), ax=fixed(None),
    )


# --------------------------------------------------------------------------------------------------
# Number of loop closures


def loop_closures_demo(n_loops: int = 1, *, ax: Axes | None = None) -> dict[str, float]:
    """Gauss-Newton on :func:`~posegraph_lesson.core.synthetic.loop_world` with ``n_loops`` closures: less drift.

    Returns
    -------
    dict
        ``n_loops``, ``initial_rms`` (odometry drift), ``final_rms`` (after optimization, metres),
        ``max_error`` (largest position error of the optimum), ``cost``.
    """
    graph, truth = synthetic.loop_world(int(n_loops))
    res = gauss_newton(graph)
    err = np.linalg.norm(res.poses[:, :2] - truth[:, :2], axis=1)
    out = {
        "n_loops": float(n_loops),
        "initial_rms": metrics.position_rms(graph.poses, truth),
        "final_rms": metrics.position_rms(res.poses, truth),
        "max_error": float(err.max()),
        "cost": float(res.cost),
    }
    ax = _truth_axes(ax, truth)
    closures = f"{int(n_loops)} loop closure{'' if int(n_loops) == 1 else 's'}"
    plotting.plot_trajectory(res.poses, ax, label=f"optimized (RMS {out['final_rms']:.2f} m)",
                             color=plotting.COLORS["optimized"])
    # The odometry dashed and on top (with no closure the optimum is the odometry, and both stay visible), with
    # its closures drawn where they pull: from a pose of lap 2 back to the pose of lap 1 it measures.
    plotting.plot_graph(graph, graph.poses, ax, label=f"odometry (RMS {out['initial_rms']:.2f} m)",
                        color=plotting.COLORS["initial"], loop_width=1.5, ls="--", zorder=3)
    ax.set_title(f"{closures}: RMS position error {out['final_rms']:.3f} m")
    print(f"{closures}: RMS error {out['initial_rms']:.3f} m (odometry) -> {out['final_rms']:.3f} m (optimized)")
    return out


def _counter_widget(demo, name: str, description: str, value: int, most: int):
    """``interactive(demo)`` with one integer slider for the argument ``name``, from 0 to ``most``."""
    slider = IntSlider(value=value, min=0, max=most, step=1, description=description, continuous_update=False)
    return interactive(demo, **{name: slider}, ax=fixed(None))


def loop_closures_widget():
    """``interactive(loop_closures_demo)`` with an integer slider "loop closures"."""
    return _counter_widget(loop_closures_demo, "n_loops", "loop closures", 1, 40)


# --------------------------------------------------------------------------------------------------
# LM damping lambda


@lru_cache(maxsize=1)
def _lambda_problem() -> tuple[PoseGraph, Array, Any, Array, Array]:
    """The lesson's arc at its odometry guess: graph, poses, H, g and the Gauss-Newton step."""
    graph, _ = synthetic.lesson_arc()
    H, g, _ = NormalEquations(graph, fixed=(0,)).assemble(graph.poses)
    return graph, graph.poses.copy(), H, g, solvers.damped_step(H, g, 0.0)


def lambda_demo(log10_lambda: float = 0.0, *, damping: str = "identity", ax: Axes | None = None) -> dict[str, float]:
    """The LM step ``(H + lambda I) dx = -g`` on the lesson's arc, against the GN step and the gradient.

    Small lambda gives the Gauss-Newton step; large lambda gives ``dx ~ -g / lambda``, a short step
    along the negative gradient (Problem 5).

    Parameters
    ----------
    log10_lambda : float
        ``log10`` of the damping (the slider is logarithmic).

    Returns
    -------
    dict
        ``lam``, ``step_norm`` ``|dx|``, ``angle_to_gradient`` (degrees between dx and -g),
        ``angle_to_gn`` (degrees between dx and the GN step), ``cost_after`` (F at x + dx).
    """
    graph, x, H, g, dx_gn = _lambda_problem()
    lam = float(10.0**log10_lambda)
    dx = solvers.damped_step(H, g, lam, damping)
    x_new = apply_increment(x, dx, (0,))
    out = {
        "lam": lam,
        "step_norm": float(np.linalg.norm(dx)),
        "angle_to_gradient": _angle_deg(dx, -g),
        "angle_to_gn": _angle_deg(dx, dx_gn),
        "cost_after": cost(graph, x_new),
    }
    if ax is None:
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.4))
    else:
        ax2 = None
    plotting.plot_trajectory(x, ax, label=f"odometry guess, F = {cost(graph, x):.1f}", color=plotting.COLORS["initial"])
    plotting.plot_trajectory(apply_increment(x, dx_gn, (0,)), ax, label="after the Gauss-Newton step",
                             color=plotting.COLORS["gn"], marker=".")
    plotting.plot_trajectory(x_new, ax, label=f"after the LM step, F = {out['cost_after']:.1f}",
                             color=plotting.COLORS["lm"])
    ax.set_title(f"lambda = {lam:.3g}: |dx| = {out['step_norm']:.3g}")
    ax.legend(loc="center left", fontsize=8)                 # inside the arc, clear of the poses
    if ax2 is not None:
        grid = np.logspace(-4, 8, 49)
        steps = [solvers.damped_step(H, g, lam_k, damping) for lam_k in grid]
        ax2.semilogx(grid, [_angle_deg(s, -g) for s in steps], label="angle(dx, -g)")
        ax2.semilogx(grid, [_angle_deg(s, dx_gn) for s in steps], label="angle(dx, GN step)")
        ax2.axvline(lam, color="black", lw=0.8, ls=":", label=f"lambda = {lam:.3g}")
        ax2.set_xlabel("lambda")
        ax2.set_ylabel("angle [degrees]")
        ax2.set_title("LM step: from Gauss-Newton (small lambda) to the gradient (large lambda)")
        ax2.legend(fontsize=8)
        ax2.figure.tight_layout()
    print(f"lambda={lam:.3g}: |dx|={out['step_norm']:.4g}, angle to -g {out['angle_to_gradient']:.2f} deg, "
          f"angle to GN step {out['angle_to_gn']:.2f} deg, F after step {out['cost_after']:.2f}")
    return out


def lambda_widget():
    """``interactive(lambda_demo)`` with a slider "log10 lambda" from -4 to 8."""
    return interactive(
        lambda_demo,
        log10_lambda=FloatSlider(value=0.0, min=-4.0, max=8.0, step=0.25, description="log10 lambda",
                                 continuous_update=False),
        damping=fixed("identity"), ax=fixed(None),
    )


# --------------------------------------------------------------------------------------------------
# Stepping through Gauss-Newton iterations


@lru_cache(maxsize=1)
def _gn_problem() -> tuple[PoseGraph, Array]:
    """A 300-pose Manhattan world with noisy headings: GN needs several visible iterations."""
    return synthetic.manhattan_world(300, seed=1, noise_theta=0.05)


def gn_step_demo(iteration: int = 0, *, ax: Axes | None = None) -> dict[str, float]:
    """The poses after ``iteration`` Gauss-Newton iterations on a 300-pose Manhattan world.

    Returns
    -------
    dict
        ``iteration``, ``cost`` (F after that many iterations), ``rms`` (position error to the
        truth, metres), ``heading_rms`` (heading error to the truth, radians, wrapped), ``step_norm``
        (``|dx|`` of the last step taken, 0 for iteration 0).
    """
    graph, truth = _gn_problem()
    k = int(iteration)
    if k < 0:
        raise ValueError(f"iteration must be >= 0, got {iteration}")
    res = gauss_newton(graph, max_iterations=k, step_tol=0.0, cost_tol=0.0, rate_tol=0.0)
    out = {
        "iteration": float(k),
        "cost": float(res.cost),
        "rms": metrics.position_rms(res.poses, truth),
        "heading_rms": metrics.heading_rms(res.poses, truth),
        "step_norm": float(res.history[-1].step_norm) if res.history else 0.0,
    }
    ax = _truth_axes(ax, truth, alpha=0.5)
    plotting.plot_graph(graph, res.poses, ax, label=f"after {k} GN iterations", color=plotting.COLORS["optimized"])
    ax.set_title(f"Gauss-Newton iteration {k}: F = {out['cost']:.4g}, RMS error {out['rms']:.3f} m")
    print(f"iteration {k}: F = {out['cost']:.6g}, RMS position error {out['rms']:.4f} m, "
          f"RMS heading error {out['heading_rms']:.4f} rad")
    return out


def gn_step_widget():
    """``interactive(gn_step_demo)`` with an integer slider "GN iteration" from 0 to 10."""
    return _counter_widget(gn_step_demo, "iteration", "GN iteration", 0, 10)
