"""The PoseGraph container: poses, edges and their information matrices as arrays."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

IntArray = NDArray[np.int64]
Array = NDArray[np.float64]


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
        self.poses = np.array(self.poses, dtype=float).reshape(-1, 3)
        self.i = np.asarray(self.i, dtype=np.int64).reshape(-1)
        self.j = np.asarray(self.j, dtype=np.int64).reshape(-1)
        self.z = np.array(self.z, dtype=float).reshape(-1, 3)
        self.info = np.array(self.info, dtype=float).reshape(-1, 3, 3)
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

    def with_poses(self, poses: Array) -> PoseGraph:
        """A copy of the graph whose estimate is ``poses`` (N, 3); edges shared, not copied."""
        p = np.array(poses, dtype=float)
        if p.shape != self.poses.shape:
            raise ValueError(f"poses must have shape {self.poses.shape}, got {p.shape}")
        return replace(self, poses=p)

    def copy(self) -> PoseGraph:
        """A deep copy."""
        return PoseGraph(
            self.poses.copy(), self.i.copy(), self.j.copy(), self.z.copy(), self.info.copy(),
            self.vertex_ids.copy(), self.fixed.copy(), self.name,
        )

    def __repr__(self) -> str:
        return f"PoseGraph({self.name!r}, {self.n_poses} poses, {self.n_edges} edges, fixed={self.fixed.tolist()})"
