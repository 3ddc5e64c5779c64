"""Exercise 9: initial guesses (notebook 09): the odometry chain and the orientation-first guess.

Tasks: ``odometry_chain`` (compose the consecutive measurements from a start pose), ``estimate_headings``
(all headings by weighted linear least squares on the edge angles, each edge's ``2 pi`` ambiguity resolved
along the odometry chain) and ``estimate_positions`` (the positions that minimise F once the headings are
fixed: one linear solve). Judged on random graphs, some winding around several times, by properties: exact
on noise-free graphs, the anchor kept and the result moving with it, least-squares optimal on noisy ones.
"""

from __future__ import annotations

import numpy as np

from ..core import se2
from ..core.graph import PoseGraph
from ..optimize import initial
from .comparisons import angle_close, close, count_failed, shape_line
from .hints import Mistake, recognise, with_angle
from .judging import Array, Case, Exercise, Line, Output, Task

_TWO_PI = 2.0 * np.pi


# --------------------------------------------------------------------------------------------------
# Test worlds
# --------------------------------------------------------------------------------------------------


def _information(rng: np.random.Generator, m: int) -> Array:
    """Information matrices (m, 3, 3) without translation-heading coupling, of widely varied weight."""
    L = np.eye(2) + 0.4 * rng.normal(size=(m, 2, 2))
    info = np.zeros((m, 3, 3))
    info[:, :2, :2] = 20.0 * (np.einsum("mij,mkj->mik", L, L) + 0.2 * np.eye(2))
    info[:, 2, 2] = rng.uniform(50.0, 400.0, m)
    return info * np.exp(rng.uniform(-2.5, 2.5, m))[:, None, None]


def _world(rng: np.random.Generator, n: int, laps: int, loops: int, noise: float) -> tuple[PoseGraph, Array]:
    """A walk of n poses turning ``laps`` whole times, its odometry chain (edges 0..n-2) and loop closures.

    The estimate in ``graph.poses`` is the truth at pose 0 (the anchor) and random elsewhere: the guesses
    must not use it.
    """
    truth = np.zeros((n, 3))
    truth[0] = rng.uniform(-3.0, 3.0, 3)
    truth[0, 2] = rng.uniform(-np.pi, np.pi)
    turn = _TWO_PI * laps / (n - 1)
    for k in range(1, n):
        step = [rng.uniform(0.6, 1.4), rng.uniform(-0.2, 0.2), turn + rng.uniform(-0.5, 0.5)]
        truth[k] = se2.compose(truth[k - 1], step)
    pairs = [(a, b) for a in range(n) for b in range(a + 2, n)]
    picked = [pairs[p] for p in rng.choice(len(pairs), size=loops, replace=False)]
    if laps:  # at least one closure across most of the walk: its tree path winds around
        picked[0] = (0, n - 1)
    ei = np.array(list(range(n - 1)) + [a for a, _ in picked])
    ej = np.array(list(range(1, n)) + [b for _, b in picked])
    z = se2.relative_pose(truth[ei], truth[ej]) + noise * rng.normal(0.0, [0.05, 0.05, 0.02], (len(ei), 3))
    z[:, 2] = se2.wrap(z[:, 2])
    est = truth.copy()
    est[1:] = rng.uniform(-9.0, 9.0, (n - 1, 3))
    return PoseGraph(est, ei, ej, z, _information(rng, len(ei))), truth


def _moved_anchor(graph: PoseGraph, shift: Array) -> PoseGraph:
    g = graph.copy()
    g.poses = g.poses.copy()
    g.poses[0] = g.poses[0] + shift
    return g


def _scrambled(graph: PoseGraph, rng: np.random.Generator) -> PoseGraph:
    g = graph.copy()
    g.poses = g.poses.copy()
    g.poses[1:] = rng.uniform(-9.0, 9.0, (graph.n_poses - 1, 3))
    return g


# --------------------------------------------------------------------------------------------------
# Task 1: the odometry chain
# --------------------------------------------------------------------------------------------------


