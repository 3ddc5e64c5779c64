"""Initial guesses for pose-graph optimization, behind one interface: :func:`initial_guess`.

Gauss-Newton and Levenberg-Marquardt only find the minimum of the basin they start in (lesson,
section 4). Five guesses, by name:

``"file"``
    The poses as read (for the public maps: odometry composed by whoever wrote the file).
``"odometry"``
    Compose the edges between consecutive rows, ``k -> k+1``, from the root (the lesson's
    "integrate odometry"). A broken chain (no edge between rows ``k`` and ``k+1``) is a
    ``ValueError`` naming the missing link; ``"spanning_tree"`` works on such graphs.
``"spanning_tree"``
    Compose the edges along a spanning tree of the graph (breadth-first by default) from the
    root: works when the odometry chain is broken or the file has no vertices.
``"orientation_first"``
    Carlone et al., "A fast and accurate approximation for planar pose graph optimization"
    (IJRR 2014): first all headings by linear least squares on the edge angles, with the
    ``2 pi`` ambiguity of each edge resolved along a spanning tree; then all positions by linear
    least squares given those headings (the lesson's error is affine in the positions once the
    headings are fixed).
``"chordal"``
    Rotation synchronization on the unit circle: each heading a unit vector, all of them by one
    linear least-squares solve of the relaxed problem (the connection Laplacian), projected back
    to unit length; then the positions as for ``"orientation_first"``. No ``2 pi`` unwrapping
    and no spanning tree, so heading drift along a tree path cannot give an edge the wrong turn
    count (Carlone et al., "Initialization techniques for 3D SLAM", ICRA 2015, in the plane).

Conventions shared by all builders:

* The *root* of the graph is its first ``FIX`` pose, else row 0; it keeps its pose as read
  (``graph.poses[root]``; the origin for a file without vertices), so an anchored solver holds it
  where the file put it. Further ``FIX`` poses in the same piece are placed like any other pose
  (the solvers then anchor them where the guess put them).
* The trees are :mod:`posegraph_lesson.core.trees`' (``initial.spanning_tree`` and its companions are those).
* An edge walked backwards (from ``j`` to ``i``) contributes ``se2.inverse(z)``.
* Neighbours are tried in file edge order, so every tree is reproducible.
* A graph in several disconnected pieces gets one tree per piece, each from its own root (a
  remaining ``FIX`` pose, else the piece's smallest row), with an :class:`InitialGuessWarning`.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..core import se2
from ..core.graph import PoseGraph
from ..core.trees import TREES, SpanningTree, compose_along_tree, spanning_tree, tree_headings
from . import linalg

__all__ = [
    "INITS",
    "TREES",
    "InitialGuessWarning",
    "SpanningTree",
    "chordal",
    "chordal_headings",
    "compose_along_tree",
    "estimate_headings",
    "estimate_positions",
    "heading_weights",
    "initial_guess",
    "orientation_first",
    "spanning_tree",
    "tree_headings",
    "unwrap_edge_angles",
]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Names accepted by :func:`initial_guess` (and the solvers' ``init=``, the CLI's ``--init``).
INITS = ("file", "odometry", "spanning_tree", "orientation_first", "chordal")

_TWO_PI = 2.0 * math.pi


class InitialGuessWarning(UserWarning):
    """Something an initial-guess builder worked around (a graph in several disconnected pieces)."""


# --------------------------------------------------------------------------------------------
# Orientation first (Carlone et al., IJRR 2014)
# --------------------------------------------------------------------------------------------


def unwrap_edge_angles(graph: PoseGraph, theta_tree: Array) -> IntArray:
    """The integer ``k_ij`` (M,) that resolves each edge's ``2 pi`` ambiguity from tree headings.

    ``k_ij = round((theta_j - theta_i - dtheta_ij) / (2 pi))`` with the unwrapped tree headings
    (:func:`tree_headings`), so that ``theta_j - theta_i = dtheta_ij + 2 pi k_ij`` up to noise.
    Tree edges get ``k = 0`` exactly; a loop closure gets the number of turns its tree path winds.
    """
    t = np.asarray(theta_tree, dtype=float)
    return np.rint((t[graph.j] - t[graph.i] - graph.z[:, 2]) / _TWO_PI).astype(np.int64)


def heading_weights(graph: PoseGraph) -> Array:
    """Weight (M,) of each edge's angle measurement in the heading least squares.

    ``w_ij = 1 / Sigma_33 = Omega_33 - Omega_3t Omega_tt^-1 Omega_t3`` (the Schur complement): the
    information of ``dtheta`` alone, with the translation part of the measurement marginalized out,
    which is the right weight when only the angles are used. The bare entry ``Omega_33`` is the
    information of ``dtheta`` *given* the translation error, and overstates it when the two are
    correlated; on files with ``I13 = I23 = 0`` (all the public maps) both are the same.
    """
    info = graph.info
    cross = info[:, :2, 2]
    return info[:, 2, 2] - np.einsum("mi,mi->m", cross, np.linalg.solve(info[:, :2, :2], cross[..., None])[..., 0])


def _solve_anchored(
    H: sp.spmatrix, rhs: Array, fixed_values: Array, fixed_mask: NDArray[np.bool_], linear_solver: str = "auto"
) -> Array:
    """Solve the SPD system ``H x = rhs`` with the entries ``fixed_mask`` held at ``fixed_values``."""
    x = np.where(fixed_mask, fixed_values, 0.0)
    free = np.flatnonzero(~fixed_mask)
    if free.size == 0:
        return x
    H = sp.csc_matrix(H)
    Hff = H[free][:, free]
    b = rhs[free] - H[free][:, np.flatnonzero(fixed_mask)] @ x[fixed_mask]
    solver = linalg.make_solver(linear_solver)
    try:
        solver.factor(Hff)
        x[free] = solver.solve(b)
    except linalg.SingularSystemError as exc:
        raise ValueError(f"the linear initialization is singular ({exc})") from None
    return x


def estimate_headings(graph: PoseGraph, tree: SpanningTree) -> Array:
    """Headings (N,) by weighted linear least squares on the edge angles (step 1 of Carlone et al.).

    Minimises ``sum w_ij (theta_j - theta_i - dtheta_ij - 2 pi k_ij)^2`` over the headings, the
    roots held at ``graph.poses[root, 2]``, with ``k_ij`` from :func:`unwrap_edge_angles` along
    ``tree`` and ``w_ij`` from :func:`heading_weights`. The normal matrix is the graph's weighted
    Laplacian (sparse; one solve). Returned unwrapped (the positions need only cos and sin).
    """
    theta_tree = tree_headings(graph, tree)
    k = unwrap_edge_angles(graph, theta_tree)
    d = graph.z[:, 2] + _TWO_PI * k
    w = heading_weights(graph)
    n, m = graph.n_poses, graph.n_edges
    rows = np.repeat(np.arange(m), 2)
    cols = np.stack([graph.i, graph.j], 1).ravel()
    A = sp.csr_matrix((np.tile([-1.0, 1.0], m), (rows, cols)), shape=(m, n))  # (A theta)_ij = th_j - th_i
    H = (A.T @ sp.diags(w) @ A).tocsc()
    fixed = np.zeros(n, bool)
    fixed[tree.roots] = True
    return _solve_anchored(H, A.T @ (w * d), theta_tree, fixed)


def _block_normal_matrix(graph: PoseGraph, Bii: Array, Bjj: Array, Bij: Array) -> sp.csc_matrix:
    """Sum over the edges of 2x2 blocks, (2N, 2N) sparse: Bii at (i, i), Bjj at (j, j), Bij at (i, j) and (j, i)^T."""
    n = graph.n_poses
    ii, jj = 2 * graph.i[:, None] + np.arange(2), 2 * graph.j[:, None] + np.arange(2)
    r_idx, c_idx, vals = [], [], []
    for p, q, B in ((ii, ii, Bii), (jj, jj, Bjj), (ii, jj, Bij), (jj, ii, np.swapaxes(Bij, 1, 2))):
        r_idx.append(np.broadcast_to(p[:, :, None], B.shape).ravel())
        c_idx.append(np.broadcast_to(q[:, None, :], B.shape).ravel())
        vals.append(np.asarray(B).ravel())
    return sp.csc_matrix((np.concatenate(vals), (np.concatenate(r_idx), np.concatenate(c_idx))), shape=(2 * n, 2 * n))


def estimate_positions(graph: PoseGraph, headings: Array, *, anchors: IntArray | None = None) -> Array:
    """Poses (N, 3): the given headings and the positions that minimise F for them (step 2).

    With the headings fixed, the lesson's translation error
    ``e_t = R(dtheta)^T (R(theta_i)^T (t_j - t_i) - t_z)`` is affine in the positions, and the
    angle error ``e_th`` is a constant, so ``F`` is a quadratic in the positions: one sparse
    linear solve gives its exact minimiser. Written in the world frame each edge is
    ``t_j - t_i - R(theta_i) c_ij`` with weight ``Q_ij = R(theta_i) R(dtheta) Omega_tt R(dtheta)^T R(theta_i)^T``,
    where ``c_ij = t_z - R(dtheta) Omega_tt^-1 Omega_t3 e_th`` (the shift is zero when ``Omega``
    has no translation-angle coupling).

    Parameters
    ----------
    graph : PoseGraph
    headings : array_like, shape (N,)
    anchors : array of int, optional
        Rows whose positions are held at ``graph.poses[anchors, :2]``; default: the roots of the
        breadth-first spanning forest (the first ``FIX`` pose, else row 0, and one per further piece).

    Returns
    -------
    ndarray, shape (N, 3)
        Headings wrapped to (-pi, pi] (those already inside unchanged).
    """
    th = np.asarray(headings, dtype=float).reshape(-1)
    n = graph.n_poses
    if th.shape != (n,):
        raise ValueError(f"headings must have shape ({n},), got {th.shape}")
    if anchors is None:
        anchors = spanning_tree(graph).roots
    anchors = np.atleast_1d(np.asarray(anchors, dtype=np.int64))
    i, j, z, info = graph.i, graph.j, graph.z, graph.info
    Ri, Rz = se2.rot(th[i]), se2.rot(z[:, 2])
    e_th = se2.wrap(th[j] - th[i] - z[:, 2])
    Ott = info[:, :2, :2]
    shift = np.linalg.solve(Ott, (info[:, :2, 2] * e_th[:, None])[..., None])[..., 0]
    c = z[:, :2] - np.einsum("mab,mb->ma", Rz, shift)
    G = Ri @ Rz  # world frame <- measurement frame
    Q = G @ Ott @ np.swapaxes(G, 1, 2)  # (M, 2, 2)
    b = np.einsum("mab,mb->ma", Ri, c)  # t_j - t_i should equal b
    Qb = np.einsum("mab,mb->ma", Q, b)
    # Block Laplacian: +Q on (i,i) and (j,j), -Q on (i,j) and (j,i); rhs -Qb at i, +Qb at j.
    H = _block_normal_matrix(graph, Q, Q, -Q)
    ii, jj = 2 * i[:, None] + np.arange(2), 2 * j[:, None] + np.arange(2)
    rhs = np.zeros(2 * n)
    np.add.at(rhs, ii.ravel(), -Qb.ravel())
    np.add.at(rhs, jj.ravel(), Qb.ravel())
    fixed = np.zeros((n, 2), bool)
    fixed[anchors] = True
    t = _solve_anchored(H, rhs, graph.poses[:, :2].ravel(), fixed.ravel())
    return np.column_stack([t.reshape(n, 2), se2.wrap(th)])


def orientation_first(graph: PoseGraph, *, tree: str = "bfs", root: int | None = None) -> Array:
    """The orientation-first linear initialization of Carlone et al. (IJRR 2014), poses (N, 3).

    1. a spanning tree (``tree``), and the unwrapped headings along it;
    2. each edge's ``2 pi`` ambiguity ``k_ij`` from those headings (:func:`unwrap_edge_angles`);
    3. all headings by weighted linear least squares (:func:`estimate_headings`);
    4. all positions by weighted linear least squares given the headings (:func:`estimate_positions`).

    The tree matters only through step 2: heading error accumulates along a tree path, and a
    loop closure whose path has drifted by more than ``pi`` gets the wrong ``k``. A breadth-first
    tree keeps the paths short (notebook 09 compares it with the odometry chain on m3500a);
    :func:`chordal` needs no tree at all.
    """
    t = spanning_tree(graph, tree=tree, root=root)
    _warn_pieces(graph, t)
    return estimate_positions(graph, estimate_headings(graph, t), anchors=t.roots)


def chordal_headings(graph: PoseGraph, *, roots: IntArray | None = None) -> Array:
    """Headings (N,) by rotation synchronization on the unit circle (a chordal relaxation).

    Each heading is a unit vector ``r_k = (cos theta_k, sin theta_k)`` (a unit complex number), and
    each edge asks ``r_j = R(dtheta_ij) r_i``. The relaxed problem drops ``|r_k| = 1`` and minimises
    ``sum w_ij ||r_j - R(dtheta_ij) r_i||^2`` (``w_ij`` from :func:`heading_weights`), a linear
    least-squares problem whose normal matrix is the graph's connection Laplacian (2x2 blocks:
    ``w I`` on the diagonal, ``-w R^T`` off it); the roots hold ``r = (cos, sin)`` of their
    headings. One sparse solve, then ``theta_k = atan2(r_k)``: no ``2 pi`` ambiguity to resolve and
    no spanning tree. On consistent (noise-free) measurements it recovers the headings exactly.

    Parameters
    ----------
    graph : PoseGraph
    roots : array of int, optional
        Rows that keep their heading (``graph.poses[roots, 2]``); default the roots of the
        breadth-first spanning forest (the first ``FIX`` pose, else row 0, and one per further piece).

    Returns
    -------
    ndarray, shape (N,)
        In (-pi, pi]; a root's heading as given (wrapped).
    """
    roots = spanning_tree(graph).roots if roots is None else np.atleast_1d(np.asarray(roots, dtype=np.int64))
    w = heading_weights(graph)[:, None, None]
    R = se2.rot(graph.z[:, 2])
    eye = np.broadcast_to(np.eye(2), R.shape)
    H = _block_normal_matrix(graph, w * eye, w * eye, -w * np.swapaxes(R, 1, 2))
    n = graph.n_poses
    th0 = graph.poses[:, 2]
    fixed = np.zeros((n, 2), bool)
    fixed[roots] = True
    r = _solve_anchored(H, np.zeros(2 * n), np.column_stack([np.cos(th0), np.sin(th0)]).ravel(), fixed.ravel())
    r = r.reshape(n, 2)
    th = np.arctan2(r[:, 1], r[:, 0])
    th[roots] = se2.wrap(th0[roots])  # exactly as given, not through cos and sin
    return th


def chordal(graph: PoseGraph, *, root: int | None = None) -> Array:
    """The chordal initial guess, poses (N, 3): :func:`chordal_headings`, then the positions that
    minimise F for them (:func:`estimate_positions`), both anchored at the spanning forest's roots."""
    t = spanning_tree(graph, root=root)
    _warn_pieces(graph, t)
    return estimate_positions(graph, chordal_headings(graph, roots=t.roots), anchors=t.roots)


