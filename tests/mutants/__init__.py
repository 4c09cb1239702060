"""Catalogues of common mistakes, one module per lab (``labNN.py``, a list ``MUTANTS``).

A mutant names the solution cell it edits (its nbgrader ``grade_id``), the exact text it
replaces, the graded test cell of its exercise, and a phrase the failure message must
contain, so a student who makes that mistake is told what it is. The checks it must fail
are the ones that test cell calls in the solution notebook. ``tests/test_checks.py`` runs
them on each mutant, directly and through the grader's bridge; ``tests/test_grading.py``
grades each one with ``rlcourse-grade``.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Mutant"]


@dataclass(frozen=True)
class Mutant:
    """A known-wrong version of one exercise.

    Attributes:
        name: what the mistake is.
        cell: the ``grade_id`` of the solution cell edited.
        edits: ``(old, new)`` replacements; each ``old`` must occur in the reference cell.
        message: a phrase the failing check's message must contain.
        test_cell: the ``grade_id`` of the graded test cell (the exercise) that must lose its
            points. The checks it runs, and the student's definitions each takes, are read
            from that cell of the solution notebook.
        hidden_misses: empty when the exercise's hidden checks, run alone, catch the mistake
            too (the usual case, tested); otherwise why they cannot, which is tested as well,
            so that the note goes once they do.
        visible_passes: the mistake passes every visible check and only the hidden cases
            catch it (tested both ways): the reason grading runs hidden cases at all.
    """

    name: str
    cell: str
    edits: tuple[tuple[str, str], ...]
    message: str
    test_cell: str
    hidden_misses: str = ""
    visible_passes: bool = False
