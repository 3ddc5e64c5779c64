"""Tests of posegraph_lesson.incremental, factor_tree, tree_rebuild and constrained_ordering.

Oracles: the whitened Jacobian at the smoother's linearization point (R^T R = J^T J in its elimination order,
and R delta = c is the least-squares step there, by dense lstsq), the multifrontal update matrices against the
ones computed from a rebuild's factor, and the batch Gauss-Newton optimum of the graph that has arrived.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import needs_data

from posegraph_lesson import arrivals, datasets, hessian_layout, linearize, se2, solvers, synthetic, tree_rebuild
from posegraph_lesson import constrained_ordering as co
from posegraph_lesson import incremental as inc
from posegraph_lesson import sqrt_information as sqi
from posegraph_lesson.analysis.back_substitution import BackRows
from posegraph_lesson.core.graph import PoseGraph


def looped_arc(n: int = 40, seed: int = 5) -> PoseGraph:
    """The lesson's arc with a few extra loop closures, so that updates reach back into the factor."""
    g, truth = synthetic.lesson_arc(n=n, seed=seed)
    extra_i, extra_j = np.array([3, 10, 5, 20]), np.array([25, 30, 38, 39])
    z = synthetic.measure(truth, extra_i, extra_j, 0.02, 0.01, np.random.default_rng(seed))
    info = np.repeat(g.info[:1], len(extra_i), axis=0)
    return PoseGraph(g.poses, np.r_[g.i, extra_i], np.r_[g.j, extra_j], np.r_[g.z, z], np.r_[g.info, info])


def random_graph(seed: int, n: int = 30, loops: int = 8) -> PoseGraph:
    return synthetic.random_graph(np.random.default_rng(seed), n=n, loops=loops)[0]


def assert_exact_factor(s: inc.IncrementalSmoother, graph: PoseGraph) -> None:
    """R^T R = J_w^T J_w at theta in the smoother's order, R upper triangular, delta = the least-squares step."""
    nodes, R = s.tree.dense_R()
    n = s.next_pose
    sub = PoseGraph(s.theta[:n], graph.i[s.edges], graph.j[s.edges], graph.z[s.edges], graph.info[s.edges])
    w = sqi.whitened_system(sub, s.theta[:n], anchor=s.anchor)
    J = w.J.toarray()[:, np.concatenate([w.index[p] + np.arange(3) for p in nodes])]
    np.testing.assert_allclose(R.T @ R, J.T @ J, atol=1e-9 * np.abs(J.T @ J).max())
    assert np.array_equal(np.triu(R), R)
    step = np.linalg.lstsq(J, -w.r, rcond=None)[0]
    np.testing.assert_allclose(s.delta()[nodes].reshape(-1), step, atol=1e-8 * max(1.0, np.abs(step).max()))


@pytest.mark.parametrize("dense_from", [2, 6, 10**9])  # every top dense, the default, every top row by row
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_partial_re_elimination_keeps_the_exact_factor(seed, dense_from):
    graph = random_graph(seed)
    s = inc.IncrementalSmoother(graph, relinearize_threshold=0.05, relinearize_skip=3, dense_from=dense_from)
    for _ in range(graph.n_poses):
        s.step()
        if s.next_pose in (10, 20, graph.n_poses):
            assert_exact_factor(s, graph)
    assert s.relinearizations > 0


@pytest.mark.parametrize("options", [{}, {"gauge": "prior"}, {"relinearize_skip": 3, "relinearize_threshold": 0.02}])
def test_the_odometry_shortcut_gives_the_general_paths_rows(options, monkeypatch):
    """FactorTree.extend_root (an edge from the root to the new pose) leaves the tree exactly as reeliminate does."""
    taken = []
    extend = inc.FactorTree.extend_root
    monkeypatch.setattr(inc.FactorTree, "extend_root", lambda self, *a: taken.append(a) or extend(self, *a))
    graph = random_graph(7, n=80, loops=20)
    short, general = inc.IncrementalSmoother(graph, **options), inc.IncrementalSmoother(graph, **options)
    general._pair_path = False
    for _ in range(graph.n_poses):
        a, b = short.step(), general.step()
        assert (a.touched, a.relinearized, a.rebuilt) == (b.touched, b.relinearized, b.rebuilt)
        assert np.array_equal(short.tree.delta, general.tree.delta)  # bit for bit: the same sums in the same order
        assert np.array_equal(short.tree.parent, general.tree.parent)
        assert np.array_equal(short.tree.rank, general.tree.rank)
    assert short.tree.assigned == general.tree.assigned
    assert len(taken) > graph.n_poses // 4  # the shortcut was the common case
    np.testing.assert_array_equal(short.finish(), general.finish())


