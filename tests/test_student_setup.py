"""What `make lab` gives a student: the course and JupyterLab, none of the instructor's or developer's tools.

Read from the project's metadata and the Makefile's plan (``make -n``), never by building a venv: the `lab`
extra's requirements, followed through the installed packages' own metadata, hold no test, grading or book
tool; ``make lab`` installs that extra alone, ``make test`` the developer's; and the student's lab
configuration switches off every part of nbgrader that the instructor's install registers.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
DEV_TOOLS = {"pytest", "nbval", "nbgrader", "sphinx", "myst-nb", "playwright", "ruff", "hypothesis", "nbstripout",
             "pytest-xdist", "dask", "distributed"}
STUDENT_NEEDS = {"jupyterlab", "ipykernel", "ipywidgets", "numpy", "scipy", "sympy", "matplotlib"}


def _extras() -> dict[str, list[str]]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]


def _closure(requirements: list[str], extras_table: dict[str, list[str]]) -> set[str]:
    """Every distribution ``requirements`` pull in: ours expanded from pyproject, the rest from installed metadata."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    seen: set[str] = set()
    todo = [Requirement(r) for r in requirements]
    while todo:
        req = todo.pop()
        name = canonicalize_name(req.name)
        if name == "posegraph-lesson":
            todo += [Requirement(r) for r in project["dependencies"]]
            todo += [Requirement(r) for e in req.extras for r in extras_table[e]]
            continue
        if req.marker is not None and not req.marker.evaluate({"extra": ""}):
            continue
        if name in seen:
            continue
        seen.add(name)
        try:
            requires = metadata.requires(req.name) or []
        except metadata.PackageNotFoundError:
            continue
        todo += [r for r in map(Requirement, requires) if r.marker is None or r.marker.evaluate({"extra": ""})]
    return seen


def test_the_lab_extra_has_what_a_student_needs_and_no_tools():
    extras = _extras()
    got = _closure(["posegraph_lesson[lab,fast]"], extras)
    assert STUDENT_NEEDS <= got, sorted(STUDENT_NEEDS - got)
    assert not got & DEV_TOOLS, sorted(got & DEV_TOOLS)


def test_the_developer_extras_do_have_the_tools():
    got = _closure(["posegraph_lesson[dev,book]"], _extras())
    assert {"pytest", "nbval", "nbgrader", "sphinx", "jupyter-client", "nbformat"} <= got


def _plan(target: str, tmp_path: Path) -> str:
    """What ``make <target>`` would run to set up a venv that does not exist yet (``make -n``, nothing runs)."""
    if shutil.which("make") is None:
        pytest.skip("no make")
    # A plan of the Makefile's defaults: under `make test EXTRAS=...` (CI), MAKEFLAGS would hand that EXTRAS down.
    # (make also exports command-line variables such as EXTRAS into the environment of its recipes.)
    outer = ("MAKEFLAGS", "MFLAGS", "MAKELEVEL", "MAKEOVERRIDES", "EXTRAS", "LAB_EXTRAS")
    env = {k: v for k, v in os.environ.items() if k not in outer}
    res = subprocess.run(["make", "-n", "--no-print-directory", target, f"VENV={tmp_path / 'venv'}",
                          f"PYTHON={sys.executable}"], cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)
    assert res.returncode == 0, res.stderr
    return res.stdout


def _installed_extras(plan: str) -> list[str]:
    """The extras the plan pip-installs, each once (``make -n test`` also prints its sub-make's plan)."""
    return list(dict.fromkeys(re.findall(r"pip install --quiet (?:--only-binary=\S+ )?-e '\.\[([a-z,]+)\]'", plan)))


def test_make_lab_installs_the_lab_extra_only(tmp_path):
    plan = _plan("lab", tmp_path)
    assert _installed_extras(plan) == ["lab", "fast"], plan
    assert "ipykernel install" in plan
    assert re.search(r"JUPYTER_CONFIG_PATH=\S*tools/lab_config \S*jupyter lab", plan), plan


