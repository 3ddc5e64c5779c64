"""Sparse linear solvers for the normal equations, behind one small interface.

A solver is made once per optimization (:func:`make_solver`) and then asked, at every iteration,
to ``factor(H)`` and ``solve(b)``. Solvers that can reuse work across iterations (the fill-reducing
ordering, the symbolic factorization) do so: the pattern of H never changes during a run.

``H`` is symmetric positive (semi-)definite, shape (n, n). ``factor(H)`` takes it whole (both
triangles, the default) or, with ``upper=True``, as its upper triangle with the diagonal (what a
Cholesky or LDL^T factorization reads; :meth:`posegraph_lesson.optimize.linearize.NormalEquations.assemble` builds it
directly with ``upper=True``, which is what the solvers pass).

Solvers
-------
``"cholmod"``
    Supernodal sparse Cholesky (SuiteSparse CHOLMOD, from the package ``cvxopt``) with the
    fill-reducing ordering (AMD; METIS's nested dissection on large systems when ``pymetis`` is
    installed) and the symbolic analysis computed once, on the first ``factor``; later calls with
    the same pattern only redo the numeric factorization. The fast path.
``"qdldl"``
    Sparse LDL^T (the QDLDL code of the OSQP project, package ``qdldl``), reusing its AMD ordering
    and elimination tree the same way. Simplicial (column by column): as fast as CHOLMOD on small
    maps, slower once the factor is large (``benchmarks/RESULTS.md``). The fallback where cvxopt has
    no wheel.
``"splu"``
    SciPy's SuperLU with the COLAMD ordering, refactored from scratch each time: the teaching
    baseline that needs nothing beyond SciPy.
``"spsolve"``
    ``scipy.sparse.linalg.spsolve``, exactly what the lesson's listing calls.
``"dense"``
    Dense Cholesky, for small graphs and the dense-vs-sparse comparison.
``"auto"``
    The fastest installed: ``"cholmod"``, else ``"qdldl"``, else ``"splu"``.
"""

from __future__ import annotations

import warnings
from typing import Protocol

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from .nested_dissection import block_nested_dissection, import_metis

Array = NDArray[np.float64]


class SingularSystemError(ValueError):
    """H (or H + lambda I) could not be factored: the system has no unique solution."""


class LinearSolver(Protocol):
    name: str

    def factor(self, H: sp.spmatrix, upper: bool = False) -> None: ...

    def solve(self, b: Array) -> Array:
        """``H^-1 b`` for b of shape (n,) or (n, k) (several right-hand sides, one factorization)."""
        ...


def symmetric_from_upper(U: sp.spmatrix) -> sp.csc_matrix:
    """The full symmetric matrix ``U + U^T - diag(U)`` from its upper triangle ``U`` (n, n)."""
    U = sp.csc_matrix(U)
    return (U + U.T - sp.diags(U.diagonal())).tocsc()


def _full(H: sp.spmatrix | Array, upper: bool) -> sp.csc_matrix | Array:
    if not upper:
        return H
    if sp.issparse(H):
        return symmetric_from_upper(H)
    U = np.triu(np.asarray(H, dtype=float))
    return U + U.T - np.diag(np.diag(U))


def _check_square(H: sp.spmatrix | Array) -> None:
    shape = H.shape
    if len(shape) != 2 or shape[0] != shape[1]:
        raise ValueError(f"H must be a square matrix, got shape {shape}")


class SuperLUSolver:
    """SciPy's SuperLU (``splu``) with the COLAMD ordering, refactored from scratch each call: the baseline.

    COLAMD, not SuperLU's default MMD_AT_PLUS_A, whose ordering alone is slow on large maps.
    """

    name = "splu"

    def factor(self, H: sp.spmatrix, upper: bool = False) -> None:
        _check_square(H)
        try:
            self._lu = spla.splu(sp.csc_matrix(_full(H, upper)), permc_spec="COLAMD")
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise SingularSystemError(f"sparse LU failed: {exc}") from None

    def solve(self, b: Array) -> Array:
        return self._lu.solve(np.asarray(b, dtype=float))

    def factor_nnz(self) -> int:
        """Nonzeros of the factors L and U (the fill)."""
        return int(self._lu.L.nnz + self._lu.U.nnz)


