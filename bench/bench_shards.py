"""Training-shard benchmark (issue 14): shard bytes per second of speech for each payload,
and windows/s read through a DataLoader with 2 workers.

Windows: 25 frames of context + 100 frames (T = 125) at 30 fps with their 16 kHz audio
(T frames = 66 667 samples); windows follow one another every 100 frames, so one window
is 100 / 30 = 3.33 s of speech and the context frames are stored twice.  Payloads:
``offsets`` (float32 (T, 11 248, 3) mm: the ICT head's vertex count), ``motion`` maps
(float32 (T, S, S, 3), S = 128 and 256), ``textures`` (uint8 (T, R, R, 3) PNG frames, R =
256 and 512, and as one NPY).  Textures are the default template's albedo
(capture_pipeline/assets/templates/ict/albedo.png) resized to R, plus seeded per-frame
noise of -1..+1 code (a real texture's frame-to-frame change is of that order; real
captures' PNG sizes will differ); float arrays are seeded random values (NPY is stored
uncompressed, so their content does not change the bytes).  Bytes/s of speech = a window's
bytes in a shard / 3.33 s.

Read speed: for three payloads (audio + offsets; + textures 256; + textures 512) N windows
are packed into two shards in a temporary folder and read through
``DataLoader(WindowDataset(folder, shuffle_buffer=4), batch_size=None, num_workers=2,
persistent_workers=True)``, decoding every member, for two epochs: the first (``_cold``)
starts the workers, the second is the figure reported.  The shards were just written, so
they come from the page cache (disk and network speed are not measured).  Also timed:
encoding a window (what the export stage pays) and the texture PNGs at libdeflate levels 6
and 9 (the level shards.PNG_LEVEL picks).

Writes bench/results/shards.json.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import peak_rss_mib, write

ROOT = Path(__file__).resolve().parents[1]
FPS, SR, PREV, WINDOW, V = 30, 16000, 25, 100, 11248
T = PREV + WINDOW
SPEECH_S = WINDOW / FPS


def textures(R: int, rng: np.random.Generator) -> np.ndarray:
    import cv2

    from capture_pipeline.exchange.images import read_image

    albedo = read_image(ROOT / "capture_pipeline/assets/templates/ict/albedo.png")[..., :3]
    base = cv2.resize(albedo, (R, R), interpolation=cv2.INTER_AREA).astype(np.int16)
    noise = rng.integers(-1, 2, (T, R, R, 3), dtype=np.int16)
    return np.clip(base[None] + noise, 0, 255).astype(np.uint8)


def make_window(start: int, rng: np.random.Generator, *, offsets=False, motion=0, tex=0, tex_format="png",
                tex_frames=None) -> dict[str, bytes]:
    from capture_pipeline.exchange.shards import audio_bounds, encode_window

    s0, s1 = audio_bounds(start - PREV, start + WINDOW, FPS, SR)
    return encode_window(
        subject="bench", start=start, prev=PREV, window=WINDOW, fps=FPS, sample_rate=SR,
        audio=rng.standard_normal(s1 - s0, dtype=np.float32) * 0.1,
        offsets=rng.standard_normal((T, V, 3), dtype=np.float32) if offsets else None,
        motion=rng.standard_normal((T, motion, motion, 3), dtype=np.float32) if motion else None,
        textures=(tex_frames if tex_frames is not None else textures(tex, rng)) if tex else None,
        texture_format=tex_format)


PAYLOADS = {  # name -> make_window options
    "audio": {},
    "audio+offsets": {"offsets": True},
    "audio+motion128": {"motion": 128},
    "audio+motion256": {"motion": 256},
    "audio+offsets+tex256": {"offsets": True, "tex": 256},
    "audio+offsets+tex512": {"offsets": True, "tex": 512},
    "audio+offsets+tex256npy": {"offsets": True, "tex": 256, "tex_format": "npy"},
}
#: payload -> windows packed and read back through the DataLoader
READ = {"audio+offsets": 24, "audio+offsets+tex256": 16, "audio+offsets+tex512": 8}


def sizes() -> dict:
    from capture_pipeline.exchange.shards import sample_tar_bytes

    rng = np.random.default_rng(0)
    out = {}
    tex = {R: textures(R, rng) for R in (256, 512)}
    for name, opts in PAYLOADS.items():
        t0 = time.perf_counter()
        members = make_window(PREV, rng, **opts, tex_frames=tex.get(opts.get("tex")))
        enc = time.perf_counter() - t0  # the window's encoding (and its random float arrays)
        b = sample_tar_bytes(members)
        out[name] = {"window_bytes": b, "bytes_per_s_speech": round(b / SPEECH_S),
                     "mb_per_hour_speech": round(b / SPEECH_S * 3600 / 1e6, 1), "encode_s": round(enc, 3),
                     "members": len(members)}
    return out


def png_levels() -> dict:
    import deflate  # noqa: F401  (libdeflate, the encoder encode_png_up uses)

    from capture_pipeline.exchange.png import encode_png_up

    rng = np.random.default_rng(1)
    out = {}
    for R in (256, 512):
        frames = textures(R, rng)[:10]
        for level in (6, 9):
            t0 = time.perf_counter()
            n = sum(len(encode_png_up(f, level)) for f in frames)
            out[f"tex{R}_level{level}"] = {"bytes_per_frame": n // 10,
                                           "s_per_frame": round((time.perf_counter() - t0) / 10, 5)}
    return out


def read_speed(name: str, n: int) -> dict:
    import torch
    from torch.utils.data import DataLoader

    from capture_pipeline.dataset import WindowDataset
    from capture_pipeline.exchange.shards import pack_shards, sample_tar_bytes

    rng = np.random.default_rng(2)
    opts = PAYLOADS[name]
    tex = textures(opts["tex"], rng) if opts.get("tex") else None  # one set of frames for all windows
    first = make_window(PREV, rng, **opts, tex_frames=tex)
    shard_bytes = (n // 2) * sample_tar_bytes(first) + 2 * 10240  # two shards: one per worker
    folder = Path(tempfile.mkdtemp(prefix="bench_shards_"))
    try:
        t0 = time.perf_counter()

        def samples():
            yield f"bench-{PREV:06d}", first
            for i in range(1, n):
                start = PREV + i * WINDOW
                yield f"bench-{start:06d}", make_window(start, rng, **opts, tex_frames=tex)

        total = 0
        for sname, data in pack_shards(samples(), shard_bytes=shard_bytes):
            (folder / sname).write_bytes(data)
            total += len(data)
        write_s = time.perf_counter() - t0
        ds = WindowDataset(folder, seed=0, shuffle_buffer=4)
        loader = DataLoader(ds, batch_size=None, num_workers=2, persistent_workers=True)
        read_s = []
        for _epoch in range(2):  # the first starts the workers (and loads the compiled PNG unfilter)
            t0 = time.perf_counter()
            count = 0
            for w in loader:
                count += 1
                assert w["offsets"].shape == (T, V, 3) and w["offsets"].dtype == torch.float32
            read_s.append(time.perf_counter() - t0)
            assert count == n
        del loader
    finally:
        shutil.rmtree(folder)
    warm = read_s[1]
    return {"windows": n, "shards": len(ds.shards), "shard_bytes_total": total, "pack_and_write_s": round(write_s, 2),
            "read_s_cold": round(read_s[0], 2), "read_s": round(warm, 2), "windows_per_s": round(n / warm, 2),
            "windows_per_s_cold": round(n / read_s[0], 2), "mb_per_s": round(total / warm / 1e6, 1),
            "speech_s_per_s": round(n * SPEECH_S / warm, 1)}


def main() -> None:
    t_all = time.perf_counter()
    load = os.getloadavg()  # the machine is shared: a busy one reads slower
    result = {
        "input": {"fps": FPS, "sample_rate": SR, "prev": PREV, "window": WINDOW, "frames": T, "vertices": V,
                  "speech_s_per_window": round(SPEECH_S, 3), "dataloader_workers": 2},
        "sizes": sizes(),
        "png_levels": png_levels(),
        "read": {name: read_speed(name, n) for name, n in READ.items()},
    }
    result["seconds"] = round(time.perf_counter() - t_all, 1)
    result["load_average_1min"] = {"start": round(load[0], 2), "end": round(os.getloadavg()[0], 2)}
    result["peak_rss_mib"] = round(peak_rss_mib(), 1)
    result["peak_rss_mib_workers"] = round(peak_rss_mib(children=True), 1)
    write("shards", result)


if __name__ == "__main__":
    main()
