"""Every notebook of the course follows the one skeleton and speaks of the course alone.

The skeleton (markdown cells, in this order):

1. ``# NN · Title`` opening the first cell, then a paragraph of motivation (why it matters, where it sits);
2. ``## Learning objectives``: 3-5 list items, each starting with a verb;
3. ``## Prerequisites``;
4. the body: sections ``## ...``, each opening with a one-line ``>`` summary;
5. ``## Check your understanding``: 2-3 numbered questions, the answers in a collapsed ``<details>`` block
   (it folds in JupyterLab, on GitHub and in the static book alike);
6. ``## Summary``;
7. ``## What comes next``, linking the previous and the next notebook of the series (by file name);
8. ``## Exercises`` (the exercise that goes with it, or a sentence saying there is none).

One setup cell: the first code cell imports, then calls ``plotting.use_lesson_style()`` (and nothing
imports after it). No developer text: talk of the team's work items, the test suite's internals, the machine the
notebooks were executed on. No compared output is a bare ``True`` / ``False``.
"""

from __future__ import annotations

import re
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9]*.ipynb")) + sorted((ROOT / "notebooks").glob("[A-Z]*.ipynb"))
SERIES = [p.name for p in NOTEBOOKS]

OPENING = ["Learning objectives", "Prerequisites"]
CLOSING = ["Check your understanding", "Summary", "What comes next", "Exercises"]
TITLE = re.compile(r"^# [0-9A-Z]+\w* · \S")

DEVELOPER_PHRASES = [
    r"\bissues? #?\d+", r"\(issue\b", r"\bdone[- ]when\b", r"\bthe issue (?:measured|asks|says)\b",
    r"\btests?/\w", r"\bconftest\b", r"\bbuild machine\b", r"\b\d+-core\b",
    r"\bshared with other jobs\b", r"\bwell-known open-source implementation\b", r"\bnbval\b",
    r"\bTODO\b", r"\bFIXME\b", r"\bthree runs: \d", r"\bthe lead\b", r"\bCI\b",
]
MARKER_LINE = re.compile(r"^\s*# NBVAL_\w+.*$", re.MULTILINE)


def headings(nb: nbformat.NotebookNode) -> list[tuple[int, str, str]]:
    """(cell index, heading text, the text under it up to the next heading) of every ``## `` heading."""
    found = []
    for index, cell in enumerate(nb.cells):
        if cell.cell_type != "markdown":
            continue
        parts = re.split(r"^## +(.+)$", cell.source, flags=re.MULTILINE)
        for title, body in zip(parts[1::2], parts[2::2], strict=True):
            found.append((index, title.strip(), body))
    return found


def section(nb: nbformat.NotebookNode, name: str) -> str:
    """The markdown of section ``name``: its own text and every markdown cell up to the next ``## `` heading."""
    hs = headings(nb)
    for k, (index, title, body) in enumerate(hs):
        if title == name:
            stop = hs[k + 1][0] if k + 1 < len(hs) else len(nb.cells)
            following = [c.source for c in nb.cells[index + 1:stop] if c.cell_type == "markdown"]
            return "\n".join([body, *following])
    raise AssertionError(f"no '## {name}' heading")


@pytest.fixture(params=NOTEBOOKS, ids=lambda p: p.stem)
def nb_path(request) -> Path:
    return request.param


