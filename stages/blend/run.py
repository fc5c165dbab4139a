"""The blend stage's orchestration: the texture's frames, the inputs' checks, the subject's
tone (once, through ``inputs.memo``), one chunk of frames (:func:`run_chunk`) and
:func:`finalize` (the tone and the QA report)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import blake3
import numpy as np

from capture_pipeline.engine import progress
from capture_pipeline.engine.stage import Result
from capture_pipeline.errors import InputError
from capture_pipeline.exchange.template import template_from_raw as load_template
from capture_pipeline.schemas.mesh_sequence import MeshSequence
from capture_pipeline.schemas.template import Template
from capture_pipeline.schemas.texture import read_texture, read_texture_planes, texture_frames
from stages.blend.kernels import Blender, auto_levels, feathered_mask, log_template
from stages.blend.tone import skin_texels, subject_tone, to_grid, tone_albedo

if TYPE_CHECKING:
    from stages.blend import Config

SCHEMA = "blended_texture"
#: The blended EXRs' layout: tiles of 64 (the texture stage's).  The tiles beyond the
#: blend's reach hold the same template bits in every frame and are deflated once per
#: chunk of frames (45 % of the tiles of the ICT layout at 8K: 1.4 against 2.4 CPU-s a
#: frame); every 16-line scanline block of that layout reaches the face.
EXR_TILE = 64
#: Their libdeflate level: 1 costs 0.55 CPU-s less than the default 4 on the 8K bench frame
#: (1.85 against 2.45 CPU-s) for a file 5% larger (44.9 against 42.6 MiB).
EXR_LEVEL = 1


def rgba_of(planes: np.ndarray, names) -> np.ndarray:
    """Half planes named ``names`` -> ``(R, R, 4)`` float32 R, G, B, A (the QA frame's)."""
    return np.stack([planes[list(names).index(c)] for c in "RGBA"], axis=-1).astype(np.float32)


def check_layout(t: Template, ms: MeshSequence) -> None:
    """The texture's layout (its meshes' UVs) must be the template's: one line naming what
    differs."""
    where = f"meshes: the texture's UV layout differs from template {t.name!r}'s"
    if ms.n_vertices != t.n_vertices:
        raise InputError(f"meshes: {ms.n_vertices} vertices per frame, template {t.name!r} has "
                         f"{t.n_vertices}: the texture must be in the template's topology")
    if ms.face_uvs.shape != t.face_uvs.shape or not np.array_equal(ms.face_uvs, t.face_uvs):
        raise InputError(f"{where}: face_uvs {ms.face_uvs.shape} vs {t.face_uvs.shape} "
                         "(another UV topology)")
    if ms.uvs.shape != t.uvs.shape:
        raise InputError(f"{where}: uvs {ms.uvs.shape} vs {t.uvs.shape}")
    err = float(np.abs(ms.uvs - t.uvs).max()) if len(t.uvs) else 0.0
    if err > 1e-5:
        raise InputError(f"{where}: uvs differ by up to {err:.3g} (packed UV units; expected <= 1e-5)")


def levels_for(cfg: Config, R: int) -> int:
    return auto_levels(R) if cfg.levels == 0 else max(cfg.levels, 0)


def n_frames(inputs, cfg: Config) -> int:
    return len(texture_frames(inputs["texture"]))


def _template_digest(t: Template) -> str:
    h = blake3.blake3()
    for a in (t.albedo, t.alpha, t.regions, t.uvs, t.face_uvs, t.faces, t.vertices, t.landmarks68):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@dataclass
class Tone:
    """The subject's tone and the toned template albedo (``(S, S, 3)`` float32 linear)."""

    doc: dict
    toned: np.ndarray


def tone(inputs, cfg: Config, t: Template) -> Tone:
    """The subject's tone (``tone.json``), estimated once per texture artifact, template and
    tone options (memoised by content), and the template albedo toned to it."""
    from capture_pipeline.engine.stage import config_to_dict
    from stages.blend import VERSION
    from stages.blend.tone import delta_e, lab_of, robust_stats

    view = inputs["texture"]
    opts = {k: v for k, v in config_to_dict(cfg).items()
            if k.startswith("tone") or k in ("skin_regions", "exclude_landmark_mm", "match_contrast",
                                              "contrast_range", "skin_de")}
    key = blake3.blake3(json.dumps({"blend_tone": VERSION, "texture": view.id, "template": _template_digest(t),
                                    "options": opts}, sort_keys=True).encode()).hexdigest()
    albedo = t.albedo_linear()

    def build() -> bytes:
        frames = texture_frames(view)
        pick = sorted(set(np.linspace(0, len(frames) - 1, min(cfg.tone_frames, len(frames))).round().astype(int)))
        G = min(cfg.tone_grid, read_texture(view, frames[0]).shape[0])
        idx = skin_texels(t, G, cfg)
        samples = []
        for i in pick:
            tex = read_texture(view, frames[i])
            samples.append((to_grid(tex[:, :, :3], G), to_grid(tex[:, :, 3], G)))
        subj, used = subject_tone(samples, idx, cfg.tone_min_coverage)
        if subj["median"] is None:
            raise InputError(f"texture: no skin texel has coverage >= {cfg.tone_min_coverage} in frames "
                             f"{[frames[i] for i in pick]}: the subject's tone cannot be estimated")
        sel = idx[used]
        tpl = robust_stats(lab_of(to_grid(albedo, G).reshape(-1, 3)[sel]))
        toned, contrast = tone_albedo(albedo, tpl, subj, cfg)
        after = robust_stats(lab_of(to_grid(toned, G).reshape(-1, 3)[sel]))
        doc = {"subject": subj, "template_before": tpl, "template_after": after, "contrast": contrast,
               "frames": [frames[i] for i in pick], "grid": G, "n_skin_texels": int(len(sel)),
               "de2000_before": float(delta_e(np.array(tpl["median"]), np.array(subj["median"]))),
               "de2000_after": float(delta_e(np.array(after["median"]), np.array(subj["median"])))}
        return json.dumps(doc, sort_keys=True).encode()

    m = inputs.memo.get(key, build, schema="blend_tone", name="tone.json", media_type="application/json")
    doc = json.loads(m.bytes())
    toned, _ = tone_albedo(albedo, doc["template_before"], doc["subject"], cfg)
    return Tone(doc, toned)


def _preview(planes: np.ndarray, size: int) -> bytes:
    from capture_pipeline.exchange.png import encode_png_up
    from capture_pipeline.imaging.colour import srgb8_of_half, to_srgb8_fast
    from capture_pipeline.imaging.half import block_means

    R = planes.shape[1]
    if size >= R:
        return encode_png_up(np.ascontiguousarray(np.moveaxis(srgb8_of_half()[planes.view(np.uint16)], 0, 2)))
    if R % size == 0:
        small = block_means(planes, size)
    else:
        small = to_grid(np.moveaxis(planes, 0, 2).astype(np.float32), size)
    return encode_png_up(to_srgb8_fast(small))


def run_chunk(inputs, cfg: Config, chunk: range) -> Result:
    """Blend one chunk; ``chunk`` counts into the texture's frames, members are named by
    capture frame number."""
    from concurrent.futures import ThreadPoolExecutor

    from capture_pipeline.exchange.images import encode_exr_planes
    from stages.blend.qa import qa_frame

    view = inputs["texture"]
    all_frames = texture_frames(view)
    frames = all_frames[chunk.start:chunk.stop]
    t = load_template(inputs.get("template"))
    ms = MeshSequence(inputs["meshes"])
    check_layout(t, ms)
    res = Result(schema=SCHEMA)
    t0 = time.perf_counter()
    tn = tone(inputs, cfg, t)
    res.timing("tone", time.perf_counter() - t0)
    qa = min(max(cfg.qa_frame, all_frames[0]), all_frames[-1])
    qa = min(all_frames, key=lambda f: abs(f - qa))
    R = None
    fm = P = supp = blender = buf = reuse = None
    alphas, digests = [], {}
    encoder = ThreadPoolExecutor(max_workers=1)
    try:
        for f in progress.track(frames, f"blend frames {frames[0]}-{frames[-1]}"):
            t0 = time.perf_counter()
            # after the chunk's first frame only the chunks the blend reads (the QA frame whole)
            sel = blender.needed if blender is not None and f != qa else None
            planes_in, names = read_texture_planes(view, f, out=buf, select=sel)
            buf = planes_in
            res.timing("read", time.perf_counter() - t0)
            if R is None:
                R = planes_in.shape[1]
                t0 = time.perf_counter()
                fm = feathered_mask(t.alpha_weight(), R, cfg.feather)
                P = log_template(to_grid(tn.toned, R))
                blender = Blender(R, levels_for(cfg, R), cfg.feather, fm, P)
                supp = blender.supp
                reuse = blender.template_chunks(EXR_TILE, EXR_LEVEL)
                res.timing("setup", time.perf_counter() - t0)
            elif planes_in.shape[1] != R:
                raise InputError(f"texture textures/{f:06d}.exr: {planes_in.shape[1]} texels square, frame "
                                 f"{frames[0]} has {R}: one resolution per texture artifact")
            t0 = time.perf_counter()
            planes, a = blender(planes_in, names)
            res.timing("blend", time.perf_counter() - t0)
            t0 = time.perf_counter()
            exr_bytes = encoder.submit(encode_exr_planes, planes, ("R", "G", "B"), "half", tile=EXR_TILE,
                                       level=EXR_LEVEL, reuse=reuse)
            png = _preview(planes, min(cfg.preview_size, R))
            S = min(cfg.stats_size, R)
            alphas.append(to_grid(a, S).astype(np.float16))
            # the template region (beyond the blend's reach): one digest per frame, equal
            # across frames when it does not flicker (every k-th row and column, k = R / 1024)
            k = max(1, R // 1024)
            digests[str(f)] = blake3.blake3(np.ascontiguousarray(
                planes[:, ::k, ::k][:, ~supp[::k, ::k]]).tobytes()).hexdigest()
            if f == qa:
                qa_frame(res, rgba_of(planes_in, names), planes, a, supp, t, f, inputs.memo)
            res.file(f"textures/{f:06d}.exr", exr_bytes.result(), media_type="image/x-exr")
            res.file(f"previews/{f:06d}.png", png, media_type="image/png")
            res.timing("encode", time.perf_counter() - t0)
            del planes, a, exr_bytes
    finally:
        encoder.shutdown(wait=True)
    res.array(f"alpha/{frames[0]:06d}.npy", np.stack(alphas), units="blend alpha [0, 1]")
    res.json("qa/chunk.json", {"template_digests": digests,
                               "template_only_fraction": float((~supp).mean())})
    res.attrs = {"resolution": int(R)}
    return res


def finalize(inputs, cfg: Config, chunks: list) -> Result:
    """The artifact's own members: ``tone.json`` and the QA report from the chunks."""
    from stages.blend.qa import report

    t = load_template(inputs.get("template"))
    tn = tone(inputs, cfg, t)
    res = Result(schema=SCHEMA)
    res.json("tone.json", tn.doc)
    frames = texture_frames(inputs["texture"])
    R = int(chunks[0].attrs["resolution"])
    res.attrs = {"n_frames": len(frames), "frames": [frames[0], frames[-1] + 1], "resolution": int(R),
                 "template": t.name, "levels": levels_for(cfg, R)}
    report(res, chunks, tn, t)
    return res
