"""What the exercises' cases are built from: random poses and matrices, reweighted graphs, reference H and g."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..core.graph import PoseGraph
from ..optimize import linearize
from .judging import Array

__all__ = ["dense_normal_equations", "random_pose", "random_spd", "random_system", "scaled"]


def random_pose(rng: np.random.Generator, n: int | None = None, spread: float = 3.0) -> Array:
    """A pose (3,) or ``n`` poses (n, 3): positions U(-spread, spread), headings U(-pi, pi)."""
    shape = (3,) if n is None else (n, 3)
    p = rng.uniform(-spread, spread, size=shape)
    p[..., 2] = rng.uniform(-np.pi, np.pi, size=shape[:-1])
    return p


def random_spd(rng: np.random.Generator, n: int) -> Array:
    """A well-conditioned random symmetric positive definite (n, n) matrix."""
    M = rng.normal(size=(n, n))
    return M @ M.T + n * np.eye(n)


def random_system(rng: np.random.Generator, max_size: int = 9) -> tuple[Array, Array]:
    """A random ``(H, g)``: H from :func:`random_spd` of a size drawn in ``3 .. max_size - 1``, g standard normal."""
    n = int(rng.integers(3, max_size))
    return random_spd(rng, n), rng.normal(size=n)


def dense_normal_equations(graph: PoseGraph, poses: Array, fixed: Sequence[int]) -> tuple[Array, Array]:
    """The reference ``(H, g)`` of the package, H dense, the poses in ``fixed`` left out."""
    H, g, _ = linearize.normal_equations(graph, poses, fixed=sorted(set(int(f) for f in fixed)))
    return H.toarray(), g


def scaled(graph: PoseGraph, factor: float | Array) -> PoseGraph:
    """A copy of ``graph`` with every information matrix (or edge k's, for an array) multiplied by ``factor``."""
    g = graph.copy()
    g.info = g.info * np.asarray(factor, float).reshape(-1, 1, 1)
    return g
