"""Synthetic pose graphs (posegraph_lesson.core.synthetic)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from posegraph_lesson import se2
from posegraph_lesson.core.synthetic import (
    information_matrix,
    lesson_arc,
    make_graph,
    manhattan_world,
    measure,
    odometry_chain,
)

# ----------------------------------------------------------------------------- the lesson's listing


def _wrap_angle(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _rot2(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]], dtype=float)


def _predict_relative(xi, xj):
    dt = _rot2(xi[2]).T @ (xj[:2] - xi[:2])
    return np.array([dt[0], dt[1], _wrap_angle(xj[2] - xi[2])], dtype=float)


def _lesson_make_synthetic_pose_graph(N=20, noise_xy=0.02, noise_th=0.01):
    """Section 5's make_synthetic_pose_graph, transcribed (edges as tuples; also returns X_true)."""
    X_true = np.zeros((N, 3), dtype=float)
    for k in range(1, N):
        X_true[k, 0] = X_true[k - 1, 0] + 0.5 * np.cos(0.1 * k)
        X_true[k, 1] = X_true[k - 1, 1] + 0.5 * np.sin(0.1 * k)
        X_true[k, 2] = _wrap_angle(0.05 * k)
    edges = []
    Sigma = np.diag([noise_xy**2, noise_xy**2, noise_th**2])
    Omega = np.linalg.inv(Sigma)
    rng = np.random.default_rng(7)
    for k in range(N - 1):
        z = _predict_relative(X_true[k], X_true[k + 1])
        z_noisy = z + rng.normal(0.0, [noise_xy, noise_xy, noise_th])
        z_noisy[2] = _wrap_angle(z_noisy[2])
        edges.append((k, k + 1, z_noisy, Omega))
    zlc = _predict_relative(X_true[0], X_true[N - 1])
    zlc_noisy = zlc + rng.normal(0.0, [noise_xy, noise_xy, noise_th])
    zlc_noisy[2] = _wrap_angle(zlc_noisy[2])
    edges.append((0, N - 1, zlc_noisy, Omega))
    X0 = np.zeros_like(X_true)
    for k in range(N - 1):
        z = edges[k][2]
        X0[k + 1, :2] = X0[k, :2] + (_rot2(X0[k, 2]) @ z[:2])
        X0[k + 1, 2] = _wrap_angle(X0[k, 2] + z[2])
    return X0, edges, X_true


# ----------------------------------------------------------------------------- lesson_arc


@pytest.mark.parametrize("n", [30, 20, 5])
def test_lesson_arc_reproduces_the_lesson(n):
    X0, edges, X_true = _lesson_make_synthetic_pose_graph(N=n)
    graph, truth = lesson_arc(n)
    np.testing.assert_allclose(truth, X_true, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(graph.i, [e[0] for e in edges])
    np.testing.assert_array_equal(graph.j, [e[1] for e in edges])
    np.testing.assert_allclose(graph.z, np.array([e[2] for e in edges]), rtol=0, atol=1e-14)
    np.testing.assert_allclose(graph.info, np.array([e[3] for e in edges]), rtol=1e-15)
    np.testing.assert_allclose(graph.poses, X0, rtol=0, atol=1e-12)


def test_lesson_arc_shapes():
    graph, truth = lesson_arc()
    assert graph.n_poses == 30 and graph.n_edges == 30 and truth.shape == (30, 3)
    assert graph.z.shape == (30, 3) and graph.info.shape == (30, 3, 3)
    assert (graph.i[-1], graph.j[-1]) == (0, 29)
    np.testing.assert_allclose(graph.info[0], np.diag([2500.0, 2500.0, 10000.0]))
    np.testing.assert_array_equal(graph.poses[0], [0.0, 0.0, 0.0])


def test_lesson_arc_noise_free_is_exact():
    graph, truth = lesson_arc(noise_xy=0.0, noise_theta=0.0)
    np.testing.assert_allclose(se2.between_error(truth[graph.i], truth[graph.j], graph.z), 0.0, atol=1e-12)
    np.testing.assert_allclose(graph.poses[:, :2], truth[:, :2], atol=1e-12)
    np.testing.assert_allclose(se2.wrap(graph.poses[:, 2] - truth[:, 2]), 0.0, atol=1e-12)
    assert np.all(np.isfinite(graph.info)) and np.all(np.linalg.eigvalsh(graph.info) > 0)


def test_lesson_arc_seed_changes_noise_only():
    g1, t1 = lesson_arc(seed=7)
    g2, t2 = lesson_arc(seed=8)
    np.testing.assert_array_equal(t1, t2)
    assert not np.allclose(g1.z, g2.z)
    g3, _ = lesson_arc(seed=7)
    np.testing.assert_array_equal(g1.z, g3.z)


# ----------------------------------------------------------------------------- helpers


def test_odometry_chain_equals_sequential_compose():
    rng = np.random.default_rng(1)
    z = np.column_stack([rng.uniform(-1, 1, (200, 2)), rng.uniform(-np.pi, np.pi, 200)])
    start = np.array([1.0, -2.0, 3.0])
    x = odometry_chain(z, start)
    ref = [start]
    for zk in z:
        ref.append(se2.compose(ref[-1], zk))
    ref = np.array(ref)
    np.testing.assert_allclose(x[:, :2], ref[:, :2], atol=1e-10)
    np.testing.assert_allclose(se2.wrap(x[:, 2] - ref[:, 2]), 0.0, atol=1e-10)


def test_measure_noise_statistics():
    truth = np.zeros((2, 3))
    i, j = np.zeros(20000, np.int64), np.ones(20000, np.int64)
    z = measure(truth, i, j, 0.5, 0.1, rng=3)
    np.testing.assert_allclose(z.std(axis=0), [0.5, 0.5, 0.1], rtol=0.03)
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=0.02)
    np.testing.assert_array_equal(measure(truth, i, j, 0.5, 0.1, rng=3), z)


