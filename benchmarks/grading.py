"""How well `rlcourse-grade` uses its workers: 40 lab-01 submissions on the machine's cores.

Target (issue): on 2 cores the batch takes at most 1.3 x (40 x one submission's time / 2).

    .venv/bin/python benchmarks/grading.py [--submissions 40] [--workers 2]

It grades one submission alone first (its wall time is t1), then the batch of copies from
an empty output folder (wall time T), and prints T / (n x t1 / cores). Side by side, it
times `nbgrader autograde` on the same submissions, which grades one at a time.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAB = "lab01_mdps"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--submissions", type=int, default=40)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--nbgrader", action="store_true", help="also time nbgrader autograde")
    args = parser.parse_args()
    sys.path.insert(0, str(REPO / "src"))
    from rlcourse.grading.cli import grade_batch
    from rlcourse.grading.engine import grade_notebook

    source = REPO / "solutions" / LAB / f"{LAB}.ipynb"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        start = time.perf_counter()
        single = grade_notebook(source, LAB, "single")
        t1 = time.perf_counter() - start
        assert single["score"] == single["max_score"], single
        folder = tmp / "submissions"
        folder.mkdir()
        for i in range(args.submissions):
            shutil.copy(source, folder / f"student{i:03d}.ipynb")
        start = time.perf_counter()
        results = grade_batch(LAB, folder, tmp / "out", workers=args.workers, log=lambda *_: None)
        batch = time.perf_counter() - start
        assert all(r["score"] == r["max_score"] for r in results)
        cores = os.cpu_count() or 1
        ideal = args.submissions * t1 / cores
        print(f"cores: {cores}, workers: {args.workers}, submissions: {args.submissions}")
        print(f"one submission alone: {t1:.1f} s")
        print(f"batch: {batch:.1f} s; ideal n*t1/cores: {ideal:.1f} s; "
              f"ratio {batch / ideal:.2f} (target <= 1.30)")
        if args.nbgrader:
            course = tmp / "course"
            shutil.copytree(REPO / "solutions", course / "solutions")
            for i in range(args.submissions):
                dest = course / "submitted" / f"student{i:03d}" / LAB
                dest.mkdir(parents=True)
                shutil.copy(source, dest / f"{LAB}.ipynb")
            env = {**os.environ, "RLCOURSE_COURSE_ROOT": str(course), "RLCOURSE_FAST": "1",
                   "RLCOURSE_GRADEBOOK": f"sqlite:///{course / 'gb.db'}",
                   "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
            nbgrader = str(Path(sys.executable).parent / "nbgrader")
            subprocess.run([nbgrader, "generate_assignment", LAB, "--force"],
                           cwd=REPO / "autograder", env=env, check=True, capture_output=True)
            start = time.perf_counter()
            subprocess.run([nbgrader, "autograde", LAB, "--force"], cwd=REPO / "autograder",
                           env=env, check=True, capture_output=True)
            nb_time = time.perf_counter() - start
            print(f"nbgrader autograde (serial, no sandbox): {nb_time:.1f} s; "
                  f"rlcourse-grade batch / nbgrader = {batch / nb_time:.2f}")


if __name__ == "__main__":
    main()
