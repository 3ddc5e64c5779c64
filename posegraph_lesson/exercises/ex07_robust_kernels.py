"""Exercise 7: robust kernels (notebook 13): the Huber and Cauchy weights and one IRLS step.

Tasks: ``huber_weight`` and ``cauchy_weight`` (the IRLS weight ``rho'(s)`` of a squared error
``s = e^T Omega e``, scale ``c`` in units of ``sqrt(s)``), checked by their properties and against
finite differences of the kernel's cost; ``irls_step`` (one Gauss-Newton step with each edge's
information scaled by its Cauchy weight, pose 0 anchored), checked against the weighted normal
equations, for invariance to scaling Omega and c together, and for ignoring a planted outlier.
"""

from __future__ import annotations

import numpy as np

from ..core import se2
from ..core.graph import PoseGraph
from ..core.synthetic import random_graph
from ..optimize import linearize
from .case_inputs import dense_normal_equations, scaled
from .comparisons import close, count_failed, shape_line
from .hints import Mistake, recognise
from .judging import Array, Case, Exercise, Line, Output, Task


def _rho(name: str, s: Array, c: float) -> Array:
    """The kernels' costs (the lesson's convention, rho(s) ~ s near 0), for the finite-difference check."""
    if name == "huber":
        r = np.sqrt(s)
        return np.where(r <= c, s, 2.0 * c * r - c * c)
    return c * c * np.log1p(s / (c * c))


def _cases_weight(rng: np.random.Generator) -> list[Case]:
    cases = []
    for c in (1.0, float(rng.uniform(0.5, 3.0)), float(rng.uniform(3.0, 10.0))):
        s = np.sort(np.concatenate([[0.0], 10.0 ** rng.uniform(-3, 4, 40)]))
        cases.append(Case((s, c), "sweep", {"c": c}))
    cases.append(Case((np.array(4.0), 1.0), "scalar"))
    c = float(rng.uniform(1.0, 3.0))
    cases.append(Case((np.array([c * c]), c), "at_scale", {"c": c}))
    s = 10.0 ** rng.uniform(-2, 3, 20)
    cases.append(Case((s, 2.0), "scale_a"))
    cases.append(Case((4.0 * s, 4.0), "scale_b"))  # s -> k^2 s with c -> k c: the same weights
    return cases


def _huber_on(s: Array, c: float, power: float) -> Array:
    """Huber's weight with s itself (power 1) or sqrt(s) (power 1/2, right) compared with c."""
    r = np.asarray(s, float) ** power
    return np.where(r <= c, 1.0, c / np.where(r <= c, 1.0, r))


_SQUARED = "s is the squared error e^T Omega e and c is in units of sqrt(s)"
_WEIGHT_MISTAKES = {
    "huber": (
        Mistake(f"you compared s with c: {_SQUARED}, so compare sqrt(s) with c and use w = c / sqrt(s) outside",
                lambda s, c: _huber_on(s, c, 1.0)),
        Mistake(f"outside the scale you used c / s: {_SQUARED}; the weight is c / sqrt(s)",
                lambda s, c: np.where(np.sqrt(np.asarray(s, float)) <= c, 1.0,
                                      c / np.maximum(np.asarray(s, float), 1e-300))),
    ),
    "cauchy": (
        Mistake(f"you used c where c^2 belongs: {_SQUARED}, so the weight is c^2 / (c^2 + s)",
                lambda s, c: c / (c + np.asarray(s, float))),
        Mistake("that is the square root of the Cauchy weight; w = c^2 / (c^2 + s) itself",
                lambda s, c: c / np.sqrt(c * c + np.asarray(s, float))),
    ),
}


def _with_hint(lines: list[Line], hint: str) -> list[Line]:
    """The first failing line says what the mistake is, the others what they checked."""
    if hint:
        k = next(k for k, line in enumerate(lines) if not line.ok)
        lines[k] = Line(lines[k].what, False, hint)
    return lines


