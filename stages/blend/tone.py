"""The subject's skin tone and the template albedo moved to it, in CIELAB.

Colour space: the texture stage's textures are linear RGB in the rig's common space, which
the colour calibration maps to linear sRGB primaries (D65); the template albedo decodes to
the same (:meth:`capture_pipeline.schemas.template.Template.albedo_linear`).  CIELAB (D65)
through colour-science; colour differences are CIEDE2000 (Sharma, Wu & Dalal 2005).

- :func:`skin_texels`: flat texel indices ``(N,)`` of a ``G x G`` grid of the template's
  layout on skin that shows the subject's tone: every corner of the texel's triangle in one
  of ``cfg.skin_regions`` and farther than ``cfg.exclude_landmark_mm`` (on the template
  neutral) from the brow, eye, nose-tip and lip landmarks (brows, lashes, lip edges, the
  redder nose tip), so neither lips, brows, eyes nor the inner mouth count.
- :func:`subject_tone`: CIELAB of those texels in a set of frames (area-averaged to the
  ``G`` grid), kept where the coverage is at least ``cfg.tone_min_coverage``, pooled over
  the frames: per-channel median and robust spread (1.4826 x MAD).  Estimated once per
  subject, so the template region is the same every frame.
- :func:`tone_albedo`: the template albedo's CIELAB moved to the subject's statistics over
  the same texels (Reinhard, Ashikhmin, Gooch & Shirley, "Color transfer between images",
  IEEE CG&A 2001, in CIELAB with robust statistics: ``L' = mu_s + k (L - mu_t)`` per
  channel, ``k = sigma_s / sigma_t`` clipped to ``cfg.contrast_range``), applied in full to
  skin-coloured template texels and faded out (smoothstep over ``cfg.skin_de``, CIEDE2000
  to the template's skin median) on hair, the eye sockets and other non-skin colours, so a
  lighter subject does not get grey hair.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from capture_pipeline.imaging.colour import import_colour_science
from capture_pipeline.imaging.ramp import smoothstep
from capture_pipeline.schemas.template import Template

if TYPE_CHECKING:
    from stages.blend import Config

#: 68-point landmarks around which skin does not show the plain tone: brows (17-26), nose
#: tip and nostrils (30-35), eyes (36-47), lips (48-67).
TONE_EXCLUDED_LANDMARKS = np.r_[17:27, 30:36, 36:48, 48:68]


def lab_of(rgb: np.ndarray) -> np.ndarray:
    """``(..., 3)`` linear sRGB -> CIELAB (D65), float64."""
    colour = import_colour_science()
    cs = colour.RGB_COLOURSPACES["sRGB"]
    x = np.maximum(np.asarray(rgb, np.float64), 0.0)
    return colour.XYZ_to_Lab(colour.RGB_to_XYZ(x, cs, apply_cctf_decoding=False), cs.whitepoint)


def rgb_of(lab: np.ndarray) -> np.ndarray:
    """``(..., 3)`` CIELAB (D65) -> linear sRGB float32, negative values clipped to 0."""
    colour = import_colour_science()
    cs = colour.RGB_COLOURSPACES["sRGB"]
    rgb = colour.XYZ_to_RGB(colour.Lab_to_XYZ(lab, cs.whitepoint), cs, apply_cctf_encoding=False)
    return np.maximum(rgb, 0.0).astype(np.float32)


def delta_e(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """CIEDE2000 between CIELAB arrays (broadcast)."""
    colour = import_colour_science()
    return np.asarray(colour.delta_E(lab1, lab2, method="CIE 2000"))


def to_grid(img: np.ndarray, G: int) -> np.ndarray:
    """Square ``(R, R[, C])`` float32 image area-averaged (or bilinearly enlarged) to ``G``;
    always a new array (a copy when ``R == G``), so callers may write into it."""
    R = img.shape[0]
    if R == G:
        return np.array(img, np.float32)
    interp = cv2.INTER_AREA if G < R else cv2.INTER_LINEAR
    return cv2.resize(np.asarray(img, np.float32), (G, G), interpolation=interp)


def skin_texels(t: Template, G: int, cfg: Config) -> np.ndarray:
    """Flat indices into a ``G x G`` texture of the texels that show plain skin (module doc)."""
    from capture_pipeline.geometry.texel_map import get_texel_map

    tm = get_texel_map(t.uvs, t.face_uvs, G, 0)
    names = list(t.region_names)
    ok_region = np.isin(t.regions, [names.index(n) for n in cfg.skin_regions if n in names])
    lm = t.vertices[t.landmarks68[TONE_EXCLUDED_LANDMARKS]].astype(np.float64)
    v = t.vertices.astype(np.float64)
    # distance of every vertex to the nearest excluded landmark (V x 40 pairs, vectorised)
    d2 = ((v[:, None, :] - lm[None]) ** 2).sum(axis=2).min(axis=1)
    ok_v = ok_region & (d2 > cfg.exclude_landmark_mm ** 2) & t.tracked_mask
    tri = np.asarray(tm.tri)
    inside = np.asarray(tm.inside)
    ok = inside & ok_v[t.faces[tri]].all(axis=1)
    return np.asarray(tm.texel)[ok].astype(np.int64)


def robust_stats(lab: np.ndarray) -> dict:
    """``{"median": [L, a, b], "spread": [..]}`` (1.4826 x MAD) of ``(N, 3)`` CIELAB."""
    med = np.median(lab, axis=0)
    spread = 1.4826 * np.median(np.abs(lab - med), axis=0)
    return {"median": [float(x) for x in med], "spread": [float(x) for x in spread]}


def subject_tone(frames: list[tuple[np.ndarray, np.ndarray]], idx: np.ndarray, min_cov: float
                 ) -> tuple[dict, np.ndarray]:
    """The subject's skin statistics from ``(rgb (G, G, 3), coverage (G, G))`` of a set of
    frames over the texels ``idx``; returns them (with ``n_texels``, ``n_frames``) and the
    boolean ``(N,)`` mask of the texels used in at least one frame."""
    labs, used = [], np.zeros(len(idx), bool)
    for rgb, cov in frames:
        keep = cov.reshape(-1)[idx] >= min_cov
        used |= keep
        labs.append(lab_of(rgb.reshape(-1, 3)[idx[keep]]))
    lab = np.concatenate(labs) if labs else np.zeros((0, 3))
    if len(lab) == 0:
        return {"median": None, "spread": None, "n_texels": 0, "n_frames": len(frames)}, used
    st = robust_stats(lab)
    st.update(n_texels=int(len(lab)), n_frames=len(frames))
    return st, used


def tone_albedo(albedo: np.ndarray, tpl: dict, subj: dict, cfg: Config) -> tuple[np.ndarray, list]:
    """The template albedo ``(S, S, 3)`` linear moved from the template's skin statistics
    ``tpl`` to the subject's ``subj`` (module doc; both :func:`robust_stats` over the same
    texels).  Returns the toned albedo (float32 linear) and the per-channel contrast ratio."""
    S = albedo.shape[0]
    lab = lab_of(albedo.reshape(-1, 3))
    mu_t, sd_t = np.array(tpl["median"]), np.array(tpl["spread"])
    mu_s, sd_s = np.array(subj["median"]), np.array(subj["spread"])
    lo, hi = cfg.contrast_range
    k = np.clip(sd_s / np.maximum(sd_t, 1e-6), lo, hi) if cfg.match_contrast else np.ones(3)
    moved = mu_s + k * (lab - mu_t)
    d0, d1 = cfg.skin_de
    w = smoothstep((d1 - delta_e(lab, mu_t)) / (d1 - d0))[:, None]
    out = lab + w * (moved - lab)
    return rgb_of(out).reshape(S, S, 3), [float(x) for x in k]
