"""Where one Gauss-Newton iteration spends its time: linearize, assemble, factor, solve, cost.

The pieces are the ones :func:`posegraph_lesson.optimize.solvers.gauss_newton` runs, timed one by one with
the same objects (one :class:`~posegraph_lesson.optimize.linearize.NormalEquations`, one solver from
:func:`~posegraph_lesson.optimize.linalg.make_solver`), at the graph's initial guess.
"""

from __future__ import annotations

import time

import numpy as np

from posegraph_lesson import linalg, linearize
from posegraph_lesson.core.graph import PoseGraph


def median_time(fn, repeats: int) -> tuple[float, object]:
    """(median seconds, last result) of ``fn()`` run ``repeats`` times."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def profile(graph: PoseGraph, repeats: int = 3, linear_solver: str = "auto") -> dict:
    """Median seconds of each piece of one GN iteration (anchored pose 0), and the sizes.

    Returns
    -------
    dict
        ``n``, ``nnz_H`` (full), ``nnz_L`` (the factor's fill), ``ordering`` (the solver's fill-reducing
        ordering, when it says), ``setup`` (pattern of H), ``first_factor``
        (ordering + symbolic + numeric), and per iteration ``linearize`` (e, A, B alone), ``assemble`` (H
        and g, linearization included), ``factor`` (numeric refactorization), ``solve``, ``cost`` (F at
        the new point) and ``iteration`` = assemble + factor + solve + cost.
    """
    x = graph.poses
    setup, ne = median_time(lambda: linearize.NormalEquations(graph, (0,)), 1)
    solver = linalg.make_solver(linear_solver)
    t_lin, _ = median_time(lambda: ne.linearize(x), repeats)
    t_asm, (H, g, _) = median_time(lambda: ne.assemble(x, upper=True), repeats)
    t0 = time.perf_counter()
    solver.factor(H, upper=True)
    first = time.perf_counter() - t0
    t_fac, _ = median_time(lambda: solver.factor(H, upper=True), repeats)
    t_sol, dx = median_time(lambda: solver.solve(g), repeats)
    x_new = linearize.apply_increment(x, -dx, (0,))
    t_cost, _ = median_time(lambda: ne.cost(x_new), repeats)
    nnz_L = solver.factor_nnz() if hasattr(solver, "factor_nnz") else -1
    return {
        "n": ne.n, "nnz_H": int(ne.pattern.nnz), "nnz_L": nnz_L, "ordering": getattr(solver, "ordering", "-"),
        "setup": setup, "first_factor": first,
        "linearize": t_lin, "assemble": t_asm, "factor": t_fac, "solve": t_sol, "cost": t_cost,
        "iteration": t_asm + t_fac + t_sol + t_cost,
    }


#: What :func:`lm_split` times, as (label, class, method): the one-time setup, the factorization and the triangular
#: solves proper, the solve's residual check, and each evaluation the solver asks of its Objective. Each piece's time
#: is its own (exclusive): the copy of H's pattern into CHOLMOD is not counted in the first factorization as well.
_SPLIT = (
    ("setup: gauge, layout of H, edge terms, solver (once)", "objective", "__init__"),
    ("CHOLMOD's copy of H's pattern (once)", "solver", "_cholmod_matrix"),
    ("factorization (numeric; the first also orders and analyses)", "solver", "_new_factorization"),
    ("factorization (numeric)", "solver", "_refactor"),
    ("triangular solves", "solver", "_solve"),
    ("residual check of the solve", "solver", "_residual_ok"),
    ("assembly of H, g, F (linearization included)", "objective", "assemble"),
    ("residuals at a trial point", "objective", "residuals"),
    ("F at a trial point", "objective", "cost"),
    ("final gradient norm", "objective", "gradient_norm"),
    ("step applied to the poses", "objective", "retract"),
)
#: The rows that are the factorization and the triangular solves (everything else is "outside"), and the one-time ones.
INNER = ("factorization", "triangular")
ONCE = ("setup", "CHOLMOD's copy")


def lm_split(graph: PoseGraph, repeats: int = 5) -> tuple[dict[str, float], float, int]:
    """CPU seconds of each piece of one Levenberg-Marquardt run, the run's total and its solves.

    Of ``repeats`` runs after a warm-up, the one whose total is the median, with all its pieces (so that they add
    up to its total).

    CPU time (``time.process_time``), not wall time: on a shared machine it counts what this process computed, not
    the time it waited for a core. The remainder (total minus the pieces) is the solver loop itself. A piece the
    solver does not have (``"_cholmod_matrix"`` of another solver) is left out.
    """
    from posegraph_lesson import objective, solvers

    targets = {"solver": type(linalg.make_solver()), "objective": objective.Objective}
    split = [(label, c, m) for label, c, m in _SPLIT if hasattr(targets[c], m)]
    runs: list[dict[str, float]] = []
    saved = {(c, m): getattr(targets[c], m) for _, c, m in split}
    try:
        for _ in range(repeats + 1):  # the first run warms up (imports, caches)
            spent, nested = {label: 0.0 for label, _, _ in split}, []
            for label, c, m in split:
                setattr(targets[c], m, _timed(saved[(c, m)], spent, label, nested))
            t0 = time.process_time()
            res = solvers.levenberg_marquardt(graph)
            spent["total"] = time.process_time() - t0
            runs.append(spent)
    finally:
        for (c, m), f in saved.items():
            setattr(targets[c], m, f)
    timed = sorted(runs[1:], key=lambda r: r["total"])
    med = dict(timed[len(timed) // 2])  # the run of the median total, all its pieces: they add up
    return med, med.pop("total"), res.solves


def _timed(f, spent: dict[str, float], label: str, nested: list[float]):
    """``f`` that adds its own CPU time to ``spent[label]``: the time of timed calls inside it is theirs."""
    def wrapper(*args, **kwargs):
        t0 = time.process_time()
        nested.append(0.0)
        try:
            return f(*args, **kwargs)
        finally:
            dt = time.process_time() - t0
            spent[label] += dt - nested.pop()
            if nested:
                nested[-1] += dt
    return wrapper


def main(argv: list[str] | None = None) -> int:
    """Print :func:`lm_split` of each map as a Markdown table (``python benchmarks/profile_iteration.py city10000``)."""
    import os
    import sys

    from posegraph_lesson import datasets

    names = (sys.argv[1:] if argv is None else argv) or ["city10000"]
    print(f"load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())}; solver: {linalg.resolve_name()}\n")
    for name in names:
        spent, total, solves = lm_split(datasets.load(name))
        inner = sum(v for k, v in spent.items() if k.startswith(INNER))
        once = sum(v for k, v in spent.items() if k.startswith(ONCE))
        print(f"### {name}: LM, {solves} solves, {total:.3f} s CPU in all (the median of 5 runs)\n")
        print("| piece | CPU [s] | per solve [ms] | share of the run |\n|---|---:|---:|---:|")
        for label, v in [*spent.items(), ("the solver loop itself (the rest)", total - sum(spent.values()))]:
            print(f"| {label} | {v:.3f} | {1e3 * v / solves:.1f} | {v / total:.2f} |")
        print(f"\nOutside the factorization and the triangular solves: {total - inner:.3f} s, "
              f"{(total - inner) / total:.2f} of the run; without the one-time setup "
              f"{(total - inner - once) / (total - once):.2f} of the iterations.\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
