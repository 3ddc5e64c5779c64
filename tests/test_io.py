"""Tests of posegraph_lesson.core.io: the real maps, every quirk a reader must cope with, every error.

The real-map tests read the shared folder named by POSEGRAPH_LESSON_DATA (the Makefile sets it)
and are skipped when it is missing; everything else uses small files in tmp_path.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from posegraph_lesson import datasets, se2
from posegraph_lesson.core.graph import PoseGraph
from posegraph_lesson.core.io import GraphFileError, GraphFileWarning, read_graph, read_poses, write_g2o

_ENV = os.environ.get("POSEGRAPH_LESSON_DATA")
DATA_DIR = Path(_ENV) if _ENV and Path(_ENV).is_dir() else None
SKIP_REASON = (
    "real maps not found: set POSEGRAPH_LESSON_DATA to the shared datasets folder "
    "(`make pytest` does) to run the real-file tests"
)

# N (VERTEX lines) and M (EDGE lines) from the data folder's README table.
README_COUNTS = {
    "intel": (1228, 1483),
    "m3500": (3500, 5453),
    "m3500a": (3500, 5453),
    "csail": (1045, 1172),
    "fr079": (989, 1217),
    "city10000": (10000, 20687),
    "ring": (434, 459),
    "ring_groundtruth": (434, 459),
}


def real_file(name: str) -> Path:
    """Path of a real map in the shared folder, or skip the test."""
    file = None if DATA_DIR is None else DATA_DIR / datasets.info(name).filename
    if file is None or not file.is_file():
        pytest.skip(SKIP_REASON)
    return file


@pytest.fixture
def shared_data(monkeypatch, tmp_path):
    """datasets.load reads the shared folder; a tmp cache guarantees nothing is downloaded there."""
    if DATA_DIR is None:
        pytest.skip(SKIP_REASON)
    monkeypatch.setenv("POSEGRAPH_LESSON_DATA", str(DATA_DIR))
    monkeypatch.setenv("POSEGRAPH_LESSON_CACHE", str(tmp_path / "cache"))


def write(tmp_path: Path, content: str | bytes, name: str = "g.g2o") -> Path:
    """Write ``content`` byte for byte (no newline translation) and return the path."""
    p = tmp_path / name
    p.write_bytes(content.encode() if isinstance(content, str) else content)
    return p


def assert_valid(g: PoseGraph) -> None:
    """The invariants every graph from read_graph satisfies."""
    n, m = g.n_poses, g.n_edges
    assert n >= 1
    assert g.poses.shape == (n, 3) and g.z.shape == (m, 3) and g.info.shape == (m, 3, 3)
    assert np.isfinite(g.poses).all() and np.isfinite(g.z).all() and np.isfinite(g.info).all()
    for angles in (g.poses[:, 2], g.z[:, 2]):
        assert ((angles > -np.pi) & (angles <= np.pi)).all()
    assert (np.diff(g.vertex_ids) > 0).all()  # sorted, unique
    assert (g.i != g.j).all()
    assert ((g.i >= 0) & (g.i < n) & (g.j >= 0) & (g.j < n)).all()
    np.testing.assert_array_equal(g.info, np.swapaxes(g.info, 1, 2))
    if m:
        np.linalg.cholesky(g.info)  # positive definite
    assert (np.diff(g.fixed) > 0).all() and ((g.fixed >= 0) & (g.fixed < n)).all()


def assert_same_graph(a: PoseGraph, b: PoseGraph) -> None:
    """Exact equality of all arrays (not the name)."""
    for field in ("poses", "i", "j", "z", "info", "vertex_ids", "fixed"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def assert_error(path: Path, line: int | None, *fragments: str, **kwargs) -> GraphFileError:
    """read_graph raises a ValueError ``"<path>:<line>: ..."`` containing every fragment."""
    with pytest.raises(ValueError) as info:
        read_graph(path, **kwargs)
    err = info.value
    assert isinstance(err, GraphFileError)
    msg = str(err)
    prefix = f"{path}: " if line is None else f"{path}:{line}: "
    assert msg.startswith(prefix), msg
    assert err.line == line
    for fragment in fragments:
        assert fragment in msg, msg
    return err


# --------------------------------------------------------------------------------------------
# The real maps
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(README_COUNTS))
def test_real_map_counts_and_invariants(shared_data, name):
    g = datasets.load(name)
    assert g.name == name
    assert (g.n_poses, g.n_edges) == README_COUNTS[name]
    np.testing.assert_array_equal(g.vertex_ids, np.arange(g.n_poses))  # every file has ids 0..N-1
    assert g.fixed.size == 0
    assert_valid(g)


def test_every_shared_file_is_read(shared_data):
    # Every data file in the folder is covered by the registry and reads cleanly.
    names = {e.filename: n for n, e in datasets.REGISTRY.items()}
    files = sorted(p.name for p in DATA_DIR.iterdir() if p.suffix in {".g2o", ".graph", ".dat"})
    assert files and set(files) <= set(names), files
    for f in files:
        if f.endswith(".dat"):
            assert read_poses(DATA_DIR / f).shape == (3500, 3)
        else:
            assert_valid(datasets.load(names[f]))


def test_toro_files_use_toro_order(shared_data):
    csail = datasets.load("csail")
    assert (csail.info[:, 2, 2] > 0).all()  # g2o order would put I23 = 0 here: all singular
    assert (csail.info[:, 0, 2] == 0).all() and (csail.info[:, 1, 2] == 0).all()
    assert np.count_nonzero(csail.info[:, 0, 1]) == 1169
    # First EDGE2 line: 0 1 0.082760 0.003050 0.284020 123.488234 -2144.807885 58242.575768 6065.357771 0 0
    np.testing.assert_array_equal(csail.z[0], [0.082760, 0.003050, 0.284020])
    np.testing.assert_array_equal(
        csail.info[0], [[123.488234, -2144.807885, 0], [-2144.807885, 58242.575768, 0], [0, 0, 6065.357771]]
    )
    fr079 = datasets.load("fr079")
    assert (fr079.info[:, 2, 2] > 0).all() and (fr079.info[:, 0, 1] != 0).all()


def test_toro_line_read_in_g2o_order_is_singular(tmp_path):
    # The same numbers under the g2o tag: I33 lands on the TORO I23 = 0.
    line = (
        "0 1 0.082760 0.003050 0.284020 123.488234 -2144.807885 58242.575768 6065.357771 0.000000 0.000000\n"
    )
    p = write(tmp_path, "EDGE_SE2 " + line)
    assert_error(p, 1, "information matrix is not positive definite", "EDGE2")
    assert read_graph(write(tmp_path, "EDGE2 " + line, "t.graph")).info[0, 2, 2] == 6065.357771


def test_intel_information_is_ill_conditioned(shared_data):
    g = datasets.load("intel")
    assert (g.info[:, 0, 1] != 0).all() and (g.info[:, :2, 2] == 0).all()
    eig = np.linalg.eigvalsh(g.info)
    assert 10 < eig.min() < 12 and 2e12 < eig.max() < 3e12


def test_m3500_merged_parallel_edges(shared_data):
    g = datasets.load("m3500")
    off = g.info[:, ~np.eye(3, dtype=bool)]
    assert (off == 0).all()
    values, counts = np.unique(np.round(g.info[:, 2, 2], 2), return_counts=True)
    assert dict(zip(values.tolist(), counts.tolist(), strict=True)) == {44.72: 5317, 134.16: 127, 313.05: 9}
    # m3500a: same graph, noisier orientation measurements, different I33 on single edges.
    ga = datasets.load("m3500a")
    np.testing.assert_array_equal(ga.i, g.i)
    assert np.isclose(ga.info[0, 2, 2], 30.901699)


def test_ring_quirks_backward_edges_and_wrapped_angles(shared_data):
    g = datasets.load("ring")
    assert np.count_nonzero(g.i > g.j) == 26  # loop closures written from the later pose; kept
    assert (g.i[g.i > g.j] >= 408).all()
    # Vertex 2 is written with theta = 6.282233 (outside (-pi, pi]); it is wrapped.
    assert g.poses[2, 2] == pytest.approx(6.282233 - 2 * np.pi, abs=1e-12)
    raw_thetas = np.array(
        [
            float(line.split()[4])
            for line in real_file("ring").read_text().splitlines()
            if line.startswith("VERTEX")
        ]
    )
    assert (raw_thetas > np.pi).sum() > 100  # the file really has many such angles
    np.testing.assert_allclose(se2.wrap(raw_thetas - g.poses[:, 2]), 0, atol=1e-12)


def test_csail_duplicate_edge_is_kept(shared_data):
    g = datasets.load("csail")
    both = np.flatnonzero((g.i == 323) & (g.j == 855))
    assert len(both) == 2  # lines 2183 and 2184 are identical; both are edges of the graph
    np.testing.assert_array_equal(g.z[both[0]], g.z[both[1]])


def test_ground_truth_matches_edges(shared_data):
    ring_gt = datasets.load("ring_groundtruth")
    e = se2.between_error(ring_gt.poses[ring_gt.i], ring_gt.poses[ring_gt.j], ring_gt.z)
    assert np.abs(e).max() < 2e-6  # "the edges are noise-free": only print rounding
    np.testing.assert_array_equal(datasets.ground_truth("ring"), ring_gt.poses)
    gt = datasets.ground_truth("m3500")
    assert gt.shape == (3500, 3)
    np.testing.assert_array_equal(gt[:2], [[0, 0, 0], [1, 0, 0]])
    m3500 = datasets.load("m3500")
    e = se2.between_error(gt[m3500.i], gt[m3500.j], m3500.z)
    assert np.median(np.abs(e)) < 0.05  # measurement noise, not a convention mismatch


def test_city10000_reads_whole():
    # Read speed is measured in benchmarks, not here (the machine is shared and noisy).
    g = read_graph(real_file("city10000"))
    assert (g.n_poses, g.n_edges) == (10000, 20687)


@pytest.mark.parametrize("name", ["ring", "csail", "intel"])
def test_round_trip_real_file(shared_data, tmp_path, name):
    g = datasets.load(name)
    out = write_g2o(g, tmp_path / "out.g2o")
    back = read_graph(out)
    assert_same_graph(g, back)
    # Writing the read-back gives the same bytes: the text form is a fixed point.
    again = write_g2o(back, tmp_path / "again.g2o")
    assert again.read_bytes() == out.read_bytes()


def test_edges_only_ring_gets_spanning_tree_guess(tmp_path):
    text = real_file("ring").read_text()
    edges_only = "".join(line for line in text.splitlines(keepends=True) if not line.startswith("VERTEX"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the ring is connected: no warning
        g = read_graph(write(tmp_path, edges_only))
    full = read_graph(real_file("ring"))
    np.testing.assert_array_equal(g.vertex_ids, full.vertex_ids)
    for field in ("i", "j", "z", "info"):
        np.testing.assert_array_equal(getattr(g, field), getattr(full, field))
    np.testing.assert_array_equal(g.poses[0], [0, 0, 0])
    assert_valid(g)
    # The tree edges have zero residual: those edges alone must connect all poses.
    e = se2.between_error(g.poses[g.i], g.poses[g.j], g.z)
    exact = np.abs(e).max(axis=1) < 1e-9
    assert exact.sum() >= g.n_poses - 1
    parent = list(range(g.n_poses))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in zip(g.i[exact].tolist(), g.j[exact].tolist(), strict=True):
        parent[find(a)] = find(b)
    assert len({find(a) for a in range(g.n_poses)}) == 1


# --------------------------------------------------------------------------------------------
# What a reader must cope with (small files)
# --------------------------------------------------------------------------------------------

BASE = """\
VERTEX_SE2 0 0 0 0
VERTEX_SE2 1 1 0 0
VERTEX_SE2 2 2 0.5 0.5
EDGE_SE2 0 1 1 0 0 10 0 0 10 0 20
EDGE_SE2 1 2 1 0.5 0.5 10 1 0 10 0 20
"""


def test_base_file(tmp_path):
    g = read_graph(write(tmp_path, BASE))
    assert g.name == "g.g2o"
    assert (g.n_poses, g.n_edges) == (3, 2)
    np.testing.assert_array_equal(g.poses[2], [2, 0.5, 0.5])
    np.testing.assert_array_equal(g.info[1], [[10, 1, 0], [1, 10, 0], [0, 0, 20]])
    assert_valid(g)


def test_blank_lines_comments_whitespace_tabs(tmp_path):
    messy = (
        "# a comment line\n"
        "\n"
        "   # an indented comment\n"
        "VERTEX_SE2   0  0 0 0   # trailing comment\n"
        "\tVERTEX_SE2\t1\t1\t0\t0\t\n"
        "   \n"
        "VERTEX_SE2 2 2 0.5 0.5      \n"
        "EDGE_SE2 0 1 1 0 0 10 0 0 10 0 20\n"
        "\n\n"
        "EDGE_SE2  1\t 2 1 0.5 0.5 10 1 0 10 0 20"  # no final newline
    )
    assert_same_graph(read_graph(write(tmp_path, messy)), read_graph(write(tmp_path, BASE, "base.g2o")))


@pytest.mark.parametrize("ending", ["\r\n", "\r"], ids=["CRLF", "CR"])
def test_line_endings(tmp_path, ending):
    g = read_graph(write(tmp_path, BASE.replace("\n", ending)))
    assert_same_graph(g, read_graph(write(tmp_path, BASE, "base.g2o")))
    # Line numbers still count lines, whatever the ending.
    bad = (BASE + "BOGUS 1\n").replace("\n", ending)
    assert_error(write(tmp_path, bad, "bad.g2o"), 6, "unknown tag 'BOGUS'")


def test_byte_order_mark(tmp_path):
    g = read_graph(write(tmp_path, b"\xef\xbb\xbf" + BASE.encode()))
    assert g.n_poses == 3


def test_negative_zero(tmp_path):
    g = read_graph(
        write(tmp_path, BASE.replace("VERTEX_SE2 0 0 0 0", "VERTEX_SE2 0 -0.000000 -0.000000 -0.000000"))
    )
    np.testing.assert_array_equal(g.poses[0], [0, 0, 0])
    assert ((g.poses[:, 2] > -np.pi) & (g.poses[:, 2] <= np.pi)).all()


def test_angles_outside_range_are_wrapped(tmp_path):
    text = (
        "VERTEX_SE2 0 0 0 7.0\n"
        "VERTEX_SE2 1 0 0 -3.5\n"
        f"VERTEX_SE2 2 0 0 {math.pi!r}\n"
        f"VERTEX_SE2 3 0 0 {-math.pi!r}\n"
        "VERTEX_SE2 4 0 0 0.25\n"
        "EDGE_SE2 0 1 1 0 -4.0 1 0 0 1 0 1\n"
        "EDGE_SE2 1 2 1 0 12.566370614359172 1 0 0 1 0 1\n"
        "EDGE_SE2 2 3 1 0 3.0 1 0 0 1 0 1\n"
    )
    g = read_graph(write(tmp_path, text))
    np.testing.assert_allclose(
        g.poses[:, 2], [7.0 - 2 * np.pi, 2 * np.pi - 3.5, np.pi, np.pi, 0.25], atol=1e-15
    )
    assert g.poses[2, 2] == np.pi and g.poses[3, 2] == np.pi  # -pi belongs to +pi
    assert g.poses[4, 2] == 0.25  # in-range values are kept exactly
    np.testing.assert_allclose(g.z[:, 2], [2 * np.pi - 4.0, 0.0, 3.0], atol=1e-15)
    assert_valid(g)


def test_backward_and_parallel_edges_are_kept(tmp_path):
    text = BASE + "EDGE_SE2 2 0 -2 0 -0.5 5 0 0 5 0 5\nEDGE_SE2 0 1 1.1 0 0 10 0 0 10 0 20\n"
    g = read_graph(write(tmp_path, text))
    np.testing.assert_array_equal(g.i, [0, 1, 2, 0])
    np.testing.assert_array_equal(g.j, [1, 2, 0, 1])
    np.testing.assert_array_equal(g.z[:, 0], [1, 1, -2, 1.1])


def test_vertices_sorted_by_id_and_edges_index_rows(tmp_path):
    text = (
        "VERTEX_SE2 10 10 0 0\n"
        "VERTEX_SE2 3 3 0 0\n"
        "VERTEX_SE2 7 7 0 0\n"
        "EDGE_SE2 10 3 1 0 0 1 0 0 1 0 1\n"
        "EDGE_SE2 3 7 1 0 0 1 0 0 1 0 1\n"
        "FIX 10\n"
    )
    g = read_graph(write(tmp_path, text))
    np.testing.assert_array_equal(g.vertex_ids, [3, 7, 10])
    np.testing.assert_array_equal(g.poses[:, 0], [3, 7, 10])
    np.testing.assert_array_equal(g.i, [2, 0])
    np.testing.assert_array_equal(g.j, [0, 1])
    np.testing.assert_array_equal(g.fixed, [2])
    assert g.index_of(10) == 2


def test_each_tag_by_its_own_format(tmp_path):
    # One matrix, written in both orders, in one file that mixes g2o and TORO tags.
    text = (
        "VERTEX2 0 0 0 0\n"
        "VERTEX_SE2 1 1 0 0\n"
        "VERTEX2 2 2 0 0\n"
        "EDGE2 0 1 1 0 0 5 1 6 7 0.5 0.25\n"  # I11 I12 I22 I33 I13 I23
        "EDGE_SE2 1 2 1 0 0 5 1 0.5 6 0.25 7\n"  # I11 I12 I13 I22 I23 I33
    )
    g = read_graph(write(tmp_path, text))
    expected = [[5, 1, 0.5], [1, 6, 0.25], [0.5, 0.25, 7]]
    np.testing.assert_array_equal(g.info[0], expected)
    np.testing.assert_array_equal(g.info[1], expected)


def test_fix_lines(tmp_path):
    text = BASE + "FIX 0\nFIX 2 1\nFIX 0\n"
    g = read_graph(write(tmp_path, text))
    np.testing.assert_array_equal(g.fixed, [0, 1, 2])  # sorted, duplicates merged
    g = read_graph(write(tmp_path, "FIX 1\n" + BASE))  # FIX before the vertex line is fine
    np.testing.assert_array_equal(g.fixed, [1])


def test_vertices_without_edges(tmp_path):
    g = read_graph(write(tmp_path, "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\n"))
    assert (g.n_poses, g.n_edges) == (2, 0)
    assert g.info.shape == (0, 3, 3)


def test_edges_only_chain_uses_inverse_on_backward_edges(tmp_path):
    z1, z2, z3 = [1.0, 0.0, 0.5], [2.0, 1.0, -0.25], [0.5, -0.5, 3.0]
    text = (
        f"EDGE_SE2 7 5 {' '.join(map(repr, z1))} 1 0 0 1 0 1\n"  # backward relative to the BFS
        f"EDGE_SE2 7 9 {' '.join(map(repr, z2))} 1 0 0 1 0 1\n"
        f"EDGE_SE2 9 12 {' '.join(map(repr, z3))} 1 0 0 1 0 1\n"
        "FIX 5\n"
    )
    g = read_graph(write(tmp_path, text))
    np.testing.assert_array_equal(g.vertex_ids, [5, 7, 9, 12])
    np.testing.assert_array_equal(g.poses[0], [0, 0, 0])  # smallest id at the origin
    x7 = se2.inverse(np.array(z1))
    np.testing.assert_allclose(g.poses[1], x7, atol=1e-15)
    np.testing.assert_allclose(g.poses[2], se2.compose(x7, z2), atol=1e-14)
    np.testing.assert_allclose(g.poses[3], se2.compose(se2.compose(x7, z2), z3), atol=1e-14)
    np.testing.assert_allclose(se2.between_error(g.poses[g.i], g.poses[g.j], g.z), 0, atol=1e-14)
    np.testing.assert_array_equal(g.fixed, [0])


def test_edges_only_disconnected_pieces_warn(tmp_path):
    text = (
        "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n"
        "EDGE_SE2 20 21 1 0 0.5 1 0 0 1 0 1\n"
        "EDGE_SE2 22 21 1 0 0 1 0 0 1 0 1\n"
    )
    p = write(tmp_path, text)
    with pytest.warns(GraphFileWarning, match="2 disconnected pieces") as rec:
        g = read_graph(p)
    assert str(p) in str(rec[0].message) and "20" in str(rec[0].message)
    np.testing.assert_array_equal(g.vertex_ids, [0, 1, 20, 21, 22])
    np.testing.assert_array_equal(g.poses[0], [0, 0, 0])
    np.testing.assert_array_equal(g.poses[2], [0, 0, 0])  # the second piece starts at the origin too
    np.testing.assert_allclose(se2.between_error(g.poses[g.i], g.poses[g.j], g.z), 0, atol=1e-14)


def test_skip_unknown_warns_once_per_tag_with_count(tmp_path):
    text = BASE + "VERTEX_XY 5 1 2\nPARAMS_SE2OFFSET 0 0 0 0\nVERTEX_XY 6 1 2\n"
    p = write(tmp_path, text)
    assert_error(p, 6, "unknown tag 'VERTEX_XY'", "skip_unknown=True")
    with pytest.warns(GraphFileWarning) as rec:
        g = read_graph(p, skip_unknown=True)
    assert g.n_poses == 3
    msgs = sorted(str(w.message) for w in rec)
    assert msgs == [
        f"{p}:6: skipped 2 lines with unknown tag 'VERTEX_XY'",
        f"{p}:7: skipped 1 line with unknown tag 'PARAMS_SE2OFFSET'",
    ]


def test_huge_finite_values_are_accepted(tmp_path):
    text = (
        "VERTEX_SE2 0 1e300 -1e300 0\n"
        "VERTEX_SE2 1 0 0 1e300\n"
        "EDGE_SE2 0 1 1e300 0 0 1e300 0 0 1e300 0 1e-300\n"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert_valid(read_graph(write(tmp_path, text)))


def test_accepts_path_or_str(tmp_path):
    p = write(tmp_path, BASE)
    assert_same_graph(read_graph(str(p)), read_graph(p))


# --------------------------------------------------------------------------------------------
# Bad input: a ValueError naming file, line and problem
# --------------------------------------------------------------------------------------------

V3 = "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 2 0 0\n"
OK_INFO = "10 0 0 10 0 20"

ERROR_CASES = [
    # id, file text, bad line, message fragments
    ("unknown-tag", V3 + "VERTEX_XY 3 1 2\n", 4, ["unknown tag 'VERTEX_XY'"]),
    ("lowercase-tag", "vertex_se2 0 0 0 0\n", 1, ["unknown tag 'vertex_se2'"]),
    (
        "edge-too-few",
        V3 + "\n" * 8 + "EDGE_SE2 0 1 1 0 0 10 0 0 10\n",
        12,
        ["EDGE_SE2 needs 11 fields after the tag, got 9"],
    ),
    (
        "edge-too-many",
        V3 + f"EDGE_SE2 0 1 1 0 0 {OK_INFO} 7\n",
        4,
        ["EDGE_SE2 needs 11 fields after the tag, got 12"],
    ),
    (
        "toro-edge-few",
        V3 + "EDGE2 0 1 1 0 0 10 0 10 20 0\n",
        4,
        ["EDGE2 needs 11 fields after the tag, got 10"],
    ),
    ("vertex-few", "VERTEX_SE2 0 0 0\n", 1, ["VERTEX_SE2 needs 4 fields after the tag, got 3"]),
    ("vertex2-many", "VERTEX2 0 0 0 0 0\n", 1, ["VERTEX2 needs 4 fields after the tag, got 5"]),
    ("fix-empty", V3 + "FIX\n", 4, ["FIX needs at least 1 vertex id after the tag, got 0"]),
    ("not-a-number", V3 + "VERTEX_SE2 3 abc 0 0\n", 4, ["VERTEX_SE2 field 2 (x) is not a number: 'abc'"]),
    (
        "not-a-number-edge",
        V3 + f"EDGE_SE2 0 1 1 0 0.1x {OK_INFO}\n",
        4,
        ["EDGE_SE2 field 5 (dtheta) is not a number: '0.1x'"],
    ),
    (
        "underscore-number",
        V3 + f"EDGE_SE2 0 1 1_0 0 0 {OK_INFO}\n",
        4,
        ["field 3 (dx) is not a number: '1_0'"],
    ),
    ("non-ascii-digits", "VERTEX_SE2 0 \u0661 0 0\n", 1, ["field 2 (x) is not a number"]),
    ("hex", "VERTEX_SE2 0 0x10 0 0\n", 1, ["is not a number: '0x10'"]),
    ("nan", V3 + f"EDGE_SE2 0 1 nan 0 0 {OK_INFO}\n", 4, ["field 3 (dx) is 'nan'", "NaN and infinite"]),
    ("inf", "VERTEX_SE2 0 0 0 -inf\n", 1, ["VERTEX_SE2 field 4 (theta) is '-inf'", "NaN and infinite"]),
    ("overflow", V3 + "EDGE_SE2 0 1 1 0 0 1e400 0 0 10 0 20\n", 4, ["field 6 (I11) is '1e400'", "infinite"]),
    ("nan-toro-order", V3 + "EDGE2 0 1 1 0 0 10 0 10 NaN 0 0\n", 4, ["EDGE2 field 9 (I33) is 'NaN'"]),
    (
        "undeclared-vertex",
        V3 + f"EDGE_SE2 0 1 1 0 0 {OK_INFO}\nEDGE_SE2 1 5 1 0 0 {OK_INFO}\n",
        5,
        ["edge refers to vertex 5, which no VERTEX line declares"],
    ),
    ("undeclared-vertex-i", V3 + f"EDGE_SE2 -1 1 1 0 0 {OK_INFO}\n", 4, ["refers to vertex -1"]),
    (
        "duplicate-vertex",
        V3 + "VERTEX_SE2 1 5 5 0\n",
        4,
        ["duplicate vertex id 1 (first declared on line 2)"],
    ),
    ("duplicate-vertex-mixed-tags", V3 + "VERTEX2 2 2 0 0\n", 4, ["duplicate vertex id 2"]),
    (
        "not-pd-negative",
        V3 + "EDGE_SE2 0 1 1 0 0 10 0 0 10 0 -1\n",
        4,
        ["information matrix is not positive definite"],
    ),
    (
        "not-pd-zero",
        V3 + f"EDGE_SE2 0 1 1 0 0 {OK_INFO}\nEDGE_SE2 1 2 1 0 0 0 0 0 0 0 0\n",
        5,
        ["information matrix is not positive definite"],
    ),
    (
        "not-pd-offdiag",
        V3 + "EDGE_SE2 0 1 1 0 0 1 2 0 1 0 1\n",
        4,
        ["information matrix is not positive definite"],
    ),
    ("self-edge", V3 + f"EDGE_SE2 1 1 0 0 0 {OK_INFO}\n", 4, ["EDGE_SE2 from vertex 1 to itself"]),
    ("self-edge-toro", V3 + "EDGE2 2 2 0 0 0 10 0 10 20 0 0\n", 4, ["EDGE2 from vertex 2 to itself"]),
    ("fix-undeclared", V3 + "FIX 0\nFIX 9\n", 5, ["FIX of vertex 9, which the file never declares"]),
    ("fix-undeclared-edges-only", f"EDGE_SE2 0 1 1 0 0 {OK_INFO}\nFIX 2\n", 2, ["FIX of vertex 2"]),
    ("fix-non-integer", V3 + "FIX 1 2.0\n", 4, ["FIX field 2 (vertex id) must be an integer, got '2.0'"]),
    (
        "non-integer-id",
        "VERTEX_SE2 1.5 0 0 0\n",
        1,
        ["VERTEX_SE2 field 1 (vertex id) must be an integer, got '1.5'"],
    ),
    (
        "non-integer-edge-id",
        V3 + f"EDGE_SE2 0 1e0 1 0 0 {OK_INFO}\n",
        4,
        ["field 2 (vertex id j) must be an integer, got '1e0'"],
    ),
    (
        "id-not-a-number",
        V3 + f"EDGE_SE2 zero 1 1 0 0 {OK_INFO}\n",
        4,
        ["field 1 (vertex id i) is not a number: 'zero'"],
    ),
    ("id-overflow", "VERTEX_SE2 99999999999999999999 0 0 0\n", 1, ["out of range for a 64-bit integer"]),
]


@pytest.mark.parametrize(
    ("text", "line", "fragments"), [c[1:] for c in ERROR_CASES], ids=[c[0] for c in ERROR_CASES]
)
def test_bad_input(tmp_path, text, line, fragments):
    assert_error(write(tmp_path, text, "bad.g2o"), line, *fragments)


def test_error_message_example_from_the_brief(tmp_path):
    text = "".join(f"VERTEX_SE2 {k} 0 0 0\n" for k in range(11)) + "EDGE_SE2 0 1 1 0 0 10 0 0 10\n"
    p = write(tmp_path, text, "bad.g2o")
    with pytest.raises(ValueError, match=r"bad\.g2o:12: EDGE_SE2 needs 11 fields after the tag, got 9$"):
        read_graph(p)


@pytest.mark.parametrize(
    "text", ["", "\n\n  \n", "# only a comment\n", "FIX 0\n"], ids=["empty", "blank", "comment", "fix"]
)
def test_no_vertices_and_no_edges(tmp_path, text):
    assert_error(write(tmp_path, text), None, "no vertices and no edges")


def test_edges_only_guess_that_overflows(tmp_path):
    # Each measurement is finite, but composing them is not: a file-level error, no NumPy warning.
    big = "EDGE_SE2 {} {} 1e308 1e308 0 1 0 0 1 0 1\n"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert_error(write(tmp_path, big.format(0, 1) + big.format(1, 2)), None, "overflows")


def test_missing_file(tmp_path):
    assert_error(tmp_path / "nope.g2o", None, "no such file")


def test_directory(tmp_path):
    assert_error(tmp_path, None, "is a directory")


def test_binary_file(tmp_path):
    assert_error(
        write(tmp_path, BASE.encode() + bytes(range(128, 256))), 6, "not a text file", "not valid UTF-8"
    )
    assert_error(write(tmp_path, BASE.encode() + b"\0\1\2"), 6, "not a text file", "NUL")
    gz = bytes.fromhex("1f8b0800000000000003") + bytes(range(256))  # a gzip header
    assert_error(write(tmp_path, gz), 1, "not a text file")


def test_error_is_picklable(tmp_path):
    import pickle

    with pytest.raises(GraphFileError) as info:
        read_graph(write(tmp_path, "BOGUS\n"))
    copy = pickle.loads(pickle.dumps(info.value))
    assert str(copy) == str(info.value) and copy.line == 1


# --------------------------------------------------------------------------------------------
# write_g2o
# --------------------------------------------------------------------------------------------


def random_graph(rng: np.random.Generator, n: int = 12, m: int = 30) -> PoseGraph:
    ids = np.sort(rng.choice(1000, size=n, replace=False))
    poses = np.column_stack([rng.normal(0, 50, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    i = rng.integers(0, n, m)
    j = (i + rng.integers(1, n, m)) % n  # never i itself; backward edges included
    z = np.column_stack([rng.normal(0, 3, (m, 2)), rng.uniform(-np.pi, np.pi, m)])
    a = rng.normal(size=(m, 3, 3))
    info = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(3)  # SPD with nonzero off-diagonals
    info = 0.5 * (info + np.swapaxes(info, 1, 2))
    return PoseGraph(poses, i, j, z, info, ids, fixed=np.array([0, 5]), name="synthetic")


def test_round_trip_synthetic(tmp_path):
    g = random_graph(np.random.default_rng(7))
    g.z[3] = [-0.0, 1e-300, np.pi]  # edge cases repr must carry through
    g.i[4], g.j[4] = g.i[5], g.j[5]  # a parallel edge
    out = write_g2o(g, tmp_path / "g.g2o")
    assert_same_graph(read_graph(out), g)
    raw = out.read_bytes()
    assert b"\r" not in raw and raw.isascii() and raw.endswith(b"\n")
    assert raw.count(b"FIX ") == 2


def test_write_other_poses(tmp_path):
    g = random_graph(np.random.default_rng(3))
    new = g.poses + 1.0
    new[:, 2] = se2.wrap(new[:, 2])
    back = read_graph(write_g2o(g, tmp_path / "g.g2o", poses=new))
    np.testing.assert_array_equal(back.poses, new)
    with pytest.raises(ValueError, match="shape"):
        write_g2o(g, tmp_path / "x.g2o", poses=new[:-1])
    new[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_g2o(g, tmp_path / "x.g2o", poses=new)


def test_write_toro_graph_as_g2o(tmp_path):
    text = "VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 5 1 6 7 0.5 0.25\n"
    g = read_graph(write(tmp_path, text, "t.graph"))
    out = write_g2o(g, tmp_path / "t.g2o")
    assert "EDGE_SE2 0 1 1.0 0.0 0.0 5.0 1.0 0.5 6.0 0.25 7.0" in out.read_text()
    assert_same_graph(read_graph(out), g)


# --------------------------------------------------------------------------------------------
# read_poses
# --------------------------------------------------------------------------------------------


def test_read_poses(tmp_path):
    p = write(tmp_path, "# x y theta\n0.0 0.0 0.0\n\n1.00000 -2.5 7.0  \r\n", "poses.dat")
    poses = read_poses(p)
    np.testing.assert_allclose(poses, [[0, 0, 0], [1, -2.5, 7 - 2 * np.pi]], atol=1e-15)


def test_read_poses_real():
    poses = read_poses(real_file("m3500_groundtruth"))
    assert poses.shape == (3500, 3)
    np.testing.assert_array_equal(poses[:3], [[0, 0, 0], [1, 0, 0], [2, 0, 0]])


@pytest.mark.parametrize(
    ("text", "line", "fragment"),
    [
        ("0 0 0\n1 2\n", 2, "a pose line needs 3 fields (x y theta), got 2"),
        ("0 0 0\n1 2 3 4\n", 2, "got 4"),
        ("0 0 zero\n", 1, "field 3 (theta) is not a number: 'zero'"),
        ("0 nan 0\n", 1, "field 2 (y) is 'nan'"),
        ("0 0 0\n\n1e999 0 0\n", 3, "field 1 (x) is '1e999'"),
        ("# nothing\n\n", None, "no poses"),
    ],
)
def test_read_poses_errors(tmp_path, text, line, fragment):
    p = write(tmp_path, text, "poses.dat")
    with pytest.raises(GraphFileError) as info:
        read_poses(p)
    prefix = f"{p}: " if line is None else f"{p}:{line}: "
    assert str(info.value).startswith(prefix) and fragment in str(info.value), str(info.value)


def test_read_poses_missing_and_binary(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        read_poses(tmp_path / "none.dat")
    with pytest.raises(ValueError, match="not a text file"):
        read_poses(write(tmp_path, b"\xff\xfe\x00", "bin.dat"))


# --------------------------------------------------------------------------------------------
# Property: mutated real lines give a valid graph or a located ValueError, nothing else
# --------------------------------------------------------------------------------------------


def _sample_lines(file: Path, n_vertices: int = 15, n_edges: int = 15) -> list[str]:
    """The first vertex lines of a real file and the first edges among those vertices."""
    lines = file.read_text().splitlines()
    vertices = [s for s in lines if s.startswith("VERTEX")][:n_vertices]
    edges = [s for s in lines if s.startswith("EDGE") and max(map(int, s.split()[1:3])) < n_vertices]
    return vertices + edges[:n_edges]


@pytest.fixture(scope="module")
def fuzz_setup(tmp_path_factory):
    if DATA_DIR is None or not (DATA_DIR / "ring.g2o").is_file() or not (DATA_DIR / "csail.graph").is_file():
        pytest.skip(SKIP_REASON)
    base = {
        "ring": _sample_lines(DATA_DIR / "ring.g2o"),
        "csail": _sample_lines(DATA_DIR / "csail.graph"),
    }
    return tmp_path_factory.mktemp("fuzz"), base


GARBAGE = [
    "abc",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e400",
    "-1e400",
    "1e308",
    "-1e308",
    "1e-320",
    "-0.000000",
    "0x1F",
    "1_0",
    "\u0661\u0662",
    "\u00e9",
    "#",
    "1.5",
    "-1",
    "+7",
    "99999999999999999999",
    "0",
    "3",
    "EDGE_SE2",
    "EDGE2",
    "VERTEX_SE2",
    "VERTEX2",
    "FIX",
    "VERTEX_XY",
    "",
    "\t",
    "\x0c",
    "\u00a0",
]
TAGS = ["VERTEX_SE2", "VERTEX2", "EDGE_SE2", "EDGE2", "FIX", "vertex_se2", "EDGE_SE3:QUAT", "VERTEX_XY", ""]
_index = st.integers(0, 10_000)
_token = st.one_of(
    st.sampled_from(GARBAGE),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(2**70), 2**70).map(str),
)
_random_line = st.one_of(
    st.text(" 0123456789.-+eE", max_size=40),  # number-like noise
    st.sampled_from(TAGS).flatmap(
        lambda tag: st.text(" 0123456789.-", max_size=60).map(lambda t: tag + " " + t)
    ),
    st.text(
        st.characters(blacklist_categories=("Cs",), blacklist_characters="\0"), max_size=20
    ),  # controls too
)
_op = st.one_of(
    st.tuples(st.just("delete_field"), _index, _index),
    st.tuples(st.just("insert_token"), _index, _index, _token),
    st.tuples(st.just("replace_token"), _index, _index, _token),
    st.tuples(st.just("swap_tag"), _index, st.sampled_from(TAGS)),
    st.tuples(st.just("duplicate_line"), _index),
    st.tuples(st.just("drop_line"), _index),
    st.tuples(st.just("swap_lines"), _index, _index),
    st.tuples(st.just("drop_vertices")),
    st.tuples(st.just("random_line"), _index, _random_line),
)


def _mutate(lines: list[str], ops: list[tuple]) -> list[str]:
    lines = list(lines)
    for op, *args in ops:
        if not lines:
            break
        k = args[0] % len(lines) if args else 0
        toks = lines[k].split(" ")
        if op == "delete_field" and len(toks) > 1:
            del toks[args[1] % len(toks)]
            lines[k] = " ".join(toks)
        elif op == "insert_token":
            toks.insert(args[1] % (len(toks) + 1), args[2])
            lines[k] = " ".join(toks)
        elif op == "replace_token":
            toks[args[1] % len(toks)] = args[2]
            lines[k] = " ".join(toks)
        elif op == "swap_tag":
            toks[0] = args[1]
            lines[k] = " ".join(toks)
        elif op == "duplicate_line":
            lines.insert(k, lines[k])
        elif op == "drop_line":
            del lines[k]
        elif op == "swap_lines":
            m = args[1] % len(lines)
            lines[k], lines[m] = lines[m], lines[k]
        elif op == "drop_vertices":
            lines = [s for s in lines if not s.startswith("VERTEX")]
        elif op == "random_line":
            lines.insert(k, args[1])
    return lines


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    source=st.sampled_from(["ring", "csail"]),
    ops=st.lists(_op, max_size=6),
    ending=st.sampled_from(["\n", "\r\n"]),
    skip_unknown=st.booleans(),
    junk_bytes=st.tuples(st.integers(0, 9), _index, st.binary(min_size=1, max_size=4)),
)
def test_mutated_files_give_graph_or_located_error(fuzz_setup, source, ops, ending, skip_unknown, junk_bytes):
    folder, base = fuzz_setup
    lines = _mutate(base[source], ops)
    data = (ending.join(lines) + ending).encode("utf-8")
    if junk_bytes[0] == 7:  # about one file in ten gets a few random bytes (mostly invalid UTF-8)
        at = junk_bytes[1] % (len(data) + 1)
        data = data[:at] + junk_bytes[2] + data[at:]
    p = folder / f"fuzz_{source}.g2o"
    p.write_bytes(data)
    n_lines = data.count(b"\n") + data.count(b"\r") + 1  # upper bound on what a reader may count
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GraphFileWarning)
        warnings.simplefilter("error", RuntimeWarning)  # no NumPy overflow/invalid warnings either
        try:
            g = read_graph(p, skip_unknown=skip_unknown)
        except ValueError as err:
            assert isinstance(err, GraphFileError), repr(err)
            msg = str(err)
            event("error: " + re.sub(r"'.*'|\d+", "_", getattr(err, "problem", msg))[:45])
            assert msg.startswith(f"{p}:"), msg
            if err.line is None:
                assert "no vertices and no edges" in msg or "overflows" in msg, msg
            else:
                assert msg.startswith(f"{p}:{err.line}: ") and 1 <= err.line <= n_lines, msg
        else:
            event("valid graph" + (" (edges only)" if not any(s.startswith("VERTEX") for s in lines) else ""))
            assert_valid(g)