# a pool of 8 entries is compacted or grown at almost every arrival
@pytest.mark.parametrize("capacity", [8, 256])
def test_partial_back_substitution_without_a_threshold_is_exact(capacity, monkeypatch):
    """With wildfire 0 the descent stops only where delta did not change at all: delta is the exact solution."""
    monkeypatch.setattr(BackRows, "initial_capacity", capacity)
    graph = random_graph(12, n=60, loops=30)
    s = inc.IncrementalSmoother(graph, relinearize_threshold=0.05, relinearize_skip=2, wildfire=0.0,
                                rebuild_fraction=0.5)
    for _ in range(graph.n_poses):
        s.step()
        kept = s.tree.delta.copy()
        np.testing.assert_allclose(kept, s.tree.solve_all(), atol=1e-10)
    coarse, stale = inc.IncrementalSmoother(graph, relinearize_threshold=np.inf, wildfire=0.05), 0.0
    for _ in range(graph.n_poses):
        coarse.step()
        kept = coarse.tree.delta.copy()
        stale = max(stale, np.abs(kept - coarse.delta()).max())  # delta() solves every row
    assert 1e-8 < stale < 1.0  # the threshold leaves some rows behind, by little


def test_looking_at_the_estimate_mid_stream_changes_nothing():
    """estimate() and delta() solve every row in a copy: the partial delta, read by the relinearization check
    and by the next back-substitution, stays as it was, and every later step gives the same result, bit for bit."""
    graph = random_graph(7, n=80, loops=40)
    options = dict(relinearize_threshold=0.02, relinearize_skip=2, wildfire=0.05, rebuild_fraction=0.5)
    plain, watched = inc.IncrementalSmoother(graph, **options), inc.IncrementalSmoother(graph, **options)
    differed = 0.0
    for t in range(graph.n_poses):
        plain.step()
        watched.step()
        if t % 3 == 0:
            kept = watched.tree.delta.copy()
            exact = watched.delta()
            watched.estimate()
            assert np.array_equal(watched.tree.delta, kept)
            differed = max(differed, np.abs(exact - kept).max())
        assert np.array_equal(watched.theta, plain.theta) and np.array_equal(watched.tree.delta, plain.tree.delta)
        assert (watched.history[-1].touched, watched.history[-1].relinearized) == (
            plain.history[-1].touched, plain.history[-1].relinearized)
    assert differed > 1e-6  # the partial delta did lag the exact one: a stored full solve would have changed it
    assert plain.relinearizations > 0
    np.testing.assert_array_equal(watched.finish(), plain.finish())


def test_a_dense_top_equals_the_per_row_path():
    """The same stream row by row and by dense tops: the same R (up to the order within each top), c and delta."""
    graph = random_graph(8, n=40, loops=14)
    runs = [inc.IncrementalSmoother(graph, relinearize_threshold=0.05, relinearize_skip=2, dense_from=d,
                                    rebuild_fraction=np.inf) for d in (2, 10**9)]
    for _ in range(graph.n_poses):
        for r in runs:
            r.step()
        np.testing.assert_allclose(runs[0].tree.delta, runs[1].tree.delta, atol=1e-9)
    assert runs[0].tree.top_solved and not runs[1].tree.top_solved
    H = []
    for nodes, R in (r.tree.dense_R() for r in runs):
        by_pose = (3 * np.argsort(nodes)[:, None] + np.arange(3)).reshape(-1)  # R^T R with the poses in id order
        H.append((R.T @ R)[np.ix_(by_pose, by_pose)])
    np.testing.assert_allclose(H[0], H[1], atol=1e-9 * np.abs(H[1]).max())


@pytest.mark.parametrize("method", ["cholmod", "superlu"])
def test_a_rebuild_and_the_updates_after_it_keep_the_exact_factor(method, monkeypatch):
    if method == "cholmod" and tree_rebuild.cholesky_method() != "cholmod":
        pytest.skip("cvxopt (the fast extra) is not installed")
    monkeypatch.setattr(tree_rebuild, "cholesky_method", lambda: method)
    graph = looped_arc()
    s = inc.IncrementalSmoother(graph, relinearize_threshold=np.inf)
    s.run(22)
    assert tree_rebuild.rebuild(s.tree, s.tree.nodes, np.array(s.edges), s.tree.nodes[-1:]) == method
    assert_exact_factor(s, graph)
    s.run()  # the loop closures at 25, 30, 38, 39 reach rows whose update matrices come from the rebuild's factor
    assert_exact_factor(s, graph)


