"""capture_pipeline.exchange.shards: audio bounds, window members, deterministic tar shards."""

from __future__ import annotations

import hashlib
import io
import subprocess
import sys
import tarfile
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange.shards import (
    audio_bounds,
    decode_window,
    encode_window,
    iter_samples,
    pack_shards,
    read_index,
    shard_size,
)

ROOT = Path(__file__).resolve().parents[3]


# ------------------------------------------------------------------ audio_bounds
def test_audio_bounds_by_hand():
    """30 fps at 16 kHz: frame f starts at ceil(f * 1600 / 3): 0, 534 (533.33), 1067
    (1066.67), 1600; so one-frame windows hold 534, 533, 533 samples (not all equal) and 30
    frames exactly 16000; 25 fps is 640 a frame; 29.97 fps at 48 kHz: frame 1 starts at
    ceil(1601.6) = 1602."""
    assert audio_bounds(0, 1, 30, 16000) == (0, 534)
    assert audio_bounds(1, 2, 30, 16000) == (534, 1067)
    assert audio_bounds(2, 3, 30, 16000) == (1067, 1600)
    assert audio_bounds(0, 30, 30, 16000) == (0, 16000)
    assert audio_bounds(3, 7, 25, 16000) == (1920, 4480)
    assert audio_bounds(1, 2, Fraction(30000, 1001), 48000) == (1602, 3204)
    lengths = {np.subtract(*audio_bounds(s, s + 10, 30, 16000))[()] for s in range(6)}
    assert lengths == {-5333, -5334}  # ten-frame windows differ by one sample


def test_audio_bounds_follow_the_sample_to_frame_rule():
    """Every sample of frames [a, b) belongs (floor(s * fps / sr)) to a frame in [a, b),
    and the samples just outside belong to frames a - 1 and b: 30 fps / 16 kHz, 29.97 fps /
    48 kHz, 24 fps / 44.1 kHz."""
    for fps, sr in ((30, 16000), (Fraction(30000, 1001), 48000), (24, 44100)):
        for a in range(1, 40, 7):
            b = a + 13
            s0, s1 = audio_bounds(a, b, fps, sr)
            s = np.arange(s0 - 1, s1 + 1, dtype=np.int64)
            frame = (s * fps.numerator if isinstance(fps, Fraction) else s * fps) // (
                sr * (fps.denominator if isinstance(fps, Fraction) else 1))
            assert frame[0] == a - 1 and frame[-1] == b
            assert frame[1:-1].min() == a and frame[1:-1].max() == b - 1


def test_audio_bounds_bad_input():
    """A float frame rate, a negative start or stop < start is an InputError on one line."""
    with pytest.raises(InputError, match=r"fps: expected a positive integer or Fraction, got 29.97"):
        audio_bounds(0, 1, 29.97, 16000)
    with pytest.raises(InputError, match=r"0 <= start_frame <= stop_frame.*\[-1, 3\)"):
        audio_bounds(-1, 3, 30, 16000)
    with pytest.raises(InputError, match=r"\[5, 3\)"):
        audio_bounds(5, 3, 30, 16000)


# ------------------------------------------------------------------ windows
def _window(rng, start=4, prev=2, window=8, V=5, S=4, R=8, texture_format="png", subject="subj01"):
    T = prev + window
    s0, s1 = audio_bounds(start - prev, start + window, 30, 16000)
    bits = lambda shape: rng.integers(0, 2 ** 32, shape, dtype=np.uint64).astype(np.uint32).view(np.float32)  # noqa: E731
    arrays = dict(audio=bits((s1 - s0,)), offsets=bits((T, V, 3)), motion=bits((T, S, S, 3)),
                  textures=rng.integers(0, 256, (T, R, R, 3), dtype=np.uint8))
    members = encode_window(subject=subject, start=start, prev=prev, window=window, fps=30, sample_rate=16000,
                            texture_format=texture_format, extra={"template": "ict"}, **arrays)
    return arrays, members


@pytest.mark.parametrize("texture_format", ["png", "npy"])
def test_window_round_trip_bit_exact(texture_format):
    """decode_window(encode_window(x)) gives x's bytes back (any float32 bit pattern: NaNs,
    infinities, -0), and the JSON says frames [2, 12), audio samples [1067, 6400) with each
    frame's first sample (frame 3 at 1600 - 1067 = 533), units and shapes."""
    arrays, members = _window(np.random.default_rng(1), texture_format=texture_format)
    d = decode_window(members)
    for k, a in arrays.items():
        assert d[k].dtype == a.dtype and d[k].shape == a.shape and d[k].tobytes() == a.tobytes(), k
    m = d["meta"]
    assert d["key"] == m["key"] == "subj01-000004"
    assert m["frames"] == [2, 12] and m["audio_samples"] == [1067, 6400] and m["fps"] == [30, 1]
    assert m["audio_frame_starts"][:2] == [0, 533] and m["audio_frame_starts"][-1] == 6400 - 1067
    assert m["fields"]["offsets"]["unit"] == "mm" and m["fields"]["motion"]["shape"] == [10, 4, 4, 3]
    assert m["extra"] == {"template": "ict"}
    names = sorted(members)
    if texture_format == "png":
        assert names[-10:] == [f"subj01-000004.tex.{t:03d}.png" for t in range(10)]
    else:
        assert "subj01-000004.textures.npy" in names
    # only the fields asked for are decoded
    assert set(decode_window(members, ["audio"])) == {"key", "meta", "audio"}


