"""The class report: what a whole class did on each lab, for the instructor.

``rlcourse-grade report OUT grading/lab01 grading/lab02 ...`` reads the ``results/`` of graded
batches and writes, under ``OUT``:

* ``<lab>.html`` for each lab: the score distribution, the pass rate of each exercise with the
  visible and the hidden checks apart, the class's most common named mistakes, the flagged
  submissions, grading failures by cause, late work, and the time each submission took;
* ``index.html``: every lab, and each student's totals;
* ``totals.csv``: one row per student with the score of each lab after late penalties, and
  the total, which is what a learning-management system imports.

Plots are PNGs inside the pages (data URIs), so the pages need no network and no other file.
"""

from __future__ import annotations

import base64
import html
import io
import json
import re
from collections import Counter
from pathlib import Path

from rlcourse.grading import exports

__all__ = ["load_results", "write_report"]

e = html.escape


def load_results(folder: Path) -> list[dict]:
    """The result records of one graded batch (``folder/results/*.json``), by student."""
    folder = Path(folder)
    files = sorted((folder / "results").glob("*.json"))
    if not files:
        raise FileNotFoundError(f"{folder} holds no results/*.json: give the --out folder of "
                                "`rlcourse-grade batch`")
    results = []
    for path in files:
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
        except ValueError as exc:
            raise ValueError(f"{path} is not a result record ({exc}); grade that batch again") \
                from None
        if not isinstance(record, dict) or not {"student", "lab", "tests"} <= set(record):
            raise ValueError(f"{path} is not a result record of rlcourse-grade")
        results.append(record)
    labs = {r["lab"] for r in results}
    if len(labs) > 1:
        raise ValueError(f"{folder} mixes labs {sorted(labs)}: grade each lab into its own "
                         "--out folder")
    return sorted(results, key=lambda r: r["student"])


def _png(fig) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def _failure_cause(text: str) -> str:
    """A grading failure's cause, in a few words, from its error or problem text."""
    for pattern, cause in ((r"symbolic link|leads out of", "not a regular file"),
                           (r"not a readable notebook|not a notebook", "unreadable notebook"),
                           (r"none of .* answer cells", "wrong lab or not the released notebook"),
                           (r"timed out", "a cell timed out"),
                           (r"killed the kernel|kernel died", "the kernel died"),
                           (r"ran past", "the notebook's time limit"),
                           (r"MemoryError|memory", "out of memory"),
                           (r"grading stopped", "the grader stopped")):
        if re.search(pattern, text):
            return cause
    return "other"


def lab_summary(results: list[dict]) -> dict:
    """The numbers behind a lab's page (also what the tests read)."""
    n = len(results)
    exercises: dict[str, dict] = {}
    for r in results:
        for t in r["tests"]:
            ex = exercises.setdefault(t["grade_id"], {
                "title": t.get("title") or t["grade_id"], "max_points": t["max_points"],
                "passed": 0, "visible_passed": 0, "hidden_passed": 0})
            visible_failed = any(m.startswith("\u2718") and "hidden checks failed" not in m
                                 for m in t["messages"]) or (t["status"] == "failed" and
                                                             not t.get("hidden_failed"))
            ex["passed"] += t["status"] == "passed"
            ex["visible_passed"] += not visible_failed
            ex["hidden_passed"] += not t.get("hidden_failed", False) and not visible_failed
    mistakes: Counter = Counter()
    for r in results:
        ids = {m for t in r["tests"] for m in t.get("mistakes", [])}
        mistakes.update(ids)  # a student counts once per mistake
    causes: Counter = Counter()
    failures = []
    for r in results:
        texts = ([r["error"]] if r.get("error") else []) + [
            p for p in r.get("problems", []) if re.search(r"timed out|killed|ran past", p)]
        for text in texts:
            causes[_failure_cause(text)] += 1
            failures.append((r["student"], _failure_cause(text), text))
    late = [r for r in results if (r.get("late") or {}).get("seconds_late", 0) > 0]
    return {"lab": results[0]["lab"], "n": n, "max_score": results[0]["max_score"],
            "scores": [exports.final_score(r) for r in results],
            "exercises": exercises, "mistakes": mistakes.most_common(),
            "flagged": [(r["student"], r["flags"]) for r in results if r.get("flags")],
            "causes": causes, "failures": failures, "late": late,
            "seconds": [float(r.get("seconds", 0.0)) for r in results]}


