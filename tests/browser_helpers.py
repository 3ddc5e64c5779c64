"""Drive the course the way a student does: JupyterLab in headless Chromium (tests/test_browser.py).

The pieces are small and independent so that a failure names its stage: finding the notebooks that
have widgets, starting a throw-away JupyterLab server, waiting for a notebook's kernel to be really
connected, running all cells, collecting error outputs, and moving a slider with the keyboard.

JupyterLab is started with ``--LabApp.expose_app_in_browser=True`` so the page exposes
``window.jupyterapp``: the kernel's connection status and the notebook model are read from the running
application itself, and cross-checked with the server's REST API (``/api/sessions``).
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shlex
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import nbformat

#: Debian's Chromium (``apt-get install chromium``); Playwright's own browser download is not used.
CHROMIUM = Path("/usr/bin/chromium")

#: Chromium flags for a headless run in a container. ``--disable-dev-shm-usage``: containers often have a 64 MB /dev/shm
#: (Debian's launcher means to add it then, but its size check misparses ``findmnt`` output).
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
    "--disable-dev-shm-usage",
]

#: What marks a code cell as one that builds widgets: ``interactive(``/``interact(``, an ``ipywidgets``
#: import, a ``..._widget(`` builder (``posegraph_lesson.teach.widgets``) or a ``widgets.XxxSlider(``. A bare
#: ``widgets.`` is not enough: the package's ``widgets`` module also has plain helpers (``position_rms``).
WIDGET_PATTERN = re.compile(r"\binteractive\(|\binteract\(|\bipywidgets\b|\w_widget\(|\bwidgets\.\w*Slider\(")

#: The MIME type of a displayed widget in a saved (executed) notebook.
WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"

#: An error line as IPython and Python print it (``ValueError: ...``, ``ValueError   Traceback ...``).
ERROR_LINE = re.compile(r"^\s*\w*(Error|Exception)\b", re.MULTILINE)


# --------------------------------------------------------------------------------------------- notebooks
def has_widgets(path: Path) -> bool:
    """True when the notebook at ``path`` has widgets: a code cell builds some (see ``WIDGET_PATTERN``)
    or a saved output displays one."""
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        if WIDGET_PATTERN.search(cell.source) or any(WIDGET_VIEW in out.get("data", {}) for out in cell.outputs):
            return True
    return False


def default_url_from_makefile(makefile: Path) -> str:
    """The ``--LabApp.default_url`` of the Makefile's ``lab`` target: where ``make lab`` opens the course.

    Raises
    ------
    ValueError
        When the Makefile has no ``lab`` target with a ``--LabApp.default_url=...`` option.
    """
    text = makefile.read_text()
    match = re.search(r"^lab:.*\n((?:\t.*\n?)+)", text, re.MULTILINE)
    if match is None:
        raise ValueError(f"{makefile}: no 'lab' target")
    for line in match.group(1).splitlines():
        for word in shlex.split(line.strip()):
            if word.startswith("--LabApp.default_url="):
                return word.split("=", 1)[1]
    raise ValueError(f"{makefile}: the 'lab' target sets no --LabApp.default_url")


def widget_notebook() -> nbformat.NotebookNode:
    """A tiny notebook with one ``interactive`` FloatSlider driving a printed value and a plot.

    It checks the harness itself (widgets render, a slider moves, the output follows) independently
    of the course notebooks.
    """
    code = """\
# NBVAL_IGNORE_OUTPUT
import matplotlib.pyplot as plt
import numpy as np
from ipywidgets import FloatSlider, interactive


def show(theta=0.5):
    print(f"theta = {theta:.2f}, cos(theta) = {np.cos(theta):.4f}")
    fig, ax = plt.subplots(figsize=(3, 2))
    t = np.linspace(0.0, theta, 20)
    ax.plot(np.cos(t), np.sin(t))
    ax.set_title(f"theta = {theta:.2f}")
    plt.show()


