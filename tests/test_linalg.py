"""Tests of posegraph_lesson.optimize.linalg: every linear solver gives the dense solution.

Random SPD systems (with the block sparsity of a pose graph), the H of real maps, the upper-triangle
input, the reuse of the symbolic factorization after the values change (and after the pattern
changes), singular systems, and "auto" without the optional packages (cvxopt's CHOLMOD, qdldl).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import needs_data

from posegraph_lesson import datasets, linalg, linearize, solvers, synthetic
from posegraph_lesson.optimize import nested_dissection

HAVE_QDLDL = linalg._import_qdldl() is not None
HAVE_CHOLMOD = linalg._import_cholmod() is not None
needs_cholmod = pytest.mark.skipif(not HAVE_CHOLMOD, reason="cvxopt (CHOLMOD) is not installed")
#: The solvers that reuse their ordering and symbolic analysis across factorizations.
REUSING = (["qdldl"] if HAVE_QDLDL else []) + (["cholmod"] if HAVE_CHOLMOD else [])
SPARSE = ["splu", "spsolve"] + REUSING
ALL = SPARSE + ["dense"]


def random_spd(n: int, density: float, seed: int) -> sp.csc_matrix:
    """A sparse SPD matrix: a random sparse B, then B B^T + n I (well conditioned, symmetric pattern)."""
    rng = np.random.default_rng(seed)
    B = sp.random(n, n, density=density, random_state=rng, format="csc")
    return sp.csc_matrix(B @ B.T + n * sp.identity(n))


def dense_solution(H, b):
    Hd = H.toarray() if sp.issparse(H) else np.asarray(H)
    return np.linalg.solve(Hd, b)


def solve_with(name: str, H, b, upper: bool = False):
    s = linalg.make_solver(name)
    s.factor(sp.triu(H, format="csc") if upper else H, upper=upper)
    return s.solve(b)


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("upper", [False, True], ids=["full", "upper"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_spd_systems(name, upper, seed):
    H = random_spd(60, 0.05, seed)
    b = np.random.default_rng(seed + 10).normal(size=60)
    x = solve_with(name, H, b, upper)
    np.testing.assert_allclose(x, dense_solution(H, b), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("name", ALL)
def test_several_right_hand_sides_at_once(name):
    """solve(B) with B of shape (n, k): one factorization, the same as k separate solves."""
    H = random_spd(45, 0.08, 4)
    B = np.random.default_rng(7).normal(size=(45, 5))
    s = linalg.make_solver(name)
    s.factor(sp.triu(H, format="csc"), upper=True)
    X = s.solve(B)
    assert X.shape == B.shape
    np.testing.assert_allclose(X, dense_solution(H, B), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(X[:, 2], s.solve(B[:, 2]), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("name", ALL)
def test_pose_graph_H_of_a_synthetic_world(name):
    graph, _ = synthetic.manhattan_world(300, seed=3)
    ne = linearize.NormalEquations(graph, (0,))
    H, g, _ = ne.assemble(graph.poses)
    ref = dense_solution(H, -g)
    dx = -solve_with(name, H, g)
    np.testing.assert_allclose(dx, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())


@needs_data
@pytest.mark.parametrize("map_name", ["ring", "intel"])
def test_real_maps_agree_with_a_dense_solve(map_name):
    """intel: information matrices spanning twelve orders of magnitude (an ill-conditioned H)."""
    graph = datasets.load(map_name)
    ne = linearize.NormalEquations(graph, (0,))
    U, g, _ = ne.assemble_upper(graph.poses)
    H = linalg.symmetric_from_upper(U)
    ref = dense_solution(H, -g)
    for name in ALL:
        for upper in (False, True):
            s = linalg.make_solver(name)
            s.factor(U if upper else H, upper=upper)
            dx = -s.solve(g)
            assert np.linalg.norm(H @ dx + g) <= 1e-8 * np.linalg.norm(g), (name, upper)
            # Error in the energy norm ||.||_H: what the cost sees (intel's weak directions make the
            # entries themselves ill-determined, for the dense reference too).
            d = dx - ref
            assert d @ (H @ d) <= 1e-10 * (ref @ (H @ ref)), (name, upper)
            if map_name == "ring":
                # cond(H) ~ 3e10 here: a change of H in its last bit moves dx by up to ~1e-5 of its norm, and
                # solvers with different orderings land within ~1e-8 of each other; entries to 1e-7 of the largest.
                np.testing.assert_allclose(dx, ref, rtol=1e-7, atol=1e-7 * np.abs(ref).max(), err_msg=name)


def test_upper_input_equals_full_input():
    H = random_spd(40, 0.1, 7)
    np.testing.assert_allclose(linalg.symmetric_from_upper(sp.triu(H)).toarray(), H.toarray())


@pytest.mark.parametrize("name", REUSING)
def test_reused_symbolic_factorization_when_values_change(name):
    """Same pattern, new values (as in GN iterations and H + lambda D): one analysis, correct answers."""
    graph, _ = synthetic.manhattan_world(400, seed=1)
    ne = linearize.NormalEquations(graph, (0,))
    s = linalg.make_solver(name)
    rng = np.random.default_rng(0)
    x = graph.poses
    for k in range(4):
        U, g, _ = ne.assemble_upper(x)
        if k == 3:  # LM's damping: the diagonal only
            data = U.data.copy()
            data[ne.upper_diagonal_slots] *= 1.0 + 1e-2
            U = sp.csc_matrix((data, U.indices, U.indptr), shape=U.shape)
        s.factor(U, upper=True)
        dx = s.solve(-g)
        np.testing.assert_allclose(dx, dense_solution(linalg.symmetric_from_upper(U), -g), rtol=1e-8,
                                   atol=1e-10 * np.abs(dx).max())
        x = linearize.apply_increment(x, 0.3 * dx + rng.normal(0, 1e-2, dx.shape), (0,))
    assert s.symbolic_analyses == 1 and s.numeric_factorizations == 4


@pytest.mark.parametrize("name", REUSING)
def test_new_pattern_starts_over(name):
    s = linalg.make_solver(name)
    for seed in (0, 1):  # two different random patterns
        H = random_spd(50, 0.08, seed)
        b = np.ones(50)
        s.factor(H)
        np.testing.assert_allclose(s.solve(b), dense_solution(H, b), rtol=1e-10)
    assert s.symbolic_analyses == 2


@pytest.mark.parametrize("name", ALL)
def test_singular_system_is_reported(name):
    """A singular H raises SingularSystemError (a ValueError) or gives no finite answer; never a silent wrong one."""
    H = sp.csc_matrix(np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 2.0]]))
    b = np.array([1.0, 2.0, 3.0])  # inconsistent: no solution
    s = linalg.make_solver(name)
    try:
        s.factor(H)
        x = s.solve(b)
    except linalg.SingularSystemError:
        return
    assert not np.allclose(H @ x, b), "a singular, inconsistent system must not look solved"


@pytest.mark.parametrize("name", REUSING)
def test_refactorization_to_a_singular_matrix_raises(name):
    """qdldl's refactorization does not report a zero pivot (the residual check must catch it); CHOLMOD's does."""
    s = linalg.make_solver(name)
    good = sp.csc_matrix(np.array([[2.0, 1.0], [1.0, 2.0]]))
    s.factor(good)
    bad = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 1.0]]))  # same pattern, singular
    with pytest.raises(linalg.SingularSystemError):
        s.factor(bad)  # CHOLMOD reports it here, qdldl's solution fails the residual check
        s.solve(np.array([1.0, 0.0]))


@pytest.mark.parametrize(
    ("missing", "expected"),
    [(["cvxopt"], "qdldl"), (["qdldl"], "cholmod"), (["cvxopt", "qdldl"], "splu")],
    ids=["no-cvxopt", "no-qdldl", "neither"],
)
def test_auto_without_the_optional_solvers(monkeypatch, missing, expected):
    """'auto' takes the next solver when a package cannot be imported, down to SciPy's SuperLU; all still work."""
    if expected != "splu" and expected not in linalg.available_solvers():
        pytest.skip(f"{expected} itself is not installed")
    for module in missing:
        monkeypatch.setitem(sys.modules, module, None)  # makes `import module` raise ImportError
        monkeypatch.setitem(sys.modules, f"{module}.cholmod", None)
    assert linalg.resolve_name("auto") == expected
    assert isinstance(linalg.make_solver("auto"), linalg.SOLVERS[expected])
    for module, name in (("cvxopt", "cholmod"), ("qdldl", "qdldl")):
        if module in missing:
            assert name not in linalg.available_solvers()
            with pytest.raises(ImportError, match=f"pip install {module}"):
                linalg.make_solver(name)
    graph, _ = synthetic.lesson_arc()
    result = solvers.levenberg_marquardt(graph)  # linear_solver="auto"
    ref = solvers.gauss_newton(graph, linear_solver="dense")
    assert abs(result.cost - ref.cost) <= 1e-9 * ref.cost


