"""The reader's site: ``make site`` (``python -m rlcourse.site``) builds ``build/site/``.

It stages one source tree for Sphinx (configuration in ``site/conf.py``) in
``build/site-src/``:

* the lectures, executed top to bottom by papermill in fast mode (``--full``: the full budgets),
  two at a time, so that their figures and videos are on the pages;
* the labs in their **student** versions from ``labs/``, unexecuted: no solution is published;
* the benchmarks' records (``benchmarks/*.md`` and their figures);
* a home page with the README's course map, and the README's guides for students and
  instructors as pages of their own, with ``docs/adding-a-lab.md``.

Executed lectures are kept in ``build/site-executed/`` with a key made of the notebook, the
mode and the course's library code, so a second build re-runs only what changed. Links in the
guides that point at files the site does not hold (``autograder/course.toml``) become the path
in code font, so every link on the site leads somewhere.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from rlcourse.export import repo_root

LINK = re.compile(r"(?<!!)\[([^\]]+)\]\(([^)\s]+)\)")


def readme_sections(readme: str) -> dict[str, str]:
    """``{"": preamble, "Course map": ..., ...}``: the README cut at its ``## `` headings."""
    sections, name, lines = {}, "", []
    for line in readme.splitlines():
        if line.startswith("## "):
            sections[name] = "\n".join(lines).strip() + "\n"
            name, lines = line[3:].strip(), []
        else:
            lines.append(line)
    sections[name] = "\n".join(lines).strip() + "\n"
    return sections


def library_digest(root: Path) -> str:
    """A digest of the library code that lectures import: a change re-executes them."""
    digest = hashlib.sha256()
    for path in sorted((root / "src" / "rlcourse").rglob("*.py")):
        if path.name == "site.py":      # the builder itself runs in no lecture
            continue
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def execute_notebook(source: Path, target: Path, fast: bool, timeout: int = 1800) -> float:
    """Run one notebook with papermill, in its own folder as Run All would; seconds taken.

    ``RLCOURSE_FAST`` is set for the run (the kernel inherits it) and restored afterwards.
    The notebook tests run their notebooks through this too (``tests.conftest``).
    """
    import papermill

    backup = os.environ.get("RLCOURSE_FAST")
    os.environ["RLCOURSE_FAST"] = "1" if fast else "0"
    start = time.perf_counter()
    try:
        papermill.execute_notebook(str(source), str(target), parameters={"FAST": fast},
                                   cwd=str(Path(source).parent), kernel_name="python3",
                                   progress_bar=False, execution_timeout=timeout)
    finally:
        if backup is None:
            os.environ.pop("RLCOURSE_FAST", None)
        else:
            os.environ["RLCOURSE_FAST"] = backup
    return time.perf_counter() - start


def execute_lectures(root: Path, cache: Path, fast: bool, jobs: int) -> dict[str, Path]:
    """Every lecture executed, from the cache where its key still matches; name -> notebook."""
    cache.mkdir(parents=True, exist_ok=True)
    library = library_digest(root)
    todo, done = [], {}
    for source in sorted((root / "lectures").glob("*.ipynb")):
        key = hashlib.sha256(source.read_bytes() + library.encode()
                             + (b"fast" if fast else b"full")).hexdigest()
        target = cache / source.name
        stamp = cache / f"{source.stem}.key"
        done[source.name] = target
        if target.exists() and stamp.exists() and stamp.read_text() == key:
            print(f"  {source.name}: executed copy is up to date")
            continue
        todo.append((source, target, stamp, key))
    if todo:
        with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
            futures = [(item, pool.submit(execute_notebook, item[0], item[1], fast))
                       for item in todo]
            for (source, _, stamp, key), future in futures:
                seconds = future.result()
                stamp.write_text(key)
                print(f"  {source.name}: executed in {seconds:.0f} s")
    return done


