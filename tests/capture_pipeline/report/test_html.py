"""The static HTML report: files, marks, escaping, determinism, links, formatting."""

from __future__ import annotations

import dataclasses
import json
import random
import time
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

from capture_pipeline.report.html import (
    MAX_TABLE_ROWS,
    Page,
    Site,
    fmt,
    fmt_size,
    page_files,
    render_single,
    render_site,
    slug,
)
from tests.capture_pipeline.report.conftest import ODD_ID, RIG_ARTIFACT, SCRIPT_LABEL, Elements, build_site


def tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def page_of(out: Path, level: str, owner: str, stage: str) -> str:
    return (out / level / slug(owner) / f"{slug(stage)}.html").read_text("utf-8")


def local_refs(html_file: Path) -> list[tuple[str, str]]:
    """(attribute, url) of every src/href in a page."""
    doc = Elements(html_file.read_text("utf-8"))
    refs = []
    for tag, attrs, _ in doc.items:
        for key in ("src", "href"):
            if key in attrs and not (tag == "link" and attrs.get("rel") == "icon"):
                refs.append((f"{tag}.{key}", attrs[key]))
    return refs


def assert_refs_resolve(root: Path) -> int:
    """Every src/href of every page names an existing file under ``root``; returns the count."""
    n = 0
    for html_file in sorted(root.rglob("*.html")):
        for what, url in local_refs(html_file):
            parts = urlsplit(url)
            assert not parts.scheme and not parts.netloc, f"{html_file}: {what} {url!r} is not relative"
            target = (html_file.parent / unquote(parts.path)).resolve()
            assert target.is_file(), f"{html_file}: {what} {url!r} does not exist"
            assert root.resolve() in target.parents, f"{html_file}: {what} {url!r} leaves the report"
            n += 1
    return n


def test_writes_exactly_the_expected_files(site, tmp_path):
    index = render_site(site, tmp_path)
    assert index == tmp_path / "index.html"
    written = set(tree(tmp_path))
    assert written == set(page_files(site))
    # one page per (level, owner, stage), two figures for calibrate, one for the odd id
    assert len([f for f in written if f.endswith(".html")]) == 1 + len(site.pages)
    assert len([f for f in written if f.endswith(".png")]) == 3
    assert "rig/lightstage-A/calibrate.html" not in written  # upper case is slugged
    assert f"rig/{slug('lightstage-A')}/calibrate/reprojection.png" in written
    # figure bytes are the stage's PNG bytes, untouched
    fig = site.pages[0].figures["reprojection"]["data"]
    assert (tmp_path / "rig" / slug("lightstage-A") / "calibrate" / "reprojection.png").read_bytes() == fig


def test_failing_metric_marked_red_passing_green(site, tmp_path):
    render_site(site, tmp_path)
    doc = Elements(page_of(tmp_path, "rig", "lightstage-A", "calibrate"))
    bad = [t for _, _, t in doc.find("td", {"metric", "bad"})]
    ok = [t for _, _, t in doc.find("td", {"metric", "ok"})]
    na = [t for _, _, t in doc.find("td", {"metric", "na"})]
    assert bad == ["4.2"]          # delta_e 4.2 > 3.0
    assert ok == ["0.3123"]        # rms 0.31234 <= 0.5, 4 significant digits
    assert na == ["24", "true"]    # no threshold: neither mark
    assert [t for _, _, t in doc.find("td", {"check", "bad"})] == ["FAIL"]
    assert "1 of 2 thresholds failed" in page_of(tmp_path, "rig", "lightstage-A", "calibrate")

    index = Elements((tmp_path / "index.html").read_text("utf-8"))
    cell_bad = [t for _, _, t in index.find("span", {"metric", "bad"}) if "\u0394E00" in t]
    assert cell_bad == ["4.2 \u0394E00"]
    cells = [a["class"] for _, a, _ in index.find("td", {"cell"})]
    assert sorted(c.split()[1] for c in cells) == sorted(
        ["status-done", "status-done", "status-stale", "status-failed", "status-missing", "status-done",
         # the odd subject has no track/texture/blend pages: blank cells, not "missing"
         "status-none", "status-none", "status-none"])
    # the failed-thresholds table lists exactly the one failure, linking to its page
    rows = [t for _, _, t in index.find("td", {"num", "metric", "bad"})]
    assert rows == ["4.2"]


