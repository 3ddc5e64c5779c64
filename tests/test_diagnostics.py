"""Tests of posegraph_lesson.analysis.diagnostics: per-edge chi2, degrees of freedom, the global chi-square test.

Oracles: the rank of the stacked Jacobian (degrees of freedom = residuals - rank), Monte Carlo draws
of synthetic worlds whose noise is exactly the information's, and SciPy's chi-square quantiles.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import needs_data

from posegraph_lesson import datasets, diagnostics, plotting, synthetic
from posegraph_lesson import linearize as L
from posegraph_lesson.core.datasets import OPTIMA
from posegraph_lesson.core.graph import PoseGraph
from posegraph_lesson.optimize.solvers import levenberg_marquardt


def test_edge_chi2_is_e_omega_e_edge_by_edge():
    g, _ = synthetic.manhattan_world(60, seed=1)
    x = g.poses + np.random.default_rng(0).normal(0, 0.1, g.poses.shape)
    c = diagnostics.edge_chi2(g, x)
    e = L.residuals(g, x)
    for k in range(g.n_edges):
        assert c[k] == pytest.approx(float(e[k] @ g.info[k] @ e[k]), rel=1e-12)


def test_threshold_is_the_chi2_quantile():
    assert diagnostics.chi2_threshold() == pytest.approx(7.8147, abs=1e-4)
    assert diagnostics.chi2_threshold(0.99, 1) == pytest.approx(6.6349, abs=1e-4)
    np.testing.assert_array_equal(diagnostics.flag_edges([1.0, 7.8, 7.82, 100.0]), [False, False, True, True])
    with pytest.raises(ValueError, match="confidence"):
        diagnostics.chi2_threshold(1.5)


def stacked_jacobian_rank(graph: PoseGraph, gauge: str, anchors: list[int]) -> tuple[int, int]:
    """Residual count and rank of the whitened Jacobian, the dense independent oracle of the dof."""
    x = graph.poses
    A, B = L.error_model("lesson")[1](x[graph.i], x[graph.j], graph.z)
    rows = []
    for k in range(graph.n_edges):
        r = np.zeros((3, 3 * graph.n_poses))
        r[:, 3 * graph.i[k] : 3 * graph.i[k] + 3] = A[k]
        r[:, 3 * graph.j[k] : 3 * graph.j[k] + 3] = B[k]
        rows.append(r)
    if gauge == "prior":
        for a in anchors:
            r = np.zeros((3, 3 * graph.n_poses))
            r[:, 3 * a : 3 * a + 3] = np.eye(3)
            rows.append(r)
    J = np.vstack(rows)
    if gauge == "anchor":
        keep = np.ones(3 * graph.n_poses, bool)
        for a in anchors:
            keep[3 * a : 3 * a + 3] = False
        J = J[:, keep]
    return J.shape[0], int(np.linalg.matrix_rank(J))


def three_pieces() -> PoseGraph:
    parts = [synthetic.manhattan_world(n, seed=s)[0] for n, s in ((12, 1), (9, 2), (15, 3))]
    off = np.cumsum([0] + [p.n_poses for p in parts])
    return PoseGraph(
        np.vstack([p.poses + [10.0 * k, 0, 0] for k, p in enumerate(parts)]),
        np.concatenate([p.i + o for p, o in zip(parts, off, strict=False)]),
        np.concatenate([p.j + o for p, o in zip(parts, off, strict=False)]),
        np.vstack([p.z for p in parts]), np.vstack([p.info for p in parts]),
    )


@pytest.mark.parametrize(("gauge", "anchors"), [
    ("anchor", [0]), ("prior", [0]), ("anchor", [0, 5]), ("prior", [3, 7]), ("none", [0]),
    ("anchor", [0, 12, 21]), ("prior", [0, 14]), ("anchor", [2, 25]), ("none", [1]),
])
def test_degrees_of_freedom_are_residuals_minus_jacobian_rank(gauge, anchors):
    g = three_pieces()
    rng = np.random.default_rng(len(anchors))
    g = g.with_poses(g.poses + rng.normal(0, 0.1, g.poses.shape))  # a generic linearization point
    n_res, rank = stacked_jacobian_rank(g, gauge, anchors if gauge != "none" else [])
    assert diagnostics.degrees_of_freedom(g, gauge=gauge, anchor=anchors) == n_res - rank


def test_lesson_formula_for_one_anchored_piece():
    g, _ = synthetic.lesson_arc()
    assert diagnostics.degrees_of_freedom(g) == 3 * g.n_edges - 3 * (g.n_poses - 1) == 3
    with pytest.raises(ValueError, match="gauge"):
        diagnostics.degrees_of_freedom(g, gauge="fixed")


def test_global_test_accepts_a_correct_noise_model_and_rejects_scaled_ones():
    """F* of a world whose information is the noise's is chi2(dof); scaling Omega moves it out of the range."""
    ratios = []
    for seed in range(5):
        g, _ = synthetic.manhattan_world(400, seed=seed)
        dof = diagnostics.degrees_of_freedom(g)
        r = levenberg_marquardt(g)
        t = diagnostics.global_test(r.cost, dof)
        ratios.append(t.ratio)
        assert t.lower < t.cost < t.upper or min(t.p_low, t.p_high) > 0.001  # 95% range, allowing an unlucky draw
        for factor, verdict in ((10.0, "too large"), (0.1, "too small")):
            scaled = PoseGraph(g.poses, g.i, g.j, g.z, g.info * factor)
            assert diagnostics.global_test(levenberg_marquardt(scaled).cost, dof).verdict == verdict
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.1)


