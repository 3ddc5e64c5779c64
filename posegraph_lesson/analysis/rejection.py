"""``robust_solve``: one call that rejects wrong loop closures and solves, with no scale to tune per map.

Three stages, each with a reason:

1. **Consistency** (:mod:`posegraph_lesson.analysis.consistency`, PCM): every loop closure is tested against
   the odometry alone and every pair of closures through the odometry cycle they close; the largest
   set without a conflicting pair is kept. The test reads the odometry and the closures only, so it
   works the same on a map whose closures start at chi2 ~ 1e5 (ring) and on one whose information is
   ill-conditioned (intel). Its gate is a chi-square quantile times the noise scale the closures
   themselves show (:func:`~posegraph_lesson.analysis.consistency.noise_scale`): most public maps' information
   is conservative by a factor of 10 to 50.
2. **Initial estimate**: least squares (LM) from the odometry on the odometry and the kept closures;
   a kept closure that the joint optimum contradicts (chi2 above the same gate) is dropped and the
   solve repeated. From there every right closure has a small error and every wrong one a large one.
3. **Final solve**: every closure left out is tested against that estimate (the innovation test,
   :func:`predicted_chi2`: its residual under its own covariance plus that of the estimate of its two
   poses, in units where translation and rotation show one noise level, :func:`block_noise`); those whose
   DCS scale there would be at least 1/2 (weight at least 1/4, ``chi2 <= 3 Phi``) come back, and LM
   with DCS runs on the odometry, the kept and the returned closures, started from that estimate, with
   ``Phi`` the chi-square quantile times ``F*/dof`` of stage 2 (the noise level of the kept graph). A
   right closure that the vote dropped comes back; a wrong one stays out (weight 0), or near 0. Testing
   before the solve matters: a wrong closure given even a fifth of its weight pulls the map towards it,
   its chi2 shrinks, and DCS gives it back its full weight. The result's weights are the final DCS
   weights (0 on the closures left out), and ``rejected`` marks the closures whose weight ended below 0.1.

Where it fails, and why (chapter 13 shows both): a consistent group of wrong closures larger than the
set of right closures it contradicts wins the consistency vote; a wrong closure between two places that
no right closure ties together (a sparsely closed map) contradicts nothing, and is kept.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..core.graph import PoseGraph
from ..optimize.linearize import edge_costs
from ..optimize.solvers import SolverResult, levenberg_marquardt
from .consistency import ClosureSet, evidence, heaviest_consistent_set, noise_scale
from .diagnostics import chi2_threshold, degrees_of_freedom, residual_chi2, standardized_chi2

#: A closure whose final weight is below this counts as rejected.
REJECTED_WEIGHT = 0.1
#: A dropped closure comes back when its predicted chi2 at the stage-2 estimate is at most this times Phi,
#: where DCS's scale is at least 1/2 (``2 Phi / (Phi + chi2) >= 1/2``, a weight of at least 1/4).
READMIT = 3.0


def consistent_closures(graph: PoseGraph, *, confidence: float = 1.0 - 1e-5) -> dict[str, Any]:
    """Stage 1: which loop closures form the largest mutually consistent set.

    Parameters
    ----------
    graph : PoseGraph
        With its odometry chain (edges ``k -> k+1``) complete.
    confidence : float
        The chi-square (3 dof) quantile of the gate, before scaling by the noise scale.

    Returns
    -------
    dict
        ``closures`` (edge indices, (C,)), ``kept`` (mask over all edges, (M,): odometry and the kept
        closures), ``unary`` (each closure's test against the odometry, (C,)), ``scale`` (the noise
        scale), ``gate`` (the threshold), ``conflicts`` (the conflicting pairs, two arrays of indices
        into ``closures``).
    """
    closures = np.flatnonzero(graph.is_loop_closure)
    cs = ClosureSet.from_graph(graph, closures)
    unary = cs.unary_chi2()
    quantile = chi2_threshold(confidence)
    # A first scale from the lowest few statistics (right even when most candidates are wrong), then the
    # scale of the set that first vote kept: the pairs are tested once, down to a hundredth of the gate.
    scale = noise_scale(unary, min(0.1, max(0.02, 3.0 / max(len(unary), 1))))
    low = 0.01 * scale * quantile
    p, q, v = cs.conflicts(low)
    for refine in (True, False):
        gate = scale * quantile
        keep = _vote(unary, p, q, v, scale, gate)
        if refine and keep.any():
            scale = noise_scale(unary[keep])
            if scale * quantile < low:  # a gate below what was kept: test the pairs again
                low = 0.01 * scale * quantile
                p, q, v = cs.conflicts(low)
    kept = ~graph.is_loop_closure
    kept[closures[keep]] = True
    bad = v > gate
    return {"closures": closures, "kept": kept, "unary": unary, "scale": scale, "gate": gate,
            "conflicts": (p[bad], q[bad])}


def _vote(unary: NDArray[np.float64], p: NDArray[np.int64], q: NDArray[np.int64], v: NDArray[np.float64],
          scale: float, gate: float) -> NDArray[np.bool_]:
    """The closures (mask (C,)) kept by the evidence-weighted vote over the pairs whose statistic ``v`` > gate."""
    # A closure that contradicts the odometry alone is out before the vote.
    ok = unary <= gate
    use = (v > gate) & ok[p] & ok[q]
    sub = np.flatnonzero(ok)
    where = np.full(len(unary), -1)
    where[sub] = np.arange(len(sub))
    keep_sub = heaviest_consistent_set(len(sub), where[p[use]], where[q[use]], evidence(unary[sub], scale, gate))
    keep = np.zeros(len(unary), dtype=bool)
    keep[sub[keep_sub]] = True
    return keep


def robust_solve(graph: PoseGraph, *, confidence: float = 1.0 - 1e-5,
                 max_iterations: int = 100, linear_solver: str = "auto") -> SolverResult:
    """Reject wrong loop closures and solve: consistency test, least squares on the kept set, then DCS.

    No kernel scale is asked for: both thresholds are chi-square quantiles scaled by the noise level the
    data show (see the module docstring). The odometry (edges ``k -> k+1``) is trusted.

    Parameters
    ----------
    graph : PoseGraph
        The odometry chain must be complete; the solve starts from it (``init="odometry"``).
    confidence : float
        The chi-square (3 dof) quantile of every threshold: the consistency gate (times the closures'
        noise scale), the check of the kept closures and the final DCS ``Phi`` (times ``F*/dof`` of the
        kept graph). A right edge is judged wrong by chance with about ``1 - confidence``.
    max_iterations : int
        Cap of each LM run.
    linear_solver : str

    Returns
    -------
    SolverResult
        Of the final DCS run (its ``initial_cost`` is the robust cost at the stage-2 estimate), with
        ``weights`` (M,) the final DCS weights (1 on the odometry) and ``rejected`` (M,) True on the
        loop closures whose weight ended below :data:`REJECTED_WEIGHT`. ``details`` holds what the
        stages found: ``consistency`` (the stage-1 dict, with ``kept_after_check`` and ``readmitted``,
        masks (M,)), ``initial`` (the stage-2 result), ``phi``.
    """
    stage1 = consistent_closures(graph, confidence=confidence)
    kept, first, noise = _initial_estimate(graph, stage1["kept"], confidence, max_iterations, linear_solver)
    stage1["kept_after_check"] = kept
    quantile = chi2_threshold(confidence)
    phi = noise * quantile
    candidates = kept.copy()
    dropped = np.flatnonzero(~kept)
    if dropped.size:
        candidates[dropped[_readmissible(graph, kept, first, dropped, quantile, max_iterations, linear_solver)]] = True
    stage1["readmitted"] = candidates & ~kept
    final = levenberg_marquardt(graph.without_edges(np.flatnonzero(~candidates)), poses=first.poses, kernel="dcs",
                                kernel_scale=phi, max_iterations=max_iterations, linear_solver=linear_solver)
    weights = np.zeros(graph.n_edges)
    weights[candidates] = np.ones(candidates.sum()) if final.weights is None else final.weights
    final.weights = weights
    final.rejected = _rejected(graph, weights)
    final.details = {"consistency": stage1, "initial": first, "phi": phi}
    return final


def predicted_chi2(result: SolverResult, graph: PoseGraph, edges: NDArray[np.int64],
                   chunk: int = 100) -> NDArray[np.float64]:
    """How well a solve predicts edges it did not use: ``e^T (Sigma_k + J_k H^-1 J_k^T)^-1 e`` (K,).

    The innovation test: at the optimum of a graph without edge ``k`` (``result``, on the same poses as
    ``graph``), the edge's residual has the covariance of its own noise plus that of the estimate of its
    two poses, so the statistic is chi-square with 3 dof for a right edge, in the units of ``graph``'s
    information (compare it with the noise level times a quantile).

    Parameters
    ----------
    result : SolverResult
        A least-squares solve of a subgraph of ``graph`` with all its poses.
    graph : PoseGraph
    edges : array_like of int, shape (K,)
        Edges of ``graph``.
    chunk : int
        Edges per block of right-hand sides (memory: ``3 chunk`` vectors of the state's size).
    """
    return residual_chi2(result, graph, edges, leverage=1.0, chunk=chunk)


def _initial_estimate(graph: PoseGraph, kept: NDArray[np.bool_], confidence: float, max_iterations: int,
                      linear_solver: str, rounds: int = 10) -> tuple[NDArray[np.bool_], SolverResult, float]:
    """Stage 2: least squares on the kept edges, dropping the closures that the optimum contradicts.

    A wrong closure between two places that the odometry leaves loose passes every pairwise test, yet
    at the joint optimum it pulls against the rest; its own pull hides it from the plain chi2 there, not
    from the leverage-corrected one. The noise level of the optimum is ``F*/dof`` of the kept graph;
    while some kept closure's corrected chi2 exceeds that times the ``confidence`` quantile, the ones
    above half the largest are dropped and the solve is repeated (iterative removal of the worst edges,
    at most ``rounds`` times). A right closure dropped here is not lost: stage 3 tests every closure
    left out against this optimum.

    Returns
    -------
    kept : ndarray of bool (M,)
    result : SolverResult
        The last least-squares solve.
    noise : float
        ``F*/dof`` of the last kept graph.
    """
    kept = kept.copy()
    closure = graph.is_loop_closure
    quantile = chi2_threshold(confidence)
    res = None
    for _ in range(rounds):
        sub = np.flatnonzero(kept)
        kept_graph = graph.without_edges(np.flatnonzero(~kept))
        # The first solve starts from the odometry, the later ones from the last optimum (a few edges fewer).
        start = {"init": "odometry"} if res is None else {"poses": res.poses}
        res = levenberg_marquardt(kept_graph, max_iterations=max_iterations, linear_solver=linear_solver, **start)
        dof = degrees_of_freedom(kept_graph)
        noise = max(res.cost / dof, 1e-12) if dof > 0 else 1.0
        chi2 = _suspect_chi2(res, graph, sub, closure[sub], noise)
        bad = chi2 > noise * quantile
        if not bad.any():
            break
        kept[sub[bad & (chi2 >= 0.5 * chi2[bad].max())]] = False
    return kept, res, noise


def _suspect_chi2(res: SolverResult, graph: PoseGraph, sub: NDArray[np.int64], closure: NDArray[np.bool_],
                  noise: float, most: int = 100) -> NDArray[np.float64]:
    """Leverage-corrected chi2 (:func:`~posegraph_lesson.analysis.diagnostics.standardized_chi2`) of the kept closures
    most likely to be wrong, 0 elsewhere, shape (len(sub),).

    The suspects (at most ``most``, the largest first): closures whose plain chi2 at the optimum is in
    the top tenth a right edge would reach even without the deflation, and closures whose corrected
    chi2 estimated by sampling (:func:`sampled_corrected_chi2`) is above half the gate. The second kind
    matters: a wrong closure between two places that only long odometry chains join carries nearly all
    the information about their relative pose, so the optimum satisfies it (plain chi2 near 0) by
    bending the map. Only the suspects need the exact correction's solves.
    """
    plain = edge_costs(graph, res.poses)[sub]
    quantile = chi2_threshold(0.9)
    rough = np.zeros(len(sub))
    loops = np.flatnonzero(closure)
    rough[loops] = sampled_corrected_chi2(res, loops)
    gate = noise * chi2_threshold(1.0 - 1e-5)
    cand = np.flatnonzero(closure & ((plain > noise * quantile) | (rough > 0.5 * gate)))
    cand = cand[np.argsort(np.maximum(plain, rough)[cand])[::-1][:most]]
    out = np.zeros(len(sub))
    if cand.size:
        # Edge indices of the kept graph: the kept edges keep their order.
        out[cand] = standardized_chi2(res, cand)
    return out


def sampled_corrected_chi2(result: SolverResult, edges: NDArray[np.int64], samples: int = 64,
                           seed: int = 0) -> NDArray[np.float64]:
    """A cheap estimate of the leverage-corrected chi2 of edges of a solved graph (K,), for screening.

    ``J_k H^-1 J_k^T`` is estimated from ``samples`` draws ``dx ~ N(0, H^-1)``: with ``u_m`` drawn with
    covariance ``Omega_m`` on every edge, ``g = sum_m J_m^T u_m`` has covariance ``H``, so one solve
    ``dx = H^-1 g`` per draw (instead of three per edge). An edge whose estimated
    ``Sigma_k - J_k H^-1 J_k^T`` is not positive definite (nearly all the information on its relative
    pose is its own) gets ``inf``. Relative error of the covariance estimate about ``sqrt(2 / samples)``.
    """
    e, S = _sampled_residual_covariance(result, edges, samples, seed)
    out = np.full(len(e), np.inf)
    pd = np.all(np.linalg.eigvalsh(S) > 0, axis=1)
    out[pd] = np.einsum("ki,ki->k", e[pd], np.linalg.solve(S[pd], e[pd][..., None])[..., 0])
    return out


def _sampled_residual_covariance(result: SolverResult, edges: NDArray[np.int64], samples: int,
                                 seed: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Residuals (K, 3) and sampled ``Sigma_k - J_k H^-1 J_k^T`` (K, 3, 3) of edges of a solved graph."""
    from ..core import se2
    from ..optimize.linalg import make_solver
    from ..optimize.linearize import residuals as edge_residuals
    from .covariance import posterior_information

    graph, x = result.problem.graph, result.poses
    k = np.asarray(edges, dtype=np.int64).reshape(-1)
    H, var = posterior_information(result)
    solver = make_solver("auto")
    solver.factor(H)
    A, B = se2.between_jacobians(x[graph.i], x[graph.j], graph.z)
    rng = np.random.default_rng(seed)
    u = np.linalg.cholesky(graph.info) @ rng.standard_normal((graph.n_edges, 3, samples))
    g = np.zeros((H.shape[0], samples))
    for blk, ends in ((A, graph.i), (B, graph.j)):
        ok = var[ends] >= 0
        np.add.at(g, var[ends[ok]][:, None] + np.arange(3), np.einsum("mji,mjs->mis", blk[ok], u[ok]))
    dx = np.vstack([solver.solve(g), np.zeros((3, samples))])  # a last zero block for anchored poses
    rows = np.where(var >= 0, var, H.shape[0])[:, None] + np.arange(3)  # (N, 3) rows of dx of each pose
    r = np.einsum("kij,kjs->kis", A[k], dx[rows[graph.i[k]]]) + np.einsum("kij,kjs->kis", B[k], dx[rows[graph.j[k]]])
    S = np.linalg.inv(graph.info[k]) - np.einsum("kis,kjs->kij", r, r) / samples
    return edge_residuals(graph, x, error=result.problem.error)[k], S


def block_noise(result: SolverResult, edges: NDArray[np.int64], samples: int = 64,
                seed: int = 0) -> tuple[float, float]:
    """Noise levels of the translation and the rotation parts of edges of a solved graph: ``(s_t, s_r)``.

    Variance component estimation: at the optimum a residual has covariance ``s S_k`` with
    ``S_k = Sigma_k - J_k H^-1 J_k^T``, so for each block ``b`` of the residual
    ``s_b = sum_k e_b^T W_b e_b / sum_k tr(W_b S_bb)`` with ``W_b`` the inverse of ``Sigma_k``'s block
    (``S`` estimated by sampling as in :func:`sampled_corrected_chi2`; the ratio is linear in it, so the
    sampling adds noise, not bias); 1 for a block whose information is right. A file can be
    conservative by different factors on the two (on intel the translation information is many times
    more conservative than the rotation information), and one level for both (``F*/dof``) then judges a
    wrong closure whose heading is nearly right that many times too leniently. ``nan`` for fewer than
    ten edges.
    """
    e, S = _sampled_residual_covariance(result, edges, samples, seed)
    if len(e) < 10:
        return float("nan"), float("nan")
    sigma = np.linalg.inv(result.problem.graph.info[np.asarray(edges, dtype=np.int64).reshape(-1)])
    out = []
    for blk in (slice(0, 2), slice(2, 3)):
        W = np.linalg.inv(sigma[:, blk, blk])
        num = np.einsum("ki,kij,kj->", e[:, blk], W, e[:, blk])
        den = np.einsum("kij,kji->", W, S[:, blk, blk])
        out.append(float(num / den) if den > 0 else float("nan"))
    return out[0], out[1]


def _readmissible(graph: PoseGraph, kept: NDArray[np.bool_], first: SolverResult, dropped: NDArray[np.int64],
                  quantile: float, max_iterations: int, linear_solver: str) -> NDArray[np.bool_]:
    """Stage 3's test of the left-out edges (mask (len(dropped),)): predicted chi2 <= READMIT Phi.

    The test runs in units where translation and rotation have one noise level: every edge's
    information is rescaled by the blocks' levels that the kept closures show (:func:`block_noise`), the
    kept graph is solved again from ``first`` in those units, and ``Phi`` is the quantile times its
    ``F*/dof``. Where the levels cannot be estimated the file's units are kept.
    """
    closure = graph.is_loop_closure
    s_t, s_r = block_noise(first, np.flatnonzero(closure[kept]))
    test, res = graph, first
    if np.isfinite(s_t) and np.isfinite(s_r) and s_t > 0 and s_r > 0:
        d = 1.0 / np.sqrt([s_t, s_t, s_r])
        test = graph.copy()
        test.info = graph.info * d[:, None] * d[None, :]
        kept_graph = test.without_edges(np.flatnonzero(~kept))
        res = levenberg_marquardt(kept_graph, poses=first.poses, max_iterations=max_iterations,
                                  linear_solver=linear_solver)
    dof = degrees_of_freedom(res.problem.graph)
    phi = quantile * (max(res.cost / dof, 1e-12) if dof > 0 else 1.0)
    return predicted_chi2(res, test, dropped) <= READMIT * phi


def _rejected(graph: PoseGraph, weights: NDArray[np.float64] | None) -> NDArray[np.bool_]:
    w = np.ones(graph.n_edges) if weights is None else weights
    return graph.is_loop_closure & (w < REJECTED_WEIGHT)
