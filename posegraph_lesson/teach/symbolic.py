r"""The lesson's Mathematica section (section 9) done in SymPy, plus the SE(2) log-map error.

Two error definitions for an edge ``i -> j`` with measurement ``z = [dx, dy, dtheta]``, both functions
of the relative error pose ``E = z^{-1} (x_i^{-1} x_j)``:

* the **lesson's between-error** (:func:`posegraph_lesson.core.se2.between_error`, g2o's ``EDGE_SE2``): the
  ``(x, y, theta)`` coordinates of ``E``;
* the **log-map error** ``Log(E) = (V(phi)^{-1} t, phi)`` with
  ``V(phi)^{-1} = alpha(phi) I - (phi/2) S``, ``alpha(phi) = (phi/2) cot(phi/2)``, ``S = R(pi/2)``
  (GTSAM's ``BetweenFactor<Pose2>`` as built on PyPI, whose local coordinates are ``Log``).

The two agree to first order. SymPy derives every Jacobian, with respect to the lesson's additive,
global parameterization ``x = [x, y, theta]``; the lambdified functions (:func:`lambdify_jacobians`,
:func:`lambdify_logmap_jacobians`) are vectorized over stacks of ``M`` edges, shape ``(M, 3)``, built once
and cached: they are the oracles of the hand-written NumPy functions in :mod:`posegraph_lesson.core.se2`
(``between_jacobians``, ``log``, ``logmap_error``, ``logmap_jacobians``), which the solvers use without
SymPy. ``alpha`` and its derivative are ``0/0`` at ``phi = 0`` in closed form: SymPy treats ``alpha`` as an
opaque function (:class:`alpha`, :class:`alpha_prime`), evaluated numerically by :func:`se2.log_alpha`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
import sympy as sp
from numpy.typing import ArrayLike, NDArray

from ..core import se2
from .lambdified import JacobianFn, edge_arrays, edge_columns, edge_jacobians, lambdify_matrices

Array = NDArray[np.float64]
ErrorFn = Callable[[ArrayLike, ArrayLike, ArrayLike], Array]

# --------------------------------------------------------------------------------------------------
# Symbols
# --------------------------------------------------------------------------------------------------

#: Pose i, pose j and the measurement z = (dx, dy, dtheta) as SymPy symbols.
x_i, y_i, theta_i = sp.symbols("x_i y_i theta_i", real=True)
x_j, y_j, theta_j = sp.symbols("x_j y_j theta_j", real=True)
dx, dy, dtheta = sp.symbols("Delta_x Delta_y Delta_theta", real=True)
#: Coordinates of a relative pose ``E = (p_x, p_y, phi)`` (the argument of the log-map).
p_x, p_y, phi = sp.symbols("p_x p_y phi", real=True)

XI = sp.ImmutableMatrix([x_i, y_i, theta_i])
XJ = sp.ImmutableMatrix([x_j, y_j, theta_j])
Z = sp.ImmutableMatrix([dx, dy, dtheta])
#: The argument order of every lambdified edge function: ``(*x_i, *x_j, *z)``.
EDGE_ARGS: tuple[sp.Symbol, ...] = (x_i, y_i, theta_i, x_j, y_j, theta_j, dx, dy, dtheta)



def rot_expr(theta: sp.Expr) -> sp.ImmutableMatrix:
    """The rotation matrix ``R(theta)`` as a 2x2 SymPy matrix."""
    c, s = sp.cos(theta), sp.sin(theta)
    return sp.ImmutableMatrix([[c, -s], [s, c]])


# --------------------------------------------------------------------------------------------------
# The lesson's between-error (Mathematica section 9)
# --------------------------------------------------------------------------------------------------


@functools.cache
def lesson_error_expr() -> sp.ImmutableMatrix:
    r"""The lesson's between-error ``e_ij`` as a 3x1 SymPy matrix, **without** ``wrap``.

    ``e = [R(dtheta)^T (R(theta_i)^T (t_j - t_i) - [dx, dy]) ; theta_j - theta_i - dtheta]``
    in the symbols :data:`x_i`, ..., :data:`dtheta`.

    ``wrap`` is piecewise (a sawtooth), so it is left out: its derivative is 1 everywhere except
    on the seam ``theta_j - theta_i - dtheta = pi (mod 2 pi)``, where it is undefined. The
    Jacobians of the wrapped and the unwrapped error are therefore the same wherever they exist.

    Returns
    -------
    sympy.ImmutableMatrix, shape (3, 1)
    """
    ti = sp.Matrix([x_i, y_i])
    tj = sp.Matrix([x_j, y_j])
    tz = sp.Matrix([dx, dy])
    et = rot_expr(dtheta).T * (rot_expr(theta_i).T * (tj - ti) - tz)
    return sp.ImmutableMatrix([et[0], et[1], theta_j - theta_i - dtheta])


def _simplify_entry(expr: sp.Expr) -> sp.Expr:
    """``trigsimp`` (folds ``cos a cos b - sin a sin b`` into ``cos(a + b)``), then group by sin/cos."""
    expr = sp.trigsimp(expr)
    trig = sorted(expr.atoms(sp.sin, sp.cos), key=sp.default_sort_key)
    if not trig:
        return expr
    return sp.collect(sp.expand(expr), trig, sp.factor)


@functools.cache
def lesson_jacobians_expr() -> tuple[sp.ImmutableMatrix, sp.ImmutableMatrix]:
    """Symbolic Jacobians ``A = de/dx_i`` and ``B = de/dx_j`` of :func:`lesson_error_expr`.

    The SymPy counterpart of the lesson's Mathematica ``D[e, {{xi1, xi2, xi3}}] // Simplify``.
    With ``c = cos(theta_i + dtheta)``, ``s = sin(theta_i + dtheta)`` they simplify to::

        A = [[-c, -s, (x_i - x_j) s + (y_j - y_i) c],      B = [[ c, s, 0],
             [ s, -c, (x_i - x_j) c + (y_i - y_j) s],           [-s, c, 0],
             [ 0,  0, -1]]                                      [ 0, 0, 1]]

    Returns
    -------
    A, B : sympy.ImmutableMatrix, shape (3, 3)
    """
    e = sp.Matrix(lesson_error_expr())
    A = e.jacobian(XI).applyfunc(_simplify_entry)
    B = e.jacobian(XJ).applyfunc(_simplify_entry)
    return sp.ImmutableMatrix(A), sp.ImmutableMatrix(B)


def latex_jacobians() -> tuple[str, str]:
    r"""LaTeX of the lesson's Jacobians ``A`` and ``B`` (:func:`lesson_jacobians_expr`).

    Returns
    -------
    A_tex, B_tex : str
        ``\left[\begin{matrix} ... \end{matrix}\right]`` strings, ready for ``$$ ... $$``.
    """
    A, B = lesson_jacobians_expr()
    return sp.latex(A), sp.latex(B)


@functools.cache
def lambdify_jacobians() -> JacobianFn:
    """A numpy function ``f(xi, xj, z) -> (A, B)`` from the SymPy Jacobians (derived once, cached).

    Returns
    -------
    callable
        ``f(xi, xj, z)`` with ``xi, xj, z`` of shape ``(3,)`` or ``(M, 3)`` (broadcast against each
        other) returning ``A, B`` of shape ``(3, 3)`` or ``(M, 3, 3)``; equal to
        :func:`posegraph_lesson.core.se2.between_jacobians`.
    """
    jacobians = edge_jacobians(EDGE_ARGS, *lesson_jacobians_expr())
    jacobians.__doc__ = "Lesson Jacobians (A, B) = (de/dx_i, de/dx_j), lambdified from SymPy."
    return jacobians


# --------------------------------------------------------------------------------------------------
# The SE(2) log-map: symbolic
# --------------------------------------------------------------------------------------------------


class _KnownAtZero(sp.Function):
    """A one-argument SymPy function whose closed form is ``0/0`` at 0 but whose value there is known."""

    nargs = 1
    at_zero: sp.Expr

    @classmethod
    def eval(cls, arg: sp.Expr) -> sp.Expr | None:
        return cls.at_zero if arg.is_zero else None


class alpha(_KnownAtZero):  # lower case: SymPy prints the class name as \alpha
    r"""``alpha(phi) = (phi/2) cot(phi/2) = phi sin(phi) / (2 (1 - cos(phi)))``, with ``alpha(0) = 1``.

    The diagonal of ``V(phi)^{-1}``. An opaque SymPy function so that differentiation gives
    :class:`alpha_prime` instead of a ``0/0`` expression; :func:`explicit` substitutes the closed form.
    """

    at_zero = sp.S.One

    def fdiff(self, argindex: int = 1) -> sp.Expr:
        return alpha_prime(self.args[0])

    @staticmethod
    def closed_form(arg: sp.Expr) -> sp.Expr:
        return arg * sp.sin(arg) / (2 * (1 - sp.cos(arg)))


class alpha_prime(_KnownAtZero):
    r"""``alpha'(phi) = (sin(phi) - phi) / (2 (1 - cos(phi)))``, with ``alpha'(0) = 0``."""

    at_zero = sp.S.Zero

    def fdiff(self, argindex: int = 1) -> sp.Expr:
        return sp.diff(self.closed_form(self.args[0]), self.args[0])

    @staticmethod
    def closed_form(arg: sp.Expr) -> sp.Expr:
        return (sp.sin(arg) - arg) / (2 * (1 - sp.cos(arg)))

    def _latex(self, printer: sp.printing.latex.LatexPrinter) -> str:
        return r"\alpha'\left(" + printer._print(self.args[0]) + r"\right)"


def explicit(expr: sp.Basic) -> sp.Basic:
    """Replace :class:`alpha` and :class:`alpha_prime` by their closed forms (trig functions only)."""
    return expr.replace(alpha, alpha.closed_form).replace(alpha_prime, alpha_prime.closed_form)


@functools.cache
def se2_v_inverse_expr() -> sp.ImmutableMatrix:
    """``V(phi)^{-1}`` derived by SymPy (``simplify(V.inv())``), 2x2, in the symbol :data:`phi`.

    It equals ``alpha(phi) I - (phi/2) S`` (checked in the tests).
    """
    s, c = sp.sin(phi), sp.cos(phi)
    V = sp.Matrix([[s / phi, -(1 - c) / phi], [(1 - c) / phi, s / phi]])
    return sp.ImmutableMatrix(sp.simplify(V.inv()))


def se2_log_expr(x: sp.Expr, y: sp.Expr, theta: sp.Expr, *, use_alpha: bool = False) -> sp.ImmutableMatrix:
    """The SE(2) logarithm ``Log(x, y, theta) = (V(theta)^{-1} [x, y], theta)`` as a 3x1 matrix.

    Parameters
    ----------
    x, y, theta : sympy expressions
        Coordinates of the pose (``theta`` assumed in ``(-pi, pi]``; no wrap).
    use_alpha : bool
        ``False``: closed form in sin/cos (singular-looking at ``theta = 0``). ``True``: in terms of
        the opaque :class:`alpha`, ``[alpha x + theta/2 y, alpha y - theta/2 x, theta]``, which
        differentiates and lambdifies safely through 0.
    """
    if use_alpha:
        a = alpha(theta)
        return sp.ImmutableMatrix([a * x + theta / 2 * y, a * y - theta / 2 * x, theta])
    Vi = se2_v_inverse_expr().subs(phi, theta)
    u = Vi * sp.Matrix([x, y])
    return sp.ImmutableMatrix([u[0], u[1], theta])


@functools.cache
def logmap_error_expr(*, use_alpha: bool = False) -> sp.ImmutableMatrix:
    """The log-map error ``Log(z^{-1} (x_i^{-1} x_j))`` as a 3x1 SymPy matrix (no wrap).

    ``= Log(e)`` with ``e`` the lesson's error (:func:`lesson_error_expr`), whose entries are the
    coordinates of ``z^{-1} (x_i^{-1} x_j)``. ``use_alpha`` as in :func:`se2_log_expr`.

    Returns
    -------
    sympy.ImmutableMatrix, shape (3, 1)
    """
    e = lesson_error_expr()
    return se2_log_expr(e[0], e[1], e[2], use_alpha=use_alpha)


@functools.cache
def logmap_local_jacobian_expr() -> sp.ImmutableMatrix:
    """``dLog/dE`` at ``E = (p_x, p_y, phi)``, 3x3, in terms of :class:`alpha` and :class:`alpha_prime`::

        [[ alpha,   phi/2, alpha' p_x + p_y/2],
         [-phi/2,   alpha, alpha' p_y - p_x/2],
         [ 0,       0,     1                 ]]

    By the chain rule the log-map Jacobians are this times the lesson's ``A`` and ``B``.
    """
    L = sp.Matrix(se2_log_expr(p_x, p_y, phi, use_alpha=True))
    return sp.ImmutableMatrix(L.jacobian([p_x, p_y, phi]))


@functools.cache
def logmap_jacobians_expr() -> tuple[sp.ImmutableMatrix, sp.ImmutableMatrix]:
    """Symbolic Jacobians of :func:`logmap_error_expr` w.r.t. ``x_i`` and ``x_j`` (in :class:`alpha`).

    Differentiated directly from the full expression (not through the chain rule), so they
    double-check :func:`logmap_jacobians`. Apply :func:`explicit` for sin/cos only.

    Returns
    -------
    A, B : sympy.ImmutableMatrix, shape (3, 3)
    """
    e = sp.Matrix(logmap_error_expr(use_alpha=True))
    return sp.ImmutableMatrix(e.jacobian(XI)), sp.ImmutableMatrix(e.jacobian(XJ))


# --------------------------------------------------------------------------------------------------
# The SE(2) log-map: the SymPy oracle of the numeric functions in se2
# --------------------------------------------------------------------------------------------------

_ALPHA_MODULES = [{"alpha": se2.log_alpha, "alpha_prime": se2.log_alpha_prime}]


@functools.cache
def lambdify_logmap_jacobians() -> JacobianFn:
    """The SymPy derivation of the log-map Jacobians, lambdified: ``jacobians(xi, xj, z) -> (A, B)``.

    ``(dLog/dE)(E) A`` and ``(dLog/dE)(E) B`` from :func:`logmap_local_jacobian_expr` and the raw
    derivatives of :func:`lesson_error_expr`, with ``E`` the wrapped lesson error passed numerically (so the
    non-periodic ``phi`` terms see the wrapped angle) and ``alpha`` evaluated by :func:`se2.log_alpha`. The
    oracle of the hand-written :func:`posegraph_lesson.core.se2.logmap_jacobians` (compared in the tests).
    """
    e = sp.Matrix(lesson_error_expr())
    JL = sp.Matrix(logmap_local_jacobian_expr())
    mats = [JL * e.jacobian(XI), JL * e.jacobian(XJ)]
    evaluate = lambdify_matrices(EDGE_ARGS + (p_x, p_y, phi), mats, modules=_ALPHA_MODULES)

    def jacobians(xi: ArrayLike, xj: ArrayLike, z: ArrayLike) -> tuple[Array, Array]:
        a, b, c, _ = edge_arrays(xi, xj, z)
        E = se2.between_error(a, b, c)
        JA, JB = evaluate(*edge_columns(a, b, c), E[..., 0], E[..., 1], E[..., 2])
        return JA, JB

    return jacobians


# --------------------------------------------------------------------------------------------------
# Finite differences
# --------------------------------------------------------------------------------------------------


def finite_difference_jacobians(
    fun: ErrorFn, xi: ArrayLike, xj: ArrayLike, z: ArrayLike, h: float = 1e-6
) -> tuple[Array, Array]:
    """Central-difference Jacobians of an edge error, vectorized over edges.

    Column ``k`` of ``A`` is ``wrap_row3(fun(xi + h e_k, xj, z) - fun(xi - h e_k, xj, z)) / (2 h)``
    (likewise ``B`` with ``xj``): the angle row of the difference is wrapped so that an error
    angle crossing the seam at ``+-pi`` does not produce a ``2 pi / (2 h)`` spike.

    Parameters
    ----------
    fun : callable
        ``fun(xi, xj, z) -> e`` on stacks of shape ``(M, 3)``, e.g. :func:`se2.between_error`
        or :func:`logmap_error`.
    xi, xj, z : array_like, shape (3,) or (M, 3)
    h : float
        Step.

    Returns
    -------
    A, B : ndarray, shape (3, 3) or (M, 3, 3)
    """
    a, b, c, shape = edge_arrays(xi, xj, z)
    a = np.broadcast_to(a, shape + (3,))
    b = np.broadcast_to(b, shape + (3,))
    c = np.broadcast_to(c, shape + (3,))

    def column(which: int, k: int) -> Array:
        d = np.zeros(shape + (3,))
        d[..., k] = h
        if which == 0:
            diff = np.asarray(fun(a + d, b, c)) - np.asarray(fun(a - d, b, c))
        else:
            diff = np.asarray(fun(a, b + d, c)) - np.asarray(fun(a, b - d, c))
        diff = np.array(diff, dtype=float)
        diff[..., 2] = se2.wrap(diff[..., 2])
        return diff / (2.0 * h)

    A = np.stack([column(0, k) for k in range(3)], axis=-1)
    B = np.stack([column(1, k) for k in range(3)], axis=-1)
    return A, B


# --------------------------------------------------------------------------------------------------
# Jacobians with respect to a right perturbation x ⊞ d = x ∘ Exp(d)
# --------------------------------------------------------------------------------------------------

#: Local perturbations of pose i and pose j (the arguments of ``x ⊞ d``).
d_i = sp.ImmutableMatrix(sp.symbols("delta_x_i delta_y_i delta_theta_i", real=True))
d_j = sp.ImmutableMatrix(sp.symbols("delta_x_j delta_y_j delta_theta_j", real=True))


def se2_exp_expr(v: sp.MatrixBase) -> sp.ImmutableMatrix:
    """The SE(2) exponential ``Exp(v) = (V(w) [v_x, v_y], w)`` of a 3x1 SymPy vector.

    ``V(w) = [[sinc w, -(w/2) sinc^2(w/2)], [(w/2) sinc^2(w/2), sinc w]]`` (``(1 - cos w)/w`` written with
    ``sinc``, so the expression and its derivatives are regular at ``w = 0``).
    """
    w = v[2]
    a, b = sp.sinc(w), w / 2 * sp.sinc(w / 2) ** 2
    return sp.ImmutableMatrix([a * v[0] - b * v[1], b * v[0] + a * v[1], w])


def _boxplus_expr(x: sp.MatrixBase, d: sp.MatrixBase) -> sp.Matrix:
    """``x ∘ Exp(d)`` for a pose ``x = (x, y, theta)`` in SymPy (no wrap)."""
    u = se2_exp_expr(d)
    t = sp.Matrix([x[0], x[1]]) + rot_expr(x[2]) * sp.Matrix([u[0], u[1]])
    return sp.Matrix([t[0], t[1], x[2] + u[2]])


@functools.cache
def local_jacobians_expr() -> tuple[sp.ImmutableMatrix, sp.ImmutableMatrix]:
    """Jacobians of the lesson's error w.r.t. right perturbations, derived from ``e(x_i ⊞ d_i, x_j ⊞ d_j)``.

    The error is evaluated at the perturbed poses, differentiated with respect to ``d_i`` and ``d_j``
    and set to ``d = 0``; the result is simplified. ``sinc`` is replaced by its Taylor polynomial
    (SymPy's ``series``, to third order) before differentiating: the first derivative at 0 is the same,
    and the expression then evaluates at ``d = 0`` without a 0/0. It should equal
    :func:`posegraph_lesson.core.se2.between_jacobians_local` (the global Jacobians times
    ``blockdiag(R(theta), 1)``).

    Returns
    -------
    A, B : sympy.ImmutableMatrix, shape (3, 3)
    """
    e = sp.Matrix(lesson_error_expr())
    at = dict(zip(XI, _boxplus_expr(XI, d_i), strict=True)) | dict(zip(XJ, _boxplus_expr(XJ, d_j), strict=True))
    s = sp.Symbol("s")
    sinc_poly = sp.series(sp.sinc(s), s, 0, 4).removeO()
    e_pert = e.subs(at, simultaneous=True).replace(sp.sinc, lambda a: sinc_poly.subs(s, a))
    zero = {s: 0 for s in (*d_i, *d_j)}
    A = e_pert.jacobian(d_i).subs(zero).applyfunc(_simplify_entry)
    B = e_pert.jacobian(d_j).subs(zero).applyfunc(_simplify_entry)
    return sp.ImmutableMatrix(A), sp.ImmutableMatrix(B)


@functools.cache
def lambdify_local_jacobians() -> JacobianFn:
    """A numpy ``f(xi, xj, z) -> (A, B)`` from :func:`local_jacobians_expr` (derived once, cached)."""
    return edge_jacobians(EDGE_ARGS, *local_jacobians_expr())
