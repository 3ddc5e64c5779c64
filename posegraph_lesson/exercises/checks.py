"""The exercises' self-check under its first name: notebooks handed out earlier call ``checks.check(...)``.

Everything lives in :mod:`posegraph_lesson.exercises`; this module only re-exports it.
"""

from ..core.synthetic import random_graph
from .catalogue import EXERCISES, check, default_seed, get_task, max_points, run_check
from .judging import RUNNER_SRC, Case, Line, Output, Task, TaskResult, evaluate, run_cases

__all__ = [
    "EXERCISES",
    "RUNNER_SRC",
    "Case",
    "Line",
    "Output",
    "Task",
    "TaskResult",
    "check",
    "default_seed",
    "evaluate",
    "get_task",
    "max_points",
    "random_graph",
    "run_cases",
    "run_check",
]
