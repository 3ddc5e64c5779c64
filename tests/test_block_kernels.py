"""Tests of posegraph_lesson.analysis.block_kernels, the compiled loops of a factored block.

Oracles: the NumPy implementations the kernels replaced (kept here as they were), on random forests and on the
blocks of smoothers run on random graphs (rebuilds, dense tops with orphans below them, priors and a kernel),
the multifrontal update matrices of the per-row path, and empty inputs.
"""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_lesson import incremental as inc
from posegraph_lesson import synthetic, tree_rebuild
from posegraph_lesson.analysis import block_kernels as bk
from posegraph_lesson.analysis import factor_block as fb

_A3 = np.arange(3)


def postorder_oracle(parent):
    n = len(parent)
    kids = [[] for _ in range(n)]
    for v, p in enumerate(parent.tolist()):
        if p >= 0:
            kids[p].append(v)
    out = []
    for root in np.flatnonzero(parent < 0).tolist():
        stack = [(root, 0)]
        while stack:
            v, i = stack.pop()
            if i < len(kids[v]):
                stack.append((v, i + 1))
                stack.append((kids[v][i], 0))
            else:
                out.append(v)
    return np.asarray(out, np.int64)


def first_descendants_oracle(parent):
    n = len(parent)
    size = np.ones(n, np.int64)
    for k, p in enumerate(parent.tolist()):
        if p >= 0:
            size[p] += size[k]
    return np.arange(n) - size + 1


def update_matrix_oracle(block, tree, o):
    """Block.update_matrix as it was in NumPy (column index, scatter of the rows, bincount of the rest)."""
    n = len(block.parent)
    by = np.argsort(block.cols, kind="stable")
    ptr = np.searchsorted(block.cols[by], np.arange(n + 1))
    row_of = np.repeat(np.arange(n), np.diff(block.ip))
    p = int(block.pos[o])
    lo = int(block.first[p])
    sep_pos = block.pos[tree.struct[o][1:]]
    m3 = 3 * len(sep_pos)
    w = np.full(n + 1, -1, np.int64)
    w[sep_pos] = np.arange(len(sep_pos))
    starts, lens = ptr[sep_pos], ptr[sep_pos + 1] - ptr[sep_pos]
    entries = by[np.repeat(starts - np.cumsum(lens) + lens, lens) + np.arange(lens.sum())]
    rows = row_of[entries]
    keep = (rows >= lo) & (rows <= p)
    entries, rows = entries[keep], rows[keep]
    used, row = np.unique(rows, return_inverse=True)
    X = np.zeros((len(used), 3, len(sep_pos), 3))
    X[row, :, w[block.cols[entries]], :] = block.data[entries]
    X = X.reshape(3 * len(used), m3)
    U = -(X.T @ X)
    u = -(X.T @ block.c.reshape(-1, 3)[used].reshape(-1))
    a, b = np.searchsorted(block.lo, [lo, p + 1])
    for t in range(a, b):
        if block.hi[t] > p:
            k, j, s = block.edge_ids[t], block.hi_end[t], 3 * w[block.hi[t]]
            U[s : s + 3, s : s + 3] += tree.H[k][3 * j : 3 * j + 3, 3 * j : 3 * j + 3]
            u[s : s + 3] += tree.b[k][3 * j : 3 * j + 3]
    orph = block.orphans
    w3 = (3 * w[:, None] + _A3).reshape(-1)
    a, b = np.searchsorted(orph.owner, [lo, p + 1])
    for r, col, val in zip(w3[orph.r[a:b]], w3[orph.col[a:b]], orph.val[a:b], strict=True):
        if r >= 0 and col >= 0:
            U[r, col] += val
    a, b = np.searchsorted(orph.vowner, [lo, p + 1])
    for r, val in zip(w3[orph.vr[a:b]], orph.vval[a:b], strict=True):
        if r >= 0:
            u[r] += val
    return U, u


def random_forest(rng, n, later_parents):
    """A random forest on n nodes; with ``later_parents`` every parent index is larger (an elimination tree)."""
    parent = np.full(n, -1, np.int64)
    for v in range(n):
        if later_parents and v < n - 1 and rng.random() < 0.9:
            parent[v] = rng.integers(v + 1, min(n, v + 1 + rng.integers(1, 6)))
    if not later_parents:  # a random tree shape under a random labelling
        perm = rng.permutation(n)
        for k in range(1, n):
            if rng.random() < 0.9:
                parent[perm[k]] = perm[rng.integers(0, k)]
    return parent


