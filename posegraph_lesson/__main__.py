"""``python -m posegraph_lesson``: see :mod:`posegraph_lesson.cli`."""

from .cli import main

raise SystemExit(main())
