"""Spanning trees of a pose graph, and the poses composed from the measurements along one.

A tree fixes one path from the root to every pose; composing the measurements along it gives an
initial guess with zero residual on every tree edge (:func:`compose_along_tree`), and its unwrapped
headings resolve each loop closure's ``2 pi`` ambiguity (:func:`tree_headings`). The file reader
uses them for a file without vertices, :mod:`posegraph_lesson.optimize.initial` for its guesses.

Conventions: the *root* is the graph's first ``FIX`` pose, else row 0; an edge walked backwards
(from ``j`` to ``i``) contributes ``se2.inverse(z)``; neighbours are tried in file edge order, so
every tree is reproducible; a graph in several disconnected pieces gets one tree per piece.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import se2
from .graph import PoseGraph

__all__ = ["TREES", "SpanningTree", "compose_along_tree", "spanning_tree", "tree_headings"]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Trees accepted by :func:`spanning_tree`.
TREES = ("bfs", "dfs", "odometry")


@dataclass(frozen=True)
class SpanningTree:
    """A spanning forest of a pose graph: one tree per connected piece.

    Attributes
    ----------
    kind : str
        ``"bfs"``, ``"dfs"`` or ``"odometry"``.
    order : ndarray of int, shape (N,)
        Rows in visiting order; every row comes after its parent.
    parent : ndarray of int, shape (N,)
        Parent row of each row; ``-1`` for the roots.
    edge : ndarray of int, shape (N,)
        Index of the edge joining each row to its parent; ``-1`` for the roots.
    forward : ndarray of bool, shape (N,)
        True when that edge points from the parent to the row (``i = parent``, use ``z``), False
        when it is walked backwards (use ``se2.inverse(z)``).
    depth : ndarray of int, shape (N,)
        Number of tree edges between each row and its root.
    roots : ndarray of int, shape (K,)
        One root per connected piece, the first being the graph's root.
    """

    kind: str
    order: IntArray
    parent: IntArray
    edge: IntArray
    forward: NDArray[np.bool_]
    depth: IntArray
    roots: IntArray

    @property
    def n_pieces(self) -> int:
        """Number of connected pieces (trees)."""
        return len(self.roots)

    @property
    def tree_edges(self) -> IntArray:
        """Indices of the N - K edges in the tree (in visiting order)."""
        e = self.edge[self.order]
        return e[e >= 0]



def _root_of(graph: PoseGraph, root: int | None) -> int:
    """The root row: ``root`` if given, else the problem's default anchor (the first FIX pose, else 0)."""
    if root is None:
        return int(graph.default_anchors()[0])
    r = int(root)
    if not 0 <= r < graph.n_poses:
        raise ValueError(f"root {root} is outside the {graph.n_poses} poses")
    return r


def _adjacency(graph: PoseGraph) -> tuple[list[int], list[int], list[int], list[bool]]:
    """CSR adjacency as Python lists: for row a, entries start[a]:start[a+1] give (other, edge, forward).

    Each row's entries are in file edge order (a stable sort), which makes the trees reproducible.
    """
    n, m = graph.n_poses, graph.n_edges
    ends = np.concatenate([graph.i, graph.j])
    order = np.argsort(ends, kind="stable")
    start = np.concatenate([[0], np.cumsum(np.bincount(ends, minlength=n))]).tolist()
    other = np.concatenate([graph.j, graph.i])[order].tolist()
    edge = np.concatenate([np.arange(m), np.arange(m)])[order].tolist()
    forward = np.concatenate([np.ones(m, bool), np.zeros(m, bool)])[order].tolist()
    return start, other, edge, forward


