"""The blend stage's QA: the QA frame's measures and images (made in the chunk, while its
planes are in memory: ``qa/frame.json``, ``qa/before.npy``, ``qa/after.npy``,
``qa/alpha.npy``, ``qa/crops/<k>.npy``) and the report's metrics and figures (``finalize``).

Measures (textures ``(R, R, 3)`` linear RGB, steps in linear units):

- ``boundary``: the colour step across the blend boundary against the step beside it
  (:func:`boundary_steps`): for every pair of 4-neighbour texels inside the islands on
  which ``alpha`` crosses a level (``> 0``: the blend's outer edge, ``>= 0.5``: its middle,
  ``= 1``: its inner edge), the mean absolute step, divided by the mean step of the pairs
  one texel further on each side (the texture stage's ``seam_ratio`` idea applied to the
  alpha's edge: about 1 when no edge shows);
- ``seam``: :func:`capture_pipeline.imaging.seams.seam_ratio` of the blended texture over
  the UV seams with alpha 1 on both sides (the texture QA's measure; the template's own
  albedo has seams of its own, ~3x at 512, which the blend does not make);
- ``unchanged``: PSNR and largest change of the texels with ``alpha = 1`` (full coverage
  inside the template's mask) against the input texture;
- ``unset``: texels not finite, or island / gutter texels left at 0 where the input was not.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.engine.stage import Result
from capture_pipeline.schemas.template import Template

#: Crops across the boundary: side in texels at the QA frame (at most R / 4).
CROP = 128


def boundary_steps(img: np.ndarray, a: np.ndarray, island: np.ndarray, level: float,
                   strict: bool = False) -> dict:
    """Step across the alpha's ``level`` contour (``a > level`` with ``strict``, else
    ``a >= level``) over 4-neighbour pairs whose two neighbours beyond them are island
    texels too: ``{"step", "near", "ratio", "n"}`` (module doc)."""
    inside = (a > level) if strict else (a >= level)
    img = np.asarray(img, np.float32)
    steps, nears = [], []
    for axis in (0, 1):
        def sl(k):  # the k-th texel of every run of four along the axis
            idx = [slice(None), slice(None)]
            idx[axis] = slice(k, img.shape[axis] - 3 + k)
            return tuple(idx)
        p0, p1, p2, p3 = (sl(k) for k in range(4))
        cross = (inside[p1] != inside[p2]) & island[p0] & island[p1] & island[p2] & island[p3]
        if not cross.any():
            continue
        d = lambda u, v: np.abs(img[u][cross] - img[v][cross]).mean(axis=1)  # noqa: E731
        steps.append(d(p1, p2))
        nears.append(0.5 * (d(p0, p1) + d(p2, p3)))
    if not steps:
        return {"step": None, "near": None, "ratio": None, "n": 0}
    s, n = float(np.concatenate(steps).mean()), float(np.concatenate(nears).mean())
    return {"step": s, "near": n, "ratio": s / n if n > 0 else None, "n": int(sum(len(x) for x in steps))}


def island_texels(t: Template, R: int, memo=None) -> np.ndarray:
    """``(R, R)`` bool: texels of the template's UV islands and their 4-texel gutter."""
    from capture_pipeline.geometry.texel_map import get_texel_map

    tm = get_texel_map(t.uvs, t.face_uvs, R, 4, memo=memo)
    m = np.zeros(R * R, bool)
    m[np.asarray(tm.texel)] = True
    return m.reshape(R, R)


def crop_centres(a: np.ndarray, island: np.ndarray, n: int = 3) -> list[tuple[int, int]]:
    """``n`` texels on the alpha's middle contour (inside the islands), spread from the
    top of the texture to the bottom (deterministic)."""
    mid = (a >= 0.5)
    edge = np.zeros_like(mid)
    edge[:, 1:] |= mid[:, 1:] != mid[:, :-1]
    edge[1:] |= mid[1:] != mid[:-1]
    rows, cols = np.nonzero(edge & island)
    if len(rows) == 0:
        return []
    order = np.lexsort((cols, rows))
    pick = order[np.linspace(0, len(order) - 1, n + 2).round().astype(int)[1:-1]]
    return [(int(rows[k]), int(cols[k])) for k in pick]


