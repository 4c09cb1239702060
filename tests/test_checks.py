"""What every lab's checks must do, tested the same way for each lab.

For each lab the check map (which graded test cell runs which checks, on which of the
student's definitions) is read from its solution notebook, never typed again here. Then:

* every registered check, visible and hidden, is called by the notebook;
* the reference passes every check for 20 seeds, as in a notebook, and for 2 seeds through
  the grader's data-only bridge;
* every exercise has at least 3 known mistakes in ``tests/mutants/labNN.py``, and each fails
  a check of its exercise with a message that contains its phrase: on 2 seeds in the
  notebook, and at seed 0 through the bridge;
* the hidden checks alone, at the grading seed, catch each mistake too, or its catalogue
  says why they cannot.

What is particular to a lab (its oracles, closed forms, figures) stays in
``tests/test_checks_labNN.py``.
"""

from __future__ import annotations

import importlib
import re

import pytest

from rlcourse.checks import names, run_check
from tests.conftest import (
    LABS,
    cells_by_grade_id,
    check_args,
    check_calls,
    mutant_first_failure,
    mutant_namespace,
    mutants_of,
    solution_path,
    student_functions,
)

# The grading seed, and 19 seeds that no check's tolerance or threshold was tuned on (they
# were tuned on seeds 0-19).
SEEDS = (0, *range(20, 39))
BRIDGE_SEEDS = (0, 1)
# Seed 0 is the grading seed. The hidden checks alone get a run of their own (below).
MUTANT_RUNS = [(0, "direct"), (1, "direct"), (0, "bridge")]


def short(lab: str) -> str:
    return lab.split("_")[0]


def reference_namespace(lab: str) -> dict:
    return dict(vars(importlib.import_module(f"rlcourse.reference.{lab}")))


def every_check() -> list:
    return [pytest.param(lab, name, hidden, id=f"{name}-{'hidden' if hidden else 'visible'}")
            for lab in LABS for name in sorted(check_args(lab)) for hidden in (False, True)]


def every_check_and_seed() -> list:
    # One test per seed: a check that trains (lab03.vpg) takes seconds per seed, and xdist
    # spreads single seeds better than runs of 20.
    return [pytest.param(*p.values, seed, id=f"{p.id}-{seed}") for p in every_check()
            for seed in SEEDS]


def every_mutant() -> list:
    return [pytest.param(lab, i, seed, mode, id=f"{short(lab)}-{m.name}-{mode}-{seed}")
            for lab in LABS for i, m in enumerate(mutants_of(lab))
            for seed, mode in MUTANT_RUNS]


@pytest.mark.parametrize("lab", LABS)
def test_every_registered_check_is_called_by_the_notebook(lab):
    calls = [c for cell in check_calls(lab).values() for c in cell]
    assert names(short(lab)) == sorted({c.name for c in calls if not c.hidden})
    assert names(short(lab), hidden=True) == sorted({c.name for c in calls if c.hidden})


@pytest.mark.slow
@pytest.mark.parametrize(("lab", "name", "hidden", "seed"), every_check_and_seed())
def test_the_reference_passes_for_20_seeds(lab, name, hidden, seed):
    functions = student_functions(reference_namespace(lab), check_args(lab)[name], "direct")
    verdict = run_check(name, *functions, seed=seed, hidden=hidden)
    assert verdict.passed, f"seed {seed}: {verdict.message}"
    assert verdict.n_cases > 0


@pytest.mark.slow
@pytest.mark.parametrize(("lab", "name", "hidden"), every_check())
def test_the_reference_passes_through_the_bridge(lab, name, hidden):
    functions = student_functions(reference_namespace(lab), check_args(lab)[name], "bridge")
    for seed in BRIDGE_SEEDS:
        verdict = run_check(name, *functions, seed=seed, hidden=hidden)
        assert verdict.passed, f"seed {seed}: {verdict.message}"


@pytest.mark.parametrize("lab", LABS)
def test_every_exercise_has_at_least_three_mistakes(lab):
    cells = cells_by_grade_id(solution_path(lab))
    exercises = check_calls(lab)
    per_exercise = dict.fromkeys(exercises, 0)
    for mutant in mutants_of(lab):
        assert mutant.test_cell in exercises, \
            f"{mutant.name}: {mutant.test_cell!r} is not a graded test cell of {lab}"
        assert cells.get(mutant.cell, {}).get("metadata", {}).get("nbgrader", {}).get(
            "solution"), f"{mutant.name}: {mutant.cell!r} is not an answer cell of {lab}"
        per_exercise[mutant.test_cell] += 1
    thin = {cell: n for cell, n in per_exercise.items() if n < 3}
    assert not thin, f"exercises with fewer than 3 known mistakes: {thin}"