def _odometry_links(graph: PoseGraph) -> tuple[IntArray, NDArray[np.bool_]]:
    """For each k in 0..N-2, the first edge (file order) between rows k and k+1, and its direction."""
    n = graph.n_poses
    lo, hi = np.minimum(graph.i, graph.j), np.maximum(graph.i, graph.j)
    cand = np.flatnonzero(hi - lo == 1)
    link = np.full(max(n - 1, 0), -1, dtype=np.int64)
    # Reversed assignment: for repeated k the earliest edge is written last and wins.
    link[lo[cand][::-1]] = cand[::-1]
    missing = np.flatnonzero(link < 0)
    if missing.size:
        k = int(missing[0])
        ids = graph.vertex_ids
        more = f" ({missing.size} links are missing)" if missing.size > 1 else ""
        raise ValueError(
            f"the odometry chain is broken: no edge between rows {k} and {k + 1} (vertex ids {int(ids[k])} "
            f"and {int(ids[k + 1])}){more}; use init='spanning_tree' (or tree='bfs'), which composes along "
            f"a spanning tree of the whole graph"
        )
    return link, graph.i[link] == np.arange(n - 1)


def spanning_tree(graph: PoseGraph, *, tree: str = "bfs", root: int | None = None) -> SpanningTree:
    """A spanning forest of ``graph`` from its root.

    Parameters
    ----------
    graph : PoseGraph
    tree : {"bfs", "dfs", "odometry"}
        ``"bfs"``: breadth-first (every pose is reached by a path with the fewest edges, the
        choice that keeps accumulated heading error small); ``"dfs"``: depth-first (long paths);
        ``"odometry"``: the chain of edges between consecutive rows, walked forwards and backwards
        from the root (``ValueError`` if a link is missing).
    root : int, optional
        Row of the root; default the first ``FIX`` pose, else row 0.

    Returns
    -------
    SpanningTree
    """
    if tree not in TREES:
        raise ValueError(f"unknown tree {tree!r}; choose from {', '.join(TREES)}")
    n = graph.n_poses
    r0 = _root_of(graph, root)
    walk = _Walk([-1] * n, [-1] * n, [True] * n, [0] * n, [], [])
    if tree == "odometry":
        _odometry_walk(graph, r0, walk)
    else:
        adjacency = _adjacency(graph)
        seen = [False] * n
        # Root candidates: the graph's root, then remaining FIX poses, then rows in ascending order.
        for cand in [r0, *graph.fixed.tolist(), *range(n)]:
            if seen[cand]:
                continue
            walk.roots.append(cand)
            seen[cand] = True
            walk.order.append(cand)
            (_breadth_first if tree == "bfs" else _depth_first)(cand, adjacency, seen, walk)
    return SpanningTree(
        tree,
        np.array(walk.order, dtype=np.int64),
        np.array(walk.parent, dtype=np.int64),
        np.array(walk.edge, dtype=np.int64),
        np.array(walk.fwd, dtype=bool),
        np.array(walk.depth, dtype=np.int64),
        np.array(walk.roots, dtype=np.int64),
    )


@dataclass
class _Walk:
    """The tree being built, as Python lists (per-row appends and writes are much faster than on arrays)."""

    parent: list[int]
    edge: list[int]
    fwd: list[bool]
    depth: list[int]
    order: list[int]
    roots: list[int]

    def attach(self, b: int, a: int, edge: int, forward: bool) -> None:
        """Row ``b`` joins the tree as a child of ``a`` through ``edge``."""
        self.parent[b], self.edge[b], self.fwd[b], self.depth[b] = a, edge, forward, self.depth[a] + 1
        self.order.append(b)


def _odometry_walk(graph: PoseGraph, r0: int, walk: _Walk) -> None:
    """The chain of consecutive rows: forwards from the root to the last row, backwards from it to row 0."""
    link, forward = _odometry_links(graph)
    walk.roots.append(r0)
    walk.order.append(r0)
    for k in range(r0 + 1, graph.n_poses):
        walk.attach(k, k - 1, int(link[k - 1]), bool(forward[k - 1]))
    for k in range(r0 - 1, -1, -1):
        walk.attach(k, k + 1, int(link[k]), not bool(forward[k]))


