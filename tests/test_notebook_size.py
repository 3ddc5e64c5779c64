"""The committed notebooks stay light: a size budget for the whole course, and every stored figure drawn the
course's way (a palette PNG no wider than a page), so a student's clone and the book stay small."""

from __future__ import annotations

import base64
import io
import json
from pathlib import Path

import pytest
from PIL import Image

from posegraph_lesson.teach.plotting import MAX_FIGURE_WIDTH_PX

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("notebooks", "solutions", "exercises")
#: The chapters (notebooks/) together, in bytes; solutions/ and exercises/ hold few figures.
BUDGET = 2_500_000
#: The "tight" bounding box may make a figure a few pixels wider than its width times its resolution.
WIDTH_SLACK_PX = 40
#: Below this, a full-colour PNG may be smaller than its palette version.
SMALL_FIGURE_BYTES = 20_000


def notebooks() -> list[Path]:
    return sorted(p for folder in FOLDERS for p in (ROOT / folder).glob("*.ipynb"))


def stored_figures(path: Path):
    """``(cell index, decoded PNG bytes)`` of every PNG output of a notebook."""
    for index, cell in enumerate(json.loads(path.read_text())["cells"]):
        for output in cell.get("outputs", []):
            data = output.get("data", {}).get("image/png")
            if data:
                yield index, base64.b64decode(data if isinstance(data, str) else "".join(data))


def test_the_course_fits_its_budget():
    sizes = {p.relative_to(ROOT).as_posix(): p.stat().st_size for p in notebooks() if p.parent.name == "notebooks"}
    total = sum(sizes.values())
    largest = sorted(sizes.items(), key=lambda kv: -kv[1])[:5]
    print(f"{len(sizes)} chapters, {total / 1e6:.2f} MB in all (budget {BUDGET / 1e6:.1f} MB); largest: "
          + ", ".join(f"{name} {size / 1e3:.0f} kB" for name, size in largest))
    assert total <= BUDGET


@pytest.mark.parametrize("path", notebooks(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_stored_figures_are_compact(path: Path):
    wide, full_colour = [], []
    for index, png in stored_figures(path):
        with Image.open(io.BytesIO(png)) as image:
            if image.width > MAX_FIGURE_WIDTH_PX + WIDTH_SLACK_PX:
                wide.append(f"cell {index}: {image.width} px")
            # compact_png keeps full colour only where the palette would not be smaller: tiny figures.
            if image.mode != "P" and len(png) > SMALL_FIGURE_BYTES:
                full_colour.append(f"cell {index}: mode {image.mode}, {len(png)} bytes")

    assert not wide, f"{path.name}: figures wider than {MAX_FIGURE_WIDTH_PX} px (re-execute it): {wide}"
    assert not full_colour, f"{path.name}: figures not stored as palette PNGs (re-execute it): {full_colour}"
