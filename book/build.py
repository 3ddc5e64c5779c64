"""Build the course book: a static HTML site of the committed, executed notebooks (``make book``).

The table of contents comes from the folders, so a new notebook appears without editing anything here:

- ``notebooks/00_..`` to ``08_..``: the lesson's series;
- ``notebooks/09_..`` to ``89_..``: the chapters beyond the lesson;
- ``notebooks/90_..`` and up: the instructor appendices;
- ``exercises/exNN_..``: the exercises as handed out (the stripped student versions, never ``solutions/``);
- the README's student and instructor sections, each as a page.

Each page's title is its first heading. The sources are staged into ``<out>/src``: copies, with widget outputs
replaced by a note (a static page has no kernel) and links to repository files outside the book pointed at the
repository; files are rewritten only when they change, so Sphinx rebuilds only what changed. Sphinx writes
``<out>/html`` with warnings as errors (``book/conf.py``), and the built site is checked: every local link and
anchor resolves, no page loads a resource from another host (the site works offline), no raw TeX is left in the
text. Usage::

    python book/build.py [--out _build/book]

``BOOK_REPOSITORY_URL`` (below) names the repository the launch buttons open on Binder.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib.util
import io
import json
import os
import re
import shutil
import sys
import warnings
from dataclasses import dataclass, field
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

ROOT = Path(__file__).resolve().parents[1]
CONF_DIR = ROOT / "book"
DEFAULT_OUT = ROOT / "_build" / "book"

#: The book's one setting: the public repository its launch (Binder) and repository buttons open, and where
#: links to files outside the book (benchmarks/RESULTS.md, ...) point. The default is a placeholder; the publish
#: workflow sets it to the repository that runs it (``BOOK_REPOSITORY_URL=https://github.com/OWNER/NAME``).
REPOSITORY_URL = os.environ.get("BOOK_REPOSITORY_URL", "https://github.com/your-org/posegraph-lesson").rstrip("/")
#: The branch Binder checks out and the repository links name.
REPOSITORY_BRANCH = os.environ.get("BOOK_REPOSITORY_BRANCH", "main")

#: A course notebook's name: two digits, an underscore, the topic.
NOTEBOOK_NAME = re.compile(r"^(?P<number>\d{2})_[A-Za-z0-9_-]+\.ipynb$")
#: An exercise's name, as ``posegraph_lesson.grading.generator`` writes it.
EXERCISE_NAME = re.compile(r"^ex\d{2}_[A-Za-z0-9_-]+\.ipynb$")

#: Notebooks that the course's notebooks may link to before they are written. Until one arrives in
#: notebooks/, a link to it shows as its plain text; any other link to a missing file fails the build.
#: Delete an entry once its notebook has landed (an entry whose notebook exists changes nothing).
PENDING_NOTEBOOKS: set[str] = set()

#: The MIME type of a displayed widget: a static page has no kernel to draw it.
WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"
WIDGET_NOTE = ("*This cell shows live sliders when the notebook runs: open it in JupyterLab with the launch "
               "button at the top of the page (Binder), or locally with `make lab`.*")

#: README headings (case-insensitive substrings) whose sections make the two guide pages.
GUIDES = {
    "students": ("Student guide", ("opening the course", "student")),
    "instructors": ("Instructor guide", ("instructor",)),
}

#: The home page's words on using the book, after the README's first paragraph.
HOW_TO_READ = """Each page is a notebook of the course with its outputs, as the course stores them. The rocket button at
the top of a page opens that notebook in JupyterLab on Binder, where it runs (and its sliders move); the
download button saves the `.ipynb`. On your own machine, `make lab` opens the course: see the
[student guide](students.md)."""


@dataclass
class Part:
    """One table-of-contents part: its caption and its documents (staged paths without suffix)."""

    caption: str
    docs: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------ the contents
def notebook_part(name: str) -> str:
    """Which part a notebook belongs to: ``"lesson"`` (00-08), ``"beyond"`` (09-89) or ``"appendix"`` (90-99).

    Raises
    ------
    ValueError
        When the name is not ``NN_topic.ipynb``.
    """
    match = NOTEBOOK_NAME.match(name)
    if match is None:
        raise ValueError(f"notebooks/{name}: a course notebook is named NN_topic.ipynb (two digits first)")
    number = int(match["number"])
    return "lesson" if number <= 8 else "beyond" if number <= 89 else "appendix"


def table_of_contents(root: Path) -> list[Part]:
    """The book's parts in reading order, from the folders under ``root`` (empty parts left out)."""
    parts = {"students": Part("Start here", ["students"]),
             "lesson": Part("The lesson"),
             "beyond": Part("Beyond the lesson"),
             "exercises": Part("Exercises"),
             "appendix": Part("For instructors", ["instructors"])}
    for path in sorted((root / "notebooks").rglob("*.ipynb")):
        if ".ipynb_checkpoints" in path.parts:
            continue
        if path.parent != root / "notebooks":  # a page the table of contents would silently miss
            raise ValueError(f"{path.relative_to(root)}: the book takes the notebooks in notebooks/ itself")
        parts[notebook_part(path.name)].docs.append(f"notebooks/{path.stem}")
    for path in sorted((root / "exercises").glob("*.ipynb")):
        if not EXERCISE_NAME.match(path.name):
            raise ValueError(f"exercises/{path.name}: an exercise is named exNN_topic.ipynb")
        parts["exercises"].docs.append(f"exercises/{path.stem}")
    return [part for part in parts.values() if part.docs]