def _plots(s: dict) -> dict[str, tuple[str, str]]:
    """A lab's figures by name (``scores``, ``exercises``, ``mistakes``, ``time``), each as
    (data URI, alt text); ``exercises`` and ``mistakes`` only where there is something to
    plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import MaxNLocator

    figures = {}
    scores, top = np.array(s["scores"], dtype=float), float(s["max_score"])
    fig, ax = plt.subplots(figsize=(6, 3))
    bins = np.linspace(0, max(top, 1.0), min(21, int(max(top, 1.0)) + 2))
    ax.hist(scores, bins=bins, color="#1565c0", edgecolor="white")
    ax.axvline(np.median(scores), color="#c62828", linestyle="--",
               label=f"median {np.median(scores):g}")
    ax.set(xlabel=f"score (of {top:g}, after late penalties)", ylabel="students",
           title=f"{s['lab']}: scores of {s['n']} submissions")
    ax.legend()
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    figures["scores"] = (_png(fig), f"Histogram of the {s['n']} scores out of {top:g}; median "
                                f"{np.median(scores):g}, lowest {scores.min():g}, highest "
                                f"{scores.max():g}.")

    names = list(s["exercises"])
    if names:
        visible = [100 * s["exercises"][g]["visible_passed"] / s["n"] for g in names]
        hidden = [100 * s["exercises"][g]["hidden_passed"] / s["n"] for g in names]
        fig, ax = plt.subplots(figsize=(6, 0.5 * len(names) + 1.2))
        y = np.arange(len(names))
        ax.barh(y - 0.2, visible, height=0.4, color="#2e7d32", label="visible checks")
        ax.barh(y + 0.2, hidden, height=0.4, color="#6a1b9a", label="visible and hidden")
        ax.set_yticks(y, [s["exercises"][g]["title"][:40] for g in names])
        ax.invert_yaxis()
        ax.set(xlim=(0, 100), xlabel="% of the class passing")
        ax.legend(loc="lower right")
        words = "; ".join(f"{s['exercises'][g]['title']}: {v:.0f}% visible, {h:.0f}% hidden"
                          for g, v, h in zip(names, visible, hidden, strict=True))
        figures["exercises"] = (_png(fig), f"Pass rate per exercise. {words}.")

    if s["mistakes"]:
        top_mistakes = s["mistakes"][:10]
        fig, ax = plt.subplots(figsize=(6, 0.4 * len(top_mistakes) + 1.2))
        y = np.arange(len(top_mistakes))
        ax.barh(y, [100 * c / s["n"] for _, c in top_mistakes], color="#ef6c00")
        ax.set_yticks(y, [m.split(".", 1)[-1][:45] for m, _ in top_mistakes])
        ax.invert_yaxis()
        ax.set(xlabel="% of the class", title="most common named mistakes")
        words = "; ".join(f"{m}: {100 * c / s['n']:.0f}%" for m, c in top_mistakes)
        figures["mistakes"] = (_png(fig), f"The most common mistakes. {words}.")

    seconds = np.array(s["seconds"], dtype=float)
    fig, ax = plt.subplots(figsize=(6, 2.6))
    ax.hist(seconds, bins=min(20, max(1, len(seconds))), color="#546e7a", edgecolor="white")
    ax.set(xlabel="seconds to grade one submission", ylabel="submissions")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    figures["time"] = (_png(fig), f"Grading time per submission: median {np.median(seconds):.1f} s,"
                                  f" longest {seconds.max():.1f} s.")
    return figures


_STYLE = """body { font-family: system-ui, sans-serif; max-width: 60rem; margin: 2rem auto;
       line-height: 1.45; padding: 0 1rem; }
table { border-collapse: collapse; margin: 0.5rem 0 1.5rem; }
td, th { border-bottom: 1px solid #ddd; padding: 0.25rem 0.7rem; text-align: left;
         vertical-align: top; }
