"""The grader under its first name; everything lives in :mod:`posegraph_lesson.exercises`."""

from .exercises.cli import main_grade
from .exercises.grader import grade_folder, grade_notebook
from .exercises.kernel import Kernel, Zygote
from .exercises.report import GradeResult
from .exercises.results import feedback_dir, feedback_relpath
from .exercises.submissions import find_submissions, identify, student_cells

__all__ = [
    "GradeResult",
    "Kernel",
    "Zygote",
    "feedback_dir",
    "feedback_relpath",
    "find_submissions",
    "grade_folder",
    "grade_notebook",
    "identify",
    "main_grade",
    "student_cells",
]
