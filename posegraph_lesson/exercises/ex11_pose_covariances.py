"""Exercise 11: pose covariances (notebook 11): marginal 3x3 blocks of H^-1, the anchor, the pose's own frame.

Tasks: ``marginal_blocks`` (the diagonal 3x3 blocks of ``H^-1`` for an anchored, invertible H),
``anchored_covariances`` (from a pose graph's full information, singular along the gauge: hold one pose
fixed, then read every pose's covariance; the anchor's is zero) and ``to_pose_frame`` (a global
``[x, y, theta]`` covariance seen along and across the robot's heading). Judged against the blocks of ``H^-1``
on random SPD systems, on random pose graphs and on the lesson's arc, by symmetry and positive definiteness,
by the anchor and by invariance under a rotation of the whole map.
"""

from __future__ import annotations

import numpy as np

from ..analysis import covariance
from ..core import se2
from ..core.synthetic import lesson_arc, random_graph
from .case_inputs import dense_normal_equations, random_spd
from .comparisons import close, count_failed
from .comparisons import shape_line as _shape_line
from .hints import Mistake, recognise
from .judging import Array, Case, Exercise, Line, Output, Task


def _blocks(P: Array) -> Array:
    """The diagonal 3x3 blocks (n, 3, 3) of a (3n, 3n) matrix."""
    n = P.shape[0] // 3
    return np.stack([P[3 * k:3 * k + 3, 3 * k:3 * k + 3] for k in range(n)])


