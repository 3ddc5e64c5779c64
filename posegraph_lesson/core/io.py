"""Read and write 2D pose-graph files: g2o, TORO, and plain ``x y theta`` pose lists.

Two text formats for SE(2) pose graphs are in use. Each line starts with a tag:

=============  ==========================================================  =======
tag            fields after the tag                                        format
=============  ==========================================================  =======
``VERTEX_SE2``  ``id x y theta``                                           g2o
``EDGE_SE2``    ``i j dx dy dtheta I11 I12 I13 I22 I23 I33``               g2o
``VERTEX2``     ``id x y theta``                                           TORO
``EDGE2``       ``i j dx dy dtheta I11 I12 I22 I33 I13 I23``               TORO
``FIX``         ``id [id ...]`` (poses held fixed)                         both
=============  ==========================================================  =======

The two edge tags list the upper triangle of the information matrix in *different orders*.
Reading a TORO edge in g2o order puts ``I33 = 0`` and makes every matrix singular, so each tag
is parsed by its own format, whatever the file is called.

:func:`read_graph` accepts what public files contain: blank lines, ``#`` comments, any
whitespace, CRLF, ``-0.000000``, angles outside ``(-pi, pi]`` (wrapped), edges from a later pose
to an earlier one (kept as written), several edges between one pair of poses (all kept) and
files with edges but no vertices (the initial guess is then composed along a spanning tree).
Anything else raises :class:`GraphFileError` (a ``ValueError``) whose message reads
``"<path>:<line>: <problem>"``.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from . import se2
from .file_records import (
    KNOWN_TAGS,
    UPPER_COLS,
    UPPER_ROWS,
    GraphFileError,
    GraphFileWarning,
    LineProblem,
    Records,
    parse_float,
)
from .graph import PoseGraph

__all__ = ["GraphFileError", "GraphFileWarning", "read_graph", "read_poses", "write_g2o"]

PathLike = str | os.PathLike[str]
Array = NDArray[np.float64]


def _read_lines(path: PathLike) -> list[str]:
    """The file's lines (any of LF, CRLF, CR endings), or a GraphFileError naming the file."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise GraphFileError(path, None, "no such file") from None
    except IsADirectoryError:
        raise GraphFileError(path, None, "is a directory, not a file") from None
    except OSError as exc:
        raise GraphFileError(path, None, f"cannot read the file ({exc.strerror or exc})") from None
    # NUL bytes decode fine as UTF-8 but only ever occur in binary files.
    nul = data.find(b"\0")
    if nul >= 0:
        raise GraphFileError(path, data.count(b"\n", 0, nul) + 1, "not a text file (it contains NUL bytes)")
    try:
        text = data.decode("utf-8-sig")  # -sig: tolerate a byte-order mark
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise GraphFileError(
            path, line, f"not a text file (byte 0x{data[exc.start]:02x} is not valid UTF-8)"
        ) from None
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    # Split on "\n" only: str.splitlines would also break at form feeds and other rare
    # characters and so disagree with an editor's line numbers.
    return text.split("\n")



def _data_lines(lines: list[str]) -> Iterator[tuple[int, str, list[str]]]:
    """``(line number, text before any # comment, its fields)`` of each line that holds fields."""
    for lineno, raw in enumerate(lines, 1):
        if "#" in raw:  # a comment runs to the end of the line
            raw = raw[: raw.index("#")]
        toks = raw.split()
        if toks:
            yield lineno, raw, toks


