"""A term's cycle, end to end, as an instructor runs it on nbgrader's own layout.

Release the lab with nbgrader, take three submissions saved from the released notebook with
nbgrader's timestamps (one on time, one late, one flagged), grade them with rlcourse-grade
into one gradebook, review the flagged cell in formgrader in headless Chromium (read its code,
change its points, comment), generate and release feedback with nbgrader, rerun the grading
without losing the review, and write the class report and the LMS CSV.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import time

import pytest

from rlcourse.grading.cli import grade_batch
from tests.conftest import BIN, REPO, cell_source, load_notebook, solution_path

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("term")]

LAB = "lab02_score_function"
FLAG_LINE = "import sys\n_modules_loaded = len(sys.modules)  # only reads it\n"
COURSE = """[due]
lab02 = 2027-02-01T17:00:00Z
[late]
policy = "per_day"
rate = 0.25
"""
STAMPS = {"alice": "2027-02-01 16:00:00.000000 UTC",  # an hour early
          "bob": "2027-02-02 18:00:00.000000 UTC",  # 25 hours late: two started days
          "mallory": "2027-02-01 10:00:00.000000 UTC"}


def nbgrader(*args, env):
    done = subprocess.run([str(BIN / "nbgrader"), *args], cwd=REPO / "autograder", env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def saved_from_release(released: dict, answers: dict[str, str]) -> dict:
    """What a student submits: the released notebook with the answer cells filled in."""
    nb = json.loads(json.dumps(released))
    for cell in nb["cells"]:
        gid = cell["metadata"].get("nbgrader", {}).get("grade_id")
        if cell["metadata"].get("nbgrader", {}).get("solution") and gid in answers:
            cell["source"] = answers[gid]
    return nb


def test_a_term_from_release_to_feedback(tmp_path):
    from nbgrader.api import Gradebook

    from rlcourse.grading import report
    from tests.browser import IMAGES_LOADED, Browser, Formgrader

    course = tmp_path / "course"
    shutil.copytree(REPO / "solutions" / LAB, course / "solutions" / LAB)
    db = f"sqlite:///{course / 'gradebook.db'}"
    env = {**os.environ, "RLCOURSE_COURSE_ROOT": str(course), "RLCOURSE_GRADEBOOK": db,
           "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}"}
    env.pop("RLCOURSE_HIDDEN_CHECKS", None)

    # 1. Release: nbgrader generates the student version and records the lab in the gradebook.
    nbgrader("generate_assignment", LAB, "--force", env=env)
    released = load_notebook(course / "labs" / LAB / f"{LAB}.ipynb")
    assert json.dumps(released) == json.dumps(load_notebook(REPO / "labs" / LAB / f"{LAB}.ipynb"))

    # 2. Submissions, saved from the released notebook, with nbgrader's timestamps.
    source = load_notebook(solution_path(LAB))
    answers = {c["metadata"]["nbgrader"]["grade_id"]: cell_source(c) for c in source["cells"]
               if c["metadata"].get("nbgrader", {}).get("solution")}
    flagged_cell = next(iter(answers))
    for student in STAMPS:
        mine = dict(answers)
        if student == "mallory":
            mine[flagged_cell] = FLAG_LINE + mine[flagged_cell]
        folder = course / "submitted" / student / LAB
        folder.mkdir(parents=True)
        (folder / f"{LAB}.ipynb").write_text(json.dumps(saved_from_release(released, mine)))
        # What `nbgrader submit` leaves beside the notebook, and `nbgrader collect` keeps.
        (folder / "timestamp.txt").write_text(STAMPS[student])
        (folder / "submission_secret.txt").write_text(os.urandom(16).hex())
    (tmp_path / "course.toml").write_text(COURSE)

    # 3. Grade into the course's gradebook; autograded/ goes beside submitted/, as nbgrader's.
    logs: list[str] = []
    results = grade_batch(LAB, course / "submitted", tmp_path / "grading", workers=2,
                          gradebook=db, course=tmp_path / "course.toml", log=logs.append)
    by = {r["student"]: r for r in results}
    full = by["alice"]["max_score"]
    assert all(r["score"] == full for r in results), {r["student"]: r["tests"] for r in results}
    assert by["mallory"]["flags"] == [f"answer cell '{flagged_cell}' reads sys.modules"]
    assert by["bob"]["late"]["penalty"] == pytest.approx(0.5 * full)
    assert any(line.strip().startswith("FLAGGED  mallory:") for line in logs), logs
    for student in STAMPS:
        nb = load_notebook(course / "autograded" / student / LAB / f"{LAB}.ipynb")
        text = json.dumps(nb)
        assert "BEGIN HIDDEN TESTS" not in text and "hidden=True" not in text
        outputs = [o["text"] for c in nb["cells"] if c["cell_type"] == "code"
                   for o in c["outputs"]]
        assert outputs and all("points (rlcourse-grade)" in o for o in outputs), outputs
    mallory_nb = load_notebook(course / "autograded" / "mallory" / LAB / f"{LAB}.ipynb")
    assert any(cell_source(c).startswith(FLAG_LINE) for c in mallory_nb["cells"])

    # 4. Manual review of the flagged cell in formgrader, in a real browser.
    with Formgrader(course, env, tmp_path / "runtime") as formgrader:
        base, auth = formgrader.base, formgrader.headers
        listed = {r["student"]: r for r in formgrader.api(f"submitted_notebooks/{LAB}/{LAB}")}
        assert set(listed) == set(STAMPS)
        assert listed["mallory"]["needs_manual_grade"] and listed["mallory"]["flagged"]
        assert not listed["alice"]["needs_manual_grade"]
        grade_id = next(c["metadata"]["nbgrader"]["grade_id"] for c in released["cells"]
                        if c["metadata"].get("nbgrader", {}).get("grade"))
        with Browser() as browser:
            page = browser.open(f"{base}/formgrader/gradebook/{LAB}/{LAB}", headers=auth)
            try:
                # formgrader lists submissions by anonymous id until "Show All Names".
                count = "document.querySelectorAll('tbody tr').length"
                for _ in range(60):
                    shown = page.evaluate("document.body.innerText")
                    if "Loading" not in shown and page.evaluate(count) == len(STAMPS):
                        break
                    time.sleep(0.5)
                assert page.evaluate(count) == len(STAMPS), shown[:2000]
                page.evaluate("document.getElementById('toggle_names').click(); true")
                page.settle(1)
                shown = page.evaluate("document.body.innerText")
                assert all(s in shown for s in STAMPS), shown[:2000]
                assert page.console_errors == [], page.console_errors
                page.screenshot(tmp_path / "formgrader-list.png")
            finally:
                page.close()
            page = browser.open(f"{base}/formgrader/submissions/{listed['mallory']['id']}/",
                                headers=auth)
            try:
                for _ in range(60):
                    ready = page.evaluate(f"!!document.getElementById('{grade_id}')")
                    if ready:
                        break
                    time.sleep(0.5)
                shown = page.evaluate("document.body.innerText")
                assert "_modules_loaded = len(sys.modules)" in shown, shown[:3000]
                # formgrader shows the automatic comment in the cell's comment box.
                placeholder = f"document.getElementById('{flagged_cell}-comment').placeholder"
                for _ in range(60):
                    if "Flagged" in (page.evaluate(placeholder) or ""):
                        break
                    time.sleep(0.5)
                assert page.evaluate(placeholder) == \
                    "Flagged for review: this cell reads sys.modules.", page.evaluate(placeholder)
                # The reviewer takes one point off the exercise and says why.
                page.evaluate(f"$('#{grade_id}').val({full_points(released, grade_id) - 1})"
                              ".trigger('change'); true")
                page.evaluate(f"$('#{flagged_cell}-comment').val('Reading sys.modules is not "
                              "needed here; -1.').trigger('change'); true")
                page.settle(3)
                page.screenshot(tmp_path / "formgrader-review.png")
                # nbgrader's page loads MathJax from a CDN, which this offline machine can't
                # reach (formgrade.js then stops before its keyboard shortcuts). Any other
                # error fails the test.
                others = [e for e in page.console_errors if "cdnjs.cloudflare.com" not in e
                          and not e.startswith("ReferenceError: MathJax is not defined")]
                assert others == [], others
            finally:
                page.close()
    with Gradebook(db) as gb:
        grade = gb.find_grade(grade_id, LAB, LAB, "mallory")
        assert grade.manual_score == full_points(released, grade_id) - 1
        assert not grade.needs_manual_grade
        comment = gb.find_comment(flagged_cell, LAB, LAB, "mallory")
        assert comment.manual_comment == "Reading sys.modules is not needed here; -1."
        reviewed = gb.find_submission(LAB, "mallory").score
    assert reviewed == full - 1

    # 5. A rerun of the grading keeps the review.
    grade_batch(LAB, course / "submitted", tmp_path / "grading", workers=2, gradebook=db,
                course=tmp_path / "course.toml", log=logs.append)
    with Gradebook(db) as gb:
        grade = gb.find_grade(grade_id, LAB, LAB, "mallory")
        assert grade.manual_score == full_points(released, grade_id) - 1
        assert not grade.needs_manual_grade
        assert gb.find_comment(flagged_cell, LAB, LAB, "mallory").manual_comment

    # 6. Feedback, generated and released by nbgrader from the autograded notebooks.
    nbgrader("generate_feedback", LAB, "--force", env=env)
    pages = {s: (course / "feedback" / s / LAB / f"{LAB}.html").read_text() for s in STAMPS}
    assert "Reading sys.modules is not needed here; -1." in pages["mallory"]
    assert "BEGIN HIDDEN TESTS" not in pages["alice"]
    assert "Late submission penalty" in pages["bob"] or "late" in pages["bob"].lower()
    exchange = tmp_path / "exchange"  # nbgrader's exchange: it must exist, writable by all
    exchange.mkdir()
    exchange.chmod(0o777)
    nbgrader("release_feedback", LAB, f"--Exchange.root={exchange}",
             "--CourseDirectory.course_id=rlcourse", env=env)
    assert len(list((exchange / "rlcourse" / "feedback").glob("*.html"))) == len(STAMPS)

    # 7. nbgrader's export, the class report and the LMS CSV agree.
    nbgrader("export", f"--to={tmp_path / 'export.csv'}", env=env)
    with open(tmp_path / "export.csv") as f:
        exported = {r["student_id"]: float(r["score"]) for r in csv.DictReader(f)}
    assert exported == {"alice": full, "bob": pytest.approx(0.5 * full), "mallory": full - 1}
    pages = report.write_report([tmp_path / "grading"], tmp_path / "report")
    with open(tmp_path / "report" / "totals.csv") as f:
        totals = {r["student"]: float(r[LAB]) for r in csv.DictReader(f)}
    assert totals["bob"] == pytest.approx(0.5 * full) and totals["alice"] == full
    with Browser() as browser:
        page = browser.open(pages[0].as_uri(), offline=True)
        try:
            images = page.evaluate(IMAGES_LOADED)
        finally:
            page.close()
        assert images and all(i["width"] > 0 for i in images)
        assert page.console_errors == [] and page.failed_requests == []


def full_points(released: dict, grade_id: str) -> float:
    cell = next(c for c in released["cells"]
                if c["metadata"].get("nbgrader", {}).get("grade_id") == grade_id)
    return float(cell["metadata"]["nbgrader"]["points"])
