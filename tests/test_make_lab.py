"""`make lab` serves JupyterLab headless, prints its URL, and the lab notebook loads in it."""

from __future__ import annotations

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


def test_make_lab_serves_the_lab_notebook_headless(tmp_path):
    port, token = free_port(), "rlcourse-test-token"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "BROWSER")}
    env["JUPYTER_RUNTIME_DIR"] = str(tmp_path / "runtime")
    args = f"--port={port} --IdentityProvider.token={token} --ServerApp.ip=127.0.0.1"
    # The student saved work in lab 01 before; `make lab` must keep it and add the rest.
    work = tmp_path / "work"
    released = json.loads((REPO / "labs" / "lab01_mdps" / "lab01_mdps.ipynb").read_text())
    released["cells"].append({"cell_type": "markdown", "id": "saved-by-student", "metadata": {},
                              "source": "my saved answers"})
    (work / "lab01_mdps").mkdir(parents=True)
    (work / "lab01_mdps" / "lab01_mdps.ipynb").write_text(json.dumps(released))
    server = subprocess.Popen(["make", "--no-print-directory", "lab", f"ARGS={args}",
                               f"WORK={work}"], cwd=REPO,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              start_new_session=True)
    output = []
    try:
        deadline = time.monotonic() + 600  # a hang guard, not a speed test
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
        for _ in range(600):  # up to 5 minutes: a hang guard
            try:
                status = urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=5)
                break
            except OSError:
                time.sleep(0.5)
        else:
            raise AssertionError("make lab's server never answered (hung):\n" + "".join(output))
        assert status.status == 200
        page = urllib.request.urlopen(urllib.request.Request(
            f"{base}/lab/tree/lab01_mdps/lab01_mdps.ipynb",
            headers={"Authorization": f"token {token}"}), timeout=30)
        html = page.read().decode()
        assert page.status == 200 and '"appName": "JupyterLab"' in html, html[:500]
        # A student's JupyterLab: nbgrader's menus off, and no formgrader to reach.
        config = json.loads(re.search(r'<script id="jupyter-config-data" type="application/json">'
                                      r"(.*?)</script>", html, re.S).group(1))
        assert "@jupyter/nbgrader" in config["disabledExtensions"], config["disabledExtensions"]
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
    finally:
        os.killpg(server.pid, signal.SIGTERM)
    try:
        rest, _ = server.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)
        rest, _ = server.communicate()
    log = "".join(output) + (rest or "")
    # nbgrader stays silent: no "No nbgrader_config.py found", no extension loaded.
    said = [line for line in log.splitlines() if "nbgrader" in line.lower()
            and "GET /formgrader" not in line]
    assert not said, said