def test_global_test_fields_and_errors():
    t = diagnostics.global_test(3.0, 3)
    assert t.verdict == "consistent" and t.ratio == 1.0
    assert t.p_low + t.p_high == pytest.approx(1.0)
    assert "degrees of freedom" in t.summary()
    assert diagnostics.global_test(0.01, 3).verdict == "too small"
    assert diagnostics.global_test(30.0, 3).verdict == "too large"
    with pytest.raises(ValueError, match="dof"):
        diagnostics.global_test(1.0, 0)


def test_flags_about_five_percent_of_good_edges_at_the_truth():
    g, truth = synthetic.manhattan_world(3000, seed=0)
    share = diagnostics.flag_edges(diagnostics.edge_chi2(g, truth)).mean()
    assert 0.04 < share < 0.06


@needs_data
def test_m3500_information_is_conservative():
    g = datasets.load("m3500")
    dof = diagnostics.degrees_of_freedom(g)
    assert dof == 5862
    t = diagnostics.global_test(OPTIMA["m3500"], dof)
    assert t.verdict == "too small" and t.ratio < 0.05


def test_edge_chi2_plot_flags_the_outliers():
    g, _ = synthetic.manhattan_world(200, seed=3)
    go, out = synthetic.add_outliers(g, 4, seed=0)
    r = levenberg_marquardt(go)
    c = diagnostics.edge_chi2(go, r.poses)
    ax = plotting.plot_edge_chi2(go, r.poses, c)
    assert len(ax.collections) == 2
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"
    assert f"({int(diagnostics.flag_edges(c).sum())} edges)" in ax.get_legend().get_texts()[0].get_text()
    with pytest.raises(ValueError, match="shape"):
        plotting.plot_edge_chi2(go, r.poses, c[:-1])


def test_degrees_of_freedom_of_a_result_or_problem_use_their_gauge():
    from posegraph_lesson import solvers

    g, _ = synthetic.lesson_arc()
    for gauge in ("anchor", "prior"):
        result = solvers.gauss_newton(g, gauge=gauge, anchor=[0, 5])
        counts = (diagnostics.degrees_of_freedom(result), diagnostics.degrees_of_freedom(result.problem),
                  diagnostics.degrees_of_freedom(g, gauge=gauge, anchor=[0, 5]))
        print(gauge, counts)
        assert len(set(counts)) == 1
    assert diagnostics.degrees_of_freedom(result) != diagnostics.degrees_of_freedom(g, gauge="none")
