"""The self-check under its first name: notebooks handed out earlier call ``checks.check(...)``.

The grader still grades those notebooks; everything else lives in :mod:`posegraph_lesson.exercises`.
"""

from .catalogue import check

__all__ = ["check"]
