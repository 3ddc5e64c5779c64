"""A confined IPython kernel driven over ZMQ, and the fork server that starts kernels quickly.

Kernels are forked from one fork server per grading run (:class:`Zygote`) that has imported IPython,
NumPy, SciPy and this package once: a new process and a new kernel for every submission without
paying ~3 s of imports each time. Without it (``fork=False``) each kernel is started as
``python -m posegraph_lesson.grading.sandbox ... -m ipykernel_launcher``. Either way the kernel is
guarded and confined by :mod:`posegraph_lesson.grading.sandbox` before it runs any cell, and talks
to the grader over Unix sockets in its own folder.
"""

from __future__ import annotations

import atexit
import functools
import json
import os
import queue
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from . import sandbox

#: Modules the fork server imports before forking (what the exercises' setup cells import).
PRELOAD = ("numpy", "scipy.sparse", "scipy.sparse.linalg", "scipy.linalg", "posegraph_lesson",
           "posegraph_lesson.exercises.checks", "posegraph_lesson.exercises", "posegraph_lesson.optimize.linearize",
           "posegraph_lesson.optimize.solvers", "posegraph_lesson.optimize.gauge", "posegraph_lesson.core.synthetic")
_KERNEL_ARGS = ("--HistoryManager.enabled=False",)


#: Variables of the grader's environment a kernel inherits (besides LC_*): locale and time zone only.
ENV_ALLOWED = ("LANG", "LANGUAGE", "TZ")


@functools.cache
def package_path() -> str:
    """A folder holding only a link to the package the grader itself runs, for the kernels' ``PYTHONPATH``.

    A kernel then imports the very package the grader imports (a worktree on ``PYTHONPATH``, an editable
    install or site-packages), and nothing else beside it is on its path.
    """
    folder = tempfile.mkdtemp(prefix="pgl_package_")
    os.symlink(Path(__file__).resolve().parents[1], Path(folder) / "posegraph_lesson")
    atexit.register(shutil.rmtree, folder, True)
    return folder


def kernel_env(workdir: Path) -> dict[str, str]:
    """The kernel's environment: an allow-list (never the instructor's variables), every cache in ``workdir``."""
    env = {k: v for k, v in os.environ.items() if k in ENV_ALLOWED or k.startswith("LC_")}
    env.setdefault("LANG", "C.UTF-8")
    env.update({
        "PATH": os.pathsep.join((str(Path(sys.executable).parent), "/usr/local/bin", "/usr/bin", "/bin")),
        "HOME": str(workdir),
        "PYTHONPATH": package_path(),
        "PYTHONNOUSERSITE": "1",
        "MPLBACKEND": "Agg",
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "NUMEXPR_NUM_THREADS": "1",
        "VECLIB_MAXIMUM_THREADS": "1",
        "PYDEVD_DISABLE_FILE_VALIDATION": "1",
        "JUPYTER_PLATFORM_DIRS": "1",
        "PYTHONDONTWRITEBYTECODE": "1",
        "IPYTHONDIR": str(workdir / ".ipython"),
        "MPLCONFIGDIR": str(workdir / ".matplotlib"),
        "JUPYTER_RUNTIME_DIR": str(workdir / ".jupyter"),
        "JUPYTER_DATA_DIR": str(workdir / ".jupyter"),
        "JUPYTER_CONFIG_DIR": str(workdir / ".jupyter"),
        "XDG_CACHE_HOME": str(workdir / ".cache"),
        "XDG_CONFIG_HOME": str(workdir / ".config"),
        "TMPDIR": str(workdir / "tmp"),
    })
    return env


def _become_kernel(req: dict) -> None:
    """In the forked child: confine, then run the IPython kernel in this very process."""
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    sandbox.redirect_output(req["log"])
    sandbox.confine(sandbox.Policy.from_json(req["policy"]))
    sys.argv = ["ipykernel_launcher", "-f", req["conn"], *_KERNEL_ARGS]
    from ipykernel.kernelapp import launch_new_instance

    launch_new_instance()