def hide_injected_parameters(path: Path) -> None:
    """Tag papermill's injected-parameters cell so that the page does not show it."""
    nb = json.loads(path.read_text(encoding="utf-8"))
    for cell in nb["cells"]:
        tags = cell.setdefault("metadata", {}).setdefault("tags", [])
        if "injected-parameters" in tags and "remove-cell" not in tags:
            tags.append("remove-cell")
    path.write_text(json.dumps(nb, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")


def unlink_missing(text: str, page: Path, stage: Path) -> str:
    """``[text](target)`` whose relative target the site lacks becomes ``text (`target`)``."""
    def fix(match: re.Match) -> str:
        label, target = match.group(1), match.group(2)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            return match.group(0)
        path = (page.parent / target.split("#", 1)[0]).resolve()
        if path.is_file() and stage.resolve() in path.parents:
            return match.group(0)
        return f"`{target}`" if label.strip("`") == target else f"{label} (`{target}`)"
    return LINK.sub(fix, text)


def home_page(sections: dict[str, str], lectures: list[str]) -> str:
    """The home page: what the course is, its course map, and how the site is laid out."""
    preamble = sections[""]
    if preamble.startswith("# "):
        preamble = preamble.split("\n", 1)[1].strip()
    toctree = "\n".join(lectures)
    return f"""# rlcourse: an open deep reinforcement learning course

{preamble}

## Course map

{sections["Course map"]}
## Reading this site

{sections.get("For readers", "")}
Every lecture here was run top to bottom to make its figures and videos. The [labs](labs.md)
are shown as students get them, with their exercises blank: to work one, clone the course and
run `make lab`. The [benchmarks](benchmarks.md) are the records their scripts printed, and the
[guides](guides.md) for students and instructors come from the course's README.

```{{toctree}}
:hidden:
:caption: Lectures

{toctree}
```

```{{toctree}}
:hidden:
:caption: More

labs
benchmarks
guides
```
"""


def stage_sources(root: Path, stage: Path, executed: dict[str, Path]) -> None:
    """Copy everything the site shows into ``stage``, one Sphinx source tree."""
    if stage.exists():
        shutil.rmtree(stage)
    (stage / "lectures").mkdir(parents=True)
    for name, path in executed.items():
        shutil.copyfile(path, stage / "lectures" / name)
        hide_injected_parameters(stage / "lectures" / name)
    labs = sorted((root / "labs").glob("lab*/lab*.ipynb"))
    for lab in labs:
        (stage / "labs" / lab.parent.name).mkdir(parents=True)
        shutil.copyfile(lab, stage / "labs" / lab.parent.name / lab.name)
    (stage / "benchmarks").mkdir()
    benchmarks = sorted((root / "benchmarks").glob("*.md"))
    for path in [*benchmarks, *sorted((root / "benchmarks").glob("*.png"))]:
        shutil.copyfile(path, stage / "benchmarks" / path.name)
    (stage / "docs").mkdir()
    shutil.copyfile(root / "docs" / "adding-a-lab.md", stage / "docs" / "adding-a-lab.md")

    sections = readme_sections((root / "README.md").read_text(encoding="utf-8"))
    lectures = [f"lectures/{Path(name).stem}" for name in sorted(executed)]
    (stage / "index.md").write_text(home_page(sections, lectures), encoding="utf-8")
    for name, heading in (("students", "For students"), ("instructors", "For instructors")):
        # The README's ### subsections become the page's ## sections.
        body = re.sub(r"^#(#+) ", r"\1 ", sections[heading], flags=re.MULTILINE)
        (stage / f"{name}.md").write_text(f"# {heading}\n\n{body}", encoding="utf-8")
    toc = {
        "labs": ("Labs (student versions)", [f"labs/{p.parent.name}/{p.stem}" for p in labs],
                 "Each lab as it is released to students: the exercises are blank, and each "
                 "check prints a tick or says what is wrong when a student runs it."),
        "benchmarks": ("Benchmarks", [f"benchmarks/{p.stem}" for p in benchmarks],
                       "Each record is what its script printed, under the command that "
                       "reproduces it and the machine it ran on."),
        "guides": ("Guides", ["students", "instructors", "docs/adding-a-lab"],
                   "How to work the labs, how to grade a class, and how to add a lab."),
    }
    for name, (title, pages, about) in toc.items():
        listing = "\n".join(f"- {{doc}}`{page}`" for page in pages)
        body = "\n".join(pages)
        (stage / f"{name}.md").write_text(
            f"# {title}\n\n{about}\n\n{listing}\n\n```{{toctree}}\n:hidden:\n\n{body}\n```\n",
            encoding="utf-8")
    for page in stage.rglob("*.md"):
        page.write_text(unlink_missing(page.read_text(encoding="utf-8"), page, stage),
                        encoding="utf-8")


def build(root: Path, out: Path, *, fast: bool = True, jobs: int = 2,
          executed: dict[str, Path] | None = None) -> Path:
    """Execute (or reuse), stage and build the site; the folder of its ``index.html``."""
    start = time.perf_counter()
    if executed is None:
        print(f"executing the lectures in {'fast' if fast else 'full'} mode, {jobs} at a time")
        executed = execute_lectures(root, out.parent / "site-executed", fast, jobs)
    stage = out.parent / "site-src"
    stage_sources(root, stage, executed)
    if out.exists():
        shutil.rmtree(out)
    command = [sys.executable, "-m", "sphinx", "-b", "html", "-j", "1", "-q", "-W",
               "--keep-going", "-c", str(root / "site"), str(stage), str(out)]
    result = subprocess.run(command, cwd=stage, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"sphinx-build failed (exit {result.returncode}):\n"
                           f"{result.stdout[-4000:]}{result.stderr[-8000:]}")
    print(f"the site is in {out} ({time.perf_counter() - start:.0f} s); open "
          f"{out / 'index.html'}")
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m rlcourse.site [--full] [--out DIR] [--jobs N]``."""
    parser = argparse.ArgumentParser(description="Build the course's static site.")
    parser.add_argument("--full", action="store_true", help="the lectures' full budgets")
    parser.add_argument("--out", type=Path, default=None, help="default: build/site")
    parser.add_argument("--jobs", type=int, default=2, help="lectures executed at a time")
    args = parser.parse_args(argv)
    root = repo_root()
    build(root, (args.out or root / "build" / "site").resolve(), fast=not args.full,
          jobs=args.jobs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
