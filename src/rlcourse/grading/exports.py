"""Where grades go: nbgrader's gradebook, a CSV, Gradescope's results.json, feedback pages.

Every writer takes the per-submission result dicts of :func:`grading.engine.grade_notebook`
and is idempotent: writing the same results twice leaves the same files and database rows.
"""

from __future__ import annotations

import csv
import datetime as dt
import html
import json
import re
from pathlib import Path

__all__ = ["autograded_notebook", "final_score", "write_autograded", "write_csv", "write_feedback",
           "write_gradebook", "write_gradescope"]


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def safe_name(student: str) -> str:
    """A student's name as a file name: letters, digits and ``._@-`` kept, the rest ``_``."""
    name = re.sub(r"[^A-Za-z0-9._@-]", "_", str(student)).lstrip(".")
    return name or "_"


_FORMULA = ("=", "+", "-", "@", "\t", "\r")


def spreadsheet_safe(value):
    """A CSV cell a spreadsheet will not run: text that starts like a formula gets a ``'``."""
    if isinstance(value, str) and value.startswith(_FORMULA):
        return "'" + value
    return value


CSV_FIELDS = ["student", "lab", "test", "title", "points", "max_points", "status", "message",
              "mistakes", "error", "flags", "submitted", "due", "late_penalty"]


def _late(result: dict) -> dict:
    """The result's lateness (see :func:`rlcourse.grading.term.lateness`), or on time with no
    due date when it was graded outside a batch."""
    return result.get("late") or {"submitted": result.get("submitted"), "due": None,
                                  "seconds_late": 0.0, "raw_score": result["score"],
                                  "penalty": 0.0, "score": result["score"], "note": ""}


def final_score(result: dict) -> float:
    """The score after any late penalty."""
    return _late(result)["score"]


def write_csv(results: list[dict], path: Path, strays: list[str] | None = None) -> None:
    """For each student, one ``total`` row (the score after any late penalty, the error, the
    flags, the submission time, the due date and the penalty: said once per student), then one
    row per graded cell (points, max points, status, message, and the ids of the mistakes the
    checks recognized); then one warning row per stray file that was found and not graded.
    Text that a spreadsheet would read as a formula is neutralized (see
    :func:`spreadsheet_safe`)."""
    rows = []
    for r in sorted(results, key=lambda r: r["student"]):
        late = _late(r)
        status = ("error" if r["error"] else "flagged for review" if r["flags"] else "graded")
        rows.append({"student": r["student"], "lab": r["lab"], "test": "total", "title": "",
                     "points": late["score"], "max_points": r["max_score"], "status": status,
                     "message": late["note"], "mistakes": "", "error": r["error"] or "",
                     "flags": " | ".join(r["flags"]), "submitted": late["submitted"] or "",
                     "due": late["due"] or "", "late_penalty": late["penalty"]})
        for t in r["tests"]:
            rows.append({"student": r["student"], "lab": r["lab"], "test": t["grade_id"],
                         "title": t.get("title", ""), "points": t["points"],
                         "max_points": t["max_points"], "status": t["status"],
                         "message": " | ".join(t["messages"]),
                         "mistakes": " | ".join(t.get("mistakes", [])), "error": "",
                         "flags": "", "submitted": "", "due": "", "late_penalty": ""})
    lab = results[0]["lab"] if results else ""
    for stray in strays or []:
        rows.append({**dict.fromkeys(CSV_FIELDS, ""), "lab": lab, "status": "not graded",
                     "error": "WARNING: " + stray})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows({k: spreadsheet_safe(v) for k, v in row.items()} for row in rows)
    tmp.replace(path)


