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
import os
import secrets
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import dask
from distributed import Client, Future, LocalCluster, as_completed, get_worker
from distributed.diagnostics.plugin import WorkerPlugin
from distributed.scheduler import KilledWorker

from ..exercises.catalogue import EXERCISES, max_points
from ..exercises.plaintext import quote
from . import sandbox
from .grader import GradeOptions, _check_arguments, exercise_of, grade_submission, refused_result, submitted_exercises
from .kernel import Zygote
from .progress import Progress
from .report import Graded, GradeResult
from .results import ResultsWriter
from .submissions import Submission, find_submissions

PLUGIN = "posegraph-lesson-grader"
#: Scheduler settings of ``local:N`` (and the ones the guide asks a remote scheduler to start with).
SCHEDULER_CONFIG = {"distributed.scheduler.allowed-failures": 1, "distributed.scheduler.worker-saturation": 1.0}
#: Submissions in flight per worker thread.
IN_FLIGHT = 2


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
        self.zygote = Zygote() if self.fork and hasattr(os, "fork") else None

    def teardown(self, worker: Any) -> None:
        if self.zygote is not None:
            self.zygote.close()
        shutil.rmtree(self.work, ignore_errors=True)


Grade = Callable[..., Graded]


def grade_on_worker(grade: Grade, name: str, data: bytes, options: GradeOptions, expected: str,
                    require_sandbox: bool) -> Graded:
    """The task a worker runs: check this worker, then grade the bytes with its fork server."""
    plugin: GraderPlugin = get_worker().plugins[PLUGIN]
    why = refusal(plugin.facts, expected, require_sandbox)
    if why:
        result = GradeResult(name, sandbox=plugin.facts["sandbox"])
        result.note("error", f"not graded on worker {get_worker().address}: {why}")
        return result.graded()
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
    facts = client.run(worker_facts, on_error="return")
    bad = {a: f"it cannot run the grader ({type(f).__name__}: {f}); install posegraph_lesson[cluster] there"
           for a, f in facts.items() if not isinstance(f, dict)}
    bad.update({a: why for a, f in facts.items() if isinstance(f, dict) and (why := refusal(f, fingerprint(),
                                                                                          require_sandbox))})
    if bad:
        raise ValueError("refusing to grade: " + "; ".join(f"worker {a}: {why}" for a, why in sorted(bad.items())))
    return facts


def lost(name: str, data: bytes, reason: str) -> Graded:
    """The row of a submission the cluster could not grade: its exercise (when known) with no points."""
    result = GradeResult(name)
    exercise = exercise_of(data)
    if exercise:
        result.exercise, result.max = exercise, max_points(exercise)
        result.points = {t.column: 0 for t in EXERCISES[exercise]}
    result.note("error", reason)
    return result.graded()


def outcome(future: Future, value: Any, name: str, data: bytes) -> Graded:
    """A finished future's result, or the row saying why it has none (``value`` as ``as_completed`` gives it)."""
    if future.status == "finished":
        return value
    exc = value[1] if isinstance(value, tuple) and len(value) == 3 else value  # an error's (type, exception, tb)
    if isinstance(exc, KilledWorker):
        n = exc.allowed_failures + 1
        reason = (f"not graded: the Dask worker grading it died {'twice' if n == 2 else f'{n} times'} "
                  f"(last {exc.last_worker.address})")
    else:
        reason = f"not graded: the cluster failed on it ({type(exc).__name__}: {quote(exc)})"
    return lost(name, data, reason)


