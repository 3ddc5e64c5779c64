"""The course as a static book (``make book``, ``book/build.py``): built, checked, and read in Chromium.

The book is built once per module into a temporary folder. Without a browser: the table of contents
follows the folders (every notebook and exercise has a page, in reading order, titled by its first
heading), no page comes from ``solutions/``, every notebook page has its Binder launch link and its
download link (the committed notebook), and the site check of ``book/build.py`` finds nothing, while it
does find each kind of fault in a small broken site. In headless Chromium (Debian's, driven by
playwright as in ``tests/test_browser.py``), served from 127.0.0.1: the index and four pages typeset
their math, load every image, log no console error, and request nothing from another host.
"""

from __future__ import annotations

import html as html_module
import importlib.util
import json
import re
import sys
from pathlib import Path
from urllib.parse import urlsplit

import browser_helpers as bh
import pytest

ROOT = Path(__file__).resolve().parents[1]

_spec = importlib.util.spec_from_file_location("book_build", ROOT / "book" / "build.py")
if "book_build" not in sys.modules:  # the name book/conf.py loads it under, too
    sys.modules["book_build"] = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(sys.modules["book_build"])
book = sys.modules["book_build"]
_spec = importlib.util.spec_from_file_location("book_pdf", ROOT / "book" / "pdf.py")
if "book_pdf" not in sys.modules:
    sys.modules["book_pdf"] = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(sys.modules["book_pdf"])
book_pdf = sys.modules["book_pdf"]

try:
    from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover - depends on the machine
    sync_playwright = None

pytestmark = pytest.mark.skipif(importlib.util.find_spec("myst_nb") is None,
                                reason="the book tools are not installed (pip install -e '.[book]')")


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The built book's folder (``index.html`` at its top)."""
    return book.build(tmp_path_factory.mktemp("book"))


def course_pages() -> list[str]:
    """The repository paths of the notebooks and exercises the book must show, without suffix."""
    return [f"notebooks/{p.stem}" for p in sorted((ROOT / "notebooks").glob("*.ipynb"))] + \
           [f"exercises/{p.stem}" for p in sorted((ROOT / "exercises").glob("*.ipynb"))]


def first_heading(path: Path) -> str:
    """The text of the first Markdown heading of the notebook at ``path``."""
    for cell in json.loads(path.read_text())["cells"]:
        if cell["cell_type"] == "markdown":
            for line in "".join(cell["source"]).splitlines():
                if line.startswith("#"):
                    return line.lstrip("#").strip()
    raise AssertionError(f"{path}: no heading")


def as_text(markup: str) -> str:
    """HTML as the text a reader sees: tags dropped, entities decoded, Sphinx's smart quotes typed again,
    runs of white space one space (MathJax's ``\\(...\\)`` delimiters kept)."""
    text = html_module.unescape(re.sub(r"<[^>]+>", "", markup))
    text = text.translate(str.maketrans({"\u2019": "'", "\u2018": "'", "\u201c": '"', "\u201d": '"'}))
    return re.sub(r"\s+", " ", text).strip()


def page_title(html: Path) -> str:
    """The article's ``<h1>`` of a built page as text."""
    article = html.read_text().split('<article class="bd-article"', 1)[1]
    return as_text(re.search(r"<h1[^>]*>(.*?)</h1>", article, re.S)[1]).replace("#", "").strip()


# ------------------------------------------------------------------------------------------------- static
def test_every_notebook_and_exercise_is_a_page_titled_by_its_heading(site):
    assert course_pages(), "no notebooks found"
    for doc in course_pages():
        page = site / f"{doc}.html"
        assert page.is_file(), f"{doc}.ipynb has no page in the book"
        # Math in a heading is written $...$ in the notebook and \(...\) on the page.
        heading = re.sub(r"\$(.+?)\$", r"\\(\1\\)", first_heading(ROOT / f"{doc}.ipynb"))
        assert page_title(page) == heading.replace("`", ""), doc


def test_table_of_contents_follows_the_folders(site):
    nav = re.search(r'<nav class="[^"]*bd-docs-nav.*?</nav>', (site / "index.html").read_text(), re.S)[0]
    captions = re.findall(r'<p aria-level="2" class="caption" role="heading"><span class="caption-text">(.*?)</span>',
                          nav)
    linked = re.findall(r'href="((?:notebooks|exercises)/[^"#]+)\.html"', nav)
    assert sorted(linked) == sorted(course_pages())
    assert [d for d in linked if d.startswith("exercises/")] == sorted(d for d in linked if d.startswith("exercises/"))
    assert [d for d in linked if d.startswith("notebooks/")] == sorted(d for d in linked if d.startswith("notebooks/"))
    order = [book.notebook_part(f"{d.split('/')[1]}.ipynb") if d.startswith("notebooks/") else "exercises"
             for d in linked]
    ranks = {"lesson": 0, "beyond": 1, "exercises": 2, "appendix": 3}
    assert [ranks[o] for o in order] == sorted(ranks[o] for o in order), order
    assert captions[0] == "Start here" and "The lesson" in captions and "Exercises" in captions, captions
    for guide in ("students", "instructors"):
        assert f'href="{guide}.html"' in nav, guide


