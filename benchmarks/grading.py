"""How well `rlcourse-grade` uses its workers, and how it compares with `nbgrader autograde`.

Target (issue): on 2 cores a batch of n lab-01 submissions takes at most 1.3 x (n x one
submission's time / 2).

    .venv/bin/python benchmarks/grading.py                      # 5 repetitions, 12 submissions
    .venv/bin/python benchmarks/grading.py --nbgrader           # + nbgrader autograde, serial
    .venv/bin/python benchmarks/grading.py --quick              # 1 submission, CI smoke run

Each repetition grades, in an order that rotates between repetitions (``timing.py``):

* **one**: the lab-01 solution alone (its wall time is t1);
* **batch**: n copies of it, from an empty output folder, with ``--workers`` workers;
* **nbgrader** (with ``--nbgrader``): ``nbgrader autograde`` on the same n copies, which grades
  one at a time, with no sandbox and the checks inside the student's kernel.

and prints, per repetition, T / (n t1 / cores) with t1 and T from the same repetition, and
batch / nbgrader. The summary gives the median and the minimum of those per-repetition ratios.
Wall time is what a class waits for; CPU time (this process and every child it waited for:
kernels, sandboxes, nbgrader) is printed beside it, as the work done.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAB = "lab01_mdps"
sys.path.insert(0, str(REPO / "benchmarks"))
from timing import load, machine_line  # noqa: E402


def clocks() -> tuple[float, float]:
    """(wall, CPU of this process and its reaped children) in seconds."""
    t = os.times()
    return time.perf_counter(), t.user + t.system + t.children_user + t.children_system


def timed(fn) -> tuple[float, float, object]:
    wall0, cpu0 = clocks()
    result = fn()
    wall1, cpu1 = clocks()
    return wall1 - wall0, cpu1 - cpu0, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--submissions", type=int, default=12)
    parser.add_argument("--workers", type=int, default=None,
                        help="rlcourse-grade's workers (default: its own, cores + 1)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--nbgrader", action="store_true", help="also time nbgrader autograde")
    parser.add_argument("--quick", action="store_true",
                        help="1 submission, 1 repetition, no nbgrader: a smoke run")
    args = parser.parse_args()
    if args.quick:
        args.submissions, args.repeats, args.nbgrader = 1, 1, False
    elif args.repeats < 5:
        parser.error("at least 5 repetitions: a median of fewer ratios says little")
    sys.path.insert(0, str(REPO / "src"))
    from rlcourse.grading.cli import grade_batch
    from rlcourse.grading.engine import grade_notebook

    workers = args.workers or (os.cpu_count() or 1) + 1  # grade_batch's own default
    cores = os.cpu_count() or 1
    n = args.submissions
    source = REPO / "solutions" / LAB / f"{LAB}.ipynb"
    print(machine_line(f"{cores} cores", f"{workers} workers", f"{n} submissions"))

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        folder = tmp / "submissions"
        folder.mkdir()
        for i in range(n):
            shutil.copy(source, folder / f"student{i:03d}.ipynb")
        course = tmp / "course"
        env = {}
        if args.nbgrader:
            shutil.copytree(REPO / "solutions", course / "solutions")
            for i in range(n):
                dest = course / "submitted" / f"student{i:03d}" / LAB
                dest.mkdir(parents=True)
                shutil.copy(source, dest / f"{LAB}.ipynb")
            env = {**os.environ, "RLCOURSE_COURSE_ROOT": str(course), "RLCOURSE_FAST": "1",
                   "RLCOURSE_GRADEBOOK": f"sqlite:///{course / 'gb.db'}",
                   "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
            nbgrader = str(Path(sys.executable).parent / "nbgrader")
            subprocess.run([nbgrader, "generate_assignment", LAB, "--force"],
                           cwd=REPO / "autograder", env=env, check=True, capture_output=True)

        def one():
            result = grade_notebook(source, LAB, "single")
            assert result["score"] == result["max_score"], result
            return result

        def batch(rep=[0]):  # noqa: B006 - a counter, so each batch gets a fresh output folder
            rep[0] += 1
            results = grade_batch(LAB, folder, tmp / f"out{rep[0]}", workers=workers,
                                  log=lambda *_: None)
            assert len(results) == n and all(r["score"] == r["max_score"] for r in results)

        def autograde():
            subprocess.run([nbgrader, "autograde", LAB, "--force"], cwd=REPO / "autograder",
                           env=env, check=True, capture_output=True)

        programs = {"one": one, "batch": batch}
        if args.nbgrader:
            programs["nbgrader"] = autograde
        names = list(programs)
        rows = []
        print("\n| repetition | order | t1 (CPU) | batch T (CPU) | ideal n t1 / cores | "
              "T / ideal | nbgrader (CPU) | batch / nbgrader | load |")
        print("|---:|---|---:|---:|---:|---:|---:|---:|---|")
        for rep in range(args.repeats):
            order = names[rep % len(names):] + names[:rep % len(names)]
            times = {}
            for name in order:
                wall, cpu, _ = timed(programs[name])
                times[name] = (wall, cpu)
            t1, T = times["one"][0], times["batch"][0]
            ideal = n * t1 / cores
            row = {"t1": t1, "T": T, "efficiency": T / ideal}
            nb_text, ratio_text = "-", "-"
            if args.nbgrader:
                row["vs_nbgrader"] = T / times["nbgrader"][0]
                nb_text = f"{times['nbgrader'][0]:.1f} s ({times['nbgrader'][1]:.1f} s)"
                ratio_text = f"{row['vs_nbgrader']:.2f}"
            rows.append(row)
            print(f"| {rep + 1} | {', '.join(order)} | {t1:.1f} s ({times['one'][1]:.1f} s) | "
                  f"{T:.1f} s ({times['batch'][1]:.1f} s) | {ideal:.1f} s | "
                  f"{row['efficiency']:.2f} | {nb_text} | {ratio_text} | {load()} |", flush=True)

    eff = [r["efficiency"] for r in rows]
    verdict = "met" if max(eff) <= 1.3 else \
        "met on the median" if statistics.median(eff) <= 1.3 else "NOT met"
    print(f"\nT / (n t1 / cores): median {statistics.median(eff):.2f}, min {min(eff):.2f}, "
          f"max {max(eff):.2f} (target <= 1.30: {verdict})")
    if args.nbgrader:
        vs = [r["vs_nbgrader"] for r in rows]
        print(f"rlcourse-grade batch / nbgrader autograde, wall: median "
              f"{statistics.median(vs):.2f}, min {min(vs):.2f}, max {max(vs):.2f}")


if __name__ == "__main__":
    main()
