"""The fused full-resolution compose (stages.texture.compose) against a float64 numpy
transcription of its formula (module docstring: bilinear low band + weighted high band of
the K best views, Keys cubic taps decoded through the table minus the view's own low band,
positions and low band averaged over the corners a view sees), on random views; the integer
and float image paths agree; the result does not depend on the thread count; the gutter
copy and the low band."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.imaging.pyramid import lowpass_pyramid
from stages.texture.compose import compose, copy_gutter, low_band
from stages.texture.kernels import top_views


def _keys(t):
    a = -0.75
    x = np.stack([1 + t, t, 1 - t, 2 - t])
    near = ((a + 2) * x - (a + 3)) * x * x + 1
    far = ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    return np.where(x <= 1, near, far)  # (4, ...)


def _cubic(img, x, y):
    H, W = img.shape[:2]
    x0, y0 = np.floor(x), np.floor(y)
    wx, wy = _keys(x - x0), _keys(y - y0)
    out = 0
    for j in range(4):
        yy = np.clip(y0.astype(int) - 1 + j, 0, H - 1)
        for i in range(4):
            xx = np.clip(x0.astype(int) - 1 + i, 0, W - 1)
            out = out + (wy[j] * wx[i])[:, None] * img[yy, xx]
    return out


def _bilinear(img, x, y):
    H, W = img.shape[:2]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    xa, xb = np.clip(x0.astype(int), 0, W - 1), np.clip(x0.astype(int) + 1, 0, W - 1)
    ya, yb = np.clip(y0.astype(int), 0, H - 1), np.clip(y0.astype(int) + 1, 0, H - 1)
    if img.ndim == 2:
        img = img[:, :, None]
    return ((1 - fx) * (1 - fy) * img[ya, xa] + fx * (1 - fy) * img[ya, xb]
            + (1 - fx) * fy * img[yb, xa] + fx * fy * img[yb, xb])


def _scene(seed=0, G=16, R=64, V=3, K=2):
    rng = np.random.default_rng(seed)
    H, W = 40, 52
    imgs = rng.integers(0, 256, (V, H, W, 3), dtype=np.uint8)
    lut = ((np.arange(256) / 255.0) ** 2.2).astype(np.float32)
    lows = np.stack([lowpass_pyramid(lut[im], 2) for im in imgs])
    wd = np.where(rng.random((V, G, G)) < 0.7, rng.uniform(0.1, 1.0, (V, G, G)), 0).astype(np.float32)
    pxd = np.stack([rng.uniform(-2, W + 1, (V, G, G)), rng.uniform(-2, H + 1, (V, G, G))], -1).astype(np.float32)
    low = rng.uniform(0, 1, (G, G, 3)).astype(np.float32)
    cover = np.where(rng.random((G, G)) < 0.8, rng.uniform(0, 1, (G, G)), 0).astype(np.float32)
    colour = np.concatenate([np.eye(3)[None] * rng.uniform(0.8, 1.2, (V, 1, 1)),
                             rng.uniform(-0.05, 0.05, (V, 3, 1))], axis=2).astype(np.float32)
    inside = rng.random((R, R)) < 0.8
    topi = top_views(wd.reshape(V, -1), K)[0]
    # each view's level-2 image at the geometry texels it sees (what low_band samples)
    lowg = np.stack([np.where(wd[v][..., None] > 0, _bilinear(lows[v], pxd[v, ..., 0].ravel() / 4,
                                                            pxd[v, ..., 1].ravel() / 4).reshape(G, G, 3), 0)
                     for v in range(V)]).astype(np.float32)
    return dict(inside=inside, low=low, cover=cover, topi=topi, pxd=pxd, wd=wd, images=imgs,
                lut=lut, lows=lows, lowg=lowg, colour=colour), rng


def _reference(sc, min_ratio=0.0):
    inside, low, wd, pxd = sc["inside"], sc["low"].astype(np.float64), sc["wd"], sc["pxd"]
    R, G = inside.shape[0], low.shape[0]
    r, c = np.nonzero(inside)
    s = G / R
    gx, gy = (c + 0.5) * s - 0.5, (r + 0.5) * s - 0.5
    base = _bilinear(low, gx, gy)
    cov = _bilinear(sc["cover"].astype(np.float64), gx, gy)[:, 0]
    x0, y0 = np.floor(gx), np.floor(gy)
    fx, fy = gx - x0, gy - y0
    xs = [np.clip(x0.astype(int), 0, G - 1), np.clip(x0.astype(int) + 1, 0, G - 1)]
    ys = [np.clip(y0.astype(int), 0, G - 1), np.clip(y0.astype(int) + 1, 0, G - 1)]
    corners = [(ys[0], xs[0], (1 - fx) * (1 - fy)), (ys[0], xs[1], fx * (1 - fy)),
               (ys[1], xs[0], (1 - fx) * fy), (ys[1], xs[1], fx * fy)]
    g = np.clip(np.rint(gy).astype(int), 0, G - 1) * G + np.clip(np.rint(gx).astype(int), 0, G - 1)
    cov = np.where(sc["cover"].reshape(-1)[g] == 0, 0, cov)
    topi = sc["topi"][:, g]
    ws = []
    for k in range(topi.shape[0]):
        v = np.maximum(topi[k], 0)
        ws.append(np.where(topi[k] >= 0, sum(b * wd[v, yy, xx] for yy, xx, b in corners), 0))
    wmin = np.maximum(np.max(ws, axis=0) * min_ratio, 1e-30)
    num, den = np.zeros_like(base), np.zeros(len(r))
    lin = sc["lut"].astype(np.float64)[sc["images"]]
    for k in range(topi.shape[0]):
        v = np.maximum(topi[k], 0)
        use = (topi[k] >= 0) & (ws[k] >= wmin)
        sw = sum(np.where(wd[v, yy, xx] > 0, b, 0) for yy, xx, b in corners)
        px = sum(np.where(wd[v, yy, xx] > 0, b * pxd[v, yy, xx, 0], 0) for yy, xx, b in corners)
        py = sum(np.where(wd[v, yy, xx] > 0, b * pxd[v, yy, xx, 1], 0) for yy, xx, b in corners)
        lg = sum(np.where(wd[v, yy, xx] > 0, b, 0)[:, None] * sc["lowg"][v, yy, xx] for yy, xx, b in corners)
        px, py = px / np.where(use, sw, 1), py / np.where(use, sw, 1)
        lg = lg / np.where(use, sw, 1)[:, None]
        for vv in np.unique(v[use]):
            m = use & (v == vv)
            d = _cubic(lin[vv], px[m], py[m]) - lg[m]
            num[m] += ws[k][m, None] * (d @ sc["colour"][vv][:, :3].T.astype(np.float64))
            den[m] += ws[k][m]
    rgb = base + num / np.where(den > 0, den, 1)[:, None]
    return r, c, rgb, cov


def _run(sc, images=None, lut=None, min_ratio=0.0, dtype=np.float32):
    R = sc["inside"].shape[0]
    out = np.zeros((4, R, R), dtype)
    compose(sc["inside"], sc["low"], sc["cover"], sc["topi"], sc["pxd"], sc["wd"],
            sc["images"] if images is None else images, sc["lut"] if lut is None else lut,
            sc["lowg"], sc["colour"], True, 1.0, out, min_ratio=min_ratio)
    return out


def test_compose_half_output_is_numpys_rounding():
    """With float16 planes, compose writes exactly what numpy's astype(float16) makes of
    its float32 planes (the EXR's half floats without a float32 copy)."""
    sc, _ = _scene()
    a = _run(sc)
    b = _run(sc, dtype=np.float16)
    assert b.dtype == np.float16 and (a[:3] != 0).mean() > 0.3
    assert np.array_equal(a.astype(np.float16).view(np.uint16), b.view(np.uint16))


@pytest.mark.parametrize("min_ratio", [0.0, 0.6])
def test_compose_equals_the_formula(min_ratio):
    """Every inside texel matches the float64 transcription to 2e-5 (float32 rounding of
    sums of 16 taps); texels outside the mask stay 0."""
    sc, _ = _scene()
    out = _run(sc, min_ratio=min_ratio)
    r, c, rgb, cov = _reference(sc, min_ratio)
    np.testing.assert_allclose(out[:3, r, c].T, rgb, atol=2e-5)
    np.testing.assert_allclose(out[3, r, c], cov, atol=1e-6)
    assert (out[:, ~sc["inside"]] == 0).all()


def test_integer_and_float_images_agree_and_threads_do_not_matter():
    """uint8 codes through the table == the decoded float32 images (same taps), and one
    thread gives the same bytes as two."""
    import numba

    sc, _ = _scene(seed=3)
    a = _run(sc)
    b = _run(sc, images=sc["lut"][sc["images"]], lut=np.zeros(0, np.float32))
    np.testing.assert_allclose(a, b, atol=1e-6)
    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = _run(sc)
    finally:
        numba.set_num_threads(n)
    assert one.tobytes() == a.tobytes()


def test_low_band_and_gutter():
    """low_band adds w * (M @ bilinear(low image, px / 4) + offset) where w > 0 and keeps
    the samples there (what compose's lowg holds); copy_gutter copies every listed texel
    from its source."""
    sc, rng = _scene(seed=5)
    v, G = 1, sc["wd"].shape[1]
    lnum, lden = np.zeros((G * G, 3), np.float32), np.zeros(G * G, np.float32)
    wd, pxd = sc["wd"][v].reshape(-1), sc["pxd"][v].reshape(-1, 2)
    samples = np.full((G * G, 3), -1.0, np.float32)
    low_band(wd, pxd, sc["lows"][v], np.zeros(0, np.float32), sc["colour"][v], 2, False, lnum, lden,
             samples=samples)
    M = sc["colour"][v].astype(np.float64)
    raw = _bilinear(sc["lows"][v].astype(np.float64), pxd[:, 0] / 4.0, pxd[:, 1] / 4.0)
    ref = raw @ M[:, :3].T + M[:, 3]
    np.testing.assert_allclose(lnum, np.where(wd[:, None] > 0, wd[:, None] * ref, 0), atol=1e-5)
    np.testing.assert_allclose(samples[wd > 0], raw[wd > 0], atol=1e-6)
    assert (samples[wd <= 0] == -1).all() and (wd <= 0).any()
    np.testing.assert_array_equal(lden, wd)
    out = rng.random((4, 8, 8)).astype(np.float32)
    dst, src = np.array([0, 9, 63], np.int32), np.array([5, 9, 1], np.int32)
    exp = out.reshape(4, -1).copy()
    exp[:, dst] = exp[:, src]
    copy_gutter(dst, src, 8, out)
    np.testing.assert_array_equal(out.reshape(4, -1), exp)


def test_bad_shapes():
    sc, _ = _scene()
    with pytest.raises(ValueError, match=r"compose: out must be \(4, 64, 64\) float32"):
        compose(sc["inside"], sc["low"], sc["cover"], sc["topi"], sc["pxd"], sc["wd"], sc["images"],
                sc["lut"], sc["lowg"], sc["colour"], True, 1.0, np.zeros((64, 64, 4), np.float32))
    with pytest.raises(ValueError, match=r"images must be uint8/uint16 \(with a full decoding lut\)"):
        compose(sc["inside"], sc["low"], sc["cover"], sc["topi"], sc["pxd"], sc["wd"], sc["images"],
                sc["lut"][:10], sc["lowg"], sc["colour"], True, 1.0, np.zeros((4, 64, 64), np.float32))
    with pytest.raises(ValueError, match=r"compose: lowg must be \(3, 16, 16, 3\)"):
        compose(sc["inside"], sc["low"], sc["cover"], sc["topi"], sc["pxd"], sc["wd"], sc["images"],
                sc["lut"], sc["lows"], sc["colour"], True, 1.0, np.zeros((4, 64, 64), np.float32))
