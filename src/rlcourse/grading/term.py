"""The instructor's term: due dates and late penalties, submission times, what needs a human's
attention, and the class report.

The course config is a TOML file (``autograder/course.toml`` unless ``--course`` names
another)::

    [due]                       # one date per lab, ISO 8601; no offset means UTC
    lab01 = 2027-01-18T17:00:00Z

    [late]
    policy = "per_day"          # "none", "zero", "per_day" or "per_hour"
    rate = 0.10                 # per_day/per_hour: the fraction of the score taken per started unit
    cap = 1.0                   # the most that can be taken, as a fraction of the score
    grace_minutes = 15          # lateness under this counts as on time

    [extensions.lab01]          # hours added to one student's due date
    alice = 48

A submission's time is nbgrader's ``timestamp.txt`` beside the notebook (written by
``nbgrader submit`` and kept by ``nbgrader collect``), or else the notebook file's
modification time, which is what a flat folder of downloads has.
"""

from __future__ import annotations

import datetime as dt
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["CourseConfig", "attention", "lateness", "load_course", "submission_time"]

UTC = dt.UTC
POLICIES = ("none", "zero", "per_day", "per_hour")


class CourseConfigError(ValueError):
    """The course config can't be used; the message says where and how to fix it."""


@dataclass
class CourseConfig:
    """Due dates (aware, UTC), extensions in hours, and the late policy."""

    due: dict[str, dt.datetime] = field(default_factory=dict)
    extensions: dict[str, dict[str, float]] = field(default_factory=dict)
    policy: str = "none"
    rate: float = 0.0
    cap: float = 1.0
    grace_minutes: float = 0.0
    source: str = "no course config"

    def due_for(self, lab: str, student: str) -> dt.datetime | None:
        """The student's due date for ``lab`` (``lab01`` or ``lab01_mdps``), extension included."""
        key = _lab_key(lab)
        due = self.due.get(key)
        if due is None:
            return None
        return due + dt.timedelta(hours=self.extensions.get(key, {}).get(student, 0.0))

    def extensions_for(self, lab: str) -> dict[str, float]:
        """Each student's extension on ``lab``, in hours."""
        return self.extensions.get(_lab_key(lab), {})

    def describe(self) -> str:
        """The late policy in words, for feedback pages and logs."""
        grace = f" after {self.grace_minutes:g} minutes' grace" if self.grace_minutes else ""
        if self.policy == "none":
            return "late work is not penalized"
        if self.policy == "zero":
            return f"late work scores 0{grace}"
        unit = "day" if self.policy == "per_day" else "hour"
        return (f"{100 * self.rate:g}% of the score per started {unit} late{grace}, "
                f"at most {100 * self.cap:g}%")


def _lab_key(lab: str, where: str = "") -> str:
    match = re.match(r"lab(\d\d)", str(lab))
    if not match:
        raise CourseConfigError(f"{where}{lab!r} is not a lab name: write lab01, lab02, ...")
    return f"lab{match.group(1)}"


