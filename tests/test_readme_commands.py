"""The README's commands work as written on a fresh clone, after the set-up the README gives.

A fresh clone: the repository's tracked files (as they are in this working tree) copied into a temporary
folder, with the existing ``.venv`` linked into it in place of ``make instructor`` (building a venv would
take minutes; the set-up targets' plans are tested in ``test_student_setup.py``). ``PYTHONPATH`` points at
the clone, as the clone's own editable install would. Then the README's own code blocks run there in
``bash``, each after the README's activation line: grading a folder, the grading benchmark (with
``--copies 1``, its short mode) and the nbgrader round trip. The nbgrader course is then graded by our
grader as well, and both must give the same points.
"""

from __future__ import annotations

import csv
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")

pytest.importorskip("nbgrader")
if shutil.which("bash") is None or shutil.which("git") is None:
    pytest.skip("needs bash and git", allow_module_level=True)


def code_blocks(text: str) -> list[str]:
    """Every code block of a Markdown text: fenced (```) and indented by four spaces after a blank line."""
    blocks, lines, k = [], text.splitlines(), 0
    while k < len(lines):
        line = lines[k]
        if line.startswith("```"):
            end = next(e for e in range(k + 1, len(lines)) if lines[e].startswith("```"))
            blocks.append("\n".join(lines[k + 1 : end]))
            k = end + 1
        elif line.startswith("    ") and (k == 0 or not lines[k - 1].strip()):
            end = k
            while end < len(lines) and (lines[end].startswith("    ") or not lines[end].strip()):
                end += 1
            blocks.append("\n".join(x[4:] for x in lines[k:end]).strip("\n"))
            k = end
        else:
            k += 1
    return blocks


def block_with(command: str) -> str:
    """The one README code block that contains ``command``."""
    found = [b for b in code_blocks(README) if command in b]
    assert len(found) == 1, f"README.md: {len(found)} code blocks contain {command!r}"
    return found[0]


ACTIVATE = block_with(". .venv/bin/activate").strip()


def test_the_readme_says_the_activation_line_once():
    assert ACTIVATE == ". .venv/bin/activate"
    assert README.count(". .venv/bin/activate") <= 2  # the block, and a reminder where grading is set up
    assert not re.search(r"(?<![.\w])\.venv/bin/(python|pip|jupyter|nbgrader)\b", README), \
        "the README activates the venv once; spell commands without .venv/bin/"


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    """The tracked files of this working tree in a new folder, with the existing venv linked in."""
    out = tmp_path_factory.mktemp("clone") / "posegraph-lesson"
    names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for name in filter(None, names.decode().split("\0")):
        src = ROOT / name
        if src.is_file():
            (out / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, out / name)
    (out / ".venv").symlink_to(Path(sys.prefix), target_is_directory=True)
    data = os.environ.get("POSEGRAPH_LESSON_DATA")
    if data and Path(data).is_dir():  # the real maps beside the clone, where the README's commands find them
        (out.parent / "shared").mkdir()
        (out.parent / "shared" / "datasets").symlink_to(Path(data).resolve(), target_is_directory=True)
    return out


