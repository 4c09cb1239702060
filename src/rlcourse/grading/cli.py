"""``rlcourse-grade``: grade one notebook, or a whole class in parallel.

Usage::

    rlcourse-grade one SUB.ipynb --lab lab01 --out result.json
    rlcourse-grade batch lab01 SUBMISSIONS --out grading/ [--workers N] [--gradebook URL]

``SUBMISSIONS`` is nbgrader's ``submitted/`` folder (``<student>/<lab>/<lab>.ipynb``), a flat
folder of ``<student>.ipynb`` files, or one notebook. A batch writes, under ``--out``:
``results/<student>.json`` (one per submission, written as each finishes, so an interrupted
batch resumes where it stopped), ``grades.csv``, ``gradescope/<student>/results.json``,
``feedback/<student>.html``, and the gradebook (``gradebook.db`` unless ``--gradebook`` gives
another SQLAlchemy URL, for example a PostgreSQL one).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from rlcourse.grading import exports
from rlcourse.grading.engine import REPO, find_lab, grade_notebook
from rlcourse.grading.sandbox import Limits

__all__ = ["discover", "grade_batch", "main"]


def discover(submissions: Path, lab: str) -> list[tuple[str, Path]]:
    """``(student, notebook path)`` for every submission, in a stable order."""
    submissions = Path(submissions)
    if submissions.is_file():
        return [(submissions.stem, submissions)]
    if not submissions.is_dir():
        raise FileNotFoundError(f"no submissions at {submissions}")
    nested = sorted(submissions.glob(f"*/{lab}/*.ipynb"))
    if nested:
        found: dict[str, Path] = {}
        for path in nested:
            found.setdefault(path.parent.parent.name, path)
        return sorted(found.items())
    flat = sorted(p for p in submissions.glob("*.ipynb") if not p.name.startswith("."))
    return [(p.stem, p) for p in flat]


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _grade_to_file(student: str, path: str, lab: str, out: str, limits: Limits,
                   sandbox: str, fast: bool, hide: list[str], threads: int) -> dict:
    result = grade_notebook(Path(path), lab, student, limits=limits, sandbox=sandbox,
                            hide=[Path(h) for h in hide], fast=fast, threads=threads)
    target = Path(out) / "results" / f"{student}.json"
    exports._atomic_write(target, json.dumps(result, indent=1))
    return result


def grade_batch(lab: str, submissions: Path, out: Path, *, workers: int | None = None,
                gradebook: str | None = None, limits: Limits | None = None,
                sandbox: str = "auto", fast: bool = True, log=print) -> list[dict]:
    """Grade every submission (skipping those already graded unchanged) and write every export."""
    import hashlib

    from rlcourse.grading.engine import require_bridge_ready

    lab = find_lab(lab)
    require_bridge_ready(lab)
    out = Path(out).resolve()
    limits = limits or Limits()
    # One more worker than cores: each submission alternates between its kernel and the
    # grader's checks, and the extra worker fills those gaps (benchmarks/grading.md).
    workers = workers or (os.cpu_count() or 1) + 1
    todo, results = [], {}
    found = discover(submissions, lab)
    for student, path in found:
        previous = out / "results" / f"{student}.json"
        if previous.exists():
            try:
                old = json.loads(previous.read_text())
                if old.get("sha256") == hashlib.sha256(path.read_bytes()).hexdigest() \
                        and old.get("lab") == lab:
                    results[student] = old
                    continue
            except (OSError, ValueError):
                pass  # a torn or foreign file: grade again
        todo.append((student, path))
    log(f"{lab}: {len(found)} submissions, {len(results)} already graded, {len(todo)} to grade "
        f"on {workers} workers")
    # Hide every submission and the output folder from every kernel.
    hide = [str(Path(submissions).resolve()), str(out)]
    if todo:
        # spawn, not fork: a forked child of a process that already ran torch can deadlock
        # in torch's thread pool.
        import multiprocessing

        threads = max(1, (os.cpu_count() or 1) // workers)
        with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,
                                 initargs=(threads,),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_grade_to_file, s, str(p), lab, str(out), limits, sandbox,
                                   fast, hide, threads): s for s, p in todo}
            for future in as_completed(futures):
                r = future.result()
                results[r["student"]] = r
                status = r["error"] or f"{r['score']:g}/{r['max_score']:g}"
                log(f"  {r['student']}: {status} ({r['seconds']:.1f} s)")
    ordered = [results[s] for s, _ in found]
    isolation = {r["isolation"] for r in ordered if r.get("isolation")}
    if any(i != "bubblewrap" for i in isolation):
        log("WARNING: kernels ran WITHOUT a sandbox (bubblewrap unavailable): rlimits only. "
            "Submissions could read course files; install bubblewrap for real isolation.")
    exports.write_csv(ordered, out / "grades.csv")
    exports.write_gradescope(ordered, out / "gradescope")
    exports.write_feedback(ordered, out / "feedback")
    exports.write_gradebook(ordered, gradebook or f"sqlite:///{out / 'gradebook.db'}",
                            REPO / "solutions" / lab / f"{lab}.ipynb")
    return ordered


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rlcourse-grade", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    one = sub.add_parser("one", help="grade one notebook into one result JSON")
    one.add_argument("notebook", type=Path)
    one.add_argument("--lab", required=True)
    one.add_argument("--out", type=Path, required=True)
    one.add_argument("--student", default=None)
    one.add_argument("--gradescope", type=Path, default=None,
                     help="also write Gradescope's results.json here")
    batch = sub.add_parser("batch", help="grade a class in parallel and write every export")
    batch.add_argument("lab")
    batch.add_argument("submissions", type=Path)
    batch.add_argument("--out", type=Path, required=True)
    batch.add_argument("--workers", type=int, default=None,
                       help="parallel submissions (default: cores + 1)")
    batch.add_argument("--gradebook", default=None, help="SQLAlchemy URL of nbgrader's gradebook")
    for p in (one, batch):
        p.add_argument("--cell-timeout", type=float, default=Limits.cell_seconds)
        p.add_argument("--memory-mb", type=int, default=Limits.memory_bytes // 2**20)
        p.add_argument("--no-sandbox", action="store_true", help="rlimits only, no bubblewrap")
        p.add_argument("--full", action="store_true", help="run heavy cells at full budget")
    args = parser.parse_args(argv)
    limits = Limits(cell_seconds=args.cell_timeout, memory_bytes=args.memory_mb * 2**20)
    sandbox = "none" if args.no_sandbox else "auto"
    try:
        if args.command == "one":
            result = grade_notebook(args.notebook, args.lab, args.student or args.notebook.stem,
                                    limits=limits, sandbox=sandbox, fast=not args.full)
            exports._atomic_write(args.out, json.dumps(result, indent=1))
            if args.gradescope:
                exports._atomic_write(args.gradescope,
                                      json.dumps(exports.gradescope_json(result), indent=1))
            print(f"{result['student']}: {result['error'] or ''}"
                  f"{result['score']:g}/{result['max_score']:g} -> {args.out}")
            if result["isolation"] != "bubblewrap":
                print("WARNING: graded WITHOUT a sandbox (rlimits only)", file=sys.stderr)
            return 0
        grade_batch(args.lab, args.submissions, args.out, workers=args.workers,
                    gradebook=args.gradebook, limits=limits, sandbox=sandbox, fast=not args.full)
        return 0
    except (ValueError, FileNotFoundError) as exc:
        print(f"rlcourse-grade: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
