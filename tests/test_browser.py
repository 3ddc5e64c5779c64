"""The course in a real browser: JupyterLab in headless Chromium, driven by playwright-python.

One JupyterLab server per test module serves a temporary copy of ``notebooks/`` (JupyterLab autosaves:
never the repository itself), started like ``make lab`` (same ``--LabApp.default_url``, read from the
Makefile, and the student's configuration ``tools/lab_config`` on ``JUPYTER_CONFIG_PATH``). Cases:

- ``make-lab-landing``: the server's root URL, where a student's browser lands, must open the notebook
  the Makefile names, with no part of nbgrader on the screen (its lab extension not loaded, its server
  extensions silent), even where the instructor's tools are installed; then it is run like the others.
- every notebook in ``notebooks/`` with widgets (a code cell mentions ``interactive(``, ``interact(``
  or ``widgets.``), found when the test runs;
- ``harness-self-check``: a tiny notebook written here (a FloatSlider driving a print and a plot), which
  checks the harness itself whatever the course notebooks are.

For each: wait until the kernel is connected (the page's websocket and the server's session), Run >
Run All Cells, wait until every cell has run, assert no error output, no traceback (also inside widget
outputs) and no "Error displaying widget", move the first slider of each widget area with the keyboard
and assert the output it drives changes, and save a screenshot under the test's temporary folder.

The server and kernels inherit the environment: ``PYTHONPATH=/some/copy`` runs the notebooks against
another copy of ``posegraph_lesson`` (used to check that a broken widget callback fails this test).
``POSEGRAPH_LESSON_SCREENSHOT=docs/first_notebook.png`` also writes the landing page, compressed, there
(``make screenshots`` does that: the README's picture of what a student sees first).

Needs Debian's ``chromium`` (/usr/bin/chromium) and ``pip install playwright`` (never ``playwright
install``: the system browser is used); skipped with the reason otherwise.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import browser_helpers as bh
import nbformat
import pytest

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
#: The student's JupyterLab configuration, which ``make lab`` puts on JUPYTER_CONFIG_PATH (tests/test_student_setup.py).
LAB_CONFIG = ROOT / "tools" / "lab_config"
SELF_CHECK = "harness_self_check.ipynb"

try:
    from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover - depends on the machine
    sync_playwright = None

if not bh.CHROMIUM.is_file():
    pytest.skip(f"no Chromium at {bh.CHROMIUM} (Debian: apt-get install chromium)", allow_module_level=True)
if sync_playwright is None:
    pytest.skip("playwright-python is not installed (pip install playwright; the system Chromium is used)",
                allow_module_level=True)

#: Where ``make lab`` opens the course, e.g. /lab/tree/notebooks/00_setup_and_notation.ipynb.
DEFAULT_URL = bh.default_url_from_makefile(ROOT / "Makefile")
FIRST = DEFAULT_URL.removeprefix("/lab/tree/")
# The first notebook is the landing case (its sliders, if any, are moved there).
WIDGET_NOTEBOOKS = sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")
                          if f"notebooks/{p.name}" != FIRST and bh.has_widgets(p))

CASES = [pytest.param(None, id="make-lab-landing")]
CASES += [pytest.param(f"notebooks/{name}", id=name.removesuffix(".ipynb")) for name in WIDGET_NOTEBOOKS]
CASES += [pytest.param(SELF_CHECK, id="harness-self-check")]

# Generous: 2 shared cores, a cold JupyterLab and kernels that import scipy/sympy/matplotlib.
OPEN_TIMEOUT = 240.0
RUN_TIMEOUT = 600.0
SLIDER_TIMEOUT = 180.0


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """JupyterLab on a temporary copy of notebooks/ (plus the self-check notebook), shut down at the end."""
    base = tmp_path_factory.mktemp("browser")
    root = base / "course"
    root.mkdir()
    if NOTEBOOKS.is_dir():
        shutil.copytree(NOTEBOOKS, root / "notebooks", ignore=shutil.ignore_patterns(".ipynb_checkpoints"))
    nbformat.write(bh.widget_notebook(), root / SELF_CHECK)
    env = dict(os.environ, JUPYTER_CONFIG_PATH=str(LAB_CONFIG))
    server = bh.start_lab(root, base / "jupyter", DEFAULT_URL, env=env)
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def browser(lab, tmp_path_factory):
    """Headless Chromium with a fresh profile (``--user-data-dir``), closed at the end."""
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(profile), executable_path=str(bh.CHROMIUM), headless=True, args=bh.CHROMIUM_ARGS,
            viewport={"width": 1000, "height": 700})
        context.set_default_timeout(OPEN_TIMEOUT * 1000)
        try:
            yield context
        finally:
            context.close()


def _no_nbgrader_on_screen(page, lab) -> None:
    """The student's first screen: no nbgrader plugin loaded, no Validate button, no nbgrader warning."""
    plugins = page.evaluate("() => window.jupyterapp.listPlugins ? window.jupyterapp.listPlugins() : []")
    assert plugins, "JupyterLab lists no plugins"
    assert not [p for p in plugins if "nbgrader" in p.lower()], plugins
    assert page.get_by_role("button", name="Validate").count() == 0
    assert "nbgrader" not in " ".join(page.locator(".lm-MenuBar").all_inner_texts()).lower()
    assert "nbgrader_config.py" not in lab.log_tail(400)


