"""Exercise 1: from the MAP estimate to weighted least squares (Problem 1).

Tasks: the objective F, the negative log-likelihood of Gaussian edges (against scipy.stats), and
the constant that separates the two; the derivation of Problem 1 is graded by hand.
"""

from __future__ import annotations

import numpy as np

from ..core.graph import PoseGraph
from ..core.synthetic import random_graph
from ..optimize import linearize
from .comparisons import close, compare_line, count_failed, scalar_outputs, shape_line
from .hints import Mistake, recognise
from .judging import Array, Case, Exercise, Line, Manual, Output, Task


def _nll_scipy(graph: PoseGraph, poses: Array) -> float:
    """-sum_ij log N(e_ij; 0, Sigma_ij) with scipy.stats (the reference for Problem 1)."""
    from scipy.stats import multivariate_normal

    e = linearize.residuals(graph, poses)
    return -float(sum(multivariate_normal(mean=np.zeros(3), cov=np.linalg.inv(graph.info[k])).logpdf(e[k])
                      for k in range(graph.n_edges)))


def _weighted(graph: PoseGraph, poses: Array, info: str = "omega") -> float:
    """sum e^T W e with W the information ("omega"), the covariance ("sigma") or the identity ("none")."""
    e = linearize.residuals(graph, poses)
    W = {"omega": graph.info, "sigma": np.linalg.inv(graph.info), "none": np.eye(3)[None]}[info]
    return float(np.einsum("ki,kij,kj->", e, np.broadcast_to(W, graph.info.shape), e))


def _constant(graph: PoseGraph, two_pi: bool = True, logdet_sign: float = 1.0, edges: int | None = None) -> float:
    """The Gaussian's constant, sum_ij (3/2 log 2 pi + 1/2 log det Sigma_ij), done right or in a classic wrong way:
    without the 2 pi term, with log det Omega in place of log det Sigma, or for ``edges`` edges only."""
    logdet = -np.linalg.slogdet(graph.info)[1]  # log det Sigma = -log det Omega
    per = (1.5 * np.log(2 * np.pi) if two_pi else 0.0) + 0.5 * logdet_sign * logdet
    return float(np.sum(per[: edges if edges is not None else graph.n_edges]))


_WEIGHTED_MISTAKES = (
    Mistake("your value is half of F: this course's F has no factor 1/2", lambda g, x: 0.5 * _weighted(g, x)),
    Mistake("your value ignores the information matrices Omega_ij", lambda g, x: _weighted(g, x, "none")),
    Mistake("you weighted with Sigma_ij = Omega_ij^-1; F weights each residual with the information Omega_ij",
            lambda g, x: _weighted(g, x, "sigma")),
)
_NLL_MISTAKES = (
    Mistake("your value is F/2: the Gaussian's normalising constant is missing", lambda g, x: 0.5 * _weighted(g, x)),
    Mistake("your value is F: the negative log-density has a factor 1/2 and a normalising constant",
            lambda g, x: _weighted(g, x)),
    Mistake("the sign of the normalising constant is wrong", lambda g, x: 0.5 * _weighted(g, x) - _constant(g)),
    Mistake("the normalising constant has no (3/2) log(2 pi) per edge (a 3-dimensional Gaussian: (2 pi)^3)",
            lambda g, x: 0.5 * _weighted(g, x) + _constant(g, two_pi=False)),
    Mistake("the constant has log det Omega where the density has log det Sigma = -log det Omega",
            lambda g, x: 0.5 * _weighted(g, x) + _constant(g, logdet_sign=-1.0)),
)
_CONSTANT_MISTAKES = (
    Mistake("your constant has no (3/2) log(2 pi) per edge (a 3-dimensional Gaussian: (2 pi)^3)",
            lambda g: _constant(g, two_pi=False)),
    Mistake("your constant has log det Omega where the density has log det Sigma = -log det Omega",
            lambda g: _constant(g, logdet_sign=-1.0)),
    Mistake("your constant is one edge's: the NLL sums a constant over every edge", lambda g: _constant(g, edges=1)),
    Mistake("the sign of your constant is flipped", lambda g: -_constant(g)),
)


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
    lines, got = scalar_outputs(outputs, "returns one number per graph")
    if got is None:
        return lines
    ref = [linearize.cost(c.args[0], c.args[1]) for c in cases]
    ok = [close(a, b, 1e-8, 1e-9) for a, b in zip(got, ref, strict=True)]
    why = "" if all(ok) else (recognise(_WEIGHTED_MISTAKES, cases, outputs)
                              or "your value is not sum_ij e_ij^T Omega_ij e_ij")
    lines.append(Line("equals sum_ij e_ij^T Omega_ij e_ij on 3 random graphs with full information matrices",
                      all(ok), why))
    truth = [g for c, g in zip(cases, got, strict=True) if c.kind == "truth"]
    lines.append(Line("is zero at the truth when the measurements are exact", all(abs(v) < 1e-9 for v in truth),
                      "the residuals vanish there, so F must be 0"))
    return lines


def _judge_nll(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines, got = scalar_outputs(outputs, "returns one number per graph and pose set")
    if got is None:
        return lines
    ref = [_nll_scipy(*c.args) for c in cases]
    F = [linearize.cost(*c.args) for c in cases]
    ok = [close(a, b, 1e-8, 1e-8) for a, b in zip(got, ref, strict=True)]
    why = "" if all(ok) else (recognise(_NLL_MISTAKES, cases, outputs)
                              or "your value differs from -sum_ij log N(e_ij; 0, Sigma_ij)")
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
    line = compare_line("NLL(X) = constant + F(X)/2 with your constant (checked against scipy.stats)", pairs,
                        "your constant does not make up the difference between the NLL and F/2", 1e-8, 1e-8)
    hint = "" if line.ok else recognise(_CONSTANT_MISTAKES, cases, outputs)
    return [*lines, Line(line.what, line.ok, hint or line.why)]


EXERCISE = Exercise("ex01_map_objective", (
    Task("weighted_squared_error", 1, 1, _cases_weighted, _judge_weighted,
         references=("posegraph_lesson.optimize.linearize.cost", "posegraph_lesson.optimize.linearize.edge_costs")),
    Task("negative_log_likelihood", 2, 1, _graph_cases, _judge_nll),
    Task("nll_constant", 1, 1, _cases_constant, _judge_constant),
), manual=(Manual("problem1", 2),))
