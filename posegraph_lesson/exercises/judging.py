"""What every exercise is made of, and how a student's function is run on its cases and judged.

An exercise module (``ex01_map_objective.py``, ...) defines one :class:`Exercise`: its :class:`Task`
list (the function the student writes, its points, a generator of test cases drawn from a seeded
random generator and a ``judge`` that turns the function's outputs on those cases into
:class:`Line` verdicts) and its pen-and-paper :class:`Manual` questions. Judges check *properties*
(finite differences, zero residual at the truth, ``theta`` vs ``theta + 2 pi``, invariances, ...) and
compare with the package's reference implementation; their messages say what went wrong, never the
expected numbers.

Outputs are normalised the same way in the notebook's self-check and in the grader's kernel
(:data:`RUNNER_SRC`, executed in both places): each return value becomes a float ndarray (sparse
matrices are densified); a case whose call raised is recorded as the message.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib
import inspect
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .plaintext import quote

Array = NDArray[np.float64]
#: One case's output: the list of return values as float arrays, or the error message of the call.
Output = list[Array] | str

#: Source of the code that calls the student's function, executed both here (the notebook's check cell) and in
#: the grader's cells inside the student's kernel: one definition of the output normaliser, the call tracer with
#: its tripwires on the references' code (recognised by their fingerprint), and the report of an exception's line.
RUNNER_SRC = r'''
def _pgl_parts(out, n_out):
    """Return values of one call as a list of float ndarrays (sparse matrices densified)."""
    import numpy as _np
    vals = (out,) if n_out == 1 else out
    if n_out != 1 and (not isinstance(vals, (tuple, list)) or len(vals) != n_out):
        raise TypeError(f"expected {n_out} return values, got {type(out).__name__}")
    parts = []
    for v in vals:
        if hasattr(v, "toarray"):
            v = v.toarray()
        parts.append(_np.array(v, dtype=float))
    return parts


def _pgl_where(exc):
    """' (in f(), line N of its cell: <source>)': the deepest frame of the student's own code, or ''."""
    import linecache, os, sys
    pkg = sys.modules.get("posegraph_lesson")
    skip = [sys.prefix, sys.base_prefix, sys.exec_prefix]
    if pkg is not None and getattr(pkg, "__file__", None):
        skip.append(os.path.dirname(pkg.__file__))
    skip = tuple(os.path.realpath(p) + os.sep for p in skip)
    tb, found = exc.__traceback__.tb_next, None  # the first entry is _pgl_call itself
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename
        if not name.startswith("<") and not os.path.realpath(name).startswith(skip):
            found = tb
        tb = tb.tb_next
    if found is None:
        return ""
    code = found.tb_frame.f_code
    src = linecache.getline(code.co_filename, found.tb_lineno).strip()
    cell = "ipykernel_" in code.co_filename or code.co_filename.startswith("<ipython-input")
    place = "of its cell" if cell else f"of {os.path.basename(code.co_filename)}"
    return f" (in {code.co_name}(), line {found.tb_lineno} {place}: {src[:120]})"


def _pgl_call(fn, args, n_out):
    """Call fn(*args); return (parts, None) or (None, error message)."""
    if not callable(fn):
        return None, "is not defined (or not a function)"
    if str(getattr(fn, "__module__", "")).startswith("posegraph_lesson"):
        return None, "is the package's own implementation: write the function yourself"
    try:
        return _pgl_parts(fn(*args), n_out), None
    except BaseException as exc:  # noqa: BLE001 - the student's code may raise anything
        if isinstance(exc, KeyboardInterrupt):
            raise
        return None, f"raised {type(exc).__name__}: {str(exc)[:200]}{_pgl_where(exc)}"