def gradescope_json(result: dict) -> dict:
    """Gradescope's autograder format for one submission."""
    tests = [{"name": t.get("title") or t["grade_id"], "score": t["points"],
              "max_score": t["max_points"], "output": "\n".join(t["messages"]),
              "visibility": "visible",
              "status": "passed" if t["status"] == "passed" else "failed"}
             for t in result["tests"]]
    late = _late(result)
    if late["penalty"]:
        # Gradescope adds up the tests' scores when no total is given; with one, the total
        # wins, and the penalty shows as a test of its own.
        tests.append({"name": "Late penalty", "score": -late["penalty"], "max_score": 0,
                      "output": late["note"], "visibility": "visible", "status": "failed"})
    notes = [*(["Error: " + result["error"]] if result["error"] else []),
             *([f"Submitted {late['submitted']}, due {late['due']}: {late['note']}"]
               if late["due"] else []), *result["problems"]]
    return {"score": late["score"], "tests": tests, "output": "\n".join(notes),
            "execution_time": result.get("seconds", 0)}


def write_gradescope(results: list[dict], folder: Path) -> None:
    """``folder/<student>/results.json`` for each submission."""
    for r in results:
        _atomic_write(folder / safe_name(r["student"]) / "results.json",
                      json.dumps(gradescope_json(r), indent=1))


def feedback_html(result: dict) -> str:
    """A page for one student: each graded cell, its points and the visible checks' messages.

    Hidden checks appear only as passed or failed; their source and data never do.
    """
    e = html.escape
    rows = []
    for t in result["tests"]:
        ok = t["status"] == "passed"
        messages = "".join(f"<li>{e(m)}</li>" for m in t["messages"])
        title = t.get("title") or t["grade_id"]
        rows.append(
            f'<section class="test {"passed" if ok else "failed"}"><h2>{e(title)} '
            f'<span class="points">{t["points"]:g} / {t["max_points"]:g}</span></h2>'
            f'<p class="cell">graded cell <code>{e(t["grade_id"])}</code></p>'
            f"<ul>{messages}</ul></section>")
    late = _late(result)
    when = []
    if late["submitted"]:
        when.append(f"Submitted {e(_readable(late['submitted']))}")
    if late["due"]:
        when.append(f"due {e(_readable(late['due']))}: {e(late['note'])}")
    if result.get("graded"):
        when.append(f"graded {e(_readable(result['graded']))}")
    total = (f"{late['score']:g} / {result['max_score']:g}" if not late["penalty"] else
             f"{late['score']:g} / {result['max_score']:g} "
             f"<small>({late['raw_score']:g} less {late['penalty']:g} for lateness)</small>")
    notes = ""
    if result["error"] or result["problems"]:
        items = "".join(f"<li>{e(p)}</li>" for p in
                        ([result["error"]] if result["error"] else []) + result["problems"])
        notes = ('<section class="problems"><h2>About your submission</h2>'
                 f'<ul>{items}</ul></section>')
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>{e(result["lab"])}: feedback for {e(result["student"])}</title>
<style>
body {{ font-family: system-ui, sans-serif; max-width: 52rem; margin: 2rem auto;
       line-height: 1.4; }}
