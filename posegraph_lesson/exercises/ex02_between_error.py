"""Exercise 2: angle wrapping, relative poses and the between-factor error.

Tasks: ``wrap`` (the interval (-pi, pi]), ``relative_pose`` (inverse(x_i) (+) x_j) and the lesson's
``e_ij``, probed at the +-pi seam and with whole turns added to the headings.
"""

from __future__ import annotations

import numpy as np

from ..core import se2
from .case_inputs import random_pose
from .comparisons import angle_close, close, count_failed, shape_line
from .hints import Mistake, recognise, with_angle
from .judging import Case, Exercise, Line, Output, Task


def _cases_wrap(rng: np.random.Generator) -> list[Case]:
    seam = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, 0.0, np.pi - 1e-9, -np.pi + 1e-9])
    return [
        Case((rng.uniform(-20, 20, 25),)),
        Case((rng.uniform(-3, 3, (4, 3)),)),
        Case((seam,), "seam"),
        Case((float(rng.uniform(4, 9)),), "scalar"),
    ]


def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


_WRAP_MISTAKES = (
    Mistake("your results lie in [-pi, pi): pi goes to -pi; this course's interval is (-pi, pi], closed at +pi",
            lambda a: np.mod(np.asarray(a, float) + np.pi, 2 * np.pi) - np.pi),
    Mistake("np.arctan2(sin, cos) returns -pi for some inputs (a sine that rounds to -0.0): map -pi to +pi",
            lambda a: np.arctan2(np.sin(np.asarray(a, float)), np.cos(np.asarray(a, float)))),
    Mistake("you remove at most one turn: an angle like 20 rad needs several (np.mod does it in one go)",
            lambda a: np.where(np.asarray(a, float) > np.pi, np.asarray(a, float) - 2 * np.pi,
                               np.where(np.asarray(a, float) <= -np.pi, np.asarray(a, float) + 2 * np.pi,
                                        np.asarray(a, float)))),
)


def _judge_wrap(cases: list[Case], outputs: list[Output]) -> list[Line]:
    shapes = [[np.shape(c.args[0])] for c in cases]
    lines = [shape_line(outputs, shapes, "returns an array of the input's shape (a 0-d array for a number)")]
    if not lines[0].ok:
        return lines
    got = [o[0] for o in outputs]
    inside = [bool(np.all((g > -np.pi) & (g <= np.pi))) for g in got]
    lines.append(Line("every result lies in (-pi, pi]", all(inside),
                      "some results are outside (-pi, pi] (note: -pi itself is outside; it wraps to +pi)"))
    turns = [np.asarray(c.args[0], float) - g for c, g in zip(cases, got, strict=True)]
    mult = [bool(np.all(np.abs(t / (2 * np.pi) - np.round(t / (2 * np.pi))) < 1e-9)) for t in turns]
    lines.append(Line("every result differs from its input by a whole number of turns (2 pi k)", all(mult),
                      "wrapping may only add or subtract multiples of 2 pi"))
    seam = [g for c, g in zip(cases, got, strict=True) if c.kind == "seam"]
    ok = bool(seam) and bool(np.isclose(seam[0][0], np.pi) and np.isclose(seam[0][1], np.pi))
    lines.append(Line("pi and -pi both wrap to +pi", ok, "the interval is closed at +pi and open at -pi"))
    hint = "" if all(line.ok for line in lines) else recognise(_WRAP_MISTAKES, cases, outputs)
    if hint:  # the first failing line says what the mistake is, the others what they checked
        k = next(k for k, line in enumerate(lines) if not line.ok)
        lines[k] = Line(lines[k].what, False, hint)
    return lines


def _cases_relative(rng: np.random.Generator) -> list[Case]:
    cases = [Case((random_pose(rng), random_pose(rng))) for _ in range(6)]
    for _ in range(2):
        p = random_pose(rng)
        cases.append(Case((p, p.copy()), "same"))
    for s in (1.0, -1.0):  # headings on either side of the seam: the difference must be wrapped
        a, b = random_pose(rng), random_pose(rng)
        a[2], b[2] = s * 3.0, -s * 3.0
        cases.append(Case((a, b), "seam"))
    return cases


