"""Every "(S mm:ss)" citation of Schulman's talk in the lectures and labs points at a moment the
talk has, inside its row's segments in the README's course map, or is listed below as a
deliberate cross-reference with its reason.

A citation is "S" then a time (mm:ss or h:mm:ss) or a range of two times joined by an en dash.
The released labs are generated from solutions/, so solutions/ is where they are read.
"""

from __future__ import annotations

import re

import pytest

from tests.conftest import REPO, cell_source, load_notebook

# The recording of the talk runs 1 h 27 min (its video listing); no citation may lie past it.
RUNNING_TIME = 87 * 60 + 59

TIME = r"\d{1,2}:\d{2}(?::\d{2})?"
CITATION = re.compile(rf"\bS ({TIME})(?:\s*–\s*({TIME}))?")
MAP_ROW = re.compile(r"^\| (0\d) \| [^|]+ \| ([^|]+) \|", re.MULTILINE)

# (notebook, citation as written): why it leaves its row's segments.
CROSS_REFERENCES = {
    ("lectures/03_policy_gradients.ipynb", "52:26"):
        "the question after the locomotion video that says the baseline is learned by regression",
    ("lectures/05_bellman.ipynb", "1:07:32–1:09:41"):
        "the closing pointer to lecture 06, which owns that segment",
    ("lectures/07_dqn.ipynb", "57:25–57:45"):
        "the talk's caveat, in the lead-in to row 05, that Q-learning with networks is hard to "
        "understand; the deadly triad section answers it",
    ("solutions/lab07_dqn/lab07_dqn.ipynb", "57:25–57:45"):
        "the same caveat, in the lab's divergence exercise",
    ("lectures/07_dqn.ipynb", "1:18:14–1:18:53"):
        "the summary's confound (one step of look-ahead against many), which row 08's final "
        "comparison owns and lecture 07 previews",
    ("lectures/08_actor_critic.ipynb", "39:04"):
        "the discount of lecture 03, recalled where GAE's γ is tuned",
}


def seconds(stamp: str) -> int:
    """'1:02:03' -> 3723, '45:19' -> 2719; a seconds or minutes field of 60 or more fails."""
    parts = [int(p) for p in stamp.split(":")]
    assert all(p < 60 for p in parts[1:]), f"{stamp!r} is not a time: a field is 60 or more"
    total = 0
    for p in parts:
        total = total * 60 + p
    return total


def span(match: re.Match) -> tuple[int, int]:
    start = seconds(match.group(1))
    end = seconds(match.group(2)) if match.group(2) else start
    return start, end


def stamp(t: int) -> str:
    """3723 -> '1:02:03', 2719 -> '45:19'."""
    if t >= 3600:
        return f"{t // 3600}:{t // 60 % 60:02d}:{t % 60:02d}"
    return f"{t // 60}:{t % 60:02d}"


def course_map_segments() -> dict[str, list[tuple[int, int]]]:
    """Row number -> the talk's segments, read from the README's course map."""
    readme = (REPO / "README.md").read_text()
    rows = {}
    for number, sources in MAP_ROW.findall(readme):
        schulman = sources.split("S ", 1)[1] if "S " in sources else ""
        schulman = re.sub(r"\([^)]*\)", "", schulman).split(". A")[0]
        rows[number] = [span(m) for m in CITATION.finditer("S " + schulman.replace(
            ", ", " S ").replace(" and ", " S "))]
    return rows


def citations() -> list[tuple[str, str, tuple[int, int], str]]:
    """(notebook, citation as written, its span in seconds, a little context) for each one."""
    found = []
    paths = sorted(REPO.glob("lectures/*.ipynb")) + sorted(REPO.glob("solutions/*/*.ipynb"))
    for path in paths:
        for cell in load_notebook(path)["cells"]:
            text = cell_source(cell)
            for m in CITATION.finditer(text):
                written = m.group(0)[2:]
                context = text[max(0, m.start() - 50):m.end() + 10].replace("\n", " ")
                found.append((str(path.relative_to(REPO)), written, span(m), context))
    return found


def row_of(notebook: str) -> str:
    name = notebook.split("/")[-1]
    return name[3:5] if name.startswith("lab") else name[:2]


def test_the_course_map_gives_every_row_its_segments():
    rows = course_map_segments()
    assert sorted(rows) == [f"0{i}" for i in range(1, 9)], sorted(rows)
    for number, segments in rows.items():
        assert segments, f"row {number} of the README's course map names no segment of the talk"
        for start, end in segments:
            assert start < end <= RUNNING_TIME, (number, start, end)


def test_every_citation_lies_in_the_talk_and_in_its_rows_segments():
    rows = course_map_segments()
    found = citations()
    assert len(found) > 100, f"only {len(found)} citations found: is the pattern still right?"
    wrong = []
    for notebook, written, (start, end), context in found:
        if not start <= end <= RUNNING_TIME:
            wrong.append(f"{notebook}: S {written} is not a moment of the talk, which runs "
                         f"1:27 ('{context}')")
            continue
        inside = any(a <= start and end <= b for a, b in rows[row_of(notebook)])
        if not inside and (notebook, written) not in CROSS_REFERENCES:
            segments = ", ".join(f"{stamp(a)}–{stamp(b)}" for a, b in rows[row_of(notebook)])
            wrong.append(f"{notebook}: S {written} lies outside row {row_of(notebook)}'s "
                         f"segments ({segments}) in the README's course map "
                         f"('{context}'). Fix the time, or list it in CROSS_REFERENCES with "
                         "its reason")
    assert not wrong, "\n".join(wrong)


def test_every_listed_cross_reference_is_still_cited():
    cited = {(notebook, written) for notebook, written, _, _ in citations()}
    stale = sorted(set(CROSS_REFERENCES) - cited)
    assert not stale, f"cross-references no notebook cites any more, remove them: {stale}"


@pytest.mark.parametrize(("text", "problem"), [
    ("as the talk says (S 1:31:00)", "not a moment"),
    ("as the talk says (S 12:75)", "60 or more"),
    ("as the talk says (S 5:00–4:00)", "not a moment"),
    ("as the talk says (S 1:00:60)", "60 or more"),
])
def test_a_bad_citation_is_reported(text, problem):
    m = CITATION.search(text)
    assert m is not None
    try:
        start, end = span(m)
    except AssertionError as error:
        assert problem in str(error)
        return
    assert not start <= end <= RUNNING_TIME and problem == "not a moment"


def test_a_citation_outside_its_rows_segments_is_caught():
    rows = course_map_segments()
    # 1:05:44 is value iteration, row 05's: cited from lecture 03 it lies outside row 03.
    m = CITATION.search("(S 1:05:44)")
    start, end = span(m)
    assert not any(a <= start and end <= b for a, b in rows["03"])
    assert stamp(start) == "1:05:44" and stamp(2719) == "45:19"
    assert any(a <= start and end <= b for a, b in rows["05"])
