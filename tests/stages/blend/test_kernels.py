"""The blend's compiled frame (stages/blend/kernels.py) against the method written out in
numpy and OpenCV: the alpha, the Laplacian pyramid of the log difference blended with the
alpha's Gaussian pyramid (Burt & Adelson 1983) collapsed with ``cv2.pyrUp`` at every level,
the composite; on textures whose sizes are even and odd at some pyramid level."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stages.blend.kernels import LOG_EPS, Blender, feathered_mask, log_template, observed_feather, reach, texture_planes


def _reference(tex16: np.ndarray, fm: np.ndarray, logP: np.ndarray, levels: int, feather: float) -> np.ndarray:
    """``(R, R, 3)`` float32: module doc of stages/blend/kernels.py, step by step."""
    T = tex16[:, :, :3].astype(np.float32)
    cov = tex16[:, :, 3].astype(np.float32)
    c = np.clip(cov, 0, 1)
    e = observed_feather(cov, feather)
    a = fm * c * e
    a[(fm >= 1) & (c >= 1) & (e >= 1)] = 1
    D = np.where(a[:, :, None] > 0, np.log(np.maximum(T, 0) + np.float32(LOG_EPS)) - logP, 0).astype(np.float32)
    Ds, As = [D], [a]
    for _ in range(levels):
        Ds.append(cv2.pyrDown(Ds[-1]))
        As.append(cv2.pyrDown(As[-1]))
    acc = Ds[levels] * As[levels][:, :, None]
    for lv in range(levels - 1, -1, -1):
        h, w = Ds[lv].shape[:2]
        acc = cv2.pyrUp(acc, dstsize=(w, h)) + As[lv][:, :, None] * (Ds[lv] - cv2.pyrUp(Ds[lv + 1], dstsize=(w, h)))
    B = np.exp(logP + acc) - np.float32(LOG_EPS)
    out = np.maximum(a[:, :, None] * T + (1 - a[:, :, None]) * B, 0)
    out = np.where(a[:, :, None] >= 1, T, out)
    supp = reach(fm, levels)
    toned = np.maximum(np.exp(logP) - np.float32(LOG_EPS), 0)
    return np.where(supp[:, :, None], out, toned), a


@pytest.mark.parametrize("R, levels", [(256, 3), (300, 4), (256, 0)])
def test_compiled_frame_is_the_method(R, levels):
    """Every texel within one half-float step (2^-10 relative, plus 1e-6 absolute) of the
    reference, the alpha equal, the texels with alpha 1 the input's half floats bit for bit;
    R = 300 has odd sizes at pyramid levels 2..4 (75, 38 -> 19)."""
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:R, 0:R] / R
    # a template mask away from the borders, and coverage that stops inside it (a "mouth")
    mask = (((yy - 0.5) ** 2 + (xx - 0.5) ** 2) < 0.3 ** 2).astype(np.float32)
    fm = feathered_mask(mask, R, 0.01)
    cov = np.clip(1.2 - 6 * np.hypot(yy - 0.55, xx - 0.45), 0, 1) * (np.hypot(yy - 0.5, xx - 0.6) > 0.05)
    rgb = 0.05 + 0.5 * rng.random((R, R, 3)) * np.stack([xx, yy, 1 - xx], -1)
    tex = np.concatenate([rgb, cov[:, :, None]], -1).astype(np.float32)
    P = (0.1 + 0.3 * rng.random((R, R, 3))).astype(np.float32)
    logP = log_template(P)
    planes, names = texture_planes(tex)
    tex16 = np.moveaxis(planes, 0, 2)
    ref, a_ref = _reference(tex16, fm, logP, levels, 0.01)
    out, a = Blender(R, levels, 0.01, fm, logP)(planes, names)
    got = np.moveaxis(out, 0, 2).astype(np.float32)
    np.testing.assert_array_equal(a, a_ref)
    one = a >= 1
    assert one.any() and (a == 0).any() and ((a > 0) & (a < 1)).any()
    assert np.array_equal(out.view(np.uint16)[:, one], planes[:3].view(np.uint16)[:, one])
    err = np.abs(got - ref) - (2.0 ** -10 * np.abs(ref) + 1e-6)
    assert err.max() <= 0, float(err.max())


def test_chunks_the_blend_does_not_read_can_hold_anything():
    """A 2048 texture (the observed blur on a 1024 grid) in 64-texel EXR tiles: decoding only
    the tiles :meth:`Blender.needed` names, the rest left 0 or holding another frame, gives
    the same bits as decoding every tile (and the template tiles deflated once, the same
    file); with the coverage full everywhere, so a reach too
    short for the blur would change the alpha beside the mask."""
    from capture_pipeline.exchange import exr

    R = 2048
    rng = np.random.default_rng(6)
    yy, xx = np.mgrid[0:R, 0:R] / R
    fm = feathered_mask((((yy - 0.4) ** 2 + (xx - 0.5) ** 2) < 0.25 ** 2).astype(np.float32), R, 0.004)
    logP = log_template(np.full((R, R, 3), 0.2, np.float32))
    frames = []
    for k in range(2):
        tex = np.concatenate([0.1 + 0.4 * rng.random((R, R, 3)), np.full((R, R, 1), 1.0 - 0.5 * k)], -1)
        planes, names = texture_planes(tex.astype(np.float32))
        frames.append(exr.encode(planes, names, tile=64, level=1))
    bl = Blender(R, 5, 0.004, fm, logP)
    full, names = exr.decode(frames[0])
    want = [x.copy() for x in bl(full, names)]
    n_read = []
    for start in (None, exr.decode(frames[1])[0]):  # zeros, or the other frame's texels
        got, names = exr.decode(frames[0], out=start, select=lambda r: n_read.append(bl.needed(r)) or n_read[-1])
        out, a = bl(got, names)
        assert np.array_equal(out.view(np.uint16), want[0].view(np.uint16)) and np.array_equal(a, want[1])
    assert 0.1 < n_read[0].mean() < 0.9, n_read[0].mean()  # some chunks are left out
    # the tiles beyond the blend's reach, deflated once from the template: the same file
    reuse = bl.template_chunks(64, 1)
    assert reuse and exr.encode(out, ("R", "G", "B"), tile=64, level=1, reuse=reuse) == exr.encode(
        out, ("R", "G", "B"), tile=64, level=1)
