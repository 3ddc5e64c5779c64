"""The course book on paper: every page of the built book printed by Chromium, in reading order, in one PDF
(``make book-pdf``).

Each page is printed as the browser's "Print to PDF" prints it (the book's print style: no sidebars, code
wrapped, figures whole and never split by a page break), in the light theme, once its math is typeset; the
pages are joined with pypdf, each page's title a bookmark. Needs Chromium (``/usr/bin/chromium``, or
``BOOK_CHROMIUM``), playwright (the Python package only: it drives that Chromium) and pypdf. Usage::

    python book/pdf.py [--site _build/book/html] [--out _build/book/course.pdf]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import os
import re
import sys
import threading
from collections.abc import Iterator
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = Path(os.environ.get("BOOK_CHROMIUM", "/usr/bin/chromium"))
#: Chromium's flags in a container (no sandbox as root, no GPU, a small /dev/shm).
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"]
#: The paper: A4 with 12 mm margins (the page's print style fits figures and code into what is left).
PAPER = {"format": "A4", "margin": {"top": "12mm", "bottom": "12mm", "left": "12mm", "right": "12mm"}}

#: JavaScript: wait until MathJax has typeset the page and every image has loaded.
SETTLED = """async () => {
  if (window.MathJax && MathJax.startup && MathJax.startup.promise) { await MathJax.startup.promise; }
  const images = Array.from(document.images);
  for (const img of images) { img.loading = 'eager'; }
  await Promise.all(images.map(img => img.complete ? null : new Promise(r => { img.onload = img.onerror = r; })));
}"""


def reading_order(site: Path) -> list[str]:
    """The site's pages in the order of its table of contents: the index, then each page its sidebar links."""
    index = (site / "index.html").read_text(encoding="utf-8")
    nav = re.search(r'<nav class="[^"]*bd-docs-nav.*?</nav>', index, re.S)
    pages = ["index.html"]
    for href in re.findall(r'href="([^"#:]+\.html)"', nav[0] if nav else ""):
        if href not in pages:
            pages.append(href)
    return pages


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 (the base class's signature)
        pass


@contextlib.contextmanager
def served(folder: Path) -> Iterator[str]:
    """``folder`` served on 127.0.0.1 by a thread while the block runs: its base URL."""
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_QuietHandler, directory=str(folder)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def light_mode(context) -> None:
    """Open the context's pages in the theme's light mode (the paper is white)."""
    context.add_init_script("localStorage.setItem('mode', 'light'); localStorage.setItem('theme', 'light');")


def print_page(page, url: str) -> bytes:
    """The page at ``url`` as Chromium prints it to PDF (A4, the book's print style), once it has settled."""
    page.goto(url, wait_until="load")
    page.evaluate(SETTLED)
    page.emulate_media(media="print")
    return page.pdf(**PAPER, print_background=True, display_header_footer=False)


def book_pdf(site: Path, out: Path) -> int:
    """Print every page of the book at ``site`` and join them into ``out``; the number of PDF pages."""
    from playwright.sync_api import sync_playwright
    from pypdf import PdfReader, PdfWriter

    writer = PdfWriter()
    with served(site) as base, sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        context = browser.new_context()
        light_mode(context)
        page = context.new_page()
        try:
            for rel in reading_order(site):
                start = len(writer.pages)
                reader = PdfReader(io.BytesIO(print_page(page, f"{base}/{rel}")))
                writer.append(reader)
                title = re.sub(r"\s+", " ", page.title()).split(" — ")[0].strip() or rel
                writer.add_outline_item(title, page_number=start)
        finally:
            browser.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as handle:
        writer.write(handle)
    return len(writer.pages)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--site", type=Path, default=ROOT / "_build" / "book" / "html", help="the built book")
    parser.add_argument("--out", type=Path, default=ROOT / "_build" / "book" / "course.pdf", help="the PDF")
    args = parser.parse_args(argv)
    if not (args.site / "index.html").is_file():
        print(f"book-pdf: no book at {args.site} (make book first)", file=sys.stderr)
        return 1
    if not CHROMIUM.is_file():
        print(f"book-pdf: no Chromium at {CHROMIUM} (Debian: apt-get install chromium; or set BOOK_CHROMIUM)",
              file=sys.stderr)
        return 1
    try:
        pages = book_pdf(args.site, args.out)
    except ImportError as exc:
        print(f"book-pdf: {exc.name} is not installed: pip install -e '.[book]'", file=sys.stderr)
        return 1
    print(f"book-pdf: {args.out} ({pages} pages)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
