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
import time
from pathlib import Path

import pytest

from posegraph_lesson.grading import grader, report, sandbox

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
numpy.savez = lambda path, **arrays: os.mkfifo(path)  # the grader would block reading it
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
    assert written == ["grades.csv"] + sorted(f"grades_feedback/{report.feedback_name(s)}" for s in rows)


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
    text = (report.feedback_dir(out) / report.feedback_name(f"{name}.ipynb")).read_text(encoding="utf-8")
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
    row = attacked[2]["fifo.ipynb"]
    assert (row["exercise"], row["total"]) == ("ex02_between_error", "0")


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
