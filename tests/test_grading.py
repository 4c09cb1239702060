"""Grading through nbgrader itself: the solution scores full marks, the released lab scores 0
on every graded test, and each mutant in the catalogue loses the points of its exercise."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.conftest import (
    BIN,
    LABS,
    REPO,
    cell_source,
    lab_path,
    load_notebook,
    mutants_of,
    mutate,
    shared_once,
    solution_path,
    total_points,
)

pytestmark = pytest.mark.slow


def nbgrader(*args, env, timeout=3000):
    result = subprocess.run([str(BIN / "nbgrader"), *args], cwd=REPO / "autograder", env=env,
                            capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    return result


def mutant_notebook(lab: str, *mutants) -> dict:
    """The solution notebook with each mutant's edits applied to its answer cell."""
    nb = load_notebook(solution_path(lab))
    cells = {cell.get("metadata", {}).get("nbgrader", {}).get("grade_id"): cell
             for cell in nb["cells"]}
    for mutant in mutants:
        assert mutant.cell in cells, f"no cell {mutant.cell}"
        cell = cells[mutant.cell]
        cell["source"] = mutate(cell_source(cell), mutant.edits)
    return nb


def mutant_rounds(lab: str) -> list[list[int]]:
    """Which mutants share a graded notebook: ``[[index, ...], ...]``.

    A lab whose catalogue declares ``DEPENDS`` (graded cell -> the answer cells its checks
    run) has its mutants packed into as few notebooks as possible, with two rules: no two
    mutants of one graded cell share a notebook, and no mutant shares one with a mutant of a
    cell its checks depend on. Each mutant's own cell then loses its points only through its
    own mistake. Other labs grade one notebook per mutant.
    """
    import importlib

    catalogue = importlib.import_module(f"tests.mutants.{lab.split('_')[0]}")
    mutants = catalogue.MUTANTS
    depends = getattr(catalogue, "DEPENDS", None)
    if depends is None:
        return [[i] for i in range(len(mutants))]
    own = {}
    for m in mutants:
        own.setdefault(m.test_cell, set()).add(m.cell)
    needs = {cell: own[cell] | set(depends.get(cell, ())) for cell in own}
    rounds: list[list[int]] = []
    for i, mutant in enumerate(mutants):
        for members in rounds:
            others = [mutants[j] for j in members]
            if all(o.test_cell != mutant.test_cell and o.cell not in needs[mutant.test_cell]
                   and mutant.cell not in needs[o.test_cell] for o in others):
                members.append(i)
                break
        else:
            rounds.append([i])
    return rounds


_GRADED: dict[str, dict] = {}


# One xdist worker per lab: each lab is graded once, on the worker that runs its tests. The
# group mark must sit on each test's parameters: pytest-xdist ignores marks on a fixture's
# params, and then both workers grade every lab.
PER_LAB = pytest.mark.parametrize(
    "graded", [pytest.param(lab, marks=pytest.mark.xdist_group(f"nbgrader-{lab}"))
               for lab in LABS], indirect=True)


@pytest.fixture
def graded(request, tmp_path_factory):
    """A copy of the course, with one lab's submissions graded by `nbgrader autograde`.

    Graded once per lab and reused by every test of that lab.
    """
    lab = request.param
    if lab not in _GRADED:
        data = shared_once(tmp_path_factory, f"nbgrader-{lab}", lambda root: grade_lab(lab, root))
        data["root"] = Path(data["root"])
        data["where"] = {int(i): name for i, name in data["where"].items()}
        data["scores"] = {student: {cell: tuple(v) for cell, v in cells.items()}
                          for student, cells in data["scores"].items()}
        _GRADED[lab] = data
    return _GRADED[lab]