def _cases_chain(rng: np.random.Generator) -> list[Case]:
    cases = []
    for k in range(4):
        graph, truth = _world(rng, int(rng.integers(5, 12)), k % 3, 1, 0.0)
        z = graph.z[: graph.n_poses - 1]
        cases.append(Case((z, truth[0].copy()), "exact", {"truth": truth}))
        T = rng.uniform(-3.0, 3.0, 3)
        cases.append(Case((z, se2.compose(T, truth[0])), "moved", {"truth": truth, "T": T}))
    z = rng.normal(0.0, [1.0, 0.5, 1.5], (8, 3))
    z[:, 2] = se2.wrap(z[:, 2])
    cases.append(Case((z, np.zeros(3)), "origin"))
    return cases


def _chain_with(slip: str):
    """The chain composed one of the classic wrong ways."""
    def chain(z: Array, start: Array) -> Array:
        x = [np.asarray(start, float)]
        for d in z:
            p = x[-1]
            if slip == "additive":
                x.append(p + d)
            elif slip == "left":
                x.append(se2.compose(d, p))
            else:
                th = p[2] + d[2]
                x.append(np.r_[p[:2] + se2.rot(th) @ d[:2], th])
        return np.array(x)
    return chain


_CHAIN_MISTAKES = (
    Mistake("x_k+1 = x_k + z_k adds the measurement in the world frame; z_k is in pose k's frame: compose",
            _chain_with("additive")),
    Mistake("z_k (+) x_k composes in the wrong order: the measurement acts in pose k's frame, x_k (+) z_k",
            _chain_with("left")),
    Mistake("z_k's translation is rotated by the heading of pose k, before the turn dtheta_k is added",
            _chain_with("new_heading")),
)


def _judge_chain(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[(len(c.args[0]) + 1, 3)] for c in cases], "returns (N, 3) poses for N - 1 steps")]
    if not lines[0].ok:
        return lines
    got = [o[0] for o in outputs]
    ok = [close(g[0, :2], c.args[1][:2], 1e-9, 1e-9) and angle_close(g[0, 2], c.args[1][2]) for c, g in
          zip(cases, got, strict=True)]
    lines.append(Line("the first pose is the start pose", all(ok), "" if all(ok) else "pose 0 must be `start`"))
    fit = []
    for c, g in zip(cases, got, strict=True):
        e = se2.between_error(g[:-1], g[1:], c.args[0])
        fit.append(bool(np.all(np.abs(e) < 1e-8)))
    why = "" if all(fit) else (recognise(_CHAIN_MISTAKES, cases, outputs, compare=with_angle)
                               or f"some steps do not reproduce their measurement ({count_failed(fit)} chains)")
    lines.append(Line("every step reproduces its measurement: relative_pose(x_k, x_k+1) = z_k", all(fit), why))
    exact = [close(g[:, :2], c.meta["truth"][:, :2], 1e-8, 1e-9) and angle_close(g[:, 2], c.meta["truth"][:, 2], 1e-8)
             for c, g in zip(cases, got, strict=True) if c.kind == "exact"]
    lines.append(Line("noise-free odometry from the true start gives the true poses", all(exact),
                      "" if all(exact) else "the chain misses the true trajectory"))
    moved = []
    for c, g in zip(cases, got, strict=True):
        if c.kind == "moved":
            want = se2.compose(c.meta["T"], c.meta["truth"])
            moved.append(close(g[:, :2], want[:, :2], 1e-8, 1e-9) and angle_close(g[:, 2], want[:, 2], 1e-8))
    lines.append(Line("moving the start by a rigid motion T moves the whole chain by T", all(moved),
                      "" if all(moved) else "the shape of the chain must not depend on where it starts"))
    return lines


# --------------------------------------------------------------------------------------------------
# Task 2: the headings
# --------------------------------------------------------------------------------------------------


def _reference_headings(graph: PoseGraph) -> Array:
    return initial.estimate_headings(graph, initial.spanning_tree(graph, tree="odometry"))


