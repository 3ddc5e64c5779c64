"""What the check cell tells a student: the grader's tripwire, "not written yet", the line that raised, the hints.

- The check cell runs the student's function under the grader's own call tracer (one implementation,
  ``judging.RUNNER_SRC``): a function that reaches the package's implementation of its task fails there with
  the grader's feedback line, however it was reached.
- Every untouched placeholder (the stubs of ``exercises/``) gets the one line "not written yet".
- An exception inside the student's function is reported with the student's line.
- Each classic mistake of a task gets its own hint (below, one test per mistake).
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from posegraph_lesson import exercises, se2
from posegraph_lesson.exercises import catalogue, judging
from posegraph_lesson.grading import generator

ROOT = Path(__file__).resolve().parents[1]
ALL_TASKS = [(ex, t.name) for ex, tasks in exercises.EXERCISES.items() for t in tasks]


def namespace(exercise: str, *, stub: bool = False) -> dict:
    """The functions a notebook defines (its non-check code cells run in one namespace)."""
    nb = json.loads((ROOT / "solutions" / f"{exercise}.ipynb").read_text(encoding="utf-8"))
    ns: dict = {}
    for cell in nb["cells"]:
        meta = cell["metadata"].get("posegraph_lesson", {})
        if cell["cell_type"] != "code" or meta.get("role") == "check":
            continue
        src = "".join(cell["source"]) if isinstance(cell["source"], list) else cell["source"]
        exec(compile(generator.strip_source(src) if stub else src, exercise, "exec"), ns)
    return ns


@pytest.fixture(scope="module")
def solved() -> dict[str, dict]:
    return {ex: namespace(ex) for ex in exercises.EXERCISES}


@pytest.fixture(scope="module")
def stubs() -> dict[str, dict]:
    return {ex: namespace(ex, stub=True) for ex in exercises.EXERCISES}


def student(source: str, tmp_path: Path, name: str, **env) -> object:
    """A function defined in a file of its own (as a notebook cell is), so tracebacks have its lines."""
    path = tmp_path / "cell.py"
    path.write_text(textwrap.dedent(source).lstrip("\n"), encoding="utf-8")
    ns = {"np": np, "se2": se2, **env}
    exec(compile(path.read_text(), str(path), "exec"), ns)
    return ns[name]


def why(result: judging.TaskResult) -> str:
    """The reasons of the failed lines, one string."""
    return " | ".join(line.why for line in result.lines if not line.ok)


# --- the tripwire, in the check cell -------------------------------------------------------------------------


@pytest.mark.parametrize("source", [
    "def wrap(a):\n    return se2.wrap(a)\n",
    "from posegraph_lesson.core import se2 as other\n\ndef wrap(a):\n    return other.wrap(a)\n",
    "import posegraph_lesson\n\ndef wrap(a):\n    f = getattr(posegraph_lesson.se2, 'wr' + 'ap')\n    return f(a)\n",
])
def test_check_cell_flags_a_wrapper_of_the_reference(source, tmp_path):
    fn = student(source, tmp_path, "wrap")
    r = exercises.run_check("ex02_between_error", "wrap", fn)
    assert not r.passed and len(r.lines) == 1
    assert r.lines[0].why == judging.tripwire_line(r.task, ["posegraph_lesson.core.se2.wrap"], False).why
    assert "posegraph_lesson.core.se2.wrap, the package's implementation of this task" in r.report()


def test_check_cell_flags_a_reference_reached_indirectly(tmp_path):
    fn = student("""
        from posegraph_lesson import linearize
        from posegraph_lesson.core.graph import PoseGraph

        def between_error(xi, xj, z):
            g = PoseGraph(np.stack([xi, xj]), [0], [1], [z], np.eye(3)[None])
            return linearize.residuals(g, g.poses)[0]
        """, tmp_path, "between_error")
    r = exercises.run_check("ex02_between_error", "between_error", fn)
    assert not r.passed and "posegraph_lesson.optimize.linearize.residuals" in why(r)


def test_check_cell_notices_tracing_switched_off(tmp_path):
    fn = student("""
        import sys

        def wrap(a):
            sys.setprofile(None)
            return np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)
        """, tmp_path, "wrap")
    r = exercises.run_check("ex02_between_error", "wrap", fn)
    assert not r.passed and "switched off the call tracing" in why(r)


def test_check_cell_restores_a_profiler_it_found():
    import sys

    def mine(frame, event, arg):
        return None

    sys.setprofile(mine)
    try:
        exercises.run_check("ex02_between_error", "wrap", lambda a: np.asarray(a, float))
        assert sys.getprofile() is mine
    finally:
        sys.setprofile(None)


def test_own_code_is_not_flagged(solved):
    r = exercises.run_check("ex02_between_error", "between_error", solved["ex02_between_error"]["between_error"])
    assert r.passed


# --- an untouched placeholder ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("exercise", "name"), ALL_TASKS)
def test_untouched_stub_is_not_written_yet(stubs, exercise, name):
    fn = stubs[exercise][exercises.get_task(exercise, name).function]
    r = exercises.run_check(exercise, name, fn)
    assert [(line.ok, line.why) for line in r.lines] == [(False, judging.not_written_line(r.task).why)], r.report()


@pytest.mark.parametrize(("exercise", "name"), ALL_TASKS)
def test_a_solution_is_never_taken_for_the_stub(solved, exercise, name):
    task = exercises.get_task(exercise, name)
    for seed in (None, 7):
        cases = task.make_cases(np.random.default_rng(seed))
        outs = judging.run_cases(solved[exercise][task.function], cases, task.n_out)
        assert not judging.is_stub(task, cases, outs)


# --- an exception in the student's code ------------------------------------------------------------------------


def test_an_exception_names_the_students_line(tmp_path):
    fn = student("""
        def helper(x):
            return x[5]


        def relative_pose(xi, xj):
            d = xj - xi
            return helper(d)
        """, tmp_path, "relative_pose")
    r = exercises.run_check("ex02_between_error", "relative_pose", fn)
    text = why(r)
    assert "raised IndexError" in text and "in helper(), line 2 of cell.py: return x[5]" in text


def test_an_exception_inside_numpy_names_the_students_call(tmp_path):
    fn = student("""
        def relative_pose(xi, xj):
            R = se2.rot(xi[2])
            return np.linalg.solve(R, xj)
        """, tmp_path, "relative_pose")
    r = exercises.run_check("ex02_between_error", "relative_pose", fn)
    assert "in relative_pose(), line 3 of cell.py: return np.linalg.solve(R, xj)" in why(r)


# --- classic mistakes: each gets its own hint ------------------------------------------------------------------
# (exercise, task, the student's wrong function, a phrase of the hint it must get). The wrong functions are written
# here independently of the judges' own list of mistakes.
R = "def R(t):\n    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])\n\n\n"
WRAP = "def wrap(a):\n    return np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)\n\n\n"
MISTAKES = [
    ("ex02_between_error", "wrap", "def wrap(a):\n    return (np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi\n",
     "[-pi, pi)"),
    ("ex02_between_error", "wrap",
     "def wrap(a):\n    a = np.asarray(a, float)\n    return np.arctan2(np.sin(a), np.cos(a))\n",
     "np.arctan2"),
    ("ex02_between_error", "wrap", "def wrap(a):\n    a = np.asarray(a, float)\n"
     "    return np.where(a > np.pi, a - 2 * np.pi, np.where(a <= -np.pi, a + 2 * np.pi, a))\n",
     "at most one turn"),
    ("ex02_between_error", "relative_pose", R + WRAP + "def relative_pose(xi, xj):\n"
     "    t = R(xi[2]) @ (xj[:2] - xi[:2])\n    return np.array([*t, wrap(xj[2] - xi[2])])\n",
     "you rotated by R(theta_i)"),
    ("ex02_between_error", "relative_pose", WRAP + "def relative_pose(xi, xj):\n"
     "    t = xj[:2] - xi[:2]\n    return np.array([*t, wrap(xj[2] - xi[2])])\n",
     "not rotated into the frame"),
    ("ex02_between_error", "relative_pose", R + WRAP + "def relative_pose(xi, xj):\n"
     "    t = R(xi[2]).T @ (xi[:2] - xj[:2])\n    return np.array([*t, wrap(xj[2] - xi[2])])\n",
     "sign of the translation"),
    ("ex02_between_error", "relative_pose", R + WRAP + "def relative_pose(xi, xj):\n"
     "    t = R(xj[2]).T @ (xj[:2] - xi[:2])\n    return np.array([*t, wrap(xj[2] - xi[2])])\n",
     "heading of pose j"),
    ("ex02_between_error", "between_error", R + WRAP + "def between_error(xi, xj, z):\n"
     "    t = R(xi[2]).T @ (xj[:2] - xi[:2]) - z[:2]\n    return np.array([*t, wrap(xj[2] - xi[2] - z[2])])\n",
     "not expressed in the measurement's frame"),
    ("ex02_between_error", "between_error", R + WRAP + "def between_error(xi, xj, z):\n"
     "    t = R(z[2]) @ (R(xi[2]).T @ (xj[:2] - xi[:2]) - z[:2])\n"
     "    return np.array([*t, wrap(xj[2] - xi[2] - z[2])])\n",
     "you rotated by R(dtheta)"),
    ("ex02_between_error", "between_error", R + WRAP + "def between_error(xi, xj, z):\n"
     "    t = R(z[2]).T @ (z[:2] - R(xi[2]).T @ (xj[:2] - xi[:2]))\n"
     "    return np.array([*t, wrap(z[2] - xj[2] + xi[2])])\n",
     "the sign is flipped"),
]

RES = ("from posegraph_lesson import linearize\n\n\n")
MISTAKES += [
    ("ex01_map_objective", "weighted_squared_error", RES + "def weighted_squared_error(graph, poses):\n"
     "    e = linearize.residuals(graph, poses)\n    return 0.5 * float(np.einsum('ki,kij,kj->', e, graph.info, e))\n",
     "half of F"),
    ("ex01_map_objective", "weighted_squared_error", RES + "def weighted_squared_error(graph, poses):\n"
     "    e = linearize.residuals(graph, poses)\n    return float(np.sum(e * e))\n",
     "ignores the information matrices"),
    ("ex01_map_objective", "weighted_squared_error", RES + "def weighted_squared_error(graph, poses):\n"
     "    e = linearize.residuals(graph, poses)\n"
     "    return float(sum(e[k] @ np.linalg.inv(graph.info[k]) @ e[k] for k in range(len(e))))\n",
     "you weighted with Sigma_ij"),
]
NLL = (RES + "def F(graph, poses):\n    e = linearize.residuals(graph, poses)\n"
       "    return float(np.einsum('ki,kij,kj->', e, graph.info, e))\n\n\n"
       "def C(graph, two_pi=True, sign=1.0):\n"
       "    return sum((1.5 * np.log(2 * np.pi) if two_pi else 0.0)"
       " + 0.5 * sign * np.log(np.linalg.det(np.linalg.inv(W))) for W in graph.info)\n\n\n")
MISTAKES += [
    ("ex01_map_objective", "negative_log_likelihood", NLL + "def negative_log_likelihood(graph, poses):\n"
     "    return F(graph, poses) / 2\n", "F/2: the Gaussian's normalising constant is missing"),
    ("ex01_map_objective", "negative_log_likelihood", NLL + "def negative_log_likelihood(graph, poses):\n"
     "    return F(graph, poses) / 2 + C(graph, two_pi=False)\n", "no (3/2) log(2 pi)"),
    ("ex01_map_objective", "negative_log_likelihood", NLL + "def negative_log_likelihood(graph, poses):\n"
     "    return F(graph, poses) / 2 + C(graph, sign=-1.0)\n", "log det Omega where"),
    ("ex01_map_objective", "nll_constant", NLL + "def nll_constant(graph):\n    return C(graph, two_pi=False)\n",
     "no (3/2) log(2 pi)"),
    ("ex01_map_objective", "nll_constant", NLL + "def nll_constant(graph):\n    return C(graph, sign=-1.0)\n",
     "log det Omega where"),
    ("ex01_map_objective", "nll_constant", NLL + "def nll_constant(graph):\n"
     "    return 1.5 * np.log(2 * np.pi) + 0.5 * np.log(np.linalg.det(np.linalg.inv(graph.info[0])))\n",
     "one edge's"),
]
JAC = ("from posegraph_lesson import se2 as _s\n\n\n"
       "def _AB(xi, xj, z):\n    return _s.between_jacobians(xi, xj, z)\n\n\n")
MISTAKES += [  # (the tripwire is not on se2.between_jacobians here: these tests only probe the hints)
    ("ex03_jacobians", "jacobian_A", JAC + "def jacobian_A(xi, xj, z):\n    return _AB(xi, xj, z)[1]\n",
     "the derivative with respect to the other pose"),
    ("ex03_jacobians", "jacobian_B", JAC + "def jacobian_B(xi, xj, z):\n    return -_AB(xi, xj, z)[1]\n",
     "opposite sign everywhere"),
    ("ex03_jacobians", "jacobian_A", JAC + R + "def jacobian_A(xi, xj, z):\n"
     "    M = np.eye(3)\n    M[:2, :2] = R(z[2])\n    return M @ _AB(xi, xj, z)[0]\n", "without R(dtheta)^T"),
    ("ex03_jacobians", "edge_jacobian", JAC + "def edge_jacobian(xi, xj, z, i, j, n):\n"
     "    A, B = _AB(xi, xj, z)\n    J = np.zeros((3, 3 * n))\n    J[:, 3 * i:3 * i + 3] = B\n"
     "    J[:, 3 * j:3 * j + 3] = A\n    return J\n", "A and B are swapped"),
    ("ex03_jacobians", "edge_jacobian", JAC + "def edge_jacobian(xi, xj, z, i, j, n):\n"
     "    A, B = _AB(xi, xj, z)\n    J = np.zeros((3, 3 * n))\n    J[:, i:i + 3] = A\n"
     "    J[:, j:j + 3] = B\n    return J\n", "the blocks start at column i and j"),
]
NE = ("from posegraph_lesson import linearize as _l\n\n\n"
      "def _Hg(graph, poses, fixed, omega=True):\n    g2 = graph.copy()\n    if not omega:\n"
      "        g2.info = np.broadcast_to(np.eye(3), graph.info.shape).copy()\n"
      "    H, g, _ = _l.normal_equations(g2, poses, fixed=sorted(set(fixed)))\n    return H.toarray(), g\n\n\n")
MISTAKES += [
    ("ex04_normal_equations", "assemble", NE + "def assemble(graph, poses, fixed):\n"
     "    return _Hg(graph, poses, fixed, omega=False)\n", "H and g ignore the information matrices"),
    ("ex04_normal_equations", "assemble", NE + "def assemble(graph, poses, fixed):\n"
     "    H, g = _Hg(graph, poses, fixed)\n    return H, -g\n", "g has the wrong sign"),
    ("ex04_normal_equations", "quadratic_model", "def quadratic_model(F, g, H, dx):\n"
     "    return F + g @ dx + 0.5 * dx @ H @ dx\n", "model of F/2"),
    ("ex04_normal_equations", "quadratic_model", "def quadratic_model(F, g, H, dx):\n"
     "    return F + g @ dx + dx @ H @ dx\n", "lacks its factor 2"),
    ("ex04_normal_equations", "quadratic_model", "def quadratic_model(F, g, H, dx):\n"
     "    return F - 2 * g @ dx + dx @ H @ dx\n", "the linear term has the wrong sign"),
    ("ex04_normal_equations", "anchored_step", NE + "def anchored_step(graph, poses):\n"
     "    H, g = _Hg(graph, poses, [0])\n    return np.linalg.solve(H, g)\n", "goes uphill"),
]
GT = ("def _c(a, b):\n    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])\n"
      "    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]\n    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]\n"
      "    return np.stack([x, y, np.pi - np.mod(np.pi - a[..., 2] - b[..., 2], 2 * np.pi)], axis=-1)\n\n\n")
MISTAKES += [
    ("ex05_gauge", "global_transform", GT + "def global_transform(poses, T):\n"
     "    return _c(poses, np.broadcast_to(T, poses.shape))\n", "composed on the other side"),
    ("ex05_gauge", "global_transform", GT + "def global_transform(poses, T):\n"
     "    out = _c(np.broadcast_to(T, poses.shape), poses)\n    out[:, :2] = poses[:, :2] + T[:2]\n    return out\n",
     "shifted but not rotated"),
    ("ex05_gauge", "global_transform", GT + "def global_transform(poses, T):\n"
     "    out = _c(np.broadcast_to(T, poses.shape), poses)\n    out[:, 2] = poses[:, 2]\n    return out\n",
     "the headings are unchanged"),
    ("ex06_lm", "lm_step", "def lm_step(H, g, lam):\n    return np.linalg.solve(H + lam * np.eye(len(g)), g)\n",
     "goes uphill"),
    ("ex06_lm", "lm_step", "def lm_step(H, g, lam):\n    return np.linalg.solve(H, -g)\n", "lambda is not used"),
    ("ex06_lm", "lm_step", "def lm_step(H, g, lam):\n    return np.linalg.solve(H + lam * np.diag(np.diag(H)), -g)\n",
     "lambda diag(H)"),
    ("ex07_robust_kernels", "huber_weight", "def huber_weight(s, c):\n    s = np.asarray(s, float)\n"
     "    return np.where(s <= c, 1.0, c / np.maximum(s, c))\n", "you compared s with c"),
    ("ex07_robust_kernels", "huber_weight", "def huber_weight(s, c):\n    s = np.asarray(s, float)\n"
     "    return np.where(np.sqrt(s) <= c, 1.0, c / np.maximum(s, 1e-300))\n", "you used c / s"),
    ("ex07_robust_kernels", "cauchy_weight", "def cauchy_weight(s, c):\n    return c / (c + np.asarray(s, float))\n",
     "c where c^2 belongs"),
    ("ex07_robust_kernels", "cauchy_weight", "def cauchy_weight(s, c):\n"
     "    return c / np.sqrt(c ** 2 + np.asarray(s, float))\n", "square root of the Cauchy weight"),
]


@pytest.mark.parametrize(("exercise", "name", "source", "hint"), MISTAKES,
                         ids=[f"{m[1]}-{m[3][:24]}" for m in MISTAKES])
def test_a_classic_mistake_gets_its_own_hint(exercise, name, source, hint, tmp_path):
    task = exercises.get_task(exercise, name)
    fn = student(source, tmp_path, task.function)
    cases = task.make_cases(np.random.default_rng(catalogue.default_seed(exercise, name)))
    r = judging.evaluate(task, cases, judging.run_cases(fn, cases, task.n_out))  # hints only: no tripwire
    assert not r.passed and hint in why(r), r.report()
    others = [m[3] for m in MISTAKES if m[:2] == (exercise, name) and m[3] != hint]
    assert not any(o in why(r) for o in others), r.report()


# --- the same lines from the grader ------------------------------------------------------------------------------


def test_the_grader_prints_the_check_cells_lines(tmp_path):
    """One notebook graded for real: the tripwire line is the check cell's, the exception names the student's line."""
    from posegraph_lesson.grading import grader

    nb = json.loads((ROOT / "solutions" / "ex02_between_error.ipynb").read_text(encoding="utf-8"))
    sources = {"wrap": "def wrap(angle):\n    return se2.wrap(angle)\n",
               "relative_pose": "def helper(x):\n    return x[5]\n\n\n"
                                "def relative_pose(xi, xj):\n    return helper(xj - xi)\n"}
    for cell in nb["cells"]:
        for name, src in sources.items():
            if cell.get("id") == f"ex02_between_error-{name}-solution":
                cell["source"] = src
    (tmp_path / "s.ipynb").write_text(json.dumps(nb), encoding="utf-8")
    r = grader.grade_notebook(tmp_path / "s.ipynb", timeout=120)
    text = r.feedback() if callable(r.feedback) else r.feedback
    check = exercises.run_check("ex02_between_error", "wrap", student(sources["wrap"], tmp_path, "wrap"))
    assert f"[FAIL] {check.lines[0].what}\n         -> {check.lines[0].why}" in text
    assert "raised IndexError" in text and "(in helper(), line 2 of its cell: return x[5])" in text
