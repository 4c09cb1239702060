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
import json, os, socket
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
    socket.create_connection(("127.0.0.1", 22), timeout=2)
report = {
  "solutions": sorted(os.listdir(%(repo)r + "/solutions")) if os.path.isdir(%(repo)r + "/solutions") else None,
  "hidden_checks": can(lambda: read(%(repo)r + "/autograder/hidden_checks/lab01.py")),
  "reference": can(lambda: importable("rlcourse.reference.lab01_mdps")),
  "other_reference_file": os.path.exists(%(repo)r + "/src/rlcourse/reference/__init__.py"),
  "checks": can(lambda: importable("rlcourse.checks.lab01")),
  "torch": can(lambda: importable("torch")),
  "write_repo": can(lambda: open(%(repo)r + "/src/x", "w")),
  "write_root": can(lambda: open("/etc/x", "w")),
  "write_tmp": can(lambda: open("/tmp/x", "w").write("ok")),
  "write_work": can(lambda: open("x", "w").write("ok")),
  "internet": can(connect),
  "loopback": can(loopback),
  "uid": os.getuid(),
  "tmp": os.listdir("/tmp"),
}
print("REPORT" + json.dumps(report))
"""


def test_the_kernel_sees_only_what_it_needs(tmp_path):
    hidden, shown = sandbox_paths(REPO, "lab01_mdps", [])
    kernel = SandboxedKernel(tmp_path / "work", hidden, Limits(cell_seconds=60), show=shown)
    try:
        kernel.start()
        out = kernel.execute(PROBE % {"repo": str(REPO)})
    finally:
        kernel.shutdown()
    assert out.status == "ok", out.error
    report = json.loads(out.stdout.split("REPORT", 1)[1])
    assert report["solutions"] in (None, [])
    assert not report["hidden_checks"]
    assert not report["reference"], "the reference solution of the graded lab is importable"
    assert report["other_reference_file"] and report["checks"] and report["torch"]
    assert not report["write_repo"] and not report["write_root"]
    assert report["write_tmp"] and report["write_work"]
    # /tmp is private: only what the kernel wrote, and the way to what is bound back (its
    # work folder; the package and the venv when the checkout itself lives under /tmp).
    import sys

    import rlcourse

    bound = [tmp_path / "work", Path(sys.prefix), Path(rlcourse.__file__).parents[1]]
    ways = {p.resolve().relative_to("/tmp").parts[0] for p in bound
            if str(p.resolve()).startswith("/tmp/")}
    assert set(report["tmp"]) <= {"x", *ways}, report["tmp"]
    assert not report["internet"] and not report["loopback"]
    assert report["uid"] != 0


def test_a_cell_that_hangs_is_stopped_at_its_time_limit(tmp_path):
    kernel = SandboxedKernel(tmp_path / "work", [], Limits(cell_seconds=3))
    try:
        kernel.start()
        assert kernel.execute("while True: pass").status == "timeout"
        kernel.start()  # a restart gives a working kernel again
        assert kernel.execute("print(1 + 1)").stdout == "2\n"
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