def readme_sections(text: str) -> list[tuple[int, str, str]]:
    """The README split at its headings: ``(level, title, body)`` for each heading (fenced code skipped).

    A section's body runs to the next heading of any level; ``level`` is the number of ``#``.
    """
    sections: list[tuple[int, str, list[str]]] = [(0, "", [])]
    fenced = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
        heading = None if fenced else re.match(r"^(#{1,6})\s+(.*?)\s*#*\s*$", line)
        if heading:
            sections.append((len(heading[1]), heading[2], []))
        else:
            sections[-1][2].append(line)
    return [(level, title, "\n".join(body).strip("\n")) for level, title, body in sections]


def guide_page(readme: str, title: str, keywords: tuple[str, ...]) -> str:
    """A page of the README's sections whose heading contains one of ``keywords`` (with their subsections).

    Headings are shifted so that each chosen section is a level-2 heading under ``# title``; a chosen
    subsection is named with its parent (``### For students`` under ``## Exercises``: "Exercises: for students").

    Raises
    ------
    ValueError
        When no README heading matches.
    """
    out = [f"# {title}", ""]
    parents: dict[int, str] = {}  # the latest heading of each level: a subsection is named with its parent's
    taken_below = shift = 0  # taken_below > 0: inside a chosen section (of that level), subsections come along
    for level, heading, body in readme_sections(readme)[1:]:
        parents[level] = heading
        if taken_below and level > taken_below:
            out += [f"{'#' * (level - shift)} {heading}", "", body, ""]
            continue
        taken_below = 0
        if any(k in heading.lower() for k in keywords):
            taken_below, shift = level, level - 2
            name = f"{parents[level - 1]}: {heading[:1].lower()}{heading[1:]}" if level > 2 else heading
            out += [f"## {name}", "", body, ""]
    if len(out) == 2:
        raise ValueError(f"README.md: no heading mentions any of {keywords} (the book's '{title}' page)")
    return "\n".join(out).rstrip() + "\n"


def index_page(readme: str, parts: list[Part]) -> str:
    """The home page: the README's first paragraph, how to read the book, the table of contents (one toctree
    per part)."""
    sections = readme_sections(readme)
    # The text under the README's title (or before its first heading, if it has no title)
    intro = next((body for level, _, body in sections[1:] if level == 1), sections[0][2])
    out = ["# Pose Graph Optimization: the course", "", intro.strip().split("\n\n")[0], "", HOW_TO_READ, ""]
    for part in parts:
        out += ["```{toctree}", f":caption: {part.caption}", ":maxdepth: 1", "", *part.docs, "```", ""]
    return "\n".join(out)


