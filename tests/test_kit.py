"""What students get: a workspace `make lab` never overwrites, and a kit to hand out that
installs, runs its labs' visible checks, and leaks no graded solution."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

from rlcourse.kit import references_used, student_kit, workspace
from tests.conftest import BIN, LABS, REPO, cell_source, load_notebook, solution_path


def test_the_workspace_adds_new_files_and_never_overwrites_work(tmp_path):
    labs, work = tmp_path / "labs", tmp_path / "work"
    (labs / "lab01_x").mkdir(parents=True)
    (labs / "lab01_x" / "lab01_x.ipynb").write_text("released 1")
    (labs / "lab01_x" / ".ipynb_checkpoints").mkdir()
    (labs / "lab01_x" / ".ipynb_checkpoints" / "junk.ipynb").write_text("x")
    assert workspace(labs, work) == ["lab01_x/lab01_x.ipynb"]
    (work / "lab01_x" / "lab01_x.ipynb").write_text("my answers")
    # The instructor releases lab 01 again and a new lab 02; the student pulls and reruns.
    (labs / "lab01_x" / "lab01_x.ipynb").write_text("released 1, fixed")
    (labs / "lab01_x" / "data.csv").write_text("1,2")
    (labs / "lab02_y").mkdir()
    (labs / "lab02_y" / "lab02_y.ipynb").write_text("released 2")
    assert workspace(labs, work) == ["lab01_x/data.csv", "lab02_y/lab02_y.ipynb"]
    assert (work / "lab01_x" / "lab01_x.ipynb").read_text() == "my answers"
    assert not (work / "lab01_x" / ".ipynb_checkpoints").exists()
    assert workspace(labs, work) == []
    with pytest.raises(FileNotFoundError, match="make release"):
        workspace(tmp_path / "nowhere", work)


def test_the_workspace_is_ignored_by_git():
    ignored = subprocess.run(["git", "check-ignore", "-q", "work/lab01_mdps/lab01_mdps.ipynb"],
                             cwd=REPO)
    assert ignored.returncode == 0, "work/ must be git-ignored: students save their answers there"


def solution_regions(lab: str) -> list[list[str]]:
    """Each solution or hidden-test region of a lab's source, as its substantial lines (30
    characters or more) that the released notebook does not hold."""
    released = json.dumps(load_notebook(REPO / "labs" / lab / f"{lab}.ipynb"))
    regions, current = [], None
    for cell in load_notebook(solution_path(lab))["cells"]:
        for line in cell_source(cell).splitlines():
            if "### BEGIN SOLUTION" in line or "### BEGIN HIDDEN TESTS" in line:
                current = []
            elif "### END SOLUTION" in line or "### END HIDDEN TESTS" in line:
                if current:
                    regions.append(current)
                current = None
            elif current is not None and len(line.strip()) >= 30 and \
                    json.dumps(line.strip())[1:-1] not in released:
                current.append(line.strip())
    return regions


def leaks(regions: list[list[str]], text: str) -> list[list[str]]:
    """The regions a text gives away: most of a region's lines (half or more, and at least
    two), or the one long line (50 characters or more) of a one-line region. A line or two
    shared with library code (``q = np.zeros((mdp.n_states, mdp.n_actions))``) is not a
    solution."""
    out = []
    for lines in regions:
        found = [line for line in lines if line in text]
        if (len(found) >= 2 and 2 * len(found) >= len(lines)) or \
                (len(lines) == 1 and found and len(found[0]) >= 50):
            out.append(found)
    return out


def windows(text: str, size: int = 3) -> set[tuple[str, ...]]:
    """Every run of ``size`` consecutive code lines (blank lines, comments and imports left
    out) that holds 60 characters or more: a passage of code, not a common line."""
    lines = [line.strip() for line in text.splitlines()]
    lines = [line for line in lines if line and not line.startswith(("#", "from ", "import "))]
    return {tuple(lines[i:i + size]) for i in range(len(lines) - size + 1)
            if sum(map(len, lines[i:i + size])) >= 60}


def kit_texts(kit):
    for path in kit.rglob("*"):
        if path.is_file() and path.suffix in (".py", ".ipynb", ".json", ".md", ".toml", ".txt"):
            yield path, path.read_text(encoding="utf-8", errors="replace")


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    out = tmp_path_factory.mktemp("kit") / "student-kit-lab03"
    manifest = student_kit("lab03", out)
    return out, manifest


def test_the_kit_holds_the_labs_and_only_the_earlier_references(kit):
    out, manifest = kit
    assert manifest["labs"] == LABS[:3]
    assert sorted(p.name for p in (out / "labs").iterdir()) == LABS[:3]
    assert sorted(p.name for p in (out / "src/rlcourse/reference").glob("lab*.py")) == \
        ["lab01_mdps.py", "lab02_score_function.py"]
    for absent in ("solutions", "autograder", "tests", "benchmarks", "src/rlcourse/grading",
                   "src/rlcourse/export.py", "src/rlcourse/checks/lab04.py"):
        assert not (out / absent).exists(), absent
    assert sorted(p.name for p in (out / "src/rlcourse/checks/data").iterdir()) == \
        ["lab02.json", "lab03.json"]
    # Every lecture in the kit runs on what the kit holds; the others are named in its README.
    for lecture in manifest["lectures"]:
        assert references_used(out / "lectures" / lecture) <= {1, 2}, lecture
    assert "03_policy_gradients.ipynb" not in manifest["lectures"]
    assert "03_policy_gradients" in (out / "README.md").read_text()


def test_no_graded_solution_or_hidden_check_leaks_into_the_kit(kit):
    out, _ = kit
    secret = {lab: solution_regions(lab) for lab in LABS[2:]}  # lab03 and every later lab
    assert all(secret.values()), {lab: len(v) for lab, v in secret.items()}
    # The detector sees a real leak: lab 06's ε-greedy, which the unpruned probes hold.
    probes = (REPO / "src" / "rlcourse" / "probes.py").read_text()
    assert leaks(secret[LABS[5]], probes), "the leak detector misses lab 06's epsilon_greedy"
    # The hidden checks' own passages: what they hold that the package does not (their
    # cases and oracles; the code that drives a check is shared with the visible ones).
    hidden, shared = set(), set()
    for path in (REPO / "autograder" / "hidden_checks").glob("lab*.py"):
        hidden |= windows(path.read_text())
    for path in (REPO / "src" / "rlcourse").rglob("*.py"):
        shared |= windows(path.read_text())
    hidden -= shared
    assert len(hidden) > 1000
    assert not any("hidden_checks" in p.parts for p in out.rglob("*"))
    for path, text in kit_texts(out):
        for lab, lines in secret.items():
            leaked = leaks(lines, text)
            assert not leaked, f"{path.relative_to(out)} holds {lab}'s solution: {leaked[:2]}"
        leaked = windows(text) & hidden
        assert not leaked, f"{path.relative_to(out)} holds hidden checks: {sorted(leaked)[:1]}"


def test_the_kit_refuses_a_lab_that_is_not_released(tmp_path):
    with pytest.raises(ValueError, match="no released lab 42"):
        student_kit("lab42", tmp_path / "kit")
    with pytest.raises(ValueError, match="inside the checkout"):
        student_kit("lab01", REPO / "labs" / "kit")


RUN_LAB = r'''
import json, os, sys
from pathlib import Path
import nbformat
from nbclient import NotebookClient

import rlcourse
import rlcourse.checks
here = Path(rlcourse.__file__).resolve()
assert here.is_relative_to(Path(sys.argv[1]).resolve()), here
assert rlcourse.checks.hidden_checks_dir() is None
nb = nbformat.read(sys.argv[2], as_version=4)
answers = json.loads(Path(sys.argv[3]).read_text())
last = max(i for i, c in enumerate(nb.cells) if c.metadata.get("nbgrader", {}).get("grade"))
nb.cells = nb.cells[: last + 1]
for cell in nb.cells:
    gid = cell.metadata.get("nbgrader", {}).get("grade_id")
    if gid in answers:
        cell.source = answers[gid]
probe = ("from rlcourse.checks import run_check\n"
         "import json\n"
         "v = run_check(%r, *[lambda *a, **k: None] * %d)\n"
         "print('PROBE', json.dumps([v.passed, v.message]))") % (sys.argv[4], int(sys.argv[5]))
nb.cells.append(nbformat.v4.new_code_cell(probe))
NotebookClient(nb, timeout=900, kernel_name="python3",
               resources={"metadata": {"path": str(Path(sys.argv[2]).parent)}}).execute()
shown = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
print(shown)
'''


@pytest.mark.slow
def test_the_kit_installs_and_runs_its_labs_visible_checks(kit, tmp_path):
    from tests.conftest import cells_by_grade_id, check_calls

    out, _ = kit
    wheels, site = tmp_path / "wheels", tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps",
                    "--no-build-isolation", "-w", str(wheels), str(out)], check=True,
                   capture_output=True, timeout=600)
    wheel = next(wheels.glob("rlcourse-*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--target", str(site), str(wheel)], check=True, capture_output=True,
                   timeout=600)
    assert (site / "rlcourse" / "checks" / "data" / "lab03.json").exists()
    assert not (site / "rlcourse" / "grading").exists()
    lab = LABS[2]
    answers = {gid: cell_source(c) for gid, c in cells_by_grade_id(solution_path(lab)).items()
               if c["metadata"]["nbgrader"].get("solution")}
    (tmp_path / "answers.json").write_text(json.dumps(answers))
    first = next(iter(check_calls(lab).values()))[0]
    work = tmp_path / "student"
    workspace(out / "labs", work)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",
                                                             "RLCOURSE_HIDDEN_CHECKS")}
    env.update(PYTHONPATH=str(site), RLCOURSE_FAST="1", MPLBACKEND="Agg")
    script = tmp_path / "run_lab.py"
    script.write_text(RUN_LAB)
    done = subprocess.run([str(BIN / "python"), str(script), str(site),
                           str(work / lab / f"{lab}.ipynb"), str(tmp_path / "answers.json"),
                           first.name, str(len(first.args))], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    calls = [c.name for cs in check_calls(lab).values() for c in cs if not c.hidden]
    for name in calls:
        assert re.search(rf"\u2714 {re.escape(name)}\b", done.stdout), (name, done.stdout[-3000:])
    probe = json.loads(done.stdout.split("PROBE ", 1)[1].splitlines()[0])
    assert probe[0] is False and probe[1], probe  # a wrong answer fails, with a message
