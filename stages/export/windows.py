"""The export's training shards: every subject's windows (``prev`` + ``window`` frames at the
export fps, their audio slice, mesh offsets / UV motion maps / textures), per split, packed
into WebDataset tar shards by :mod:`capture_pipeline.exchange.shards` (format: docs/shards.md).

Time base: a subject's frame ``000001`` is sample 0 of its ``enhanced_vocal.wav``; a window of
export frames ``[a, b)`` holds samples ``audio_bounds(a, b, fps, 16000)`` of it.  Which
frames go to which split: training IDs all of theirs, except Test-A IDs, whose frames after
``ceil(n / 100) // 2 * 100`` are ``test_a``; validation and Test-B IDs all of theirs.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.exchange import textalker
from capture_pipeline.schemas.mesh_sequence import MeshSequence
from stages.export.splits import test_a_train_frames

SAMPLE_RATE = 16000


def split_ranges(p, splits) -> list[tuple[str, int, int]]:
    """``(split, j0, j1)`` export-frame ranges of one subject."""
    name = splits.split_of(p.sid)
    if name == "train" and p.sid in splits.test_a:
        k = min(test_a_train_frames(p.n), p.n)
        return [r for r in (("train", 0, k), ("test_a", k, p.n)) if r[2] > r[1]]
    return [(name, 0, p.n)]


def window_starts(j0: int, j1: int, prev: int, window: int, stride: int) -> list[int]:
    """First frames of the windows inside ``[j0, j1)``: each window's context too."""
    step = stride or window
    return list(range(j0 + prev, j1 - window + 1, step))


def write_shards(res, inputs, cfg, plans, splits, surface, gmin, gmax) -> dict:
    """The ``shards/<split>/`` members; returns per split the windows and shards written."""
    from capture_pipeline.exchange.shards import audio_bounds, encode_window, pack_shards, window_key
    from stages.export.run import texture_png

    captures, meshes, textures = (inputs.per_subject(k) for k in ("capture", "meshes", "textures"))
    per_split: dict[str, list] = {}
    for p in plans:
        a16 = np.asarray(captures[p.sid].array("audio/audio_16k.npy"), dtype=np.float32)
        base = audio_bounds(p.start, p.start + 1, p.capture_fps, SAMPLE_RATE)[0]
        vocal = a16[base:]
        ms = MeshSequence(meshes[p.sid])
        idx = surface.vertex_index
        ref = ms.vertices_at(p.start)[idx]
        for split, j0, j1 in split_ranges(p, splits):
            for s in window_starts(j0, j1, cfg.prev, cfg.window, cfg.stride):
                js = range(s - cfg.prev, s + cfg.window)
                off = np.stack([ms.vertices_at(p.frame(j))[idx] - ref for j in js]).astype(np.float32)
                motion = (np.stack([textalker.motion_map(o.astype(np.float64), gmin, gmax, surface,
                                                         size=cfg.motion_size) for o in off])
                          if "motion" in cfg.shard_payload else None)
                tex = (np.stack([texture_png(textures[p.sid], p.frame(j), cfg.shard_texture_size)[1] for j in js])
                       if "textures" in cfg.shard_payload else None)
                a0, a1 = audio_bounds(js.start, js.stop, cfg.fps, SAMPLE_RATE)
                sample = encode_window(subject=p.sid, start=s, prev=cfg.prev, window=cfg.window, fps=cfg.fps,
                                       sample_rate=SAMPLE_RATE, audio=vocal[a0:a1],
                                       offsets=off if "offsets" in cfg.shard_payload else None,
                                       motion=motion, textures=tex, extra={
                                           "split": split, "offsets_from": "export frame 000001 (frame 0 here)",
                                           "vertices": "the export surface (template vertex_index)",
                                           "motion": "(d - gmin) / (gmax - gmin), stat_seq_diff_global.npy",
                                           "textures": "Textures_512 resized, 8-bit sRGB"})
                per_split.setdefault(split, []).append((window_key(p.sid, s), sample))
    doc = {}
    for split, samples in sorted(per_split.items()):
        names = []
        for name, data in pack_shards(samples, shard_bytes=cfg.shard_bytes):
            res.file(f"shards/{split}/{name}", data, media_type="application/x-tar")
            names.append(name)
        doc[split] = {"windows": len(samples), "shards": [n for n in names if n.endswith(".tar")]}
    return doc