def _fork_one(req: dict) -> int:
    """Fork a guard that forks the kernel; the kernel's pid (0 if it failed)."""
    r, w = os.pipe()
    if os.fork() == 0:
        os.close(r)
        null = os.open(os.devnull, os.O_RDWR)  # let go of the fork server's request and reply pipes
        os.dup2(null, 0)
        os.dup2(null, 1)
        os.close(null)

        def report(pid: int) -> None:
            os.write(w, f"{pid}\n".encode())
            os.close(w)

        def kernel() -> None:
            os.close(w)
            _become_kernel(req)

        sandbox.start_guarded(kernel, report)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        text = f.readline().decode().strip()
    return int(text) if text.isdigit() else 0


def serve(preload: Sequence[str]) -> None:
    """The fork server's loop: one JSON request per stdin line, one ``{"pid": ...}`` reply per line."""
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the guards are reaped automatically
    import ipykernel.kernelapp  # noqa: F401 - imported once, before the forks

    for mod in preload:
        try:
            __import__(mod)
        except Exception:  # noqa: BLE001 - a module that fails to import is simply not preloaded
            pass
    for line in sys.stdin:
        pid = _fork_one(json.loads(line))
        sys.stdout.write(json.dumps({"pid": pid}) + "\n")
        sys.stdout.flush()


class Zygote:
    """The fork server of one grading run; thread safe."""

    def __init__(self, preload: Sequence[str] = PRELOAD) -> None:
        self._lock = threading.Lock()
        self._tmp = Path(tempfile.mkdtemp(prefix="pgl_zygote_"))
        self.proc = subprocess.Popen([sys.executable, "-m", __name__, *preload], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     env=kernel_env(self._tmp), cwd=self._tmp, start_new_session=True)

    def spawn(self, conn: Path, cwd: Path, env: dict[str, str], log: Path, policy: sandbox.Policy) -> int:
        """Fork a confined kernel; its pid (also its process group and session id)."""
        req = {"conn": str(conn), "cwd": str(cwd), "env": env, "log": str(log), "policy": policy.to_json()}
        with self._lock:
            if self.proc.poll() is not None or self.proc.stdin is None or self.proc.stdout is None:
                raise RuntimeError("the grader's fork server has exited")
            self.proc.stdin.write((json.dumps(req) + "\n").encode())
            self.proc.stdin.flush()
            line = self.proc.stdout.readline()
        pid = int(json.loads(line)["pid"]) if line else 0
        if pid <= 0:
            raise RuntimeError("the grader's fork server could not start a kernel")
        return pid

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


#: Largest message the grader accepts from a kernel, and how many it queues: a kernel sending more is
#: cut off (its cells then time out), it never fills the grader's memory.
MAX_MESSAGE_BYTES = 4 * 2**20
MAX_QUEUED_MESSAGES = 32


@functools.cache
def _client_context():
    import zmq

    ctx = zmq.Context()
    ctx.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
    ctx.setsockopt(zmq.RCVHWM, MAX_QUEUED_MESSAGES)
    ctx.setsockopt(zmq.SNDTIMEO, 2000)  # a send to a kernel that was cut off fails instead of blocking
    return ctx


@dataclass
class Reply:
    """What came of executing one cell: the kernel's reply status, or ``timeout`` / ``hung`` / ``died``."""

    status: str
    ename: str = ""
    evalue: str = ""


