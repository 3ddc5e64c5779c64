"""SymPy Jacobians, the SE(2) log-map error and finite differences (posegraph_lesson.teach.symbolic)."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp

from posegraph_lesson import se2, symbolic
from posegraph_lesson.core.se2 import exp as expmap
from posegraph_lesson.core.se2 import log as logmap
from posegraph_lesson.core.se2 import log_alpha as alpha_np
from posegraph_lesson.core.se2 import log_alpha_prime as alpha_prime_np
from posegraph_lesson.core.se2 import logmap_error, logmap_jacobians
from posegraph_lesson.teach.symbolic import finite_difference_jacobians, lambdify_jacobians

N_PAIRS = 1000


@pytest.fixture(scope="module")
def pairs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1000 seeded edges (xi, xj, z); headings over [-pi, pi] including the seam."""
    rng = np.random.default_rng(20240611)
    xi = np.column_stack([rng.uniform(-10, 10, (N_PAIRS, 2)), rng.uniform(-np.pi, np.pi, N_PAIRS)])
    xj = np.column_stack([rng.uniform(-10, 10, (N_PAIRS, 2)), rng.uniform(-np.pi, np.pi, N_PAIRS)])
    z = np.column_stack([rng.uniform(-3, 3, (N_PAIRS, 2)), rng.uniform(-np.pi, np.pi, N_PAIRS)])
    near = [np.pi - 1e-9, -np.pi + 1e-9, np.pi, -np.pi, 0.0]
    for k, a in enumerate(near):
        xi[10 * k : 10 * k + 10, 2] = a
        xj[100 + 10 * k : 110 + 10 * k, 2] = a
        z[200 + 10 * k : 210 + 10 * k, 2] = a
    xi[300:310, 2], xj[300:310, 2] = np.pi - 1e-9, -np.pi + 1e-9  # relative angle across the seam
    return xi, xj, z


