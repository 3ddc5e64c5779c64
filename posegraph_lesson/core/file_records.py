"""What the lines of a g2o or TORO file hold: strict field parsing, the records, their checks, the errors.

:func:`posegraph_lesson.core.io.read_graph` feeds each tagged line to :class:`Records`, which checks the fields
(naming the bad one in a :class:`LineProblem`) and, at the end, builds the :class:`PoseGraph`, raising a
:class:`GraphFileError` that names the file and line of the first reference or matrix it cannot accept.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from . import se2, trees
from .graph import PoseGraph

__all__ = ["GraphFileError", "GraphFileWarning", "KNOWN_TAGS", "LineProblem", "Records", "parse_float"]

PathLike = str | os.PathLike[str]
Array = NDArray[np.float64]

_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1

# Names of the fields after each tag, used both for the field count and for error messages.
_FIELDS: dict[str, tuple[str, ...]] = {
    "VERTEX_SE2": ("id", "x", "y", "theta"),
    "VERTEX2": ("id", "x", "y", "theta"),
    "EDGE_SE2": ("i", "j", "dx", "dy", "dtheta", "I11", "I12", "I13", "I22", "I23", "I33"),
    "EDGE2": ("i", "j", "dx", "dy", "dtheta", "I11", "I12", "I22", "I33", "I13", "I23"),
}
KNOWN_TAGS = ("VERTEX_SE2", "EDGE_SE2", "VERTEX2", "EDGE2", "FIX")
# Position of each canonical entry (I11, I12, I13, I22, I23, I33) among a TORO edge's six values.
_TORO_TO_CANONICAL = (0, 1, 4, 2, 5, 3)
# Row/column of the canonical upper-triangle entries (I11, I12, I13, I22, I23, I33).
UPPER_ROWS = np.array([0, 0, 0, 1, 1, 2])
UPPER_COLS = np.array([0, 1, 2, 1, 2, 2])


class GraphFileError(ValueError):
    """A file that is not a readable pose graph (or pose list).

    The message is ``"<path>:<line>: <problem>"``, or ``"<path>: <problem>"`` when the
    problem is not on one line (a missing file, an empty graph).

    Attributes
    ----------
    path : str
        The file as given to the reader.
    line : int or None
        1-based line number of the offending line, if there is one.
    problem : str
        What is wrong, without the location.
    """

    def __init__(self, path: PathLike, line: int | None, problem: str) -> None:
        self.path = os.fspath(path)
        self.line = line
        self.problem = problem
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):  # keep the exception picklable (pytest-xdist, multiprocessing)
        return (type(self), (self.path, self.line, self.problem))


class GraphFileWarning(UserWarning):
    """Something in a graph file that the reader worked around (skipped tags, disconnected pieces)."""


class LineProblem(Exception):
    """Raised by the line parsers; :func:`read_graph` adds the path and line number."""


def _parse_id(tok: str, what: str) -> int:
    """A vertex id: a decimal integer that fits in int64."""
    if tok.isdigit() and tok.isascii() and len(tok) < 19:  # fast path: plain non-negative ids
        return int(tok)
    body = tok[1:] if tok[:1] in "+-" else tok
    if body.isascii() and body.isdigit():
        value = int(tok)
        if _INT64_MIN <= value <= _INT64_MAX:
            return value
        raise LineProblem(f"{what} {tok!r} is out of range for a 64-bit integer")
    try:
        parse_float(tok, what)
    except LineProblem:
        raise LineProblem(f"{what} is not a number: {tok!r}") from None
    raise LineProblem(f"{what} must be an integer, got {tok!r}")


def parse_float(tok: str, what: str) -> float:
    """Strict float parsing: ASCII, no underscores (Python's float accepts '1_0' and other digits)."""
    if not tok.isascii() or "_" in tok:
        raise LineProblem(f"{what} is not a number: {tok!r}")
    try:
        value = float(tok)
    except ValueError:
        raise LineProblem(f"{what} is not a number: {tok!r}") from None
    if not math.isfinite(value):
        raise LineProblem(f"{what} is {tok!r}; NaN and infinite values are not allowed")
    return value


def _slow_fields(toks: list[str], tag: str) -> tuple[list[int], list[float]]:
    """Ids and floats of a VERTEX/EDGE line, checked field by field to name the bad one.

    The line loop tries plain ``int``/``float`` first and comes here only when that fails or the
    line holds characters that Python's parsers accept but a C reader would not.
    """
    names = _FIELDS[tag]
    n_ids = 1 if tag.startswith("VERTEX") else 2
    labels = ["vertex id"] if n_ids == 1 else ["vertex id i", "vertex id j"]
    ids = [_parse_id(toks[k], f"{tag} field {k} ({labels[k - 1]})") for k in range(1, n_ids + 1)]
    vals = [parse_float(toks[k], f"{tag} field {k} ({names[k - 1]})") for k in range(n_ids + 1, len(toks))]
    return ids, vals


@dataclass
class Records:
    """What the lines of a graph file hold, gathered in lists (appending Python floats is much faster than
    growing arrays), and turned into a :class:`PoseGraph` at the end by :meth:`graph`."""

    v_ids: list[int] = field(default_factory=list)
    v_vals: list[float] = field(default_factory=list)  # x, y, theta per vertex, flattened
    v_first_line: dict[int, int] = field(default_factory=dict)  # id -> line of its VERTEX line
    e_i: list[int] = field(default_factory=list)
    e_j: list[int] = field(default_factory=list)
    e_z: list[float] = field(default_factory=list)  # dx, dy, dtheta per edge, flattened
    e_info: list[float] = field(default_factory=list)  # I11 I12 I13 I22 I23 I33 per edge (g2o order), flattened
    e_line: list[int] = field(default_factory=list)
    fix_ids: list[int] = field(default_factory=list)
    fix_line: list[int] = field(default_factory=list)

    def add_edge(self, toks: list[str], strict: bool, lineno: int) -> None:
        """An EDGE_SE2 / EDGE2 line, its information matrix stored in g2o order."""
        tag = toks[0]
        if len(toks) != 12:
            raise LineProblem(f"{tag} needs 11 fields after the tag, got {len(toks) - 1}")
        try:  # fast path; _slow_fields names the bad field when this fails
            a, b = int(toks[1]), int(toks[2])
            vals = [float(t) for t in toks[3:]]
            # (a 19+ character id may not fit in int64: the slow path checks the range)
            good = not strict and len(toks[1]) < 19 and len(toks[2]) < 19
            good = good and all(map(math.isfinite, vals))
        except ValueError:
            good = False
        if not good:
            (a, b), vals = _slow_fields(toks, tag)
        if a == b:
            raise LineProblem(f"{tag} from vertex {a} to itself")
        self.e_i.append(a)
        self.e_j.append(b)
        self.e_z.extend(vals[:3])
        if tag == "EDGE2":
            t = vals[3:]
            self.e_info.extend([t[k] for k in _TORO_TO_CANONICAL])
        else:
            self.e_info.extend(vals[3:])
        self.e_line.append(lineno)

    def add_vertex(self, toks: list[str], strict: bool, lineno: int) -> None:
        """A VERTEX_SE2 / VERTEX2 line; a second line with the same id is refused."""
        tag = toks[0]
        if len(toks) != 5:
            raise LineProblem(f"{tag} needs 4 fields after the tag, got {len(toks) - 1}")
        try:
            vid = int(toks[1])
            vals = [float(toks[2]), float(toks[3]), float(toks[4])]
            good = not strict and len(toks[1]) < 19 and all(map(math.isfinite, vals))
        except ValueError:
            good = False
        if not good:
            (vid,), vals = _slow_fields(toks, tag)
        first = self.v_first_line.setdefault(vid, lineno)
        if first != lineno:
            raise LineProblem(f"duplicate vertex id {vid} (first declared on line {first})")
        self.v_ids.append(vid)
        self.v_vals.extend(vals)

    def add_fix(self, toks: list[str], lineno: int) -> None:
        """A FIX line: one or more vertex ids."""
        if len(toks) < 2:
            raise LineProblem("FIX needs at least 1 vertex id after the tag, got 0")
        for k, tok in enumerate(toks[1:], 1):
            self.fix_ids.append(_parse_id(tok, f"FIX field {k} (vertex id)"))
            self.fix_line.append(lineno)

    def graph(self, path: PathLike) -> PoseGraph:
        """The PoseGraph of the records: vertices sorted by id, angles wrapped, every reference checked."""
        ei = np.array(self.e_i, dtype=np.int64)
        ej = np.array(self.e_j, dtype=np.int64)
        z = np.array(self.e_z, dtype=float).reshape(-1, 3)
        z[:, 2] = se2.wrap(z[:, 2])
        info = _info_matrices(np.array(self.e_info, dtype=float).reshape(-1, 6))
        _check_positive_definite(info, self.e_line, path)
        if self.v_ids:
            ids = np.array(self.v_ids, dtype=np.int64)
            order = np.argsort(ids, kind="stable")
            vertex_ids = ids[order]
            poses = np.array(self.v_vals, dtype=float).reshape(-1, 3)[order]
            poses[:, 2] = se2.wrap(poses[:, 2])
            missing = "edge refers to vertex {}, which no VERTEX line declares"
            ri = _rows_of(vertex_ids, ei, self.e_line, path, missing)
            rj = _rows_of(vertex_ids, ej, self.e_line, path, missing)
            fix_problem = "FIX of vertex {}, which the file never declares"
        else:
            vertex_ids = np.unique(np.concatenate([ei, ej]))
            ri = np.searchsorted(vertex_ids, ei)
            rj = np.searchsorted(vertex_ids, ej)
            poses = _spanning_tree_guess(len(vertex_ids), ri, rj, z, vertex_ids, path)
            fix_problem = "FIX of vertex {}, which the file never declares (no VERTEX lines, and no edge uses it)"
        fix = np.array(self.fix_ids, dtype=np.int64)
        fixed = np.unique(_rows_of(vertex_ids, fix, self.fix_line, path, fix_problem))
        return PoseGraph(poses, ri, rj, z, info, vertex_ids, fixed, name=Path(path).name)


def _info_matrices(upper: Array) -> Array:
    """Symmetric (M, 3, 3) matrices from (M, 6) upper triangles ``I11 I12 I13 I22 I23 I33``."""
    info = np.zeros((len(upper), 3, 3))
    info[:, UPPER_ROWS, UPPER_COLS] = upper
    info[:, UPPER_COLS, UPPER_ROWS] = upper
    return info


def _check_positive_definite(info: Array, e_line: list[int], path: PathLike) -> None:
    """Raise a GraphFileError at the first edge whose information matrix has no Cholesky factor."""
    if len(info) == 0:
        return
    try:
        L = np.linalg.cholesky(info)  # batched: one LAPACK call for all edges
        ok = np.isfinite(L).all(axis=(1, 2))  # huge entries can overflow without an error
    except np.linalg.LinAlgError:
        ok = np.ones(len(info), dtype=bool)
        for k, m in enumerate(info):  # error path only: find which matrix failed
            try:
                ok[k] = np.isfinite(np.linalg.cholesky(m)).all()
            except np.linalg.LinAlgError:
                ok[k] = False
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        with np.errstate(all="ignore"):
            eig = np.linalg.eigvalsh(info[k]) if np.isfinite(info[k]).all() else None
        detail = "" if eig is None else f" (eigenvalues {', '.join(f'{e:.6g}' for e in eig)})"
        # I33 == 0 is what a TORO edge (I11 I12 I22 I33 I13 I23) read in g2o order looks like.
        hint = (
            "; if the file is in TORO order (I11 I12 I22 I33 I13 I23) its edges must be tagged EDGE2"
            if info[k, 2, 2] == 0
            else ""
        )
        raise GraphFileError(path, e_line[k], f"information matrix is not positive definite{detail}{hint}")


def _rows_of(
    sorted_ids: NDArray[np.int64], ids: NDArray[np.int64], lines: list[int], path: PathLike, problem: str
) -> NDArray[np.int64]:
    """Row index of each id in ``sorted_ids``; a GraphFileError at the first id not there."""
    if len(ids) == 0:
        return np.zeros(0, dtype=np.int64)
    rows = np.searchsorted(sorted_ids, ids)
    found = rows < len(sorted_ids)
    found[found] = sorted_ids[rows[found]] == ids[found]
    if not found.all():
        k = int(np.flatnonzero(~found)[0])
        raise GraphFileError(path, lines[k], problem.format(int(ids[k])))
    return rows.astype(np.int64)


def _spanning_tree_guess(
    n: int,
    ri: NDArray[np.int64],
    rj: NDArray[np.int64],
    z: Array,
    vertex_ids: NDArray[np.int64],
    path: PathLike,
) -> Array:
    """Initial poses (n, 3) composed along breadth-first spanning trees of the edges.

    Row 0 (the smallest id) sits at the origin; each further disconnected piece starts at the
    origin from its smallest row. The composition is :func:`posegraph_lesson.core.trees.spanning_tree`
    and :func:`~posegraph_lesson.core.trees.compose_along_tree` (the one place it is written); this
    wrapper adds the file's name to the warning and to the overflow error.
    """
    # Unit information: only the edge ends and measurements matter for a tree composition.
    skeleton = PoseGraph(np.zeros((n, 3)), ri, rj, z, np.broadcast_to(np.eye(3), (len(ri), 3, 3)), vertex_ids)
    tree = trees.spanning_tree(skeleton, tree="bfs", root=0)
    if tree.n_pieces > 1:
        roots = tree.roots
        firsts = ", ".join(str(int(vertex_ids[r])) for r in roots[1:6]) + (", ..." if len(roots) > 6 else "")
        warnings.warn(
            f"{os.fspath(path)}: the file has no VERTEX lines and its edges form {len(roots)} "
            f"disconnected pieces; each piece's initial guess starts at the origin "
            f"(pieces after the first start at vertex ids {firsts})",
            GraphFileWarning,
            stacklevel=3,
        )
    out = trees.compose_along_tree(skeleton, tree)
    if not np.isfinite(out).all():
        raise GraphFileError(path, None, "the initial guess composed from the edges overflows (huge values)")
    return out
