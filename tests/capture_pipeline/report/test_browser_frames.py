"""The frame scrubber and the 4D player in headless Chromium, on a tiny hand-made site.

Scrubber: five frames whose JPEGs have five different widths (so the decoded image proves
which file is shown); arrow keys step, a click on a plot's point jumps to that frame.
Player: a 90-frame, 30 FPS lat-long sphere breathing in and out, with a texture per frame
and 3 s of audio; it opens from file:// (timed), advances while playing, shows the frame
the audio's clock is at (within one frame), and draws a non-blank canvas (screenshot)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture_pipeline.exchange.audio import write_wav
from capture_pipeline.exchange.images import encode_jpeg
from capture_pipeline.report.html import Page, Site, Strip, player_page, player_sizes, render_site
from capture_pipeline.report.player import Player
from tests.capture_pipeline.report.test_browser import browser  # noqa: F401  (the module's fixture)

pytestmark = pytest.mark.browser

FRAMES = [10, 11, 12, 13, 14]
BG = np.array([0x30, 0x33, 0x38])          # the player's background, RGB


def _strip() -> Strip:
    imgs = [encode_jpeg(np.full((24, 40 + 8 * k, 3), 40 * k, np.uint8)) for k in range(5)]
    return Strip(frames=FRAMES, fps=30.0, images=imgs, caption="test frames",
                 series={"coverage": {"label": "coverage", "unit": "", "values": [0.9, 0.8, None, 0.95, 0.7]},
                         "change": {"label": "change", "unit": "levels", "values": [None, 1, 2, 3, 4]}})


def _sphere(n_lat=12, n_lon=24, r=60.0):
    lat = np.linspace(0.05, np.pi - 0.05, n_lat)
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    v = np.stack([np.sin(la) * np.cos(lo), np.cos(la), np.sin(la) * np.sin(lo)], -1).reshape(-1, 3) * r
    uv = np.stack([lo / (2 * np.pi), 1 - la / np.pi], -1).reshape(-1, 2)
    f = []
    for i in range(n_lat - 1):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            f += [[a, a + n_lon, b], [b, a + n_lon, b + n_lon]]
    return v.astype(np.float32), uv.astype(np.float32), np.array(f)


def _player(F=90, fps=30.0) -> Player:
    v, uv, faces = _sphere()
    s = 1 + 0.15 * np.sin(np.arange(F) * 2 * np.pi / 30)[:, None, None]
    verts = (v[None] * s).astype(np.float32)
    pose = np.tile(np.eye(4, dtype=np.float32), (F, 1, 1))
    tex = [encode_jpeg(np.dstack([np.full((64, 64), 3 * k % 256, np.uint8), np.full((64, 64), 200, np.uint8),
                                  np.tile(np.arange(64, dtype=np.uint8) * 4, (64, 1))])) for k in range(F)]
    t = np.arange(int(F / fps * 16000)) / 16000
    audio = write_wav(None, 0.3 * np.sin(2 * np.pi * 440 * t), 16000, 16)
    return Player(owner="s01", fps=fps, first_frame=100, faces=faces, uvs=uv, face_uvs=faces, reference=v,
                  vertices=verts, pose=pose, textures=tex, audio=audio, gt=verts * 0.98, gt_label="test truth")


def test_scrubber_steps_and_jumps(browser, tmp_path):  # noqa: F811
    """ArrowRight twice shows frame 12 (its 56 px wide image, decoded), ArrowLeft back to 11;
    a click on the second plot's point of frame 13 jumps there."""
    page = Page(level="subject", owner="s01", stage="texture", status="done", artifact_id="b3" + "ab" * 32,
                strip=_strip())
    render_site(Site(title="t", stages=["texture"], pages=[page]), tmp_path)
    shown = ("(() => { const i = document.getElementById('scrub-img'); return i.decode().then(() => "
             "[+document.getElementById('scrub-frame').textContent, i.naturalWidth, i.getAttribute('src'), "
             "document.getElementById('scrub-time').textContent]); })()")
    point = ("(() => { const c = document.querySelectorAll('svg[data-key=change] circle')[2]; c.scrollIntoView(); "
             "const r = c.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; })()")
    r = browser.check((tmp_path / "subject" / "s01" / "texture.html").as_uri(),
                      steps=[("eval", shown), ("key", "ArrowRight"), ("key", "ArrowRight"), ("eval", shown),
                             ("key", "ArrowLeft"), ("eval", shown), ("eval", point)])
    assert r["problems"] == []
    s0, s2, s1, (x, y) = r["steps"][0], r["steps"][3], r["steps"][5], r["steps"][6]
    assert s0 == [10, 40, "texture/frames/000010.jpg", "00:00:00:10"]
    assert s2 == [12, 56, "texture/frames/000012.jpg", "00:00:00:12"]
    assert s1[:2] == [11, 48]
    r2 = browser.check((tmp_path / "subject" / "s01" / "texture.html").as_uri(),
                       steps=[("eval", point), ("click", x, y), ("eval", shown)])
    assert r2["problems"] == [] and r2["steps"][2][:2] == [13, 64]


