"""Grade a folder of exercise notebooks (``python -m posegraph_lesson grade SUBMISSIONS --out grades.csv``).

How one submission is graded
----------------------------
1. Before any kernel starts, every submission is copied into the grader's private work area (a
   folder only the grading user can open); the originals are never opened again.
2. The copy is read as notebook JSON (not valid: status ``invalid``). The exercise is told from the
   cells' metadata (``posegraph_lesson.exercise``) and cell ids (``ex02_between_error-...``), never
   from the file name: students rename files. A notebook without either (functions pasted into a new
   notebook) is identified by the names of the functions it defines, when they point to one exercise
   only (a feedback note says so).
3. A fresh IPython kernel starts in a throw-away folder of its own, confined by
   :mod:`posegraph_lesson.grading.sandbox` (its own session, memory and CPU limits, Landlock where
   the system has it, a guard that reaps escaped processes), forked from one fork server per run
   (:mod:`posegraph_lesson.grading.kernel`).
4. The student's code cells run in order, **without** the check cells; a cell that raises is noted
   (status ``error``) and the run goes on. A cell that runs past the time budget is interrupted
   (SIGINT); if the kernel does not answer, or dies (``os._exit``, a signal, the memory limit), the
   process group is killed and a new kernel re-runs the cells without the culprit.
5. For each task the grader draws fresh test cases from a secret seed, writes them to the kernel's
   folder and runs one grader cell that calls the student's function on them and saves the raw
   return values (``numpy.savez``, loaded here with ``allow_pickle=False``). While it calls the
   function it traces every Python call (``sys.setprofile``) and records any entry into the code of
   the package functions that compute the task's answer (:attr:`Task.references`): a tripwire. The
   values are judged **in the grader's process**: redefining the checks, ``numpy.allclose`` or
   ``showtraceback`` inside the kernel changes nothing. A task earns its points only if its cell ran,
   no tripwire fired and every check holds.
6. The whole submission has a wall-clock budget (``--timeout``); on expiry the group is killed
   (status ``timeout``) and the tasks not yet judged score 0.

What the tripwires catch: a function that calls the package's implementation of its own task
(``def wrap(a): return se2.wrap(a)``, through any import path or alias), that *is* it, that runs a
reloaded or rebuilt copy of it (same file, same qualified name), or that switches the tracing off.
What they cannot catch: code copied from the
package's source, or a kernel that deliberately defeats the bookkeeping (running the reference in
another process or in a thread started earlier, putting the tracer back): the tripwire is a
deterrent, not a proof of authorship.
"""

from __future__ import annotations

import importlib
import io
import json
import os
import pickle
import secrets
import shutil
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..exercises.catalogue import EXERCISES, max_points
from ..exercises.judging import RUNNER_SRC, Case, Line, Output, Task, TaskResult, evaluate
from . import sandbox
from .kernel import Kernel, Zygote
from .report import GradeResult, feedback_dir, write_outputs
from .submissions import find_submissions, identify, identify_by_functions, read_notebook, student_cells

MAX_RESTARTS = 2
#: Largest output file of one grader cell that is loaded (bytes).
MAX_OUTPUT_BYTES = 64 * 2**20

# The grader's cell of one task: calls the student's function on pickled cases, saves the raw outputs.
_GRADER_CELL = RUNNER_SRC + r'''

def _pgl_run(name, inp, outp, n_out, refs):
    import json, pickle, sys, threading
    import numpy as _np
    with open(inp, "rb") as f:
        blobs = pickle.load(f)
    fired = set()
    wanted = {(filename, qualname): ref for filename, qualname, ref in refs}

    def _pgl_trace(frame, event, arg):  # any entry into a reference's code, however it was reached
        if event == "call":
            hit = wanted.get((frame.f_code.co_filename, frame.f_code.co_qualname))
            if hit is not None:
                fired.add(hit)

    fn = globals().get(name)
    arrays, errors = {}, {}
    if wanted:
        sys.setprofile(_pgl_trace)
        threading.setprofile(_pgl_trace)
    try:
        for k, blob in enumerate(blobs):
            parts, err = _pgl_call(fn, pickle.loads(blob), n_out)
            if err is None:
                for m, a in enumerate(parts):
                    arrays[f"c{k}_{m}"] = a
            else:
                errors[str(k)] = err if fn is not None else f"is not defined: no function {name!r} in the notebook"
    finally:
        untraced = bool(wanted) and sys.getprofile() is not _pgl_trace
        sys.setprofile(None)
        threading.setprofile(None)
    errors["tripped"] = sorted(fired) + ([_UNTRACED] if untraced else [])
    _np.savez(outp, **arrays)
    with open(outp + ".json", "w") as f:
        json.dump(errors, f)


_UNTRACED = "untraced"
_pgl_run(%r, %r, %r, %d, %r)
'''
_UNTRACED = "untraced"  # the tripwire list's entry for a function that switched off the call tracing


