"""One plotting style for the course: trajectories, sparsity, convergence, covariance ellipses.

Every function draws into a given Axes (or makes a new figure) and returns what it drew on, so a
notebook cell stays short. Figures have a white face colour so they stay readable in dark themes.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
import scipy.sparse as sp
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from numpy.typing import ArrayLike
from PIL import Image

from ..core.graph import PoseGraph

#: Colours used across the course (colour-blind safe, Okabe-Ito).
COLORS = {
    "initial": "#E69F00",
    "optimized": "#0072B2",
    "truth": "#009E73",
    "loop": "#D55E00",
    "odometry": "#999999",
    "gn": "#CC79A7",
    "lm": "#0072B2",
}


def use_lesson_style() -> None:
    """Matplotlib settings for the course: white figures, grid, readable fonts."""
    plt.rcParams.update(
        {
            "figure.facecolor": "white",
            "axes.facecolor": "white",
            "savefig.facecolor": "white",
            "figure.figsize": (6.4, 4.4),
            "figure.dpi": 80,
            "axes.grid": True,
            "grid.alpha": 0.3,
            "axes.spines.top": False,
            "axes.spines.right": False,
            "legend.frameon": False,
            "font.size": 10,
        }
    )
    _record_figure_descriptions()


def describe_figure(fig: Figure) -> str:
    """What a figure says about itself, as one line of text: its title, and for each panel its title, axis
    labels and legend entries (the text alternative of the figure on a web page).

    Example: ``"Convergence. Panel 1: F per iteration; x: iteration; y: F; legend: GN, LM."``
    """
    parts = [fig.get_suptitle()] if fig.get_suptitle() else []
    panels = [ax for ax in fig.axes if ax.get_visible() and ax.axison]
    for number, ax in enumerate(panels, start=1):
        title = " ".join(t for t in (ax.get_title("left"), ax.get_title(), ax.get_title("right")) if t)
        words = [title] if title else []
        words += [f"{axis}: {label}" for axis, label in (("x", ax.get_xlabel()), ("y", ax.get_ylabel())) if label]
        legend = ax.get_legend()
        entries = [t.get_text() for t in legend.get_texts()] if legend else []
        words += [f"legend: {', '.join(entries)}"] if entries else []
        if words:
            parts.append(("" if len(panels) == 1 else f"Panel {number}: ") + "; ".join(words))
    return ". ".join(parts) + "." if parts else "A figure without title or labels."


#: Widest figure shown, in pixels: a notebook column or a book page is no wider, so a wider figure is drawn
#: at a lower resolution (crisp) rather than stored large and scaled down by the browser.
MAX_FIGURE_WIDTH_PX = 960
#: Colours kept in a shown figure. A plot uses a handful of colours plus their anti-aliased blends, so a
#: palette of 64 keeps it visually unchanged at about a quarter of the bytes of full colour.
FIGURE_PALETTE_SIZE = 64


def compact_png(data: bytes) -> bytes:
    """The same image as a palette PNG of at most :data:`FIGURE_PALETTE_SIZE` colours.

    Median-cut palette, no dithering (dither noise would cost bytes and blur thin lines). Returns the input
    unchanged if the palette image is not smaller.
    """
    with Image.open(io.BytesIO(data)) as image:
        palette = image.convert("RGB").quantize(FIGURE_PALETTE_SIZE, method=Image.Quantize.MEDIANCUT,
                                                dither=Image.Dither.NONE)
    out = io.BytesIO()
    palette.save(out, "PNG", optimize=True)
    return out.getvalue() if out.tell() < len(data) else data


def _draw_compact(draw, fig: Figure):
    """Call IPython's PNG formatter ``draw`` at a resolution that keeps ``fig`` within
    :data:`MAX_FIGURE_WIDTH_PX`, and store the palette PNG (base64 text if the formatter gave text)."""
    dpi = fig.dpi
    fig.set_dpi(min(dpi, MAX_FIGURE_WIDTH_PX / fig.get_figwidth()))
    try:
        data = draw(fig)
    finally:
        fig.set_dpi(dpi)
    if data is None:
        return None
    data, metadata = data if isinstance(data, tuple) else (data, {})
    if isinstance(data, str):
        data = base64.b64encode(compact_png(base64.b64decode(data))).decode("ascii")
    else:
        data = compact_png(data)
    return data, metadata or {}


def _record_figure_descriptions() -> None:
    """In IPython, store ``describe_figure`` with each displayed figure, as the ``alt`` of its image output's
    metadata (``"image/png": {"alt": ...}``), where a static page of the notebook finds a text alternative.
    The figure is stored compactly (:func:`_draw_compact`)."""
    try:
        from IPython import get_ipython
    except ImportError:  # plain Python: nothing is displayed
        return
    shell = get_ipython()
    if shell is None or not hasattr(shell, "display_formatter"):
        return
    plt.close(plt.figure())  # the inline backend registers its figure formatter on first use: let it do so first
    formatter = shell.display_formatter.formatters["image/png"]
    try:
        draw = formatter.lookup_by_type(Figure)
    except KeyError:  # no PNG output of figures in this front end
        return
    if getattr(draw, "describes_figures", False):
        return

    def draw_described(fig: Figure):
        drawn = _draw_compact(draw, fig)
        if drawn is None:
            return None
        data, metadata = drawn
        return data, {**metadata, "alt": describe_figure(fig)}

    draw_described.describes_figures = True
    formatter.for_type(Figure, draw_described)


def _axes(ax: Axes | None, figsize: tuple[float, float] | None = None) -> Axes:
    if ax is not None:
        return ax
    _, ax = plt.subplots(figsize=figsize)
    return ax


def _map_axes(ax: Axes, title: str | None = None, *, legend: bool = False, adjustable: str = "datalim") -> Axes:
    """A map's axes: equal scales, x and y labelled in metres, the title and the legend if asked for."""
    ax.set_aspect("equal", adjustable=adjustable)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title)
    if legend:
        ax.legend(loc="best")
    return ax