def _warn_pieces(graph: PoseGraph, tree: SpanningTree) -> None:
    if tree.n_pieces > 1:
        firsts = ", ".join(str(int(r)) for r in tree.roots[1:6]) + (", ..." if tree.n_pieces > 6 else "")
        warnings.warn(
            f"{graph.name or 'the graph'}: the edges form {tree.n_pieces} disconnected pieces; each piece's "
            f"initial guess starts from its own root, which keeps its pose as given (pieces after the "
            f"first start at rows {firsts})",
            InitialGuessWarning,
            stacklevel=3,
        )


def initial_guess(graph: PoseGraph, init: str = "file", *, tree: str = "bfs", root: int | None = None) -> Array:
    """An initial guess (N, 3) by name; the one entry point the solvers and the CLI use.

    Parameters
    ----------
    graph : PoseGraph
    init : {"file", "odometry", "spanning_tree", "orientation_first", "chordal"}
        See the module docstring.
    tree : {"bfs", "dfs", "odometry"}
        The tree ``"spanning_tree"`` composes along and ``"orientation_first"`` unwraps the angles
        along (ignored by ``"file"`` and ``"odometry"``).
    root : int, optional
        The root row (default the first ``FIX`` pose, else row 0); it keeps ``graph.poses[root]``.

    Returns
    -------
    ndarray, shape (N, 3)
        A new array; headings in (-pi, pi].

    Raises
    ------
    ValueError
        An unknown name or tree, a broken odometry chain (``"odometry"``), or a guess that
        overflows (absurdly large measurements).
    """
    if init not in INITS:
        raise ValueError(f"unknown initial guess {init!r}; choose from {', '.join(INITS)}")
    if tree not in TREES:
        raise ValueError(f"unknown tree {tree!r}; choose from {', '.join(TREES)}")
    if init == "file":
        x = graph.poses.copy()
    elif init == "orientation_first":
        x = orientation_first(graph, tree=tree, root=root)
    elif init == "chordal":
        x = chordal(graph, root=root)
    else:
        t = spanning_tree(graph, tree="odometry" if init == "odometry" else tree, root=root)
        _warn_pieces(graph, t)
        x = compose_along_tree(graph, t)
    if not np.isfinite(x).all():
        raise ValueError(f"the {init!r} initial guess is not finite (huge measurements overflow)")
    return x
