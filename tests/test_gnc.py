"""Tests of graduated non-convexity (posegraph_lesson.optimize.gnc) and of switchable constraints as a kernel.

Oracles: finite differences (a surrogate's weight is its derivative), the limits of the TLS surrogate,
SymPy for the elimination of the switch variable, GTSAM's GncOptimizer where installed, and the
least-squares optimum of the graph without its wrong closures.
"""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sy

from posegraph_lesson import peers, robust, synthetic
from posegraph_lesson.optimize.gnc import _kernel, gnc
from posegraph_lesson.optimize.solvers import levenberg_marquardt

RNG = np.random.default_rng(7)


@pytest.mark.parametrize("mu", [1e-3, 0.1, 1.0, 10.0, 1e3])
def test_tls_surrogate_weight_is_its_derivative(mu):
    k = robust.Kernel("gnc_tls", 2.0, mu)
    s = 10.0 ** RNG.uniform(-3, 4, 500)
    lo, hi = mu / (mu + 1) * 4.0, (mu + 1) / mu * 4.0
    s = s[(np.abs(s - lo) > 1e-3 * lo) & (np.abs(s - hi) > 1e-3 * hi)]
    h = 1e-6 * s
    fd = (k.rho(s + h) - k.rho(s - h)) / (2 * h)
    np.testing.assert_allclose(k.weight(s), fd, rtol=1e-5, atol=1e-9)
    # Continuous at both ends of the transition band.
    for edge in (lo, hi):
        np.testing.assert_allclose(k.rho(edge * (1 - 1e-9)), k.rho(edge * (1 + 1e-9)), rtol=1e-6)


def test_tls_surrogate_limits():
    s = np.linspace(0.0, 30.0, 301)
    near_tls = robust.Kernel("gnc_tls", 2.0, 1e8).rho(s)
    np.testing.assert_allclose(near_tls, np.minimum(s, 4.0), atol=1e-3)  # mu -> inf: truncated quadratic
    w_small = robust.Kernel("gnc_tls", 2.0, 1e-4).weight(s[1:])
    assert np.all(w_small > 0) and np.all(w_small < 1)  # mu -> 0: no residual is cut off yet


def test_gnc_gm_surrogate_is_geman_mcclure_at_a_wider_scale():
    s = 10.0 ** RNG.uniform(-2, 3, 50)
    for mu in (1.0, 7.0, 300.0):
        k = _kernel("gm", 11.3, mu)
        np.testing.assert_allclose(k.rho(s), mu * 11.3 * s / (mu * 11.3 + s), rtol=1e-12)


def test_mu_is_only_for_graduated_kernels():
    with pytest.raises(ValueError, match="mu"):
        robust.Kernel("gnc_tls", 1.0)
    with pytest.raises(ValueError, match="mu"):
        robust.Kernel("dcs", 1.0, 2.0)
    with pytest.raises(ValueError, match="unknown GNC loss"):
        gnc(synthetic.lesson_arc()[0], loss="huber")


def test_switch_elimination_gives_geman_mcclure_and_dcs_clips_it():
    """min over s of s^2 chi2 + Phi (1 - s)^2 (Suenderhauf's switch, Black-Rangarajan's outlier process)."""
    s, chi2, phi = sy.symbols("s chi2 Phi", positive=True)
    cost = s**2 * chi2 + phi * (1 - s) ** 2
    s_star = sy.solve(sy.diff(cost, s), s)[0]
    assert sy.simplify(s_star - phi / (phi + chi2)) == 0
    rho = sy.simplify(cost.subs(s, s_star))
    assert sy.simplify(rho - phi * chi2 / (phi + chi2)) == 0  # Geman-McClure with c^2 = Phi
    assert sy.simplify(sy.diff(rho, chi2) - s_star**2) == 0  # the IRLS weight is the switch squared
    # Numerically against the package's kernels, at random chi2 and Phi.
    for p in (0.5, 1.0, 10.0):
        x = 10.0 ** RNG.uniform(-3, 4, 200)
        f_rho, f_s = sy.lambdify((chi2, phi), rho), sy.lambdify((chi2, phi), s_star)
        gm = robust.make_kernel("geman_mcclure", np.sqrt(p))
        np.testing.assert_allclose(gm.rho(x), f_rho(x, p), rtol=1e-12)
        np.testing.assert_allclose(gm.weight(x), f_s(x, p) ** 2, rtol=1e-12)
        # DCS's scale is Agarwal et al.'s 2 s* clipped at 1, its weight that scale squared.
        np.testing.assert_allclose(robust.dcs_scale(x, p), np.minimum(1.0, 2.0 * f_s(x, p)), rtol=1e-12)
        np.testing.assert_allclose(robust.make_kernel("dcs", p).weight(x), np.minimum(1.0, 4.0 * gm.weight(x)),
                                   rtol=1e-12)


@pytest.fixture(scope="module")
def world_with_outliers():
    world, _ = synthetic.manhattan_world(300, seed=4)
    bad, out = synthetic.add_outliers(world, 15, kind="random", seed=1)
    return world, bad, out


@pytest.mark.slow
@pytest.mark.parametrize("loss", ["tls", "gm"])
def test_gnc_rejects_random_closures_on_a_calibrated_world(world_with_outliers, loss):
    world, bad, out = world_with_outliers
    res = gnc(bad, loss=loss)
    ref = levenberg_marquardt(world, init="odometry").poses
    rms = float(np.sqrt(np.mean(np.sum((res.poses[:, :2] - ref[:, :2]) ** 2, axis=1))))
    precision, recall = robust.rejection_scores(res.weights, out)
    assert recall == 1.0 and precision >= 0.6  # TLS cuts a few right closures at the 0.99 quantile
    assert rms < (0.05 if loss == "tls" else 0.3)  # GM keeps a pull on every closure: it ends near, not at
    assert res.method == f"gnc_{loss}"
    assert np.array_equal(res.rejected, bad.is_loop_closure & (res.weights < 0.5))


@pytest.mark.slow
@pytest.mark.skipif(not peers.have_gtsam(), reason="GTSAM not installed")
def test_gnc_tls_rejects_what_gtsams_gnc_rejects(world_with_outliers):
    world, bad, out = world_with_outliers
    gtsam = peers.gtsam_module()
    fg, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    x0 = synthetic.odometry_chain(bad.z[: bad.n_poses - 1])
    for k, p in enumerate(x0.tolist()):
        values.insert(k, gtsam.Pose2(*p))
    for m in range(bad.n_edges):
        noise = gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(bad.info[m]))
        fg.add(gtsam.BetweenFactorPose2(int(bad.i[m]), int(bad.j[m]), gtsam.Pose2(*bad.z[m].tolist()), noise))
    fg.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*x0[0].tolist()), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
    params = gtsam.GncLMParams()
    params.setLossType(gtsam.GncLossType.TLS)
    params.setKnownInliers(np.flatnonzero(~bad.is_loop_closure).tolist() + [bad.n_edges])
    opt = gtsam.GncLMOptimizer(fg, values, params)
    opt.setInlierCostThresholdsAtProbability(0.99)
    opt.optimize()
    gt_rejected = np.asarray(opt.getWeights())[: bad.n_edges] < 0.5
    ours = gnc(bad, loss="tls").rejected
    assert np.array_equal(gt_rejected[out], ours[out])  # both reject every wrong closure
    assert np.count_nonzero(gt_rejected != ours) <= 3  # and differ on at most a few right ones