def test_no_page_comes_from_the_solutions(site):
    for page in site.rglob("*.html"):
        assert "BEGIN SOLUTION" not in page.read_text(errors="replace"), page
    assert not (site / "solutions").exists()
    exercise = (site / "exercises").glob("*.html")
    assert any("YOUR CODE HERE" in p.read_text() for p in exercise), "the exercise pages show no tasks"


def test_notebook_pages_have_launch_and_download_links(site):
    for doc in course_pages():
        html = (site / f"{doc}.html").read_text()
        launch = re.findall(r'href="(https://mybinder\.org/v2/[^"]+)"', html)
        assert launch, f"{doc}: no Binder launch link"
        assert all(url.endswith(f"/{book.REPOSITORY_BRANCH}?urlpath=lab/tree/{doc}.ipynb") for url in launch), launch
        repo = urlsplit(book.REPOSITORY_URL)
        if repo.netloc == "github.com":
            assert launch[0].startswith(f"https://mybinder.org/v2/gh{repo.path}/"), launch
        download = f"_sources/{doc}.ipynb"
        assert f'href="../{download}"' in html, f"{doc}: no download link"
        assert (site / download).read_bytes() == (ROOT / f"{doc}.ipynb").read_bytes(), doc


def test_the_guides_are_the_readme_sections(site):
    readme = (ROOT / "README.md").read_text()
    for name, (_, keywords) in book.GUIDES.items():
        text = as_text((site / f"{name}.html").read_text()).lower()
        for _level, heading, _body in book.readme_sections(readme)[1:]:
            if any(k in heading.lower() for k in keywords):
                assert heading.replace("`", "").lower() in text, f"{name}: README section {heading!r} missing"


def test_the_built_site_is_sound(site):
    assert book.check_site(site) == []
    assert (site / "_static" / "mathjax" / "tex-chtml.js").is_file(), "MathJax is not bundled"


def test_publish_workflow_builds_and_uploads_the_book():
    workflow = (ROOT / ".github" / "workflows" / "book.yml").read_text()
    assert re.search(r"^\s+run: make book\b", workflow, re.M), "the workflow does not run make book"
    assert re.search(r"^\s+path: _build/book/html\s*$", workflow, re.M), "the workflow uploads another folder"
    assert "BOOK_REPOSITORY_URL: ${{ github.server_url }}/${{ github.repository }}" in workflow
    assert "actions/deploy-pages@" in workflow
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^book:.*\n\t.*book/build\.py --out _build/book$", makefile, re.M)


