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

import json
import re
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Alternative", "reference_bodies"]

_SOLUTIONS = Path(__file__).resolve().parents[2] / "solutions"


def reference_bodies(lab: str) -> dict[str, list[str]]:
    """``{grade_id: [each block between the solution markers, in order]}`` of a lab's answer
    cells, read from its solution notebook, so that a catalogue edits the reference's own
    text without copying it. A block runs from the line after ``### BEGIN SOLUTION`` to the
    line before ``### END SOLUTION``, each line with its indentation and newline."""
    notebook = json.loads((_SOLUTIONS / lab / f"{lab}.ipynb").read_text(encoding="utf-8"))
    bodies = {}
    for cell in notebook["cells"]:
        nbgrader = cell.get("metadata", {}).get("nbgrader", {})
        if nbgrader.get("solution") and cell["cell_type"] == "code":
            source = "".join(cell["source"])
            bodies[nbgrader["grade_id"]] = re.findall(
                r"### BEGIN SOLUTION\n(.*?)^[ \t]*### END SOLUTION", source, flags=re.S | re.M)
    return bodies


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
