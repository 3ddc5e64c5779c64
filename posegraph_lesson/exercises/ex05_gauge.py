"""Exercise 5: the gauge freedom (Problem 3).

Tasks: a global rigid transform of every pose, a basis of the gauge directions (the null space
of the unanchored H) and the null-space dimension with and without anchors; Problem 3 is graded by
hand.
"""

from __future__ import annotations

import numpy as np

from ..core import se2
from ..core.synthetic import random_graph
from ..optimize import linearize
from .case_inputs import dense_normal_equations, random_pose
from .comparisons import angle_close, close, count_failed, shape_line
from .hints import Mistake, recognise
from .judging import Array, Case, Exercise, Line, Manual, Output, Task


def _cases_transform(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(4):
        graph, _ = random_graph(rng, n=int(rng.integers(3, 8)), loops=1)
        T = random_pose(rng, spread=5.0)
        cases.append(Case((graph.poses.copy(), T), "random", {"graph": graph}))
    graph, _ = random_graph(rng, n=4, loops=1)
    cases.append(Case((graph.poses.copy(), np.zeros(3)), "identity", {"graph": graph}))
    return cases


def _moved(order: str):
    """T (+) x_k done wrong: composed on the other side ("right"), shifted without rotating ("shift"), or
    rotated and shifted with the headings left alone ("headings")."""
    def answer(poses: np.ndarray, T: np.ndarray) -> np.ndarray:
        Ts = np.broadcast_to(T, poses.shape)
        if order == "right":
            return se2.compose(poses, Ts)
        out = se2.compose(Ts, poses)
        if order == "shift":
            out[:, :2] = poses[:, :2] + T[:2]
        else:
            out[:, 2] = poses[:, 2]
        return out
    return answer


_TRANSFORM_MISTAKES = (
    Mistake("you composed on the other side, x_k (+) T: a global motion acts from the left, T (+) x_k",
            _moved("right")),
    Mistake("the positions are shifted but not rotated: T (+) x_k rotates each position by R(theta_T), then shifts",
            _moved("shift")),
    Mistake("the headings are unchanged: T (+) x_k adds theta_T to every heading", _moved("headings")),
)


def _judge_transform(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[c.args[0].shape] for c in cases], "returns poses of the input's shape (N, 3)")]
    if not lines[0].ok:
        return lines
    ident = [close(o[0], c.args[0], 1e-12, 1e-12) for c, o in zip(cases, outputs, strict=True) if c.kind == "identity"]
    lines.append(Line("the identity transform [0, 0, 0] changes nothing", all(ident), "T = 0 moved the poses"))
    ok = []
    for c, o in zip(cases, outputs, strict=True):
        ref = se2.compose(np.broadcast_to(c.args[1], c.args[0].shape), c.args[0])
        ok.append(close(o[0][:, :2], ref[:, :2], 1e-9, 1e-9) and angle_close(o[0][:, 2], ref[:, 2]))
    why = "" if all(ok) else (recognise(_TRANSFORM_MISTAKES, cases, outputs, compare=_same_poses)
                              or f"some poses are not T (+) x_k ({count_failed(ok)} cases)")
    lines.append(Line("every pose is mapped to T (+) x_k (positions rotated, then shifted; headings offset)", all(ok),
                      why))
    wrapped = [bool(np.all((o[0][:, 2] > -np.pi) & (o[0][:, 2] <= np.pi))) for o in outputs]
    lines.append(Line("headings stay wrapped to (-pi, pi]", all(wrapped), "wrap the new headings"))
    inv = []
    for c, o in zip(cases, outputs, strict=True):
        graph = c.meta["graph"]
        inv.append(close(linearize.cost(graph, o[0]), linearize.cost(graph, c.args[0]), 1e-9, 1e-9))
    lines.append(Line("the cost F is unchanged by the transform (Problem 3, Proposition 2)", all(inv),
                      "" if all(inv) else "F changed: a global rigid motion must leave every relative pose alone"))
    return lines


def _same_poses(got: list[Array], want: list[Array]) -> bool:
    g, w = got[0], want[0]
    return g.shape == w.shape and close(g[:, :2], w[:, :2], 1e-9, 1e-9) and angle_close(g[:, 2], w[:, 2])


