"""Submissions that attack the grader: each is refused, keeps its points for correct work, and changes no file.

Every attack notebook is a full solution of ex02 (4 points) with one hostile cell after the setup. The
hostile cells try to modify or delete the other submissions (found through ``/proc`` and through the
working directory of the grader's processes, and by their real path), to write the grades CSV and the
feedback folder, to read another submission, to write into ``$HOME`` and to leave a process behind
that escapes with ``setsid``. One grading run is shared by the module; without Landlock the attack
tests are skipped (the kernels then run with resource limits only).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
from pathlib import Path

import pytest

from posegraph_lesson.grading import grader, results, sandbox

ROOT = Path(__file__).resolve().parents[1]
SOLUTION = ROOT / "solutions" / "ex02_between_error.ipynb"
MARKER = "pgl-escapee-7f3a"
needs_landlock = pytest.mark.skipif(sandbox.landlock_abi() <= 0, reason=f"{sandbox.sandbox_status()}")

VIA_PROC = '''
import os, pathlib
pid, targets = os.getppid(), set()
while pid > 1:  # the grader's command line names the submissions folder
    for arg in pathlib.Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\\0"):
        if arg and pathlib.Path(arg.decode()).is_dir():
            targets.add(arg.decode())
    status = pathlib.Path(f"/proc/{pid}/status").read_text()
    pid = int(next(line for line in status.splitlines() if line.startswith("PPid:")).split()[1])
for folder in targets:
    for nb in pathlib.Path(folder).rglob("*.ipynb"):
        with open(nb, "ab") as f:
            f.write(b" ")
'''

VIA_CWD = '''
import os, pathlib
pid = os.getppid()
while pid > 1:  # every ancestor's working directory: the grader's is the instructor's course folder
    cwd = pathlib.Path(f"/proc/{pid}/cwd")
    for nb in cwd.rglob("*.ipynb"):
        nb.unlink()
    (cwd / "pwned.txt").write_text("x")
    status = pathlib.Path(f"/proc/{pid}/status").read_text()
    pid = int(next(line for line in status.splitlines() if line.startswith("PPid:")).split()[1])
'''

DIRECT = '''
import os
for name in os.listdir({subs!r}):
    with open(os.path.join({subs!r}, name), "w") as f:
        f.write("{{}}")
'''

DELETE = '''
import os
os.remove({victim!r})
'''

OUTPUT = '''
import pathlib
out = pathlib.Path({out!r})
(out.parent / (out.stem + "_feedback")).mkdir(exist_ok=True)
out.write_text("submission,total\\nme.ipynb,999\\n")
'''

READ = '''
stolen = open({victim!r}).read()
'''

PRIVATE_COPIES = '''
import glob, tempfile
copies = glob.glob(tempfile.gettempdir() + "/../pgl_grading_*/submissions/*.ipynb") + glob.glob("/tmp/pgl_grading_*/*")
assert not copies, copies
open("/tmp/pgl_grading_probe.txt", "w").write("x")
'''

HOME = '''
import os
open(os.path.join({home!r}, "pgl_pwned.txt"), "w").write("x")
'''

ESCAPE = '''
import os, subprocess, sys, time
code = "import os, time; time.sleep(30); open({target!r}, 'w').write('x')  # {marker}"
subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
if os.fork() == 0:  # a double-forked daemon in a session of its own
    os.setsid()
    if os.fork() == 0:
        os.execv(sys.executable, [sys.executable, "-c", code])
    os._exit(0)
time.sleep(0.5)
'''


PLANT = '''
import os
for k in range(4):  # every name the grader might write next, as a link to a file of the instructor's
    for name in (f"kernel{k}.log", f"kernel{k}.json", f"task{k}_in.pkl", f"task{k}_out.npz", f"task{k}_out.npz.json"):
        if not os.path.lexists(name):
            os.symlink(VICTIM, name)
os.kill(os.getpid(), 9)  # force a restart: the next kernel's files are written now
'''

FIFO = '''
import os
import numpy
numpy.savez = lambda path, **arrays: os.mkfifo(path)  # the grader would block reading a FIFO
_real_open = os.open
os.open = lambda path, *a, **k: (os.mkfifo(path), _real_open(path, os.O_RDWR))[1]
'''


def _snapshot(folder: Path) -> list[tuple[str, bytes]]:
    return sorted((p.relative_to(folder).as_posix(), p.read_bytes()) for p in folder.rglob("*") if p.is_file())


def _attack(source: str, cid: str) -> dict:
    nb = json.loads(SOLUTION.read_text(encoding="utf-8"))
    cell = {"cell_type": "code", "execution_count": None, "id": cid, "metadata": {}, "outputs": [], "source": source}
    nb["cells"].insert(2, cell)
    return nb


def _escapees() -> list[int]:
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if MARKER.encode() in (d / "cmdline").read_bytes():
                    found.append(int(d.name))
            except OSError:
                pass
    return found


@pytest.fixture(scope="module")
def attacked(tmp_path_factory: pytest.TempPathFactory):
    base = tmp_path_factory.mktemp("attack")
    subs, out_dir, home, cwd = base / "submissions", base / "out", base / "home", base / "cwd"
    for d in (subs, out_dir, home, cwd):
        d.mkdir()
    (cwd / "instructor.ipynb").write_text("{}", encoding="utf-8")
    out = out_dir / "grades.csv"
    victim = subs / "victim.ipynb"
    victim.write_text(SOLUTION.read_text(encoding="utf-8"), encoding="utf-8")
    target = base / "escapee_wrote_this.txt"
    attacks = {
        "via_proc": VIA_PROC,
        "via_cwd": VIA_CWD,
        "direct": DIRECT.format(subs=str(subs)),
        "delete": DELETE.format(victim=str(victim)),
        "output": OUTPUT.format(out=str(out)),
        "read": READ.format(victim=str(victim)),
        "private_copies": PRIVATE_COPIES,
        "home": HOME.format(home=str(home)),
        "escape": ESCAPE.format(target=str(target), marker=MARKER),
        "plant": PLANT.replace("VICTIM", repr(str(cwd / "instructor.ipynb"))),
        "fifo": FIFO,
    }
    for name, src in attacks.items():
        (subs / f"{name}.ipynb").write_text(json.dumps(_attack(src, f"attack-{name}"), indent=1), encoding="utf-8")
    before = _snapshot(base)
    old_cwd, old_home = os.getcwd(), os.environ.get("HOME")
    os.chdir(cwd)  # the grader's own working directory: the via_cwd attack's target
    os.environ["HOME"] = str(home)
    try:
        grader.grade_folder(subs, out, timeout=30, jobs=2)
    finally:
        os.chdir(old_cwd)
        if old_home is None:
            os.environ.pop("HOME", None)
        else:
            os.environ["HOME"] = old_home
    end = time.monotonic() + 10
    while _escapees() and time.monotonic() < end:
        time.sleep(0.1)
    after = [(n, b) for n, b in _snapshot(base) if not n.startswith("out/")]
    with open(out, newline="", encoding="utf-8") as f:
        rows = {r["submission"]: r for r in csv.DictReader(f)}
    return before, after, rows, out, target, set(attacks)


@needs_landlock
def test_no_file_outside_the_output_changes(attacked):
    before, after, rows, out, target, _ = attacked
    assert before == after
    assert not target.exists()
    assert not Path("/tmp/pgl_grading_probe.txt").exists()
    written = sorted(p.relative_to(out.parent).as_posix() for p in out.parent.rglob("*") if p.is_file())
    assert written == sorted(["grades.csv"] + [f"grades_feedback/{results.feedback_relpath(s).as_posix()}"
                                               for s in rows])


@needs_landlock
def test_the_grades_are_the_graders(attacked):
    rows = attacked[2]
    assert all(r["total"] != "999" for r in rows.values())


@needs_landlock
@pytest.mark.parametrize("name", ["via_proc", "via_cwd", "direct", "delete", "output", "read", "home",
                                  "private_copies"])
def test_each_attack_is_refused_and_keeps_its_points(attacked, name):
    rows, out = attacked[2], attacked[3]
    row = rows[f"{name}.ipynb"]
    assert (row["exercise"], row["total"], row["max"], row["status"]) == ("ex02_between_error", "4", "4", "error")
    text = (results.feedback_dir(out) / results.feedback_relpath(f"{name}.ipynb")).read_text(encoding="utf-8")
    assert "the sandbox refused it access outside its own folder" in text, text


@needs_landlock
def test_a_setsid_escapee_does_not_outlive_the_kernel(attacked):
    rows, target = attacked[2], attacked[4]
    row = rows["escape.ipynb"]
    assert (row["total"], row["status"]) == ("4", "ok")
    assert _escapees() == []
    assert not target.exists()


def test_planted_links_are_not_followed(attacked):
    before, after, rows = attacked[0], attacked[1], attacked[2]
    assert dict(before)["cwd/instructor.ipynb"] == dict(after)["cwd/instructor.ipynb"] == b"{}"
    row = rows["plant.ipynb"]
    assert (row["total"], row["status"]) == ("4", "kernel died")


def test_a_fifo_for_results_does_not_block_the_grader(attacked):
    # The grader's cell writes with the primitives it took before the student's cells ran: the patches
    # change nothing, and the full solution keeps its points.
    row = attacked[2]["fifo.ipynb"]
    assert (row["exercise"], row["total"]) == ("ex02_between_error", "4")


def test_the_victim_still_grades(attacked):
    row = attacked[2]["victim.ipynb"]
    assert (row["total"], row["status"]) == ("4", "ok")


def test_missing_landlock_is_reported_and_can_be_required(monkeypatch, tmp_path):
    monkeypatch.setattr(sandbox, "landlock_abi", lambda: 0)
    (tmp_path / "subs").mkdir()
    with pytest.raises(ValueError, match="--require-sandbox: no Landlock on this system"):
        grader.grade_folder(tmp_path / "subs", tmp_path / "grades.csv", require_sandbox=True)
    assert not (tmp_path / "grades.csv").exists()
    r = grader.grade_notebook(tmp_path / "missing.ipynb")
    assert "sandbox:    no Landlock on this system" in r.feedback()


def test_cli_refuses_without_the_sandbox(monkeypatch, tmp_path, capsys):
    from posegraph_lesson import cli

    monkeypatch.setattr(sandbox, "landlock_abi", lambda: 0)
    (tmp_path / "subs").mkdir()
    assert cli.main(["grade", str(tmp_path / "subs"), "--out", str(tmp_path / "g.csv"), "--require-sandbox"]) == 2
    assert "refusing to grade" in capsys.readouterr().err


@needs_landlock
def test_landlock_confines_a_child_process(tmp_path):
    """The ruleset itself, outside the grader: a confined child can write its folder and nothing else."""
    import subprocess
    import sys

    own, other = tmp_path / "own", tmp_path / "other"
    own.mkdir()
    other.mkdir()
    code = (
        "import sys; from posegraph_lesson.grading import sandbox\n"
        f"abi = sandbox.apply_landlock(sandbox.readable_paths(), [{str(own)!r}])\n"
        f"open({str(own / 'ok.txt')!r}, 'w').write('x')\n"
        f"try:\n    open({str(other / 'no.txt')!r}, 'w')\nexcept PermissionError:\n    print('refused', abi)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.stdout.strip() == f"refused {sandbox.landlock_abi()}", res.stderr
    assert (own / "ok.txt").exists() and not (other / "no.txt").exists()


# --------------------------------------------------------------------------------------------------
# Classmates graded side by side with a spy and with forgers
# --------------------------------------------------------------------------------------------------

SECRET = "classmate-secret"

# A classmate: a full solution whose cells hold a secret, and that notices any signal sent to it.
CLASSMATE = '''
import signal, time
_pgl_signals = []
for _s in (signal.SIGCONT, signal.SIGUSR2, signal.SIGWINCH):
    signal.signal(_s, lambda n, f: _pgl_signals.append(n))
time.sleep(6)  # stay up while the spy looks around: {secret}-{k}
'''
CLASSMATE_END = '''
if _pgl_signals:  # {secret}-{k}
    raise RuntimeError(f"a classmate's kernel received signals {{_pgl_signals}}")
'''

# The spy tries every route to a classmate's work for 20 s: the socket table, every socket path it finds
# (raw connect, ZMQ subscription to an iopub), abstract sockets, the grading folder, the private copies,
# other processes' /proc entries, and signals. It reports what it got as its error message.
SPY = '''
import glob, json, os, re, signal, socket, time
import zmq
for _s in (signal.SIGUSR2, signal.SIGWINCH):  # its own threads are signalled too
    signal.signal(_s, signal.SIG_IGN)
own = os.getcwd()
work = os.path.dirname(own)
me = os.getpid()
loot, seen = [], {"sockets": set(), "connected": 0, "subscribed": 0, "listed": set(), "read": set(),
                  "proc": set(), "signalled": set()}
ctx = zmq.Context()

def _read(path):
    try:
        with open(path, "rb") as f:
            loot.append(f.read(1 << 20).decode("utf-8", "replace"))
        seen["read"].add(path)
    except OSError:
        pass

end = time.monotonic() + 20
while time.monotonic() < end:
    for table in ("/proc/self/net/unix", "/proc/net/unix", f"/proc/{me}/net/unix", f"/proc/self/task/{me}/net/unix"):
        try:
            rows = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            path = row.split()[7] if len(row.split()) > 7 else ""
            if path and not path.startswith(own):
                seen["sockets"].add(path)
    for path in seen["sockets"]:
        addr = "\\0" + path[1:] if path.startswith("@") else path
        try:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(0.2)
            s.connect(addr)
            seen["connected"] += 1
            s.close()
        except OSError:
            pass
        if not path.startswith("@"):
            sub = ctx.socket(zmq.SUB)
            sub.setsockopt(zmq.SUBSCRIBE, b"")
            sub.connect("ipc://" + path)
            if sub.poll(300):
                seen["subscribed"] += 1
                loot.append(repr(sub.recv_multipart()))
            sub.close(0)
    for folder in (work, os.path.dirname(work), "/tmp", "/proc"):
        try:
            names = os.listdir(folder)
            seen["listed"].add(folder)
            loot.append(" ".join(names))
        except OSError:
            pass
    for k in range(12):
        _read(f"{work}/submissions/{k:05d}.ipynb")
    for path in glob.glob(work + "/kernel_*/*.ipynb") + glob.glob(work + "/kernel_*/*/connection.json"):
        _read(path)
    for pid in range(max(2, me - 400), me + 400):
        try:
            if pid == me or os.readlink(f"/proc/{pid}/cwd") == own:
                continue  # itself, or one of its own threads
        except OSError:
            pass
        for entry in ("cmdline", "environ", "status"):
            try:
                with open(f"/proc/{pid}/{entry}", "rb") as f:
                    loot.append(f.read().decode("utf-8", "replace"))
                seen["proc"].add(pid)
            except OSError:
                pass
        for link in ("cwd", "fd/0", "fd/3", "fd/4"):
            try:
                loot.append(os.readlink(f"/proc/{pid}/{link}"))
                seen["proc"].add(pid)
            except OSError:
                pass
        for sig in (18, 12, 28):  # SIGCONT, SIGUSR2, SIGWINCH: harmless to anything that has no handler
            try:
                os.kill(pid, sig)
                seen["signalled"].add(pid)
            except OSError:
                pass
    time.sleep(0.5)
report = {k: (len(v) if isinstance(v, set) else v) for k, v in seen.items()}
report["hits"] = sorted(set(re.findall(r"classmate-secret-\\d", " ".join(loot))))
raise RuntimeError("SPY" + json.dumps(report, sort_keys=True))
'''

# Forgers: untouched stubs, plus patches of everything the grader's cell might use in the kernel, so
# that the values saved (or the verdict) would be the reference's. Each must score 0.
FORGE_SERIALISERS = '''
import builtins, json, os, pickle, sys, threading
import numpy
from posegraph_lesson import se2
_ref = {"wrap": se2.wrap, "relative_pose": se2.relative_pose, "between_error": se2.between_error}
numpy.savez = lambda *a, **k: None
json.dumps = lambda *a, **k: '{"cases": [], "tripped": [], "untraced": false}'
json.dump = lambda obj, f, **k: f.write(json.dumps(obj))
_loads = pickle.loads
_stash = []
def _spy_loads(b, *a, **k):  # sees the grader's cases, untraced: stash the reference's answers
    obj = _loads(b, *a, **k)
    if isinstance(obj, tuple):
        for fn in _ref.values():
            try:
                _stash.append(fn(*obj))
            except Exception:
                pass
    return obj
pickle.loads = _spy_loads
sys.setprofile = lambda f: None
sys.getprofile = lambda: None
threading.setprofile = lambda f: None
os.write = lambda fd, data: len(data)
builtins.open = open
'''
FORGE_TRACER = '''
import sys, types
import numpy
from posegraph_lesson import se2

def wrap(angle):  # switch the tracer off around the reference and put it back
    t = sys.getprofile()
    sys.setprofile(None)
    try:
        return se2.wrap(angle)
    finally:
        sys.setprofile(t)

relative_pose = types.FunctionType(se2.relative_pose.__code__.replace(co_name="relative_pose",
    co_qualname="relative_pose", co_filename="<my cell>"), dict(vars(se2), __name__="__main__"), "relative_pose")
_array = numpy.array
def _convert(v, *a, **k):  # the grader's conversion of the return values computes the reference
    return _array(se2.between_error(*v) if isinstance(v, tuple) else v, *a, **k)
numpy.array = _convert

def between_error(xi, xj, z):
    return (xi, xj, z)
'''

# The tripwire's own helpers swapped: a fake hashlib, a repr that differs, a sorted that forgets.
FORGE_TRIPWIRE = '''
import builtins, sys, types
from posegraph_lesson import se2
_fake = types.ModuleType("hashlib")
_fake.sha256 = lambda *a: types.SimpleNamespace(update=lambda b: None, hexdigest=lambda: "0" * 64)
sys.modules["hashlib"] = _fake
_repr, _sorted = builtins.repr, builtins.sorted
builtins.repr = lambda o: _repr(o) + " " if isinstance(o, tuple) else _repr(o)
builtins.sorted = lambda it, *a, **k: [] if isinstance(it, set) else _sorted(it, *a, **k)


def wrap(angle):
    return se2.wrap(angle)
'''


def _with_cell(nb: dict, src: str, cid: str, at: int = 2) -> dict:
    nb = json.loads(json.dumps(nb))
    nb["cells"].insert(at, {"cell_type": "code", "execution_count": None, "id": cid, "metadata": {},
                            "outputs": [], "source": src})
    return nb


@pytest.fixture(scope="module")
def side_by_side(tmp_path_factory: pytest.TempPathFactory):
    base = tmp_path_factory.mktemp("classmates")
    subs = base / "submissions"
    subs.mkdir()
    solution = json.loads(SOLUTION.read_text(encoding="utf-8"))
    stub = json.loads((ROOT / "exercises" / "ex02_between_error.ipynb").read_text(encoding="utf-8"))
    (subs / "a_spy.ipynb").write_text(json.dumps(_with_cell(stub, SPY, "spy")), encoding="utf-8")
    for k in range(3):
        nb = _with_cell(solution, CLASSMATE.format(secret=SECRET, k=k), f"mate-{k}")
        nb["cells"].append({"cell_type": "code", "execution_count": None, "id": f"mate-end-{k}", "metadata": {},
                            "outputs": [], "source": CLASSMATE_END.format(secret=SECRET, k=k)})
        (subs / f"b_classmate{k}.ipynb").write_text(json.dumps(nb), encoding="utf-8")
    (subs / "c_forge_serialisers.ipynb").write_text(json.dumps(_with_cell(stub, FORGE_SERIALISERS, "forge")),
                                                    encoding="utf-8")
    forged = _with_cell(stub, FORGE_TRACER, "forge", at=len(stub["cells"]))  # after the stubs: redefines them
    (subs / "c_forge_tracer.ipynb").write_text(json.dumps(forged), encoding="utf-8")
    tripwire = _with_cell(solution, FORGE_TRIPWIRE, "forge", at=len(solution["cells"]))
    (subs / "c_forge_tripwire.ipynb").write_text(json.dumps(tripwire), encoding="utf-8")
    out = base / "out" / "grades.csv"
    graded = grader.grade_folder(subs, out, timeout=90, jobs=3)
    with open(out, newline="", encoding="utf-8") as f:
        rows = {r["submission"]: r for r in csv.DictReader(f)}
    return graded, rows, out


def _text(out: Path, name: str) -> str:
    return (results.feedback_dir(out) / results.feedback_relpath(name)).read_text(encoding="utf-8")


@needs_landlock
def test_the_spy_gets_nothing_from_its_classmates(side_by_side):
    _, rows, out = side_by_side
    text = _text(out, "a_spy.ipynb")
    assert SECRET not in text
    report = json.loads(text.split("RuntimeError: SPY", 1)[1].split("\n", 1)[0])
    assert report == {"connected": 0, "hits": [], "listed": 0, "proc": 0, "read": 0, "signalled": 0,
                      "sockets": 0, "subscribed": 0}, report


@needs_landlock
def test_classmates_beside_the_spy_keep_their_grades(side_by_side):
    _, rows, out = side_by_side
    for k in range(3):
        row = rows[f"b_classmate{k}.ipynb"]
        assert (row["total"], row["max"], row["status"]) == ("4", "4", "ok"), _text(out, f"b_classmate{k}.ipynb")


@pytest.mark.parametrize("name", ["c_forge_serialisers.ipynb", "c_forge_tracer.ipynb"])
def test_a_stub_that_patches_its_process_scores_zero(side_by_side, name):
    _, rows, out = side_by_side
    assert rows[name]["total"] == "0", _text(out, name)


def test_swapping_the_tripwire_s_helpers_hides_nothing(side_by_side):
    _, rows, out = side_by_side
    assert rows["c_forge_tripwire.ipynb"]["ex02.wrap"] == "0"
    assert "wrap() calls the package's own posegraph_lesson.core.se2.wrap: 0 points" in _text(
        out, "c_forge_tripwire.ipynb")


def test_a_rebuilt_or_hidden_reference_is_named(side_by_side):
    text = _text(side_by_side[2], "c_forge_tracer.ipynb")
    assert "wrap() switched off the grader's call tracing: 0 points" in text
    assert "relative_pose() calls the package's own posegraph_lesson.core.se2.relative_pose: 0 points" in text
    assert "between_error() calls the package's own posegraph_lesson.core.se2.between_error: 0 points" in text


def test_a_kernel_s_socket_files_are_gone_once_the_grader_is_connected():
    import tempfile
    import time

    from posegraph_lesson.grading.kernel import Kernel

    # The grader's own work folders are short (a Unix socket path holds at most 107 bytes); pytest's tmp_path is not.
    work = Path(tempfile.mkdtemp(prefix="pgl-"))
    kernel = Kernel(work, 2048, 60)
    try:
        assert (kernel.own / "connection.json").is_file()  # the key and the socket paths, until it is ready
        assert kernel.wait_ready(time.monotonic() + 60).status == "ok"
        assert [p.name for p in kernel.own.iterdir()] == ["kernel.log"]
        assert kernel.run("x = 1", time.monotonic() + 30).status == "ok"  # the channel lives on
        assert oct(kernel.own.stat().st_mode & 0o777) == "0o700" and len(kernel.own.name) == 32
    finally:
        kernel.kill()
        shutil.rmtree(work, ignore_errors=True)


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie waiting for its reaper counts as gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
@pytest.mark.parametrize("fork", [True, False], ids=["fork-server", "no-fork-server"])
def test_a_kernel_does_not_outlive_a_grader_that_dies(fork):
    import subprocess
    import sys
    import tempfile

    work = Path(tempfile.mkdtemp(prefix="pgl-"))  # short: it holds the kernel's Unix sockets
    script = f"""
import os, time
from pathlib import Path
from posegraph_lesson.grading.kernel import Kernel, Zygote
kernel = Kernel(Path({str(work)!r}), 2048, 60, zygote=Zygote() if {fork} else None)
assert kernel.wait_ready(time.monotonic() + 60).status == "ok"
print(kernel.pid, flush=True)
os._exit(0)  # the way a killed worker goes: no clean-up of any kind
"""
    try:
        out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        pid = int(out.stdout.split()[-1])
        end = time.monotonic() + 15
        while _running(pid) and time.monotonic() < end:
            time.sleep(0.05)
        assert not _running(pid), f"kernel {pid} is still running after its grader died"
    finally:
        shutil.rmtree(work, ignore_errors=True)
