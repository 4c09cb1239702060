"""What a student's kernel can and cannot see or do under the grader's sandbox."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rlcourse.grading.engine import sandbox_paths
from rlcourse.grading.sandbox import Limits, SandboxedKernel, bubblewrap_available
from tests.conftest import REPO

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not bubblewrap_available(), reason="needs bubblewrap")]

PROBE = r"""
import json, os, socket, subprocess
def can(f):
    try:
        f()
        return True
    except Exception:
        return False
def read(p):
    with open(p) as fh:
        fh.read(1)
def importable(name):
    __import__(name)
def connect():
    socket.create_connection(("1.1.1.1", 80), timeout=2)
def loopback():
    # A listener the test itself holds open on the grader's loopback: reachable from any
    # process that shares the grader's network, refused inside a network namespace.
    socket.create_connection(("127.0.0.1", %(port)d), timeout=2)
def fill_tmp():
    with open("/tmp/big", "wb") as f:
        for _ in range(64):
            f.write(b"x" * 2**20)
def stub_check():
    from rlcourse.checks import check
    check("lab03.gae", None)
def tmp_strays():
    # Everything under /tmp that is neither what the kernel wrote nor on the way to a folder
    # bound into it: a checkout under /tmp must not bring its neighbours along.
    # A hidden folder (an empty mount) shows its name, and holds at most the way to a folder
    # bound back inside it (a checkout under /tmp is hidden, its venv and package bound back).
    bound, hidden = %(bound)r, %(hidden)r
    strays, stack = [], ["/tmp/" + e for e in os.listdir("/tmp") if e not in ("x", "big")]
    while stack:
        path = stack.pop()
        if path in bound:
            continue
        if path in hidden or any(b.startswith(path + "/") for b in bound):
            if os.path.isdir(path) and not os.path.islink(path):
                stack.extend(path + "/" + child for child in os.listdir(path))
        else:
            strays.append(path)
    return sorted(strays)
