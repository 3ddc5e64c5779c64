"""Exercise 11's judges: the reference answers pass, each classic slip fails with its own hint, on several seeds."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_not_written, judged

from posegraph_lesson import se2
from posegraph_lesson.exercises import ex11_pose_covariances as ex

TASKS, result, hints = judged(ex.EXERCISE)


def blocks(P):
    return np.stack([P[3 * k:3 * k + 3, 3 * k:3 * k + 3] for k in range(P.shape[0] // 3)])


def marginal_blocks(H):
    return blocks(np.linalg.inv(H))


def inverted_blocks(H):  # the 3x3 blocks of H inverted: the conditional covariances
    return np.linalg.inv(blocks(H))


def reciprocal_diagonal(H):
    return np.stack([np.diag(1.0 / np.diag(b)) for b in blocks(H)])


def anchored_with(inverse=marginal_blocks, anchor_of=lambda a: a):
    def anchored_covariances(H, anchor):
        a = anchor_of(anchor)
        n = H.shape[0] // 3
        keep = [e for e in range(3 * n) if e // 3 != a]
        out = np.zeros((n, 3, 3))
        out[[p for p in range(n) if p != a]] = inverse(H[np.ix_(keep, keep)])
        return out
    return anchored_covariances


def pinv_blocks(H, anchor):  # forgetting the gauge: the minimum-norm pseudo-inverse
    out = blocks(np.linalg.pinv(H))
    out[anchor] = 0.0
    return out


def damped_blocks(H, anchor):  # forgetting the gauge: H + eps I
    out = blocks(np.linalg.inv(H + 1e-6 * np.trace(H) / len(H) * np.eye(len(H))))
    out[anchor] = 0.0
    return out


def frame_with(kind):
    def to_pose_frame(cov, theta):
        M = np.eye(3)
        M[:2, :2] = se2.rot(theta)
        if kind == "right":
            return M.T @ cov @ M
        if kind == "transpose":
            return M @ cov @ M.T
        out = np.array(cov, dtype=float)
        out[:2, :2] = M[:2, :2].T @ out[:2, :2] @ M[:2, :2]
        return out
    return to_pose_frame


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_reference_answers_score_full_marks(seed):
    assert result("marginal_blocks", marginal_blocks, seed).points == 1
    assert result("anchored_covariances", anchored_with(), seed).points == 2
    assert result("to_pose_frame", frame_with("right"), seed).points == 1


@pytest.mark.parametrize("seed", [0, 1])
def test_block_slips_score_nothing_with_their_hint(seed):
    assert "(H^-1)_kk" in hints("marginal_blocks", inverted_blocks, seed)
    assert "1 / H_ii" in hints("marginal_blocks", reciprocal_diagonal, seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_anchor_slips_score_nothing_with_their_hint(seed):
    assert "minimum-norm gauge" in hints("anchored_covariances", pinv_blocks, seed)
    assert "H + eps I" in hints("anchored_covariances", damped_blocks, seed)
    assert "use the `anchor` argument" in hints("anchored_covariances", anchored_with(anchor_of=lambda a: 0), seed)
    assert "H's own 3x3 blocks" in hints("anchored_covariances", anchored_with(inverse=inverted_blocks), seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_frame_slips_score_nothing_with_their_hint(seed):
    assert "R(theta)^T" in hints("to_pose_frame", frame_with("transpose"), seed)
    assert "must turn too" in hints("to_pose_frame", frame_with("xy_only"), seed)


@pytest.mark.parametrize(("task", "stub"), [
    ("marginal_blocks", lambda H: np.zeros((H.shape[0] // 3, 3, 3))),
    ("anchored_covariances", lambda H, a: np.zeros((H.shape[0] // 3, 3, 3))),
    ("to_pose_frame", lambda C, th: np.zeros((3, 3)))])
def test_untouched_stub_is_not_written_yet(task, stub):
    assert_not_written(result(task, stub, 0))