class SpsolveSolver:
    """``scipy.sparse.linalg.spsolve``, exactly what the lesson's listing calls."""

    name = "spsolve"

    def factor(self, H: sp.spmatrix, upper: bool = False) -> None:
        _check_square(H)
        self._H = sp.csc_matrix(_full(H, upper))

    def solve(self, b: Array) -> Array:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", spla.MatrixRankWarning)  # reported below instead
            x = spla.spsolve(self._H, np.asarray(b, dtype=float))
        if not np.all(np.isfinite(x)):
            raise SingularSystemError("spsolve: H is singular")
        return x


class DenseCholeskySolver:
    """Dense Cholesky (``scipy.linalg.cho_factor``): for small graphs and for the dense-vs-sparse plot."""

    name = "dense"

    def factor(self, H: sp.spmatrix, upper: bool = False) -> None:
        _check_square(H)
        Hd = H.toarray() if sp.issparse(H) else np.asarray(H, dtype=float)
        try:
            # cho_factor reads one triangle only: the upper one (lower=False).
            self._c = sla.cho_factor(Hd, lower=False)
        except np.linalg.LinAlgError as exc:
            raise SingularSystemError(f"dense Cholesky failed: {exc}") from None

    def solve(self, b: Array) -> Array:
        return sla.cho_solve(self._c, np.asarray(b, dtype=float))


def _import_qdldl():
    try:
        import qdldl
    except ImportError:
        return None
    return qdldl


def _import_cholmod():
    try:
        import cvxopt
        import cvxopt.cholmod
    except ImportError:
        return None
    return cvxopt


def metis_available() -> bool:
    """True when the package ``pymetis`` imports (the METIS ordering of :class:`CholmodSolver`)."""
    return import_metis() is not None


#: Below this many unknowns CHOLMOD's own AMD ordering is used even when METIS is installed: there the
#: factorization is cheap and AMD's fill is as good (M3500, city10000), and METIS would only add its time.
METIS_MIN_UNKNOWNS = 50_000


def _upper_csc(H: sp.spmatrix, upper: bool) -> sp.csc_matrix:
    """The upper triangle of H (with the diagonal) as CSC with sorted indices."""
    if upper:
        U = H if sp.isspmatrix_csc(H) and H.has_sorted_indices else sp.csc_matrix(H)
        if not U.has_sorted_indices:
            U = U.sorted_indices()
    else:
        U = sp.triu(sp.csc_matrix(H), format="csc")
        U.sort_indices()
    if U.shape[0] == 0:
        raise SingularSystemError("H is empty (no free poses)")
    return U