def _anchored(H: Array, anchor: int) -> Array:
    """The reference: H without the anchor's rows and columns, inverted, its blocks (the anchor's zero)."""
    n = H.shape[0] // 3
    keep = np.array([e for e in range(3 * n) if e // 3 != anchor])
    out = np.zeros((n, 3, 3))
    out[np.arange(n) != anchor] = _blocks(np.linalg.inv(H[np.ix_(keep, keep)]))
    return out


def _spd_lines(outs: list[Array], skip_zero: bool = False) -> list[Line]:
    """Every 3x3 block symmetric and positive definite (all-zero blocks skipped when ``skip_zero``)."""
    blocks = [b for o in outs for b in o.reshape(-1, 3, 3) if not (skip_zero and not np.any(b))]
    sym = [close(b, b.T, 1e-9, 1e-12 * float(np.abs(b).max())) for b in blocks]
    pd = [bool(np.linalg.eigvalsh(0.5 * (b + b.T)).min() > 0) for b in blocks]
    return [Line("every block is symmetric", all(sym), "" if all(sym) else f"not symmetric ({count_failed(sym)})"),
            Line("every block is positive definite", all(pd),
                 "" if all(pd) else f"a covariance block has an eigenvalue <= 0 ({count_failed(pd)} blocks)")]


def _graph_H(rng: np.random.Generator, fixed: list[int]) -> Array:
    graph, truth = random_graph(rng, n=int(rng.integers(5, 9)), loops=2)
    return dense_normal_equations(graph, truth, fixed)[0]


def _arc_H(rng: np.random.Generator) -> tuple[Array, object, Array]:
    graph, truth = lesson_arc(n=int(rng.integers(12, 25)), seed=int(rng.integers(0, 2**31)))
    return dense_normal_equations(graph, truth, [])[0], graph, truth


# --------------------------------------------------------------------------------------------------
# Task 1: the diagonal blocks of H^-1
# --------------------------------------------------------------------------------------------------


def _cases_blocks(rng: np.random.Generator) -> list[Case]:
    cases = [Case((random_spd(rng, 3 * int(rng.integers(2, 6))),), "spd") for _ in range(3)]
    cases += [Case((_graph_H(rng, [0]),), "graph") for _ in range(2)]
    return cases


_BLOCK_MISTAKES = (
    Mistake("that inverts H's own 3x3 blocks, H_kk^-1 (the covariance given every other pose): the marginal is "
            "the block of the inverse, (H^-1)_kk", lambda H: np.linalg.inv(_blocks(H))),
    Mistake("1 / H_ii on the diagonal is not the inverse: invert all of H, then read its blocks",
            lambda H: np.stack([np.diag(1.0 / np.diag(b)) for b in _blocks(H)])),
)


def _judge_blocks(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[(c.args[0].shape[0] // 3, 3, 3)] for c in cases], "returns (n, 3, 3) blocks")]
    if not lines[0].ok:
        return lines
    got = [o[0] for o in outputs]
    ok = [close(g, _blocks(np.linalg.inv(c.args[0])), 1e-7, 1e-12) for c, g in zip(cases, got, strict=True)]
    why = "" if all(ok) else (recognise(_BLOCK_MISTAKES, cases, outputs)
                              or f"not the diagonal blocks of H^-1 ({count_failed(ok)} systems)")
    lines.append(Line("equals the diagonal 3x3 blocks of H^-1 (random SPD systems and pose graphs)", all(ok), why))
    return lines + _spd_lines(got)


# --------------------------------------------------------------------------------------------------
# Task 2: the anchored covariances from a singular H
# --------------------------------------------------------------------------------------------------


def _cases_anchored(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(2):
        H = _graph_H(rng, [])  # every pose free: singular along the 3 gauge directions
        cases.append(Case((H, 0), "gauge"))
        cases.append(Case((H, int(rng.integers(1, H.shape[0] // 3))), "gauge_other"))
    H, graph, truth = _arc_H(rng)
    cases.append(Case((H, 0), "arc", {"graph": graph, "truth": truth}))
    S = random_spd(rng, 3 * int(rng.integers(3, 6)))
    cases.append(Case((S, int(rng.integers(0, S.shape[0] // 3))), "spd"))
    return cases


def _own_blocks(H: Array, anchor: int) -> Array:
    """The slip: H's own 3x3 blocks inverted (the anchor's zero)."""
    out = np.linalg.inv(_blocks(H))
    out[anchor] = 0.0
    return out


_ANCHOR_MISTAKES = (
    Mistake("the pseudo-inverse of the singular H picks the minimum-norm gauge, not the anchor: remove the "
            "anchor's rows and columns, then invert", lambda H, anchor: _blocks(np.linalg.pinv(H))),
    Mistake("H + eps I is invertible but its inverse is dominated by the gauge directions: hold the anchor fixed "
            "instead (remove its rows and columns)",
            lambda H, anchor: _blocks(np.linalg.inv(H + 1e-6 * float(np.trace(H)) / len(H) * np.eye(len(H))))),
    Mistake("the anchor is always pose 0 here: use the `anchor` argument", lambda H, anchor: _anchored(H, 0)),
    Mistake("that inverts H's own 3x3 blocks (the covariance given every other pose): the marginal is the block "
            "of the inverse of the anchored H", _own_blocks),
)


def _same_but_zeros(got: list[Array], want: list[Array]) -> bool:
    """Equal on every block but one left at zero by either (a slip may or may not zero the anchor's block)."""
    if got[0].shape != want[0].shape:
        return False
    shown = np.any(want[0] != 0.0, axis=(1, 2)) & np.any(got[0] != 0.0, axis=(1, 2))
    return int(shown.sum()) >= len(shown) - 1 and close(got[0][shown], want[0][shown], 1e-5, 1e-10)


def _judge_anchored(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[(c.args[0].shape[0] // 3, 3, 3)] for c in cases],
                         "returns (N, 3, 3): one block per pose, the anchor's included")]
    if not lines[0].ok:
        return lines
    got = [o[0] for o in outputs]
    zero = [bool(np.all(np.abs(g[c.args[1]]) <= 1e-12)) for c, g in zip(cases, got, strict=True)]
    lines.append(Line("the anchor's block is zero (it is held fixed)", all(zero),
                      "" if all(zero) else "the anchored pose has no uncertainty: its block must be zero"))
    ok = [close(g, _anchored(*c.args), 1e-6, 1e-12) for c, g in zip(cases, got, strict=True)]
    why = "" if all(ok) else (recognise(_ANCHOR_MISTAKES, cases, outputs, compare=_same_but_zeros)
                              or f"not the blocks of the anchored H^-1 ({count_failed(ok)} systems)")
    lines.append(Line("the other blocks are those of (H without the anchor's rows and columns)^-1, "
                      "for pose graphs (any anchor) and random SPD systems", all(ok), why))
    arc = [(c, g) for c, g in zip(cases, got, strict=True) if c.kind == "arc"]
    ok = all(close(g, covariance.marginal_covariances(c.meta["graph"], c.meta["truth"], anchor=0), 1e-6, 1e-12)
             for c, g in arc)
    lines.append(Line("the lesson's arc: the covariances posegraph_lesson.covariance computes", ok,
                      "" if ok else "the arc's covariances differ from the package's"))
    return lines + _spd_lines(got, skip_zero=True)


# --------------------------------------------------------------------------------------------------
# Task 3: the pose's own frame
# --------------------------------------------------------------------------------------------------


def _rotate_map(C: Array, alpha: float) -> Array:
    """A global covariance after turning the whole map by alpha: G C G^T, G = blockdiag(R(alpha), 1)."""
    G = se2.retract_jacobian(alpha)
    return G @ C @ G.T


def _cases_frame(rng: np.random.Generator) -> list[Case]:
    cases = []
    H, graph, truth = _arc_H(rng)
    arc = _anchored(H, 0)
    for k in range(4):
        C = random_spd(rng, 3) * rng.uniform(0.01, 1.0) if k < 2 else arc[int(rng.integers(1, len(arc)))]
        th = float(rng.uniform(-np.pi, np.pi)) if k < 2 else float(truth[len(arc) // 2, 2] + rng.uniform(0.5, 2.5))
        cases.append(Case((C, th), "base"))
        alpha = float(rng.uniform(0.3, 2 * np.pi - 0.3))
        cases.append(Case((_rotate_map(C, alpha), th + alpha), "turned", {"alpha": alpha}))
    cases.append(Case((np.diag([0.04, 0.01, 0.002]), 0.5 * np.pi), "quarter"))
    return cases


def _xy_only(C: Array, theta: float) -> Array:
    """The slip: only the x-y block rotated."""
    out = np.array(C, dtype=float)
    out[:2, :2] = se2.rot(theta).T @ out[:2, :2] @ se2.rot(theta)
    return out


_FRAME_MISTAKES = (
    Mistake("that is M C M^T: going from the world to the pose's frame rotates by R(theta)^T, so it is M^T C M "
            "with M = blockdiag(R(theta), 1)",
            lambda C, theta: se2.retract_jacobian(theta) @ C @ se2.retract_jacobian(theta).T),
    Mistake("the x-theta and y-theta covariances must turn too: rotate with the whole 3x3 M, not only the 2x2 "
            "block", _xy_only),
)


def _judge_frame(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[(3, 3)]] * len(cases), "returns a 3x3 matrix")]
    if not lines[0].ok:
        return lines
    got = [o[0] for o in outputs]
    ok = [close(g, covariance.to_pose_frame(*c.args), 1e-9, 1e-13) for c, g in zip(cases, got, strict=True)]
    why = "" if all(ok) else (recognise(_FRAME_MISTAKES, cases, outputs) or f"not M^T C M ({count_failed(ok)} cases)")
    lines.append(Line("equals M^T C M, M = blockdiag(R(theta), 1)", all(ok), why))
    q = next(g for c, g in zip(cases, got, strict=True) if c.kind == "quarter")
    ok = close(np.diag(q), [0.01, 0.04, 0.002], 1e-9, 1e-13)
    lines.append(Line("a pose heading along +y sees the world's y variance along its own x", ok,
                      "" if ok else "at theta = pi/2 the pose's x axis is the world's y axis"))
    same = [close(got[k], got[k - 1], 1e-8, 1e-13) for k, c in enumerate(cases) if c.kind == "turned"]
    lines.append(Line("turning the whole map (the covariance and the heading) leaves the pose-frame covariance "
                      "unchanged", all(same), "" if all(same) else "the result must not depend on the map's "
                                                                   "orientation: check the rotation's direction"))
    kept = [close(g[2, 2], c.args[0][2, 2], 1e-12, 1e-15) and close(np.trace(g[:2, :2]), np.trace(c.args[0][:2, :2]),
                                                                     1e-9, 1e-15) for c, g in zip(cases, got,
                                                                                                  strict=True)]
    lines.append(Line("the heading variance and the total position variance are unchanged", all(kept),
                      "" if all(kept) else "a rotation only turns the x-y block: theta's variance stays"))
    return lines


_COV = ("posegraph_lesson.analysis.covariance.marginal_covariances",
        "posegraph_lesson.analysis.covariance.posterior_information",
        "posegraph_lesson.analysis.marginalization.joint_marginal_covariance")

EXERCISE = Exercise("ex11_pose_covariances", (
    Task("marginal_blocks", 1, 1, _cases_blocks, _judge_blocks, references=_COV),
    Task("anchored_covariances", 2, 1, _cases_anchored, _judge_anchored, references=_COV),
    Task("to_pose_frame", 1, 1, _cases_frame, _judge_frame,
         references=("posegraph_lesson.analysis.covariance.to_pose_frame",
                     "posegraph_lesson.analysis.covariance.to_global_frame")),
))