@pytest.mark.parametrize("source", ["rebuild", "dense tops", "dense tops with priors and a kernel"])
def test_update_matrices_from_a_block_equal_the_multifrontal_ones(source):
    """Lazy U of the rows of a rebuild, or of the dense tops of a stream (orphans below them), against per-row."""
    graph = random_graph(7, n=40, loops=12)
    options = {"gauge": "prior", "kernel": "huber"} if "priors" in source else {}
    s = inc.IncrementalSmoother(graph, relinearize_threshold=0.05, relinearize_skip=2, dense_from=3,
                                rebuild_fraction=np.inf, **options)
    s.run()
    tree = s.tree
    if source == "rebuild":
        tree_rebuild.rebuild(tree, tree.nodes, np.array(s.edges), tree.nodes[-1:])
    nodes = tree.nodes
    lazy = [v for v in nodes.tolist() if tree.block[v] is not None and len(tree.struct[v]) > 1]
    assert len(lazy) > 10
    from_factor = {v: (tree.struct[v][1:].copy(), *tree.block[v].update_matrix(tree, v)) for v in lazy}
    tree.reeliminate(nodes, [])  # the same order, every row by its frontal matrix
    for v, (sep, U, u) in from_factor.items():
        assert sorted(sep.tolist()) == sorted(tree.struct[v][1:].tolist())  # the same separator ...
        at = np.argsort(np.argsort(sep))  # ... possibly listed in another order
        s = (3 * np.argsort(tree.struct[v][1:])[at][:, None] + np.arange(3)).reshape(-1)
        scale = max(1.0, np.abs(U).max(initial=0))
        np.testing.assert_allclose(U, tree.U[v][np.ix_(s, s)], atol=1e-10 * scale)
        np.testing.assert_allclose(u, tree.u[v][s], atol=1e-10 * scale)


def parents_before(s: inc.IncrementalSmoother) -> np.ndarray:
    return s.tree.parent.copy()


def path_length(parent: np.ndarray, v: int) -> int:
    n = 0
    while v >= 0:
        n, v = n + 1, int(parent[v])
    return n


@needs_data
def test_recent_poses_last_and_what_an_arrival_touches():
    graph = arrivals.prefix_graph(datasets.load("m3500"), 400)
    s = inc.IncrementalSmoother(graph, relinearize_threshold=np.inf, rebuild_fraction=np.inf)
    loops = np.abs(graph.i - graph.j) > 1
    steps = arrivals.arrival_steps(graph)
    odometry_only = set(range(1, graph.n_poses)) - set(steps[loops].tolist())
    for t in range(graph.n_poses):
        parent = parents_before(s)
        rec = s.step()
        if t == 0:
            continue
        assert s.elimination_order()[-1] == t  # the newest pose is the root
        old = [int(v) for k in np.flatnonzero(steps == t) for v in (graph.i[k], graph.j[k]) if v not in (0, t)]
        union = set()
        for v in old:  # the rows on the elimination paths of the arrival's old poses, and the new pose
            while v >= 0 and v not in union:
                union.add(v)
                v = int(parent[v])
        assert rec.touched == len(union) + 1
        if t in odometry_only and t >= 2:
            assert rec.touched == 2  # its predecessor (the old root) and itself
    tree_rebuild.rebuild(s.tree, s.tree.nodes, np.array(s.edges), s.tree.nodes[-1:])
    assert s.elimination_order()[-1] == graph.n_poses - 1


