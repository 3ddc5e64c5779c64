"""Wrong loop closures for any pose graph: random ones, nearby ones, and groups that agree with each other.

:func:`add_outliers` appends them (after Suenderhauf and Protzel's protocol for the Vertigo datasets) and
returns the mask of which edges are wrong. The hard case is the ``"consistent"`` group: a place
recognition that mistook one corridor for another keeps mistaking it as the robot drives on, so its wrong
closures carry **one** wrong relation along both odometry chains,

    z_k = U_k^-1 ∘ z_0 ∘ V_k,

with ``U_k`` the odometry composed from pose ``i`` to ``i + k`` and ``V_k`` from ``j`` to ``j ± k``: every
member agrees with every other one and with the odometry between them, to the noise of the closure. A test
that looks at one closure, or at a pair of closures, cannot tell such a group from a true one.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import se2
from .graph import PoseGraph

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
RngLike = np.random.Generator | int | None

#: The kinds of wrong loop closures :func:`add_outliers` makes.
OUTLIER_KINDS = ("random", "local", "repeated", "consistent")
_GROUPED = ("repeated", "consistent")


def _group_sizes(count: int, group_size: int) -> IntArray:
    n_groups = -(-count // group_size)
    sizes = np.full(n_groups, group_size, dtype=np.int64)
    sizes[-1] = count - group_size * (n_groups - 1)
    return sizes


def _group_pairs(n: int, count: int, group_size: int, rng: np.random.Generator,
                 backwards: bool) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """Edge ends (count,), group label (count,) and the j-chain direction of each group (+1 or -1).

    Group g joins ``i0 + k`` to ``j0 + d k`` (k = 0 .. size-1). The two runs of poses are disjoint and at
    least two poses apart, so no member is an odometry edge; draws that break this are drawn again.
    """
    sizes = _group_sizes(count, group_size)
    i0, j0, dirs = (np.zeros(sizes.size, np.int64) for _ in range(3))
    for g, s in enumerate(sizes):
        for _ in range(200):
            a, d = int(rng.integers(0, n - s + 1)), int(rng.choice([-1, 1])) if backwards else 1
            b = int(rng.integers(0, n - s + 1)) if d > 0 else int(rng.integers(s - 1, n))
            lo, hi = min(b, b + d * (s - 1)), max(b, b + d * (s - 1))
            if lo > a + s or hi < a - 1:
                i0[g], j0[g], dirs[g] = a, b, d
                break
        else:
            raise ValueError(f"could not draw {sizes.size} groups of {group_size} outliers among {n} poses")
    off = np.concatenate([np.arange(s) for s in sizes])
    label = np.repeat(np.arange(sizes.size), sizes)
    return i0[label] + off, j0[label] + dirs[label] * off, label, dirs


def _single_pairs(n: int, count: int, kind: str, rng: np.random.Generator,
                  window: int) -> tuple[IntArray, IntArray]:
    """Edge ends (count,) of distinct wrong closures, ``|i - j| > 1``."""
    i = rng.integers(0, n, size=4 * count + 16)
    if kind == "random":
        j = rng.integers(0, n, size=i.size)
    else:  # "local": the second pose a few steps away along the trajectory
        j = i + rng.choice([-1, 1], size=i.size) * rng.integers(2, window + 1, size=i.size)
    keep = (j >= 0) & (j < n) & (np.abs(i - j) > 1)
    i, j = i[keep], j[keep]
    _, first = np.unique(np.minimum(i, j) * n + np.maximum(i, j), return_index=True)
    first = np.sort(first)[:count]
    if first.size < count:
        raise ValueError(f"could not draw {count} distinct {kind} outlier pairs among {n} poses")
    return i[first], j[first]


def odometry_steps(graph: PoseGraph) -> Array:
    """The measured relative pose of each step ``k -> k+1`` (N-1, 3), from the edges joining consecutive rows.

    An edge stored ``k+1 -> k`` counts inverted; a missing step is an error (the group needs the chain).
    """
    steps = np.full((graph.n_poses - 1, 3), np.nan)
    fwd = graph.j == graph.i + 1
    bwd = graph.i == graph.j + 1
    steps[graph.j[bwd]] = se2.inverse(graph.z[bwd])
    steps[graph.i[fwd]] = graph.z[fwd]
    return steps


def _chain(steps: Array, start: int, direction: int, length: int) -> Array:
    """Relative poses of ``start + d k`` in the frame of ``start`` (k = 0 .. length-1), shape (length, 3)."""
    out = np.zeros((length, 3))
    for k in range(1, length):
        a = start + direction * (k - 1)
        step = steps[a] if direction > 0 else se2.inverse(steps[a - 1])
        if np.isnan(step).any():
            raise ValueError(f"consistent outliers need the odometry edge between poses {a} and {a + direction}")
        out[k] = se2.compose(out[k - 1], step)
    return out


def _consistent_claims(graph: PoseGraph, oi: IntArray, oj: IntArray, label: IntArray, dirs: IntArray,
                       claims: Array) -> Array:
    """``z_k = U_k^-1 ∘ z_0 ∘ V_k`` for every member (count, 3): the claim carried along both chains."""
    steps = odometry_steps(graph)
    z = np.empty((len(oi), 3))
    for g in range(claims.shape[0]):
        rows = np.flatnonzero(label == g)
        U = _chain(steps, int(oi[rows[0]]), 1, rows.size)
        V = _chain(steps, int(oj[rows[0]]), int(dirs[g]), rows.size)
        z[rows] = se2.compose(se2.compose(se2.inverse(U), np.broadcast_to(claims[g], U.shape)), V)
    return z


def _closure_information(graph: PoseGraph, info: ArrayLike | None) -> Array:
    closure = graph.is_loop_closure
    if info is None:
        pool = graph.info[closure] if closure.any() else graph.info
        return np.median(pool, axis=0)
    om = np.asarray(info, dtype=float)
    if om.shape != (3, 3):
        raise ValueError(f"info must have shape (3, 3), got {om.shape}")
    return om


def _check(graph: PoseGraph, count: int, kind: str, window: int, group_size: int) -> None:
    n = graph.n_poses
    if kind not in OUTLIER_KINDS:
        raise ValueError(f"unknown outlier kind {kind!r}; use one of {', '.join(map(repr, OUTLIER_KINDS))}")
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    if kind == "local" and window < 2:
        raise ValueError(f"window must be >= 2, got {window}")
    if kind in _GROUPED and not 1 <= group_size <= n // 4:
        raise ValueError(f"group_size must be in [1, {n // 4}] for {n} poses, got {group_size}")
    if n < 4:
        raise ValueError(f"add_outliers needs a graph of at least 4 poses, got {n}")


def add_outliers(
    graph: PoseGraph,
    count: int | None = None,
    *,
    fraction: float | None = None,
    kind: str = "random",
    seed: RngLike = None,
    group_size: int = 10,
    window: int = 50,
    info: ArrayLike | None = None,
) -> tuple[PoseGraph, NDArray[np.bool_]]:
    """The graph with wrong loop closures appended, and the mask of which edges are wrong.

    Kinds:

    * ``"random"``: pose pairs drawn uniformly among non-adjacent pairs (``|i - j| > 1``), each a
      false place recognition between two arbitrary places;
    * ``"local"``: the second pose within ``window`` steps of the first along the trajectory;
    * ``"repeated"``: groups of ``group_size`` closures ``(i + k, j + k)`` all claiming the **same**
      relative pose. Shifted along the trajectory, one relative pose contradicts the odometry (on a
      Manhattan map consecutive members disagree by about a step length), so the members do *not*
      agree with each other: a cluster of wrong closures, not a consistent group;
    * ``"consistent"``: groups of ``group_size`` closures ``(i + k, j ± k)`` (the second run driven
      either way, drawn at random) carrying one wrong relation along both odometry chains,
      ``z_k = U_k^-1 ∘ z_0 ∘ V_k`` (the graph's own odometry measurements composed from ``i`` and from
      ``j``), plus Gaussian noise of the closure's own covariance ``info^-1``: the members agree with
      each other and with the odometry to the noise level (perceptual aliasing, the hard case).

    The claimed relative pose of a wrong closure (of ``z_0`` for a group) is drawn as a nearby place:
    translation uniform in ``[-r, r]^2`` with ``r`` the median odometry step length (1 if none), heading
    uniform in ``[-pi, pi)``. Its information is ``info`` (default: the median, entry by entry, of the
    graph's loop closures' information, or of all edges when there are none), so wrong closures look as
    certain as the right ones. The poses (the graph's initial guess) are unchanged.

    Parameters
    ----------
    graph : PoseGraph
    count : int, optional
        Number of wrong closures (exactly one of ``count`` and ``fraction``).
    fraction : float, optional
        Number as a fraction of the graph's edge count (rounded, at least 1 when > 0).
    kind : {"random", "local", "repeated", "consistent"}
    seed : int, numpy Generator or None
    group_size : int
        Closures per group (``"repeated"``, ``"consistent"``); the last group takes the remainder.
    window : int
        Largest index distance of a ``"local"`` closure (>= 2).
    info : array_like, shape (3, 3), optional

    Returns
    -------
    graph : PoseGraph
        The input's edges first (unchanged, in order), then the ``count`` wrong closures.
    outliers : ndarray of bool, shape (M + count,)
        True on the wrong closures.
    """
    if (count is None) == (fraction is None):
        raise ValueError("give exactly one of count and fraction")
    if fraction is not None:
        if not 0.0 <= fraction:
            raise ValueError(f"fraction must be >= 0, got {fraction}")
        count = max(1, int(round(fraction * graph.n_edges))) if fraction > 0 else 0
    count = int(count)
    _check(graph, count, kind, window, group_size)
    rng = np.random.default_rng(seed)
    mask = np.concatenate([np.zeros(graph.n_edges, bool), np.ones(count, bool)])
    if count == 0:
        return graph.copy(), mask
    if kind in _GROUPED:
        oi, oj, label, dirs = _group_pairs(graph.n_poses, count, group_size, rng, kind == "consistent")
    else:
        (oi, oj), label = _single_pairs(graph.n_poses, count, kind, rng, window), np.arange(count)
    steps = np.linalg.norm(graph.z[~graph.is_loop_closure, :2], axis=1)
    r = float(np.median(steps)) if steps.size else 1.0
    n_claims = int(label.max()) + 1
    claims = np.column_stack([rng.uniform(-r, r, (n_claims, 2)), rng.uniform(-np.pi, np.pi, n_claims)])
    om = _closure_information(graph, info)
    if kind == "consistent":
        oz = _consistent_claims(graph, oi, oj, label, dirs, claims)
        oz = oz + rng.normal(size=(count, 3)) @ np.linalg.cholesky(np.linalg.inv(om)).T
        oz[:, 2] = se2.wrap(oz[:, 2])
    else:
        oz = claims[label]
    out = PoseGraph(
        graph.poses.copy(), np.concatenate([graph.i, oi]), np.concatenate([graph.j, oj]),
        np.concatenate([graph.z, oz]), np.concatenate([graph.info, np.broadcast_to(om, (count, 3, 3))]),
        graph.vertex_ids.copy(), graph.fixed.copy(), f"{graph.name} + {count} {kind} outliers",
    )
    return out, mask
