"""Lint that runs with the tests: ruff (pycodestyle, pyflakes, isort, pyupgrade, bugbear and
the docstring rules, Google convention; settings in pyproject.toml) and codespell, over the
library, the checks, the tests, the benchmarks and the notebooks."""

from __future__ import annotations

import subprocess

from tests.conftest import BIN, REPO

LINTED = ["src", "autograder", "tests", "benchmarks", "lectures", "solutions", "labs"]
SPELLED = ["README.md", "docs", "src", "autograder", "tests", "benchmarks", "lectures",
           "solutions", "Makefile", "pyproject.toml"]


def test_ruff_finds_nothing():
    result = subprocess.run([str(BIN / "ruff"), "check", "--no-cache", *LINTED], cwd=REPO,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-2000:]


def test_ruff_applies_the_docstring_rules():
    # Guard against the D rules being dropped from the config: a module with a badly formed
    # docstring must be reported.
    bad = 'def f(x):\n    """does things.\n\n    Args:\n        y: not an argument.\n    """\n'
    result = subprocess.run([str(BIN / "ruff"), "check", "--no-cache", "--stdin-filename",
                             "src/rlcourse/_lint_probe.py", "-"], cwd=REPO, input=bad,
                            capture_output=True, text=True)
    assert result.returncode != 0 and "D4" in result.stdout, result.stdout


def test_codespell_finds_nothing():
    result = subprocess.run([str(BIN / "codespell"), *SPELLED], cwd=REPO, capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-2000:]


def test_codespell_would_catch_a_misspelling(tmp_path):
    sample = tmp_path / "sample.md"
    word = "rec" + "ieves"  # spelled apart, so this file itself stays clean
    sample.write_text(f"The agent {word} a reward.\n")
    result = subprocess.run([str(BIN / "codespell"), str(sample)], cwd=REPO,
                            capture_output=True, text=True)
    assert result.returncode != 0 and word in result.stdout