def test_texture_pngs_decode_the_same_in_opencv():
    """The texture PNGs are standard PNGs: OpenCV (libpng) decodes each to the frame given."""
    arrays, members = _window(np.random.default_rng(2))
    for t in range(10):
        img = cv2.imdecode(np.frombuffer(members[f"subj01-000004.tex.{t:03d}.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(img[..., ::-1], arrays["textures"][t])


def test_encode_window_bad_input():
    """Audio of the wrong length, offsets of the wrong frame count, context before frame 0
    and a dotted subject name are one-line InputErrors naming the window and the field."""
    rng = np.random.default_rng(3)
    a = np.zeros(5333, np.float32)
    kw = dict(subject="subj01", start=4, prev=2, window=8, fps=30, sample_rate=16000)
    with pytest.raises(InputError, match=r"subj01-000004: audio: expected shape \(5333,\), got \(5332,\)"):
        encode_window(**kw, audio=a[:-1])
    with pytest.raises(InputError, match=r"subj01-000004: offsets: expected shape \(10, n, 3\), got \(9, 5, 3\)"):
        encode_window(**kw, audio=a, offsets=rng.random((9, 5, 3), dtype=np.float32))
    with pytest.raises(InputError, match=r"offsets: expected dtype float32, got float64"):
        encode_window(**kw, audio=a, offsets=rng.random((10, 5, 3)))
    with pytest.raises(InputError, match=r"start 1 < prev 2"):
        encode_window(**{**kw, "start": 1}, audio=a)
    with pytest.raises(InputError, match=r"subject: expected .*no dots.*'s.1'"):
        encode_window(**{**kw, "subject": "s.1"}, audio=a)


def test_decode_window_missing_and_damaged_members():
    """A missing texture frame or NPY, and a damaged NPY, are InputErrors naming the
    shard (``where``) and the member."""
    _, members = _window(np.random.default_rng(4))
    m = dict(members)
    del m["subj01-000004.tex.003.png"]
    with pytest.raises(InputError, match=r"^a.tar: sample subj01-000004: missing member subj01-000004.tex.003.png$"):
        decode_window(m, where="a.tar")
    m = dict(members)
    del m["subj01-000004.offsets.npy"]
    with pytest.raises(InputError, match=r"missing member subj01-000004.offsets.npy"):
        decode_window(m, where="a.tar")
    m = dict(members)
    m["subj01-000004.motion.npy"] = m["subj01-000004.motion.npy"][:-4]
    with pytest.raises(InputError, match=r"a.tar: member subj01-000004.motion.npy: not a readable NPY"):
        decode_window(m, where="a.tar")
    m = dict(members)
    del m["subj01-000004.json"]
    with pytest.raises(InputError, match=r"missing member subj01-000004.json"):
        decode_window(m, where="a.tar")


# ------------------------------------------------------------------ shards
def _small(key: str, n: int = 100) -> dict[str, bytes]:
    """A sample of two members of ``n`` (<= 512) bytes each: 2 x (512 header + 512) = 2048
    bytes in a tar."""
    return {f"{key}.a.bin": bytes([len(key)]) * n, f"{key}.json": b"{" + b" " * (n - 2) + b"}"}


def test_pack_shards_splits_by_hand():
    """Ten 2048-byte samples in 10240-byte shards: 4 + 1024 end bytes fit one record
    (4 x 2048 + 1024 = 9216 -> 10240), 5 would need two (11264 -> 20480): shards of 4, 4
    and 2 samples, each 10240 bytes, with offsets 0, 2048, 4096, 6144; a 20 kB sample is a
    shard of its own."""
    samples = [(f"k{i:02d}", _small(f"k{i:02d}")) for i in range(10)]
    out = list(pack_shards(samples, shard_bytes=10240))
    assert [n for n, _ in out] == ["shard-000000.tar", "shard-000001.tar", "shard-000002.tar", "index.json"]
    assert [len(b) for _, b in out[:3]] == [10240, 10240, 10240]
    idx = read_index(out[-1][1])
    assert idx["samples"] == 10
    assert idx["shards"]["shard-000001.tar"] == {"bytes": 10240, "keys": ["k04", "k05", "k06", "k07"],
                                                 "sample_bytes": [2048] * 4, "offsets": [0, 2048, 4096, 6144]}
    assert idx["shards"]["shard-000002.tar"]["keys"] == ["k08", "k09"]
    big = {"big.x": b"\1" * 20000}
    out = list(pack_shards([("a", _small("a")), ("big", big), ("b", _small("b"))], shard_bytes=10240))
    assert [read_index(out[-1][1])["shards"][n]["keys"] for n, _ in out[:-1]] == [["a"], ["big"], ["b"]]
    assert len(out[1][1]) == shard_size(512 + 20000 + 480) == 30720


def test_tar_is_standard_and_fixed():
    """Python's tarfile reads a shard: regular files, mtime 0, uid/gid 0, empty
    uname/gname, mode 0644, ustar magic, samples in the given order, each sample's members
    sorted by name, bytes as given; and our reader gives the same samples back."""
    rng = np.random.default_rng(5)
    samples = []
    for start in (30, 4, 17):  # not sorted: the given order is kept
        _, m = _window(rng, start=start)
        samples.append((f"subj01-{start:06d}", m))
    data = next(pack_shards(samples))[1]
    assert data[257:263] == b"ustar\0"
    with tarfile.open(fileobj=io.BytesIO(data)) as tf:
        infos = tf.getmembers()
        expected = [n for _, m in samples for n in sorted(m)]
        assert [i.name for i in infos] == expected
        for i in infos:
            assert (i.type, i.mtime, i.uid, i.gid, i.uname, i.gname, i.mode) == (tarfile.REGTYPE, 0, 0, 0, "", "",
                                                                                  0o644)
        lookup = {n: b for _, m in samples for n, b in m.items()}
        assert all(tf.extractfile(i).read() == lookup[i.name] for i in infos)
    back = list(iter_samples(io.BytesIO(data), "s.tar"))
    assert [(k, m) for k, m in back] == samples


def _digest_of_shards() -> str:
    rng = np.random.default_rng(6)
    h = hashlib.sha256()
    for name, data in pack_shards(((f"subj01-{s:06d}", _window(rng, start=s)[1]) for s in (2, 12, 22)),
                                  shard_bytes=20480 * 4):
        h.update(name.encode() + data)
    return h.hexdigest()


def test_same_inputs_same_bytes_across_processes():
    """The shards and index of the same windows hash the same in this process and in a
    fresh interpreter (another hash seed, a cold libdeflate)."""
    here = _digest_of_shards()
    assert here == _digest_of_shards()
    code = "from tests.capture_pipeline.exchange.test_shards import _digest_of_shards as d; print(d())"
    there = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True,
                           env={"PYTHONPATH": str(ROOT), "PYTHONHASHSEED": "12345", "PATH": "/usr/bin:/bin"})
    assert there.stdout.strip() == here


def test_truncated_or_damaged_tar():
    """A shard cut inside a member's data, cut inside a header, or with a damaged header
    is a one-line InputError naming the shard and the member."""
    data = next(pack_shards([("k00", _small("k00")), ("k01", _small("k01"))]))[1]
    with pytest.raises(InputError, match=r"^s.tar: member k01.a.bin: truncated \(88 of 100 bytes\)"):
        list(iter_samples(io.BytesIO(data[:2048 + 600]), "s.tar"))
    with pytest.raises(InputError, match=r"^s.tar: truncated after member k00.json: a tar header is cut short"):
        list(iter_samples(io.BytesIO(data[:2048 + 100]), "s.tar"))
    bad = bytearray(data)
    bad[2048 + 5] ^= 1  # k01.a.bin's header, its name
    with pytest.raises(InputError, match=r"^s.tar: damaged tar header after member k00.json \(checksum mismatch\)$"):
        list(iter_samples(io.BytesIO(bytes(bad)), "s.tar"))


def test_pack_shards_bad_input():
    """A member not named after its key, a repeated key and a pattern without a field are
    InputErrors naming them."""
    with pytest.raises(InputError, match=r"sample k1: member 'k2.a' is not named 'k1.<ext>'"):
        list(pack_shards([("k1", {"k2.a": b"x"})]))
    with pytest.raises(InputError, match=r"sample key 'k1': expected a unique key"):
        list(pack_shards([("k1", {"k1.a": b"x"}), ("k1", {"k1.a": b"x"})]))
    with pytest.raises(InputError, match=r"pattern: 'one.tar' gives the name 'one.tar' twice"):
        list(pack_shards([("k1", {"k1.a": b"x" * 9000}), ("k2", {"k2.a": b"x" * 9000})], 10240, "one.tar"))
