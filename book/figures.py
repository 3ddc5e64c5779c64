"""The text alternative of each notebook figure in the book (the ``alt`` of its ``<img>``).

A figure says what it shows in one of three ways, taken in this order:

1. the cell's own MyST-NB metadata, ``"mystnb": {"image": {"alt": "..."}}`` (MyST-NB applies it itself);
2. the course's caption: the italic paragraph (``*...*``) that opens the Markdown cell right after the figure's
   code cell;
3. what the figure itself says: its titles, axis labels and legend, recorded in the output's metadata
   (``"image/png": {"alt": "..."}``) by the course's plotting style when the notebook runs
   (``plotting.use_lesson_style``).

All three live in the notebook and survive its re-execution (the caption is Markdown, the recorded text is
regenerated with the figure). MyST-NB names an output image by the SHA-256 of its bytes, so the book finds
each image's text by that name (``book/conf.py``). A figure with none of the three keeps MyST-NB's default,
its file path, which ``tests/test_book_reader.py`` reports.
"""

from __future__ import annotations

import base64
import hashlib
import re
from collections.abc import Callable

#: Output MIME types MyST-NB writes as image files (named by the hash of their bytes).
IMAGE_TYPES = ("image/png", "image/jpeg", "image/gif")

#: A caption: the italic sentences (``*...*`` or ``_..._``) that open a Markdown cell, within its first paragraph.
CAPTION = re.compile(r"^\s*([*_])(?![*_\s])(?P<text>(?:(?!\n\s*\n).)+?)(?<![\s*_])\1(?=\s|$)", re.S)

#: TeX symbols as the characters a screen reader names (an ``alt`` cannot typeset math).
TEX_SYMBOLS = {"oplus": "⊕", "ominus": "⊖", "top": "ᵀ", "propto": "∝", "approx": "≈", "le": "≤", "leq": "≤",
               "ge": "≥", "geq": "≥", "pm": "±", "times": "×", "cdot": "·", "to": "→", "infty": "∞", "circ": "∘",
               "alpha": "α", "beta": "β", "gamma": "γ", "delta": "δ", "Delta": "Δ", "epsilon": "ε", "eta": "η",
               "theta": "θ", "lambda": "λ", "mu": "μ", "nu": "ν", "xi": "ξ", "pi": "π", "rho": "ρ", "sigma": "σ",
               "Sigma": "Σ", "tau": "τ", "phi": "φ", "chi": "χ", "omega": "ω", "Omega": "Ω", "ell": "ℓ"}


def _source(cell: dict) -> str:
    source = cell.get("source", "")
    return "".join(source) if isinstance(source, list) else source


def caption_after(cells: list[dict], index: int) -> str | None:
    """The caption of the figure made by cell ``index``: the italic paragraph opening the next Markdown cell."""
    if index + 1 >= len(cells) or cells[index + 1].get("cell_type") != "markdown":
        return None
    match = CAPTION.match(_source(cells[index + 1]))
    return re.sub(r"\s+", " ", match["text"]).strip() if match else None


def markdown_as_text(text: str) -> str:
    """Markdown inline markup dropped (``[text](url)`` is its text, code and emphasis marks go), TeX symbols
    as characters (``\\oplus`` is ⊕)."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", text)
    text = re.sub(r"(\*\*|__|`)", "", text)
    symbols = "|".join(sorted(TEX_SYMBOLS, key=len, reverse=True))
    text = re.sub(rf"(\^?)\\({symbols})(?![A-Za-z])\s*", lambda m: TEX_SYMBOLS[m[2]], text)
    return re.sub(r"(?<![\w*])\*(?!\s)(.+?)(?<!\s)\*(?!\w)", r"\1", text)


def image_name(data: str | list[str]) -> str:
    """The SHA-256 (hex) of a base64 image output's bytes: MyST-NB's file name for it, without suffix."""
    text = "".join(data) if isinstance(data, list) else data
    return hashlib.sha256(base64.b64decode(text)).hexdigest()


def figure_alternatives(notebook: dict, plain: Callable[[str], str] = lambda s: s) -> dict[str, str]:
    """``{image name: text alternative}`` for the notebook's image outputs that have one (see the module).

    ``plain`` turns Markdown with math into plain text (an ``alt`` cannot typeset ``$\\mathbf H$``). A cell
    with several figures and one caption gives each figure its recorded text, else the caption, numbered
    ("Figure 2 of 4: ...").
    Figures whose cell sets its own ``alt`` are left to MyST-NB.
    """
    cells = notebook.get("cells", [])
    found: dict[str, str] = {}
    for index, cell in enumerate(cells):
        if cell.get("cell_type") != "code" or cell.get("metadata", {}).get("mystnb", {}).get("image", {}).get("alt"):
            continue
        images = [(output, mime) for output in cell.get("outputs", [])
                  for mime in IMAGE_TYPES if mime in output.get("data", {})]
        caption = caption_after(cells, index)
        for number, (output, mime) in enumerate(images, start=1):
            recorded = output.get("metadata", {}).get(mime, {}).get("alt")
            if len(images) == 1:
                text = caption or recorded
            else:  # one caption for several figures: each figure's own words first
                text = recorded or (caption and f"Figure {number} of {len(images)}: {caption}")
            if text:
                found[image_name(output["data"][mime])] = plain(markdown_as_text(text))
    return found
