"""Ours against GTSAM and g2o (the optional ``peers`` extra; skipped when they are not importable)."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from conftest import needs_data

from posegraph_lesson import covariance as cv
from posegraph_lesson import datasets, linearize, peers, se2, solvers
from posegraph_lesson.core.datasets import OPTIMA

needs_gtsam = pytest.mark.skipif(not peers.have_gtsam(), reason=peers.status()["gtsam"])
needs_g2o = pytest.mark.skipif(not peers.have_g2o(), reason=peers.status()["g2o"])

#: Agreement asked of the optimized poses (metres, radians).
POSE_TOL = 1e-5
#: Our solvers run to the same tight tolerance as the peers.
TIGHT = peers.TIGHT


@functools.cache
def _graph(name):
    return datasets.load(name)


@functools.cache
def _ours(name, error):
    res = solvers.gauss_newton(_graph(name), error=error, **TIGHT)
    assert res.converged
    return res


@functools.cache
def _gtsam(name, tight=True, exact_jacobians=False):
    return peers.gtsam_optimize(_graph(name), tight=tight, exact_jacobians=exact_jacobians)


@functools.cache
def _g2o(name, tight=True):
    return peers.g2o_optimize(_graph(name), tight=tight)


def _edges(n, seed, angle_scale=0.8):
    rng = np.random.default_rng(seed)
    xi = rng.normal(size=(n, 3)) * [2.0, 2.0, 1.5]
    xj = rng.normal(size=(n, 3)) * [2.0, 2.0, 1.5]
    z = rng.normal(size=(n, 3)) * [1.0, 1.0, angle_scale]
    return xi, xj, z


def test_status_names_what_to_install():
    st = peers.status()
    assert set(st) == {"gtsam", "g2o"}
    for name, text in st.items():
        available = peers.have_gtsam() if name == "gtsam" else peers.have_g2o()
        assert available or "pip install" in text


def test_pose_difference():
    a = np.array([[0.0, 0.0, np.pi - 1e-3], [1.0, 1.0, 0.0]])
    b = np.array([[3e-3, 4e-3, -np.pi + 1e-3], [1.0, 1.0, 0.0]])
    dpos, dth = peers.pose_difference(a, b)
    assert dpos == pytest.approx(5e-3) and dth == pytest.approx(2e-3)
    with pytest.raises(ValueError, match="shapes"):
        peers.pose_difference(a, b[:1])


# ----------------------------------------------------------------------------- GTSAM's definitions


@needs_gtsam
def test_gtsam_pose2_chart_is_exp_log():
    gtsam = peers.gtsam_module()
    rng = np.random.default_rng(1)
    for v in rng.normal(size=(20, 3)) * [1.0, 1.0, 1.0]:
        p = gtsam.Pose2(*v.tolist())
        np.testing.assert_allclose(gtsam.Pose2().localCoordinates(p), gtsam.Pose2.Logmap(p), atol=1e-14)
        np.testing.assert_allclose(se2.log(v), gtsam.Pose2.Logmap(p), atol=1e-12)
        r, e = gtsam.Pose2().retract(v), gtsam.Pose2.Expmap(v)
        np.testing.assert_allclose([r.x(), r.y(), r.theta()], [e.x(), e.y(), e.theta()], atol=1e-14)
        np.testing.assert_allclose([e.x(), e.y(), e.theta()], se2.exp(v), atol=1e-12)


@needs_gtsam
def test_gtsam_between_factor_is_the_logmap_error():
    gtsam = peers.gtsam_module()
    xi, xj, z = _edges(40, 2)
    ours = se2.logmap_error(xi, xj, z)
    lesson = se2.between_error(xi, xj, z)
    A, B = se2.logmap_jacobians(xi, xj, z)
    E = se2.between_error(xi, xj, z)
    for m in range(len(z)):
        f = gtsam.BetweenFactorPose2(1, 2, gtsam.Pose2(*z[m].tolist()), gtsam.noiseModel.Unit.Create(3))
        vals = gtsam.Values()
        vals.insert(1, gtsam.Pose2(*xi[m].tolist()))
        vals.insert(2, gtsam.Pose2(*xj[m].tolist()))
        e = f.unwhitenedError(vals)
        np.testing.assert_allclose(e, ours[m], atol=1e-12)
        if abs(E[m, 2]) > 0.05:
            assert np.abs(e - lesson[m]).max() > 1e-4  # it is not the lesson's error
        if abs(E[m, 2]) > 1e-2:  # away from GTSAM's small-angle trouble
            J, _ = f.linearize(vals).jacobian()  # unit noise: J is the raw Jacobian [H1 H2]
            ours_local = np.hstack([A[m] @ se2.retract_jacobian(xi[m, 2]), B[m] @ se2.retract_jacobian(xj[m, 2])])
            np.testing.assert_allclose(J, ours_local, atol=1e-9)


@needs_gtsam
def test_gtsam_retract_first_order_map_is_rotation():
    gtsam = peers.gtsam_module()
    h = 1e-6
    for x in ([0.3, -1.0, 0.0], [2.0, 1.0, 2.5], [-1.0, 0.5, -3.1]):
        p = gtsam.Pose2(*x)
        J = np.zeros((3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            a, b = p.retract(d), p.retract(-d)
            diff = np.array([a.x() - b.x(), a.y() - b.y(), se2.wrap(a.theta() - b.theta())])
            J[:, k] = diff / (2 * h)
        np.testing.assert_allclose(J, se2.retract_jacobian(x[2]), atol=1e-9)


@needs_gtsam
def test_gtsam_logmap_derivative_is_inaccurate_at_small_angles():
    """The caveat stated in posegraph_lesson.teach.symbolic: ours is exact, GTSAM 4.3's is not."""
    gtsam = peers.gtsam_module()
    t = (1.0, 0.5)
    gaps = {}
    for phi in (1e-1, 3e-5):
        E = np.array([t[0], t[1], phi])
        # our dLog/dE (global) times dE/dxi for E Exp(xi): the right-perturbation derivative of Log
        xi, xj, z = np.zeros(3), E, np.zeros(3)
        _, B = se2.logmap_jacobians(xi, xj, z)
        ours = B @ se2.retract_jacobian(phi)
        gaps[phi] = np.abs(gtsam.Pose2.LogmapDerivative(gtsam.Pose2(*E.tolist())) - ours).max()
        fd = np.zeros((3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = 1e-6
            fd[:, k] = (se2.log(se2.compose(E, se2.exp(d)))
                        - se2.log(se2.compose(E, se2.exp(-d)))) / 2e-6
        np.testing.assert_allclose(ours, fd, atol=1e-8)
    assert gaps[1e-1] < 1e-12
    assert gaps[3e-5] > 1e-4


# ----------------------------------------------------------------------------- optimized poses


@needs_gtsam
@needs_data
@pytest.mark.parametrize("name", ["m3500", "csail"])
def test_logmap_optimum_equals_gtsam(name):
    ours, theirs = _ours(name, "logmap"), _gtsam(name)
    dpos, dth = peers.pose_difference(theirs.poses, ours.poses)
    assert dpos < POSE_TOL and dth < POSE_TOL
    assert theirs.cost == pytest.approx(ours.cost, rel=1e-9)
    # the tolerance tells the two errors apart: the lesson's optimum is further away
    # (CSAIL: about 1 cm and 2 mrad; M3500, whose residuals are small: about 2e-5 m)
    other = peers.pose_difference(_ours(name, "lesson").poses, ours.poses)
    assert other[0] > max(POSE_TOL, 2 * dpos)


@needs_gtsam
@needs_data
def test_ring_gtsam_needs_exact_jacobians():
    """On ring GTSAM's own factor stops ~1e-4 m away; with exact Jacobians its LM lands on ours."""
    ours = _ours("ring", "logmap")
    own = _gtsam("ring")
    exact = _gtsam("ring", exact_jacobians=True)
    assert max(peers.pose_difference(exact.poses, ours.poses)) < POSE_TOL
    assert peers.pose_difference(own.poses, ours.poses)[0] > 1e-5
    # our optimum is the better minimizer of GTSAM's own objective
    g = _graph("ring")
    fg, vals = peers.gtsam_problem(g, ours.poses)
    assert peers.gtsam_edge_cost(fg, vals, g.n_edges) == pytest.approx(ours.cost, rel=1e-12)
    assert own.cost > ours.cost + 1e-9
    # GTSAM's LM started at our optimum finds nothing better and stays there
    restarted = peers.gtsam_optimize(g, ours.poses)
    assert max(peers.pose_difference(restarted.poses, ours.poses)) < 1e-9


@needs_gtsam
@needs_data
def test_gtsam_defaults_stop_millimetres_short_on_ring():
    ours = _ours("ring", "logmap")
    default = _gtsam("ring", tight=False)
    dpos, _ = peers.pose_difference(default.poses, ours.poses)
    assert 1e-4 < dpos < 1e-2


@needs_g2o
@needs_data
@pytest.mark.parametrize("name", sorted(set(OPTIMA) - {"m3500", "csail", "ring"}))
def test_every_best_known_optimum_is_confirmed_by_g2o(name):
    """The table of optima on the dataset registry: g2o's Gauss-Newton reaches each value (six decimals)."""
    assert _g2o(name).cost == pytest.approx(OPTIMA[name], abs=1e-5)


@needs_g2o
@needs_data
@pytest.mark.parametrize("name", ["m3500", "csail", "ring"])
def test_lesson_optimum_equals_g2o(name):
    ours, theirs = _ours(name, "lesson"), _g2o(name)
    dpos, dth = peers.pose_difference(theirs.poses, ours.poses)
    assert dpos < POSE_TOL and dth < POSE_TOL
    assert theirs.cost == pytest.approx(ours.cost, rel=1e-9)
    assert theirs.cost == pytest.approx(OPTIMA[name], abs=1e-5)


@needs_g2o
@needs_data
def test_g2o_chi2_is_the_lesson_cost():
    g = _graph("csail")
    zero = peers.g2o_optimize(g, tight=False, iterations=0)
    assert zero.cost == pytest.approx(linearize.cost(g), rel=1e-12)
    np.testing.assert_array_equal(zero.poses, g.poses)


# ----------------------------------------------------------------------------- marginals


@needs_gtsam
@needs_data
def test_marginals_agree_with_gtsam_on_m3500():
    g = _graph("m3500")
    x = _ours("m3500", "logmap").poses
    rows = np.unique(np.concatenate([np.arange(1, g.n_poses, 35), [g.n_poses - 1]]))
    sigma = 1e-2
    theirs = peers.gtsam_marginals(g, x, rows, prior_sigma=sigma)
    ours = cv.marginal_covariances(g, x, poses_wanted=rows, gauge="prior", prior_info=np.eye(3) / sigma**2,
                                   error="logmap")
    local = cv.to_pose_frame(ours, x[rows, 2])
    rel = np.linalg.norm(local - theirs, axis=(1, 2)) / np.linalg.norm(theirs, axis=(1, 2))
    assert rel.max() < 0.01
    # unrotated (global) blocks do not agree: the frames differ
    rel_global = np.linalg.norm(ours - theirs, axis=(1, 2)) / np.linalg.norm(theirs, axis=(1, 2))
    assert rel_global.max() > 0.1


# ----------------------------------------------------------------------------- INTEL


@needs_gtsam
@needs_data
def test_gtsam_finds_intel_indeterminate_where_gauss_newton_converges():
    g = _graph("intel")
    with pytest.raises(RuntimeError, match="Indeterminate linear system detected while working near variable\\s+160"):
        peers.gtsam_gauss_newton(g)
    lm = peers.gtsam_optimize(g, tight=False)
    assert lm.iterations == 0  # LM gives up silently at the start
    assert lm.cost == pytest.approx(linearize.cost(g, error="logmap"), rel=1e-9)
    ours = solvers.gauss_newton(g, error="logmap")
    assert ours.converged and ours.cost < 216.0
    w = np.linalg.eigvalsh(g.info)
    ratio = w[:, -1] / w[:, 0]
    worst = int(np.argmax(ratio))
    assert ratio[worst] > 1e10 and (ratio > 1e8).sum() == 1  # one Omega, numerically rank-deficient
    assert (int(g.i[worst]), int(g.j[worst])) == (160, 161)  # GTSAM: "... near variable 160"
    repaired = g.copy()
    repaired.info[worst] = np.diag([w[worst, 0], w[worst, 0], g.info[worst, 2, 2]])
    peers.gtsam_gauss_newton(repaired)  # that one edge was the trouble: no exception now
