"""Execute notebooks top to bottom in place and drop volatile metadata (``make notebooks``).

Each notebook runs in a fresh kernel with its own folder as the working directory, the same
environment nbval uses in ``make test``. Outputs and execution counts are kept (nbval compares
them); saved widget state and per-cell execution timestamps are removed so re-runs diff cleanly, and
the stored kernelspec is the course's kernel (the one ``make`` registers), so JupyterLab does not
mark the notebook modified on opening.

Usage: python tools/execute_notebooks.py NOTEBOOK.ipynb [...]
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import nbformat
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient

from posegraph_lesson.grading.generator import KERNELSPEC


def clean(nb: nbformat.NotebookNode) -> None:
    """Remove metadata that changes on every run (widget state, timings, collapsed flags); set the kernelspec."""
    nb.metadata.pop("widgets", None)
    nb.metadata["kernelspec"] = dict(KERNELSPEC)
    for cell in nb.cells:
        for key in ("execution", "collapsed", "scrolled", "ExecuteTime"):
            cell.metadata.pop(key, None)


def execute(path: Path, timeout: int = 300) -> None:
    """Run one notebook in a fresh kernel and write it back, outputs included."""
    nb = nbformat.read(path, as_version=4)
    # On POSIX the kernel talks over Unix sockets in a private folder: TCP ports picked by several kernels
    # starting at once can collide, which shows up as a kernel that never answers.
    km = None
    if os.name == "posix":
        km = KernelManager(kernel_name="python3", transport="ipc",
                           ip=os.path.join(tempfile.mkdtemp(prefix="pgl-kernel-"), "kernel"))
    client = NotebookClient(nb, km=km, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    clean(nb)
    nbformat.write(nb, path)


def main(argv: list[str]) -> int:
    for name in argv:
        print(f"executing {name}", flush=True)
        try:
            execute(Path(name))
        except TimeoutError:
            # A kernel that stops answering (seen on a loaded machine) gets one more fresh start.
            print(f"  {name}: a cell timed out; running it once more in a new kernel", flush=True)
            execute(Path(name))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
