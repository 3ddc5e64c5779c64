"""The instructor's command: ``python -m posegraph_lesson grade SUBMISSIONS --out grades.csv``.

Options (defined with the other commands in :mod:`posegraph_lesson.cli`): ``--timeout`` seconds per
submission, ``--memory`` MiB per kernel, ``--jobs`` submissions in parallel, ``--require-sandbox`` to
refuse grading where the kernels cannot be confined with Landlock.
"""

from __future__ import annotations

import sys
from typing import Any

from .grader import grade_folder
from .report import feedback_dir


def main_grade(args: Any) -> int:
    """Run the ``grade`` command on parsed arguments; the exit status (2 for a usage error)."""
    try:
        results = grade_folder(args.submissions, args.out, timeout=float(args.timeout),
                               memory_mib=float(args.memory), jobs=int(args.jobs), progress=True,
                               require_sandbox=bool(getattr(args, "require_sandbox", False)))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"graded {len(results)} submissions -> {args.out} (feedback in {feedback_dir(args.out)}/)")
    return 0
