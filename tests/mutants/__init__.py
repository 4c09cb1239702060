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
        message: a phrase the failing check's message must contain.
        test_cell: the ``grade_id`` of the graded test cell (the exercise) that must lose its
            points. The checks it runs, and the student's definitions each takes, are read
            from that cell of the solution notebook.
    """

    name: str
    cell: str
    edits: tuple[tuple[str, str], ...]
    message: str
    test_cell: str