@needs_cholmod
def test_auto_picks_cholmod_when_installed():
    assert linalg.resolve_name("auto") == "cholmod"
    assert isinstance(linalg.make_solver(), linalg.CholmodSolver)


@needs_cholmod
def test_cholmod_leaves_cvxopts_options_as_it_found_them():
    import cvxopt.cholmod

    cvxopt.cholmod.options["supernodal"] = 0
    try:
        s = linalg.make_solver("cholmod")
        s.factor(random_spd(30, 0.1, 0))
        assert cvxopt.cholmod.options == {"supernodal": 0}
    finally:
        cvxopt.cholmod.options.clear()


def test_unknown_solver_and_bad_shape():
    with pytest.raises(ValueError, match="unknown linear solver"):
        linalg.make_solver("cholesky")
    with pytest.raises(ValueError, match="square"):
        linalg.make_solver("splu").factor(sp.csc_matrix(np.ones((2, 3))))


@pytest.mark.parametrize("name", SPARSE + ["dense"])
def test_solvers_reach_the_same_optimum(name):
    """GN and LM with each linear solver end at the same F on a synthetic world."""
    graph, _ = synthetic.manhattan_world(200, seed=2)
    ref = solvers.gauss_newton(graph, linear_solver="dense")
    for fn in (solvers.gauss_newton, solvers.levenberg_marquardt):
        result = fn(graph, linear_solver=name)
        assert abs(result.cost - ref.cost) <= 1e-8 * ref.cost, (fn.__name__, name)


