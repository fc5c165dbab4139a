"""capture_pipeline.dataset: the shards' torch Dataset read back from a small export."""

from __future__ import annotations

import collections
import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from capture_pipeline.dataset import WindowDataset, collate_windows
from capture_pipeline.errors import InputError
from capture_pipeline.exchange.shards import audio_bounds, encode_window, pack_shards, window_key

try:  # the store's moto S3 server fixture (tests/capture_pipeline/store/test_s3.py)
    from tests.capture_pipeline.store.test_s3 import s3
except pytest.skip.Exception:  # s3fs or moto not installed: only the s3 test skips

    @pytest.fixture
    def s3():
        pytest.skip("s3fs and moto[server] (the test extra) are needed for s3://")

FPS, SR, PREV, WINDOW, V, R = 30, 16000, 3, 7, 4, 4
STARTS = list(range(PREV, PREV + 15 * WINDOW, WINDOW))  # 15 windows, frames 0 .. 107


def source_audio(n_frames: int) -> np.ndarray:
    """The capture's 16 kHz audio: sample s holds s / 2^20 (exact in float32), so a slice
    says where it came from."""
    return (np.arange(-(-n_frames * SR // FPS), dtype=np.float32) / 2 ** 20).astype(np.float32)


def windows(n_frames: int = 110):
    """(key, members) of 15 windows: offsets[t, v] = (frame, v, 0), textures filled with the
    frame number, audio cut from :func:`source_audio` by audio_bounds."""
    audio = source_audio(n_frames)
    for start in STARTS:
        frames = np.arange(start - PREV, start + WINDOW)
        s0, s1 = audio_bounds(int(frames[0]), int(frames[-1]) + 1, FPS, SR)
        off = np.zeros((len(frames), V, 3), np.float32)
        off[:, :, 0] = frames[:, None]
        off[:, :, 1] = np.arange(V)
        tex = np.broadcast_to(frames[:, None, None, None] % 256, (len(frames), R, R, 3)).astype(np.uint8)
        yield window_key("subj01", start), encode_window(subject="subj01", start=start, prev=PREV, window=WINDOW,
                                                         fps=FPS, sample_rate=SR, audio=audio[s0:s1],
                                                         offsets=off, textures=tex)


def write_export(folder: Path, shard_bytes: int) -> list[str]:
    """The shards written as the export stage's artifact members would be checked out."""
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for name, data in pack_shards(windows(), shard_bytes=shard_bytes):
        (folder / name).write_bytes(data)
        names.append(name)
    return names


#: a window of 3 + 7 frames (4 vertices, 4 x 4 textures) is 13 members in 35328 tar bytes:
#: shards of 4, 4, 4 and 3 windows at 4 x 35328 + 1024 -> 143360 bytes (5 would be 184320)
SHARD_BYTES = 143360


@pytest.fixture(scope="module")
def export(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("export")
    names = write_export(folder, SHARD_BYTES)
    assert names == [f"shard-{i:06d}.tar" for i in range(4)] + ["index.json"]
    return folder


ALL_KEYS = [window_key("subj01", s) for s in STARTS]


def test_windows_line_up_with_audio_to_the_sample(export):
    """Every window read back through the Dataset: its audio is the source audio's samples
    [ceil((start - prev) * 16000 / 30), ceil((start + window) * 16000 / 30)) (computed here
    with Fraction, not audio_bounds), each frame's first sample (audio_frame_starts) is the
    first sample belonging to that frame (floor(s * 30 / 16000)), and the offsets and
    textures carry their frame numbers."""
    src = source_audio(110)
    seen = []
    for w in WindowDataset(export, shuffle_buffer=0):
        start = w["meta"]["start"]
        f0, f1 = start - PREV, start + WINDOW
        s0, s1 = math.ceil(Fraction(f0 * SR, FPS)), math.ceil(Fraction(f1 * SR, FPS))
        assert w["audio"].dtype == torch.float32
        assert torch.equal(w["audio"], torch.from_numpy(src[s0:s1])), w["key"]
        starts = w["audio_frame_starts"].numpy()
        assert starts[0] == 0 and starts[-1] == s1 - s0 and len(starts) == PREV + WINDOW + 1
        first = (w["audio"][starts[:-1]].numpy() * 2 ** 20).astype(np.int64)  # absolute sample numbers
        np.testing.assert_array_equal(first * FPS // SR, np.arange(f0, f1))  # each starts its frame
        np.testing.assert_array_equal((first - 1) * FPS // SR, np.arange(f0 - 1, f1 - 1))  # ... and not earlier
        np.testing.assert_array_equal(w["offsets"][:, 0, 0].numpy(), np.arange(f0, f1))
        np.testing.assert_array_equal(w["textures"][:, 0, 0, 0].numpy(), np.arange(f0, f1) % 256)
        seen.append(w["key"])
    assert sorted(seen) == ALL_KEYS
    lengths = {int(np.subtract(*audio_bounds(s - PREV, s + WINDOW, FPS, SR))) for s in STARTS}
    assert lengths == {-5333, -5334}  # ten frames are 5333 or 5334 samples


def _keys(ds: WindowDataset, workers: int) -> list[str]:
    if workers == 0:
        return [w["key"] for w in ds]
    loader = DataLoader(ds, batch_size=None, num_workers=workers)
    return [w["key"] for w in loader]


@pytest.mark.parametrize("world", [1, 2, 3])
@pytest.mark.parametrize("workers", [0, 2])
def test_every_sample_exactly_once(export, world, workers):
    """Over all ranks of a world of 1, 2 or 3, each read through a real DataLoader with
    2 workers (or in-process), the 15 windows come out exactly once each (4 shards: 1 to 4
    consumers take whole shards; 6 take runs of samples inside shards)."""
    got = []
    for rank in range(world):
        ds = WindowDataset(export, seed=7, shuffle_buffer=3, fields=["audio"], rank=rank, world_size=world)
        keys = _keys(ds, workers)
        assert len(keys) == ds.rank_count(rank, world, workers)
        got += keys
    counts = collections.Counter(got)
    assert sorted(counts) == ALL_KEYS and set(counts.values()) == {1}
    consumers = world * max(workers, 1)
    runs = [WindowDataset(export).assignment(c, consumers) for c in range(consumers)]
    within = any(first > 0 for r in runs for _, first, _ in r)
    assert within == (consumers > 4)  # the split by samples is what ran for 6 consumers


def test_seeded_order(export):
    """The same seed and epoch give the same order (in-process and through 2 workers, run
    twice); another seed, or the next epoch, another order of the same windows."""
    def order(seed, epoch=0, workers=0):
        ds = WindowDataset(export, seed=seed, shuffle_buffer=4, fields=["audio"])
        ds.set_epoch(epoch)
        return _keys(ds, workers)

    a = order(1)
    assert a == order(1) and sorted(a) == ALL_KEYS
    assert order(1, workers=2) == order(1, workers=2)
    b, c = order(2), order(1, epoch=1)
    assert sorted(b) == sorted(c) == ALL_KEYS
    assert b != a and c != a


def test_export_bytes_identical_across_runs(tmp_path):
    """Two exports of the same windows are the same files, byte for byte."""
    names = write_export(tmp_path / "a", SHARD_BYTES)
    assert write_export(tmp_path / "b", SHARD_BYTES) == names
    for n in names:
        assert (tmp_path / "a" / n).read_bytes() == (tmp_path / "b" / n).read_bytes(), n


def test_collate_pads_audio():
    """collate_windows stacks the offsets and pads the audio of windows of 5334 and 5333
    samples to 5334 with a zero, giving their lengths."""
    ds_items = []
    for key, members in list(windows())[:2]:
        from capture_pipeline.exchange.shards import decode_window

        d = decode_window(members)
        ds_items.append({"key": key, "meta": d["meta"], "audio": torch.from_numpy(d["audio"].copy()),
                         "audio_frame_starts": torch.tensor(d["meta"]["audio_frame_starts"]),
                         "offsets": torch.from_numpy(d["offsets"].copy())})
    n = [len(x["audio"]) for x in ds_items]
    assert sorted(n) == [5333, 5334]
    b = collate_windows(ds_items)
    assert b["audio"].shape == (2, 5334) and b["audio_lengths"].tolist() == n
    short = int(np.argmin(n))
    assert b["audio"][short, -1] == 0 and torch.equal(b["audio"][short, :5333], ds_items[short]["audio"])
    assert b["offsets"].shape == (2, PREV + WINDOW, V, 3) and b["key"] == [x["key"] for x in ds_items]


# ------------------------------------------------------------------ bad input
def test_truncated_shard(export, tmp_path):
    """A shard cut short inside a member is a one-line InputError naming the shard and the
    member."""
    bad = tmp_path / "bad"
    bad.mkdir()
    for p in export.iterdir():
        data = p.read_bytes()
        (bad / p.name).write_bytes(data[:30000] if p.name == "shard-000001.tar" else data)
    with pytest.raises(InputError, match=r"^\S*bad/shard-000001.tar: member subj01-000\d+\.\S+: truncated") as e:
        list(WindowDataset(bad, shuffle_shards=False))
    assert "\n" not in str(e.value)


def test_missing_member(tmp_path):
    """A window whose offsets member is missing is a one-line InputError naming the shard
    and the member."""
    samples = list(windows())[:3]
    del samples[1][1]["subj01-000010.offsets.npy"]
    for name, data in pack_shards(samples):
        (tmp_path / name).write_bytes(data)
    with pytest.raises(InputError, match=r"shard-000000.tar: sample subj01-000010: missing member "
                                         r"subj01-000010.offsets.npy$"):
        list(WindowDataset(tmp_path))


def test_missing_shard_and_index(export, tmp_path):
    """A folder without index.json, and an index naming a shard that is not there, are
    InputErrors naming the file."""
    with pytest.raises(InputError, match=r"empty/index.json: not found"):
        WindowDataset(tmp_path / "empty")
    (tmp_path / "index.json").write_bytes((export / "index.json").read_bytes())
    with pytest.raises(InputError, match=r"/shard-00000\d.tar: not found \(index.json names it\)"):
        list(WindowDataset(tmp_path))


# ------------------------------------------------------------------ s3
def test_s3_through_moto(export, s3):
    """The export copied into a bucket of a local S3 server (moto) reads back through
    ``s3://`` as the same windows, bit for bit, as from the folder."""
    import fsspec

    bucket = s3.bucket()
    fs = fsspec.filesystem("s3")
    for p in sorted(export.iterdir()):
        fs.pipe_file(f"{bucket}/exports/subj01/{p.name}", p.read_bytes())
    remote = {w["key"]: w for w in WindowDataset(f"s3://{bucket}/exports/subj01", seed=3, shuffle_buffer=2)}
    local = {w["key"]: w for w in WindowDataset(export)}
    assert sorted(remote) == ALL_KEYS
    for k, w in local.items():
        for f in ("audio", "offsets", "textures"):
            assert torch.equal(remote[k][f], w[f]), (k, f)

