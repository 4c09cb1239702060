"""Lab 01's checks, beyond what tests/test_checks.py tests for every lab: how a check
reports in a notebook, and how unknown or unavailable checks are named."""

from __future__ import annotations

import pytest

from rlcourse.checks import CheckError, check, checks, run_check
from rlcourse.reference import lab01_mdps as reference
from tests.conftest import mutant_namespace
from tests.mutants.lab01 import MUTANTS


def test_check_prints_a_tick_on_success(capsys):
    assert check("lab01.categorical", reference.Categorical) is None
    assert capsys.readouterr().out.startswith("\u2714 lab01.categorical: ")


def test_check_raises_check_error_with_the_message():
    mutant = next(m for m in MUTANTS if m.name == "samples by argmax")
    broken = mutant_namespace("lab01_mdps", mutant)["Categorical"]
    with pytest.raises(CheckError, match="argmax is greedy") as info:
        check("lab01.categorical", broken)
    # IPython renders only the message, not the check's internals.
    assert info.value._render_traceback_() == [f"\x1b[31mCheckError\x1b[0m: {info.value}"]


def test_a_cell_with_several_checks_reports_every_one(capsys):
    """``with checks():`` runs every check of the cell, prints each verdict, then fails once."""
    mutant = next(m for m in MUTANTS if m.name == "samples by argmax")
    broken = mutant_namespace("lab01_mdps", mutant)["Categorical"]

    def rollout(env, policy, max_steps, seed):
        raise NotImplementedError()

    with pytest.raises(CheckError, match=r"2 checks failed: lab01.categorical, lab01.rollout"):
        with checks():
            check("lab01.categorical", broken)
            check("lab01.diag_gaussian", reference.DiagGaussian)
            check("lab01.rollout", rollout)
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("\u2718 lab01.categorical: ") and "argmax is greedy" in out[0]
    assert out[1].startswith("\u2714 lab01.diag_gaussian: ")
    assert out[2].startswith("\u2718 lab01.rollout: ")


def test_a_cell_of_checks_that_all_pass_does_not_fail(capsys):
    with checks():
        check("lab01.categorical", reference.Categorical)
    assert capsys.readouterr().out.startswith("\u2714 lab01.categorical: ")


def test_in_a_real_kernel_a_failing_cell_shows_every_verdict_and_one_error():
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(
        "from rlcourse.checks import check, checks\n"
        "from rlcourse.reference.lab01_mdps import DiagGaussian\n"
        "def rollout(env, policy, max_steps, seed):\n"
        "    raise NotImplementedError()\n"
        "with checks():\n"
        "    check('lab01.rollout', rollout)\n"
        "    check('lab01.diag_gaussian', DiagGaussian)\n")])
    NotebookClient(nb, timeout=600, kernel_name="python3", allow_errors=True).execute()
    outputs = nb.cells[0].outputs
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    errors = [o for o in outputs if o.output_type == "error"]
    assert "\u2718 lab01.rollout" in text and "\u2714 lab01.diag_gaussian" in text, text
    assert len(errors) == 1 and errors[0].ename == "CheckError", outputs
    assert "1 check failed: lab01.rollout" in errors[0].evalue


def test_an_unfinished_exercise_is_told_to_replace_the_stub():
    def rollout(env, policy, max_steps, seed):
        raise NotImplementedError()

    verdict = run_check("lab01.rollout", rollout)
    assert not verdict.passed
    assert "Replace `raise NotImplementedError()` with your code" in verdict.message


def test_a_crash_in_student_code_names_the_call_and_the_line():
    def estimate_return(env, policy, n_episodes, max_steps, seed):
        returns = [1.0, 2.0]
        return returns[5], 0.0

    verdict = run_check("lab01.estimate_return", estimate_return)
    assert not verdict.passed
    assert verdict.message.startswith("estimate_return(CartPole-v1, balancing_policy, n_episodes=5")
    assert "IndexError: list index out of range" in verdict.message
    assert "return returns[5], 0.0" in verdict.message


def test_a_wrong_return_type_is_named():
    verdict = run_check("lab01.rollout", lambda env, policy, max_steps, seed: [1, 2, 3])
    assert not verdict.passed
    assert "returned a list without obs, actions" in verdict.message


def test_unknown_check_names_say_what_exists():
    with pytest.raises(LookupError, match="lab01 has: lab01.categorical"):
        run_check("lab01.nope", reference.rollout)
    with pytest.raises(LookupError, match="no checks for 'lab99'"):
        run_check("lab99.anything", reference.rollout)
    with pytest.raises(ValueError, match="look like 'lab01.rollout'"):
        run_check("rollout", reference.rollout)


def test_missing_hidden_checks_say_where_they_run(monkeypatch, tmp_path):
    import rlcourse.checks as checks

    monkeypatch.setenv("RLCOURSE_HIDDEN_CHECKS", str(tmp_path / "nowhere"))
    monkeypatch.setattr(checks, "_HIDDEN", {})
    with pytest.raises(LookupError, match="they run when the course is graded"):
        run_check("lab01.rollout", reference.rollout, hidden=True)
