"""Exercise 3: the analytic Jacobians of the between error.

Tasks: A = de/dx_i and B = de/dx_j (against central finite differences and the SymPy derivative)
and the sparse block row J_ij of one edge.
"""

from __future__ import annotations

import numpy as np

from ..core import se2
from .case_inputs import random_pose
from .comparisons import close, compare_line, count_failed, shape_line
from .hints import Mistake, recognise
from .judging import Case, Exercise, Line, Output, Task


def _edge_cases(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(6):
        cases.append(Case((random_pose(rng), random_pose(rng), random_pose(rng, spread=1.0))))
    for s in (1.0, -1.0):
        xi, z = random_pose(rng), random_pose(rng, spread=1.0)
        xj = random_pose(rng)
        xj[2] = se2.wrap(xi[2] + z[2] + s * (np.pi - 1e-3))
        cases.append(Case((xi, xj, z), "seam"))
    for _ in range(2):
        cases.append(Case((random_pose(rng, spread=100.0), random_pose(rng, spread=100.0),
                           random_pose(rng, spread=5.0)), "far"))
    return cases


_PARTIALS = ("x", "y", "theta")


def _unrotated(which: int, xi: np.ndarray, xj: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The Jacobian of the error without R(dtheta)^T in front of its translation part."""
    M = np.eye(3)
    c, s = np.cos(z[2]), np.sin(z[2])
    M[:2, :2] = [[c, -s], [s, c]]
    return M @ se2.between_jacobians(xi, xj, z)[which]


def _jacobian_mistakes(which: int) -> tuple[Mistake, ...]:
    own, other = ("A = de/dx_i", "B = de/dx_j")[which], ("B = de/dx_j", "A = de/dx_i")[which]
    return (
        Mistake(f"your matrix is {other}, the derivative with respect to the other pose; {own} is asked for",
                lambda xi, xj, z: se2.between_jacobians(xi, xj, z)[1 - which]),
        Mistake("your matrix has the opposite sign everywhere: e_ij = z_hat_ij - z, not z - z_hat_ij",
                lambda xi, xj, z: -se2.between_jacobians(xi, xj, z)[which]),
        Mistake("your matrix is the Jacobian of the error without R(dtheta)^T: the translation rows of e_ij are "
                "rotated into the measurement's frame, and so are their derivatives",
                lambda xi, xj, z: _unrotated(which, xi, xj, z)),
    )


def _judge_jacobian(which: int, cases: list[Case], outputs: list[Output]) -> list[Line]:
    from ..teach import symbolic  # only this judge needs SymPy (a second to import)

    label = "A = de/dx_i" if which == 0 else "B = de/dx_j"
    sub = "i" if which == 0 else "j"
    lines = [shape_line(outputs, [[(3, 3)]] * len(cases), f"returns a 3x3 matrix {label}")]
    if not lines[0].ok:
        return lines
    got = [o[0] for o in outputs]
    fd = [symbolic.finite_difference_jacobians(se2.between_error, *c.args)[which] for c in cases]
    bad_cols = set()
    flags = []
    for g, f in zip(got, fd, strict=True):
        col_ok = [bool(np.all(np.abs(g[:, k] - f[:, k]) <= 1e-5 * (1.0 + np.abs(f[:, k])))) for k in range(3)]
        bad_cols.update(k for k in range(3) if not col_ok[k])
        flags.append(all(col_ok))
    why = recognise(_jacobian_mistakes(which), cases, outputs) if bad_cols else ""
    if bad_cols and not why:
        names = ", ".join(f"d/d{_PARTIALS[k]}_{sub}" for k in sorted(bad_cols))
        why = f"column(s) {names} disagree with central finite differences ({count_failed(flags)} edges)"
    lines.append(Line(f"matches central finite differences at {len(cases)} seeded random edges "
                      "(also next to the +-pi seam and far from the origin)", all(flags), why))
    sym = symbolic.lambdify_jacobians()
    ref = [sym(*c.args)[which] for c in cases]
    lines.append(compare_line("matches the SymPy derivative of the lesson's e_ij (lambdified)",
                               list(zip(got, ref, strict=True)), "differs from the symbolic Jacobian", 1e-8, 1e-9))
    return lines


def _cases_edge_jacobian(rng: np.random.Generator) -> list[Case]:
    cases = []
    for k in range(6):
        n = int(rng.integers(3, 7))
        i, j = (int(v) for v in rng.choice(n, size=2, replace=False))
        if k == 0:
            i, j = max(i, j), min(i, j)  # an edge pointing "backwards"
        cases.append(Case((random_pose(rng), random_pose(rng), random_pose(rng, spread=1.0), i, j, n)))
    return cases


def _block_row(xi: np.ndarray, xj: np.ndarray, z: np.ndarray, i: int, j: int, n: int, swap: bool = False,
               stride: int = 3, a_first: bool = True) -> np.ndarray:
    """J_ij with A and B swapped, or placed at columns stride*i and stride*j (stride 1: not the pose's block;
    the blocks may then overlap, and the one written last wins)."""
    A, B = se2.between_jacobians(xi, xj, z)
    if swap:
        A, B = B, A
    J = np.zeros((3, 3 * n))
    for k in ((i, j) if a_first else (j, i)):
        J[:, stride * k : stride * k + 3] = A if k == i else B
    return J


_STRIDE_HINT = ("the blocks start at column i and j; pose k's block is columns 3k to 3k + 2 (the state vector is "
                "[x_0, y_0, theta_0, x_1, ...])")
_BLOCK_MISTAKES = (
    Mistake("A and B are swapped: A = de/dx_i goes in the column block of pose i, B in that of pose j",
            lambda *a: _block_row(*a, swap=True)),
    Mistake(_STRIDE_HINT, lambda *a: _block_row(*a, stride=1)),
    Mistake(_STRIDE_HINT, lambda *a: _block_row(*a, stride=1, a_first=False)),
)


def _judge_edge_jacobian(cases: list[Case], outputs: list[Output]) -> list[Line]:
    shapes = [[(3, 3 * c.args[5])] for c in cases]
    lines = [shape_line(outputs, shapes, "returns the 3 x 3N block row J_ij")]
    if not lines[0].ok:
        return lines
    zero_ok, blocks_ok = [], []
    for c, o in zip(cases, outputs, strict=True):
        xi, xj, z, i, j, n = c.args
        A, B = se2.between_jacobians(xi, xj, z)
        J = o[0]
        mask = np.ones(3 * n, bool)
        mask[3 * i : 3 * i + 3] = mask[3 * j : 3 * j + 3] = False
        zero_ok.append(bool(np.all(J[:, mask] == 0.0)))
        blocks_ok.append(close(J[:, 3 * i : 3 * i + 3], A) and close(J[:, 3 * j : 3 * j + 3], B))
    lines.append(Line("is zero outside the column blocks of poses i and j (sparsity)", all(zero_ok),
                      "" if all(zero_ok) else f"nonzeros outside the two blocks ({count_failed(zero_ok)} edges)"))
    hint = "" if all(zero_ok) and all(blocks_ok) else recognise(_BLOCK_MISTAKES, cases, outputs)
    lines.append(Line("holds A in the block of pose i and B in the block of pose j", all(blocks_ok),
                      "" if all(blocks_ok) else hint or f"the blocks are misplaced or wrong ({count_failed(blocks_ok)} "
                      "edges; the state vector is [x_0, y_0, theta_0, x_1, ...])"))
    if hint and not all(zero_ok):
        lines[-2] = Line(lines[-2].what, False, hint)
    return lines


def _judge_A(cases: list[Case], outputs: list[Output]) -> list[Line]:
    return _judge_jacobian(0, cases, outputs)


def _judge_B(cases: list[Case], outputs: list[Output]) -> list[Line]:
    return _judge_jacobian(1, cases, outputs)


_JACOBIANS = ("posegraph_lesson.core.se2.between_jacobians",)

EXERCISE = Exercise("ex03_jacobians", (
    Task("jacobian_A", 2, 1, _edge_cases, _judge_A, references=_JACOBIANS),
    Task("jacobian_B", 1, 1, _edge_cases, _judge_B, references=_JACOBIANS),
    Task("edge_jacobian", 1, 1, _cases_edge_jacobian, _judge_edge_jacobian, references=_JACOBIANS),
))
