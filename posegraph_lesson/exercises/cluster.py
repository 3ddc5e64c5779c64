"""Grade a folder on a Dask cluster: ``python -m posegraph_lesson grade DIR --scheduler ADDRESS``.

How a run goes
--------------
1. Here (the client) the folder is read exactly as for a local run: every submission is copied into a
   private work area before anything is graded, and the same argument checks apply.
2. ``--scheduler local:N`` starts a :class:`distributed.LocalCluster` of N single-threaded worker
   processes on this machine; any other value is the address of a running scheduler
   (``tcp://host:8786``), whose workers were started with ``dask worker``, dask-jobqueue or the like.
3. Before the first submission every worker is asked for a fingerprint of its copy of this package
   (a hash of its source: a worker with another version would grade differently) and its sandbox;
   a mismatch, or with ``require_sandbox`` a worker without Landlock, stops the run before it starts.
   A worker that joins later is checked again on each submission it receives (its row then says
   ``error`` and why, and nothing of the submission runs there).
4. Each submission's bytes go to a worker, which grades it with the same per-submission function as
   ``--jobs`` (the same kernel confinement, limits and timeouts). Each worker process owns one fork
   server and one private work folder, set up by a worker plugin when it starts.
5. Rows and feedback files are written here as results arrive; only about two submissions per
   worker thread are in flight, so a large class never sits in the scheduler's memory.

A lost worker
-------------
Dask's scheduler gives a submission whose worker died to another worker; ``local:N`` allows one
such retry (``distributed.scheduler.allowed-failures: 1``) and keeps queued submissions off the
workers (``worker-saturation: 1.0``), so a dead worker costs only the submissions it was running.
After a second loss the row says ``error`` with the reason. A remote scheduler applies its own
settings (start it with the same two, see the instructor guide).
"""

from __future__ import annotations

import functools
import hashlib
import logging
import secrets
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import dask
from distributed import Client, Future, LocalCluster, as_completed, get_worker
from distributed.diagnostics.plugin import WorkerPlugin
from distributed.scheduler import KilledWorker

from . import sandbox
from .catalogue import max_points
from .grader import _check_arguments, _private_copies, grade_notebook
from .kernel import Zygote
from .progress import Progress
from .report import GradeResult, write_outputs
from .submissions import find_submissions, identify, identify_by_functions, read_notebook

PLUGIN = "posegraph-lesson-grader"
#: Scheduler settings of ``local:N`` (and the ones the guide asks a remote scheduler to start with).
SCHEDULER_CONFIG = {"distributed.scheduler.allowed-failures": 1, "distributed.scheduler.worker-saturation": 1.0}
#: Submissions in flight per worker thread.
IN_FLIGHT = 2


@dataclass(frozen=True)
class GradeOptions:
    """How every submission of a run is graded (travels to the workers with each submission)."""

    timeout: float = 300.0
    memory_mib: float = 2048.0
    seed: int | None = None
    fork: bool = True
    require_sandbox: bool = False


@functools.cache
def fingerprint() -> str:
    """A hash of this package's source: equal on two machines when they grade the same way."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def worker_facts() -> dict[str, Any]:
    """What the client checks on each worker before a run (called there by ``Client.run``)."""
    return {"fingerprint": fingerprint(), "landlock": sandbox.landlock_abi(), "sandbox": sandbox.sandbox_status()}


def refusal(facts: dict[str, Any], expected: str, require_sandbox: bool) -> str:
    """Why a worker with these facts must not grade ("" when it may)."""
    if facts["fingerprint"] != expected:
        return (f"it runs another copy of posegraph_lesson (source {facts['fingerprint']}, the client's "
                f"{expected}); install the same version on every worker")
    if require_sandbox and facts["landlock"] <= 0:
        return f"--require-sandbox: {facts['sandbox']}"
    return ""


# --------------------------------------------------------------------------------------------------
# On each worker
# --------------------------------------------------------------------------------------------------


class GraderPlugin(WorkerPlugin):
    """A worker process's fork server and private work folder, shared by its threads."""

    name = PLUGIN

    def __init__(self, fork: bool = True, ignore_sigint: bool = False) -> None:
        self.fork, self.ignore_sigint = fork, ignore_sigint

    def setup(self, worker: Any) -> None:
        if self.ignore_sigint and threading.current_thread() is threading.main_thread():
            # A worker of local:N shares the client's terminal: Ctrl-C is the client's to handle.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        self.facts = worker_facts()
        self.work = Path(tempfile.mkdtemp(prefix="pgl_grading_"))  # mode 0700
        self.zygote = Zygote() if self.fork and hasattr(__import__("os"), "fork") else None
        self._symbolic = threading.Lock()

    def prepare(self, data: bytes) -> None:
        """Derive the SymPy reference once per process, before two threads need it at once."""
        if b"jacobian_A" in data:
            with self._symbolic:
                from .. import symbolic

                symbolic.lambdify_jacobians()

    def teardown(self, worker: Any) -> None:
        if self.zygote is not None:
            self.zygote.close()
        shutil.rmtree(self.work, ignore_errors=True)


