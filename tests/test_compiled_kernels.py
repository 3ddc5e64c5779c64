"""Tests of the incremental smoother's compiled per-pose kernels (other than block_kernels').

Oracles, written plainly in NumPy/SciPy here, on seeded random inputs (empty, one row and zero-width cases among
them) and on small fixed cases computed by hand:

- frontal: ``eliminate_row`` against a dense Cholesky / Schur complement of the front assembled by ``np.add.at``;
  ``_inverse_spd3`` against ``np.linalg.inv`` (and its flag on matrices that are not positive definite); the
  ValueError naming the pose, through ``FactorTree.reeliminate`` (row by row and by a dense top).
- dense_top: ``_block_rows`` (C, Fortran and strided R) and ``_permuted_blocks`` against the NumPy code they
  replaced (the block pattern of ``R``, of ``R[np.ix_(p, p)]``: for postorders of Cholesky factors and for any
  permutation of any pattern); ``_scatter`` against ``np.add.at``.
- factor_block: ``_inverse_upper3`` against ``np.linalg.inv``; ``_back_products`` against the NumPy products of
  the old ``store_block``.
- back_substitution: ``solve_in_order`` and ``wildfire`` against dense triangular solves and a Python descent;
  ``BackRows`` compaction and growth against a dict of the rows last stored.
- factor_tree: ``clique_entries`` against the NumPy code it replaced; a FactorTree driven directly (row by row and
  by dense tops, then a partial re-elimination) against the dense solve of the assembled normal equations.
- incremental: ``_past_threshold`` (the relinearization check) against the per-component NumPy test (the compiled
  single-edge linearization, through ``lesson_edge_blocks``, is tested against the vectorized edge blocks in
  ``test_incremental.py``).

Tolerances: the random matrices are well conditioned (condition numbers below ~1e3), so the kernels and the
oracles, which round differently, agree to a few hundred ulps of the largest entry: 1e-10 relative is loose
for that and far below any indexing error. Index outputs are compared exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from posegraph_lesson.analysis import back_substitution as bs
from posegraph_lesson.analysis import dense_top as dt
from posegraph_lesson.analysis import factor_block as fb
from posegraph_lesson.analysis import factor_tree as ft
from posegraph_lesson.analysis import frontal
from posegraph_lesson.analysis import incremental as inc

_A3 = np.arange(3)
RTOL = 1e-10


def close(actual, expected, rtol=RTOL):
    """Equal shapes and entries within ``rtol`` of the largest entry of ``expected`` (or of 1)."""
    expected = np.asarray(expected)
    assert np.shape(actual) == expected.shape
    np.testing.assert_allclose(actual, expected, rtol=0, atol=rtol * max(1.0, np.abs(expected).max(initial=0)))


def scalar(blocks):
    return (3 * np.asarray(blocks, np.int64)[:, None] + _A3).reshape(-1)


def random_spd(rng, k, cond=1e3):
    """A random SPD k x k matrix with eigenvalues log-uniform over ``cond``, at a random scale."""
    Q = np.linalg.qr(rng.standard_normal((k, k)))[0]
    lam = np.exp(rng.uniform(0, np.log(cond), k)) * 10 ** rng.uniform(-3, 3)
    return (Q * lam) @ Q.T


def random_psd(rng, k, rank):
    G = rng.standard_normal((rank, k))
    return G.T @ G


# ---------------------------------------------------------------------------------------------------------------
# frontal: _inverse_spd3, eliminate_row, the ValueError of FactorTree._eliminate
# ---------------------------------------------------------------------------------------------------------------


def test_inverse_spd3_equals_numpy_inverse():
    rng = np.random.default_rng(0)
    for _ in range(300):
        A = random_spd(rng, 3)
        inv, ok = frontal._inverse_spd3(A)
        assert ok
        close(inv, np.linalg.inv(A))
    inv, ok = frontal._inverse_spd3(np.array([[4.0, 2.0, 0.0], [2.0, 5.0, 0.0], [0.0, 0.0, 0.25]]))
    assert ok
    close(inv, np.array([[5 / 16, -1 / 8, 0], [-1 / 8, 1 / 4, 0], [0, 0, 4]]))


@pytest.mark.parametrize(
    "A",
    [
        np.diag([-1.0, 1.0, 1.0]),  # the first pivot
        np.diag([1.0, -1.0, 1.0]),  # the second
        np.diag([1.0, 1.0, -1.0]),  # the third
        np.zeros((3, 3)),
        np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # semidefinite: second pivot exactly 0
        np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 1.0, 2.0]]),  # semidefinite: third pivot exactly 0
        np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # indefinite, positive diagonal
        np.full((3, 3), np.nan),
    ],
)
def test_inverse_spd3_flags_a_matrix_that_is_not_positive_definite(A):
    assert not frontal._inverse_spd3(A)[1]


def test_inverse_spd3_flags_random_indefinite_matrices():
    rng = np.random.default_rng(1)
    for _ in range(100):
        Q = np.linalg.qr(rng.standard_normal((3, 3)))[0]
        lam = rng.uniform(0.5, 2.0, 3)
        lam[rng.integers(3)] *= -1
        assert not frontal._inverse_spd3((Q * lam) @ Q.T)[1]


def assemble_front(front, ends, H, b, edges, kids):
    """The front's ``F``, ``f`` by ``np.add.at`` (plain NumPy reference): edges (anchored end dropped), then kids."""
    where = {int(p): k for k, p in enumerate(front)}
    n3 = 3 * len(front)
    F, f = np.zeros((n3, n3)), np.zeros(n3)
    for k in edges:
        six = np.array([3 * where[e] + a if e >= 0 else -1 for e in ends[k] for a in range(3)])
        keep = six >= 0
        np.add.at(F, (six[keep][:, None], six[keep][None, :]), H[k][np.ix_(keep, keep)])
        np.add.at(f, six[keep], b[k][keep])
    for sep, U, u in kids:
        sc = np.concatenate([3 * where[int(p)] + _A3 for p in sep]) if len(sep) else np.zeros(0, np.int64)
        np.add.at(F, (sc[:, None], sc[None, :]), U)
        np.add.at(f, sc, u)
    return F, f


