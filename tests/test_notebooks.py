"""Notebooks: clean sources, labs/ generated from solutions/, and every notebook runs."""

from __future__ import annotations

import filecmp
import subprocess

import pytest

from tests.conftest import (
    LABS,
    REPO,
    cell_source,
    cells_by_grade_id,
    executed_notebook,
    lab_path,
    load_notebook,
)

ALL_NOTEBOOKS = sorted(
    p.relative_to(REPO).as_posix()
    for folder in ("lectures", "solutions", "labs")
    for p in (REPO / folder).rglob("*.ipynb")
    if ".ipynb_checkpoints" not in p.parts
)
EXECUTED = sorted(n for n in ALL_NOTEBOOKS if not n.startswith("labs/"))


def test_there_are_notebooks_for_every_lab():
    for lab in LABS:
        assert f"solutions/{lab}/{lab}.ipynb" in ALL_NOTEBOOKS
        assert f"labs/{lab}/{lab}.ipynb" in ALL_NOTEBOOKS
    assert any(n.startswith("lectures/01_") for n in ALL_NOTEBOOKS)


@pytest.mark.parametrize("name", ALL_NOTEBOOKS)
def test_notebook_is_committed_without_outputs(name):
    for i, cell in enumerate(load_notebook(REPO / name)["cells"]):
        if cell["cell_type"] == "code":
            assert cell.get("outputs") == [], f"{name} cell {i} has outputs"
            assert cell.get("execution_count") is None, f"{name} cell {i} has an execution count"


