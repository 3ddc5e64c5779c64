"""Tests of posegraph_lesson.optimize.edge_terms: the entry-by-entry per-edge terms against the general products.

Oracles: :func:`se2.between_error` and :func:`se2.between_jacobians` through the general batched products
(:func:`edge_blocks`), the lesson's per-edge loop (:func:`normal_equations_loop`) and central finite differences
of each edge's residual.
"""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest
from test_linearize import priors_for, random_graph

from posegraph_lesson import edge_terms, hessian_layout, se2
from posegraph_lesson import linearize as L


def scattered_poses(graph, seed: int):
    """Poses far from the graph's, headings all round the circle (near +-pi included)."""
    rng = np.random.default_rng(seed)
    x = graph.poses + rng.normal(0, 2.0, graph.poses.shape)
    x[:, 2] = rng.uniform(-np.pi, np.pi, graph.n_poses)
    x[:3, 2] = [np.pi, -np.pi + 1e-12, np.pi - 1e-12]
    return x


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_lesson_residuals_are_the_between_error(seed):
    graph = random_graph(seed)
    x = scattered_poses(graph, seed)
    e = edge_terms.LessonTerms(graph).residuals(x)
    ref = se2.between_error(x[graph.i], x[graph.j], graph.z)
    assert e.shape == ref.shape
    np.testing.assert_allclose(e, ref, rtol=0, atol=1e-14 * np.abs(ref).max())
    assert np.all((e[:, 2] > -np.pi) & (e[:, 2] <= np.pi))


