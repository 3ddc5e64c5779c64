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