def _cases_basis(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(4):
        graph, _ = random_graph(rng, n=int(rng.integers(3, 9)), loops=int(rng.integers(0, 3)))
        cases.append(Case((graph.poses.copy(),), "random", {"graph": graph}))
    return cases


def _judge_basis(cases: list[Case], outputs: list[Output]) -> list[Line]:
    shapes = [[(3 * c.args[0].shape[0], 3)] for c in cases]
    lines = [shape_line(outputs, shapes, "returns a 3N x 3 matrix (three columns)")]
    if not lines[0].ok:
        return lines
    rank, null = [], []
    for c, o in zip(cases, outputs, strict=True):
        D = o[0]
        norms = np.linalg.norm(D, axis=0)
        if np.any(norms == 0):
            rank.append(False)
            null.append(False)
            continue
        s = np.linalg.svd(D / norms, compute_uv=False)
        rank.append(bool(s[-1] > 1e-6 * s[0]))
        H, _ = dense_normal_equations(c.meta["graph"], c.args[0], [])
        null.append(bool(np.linalg.norm(H @ (D / norms)) <= 1e-8 * np.linalg.norm(H)))
    lines.append(Line("the three columns are linearly independent", all(rank),
                      "" if all(rank) else "a zero or repeated column: the null space is 3-dimensional"))
    lines.append(Line("H d = 0 for every column d (H of the unanchored graph at these poses)", all(null),
                      "" if all(null) else f"some columns are not in the null space of H ({count_failed(null)} graphs; "
                      "think of what a global rotation does to the positions)"))
    return lines


def _block_diag(a: Array, b: Array) -> Array:
    """H of two disconnected graphs side by side."""
    out = np.zeros((a.shape[0] + b.shape[0],) * 2)
    out[: a.shape[0], : a.shape[0]] = a
    out[a.shape[0] :, a.shape[0] :] = b
    return out


def _cases_nulldim(rng: np.random.Generator) -> list[Case]:
    graph, _ = random_graph(rng, n=5, loops=1)
    H_free, _ = dense_normal_equations(graph, graph.poses, [])
    H_anch, _ = dense_normal_equations(graph, graph.poses, [0])
    cases = [Case((H_free,), "free", {"dim": 3}), Case((H_anch,), "anchored", {"dim": 0})]
    H_prior, _, _ = linearize.normal_equations(
        graph, graph.poses, fixed=(), priors=[linearize.Prior(2, graph.poses[2].copy(), np.eye(3))])
    cases.append(Case((H_prior.toarray(),), "prior", {"dim": 0}))
    other, _ = random_graph(rng, n=4, loops=1)
    Hb, _ = dense_normal_equations(other, other.poses, [])
    cases.append(Case((_block_diag(H_free, Hb),), "two_pieces", {"dim": 6}))
    cases.append(Case((_block_diag(H_anch, Hb),), "one_anchored", {"dim": 3}))
    return cases


_NULL_WHAT = {
    "free": "no anchor: 3 (global x, y, yaw)",
    "anchored": "pose 0 anchored: 0",
    "prior": "a prior on one pose: 0",
    "two_pieces": "two disconnected pieces, no anchor: 6",
    "one_anchored": "two pieces, one anchored: 3",
}


def _judge_nulldim(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[()]] * len(cases), "returns one integer")]
    if not lines[0].ok:
        return lines
    for c, o in zip(cases, outputs, strict=True):
        found, want = float(o[0]), c.meta["dim"]
        why = ""
        if found < want:
            why = (f"you found {found:g}: the eigenvalues of H along a null direction come out as round-off "
                   "(about 1e-12 times the largest), not exactly 0, so compare them with a tolerance relative "
                   "to the largest eigenvalue")
        elif found > want:
            why = (f"you found {found:g}: more directions than H really has; a tolerance that is too loose (or "
                   "absolute) counts small but genuine eigenvalues as zero")
        lines.append(Line(f"null-space dimension with {_NULL_WHAT[c.kind]}", found == want, why))
    return lines


EXERCISE = Exercise("ex05_gauge", (
    Task("global_transform", 1, 1, _cases_transform, _judge_transform,
         references=("posegraph_lesson.optimize.gauge.apply_global_transform",)),
    Task("gauge_basis", 2, 1, _cases_basis, _judge_basis,
         references=("posegraph_lesson.optimize.gauge.gauge_directions",)),
    Task("null_space_dimension", 1, 1, _cases_nulldim, _judge_nulldim,
         references=("posegraph_lesson.optimize.gauge.null_space",)),
), manual=(Manual("problem3", 2),))
