"""The documentation site builds with warnings as errors, and what it promises is there.

One build (``sphinx-build -W --keep-going -b html docs OUT``, in its own process) executes every notebook of
``notebooks/`` (``POPOCP_DOCS_EXECUTE=force``; a notebook that raises fails the build): this is the test that
the notebooks run. The checks then read the HTML: every public name has a page; every internal link and its
anchor resolve; every notebook that draws has its figures on its page; the results pages carry the numbers of
the committed benchmark files.
"""

from __future__ import annotations

import html
import json
import os
import re
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import nbformat
import pytest

import popocp

from .conftest import ROOT

# one worker builds the site once for every test here (pytest-xdist, --dist loadgroup)
pytestmark = pytest.mark.xdist_group("docs")

DOCS = ROOT / "docs"
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
DRAWS = re.compile(r"\.plot\w*\(|plt\.|\.animate\(|\.imshow\(|\.heatmap\(")


class Page(HTMLParser):
    """The ids, links and images of one HTML file."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.ids: set[str] = set()
        self.links: list[str] = []
        self.images: list[str] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if attrs.get("id"):
            self.ids.add(attrs["id"])
        if tag == "a" and attrs.get("name"):
            self.ids.add(attrs["name"])
        if tag in ("a", "link") and attrs.get("href") is not None:
            self.links.append(attrs["href"])
        if tag == "img" and attrs.get("src"):
            self.images.append(attrs["src"])


def parse(path: Path) -> Page:
    page = Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("docs") / "html"
    env = {**os.environ, "POPOCP_DOCS_EXECUTE": "force", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    command = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", str(DOCS), str(out)]
    start = time.perf_counter()
    build = subprocess.run(command, env=env, cwd=ROOT, capture_output=True, text=True, timeout=3600, check=False)
    elapsed = time.perf_counter() - start
    assert build.returncode == 0, (
        f"sphinx-build failed after {elapsed:.0f} s:\n{build.stdout[-6000:]}\n{build.stderr[-20000:]}"
    )
    print(f"docs built in {elapsed:.0f} s")
    return out


@pytest.fixture(scope="module")
def pages(site) -> dict[Path, Page]:
    return {path: parse(path) for path in site.rglob("*.html")}


def test_every_public_name_has_a_page(site):
    missing = []
    for name in popocp.__all__:
        if name == "__version__":
            continue
        page = site / "generated" / f"popocp.{name}.html"
        if not page.exists() or f"popocp.{name}" not in parse(page).ids:
            missing.append(name)
    assert not missing, f"no API page (or no entry on it) for {missing}"
    # a class's page documents its methods too
    assert {"popocp.Result.plot", "popocp.Result.save", "popocp.Result.load"} <= parse(
        site / "generated" / "popocp.Result.html"
    ).ids
    api = parse(site / "api.html")
    linked = {Path(urlsplit(link).path).name for link in api.links}
    assert {f"popocp.{n}.html" for n in popocp.__all__ if n != "__version__"} <= linked


def internal(link: str) -> bool:
    parts = urlsplit(link)
    return not parts.scheme and not parts.netloc and not link.startswith("//")


def test_every_internal_link_resolves(site, pages):
    broken = []
    for path, page in pages.items():
        if "_static" in path.relative_to(site).parts:  # the theme's own template fragments
            continue
        for link in page.links + page.images:
            if not internal(link) or link.startswith("data:"):
                continue
            parts = urlsplit(link)
            target = (path.parent / unquote(parts.path)).resolve() if parts.path else path
            if target.is_dir():
                target = target / "index.html"
            if not target.exists():
                broken.append(f"{path.relative_to(site)}: {link} (no file)")
                continue
            if parts.fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else parse(target).ids
                if unquote(parts.fragment) not in ids:
                    broken.append(f"{path.relative_to(site)}: {link} (no anchor)")
    assert not broken, "\n".join(broken[:50])


def test_the_site_has_its_pages(site):
    for page in [
        "index",
        "getting-started",
        "theory",
        "notebooks",
        "api",
        "platoon",
        "results/paper",
        "results/convergence",
        "results/benchmarks",
        "guide/spec",
        "guide/methods",
        "guide/checking",
        "guide/robots",
        "guide/closed-loop",
        "guide/beyond",
        "guide/objectives",
        "guide/sweeps",
        "guide/cli",
    ]:
        assert (site / f"{page}.html").exists(), page


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_a_rendered_notebook_has_its_figures(site, path):
    notebook = nbformat.read(path, as_version=4)
    rendered = site / "notebooks" / f"{path.stem}.html"
    assert rendered.exists()
    page = parse(rendered)
    draws = any(DRAWS.search(cell.source) for cell in notebook.cells if cell.cell_type == "code")
    figures = [
        src for src in page.images if src.startswith("data:image/png") or (src.endswith(".png") and "_images/" in src)
    ]
    if draws:
        assert figures, f"{path.name} draws, but its page has no PNG figure"
        for src in figures:
            if not src.startswith("data:"):
                assert (rendered.parent / unquote(src)).stat().st_size > 1000


def test_the_results_pages_carry_the_committed_numbers(site):
    results = json.loads((ROOT / "benchmarks" / "results.json").read_text())
    paper, convergence, benchmarks = (
        html.unescape((site / "results" / f"{name}.html").read_text(encoding="utf-8"))
        for name in ("paper", "convergence", "benchmarks")
    )
    richardson = f"{results['richardson_J']:.6f}"
    assert richardson in paper and richardson in convergence
    for row in results["rows"]:
        if row["case"].startswith("paper,"):
            assert f"{row['J_fine']:.6f}" in paper and f"{row['J_eps']:.6f}" in paper
            assert row["commit"] in paper
        if row["case"].startswith("scaling,"):
            assert f"{row['J_eps']:.6f}" in convergence
        if row.get("J_eps") is not None:
            assert f"{row['J_eps']:.6f}" in benchmarks, row["case"]
    assert results["machine"]["cpu"] in benchmarks
    closed = json.loads((ROOT / "benchmarks" / "closed_loop.json").read_text())
    for row in closed["rows"]:
        assert f"{row['closed_loop']['J_mean']:.4f}" in benchmarks
    beyond = json.loads((ROOT / "benchmarks" / "beyond.json").read_text())
    assert all(f"{row['J_fine']:.5f}" in benchmarks for row in beyond["diffusion"] + beyond["zones"] + beyond["walls"])
    shaping = json.loads((ROOT / "benchmarks" / "shaping.json").read_text())
    assert all(f"{s['optimum']['relative_l2']:.3f}" in benchmarks for s in shaping["specs"].values())
    sweep = ROOT / "benchmarks" / "sweep.json"
    if sweep.exists():
        study = json.loads(sweep.read_text())
        assert all(f"{row['speedup']:.2f}×" in benchmarks for row in study["speedup"])
        assert all(f"{100 * row['median_per_case_overhead']:.1f}%" in benchmarks for row in study["overhead"])


def test_the_platoon_page_keeps_its_tables(site):
    page = (site / "platoon.html").read_text(encoding="utf-8")
    assert "platoon_conflict" in page and "<table" in page


def test_getting_started_shows_the_readme_commands():
    from .test_readme import readme_commands

    page = (DOCS / "getting-started.md").read_text()
    assert all(command in page for command in readme_commands())