def read_graph(path: PathLike, *, skip_unknown: bool = False) -> PoseGraph:
    """Read a g2o or TORO SE(2) pose-graph file.

    Parameters
    ----------
    path : str or path-like
        The file. Its format is detected line by line from the tags, not from the name.
    skip_unknown : bool, default False
        Skip lines with an unknown tag (one :class:`GraphFileWarning` per tag, with a count)
        instead of raising.

    Returns
    -------
    PoseGraph
        ``poses`` (N, 3) ordered by vertex id ascending (``vertex_ids`` (N,) sorted);
        ``i``, ``j`` (M,) row indices in the file's edge order and direction; ``z`` (M, 3);
        ``info`` (M, 3, 3) symmetric positive definite; ``fixed`` (K,) row indices from
        ``FIX`` lines; ``name`` the file name. Angles are wrapped to (-pi, pi].
        If the file has edges but no vertices, the vertices are the ids seen in edges and
        ``poses`` is composed from the measurements along a breadth-first spanning tree
        from the smallest id, placed at the origin (each further disconnected piece also
        starts at the origin, with a :class:`GraphFileWarning`).

    Raises
    ------
    GraphFileError
        (a ``ValueError``) with message ``"<path>:<line>: <problem>"``: unknown tag, wrong
        field count, a non-number, NaN or inf, a non-integer id, a duplicate vertex id, an
        edge from a pose to itself or to an undeclared vertex, an information matrix that is
        not positive definite, a FIX of an undeclared vertex; ``"<path>: <problem>"`` for a
        missing or non-text file and for a file with no vertices and no edges.

    Examples
    --------
    >>> g = read_graph("ring.g2o")            # doctest: +SKIP
    >>> g.poses.shape, g.info.shape           # doctest: +SKIP
    ((434, 3), (459, 3, 3))
    """
    lines = _read_lines(path)
    records = Records()
    add_edge, add_vertex = records.add_edge, records.add_vertex  # bound once: called on every line
    unknown: dict[str, list[int]] = {}  # tag -> [count, first line]
    lineno = 0
    try:
        for lineno, raw, toks in _data_lines(lines):
            tag = toks[0]
            # Python's float() also takes '1_000' and non-ASCII digits; such lines take the strict path.
            strict = not raw.isascii() or raw.count("_") != tag.count("_")
            if tag == "EDGE_SE2" or tag == "EDGE2":
                add_edge(toks, strict, lineno)
            elif tag == "VERTEX_SE2" or tag == "VERTEX2":
                add_vertex(toks, strict, lineno)
            elif tag == "FIX":
                records.add_fix(toks, lineno)
            elif skip_unknown:
                unknown.setdefault(tag, [0, lineno])[0] += 1
            else:
                raise LineProblem(
                    f"unknown tag {tag!r} (known: {', '.join(KNOWN_TAGS)}; "
                    "read_graph(..., skip_unknown=True) skips such lines)"
                )
    except LineProblem as exc:
        raise GraphFileError(path, lineno, str(exc)) from None

    for tag, (count, first) in unknown.items():
        warnings.warn(
            f"{os.fspath(path)}:{first}: skipped {count} line{'s' if count > 1 else ''} "
            f"with unknown tag {tag!r}",
            GraphFileWarning,
            stacklevel=2,
        )
    if not records.v_ids and not records.e_i:
        raise GraphFileError(path, None, "no vertices and no edges (not a pose-graph file?)")
    return records.graph(path)


# --------------------------------------------------------------------------------------------
# Writing graphs, reading pose lists
# --------------------------------------------------------------------------------------------


def write_g2o(graph: PoseGraph, path: PathLike, poses: Array | None = None) -> Path:
    """Write a graph as a g2o file that :func:`read_graph` reads back exactly.

    Parameters
    ----------
    graph : PoseGraph
        Its ``vertex_ids``, edges, information matrices and ``fixed`` rows are written.
    path : str or path-like
        Output file (overwritten). LF line endings, ASCII.
    poses : ndarray, shape (N, 3), optional
        Estimate to write instead of ``graph.poses`` (e.g. an optimized solution).

    Returns
    -------
    pathlib.Path
        The written file.

    Notes
    -----
    Floats are written with ``repr`` (the shortest string that reads back to the same double),
    so a read-back is exact as long as the angles are already in (-pi, pi] (the reader wraps
    others). Only the upper triangle of each information matrix is written, in g2o order
    ``I11 I12 I13 I22 I23 I33``; FIX lines follow the vertices.
    """
    p = graph.checked_poses(poses)  # a g2o file cannot hold NaN or inf
    ids = graph.vertex_ids.tolist()
    out = [f"VERTEX_SE2 {v} {x!r} {y!r} {t!r}" for v, (x, y, t) in zip(ids, p.tolist(), strict=True)]
    out += [f"FIX {ids[r]}" for r in graph.fixed.tolist()]
    upper = graph.info[:, UPPER_ROWS, UPPER_COLS].tolist()
    for a, b, zz, u in zip(graph.i.tolist(), graph.j.tolist(), graph.z.tolist(), upper, strict=True):
        out.append(f"EDGE_SE2 {ids[a]} {ids[b]} " + " ".join(repr(v) for v in zz + u))
    path = Path(path)
    with open(path, "w", encoding="ascii", newline="\n") as f:  # newline: LF on every OS
        f.write("\n".join(out) + "\n")
    return path


def read_poses(path: PathLike) -> Array:
    """Read a plain pose list: one ``x y theta`` per line (no id; line order is vertex order).

    Blank lines and ``#`` comments are skipped. Angles are wrapped to (-pi, pi].

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    ndarray, shape (N, 3)

    Raises
    ------
    GraphFileError
        ``"<path>:<line>: <problem>"`` for a line without exactly three finite numbers, and
        ``"<path>: <problem>"`` for a missing, non-text or empty file.
    """
    vals: list[float] = []
    lineno = 0
    try:
        for lineno, _, toks in _data_lines(_read_lines(path)):  # noqa: B007 (used by the except)
            if len(toks) != 3:
                raise LineProblem(f"a pose line needs 3 fields (x y theta), got {len(toks)}")
            names = ("x", "y", "theta")
            vals.extend(parse_float(t, f"field {k + 1} ({names[k]})") for k, t in enumerate(toks))
    except LineProblem as exc:
        raise GraphFileError(path, lineno, str(exc)) from None
    if not vals:
        raise GraphFileError(path, None, "no poses (the file has no data lines)")
    poses = np.array(vals, dtype=float).reshape(-1, 3)
    poses[:, 2] = se2.wrap(poses[:, 2])
    return poses
