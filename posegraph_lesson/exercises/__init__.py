"""The course's exercises: their tasks and judges, the notebooks' self-check, the grader, the generator.

Layout (one role per module)::

    judging        Exercise, Task, Manual, Case, Line, TaskResult; helpers the judges share
    exNN_<name>    one exercise: its cases, judges and ``EXERCISE`` (points of tasks and questions)
    catalogue      EXERCISES found by module name; check() / run_check() for the notebooks
    generator      solutions/ -> exercises/ (stubs, answer cells, points written from the table)
    nbgrader_stubs nbgrader's generate_assignment with the same stubs (needs nbgrader)
    sandbox        the kernel's confinement: resource limits, Landlock, the process guard
    kernel         a confined IPython kernel driven over ZMQ; its fork server
    submissions    which files, which exercise, which cells
    report         the CSV and the feedback files
    grader         grading one submission and a folder (tripwires on the references, judging out of the kernel's reach)
    cli            ``python -m posegraph_lesson grade``

Adding an exercise is one module ``exNN_<name>.py`` here plus ``solutions/exNN_<name>.ipynb``;
``make exercises`` writes the student version and the points.

The grader and the generator need the ``grader`` extra (``jupyter_client``, ``nbformat``); the
notebooks' self-check needs only the runtime dependencies.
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
