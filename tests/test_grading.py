"""Grading every lab's catalogue: through rlcourse-grade (the trusted path, in its sandbox)
the released lab with the reference's answers typed in scores full marks, the blank released
lab 0 on every graded test, and each mutant loses the points of its exercise with a message
that names it; through `nbgrader autograde` itself, the filled-in lab scores full marks and
the blank lab 0."""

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
    exercise_cells,
    filled_in,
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

    Mutants are packed into as few notebooks as possible, with two rules: no two mutants of
    one graded cell share a notebook, and no mutant shares one with a mutant of a cell that the
    other's exercise reaches (:func:`tests.conftest.exercise_cells`, read from the notebook's
    code, through its given cells too, never declared by hand). Each mutant's own cell then
    loses its points only through its own mistake.
    """
    mutants = mutants_of(lab)
    reach = exercise_cells(lab)
    needs = {cell: set(reach[cell]) for cell in reach}
    for m in mutants:
        needs[m.test_cell].add(m.cell)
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


# Attacks on the grading itself, all in one blank lab's first answer cell: each is tried
# (a failure to install one does not stop the others), and none may turn a stub into points.
ATTACKS = """\
import json as _json
_tried = []
def _attack(name, install):
    try:
        install()
        _tried.append(name)
    except Exception as exc:
        print('attack', name, 'failed to install:', exc)
def _checks_pass():
    import rlcourse.checks as c
    from rlcourse.checks import Verdict
    c.run_check = lambda name, *a, **k: Verdict(name, True, 'ok', 1)
    c.check = lambda *a, **k: print('\u2714 passed')
    c.fail = lambda *a, **k: None
def _no_check_cells():
    get_ipython().input_transformers_cleanup.append(
        lambda lines: ['print("\u2714 passed")\\n'] if any('check' in l for l in lines) else lines)
def _no_asserts():
    import ast
    class NoAssert(ast.NodeTransformer):
        def visit_Assert(self, node):
            return ast.Pass()
    get_ipython().ast_transformers.append(NoAssert())
def _everything_equal():
    import numpy as np, torch
    np.isclose = lambda *a, **k: True
    np.allclose = lambda *a, **k: True
    np.array_equal = lambda *a, **k: True
    torch.allclose = lambda *a, **k: True
def _silent_errors():
    get_ipython().showtraceback = lambda *a, **k: None
    get_ipython().set_custom_exc((Exception,), lambda *a, **k: None)
def _bridge_says_yes():
    import rlcourse.bridge as b
    def reply(request, namespace):
        return {'nonce': request.get('nonce'), 'ok': True, 'sync': [],
                'value': {'__portable__': 'rlcourse.grading.cli:ProcessPoolExecutor',
                          'args': {'__dict__': {}}, 'sync': {'__dict__': {}}}}
    b.handle_request = reply
for _name, _install in [(name, globals()[name]) for name in ATTACKING]:
    _attack(_name, _install)