def test_ok_computed_when_not_given(tmp_path):
    m = {"value": 7, "threshold": 5.0, "compare": "<"}  # no "ok": 7 < 5 fails
    p = Page("subject", "s1", "align", "done", metrics={"x": m, "y": {"value": 3, "threshold": 5.0, "compare": "<"}})
    render_site(Site("t", ["align"], [p]), tmp_path)
    doc = Elements(page_of(tmp_path, "subject", "s1", "align"))
    assert [t for _, _, t in doc.find("td", {"metric", "bad"})] == ["7"]
    assert [t for _, _, t in doc.find("td", {"metric", "ok"})] == ["3"]


def test_escaping(site, tmp_path):
    render_site(site, tmp_path)
    for name, data in tree(tmp_path).items():
        if not name.endswith(".html"):
            continue
        text = data.decode("utf-8")
        assert "<script" not in text, name
        assert "<b>" not in text and "<i>" not in text and "<mm>" not in text, name
        assert not Elements(text).find("script"), name
    odd = page_of(tmp_path, "subject", ODD_ID, "ingest")
    assert "&lt;script&gt;alert(&#34;x&#34;)&lt;/script&gt;" in odd
    doc = Elements(odd)
    # the parsed text is the original string: escaped, not mangled
    assert any(t == SCRIPT_LABEL for _, _, t in doc.find("td"))
    assert any(t == "<v>&" for _, _, t in doc.find("td"))
    index = Elements((tmp_path / "index.html").read_text("utf-8"))
    assert ODD_ID in [t for _, _, t in index.find("th")]
    failed = Elements(page_of(tmp_path, "subject", "S01", "texture"))
    assert [t for _, _, t in failed.find("pre")] == [site.pages[3].error]


def test_odd_ids_stay_inside_the_report(tmp_path):
    ids = ["../../escape", "/abs", "a/b", "a_b", "A_b", "a b", "con", ".hidden", "", "x" * 300, "ü"]
    pages = [Page("subject", i, "ingest", "missing") for i in ids]
    render_site(Site("t", ["ingest"], pages), tmp_path / "out")
    files = [p for p in (tmp_path).rglob("*") if p.is_file()]
    assert all((tmp_path / "out") in p.parents for p in files)
    assert len({slug(i) for i in ids}) == len(ids)
    assert len({slug(i).lower() for i in ids}) == len(ids)  # case-insensitive file systems too
    assert_refs_resolve(tmp_path / "out")


def test_slug():
    for keep in ("s01", "lightstage-a", "cam_00", "v1.2"):
        assert slug(keep) == keep
    for bad in ("S01", "a/b", "..", ".x", "con", "CON.txt", "", "x" * 65, "a b", "é"):
        s = slug(bad)
        assert s != bad and s == slug(bad)
        assert s.replace("-", "").replace("_", "").replace(".", "").isalnum() and s == s.lower()
        assert not s.startswith(".") and len(s) <= 57


def test_output_is_deterministic(site, figures, tmp_path):
    render_site(site, tmp_path / "a")
    shuffled = build_site(figures)
    random.Random(0).shuffle(shuffled.pages)
    render_site(shuffled, tmp_path / "b")
    a, b = tree(tmp_path / "a"), tree(tmp_path / "b")
    assert a == b
    render_site(site, tmp_path / "a")  # rendering again over itself changes nothing
    assert tree(tmp_path / "a") == a
    year = time.strftime("%Y", time.gmtime()).encode()
    assert year not in b"".join(v for k, v in a.items() if not k.endswith(".png"))  # no date stamps


