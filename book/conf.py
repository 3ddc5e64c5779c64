"""Sphinx configuration of the course book (``make book``; ``book/build.py`` prepares the sources).

The sources are a staged copy of the repository's ``notebooks/`` and ``exercises/`` plus generated pages
(the index with its table of contents, the README's student and instructor sections): see ``book/build.py``.
The notebooks are rendered as committed (executed, checked by nbval); nothing is executed here.

One setting: ``BOOK_REPOSITORY_URL`` (defined in ``book/build.py``), the public repository the launch (Binder)
and repository buttons point to. Its default is a placeholder; the publish workflow sets it.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

from docutils import nodes


def _book_module(name: str):
    """book/<name>.py as the module ``book_<name>`` (by path: a top-level name ``build`` may be another package)."""
    if f"book_{name}" not in sys.modules:
        spec = importlib.util.spec_from_file_location(f"book_{name}", Path(__file__).resolve().parent / f"{name}.py")
        module = sys.modules[f"book_{name}"] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return sys.modules[f"book_{name}"]


# The settings live in book/build.py, in one place.
REPOSITORY_URL = _book_module("build").REPOSITORY_URL
REPOSITORY_BRANCH = _book_module("build").REPOSITORY_BRANCH
plain_title = _book_module("build").plain_title
figure_alternatives = _book_module("figures").figure_alternatives

project = "Pose Graph Optimization"
author = "posegraph-lesson"
copyright = "posegraph-lesson authors, MIT licence"

extensions = [
    "myst_nb",
    # MathJax 3 shipped inside the package and copied into _static/mathjax: the book needs no CDN.
    "sphinx-mathjax-offline",
    # .nojekyll in the site, so GitHub Pages serves the _static folder as it is.
    "sphinx.ext.githubpages",
]

# The notebooks are committed executed and checked by nbval: render their stored outputs as they are.
nb_execution_mode = "off"
# myst-nb would load require.js and the widget manager from a CDN; the static pages show a note instead
# (book/build.py), and the live widgets run after the launch button opens the notebook.
nb_ipywidgets_js: dict = {}
# An unknown TeX macro is an error box (MathJax's noundefined package would print it in red as text), which
# tests/test_book.py sees.
mathjax3_config = {"tex": {"packages": {"[-]": ["noundefined"]}}}
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence"]
# $$...$$ inside a paragraph is display math, as JupyterLab shows it (MyST would otherwise read $ $...$ $).
myst_dmath_double_inline = True
# README sections link to their own headings (#exercises): give headings anchors, as GitHub does.
myst_heading_anchors = 3

# The download button serves _sources/<page>.ipynb: keep the notebook's own name (no '.txt').
html_sourcelink_suffix = ""

html_theme = "sphinx_book_theme"
html_title = "Pose Graph Optimization: the course"
html_static_path = ["_static"]
# Code wraps in the column, figures sit on a light panel in dark mode, pages print without cut code or figures.
html_css_files = ["book.css"]
# A page's icon (without one the browser asks the server for /favicon.ico).
html_favicon = "_static/favicon.svg"
html_last_updated_fmt = None
html_theme_options = {
    "repository_url": REPOSITORY_URL,
    "repository_branch": REPOSITORY_BRANCH,
    # The staged sources mirror the repository's layout: notebooks/NN_x.ipynb is notebooks/NN_x.ipynb there.
    "path_to_docs": "",
    "use_repository_button": True,
    "use_download_button": True,
    "launch_buttons": {"binderhub_url": "https://mybinder.org", "notebook_interface": "jupyterlab"},
    "home_page_in_toc": True,
    "show_toc_level": 2,
}

# Light or dark as the reader's system prefers (without it the theme logs a console error on a first visit).
html_context = {"default_mode": "auto"}

exclude_patterns = ["**.ipynb_checkpoints"]

# Warnings fail the build (book/build.py runs sphinx-build -W). The allow-list, each with its reason:
suppress_warnings = [
    # The generated exercises put their task headings (###) right under the title (#): a style choice of the
    # exercise generator, harmless on the page (the headings render at their written size).
    "myst.header",
]


def _plain_page_title(app, pagename, templatename, context, doctree):
    # The <title> (title) and the print header (pagetitle) show the title as text: no raw TeX there.
    for key in ("title", "pagetitle"):
        if context.get(key):
            context[key] = plain_title(context[key])


def _figure_text(app, doctree):
    # A notebook figure's <img alt>: its caption or its recorded titles and labels (book/figures.py), found by
    # the image's file name, which MyST-NB makes from the hash of its bytes. An alt the cell sets stays.
    source = Path(app.env.doc2path(app.env.docname))
    if source.suffix != ".ipynb":
        return
    texts = figure_alternatives(json.loads(source.read_text(encoding="utf-8")), plain_title)
    for image in doctree.findall(nodes.image):
        name = Path(image["uri"]).stem
        if "alt" not in image and name in texts:
            image["alt"] = texts[name]


def setup(app):
    # MathJax on every page, not only on pages with math: the sidebar's titles have math ($\mathbf H$) too.
    app.set_html_assets_policy("always")
    # After the book theme's handler, which sets pagetitle.
    app.connect("html-page-context", _plain_page_title, priority=900)
    app.connect("doctree-read", _figure_text)