def _pgl_fingerprint(code, P):
    """The bytecode, names and constants of a code object and of those among its constants (not its file,
    name or line numbers): the same for an alias, a reloaded module or a code object rebuilt elsewhere.
    Only the primitives in P are called (taken before any student code could replace them)."""
    h = P["sha256"]()
    rep, isinstance_, hasattr_ = P["repr"], P["isinstance"], P["hasattr"]
    sorted_, frozenset_ = P["sorted"], P["frozenset"]

    def feed(c):
        h.update(c.co_code)
        h.update(rep((c.co_names, c.co_varnames, c.co_freevars, c.co_argcount, c.co_kwonlyargcount)).encode())
        for k in c.co_consts:
            if hasattr_(k, "co_code"):
                feed(k)
            elif isinstance_(k, frozenset_):
                h.update(rep(sorted_([rep(x) for x in k])).encode())
            else:
                h.update(rep(k).encode())
        h.update(b"|")

    feed(code)
    return h.hexdigest()


def _pgl_traced(fn, cases, n_out, refs, P, consume, restore=(None, None)):
    """Call fn(*args) for each args of the iterable cases and hand each (parts, error) to consume, all under
    a call tracer with tripwires on the references' code.

    refs: (dotted name, bytecode, fingerprint) of each reference; P: the profiling primitives (setprofile,
    getprofile, tsetprofile, settrace), taken before any student code could replace them. Returns (the
    dotted names whose code was entered, whether the tracing was switched off or tampered with); the
    profilers in place afterwards are restore (sys's, threading's).
    """
    by_code = {}
    for dotted, co_code, fp in refs:
        by_code.setdefault(co_code, []).append((fp, dotted))
    switches = (P["setprofile"], P["tsetprofile"], P["settrace"])
    fired, tampered = set(), []

    def _pgl_trace(frame, event, arg):  # any entry into a reference's code, however it was built or reached
        if event == "call":
            cands = by_code.get(frame.f_code.co_code)
            if cands is not None:
                fp = _pgl_fingerprint(frame.f_code, P)
                fired.update(d for want, d in cands if want == fp)
        elif event == "c_call" and arg in switches:
            tampered.append(1)

    P["setprofile"](_pgl_trace)
    P["tsetprofile"](_pgl_trace)
    try:
        for args in cases:
            consume(*_pgl_call(fn, args, n_out))
    finally:
        untraced = P["getprofile"]() is not _pgl_trace or tampered != []  # no builtin a notebook could replace
        P["setprofile"](restore[0])
        P["tsetprofile"](restore[1])
    return [*fired], untraced
