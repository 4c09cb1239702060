"""Checks that graded notebook cells call by name: ``check("lab01.rollout", rollout)``.

A check is a plain function registered under a name. It takes the student's callables and a
``seed`` for the data it draws, runs them on cases it builds itself, and returns a
:class:`Verdict`: pass, or a message that says what is wrong and where, in words a student can
act on. Checks do no I/O and keep no state, so the same function serves three callers:

* the student's notebook, through :func:`check`, which prints the verdict and raises
  :class:`CheckError` on failure so nbgrader marks the cell as failed (inside
  ``with checks():`` every check of the cell runs and the cell fails once, at the end);
* the grader, which calls :func:`run_check` from its own process;
* the project's tests, which run every check against the reference for many seeds and
  against a catalogue of known-wrong implementations (``tests/mutants``).

Visible checks live in this package (``rlcourse.checks.lab01`` ...). Hidden checks live in
``autograder/hidden_checks/labNN.py``, outside the installed package; ``hidden=True`` loads
them from there.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rlcourse.portable import CheckFailure, fail

__all__ = [
    "CheckError",
    "CheckFailure",
    "Verdict",
    "call",
    "check",
    "checks",
    "fail",
    "gradient",
    "register",
    "run_check",
]

_VISIBLE: dict[str, Callable[..., int]] = {}
_HIDDEN: dict[str, Callable[..., int]] = {}


@dataclass(frozen=True)
class Verdict:
    """The outcome of one check.

    Attributes:
        name: the check's name, for example ``"lab01.rollout"``.
        passed: whether every case passed.
        message: on failure, what is wrong and what to do; on success, a short summary.
        n_cases: how many cases ran before the verdict.
        hidden: whether this was a hidden check.
        mistake: on failure, a stable id of what went wrong, ``"labNN.check/slug"``: the
            mistake the check recognized (``lab05.backup_pi/does_not_mask_terminal_states``),
            ``not_done`` for the stub, ``raised_<error>`` for a crash, ``unnamed`` for an answer
            the check did not recognize, and otherwise an id from the failure's message
            (``toolkit.failure_id``).
        borrowed: ``(helper, its check)`` pairs of the reference's helpers it was graded with
            (see :func:`run_check`).
    """

    name: str
    passed: bool
    message: str
    n_cases: int = 0
    hidden: bool = False
    mistake: str | None = None
    borrowed: tuple[tuple[str, str], ...] = ()


class CheckError(AssertionError):
    """Raised by :func:`check` in a notebook when a check fails.

    IPython shows only the message, not the check's internals, through
    ``_render_traceback_``.
    """

    def _render_traceback_(self) -> list[str]:
        return [f"\x1b[31mCheckError\x1b[0m: {self}"]


_USES: dict[str, dict[str, str]] = {}


def register(name: str, *, hidden: bool = False, uses: dict[str, str] | None = None
             ) -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Register a check function under ``name``.

    The function takes the student's callables and a keyword ``seed``; it returns the number
    of cases it ran, and calls :func:`fail` (or raises :class:`CheckFailure`) on the first
    wrong one.

    Args:
        name: ``"labNN.exercise"``.
        hidden: a hidden check (grading only).
        uses: the helpers of earlier exercises the student's function calls, each with the
            check that grades it (``{"greedy": "lab05.greedy"}``). One mistake costs one
            exercise: when this check fails and one of these fails its own check, the check
            runs again with the reference's helper standing in, and says so (see
            :func:`run_check`).
    """

    def decorator(fn: Callable[..., int]) -> Callable[..., int]:
        table = _HIDDEN if hidden else _VISIBLE
        table[name] = fn
        if uses:
            _USES[name] = dict(uses)
        fn.check_name = name  # type: ignore[attr-defined]
        return fn

    return decorator


def _short_traceback(exc: BaseException) -> str:
    """The frames of a student's exception that are not in this package, newest last."""
    here = str(Path(__file__).resolve().parent)
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if not f.filename.startswith(here)]
    if not frames:
        return ""
    last = frames[-1]
    where = "your notebook cell" if last.filename.startswith("<") or "ipykernel" in last.filename \
        else os.path.basename(last.filename)
    code = f": `{last.line.strip()}`" if last.line else ""
    return f" (in {where}, line {last.lineno}{code})"


