"""Shared fixtures: the real maps are read from POSEGRAPH_LESSON_DATA (the Makefile sets it)."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")

DATA = os.environ.get("POSEGRAPH_LESSON_DATA")
HAVE_DATA = bool(DATA) and Path(DATA, "m3500.g2o").is_file()
needs_data = pytest.mark.skipif(not HAVE_DATA, reason="real maps need POSEGRAPH_LESSON_DATA (make test sets it)")
