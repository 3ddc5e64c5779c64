"""Pairwise consistency of loop closures through the odometry (PCM, Mangelson et al. 2018).

Two loop closures ``p: a -> b`` and ``q: c -> d`` and the odometry between their ends make a cycle,
``z_p ∘ O(b -> d) ∘ z_q^-1 ∘ O(c -> a)``, that should be the identity up to noise if both are right. Its
squared Mahalanobis distance, under the covariance that the two closures and the odometry steps on the
cycle carry, is chi-square with 3 degrees of freedom for a right pair; a pair far above the chi-square
quantile contradicts itself: at least one of the two is wrong.

The test reads only the odometry and the two closures, not an estimate of the map, so it needs no scale
chosen for the map: a map whose closures start at chi2 ~ 1e5 against the odometry (their information
claims more than the odometry's drift allows) is judged by the drift's own covariance, propagated.

Computation: every closure is turned into the correction it asks of the odometry-chained trajectory X,
``G_p = X_a z_p X_b^-1`` (the identity when the closure agrees with the odometry). Then the cycle of
``p`` and ``q`` is ``Log(G_q^-1 G_p)``, and its covariance, to first order, is
``B_p + B_q + (sum of A_k over the odometry steps k on exactly one of the two paths b <-> d, a <-> c)``
with ``B_p = Ad(X_b) Sigma_p Ad(X_b)^T`` and ``A_k = Ad(X_k+1) Sigma_k Ad(X_k+1)^T`` in the world frame
(steps on both paths are walked both ways and cancel). Prefix sums of ``A_k`` give each pair's
covariance in O(1), so all pairs of a few thousand closures take seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from ..core import se2
from ..core.graph import PoseGraph
from ..core.outliers import odometry_steps
from ..core.synthetic import odometry_chain
from .diagnostics import chi2_threshold

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def adjoint(x: Array) -> Array:
    """``Ad(X)`` of SE(2) poses (K, 3), shape (K, 3, 3): ``X Exp(v) X^-1 = Exp(Ad(X) v)``."""
    x = np.asarray(x, dtype=float).reshape(-1, 3)
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    ad = np.zeros((len(x), 3, 3))
    ad[:, 0, 0], ad[:, 0, 1], ad[:, 1, 0], ad[:, 1, 1] = c, -s, s, c
    ad[:, 0, 2], ad[:, 1, 2], ad[:, 2, 2] = x[:, 1], -x[:, 0], 1.0
    return ad


def _sandwich(ad: Array, cov: Array) -> Array:
    return np.einsum("kij,kjl,kml->kim", ad, cov, ad)


@dataclass(frozen=True)
class ClosureSet:
    """The loop closures of a graph as corrections of its odometry chain.

    Attributes
    ----------
    edges : ndarray of int, shape (C,)
        The closures' edge indices in the graph.
    a, b : ndarray of int, shape (C,)
        Their ends ordered ``a < b`` (a closure stored ``b -> a`` is inverted).
    correction : ndarray, shape (C, 3)
        ``G_p = X_a z_p X_b^-1``.
    closure_cov : ndarray, shape (C, 3, 3)
        ``B_p``, the closure's own covariance in the world frame.
    prefix : ndarray, shape (N, 3, 3)
        ``prefix[k] = sum_{m < k} A_m`` (the odometry steps' world-frame covariances).
    """

    edges: IntArray
    a: IntArray
    b: IntArray
    correction: Array
    closure_cov: Array
    prefix: Array

    @classmethod
    def from_graph(cls, graph: PoseGraph, edges: IntArray) -> ClosureSet:
        steps = odometry_steps(graph)
        if np.isnan(steps).any():
            k = int(np.flatnonzero(np.isnan(steps[:, 0]))[0])
            raise ValueError(f"{graph.name or 'graph'}: no odometry edge between poses {k} and {k + 1}; "
                             "the consistency test walks the odometry chain")
        x = odometry_chain(steps)
        odo_cov = np.zeros((graph.n_poses - 1, 3, 3))
        fwd = graph.j == graph.i + 1
        bwd = graph.i == graph.j + 1
        odo_cov[graph.j[bwd]] = _sandwich(adjoint(graph.z[bwd]), np.linalg.inv(graph.info[bwd]))
        odo_cov[graph.i[fwd]] = np.linalg.inv(graph.info[fwd])
        A = _sandwich(adjoint(x[1:]), odo_cov)
        prefix = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(A, axis=0)])
        edges = np.asarray(edges, dtype=np.int64)
        i, j, z = graph.i[edges], graph.j[edges], graph.z[edges]
        cov = np.linalg.inv(graph.info[edges])
        flip = i > j
        # b -> a measured as z: a -> b is z^-1, whose noise is the right perturbation -Ad(z) delta.
        cov[flip] = _sandwich(adjoint(z[flip]), cov[flip])
        z = np.where(flip[:, None], se2.inverse(z), z)
        a, b = np.minimum(i, j), np.maximum(i, j)
        g = se2.compose(se2.compose(x[a], z), se2.inverse(x[b]))
        return cls(edges, a, b, g, _sandwich(adjoint(x[b]), cov), prefix)

    def unary_chi2(self) -> Array:
        """Each closure against the odometry alone (C,): ``Log(G_p)`` under ``B_p + sum_{a<=k<b} A_k``."""
        r = se2.log(self.correction)
        cov = self.closure_cov + self.prefix[self.b] - self.prefix[self.a]
        return np.einsum("ki,ki->k", r, np.linalg.solve(cov, r[..., None])[..., 0])

    def pair_covariance(self, p: IntArray, q: IntArray) -> Array:
        """Covariance (K, 3, 3) of the cycle residual ``Log(G_q^-1 G_p)`` of pairs ``(p[k], q[k])``, to first order.

        The two closures' own ``B``, plus every odometry step on exactly one of the two paths
        ``b_p <-> b_q`` and ``a_p <-> a_q`` (a step on both is walked once each way and cancels).
        """
        lo1, hi1 = np.minimum(self.b[p], self.b[q]), np.maximum(self.b[p], self.b[q])
        lo2, hi2 = np.minimum(self.a[p], self.a[q]), np.maximum(self.a[p], self.a[q])
        lo3, hi3 = np.maximum(lo1, lo2), np.minimum(hi1, hi2)
        pre = self.prefix
        both = np.where((hi3 > lo3)[:, None, None], pre[np.maximum(hi3, lo3)] - pre[lo3], 0.0)
        return self.closure_cov[p] + self.closure_cov[q] + pre[hi1] - pre[lo1] + pre[hi2] - pre[lo2] - 2.0 * both

    def pair_chi2(self, p: IntArray, q: IntArray) -> Array:
        """The cycle test of closure pairs ``(p[k], q[k])`` (indices into this set), shape (K,)."""
        r = se2.log(se2.compose(se2.inverse(self.correction[q]), self.correction[p]))
        cov = self.pair_covariance(p, q)
        return np.einsum("ki,ki->k", r, np.linalg.solve(cov, r[..., None])[..., 0])

    def conflicts(self, threshold: float, max_pairs: int = 2_500_000,
                  chunk: int = 400_000) -> tuple[IntArray, IntArray, Array]:
        """Pairs ``p < q`` whose cycle test exceeds ``threshold``: two index arrays (K,) and their statistics (K,).

        Every pair is tested when there are at most ``max_pairs``; beyond that (a map with ten thousand
        closures has fifty million pairs) every closure is tested against its 32 neighbours in the order
        of each end (the pairs whose cycles are short, the most telling) and a seeded random sample of
        the other pairs fills the budget: a wrong closure that contradicts a share of the right ones
        still meets hundreds of them.
        """
        c = len(self.edges)
        if c * (c - 1) // 2 <= max_pairs:
            p, q = np.triu_indices(c, 1)
        else:
            p1, q1 = self.neighbour_pairs()
            rng = np.random.default_rng(0)
            m = max(max_pairs - len(p1), 0)
            u, v = rng.integers(0, c, m), rng.integers(0, c, m)
            ok = u != v
            p, q = _unique_pairs(np.r_[p1, np.minimum(u, v)[ok]], np.r_[q1, np.maximum(u, v)[ok]], c)
        keep_p, keep_q, keep_v = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros(0)]
        for s0 in range(0, len(p), chunk):
            pp, qq = p[s0:s0 + chunk], q[s0:s0 + chunk]
            v = self.pair_chi2(pp, qq)
            bad = v > threshold
            keep_p.append(pp[bad])
            keep_q.append(qq[bad])
            keep_v.append(v[bad])
        return np.concatenate(keep_p), np.concatenate(keep_q), np.concatenate(keep_v)

    def neighbour_pairs(self, k: int = 32) -> tuple[IntArray, IntArray]:
        """Each closure with the next ``k`` in the order of ``a`` and of ``b`` (p < q, unique)."""
        c = len(self.edges)
        ps, qs = [], []
        for key in (self.a, self.b):
            order = np.argsort(key, kind="stable")
            for d in range(1, min(k, c - 1) + 1):
                ps.append(order[:-d])
                qs.append(order[d:])
        if not ps:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        p, q = np.concatenate(ps), np.concatenate(qs)
        return _unique_pairs(np.minimum(p, q), np.maximum(p, q), c)


def _unique_pairs(p: IntArray, q: IntArray, c: int) -> tuple[IntArray, IntArray]:
    key = np.unique(p.astype(np.int64) * c + q)
    return key // c, key % c


def noise_scale(unary: Array, quantile: float = 0.1) -> float:
    """How far the covariances are from the noise the data show: ``q(unary) / q(chi2_3)`` at ``quantile``.

    A right closure's unary statistic is ``kappa`` times a chi-square (``kappa = 1`` when the
    information matrices are the noise's, ``kappa << 1`` when they are conservative, as on most real
    maps). A low quantile reads ``kappa`` from the right closures even when most candidates are wrong,
    since wrong closures rarely agree with the odometry better than the right ones.
    """
    u = np.asarray(unary, dtype=float)
    if u.size == 0:
        return 1.0
    return max(float(np.quantile(u, quantile)) / chi2_threshold(quantile), 1e-12)


def evidence(unary: Array, scale: float, gate: float) -> Array:
    """Each closure's weight in the vote (C,): ``log p(unary) - log p(gate)``, p the chi-square tail.

    A closure that agrees with the odometry as well as a right one should (p-value near 1) weighs
    ``-log p(gate)``; one just inside the gate weighs almost nothing; one outside is not a candidate.
    """
    tail = stats.chi2.logsf(np.asarray(unary, dtype=float) / scale, 3)
    return np.maximum(tail - float(stats.chi2.logsf(gate / scale, 3)), 0.0)


def heaviest_consistent_set(n: int, p: IntArray, q: IntArray, weight: Array, seeds: int = 10) -> NDArray[np.bool_]:
    """A set of the ``n`` closures with no conflicting pair ``(p[k], q[k])`` and a large total weight (n,).

    PCM keeps the maximum clique of the consistency graph, which is the maximum independent set of the
    conflict graph; finding it is NP-hard, so this grows sets greedily (GWMIN, Sakai et al. 2003): the
    closures without a conflict left are in; then the closure with the largest ``weight / (1 + weight of
    its conflicts left)`` is kept and its conflicting partners are dropped, until none is left. A few
    right closures that many wrong ones contradict lose that race from an empty start, so it is run
    again from each of the ``seeds`` heaviest closures (kept first), and the heaviest set wins.
    Weighting by :func:`evidence` rather than counting lets closures that agree with the odometry
    outvote a larger group that agrees with it less well.
    """
    import scipy.sparse as sp

    w = np.asarray(weight, dtype=float)
    adj = sp.coo_matrix((np.ones(2 * len(p)), (np.r_[p, q], np.r_[q, p])), shape=(n, n)).tocsr()
    adj.data[:] = 1.0  # duplicates summed: a conflict counts once
    starts = [None, *np.argsort(-w, kind="stable")[:seeds].tolist()]
    best, best_w = np.zeros(n, dtype=bool), -1.0
    for seed in starts:
        keep = _grow(adj, w, seed)
        if w[keep].sum() > best_w + 1e-12:
            best, best_w = keep, float(w[keep].sum())
    return best


def _grow(adj, w: Array, seed: int | None) -> NDArray[np.bool_]:
    n = adj.shape[0]
    keep, alive = np.zeros(n, dtype=bool), np.ones(n, dtype=bool)
    if seed is not None:
        keep[seed], alive[seed] = True, False
        alive[adj.indices[adj.indptr[seed]:adj.indptr[seed + 1]]] = False
    while alive.any():
        a = alive.astype(float)
        free = alive & (adj @ a == 0)
        keep |= free
        alive &= ~free
        if not alive.any():
            break
        cand = np.flatnonzero(alive)
        pressure = (adj @ (w * a))[cand]
        best = cand[np.argmax(w[cand] / (1.0 + pressure))]
        keep[best], alive[best] = True, False
        alive[adj.indices[adj.indptr[best]:adj.indptr[best + 1]]] = False
    return keep
