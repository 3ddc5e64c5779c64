"""nbgrader's ``generate_assignment`` with this course's stubs (needs nbgrader, in the ``dev`` extra).

nbgrader's own ``ClearSolutions`` replaces every ``### BEGIN SOLUTION`` ... ``### END SOLUTION`` block by
one fixed stub (``raise NotImplementedError()``); this course writes a well-shaped placeholder per block
(``### STUB:`` lines) so that an untouched exercise runs top to bottom.
:class:`ClearSolutionsWithStubs` applies the course's own rule
(:func:`posegraph_lesson.grading.generator.strip_source`), so nbgrader's release equals
``exercises/``. In a course's ``nbgrader_config.py``::

    from posegraph_lesson.grading.nbgrader_stubs import generate_assignment_preprocessors
    c = get_config()
    c.GenerateAssignment.preprocessors = generate_assignment_preprocessors()
"""

from __future__ import annotations

from nbformat import NotebookNode
from nbgrader.converters import GenerateAssignment
from nbgrader.preprocessors import ClearSolutions

from .generator import BEGIN, strip_source


class ClearSolutionsWithStubs(ClearSolutions):
    """``ClearSolutions`` that puts each solution block's ``### STUB:`` lines in its place."""

    def _replace_solution_region(self, cell: NotebookNode, language: str) -> bool:
        if cell.cell_type != "code" or BEGIN not in cell.source:
            return super()._replace_solution_region(cell, language)
        cell.source = strip_source(cell.source, f"cell {cell.get('id', '?')}")
        return True


def generate_assignment_preprocessors() -> list[type]:
    """nbgrader's ``GenerateAssignment.preprocessors`` with ``ClearSolutions`` replaced by ours."""
    default = GenerateAssignment.class_traits()["preprocessors"].default()
    return [ClearSolutionsWithStubs if p is ClearSolutions else p for p in default]