def test_title_and_motivation(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    first = nb.cells[0]
    assert first.cell_type == "markdown" and TITLE.match(first.source), \
        f"{nb_path.name}: the first cell must open with '# NN · Title'"
    motivation = [p for p in first.source.split("\n\n")[1:] if p.strip() and not p.lstrip().startswith("#")]
    assert motivation and len(" ".join(motivation).split()) >= 25, f"{nb_path.name}: a paragraph of motivation"


def test_skeleton_headings_in_order(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    titles = [t for _, t, _ in headings(nb)]
    for name in OPENING + CLOSING:
        assert name in titles, f"{nb_path.name}: missing '## {name}'"
    positions = [titles.index(name) for name in OPENING + CLOSING]
    assert positions == sorted(positions), f"{nb_path.name}: the skeleton's headings are out of order: {titles}"
    assert positions[:2] == [0, 1], f"{nb_path.name}: objectives and prerequisites come first: {titles}"
    body = titles[positions[1] + 1:positions[2]]
    assert body, f"{nb_path.name}: no body sections"
    assert positions[2:] == list(range(len(titles) - 4, len(titles))), \
        f"{nb_path.name}: the closing sections come last, in order: {titles}"


def test_objectives_are_3_to_5_verbs(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    items = re.findall(r"^\s*(?:[-*]|\d+\.)\s+(\S+)", section(nb, "Learning objectives"), flags=re.MULTILINE)
    assert 3 <= len(items) <= 5, f"{nb_path.name}: {len(items)} learning objectives"
    for word in items:
        assert word[0].isupper() and word.isalpha(), f"{nb_path.name}: objective starting {word!r} (start with a verb)"


def test_every_body_section_opens_with_a_summary_line(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    skeleton = set(OPENING + CLOSING)
    for index, title, body in headings(nb):
        if title in skeleton:
            continue
        text = body.strip() or next((c.source.strip() for c in nb.cells[index + 1:] if c.cell_type == "markdown"), "")
        first_line = text.splitlines()[0] if text else ""
        assert first_line.startswith("> "), f"{nb_path.name}: '## {title}' must open with a one-line '>' summary"


def test_check_your_understanding_has_collapsed_answers(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    text = section(nb, "Check your understanding")
    questions = re.findall(r"^\s*\d+\.\s+\S", text.split("<details>")[0], flags=re.MULTILINE)
    assert 2 <= len(questions) <= 3, f"{nb_path.name}: {len(questions)} questions (2-3)"
    assert re.search(r"<details>\s*<summary>.+?</summary>.+?</details>", text, flags=re.DOTALL), \
        f"{nb_path.name}: the answers go in a <details><summary>...</summary> ... </details> block"


def test_what_comes_next_links_the_neighbours(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    text = section(nb, "What comes next")
    k = SERIES.index(nb_path.name)
    for neighbour in [SERIES[k - 1] if k > 0 else None, SERIES[k + 1] if k + 1 < len(SERIES) else None]:
        if neighbour is not None:
            assert f"]({neighbour})" in text, f"{nb_path.name}: 'What comes next' must link to {neighbour}"


def test_one_setup_cell(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    setup = code[0].source
    assert "plotting.use_lesson_style()" in setup, f"{nb_path.name}: the first code cell sets the course style"
    after = setup.split("plotting.use_lesson_style()", 1)[1]
    assert not re.search(r"^\s*(?:import|from)\s", after, flags=re.MULTILINE), \
        f"{nb_path.name}: imports come before plotting.use_lesson_style()"
    for cell in code[1:]:
        assert "use_lesson_style" not in cell.source, f"{nb_path.name}: the course style is set once"


def test_no_developer_text(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    for index, cell in enumerate(nb.cells):
        text = MARKER_LINE.sub("", cell.source)
        for phrase in DEVELOPER_PHRASES:
            m = re.search(phrase, text, flags=re.IGNORECASE if phrase != r"\bCI\b" else 0)
            assert not m, f"{nb_path.name} cell {index}: developer text {m.group(0)!r}"


def test_no_bare_booleans(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    for index, cell in enumerate(nb.cells):
        if cell.cell_type != "code" or "NBVAL_IGNORE_OUTPUT" in cell.source:
            continue
        for out in cell.get("outputs", []):
            text = out.get("text", "") or out.get("data", {}).get("text/plain", "")
            for line in text.splitlines():
                assert not re.fullmatch(r"\s*(?:np\.)?(?:True|False)_?\s*|.*:\s*(?:True|False)\s*", line), \
                    f"{nb_path.name} cell {index}: a bare boolean {line.strip()!r}; print the value and claim it"
