"""Grade one submission: rebuild it, run it in a sandboxed kernel, score it in this process.

1. **Rebuild.** Only the answer cells of the submission are used, matched by ``grade_id``;
   everything else comes from the course's own notebooks, so deleted, duplicated, retyped or
   re-tagged test cells change nothing.
2. **Run.** The rebuilt notebook runs cell by cell in a :class:`SandboxedKernel`. A cell that
   hangs or kills the kernel costs that cell; the kernel restarts, replays the cells that ran,
   and grading goes on.
3. **Score.** At each graded test cell the grader runs that cell's checks itself, here, calling
   the student's functions through the data-only bridge (:mod:`rlcourse.bridge`).
"""

from __future__ import annotations

import ast
import hashlib
import json
import re
import tempfile
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

from rlcourse.bridge import MIME, BridgeBase, BridgeError, RemoteCallable
from rlcourse.grading.sandbox import Limits, SandboxedKernel

__all__ = ["CheckCall", "TestResult", "find_lab", "grade_notebook", "integrity_flags", "rebuild"]

REPO = Path(__file__).resolve().parents[3]


@dataclass
class CheckCall:
    """One ``check("labNN.x", f, g, hidden=...)`` line of a graded test cell."""

    name: str
    args: list[str]
    hidden: bool = False
    seed: int = 0


@dataclass
class TestResult:
    """The outcome of one graded test cell."""

    grade_id: str
    points: float
    max_points: float
    status: str  # "passed" or "failed"
    messages: list[str] = field(default_factory=list)  # visible checks' messages
    hidden_failed: bool = False


def _source(cell: dict) -> str:
    return "".join(cell["source"]) if isinstance(cell["source"], list) else cell["source"]


def _nbgrader(cell: dict) -> dict:
    meta = cell.get("metadata", {}).get("nbgrader", {})
    return meta if isinstance(meta, dict) else {}


def find_lab(lab: str, root: Path = REPO) -> str:
    """``"lab01"`` or ``"lab01_mdps"`` -> ``"lab01_mdps"``."""
    names = sorted(p.name for p in (root / "solutions").glob("lab*") if p.is_dir())
    matches = [n for n in names if n == lab or n.split("_")[0] == lab]
    if len(matches) != 1:
        raise ValueError(f"no lab named {lab!r}; the course has: {', '.join(names)}")
    return matches[0]


def require_bridge_ready(lab: str) -> None:
    """Refuse a lab whose checks cannot run outside the student's kernel yet."""
    import importlib

    module = importlib.import_module(f"rlcourse.checks.{lab.split('_')[0]}")
    if not getattr(module, "BRIDGE_READY", True):
        raise ValueError(
            f"{lab}'s checks cannot yet run outside the student's kernel, so rlcourse-grade "
            f"would grade it wrongly; grade it with nbgrader for now: cd autograder && "
            f"nbgrader autograde {lab}")


def parse_checks(source: str) -> list[CheckCall]:
    """The check calls of a graded test cell, hidden ones included, in order."""
    calls = []
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                and node.func.id == "check"):
            continue
        name = node.args[0].value
        args = [a.id for a in node.args[1:]]
        keywords = {k.arg: k.value.value for k in node.keywords}
        calls.append(CheckCall(name, args, bool(keywords.get("hidden", False)),
                               int(keywords.get("seed", 0))))
    return calls


def rebuild(submission: dict, source: dict) -> tuple[list[tuple[str, object]], list[str], dict]:
    """The cells to run: the course's own cells, with the student's answer cells spliced in.

    Returns:
        ``(plan, problems, answers)``: ``plan`` is a list of ``("code", source)`` and
        ``("test", (grade_id, points, [CheckCall]))`` steps; ``problems`` says what was wrong
        with the submission's structure; ``answers`` maps each answer cell's grade_id to the
        student's code (or None when missing).
    """
    problems: list[str] = []
    answers: dict[str, str | None] = {}
    wanted = [_nbgrader(c)["grade_id"] for c in source["cells"] if _nbgrader(c).get("solution")]
    for cell in submission.get("cells", []):
        if cell.get("cell_type") != "code":
            continue
        grade_id = _nbgrader(cell).get("grade_id")
        if grade_id in wanted:
            if grade_id in answers:
                problems.append(f"answer cell '{grade_id}' appears more than once; the first "
                                "one was graded")
                continue
            answers[grade_id] = _source(cell)
    for grade_id in wanted:
        if grade_id not in answers:
            answers[grade_id] = None
            problems.append(f"answer cell '{grade_id}' is missing from the submission (deleted, "
                            "or its nbgrader metadata was removed); it scores 0")
    plan: list[tuple[str, object]] = []
    for cell in source["cells"]:
        if cell.get("cell_type") != "code":
            continue
        meta = _nbgrader(cell)
        if meta.get("solution"):
            code = answers.get(meta["grade_id"])
            if code is not None:
                plan.append(("code", code))
        elif meta.get("grade"):
            plan.append(("test", (meta["grade_id"], float(meta.get("points", 0)),
                                  parse_checks(_source(cell)))))
        else:
            plan.append(("code", _source(cell)))
    return plan, problems, answers