def local_images(root: Path, markdown: str, folder: str) -> dict[str, bytes]:
    """The repository images a Markdown text in ``folder`` shows (``![alt](path)``): ``{repository path: bytes}``.

    A missing image is left out: Sphinx then reports it (the build fails).
    """
    images = {}
    for url in re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", markdown):
        if urlsplit(url).scheme or url.startswith("/"):
            continue
        path = os.path.normpath(os.path.join(folder, unquote(urlsplit(url).path))).replace(os.sep, "/")
        if not path.startswith("../") and (root / path).is_file():
            images[path] = (root / path).read_bytes()
    return images


def markdown_text(path: Path) -> str:
    """The Markdown cells of the notebook at ``path``, one after another."""
    cells = json.loads(path.read_text(encoding="utf-8")).get("cells", [])
    sources = [c["source"] for c in cells if c.get("cell_type") == "markdown"]
    return "\n\n".join("".join(s) if isinstance(s, list) else s for s in sources)


def repository_links(markdown: str, folder: str, pages: set[str], root: Path = ROOT) -> str:
    """``markdown`` with its relative links to repository files that are not book pages pointing to the repository.

    ``folder`` is the Markdown's folder in the repository at ``root`` ("" for the top), ``pages`` the book's
    pages as repository paths (``notebooks/04_x.ipynb``). A link to a page, an anchor or another host is kept;
    a link to a missing notebook of ``PENDING_NOTEBOOKS`` becomes its text.
    """

    def rewrite(match: re.Match) -> str:
        url = match[2]
        parts = urlsplit(url)
        if parts.scheme or parts.netloc or not parts.path or url.startswith("/"):
            return match[0]
        path = os.path.normpath(os.path.join(folder, unquote(parts.path))).replace(os.sep, "/")
        if path in PENDING_NOTEBOOKS and not (root / path).exists():
            return match[1][1:-1]
        if path in pages or path.startswith("../") or not (root / path).exists():
            return match[0]  # a book page, or a missing file: Sphinx's reference check reports the latter
        kind = "tree" if (root / path).is_dir() else "blob"
        fragment = f"#{parts.fragment}" if parts.fragment else ""
        return f"{match[1]}({REPOSITORY_URL}/{kind}/{REPOSITORY_BRANCH}/{path}{fragment})"

    return re.sub(r"(?<!!)(\[[^\]]*\])\(([^)\s]+)\)", rewrite, markdown)


def static_notebook(path: Path, folder: str, pages: set[str], root: Path = ROOT) -> bytes:
    """The notebook at ``path`` as the book shows it: each widget output replaced by a note (no kernel here),
    links to repository files outside the book pointing to the repository (see ``repository_links``)."""
    nb = json.loads(path.read_text(encoding="utf-8"))
    for cell in nb.get("cells", []):
        if cell.get("cell_type") == "markdown":
            source = "".join(cell["source"]) if isinstance(cell["source"], list) else cell["source"]
            cell["source"] = repository_links(source, folder, pages, root)
        for output in cell.get("outputs", []):
            if WIDGET_VIEW in output.get("data", {}):
                output["data"] = {"text/markdown": WIDGET_NOTE, "text/plain": WIDGET_NOTE}
                output.get("metadata", {}).pop(WIDGET_VIEW, None)
    nb.get("metadata", {}).pop("widgets", None)
    return (json.dumps(nb, indent=1, ensure_ascii=False) + "\n").encode()


#: TeX commands that only choose a font: dropped from a plain-text title (``\\mathbf H`` is "H").
FONT_COMMANDS = ("mathbf", "mathrm", "mathit", "mathcal", "mathsf", "boldsymbol", "bm", "text", "operatorname")


