"""What students get: a workspace of their own, and a kit to hand out.

* :func:`workspace` (``make lab``): the released labs copied into a git-ignored folder
  (``work/``) that JupyterLab serves. A file already there is never overwritten, so saved
  answers survive ``git pull`` and ``make release``, and a lab released later appears on the
  next ``make lab``.
* :func:`student_kit` (``make student-kit UPTO=labNN``): a tree to hand to a class up to lab
  NN, with the released labs, the lectures that run on what the kit contains, and the
  ``rlcourse`` package with the reference modules of the earlier labs only (later labs import
  them). No ``solutions/``, no hidden checks, no grader, and no reference of lab NN or later.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

__all__ = ["student_kit", "workspace"]

REPO = Path(__file__).resolve().parents[2]


def workspace(labs: Path, work: Path) -> list[str]:
    """Copy into ``work`` every file of ``labs`` that ``work`` lacks; return what was added.

    Nothing in ``work`` is replaced or deleted. Checkpoints and caches are not copied.
    """
    labs, work = Path(labs), Path(work)
    if not labs.is_dir():
        raise FileNotFoundError(f"no released labs at {labs}: run make release")
    added = []
    for source in sorted(labs.rglob("*")):
        rel = source.relative_to(labs)
        if any(part in (".ipynb_checkpoints", "__pycache__") for part in rel.parts):
            continue
        target = work / rel
        if source.is_dir() or target.exists() or target.is_symlink():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, target)
        added.append(rel.as_posix())
    return added


_REFERENCE = re.compile(r"rlcourse\.reference\.lab(\d\d)")


def references_used(notebook: Path) -> set[int]:
    """The labs whose reference modules a notebook's code cells import."""
    nb = json.loads(Path(notebook).read_text(encoding="utf-8"))
    found = set()
    for cell in nb.get("cells", []):
        if cell.get("cell_type") == "code":
            source = "".join(cell["source"]) if isinstance(cell["source"], list) else \
                cell["source"]
            found |= {int(n) for n in _REFERENCE.findall(source)}
    return found


def _prune_probes(package: Path) -> list[str]:
    """Drop from the kit's ``rlcourse/probes.py`` every top-level definition that nothing else
    in the kit's package reaches, directly or through other probes; return what was dropped.

    Probes are what visible checks hand a student's code (policies, envs, recorded loops), and
    a later lab's probe can be a graded answer in other words: the exploration probe of lab 06
    draws ε-greedily exactly as ``epsilon_greedy`` must.
    """
    import ast

    path = package / "probes.py"
    source = path.read_text(encoding="utf-8")
    tree = ast.parse(source)
    defined = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            defined[node.name] = node

    def words(text: str) -> set[str]:
        return set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", text))

    reached = set()
    for other in package.rglob("*.py"):
        if other != path:
            reached |= words(other.read_text(encoding="utf-8")) & set(defined)
    # Everything at module level that is not a definition (imports, constants, __all__ aside)
    # stays, with what it names.
    for node in tree.body:
        if not isinstance(node, (ast.FunctionDef, ast.ClassDef)) and not (
                isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and
                                                     t.id == "__all__" for t in node.targets)):
            reached |= words(ast.get_source_segment(source, node) or "") & set(defined)
    todo = list(reached)
    while todo:
        node = defined[todo.pop()]
        for name in words(ast.get_source_segment(source, node) or "") & set(defined):
            if name not in reached:
                reached.add(name)
                todo.append(name)
    dropped = sorted(set(defined) - reached)
    lines = source.splitlines(keepends=True)
    for name in sorted(dropped, key=lambda n: -defined[n].lineno):
        node = defined[name]
        start = min([node.lineno, *(d.lineno for d in node.decorator_list)]) - 1
        del lines[start:node.end_lineno]
    text = "".join(lines)
    for name in dropped:  # and from __all__
        text = re.sub(rf'\s*"{name}",', "", text)
    path.write_text(text, encoding="utf-8")
    return dropped


def _lab_number(name: str) -> int:
    match = re.match(r"(?:lab)?(\d\d)", name)
    if not match:
        raise ValueError(f"{name!r} is not a lab: give UPTO=lab03 (or 03)")
    return int(match.group(1))