@pytest.mark.parametrize(("lab", "index", "seed", "mode"), every_mutant())
def test_each_mistake_fails_with_a_message_that_names_it(lab, index, seed, mode):
    mutant = mutants_of(lab)[index]
    verdict = mutant_first_failure(lab, mutant, seed, mode)
    assert verdict is not None, f"no check of {mutant.test_cell} caught: {mutant.name}"
    assert mutant.message in verdict.message, verdict.message
    assert re.fullmatch(rf"{re.escape(verdict.name)}/[a-z0-9_]+", verdict.mistake), \
        verdict.mistake


def every_mutant_once() -> list:
    return [pytest.param(lab, i, id=f"{short(lab)}-{m.name}")
            for lab in LABS for i, m in enumerate(mutants_of(lab))]


@pytest.mark.parametrize(("lab", "index"), every_mutant_once())
def test_the_hidden_checks_alone_catch_each_mistake(lab, index):
    """Grading runs the hidden checks after the visible ones pass, so a hidden check must catch
    mistakes by itself: here each mutant meets only its exercise's hidden checks, at the
    grading seed. A mistake they cannot catch says why in its catalogue (``hidden_misses``),
    and that note is tested too, so it goes once they do."""
    mutant = mutants_of(lab)[index]
    verdict = mutant_first_failure(lab, mutant, 0, only_hidden=True)
    if mutant.hidden_misses:
        assert verdict is None, (f"the catalogue says the hidden checks miss {mutant.name!r} "
                                 f"({mutant.hidden_misses}), but they catch it: "
                                 f"{verdict.message}. Remove the note")
    else:
        assert verdict is not None, \
            f"the hidden checks of {mutant.test_cell}, run alone, do not catch: {mutant.name}"


def mutants_only_hidden_cases_catch() -> list:
    return [pytest.param(lab, i, id=f"{short(lab)}-{m.name}")
            for lab in LABS for i, m in enumerate(mutants_of(lab)) if m.visible_passes]


@pytest.mark.parametrize("lab", LABS)
def test_every_lab_has_a_mistake_only_its_hidden_cases_catch(lab):
    # The README's promise, lab by lab: grading's hidden cases catch what the visible ones
    # let through. Each such mistake is tested below, both halves.
    assert any(m.visible_passes for m in mutants_of(lab)), \
        f"{lab} has no mutant marked visible_passes"


@pytest.mark.parametrize(("lab", "index"), mutants_only_hidden_cases_catch())
def test_a_mistake_that_passes_every_visible_check_fails_a_hidden_one(lab, index):
    from rlcourse.checks import run_check

    mutant = mutants_of(lab)[index]
    namespace = mutant_namespace(lab, mutant)
    for call in check_calls(lab)[mutant.test_cell]:
        if not call.hidden:
            functions = student_functions(namespace, check_args(lab)[call.name], "direct")
            for seed in (0, 1):
                verdict = run_check(call.name, *functions, seed=seed)
                assert verdict.passed, f"{mutant.name} fails visible {call.name}: {verdict.message}"
    verdict = mutant_first_failure(lab, mutant, 0, only_hidden=True)
    assert verdict is not None and mutant.message in verdict.message, verdict


@pytest.mark.parametrize("lab", LABS)
def test_a_mistake_gets_the_same_id_at_every_seed(lab):
    """The class report counts mistakes by id, so an id must not depend on the case's numbers.
    An id is ``unnamed`` only where the check did not recognize the answer."""
    changing, unnamed = {}, 0
    mutants = [m for m in mutants_of(lab) if m.cell != "vpg"]  # vpg's ids are written by hand
    for mutant in mutants:
        ids = {mutant_first_failure(lab, mutant, seed).mistake for seed in (0, 1, 2)}
        if len(ids) > 1:
            changing[mutant.name] = sorted(ids)
        unnamed += any(i.endswith("/unnamed") for i in ids)
    assert not changing, changing
    assert unnamed <= len(mutants) // 4, f"{unnamed} of {len(mutants)} mistakes are unnamed"