def plain_title(title: str) -> str:
    """A page title as plain text for the browser's tab and the print header, which cannot typeset math:
    tags and math delimiters dropped, font commands dropped, other commands by name (``\\xi`` is "xi")."""
    text = re.sub(r"<[^>]+>", "", title)
    text = re.sub(r"\\[()\[\]]|\$", "", text)
    text = re.sub(r"\\(?:{})(?![A-Za-z])\s*".format("|".join(FONT_COMMANDS)), "", text)  # noqa: UP032 (a regex's braces)
    text = re.sub(r"\\([A-Za-z]+)", r"\1", text)
    return re.sub(r"\s+", " ", text.replace("{", "").replace("}", "")).strip()


# -------------------------------------------------------------------------------------------- staging
def write_if_changed(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` unless it already holds exactly that (keeps Sphinx's rebuild incremental)."""
    if path.is_file() and path.read_bytes() == data:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def stage(root: Path, src: Path) -> list[Part]:
    """Write the book's sources under ``src`` from the repository at ``root``; return the table of contents.

    Files in ``src`` that the book no longer has are removed (a renamed notebook leaves no stale page).
    """
    readme = (root / "README.md").read_text(encoding="utf-8")
    parts = table_of_contents(root)
    pages = {f"{doc}.ipynb" for part in parts for doc in part.docs if doc.startswith(("notebooks/", "exercises/"))}
    files: dict[str, bytes] = {"index.md": repository_links(index_page(readme, parts), "", pages, root).encode()}
    for name, (title, keywords) in GUIDES.items():
        page = repository_links(guide_page(readme, title, keywords), "", pages, root)
        files[f"{name}.md"] = page.encode()
        files.update(local_images(root, page, ""))
    for rel in sorted(pages):
        folder = rel.rsplit("/", 1)[0]
        files[rel] = static_notebook(root / rel, folder, pages, root)
        files.update(local_images(root, markdown_text(root / rel), folder))
    for rel, data in files.items():
        write_if_changed(src / rel, data)
    for path in sorted(src.rglob("*"), reverse=True):
        rel = path.relative_to(src).as_posix()
        if path.is_file() and rel not in files:
            path.unlink()
        elif path.is_dir() and not any(path.iterdir()):
            path.rmdir()
    return parts


def restore_downloads(root: Path, html: Path, parts: list[Part]) -> None:
    """Put the committed notebooks (not the staged copies with widget notes) behind the download buttons."""
    for part in parts:
        for doc in part.docs:
            target = html / "_sources" / f"{doc}.ipynb"
            if target.is_file():
                shutil.copyfile(root / f"{doc}.ipynb", target)


def run_sphinx(src: Path, html: Path, doctrees: Path, jobs: str = "1") -> None:
    """Sphinx's HTML build of ``src`` into ``html``, every warning an error (``-W --keep-going``).

    Raises
    ------
    RuntimeError
        With Sphinx's warnings when the build fails.
    """
    # Sphinx rebuilds what changed in the sources and in config values, not in the code of book/: when that
    # changed since the last build, read everything afresh (-E).
    stamp = doctrees / "book-code.sha256"
    code = hashlib.sha256(b"".join(p.read_bytes() for p in sorted(CONF_DIR.rglob("*")) if p.is_file()
                                   and "__pycache__" not in p.parts)).hexdigest()
    fresh = ["-E"] if not stamp.is_file() or stamp.read_text() != code else []
    args = ["-b", "html", "-c", str(CONF_DIR), "-d", str(doctrees), *fresh,
            "-W", "--keep-going", "-q", "-j", jobs, str(src), str(html)]
    # In this process (Sphinx's own entry point): a second build, as in the tests, skips the imports' cost.
    from sphinx.cmd.build import build_main

    log = io.StringIO()
    with contextlib.redirect_stderr(log), contextlib.redirect_stdout(log), warnings.catch_warnings():
        # The theme's and MyST's use of Sphinx APIs that Sphinx 11 removes: theirs to change, not the book's.
        warnings.filterwarnings("ignore", category=DeprecationWarning,
                                module=r"(sphinx_book_theme|pydata_sphinx_theme|myst_parser|myst_nb)\b")
        warnings.filterwarnings("ignore", category=PendingDeprecationWarning,
                                module=r"(sphinx_book_theme|pydata_sphinx_theme|myst_parser|myst_nb)\b")
        returncode = build_main(args)
    if returncode != 0:
        raise RuntimeError(f"sphinx-build failed ({returncode}):\n{log.getvalue()}")
    stamp.write_text(code)


# -------------------------------------------------------------------------------------------- checking
#: Tags whose attribute makes the browser load a resource (not a link the reader may follow).
RESOURCE_ATTRIBUTES = {"script": "src", "img": "src", "link": "href", "iframe": "src", "source": "src",
                       "video": "src", "audio": "src", "embed": "src", "object": "data", "input": "src"}
#: ``<link rel=...>`` values that are references, not loads.
LINK_REFERENCES = {"canonical", "alternate", "index", "search", "next", "prev", "author", "license", "help"}


#: Elements whose text is not prose: code, scripts, and the math MathJax typesets.
NOT_PROSE = {"pre", "code", "script", "style", "textarea", "kbd", "samp"}
#: HTML elements without an end tag.
VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}
#: Stands for a math element in a page's prose (see ``_PageParser.raw_tex``).
MATH_MARK = "\x00"
#: TeX left in the prose: math that the Markdown parser did not recognise (shown raw, or with stray dollars
#: beside a math element, as ``$$a$$`` inside a paragraph becomes when read as ``$`` ``$a$`` ``$``).
RAW_TEX = re.compile(r"\$\$|\\\(|\\\)|\\\[|\\\]|\\begin\{|\$\x00|\x00\$")


class _PageParser(HTMLParser):
    """Collects a page's element ids, the links it follows (``<a href>``), the resources it loads and the raw
    TeX in its prose (outside code and math elements)."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.ids: set[str] = set()
        self.links: list[str] = []
        self.loads: list[str] = []
        self._prose: list[str] = []  # the text outside code and math, MATH_MARK for each math element
        self._open: list[bool] = []  # one per open element: is it (or an ancestor) code or math?

    def raw_tex(self) -> list[str]:
        """Excerpts of the prose around each stretch of raw TeX (a math element shown as ``[math]``)."""
        prose, found, end = "".join(self._prose), [], 0
        for match in RAW_TEX.finditer(prose):
            if match.start() >= end:  # one report for matches close together ($$...$$)
                end = match.end() + 40
                found.append(prose[max(0, match.start() - 40): end].replace(MATH_MARK, "[math]").strip())
        return found

    def handle_endtag(self, tag: str) -> None:
        if tag not in VOID and self._open:
            self._open.pop()

    def handle_data(self, data: str) -> None:
        if not (self._open and self._open[-1]):
            self._prose.append(data)

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag not in VOID:
            inside = bool(self._open and self._open[-1])
            math = "math" in a.get("class", "").split()
            if math and not inside:
                self._prose.append(MATH_MARK)
            self._open.append(inside or math or tag in NOT_PROSE)
        for key in ("id", "name") if tag == "a" else ("id",):
            if a.get(key):
                self.ids.add(a[key])
        if tag == "a" and "href" in a:
            self.links.append(a["href"])
        attribute = RESOURCE_ATTRIBUTES.get(tag)
        if attribute and a.get(attribute):
            rels = set(a.get("rel", "").lower().split())
            (self.links if tag == "link" and rels & LINK_REFERENCES else self.loads).append(a[attribute])
        if tag == "img" and a.get("srcset"):
            self.loads += [part.split()[0] for part in a["srcset"].split(",") if part.strip()]


def is_external(url: str) -> bool:
    """True for a URL on another host (``http://``, ``https://``, protocol-relative ``//host``)."""
    parts = urlsplit(url)
    return bool(parts.netloc) or parts.scheme not in ("", "data", "blob", "javascript", "mailto", "file")


def check_site(html: Path) -> list[str]:
    """Problems of the built site at ``html``, one line each (an empty list: the site is sound).

    - every local link and resource of every page resolves to a file, and a ``#fragment`` to an id there;
    - no page and no stylesheet loads anything from another host (scripts, styles, fonts, images);
    - no page shows raw TeX (``$$``, ``\\(``, ``\\begin{``) outside code and math elements.
    Links the reader follows to other hosts (Binder, the repository) are allowed.
    """
    # Pages only: _static holds the theme's template fragments (Jinja, not HTML) and _sources the sources.
    pages = {p: _parse(p) for p in html.rglob("*.html") if not {"_static", "_sources"} & set(p.relative_to(html).parts)}
    problems = []
    for page, parsed in sorted(pages.items()):
        rel = page.relative_to(html).as_posix()
        problems += [f"{rel}: raw TeX in the text: ...{text}..." for text in parsed.raw_tex()]
        for url in parsed.loads:
            if is_external(url):
                problems.append(f"{rel}: loads {url} from another host")
        for url in parsed.links + [u for u in parsed.loads if not is_external(u)]:
            if is_external(url) or urlsplit(url).scheme:
                continue
            problem = _resolve(html, page, url, pages)
            if problem:
                problems.append(f"{rel}: {problem}")
    for css in sorted(html.rglob("*.css")):
        for url in re.findall(r"""(?:url\(\s*['"]?|@import\s+['"])([^'")\s]+)""", css.read_text(errors="replace")):
            rel = css.relative_to(html).as_posix()
            if is_external(url):
                problems.append(f"{rel}: loads {url} from another host")
            elif not urlsplit(url).scheme and not (css.parent / unquote(urlsplit(url).path)).exists():
                problems.append(f"{rel}: {url} is missing")
    return problems


def _parse(page: Path) -> _PageParser:
    parser = _PageParser()
    parser.feed(page.read_text(encoding="utf-8", errors="replace"))
    return parser


def _resolve(html: Path, page: Path, url: str, pages: dict[Path, _PageParser]) -> str | None:
    """None when the local ``url`` of ``page`` resolves (file, and the fragment's id), else the problem."""
    parts = urlsplit(url)
    target = (page.parent / unquote(parts.path)).resolve() if parts.path else page
    if target.is_dir():
        target = target / "index.html"
    if not target.exists():
        return f"link {url} points to a missing file"
    if html.resolve() not in target.parents and target != html.resolve():
        return f"link {url} leaves the site"
    fragment = unquote(parts.fragment)
    if fragment and target.suffix == ".html":
        ids = pages[target].ids if target in pages else _parse(target).ids
        if fragment not in ids:
            return f"link {url}: no element with id '{fragment}'"
    return None


# ------------------------------------------------------------------------------------------------ main
def build(out: Path = DEFAULT_OUT, root: Path = ROOT, jobs: str = "1") -> Path:
    """Stage, build and check the book under ``out``; return the site's folder (``out/html``).

    Raises
    ------
    RuntimeError
        When Sphinx warns or the built site has a broken link or an external load.
    """
    out = out.resolve()
    src, html = out / "src", out / "html"
    parts = stage(root, src)
    run_sphinx(src, html, out / "doctrees", jobs)
    restore_downloads(root, html, parts)
    problems = check_site(html)
    if problems:
        raise RuntimeError("the built book has problems:\n" + "\n".join(problems))
    return html


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="build folder (the site is OUT/html)")
    parser.add_argument("--jobs", default="1", help="Sphinx's parallel jobs (-j)")
    args = parser.parse_args(argv)
    missing = [m for m in ("sphinx", "myst_nb", "sphinx_book_theme") if importlib.util.find_spec(m) is None]
    if missing:
        print(f"book: {', '.join(missing)} not installed: pip install -e '.[book]' (make book EXTRAS=dev,book)",
              file=sys.stderr)
        return 1
    try:
        html = build(args.out, jobs=args.jobs)
    except (RuntimeError, ValueError, OSError) as exc:
        print(f"book: {exc}", file=sys.stderr)
        return 1
    print(f"book: {html / 'index.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
