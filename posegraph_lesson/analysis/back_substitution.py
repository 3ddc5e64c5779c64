r"""The back-substitution rows of the factor tree, kept in one pool and solved by compiled loops.

Row v of R gives its pose's step from the steps of its separator A (poses eliminated after it):

    delta_v = -R_vv^-1 R_vA delta_A + R_vv^-1 c_v = K_v @ [delta_A; 1 0 0],

one product of a (3, w) matrix ``K_v`` (the constant's block last) with ``w`` entries of the flat array of all
deltas (followed by the constant ``1 0 0``). An incremental smoother re-eliminates a few rows at each arrival
and solves many rows by few operations each: the products are kept in one pool (:class:`BackRows`) and the
loops over rows run compiled, so that a row costs a few multiplications instead of a few NumPy calls.

Partial ("wildfire") back-substitution, :func:`wildfire`, starts at the given rows and goes down the
elimination tree (given by each row's parent) into the children of every row whose step moved by more than
the threshold.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@numba.njit(cache=True)
def _solve_row(flat: Array, K: Array, at: IntArray, a: int, w: int, v: int) -> float:
    """Overwrite pose v's step in ``flat`` by its row's product; return the largest change (absolute)."""
    n0 = n1 = n2 = 0.0
    for j in range(a, a + w):
        x = flat[at[j]]
        n0 += K[j, 0] * x
        n1 += K[j, 1] * x
        n2 += K[j, 2] * x
    s = 3 * v
    moved = max(abs(n0 - flat[s]), abs(n1 - flat[s + 1]), abs(n2 - flat[s + 2]))
    flat[s], flat[s + 1], flat[s + 2] = n0, n1, n2
    return moved


@numba.njit(cache=True)
def solve_in_order(flat: Array, K: Array, at: IntArray, off: IntArray, width: IntArray, rows: IntArray) -> None:
    """Solve the rows ``rows`` (n,) one after the other (each row's separator solved before it)."""
    for v in rows:
        _solve_row(flat, K, at, off[v], width[v], v)


@numba.njit(cache=True)
def wildfire(flat: Array, K: Array, at: IntArray, off: IntArray, width: IntArray, parent: IntArray,
             starts: IntArray, tol: float) -> int:
    """Solve ``starts`` (k,) and, below every row whose step moved by more than ``tol``, its children.

    ``parent`` (N,) is each pose's parent in the elimination tree (-1: a root or not in the tree); every
    row's separator is solved already or above a row solved here. Returns the number of rows solved.
    """
    n = len(parent)
    first = np.full(n, -1, np.int64)  # each row's children as linked lists, from the parents
    sibling = np.full(n, -1, np.int64)
    for v in range(n - 1, -1, -1):
        p = parent[v]
        if p >= 0:
            sibling[v] = first[p]
            first[p] = v
    stack = np.empty(n + len(starts), np.int64)
    top = 0
    for v in starts:
        stack[top] = v
        top += 1
    solved = 0
    while top > 0:
        top -= 1
        v = stack[top]
        solved += 1
        if _solve_row(flat, K, at, off[v], width[v], v) > tol:
            c = first[v]
            while c >= 0:
                stack[top] = c
                top += 1
                c = sibling[c]
    return solved


@numba.njit(cache=True)
def _compact(K: Array, at: IntArray, off: IntArray, width: IntArray, rows: IntArray, K_new: Array,
             at_new: IntArray) -> int:
    """Copy the entries of ``rows`` into ``K_new``, ``at_new`` one after the other; update ``off``; return the size."""
    used = 0
    for v in rows:
        a = off[v]
        for j in range(width[v]):
            K_new[used + j, 0] = K[a + j, 0]
            K_new[used + j, 1] = K[a + j, 1]
            K_new[used + j, 2] = K[a + j, 2]
            at_new[used + j] = at[a + j]
        off[v] = used
        used += width[v]
    return used


class BackRows:
    """Every row's back-substitution product in one pool: row v's ``K_v`` (3, w) is ``K[off[v] : off[v] + w].T``.

    A row stored again leaves its old entries behind; when the pool fills it is compacted to the rows in the tree
    (``rank >= 0``, the tree's array, read then).

    Attributes
    ----------
    K : ndarray, shape (capacity, 3)
        Column j of each row's ``K_v``, one pool entry per column.
    at : ndarray of int, shape (capacity,)
        The flat position (``3 pose + component``, or the constant's ``3 N ..``) each column multiplies.
    off, width : ndarray of int, shape (N,)
        Each pose's first entry and its number of entries (``3`` (separator poses + 1)).
    """

    initial_capacity = 256

    def __init__(self, rank: IntArray) -> None:
        n_poses = len(rank)
        self._rank = rank  # the tree's ranks (a row is live while >= 0), read when the pool is compacted
        self.K = np.zeros((self.initial_capacity, 3))
        self.at = np.zeros(self.initial_capacity, np.int64)
        self.off = np.zeros(n_poses, np.int64)
        self.width = np.zeros(n_poses, np.int64)
        self.used = 0

    def _room(self, m: int) -> int:
        """Make room for ``m`` more entries (compacting to the live rows, growing if need be); return where they go."""
        if self.used + m > len(self.at):
            live = np.flatnonzero(self._rank >= 0)
            live_size = int(self.width[live].sum())
            size = max(2 * (live_size + m), len(self.at))
            K_new, at_new = np.zeros((size, 3)), np.zeros(size, np.int64)
            self.used = _compact(self.K, self.at, self.off, self.width, live, K_new, at_new)
            self.K, self.at = K_new, at_new
        a = self.used
        self.used += m
        return a

    def set_row(self, v: int, Kk: Array, at: IntArray) -> None:
        """Store row v's product ``Kk`` (3, w) and the flat positions ``at`` (w,) it multiplies."""
        w = len(at)
        a = self._room(w)
        self.K[a : a + w] = Kk.T
        self.at[a : a + w] = at
        self.off[v], self.width[v] = a, w

    def set_rows(self, rows: IntArray, K: Array, at: IntArray, starts: IntArray) -> None:
        """Store the rows ``rows`` (n,) at once: row ``rows[k]``'s entries are ``K[starts[k]:starts[k+1]]`` (W, 3).

        ``starts`` has shape (n + 1,) with ``starts[-1] == W``; ``at`` (W,) the positions.
        """
        a = self._room(len(at))
        self.K[a : a + len(at)] = K
        self.at[a : a + len(at)] = at
        self.off[rows] = a + starts[:-1]
        self.width[rows] = np.diff(starts)

    def row(self, v: int) -> tuple[Array, IntArray]:
        """Row v's ``K_v`` (3, w) and the flat positions (w,) it multiplies."""
        a, w = int(self.off[v]), int(self.width[v])
        return self.K[a : a + w].T, self.at[a : a + w]
