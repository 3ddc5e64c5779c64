"""Grade a folder of exercise notebooks (``python -m posegraph_lesson grade SUBMISSIONS --out grades.csv``).

Two layers, so that any process can grade (a thread here, a Dask worker elsewhere):

* :func:`grade_submission` grades **one** submission from its display name and bytes under
  :class:`GradeOptions` and returns a :class:`~posegraph_lesson.grading.report.Graded` (the CSV
  row's values and the feedback text; picklable). It never raises: every failure becomes a status.
* :func:`grade_folder` finds the notebooks of a folder, copies each into the grader's private work
  area before any kernel starts (the originals are never opened again; symbolic links and special
  files are refused), grades them with ``jobs`` threads over :func:`grade_submission`, and hands each
  result to a :class:`~posegraph_lesson.grading.results.ResultsWriter` the moment it is done.

How one submission is graded: the bytes are read as notebook JSON (bounded; not valid: ``invalid``;
nbformat 3 and older 4.x are upgraded). The exercise is told from the cells' metadata and ids, never
from the file name; a notebook without either is identified by the functions it defines. A fresh
confined kernel (:mod:`~posegraph_lesson.grading.sandbox`, forked from a fork server,
:mod:`~posegraph_lesson.grading.kernel`) runs the student's cells, then one grader cell per task on
fresh secret cases (:mod:`~posegraph_lesson.grading.session`); the values it returns are judged
here, in the grader's process.
"""

from __future__ import annotations

import atexit
import os
import secrets
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..exercises.catalogue import EXERCISES, max_points
from ..exercises.plaintext import quote
from . import sandbox
from .kernel import Zygote
from .report import Graded, GradeResult
from .results import ResultsWriter, feedback_dir
from .session import Session, fail
from .submissions import (
    Submission,
    find_submissions,
    identify,
    identify_by_functions,
    read_notebook,
    snapshot,
    student_cells,
)

#: Largest notebook file the grader reads (bytes); a larger one is refused before it is parsed.
MAX_NOTEBOOK_BYTES = 32 * 2**20


@dataclass(frozen=True)
class GradeOptions:
    """How every submission of a run is graded (picklable; the same for all of them).

    Attributes
    ----------
    timeout : wall-clock seconds for one submission (all its cells and tasks)
    memory_mib : address-space limit of its kernel, MiB (0: none)
    seed : seed of the test cases (default None: a fresh secret seed per submission)
    fork : start kernels from a fork server (one per grading process) where the OS has ``fork``
    max_notebook_bytes : larger notebooks are refused unread
    """

    timeout: float = 300.0
    memory_mib: float = 2048.0
    seed: int | None = None
    fork: bool = True
    max_notebook_bytes: int = MAX_NOTEBOOK_BYTES


_zygote_lock = threading.Lock()
_zygotes: dict[int, Zygote] = {}
_symbolic_lock = threading.Lock()


def process_zygote() -> Zygote | None:
    """This process's fork server (started on first use, closed at exit); None where there is no ``fork``."""
    if not hasattr(os, "fork"):
        return None
    with _zygote_lock:
        z = _zygotes.get(os.getpid())
        if z is None or z.proc.poll() is not None:
            z = _zygotes[os.getpid()] = Zygote()
            atexit.register(z.close)
        return z


def _identified(result: GradeResult, nb: dict) -> str | None:
    exercise = identify(nb)
    if exercise is None:
        exercise, why = identify_by_functions(nb)
        result.note("" if exercise else "invalid", why)
    return exercise


def exercise_of(data: bytes, max_bytes: int = MAX_NOTEBOOK_BYTES) -> str | None:
    """The exercise a submission's bytes would be graded as (None: invalid or unknown)."""
    nb, _ = read_notebook(data, max_bytes)
    return _identified(GradeResult(""), nb) if nb is not None else None


def submitted_exercises(subs: Sequence[Submission], max_bytes: int = MAX_NOTEBOOK_BYTES) -> set[str]:
    """The exercises the submissions will be graded as (the results file's columns), the invalid ones left out."""
    return {exercise_of(s.copy.read_bytes(), max_bytes) for s in subs if s.copy} - {None}


