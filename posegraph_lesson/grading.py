"""Grade a folder of exercise notebooks (``python -m posegraph_lesson grade SUBMISSIONS --out grades.csv``).

How one submission is graded
----------------------------
1. The file is read as notebook JSON (not valid: status ``invalid``). The exercise is told from the
   cells' metadata (``posegraph_lesson.exercise``) and cell ids (``ex02_between_error-...``), never
   from the file name: students rename files.
2. A throw-away working folder is made in the system temp dir (the submission is copied there; nothing
   is ever written into the submissions folder). A fresh IPython kernel starts there, in its own
   session and process group, under an address-space limit (``RLIMIT_AS``, ``--memory`` MiB) and a
   CPU-time limit (``RLIMIT_CPU``), with ``MPLBACKEND=Agg`` and a private ``IPYTHONDIR``. Kernels are
   forked from one fork server per run (:class:`Zygote`) that has imported IPython, NumPy, SciPy and
   this package once: a new process and a new kernel for every submission, without paying ~3 s of
   imports each time (``fork=False`` starts ``python -m ipykernel_launcher`` instead).
3. The student's code cells run in order, **without** the check cells; a cell that raises is noted
   (status ``error``) and the run goes on. A cell that runs past the time budget is interrupted
   (SIGINT); if the kernel does not answer, or dies (``os._exit``, a signal, the memory limit), the
   process group is killed and a new kernel re-runs the cells without the culprit.
4. For each task the grader draws fresh test cases from a secret seed (:mod:`posegraph_lesson.checks`),
   writes them to the working folder, and runs one grader-owned cell that calls the student's function
   on them and saves the raw return values (``numpy.savez``, loaded here with ``allow_pickle=False``).
   The grader judges those values **in its own process** against the package's reference and the
   property checks. A task earns its points only if its cell's ``execute_reply`` status is ``"ok"``
   *and* the judgement passes: redefining the checks, ``numpy.allclose`` or ``showtraceback`` inside
   the kernel changes nothing here.
5. The whole submission has a wall-clock budget (``--timeout``); on expiry the group is killed
   (status ``timeout``) and the tasks not yet judged score 0.

Output: a CSV with ``submission, exercise, <one column per task>, total, max, status`` and one
feedback text file per submission in ``<csv stem>_feedback/`` beside it. Status values:
``ok``, ``error`` (a cell raised; earned points kept), ``timeout``, ``kernel died``, ``invalid``
(not notebook JSON, or no known exercise). Several submissions run in parallel with ``--jobs``.

Limits of the sandbox: the kernel runs as the grading user. It can read files that user can read and
could escape the process group with ``setsid``; grade untrusted work in a container or as a separate
user if that matters. It cannot make a wrong function score: values are judged out of its reach.
"""

from __future__ import annotations

import csv
import json
import os
import pickle
import queue
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import checks

STATUS_PRIORITY = ("invalid", "kernel died", "timeout", "error", "ok")
MAX_RESTARTS = 2
#: Largest output file of one grader cell that is loaded (bytes).
MAX_OUTPUT_BYTES = 64 * 2**20

# Runs in the child before the kernel: set the limits, then become the kernel (same pid, same group).
_LAUNCHER = (
    "import os, resource, sys\n"
    "mem, cpu = int(sys.argv[1]), int(sys.argv[2])\n"
    "if mem > 0:\n"
    "    resource.setrlimit(resource.RLIMIT_AS, (mem, mem))\n"
    "if cpu > 0:\n"
    "    resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 5))\n"
    "os.execv(sys.executable, [sys.executable, *sys.argv[3:]])\n"
)

