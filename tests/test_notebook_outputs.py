"""The committed outputs that strict nbval compares carry only what is the same on every CPU.

BLAS kernels, SIMD math and summation order differ between processors in the last bits. A compared output
(a code cell without the cell tag ``nbval-ignore-output`` / ``nbval-skip``, or the older ``# NBVAL_IGNORE_OUTPUT`` /
``# NBVAL_SKIP`` comment) therefore must not print:

1. **more than nine significant digits** of a number (``1310652.539704``): a cost is shown to six, and
   anything past the tenth digit is the rounding of a sum;
2. **a magnitude of order 1e-10 or smaller** (below 1e-9) as a value (``2.3e-15``, ``1.2e-10``): a quantity
   that small is round-off, or a difference of numbers that agree to ten digits; it is printed as the
   bound it satisfies, ``claim(..., show="bound")`` -> ``below 1e-12``, so a number that follows a bound
   word (``below``, ``under``, ``above``, ``over``, ``<``, ``>``, ``to``, as in ``= x to 1e-12``) is allowed;
3. **an iteration or solve count above 20** (``627 solves``, ``in 120 iterations``): only a run that
   converges fast ends in the same iteration on every CPU; a long damped run's count moves with the
   rounding. Allowed: a count at the run's cap (the line says ``max_iterations``) or after a bound word
   (``more than``, ``fewer than``, ``at least``, ``at most``, ``over``, ``under``, ``<``, ``>``).

Outputs scanned: stdout/stderr streams and the ``text/plain``, ``text/markdown``, ``text/latex`` and
``text/html`` data of every compared code cell of ``notebooks/`` and ``solutions/`` (images are not compared).
Exact zeros (``0.00e+00``) are not round-off and pass.
"""

from __future__ import annotations

import re
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted([*ROOT.glob("notebooks/*.ipynb"), *ROOT.glob("solutions/*.ipynb")])
EXEMPT_MARKERS = ("NBVAL_IGNORE_OUTPUT", "NBVAL_SKIP")
EXEMPT_TAGS = {"nbval-ignore-output", "nbval-skip"}
TEXT_TYPES = ("text/plain", "text/markdown", "text/latex", "text/html")

MAX_SIGNIFICANT = 9
SMALLEST_VALUE = 1e-9
MAX_COUNT = 20

# A decimal number: optional sign, digits with an optional fraction, optional exponent. Not inside a word
# (hex addresses, identifiers like x_10 or ex06) and not part of a longer number.
NUMBER = re.compile(r"(?<![\w.])[-+]?(\d+)(?:\.(\d+))?(?:[eE]([-+]?\d+))?(?![\w.])")
BOUND_BEFORE = re.compile(r"(?:below|under|above|over|<|<=|≤|>|>=|≥|\bto)\s*$", re.IGNORECASE)
COUNT = re.compile(r"(?<![\w.])(\d+)\s*(?:iterations?|solves?|it\.|linear solves?|GN steps|LM steps)\b")
COUNT_BOUND_BEFORE = re.compile(
    r"(?:more than|fewer than|less than|at least|at most|over|under|<|>|<=|>=|≤|≥)\s*$", re.IGNORECASE)


def compared_texts(nb: nbformat.NotebookNode):
    """(cell index, text) of every compared text output of ``nb``."""
    for index, cell in enumerate(nb.cells):
        if cell.cell_type != "code" or any(m in cell.source for m in EXEMPT_MARKERS):
            continue
        if EXEMPT_TAGS & set(cell.metadata.get("tags", [])):
            continue
        for out in cell.get("outputs", []):
            if out.output_type == "stream":
                yield index, out.text
            elif "data" in out:
                for mime in TEXT_TYPES:
                    if mime in out.data:
                        yield index, out.data[mime]


def significant_digits(integer: str, fraction: str | None) -> int:
    """Significant digits of a decimal mantissa (leading zeros do not count; trailing zeros do)."""
    digits = (integer + (fraction or "")).lstrip("0")
    return len(digits)


def problems_in(text: str) -> list[str]:
    """What in one output text depends on the rounding (empty when nothing does)."""
    found = []
    for line in text.splitlines():
        for m in NUMBER.finditer(line):
            integer, fraction, exponent = m.groups()
            if significant_digits(integer, fraction) > MAX_SIGNIFICANT:
                found.append(f"more than {MAX_SIGNIFICANT} significant digits: {m.group(0)!r} in {line.strip()!r}")
                continue
            value = abs(float(m.group(0)))
            if 0 < value < SMALLEST_VALUE and not BOUND_BEFORE.search(line[:m.start()]):
                found.append(f"round-off-level value {m.group(0)!r} (print the bound) in {line.strip()!r}")
        if "max_iterations" in line:
            continue
        for m in COUNT.finditer(line):
            if int(m.group(1)) > MAX_COUNT and not COUNT_BOUND_BEFORE.search(line[:m.start()]):
                found.append(f"iteration count {m.group(0)!r} of a long run (print a bound) in {line.strip()!r}")
    return found


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_compared_outputs_are_the_same_on_every_cpu(path: Path):
    nb = nbformat.read(path, as_version=4)
    problems = [f"cell {index}: {p}" for index, text in compared_texts(nb) for p in problems_in(text)]
    assert not problems, f"{path.relative_to(ROOT)}:\n  " + "\n  ".join(problems)


@pytest.mark.parametrize("text, bad", [
    ("F 2566667.659207 -> 137.912951", True),         # 13 significant digits
    ("F = 137.912951 (6 iterations)", False),          # nine digits, a short run
    ("difference 2.3e-15", True),                      # round-off printed as a value
    ("difference below 1e-12", False),                 # ... and as its bound
    ("smallest eigenvalue: above -1e-15", False),      # a lower bound
    ("relative difference = 0 to 1e-12", False),
    ("|dx|=1.196e-10", True),
    ("max |e| = 0.00e+00", False),                     # an exact zero
    ("H + lambda I: F -> 6241.34 in 627 solves", True),
    ("in more than 300 solves", False),
    ("in 50 iterations (stopped: max_iterations)", False),
    ("in 120 iterations (stopped: cost)", True),
    ("x_10 = 4.503e+04, pose 0x7f3a2b1c4d5e", False),  # names and addresses are not numbers
])
def test_the_rule_flags_rounding_dependent_text(text, bad):
    assert bool(problems_in(text)) is bad