def grade_bytes(name: str, data: bytes, options: GradeOptions, *, zygote: Zygote | None,
                work: Path) -> GradeResult:
    """Grade one submission given as bytes, exactly as the local grader does (never raises)."""
    folder = Path(tempfile.mkdtemp(prefix="submission_", dir=work))
    try:
        path = folder / "submission.ipynb"
        path.write_bytes(data)
        return grade_notebook(path, name=name, timeout=options.timeout, memory_mib=options.memory_mib,
                              seed=options.seed, zygote=zygote, work=work)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


Grade = Callable[..., GradeResult]


def grade_on_worker(grade: Grade, name: str, data: bytes, options: GradeOptions, expected: str) -> GradeResult:
    """The task a worker runs: check this worker, then grade the bytes with its fork server."""
    plugin: GraderPlugin = get_worker().plugins[PLUGIN]
    why = refusal(plugin.facts, expected, options.require_sandbox)
    if why:
        result = GradeResult(name, sandbox=plugin.facts["sandbox"])
        result.note("error", f"not graded on worker {get_worker().address}: {why}")
        return result
    plugin.prepare(data)
    return grade(name, data, options, zygote=plugin.zygote, work=plugin.work)


# --------------------------------------------------------------------------------------------------
# On the client
# --------------------------------------------------------------------------------------------------