def _breadth_first(root: int, adjacency: tuple[list[int], list[int], list[int], list[bool]], seen: list[bool],
                   walk: _Walk) -> None:
    """Attach every row reachable from ``root`` (already in ``walk.order``), nearest first."""
    start, other, edge_of, forward_of = adjacency
    order = walk.order
    q = len(order) - 1  # `order` doubles as the queue
    while q < len(order):
        a = order[q]
        q += 1
        for k in range(start[a], start[a + 1]):
            b = other[k]
            if not seen[b]:
                seen[b] = True
                walk.attach(b, a, edge_of[k], forward_of[k])


def _depth_first(root: int, adjacency: tuple[list[int], list[int], list[int], list[bool]], seen: list[bool],
                 walk: _Walk) -> None:
    """Attach every row reachable from ``root``, deepest first (iterative: (row, next adjacency entry))."""
    start, other, edge_of, forward_of = adjacency
    stack = [[root, start[root]]]
    while stack:
        top = stack[-1]
        a, k = top
        while k < start[a + 1] and seen[other[k]]:
            k += 1
        if k == start[a + 1]:
            stack.pop()
            continue
        top[1] = k + 1
        b = other[k]
        seen[b] = True
        walk.attach(b, a, edge_of[k], forward_of[k])
        stack.append([b, start[b]])


def compose_along_tree(graph: PoseGraph, tree: SpanningTree) -> Array:
    """Poses (N, 3) composed from the measurements along ``tree``: zero residual on every tree edge.

    Each root keeps ``graph.poses[root]`` (bit for bit when its heading is in (-pi, pi]); every
    other row is ``compose(pose[parent], d)`` with ``d = z`` on a forward edge and
    ``d = se2.inverse(z)`` on a backward one. Headings are wrapped to (-pi, pi]. The result may
    hold inf for absurdly large measurements (callers check).
    """
    with np.errstate(all="ignore"):  # huge (finite) measurements must not warn; callers check
        z_back = se2.inverse(graph.z)
    zf, zb = graph.z.tolist(), z_back.tolist()
    parent, edge, fwd = tree.parent.tolist(), tree.edge.tolist(), tree.forward.tolist()
    poses = graph.poses.tolist()
    for b in tree.order.tolist():
        a = parent[b]
        if a < 0:
            continue
        x, y, th = poses[a]
        c, s = math.cos(th), math.sin(th)
        dx, dy, dth = zf[edge[b]] if fwd[b] else zb[edge[b]]
        # se2.compose(poses[a], d), written out for scalars (a NumPy call per pose is slow); the
        # headings are wrapped once at the end (cos and sin do not need them in range).
        poses[b] = [x + c * dx - s * dy, y + s * dx + c * dy, th + dth]
    out = np.array(poses, dtype=float).reshape(graph.n_poses, 3)
    out[:, 2] = se2.wrap(out[:, 2])  # in-range headings (a root's) are kept bit for bit
    return out


def tree_headings(graph: PoseGraph, tree: SpanningTree) -> Array:
    """Headings (N,) summed along ``tree`` *without* wrapping: the root's heading plus the signed
    ``dtheta`` of every tree edge on the path. They differ from :func:`compose_along_tree`'s headings
    by multiples of ``2 pi`` only, and are what :func:`unwrap_edge_angles` needs."""
    theta = graph.poses[:, 2].copy()
    sign = np.where(tree.forward, 1.0, -1.0)
    dth = np.zeros(graph.n_poses)
    has = tree.edge >= 0
    dth[has] = sign[has] * graph.z[tree.edge[has], 2]
    th, par = theta.tolist(), tree.parent.tolist()
    d = dth.tolist()
    for b in tree.order.tolist():
        if par[b] >= 0:
            th[b] = th[par[b]] + d[b]
    return np.array(th)