def _grade_tasks(result: GradeResult, session: Session, exercise: str) -> None:
    tasks = EXERCISES[exercise]
    rng = np.random.default_rng(result.seed)
    session.start()
    for k, task in enumerate(tasks):
        cases = task.make_cases(rng)
        if time.monotonic() >= session.deadline:
            result.note("timeout", "the time limit ran out before every task was graded")
            tr = fail(task, f"{task.function}() could be called", "no time was left")
        else:
            tr = session.grade_task(task, cases, k, len(tasks) - k)
        result.tasks.append(tr)
        result.points[task.column] = tr.points


def _grade(result: GradeResult, data: bytes, options: GradeOptions, zygote: Zygote | None,
           work: str | os.PathLike | None) -> None:
    """Grade ``data`` into ``result`` (a bad submission is noted, never raised)."""
    nb, problem = read_notebook(data, options.max_notebook_bytes)
    if nb is None:
        result.note("invalid", problem)
        return
    if problem:
        result.note("", problem)  # e.g. "upgraded from nbformat 3"
    exercise = _identified(result, nb)
    if exercise is None:
        return
    result.exercise, result.max = exercise, max_points(exercise)
    result.points = {t.column: 0 for t in EXERCISES[exercise]}
    result.seed = secrets.randbits(32) if options.seed is None else int(options.seed)
    if any(t.name == "jacobian_A" for t in EXERCISES[exercise]):
        from ..teach import symbolic

        with _symbolic_lock:  # derive the SymPy reference once per process, not once per thread
            symbolic.lambdify_jacobians()
    workdir = Path(tempfile.mkdtemp(prefix=f"kernel_{secrets.token_hex(12)}_", dir=work))
    session = Session(result, workdir, student_cells(nb, exercise), options.timeout, options.memory_mib, zygote)
    try:
        _grade_tasks(result, session, exercise)
    finally:
        session.stop()
        shutil.rmtree(workdir, ignore_errors=True)


def grade_submission(name: str, data: bytes, options: GradeOptions = GradeOptions(), *,
                     zygote: Zygote | None = None, work: str | os.PathLike | None = None) -> Graded:
    """Grade one submission; never raises (a failure of any kind becomes its status and a feedback note).

    Parameters
    ----------
    name : its display name in the CSV and feedback (a ``/``-separated relative path; may hold surrogate
        escapes of undecodable bytes, as ``os.fsdecode`` gives them)
    data : the notebook file's bytes
    options : timeout, memory, seed, fork server
    zygote : fork server to start kernels from (default: this process's own when ``options.fork``)
    work : folder for the kernel's throw-away folder (default: the system temp folder)
    """
    result = GradeResult(name, sandbox=sandbox.sandbox_status())
    t0 = time.monotonic()
    try:
        if zygote is None and options.fork:
            zygote = process_zygote()
        _grade(result, data, options, zygote, work)
    except Exception as exc:  # noqa: BLE001 - a grader bug must cost this row only; it is reported
        result.note("error", f"the grader failed on this submission ({type(exc).__name__}: {quote(exc)})")
    result.seconds = time.monotonic() - t0
    return result.graded()


def grade_notebook(path: str | Path, *, name: str | None = None, timeout: float = 300.0,
                   memory_mib: float = 2048.0, seed: int | None = None, zygote: Zygote | None = None,
                   work: str | Path | None = None) -> GradeResult:
    """Grade one notebook file into a full :class:`GradeResult` (per-task verdicts kept); never raises.

    Without ``zygote`` each kernel is started as a new process.
    """
    path = Path(path)
    result = GradeResult(name or os.fsdecode(path.name), sandbox=sandbox.sandbox_status())
    t0 = time.monotonic()
    sub = snapshot(path, MAX_NOTEBOOK_BYTES)
    if isinstance(sub, str):
        result.note("refused" if "link" in sub or "limit" in sub else "invalid", sub)
    else:
        options = GradeOptions(timeout, memory_mib, seed, fork=False)
        try:
            _grade(result, sub, options, zygote, work)
        except Exception as exc:  # noqa: BLE001 - as in grade_submission
            result.note("error", f"the grader failed on this submission ({type(exc).__name__}: {quote(exc)})")
    result.seconds = time.monotonic() - t0
    return result