class Kernel:
    """A fresh confined IPython kernel in its own process group, driven over ZMQ (Unix sockets).

    Parameters
    ----------
    workdir : Path
        The kernel's own folder: its working directory, the only place it may write; holds the
        connection file and the sockets.
    memory_mib : float
        Address-space limit (``RLIMIT_AS``); 0 for none.
    cpu_seconds : int
        CPU-time limit (``RLIMIT_CPU``); 0 for none.
    zygote : Zygote, optional
        Fork server to start the kernel from (default: a new ``python -m ...sandbox`` process).
    """

    def __init__(self, workdir: Path, memory_mib: float, cpu_seconds: int, zygote: Zygote | None = None) -> None:
        from jupyter_client import BlockingKernelClient
        from jupyter_client.connect import write_connection_file

        # The grader's files for this kernel go in a folder of a fresh random name: an earlier kernel of the
        # same submission may have planted links in the workdir under any name it could predict.
        own = workdir / secrets.token_hex(16)  # unguessable, and listed by nobody but this kernel
        own.mkdir(mode=0o700)
        self.own = own
        conn = own / "connection.json"
        (workdir / "tmp").mkdir(exist_ok=True)
        write_connection_file(str(conn), ip=str(own / "k"), transport="ipc", key=secrets.token_hex(16).encode())
        policy = sandbox.Policy((*sandbox.readable_paths(), package_path()), (str(workdir),),
                                int(memory_mib * 2**20), int(cpu_seconds))
        log = own / "kernel.log"
        self.proc: subprocess.Popen | None = None
        if zygote is not None:
            self.pid = zygote.spawn(conn, workdir, kernel_env(workdir), log, policy)
        else:
            cmd = [sys.executable, "-m", sandbox.__name__, json.dumps(policy.to_json()), str(log), "--",
                   "-m", "ipykernel_launcher", "-f", str(conn), *_KERNEL_ARGS]
            self.proc = subprocess.Popen(cmd, cwd=workdir, env=kernel_env(workdir), stdin=subprocess.DEVNULL,
                                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True)
            assert self.proc.stdout is not None
            line = self.proc.stdout.readline().strip()
            self.pid = int(line) if line.isdigit() else 0
            if self.pid <= 0:
                raise RuntimeError("the kernel's guard did not start")
        self.client = BlockingKernelClient(context=_client_context())
        self.client.load_connection_file(str(conn))
        self.client.start_channels(shell=True, iopub=False, stdin=False, hb=False, control=False)

    def alive(self) -> bool:
        try:
            os.kill(self.pid, 0)  # the kernel's guard reaps it as soon as it exits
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
        """Block until the kernel answers a kernel_info request, then remove its socket files.

        The grader's shell connection is established by then and lives on; with the files gone no other
        process (another kernel above all) can connect to any of this kernel's channels, whatever it knows.
        """
        reply = self._wait(self.client.kernel_info(), deadline)
        if reply.status == "ok":
            for entry in os.scandir(self.own):
                if entry.name != "kernel.log":
                    os.unlink(entry.path)
        return reply

    def run(self, code: str, deadline: float) -> Reply:
        """Execute ``code``; on a timeout interrupt it and wait up to 3 s more for the reply.

        Returns the reply, or ``timeout`` (the kernel was interrupted and answered: still usable),
        ``hung`` (it did not answer the interrupt: kill it) or ``died``.
        """
        import zmq

        try:
            msg_id = self.client.execute(code, silent=True, store_history=False, allow_stdin=False,
                                         stop_on_error=False)
        except zmq.Again:  # the channel was cut off (the kernel sent an oversized message): kill it
            return Reply("hung", "", "the kernel's channel was cut off (it sent a message over the size limit)")
        reply = self._wait(msg_id, deadline)
        if reply.status != "timeout":
            return reply
        try:
            os.kill(self.pid, signal.SIGINT)
        except ProcessLookupError:
            return Reply("died")
        after = self._wait(msg_id, time.monotonic() + 3.0)
        if after.status == "died":
            return after
        return Reply("timeout" if after.status != "timeout" else "hung")

    def kill(self) -> None:
        """Kill the kernel's whole process group (its guard reaps any escapee) and close the channels."""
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


if __name__ == "__main__":
    serve(sys.argv[1:])
