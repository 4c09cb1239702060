"""`make lab` serves JupyterLab headless, prints its URL, and the lab notebook loads in it."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import time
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
    server = subprocess.Popen(["make", "--no-print-directory", "lab", f"ARGS={args}"], cwd=REPO,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              start_new_session=True)
    output = []
    try:
        deadline = time.monotonic() + 120
        url = None
        while time.monotonic() < deadline and url is None:
            line = server.stdout.readline()
            if not line:
                break
            output.append(line)
            match = re.search(rf"(http://127\.0\.0\.1:{port}/lab\?token=\S+)", line)
            url = match.group(1) if match else None
        assert url, "make lab printed no URL:\n" + "".join(output)

        base = f"http://127.0.0.1:{port}"
        # The URL is logged as the server starts; give it a moment to accept connections.
        for _ in range(60):
            try:
                status = urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=5)
                break
            except OSError:
                time.sleep(0.5)
        assert status.status == 200
        page = urllib.request.urlopen(urllib.request.Request(
            f"{base}/lab/tree/lab01_mdps/lab01_mdps.ipynb",
            headers={"Authorization": f"token {token}"}), timeout=30)
        html = page.read().decode()
        assert page.status == 200 and '"appName": "JupyterLab"' in html, html[:500]

        request = urllib.request.Request(
            f"{base}/api/contents/lab01_mdps/lab01_mdps.ipynb?content=1",
            headers={"Authorization": f"token {token}"})
        model = json.load(urllib.request.urlopen(request, timeout=30))
        assert model["type"] == "notebook"
        cells = model["content"]["cells"]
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
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