def _heading_variants(graph: PoseGraph) -> dict[str, Array]:
    """Least-squares headings with the classic slips, for the hints."""
    n, m = graph.n_poses, graph.n_edges
    chain = graph.poses[0, 2] + np.r_[0.0, np.cumsum(graph.z[: n - 1, 2])]
    k = np.rint((chain[graph.j] - chain[graph.i] - graph.z[:, 2]) / _TWO_PI)
    A = np.zeros((m, n))
    A[np.arange(m), graph.i], A[np.arange(m), graph.j] = -1.0, 1.0
    out = {"chain": chain}
    for name, d, w in (("no_unwrap", graph.z[:, 2], graph.info[:, 2, 2]),
                       ("unweighted", graph.z[:, 2] + _TWO_PI * k, np.ones(m)),
                       ("free_anchor", graph.z[:, 2] + _TWO_PI * k, graph.info[:, 2, 2])):
        H, b = A.T @ (w[:, None] * A), A.T @ (w * d)
        if name == "free_anchor":
            out[name] = np.linalg.lstsq(H, b, rcond=None)[0]
        else:
            th = np.full(n, graph.poses[0, 2])
            th[1:] = np.linalg.solve(H[1:, 1:], b[1:] - H[1:, 0] * th[0])
            out[name] = th
    return out


_HEADING_HINTS = {
    "no_unwrap": "a loop closure's angle is only known up to 2 pi: add 2 pi k_ij, with k_ij read from the headings "
                 "summed along the chain, before the least squares",
    "chain": "these are the headings summed along the chain: the loop closures must enter the least squares too",
    "unweighted": "every edge counted alike: weight each equation by w_ij = Omega_ij[2, 2]",
    "free_anchor": "pose 0 keeps its heading graph.poses[0, 2]: solve for the others only",
}
_HEADING_MISTAKES = tuple(Mistake(hint, lambda graph, slip=slip: _heading_variants(graph)[slip])
                          for slip, hint in _HEADING_HINTS.items())


def _same_headings(got: list[Array], want: list[Array]) -> bool:
    return angle_close(got[0], want[0], 1e-7)


def _cases_headings(rng: np.random.Generator) -> list[Case]:
    cases = []
    for k in range(3):  # noise-free, 1-2 laps: the 2 pi of each closure must be resolved exactly
        graph, truth = _world(rng, int(rng.integers(10, 18)), 1 + k % 2, 3, 0.0)
        cases.append(Case((graph,), "exact", {"truth": truth}))
    for k in range(3):
        graph, _ = _world(rng, int(rng.integers(8, 16)), k, 4, 1.0)
        cases.append(Case((graph,), "noisy"))
        shift = np.zeros(3)
        shift[2] = rng.uniform(-np.pi, np.pi) + _TWO_PI * int(rng.integers(-2, 3))
        cases.append(Case((_moved_anchor(graph, shift),), "moved", {"alpha": shift[2]}))
        cases.append(Case((_scrambled(graph, rng),), "scrambled"))
    return cases


def _judge_headings(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[(c.args[0].n_poses,)] for c in cases], "returns N headings")]
    if not lines[0].ok:
        return lines
    got = [o[0] for o in outputs]
    ok = [angle_close(g[0], c.args[0].poses[0, 2], 1e-9) for c, g in zip(cases, got, strict=True)]
    lines.append(Line("pose 0 keeps its heading (the anchor)", all(ok),
                      "" if all(ok) else _HEADING_HINTS["free_anchor"]))

    mistake = recognise(_HEADING_MISTAKES, cases, outputs, compare=_same_headings)
    exact = [angle_close(g, c.meta["truth"][:, 2], 1e-8) for c, g in zip(cases, got, strict=True) if c.kind == "exact"]
    k_bad = next((k for k, c in enumerate(cases) if c.kind == "exact" and not angle_close(got[k], c.meta["truth"][:, 2],
                                                                                           1e-8)), None)
    lines.append(Line("noise-free graphs winding once or twice around: the true headings (every 2 pi resolved)",
                      all(exact), "" if k_bad is None else mistake or "the headings miss the truth on a noise-free "
                                                                     "graph: is each closure's k_ij right?"))
    ls = [(k, angle_close(g, _reference_headings(c.args[0]), 1e-7)) for k, (c, g) in enumerate(zip(cases, got,
                                                                                                  strict=True))
          if c.kind == "noisy"]
    k_bad = next((k for k, f in ls if not f), None)
    why = "" if k_bad is None else mistake or f"not the least-squares headings ({count_failed([f for _, f in ls])})"
    lines.append(Line("noisy graphs: the weighted least-squares headings", k_bad is None, why))
    moved = [angle_close(got[k] - c.meta["alpha"], got[k - 1], 1e-7) for k, c in enumerate(cases) if c.kind == "moved"]
    lines.append(Line("turning the anchor by alpha (whole turns included) turns every heading by alpha", all(moved),
                      "" if all(moved) else "the headings must follow the anchor's heading (and no k_ij may depend "
                                            "on how the anchor's angle is written)"))
    same = [angle_close(got[k], got[k - 2], 1e-9) for k, c in enumerate(cases) if c.kind == "scrambled"]
    lines.append(Line("the estimates of the other poses in graph.poses are not used", all(same),
                      "" if all(same) else "the guess may use only the measurements and pose 0"))
    return lines