@pytest.mark.parametrize("weighted", [False, True], ids=["plain", "weights"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_lesson_terms_equal_the_general_products(seed, weighted):
    """The 21 stored entries of J^T Omega J, J^T Omega e and F from the structure == the batched products."""
    graph = random_graph(seed)
    rng = np.random.default_rng(seed)
    x = scattered_poses(graph, seed)
    w = rng.uniform(0.0, 3.0, graph.n_edges) if weighted else None
    terms = edge_terms.LessonTerms(graph)
    e = terms.residuals(x)
    A, B = se2.between_jacobians(x[graph.i], x[graph.j], graph.z)
    info = graph.info if w is None else graph.info * w[:, None, None]
    JtOJ, JtOe = edge_terms.edge_blocks(e, A, B, info)
    order = rng.permutation(graph.n_poses)  # any block positions: backward and forward edges both
    layout = hessian_layout.edge_layout(order[graph.i], order[graph.j], graph.n_poses)
    O = edge_terms.information_rows(graph.info, w)
    stored, vec, F = terms.terms(x, e, O)
    scale = np.abs(JtOJ).max()
    np.testing.assert_allclose(stored, layout.stored(JtOJ), rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(vec, JtOe.T, rtol=0, atol=1e-13 * np.abs(JtOe).max())
    assert F == pytest.approx(float(np.einsum("mi,mij,mj->", e, info, e)), rel=1e-13)
    vec2, F2 = terms.gradient(x, e, O)
    np.testing.assert_array_equal(vec2, vec)
    assert F2 == F
    U, U_ref = layout.hessian_stored(stored), layout.hessian(JtOJ)
    np.testing.assert_allclose(U.toarray(), U_ref.toarray(), rtol=0, atol=1e-13 * scale)


def test_lesson_jacobian_structure_matches_finite_differences():
    """The structure the fast path relies on: B = [[Q, 0], [0, 1]], A = -B + [Q w'; 0] e3^T, w' = (d_y, -d_x)."""
    graph = random_graph(5)
    x = scattered_poses(graph, 5)
    xi, xj, z = x[graph.i], x[graph.j], graph.z
    h = 1e-6
    for k in (0, 4, graph.n_edges - 1):
        fd = np.zeros((3, 6))
        for c in range(6):
            d = np.zeros(6)
            d[c] = h
            up = se2.between_error(xi[k] + d[:3], xj[k] + d[3:], z[k])
            down = se2.between_error(xi[k] - d[:3], xj[k] - d[3:], z[k])
            fd[:, c] = (up - down) / (2 * h)
        phi = xi[k, 2] + z[k, 2]
        Q = se2.rot(phi).T
        w = Q @ np.array([xj[k, 1] - xi[k, 1], xi[k, 0] - xj[k, 0]])
        B = np.block([[Q, np.zeros((2, 1))], [np.zeros((1, 2)), np.ones((1, 1))]])
        A = -B
        A[:2, 2] = w
        np.testing.assert_allclose(fd, np.hstack([A, B]), atol=1e-8)


def test_information_rows_symmetrize_and_weight():
    graph = random_graph(2)
    w = np.linspace(0.0, 2.0, graph.n_edges)
    O = edge_terms.information_rows(graph.info, w)
    for row, (a, b) in zip(O, [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)], strict=True):
        np.testing.assert_allclose(row, w * graph.info[:, a, b], rtol=1e-15)


@pytest.mark.parametrize("error, update", [("lesson", "additive"), ("lesson", "manifold"), ("logmap", "additive"),
                                           ("logmap", "manifold")])
def test_every_error_model_assembles_the_loop(error, update):
    """The fast path (lesson, additive) and the general one (the rest) give the loop's H, g and F."""
    graph = random_graph(4)
    x = scattered_poses(graph, 4)
    priors = priors_for(graph)
    H1, g1, F1 = L.normal_equations_loop(graph, x, fixed=(1,), priors=priors, error=error, update=update)
    ne = L.NormalEquations(graph, (1,), priors, error, update)
    assert (ne._lesson is not None) == ((error, update) == ("lesson", "additive"))
    H2, g2, F2 = ne.assemble(x)
    scale = abs(H1).max()
    np.testing.assert_allclose(H2.toarray(), H1.toarray(), rtol=1e-11, atol=1e-12 * scale)
    np.testing.assert_allclose(g2, g1, rtol=1e-11, atol=1e-12 * np.abs(g1).max())
    assert F2 == pytest.approx(F1, rel=1e-12)
    g3, F3 = ne.gradient(x)
    np.testing.assert_allclose(g3, g2, rtol=0, atol=1e-13 * np.abs(g1).max())
    assert F3 == pytest.approx(F2, rel=1e-14) and ne.cost(x) == pytest.approx(F2, rel=1e-14)


def test_what_the_residuals_leave_behind_never_changes_a_result():
    """The frame kept from the last residuals is used only at the very same poses (changed in place: not)."""
    graph = random_graph(3)
    x = scattered_poses(graph, 3)
    ne = L.NormalEquations(graph, (0,))
    e = ne.residuals(x)
    x[5] += 0.3  # the same array, other poses
    H, g, F = ne.assemble(x)
    H_ref, g_ref, F_ref = L.NormalEquations(graph, (0,)).assemble(x.copy())
    assert (H != H_ref).nnz == 0 and np.array_equal(g, g_ref) and F == F_ref
    y = scattered_poses(graph, 4)
    _, g_given, _ = ne.assemble(y, e)  # residuals of other poses are used as given, the rest is y's
    _, g_y, _ = L.NormalEquations(graph, (0,)).assemble(y, e)
    assert np.array_equal(g_given, g_y)


def test_a_stand_in_error_function_goes_the_general_way():
    """The terms are written out for the package's own error and Jacobians only: a replaced one is used as given."""
    graph = random_graph(2)
    x = scattered_poses(graph, 2)
    with mock.patch.object(se2, "between_error", se2.unwrapped_between_error):
        ne = L.NormalEquations(graph, (0,))
        assert ne._lesson is None
        e = ne.residuals(x)
        _, g, F = ne.assemble(x)
        _, g_loop, F_loop = L.normal_equations_loop(graph, x)
    np.testing.assert_array_equal(e, se2.unwrapped_between_error(x[graph.i], x[graph.j], graph.z))
    np.testing.assert_allclose(g, g_loop, rtol=1e-11, atol=1e-12 * np.abs(g_loop).max())
    assert F == pytest.approx(F_loop, rel=1e-12)
    assert L.NormalEquations(graph, (0,))._lesson is not None