def student_kit(upto: str, out: Path, root: Path = REPO) -> dict:
    """Build the kit for a class that has reached lab ``upto``; return what went in and out.

    Raises:
        ValueError: ``upto`` names no released lab, or ``out`` is inside the checkout.
    """
    number = _lab_number(upto)
    labs = sorted(p for p in (root / "labs").glob("lab*") if p.is_dir()
                  and _lab_number(p.name) <= number)
    if not labs or _lab_number(labs[-1].name) != number:
        raise ValueError(f"no released lab {number:02d} in {root / 'labs'}: run make release")
    out = Path(out).resolve()
    if out == root.resolve() or root.resolve() in out.parents and \
            out.relative_to(root.resolve()).parts[0] != "build":
        raise ValueError(f"{out} is inside the checkout: build the kit under build/ or elsewhere")
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".ipynb_checkpoints", "*.egg-info")
    for lab in labs:
        shutil.copytree(lab, out / "labs" / lab.name, ignore=ignore)
    # The package, less what only the grader and the instructor need.
    package = out / "src" / "rlcourse"
    shutil.copytree(root / "src" / "rlcourse", package, ignore=ignore)
    shutil.rmtree(package / "grading")
    left_out = []
    for ref in sorted((package / "reference").glob("lab*.py")):
        if _lab_number(ref.name) >= number:
            ref.unlink()
            left_out.append(f"src/rlcourse/reference/{ref.name}")
    for checks in sorted((package / "checks").glob("lab*.py")):
        if _lab_number(checks.name) > number:
            checks.unlink()
    _prune_probes(package)
    # The visible checks' recorded oracle answers (rlcourse.checks.oracles): this lab's and the
    # earlier labs', none of the later ones.
    data = package / "checks" / "data"
    if data.is_dir():
        for path in sorted(data.iterdir()):
            match = re.match(r"lab(\d\d)", path.name)
            if match and int(match.group(1)) > number:
                (shutil.rmtree if path.is_dir() else Path.unlink)(path)
    lectures, skipped = [], []
    for lecture in sorted((root / "lectures").glob("[0-9][0-9]_*.ipynb")):
        if _lab_number(lecture.name) > number:
            continue
        needs = references_used(lecture)
        missing = sorted(n for n in needs if n >= number)
        if missing:
            skipped.append(f"lectures/{lecture.name} (it runs the reference of "
                           + ", ".join(f"lab{n:02d}" for n in missing) + ")")
            continue
        (out / "lectures").mkdir(exist_ok=True)
        shutil.copy2(lecture, out / "lectures" / lecture.name)
        lectures.append(lecture.name)
    (package / "export.py").unlink()  # it reads solutions/
    shutil.copy2(root / "requirements.txt", out / "requirements.txt")
    # The package's metadata, without the grader's and the exporter's commands.
    pyproject = (root / "pyproject.toml").read_text()
    pyproject = re.sub(r"(?m)^rlcourse-(grade|export) = .*\n", "", pyproject)
    (out / "pyproject.toml").write_text(pyproject)
    shutil.copytree(root / "jupyter" / "student", out / "jupyter" / "student")
    kit_makefile = (
        "# The student kit: `make lab` installs what is missing and opens JupyterLab.\n"
        "SHELL := /bin/bash\nPYTHON ?= python3\nBIN := .venv/bin\n"
        "export PATH := $(CURDIR)/$(BIN):$(PATH)\nexport MUJOCO_GL ?= egl\n\n"
        ".PHONY: lab setup\n\nsetup: .venv/.installed\n\n"
        ".venv/.installed: requirements.txt pyproject.toml\n"
        "\ttest -x $(BIN)/python || $(PYTHON) -m venv .venv\n"
        "\t$(BIN)/python -m pip install --quiet -r requirements.txt\n"
        "\t$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .\n"
        "\ttouch $@\n\n"
        "# Your answers live in work/: labs/ is copied there, and nothing there is overwritten.\n"
        "lab: setup\n"
        "\t@$(BIN)/python -m rlcourse.kit workspace labs work\n"
        "\tJUPYTER_CONFIG_PATH=$(CURDIR)/jupyter/student $(BIN)/jupyter lab --no-browser "
        "--ServerApp.root_dir=work $(if $(filter 0,$(shell id -u)),--allow-root) $(ARGS)\n")
    (out / "Makefile").write_text(kit_makefile)
    # If the class keeps the kit in git, answers and the venv stay out of it.
    (out / ".gitignore").write_text(".venv/\nwork/\n__pycache__/\n*.egg-info/\n"
                                    ".ipynb_checkpoints/\n")
    lab_names = [lab.name for lab in labs]
    readme = [f"# Deep RL course: labs 01 to {number:02d}", "",
              "Run `make lab` (Python 3.11): it installs the course's packages into `.venv`, "
              "copies the labs into `work/` (your copy: nothing there is ever overwritten) "
              "and opens JupyterLab on it. Each lab has check cells: run them to see what is "
              "right and what to fix. Grading runs further hidden checks.", "",
              "Labs: " + ", ".join(f"`labs/{n}`" for n in lab_names) + ".", ""]
    if lectures:
        readme += ["Lectures: " + ", ".join(f"`lectures/{n}`" for n in lectures) + ".", ""]
    if skipped:
        readme += ["Not in this kit yet: " + "; ".join(skipped) + ".", ""]
    (out / "README.md").write_text("\n".join(readme))
    manifest = {"upto": f"lab{number:02d}", "labs": lab_names, "lectures": lectures,
                "lectures_left_out": skipped, "references_left_out": left_out}
    (out / "kit.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def main(argv: list[str] | None = None) -> int:
    """``python -m rlcourse.kit workspace LABS WORK`` or ``... student-kit UPTO OUT``."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    try:
        if len(args) == 3 and args[0] == "workspace":
            added = workspace(Path(args[1]), Path(args[2]))
            fresh = sorted({a.split("/")[0] for a in added})
            if fresh:
                print(f"{args[2]}/: added {', '.join(fresh)} from {args[1]}/ (files already "
                      "there are never overwritten)")
            return 0
        if len(args) == 3 and args[0] == "student-kit":
            m = student_kit(args[1], Path(args[2]))
            print(f"{args[2]}: {len(m['labs'])} labs, {len(m['lectures'])} lectures; left out: "
                  + ", ".join(m["references_left_out"] + m["lectures_left_out"]))
            return 0
    except (ValueError, FileNotFoundError) as exc:
        print(f"rlcourse.kit: {exc}", file=sys.stderr)
        return 2
    print("usage: python -m rlcourse.kit workspace LABS WORK | student-kit UPTO OUT",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
