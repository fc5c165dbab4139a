"""`make demo` end to end on a small synthetic capture: every registered stage that the
demo workspace can feed runs (the capture once with imported true meshes, once tracked),
the report's index and every page open cleanly in headless Chromium, and a second run is
all cache hits."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.slow

SMALL = ["--frames", "2", "--scale", "0.125", "--cameras", "24", "--texture-resolution", "512",
         "--executor", "serial"]


#: resolves with the player's state once its first frame is drawn with its texture
TEXTURED = ("cpPlayer.ready.then(() => new Promise(r => { const w = () => cpPlayer.state().texFrame >= 0 "
            "? r(cpPlayer.state()) : setTimeout(w, 20); w(); }))")


def _demo(out):
    return subprocess.run([sys.executable, "-m", "capture_pipeline.demo", "--out", str(out), *SMALL],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)


def test_demo_runs_every_stage_and_reports(tmp_path):
    ws = tmp_path / "demo"
    p = _demo(ws)
    assert p.returncode == 0, p.stderr[-3000:]
    index = ws / "reports" / "index.html"
    assert p.stdout.strip().splitlines()[-1] == f"[demo] report: {index}"
    # the players' paths beside the index's, with their data size and the one-minute projection
    for subj in ("subj01", "subj01_tracked"):
        player = ws / "reports" / "subject" / subj / "player.html"
        assert player.is_file() and f"[demo] 4D player {subj}: {player} (" in p.stdout
    # every stage the demo workspace feeds: the rig from its session, the subject from its
    # capture and external meshes (import_rig needs a rig_dir, which the demo has not)
    events = [json.loads(line) for line in (ws / "logs" / "events.jsonl").read_text().splitlines()]
    ended = {e["node"] for e in events if e["event"] == "stage_end"}
    hits = {e["node"] for e in events if e["event"] == "cache_hit"}
    assert ended - {"subject/subj01_tracked/ingest"} == {
        "rig/rig01/calibrate", "subject/subj01/ingest", "subject/subj01/import_meshes", "subject/subj01/texture",
        "subject/subj01_tracked/track", "subject/subj01_tracked/texture",
        "subject/subj01/blend", "subject/subj01/align", "subject/subj01_tracked/blend", "subject/subj01_tracked/align"}
    assert "subject/subj01_tracked/ingest" in ended | hits   # the same capture: one ingest artifact
    # the second subject is tracked, not imported, and its texture is scored like the first's:
    # measured 45.8 dB from the true meshes, 36.5 dB from the tracked ones (512 texels, 1/8 scale)
    psnr = {}
    for subj in ("subj01", "subj01_tracked"):
        shown = subprocess.run([sys.executable, "-m", "capture_pipeline.cli", "show", f"subject/{subj}/texture",
                                "-w", str(ws)], cwd=ROOT, capture_output=True, text=True, timeout=120)
        psnr[subj] = json.loads(shown.stdout)["qa"]["metrics"]["gt_psnr_db"]["value"]
    assert psnr["subj01"] >= 40 and psnr["subj01_tracked"] >= 35, psnr
    assert f"[demo] texture from tracked meshes (track): PSNR {psnr['subj01_tracked']:.2f} dB" in p.stdout

    # the texture from the calibrated rig and the studio-frame meshes covers the head: the
    # calibration is in the session's world frame (a rig in another frame sees ~4 %)
    show = subprocess.run([sys.executable, "-m", "capture_pipeline.cli", "show", "subject/subj01/texture",
                           "-w", str(ws)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    seen = json.loads(show.stdout)["qa"]["metrics"]["observed_fraction"]
    assert seen["ok"] is True and seen["value"] > 0.6, seen

    from tests.capture_pipeline.report.cdp import Browser, find_chromium

    exe = find_chromium()
    if exe is not None:
        b = Browser(exe, tmp_path / "profile")
        try:
            for page in sorted((ws / "reports").rglob("*.html")):
                r = b.check(page.as_uri())
                assert r["problems"] == [], (page.name, r["problems"])
            # the tracked subject's player draws its first frame (the ground truth beside it)
            r = b.check((ws / "reports" / "subject" / "subj01_tracked" / "player.html").as_uri(),
                        steps=[("eval", TEXTURED)])
            assert r["problems"] == [] and r["steps"][0]["index"] == 0 and r["steps"][0]["texFrame"] >= 0
        finally:
            b.close()

    again = _demo(ws)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "11 stage(s) done: 0 computed, 11 cache hit(s)" in again.stdout