# --------------------------------------------------------------------------------------------------
# Task 3: the positions given the headings
# --------------------------------------------------------------------------------------------------


def _positions_ls(graph: PoseGraph, headings: Array, frame: str = "i", weighted: bool = True) -> Array:
    """Least-squares positions for fixed headings, pose 0 held (the slips: frame "j", weighted=False)."""
    n = graph.n_poses
    th = np.asarray(headings, float)
    H, b = np.zeros((2 * n, 2 * n)), np.zeros(2 * n)
    for i, j, z, info in zip(graph.i, graph.j, graph.z, graph.info, strict=True):
        R = se2.rot(th[i] if frame == "i" else th[j])
        G = R @ se2.rot(z[2])
        Q = G @ info[:2, :2] @ G.T if weighted else np.eye(2)
        c = R @ z[:2]
        si, sj = slice(2 * i, 2 * i + 2), slice(2 * j, 2 * j + 2)
        H[si, si] += Q
        H[sj, sj] += Q
        H[si, sj] -= Q
        H[sj, si] -= Q
        b[si] -= Q @ c
        b[sj] += Q @ c
    t = np.zeros(2 * n)
    t[:2] = graph.poses[0, :2]
    t[2:] = np.linalg.solve(H[2:, 2:], b[2:] - H[2:, :2] @ t[:2])
    return np.column_stack([t.reshape(n, 2), th])


def _chain_positions(graph: PoseGraph, headings: Array) -> Array:
    """Positions composed along the odometry chain with the given headings (the slip that skips the closures)."""
    x = np.column_stack([np.zeros((graph.n_poses, 2)), headings])
    x[0, :2] = graph.poses[0, :2]
    for p in range(1, graph.n_poses):
        x[p, :2] = x[p - 1, :2] + se2.rot(headings[p - 1]) @ graph.z[p - 1, :2]
    return x


_POSITION_MISTAKES = (
    Mistake("z_ij's translation is in pose i's frame: t_j - t_i should equal R(theta_i) t_z, not R(theta_j) t_z",
            lambda graph, headings: _positions_ls(graph, headings, frame="j")),
    Mistake("every edge counted alike: weight each edge by its Omega_tt, rotated into the world frame",
            lambda graph, headings: _positions_ls(graph, headings, weighted=False)),
    Mistake("these are the positions composed along the chain: the loop closures must enter the least squares too",
            _chain_positions),
)


def _same_positions(got: list[Array], want: list[Array]) -> bool:
    return close(got[0][:, :2], want[0][:, :2], 1e-6, 1e-8)


