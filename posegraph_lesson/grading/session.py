"""The kernel session of one submission: the student's cells, then one grader cell per task, with restarts.

The student's code cells run in order, **without** the check cells; a cell that raises is noted
(status ``error``) and the run goes on. A cell that runs past the time budget is interrupted
(SIGINT); if the kernel does not answer, or dies (``os._exit``, a signal, the memory limit), the
process group is killed and a new kernel re-runs the cells without the culprit. For each task the
grader writes fresh test cases into the kernel's folder and runs one grader cell that calls the
student's function on them and returns the raw values; they are judged in the grader's process.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import secrets
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..exercises.judging import (
    RUNNER_SRC,
    Case,
    Line,
    Output,
    Task,
    TaskResult,
    evaluate,
    reference_codes,
    tripwire_line,
)
from ..exercises.plaintext import quote
from . import sandbox
from .kernel import Kernel, Zygote
from .report import GradeResult

MAX_RESTARTS = 2
#: Largest results file of one grader cell that is read (bytes), and largest header in it.
MAX_OUTPUT_BYTES = 16 * 2**20
MAX_HEADER_BYTES = 2**20
_MAX_NDIM = 6

# Run once in every kernel before the student's cells: the primitives the grader's cells rely on,
# taken before any student code could replace them (patching sys, threading, os, json or pickle later
# changes nothing for the grader).
INIT_CELL = r"""
def _pgl_capture():
    import hashlib, json, os, pickle, sys, threading
    return {"setprofile": sys.setprofile, "getprofile": sys.getprofile, "tsetprofile": threading.setprofile,
            "settrace": sys.settrace, "open": os.open, "write": os.write, "close": os.close,
            "dumps": json.dumps, "loads": pickle.loads, "io_open": open, "sha256": hashlib.sha256, "repr": repr,
            "isinstance": isinstance, "hasattr": hasattr, "sorted": sorted, "frozenset": frozenset}


_pgl_P = _pgl_capture()
del _pgl_capture
"""

# The grader's cell of one task. Everything from unpickling the cases to the bytes of the results runs
# under the call tracer, so the reference's code cannot run unseen on the way (not in a patched
# unpickler, converter or serialiser); only the final write, with the primitives captured at start,
# runs after it.
_GRADER_CELL = RUNNER_SRC + r'''

def _pgl_run(name, inp, outp, n_out, refs, flags):
    P = _pgl_P
    with P["io_open"](inp, "rb") as f:
        raw = f.read()
    fn = globals().get(name)
    header, chunks = [], []

    def cases():  # unpickled lazily, under the tracer
        for blob in P["loads"](raw):
            yield P["loads"](blob)

    def consume(parts, err):
        if err is None:
            header.append([list(p.shape) for p in parts])
            chunks.extend(p.astype("<f8").tobytes() for p in parts)
        else:
            header.append(str(err) if fn is not None else f"is not defined: no function {name!r} in the notebook")

    fired, untraced = _pgl_traced(fn, cases(), n_out, refs, P, consume)
    body = b"".join(chunks)
    head = P["dumps"]({"cases": header, "tripped": fired, "untraced": untraced}).encode()
    fd = P["open"](outp, flags, 0o600)
    try:
        data = memoryview(head + b"\n" + body)
        while data:
            data = data[P["write"](fd, data):]
    finally:
        P["close"](fd)


_pgl_run(%r, %r, %r, %d, %r, %d)
'''


_OUT_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)


# --------------------------------------------------------------------------------------------------
# Reading what the kernel returned (bounded; never unpickled)
# --------------------------------------------------------------------------------------------------


def fail(task: Task, what: str, why: str) -> TaskResult:
    return TaskResult(task, [Line(what, False, why)])


def _shapes(item: object, n_out: int) -> list[tuple[int, ...]] | None:
    """The ``n_out`` shapes of one case's header entry, or None when it is not that."""
    if not isinstance(item, list) or len(item) != n_out:
        return None
    shapes = []
    for s in item:
        if not isinstance(s, list) or len(s) > _MAX_NDIM or not all(type(d) is int and 0 <= d <= 2**31 for d in s):
            return None
        shapes.append(tuple(s))
    return shapes


def parse_outputs(raw: bytes, n_cases: int, n_out: int,
                  known: Sequence[str]) -> tuple[list[Output], list[str], bool] | str:
    """The outputs in a grader cell's results file, the tripwires that fired and whether tracing was off.

    The file is a JSON header line (at most :data:`MAX_HEADER_BYTES`) and little-endian float64 data;
    every size is checked against the file's length before anything is allocated. A reason on a bad file.
    """
    end = raw.find(b"\n", 0, MAX_HEADER_BYTES)
    if end < 0:
        return "the results have no header"
    try:
        head = json.loads(raw[:end].decode("utf-8"))
    except (ValueError, RecursionError):
        return "the results' header is not valid"
    cases = head.get("cases") if isinstance(head, dict) else None
    if not isinstance(cases, list) or len(cases) != n_cases:
        return "the results do not hold one entry per case"
    outs: list[Output] = []
    pos, body = 0, memoryview(raw)[end + 1:]
    for item in cases:
        if isinstance(item, str):
            outs.append(quote(item))
            continue
        shapes = _shapes(item, n_out)
        if shapes is None:
            return "the results' header is not valid"
        parts = []
        for shp in shapes:
            size = math.prod(shp)
            if pos + 8 * size > len(body):
                return "the results are shorter than their header says"
            parts.append(np.frombuffer(body, "<f8", size, pos).reshape(shp).astype(float))
            pos += 8 * size
        outs.append(parts)
    if pos != len(body):
        return "the results are longer than their header says"
    tripped = head.get("tripped")
    fired = [t for t in known if isinstance(tripped, list) and t in tripped]
    return outs, fired, head.get("untraced") is not False


