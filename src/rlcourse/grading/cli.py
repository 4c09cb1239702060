"""``rlcourse-grade``: grade one notebook, or a whole class in parallel.

Usage::

    rlcourse-grade one SUB.ipynb --lab lab01 --out result.json
    rlcourse-grade batch lab01 SUBMISSIONS --out grading/ [--workers N] [--gradebook URL]
                         [--course course.toml]
    rlcourse-grade report REPORT grading/lab01 grading/lab02 ...

``SUBMISSIONS`` is nbgrader's ``submitted/`` folder (``<student>/<lab>/<lab>.ipynb``), a flat
folder of ``<student>.ipynb`` files, or one notebook. A batch writes, under ``--out``:
``results/<student>.json`` (one per submission, written as each finishes, so an interrupted
batch resumes where it stopped), ``grades.csv``, ``gradescope/<student>/results.json``,
``feedback/<student>.html``, and the gradebook (``gradebook.db`` unless ``--gradebook`` gives
another SQLAlchemy URL, for example a PostgreSQL one). Due dates and the late policy come from
the course config (:mod:`rlcourse.grading.term`); the batch ends with a list of what a human
should look at: flagged submissions, grading errors and cells stopped by a limit.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from rlcourse.grading import exports, term
from rlcourse.grading.engine import REPO, find_lab, grade_notebook
from rlcourse.grading.sandbox import Limits

__all__ = ["discover", "grade_batch", "main"]


def discover(submissions: Path, lab: str) -> list[tuple[str, Path]]:
    """``(student, notebook path)`` for every submission, in a stable order."""
    return find_submissions(submissions, lab)[0]


def find_submissions(submissions: Path, lab: str) -> tuple[list[tuple[str, Path]],
                                                         dict[str, list[str]], list[str]]:
    """Every submission, what to tell each student about the choice, and stray files.

    In nbgrader's layout (``<student>/<lab>/...``) the lab's notebook is the one named
    ``<lab>.ipynb``; with no such file, the only notebook there, or else the first by name.
    Every other notebook in the folder is named in a note, so a draft is never graded silently.
    Files beside the student folders are stray: listed, not graded.

    Returns:
        ``(found, notes, strays)``: ``found`` as :func:`discover`; ``notes`` maps a student to
        what they should know; ``strays`` says, for each stray file, why it was not graded.
    """
    submissions = Path(submissions)
    if submissions.is_file() or submissions.is_symlink():
        return [(submissions.stem, submissions)], {}, []
    if not submissions.is_dir():
        raise FileNotFoundError(f"no submissions at {submissions}")
    notes: dict[str, list[str]] = {}
    strays: list[str] = []
    nested = sorted(submissions.glob(f"*/{lab}/*.ipynb"))
    if nested:
        by_student: dict[str, list[Path]] = {}
        for path in nested:
            by_student.setdefault(path.parent.parent.name, []).append(path)
        found = []
        for student, paths in sorted(by_student.items()):
            named = [p for p in paths if p.name == f"{lab}.ipynb"]
            chosen = named[0] if named else paths[0]
            others = [p.name for p in paths if p != chosen]
            if not named:
                notes.setdefault(student, []).append(
                    f"no notebook named {lab}.ipynb was submitted, so {chosen.name} was graded")
            if others:
                notes.setdefault(student, []).append(
                    f"only {chosen.name} was graded; also submitted, not graded: "
                    + ", ".join(others))
            found.append((student, chosen))
        for path in sorted(submissions.iterdir()):
            if path.name.startswith("."):
                continue
            if not path.is_dir() or path.is_symlink():
                strays.append(f"{path.name}: a file beside the student folders of nbgrader's "
                              f"layout, not graded (put it at <student>/{lab}/{lab}.ipynb)")
        return found, notes, strays
    flat = sorted(p for p in submissions.glob("*.ipynb") if not p.name.startswith("."))
    for path in sorted(submissions.iterdir()):
        if not path.name.startswith(".") and path.suffix != ".ipynb":
            strays.append(f"{path.name}: not a notebook (.ipynb), not graded")
    return [(p.stem, p) for p in flat], notes, strays


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _grade_to_file(student: str, path: str, lab: str, out: str, limits: Limits,
                   sandbox: str, fast: bool, hide: list[str], threads: int, folder: str,
                   notes: list[str]) -> dict:
    result = grade_notebook(Path(path), lab, student, limits=limits, sandbox=sandbox,
                            hide=[Path(h) for h in hide], fast=fast, threads=threads,
                            folder=Path(folder))
    result["problems"] = [*notes, *result["problems"]]
    target = Path(out) / "results" / f"{exports.safe_name(student)}.json"
    exports._atomic_write(target, json.dumps(result, indent=1))
    return result


def _gradebook_paths(gradebook: str | None) -> list[str]:
    """The files of a SQLite gradebook URL (hidden from kernels like everything else)."""
    if gradebook and gradebook.startswith("sqlite:///"):
        path = Path(gradebook.removeprefix("sqlite:///").split("?")[0]).resolve()
        return [str(path), str(path.parent)] if path.parent != Path("/") else [str(path)]
    return []


def default_course() -> Path | None:
    """The checkout's course config, ``autograder/course.toml``, if it exists."""
    path = REPO / "autograder" / "course.toml"
    return path if path.is_file() else None


