"""Visible checks that hold no answers: what they need comes from the hidden checks' oracles
where those are available, and from recorded data elsewhere (rlcourse.checks.oracles).

The data path is what a student's installed package uses. Here it is forced by pointing
RLCOURSE_HIDDEN_CHECKS at an empty folder, in a fresh process."""

from __future__ import annotations

import ast
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rlcourse.checks.oracles import DATA
from tests.conftest import (
    BIN,
    LABS,
    REPO,
    cell_source,
    cells_by_grade_id,
    check_args,
    check_calls,
    mutant_first_failure,
    mutants_of,
    solution_path,
)

pytestmark = pytest.mark.slow

RECORDED = [lab for lab in LABS if (DATA / f"{lab.split('_')[0]}.json").exists()]

# Runs in a process without the hidden checks: every visible check of the lab's notebook on
# the reference, and the visible checks of each mutant's test cell; prints the verdicts.
DATA_MODE = r"""
import json, sys
from rlcourse.checks import run_check
from tests.conftest import check_args, check_calls, mutant_namespace, mutants_of
import importlib
lab = sys.argv[1]
args = check_args(lab)
reference = dict(vars(importlib.import_module(f"rlcourse.reference.{lab}")))
out = {"reference": {}, "mutants": {}}
for cell, calls in check_calls(lab).items():
    for c in calls:
        if not c.hidden:
            v = run_check(c.name, *(reference[a] for a in args[c.name]), seed=c.seed)
            out["reference"][c.name] = [v.passed, v.message]
for i, m in enumerate(mutants_of(lab)):
    ns = mutant_namespace(lab, m)
    for c in check_calls(lab)[m.test_cell]:
        if not c.hidden:
            v = run_check(c.name, *(ns[a] for a in args[c.name]), seed=c.seed)
            out["mutants"][f"{i} {c.name}"] = [v.passed, v.message]
print(json.dumps(out))
"""


def data_mode(lab: str, tmp_path: Path) -> dict:
    empty = tmp_path / "no-hidden-checks"
    empty.mkdir()
    env = {**os.environ, "RLCOURSE_HIDDEN_CHECKS": str(empty), "PYTHONPATH": str(REPO)}
    result = subprocess.run([sys.executable, "-c", DATA_MODE, lab], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=1800)
    assert result.returncode == 0, result.stderr[-4000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_the_recorded_answers_are_what_the_oracles_give_now():
    result = subprocess.run([str(BIN / "python"), "-m", "rlcourse.checks.oracles", "--check"],
                            cwd=REPO, capture_output=True, text=True, timeout=1800)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]


def test_an_answer_is_found_from_inputs_another_cpu_rounded_differently():
    """A visible check computes its oracle's inputs on the student's machine, where a
    network's outputs or a linear solve may differ in their last bits from the release
    machine's. The lookup must still find the answer, and must never find another case's."""
    import numpy as np

    from rlcourse.checks.oracles import _key, _matches

    rng = np.random.default_rng(0)
    values, q32 = rng.normal(size=(6, 3)), rng.normal(size=40).astype(np.float32)
    args = (values, q32, 0.99, 3, "mask")
    key, fingerprint = _key("lab00.case", args)
    nudged = (values * (1 + 2e-16), np.nextafter(q32, np.float32(np.inf)), 0.99 + 1e-16, 3,
              "mask")
    key2, fingerprint2 = _key("lab00.case", nudged)
    assert key2 == key and _matches(fingerprint, fingerprint2)
    other_seed = (rng.normal(size=(6, 3)), q32, 0.99, 3, "mask")
    key3, fingerprint3 = _key("lab00.case", other_seed)
    assert key3 == key and not _matches(fingerprint, fingerprint3)
    one_entry = (values + np.eye(6, 3) * 1e-3, q32, 0.99, 3, "mask")
    assert not _matches(fingerprint, _key("lab00.case", one_entry)[1])
    for changed in ((values, q32, 0.99, 4, "mask"), (values, q32, 0.99, 3, "cut"),
                    (values[:-1], q32, 0.99, 3, "mask"), (values, q32.astype(float), 0.99, 3,
                                                          "mask")):
        assert _key("lab00.case", changed)[0] != key
    assert _key("lab00.other", args)[0] != key


