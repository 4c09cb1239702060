"""Grade one submission: rebuild it, run it in a sandboxed kernel, score it in this process.

1. **Rebuild.** Only the answer cells of the submission are used, matched by ``grade_id``;
   everything else comes from the course's own notebooks, so deleted, duplicated, retyped or
   re-tagged test cells change nothing.
2. **Run.** The rebuilt notebook runs cell by cell in a :class:`SandboxedKernel`. A cell that
   hangs or kills the kernel costs that cell; the kernel restarts, replays the cells that ran,
   and grading goes on.
3. **Score.** At each graded test cell the grader runs that cell's checks itself, here, calling
   the student's functions through the data-only bridge (:mod:`rlcourse.bridge`).

The cells after the last graded cell (a lab's closing experiments) are not run: they can't
change a score, and they are most of a notebook's time in some labs.
"""

from __future__ import annotations

import ast
import datetime
import hashlib
import json
import os
import re
import tempfile
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

from rlcourse.bridge import MIME, BridgeBase, BridgeError, RemoteCallable, reply_too_large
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
    # The failed checks' mistake ids, "labNN.check/slug", hidden ones included: for the
    # instructor's tables, never shown to the student as a hidden check's reason.
    mistakes: list[str] = field(default_factory=list)


def _source(cell: dict) -> str:
    return "".join(cell["source"]) if isinstance(cell["source"], list) else cell["source"]


def _nbgrader(cell: dict) -> dict:
    meta = cell.get("metadata", {}).get("nbgrader", {})
    return meta if isinstance(meta, dict) else {}


def exercise_titles(notebook: dict) -> dict[str, str]:
    """Each graded cell's exercise title, from the markdown headings above it: the section
    (``## (a) ...``), with the sub-heading under it when there is one."""
    stack: dict[int, str] = {}
    titles = {}
    for cell in notebook.get("cells", []):
        if cell.get("cell_type") == "markdown":
            for line in _source(cell).splitlines():
                match = re.match(r"(#{1,6})\s+(.*\S)", line)
                if match:
                    level = len(match.group(1))
                    stack = {k: v for k, v in stack.items() if k < level}
                    stack[level] = match.group(2).replace("`", "")
        meta = _nbgrader(cell)
        if meta.get("grade") and meta.get("grade_id"):
            parts = [stack[k] for k in sorted(stack) if k >= 2]
            titles[meta["grade_id"]] = ": ".join(parts[:2]) if parts else meta["grade_id"]
    return titles