td.n { text-align: right; font-variant-numeric: tabular-nums; }
img { max-width: 100%; display: block; margin: 0.5rem 0 1.5rem; }
.lead { font-size: 1.1rem; }
code { font-size: 0.9em; }"""


def _page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">\n'
            f"<title>{e(title)}</title>\n<style>{_STYLE}</style></head>\n"
            f"<body>\n{body}\n</body></html>\n")


def _table(header: list[str], rows: list[list], numeric: set[int] = frozenset()) -> str:
    head = "".join(f"<th>{e(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(
        f'<td class="n">{e(str(v))}</td>' if i in numeric else f"<td>{e(str(v))}</td>"
        for i, v in enumerate(row)) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def lab_page(results: list[dict]) -> str:
    """One lab's report page."""
    import numpy as np

    s = lab_summary(results)
    n = s["n"]
    scores = np.array(s["scores"], dtype=float)
    parts = [f"<h1>{e(s['lab'])}: the class report</h1>",
             f'<p class="lead">{n} submissions; median {np.median(scores):g} of '
             f"{s['max_score']:g}, mean {scores.mean():.2f}; {len(s['flagged'])} flagged, "
             f"{len([r for r in results if r.get('error')])} not graded, {len(s['late'])} "
             'late. <a href="index.html">All labs</a></p>']
    figures = _plots(s)

    def image(name: str) -> str:
        uri, alt = figures[name]
        return f'<img src="{uri}" alt="{e(alt)}">'

    parts.append("<h2>Scores</h2>")
    parts.append(image("scores"))
    parts.append("<h2>Exercises</h2>")
    if "exercises" in figures:
        parts.append(image("exercises"))
    parts.append(_table(
        ["exercise", "graded cell", "points", "full marks", "visible checks passed",
         "hidden checks passed too"],
        [[ex["title"], g, f"{ex['max_points']:g}", f"{100 * ex['passed'] / n:.0f}%",
          f"{100 * ex['visible_passed'] / n:.0f}%", f"{100 * ex['hidden_passed'] / n:.0f}%"]
         for g, ex in s["exercises"].items()], numeric={2, 3, 4, 5}))
    parts.append("<h2>The class's most common mistakes</h2>")
    if s["mistakes"]:
        first, count = s["mistakes"][0]
        parts.append(f"<p>{100 * count / n:.0f}% of the class ({count} of {n}) made "
                     f"<code>{e(first)}</code>. Each student counts once per mistake; "
                     "<code>/unnamed</code> is a failure no catalogued mistake explained.</p>")
        parts.append(image("mistakes"))
        parts.append(_table(["mistake", "students", "% of the class"],
                            [[m, c, f"{100 * c / n:.0f}%"] for m, c in s["mistakes"]],
                            numeric={1, 2}))
    else:
        parts.append("<p>No check failed.</p>")
    parts.append("<h2>Flagged for review</h2>")
    parts.append(_table(["student", "what the answer cells reach for"],
                        [[st, "; ".join(f)] for st, f in s["flagged"]])
                 if s["flagged"] else "<p>No submission was flagged.</p>")
    parts.append("<h2>Grading failures</h2>")
    if s["failures"]:
        parts.append(_table(["cause", "count"], [[c, k] for c, k in s["causes"].most_common()],
                            numeric={1}))
        parts.append(_table(["student", "cause", "what happened"],
                            [list(f) for f in s["failures"]]))
    else:
        parts.append("<p>Every submission was graded to its last cell.</p>")
    parts.append("<h2>Late work</h2>")
    if s["late"]:
        parts.append(_table(["student", "submitted", "due", "penalty", "note"],
                            [[r["student"], exports._readable(r["late"]["submitted"]),
                              exports._readable(r["late"]["due"]),
                              f"{r['late']['penalty']:g}", r["late"]["note"]]
                             for r in s["late"]], numeric={3}))
    else:
        parts.append("<p>No submission was late (or the lab has no due date).</p>")
    parts.append("<h2>Time to grade</h2>")
    parts.append(image("time"))
    return _page(f"{s['lab']}: class report", "\n".join(parts))


def write_report(graded: list[Path], out: Path) -> list[Path]:
    """Write every lab's page, ``index.html`` and ``totals.csv``; return the pages written."""
    import csv

    by_lab: dict[str, list[dict]] = {}
    for folder in graded:
        results = load_results(folder)
        lab = results[0]["lab"]
        if lab in by_lab:
            raise ValueError(f"{lab} is given twice; give each lab's --out folder once")
        by_lab[lab] = results
    labs = sorted(by_lab)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pages = []
    for lab in labs:
        exports._atomic_write(out / f"{lab}.html", lab_page(by_lab[lab]))
        pages.append(out / f"{lab}.html")
    students = sorted({r["student"] for rs in by_lab.values() for r in rs})
    scores = {lab: {r["student"]: exports.final_score(r) for r in rs}
              for lab, rs in by_lab.items()}
    maxima = {lab: by_lab[lab][0]["max_score"] for lab in labs}
    rows = []
    for student in students:
        row = [scores[lab].get(student, "") for lab in labs]
        rows.append([student, *row, sum(v for v in row if v != "")])
    tmp = out / "totals.csv.tmp"
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(["student", *labs, "total"])
        writer.writerows([[exports.spreadsheet_safe(v) for v in row] for row in rows])
    tmp.replace(out / "totals.csv")
    links = "".join(f'<li><a href="{e(lab)}.html">{e(lab)}</a>: {len(by_lab[lab])} '
                    f"submissions, out of {maxima[lab]:g}</li>" for lab in labs)
    body = (f"<h1>Class report</h1><p>{len(students)} students, {len(labs)} labs. Scores are "
            "after late penalties; <code>totals.csv</code> holds the same table for an LMS "
            f"import.</p><ul>{links}</ul><h2>Totals</h2>"
            + _table(["student", *[f"{lab} (of {maxima[lab]:g})" for lab in labs], "total"],
                     rows, numeric=set(range(1, len(labs) + 2))))
    exports._atomic_write(out / "index.html", _page("Class report", body))
    pages.append(out / "index.html")
    return pages
