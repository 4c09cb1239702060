"""`make gradescope` builds an autograder bundle whose run_autograder writes results.json,
tested against a fake /autograder tree."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.conftest import REPO, filled_in, lab_path, shared_once, solution_path, total_points

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("gradescope")]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    """The bundle, built once per run even when xdist splits this group (see shared_once):
    two `make gradescope` at once would race on build/."""
    return Path(shared_once(tmp_path_factory, "gradescope-bundle", build_bundle)["path"])


def build_bundle(_folder) -> dict:
    result = subprocess.run(["make", "--no-print-directory", "gradescope", "LAB=lab01"], cwd=REPO,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    path = REPO / "build" / "gradescope" / "lab01_mdps.zip"
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
    assert {"setup.sh", "run_autograder", "source/LAB", "source/requirements.txt"} <= set(names)
    assert "source/solutions/lab01_mdps/lab01_mdps.ipynb" in names
    assert "source/autograder/hidden_checks/lab01.py" in names
    assert not any("egg-info" in n or "__pycache__" in n for n in names)
    return {"path": str(path)}


def run_autograder(bundle, tmp_path, submission: bytes | None, link=None) -> dict:
    root = tmp_path / "autograder"
    with zipfile.ZipFile(bundle) as z:
        z.extractall(root)
    os.chmod(root / "run_autograder", 0o755)
    (root / "submission").mkdir()
    if submission is not None:
        (root / "submission" / "lab01_mdps.ipynb").write_bytes(submission)
    if link is not None:
        (root / "submission" / "lab01_mdps.ipynb").symlink_to(link)
    env = {**os.environ, "AUTOGRADER_ROOT": str(root), "RLCOURSE_PYTHON": sys.executable}
    done = subprocess.run([str(root / "run_autograder")], env=env, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    return json.loads((root / "results" / "results.json").read_text())


def test_the_bundle_grades_the_solution_full_marks(bundle, tmp_path):
    # What a student uploads: the released lab with the answers typed in, saved by JupyterLab.
    submission = json.dumps(filled_in("lab01_mdps"), indent=1).encode()
    results = run_autograder(bundle, tmp_path, submission)
    assert results["score"] == total_points("lab01_mdps") > 0
    # Each graded cell is a Gradescope test, named by its exercise's title in the notebook.
    from rlcourse.grading.engine import exercise_titles
    from tests.conftest import load_notebook

    titles = exercise_titles(load_notebook(solution_path("lab01_mdps")))
    assert [t["name"] for t in results["tests"]] == [
        titles[g] for g in ("check_rollout", "check_estimate_return", "check_distributions",
                            "check_cem")]
    assert results["tests"][0]["name"] == "(a) Rolling out a policy"
    assert all(t["score"] == t["max_score"] for t in results["tests"])


def test_the_bundle_grades_the_blank_lab_zero_and_explains(bundle, tmp_path):
    results = run_autograder(bundle, tmp_path, lab_path("lab01_mdps").read_bytes())
    assert results["score"] == 0.0
    assert results["tests"], "the blank lab produced no test results"
    assert all("NotImplementedError" in t["output"] for t in results["tests"])


def test_a_submission_without_a_notebook_gets_a_message(bundle, tmp_path):
    results = run_autograder(bundle, tmp_path, None)
    assert results["score"] == 0 and "No .ipynb file" in results["output"]
    shutil.rmtree(tmp_path / "autograder")


def test_a_link_to_the_solution_is_refused(bundle, tmp_path):
    """A submission that is a symbolic link (to the bundle's own solution notebook, say)."""
    target = tmp_path / "autograder" / "source" / "solutions" / "lab01_mdps" / "lab01_mdps.ipynb"
    results = run_autograder(bundle, tmp_path, None, link=target)
    assert results["score"] == 0.0
    assert "symbolic link" in results["output"] + json.dumps(results["tests"])


def test_setup_sh_parses_and_installs_the_venv_as_make_setup_does():
    """Gradescope runs setup.sh once on its own Ubuntu image, which cannot run here: its bash
    must parse, and its pip steps must be the Makefile's, so that the image holds what
    `make setup` (and so the whole suite) installs."""
    import re
    import subprocess

    script = REPO / "autograder" / "gradescope" / "setup.sh"
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    pip = re.compile(r"-m pip install --quiet (.+)")
    ours = [m.group(1).strip() for m in pip.finditer(script.read_text())]
    makefile = (REPO / "Makefile").read_text()
    make = [m.group(1).strip() for m in pip.finditer(
        makefile.replace("$(PIP) install --quiet", "-m pip install --quiet"))]
    assert ours == make[:3] and len(ours) == 3, (ours, make)