.test {{ border-left: 6px solid #999; padding: 0.2rem 1rem; margin: 1rem 0; background: #fafafa; }}
.passed {{ border-color: #2e7d32; }} .failed {{ border-color: #c62828; }}
.points {{ float: right; font-weight: normal; }}
.problems {{ background: #fff8e1; padding: 0.5rem 1rem; }}
li {{ white-space: pre-wrap; }}
.cell, .dates {{ color: #555; font-size: 0.9rem; margin: 0; }}
</style></head>
<body><h1>{e(result["lab"])}: {total}</h1>
<p>Student: {e(result["student"])}</p>
<p class="dates">{"; ".join(when)}.</p>
{notes}
{"".join(rows)}
</body></html>
"""


def _readable(iso: str) -> str:
    return dt.datetime.fromisoformat(iso).astimezone(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")


def write_feedback(results: list[dict], folder: Path) -> None:
    """One feedback page per student, ``folder/<student>.html``."""
    for r in results:
        _atomic_write(folder / f"{safe_name(r['student'])}.html", feedback_html(r))


def write_gradebook(results: list[dict], db_url: str, source_notebook: Path, *,
                    due=None, extensions: dict[str, float] | None = None) -> None:
    """Record every grade in nbgrader's gradebook, as ``nbgrader autograde`` would.

    The assignment, notebook and grade cells are created from the source notebook's nbgrader
    metadata; each student's grades become automatic scores, so ``nbgrader export`` and
    formgrader show them. ``due`` (an aware datetime) becomes the assignment's due date,
    ``extensions`` (hours per student) the submissions' extensions, each result's
    ``submitted`` time the submission's timestamp and its late penalty the notebook's, so
    ``nbgrader export`` reports the same late penalty and score as the CSV.
    """
    import os
    import sys

    from nbgrader.api import Comment, Gradebook, MissingEntry

    # nbgrader migrates a new gradebook by running `alembic`, found on PATH.
    bin_dir = str(Path(sys.executable).parent)
    if bin_dir not in os.environ.get("PATH", "").split(os.pathsep):
        os.environ["PATH"] = bin_dir + os.pathsep + os.environ.get("PATH", "")
    nb = json.loads(Path(source_notebook).read_text())
    lab = Path(source_notebook).stem
    cells = [c for c in nb["cells"] if c.get("metadata", {}).get("nbgrader", {}).get("grade")]
    answers = [c["metadata"]["nbgrader"]["grade_id"] for c in nb["cells"]
               if c.get("metadata", {}).get("nbgrader", {}).get("solution")]
    import warnings

    warnings.filterwarnings("ignore", message=".*not in session.*")  # nbgrader's own autoflush
    def naive_utc(value):  # nbgrader keeps naive UTC datetimes
        if value is None:
            return None
        if isinstance(value, str):
            value = dt.datetime.fromisoformat(value)
        return value.astimezone(dt.UTC).replace(tzinfo=None)

    with Gradebook(db_url) as gb:
        gb.update_or_create_assignment(lab, duedate=naive_utc(due))
        gb.update_or_create_notebook(lab, lab)
        for cell in cells:
            meta = cell["metadata"]["nbgrader"]
            gb.update_or_create_grade_cell(meta["grade_id"], lab, lab,
                                           max_score=float(meta.get("points", 0)),
                                           cell_type="code")
        for grade_id in answers:  # formgrader keeps a comment per answer cell
            gb.update_or_create_solution_cell(grade_id, lab, lab)
        for r in results:
            gb.update_or_create_student(r["student"])
            try:
                submission = gb.find_submission(lab, r["student"])
            except MissingEntry:
                submission = gb.add_submission(lab, r["student"])
            submission.timestamp = naive_utc(r.get("submitted"))
            hours = (extensions or {}).get(r["student"])
            submission.extension = dt.timedelta(hours=hours) if hours else None
            notebook = gb.find_submission_notebook(lab, lab, r["student"])
            for t in r["tests"]:
                grade = gb.find_grade(t["grade_id"], lab, lab, r["student"])
                grade.auto_score = float(t["points"])
                # Flagged work waits for a person; once a person gave a score, it is done.
                grade.needs_manual_grade = (bool(r["flags"]) or bool(r["error"])) and \
                    grade.manual_score is None
            for grade_id in answers:
                try:
                    comment = gb.find_comment(grade_id, lab, lab, r["student"])
                except MissingEntry:  # an answer cell added to the lab after this submission
                    comment = Comment(cell=gb.find_solution_cell(grade_id, lab, lab),
                                      notebook=notebook)
                    gb.db.add(comment)
                mine = [f for f in r["flags"] if f.startswith(f"answer cell '{grade_id}' ")]
                comment.auto_comment = ("Flagged for review: this cell "
                                        + "; ".join(f.split("' ", 1)[1] for f in mine) + "."
                                        ) if mine else None
            notebook.flagged = bool(r["flags"])
            notebook.late_submission_penalty = _late(r)["penalty"] or None
        gb.db.commit()


def autograded_notebook(result: dict, released: dict, submission: dict | None) -> dict:
    """The notebook nbgrader's formgrader and ``generate_feedback`` read for one submission.

    It is the released lab (so no hidden test and no solution is in it) with the student's
    answer cells put back by ``grade_id``, and each graded cell's output replaced by what the
    trusted grader found: the visible checks' messages and the points. The student's own
    outputs are left out, since formgrader would render their HTML in the instructor's
    browser. A first markdown cell says when it was submitted and graded, and any problem.
    """
    import copy

    from rlcourse.grading.engine import _nbgrader, rebuild

    nb = copy.deepcopy(released)
    answers = {}
    if submission is not None:
        try:
            _, _, answers = rebuild(submission, released)
        except (KeyError, TypeError, AttributeError):
            answers = {}
    tests = {t["grade_id"]: t for t in result["tests"]}
    for cell in nb["cells"]:
        meta = _nbgrader(cell)
        if cell.get("cell_type") == "code":
            cell["outputs"], cell["execution_count"] = [], None
        gid = meta.get("grade_id")
        if meta.get("solution") and cell.get("cell_type") == "code":
            code = answers.get(gid)
            cell["source"] = code if code is not None else \
                "# (this answer cell was missing from the submission)"
        if meta.get("grade") and gid in tests and cell.get("cell_type") == "code":
            t = tests[gid]
            text = "\n".join([*t["messages"], f"{t['points']:g} / {t['max_points']:g} points "
                                               "(rlcourse-grade)"]) + "\n"
            cell["outputs"] = [{"output_type": "stream", "name": "stdout", "text": text}]
    late = _late(result)
    lines = [f"**Graded by rlcourse-grade** for {result['student']}: "
             f"{result['score']:g} / {result['max_score']:g} before any late penalty."]
    if late["submitted"]:
        lines.append(f"Submitted {_readable(late['submitted'])}"
                     + (f", due {_readable(late['due'])}: {late['note']}." if late["due"]
                        else "."))
    for problem in ([result["error"]] if result["error"] else []) + result["problems"]:
        lines.append(f"- {problem}")
    header = {"cell_type": "markdown", "id": "rlcourse-grade-summary", "metadata": {},
              "source": "\n\n".join(lines)}
    nb["cells"].insert(0, header)
    return nb


def write_autograded(results: list[dict], folder: Path, lab: str, paths: dict[str, Path],
                     root: Path | None = None) -> None:
    """``folder/<student>/<lab>/<lab>.ipynb`` for each result (nbgrader's ``autograded/``).

    ``paths`` maps each student to the submitted notebook, read again (as a regular file
    only) for the answer cells.
    """
    from rlcourse.grading.engine import REPO, _read_regular

    root = Path(root or REPO)
    released = json.loads((root / "labs" / lab / f"{lab}.ipynb").read_text(encoding="utf-8"))
    for r in results:
        submission = None
        if r.get("sha256") and r["student"] in paths:
            try:
                data = json.loads(_read_regular(paths[r["student"]]).decode("utf-8"))
                submission = data if isinstance(data, dict) and \
                    isinstance(data.get("cells"), list) else None
            except (OSError, ValueError, UnicodeDecodeError, RecursionError):
                submission = None
        nb = autograded_notebook(r, released, submission)
        target = folder / safe_name(r["student"]) / lab
        _atomic_write(target / f"{lab}.ipynb", json.dumps(nb, indent=1, ensure_ascii=False) + "\n")
        # What nbgrader's exchange keeps beside a submission: generate_feedback copies these
        # two on, and release_feedback needs both to address each student's feedback.
        for name in ("timestamp.txt", "submission_secret.txt"):
            kept = paths[r["student"]].parent / name if r["student"] in paths else None
            try:
                text = _read_regular(kept).decode("utf-8", "replace")[:200] if kept else None
            except OSError:
                text = None
            if text is None and name == "timestamp.txt" and r.get("submitted"):
                when = dt.datetime.fromisoformat(r["submitted"]).astimezone(dt.UTC)
                text = when.strftime("%Y-%m-%d %H:%M:%S.%f UTC")
            if text is not None:
                _atomic_write(target / name, text)