def _judge_weight(name: str):
    def judge(cases: list[Case], outputs: list[Output]) -> list[Line]:
        lines = [shape_line(outputs, [[np.shape(c.args[0])] for c in cases], "returns one weight per squared error")]
        if not lines[0].ok:
            return lines
        sweeps = [(c, o[0]) for c, o in zip(cases, outputs, strict=True) if c.kind == "sweep"]
        ok = [bool(abs(w[0] - 1.0) < 1e-12) for _, w in sweeps]
        lines.append(Line("w(0) = 1 (near zero the kernel is least squares)", all(ok),
                          "" if all(ok) else "the weight of a zero error must be 1"))
        ok = [bool(np.all((w > 0) & (w <= 1 + 1e-12))) for _, w in sweeps]
        lines.append(Line("every weight lies in (0, 1]", all(ok), "" if all(ok) else "some weights are <= 0 or > 1"))
        ok = [bool(np.all(np.diff(w) <= 1e-12)) for _, w in sweeps]
        lines.append(Line("a larger error never gets a larger weight", all(ok),
                          "" if all(ok) else "the weight must not increase with s"))
        fd_ok = []
        for c, w in sweeps:
            s, cs = c.args[0][1:], c.meta["c"]
            keep = np.abs(s - cs * cs) > 1e-3 * cs * cs  # Huber's cost has a kink in its slope at s = c^2
            h = 1e-6 * s[keep]
            fd = (_rho(name, s[keep] + h, cs) - _rho(name, s[keep] - h, cs)) / (2 * h)
            fd_ok.append(close(w[1:][keep], fd, 1e-5, 1e-12))
        lines.append(Line("the weight is rho'(s), the slope of the kernel's cost (finite differences)", all(fd_ok),
                          "" if all(fd_ok) else f"not the derivative of the cost ({count_failed(fd_ok)} scales)"))
        if name == "huber":
            inside = [bool(np.all(w[c.args[0] <= c.meta["c"] ** 2] == 1.0)) for c, w in sweeps]
            force = [close((w * np.sqrt(c.args[0]))[c.args[0] > c.meta["c"] ** 2],
                           np.full(int((c.args[0] > c.meta["c"] ** 2).sum()), c.meta["c"]), 1e-9, 1e-12)
                     for c, w in sweeps]
            lines.append(Line("w = 1 for s <= c^2", all(inside),
                              "" if all(inside) else "inside the scale Huber is least squares"))
            lines.append(Line("outside, w sqrt(s) = c (a bounded pull)", all(force),
                              "" if all(force) else "outside the scale the weight must fall like c / sqrt(s)"))
        else:
            half = [float(o[0][0]) for c, o in zip(cases, outputs, strict=True) if c.kind == "at_scale"]
            ok = bool(half) and abs(half[0] - 0.5) < 1e-12
            lines.append(Line("w(c^2) = 1/2", ok, "" if ok else "at s = c^2 the Cauchy weight is one half"))
        a = [o[0] for c, o in zip(cases, outputs, strict=True) if c.kind == "scale_a"]
        b = [o[0] for c, o in zip(cases, outputs, strict=True) if c.kind == "scale_b"]
        ok = bool(a and b) and close(a[0], b[0], 1e-12, 1e-15)
        lines.append(Line("c is in units of sqrt(s): w(k^2 s; k c) = w(s; c)", ok,
                          "" if ok else "scaling the error and c together must not change the weight"))
        if all(line.ok for line in lines):
            return lines
        return _with_hint(lines, recognise(_WEIGHT_MISTAKES[name], cases, outputs))

    return judge


def _cauchy(s: Array, c: float) -> Array:
    return c * c / (c * c + s)


def _reference_step(graph: PoseGraph, x: Array, c: float) -> Array:
    """Poses (N, 3) after one Gauss-Newton step with Omega_k scaled by the Cauchy weight, pose 0 anchored."""
    w = _cauchy(linearize.edge_costs(graph, x), c)
    H, g = dense_normal_equations(scaled(graph, w), x, [0])
    return linearize.apply_increment(x, np.linalg.solve(H, -g), [0])


def _with_outlier(graph: PoseGraph, rng: np.random.Generator) -> PoseGraph:
    """The graph plus one loop closure 0 -> N-1 that claims the two ends are 36 m from where they are."""
    n = graph.n_poses
    z = se2.relative_pose(graph.poses[0], graph.poses[n - 1]) + np.array([30.0, -20.0, 2.0])
    z[2] = se2.wrap(z[2])
    return PoseGraph(graph.poses, np.r_[graph.i, 0], np.r_[graph.j, n - 1], np.vstack([graph.z, z]),
                     np.concatenate([graph.info, graph.info[-1:]]))