def grade_batch(lab: str, submissions: Path, out: Path, *, workers: int | None = None,
                gradebook: str | None = None, limits: Limits | None = None,
                sandbox: str = "auto", fast: bool = True, log=print,
                course: Path | str | None = None,
                autograded: Path | None = None) -> list[dict]:
    """Grade every submission (skipping those already graded unchanged) and write every export.

    ``course`` is the course config with due dates and the late policy (default:
    :func:`default_course`); see :mod:`rlcourse.grading.term`. ``autograded`` is where
    nbgrader's ``autograded/<student>/<lab>/<lab>.ipynb`` notebooks go (default: beside
    nbgrader's ``submitted/`` folder, as ``nbgrader autograde`` puts them, or ``OUT/autograded``
    for any other folder).
    """
    import hashlib

    from rlcourse.grading.engine import (
        _read_regular,
        not_a_regular_file,
        refused_error,
    )

    lab = find_lab(lab)
    config = term.load_course(course if course is not None else default_course())
    out = Path(out).resolve()
    limits = limits or Limits()
    # One more worker than cores: each submission alternates between its kernel and the
    # grader's checks, and the extra worker fills those gaps (benchmarks/grading.md).
    workers = workers or (os.cpu_count() or 1) + 1
    todo, results = [], {}
    found, notes, strays = find_submissions(submissions, lab)
    folder = Path(submissions).absolute() if Path(submissions).is_dir() else \
        Path(submissions).absolute().parent
    for student, path in found:
        previous = out / "results" / f"{exports.safe_name(student)}.json"
        if previous.exists():
            try:
                old = json.loads(previous.read_text())
                refused = not_a_regular_file(path, folder)
                same = (old.get("error") == refused_error(refused) if refused else
                        old.get("sha256") == hashlib.sha256(_read_regular(path)).hexdigest())
                if same and old.get("lab") == lab:
                    results[student] = old
                    continue
            except (OSError, ValueError):
                pass  # a torn or foreign file: grade again
        todo.append((student, path))
    log(f"{lab}: {len(found)} submissions, {len(results)} already graded, {len(todo)} to grade "
        f"on {workers} workers")
    for stray in strays:
        log(f"  WARNING: {stray}")
    if autograded is None:
        autograded = folder.parent / "autograded" if folder.name == "submitted" and \
            Path(submissions).is_dir() else out / "autograded"
    autograded = Path(autograded).absolute()
    # Hide every submission, the output folders and the gradebook from every kernel.
    hide = [str(folder), str(out), str(autograded), *_gradebook_paths(gradebook)]
    if todo:
        # spawn, not fork: a forked child of a process that already ran torch can deadlock
        # in torch's thread pool.
        import multiprocessing

        threads = max(1, (os.cpu_count() or 1) // workers)
        with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,
                                 initargs=(threads,),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_grade_to_file, s, str(p), lab, str(out), limits, sandbox,
                                   fast, hide, threads, str(folder), notes.get(s, [])): s
                       for s, p in todo}
            for future in as_completed(futures):
                r = future.result()
                results[r["student"]] = r
                status = r["error"] or f"{r['score']:g}/{r['max_score']:g}"
                flagged = f"  FLAGGED for review: {len(r['flags'])} flags" if r["flags"] else ""
                log(f"  {r['student']}: {status} ({r['seconds']:.1f} s){flagged}")
    ordered = [results[s] for s, _ in found]
    paths = dict(found)
    for r in ordered:  # the time and the penalty are read afresh: a config can change
        try:
            submitted, source = term.submission_time(paths[r["student"]])
        except OSError:  # the file went away since it was graded
            submitted, source = None, None
        r["submitted"] = submitted.isoformat() if submitted else None
        r["submitted_from"] = source
        r["late"] = term.lateness(r, config)
        exports._atomic_write(out / "results" / f"{exports.safe_name(r['student'])}.json",
                              json.dumps(r, indent=1))
    late = [r for r in ordered if r["late"]["penalty"] > 0]
    due = config.due_for(lab, "")  # the lab's own due date, before any extension
    if due:
        log(f"due {due.isoformat()} ({config.describe()}): "
            f"{sum(r['late']['seconds_late'] > 0 for r in ordered)} late, "
            f"{len(late)} penalized")
    needs = term.attention(ordered)
    if needs:
        log(f"{len(needs)} to look at (flags are in the gradebook as needs_manual_grade):")
        for line in needs:
            log("  " + line)
    isolation = {r["isolation"] for r in ordered if r.get("isolation")}
    if any(i != "bubblewrap" for i in isolation):
        log("WARNING: kernels ran WITHOUT a sandbox (bubblewrap unavailable): rlimits only. "
            "Submissions could read course files; install bubblewrap for real isolation.")
    exports.write_csv(ordered, out / "grades.csv", strays=strays)
    exports.write_gradescope(ordered, out / "gradescope")
    exports.write_feedback(ordered, out / "feedback")
    exports.write_autograded(ordered, autograded, lab, paths)
    exports.write_gradebook(ordered, gradebook or f"sqlite:///{out / 'gradebook.db'}",
                            REPO / "solutions" / lab / f"{lab}.ipynb",
                            due=due, extensions=config.extensions_for(lab))
    return ordered


