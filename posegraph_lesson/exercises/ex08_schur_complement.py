"""Exercise 8: the Schur complement (notebook 16): marginal information and marginal covariance of kept poses.

Tasks: ``marginal_information`` (the Schur complement ``H_kk - H_km H_mm^-1 H_mk`` that eliminates every pose
not kept from a symmetric positive definite information matrix, 3 state entries per pose, pose-major) and
``marginal_covariance`` (its inverse). Both are checked on random SPD matrices and on a pose graph's H:
symmetry, positive definiteness, agreement with the kept block of ``H^-1``, the order of the kept poses and
of the eliminated ones, and keeping every pose. Neither function may call an inverse function
(:data:`INVERSES`): the exercise is the way around inverting all of ``H``.
"""

from __future__ import annotations

import numpy as np

from ..core.synthetic import random_graph
from .case_inputs import dense_normal_equations, random_spd
from .comparisons import close, count_failed, shape_line
from .judging import Array, Case, Exercise, Line, Output, Task


def _entries(rows: list[int]) -> Array:
    """State entries (3K,) of pose rows (K,), pose-major."""
    return (3 * np.asarray(rows, dtype=np.int64)[:, None] + np.arange(3)).reshape(-1)


def _kept_block_of_inverse(H: Array, keep: list[int]) -> Array:
    """The reference marginal covariance: the kept poses' block of H^-1 (an oracle independent of the Schur form)."""
    k = _entries(keep)
    return np.linalg.inv(H)[np.ix_(k, k)]


def _permute_poses(H: Array, order: list[int]) -> Array:
    """H with its pose blocks reordered: new pose p is old pose order[p]."""
    s = _entries(order)
    return H[np.ix_(s, s)]


def _cases(rng: np.random.Generator) -> list[Case]:
    """Two-pose systems first (both blocks kept in turn), then larger ones; ``pair`` cases come in twos."""
    cases = []
    for _ in range(2):
        H = random_spd(rng, 6)
        cases.append(Case((H, [0]), "random"))
        cases.append(Case((H, [1]), "random"))
    for n in (3, 5):
        H = random_spd(rng, 3 * n)
        keep = sorted(rng.choice(n, size=2, replace=False).tolist())
        cases.append(Case((H, keep), "pair"))
        cases.append(Case((H, keep[::-1]), "pair_swapped"))
        # The eliminated poses in another order (the kept ones moved with them): the same marginal.
        order = rng.permutation(n).tolist()
        cases.append(Case((_permute_poses(H, order), [order.index(r) for r in keep]), "reordered", {"ref": keep}))
    graph, _ = random_graph(rng, n=6, loops=2)
    H, _ = dense_normal_equations(graph, graph.poses, [0])  # 5 variable poses
    cases.append(Case((H, [0, 4]), "pose_graph"))
    cases.append(Case((random_spd(rng, 6), [1, 0]), "keep_all"))
    return cases


def _kept(case: Case) -> int:
    return 3 * len(case.args[1])


def _common_lines(cases: list[Case], outs: list[Array], as_covariance: bool) -> list[Line]:
    """Symmetry, positive definiteness, the oracle, the order of the kept and of the eliminated poses."""
    sym = [close(o, o.T, 1e-9, 1e-9 * float(np.abs(o).max())) for o in outs]
    lines = [Line("the result is symmetric", all(sym),
                  "" if all(sym) else f"not symmetric ({count_failed(sym)} cases)")]
    pd = [bool(np.linalg.eigvalsh(0.5 * (o + o.T)).min() > 0) for o in outs]
    lines.append(Line("the result is positive definite", all(pd),
                      "" if all(pd) else f"an eigenvalue is <= 0 ({count_failed(pd)} cases)"))
    if not (all(sym) and all(pd)):
        return lines
    cov = [o if as_covariance else np.linalg.inv(o) for o in outs]
    ref = [close(c, _kept_block_of_inverse(*case.args), 1e-6, 1e-12) for c, case in zip(cov, cases, strict=True)]
    what = "it equals" if as_covariance else "its inverse equals"
    why = ("" if all(ref) else f"differs from the kept block of H^-1 ({count_failed(ref)} cases): "
           "is it H_kk - H_km H_mm^-1 H_mk, with H_km the kept rows' columns of the eliminated poses?")
    lines.append(Line(f"{what} the kept poses' block of H^-1 (random SPD matrices and a pose graph's H)",
                      all(ref), why))
    pairs = [(outs[k], outs[k + 1]) for k, c in enumerate(cases) if c.kind == "pair"]
    swap = _entries([1, 0])
    ok = [close(b, a[np.ix_(swap, swap)], 1e-8, 1e-12) for a, b in pairs]
    lines.append(Line("keeping poses [b, a] instead of [a, b] swaps the blocks of the result", all(ok),
                      "" if all(ok) else "the result must follow the order of `keep`"))
    moved = [(outs[k], outs[k - 2]) for k, c in enumerate(cases) if c.kind == "reordered"]
    ok = [close(a, b, 1e-8, 1e-12) for a, b in moved]
    lines.append(Line("the order of the eliminated poses in H does not change the result", all(ok),
                      "" if all(ok) else "renumbering the other poses changed the marginal"))
    return lines