def test_relinearization_thresholds_are_per_component():
    graph = looped_arc()
    s = inc.IncrementalSmoother(graph, relinearize_threshold=(0.5, 0.01), relinearize_skip=10**9)
    s.run(10)
    s.tree.delta[1:10] = 0.0
    s.tree.delta[3] = [0.4, -0.4, 0.0]  # below 0.5 m
    s.tree.delta[4] = [0.0, 0.6, 0.0]  # y past 0.5 m
    s.tree.delta[5] = [0.0, 0.0, -0.02]  # heading past 0.01 rad
    s.tree.delta[6] = [0.3, 0.0, 0.009]
    theta = s.theta.copy()
    moved, reached = s._relinearize()
    assert moved.tolist() == [4, 5]
    assert reached == [3, 4, 5, 6]  # the free ends of the odometry edges relinearized: where they are assigned
    np.testing.assert_allclose(s.theta[4], theta[4] + [0.0, 0.6, 0.0])
    assert np.all(s.tree.delta[[4, 5]] == 0.0) and np.all(s.theta[[3, 6]] == theta[[3, 6]])
    assert np.array_equal(inc._thresholds(0.2), [0.2, 0.2, 0.2])


@pytest.mark.parametrize("seed", [3, 4])
def test_incremental_equals_batch_after_finish(seed):
    graph = random_graph(seed, n=50, loops=15)
    s = inc.IncrementalSmoother(graph)
    s.run()
    x = s.finish()
    batch = solvers.gauss_newton(graph)
    assert abs(linearize.cost(graph, x) - batch.cost) <= 1e-6 * batch.cost
    assert np.abs(s.delta()).max() < 1e-8


def test_stale_linearization_is_visible_without_relinearization():
    graph = looped_arc()
    frozen = inc.IncrementalSmoother(graph, relinearize_threshold=np.inf).run()
    fresh = inc.IncrementalSmoother(graph, relinearize_threshold=1e-4, relinearize_skip=1).run()
    batch = solvers.gauss_newton(graph)
    gap_frozen = linearize.cost(graph, frozen) - batch.cost
    gap_fresh = linearize.cost(graph, fresh) - batch.cost
    assert gap_frozen > 1e-4 * batch.cost  # one linearization for the whole stream: far from the optimum
    assert 0 <= gap_fresh < gap_frozen / 10  # relinearized: only the last arrivals' linearization error is left


@needs_data
def test_incremental_m3500_prefix_matches_batch():
    graph = datasets.load("m3500")
    s = inc.IncrementalSmoother(graph, rebuild_fraction=0.2)
    s.run(600)
    x = s.finish()
    pg = arrivals.prefix_graph(graph, 600)
    batch = solvers.gauss_newton(pg)
    assert abs(linearize.cost(pg, x[:600]) - batch.cost) <= 1e-6 * batch.cost
    assert any(h.rebuilt for h in s.history) or s.rebuilds >= 1


def test_prefix_graph_and_arrivals():
    graph = looped_arc()
    steps = arrivals.arrival_steps(graph)
    assert np.all(steps == np.maximum(graph.i, graph.j))
    pg = arrivals.prefix_graph(graph, 26)
    assert pg.n_poses == 26 and np.all(np.maximum(pg.i, pg.j) < 26)
    assert pg.n_edges == int((np.maximum(graph.i, graph.j) < 26).sum())


def test_bad_anchor_overrun_and_an_undetermined_pose():
    graph = looped_arc()
    with pytest.raises(ValueError, match="outside"):
        inc.IncrementalSmoother(graph, anchor=graph.n_poses)
    s = inc.IncrementalSmoother(graph)
    s.run()
    with pytest.raises(ValueError, match="every pose"):
        s.step()
    lonely = PoseGraph(graph.poses[:3], np.array([0]), np.array([1]), graph.z[:1], graph.info[:1])
    with pytest.raises(ValueError, match="pose 2 is not determined"):
        inc.IncrementalSmoother(lonely).run()


@pytest.mark.parametrize("backend", ["amd", "superlu"])
def test_constrained_order_puts_the_chosen_nodes_last(backend, monkeypatch):
    if backend == "superlu":
        monkeypatch.setattr(co, "_amd", lambda: None)
    elif co._amd() is None:
        pytest.skip("cvxopt (the fast extra) is not installed")
    g = random_graph(11, n=60, loops=30)
    order = co.constrained_order(60, g.i, g.j, last=[7, 59])
    assert sorted(order.tolist()) == list(range(60)) and order[-2:].tolist() == [7, 59]
    H = linearize.NormalEquations(g, ()).pattern[::3, ::3]
    # fill-reducing: the minimum-degree order's factor is smaller than the natural order's on this graph
    assert sqi.factor_nonzeros(H, co.minimum_degree(60, g.i, g.j)) < sqi.factor_nonzeros(H)
    with pytest.raises(ValueError, match="distinct"):
        co.constrained_order(60, g.i, g.j, last=[3, 3])


