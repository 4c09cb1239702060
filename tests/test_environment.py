"""The two install routes (pip + requirements.txt, conda + environment.yml) cannot drift."""

from __future__ import annotations

import re
import sys
from importlib import metadata

from tests.conftest import REPO


def requirement_pins() -> dict[str, str]:
    pins = {}
    for line in (REPO / "requirements.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        match = re.fullmatch(r"([A-Za-z0-9_.\-\[\]]+)==([A-Za-z0-9_.+\-]+)", line)
        assert match, f"requirements.txt: {line!r} is not pinned with =="
        pins[match.group(1).lower().replace("_", "-")] = match.group(2)
    return pins


def test_environment_yml_installs_requirements_and_the_package_and_pins_nothing_else():
    text = (REPO / "environment.yml").read_text()
    lines = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    entries = [line[1:].strip() for line in lines if line.startswith("- ")]
    assert "python=3.11" in entries
    assert "-r requirements.txt" in entries
    assert "-e ." in entries
    allowed = {"conda-forge", "python=3.11", "pip", "pip:", "-r requirements.txt", "-e ."}
    extra = [e for e in entries if e not in allowed]
    assert not extra, f"environment.yml pins things outside requirements.txt: {extra}"


def test_the_key_stack_is_pinned():
    pins = requirement_pins()
    assert pins["torch"] == "2.13.0"
    assert pins["gymnasium"].startswith("1.")
    assert pins["mujoco"].startswith("3.3.")
    assert pins["nbgrader"].startswith("0.9.")
    assert pins["jupyterlab"].startswith("4.")
    for name in ("matplotlib", "pytest", "papermill", "tqdm", "imageio", "ipykernel"):
        assert name in pins, f"{name} must be pinned in requirements.txt"


def test_the_running_environment_matches_the_pins():
    assert sys.version_info[:2] == (3, 11)
    for name, version in requirement_pins().items():
        installed = metadata.version(name)
        assert installed.split("+")[0] == version, \
            f"{name}: pinned {version}, installed {installed}"


def test_pyproject_pins_no_versions():
    text = (REPO / "pyproject.toml").read_text()
    deps = re.search(r"^dependencies = \[(.*?)\]", text, re.M | re.S).group(1)
    assert not re.search(r"[=<>~]", deps), f"pyproject.toml pins versions: {deps}"


def test_xdist_keeps_a_group_on_one_worker(tmp_path):
    """The expensive fixtures (a lab graded whole) rely on `--dist loadgroup`: a group split
    over two workers leaves one of them waiting on the other (pytest-xdist 3.8.0 on pytest 9
    ignored the groups altogether)."""
    import subprocess

    (tmp_path / "test_grouped.py").write_text(
        "import os\nimport pathlib\nimport pytest\n"
        "@pytest.mark.parametrize('i', range(6))\n"
        "@pytest.mark.xdist_group('one')\n"
        "def test_in_group(i):\n"
        "    pathlib.Path(f'seen-{i}').write_text(os.environ['PYTEST_XDIST_WORKER'])\n"
        "@pytest.mark.parametrize('i', range(6))\n"
        "def test_ungrouped(i):\n"
        "    pass\n")
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-n", "2", "--dist",
         "loadgroup", "-o", "addopts=", str(tmp_path)],
        cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    workers = {(tmp_path / f"seen-{i}").read_text() for i in range(6)}
    assert len(workers) == 1, f"the group ran on {sorted(workers)}"


def test_a_skip_for_a_required_component_fails_where_ci_requires_it(tmp_path):
    """.ci/run sets RLCOURSE_REQUIRE: there, a test that skips because chromium, bubblewrap or
    PostgreSQL is missing fails the run; without it (a contributor's laptop) it stays a skip,
    and skips for other reasons are never touched. Runs the suite's own hook, under xdist."""
    import os
    import subprocess

    (tmp_path / "test_skips.py").write_text(
        "import pytest\n"
        "def test_browser():\n"
        "    pytest.skip('chromium is not installed (make testdeps installs it)')\n"
        "@pytest.mark.skipif(True, reason='needs bubblewrap')\n"
        "def test_sandbox():\n"
        "    pass\n"
        "def test_unrelated():\n"
        "    pytest.skip('only on Windows')\n")
    config = ["-p", "no:cacheprovider", "-p", "tests.conftest", "-o", "addopts=", "-n", "2",
              "-rA", str(tmp_path)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("RLCOURSE_REQUIRE", None)
    relaxed = subprocess.run([sys.executable, "-m", "pytest", *config], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=300)
    assert relaxed.returncode == 0 and "3 skipped" in relaxed.stdout, relaxed.stdout[-2000:]
    strict = subprocess.run([sys.executable, "-m", "pytest", *config], cwd=tmp_path,
                            env={**env, "RLCOURSE_REQUIRE": "bubblewrap chromium postgresql"},
                            capture_output=True, text=True, timeout=300)
    assert strict.returncode == 1, strict.stdout[-2000:]
    # A skip inside the test fails it; a skipif mark skips at setup, which becomes an error.
    assert "1 failed, 1 skipped, 1 error" in strict.stdout, strict.stdout[-2000:]
    assert "RLCOURSE_REQUIRE says chromium must be present" in strict.stdout
    assert "RLCOURSE_REQUIRE says bubblewrap must be present" in strict.stdout


def test_ci_requires_the_sandbox_the_browser_and_postgresql_and_make_installs_them():
    ci = (REPO / ".ci" / "run").read_text()
    assert 'RLCOURSE_REQUIRE="bubblewrap chromium postgresql"' in ci
    assert ci.index("export RLCOURSE_REQUIRE") < ci.index("\nmake test")
    makefile = (REPO / "Makefile").read_text()
    testdeps = makefile[makefile.index("\ntestdeps:"):makefile.index("\ntest:")]
    assert "apt-get install -y -qq chromium" in testdeps
    assert "apt-get install -y -qq postgresql" in testdeps
    assert "bubblewrap" in makefile[makefile.index("\nsysdeps:"):makefile.index("\nlab:")]