def plot_trajectory(
    poses: ArrayLike,
    ax: Axes | None = None,
    *,
    label: str | None = None,
    color: str | None = None,
    headings: bool = False,
    every: int = 1,
    heading_length: float | None = None,
    **kwargs,
) -> Axes:
    """Draw a trajectory (N, 3) as a line; ``headings``: arrows ``heading_length`` m long (default 0.3 median step)."""
    x = np.asarray(poses, dtype=float)
    ax = _axes(ax)
    kwargs.setdefault("lw", 1.2)
    if "ls" not in kwargs and "linestyle" not in kwargs:
        kwargs["ls"] = "-"
    ax.plot(x[:, 0], x[:, 1], label=label, color=color, **kwargs)
    if headings:
        s = slice(None, None, max(1, every))
        scale = heading_length or (
            0.3 * float(np.median(np.linalg.norm(np.diff(x[:, :2], axis=0), axis=1))) if len(x) > 1 else 1.0)
        ax.quiver(
            x[s, 0], x[s, 1], scale * np.cos(x[s, 2]), scale * np.sin(x[s, 2]), color=color,
            angles="xy", scale_units="xy", scale=1.0, width=0.004,
        )
    return _map_axes(ax)


def plot_graph(
    graph: PoseGraph,
    poses: ArrayLike | None = None,
    ax: Axes | None = None,
    *,
    label: str = "poses",
    color: str | None = None,
    show_loops: bool = True,
    loop_width: float = 0.5,
    title: str | None = None,
    **kwargs,
) -> Axes:
    """Draw the pose chain and, in another colour, the loop-closure edges (``loop_width`` points wide; thin and
    half transparent by default, so that a map with hundreds of closures stays readable); ``kwargs`` style the chain
    (:func:`plot_trajectory`)."""
    x = graph.poses if poses is None else np.asarray(poses, dtype=float)
    ax = plot_trajectory(x, ax, label=label, color=color or COLORS["optimized"], **kwargs)
    if show_loops:
        loops = graph.is_loop_closure
        if loops.any():
            segs = np.stack([x[graph.i[loops], :2], x[graph.j[loops], :2]], axis=1)
            ax.add_collection(LineCollection(segs, colors=COLORS["loop"], linewidths=loop_width,
                                             alpha=0.5 if loop_width <= 0.5 else 1.0,
                                             label=f"loop closures ({int(loops.sum())})"))
    if title:
        ax.set_title(title)
    ax.legend(loc="best")
    return ax