class _ReusedAnalysisSolver:
    """A factorization whose ordering and symbolic analysis are computed once per sparsity pattern.

    The first :meth:`factor` computes the fill-reducing ordering, the symbolic analysis and the
    numeric factorization; each later call whose H has the same pattern (same ``indptr`` and
    ``indices`` of the upper triangle) only refactors the numbers, which is what Gauss-Newton and
    Levenberg-Marquardt need: H and ``H + lambda D`` keep one pattern for a whole run. A new
    pattern starts over. Every :meth:`solve` checks the residual ``||H x - b||`` and raises
    :class:`SingularSystemError` when the factorization was bad (a zero pivot that a refactorization
    did not report, or a singular H that rounding made look definite).

    Subclasses implement ``_analyse_and_factor(U)``, ``_refactor(U)`` and ``_solve(b)``, with ``U``
    the upper triangle as CSC.
    """

    #: Residual check: ``||H x - b||_inf <= tol * (max|H| ||x||_inf + ||b||_inf)``; loose, it only catches garbage.
    residual_tol = 1e-6

    def __init__(self) -> None:
        self._indptr: NDArray[np.int32] | None = None
        self._indices: NDArray[np.int32] | None = None
        self.symbolic_analyses = 0  # how many times the ordering and symbolic analysis were computed
        self.numeric_factorizations = 0

    def _same_pattern(self, U: sp.csc_matrix) -> bool:
        if self._indptr is None:
            return False
        if U.indptr is self._indptr and U.indices is self._indices:
            return True
        return (
            U.indptr.shape == self._indptr.shape
            and U.indices.shape == self._indices.shape
            and np.array_equal(U.indptr, self._indptr)
            and np.array_equal(U.indices, self._indices)
        )

    def factor(self, H: sp.spmatrix, upper: bool = False) -> None:
        _check_square(H)
        U = _upper_csc(H, upper)
        self._U = U
        if self._same_pattern(U):
            self._refactor(U)
        else:
            self._new_factorization(U)
        self.numeric_factorizations += 1

    def _new_factorization(self, U: sp.csc_matrix) -> None:
        self._indptr, self._indices = None, None
        self._analyse_and_factor(U)  # raises SingularSystemError on a zero pivot
        self._indptr, self._indices = U.indptr, U.indices
        last = U.indptr[1:] - 1  # the diagonal is the last entry of a column of a sorted upper triangle
        self._diagonal_at = last if np.array_equal(U.indices[np.maximum(last, 0)], np.arange(U.shape[0])) else None
        self.symbolic_analyses += 1

    def _residual_ok(self, x: Array, b: Array) -> bool:
        """``||H x - b||_inf <= tol (max|H| ||x||_inf + ||b||_inf)``; ``max|H| = max H_kk`` once H is factored (SPD)."""
        U = self._U
        d = U.data[self._diagonal_at] if self._diagonal_at is not None else U.diagonal()
        Hx = U @ x + U.T @ x - (d * x.T).T  # x: (n,) or (n, k)
        scale = float(np.abs(d).max(initial=0.0))
        bound = self.residual_tol * (scale * np.abs(x).max(initial=0.0) + np.abs(b).max(initial=0.0))
        return bool(np.all(np.isfinite(x)) and np.abs(Hx - b).max(initial=0.0) <= bound)

    def solve(self, b: Array) -> Array:
        b = np.ascontiguousarray(b, dtype=float)
        x = self._solve(b)
        if not self._residual_ok(x, b):
            # A fresh factorization reports a zero pivot that a refactorization passed over (or fixes a bad one).
            self._new_factorization(self._U)
            x = self._solve(b)
            if not self._residual_ok(x, b):
                raise SingularSystemError(f"{self.name}: the solution has a large residual (H singular?)")
        return x