class _Run:
    """The submissions of one run going through the cluster, a bounded number at a time."""

    def __init__(self, client: Client, subs: Sequence[Submission], options: GradeOptions, grade: Grade,
                 require_sandbox: bool) -> None:
        self.client, self.options, self.grade, self.require_sandbox = client, options, grade, require_sandbox
        self.todo = [(k, s) for k, s in reversed(list(enumerate(subs))) if s.copy is not None]
        self.running: dict[str, tuple[int, str, bytes]] = {}
        # results fetched on the client's event loop as they finish, not one round trip at a time here
        self.stream = as_completed(loop=client.loop, with_results=True, raise_errors=False)
        self.token = secrets.token_hex(4)  # keys unique on a scheduler shared by several runs
        self.submitted, self._threads, self._slots_at = 0, 1, -1e9

    def slots(self) -> int:
        """Submissions to keep in flight (the threads re-read once a second: workers come and go).

        One per thread until more than two per thread have been submitted: Dask queues a group's tasks on
        the scheduler only from then on ("root-ish" tasks, ``worker-saturation``); before, it hands them
        to the workers at once, and a task waiting on a worker that dies loses one of its two tries.
        """
        now = time.monotonic()
        if now - self._slots_at > 1.0:
            self._threads = max(1, sum(self.client.nthreads().values()))
            self._slots_at = now
        return self._threads * (IN_FLIGHT if self.submitted > 2 * self._threads else 1)

    def top_up(self) -> None:
        while self.todo and len(self.running) < self.slots():
            k, sub = self.todo.pop()
            assert sub.copy is not None
            data = sub.copy.read_bytes()  # the private copy: read once, sent once
            fut = self.client.submit(grade_on_worker, self.grade, sub.name, data, self.options, fingerprint(),
                                     self.require_sandbox, key=f"grade-{self.token}-{k:06d}", pure=False)
            self.running[fut.key] = (k, sub.name, data)
            self.submitted += 1
            self.stream.add(fut)

    def __iter__(self) -> Iterator[tuple[int, Graded]]:
        self.top_up()
        for fut, value in self.stream:
            k, name, data = self.running.pop(fut.key)
            result = outcome(fut, value, name, data)
            fut.release()
            self.top_up()
            yield k, result

    def cancel(self) -> None:
        self.client.cancel(list(self.stream.futures), force=True)


def _write_as_they_come(run: _Run, subs: Sequence[Submission], out: Path, progress: Progress | None) -> list[Graded]:
    """Write each result as it arrives (refused submissions first); the results in submission order."""
    results: dict[int, Graded] = {}
    with ResultsWriter(out, submitted_exercises(subs, run.options.max_notebook_bytes)) as writer:

        def done(k: int, graded: Graded) -> None:
            writer.add(graded)
            results[k] = graded
            if progress is not None:
                progress.update(graded)

        try:
            for k, sub in enumerate(subs):
                if sub.copy is None:
                    done(k, refused_result(sub))
            for k, graded in run:
                done(k, graded)
        except KeyboardInterrupt:
            run.cancel()
            raise
        finally:
            if progress is not None:
                progress.close()
    return [results[k] for k in sorted(results)]


def _describe(facts: dict[str, dict[str, Any]]) -> str:
    kinds = sorted({f["sandbox"] for f in facts.values()})
    return f"{len(facts)} Dask worker{'s' if len(facts) != 1 else ''}; sandbox: " + " | ".join(kinds)


def grade_on_cluster(folder: str | Path, out_csv: str | Path, scheduler: str = "local:2", *,
                     options: GradeOptions | None = None, require_sandbox: bool = False,
                     client: Client | None = None, progress: bool = False,
                     grade: Grade = grade_submission) -> list[Graded]:
    """Grade every notebook under ``folder`` on a Dask cluster; the same CSV and feedback as a local run.

    Parameters
    ----------
    folder, out_csv : as for :func:`~posegraph_lesson.grading.grader.grade_folder`
    scheduler : ``local:N`` or a scheduler's address (ignored when ``client`` is given)
    options : how each submission is graded (time and memory limits, seed, fork server; default the defaults)
    require_sandbox : refuse workers whose kernels cannot be confined with Landlock
    client : an existing client (e.g. of a dask-jobqueue cluster), left open afterwards
    progress : show a progress bar on a terminal, one line per submission otherwise
    grade : the per-submission function the workers run

    Returns the results in submission order.

    Raises
    ------
    ValueError
        For the local grader's argument errors, an unreachable scheduler, no worker, or a worker that
        must not grade (another package version; no Landlock with ``require_sandbox``).
    KeyboardInterrupt
        After writing the CSV and feedback of the submissions that finished.
    """
    root, out, options = Path(folder), Path(out_csv), options or GradeOptions()
    _check_arguments(root, out, options, 1, False)  # the sandbox is checked on each worker instead
    work = Path(tempfile.mkdtemp(prefix="pgl_grading_"))  # mode 0700: the client's private copies
    try:
        subs = find_submissions(root, work / "submissions", options.max_notebook_bytes)
        with _client(client, scheduler) as c:
            facts = check_workers(c, require_sandbox)
            if progress:
                print(_describe(facts), flush=True)
            local = client is None and isinstance(parse_scheduler(scheduler), int)
            c.register_plugin(GraderPlugin(options.fork, ignore_sigint=local), name=PLUGIN)
            try:
                bar = Progress(len(subs)) if progress else None
                return _write_as_they_come(_Run(c, subs, options, grade, require_sandbox), subs, out, bar)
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