def plot_before_after(graph: PoseGraph, initial: ArrayLike | None, result, *, title: str | None = None) -> Figure:
    """Two panels: the initial guess and the optimized trajectory (a :class:`SolverResult`)."""
    x0 = graph.poses if initial is None else np.asarray(initial, dtype=float)
    fig, axs = plt.subplots(1, 2, figsize=(10, 4.4))
    plot_graph(graph, x0, axs[0], label="initial guess", color=COLORS["initial"], show_loops=False,
               title=f"initial, F = {result.initial_cost:.4g}")
    plot_graph(graph, result.poses, axs[1], label="optimized", color=COLORS["optimized"], show_loops=False,
               title=f"optimized, F = {result.cost:.4g}")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_sparsity(H: sp.spmatrix | ArrayLike, ax: Axes | None = None, *, title: str | None = None,
                  markersize: float = 1.0) -> Axes:
    """Spy plot of a (sparse) matrix, with its size and number of nonzeros in the title."""
    ax = _axes(ax, (4.4, 4.4))
    M = sp.csr_matrix(H)
    ax.spy(M, markersize=markersize, color="black")
    n = M.shape[0]
    ax.set_title(title or f"{n} x {n}, {M.nnz} nonzeros ({100.0 * M.nnz / max(n * n, 1):.2f}%)", fontsize=9)
    ax.set_xlabel("column (state index)")
    ax.set_ylabel("row (state index)")
    ax.xaxis.set_label_position("top")
    ax.grid(False)
    return ax


def plot_convergence(results: Sequence, labels: Sequence[str] | None = None, ax: Axes | None = None,
                     *, log: bool = True, title: str | None = None) -> Axes:
    """Cost F per iteration (accepted iterates) for one or more :class:`SolverResult`."""
    ax = _axes(ax)
    for k, r in enumerate(results):
        costs = r.costs()
        lab = labels[k] if labels else r.method
        ax.plot(np.arange(len(costs)), costs, "o-", ms=3, label=lab)
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost F")
    if title:
        ax.set_title(title)
    ax.legend()
    return ax


def plot_curves(x: ArrayLike, curves: Mapping[str, ArrayLike], ax: Axes | None = None, *, xlabel: str,
                ylabel: str, title: str | None = None, logx: bool = False, logy: bool = False,
                styles: Mapping[str, str] | None = None) -> Axes:
    """Several curves ``y(x)`` on shared axes, one legend entry each.

    Parameters
    ----------
    x : array_like, shape (K,)
    curves : mapping label -> array_like, shape (K,)
        NaN entries are left out of the line (e.g. sizes a method was not run at).
    xlabel, ylabel : str
        Axis labels (required: every course figure is labelled).
    logx, logy : bool
        Logarithmic axes.
    styles : mapping label -> matplotlib format string, optional
        E.g. ``{"dense": "s-"}``; default ``"o-"`` with small markers.
    """
    ax = _axes(ax)
    xs = np.asarray(x, dtype=float)
    for label, y in curves.items():
        fmt = (styles or {}).get(label, "o-")
        ax.plot(xs, np.asarray(y, dtype=float), fmt, ms=3, lw=1.2, label=label)
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(loc="best")
    return ax