report = {
  "solutions": sorted(os.listdir(%(repo)r + "/solutions")) if os.path.isdir(%(repo)r + "/solutions") else None,
  "hidden_checks": can(lambda: read(%(repo)r + "/autograder/hidden_checks/lab01.py")),
  "elsewhere_checks": can(lambda: read(%(elsewhere)r + "/lab03.py")),
  "reference": can(lambda: importable("rlcourse.reference.lab03_policy_gradients")),
  "later_reference": can(lambda: importable("rlcourse.reference.lab05_bellman")),
  "earlier_reference": can(lambda: importable("rlcourse.reference.lab02_score_function")),
  "other_reference_file": os.path.exists(%(repo)r + "/src/rlcourse/reference/__init__.py"),
  "checks": can(lambda: importable("rlcourse.checks.lab03")),
  "checks_source": os.listdir(%(repo)r + "/src/rlcourse/checks"),
  "grading": can(lambda: importable("rlcourse.grading.engine")),
  "stub_check": can(stub_check),
  "probes": can(lambda: importable("rlcourse.probes")),
  "torch": can(lambda: importable("torch")),
  "package": __import__("rlcourse").__file__,
  "write_repo": can(lambda: open(%(repo)r + "/src/x", "w")),
  "write_root": can(lambda: open("/etc/x", "w")),
  "write_hidden": can(lambda: open(%(repo)r + "/x", "w")),
  "write_tmp": can(lambda: open("/tmp/x", "w").write("ok")),
  "write_work": can(lambda: open("x", "w").write("ok")),
  "write_sockets": can(lambda: open(%(sockets)r + "/x", "w").write("ok")),
  "fill_tmp": can(fill_tmp),
  "internet": can(connect),
  "loopback": can(loopback),
  "uid": os.getuid(),
  "tmp": os.listdir("/tmp"),
  "tmp_strays": tmp_strays(),
  "env": dict(os.environ),
}
print("REPORT" + json.dumps(report))
"""


def test_the_kernel_sees_only_what_it_needs(tmp_path, monkeypatch):
    # Hidden checks kept outside the checkout, and a secret in the grader's environment.
    elsewhere = tmp_path / "hidden_checks"
    elsewhere.mkdir()
    (elsewhere / "lab03.py").write_text("SECRET = 1\n")
    monkeypatch.setenv("RLCOURSE_HIDDEN_CHECKS", str(elsewhere))
    monkeypatch.setenv("GRADER_SECRET", "do-not-leak")
    stub = tmp_path / "stub.py"
    from rlcourse.grading.engine import CHECKS_STUB

    stub.write_text(CHECKS_STUB)
    hidden, shown, replace = sandbox_paths(REPO, "lab03_policy_gradients", [], stub)
    limits = Limits(cell_seconds=60, tmp_bytes=32 * 2**20)
    kernel = SandboxedKernel(tmp_path / "work", hidden, limits, show=shown, replace=replace)
    import socket
    import subprocess
    import sys

    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    import rlcourse

    bound = [tmp_path / "work", Path(sys.prefix), Path(rlcourse.__file__).parents[1]]
    values = {"repo": str(REPO), "elsewhere": str(elsewhere), "sockets": str(tmp_path / "work"),
              "port": listener.getsockname()[1],
              "bound": ["/tmp/work", *(str(p.resolve()) for p in bound)],
              "hidden": [str(Path(p).resolve()) for p in hidden]}
    try:
        # The probe can fail: its loopback test, run outside the sandbox, reaches the listener.
        probe = PROBE % values
        loopback = probe[probe.index("def loopback():"):probe.index("def fill_tmp():")]
        plain = subprocess.run([sys.executable, "-c", f"import socket\n{loopback}\nloopback()"],
                               capture_output=True, text=True, timeout=60)
        assert plain.returncode == 0, plain.stderr[-2000:]
        kernel.start()
        out = kernel.execute(probe)
    finally:
        kernel.shutdown()
        listener.close()
    assert out.status == "ok", out.error
    report = json.loads(out.stdout.split("REPORT", 1)[1])
    assert report["solutions"] in (None, [])
    assert not report["hidden_checks"] and not report["elsewhere_checks"]
    assert not report["reference"], "the reference solution of the graded lab is importable"
    assert not report["later_reference"], "a later lab's reference is importable"
    assert report["earlier_reference"] and report["other_reference_file"]
    assert not report["checks"] and report["checks_source"] == ["__init__.py"]
    assert not report["grading"]
    assert report["stub_check"] and report["probes"] and report["torch"]
    import rlcourse

    # The kernel imports the package the grader runs (and shows), not whatever the venv's
    # install points to: a checkout under /tmp would be hidden by the kernel's private /tmp.
    assert Path(report["package"]).resolve() == Path(rlcourse.__file__).resolve()
    assert not report["write_repo"] and not report["write_root"] and not report["write_hidden"]
    assert report["write_tmp"] and report["write_work"]
    import os as _os

    if _os.geteuid() == 0:  # the kernel runs under a uid of its own: the socket folder is closed
        assert not report["write_sockets"], "the kernel can write to the grader's disk"
    assert not report["fill_tmp"], "the kernel's /tmp has no size limit"
    # /tmp is private: only what the kernel wrote, its working folder, and the way to what is
    # bound back (its socket folder; the package and the venv when they live under /tmp).
    ways = {p.resolve().relative_to("/tmp").parts[0] for p in bound
            if str(p.resolve()).startswith("/tmp/")}
    assert set(report["tmp"]) <= {"x", "big", "work", *ways}, report["tmp"]
    # And under those ways, nothing but the way itself (the audit's /tmp-checkout loophole).
    assert report["tmp_strays"] == [], report["tmp_strays"]
    assert not report["internet"] and not report["loopback"]
    assert report["uid"] != 0
    assert "GRADER_SECRET" not in report["env"]
    assert "RLCOURSE_HIDDEN_CHECKS" not in report["env"]
    # Of the grader's own variables, only the fixed few the kernel is given reach it (the
    # kernel's libraries set some of their own, such as CLICOLOR and TERM).
    import os

    from rlcourse.grading.sandbox import kernel_env

    given = set(kernel_env())
    own = {"TERM", "CLICOLOR", "CLICOLOR_FORCE", "FORCE_COLOR", "PAGER", "GIT_PAGER",
           "MPLBACKEND", "PYGAME_HIDE_SUPPORT_PROMPT"}  # set by ipykernel, gymnasium, pygame
    leaked = {k for k, v in report["env"].items() if os.environ.get(k) == v
              and k not in given and k not in own and not k.startswith(("JPY_", "PYDEVD_"))}
    assert not leaked, sorted(leaked)


def test_a_cell_that_hangs_is_stopped_at_its_time_limit(tmp_path):
    kernel = SandboxedKernel(tmp_path / "work", [], Limits(cell_seconds=3))
    try:
        kernel.start()
        assert kernel.execute("while True: pass").status == "timeout"
        kernel.start()  # a restart gives a working kernel again
        # The 3 s limit is for the hang; a slow machine may need longer to answer at all.
        assert kernel.execute("print(1 + 1)", timeout=300).stdout == "2\n"
    finally:
        kernel.shutdown()


def test_output_is_capped_in_bytes_not_lines(tmp_path):
    kernel = SandboxedKernel(tmp_path / "work", [], Limits(output_bytes=1000))
    try:
        kernel.start()
        out = kernel.execute("print('x' * 5_000_000)")
    finally:
        kernel.shutdown()
    assert out.status == "ok"
    assert len(out.stdout) <= 1000 and out.dropped_bytes >= 4_999_000


FLOOD = r"""
ip = get_ipython()
pub = ip.display_pub
pub.session.send(pub.pub_socket, "display_data", {"data": {"text/plain": "x"}, "metadata": {}},
                 parent=pub.parent_header, ident=pub.topic, buffers=[b"x" * 50_000_000] * 24)
