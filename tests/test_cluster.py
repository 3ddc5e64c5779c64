"""Grading on a Dask cluster: the same CSV as ``--jobs``, lost workers, per-worker checks, Ctrl-C, progress.

One 2-worker LocalCluster (started as ``--scheduler local:2`` starts it) is shared by the module; the
notebooks are few and small, and the kernels real except where a test needs a grader that kills
its worker on purpose.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")
cloudpickle = pytest.importorskip("cloudpickle")

from posegraph_lesson.grading import cluster, grader, report  # noqa: E402
from posegraph_lesson.grading.progress import Progress, duration  # noqa: E402
from posegraph_lesson.grading.results import feedback_dir  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 60.0  # seconds per submission: generous, the machine may be loaded
SEED = 20261221

cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the fake graders below run on the workers


@pytest.fixture(scope="module")
def client():
    with cluster.connect("local:2") as c:
        yield c


def _copy(src: Path, dst: Path, extra_cell: str | None = None) -> None:
    nb = json.loads(src.read_text(encoding="utf-8"))
    if extra_cell is not None:
        nb["cells"].append({"cell_type": "code", "execution_count": None, "id": "student-extra", "metadata": {},
                            "outputs": [], "source": extra_cell})
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text(json.dumps(nb), encoding="utf-8")


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.reader(f))


def _feedback(out: Path) -> dict[str, str]:
    root = feedback_dir(out)
    return {p.relative_to(root).as_posix(): p.read_text(encoding="utf-8") for p in sorted(root.rglob("*.txt"))}


def test_cluster_grades_like_jobs_row_by_row(tmp_path, client):
    subs = tmp_path / "subs"
    _copy(ROOT / "solutions" / "ex01_map_objective.ipynb", subs / "ann" / "ex01.ipynb")
    _copy(ROOT / "solutions" / "ex02_between_error.ipynb", subs / "bob" / "ex02.ipynb")
    _copy(ROOT / "exercises" / "ex04_normal_equations.ipynb", subs / "cid" / "untouched.ipynb")
    _copy(ROOT / "solutions" / "ex02_between_error.ipynb", subs / "dan.ipynb", "raise ValueError('oops')")
    (subs / "eve.ipynb").write_text("{not json", encoding="utf-8")
    local = grader.grade_folder(subs, tmp_path / "jobs" / "grades.csv", timeout=TIMEOUT, jobs=2, seed=SEED)
    remote = cluster.grade_on_cluster(subs, tmp_path / "dask" / "grades.csv", client=client,
                                      options=grader.GradeOptions(timeout=TIMEOUT, seed=SEED))
    jobs, dask = _rows(tmp_path / "jobs" / "grades.csv"), _rows(tmp_path / "dask" / "grades.csv")
    assert len(jobs) == 6
    for a, b in zip(jobs, dask, strict=True):
        assert a == b
    assert _feedback(tmp_path / "jobs" / "grades.csv") == _feedback(tmp_path / "dask" / "grades.csv")
    # the folder is a real test of the grading: full marks, zeros, a raising cell, an invalid file
    status = {r.submission: (r.total, r.max, r.status) for r in remote}
    assert status["ann/ex01.ipynb"][0] == status["ann/ex01.ipynb"][1] > 0
    assert status["cid/untouched.ipynb"][0] == 0
    assert status["dan.ipynb"][2] == "error" and status["eve.ipynb"][2] == "invalid"
    assert [r.submission for r in local] == [r.submission for r in remote]


def _processing_worker(client, suffix: str, deadline: float) -> str:
    """The address of the worker running the task whose key ends with ``suffix``."""
    while time.monotonic() < deadline:
        for addr, keys in client.processing().items():
            if any(str(k).endswith(suffix) for k in keys):
                return addr
        time.sleep(0.05)
    raise AssertionError(f"no worker picked up the task *{suffix}")


def _work_folder(dask_worker) -> str:
    return str(dask_worker.plugins[cluster.PLUGIN].work)


def _kill_processes_in(folder: str) -> list[int]:
    """Kill the processes whose working directory is inside ``folder`` (this test's own kernels); their pids."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and os.readlink(proc / "cwd").startswith(folder + "/"):
                os.kill(int(proc.name), signal.SIGKILL)
                found.append(int(proc.name))
        except OSError:
            continue
    return found


def _stat(pid: int) -> tuple[int, str] | None:
    """(parent pid, start time) of a live process, None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[1]), fields[19]


def _descendants(root: int) -> dict[int, str]:
    """Every live descendant of ``root``: pid -> start time (so a reused pid is never mistaken for one)."""
    stats = {int(p.name): st for p in Path("/proc").iterdir() if p.name.isdigit() and (st := _stat(int(p.name)))}
    found: dict[int, str] = {}
    frontier = [root]
    while frontier:
        parent = frontier.pop()
        for pid, (ppid, start) in stats.items():
            if ppid == parent and pid not in found:
                found[pid] = start
                frontier.append(pid)
    return found


def _kill_survivors(tree: dict[int, str]) -> None:
    for pid, start in tree.items():
        st = _stat(pid)
        if st is not None and st[1] == start:
            os.kill(pid, signal.SIGKILL)


def test_a_killed_worker_costs_only_its_submission_which_is_retried(tmp_path, client):
    subs = tmp_path / "subs"
    for name in ("a", "b", "d"):
        _copy(ROOT / "solutions" / "ex02_between_error.ipynb", subs / f"{name}.ipynb")
    _copy(ROOT / "solutions" / "ex02_between_error.ipynb", subs / "c_slow.ipynb", "import time\ntime.sleep(5)")
    out = tmp_path / "grades.csv"
    done: dict[str, list] = {}
    run = threading.Thread(target=lambda: done.setdefault("results", cluster.grade_on_cluster(
        subs, out, client=client, options=grader.GradeOptions(timeout=TIMEOUT))))
    run.start()
    addr = _processing_worker(client, "-000002", time.monotonic() + 120)  # c_slow.ipynb: the third in order
    pid = client.run(os.getpid, workers=[addr])[addr]
    work = client.run(_work_folder, workers=[addr])[addr]
    time.sleep(1.0)  # inside the submission's kernel by now
    os.kill(pid, signal.SIGKILL)
    run.join(timeout=300)
    assert not run.is_alive()
    _kill_processes_in(work)  # the dead worker's kernel, should it outlive its fork server
    shutil.rmtree(work, ignore_errors=True)  # and its work folder: nobody tore it down
    results = {r.submission: r for r in done["results"]}
    assert sorted(results) == ["a.ipynb", "b.ipynb", "c_slow.ipynb", "d.ipynb"]
    for r in results.values():  # the killed one was graded again elsewhere; the others never noticed
        assert (r.status, r.total) == ("ok", r.max), r.feedback
    assert len(_rows(out)) == 5


def _fake_grade(name, data, options, *, zygote, work):
    """A grader that kills its own worker for a ``poison`` submission (counting the attempts)."""
    from posegraph_lesson.grading.report import Graded

    if data.startswith(b"poison "):
        with open(data.split(b" ", 1)[1].decode(), "a") as f:
            f.write(f"{os.getpid()}\n")
        os.kill(os.getpid(), signal.SIGKILL)
    return Graded(name, "", {}, 0, 0, "ok", "graded by a fake\n", 0.01)


def test_a_submission_that_kills_every_worker_is_retried_once_then_reported(tmp_path, client):
    subs, tries = tmp_path / "subs", tmp_path / "tries.txt"
    subs.mkdir()
    for k in range(5):
        (subs / f"s{k}.ipynb").write_bytes(b"{}")
    (subs / "s2.ipynb").write_bytes(b"poison " + str(tries).encode())
    out = tmp_path / "grades.csv"
    results = cluster.grade_on_cluster(subs, out, client=client, grade=_fake_grade)
    status = {r.submission: r.status for r in results}
    assert status == {"s0.ipynb": "ok", "s1.ipynb": "ok", "s2.ipynb": "error", "s3.ipynb": "ok", "s4.ipynb": "ok"}, \
        [r.feedback for r in results if r.status != "ok"]
    pids = tries.read_text().split()
    assert len(pids) == 2 and pids[0] != pids[1], pids  # one retry, on another worker process
    text = (feedback_dir(out) / "s2.ipynb.txt").read_text()
    assert "the Dask worker grading it died twice" in text
    assert [row[-1] for row in _rows(out)[1:]] == ["ok", "ok", "error", "ok", "ok"]


def _pretend_no_landlock(dask_worker=None):
    from posegraph_lesson.grading import sandbox

    sandbox._real_landlock_abi = getattr(sandbox, "_real_landlock_abi", sandbox.landlock_abi)
    sandbox.landlock_abi = lambda: 0
    if dask_worker is not None and cluster.PLUGIN in dask_worker.plugins:
        dask_worker.plugins[cluster.PLUGIN].facts["landlock"] = 0


def _break_landlock_probe():
    from posegraph_lesson.grading import sandbox

    def broken() -> int:
        raise RuntimeError("broken")

    sandbox._real_landlock_abi = getattr(sandbox, "_real_landlock_abi", sandbox.landlock_abi)
    sandbox.landlock_abi = broken


def _restore_landlock():
    from posegraph_lesson.grading import sandbox

    sandbox.landlock_abi = getattr(sandbox, "_real_landlock_abi", sandbox.landlock_abi)


def test_every_worker_is_checked_before_and_during_the_run(client):
    assert cluster.check_workers(client, require_sandbox=False)
    one, two = sorted(client.scheduler_info()["workers"])
    client.register_plugin(cluster.GraderPlugin(fork=False), name=cluster.PLUGIN)
    try:
        client.run(_pretend_no_landlock, workers=[one])
        with pytest.raises(ValueError, match=f"worker {one}: --require-sandbox"):
            cluster.check_workers(client, require_sandbox=True)
        client.run(_break_landlock_probe, workers=[two])
        with pytest.raises(ValueError, match=f"worker {two}: it cannot run the grader \\(RuntimeError: broken"):
            cluster.check_workers(client, require_sandbox=False)
        # a worker that joined after the check: refused per submission, nothing of it runs there
        fut = client.submit(cluster.grade_on_worker, _fake_grade, "late.ipynb", b"{}", grader.GradeOptions(),
                            cluster.fingerprint(), True, workers=[one], pure=False)
        r = fut.result()
        assert r.status == "error" and "--require-sandbox" in r.feedback and one in r.feedback
        fut = client.submit(cluster.grade_on_worker, _fake_grade, "other.ipynb", b"{}", grader.GradeOptions(),
                            "0" * 16, False, pure=False)
        r = fut.result()
        assert r.status == "error" and "another copy of posegraph_lesson" in r.feedback
    finally:
        client.run(_restore_landlock)
        client.unregister_worker_plugin(cluster.PLUGIN)


def _default_sigint() -> None:
    """Ctrl-C as in a terminal, even when the tests run in the background (where it is ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_stops_cleanly_and_keeps_what_finished(tmp_path):
    subs = tmp_path / "subs"
    for k in range(8):
        _copy(ROOT / "solutions" / "ex02_between_error.ipynb", subs / f"s{k}.ipynb", "import time\ntime.sleep(2)")
    out = tmp_path / "grades.csv"
    proc = subprocess.Popen([sys.executable, "-m", "posegraph_lesson", "grade", str(subs), "--out", str(out),
                             "--scheduler", "local:2", "--timeout", str(TIMEOUT)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_default_sigint)
    tree: dict[int, str] = {}
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if ".ipynb:" in line:  # one submission finished (plain lines: stdout is not a terminal)
                break
        tree = _descendants(proc.pid)  # workers, fork servers, guards and the kernels now running
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
        rest, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        _kill_survivors(tree)  # kernels still running when their worker was closed
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    rows = _rows(out)[1:]
    fb = _feedback(out)
    assert 1 <= len(rows) < 8 and all(r[-1] == "ok" for r in rows), (rows, fb)
    assert len(list(feedback_dir(out).rglob("*.txt"))) == len(rows)


def test_scheduler_specs():
    assert cluster.parse_scheduler("local:3") == 3
    assert cluster.parse_scheduler("tcp://10.0.0.5:8786") == "tcp://10.0.0.5:8786"
    for bad in ("local:0", "local:x", "local:", " "):
        with pytest.raises(ValueError, match="scheduler"):
            cluster.parse_scheduler(bad)


def test_unreachable_scheduler_is_a_clear_error():
    with pytest.raises(ValueError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"):
        with cluster.connect("tcp://127.0.0.1:9", connect_timeout=2):
            pass


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _result(name: str, status: str = "ok") -> report.Graded:
    return report.Graded(name, "ex02_between_error", {"ex02.wrap": 1}, 1, 4, status, "")


def test_progress_bar_on_a_terminal_shows_count_rate_and_time_left():
    clock, out = _Clock(), io.StringIO()
    bar = Progress(8, stream=out, tty=True, clock=clock)
    clock.t += 10.0
    bar.update(_result("a.ipynb"))
    clock.t += 10.0
    bar.update(_result("b.ipynb"))
    assert bar.status() == "[######..................] 2/8  0.10/s  about 1m00s left"
    bar.update(_result("c.ipynb", "timeout"))  # printed above the bar, the bar redrawn under it
    bar.close()
    text = out.getvalue()
    assert "\nc.ipynb: ex02_between_error 1/4 timeout" in text.replace("\r\033[K", "\n")
    assert "a.ipynb" not in text and text.endswith("left\n")


def test_progress_without_a_terminal_prints_plain_lines():
    out = io.StringIO()
    bar = Progress(2, stream=out)  # a StringIO is no terminal
    bar.update(_result("a.ipynb"))
    bar.update(_result("b.ipynb", "error"))
    bar.close()
    assert out.getvalue().splitlines() == ["a.ipynb: ex02_between_error 1/4 ok (0.0 s)",
                                           "b.ipynb: ex02_between_error 1/4 error (0.0 s)"]
    assert "\r" not in out.getvalue()


@pytest.mark.parametrize("seconds, text", [(0, "0s"), (59.4, "59s"), (61, "1m01s"), (3600 * 2 + 7 * 60, "2h07m")])
def test_duration(seconds, text):
    assert duration(seconds) == text
