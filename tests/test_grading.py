"""Grading through nbgrader itself: the solution scores full marks, the released lab scores 0
on every graded test, and each mutant in the catalogue loses the points of its exercise."""

from __future__ import annotations

import json
import os
import shutil
import subprocess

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
    solution_path,
    total_points,
)

pytestmark = pytest.mark.slow


def nbgrader(*args, env, timeout=3000):
    result = subprocess.run([str(BIN / "nbgrader"), *args], cwd=REPO / "autograder", env=env,
                            capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    return result


def mutant_notebook(lab: str, mutant) -> dict:
    nb = load_notebook(solution_path(lab))
    for cell in nb["cells"]:
        if cell.get("metadata", {}).get("nbgrader", {}).get("grade_id") == mutant.cell:
            cell["source"] = mutate(cell_source(cell), mutant.edits)
            return nb
    raise AssertionError(f"no cell {mutant.cell}")


_GRADED: dict[str, dict] = {}


# One xdist worker per lab: each lab is graded once, on the worker that runs its tests.
@pytest.fixture(params=[pytest.param(lab, marks=pytest.mark.xdist_group(f"nbgrader-{lab}"))
                        for lab in LABS])
def graded(request, tmp_path_factory):
    """A copy of the course, with one lab's submissions graded by `nbgrader autograde`.

    Graded once per lab and reused by every test of that lab.
    """
    lab = request.param
    if lab not in _GRADED:
        _GRADED[lab] = grade_lab(lab, tmp_path_factory.mktemp(f"course-{lab}"))
    return _GRADED[lab]


def grade_lab(lab: str, root) -> dict:
    LAB = lab  # noqa: N806
    shutil.copytree(REPO / "solutions", root / "solutions")
    submissions = {"reference": load_notebook(solution_path(LAB)),
                   "blank": load_notebook(lab_path(LAB))}
    for i, mutant in enumerate(mutants_of(lab)):
        submissions[f"mutant-{i:02d}"] = mutant_notebook(lab, mutant)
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
    return {"lab": lab, "root": root, "scores": scores}


def test_the_solution_scores_full_marks(graded):
    scores = graded["scores"]["reference"]
    assert scores, "no graded cells"
    for cell, (score, max_score) in scores.items():
        assert score == max_score > 0, f"{cell}: {score}/{max_score}"
    assert sum(s for s, _ in scores.values()) == total_points(graded["lab"])


def test_the_released_lab_fails_every_graded_test(graded):
    for cell, (score, max_score) in graded["scores"]["blank"].items():
        assert score == 0 and max_score > 0, f"{cell}: {score}/{max_score}"


def test_each_mutant_loses_the_points_of_its_exercise(graded):
    lost = []
    for index, mutant in enumerate(mutants_of(graded["lab"])):
        scores = graded["scores"][f"mutant-{index:02d}"]
        score, max_score = scores[mutant.test_cell]
        if not score == 0 < max_score:
            lost.append(f"{mutant.name}: {mutant.test_cell} scored {score}/{max_score}")
    assert not lost, lost
    assert len(mutants_of(graded["lab"])) >= 3



def test_the_export_csv_holds_every_student(graded):
    import csv

    with open(graded["root"] / "grades.csv") as f:
        rows = {row["student_id"]: row for row in csv.DictReader(f)}
    full = total_points(graded["lab"])
    assert float(rows["reference"]["score"]) == float(rows["reference"]["max_score"]) == full
    assert float(rows["blank"]["score"]) == 0
    assert len(rows) == 2 + len(mutants_of(graded["lab"]))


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
