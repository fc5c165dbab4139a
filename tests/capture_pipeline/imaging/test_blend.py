"""View weights, sampling, colour correction and band-split helpers (capture_pipeline.imaging.blend),
plus texture_frame on an independently ray-cast scene (tests/capture_pipeline/texture_scene)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from capture_pipeline.imaging.blend import (colour_correct, fill_nearest, lowpass_pyramid, sample,
                                    smoothstep, to_level, top_k, view_weight)


def _w(cos, z=1000.0, ed=100.0, vis=True, **kw):
    args = dict(cos_power=2.0, footprint_power=1.0, ref_scale=1.0, fade_px=20.0,
                cos_limit=math.cos(math.radians(75)))
    args.update(kw)
    return view_weight(np.atleast_1d(np.float32(cos)), np.atleast_1d(np.float32(z)), 1000.0,
                       np.atleast_1d(np.float32(ed)), np.atleast_1d(vis), **args)[0]


def test_view_weight_known_values():
    """w = cos^(k+1) (f/z/ref)^(2p) fade: frontal unfaded at f = z gives 1; cos 0.5 gives
    0.125 for k = 2; half the distance gives 4x (footprint); hidden, beyond the grazing
    limit or at an edge gives 0; half the fade distance gives smoothstep(0.5) = 0.5."""
    assert _w(1.0) == pytest.approx(1.0)
    assert _w(0.5) == pytest.approx(0.125)
    assert _w(1.0, z=500.0) == pytest.approx(4.0)
    assert _w(1.0, vis=False) == 0 and _w(0.2) == 0 and _w(1.0, ed=0.0) == 0
    assert _w(1.0, ed=10.0) == pytest.approx(0.5)
    assert smoothstep(np.array([-1.0, 0.0, 1.0, 2.0])).tolist() == [0, 0, 1, 1]


def test_sample_is_bilinear_on_a_ramp():
    """Bilinear sampling of a linear ramp returns the ramp at fractional positions exactly
    (pixel centres at integers, OpenCV convention); more samples than one remap row."""
    H, W = 40, 50
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    img = np.stack([xx, yy, xx + 2 * yy], -1)
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [W - 1, H - 1], (10000, 2)).astype(np.float32)
    out = sample(img, px)
    assert out.shape == (10000, 3) and out.dtype == np.float32
    assert np.abs(out[:, 0] - px[:, 0]).max() < 2e-2 and np.abs(out[:, 1] - px[:, 1]).max() < 2e-2


def test_colour_correct_inverts_a_response():
    """Applying [A^-1 | -A^-1 b] to A x + b returns x; offset=False applies only A^-1."""
    rng = np.random.default_rng(2)
    A = np.eye(3) + rng.normal(0, 0.1, (3, 3))
    b = np.array([0.02, 0.03, 0.01])
    Ai = np.linalg.inv(A)
    M = np.hstack([Ai, (-Ai @ b)[:, None]])
    x = rng.uniform(0, 1, (100, 3)).astype(np.float32)
    y = (x @ A.T + b).astype(np.float32)
    assert np.abs(colour_correct(y, M) - x).max() < 1e-5
    assert np.abs(colour_correct(y - b.astype(np.float32), M, offset=False) - x).max() < 1e-5


def test_pyramid_positions_and_top_k_and_fill():
    """A level-L pyramid of a ramp sampled at to_level(px, L) returns the ramp (positions
    consistent); top_k orders by weight with ties to the lower view; fill_nearest copies
    each unknown pixel from its nearest known one."""
    yy, xx = np.mgrid[0:64, 0:64].astype(np.float32)
    img = np.stack([xx, yy, xx], -1)
    lo = lowpass_pyramid(img, 2)
    assert lo.shape == (16, 16, 3)
    px = np.array([[20.0, 30.0], [33.5, 21.25]], np.float32)
    assert np.abs(sample(lo, to_level(px, 2))[:, :2] - px).max() < 0.05
    i, w = top_k(np.array([[0.1, 0.5, 0.5, 0.0]], np.float32), 2)
    assert i.tolist() == [[1, 2]] and w.tolist() == [[0.5, 0.5]]
    vals = np.zeros((4, 4, 1), np.float32)
    known = np.zeros((4, 4), bool)
    vals[0, 0], vals[3, 3] = 1, 2
    known[0, 0] = known[3, 3] = True
    f = fill_nearest(vals, known)[:, :, 0]
    assert f[0, 1] == 1 and f[3, 2] == 2 and f[1, 1] == 1


def test_bad_shapes():
    """Malformed arguments name what was expected."""
    with pytest.raises(ValueError, match=r"positions must have shape \(N, 2\)"):
        sample(np.zeros((4, 4, 3), np.float32), np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match=r"M \(3, 4\)"):
        colour_correct(np.zeros((3, 3), np.float32), np.eye(3))


@pytest.mark.slow
def test_texture_frame_on_an_independent_render():
    """texture_frame reproduces a smooth solid texture from 6 ray-cast views (open3d, one
    ray per pixel, distorted cameras, per-camera colour response) to < 1 % RMS over
    texels seen by two or more views (away from eyeballs), and marks unseen texels with
    coverage 0: projection, visibility, colour correction and blending checked against
    a render that shares none of their code."""
    from stages.texture import Config
    from stages.texture.frame import FrameMesh, frame_views, texture_frame
    from tests.capture_pipeline.texture_scene import make_scene, render

    sc = make_scene(n_cams=6, image_scale=0.125, tex_size=512)
    imgs = {c.id: render(sc, c) for c in sc.cams}
    cfg = Config(resolution=512, geometry_resolution=512, depth_scale=1.0)
    mesh = FrameMesh(sc.vertices, sc.faces, sc.uvs, sc.face_uvs)
    ft = texture_frame(mesh, frame_views(sc.vertices, sc.cams, imgs.get, cfg), cfg)
    assert ft.planes.dtype == np.float16 and ft.planes.shape == (4, 512, 512)
    rgb = np.moveaxis(ft.planes[:3], 0, 2)
    vc = ft.geo.scatter(ft.view_count, fill=0)
    m = sc.gt_valid & (vc >= 2)
    assert m.mean() > 0.3
    rms = float(np.sqrt(np.mean((rgb[m] - sc.gt[m]) ** 2)))
    assert rms < 0.01, rms
    unseen = ft.geo.scatter((ft.view_count == 0) & ft.geo.inside, fill=False)
    assert unseen.any() and (ft.planes[3][unseen] == 0).all()


@pytest.mark.slow
def test_frame_level_inside_the_mesh_box_gives_the_whole_frame_bytes(monkeypatch):
    """The frames' Gaussian level is computed only inside the box the mesh projects to
    (stages.texture.frame._roi, plus a margin): the texture is byte for byte the one computed
    from the whole frames (8-bit sRGB frames, as a capture stores them), and the boxes
    are smaller than the frames."""
    import stages.texture.frame as tex
    from capture_pipeline.exchange.images import to_srgb8
    from capture_pipeline.schemas.capture import decode_table
    from stages.texture import Config
    from tests.capture_pipeline.texture_scene import make_scene, render

    sc = make_scene(n_cams=4, image_scale=0.125, tex_size=512)
    imgs = {c.id: to_srgb8(render(sc, c)) for c in sc.cams}
    cfg = Config(resolution=512, geometry_resolution=256)
    mesh = tex.FrameMesh(sc.vertices, sc.faces, sc.uvs, sc.face_uvs)
    table = lambda dt: decode_table(dt, "srgb")
    run = lambda: tex.texture_frame(mesh, tex.frame_views(sc.vertices, sc.cams, imgs.get, cfg,
                                                          decode_table=table), cfg)
    boxes = [tex._roi(sc.vertices, c, cfg.band_level) for c in sc.cams]
    assert all((x1 - x0) * (y1 - y0) < 0.9 * c.size[0] * c.size[1]
               for (x0, y0, x1, y1), c in zip(boxes, sc.cams))
    assert all(x0 % 4 == 0 and y0 % 4 == 0 for x0, y0, _, _ in boxes)
    a = run().planes
    monkeypatch.setattr(tex, "_roi", lambda v, cam, level: (0, 0) + tuple(cam.size))
    b = run().planes
    assert np.array_equal(a, b)


def test_texture_frame_channel_order_and_in_place_reads_give_the_same_bytes():
    """Frames handed over in OpenCV's B, G, R order (``bgr=True``: the colour matrices are
    permuted instead of the pixels) give the texture of R, G, B frames up to rounding
    (the colour products are summed in another order, which can flip the half float's
    last bit: 2^-10 relative), and
    frames decoded in place into the frame stack (``read_into``) give the texture of
    frames read as new arrays byte for byte."""
    import stages.texture.frame as tex
    from capture_pipeline.exchange.images import to_srgb8
    from capture_pipeline.schemas.capture import decode_table
    from stages.texture import Config
    from tests.capture_pipeline.texture_scene import make_scene, render

    sc = make_scene(n_cams=3, image_scale=0.0625, tex_size=256)
    rgb = {c.id: to_srgb8(render(sc, c)) for c in sc.cams}
    bgr = {k: np.ascontiguousarray(v[:, :, ::-1]) for k, v in rgb.items()}
    cfg = Config(resolution=512)
    table = lambda dt: decode_table(dt, "srgb")
    into = []

    def read_into(cid, out=None):
        if out is None:
            return bgr[cid]
        into.append(cid)
        out[...] = bgr[cid]
        return out

    mesh = tex.FrameMesh(sc.vertices, sc.faces, sc.uvs, sc.face_uvs)
    run = lambda read, **kw: tex.texture_frame(
        mesh, tex.frame_views(sc.vertices, sc.cams, read, cfg, decode_table=table, **kw), cfg).planes
    a = run(rgb.get)
    b = run(bgr.get, bgr=True)
    assert (a[3] > 0).mean() > 0.2
    np.testing.assert_allclose(b.astype(np.float32), a.astype(np.float32), rtol=2.0 ** -10, atol=1e-7)
    assert (a != b).mean() < 0.01
    assert np.array_equal(b, run(read_into, bgr=True, read_into=True))
    assert into  # at least one camera (those after the stack exists) was decoded in place
