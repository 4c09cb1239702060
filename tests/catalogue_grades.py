"""Grade a lab's whole catalogue through ``rlcourse-grade``: the reference, the blank lab and
every mutant, one notebook each, and print or save the rows as a comparable table.

A refactor of the checks must not change a grade. Run this before and after, and compare::

    python -m tests.catalogue_grades lab06_sampled_backups --out before/
    python -m tests.catalogue_grades lab06_sampled_backups --out after/
    python -m tests.catalogue_grades --compare before/lab06_sampled_backups.tsv \
        after/lab06_sampled_backups.tsv

Each row is ``submission, cell, points, max, status, message, flags``; the submission is
``reference``, ``blank`` or ``m07 <mutant name>``.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from tests.conftest import (
    BIN,
    LABS,
    REPO,
    cell_source,
    lab_path,
    load_notebook,
    mutants_of,
    mutate,
    solution_path,
)


def catalogue_notebooks(lab: str) -> dict[str, dict]:
    """``{student name: notebook}`` for the reference, the blank lab and each mutant alone."""
    out = {"reference": load_notebook(solution_path(lab)), "blank": load_notebook(lab_path(lab))}
    for i, mutant in enumerate(mutants_of(lab)):
        nb = load_notebook(solution_path(lab))
        for cell in nb["cells"]:
            if cell.get("metadata", {}).get("nbgrader", {}).get("grade_id") == mutant.cell:
                cell["source"] = mutate(cell_source(cell), mutant.edits)
        out[f"m{i:02d}"] = nb
    return out


def grade(lab: str, workdir: Path, workers: int | None = None) -> list[list[str]]:
    """Grade the catalogue in ``workdir``; return the sorted rows."""
    submissions = workdir / "submissions"
    submissions.mkdir(parents=True, exist_ok=True)
    for name, nb in catalogue_notebooks(lab).items():
        (submissions / f"{name}.ipynb").write_text(json.dumps(nb, indent=1))
    command = [str(BIN / "rlcourse-grade"), "batch", lab, str(submissions),
               "--out", str(workdir / "out")]
    if workers:
        command += ["--workers", str(workers)]
    subprocess.run(command, check=True, cwd=REPO)
    names = {f"m{i:02d}": f"m{i:02d} {m.name}" for i, m in enumerate(mutants_of(lab))}
    rows = []
    with open(workdir / "out" / "grades.csv", newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            student = row["student"]
            if not student:  # a warning row about a stray file
                continue
            rows.append([names.get(student, student), row["test"], row["points"],
                         row["max_points"], row["status"], row["message"], row["flags"]])
    return sorted(rows)


def compare(before: Path, after: Path) -> int:
    """Print the rows that differ; return how many."""
    def read(path):
        with open(path, newline="", encoding="utf-8") as f:
            return {(r[0], r[1]): r[2:] for r in csv.reader(f, delimiter="\t")}

    a, b = read(before), read(after)
    differ = 0
    for key in sorted(set(a) | set(b)):
        if a.get(key) != b.get(key):
            differ += 1
            print(f"{key[0]} / {key[1]}\n  before: {a.get(key)}\n  after:  {b.get(key)}")
    print(f"{differ} of {len(set(a) | set(b))} rows differ")
    return differ


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("labs", nargs="*", help=f"labs to grade (default: all of {LABS})")
    parser.add_argument("--out", type=Path, help="folder for LAB.tsv files")
    parser.add_argument("--workers", type=int)
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    args = parser.parse_args(argv)
    if args.compare:
        return 1 if compare(*args.compare) else 0
    for lab in args.labs or LABS:
        with tempfile.TemporaryDirectory(dir=args.out) as tmp:
            rows = grade(lab, Path(tmp), args.workers)
        if args.out:
            args.out.mkdir(parents=True, exist_ok=True)
            with open(args.out / f"{lab}.tsv", "w", newline="", encoding="utf-8") as f:
                csv.writer(f, delimiter="\t").writerows(rows)
        else:
            csv.writer(sys.stdout, delimiter="\t").writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
