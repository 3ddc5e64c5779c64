"""The PoseGraph container: poses, edges and their information matrices as arrays."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import se2

IntArray = NDArray[np.int64]
Array = NDArray[np.float64]


def _rows(a, row_shape: tuple[int, ...], name: str) -> Array:
    """A float copy of ``a`` shaped ``(K,) + row_shape``; one row without the leading axis is allowed."""
    arr = np.array(a, dtype=float)
    if arr.shape == row_shape:
        arr = arr[None]
    elif arr.size == 0:
        arr = arr.reshape((0,) + row_shape)
    if arr.shape[1:] != row_shape or arr.ndim != len(row_shape) + 1:
        want = ", ".join(["K"] + [str(d) for d in row_shape])
        raise ValueError(f"{name} must have shape ({want}), got {arr.shape}")
    return arr


def _indices(a, name: str) -> IntArray:
    """Integer edge ends, shape (M,); floats with a fractional part are refused, not truncated."""
    raw = np.asarray(a)
    if raw.ndim > 1:
        raise ValueError(f"edge index array {name!r} must be one-dimensional, got shape {raw.shape}")
    idx = np.atleast_1d(raw).astype(np.int64) if raw.size else np.zeros(0, np.int64)
    if raw.size and not np.array_equal(idx, np.atleast_1d(raw)):
        raise ValueError(f"edge index array {name!r} must hold integer row indices")
    return idx


@dataclass
class PoseGraph:
    """A 2D pose graph in array form.

    Attributes
    ----------
    poses : ndarray, shape (N, 3)
        Current estimate (the initial guess as read): rows ``[x, y, theta]``.
    i, j : ndarray of int, shape (M,)
        Edge ends as row indices into ``poses`` (not the file's vertex ids).
    z : ndarray, shape (M, 3)
        Measured relative pose of ``j`` in the frame of ``i``: ``[dx, dy, dtheta]``.
    info : ndarray, shape (M, 3, 3)
        Information matrices ``Omega_ij = Sigma_ij^-1`` (symmetric positive definite).
    vertex_ids : ndarray of int, shape (N,)
        The file's vertex id of each row of ``poses``.
    fixed : ndarray of int, shape (K,)
        Row indices of poses the file holds fixed (``FIX id`` lines); may be empty.
    name : str
        Where the graph came from (a file name, a dataset name or a generator).
    """

    poses: Array
    i: IntArray
    j: IntArray
    z: Array
    info: Array
    vertex_ids: IntArray = field(default=None)  # type: ignore[assignment]
    fixed: IntArray = field(default=None)  # type: ignore[assignment]
    name: str = ""

    def __post_init__(self) -> None:
        # Shapes are checked, not reshaped: reshape(-1, 3) would silently turn an (N, 2) array into rows.
        self.poses = _rows(self.poses, (3,), "poses")
        self.i = _indices(self.i, "i")
        self.j = _indices(self.j, "j")
        self.z = _rows(self.z, (3,), "z")
        self.info = _rows(self.info, (3, 3), "info")
        for name, a in (("z", self.z), ("info", self.info)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} contains NaN or inf (edge {int(np.argwhere(~np.isfinite(a))[0, 0])})")
        n, m = len(self.poses), len(self.i)
        if self.vertex_ids is None:
            self.vertex_ids = np.arange(n, dtype=np.int64)
        self.vertex_ids = np.asarray(self.vertex_ids, dtype=np.int64).reshape(-1)
        if self.fixed is None:
            self.fixed = np.zeros(0, dtype=np.int64)
        self.fixed = np.asarray(self.fixed, dtype=np.int64).reshape(-1)
        if not (len(self.j) == len(self.z) == len(self.info) == m):
            raise ValueError(
                f"edge arrays disagree in length: i {m}, j {len(self.j)}, z {len(self.z)}, info {len(self.info)}"
            )
        if len(self.vertex_ids) != n:
            raise ValueError(f"{len(self.vertex_ids)} vertex ids for {n} poses")
        for name, idx in (("i", self.i), ("j", self.j), ("fixed", self.fixed)):
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise ValueError(f"edge index array {name!r} points outside the {n} poses")
        loops = np.flatnonzero(self.i == self.j)
        if loops.size:
            k = int(loops[0])
            raise ValueError(f"edge {k} joins pose {int(self.i[k])} to itself ({loops.size} such edges)")

    @property
    def n_poses(self) -> int:
        """Number of poses N."""
        return len(self.poses)

    @property
    def n_edges(self) -> int:
        """Number of edges M."""
        return len(self.i)

    def index_of(self, vertex_id: int) -> int:
        """Row index of the file's vertex ``vertex_id``."""
        hits = np.flatnonzero(self.vertex_ids == vertex_id)
        if hits.size == 0:
            raise KeyError(f"no vertex with id {vertex_id}")
        return int(hits[0])

    def default_anchors(self, anchor: int | Sequence[int] | ArrayLike | None = None) -> IntArray:
        """The pose rows that fix the frame, shape (K,): ``anchor`` if given, else the file's FIX poses, else pose 0.

        Raises
        ------
        ValueError
            When a row is outside the graph's poses.
        """
        if anchor is None:
            rows = np.asarray(self.fixed, dtype=np.int64) if len(self.fixed) else np.zeros(1, np.int64)
        else:
            rows = np.atleast_1d(np.asarray(anchor)).astype(np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self.n_poses):
            raise ValueError(f"anchor {rows.tolist()} is outside the {self.n_poses} poses")
        return rows

    def checked_poses(self, poses: ArrayLike | None = None) -> Array:
        """An estimate of this graph's poses as a float array (N, 3); ``graph.poses`` when None.

        The one check of a pose array given with a graph (solvers, covariances, writers, peers).

        Raises
        ------
        ValueError
            When the shape is not (N, 3) or an entry is NaN or inf.
        """
        return se2.as_poses(self.poses if poses is None else poses, rows=True, n=self.n_poses)

    def with_poses(self, poses: ArrayLike) -> PoseGraph:
        """A copy of the graph whose estimate is ``poses`` (N, 3); edges shared, not copied."""
        return replace(self, poses=np.array(self.checked_poses(poses)))

    @property
    def is_loop_closure(self) -> NDArray[np.bool_]:
        """Boolean mask (M,) of the edges that are not odometry (odometry joins consecutive rows, i -> i+1)."""
        return np.abs(self.j - self.i) != 1

    def without_edges(self, edges: int | Sequence[int] | ArrayLike) -> PoseGraph:
        """A copy with some edges removed (e.g. a loop closure, to see what it buys).

        Parameters
        ----------
        edges : int, sequence of int or boolean mask (M,)
            Edges to drop (negative indices count from the end).
        """
        keep = np.ones(self.n_edges, dtype=bool)
        e = np.asarray(edges)
        if e.dtype == bool:
            if e.shape != (self.n_edges,):
                raise ValueError(f"edge mask must have shape ({self.n_edges},), got {e.shape}")
            keep &= ~e
        else:
            e = np.atleast_1d(e).astype(np.int64)
            if e.size and (e.min() < -self.n_edges or e.max() >= self.n_edges):
                raise ValueError(f"edges {e.tolist()[:5]} are outside the {self.n_edges} edges")
            keep[e] = False
        return PoseGraph(
            self.poses.copy(), self.i[keep], self.j[keep], self.z[keep], self.info[keep],
            self.vertex_ids.copy(), self.fixed.copy(), self.name,
        )

    def copy(self) -> PoseGraph:
        """A deep copy."""
        return PoseGraph(
            self.poses.copy(), self.i.copy(), self.j.copy(), self.z.copy(), self.info.copy(),
            self.vertex_ids.copy(), self.fixed.copy(), self.name,
        )

    def __repr__(self) -> str:
        return f"PoseGraph({self.name!r}, {self.n_poses} poses, {self.n_edges} edges, fixed={self.fixed.tolist()})"