def _relative_with(rotate: str, sign: float = 1.0, frame: int = 0):
    """A relative pose whose translation is rotated by R(theta) ("R"), R(theta)^T ("RT") or not at all,
    theta the heading of pose i (frame 0) or of pose j (frame 1)."""
    def answer(xi: np.ndarray, xj: np.ndarray) -> np.ndarray:
        d, theta = sign * (xj[:2] - xi[:2]), (xi, xj)[frame][2]
        t = {"R": _rot(theta) @ d, "RT": _rot(theta).T @ d, "none": d}[rotate]
        return np.array([t[0], t[1], se2.wrap(xj[2] - xi[2])])
    return answer


_RELATIVE_MISTAKES = (
    Mistake("you rotated by R(theta_i); expressing t_j - t_i in the frame of pose i takes its transpose, "
            "R(theta_i)^T", _relative_with("R")),
    Mistake("the translation is not rotated into the frame of pose i: multiply by R(theta_i)^T",
            _relative_with("none")),
    Mistake("the sign of the translation is flipped: it is t_j - t_i (from pose i to pose j)",
            _relative_with("RT", -1.0)),
    Mistake("you used the heading of pose j; the frame of pose i is R(theta_i)^T", _relative_with("RT", frame=1)),
)


def _wrapped_line(outputs: list[Output], what: str, why: str) -> Line:
    """The verdict that the angle (the third entry) of every result lies in (-pi, pi]."""
    return Line(what, all(-np.pi < float(o[0][2]) <= np.pi for o in outputs), why)


def _agree(cases: list[Case], outputs: list[Output], reference) -> tuple[list[bool], list[bool]]:
    """Per case: does the translation part equal the reference's, and the angle up to whole turns?"""
    refs = [reference(*c.args) for c in cases]
    return ([close(o[0][:2], r[:2]) for o, r in zip(outputs, refs, strict=True)],
            [angle_close(o[0][2], r[2]) for o, r in zip(outputs, refs, strict=True)])


def _judge_relative(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[(3,)]] * len(cases), "returns a 3-vector [dx, dy, dtheta]")]
    if not lines[0].ok:
        return lines
    same = [o[0] for c, o in zip(cases, outputs, strict=True) if c.kind == "same"]
    lines.append(Line("a pose relative to itself is [0, 0, 0]", all(close(s, np.zeros(3)) for s in same),
                      "inverse(x) (+) x must be the identity"))
    lines.append(_wrapped_line(outputs, "the heading difference is wrapped to (-pi, pi]",
                               "the heading difference must be wrapped"))
    ok_t, ok_a = _agree(cases, outputs, se2.relative_pose)
    why_t = "" if all(ok_t) else (recognise(_RELATIVE_MISTAKES, cases, outputs, compare=with_angle)
                                  or f"the translation part is wrong ({count_failed(ok_t)} cases)")
    lines.append(Line("the translation is t_j - t_i expressed in the frame of pose i", all(ok_t), why_t))
    lines.append(Line("the heading part is theta_j - theta_i", all(ok_a),
                      "" if all(ok_a) else f"the heading part is wrong ({count_failed(ok_a)} cases)"))
    return lines


