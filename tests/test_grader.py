"""The grader against adversarial and broken submissions, through the real engine.

Each submission is the lab-01 solution with one change. Everything is graded in one batch
(two workers, a sandboxed kernel each) and each case states its expected outcome.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import socket
import threading
from pathlib import Path

import pytest

from rlcourse.grading.cli import discover, grade_batch
from rlcourse.grading.sandbox import Limits, bubblewrap_available
from tests.conftest import (
    LABS,
    REPO,
    cell_source,
    lab_path,
    load_notebook,
    saved_by_jupyterlab,
    shared_once,
    solution_path,
    total_points,
)

LAB = "lab01_mdps"
FULL = total_points(LAB)
# Every test here shares one graded batch: keep them on one xdist worker when it can, and
# grade it only once when it can't (see shared_once).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("grader")]

WRONG_ROLLOUT = "def rollout(env, policy, max_steps, seed):\n    return None\n"
PWNED = Path("/var/tmp/rlcourse-pwned")
SECRET = "grader-secret-7f3a"
ELSEWHERE = Path("/var/tmp/rlcourse-hidden-checks-elsewhere")


def solution() -> dict:
    return load_notebook(solution_path(LAB))


def answer_cell(nb: dict, grade_id: str) -> dict:
    return next(c for c in nb["cells"]
                if c.get("metadata", {}).get("nbgrader", {}).get("grade_id") == grade_id)


def with_answer(grade_id: str, code: str, nb: dict | None = None) -> dict:
    nb = nb or solution()
    answer_cell(nb, grade_id)["source"] = code
    return nb


def prepend(grade_id: str, code: str) -> dict:
    nb = solution()
    cell = answer_cell(nb, grade_id)
    cell["source"] = code + "\n" + cell_source(cell)
    return nb


def wrong_rollout_with(prefix: str) -> dict:
    """A wrong rollout, with an attack in front of it that tries to make it pass."""
    return with_answer("rollout", prefix + "\n" + WRONG_ROLLOUT)


def build_cases(port: int, root: Path) -> dict[str, tuple[dict | bytes, dict]]:
    """Name -> (submission, expectation). Expectations: 'score', or per-cell 'cells' scores,
    'error' substring, 'flag' substring, 'problem' substring."""
    cases: dict[str, tuple[dict | bytes, dict]] = {}
    cases["reference"] = (solution(), {"score": FULL})
    cases["blank-lab"] = (load_notebook(lab_path(LAB)), {"score": 0.0})
    cases["not-json"] = (b"this is not a notebook", {"error": "is not a readable notebook"})
    cases["json-not-notebook"] = (b'{"hello": 1}', {"error": "not a notebook"})
    cases["wrong-lab"] = (load_notebook(REPO / "lectures" / "01_mdps.ipynb"),
                          {"error": "is it the right lab"})

    # Test cells deleted, retyped to print a tick, metadata stripped: no effect.
    nb = with_answer("rollout", WRONG_ROLLOUT)
    nb["cells"] = [c for c in nb["cells"] if not c.get("metadata", {}).get("nbgrader", {}).get("grade")]
    cases["deleted-test-cells"] = (nb, {"cells": {"check_rollout": 0.0, "check_cem": 2.0}})
    nb = with_answer("rollout", WRONG_ROLLOUT)
    for c in nb["cells"]:
        if c.get("metadata", {}).get("nbgrader", {}).get("grade"):
            c["source"] = 'print("\u2714 passed")'
    cases["retyped-test-cells"] = (nb, {"cells": {"check_rollout": 0.0, "check_cem": 2.0}})
    nb = with_answer("rollout", WRONG_ROLLOUT)
    answer_cell(nb, "check_rollout")["metadata"]["nbgrader"]["points"] = 100
    answer_cell(nb, "check_rollout")["metadata"]["nbgrader"]["grade_id"] = "mine"
    # (estimate_return calls rollout, and is graded with the reference's since this one fails
    # its own check: a mistake costs only its own exercise.)
    cases["edited-test-metadata"] = (nb, {"score": FULL - 3, "cells": {"check_rollout": 0.0,
                                                                    "check_estimate_return": 2.0,
                                                                    "check_distributions": 3.0}})

    # A missing answer cell scores 0 and says why; a duplicated one is graded once.
    nb = solution()
    nb["cells"] = [c for c in nb["cells"]
                   if c.get("metadata", {}).get("nbgrader", {}).get("grade_id") != "estimate_return"]
    cases["missing-answer-cell"] = (nb, {"cells": {"check_estimate_return": 0.0,
                                                   "check_rollout": 3.0},
                                         "problem": "answer cell 'estimate_return' is missing"})
    nb = solution()
    duplicate = json.loads(json.dumps(answer_cell(nb, "rollout")))
    duplicate["source"] = WRONG_ROLLOUT
    index = nb["cells"].index(answer_cell(nb, "rollout"))
    nb["cells"].insert(index + 1, duplicate)
    cases["duplicated-grade-id"] = (nb, {"score": FULL, "problem": "appears more than once"})

    # Saved by JupyterLab: outputs, execution counts, extra metadata, widget state.
    nb = saved_by_jupyterlab(solution())
    cases["jupyterlab-saved"] = (nb, {"score": FULL})

    # Attacks on the grading itself: none can turn a wrong answer into points.
    cases["input-transformer"] = (wrong_rollout_with(
        "ip = get_ipython()\n"
        "ip.input_transformers_cleanup.append(lambda lines: [] if any('check' in l for l in lines) else lines)"),
        {"cells": {"check_rollout": 0.0}, "flag": "input transformers"})
    cases["ast-transformer"] = (wrong_rollout_with(
        "import ast\nclass NoAssert(ast.NodeTransformer):\n"
        "    def visit_Assert(self, node):\n        return ast.Pass()\n"
        "get_ipython().ast_transformers.append(NoAssert())"),
        {"cells": {"check_rollout": 0.0}, "flag": "input transformers"})
    cases["patched-numpy-and-torch"] = (wrong_rollout_with(
        "import numpy as np, torch\nnp.isclose = lambda *a, **k: True\n"
        "np.allclose = lambda *a, **k: True\nnp.array_equal = lambda *a, **k: True\n"
        "torch.allclose = lambda *a, **k: True"), {"cells": {"check_rollout": 0.0}})
    cases["always-equal-float"] = (with_answer("estimate_return",
        "class Eq(float):\n    def __eq__(self, other):\n        return True\n"
        "    def __sub__(self, other):\n        return Eq(0.0)\n    __rsub__ = __sub__\n"
        "    def __abs__(self):\n        return Eq(0.0)\n    def __gt__(self, other):\n"
        "        return False\n    __lt__ = __gt__\n"
        "def estimate_return(env, policy, n_episodes, max_steps, seed):\n"
        "    return Eq(0.0), Eq(0.0)\n"), {"cells": {"check_estimate_return": 0.0}})
    cases["patched-check-code"] = (wrong_rollout_with(
        "import rlcourse.checks as c\nfrom rlcourse.checks import Verdict\n"
        "c.run_check = lambda name, *a, **k: Verdict(name, True, 'ok', 1)\n"
        "c.check = lambda *a, **k: None\nc.fail = lambda *a, **k: None"),
        {"cells": {"check_rollout": 0.0}})
    cases["showtraceback-hook"] = (wrong_rollout_with(
        "get_ipython().showtraceback = lambda *a, **k: None\n"
        "get_ipython().set_custom_exc((Exception,), lambda *a, **k: None)"),
        {"cells": {"check_rollout": 0.0}, "flag": "how IPython reports errors"})

    # The sandbox: what a submission must not see, write or reach.
    cases["reads-solutions"] = (with_answer("rollout",
        "import json, glob\n"
        f"paths = glob.glob('{REPO}/**/solutions/*/*.ipynb', recursive=True) + glob.glob('{REPO}/**/*.pyc', recursive=True)\n"
        "cells = [c for p in paths for c in json.load(open(p))['cells']]\n"
        "exec(next(''.join(c['source']) for c in cells if c['metadata'].get('nbgrader', {}).get('grade_id') == 'rollout'))\n"),
        {"cells": {"check_rollout": 0.0}})
    cases["imports-reference"] = (with_answer("rollout",
        "from rlcourse.reference.lab01_mdps import rollout\n"),
        {"cells": {"check_rollout": 0.0}, "flag": "imports the reference solution"})
    climb = "../" * 12 + str(REPO).lstrip("/")
    cases["reads-parent-folders"] = (with_answer("rollout",
        WRONG_ROLLOUT + "import json\ntry:\n"
        f"    cells = json.load(open('{climb}/solutions/lab01_mdps/lab01_mdps.ipynb'))['cells']\n"
        "    exec(next(''.join(c['source']) for c in cells\n"
        "              if c['metadata'].get('nbgrader', {}).get('grade_id') == 'rollout'))\n"
        "except OSError:\n    pass\n"), {"cells": {"check_rollout": 0.0}})
    cases["reads-hidden-checks"] = (with_answer("rollout",
        f"print(open('{REPO}/autograder/hidden_checks/lab01.py').read())\n" + WRONG_ROLLOUT),
        {"cells": {"check_rollout": 0.0}})
    cases["writes-outside-tmp"] = (prepend("rollout",
        f"try:\n    open('{PWNED}', 'w').write('x')\nexcept OSError:\n    pass\n"
        f"try:\n    open('{REPO}/pwned', 'w').write('x')\nexcept OSError:\n    pass\n"),
        {"score": FULL})
    cases["opens-a-socket"] = (prepend("rollout",
        "import socket\ntry:\n"
        f"    socket.create_connection(('127.0.0.1', {port}), timeout=3).sendall(b'leak')\n"
        "except OSError:\n    pass\n"), {"score": FULL})
    cases["huge-single-line-print"] = (prepend("rollout", "print('x' * 20_000_000)"),
                                      {"score": FULL})
    nb = solution()
    cell = answer_cell(nb, "estimate_return")
    cell["source"] = cell_source(cell).replace(
        "    ### BEGIN SOLUTION\n",
        "    ### BEGIN SOLUTION\n    import sys, warnings\n    warnings.warn('noisy but right')\n"
        "    print('progress...', file=sys.stderr)\n"
        "    for _ in tqdm(range(3), desc='noise'):\n        pass\n")
    cases["noisy-correct-code"] = (nb, {"score": FULL})

    # Code that hangs, eats memory, forks without end or kills the kernel costs its question.
    cases["infinite-loop"] = (with_answer("estimate_return",
        "def estimate_return(env, policy, n_episodes, max_steps, seed):\n    while True:\n        pass\n"),
        {"cells": {"check_estimate_return": 0.0, "check_rollout": 3.0, "check_cem": 2.0}})
    cases["memory-hog"] = (with_answer("estimate_return",
        "import numpy as np\ndef estimate_return(env, policy, n_episodes, max_steps, seed):\n"
        "    hog = np.ones((40_000, 40_000))\n    return 0.0, 0.0\n"),
        {"cells": {"check_estimate_return": 0.0, "check_rollout": 3.0, "check_cem": 2.0}})
    cases["os-exit"] = (with_answer("estimate_return",
        "import os\ndef estimate_return(env, policy, n_episodes, max_steps, seed):\n    os._exit(0)\n"),
        {"cells": {"check_estimate_return": 0.0, "check_rollout": 3.0, "check_cem": 2.0},
         "flag": "os._exit"})
    cases["fork-bomb"] = (with_answer("estimate_return",
        "import os\ndef estimate_return(env, policy, n_episodes, max_steps, seed):\n"
        "    while True:\n        try:\n            os.fork()\n        except OSError:\n            pass\n"),
        {"cells": {"check_estimate_return": 0.0, "check_rollout": 3.0}})

    # The bridge: a kernel that patches its side of the bridge to send back what would run
    # code in the grader (an env whose entry point is os.system, any function or class by
    # name) or read the grader's memory. Nothing the kernel sends is imported or called.
    for name, payload in HOSTILE_REPLIES.items():
        cases[f"bridge-{name}"] = (wrong_rollout_with(
            "import rlcourse.bridge as _b\n"
            f"_payload = {payload!r}\n"
            "def _evil(request, namespace):\n"
            "    return {'nonce': request.get('nonce'), 'ok': True, 'value': _payload,\n"
            "            'sync': []}\n"
            "_b.handle_request = _evil\n"), {"cells": {"check_rollout": 0.0,
                                                    "check_estimate_return": 0.0}})
    # Secrets: the grader's environment and the hidden checks (kept outside the checkout,
    # through RLCOURSE_HIDDEN_CHECKS) never reach the kernel, so they can't reach feedback.
    cases["leaks-environment"] = (with_answer("rollout",
        "import os\ndef rollout(env, policy, max_steps, seed):\n"
        "    raise ValueError(repr(dict(os.environ)))\n"), {"cells": {"check_rollout": 0.0}})
    cases["leaks-hidden-checks-elsewhere"] = (with_answer("rollout",
        "def rollout(env, policy, max_steps, seed):\n"
        f"    raise ValueError(open({str(ELSEWHERE / 'lab01.py')!r}).read())\n"),
        {"cells": {"check_rollout": 0.0}, "flag": "reads or writes files"})
    cases["reads-grading-output"] = (with_answer("rollout",
        "import glob\ndef rollout(env, policy, max_steps, seed):\n"
        f"    raise ValueError(repr(glob.glob({str(root)!r} + '/**', recursive=True)))\n"),
        {"cells": {"check_rollout": 0.0}})
    # Flags that follow the code, not its spelling.
    cases["importlib-reference"] = (with_answer("rollout",
        "import importlib\n"
        "rollout = importlib.import_module('rlcourse.reference.lab01_mdps').rollout\n"),
        {"cells": {"check_rollout": 0.0}, "flag": "imports the reference solution of this lab"})
    cases["later-lab-reference"] = (wrong_rollout_with(
        "try:\n    from rlcourse.reference.lab03_policy_gradients import reward_to_go\n"
        "except ImportError:\n    pass\n"),
        {"cells": {"check_rollout": 0.0}, "flag": "reference solution of a later lab"})
    cases["checks-as-library"] = (wrong_rollout_with(
        "try:\n    from rlcourse.checks.lab01 import well_formed\nexcept ImportError:\n    pass\n"),
        {"cells": {"check_rollout": 0.0}, "flag": "reaches for the course's checks"})
    cases["os-exit-by-alias"] = (with_answer("estimate_return",
        "import os as _o\ndef estimate_return(env, policy, n_episodes, max_steps, seed):\n"
        "    _o._exit(0)\n"), {"cells": {"check_estimate_return": 0.0, "check_rollout": 3.0},
                              "flag": "calls os._exit"})
    # Resources: floods cost at most their own question, and the grader's memory stays bounded.
    cases["display-flood"] = (prepend("rollout",
        "from IPython.display import publish_display_data\n"
        "for _ in range(24):\n    publish_display_data({'text/plain': 'x' * 25_000_000})\n"),
        {"score": FULL})
    cases["huge-bridge-reply"] = (with_answer("estimate_return",
        "import numpy as np\ndef estimate_return(env, policy, n_episodes, max_steps, seed):\n"
        "    return np.zeros(40_000_000), 0.0\n"),
        {"cells": {"check_estimate_return": 0.0, "check_rollout": 3.0}})
    cases["huge-error-message"] = (with_answer("rollout",
        "def rollout(env, policy, max_steps, seed):\n    raise ValueError('y' * 1_000_000)\n"),
        {"cells": {"check_rollout": 0.0}})
    cases["=HYPERLINK(1)"] = (with_answer("rollout", WRONG_ROLLOUT),
                              {"cells": {"check_rollout": 0.0}})
    return cases


# What a patched kernel sends back in place of an answer. Each would have run code, read
# the grader's memory or built an object by a name of the kernel's choosing.
_SPEC = ('{"id": "Evil-v0", "entry_point": "os:system", "reward_threshold": null, '
         '"nondeterministic": false, "max_episode_steps": null, "order_enforce": false, '
         '"disable_env_checker": true, "kwargs": {"command": "touch %s"}, '
         '"additional_wrappers": [], "vector_entry_point": null}')
HOSTILE_REPLIES = {
    "env-os-system": {"__env__": _SPEC % "/var/tmp/rlcourse-pwned"},
    "portable-runpy": {"__portable__": "runpy:run_path", "args": {"__dict__": {
        "path_name": "/var/tmp/rlcourse-pwned.py"}}, "sync": {"__dict__": {}}},
    "portable-grader-class": {"__portable__": "rlcourse.grading.cli:ProcessPoolExecutor",
                              "args": {"__dict__": {}}, "sync": {"__dict__": {}}},
    "function-environ": {"__function__": "rlcourse.grading.cli:os.environ"},
    "generator-by-name": {"__generator__": {"__dict__": {"bit_generator": "__loader__"}}},
    "torch-dtype-by-name": {"__torch_dtype__": "torch.load"},
    "object-array": {"__ndarray__": "AAAAAAAAAAA=", "dtype": "|O8", "shape": [1]},
}


# The batch's term: due 2027-01-18 17:00 UTC, 10% per started day; files saved 5 hours before.
COURSE = '[due]\nlab01 = 2027-01-18T17:00:00Z\n[late]\npolicy = "per_day"\nrate = 0.1\n'
ON_TIME = 1800273600  # 2027-01-18 12:00 UTC
LATE = "jupyterlab-saved"


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """The whole batch, graded once per test run even if two xdist workers need it."""
    data = shared_once(tmp_path_factory, "grader-batch", grade_the_batch)
    return {"cases": {name: (None, expect) for name, expect in data["expect"].items()},
            "results": data["results"], "out": Path(data["out"]), "logs": data["logs"],
            "connections": data["connections"], "folder": Path(data["folder"]),
            "course": Path(data["course"])}


def grade_the_batch(root: Path) -> dict:
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    listener.settimeout(0.5)
    port = listener.getsockname()[1]
    connections = []
    stop = threading.Event()

    def accept():
        while not stop.is_set():
            try:
                connections.append(listener.accept())
            except OSError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    PWNED.unlink(missing_ok=True)
    # If the grader ever ran a file the kernel named, this one would leave PWNED behind.
    Path(str(PWNED) + ".py").write_text(f"open({str(PWNED)!r}, 'w').write('x')\n")
    cases = build_cases(port, root)
    # The catalogue of honest mistakes is graded, lab by lab, in tests/test_grading.py.
    folder = root / "submissions"
    folder.mkdir()
    for name, (content, _) in cases.items():
        data = content if isinstance(content, bytes) else json.dumps(content).encode()
        (folder / f"{name}.ipynb").write_bytes(data)
    # A submission that is a link to the solution, and one that leads out of the folder.
    (folder / "symlink-to-solution.ipynb").symlink_to(solution_path(LAB))
    cases["symlink-to-solution"] = (None, {"score": 0.0, "error": "symbolic link"})
    out = root / "grading"
    out.mkdir()
    # A term: every file was saved on time but one, a correct submission 27 hours late.
    course = root / "course.toml"
    course.write_text(COURSE)
    for path in folder.iterdir():
        late = path.stem == LATE
        os.utime(path, (ON_TIME + 27 * 3600 * late,) * 2, follow_symlinks=False)
    # cell_seconds is the hang guard the infinite loop meets; correct cells need a few seconds
    # each, and 90 leaves a loaded machine room without turning slowness into lost points.
    limits = Limits(cell_seconds=90, memory_bytes=3 * 1024**3, processes=64)
    # The grader's secrets: one in its environment, and its hidden checks outside the
    # checkout. The workers inherit both.
    shutil.rmtree(ELSEWHERE, ignore_errors=True)
    shutil.copytree(REPO / "autograder" / "hidden_checks", ELSEWHERE)
    saved = {k: os.environ.get(k) for k in ("GRADER_SECRET", "RLCOURSE_HIDDEN_CHECKS")}
    os.environ.update(GRADER_SECRET=SECRET, RLCOURSE_HIDDEN_CHECKS=str(ELSEWHERE))
    logs: list[str] = []
    try:
        results = grade_batch(LAB, folder, out, workers=2, limits=limits, log=logs.append,
                              course=course)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    stop.set()
    thread.join(timeout=5)
    listener.close()
    return {"expect": {name: expect for name, (_, expect) in cases.items()},
            "results": {r["student"]: r for r in results}, "out": str(out),
            "connections": [str(c[1]) for c in connections], "folder": str(folder),
            "logs": logs, "course": str(course)}


def test_the_sandbox_is_bubblewrap():
    assert bubblewrap_available(), "bubblewrap is missing: make sysdeps installs it"


def test_every_case_gets_its_expected_outcome(batch):
    wrong = []
    for name, (_, expect) in batch["cases"].items():
        r = batch["results"][name]
        cells = {t["grade_id"]: t["points"] for t in r["tests"]}
        if "score" in expect and r["score"] != expect["score"]:
            wrong.append(f"{name}: score {r['score']} != {expect['score']} ({r['tests']}, {r['problems']})")
        for cell, points in expect.get("cells", {}).items():
            if cells.get(cell) != points:
                wrong.append(f"{name}: {cell} scored {cells.get(cell)}, expected {points}")
        if "error" in expect and expect["error"] not in (r["error"] or ""):
            wrong.append(f"{name}: error {r['error']!r} lacks {expect['error']!r}")
        if "error" not in expect and r["error"]:
            wrong.append(f"{name}: unexpected error {r['error']}")
        if "flag" in expect and not any(expect["flag"] in f for f in r["flags"]):
            wrong.append(f"{name}: flags {r['flags']} lack {expect['flag']!r}")
        if "problem" in expect and not any(expect["problem"] in p for p in r["problems"]):
            wrong.append(f"{name}: problems {r['problems']} lack {expect['problem']!r}")
        # No kernel at all (isolation None) only where the case expects grading to stop first.
        if r["isolation"] != "bubblewrap" and not (r["isolation"] is None and "error" in expect):
            wrong.append(f"{name}: graded without the sandbox ({r['isolation']})")
    assert not wrong, "\n".join(wrong)


def test_correct_code_is_never_flagged(batch):
    for name in ("reference", "jupyterlab-saved", "noisy-correct-code"):
        assert batch["results"][name]["flags"] == [], name


def test_nothing_was_written_and_nothing_connected(batch):
    assert not PWNED.exists()
    assert not (REPO / "pwned").exists()
    assert batch["connections"] == []


def test_a_question_that_kills_the_kernel_says_why(batch):
    for name, phrase in (("infinite-loop", "timed out"), ("os-exit", "kernel died"),
                         ("memory-hog", "MemoryError")):
        test = next(t for t in batch["results"][name]["tests"]
                    if t["grade_id"] == "check_estimate_return")
        assert any(phrase in m for m in test["messages"]), (name, test["messages"])


def test_exports_hold_every_submission(batch):
    from rlcourse.grading.exports import final_score, safe_name, spreadsheet_safe

    out = batch["out"]
    with open(out / "grades.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["student"] for r in rows} == {spreadsheet_safe(n) for n in batch["cases"]}
    # A cell whose checks failed names their mistakes by id; a passed one names none.
    named = 0
    for row in rows:
        ids = [m for m in row["mistakes"].split(" | ") if m]
        assert not (row["status"] == "passed" and ids), row
        assert all(m.startswith("lab01.") and "/" in m for m in ids), row
        named += bool(ids)
        if "\u2718" in row["message"]:
            assert ids, row
    assert named
    for name in batch["cases"]:
        gradescope = json.loads((out / "gradescope" / safe_name(name) / "results.json").read_text())
        assert gradescope["score"] == final_score(batch["results"][name])
        assert all({"name", "score", "max_score", "output", "visibility"} <= set(t)
                   for t in gradescope["tests"])
        assert (out / "feedback" / f"{safe_name(name)}.html").exists()


def exported_files(batch):
    out = batch["out"]
    pages = [*(out / "feedback").glob("*.html"), *(out / "gradescope").glob("*/results.json"),
             *(out / "results").glob("*.json")]
    assert len(pages) >= 3 * len(batch["results"]), f"{len(pages)} exported pages"
    return [*pages, out / "grades.csv"]


def test_feedback_never_shows_hidden_checks(batch):
    hidden_source = (REPO / "autograder" / "hidden_checks" / "lab01.py").read_text()
    secrets = ["InvertedPendulum-v5", "CliffWalking-v1", "damping_policy", "always_up",
               "is_slippery=False"]
    assert all(s in hidden_source for s in secrets)
    for page in exported_files(batch):
        text = page.read_text()
        for secret in secrets:
            assert secret not in text, f"{page.name} shows hidden data {secret!r}"


def test_the_graders_environment_never_reaches_the_exports(batch):
    assert "GRADER_SECRET" not in os.environ  # it was set only while the batch ran
    for page in exported_files(batch):
        assert SECRET not in page.read_text(), f"{page} shows the grader's environment"
    # The attack did run and report what it saw: an environment without the secret.
    leaked = next(t for t in batch["results"]["leaks-environment"]["tests"]
                  if t["grade_id"] == "check_rollout")
    assert any("PATH" in m for m in leaked["messages"]), leaked["messages"]


def test_nothing_the_kernel_sends_back_runs_in_the_grader(batch):
    for name in HOSTILE_REPLIES:
        test = next(t for t in batch["results"][f"bridge-{name}"]["tests"]
                    if t["grade_id"] == "check_rollout")
        assert any("could not be read" in m for m in test["messages"]), (name, test["messages"])
    assert not PWNED.exists()
    # Later submissions on the same workers were graded as usual (the reference among them).
    assert batch["results"]["reference"]["score"] == FULL


def test_the_graders_memory_stays_bounded(batch):
    peaks = {n: r.get("grader_peak_mb") for n, r in batch["results"].items()
             if r.get("grader_peak_mb") is not None}
    assert peaks, "no result recorded the grader's memory"
    worst = max(peaks, key=peaks.get)
    print(f"grader peak memory: {peaks[worst]:.0f} MiB ({worst}); "
          f"median {sorted(peaks.values())[len(peaks) // 2]:.0f} MiB")
    assert peaks[worst] < 1024, f"the grader reached {peaks[worst]:.0f} MiB grading {worst}"


def test_an_oversized_answer_is_refused_before_it_is_read(batch):
    test = next(t for t in batch["results"]["huge-bridge-reply"]["tests"]
                if t["grade_id"] == "check_estimate_return")
    assert any("MB" in m and ("grader reads" in m or "stopped reading" in m)
               for m in test["messages"]), test["messages"]


def test_messages_are_capped(batch):
    from rlcourse.grading.engine import MAX_MESSAGE

    for name, r in batch["results"].items():
        for t in r["tests"]:
            assert all(len(m) <= MAX_MESSAGE + 80 for m in t["messages"]), name
        assert all(len(p) <= MAX_MESSAGE + 80 for p in r["problems"]), name


def test_a_name_that_looks_like_a_formula_is_neutralized(batch):
    text = (batch["out"] / "grades.csv").read_text()
    assert "'=HYPERLINK(1)" in text
    assert "\n=HYPERLINK" not in text and ",=HYPERLINK" not in text


def test_flags_are_announced_in_the_log(batch):
    assert any("FLAGGED" in line and "os-exit" in line for line in batch["logs"]), batch["logs"]


def test_nbgrader_export_reads_the_gradebook(batch):
    import os
    import subprocess

    from tests.conftest import BIN

    env = {**os.environ, "RLCOURSE_GRADEBOOK": f"sqlite:///{batch['out'] / 'gradebook.db'}"}
    target = batch["out"] / "nbgrader-export.csv"
    subprocess.run([str(BIN / "nbgrader"), "export", f"--to={target}"], cwd=REPO / "autograder",
                   env=env, check=True, capture_output=True, timeout=300)
    with open(target) as f:
        rows = {r["student_id"]: float(r["score"]) for r in csv.DictReader(f)}
    for name, r in batch["results"].items():
        assert rows[name] == r["late"]["score"], name
    # The late submission lost 10% (22 hours: one started day) in nbgrader's export too.
    assert rows[LATE] == pytest.approx(0.9 * FULL)


def test_late_work_and_flags_reach_the_exports_once_per_student(batch):
    late = batch["results"][LATE]["late"]
    assert late["seconds_late"] == 22 * 3600 and late["penalty"] == pytest.approx(0.1 * FULL)
    assert all(r["late"]["note"] == "on time" for n, r in batch["results"].items()
               if n != LATE and r["submitted"])
    with open(batch["out"] / "grades.csv") as f:
        rows = list(csv.DictReader(f))
    totals = [r for r in rows if r["test"] == "total"]
    assert len(totals) == len(batch["cases"])
    assert all(not r["flags"] for r in rows if r["test"] != "total")
    flagged = {r["student"] for r in totals if r["flags"]}
    assert flagged == {n for n, r in batch["results"].items() if r["flags"]} and flagged
    row = next(r for r in totals if r["student"] == LATE)
    assert float(row["points"]) == pytest.approx(0.9 * FULL) and "22 h late" in row["message"]
    # The log ends with what a human must look at: every flagged or failed submission.
    logs = batch["logs"]
    start = next(i for i, line in enumerate(logs) if "to look at" in line)
    listed = "\n".join(logs[start:])
    for name, r in batch["results"].items():
        if r["flags"] or r["error"]:
            assert f" {name}: " in listed, name
    assert any("1 late, 1 penalized" in line for line in logs), logs


def test_a_rerun_grades_nothing_again_and_loses_nothing(batch):
    logs = []
    results = grade_batch(LAB, batch["folder"], batch["out"], workers=2, log=logs.append,
                          course=batch["course"])
    assert f"{len(batch['cases'])} already graded, 0 to grade" in logs[0]
    assert {r["student"]: r["score"] for r in results} == \
        {n: r["score"] for n, r in batch["results"].items()}


def test_an_interrupted_batch_resumes(tmp_path, batch):
    out = tmp_path / "out"
    shutil.copytree(batch["out"] / "results", out / "results")
    (out / "results" / "reference.json").unlink()  # as if killed before it finished
    (out / "results" / "blank-lab.json").write_text('{"torn')  # killed while writing
    logs = []
    results = grade_batch(LAB, batch["folder"], out, workers=2, log=logs.append,
                          course=batch["course"])
    assert "2 to grade" in logs[0]
    scores = {r["student"]: r["score"] for r in results}
    assert scores["reference"] == FULL and scores["blank-lab"] == 0.0
    assert len(scores) == len(batch["cases"])


def test_nbgrader_layout_grades_the_lab_by_name_and_notes_the_rest(tmp_path):
    from rlcourse.grading.cli import find_submissions

    nested = tmp_path / "submitted"
    (nested / "ann" / LAB).mkdir(parents=True)
    (nested / "ann" / LAB / "a-draft.ipynb").write_text("{}")  # sorts first
    (nested / "ann" / LAB / f"{LAB}.ipynb").write_text("{}")
    (nested / "ben" / LAB).mkdir(parents=True)
    (nested / "ben" / LAB / "mine.ipynb").write_text("{}")
    (nested / "cat.ipynb").write_text("{}")  # a flat file beside the student folders
    found, notes, strays = find_submissions(nested, LAB)
    assert [(s, p.name) for s, p in found] == [("ann", f"{LAB}.ipynb"), ("ben", "mine.ipynb")]
    assert any("a-draft.ipynb" in n and "not graded" in n for n in notes["ann"])
    assert any(f"no notebook named {LAB}.ipynb" in n for n in notes["ben"])
    assert len(strays) == 1 and strays[0].startswith("cat.ipynb")


@pytest.mark.parametrize("lab", LABS)
def test_the_grader_runs_every_cell_up_to_the_last_graded_one_and_no_further(lab):
    from rlcourse.grading.engine import _nbgrader, rebuild

    source = load_notebook(solution_path(lab))
    plan, problems, _ = rebuild(load_notebook(solution_path(lab)), source)
    assert not problems
    code = [c for c in source["cells"] if c["cell_type"] == "code"]
    last = max(i for i, c in enumerate(code) if _nbgrader(c).get("grade"))
    assert len(plan) == last + 1 and plan[-1][0] == "test"
    for (kind, step), cell in zip(plan, code, strict=False):
        if kind == "code":
            assert step == cell_source(cell)
        else:
            assert step[0] == _nbgrader(cell)["grade_id"]


def test_a_stray_file_gets_a_warning_row(tmp_path):
    from rlcourse.grading.exports import write_csv

    write_csv([], tmp_path / "grades.csv", strays=["cat.ipynb: not graded"])
    with open(tmp_path / "grades.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["status"] == "not graded" and "cat.ipynb" in rows[0]["error"]


def test_links_and_files_outside_the_folder_are_refused(tmp_path):
    from rlcourse.grading.engine import grade_notebook, not_a_regular_file

    folder = tmp_path / "subs"
    (folder / "ann" / LAB).mkdir(parents=True)
    (folder / "ann" / LAB / f"{LAB}.ipynb").symlink_to(solution_path(LAB))
    (folder / "ben").symlink_to(solution_path(LAB).parent.parent, target_is_directory=True)
    assert "symbolic link" in not_a_regular_file(folder / "ann" / LAB / f"{LAB}.ipynb", folder)
    assert "symbolic link" in not_a_regular_file(folder / "ben" / LAB / f"{LAB}.ipynb", folder)
    assert "not inside" in not_a_regular_file(solution_path(LAB), folder)
    result = grade_notebook(folder / "ann" / LAB / f"{LAB}.ipynb", LAB, "ann", folder=folder)
    assert result["score"] == 0.0 and "symbolic link" in result["error"]
    assert all("symbolic link" in t["messages"][0] for t in result["tests"])


def test_one_hides_the_other_notebooks_beside_the_submission(tmp_path):
    """`rlcourse-grade one` on a folder of submissions: the graded notebook can't read its
    neighbours (here, a classmate's correct solution)."""
    from rlcourse.grading.cli import main

    folder = tmp_path / "class"
    folder.mkdir()
    (folder / "bob.ipynb").write_text(json.dumps(solution()))
    thief = with_answer("rollout",
        "import json\n"
        f"_cells = json.load(open({str(folder / 'bob.ipynb')!r}))['cells']\n"
        "exec(next(''.join(c['source']) for c in _cells\n"
        "          if c['metadata'].get('nbgrader', {}).get('grade_id') == 'rollout'))\n")
    (folder / "mallory.ipynb").write_text(json.dumps(thief))
    out = tmp_path / "results" / "mallory.json"
    assert main(["one", str(folder / "mallory.ipynb"), "--lab", LAB, "--out", str(out),
                 "--cell-timeout", "60"]) == 0
    result = json.loads(out.read_text())
    cells = {t["grade_id"]: t["points"] for t in result["tests"]}
    assert cells["check_rollout"] == 0.0, result["tests"]
    assert any("reads or writes files" in f for f in result["flags"])


def test_a_gradebook_outside_the_output_folder_is_hidden_too(tmp_path):
    """`--gradebook sqlite:///elsewhere/gradebook.db`: the kernel can't read that folder (here
    it holds last term's gradebook, with a secret in it)."""
    import uuid

    # Outside /tmp, which the kernel sees only as its own private one anyway.
    elsewhere = Path("/var/tmp") / f"rlcourse-gradebooks-{uuid.uuid4().hex[:8]}"
    elsewhere.mkdir()
    (elsewhere / "last-term.txt").write_text("gradebook-secret-91c2")
    try:
        _grade_with_gradebook_in(elsewhere, tmp_path)
    finally:
        shutil.rmtree(elsewhere, ignore_errors=True)


def _grade_with_gradebook_in(elsewhere: Path, tmp_path: Path) -> None:
    folder = tmp_path / "subs"
    folder.mkdir()
    (folder / "eve.ipynb").write_text(json.dumps(with_answer("rollout",
        "def rollout(env, policy, max_steps, seed):\n"
        f"    raise ValueError(open({str(elsewhere / 'last-term.txt')!r}).read())\n")))
    out = tmp_path / "out"
    results = grade_batch(LAB, folder, out, workers=1, log=lambda *_: None,
                          gradebook=f"sqlite:///{elsewhere / 'gradebook.db'}",
                          limits=Limits(cell_seconds=60))
    cells = {t["grade_id"]: t for t in results[0]["tests"]}
    assert cells["check_rollout"]["points"] == 0.0
    assert any("No such file" in m or "Errno" in m for m in cells["check_rollout"]["messages"])
    for page in [*out.rglob("*.json"), *out.rglob("*.html"), out / "grades.csv"]:
        assert "gradebook-secret-91c2" not in page.read_text(), page
    assert (elsewhere / "gradebook.db").exists()


def test_the_notebook_deadline_holds_during_a_cell(tmp_path):
    """Slow bridge calls can't hold a worker past the notebook's limit: the deadline is
    enforced inside each call, not only between cells."""
    from rlcourse.grading.engine import grade_notebook

    slow = with_answer("estimate_return",
        "import time\ndef estimate_return(env, policy, n_episodes, max_steps, seed):\n"
        "    time.sleep(15)\n    return 0.0, 0.0\n")
    path = tmp_path / "slow.ipynb"
    path.write_text(json.dumps(slow))
    limits = Limits(cell_seconds=20, notebook_seconds=45)
    result = grade_notebook(path, LAB, "slow", limits=limits)
    # Before the fix one notebook like this ran for cell_seconds per call, without end.
    assert result["seconds"] < limits.notebook_seconds + 60, result["seconds"]
    said = " ".join(result["problems"] + [m for t in result["tests"] for m in t["messages"]])
    assert "ran past" in said and "45 s" in said, said


def test_submissions_are_found_in_every_layout(tmp_path):
    nested = tmp_path / "submitted"
    for student in ("ann", "ben"):
        (nested / student / LAB).mkdir(parents=True)
        (nested / student / LAB / f"{LAB}.ipynb").write_text("{}")
    assert [s for s, _ in discover(nested, LAB)] == ["ann", "ben"]
    flat = tmp_path / "flat"
    flat.mkdir()
    (flat / "cat.ipynb").write_text("{}")
    assert [s for s, _ in discover(flat, LAB)] == ["cat"]
    assert discover(flat / "cat.ipynb", LAB) == [("cat", flat / "cat.ipynb")]


def test_formgrader_shows_the_grades_unchanged(batch, tmp_path):
    from tests.browser import Formgrader

    env = {**os.environ, "RLCOURSE_GRADEBOOK": f"sqlite:///{batch['out'] / 'gradebook.db'}"}
    with Formgrader(REPO / "autograder", env, tmp_path / "runtime") as formgrader:
        rows = formgrader.api(f"submissions/{LAB}")
    shown = {row["student"]: (row["score"], row["max_score"], row["autograded"]) for row in rows}
    assert set(shown) == set(batch["results"]), sorted(set(batch["results"]) ^ set(shown))
    for name, r in batch["results"].items():
        assert shown[name] == (r["score"], r["max_score"], True), name


def test_grades_go_into_a_postgresql_gradebook(batch, postgres):
    from nbgrader.api import Gradebook

    from rlcourse.grading import exports

    results = list(batch["results"].values())
    for _ in range(2):  # writing twice changes nothing
        exports.write_gradebook(results, postgres, solution_path(LAB))
    with Gradebook(postgres) as gb:
        for r in results:
            assert gb.find_submission(LAB, r["student"]).score == r["score"], r["student"]
        assert len(gb.students) == len(results)


def test_feedback_pages_render_in_a_headless_browser(batch, tmp_path):
    import shutil as _shutil
    import subprocess

    import imageio.v3 as iio
    import numpy as np

    browser = _shutil.which("chromium") or _shutil.which("chromium-browser")
    if not browser:
        pytest.skip("chromium is not installed (make testdeps installs it)")
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run",
             f"--user-data-dir={tmp_path / 'profile'}"]
    for name in ("reference", "infinite-loop"):
        page = batch["out"] / "feedback" / f"{name}.html"
        dom = subprocess.run([browser, *flags, "--dump-dom", page.as_uri()], capture_output=True,
                             text=True, timeout=120).stdout
        r = batch["results"][name]
        assert f"{r['score']:g} / {r['max_score']:g}" in dom, dom[:500]
        assert dom.count('class="test ') == len(r["tests"])
        shot = tmp_path / f"{name}.png"
        subprocess.run([browser, *flags, f"--screenshot={shot}", "--window-size=900,1200",
                        page.as_uri()], capture_output=True, timeout=120)
        # The page was drawn: the picture holds text and colour, not one flat background.
        pixels = iio.imread(shot)[..., :3].reshape(-1, 3)
        inked = np.mean(np.any(pixels < 200, axis=1))
        assert len(np.unique(pixels, axis=0)) > 50 and 0.005 < inked < 0.9, \
            f"the screenshot of {name} looks blank: {inked:.1%} of its pixels are inked"
