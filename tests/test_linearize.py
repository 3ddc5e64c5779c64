"""Tests of posegraph_lesson.optimize.linearize: cost, gradient, and the two assemblies of H and g.

Oracles: the lesson's per-edge loop (:func:`normal_equations_loop`), a hand-written sum of
``e^T Omega e`` over edges, and central finite differences of F (``grad F = 2 g`` because the
lesson's F has no factor 1/2).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import needs_data

from posegraph_lesson import datasets, linalg, se2, synthetic
from posegraph_lesson import linearize as L
from posegraph_lesson.core.graph import PoseGraph

RTOL = 1e-10


def random_graph(seed: int = 0, n: int = 14) -> PoseGraph:
    """A small graph with odometry, backwards edges (i > j), parallel edges and dense SPD Omegas."""
    rng = np.random.default_rng(seed)
    truth = np.c_[rng.uniform(-5, 5, (n, 2)), rng.uniform(-np.pi, np.pi, n)]
    i = np.r_[np.arange(n - 1), [9, 3, 3, 12, 0, 7, 7]]
    j = np.r_[np.arange(1, n), [2, 10, 10, 1, n - 1, 5, 5]]  # 9->2, 12->1, 7->5 point backwards
    z = se2.relative_pose(truth[i], truth[j]) + rng.normal(0, 0.1, (len(i), 3))
    z[:, 2] = se2.wrap(z[:, 2])
    G = rng.normal(size=(len(i), 3, 3))
    info = G @ np.swapaxes(G, 1, 2) + 0.5 * np.eye(3)
    guess = truth + rng.normal(0, 0.3, (n, 3))
    guess[:, 2] = se2.wrap(guess[:, 2])
    return PoseGraph(guess, i, j, z, info, name="random")


def priors_for(graph: PoseGraph) -> list[L.Prior]:
    return [
        L.Prior(2, np.array([1.0, 2.0, 3.0]), np.diag([1.0, 2.0, 3.0])),
        L.Prior(0, np.zeros(3), np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 4.0]])),
        L.Prior(graph.n_poses - 1, graph.poses[-1] + 0.1, 10.0 * np.eye(3)),
    ]


def rel_err(a, b) -> float:
    """Norm-wise relative difference of two (sparse or dense) arrays."""
    d = a - b
    d = d.toarray() if sp.issparse(d) else np.asarray(d)
    ref = a.toarray() if sp.issparse(a) else np.asarray(a)
    return float(np.linalg.norm(d) / max(np.linalg.norm(ref), 1e-300))


def assert_assemblies_agree(graph, poses=None, fixed=(0,), priors=(), error="lesson"):
    H1, g1, F1 = L.normal_equations_loop(graph, poses, fixed=fixed, priors=priors, error=error)
    H2, g2, F2 = L.normal_equations(graph, poses, fixed=fixed, priors=priors, error=error)
    assert H1.shape == H2.shape == (len(g1), len(g1))
    assert (H2 != H2.T).nnz == 0, "the full H is mirrored from its upper triangle: symmetric bit for bit"
    assert rel_err(H1, H2) <= RTOL
    # Entry-wise too, so that small entries next to huge ones are checked as well.
    np.testing.assert_allclose(H2.toarray(), H1.toarray(), rtol=RTOL, atol=RTOL * abs(H1).max())
    assert rel_err(g1, g2) <= RTOL
    assert abs(F1 - F2) <= RTOL * abs(F1)
    # The upper-triangle assembly (the fast path) holds the same upper triangle, g and F.
    ne = L.NormalEquations(graph, fixed, priors, error)
    U, g3, F3 = ne.assemble_upper(graph.poses if poses is None else poses)
    assert (U.indices == ne.upper_pattern.indices).all() and (sp.tril(U, -1).nnz == 0)
    np.testing.assert_allclose(U.toarray(), np.triu(H1.toarray()), rtol=RTOL, atol=RTOL * abs(H1).max())
    np.testing.assert_allclose(linalg.symmetric_from_upper(U).toarray(), H1.toarray(), rtol=RTOL,
                               atol=RTOL * abs(H1).max())
    assert rel_err(g1, g3) <= RTOL and abs(F1 - F3) <= RTOL * abs(F1)
    return H2, g2, F2


# --------------------------------------------------------------------------------------------------
# Vectorized == loop
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("error", ["lesson", "logmap"])
def test_assemblies_agree_on_lesson_arc(error):
    graph, _ = synthetic.lesson_arc()
    assert_assemblies_agree(graph, error=error)


@pytest.mark.parametrize("fixed", [(), (0,), (0, 5, 9), (13,), (4, 4)], ids=["none", "first", "several", "last", "dup"])
@pytest.mark.parametrize("with_priors", [False, True], ids=["no_prior", "priors"])
@pytest.mark.parametrize("error", ["lesson", "logmap"])
def test_assemblies_agree_on_random_graph(fixed, with_priors, error):
    graph = random_graph(1)
    assert np.any(graph.i > graph.j), "the graph must contain backwards edges"
    pairs = list(zip(graph.i.tolist(), graph.j.tolist(), strict=True))
    assert len(set(pairs)) < len(pairs), "the graph must contain parallel edges"
    priors = priors_for(graph) if with_priors else ()
    H, g, F = assert_assemblies_agree(graph, fixed=fixed, priors=priors, error=error)
    n_free = graph.n_poses - len(set(fixed))
    assert H.shape == (3 * n_free, 3 * n_free)


def test_assemblies_agree_at_other_linearization_points():
    graph = random_graph(2)
    rng = np.random.default_rng(5)
    for _ in range(3):
        x = graph.poses + rng.normal(0, 1.0, graph.poses.shape)
        x[:, 2] = rng.uniform(-np.pi, np.pi, graph.n_poses)
        assert_assemblies_agree(graph, x, fixed=(3,), priors=priors_for(graph))


def test_normal_equations_object_reuses_its_pattern():
    """One NormalEquations, assembled at several points, equals the loop at each of them."""
    graph = random_graph(3)
    ne = L.NormalEquations(graph, fixed=(0,), priors=priors_for(graph))
    rng = np.random.default_rng(9)
    for _ in range(3):
        x = graph.poses + rng.normal(0, 0.5, graph.poses.shape)
        H2, g2, F2 = ne.assemble(x)
        H1, g1, F1 = L.normal_equations_loop(graph, x, fixed=(0,), priors=priors_for(graph))
        assert rel_err(H1, H2) <= RTOL and rel_err(g1, g2) <= RTOL and abs(F1 - F2) <= RTOL * F1
        assert abs(ne.cost(x) - F1) <= RTOL * F1
        assert ne.pattern.shape == H2.shape
        assert sp.isspmatrix_csc(H2) or isinstance(H2, sp.csc_array)


@pytest.mark.parametrize("fixed", [(), (0,), (3, 8)], ids=["none", "first", "two"])
@pytest.mark.parametrize("with_priors", [False, True], ids=["no_prior", "priors"])
def test_edge_weights_scale_each_information_matrix(fixed, with_priors):
    """``weights=w`` equals the loop assembly of a graph whose Omega_ij are w_ij Omega_ij (zeros included)."""
    graph = random_graph(11)
    priors = priors_for(graph) if with_priors else ()
    rng = np.random.default_rng(3)
    w = rng.uniform(0.0, 3.0, graph.n_edges)
    w[[2, 5]] = 0.0  # an edge switched off entirely (an outlier with zero weight)
    scaled = PoseGraph(graph.poses, graph.i, graph.j, graph.z, graph.info * w[:, None, None])
    H1, g1, F1 = L.normal_equations_loop(scaled, fixed=fixed, priors=priors)
    ne = L.NormalEquations(graph, fixed, priors)
    for upper in (False, True):
        H2, g2, F2 = ne.assemble(graph.poses, weights=w, upper=upper)
        ref = np.triu(H1.toarray()) if upper else H1.toarray()
        np.testing.assert_allclose(H2.toarray(), ref, rtol=RTOL, atol=RTOL * abs(H1).max())
        assert rel_err(g1, g2) <= RTOL and abs(F1 - F2) <= RTOL * F1
    assert abs(ne.cost(graph.poses, weights=w) - F1) <= RTOL * F1
    H0, g0, F0 = ne.assemble(graph.poses)
    assert rel_err(H0, ne.assemble(graph.poses, weights=np.ones(graph.n_edges))[0]) == 0.0
    assert rel_err(H0, H1) > 1e-3  # the weights changed something


@pytest.mark.parametrize("weights", [np.ones(3), -np.ones(21), np.full(21, np.nan)], ids=["short", "negative", "nan"])
def test_bad_edge_weights_are_refused(weights):
    graph = random_graph(11)
    with pytest.raises(ValueError, match="weights"):
        L.NormalEquations(graph).assemble(graph.poses, weights=weights)


def test_residuals_are_passed_explicitly():
    """Residuals computed once (e.g. for a trial step's cost) give the same assembly; no state changes a result."""
    graph = random_graph(12)
    ne = L.NormalEquations(graph, (0,), priors_for(graph))
    x = graph.poses + np.random.default_rng(1).normal(0, 0.2, graph.poses.shape)
    e = ne.residuals(x)
    np.testing.assert_array_equal(e, L.residuals(graph, x))
    assert ne.cost(x, e) == ne.cost(x)
    H1, g1, F1 = ne.assemble(x, e, upper=True)
    H2, g2, F2 = ne.assemble(x, upper=True)
    assert (H1 != H2).nnz == 0 and np.array_equal(g1, g2) and F1 == F2
    # Residuals of other poses are used as given: the caller owns them, the object keeps no state.
    _, g3, _ = ne.assemble(graph.poses, e)
    _, g4, _ = ne.assemble(graph.poses)
    assert not np.allclose(g3, g4)
    with pytest.raises(ValueError, match="residuals must have shape"):
        ne.assemble(x, e[:-1])


@needs_data
@pytest.mark.parametrize("name", ["ring", "intel"])
def test_assemblies_agree_on_a_real_map(name):
    """ring: TORO-sized; intel: information matrices spanning twelve orders of magnitude."""
    graph = datasets.load(name)
    assert_assemblies_agree(graph, fixed=graph.fixed if len(graph.fixed) else (0,))


# --------------------------------------------------------------------------------------------------
# Cost, gradient, H
# --------------------------------------------------------------------------------------------------


def test_cost_is_the_sum_of_weighted_squares():
    graph = random_graph(4)
    total = 0.0
    for k in range(graph.n_edges):
        xi, xj = graph.poses[graph.i[k]], graph.poses[graph.j[k]]
        e = se2.between_error(xi, xj, graph.z[k])
        total += float(e @ graph.info[k] @ e)
    assert abs(L.cost(graph) - total) <= 1e-12 * total
    assert abs(L.cost(graph, graph.poses) - total) <= 1e-12 * total
    ends = graph.poses[graph.i], graph.poses[graph.j]
    np.testing.assert_allclose(L.residuals(graph), se2.between_error(*ends, graph.z))
    assert L.edge_costs(graph).shape == (graph.n_edges,)
    assert np.all(L.edge_costs(graph) >= 0)
    _, _, F = L.normal_equations(graph, fixed=())
    assert abs(F - total) <= 1e-12 * total


def test_cost_with_priors():
    graph = random_graph(4)
    priors = priors_for(graph)
    _, _, F = L.normal_equations(graph, fixed=(0,), priors=priors)
    extra = 0.0
    for p in priors:
        r = graph.poses[p.pose] - p.mean
        r[2] = se2.wrap(r[2])
        extra += float(r @ p.info @ r)
    assert abs(F - (L.cost(graph) + extra)) <= 1e-12 * F
    assert abs(L.prior_cost(priors, graph.poses) - extra) <= 1e-12 * extra


def test_cost_zero_at_noise_free_truth():
    graph, truth = synthetic.lesson_arc(noise_xy=0.0, noise_theta=0.0)
    assert L.cost(graph, truth) < 1e-20


@pytest.mark.parametrize("fixed", [(), (0,), (2, 7)], ids=["none", "first", "two"])
@pytest.mark.parametrize("with_priors", [False, True], ids=["no_prior", "priors"])
def test_gradient_of_F_is_twice_g(fixed, with_priors):
    """F = sum e^T Omega e (no 1/2), so dF/dx = 2 J^T Omega e = 2 g (central differences)."""
    graph = random_graph(6)
    priors = priors_for(graph) if with_priors else ()
    _, g, _ = L.normal_equations(graph, fixed=fixed, priors=priors)
    ne = L.NormalEquations(graph, fixed, priors)
    h = 1e-6
    grad = np.zeros(len(g))
    for k in range(len(g)):
        d = np.zeros(len(g))
        d[k] = h
        up, down = L.apply_increment(graph.poses, d, fixed), L.apply_increment(graph.poses, -d, fixed)
        grad[k] = (ne.cost(up) - ne.cost(down)) / (2 * h)
    np.testing.assert_allclose(grad, 2 * g, rtol=1e-6, atol=1e-6 * np.abs(g).max())


def test_quadratic_model_predicts_small_steps():
    """The model F + 2 g^T dx + dx^T H dx misses F(x + dx) by O(|dx|^2) only: its first-order term is right."""
    graph = random_graph(7)
    H, g, F = L.normal_equations(graph, fixed=(0,))
    rng = np.random.default_rng(0)
    d = rng.normal(size=len(g))
    d /= np.linalg.norm(d)
    errs = []
    for t in (1e-2, 1e-3):
        dx = t * d
        actual = L.cost(graph, L.apply_increment(graph.poses, dx, (0,)))
        errs.append(abs(actual - (F + 2 * g @ dx + dx @ (H @ dx))))
    # At least second order: ten times smaller step, at least ~100 times smaller model error.
    assert errs[1] < errs[0] / 50


@pytest.mark.parametrize("fixed", [(), (0,)], ids=["none", "first"])
def test_H_symmetric_positive_semidefinite(fixed):
    graph = random_graph(8)
    H, _, _ = L.normal_equations(graph, fixed=fixed, priors=priors_for(graph))
    Hd = H.toarray()
    np.testing.assert_allclose(Hd, Hd.T, rtol=0, atol=1e-12 * np.abs(Hd).max())
    w = np.linalg.eigvalsh(0.5 * (Hd + Hd.T))
    assert w.min() >= -1e-10 * w.max()


def test_H_block_pattern_matches_adjacency():
    """Block (p, q) of H is nonzero iff an edge joins p and q (or p == q and p has an edge)."""
    graph = random_graph(9)
    n = graph.n_poses
    adj = np.zeros((n, n), dtype=bool)
    adj[graph.i, graph.j] = adj[graph.j, graph.i] = True
    adj[np.arange(n), np.arange(n)] = True  # every pose here has an edge
    for H in (L.normal_equations(graph, fixed=())[0], L.normal_equations_loop(graph, fixed=())[0]):
        blocks = np.abs(H.toarray()).reshape(n, 3, n, 3).sum(axis=(1, 3)) > 0
        np.testing.assert_array_equal(blocks, adj)
    ne = L.NormalEquations(graph, fixed=())
    pattern = ne.pattern.toarray().reshape(n, 3, n, 3).any(axis=(1, 3))
    np.testing.assert_array_equal(pattern, adj)


def test_H_pattern_with_anchor_drops_the_anchored_pose():
    graph = random_graph(9)
    fixed = (4,)
    H, _, _ = L.normal_equations(graph, fixed=fixed)
    free = np.setdiff1d(np.arange(graph.n_poses), fixed)
    adj = np.zeros((graph.n_poses,) * 2, dtype=bool)
    adj[graph.i, graph.j] = adj[graph.j, graph.i] = True
    adj[free, free] = True
    m = len(free)
    blocks = np.abs(H.toarray()).reshape(m, 3, m, 3).sum(axis=(1, 3)) > 0
    np.testing.assert_array_equal(blocks, adj[np.ix_(free, free)])


# --------------------------------------------------------------------------------------------------
# State vector helpers
# --------------------------------------------------------------------------------------------------


def test_variable_index_and_apply_increment():
    idx = L.variable_index(5, (1, 3))
    np.testing.assert_array_equal(idx, [0, -1, 3, -1, 6])
    np.testing.assert_array_equal(L.variable_index(3), [0, 3, 6])
    x = np.zeros((5, 3))
    x[:, 2] = 3.0
    dx = np.arange(9, dtype=float)
    y = L.apply_increment(x, dx, (1, 3))
    np.testing.assert_array_equal(y[[1, 3]], x[[1, 3]])  # anchored poses unchanged
    np.testing.assert_allclose(y[0, :2], [0.0, 1.0])
    np.testing.assert_allclose(y[4, :2], [6.0, 7.0])
    assert np.all((y[:, 2] > -np.pi) & (y[:, 2] <= np.pi))  # headings wrapped
    np.testing.assert_allclose(y[2, 2], se2.wrap(3.0 + 5.0))
    assert np.array_equal(x[:, 2], np.full(5, 3.0)), "apply_increment must not modify its input"


@pytest.mark.parametrize("fixed", [(), (0,), (4, 5), (9, 0, 3), (2, 2, 7), (11,)])
def test_apply_increment_moves_the_free_poses_in_order(fixed):
    """Free pose k (in row order) moves by dx[3k:3k+3]; anchored rows (any order, repeated) stay bit for bit."""
    rng = np.random.default_rng(len(fixed))
    x = np.c_[rng.normal(size=(12, 2)), rng.uniform(-np.pi, np.pi, 12)]
    free = np.setdiff1d(np.arange(12), fixed)
    dx = rng.normal(size=3 * len(free))
    y = L.apply_increment(x, dx, fixed)
    np.testing.assert_array_equal(y[list(set(fixed))], x[list(set(fixed))])
    np.testing.assert_array_equal(y[free, :2], x[free, :2] + dx.reshape(-1, 3)[:, :2])
    np.testing.assert_array_equal(y[free, 2], se2.wrap(x[free, 2] + dx.reshape(-1, 3)[:, 2]))


def test_unknown_error_model_raises():
    graph, _ = synthetic.lesson_arc(n=5)
    with pytest.raises(ValueError, match="unknown error definition"):
        L.cost(graph, error="quaternion")


# --------------------------------------------------------------------------------------------------
# The PoseGraph container (the input of every function above)
# --------------------------------------------------------------------------------------------------


def test_pose_graph_accepts_one_edge_without_leading_axis():
    g = PoseGraph(np.zeros((2, 3)), [0], [1], [1.0, 0.0, 0.0], np.eye(3))
    assert g.z.shape == (1, 3) and g.info.shape == (1, 3, 3) and g.n_edges == 1
    empty = PoseGraph(np.zeros((1, 3)), [], [], np.zeros((0, 3)), np.zeros((0, 3, 3)))
    assert empty.n_edges == 0 and L.cost(empty) == 0.0


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(poses=np.zeros((3, 2))), r"poses must have shape \(K, 3\)"),  # 6 numbers: not 2 poses
        (dict(z=np.zeros((3, 2))), r"z must have shape \(K, 3\)"),
        (dict(info=np.zeros((2, 9))), r"info must have shape \(K, 3, 3\)"),
        (dict(i=[0.5, 1]), "integer"),
        (dict(j=[[1, 2]]), "one-dimensional"),
        (dict(j=[1, 3]), "outside the 3 poses"),
        (dict(i=[0, 1, 1]), "disagree in length"),
        (dict(j=[1, 1]), "joins pose 1 to itself"),
        (dict(z=np.array([[1.0, 0.0, np.nan], [0.0, 0.0, 0.0]])), "z contains NaN or inf"),
        (dict(info=np.stack([np.eye(3), np.full((3, 3), np.inf)])), r"info contains NaN or inf \(edge 1\)"),
    ],
)
def test_pose_graph_rejects_bad_arrays(change, message):
    args = dict(poses=np.zeros((3, 3)), i=[0, 1], j=[1, 2], z=np.zeros((2, 3)), info=np.stack([np.eye(3)] * 2))
    args.update(change)
    with pytest.raises(ValueError, match=message):
        PoseGraph(**args)


