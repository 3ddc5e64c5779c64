"""The book as its readers meet it: accessible, code that fits the column, dark mode, paper.

The book is built into a temporary folder and served from 127.0.0.1. Without a browser: every ``<img>`` of
every page has a text alternative that says what it shows (not its file name), and the figure-text rules of
``book/figures.py`` hold on made-up notebooks. In headless Chromium (Debian's, driven by playwright), each
page of the book is opened once at a 1400-pixel window and

- audited with axe-core (the engine of the browsers' own accessibility audits, shipped in the
  ``axe-playwright-python`` package): no violation of impact "serious" or "critical" on any page;
- measured: no code block (code cells and printed outputs) is wider than its column, on screen and in print
  (the browser's print style at A4 width: no figure wider or taller than the paper, no code cut);

two pages are opened in the theme's dark mode (its toggle): their figures sit on a light panel and their
math is light on the dark page, read from screenshots; and one chapter is printed to PDF by Chromium and
rendered by ``pdftoppm`` (when installed): nothing reaches the paper's right edge.

``POSEGRAPH_LESSON_BOOK_SCREENSHOTS=docs`` also writes the README's pictures there: ``book_page.png`` and
the two pages in light and dark mode (``book_<page>_light.png``, ``book_<page>_dark.png``).
"""

from __future__ import annotations

import hashlib
import html as html_module
import importlib.util
import io
import json
import os
import re
import shutil
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

import browser_helpers as bh
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _book_module(name: str):
    """book/<name>.py as ``book_<name>``, the name book/conf.py loads it under."""
    if f"book_{name}" not in sys.modules:
        spec = importlib.util.spec_from_file_location(f"book_{name}", ROOT / "book" / f"{name}.py")
        sys.modules[f"book_{name}"] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[f"book_{name}"])
    return sys.modules[f"book_{name}"]


book, figures, pdf = _book_module("build"), _book_module("figures"), _book_module("pdf")

try:
    from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover - depends on the machine
    sync_playwright = None
try:
    from axe_playwright_python.base import AXE_SCRIPT
except ImportError:  # pragma: no cover - depends on the machine
    AXE_SCRIPT = None

pytestmark = pytest.mark.skipif(importlib.util.find_spec("myst_nb") is None,
                                reason="the book tools are not installed (pip install -e '.[book]')")

#: The window the pages are read in: the theme's full layout (both sidebars), as on a laptop.
WINDOW = {"width": 1400, "height": 900}
#: axe-core impacts that fail the audit.
FAILING_IMPACTS = ("serious", "critical")
#: A code block may be this many pixels wider than its box (sub-pixel rounding).
SLACK = 1


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The built book's folder (``index.html`` at its top)."""
    return book.build(tmp_path_factory.mktemp("book"))


def site_pages(site: Path) -> list[str]:
    """Every HTML page of the site (not the theme's template fragments), relative to it."""
    return sorted(p.relative_to(site).as_posix() for p in site.rglob("*.html")
                  if not {"_static", "_sources"} & set(p.relative_to(site).parts))


