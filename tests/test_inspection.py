"""`trustloc inspect`: the site of the tiny run, looked at in a real browser (Debian's
chromium driven by playwright; skipped where either is missing, as on a user's clone)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def site(tiny_run, tiny_model, tmp_path_factory) -> Path:
    from pipeline.cli import main

    out = tmp_path_factory.mktemp("site")
    assert main(["-q", "inspect", str(tiny_run), "--out", str(out), "--model",
                 str(tiny_model)]) == 0
    return out


def _browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed (`make test` installs it)")
    return sync_api.sync_playwright()


def _open(browser, url: str):
    """A page at `url`, with every console error and uncaught exception collected."""
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    page.errors = []
    page.on("console", lambda m: page.errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    page.goto(url)
    return page


def _broken_images(page) -> list[str]:
    return page.evaluate("Array.from(document.images).filter(i => !i.complete || "
                         "i.naturalWidth === 0).map(i => i.src)")


def test_the_site_in_a_browser(site, tiny_run, tmp_path):
    """Every query listed; a row's link opens its page; sorting by γ reorders the rows; no
    broken image, no console error; screenshots of the index and a query page."""
    from pipeline.runs import open_run

    names = sorted(open_run(tiny_run)[0].query_names())
    with _browser() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        index = _open(browser, (site / "index.html").as_uri())
        links = index.locator("a.query-link")
        assert sorted(links.all_text_contents()) == names
        assert not _broken_images(index)
        assert index.locator("img[src='pr_final.png']").count() == 1

        def gammas() -> list[float]:
            return [float(v) for v in index.locator("#queries tbody td.gamma").evaluate_all(
                "cells => cells.map(c => c.dataset.value)")]

        before = gammas()
        index.click("th:has-text('γ')")
        ascending = gammas()
        assert ascending == sorted(before) and ascending != before
        index.click("th:has-text('γ')")
        assert gammas() == sorted(before, reverse=True)
        index.select_option("#filter", "accepted")
        shown = index.locator("#queries tbody tr:visible")
        assert shown.count() == sum(1 for r in _records(site) if r == "accepted")
        index.select_option("#filter", "all")
        index.screenshot(path=str(tmp_path / "index.png"), full_page=True)
        first = links.first
        name = first.text_content()
        first.click()
        index.wait_for_load_state()
        assert index.text_content("#query-name") == name
        assert "γ0" in index.text_content("#reason")
        assert not _broken_images(index)
        index.screenshot(path=str(tmp_path / "query.png"))
        assert not index.errors
        browser.close()
    assert (tmp_path / "index.png").stat().st_size > 0 and (tmp_path / "query.png").is_file()


def _records(site: Path) -> list[str]:
    """The gate column of the index as written (accepted/rejected per row)."""
    import re

    text = (site / "index.html").read_text(encoding="utf-8")
    return re.findall(r'<span class="(accepted|rejected)">', text)


def test_pages_hold_what_the_run_says(site, tiny_run, tiny_model):
    """Each query's page shows its ten candidates; the chosen one is γ's largest and the
    verdict follows γ0; images are at most 640 px wide."""
    from confidence.model import load_model
    from confidence.table import gamma_of
    from pipeline.runs import run_table

    dataset, table = run_table(tiny_run)
    gamma = gamma_of(load_model(tiny_model), table)
    names = sorted(dataset.query_names())
    index = (site / "index.html").read_text(encoding="utf-8")
    for i, name in enumerate(names):
        page = (site / "q" / f"{i:04d}.html").read_text(encoding="utf-8")
        assert f'<h1 id="query-name">{name}</h1>' in page and f'href="q/{i:04d}.html"' in index
        rows = np.nonzero(table.query == name)[0]
        assert page.count('<h2 id="c') == len(rows)
        best = rows[np.argmax(np.where(table.valid[rows], gamma[rows], -1))]
        assert f"rank {int(table.rank[best])} has the largest γ ({gamma[best]:.3f})" in page
        assert ("; accepted:" in page) == bool(gamma[best] >= 0.5)
    widths = [cv2.imread(str(p)).shape[1] for p in (site / "img").rglob("*.jpg")]
    assert widths and max(widths) <= 640


def test_names_from_the_dataset_are_escaped(tiny_run, tmp_path):
    """A query named `<b>&"x'.png` is text on its pages, never markup."""
    from pipeline import inspection
    from pipeline.runs import candidate_table, open_run, read_run_candidates

    dataset, _ = open_run(tiny_run)
    names = sorted(dataset.query_names())[:2]
    candidates = read_run_candidates(tiny_run, names)
    views = inspection._query_views(dataset, candidate_table(dataset, candidates),
                                    candidates, None, None)
    inspection._write_all_images(tmp_path, dataset, views, candidates, None)
    odd = "<b>&\"x'.png"
    views[0] = dataclasses.replace(views[0], name=odd)
    inspection._write_pages(tmp_path, tiny_run, views, inspection._summary(views, None, None),
                            None)
    for path in (tmp_path / "index.html", tmp_path / views[0].page):
        text = path.read_text(encoding="utf-8")
        assert odd not in text and "&lt;b&gt;&amp;&#34;x&#39;.png" in text
    with _browser() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = _open(browser, (tmp_path / views[0].page).as_uri())
        assert page.text_content("#query-name") == odd
        assert page.locator("#query-name b").count() == 0
        assert not _broken_images(page) and not page.errors
        browser.close()


@pytest.mark.slow
def test_pv_images_and_a_subset(tiny_run, tmp_path):
    """`--pv --limit 2`: two pages, each candidate with a pose has its render and PV error
    map; `--queries` names one query; an unknown name is a data error naming it."""
    from pipeline.cli import main

    assert main(["-q", "inspect", str(tiny_run), "--out", str(tmp_path / "a"), "--pv",
                 "--limit", "2"]) == 0
    pages = sorted((tmp_path / "a" / "q").glob("*.html"))
    assert len(pages) == 2
    renders = list((tmp_path / "a" / "img").rglob("*_render.jpg"))
    errors = list((tmp_path / "a" / "img").rglob("*_pv_error.png"))
    assert renders and len(renders) == len(errors)
    render = cv2.imread(str(renders[0]))
    assert render.std() > 5  # a view of the building, not a blank image
    from pipeline.runs import open_run

    name = sorted(open_run(tiny_run)[0].query_names())[3]
    assert main(["-q", "inspect", str(tiny_run), "--out", str(tmp_path / "b"), "--queries",
                 name]) == 0
    assert len(list((tmp_path / "b" / "q").glob("*.html"))) == 1
    assert main(["-q", "inspect", str(tiny_run), "--out", str(tmp_path / "c"), "--queries",
                 "nope.jpg"]) == 1


def test_a_site_takes_the_pv_images_a_run_kept_and_renders_nothing(tiny_building, tiny_run,
                                                                    tmp_path, monkeypatch):
    """`localize --pv --pv-images` (in two worker processes) keeps DensePV's images; the
    site of that run renders none of them and writes the same bytes as the site of a run
    verified without them, which renders each; a kept image of a candidate whose pose is
    not the one verified is not served."""
    from pipeline.cli import main
    from pipeline.runs import open_run, read_run_candidates
    from verification import densepv
    from verification.verify import PV_FILE, read_images

    renders = []
    real = densepv.DensePV.score_all
    monkeypatch.setattr(densepv.DensePV, "score_all", lambda self, query, camera, items: (
        renders.append(items := list(items)) or real(self, query, camera, items)))
    runs = {}
    for kept in (True, False):
        run = runs[kept] = shutil.copytree(tiny_run, tmp_path / f"run-{kept}")
        assert main(["-q", "localize", str(tiny_building), "--out", str(run), "--pv",
                     "--jobs", "2"] + ["--pv-images"] * kept) == 0
    sites = {}
    for kept, run in runs.items():
        renders.clear()
        sites[kept] = tmp_path / f"site-{kept}"
        assert main(["-q", "inspect", str(run), "--out", str(sites[kept]), "--pv",
                     "--limit", "3"]) == 0
        assert (sum(map(len, renders)) == 0) == kept
    images = sorted(p.relative_to(sites[True]) for p in sites[True].rglob("img/*/*"))
    assert len([p for p in images if p.name.endswith("_render.jpg")]) >= 3
    assert [p.relative_to(sites[False]) for p in sorted(sites[False].rglob("img/*/*"))] == images
    for path in images:
        assert (sites[True] / path).read_bytes() == (sites[False] / path).read_bytes(), path
    name = open_run(runs[True])[0].query_names()[0]
    cands = [c for c in read_run_candidates(runs[True], [name])[name] if c.pose is not None]
    moved = [dataclasses.replace(cands[0], pose=dataclasses.replace(
        cands[0].pose, t=cands[0].pose.t + 0.1))] + cands[1:]
    served = read_images(runs[True] / PV_FILE, name, moved, "default")
    assert sorted(served) == sorted(c.rank for c in cands[1:])
    assert read_images(runs[False] / PV_FILE, name, cands, "default") == {}


def test_the_benchmark_keeps_the_pv_images_of_the_queries_its_site_shows(tiny_building,
                                                                          tiny_model):
    """Those the default training split holds out, as the trained model says."""
    from confidence.model import load_model
    from confidence.table import model_held_out
    from pipeline import benchmark
    from pipeline.datasets import load_dataset

    names = load_dataset(tiny_building).query_names()
    kept = benchmark._held_out(tiny_building, None)
    assert kept and len(kept) < len(names)
    assert kept == sorted(model_held_out(load_model(tiny_model), names))


@settings(max_examples=40, deadline=None)
@given(width=st.integers(8, 700), height=st.integers(8, 500), colour=st.booleans(),
       seed=st.integers(0, 2**31), count=st.integers(0, 60))
def test_a_coverage_image_darkens_exactly_the_pixels_the_map_leaves_uncovered(
        width, height, colour, seed, count):
    """Against the plain definition: the image at 320 px wide, a quarter of its brightness
    (floor) where the coverage map, resized by nearest neighbour, is 0."""
    from confidence.coverage import coverage_map
    from pipeline.inspection import _resized, coverage_image

    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (height, width, 3) if colour else (height, width), np.uint8)
    points = rng.uniform([-5, -5], [width + 5, height + 5], (count, 2))
    expected = _resized(image, 320).copy()
    covered = coverage_map(points, width, height).astype(np.uint8)
    mask = cv2.resize(covered, (expected.shape[1], expected.shape[0]),
                      interpolation=cv2.INTER_NEAREST)
    expected[mask == 0] //= 4
    shown = coverage_image(image, points)
    assert shown.dtype == np.uint8 and np.array_equal(shown, expected)
    assert not np.shares_memory(shown, image)


def test_report_html_reads_the_reports_markdown_and_escapes_it(tmp_path):
    from pipeline import report_html

    markdown = ("# run `<x>`\n\nsome **bold** & <script>alert(1)</script>\n\n"
                "| a | b |\n| --- | --- |\n| 1 | <i>2</i> |\n\n- one\n- `two`\n")
    kinds = [b["kind"] for b in report_html.blocks(markdown)]
    assert kinds == ["heading", "paragraph", "table", "list"]
    (tmp_path / "eval").mkdir()
    page = report_html.write(tmp_path, markdown, "t").read_text(encoding="utf-8")
    assert "<script>" not in page and "&lt;script&gt;" in page
    assert "<code>&lt;x&gt;</code>" in page and "<strong>bold</strong>" in page
    assert "<td>&lt;i&gt;2&lt;/i&gt;</td>" in page and "<li><code>two</code></li>" in page