def call(fn: Callable, *args, describe: str, **kwargs):
    """Call a student's function; turn any exception into a failure that names the call.

    ``fn`` is either the function itself (in the student's notebook) or a
    :class:`~rlcourse.bridge.RemoteCallable` (in the grader, where the function runs in the
    student's kernel and only data comes back). Both fail the same way.

    Args:
        fn: the student's function.
        *args: positional arguments.
        describe: how to show the call in a message, for example
            ``"rollout(env, policy, max_steps=50, seed=3)"``.
        **kwargs: keyword arguments.
    """
    from rlcourse.bridge import BridgeError, StudentError

    try:
        return fn(*args, **kwargs)
    except CheckFailure:
        raise
    except NotImplementedError:
        raise CheckFailure(_NOT_DONE.format(describe=describe), "not_done") from None
    except StudentError as exc:
        if exc.type_name == "CheckFailure":
            raise CheckFailure(exc.message) from None
        if exc.type_name == "NotImplementedError":
            raise CheckFailure(_NOT_DONE.format(describe=describe), "not_done") from None
        if exc.type_name == "NameError" and "is not defined" in exc.message:
            raise CheckFailure(
                f"{describe}: {exc.message} in your notebook; did you delete or rename its "
                "answer cell, or skip running it?", "not_defined"
            ) from None
        raise CheckFailure(f"{describe} raised {exc.type_name}: {exc.message}{exc.where}",
                           _raised(exc.type_name)) from None
    except BridgeError as exc:
        raise CheckFailure(f"{describe}: its answer could not be read ({exc})",
                           "unreadable_answer") from None
    except Exception as exc:  # the student's code failed: say how and where
        raise CheckFailure(
            f"{describe} raised {type(exc).__name__}: {exc}{_short_traceback(exc)}",
            _raised(type(exc).__name__)
        ) from None


def _raised(type_name: str) -> str:
    """The mistake id of a crash: ``raised_valueerror``."""
    return "raised_" + "".join(c for c in type_name.lower() if c.isalnum())[:40]


_NOT_DONE = ("{describe} raised NotImplementedError: the exercise is not done yet. "
             "Replace `raise NotImplementedError()` with your code, run that cell, then this one.")


def gradient(make: Callable, params: list, method: str, method_args: tuple,
             describe: str, extra_args: tuple = ()) -> tuple:
    """Autograd gradients of ``sum(make(*params, *extra_args).method(*method_args))`` w.r.t.
    ``params``.

    Runs where the student's code runs: here in a notebook, in the kernel under the grader.
    A parameter with no gradient path gives ``None``. ``extra_args`` are passed after the
    parameters and not differentiated (counts, flags).
    """
    from rlcourse.bridge import RemoteCallable

    if isinstance(make, RemoteCallable):
        return call(make.gradient, tuple(params), method, tuple(method_args), tuple(extra_args),
                    describe=describe)
    import torch

    leaves = [p.detach().clone().requires_grad_(True) for p in params]
    out = call(lambda: getattr(make(*leaves, *extra_args), method)(*method_args),
               describe=describe)
    if not isinstance(out, torch.Tensor) or not out.requires_grad:
        return (None,) * len(leaves)
    return torch.autograd.grad(out.sum(), leaves, allow_unused=True)


def _lab_of(name: str) -> str:
    lab = name.split(".", 1)[0]
    if not lab or "." not in name:
        raise ValueError(f"check names look like 'lab01.rollout', got {name!r}")
    return lab


def hidden_checks_dir() -> Path | None:
    """Where ``autograder/hidden_checks`` is, or None when it is not available here.

    Looked up in order: ``$RLCOURSE_HIDDEN_CHECKS``; ``autograder/hidden_checks`` in the
    working directory or any folder above it; the same folder beside this source tree.
    """
    env = os.environ.get("RLCOURSE_HIDDEN_CHECKS")
    if env:
        path = Path(env)
        return path if path.is_dir() else None
    cwd = Path.cwd().resolve()
    for folder in (cwd, *cwd.parents):
        candidate = folder / "autograder" / "hidden_checks"
        if candidate.is_dir():
            return candidate
    candidate = Path(__file__).resolve().parents[3] / "autograder" / "hidden_checks"
    return candidate if candidate.is_dir() else None