def reference_codes(task: Task) -> list[tuple[str, str, str]]:
    """(file, qualified name, dotted name) of the code of each package function in ``task.references``.

    The grader's cell traces calls into exactly these code objects: the function however it is reached
    (an alias, a wrapper, a reloaded module, a rebuilt function share its file and name).
    """
    out = []
    for dotted in task.references:
        module, _, name = dotted.rpartition(".")
        code = getattr(getattr(importlib.import_module(module), name, None), "__code__", None)
        if code is not None:
            out.append((code.co_filename, code.co_qualname, dotted))
    return out


# --------------------------------------------------------------------------------------------------
# Grading one submission
# --------------------------------------------------------------------------------------------------


def _fail(task: Task, what: str, why: str) -> TaskResult:
    return TaskResult(task, [Line(what, False, why)])


def _read_outputs(npz: bytes, errors: dict, n_cases: int, n_out: int) -> list[Output]:
    outs: list[Output] = []
    with np.load(io.BytesIO(npz), allow_pickle=False) as data:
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


def load_outputs(outp: Path, n_cases: int, n_out: int) -> tuple[list[Output], list[str]] | str:
    """The raw outputs a grader cell saved (never unpickled) and the tripwires that fired, or a reason."""
    npz = sandbox.read_regular(outp, MAX_OUTPUT_BYTES)
    errs = sandbox.read_regular(str(outp) + ".json", MAX_OUTPUT_BYTES)
    if npz is None or errs is None:
        return "the grader's cell wrote no results (or files that are not plain files of at most 64 MiB)"
    try:
        errors = json.loads(errs.decode("utf-8"))
        if not isinstance(errors, dict):
            raise ValueError("errors must be a JSON object")
        tripped = errors.pop("tripped", [])
        if not isinstance(tripped, list):
            raise ValueError("tripwires must be a list")
        return _read_outputs(npz, errors, n_cases, n_out), [str(t) for t in tripped]
    except (OSError, ValueError, EOFError) as exc:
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
        self.confined = sandbox.landlock_abi() > 0

    def start(self) -> bool:
        """A kernel with the student's cells run; False when none is left."""
        while self.restarts <= MAX_RESTARTS:
            if time.monotonic() >= self.deadline:
                self.result.note("timeout", "the time limit ran out")
                return False
            self.kernel = Kernel(self.workdir, self.memory_mib, self.cpu, self.zygote)
            ready = self.kernel.wait_ready(min(self.deadline, time.monotonic() + 60.0))
            if ready.status != "ok":
                self.result.note("kernel died", f"the kernel did not start ({ready.status} {ready.evalue})".strip())
                self.stop()
                return False
            culprit = self._run_student_cells()
            if culprit is None:
                return True
            self.skip.add(culprit)
            self.stop()
            self.restarts += 1
        self.result.note("kernel died", "gave up after restarting the kernel twice")
        return False

    def _run_student_cells(self) -> int | None:
        """Run the student's cells; the index of a cell that killed or hung the kernel, else None."""
        assert self.kernel is not None
        phase_end = self.deadline - self.reserve
        for n, (pos, cid, src) in enumerate(self.cells):
            if n in self.skip or not src.strip():
                continue
            reply = self.kernel.run(src, max(phase_end, time.monotonic() + 0.5))
            name = f"cell {pos + 1}" + (f" (id {cid})" if cid else "")
            if reply.status == "ok":
                continue
            if reply.status == "error":
                what = f"{reply.ename}: {reply.evalue}" if reply.ename else "an error"
                self.result.note("error", f"{name} raised {what}")
                if self.confined and reply.ename == "PermissionError":
                    self.result.note("", f"{name}: the sandbox refused it access outside its own folder "
                                     f"({reply.evalue})")
            elif reply.status == "timeout":
                self.result.note("timeout", f"{name} ran past the time limit and was interrupted")
            elif reply.status == "hung":
                self.result.note("timeout", f"{name} ran past the time limit and ignored the interrupt; "
                                 "the kernel was killed and restarted without it")
                return n
            elif reply.status == "died":
                self.result.note("kernel died", f"{name} killed the kernel ({reply.evalue}); it was restarted "
                                 "without that cell")
                return n
            else:
                self.result.note("error", f"{name}: the kernel replied {reply.status!r}")
        return None

    def _judge(self, task: Task, cases: list[Case], outp: Path) -> TaskResult:
        loaded = load_outputs(outp, len(cases), task.n_out)
        if isinstance(loaded, str):
            return _fail(task, f"{task.function}() could be called on the grader's cases", loaded)
        outs, tripped = loaded
        what = f"{task.function}() is your own code"
        if _UNTRACED in tripped:
            self.result.note("", f"{task.function}() switched off the grader's call tracing: 0 points")
            return _fail(task, what, "it switched off the grader's call tracing")
        if tripped:
            self.result.note("", f"{task.function}() calls the package's own {', '.join(tripped)}: 0 points")
            return _fail(task, what, f"it calls {', '.join(tripped)}, the package's implementation of this task; "
                         "write the function yourself")
        return evaluate(task, cases, outs)

    def grade_task(self, task: Task, cases: list[Case], k: int, n_left: int) -> TaskResult:
        """Run the grader cell of one task and judge its outputs here."""
        if self.kernel is None or not self.kernel.alive():
            if not self.start():
                return _fail(task, f"{task.function}() could be called", "no working kernel was left")
        assert self.kernel is not None
        token = secrets.token_hex(8)  # fresh names: the kernel cannot plant links or FIFOs in advance
        inp = self.workdir / f"task{k}_{token}_in.pkl"
        outp = self.workdir / f"task{k}_{token}_out.npz"
        sandbox.write_new(inp, pickle.dumps([pickle.dumps(c.args) for c in cases]))
        now = time.monotonic()
        budget = max(2.0, (self.deadline - now) / max(1, n_left))
        cell = _GRADER_CELL % (task.function, str(inp), str(outp), task.n_out, reference_codes(task))
        reply = self.kernel.run(cell, min(self.deadline, now + budget) if self.deadline > now else now + 1.0)
        if reply.status == "ok":
            return self._judge(task, cases, outp)
        what = f"{task.function}() could be called on the grader's cases"
        if reply.status in ("hung", "died"):
            self.stop()
            self.restarts += 1
            flag = "kernel died" if reply.status == "died" else "timeout"
            self.result.note(flag, f"calling {task.function}() {'killed' if flag == 'kernel died' else 'hung'} "
                             "the kernel")
            return _fail(task, what, "the kernel died" if reply.status == "died" else "it never returned")
        if reply.status == "timeout":
            self.result.note("timeout", f"calling {task.function}() ran past its time budget")
            return _fail(task, what, f"it did not return within {budget:.0f} s")
        self.result.note("error", f"the grader's cell for {task.function}() failed ({reply.ename})")
        return _fail(task, what, f"the call failed: {reply.ename}: {reply.evalue}")

    def stop(self) -> None:
        if self.kernel is not None:
            self.kernel.kill()
            self.kernel = None


