"""Where each measurement's block products land in the upper triangle of H (CSC), computed once per structure.

H of a pose graph is made of dense 3x3 blocks: one on the diagonal per free pose, and one above the diagonal per
pair of free poses joined by at least one measurement. Only the values change between linearizations, so the
layout of H's upper triangle and, for each of the 36 entries of every measurement's 6x6 block ``J^T Omega J``
(``J = [A B]``), the slot of the data array it adds into, are computed once (:func:`edge_layout`); assembling H
is then one ``np.bincount`` over those slots and no Python loop over measurements. The batch assembly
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
_A = np.arange(3)[:, None]  # row a of a 3x3 block
_B = np.arange(3)[None, :]  # column b of a 3x3 block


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
    block_slots : ndarray of int64, shape (K, 3, 3)
        Data position of entry ``(a, b)`` of each of the K off-diagonal blocks.
    diagonal_block_slots : ndarray of int64, shape (N_free, 3, 3)
        Data position of entry ``(a, b)`` of each diagonal block; ``nnz`` (a spare slot) for ``a > b``.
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
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))


class EdgeLayout(NamedTuple):
    """H's upper pattern and where every measurement's block products go.

    Attributes
    ----------
    pattern : UpperPattern
    slots : ndarray of int64, shape (M * 36,)
        Data slot of each entry of every measurement's ``J^T Omega J`` (row-major 6x6); ``nnz`` for the entries
        the upper triangle does not store (lower triangle, anchored ends).
    rows : ndarray of int64, shape (M * 6,)
        Row of H of each entry of every measurement's 6-vector (``J^T Omega e``); ``n`` for an anchored end.
    """

    pattern: UpperPattern
    slots: IntArray
    rows: IntArray

    def hessian(self, blocks: Array, extra_slots: IntArray | None = None, extra: Array | None = None) -> sp.csc_matrix:
        """H's upper triangle from the blocks (M, 6, 6), plus ``extra`` values at ``extra_slots`` (e.g. priors)."""
        slots, values = self.slots, np.asarray(blocks).reshape(-1)
        if extra_slots is not None and len(extra_slots):
            slots, values = np.concatenate([slots, extra_slots]), np.concatenate([values, extra])
        nnz = self.pattern.nnz
        return self.pattern.matrix(np.bincount(slots, weights=values, minlength=nnz + 1)[:nnz])

    def vector(self, values: Array) -> Array:
        """The sum of the measurements' 6-vectors (M, 6) into H's rows, shape (n,)."""
        n = self.pattern.n
        return np.bincount(self.rows, weights=np.asarray(values).reshape(-1), minlength=n + 1)[:n]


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
    """The CSC layout of H's upper triangle from its off-diagonal blocks (see :class:`UpperPattern`)."""
    above = np.bincount(block_col, minlength=n_blocks)  # off-diagonal blocks per block column
    column_nnz = 3 * above[:, None] + np.arange(1, 4)  # (N, 3): entries of scalar columns 3Q + b
    indptr = np.concatenate([[0], np.cumsum(column_nnz.reshape(-1))]).astype(np.int32)
    column_start = indptr[:-1].astype(np.int64).reshape(n_blocks, 3)  # (N, 3): start of column 3Q + b
    first_of_column = np.concatenate([[0], np.cumsum(above)])[:-1]
    rank_in_column = np.arange(len(block_col)) - first_of_column[block_col]
    block_slots = column_start[block_col][:, None, :] + 3 * rank_in_column[:, None, None] + _A
    nnz = int(indptr[-1])
    diagonal = column_start[:, None, :] + 3 * above[:, None, None] + _A
    diagonal_block_slots = np.where(_A <= _B, diagonal, nnz)
    indices = np.empty(nnz, np.int32)
    indices[block_slots.reshape(-1)] = np.broadcast_to(3 * block_row[:, None, None] + _A, block_slots.shape).reshape(-1)
    upper = np.broadcast_to(_A <= _B, (3, 3))
    rows_of_diagonal = np.broadcast_to(3 * np.arange(n_blocks)[:, None, None] + _A, diagonal.shape)
    indices[diagonal[:, upper].reshape(-1)] = rows_of_diagonal[:, upper].reshape(-1)
    return UpperPattern(indptr, indices, block_slots.astype(np.int64), diagonal_block_slots.astype(np.int64))


def edge_layout(rank_i: ArrayLike, rank_j: ArrayLike, n_blocks: int) -> EdgeLayout:
    """The layout of H for measurements between block positions ``rank_i`` and ``rank_j`` (M,), -1 if anchored.

    The measurement block ``[[Hii, Hij], [Hji, Hjj]]`` is taken row-major, ``(s_r, a, s_c, b)`` with
    ``s in {i, j}``; the entries H's upper triangle does not store go to the spare slot ``nnz``.
    """
    rank_i, rank_j = np.asarray(rank_i, np.int64), np.asarray(rank_j, np.int64)
    block_row, block_col, edge_block = _off_diagonal_blocks(rank_i, rank_j, n_blocks)
    pattern = upper_pattern(block_row, block_col, n_blocks)
    nnz = pattern.nnz
    spare = np.full((1, 3, 3), nnz, np.int64)
    diagonal = np.concatenate([pattern.diagonal_block_slots, spare])  # position -1 -> spare
    off = np.concatenate([pattern.block_slots, spare])[edge_block]  # edge_block -1 -> spare
    ii, jj = diagonal[rank_i], diagonal[rank_j]
    ij = np.where((rank_i < rank_j)[:, None, None], off, nnz)  # rows of pose i above columns of pose j
    ji = np.where((rank_j < rank_i)[:, None, None], off, nnz)
    blocks = np.stack([np.stack([ii, ij], 1), np.stack([ji, jj], 1)], 1)  # (M, s_r, s_c, a, b)
    ends = np.stack([rank_i, rank_j], axis=1)[:, :, None]
    rows = np.where(ends >= 0, 3 * ends + np.arange(3), 3 * n_blocks).reshape(-1)
    return EdgeLayout(pattern, blocks.transpose(0, 1, 3, 2, 4).reshape(-1), rows)
