"""Where grades go: nbgrader's gradebook, a CSV, Gradescope's results.json, feedback pages.

Every writer takes the per-submission result dicts of :func:`grading.engine.grade_notebook`
and is idempotent: writing the same results twice leaves the same files and database rows.
"""

from __future__ import annotations

import csv
import html
import json
import re
from pathlib import Path

__all__ = ["write_csv", "write_feedback", "write_gradebook", "write_gradescope"]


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


def write_csv(results: list[dict], path: Path, strays: list[str] | None = None) -> None:
    """One row per student and graded cell: points, max points, status, message, and the ids
    of the mistakes the checks recognized; then one warning row per stray file that was found
    and not graded. Text that a spreadsheet would
    read as a formula is neutralized (see :func:`spreadsheet_safe`)."""
    rows = []
    for r in sorted(results, key=lambda r: r["student"]):
        for t in r["tests"]:
            rows.append({"student": r["student"], "lab": r["lab"], "test": t["grade_id"],
                         "points": t["points"], "max_points": t["max_points"],
                         "status": t["status"], "message": " | ".join(t["messages"]),
                         "error": r["error"] or "", "flags": " | ".join(r["flags"]),
                         "mistakes": " | ".join(t.get("mistakes", []))})
    lab = results[0]["lab"] if results else ""
    for stray in strays or []:
        rows.append({"student": "", "lab": lab, "test": "", "points": "", "max_points": "",
                     "status": "not graded", "message": "", "error": "WARNING: " + stray,
                     "flags": "", "mistakes": ""})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=["student", "lab", "test", "points", "max_points",
                                               "status", "message", "error", "flags",
                                               "mistakes"])
        writer.writeheader()
        writer.writerows({k: spreadsheet_safe(v) for k, v in row.items()} for row in rows)
    tmp.replace(path)


def gradescope_json(result: dict) -> dict:
    """Gradescope's autograder format for one submission."""
    tests = [{"name": t["grade_id"], "score": t["points"], "max_score": t["max_points"],
              "output": "\n".join(t["messages"]), "visibility": "visible",
              "status": "passed" if t["status"] == "passed" else "failed"}
             for t in result["tests"]]
    notes = [*(["Error: " + result["error"]] if result["error"] else []), *result["problems"]]
    return {"score": result["score"], "tests": tests, "output": "\n".join(notes),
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
        rows.append(
            f'<section class="test {"passed" if ok else "failed"}"><h2>{e(t["grade_id"])} '
            f'<span class="points">{t["points"]:g} / {t["max_points"]:g}</span></h2>'
            f"<ul>{messages}</ul></section>")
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
</style></head>
<body><h1>{e(result["lab"])}: {result["score"]:g} / {result["max_score"]:g}</h1>
<p>Student: {e(result["student"])}</p>
{notes}
{"".join(rows)}
</body></html>
"""


def write_feedback(results: list[dict], folder: Path) -> None:
    """One feedback page per student, ``folder/<student>.html``."""
    for r in results:
        _atomic_write(folder / f"{safe_name(r['student'])}.html", feedback_html(r))


def write_gradebook(results: list[dict], db_url: str, source_notebook: Path) -> None:
    """Record every grade in nbgrader's gradebook, as ``nbgrader autograde`` would.

    The assignment, notebook and grade cells are created from the source notebook's nbgrader
    metadata; each student's grades become automatic scores, so ``nbgrader export`` and
    formgrader show them.
    """
    import os
    import sys

    from nbgrader.api import Gradebook, MissingEntry

    # nbgrader migrates a new gradebook by running `alembic`, found on PATH.
    bin_dir = str(Path(sys.executable).parent)
    if bin_dir not in os.environ.get("PATH", "").split(os.pathsep):
        os.environ["PATH"] = bin_dir + os.pathsep + os.environ.get("PATH", "")
    nb = json.loads(Path(source_notebook).read_text())
    lab = Path(source_notebook).stem
    cells = [c for c in nb["cells"] if c.get("metadata", {}).get("nbgrader", {}).get("grade")]
    import warnings

    warnings.filterwarnings("ignore", message=".*not in session.*")  # nbgrader's own autoflush
    with Gradebook(db_url) as gb:
        gb.update_or_create_assignment(lab)
        gb.update_or_create_notebook(lab, lab)
        for cell in cells:
            meta = cell["metadata"]["nbgrader"]
            gb.update_or_create_grade_cell(meta["grade_id"], lab, lab,
                                           max_score=float(meta.get("points", 0)),
                                           cell_type="code")
        for r in results:
            gb.update_or_create_student(r["student"])
            try:
                gb.find_submission(lab, r["student"])
            except MissingEntry:
                gb.add_submission(lab, r["student"])
            for t in r["tests"]:
                grade = gb.find_grade(t["grade_id"], lab, lab, r["student"])
                grade.auto_score = float(t["points"])
                grade.needs_manual_grade = bool(r["flags"]) or bool(r["error"])
            notebook = gb.find_submission_notebook(lab, lab, r["student"])
            notebook.flagged = bool(r["flags"])
        gb.db.commit()
