"""The exercise checks: correct code passes at any seed, stubs and the classic bugs fail, feedback hides answers.

The correct functions are the solution cells of ``solutions/*.ipynb`` (executed here in-process); the
buggy ones are the mistakes the checks exist for, each expected to fail a named check.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from posegraph_lesson import exercises
from posegraph_lesson.exercises import catalogue, judging
from posegraph_lesson.grading import generator

ROOT = Path(__file__).resolve().parents[1]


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


ALL_TASKS = [(ex, t.name) for ex, tasks in exercises.EXERCISES.items() for t in tasks]


@pytest.fixture(scope="module")
def solved() -> dict[str, dict]:
    return {ex: namespace(ex) for ex in exercises.EXERCISES}


@pytest.fixture(scope="module")
def stubs() -> dict[str, dict]:
    return {ex: namespace(ex, stub=True) for ex in exercises.EXERCISES}


@pytest.mark.parametrize(("exercise", "name"), ALL_TASKS)
def test_solution_passes_at_several_seeds(solved, exercise, name):
    fn = solved[exercise][exercises.get_task(exercise, name).function]
    for seed in (None, 1, 2):
        r = exercises.run_check(exercise, name, fn, seed=seed)
        assert r.passed, r.report()
        assert r.points == r.task.points


@pytest.mark.parametrize(("exercise", "name"), ALL_TASKS)
def test_stub_scores_zero(stubs, exercise, name):
    r = exercises.run_check(exercise, name, stubs[exercise][exercises.get_task(exercise, name).function])
    assert r.points == 0 and not r.passed


def failed(exercise: str, name: str, fn) -> list[str]:
    """The descriptions of the checks that fail (the result must be a failure)."""
    r = exercises.run_check(exercise, name, fn)
    assert not r.passed and r.points == 0, r.report()
    return [line.what + " -> " + line.why for line in r.lines if not line.ok]


def _one(fail: list[str], text: str) -> None:
    assert any(text in f for f in fail), fail


# --- the classic mistakes -----------------------------------------------------------------------


def test_lessons_wrap_fails_at_the_seam():
    def wrap(a):
        return (np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi

    _one(failed("ex02_between_error", "wrap", wrap), "pi and -pi both wrap to +pi")


def test_between_error_without_wrap_fails_the_2pi_check(solved):
    ns = solved["ex02_between_error"]

    def between_error(xi, xj, z):
        e = ns["between_error"](xi, xj, z)
        e[2] = xj[2] - xi[2] - z[2]
        return e

    _one(failed("ex02_between_error", "between_error", between_error), "theta + 2 pi")


def test_between_error_in_the_wrong_frame_is_diagnosed(solved):
    ns = solved["ex02_between_error"]

    def between_error(xi, xj, z):
        zh = ns["relative_pose"](xi, xj)
        return np.array([zh[0] - z[0], zh[1] - z[1], ns["wrap"](xj[2] - xi[2] - z[2])])

    _one(failed("ex02_between_error", "between_error", between_error), "measurement's frame")


def test_jacobian_with_a_sign_error_names_the_column(solved):
    ns = solved["ex03_jacobians"]

    def jacobian_A(xi, xj, z):
        A = ns["jacobian_A"](xi, xj, z)
        A[:2, 2] *= -1
        return A

    fail = failed("ex03_jacobians", "jacobian_A", jacobian_A)
    _one(fail, "d/dtheta_i disagree with central finite differences")
    _one(fail, "SymPy")


def test_g_without_omega_is_caught(solved):
    ns = solved["ex04_normal_equations"]

    def assemble(graph, poses, fixed):
        unit = graph.copy()
        unit.info = np.broadcast_to(np.eye(3), graph.info.shape).copy()
        H, _ = ns["assemble"](graph, poses, fixed)
        _, g = ns["assemble"](unit, poses, fixed)
        return H, g

    fail = failed("ex04_normal_equations", "assemble", assemble)
    _one(fail, "g ignores the information matrices")
    _one(fail, "scaling every Omega by 10 leaves the Gauss-Newton step")


def test_yaw_counted_twice_is_caught(solved):
    ns = solved["ex04_normal_equations"]

    def assemble(graph, poses, fixed):
        H, g = ns["assemble"](graph, poses, fixed)
        H = H.copy()
        H[2::3, 2::3] *= 2.0
        return H, g

    _one(failed("ex04_normal_equations", "assemble", assemble), "heading-heading entries are counted twice")


def test_duplicated_anchor_is_caught(solved):
    ns = solved["ex04_normal_equations"]

    def assemble(graph, poses, fixed):
        # counts every listed anchor, so [0, 0] loses a real pose's block
        H, g = ns["assemble"](graph, poses, sorted(set(fixed)))
        extra = len(fixed) - len(set(fixed))
        n = H.shape[0] - 3 * extra
        return H[:n, :n], g[:n]

    _one(failed("ex04_normal_equations", "assemble", assemble), "anchored poses left out")


def test_dropped_heavy_weight_is_caught(solved):
    ns = solved["ex04_normal_equations"]

    def assemble(graph, poses, fixed):
        flat = graph.copy()
        flat.info = flat.info / np.max(flat.info, axis=(1, 2), keepdims=True)  # every edge equally weighted
        return ns["assemble"](flat, poses, fixed)

    _one(failed("ex04_normal_equations", "assemble", assemble), "raising one loop closure's weight")


def test_nll_without_constant_is_diagnosed(solved):
    ns = solved["ex01_map_objective"]
    _one(failed("ex01_map_objective", "negative_log_likelihood",
                lambda graph, poses: 0.5 * ns["weighted_squared_error"](graph, poses)), "normalising constant")


def test_half_convention_model_is_diagnosed():
    _one(failed("ex04_normal_equations", "quadratic_model",
                lambda F, g, H, dx: F + g @ dx + 0.5 * dx @ H @ dx), "no factor 1/2")


def test_anchored_step_with_the_wrong_jacobian_fails_backward_edges():
    from posegraph_lesson import se2

    def anchored_step(graph, poses):
        x = np.asarray(poses)
        e = se2.between_error(x[graph.i[0]], x[graph.j[0]], graph.z[0])
        _, B = se2.between_jacobians(x[graph.i[0]], x[graph.j[0]], graph.z[0])
        return np.linalg.solve(B, -e)  # always B, even for an edge 1 -> 0

    _one(failed("ex04_normal_equations", "anchored_step", anchored_step), "edge 1 -> 0")


def test_gauge_basis_with_a_wrong_yaw_column_fails(solved):
    ns = solved["ex05_gauge"]

    def gauge_basis(poses):
        D = ns["gauge_basis"](poses).copy()
        D[0::3, 2] = 0.0
        D[1::3, 2] = 0.0  # yaw as a heading offset only
        return D

    _one(failed("ex05_gauge", "gauge_basis", gauge_basis), "H d = 0")


def test_null_space_with_an_absolute_tolerance_fails():
    _one(failed("ex05_gauge", "null_space_dimension",
                lambda H: int(np.sum(np.linalg.eigvalsh(H) < 1e3))), "null-space dimension")


def test_lm_that_accepts_every_step_fails(solved):
    ns = solved["ex06_lm"]
    from posegraph_lesson import linearize

    def levenberg_marquardt(graph, poses, lam=1e-3, max_iterations=100):
        x, out = np.array(poses, float), [np.array(poses, float)]
        for _ in range(5):
            H, g, _ = linearize.normal_equations(graph, x, fixed=[0])
            x = linearize.apply_increment(x, ns["lm_step"](H.toarray(), g, 1e4), [0])  # huge damping, no check
            out.append(x)
        return np.array(out)

    _one(failed("ex06_lm", "levenberg_marquardt", levenberg_marquardt), "reaches a minimum")


def test_lambda_rule_that_never_grows_fails():
    _one(failed("ex06_lm", "update_lambda", lambda lam, rho: lam / 2), "rejected step")


def test_gain_ratio_with_flipped_sign_is_diagnosed(solved):
    g = solved["ex06_lm"]["gain_ratio"]
    _one(failed("ex06_lm", "gain_ratio", lambda *a: -g(*a)), "sign is flipped")


def _blocks(H, keep):
    """A, B, C of H split into kept poses (in the order of keep) and the others."""
    n = H.shape[0] // 3
    k = (3 * np.asarray(keep)[:, None] + np.arange(3)).reshape(-1)
    m = np.setdiff1d(np.arange(3 * n), k)
    return H[np.ix_(k, k)], H[np.ix_(k, m)], H[np.ix_(m, m)]


def test_schur_with_b_instead_of_b_transpose_fails_on_two_pose_systems():
    from posegraph_lesson.exercises import ex08_schur_complement as ex08

    def marginal_information(H, keep):
        A, B, C = _blocks(H, keep)
        S = A - B @ np.linalg.solve(C, B)  # B C^-1 B: only square for two poses
        return 0.5 * (S + S.T)  # symmetrized, so that the oracle (not the symmetry check) must catch it

    failed("ex08_schur_complement", "marginal_information", marginal_information)
    cases = [c for c in ex08._cases(np.random.default_rng(3)) if c.kind == "random"]  # the 2-pose systems alone
    lines = ex08._judge_information(cases, judging.run_cases(marginal_information, cases, 1))
    assert not all(line.ok for line in lines)
    assert any("H^-1" in line.what or "definite" in line.what for line in lines if not line.ok)


def test_schur_without_the_inverse_fails():
    def marginal_information(H, keep):
        A, B, C = _blocks(H, keep)
        return A - B @ C @ B.T

    fail = failed("ex08_schur_complement", "marginal_information", marginal_information)
    assert any("positive definite" in f or "H^-1" in f for f in fail), fail


def test_schur_that_ignores_the_order_of_keep_fails(solved):
    mi = solved["ex08_schur_complement"]["marginal_information"]
    _one(failed("ex08_schur_complement", "marginal_information", lambda H, keep: mi(H, sorted(keep))),
         "swaps the blocks")


def test_conditional_covariance_is_not_the_marginal():
    def marginal_covariance(H, keep):  # H_kk^-1 by a solve (an inverse function is ruled out by itself)
        Hkk = _blocks(H, keep)[0]
        return np.linalg.solve(Hkk, np.eye(len(Hkk)))

    _one(failed("ex08_schur_complement", "marginal_covariance", marginal_covariance), "not H_kk^-1")


def test_marginal_covariance_without_the_inverse_fails(solved):
    mi = solved["ex08_schur_complement"]["marginal_information"]
    _one(failed("ex08_schur_complement", "marginal_covariance", mi), "block of H^-1")


# --- robustness and the student-facing behaviour -------------------------------------------------


@pytest.mark.parametrize("bad", [
    lambda *a: None,
    lambda *a: "text",
    lambda *a: 1 / 0,
    lambda *a: np.full(3, np.nan),
    lambda *a: (np.zeros(3), np.zeros(3)),
])
def test_odd_returns_give_a_verdict_not_a_crash(bad):
    for exercise, name in ALL_TASKS:
        r = exercises.run_check(exercise, name, bad)
        assert not r.passed and r.lines, (exercise, name)


def test_the_packages_own_function_earns_nothing():
    from posegraph_lesson import se2

    r = exercises.run_check("ex02_between_error", "between_error", se2.between_error)
    assert not r.passed and "package's own implementation" in r.lines[0].why


def test_missing_function_is_reported():
    r = exercises.run_check("ex02_between_error", "wrap", None)
    assert not r.passed and "not defined" in r.lines[0].why


def test_check_prints_and_does_not_raise(capsys, stubs, monkeypatch):
    monkeypatch.delenv("POSEGRAPH_LESSON_STRICT", raising=False)
    monkeypatch.delenv("NBGRADER_EXECUTION", raising=False)
    assert exercises.check("ex02_between_error", "between_error", stubs["ex02_between_error"]["between_error"]) is None
    out = capsys.readouterr().out
    assert "[FAIL]" in out and "points: 0 / 2" in out


def test_strict_mode_raises(monkeypatch, stubs, solved):
    monkeypatch.setenv("POSEGRAPH_LESSON_STRICT", "1")
    with pytest.raises(AssertionError, match="points: 0 / 1"):
        exercises.check("ex02_between_error", "wrap", stubs["ex02_between_error"]["wrap"])
    exercises.check("ex02_between_error", "wrap", solved["ex02_between_error"]["wrap"])  # passes quietly


def test_feedback_never_prints_reference_numbers(stubs, solved):
    """A failing report contains no number the reference computed (only counts, shapes and sizes)."""
    for exercise, name in ALL_TASKS:
        task = exercises.get_task(exercise, name)
        rng = np.random.default_rng(catalogue.default_seed(exercise, name))
        cases = task.make_cases(rng)
        ref_outs = judging.run_cases(solved[exercise][task.function], cases, task.n_out)
        report = exercises.run_check(exercise, name, stubs[exercise][task.function]).report()
        for out in ref_outs:
            for part in out:
                for v in np.ravel(part)[:20]:
                    if abs(v) > 1e-3 and abs(v - round(v)) > 1e-3:  # skip small integers
                        assert f"{v:.3f}" not in report, (exercise, name, v)


def test_runner_normalises_outputs():
    outs = judging.run_cases(lambda: (sp.eye(2, format="csr"), [1, 2]), [exercises.Case(())], 2)
    assert np.array_equal(outs[0][0], np.eye(2)) and np.array_equal(outs[0][1], [1.0, 2.0])
    outs = judging.run_cases(lambda: 1.0, [exercises.Case(())], 2)
    assert isinstance(outs[0], str) and "expected 2 return values" in outs[0]


def test_unknown_names_are_clear_errors():
    with pytest.raises(ValueError, match="unknown exercise"):
        exercises.get_task("ex99", "x")
    with pytest.raises(ValueError, match="its tasks: wrap, relative_pose, between_error"):
        exercises.get_task("ex02_between_error", "nope")


def test_points_and_columns():
    assert {ex: exercises.max_points(ex) for ex in exercises.EXERCISES} == {
        "ex01_map_objective": 4, "ex02_between_error": 4, "ex03_jacobians": 4,
        "ex04_normal_equations": 6, "ex05_gauge": 4, "ex06_lm": 5, "ex07_robust_kernels": 4,
        "ex08_schur_complement": 3, "ex09_initial_guesses": 5, "ex10_stopping_rules": 4,
        "ex11_pose_covariances": 4, "ex12_manifold_jacobians": 3}
    cols = [t.column for tasks in exercises.EXERCISES.values() for t in tasks]
    assert len(cols) == len(set(cols)) and cols[0] == "ex01.weighted_squared_error"
