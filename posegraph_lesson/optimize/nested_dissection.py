"""A fill-reducing ordering of H by METIS's nested dissection, computed on the graph of the poses.

Used by :class:`posegraph_lesson.optimize.linalg.CholmodSolver` on large maps when the optional package
``pymetis`` is installed (:func:`posegraph_lesson.optimize.linalg.metis_available`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

__all__ = ["block_nested_dissection", "import_metis"]


def import_metis():
    """The module ``pymetis``, or None when it is not installed."""
    try:
        import pymetis
    except ImportError:
        return None
    return pymetis



def block_nested_dissection(U: sp.csc_matrix, block: int = 3) -> NDArray[np.int64] | None:
    """A nested-dissection ordering of H's unknowns from METIS, computed on H's graph of ``block`` x ``block`` blocks.

    Parameters
    ----------
    U : csc_matrix, shape (n, n)
        The upper triangle of H.
    block : int
        Unknowns per pose. The ordering keeps each pose's unknowns together: METIS orders the pose
        graph (n / block nodes, one per block column), and each pose's unknowns follow in turn.

    Returns
    -------
    ndarray of int64, shape (n,), or None
        The elimination order (a permutation of 0..n-1), or None when the package ``pymetis`` is
        missing or H is not made of full ``block`` x ``block`` blocks.
    """
    metis = import_metis()
    n = U.shape[0]
    if metis is None or n % block or n < 2 * block:
        return None
    S = sp.csc_matrix((np.ones(U.nnz), U.indices, U.indptr), shape=U.shape)
    S = (S + S.T).tocsc()
    B = S[::block, ::block]  # block rows/columns: one unknown of each pose
    if B.nnz * block * block != S.nnz:  # not full blocks (some pose pair couples only some unknowns)
        return None
    B = B.tocsr()
    B.setdiag(0)
    B.eliminate_zeros()
    if hasattr(metis, "CSRAdjacency"):  # pymetis >= 2025.2 (xadj/adjncy keywords deprecated)
        order, _ = metis.nested_dissection(metis.CSRAdjacency(B.indptr, B.indices))
    else:
        order, _ = metis.nested_dissection(xadj=B.indptr, adjncy=B.indices)
    poses = np.asarray(order, dtype=np.int64)
    return (block * poses[:, None] + np.arange(block)).reshape(-1)
