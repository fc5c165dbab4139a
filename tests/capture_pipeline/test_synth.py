"""``capture-pipeline synth`` (capture_pipeline/synth.py, issue 16 item 9): it warns when the
calibration session it renders cannot be calibrated (and says the scale to use), checks
every argument before rendering, and renders into a temp folder moved into place at the
end, so a failed or killed render leaves no ``OUT`` and does not block the retry."""

from __future__ import annotations

import logging
import sys
import time

import pytest


def _main(monkeypatch, *args):
    from capture_pipeline import cli

    monkeypatch.setattr(sys, "argv", ["capture-pipeline", "synth", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        cli.main()
        raise SystemExit(0)
    return e.value.code


def test_synth_warns_at_one_sixteenth_scale(tmp_path, monkeypatch, capsys, caplog):
    """--scale 0.0625 (the docs' example size): squares of ~14 px, half what calibrate's
    detector needs; a logging warning before the render and a last stderr line after it
    name the square size, the need and --scale 0.125.  The render is stubbed out."""
    from capture_pipeline import synth as cmd
    from fixtures.assets import speech_wav

    monkeypatch.setattr(cmd, "render", lambda out, **kw: {"out": str(out)})
    with caplog.at_level(logging.WARNING, logger="capture_pipeline.synth"):
        code = _main(monkeypatch, tmp_path / "out", "--scale", "0.0625", "--cameras", "6", "--seed", "1",
                     "--frames", "1", "--audio", speech_wav())
    assert code == 0
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and "cannot be calibrated" in warned[0]
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("warning: the calibration session at --scale 0.0625 cannot be calibrated")
    assert "median 14." in last and ">= 28 px" in last and "use --scale 0.125 or more" in last


def test_synth_is_quiet_at_the_default_scale():
    from capture_pipeline.synth import calibration_warning

    assert calibration_warning(0.125, 24, 0) is None


def test_bad_audio_fails_at_once_naming_the_file(tmp_path, monkeypatch, capsys):
    """A --audio that is not a WAV: exit 2 with one line naming the file, within a second
    or two (before the head, the skin or any image), and no OUT folder."""
    import fixtures.synth  # noqa: F401  (imported before timing: the check, not the import, is timed)

    bad = tmp_path / "speech.wav"
    bad.write_text("not a wav file\n")
    t0 = time.perf_counter()
    code = _main(monkeypatch, tmp_path / "out", "--frames", "1", "--scale", "0.03125", "--audio", bad)
    seconds = time.perf_counter() - t0
    assert code == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith(f"error: {bad}: not a readable WAV file"), err
    assert seconds < 2.0, seconds
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["speech.wav"]


def test_interrupted_synth_leaves_no_out_and_the_retry_works(tmp_path, monkeypatch):
    """Rendering raises half-way (monkeypatched): no OUT and no temp folder remain.  A temp
    folder a killed synth left (its pid gone) does not block the retry, which removes it
    and renders a tiny capture (2 cameras at 1/32, one frame) into OUT."""
    import fixtures.synth as fs
    from fixtures.assets import speech_wav

    out = tmp_path / "out"
    args = [out, "--frames", "1", "--scale", "0.03125", "--cameras", "2", "--texture-size", "64",
            "--audio", speech_wav()]
    real = fs._render_frames

    def boom(cap, *a, **k):
        (cap / "cameras" / "half-written.png").write_bytes(b"x")
        raise KeyboardInterrupt  # what Ctrl-C does mid-render

    monkeypatch.setattr(fs, "_render_frames", boom)
    assert _main(monkeypatch, *args) == 130  # click: "Aborted!", 128 + SIGINT
    assert list(tmp_path.iterdir()) == []

    killed = tmp_path / ".out.synth-999999999"  # no such pid
    (killed / "capture").mkdir(parents=True)
    monkeypatch.setattr(fs, "_render_frames", real)
    assert _main(monkeypatch, *args) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    for rel in ("capture/capture.json", "capture/audio.wav", "session/session.json", "gt/rig.json",
                "gt/meshes/000000.obj", "qa/index.html"):
        assert (out / rel).is_file(), rel
