"""Catalogues of correct solutions written differently from the reference, one module per lab
(``labNN.py``, a list ``ALTERNATIVES``).

An alternative edits one solution cell, as a mutant does (``tests/mutants``), but into another
*correct* answer: a plain loop where the reference is vectorized, float32 where it uses
float64, another valid formulation. It must keep full marks: every check of every graded test
cell that reaches the edited cell passes, visible and hidden, on seeds 0 to 2 in the notebook
and at seed 0 through the grader's bridge (``tests/test_alternatives.py``). A check that
rejects one is wrong, not the alternative.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Alternative"]


@dataclass(frozen=True)
class Alternative:
    """A correct version of one answer cell, written differently from the reference.

    Attributes:
        name: how it differs ("a Python loop over states", "float32 throughout").
        cell: the ``grade_id`` of the solution cell edited.
        edits: ``(old, new)`` replacements; each ``old`` must occur once in the reference cell.
    """

    name: str
    cell: str
    edits: tuple[tuple[str, str], ...]
