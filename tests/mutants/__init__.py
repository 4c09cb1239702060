"""Catalogues of common mistakes, one module per lab (``labNN.py``, a list ``MUTANTS``)."""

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
        checks: the check names (``labNN.x``) of the exercise, with the names of the student's
            definitions they take.
        message: a phrase the failing check's message must contain.
        test_cell: the ``grade_id`` of the graded test cell that must lose its points.
    """

    name: str
    cell: str
    edits: tuple[tuple[str, str], ...]
    checks: tuple[tuple[str, tuple[str, ...]], ...]
    message: str
    test_cell: str
