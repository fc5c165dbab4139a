"""The rendered report in headless Chromium: no console errors, no broken images, no
network requests other than local files, and the stylesheet applied (a failing metric
is computed red).  Negative tests prove the checker catches a missing or undecodable PNG,
a console error, an alert() and a non-local request."""

from __future__ import annotations

import shutil

import pytest

from capture_pipeline.report.html import render_single, render_site, slug
from tests.capture_pipeline.report.cdp import Browser, find_chromium

pytestmark = pytest.mark.browser

RED = "rgb(192, 22, 27)"  # --bad in style.css


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    exe = find_chromium()
    if exe is None:
        pytest.skip("headless Chromium not found (looked for $CHROMIUM, chromium, chromium-browser, "
                    "google-chrome); install the Debian package 'chromium'")
    pytest.importorskip("tornado.websocket", reason="tornado (from dask.distributed) drives DevTools")
    b = Browser(exe, tmp_path_factory.mktemp("chromium") / "profile")
    yield b
    b.close()


def test_index_and_pages_load_cleanly(browser, site, tmp_path):
    render_site(site, tmp_path)
    pages = {
        "index": tmp_path / "index.html",
        "calibrate": tmp_path / "rig" / slug("lightstage-A") / "calibrate.html",
        "odd": tmp_path / "subject" / slug(site.pages[-1].owner) / "ingest.html",
        "failed": tmp_path / "subject" / slug("S01") / "texture.html",
    }
    for name, path in pages.items():
        r = browser.check(path.as_uri())
        assert r["problems"] == [], (name, r["problems"])
        assert all(u.startswith("file://") for u in r["requests"]), (name, r["requests"])
        assert any(u.endswith("/style.css") for u in r["requests"]), name
        if name in ("index", "calibrate"):  # the pages with a failing metric
            assert r["probe"]["bad_colour"] == RED, name  # CSS loaded and applied
    # the index grid is coloured by status (values of style.css :root)
    cells = browser.check(pages["index"].as_uri())["probe"]["cells"]
    assert cells == {"done": ["rgb(216, 240, 220)", "rgb(46, 139, 70)"],
                     "stale": ["rgb(251, 239, 201)", "rgb(184, 134, 11)"],
                     "missing": ["rgb(233, 236, 239)", "rgb(138, 147, 156)"],
                     "failed": ["rgb(248, 215, 218)", "rgb(179, 38, 30)"]}
    r = browser.check(pages["calibrate"].as_uri())
    assert r["probe"]["images"] == 2 and r["probe"]["broken"] == []
    assert r["probe"]["title"].startswith("calibrate")


def test_standalone_page_loads_cleanly(browser, site, tmp_path):
    index = render_single(site.pages[0], tmp_path / "report")
    r = browser.check(index.as_uri())
    assert r["problems"] == [] and r["probe"]["images"] == 2


def test_missing_png_is_caught(browser, site, tmp_path):
    render_site(site, tmp_path)
    page = tmp_path / "rig" / slug("lightstage-A") / "calibrate.html"
    (page.parent / "calibrate" / "reprojection.png").unlink()
    r = browser.check(page.as_uri())
    assert "broken image: calibrate/reprojection.png" in r["problems"]
    assert any("ERR_FILE_NOT_FOUND" in p for p in r["problems"] if p.startswith("log error"))


def test_undecodable_png_is_caught(browser, site, tmp_path):
    render_site(site, tmp_path)
    page = tmp_path / "rig" / slug("lightstage-A") / "calibrate.html"
    png = page.parent / "calibrate" / "reprojection.png"
    png.write_bytes(png.read_bytes()[:40])  # truncated: the file exists but does not decode
    r = browser.check(page.as_uri())
    assert "broken image: calibrate/reprojection.png" in r["problems"]


def test_console_error_and_external_request_are_caught(browser, site, tmp_path):
    render_site(site, tmp_path)
    page = tmp_path / "rig" / slug("lightstage-A") / "calibrate.html"
    bad = page.with_name("bad.html")
    shutil.copy(page, bad)
    html = bad.read_text("utf-8").replace(
        "</body>", '<script>console.error("boom")</script><script>alert("x")</script>'
                   '<img src="http://127.0.0.1:9/x.png"></body>')  # port 9: refused at once
    bad.write_text(html, "utf-8")
    r = browser.check(bad.as_uri())
    assert "console.error: boom" in r["problems"]
    assert "javascript dialog (alert): x" in r["problems"]  # what unescaped ids would do
    assert "non-local request: http://127.0.0.1:9/x.png" in r["problems"]