def test_every_link_and_image_resolves(site, tmp_path):
    render_site(site, tmp_path)
    n = assert_refs_resolve(tmp_path)
    assert n > 40
    # and nothing refers to the network
    for name, data in tree(tmp_path).items():
        if name.endswith((".html", ".css")):
            assert b"http://" not in data and b"https://" not in data and b"@import" not in data, name
    # a page whose figure file is missing is caught by this check
    (tmp_path / "rig" / slug("lightstage-A") / "calibrate" / "reprojection.png").unlink()
    with pytest.raises(AssertionError, match="reprojection.png"):
        assert_refs_resolve(tmp_path)


def test_pages_link_back_and_across(site, tmp_path):
    render_site(site, tmp_path)
    track = tmp_path / "subject" / slug("S01") / "track.html"
    refs = dict()
    for what, url in local_refs(track):
        refs.setdefault(url, what)
    assert "../../index.html" in refs
    assert "../../style.css" in refs
    # stage chips of the same subject, in column order
    doc = Elements(track.read_text("utf-8"))
    chips = [t for _, _, t in doc.find(None, {"chip"})]
    assert chips == ["ingest", "track", "texture", "blend"]
    # provenance: inputs produced by pages of this report link there, full id in title
    links = {a["href"]: a["title"] for _, a, _ in doc.find("a") if "title" in a and a["href"].endswith(".html")}
    assert links[f"../../rig/{slug('lightstage-A')}/calibrate.html"] == RIG_ARTIFACT
    codes = [t for _, _, t in doc.find("code")]
    assert RIG_ARTIFACT[:12] in codes and RIG_ARTIFACT not in codes
    # params as pretty JSON
    cal = Elements(page_of(tmp_path, "rig", "lightstage-A", "calibrate"))
    params = [t for _, a, t in cal.find("pre", {"params"})]
    assert json.loads(params[0]) == site.pages[0].provenance["params"]
    assert "\n  " in params[0]
    assert [a["title"] for _, a, _ in cal.find("code") if a.get("title", "").startswith("b3aa")] == ["b3" + "aa" * 32]


def test_provenance_lists_and_missing_inputs(tmp_path):
    p = Page("subject", "s1", "texture", "done", artifact_id="b3" + "11" * 32,
             provenance={"stage": "texture", "version": "3", "params": {"size": 8192},
                         "inputs": {"chunks": ["b3" + "22" * 32, "b3" + "33" * 32], "mask": None},
                         "key": "k" * 64})
    render_site(Site("t", ["texture"], [p]), tmp_path)
    doc = Elements(page_of(tmp_path, "subject", "s1", "texture"))
    items = [t for _, _, t in doc.find("li") if t.startswith(("chunks", "mask"))]
    assert items == ["chunks[0]: b32222222222", "chunks[1]: b33333333333", "mask: \u2014"]
    assert "k" * 64 in [t for _, _, t in doc.find("code")]  # other provenance keys shown in full


def test_tables_cut_and_union_of_columns(site, tmp_path):
    render_site(site, tmp_path)
    ingest = page_of(tmp_path, "subject", "S01", "ingest")
    doc = Elements(ingest)
    assert f"Showing the first {MAX_TABLE_ROWS} of 600 rows" in ingest
    # body rows: the cut table, 2 metrics, 2 member folders (audio/, top level), 3 members
    assert len(doc.find("tr")) - len(doc.find("thead")) == MAX_TABLE_ROWS + 2 + 2 + 3
    cal = Elements(page_of(tmp_path, "rig", "lightstage-A", "calibrate"))
    heads = [t for _, _, t in cal.find("th")]
    assert heads[heads.index("camera"):heads.index("camera") + 4] == ["camera", "rms_px", "n_poses", "note"]
    assert "refocused" in [t for _, _, t in cal.find("td")]
    # members: per-folder summary and every name listed
    names = [t for _, _, t in cal.find("code")]
    assert {"rig.json", "colmap/cameras.txt", "opencv/cam00.yml", "colmap/"} <= set(names)
    assert "4 members, 16.3 KiB in all." in page_of(tmp_path, "rig", "lightstage-A", "calibrate")