def test_recorded_data_is_compared_up_to_rounding_but_no_further():
    """``make export``'s staleness check allows another CPU's rounding in the recorded
    values; a changed shape, dtype, integer, string, key or a real numeric change is stale."""
    import numpy as np

    from rlcourse.bridge import encode
    from rlcourse.checks.oracles import _equivalent

    x = np.linspace(0.1, 1.0, 7)
    same = {"q": encode(x), "n": 3, "v": 0.3, "name": "lab",
            "t": encode(x.astype(np.float32))}
    assert _equivalent(same, {**same, "q": encode(x * (1 + 4e-16)), "v": 0.3 + 5e-17,
                              "t": encode(np.nextafter(x.astype(np.float32), np.float32(2)))})
    for changed in ({**same, "q": encode(x * (1 + 1e-4))}, {**same, "q": encode(x[:-1])},
                    {**same, "q": encode(x.astype(np.float32))}, {**same, "n": 4},
                    {**same, "v": 0.31}, {**same, "name": "lab2"}, {"q": same["q"]},
                    {**same, "n": 3.0}, {**same, "t": encode(x.astype(np.float32) * 1.001)}):
        assert not _equivalent(same, changed), changed
    ints = encode(np.arange(5))
    assert not _equivalent(ints, encode(np.arange(5) + np.eye(5, dtype=int)[0]))


@pytest.mark.parametrize("lab", RECORDED)
def test_without_the_hidden_checks_the_visible_checks_judge_as_the_grader_does(lab, tmp_path):
    """The reference passes every visible check from the recorded answers alone, and each
    mutant gets the same verdict and message as with the live oracles."""
    from rlcourse.checks import run_check
    from tests.conftest import mutant_namespace

    seen = data_mode(lab, tmp_path)
    assert seen["reference"], "no visible check ran"
    for name, (passed, message) in seen["reference"].items():
        assert passed, f"{name} without the hidden checks: {message}"
    args = check_args(lab)
    differ = []
    for i, mutant in enumerate(mutants_of(lab)):
        namespace = mutant_namespace(lab, mutant)
        for c in check_calls(lab)[mutant.test_cell]:
            if c.hidden:
                continue
            live = run_check(c.name, *(namespace[a] for a in args[c.name]), seed=c.seed)
            recorded = seen["mutants"][f"{i} {c.name}"]
            if [live.passed, live.message] != recorded:
                differ.append(f"{mutant.name} / {c.name}: live {live.message!r}, recorded "
                              f"{recorded[1]!r}")
    assert not differ, differ


def test_a_seed_that_was_not_recorded_is_told_where_it_runs(tmp_path):
    empty = tmp_path / "none"
    empty.mkdir()
    code = ("from rlcourse.checks import run_check\n"
            "from rlcourse.reference.lab03_policy_gradients import gae\n"
            "print(run_check('lab03.gae', gae, seed=7).message)\n")
    env = {**os.environ, "RLCOURSE_HIDDEN_CHECKS": str(empty)}
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=600)
    assert "recorded answers only for the seeds the notebook uses (0)" in result.stdout, \
        result.stdout + result.stderr


def code_lines(text: str) -> list[str]:
    """The lines of code in ``text``, stripped, without blanks and comments."""
    return [line.strip() for line in text.splitlines()
            if line.strip() and not line.strip().startswith("#")]


def solution_runs(lab: str, width: int = 3) -> set[tuple[str, ...]]:
    """Every run of ``width`` consecutive lines of code between the solution markers of the
    lab's answer cells: a stretch of a solution, too long to be a coincidence."""
    runs = set()
    for cell in cells_by_grade_id(solution_path(lab)).values():
        if not cell["metadata"]["nbgrader"].get("solution"):
            continue
        source = cell_source(cell)
        for block in source.split("### BEGIN SOLUTION")[1:]:
            lines = code_lines(block.split("### END SOLUTION")[0])
            runs.update(tuple(lines[i:i + width]) for i in range(len(lines) - width + 1))
    return runs


