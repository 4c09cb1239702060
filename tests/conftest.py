"""Shared helpers: the checkout's paths, notebook cells by grade_id, and mutant namespaces."""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
# Every lab with a solution notebook, e.g. "lab01_mdps"; its mistakes are in tests/mutants/.
LABS = sorted(p.name for p in (REPO / "solutions").glob("lab*") if (p / f"{p.name}.ipynb").exists())

# Kernels started by tests must find the venv's tools (nbgrader calls alembic by name).
os.environ["PATH"] = f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"
os.environ.setdefault("MUJOCO_GL", "egl")


def load_notebook(path: Path) -> dict:
    return json.loads(Path(path).read_text(encoding="utf-8"))


def cell_source(cell: dict) -> str:
    source = cell["source"]
    return "".join(source) if isinstance(source, list) else source


def cells_by_grade_id(path: Path) -> dict[str, dict]:
    """Every nbgrader cell of a notebook, keyed by its grade_id."""
    out = {}
    for cell in load_notebook(path)["cells"]:
        grade_id = cell.get("metadata", {}).get("nbgrader", {}).get("grade_id")
        if grade_id:
            out[grade_id] = cell
    return out


def solution_path(lab: str) -> Path:
    return REPO / "solutions" / lab / f"{lab}.ipynb"


def lab_path(lab: str) -> Path:
    return REPO / "labs" / lab / f"{lab}.ipynb"


SOLUTION_BLOCK = re.compile(r"^[ \t]*### BEGIN SOLUTION\n(.*?)^[ \t]*### END SOLUTION(?:\n|$)",
                            re.S | re.M)
STUB = re.compile(r"^[ \t]*# YOUR CODE HERE\n[ \t]*raise NotImplementedError\(\)(?:\n|$)", re.M)


def saved_by_jupyterlab(nb: dict) -> dict:
    """``nb`` as JupyterLab leaves it after a student ran it and saved: outputs and execution
    counts on code cells, and the front end's own metadata."""
    nb["metadata"]["widgets"] = {"application/vnd.jupyter.widget-state+json": {"state": {}}}
    nb["metadata"]["toc-autonumbering"] = True
    for i, c in enumerate(nb["cells"]):
        c["metadata"].update({"collapsed": False, "jupyter": {"source_hidden": False},
                              "scrolled": True, "trusted": True})
        if c["cell_type"] == "code":
            c["execution_count"] = i
            c["outputs"] = [{"output_type": "stream", "name": "stdout", "text": "hi\n"}]
    return nb


def filled_in(lab: str, saved: bool = True) -> dict:
    """The released lab as a student hands it in: each ``raise NotImplementedError()`` stub
    replaced by the reference's answer, typed where the stub was, and (``saved``) saved by
    JupyterLab after a run.

    Nothing comes from the instructor's source but the answers: the hidden tests, the cell
    metadata and every other cell are the release's. The filled cell must equal the source's
    answer cell with its solution markers taken out, so the answers land where they belong.
    """
    released = load_notebook(lab_path(lab))
    source = cells_by_grade_id(solution_path(lab))
    filled = 0
    for cell in released["cells"]:
        meta = cell.get("metadata", {}).get("nbgrader", {})
        if not meta.get("solution"):
            continue
        reference = cell_source(source[meta["grade_id"]])
        answers = iter(SOLUTION_BLOCK.findall(reference))
        text, stubs = STUB.subn(lambda _, answers=answers: next(answers), cell_source(cell))
        assert stubs >= 1 and next(answers, None) is None, \
            f"{lab}: {meta['grade_id']} has {stubs} stubs for its answers"
        assert text == SOLUTION_BLOCK.sub(lambda m: m.group(1), reference), meta["grade_id"]
        cell["source"] = text
        filled += 1
    assert filled >= 3, f"{lab}: only {filled} answer cells"
    return saved_by_jupyterlab(released) if saved else released


def mutate(source: str, edits) -> str:
    """Apply a mutant's edits; each ``old`` text must be in the cell exactly once."""
    for old, new in edits:
        count = source.count(old)
        assert count == 1, f"mutant edit {old!r} matches {count} times; update tests/mutants"
        source = source.replace(old, new)
    return source


def mutant_namespace(lab: str, mutant) -> dict:
    """A notebook's namespace with one answer cell replaced by the mutant's (or alternative's).

    Every answer cell is run again into one namespace, in notebook order, as a student's
    kernel holds them: so a later exercise that calls the edited function calls the edited
    version, as it would in the notebook (the reference module's own functions would call the
    reference's).
    """
    import importlib

    module = importlib.import_module(f"rlcourse.reference.{lab}")
    namespace = dict(vars(module))
    cells = cells_by_grade_id(solution_path(lab))
    assert mutant.cell in cells, f"{mutant.name}: no cell {mutant.cell!r}"
    for grade_id, cell in cells.items():
        if not cell["metadata"]["nbgrader"].get("solution") or cell["cell_type"] != "code":
            continue
        source = cell_source(cell)
        if grade_id == mutant.cell:
            source = mutate(source, mutant.edits)
        exec(compile(source, f"<{mutant.name}: {grade_id}>", "exec"), namespace)
    return namespace