def _identified(result: GradeResult, nb: dict) -> str | None:
    exercise = identify(nb)
    if exercise is None:
        exercise, why = identify_by_functions(nb)
        result.note("" if exercise else "invalid", why)
    return exercise


def grade_notebook(path: str | Path, *, name: str | None = None, timeout: float = 300.0,
                   memory_mib: float = 2048.0, seed: int | None = None, zygote: Zygote | None = None,
                   work: str | Path | None = None) -> GradeResult:
    """Grade one submission (never raises for a bad submission; see the module docstring).

    Parameters
    ----------
    path : path to the ``.ipynb`` (read once, before any kernel starts)
    name : the submission's name in the CSV (default: the file name)
    timeout : wall-clock seconds for the whole submission
    memory_mib : address-space limit of the kernel
    seed : seed of the test cases (default: a fresh secret one)
    zygote : fork server to start kernels from (default: start each kernel as a new process)
    work : private folder for the kernel's throw-away folder (default: the system temp dir)
    """
    path = Path(path)
    result = GradeResult(name or path.name, sandbox=sandbox.sandbox_status())
    t_start = time.monotonic()
    try:
        data = path.read_bytes()
    except OSError as exc:
        data, problem = b"", f"cannot read the file ({type(exc).__name__}: {exc})"
    nb, problem = read_notebook(data) if data else (None, "the file is empty")
    exercise = _identified(result, nb) if nb is not None else None
    if nb is None or exercise is None:
        if nb is None:
            result.note("invalid", problem)
        return result
    tasks = EXERCISES[exercise]
    result.exercise, result.max = exercise, max_points(exercise)
    result.points = {t.column: 0 for t in tasks}
    result.seed = secrets.randbits(32) if seed is None else int(seed)
    rng = np.random.default_rng(result.seed)
    workdir = Path(tempfile.mkdtemp(prefix="kernel_", dir=work))
    session = _Session(result, workdir, student_cells(nb, exercise), timeout, memory_mib, zygote)
    try:
        session.start()
        for k, task in enumerate(tasks):
            cases = task.make_cases(rng)
            if time.monotonic() >= session.deadline:
                result.note("timeout", "the time limit ran out before every task was graded")
                tr = _fail(task, f"{task.function}() could be called", "no time was left")
            else:
                tr = session.grade_task(task, cases, k, len(tasks) - k)
            result.tasks.append(tr)
            result.points[task.column] = tr.points
    except Exception as exc:  # noqa: BLE001 - a grader bug must not stop the run; it is reported
        result.note("error", f"the grader failed on this submission ({type(exc).__name__}: {exc})")
    finally:
        session.stop()
        shutil.rmtree(workdir, ignore_errors=True)
        result.seconds = time.monotonic() - t_start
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


