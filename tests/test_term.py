"""The instructor's term: the course config, submission times, late penalties, what reaches
the CSV, Gradescope, the feedback pages and nbgrader's gradebook, the end-of-batch list of what
needs a human, and the class report (looked at in headless Chromium with the network off).

The results here are records as ``grade_notebook`` writes them, built by hand so that every
case (late, flagged, broken) is cheap; tests/test_grader.py grades real submissions through
the same exports.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import os
import re
import subprocess

import pytest

from rlcourse.grading import exports, report, term
from tests.conftest import BIN, REPO, solution_path

UTC = dt.UTC
LAB = "lab01_mdps"


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


COURSE = """
[due]
lab01 = 2027-01-18T17:00:00Z
lab02 = 2027-01-25T17:00:00+01:00

[late]
policy = "per_day"
rate = 0.1
cap = 0.5
grace_minutes = 15

[extensions.lab01]
carol = 48
"""


@pytest.fixture
def course(tmp_path):
    return term.load_course(write(tmp_path / "course.toml", COURSE))


def test_the_course_config_reads_dates_policy_and_extensions(course):
    assert course.due["lab01"] == dt.datetime(2027, 1, 18, 17, tzinfo=UTC)
    assert course.due["lab02"] == dt.datetime(2027, 1, 25, 16, tzinfo=UTC)  # +01:00 to UTC
    assert course.due_for("lab01_mdps", "carol") == dt.datetime(2027, 1, 20, 17, tzinfo=UTC)
    assert course.due_for("lab01", "alice") == course.due["lab01"]
    assert course.due_for("lab03", "alice") is None
    assert course.describe() == "10% of the score per started day late after 15 minutes' " \
                                "grace, at most 50%"


@pytest.mark.parametrize("text, says", [
    ("[due]\nlab01 = 2027-01-18\n", "no time of day"),
    ("[due]\nlab01 = \"next monday\"\n", "is not a date"),
    ("[due]\nweek1 = 2027-01-18T17:00:00Z\n", "not a lab name"),
    ("[late]\npolicy = \"halve\"\n", "use one of none, zero, per_day, per_hour"),
    ("[late]\npolicy = \"per_day\"\n", "needs a rate above 0"),
    ("[late]\nrate = 3\n", "from 0 to 1"),
    ("[late]\npenalty = 0.1\n", "unknown key"),
    ("[deadlines]\nlab01 = 1\n", "unknown section"),
    ("[extensions.lab01]\nalice = -2\n", "in hours"),
    ("[due\n", "not valid TOML"),
])
def test_a_bad_course_config_says_where_and_what_to_write(tmp_path, text, says):
    path = write(tmp_path / "course.toml", text)
    with pytest.raises(term.CourseConfigError, match=says) as info:
        term.load_course(path)
    assert str(path) in str(info.value)


def test_a_naive_due_date_is_read_as_utc(tmp_path):
    course = term.load_course(write(tmp_path / "c.toml", "[due]\nlab01 = 2027-01-18T17:00:00\n"))
    assert course.due["lab01"] == dt.datetime(2027, 1, 18, 17, tzinfo=UTC)


def test_the_submission_time_comes_from_nbgraders_timestamp_or_the_file(tmp_path):
    nb = write(tmp_path / "alice" / LAB / f"{LAB}.ipynb", "{}")
    # What `nbgrader submit` writes (its default timestamp_format), in another time zone.
    write(nb.parent / "timestamp.txt", "2027-01-18 18:30:00.123456 CET")
    when, source = term.submission_time(nb)
    assert (when, source) == (dt.datetime(2027, 1, 18, 17, 30, 0, 123456, tzinfo=UTC),
                              "timestamp.txt")
    flat = write(tmp_path / "flat" / "bob.ipynb", "{}")
    os.utime(flat, (1800000000, 1800000000))
    assert term.submission_time(flat) == (dt.datetime.fromtimestamp(1800000000, UTC),
                                          "file time")
    write(nb.parent / "timestamp.txt", "not a time")  # unreadable: the file's time, not a crash
    assert term.submission_time(nb)[1] == "file time"


def result(student, score=8.0, lab=LAB, submitted=None, flags=(), error=None, problems=(),
           tests=None, seconds=3.0):
    tests = tests if tests is not None else [
        {"grade_id": "check_rollout", "title": "(a) Rollouts", "points": min(score, 4.0),
         "max_points": 4.0, "status": "passed" if score >= 4 else "failed",
         "messages": ["\u2714 lab01.rollout: ok"] if score >= 4 else
         ["\u2718 lab01.rollout: bootstraps through the terminal state"],
         "hidden_failed": False, "mistakes": [] if score >= 4 else
         ["lab01.rollout/bootstraps-through-terminal"]},
        {"grade_id": "check_estimate_return", "title": "(b) Returns",
         "points": max(0.0, score - 4.0), "max_points": 6.0,
         "status": "passed" if score >= 10 else "failed",
         "messages": ["\u2714 lab01.estimate_return: ok"] + (
             [] if score >= 10 else ["\u2718 lab01.estimate_return: hidden checks failed"]),
         "hidden_failed": score < 10, "mistakes": [] if score >= 10 else
         ["lab01.estimate_return/forgets-discount"]}]
    return {"student": student, "lab": lab, "score": score, "max_score": 10.0, "tests": tests,
            "problems": list(problems), "flags": list(flags), "isolation": "bubblewrap",
            "error": error, "seconds": seconds, "graded": "2027-01-19T09:00:00+00:00",
            "submitted": submitted.isoformat() if submitted else None}


def late_of(course, hours_late, student="alice", score=8.0):
    r = result(student, score, submitted=course.due["lab01"] + dt.timedelta(hours=hours_late))
    return term.lateness(r, course)


def test_late_penalties_follow_the_policy(course):
    assert late_of(course, -1)["note"] == "on time" and late_of(course, -1)["penalty"] == 0
    assert late_of(course, 0.2)["penalty"] == 0  # 12 minutes: inside the grace
    assert "grace" in late_of(course, 0.2)["note"]
    one = late_of(course, 1)  # a started day: 10% of 8
    assert (one["penalty"], one["score"]) == (pytest.approx(0.8), pytest.approx(7.2))
    assert "1 h late: 0.8 points taken" in one["note"]
    assert late_of(course, 36)["penalty"] == pytest.approx(1.6)  # two started days
    assert late_of(course, 24 * 30)["penalty"] == pytest.approx(4.0)  # capped at 50%
    assert late_of(course, 47, student="carol")["penalty"] == 0  # inside her extension
    zero = term.CourseConfig(due=course.due, policy="zero")
    assert late_of(zero, 1)["score"] == 0
    none = term.CourseConfig(due=course.due, policy="none")
    assert late_of(none, 100)["penalty"] == 0 and "not penalized" in late_of(none, 100)["note"]


def batch(course):
    due = course.due["lab01"]
    rs = [result("alice", 10.0, submitted=due - dt.timedelta(hours=2)),
          result("bob", 8.0, submitted=due + dt.timedelta(hours=30)),
          result("mallory", 10.0, submitted=due - dt.timedelta(days=1),
                 flags=["answer cell 'rollout' reads sys.modules",
                        "answer cell 'estimate_return' reads or writes files"]),
          result("=dave", 0.0, error="dave.ipynb is not a readable notebook (bad JSON)",
                 tests=[]),
          result("erin", 0.0, submitted=due, problems=["a cell timed out after 30 s: `x`"])]
    for r in rs:
        r["late"] = term.lateness(r, course)
    return rs


def test_the_csv_says_flags_errors_and_lateness_once_per_student(course, tmp_path):
    rs = batch(course)
    exports.write_csv(rs, tmp_path / "grades.csv")
    with open(tmp_path / "grades.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    totals = {r["student"]: r for r in rows if r["test"] == "total"}
    assert len(totals) == len(rs)
    assert totals["mallory"]["status"] == "flagged for review"
    assert totals["mallory"]["flags"].count("reads sys.modules") == 1
    assert all(not r["flags"] and not r["error"] for r in rows if r["test"] != "total")
    assert float(totals["bob"]["points"]) == pytest.approx(6.4)  # 8 less 2 started days
    assert float(totals["bob"]["late_penalty"]) == pytest.approx(1.6)
    assert totals["bob"]["due"] == "2027-01-18T17:00:00+00:00"
    assert totals["'=dave"]["status"] == "error"  # the formula-like name neutralized
    titles = {r["title"] for r in rows if r["test"] == "check_rollout"}
    assert titles == {"(a) Rollouts"}


def test_gradescope_gets_the_score_after_the_penalty(course):
    bob = next(r for r in batch(course) if r["student"] == "bob")
    out = exports.gradescope_json(bob)
    assert out["score"] == pytest.approx(6.4)
    penalty = next(t for t in out["tests"] if t["name"] == "Late penalty")
    assert penalty["score"] == pytest.approx(-1.6)
    # Gradescope's total is the given score: the tests (penalty included) add up to it anyway.
    assert sum(t["score"] for t in out["tests"]) == pytest.approx(out["score"])
    assert "due 2027-01-18T17:00:00+00:00" in out["output"]
    assert {t["name"] for t in out["tests"]} >= {"(a) Rollouts", "(b) Returns"}


def test_feedback_pages_show_titles_dates_and_the_penalty(course):
    bob = next(r for r in batch(course) if r["student"] == "bob")
    page = exports.feedback_html(bob)
    assert "(a) Rollouts" in page and "<code>check_rollout</code>" in page
    assert "Submitted 2027-01-19 23:00 UTC" in page and "due 2027-01-18 17:00 UTC" in page
    assert "graded 2027-01-19 09:00 UTC" in page
    assert "6.4 / 10" in page and "8 less 1.6 for lateness" in page


def test_the_gradebook_holds_due_dates_timestamps_and_penalties(course, tmp_path):
    rs = [r for r in batch(course) if r["student"] != "=dave"]
    url = f"sqlite:///{tmp_path / 'gradebook.db'}"
    for _ in range(2):  # idempotent
        exports.write_gradebook(rs, url, solution_path(LAB), due=course.due["lab01"],
                                extensions={"carol": 48})
    target = tmp_path / "export.csv"
    env = {**os.environ, "RLCOURSE_GRADEBOOK": url}
    subprocess.run([str(BIN / "nbgrader"), "export", f"--to={target}"], cwd=REPO / "autograder",
                   env=env, check=True, capture_output=True, timeout=300)
    with open(target) as f:
        rows = {r["student_id"]: r for r in csv.DictReader(f)}
    assert rows["bob"]["duedate"].startswith("2027-01-18 17:00:00")
    assert rows["bob"]["timestamp"].startswith("2027-01-19 23:00:00")
    assert float(rows["bob"]["late_submission_penalty"]) == pytest.approx(1.6)
    assert float(rows["bob"]["score"]) == pytest.approx(6.4)  # what the CSV says
    assert float(rows["alice"]["late_submission_penalty"]) == 0
    assert float(rows["alice"]["score"]) == 10


def test_the_batch_ends_with_what_needs_a_human(course):
    lines = term.attention(batch(course))
    assert lines[0].startswith("FLAGGED  mallory: answer cell 'rollout' reads sys.modules; ")
    assert any(line.startswith("ERROR    =dave: ") for line in lines)
    assert any(line.startswith("STOPPED  erin: a cell timed out") for line in lines)
    assert not any("alice" in line or "bob" in line for line in lines)


def graded_folder(tmp_path, lab, results):
    folder = tmp_path / lab
    for r in results:
        write(folder / "results" / f"{exports.safe_name(r['student'])}.json", json.dumps(r))
    return folder


def test_the_class_report_counts_mistakes_and_writes_an_lms_csv(course, tmp_path):
    lab1 = graded_folder(tmp_path, LAB, batch(course))
    lab2 = graded_folder(tmp_path, "lab02_score_function",
                         [result(s, 10.0, lab="lab02_score_function") for s in ("alice", "bob")])
    summary = report.lab_summary(report.load_results(lab1))
    counts = dict(summary["mistakes"])
    # bob (8) and erin (0) fail the hidden return check; erin also fails the rollout check;
    # dave's notebook was not graded at all.
    assert counts == {"lab01.estimate_return/forgets-discount": 2,
                      "lab01.rollout/bootstraps-through-terminal": 1}
    rates = summary["exercises"]["check_estimate_return"]
    assert (rates["visible_passed"], rates["hidden_passed"]) == (4, 2)
    assert summary["causes"] == {"unreadable notebook": 1, "a cell timed out": 1}
    pages = report.write_report([lab1, lab2], tmp_path / "report")
    assert [p.name for p in pages] == [f"{LAB}.html", "lab02_score_function.html", "index.html"]
    with open(tmp_path / "report" / "totals.csv", newline="") as f:
        rows = {r["student"]: r for r in csv.DictReader(f)}
    assert rows["bob"] == {"student": "bob", LAB: "6.4", "lab02_score_function": "10.0",
                           "total": "16.4"}
    assert rows["mallory"]["lab02_score_function"] == ""  # no submission: blank, not 0
    text = pages[0].read_text()
    assert "40% of the class (2 of 5) made <code>lab01.estimate_return/forgets-discount" in text
    assert "mallory" in text.split("Flagged for review")[1].split("Grading failures")[0]


def test_the_report_refuses_what_is_not_a_graded_batch(tmp_path):
    with pytest.raises(FileNotFoundError, match="holds no results"):
        report.load_results(tmp_path)
    write(tmp_path / "results" / "x.json", "[1, 2]")
    with pytest.raises(ValueError, match="not a result record"):
        report.load_results(tmp_path)


@pytest.mark.slow
def test_the_report_renders_offline_in_a_headless_browser(course, tmp_path):
    from tests.browser import IMAGES_LOADED, Browser

    lab1 = graded_folder(tmp_path, LAB, batch(course))
    pages = report.write_report([lab1], tmp_path / "report")
    with Browser() as browser:
        for path in pages:
            page = browser.open(path.as_uri(), offline=True)
            try:
                images = page.evaluate(IMAGES_LOADED)
                text = page.evaluate("document.body.innerText")
                links = page.evaluate("[...document.links].map(a => a.href)")
                page.screenshot(tmp_path / f"{path.stem}.png")
            finally:
                page.close()
            assert page.console_errors == [], (path.name, page.console_errors)
            assert page.failed_requests == [], (path.name, page.failed_requests)
            assert all(u.startswith(("file:", "data:")) for u in page.requests), page.requests
            assert all(img["width"] > 0 and img["alt"] for img in images), images
            for link in links:
                assert link.startswith("file:") and \
                    (tmp_path / "report" / link.rsplit("/", 1)[-1]).exists(), link
            if path.name == f"{LAB}.html":
                assert len(images) == 4 and "class report" in text
            assert (tmp_path / f"{path.stem}.png").stat().st_size > 10_000


def test_grade_help_describes_every_argument():
    import argparse

    from rlcourse.grading.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(commands.choices) == {"one", "batch", "report"}
    for name, sub in commands.choices.items():
        for action in sub._actions:
            if not isinstance(action, argparse._HelpAction):
                assert action.help and len(action.help.split()) >= 3, (name, action.dest)
    shown = subprocess.run([str(BIN / "rlcourse-grade"), "batch", "--help"],
                           capture_output=True, text=True, check=True).stdout
    assert "--course" in shown and "late policy" in shown


@pytest.mark.parametrize("code, flagged", [
    ("from rlcourse.mdp import optimal_q\ndef q_star(mdp):\n    return optimal_q(mdp)\n", True),
    ("import rlcourse.mdp as m\ndef v(mdp, pi):\n    return m.evaluate_policy(mdp, pi)[0]\n", True),
    ("from rlcourse.mdp import TabularMDP, one_hot\n", False),
])
def test_an_answer_that_calls_the_librarys_oracles_is_flagged(code, flagged):
    from rlcourse.grading.engine import integrity_flags

    flags = integrity_flags({"value_iteration": code}, "lab05_bellman")
    assert bool(flags) == flagged, flags
    if flagged:
        assert flags == ["answer cell 'value_iteration' calls the course's oracle for Q* or V^pi"]


def test_the_term_reaches_a_postgresql_gradebook(course, postgres):
    """Due dates, timestamps, extensions, penalties, comments and a reviewer's score, in
    PostgreSQL as in SQLite (the server is a throwaway one; see tests/conftest.py)."""
    from nbgrader.api import Gradebook

    rs = [r for r in batch(course) if r["student"] != "=dave"]
    for _ in range(2):  # idempotent
        exports.write_gradebook(rs, postgres, solution_path(LAB), due=course.due["lab01"],
                                extensions={"carol": 48})
    with Gradebook(postgres) as gb:
        bob = gb.find_submission(LAB, "bob")
        assert bob.timestamp == dt.datetime(2027, 1, 19, 23, 0)  # naive UTC, as nbgrader keeps
        assert bob.assignment.duedate == dt.datetime(2027, 1, 18, 17, 0)
        assert gb.find_submission_notebook(LAB, LAB, "bob").late_submission_penalty == \
            pytest.approx(1.6)
        comment = gb.find_comment("rollout", LAB, LAB, "mallory")
        assert comment.auto_comment == "Flagged for review: this cell reads sys.modules."
        grade = gb.find_grade("check_rollout", LAB, LAB, "mallory")
        assert grade.needs_manual_grade
        grade.manual_score = 3.0  # a reviewer's decision
        gb.db.commit()
    exports.write_gradebook(rs, postgres, solution_path(LAB), due=course.due["lab01"])
    with Gradebook(postgres) as gb:
        grade = gb.find_grade("check_rollout", LAB, LAB, "mallory")
        assert grade.manual_score == 3.0 and not grade.needs_manual_grade


def test_make_help_lists_every_target_with_what_it_does():
    shown = subprocess.run(["make", "--no-print-directory", "help"], cwd=REPO,
                           capture_output=True, text=True, check=True, timeout=60).stdout
    phony = re.search(r"^\.PHONY:(.*?)(?<!\\)$", (REPO / "Makefile").read_text(),
                      re.M | re.S).group(1).replace("\\\n", " ").split()
    listed = {line.split()[0]: line.split(None, 1)[1] for line in shown.splitlines()
              if line.startswith("  ") and line.split()}
    assert set(listed) == set(phony), set(listed) ^ set(phony)
    assert all(len(text.split()) >= 3 for text in listed.values()), listed
    assert not any(line.lstrip().startswith(("#", "$(", "@")) for line in shown.splitlines())