class CholmodSolver(_ReusedAnalysisSolver):
    """Supernodal sparse Cholesky ``H = L L^T`` (SuiteSparse CHOLMOD, through the package ``cvxopt``).

    The fill-reducing ordering and the supernodal symbolic analysis are computed once per pattern;
    each iteration copies the new values into the same matrix and refactors. Dense BLAS kernels on
    the supernodes make it faster than ``"qdldl"`` once the factor is large, the more so the larger
    (``benchmarks/RESULTS.md``). The ordering is CHOLMOD's AMD, or, from
    :data:`METIS_MIN_UNKNOWNS` unknowns on and when the package ``pymetis`` is installed, METIS's
    nested dissection of the pose graph
    (:func:`~posegraph_lesson.optimize.nested_dissection.block_nested_dissection`), whose factor on large 2D
    maps takes less work; :attr:`ordering` says which. Needs H positive definite (gauge
    fixed, or damped): a zero or negative pivot raises :class:`SingularSystemError`.
    """

    name = "cholmod"
    ordering = "amd"  #: the ordering of the current factorization: "amd" or "metis"

    def __init__(self, ordering: str = "auto") -> None:
        """``ordering``: "auto" (METIS from :data:`METIS_MIN_UNKNOWNS` unknowns on, if installed), "amd", "metis"."""
        if ordering not in ("auto", "amd", "metis"):
            raise ValueError(f"unknown ordering {ordering!r}; use 'auto', 'amd' or 'metis'")
        self._cvxopt = _import_cholmod()
        if self._cvxopt is None:
            raise ImportError(
                "linear solver 'cholmod' needs the cvxopt package (pip install cvxopt); "
                "linear_solver='qdldl' or 'splu' work without it"
            )
        self._ordering_choice = ordering
        super().__init__()

    def _metis_order(self, U: sp.csc_matrix) -> NDArray[np.int64] | None:
        if self._ordering_choice == "amd" or (self._ordering_choice == "auto" and U.shape[0] < METIS_MIN_UNKNOWNS):
            return None
        perm = block_nested_dissection(U)
        if perm is None and self._ordering_choice == "metis":
            raise ImportError("ordering='metis' needs the pymetis package (pip install pymetis) and H of 3x3 blocks")
        return perm

    def _numeric(self) -> None:
        cholmod = self._cvxopt.cholmod
        try:
            cholmod.numeric(self._A, self._F)
        except ArithmeticError as exc:  # CHOLMOD reports the column of the failed pivot
            raise SingularSystemError(f"sparse Cholesky failed: H is not positive definite (pivot {exc})") from None

    def _ints(self, a: NDArray[np.integer]):
        """A cvxopt integer matrix of ``a``, through the exact C type cvxopt's buffers use.

        cvxopt reads only the buffer format it writes itself (``"l"`` on Linux): an int64 NumPy array
        whose format is ``"q"`` (``long long``, e.g. one derived from METIS's output) is refused.
        """
        cvxopt = self._cvxopt
        dtype = np.asarray(cvxopt.matrix(0, (1, 1), "i")).dtype
        return cvxopt.matrix(np.ascontiguousarray(a, dtype=dtype))

    def _cholmod_matrix(self, U: sp.csc_matrix) -> None:
        """cvxopt's copy of U (its pattern, once per pattern), and the values matrix later iterations overwrite."""
        cvxopt = self._cvxopt
        n = U.shape[0]
        rows = self._ints(U.indices)
        cols = self._ints(np.repeat(np.arange(n), np.diff(U.indptr)))
        self._values = cvxopt.matrix(U.data)
        self._values_view = np.asarray(self._values).reshape(-1)
        self._A = cvxopt.spmatrix(self._values, rows, cols, (n, n))
        # cvxopt keeps explicit zeros and sorts by (column, row): its storage is U's CSC order, so
        # later iterations can copy U.data straight in.
        if len(self._A) != U.nnz:
            raise RuntimeError(f"cvxopt stored {len(self._A)} of the {U.nnz} entries of H")

    def _analyse_and_factor(self, U: sp.csc_matrix) -> None:
        cvxopt = self._cvxopt
        self._cholmod_matrix(U)
        perm = self._metis_order(U)
        self.ordering = "amd" if perm is None else "metis"
        saved = dict(cvxopt.cholmod.options)
        cvxopt.cholmod.options.clear()
        cvxopt.cholmod.options["supernodal"] = 2  # CHOLMOD_SUPERNODAL
        try:
            if perm is None:
                self._F = cvxopt.cholmod.symbolic(self._A, uplo="U")
            else:
                cvxopt.cholmod.options["nmethods"] = 1  # use the given ordering, do not try AMD as well
                self._F = cvxopt.cholmod.symbolic(self._A, p=self._ints(perm), uplo="U")
        finally:
            cvxopt.cholmod.options.clear()
            cvxopt.cholmod.options.update(saved)
        self._numeric()

    def _refactor(self, U: sp.csc_matrix) -> None:
        np.copyto(self._values_view, U.data)  # into the cvxopt matrix that then becomes A's values
        self._A.V = self._values
        self._numeric()

    def _solve(self, b: Array) -> Array:
        B = self._cvxopt.matrix(b)  # (n,) -> an n x 1 matrix; (n, k) -> n x k
        self._cvxopt.cholmod.solve(self._F, B)
        return np.array(B, dtype=float).reshape(b.shape)

    def factor_nnz(self) -> int:
        """Nonzeros of the strictly lower part of the factor L (the fill)."""
        L = self._cvxopt.cholmod.getfactor(self._F)
        return int(len(L) - L.size[0])


