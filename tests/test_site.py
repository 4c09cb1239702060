r"""The reader's site (``make site``): built from the executed lectures, the student labs, the
benchmarks and the guides, and read page by page in a real headless Chromium that can reach
nothing but the site's own local server.

Every page must load with no console error and no failed or outside request; its maths must be
rendered by the bundled MathJax, with no raw ``$$`` or ``\frac`` left in the prose; every image
must have a width; every video must have a duration and start playing; and every link inside
the site must lead to a page (and anchor) that exists. A screenshot of each page's first screen
is kept in ``build/site-screenshots/``.
"""

from __future__ import annotations

import functools
import html
import http.server
import os
import re
import shutil
import threading
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

from tests.conftest import REPO, executed_notebook, load_notebook, shared_once

# The screenshots are a build artifact; RLCOURSE_SITE_SCREENSHOTS puts them elsewhere.
SCREENSHOTS = Path(os.environ.get("RLCOURSE_SITE_SCREENSHOTS", REPO / "build" / "site-screenshots"))
LECTURES = sorted(p.name for p in (REPO / "lectures").glob("*.ipynb"))
LABS = sorted(p.parent.name for p in (REPO / "labs").glob("lab*/lab*.ipynb"))
BENCHMARKS = sorted(p.stem for p in (REPO / "benchmarks").glob("*.md"))


@pytest.fixture(scope="session")
def site(tmp_path_factory) -> Path:
    """The site, built once per test run from the lectures the notebook tests executed."""
    def build(folder: Path) -> dict:
        from rlcourse.site import build as build_site

        executed = {name: executed_notebook(tmp_path_factory, f"lectures/{name}")[0]
                    for name in LECTURES}
        return {"site": str(build_site(REPO, folder / "site", executed=executed))}

    return Path(shared_once(tmp_path_factory, "site", build)["site"])


def pages(site: Path) -> list[Path]:
    """Every HTML page a reader can reach, but Sphinx's generated index and search pages."""
    skip = {"genindex.html", "search.html"}
    return sorted(p for p in site.rglob("*.html")
                  if not p.relative_to(site).parts[0].startswith("_") and p.name not in skip)


class Links(HTMLParser):
    """The ids of a page and the targets of its links and images."""

    def __init__(self):
        super().__init__()
        self.ids: set[str] = set()
        self.targets: list[str] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if attrs.get("id"):
            self.ids.add(attrs["id"])
        for name in ("href", "src"):
            if attrs.get(name) and tag in ("a", "img", "link", "script", "video", "source"):
                self.targets.append(attrs[name])


@functools.cache
def parsed(path: Path) -> Links:
    links = Links()
    links.feed(path.read_text(encoding="utf-8"))
    return links


@pytest.mark.slow
def test_the_site_has_every_lecture_lab_benchmark_and_guide(site):
    expected = ["index.html", "labs.html", "benchmarks.html", "guides.html", "students.html",
                "instructors.html", "docs/adding-a-lab.html", "search.html"]
    expected += [f"lectures/{Path(n).stem}.html" for n in LECTURES]
    expected += [f"labs/{lab}/{lab}.html" for lab in LABS]
    expected += [f"benchmarks/{name}.html" for name in BENCHMARKS]
    missing = [name for name in expected if not (site / name).is_file()]
    assert not missing, f"pages missing from the site: {missing}"
    assert len(LECTURES) == 8 and len(LABS) == 8, (LECTURES, LABS)
    home = (site / "index.html").read_text(encoding="utf-8")
    for name in LECTURES:          # the course map links every lecture
        assert f'href="lectures/{Path(name).stem}.html' in home, name


@pytest.mark.slow
def test_no_solution_or_hidden_test_is_published(site):
    text = {p: html.unescape(re.sub(r"<[^>]+>", "", p.read_text(encoding="utf-8")))
            for p in site.rglob("*.html")}
    sources = "".join(p.read_text(encoding="utf-8", errors="replace")
                      for p in (site / "_sources").rglob("*") if p.is_file())
    solution_lines = set()
    for lab in LABS:
        for cell in load_notebook(REPO / "solutions" / lab / f"{lab}.ipynb")["cells"]:
            source = "".join(cell["source"])
            for block in re.findall(r"### BEGIN SOLUTION\n(.*?)### END SOLUTION", source, re.S):
                solution_lines |= {line.strip() for line in block.splitlines()
                                   if len(line.strip()) > 40 and not line.strip().startswith("#")}
    assert len(solution_lines) > 100, len(solution_lines)
    for page, body in text.items():       # (the guides show the markers, as documentation)
        if page.relative_to(site).parts[0] in ("labs", "lectures"):
            assert "BEGIN SOLUTION" not in body and "BEGIN HIDDEN TESTS" not in body, page
    found = sorted(line for line in solution_lines
                   if any(line in body for body in text.values()) or line in sources)
    # A line a lab gives students verbatim (validation, signatures) is in both; only lines that
    # the released labs do not contain would be a leak.
    released = "".join(json_text(REPO / "labs" / lab / f"{lab}.ipynb") for lab in LABS)
    lectures = "".join(json_text(REPO / "lectures" / name) for name in LECTURES)
    leaked = [line for line in found if line not in released and line not in lectures]
    assert not leaked, f"solution code on the site: {leaked[:5]}"


