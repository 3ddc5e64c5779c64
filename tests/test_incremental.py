"""Tests of posegraph_lesson.analysis.incremental.

Oracles: the whitened Jacobian at the smoother's linearization point (R^T R = J^T J in its ordering, and
R delta = c is the Gauss-Newton step there), SuiteSparseQR's batch factor against the block updates, and
the batch Gauss-Newton optimum of the graph that has arrived.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import needs_data

from posegraph_lesson import datasets, linearize, solvers, synthetic
from posegraph_lesson import incremental as inc
from posegraph_lesson import sqrt_information as sqi
from posegraph_lesson.core.graph import PoseGraph


def looped_arc(n: int = 40, seed: int = 5) -> PoseGraph:
    """The lesson's arc with a few extra loop closures, so that updates reach back into the factor."""
    g, truth = synthetic.lesson_arc(n=n, seed=seed)
    extra_i, extra_j = np.array([3, 10, 5, 20]), np.array([25, 30, 38, 39])
    z = synthetic.measure(truth, extra_i, extra_j, 0.02, 0.01, np.random.default_rng(seed))
    info = np.repeat(g.info[:1], len(extra_i), axis=0)
    return PoseGraph(g.poses, np.r_[g.i, extra_i], np.r_[g.j, extra_j], np.r_[g.z, z], np.r_[g.info, info])


def dense_R(s: inc.IncrementalSmoother) -> np.ndarray:
    n = len(s.order)
    R = np.zeros((3 * n, 3 * n))
    for k, (cols, vals) in enumerate(zip(s._cols, s._vals, strict=True)):
        at = (3 * cols[:, None] + np.arange(3)).reshape(-1)
        R[3 * k : 3 * k + 3, at] = vals
    return R


def whitened_in_order(s: inc.IncrementalSmoother, graph: PoseGraph):
    """J_w and r_w at the smoother's theta over its edges, columns in its block ordering."""
    sub = PoseGraph(s.theta, graph.i[s.edges], graph.j[s.edges], graph.z[s.edges], graph.info[s.edges])
    w = sqi.whitened_system(sub, s.theta, anchor=s.anchor)
    # whitened_system numbers the free poses in row order; map them to the smoother's positions
    perm = np.concatenate([w.index[p] + np.arange(3) for p in s.order])
    return w.J.toarray()[:, perm], w.r


def test_block_updates_keep_R_the_factor_of_the_arrived_system():
    graph = looped_arc()
    s = inc.IncrementalSmoother(graph, relinearize_threshold=np.inf, reorder_every=10**9)
    s.run(graph.n_poses)
    assert s.rebuilds == 0
    J, r = whitened_in_order(s, graph)
    R = dense_R(s)
    np.testing.assert_allclose(R.T @ R, J.T @ J, atol=1e-9 * np.abs(J.T @ J).max())
    assert np.allclose(np.triu(R), R)
    delta = np.linalg.lstsq(J, -r, rcond=None)[0]
    np.testing.assert_allclose(s.delta().reshape(-1), delta, atol=1e-9)


@pytest.mark.parametrize("spqr", [True, False])
def test_a_rebuild_gives_the_same_factor_with_or_without_sparse_qr(spqr, monkeypatch):
    if spqr and not sqi.sparse_qr_available():
        pytest.skip("pyspqr (the fast extra) is not installed")
    if not spqr:
        monkeypatch.setattr(inc, "sparse_qr_available", lambda: False)
    graph = looped_arc()
    s = inc.IncrementalSmoother(graph, relinearize_threshold=np.inf, reorder_every=25)
    s.run(graph.n_poses)
    assert s.rebuilds == 1
    J, r = whitened_in_order(s, graph)
    R = dense_R(s)
    np.testing.assert_allclose(R.T @ R, J.T @ J, atol=1e-9 * np.abs(J.T @ J).max())
    np.testing.assert_allclose(s.delta().reshape(-1), np.linalg.lstsq(J, -r, rcond=None)[0], atol=1e-9)


def test_incremental_reaches_the_batch_optimum():
    graph = looped_arc()
    s = inc.IncrementalSmoother(graph, relinearize_threshold=1e-3, check_every=1)
    x = s.run()
    batch = solvers.gauss_newton(graph)
    assert abs(linearize.cost(graph, x) - batch.cost) <= 1e-6 * batch.cost
    assert s.rebuilds >= 1 and len(s.history) == graph.n_poses


def test_stale_linearization_is_visible_without_relinearization():
    graph = looped_arc()
    frozen = inc.IncrementalSmoother(graph, relinearize_threshold=np.inf, reorder_every=10**9).run()
    batch = solvers.gauss_newton(graph)
    assert linearize.cost(graph, frozen) > batch.cost * (1 + 1e-6)  # the threshold test above can fail


def test_prefix_graph_and_arrivals():
    graph = looped_arc()
    steps = inc.arrival_steps(graph)
    assert np.all(steps == np.maximum(graph.i, graph.j))
    pg = inc.prefix_graph(graph, 26)
    assert pg.n_poses == 26 and np.all(np.maximum(pg.i, pg.j) < 26)
    assert pg.n_edges == int((np.maximum(graph.i, graph.j) < 26).sum())


def test_bad_anchor_and_overrun():
    graph = looped_arc()
    with pytest.raises(ValueError, match="outside"):
        inc.IncrementalSmoother(graph, anchor=graph.n_poses)
    s = inc.IncrementalSmoother(graph)
    s.run()
    with pytest.raises(ValueError, match="every pose"):
        s.step()


@needs_data
def test_incremental_m3500_prefix_matches_batch():
    graph = datasets.load("m3500")
    s = inc.IncrementalSmoother(graph)
    x = s.run(600)
    pg = inc.prefix_graph(graph, 600)
    batch = solvers.gauss_newton(pg)
    assert abs(linearize.cost(pg, x[:600]) - batch.cost) <= 1e-6 * batch.cost


def test_finish_relinearizes_to_the_optimum():
    graph = looped_arc()
    s = inc.IncrementalSmoother(graph, relinearize_threshold=0.5, check_every=50)
    s.run()
    before = s.rebuilds
    x = s.finish()
    batch = solvers.gauss_newton(graph)
    assert s.rebuilds > before
    assert abs(linearize.cost(graph, x) - batch.cost) <= 1e-9 * batch.cost
    assert np.abs(s.delta()).max() < 1e-8
