"""Exercise 9's judges: the reference answers pass, each classic slip fails with its own hint, on several seeds."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_not_written, judged

from posegraph_lesson import se2
from posegraph_lesson.exercises import ex09_initial_guesses as ex

TASKS, result, hints = judged(ex.EXERCISE)


def chain_with(step):
    def odometry_chain(z, start):
        x = [np.asarray(start, float)]
        for d in np.asarray(z, float):
            x.append(step(x[-1], d))
        return np.array(x)
    return odometry_chain


def compose(p, d):
    return se2.compose(p, d)


def additive(p, d):
    return p + d


def left(p, d):
    return se2.compose(d, p)


def new_heading(p, d):
    th = p[2] + d[2]
    return np.r_[p[:2] + se2.rot(th) @ d[:2], th]


def headings_with(unwrap=True, weighted=True, loops=True, anchored=True):
    def estimate_headings(graph):
        n = graph.n_poses
        keep = np.arange(graph.n_edges) if loops else np.arange(n - 1)
        i, j, z, info = graph.i[keep], graph.j[keep], graph.z[keep], graph.info[keep]
        chain = graph.poses[0, 2] + np.r_[0.0, np.cumsum(graph.z[: n - 1, 2])]
        k = np.round((chain[j] - chain[i] - z[:, 2]) / (2 * np.pi)) if unwrap else 0.0
        d = z[:, 2] + 2 * np.pi * k
        w = info[:, 2, 2] if weighted else np.ones(len(keep))
        A = np.zeros((len(keep), n))
        A[np.arange(len(keep)), i], A[np.arange(len(keep)), j] = -1.0, 1.0
        H, b = A.T @ (w[:, None] * A), A.T @ (w * d)
        th = np.full(n, graph.poses[0, 2] if anchored else 0.0)
        th[1:] = np.linalg.solve(H[1:, 1:], b[1:] - H[1:, 0] * th[0])
        return th
    return estimate_headings


def positions_with(frame="i", weighted=True, anchored=True):
    def estimate_positions(graph, headings):
        out = ex._positions_ls(graph, headings, frame=frame, weighted=weighted)
        if not anchored:
            out[:, :2] -= out[:, :2].mean(axis=0)
        return out
    return estimate_positions


def chain_positions(graph, headings):
    x = np.zeros((graph.n_poses, 3))
    x[0, :2] = graph.poses[0, :2]
    x[:, 2] = headings
    for p in range(1, graph.n_poses):
        x[p, :2] = x[p - 1, :2] + se2.rot(headings[p - 1]) @ graph.z[p - 1, :2]
    return x


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_reference_answers_score_full_marks(seed):
    assert result("odometry_chain", chain_with(compose), seed).points == 1
    assert result("estimate_headings", headings_with(), seed).points == 2
    assert result("estimate_positions", positions_with(), seed).points == 2


@pytest.mark.parametrize("seed", [0, 1])
def test_chain_slips_score_nothing_with_their_hint(seed):
    assert "world frame" in hints("odometry_chain", chain_with(additive), seed)
    assert "wrong order" in hints("odometry_chain", chain_with(left), seed)
    assert "before the turn" in hints("odometry_chain", chain_with(new_heading), seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_heading_slips_score_nothing_with_their_hint(seed):
    assert "up to 2 pi" in hints("estimate_headings", headings_with(unwrap=False), seed)
    assert "Omega_ij[2, 2]" in hints("estimate_headings", headings_with(weighted=False), seed)
    assert "loop closures must enter" in hints("estimate_headings", headings_with(loops=False), seed)
    assert "keeps its heading" in hints("estimate_headings", headings_with(anchored=False), seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_position_slips_score_nothing_with_their_hint(seed):
    assert "pose i's frame" in hints("estimate_positions", positions_with(frame="j"), seed)
    assert "counted alike" in hints("estimate_positions", positions_with(weighted=False), seed)
    assert "loop closures must enter" in hints("estimate_positions", chain_positions, seed)
    assert "graph.poses[0, :2]" in hints("estimate_positions", positions_with(anchored=False), seed)


@pytest.mark.parametrize("task", list(TASKS))
def test_untouched_stub_is_not_written_yet(task):
    n_out = {"odometry_chain": lambda z, s: np.zeros((len(z) + 1, 3)),
             "estimate_headings": lambda g: np.zeros(g.n_poses),
             "estimate_positions": lambda g, h: np.zeros((g.n_poses, 3))}[task]
    assert_not_written(result(task, n_out, 0))
