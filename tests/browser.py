"""Headless Chromium driven over the DevTools protocol, for tests that look at pages as a
person would: console errors, failed requests, what scripts see, screenshots.

One :class:`Browser` is one Chromium process with a throwaway profile. :meth:`Browser.open`
loads a page in a fresh tab and returns a :class:`Page` that has recorded every console error,
uncaught exception and failed request of the load. ``offline=True`` blocks the network for the
tab, so a page that needs the internet fails its test instead of passing on a connected machine.
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest


def chromium() -> str:
    """The Chromium binary, or a skip that says how to get it."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if not browser:
        pytest.skip("chromium is not installed (make testdeps installs it)")
    return browser


class Page:
    """A loaded tab: what went wrong while it loaded, and a way to ask it things."""

    def __init__(self, browser: Browser, target: dict):
        import websocket

        self.browser = browser
        self.target = target
        self.ws = websocket.create_connection(target["webSocketDebuggerUrl"], timeout=60,
                                              suppress_origin=True)
        self._id = 0
        self.console_errors: list[str] = []
        self.failed_requests: list[str] = []
        self.requests: list[str] = []
        self.blocked: list[str] = []
        self.allowed_prefix: str | None = None
        self._loaded = False

    def send(self, method: str, **params) -> dict:
        self._id += 1
        me = self._id
        self.ws.send(json.dumps({"id": me, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv())
            if message.get("id") == me:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self._event(message)

    def _event(self, message: dict) -> None:
        method, params = message.get("method"), message.get("params", {})
        if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            self.console_errors.append(" ".join(str(a.get("value", a.get("description", "")))
                                                for a in params.get("args", [])))
        elif method == "Runtime.exceptionThrown":
            details = params.get("exceptionDetails", {})
            self.console_errors.append(details.get("exception", {}).get("description")
                                       or details.get("text", "exception"))
        elif method == "Log.entryAdded" and params.get("entry", {}).get("level") == "error":
            entry = params["entry"]
            self.console_errors.append(f"{entry.get('text')} ({entry.get('url', '')})")
        elif method == "Network.requestWillBeSent":
            self.requests.append(params.get("request", {}).get("url", ""))
        elif method == "Network.loadingFailed":
            self.failed_requests.append(f"{params.get('errorText')} "
                                        f"(request {params.get('requestId')})")
        elif method == "Page.loadEventFired":
            self._loaded = True
        elif method == "Fetch.requestPaused":
            # Only the allowed server is reachable: anything else fails as if offline. The
            # reply is sent without waiting for it (send() ignores replies it did not ask for).
            url = params.get("request", {}).get("url", "")
            self._id += 1
            if url.startswith(self.allowed_prefix or "\0") or url.startswith(("data:", "blob:")):
                reply = {"method": "Fetch.continueRequest",
                         "params": {"requestId": params["requestId"]}}
            else:
                self.blocked.append(url)
                reply = {"method": "Fetch.failRequest",
                         "params": {"requestId": params["requestId"],
                                    "errorReason": "InternetDisconnected"}}
            self.ws.send(json.dumps({"id": self._id, **reply}))

    def _pump(self, seconds: float, poll: float, until=lambda: False) -> None:
        """Record the page's events for ``seconds``, or until ``until()`` holds."""
        import websocket

        deadline = time.monotonic() + seconds
        self.ws.settimeout(poll)
        try:
            while not until() and time.monotonic() < deadline:
                try:
                    self._event(json.loads(self.ws.recv()))
                except websocket.WebSocketTimeoutException:
                    continue
        finally:
            self.ws.settimeout(60)

    def wait_loaded(self, timeout: float = 60) -> None:
        self._pump(timeout, 1, until=lambda: self._loaded)
        assert self._loaded, f"{self.target.get('url')} did not finish loading in {timeout:g} s"

    def evaluate(self, expression: str):
        """The JSON value of a JavaScript expression in the page (promises awaited)."""
        result = self.send("Runtime.evaluate", expression=expression, returnByValue=True,
                           awaitPromise=True)
        if "exceptionDetails" in result:
            raise AssertionError(f"{expression[:80]}... threw "
                                 f"{result['exceptionDetails'].get('text')}")
        return result["result"].get("value")

    def settle(self, seconds: float = 0.5) -> None:
        """Read events for a while (late console errors, lazy images)."""
        self._pump(seconds, 0.1)

    def screenshot(self, path: Path, full_page: bool = True) -> Path:
        data = self.send("Page.captureScreenshot", format="png", captureBeyondViewport=full_page)
        Path(path).write_bytes(base64.b64decode(data["data"]))
        return Path(path)

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            urllib.request.urlopen(f"{self.browser.base}/json/close/{self.target['id']}",
                                   timeout=10).read()


class Browser:
    """A headless Chromium with remote debugging on a free local port."""

    def __init__(self):
        self.binary = chromium()
        self.profile = Path(tempfile.mkdtemp(prefix="rlcourse-chromium-"))
        self.process = subprocess.Popen(
            [self.binary, "--headless", "--no-sandbox", "--disable-gpu",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--no-first-run", "--no-default-browser-check", "--mute-audio",
             "--autoplay-policy=no-user-gesture-required", "--remote-debugging-port=0",
             "--remote-allow-origins=*", f"--user-data-dir={self.profile}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not port_file.exists() or not port_file.read_text().strip():
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.quit()
                raise RuntimeError("chromium did not start its DevTools server")
            time.sleep(0.1)
        self.base = f"http://127.0.0.1:{port_file.read_text().split()[0]}"

    def open(self, url: str, *, offline: bool = False, width: int = 1000,
             height: int = 1200, headers: dict[str, str] | None = None,
             only: str | None = None) -> Page:
        """Load ``url`` in a fresh tab; ``headers`` go with every request the page makes
        (an ``Authorization`` header reaches a Jupyter server's API calls too). ``only``: a
        URL prefix (a local server's); every request elsewhere fails as it would offline and
        is listed in ``page.blocked``."""
        request = urllib.request.Request(f"{self.base}/json/new?about:blank", method="PUT")
        target = json.load(urllib.request.urlopen(request, timeout=30))
        page = Page(self, target)
        for domain in ("Page", "Runtime", "Log", "Network"):
            page.send(f"{domain}.enable")
        if headers:
            page.send("Network.setExtraHTTPHeaders", headers=headers)
        if offline:
            page.send("Network.emulateNetworkConditions", offline=True, latency=0,
                      downloadThroughput=-1, uploadThroughput=-1)
        if only:
            page.allowed_prefix = only
            page.send("Fetch.enable", patterns=[{"urlPattern": "*"}])
        page.send("Emulation.setDeviceMetricsOverride", width=width, height=height,
                  deviceScaleFactor=1, mobile=False)
        page.send("Page.navigate", url=url)
        page.wait_loaded()
        page.settle()
        return page

    def quit(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.process.kill()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.quit()


IMAGES_LOADED = """Promise.all([...document.images].map(img => img.complete ? null :
  new Promise(done => { img.onload = img.onerror = done; })))
  .then(() => [...document.images].map(img => ({alt: img.alt, width: img.naturalWidth})))"""


class Formgrader:
    """nbgrader's formgrader, run for real: a Jupyter server started in ``autograder/`` (where
    ``nbgrader_config.py`` is) on a free local port, serving ``root``.

    ``env`` carries ``RLCOURSE_COURSE_ROOT`` and ``RLCOURSE_GRADEBOOK``. :meth:`api` polls
    a formgrader API path until the server answers with JSON.
    """

    token = "formgrader-test"

    def __init__(self, root: Path, env: dict, runtime: Path):
        import socket

        from tests.conftest import BIN, REPO

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.base = f"http://127.0.0.1:{port}"
        self.headers = {"Authorization": f"token {self.token}"}
        # port_retries=0: if the port was taken meanwhile, fail rather than serve on another.
        self.server = subprocess.Popen(
            [str(BIN / "jupyter"), "server", "--no-browser", "--allow-root", f"--port={port}",
             "--ServerApp.port_retries=0", f"--IdentityProvider.token={self.token}",
             f"--ServerApp.root_dir={root}"],
            env={**env, "JUPYTER_RUNTIME_DIR": str(runtime)}, cwd=REPO / "autograder",
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def api(self, path: str, tries: int = 120):
        request = urllib.request.Request(f"{self.base}/formgrader/api/{path}",
                                         headers=self.headers)
        for _ in range(tries):
            try:
                return json.load(urllib.request.urlopen(request, timeout=10))
            except (OSError, ValueError):
                assert self.server.poll() is None, "the formgrader server exited"
                time.sleep(0.5)
        raise AssertionError(f"formgrader never answered {path}")

    def __enter__(self) -> Formgrader:
        return self

    def __exit__(self, *exc) -> None:
        import os
        import signal

        os.killpg(self.server.pid, signal.SIGTERM)
        self.server.wait(timeout=30)
