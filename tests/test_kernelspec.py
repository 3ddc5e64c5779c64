"""Every committed notebook stores the kernel the Makefile registers, so none opens as modified.

JupyterLab rewrites a stored kernelspec that differs from the installed kernel's on opening (and marks the
notebook modified); ``tools/execute_notebooks.py`` and the exercise generator write the course's one.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import nbformat
import pytest

from posegraph_lesson.grading import generator

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted(p for folder in ("notebooks", "solutions", "exercises") for p in (ROOT / folder).glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_stored_kernelspec_is_the_course_kernel(path):
    nb = nbformat.read(path, as_version=4)
    assert nb.metadata.get("kernelspec") == generator.KERNELSPEC


def test_every_folder_has_notebooks():
    assert {p.parent.name for p in NOTEBOOKS} == {"notebooks", "solutions", "exercises"}


def test_the_makefile_registers_that_kernel():
    install = re.search(r"ipykernel install .*", (ROOT / "Makefile").read_text())
    assert install, "the Makefile registers no kernel"
    spec = generator.KERNELSPEC
    assert f"--name {spec['name']}" in install.group(0)
    assert f'--display-name "{spec["display_name"]}"' in install.group(0)


def _execute_tool():
    spec = importlib.util.spec_from_file_location("execute_notebooks", ROOT / "tools" / "execute_notebooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_execute_tool_writes_the_kernelspec():
    nb = nbformat.v4.new_notebook(metadata={"kernelspec": {"display_name": "Python 3", "language": "python",
                                                           "name": "python3"}, "widgets": {"x": 1}})
    _execute_tool().clean(nb)
    assert nb.metadata["kernelspec"] == generator.KERNELSPEC and "widgets" not in nb.metadata


def test_generator_writes_the_kernelspec():
    nb = nbformat.read(ROOT / "solutions" / "ex02_between_error.ipynb", as_version=4)
    nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
    assert generator.sync_metadata(nb, "ex02")
    assert nb.metadata["kernelspec"] == generator.KERNELSPEC
    assert generator.make_exercise(nb).metadata["kernelspec"] == generator.KERNELSPEC