def _as_utc(value, where: str) -> dt.datetime:
    if isinstance(value, str):
        try:
            value = dt.datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError:
            raise CourseConfigError(
                f"{where} = {value!r} is not a date: write it as 2027-01-18T17:00:00Z") from None
    if isinstance(value, dt.date) and not isinstance(value, dt.datetime):
        raise CourseConfigError(f"{where} = {value} has no time of day: write it as "
                                f"{value}T23:59:00Z")
    if not isinstance(value, dt.datetime):
        raise CourseConfigError(f"{where} = {value!r} is not a date: write it as "
                                "2027-01-18T17:00:00Z")
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def load_course(path: Path | str | None) -> CourseConfig:
    """Read a course config; ``None`` or a missing default file gives no due dates.

    Raises:
        CourseConfigError: with the file, the key and what to write instead.
    """
    if path is None:
        return CourseConfig()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CourseConfigError(f"no course config at {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CourseConfigError(f"{path} is not valid TOML: {exc}") from None
    unknown = set(data) - {"due", "late", "extensions"}
    if unknown:
        raise CourseConfigError(f"{path}: unknown section(s) {sorted(unknown)}; the course "
                                "config has [due], [late] and [extensions.labNN]")
    config = CourseConfig(source=str(path))
    for lab, when in data.get("due", {}).items():
        config.due[_lab_key(lab, f"{path} [due]: ")] = _as_utc(when, f"{path} [due] {lab}")
    late = data.get("late", {})
    unknown = set(late) - {"policy", "rate", "cap", "grace_minutes"}
    if unknown:
        raise CourseConfigError(f"{path} [late]: unknown key(s) {sorted(unknown)}; it takes "
                                "policy, rate, cap and grace_minutes")
    config.policy = late.get("policy", "none")
    if config.policy not in POLICIES:
        raise CourseConfigError(f"{path} [late] policy = {config.policy!r}: use one of "
                                f"{', '.join(POLICIES)}")
    for key, low, high in (("rate", 0.0, 1.0), ("cap", 0.0, 1.0),
                           ("grace_minutes", 0.0, math.inf)):
        value = late.get(key, getattr(config, key))
        if not isinstance(value, (int, float)) or isinstance(value, bool) or \
                not low <= value <= high:
            raise CourseConfigError(f"{path} [late] {key} = {value!r}: it must be a number "
                                    f"from {low:g} to {high:g}")
        setattr(config, key, float(value))
    if config.policy in ("per_day", "per_hour") and config.rate == 0:
        raise CourseConfigError(f"{path} [late]: policy {config.policy!r} needs a rate above 0 "
                                "(0.1 takes 10% per unit late)")
    for lab, table in data.get("extensions", {}).items():
        if not isinstance(table, dict):
            raise CourseConfigError(f"{path} [extensions]: write one table per lab, "
                                    "[extensions.lab01] with lines like alice = 48 (hours)")
        hours = {}
        for student, value in table.items():
            if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
                raise CourseConfigError(f"{path} [extensions.{lab}] {student} = {value!r}: "
                                        "give the extension in hours, a number 0 or above")
            hours[str(student)] = float(value)
        config.extensions[_lab_key(lab, f"{path} [extensions]: ")] = hours
    return config


def submission_time(notebook: Path) -> tuple[dt.datetime, str]:
    """When a notebook was submitted (aware, UTC) and where that came from.

    nbgrader's ``timestamp.txt`` in the notebook's folder wins; otherwise the file's
    modification time.
    """
    notebook = Path(notebook)
    stamp = notebook.parent / "timestamp.txt"
    if stamp.is_file() and not stamp.is_symlink():
        from nbgrader.utils import parse_utc

        try:
            text = stamp.read_text(encoding="utf-8", errors="replace").strip()[:100]
            naive = parse_utc(text)
            if naive is not None:
                return naive.replace(tzinfo=UTC), "timestamp.txt"
        except (ValueError, OverflowError):
            pass  # unreadable: fall back to the file's time, and say so
    seconds = notebook.lstat().st_mtime
    return dt.datetime.fromtimestamp(seconds, UTC), "file time"


def _duration(seconds: float) -> str:
    """``1 d 3 h``, ``2 h 5 min``, ``40 min``: the two largest units that are not zero."""
    minutes = int(seconds // 60)
    days, minutes = divmod(minutes, 24 * 60)
    hours, minutes = divmod(minutes, 60)
    parts = [f"{n} {unit}" for n, unit in ((days, "d"), (hours, "h"), (minutes, "min")) if n]
    return " ".join(parts[:2]) if parts else "under a minute"


def lateness(result: dict, course: CourseConfig) -> dict:
    """What the course's policy does to one result, which needs ``result["submitted"]``.

    Returns:
        ``submitted`` and ``due`` (ISO strings, or None), ``seconds_late``, ``raw_score``,
        ``penalty`` (points taken), ``score`` (after the penalty) and ``note`` (one sentence
        for the student and the instructor).
    """
    raw = float(result["score"])
    submitted = result.get("submitted")
    due = course.due_for(result["lab"], result["student"])
    out = {"submitted": submitted, "due": due.isoformat() if due else None,
           "seconds_late": 0.0, "raw_score": raw, "penalty": 0.0, "score": raw, "note": ""}
    if due is None or submitted is None:
        out["note"] = "" if due is None else "no submission time was found, so no penalty"
        return out
    late = (dt.datetime.fromisoformat(submitted) - due).total_seconds()
    out["seconds_late"] = max(0.0, late)
    if late <= 0:
        out["note"] = "on time"
        return out
    if late <= 60 * course.grace_minutes or course.policy == "none":
        why = "within the grace period" if course.policy != "none" else "not penalized"
        out["note"] = f"{_duration(late)} late, {why}"
        return out
    if course.policy == "zero":
        fraction = 1.0
    else:
        unit = 86400 if course.policy == "per_day" else 3600
        fraction = min(course.cap, course.rate * math.ceil(late / unit))
    out["penalty"] = round(raw * fraction, 6)
    out["score"] = round(raw - out["penalty"], 6)
    out["note"] = (f"{_duration(late)} late: {out['penalty']:g} points taken "
                   f"({course.describe()})")
    return out


def attention(results: list[dict]) -> list[str]:
    """What a human must look at after a batch, one line per student, flagged ones first:
    flags, then grading errors, then cells that timed out or killed the kernel."""
    flagged, errors, stopped = [], [], []
    for r in results:
        name = r["student"]
        if r.get("flags"):
            flagged.append(f"FLAGGED  {name}: " + "; ".join(r["flags"]))
        if r.get("error"):
            errors.append(f"ERROR    {name}: {r['error']}")
        cut = [p for p in r.get("problems", []) if "timed out" in p or "killed the kernel" in p
               or "ran past" in p]
        if cut:
            stopped.append(f"STOPPED  {name}: " + "; ".join(cut))
    return flagged + errors + stopped