@pytest.mark.parametrize("later_parents", [True, False])
@pytest.mark.parametrize("seed", range(6))
def test_postorder_and_first_descendants_equal_the_python_loops(seed, later_parents):
    rng = np.random.default_rng(seed)
    for n in (1, 2, 7, 50, 400):
        parent = random_forest(rng, n, later_parents)
        post = fb.postorder(parent)
        assert post.dtype == np.int64 and np.array_equal(post, postorder_oracle(parent))
        assert np.array_equal(fb.postorder(parent.astype(np.int32)), post)
        inverse = np.empty(n, np.int64)
        inverse[post] = np.arange(n)
        in_post = np.where(parent[post] >= 0, inverse[np.maximum(parent[post], 0)], -1)  # parents at positions
        assert np.all((in_post > np.arange(n)) | (in_post < 0))
        assert np.array_equal(fb.first_descendants(in_post), first_descendants_oracle(in_post))


def test_a_deep_chain_and_empty_input():
    chain = np.r_[np.arange(1, 100_000), -1].astype(np.int64)  # deeper than any recursion limit
    assert np.array_equal(fb.postorder(chain), np.arange(100_000))
    assert np.array_equal(fb.first_descendants(chain), np.zeros(100_000, np.int64))
    z = np.zeros(0, np.int64)
    assert fb.postorder(z).shape == (0,) and fb.first_descendants(z).shape == (0,)
    ptr, kids = bk.children_lists(z)
    assert np.array_equal(ptr, [0]) and kids.shape == (0,)
    by, ptr, row_of = bk.column_index(np.zeros(1, np.int64), z, 0)
    assert by.shape == row_of.shape == (0,) and np.array_equal(ptr, [0])
    no_edges, none = (z, z, z, z), fb.Orphans.none()
    orphans = (none.owner, none.r, none.col, none.val, none.vowner, none.vr, none.vval)
    data, c = np.zeros((1, 3, 3)), np.zeros(3)
    data[0] = np.eye(3)
    by, ptr, row_of = bk.column_index(np.array([0, 1]), np.array([0]), 1)
    U, u = bk.update_matrix(0, 0, z, by, ptr, row_of, data, c, no_edges, np.zeros((0, 6, 6)), np.zeros((0, 6)),
                            orphans)  # a root: nothing to pass up
    assert U.shape == (0, 0) and u.shape == (0,)


def smoother(seed, source):
    graph = synthetic.random_graph(np.random.default_rng(seed), n=45, loops=14)[0]
    options = {"gauge": "prior", "kernel": "huber"} if "priors" in source else {}
    s = inc.IncrementalSmoother(graph, relinearize_threshold=0.05, relinearize_skip=2, dense_from=3,
                                rebuild_fraction=np.inf, **options)
    s.run()
    if source == "rebuild":
        tree_rebuild.rebuild(s.tree, s.tree.nodes, np.array(s.edges), s.tree.nodes[-1:])
    return s


@pytest.mark.parametrize("source", ["rebuild", "dense tops", "dense tops with priors and a kernel"])
@pytest.mark.parametrize("seed", [3, 4, 5])
def test_update_matrices_equal_the_numpy_implementation(seed, source):
    """Every row of every block still in the tree (after a rebuild, the root too: an empty separator)."""
    s = smoother(seed, source)
    tree = s.tree
    rows = [v for v in tree.nodes.tolist() if tree.block[v] is not None]
    assert len(rows) > 10
    assert source != "rebuild" or any(len(tree.struct[v]) == 1 for v in rows)
    with_orphans = 0
    for v in rows:
        U, u = tree.block[v].update_matrix(tree, v)
        U0, u0 = update_matrix_oracle(tree.block[v], tree, v)
        scale = max(1.0, np.abs(U0).max(initial=0))
        np.testing.assert_allclose(U, U0, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(u, u0, rtol=0, atol=1e-12 * scale)
        with_orphans += len(tree.block[v].orphans.owner) > 0
    assert (with_orphans > 0) == (source != "rebuild")