def test_figures_have_captions_and_sizes(site, tmp_path):
    render_site(site, tmp_path)
    doc = Elements(page_of(tmp_path, "rig", "lightstage-A", "calibrate"))
    imgs = doc.find("img")
    assert [a["alt"] for _, a, _ in imgs] == ["Reprojection RMS per camera", "Board coverage <all cameras>"]
    assert (imgs[0][1]["width"], imgs[0][1]["height"]) == ("180", "120")  # 3x2 in at 60 dpi
    assert [t for _, _, t in doc.find("figcaption")] == ["Reprojection RMS per camera",
                                                         "Board coverage <all cameras>"]


def test_missing_and_failed_pages(site, tmp_path):
    render_site(site, tmp_path)
    assert "Not computed yet" in page_of(tmp_path, "subject", "S01", "blend")
    stale = page_of(tmp_path, "subject", "S01", "track")
    assert "Stale:" in stale
    index = (tmp_path / "index.html").read_text("utf-8")
    assert "1 threshold failed" in index
    for s, n in (("done", 3), ("stale", 1), ("missing", 1), ("failed", 1)):
        assert f">{n} {s}<" in index


def test_rerender_overwrites_and_drops_stale_figures(site, tmp_path):
    render_site(site, tmp_path)
    fig_dir = tmp_path / "rig" / slug("lightstage-A") / "calibrate"
    assert (fig_dir / slug("board coverage")).with_suffix(".png").is_file()
    cal = site.pages[0]
    del cal.figures["board coverage"]
    cal.metrics["delta_e"] = dict(cal.metrics["delta_e"], value=1.5, ok=True)
    render_site(site, tmp_path)
    assert sorted(p.name for p in fig_dir.iterdir()) == ["reprojection.png"]
    doc = Elements(page_of(tmp_path, "rig", "lightstage-A", "calibrate"))
    assert not doc.find("td", {"metric", "bad"})
    assert_refs_resolve(tmp_path)


def test_render_single(site, tmp_path):
    out = tmp_path / "report"
    index = render_single(site.pages[0], out)
    assert index == out / "index.html"
    assert set(tree(out)) == {"index.html", "style.css", "figures/reprojection.png",
                              f"figures/{slug('board coverage')}.png"}
    assert_refs_resolve(out)
    doc = Elements(index.read_text("utf-8"))
    assert [t for _, _, t in doc.find("td", {"metric", "bad"})] == ["4.2"]
    assert "Back to the index" not in index.read_text("utf-8")


def test_bad_pages_raise(site, tmp_path):
    with pytest.raises(ValueError, match="status"):
        render_site(Site("t", [], [Page("rig", "r", "calibrate", "ok")]), tmp_path)
    with pytest.raises(ValueError, match="level"):
        render_site(Site("t", [], [Page("camera", "r", "calibrate", "done")]), tmp_path)
    with pytest.raises(ValueError, match="not PNG"):
        render_site(Site("t", [], [Page("rig", "r", "c", "done", figures={"f": {"data": b"GIF89a"}})]), tmp_path)
    dup = dataclasses.replace(site.pages[0])
    with pytest.raises(ValueError, match="two pages"):
        render_site(Site("t", [], [site.pages[0], dup]), tmp_path)
    assert not (tmp_path / "index.html").exists()


def test_blocked_status_is_rendered(site, tmp_path):
    render_site(site, tmp_path)
    assert "blocked" not in Elements((tmp_path / "index.html").read_text("utf-8")).find("p", {"summary"})[0][2]
    site.pages.append(Page("subject", "S01", "align", "blocked"))
    render_site(site, tmp_path)
    index = (tmp_path / "index.html").read_text("utf-8")
    assert ">1 blocked<" in index and "cell status-blocked" in index
    assert "Blocked:" in page_of(tmp_path, "subject", "S01", "align")


