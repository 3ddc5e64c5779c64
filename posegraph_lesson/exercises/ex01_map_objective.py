"""Exercise 1: from the MAP estimate to weighted least squares (Problem 1).

Tasks: the objective F, the negative log-likelihood of Gaussian edges (against scipy.stats), and
the constant that separates the two; the derivation of Problem 1 is graded by hand.
"""

from __future__ import annotations

import numpy as np

from ..core.graph import PoseGraph
from ..core.synthetic import random_graph
from ..optimize import linearize
from .judging import (
    Array,
    Case,
    Exercise,
    Line,
    Manual,
    Output,
    Task,
    close,
    compare_line,
    count_failed,
    shape_line,
)


def _nll_scipy(graph: PoseGraph, poses: Array) -> float:
    """-sum_ij log N(e_ij; 0, Sigma_ij) with scipy.stats (the reference for Problem 1)."""
    from scipy.stats import multivariate_normal

    e = linearize.residuals(graph, poses)
    return -float(sum(multivariate_normal(mean=np.zeros(3), cov=np.linalg.inv(graph.info[k])).logpdf(e[k])
                      for k in range(graph.n_edges)))


def _graph_cases(rng: np.random.Generator, n_graphs: int = 3) -> list[Case]:
    cases = []
    for g in range(n_graphs):
        graph, truth = random_graph(rng, n=int(rng.integers(4, 8)), loops=int(rng.integers(1, 3)))
        other = truth + rng.normal(0.0, [0.2, 0.2, 0.1], truth.shape)
        cases.append(Case((graph, graph.poses.copy()), "random", {"graph": g}))
        cases.append(Case((graph, other), "other", {"graph": g}))
    return cases


def _cases_weighted(rng: np.random.Generator) -> list[Case]:
    cases = _graph_cases(rng, 3)
    graph, truth = random_graph(rng, n=5, loops=1, noise=0.0)
    cases.append(Case((graph, truth), "truth"))
    return cases


def _judge_weighted(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[()]] * len(cases), "returns one number per graph")]
    if not lines[0].ok:
        return lines
    got = [float(o[0]) for o in outputs]
    ref = [linearize.cost(c.args[0], c.args[1]) for c in cases]
    ok = [close(a, b, 1e-8, 1e-9) for a, b in zip(got, ref, strict=True)]
    why = ""
    if not all(ok):
        k = ok.index(False)
        graph, poses = cases[k].args
        e = linearize.residuals(graph, poses)
        plain = float(np.sum(e * e))
        if close(got[k], 0.5 * ref[k], 1e-6):
            why = "your value is half of F: this course's F has no factor 1/2"
        elif close(got[k], plain, 1e-6):
            why = "your value ignores the information matrices Omega_ij"
        else:
            why = "your value is not sum_ij e_ij^T Omega_ij e_ij"
    lines.append(Line("equals sum_ij e_ij^T Omega_ij e_ij on 3 random graphs with full information matrices",
                      all(ok), why))
    truth = [g for c, g in zip(cases, got, strict=True) if c.kind == "truth"]
    lines.append(Line("is zero at the truth when the measurements are exact", all(abs(v) < 1e-9 for v in truth),
                      "the residuals vanish there, so F must be 0"))
    return lines


def _judge_nll(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[()]] * len(cases), "returns one number per graph and pose set")]
    if not lines[0].ok:
        return lines
    got = [float(o[0]) for o in outputs]
    ref = [_nll_scipy(*c.args) for c in cases]
    F = [linearize.cost(*c.args) for c in cases]
    ok = [close(a, b, 1e-8, 1e-8) for a, b in zip(got, ref, strict=True)]
    why = ""
    if not all(ok):
        k = ok.index(False)
        if close(got[k], 0.5 * F[k], 1e-6):
            why = "your value is F/2: the Gaussian's normalising constant is missing"
        elif close(got[k], F[k], 1e-6):
            why = "your value is F: the negative log-density has a factor 1/2 and a normalising constant"
        elif close(got[k] - 0.5 * F[k], -(ref[k] - 0.5 * F[k]), 1e-6):
            why = "the sign of the normalising constant is wrong"
        else:
            why = "your value differs from -sum_ij log N(e_ij; 0, Sigma_ij)"
    lines.append(Line("equals -sum_ij log N(e_ij; 0, Sigma_ij) from scipy.stats.multivariate_normal", all(ok), why))
    # Problem 1: the NLL minus F/2 does not depend on the poses.
    diffs = []
    for g in {c.meta["graph"] for c in cases if "graph" in c.meta}:
        ks = [k for k, c in enumerate(cases) if c.meta.get("graph") == g]
        a, b = ks[0], ks[1]
        diffs.append(close(got[a] - got[b], 0.5 * (F[a] - F[b]), 1e-6, 1e-8))
    lines.append(Line("changes with the poses exactly as F/2 does (weighted least-squares form)", all(diffs),
                      "" if all(diffs) else
                      f"NLL(X1) - NLL(X2) differs from (F(X1) - F(X2))/2 ({count_failed(diffs)} graphs)"))
    return lines


def _cases_constant(rng: np.random.Generator) -> list[Case]:
    return [Case((random_graph(rng, n=int(rng.integers(3, 8)), loops=1)[0],)) for _ in range(4)]


def _judge_constant(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[()]] * len(cases), "returns one number per graph")]
    if not lines[0].ok:
        return lines
    pairs = []
    for c, o in zip(cases, outputs, strict=True):
        graph = c.args[0]
        pairs.append((o[0], np.array(_nll_scipy(graph, graph.poses) - 0.5 * linearize.cost(graph, graph.poses))))
    lines.append(compare_line("NLL(X) = constant + F(X)/2 with your constant (checked against scipy.stats)", pairs,
                               "your constant does not make up the difference between the NLL and F/2", 1e-8, 1e-8))
    return lines


EXERCISE = Exercise("ex01_map_objective", (
    Task("weighted_squared_error", 1, 1, _cases_weighted, _judge_weighted,
         references=("posegraph_lesson.optimize.linearize.cost", "posegraph_lesson.optimize.linearize.edge_costs")),
    Task("negative_log_likelihood", 2, 1, _graph_cases, _judge_nll),
    Task("nll_constant", 1, 1, _cases_constant, _judge_constant),
), manual=(Manual("problem1", 2),))
