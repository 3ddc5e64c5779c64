"""Where each measurement's block products land in the upper triangle of H (CSC), computed once per structure.

H of a pose graph is made of dense 3x3 blocks: one on the diagonal per free pose, and one above the diagonal per
pair of free poses joined by at least one measurement. Only the values change between linearizations, so the
layout of H's upper triangle and, for each of the 21 entries of every measurement's 6x6 block ``J^T Omega J``
(``J = [A B]``) that the upper triangle receives (:data:`STORED`), the slot of the data array it adds into, are
computed once (:func:`edge_layout`); assembling H is then one ``np.bincount`` over those slots and no Python loop
over measurements. The batch assembly
(:class:`~posegraph_lesson.optimize.linearize.NormalEquations`) lays poses out by their rank among the free
ones; a whole-factor rebuild of the incremental smoother by their position in its elimination order.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


class UpperPattern(NamedTuple):
    """Where H's upper triangle (with the diagonal) stores its entries, as CSC arrays.

    Block column ``Q`` (the pose at block position ``Q``) holds its ``above[Q]`` off-diagonal blocks first, by
    row, then the upper part of its diagonal block, so scalar column ``3 Q + b`` stores ``3 above[Q] + b + 1``
    entries.

    Attributes
    ----------
    indptr : ndarray of int32, shape (n + 1,)
    indices : ndarray of int32, shape (nnz,)
        Row of each stored entry.
    block_slots : ndarray of int64, shape (3, 3, K)
        Data position of entry ``(a, b)`` of each of the K off-diagonal blocks (``[a, b, k]``).
    diagonal_block_slots : ndarray of int64, shape (3, 3, N_free)
        Data position of entry ``(a, b)`` of each diagonal block (``[a, b, p]``); ``nnz`` (a spare slot) for
        ``a > b``.
    """

    indptr: NDArray[np.int32]
    indices: NDArray[np.int32]
    block_slots: IntArray
    diagonal_block_slots: IntArray

    @property
    def nnz(self) -> int:
        """Stored entries of the upper triangle."""
        return int(self.indptr[-1])

    @property
    def n(self) -> int:
        """Size of H (3 per pose)."""
        return len(self.indptr) - 1

    def matrix(self, data: Array) -> sp.csc_matrix:
        """The upper triangle with these values (nnz,), CSC with sorted indices, shape (n, n)."""
        U = sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))
        U.has_sorted_indices = True  # by construction: no O(nnz) check for the solvers
        return U


#: The entries of a measurement's 6x6 block ``[[Hii, Hij], [Hji, Hjj]]`` that H's upper triangle can receive, as
#: (row, column) of the block: the upper part of Hii (6), all of Hij (9, row-major), the upper part of Hjj (6). Hji
#: is Hij^T and lands where Hij would, in the lower triangle, when pose j comes before pose i.
_UPPER_3 = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
STORED = (*_UPPER_3, *((a, 3 + b) for a in range(3) for b in range(3)), *((3 + a, 3 + b) for a, b in _UPPER_3))
_STORED_FLAT = np.array([6 * r + c for r, c in STORED])
#: The same 21 entries taken from Hji instead of Hij (block rows 3-5): what a measurement whose pose j comes
#: first in H stores above the diagonal.
_STORED_FLAT_BACKWARD = np.array([6 * c + r if 6 <= k < 15 else 6 * r + c for k, (r, c) in enumerate(STORED)])


class EdgeLayout(NamedTuple):
    """H's upper pattern and where every measurement's block products go.

    Attributes
    ----------
    pattern : UpperPattern
    slots : ndarray of int64, shape (21, M)
        Data slot of each of the :data:`STORED` entries of every measurement's ``J^T Omega J``, entry index
        first; ``nnz`` (a spare slot) for an anchored end. Entry ``(a, b)`` of Hij goes to the stored block's
        ``(a, b)``, or to its ``(b, a)`` when pose j comes first (H is symmetric).
    rows : ndarray of int64, shape (6, M)
        Row of H of each entry of every measurement's 6-vector (``J^T Omega e``); ``n`` for an anchored end.
    forward : ndarray of bool, shape (M,)
        Pose i comes before pose j in H (so Hij, not Hji, is the block above the diagonal).
    """

    pattern: UpperPattern
    slots: IntArray
    rows: IntArray
    forward: NDArray[np.bool_]

    def stored(self, blocks: Array) -> Array:
        """The :data:`STORED` entries (21, M) of blocks (M, 6, 6), read from Hji where pose j comes first."""
        flat = np.asarray(blocks).reshape(len(self.forward), 36)
        take = np.where(self.forward[:, None], _STORED_FLAT, _STORED_FLAT_BACKWARD)
        return np.take_along_axis(flat, take, axis=1).T

    def hessian(self, blocks: Array) -> sp.csc_matrix:
        """H's upper triangle from the measurements' blocks (M, 6, 6)."""
        return self.hessian_stored(self.stored(blocks))

    def hessian_data(self, stored: Array) -> Array:
        """H's upper data (nnz + 1,: the last slot is spare) from the :data:`STORED` entries (21, M)."""
        values = np.ascontiguousarray(stored).reshape(-1)
        return np.bincount(self.slots.reshape(-1), weights=values, minlength=self.pattern.nnz + 1)

    def hessian_stored(self, stored: Array) -> sp.csc_matrix:
        """H's upper triangle from the :data:`STORED` entries (21, M) of every measurement's block."""
        return self.pattern.matrix(self.hessian_data(stored)[: self.pattern.nnz])

    def vector(self, values: Array) -> Array:
        """The sum of the measurements' 6-vectors (M, 6) into H's rows, shape (n,)."""
        n = self.pattern.n
        flat = np.ascontiguousarray(np.asarray(values).T).reshape(-1)
        return np.bincount(self.rows.reshape(-1), weights=flat, minlength=n + 1)[:n]


