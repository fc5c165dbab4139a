"""The export stage's work: every subject's frame plan, the dataset-wide motion range, the
per-frame members (chunks) and the per-subject and dataset members (finalize)."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from typing import TYPE_CHECKING

import blake3
import numpy as np

from capture_pipeline.engine import progress
from capture_pipeline.engine.stage import Result
from capture_pipeline.errors import InputError
from capture_pipeline.exchange import textalker
from capture_pipeline.exchange.template import template_from_raw as load_template
from capture_pipeline.schemas.mesh_sequence import MeshSequence
from capture_pipeline.schemas.texture import read_blended, texture_frames
from stages.export.splits import Splits, assign_splits

if TYPE_CHECKING:
    from stages.export import Config

SCHEMA = "training_export"
SAMPLE_RATE = 16000


@dataclass(frozen=True)
class SubjectPlan:
    """One subject's exported frames: ``n`` frames at the export fps, frame ``j`` (folder
    ``j + 1``) the capture frame ``start + j * step``; ``root`` its TexTalker root."""

    sid: str
    root: str
    start: int
    step: int
    n: int
    capture_fps: int

    def frame(self, j: int) -> int:
        return self.start + j * self.step

    def prefix(self) -> str:
        return f"textalker/{self.root}/{self.sid}"


def _reference(cfg: Config, sid: str) -> int | None:
    for r in cfg.reference_frames:
        k, v = r.split("=", 1)
        if k == sid:
            return int(v)
    return None


def splits_of(cfg: Config, subjects: list[str]) -> Splits:
    return assign_splits(subjects, val=tuple(cfg.val), test_b=tuple(cfg.test_b), val_fraction=cfg.val_fraction,
                         test_b_fraction=cfg.test_b_fraction, seed=cfg.split_seed,
                         max_train_ids=cfg.max_train_ids)


def plans(inputs, cfg: Config) -> tuple[list[SubjectPlan], Splits]:
    """Every subject's plan (sorted by id) and the splits; one line naming the subject and
    what is missing when a subject cannot be exported."""
    meshes, textures, captures = (inputs.per_subject(k) for k in ("meshes", "textures", "capture"))
    subs = sorted(meshes)
    for sid in cfg.reference_frames:
        if sid.split("=", 1)[0] not in subs:
            raise InputError(f"export: reference_frames names subject '{sid.split('=', 1)[0]}', "
                             f"not in the dataset ({', '.join(subs)})")
    splits = splits_of(cfg, subs)
    out = []
    for sid in subs:
        if "audio/audio_16k.npy" not in captures[sid].members():
            raise InputError(f"export: subject '{sid}': its capture has no audio (ingested with "
                             f"ingest.audio = \"optional\"); the dataset pairs every frame with speech: "
                             f"add the capture's audio.wav or leave the subject out")
        a = meshes[sid].attrs
        first, n_mesh = int(a.get("first_frame", 0)), int(a["n_frames"])
        cap = captures[sid].attrs
        fps = int(round(float(cap["fps"])))
        if fps % cfg.fps:
            raise InputError(f"export: subject '{sid}': capture at {fps} FPS cannot be exported at "
                             f"{cfg.fps} FPS (not a whole number of capture frames a frame)")
        step = fps // cfg.fps
        tex = set(texture_frames(textures[sid]))
        start = _reference(cfg, sid)
        start = first if start is None else start
        if not first <= start < first + n_mesh or start not in tex:
            raise InputError(f"export: subject '{sid}': reference frame {start} has no aligned mesh "
                             f"(frames {first}..{first + n_mesh - 1}) or no blended texture")
        n = 0
        while (start + n * step < first + n_mesh) and (start + n * step) in tex:
            n += 1
        n_audio = int(captures[sid].array("audio/audio_16k.npy").shape[0])
        audio_frames = (n_audio - _audio_sample(start, fps)) * cfg.fps // SAMPLE_RATE
        n = min(n, int(audio_frames))
        if n < cfg.min_frames:
            raise InputError(f"export: subject '{sid}': {n} frames at {cfg.fps} FPS ({n / cfg.fps:.2f} s) "
                             f"from capture frame {start}, fewer than min_frames = {cfg.min_frames} "
                             f"(TexTalker's Test-A rule needs {cfg.min_frames}); record a longer take or "
                             f"leave the subject out")
        out.append(SubjectPlan(sid, splits.root_of(sid), start, step, n, fps))
    return out, splits


def _audio_sample(capture_frame: int, fps: int) -> int:
    """First 16 kHz sample of a capture frame (sample s belongs to frame floor(s fps / sr))."""
    from capture_pipeline.exchange.shards import audio_bounds

    return audio_bounds(capture_frame, capture_frame + 1, fps, SAMPLE_RATE)[0]


def n_frames(inputs, cfg: Config) -> int:
    ps, _ = plans(inputs, cfg)
    return sum(p.n for p in ps)


def _segments(ps: list[SubjectPlan], frames: range):
    """(plan, export frames j) pieces of a global frame range."""
    base = 0
    for p in ps:
        lo, hi = max(frames.start, base), min(frames.stop, base + p.n)
        if lo < hi:
            yield p, range(lo - base, hi - base)
        base += p.n


def _surface(inputs):
    t = load_template(inputs.get("template"))
    return t, textalker.export_surface(t)


def surface_digest(surface) -> str:
    """Content digest of an export surface (its vertices, UVs and faces as written)."""
    h = blake3.blake3(np.ascontiguousarray(surface.vertex_index, dtype=np.int64).tobytes())
    h.update((surface.attrs_text + surface.faces_text).encode())
    return h.hexdigest()


def _check_topology(t, ms: MeshSequence, sid: str) -> None:
    if ms.n_vertices != t.n_vertices:
        raise InputError(f"export: subject '{sid}': meshes have {ms.n_vertices} vertices, template "
                         f"{t.name!r} {t.n_vertices}: align must run on the template's topology")


def subject_range(inputs, cfg: Config, p: SubjectPlan, surface) -> np.ndarray:
    """``(2, 3)``: per axis min and max of the surface's offsets from frame 000001 over
    frames 2..N of one subject, memoised by content (every chunk needs every subject's)."""
    from stages.export import VERSION

    view = inputs.per_subject("meshes")[p.sid]
    key = blake3.blake3(json.dumps({"export_range": VERSION, "meshes": view.id, "start": p.start,
                                    "step": p.step, "n": p.n, "surface": surface_digest(surface)},
                                   sort_keys=True).encode()).hexdigest()

    def build() -> bytes:
        ms = MeshSequence(view)
        idx = surface.vertex_index
        ref = ms.vertices_at(p.start)[idx].astype(np.float64)
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for j in range(1, p.n):
            d = ms.vertices_at(p.frame(j))[idx] - ref
            lo, hi = np.minimum(lo, d.min(0)), np.maximum(hi, d.max(0))
        buf = io.BytesIO()
        np.save(buf, np.stack([lo, hi]), allow_pickle=False)
        return buf.getvalue()

    m = inputs.memo.get(key, build, schema="export_range", name="range.npy")
    return np.load(io.BytesIO(m.bytes()))


def global_range(inputs, cfg: Config, ps: list[SubjectPlan], surface) -> tuple[np.ndarray, np.ndarray]:
    """Dataset-wide per-axis ``gmin``, ``gmax`` (every subject, frames 2..N)."""
    r = np.stack([subject_range(inputs, cfg, p, surface) for p in ps])
    gmin, gmax = r[:, 0].min(0), r[:, 1].max(0)
    if np.any(gmax <= gmin):
        raise InputError(f"export: the meshes do not move along axis {int(np.argmax(gmax <= gmin))} "
                         "over the whole dataset: the motion maps' normalisation is undefined")
    return gmin, gmax


def texture_png(view, frame: int, size: int) -> tuple[bytes, np.ndarray]:
    """A blended texture at ``size`` (area mean in linear light), 8-bit sRGB PNG, and its array."""
    import cv2

    from capture_pipeline.exchange.images import encode_png
    from capture_pipeline.imaging.colour import to_srgb8

    tex = read_blended(view, frame)
    if tex.shape[0] != size:
        tex = cv2.resize(tex, (size, size), interpolation=cv2.INTER_AREA)
    rgb = to_srgb8(tex)
    return encode_png(rgb, compression=6), rgb


def run_chunk(inputs, cfg: Config, frames: range) -> Result:
    """The per-frame members of the chunk's export frames: OBJ, motion map (not for 000001),
    texture."""
    ps, _ = plans(inputs, cfg)
    t, surface = _surface(inputs)
    gmin, gmax = global_range(inputs, cfg, ps, surface)
    res = Result(schema=SCHEMA)
    meshes, textures = inputs.per_subject("meshes"), inputs.per_subject("textures")
    work = [(p, j) for p, js in _segments(ps, frames) for j in js]
    seqs: dict[str, tuple[MeshSequence, np.ndarray]] = {}
    for p, j in progress.track(work, f"export frames {frames.start}..{frames.stop - 1}"):
        if p.sid not in seqs:
            ms = MeshSequence(meshes[p.sid])
            _check_topology(t, ms, p.sid)
            seqs = {p.sid: (ms, ms.vertices_at(p.start)[surface.vertex_index])}
        ms, ref = seqs[p.sid]
        v = ms.vertices_at(p.frame(j))[surface.vertex_index]
        f = f"{j + 1:06d}"
        res.file(f"{p.prefix()}/Models/{f}/face_aligned.obj", textalker.face_obj(v, surface).encode(),
                 media_type="model/obj")
        if j > 0:
            # as TexTalker's loader differences them: float64 of the float32 positions
            mm = textalker.motion_map(v.astype(np.float64) - ref.astype(np.float64), gmin, gmax, surface,
                                      size=cfg.motion_size)
            res.file(f"{p.prefix()}/Models/{f}/diff.npy", _npy(mm))
        png, _ = texture_png(textures[p.sid], p.frame(j), cfg.texture_size)
        res.file(f"{p.prefix()}/Textures_512/{f}/face.png", png, media_type="image/png")
    res.attrs = {"frames": [frames.start, frames.stop]}
    return res


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def finalize(inputs, cfg: Config, chunks: list) -> Result:
    """Audio, assets, splits, VOCASET, shards, ``export.json`` and the report."""
    from capture_pipeline.exchange.audio import write_wav
    from capture_pipeline.exchange.shards import audio_bounds
    from stages.export import qa

    ps, splits = plans(inputs, cfg)
    t, surface = _surface(inputs)
    gmin, gmax = global_range(inputs, cfg, ps, surface)
    captures, meshes = inputs.per_subject("capture"), inputs.per_subject("meshes")
    res = Result(schema=SCHEMA)
    subjects = []
    for p in ps:
        a16 = np.asarray(captures[p.sid].array("audio/audio_16k.npy"), dtype=np.float32)
        s0 = audio_bounds(p.start, p.start + 1, p.capture_fps, SAMPLE_RATE)[0]
        s1 = audio_bounds(p.start, p.start + p.n * p.step, p.capture_fps, SAMPLE_RATE)[1]
        res.file(f"{p.prefix()}/Records/enhanced_vocal.wav", write_wav(None, a16[s0:s1], SAMPLE_RATE, 16),
                 media_type="audio/wav")
        subjects.append({"id": p.sid, "root": p.root, "split": splits.split_of(p.sid),
                         "style_code": splits.style_code(p.sid), "frames": p.n, "fps": cfg.fps,
                         "reference_capture_frame": p.start, "capture_fps": p.capture_fps,
                         "audio_samples": int(s1 - s0), "audio_s": round((s1 - s0) / SAMPLE_RATE, 4),
                         "video_s": round(p.n / cfg.fps, 4), "mesh_artifact": meshes[p.sid].id})
    scale = 1.0  # TexTalker's map script ignores it and inference divides by it (docs/textalker-format.md)
    res.file("textalker/assets/template.obj", textalker.template_obj(surface).encode(), media_type="model/obj")
    res.file("textalker/assets/stat_seq_diff_global.npy", textalker.stat_dict(gmin, gmax, scale))
    res.file("textalker/assets/face_only_diff.npy", textalker.face_only_diff(surface))
    res.file("textalker/assets/uv_diff.txt", textalker.uv_diff_txt(surface).encode())
    split_doc = splits_doc(cfg, ps, splits)
    res.json("textalker/splits.json", split_doc)
    if cfg.vocaset:
        from stages.export.vocaset import write_vocaset

        split_doc["vocaset"] = write_vocaset(res, inputs, cfg, ps, splits, t, surface)
        res.json("vocaset/splits.json", split_doc["vocaset"])
        for s in subjects:
            s["sentences"] = len(split_doc["vocaset"]["sentences"][s["id"]])
            s["sentences_dropped"] = len(split_doc["vocaset"]["dropped"][s["id"]])
    if cfg.shards:
        from stages.export.windows import write_shards

        split_doc["shards"] = write_shards(res, inputs, cfg, ps, splits, surface, gmin, gmax)
    res.json("export.json", {"subjects": subjects, "gmin": gmin.tolist(), "gmax": gmax.tolist(),
                             "scale": scale, "fps": cfg.fps, "surface_vertices": int(len(surface.vertex_index)),
                             "template": t.name, "splits": split_doc})
    res.attrs = {"subjects": [p.sid for p in ps], "frames": int(sum(p.n for p in ps)), "fps": cfg.fps}
    qa.report(res, inputs, cfg, ps, splits, surface, gmin, gmax, chunks, subjects)
    return res


def splits_doc(cfg: Config, ps: list[SubjectPlan], splits: Splits) -> dict:
    """``splits.json``: the ids of each split, their roots, and Test-A's frames per ID."""
    from stages.export.splits import ROOTS, test_a_train_frames

    n = {p.sid: p.n for p in ps}
    return {"roots": ROOTS, "train": list(splits.train), "val": list(splits.val), "test_b": list(splits.test_b),
            "test_a": {s: {"train_frames": [1, test_a_train_frames(n[s])],
                           "test_frames": [test_a_train_frames(n[s]) + 1, n[s]]} for s in splits.test_a},
            "style_codes": {s: splits.style_code(s) for s in splits.train},
            "rule": "TexTalker trains the last ten IDs of TexTalkData (sorted) on frames "
                    "1..ceil(n/100)//2*100; the rest of their speech is Test-A"}