@pytest.mark.parametrize(("target", "extras"), [("test", ["dev,book", "fast", "cluster"]),
                                               ("instructor", ["dev,book", "fast"])])
def test_the_instructor_targets_install_the_tools(target, extras, tmp_path):
    assert _installed_extras(_plan(target, tmp_path)) == extras


def test_lab_then_test_and_back_use_their_own_stamps(tmp_path):
    """Each set of extras has its own stamp: after `make lab` the tools are still installed by `make test`."""
    venv = tmp_path / "venv"
    venv.mkdir()
    (venv / ".installed-lab").touch()  # as if `make lab` had run (newer than pyproject.toml)
    assert _installed_extras(_plan("instructor", tmp_path)) == ["dev,book", "fast"]
    (venv / ".installed-dev-book").touch()
    assert _installed_extras(_plan("lab", tmp_path)) == []
    (venv / ".installed-lab").unlink()
    assert _installed_extras(_plan("lab", tmp_path)) == ["lab", "fast"]


LAB_CONFIG = ROOT / "tools" / "lab_config"


def test_the_student_lab_disables_nbgrader_everywhere_it_registers():
    """Every nbgrader server extension and lab extension the install enables is disabled in the student's lab."""
    pytest.importorskip("nbgrader")
    registered = Path(sys.prefix) / "etc" / "jupyter" / "jupyter_server_config.d" / "nbgrader.json"
    ours = json.loads((LAB_CONFIG / "jupyter_server_config.d" / "nbgrader.json").read_text())
    enabled = json.loads(registered.read_text())["ServerApp"]["jpserver_extensions"]
    assert enabled and all(enabled.values())
    assert ours["ServerApp"]["jpserver_extensions"] == dict.fromkeys(enabled, False)
    labext = Path(sys.prefix) / "share" / "jupyter" / "labextensions" / "@jupyter" / "nbgrader" / "package.json"
    name = json.loads(labext.read_text())["name"]
    page = json.loads((LAB_CONFIG / "labconfig" / "page_config.json").read_text())
    assert page["disabledExtensions"] == {name: True}


def test_the_student_lab_config_takes_effect(monkeypatch):
    """Jupyter's own config lookup, with the folder on JUPYTER_CONFIG_PATH as `make lab` puts it."""
    pytest.importorskip("nbgrader")
    from jupyter_core.paths import jupyter_config_path
    from jupyter_server.extension.config import ExtensionConfigManager
    from jupyterlab_server.config import get_static_page_config

    monkeypatch.setenv("JUPYTER_CONFIG_PATH", str(LAB_CONFIG))
    found = ExtensionConfigManager(read_config_path=jupyter_config_path()).get_jpserver_extensions()
    assert found.get("jupyterlab") is True
    assert not any(on for name, on in found.items() if name.startswith("nbgrader"))
    assert get_static_page_config(level="all")["disabledExtensions"].get("@jupyter/nbgrader") is True


def test_the_readme_says_what_the_file_browser_and_the_sliders_show():
    """The README's (and so the book's student guide's) words on the first screen match the notebooks."""
    sys.path.insert(0, str(ROOT / "tests"))
    import browser_helpers as bh

    readme = " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())
    numbers = sorted(p.name[:2] for p in (ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    course = [n for n in numbers if int(n) < 90]
    appendices = [n for n in numbers if int(n) >= 90]
    assert course == [f"{k:02d}" for k in range(len(course))]
    assert (f"the course's notebooks 00 to {course[-1]} in reading order, then the instructor appendices "
            f"{' and '.join(appendices)}") in readme
    sliders = [p.name[:2] for p in sorted((ROOT / "notebooks").glob("*.ipynb")) if bh.has_widgets(p)]
    assert f"Notebooks with sliders ({', '.join(sliders)})" in readme