# A fork server ("zygote"): imports the kernel machinery and the course's modules once, then forks one
# fresh kernel process per request. Each child starts a new session, sets its limits, and only then
# creates its kernel (no ZMQ context exists before the fork). Saves ~2-3 s of imports per submission.
_ZYGOTE = r"""
import json, os, resource, signal, sys
signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # children are reaped automatically
import ipykernel.kernelapp  # noqa: F401
for _mod in sys.argv[1:]:
    try:
        __import__(_mod)
    except Exception:
        pass
for _line in sys.stdin:
    req = json.loads(_line)
    pid = os.fork()
    if pid == 0:
        try:
            os.setsid()
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            if req["mem"] > 0:
                resource.setrlimit(resource.RLIMIT_AS, (req["mem"], req["mem"]))
            if req["cpu"] > 0:
                resource.setrlimit(resource.RLIMIT_CPU, (req["cpu"], req["cpu"] + 5))
            os.chdir(req["cwd"])
            os.environ.clear()
            os.environ.update(req["env"])
            fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            null = os.open(os.devnull, os.O_RDONLY)
            os.dup2(null, 0)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            sys.argv = ["ipykernel_launcher", "-f", req["conn"], "--HistoryManager.enabled=False"]
            from ipykernel.kernelapp import launch_new_instance
            launch_new_instance()
        finally:
            os._exit(1)
    sys.stdout.write(json.dumps({"pid": pid}) + "\n")
    sys.stdout.flush()
"""
#: Modules the zygote imports before forking (what the exercises' setup cells import).
PRELOAD = ("numpy", "scipy.sparse", "scipy.sparse.linalg", "scipy.linalg", "posegraph_lesson",
           "posegraph_lesson.checks", "posegraph_lesson.linearize", "posegraph_lesson.solvers",
           "posegraph_lesson.gauge", "posegraph_lesson.synthetic")


class Zygote:
    """The fork server of one grading run (see :data:`_ZYGOTE`); thread safe."""

    def __init__(self, preload: Sequence[str] = PRELOAD) -> None:
        import threading

        self._lock = threading.Lock()
        self._tmp = Path(tempfile.mkdtemp(prefix="pgl_zygote_"))
        self.proc = subprocess.Popen([sys.executable, "-c", _ZYGOTE, *preload], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     env=_kernel_env(self._tmp), cwd=self._tmp, start_new_session=True)

    def spawn(self, conn: Path, cwd: Path, env: dict[str, str], log: Path, memory_bytes: int, cpu: int) -> int:
        """Fork a kernel; its pid (also its process group and session id)."""
        req = {"conn": str(conn), "cwd": str(cwd), "env": env, "log": str(log), "mem": memory_bytes, "cpu": cpu}
        with self._lock:
            if self.proc.poll() is not None or self.proc.stdin is None or self.proc.stdout is None:
                raise RuntimeError("the grader's fork server has exited")
            self.proc.stdin.write((json.dumps(req) + "\n").encode())
            self.proc.stdin.flush()
            line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the grader's fork server has exited")
        return int(json.loads(line)["pid"])

    def close(self) -> None:
        try:
            if self.proc.stdin:
                self.proc.stdin.close()
            self.proc.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait()
        shutil.rmtree(self._tmp, ignore_errors=True)


# The grader's cell: calls the student's function on pickled cases, saves the raw outputs.
_GRADER_CELL = checks.RUNNER_SRC + r'''

def _pgl_run(name, inp, outp, n_out):
    import json, pickle
    import numpy as _np
    with open(inp, "rb") as f:
        blobs = pickle.load(f)
    fn = globals().get(name)
    arrays, errors = {}, {}
    for k, blob in enumerate(blobs):
        parts, err = _pgl_call(fn, pickle.loads(blob), n_out)
        if err is None:
            for m, a in enumerate(parts):
                arrays[f"c{k}_{m}"] = a
        else:
            errors[str(k)] = err if fn is not None else f"is not defined: no function {name!r} in the notebook"
    _np.savez(outp, **arrays)
    with open(outp + ".json", "w") as f:
        json.dump(errors, f)


_pgl_run(%r, %r, %r, %d)
'''


@dataclass
class Reply:
    """What came of executing one cell: the kernel's reply status, or ``timeout`` / ``died``."""

    status: str
    ename: str = ""
    evalue: str = ""


@dataclass
class GradeResult:
    """One row of the CSV plus the feedback text."""

    submission: str
    exercise: str = ""
    points: dict[str, int] = field(default_factory=dict)
    max: int = 0
    flags: set[str] = field(default_factory=set)
    notes: list[str] = field(default_factory=list)
    tasks: list[checks.TaskResult] = field(default_factory=list)
    seed: int | None = None
    seconds: float = 0.0

    @property
    def total(self) -> int:
        return sum(self.points.values())

    @property
    def status(self) -> str:
        for s in STATUS_PRIORITY:
            if s in self.flags:
                return s
        return "ok"

    def feedback(self) -> str:
        lines = [
            f"submission: {self.submission}",
            f"exercise:   {self.exercise or '(unknown)'}",
            f"status:     {self.status}",
            f"points:     {self.total} / {self.max}",
        ]
        if self.seed is not None:
            lines.append(f"test cases: drawn with seed {self.seed} (new cases for every grading run)")
        if self.notes:
            lines += ["", "notes:"] + [f"  - {n}" for n in self.notes]
        for t in self.tasks:
            lines += ["", t.report()]
        return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------------
