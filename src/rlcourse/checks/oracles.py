"""Answers a visible check needs, without shipping the code that computes them.

Some visible cases need the correct output for their input, or what a named mistake gives on
it (the reward-to-go of a hand-made batch, the GAE of one with every kind of episode end).
The code that computes those is a solution, so it lives with the hidden checks, outside the
package, and registers itself with :func:`oracle_def`. A visible check asks for it by name::

    want, mistakes = oracle("lab03.gae", batch, values, next_values, gamma, lam)

Where the hidden checks are available (the grader, the project's tests, a course checkout)
the oracle runs. Elsewhere (a student's installed package) the answer comes from
``rlcourse/checks/data/labNN.json``: the outputs recorded, at release time, for every oracle
call the visible checks make at the seeds the lab's notebook uses (``make export`` writes it;
a test keeps it in step). An entry is keyed by a hash of the oracle's name and its inputs, and
holds only data: numbers, arrays and messages.

A check asks for what it needs before it judges, so that the reference's run, which never
takes the failure paths, records the named mistakes too. An oracle whose input depends on the
student's answer cannot be recorded; ``live_only=True``
makes :func:`oracle` return ``None`` without the hidden checks, and the visible check leaves
that part to the grader.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["DATA", "OracleMissing", "oracle", "oracle_def", "record"]

DATA = Path(__file__).resolve().parent / "data"

_ORACLES: dict[str, Callable[..., Any]] = {}
_DATA: dict[str, dict] = {}
_RECORDING: list[dict] | None = None


class OracleMissing(LookupError):
    """A visible check needed an answer that was not recorded for this input."""


def oracle_def(name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Register an oracle under ``"labNN.name"`` (used by the hidden check modules)."""

    def decorator(fn: Callable[..., Any]) -> Callable[..., Any]:
        _ORACLES[name] = fn
        return fn

    return decorator


def _key(name: str, args: tuple) -> str:
    from rlcourse.bridge import encode

    text = json.dumps(encode((name, *args)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _live(name: str) -> Callable[..., Any] | None:
    if name not in _ORACLES:
        from rlcourse.checks import _load_all

        _load_all(name.split(".", 1)[0], hidden=True)
    return _ORACLES.get(name)


def _recorded(lab: str) -> dict:
    if lab not in _DATA:
        path = DATA / f"{lab}.json"
        _DATA[lab] = json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}
    return _DATA[lab]


def oracle(name: str, *args, live_only: bool = False):
    """The answer of the oracle ``name`` on ``args``: computed where the hidden checks are, or
    read from the lab's recorded answers.

    Raises:
        OracleMissing: without the hidden checks, for an input that was not recorded (a check
            run at a seed the notebook does not use).
    """
    fn = _live(name)
    if fn is not None:
        value = fn(*args)
        if _RECORDING is not None and not live_only:
            from rlcourse.bridge import encode

            _RECORDING.append({"key": _key(name, args), "oracle": name, "value": encode(value)})
        return value
    if live_only:
        return None
    lab = name.split(".", 1)[0]
    entry = _recorded(lab).get("answers", {}).get(_key(name, args))
    if entry is None:
        seeds = _recorded(lab).get("seeds", [])
        raise OracleMissing(
            f"{name}: this visible check has recorded answers only for the seeds the notebook "
            f"uses ({', '.join(map(str, seeds)) or 'none recorded'}); run it with one of those, "
            "or where the course's hidden checks are available")
    from rlcourse.bridge import decode

    return decode(entry["value"])


def record(lab: str, reference: dict, calls: list) -> dict:
    """Run the visible checks of ``lab`` on the reference namespace, as the notebook calls them
    (``calls``: the notebook's ``CheckCall`` list), and return the answers they asked for."""
    global _RECORDING
    from rlcourse.checks import run_check

    _RECORDING = []
    try:
        for c in calls:
            if c.hidden:
                continue
            verdict = run_check(c.name, *(reference[a] for a in c.args), seed=c.seed)
            if not verdict.passed:
                raise RuntimeError(f"the reference fails {c.name}: {verdict.message}")
        answers = {item["key"]: {"oracle": item["oracle"], "value": item["value"]}
                   for item in _RECORDING}
    finally:
        _RECORDING = None
    seeds = sorted({c.seed for c in calls if not c.hidden})
    return {"lab": lab, "seeds": seeds, "answers": dict(sorted(answers.items()))}


def _labs(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "solutions").glob("lab*")
                  if (p / f"{p.name}.ipynb").exists())


def build(root: Path) -> dict[str, str]:
    """``{file name: text}`` of every lab's recorded answers (labs whose visible checks ask
    for none get no file)."""
    import importlib

    from rlcourse.grading.engine import _nbgrader, _source, parse_checks

    out = {}
    for lab in _labs(root):
        checks = importlib.import_module(f"rlcourse.checks.{lab.split('_')[0]}")
        if "oracle(" not in Path(checks.__file__).read_text(encoding="utf-8"):
            continue
        notebook = json.loads((root / "solutions" / lab / f"{lab}.ipynb").read_text())
        calls = [c for cell in notebook["cells"] if _nbgrader(cell).get("grade")
                 for c in parse_checks(_source(cell))]
        reference = dict(vars(importlib.import_module(f"rlcourse.reference.{lab}")))
        data = record(lab.split("_")[0], reference, calls)
        if data["answers"]:
            # One answer per line: compact, and a diff shows which answers changed.
            lines = [f"{json.dumps(k)}: {json.dumps(v, sort_keys=True, separators=(',', ':'))}"
                     for k, v in data["answers"].items()]
            out[f"{lab.split('_')[0]}.json"] = (
                f'{{"lab": {json.dumps(data["lab"])}, "seeds": {json.dumps(data["seeds"])}, '
                '"answers": {\n' + ",\n".join(lines) + "\n}}\n")
    return out


def main(argv: list[str] | None = None) -> int:
    """Write (or with ``--check``, compare) ``rlcourse/checks/data/labNN.json``."""
    import argparse

    from rlcourse.export import repo_root

    parser = argparse.ArgumentParser(description="Record the answers visible checks need.")
    parser.add_argument("--check", action="store_true", help="only report stale files")
    args = parser.parse_args(argv)
    files = build(repo_root())
    stale = [name for name, text in files.items()
             if not (DATA / name).exists() or (DATA / name).read_text(encoding="utf-8") != text]
    extra = [p.name for p in DATA.glob("lab*.json") if p.name not in files]
    if args.check:
        for name in stale + extra:
            print(f"stale: src/rlcourse/checks/data/{name} (run make export)")
        return 1 if stale or extra else 0
    DATA.mkdir(exist_ok=True)
    for name in stale:
        (DATA / name).write_text(files[name], encoding="utf-8")
        print(f"src/rlcourse/checks/data/{name} written")
    for name in extra:
        (DATA / name).unlink()
    return 0


if __name__ == "__main__":
    import sys

    # Run the imported module's main, not this __main__ copy: the checks and the hidden
    # modules register their oracles with, and record into, rlcourse.checks.oracles.
    from rlcourse.checks.oracles import main as _main

    sys.exit(_main())