def grade_lab(lab: str, root) -> dict:
    LAB = lab  # noqa: N806
    shutil.copytree(REPO / "solutions", root / "solutions")
    submissions = {"reference": load_notebook(solution_path(LAB)),
                   "blank": load_notebook(lab_path(LAB))}
    mutants = mutants_of(lab)
    rounds = mutant_rounds(lab)
    where = {}
    for k, members in enumerate(rounds):
        submissions[f"mutants-{k:02d}"] = mutant_notebook(lab, *(mutants[i] for i in members))
        where.update({i: f"mutants-{k:02d}" for i in members})
    for student, nb in submissions.items():
        folder = root / "submitted" / student / LAB
        folder.mkdir(parents=True)
        (folder / f"{LAB}.ipynb").write_text(json.dumps(nb, indent=1))
    env = {**os.environ, "RLCOURSE_COURSE_ROOT": str(root), "RLCOURSE_FAST": "1",
           "RLCOURSE_GRADEBOOK": f"sqlite:///{root / 'gradebook.db'}",
           "RLCOURSE_HIDDEN_CHECKS": str(REPO / "autograder" / "hidden_checks"),
           "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}"}
    nbgrader("generate_assignment", LAB, "--force", env=env)
    nbgrader("autograde", LAB, "--create", "--force", env=env)
    nbgrader("export", f"--to={root / 'grades.csv'}", env=env)

    from nbgrader.api import Gradebook

    scores = {}
    with Gradebook(f"sqlite:///{root / 'gradebook.db'}") as gradebook:
        for student in submissions:
            notebook = gradebook.find_submission_notebook(LAB, LAB, student)
            scores[student] = {g.name: (g.score, g.max_score) for g in notebook.grades}
    return {"lab": lab, "root": str(root), "scores": scores, "where": where, "rounds": rounds}


@PER_LAB
def test_the_solution_scores_full_marks(graded):
    scores = graded["scores"]["reference"]
    assert scores, "no graded cells"
    for cell, (score, max_score) in scores.items():
        assert score == max_score > 0, f"{cell}: {score}/{max_score}"
    assert sum(s for s, _ in scores.values()) == total_points(graded["lab"])


@PER_LAB
def test_the_released_lab_fails_every_graded_test(graded):
    for cell, (score, max_score) in graded["scores"]["blank"].items():
        assert score == 0 and max_score > 0, f"{cell}: {score}/{max_score}"


@PER_LAB
def test_each_mutant_loses_the_points_of_its_exercise(graded):
    lost = []
    for index, mutant in enumerate(mutants_of(graded["lab"])):
        scores = graded["scores"][graded["where"][index]]
        score, max_score = scores[mutant.test_cell]
        if not score == 0 < max_score:
            lost.append(f"{mutant.name}: {mutant.test_cell} scored {score}/{max_score}")
    assert not lost, lost
    assert len(mutants_of(graded["lab"])) >= 3


def test_mutants_that_share_a_notebook_never_touch_each_others_exercise():
    import importlib

    for lab in LABS:
        mutants = mutants_of(lab)
        rounds = mutant_rounds(lab)
        assert sorted(i for members in rounds for i in members) == list(range(len(mutants)))
        depends = getattr(importlib.import_module(f"tests.mutants.{lab.split('_')[0]}"),
                          "DEPENDS", {})
        for members in rounds:
            cells = [mutants[i].test_cell for i in members]
            assert len(set(cells)) == len(cells), (lab, cells)
            for i in members:
                for j in members:
                    if i != j:
                        assert mutants[j].cell not in depends.get(mutants[i].test_cell, ()), \
                            (lab, mutants[i].name, mutants[j].name)


@PER_LAB
def test_the_export_csv_holds_every_student(graded):
    import csv

    with open(graded["root"] / "grades.csv") as f:
        rows = {row["student_id"]: row for row in csv.DictReader(f)}
    full = total_points(graded["lab"])
    assert float(rows["reference"]["score"]) == float(rows["reference"]["max_score"]) == full
    assert float(rows["blank"]["score"]) == 0
    assert len(rows) == 2 + len(graded["rounds"])


@PER_LAB
def test_autograded_notebooks_keep_the_nbgrader_metadata(graded):
    lab = graded["lab"]
    path = graded["root"] / "autograded" / "reference" / lab / f"{lab}.ipynb"
    cells = [c for c in load_notebook(path)["cells"] if "nbgrader" in c["metadata"]]
    graded_ids = {c["metadata"]["nbgrader"]["grade_id"] for c in cells
                  if c["metadata"]["nbgrader"].get("grade")}
    assert graded_ids == {m.test_cell for m in mutants_of(lab)}, "a graded cell has no mutant"
    hidden = [c for c in cells if "BEGIN HIDDEN TESTS" in cell_source(c)]
    assert hidden, "the hidden tests were not put back for grading"
    for cell in hidden:
        text = "".join("".join(o.get("text", "")) for o in cell["outputs"])
        assert "(hidden)" in text, "the hidden checks did not run"