@pytest.mark.parametrize("notebook", CASES)
def test_notebook_in_browser(lab, browser, notebook, tmp_path):
    if notebook is None and not (lab.root / FIRST).is_file():
        if not any(NOTEBOOKS.glob("*.ipynb")):
            pytest.skip("notebooks/ has no notebooks yet")
        pytest.fail(f"make lab opens {DEFAULT_URL}, but {FIRST} does not exist")
    page = browser.new_page()
    messages = []
    page.on("console", lambda m: messages.append(f"{m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: messages.append(f"page error: {e}"))
    name = Path(notebook or FIRST).stem
    start = time.monotonic()

    def stage(what: str) -> None:  # shown with -s or on failure: where the minutes go
        print(f"{name}: {what} at {time.monotonic() - start:.1f} s", flush=True)

    try:
        bh.open_notebook(page, lab, notebook, timeout=OPEN_TIMEOUT)
        state = bh.wait_kernel_connected(page, lab, timeout=OPEN_TIMEOUT)
        stage(f"kernel connected ({state['path']})")
        if notebook is None:  # the browser started at the server's root URL must land on the Makefile's notebook
            assert state["path"] == FIRST, f"make lab lands on {state['path']!r}, not {FIRST!r}"
            assert page.url.split("?")[0].endswith(DEFAULT_URL), page.url
            page.wait_for_timeout(1500)  # let the committed outputs render
            _no_nbgrader_on_screen(page, lab)
            page.screenshot(path=str(tmp_path / f"{name}-opened.png"))
            if os.environ.get("POSEGRAPH_LESSON_SCREENSHOT"):
                bh.save_palette_screenshot(page, Path(os.environ["POSEGRAPH_LESSON_SCREENSHOT"]))

        how = bh.run_all_cells(page)
        cells = bh.wait_all_executed(page, timeout=RUN_TIMEOUT)
        stage(f"{len(cells)} code cells run (via {how})")
        problems = bh.page_errors(page)
        assert not problems, f"{name} (run via {how}):\n" + "\n".join(problems)
        assert all(c["count"] is not None for c in cells if c["nonempty"]), f"{name}: cells left unexecuted"

        areas = bh.slider_areas(page)
        if notebook is not None and notebook != FIRST:  # the widget notebooks must show working sliders
            assert areas, f"{name}: has widget code but no slider rendered"
        for index in areas:
            before, after = bh.move_slider(page, index, timeout=SLIDER_TIMEOUT)
            assert before != after
            problems = bh.page_errors(page)
            assert not problems, f"{name}, after moving slider {index}:\n" + "\n".join(problems)
            stage(f"slider {index} moved, its output changed")
        page.screenshot(path=str(tmp_path / f"{name}.png"))
    except Exception:
        page.screenshot(path=str(tmp_path / f"{name}-failure.png"))
        print("browser console errors:\n" + "\n".join(messages[-30:]))
        print("server log tail:\n" + lab.log_tail())
        raise
    finally:
        lab.close_sessions()  # shut this notebook's kernel down: the next notebook gets the cores
        page.close()
