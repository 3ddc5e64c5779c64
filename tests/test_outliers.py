"""Tests of posegraph_lesson.core.synthetic.add_outliers: wrong loop closures and their mask."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_lesson import synthetic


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


def test_grouped_outliers_are_consecutive_and_mutually_consistent(world):
    g, out = synthetic.add_outliers(world, 25, kind="grouped", seed=4, group_size=10)
    i, j, z = g.i[out], g.j[out], g.z[out]
    for start, size in ((0, 10), (10, 10), (20, 5)):
        s = slice(start, start + size)
        np.testing.assert_array_equal(np.diff(i[s]), 1)
        np.testing.assert_array_equal(np.diff(j[s]), 1)
        np.testing.assert_array_equal(z[s], np.broadcast_to(z[start], (size, 3)))  # one claim per group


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
        synthetic.add_outliers(world, 3, kind="grouped", group_size=1000)
    with pytest.raises(ValueError, match="window"):
        synthetic.add_outliers(world, 3, kind="local", window=1)
    with pytest.raises(ValueError, match="shape"):
        synthetic.add_outliers(world, 3, info=np.eye(2))
    tiny = synthetic.lesson_arc(n=5)[0]
    with pytest.raises(ValueError, match="could not draw"):
        synthetic.add_outliers(tiny, 50, seed=0)