interactive(show, theta=FloatSlider(value=0.5, min=0.0, max=3.0, step=0.1))
"""
    cells = [nbformat.v4.new_markdown_cell("# Harness self-check\n\n> One slider, one printed value, one plot."),
             nbformat.v4.new_code_cell(code)]
    nb = nbformat.v4.new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return nb


# ------------------------------------------------------------------------------------------------ server
def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class LabServer:
    """A running JupyterLab server: ``url`` is its base URL, ``token`` its login token."""

    process: subprocess.Popen
    port: int
    token: str
    root: Path
    log_path: Path
    _log: object = field(repr=False, default=None)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def api(self, path: str, method: str = "GET", timeout: float = 10.0):
        """Call the REST API at ``path`` (e.g. ``/api/sessions``) and return the decoded JSON (or None)."""
        request = urllib.request.Request(self.url + path, method=method,
                                         headers={"Authorization": f"token {self.token}"})
        with urllib.request.urlopen(request, timeout=timeout) as response:
            body = response.read()
        return json.loads(body) if body else None

    def log_tail(self, n: int = 60) -> str:
        """The last ``n`` lines of the server's log (for failure messages)."""
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return "(no server log)"

    def close_sessions(self) -> None:
        """Shut down every notebook session and its kernel (errors ignored: used while cleaning up)."""
        try:
            for session in self.api("/api/sessions"):
                self.api(f"/api/sessions/{session['id']}", method="DELETE", timeout=30)
        except (OSError, ValueError, urllib.error.URLError):
            pass

    def stop(self) -> None:
        """Shut the kernels and the server down; kill the process group if it does not stop in time."""
        if self.process.poll() is None:
            try:  # kernels run in their own sessions: ask the server to shut them down first
                for kernel in self.api("/api/kernels"):
                    self.api(f"/api/kernels/{kernel['id']}", method="DELETE", timeout=20)
            except (OSError, ValueError, urllib.error.URLError):
                pass
            for sig, wait in ((signal.SIGTERM, 20), (signal.SIGKILL, 10)):
                try:
                    os.killpg(self.process.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    self.process.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
        if self._log is not None:
            self._log.close()


def start_lab(root: Path, runtime: Path, default_url: str, env: dict[str, str] | None = None,
              attempts: int = 3, timeout: float = 180.0) -> LabServer:
    """Start ``python -m jupyterlab`` serving ``root`` on 127.0.0.1 and wait until its API answers.

    Parameters
    ----------
    root
        Folder served (``--notebook-dir``), a temporary copy: JupyterLab autosaves open notebooks.
    runtime
        Private folder for Jupyter's runtime, config, settings and workspace files (nothing of the
        user's own JupyterLab set-up leaks in, nothing of the test leaks out).
    default_url
        ``--LabApp.default_url``, as in the Makefile's ``lab`` target.
    env
        Environment for the server and its kernels (default: ``os.environ``).
    attempts
        Server starts tried, each on a new free port (another process may take the port first).
    timeout
        Seconds to wait for each start.
    """
    env = dict(os.environ if env is None else env)
    for name, sub in (("JUPYTER_RUNTIME_DIR", "runtime"), ("JUPYTER_CONFIG_DIR", "config"),
                      ("JUPYTERLAB_SETTINGS_DIR", "settings"), ("JUPYTERLAB_WORKSPACES_DIR", "workspaces")):
        env[name] = str(runtime / sub)
        (runtime / sub).mkdir(parents=True, exist_ok=True)
    # No "would you like to receive Jupyter news?" toast over the notebook (and no network call).
    (runtime / "config" / "labconfig").mkdir(exist_ok=True)
    (runtime / "config" / "labconfig" / "page_config.json").write_text(
        json.dumps({"disabledExtensions": {"@jupyterlab/apputils-extension:announcements": True}}))
    env.setdefault("PYDEVD_DISABLE_FILE_VALIDATION", "1")
    failures = []
    for attempt in range(1, attempts + 1):
        port, token = free_port(), secrets.token_hex(16)
        log_path = runtime / f"jupyterlab-{attempt}.log"
        log = open(log_path, "w")  # noqa: SIM115 (closed by LabServer.stop)
        cmd = [sys.executable, "-m", "jupyterlab", "--no-browser", f"--notebook-dir={root}",
               f"--LabApp.default_url={default_url}", "--LabApp.expose_app_in_browser=True",
               "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
               "--ServerApp.ip=127.0.0.1", f"--ServerApp.port={port}", "--ServerApp.port_retries=0",
               f"--IdentityProvider.token={token}", "--ServerApp.terminals_enabled=False"]
        if os.geteuid() == 0:  # CI containers run as root; JupyterLab refuses that without the flag
            cmd.append("--allow-root")
        process = subprocess.Popen(cmd, cwd=root, env=env, stdout=log, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL, start_new_session=True)
        server = LabServer(process, port, token, root, log_path, log)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and process.poll() is None:
            try:
                server.api("/api/status", timeout=5)
                return server
            except (OSError, ValueError, urllib.error.URLError):
                time.sleep(0.5)
        failures.append(f"attempt {attempt} (port {port}, exit code {process.poll()}):\n{server.log_tail(20)}")
        server.stop()
    raise RuntimeError("JupyterLab did not start:\n" + "\n\n".join(failures))


# -------------------------------------------------------------------------------------------------- page
def save_palette_screenshot(page, target: Path, colors: int = 64) -> None:
    """Write the visible page to ``target`` as a small palette PNG (the README's screenshots in docs/)."""
    from PIL import Image

    raw = target.with_suffix(".raw.png")
    page.screenshot(path=str(raw))
    with Image.open(raw) as image:
        image.convert("RGB").quantize(colors=colors, method=Image.Quantize.MEDIANCUT).save(target, optimize=True)
    raw.unlink()


#: JavaScript: the current notebook panel's path, session and kernel as JupyterLab sees them.
_KERNEL_STATE = """() => {
  const app = window.jupyterapp;
  const panel = app && app.shell.currentWidget;
  const sc = panel && panel.sessionContext;
  if (!sc) { return null; }
  const kernel = sc.session && sc.session.kernel;
  return {path: sc.path, ready: sc.isReady, busy: sc.kernelDisplayStatus,
          status: kernel ? kernel.status : null, connection: kernel ? kernel.connectionStatus : null,
          kernelId: kernel ? kernel.id : null};
}"""

#: JavaScript: one entry per code cell: execution count, whether it is queued/running, error outputs.
_CELLS = """() => {
  const panel = window.jupyterapp.shell.currentWidget;
  const out = [];
  panel.content.widgets.forEach((cell, index) => {
    if (cell.model.type !== 'code') { return; }
    const prompt = cell.node.querySelector('.jp-InputArea-prompt');
    const errors = [];
    for (let k = 0; k < cell.model.outputs.length; k++) {
      const o = cell.model.outputs.get(k).toJSON();
      if (o.output_type === 'error') { errors.push(o.ename + ': ' + o.evalue); }
    }
    const source = cell.model.sharedModel.getSource();
    out.push({index: index, count: cell.model.executionCount, nonempty: source.trim().length > 0,
              prompt: prompt ? prompt.textContent : '', errors: errors,
              source: source.slice(0, 80)});
  });
  return out;
}"""

#: JavaScript: text of everything the outputs of the notebook show, stderr outputs separately.
_OUTPUT_TEXT = """() => {
  const panel = window.jupyterapp.shell.currentWidget;
  const stderr = Array.from(panel.node.querySelectorAll(
      '.jp-OutputArea-output[data-mime-type="application/vnd.jupyter.stderr"]')).map(n => n.textContent);
  const all = Array.from(panel.node.querySelectorAll('.jp-OutputArea-output')).map(n => n.textContent);
  return {stderr: stderr, all: all};
}"""


def wait_for(predicate, timeout: float, what: str, interval: float = 0.5):
    """Call ``predicate()`` until it returns something truthy; raise TimeoutError naming ``what``."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what} (last: {last!r})")


def open_notebook(page, server: LabServer, path: str | None, timeout: float = 180.0) -> None:
    """Open ``/lab/tree/<path>`` (or, with ``path=None``, the server's root URL, where ``make lab`` lands)."""
    # ``reset``: a fresh workspace, so tabs of the previous notebooks do not come back
    target = f"{server.url}/lab/tree/{path}?reset&" if path else f"{server.url}/?"
    page.goto(f"{target}token={server.token}", wait_until="domcontentloaded", timeout=timeout * 1000)
    page.wait_for_function("() => window.jupyterapp && window.jupyterapp.shell.currentWidget"
                           " && window.jupyterapp.shell.currentWidget.sessionContext", timeout=timeout * 1000)


def wait_kernel_connected(page, server: LabServer, timeout: float = 180.0) -> dict:
    """Wait until the open notebook's kernel is connected and idle, in the page and on the server.

    The page must see its kernel's websocket ``connectionStatus == 'connected'`` and status ``idle``;
    the server's ``/api/sessions`` must list the same kernel as idle with at least one connection.
    Returns the page's view of the kernel (path, kernelId, ...).
    """

    def connected():
        state = page.evaluate(_KERNEL_STATE)
        if not state or not state["ready"] or state["connection"] != "connected" or state["status"] != "idle":
            return None
        for session in server.api("/api/sessions"):
            kernel = session.get("kernel") or {}
            if kernel.get("id") == state["kernelId"]:
                ok = kernel.get("execution_state") == "idle" and kernel.get("connections", 0) >= 1
                return state if ok else None
        return None

    return wait_for(connected, timeout, "the notebook's kernel to connect")


#: JavaScript: count the kernel's ``execute_input`` messages from now on (one per cell it starts running).
_ARM_COUNTER = """() => {
  const kernel = window.jupyterapp.shell.currentWidget.sessionContext.session.kernel;
  window.__courseExecuted = 0;
  if (!window.__courseCounting) {
    window.__courseCounting = true;
    kernel.iopubMessage.connect((_, msg) => {
      if (msg.header.msg_type === 'execute_input') { window.__courseExecuted += 1; }
    });
  }
}"""


def run_all_cells(page, timeout: float = 20.0) -> str:
    """Run all cells as a student does: menu Run > Run All Cells. Returns how it was started.

    Falls back to the same command through ``jupyterapp.commands`` when the menu does not open
    (the menu is JupyterLab's, not the course's: this test is about the notebooks). Before that, the
    page starts counting the cells the kernel runs (see ``wait_all_executed``).
    """
    page.evaluate(_ARM_COUNTER)
    try:
        page.locator(".lm-MenuBar-itemLabel", has_text=re.compile(r"^Run$")).click(timeout=timeout * 1000)
        page.locator(".lm-Menu-itemLabel", has_text=re.compile(r"^Run All Cells$")).click(timeout=timeout * 1000)
        return "menu"
    except Exception:  # noqa: BLE001 (any Playwright error: use the command instead)
        page.keyboard.press("Escape")
        page.evaluate("() => window.jupyterapp.commands.execute('notebook:run-all-cells')")
        return "command"


def wait_all_executed(page, timeout: float) -> list[dict]:
    """Wait until the kernel has run every non-empty code cell, none shows ``[*]`` and the kernel is idle.

    The committed notebooks already carry execution counts, so "every cell has a count" alone would
    pass before anything ran: the kernel's ``execute_input`` messages since ``run_all_cells`` are
    counted too. Stops early (returning the cells) as soon as a cell has an error output: JupyterLab
    then skips the remaining cells.
    """

    def done():
        state = page.evaluate(_KERNEL_STATE)
        cells = page.evaluate(_CELLS)
        if any(c["errors"] for c in cells):
            return cells
        started = page.evaluate("() => window.__courseExecuted")
        if started < sum(c["nonempty"] for c in cells):
            return None
        if state["status"] != "idle" or state["connection"] != "connected":
            return None
        if all(c["count"] is not None and "*" not in c["prompt"] for c in cells if c["nonempty"]):
            return cells
        return None

    return wait_for(done, timeout, "all cells to finish", interval=1.0)


def _summary(text: str, tail: int = 700) -> str:
    """An error output in short: its last line (the exception) first, then its last ``tail`` characters."""
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return (lines[-1] if lines else "") + "\n" + text.strip()[-tail:]


def page_errors(page) -> list[str]:
    """Everything on the open notebook that looks like an error, one message per problem found.

    Error outputs of cells (tracebacks), stderr outputs with a traceback or an ``...Error`` line
    (also inside widget Output areas, where ``interactive`` shows its callback's exceptions), and
    ipywidgets' "Error displaying widget" placeholder.
    """
    problems = [f"cell {c['index']} ({c['source']!r}): {e}" for c in page.evaluate(_CELLS) for e in c["errors"]]
    texts = page.evaluate(_OUTPUT_TEXT)
    for text in texts["stderr"]:
        if "Traceback" in text or ERROR_LINE.search(text):
            problems.append("stderr output: " + _summary(text))
    for text in texts["all"]:
        if "Traceback (most recent call last)" in text and not any(_summary(text) in p for p in problems):
            problems.append("output with a traceback: " + _summary(text))
    if any("Error displaying widget" in text for text in texts["all"]):
        problems.append("'Error displaying widget' in an output")
    return problems


#: JavaScript (argument: the slider's index among all sliders): what the widget area around the slider
#: shows, without the controls themselves (their readouts change with the value).
_DRIVEN_OUTPUT = """(index) => {
  const slider = document.querySelectorAll('.jp-NotebookPanel .widget-slider')[index];
  const area = slider.closest('.widget-interact') || slider.closest('.jp-Cell');
  const parts = [];
  area.querySelectorAll('img').forEach(n => parts.push('img:' + n.src.length + ':' + n.src.slice(-200)));
  area.querySelectorAll('svg.main-svg, canvas').forEach(n => parts.push('fig:' + n.outerHTML.length));
  area.querySelectorAll('.jp-RenderedText, .jp-RenderedHTMLCommon, .jp-RenderedLatex, .widget-html-content,'
                        + ' .widget-label:not(.widget-readout)')
      .forEach(n => { if (!n.closest('.widget-slider')) { parts.push("text:" + n.textContent); } });
  return parts.join('\\n');
}"""

_SLIDER_READOUT = """(index) => {
  const slider = document.querySelectorAll('.jp-NotebookPanel .widget-slider')[index];
  const r = slider.querySelector('.widget-readout');
  return r ? (r.value !== undefined && r.value !== '' ? r.value : r.textContent) : '';
}"""


def slider_areas(page) -> list[int]:
    """Indices (among all sliders on the page) of the first slider of each widget area.

    A widget area is an ``interactive``'s box, or the cell when a slider lives outside one.
    """
    return page.evaluate("""() => {
      const seen = new Set(); const first = [];
      document.querySelectorAll('.jp-NotebookPanel .widget-slider').forEach((s, i) => {
        const area = s.closest('.widget-interact') || s.closest('.jp-Cell');
        if (!seen.has(area)) { seen.add(area); first.push(i); }
      });
      return first;
    }""")


def move_slider(page, index: int, presses: int = 3, timeout: float = 120.0) -> tuple[str, str]:
    """Focus slider ``index``'s handle, press ArrowRight (ArrowLeft at the maximum) and wait for its output.

    Returns the driven output before and after (see ``_DRIVEN_OUTPUT``); raises TimeoutError when
    the slider's value or the output it drives does not change.
    """
    slider = page.locator(".jp-NotebookPanel .widget-slider").nth(index)
    slider.scroll_into_view_if_needed(timeout=timeout * 1000)
    handle = slider.locator(".noUi-handle, .ui-slider-handle").first
    before = page.evaluate(_DRIVEN_OUTPUT, index)
    value = page.evaluate(_SLIDER_READOUT, index)
    for key in ("ArrowRight", "ArrowLeft"):
        handle.focus(timeout=timeout * 1000)
        for _ in range(presses):
            handle.press(key)
            time.sleep(0.2)
        try:
            wait_for(lambda: page.evaluate(_SLIDER_READOUT, index) != value, 5.0, "the slider to move")
            break
        except TimeoutError:
            continue  # at the maximum: go the other way
    else:
        raise TimeoutError(f"slider {index} does not move with the keyboard (value stays {value!r})")

    def settled():
        # interactive clears its Output and then refills it: wait for a changed and steady view, kernel idle
        first = page.evaluate(_DRIVEN_OUTPUT, index)
        time.sleep(1.0)
        state = page.evaluate(_KERNEL_STATE)
        second = page.evaluate(_DRIVEN_OUTPUT, index)
        return second if second == first != before and state["status"] == "idle" else None

    after = wait_for(settled, timeout, f"the output driven by slider {index} to change")
    return before, after