def test_information_matrix():
    np.testing.assert_allclose(information_matrix(0.1, 0.01), np.diag([100.0, 100.0, 1e4]))
    np.testing.assert_array_equal(information_matrix(0.0, 0.0), np.eye(3))
    np.testing.assert_allclose(information_matrix(0.5, 0.0), np.diag([4.0, 4.0, 1.0]))
    with pytest.raises(ValueError):
        information_matrix(-1.0, 0.1)


def test_make_graph():
    truth = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, np.pi / 2], [1.0, 1.0, np.pi]])
    g = make_graph(truth, [0, 1, 0], [1, 2, 2], 0.0, 0.0, rng=0, name="tiny")
    assert g.name == "tiny" and g.n_edges == 3
    np.testing.assert_allclose(g.z, [[1, 0, np.pi / 2], [1, 0, np.pi / 2], [1, 1, np.pi]], atol=1e-15)
    np.testing.assert_array_equal(g.poses, truth)


# ----------------------------------------------------------------------------- manhattan_world


def _n_components(graph) -> int:
    n = graph.n_poses
    adj = coo_matrix((np.ones(graph.n_edges), (graph.i, graph.j)), shape=(n, n))
    return connected_components(adj, directed=False)[0]


@pytest.fixture(scope="module")
def m3500():
    return manhattan_world(3500, seed=0)


def test_manhattan_edge_ratio_and_connectedness(m3500):
    graph, truth = m3500
    assert graph.n_poses == 3500 and truth.shape == (3500, 3)
    assert 1.35 < graph.n_edges / graph.n_poses < 1.75  # M3500: 5453 / 3500 = 1.56
    assert _n_components(graph) == 1


def test_manhattan_structure(m3500):
    graph, truth = m3500
    n = graph.n_poses
    np.testing.assert_array_equal(graph.i[: n - 1], np.arange(n - 1))
    np.testing.assert_array_equal(graph.j[: n - 1], np.arange(1, n))
    lc_i, lc_j = graph.i[n - 1 :], graph.j[n - 1 :]
    assert np.all(lc_i < lc_j)
    # closures join visits of the same grid cell; no duplicated edge; at most 2 per pose
    np.testing.assert_array_equal(truth[lc_i, :2], truth[lc_j, :2])
    assert len(np.unique(lc_j * n + lc_i)) == len(lc_i)
    assert np.bincount(lc_j).max() <= 2
    # truth on the unit grid, headings multiples of 90 degrees, pose 0 at the origin
    np.testing.assert_array_equal(truth[:, :2], np.round(truth[:, :2]))
    np.testing.assert_allclose(np.mod(truth[:, 2], np.pi / 2), 0.0, atol=1e-12)
    np.testing.assert_array_equal(truth[0], [0.0, 0.0, 0.0])
    steps = se2.relative_pose(truth[:-1], truth[1:])
    np.testing.assert_allclose(steps[:, :2], np.tile([1.0, 0.0], (n - 1, 1)), atol=1e-12)
    np.testing.assert_array_equal(graph.poses[0], truth[0])


def test_manhattan_noise_free_residuals_zero():
    graph, truth = manhattan_world(2000, seed=4, noise_xy=0.0, noise_theta=0.0)
    np.testing.assert_allclose(se2.between_error(truth[graph.i], truth[graph.j], graph.z), 0.0, atol=1e-12)
    np.testing.assert_allclose(graph.poses[:, :2], truth[:, :2], atol=1e-9)
    np.testing.assert_array_equal(graph.info, np.broadcast_to(np.eye(3), graph.info.shape))


def test_manhattan_deterministic_under_seed():
    g1, t1 = manhattan_world(1500, seed=12)
    g2, t2 = manhattan_world(1500, seed=12)
    g3, t3 = manhattan_world(1500, seed=13)
    np.testing.assert_array_equal(t1, t2)
    np.testing.assert_array_equal(g1.i, g2.i)
    np.testing.assert_array_equal(g1.j, g2.j)
    np.testing.assert_array_equal(g1.z, g2.z)
    np.testing.assert_array_equal(g1.poses, g2.poses)
    assert t1.shape != t3.shape or not np.array_equal(t1, t3)


def test_manhattan_small_and_options():
    g, t = manhattan_world(2, seed=0)
    assert g.n_poses == 2 and g.n_edges == 1
    g, t = manhattan_world(500, seed=1, loop_probability=0.0)
    assert g.n_edges == 499
    g, t = manhattan_world(500, seed=1, loop_probability=1.0, max_closures=1, grid_size=5)
    assert np.bincount(g.j[499:]).max() == 1 and _n_components(g) == 1
    with pytest.raises(ValueError):
        manhattan_world(1)


def test_manhattan_100k_generates():
    """100,000 poses must stay cheap (vectorized: ~0.1 s); checked for shape, not timed."""
    graph, truth = manhattan_world(100_000, seed=1)
    assert graph.n_poses == 100_000 and truth.shape == (100_000, 3)
    assert 1.35 < graph.n_edges / graph.n_poses < 1.75
    assert _n_components(graph) == 1
