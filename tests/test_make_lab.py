"""`make lab` serves JupyterLab headless, prints its URL, and the lab notebook loads in it."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request

import pytest

from tests.conftest import REPO, cell_source

pytestmark = pytest.mark.slow


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def served_lab(tmp_path, work, *, args: str = "", env: dict | None = None):
    """``make lab`` on ``work``, headless on a free local port: yields ``(base URL, token,
    the log so far)``, and stops the server afterwards. Every wait is a hang guard, not a
    speed test."""
    port, token = free_port(), "rlcourse-test-token"
    environ = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "BROWSER")}
    environ.update(env or {}, JUPYTER_RUNTIME_DIR=str(tmp_path / "runtime"))
    args = (f"--port={port} --IdentityProvider.token={token} --ServerApp.ip=127.0.0.1 "
            + args).strip()
    server = subprocess.Popen(["make", "--no-print-directory", "lab", f"ARGS={args}",
                               f"WORK={work}"], cwd=REPO, env=environ, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, start_new_session=True)
    output = []
    try:
        deadline = time.monotonic() + 600
        url = None
        while time.monotonic() < deadline and url is None:
            line = server.stdout.readline()
            if not line:
                break
            output.append(line)
            match = re.search(rf"(http://127\.0\.0\.1:{port}/lab\?token=\S+)", line)
            url = match.group(1) if match else None
        assert url, "make lab printed no URL (hung, or it failed):\n" + "".join(output)
        base = f"http://127.0.0.1:{port}"
        # The URL is logged as the server starts; give it a moment to accept connections.
        for _ in range(600):  # up to 5 minutes
            try:
                status = urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=5)
                break
            except OSError:
                time.sleep(0.5)
        else:
            raise AssertionError("make lab's server never answered (hung):\n" + "".join(output))
        assert status.status == 200
        yield base, token, output
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            rest, _ = server.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            rest, _ = server.communicate()
        output.append(rest or "")


def test_make_lab_serves_the_lab_notebook_headless(tmp_path):
    # The student saved work in lab 01 before; `make lab` must keep it and add the rest.
    work = tmp_path / "work"
    released = json.loads((REPO / "labs" / "lab01_mdps" / "lab01_mdps.ipynb").read_text())
    released["cells"].append({"cell_type": "markdown", "id": "saved-by-student", "metadata": {},
                              "source": "my saved answers"})
    (work / "lab01_mdps").mkdir(parents=True)
    (work / "lab01_mdps" / "lab01_mdps.ipynb").write_text(json.dumps(released))
    with served_lab(tmp_path, work) as (base, token, output):
        page = urllib.request.urlopen(urllib.request.Request(
            f"{base}/lab/tree/lab01_mdps/lab01_mdps.ipynb",
            headers={"Authorization": f"token {token}"}), timeout=30)
        html = page.read().decode()
        assert page.status == 200 and '"appName": "JupyterLab"' in html, html[:500]
        # A student's JupyterLab: nbgrader's menus off, and no formgrader to reach.
        config = json.loads(re.search(r'<script id="jupyter-config-data" type="application/json">'
                                      r"(.*?)</script>", html, re.S).group(1))
        assert "@jupyter/nbgrader" in config["disabledExtensions"], config["disabledExtensions"]
        # Nor the news prompt: a class's machines may have no internet, and it covers the lab.
        assert "@jupyterlab/apputils-extension:announcements" in config["disabledExtensions"]
        try:
            urllib.request.urlopen(urllib.request.Request(
                f"{base}/formgrader", headers={"Authorization": f"token {token}"}), timeout=30)
            raise AssertionError("a student's server serves formgrader")
        except urllib.error.HTTPError as exc:
            assert exc.code == 404

        request = urllib.request.Request(
            f"{base}/api/contents/lab01_mdps/lab01_mdps.ipynb?content=1",
            headers={"Authorization": f"token {token}"})
        model = json.load(urllib.request.urlopen(request, timeout=30))
        assert model["type"] == "notebook"
        cells = model["content"]["cells"]
        assert cell_source(cells[-1]) == "my saved answers"  # the saved work, not the release
        assert {p.name for p in work.iterdir()} == {p.name for p in (REPO / "labs").iterdir()
                                                    if p.is_dir()}
        checks = [cell_source(c) for c in cells
                  if c["metadata"].get("nbgrader", {}).get("grade")]
        assert 'with checks():\n    check("lab01.rollout", rollout)' in checks
        stubs = [cell_source(c) for c in cells
                 if c["metadata"].get("nbgrader", {}).get("solution")]
        assert stubs and all("raise NotImplementedError()" in s for s in stubs)

        kernels = urllib.request.Request(f"{base}/api/kernelspecs",
                                         headers={"Authorization": f"token {token}"})
        assert "python3" in json.load(urllib.request.urlopen(kernels, timeout=30))["kernelspecs"]

    log = "".join(output)
    # nbgrader stays silent: no "No nbgrader_config.py found", no extension loaded.
    said = [line for line in log.splitlines() if "nbgrader" in line.lower()
            and "GET /formgrader" not in line]
    assert not said, said


# What the page is asked, through JupyterLab's own application object (exposed with
# --LabApp.expose_app_in_browser): the open notebook, its kernel, and its cells.
# A headless tab has no focus: the notebook is found by its path and activated, so that
# JupyterLab's commands (Run All, Save) act on it as they would after a click.
NOTEBOOK = """(Array.from(window.jupyterapp ? jupyterapp.shell.widgets('main') : [])
  .find(w => w.context && w.context.path === 'lab01_mdps/lab01_mdps.ipynb'))"""
READY = f"""(() => {{ const p = {NOTEBOOK};
  if (p) jupyterapp.shell.activateById(p.id);
  return !!(p && jupyterapp.shell.currentWidget === p && p.context.isReady &&
            p.sessionContext.session &&
            p.sessionContext.session.kernel &&
            p.sessionContext.session.kernel.status === 'idle'); }})()"""
PROGRESS = f"""(() => {{ const p = {NOTEBOOK};
  const code = p.content.widgets.filter(c => c.model.type === 'code');
  return {{kernel: p.sessionContext.session.kernel.status,
          done: code.filter(c => c.model.executionCount !== null).length, total: code.length,
          errors: code.flatMap(c => c.model.outputs.toJSON())
                      .filter(o => o.output_type === 'error').map(o => o.ename + ': ' + o.evalue)}};
}})()"""
# The rendered output of rollout's check cell, as the student sees it: the notebook draws
# only the cells in view, so the cell is scrolled to first.
CHECK_OUTPUT = f"""(async () => {{ const p = {NOTEBOOK};
  const cell = p.content.widgets.find(
    c => c.model.sharedModel.getSource().includes('check("lab01.rollout", rollout)'));
  await p.content.scrollToCell(cell);
  for (let i = 0; i < 20; i++) {{
    const shown = [...document.querySelectorAll('.jp-CodeCell')].find(
      node => (node.querySelector('.jp-InputArea') || node).innerText.includes(
        'check("lab01.rollout", rollout)'));
    const area = shown && shown.querySelector('.jp-OutputArea-output');
    if (area && area.innerText.trim()) return area.innerText;
    await new Promise(done => setTimeout(done, 500));
  }}
  return null; }})()"""


def wait_for(page, expression: str, seconds: float, what: str, until=bool):
    """Poll a JavaScript expression until ``until(value)``: a hang guard that says what hung."""
    deadline = time.monotonic() + seconds
    value = None
    while time.monotonic() < deadline:
        value = page.evaluate(expression)
        if until(value):
            return value
        page.settle(1.0)
    raise AssertionError(f"JupyterLab hung: {what} (last seen: {value!r}); console errors: "
                         f"{page.console_errors[-5:]}")


def test_a_student_runs_the_lab_in_jupyterlab_submits_it_and_make_grade_gives_full_marks(
        tmp_path):
    """The student's whole path, for real: the released lab with its stubs filled in, opened
    in JupyterLab in headless Chromium, run in a real kernel (the check cell shows its tick),
    saved by JupyterLab, handed in with `nbgrader submit`, gathered with `nbgrader collect`,
    and graded by `make grade`, which reads the time from nbgrader's timestamp.txt."""
    from tests.browser import Browser
    from tests.conftest import BIN, filled_in, load_notebook

    lab = "lab01_mdps"
    work = tmp_path / "work"
    (work / lab).mkdir(parents=True)
    typed = filled_in(lab, saved=False)  # typed in, never run
    (work / lab / f"{lab}.ipynb").write_text(json.dumps(typed, indent=1))
    with served_lab(tmp_path, work, args="--LabApp.expose_app_in_browser=True",
                    env={"RLCOURSE_FAST": "1"}) as (base, token, output), Browser() as browser:
        page = browser.open(f"{base}/lab/tree/{lab}/{lab}.ipynb?token={token}", width=1400)
        page.send("Emulation.setFocusEmulationEnabled", enabled=True)
        wait_for(page, READY, 300, "the notebook and its kernel never got ready")
        page.evaluate("jupyterapp.commands.execute('notebook:run-all-cells').then(() => true)")
        progress = wait_for(page, PROGRESS, 600, "running every cell",
                            until=lambda p: p["errors"] or (p["done"] == p["total"]
                                                            and p["kernel"] == "idle"))
        assert not progress["errors"], progress["errors"]
        shown = page.evaluate(CHECK_OUTPUT)
        assert "\u2714" in shown and "lab01.rollout" in shown, shown
        page.evaluate("jupyterapp.commands.execute('docmanager:save').then(() => true)")
        path = work / lab / f"{lab}.ipynb"
        wait_for(page, "true", 60, "saving", until=lambda _: any(
            c.get("outputs") for c in load_notebook(path)["cells"]))
        page.close()
    saved = load_notebook(path)
    code = [c for c in saved["cells"] if c["cell_type"] == "code"]
    assert all(c["execution_count"] for c in code), "JupyterLab saved unexecuted cells"
    ticks = [c for c in code if "\u2714" in json.dumps(c["outputs"], ensure_ascii=False)]
    assert len(ticks) >= 4, "the saved file lost the check cells' ticks"
    answers = {c["metadata"]["nbgrader"]["grade_id"]: cell_source(c) for c in saved["cells"]
               if c["metadata"].get("nbgrader", {}).get("solution")}
    assert answers == {c["metadata"]["nbgrader"]["grade_id"]: cell_source(c)
                       for c in typed["cells"] if c["metadata"].get("nbgrader", {}).get("solution")}

    # Hand it in through nbgrader's exchange, as a course on one machine does.
    course, exchange = tmp_path / "course", tmp_path / "exchange"
    for folder in ("solutions", "labs"):
        (course / folder).mkdir(parents=True)
        subprocess.run(["cp", "-r", str(REPO / folder / lab), str(course / folder)], check=True)
    exchange.mkdir()
    env = {**os.environ, "RLCOURSE_COURSE_ROOT": str(course),
           "RLCOURSE_GRADEBOOK": f"sqlite:///{course / 'gradebook.db'}"}
    flags = ["--course=rlcourse", f"--Exchange.root={exchange}"]

    def nbgrader(*args, cwd):
        result = subprocess.run([str(BIN / "nbgrader"), *args], cwd=cwd, env=env,
                                capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]

    nbgrader("generate_assignment", lab, "--force", cwd=REPO / "autograder")
    nbgrader("release_assignment", lab, *flags, "--force", cwd=REPO / "autograder")
    nbgrader("submit", lab, *flags, cwd=work)
    nbgrader("collect", lab, *flags, cwd=REPO / "autograder")
    (student,) = [p.name for p in (course / "submitted").iterdir()]
    stamp = (course / "submitted" / student / lab / "timestamp.txt").read_text()
    # The term: due a day after the submission. The file's own time is set a week late, so
    # only nbgrader's timestamp.txt can make the submission on time.
    import datetime as dt

    from nbgrader.utils import parse_utc

    submitted = parse_utc(stamp).replace(tzinfo=dt.UTC)
    due = submitted + dt.timedelta(days=1)
    (tmp_path / "course.toml").write_text(
        f'[due]\nlab01 = {due.strftime("%Y-%m-%dT%H:%M:%SZ")}\n'
        '[late]\npolicy = "per_day"\nrate = 0.1\n')
    week_late = (submitted + dt.timedelta(days=8)).timestamp()
    os.utime(course / "submitted" / student / lab / f"{lab}.ipynb", (week_late, week_late))
    out = tmp_path / "grading"
    result = subprocess.run(["make", "--no-print-directory", "grade", "LAB=lab01",
                             f"SUBMISSIONS={course / 'submitted'}", f"OUT={out}", "WORKERS=1",
                             f"COURSE={tmp_path / 'course.toml'}"], cwd=REPO,
                            env={**os.environ, "RLCOURSE_FAST": "1"}, capture_output=True,
                            text=True, timeout=1200)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert f"{student}: 10/10" in result.stdout, result.stdout
    graded = json.loads((out / "results" / f"{student}.json").read_text())
    assert graded["score"] == graded["max_score"] == 10
    assert graded["submitted_from"] == "timestamp.txt"
    assert graded["late"]["penalty"] == 0 and graded["late"]["seconds_late"] == 0, graded["late"]
    import csv

    with open(out / "grades.csv") as f:
        (row,) = [r for r in csv.DictReader(f)
                  if r["student"] == student and r["test"] == "total"]
    assert float(row["points"]) == float(row["max_points"]) == 10, row
    assert row["late_penalty"] in ("", "0", "0.0"), row