@pytest.mark.parametrize("name", EXECUTED)
def test_notebook_has_a_title_a_seed_and_a_parameters_cell(name):
    cells = load_notebook(REPO / name)["cells"]
    assert cells[0]["cell_type"] == "markdown" and cell_source(cells[0]).startswith("# ")
    assert "timestamps" in cell_source(cells[0]).lower() or "Follows" in cell_source(cells[0])
    code = [c for c in cells if c["cell_type"] == "code"]
    seeded = [i for i, c in enumerate(code[:2]) if "seed_everything(" in cell_source(c)]
    assert seeded, f"{name}: the first code cells must seed everything"
    params = [c for c in code if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(params) == 1, f"{name}: exactly one cell must be tagged `parameters`"
    assert "FAST = fast_mode()" in cell_source(params[0])


def test_labs_are_exactly_what_make_release_produces(tmp_path):
    out = tmp_path / "release"
    result = subprocess.run(["make", "--no-print-directory", "release", f"RELEASE_DIR={out}"],
                            cwd=REPO, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    comparison = filecmp.dircmp(out, REPO / "labs")

    def differences(cmp, prefix=""):
        found = [prefix + n for n in cmp.left_only + cmp.right_only + cmp.diff_files]
        found = [f for f in found if "__pycache__" not in f]
        for name, sub in cmp.subdirs.items():
            found += differences(sub, f"{prefix}{name}/")
        return found

    # filecmp compares shallowly by stat; compare bytes to be sure.
    diffs = differences(comparison)
    for path in out.rglob("*.ipynb"):
        twin = REPO / "labs" / path.relative_to(out)
        if twin.exists() and twin.read_bytes() != path.read_bytes():
            diffs.append(str(path.relative_to(out)))
    assert not diffs, f"labs/ differs from `make release` output: {sorted(set(diffs))}"


@pytest.mark.parametrize("lab", LABS)
def test_nbgrader_metadata_survives_the_release(lab):
    source = cells_by_grade_id(REPO / "solutions" / lab / f"{lab}.ipynb")
    release = cells_by_grade_id(lab_path(lab))
    assert set(source) == set(release)
    for grade_id, cell in source.items():
        before, after = cell["metadata"]["nbgrader"], release[grade_id]["metadata"]["nbgrader"]
        for key in ("grade", "solution", "locked", "points"):
            assert before.get(key) == after.get(key), f"{lab}:{grade_id}:{key}"
        assert "checksum" in after, f"{lab}:{grade_id} lost its checksum"
    points = sum(c["metadata"]["nbgrader"].get("points", 0) for c in source.values())
    assert points > 0


@pytest.mark.parametrize("lab", LABS)
def test_lab_shows_stubs_and_one_line_check_cells(lab):
    """Students see stubs, and graded cells of one check per line inside ``with checks():``
    (every check runs and prints its verdict)."""
    for grade_id, cell in cells_by_grade_id(lab_path(lab)).items():
        meta, text = cell["metadata"]["nbgrader"], cell_source(cell)
        assert "BEGIN SOLUTION" not in text and "HIDDEN TESTS" not in text
        if meta.get("solution"):
            assert "raise NotImplementedError()" in text, grade_id
        if meta.get("grade"):
            lines = [line for line in text.splitlines() if line.strip()]
            assert lines[0] == "with checks():" and len(lines) > 1, (grade_id, lines)
            assert all(line.startswith("    check(") for line in lines[1:]), (grade_id, lines)
    solution = cells_by_grade_id(REPO / "solutions" / lab / f"{lab}.ipynb")
    hidden = [g for g, c in solution.items() if "BEGIN HIDDEN TESTS" in cell_source(c)]
    assert hidden, "the solution notebook has no hidden tests"


@pytest.mark.slow
@pytest.mark.parametrize("name", EXECUTED)
def test_notebook_runs_top_to_bottom_in_fast_mode(name, tmp_path_factory):
    # No time limit on the whole run: a slow machine is not a failure. A hung cell is one, and
    # papermill stops it after its execution_timeout (600 s) with a message naming the cell.
    # The run is shared with the site's test (tests/test_site.py), which shows its outputs.
    path, seconds = executed_notebook(tmp_path_factory, name)
    nb = load_notebook(path)
    print(f"{name}: {seconds:.1f} s in fast mode")
    injected = [c for c in nb["cells"] if "injected-parameters" in c["metadata"].get("tags", [])]
    assert injected, "papermill did not inject the parameters"
    # Every figure the notebook describes (a cell with alt text) was drawn by its cell, and
    # no cell printed a traceback it caught and went on.
    drawn = 0
    for cell in nb["cells"]:
        if cell["cell_type"] != "code":
            continue
        kinds = {k for o in cell["outputs"] for k in o.get("data", {})}
        html = "".join("".join(o.get("data", {}).get("text/html", "")) for o in cell["outputs"])
        if cell["metadata"].get("mystnb", {}).get("image", {}).get("alt"):
            assert "image/png" in kinds or "<video" in html, \
                f"{name} {cell['id']}: has alt text but drew no figure; outputs: {sorted(kinds)}"
            drawn += 1
        elif name.startswith("lectures/"):
            assert "image/png" not in kinds, \
                f"{name} {cell['id']}: draws a figure with no alt text (its metadata's " \
                "mystnb.image.alt says what the figure shows, for the site)"
        text = "".join("".join(o.get("text", "")) for o in cell["outputs"])
        assert "Traceback (most recent call last)" not in text, f"{name} {cell['id']}: {text}"
    if name.startswith("lectures/"):
        assert drawn >= 3, f"{name}: only {drawn} figure cells drew a figure"
    for cell in nb["cells"]:
        meta = cell.get("metadata", {}).get("nbgrader", {})
        if meta.get("grade"):
            text = "".join("".join(o.get("text", "")) for o in cell["outputs"])
            assert "\u2714" in text, f"{name}:{meta['grade_id']} did not pass: {cell['outputs']}"
            streams = {o.get("name") for o in cell["outputs"] if o["output_type"] == "stream"}
            assert "stderr" not in streams, f"{name}:{meta['grade_id']} wrote to stderr"


LECTURES = sorted(n for n in ALL_NOTEBOOKS if n.startswith("lectures/"))
# Visible cells over 30 lines, each the implementation of an algorithm its lecture derives,
# which splitting would hide.
LONG_CELLS = {
    ("lectures/04_trust_regions.ipynb", "vpg-measured"): "lab 03's vpg with two measurements",
    ("lectures/07_dqn.ipynb", "cell-17"): "overestimation_runs: tabular DQN, single and double",
    ("lectures/08_actor_critic.ipynb", "cell-27"): "a2c: the actor-critic loop",
}


def code_lines(cell: dict) -> int:
    return len(cell_source(cell).strip().splitlines())


@pytest.mark.parametrize("name", LECTURES)
def test_a_lecture_shows_short_code_cells_and_hides_its_plotting(name):
    """Readers see the ideas, not the plotting: at least 80% of a lecture's visible code
    cells are 15 lines or fewer, none is over 30 but the listed algorithms, and the cells the
    site hides (tag hide-input) are collapsed in JupyterLab too, one click away."""
    code = [c for c in load_notebook(REPO / name)["cells"] if c["cell_type"] == "code"]
    hidden = [c for c in code if "hide-input" in c["metadata"].get("tags", [])]
    visible = [c for c in code if c not in hidden]
    assert hidden and visible, name
    short = [c for c in visible if code_lines(c) <= 15]
    assert len(short) >= 0.8 * len(visible), \
        f"{name}: {len(short)} of {len(visible)} visible code cells are 15 lines or fewer; " \
        f"the longest: {sorted(((code_lines(c), c['id']) for c in visible), reverse=True)[:5]}"
    long = [(c["id"], code_lines(c)) for c in visible
            if code_lines(c) > 30 and (name, c["id"]) not in LONG_CELLS]
    assert not long, f"{name}: visible code cells over 30 lines: {long}"
    for key in LONG_CELLS:
        if key[0] == name:
            assert any(c["id"] == key[1] and code_lines(c) > 30 for c in visible), \
                f"{key} is listed in LONG_CELLS but is no longer a long visible cell"
    folded = [c["id"] for c in hidden if not c["metadata"].get("jupyter", {}).get("source_hidden")]
    assert not folded, f"{name}: hide-input cells JupyterLab shows unfolded: {folded}"
