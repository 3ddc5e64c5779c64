"""Initial guesses: trees, the orientation-first initialization, the solvers and the CLI from each."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import needs_data
from scipy.sparse.csgraph import shortest_path

from posegraph_lesson import datasets, gauge, initial, io, linearize, se2, solvers, synthetic
from posegraph_lesson.core.datasets import OPTIMA
from posegraph_lesson.core.graph import PoseGraph

# --------------------------------------------------------------------------------------------
# Small graphs
# --------------------------------------------------------------------------------------------


def spiral(turns: int = 4, per_turn: int = 24, noise_xy: float = 0.0, noise_theta: float = 0.0, seed: int = 3):
    """A robot driving ``turns`` times round a widening circle: headings wind ``turns * 2 pi``.

    Edges: odometry k -> k+1, and loop closures one and two turns apart (k -> k + per_turn,
    k -> k + 2 per_turn) whose measured angle is wrapped, so only the tree can tell how many turns
    lie between their ends. Returns (graph, truth) with the truth headings wrapped and the
    unwrapped truth headings.
    """
    n = turns * per_turn + 1
    k = np.arange(n)
    phi = 2 * np.pi * k / per_turn  # unwrapped heading
    radius = 5.0 + 0.05 * k
    truth = np.column_stack([radius * np.sin(phi), -radius * np.cos(phi), se2.wrap(phi)])
    ei = [*range(n - 1)]
    ej = [*range(1, n)]
    for step in (per_turn, 2 * per_turn):
        ei += list(range(0, n - step, 3))
        ej += list(range(step, n, 3))
    g = synthetic.make_graph(truth, ei, ej, noise_xy, noise_theta, seed, name="spiral")
    return g, truth, phi


def aligned(x, truth):
    """``x`` moved by the global SE(2) transform that puts its row 0 on ``truth[0]``."""
    T = se2.compose(truth[0], se2.inverse(x[0]))
    return gauge.apply_global_transform(x, T)


def assert_same_poses(a, b, atol):
    np.testing.assert_allclose(a[:, :2], b[:, :2], atol=atol)
    np.testing.assert_allclose(se2.wrap(a[:, 2] - b[:, 2]), 0.0, atol=atol)


def tree_residuals(graph: PoseGraph, poses, tree: initial.SpanningTree):
    e = tree.tree_edges
    return se2.between_error(poses[graph.i[e]], poses[graph.j[e]], graph.z[e])


def test_names_and_bad_input():
    g, _ = synthetic.lesson_arc()
    assert initial.INITS == ("file", "odometry", "spanning_tree", "orientation_first", "chordal")
    with pytest.raises(ValueError, match="unknown initial guess 'lago'.*orientation_first"):
        initial.initial_guess(g, "lago")
    with pytest.raises(ValueError, match="unknown tree 'random'.*bfs, dfs, odometry"):
        initial.initial_guess(g, "spanning_tree", tree="random")
    with pytest.raises(ValueError, match="root 99 is outside the 30 poses"):
        initial.spanning_tree(g, root=99)
    x = initial.initial_guess(g, "file")
    assert x is not g.poses
    np.testing.assert_array_equal(x, g.poses)


def test_odometry_is_the_lessons_chain():
    g, _ = synthetic.lesson_arc()
    np.testing.assert_allclose(initial.initial_guess(g, "odometry"), synthetic.odometry_chain(g.z[:29]), atol=1e-12)


def test_broken_odometry_chain_names_the_missing_link():
    g, _ = synthetic.lesson_arc()
    keep = np.ones(g.n_edges, bool)
    keep[3] = False  # the edge 3 -> 4; the loop closure 0 -> 29 still connects the graph
    h = PoseGraph(g.poses, g.i[keep], g.j[keep], g.z[keep], g.info[keep], np.arange(30) + 100)
    with pytest.raises(ValueError, match=r"no edge between rows 3 and 4 \(vertex ids 103 and 104\).*spanning_tree"):
        initial.initial_guess(h, "odometry")
    with pytest.raises(ValueError, match="rows 3 and 4"):
        initial.initial_guess(h, "orientation_first", tree="odometry")
    x = initial.initial_guess(h, "spanning_tree")  # works: the tree goes round through the loop closure
    assert np.isfinite(x).all()


@pytest.mark.parametrize("tree", initial.TREES)
def test_tree_guess_has_zero_residual_on_tree_edges(tree):
    g, truth = synthetic.manhattan_world(400, seed=5)
    t = initial.spanning_tree(g, tree=tree)
    assert t.n_pieces == 1 and len(t.tree_edges) == g.n_poses - 1
    assert sorted(t.order.tolist()) == list(range(g.n_poses))
    position = np.empty(g.n_poses, int)
    position[t.order] = np.arange(g.n_poses)
    child = t.parent >= 0
    assert (position[t.parent[child]] < position[child]).all()  # parents come first
    np.testing.assert_array_equal(t.depth[child], t.depth[t.parent[child]] + 1)
    x = initial.initial_guess(g, "odometry" if tree == "odometry" else "spanning_tree", tree=tree)
    np.testing.assert_allclose(tree_residuals(g, x, t), 0.0, atol=1e-9)
    np.testing.assert_array_equal(x[0], g.poses[0])  # the root keeps its pose


def test_bfs_depth_is_the_hop_distance():
    g, _ = synthetic.manhattan_world(300, seed=2)
    t = initial.spanning_tree(g, tree="bfs")
    adj = np.zeros((g.n_poses, g.n_poses))
    adj[g.i, g.j] = adj[g.j, g.i] = 1
    hops = shortest_path(adj, unweighted=True, indices=0)
    np.testing.assert_array_equal(t.depth, hops.astype(int))
    assert initial.spanning_tree(g, tree="dfs").depth.max() > t.depth.max()


def test_backward_edges_use_the_inverse():
    _, truth = synthetic.lesson_arc(noise_xy=0, noise_theta=0)
    n = len(truth)
    ei, ej = np.arange(1, n), np.arange(n - 1)  # every edge from the later pose to the earlier one
    g = synthetic.make_graph(truth, ei, ej, 0.0, 0.0, poses=np.zeros((n, 3)))
    for init in ("odometry", "spanning_tree", "orientation_first"):
        assert_same_poses(initial.initial_guess(g, init), truth, 1e-12)


def test_root_is_the_fix_pose_and_keeps_its_pose():
    g, truth = synthetic.manhattan_world(200, seed=1, noise_xy=0, noise_theta=0)
    g.fixed = np.array([57])
    g.poses = np.zeros_like(g.poses)
    g.poses[57] = truth[57]
    for init in ("odometry", "spanning_tree", "orientation_first"):
        x = initial.initial_guess(g, init)
        np.testing.assert_array_equal(x[57], truth[57])
        assert_same_poses(x, truth, 1e-9)  # exact data: the anchored root puts everything in place
    assert initial.spanning_tree(g).roots.tolist() == [57]
    assert initial.spanning_tree(g, root=3).roots.tolist() == [3]


def test_disconnected_pieces_warn_and_start_from_their_own_roots():
    _, truth = synthetic.lesson_arc(n=12, noise_xy=0, noise_theta=0)
    ei, ej = [0, 1, 2, 3, 6, 7, 8, 9, 10], [1, 2, 3, 4, 7, 8, 9, 10, 11]  # rows 5 alone, 6..11 apart
    start = truth + [1.0, 2.0, 0.5]
    g = synthetic.make_graph(truth, ei, ej, 0.0, 0.0, poses=start, name="pieces")
    for init in ("spanning_tree", "orientation_first"):
        with pytest.warns(initial.InitialGuessWarning, match="pieces: the edges form 3 disconnected pieces.*rows 5, 6"):
            x = initial.initial_guess(g, init)
        t = initial.spanning_tree(g)
        assert t.roots.tolist() == [0, 5, 6]
        np.testing.assert_array_equal(x[t.roots], start[t.roots])
        np.testing.assert_allclose(linearize.residuals(g, x), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="rows 4 and 5"):
        initial.initial_guess(g, "odometry")


def test_read_graph_without_vertices_uses_the_same_tree_composition(tmp_path):
    g, _ = synthetic.manhattan_world(150, seed=4)
    path = io.write_g2o(g, tmp_path / "m.g2o")
    edges_only = "".join(s for s in path.read_text().splitlines(keepends=True) if not s.startswith("VERTEX"))
    (tmp_path / "e.g2o").write_text(edges_only)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        h = io.read_graph(tmp_path / "e.g2o")
    expected = initial.initial_guess(h.with_poses(np.zeros_like(h.poses)), "spanning_tree", root=0)
    np.testing.assert_array_equal(h.poses, expected)


# --------------------------------------------------------------------------------------------
# Orientation first
# --------------------------------------------------------------------------------------------


def test_heading_weights_are_the_marginal_angle_information():
    rng = np.random.default_rng(0)
    L = rng.normal(size=(6, 3, 3))
    info = L @ np.swapaxes(L, 1, 2) + 0.5 * np.eye(3)  # SPD with translation-angle coupling
    g = PoseGraph(np.zeros((7, 3)), np.arange(6), np.arange(1, 7), np.zeros((6, 3)), info)
    np.testing.assert_allclose(initial.heading_weights(g), 1.0 / np.linalg.inv(info)[:, 2, 2], rtol=1e-12)
    info[:, :2, 2] = info[:, 2, :2] = 0.0
    g = PoseGraph(g.poses, g.i, g.j, g.z, info)
    np.testing.assert_allclose(initial.heading_weights(g), info[:, 2, 2], rtol=1e-12)


@pytest.mark.parametrize("tree", initial.TREES)
def test_orientation_first_is_exact_on_noise_free_data(tree):
    cases = [synthetic.lesson_arc(noise_xy=0, noise_theta=0), synthetic.manhattan_world(500, seed=9, noise_xy=0,
                                                                                         noise_theta=0)]
    rng = np.random.default_rng(1)
    for g, truth in cases:
        start = rng.normal(size=g.poses.shape) * 3
        start[:, 2] = se2.wrap(start[:, 2])
        h = g.with_poses(start)  # of the guess only the root's pose is used: the gauge
        x = initial.initial_guess(h, "orientation_first", tree=tree)
        np.testing.assert_array_equal(x[0], h.poses[0])
        assert_same_poses(aligned(x, truth), truth, 1e-9)
        assert linearize.cost(h, x) < 1e-16


@needs_data
def test_orientation_first_is_exact_on_ring_groundtruth():
    g = datasets.load("ring_groundtruth")
    h = g.with_poses(gauge.apply_global_transform(g.poses, [3.0, -1.0, 2.0]))
    x = initial.initial_guess(h, "orientation_first")
    # The file's vertices and edges are printed to 6 decimals: exact up to that rounding.
    assert_same_poses(aligned(x, g.poses), g.poses, 1e-4)
    assert linearize.cost(g, x) <= linearize.cost(g, g.poses) + 1e-6


def test_unwrapping_counts_the_turns_of_a_winding_trajectory():
    g, truth, phi = spiral(turns=4)
    turns = (g.j - g.i) // 24
    np.testing.assert_array_equal(initial.unwrap_edge_angles(g, phi), turns)  # the true unwrapped headings
    # Along the odometry chain the tree headings wind four times, and each closure gets the
    # number of turns between its ends (1 or 2), although its measured angle is wrapped to ~0.
    t = initial.spanning_tree(g, tree="odometry")
    th = initial.tree_headings(g, t)
    np.testing.assert_allclose(th, phi, atol=1e-9)
    np.testing.assert_array_equal(initial.unwrap_edge_angles(g, th), turns)
    assert set(turns.tolist()) == {0, 1, 2}
    for tree in initial.TREES:
        t = initial.spanning_tree(g, tree=tree)
        th = initial.tree_headings(g, t)  # BFS takes the closures as shortcuts: other turn counts
        np.testing.assert_allclose(se2.wrap(th - truth[:, 2]), 0.0, atol=1e-9)
        np.testing.assert_allclose(initial.estimate_headings(g, t), th, atol=1e-9)
        x = initial.orientation_first(g, tree=tree)
        assert_same_poses(x, truth, 1e-9)
        assert linearize.cost(g, x) < 1e-16


def test_unwrapping_with_noise_matches_the_optimum():
    g, truth, _ = spiral(turns=5, noise_xy=0.02, noise_theta=0.02, seed=11)
    g = g.with_poses(truth)
    best = solvers.gauss_newton(g).cost
    for init in ("orientation_first", "spanning_tree"):
        r = solvers.gauss_newton(g, init=init)
        assert r.init_name == init
        assert r.cost <= best * (1 + 1e-9)


def test_positions_minimise_the_cost_for_the_given_headings():
    """With the headings fixed, F is a quadratic in the positions: one solve reaches its minimum."""
    rng = np.random.default_rng(5)
    g, truth = synthetic.manhattan_world(120, seed=6, noise_xy=0.1, noise_theta=0.05)
    L = rng.normal(size=(g.n_edges, 3, 3)) * 0.3
    info = g.info + L @ np.swapaxes(L, 1, 2) * 10  # full Omega: translation-angle coupling included
    g = PoseGraph(g.poses, g.i, g.j, g.z, info)
    headings = truth[:, 2] + rng.normal(0, 0.05, g.n_poses)
    x = initial.estimate_positions(g, headings)
    np.testing.assert_allclose(x[:, 2], se2.wrap(headings), atol=1e-15)
    ne = linearize.NormalEquations(g, fixed=[0])
    _, grad, _ = ne.assemble(x)
    g_pos = grad.reshape(-1, 3)[:, :2]
    nudge = np.zeros_like(x)
    nudge[:, :2] = rng.normal(0, 0.1, (g.n_poses, 2))
    g_scale = np.abs(ne.assemble(x + nudge)[1].reshape(-1, 3)[:, :2]).max()
    assert np.abs(g_pos).max() < 1e-9 * g_scale
    # ... and the translation residuals are affine in the positions: second differences vanish.
    d = np.zeros_like(x)
    d[1:, :2] = rng.normal(size=(g.n_poses - 1, 2))
    r0, r1, r2 = (linearize.residuals(g, x + s * d) for s in (0.0, 1.0, 2.0))
    np.testing.assert_allclose(r2 - 2 * r1 + r0, 0.0, atol=1e-12)


# --------------------------------------------------------------------------------------------
# The real maps
# --------------------------------------------------------------------------------------------


@functools.cache
def _graph(name: str) -> PoseGraph:
    return datasets.load(name)


@functools.cache
def _run(name: str, init: str, method: str) -> solvers.SolverResult:
    fn = solvers.gauss_newton if method == "gn" else solvers.levenberg_marquardt
    return fn(_graph(name), init=init)


@needs_data
def test_lm_from_orientation_first_on_m3500a_reaches_912():
    r = _run("m3500a", "orientation_first", "lm")
    assert r.init_name == "orientation_first" and r.converged
    assert r.cost <= 912.2


@needs_data
def test_lm_from_orientation_first_on_m3500_reaches_the_optimum():
    r = _run("m3500", "orientation_first", "lm")
    assert r.cost == pytest.approx(OPTIMA["m3500"], rel=1e-6)


# The runs from the file's guess that take several seconds (LM on intel and m3500a needs
# hundreds of iterations there; city10000 has 10000 poses) are marked slow.
_SLOW = {("intel", "lm"), ("m3500a", "lm"), ("city10000", "gn"), ("city10000", "lm")}
_ALL_FILES = [
    "intel", "m3500", "m3500a", "csail", "fr079", "city10000", "ring", "ring_groundtruth",
]


_MATRIX = [
    pytest.param(name, method, id=f"{name}-{method}", marks=[pytest.mark.slow] if (name, method) in _SLOW else [])
    for name in _ALL_FILES
    for method in ("gn", "lm")
]


def test_the_matrix_covers_every_shared_file():
    assert sorted(_ALL_FILES) == sorted(datasets.available())


@needs_data
@pytest.mark.parametrize(("name", "method"), _MATRIX)
def test_orientation_first_ends_at_or_below_the_files_guess(name, method):
    """Slack: 1e-9 relative (two runs into the same minimum), plus 1e-12 absolute for F = 0."""
    ours = _run(name, "orientation_first", method)
    theirs = _run(name, "file", method)
    assert ours.cost <= theirs.cost * (1 + 1e-9) + 1e-12, (ours.summary(), theirs.summary())


# --------------------------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(
        [sys.executable, "-m", "posegraph_lesson", "solve", *args],
        capture_output=True, text=True, env=env, timeout=600, check=False,
    )


def _check_cli_output(proc: subprocess.CompletedProcess, init: str) -> float:
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert f"initial guess: {init}" in lines[0]
    assert lines[1].startswith(f"initial guess {init}: F = ")
    assert any(s.startswith("iter=00 chi2=") for s in lines)
    summary = [s for s in lines if s.startswith("summary: ")]
    assert len(summary) == 1 and f"init {init}," in summary[0]
    F0 = float(lines[1].split("F = ")[1])
    assert f"initial F {F0:.6f}," in summary[0]
    return float(summary[0].split("final F ")[1].split(",")[0])


def _edges_only(src: Path, dst: Path) -> Path:
    dst.write_text("".join(s for s in src.read_text().splitlines(keepends=True) if not s.startswith("VERTEX")))
    return dst


@needs_data
@pytest.mark.parametrize("init", initial.INITS)
def test_cli_solve_each_init_on_ring_csail_and_a_file_without_vertices(init, tmp_path):
    for name in ("ring", "csail"):
        final = _check_cli_output(_cli(str(datasets.path(name)), "--init", init), init)
        assert final == pytest.approx(OPTIMA[name], rel=1e-6)
    no_vertices = _edges_only(datasets.path("ring"), tmp_path / "ring_edges_only.g2o")
    final = _check_cli_output(_cli(str(no_vertices), "--init", init, "--method", "gauss_newton"), init)
    assert final == pytest.approx(OPTIMA["ring"], rel=1e-6)


@needs_data
def test_cli_reports_a_broken_odometry_chain(tmp_path):
    src = datasets.path("ring").read_text().splitlines(keepends=True)
    first_odometry = next(k for k, s in enumerate(src) if s.startswith("EDGE_SE2 0 1 "))
    broken = tmp_path / "broken.g2o"
    broken.write_text("".join(src[:first_odometry] + src[first_odometry + 1:]))
    proc = _cli(str(broken), "--init", "odometry")
    assert proc.returncode == 2
    assert "error: the odometry chain is broken: no edge between rows 0 and 1" in proc.stderr
    _check_cli_output(_cli(str(broken), "--init", "spanning_tree", "--max-iterations", "3"), "spanning_tree")


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize("name", _ALL_FILES)
def test_cli_solve_every_file_with_every_init(name, tmp_path):
    """The full matrix, LM (the CLI default): every file x every init, and each file without its vertices.

    A few iterations show the command works end to end; the costs each guess reaches are pinned by the
    solver tests above.
    """
    for init in initial.INITS:
        _check_cli_output(_cli(str(datasets.path(name)), "--init", init, "--max-iterations", "3"), init)
    src = datasets.path(name)
    no_vertices = _edges_only(src, tmp_path / f"edges_only{src.suffix}")
    for init in initial.INITS:
        _check_cli_output(_cli(str(no_vertices), "--init", init, "--max-iterations", "3"), init)


# --------------------------------------------------------------------------------------------
# Chordal (rotation synchronization on the unit circle)
# --------------------------------------------------------------------------------------------


def _dense_synchronization(g: PoseGraph, root: int = 0) -> np.ndarray:
    """An independent oracle: the relaxed problem as a dense complex least-squares solve.

    Unknowns r_k in C (r_root = e^{i theta_root}); one row per edge, sqrt(w) (r_j - e^{i dtheta} r_i).
    """
    w = np.sqrt(initial.heading_weights(g))
    n, m = g.n_poses, g.n_edges
    A = np.zeros((m, n), complex)
    A[np.arange(m), g.j] = w
    A[np.arange(m), g.i] = -w * np.exp(1j * g.z[:, 2])
    free = np.arange(n) != root
    r_root = np.exp(1j * g.poses[root, 2])
    sol = np.linalg.lstsq(A[:, free], -A[:, root] * r_root, rcond=None)[0]
    r = np.empty(n, complex)
    r[free], r[root] = sol, r_root
    return np.angle(r)


@pytest.mark.parametrize("seed", range(4))
def test_chordal_headings_match_a_dense_complex_least_squares(seed):
    g, _ = synthetic.manhattan_world(150 + 40 * seed, seed=seed, noise_xy=0.05, noise_theta=0.1)
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(g.n_edges, 3, 3)) * 0.3
    g = PoseGraph(g.poses, g.i, g.j, g.z, g.info + L @ np.swapaxes(L, 1, 2))  # coupled Omegas: Schur weights
    th = initial.chordal_headings(g)
    np.testing.assert_allclose(se2.wrap(th - _dense_synchronization(g)), 0.0, atol=1e-9)
    assert th[0] == g.poses[0, 2]


def test_chordal_is_exact_on_noise_free_graphs():
    cases = [synthetic.lesson_arc(noise_xy=0, noise_theta=0), synthetic.manhattan_world(500, seed=9, noise_xy=0,
                                                                                         noise_theta=0)]
    g, truth, _ = spiral(turns=4)  # headings that wind four times: nothing to unwrap for chordal
    cases.append((g, truth))
    rng = np.random.default_rng(2)
    for g, truth in cases:
        start = rng.normal(size=g.poses.shape) * 3
        start[:, 2] = se2.wrap(start[:, 2])
        h = g.with_poses(start)  # only the root's pose is used
        x = initial.initial_guess(h, "chordal")
        np.testing.assert_array_equal(x[0], h.poses[0])
        assert_same_poses(aligned(x, truth), truth, 1e-9)
        assert linearize.cost(h, x) < 1e-16


@needs_data
def test_chordal_is_exact_on_ring_groundtruth():
    g = datasets.load("ring_groundtruth")
    h = g.with_poses(gauge.apply_global_transform(g.poses, [3.0, -1.0, 2.0]))
    x = initial.initial_guess(h, "chordal")
    assert_same_poses(aligned(x, g.poses), g.poses, 1e-4)  # the file's 6 printed decimals


@pytest.mark.slow
def test_chordal_survives_a_wrong_turn_count_that_misleads_the_tree():
    """Heading noise that drifts a long tree path past pi: the tree unwraps some closure wrong, chordal does not."""
    g, truth, _ = spiral(turns=6, per_turn=40, noise_xy=0.01, noise_theta=0.2, seed=0)
    g = g.with_poses(truth)
    best = solvers.levenberg_marquardt(g).cost  # from the truth
    ch = solvers.levenberg_marquardt(g, init="chordal")
    assert ch.cost <= best * (1 + 1e-9)
    tree = initial.spanning_tree(g, tree="odometry")
    wrong = initial.unwrap_edge_angles(g, initial.tree_headings(g, tree)) != (g.j - g.i) // 40
    assert wrong.any()  # the odometry tree has drifted past pi on some closure
    of = solvers.levenberg_marquardt(g, poses=initial.initial_guess(g, "orientation_first", tree="odometry"))
    assert of.cost > 1.5 * ch.cost