# Reading submissions
# --------------------------------------------------------------------------------------------------


def find_submissions(folder: str | Path) -> list[Path]:
    """Every ``*.ipynb`` under ``folder`` (recursively), sorted; checkpoint and hidden folders skipped."""
    root = Path(folder)
    out = []
    for p in sorted(root.rglob("*.ipynb")):
        rel = p.relative_to(root).parts
        if any(part.startswith(".") for part in rel[:-1]) or not p.is_file():
            continue
        out.append(p)
    return out


def identify(nb: dict) -> str | None:
    """The exercise a notebook belongs to, from its metadata and cell ids (None if unknown).

    Each cell votes with its ``posegraph_lesson.exercise`` metadata and with the exercise prefix of its
    id; the notebook's own metadata votes too. The most voted known exercise wins.
    """
    votes: dict[str, int] = {}

    def vote(name: Any) -> None:
        if isinstance(name, str) and name in checks.EXERCISES:
            votes[name] = votes.get(name, 0) + 1

    meta = nb.get("metadata", {}) if isinstance(nb, dict) else {}
    if isinstance(meta, dict) and isinstance(meta.get("posegraph_lesson"), dict):
        vote(meta["posegraph_lesson"].get("exercise"))
    for cell in nb.get("cells", []) if isinstance(nb, dict) else []:
        if not isinstance(cell, dict):
            continue
        cm = cell.get("metadata", {})
        if isinstance(cm, dict) and isinstance(cm.get("posegraph_lesson"), dict):
            vote(cm["posegraph_lesson"].get("exercise"))
        cid = cell.get("id")
        if isinstance(cid, str) and "-" in cid:
            vote(cid.split("-", 1)[0])
    if not votes:
        return None
    return max(votes.items(), key=lambda kv: kv[1])[0]


def _is_check_cell(cell: dict, exercise: str) -> bool:
    meta = cell.get("metadata", {}).get("posegraph_lesson", {})
    if isinstance(meta, dict) and meta.get("role") == "check":
        return True
    cid = cell.get("id", "")
    return isinstance(cid, str) and cid.startswith(exercise + "-") and cid.endswith("-check")


def student_cells(nb: dict, exercise: str) -> list[tuple[int, str, str]]:
    """(position, id, source) of the code cells the grader runs: every code cell but the check cells."""
    out = []
    for k, cell in enumerate(nb.get("cells", [])):
        if not isinstance(cell, dict) or cell.get("cell_type") != "code" or _is_check_cell(cell, exercise):
            continue
        src = cell.get("source", "")
        if isinstance(src, list):
            src = "".join(str(s) for s in src)
        out.append((k, str(cell.get("id", "")), str(src)))
    return out


def _read_notebook(path: Path) -> tuple[dict | None, str]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        return None, f"cannot read the file ({type(exc).__name__}: {exc})"
    try:
        nb = json.loads(text)
    except json.JSONDecodeError as exc:
        return None, f"not valid notebook JSON ({exc})"
    if not isinstance(nb, dict) or not isinstance(nb.get("cells"), list):
        return None, "not a Jupyter notebook (no list of cells)"
    if nb.get("nbformat") != 4:
        return None, f"unsupported notebook format {nb.get('nbformat')!r} (need nbformat 4)"
    return nb, ""


# --------------------------------------------------------------------------------------------------
# The kernel
# --------------------------------------------------------------------------------------------------


def _kernel_env(workdir: Path) -> dict[str, str]:
    env = dict(os.environ)
    for key in ("POSEGRAPH_LESSON_STRICT", "NBGRADER_EXECUTION", "JPY_PARENT_PID"):
        env.pop(key, None)
    env.update({
        "MPLBACKEND": "Agg",
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "PYDEVD_DISABLE_FILE_VALIDATION": "1",
        "JUPYTER_PLATFORM_DIRS": "1",
        "IPYTHONDIR": str(workdir / ".ipython"),
        "PYTHONDONTWRITEBYTECODE": "1",
    })
    return env


