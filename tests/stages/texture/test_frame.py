"""texture_frame on an independently ray-cast scene (tests/capture_pipeline/texture_scene).

(The unit tests of the former imaging/blend.py moved to test_colour.py, test_sampling.py,
test_pyramid.py and tests/stages/texture/test_kernels.py; these frame-level tests belong
with the texture stage's and live in tests/stages/texture/.)"""

from __future__ import annotations

import numpy as np
import pytest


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
    from capture_pipeline.imaging.colour import to_srgb8
    from capture_pipeline.schemas.capture import decode_table
    from stages.texture import Config
    from tests.capture_pipeline.texture_scene import make_scene, render

    sc = make_scene(n_cams=4, image_scale=0.125, tex_size=512)
    imgs = {c.id: to_srgb8(render(sc, c)) for c in sc.cams}
    cfg = Config(resolution=512, geometry_resolution=256)
    mesh = tex.FrameMesh(sc.vertices, sc.faces, sc.uvs, sc.face_uvs)

    def table(dt):
        return decode_table(dt, "srgb")

    def run():
        return tex.texture_frame(mesh, tex.frame_views(sc.vertices, sc.cams, imgs.get, cfg,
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
    from capture_pipeline.imaging.colour import to_srgb8
    from capture_pipeline.schemas.capture import decode_table
    from stages.texture import Config
    from tests.capture_pipeline.texture_scene import make_scene, render

    sc = make_scene(n_cams=3, image_scale=0.0625, tex_size=256)
    rgb = {c.id: to_srgb8(render(sc, c)) for c in sc.cams}
    bgr = {k: np.ascontiguousarray(v[:, :, ::-1]) for k, v in rgb.items()}
    cfg = Config(resolution=512)

    def table(dt):
        return decode_table(dt, "srgb")

    into = []

    def read_into(cid, out=None):
        if out is None:
            return bgr[cid]
        into.append(cid)
        out[...] = bgr[cid]
        return out

    mesh = tex.FrameMesh(sc.vertices, sc.faces, sc.uvs, sc.face_uvs)

    def run(read, **kw):
        return tex.texture_frame(
            mesh, tex.frame_views(sc.vertices, sc.cams, read, cfg, decode_table=table, **kw), cfg).planes

    a = run(rgb.get)
    b = run(bgr.get, bgr=True)
    assert (a[3] > 0).mean() > 0.2
    np.testing.assert_allclose(b.astype(np.float32), a.astype(np.float32), rtol=2.0 ** -10, atol=1e-7)
    assert (a != b).mean() < 0.01
    assert np.array_equal(b, run(read_into, bgr=True, read_into=True))
    assert into  # at least one camera (those after the stack exists) was decoded in place