def test_player_plays_in_sync_and_draws(browser, tmp_path):  # noqa: F811
    """Opens (time printed), plays for ~1.2 s: at least 5 distinct frames shown (the 2-core CI samples slowly), each
    sample after the first 0.2 s within one frame of floor(audio time x 30); the screenshot's canvas differs from
    the background on > 5 % of its pixels.  The data size is measured and projected."""
    page = Page(level="subject", owner="s01", stage="align", status="done", artifact_id="b3" + "cd" * 32,
                player=_player())
    index = render_site(Site(title="t", stages=["align"], pages=[page]), tmp_path)
    assert 'href="subject/s01/player.html"' in index.read_text("utf-8")
    sample = ("new Promise(r => { const out = []; const t0 = performance.now(); const go = () => { "
              "const s = cpPlayer.state(); out.push([s.index, s.audioTime, s.playing]); "
              "if (performance.now() - t0 < 1200) setTimeout(go, 40); else r(out); }; go(); })")
    canvas = ("(() => { const r = document.getElementById('pl-canvas').getBoundingClientRect(); "
              "return [r.x, r.y, r.width, r.height]; })()")
    r = browser.check(player_page(tmp_path, "s01").as_uri(), viewport=(1100, 1000),
                      steps=[("eval", "cpPlayer.ready"), ("eval", "cpPlayer.play(); true"), ("eval", sample),
                             ("eval", "cpPlayer.pause(); cpPlayer.state()"), ("eval", canvas), ("screenshot",)])
    assert r["problems"] == []
    open_ms, samples = r["steps"][0], r["steps"][2]
    assert 0 < open_ms < 10000
    playing = [s for s in samples if s[2]]
    assert len({s[0] for s in playing}) >= 5, samples
    # the player follows the audio clock on a half-frame timer: once it has caught up after
    # the start (the first 0.2 s; a loaded 2-core CI machine lagged 2 frames at 0.11 s),
    # every sample is within one frame of it
    lag = [s[0] - int(np.floor(s[1] * 30 + 1e-6)) for s in playing if s[1] >= 0.2]
    assert len(lag) >= 3 and max(abs(d) for d in lag) <= 1, list(zip(lag, samples))
    x, y, w, h = (int(round(v)) for v in r["steps"][4])
    img = cv2.cvtColor(cv2.imdecode(np.frombuffer(r["steps"][5], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    region = img[y:y + h, x:x + w].astype(int)
    drawn = (np.abs(region - BG).sum(axis=2) > 30).mean()
    assert 0.05 < drawn < 0.95, drawn
    sizes = player_sizes(tmp_path, "s01")
    print(f"player test data: {sizes['total']} B for {sizes['n_frames']} frames, opened in {open_ms:.0f} ms; "
          f"projected one minute at 60 FPS {sizes['projected_minute_60fps'] / 2**20:.1f} MiB")
    assert sizes["n_frames"] == 90 and sizes["total"] < 2 ** 20