def build_parser() -> argparse.ArgumentParser:
    """The command line's parser: ``one``, ``batch`` and ``report``, every argument explained."""
    parser = argparse.ArgumentParser(
        prog="rlcourse-grade", description=__doc__.split("\n")[0],
        epilog="Run `rlcourse-grade COMMAND --help` for each command's arguments.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    one = sub.add_parser("one", help="grade one notebook into one result JSON",
                         description="Grade one notebook in its sandbox and write its result "
                                     "JSON (the unit of work of a batch, and Gradescope's).")
    one.add_argument("notebook", type=Path, help="the submitted .ipynb file")
    one.add_argument("--lab", required=True,
                     help="which lab it answers: lab01 or lab01_mdps")
    one.add_argument("--out", type=Path, required=True,
                     help="where the result JSON goes (its folder is hidden from the kernel)")
    one.add_argument("--student", default=None,
                     help="the name the result goes under (default: the file's name)")
    one.add_argument("--gradescope", type=Path, default=None,
                     help="also write Gradescope's results.json here")
    batch = sub.add_parser(
        "batch", help="grade a class in parallel and write every export",
        description="Grade every submission of one lab and write results/, grades.csv, "
                    "gradescope/, feedback/ and the gradebook under --out. Run it again to "
                    "grade only what changed.")
    batch.add_argument("lab", help="which lab: lab01 or lab01_mdps")
    batch.add_argument("submissions", type=Path,
                       help="nbgrader's submitted/ folder (<student>/<lab>/<lab>.ipynb), a flat "
                            "folder of <student>.ipynb files, or one notebook")
    batch.add_argument("--out", type=Path, required=True,
                       help="the output folder (kept between runs: finished work is reused)")
    batch.add_argument("--workers", type=int, default=None,
                       help="parallel submissions (default: cores + 1)")
    batch.add_argument("--gradebook", default=None,
                       help="SQLAlchemy URL of nbgrader's gradebook (default: "
                            "sqlite:///OUT/gradebook.db; postgresql://... for a large course)")
    batch.add_argument("--autograded", type=Path, default=None,
                       help="where nbgrader's autograded/<student>/<lab>/ notebooks go, for "
                            "formgrader's manual grading and nbgrader generate_feedback "
                            "(default: beside a folder named submitted/, else OUT/autograded)")
    batch.add_argument("--course", type=Path, default=None,
                       help="the course config with due dates and the late policy (default: "
                            "autograder/course.toml)")
    for p in (one, batch):
        p.add_argument("--cell-timeout", type=float, default=Limits.cell_seconds,
                       help="seconds one cell may run before it is stopped (default: "
                            "%(default)g)")
        p.add_argument("--memory-mb", type=int, default=Limits.memory_bytes // 2**20,
                       help="the kernel's memory limit in MiB (default: %(default)d)")
        p.add_argument("--no-sandbox", action="store_true",
                       help="rlimits only, no bubblewrap (for machines without it; says so "
                            "in every result)")
        p.add_argument("--full", action="store_true",
                       help="run heavy cells at full budget instead of fast mode")
    report = sub.add_parser(
        "report", help="the class report: one HTML page per lab and an LMS CSV",
        description="Read the output folders of graded batches and write, under OUT, "
                    "index.html, one <lab>.html per lab (scores, pass rates, the class's most "
                    "common mistakes, flags, failures, time) and totals.csv (one row per "
                    "student, a total per lab). The pages have no outside links: they work "
                    "offline.")
    report.add_argument("out", type=Path, help="where the report goes")
    report.add_argument("graded", type=Path, nargs="+",
                        help="the --out folders of rlcourse-grade batch, one per lab")
    return parser


