"""The VOCASET-layout package for FaceFormer / CodeTalker (``<out>/vocaset/``).

What their loaders read (FaceFormer ``data_loader.py``, CodeTalker's copy of it):
``wav/<name>.wav`` (librosa-loaded at 16 kHz), ``vertices_npy/<name>.npy`` ``(T, 3V)`` at
60 FPS (they keep every second frame), ``templates.pkl`` ``{subject: (V, 3)}`` (read with
``pickle.load(f, encoding="latin1")``, so protocol <= 4).  A name is
``<subject>_sentenceNN``: the subject is everything before the last ``_``, the sentence number
the last two characters, and the splits keep sentences 1..40 only; the ``.npy`` path is the
``.wav`` name with ``"wav"`` replaced by ``"npy"`` (every occurrence), so no subject may
contain ``wav``.

Sentences: the subject's speech cut at silences (:func:`sentences`): frames of 10 ms whose
RMS is more than ``silence_db`` below the loudest, or below -60 dBFS, are silent; a cut lies in the middle of
every silence of at least ``min_silence_s`` (the take's first and last sentences keep half of
that before and after their speech); a stretch longer than ``max_s`` is cut again at
its quietest frame, one shorter than ``min_s`` is merged into the sentence before it (the one
after it, for the first), or dropped when that would pass ``max_s``.  Cuts fall on 60 FPS frame boundaries and
each sentence's audio is exactly its frames' samples (:func:`capture_pipeline.exchange.shards.audio_bounds`).
"""

from __future__ import annotations

import io
import pickle

import numpy as np

from capture_pipeline.errors import ConfigError, InputError

#: FaceFormer's vocaset splits use sentences 1..40 (``range(1, 41)``); later ones are never read.
MAX_SENTENCES = 40
#: Below this RMS level (dB re full scale) a 10 ms frame is silent whatever the loudest is: a
#: room-noise floor (the simulator's is about -70 dBFS) never counts as speech.
SILENCE_FLOOR_DBFS = -60.0
#: VOCASET's own frame rate: the vertices are written at it, their loader halves it.
VOCASET_FPS = 60


def sentence_name(subject: str, k: int) -> str:
    """``<subject>_sentenceNN`` (``k`` from 1, two digits)."""
    if not 1 <= k <= 99:
        raise ValueError(f"sentence number {k} outside 1..99")
    return f"{subject}_sentence{k:02d}"


def check_subject_name(subject: str) -> None:
    """The rules their loaders put on a subject id (see the module docstring)."""
    if "wav" in subject or "npy" in subject:
        raise ConfigError(f"vocaset: subject '{subject}' contains 'wav' or 'npy': FaceFormer finds "
                          "the vertices by replacing 'wav' with 'npy' in the file name")
    if not subject or any(c in subject for c in "/.\\ "):
        raise ConfigError(f"vocaset: subject '{subject}' must be a plain file-name token (no '/', '.', spaces)")


def parse_name(name: str) -> tuple[str, int]:
    """How FaceFormer / CodeTalker read a name back: (subject, sentence number)."""
    stem = name.rsplit(".", 1)[0]
    return "_".join(stem.split("_")[:-1]), int(stem[-2:])


def _frame_rms_db(audio: np.ndarray, sr: int, hop_s: float) -> np.ndarray:
    hop = int(round(sr * hop_s))
    n = len(audio) // hop
    x = audio[: n * hop].astype(np.float64).reshape(n, hop)
    rms = np.sqrt((x * x).mean(axis=1) + 1e-20)
    return 20 * np.log10(rms / max(rms.max(), 1e-10)), 20 * np.log10(rms)