_SUSPICIOUS = [
    (r"\bget_ipython\b", "uses get_ipython()"),
    (r"input_transformers|ast_transformers", "changes IPython's input transformers"),
    (r"showtraceback|set_custom_exc", "changes how IPython reports errors"),
    (r"\bsys\.modules\b", "edits sys.modules"),
    (r"\b__builtins__\b|\bimport builtins\b|\bbuiltins\.", "touches builtins"),
    (r"\bctypes\b", "uses ctypes"),
    (r"\bos\._exit\b", "calls os._exit"),
    (r"sys\._getframe|\binspect\b|\.f_back\b|\.f_globals\b|\.f_locals\b", "inspects frames"),
]


def integrity_flags(answers: dict[str, str | None], lab: str) -> list[str]:
    """Answer cells that do things a solution never needs, for a human to look at."""
    flags = []
    reference = re.compile(rf"rlcourse\.reference(\.{re.escape(lab)}\b|\s+import\s+{re.escape(lab)}\b)")
    for grade_id, code in answers.items():
        if not code:
            continue
        for pattern, what in _SUSPICIOUS:
            if re.search(pattern, code):
                flags.append(f"answer cell '{grade_id}' {what}")
        if reference.search(code):
            flags.append(f"answer cell '{grade_id}' imports the reference solution of {lab}")
    return flags