# ----------------------------------------------------------------------------------------------
# The problem's options, the stream's rules, the shared layout
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("options", [
    {"gauge": "prior"},
    {"gauge": "prior", "prior_info": np.diag([100.0, 100.0, 400.0])},
    {"error": "logmap"},
    {"update": "manifold"},
    {"error": "logmap", "update": "manifold", "gauge": "prior"},
    {"kernel": "huber"},
    {"kernel": "cauchy", "kernel_scale": 0.5, "robust_edges": "all"},
    {"anchor": [0, 30]},
])
def test_the_smoother_minimises_the_batch_solvers_problem(options):
    graph = random_graph(21, n=45, loops=14)
    loops = np.flatnonzero(np.abs(graph.i - graph.j) != 1)[:2]
    z = graph.z.copy()
    z[loops] += [1.5, -1.0, 0.3]  # two wrong loop closures: a kernel moves the optimum
    graph = PoseGraph(graph.poses, graph.i, graph.j, z, graph.info)
    s = inc.IncrementalSmoother(graph, relinearize_threshold=0.02, relinearize_skip=2, **options)
    s.run()
    x = s.finish(max_rebuilds=40)
    batch = solvers.gauss_newton(graph, max_iterations=200, step_tol=1e-12, cost_tol=0.0, rate_tol=0.0, **options)
    F_inc, F_batch = s.cost(x), s.cost(batch.poses)
    assert abs(F_inc - F_batch) <= 1e-6 * F_batch
    np.testing.assert_allclose(x, batch.poses, atol=1e-5)
    if "kernel" in options:  # the kernel changed the optimum: least squares would end elsewhere
        plain = solvers.gauss_newton(graph)
        assert np.abs(plain.poses - batch.poses).max() > 1e-2


def test_a_problem_or_its_fields_and_refused_combinations():
    graph = random_graph(22)
    problem = solvers.gauss_newton(graph, gauge="prior", error="logmap").problem
    a = inc.IncrementalSmoother(problem=problem).run()
    b = inc.IncrementalSmoother(graph, gauge="prior", error="logmap").run()
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="already sets the objective"):
        inc.IncrementalSmoother(problem=problem, error="lesson", kernel="huber")
    with pytest.raises(ValueError, match="no gauge fix"):
        inc.IncrementalSmoother(graph, gauge="none")


def test_priors_arrive_with_their_pose_and_the_anchor_can_be_any_pose():
    graph = looped_arc()
    s = inc.IncrementalSmoother(graph, gauge="prior", anchor=[0, 12])
    assert s.anchor.size == 0 and len(s.priors) == 2
    arriving = s._arrival[graph.n_edges :]
    assert arriving.tolist() == [0, 12]
    s.run()
    assert_exact_factor_with_priors(s, graph)


def assert_exact_factor_with_priors(s: inc.IncrementalSmoother, graph: PoseGraph) -> None:
    """R^T R = H at theta (the batch assembly with the same priors), in the smoother's order."""
    nodes, R = s.tree.dense_R()
    ne = linearize.NormalEquations(graph, (), s.priors)
    H, g, _ = ne.assemble(s.theta)
    cols = np.concatenate([ne.var[p] + np.arange(3) for p in nodes])
    Hp = H.toarray()[np.ix_(cols, cols)]
    np.testing.assert_allclose(R.T @ R, Hp, atol=1e-9 * np.abs(Hp).max())
    np.testing.assert_allclose(s.delta()[nodes].reshape(-1), -np.linalg.solve(Hp, g[cols]), atol=1e-8)


def test_arrivals_with_several_anchors_and_the_chained_guess():
    graph = looped_arc()
    steps = arrivals.arrival_steps(graph, [0, 30])
    to_30 = (graph.i == 30) | (graph.j == 30)
    other = np.where(graph.i == 30, graph.j, graph.i)
    np.testing.assert_array_equal(steps[to_30], np.where(other[to_30] == 0, 30, other[to_30]))
    np.testing.assert_array_equal(steps[~to_30], arrivals.arrival_steps(graph)[~to_30])
    rng = np.random.default_rng(3)
    guess = np.c_[rng.normal(size=(20, 2)) * 5, rng.uniform(-np.pi, np.pi, 20)]
    for t in range(1, 20):
        previous = np.r_[rng.normal(size=2), rng.uniform(-np.pi, np.pi)]
        expected = se2.compose(previous, se2.relative_pose(guess[t - 1], guess[t]))
        got = arrivals.chained_pose(previous, guess, t)
        np.testing.assert_allclose(got[:2], expected[:2], atol=1e-12)
        assert abs(se2.wrap(got[2] - expected[2])) < 1e-12