# --------------------------------------------------------------------------------------------------
# A folder
# --------------------------------------------------------------------------------------------------


def _inside(child: Path, parent: Path) -> bool:
    try:
        child.resolve().relative_to(parent.resolve())
        return True
    except ValueError:
        return False


def _check_arguments(root: Path, out: Path, options: GradeOptions, jobs: int, require_sandbox: bool) -> None:
    if not root.is_dir():
        raise ValueError(f"submissions folder {root} does not exist")
    if _inside(out.parent, root) or _inside(feedback_dir(out), root):
        raise ValueError(f"the output {out} is inside the submissions folder {root}; write it elsewhere "
                         "(the grader never writes into the submissions)")
    if options.timeout <= 0 or jobs < 1 or options.memory_mib < 0:
        raise ValueError("timeout must be > 0, jobs >= 1 and memory >= 0")
    if require_sandbox and sandbox.landlock_abi() <= 0:
        raise ValueError(f"--require-sandbox: {sandbox.sandbox_status()}; refusing to grade")


def refused_result(sub: Submission) -> Graded:
    """The result of a submission that :func:`find_submissions` refused (a link, a special file, too large)."""
    r = GradeResult(sub.name, sandbox=sandbox.sandbox_status())
    r.note("refused", f"not graded: {sub.refused}")
    return r.graded()


def grade_folder(folder: str | Path, out_csv: str | Path, *, timeout: float = 300.0, memory_mib: float = 2048.0,
                 jobs: int = 1, seed: int | None = None, progress: bool = False,
                 fork: bool = True, require_sandbox: bool = False,
                 on_result: Callable[[Graded], None] | None = None) -> list[Graded]:
    """Grade every notebook under ``folder``; the CSV row and feedback file of each are written as it finishes.

    With ``fork`` (the default, where the OS has ``fork``) kernels are forked from one pre-imported
    fork server. With ``require_sandbox`` the grader refuses to run where Landlock is missing.
    ``on_result`` is called with each result as it is written. Returns the results in submission order.

    Raises
    ------
    ValueError
        When the folder does not exist, the output would land inside it, or the sandbox is required
        and missing.
    """
    root, out = Path(folder), Path(out_csv)
    options = GradeOptions(timeout, memory_mib, seed, fork)
    _check_arguments(root, out, options, jobs, require_sandbox)
    status = sandbox.sandbox_status()  # probed once, before any thread starts
    if progress:
        print(f"sandbox: {status}", flush=True)
    work = Path(tempfile.mkdtemp(prefix="pgl_grading_"))  # mode 0700: the grader's private work area
    zygote = Zygote() if fork and hasattr(os, "fork") else None
    try:
        subs = find_submissions(root, work / "submissions", options.max_notebook_bytes)
        results: dict[int, Graded] = {}
        with ResultsWriter(out, submitted_exercises(subs, options.max_notebook_bytes)) as writer:

            def done(k: int, g: Graded) -> None:
                writer.add(g)
                results[k] = g
                if on_result is not None:
                    on_result(g)
                if progress:
                    print(f"{quote(g.submission, 500)}: {g.exercise or '-'} {g.total}/{g.max} {g.status} "
                          f"({g.seconds:.1f} s)", flush=True)

            def one(sub: Submission) -> Graded:
                assert sub.copy is not None
                return grade_submission(sub.name, sub.copy.read_bytes(), options, zygote=zygote, work=work)

            with ThreadPoolExecutor(max_workers=jobs) as pool:
                futures = {}
                for k, sub in enumerate(subs):
                    if sub.copy is None:
                        done(k, refused_result(sub))
                    else:
                        futures[pool.submit(one, sub)] = k
                for fut in as_completed(futures):
                    done(futures[fut], fut.result())
    finally:
        if zygote is not None:
            zygote.close()
        shutil.rmtree(work, ignore_errors=True)
    return [results[k] for k in sorted(results)]
