"""Tests of posegraph_lesson.core.outliers.add_outliers (also synthetic.add_outliers): wrong loop closures.

Oracles: the odometry composed pose by pose (an independent loop over se2.compose) for the consistent
groups, and the chi-square law of the noise they carry.
"""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_lesson import se2, synthetic


@pytest.fixture(scope="module")
def world():
    return synthetic.manhattan_world(500, seed=2)[0]


@pytest.mark.parametrize("kind", synthetic.OUTLIER_KINDS)
@pytest.mark.parametrize("count", [1, 7, 40])
def test_outliers_are_appended_non_adjacent_closures(world, kind, count):
    g, out = synthetic.add_outliers(world, count, kind=kind, seed=count)
    m = world.n_edges
    assert g.n_edges == m + count and out.shape == (m + count,)
    assert not out[:m].any() and out[m:].all()
    for a in ("i", "j", "z", "info"):
        np.testing.assert_array_equal(getattr(g, a)[:m], getattr(world, a)[:m])
    np.testing.assert_array_equal(g.poses, world.poses)  # the initial guess does not see them
    assert np.all(np.abs(g.i[m:] - g.j[m:]) > 1)  # never odometry
    assert np.all(np.abs(g.z[m:, 2]) <= np.pi)
    loop_info = np.median(world.info[world.n_poses - 1 :], axis=0)  # as certain as the real closures
    np.testing.assert_allclose(g.info[m:], np.broadcast_to(loop_info, (count, 3, 3)))


def test_random_pairs_are_distinct_and_spread(world):
    g, _ = synthetic.add_outliers(world, 200, kind="random", seed=0)
    i, j = g.i[world.n_edges :], g.j[world.n_edges :]
    keys = np.minimum(i, j) * world.n_poses + np.maximum(i, j)
    assert len(np.unique(keys)) == 200
    assert np.median(np.abs(i - j)) > world.n_poses / 5  # uniform pairs: typically far apart in time


def test_local_outliers_stay_within_the_window(world):
    g, _ = synthetic.add_outliers(world, 50, kind="local", seed=0, window=8)
    d = np.abs(g.i - g.j)[world.n_edges :]
    assert np.all((d >= 2) & (d <= 8))


def test_repeated_outliers_repeat_one_claim_on_shifted_pairs(world):
    g, out = synthetic.add_outliers(world, 25, kind="repeated", seed=4, group_size=10)
    i, j, z = g.i[out], g.j[out], g.z[out]
    for start, size in ((0, 10), (10, 10), (20, 5)):
        s = slice(start, start + size)
        np.testing.assert_array_equal(np.diff(i[s]), 1)
        np.testing.assert_array_equal(np.diff(j[s]), 1)
        np.testing.assert_array_equal(z[s], np.broadcast_to(z[start], (size, 3)))  # one claim per group


def _odometry_pose(world, a, b):
    """Pose b in the frame of pose a, composed step by step from the odometry edges (a loop)."""
    x = np.zeros(3)
    step = 1 if b >= a else -1
    for k in range(a, b, step):
        e = np.flatnonzero((world.i == min(k, k + step)) & (world.j == max(k, k + step)))[0]
        x = se2.compose(x, world.z[e] if step > 0 else se2.inverse(world.z[e]))
    return x