def json_text(path: Path) -> str:
    return "\n".join("".join(c["source"]) for c in load_notebook(path)["cells"])


@pytest.mark.slow
def test_every_link_inside_the_site_leads_somewhere(site):
    broken, checked = [], 0
    for page in [*pages(site), site / "search.html", site / "genindex.html"]:
        for target in parsed(page).targets:
            parts = urlsplit(target)
            if parts.scheme or parts.netloc:
                continue           # a link out of the site (data: URIs included) is not ours
            checked += 1
            path = (page.parent / unquote(parts.path)).resolve() if parts.path else page
            if path.is_dir():
                path = path / "index.html"
            if not path.is_file():
                broken.append(f"{page.relative_to(site)}: {target} (no such file)")
            elif parts.fragment and path.suffix == ".html" \
                    and unquote(parts.fragment) not in parsed(path).ids:
                broken.append(f"{page.relative_to(site)}: {target} (no such anchor)")
    assert checked > 500, f"only {checked} links checked"
    assert not broken, "\n".join(broken[:30])


# ---------------------------------------------------------------------------------------------
# In a browser
# ---------------------------------------------------------------------------------------------

PAGE_REPORT = """(async () => {
  if (window.MathJax && MathJax.startup) { await MathJax.startup.promise; }
  for (const img of document.images) { img.loading = "eager"; }
  await Promise.all([...document.images].map(img => img.complete ? null :
    new Promise(done => { img.onload = img.onerror = done; })));
  const videos = [];
  for (const v of document.querySelectorAll("video")) {
    if (v.readyState < 1) {
      await new Promise(done => { v.onloadedmetadata = v.onerror = done;
                                  setTimeout(done, 10000); });
    }
    v.muted = true;
    let error = null;
    try { await v.play(); } catch (e) { error = String(e); }
    await new Promise(done => setTimeout(done, 400));
    videos.push({duration: v.duration, time: v.currentTime, error: error,
                 code: v.error ? v.error.code : null});
    v.pause();
  }
  const prose = document.body.cloneNode(true);
  for (const el of prose.querySelectorAll("pre, code, script, style, mjx-container, textarea")) {
    el.remove();
  }
  return {
    maths: document.querySelectorAll("mjx-container").length,
    maths_errors: document.querySelectorAll("mjx-merror").length,
    images: [...document.images].map(img => ({src: img.getAttribute("src").slice(0, 80),
                                              width: img.naturalWidth,
                                              alt: (img.getAttribute("alt") || "").trim()})),
    videos: videos,
    prose: prose.innerText,
  };
})()"""


def page_problems(browser, url: str, base: str, needs_maths: bool,
                  screenshot: Path | None = None) -> list[str]:
    """What is wrong with one page as a reader's browser shows it, offline but for ``base``."""
    page = browser.open(url, width=1280, height=1000, only=base)
    try:
        report = page.evaluate(PAGE_REPORT)
        page.settle(0.5)
        if screenshot is not None:
            page.screenshot(screenshot, full_page=False)
        problems = [f"console error: {e}" for e in page.console_errors]
        problems += [f"failed request: {e}" for e in page.failed_requests]
        problems += [f"request outside the site: {u}" for u in page.blocked]
    finally:
        page.close()
    if needs_maths and report["maths"] == 0:
        problems.append("the page has maths but MathJax rendered none of it")
    if report["maths_errors"]:
        problems.append(f"{report['maths_errors']} formulas MathJax could not typeset")
    for raw in ("$$", "\\frac", "\\begin{", "\\mathbb"):
        if raw in report["prose"]:
            at = report["prose"].index(raw)
            context = report["prose"][max(0, at - 40):at + 40]
            problems.append(f"raw maths in the text: ...{context}...")
    problems += [f"image without a width: {img['src']}" for img in report["images"]
                 if not img["width"]]
    # A figure says what it shows to a reader who can't see it (a code cell's figure takes its
    # alt text from the cell's metadata, {"mystnb": {"image": {"alt": ...}}}).
    problems += [f"image without alt text: {img['src']}" for img in report["images"]
                 if not img["alt"]]
    for i, video in enumerate(report["videos"]):
        if not (video["duration"] or 0) > 0 or video["error"] or video["code"] \
                or not video["time"] > 0:
            problems.append(f"video {i} does not play: {video}")
    return problems