def _kept_matrices(cases: list[Case], outputs: list[Output]) -> tuple[list[Line], list[Array] | None]:
    """The shape verdict on (3K, 3K) results for the K kept poses, and the matrices (None if it fails)."""
    line = shape_line(outputs, [[(_kept(c), _kept(c))] for c in cases], "returns a (3K, 3K) matrix for K kept poses")
    return [line], ([o[0] for o in outputs] if line.ok else None)


def _judge_information(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines, outs = _kept_matrices(cases, outputs)
    if outs is None:
        return lines
    lines += _common_lines(cases, outs, as_covariance=False)
    full = [(o, _permute_poses(c.args[0], c.args[1])) for c, o in zip(cases, outs, strict=True) if c.kind == "keep_all"]
    ok = [close(a, b, 1e-9, 1e-12) for a, b in full]
    lines.append(Line("keeping every pose eliminates nothing (H itself, in the order of `keep`)", all(ok),
                      "" if all(ok) else "with nothing to eliminate the result must be H's blocks"))
    smaller = [bool(np.linalg.eigvalsh(_permute_poses(c.args[0], c.args[1]) - o).min() > -1e-9 * np.abs(o).max())
               for c, o in zip(cases, outs, strict=True)]
    lines.append(Line("the marginal information is no larger than H_kk (H_kk - S is positive semidefinite)",
                      all(smaller), "" if all(smaller) else
                      f"the result exceeds H_kk ({count_failed(smaller)} cases): the correction is subtracted"))
    return lines


def _judge_covariance(cases: list[Case], outputs: list[Output]) -> list[Line]:
    lines, outs = _kept_matrices(cases, outputs)
    if outs is None:
        return lines
    conditional = [close(o, np.linalg.inv(_permute_poses(c.args[0], c.args[1])), 1e-6, 1e-12)
                   for c, o in zip(cases, outs, strict=True) if c.kind != "keep_all"]
    not_conditional = not any(conditional)
    lines.append(Line("it is not H_kk^-1 (the covariance given the other poses)", not_conditional,
                      "" if not_conditional else "H_kk^-1 is the conditional covariance; the marginal inverts S"))
    return lines + _common_lines(cases, outs, as_covariance=True)


_REFS = ("posegraph_lesson.analysis.marginalization.schur_complement",
         "posegraph_lesson.analysis.marginalization.marginal_information",
         "posegraph_lesson.analysis.marginalization.joint_marginal_covariance",
         "posegraph_lesson.analysis.marginalization.conditional_covariance")

#: The inverse functions: the task asks for the Schur complement instead of the inverse of all of H, so an
#: answer built on any of them earns nothing (the call tracer's tripwires; solve or factor instead).
INVERSES = ("numpy.linalg.inv", "numpy.linalg.pinv", "scipy.linalg.inv", "scipy.linalg.pinv", "scipy.linalg.pinvh")

EXERCISE = Exercise("ex08_schur_complement", (
    Task("marginal_information", 2, 1, _cases, _judge_information, references=(*_REFS, *INVERSES)),
    Task("marginal_covariance", 1, 1, _cases, _judge_covariance,
         references=(*_REFS, "posegraph_lesson.analysis.covariance.marginal_covariances", *INVERSES)),
))