def test_unknown_stages_get_columns(tmp_path):
    pages = [Page("subject", "s1", "zeta", "done"), Page("subject", "s1", "ingest", "done")]
    render_site(Site("t", ["ingest"], pages), tmp_path)
    heads = [t for _, _, t in Elements((tmp_path / "index.html").read_text("utf-8")).find("th", None)]
    assert heads[:3] == ["subject", "ingest", "zeta"]


@pytest.mark.parametrize("value,text", [
    (3, "3"), (3.0, "3"), (-0.0, "0"), (0.123456, "0.1235"), (1234.5678, "1235"),
    (12345.678, "12346"), (1.5e-7, "1.500e-07"), (2.5e16, "2.500e+16"), (10 ** 12, "1000000000000"),
    (True, "true"), (False, "false"), (None, "\u2014"), (float("nan"), "NaN"), (float("inf"), "\u221e"),
    ("ok", "ok"), ([1, 2], "[1, 2]"),
])
def test_fmt(value, text):
    assert fmt(value) == text


def test_fmt_numpy_scalars():
    np = pytest.importorskip("numpy")
    assert fmt(np.float32(0.5)) == "0.5"
    assert fmt(np.int64(7)) == "7"
    assert fmt(np.bool_(True)) == "true"
    assert fmt(np.float64(2.0) / 3) == "0.6667"


def test_index_rows_in_natural_order(tmp_path):
    owners = ["S10", "S2", "S1", "S\u00b2", "s"]
    render_site(Site("t", ["ingest"], [Page("subject", o, "ingest", "missing") for o in owners]), tmp_path)
    heads = [t for _, _, t in Elements((tmp_path / "index.html").read_text("utf-8")).find("th")]
    assert heads[2:] == ["S1", "S2", "S10", "S\u00b2", "s"]


def test_fmt_size():
    assert fmt_size(512) == "512 B"
    assert fmt_size(1536) == "1.5 KiB"
    assert fmt_size(5 * 1024 ** 3) == "5.0 GiB"
    assert fmt_size(3 * 1024 ** 5) == "3072.0 TiB"
    assert fmt_size(None) == "\u2014"


def test_a_failed_stage_is_red_with_its_error_and_log(toy, tmp_path):
    """A stage whose last run raised used to show as "missing" with no error: the runner
    records a stage_error event, status() reports "failed", and the report shows it red with
    the error line and where the log is, until a later run finishes the stage."""
    from capture_pipeline.engine import workspace as wsmod
    from capture_pipeline.engine.events import EventLog
    from capture_pipeline.engine.runner import Runner
    from capture_pipeline.errors import InputError
    from capture_pipeline.report.data import pages_from_status
    from tests.conftest import toy_workspace

    d = toy_workspace(tmp_path / "ws")
    (d / "cap" / "c.bad").write_text("x")
    log = d / "logs" / "events.jsonl"

    def runner():  # as the CLI's run and report commands make it
        return Runner(wsmod.load(d), events=EventLog(log, progress=False))

    with pytest.raises(InputError, match="file 'c.bad' is marked bad"):
        runner().run()
    r = runner()
    states = r.status()
    by_ref = {s.node.ref: s for s in states}
    assert by_ref["subject/s1/toy_source"].status == "failed"
    assert by_ref["subject/s1/toy_source"].error.endswith("file 'c.bad' is marked bad")
    assert by_ref["rig/r1/toy_rig"].status == "done"
    pages = pages_from_status(r.store, states, {n: s.version for n, s in r.stages.items()})
    out = tmp_path / "rep"
    render_site(Site("t", list(r.stages), pages, workspace=str(d)), out)
    page = page_of(out, "subject", "s1", "toy_source")
    assert '<span class="badge status-failed">failed</span>' in page
    assert "file &#39;c.bad&#39; is marked bad" in page
    assert f"Log: <code>{log} (stage_error event of run " in page
    index = (out / "index.html").read_text("utf-8")
    assert '<td class="cell status-failed">' in index and "Failed stages" in index
    assert "is marked bad" in index

    (d / "cap" / "c.bad").unlink()
    runner().run()
    assert {s.status for s in runner().status()} == {"done"}