# ------------------------------------------------------------------------------------ the checks themselves
def _notebook(*cells: tuple[str, str], outputs: list | None = None) -> str:
    """A notebook's JSON: ``(kind, source)`` cells; ``outputs`` go to the first code cell."""
    made = []
    for number, (kind, source) in enumerate(cells):
        cell = {"cell_type": kind, "id": f"cell-{number}", "metadata": {}, "source": source}
        if kind == "code":
            cell |= {"execution_count": 1, "outputs": outputs or []}
            outputs = None
        made.append(cell)
    return json.dumps({"cells": made, "metadata": {"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                                   "language": "python"}},
                       "nbformat": 4, "nbformat_minor": 5})


def test_a_made_up_course_builds_from_its_folders(tmp_path):
    from PIL import Image

    repo = tmp_path / "repo"
    for folder in ("notebooks", "exercises", "docs", "benchmarks"):
        (repo / folder).mkdir(parents=True)
    Image.new("RGB", (8, 6), "red").save(repo / "docs" / "fig.png")
    (repo / "benchmarks" / "NOTES.md").write_text("notes\n")
    (repo / "README.md").write_text("# made-up\n\nA made-up course.\n\nMore.\n\n## Opening the course\n\nopen\n\n"
                                    "## Exercises\n\n### For students\n\ndo\n\n### For instructors\n\ngrade\n")
    widget = {"output_type": "display_data", "metadata": {},
              "data": {"text/plain": "interactive(...)", book.WIDGET_VIEW: {"model_id": "1", "version_major": 2}}}
    (repo / "notebooks" / "00_intro.ipynb").write_text(_notebook(
        ("markdown", "# 00 · Intro with $x$\n\n$$\\mathbf H \\delta x = -g$$\n\n"
                     "In a paragraph:\n$$a = b$$\nas JupyterLab shows it.\n\n![a figure](../docs/fig.png)\n\n"
                     "[the notes](../benchmarks/NOTES.md), [the exercise](../exercises/ex01_a.ipynb)"),
        ("code", "interactive()"), outputs=[widget]))
    (repo / "notebooks" / "09_more.ipynb").write_text(_notebook(("markdown", "# 09 · More")))
    (repo / "notebooks" / "95_appendix.ipynb").write_text(_notebook(("markdown", "# 95 · Appendix")))
    (repo / "exercises" / "ex01_a.ipynb").write_text(_notebook(("markdown", "# Exercise 1"),
                                                               ("code", "# YOUR CODE HERE")))
    site = book.build(tmp_path / "out", root=repo)
    nav = re.search(r'<nav class="[^"]*bd-docs-nav.*?</nav>', (site / "index.html").read_text(), re.S)[0]
    assert re.findall(r'<span class="caption-text">(.*?)</span>', nav) == \
        ["Start here", "The lesson", "Beyond the lesson", "Exercises", "For instructors"]
    assert re.findall(r'href="([^"#]+)\.html"', nav) == \
        ["students", "notebooks/00_intro", "notebooks/09_more", "exercises/ex01_a", "instructors",
         "notebooks/95_appendix"]
    intro = (site / "notebooks" / "00_intro.html").read_text()
    assert book.WIDGET_NOTE.split("`")[0].strip("*") in intro and "interactive(...)" not in intro
    assert f"{book.REPOSITORY_URL}/blob/{book.REPOSITORY_BRANCH}/benchmarks/NOTES.md" in intro
    assert 'href="../exercises/ex01_a.html"' in intro
    assert list((site / "_images").glob("fig*.png")), "the notebook's image is not in the site"
    assert "grade" in (site / "instructors.html").read_text() and "open" in (site / "students.html").read_text()
    assert book.check_site(site) == []

    # A link to a file that does not exist fails the build, naming the notebook.
    (repo / "notebooks" / "09_more.ipynb").write_text(_notebook(("markdown", "# 09 · More\n\n[gone](gone.md)")))
    with pytest.raises(RuntimeError, match="09_more.ipynb.*gone.md"):
        book.build(tmp_path / "out", root=repo)


def test_notebook_parts_by_number():
    assert [book.notebook_part(n) for n in ("00_a.ipynb", "08_b.ipynb", "09_c.ipynb", "89_d.ipynb", "90_e.ipynb")] \
        == ["lesson", "lesson", "beyond", "beyond", "appendix"]
    with pytest.raises(ValueError, match="notebooks/intro.ipynb"):
        book.notebook_part("intro.ipynb")


def test_table_of_contents_refuses_what_it_would_miss(tmp_path):
    (tmp_path / "notebooks" / "appendix").mkdir(parents=True)
    (tmp_path / "exercises").mkdir()
    (tmp_path / "notebooks" / "appendix" / "90_x.ipynb").write_text("{}")
    with pytest.raises(ValueError, match="notebooks/appendix/90_x.ipynb"):
        book.table_of_contents(tmp_path)
    (tmp_path / "notebooks" / "appendix" / "90_x.ipynb").unlink()
    (tmp_path / "exercises" / "extra.ipynb").write_text("{}")
    with pytest.raises(ValueError, match="exercises/extra.ipynb"):
        book.table_of_contents(tmp_path)


def test_guide_page_takes_matching_sections_with_their_subsections():
    readme = "# T\n\nintro\n\n## Students\n\ns\n\n```\n# not a heading\n```\n\n### Sub\n\nsub\n\n## Other\n\nx\n" \
             "### For instructors\n\ni\n"
    page = book.guide_page(readme, "Student guide", ("student",))
    assert page.startswith("# Student guide\n") and "## Students\n\ns\n" in page and "### Sub\n\nsub" in page
    assert "# not a heading" in page and "Other" not in page and "instructors" not in page
    assert "## Other: for instructors\n\ni" in book.guide_page(readme, "Teach", ("instructor",))
    with pytest.raises(ValueError, match="README.md"):
        book.guide_page(readme, "None", ("nowhere",))


def test_repository_links_point_outside_files_to_the_repository(tmp_path, monkeypatch):
    pages = {"notebooks/04_x.ipynb", "exercises/ex01_a.ipynb"}
    text = "[a](04_x.ipynb) [b](../exercises/ex01_a.ipynb) [c](../benchmarks/RESULTS.md#top) ![p](../docs/x.png) " \
           "[d](https://example.org) [e](#here)"
    out = book.repository_links(text, "notebooks", pages)
    repo = f"{book.REPOSITORY_URL}/blob/{book.REPOSITORY_BRANCH}"
    assert out == text.replace("../benchmarks/RESULTS.md#top", f"{repo}/benchmarks/RESULTS.md#top")
    pending = "notebooks/98_still_being_written.ipynb"
    monkeypatch.setattr(book, "PENDING_NOTEBOOKS", {pending})
    assert book.repository_links(f"see [the next one](../{pending})", "notebooks", pages, tmp_path) == \
        "see the next one"
    assert book.repository_links("[typo](../notebooks/99_nowhere.ipynb)", "notebooks", pages, tmp_path) == \
        "[typo](../notebooks/99_nowhere.ipynb)"


def test_static_notebook_replaces_widget_outputs(tmp_path):
    nb = {"cells": [{"cell_type": "code", "source": "w", "metadata": {}, "outputs": [
        {"output_type": "display_data", "metadata": {},
         "data": {"text/plain": "interactive(...)", book.WIDGET_VIEW: {"model_id": "1"}}}]}],
          "metadata": {"widgets": {}}, "nbformat": 4, "nbformat_minor": 5}
    path = tmp_path / "n.ipynb"
    path.write_text(json.dumps(nb))
    out = json.loads(book.static_notebook(path, "notebooks", set()))
    assert out["cells"][0]["outputs"][0]["data"] == {"text/markdown": book.WIDGET_NOTE, "text/plain": book.WIDGET_NOTE}
    assert "widgets" not in out["metadata"]


def test_check_site_finds_each_kind_of_fault(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "p.html").write_text(
        '<html><head><script src="https://cdn.example.org/x.js"></script>'
        '<link rel="stylesheet" href="../s.css"><link rel="canonical" href="https://example.org/p"></head>'
        '<body id="top"><a href="../missing.html">m</a><a href="p.html#nowhere">n</a><a href="#top">ok</a>'
        '<a href="https://mybinder.org/v2">ok</a><img src="../i.png"><img src="../gone.png">'
        '<p>shown: $$x^2$$ <span class="math">\\(x\\)</span> <code>$$ in code</code><br>'
        '<span class="math notranslate"><span>\\begin{a}</span></span></p></body></html>')
    (tmp_path / "s.css").write_text('@import "https://fonts.example.org/f.css"; a { background: url(font.woff2) }')
    (tmp_path / "i.png").write_bytes(b"png")
    problems = "\n".join(book.check_site(tmp_path))
    for fault in ("loads https://cdn.example.org/x.js", "../missing.html points to a missing file",
                  "no element with id 'nowhere'", "../gone.png points to a missing file",
                  "s.css: loads https://fonts.example.org/f.css", "s.css: font.woff2 is missing",
                  "shown: $$x^2$$ [math] [math]"):
        assert fault in problems, fault
    assert len(problems.splitlines()) == 7, problems


def test_plain_title_drops_tex():
    assert book.plain_title(r'why <span class="math">\(\mathbf H\)</span> is') == "why H is"
    assert book.plain_title(r"$\boldsymbol\xi$ and $\mathbf{H}^{-1}$") == "xi and H^-1"


# ------------------------------------------------------------------------------------------------ browser
#: JavaScript: once MathJax has typeset the page, how many math elements it has, which are left raw, which
#: MathJax could not typeset (its error messages), and how many TeX delimiters are left in the text.
_MATH_STATE = """async () => {
  if (window.MathJax && MathJax.startup && MathJax.startup.promise) { await MathJax.startup.promise; }
  const math = Array.from(document.querySelectorAll('.math'));
  const raw = math.filter(n => !n.querySelector('mjx-container')).map(n => n.textContent.slice(0, 80));
  const main = document.querySelector('main') || document.body;
  const clone = main.cloneNode(true);
  clone.querySelectorAll('pre, code, mjx-container, script, .highlight').forEach(n => n.remove());
  const dollars = (clone.textContent.match(/\\$\\$|\\\\\\(|\\\\\\[/g) || []).length;
  const failed = Array.from(document.querySelectorAll('mjx-merror')).map(n => n.getAttribute('data-mjx-error'));
  return {math: math.length, typeset: document.querySelectorAll('mjx-container').length, raw: raw, failed: failed,
          dollars: dollars, mathjax: !!(window.MathJax && MathJax.version)};
}"""

#: JavaScript: scroll every image into view (lazy loading), wait for it, report the ones that did not load.
_IMAGES = """async () => {
  const images = Array.from(document.images);
  for (const img of images) { img.loading = 'eager'; img.scrollIntoView(); }
  await Promise.all(images.map(img => img.complete ? null : new Promise(r => { img.onload = img.onerror = r; })));
  return {count: images.length, broken: images.filter(i => !(i.naturalWidth > 0)).map(i => i.src)};
}"""


def pages_to_open(site: Path) -> list[str]:
    """The index, the lesson's page with the most math, the chapter beyond with the most images, an exercise,
    and the student guide (a page without math of its own: the sidebar's titles still need MathJax)."""
    def score(doc: str, what: str) -> int:
        return (site / f"{doc}.html").read_text().count(what)

    docs = course_pages()
    lesson = [d for d in docs if d.startswith("notebooks/") and book.notebook_part(d[10:] + ".ipynb") == "lesson"]
    beyond = [d for d in docs if d.startswith("notebooks/") and book.notebook_part(d[10:] + ".ipynb") != "lesson"]
    exercises = [d for d in docs if d.startswith("exercises/")]
    chosen = ["index"]
    chosen += [max(lesson, key=lambda d: score(d, 'class="math'))] if lesson else []
    chosen += [max(beyond, key=lambda d: score(d, "<img"))] if beyond else []
    chosen += exercises[:1]
    return chosen + ["students"]


@pytest.fixture(scope="module")
def served(site):
    """The site served on 127.0.0.1 (a thread; stopped at the end): its base URL."""
    with book_pdf.served(site) as base:
        yield base


@pytest.mark.browser
@pytest.mark.skipif(not bh.CHROMIUM.is_file(), reason=f"no Chromium at {bh.CHROMIUM} (apt-get install chromium)")
@pytest.mark.skipif(sync_playwright is None, reason="playwright-python is not installed")
def test_pages_in_chromium(site, served, tmp_path_factory):
    chosen = pages_to_open(site)
    assert len(chosen) == 5, chosen
    profile = tmp_path_factory.mktemp("book-chromium")
    outside: list[str] = []
    report: dict[str, dict] = {}
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(profile), executable_path=str(bh.CHROMIUM), headless=True, args=bh.CHROMIUM_ARGS,
            viewport={"width": 1200, "height": 800})
        context.set_default_timeout(60_000)
        # Nothing may leave the machine: a request to another host is recorded and refused.
        context.route("**/*", lambda route: route.continue_() if urlsplit(route.request.url).hostname == "127.0.0.1"
                      else (outside.append(route.request.url), route.abort()))
        try:
            for doc in chosen:
                report[doc] = _open_and_inspect(context, f"{served}/{doc}.html")
        finally:
            context.close()
    assert outside == [], f"requests to other hosts: {outside}"
    for doc, seen in report.items():
        assert seen["errors"] == [], f"{doc}: console errors {seen['errors']}"
        assert seen["failed"] == [], f"{doc}: failed requests {seen['failed']}"
        assert seen["math"]["mathjax"], f"{doc}: MathJax did not load"
        assert seen["math"]["raw"] == [] and seen["math"]["dollars"] == 0, f"{doc}: raw math {seen['math']}"
        assert seen["math"]["failed"] == [], f"{doc}: TeX that MathJax cannot typeset: {seen['math']['failed']}"
        assert seen["images"]["broken"] == [], f"{doc}: images that do not load {seen['images']['broken']}"
    assert sum(s["math"]["typeset"] for s in report.values()) > 0, "no typeset math on the pages opened"
    assert sum(s["images"]["count"] for s in report.values()) > 0, "no images on the pages opened"


def _open_and_inspect(context, url: str) -> dict:
    """Open ``url``; its console errors, failed requests, math state and images (see the scripts above)."""
    page = context.new_page()
    errors: list[str] = []
    failed: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
    local = "http://127.0.0.1:"  # requests elsewhere are refused and reported by the route
    page.on("requestfailed", lambda r: failed.append(f"{r.url}: {r.failure}") if r.url.startswith(local) else None)
    page.on("response", lambda r: failed.append(f"{r.url}: HTTP {r.status}") if r.status >= 400 else None)
    page.goto(url, wait_until="load")
    math = page.evaluate(_MATH_STATE)
    images = page.evaluate(_IMAGES)
    page.wait_for_load_state("networkidle")
    page.close()
    return {"errors": errors, "failed": failed, "math": math, "images": images}