@pytest.fixture(scope="module")
def served(site):
    """The site on a local HTTP server, as GitHub Pages would serve it."""
    handler = functools.partial(QuietHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


class QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass




@pytest.mark.slow
def test_every_page_reads_in_a_browser_offline(site, served):
    from tests.browser import Browser

    if SCREENSHOTS.exists():
        shutil.rmtree(SCREENSHOTS)
    SCREENSHOTS.mkdir(parents=True)
    counts = {"pages": 0, "maths": 0, "videos": 0}
    problems = []
    with Browser() as browser:
        for page in pages(site):
            name = page.relative_to(site).as_posix()
            shot = SCREENSHOTS / (name.replace("/", "__").removesuffix(".html") + ".png")
            text = page.read_text(encoding="utf-8")
            needs_maths = "\\(" in text or "\\[" in text
            found = page_problems(browser, served + name, served, needs_maths, shot)
            problems += [f"{name}: {p}" for p in found]
            counts["pages"] += 1
            counts["videos"] += text.count("<video")
    assert counts["pages"] >= 8 + 8 + len(BENCHMARKS) + 6, counts
    assert counts["videos"] >= 4, f"the lectures' videos are missing from the site: {counts}"
    assert not problems, "\n".join(problems[:40])


@pytest.mark.slow
def test_search_finds_lectures_offline(site, served):
    from tests.browser import Browser

    with Browser() as browser:
        page = browser.open(served + "search.html?q=bellman", width=1280, height=1000,
                            only=served)
        try:
            hits = page.evaluate("""new Promise(done => {
              const start = Date.now();
              const poll = () => {
                const items = document.querySelectorAll("#search-results li, ul.search li");
                if (items.length || Date.now() - start > 30000) {
                  done([...items].map(li => li.querySelector("a").getAttribute("href")));
                } else { setTimeout(poll, 200); }
              };
              poll();
            })""")
            page.settle(1.0)
            errors = page.console_errors + page.failed_requests + page.blocked
        finally:
            page.close()
    assert any("05_bellman" in h for h in hits), hits
    assert not errors, errors


@pytest.mark.slow
def test_a_raw_formula_or_a_broken_image_fails_the_page_check(site, served, tmp_path):
    # The check itself must catch what it is for: a copy of lecture 05's page with a formula
    # MathJax can't see (the site's delimiters are \( and \[, so $$ stays raw) and an image
    # that is not there.
    from tests.browser import Browser

    page = site / "lectures" / "05_bellman.html"
    broken = page.with_name("05_bellman_broken.html")
    text = page.read_text(encoding="utf-8")
    marker = '<main id="main-content"' if '<main id="main-content"' in text else "<body"
    at = text.index(">", text.index(marker)) + 1
    broken.write_text(text[:at] + '<p>$$\\frac{a}{b}$$</p><img src="nowhere.png" alt="gone">'
                      + text[at:], encoding="utf-8")
    try:
        with Browser() as browser:
            found = page_problems(browser, served + "lectures/05_bellman_broken.html", served,
                                  True)
    finally:
        broken.unlink()
    assert any("raw maths" in p for p in found), found
    assert any("nowhere.png" in p for p in found), found


def test_the_site_builds_with_make_and_deploys_from_its_workflow():
    makefile = (REPO / "Makefile").read_text()
    assert re.search(r"^site: .*## ", makefile, re.M), "make site is missing"
    assert "-m rlcourse.site" in makefile
    workflow = (REPO / ".github" / "workflows" / "pages.yml").read_text()
    import yaml

    spec = yaml.safe_load(workflow)
    steps = [step for job in spec["jobs"].values() for step in job.get("steps", [])]
    runs = " ".join(step.get("run", "") for step in steps)
    assert "make site" in runs, runs
    uses = [step.get("uses", "") for step in steps]
    assert any(u.startswith("actions/upload-pages-artifact") for u in uses), uses
    assert any(u.startswith("actions/deploy-pages") for u in uses), uses
    upload = next(s for s in steps if s.get("uses", "").startswith("actions/upload-pages"))
    assert upload["with"]["path"] == "build/site", upload