def _edges_with_error(E: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random xi, z and the xj that makes the lesson error pose z^-1 (xi^-1 xj) equal ``E``."""
    m = len(E)
    xi = np.column_stack([rng.uniform(-5, 5, (m, 2)), rng.uniform(-np.pi, np.pi, m)])
    z = np.column_stack([rng.uniform(-2, 2, (m, 2)), rng.uniform(-np.pi, np.pi, m)])
    xj = se2.compose(se2.compose(xi, z), E)
    return xi, xj, z


@pytest.fixture(scope="module")
def logmap_edges() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edges whose relative angle phi is 0, tiny (~1e-8), small, near LOG_SERIES_ANGLE and large (|phi| < 3)."""
    rng = np.random.default_rng(99)
    phis = np.concatenate(
        [
            [0.0, 1e-8, -1e-8, 3e-8, 1e-12, -1e-5, 1e-3, -1e-3],
            se2.LOG_SERIES_ANGLE * np.array([1 - 1e-9, 1 + 1e-9, -1 + 1e-9, -1 - 1e-9]),
            rng.uniform(-1e-6, 1e-6, 50),
            rng.uniform(-3.0, 3.0, 400),
        ]
    )
    E = np.column_stack([rng.uniform(-2, 2, (len(phis), 2)), phis])
    return _edges_with_error(E, rng)


# ----------------------------------------------------------------------------- lesson error


def test_lesson_error_expr_matches_se2(pairs):
    xi, xj, z = pairs
    f = sp.lambdify(symbolic.EDGE_ARGS, list(symbolic.lesson_error_expr()), "numpy")
    e = np.column_stack([np.broadcast_to(v, (N_PAIRS,)) for v in f(*np.column_stack([xi, xj, z]).T)])
    e[:, 2] = se2.wrap(e[:, 2])
    ref = se2.between_error(xi, xj, z)
    np.testing.assert_allclose(e[:, :2], ref[:, :2], atol=1e-12)
    np.testing.assert_allclose(se2.wrap(e[:, 2] - ref[:, 2]), 0.0, atol=1e-12)


def test_sympy_jacobians_equal_se2(pairs):
    A, B = lambdify_jacobians()(*pairs)
    A0, B0 = se2.between_jacobians(*pairs)
    assert A.shape == B.shape == (N_PAIRS, 3, 3)
    np.testing.assert_allclose(A, A0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(B, B0, rtol=0, atol=1e-12)


def test_finite_differences_equal_both(pairs):
    Af, Bf = finite_difference_jacobians(se2.between_error, *pairs)
    for A, B in (lambdify_jacobians()(*pairs), se2.between_jacobians(*pairs)):
        np.testing.assert_allclose(Af, A, rtol=0, atol=1e-6)
        np.testing.assert_allclose(Bf, B, rtol=0, atol=1e-6)


def test_symbolic_jacobian_structure():
    A, B = symbolic.lesson_jacobians_expr()
    th = symbolic.theta_i + symbolic.dtheta
    assert A[2, :] == sp.ImmutableMatrix([[0, 0, -1]])
    assert B[2, :] == sp.ImmutableMatrix([[0, 0, 1]])
    assert B[0, 2] == 0 and B[1, 2] == 0
    assert sp.simplify(B[:2, :2] - symbolic.rot_expr(th).T) == sp.zeros(2, 2)
    assert sp.simplify(A[:2, :2] + B[:2, :2]) == sp.zeros(2, 2)
    # The unsimplified derivative (the Mathematica D[...] before // Simplify) is the same matrix.
    raw = sp.Matrix(symbolic.lesson_error_expr()).jacobian(symbolic.XI)
    assert sp.simplify(sp.expand_trig(raw - A)) == sp.zeros(3, 3)


def test_latex_jacobians():
    a_tex, b_tex = symbolic.latex_jacobians()
    for tex in (a_tex, b_tex):
        assert tex.startswith(r"\left[\begin{matrix}") and r"\cos" in tex and r"\sin" in tex
    assert r"\theta_{i}" in a_tex and r"\Delta_{\theta}" in a_tex


def test_lambdified_shapes_and_broadcasting(pairs):
    xi, xj, z = pairs
    f = lambdify_jacobians()
    A1, B1 = f(xi[3], xj[3], z[3])
    assert A1.shape == B1.shape == (3, 3)
    A, B = f(xi[3], xj[:7], z[3])
    assert A.shape == B.shape == (7, 3, 3)
    A0, B0 = se2.between_jacobians(np.broadcast_to(xi[3], (7, 3)), xj[:7], np.broadcast_to(z[3], (7, 3)))
    np.testing.assert_allclose(A, A0, atol=1e-12)
    np.testing.assert_allclose(B, B0, atol=1e-12)
    assert f is lambdify_jacobians()  # cached


# ----------------------------------------------------------------------------- log-map: symbolic


def test_v_inverse_is_alpha_form():
    phi = symbolic.phi
    Vi = symbolic.se2_v_inverse_expr()
    S = sp.Matrix([[0, -1], [1, 0]])
    expected = symbolic.alpha.closed_form(phi) * sp.eye(2) - phi / 2 * S
    assert sp.simplify(Vi - expected) == sp.zeros(2, 2)


def test_alpha_series_and_derivative():
    phi = symbolic.phi
    series = sp.series(phi / 2 * sp.cot(phi / 2), phi, 0, 2 * len(se2.ALPHA_SERIES)).removeO()
    coeffs = [float(series.coeff(phi, 2 * k)) for k in range(len(se2.ALPHA_SERIES))]
    np.testing.assert_allclose(coeffs, se2.ALPHA_SERIES, rtol=1e-15)
    assert sp.diff(symbolic.alpha(phi), phi) == symbolic.alpha_prime(phi)
    assert symbolic.alpha(0) == 1 and symbolic.alpha_prime(0) == 0
    d = sp.diff(symbolic.alpha.closed_form(phi), phi) - symbolic.alpha_prime.closed_form(phi)
    for v in (0.3, 1.0, -2.5, 3.1):
        assert abs(float(d.subs(phi, v))) < 1e-13


def test_alpha_numeric_against_high_precision():
    phi = symbolic.phi
    a_expr = symbolic.alpha.closed_form(phi)
    ap_expr = symbolic.alpha_prime.closed_form(phi)
    pts = [1e-9, 1e-5, 1e-3, 0.05, 0.0999999, 0.1, 0.1000001, 0.7, -1.3, 2.9, np.pi]
    a_ref = [float(a_expr.evalf(40, subs={phi: sp.Float(p, 40)})) for p in pts]
    ap_ref = [float(ap_expr.evalf(40, subs={phi: sp.Float(p, 40)})) for p in pts]
    np.testing.assert_allclose(alpha_np(pts), a_ref, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(alpha_prime_np(pts), ap_ref, rtol=1e-11, atol=1e-15)
    assert alpha_np(0.0) == 1.0 and alpha_prime_np(0.0) == 0.0


def test_logmap_matches_gtsam_formula_and_sympy():
    rng = np.random.default_rng(5)
    p = np.column_stack([rng.uniform(-3, 3, (500, 2)), rng.uniform(-3.1, 3.1, 500)])
    # GTSAM Pose2::Logmap: v = w / ((c - 1)^2 + s^2) * R(pi/2) (R^T t - t)
    w = p[:, 2]
    c, s = np.cos(w), np.sin(w)
    q = np.einsum("mji,mj->mi", se2.rot(w), p[:, :2]) - p[:, :2]
    v = (w / ((c - 1) ** 2 + s**2))[:, None] * np.column_stack([-q[:, 1], q[:, 0]])
    np.testing.assert_allclose(logmap(p), np.column_stack([v, w]), atol=1e-12)
    f = sp.lambdify((symbolic.p_x, symbolic.p_y, symbolic.phi),
                    list(symbolic.se2_log_expr(symbolic.p_x, symbolic.p_y, symbolic.phi)), "numpy")
    np.testing.assert_allclose(np.column_stack(f(*p.T)), logmap(p), atol=1e-12)


def test_logmap_error_expr_forms_agree_with_numeric(logmap_edges):
    xi, xj, z = logmap_edges
    xj = xj.copy()
    xj[:, 2] = xi[:, 2] + z[:, 2] + se2.between_error(xi, xj, z)[:, 2]  # no wrap in the expressions
    keep = np.abs(se2.between_error(xi, xj, z)[:, 2]) > 1e-3  # the closed form is 0/0 at phi = 0
    args = np.column_stack([xi, xj, z])[keep].T
    ref = logmap_error(xi, xj, z)[keep]
    closed = symbolic.logmap_error_expr()
    via_alpha = symbolic.explicit(symbolic.logmap_error_expr(use_alpha=True))
    assert not via_alpha.has(symbolic.alpha, symbolic.alpha_prime)
    for expr in (closed, via_alpha):
        f = sp.lambdify(symbolic.EDGE_ARGS, list(expr), "numpy")
        np.testing.assert_allclose(np.column_stack(f(*args)), ref, atol=1e-10)


# ----------------------------------------------------------------------------- log-map: numeric


def test_logmap_expmap_round_trip():
    rng = np.random.default_rng(11)
    w = np.concatenate([[0.0, 1e-12, -1e-9, 1e-8, 1e-4, -1e-4, 0.1, np.pi - 1e-6, -np.pi + 1e-6],
                        rng.uniform(-np.pi, np.pi, 300)])
    v = np.column_stack([rng.uniform(-4, 4, (len(w), 2)), w])
    np.testing.assert_allclose(logmap(expmap(v)), v, rtol=0, atol=1e-12)
    poses = np.column_stack([rng.uniform(-4, 4, (len(w), 2)), w])
    back = expmap(logmap(poses))
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-12)
    np.testing.assert_allclose(se2.wrap(back[:, 2] - poses[:, 2]), 0.0, atol=1e-12)
    # pure translations are their own logarithm; one pose in, one pose out
    np.testing.assert_array_equal(logmap(np.array([1.5, -2.0, 0.0])), [1.5, -2.0, 0.0])


def test_logmap_error_is_log_of_relative_error(pairs):
    xi, xj, z = pairs
    E = se2.compose(se2.inverse(z), se2.relative_pose(xi, xj))
    ref = logmap(E)
    got = logmap_error(xi, xj, z)
    np.testing.assert_allclose(got[:, 2], se2.between_error(xi, xj, z)[:, 2], atol=1e-15)
    ok = np.abs(np.abs(got[:, 2]) - np.pi) > 1e-6  # Log jumps across the seam phi = +-pi
    np.testing.assert_allclose(got[ok], ref[ok], atol=1e-10)


def test_logmap_jacobians_vs_finite_differences(logmap_edges):
    A, B = logmap_jacobians(*logmap_edges)
    Af, Bf = finite_difference_jacobians(logmap_error, *logmap_edges)
    assert A.shape == B.shape == (len(logmap_edges[0]), 3, 3)
    np.testing.assert_allclose(A, Af, rtol=0, atol=1e-6)
    np.testing.assert_allclose(B, Bf, rtol=0, atol=1e-6)
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(B))


def test_logmap_jacobians_vs_direct_symbolic_derivative(logmap_edges):
    """The chain-rule evaluation equals SymPy's derivative of the whole log-map error expression."""
    xi, xj, z = logmap_edges
    JA, JB = symbolic.logmap_jacobians_expr()
    f = sp.lambdify(symbolic.EDGE_ARGS, list(JA) + list(JB), [symbolic._ALPHA_MODULES[0], "numpy"])
    # the expression has no wrap: give it angles for which theta_j - theta_i - dtheta is already wrapped
    xj = xj.copy()
    xj[:, 2] = xi[:, 2] + z[:, 2] + se2.between_error(xi, xj, z)[:, 2]
    m = len(xi)
    vals = f(*np.column_stack([xi, xj, z]).T)
    J = np.stack([np.broadcast_to(np.asarray(v, float), (m,)) for v in vals], -1).reshape(m, 2, 3, 3)
    A, B = logmap_jacobians(xi, xj, z)
    np.testing.assert_allclose(J[:, 0], A, atol=1e-12)
    np.testing.assert_allclose(J[:, 1], B, atol=1e-12)


def test_numeric_logmap_jacobians_equal_the_lambdified_sympy_chain_rule(pairs):
    """se2.logmap_jacobians (NumPy, no SymPy) against the SymPy chain rule, lambdified, on 1000 edges."""
    A, B = logmap_jacobians(*pairs)
    As, Bs = symbolic.lambdify_logmap_jacobians()(*pairs)
    np.testing.assert_allclose(A, As, rtol=0, atol=1e-12)
    np.testing.assert_allclose(B, Bs, rtol=0, atol=1e-12)


def test_logmap_jacobians_at_zero_error_equal_lesson(pairs):
    """At E = identity, dLog/dE = I: both error definitions share their Jacobians."""
    xi, _, z = pairs
    xj = se2.compose(xi, z)
    A, B = logmap_jacobians(xi, xj, z)
    A0, B0 = se2.between_jacobians(xi, xj, z)
    np.testing.assert_allclose(A, A0, atol=1e-12)
    np.testing.assert_allclose(B, B0, atol=1e-12)


def test_logmap_and_lesson_error_agree_to_first_order():
    rng = np.random.default_rng(3)
    direction = rng.normal(size=(200, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    ratios = []
    for scale in (1e-1, 1e-2, 1e-3, 1e-4):
        edges = _edges_with_error(scale * direction, rng)
        diff = np.linalg.norm(logmap_error(*edges) - se2.between_error(*edges), axis=1)
        e2 = np.linalg.norm(se2.between_error(*edges), axis=1) ** 2
        ratios.append(np.max(diff / e2))
        assert np.max(diff) <= 0.51 * scale**2 + 1e-12  # |phi/2 S t| + O(phi^2 |t|) <= |e|^2 / 2
    assert max(ratios) < 0.51 and ratios[-1] > 0.05  # genuinely second order, not zero
    # large errors: the two definitions differ at order 1
    big = _edges_with_error(np.array([[1.0, 0.5, 2.0], [-2.0, 1.0, -2.5]]), rng)
    diff = np.linalg.norm(logmap_error(*big) - se2.between_error(*big), axis=1)
    assert np.all(diff > 0.5)


def test_finite_difference_wraps_angle_row():
    xi = np.array([[0.0, 0.0, 0.0]])
    xj = np.array([[1.0, 2.0, np.pi - 1e-9]])  # error angle sits on the seam
    z = np.zeros((1, 3))
    A, B = finite_difference_jacobians(se2.between_error, xi, xj, z)
    A0, B0 = se2.between_jacobians(xi, xj, z)
    np.testing.assert_allclose(A, A0, atol=1e-6)
    np.testing.assert_allclose(B, B0, atol=1e-6)
