"""The benchmark scripts run: each one's quick mode, end to end, printing the tables its record
in benchmarks/*.md is made of. No timing is asserted here (speed is claimed in benchmarks/,
never in tests); what is asserted is that the scripts work and that their agreement checks
hold."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.slow


def run(*args: str, timeout: float = 900) -> str:
    done = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, f"{args} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


def test_value_iteration_benchmark_quick_prints_interleaved_ratios_and_agreement(tmp_path):
    figure = tmp_path / "scaling.png"
    out = run("benchmarks/value_iteration.py", "--quick", "--plot", str(figure))
    assert out.splitlines()[0].startswith("20") and "load average" in out.splitlines()[0]
    assert "5 interleaved repetitions" in out
    # Every comparison is a median and a min of per-repetition CPU ratios, with wall beside.
    rows = [line for line in out.splitlines() if line.startswith("| ") and "x (min" in line]
    assert len(rows) >= 3 + 6 + 2, out  # FrozenLake's 3, the 6 MDPs against pymdptoolbox, 2 mazes
    assert all("; wall " in row for row in rows)
    # The four FrozenLake solvers agree to round-off, and the dense and sparse policies match.
    agreement = re.search(r"loop max \|dQ\| = (\S+), sparse max \|dQ\| = (\S+), pymdptoolbox "
                          r"max \|dV\| = (\S+); same greedy policy \(loop, sparse\): True, True",
                          out)
    assert agreement, out
    assert all(float(x.rstrip(",")) < 1e-12 for x in agreement.groups())
    assert "| NO (" not in out  # every policy matches pymdptoolbox's, or ties with it exactly
    assert "| 961 |" in out and "| 3,025 |" in out
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_value_iteration_benchmark_refuses_fewer_than_five_repetitions():
    done = subprocess.run([sys.executable, "benchmarks/value_iteration.py", "--repeats", "3"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "at least 5 repetitions" in done.stderr


def test_vpg_benchmark_quick_reports_cpu_and_wall_time():
    out = run("benchmarks/vpg_cartpole.py", "--quick")
    assert "train time, CPU (wall)" in out
    assert re.search(r"\| ours: vpg \| 20000 \| .* \| \d+\.\d s \(\d+\.\d s\) \|", out), out
    assert "SB3 PPO (zoo) / ours: CPU time" in out


def test_grading_benchmark_quick_grades_one_submission_alone_and_in_a_batch():
    out = run("benchmarks/grading.py", "--quick")
    assert re.search(r"\| 1 \| one, batch \| \d+\.\d s \(\d+\.\d s\) \| \d+\.\d s", out), out
    assert "T / (n t1 / cores): median" in out


# The training comparisons' records come from full runs of hours; here each script runs a few
# thousand steps of every program it compares, one seed, and its report prints the table and
# the paired ratios its record is made of.
def run_and_report(script: str, *args: str, tmp_path) -> tuple[list[dict], str]:
    """``script run ARGS --out F``, then ``script report F``: the records and the report."""
    runs = tmp_path / "runs.jsonl"
    run(script, "run", *args, "--out", str(runs))
    records = [json.loads(line) for line in runs.read_text().splitlines()]
    return records, run(script, "report", str(runs))


def test_dqn_benchmark_runs_ours_and_the_peer_and_reports_the_ratios(tmp_path):
    records, out = run_and_report("benchmarks/dqn.py", "--seeds", "0", "--steps", "2000",
                                  tmp_path=tmp_path)
    assert [r["who"] for r in records] == ["ours", "sb3"]
    assert re.search(r"^\| 0 \| \d+\.\d \(\d+\) \| \d+\.\d \(\d+\) \|", out, re.M), out
    assert "CPU-time ratio median" in out


@pytest.mark.parametrize("algo", ["ppo", "trpo"])
def test_trust_region_benchmark_runs_ours_and_the_peer_and_reports_the_ratios(algo, tmp_path):
    records, out = run_and_report("benchmarks/trust_regions.py", algo, "--seeds", "0",
                                  "--peer-seeds", "0", "--steps", "4096", tmp_path=tmp_path)
    assert [r["impl"] for r in records] == ["ours", "sb3"]
    assert all(r["steps"] >= 4096 for r in records), records
    assert f"{algo.upper()} on " in out and "| impl | seed | eval return |" in out
    assert "ours / sb3, CPU time: median" in out


def test_actor_critic_benchmark_runs_every_algorithm_and_reports_the_ratios(tmp_path):
    records, out = run_and_report("benchmarks/actor_critic.py", "--seeds", "0", "--steps",
                                  "4096", tmp_path=tmp_path)
    names = [r["algorithm"] for r in records]
    assert len(names) >= 5 and "SB3-A2C" in names and "A2C" in names, names
    for name in names:
        assert f"| {name} |" in out, out
    assert "A2C ours / SB3, cpu time: median" in out