def parse_scheduler(spec: str) -> int | str:
    """``local:N`` -> N (worker processes to start here); anything else is a scheduler's address."""
    if spec.startswith("local:"):
        n = spec.removeprefix("local:")
        if not n.isdigit() or int(n) < 1:
            raise ValueError(f"--scheduler {spec}: local:N needs a number of workers N >= 1")
        return int(n)
    if not spec.strip():
        raise ValueError("--scheduler needs a scheduler address (tcp://host:8786) or local:N")
    return spec


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Ignore Ctrl-C in this (main) thread for the duration: processes started meanwhile keep ignoring it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@contextmanager
def connect(spec: str, connect_timeout: float = 30.0) -> Iterator[Client]:
    """A client of the scheduler ``spec`` names (a LocalCluster for ``local:N``, closed afterwards)."""
    target = parse_scheduler(spec)
    if isinstance(target, int):
        with dask.config.set(SCHEDULER_CONFIG), _sigint_ignored():  # the workers inherit SIG_IGN
            cluster = LocalCluster(n_workers=target, threads_per_worker=1, processes=True, memory_limit=0,
                                   host="127.0.0.1", dashboard_address=None, silence_logs=logging.CRITICAL,
                                   scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})  # no fixed port
        try:
            with Client(cluster, set_as_default=False) as client:
                yield client
        finally:
            cluster.close()
        return
    try:
        client = Client(target, timeout=connect_timeout, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ValueError(f"cannot reach the Dask scheduler at {target} ({type(exc).__name__}: {exc})") from exc
    with client:
        yield client


def check_workers(client: Client, require_sandbox: bool, wait: float = 60.0) -> dict[str, dict[str, Any]]:
    """Every worker's facts; ValueError naming the workers that must not grade (or when none came)."""
    try:
        client.wait_for_workers(1, timeout=wait)
    except TimeoutError as exc:
        raise ValueError(f"no Dask worker joined the scheduler within {wait:.0f} s") from exc
    facts = client.run(worker_facts)
    bad = {a: why for a, f in facts.items() if (why := refusal(f, fingerprint(), require_sandbox))}
    if bad:
        raise ValueError("refusing to grade: " + "; ".join(f"worker {a}: {why}" for a, why in sorted(bad.items())))
    return facts


def lost(name: str, data: bytes, reason: str) -> GradeResult:
    """The row of a submission the cluster could not grade: its exercise (when known) with no points."""
    result = GradeResult(name)
    nb, _ = read_notebook(data)
    exercise = (identify(nb) or identify_by_functions(nb)[0]) if nb is not None else None
    if exercise:
        from .catalogue import EXERCISES

        result.exercise, result.max = exercise, max_points(exercise)
        result.points = {t.column: 0 for t in EXERCISES[exercise]}
    result.note("error", reason)
    return result


def outcome(future: Future, name: str, data: bytes) -> GradeResult:
    """A finished future's result, or the row saying why it has none."""
    if future.status == "finished":
        return future.result()
    try:
        exc = future.exception()
    except Exception as err:  # noqa: BLE001 - a cancelled future raises instead of returning its exception
        exc = err
    if isinstance(exc, KilledWorker):
        n = exc.allowed_failures + 1
        reason = (f"not graded: the Dask worker grading it died {'twice' if n == 2 else f'{n} times'} "
                  f"(last {exc.last_worker.address})")
    else:
        reason = f"not graded: the cluster failed on it ({type(exc).__name__}: {exc})"
    return lost(name, data, reason)


class _Run:
    """The submissions of one run going through the cluster, a bounded number at a time."""

    def __init__(self, client: Client, items: Sequence[tuple[str, Path]], options: GradeOptions,
                 grade: Grade) -> None:
        self.client, self.options, self.grade = client, options, grade
        self.todo = list(reversed(list(enumerate(items))))
        self.running: dict[str, tuple[int, str, bytes]] = {}
        self.stream = as_completed(loop=client.loop)
        self.token = secrets.token_hex(4)  # keys unique on a scheduler shared by several runs
        self._slots, self._slots_at = 0, -1e9

    def slots(self) -> int:
        """Submissions to keep in flight (re-read once a second: workers come and go)."""
        now = time.monotonic()
        if now - self._slots_at > 1.0:
            self._slots = IN_FLIGHT * max(1, sum(self.client.nthreads().values()))
            self._slots_at = now
        return self._slots

    def top_up(self) -> None:
        while self.todo and len(self.running) < self.slots():
            k, (name, path) = self.todo.pop()
            data = path.read_bytes()
            fut = self.client.submit(grade_on_worker, self.grade, name, data, self.options, fingerprint(),
                                     key=f"grade-{self.token}-{k:06d}", pure=False)
            self.running[fut.key] = (k, name, data)
            self.stream.add(fut)

    def __iter__(self) -> Iterator[tuple[int, GradeResult]]:
        self.top_up()
        for fut in self.stream:
            k, name, data = self.running.pop(fut.key)
            result = outcome(fut, name, data)
            fut.release()
            self.top_up()
            yield k, result

    def cancel(self) -> None:
        self.client.cancel(list(self.stream.futures), force=True)


def _write_as_they_come(run: _Run, n: int, out: Path, progress: Progress | None) -> list[GradeResult]:
    results: list[GradeResult | None] = [None] * n
    try:
        for k, result in run:
            results[k] = result
            if progress is not None:
                progress.update(result)
    except KeyboardInterrupt:
        run.cancel()
        raise
    finally:
        if progress is not None:
            progress.close()
        write_outputs([r for r in results if r is not None], out)
    return [r for r in results if r is not None]


def _describe(facts: dict[str, dict[str, Any]]) -> str:
    kinds = sorted({f["sandbox"] for f in facts.values()})
    return f"{len(facts)} Dask worker{'s' if len(facts) != 1 else ''}; sandbox: " + " | ".join(kinds)


def grade_on_cluster(folder: str | Path, out_csv: str | Path, scheduler: str = "local:2", *,
                     options: GradeOptions = GradeOptions(), client: Client | None = None,
                     progress: bool = False, grade: Grade = grade_bytes) -> list[GradeResult]:
    """Grade every notebook under ``folder`` on a Dask cluster; the same CSV and feedback as a local run.

    Parameters
    ----------
    folder, out_csv : as for :func:`~posegraph_lesson.exercises.grader.grade_folder`
    scheduler : ``local:N`` or a scheduler's address (ignored when ``client`` is given)
    options : how each submission is graded (time and memory limits, seed, fork server, sandbox)
    client : an existing client (e.g. of a dask-jobqueue cluster), left open afterwards
    progress : show a progress bar on a terminal, one line per submission otherwise
    grade : the per-submission function the workers run

    Raises
    ------
    ValueError
        For the local grader's argument errors, an unreachable scheduler, no worker, or a worker that
        must not grade (another package version; no Landlock with ``options.require_sandbox``).
    KeyboardInterrupt
        After writing the CSV and feedback of the submissions that finished.
    """
    root, out = Path(folder), Path(out_csv)
    _check_arguments(root, out, options.timeout, 1, options.memory_mib, False)  # the sandbox: on each worker
    paths = find_submissions(root)
    work = Path(tempfile.mkdtemp(prefix="pgl_grading_"))  # mode 0700: the client's private copies
    try:
        items = _private_copies(paths, root, work)
        with _client(client, scheduler) as c:
            facts = check_workers(c, options.require_sandbox)
            if progress:
                print(_describe(facts), flush=True)
            local = client is None and isinstance(parse_scheduler(scheduler), int)
            c.register_plugin(GraderPlugin(options.fork, ignore_sigint=local), name=PLUGIN)
            try:
                bar = Progress(len(items)) if progress else None
                return _write_as_they_come(_Run(c, items, options, grade), len(items), out, bar)
            finally:
                _unregister(c)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _unregister(client: Client) -> None:
    """Tear the plugin down on the workers (its fork servers and work folders), as far as they answer."""
    try:
        client.unregister_worker_plugin(PLUGIN)
    except (KeyError, OSError, TimeoutError):  # a worker that is gone or restarting has nothing to tear down
        pass


@contextmanager
def _client(client: Client | None, scheduler: str) -> Iterator[Client]:
    if client is not None:
        yield client
    else:
        with connect(scheduler) as c:
            yield c