def _crop(img: np.ndarray, r: int, c: int, size: int) -> np.ndarray:
    R = img.shape[0]
    r0 = int(np.clip(r - size // 2, 0, R - size))
    c0 = int(np.clip(c - size // 2, 0, R - size))
    return img[r0:r0 + size, c0:c0 + size]


def qa_frame(res: Result, tex: np.ndarray, planes: np.ndarray, a: np.ndarray, supp: np.ndarray,
             t: Template, f: int, memo=None) -> None:
    """The QA frame's measures and images (module doc), into ``res``'s ``qa/`` members."""
    from capture_pipeline.imaging.metrics import masked_psnr
    from capture_pipeline.imaging.seams import seam_ratio
    from stages.blend.tone import to_grid

    R = tex.shape[0]
    out = np.moveaxis(planes, 0, 2).astype(np.float32)
    island = island_texels(t, R, memo)
    full = a >= 1
    T = tex[:, :, :3]
    psnr = masked_psnr(out, T, full) if full.any() else float("nan")
    change = float(np.abs(out[full] - T[full]).max()) if full.any() else None
    # unset: not finite, or an island texel left black where the input was not (the
    # captured texture's own values below 0, kept where alpha = 1 and clipped to 0 where
    # blended, are set)
    bad = ~np.isfinite(out).all(axis=2) | (island & (out == 0).all(axis=2) & (T > 0).any(axis=2))
    steps = {name: boundary_steps(out, a, island, lv, strict)
             for name, lv, strict in (("outer", 0.0, True), ("middle", 0.5, False), ("inner", 1.0, False))}
    from capture_pipeline.geometry.texel_map import get_texel_map

    tm = get_texel_map(t.uvs, t.face_uvs, R, 4, memo=memo)
    # the texture QA's measure on the captured side (alpha ~1 on both sides of a UV seam)
    sr = seam_ratio(planes, t.faces, t.face_uvs, t.uvs, owner=tm, vertices=t.vertices, weight=a,
                    channels_first=True)
    res.json("qa/frame.json", {
        "frame": f, "unchanged_psnr_db": None if not np.isfinite(psnr) else float(psnr),
        "unchanged_identical": bool(change == 0.0) if change is not None else None,
        "unchanged_max_change": change, "unchanged_fraction": float(full[island].mean()),
        "unset": int(bad.sum()), "boundary": steps,
        "seam": {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in sr.items()},
        "alpha_mean": float(a[island].mean()), "template_only_fraction": float((~supp)[island].mean())})
    S = min(512, R)
    before = to_grid(T, S)
    before[to_grid(tex[:, :, 3], S) < 1e-3] = (1.0, 0.0, 1.0)  # unobserved: magenta
    res.array("qa/before.npy", before.astype(np.float16), units="linear RGB")
    res.array("qa/after.npy", to_grid(out, S).astype(np.float16), units="linear RGB")
    res.array("qa/alpha.npy", to_grid(a, S).astype(np.float16), units="alpha")
    size = min(CROP, R // 4)
    for k, (r, c) in enumerate(crop_centres(a, island)):
        pair = np.concatenate([_crop(T, r, c, size), _crop(out, r, c, size)], axis=1)
        res.array(f"qa/crops/{k}.npy", pair.astype(np.float16), units="linear RGB (before | after)")


def _swatch(rgb_list: list, size: int = 96) -> np.ndarray:
    from capture_pipeline.imaging.colour import to_srgb8

    return np.concatenate([np.broadcast_to(to_srgb8(np.asarray(c, np.float32)), (size, size, 3))
                           for c in rgb_list], axis=1)


def report(res: Result, chunks: list, tn, t: Template) -> None:
    """Metrics and figures from the chunks' QA members and the tone."""
    from capture_pipeline.exchange.png import encode_png_up as encode_png
    from capture_pipeline.imaging.colour import to_srgb8
    from capture_pipeline.thresholds import BLEND_BOUNDARY_RATIO_MAX, BLEND_TONE_DE_MAX, BLEND_UNCHANGED_MIN_PSNR_DB
    from stages.blend.tone import rgb_of

    digests: dict = {}
    fr = None
    qa_chunk = None
    for c in chunks:
        d = c.json("qa/chunk.json")
        digests.update(d["template_digests"])
        if "qa/frame.json" in c.members():
            fr, qa_chunk = c.json("qa/frame.json"), c
    res.metric("template_constant", len(set(digests.values())) <= 1, label="template region (beyond the "
               "blend's reach) identical in every frame", headline=True)
    doc = tn.doc
    res.metric("tone_de2000_before", doc["de2000_before"], unit="CIEDE2000",
               label="template skin median vs the subject's, before toning")
    res.metric("tone_de2000_after", doc["de2000_after"], unit="CIEDE2000", threshold=BLEND_TONE_DE_MAX,
               label="template skin median vs the subject's, after toning", headline=True)
    res.metric("tone_texels", doc["subject"]["n_texels"], label="skin texel samples estimating the tone")
    sw = [rgb_of(np.array(doc[k]["median"]))
          for k in ("subject", "template_before", "template_after")]
    res.figure("tone_swatches", encode_png(_swatch(sw)),
               caption="skin tone (CIELAB medians): subject | template before | template after")
    if fr is None:
        return
    f = fr["frame"]
    res.metric("unset_texels", fr["unset"], threshold=0, label=f"island texels left unset (frame {f})",
               headline=True)
    if fr["unchanged_psnr_db"] is not None or fr["unchanged_identical"]:
        v = 999.0 if fr["unchanged_identical"] else fr["unchanged_psnr_db"]
        res.metric("unchanged_psnr_db", v, unit="dB", threshold=BLEND_UNCHANGED_MIN_PSNR_DB, compare=">=",
                   label="alpha-1 texels against the input texture (999 = bit for bit)")
    res.metric("unchanged_fraction", fr["unchanged_fraction"], label="island texels with alpha 1")
    res.metric("template_only_fraction", fr["template_only_fraction"],
               label="island texels beyond the blend's reach (the toned template alone)")
    worst = [b["ratio"] for b in fr["boundary"].values() if b["ratio"] is not None]
    res.metric("boundary_ratio", max(worst) if worst else None, threshold=BLEND_BOUNDARY_RATIO_MAX,
               label="colour step across the blend boundary / the step beside it (worst of "
                     "its outer edge, middle, inner edge)", headline=True)
    for k, b in fr["boundary"].items():
        res.metric(f"boundary_ratio_{k}", b["ratio"], label=f"step ratio across the alpha's {k} contour")
    res.metric("seam_ratio", fr["seam"]["ratio"], threshold=BLEND_BOUNDARY_RATIO_MAX,
               label="colour step across UV seams / beside them (blended texture, alpha 1 on both sides)")
    before, after = (qa_chunk.array(f"qa/{n}.npy").astype(np.float32) for n in ("before", "after"))
    res.figure("before_after", encode_png(to_srgb8(np.concatenate([before, after], axis=1))),
               caption=f"frame {f}: texture (unobserved magenta) | blended")
    al = qa_chunk.array("qa/alpha.npy").astype(np.float32)
    res.figure("alpha", encode_png(np.rint(np.clip(al, 0, 1) * 255).astype(np.uint8)),
               caption=f"blend alpha of frame {f} (white = captured texture, black = toned template)")
    crops = sorted(m for m in qa_chunk.members() if m.startswith("qa/crops/"))
    for m in crops:
        k = m.split("/")[-1][:-4]
        res.figure(f"crop_{k}", encode_png(to_srgb8(qa_chunk.array(m).astype(np.float32))),
                   caption=f"crop across the blend boundary, frame {f}: texture | blended")
