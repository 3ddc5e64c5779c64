"""Tests of posegraph_lesson.optimize.gauge: the null space of H and what fixes it (lesson section 3, Problem 3)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from posegraph_lesson import gauge, se2, synthetic
from posegraph_lesson import linearize as L
from posegraph_lesson.core.graph import PoseGraph
from posegraph_lesson.optimize.problem import Problem

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)


@pytest.fixture(scope="module")
def arc():
    """The lesson's arc, linearized away from the optimum at a guess with varied headings."""
    graph, truth = synthetic.lesson_arc(n=20)
    rng = np.random.default_rng(1)
    x = truth + rng.normal(0, [0.3, 0.3, 0.5], truth.shape)
    x[:, 2] = se2.wrap(x[:, 2])
    return graph.with_poses(x)


def two_pieces(n: int = 10) -> PoseGraph:
    g, _ = synthetic.lesson_arc(n=n)
    return PoseGraph(
        np.r_[g.poses, g.poses + [3.0, -1.0, 0.4]], np.r_[g.i, g.i + n], np.r_[g.j, g.j + n],
        np.r_[g.z, g.z], np.r_[g.info, g.info],
    )


def null_dim(graph: PoseGraph, **kwargs) -> tuple[int, np.ndarray]:
    H, _, _ = L.normal_equations(graph, **kwargs)
    w, basis = gauge.null_space(H)
    return basis.shape[1], w


def test_null_space_is_three_dimensional_without_anchor(arc):
    k, w = null_dim(arc, fixed=())
    assert k == 3
    # A clear gap: three (numerical) zeros, then eigenvalues many orders of magnitude larger.
    assert np.all(np.abs(w[:3]) <= 1e-9 * w[-1])
    assert w[3] >= 1e-7 * w[-1]


def test_null_space_is_six_dimensional_for_two_pieces():
    graph = two_pieces()
    k, w = null_dim(graph, fixed=())
    assert k == 6
    assert gauge.connected_pieces(graph)[0] == 2
    # One anchor fixes one piece only: 3 directions remain.
    assert null_dim(graph, fixed=(0,))[0] == 3
    assert null_dim(graph, fixed=(0, 10))[0] == 0


@pytest.mark.parametrize("fixed", [(0,), (7,), (0, 19)])
def test_no_null_space_with_an_anchor(arc, fixed):
    k, w = null_dim(arc, fixed=fixed)
    assert k == 0
    assert w[0] > 0


def test_no_null_space_with_a_prior(arc):
    prior = L.Prior(0, arc.poses[0].copy(), np.eye(3))  # the solvers' default prior information
    k, w = null_dim(arc, fixed=(), priors=[prior])
    assert k == 0 and w[0] > 0
    # A very weak prior makes H positive definite too, but only just: its smallest eigenvalues
    # scale with the prior's weight (which is why an anchor is the better-conditioned fix).
    weak = L.Prior(0, arc.poses[0].copy(), 1e-4 * np.eye(3))
    H, _, _ = L.normal_equations(arc, fixed=(), priors=[weak])
    w_weak = np.linalg.eigvalsh(H.toarray())
    assert 0 < w_weak[0] < 1e-3 * w[0]


def test_gauge_directions_span_the_null_space(arc):
    H, _, _ = L.normal_equations(arc, fixed=())
    D = gauge.gauge_directions(arc.poses)
    assert D.shape == (3 * arc.n_poses, 3)
    Hd = H.toarray()
    scale = np.linalg.norm(Hd, 2) * np.linalg.norm(D, axis=0)
    assert np.all(np.linalg.norm(Hd @ D, axis=0) <= 1e-10 * scale)
    assert np.linalg.matrix_rank(D) == 3
    # They span the same space as the eigenvectors of the three zero eigenvalues.
    _, basis = gauge.null_space(H)
    P = basis @ basis.T
    np.testing.assert_allclose(P @ D, D, atol=1e-6 * np.abs(D).max())


def test_gauge_directions_are_global_motions(arc):
    """Moving along a gauge direction is, to first order, a global SE(2) transform."""
    D = gauge.gauge_directions(arc.poses)
    t = 1e-6
    for col, T in ((0, [t, 0, 0]), (1, [0, t, 0]), (2, [0, 0, t])):
        moved = gauge.apply_global_transform(arc.poses, T)
        np.testing.assert_allclose((moved - arc.poses).reshape(-1) / t, D[:, col], atol=1e-5)


transform = st.tuples(
    st.floats(-100, 100, allow_nan=False), st.floats(-100, 100, allow_nan=False), st.floats(-10, 10, allow_nan=False)
)


