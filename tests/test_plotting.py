"""Smoke tests: every plotting function draws on the Agg backend and labels its axes."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from posegraph_lesson import plotting, solvers, synthetic  # noqa: E402
from posegraph_lesson.optimize.linearize import normal_equations  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    plotting.use_lesson_style()
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def arc():
    graph, truth = synthetic.lesson_arc(n=12)
    return graph, truth


def labelled(ax) -> bool:
    return bool(ax.get_xlabel()) and bool(ax.get_ylabel())


def test_style_white_background():
    assert plt.rcParams["figure.facecolor"] == "white"
    assert plt.rcParams["axes.facecolor"] == "white"


def test_plot_trajectory(arc):
    graph, truth = arc
    ax = plotting.plot_trajectory(truth, label="truth", headings=True, every=2)
    assert labelled(ax)
    assert len(ax.lines) == 1


def test_plot_trajectory_heading_length(arc):
    _, truth = arc
    steps = np.linalg.norm(np.diff(truth[:, :2], axis=0), axis=1)
    for length, expected in [(None, 0.3 * np.median(steps)), (0.8, 0.8)]:
        ax = plotting.plot_trajectory(truth, headings=True, every=3, heading_length=length)
        arrows = ax.collections[-1]
        np.testing.assert_allclose(np.hypot(arrows.U, arrows.V), expected)
        np.testing.assert_allclose(np.arctan2(arrows.V, arrows.U), truth[::3, 2], atol=1e-12)
        plt.close(ax.figure)


def test_plot_graph(arc):
    graph, _ = arc
    ax = plotting.plot_graph(graph, title="arc")
    assert labelled(ax)
    assert ax.get_title() == "arc"
    assert ax.get_legend() is not None


def test_plot_before_after(arc):
    graph, _ = arc
    result = solvers.gauss_newton(graph)
    fig = plotting.plot_before_after(graph, None, result, title="before / after")
    assert len(fig.axes) == 2
    assert all(labelled(ax) for ax in fig.axes)
    assert all(ax.get_title() for ax in fig.axes)


def test_plot_sparsity(arc):
    graph, _ = arc
    H, _, _ = normal_equations(graph)
    ax = plotting.plot_sparsity(H)
    assert labelled(ax)
    assert f"{H.nnz} nonzeros" in ax.get_title()


def test_plot_convergence(arc):
    graph, _ = arc
    result = solvers.gauss_newton(graph)
    ax = plotting.plot_convergence([result], ["GN"], title="convergence")
    assert labelled(ax)
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["GN"]


def test_covariance_ellipse_radius():
    pts = plotting.covariance_ellipse([1.0, 2.0], np.diag([4.0, 1.0]), confidence=0.95, n_points=32)
    assert pts.shape == (32, 2)
    r2 = -2.0 * np.log(0.05)
    d = pts - [1.0, 2.0]
    np.testing.assert_allclose(d[:, 0] ** 2 / 4.0 + d[:, 1] ** 2, r2)


def test_plot_covariance_ellipses(arc):
    _, truth = arc
    cov = np.broadcast_to(np.diag([0.01, 0.02, 0.001]), (len(truth), 3, 3))
    ax = plotting.plot_covariance_ellipses(truth, cov, every=3, label="95%")
    assert labelled(ax)
    assert len(ax.lines) == len(range(0, len(truth), 3))


def test_plot_curves():
    x = np.arange(1, 6)
    ax = plotting.plot_curves(x, {"a": x**2, "b": np.where(x > 3, np.nan, x)}, xlabel="x", ylabel="y",
                              title="t", logy=True, styles={"b": "s--"})
    assert labelled(ax)
    assert ax.get_yscale() == "log"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["a", "b"]


def test_plot_scaling_reference_lines():
    n = np.array([100, 200, 400, 800])
    ax = plotting.plot_scaling(n, {"nnz": 36.0 * n, "dense": np.array([1.0, 8.0, np.nan, np.nan])},
                               ylabel="count", reference_slopes=(1, 2))
    assert labelled(ax)
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"
    assert len(ax.lines) == 4  # two curves, two guides
    # The slope-1 guide passes through the first point of the first curve.
    np.testing.assert_allclose(ax.lines[2].get_ydata(), 36.0 * n)


def test_plot_scaling_reference_lines_distinct_and_shifted():
    n = np.array([10.0, 100.0, 1000.0])
    ax = plotting.plot_scaling(n, {"a": n**2}, ylabel="y", reference_slopes=(1, 2, 3), reference_shift=0.1)
    guides = ax.lines[1:]
    assert len({tuple(line._dash_pattern[1]) for line in guides}) == 3   # the legend can tell the slopes apart
    np.testing.assert_allclose(guides[1].get_ydata(), 0.1 * n**2)  # a decade below the curve it follows


def test_plot_scaling_anchor():
    n = np.array([10.0, 100.0])
    ax = plotting.plot_scaling(n, {"a": n, "b": 2 * n**2}, ylabel="y", reference_slopes=(2,), anchor="b")
    np.testing.assert_allclose(ax.lines[-1].get_ydata(), 2 * n**2)
    with pytest.raises(ValueError, match="anchor"):
        plotting.plot_scaling(n, {"a": n}, ylabel="y", anchor="missing")


def test_plot_pose_frames():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, np.pi / 2]])
    ax = plotting.plot_pose_frames(poses, labels=["x_i", "x_j"], title="frames")
    assert labelled(ax)
    assert [t.get_text() for t in ax.texts] == ["x_i", "x_j"]
    assert [t.xyann for t in ax.texts] == [(-14, -12)] * 2
    assert ax.get_legend() is not None
    ax = plotting.plot_pose_frames(poses, labels=["x_i", "x_j"], label_offset=(6, -14))
    assert [t.xyann for t in ax.texts] == [(6, -14)] * 2


def test_is_loop_closure(arc):
    graph, _ = arc
    mask = graph.is_loop_closure
    assert mask.sum() == 1 and mask[-1]
    world, _ = synthetic.loop_world(5)
    assert world.is_loop_closure.sum() == 5 and not world.is_loop_closure[: world.n_poses - 1].any()


def _png_of(fig) -> bytes:
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=80)
    return buffer.getvalue()


def test_compact_png_keeps_the_picture(arc):
    """A trajectory plot re-encoded with a palette: fewer bytes, at most the palette's colours, and no pixel
    visibly changed (the mean channel difference is printed before it is bounded)."""
    import io

    from PIL import Image

    graph, truth = arc
    fig, ax = plt.subplots()
    plotting.plot_graph(graph, truth, ax=ax)
    full = _png_of(fig)
    plt.close(fig)
    small = plotting.compact_png(full)
    before, after = (np.asarray(Image.open(io.BytesIO(b)).convert("RGB"), dtype=float) for b in (full, small))
    with Image.open(io.BytesIO(small)) as image:
        assert image.mode == "P" and len(image.getcolors()) <= plotting.FIGURE_PALETTE_SIZE
    difference = np.abs(before - after)
    print(f"bytes {len(full)} -> {len(small)}; mean channel difference {difference.mean():.3f} of 255")
    assert len(small) < len(full) and before.shape == after.shape
    assert difference.mean() < 1.0


def test_shown_figures_are_compact_and_described():
    """In IPython, a displayed figure is stored at most MAX_FIGURE_WIDTH_PX wide, as a palette PNG, with
    its description as ``alt``; the figure's own resolution is left as it was."""
    import base64
    import io

    from IPython.core.interactiveshell import InteractiveShell
    from IPython.core.pylabtools import select_figure_formats
    from PIL import Image

    shell = InteractiveShell.instance()
    select_figure_formats(shell, {"png"})  # what the inline backend registers in a kernel
    plotting.use_lesson_style()
    fig, ax = plt.subplots(figsize=(20, 4))
    ax.plot([0, 1], [0, 1], label="line")
    ax.set_title("wide")
    ax.legend()
    data, metadata = shell.display_formatter.formatters["image/png"](fig)
    raw = base64.b64decode(data) if isinstance(data, str) else data
    with Image.open(io.BytesIO(raw)) as image:
        width, mode = image.width, image.mode
    print(f"stored width {width} px (figure 20 in at {fig.dpi:g} dpi), mode {mode}")
    assert width <= plotting.MAX_FIGURE_WIDTH_PX + 20  # "tight" bounding box may add a few pixels
    assert mode == "P" and fig.dpi == plt.rcParams["figure.dpi"]
    assert "wide" in metadata["alt"]
    plt.close(fig)