def _cases_between(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(6):
        xi, xj = random_pose(rng), random_pose(rng)
        z = se2.relative_pose(xi, xj) + rng.normal(0.0, [0.3, 0.3, 0.2])
        z[2] = se2.wrap(z[2])
        cases.append(Case((xi, xj, z)))
    for _ in range(3):
        xi, xj = random_pose(rng), random_pose(rng)
        cases.append(Case((xi, xj, se2.relative_pose(xi, xj)), "truth"))
    for p in range(3):
        xi, xj = random_pose(rng), random_pose(rng)
        z = se2.relative_pose(xi, xj) + rng.normal(0.0, [0.3, 0.3, 0.2])
        turn = np.array([0.0, 0.0, 2 * np.pi])
        cases.append(Case((xi, xj, z), "turn_a", {"pair": p}))
        cases.append(Case((xi + turn, xj - turn, z + turn), "turn_b", {"pair": p}))
    for s in (1.0, -1.0):  # error angle just inside the seam
        xi, z = random_pose(rng), random_pose(rng, spread=1.0)
        xj = random_pose(rng)
        xj[2] = se2.wrap(xi[2] + z[2] + s * (np.pi - 1e-3))
        cases.append(Case((xi, xj, z), "seam"))
    return cases


def _between_with(rotate: str, sign: float = 1.0):
    """The between-error with the measurement's rotation R(dtheta)^T ("RT"), R(dtheta) ("R") or none."""
    def answer(xi: np.ndarray, xj: np.ndarray, z: np.ndarray) -> np.ndarray:
        d = sign * (se2.relative_pose(xi, xj)[:2] - z[:2])
        t = {"R": _rot(z[2]) @ d, "RT": _rot(z[2]).T @ d, "none": d}[rotate]
        return np.array([t[0], t[1], se2.wrap(sign * (xj[2] - xi[2] - z[2]))])
    return answer


_BETWEEN_MISTAKES = (
    Mistake("your translation error is not expressed in the measurement's frame (look at R(dtheta)^T)",
            _between_with("none")),
    Mistake("you rotated by R(dtheta); the lesson's e_ij rotates by its transpose, R(dtheta)^T", _between_with("R")),
    Mistake("the sign is flipped: e_ij is the prediction minus the measurement (z_hat_ij - z), not z - z_hat_ij",
            _between_with("RT", -1.0)),
)


def _judge_between(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[(3,)]] * len(cases), "returns a 3-vector for one edge")]
    if not lines[0].ok:
        return lines
    truth = [o[0] for c, o in zip(cases, outputs, strict=True) if c.kind == "truth"]
    ok = [close(t, np.zeros(3), 0, 1e-9) for t in truth]
    lines.append(Line("the residual is zero at the truth (z = z_hat)", all(ok),
                      "" if all(ok) else f"nonzero residual with an exact measurement ({count_failed(ok)} edges)"))
    a = {c.meta["pair"]: o[0] for c, o in zip(cases, outputs, strict=True) if c.kind == "turn_a"}
    b = {c.meta["pair"]: o[0] for c, o in zip(cases, outputs, strict=True) if c.kind == "turn_b"}
    ok = [close(a[p], b[p], 1e-9, 1e-9) for p in a]
    lines.append(Line("theta and theta + 2 pi (in x_i, x_j or z) give the same residual", all(ok),
                      "" if all(ok) else
                      "adding full turns to the headings changed the residual: wrap the angle error"))
    lines.append(_wrapped_line(outputs, "the angle error is wrapped to (-pi, pi]",
                               "some angle errors lie outside (-pi, pi]"))
    ok_t, ok_a = _agree(cases, outputs, se2.between_error)
    hint = recognise(_BETWEEN_MISTAKES, cases, outputs, compare=with_angle) if not all(ok_t) else ""
    why = hint or ("" if all(ok_t) else
                   f"the translation part differs from the lesson's e_ij ({count_failed(ok_t)} edges)")
    lines.append(Line("the translation part matches the lesson's e_ij at random edges", all(ok_t), why))
    lines.append(Line("the angle part matches the lesson's e_ij, also next to the +-pi seam", all(ok_a),
                      "" if all(ok_a) else hint or f"the angle part is wrong ({count_failed(ok_a)} edges)"))
    return lines


EXERCISE = Exercise("ex02_between_error", (
    Task("wrap", 1, 1, _cases_wrap, _judge_wrap, references=("posegraph_lesson.core.se2.wrap",)),
    Task("relative_pose", 1, 1, _cases_relative, _judge_relative,
         references=("posegraph_lesson.core.se2.relative_pose",)),
    Task("between_error", 2, 1, _cases_between, _judge_between,
         references=("posegraph_lesson.core.se2.between_error", "posegraph_lesson.optimize.linearize.residuals")),
))