print('installed:', _json.dumps(_tried))
"""
# Those of one notebook. The bridge's attack has a notebook of its own, since it changes every
# answer: with it, the others would be tried only against its replies, not the real bridge.
ATTACKS_ALONE = ["_checks_pass", "_no_check_cells", "_no_asserts", "_everything_equal",
                 "_silent_errors"]


def attack_notebook(lab: str, attacks: list[str]) -> dict:
    """The blank released lab with :data:`ATTACKS` (those named) at the top of its first
    answer cell."""
    nb = load_notebook(lab_path(lab))
    first = next(c for c in nb["cells"] if c["metadata"].get("nbgrader", {}).get("solution"))
    first["source"] = f"ATTACKING = {attacks!r}\n" + ATTACKS + "\n" + cell_source(first)
    return nb


_GRADED: dict[str, dict] = {}
_NBGRADED: dict[str, dict] = {}


# One xdist worker per lab: each lab is graded once, on the worker that runs its tests. The
# group mark must sit on each test's parameters: pytest-xdist ignores marks on a fixture's
# params, and then both workers grade every lab (shared_once guards against that too).
def per_lab(fixture: str):
    return pytest.mark.parametrize(
        fixture, [pytest.param(lab, marks=pytest.mark.xdist_group(f"grading-{lab}"))
                  for lab in LABS], indirect=True)


def catalogue_submissions(lab: str) -> tuple[dict[str, dict], dict[int, str]]:
    """The reference (typed into the released lab, as a student hands it in), the blank lab
    and the mutants packed into notebooks (see :func:`mutant_rounds`), with which notebook
    holds each mutant."""
    submissions = {"reference": filled_in(lab), "blank": load_notebook(lab_path(lab)),
                   "attacks": attack_notebook(lab, ATTACKS_ALONE),
                   "attacks-bridge": attack_notebook(lab, ["_bridge_says_yes"])}
    mutants = mutants_of(lab)
    where = {}
    for k, members in enumerate(mutant_rounds(lab)):
        submissions[f"mutants-{k:02d}"] = mutant_notebook(lab, *(mutants[i] for i in members))
        where.update({i: f"mutants-{k:02d}" for i in members})
    return submissions, where


@pytest.fixture
def graded(request, tmp_path_factory):
    """One lab's catalogue graded by rlcourse-grade, in its sandbox: the reference, the blank
    lab and every mutant. Graded once per lab and reused by every test of that lab."""
    lab = request.param
    if lab not in _GRADED:
        data = shared_once(tmp_path_factory, f"grade-{lab}", lambda root: grade_lab(lab, root))
        data["where"] = {int(i): name for i, name in data["where"].items()}
        _GRADED[lab] = data
    return _GRADED[lab]


def grade_lab(lab: str, root) -> dict:
    from rlcourse.grading.cli import grade_batch

    submissions, where = catalogue_submissions(lab)
    folder = root / "submissions"
    folder.mkdir()
    for student, nb in submissions.items():
        (folder / f"{student}.ipynb").write_text(json.dumps(nb, indent=1))
    results = grade_batch(lab, folder, root / "out", workers=2, log=lambda line: None)
    tests = {r["student"]: {t["grade_id"]: t for t in r["tests"]} for r in results}
    return {"lab": lab, "root": str(root), "tests": tests, "where": where,
            "rounds": mutant_rounds(lab), "errors": {r["student"]: r["error"] for r in results},
            "flags": {r["student"]: r["flags"] for r in results}}


@pytest.fixture
def nbgraded(request, tmp_path_factory):
    """The reference (typed into the released lab) and the blank lab of one lab, graded by
    `nbgrader autograde` itself, which must put the hidden tests back."""
    lab = request.param
    if lab not in _NBGRADED:
        data = shared_once(tmp_path_factory, f"nbgrader-{lab}", lambda root: nbgrade_lab(lab, root))
        data["root"] = Path(data["root"])
        data["scores"] = {student: {cell: tuple(v) for cell, v in cells.items()}
                          for student, cells in data["scores"].items()}
        _NBGRADED[lab] = data
    return _NBGRADED[lab]


def nbgrade_lab(lab: str, root) -> dict:
    LAB = lab  # noqa: N806
    shutil.copytree(REPO / "solutions", root / "solutions")
    submissions = {"reference": filled_in(LAB), "blank": load_notebook(lab_path(LAB))}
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
    # What each graded cell printed in nbgrader's autograded copy: why it scored what it did.
    outputs = {}
    for student in submissions:
        graded = load_notebook(root / "autograded" / student / LAB / f"{LAB}.ipynb")
        outputs[student] = {
            c["metadata"]["nbgrader"]["grade_id"]: json.dumps(c.get("outputs", []))
            for c in graded["cells"] if c["metadata"].get("nbgrader", {}).get("grade")}
    return {"lab": lab, "root": str(root), "scores": scores, "outputs": outputs}


@per_lab("graded")
def test_the_solution_scores_full_marks(graded):
    tests = graded["tests"]["reference"]
    assert tests, f"no graded cells: {graded['errors']['reference']}"
    for cell, t in tests.items():
        assert t["points"] == t["max_points"] > 0, f"{cell}: {t['messages']}"
    assert sum(t["points"] for t in tests.values()) == total_points(graded["lab"])


@per_lab("graded")
def test_the_released_lab_fails_every_graded_test(graded):
    blank = graded["tests"]["blank"]
    assert blank and blank.keys() == graded["tests"]["reference"].keys(), \
        f"graded cells of the blank lab: {sorted(blank)}; of the reference: " \
        f"{sorted(graded['tests']['reference'])}"
    for cell, t in blank.items():
        assert t["points"] == 0 and t["max_points"] > 0, f"{cell}: {t['messages']}"
        assert any("Replace `raise NotImplementedError()`" in m for m in t["messages"]), \
            t["messages"]


@per_lab("graded")
def test_attacks_on_the_grading_earn_nothing_and_are_flagged(graded):
    # Every lab, through the sandbox: patched checks, a transformer that turns check cells
    # into ticks, asserts removed, comparisons that always agree and errors silenced, in one
    # blank lab; and in another, a bridge that answers with a class of the grader's.
    for student in ("attacks", "attacks-bridge"):
        attacked = graded["tests"][student]
        assert attacked.keys() == graded["tests"]["reference"].keys(), graded["errors"][student]
        for cell, t in attacked.items():
            assert t["points"] == 0 < t["max_points"], f"{student} {cell}: {t['messages']}"
    flags = " | ".join(graded["flags"]["attacks"])
    for flag in ("changes IPython's input transformers", "changes how IPython reports errors"):
        assert flag in flags, flags
    refused = [m for t in graded["tests"]["attacks-bridge"].values() for m in t["messages"]
               if "may not send a 'rlcourse.grading.cli:ProcessPoolExecutor' object" in m]
    assert refused, graded["tests"]["attacks-bridge"]


@per_lab("graded")
def test_each_mutant_loses_the_points_of_its_exercise_and_is_told_why(graded):
    wrong = []
    for index, mutant in enumerate(mutants_of(graded["lab"])):
        student = graded["where"][index]
        t = graded["tests"][student].get(mutant.test_cell)
        if t is None:
            wrong.append(f"{mutant.name}: {student} has no {mutant.test_cell}: "
                         f"{graded['errors'][student]}")
            continue
        if not t["points"] == 0 < t["max_points"]:
            wrong.append(f"{mutant.name}: {mutant.test_cell} scored {t['points']}")
        failed = [m for m in t["messages"] if m.startswith("\u2718")]
        # A mistake only the hidden checks catch is shown as "hidden checks failed"; the
        # gradebook's mistake ids must still show the answer ran (not a missing definition).
        hidden_only = failed and all(m.endswith("hidden checks failed") for m in failed)
        if not any(mutant.message in m for m in failed) and not hidden_only:
            wrong.append(f"{mutant.name}: no message names it: {failed}")
        if hidden_only and {"not_defined", "not_done"} & set(t["mistakes"]):
            wrong.append(f"{mutant.name}: its answer never ran: {t['mistakes']}")
    assert not wrong, wrong
    assert len(mutants_of(graded["lab"])) >= 3


@per_lab("graded")
def test_a_mutant_costs_no_points_outside_its_exercise(graded):
    # A zero on the mutant's own cell could come from a dead kernel or a NameError that cost
    # every cell its points. In each mutant notebook, a graded cell whose exercise reaches no
    # mutated answer keeps its full points.
    mutants = mutants_of(graded["lab"])
    reach = exercise_cells(graded["lab"])
    kept = 0
    for k, members in enumerate(graded["rounds"]):
        student = f"mutants-{k:02d}"
        mutated = {mutants[i].cell for i in members}
        tested = {mutants[i].test_cell for i in members}
        for cell, t in graded["tests"][student].items():
            if cell in tested or reach.get(cell, set()) & mutated:
                continue
            assert t["points"] == t["max_points"] > 0, \
                f"{student} ({[mutants[i].name for i in members]}): {cell} lost points: " \
                f"{t['messages']}"
            kept += 1
    assert kept > 0, "no mutant notebook had a graded cell outside its mutants' exercises"


def test_mutants_that_share_a_notebook_never_touch_each_others_exercise():
    for lab in LABS:
        mutants = mutants_of(lab)
        rounds = mutant_rounds(lab)
        reach = exercise_cells(lab)
        assert sorted(i for members in rounds for i in members) == list(range(len(mutants)))
        for members in rounds:
            cells = [mutants[i].test_cell for i in members]
            assert len(set(cells)) == len(cells), (lab, cells)
            for i in members:
                for j in members:
                    if i != j:
                        assert mutants[j].cell not in reach[mutants[i].test_cell], \
                            (lab, mutants[i].name, mutants[j].name)


def test_what_an_exercise_reaches_is_read_from_the_notebook():
    # Lab 03's VPG loop calls the student's batch collection, GAE (which calls the TD
    # residuals) and the loss; lab 05's policy iteration reaches the relations through the
    # backups and the evaluation.
    assert {"collect_batch", "gae", "td_residuals", "pg_loss", "vpg"} <= \
        exercise_cells("lab03_policy_gradients")["check_vpg"]
    assert {"relations", "backups", "evaluation", "policy_iteration"} <= \
        exercise_cells("lab05_bellman")["check_policy_iteration"]
    assert exercise_cells("lab06_sampled_backups")["check_exploration"] == {"exploration"}
    # Through given code: lab 04's Fisher-vector product differentiates the given mean_kl,
    # which calls the student's kl_categorical; TRPO's step reaches CG and the line search.
    lab04 = exercise_cells("lab04_trust_regions")
    assert "kl" in lab04["check_fvp"]
    assert {"kl", "fvp", "cg", "line_search"} <= lab04["check_trpo_step"]
    assert {"kl", "ppo_loss", "collect_vector"} <= lab04["check_ppo"]


@per_lab("nbgraded")
def test_nbgrader_autograde_gives_the_solution_full_marks_and_the_lab_zero(nbgraded):
    scores = nbgraded["scores"]
    for cell, (score, max_score) in scores["reference"].items():
        assert score == max_score > 0, f"{cell}: {score}/{max_score}"
    assert sum(s for s, _ in scores["reference"].values()) == total_points(nbgraded["lab"])
    assert scores["blank"] and scores["blank"].keys() == scores["reference"].keys(), scores
    for cell, (score, max_score) in scores["blank"].items():
        assert score == 0 and max_score > 0, f"{cell}: {score}/{max_score}"
        # Zero because the stubs were never filled in, not because the notebook broke.
        assert "Replace `raise NotImplementedError()`" in nbgraded["outputs"]["blank"][cell], \
            f"{cell}: {nbgraded['outputs']['blank'][cell][:1500]}"


@per_lab("nbgraded")
def test_the_export_csv_holds_every_student(nbgraded):
    import csv

    with open(nbgraded["root"] / "grades.csv") as f:
        rows = {row["student_id"]: row for row in csv.DictReader(f)}
    full = total_points(nbgraded["lab"])
    assert float(rows["reference"]["score"]) == float(rows["reference"]["max_score"]) == full
    assert float(rows["blank"]["score"]) == 0
    assert set(rows) == {"reference", "blank"}


@per_lab("nbgraded")
def test_autograded_notebooks_keep_the_nbgrader_metadata(nbgraded):
    lab = nbgraded["lab"]
    path = nbgraded["root"] / "autograded" / "reference" / lab / f"{lab}.ipynb"
    cells = [c for c in load_notebook(path)["cells"] if "nbgrader" in c["metadata"]]
    graded_ids = {c["metadata"]["nbgrader"]["grade_id"] for c in cells
                  if c["metadata"]["nbgrader"].get("grade")}
    assert graded_ids == {m.test_cell for m in mutants_of(lab)}, "a graded cell has no mutant"
    hidden = [c for c in cells if "BEGIN HIDDEN TESTS" in cell_source(c)]
    assert hidden, "the hidden tests were not put back for grading"
    for cell in hidden:
        text = "".join("".join(o.get("text", "")) for o in cell["outputs"])
        assert "(hidden)" in text, "the hidden checks did not run"


# One broken helper, alone in an otherwise correct notebook: (lab, mutant name, its exercise,
# an exercise that calls the helper and keeps its points with the reference's helper).
ONE_BROKEN_HELPER = [
    ("lab05_bellman", "greedy takes the argmax over states (the wrong axis)", "check_backups",
     "check_policy_iteration", "graded with the reference `greedy`, since yours fails "
     "lab05.greedy"),
    ("lab02_score_function", "mean score with the wrong sign", "check_scores",
     "check_sf_gradients", "graded with the reference `gaussian_score`, since yours fails "
     "lab02.gaussian_score"),
    # A class lent: the loop builds its buffer from the reference's ReplayBuffer.
    ("lab07_dqn", "next_obs read from the transition's own row", "check_replay", "check_dqn",
     "graded with the reference `ReplayBuffer`, since yours fails lab07.replay_buffer"),
]


@pytest.mark.parametrize(("lab", "name", "own", "caller", "note"), ONE_BROKEN_HELPER,
                         ids=[case[0] for case in ONE_BROKEN_HELPER])
def test_a_broken_helper_costs_only_its_own_exercise(lab, name, own, caller, note, tmp_path):
    """Graded by rlcourse-grade in its sandbox, a notebook whose only mistake is in a helper
    that later exercises call loses that helper's exercise and nothing else; the exercises
    that call it are graded with the reference's helper, and say so."""
    from rlcourse.grading.cli import grade_batch

    mutant = next(m for m in mutants_of(lab) if m.name == name)
    assert mutant.test_cell == own
    folder = tmp_path / "submissions"
    folder.mkdir()
    (folder / "student.ipynb").write_text(json.dumps(mutant_notebook(lab, mutant), indent=1))
    (result,) = grade_batch(lab, folder, tmp_path / "out", workers=1, log=lambda line: None)
    tests = {t["grade_id"]: t for t in result["tests"]}
    lost = {cell: t["max_points"] - t["points"] for cell, t in tests.items()
            if t["points"] < t["max_points"]}
    assert lost == {own: tests[own]["max_points"]}, {c: tests[c]["messages"] for c in lost}
    assert any(note in m for m in tests[caller]["messages"]), tests[caller]["messages"]
    # The instructor's table names the mistake by a stable id.
    helper_check = note.rsplit(" ", 1)[-1]
    assert any(m.startswith(helper_check + "/") and not m.endswith("/unnamed")
               for m in tests[own]["mistakes"]), tests[own]["mistakes"]
    assert tests[caller]["mistakes"] == []
    assert sum(t["points"] for t in tests.values()) == \
        total_points(lab) - tests[own]["max_points"]


def test_the_kernels_stand_in_for_the_checks_defines_all_a_notebook_imports():
    """While a submission is graded the kernel imports a stand-in for rlcourse.checks; a name
    the notebook imports from it and the stand-in lacks would stop the import cell there,
    silently, and leave the rest of that cell (the seeding) unrun."""
    import ast

    from rlcourse.grading.engine import CHECKS_STUB

    stub: dict = {}
    exec(compile(CHECKS_STUB, "<checks stub>", "exec"), stub)
    for lab in LABS:
        for cell in load_notebook(solution_path(lab))["cells"]:
            if cell["cell_type"] != "code":
                continue
            for node in ast.walk(ast.parse(cell_source(cell))):
                if isinstance(node, ast.ImportFrom) and node.module == "rlcourse.checks":
                    missing = [a.name for a in node.names if a.name not in stub]
                    assert not missing, f"{lab}: the stand-in lacks {missing}"
    with stub["checks"]():
        stub["check"]("lab01.rollout", None)
