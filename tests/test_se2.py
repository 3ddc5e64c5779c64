"""Tests of posegraph_lesson.core.se2 against independent oracles.

Oracles: 3x3 homogeneous matrices multiplied and inverted by NumPy (the group laws, the predicted
relative pose and the lesson's error, which is the pose ``z^-1 (x_i^-1 x_j)`` in (x, y, theta)
coordinates), and central finite differences for the Jacobians.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from posegraph_lesson import se2

PI = math.pi
SETTINGS = settings(max_examples=150, deadline=None, derandomize=True)

coord = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
# Headings well outside (-pi, pi]: every function must accept and wrap them.
angle = st.floats(-4.0 * PI, 4.0 * PI, allow_nan=False, allow_infinity=False)
pose = st.tuples(coord, coord, angle).map(np.array)


def angle_diff(a, b):
    """Difference of two angles on the circle, in (-pi, pi]."""
    return se2.wrap(np.asarray(a) - np.asarray(b))


def assert_same_pose(p, q, atol=1e-9):
    """Poses equal: positions to ``atol``, headings equal modulo 2 pi."""
    p, q = np.asarray(p), np.asarray(q)
    np.testing.assert_allclose(p[..., :2], q[..., :2], atol=atol, rtol=1e-12)
    np.testing.assert_allclose(angle_diff(p[..., 2], q[..., 2]), 0.0, atol=atol)


def random_poses(rng, m, scale=10.0):
    return np.c_[rng.uniform(-scale, scale, (m, 2)), rng.uniform(-PI, PI, m)]


def matrix_error(xi, xj, z):
    """Oracle for the lesson's e_ij: the pose ``Z^-1 X_i^-1 X_j`` from NumPy's matrix inverse."""
    Ti, Tj, Tz = se2.to_matrix(xi), se2.to_matrix(xj), se2.to_matrix(z)
    E = np.linalg.inv(Tz) @ np.linalg.inv(Ti) @ Tj
    return np.concatenate([E[..., :2, 2], np.arctan2(E[..., 1, 0], E[..., 0, 0])[..., None]], axis=-1)


# --------------------------------------------------------------------------------------------------
# wrap
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "a, expected",
    [
        (0.0, 0.0),
        (-0.0, 0.0),
        (PI, PI),
        (-PI, PI),  # the closed end is +pi
        (3 * PI, PI),
        (-3 * PI, PI),
        (2 * PI, 0.0),
        (-2 * PI, 0.0),
        (4 * PI, 0.0),
        (PI / 2 + 2 * PI, PI / 2),
        (-PI / 2 - 6 * PI, -PI / 2),
        (101 * PI, PI),
        (-101 * PI, PI),
    ],
)
def test_wrap_special_values(a, expected):
    w = float(se2.wrap(a))
    assert -PI < w <= PI
    assert abs(angle_diff(w, expected)) < 1e-12
    # The two ends of the seam map to +pi, never to -pi (101 * PI in floating point is not exactly
    # an odd multiple of pi: it may land just inside -pi, which is correct).
    if abs(abs(expected) - PI) < 1e-12 and abs(a) < 10:
        assert w > 0


def test_wrap_just_beyond_the_seam():
    """One ulp above +pi (or below -pi): the result must stay inside (-pi, pi]."""
    above = np.nextafter(PI, 4.0)
    below = np.nextafter(-PI, -4.0)
    inside = np.nextafter(-PI, 0.0)
    for a in (above, below, inside, np.nextafter(3 * PI, 10.0), np.nextafter(-3 * PI, -10.0)):
        w = float(se2.wrap(a))
        assert -PI < w <= PI, (a, w)
        assert abs(angle_diff(w, a)) < 1e-14


def test_wrap_is_identity_inside_the_range():
    a = np.r_[np.linspace(-PI, PI, 1001)[1:], np.nextafter(-PI, 0.0), PI]
    assert np.array_equal(se2.wrap(a), a)


def test_wrap_shapes_and_scalar():
    assert se2.wrap(np.zeros((2, 3, 4))).shape == (2, 3, 4)
    assert np.ndim(se2.wrap(1.0)) == 0
    assert isinstance(float(se2.wrap(7.0)), float)


@SETTINGS
@given(st.floats(-1e6, 1e6, allow_nan=False), st.integers(-50, 50))
def test_wrap_range_and_periodicity(a, k):
    w = se2.wrap(a)
    assert -PI < w <= PI
    # Same angle on the circle; shifting by 2 pi k changes nothing (up to rounding of the shift).
    assert abs(math.sin(w) - math.sin(a)) < 1e-9 and abs(math.cos(w) - math.cos(a)) < 1e-9
    assert abs(angle_diff(se2.wrap(a + 2 * PI * k), w)) < 1e-9


# --------------------------------------------------------------------------------------------------
# rot, to_matrix, from_matrix, compose, inverse
# --------------------------------------------------------------------------------------------------


def test_rot_is_a_rotation():
    th = np.linspace(-7, 7, 29)
    R = se2.rot(th)
    assert R.shape == (29, 2, 2)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(2), R.shape), atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-15)
    np.testing.assert_allclose(se2.rot(PI / 2) @ [1.0, 0.0], [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(se2.rot(PI / 2), se2.S, atol=1e-15)


@SETTINGS
@given(pose, pose, pose)
def test_group_laws(a, b, c):
    identity = np.zeros(3)
    assert_same_pose(se2.compose(se2.compose(a, b), c), se2.compose(a, se2.compose(b, c)), atol=1e-8)
    assert_same_pose(se2.compose(identity, a), a)
    assert_same_pose(se2.compose(a, identity), a)
    assert_same_pose(se2.compose(a, se2.inverse(a)), identity)
    assert_same_pose(se2.compose(se2.inverse(a), a), identity)
    assert_same_pose(se2.inverse(se2.inverse(a)), a)
    # (ab)^-1 = b^-1 a^-1
    assert_same_pose(se2.inverse(se2.compose(a, b)), se2.compose(se2.inverse(b), se2.inverse(a)), atol=1e-8)


@SETTINGS
@given(pose, pose)
def test_matrix_form_matches_compose_and_inverse(a, b):
    Ta, Tb = se2.to_matrix(a), se2.to_matrix(b)
    np.testing.assert_allclose(se2.to_matrix(se2.compose(a, b)), Ta @ Tb, atol=1e-9)
    np.testing.assert_allclose(se2.to_matrix(se2.inverse(a)), np.linalg.inv(Ta), atol=1e-9)
    back = se2.from_matrix(Ta)
    assert_same_pose(back, a)
    assert -PI < back[2] <= PI


def test_matrix_round_trip_vectorized_and_seam():
    rng = np.random.default_rng(0)
    x = random_poses(rng, 50)
    x[:4, 2] = [PI, -PI, 3 * PI, np.nextafter(PI, 4.0)]
    T = se2.to_matrix(x)
    assert T.shape == (50, 3, 3)
    np.testing.assert_array_equal(T[:, 2], np.broadcast_to([0.0, 0.0, 1.0], (50, 3)))
    back = se2.from_matrix(T)
    assert np.all((back[:, 2] > -PI) & (back[:, 2] <= PI))
    assert_same_pose(back, x)
    np.testing.assert_allclose(back[:4, 2], PI, atol=1e-12)


def test_compose_vectorized_equals_one_at_a_time():
    rng = np.random.default_rng(1)
    a, b = random_poses(rng, 20), random_poses(rng, 20)
    stacked = se2.compose(a, b)
    for k in range(20):
        np.testing.assert_array_equal(stacked[k], se2.compose(a[k], b[k]))
    # A single pose broadcasts against a stack.
    np.testing.assert_allclose(se2.compose(a[0], b), se2.compose(np.broadcast_to(a[0], b.shape), b))


# --------------------------------------------------------------------------------------------------
# relative_pose and between_error
# --------------------------------------------------------------------------------------------------


@SETTINGS
@given(pose, pose)
def test_relative_pose_is_inverse_compose(xi, xj):
    zhat = se2.relative_pose(xi, xj)
    assert_same_pose(zhat, se2.compose(se2.inverse(xi), xj), atol=1e-9)
    assert -PI < zhat[2] <= PI
    # x_i (+) z_hat_ij = x_j
    assert_same_pose(se2.compose(xi, zhat), xj, atol=1e-8)


@SETTINGS
@given(pose, pose, pose)
def test_between_error_equals_matrix_oracle(xi, xj, z):
    e = se2.between_error(xi, xj, z)
    ref = matrix_error(xi, xj, z)
    np.testing.assert_allclose(e[:2], ref[:2], atol=1e-8)
    assert abs(angle_diff(e[2], ref[2])) < 1e-9
    assert -PI < e[2] <= PI


@SETTINGS
@given(pose, pose)
def test_between_error_zero_at_truth(xi, xj):
    z = se2.relative_pose(xi, xj)  # a noise-free measurement
    e = se2.between_error(xi, xj, z)
    np.testing.assert_allclose(e[:2], 0.0, atol=1e-9)
    assert abs(angle_diff(e[2], 0.0)) < 1e-12


@SETTINGS
@given(pose, pose, pose, st.integers(0, 2), st.sampled_from([-2, -1, 1, 2]))
def test_between_error_invariant_to_full_turns(xi, xj, z, which, k):
    args = [np.array(xi), np.array(xj), np.array(z)]
    e0 = se2.between_error(*args)
    args[which][2] += 2 * PI * k
    e1 = se2.between_error(*args)
    np.testing.assert_allclose(e1[:2], e0[:2], atol=1e-9)
    assert abs(angle_diff(e1[2], e0[2])) < 1e-9
    assert -PI < e1[2] <= PI


@SETTINGS
@given(pose, pose, pose, pose)
def test_between_error_invariant_under_global_transform(xi, xj, z, T):
    """Proposition 2 of the lesson: a common rigid motion of both poses changes no residual."""
    e0 = se2.between_error(xi, xj, z)
    e1 = se2.between_error(se2.compose(T, xi), se2.compose(T, xj), z)
    np.testing.assert_allclose(e1[:2], e0[:2], atol=1e-8)
    assert abs(angle_diff(e1[2], e0[2])) < 1e-9


def test_between_error_angle_row_wraps_at_the_seam():
    xi = np.array([0.0, 0.0, PI - 0.01])
    xj = np.array([1.0, 0.0, -PI + 0.01])  # 0.02 rad apart across the seam
    e = se2.between_error(xi, xj, np.array([0.0, 0.0, 0.0]))
    assert abs(e[2] - 0.02) < 1e-12


# --------------------------------------------------------------------------------------------------
# Jacobians vs central finite differences
# --------------------------------------------------------------------------------------------------


def central_differences(xi, xj, z, h=1e-6):
    """Oracle: central differences of se2.between_error, angle row of each difference wrapped."""
    A = np.zeros(xi.shape + (3,))
    B = np.zeros(xi.shape + (3,))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        for J, plus, minus in (
            (A, (xi + d, xj, z), (xi - d, xj, z)),
            (B, (xi, xj + d, z), (xi, xj - d, z)),
        ):
            diff = se2.between_error(*plus) - se2.between_error(*minus)
            diff[..., 2] = se2.wrap(diff[..., 2])
            J[..., k] = diff / (2 * h)
    return A, B


def seeded_pairs(m=1000, seed=20240601):
    """m edges: random poses, a quarter with headings within 1e-3 of +-pi, some errors at the seam."""
    rng = np.random.default_rng(seed)
    xi, xj, z = random_poses(rng, m), random_poses(rng, m), random_poses(rng, m, scale=2.0)
    q = m // 4
    near = PI - rng.uniform(0.0, 1e-3, (q, 3))
    sign = rng.choice([-1.0, 1.0], (q, 3))
    xi[:q, 2], xj[:q, 2], z[:q, 2] = (sign * near).T
    # Error angle theta_j - theta_i - dtheta close to +-pi (but not within the FD step of it).
    r = slice(q, 2 * q)
    z[r, 2] = se2.wrap(xj[r, 2] - xi[r, 2] - PI + rng.choice([-1.0, 1.0], q) * rng.uniform(1e-4, 1e-2, q))
    return xi, xj, z


def test_jacobians_match_finite_differences_1000_pairs():
    xi, xj, z = seeded_pairs()
    A, B = se2.between_jacobians(xi, xj, z)
    An, Bn = central_differences(xi, xj, z)
    assert A.shape == B.shape == (1000, 3, 3)
    # Central differences are O(h^2) ~ 1e-12 times third derivatives (positions up to ~20).
    np.testing.assert_allclose(A, An, atol=1e-7, rtol=1e-7)
    np.testing.assert_allclose(B, Bn, atol=1e-7, rtol=1e-7)
    # The errors in the seam set really sit near +-pi, so the wrap in the oracle mattered.
    e = se2.between_error(xi, xj, z)
    assert np.sum(np.abs(e[:, 2]) > PI - 0.011) >= 250


def test_jacobian_structure():
    xi, xj, z = seeded_pairs(50, seed=3)
    A, B = se2.between_jacobians(xi, xj, z)
    np.testing.assert_array_equal(A[:, 2], np.broadcast_to([0.0, 0.0, -1.0], (50, 3)))
    np.testing.assert_array_equal(B[:, 2], np.broadcast_to([0.0, 0.0, 1.0], (50, 3)))
    np.testing.assert_array_equal(B[:, :2, 2], 0.0)
    np.testing.assert_allclose(A[:, :2, :2], -B[:, :2, :2], atol=0)
    # The translation block is the rotation R(dtheta)^T R(theta_i)^T.
    M = B[:, :2, :2]
    np.testing.assert_allclose(M @ np.swapaxes(M, 1, 2), np.broadcast_to(np.eye(2), M.shape), atol=1e-14)


def test_single_edge_and_stack_give_the_same_numbers():
    xi, xj, z = seeded_pairs(40, seed=5)
    e = se2.between_error(xi, xj, z)
    A, B = se2.between_jacobians(xi, xj, z)
    zh = se2.relative_pose(xi, xj)
    for k in range(40):
        np.testing.assert_array_equal(se2.between_error(xi[k], xj[k], z[k]), e[k])
        a1, b1 = se2.between_jacobians(xi[k], xj[k], z[k])
        assert a1.shape == b1.shape == (3, 3)
        np.testing.assert_allclose(a1, A[k], rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(b1, B[k], rtol=1e-14, atol=1e-14)
        np.testing.assert_array_equal(se2.relative_pose(xi[k], xj[k]), zh[k])
    assert se2.between_error(xi[0], xj[0], z[0]).shape == (3,)
    # One pose against a stack broadcasts.
    a0, _ = se2.between_jacobians(xi[0], xj, z)
    assert a0.shape == (40, 3, 3)


# --------------------------------------------------------------------------------------------------
# Bad shapes
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.zeros(2), np.zeros(4), np.zeros((5, 2)), np.zeros((3, 4)), np.float64(1.0)])
@pytest.mark.parametrize(
    "fn",
    [
        lambda p: se2.compose(p, np.zeros(3)),
        lambda p: se2.inverse(p),
        lambda p: se2.to_matrix(p),
        lambda p: se2.relative_pose(np.zeros(3), p),
        lambda p: se2.between_error(np.zeros(3), np.zeros(3), p),
        lambda p: se2.between_jacobians(p, np.zeros(3), np.zeros(3)),
    ],
    ids=["compose", "inverse", "to_matrix", "relative_pose", "between_error", "between_jacobians"],
)
def test_bad_pose_shapes_raise(fn, bad):
    with pytest.raises(ValueError, match=r"3 entries"):
        fn(bad)


@pytest.mark.parametrize(
    "fn",
    [
        lambda a, b: se2.compose(a, b),
        lambda a, b: se2.relative_pose(a, b),
        lambda a, b: se2.between_error(a, b, np.zeros(3)),
        lambda a, b: se2.between_jacobians(a, b, np.zeros(3)),
    ],
    ids=["compose", "relative_pose", "between_error", "between_jacobians"],
)
def test_mismatched_edge_counts_raise(fn):
    with pytest.raises(ValueError, match=r"\(4, 3\).*\(5, 3\).*do not match"):
        fn(np.zeros((4, 3)), np.zeros((5, 3)))


def test_from_matrix_bad_shape():
    with pytest.raises(ValueError, match="3x3"):
        se2.from_matrix(np.eye(2))


def test_unwrapped_between_error_differs_by_whole_turns_only():
    rng = np.random.default_rng(21)
    xi = np.c_[rng.normal(size=(200, 2)), rng.uniform(-np.pi, np.pi, 200)]
    xj = np.c_[rng.normal(size=(200, 2)), rng.uniform(-np.pi, np.pi, 200)]
    z = np.c_[rng.normal(size=(200, 2)), rng.uniform(-np.pi, np.pi, 200)]
    e, raw = se2.between_error(xi, xj, z), se2.unwrapped_between_error(xi, xj, z)
    np.testing.assert_array_equal(raw[:, :2], e[:, :2])
    np.testing.assert_array_equal(raw[:, 2], xj[:, 2] - xi[:, 2] - z[:, 2])
    turns = (raw[:, 2] - e[:, 2]) / (2 * np.pi)
    np.testing.assert_allclose(turns, np.round(turns), atol=1e-12)
    assert np.any(np.round(turns) != 0), "some edges must cross the seam"
    # Across the seam: the truth has zero wrapped error but a 2 pi unwrapped one.
    a = np.array([0.0, 0.0, 3.0])
    b = se2.compose(a, [1.0, 0.0, 0.3])  # heading 3.3 stored as 3.3 - 2 pi
    assert abs(se2.between_error(a, b, [1.0, 0.0, 0.3])[2]) < 1e-12
    assert se2.unwrapped_between_error(a, b, [1.0, 0.0, 0.3])[2] == pytest.approx(-2 * np.pi)


def test_retract_jacobian_rotates_xy_only():
    theta = np.array([0.3, -2.0])
    M = se2.retract_jacobian(theta)
    assert M.shape == (2, 3, 3)
    np.testing.assert_array_equal(M[:, :2, :2], se2.rot(theta))
    np.testing.assert_array_equal(M[:, 2], [[0, 0, 1], [0, 0, 1]])
    np.testing.assert_array_equal(M[:, :2, 2], 0.0)
