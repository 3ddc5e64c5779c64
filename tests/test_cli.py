"""Tests of the command line ``python -m posegraph_lesson solve FILE`` (run as a subprocess)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import DATA, needs_data

from posegraph_lesson import cost, read_graph
from posegraph_lesson.core.datasets import OPTIMA

ITER_LINE = re.compile(r"^iter=\d\d chi2=\S+ \|dx\|=\S+")
SUMMARY = re.compile(
    r"^summary: poses (?P<poses>\d+), edges (?P<edges>\d+), init (?P<init>\w+), "
    r"initial F (?P<initial>\S+), final F (?P<final>\S+), iterations (?P<iterations>\d+), "
    r"linear solves (?P<solves>\d+), time \S+ s, stop reason (?P<reason>\w+)$"
)
FILES = {"ring": "ring.g2o", "csail": "csail.graph"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``python -m posegraph_lesson ...`` with the test's interpreter (the venv's)."""
    env = dict(os.environ, MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "posegraph_lesson", *args], capture_output=True, text=True, timeout=300, env=env, cwd=cwd
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, pattern: str) -> None:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert re.match(pattern, lines[0]), lines[0]


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """One run per (map, method); ring/gn also writes --out and --plot, csail/lm writes --out."""
    out = tmp_path_factory.mktemp("cli")
    runs = {}
    for name in FILES:
        for method in ("gauss_newton", "levenberg_marquardt"):
            extra: list[str] = []
            if (name, method) in (("ring", "gauss_newton"), ("csail", "levenberg_marquardt")):
                extra = ["--out", str(out / f"{name}_{method}.g2o")]
            if (name, method) == ("ring", "gauss_newton"):
                extra += ["--plot", str(out / "ring.png")]
            runs[name, method] = run_cli("solve", str(Path(DATA) / FILES[name]), "--init", "file", "--method", method,
                                         *extra)
    return runs, out


@needs_data
@pytest.mark.parametrize("method", ["gauss_newton", "levenberg_marquardt"])
@pytest.mark.parametrize("name", sorted(FILES))
def test_solve_prints_iterations_and_summary(solved, name, method):
    proc = solved[0][name, method]
    assert proc.returncode == 0, proc.stderr
    # (stderr may carry matplotlib's one-time font-cache notice on a fresh machine, nothing else)
    assert "Traceback" not in proc.stderr and "error:" not in proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith(str(Path(DATA) / FILES[name]))
    assert ("Gauss-Newton" if method == "gauss_newton" else "Levenberg-Marquardt") in lines[0]
    iters = [line for line in lines if ITER_LINE.match(line)]
    summary = [m for m in map(SUMMARY.match, lines) if m]
    assert len(summary) == 1, proc.stdout
    s = summary[0]
    graph = read_graph(Path(DATA) / FILES[name])
    assert int(s["poses"]) == graph.n_poses and int(s["edges"]) == graph.n_edges
    assert s["init"] == "file"
    assert len(iters) == int(s["solves"]) >= int(s["iterations"]) >= 1  # a line per step tried, one solve each
    assert sorted({int(line[5:7]) for line in iters}) == list(range(int(s["iterations"])))
    assert abs(float(s["initial"]) - cost(graph)) <= 1e-6 * cost(graph)
    assert abs(float(s["final"]) - OPTIMA[name]) <= 1e-6 * OPTIMA[name]
    assert s["reason"] in ("step", "cost", "rate")
    if method == "levenberg_marquardt":
        assert all("lambda=" in line for line in iters)


@needs_data
@pytest.mark.parametrize("key", [("ring", "gauss_newton"), ("csail", "levenberg_marquardt")])
def test_out_writes_a_g2o_with_the_same_cost(solved, key):
    runs, out = solved
    name, method = key
    file = out / f"{name}_{method}.g2o"
    assert f"wrote {file}" in runs[key].stdout
    back = read_graph(file)
    original = read_graph(Path(DATA) / FILES[name])
    assert back.n_poses == original.n_poses and back.n_edges == original.n_edges
    assert abs(cost(back) - OPTIMA[name]) <= 1e-6 * OPTIMA[name]
    summary = next(m for m in map(SUMMARY.match, runs[key].stdout.splitlines()) if m)
    assert abs(cost(back) - float(summary["final"])) <= 1e-6 * float(summary["final"])