def pytest_configure(config):
    """One torch thread per test process.

    The networks here are small, and on a 2-core machine two xdist workers with two threads
    each slow each other down several times over.
    """
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is pinned
        return
    torch.set_num_threads(1)


# Components a test may skip without where they are missing (a contributor's laptop), but that
# CI installs: .ci/run sets RLCOURSE_REQUIRE to their names, and then such a skip fails.
REQUIRED_COMPONENTS = {"bubblewrap": ("bubblewrap",), "chromium": ("chromium",),
                       "postgresql": ("postgresql", "postgres user")}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A skip that names a component listed in ``RLCOURSE_REQUIRE`` is turned into a failure."""
    import os

    outcome = yield
    report = outcome.get_result()
    required = os.environ.get("RLCOURSE_REQUIRE", "").replace(",", " ").split()
    if not report.skipped or not required:
        return
    reason = str(report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr)
    for name in required:
        if any(word in reason.lower() for word in REQUIRED_COMPONENTS.get(name, (name,))):
            report.outcome = "failed"
            report.longrepr = (f"{item.nodeid} skipped, but RLCOURSE_REQUIRE says {name} must be "
                               f"present here: {reason}. Install it (make testdeps does, as "
                               "root with apt), or run without RLCOURSE_REQUIRE outside CI.")
            return


def shared_once(tmp_path_factory, key: str, build) -> dict:
    """``build(folder)`` once per test run, even when xdist runs tests on several workers.

    ``--dist loadgroup`` keeps the tests of a group on one worker (pytest-xdist 3.8.0 on
    pytest 9 did not, and tests/test_environment.py checks it now), but a test run with other
    options, or a later xdist, may split a group; an expensive fixture, such as grading a whole
    lab, would then run on each worker. The first worker to take the lock builds the result
    into a folder shared by the run and saves what ``build`` returns as JSON; the others wait
    for it and read it back.

    Args:
        tmp_path_factory: pytest's factory; its base folder tells where the run's files go.
        key: a name for the result, unique in the run.
        build: ``folder -> dict`` of JSON-able data.
    """
    import fcntl

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder = shared / f"shared-{key}"
    done = shared / f"shared-{key}.json"
    with open(shared / f"shared-{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            if folder.exists():
                import shutil

                shutil.rmtree(folder)
            folder.mkdir(parents=True)
            done.write_text(json.dumps(build(folder)))
    return json.loads(done.read_text())

def executed_notebook(tmp_path_factory, name: str) -> tuple[Path, float]:
    """The notebook ``name`` (a path in the repo) run top to bottom in fast mode in a fresh
    kernel, as Restart & Run All does: once per test run, shared by the notebook tests and the
    site's test. Returns the executed copy and the seconds the run took."""
    source = REPO / name
    key = "executed-" + name.removesuffix(".ipynb").replace("/", "-")

    def run(folder: Path) -> dict:
        from rlcourse.site import execute_notebook

        out = folder / source.name
        return {"path": str(out), "seconds": execute_notebook(source, out, True, timeout=600)}

    result = shared_once(tmp_path_factory, key, run)
    return Path(result["path"]), float(result["seconds"])


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


def hidden_module(lab: str):
    """The hidden check module of ``lab`` (``"lab05"``), loaded as the grader loads it."""
    from rlcourse.checks import _load_all

    _load_all(lab, hidden=True)
    return sys.modules[f"_rlcourse_hidden_{lab}"]


def mutants_of(lab: str) -> list:
    """The catalogue of known mistakes of a lab (``tests/mutants/labNN.py``)."""
    import importlib

    return importlib.import_module(f"tests.mutants.{lab.split('_')[0]}").MUTANTS


def total_points(lab: str) -> float:
    return sum(c["metadata"]["nbgrader"].get("points", 0)
               for c in cells_by_grade_id(solution_path(lab)).values())


def student_functions(namespace: dict, arg_names, mode: str) -> tuple:
    """The functions a check gets: the objects themselves (``"direct"``, as in a notebook), or
    proxies over the grader's data-only bridge (``"bridge"``)."""
    if mode == "direct":
        return tuple(namespace[a] for a in arg_names)
    from rlcourse.bridge import LoopbackBridge

    bridge = LoopbackBridge(namespace)
    return tuple(bridge.function(a) for a in arg_names)


@functools.cache
def check_calls(lab: str) -> dict[str, list]:
    """``{graded test cell: [CheckCall, ...]}``, read from the solution notebook: which checks
    each exercise runs, with the names of the student's definitions each takes."""
    from rlcourse.grading.engine import parse_checks

    out = {}
    for grade_id, cell in cells_by_grade_id(solution_path(lab)).items():
        nbgrader = cell["metadata"]["nbgrader"]
        if nbgrader.get("grade") and not nbgrader.get("solution"):
            out[grade_id] = parse_checks(cell_source(cell))
    return out


