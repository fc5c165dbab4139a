"""Texture QA maths (capture_pipeline.imaging.seams): seam sample pairs, seam / interior steps
against closed-form answers."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.geometry.texel_map import build_texel_map, interpolate
from capture_pipeline.imaging.seams import interior_step, seam_ratio, seam_samples


def _strip():
    """A 20 x 10 mm strip of two squares (x in [0, 10] and [10, 20]) cut along the shared
    edge x = 10 in UV: left square at u in [0.05, 0.45], right at [0.55, 0.95]."""
    V = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [20, 0, 0], [20, 10, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    uv = np.array([[0.05, 0.3], [0.45, 0.3], [0.45, 0.7], [0.05, 0.7],    # left: vertices 0-3
                   [0.55, 0.7], [0.95, 0.3], [0.95, 0.7], [0.55, 0.3]])   # right: 2, 4, 5, 1
    FU = np.array([[0, 1, 2], [0, 2, 3], [7, 5, 6], [7, 6, 4]])
    return V, F, uv, FU


def _texture(V, F, uv, FU, R, fn):
    tm = build_texel_map(uv, FU, R, gutter=4)
    P = interpolate(tm, V, F)
    return tm, tm.scatter(fn(P), dtype=np.float32)


def test_seam_samples_pair_the_same_surface_points():
    """The only seam is the cut edge x = 10: every pair lies along it, one sample per
    side, within half a texel inside its own island."""
    V, F, uv, FU = _strip()
    a, b = seam_samples(F, FU, uv, 256, per_edge=4)
    assert a.shape == b.shape == (4, 2)
    h = 0.5 / 256  # moved half a texel towards the triangle's opposite corner
    assert ((a[:, 0] < 0.45) & (a[:, 0] >= 0.45 - h)).all()
    assert ((b[:, 0] > 0.55) & (b[:, 0] <= 0.55 + h)).all()
    assert np.abs(a[:, 1] - b[:, 1]).max() <= 2 * h and np.ptp(a[:, 1]) > 0.2


def test_continuous_texture_has_ratio_one_and_a_step_shows():
    """A solid texture (a function of the 3-D position) has seam/near ratio ~1; adding a
    constant 0.2 to one island makes the seam step 0.2 above the near step."""
    V, F, uv, FU = _strip()
    tm, tex = _texture(V, F, uv, FU, 256, lambda P: np.stack([P[:, 0] / 20, P[:, 1] / 10, 0.5 + 0 * P[:, 0]], 1))
    r = seam_ratio(tex, F, FU, uv, per_edge=16)
    assert r["n"] == 16 and r["ratio"] == pytest.approx(1.0, abs=0.05)
    right = (np.arange(256)[None, :] > 128) & np.ones((256, 1), bool)
    tex2 = tex + 0.2 * right[:, :, None]
    r2 = seam_ratio(tex2, F, FU, uv, per_edge=16)
    assert r2["seam"] == pytest.approx(0.2, abs=r["seam"] + 0.005) and r2["ratio"] > 10


def test_half_float_planes_measure_as_their_float32_values():
    """seam_ratio on half-float planes (neighbours gathered and weighted in float32, no
    float32 copy of the planes) gives what it gives on the same values as float32
    (OpenCV's remap; the samples sit on half-texel offsets, where its 1/32-texel weights
    are exact), weights included."""
    V, F, uv, FU = _strip()
    tm, tex = _texture(V, F, uv, FU, 256, lambda P: np.stack([P[:, 0] / 20, P[:, 1] / 10, 0.5 + 0 * P[:, 0]], 1))
    right = (np.arange(256)[None, :] > 128) & np.ones((256, 1), bool)
    planes = np.moveaxis(tex + 0.2 * right[:, :, None], 2, 0).astype(np.float16)
    w = np.ones((256, 256), np.float16)
    a = seam_ratio(planes.astype(np.float32), F, FU, uv, per_edge=16, weight=w.astype(np.float32),
                   channels_first=True)
    b = seam_ratio(planes, F, FU, uv, per_edge=16, weight=w, channels_first=True)
    assert b["n"] == a["n"] == 16 and b["ratio"] > 10
    assert b["seam"] == pytest.approx(a["seam"], rel=1e-5) and b["near"] == pytest.approx(a["near"], rel=1e-4)


def test_owner_as_texel_map_equals_the_owner_image():
    """seam_ratio with ``owner=`` the texel map (looked up at the samples) gives the same
    result as with the dense triangle-owner image, and keeps every pair of the strip
    (no overlapping islands there)."""
    V, F, uv, FU = _strip()
    tm, tex = _texture(V, F, uv, FU, 256, lambda P: np.stack([P[:, 0] / 20, P[:, 1] / 10, 0.5 + 0 * P[:, 0]], 1))
    dense = tm.scatter(np.where(tm.inside, tm.tri, -1), fill=-1)
    a = seam_ratio(tex, F, FU, uv, per_edge=16, owner=dense)
    b = seam_ratio(tex, F, FU, uv, per_edge=16, owner=tm)
    assert a == b and b["n"] == 16
    with pytest.raises(ValueError, match="owner must be"):
        seam_ratio(tex, F, FU, uv, per_edge=16, owner=build_texel_map(uv, FU, 128, gutter=4))


def test_interior_step_of_a_ramp():
    """Known answer: a ramp rising 1/R per texel in x has mean 4-neighbour step 1/(2R)
    (half the pairs are horizontal, half vertical with step 0)."""
    R = 64
    t = np.tile(np.arange(R, dtype=np.float32) / R, (R, 1))[:, :, None]
    assert interior_step(t, np.ones((R, R), bool)) == pytest.approx(0.5 / R, rel=1e-3)


def test_bad_shapes():
    """A malformed layout raises ValueError naming what was expected."""
    with pytest.raises(ValueError, match=r"faces and face_uvs must both be \(F, 3\)"):
        seam_samples(np.zeros((2, 3), int), np.zeros((3, 3), int), np.zeros((4, 2)), 16)


def test_interior_step_strips_and_planes_equal_the_plain_formula(monkeypatch):
    """The strip-wise evaluation (rows overlapping by one) equals the whole-image formula
    on a random texture and mask, as (R, R, C) and as planes (C, R, R)."""
    rng = np.random.default_rng(3)
    t = rng.random((300, 257, 3)).astype(np.float32)
    m = rng.random((300, 257)) < 0.7
    dh = np.abs(t[:, 1:] - t[:, :-1]).mean(axis=2)[m[:, 1:] & m[:, :-1]]
    dv = np.abs(t[1:] - t[:-1]).mean(axis=2)[m[1:] & m[:-1]]
    ref = float(np.concatenate([dh, dv]).mean())
    import capture_pipeline.imaging.seams as S

    assert S.interior_step(t, m) == pytest.approx(ref, rel=1e-6)
    monkeypatch.setattr(S, "_STRIP_TEXELS", 257 * 7)  # strips of 7 rows
    assert S.interior_step(t, m) == pytest.approx(ref, rel=1e-6)
    # every 3rd row: exactly the pairs of those rows (horizontal, and with the row below),
    # strip by strip as well; an estimate of the same mean (random texture: within 2 %)
    rows = np.arange(0, 300, 3)
    below = rows[rows < 299]
    dh3 = np.abs(t[rows, 1:] - t[rows, :-1]).mean(axis=2)[m[rows, 1:] & m[rows, :-1]]
    dv3 = np.abs(t[below + 1] - t[below]).mean(axis=2)[m[below + 1] & m[below]]
    ref3 = float(np.concatenate([dh3, dv3]).mean())
    assert S.interior_step(t, m, row_stride=3) == pytest.approx(ref3, rel=1e-6)
    assert ref3 == pytest.approx(ref, rel=0.02)
    planes = np.ascontiguousarray(np.moveaxis(t, 2, 0))
    assert S.interior_step(planes, m, channels_first=True) == pytest.approx(ref, rel=1e-6)