def run(clone: Path, script: str, timeout: float = 900) -> subprocess.CompletedProcess:
    """``script`` in bash at the clone's root, after the README's activation line; fails on the first error."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV", "NBGRADER"))}
    env["PYTHONPATH"] = str(clone)  # what the clone's own editable install would give
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if not p.startswith(sys.prefix))
    res = subprocess.run(["bash", "-c", f"set -euo pipefail\n{ACTIVATE}\n{script}"], cwd=clone, env=env,
                         capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{script}\n--- stdout\n{res.stdout[-3000:]}\n--- stderr\n{res.stderr[-3000:]}"
    return res


def test_the_venv_is_the_clones(clone):
    out = run(clone, 'python -c "import posegraph_lesson, sys; print(posegraph_lesson.__file__); print(sys.prefix)"')
    package, prefix = out.stdout.split()
    assert Path(package).is_relative_to(clone) and Path(prefix).resolve() == Path(sys.prefix).resolve()


def test_grading_a_folder_as_written(clone):
    subs = clone / "submissions"
    subs.mkdir()
    shutil.copy(clone / "solutions" / "ex02_between_error.ipynb", subs / "alice.ipynb")
    shutil.copy(clone / "exercises" / "ex05_gauge.ipynb", subs / "bob.ipynb")
    run(clone, block_with("python -m posegraph_lesson grade submissions/"))
    with open(clone / "grades.csv", newline="", encoding="utf-8") as f:
        rows = {r["submission"]: r for r in csv.DictReader(f)}
    assert (rows["alice.ipynb"]["total"], rows["alice.ipynb"]["status"]) == ("4", "ok")
    assert rows["bob.ipynb"]["total"] == "0"


def test_the_grading_benchmark_in_its_short_mode(clone):
    assert "`python benchmarks/grade_bench.py" in README
    out = run(clone, "python benchmarks/grade_bench.py --copies 1")
    assert re.search(r"full marks: (\d+) / \1\b", out.stdout), out.stdout


def test_solving_a_real_map_as_written(clone):
    if not (clone.parent / "shared" / "datasets" / "m3500a.g2o").is_file():
        pytest.skip("the real maps are not beside the checkout (POSEGRAPH_LESSON_DATA)")
    out = run(clone, block_with("python -m posegraph_lesson solve ../shared/datasets/"))
    assert "error" not in out.stderr.lower(), out.stderr


def _gradebook_points(course: Path, exercise: str) -> dict[str, float]:
    from nbgrader.api import Gradebook

    with Gradebook(f"sqlite:///{course / 'gradebook.db'}", "posegraph") as gb:
        return {s.student.id: float(s.score) for s in gb.assignment_submissions(exercise)}


WRAPPER = "def wrap(angle):\n    return se2.wrap(angle)\n"


def test_the_nbgrader_round_trip_as_written_agrees_with_our_grader(clone):
    import json

    block = block_with("nbgrader autograde")
    run(clone, block)
    course = clone / "course"
    name = "ex02_between_error"
    released = json.loads((course / "release" / name / f"{name}.ipynb").read_text(encoding="utf-8"))
    ours = json.loads((clone / "exercises" / f"{name}.ipynb").read_text(encoding="utf-8"))
    assert [c["source"] for c in released["cells"]] == [c["source"] for c in ours["cells"]]
    with open(course / "grades.csv", newline="", encoding="utf-8") as f:
        assert {r["student_id"]: float(r["score"]) for r in csv.DictReader(f)} == {"alice": 0.0}
    # Two more students, graded by nbgrader and by our grader: a solution, and one whose wrap() calls the package's.
    sol = json.loads((clone / "solutions" / f"{name}.ipynb").read_text(encoding="utf-8"))
    wrapper = json.loads(json.dumps(sol))
    cell = next(c for c in wrapper["cells"] if c.get("id") == f"{name}-wrap-solution")
    cell["source"] = WRAPPER
    handed_in = clone / "handed_in"
    for student, nb in (("bob", sol), ("carol", wrapper)):
        (course / "submitted" / student / name).mkdir(parents=True)
        text = json.dumps(nb)
        (course / "submitted" / student / name / f"{name}.ipynb").write_text(text, encoding="utf-8")
        (handed_in / student).mkdir(parents=True)
        (handed_in / student / f"{name}.ipynb").write_text(text, encoding="utf-8")
    run(clone, "cd course\nnbgrader db student add bob\nnbgrader db student add carol\n"
               f"nbgrader autograde {name}\n"
               "cd ..\npython -m posegraph_lesson grade handed_in/ --out ours.csv --jobs 2")
    theirs = _gradebook_points(course, name)
    with open(clone / "ours.csv", newline="", encoding="utf-8") as f:
        mine = {r["submission"].split("/")[0]: float(r["total"]) for r in csv.DictReader(f)}
    assert theirs == {"alice": 0.0, "bob": 4.0, "carol": 3.0}
    assert {k: theirs[k] for k in mine} == mine
