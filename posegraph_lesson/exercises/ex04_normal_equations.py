"""Exercise 4: the normal equations (assembly, Problems 2 and 4).

Tasks: H and g assembled edge by edge with anchors left out, the quadratic model of F, and the
anchored one-edge Gauss-Newton step; Problems 2 and 4 are graded by hand.
"""

from __future__ import annotations

import numpy as np

from ..core import se2
from ..core.graph import PoseGraph
from ..core.synthetic import random_graph, random_information
from ..optimize import linearize
from .case_inputs import dense_normal_equations, random_pose, random_system, scaled
from .comparisons import close, count_failed, scalar_outputs, shape_line
from .hints import Mistake, recognise
from .judging import Array, Case, Exercise, Line, Manual, Output, Task


def _cases_assemble(rng: np.random.Generator) -> list[Case]:
    graph, _ = random_graph(rng, n=6, loops=2)
    x = graph.poses.copy()
    heavy = np.ones(graph.n_edges)
    loop = graph.n_edges - 1  # the last edge is a loop closure
    heavy[loop] = 1000.0
    cases = [
        Case((graph, x, [0]), "base"),
        Case((graph, x, [0, 0]), "duplicate"),
        Case((graph, x, [3]), "other_anchor"),
        Case((graph, x, []), "free"),
        Case((scaled(graph, 10.0), x, [0]), "scaled"),
        Case((scaled(graph, heavy), x, [0]), "heavy", {"edge": loop}),
    ]
    big, _ = random_graph(rng, n=9, loops=4)
    cases.append(Case((big, big.poses.copy(), [0]), "random"))
    return cases


def _free_size(case: Case) -> int:
    graph, _, fixed = case.args
    return 3 * (graph.n_poses - len(set(int(f) for f in fixed)))


def _gn_step(H: Array, g: Array) -> Array:
    return np.linalg.lstsq(H, -g, rcond=None)[0]


def _unweighted(graph: PoseGraph) -> PoseGraph:
    out = graph.copy()
    out.info = np.broadcast_to(np.eye(3), graph.info.shape).copy()
    return out


def _assembled(graph: PoseGraph, x: Array, fixed: list, mistake: str) -> tuple[Array, Array]:
    """(H, g) assembled with a classic mistake: no Omega anywhere ("no_omega"), g of the wrong sign ("sign")."""
    fixed = sorted(set(int(f) for f in fixed))
    if mistake == "no_omega":
        return dense_normal_equations(_unweighted(graph), x, fixed)
    H, g = dense_normal_equations(graph, x, fixed)
    return H, -g


_ASSEMBLE_MISTAKES = (
    Mistake("H and g ignore the information matrices: H = sum J^T Omega J and g = sum J^T Omega e",
            lambda g, x, f: _assembled(g, x, f, "no_omega")),
    Mistake("g has the wrong sign: g = sum_ij J_ij^T Omega_ij e_ij (half the gradient of F), and the step then "
            "solves H dx = -g", lambda g, x, f: _assembled(g, x, f, "sign")),
)


def _judge_assemble(cases: list[Case], outputs: list[Output]) -> list[Line]:
    shapes = [[(_free_size(c), _free_size(c)), (_free_size(c),)] for c in cases]
    lines = [shape_line(outputs, shapes, "returns H (n x n) and g (n,), n = 3 x (number of free poses), "
                         "anchored poses left out")]
    if not lines[0].ok:
        return lines
    hint = recognise(_ASSEMBLE_MISTAKES, cases, outputs, n_out=2)
    if hint:  # one classic mistake explains every case: say so once, not in every line it breaks
        return [*lines, Line("H = sum_ij J_ij^T Omega_ij J_ij and g = sum_ij J_ij^T Omega_ij e_ij", False, hint)]
    by = {c.kind: (c, o) for c, o in zip(cases, outputs, strict=True)}
    return [*lines, *_sum_lines(cases, outputs), *_property_lines(by)]


def _sum_lines(cases: list[Case], outputs: list[Output]) -> list[Line]:
    """H symmetric, H and g equal to the sums over the edges (with the classic mistakes named)."""
    lines = []
    refs = [dense_normal_equations(c.args[0], c.args[1], c.args[2]) for c in cases]
    sym = [close(o[0], o[0].T, 1e-10, 1e-9) for o in outputs]
    lines.append(Line("H is symmetric", all(sym), "H must equal its transpose (sum of J^T Omega J)"))
    okH = [close(o[0], r[0], 1e-7, 1e-8) for o, r in zip(outputs, refs, strict=True)]
    whyH = ""
    if not all(okH):
        k = okH.index(False)
        Hs, Hr = outputs[k][0], refs[k][0]
        yaw = np.zeros(Hr.shape, bool)
        yaw[2::3, 2::3] = True
        if close(Hs[~yaw], Hr[~yaw], 1e-7, 1e-8) and close(Hs[yaw], 2 * Hr[yaw], 1e-7, 1e-8):
            whyH = "the heading-heading entries are counted twice"
        else:
            whyH = f"H differs from sum_ij J_ij^T Omega_ij J_ij ({count_failed(okH)} cases)"
    lines.append(Line("H = sum_ij J_ij^T Omega_ij J_ij (free, anchored at pose 0 or 3, and scaled graphs)",
                      all(okH), whyH))
    okg = [close(o[1], r[1], 1e-7, 1e-8) for o, r in zip(outputs, refs, strict=True)]
    whyg = ""
    if not all(okg):
        k = okg.index(False)
        graph, x, fixed = cases[k].args
        plain = dense_normal_equations(_unweighted(graph), x, fixed)[1]
        whyg = ("g ignores the information matrices Omega_ij" if close(outputs[k][1], plain, 1e-7, 1e-8)
                else f"g differs from sum_ij J_ij^T Omega_ij e_ij ({count_failed(okg)} cases)")
    lines.append(Line("g = sum_ij J_ij^T Omega_ij e_ij", all(okg), whyg))
    return lines