def _cases_positions(rng: np.random.Generator) -> list[Case]:
    cases = []
    for k in range(3):
        graph, truth = _world(rng, int(rng.integers(6, 14)), k % 2, 3, 0.0)
        cases.append(Case((graph, truth[:, 2].copy()), "exact", {"truth": truth}))
    for k in range(3):
        graph, truth = _world(rng, int(rng.integers(6, 14)), k, 4, 1.0)
        headings = truth[:, 2] + rng.normal(0.0, 0.05, graph.n_poses)
        headings[0] = graph.poses[0, 2]
        cases.append(Case((graph, headings), "noisy"))
        shift = np.r_[rng.uniform(-5.0, 5.0, 2), 0.0]
        cases.append(Case((_moved_anchor(graph, shift), headings), "moved", {"shift": shift[:2]}))
        cases.append(Case((_scrambled(graph, rng), headings), "scrambled"))
    return cases


def _judge_positions(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines = [shape_line(outputs, [[(c.args[0].n_poses, 3)] for c in cases], "returns (N, 3) poses")]
    if not lines[0].ok:
        return lines
    got = [o[0] for o in outputs]
    ok = [angle_close(g[:, 2], c.args[1], 1e-9) for c, g in zip(cases, got, strict=True)]
    lines.append(Line("the headings are the given ones", all(ok), "" if all(ok) else "keep `headings` as column 2"))
    ok = [close(g[0, :2], c.args[0].poses[0, :2], 1e-9, 1e-9) for c, g in zip(cases, got, strict=True)]
    lines.append(Line("pose 0 keeps its position (the anchor)", all(ok),
                      "" if all(ok) else "pose 0's position is graph.poses[0, :2]: solve for the others only"))

    mistake = recognise(_POSITION_MISTAKES, cases, outputs, compare=_same_positions)
    bad = [k for k, c in enumerate(cases) if c.kind == "exact" and not close(got[k][:, :2], c.meta["truth"][:, :2],
                                                                             1e-7, 1e-8)]
    n_exact = sum(c.kind == "exact" for c in cases)
    why = "" if not bad else mistake or f"the positions miss the truth ({len(bad)} of {n_exact} graphs)"
    lines.append(Line("noise-free graphs with the true headings: the true positions", not bad, why))
    bad = [k for k, c in enumerate(cases) if c.kind == "noisy" and not close(
        got[k][:, :2], initial.estimate_positions(c.args[0], c.args[1], anchors=np.array([0]))[:, :2], 1e-6, 1e-8)]
    lines.append(Line("noisy graphs: the positions that minimise F for these headings", not bad,
                      "" if not bad else mistake or ("not the minimiser of F over the positions: each edge's "
                                                     "residual is weighted by Omega_tt in its own frame")))
    moved = [close(got[k][:, :2] - c.meta["shift"], got[k - 1][:, :2], 1e-7, 1e-8) for k, c in enumerate(cases)
             if c.kind == "moved"]
    lines.append(Line("moving the anchor's position by d moves every position by d", all(moved),
                      "" if all(moved) else "the positions must follow the anchor"))
    same = [close(got[k], got[k - 2], 1e-9, 1e-9) for k, c in enumerate(cases) if c.kind == "scrambled"]
    lines.append(Line("the estimates of the other poses in graph.poses are not used", all(same),
                      "" if all(same) else "the guess may use only the measurements, the headings and pose 0"))
    return lines


_GUESSES = ("posegraph_lesson.optimize.initial.initial_guess", "posegraph_lesson.optimize.initial.orientation_first",
            "posegraph_lesson.optimize.initial.chordal")

EXERCISE = Exercise("ex09_initial_guesses", (
    Task("odometry_chain", 1, 1, _cases_chain, _judge_chain,
         references=(*_GUESSES, "posegraph_lesson.core.synthetic.odometry_chain",
                     "posegraph_lesson.core.trees.compose_along_tree")),
    Task("estimate_headings", 2, 1, _cases_headings, _judge_headings,
         references=(*_GUESSES, "posegraph_lesson.optimize.initial.estimate_headings",
                     "posegraph_lesson.optimize.initial.chordal_headings",
                     "posegraph_lesson.optimize.initial.unwrap_edge_angles")),
    Task("estimate_positions", 2, 1, _cases_positions, _judge_positions,
         references=(*_GUESSES, "posegraph_lesson.optimize.initial.estimate_positions")),
))