@functools.cache
def check_args(lab: str) -> dict[str, tuple[str, ...]]:
    """``{check name: the student's definitions it takes}``, from the solution notebook."""
    out = {}
    for calls in check_calls(lab).values():
        for c in calls:
            previous = out.setdefault(c.name, tuple(c.args))
            assert previous == tuple(c.args), f"{c.name} is called with {previous} and {c.args}"
    return out


@functools.cache
def exercise_cells(lab: str) -> dict[str, frozenset[str]]:
    """``{graded test cell: the answer cells its checks reach}``, read from the notebook.

    The checks of a test cell take some of the student's definitions; those live in answer
    cells, which may call definitions of other answer cells, directly or through the given
    code of the notebook's other cells (lab 04's given ``mean_kl`` calls the student's
    ``kl_categorical``), and so on. A mistake in any of these cells can cost that test cell
    its points.
    """
    import ast

    cells = {}
    for index, cell in enumerate(load_notebook(solution_path(lab))["cells"]):
        meta = cell.get("metadata", {}).get("nbgrader", {})
        if cell["cell_type"] != "code" or meta.get("grade"):
            continue  # markdown, and the test cells, which only call the checks
        key = meta["grade_id"] if meta.get("solution") else f"given cell {index}"
        cells[key] = ast.parse(cell_source(cell))
    defined = {node.name: key for key, tree in cells.items() for node in tree.body
               if isinstance(node, (ast.FunctionDef, ast.ClassDef))}
    uses = {key: {defined[n.id] for n in ast.walk(tree)
                  if isinstance(n, ast.Name) and n.id in defined} for key, tree in cells.items()}
    answers = {key for key in cells if not key.startswith("given cell ")}
    out = {}
    args = check_args(lab)
    for test_cell, calls in check_calls(lab).items():
        reach = {defined[a] for c in calls for a in args[c.name] if a in defined}
        todo = list(reach)
        while todo:
            for other in uses[todo.pop()] - reach:
                reach.add(other)
                todo.append(other)
        out[test_cell] = frozenset(reach & answers)
    return out


def mutant_first_failure(lab: str, mutant, seed: int, mode: str = "direct",
                         only_hidden: bool = False):
    """The first failing verdict of the checks of a mutant's test cell (each check visible,
    then hidden, in the order the cell calls them; with ``only_hidden``, the hidden checks
    alone, as they run when the visible ones pass), or None."""
    from rlcourse.checks import run_check

    namespace = mutant_namespace(lab, mutant)
    names = list(dict.fromkeys(c.name for c in check_calls(lab)[mutant.test_cell]
                               if c.hidden or not only_hidden))
    args = check_args(lab)
    for name in names:
        for hidden in (True,) if only_hidden else (False, True):
            verdict = run_check(name, *student_functions(namespace, args[name], mode), seed=seed,
                                hidden=hidden)
            if not verdict.passed:
                return verdict
    return None


@pytest.fixture
def postgres():
    """A throwaway PostgreSQL server on a Unix socket, run as the `postgres` user."""
    import glob
    import os
    import pwd
    import shutil
    import subprocess

    bins = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not bins:
        pytest.skip("PostgreSQL server binaries are not installed (Debian: postgresql)")
    bindir = Path(bins[-1]).parent
    try:
        user = pwd.getpwnam("postgres")
    except KeyError:
        pytest.skip("no postgres user to run the server as")
    import tempfile

    # pytest's own tmp folders are private to root; the server runs as postgres.
    top = Path(tempfile.mkdtemp(prefix="rlcourse-pg-"))
    os.chmod(top, 0o755)
    data, sockets = top / "pgdata", top / "pgsock"
    sockets.mkdir()
    os.chown(sockets, user.pw_uid, user.pw_gid)

    def as_postgres(*cmd):
        return subprocess.run(["setpriv", f"--reuid={user.pw_uid}", f"--regid={user.pw_gid}",
                               "--init-groups", *cmd], capture_output=True, text=True, timeout=120)

    data.mkdir()
    os.chown(data, user.pw_uid, user.pw_gid)
    init = as_postgres(str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres")
    assert init.returncode == 0, init.stderr
    start = as_postgres(str(bindir / "pg_ctl"), "-D", str(data), "-w", "-o",
                        f"-k {sockets} -c listen_addresses=''", "-l", str(data / "log"), "start")
    assert start.returncode == 0, start.stderr + start.stdout
    try:
        made = as_postgres(str(bindir / "createdb"), "-h", str(sockets), "-U", "postgres", "course")
        assert made.returncode == 0, made.stderr
        yield f"postgresql://postgres@/course?host={sockets}"
    finally:
        as_postgres(str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop")
        shutil.rmtree(top, ignore_errors=True)