# ------------------------------------------------------------------------------------- text alternatives
class _Images(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.images: list[dict[str, str]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "img":
            self.images.append({k: v or "" for k, v in attrs})


def alternative_problem(image: dict[str, str]) -> str | None:
    """Why an ``<img>``'s ``alt`` does not say what it shows (None when it does): missing, empty, the file's
    name or path, or a notebook figure (``_images/``) described in fewer than four words."""
    alt, src = image.get("alt"), image.get("src", "")
    if alt is None or not alt.strip():
        return "no text alternative"
    name = Path(src).name
    if name and name in alt or re.search(r"\.(png|jpe?g|gif|svg)\b|_images/", alt, re.I):
        return "its text alternative is a file name"
    if "_images/" in src and len(alt.split()) < 4:
        return "its text alternative does not describe the figure"
    return None


def test_every_image_of_the_book_says_what_it_shows(site):
    problems, figures_seen = [], 0
    for rel in site_pages(site):
        parser = _Images()
        parser.feed((site / rel).read_text(encoding="utf-8"))
        for image in parser.images:
            figures_seen += "_images/" in image.get("src", "")
            problem = alternative_problem(image)
            if problem:
                problems.append(f"{rel}: <img src={image.get('src')!r} alt={image.get('alt')!r}>: {problem}")
    assert figures_seen > 0, "the book shows no notebook figures"
    assert not problems, f"{len(problems)} images without a text alternative:\n" + "\n".join(problems)


def test_alternative_problem_tells_a_description_from_a_path():
    assert alternative_problem({"src": "../_images/ab12.png", "alt": "../_images/ab12.png"})
    assert alternative_problem({"src": "../_images/ab12.png"})
    assert alternative_problem({"src": "../_images/ab12.png", "alt": "figure.png"})
    assert alternative_problem({"src": "../_images/ab12.png", "alt": "plot"})
    assert alternative_problem({"src": "../_images/ab12.png", "alt": "F per iteration on a log scale"}) is None
    assert alternative_problem({"src": "_static/x.svg", "alt": "Binder logo"}) is None


def _png(colour: str) -> str:
    import base64

    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (4, 3), colour).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


def test_figure_text_comes_from_the_caption_or_the_recorded_labels():
    red, blue, green, grey = (_png(c) for c in ("red", "blue", "green", "grey"))

    def image(data, alt=None):
        return {"output_type": "display_data", "data": {"image/png": data, "text/plain": "<Figure>"},
                "metadata": {"image/png": {"alt": alt}} if alt else {}}

    notebook = {"cells": [
        {"cell_type": "code", "metadata": {}, "outputs": [image(red, "x: t; y: F.")]},
        {"cell_type": "markdown", "source": ["*The cost $F$ falls like $\\lambda$ (`solve`) [here](a.md).* More."]},
        {"cell_type": "code", "metadata": {}, "outputs": [image(blue, "Panel 1: a."), image(green)]},
        {"cell_type": "markdown", "source": "*Two maps.*\n\nText."},
        {"cell_type": "code", "metadata": {}, "outputs": [image(grey, "the recorded labels")]},
        {"cell_type": "markdown", "source": "## A heading, not a caption\n\n*emphasis*"},
        {"cell_type": "code", "metadata": {"mystnb": {"image": {"alt": "by hand"}}}, "outputs": [image(red)]},
    ]}
    texts = figures.figure_alternatives(notebook, book.plain_title)
    name = figures.image_name
    assert texts == {
        name(red): "The cost F falls like λ (solve) here.",  # the caption, as plain text
        name(blue): "Panel 1: a.",  # several figures: each one's own words...
        name(green): "Figure 2 of 2: Two maps.",  # ... else the caption, numbered
        name(grey): "the recorded labels",  # no caption: what the figure says
    }
    assert figures.caption_after([{"cell_type": "code"}], 0) is None
    assert figures.caption_after([{}, {"cell_type": "markdown", "source": "*not closed"}], 0) is None


def test_a_built_page_gives_each_figure_its_text(tmp_path):
    repo = tmp_path / "repo"
    for folder in ("notebooks", "exercises"):
        (repo / folder).mkdir(parents=True)
    (repo / "README.md").write_text("# made-up\n\nA course.\n\n## Opening the course\n\nopen\n\n## Instructors\n\ni\n")
    red, blue, green = (_png(c) for c in ("red", "blue", "green"))

    def figure(data, alt=None, metadata=None):
        return {"cell_type": "code", "execution_count": 1, "metadata": metadata or {}, "source": "plot()",
                "outputs": [{"output_type": "display_data", "data": {"image/png": data, "text/plain": "<Figure>"},
                             "metadata": {"image/png": {"alt": alt}} if alt else {}}]}

    cells = [{"cell_type": "markdown", "metadata": {}, "source": "# 00 · Figures"},
             figure(red), {"cell_type": "markdown", "metadata": {}, "source": "*A red square, the caption.*"},
             figure(blue, alt="Cost per iteration; x: iteration; y: F."),
             figure(green, metadata={"mystnb": {"image": {"alt": "A green square, set by hand"}}})]
    for number, cell in enumerate(cells):
        cell["id"] = f"c{number}"
    (repo / "notebooks" / "00_figures.ipynb").write_text(json.dumps(
        {"cells": cells, "metadata": {"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                     "language": "python"}}, "nbformat": 4, "nbformat_minor": 5}))
    site = book.build(tmp_path / "out", root=repo)
    parser = _Images()
    parser.feed((site / "notebooks" / "00_figures.html").read_text())
    alts = [image["alt"] for image in parser.images if "_images/" in image["src"]]
    assert alts == ["A red square, the caption.", "Cost per iteration; x: iteration; y: F.",
                    "A green square, set by hand"]


def test_the_plotting_style_describes_a_figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from posegraph_lesson import plotting

    fig, (left, right) = plt.subplots(1, 2)
    left.plot([0, 1], label="GN")
    left.plot([1, 0], label="LM")
    left.legend()
    left.set(title="F per iteration", xlabel="iteration", ylabel="F")
    right.set_xlabel("x [m]")
    fig.suptitle("Convergence")
    try:
        assert plotting.describe_figure(fig) == ("Convergence. Panel 1: F per iteration; x: iteration; y: F; "
                                                 "legend: GN, LM. Panel 2: x: x [m].")
    finally:
        plt.close(fig)


# --------------------------------------------------------------------------------------------- Chromium
#: JavaScript: every code block of the article wider than its box (code cells and printed outputs).
_WIDE_CODE = """(slack) => Array.from(document.querySelectorAll('.bd-article pre'))
  .filter(pre => pre.offsetParent !== null && pre.scrollWidth > pre.clientWidth + slack)
  .map(pre => ({width: pre.scrollWidth, box: pre.clientWidth, text: pre.textContent.trim().slice(0, 60)}))"""

#: JavaScript (print media): images wider than the article or taller than the paper's printable height.
_PRINT_IMAGES = """(height) => {
  const article = document.querySelector('.bd-article');
  const width = article ? article.clientWidth : document.body.clientWidth;
  return Array.from(document.querySelectorAll('.bd-article img'))
    .filter(img => img.offsetParent !== null)
    .map(img => ({src: img.src.split('/').pop(), w: img.getBoundingClientRect().width,
                  h: img.getBoundingClientRect().height}))
    .filter(img => img.w > width + 1 || img.h > height);
}"""

#: The printable area of A4 with book/pdf.py's margins, in CSS pixels (96 per inch).
PRINT_WIDTH, PRINT_HEIGHT = round((210 - 24) / 25.4 * 96), round((297 - 24) / 25.4 * 96)


def _code_token_classes(html: str) -> set[str]:
    """The Pygments token classes a page's highlighted code uses (``k``, ``nb``, ``s2``, ...)."""
    classes = set()
    for block in re.findall(r'<div class="highlight"><pre>(.*?)</pre>', html, re.S):
        classes |= set(re.findall(r'<span class="([a-z0-9]+)">', block))
    return classes


def pages_to_audit_in_full(site: Path, pages: list[str]) -> set[str]:
    """Pages whose code is audited token by token: few pages that together use every Pygments token class.

    A token's colour contrast is the same on every page (one style sheet), so the other pages' audits
    leave the token spans out, the costly part of axe-core's contrast check on a page of code.
    """
    uses = {rel: _code_token_classes((site / rel).read_text(encoding="utf-8")) for rel in pages}
    missing, chosen = set().union(*uses.values()), set()
    while missing:
        best = max(sorted(uses), key=lambda rel: len(uses[rel] & missing))
        chosen.add(best)
        missing -= uses[best]
    return chosen


def _axe(page, full: bool) -> list[dict]:
    """axe-core's violations on the open page (all its default rules); without ``full``, code tokens skipped."""
    page.evaluate(AXE_SCRIPT)
    context = {"include": [["html"]], "exclude": [] if full else [[".highlight pre > span"]]}
    return page.evaluate("([context, options]) => axe.run(context, options).then(r => r.violations)",
                         [context, {"resultTypes": ["violations"]}])


@pytest.fixture(scope="module")
def served(site):
    with pdf.served(site) as base:
        yield base


@pytest.fixture(scope="module")
def chromium(tmp_path_factory):
    """A headless Chromium context (a fresh profile) at the reading window; requests stay on 127.0.0.1."""
    if not bh.CHROMIUM.is_file():
        pytest.skip(f"no Chromium at {bh.CHROMIUM} (apt-get install chromium)")
    if sync_playwright is None:
        pytest.skip("playwright-python is not installed (the system Chromium is used)")
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("book-reader")), executable_path=str(bh.CHROMIUM), headless=True,
            args=bh.CHROMIUM_ARGS, viewport=WINDOW)
        context.set_default_timeout(120_000)
        context.route("**/*", lambda route: route.continue_() if "//127.0.0.1:" in route.request.url
                      else route.abort())
        pdf.light_mode(context)
        try:
            yield context
        finally:
            context.close()


#: What a page's reading found, by a fingerprint of everything that decides it (see ``_fingerprints``): a page
#: is read again only when it, the theme's files, the figures, axe-core, Chromium or this test changed.
READING_CACHE = ROOT / "_build" / "book-reader-cache.json"


def _fingerprints(site: Path, pages: list[str], full: set[str], browser: str) -> dict[str, str]:
    """``{page: SHA-256}`` of the page's HTML, the site's _static and _images files, axe-core, the browser's
    version, this test's code and whether the page's code is audited token by token."""
    shared = hashlib.sha256(f"{AXE_SCRIPT}{browser}{Path(__file__).read_text()}".encode())
    for path in sorted((site / "_static").rglob("*")) + sorted((site / "_images").rglob("*")):
        if path.is_file():
            shared.update(path.relative_to(site).as_posix().encode() + path.read_bytes())
    return {rel: hashlib.sha256(shared.digest() + (site / rel).read_bytes() + bytes([rel in full])).hexdigest()
            for rel in pages}


def _read_page(page, url: str, full: bool) -> dict:
    """One page's audit and measurements on screen and in print (see ``read_every_page``)."""
    page.emulate_media(media="screen")
    page.set_viewport_size(WINDOW)
    page.goto(url, wait_until="load")
    page.evaluate(pdf.SETTLED)
    found = {"axe": _axe(page, full), "wide": page.evaluate(_WIDE_CODE, SLACK)}
    page.emulate_media(media="print")
    page.set_viewport_size({"width": PRINT_WIDTH, "height": PRINT_HEIGHT})
    found["print_wide"] = page.evaluate(_WIDE_CODE, SLACK)
    found["print_images"] = page.evaluate(_PRINT_IMAGES, PRINT_HEIGHT)
    return found


@pytest.fixture(scope="module")
def read_every_page(site, served, chromium):
    """Each page opened once: ``{page: {"axe": violations, "wide": code blocks, "print_wide": ...,
    "print_images": ...}}`` (a page unchanged since an earlier run: that run's findings, see READING_CACHE)."""
    if AXE_SCRIPT is None:
        pytest.skip("axe-playwright-python is not installed (it ships axe-core)")
    pages = site_pages(site)
    full = pages_to_audit_in_full(site, pages)
    page = chromium.new_page()
    cache = json.loads(READING_CACHE.read_text()) if READING_CACHE.is_file() else {}
    keys = _fingerprints(site, pages, full, page.evaluate("navigator.userAgent"))
    seen, start, read = {}, time.monotonic(), 0
    try:
        for rel in pages:
            if keys[rel] not in cache:
                cache[keys[rel]] = _read_page(page, f"{served}/{rel}", rel in full)
                read += 1
            seen[rel] = cache[keys[rel]]
    finally:
        page.close()
    READING_CACHE.parent.mkdir(exist_ok=True)
    READING_CACHE.write_text(json.dumps({keys[rel]: seen[rel] for rel in pages}))
    print(f"read {read} of {len(pages)} pages ({len(full)} with their code audited token by token) in "
          f"{time.monotonic() - start:.0f} s")
    return seen


def axe_report(seen: dict[str, dict], impacts: tuple[str, ...]) -> list[str]:
    """One line per violating element: page, rule, impact, element and what axe-core says is wrong."""
    lines = []
    for rel, found in seen.items():
        for violation in found["axe"]:
            if violation["impact"] in impacts:
                for node in violation["nodes"]:
                    summary = re.sub(r"\s+", " ", node.get("failureSummary", "")).strip()
                    lines.append(f"{rel}: {violation['id']} ({violation['impact']}) at {node['target']}: "
                                 f"{html_module.unescape(node['html'])[:120]} -- {summary[:200]}")
    return lines


@pytest.mark.browser
def test_every_page_passes_the_accessibility_audit(site, read_every_page):
    assert sorted(read_every_page) == site_pages(site)
    problems = axe_report(read_every_page, FAILING_IMPACTS)
    counts = {}
    for found in read_every_page.values():
        for violation in found["axe"]:
            counts[violation["impact"]] = counts.get(violation["impact"], 0) + len(violation["nodes"])
    print(f"axe-core violations by impact (elements): {counts}")
    assert not problems, f"{len(problems)} serious or critical accessibility violations:\n" + "\n".join(problems)


@pytest.mark.browser
def test_code_fits_the_column_on_screen_and_in_print(read_every_page):
    problems = [f"{rel} ({where}): code {block['width']} px wide in a {block['box']} px box: {block['text']!r}"
                for rel, found in read_every_page.items()
                for where, key in (("screen", "wide"), ("print", "print_wide")) for block in found[key]]
    assert not problems, "\n".join(problems)


@pytest.mark.browser
def test_printed_figures_fit_the_paper(read_every_page):
    problems = [f"{rel}: {image['src']} is {image['w']:.0f} x {image['h']:.0f} px, the paper's printable area "
                f"{PRINT_WIDTH} x {PRINT_HEIGHT}" for rel, found in read_every_page.items()
                for image in found["print_images"]]
    assert not problems, "\n".join(problems)


# ------------------------------------------------------------------------------------ dark mode, paper
#: JavaScript: scroll to the first notebook figure that has typeset math close above it (else the first
#: figure), a view with both; returns the figure's index among the article's output images.
_FIGURE_WITH_MATH = """() => {
  const images = Array.from(document.querySelectorAll('.bd-article .cell_output img'));
  const math = Array.from(document.querySelectorAll('.bd-article mjx-container'));
  const top = el => el.getBoundingClientRect().top + window.scrollY;
  let index = images.findIndex(img => math.some(m => top(m) < top(img) && top(img) - top(m) < 450));
  index = Math.max(index, 0);
  if (images.length) { window.scrollTo(0, top(images[index]) - 420); }
  return images.length ? index : -1;
}"""


def screenshot_pages(site: Path) -> list[str]:
    """The two pages shown in light and dark mode: the README's book page (notebook 04, math and figures)
    and the chapter beyond the lesson with the most figures."""
    beyond = [f"notebooks/{p.stem}" for p in sorted((ROOT / "notebooks").glob("*.ipynb"))
              if book.notebook_part(p.name) != "lesson"]
    first = next((f"notebooks/{p.stem}" for p in sorted((ROOT / "notebooks").glob("04_*.ipynb"))), None)
    most = max(beyond, key=lambda d: (site / f"{d}.html").read_text().count("<img"), default=None)
    return [d for d in (first, most) if d]


def _luminance(image) -> list[float]:
    """WCAG relative luminance of each pixel of a PIL image, sorted."""
    import numpy as np

    c = np.asarray(image.convert("RGB"), dtype=float).reshape(-1, 3) / 255
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return sorted(linear @ np.array([0.2126, 0.7152, 0.0722]))


def _shot(locator):
    from PIL import Image

    return Image.open(io.BytesIO(locator.screenshot()))


def _switch_to_dark(page) -> None:
    """The theme's colour-mode toggle: open its menu, choose Dark."""
    page.locator(".theme-switch-button").first.click()
    page.locator('.theme-change-button[data-mode="dark"]').first.click()
    page.wait_for_function("() => document.documentElement.dataset.theme === 'dark'")
    # The menu stays open while the pointer or the focus is on it: move both away.
    page.mouse.move(WINDOW["width"] // 2, WINDOW["height"] - 10)
    page.evaluate("() => document.activeElement && document.activeElement.blur()")
    page.locator(".theme-switch-container .dropdown-menu").first.wait_for(state="hidden")


@pytest.mark.browser
def test_dark_mode_keeps_figures_and_math_readable(site, served, chromium, tmp_path):
    docs = os.environ.get("POSEGRAPH_LESSON_BOOK_SCREENSHOTS")
    chosen = screenshot_pages(site)
    assert len(chosen) == 2, chosen
    for doc in chosen:
        name = doc.split("/")[-1].split("_")[0]
        page = chromium.new_page()
        try:
            page.goto(f"{served}/{doc}.html", wait_until="load")
            page.evaluate(pdf.SETTLED)
            if docs and doc == chosen[0]:  # the README's picture of a book page: the top of notebook 04
                bh.save_palette_screenshot(page, Path(docs) / "book_page.png")
            index = page.evaluate(_FIGURE_WITH_MATH)
            assert index >= 0, f"{doc}: no notebook figure"
            page.wait_for_timeout(300)
            for mode in ("light", "dark"):
                if mode == "dark":
                    _switch_to_dark(page)
                    page.evaluate(_FIGURE_WITH_MATH)
                    page.wait_for_timeout(300)
                target = Path(docs) / f"book_{name}_{mode}.png" if docs else tmp_path / f"{name}_{mode}.png"
                bh.save_palette_screenshot(page, target)
            # The figure on a light panel: most of its pixels light (its white face, dimmed a little).
            figure = _luminance(_shot(page.locator(".bd-article .cell_output img").nth(index)))
            assert figure[len(figure) // 2] > 0.45, f"{doc}: the figure is dark in dark mode"
            # The math light on the dark page: its glyphs against its background, at least WCAG's 4.5:1.
            for number in range(min(3, page.locator(".bd-article mjx-container").count())):
                math = _luminance(_shot(page.locator(".bd-article mjx-container").nth(number)))
                background, glyphs = math[len(math) // 4], math[-max(1, len(math) // 50)]
                assert background < 0.1, f"{doc}: math {number} is not on the dark page"
                assert (glyphs + 0.05) / (background + 0.05) >= 4.5, f"{doc}: math {number} is hard to read"
            violations = _axe(page, full=True)
            serious = axe_report({f"{doc} (dark)": {"axe": violations}}, FAILING_IMPACTS)
            assert not serious, "\n".join(serious)
        finally:
            page.close()  # the context's next pages open in light mode again (book/pdf.py's light_mode)


@pytest.mark.browser
def test_a_chapter_prints_whole(site, served, chromium, tmp_path):
    from pypdf import PdfReader

    doc = screenshot_pages(site)[0]
    page = chromium.new_page()
    try:
        data = pdf.print_page(page, f"{served}/{doc}.html")
        shown = page.evaluate("() => document.querySelectorAll('.bd-article .cell_output img').length")
        last = page.evaluate("() => Array.from(document.querySelectorAll('.bd-article h2')).pop().textContent")
    finally:
        page.close()
    reader = PdfReader(io.BytesIO(data))
    assert len(reader.pages) > 3, f"{doc}: {len(reader.pages)} printed pages"
    # Each figure drawn on one page only: a figure cut by a page break would be drawn on two.
    drawn = sum(len(p.images) for p in reader.pages)
    assert drawn == shown, f"{doc}: {shown} figures on the page, {drawn} drawings of figures in the PDF"
    text = re.sub(r"\s+", " ", " ".join(p.extract_text() for p in reader.pages))
    last = re.sub(r"\s+", " ", last.replace("#", "")).strip()
    assert last in text, f"{doc}: the print lost the end of the page (its last section, {last!r})"
    if shutil.which("pdftoppm"):
        (tmp_path / "chapter.pdf").write_bytes(data)
        subprocess.run(["pdftoppm", "-r", "30", "-png", "-f", "1", "-l", "2", str(tmp_path / "chapter.pdf"),
                        str(tmp_path / "printed")], check=True, timeout=120)
        assert len(list(tmp_path.glob("printed*.png"))) == 2
