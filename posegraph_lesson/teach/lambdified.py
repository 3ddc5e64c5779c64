"""SymPy matrices of an edge's poses turned into vectorized NumPy functions of stacks of edges.

The derivations in :mod:`posegraph_lesson.teach.symbolic` are matrices in the nine symbols
``(*x_i, *x_j, *z)``; :func:`edge_jacobians` makes the pair ``(A, B)`` a function ``f(xi, xj, z)`` on arrays
of shape ``(3,)`` or ``(M, 3)``, with every entry (constants too) broadcast to full arrays.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import sympy as sp
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
JacobianFn = Callable[[ArrayLike, ArrayLike, ArrayLike], tuple[Array, Array]]

__all__ = ["edge_arrays", "edge_columns", "edge_jacobians", "lambdify_matrices"]


def edge_arrays(xi: ArrayLike, xj: ArrayLike, z: ArrayLike) -> tuple[Array, Array, Array, tuple[int, ...]]:
    """The three edge arrays as floats, checked, and the broadcast stack shape (``()`` for one edge)."""
    a, b, c = (np.asarray(v, dtype=float) for v in (xi, xj, z))
    for name, v in (("xi", a), ("xj", b), ("z", c)):
        if v.shape[-1:] != (3,):
            raise ValueError(f"{name} must have shape (3,) or (M, 3); got {v.shape}")
    shape = np.broadcast_shapes(a.shape, b.shape, c.shape)[:-1]
    return a, b, c, shape


def lambdify_matrices(
    args: Sequence[sp.Symbol],
    matrices: Sequence[sp.MatrixBase],
    modules: list | None = None,
) -> Callable[..., list[Array]]:
    """Lambdify several matrices into one numpy function with full broadcasting.

    The returned ``f(*arrays)`` gives a list of arrays of shape ``broadcast(arrays) + matrix.shape``:
    constant entries (the 0 and +-1 of the Jacobians) are broadcast too, so every output is a full
    array, never a ragged list of scalars and vectors.
    """
    shapes = [m.shape for m in matrices]
    entries = [entry for m in matrices for entry in m]
    fn = sp.lambdify(args, entries, modules=(modules or []) + ["numpy"], cse=True)

    def evaluate(*values: Array) -> list[Array]:
        lead = np.broadcast_shapes(*(np.shape(v) for v in values))
        flat = np.empty(lead + (len(entries),))
        for k, val in enumerate(fn(*values)):
            flat[..., k] = val
        out, start = [], 0
        for shp in shapes:
            size = shp[0] * shp[1]
            out.append(flat[..., start : start + size].reshape(lead + shp))
            start += size
        return out

    return evaluate


def edge_columns(xi: Array, xj: Array, z: Array) -> list[Array]:
    """The nine scalar columns in the order of ``EDGE_ARGS``: ``(*x_i, *x_j, *z)``."""
    return [v[..., k] for v in (xi, xj, z) for k in range(3)]


def edge_jacobians(args: Sequence[sp.Symbol], A: sp.MatrixBase, B: sp.MatrixBase) -> JacobianFn:
    """``jacobians(xi, xj, z) -> (A, B)`` evaluating two 3x3 SymPy matrices in ``args = (*x_i, *x_j, *z)``."""
    evaluate = lambdify_matrices(args, [A, B])

    def jacobians(xi: ArrayLike, xj: ArrayLike, z: ArrayLike) -> tuple[Array, Array]:
        a, b, c, _ = edge_arrays(xi, xj, z)
        JA, JB = evaluate(*edge_columns(a, b, c))
        return JA, JB

    return jacobians