def sentences(audio: np.ndarray, sr: int, n_frames: int, fps: int = VOCASET_FPS, *,
              silence_db: float = 35.0, min_silence_s: float = 0.25, min_s: float = 1.0,
              max_s: float = 10.0, hop_s: float = 0.01) -> list[tuple[int, int]]:
    """Sentences as ``[start, stop)`` frame ranges at ``fps`` within ``n_frames`` frames of
    ``audio`` (mono, ``sr``, sample 0 at frame 0's instant); see the module docstring."""
    if audio.ndim != 1:
        raise ValueError(f"sentences: audio must be (N,), got {audio.shape}")
    db, dbfs = _frame_rms_db(audio, sr, hop_s)
    loud = (db > -silence_db) & (dbfs > SILENCE_FLOOR_DBFS)
    # silent runs -> cut points at their middles (in hops)
    cuts = [0]
    i, n = 0, len(loud)
    while i < n:
        if loud[i]:
            i += 1
            continue
        j = i
        while j < n and not loud[j]:
            j += 1
        if i > 0 and j < n and (j - i) * hop_s >= min_silence_s:
            cuts.append((i + j) // 2)
        i = j
    cuts.append(n)
    segs = [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a and loud[a:b].any()]
    if segs:  # the take's leading and trailing silence: kept as far as a cut would keep it
        pad = int(round(min_silence_s / 2 / hop_s))
        on = np.flatnonzero(loud)
        segs[0] = (max(segs[0][0], int(on[0]) - pad), segs[0][1])
        segs[-1] = (segs[-1][0], min(segs[-1][1], int(on[-1]) + 1 + pad))
    # too long: cut again at the quietest hop near the middle half
    out: list[tuple[int, int]] = []
    max_h, min_h = int(max_s / hop_s), int(np.ceil(min_s / hop_s))
    stack = segs[::-1]
    while stack:
        a, b = stack.pop()
        if b - a <= max_h:
            out.append((a, b))
            continue
        lo, hi = a + (b - a) // 4, a + 3 * (b - a) // 4
        c = lo + int(np.argmin(db[lo:hi]))
        stack += [(c, b), (a, c)]
    # too short: merge with the neighbour across the shorter gap, else drop
    merged: list[tuple[int, int]] = []
    for a, b in out:
        if merged and (b - a < min_h or merged[-1][1] - merged[-1][0] < min_h) and b - merged[-1][0] <= max_h:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    merged = [(a, b) for a, b in merged if b - a >= min_h]
    # hops -> frames (floor at the start, the stop the next sentence's start)
    frames = []
    for a, b in merged:
        f0 = int(np.floor(a * hop_s * fps))
        f1 = min(int(np.floor(b * hop_s * fps)), n_frames)
        if f1 - f0 >= int(np.ceil(min_s * fps)):
            frames.append((f0, f1))
    return frames


def templates_pkl(templates: dict[str, np.ndarray]) -> bytes:
    """``templates.pkl``: ``{subject: (V, 3) float64}`` pickled with protocol 4 (their
    ``pickle.load(..., encoding='latin1')`` reads protocols up to 4 on Python 3.8+)."""
    buf = io.BytesIO()
    pickle.dump({k: np.asarray(v, dtype=np.float64) for k, v in sorted(templates.items())}, buf, protocol=4)
    return buf.getvalue()


def region_txt(indices: np.ndarray) -> bytes:
    """``regions/lve.txt`` / ``fdd.txt``: 0-based vertex indices, ``", "``-separated."""
    idx = np.asarray(indices, dtype=np.int64)
    if idx.ndim != 1 or not len(idx):
        raise ValueError("region_txt: expected a non-empty (K,) index array")
    return (", ".join(str(int(i)) for i in idx) + "\n").encode()


def vertices_npy(frames: np.ndarray, scale: float) -> bytes:
    """``(T, V, 3)`` -> ``(T, 3V)`` float32 ``.npy`` bytes, times ``scale`` (mm -> m: 0.001)."""
    f = np.asarray(frames)
    if f.ndim != 3 or f.shape[2] != 3:
        raise ValueError(f"vertices_npy: expected (T, V, 3), got {f.shape}")
    buf = io.BytesIO()
    np.save(buf, (f.astype(np.float64) * scale).astype(np.float32).reshape(len(f), -1), allow_pickle=False)
    return buf.getvalue()


def write_vocaset(res, inputs, cfg, plans, splits, template, surface) -> dict:
    """The ``vocaset/`` members of every subject; returns the split document
    (FaceFormer's ``--train_subjects`` / ``--val_subjects`` / ``--test_subjects`` and the
    sentences, with those dropped past 40)."""
    from capture_pipeline.exchange.audio import write_wav
    from capture_pipeline.exchange.shards import audio_bounds
    from capture_pipeline.schemas.mesh_sequence import MeshSequence
    from stages.export import LIP_REGIONS, UPPER_FACE_REGIONS

    sr = 16000
    captures, meshes = inputs.per_subject("capture"), inputs.per_subject("meshes")
    templates, doc = {}, {"sentences": {}, "dropped": {}}
    idx = surface.vertex_index
    for p in plans:
        check_subject_name(p.sid)
        ms = MeshSequence(meshes[p.sid])
        # capture frames from the reference on (60 FPS captures), as far as the meshes go
        n60 = min(p.n * p.step, ms.first_frame + ms.n_frames - p.start)
        if p.capture_fps != VOCASET_FPS:
            raise InputError(f"vocaset: subject '{p.sid}': capture at {p.capture_fps} FPS, VOCASET "
                             f"is {VOCASET_FPS} FPS")
        a16 = np.asarray(captures[p.sid].array("audio/audio_16k.npy"), dtype=np.float32)
        base = audio_bounds(p.start, p.start + 1, VOCASET_FPS, sr)[0]
        audio = a16[base:audio_bounds(p.start, p.start + n60, VOCASET_FPS, sr)[1]]
        segs = sentences(audio, sr, n60, VOCASET_FPS, silence_db=cfg.silence_db,
                         min_silence_s=cfg.min_silence_s, min_s=cfg.sentence_s[0], max_s=cfg.sentence_s[1])
        templates[p.sid] = ms.vertices_at(p.start)[idx].astype(np.float64) * cfg.vocaset_scale
        kept = segs[:MAX_SENTENCES]
        doc["dropped"][p.sid] = [[p.start + a, p.start + b] for a, b in segs[MAX_SENTENCES:]]
        doc["sentences"][p.sid] = []
        for k, (a, b) in enumerate(kept, start=1):
            name = sentence_name(p.sid, k)
            s0, s1 = audio_bounds(p.start + a, p.start + b, VOCASET_FPS, sr)
            res.file(f"vocaset/wav/{name}.wav", write_wav(None, a16[s0:s1], sr, 16), media_type="audio/wav")
            verts = np.stack([ms.vertices_at(p.start + f)[idx] for f in range(a, b)])
            res.file(f"vocaset/vertices_npy/{name}.npy", vertices_npy(verts, cfg.vocaset_scale))
            doc["sentences"][p.sid].append({"name": name, "capture_frames": [p.start + a, p.start + b],
                                            "seconds": round((b - a) / VOCASET_FPS, 3)})
    res.file("vocaset/templates.pkl", templates_pkl(templates))
    regions = {n: i for i, n in enumerate(template.region_names)}
    sub = template.regions[idx]
    for fname, names in (("lve", LIP_REGIONS), ("fdd", UPPER_FACE_REGIONS)):
        sel = np.flatnonzero(np.isin(sub, [regions[n] for n in names if n in regions]))
        res.file(f"vocaset/regions/{fname}.txt", region_txt(sel), media_type="text/plain")
    doc.update({"train_subjects": " ".join(splits.train), "val_subjects": " ".join(splits.val),
                "test_subjects": " ".join(splits.test_b), "fps": VOCASET_FPS,
                "unit": f"{cfg.vocaset_scale} m per mm of the template"
                        if cfg.vocaset_scale != 0.001 else "metres"})
    return doc
