"""What a student imports: the exercises, their tasks and judges, and the notebooks' self-check ``check()``.

Layout (one role per module)::

    judging        Exercise, Task, Manual, Case, Line, TaskResult; running a function on the cases, evaluate()
    comparisons    the verdicts judges share: shapes, closeness, counts of failed cases
    case_inputs    what cases are built from: random poses and matrices, reweighted graphs, reference H, g
    hints          the classic mistakes a judge recognises and names
    exNN_<name>    one exercise: its cases, judges and ``EXERCISE`` (points of tasks and questions)
    catalogue      EXERCISES found by module name; check() / run_check() for the notebooks
    checks         the self-check under its first name (``checks.check(...)`` in notebooks handed out earlier)

Adding an exercise is one module ``exNN_<name>.py`` here plus ``solutions/exNN_<name>.ipynb``;
``make exercises`` writes the student version and the points. The generator and the grader are in
:mod:`posegraph_lesson.grading` (the ``grader`` extra); the self-check needs only the runtime dependencies.
"""

from .catalogue import CATALOGUE, EXERCISES, check, get_exercise, get_task, max_points, run_check
from .judging import Case, Exercise, Line, Manual, Task, TaskResult, evaluate

__all__ = [
    "CATALOGUE",
    "EXERCISES",
    "Case",
    "Exercise",
    "Line",
    "Manual",
    "Task",
    "TaskResult",
    "check",
    "evaluate",
    "get_exercise",
    "get_task",
    "max_points",
    "run_check",
]