class Kernel:
    """A fresh IPython kernel in its own process group under resource limits, driven over ZMQ.

    Parameters
    ----------
    workdir : Path
        Working directory of the kernel (also holds the connection file and ipc sockets).
    memory_mib : float
        Address-space limit (``RLIMIT_AS``); 0 for none.
    cpu_seconds : int
        CPU-time limit (``RLIMIT_CPU``); 0 for none.
    """

    def __init__(self, workdir: Path, memory_mib: float, cpu_seconds: int, zygote: Zygote | None = None) -> None:
        from jupyter_client import BlockingKernelClient
        from jupyter_client.connect import write_connection_file

        n = len(list(workdir.glob("kernel*.json")))
        conn = workdir / f"kernel{n}.json"
        write_connection_file(str(conn), ip=str(workdir / f"k{n}"), transport="ipc",
                              key=secrets.token_hex(16).encode())
        mem = int(memory_mib * 2**20)
        self.proc: subprocess.Popen | None = None
        self.log = None
        if zygote is not None:
            self.pid = zygote.spawn(conn, workdir, _kernel_env(workdir), workdir / f"kernel{n}.log", mem,
                                    int(cpu_seconds))
        else:
            cmd = [
                sys.executable, "-c", _LAUNCHER, str(mem), str(int(cpu_seconds)),
                "-m", "ipykernel_launcher", "-f", str(conn), "--HistoryManager.enabled=False",
            ]
            self.log = open(workdir / f"kernel{n}.log", "wb")  # noqa: SIM115 - closed in kill()
            self.proc = subprocess.Popen(cmd, cwd=workdir, env=_kernel_env(workdir), stdin=subprocess.DEVNULL,
                                         stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)
            self.pid = self.proc.pid
        self.client = BlockingKernelClient()
        self.client.load_connection_file(str(conn))
        self.client.start_channels(shell=True, iopub=False, stdin=False, hb=False, control=False)

    def alive(self) -> bool:
        if self.proc is not None:
            return self.proc.poll() is None
        try:
            os.kill(self.pid, 0)  # a forked kernel is reaped by the fork server as soon as it exits
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def _wait(self, msg_id: str, deadline: float) -> Reply:
        while True:
            if not self.alive():
                return Reply("died", "", "the kernel process exited")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return Reply("timeout")
            try:
                msg = self.client.shell_channel.get_msg(timeout=min(0.1, remaining))
            except queue.Empty:
                continue
            if msg.get("parent_header", {}).get("msg_id") != msg_id:
                continue
            content = msg.get("content", {})
            return Reply(str(content.get("status", "error")), str(content.get("ename", ""))[:200],
                         str(content.get("evalue", ""))[:300])

    def wait_ready(self, deadline: float) -> Reply:
        """Block until the kernel answers a kernel_info request."""
        return self._wait(self.client.kernel_info(), deadline)

    def run(self, code: str, deadline: float) -> Reply:
        """Execute ``code``; on a timeout interrupt it and wait up to 3 s more for the reply.

        Returns the reply, or ``timeout`` (the kernel was interrupted and answered: still usable),
        ``hung`` (it did not answer the interrupt: kill it) or ``died``.
        """
        msg_id = self.client.execute(code, silent=False, store_history=False, allow_stdin=False,
                                     stop_on_error=False)
        reply = self._wait(msg_id, deadline)
        if reply.status != "timeout":
            return reply
        try:
            os.kill(self.pid, signal.SIGINT)
        except ProcessLookupError:
            return Reply("died")
        after = self._wait(msg_id, time.monotonic() + 3.0)
        if after.status in ("died",):
            return after
        return Reply("timeout" if after.status != "timeout" else "hung")

    def kill(self) -> None:
        """Kill the kernel's whole process group and close the channels."""
        try:
            os.killpg(self.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if self.proc is not None:
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        else:
            end = time.monotonic() + 5.0
            while self.alive() and time.monotonic() < end:
                time.sleep(0.01)
        self.client.stop_channels()
        if self.log is not None:
            self.log.close()


# --------------------------------------------------------------------------------------------------
# Grading one submission
# --------------------------------------------------------------------------------------------------


def _fail(task: checks.Task, what: str, why: str) -> checks.TaskResult:
    return checks.TaskResult(task, [checks.Line(what, False, why)])


def _load_outputs(outp: Path, n_cases: int, n_out: int) -> list[checks.Output] | str:
    """The raw outputs a grader cell saved (never unpickled), or a reason they are unusable."""
    npz, errs = outp, Path(str(outp) + ".json")
    if not npz.is_file() or not errs.is_file():
        return "the grader's cell wrote no results"
    if npz.stat().st_size > MAX_OUTPUT_BYTES or errs.stat().st_size > MAX_OUTPUT_BYTES:
        return "the results are too large"
    try:
        errors = json.loads(errs.read_text(encoding="utf-8"))
        if not isinstance(errors, dict):
            raise ValueError("errors must be a JSON object")
        outs: list[checks.Output] = []
        with np.load(npz, allow_pickle=False) as data:
            for k in range(n_cases):
                if str(k) in errors:
                    outs.append(str(errors[str(k)])[:300])
                    continue
                keys = [f"c{k}_{m}" for m in range(n_out)]
                if not all(key in data.files for key in keys):
                    outs.append("returned nothing")
                    continue
                parts = [np.asarray(data[key]) for key in keys]
                if any(p.dtype.kind not in "fiub" for p in parts):
                    outs.append("returned something that is not a number or an array of numbers")
                    continue
                outs.append([p.astype(float) for p in parts])
        return outs
    except (OSError, ValueError) as exc:
        return f"the results could not be read ({type(exc).__name__})"


class _Session:
    """The kernel(s) of one submission: runs the student cells, then the grader cells, with restarts."""

    def __init__(self, result: GradeResult, workdir: Path, cells: list[tuple[int, str, str]],
                 timeout: float, memory_mib: float, zygote: Zygote | None = None) -> None:
        self.result, self.workdir, self.cells = result, workdir, cells
        self.zygote = zygote
        self.memory_mib = memory_mib
        self.t0 = time.monotonic()
        self.deadline = self.t0 + timeout
        self.reserve = min(60.0, max(2.0, timeout / 4))  # kept for the grader cells
        self.cpu = int(timeout) + 10
        self.skip: set[int] = set()
        self.kernel: Kernel | None = None
        self.restarts = 0

    def note(self, flag: str, text: str) -> None:
        self.result.flags.add(flag)
        if text not in self.result.notes:
            self.result.notes.append(text)

    def _cell_name(self, pos: int, cid: str) -> str:
        return f"cell {pos + 1}" + (f" (id {cid})" if cid else "")

    def start(self) -> bool:
        """A kernel with the student's cells run; False when no usable kernel is left."""
        while self.restarts <= MAX_RESTARTS:
            if time.monotonic() >= self.deadline:
                self.note("timeout", "the time limit ran out")
                return False
            self.kernel = Kernel(self.workdir, self.memory_mib, self.cpu, self.zygote)
            ready = self.kernel.wait_ready(min(self.deadline, time.monotonic() + 60.0))
            if ready.status != "ok":
                self.note("kernel died", f"the kernel did not start ({ready.status} {ready.evalue})".strip())
                self.stop()
                return False
            culprit = self._run_student_cells()
            if culprit is None:
                return True
            self.skip.add(culprit)
            self.stop()
            self.restarts += 1
        self.note("kernel died", "gave up after restarting the kernel twice")
        return False

    def _run_student_cells(self) -> int | None:
        """Run the student's cells; the index of a cell that killed or hung the kernel, else None."""
        assert self.kernel is not None
        phase_end = self.deadline - self.reserve
        for n, (pos, cid, src) in enumerate(self.cells):
            if n in self.skip or not src.strip():
                continue
            reply = self.kernel.run(src, max(phase_end, time.monotonic() + 0.5))
            name = self._cell_name(pos, cid)
            if reply.status == "ok":
                continue
            if reply.status == "error":
                what = f"{reply.ename}: {reply.evalue}" if reply.ename else "an error"
                self.note("error", f"{name} raised {what}")
            elif reply.status == "timeout":
                self.note("timeout", f"{name} ran past the time limit and was interrupted")
            elif reply.status == "hung":
                self.note("timeout", f"{name} ran past the time limit and ignored the interrupt; "
                          "the kernel was killed and restarted without it")
                return n
            elif reply.status == "died":
                self.note("kernel died", f"{name} killed the kernel ({reply.evalue}); it was restarted "
                          "without that cell")
                return n
            else:
                self.note("error", f"{name}: the kernel replied {reply.status!r}")
        return None

    def grade_task(self, task: checks.Task, cases: list[checks.Case], k: int, n_left: int) -> checks.TaskResult:
        """Run the grader cell of one task and judge its outputs here."""
        if self.kernel is None or not self.kernel.alive():
            if not self.start():
                return _fail(task, f"{task.function}() could be called", "no working kernel was left")
        assert self.kernel is not None
        inp = self.workdir / f"task{k}_in.pkl"
        outp = self.workdir / f"task{k}_out.npz"
        with open(inp, "wb") as f:
            pickle.dump([pickle.dumps(c.args) for c in cases], f)
        now = time.monotonic()
        budget = max(2.0, (self.deadline - now) / max(1, n_left))
        reply = self.kernel.run(_GRADER_CELL % (task.function, str(inp), str(outp), task.n_out),
                                min(self.deadline, now + budget) if self.deadline > now else now + 1.0)
        if reply.status == "ok":
            outs = _load_outputs(outp, len(cases), task.n_out)
            if isinstance(outs, str):
                return _fail(task, f"{task.function}() could be called on the grader's cases", outs)
            return checks.evaluate(task, cases, outs)
        what = f"{task.function}() could be called on the grader's cases"
        if reply.status in ("hung", "died"):
            self.stop()
            self.restarts += 1
            flag = "kernel died" if reply.status == "died" else "timeout"
            self.note(flag, f"calling {task.function}() {'killed' if flag == 'kernel died' else 'hung'} the kernel")
            return _fail(task, what, "the kernel died" if reply.status == "died" else "it never returned")
        if reply.status == "timeout":
            self.note("timeout", f"calling {task.function}() ran past its time budget")
            return _fail(task, what, f"it did not return within {budget:.0f} s")
        self.note("error", f"the grader's cell for {task.function}() failed ({reply.ename})")
        return _fail(task, what, f"the call failed: {reply.ename}: {reply.evalue}")

    def stop(self) -> None:
        if self.kernel is not None:
            self.kernel.kill()
            self.kernel = None


def grade_notebook(path: str | Path, *, root: str | Path | None = None, timeout: float = 300.0,
                   memory_mib: float = 2048.0, seed: int | None = None,
                   zygote: Zygote | None = None) -> GradeResult:
    """Grade one submission (never raises for a bad submission; see the module docstring).

    Parameters
    ----------
    path : path to the ``.ipynb``
    root : folder the submission name is relative to (default: the file's folder)
    timeout : wall-clock seconds for the whole submission
    memory_mib : address-space limit of the kernel
    seed : seed of the test cases (default: a fresh secret one)
    zygote : fork server to start kernels from (default: start ``python -m ipykernel_launcher``)
    """
    path = Path(path)
    name = path.relative_to(root).as_posix() if root is not None else path.name
    result = GradeResult(name)
    t_start = time.monotonic()
    nb, problem = _read_notebook(path)
    if nb is None:
        result.flags.add("invalid")
        result.notes.append(problem)
        return result
    exercise = identify(nb)
    if exercise is None:
        result.flags.add("invalid")
        result.notes.append("unknown exercise: no cell carries this course's exercise metadata or cell ids")
        return result
    tasks = checks.EXERCISES[exercise]
    result.exercise, result.max = exercise, checks.max_points(exercise)
    result.points = {t.column: 0 for t in tasks}
    result.seed = secrets.randbits(32) if seed is None else int(seed)
    rng = np.random.default_rng(result.seed)
    cells = student_cells(nb, exercise)
    workdir = Path(tempfile.mkdtemp(prefix="pgl_grade_"))
    session = _Session(result, workdir, cells, timeout, memory_mib, zygote)
    try:
        shutil.copyfile(path, workdir / "submission.ipynb")  # the throw-away copy
        session.start()
        for k, task in enumerate(tasks):
            cases = task.make_cases(rng)
            if time.monotonic() >= session.deadline:
                session.note("timeout", "the time limit ran out before every task was graded")
                tr = _fail(task, f"{task.function}() could be called", "no time was left")
            else:
                tr = session.grade_task(task, cases, k, len(tasks) - k)
            result.tasks.append(tr)
            result.points[task.column] = tr.points
    except Exception as exc:  # noqa: BLE001 - a grader bug must not stop the run; it is reported
        session.note("error", f"the grader failed on this submission ({type(exc).__name__}: {exc})")
    finally:
        session.stop()
        shutil.rmtree(workdir, ignore_errors=True)
        result.seconds = time.monotonic() - t_start
    return result


# --------------------------------------------------------------------------------------------------
# A folder
# --------------------------------------------------------------------------------------------------


def _columns(results: Sequence[GradeResult]) -> list[str]:
    seen = {r.exercise for r in results if r.exercise}
    return [t.column for ex, tasks in checks.EXERCISES.items() if ex in seen for t in tasks]


def feedback_dir(out_csv: str | Path) -> Path:
    """Where the feedback files go: ``<csv stem>_feedback/`` beside the CSV."""
    out = Path(out_csv)
    return out.with_name(out.stem + "_feedback")


def feedback_name(submission: str) -> str:
    """File name of a submission's feedback (its relative path with ``/`` as ``__``)."""
    return submission.replace("/", "__") + ".txt"


def write_outputs(results: Sequence[GradeResult], out_csv: str | Path) -> None:
    """Write the CSV and the feedback files."""
    out = Path(out_csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    cols = _columns(results)
    with open(out, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["submission", "exercise", *cols, "total", "max", "status"])
        for r in results:
            row = [r.submission, r.exercise] + [r.points.get(c, "") for c in cols]
            w.writerow(row + [r.total, r.max if r.exercise else "", r.status])
    fb = feedback_dir(out)
    fb.mkdir(exist_ok=True)
    for r in results:
        (fb / feedback_name(r.submission)).write_text(r.feedback(), encoding="utf-8")


def _inside(child: Path, parent: Path) -> bool:
    try:
        child.resolve().relative_to(parent.resolve())
        return True
    except ValueError:
        return False


def grade_folder(folder: str | Path, out_csv: str | Path, *, timeout: float = 300.0, memory_mib: float = 2048.0,
                 jobs: int = 1, seed: int | None = None, progress: bool = False,
                 fork: bool = True) -> list[GradeResult]:
    """Grade every notebook under ``folder`` and write the CSV and feedback files.

    With ``fork`` (the default, where the OS has ``fork``) kernels are forked from one pre-imported
    fork server (:class:`Zygote`); otherwise each is started as ``python -m ipykernel_launcher``.

    Raises
    ------
    ValueError
        When the folder does not exist, or the output would land inside it.
    """
    root = Path(folder)
    if not root.is_dir():
        raise ValueError(f"submissions folder {root} does not exist")
    out = Path(out_csv)
    if _inside(out.parent, root) or _inside(feedback_dir(out), root):
        raise ValueError(f"the output {out} is inside the submissions folder {root}; write it elsewhere "
                         "(the grader never writes into the submissions)")
    if timeout <= 0 or jobs < 1 or memory_mib < 0:
        raise ValueError("timeout must be > 0, jobs >= 1 and memory >= 0")
    paths = find_submissions(root)
    if any(b"ex03_jacobians" in p.read_bytes() for p in paths):
        from . import symbolic

        symbolic.lambdify_jacobians()  # derive the SymPy reference once, before the threads need it
    zygote = Zygote() if fork and hasattr(os, "fork") else None

    def one(p: Path) -> GradeResult:
        r = grade_notebook(p, root=root, timeout=timeout, memory_mib=memory_mib, seed=seed, zygote=zygote)
        if progress:
            print(f"{r.submission}: {r.exercise or '-'} {r.total}/{r.max} {r.status} ({r.seconds:.1f} s)",
                  flush=True)
        return r

    try:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            results = list(pool.map(one, paths))
    finally:
        if zygote is not None:
            zygote.close()
    write_outputs(results, out)
    return results


def main_grade(args: Any) -> int:
    """The ``grade`` command: ``args.submissions``, ``args.out``, ``args.timeout``, ``args.memory``, ``args.jobs``."""
    try:
        results = grade_folder(args.submissions, args.out, timeout=float(args.timeout),
                               memory_mib=float(args.memory), jobs=int(args.jobs), progress=True)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"graded {len(results)} submissions -> {args.out} (feedback in {feedback_dir(args.out)}/)")
    return 0