def main(argv: list[str] | None = None) -> int:
    """The ``rlcourse-grade`` command line."""
    args = build_parser().parse_args(argv)
    if args.command == "report":
        from rlcourse.grading import report

        try:
            pages = report.write_report(args.graded, args.out)
        except (ValueError, FileNotFoundError) as exc:
            print(f"rlcourse-grade report: {exc}", file=sys.stderr)
            return 2
        print(f"report: {len(pages)} pages and totals.csv in {args.out}")
        return 0
    limits = Limits(cell_seconds=args.cell_timeout, memory_bytes=args.memory_mb * 2**20)
    sandbox = "none" if args.no_sandbox else "auto"
    try:
        if args.command == "one":
            # The kernel sees neither the submission's folder nor where the results go.
            hide = [args.out.absolute().parent]
            if args.gradescope:
                hide.append(args.gradescope.absolute().parent)
            result = grade_notebook(args.notebook, args.lab, args.student or args.notebook.stem,
                                    limits=limits, sandbox=sandbox, fast=not args.full,
                                    hide=hide)
            exports._atomic_write(args.out, json.dumps(result, indent=1))
            if args.gradescope:
                exports._atomic_write(args.gradescope,
                                      json.dumps(exports.gradescope_json(result), indent=1))
            why = f" ({result['error']})" if result["error"] else ""
            print(f"{result['student']}: {result['score']:g}/{result['max_score']:g}{why} "
                  f"-> {args.out}")
            for flag in result["flags"]:
                print(f"FLAGGED for review: {flag}", file=sys.stderr)
            if result["isolation"] not in (None, "bubblewrap"):  # None: no kernel was run
                print("WARNING: graded WITHOUT a sandbox (rlimits only)", file=sys.stderr)
            return 0
        grade_batch(args.lab, args.submissions, args.out, workers=args.workers,
                    gradebook=args.gradebook, limits=limits, sandbox=sandbox, fast=not args.full,
                    course=args.course, autograded=args.autograded)
        return 0
    except (ValueError, FileNotFoundError) as exc:  # CourseConfigError included
        print(f"rlcourse-grade: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
