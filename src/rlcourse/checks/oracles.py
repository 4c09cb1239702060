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
a test keeps it in step). An entry holds only data: numbers, arrays and messages.

An entry is found by its inputs, which the visible check computes on the student's machine.
Those are exact where they come from a seeded generator, but a network's outputs or a linear
solve can differ in their last bits from one CPU to another. So an entry is keyed by a hash of
the oracle's name and the *exact* part of its inputs (structure, strings, integers, shapes,
dtypes), and it carries a fingerprint of the floating-point part (a few fixed random
projections of every float, with their norm). A lookup takes the entry under its key whose
fingerprint agrees to within ``FINGERPRINT_RTOL`` of that norm: far looser than rounding, far
tighter than the distance between two different cases.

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


FINGERPRINT_RTOL = 1e-5
_PROJECTIONS = 6


def _split(data: Any, groups: list) -> Any:
    """The exact part of encoded data. Every finite float array is replaced by a placeholder
    and appended to ``groups`` as float64 values; the float scalars go, together, in
    ``groups[0]``."""
    import numpy as np

    if isinstance(data, float):
        groups[0].append(data)
        return "~float"
    if isinstance(data, list):
        return [_split(x, groups) for x in data]
    if isinstance(data, dict):
        if "__ndarray__" in data and np.dtype(data["dtype"]).kind in "fc":
            from rlcourse.bridge import decode

            array = np.asarray(decode(data))
            array = array.view(array.real.dtype) if array.dtype.kind == "c" else array
            finite = np.isfinite(array)
            groups.append(np.where(finite, array, 0.0).astype(np.float64).ravel())
            mask = "" if finite.all() else hashlib.sha256(
                np.packbits(finite.ravel()).tobytes()).hexdigest()[:16]
            return {"~ndarray": data["dtype"], "shape": data["shape"], "nonfinite": mask}
        return {k: _split(v, groups) for k, v in data.items()}
    return data


def _key(name: str, args: tuple) -> tuple[str, list[list[float]]]:
    """The hash of the exact part of ``(name, *args)``, and the fingerprint of the rest: for
    the float scalars together and for each float array, ``_PROJECTIONS`` projections on fixed
    random vectors and then the norm."""
    import numpy as np

    from rlcourse.bridge import encode

    groups: list = [[]]
    exact = _split(encode((name, *args)), groups)
    text = json.dumps(exact, sort_keys=True, separators=(",", ":"))
    fingerprint = []
    for group in groups:
        values = np.asarray(group, dtype=np.float64)
        directions = np.random.default_rng(values.size).standard_normal((_PROJECTIONS,
                                                                          values.size))
        fingerprint.append([float(x) for x in directions @ values]
                           + [float(np.linalg.norm(values))])
    return hashlib.sha256(text.encode()).hexdigest()[:32], fingerprint


def _matches(a: list[list[float]], b: list[list[float]], rtol: float = FINGERPRINT_RTOL) -> bool:
    """Whether two fingerprints are of the same inputs, up to another CPU's rounding."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        scale = max(abs(x[-1]), abs(y[-1]))
        if len(x) != len(y) or any(abs(u - v) > rtol * scale for u, v in zip(x, y, strict=True)):
            return False
    return True


def _find(entries: list[dict], fingerprint: list[float]) -> dict | None:
    return next((e for e in entries if _matches(e["fingerprint"], fingerprint)), None)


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

            key, fingerprint = _key(name, args)
            _RECORDING.append({"key": key, "fingerprint": fingerprint, "oracle": name,
                               "value": encode(value)})
        return value
    if live_only:
        return None
    lab = name.split(".", 1)[0]
    key, fingerprint = _key(name, args)
    entry = _find(_recorded(lab).get("answers", {}).get(key, []), fingerprint)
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
        answers: dict[str, list[dict]] = {}
        for item in _RECORDING:
            entries = answers.setdefault(item["key"], [])
            if _find(entries, item["fingerprint"]) is None:  # a repeated call is kept once
                entries.append({k: item[k] for k in ("fingerprint", "oracle", "value")})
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


def _equivalent(a, b) -> bool:
    """Whether two recorded values agree: the same structure and exact parts, with floats
    equal up to rounding (another CPU may round a network's or a linear solve's last bits
    differently): a relative 1e-5 for float32 arrays, 1e-6 for other floats."""
    import math

    import numpy as np

    if isinstance(a, dict) and isinstance(b, dict):
        if "__ndarray__" in a and "__ndarray__" in b:
            from rlcourse.bridge import decode

            x, y = decode(a), decode(b)
            if x.shape != y.shape or x.dtype != y.dtype:
                return False
            if not np.issubdtype(x.dtype, np.inexact):
                return bool(np.array_equal(x, y))
            single = x.dtype.itemsize <= 4 * (2 if x.dtype.kind == "c" else 1)
            rtol, atol = (1e-5, 1e-7) if single else (1e-6, 1e-9)
            return bool(np.allclose(x, y, rtol=rtol, atol=atol, equal_nan=True))
        return a.keys() == b.keys() and all(_equivalent(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_equivalent(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9) or (a != a and b != b)
    return type(a) is type(b) and a == b


def _same_data(path: Path, text: str) -> bool:
    """Whether the file at ``path`` records what ``text`` does, up to rounding."""
    if not path.exists():
        return False
    old = path.read_text(encoding="utf-8")
    if old == text:
        return True
    try:
        old_data, new_data = json.loads(old), json.loads(text)
    except ValueError:
        return False
    if {k: v for k, v in old_data.items() if k != "answers"} != \
            {k: v for k, v in new_data.items() if k != "answers"}:
        return False
    old_answers, new_answers = old_data.get("answers", {}), new_data.get("answers", {})
    if old_answers.keys() != new_answers.keys():
        return False
    for key, entries in new_answers.items():
        if len(entries) != len(old_answers[key]):
            return False
        for entry in entries:
            found = _find(old_answers[key], entry["fingerprint"])
            if found is None or found["oracle"] != entry["oracle"] or \
                    not _equivalent(found["value"], entry["value"]):
                return False
    return True


def main(argv: list[str] | None = None) -> int:
    """Write (or with ``--check``, compare) ``rlcourse/checks/data/labNN.json``."""
    import argparse

    from rlcourse.export import repo_root

    parser = argparse.ArgumentParser(description="Record the answers visible checks need.")
    parser.add_argument("--check", action="store_true", help="only report stale files")
    args = parser.parse_args(argv)
    files = build(repo_root())
    stale = [name for name, text in files.items() if not _same_data(DATA / name, text)]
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
