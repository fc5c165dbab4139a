"""Shared test fixtures: toy stages registered, small hand-made captures."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
# spawned workers (process pool, dask) import toy stages from here too
os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)


@pytest.fixture
def toy(monkeypatch):
    """Registry with the toy stages only (built-in stages not loaded)."""
    import importlib

    from capture_pipeline.engine import registry

    with registry.isolated():
        import tests.toy_stages as ts

        importlib.reload(ts)
        yield ts


def toy_workspace(tmp: Path, n_frames: int = 120, chunk: int = 30, extra: str = "") -> Path:
    (tmp / "cap").mkdir(parents=True, exist_ok=True)
    (tmp / "cap" / "a.txt").write_text("hello")
    (tmp / "cap" / "b.bin").write_bytes(bytes(range(256)))
    (tmp / "sess").mkdir(exist_ok=True)
    (tmp / "sess" / "x").write_text("x")
    (tmp / "workspace.toml").write_text(f"""
[workspace]
store = "store"
executor = "serial"

[rigs.r1]
session = "sess"

[subjects.s1]
capture = "cap"
rig = "r1"

[stages.toy_frames]
n_frames = {n_frames}
chunk_frames = {chunk}
{extra}
""")
    return tmp


def make_capture(root: Path, cams: int = 3, frames: int = 4, w: int = 32, h: int = 24,
                 fps: int = 60, sr: int = 48000, audio_frames: float | None = None, seed: int = 0) -> Path:
    """A tiny valid capture folder: random 8-bit PNG frames and a 16-bit stereo WAV.

    The content is a seeded pattern whose frame/camera identity is recoverable from the
    pixels (the red channel's mean encodes the frame number) so tests can check that
    the index points at the right files.
    """
    import cv2
    import soundfile as sf

    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    ids = [f"cam{i:02d}" for i in range(cams)]
    for ci, cid in enumerate(ids):
        d = root / "cameras" / cid
        d.mkdir(parents=True, exist_ok=True)
        for f in range(frames):
            img = rng.integers(0, 40, (h, w, 3), dtype=np.uint8)
            img[..., 0] = 10 * f + ci  # frame/camera signature
            cv2.imwrite(str(d / f"{f:06d}.png"), img[..., ::-1])
    n = int(round((frames if audio_frames is None else audio_frames) / fps * sr))
    t = np.arange(n) / sr
    sig = 0.3 * np.sin(2 * np.pi * 220 * t)
    sf.write(root / "audio.wav", np.stack([sig, sig], 1), sr, subtype="PCM_16")
    (root / "capture.json").write_text(json.dumps({
        "format": "lightstage-capture", "format_version": 1, "subject": "tiny", "fps": fps,
        "frame_count": frames, "resolution": [w, h], "transfer": "srgb", "bit_depth": 8,
        "cameras": [{"id": c, "serial": f"SN{i}"} for i, c in enumerate(ids)],
        "audio": {"file": "audio.wav", "offset_samples": 0}}, indent=1))
    return root


def store_snapshot(store_dir: Path) -> dict:
    """Relative path -> size of every file under a store (to prove it is unchanged)."""
    if not store_dir.exists():
        return {}
    return {p.relative_to(store_dir).as_posix(): p.stat().st_size for p in store_dir.rglob("*")
            if p.is_file() and "hashcache" not in p.name and "locks" not in p.parts}