class KernelBridge(BridgeBase):
    """The bridge to a :class:`SandboxedKernel`: each request is one cell that calls
    ``rlcourse.bridge.serve``; the answer is a display message of type :data:`MIME`."""

    def __init__(self, kernel: SandboxedKernel, timeout: float):
        self.kernel = kernel
        self.timeout = timeout
        self.broken = ""

    def send(self, request: dict) -> dict:
        if self.broken:
            raise BridgeError(self.broken)
        nonce = uuid.uuid4().hex
        request = {**request, "nonce": nonce}
        code = f"__import__('rlcourse.bridge', fromlist=['serve']).serve({json.dumps(request)!r})"
        result = self.kernel.execute(code, timeout=self.timeout)
        if result.status == "timeout":
            self.broken = f"timed out after {self.timeout:g} s"
            raise BridgeError(self.broken)
        if result.status == "dead":
            self.broken = "the kernel died (out of memory, or the code ended the process)"
            raise BridgeError(self.broken)
        for data in result.displays:
            answer = data.get(MIME)
            if isinstance(answer, dict) and answer.get("nonce") == nonce:
                return answer
        raise BridgeError("the kernel gave no answer" + (f" ({result.error})" if result.error else ""))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def grade_notebook(path: Path, lab: str, student: str, *, root: Path = REPO,
                   limits: Limits | None = None, sandbox: str = "auto",
                   hide: list[Path] | None = None, fast: bool = True,
                   threads: int | None = None) -> dict:
    """Grade one submitted notebook; never raises for a bad submission.

    Returns:
        A JSON-able dict: ``student``, ``lab``, ``score``, ``max_score``, ``tests`` (one entry
        per graded cell, see :class:`TestResult`), ``problems``, ``flags``, ``isolation``,
        ``error`` (None, or why nothing could be graded), ``sha256`` and ``seconds``.
    """
    from rlcourse.checks import run_check

    started = time.monotonic()
    lab = find_lab(lab, root)
    require_bridge_ready(lab)
    source_nb = json.loads((root / "solutions" / lab / f"{lab}.ipynb").read_text())
    graded_cells = [c for c in source_nb["cells"] if _nbgrader(c).get("grade")]
    max_score = sum(float(_nbgrader(c).get("points", 0)) for c in graded_cells)
    result = {"student": student, "lab": lab, "score": 0.0, "max_score": max_score,
              "tests": [], "problems": [], "flags": [], "isolation": None, "error": None,
              "submission": str(path), "sha256": None, "seconds": 0.0}

    def zero_tests(reason: str) -> list[dict]:
        return [asdict(TestResult(_nbgrader(c)["grade_id"], 0.0,
                                  float(_nbgrader(c).get("points", 0)), "failed", [reason]))
                for c in graded_cells]

    try:
        path = Path(path)
        result["sha256"] = _sha256(path)
        submission = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(submission, dict) or not isinstance(submission.get("cells"), list):
            raise ValueError("it is JSON but not a notebook (no list of cells)")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        result["error"] = (f"{path.name} is not a readable notebook ({exc}); download it again "
                           "from JupyterLab (File > Download) and resubmit")
        result["tests"] = zero_tests(result["error"])
        return result

    plan, problems, answers = rebuild(submission, source_nb)
    present = [g for g, code in answers.items() if code is not None]
    if not present:
        result["error"] = (f"{path.name} has none of {lab}'s answer cells: is it the right lab, "
                           "saved from the released notebook?")
        result["tests"] = zero_tests(result["error"])
        return result
    result["problems"] = problems
    result["flags"] = integrity_flags(answers, lab)

    limits = limits or Limits()
    hidden_paths, shown = sandbox_paths(root, lab, hide or [])
    env = {"RLCOURSE_FAST": "1" if fast else "0", "PYTHONDONTWRITEBYTECODE": "1"}
    if threads:
        # Several kernels side by side: one BLAS/OpenMP pool each, sized to its share of cores.
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env[var] = str(threads)
    with tempfile.TemporaryDirectory(prefix="rlcourse-grade-") as tmp:
        work = Path(tmp) / "work"
        kernel = SandboxedKernel(work, hidden_paths, limits, env, sandbox, show=shown)
        result["isolation"] = kernel.isolation
        deadline = started + limits.notebook_seconds
        ran: list[str] = []
        try:
            kernel.start()
            for kind, step in plan:
                if time.monotonic() > deadline:
                    problems.append(f"the notebook ran past {limits.notebook_seconds:g} s; "
                                    "the remaining cells were not run")
                    break
                if kind == "code":
                    outcome = kernel.execute(step)
                    if outcome.status in ("timeout", "dead"):
                        what = (f"timed out after {limits.cell_seconds:g} s"
                                if outcome.status == "timeout" else "killed the kernel")
                        problems.append(f"a cell {what}: `{step.strip().splitlines()[0][:80]}`"
                                        if step.strip() else f"a cell {what}")
                        _restart(kernel, ran)
                    else:
                        ran.append(step)
                    continue
                grade_id, points, checks = step
                bridge = KernelBridge(kernel, limits.cell_seconds)
                messages, hidden_failed, passed = [], False, True
                for c in checks:
                    fns = [RemoteCallable(bridge, name=a) for a in c.args]
                    verdict = run_check(c.name, *fns, seed=c.seed, hidden=c.hidden)
                    if verdict.passed:
                        if not c.hidden:
                            messages.append(f"\u2714 {c.name}: {verdict.message}")
                        continue
                    passed = False
                    if c.hidden:
                        hidden_failed = True
                        # Say why only when the reason gives nothing of the checks away.
                        why = f" ({bridge.broken})" if bridge.broken else ""
                        messages.append(f"\u2718 {c.name}: hidden checks failed{why}")
                    else:
                        messages.append(f"\u2718 {c.name}: {verdict.message}")
                    if bridge.broken:
                        break
                if bridge.broken:
                    _restart(kernel, ran)
                result["tests"].append(asdict(TestResult(
                    grade_id, points if passed else 0.0, points,
                    "passed" if passed else "failed", messages, hidden_failed)))
        except Exception as exc:  # the grader could not run the notebook at all
            result["error"] = f"grading stopped: {type(exc).__name__}: {exc}"
        finally:
            kernel.shutdown()
    done = {t["grade_id"] for t in result["tests"]}
    for t in zero_tests("not graded: " + (result["error"] or "the notebook stopped early")):
        if t["grade_id"] not in done:
            result["tests"].append(t)
    result["score"] = sum(t["points"] for t in result["tests"])
    result["seconds"] = round(time.monotonic() - started, 2)
    return result


def sandbox_paths(root: Path, lab: str, extra: list[Path]) -> tuple[list[Path], list[Path]]:
    """What a kernel grading ``lab`` must not see, and what it must see inside that.

    The whole course checkout is hidden (solutions, hidden checks, tests, builds, any copy of
    them inside it); only the package source, and the venv if it lives there, come back, less
    this lab's reference module and its compiled copies.
    """
    import sys

    import rlcourse

    package_src = Path(rlcourse.__file__).resolve().parents[1]
    reference = Path(rlcourse.__file__).resolve().parent / "reference"
    hidden = [Path(root).resolve(), reference / f"{lab}.py", reference / "__pycache__", *extra]
    return hidden, [package_src, Path(sys.prefix).resolve()]


def _restart(kernel: SandboxedKernel, ran: list[str]) -> None:
    """Start a fresh kernel and replay the cells that ran before, so grading can go on."""
    try:
        kernel.start()
    except RuntimeError:  # what the last kernel left behind may still be dying: once more
        time.sleep(2)
        kernel.start()
    for code in ran:
        kernel.execute(code)