def _off_diagonal_blocks(rank_i: IntArray, rank_j: IntArray, n_blocks: int) -> tuple[IntArray, IntArray, IntArray]:
    """The distinct blocks above H's diagonal that the measurements fill, and each measurement's block.

    Returns
    -------
    block_row, block_col : ndarray of int, shape (K,)
        Block positions of each block (``block_row < block_col``), sorted by column, then row.
    edge_block : ndarray of int, shape (M,)
        Index of each measurement's block, -1 when an end is anchored.
    """
    both_free = (rank_i >= 0) & (rank_j >= 0)
    lo, hi = np.minimum(rank_i, rank_j), np.maximum(rank_i, rank_j)
    keys = hi[both_free] * max(n_blocks, 1) + lo[both_free]  # column-major order of the blocks
    unique_keys, which = np.unique(keys, return_inverse=True)
    edge_block = np.full(len(rank_i), -1, np.int64)
    edge_block[both_free] = which.reshape(-1)
    return unique_keys % max(n_blocks, 1), unique_keys // max(n_blocks, 1), edge_block


def upper_pattern(block_row: IntArray, block_col: IntArray, n_blocks: int) -> UpperPattern:
    """The CSC layout of H's upper triangle from its off-diagonal blocks (see :class:`UpperPattern`).

    Every array is laid out entry first (``[a, b, k]``): long inner loops, no broadcasting over 3x3 blocks.
    """
    above = np.bincount(block_col, minlength=n_blocks)  # off-diagonal blocks per block column
    column_nnz = (3 * above[:, None] + np.arange(1, 4)).reshape(-1)  # entries of scalar columns 3Q + b
    indptr = np.zeros(3 * n_blocks + 1, np.int64)
    np.cumsum(column_nnz, out=indptr[1:])
    nnz = int(indptr[-1])
    start = indptr[:-1].reshape(n_blocks, 3).T  # (3, N): start of scalar column 3Q + b
    rank_in_column = np.arange(len(block_col)) - (np.cumsum(above) - above)[block_col]
    off_base, diagonal_base = start[:, block_col] + 3 * rank_in_column, start + 3 * above  # (3, K), (3, N)
    block_slots = np.empty((3, 3, len(block_col)), np.int64)
    diagonal_block_slots = np.full((3, 3, n_blocks), nnz, np.int64)
    indices = np.empty(nnz, np.int32)
    for a in range(3):
        block_slots[a] = off_base + a
        indices[block_slots[a].reshape(-1)] = np.tile(3 * block_row + a, 3)
        for b in range(a, 3):
            diagonal_block_slots[a, b] = diagonal_base[b] + a
            indices[diagonal_block_slots[a, b]] = 3 * np.arange(n_blocks) + a
    return UpperPattern(indptr.astype(np.int32), indices, block_slots, diagonal_block_slots)


def edge_layout(rank_i: ArrayLike, rank_j: ArrayLike, n_blocks: int) -> EdgeLayout:
    """The layout of H for measurements between block positions ``rank_i`` and ``rank_j`` (M,), -1 if anchored.

    The entries H's upper triangle does not receive (those of an anchored end) go to the spare slot ``nnz``.
    """
    rank_i, rank_j = np.asarray(rank_i, np.int64), np.asarray(rank_j, np.int64)
    block_row, block_col, edge_block = _off_diagonal_blocks(rank_i, rank_j, n_blocks)
    pattern = upper_pattern(block_row, block_col, n_blocks)
    spare = np.full((3, 3, 1), pattern.nnz, np.int64)
    diagonal = np.concatenate([pattern.diagonal_block_slots, spare], axis=2)  # position -1: the spare slot
    off = np.concatenate([pattern.block_slots, spare], axis=2)  # block -1: the spare slot
    forward = rank_i < rank_j
    slots = np.empty((21, len(rank_i)), np.int64)
    for k, (r, c) in enumerate(STORED):
        if k < 6:
            slots[k] = diagonal[r, c][rank_i]
        elif k < 15:  # entry (a, b) of Hij is entry (b, a) of the stored Hji when pose j comes first
            a, b = r, c - 3
            slots[k] = np.where(forward, off[a, b][edge_block], off[b, a][edge_block])
        else:
            slots[k] = diagonal[r - 3, c - 3][rank_j]
    ends = np.stack([rank_i, rank_j])[:, None, :]  # (2, 1, M)
    rows = np.where(ends >= 0, 3 * ends + np.arange(3)[None, :, None], 3 * n_blocks).reshape(6, -1)
    return EdgeLayout(pattern, slots, rows, forward)
