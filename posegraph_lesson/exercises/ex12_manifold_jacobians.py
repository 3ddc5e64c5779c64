"""Exercise 12: updates on the manifold (notebook 14): the SE(2) exponential and the local Jacobians.

Tasks: ``exp_se2`` (the pose reached by a constant body velocity ``v`` in unit time) and ``local_jacobians``
(the Jacobians of the lesson's between error with respect to right perturbations ``x_i o Exp(d_i)``,
``x_j o Exp(d_j)`` at ``d = 0``). Judged by properties: ``Exp(0)``, pure turns and pure moves, the
one-parameter subgroup ``Exp(s v) o Exp(t v) = Exp((s + t) v)``, the derivative at 0, small angles without
a division by zero; central finite differences taken on the manifold (with the package's ``Exp``, not the
student's), and invariance of the local Jacobians under a rigid motion of the whole edge.
"""

from __future__ import annotations

import numpy as np

from ..core import se2
from .case_inputs import random_pose
from .comparisons import angle_close, close, count_failed
from .comparisons import shape_line as _shape_line
from .hints import Mistake, recognise, with_angle
from .judging import Array, Case, Exercise, Line, Output, Task


def _pose_close(a: Array, b: Array, rtol: float = 1e-9, atol: float = 1e-10) -> bool:
    return close(a[..., :2], b[..., :2], rtol, atol) and angle_close(a[..., 2], b[..., 2], atol)


# --------------------------------------------------------------------------------------------------
# Task 1: Exp
# --------------------------------------------------------------------------------------------------


def _cases_exp(rng: np.random.Generator) -> list[Case]:
    cases = [Case((np.zeros(3),), "zero")]
    w = float(rng.uniform(0.5, 3.0))
    cases.append(Case((np.array([0.0, 0.0, w]),), "turn"))
    cases.append(Case((np.r_[rng.uniform(-2.0, 2.0, 2), 0.0],), "move"))
    cases.append(Case((np.r_[rng.uniform(-2.0, 2.0, 2), 1e-9],), "tiny_turn"))
    for k in range(3):  # s v, t v and (s + t) v in a row: the subgroup property
        v = np.r_[rng.uniform(-2.0, 2.0, 2), rng.uniform(-2.5, 2.5)]
        s, t = rng.uniform(0.2, 1.0, 2)
        cases += [Case((s * v,), "s", {"group": k}), Case((t * v,), "t", {"group": k}),
                  Case(((s + t) * v,), "sum", {"group": k})]
    v = np.r_[rng.uniform(-2.0, 2.0, 2), rng.uniform(-2.5, 2.5)]
    cases += [Case((1e-6 * v,), "small", {"v": v})]
    cases += [Case((np.r_[rng.uniform(-2.0, 2.0, 2), rng.uniform(-3.0, 3.0)],), "random") for _ in range(4)]
    return cases


def _exp_variants(v: Array) -> dict[str, Array]:
    """Exp with the classic slips, for the hints."""
    w = v[2]
    # V(w)^T = V(-w) (its diagonal is even in w, its off-diagonal odd): the transposed slip is Exp's arc of -w.
    transposed = se2.exp(np.r_[v[:2], -w])[:2]
    return {"chart": np.array(v, float), "transpose": np.r_[transposed, w],
            "rotate": np.r_[se2.rot(w) @ v[:2], w], "halfway": np.r_[se2.rot(0.5 * w) @ v[:2], w]}


_EXP_HINTS = {
    "chart": "Exp(v) = v is only its first-order part: a constant body velocity moves along a circular arc, "
             "t = V(w) [v_x, v_y]",
    "transpose": "V(w) is transposed: V = [[sin w / w, -(1 - cos w) / w], [(1 - cos w) / w, sin w / w]]",
    "rotate": "R(w) [v_x, v_y] moves straight along the final heading; the arc is V(w) [v_x, v_y]",
    "halfway": "R(w/2) [v_x, v_y] has the arc's direction but not its length (the chord is shorter): V(w)",
}
_EXP_MISTAKES = tuple(Mistake(hint, lambda v, slip=slip: _exp_variants(np.asarray(v, float))[slip])
                      for slip, hint in _EXP_HINTS.items())