def _property_lines(by: dict[str, tuple[Case, Output]]) -> list[Line]:
    """What H and g must do: 2 g the gradient, a repeated anchor harmless, the step scale-free, weights felt."""
    lines = []
    # Problem 2: 2 g is the gradient of F (finite differences on the free poses).
    c, o = by["base"]
    graph, x, fixed = c.args
    free = np.flatnonzero(linearize.variable_index(graph.n_poses, fixed) >= 0)
    h, grad = 1e-6, []
    for p in free:
        for d in range(3):
            step = np.zeros_like(x)
            step[p, d] = h
            grad.append((linearize.cost(graph, x + step) - linearize.cost(graph, x - step)) / (2 * h))
    ok = close(2 * o[1], np.array(grad), 1e-4, 1e-5)
    lines.append(Line("2 g is the gradient of F (central differences; Problem 2)", ok,
                      "" if ok else "2 g does not match the numerical gradient of F"))
    ok = close(by["duplicate"][1][0], by["base"][1][0], 1e-12, 1e-12) and close(
        by["duplicate"][1][1], by["base"][1][1], 1e-12, 1e-12)
    lines.append(Line("listing the anchor twice changes nothing (no duplicated anchor node)", ok,
                      "" if ok else "anchoring pose 0 twice gave a different H or g"))
    step_base = _gn_step(*by["base"][1])
    step_scaled = _gn_step(*by["scaled"][1])
    ok = close(step_scaled, step_base, 1e-6, 1e-9)
    lines.append(Line("scaling every Omega by 10 leaves the Gauss-Newton step (the minimiser) unchanged", ok,
                      "" if ok else "the step H^-1 g changed: H and g must scale alike (is Omega in both?)"))
    c_h, o_h = by["heavy"]
    k = c_h.meta["edge"]
    graph, x0, fixed = c.args
    i, j = int(graph.i[k]), int(graph.j[k])
    e = se2.between_error(x0[i], x0[j], graph.z[k])
    A, B = se2.between_jacobians(x0[i], x0[j], graph.z[k])
    idx = linearize.variable_index(graph.n_poses, fixed)
    res = []
    for step in (step_base, _gn_step(*o_h)):
        d = np.zeros((graph.n_poses, 3))
        d[idx >= 0] = step.reshape(-1, 3)
        r = e + A @ d[i] + B @ d[j]  # the edge's linearized residual after the step
        res.append(float(r @ graph.info[k] @ r))
    # A clear margin, not a rounding-level difference: weights that never reach the step leave the two
    # residuals equal up to the last bits, which then decide a bare "<" either way.
    ok = res[1] < 0.5 * res[0]
    lines.append(Line("raising one loop closure's weight 1000x pulls the step toward satisfying it", ok,
                      "" if ok else "the heavier edge is not fitted better: the weights do not reach the step"))
    return lines


def _cases_model(rng: np.random.Generator) -> list[Case]:
    cases = []
    for k in range(5):
        H, g = random_system(rng)
        n = len(g)
        F = float(rng.uniform(1.0, 50.0))
        cases.append(Case((F, g, H, rng.normal(size=n)), "random", {"group": k}))
        star = -np.linalg.solve(H, g)
        cases.append(Case((F, g, H, star), "star", {"group": k}))
        for _ in range(2):
            cases.append(Case((F, g, H, star + 1e-3 * rng.normal(size=n)), "near", {"group": k}))
    return cases


_MODEL_MISTAKES = (
    Mistake("that is the model of F/2; this course's F = sum e^T Omega e has no factor 1/2",
            lambda F, g, H, dx: F + g @ dx + 0.5 * dx @ H @ dx),
    Mistake("the linear term lacks its factor 2: F(x + dx) ~ F + 2 g^T dx + dx^T H dx with this course's g",
            lambda F, g, H, dx: F + g @ dx + dx @ H @ dx),
    Mistake("the linear term has the wrong sign: it is + 2 g^T dx", lambda F, g, H, dx: F - 2 * g @ dx + dx @ H @ dx),
)