HAVE_METIS = linalg.metis_available()
needs_metis = pytest.mark.skipif(not HAVE_METIS, reason="pymetis is not installed")


@needs_metis
def test_block_nested_dissection_keeps_each_poses_unknowns_together():
    graph, _ = synthetic.manhattan_world(500, seed=4)
    U, _, _ = linearize.NormalEquations(graph, (0,)).assemble_upper(graph.poses)
    p = nested_dissection.block_nested_dissection(U)
    n = U.shape[0]
    assert p.shape == (n,) and np.array_equal(np.sort(p), np.arange(n))
    blocks = p.reshape(-1, 3)
    np.testing.assert_array_equal(blocks - blocks[:, :1], np.broadcast_to([0, 1, 2], blocks.shape))
    assert np.all(blocks[:, 0] % 3 == 0)


def test_block_nested_dissection_declines_what_it_cannot_order(monkeypatch):
    H = random_spd(60, 0.05, 0)  # not made of 3x3 blocks
    assert nested_dissection.block_nested_dissection(sp.triu(H, format="csc")) is None
    monkeypatch.setitem(sys.modules, "pymetis", None)
    graph, _ = synthetic.manhattan_world(100, seed=0)
    U, _, _ = linearize.NormalEquations(graph, (0,)).assemble_upper(graph.poses)
    assert nested_dissection.block_nested_dissection(U) is None


@needs_cholmod
@pytest.mark.parametrize("metis", [True, False], ids=["metis", "no-metis"])
def test_cholmod_orders_large_systems_with_metis_when_it_can(monkeypatch, metis):
    """Above METIS_MIN_UNKNOWNS (lowered here) CHOLMOD factors in METIS's order; below it, or without pymetis, AMD's."""
    if metis and not HAVE_METIS:
        pytest.skip("pymetis is not installed")
    if not metis:
        monkeypatch.setitem(sys.modules, "pymetis", None)
    graph, _ = synthetic.manhattan_world(600, seed=5)
    ne = linearize.NormalEquations(graph, (0,))
    U, g, _ = ne.assemble_upper(graph.poses)
    ref = dense_solution(linalg.symmetric_from_upper(U), g)
    for threshold, expected in ((U.shape[0] + 1, "amd"), (10, "metis" if metis else "amd")):
        monkeypatch.setattr(linalg, "METIS_MIN_UNKNOWNS", threshold)
        s = linalg.make_solver("cholmod")
        s.factor(U, upper=True)
        assert s.ordering == expected
        np.testing.assert_allclose(s.solve(g), ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
        s.factor(U, upper=True)  # the refactorization keeps the ordering
        assert s.ordering == expected and s.symbolic_analyses == 1


@needs_cholmod
def test_cholmod_ordering_can_be_chosen():
    graph, _ = synthetic.manhattan_world(300, seed=6)
    ne = linearize.NormalEquations(graph, (0,))
    U, g, _ = ne.assemble_upper(graph.poses)
    ref = dense_solution(linalg.symmetric_from_upper(U), g)
    choices = ["amd"] + (["metis"] if HAVE_METIS else [])
    for ordering in choices:
        s = linalg.CholmodSolver(ordering=ordering)
        s.factor(U, upper=True)
        assert s.ordering == ordering
        np.testing.assert_allclose(s.solve(g), ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
    with pytest.raises(ValueError, match="unknown ordering"):
        linalg.CholmodSolver(ordering="colamd")


@pytest.mark.skipif(not HAVE_QDLDL, reason="qdldl is not installed")
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_qdldl_factors_reproduce_the_permuted_matrix(seed):
    H = random_spd(40, 0.1, seed)
    s = linalg.make_solver("qdldl")
    with pytest.raises(RuntimeError):
        s.factors()
    s.factor(sp.triu(H).tocsc(), upper=True)
    L, d, p = s.factors()
    assert sorted(p.tolist()) == list(range(40)) and not np.triu(L.toarray()).any()
    unit = np.eye(40) + L.toarray()
    assert np.abs(unit @ np.diag(d) @ unit.T - H.toarray()[np.ix_(p, p)]).max() < 1e-12 * abs(H).max()
    assert s.factor_nnz() == L.nnz