def _judge_exp(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[(3,)]] * len(cases), "returns a pose (3,), finite (no division by w = 0)")]
    if not lines[0].ok:
        return lines
    got = {k: o[0] for k, o in enumerate(outputs)}
    by = {c.kind: got[k] for k, c in enumerate(cases)}
    ok = close(by["zero"], np.zeros(3), 0.0, 1e-15)
    lines.append(Line("Exp(0) is the identity pose", ok, "" if ok else "Exp(0) must be (0, 0, 0)"))
    w = next(c.args[0][2] for c in cases if c.kind == "turn")
    ok = _pose_close(by["turn"], np.array([0.0, 0.0, w]))
    lines.append(Line("a pure turn (0, 0, w) turns on the spot", ok, "" if ok else "with v_x = v_y = 0 the robot "
                      "does not move"))
    ok = all(_pose_close(by[k], next(c.args[0] for c in cases if c.kind == k), 1e-8, 1e-9) for k in ("move",
                                                                                                        "tiny_turn"))
    lines.append(Line("a pure move (v_x, v_y, 0), or a turn of a billionth of a radian, goes straight", ok,
                      "" if ok else "for w -> 0, V(w) -> I: use the limit (a Taylor series) for tiny w"))
    groups = sorted({c.meta["group"] for c in cases if "group" in c.meta})
    sub = []
    for grp in groups:
        part = {c.kind: got[k] for k, c in enumerate(cases) if c.meta.get("group") == grp}
        sub.append(_pose_close(se2.compose(part["s"], part["t"]), part["sum"], 1e-8, 1e-9))
    why = "" if all(sub) else (recognise(_EXP_MISTAKES, cases, outputs, compare=with_angle)
                               or f"the property fails ({count_failed(sub)} velocities)")
    lines.append(Line("Exp(s v) o Exp(t v) = Exp((s + t) v) (a constant velocity for s, then for t)", all(sub), why))
    small = next(k for k, c in enumerate(cases) if c.kind == "small")
    v = cases[small].meta["v"]
    ok = bool(np.all(np.abs(got[small] / 1e-6 - v) <= 1e-5 * (1.0 + np.linalg.norm(v))))  # Exp(h v) = h v + O(h^2)
    lines.append(Line("its derivative at 0 is the identity: Exp(h v) ~ h v", ok,
                      "" if ok else "Exp(h v) / h must tend to v"))
    return lines


# --------------------------------------------------------------------------------------------------
# Task 2: the local Jacobians
# --------------------------------------------------------------------------------------------------