def plot_scaling(sizes: ArrayLike, curves: Mapping[str, ArrayLike], ax: Axes | None = None, *,
                 xlabel: str = "number of poses N", ylabel: str, title: str | None = None, reference_shift: float = 1.0,
                 reference_slopes: Sequence[float] = (1.0, 2.0), anchor: str | None = None) -> Axes:
    """Log-log plot of quantities against problem size, with grey reference slopes ``x^p``.

    Each reference line ``c x^p`` (its own dash pattern) passes through the first
    finite point of one curve (``anchor``, default the first) times ``reference_shift``.

    Parameters
    ----------
    sizes : array_like, shape (K,)
        Problem sizes (positive).
    curves : mapping label -> array_like, shape (K,)
        Positive values; NaN where not measured.
    reference_slopes : sequence of float
        Exponents ``p`` of the dashed guide lines (empty for none).
    anchor : str, optional
        Label of the curve the guide lines pass through.
    reference_shift : float
        Factor on the guide lines: 0.1 draws them a decade below a curve that would otherwise hide them.
    """
    ax = plot_curves(sizes, curves, ax, xlabel=xlabel, ylabel=ylabel, title=title, logx=True, logy=True)
    n = np.asarray(sizes, dtype=float)
    if reference_slopes and curves:
        if anchor is not None and anchor not in curves:
            raise ValueError(f"anchor {anchor!r} is not one of the curves {list(curves)}")
        base = np.asarray(curves[anchor] if anchor is not None else next(iter(curves.values())), dtype=float)
        ok = np.flatnonzero(np.isfinite(base) & (base > 0))
        if ok.size:
            n0, y0 = n[ok[0]], reference_shift * base[ok[0]]
            # one dash pattern per guide line, so the legend tells them apart
            dashes = [(6, 3), (1.5, 2), (8, 2, 1.5, 2), (3, 3)]
            for k, p in enumerate(reference_slopes):
                ax.plot(n, y0 * (n / n0) ** p, color="0.45", lw=1.0, dashes=dashes[k % len(dashes)],
                        label=f"slope {p:g} (reference)")
            ax.legend(loc="best")
    return ax


def plot_pose_frames(poses: ArrayLike, ax: Axes | None = None, *, labels: Sequence[str] | None = None,
                     length: float = 0.5, title: str | None = None,
                     label_offset: tuple[float, float] = (-14, -12)) -> Axes:
    """Draw poses (K, 3) as small coordinate frames: the body x axis (heading) and the body y axis.

    Parameters
    ----------
    poses : array_like, shape (K, 3) or (3,)
        ``[x, y, theta]`` in the world frame.
    labels : sequence of str, optional
        A text label next to each pose's origin (e.g. ``"x_i"``), ``label_offset`` points from it.
    length : float
        Length of the drawn axes, in metres.
    """
    x = np.asarray(poses, dtype=float).reshape(-1, 3)
    ax = _axes(ax)
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    ax.quiver(x[:, 0], x[:, 1], length * c, length * s, color=COLORS["loop"], angles="xy", scale_units="xy",
              scale=1.0, width=0.006, label="body x axis (heading)")
    ax.quiver(x[:, 0], x[:, 1], -length * s, length * c, color=COLORS["truth"], angles="xy", scale_units="xy",
              scale=1.0, width=0.006, label="body y axis")
    ax.plot(x[:, 0], x[:, 1], "ko", ms=3)
    for k, lab in enumerate(labels or []):
        ax.annotate(lab, (x[k, 0], x[k, 1]), textcoords="offset points", xytext=label_offset)
    pad = 1.5 * length
    ax.set_xlim(x[:, 0].min() - pad, x[:, 0].max() + pad)
    ax.set_ylim(x[:, 1].min() - pad, x[:, 1].max() + pad)
    return _map_axes(ax, title, legend=True, adjustable="box")