def _check_arguments(root: Path, out: Path, timeout: float, jobs: int, memory_mib: float,
                     require_sandbox: bool) -> None:
    if not root.is_dir():
        raise ValueError(f"submissions folder {root} does not exist")
    if _inside(out.parent, root) or _inside(feedback_dir(out), root):
        raise ValueError(f"the output {out} is inside the submissions folder {root}; write it elsewhere "
                         "(the grader never writes into the submissions)")
    if timeout <= 0 or jobs < 1 or memory_mib < 0:
        raise ValueError("timeout must be > 0, jobs >= 1 and memory >= 0")
    if require_sandbox and sandbox.landlock_abi() <= 0:
        raise ValueError(f"--require-sandbox: {sandbox.sandbox_status()}; refusing to grade")


def _private_copies(paths: Sequence[Path], root: Path, work: Path) -> list[tuple[str, Path]]:
    """Copy every submission into ``work`` (names kept aside); (submission name, copy) pairs."""
    copies = work / "submissions"
    copies.mkdir(mode=0o700)
    out = []
    for k, p in enumerate(paths):
        dst = copies / f"{k:05d}.ipynb"
        shutil.copyfile(p, dst)
        out.append((p.relative_to(root).as_posix(), dst))
    return out


def grade_folder(folder: str | Path, out_csv: str | Path, *, timeout: float = 300.0, memory_mib: float = 2048.0,
                 jobs: int = 1, seed: int | None = None, progress: bool = False,
                 fork: bool = True, require_sandbox: bool = False) -> list[GradeResult]:
    """Grade every notebook under ``folder`` and write the CSV and feedback files.

    With ``fork`` (the default, where the OS has ``fork``) kernels are forked from one pre-imported
    fork server (:class:`~posegraph_lesson.grading.kernel.Zygote`). With ``require_sandbox`` the
    grader refuses to run where Landlock is missing.

    Raises
    ------
    ValueError
        When the folder does not exist, the output would land inside it, or the sandbox is required
        and missing.
    """
    root, out = Path(folder), Path(out_csv)
    _check_arguments(root, out, timeout, jobs, memory_mib, require_sandbox)
    if progress:
        print(f"sandbox: {sandbox.sandbox_status()}", flush=True)
    paths = find_submissions(root)
    work = Path(tempfile.mkdtemp(prefix="pgl_grading_"))  # mode 0700: the grader's private work area
    try:
        copies = _private_copies(paths, root, work)
        if any(b"jacobian_A" in p.read_bytes() for _, p in copies):
            from ..teach import symbolic

            symbolic.lambdify_jacobians()  # derive the SymPy reference once, before the threads need it
        zygote = Zygote() if fork and hasattr(os, "fork") else None

        def one(item: tuple[str, Path]) -> GradeResult:
            try:
                r = grade_notebook(item[1], name=item[0], timeout=timeout, memory_mib=memory_mib, seed=seed,
                                   zygote=zygote, work=work)
            except Exception as exc:  # noqa: BLE001 - one submission must never stop the run
                r = GradeResult(item[0], sandbox=sandbox.sandbox_status())
                r.note("invalid", f"the grader could not read this submission ({type(exc).__name__}: {exc})")
            if progress:
                print(f"{r.submission}: {r.exercise or '-'} {r.total}/{r.max} {r.status} ({r.seconds:.1f} s)",
                      flush=True)
            return r

        try:
            with ThreadPoolExecutor(max_workers=jobs) as pool:
                results = list(pool.map(one, copies))
        finally:
            if zygote is not None:
                zygote.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    write_outputs(results, out)
    return results