def _judge_model(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines, got = scalar_outputs(outputs, "returns one number")
    if got is None:
        return lines
    refs = [F + 2 * g @ dx + dx @ H @ dx for F, g, H, dx in (c.args for c in cases)]
    ok = [close(a, b, 1e-9, 1e-9) for a, b in zip(got, refs, strict=True)]
    why = "" if all(ok) else (recognise(_MODEL_MISTAKES, cases, outputs) or
                              f"your model differs from F(x + dx) expanded to second order ({count_failed(ok)} cases)")
    lines.append(Line("equals sum_ij ||e_ij + J_ij dx||^2_Omega written with F, g and H", all(ok), why))
    groups = {c.meta["group"] for c in cases}
    mins = []
    for grp in groups:
        star = [v for c, v in zip(cases, got, strict=True) if c.meta["group"] == grp and c.kind == "star"]
        near = [v for c, v in zip(cases, got, strict=True) if c.meta["group"] == grp and c.kind == "near"]
        mins.append(all(star[0] <= v + 1e-12 for v in near))
    lines.append(Line("is smallest at the solution of H dx = -g", all(mins),
                      "" if all(mins) else "nearby steps give a smaller model value"))
    return lines


def _cases_anchored(rng: np.random.Generator) -> list[Case]:
    cases = []
    for k in range(6):
        x0, x1 = random_pose(rng), random_pose(rng)
        forward = k % 2 == 0
        i, j = (0, 1) if forward else (1, 0)
        truth = np.stack([x0, x1])
        z = se2.relative_pose(truth[i], truth[j]) + rng.normal(0.0, [0.2, 0.2, 0.1])
        z[2] = se2.wrap(z[2])
        est = truth + rng.normal(0.0, [0.05, 0.05, 0.02], (2, 3))
        graph = PoseGraph(est, [i], [j], [z], random_information(rng, 1))
        cases.append(Case((graph, est.copy()), "forward" if forward else "backward", {"pair": k}))
        cases.append(Case((scaled(graph, 100.0), est.copy()), "scaled", {"pair": k}))
    return cases


def _step_mistake(graph: PoseGraph, x: Array, sign: float = 1.0) -> Array:
    """The anchored step with the sign of the right-hand side flipped."""
    H, g = dense_normal_equations(graph, x, [0])
    return np.linalg.solve(H, -sign * g)


_STEP_MISTAKES = (
    Mistake("your step goes uphill: it solves H dx = +g; the Gauss-Newton step solves H dx = -g",
            lambda g, x: _step_mistake(g, x, sign=-1.0)),
)


def _judge_anchored(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[(3,)]] * len(cases), "returns dx_1, a 3-vector")]
    if not lines[0].ok:
        return lines
    lin, ref = [], []
    for c, o in zip(cases, outputs, strict=True):
        graph, x = c.args
        e = linearize.residuals(graph, x)[0]
        A, B = se2.between_jacobians(x[graph.i[0]], x[graph.j[0]], graph.z[0])
        J1 = B if graph.j[0] == 1 else A
        lin.append(float(np.linalg.norm(e + J1 @ o[0])) <= 1e-8 * (1 + float(np.linalg.norm(e))))
        H, g = dense_normal_equations(graph, x, [0])
        ref.append(close(o[0], np.linalg.solve(H, -g), 1e-7, 1e-10))
    fwd = [ok for c, ok in zip(cases, lin, strict=True) if c.kind != "backward"]
    bwd = [ok for c, ok in zip(cases, lin, strict=True) if c.kind == "backward"]
    lines.append(Line("the step zeroes the linearized residual e + J_1 dx_1 for an edge 0 -> 1", all(fwd),
                      "" if all(fwd) else "e + J_1 dx_1 is not zero: J_1 is the Jacobian with respect to pose 1"))
    lines.append(Line("... and for an edge 1 -> 0 (pose 1 is then the edge's first pose)", all(bwd),
                      "" if all(bwd) else "for an edge 1 -> 0, pose 1 enters through the other Jacobian"))
    why = "" if all(ref) else (recognise(_STEP_MISTAKES, cases, outputs)
                               or f"not the Gauss-Newton step ({count_failed(ref)} graphs)")
    lines.append(Line("solves (J_1^T Omega J_1) dx_1 = -J_1^T Omega e, with pose 0 anchored", all(ref), why))
    return lines


_ASSEMBLY = ("posegraph_lesson.optimize.linearize.normal_equations",
             "posegraph_lesson.optimize.linearize.normal_equations_loop")

EXERCISE = Exercise("ex04_normal_equations", (
    Task("assemble", 3, 2, _cases_assemble, _judge_assemble, references=_ASSEMBLY),
    Task("quadratic_model", 1, 1, _cases_model, _judge_model),
    Task("anchored_step", 2, 1, _cases_anchored, _judge_anchored,
         references=(*_ASSEMBLY, "posegraph_lesson.optimize.solvers.gauss_newton")),
), manual=(Manual("problem2", 1), Manual("problem4", 1)))