def kid_arrays(kids):
    """The kernel's child arrays: separators concatenated, their sizes, U row-major and u concatenated."""
    if not kids:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    return (
        np.concatenate([np.asarray(s, np.int64) for s, _, _ in kids]),
        np.array([len(s) for s, _, _ in kids], np.int64),
        np.concatenate([U.reshape(-1) for _, U, _ in kids]),
        np.concatenate([u for _, _, u in kids]),
    )


def random_front(rng, n, n_edges, n_kids, N=30, M=40):
    """A front of n poses (ids among N), edges among its poses and anchored ends, decoy edges, and children."""
    front = rng.choice(N, n, replace=False).astype(np.int64)
    ends = rng.integers(0, N, (M, 2))  # decoys: the edges not listed touch anything, with large blocks
    H = 1e3 * rng.standard_normal((M, 6, 6))
    b = 1e3 * rng.standard_normal((M, 6))
    edges = rng.choice(M, n_edges + n, replace=False)
    ends_of = [(p, -1) for p in front] + [tuple(rng.choice(np.r_[front, -1], 2, replace=False)) for _ in range(n_edges)]
    for k, (a, c) in zip(edges, ends_of, strict=True):
        ends[k] = (a, c) if rng.random() < 0.5 else (c, a)
        H[k] = random_psd(rng, 6, 6) + np.eye(6)  # a prior on each pose (the first n): F positive definite
        b[k] = rng.standard_normal(6)
    rng.shuffle(edges)
    kids = []
    for _ in range(n_kids):
        m = int(rng.integers(0, n + 1))  # a child with an empty separator (m = 0) shifts nothing
        sep = rng.choice(front, m, replace=False)
        kids.append((sep, random_psd(rng, 3 * m, max(1, 3 * m - 2)), rng.standard_normal(3 * m)))
    return front, ends, H, b, edges.astype(np.int64), kids


def eliminate_reference(F, f):
    """Row v of R (dense Cholesky of the front), ``c_v``, and the Schur complement ``F_AA - R_vA^T R_vA``."""
    R = np.linalg.cholesky(F).T
    Rvv, RvA = R[:3, :3], R[:3, 3:]
    cv = sla.solve_triangular(Rvv, f[:3], trans="T")
    U = F[3:, 3:] - RvA.T @ RvA
    u = f[3:] - RvA.T @ cv
    Kk = np.hstack([-sla.solve_triangular(Rvv, RvA), sla.solve_triangular(Rvv, cv)[:, None], np.zeros((3, 2))])
    return Rvv, Kk, U, u


@pytest.mark.parametrize(
    "n, n_edges, n_kids",
    [(1, 0, 0), (1, 2, 3), (2, 1, 0), (2, 0, 2), (4, 3, 4), (6, 8, 5), (9, 12, 0), (9, 0, 6)],
)
@pytest.mark.parametrize("seed", range(4))
def test_eliminate_row_equals_a_dense_cholesky_of_the_front(seed, n, n_edges, n_kids):
    rng = np.random.default_rng(seed)
    front, ends, H, b, edges, kids = random_front(rng, n, n_edges, n_kids)
    F, f = assemble_front(front, ends, H, b, edges, kids)
    Fvv, Kk, U, u, ok = frontal.eliminate_row(front, ends, H, b, edges, *kid_arrays(kids))
    assert ok
    Rvv, Kk0, U0, u0 = eliminate_reference(F, f)
    close(Fvv, F[:3, :3])
    close(Fvv, Rvv.T @ Rvv)
    close(Kk, Kk0)
    assert np.all(Kk[:, -2:] == 0.0)
    close(U, U0)
    close(u, u0)