def _cases_step(rng: np.random.Generator) -> list[Case]:
    cases = []
    for _ in range(2):
        g, _ = random_graph(rng, n=7, loops=2)
        cases.append(Case((g, g.poses.copy(), 1.0), "random"))
        cases.append(Case((scaled(g, 9.0), g.poses.copy(), 3.0), "scaled"))  # Omega * 9 and c * 3: same step
        cases.append(Case((g, g.poses.copy(), 1e6), "huge_c"))
    g, _ = random_graph(rng, n=8, loops=2, offset=0.0)
    # Well-measured edges (every Omega >= 100 I): the wrong closure, 36 m off, is then unmistakable, and a correct
    # Cauchy step is held by the good edges (a random weak Omega could let even a down-weighted closure pull).
    g = scaled(g, max(1.0, 100.0 / float(np.linalg.eigvalsh(g.info).min())))
    clean_opt = _reference_step(g, g.poses, 1e6)  # a step towards the clean optimum
    bad = _with_outlier(g.with_poses(clean_opt), rng)
    cases.append(Case((bad, clean_opt, 1.0), "outlier", {"clean": g}))
    return cases


def _pose_gap(a: Array, b: Array) -> float:
    """Largest difference between two pose arrays (N, 3), headings compared modulo 2 pi."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[:, 2] = se2.wrap(d[:, 2])
    return float(np.abs(d).max())


def _judge_step(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[c.args[0].poses.shape] for c in cases], "returns the new poses, shape (N, 3)")]
    if not lines[0].ok:
        return lines
    anchored = [close(o[0][0], c.args[1][0], 0, 1e-12) for c, o in zip(cases, outputs, strict=True)]
    lines.append(Line("pose 0 stays where it is (anchored)", all(anchored), "" if all(anchored) else "pose 0 moved"))
    ref = [close(o[0], _reference_step(*c.args), 1e-6, 1e-9) for c, o in zip(cases, outputs, strict=True)]
    lines.append(Line("the step solves the normal equations with Omega_k scaled by the Cauchy weight w_k", all(ref),
                      "" if all(ref) else f"not the weighted Gauss-Newton step ({count_failed(ref)} graphs)"))
    pairs = [(o[0], outputs[k + 1][0]) for k, (c, o) in enumerate(zip(cases, outputs, strict=True))
             if c.kind == "random"]
    ok = [close(a, b, 1e-8, 1e-10) for a, b in pairs]
    lines.append(Line("scaling every Omega by k^2 and c by k leaves the step unchanged", all(ok),
                      "" if all(ok) else "the weights and the information must enter H and g together"))
    for c, o in zip(cases, outputs, strict=True):
        if c.kind != "outlier":
            continue
        bad, x, cs = c.args
        clean = c.meta["clean"].with_poses(x)
        pull = _pose_gap(o[0], _reference_step(clean, x, cs))  # what the wrong closure did
        ls_pull = _pose_gap(_reference_step(bad, x, 1e12), _reference_step(clean, x, 1e12))
        ok = pull < 0.01 * ls_pull
        lines.append(Line("a planted wrong loop closure pulls the step by under 1% of its pull on least squares", ok,
                          "" if ok else "the step follows the wrong closure: is its weight computed from its error?"))
    return lines


def _stub_step(graph: PoseGraph, poses: np.ndarray, c: float) -> np.ndarray:
    """The notebook's placeholder: the poses unchanged."""
    return np.array(poses, dtype=float)


_KERNEL_REFS = ("posegraph_lesson.optimize.robust.make_kernel", "posegraph_lesson.optimize.robust.robustify")

EXERCISE = Exercise("ex07_robust_kernels", (
    Task("huber_weight", 1, 1, _cases_weight, _judge_weight("huber"), references=_KERNEL_REFS),
    Task("cauchy_weight", 1, 1, _cases_weight, _judge_weight("cauchy"), references=_KERNEL_REFS),
    Task("irls_step", 2, 1, _cases_step, _judge_step,
         references=(*_KERNEL_REFS, "posegraph_lesson.optimize.solvers.gauss_newton",
                     "posegraph_lesson.optimize.solvers.levenberg_marquardt"), stub=_stub_step),
))