class Session:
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
                why = f"{ready.status} {quote(ready.evalue)}".strip()
                self.result.note("kernel died", f"the kernel did not start ({why})")
                self.stop()
                return False
            init = self.kernel.run(INIT_CELL, min(self.deadline, time.monotonic() + 30.0))
            if init.status != "ok":
                self.result.note("kernel died", f"the kernel could not be prepared ({init.status})")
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
                what = f"{quote(reply.ename, 100)}: {quote(reply.evalue)}" if reply.ename else "an error"
                self.result.note("error", f"{name} raised {what}")
                if self.confined and reply.ename == "PermissionError":
                    self.result.note("", f"{name}: the sandbox refused it access outside its own folder "
                                     f"({quote(reply.evalue)})")
            elif reply.status == "timeout":
                self.result.note("timeout", f"{name} ran past the time limit and was interrupted")
            elif reply.status == "hung":
                self.result.note("timeout", f"{name} ran past the time limit and ignored the interrupt; "
                                 "the kernel was killed and restarted without it")
                return n
            elif reply.status == "died":
                self.result.note("kernel died", f"{name} killed the kernel ({quote(reply.evalue)}); it was restarted "
                                 "without that cell")
                return n
            else:
                self.result.note("error", f"{name}: the kernel replied {reply.status!r}")
        return None

    def _judge(self, task: Task, cases: list[Case], outp: Path, refs: Sequence[str]) -> TaskResult:
        raw = sandbox.read_regular(outp, MAX_OUTPUT_BYTES)
        if raw is None:
            return fail(task, f"{task.function}() could be called on the grader's cases",
                        f"the grader's cell wrote no results (or not a plain file of at most "
                        f"{MAX_OUTPUT_BYTES // 2**20} MiB)")
        loaded = parse_outputs(raw, len(cases), task.n_out, refs)
        del raw
        if isinstance(loaded, str):
            return fail(task, f"{task.function}() could be called on the grader's cases", loaded)
        outs, tripped, untraced = loaded
        tripwire = tripwire_line(task, tripped, untraced)
        if tripwire is None:
            return evaluate(task, cases, outs)
        if untraced:
            self.result.note("", f"{task.function}() switched off the grader's call tracing: 0 points")
        else:
            ours = [t for t in tripped if t.startswith("posegraph_lesson.")]
            named = ([f"the package's own {', '.join(ours)}"] if ours else []) + [t for t in tripped if t not in ours]
            self.result.note("", f"{task.function}() calls {', '.join(named)}: 0 points")
        return TaskResult(task, [tripwire])

    def grade_task(self, task: Task, cases: list[Case], k: int, n_left: int) -> TaskResult:
        """Run the grader cell of one task and judge its outputs here."""
        if self.kernel is None or not self.kernel.alive():
            if not self.start():
                return fail(task, f"{task.function}() could be called", "no working kernel was left")
        assert self.kernel is not None
        token = secrets.token_hex(8)  # fresh names: the kernel cannot plant links or FIFOs in advance
        inp = self.workdir / f"task{k}_{token}_in.pkl"
        outp = self.workdir / f"task{k}_{token}_out.bin"
        sandbox.write_new(inp, pickle.dumps([pickle.dumps(c.args) for c in cases]))
        now = time.monotonic()
        budget = max(2.0, (self.deadline - now) / max(1, n_left))
        refs = reference_codes(task)
        cell = _GRADER_CELL % (task.function, str(inp), str(outp), task.n_out, refs, _OUT_FLAGS)
        reply = self.kernel.run(cell, min(self.deadline, now + budget) if self.deadline > now else now + 1.0)
        if reply.status == "ok":
            return self._judge(task, cases, outp, [d for d, _, _ in refs])
        what = f"{task.function}() could be called on the grader's cases"
        if reply.status in ("hung", "died"):
            self.stop()
            self.restarts += 1
            flag = "kernel died" if reply.status == "died" else "timeout"
            self.result.note(flag, f"calling {task.function}() {'killed' if flag == 'kernel died' else 'hung'} "
                             "the kernel")
            return fail(task, what, "the kernel died" if reply.status == "died" else "it never returned")
        if reply.status == "timeout":
            self.result.note("timeout", f"calling {task.function}() ran past its time budget")
            return fail(task, what, f"it did not return within {budget:.0f} s")
        self.result.note("error", f"the grader's cell for {task.function}() failed ({quote(reply.ename, 100)})")
        return fail(task, what, f"the call failed: {quote(reply.ename, 100)}: {quote(reply.evalue)}")

    def stop(self) -> None:
        if self.kernel is not None:
            self.kernel.kill()
            self.kernel = None