class QDLDLSolver(_ReusedAnalysisSolver):
    """Sparse LDL^T with an AMD ordering and symbolic analysis computed once (package ``qdldl``).

    See :class:`_ReusedAnalysisSolver` for the reuse. ``qdldl`` does not report a zero pivot on
    ``update``; the residual check of :meth:`solve` catches it.
    """

    name = "qdldl"

    def __init__(self) -> None:
        self._qdldl = _import_qdldl()
        if self._qdldl is None:
            raise ImportError(
                "linear solver 'qdldl' needs the qdldl package (pip install qdldl); "
                "linear_solver='splu' works with SciPy alone"
            )
        super().__init__()
        self._solver = None

    def _analyse_and_factor(self, U: sp.csc_matrix) -> None:
        try:
            self._solver = self._qdldl.Solver(U, upper=True)
        except (RuntimeError, ValueError) as exc:  # zero pivot: "not quasi-definite"
            self._solver = None
            raise SingularSystemError(f"sparse LDL^T failed: {exc}") from None

    def _refactor(self, U: sp.csc_matrix) -> None:
        self._solver.update(U, upper=True)

    def _solve(self, b: Array) -> Array:
        if b.ndim == 1:
            return self._solver.solve(b)
        return np.column_stack([self._solver.solve(np.ascontiguousarray(c)) for c in b.T]).reshape(b.shape)

    def factors(self) -> tuple[sp.csc_matrix, Array, NDArray[np.int64]]:
        """The current factorization ``H[p][:, p] = (I + L) D (I + L)^T``.

        Returns
        -------
        L : csc_matrix, shape (n, n)
            Strictly lower triangular.
        d : ndarray, shape (n,)
            The diagonal of D.
        p : ndarray of int, shape (n,)
            The AMD order: row k of the factor is unknown ``p[k]`` of H.
        """
        if self._solver is None:
            raise RuntimeError("nothing has been factored yet: call factor(H) first")
        L, d, p = self._solver.factors()
        return sp.csc_matrix(L), np.asarray(d, dtype=float).reshape(-1), np.asarray(p, dtype=np.int64)

    def factor_nnz(self) -> int:
        """Nonzeros of the strictly lower factor L (the fill; D is the diagonal)."""
        return int(self.factors()[0].nnz)


SOLVERS: dict[str, type] = {
    "cholmod": CholmodSolver,
    "qdldl": QDLDLSolver,
    "splu": SuperLUSolver,
    "spsolve": SpsolveSolver,
    "dense": DenseCholeskySolver,
}


#: The solvers that need a package besides SciPy, with the function that imports it (None when missing).
_OPTIONAL = {"cholmod": _import_cholmod, "qdldl": _import_qdldl}


def available_solvers() -> list[str]:
    """Names of the solvers that work here, fastest first ("cholmod", "qdldl" only when their packages import)."""
    return [name for name in SOLVERS if name not in _OPTIONAL or _OPTIONAL[name]() is not None]


def resolve_name(name: str = "auto") -> str:
    """The solver ``name`` stands for: ``"auto"`` is the first of ``"cholmod"``, ``"qdldl"``, ``"splu"`` installed."""
    if name == "auto":
        return available_solvers()[0]  # SOLVERS lists cholmod, qdldl, splu first; splu always works
    if name not in SOLVERS:
        raise ValueError(f"unknown linear solver {name!r}; choose from {sorted(SOLVERS)} or 'auto'")
    return name


def make_solver(name: str = "auto") -> LinearSolver:
    """A fresh linear solver by name: ``"auto"`` (the fastest installed) or one of :data:`SOLVERS`."""
    return SOLVERS[resolve_name(name)]()