def covariance_ellipse(mean_xy: ArrayLike, cov_xy: ArrayLike, confidence: float = 0.95,
                       n_points: int = 64) -> np.ndarray:
    """Points (n_points, 2) of the confidence ellipse of a 2D Gaussian.

    The ellipse is ``{p : (p - m)^T C^-1 (p - m) = r^2}`` with ``r^2`` the chi-square quantile with
    2 degrees of freedom, ``r^2 = -2 ln(1 - confidence)``.
    """
    m = np.asarray(mean_xy, dtype=float).reshape(2)
    C = np.asarray(cov_xy, dtype=float).reshape(2, 2)
    r2 = -2.0 * np.log(1.0 - confidence)
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    w = np.clip(w, 0.0, None)
    t = np.linspace(0.0, 2.0 * np.pi, n_points)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    return m + (circle * np.sqrt(r2 * w)) @ V.T


def plot_covariance_ellipses(poses: ArrayLike, covariances: ArrayLike, ax: Axes | None = None, *,
                             confidence: float = 0.95, every: int = 1, color: str | None = None,
                             label: str | None = None) -> Axes:
    """Draw the position confidence ellipse of every ``every``-th pose.

    Parameters
    ----------
    poses : array_like, shape (N, 3)
    covariances : array_like, shape (N, 3, 3)
        Pose covariances in the lesson's global ``[x, y, theta]``; the top-left 2x2 block is drawn.
    """
    x = np.asarray(poses, dtype=float)
    C = np.asarray(covariances, dtype=float)
    ax = _axes(ax)
    color = color or COLORS["loop"]
    for n, k in enumerate(range(0, len(x), max(1, every))):
        pts = covariance_ellipse(x[k, :2], C[k, :2, :2], confidence)
        ax.plot(pts[:, 0], pts[:, 1], "-", color=color, lw=0.8, label=label if n == 0 else None)
    return _map_axes(ax)


def plot_edge_chi2(graph: PoseGraph, poses: ArrayLike | None, chi2: ArrayLike, ax: Axes | None = None, *,
                   threshold: float = 7.81, title: str | None = None, cmap: str = "viridis",
                   vmin: float | None = None, vmax: float | None = None) -> Axes:
    """Every edge as a segment coloured by its chi2 (log scale), those above ``threshold`` drawn thick in orange.

    Parameters
    ----------
    graph : PoseGraph
    poses : array_like, shape (N, 3), or None
        Where to draw the poses (default ``graph.poses``).
    chi2 : array_like, shape (M,)
        Per-edge ``e^T Omega e`` (:func:`posegraph_lesson.analysis.diagnostics.edge_chi2`).
    threshold : float
        Flag level, by default ``chi2_3(0.95) = 7.81``.
    vmin, vmax : float, optional
        The colour range (default: this graph's own); give both to compare several panels.
    """
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LogNorm

    x = graph.poses if poses is None else np.asarray(poses, dtype=float)
    c = np.asarray(chi2, dtype=float)
    if c.shape != (graph.n_edges,):
        raise ValueError(f"chi2 must have shape ({graph.n_edges},), got {c.shape}")
    ax = _axes(ax)
    segs = np.stack([x[graph.i, :2], x[graph.j, :2]], axis=1)
    flagged = c > threshold
    lo = max(float(np.min(c[c > 0])) if np.any(c > 0) else 1e-6, 1e-6) if vmin is None else float(vmin)
    norm = LogNorm(vmin=lo, vmax=max(float(c.max()), threshold, 10 * lo) if vmax is None else float(vmax))
    lines = LineCollection(segs[~flagged], array=np.maximum(c[~flagged], lo), cmap=cmap, norm=norm, linewidths=0.8)
    ax.add_collection(lines)
    ax.add_collection(LineCollection(segs[flagged], colors="#D55E00", linewidths=2.0,
                                     label=f"chi2 > {threshold:.3g} ({int(flagged.sum())} edges)"))
    ax.figure.colorbar(lines, ax=ax, label="edge chi2 = e' Omega e")
    ax.autoscale()
    return _map_axes(ax, title, legend=True)