def test_eliminate_row_on_a_fixed_front():
    """Pose 1 then 0: an edge 1-0, a prior on 1 (its anchored end's blocks dropped), a child on (0, 1)."""
    ends = np.array([[1, 0], [-1, 1], [0, 1]])
    I3 = np.eye(3)
    H = np.zeros((3, 6, 6))
    H[0] = np.block([[I3, -I3], [-I3, I3]])
    H[1] = np.block([[7 * np.ones((3, 3)), 5 * np.ones((3, 3))], [5 * np.ones((3, 3)), I3]])
    H[2] = 100.0  # not listed
    b = np.array([[1, 2, 3, -1, -2, -3], [9, 9, 9, 1, 1, 1], [100] * 6], float)
    kid = (np.array([0, 1]), np.block([[I3, 0.5 * I3], [0.5 * I3, 2 * I3]]), np.array([0, 0, 0, 1, 0, 0.0]))
    Fvv, Kk, U, u, ok = frontal.eliminate_row(np.array([1, 0]), ends, H, b, np.array([0, 1]), *kid_arrays([kid]))
    # F_vv = 4 I, F_vA = -I/2, f_v = (3, 3, 4), F_AA = 2 I, f_A = (-1, -2, -3)
    assert ok
    np.testing.assert_array_equal(Fvv, 4 * I3)
    np.testing.assert_allclose(Kk, np.hstack([I3 / 8, [[0.75, 0, 0], [0.75, 0, 0], [1, 0, 0]]]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(U, 1.9375 * I3, rtol=0, atol=1e-15)
    np.testing.assert_allclose(u, [-0.625, -1.625, -2.5], rtol=0, atol=1e-15)
    no_edges = np.zeros(0, np.int64)  # the child alone
    got = frontal.eliminate_row(np.array([1, 0]), ends, H, b, no_edges, *kid_arrays([kid]))
    F, f = assemble_front(np.array([1, 0]), ends, H, b, no_edges, [kid])
    Rvv, Kk0, U0, u0 = eliminate_reference(F, f)
    assert got[4]
    for a, e in zip(got[:4], (Rvv.T @ Rvv, Kk0, U0, u0), strict=True):
        close(a, e)


def test_eliminate_row_flags_a_front_that_is_not_positive_definite():
    """Pose 4's only edge (to pose 2) constrains pose 2 alone: F_vv = 0."""
    ends = np.array([[4, 2]])
    H = np.zeros((1, 6, 6))
    H[0, 3:, 3:] = np.eye(3)  # the edge constrains pose 2 only
    Fvv, _, _, _, ok = frontal.eliminate_row(np.array([4, 2]), ends, H, np.ones((1, 6)), np.array([0]),
                                             *kid_arrays([]))  # fmt: skip
    assert not ok
    np.testing.assert_array_equal(Fvv, np.zeros((3, 3)))


def singular_tree():
    """Poses 3 and 1 of 5 joined by one edge ``[I -I]`` and nothing else: after 3, pose 1's front is exactly 0."""
    tree = ft.FactorTree(5, 2)
    tree.ends[0] = (3, 1)
    J = np.hstack([np.eye(3), -np.eye(3)])
    tree.H[0] = J.T @ J
    tree.b[0] = 1.0
    tree.ends[1] = (-1, 0)  # pose 0: an anchored edge that determines nothing (H = 0)
    return tree


@pytest.mark.parametrize("factor", [None, dt.factor_top], ids=["row by row", "dense top"])
def test_a_front_that_is_not_positive_definite_names_its_pose(factor):
    tree = singular_tree()
    with pytest.raises(ValueError, match="pose 1 is not determined"):
        tree.reeliminate(np.array([3, 1]), np.array([0]), factor)
    tree = singular_tree()
    with pytest.raises(ValueError, match="pose 0 is not determined"):
        tree.reeliminate(np.array([0]), np.array([1]), factor)


# ---------------------------------------------------------------------------------------------------------------
# dense_top: _block_rows, _permuted_blocks, _scatter
# ---------------------------------------------------------------------------------------------------------------


def block_rows_reference(R):
    """The NumPy ``_block_rows`` the kernel replaced: (ip, cols, data, parent) of R's nonzero 3x3 blocks."""
    n = R.shape[0] // 3
    nz = R != 0.0
    rows = nz[0::3] | nz[1::3] | nz[2::3]
    pattern = rows[:, 0::3] | rows[:, 1::3] | rows[:, 2::3]  # (n, n): block (i, j) has a nonzero
    ii, jj = np.nonzero(pattern)
    ip = np.r_[0, np.cumsum(np.bincount(ii, minlength=n))].astype(np.int64)
    has = np.diff(ip) > 1
    parent = np.where(has, jj[np.minimum(ip[:-1] + 1, len(jj) - 1)], -1) if len(jj) else np.full(n, -1)
    return ip, jj, R.reshape(n, 3, n, 3)[ii, :, jj, :], parent


def random_upper(rng, n, p):
    """An upper triangular (3n, 3n) with a random block pattern; a block's nonzeros are any of its 9 entries."""
    R = np.zeros((3 * n, 3 * n))
    for i in range(n):
        R[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = np.triu(rng.standard_normal((3, 3))) + np.diag(rng.uniform(1, 2, 3))
        for j in range(i + 1, n):
            if rng.random() < p:
                block = rng.standard_normal((3, 3)) * (rng.random((3, 3)) < 0.3)
                block.flat[rng.integers(9)] = rng.standard_normal()
                R[3 * i : 3 * i + 3, 3 * j : 3 * j + 3] = block
    return R


def sparse_spd(rng, n, p):
    """A random SPD (3n, 3n) on a random graph of n poses: block (i, j) is zero unless an edge joins i and j."""
    H = np.diag(rng.uniform(1, 2, 3 * n))
    for i, j in zip(*np.nonzero(np.triu(rng.random((n, n)) < p, 1)), strict=True):
        sc = np.r_[3 * i + _A3, 3 * j + _A3]
        H[np.ix_(sc, sc)] += random_psd(rng, 6, 3)
    return H


def cholesky_R(rng, n, p):
    """The upper Cholesky factor of :func:`sparse_spd` (structural zeros stay exactly 0)."""
    return np.linalg.cholesky(sparse_spd(rng, n, p)).T


def assert_block_rows_equal(got, expected):
    ip, cols, data, parent = got
    ip0, cols0, data0, parent0 = expected
    assert ip.dtype == cols.dtype == parent.dtype == np.int64
    np.testing.assert_array_equal(ip, ip0)
    np.testing.assert_array_equal(cols, cols0)
    np.testing.assert_array_equal(parent, parent0)
    assert data.shape == (len(cols0), 3, 3)
    np.testing.assert_array_equal(data, data0)  # copies: bit for bit


@pytest.mark.parametrize("seed", range(5))
def test_block_rows_equal_the_numpy_scan_in_c_and_fortran_order(seed):
    rng = np.random.default_rng(seed)
    for n in (0, 1, 2, 5, 17, 40):
        for R in (random_upper(rng, n, 0.3), random_upper(rng, n, 0.0), cholesky_R(rng, n, 0.15)):
            expected = block_rows_reference(R)
            wide = np.zeros((3 * n + 2, 3 * n + 5))
            wide[1 : 3 * n + 1, 2 : 3 * n + 2] = R
            for layout in (np.ascontiguousarray(R), np.asfortranarray(R), wide[1 : 3 * n + 1, 2 : 3 * n + 2]):
                assert_block_rows_equal(dt._block_rows(layout), expected)


def test_block_rows_on_a_fixed_matrix():
    """Blocks (0, 0), (0, 2) (one entry, the last of its 9), (1, 1), (2, 2): row 0's parent is 2, rows 1, 2 roots."""
    R = np.zeros((9, 9))
    R[0:3, 0:3] = R[3:6, 3:6] = R[6:9, 6:9] = np.eye(3)
    R[2, 8] = 5.0
    ip, cols, data, parent = dt._block_rows(R)
    np.testing.assert_array_equal(ip, [0, 2, 3, 4])
    np.testing.assert_array_equal(cols, [0, 2, 1, 2])
    np.testing.assert_array_equal(parent, [2, -1, -1])
    assert data[1, 2, 2] == 5.0 and np.count_nonzero(data[1]) == 1


@pytest.mark.parametrize("seed", range(6))
def test_permuted_blocks_equal_the_blocks_of_the_permuted_factor(seed):
    """The old code permuted R densely, ``R[np.ix_(sc, sc)]``, and scanned it again."""
    rng = np.random.default_rng(seed)
    moved = 0
    for n, p in ((0, 0.0), (1, 0.0), (2, 1.0), (6, 0.3), (10, 0.15), (20, 0.12), (30, 0.06), (40, 0.05), (40, 0.0)):
        R = cholesky_R(rng, n, p)
        ip, cols, data, parent = dt._block_rows(R)
        post = fb.postorder(parent)
        sc = scalar(post)
        Rp = R[np.ix_(sc, sc)]
        assert np.array_equal(np.triu(Rp), Rp)  # a postorder of the elimination tree keeps R upper triangular
        assert_block_rows_equal(dt._permuted_blocks(ip, cols, data, post), block_rows_reference(Rp))
        moved += not np.array_equal(post, np.arange(n))
    assert moved >= 3


@pytest.mark.parametrize("seed", range(3))
def test_permuted_blocks_sort_each_row_like_the_dense_scan(seed):
    """Any pattern, any permutation (outside dense_top's use: a postorder of a factor keeps each row's blocks in
    order, so its sort does nothing there): each row's blocks by column, as a scan of ``R[np.ix_(sc, sc)]``."""
    rng = np.random.default_rng(seed)
    for n in (1, 2, 7, 25):
        R = random_upper(rng, n, 0.4)
        post = rng.permutation(n).astype(np.int64)
        sc = scalar(post)
        got = dt._permuted_blocks(*dt._block_rows(R)[:3], post)
        assert_block_rows_equal(got, block_rows_reference(R[np.ix_(sc, sc)]))


def scatter_reference(n3, slot, ends, H, b, edges, r, col, val, vr, vval):
    """``F``, ``f`` by ``np.add.at`` on a padded array whose rows 0..2 take an anchored end (then dropped)."""
    F, f = np.zeros((n3 + 3, n3 + 3)), np.zeros(n3 + 3)
    for k in edges:
        six = (slot[ends[k]][:, None] + _A3).reshape(-1)
        np.add.at(F, (six[:, None], six[None, :]), H[k])
        np.add.at(f, six, b[k])
    np.add.at(F, (r + 3, col + 3), val)
    np.add.at(f, vr + 3, vval)
    return F[3:, 3:], f[3:]


def random_scatter(rng, n, n_edges, n_entries, N=40, M=60):
    """A top of n poses (slots in a length N + 1 array, stale slots elsewhere), edges among them and anchored
    ends, and orphans' entries (repeated positions included)."""
    slot = 3 * rng.integers(1, n + 1, N + 1) if n else np.zeros(N + 1, np.int64)  # stale: earlier tops'
    order = rng.choice(N, n, replace=False)
    slot[order] = np.arange(3, 3 * n + 3, 3)
    slot[N] = 0  # slot[-1]: an anchored end
    ends = rng.integers(0, N, (M, 2))
    edges = rng.choice(M, n_edges, replace=False).astype(np.int64)
    for k in edges:
        a, c = rng.choice(np.r_[order, -1], 2, replace=False) if n else (-1, -1)
        ends[k] = (a, c)
    H, b = rng.standard_normal((M, 6, 6)), rng.standard_normal((M, 6))
    n3 = 3 * n
    hi = max(n3, 1)
    r, col, vr = (rng.integers(0, hi, n_entries if n else 0) for _ in range(3))
    val, vval = rng.standard_normal(len(r)), rng.standard_normal(len(vr))
    return n3, slot.astype(np.int64), ends, H, b, edges, r, col, val, vr, vval


@pytest.mark.parametrize("n, n_edges, n_entries", [(0, 0, 0), (0, 3, 0), (1, 0, 0), (1, 2, 5), (2, 1, 0), (5, 0, 40),
                                                   (8, 12, 100), (30, 50, 500)])  # fmt: skip
@pytest.mark.parametrize("seed", range(3))
def test_scatter_equals_add_at(seed, n, n_edges, n_entries):
    rng = np.random.default_rng(seed)
    args = random_scatter(rng, n, n_edges, n_entries)
    F, f = dt._scatter(*args)
    F0, f0 = scatter_reference(*args)
    close(F, F0, 1e-14)
    close(f, f0, 1e-14)


# ---------------------------------------------------------------------------------------------------------------
# factor_block: _inverse_upper3, _back_products
# ---------------------------------------------------------------------------------------------------------------


def test_inverse_upper3_equals_numpy_inverse():
    rng = np.random.default_rng(2)
    for _ in range(300):
        R = np.triu(rng.standard_normal((3, 3)))
        R[_A3, _A3] = rng.choice([-1, 1], 3) * 10 ** rng.uniform(-1, 1, 3)
        inv = fb._inverse_upper3(R)
        close(inv, np.linalg.inv(R))
        assert np.all(np.tril(inv, -1) == 0.0)
    R = np.array([[2.0, 1.0, 3.0], [0.0, 4.0, 2.0], [0.0, 0.0, 8.0]])
    np.testing.assert_array_equal(fb._inverse_upper3(R), [[0.5, -0.125, -0.15625], [0, 0.25, -0.0625], [0, 0, 0.125]])


def back_products_reference(ip, cols, data, c, order, N):
    """The products the old store_block made in NumPy: pool entries (3 nb, 3) and their flat positions (3 nb,)."""
    n, nb = len(order), len(cols)
    starts = ip[:-1]
    diag_inv = np.linalg.inv(data[starts]) if n else np.zeros((0, 3, 3))
    P = -(np.repeat(diag_inv, np.diff(ip), axis=0) @ data)
    P[starts] = 0.0
    P[starts, :, 0] = np.einsum("nij,nj->ni", diag_inv, c.reshape(n, 3))  # the constant's block: [k 0 0]
    roll = np.arange(1, nb + 1)  # each row's blocks with the diagonal one moved last
    roll[ip[1:] - 1] = starts
    flat_K = P[roll].transpose(1, 0, 2).reshape(3, -1)
    cols_rolled = cols[roll]
    cols_rolled[ip[1:] - 1] = n
    t3 = np.arange(3 * N + 3).reshape(N + 1, 3)
    return flat_K.T, t3[np.r_[order, N][cols_rolled]].reshape(-1)


@pytest.mark.parametrize("seed", range(5))
def test_back_products_equal_the_numpy_products(seed):
    rng = np.random.default_rng(seed)
    for n, N in ((0, 0), (0, 4), (1, 1), (1, 9), (3, 10), (12, 30), (40, 50)):
        for R in (random_upper(rng, n, 0.3), cholesky_R(rng, n, 0.2)):
            ip, cols, data, _ = dt._block_rows(R)
            c, order = rng.standard_normal(3 * n), rng.choice(N, n, replace=False).astype(np.int64)
            K, at = fb._back_products(ip, cols, data, c, order, N)
            K0, at0 = back_products_reference(ip, cols, data, c, order, N)
            close(K, K0)
            assert at.dtype == np.int64
            np.testing.assert_array_equal(at, at0)


# ---------------------------------------------------------------------------------------------------------------
# back_substitution: solve_in_order, wildfire, BackRows
# ---------------------------------------------------------------------------------------------------------------


class System:
    """A block upper triangular ``R x = c`` (positions 0..n-1, pose ``order[i]`` of N at position i) and its rows'
    back-substitution products built here by ``np.linalg.solve``, stored in a pool out of order with gaps."""

    def __init__(self, rng, n, N, p, forest=False):
        H = sparse_spd(rng, n, p)
        if forest and n > 2:  # two trees: no block between the halves
            H[: 3 * (n // 2), 3 * (n // 2) :] = H[3 * (n // 2) :, : 3 * (n // 2)] = 0.0
        self.R = np.linalg.cholesky(H).T
        self.ip, self.cols, self.data, self.parent_pos = dt._block_rows(self.R)
        self.n, self.N = n, N
        self.order = rng.choice(N, n, replace=False).astype(np.int64)
        self.parent = np.full(N, -1, np.int64)  # by pose id
        has = self.parent_pos >= 0
        self.parent[self.order[has]] = self.order[self.parent_pos[has]]
        self.set_c(rng, rng.standard_normal(3 * n))

    def set_c(self, rng, c):
        self.c = c
        rows = []
        for i in range(self.n):
            blocks, sep = self.data[self.ip[i] : self.ip[i + 1]], self.cols[self.ip[i] + 1 : self.ip[i + 1]]
            RvA = np.hstack([np.zeros((3, 0)), *blocks[1:]])
            Kv = np.hstack([-np.linalg.solve(blocks[0], RvA), np.linalg.solve(blocks[0], c[3 * i : 3 * i + 3])[:, None],
                            np.zeros((3, 2))])  # fmt: skip
            rows.append((Kv, np.r_[scalar(self.order[sep]), 3 * self.N + _A3]))
        gaps = rng.integers(0, 4, self.n + 1)
        size = sum(len(a) for _, a in rows) + gaps.sum()
        self.K = rng.standard_normal((size, 3))  # garbage between the rows
        self.at = rng.integers(0, 3 * self.N + 3, size)
        self.off, self.width = np.zeros(self.N, np.int64), np.zeros(self.N, np.int64)
        a = gaps[-1]
        for i in rng.permutation(self.n):
            Kv, at = rows[i]
            self.K[a : a + len(at)], self.at[a : a + len(at)] = Kv.T, at
            self.off[self.order[i]], self.width[self.order[i]] = a, len(at)
            a += len(at) + gaps[i]

    def flat(self, rng, x=None):
        """The flat array: the poses outside the system random, the constant (1, 0, 0), the system's ``x``."""
        flat = np.r_[rng.standard_normal(3 * self.N), 1.0, 0.0, 0.0]
        flat[scalar(self.order)] = 0.0 if x is None else x
        return flat

    def solution(self):
        return sla.solve_triangular(self.R, self.c)

    def pool(self):
        return self.K, self.at, self.off, self.width

    def row_solve(self, flat, i):
        """Position i's step from the others' in ``flat``, by a dense solve of its block row."""
        blocks, sep = self.data[self.ip[i] : self.ip[i + 1]], self.cols[self.ip[i] : self.ip[i + 1]]
        rhs = self.c[3 * i : 3 * i + 3].copy()
        for B, j in zip(blocks[1:], sep[1:], strict=True):
            rhs -= B @ flat[scalar([self.order[j]])]
        return np.linalg.solve(blocks[0], rhs)


SIZES = [(0, 3), (1, 1), (1, 4), (2, 5), (10, 14), (40, 60)]


@pytest.mark.parametrize("seed", range(4))
def test_solve_in_order_equals_a_dense_triangular_solve(seed):
    rng = np.random.default_rng(seed)
    for n, N in SIZES:
        system = System(rng, n, N, 0.15)
        flat = system.flat(rng)
        before = flat.copy()
        rows = np.ascontiguousarray(system.order[::-1])
        bs.solve_in_order(flat, *system.pool(), rows)
        outside = np.ones(3 * N + 3, bool)
        outside[scalar(system.order)] = False
        close(flat[scalar(system.order)], system.solution())
        np.testing.assert_array_equal(flat[outside], before[outside])
        solved = flat.copy()
        bs.solve_in_order(flat, *system.pool(), np.zeros(0, np.int64))
        np.testing.assert_array_equal(flat, solved)


def wildfire_reference(system, flat, starts, tol):
    """The descent in Python: solve each start, and the children of each row whose step moved by more than tol;
    returns the positions solved."""
    children = [[] for _ in range(system.n)]
    for i, p in enumerate(system.parent_pos.tolist()):
        if p >= 0:
            children[p].append(i)
    where = {int(v): i for i, v in enumerate(system.order)}
    todo, solved = [where[int(v)] for v in starts], []
    while todo:
        i = todo.pop()
        solved.append(i)
        new = system.row_solve(flat, i)
        sc = scalar([system.order[i]])
        moved = np.abs(new - flat[sc]).max()
        flat[sc] = new
        if moved > tol:
            todo.extend(children[i])
    return solved


def descendants(system, top):
    """The positions strictly below the ancestor-closed set ``top`` (positions)."""
    below, inside = [], set(top)
    for i in range(system.n - 1, -1, -1):  # parents after their children: walk from the root down
        p = system.parent_pos[i]
        if p >= 0 and (p in inside or p in below) and i not in inside:
            below.append(i)
    return below


@pytest.mark.parametrize("forest", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_wildfire_without_a_threshold_solves_the_whole_system(seed, forest):
    """From the roots with tol 0 every row is solved once; from a re-solved top, exactly the rows below it are."""
    rng = np.random.default_rng(seed)
    for n, N in SIZES:
        system = System(rng, n, N, 0.2, forest)
        roots = system.order[system.parent_pos < 0]
        flat = system.flat(rng)
        before = flat.copy()
        assert bs.wildfire(flat, *system.pool(), system.parent, roots, 0.0) == n
        inside = scalar(system.order)
        close(flat[inside], system.solution())
        outside = np.setdiff1d(np.arange(3 * N + 3), inside)
        np.testing.assert_array_equal(flat[outside], before[outside])
        if n < 2:
            continue
        # a new c on a top (a leaf's ancestors, the leaf included), the top solved, then wildfire from its orphans
        top, i = [], int(rng.integers(0, max(1, n // 3)))
        while i >= 0:
            top.append(i)
            i = int(system.parent_pos[i])
        c = system.c.copy()
        c[scalar(top)] += rng.standard_normal(3 * len(top))
        system.set_c(rng, c)
        bs.solve_in_order(flat, *system.pool(), np.ascontiguousarray(system.order[np.sort(top)[::-1]]))
        orphans = [j for j in range(n) if system.parent_pos[j] in top and j not in top]
        below = descendants(system, top)
        kept = flat.copy()
        count = bs.wildfire(flat, *system.pool(), system.parent, system.order[orphans], 0.0)
        assert count == len(below)
        close(flat[inside], system.solution())
        untouched = np.setdiff1d(np.arange(3 * N + 3), scalar(system.order[below]))
        np.testing.assert_array_equal(flat[untouched], kept[untouched])


@pytest.mark.parametrize("seed", range(4))
def test_wildfire_with_a_threshold_stops_where_the_python_descent_does(seed):
    """Large tol: only the starts are solved. A tol between: the rows and values of the Python descent."""
    rng = np.random.default_rng(seed)
    partial = 0
    for n, N, p in ((1, 3, 0.0), (5, 8, 0.5), (30, 40, 0.1), (60, 60, 0.1)):
        system = System(rng, n, N, p)
        x = system.solution()
        system.set_c(rng, system.c + rng.standard_normal(3 * n))  # every row's step off by a random amount
        roots = system.order[system.parent_pos < 0]
        flat = system.flat(rng, x)
        kept = flat.copy()
        assert bs.wildfire(flat, *system.pool(), system.parent, roots, np.inf) == len(roots)
        where = {int(v): i for i, v in enumerate(system.order)}
        expected = kept.copy()
        for v in roots:
            expected[scalar([v])] = system.row_solve(kept, where[int(v)])
        close(flat, expected)
        changed = np.flatnonzero(flat != kept)
        assert set(changed) <= set(scalar(roots))
        change = np.abs(system.solution() - x).reshape(-1, 3).max(1) if n else np.zeros(1)
        for tol in np.quantile(change, [0.01, 0.05, 0.2]):  # each row's change in the full solve: a partial descent
            flat, expected = kept.copy(), kept.copy()
            solved = wildfire_reference(system, expected, roots, tol)
            assert bs.wildfire(flat, *system.pool(), system.parent, roots, tol) == len(solved)
            close(flat, expected)
            untouched = np.setdiff1d(np.arange(3 * N + 3), scalar(system.order[solved]))
            np.testing.assert_array_equal(flat[untouched], kept[untouched])
            partial += len(roots) < len(solved) < n
    assert partial >= 2


def chain():
    """Poses 2 (root) <- 1 <- 0 and 3 <- 2 of 5 (4 outside the tree): delta_2 = (1, 2, 8),
    delta_1 = delta_2 / 2 + (0.5, 0, 0), delta_0 = delta_1 - (1, 1, 1), delta_3 = delta_2."""
    N = 5
    parent = np.array([1, 2, -1, 2, -1], np.int64)
    I3, const = np.eye(3), 3 * N + _A3
    rows = {2: (np.array([[1, 0, 0], [2, 0, 0], [8, 0, 0.0]]), const),
            1: (np.hstack([0.5 * I3, [[0.5, 0, 0], [0, 0, 0], [0, 0, 0]]]), np.r_[6 + _A3, const]),
            0: (np.hstack([I3, -np.ones((3, 1)), np.zeros((3, 2))]), np.r_[3 + _A3, const]),
            3: (np.hstack([I3, np.zeros((3, 3))]), np.r_[6 + _A3, const])}  # fmt: skip
    pool = bs.BackRows(np.arange(N))
    for v, (Kk, at) in rows.items():
        pool.set_row(v, Kk, at)
    flat = np.zeros(3 * N + 3)
    flat[3 * N] = 1.0
    return flat, (pool.K, pool.at, pool.off, pool.width), parent


@pytest.mark.parametrize(
    "tol, solved",
    [(np.inf, [2]), (8.0, [2]), (7.999, [2, 1, 3]), (4.0, [2, 1, 3]), (3.999, [2, 1, 3, 0]), (0.0, [2, 1, 3, 0])],
)
def test_wildfire_on_a_fixed_tree(tol, solved):
    """From 0, row 2 moves by 8, rows 1 and 3 by 4 and 8, row 0 by 3: a row that moves by exactly tol stops."""
    flat, pool, parent = chain()
    assert bs.wildfire(flat, *pool, parent, np.array([2]), tol) == len(solved)
    full = {2: [1, 2, 8], 1: [1, 1, 4], 0: [0, 0, 3], 3: [1, 2, 8], 4: [0, 0, 0]}
    for v in range(5):
        np.testing.assert_array_equal(flat[3 * v : 3 * v + 3], full[v] if v in solved else [0, 0, 0])
    assert bs.wildfire(flat, *pool, parent, np.zeros(0, np.int64), 0.0) == 0


def test_solve_in_order_on_the_fixed_tree():
    flat, pool, _ = chain()
    bs.solve_in_order(flat, *pool, np.array([2, 3, 1, 0]))
    np.testing.assert_array_equal(flat, [0, 0, 3, 1, 1, 4, 1, 2, 8, 1, 2, 8, 0, 0, 0, 1, 0, 0])


class SmallRows(bs.BackRows):
    initial_capacity = 8


@pytest.mark.parametrize("seed", range(4))
def test_back_rows_keep_every_live_row_through_compaction_and_growth(seed):
    """Rows stored, stored again, dropped from the tree (rank -1), one and several at a time, in a pool of 8
    entries: every live row reads back bit for bit as last stored, and solving gives what a fresh pool gives."""
    rng = np.random.default_rng(seed)
    N = 40
    rank = np.full(N, -1, np.int64)
    rows, stored = SmallRows(rank), {}
    compactions, capacity = 0, len(rows.at)
    for step in range(300):
        K_before = rows.K
        if step % 7 == 3:  # several rows at once, as store_block does
            vs = rng.choice(N, int(rng.integers(1, 6)), replace=False)
            widths = 3 * rng.integers(1, 5, len(vs))
            starts = np.r_[0, np.cumsum(widths)]
            K, at = rng.standard_normal((starts[-1], 3)), rng.integers(0, 3 * N + 3, starts[-1])
            rank[vs] = step
            rows.set_rows(vs, K, at, starts)
            for k, v in enumerate(vs.tolist()):
                stored[v] = (K[starts[k] : starts[k + 1]].T, at[starts[k] : starts[k + 1]])
        else:
            v = int(rng.integers(N))
            w = 3 * int(rng.integers(1, 5))
            Kk, at = rng.standard_normal((3, w)), rng.integers(0, 3 * N + 3, w)
            rank[v] = step
            rows.set_row(v, Kk, at)
            stored[v] = (Kk.copy(), at.copy())
        if step % 5 == 0:  # a row leaves the tree
            v = int(rng.choice(list(stored)))
            rank[v] = -1
            del stored[v]
        compactions += rows.K is not K_before
        capacity = max(capacity, len(rows.at))
        assert rows.K.shape == (len(rows.at), 3) and rows.used <= len(rows.at)
        for v, (Kk, at) in stored.items():
            K_v, at_v = rows.row(v)
            np.testing.assert_array_equal(K_v, Kk)
            np.testing.assert_array_equal(at_v, at)
    assert compactions >= 5 and capacity > SmallRows.initial_capacity
    live = np.array(sorted(stored), np.int64)
    fresh = bs.BackRows(rank)
    for v in live.tolist():
        fresh.set_row(v, *stored[v])
    flat = rng.standard_normal(3 * N + 3)
    a, b = flat.copy(), flat.copy()
    bs.solve_in_order(a, rows.K, rows.at, rows.off, rows.width, live)
    bs.solve_in_order(b, fresh.K, fresh.at, fresh.off, fresh.width, live)
    np.testing.assert_array_equal(a, b)


def test_back_rows_compaction_drops_dead_rows_only():
    """A pool of 8 holding a live and a dead row of 3: a third row compacts it to the live one, grown to 12."""
    rank = np.array([0, -1, 0], np.int64)
    rows = SmallRows(rank)
    rows.set_row(0, np.ones((3, 3)), np.array([0, 1, 2]))
    rows.set_row(1, 2 * np.ones((3, 3)), np.array([3, 4, 5]))
    assert rows.used == 6 and len(rows.at) == 8
    rows.set_row(2, 3 * np.ones((3, 3)), np.array([6, 7, 8]))  # 9 > 8: compacted to row 0, then room for 3
    assert rows.off[0] == 0 and rows.off[2] == 3 and rows.used == 6
    assert len(rows.at) == max(2 * (3 + 3), 8)
    np.testing.assert_array_equal(rows.row(0)[0], np.ones((3, 3)))
    np.testing.assert_array_equal(rows.row(2)[1], [6, 7, 8])


# ---------------------------------------------------------------------------------------------------------------
# factor_tree: clique_entries, a FactorTree driven directly
# ---------------------------------------------------------------------------------------------------------------


def clique_entries_reference(values, sizes):
    """The NumPy clique_entries the kernel replaced."""
    square = sizes * sizes
    seg = np.repeat(np.arange(len(sizes)), square)  # the group of each pair
    local = np.arange(len(seg)) - np.repeat(np.cumsum(square) - square, square)
    base = np.repeat(np.cumsum(sizes) - sizes, square)
    return values[base + local // sizes[seg]], values[base + local % sizes[seg]]


@pytest.mark.parametrize("seed", range(5))
def test_clique_entries_equal_the_numpy_code(seed):
    rng = np.random.default_rng(seed)
    for groups in (0, 1, 2, 7, 60):
        for high in (1, 4, 12):
            sizes = rng.integers(0, high, groups)  # empty groups among them
            values = rng.integers(-5, 1000, sizes.sum())
            rows, cols = ft.clique_entries(values, sizes)
            rows0, cols0 = clique_entries_reference(values, sizes)
            assert rows.dtype == cols.dtype == np.int64
            np.testing.assert_array_equal(rows, rows0)
            np.testing.assert_array_equal(cols, cols0)
            r32, c32 = ft.clique_entries(values.astype(np.int32).tolist(), sizes.astype(np.int32))
            np.testing.assert_array_equal(r32, rows0)
            np.testing.assert_array_equal(c32, cols0)


def test_clique_entries_on_a_fixed_case():
    rows, cols = ft.clique_entries(np.array([7, 8, 9, 4]), np.array([1, 0, 2, 1]))
    np.testing.assert_array_equal(rows, [7, 8, 8, 9, 9, 4])
    np.testing.assert_array_equal(cols, [7, 8, 9, 8, 9, 4])


def random_tree_problem(rng, N, loops, later):
    """A chain of N poses with a prior on pose 0 and ``loops`` random loop edges, then ``later`` more edges."""
    pairs = [(-1, 0)] + [(k, k + 1) for k in range(N - 1)]
    pairs += [tuple(rng.choice(N, 2, replace=False)) for _ in range(loops + later)]
    M = len(pairs)
    tree = ft.FactorTree(N, M)
    tree.ends[:] = [(a, b) if rng.random() < 0.5 else (b, a) for a, b in pairs]
    for k in range(M):
        J = rng.standard_normal((3, 6))
        tree.H[k] = J.T @ J
        tree.b[k] = rng.standard_normal(6)
    return tree, M - later


def normal_equations(tree, edges):
    """The assembled H, b of ``edges`` (anchored ends dropped), by pose id."""
    N = len(tree.rank)
    H, b = assemble_front(np.arange(N), tree.ends, tree.H, tree.b, edges, [])
    return H, b


@pytest.mark.parametrize("factor", [None, dt.factor_top], ids=["row by row", "dense tops"])
@pytest.mark.parametrize("seed", range(3))
def test_a_factor_tree_solves_the_batch_system_before_and_after_a_partial_update(seed, factor):
    """Every pose eliminated at once (random order), then new edges re-eliminating only the tops they reach
    (orphans passing up their update matrices, wildfire 0 below): R^T R = H and delta = H^-1 b throughout."""
    rng = np.random.default_rng(seed)
    N = 16
    tree, M0 = random_tree_problem(rng, N, 5, 3)
    first = np.arange(M0)
    orphans = tree.reeliminate(rng.permutation(N), first, factor)
    assert orphans == []
    tree.back_substitute(tree.top_order, orphans, 0.0)
    edges = list(first)
    n_orphans = 0
    for k in [None, *range(M0, len(tree.ends))]:
        if k is not None:
            top = tree.top(tree.ends[k].tolist())
            order = tree.order_top(top, np.array([k]), np.zeros(0, np.int64))
            orphans = tree.reeliminate(order, np.array([k]), factor)
            tree.back_substitute(tree.top_order, orphans, 0.0)
            edges.append(k)
            n_orphans += len(orphans)
        H, b = normal_equations(tree, np.array(edges))
        nodes, R = tree.dense_R()
        sc = scalar(nodes)
        close(R.T @ R, H[np.ix_(sc, sc)])
        close(tree.delta.reshape(-1), np.linalg.solve(H, b))
        close(tree.solve_all(store=False).reshape(-1), np.linalg.solve(H, b))
    assert n_orphans > 0


# ---------------------------------------------------------------------------------------------------------------
# incremental: the relinearization check
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_past_threshold_equals_the_numpy_test(seed):
    """The poses in the tree with a delta component past its threshold, as the per-component NumPy test finds them."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 60))
    delta = rng.normal(scale=0.1, size=(n, 3))
    rank = np.where(rng.random(n) < 0.7, rng.integers(0, 100, n), -1).astype(np.int64)
    threshold = np.array([0.1, 0.1, 0.05])
    delta[: n // 4] = threshold * np.sign(rng.normal(size=(n // 4, 3)))  # exactly at the threshold: not past it
    expected = np.flatnonzero((rank >= 0) & (np.abs(delta) > threshold).any(axis=1))
    np.testing.assert_array_equal(inc._past_threshold(delta, rank, threshold), expected)
