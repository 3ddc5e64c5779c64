"""The instructor's command: ``python -m posegraph_lesson grade SUBMISSIONS --out grades.csv``.

Options (defined with the other commands in :mod:`posegraph_lesson.cli`): ``--timeout`` seconds per
submission, ``--memory`` MiB per kernel, ``--jobs`` submissions in parallel, ``--require-sandbox`` to
refuse grading where the kernels cannot be confined with Landlock, ``--scheduler`` to grade on a Dask
cluster (:mod:`posegraph_lesson.grading.cluster`). Ctrl-C stops a run; the rows of the submissions
that finished are in the CSV.
"""

from __future__ import annotations

import sys
from typing import Any

from .grader import GradeOptions, grade_folder
from .report import Graded
from .results import feedback_dir


def _on_cluster(args: Any) -> list[Graded]:
    try:
        from .cluster import grade_on_cluster
    except ImportError as exc:
        raise ValueError(f"--scheduler needs Dask ({exc}): pip install 'posegraph_lesson[cluster]'") from exc
    options = GradeOptions(timeout=float(args.timeout), memory_mib=float(args.memory))
    return grade_on_cluster(args.submissions, args.out, args.scheduler, options=options, progress=True,
                            require_sandbox=bool(getattr(args, "require_sandbox", False)))


def main_grade(args: Any) -> int:
    """Run the ``grade`` command on parsed arguments; the exit status (2 for a usage error, 130 on Ctrl-C)."""
    try:
        if getattr(args, "scheduler", None):
            results = _on_cluster(args)
        else:
            results = grade_folder(args.submissions, args.out, timeout=float(args.timeout),
                                   memory_mib=float(args.memory), jobs=int(args.jobs), progress=True,
                                   require_sandbox=bool(getattr(args, "require_sandbox", False)))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: the submissions that finished are in {args.out} (feedback in "
              f"{feedback_dir(args.out)}/)", file=sys.stderr)
        return 130
    print(f"graded {len(results)} submissions -> {args.out} (feedback in {feedback_dir(args.out)}/)")
    return 0