def _cycle_chi2(world, g, m, n):
    """Squared Mahalanobis error of the cycle closure m, odometry j_m -> j_n, closure n back, odometry to i_m."""
    pred = se2.compose(se2.compose(_odometry_pose(world, g.i[m], g.i[n]), g.z[n]),
                       _odometry_pose(world, g.j[n], g.j[m]))
    e = se2.log(se2.relative_pose(g.z[m], pred))
    return float(e @ np.linalg.solve(2.0 * np.linalg.inv(g.info[m]), e))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_consistent_groups_agree_with_each_other_and_the_odometry(world, seed):
    g, out = synthetic.add_outliers(world, 24, kind="consistent", seed=seed, group_size=12)
    rows = np.flatnonzero(out)
    for grp in (rows[:12], rows[12:]):
        di, dj = np.diff(g.i[grp]), np.diff(g.j[grp])
        assert np.all(di == 1) and (np.all(dj == 1) or np.all(dj == -1))  # one run each, either way
        chi2 = [_cycle_chi2(world, g, m, n) for m, n in zip(grp[:-1], grp[1:], strict=True)]
        # Consecutive members differ by two closures' noise (covariance 2 Sigma): chi2 of mean 3. The
        # pairs share members, so the bound is loose; the repeated kind below misses it by far.
        assert np.mean(chi2) < 9.0
    # The same cycle test fails the repeated kind: one claim shifted along the map contradicts the odometry.
    r, rout = synthetic.add_outliers(world, 12, kind="repeated", seed=seed, group_size=12)
    rrows = np.flatnonzero(rout)
    chi2 = [_cycle_chi2(world, r, m, n) for m, n in zip(rrows[:-1], rrows[1:], strict=True)]
    assert np.median(chi2) > 30.0


def test_consistent_group_noise_has_the_closure_covariance(world):
    g, out = synthetic.add_outliers(world, 60, kind="consistent", seed=9, group_size=60)
    rows = np.flatnonzero(out)
    # Against the noise-free claim carried along the chains (from the first member, noise included once).
    e = np.array([se2.log(se2.relative_pose(
        se2.compose(se2.compose(_odometry_pose(world, g.i[rows[0]], g.i[n]), g.z[n]),
                    _odometry_pose(world, g.j[n], g.j[rows[0]])), g.z[rows[0]])) for n in rows[1:]])
    cov = np.cov(e.T)
    sigma = np.linalg.inv(g.info[rows[0]])
    # Each difference carries two draws: covariance 2 Sigma (loose bound for 59 samples).
    np.testing.assert_allclose(np.diag(cov), 2.0 * np.diag(sigma), rtol=0.6)


def test_consistent_needs_the_odometry_chain():
    arc, _ = synthetic.lesson_arc(n=40)
    broken = arc.without_edges(np.arange(5, 35))  # odometry 5 -> 35 missing
    with pytest.raises(ValueError, match="odometry edge between poses"):
        synthetic.add_outliers(broken, 5, kind="consistent", seed=0, group_size=5)


def test_seed_fraction_and_zero(world):
    a, _ = synthetic.add_outliers(world, 5, seed=3)
    b, _ = synthetic.add_outliers(world, 5, seed=3)
    c, _ = synthetic.add_outliers(world, 5, seed=4)
    np.testing.assert_array_equal(a.z, b.z)
    assert not np.array_equal(a.i, c.i)
    f, out = synthetic.add_outliers(world, fraction=0.01, seed=0)
    assert out.sum() == round(0.01 * world.n_edges)
    z, out = synthetic.add_outliers(world, 0)
    assert z.n_edges == world.n_edges and not out.any()


def test_given_information(world):
    g, out = synthetic.add_outliers(world, 3, seed=0, info=np.eye(3) * 7.0)
    np.testing.assert_array_equal(g.info[out], np.broadcast_to(np.eye(3) * 7.0, (3, 3, 3)))


def test_bad_arguments(world):
    with pytest.raises(ValueError, match="exactly one"):
        synthetic.add_outliers(world)
    with pytest.raises(ValueError, match="exactly one"):
        synthetic.add_outliers(world, 3, fraction=0.1)
    with pytest.raises(ValueError, match="unknown outlier kind"):
        synthetic.add_outliers(world, 3, kind="adversarial")
    with pytest.raises(ValueError, match="count"):
        synthetic.add_outliers(world, -1)
    with pytest.raises(ValueError, match="group_size"):
        synthetic.add_outliers(world, 3, kind="consistent", group_size=1000)
    with pytest.raises(ValueError, match="window"):
        synthetic.add_outliers(world, 3, kind="local", window=1)
    with pytest.raises(ValueError, match="shape"):
        synthetic.add_outliers(world, 3, info=np.eye(2))
    tiny = synthetic.lesson_arc(n=5)[0]
    with pytest.raises(ValueError, match="could not draw"):
        synthetic.add_outliers(tiny, 50, seed=0)
