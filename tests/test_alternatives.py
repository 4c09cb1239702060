"""Correct solutions written differently from the reference keep full marks.

Each alternative in ``tests/alternatives/labNN.py`` replaces one answer cell. The graded test
cell whose checks take its functions must pass all its checks, visible and hidden: on seeds 0
to 2 as in a notebook, and at seed 0 through the grader's data-only bridge. Every other graded
cell that reaches the edited cell (read from the solution notebook,
``tests.conftest.exercise_cells``: a later exercise that calls it) must pass too, at seed 0 in
the notebook. Every answer cell has at least two alternatives.
"""

from __future__ import annotations

import ast
import importlib

import pytest

from rlcourse.checks import run_check
from tests.conftest import (
    LABS,
    cell_source,
    cells_by_grade_id,
    check_args,
    check_calls,
    exercise_cells,
    mutant_namespace,
    solution_path,
    student_functions,
)

RUNS = [(0, "direct"), (1, "direct"), (2, "direct"), (0, "bridge")]


def alternatives_of(lab: str) -> list:
    try:
        module = importlib.import_module(f"tests.alternatives.{lab.split('_')[0]}")
    except ModuleNotFoundError:
        return []
    return module.ALTERNATIVES


def graded_cells_reaching(lab: str, cell: str, own_only: bool = False) -> list[str]:
    """The graded cells whose checks reach answer cell ``cell``; with ``own_only``, those whose
    checks take a function ``cell`` defines (its own exercise)."""
    if not own_only:
        return [test_cell for test_cell, reach in exercise_cells(lab).items() if cell in reach]
    source = cell_source(cells_by_grade_id(solution_path(lab))[cell])
    defined = {n.name for n in ast.parse(source).body
               if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    args = check_args(lab)
    return [test_cell for test_cell, calls in check_calls(lab).items()
            if any(set(args[c.name]) & defined for c in calls)]


def every_alternative() -> list:
    return [pytest.param(lab, i, seed, mode, id=f"{lab.split('_')[0]}-{alt.name}-{mode}-{seed}")
            for lab in LABS for i, alt in enumerate(alternatives_of(lab))
            for seed, mode in RUNS]


@pytest.mark.parametrize(("lab", "index", "seed", "mode"), every_alternative())
def test_a_correct_alternative_keeps_full_marks(lab, index, seed, mode):
    alternative = alternatives_of(lab)[index]
    namespace = mutant_namespace(lab, alternative)
    args = check_args(lab)
    graded = graded_cells_reaching(lab, alternative.cell, own_only=(seed, mode) != (0, "direct"))
    assert graded, f"no graded cell reaches {alternative.cell}"
    failed = []
    for test_cell in graded:
        for c in check_calls(lab)[test_cell]:
            verdict = run_check(c.name, *student_functions(namespace, args[c.name], mode),
                                seed=seed, hidden=c.hidden)
            if not verdict.passed:
                failed.append(f"{test_cell} / {c.name}{' (hidden)' if c.hidden else ''}: "
                              f"{verdict.message}")
    assert not failed, failed


@pytest.mark.parametrize("lab", LABS)
def test_every_exercise_has_two_alternatives(lab):
    """Each answer cell a graded test cell reaches has at least two alternatives."""
    answered = set().union(*exercise_cells(lab).values())
    counts = {cell: 0 for cell in answered}
    for alternative in alternatives_of(lab):
        assert alternative.cell in counts, f"{alternative.name}: no graded cell reaches " \
                                           f"{alternative.cell}"
        counts[alternative.cell] += 1
    thin = {cell: n for cell, n in counts.items() if n < 2}
    assert not thin, f"answer cells with fewer than 2 alternatives in {lab}: {thin}"
