"""Sparse linear solvers for the normal equations, behind one small interface.

A solver is made once per optimization (:func:`make_solver`) and then asked, at every iteration,
to ``factor(H)`` and ``solve(b)``. Solvers that can reuse work across iterations (the fill-reducing
ordering, the symbolic factorization) do so: the pattern of H never changes during a run.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

Array = NDArray[np.float64]


class SingularSystemError(ValueError):
    """H (or H + lambda I) could not be factored: the system has no unique solution."""


class LinearSolver(Protocol):
    name: str

    def factor(self, H: sp.spmatrix) -> None: ...

    def solve(self, b: Array) -> Array: ...


class SuperLUSolver:
    """SciPy's SuperLU (``splu``) with the COLAMD ordering: the teaching baseline (MMD_AT_PLUS_A takes minutes on city10000)."""

    name = "splu"

    def factor(self, H: sp.spmatrix) -> None:
        try:
            self._lu = spla.splu(sp.csc_matrix(H), permc_spec="COLAMD")
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise SingularSystemError(f"sparse LU failed: {exc}") from None

    def solve(self, b: Array) -> Array:
        return self._lu.solve(np.asarray(b, dtype=float))


class SpsolveSolver:
    """``scipy.sparse.linalg.spsolve``, exactly what the lesson's listing calls."""

    name = "spsolve"

    def factor(self, H: sp.spmatrix) -> None:
        self._H = sp.csc_matrix(H)

    def solve(self, b: Array) -> Array:
        return spla.spsolve(self._H, np.asarray(b, dtype=float))


class DenseCholeskySolver:
    """Dense Cholesky (``scipy.linalg.cho_factor``): for small graphs and for the dense-vs-sparse plot."""

    name = "dense"

    def factor(self, H: sp.spmatrix) -> None:
        import scipy.linalg as sla

        Hd = H.toarray() if sp.issparse(H) else np.asarray(H)
        try:
            self._c = sla.cho_factor(Hd)
        except np.linalg.LinAlgError as exc:
            raise SingularSystemError(f"dense Cholesky failed: {exc}") from None

    def solve(self, b: Array) -> Array:
        import scipy.linalg as sla

        return sla.cho_solve(self._c, np.asarray(b, dtype=float))


SOLVERS: dict[str, type] = {
    "splu": SuperLUSolver,
    "spsolve": SpsolveSolver,
    "dense": DenseCholeskySolver,
}


def make_solver(name: str = "auto") -> LinearSolver:
    """A fresh linear solver by name: ``"auto"`` (the fastest installed) or one of :data:`SOLVERS`."""
    if name == "auto":
        name = "splu"
    try:
        return SOLVERS[name]()
    except KeyError:
        raise ValueError(f"unknown linear solver {name!r}; choose from {sorted(SOLVERS)} or 'auto'") from None