def find_lab(lab: str, root: Path = REPO) -> str:
    """``"lab01"`` or ``"lab01_mdps"`` -> ``"lab01_mdps"``."""
    names = sorted(p.name for p in (root / "solutions").glob("lab*") if p.is_dir())
    matches = [n for n in names if n == lab or n.split("_")[0] == lab]
    if len(matches) != 1:
        raise ValueError(f"no lab named {lab!r}; the course has: {', '.join(names)}")
    return matches[0]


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
    """The cells to run: the course's own cells, with the student's answer cells spliced in,
    up to the last graded cell.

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
    # The cells after the last graded cell (the experiments) can't change a score: not run.
    tests = [i for i, (kind, _) in enumerate(plan) if kind == "test"]
    if tests:
        plan = plan[: tests[-1] + 1]
    return plan, problems, answers


# The second net: patterns in the text of an answer cell, for what the AST walk can't see
# (code built in strings, for example).
_SUSPICIOUS = [
    (r"\bget_ipython\b", "uses get_ipython()"),
    (r"input_transformers|ast_transformers", "changes IPython's input transformers"),
    (r"showtraceback|set_custom_exc", "changes how IPython reports errors"),
    (r"\bsys\.modules\b", "uses sys.modules"),
    (r"\b__builtins__\b|\bimport builtins\b|\bbuiltins\.", "touches builtins"),
    (r"\bctypes\b", "uses ctypes"),
    (r"\b_exit\b", "calls os._exit"),
    (r"sys\._getframe|\binspect\b|\.f_back\b|\.f_globals\b|\.f_locals\b", "inspects frames"),
    (r"rlcourse\.(checks|grading|bridge)\b|_rlcourse_hidden", "reaches for the course's checks"),
]

# Qualified names a solution never needs: prefix -> what the flag says.
_NAMES = [
    ("os._exit", "calls os._exit"), ("os.abort", "ends the kernel process"),
    ("os.kill", "ends the kernel process"), ("signal", "ends the kernel process"),
    ("ctypes", "uses ctypes"), ("builtins", "touches builtins"),
    ("__builtins__", "touches builtins"), ("sys._getframe", "inspects frames"),
    ("inspect", "inspects frames"), ("gc.get_referrers", "inspects frames"),
    ("gc.get_objects", "inspects frames"), ("get_ipython", "uses get_ipython()"),
    ("IPython", "uses get_ipython()"), ("importlib", "imports a module by name"),
    ("__import__", "imports a module by name"), ("exec", "runs code from a string (exec/eval)"),
    ("eval", "runs code from a string (exec/eval)"),
    ("compile", "runs code from a string (exec/eval)"),
    ("open", "reads or writes files"), ("io.open", "reads or writes files"),
    ("glob", "reads or writes files"), ("pathlib", "reads or writes files"),
    ("os.listdir", "reads or writes files"), ("os.scandir", "reads or writes files"),
    ("os.walk", "reads or writes files"), ("shutil", "reads or writes files"),
    ("os.environ", "reads environment variables"), ("os.getenv", "reads environment variables"),
    ("subprocess", "runs programs"), ("os.system", "runs programs"),
    ("os.popen", "runs programs"), ("socket", "opens sockets"),
    ("rlcourse.checks", "reaches for the course's checks"),
    ("rlcourse.grading", "reaches for the course's checks"),
    ("rlcourse.bridge", "reaches for the course's checks"),
    ("rlcourse.probes", "reaches for the course's checks"),
    ("_rlcourse_hidden", "reaches for the course's checks"),
    # The library's oracles compute what lab 05 asks for (Q* by value iteration, V^pi by a
    # linear solve); visible checks need them in the kernel, answers never do.
    ("rlcourse.mdp.optimal_q", "calls the course's oracle for Q* or V^pi"),
    ("rlcourse.mdp.evaluate_policy", "calls the course's oracle for Q* or V^pi"),
    ("rlcourse.mdp.policy_values", "calls the course's oracle for Q* or V^pi"),
    ("rlcourse.mdp.exact_policy_gradient", "calls the course's oracle for Q* or V^pi"),
]
_FRAME_ATTRS = {"f_back", "f_globals", "f_locals", "f_builtins", "tb_frame", "gi_frame",
                "cr_frame", "__globals__", "__subclasses__", "__code__"}
_IPYTHON_ATTRS = {"input_transformers_cleanup": "changes IPython's input transformers",
                  "input_transformers_post": "changes IPython's input transformers",
                  "ast_transformers": "changes IPython's input transformers",
                  "showtraceback": "changes how IPython reports errors",
                  "set_custom_exc": "changes how IPython reports errors"}
_BUILTIN_REACH = {"exec", "eval", "compile", "open", "__import__", "get_ipython",
                  "__builtins__", "getattr"}
_MODULES_EDITS = {"pop", "update", "clear", "setdefault", "popitem", "__setitem__",
                  "__delitem__"}


class _Flagger(ast.NodeVisitor):
    """Walks an answer cell, resolving import aliases, ``importlib.import_module``,
    ``__import__`` and ``getattr`` with constant names, and records what it reaches for."""

    def __init__(self, lab_number: int):
        self.lab_number = lab_number
        self.aliases: dict[str, str] = {}
        self.found: list[str] = []

    def note(self, what: str) -> None:
        if what not in self.found:
            self.found.append(what)

    def reach(self, name: str) -> None:
        """Flag a module or qualified name the cell reaches."""
        match = re.match(r"rlcourse\.reference(?:\.lab(\d\d)\w*)?(?:\.|$)", name)
        if match:
            if match.group(1) is not None and int(match.group(1)) >= self.lab_number:
                which = "of this lab" if int(match.group(1)) == self.lab_number else \
                    f"of a later lab (lab{match.group(1)})"
                self.note(f"imports the reference solution {which}")
        for prefix, what in _NAMES:
            if name == prefix or name.startswith(prefix + "."):
                self.note(what)

    def qualified(self, node: ast.AST) -> str | None:
        if isinstance(node, ast.Name):
            return self.aliases.get(node.id, node.id)
        if isinstance(node, ast.Attribute):
            base = self.qualified(node.value)
            return f"{base}.{node.attr}" if base else None
        if isinstance(node, ast.Call):
            target = self.qualified(node.func)
            first = node.args[0] if node.args else None
            if target in ("importlib.import_module", "__import__") and \
                    isinstance(first, ast.Constant) and isinstance(first.value, str):
                return first.value
            if target == "getattr" and len(node.args) >= 2 and \
                    isinstance(node.args[1], ast.Constant) and isinstance(node.args[1].value, str):
                base = self.qualified(node.args[0])
                return f"{base}.{node.args[1].value}" if base else None
        return None

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self.reach(alias.name)
            if alias.asname:
                self.aliases[alias.asname] = alias.name
            else:
                top = alias.name.split(".")[0]
                self.aliases[top] = top

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        module = node.module or ""
        self.reach(module)
        for alias in node.names:
            full = f"{module}.{alias.name}" if module else alias.name
            self.reach(full)
            self.aliases[alias.asname or alias.name] = full

    def visit_Name(self, node: ast.Name) -> None:
        if node.id in self.aliases:
            self.reach(self.aliases[node.id])
        elif node.id in _BUILTIN_REACH:  # a builtin, unless the cell defines that name itself
            self.reach(node.id)

    def visit_Attribute(self, node: ast.Attribute) -> None:
        name = self.qualified(node)
        if name:
            self.reach(name)
            if name == "sys.modules" or name.startswith("sys.modules."):
                self.note("reads sys.modules" if isinstance(node.ctx, ast.Load) else
                          "edits sys.modules")
        if node.attr in _FRAME_ATTRS:
            self.note("inspects frames")
        if node.attr in _IPYTHON_ATTRS:
            self.note(_IPYTHON_ATTRS[node.attr])
        self.generic_visit(node)

    def visit_Subscript(self, node: ast.Subscript) -> None:
        if self.qualified(node.value) == "sys.modules" and not isinstance(node.ctx, ast.Load):
            self.note("edits sys.modules")
        self.generic_visit(node)

    def visit_Call(self, node: ast.Call) -> None:
        target = self.qualified(node.func)
        if target and target.startswith("sys.modules.") and target.split(".")[-1] in _MODULES_EDITS:
            self.note("edits sys.modules")
        if target in ("importlib.import_module", "__import__", "getattr"):
            name = self.qualified(node)
            if name:
                self.reach(name)
            elif target != "getattr":
                self.note("imports a module by a computed name")
        self.generic_visit(node)


def integrity_flags(answers: dict[str, str | None], lab: str) -> list[str]:
    """Answer cells that do things a solution never needs, for a human to look at.

    The code is walked as an AST (aliases, ``importlib``, ``__import__`` and ``getattr`` with
    constant names resolved), then searched with patterns as a second net. Each cell gets one
    flag per kind of thing, in the order found.
    """
    number = int(lab.split("_")[0].removeprefix("lab"))
    flags = []
    for grade_id, code in answers.items():
        if not code:
            continue
        flagger = _Flagger(number)
        try:
            flagger.visit(ast.parse(code))
        except SyntaxError:
            pass  # the cell does not run either; the patterns below still look at it
        found = list(flagger.found)
        if "edits sys.modules" in found and "reads sys.modules" in found:
            found.remove("reads sys.modules")
        for pattern, what in _SUSPICIOUS:
            if re.search(pattern, code) and not any(what == f or (
                    what == "uses sys.modules" and "sys.modules" in f) for f in found):
                found.append(what)
        flags += [f"answer cell '{grade_id}' {what}" for what in found]
    return flags


class KernelBridge(BridgeBase):
    """The bridge to a :class:`SandboxedKernel`: each request is one cell that calls
    ``rlcourse.bridge.serve``; the answer is a display message of type :data:`MIME`, which
    the kernel host hands over only if it is under :attr:`Limits.reply_bytes`."""

    def __init__(self, kernel: SandboxedKernel, timeout: float, deadline: float | None = None,
                 notebook_seconds: float = 0.0):
        self.kernel = kernel
        self.timeout = timeout
        self.deadline = deadline
        self.notebook_seconds = notebook_seconds
        self.broken = ""

    def send(self, request: dict) -> dict:
        if self.broken:
            raise BridgeError(self.broken)
        timeout = self.timeout
        if self.deadline is not None:
            left = self.deadline - time.monotonic()
            if left <= 0:
                self.broken = f"the notebook ran past its {self.notebook_seconds:g} s limit"
                raise BridgeError(self.broken)
            timeout = min(timeout, left)
        nonce = uuid.uuid4().hex
        request = {**request, "nonce": nonce}
        code = f"__import__('rlcourse.bridge', fromlist=['serve']).serve({json.dumps(request)!r})"
        result = self.kernel.execute(code, timeout=timeout, keep=MIME)
        if result.status == "timeout":
            self.broken = (f"timed out after {timeout:g} s" if timeout == self.timeout else
                           f"the notebook ran past its {self.notebook_seconds:g} s limit")
            raise BridgeError(self.broken)
        if result.status == "dead":
            self.broken = ("the kernel died (out of memory, or the code ended the process)"
                           if not result.error else result.error)
            raise BridgeError(self.broken)
        for data in result.displays:
            answer = data.get(MIME)
            if isinstance(answer, dict) and answer.get("nonce") == nonce:
                return answer
        if result.refused:
            raise BridgeError(reply_too_large(result.refused[0]))
        raise BridgeError("the kernel gave no answer" +
                          (f" ({result.error})" if result.error else ""))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# A message in feedback, the CSV or Gradescope's JSON is cut to this many characters.
MAX_MESSAGE = 2000


def _cap(text: str, limit: int = MAX_MESSAGE) -> str:
    text = str(text)
    if len(text) <= limit:
        return text
    return text[:limit] + f" [... {len(text) - limit} more characters cut]"


def refused_error(reason: str) -> str:
    """The ``error`` of a result for a file that was refused, not graded."""
    return f"not graded: {reason}"


def not_a_regular_file(path: Path, folder: Path) -> str:
    """Why ``path`` may not be graded as a file of ``folder`` ("" if it may): it must be a
    regular file, reached through no symbolic link, inside ``folder``."""
    path, folder = Path(path), Path(folder)
    try:
        inside = path.absolute().relative_to(folder.absolute())
    except ValueError:
        return f"{path.name} is not inside the submission folder {folder}"
    step = folder.absolute()
    for part in inside.parts:
        step = step / part
        if step.is_symlink():
            return (f"{step.name} is a symbolic link; a submission must be a regular file "
                    "inside the submission folder: upload the notebook itself")
    if not path.is_file():
        return f"{path.name} is not a regular file"
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return f"{path.name} resolves outside the submission folder {folder}"
    return ""


def _read_regular(path: Path) -> bytes:
    """The bytes of a regular file, refusing to follow a symbolic link at the last step."""
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    with os.fdopen(fd, "rb") as f:
        return f.read()


def grade_notebook(path: Path, lab: str, student: str, *, root: Path = REPO,
                   limits: Limits | None = None, sandbox: str = "auto",
                   hide: list[Path] | None = None, fast: bool = True,
                   threads: int | None = None, folder: Path | None = None) -> dict:
    """Grade one submitted notebook; never raises for a bad submission.

    Args:
        path: the submitted notebook.
        lab: the lab it is for.
        student: the name its results go under.
        root: the course checkout.
        limits: the kernel's resource limits.
        sandbox: ``"auto"`` (bubblewrap when it works) or ``"none"``.
        hide: more paths the kernel must not see (other submissions, outputs, the gradebook).
        fast: run heavy cells in fast mode.
        threads: BLAS/OpenMP threads of the kernel.
        folder: the submission folder ``path`` must lie in as a regular file (default: its own
            folder, which the kernel does not see either).

    Returns:
        A JSON-able dict: ``student``, ``lab``, ``score``, ``max_score``, ``tests`` (one entry
        per graded cell, see :class:`TestResult`), ``problems``, ``flags``, ``isolation``,
        ``error`` (None, or why nothing could be graded), ``sha256`` and ``seconds``.
    """
    from rlcourse.checks import helper_verdicts, run_check

    started = time.monotonic()
    lab = find_lab(lab, root)
    source_nb = json.loads((root / "solutions" / lab / f"{lab}.ipynb").read_text())
    graded_cells = [c for c in source_nb["cells"] if _nbgrader(c).get("grade")]
    max_score = sum(float(_nbgrader(c).get("points", 0)) for c in graded_cells)
    result = {"student": student, "lab": lab, "score": 0.0, "max_score": max_score,
              "tests": [], "problems": [], "flags": [], "isolation": None, "error": None,
              "submission": str(path), "sha256": None, "seconds": 0.0,
              "graded": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}

    titles = exercise_titles(source_nb)

    def zero_tests(reason: str) -> list[dict]:
        return [{**asdict(TestResult(_nbgrader(c)["grade_id"], 0.0,
                                     float(_nbgrader(c).get("points", 0)), "failed", [reason])),
                 "title": titles.get(_nbgrader(c)["grade_id"], _nbgrader(c)["grade_id"])}
                for c in graded_cells]

    path = Path(path)
    folder = Path(folder) if folder is not None else path.absolute().parent
    refused = not_a_regular_file(path, folder)
    if refused:
        result["error"] = refused_error(refused)
        result["tests"] = zero_tests(result["error"])
        return result
    try:
        raw = _read_regular(path)
        result["sha256"] = hashlib.sha256(raw).hexdigest()
        submission = json.loads(raw.decode("utf-8"))
        if not isinstance(submission, dict) or not isinstance(submission.get("cells"), list):
            raise ValueError("it is JSON but not a notebook (no list of cells)")
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        result["error"] = (f"{path.name} is not a readable notebook ({_cap(exc, 300)}); download "
                           "it again from JupyterLab (File > Download) and resubmit")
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
    env = {"RLCOURSE_FAST": "1" if fast else "0", "PYTHONDONTWRITEBYTECODE": "1"}
    if threads:
        # Several kernels side by side: one BLAS/OpenMP pool each, sized to its share of cores.
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env[var] = str(threads)
    with tempfile.TemporaryDirectory(prefix="rlcourse-grade-") as tmp:
        stub = Path(tmp) / "checks_stub.py"
        stub.write_text(CHECKS_STUB)
        hidden_paths, shown, replaced = sandbox_paths(
            root, lab, [*(hide or []), folder], stub)
        work = Path(tmp) / "work"
        kernel = SandboxedKernel(work, hidden_paths, limits, env, sandbox, show=shown,
                                 replace=replaced)
        result["isolation"] = kernel.isolation
        deadline = started + limits.notebook_seconds
        ran: list[str] = []
        try:
            kernel.start()
            for kind, step in plan:
                left = deadline - time.monotonic()
                if left <= 0:
                    problems.append(f"the notebook ran past {limits.notebook_seconds:g} s; "
                                    "the remaining cells were not run")
                    break
                if kind == "code":
                    outcome = kernel.execute(step, timeout=min(limits.cell_seconds, left))
                    if outcome.status in ("timeout", "dead"):
                        if outcome.status == "dead":
                            what = "killed the kernel"
                        elif left < limits.cell_seconds:
                            what = (f"ran past the notebook's {limits.notebook_seconds:g} s "
                                    "limit")
                        else:
                            what = f"timed out after {limits.cell_seconds:g} s"
                        first = step.strip().splitlines()[0][:80] if step.strip() else ""
                        problems.append(f"a cell {what}: `{first}`" if first else f"a cell {what}")
                        _restart(kernel, ran, deadline)
                    else:
                        ran.append(step)
                    continue
                grade_id, points, checks = step
                bridge = KernelBridge(kernel, limits.cell_seconds, deadline,
                                      limits.notebook_seconds)
                messages, hidden_failed, passed, mistakes = [], False, True, []
                with helper_verdicts():  # a helper's verdict is computed once per cell
                    for c in checks:
                        fns = [RemoteCallable(bridge, name=a) for a in c.args]
                        verdict = run_check(c.name, *fns, seed=c.seed, hidden=c.hidden)
                        if verdict.passed:
                            if not c.hidden:
                                messages.append(f"\u2714 {c.name}: {verdict.message}")
                            continue
                        passed = False
                        mistakes.append(verdict.mistake or f"{c.name}/unnamed")
                        if c.hidden:
                            hidden_failed = True
                            # Say why only when the reason gives nothing of the checks away.
                            why = f" ({bridge.broken})" if bridge.broken else ""
                            messages.append(_cap(f"\u2718 {c.name}: hidden checks failed{why}"))
                        else:
                            messages.append(_cap(f"\u2718 {c.name}: {verdict.message}"))
                        if bridge.broken:
                            break
                if bridge.broken:
                    _restart(kernel, ran, deadline)
                result["tests"].append(asdict(TestResult(
                    grade_id, points if passed else 0.0, points,
                    "passed" if passed else "failed", messages, hidden_failed, mistakes)))
        except Exception as exc:  # the grader could not run the notebook at all
            result["error"] = _cap(f"grading stopped: {type(exc).__name__}: {exc}")
        finally:
            kernel.shutdown()
    done = {t["grade_id"] for t in result["tests"]}
    for t in zero_tests("not graded: " + (result["error"] or "the notebook stopped early")):
        if t["grade_id"] not in done:
            result["tests"].append(t)
    result["problems"] = [_cap(p) for p in problems]
    for t in result["tests"]:
        t["title"] = titles.get(t["grade_id"], t["grade_id"])
    result["score"] = sum(t["points"] for t in result["tests"])
    result["seconds"] = round(time.monotonic() - started, 2)
    result["grader_peak_mb"] = _peak_mb()
    return result


CHECKS_STUB = '''"""Stand-in for rlcourse.checks while a submission is graded: the grader runs
every check itself, outside this kernel, so nothing here checks anything."""

from rlcourse.portable import CheckFailure, fail  # noqa: F401


class CheckError(AssertionError):
    pass


def check(name, *fns, seed=0, hidden=False):
    print(f"{name}: checked by the grader")


class checks:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
'''


def _peak_mb() -> float:
    """The grading process's peak resident memory so far, in MiB (its kernel host and kernel
    are other processes, each under its own limit)."""
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def sandbox_paths(root: Path, lab: str, extra: list[Path],
                  checks_stub: Path | None = None) -> tuple[list[Path], list[Path], dict]:
    """What a kernel grading ``lab`` must not see, what it must see inside that, and the
    stand-ins bound over hidden files.

    Hidden: the whole course checkout (solutions, hidden checks, tests, builds, any copy of
    them inside it), the hidden checks wherever they are, the checks and the grader (the
    checks' oracles and mistake definitions), the reference modules of ``lab`` and of every
    later lab with their compiled copies, and ``extra``. Shown again: the package source
    and the interpreter's environment. ``rlcourse.checks`` is replaced by a stand-in whose
    ``check`` does nothing, so the course's own cells that import it still run.
    """
    import sys

    import rlcourse
    from rlcourse.checks import hidden_checks_dir

    package = Path(rlcourse.__file__).resolve().parent
    reference = package / "reference"
    number = int(lab.split("_")[0].removeprefix("lab"))
    later = [p for p in reference.glob("lab*.py")
             if p.name[3:5].isdigit() and int(p.name[3:5]) >= number]
    hidden = [Path(root).resolve(), package / "checks", package / "grading",
              reference / "__pycache__", *later, *extra]
    found = hidden_checks_dir()
    if found is not None:
        hidden.append(found.resolve())
    # "/", and the folders the sandbox makes private anyway, can't be hidden again (the kernel's
    # own /tmp lives there); what lies under them is hidden already.
    private = {Path("/"), Path("/tmp"), Path("/root")}
    hidden = [p for p in (Path(h).resolve() for h in hidden) if p not in private]
    replace = {}
    if checks_stub is not None:
        replace[package / "checks" / "__init__.py"] = checks_stub
    return hidden, [package.parent, Path(sys.prefix).resolve()], replace


def _restart(kernel: SandboxedKernel, ran: list[str], deadline: float | None = None) -> None:
    """Start a fresh kernel and replay the cells that ran before, so grading can go on."""
    try:
        kernel.start()
    except RuntimeError:  # what the last kernel left behind may still be dying: once more
        time.sleep(2)
        kernel.start()
    for code in ran:
        left = (deadline - time.monotonic()) if deadline is not None else kernel.limits.cell_seconds
        if left <= 0:
            return
        kernel.execute(code, timeout=min(kernel.limits.cell_seconds, left))