# Stretches still shared, each with why, until the check moves behind an oracle: a check that
# replays an env step by step to verify a student's batch steps it as the solution does.
KNOWN = {
    "lab03.py: t, episode_return = 0, 0.0 / else: / obs, t = next_obs, t + 1":
        "lab03.collect_batch replays the env beside the student's batch",
}


@pytest.mark.parametrize("lab", LABS)
def test_no_visible_check_or_shipped_data_holds_a_solutions_code(lab):
    """No three consecutive lines of a graded solution appear, in order, in what the package
    ships to students besides the reference: the checks, the toolkit, the probes, the data
    (apart from the stretches in :data:`KNOWN`, each with its reason)."""
    runs = solution_runs(lab)
    assert runs, "no solution code found"
    labs = sorted({name.split("_")[0] for name in LABS})
    shipped = [Path(importlib.import_module(f"rlcourse.checks.{name}").__file__)
               for name in ("toolkit", "oracles", *labs)]
    shipped += [REPO / "src" / "rlcourse" / "probes.py", *sorted(DATA.glob("*.json"))]
    found = []
    for path in shipped:
        lines = code_lines(path.read_text(encoding="utf-8"))
        windows = {tuple(lines[i:i + 3]) for i in range(len(lines) - 2)}
        found += [f"{path.name}: {' / '.join(run)}" for run in sorted(runs & windows)]
    assert not [f for f in found if f not in KNOWN], found


def test_the_recorded_data_is_only_data():
    for path in DATA.glob("*.json"):
        data = json.loads(path.read_text(encoding="utf-8"))
        strings, todo = [], [data["answers"]]
        while todo:
            value = todo.pop()
            if isinstance(value, str):
                strings.append(value)
            elif isinstance(value, dict):
                todo.extend(value.values())
            elif isinstance(value, list):
                todo.extend(value)
        for text in strings:
            try:
                tree = ast.parse(text)
            except SyntaxError:
                continue  # prose, a dtype, base64
            defines = [n for n in ast.walk(tree)
                       if isinstance(n, (ast.FunctionDef, ast.Lambda, ast.Import))]
            assert not defines, f"{path.name} holds code: {text[:200]}"


def test_lab03s_visible_checks_define_no_definition_of_an_answer():
    import rlcourse.checks.lab03 as visible

    source = Path(visible.__file__).read_text(encoding="utf-8")
    for name in ("rtg_definition", "gae_definition", "kstep_definition", "deltas_definition",
                 "returns_per_step", "per_episode_estimates", "group_means"):
        assert f"def {name}(" not in source, name


def test_mutants_still_fail_by_name_through_the_oracles():
    # The live path, once per lab 03 exercise that uses an oracle: the phrase still shows.
    lab = "lab03_policy_gradients"
    for mutant in mutants_of(lab):
        if mutant.test_cell in ("check_returns", "check_advantages"):
            verdict = mutant_first_failure(lab, mutant, 0)
            assert verdict is not None and mutant.message in verdict.message, mutant.name


def test_a_mismatch_is_shown_with_the_digits_that_differ():
    """A message that says "got 0.0601482, expected 0.0601482" tells the student nothing:
    the numbers get as many digits as it takes to differ, and how far apart they are."""
    from rlcourse.checks.toolkit import first_mismatch

    close_call = first_mismatch([1.0, 0.06014823], [1.0, 0.06014817], atol=1e-9, rtol=1e-7)
    assert close_call.startswith("at index (1,): got 0.06014823, expected 0.06014817"), close_call
    assert "off by 6e-08" in close_call and "more than the tolerance" in close_call
    big = first_mismatch([1e6 + 0.25], [1e6], atol=1e-3, rtol=1e-9)
    assert "got 1000000.2, expected 1000000 (off by 0.25" in big, big
    plain = first_mismatch([[0.5, 2.0]], [[0.5, 3.0]])
    assert plain == "at index (0, 1): got 2, expected 3", plain
    assert "got nan" in first_mismatch([float("nan")], [1.0])