def _perturbed_fd(perturb, xi: Array, xj: Array, z: Array, h: float = 1e-6) -> tuple[Array, Array]:
    """Central differences of ``e(perturb(xi, d_i), perturb(xj, d_j))`` at ``d = 0``, one end at a time."""
    out = []
    for which in (0, 1):
        J = np.zeros((3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            ends = [[perturb(x, s * d) if m == which else x for m, x in enumerate((xi, xj))] for s in (1.0, -1.0)]
            J[:, k] = (se2.between_error(*ends[0], z) - se2.between_error(*ends[1], z)) / (2 * h)
        out.append(J)
    return out[0], out[1]


def _manifold_fd(xi: Array, xj: Array, z: Array) -> tuple[Array, Array]:
    """The local Jacobians by central differences: right perturbations ``x o Exp(d)`` (the package's Exp)."""
    return _perturbed_fd(se2.boxplus, xi, xj, z)


def _cases_local(rng: np.random.Generator) -> list[Case]:
    cases = []
    while len(cases) < 8:
        xi, xj, z = random_pose(rng), random_pose(rng), random_pose(rng, spread=1.0)
        if abs(float(se2.between_error(xi, xj, z)[2])) < 3.0:  # finite differences stay off the +-pi seam
            cases.append(Case((xi, xj, z), "random"))
    for k in range(2):  # an edge, then the same edge moved rigidly: the local Jacobians do not change
        T = np.r_[rng.uniform(-5.0, 5.0, 2), rng.uniform(0.5, 2 * np.pi - 0.5)]
        xi, xj, z = cases[k].args
        cases.append(Case((se2.compose(T, xi), se2.compose(T, xj), z.copy()), "moved", {"of": k}))
    return cases


def _transposed(xi: Array, xj: Array, z: Array) -> tuple[Array, Array]:
    """The slip: the global Jacobians times M^T."""
    A, B = se2.between_jacobians(xi, xj, z)
    return A @ se2.retract_jacobian(xi[2]).T, B @ se2.retract_jacobian(xj[2]).T


def _left_fd(xi: Array, xj: Array, z: Array) -> tuple[Array, Array]:
    """Jacobians for left perturbations Exp(d) o x (the slip), by central differences."""
    return _perturbed_fd(lambda x, d: se2.compose(se2.exp(d), x), xi, xj, z)


_LOCAL_MISTAKES = (
    Mistake("these are the global Jacobians de/dx (exercise 3): a local step d moves x by M(theta) d, so multiply "
            "by M = blockdiag(R(theta), 1) of that pose", se2.between_jacobians),
    Mistake("the chain rule multiplies by M(theta) = d(x o Exp(d))/dd on the right, not by M^T", _transposed),
    Mistake("that perturbs on the left, Exp(d) o x (a step in the world frame); the update is x o Exp(d)", _left_fd),
)


def _judge_local(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [_shape_line(outputs, [[(3, 3), (3, 3)]] * len(cases), "returns A and B, each 3x3")]
    if not lines[0].ok:
        return lines
    fd = [_manifold_fd(*c.args) for c in cases]
    for m, name in ((0, "A = de/dd_i"), (1, "B = de/dd_j")):
        ok = [bool(np.all(np.abs(o[m] - f[m]) <= 1e-5 * (1.0 + np.abs(f[m])))) for o, f in zip(outputs, fd,
                                                                                                   strict=True)]
        why = "" if all(ok) else (
            recognise(_LOCAL_MISTAKES, cases, outputs, n_out=2, compare=lambda g, w, m=m: close(g[m], w[m], 1e-5, 1e-7))
            or f"differs from finite differences on the manifold ({count_failed(ok)} edges)")
        lines.append(Line(f"{name} matches central differences of e(x_i o Exp(d_i), x_j o Exp(d_j)) at d = 0",
                          all(ok), why))
    ref = [se2.between_jacobians_local(*c.args) for c in cases]
    ok = [close(o[0], r[0], 1e-8, 1e-9) and close(o[1], r[1], 1e-8, 1e-9) for o, r in zip(outputs, ref,
                                                                                             strict=True)]
    lines.append(Line("both equal the lesson's Jacobians times blockdiag(R(theta), 1) of their pose", all(ok),
                      "" if all(ok) else f"not A M(theta_i), B M(theta_j) ({count_failed(ok)} edges)"))
    moved = [close(outputs[k][0], outputs[c.meta["of"]][0], 1e-8, 1e-9)
             and close(outputs[k][1], outputs[c.meta["of"]][1], 1e-8, 1e-9) for k, c in enumerate(cases)
             if c.kind == "moved"]
    lines.append(Line("moving the whole edge rigidly leaves A and B unchanged (a local step turns with its pose)",
                      all(moved), "" if all(moved) else "the local Jacobians may not depend on where the edge is"))
    return lines


EXERCISE = Exercise("ex12_manifold_jacobians", (
    Task("exp_se2", 1, 1, _cases_exp, _judge_exp,
         references=("posegraph_lesson.core.se2.exp", "posegraph_lesson.core.se2.boxplus")),
    Task("local_jacobians", 2, 2, _cases_local, _judge_local,
         references=("posegraph_lesson.core.se2.between_jacobians_local", "posegraph_lesson.core.se2.retract_jacobian",
                     "posegraph_lesson.optimize.linearize.error_model")),
))
