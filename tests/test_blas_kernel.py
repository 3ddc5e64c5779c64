"""The other-CPU pass of ``make test`` really runs the notebooks under another BLAS kernel.

``make nbval-other-cpu`` sets ``OPENBLAS_CORETYPE`` (Prescott by default) and runs strict nbval again. That
is only a check if (1) the variable reaches the kernels nbval starts and (2) OpenBLAS then uses another
kernel than the one this machine picks by itself. Both are read back from a kernel started the way nbval
starts one with ``--nbval-current-env``: threadpoolctl's ``threadpool_info()`` reports the ``architecture``
of every OpenBLAS that NumPy and SciPy loaded.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from queue import Empty

import pytest

pytest.importorskip("threadpoolctl")
nbval_kernel = pytest.importorskip("nbval.kernel")

ROOT = Path(__file__).resolve().parents[1]
CODE = ("import json, numpy, scipy.linalg, threadpoolctl; "
        "print(json.dumps(sorted({d.get('architecture') or '?' for d in threadpoolctl.threadpool_info() "
        "if d.get('internal_api') == 'openblas'})))")

pytestmark = pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                                reason="OPENBLAS_CORETYPE names x86-64 kernels (Prescott, Haswell, SkylakeX)")


def architectures_in_nbval_kernel() -> list[str]:
    """OpenBLAS architectures reported inside a kernel started as nbval starts it (environment inherited)."""
    kernel = nbval_kernel.RunningKernel(nbval_kernel.CURRENT_ENV_KERNEL_NAME, cwd=str(ROOT / "notebooks"))
    try:
        msg_id = kernel.execute_cell_input(CODE, allow_stdin=False)
        text = []
        while True:
            try:
                msg = kernel.get_message("iopub", timeout=120)
            except Empty:
                raise AssertionError("the kernel did not answer within 120 s") from None
            if msg["parent_header"].get("msg_id") != msg_id:
                continue
            if msg["msg_type"] == "stream":
                text.append(msg["content"]["text"])
            elif msg["msg_type"] == "error":
                raise AssertionError("\n".join(msg["content"]["traceback"]))
            elif msg["msg_type"] == "status" and msg["content"]["execution_state"] == "idle":
                break
    finally:
        kernel.stop()
    return json.loads("".join(text))


def architectures_in_subprocess(coretype: str | None) -> list[str]:
    """The same report from a plain Python process with ``OPENBLAS_CORETYPE`` set to ``coretype`` (None: unset)."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    if coretype is not None:
        env["OPENBLAS_CORETYPE"] = coretype
    out = subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_nbval_kernels_inherit_openblas_coretype_and_it_changes_the_kernel(monkeypatch):
    default = architectures_in_subprocess(None)
    assert default, "NumPy/SciPy loaded no OpenBLAS: OPENBLAS_CORETYPE would change nothing"
    monkeypatch.setenv("OPENBLAS_CORETYPE", "Prescott")
    inside = architectures_in_nbval_kernel()
    assert inside == architectures_in_subprocess("Prescott")
    assert inside != default, f"Prescott gives the machine's own kernel {default}: the other-CPU pass checks nothing"


def test_this_run_uses_the_requested_kernel():
    """Under ``make nbval-other-cpu`` (the variable set): the notebooks' kernels use that BLAS kernel."""
    coretype = os.environ.get("OPENBLAS_CORETYPE")
    if not coretype:
        pytest.skip("OPENBLAS_CORETYPE is not set (it is in make nbval-other-cpu)")
    inside = architectures_in_nbval_kernel()
    assert inside == architectures_in_subprocess(coretype)
    if coretype.lower() not in {a.lower() for a in architectures_in_subprocess(None)}:
        assert inside != architectures_in_subprocess(None), f"{coretype} did not change the BLAS kernel"