@needs_data
def test_plot_writes_a_png(solved):
    runs, out = solved
    png = out / "ring.png"
    assert png.is_file() and png.stat().st_size > 5000
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert f"wrote {png}" in runs["ring", "gauss_newton"].stdout


def test_bad_file_one_line_error(tmp_path):
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 x\n")
    proc = run_cli("solve", str(bad))
    assert_one_line_error(proc, rf"^error: {re.escape(str(bad))}:3: .*not a number")
    assert proc.stdout == ""


def test_unknown_tag_one_line_error(tmp_path):
    bad = tmp_path / "tag.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_XYZ 1 1 0 0\n")
    assert_one_line_error(run_cli("solve", str(bad), "--method", "gauss_newton"), rf"^error: {re.escape(str(bad))}:2: ")


def test_missing_file_exits_2(tmp_path):
    missing = tmp_path / "nowhere.g2o"
    assert_one_line_error(run_cli("solve", str(missing)), rf"^error: {re.escape(str(missing))}")


def test_disconnected_graph_one_line_error(tmp_path):
    f = tmp_path / "two.g2o"
    f.write_text(
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 5 0 0\n"
        "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n"
    )
    assert_one_line_error(run_cli("solve", str(f), "--method", "gauss_newton"), r"^error: .*2 disconnected pieces")


def test_usage_errors_exit_2(capsys):
    """argparse's usage errors (in process: the same parser as the subprocess uses)."""
    from posegraph_lesson import cli

    for argv, message in ((["solve"], "usage:"), (["solve", "x.g2o", "--method", "newton"], "invalid choice"),
                          (["solve", "x.g2o", "--method", "gn"], "invalid choice")):  # one vocabulary: result.method's
        with pytest.raises(SystemExit) as exc:
            cli.main(argv)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


def test_main_in_process(tmp_path, capsys):
    """cli.main(argv) is the same program: exit status returned, not raised."""
    from posegraph_lesson import cli, synthetic, write_g2o

    graph, _ = synthetic.lesson_arc()
    f = write_g2o(graph, tmp_path / "arc.g2o")
    assert cli.main(["solve", str(f), "--method", "gauss_newton", "--max-iterations", "2"]) == 0
    out = capsys.readouterr().out
    assert sum(bool(ITER_LINE.match(line)) for line in out.splitlines()) == 2
    assert "stop reason max_iterations" in out


def test_unwritable_output_one_line_error(tmp_path):
    from posegraph_lesson import synthetic, write_g2o

    f = write_g2o(synthetic.lesson_arc()[0], tmp_path / "arc.g2o")
    target = tmp_path / "no_such_dir" / "out.g2o"
    proc = run_cli("solve", str(f), "--method", "gauss_newton", "--out", str(target))
    assert_one_line_error(proc, r"^error: cannot write the output: .*no_such_dir")
    assert "summary:" in proc.stdout  # the solve itself ran


@needs_data
@pytest.mark.parametrize("method", ["levenberg_marquardt", "dogleg"])
def test_default_solve_keeps_the_best_start(method):
    """No options: LM (or --method dogleg) from the auto starts, each reported, the lowest final F kept."""
    default = method == "levenberg_marquardt"
    proc = run_cli("solve", str(Path(DATA) / "m3500a.g2o"), *([] if default else ["--method", method]))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].endswith("initial guess: auto")
    starts = dict(re.match(r"^initial guess (\w+): F = \S+ -> (\S+) in", s).groups() for s in lines
                  if s.startswith("initial guess "))
    assert set(starts) >= {"chordal", "orientation_first"}
    s = next(m for m in map(SUMMARY.match, lines) if m)
    assert float(s["final"]) == min(float(v) for v in starts.values())
    assert float(s["final"]) <= 912.2 and s["init"] in starts
    iters = [x for x in lines if ITER_LINE.match(x)]
    assert len(iters) >= int(s["solves"]) >= int(s["iterations"])  # dogleg tries steps without a new solve
    assert sorted({int(line[5:7]) for line in iters}) == list(range(int(s["iterations"])))
    if method == "dogleg":
        assert all("radius=" in x for x in lines if ITER_LINE.match(x))