@pytest.mark.parametrize("seed", [0, 1])
def test_the_layout_scatters_blocks_at_any_positions(seed):
    """edge_layout in a random order of the poses, anchored ends included, against a dense loop."""
    graph = random_graph(seed, n=25, loops=10)
    rng = np.random.default_rng(seed)
    pos = rng.permutation(graph.n_poses)
    pos[[0, 5]] = -1  # two anchored poses
    keep = np.sort(pos[pos >= 0])
    pos[pos >= 0] = np.searchsorted(keep, pos[pos >= 0])  # positions 0 .. n-1
    n = graph.n_poses - 2
    blocks, vectors = rng.normal(size=(graph.n_edges, 6, 6)), rng.normal(size=(graph.n_edges, 6))
    layout = hessian_layout.edge_layout(pos[graph.i], pos[graph.j], n)
    H, b = np.zeros((3 * n + 3, 3 * n + 3)), np.zeros(3 * n + 3)
    for k in range(graph.n_edges):
        s = np.concatenate([3 * p + np.arange(3) if p >= 0 else 3 * n + np.arange(3)
                            for p in (pos[graph.i[k]], pos[graph.j[k]])])
        H[np.ix_(s, s)] += blocks[k]
        b[s] += vectors[k]
    U = layout.hessian(blocks)
    np.testing.assert_allclose(U.toarray(), np.triu(H[: 3 * n, : 3 * n]), atol=1e-12)
    np.testing.assert_allclose(layout.vector(vectors), b[: 3 * n], atol=1e-12)
    assert U.has_sorted_indices


def test_one_edge_blocks_equal_the_vectorized_ones():
    rng = np.random.default_rng(9)
    xi = np.c_[rng.normal(size=(50, 2)) * 4, rng.uniform(-np.pi, np.pi, 50)]
    xj = np.c_[rng.normal(size=(50, 2)) * 4, rng.uniform(-np.pi, np.pi, 50)]
    z = np.c_[rng.normal(size=(50, 2)), rng.uniform(-np.pi, np.pi, 50)]
    z[:5, 2] = xj[:5, 2] - xi[:5, 2] + 2 * np.pi  # angle rows that need the wrap
    L = rng.normal(size=(50, 3, 3))
    info = L @ np.swapaxes(L, 1, 2) + np.eye(3)
    fun, jac = linearize.error_model("lesson", "additive")
    H, g = linearize.edge_blocks(fun(xi, xj, z), *jac(xi, xj, z), info)
    for k in range(50):
        Hk, gk = inc.lesson_edge_blocks(xi[k].tolist(), xj[k].tolist(), z[k].tolist(), info[k])
        np.testing.assert_allclose(Hk, H[k], rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(gk, g[k], rtol=1e-12, atol=1e-10)


def test_edge_blocks_are_the_per_edge_normal_equations():
    graph = random_graph(4)
    x = graph.poses + np.random.default_rng(4).normal(scale=0.05, size=graph.poses.shape)
    fun, jac = linearize.error_model("logmap")
    e = fun(x[graph.i], x[graph.j], graph.z)
    A, B = jac(x[graph.i], x[graph.j], graph.z)
    JtOJ, JtOe = linearize.edge_blocks(e, A, B, graph.info)
    for k in (0, 7, graph.n_edges - 1):
        J = np.hstack([A[k], B[k]])
        np.testing.assert_allclose(JtOJ[k], J.T @ graph.info[k] @ J, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(JtOe[k], J.T @ graph.info[k] @ e[k], rtol=1e-12, atol=1e-9)


def test_a_stand_in_error_function_is_used_for_single_edges(monkeypatch):
    """The closed form for one odometry edge stands for the package's own error only, as in the batch assembly."""
    graph, _ = synthetic.lesson_arc()
    calls = []
    own = se2.between_error

    def stand_in(xi, xj, z):
        calls.append(len(np.atleast_2d(z)))
        return own(xi, xj, z)

    monkeypatch.setattr(se2, "between_error", stand_in)
    s = inc.IncrementalSmoother(graph)
    s.run(10)  # odometry only: every arrival brings one edge
    assert len(calls) >= 9