@SETTINGS
@given(transform)
def test_cost_invariant_under_global_transform(T):
    graph, _ = synthetic.lesson_arc(n=15)
    moved = gauge.apply_global_transform(graph.poses, T)
    assert moved.shape == graph.poses.shape
    F0, F1 = L.cost(graph), L.cost(graph, moved)
    assert abs(F1 - F0) <= 1e-8 * F0
    # Each pose really moved as T (+) x_k.
    np.testing.assert_allclose(moved, se2.compose(np.broadcast_to(T, graph.poses.shape), graph.poses))


def test_connected_pieces_labels():
    graph = two_pieces(6)
    k, labels = gauge.connected_pieces(graph)
    assert k == 2
    assert labels.shape == (12,)
    assert len(set(labels[:6])) == 1 and len(set(labels[6:])) == 1 and labels[0] != labels[6]
    single, _ = gauge.connected_pieces(synthetic.lesson_arc(n=6)[0])
    assert single == 1


def test_gauge_fix_modes(arc):
    fixed, priors = gauge.gauge_fix(arc, arc.poses)
    np.testing.assert_array_equal(fixed, [0])
    assert priors == []
    fixed, priors = gauge.gauge_fix(arc, arc.poses, "prior", anchor=[2, 5], prior_info=4 * np.eye(3))
    assert fixed.size == 0 and [p.pose for p in priors] == [2, 5]
    np.testing.assert_array_equal(priors[0].mean, arc.poses[2])
    np.testing.assert_array_equal(priors[1].info, 4 * np.eye(3))
    fixed, priors = gauge.gauge_fix(arc, arc.poses, "none", require=False)
    assert fixed.size == 0 and priors == []


def test_gauge_fix_defaults_to_the_files_fix_pose(arc):
    graph = arc.copy()
    graph.fixed = np.array([4])
    fixed, _ = gauge.gauge_fix(graph, graph.poses)
    np.testing.assert_array_equal(fixed, [4])


def test_gauge_fix_errors(arc):
    with pytest.raises(ValueError, match="no gauge fix"):
        gauge.gauge_fix(arc, arc.poses, "none")
    with pytest.raises(ValueError, match="unknown gauge"):
        gauge.gauge_fix(arc, arc.poses, "fixed")
    with pytest.raises(ValueError, match="outside the 20 poses"):
        gauge.gauge_fix(arc, arc.poses, anchor=20)
    with pytest.raises(ValueError, match="outside"):
        gauge.gauge_fix(arc, arc.poses, anchor=-1)
    graph = two_pieces(5)
    with pytest.raises(ValueError, match=r"falls into 2 disconnected pieces and one of them has.*\[5\]"):
        gauge.gauge_fix(graph, graph.poses)
    fixed, _ = gauge.gauge_fix(graph, graph.poses, anchor=[0, 5])
    np.testing.assert_array_equal(fixed, [0, 5])


@pytest.mark.parametrize(
    "info, message",
    [
        (np.zeros((3, 3)), "positive definite"),
        (np.diag([1.0, 1.0, 0.0]), "positive definite"),  # no yaw weight: the global yaw stays free
        (-np.eye(3), "positive definite"),
        (np.eye(2), "3x3"),
        (np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "symmetric"),
        (np.full((3, 3), np.nan), "NaN"),
    ],
)
def test_prior_information_is_validated(arc, info, message):
    with pytest.raises(ValueError, match=message):
        gauge.gauge_fix(arc, arc.poses, "prior", prior_info=info)


def test_anchoring_every_pose_is_refused(arc):
    with pytest.raises(ValueError, match="all 20 poses are anchored"):
        gauge.gauge_fix(arc, arc.poses, anchor=list(range(20)))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        gauge.gauge_directions(np.zeros(3))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        gauge.apply_global_transform(np.zeros((4, 3)), [1.0, 2.0])
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        gauge.apply_global_transform(np.zeros((4, 2)), [1.0, 2.0, 0.0])


@pytest.mark.parametrize(("mode", "anchor"), [("anchor", None), ("anchor", [1, 4]), ("prior", 3), ("none", None)])
def test_gauge_fix_from_a_problem_equals_the_keyword_form(arc, mode, anchor):
    info = np.diag([2.0, 3.0, 5.0]) if mode == "prior" else None
    problem = Problem.build(arc, gauge=mode, anchor=anchor, prior_info=info)
    start = arc.poses + 0.1  # priors are centred on the problem's initial guess, or on the poses given
    for poses in (None, start):
        f1, p1 = gauge.gauge_fix(problem, poses, require=False)
        centre = problem.initial_poses if poses is None else start
        f2, p2 = gauge.gauge_fix(arc, centre, mode, anchor, info, require=False)
        np.testing.assert_array_equal(f1, f2)
        assert len(p1) == len(p2)
        for a, b in zip(p1, p2, strict=True):
            assert a.pose == b.pose and np.array_equal(a.mean, b.mean) and np.array_equal(a.info, b.info)
    with pytest.raises(ValueError, match="come from the problem"):
        gauge.gauge_fix(problem, gauge="anchor")
