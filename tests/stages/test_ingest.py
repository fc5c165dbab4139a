"""Ingest: accepts a valid capture (index points at the right frames, audio at 16 kHz)
and rejects broken ones with a message naming the camera, frame and rule."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from capture_pipeline.engine.testing import run_stage
from capture_pipeline.errors import InputError
from capture_pipeline.schemas.capture import FrameReader
from capture_pipeline.store import Store
from tests.conftest import make_capture, store_snapshot


@pytest.fixture
def store(tmp_path):
    return Store(str(tmp_path / "store"))


def test_valid_capture_is_indexed(tmp_path, store):
    cap = make_capture(tmp_path / "cap", cams=3, frames=5)
    v = run_stage("ingest", {"capture": cap}, store, overrides={"ingest": {"chunk_frames": 2}})
    assert v.attrs["n_frames"] == 5 and v.attrs["cameras"] == ["cam00", "cam01", "cam02"]
    idx = v.json("index.json")
    assert [c[:2] for c in idx["chunks"]] == [[0, 2], [2, 4], [4, 5]]
    fr = FrameReader(v)
    for cam in range(3):
        for f in range(5):
            raw = fr.read_raw(f"cam{cam:02d}", f)
            assert raw.shape == (24, 32, 3) and raw.dtype == np.uint8
            assert (raw[..., 0] == 10 * f + cam).all(), "index points at the wrong file"
    lin = fr.read("cam01", 3)
    assert lin.dtype == np.float32 and abs(lin[0, 0, 0] - ((31 / 255 + 0.055) / 1.055) ** 2.4) < 1e-6
    a16 = v.array("audio/audio_16k.npy")
    assert abs(len(a16) - 5 / 60 * 16000) <= 1
    # the 220 Hz tone survives resampling: its spectrum peak is at 220 Hz
    spec = np.abs(np.fft.rfft(a16 * np.hanning(len(a16))))
    assert abs(np.argmax(spec) * 16000 / len(a16) - 220) < 16000 / len(a16) * 1.5
    assert v.manifest["members"]["audio/original.wav"]["kind"] == "ref"
    assert v.manifest["qa"]["metrics"]["audio_video_diff_frames"]["ok"] is True
    assert "qa/figures/contact_sheet.png" in v.members()


def test_rerun_is_a_cache_hit(tmp_path, store):
    cap = make_capture(tmp_path / "cap")
    a = run_stage("ingest", {"capture": cap}, store)
    before = store_snapshot(tmp_path / "store")
    b = run_stage("ingest", {"capture": cap}, store)
    assert a.id == b.id
    assert store_snapshot(tmp_path / "store") == before


def _expect(tmp_path, store, match, mutate, **kw):
    cap = make_capture(tmp_path / "cap", **kw)
    mutate(cap)
    before = store_snapshot(tmp_path / "store")
    with pytest.raises(InputError, match=match):
        run_stage("ingest", {"capture": cap}, store)
    assert not store.refs(), "nothing partial lands under a name"
    return before


def test_truncated_png_names_camera_and_frame(tmp_path, store):
    def cut(cap):
        p = cap / "cameras" / "cam01" / "000002.png"
        p.write_bytes(p.read_bytes()[:-30])
    _expect(tmp_path, store, r"camera cam01 frame 2 \(cameras/cam01/000002.png\): PNG is truncated", cut)


def test_missing_camera(tmp_path, store):
    import shutil

    _expect(tmp_path, store, r"camera cam02 is missing", lambda cap: shutil.rmtree(cap / "cameras" / "cam02"))


def test_missing_camera_allowed_by_config(tmp_path, store):
    import shutil

    cap = make_capture(tmp_path / "cap")
    shutil.rmtree(cap / "cameras" / "cam02")
    v = run_stage("ingest", {"capture": cap}, store, overrides={"ingest": {"min_cameras": 2}})
    assert v.attrs["missing_cameras"] == ["cam02"]
    assert any(r["status"] == "MISSING" for r in json.loads(v.bytes("qa/tables.json"))["cameras"]["rows"])


def test_frame_count_mismatch(tmp_path, store):
    _expect(tmp_path, store, r"camera cam00: frame 3 is missing and not listed in dropped_frames",
            lambda cap: (cap / "cameras" / "cam00" / "000003.png").unlink())


def test_declared_dropped_frame_is_accepted(tmp_path, store):
    cap = make_capture(tmp_path / "cap")
    (cap / "cameras" / "cam00" / "000003.png").unlink()
    m = json.loads((cap / "capture.json").read_text())
    m["dropped_frames"] = {"cam00": [3]}
    (cap / "capture.json").write_text(json.dumps(m))
    v = run_stage("ingest", {"capture": cap}, store)
    fr = FrameReader(v)
    assert not fr.available("cam00", 3) and fr.available("cam01", 3)
    with pytest.raises(InputError, match="camera cam00 frame 3: dropped"):
        fr.read("cam00", 3)


def test_audio_too_short(tmp_path, store):
    cap = make_capture(tmp_path / "cap2", frames=6, audio_frames=4)
    with pytest.raises(InputError, match=r"audio.wav: audio too short: .*-2.00 frames"):
        run_stage("ingest", {"capture": cap}, store)


def test_wrong_resolution(tmp_path, store):
    def fix(cap):
        m = json.loads((cap / "capture.json").read_text())
        m["resolution"] = [64, 48]
        (cap / "capture.json").write_text(json.dumps(m))
    _expect(tmp_path, store, r"camera cam00 frame 0 .*: resolution 32x24, declared 64x48", fix)


def test_bad_capture_json(tmp_path, store):
    _expect(tmp_path, store, r"capture.json: missing field 'fps'",
            lambda cap: (cap / "capture.json").write_text('{"frame_count": 3}'))


@pytest.mark.parametrize("transfer", ["srgb", "linear"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_decode_table_is_what_read_applies(transfer, dtype):
    """FrameReader.decode_table(dtype)[codes] == to_linear(codes) (what read() returns for
    read_raw()'s images): the texture stage keeps frames as read and decodes per tap."""
    from capture_pipeline.imaging.colour import to_linear
    from capture_pipeline.schemas.capture import decode_table

    codes = np.random.default_rng(0).integers(0, np.iinfo(dtype).max + 1, (5, 7, 3)).astype(dtype)
    np.testing.assert_array_equal(decode_table(dtype, transfer)[codes], to_linear(codes, transfer))
    with pytest.raises(ValueError, match="only uint8/uint16"):
        decode_table(np.float32, transfer)


def _set_meta(**changes):
    def mutate(cap):
        m = json.loads((cap / "capture.json").read_text())
        for k, v in changes.items():
            if "." in k:
                a, b = k.split(".")
                m[a][b] = v
            else:
                m[k] = v
        (cap / "capture.json").write_text(json.dumps(m))
    return mutate


@pytest.mark.parametrize("value", ["4634", "abc", 12.5, True, None])
def test_audio_offset_must_be_an_integer(tmp_path, store, value):
    """A string offset was taken as a number ("4634") or ended in a traceback ("abc")."""
    _expect(tmp_path, store, r"capture.json: field 'audio.offset_samples' must be an integer, found "
            + re.escape(repr(value)), _set_meta(**{"audio.offset_samples": value}))


@pytest.mark.parametrize("key, value, match", [
    ("resolution", ["256", 188], r"field 'resolution' must be \[W, H\], two positive integers, found \['256', 188\]"),
    ("resolution", [32], r"field 'resolution' must be \[W, H\], two positive integers, found \[32\]"),
    ("fps", "60", r"field 'fps' must be a number, found '60' \(str\)"),
    ("fps", -1, r"field 'fps' must be positive, found -1"),
    ("frame_count", 4.0, r"field 'frame_count' must be an integer, found 4.0 \(float\)"),
    ("bit_depth", "8", r"field 'bit_depth' must be an integer, found '8' \(str\)"),
    ("audio", "audio.wav", r"field 'audio' must be an object .*found 'audio.wav' \(str\)"),
])
def test_capture_json_fields_are_type_checked(tmp_path, store, key, value, match):
    _expect(tmp_path, store, r"capture.json: " + match, _set_meta(**{key: value}))


def test_not_a_wav_names_the_file_without_object_ids(tmp_path, store):
    cap = make_capture(tmp_path / "cap")
    (cap / "audio.wav").write_bytes(b"this is not a wav file" * 10)
    with pytest.raises(InputError, match=r"audio.wav: not a readable WAV file \(.+\)") as e:
        run_stage("ingest", {"capture": cap}, store)
    msg = str(e.value)
    assert "0x" not in msg and "object at" not in msg and "\n" not in msg, msg


def test_capture_without_audio(tmp_path, store):
    """Stills without audio.wav (issue 15, item 11): refused by default with the setting
    that allows them; with ``audio = "optional"`` indexed without audio members (attrs
    audio null, an information metric, no sync threshold), the frames as with audio; an
    audio file that is there is still checked (too short fails with optional too); a bad
    value of the option is a ConfigError naming it."""
    from capture_pipeline.errors import ConfigError

    cap = make_capture(tmp_path / "cap", cams=2, frames=3)
    (cap / "audio.wav").unlink()
    with pytest.raises(InputError, match=r"cap/audio.wav: audio file missing \(a capture without audio: set "
                                         r"ingest.audio = \"optional\"\)"):
        run_stage("ingest", {"capture": cap}, store)
    v = run_stage("ingest", {"capture": cap}, store, overrides={"ingest": {"audio": "optional"}})
    assert v.attrs["audio"] is None and v.attrs["n_frames"] == 3
    assert not any(m.startswith("audio/") for m in v.members()) and "qa/figures/audio.png" not in v.members()
    m = v.manifest["qa"]["metrics"]
    assert m["audio"]["value"] == "none" and m["audio"]["ok"] is None and "audio_video_diff_frames" not in m
    assert (FrameReader(v).read_raw("cam01", 2)[..., 0] == 21).all()
    short = make_capture(tmp_path / "cap2", frames=6, audio_frames=4)
    with pytest.raises(InputError, match=r"audio too short"):
        run_stage("ingest", {"capture": short}, store, overrides={"ingest": {"audio": "optional"}})
    with pytest.raises(ConfigError, match=r"audio: expected 'required' or 'optional', found 'maybe'"):
        run_stage("ingest", {"capture": cap}, store, overrides={"ingest": {"audio": "maybe"}})