def _load(name: str, hidden: bool) -> Callable[..., int]:
    lab = _lab_of(name)
    if hidden:
        if name not in _HIDDEN:
            folder = hidden_checks_dir()
            path = folder / f"{lab}.py" if folder else None
            if path is None or not path.is_file():
                raise LookupError(
                    f"the hidden checks for {lab} are not available here; they run when the "
                    "course is graded (set RLCOURSE_HIDDEN_CHECKS to their folder to run them)"
                )
            module_name = f"_rlcourse_hidden_{lab}"
            spec = importlib.util.spec_from_file_location(module_name, path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[module_name] = module
            spec.loader.exec_module(module)
        table = _HIDDEN
    else:
        if name not in _VISIBLE:
            try:
                importlib.import_module(f"rlcourse.checks.{lab}")
            except ModuleNotFoundError as exc:
                raise LookupError(
                    f"there are no checks for {lab!r} (looking for {name!r})") from exc
        table = _VISIBLE
    if name not in table:
        known = ", ".join(sorted(k for k in table if k.startswith(lab + "."))) or "none"
        kind = "hidden" if hidden else "visible"
        raise LookupError(f"no {kind} check named {name!r}; {lab} has: {known}")
    return table[name]


def names(lab: str, *, hidden: bool = False) -> list[str]:
    """The names of the registered checks of ``lab`` (visible, or hidden)."""
    _load_all(lab, hidden)
    table = _HIDDEN if hidden else _VISIBLE
    return sorted(k for k in table if k.startswith(lab + "."))


def _load_all(lab: str, hidden: bool) -> None:
    try:
        _load(f"{lab}.__none__", hidden)
    except LookupError:
        pass


def run_check(name: str, *fns: Callable, seed: int = 0, hidden: bool = False) -> Verdict:
    """Run the check ``name`` on the student's callables and return its verdict.

    Never raises for a wrong answer: the verdict carries the message. It raises
    ``LookupError`` only when no such check exists.

    One mistake costs one exercise. When the check fails and a helper it ``uses`` (see
    :func:`register`) fails its own check, the check runs again with the reference's helper
    standing in for the student's, in the student's namespace (``rlcourse.probes.Borrow``),
    and the verdict says so: "graded with the reference `greedy`, since yours fails
    lab05.greedy".
    """
    verdict = _run_once(name, fns, seed, hidden)
    if verdict.passed or not fns:
        return verdict
    if name not in _USES:
        _load_all(_lab_of(name), hidden=False)
    broken: dict[str, str] = {}
    for helper, helper_check in _USES.get(name, {}).items():
        helper_verdict = _helper_verdict(helper_check, _helper(fns[0], helper), seed)
        if not helper_verdict.passed:
            broken[helper] = helper_check
        # A helper that passed only with references standing in for its own helpers calls
        # the student's broken ones here too: lend those.
        broken.update(helper_verdict.borrowed)
    if not broken:
        return verdict
    from rlcourse.bridge import in_kernel
    from rlcourse.probes import Borrow

    graded = {getattr(f, "name", None) or getattr(f, "__name__", None) for f in fns}
    sources = _reference_sources(_lab_of(name), tuple(broken), graded)
    lend = in_kernel(Borrow(fns[0], tuple(broken), sources))
    try:
        if not call(lend.lend, describe="lending the reference's helpers"):
            return verdict
    except CheckFailure:
        return verdict  # nowhere to lend them (not a function of a notebook): keep the verdict
    try:
        again = _run_once(name, fns, seed, hidden)
    finally:
        try:
            call(lend.give_back, describe="giving the student's helpers back")
        except CheckFailure:
            pass
    names = ", ".join(f"`{h}`" for h in broken)
    checks_failed = ", ".join(dict.fromkeys(broken.values()))
    note = (f"graded with the reference {names}, since yours fail{'s' if len(broken) == 1 else ''}"
            f" {checks_failed}")
    return Verdict(name, again.passed, f"{again.message} ({note})", again.n_cases, hidden,
                   again.mistake, tuple(broken.items()))


_HELPER_VERDICTS: list[dict] = []  # one cache per open scope (a graded cell's checks)


class helper_verdicts:  # noqa: N801  (a scope, like ``checks``)
    """A scope in which a helper's verdict is computed once: the checks of one graded cell
    (visible and hidden) that call the same helper reuse its verdict instead of rerunning its
    check. ``with checks():`` opens one, and so does the grader for each graded cell."""

    def __enter__(self) -> helper_verdicts:
        _HELPER_VERDICTS.append({})
        return self

    def __exit__(self, *exc) -> bool:
        _HELPER_VERDICTS.pop()
        return False


def _helper_verdict(helper_check: str, fn: Callable, seed: int) -> Verdict:
    if not _HELPER_VERDICTS:
        return run_check(helper_check, fn, seed=seed)
    from rlcourse.bridge import RemoteCallable

    # The same helper: by name in the same kernel, or the very same function object (kept in
    # the cache, so its id can't be reused while the scope is open).
    who = (("kernel", id(fn.bridge), fn.name) if isinstance(fn, RemoteCallable)
           else ("object", id(fn)))
    cache = _HELPER_VERDICTS[-1]
    key = (helper_check, seed, who)
    if key not in cache:
        cache[key] = (fn, run_check(helper_check, fn, seed=seed))
    return cache[key][1]


def _reference_sources(lab: str, names: tuple, exclude: set) -> tuple[str, ...]:
    """The reference's definitions of the helpers ``names`` (functions or classes) and of the
    reference functions they call, as source text, leaving out the functions of the exercise
    being graded."""
    import ast
    import inspect
    import pkgutil
    import textwrap

    import rlcourse.reference

    module_name = next((m.name for m in pkgutil.iter_modules(rlcourse.reference.__path__)
                        if m.name.startswith(lab + "_")), None)
    if module_name is None:
        return ()
    module = importlib.import_module(f"rlcourse.reference.{module_name}")
    todo, seen, sources = list(names), set(), []
    while todo:
        name = todo.pop()
        obj = getattr(module, name, None)
        if name in seen or name in exclude or not (inspect.isfunction(obj) or
                                                   inspect.isclass(obj)) \
                or obj.__module__ != module.__name__:
            continue
        seen.add(name)
        source = textwrap.dedent(inspect.getsource(obj))
        sources.append(source)
        todo.extend(n.id for n in ast.walk(ast.parse(source)) if isinstance(n, ast.Name))
    return tuple(sources)


def _helper(fn, name: str):
    """The student's function ``name``, from the namespace ``fn`` was defined in."""
    from rlcourse.bridge import RemoteCallable

    if isinstance(fn, RemoteCallable):
        return RemoteCallable(fn.bridge, name=name)
    namespace = getattr(fn, "__globals__", None) or {}
    return namespace.get(name, _undefined(name))


def _undefined(name: str) -> Callable:
    def missing(*args, **kwargs):
        raise NameError(f"name {name!r} is not defined")
    return missing


def _run_once(name: str, fns: tuple, seed: int, hidden: bool) -> Verdict:
    from rlcourse.checks.toolkit import failure_id, take_named

    check_fn = _load(name, hidden)
    take_named()  # nothing named yet in this run
    try:
        # A warning would reach stderr, and nbgrader zeroes a test cell that writes there.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            n_cases = check_fn(*fns, seed=seed)
    except CheckFailure as failure:
        # A mistake named by hand; else one diagnose recognized; else, where the check says
        # it did not recognize the answer ("unnamed"), that; else an id from the message.
        given = getattr(failure, "mistake", None)
        named = (given if given not in (None, "unnamed") else None) or take_named() \
            or given or failure_id(str(failure))
        return Verdict(name, False, str(failure), 0, hidden, f"{name}/{named}")
    except Exception as exc:  # a failure the check did not foresee: still a verdict
        return Verdict(
            name,
            False,
            f"the check could not finish: {type(exc).__name__}: {exc}{_short_traceback(exc)}",
            0,
            hidden,
            f"{name}/check_could_not_finish",
        )
    n_cases = int(n_cases or 0)
    cases = f"{n_cases} case{'' if n_cases == 1 else 's'}"
    return Verdict(name, True, f"{cases} passed", n_cases, hidden)


def check(name: str, *fns: Callable, seed: int = 0, hidden: bool = False) -> None:
    """Run a check from a notebook cell: print the verdict, raise :class:`CheckError` if wrong.

    It returns None on purpose: nbgrader reads a number left as a test cell's value as
    partial credit, so a check cell shows only what it prints.

    Args:
        name: the check's name, ``"labNN.exercise"``.
        *fns: the student's functions or classes the check needs, in the order it names them.
        seed: seed for the cases the check draws.
        hidden: run the hidden check of that name (grading only).
    """
    verdict = run_check(name, *fns, seed=seed, hidden=hidden)
    label = f"{name} (hidden)" if hidden else name
    if verdict.passed:
        print(f"\u2714 {label}: {verdict.message}")
        return None
    if _CELLS:
        print(f"\u2718 {label}: {verdict.message}")
        _CELLS[-1].append(label)
        return None
    raise CheckError(f"{label}: {verdict.message}")


_CELLS: list[list[str]] = []  # the failures of each open ``with checks():`` block


class checks:  # noqa: N801  (used as ``with checks():``, like a function)
    """``with checks():`` around a graded cell's checks: every one runs and prints its
    verdict, and the cell fails once, at the end, if any failed.

    Without it the first failing :func:`check` raises and the checks after it never run, so a
    student would not see that a second function of the same exercise is wrong too.
    """

    def __enter__(self) -> checks:
        _CELLS.append([])
        _HELPER_VERDICTS.append({})
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        _HELPER_VERDICTS.pop()
        failed = _CELLS.pop()
        if exc_type is None and failed:
            raise CheckError(f"{len(failed)} check{'s' if len(failed) > 1 else ''} failed: "
                             f"{', '.join(failed)} (the messages are above)")
        return False