'''
_runner_ns: dict[str, Any] = {}
exec(compile(RUNNER_SRC, "<posegraph_lesson.exercises.judging.RUNNER_SRC>", "exec"), _runner_ns)


def fingerprint(code: Any) -> str:
    """The tripwire's fingerprint of a code object (bytecode, names, constants; see :data:`RUNNER_SRC`)."""
    return _runner_ns["_pgl_fingerprint"](code, profiling_primitives())


@dataclass
class Case:
    """One call of the student's function.

    Attributes
    ----------
    args : tuple
        Positional arguments (sent to the student's kernel).
    kind : str
        What the case probes (the judge groups cases by kind).
    meta : dict
        Grader-side data never sent to the kernel (e.g. the graph behind a pose array).
    """

    args: tuple
    kind: str = "random"
    meta: dict = field(default_factory=dict)


@dataclass
class Line:
    """One verdict: what was checked, whether it held, and (if not) what went wrong."""

    what: str
    ok: bool
    why: str = ""


@dataclass(frozen=True)
class Task:
    """An exercise task: the student's function, its points, its cases and its judge.

    Attributes
    ----------
    name : str
        Task name (the cell ids' middle part, the CSV column's suffix).
    points : int
        Points for passing every check.
    n_out : int
        Number of values the function returns.
    make_cases, judge : callable
        ``make_cases(rng) -> list[Case]``; ``judge(cases, outputs) -> list[Line]``.
    function : str
        The function the student writes (default: ``name``).
    references : tuple of str
        Dotted names of the package functions that compute what the task asks for
        (``"posegraph_lesson.core.se2.wrap"``): the grader traces calls into their code while it calls
        the task's function, and a task whose function reached one earns nothing.
    stub : callable, optional
        What the notebook's placeholder returns for one case's arguments (default: zeros, the shape
        of the answer): a function whose every output equals it is "not written yet".
    exercise : str
        Filled in by :class:`Exercise`.
    """

    name: str
    points: int
    n_out: int
    make_cases: Callable[[np.random.Generator], list[Case]]
    judge: Callable[[list[Case], list[Output]], list[Line]]
    function: str = ""
    references: tuple[str, ...] = ()
    stub: Callable[..., Any] | None = None
    exercise: str = ""

    def __post_init__(self) -> None:
        if not self.function:
            object.__setattr__(self, "function", self.name)

    @property
    def column(self) -> str:
        """CSV column name, e.g. ``ex02.wrap``."""
        return column_name(self.exercise, self.name)


def column_name(exercise: str, name: str) -> str:
    """The results file's column of a task or question: the exercise's number and the name, ``ex02.wrap``."""
    return f"{exercise.split('_')[0]}.{name}"


@dataclass(frozen=True)
class Manual:
    """A pen-and-paper question, graded by hand (nbgrader: a manually graded Markdown cell).

    Attributes
    ----------
    name : str
        The answer cell's id is ``<exercise>-<name>-answer``.
    points : int
    """

    name: str
    points: int
    exercise: str = ""

    @property
    def cell_id(self) -> str:
        return f"{self.exercise}-{self.name}-answer"

    @property
    def column(self) -> str:
        return column_name(self.exercise, self.name)


@dataclass(frozen=True)
class Exercise:
    """One exercise notebook: its automatically judged tasks and its hand-graded questions."""

    name: str
    tasks: tuple[Task, ...]
    manual: tuple[Manual, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(dataclasses.replace(t, exercise=self.name) for t in self.tasks))
        object.__setattr__(self, "manual", tuple(dataclasses.replace(m, exercise=self.name) for m in self.manual))

    @property
    def auto_points(self) -> int:
        """Points the grader awards (the tasks)."""
        return sum(t.points for t in self.tasks)

    @property
    def manual_points(self) -> int:
        """Points graded by hand (left out of the grader's total)."""
        return sum(m.points for m in self.manual)


@dataclass
class TaskResult:
    """The verdicts on one task and the points they earn (all checks must hold)."""

    task: Task
    lines: list[Line]

    @property
    def passed(self) -> bool:
        return bool(self.lines) and all(line.ok for line in self.lines)

    @property
    def points(self) -> int:
        return self.task.points if self.passed else 0

    def report(self) -> str:
        """The feedback text: one line per check, the reason for a failure, the points."""
        t = self.task
        out = [f"{t.exercise} / {t.name}: {t.function}() ({t.points} point{'s' if t.points != 1 else ''})"]
        for line in self.lines:
            out.append(f"  [{'ok' if line.ok else 'FAIL'}] {quote(line.what)}")
            if not line.ok and line.why:  # may hold the student's error message: kept on this one line
                out.append(f"         -> {quote(line.why, 600)}")
        out.append(f"  points: {self.points} / {t.points}" + ("" if self.passed else " (every check must pass)"))
        return "\n".join(out)


# --------------------------------------------------------------------------------------------------
# Running and judging
# --------------------------------------------------------------------------------------------------


def reference_codes(task: Task) -> list[tuple[str, bytes, str]]:
    """(dotted name, bytecode, fingerprint) of each function in ``task.references``: the tracer's tripwires.

    It fires on any call into code with that fingerprint: the function however it is reached (an alias, a
    wrapper, a reloaded module, a code object rebuilt with another name or file). A decorated function is
    unwrapped (``functools.wraps``) and a NumPy dispatcher replaced by its implementation, so the
    fingerprint is that of the code that does the work.
    """
    out = []
    for dotted in task.references:
        module, _, name = dotted.rpartition(".")
        fn = inspect.unwrap(getattr(importlib.import_module(module), name, None))
        code = getattr(getattr(fn, "_implementation", fn), "__code__", None)
        if code is not None:
            out.append((dotted, code.co_code, fingerprint(code)))
    return out


def tripwire_line(task: Task, tripped: Sequence[str], untraced: bool) -> Line | None:
    """The verdict on a function whose call reached a reference (or switched the tracing off); None if neither."""
    what = f"{task.function}() is your own code"
    if untraced:
        return Line(what, False, "it switched off the call tracing that checks this")
    if not tripped:
        return None
    ours = [t for t in tripped if t.startswith("posegraph_lesson.")]
    others = [t for t in tripped if t not in ours]
    why = []
    if ours:
        why.append(f"it calls {', '.join(ours)}, the package's implementation of this task")
    if others:
        why.append(f"it calls {', '.join(others)}, which this task rules out")
    return Line(what, False, "; ".join(why) + "; write the function yourself")


def profiling_primitives() -> dict[str, Any]:
    """The functions the tracer and the fingerprint call (the grader takes them before the student's code)."""
    return {"setprofile": sys.setprofile, "getprofile": sys.getprofile, "tsetprofile": threading.setprofile,
            "settrace": sys.settrace, "sha256": hashlib.sha256, "repr": repr, "isinstance": isinstance,
            "hasattr": hasattr, "sorted": sorted, "frozenset": frozenset}


def run_traced(fn: Callable[..., Any], cases: Sequence[Case], n_out: int,
               refs: Sequence[tuple[str, bytes, str]] = ()) -> tuple[list[Output], list[str], bool]:
    """Call ``fn`` on every case (copies of the arguments) under the tripwires ``refs``.

    The same tracer as the grader's cell in the student's kernel (:data:`RUNNER_SRC`). Returns the
    outputs, the references reached and whether the tracing was switched off; the profilers found are
    put back afterwards.
    """
    outputs: list[Output] = []
    fired, untraced = _runner_ns["_pgl_traced"](
        fn, (copy.deepcopy(c.args) for c in cases), n_out, list(refs), profiling_primitives(),
        lambda parts, err: outputs.append(err if parts is None else parts),
        (sys.getprofile(), threading.getprofile()))
    return outputs, list(fired), bool(untraced)


def run_cases(fn: Callable[..., Any], cases: Sequence[Case], n_out: int) -> list[Output]:
    """Call ``fn`` on every case (on copies of the arguments) and normalise the outputs (no tracing)."""
    return run_traced(fn, cases, n_out)[0]


def parts(out: Any, n_out: int) -> list[Array]:
    """One call's return values as float arrays, as the check cell and the grader normalise them."""
    return _runner_ns["_pgl_parts"](out, n_out)


def is_stub(task: Task, cases: Sequence[Case], outputs: Sequence[Output]) -> bool:
    """True when every case returned what the notebook's placeholder returns (:attr:`Task.stub`)."""
    if not outputs or any(isinstance(o, str) for o in outputs):
        return False
    for case, out in zip(cases, outputs, strict=True):
        if task.stub is None:
            if not all(np.all(part == 0) for part in out):
                return False
            continue
        try:
            want = parts(task.stub(*copy.deepcopy(case.args)), task.n_out)
        except Exception:  # noqa: BLE001 - a placeholder that cannot run on this case: not the stub
            return False
        if not all(p.shape == w.shape and bool(np.all(p == w)) for p, w in zip(out, want, strict=True)):
            return False
    return True


def not_written_line(task: Task) -> Line:
    """The one verdict on an untouched placeholder."""
    return Line(f"{task.function}() is written", False,
                "not written yet: it still returns the placeholder; replace the lines marked # YOUR CODE HERE")


def evaluate(task: Task, cases: Sequence[Case], outputs: Sequence[Output]) -> TaskResult:
    """Judge the outputs of ``task``'s function on ``cases`` (a judge that trips counts as a failure).

    An untouched placeholder gets the one line "not written yet" instead of the judge's verdicts.
    """
    if len(outputs) != len(cases):
        return TaskResult(task, [Line("the function was evaluated on every case", False,
                                      f"got {len(outputs)} results for {len(cases)} cases")])
    if is_stub(task, cases, outputs):
        return TaskResult(task, [not_written_line(task)])
    try:
        lines = task.judge(list(cases), list(outputs))
    except Exception as exc:  # noqa: BLE001 - odd outputs must give a verdict, not a crash
        lines = [Line("the outputs could be checked", False, f"checking them failed ({type(exc).__name__}: {exc})")]
    return TaskResult(task, lines)