"""


def test_a_message_flood_costs_the_cell_not_the_grader(tmp_path):
    """One message of 1.2 GB (many 50 MB frames, which no per-frame limit stops) kills the
    kernel host, under its own memory limit, or runs the cell out of time; the grading
    process itself never holds it."""
    import resource

    limits = Limits(cell_seconds=20, host_memory_bytes=512 * 2**20)
    kernel = SandboxedKernel(tmp_path / "work", [], limits)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        kernel.start()
        out = kernel.execute(FLOOD)
        grew_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
        assert out.status in ("dead", "timeout", "ok"), out
        if out.status == "dead":
            assert "stopped reading" in out.error
        kernel.start()  # grading goes on with a fresh kernel
        assert kernel.execute("print(6 * 7)").stdout == "42\n"
    finally:
        kernel.shutdown()
    assert grew_mb < 100, f"the grading process grew by {grew_mb:.0f} MB"


def test_display_data_is_counted_and_dropped(tmp_path):
    kernel = SandboxedKernel(tmp_path / "work", [], Limits(cell_seconds=60))
    try:
        kernel.start()
        out = kernel.execute("from IPython.display import publish_display_data\n"
                             "for _ in range(4):\n"
                             "    publish_display_data({'text/plain': 'x' * 10_000_000})\n"
                             "publish_display_data({'application/x-keep': {'n': 1}})\n",
                             keep="application/x-keep")
    finally:
        kernel.shutdown()
    assert out.status == "ok"
    assert out.displays == [{"application/x-keep": {"n": 1}}]
    assert out.dropped_bytes >= 40_000_000 and out.refused


@pytest.mark.parametrize("sandbox", ["auto", "none"])
def test_a_hung_kernel_is_gone_after_its_host_is_killed(tmp_path, sandbox):
    """A kernel that hangs is killed with its host, with or without bubblewrap."""
    import os
    import time

    kernel = SandboxedKernel(tmp_path / "work", [], Limits(cell_seconds=60), sandbox=sandbox)
    try:
        kernel.start()
        pid = kernel._kernel_pid
        assert pid
        # The cell is left running (the host stops waiting at once), then the host is killed,
        # as the grader kills a host that stops answering.
        # The kernel also blinds ipykernel's own watch on its parent, as a hostile one would.
        hang = "import os, time\n_ppid = os.getppid()\nos.getppid = lambda: _ppid\n" \
               "while True:\n    time.sleep(0.1)\n"
        assert kernel.execute(hang, timeout=0.001).status == "timeout"
        time.sleep(1.5)  # let the cell start
        kernel._kill_host()
        for _ in range(50):
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            pytest.fail(f"the kernel (pid {pid}) outlived its host")
    finally:
        kernel.shutdown()