def test_pose_graph_with_poses_and_copy():
    graph, truth = synthetic.lesson_arc(n=6)
    moved = graph.with_poses(truth)
    np.testing.assert_array_equal(moved.poses, truth)
    np.testing.assert_array_equal(graph.poses, synthetic.lesson_arc(n=6)[0].poses)  # original untouched
    with pytest.raises(ValueError, match="shape"):
        graph.with_poses(truth[:3])
    c = graph.copy()
    c.z[0, 0] += 1.0
    assert graph.z[0, 0] != c.z[0, 0]


def test_checked_poses_is_the_one_pose_check():
    graph, truth = synthetic.lesson_arc(n=6)
    assert graph.checked_poses() is graph.poses
    np.testing.assert_array_equal(graph.checked_poses(truth.tolist()), truth)
    bad = truth.copy()
    bad[4, 1] = np.inf
    with pytest.raises(ValueError, match=r"NaN or inf \(pose row 4\)"):
        graph.checked_poses(bad)
    with pytest.raises(ValueError, match=r"shape \(6, 3\), got \(6, 2\)"):
        graph.checked_poses(truth[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        graph.with_poses(bad)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradient_without_H_equals_the_assembled_gradient(seed):
    rng = np.random.default_rng(seed)
    g = synthetic.random_graph(rng, n=25, loops=8)[0]
    priors = [L.Prior(4, rng.normal(size=3), np.diag(rng.uniform(1.0, 3.0, 3)))]
    ne = L.NormalEquations(g, (), priors)
    w = rng.uniform(0.0, 2.0, g.n_edges)
    for weights in (None, w):
        _, g_full, F_full = ne.assemble(g.poses, weights=weights)
        g_only, F_only = ne.gradient(g.poses, weights=weights)
        np.testing.assert_allclose(g_only, g_full, rtol=0, atol=1e-12 * np.abs(g_full).max())
        assert abs(F_only - F_full) <= 1e-12 * F_full
