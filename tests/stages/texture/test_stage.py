"""Texture stage on synthetic captures with ground-truth meshes and rig.

Capture: 12 cameras at 1/8 of 4096x3000 (512x375 px), 3 frames, ground-truth textures
512x512 in the same packed UV layout the stage writes (capture_pipeline.geometry.uv: origin
bottom-left, texel centres at (i + 0.5) / R; EXR row 0 = top).  Matched resolution: the
nearest camera sees the face at ~0.11 mm/px at full resolution (f ~ 10,000 px at
~1,100 mm), 0.88 mm/px at 1/8; the ICT face island spans ~420 mm per UV unit, so a
512 texture has 0.82 mm texels: one texel ~ one pixel of the nearest camera.
Colour: cameras respond ``gains * (M x) + black``; import_rig turns gt/rig.json's
response into the rig's correction, so the stage's output is in the scene-linear space
of gt/textures (compared in linear RGB, peak 1).

Comparison mask: texels that two or more cameras see (the stage's view count) on every
part except the eyeballs, which the renderer shades procedurally (fixtures.skin's eye
colour), not from the texture, so their texels of gt/textures are not what any camera saw.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from capture_pipeline.engine.testing import run_stage
from capture_pipeline.errors import ConfigError, InputError
from capture_pipeline.exchange.images import decode_image, read_exr
from capture_pipeline.imaging.metrics import masked_psnr, masked_ssim
from capture_pipeline.store import Store
from capture_pipeline.thresholds import (
    TEXTURE_FLICKER_RATIO_MAX,
    TEXTURE_MIN_PSNR_DB,
    TEXTURE_MIN_SSIM,
    TEXTURE_SEAM_RATIO_MAX,
)
from tests.conftest import ROOT, store_snapshot

RES = 512
OV = {"texture": {"resolution": RES}}  # the default geometry grid: RES / 2
SYNTH = dict(frames=3, scale=0.125, cameras=12, seed=0, texture_size=RES)


def _synth(**kw):
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    return cached_synth(**{**SYNTH, "audio": speech_wav(), **kw})


def _raws(root: Path, **kw) -> dict:
    return {"capture": root / "capture", "rig_dir": root / "gt" / "rig.json",
            "meshes": root / "gt" / "meshes", **kw}


def _valid_mask(root: Path, R: int) -> np.ndarray:
    """Island texels of every part but the eyeballs (see the module docstring)."""
    from capture_pipeline.geometry.texel_map import build_texel_map

    tpl = np.load(root / "gt" / "template" / "template.npz")
    names = [str(s) for s in tpl["part_names"]]
    tm = build_texel_map(tpl["uvs"], tpl["face_uvs"], R, 0)
    part = tpl["part"][tpl["faces"][tm.tri, 0]]
    eye = np.isin(part, [names.index("eyeball_left"), names.index("eyeball_right")])
    return tm.scatter(~eye, fill=False)


def _texture(view, f: int) -> np.ndarray:
    return decode_image(view.bytes(f"textures/{f:06d}.exr"), ".exr", f"textures/{f:06d}.exr")


@pytest.fixture(scope="module")
def gt_run(tmp_path_factory):
    root = _synth()
    store = Store(str(tmp_path_factory.mktemp("tex") / "store"))
    view = run_stage("texture", _raws(root, gt_textures=root / "gt" / "textures"), store, overrides=OV)
    return root, store, view


def test_accuracy_against_ground_truth(gt_run):
    """Over texels two or more cameras see: PSNR >= 38 dB and SSIM >= 0.97 against
    gt/textures/<frame>.exr, every frame (issue 5), at matched resolution (module doc)."""
    root, _, view = gt_run
    valid = _valid_mask(root, RES)
    stats = view.array("stats/000000.npy")
    assert stats.shape == (3, RES, RES, 3)
    for f in range(3):
        tex = _texture(view, f)[:, :, :3].astype(np.float32)
        gt = read_exr(root / "gt" / "textures" / f"{f:06d}.exr")[:, :, :3].astype(np.float32)
        m = valid & (stats[f, :, :, 0] >= 2)
        assert m.mean() > 0.5, "most of the layout is seen twice"
        p, s = masked_psnr(tex, gt, m), masked_ssim(tex, gt, m)
        print(f"frame {f}: PSNR {p:.2f} dB, SSIM {s:.4f} over {m.mean():.1%} of the texels")
        assert p >= TEXTURE_MIN_PSNR_DB, p
        assert s >= TEXTURE_MIN_SSIM, s


def test_outputs_schema(gt_run):
    """Per frame: tiled (64) ZIP half RGBA EXR with alpha = coverage in [0, 1], 0 where
    no camera saw the texel and outside the islands; an 8-bit PNG preview; per-chunk view
    count / weight sum / coverage, dominant camera and flicker sums; QA figures."""
    import OpenImageIO as oiio

    root, store, view = gt_run
    members = view.members()
    for f in range(3):
        assert f"textures/{f:06d}.exr" in members and f"previews/{f:06d}.png" in members
    path = store.blob_path(view.entry("textures/000001.exr")["digest"])
    inp = oiio.ImageInput.open(path)
    spec = inp.spec()
    assert (spec.width, spec.height, spec.nchannels) == (RES, RES, 4)
    assert spec.format == oiio.TypeDesc("half") and spec.tile_width == 64
    assert spec.get_string_attribute("compression").startswith("zip")
    inp.close()
    tex = _texture(view, 1)
    a = tex[:, :, 3]
    st = view.array("stats/000000.npy")[1].astype(np.float32)
    assert a.min() >= 0 and a.max() <= 1
    unseen = (st[:, :, 0] == 0) & (a > 0) & (_valid_mask(root, RES))
    assert unseen.mean() < 1e-3, "texels no camera saw have alpha 0"
    assert (st[:, :, 1] >= 0).all() and set(np.unique(st[:, :, 0])) <= set(range(13))
    dom = view.array("dominant/000000.npy")
    assert dom.shape == (3, RES, RES) and dom.min() >= -1 and dom.max() < 12
    png = view.bytes("previews/000000.png")
    assert png.startswith(b"\x89PNG")
    m = view.manifest["qa"]["metrics"]
    assert m["observed_fraction"]["ok"] is True
    for fig in ("coverage", "dominant_camera", "flicker", "crop_eye", "crop_lips", "crop_cheek"):
        assert f"qa/figures/{fig}.png" in members
    assert "texel_map.npz" in members, "the shared texel map is referenced from the store"
    # optional ground truth (raw input gt_textures): error map and PSNR / SSIM in the QA
    assert "qa/figures/gt_error.png" in members
    assert m["gt_psnr_db"]["value"] > TEXTURE_MIN_PSNR_DB - 3 and m["gt_ssim"]["value"] > 0.9


def test_seams_no_larger_than_interior_steps(gt_run):
    """Mean colour step across UV seams <= 1.5x the step between neighbouring texels
    inside the islands at the seams (capture_pipeline.imaging.seams.seam_ratio; fully covered
    texels of the QA frame; issue 5)."""
    _, _, view = gt_run
    r = view.manifest["qa"]["metrics"]["seam_ratio"]["value"]
    print(f"seam ratio {r:.3f}")
    assert r <= TEXTURE_SEAM_RATIO_MAX


def test_rerun_is_a_cache_hit(gt_run, tmp_path):
    """The same inputs and config again: the same artifact, nothing new in the store."""
    root, store, view = gt_run
    before = store_snapshot(Path(store.backend.root))
    again = run_stage("texture", _raws(root, gt_textures=root / "gt" / "textures"), store, overrides=OV)
    assert again.id == view.id
    assert store_snapshot(Path(store.backend.root)) == before


def test_frames_range(gt_run):
    """texture.frames = [1, 3] textures frames 1 and 2 only, named by capture frame,
    identical to the full run's frames 1 and 2."""
    root, store, view = gt_run
    ov = {"texture": {**OV["texture"], "frames": [1, 3]}}
    part = run_stage("texture", _raws(root), store, overrides=ov)
    ex = sorted(m for m in part.members() if m.startswith("textures/"))
    assert ex == ["textures/000001.exr", "textures/000002.exr"]
    assert np.array_equal(_texture(part, 2), _texture(view, 2))


# ---------------------------------------------------------------- bad input

def _rig_copy(root: Path, tmp: Path, edit) -> Path:
    rig = json.loads((root / "gt" / "rig.json").read_text())
    edit(rig)
    p = tmp / "rig" / "rig.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(rig))
    return p


def test_frames_out_of_range(gt_run):
    """--frames past the last mesh frame: ConfigError naming the range and the limit."""
    root, store, _ = gt_run
    with pytest.raises(ConfigError, match=r"texture.frames: \[2, 9\) reaches past the last frame.*0..2"):
        run_stage("texture", _raws(root), store, overrides={"texture": {**OV["texture"], "frames": [2, 9]}})
    with pytest.raises(ConfigError, match=r"frames must be empty or \[A, B\]"):
        run_stage("texture", _raws(root), store, overrides={"texture": {**OV["texture"], "frames": [3, 1]}})


def test_camera_not_in_rig(gt_run):
    """A configured camera the rig does not have: ConfigError naming it."""
    root, store, _ = gt_run
    with pytest.raises(ConfigError, match=r"camera 'cam99' is not in the rig"):
        run_stage("texture", _raws(root), store,
                  overrides={"texture": {**OV["texture"], "cameras": ["cam00", "cam99"]}})


def test_rig_capture_resolution_mismatch(gt_run, tmp_path):
    """A rig calibrated at an image size that the capture is not a scaled copy of:
    InputError naming the camera and both sizes."""
    root, store, _ = gt_run

    def squash(rig):
        rig["cameras"]["cam03"]["image_size"] = [512, 512]
    rig = _rig_copy(root, tmp_path, squash)
    with pytest.raises(InputError, match=r"camera cam03: capture resolution 512x375 is not a scaled copy of "
                                         r"the rig's 512x512"):
        run_stage("texture", _raws(root, rig_dir=rig), store, overrides=OV)


def test_mesh_sequence_in_another_topology(gt_run, tmp_path):
    """A mesh sequence whose vertices do not fit its faces (fewer vertices than the
    template topology): InputError naming the frames and the expected shape."""
    from capture_pipeline.schemas.mesh_sequence import MeshSequence

    _, _, view = gt_run
    ms_view = run_stage("import_meshes", {"meshes": gt_run[0] / "gt" / "meshes"}, gt_run[1])

    class Short:
        """The real mesh_sequence with its vertex chunk cut to 1000 vertices."""
        attrs = ms_view.attrs

        def array(self, name):
            a = ms_view.array(name)
            return a[:, :1000] if name.startswith("vertices/") else a

    ms = MeshSequence(Short())
    with pytest.raises(InputError, match=r"meshes: frames 0..2 have vertices of shape \(1000, 3\), "
                                         r"expected \(\d+, 3\)"):
        ms.vertices(1)


# ---------------------------------------------------------------- CLI

@pytest.mark.slow
def test_cli_end_to_end(gt_run, tmp_path):
    """`capture-pipeline texture CAPTURE --rig RIG --meshes DIR --out OUT --resolution 512
    --frames 1:3` writes one EXR and one PNG preview per frame under OUT and exits 0;
    the second call is a cache hit with the same files."""
    root, _, view = gt_run
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    args = [sys.executable, "-m", "capture_pipeline.cli", "texture", str(root / "capture"),
            "--rig", str(root / "gt" / "rig.json"), "--meshes", str(root / "gt" / "meshes"),
            "--out", str(out), "--resolution", str(RES), "--frames", "1:3",
            "--store", str(tmp_path / "store"), "--set", f"geometry_resolution={RES // 2}"]
    p = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    exrs = sorted(x.relative_to(out).as_posix() for x in out.rglob("*.exr"))
    pngs = sorted(x.relative_to(out).as_posix() for x in out.rglob("previews/*.png"))
    assert exrs == ["textures/000001.exr", "textures/000002.exr"], exrs
    assert pngs == ["previews/000001.png", "previews/000002.png"], pngs
    full = _texture(view, 1)
    got = read_exr(out / "textures" / "000001.exr")
    assert np.array_equal(got, full)
    p2 = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert p2.returncode == 0 and "cache" in (p2.stdout + p2.stderr).lower()
    bad = args[:]
    bad[bad.index("1:3")] = "1:30"
    p3 = subprocess.run(bad, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert p3.returncode == 2 and "texture.frames" in p3.stderr
    # --gt-textures adds the ground-truth comparison to the report (a headline metric).
    # It covers every island texel seen twice, eyeballs included (the renderer shades them
    # procedurally, not from the texture), so it reads ~37 dB, below the skin-only 38 dB of
    # test_accuracy_against_ground_truth; the GT texture against itself shifted by one
    # texel scores 32.9 dB and flipped 12.4 dB, so 35 dB says the right frame and layout.
    p4 = subprocess.run(args + ["--gt-textures", str(root / "gt" / "textures")], capture_output=True,
                        text=True, env=env, cwd=ROOT, timeout=600)
    assert p4.returncode == 0, p4.stderr
    psnr = [ln for ln in p4.stdout.splitlines() if ln.strip().startswith("gt_psnr_db:")]
    assert psnr and float(psnr[0].split()[1]) >= 35.0, p4.stdout


# ---------------------------------------------------------------- temporal consistency

@pytest.mark.slow
def test_temporal_flicker_of_a_static_head(tmp_path):
    """Static head, neutral face, new sensor noise every frame (synthesize static=True):
    the texel std over time is within 1.2x of what sensor noise alone leaves after
    averaging the views.

    Reference ("sensor noise after averaging the views"): the same frames through the
    same projection, visibility, weights and image interpolation (bicubic), blended as a
    plain weighted mean of every view that sees the texel (band_level = 0, whose default
    geometry grid is the texture itself, so every texel is its own weighted mean), which is the
    noise of averaging the views;
    the default band-split blend takes its high band from the best views only and must
    not be noisier than 1.2x that.  Both are compared by the median over texels seen by
    two or more cameras (eyeballs excluded) of the per-texel std over 8 frames (ddof 1).
    With ground-truth meshes nothing but the images changes between frames, so the
    reference is exactly the sensor noise (plus 8-bit quantisation) carried through the
    view average; the ratio isolates what the band split adds.
    """
    root = _synth(frames=8, static=True)
    store = Store(str(tmp_path / "store"))
    valid = _valid_mask(root, RES)

    def std_map(extra):
        v = run_stage("texture", _raws(root), store, overrides={"texture": {**OV["texture"], **extra}})
        stack = np.stack([_texture(v, f)[:, :, :3].astype(np.float64) for f in range(8)])
        vc = v.array("stats/000000.npy")[0, :, :, 0]
        return stack.std(axis=0, ddof=1).mean(axis=2), valid & (vc >= 2)

    s_blend, m = std_map({})
    s_ref, _ = std_map({"band_level": 0})
    ratio = float(np.median(s_blend[m]) / np.median(s_ref[m]))
    print(f"flicker: median std {np.median(s_blend[m]):.5f} (blend) vs {np.median(s_ref[m]):.5f} "
          f"(average of the views): ratio {ratio:.3f}")
    assert np.median(s_ref[m]) > 0, "sensor noise must show"
    assert ratio <= TEXTURE_FLICKER_RATIO_MAX


def test_island_mask_from_the_layout_equals_the_area_average():
    """The preview/QA island masks computed from the memoised layout (block counts of its
    dense mask) equal the area average of the scattered texel list, with and without
    the gutter, for sizes that divide the resolution (other sizes take the average)."""
    from capture_pipeline.geometry.texel_map import build_texel_map
    from stages.texture.frame import Layout
    from stages.texture.qa import island_mask

    uvs = np.array([[0.05, 0.05], [0.45, 0.05], [0.05, 0.45],
                    [0.6, 0.2], [0.9, 0.2], [0.9, 0.8], [0.6, 0.8]], np.float32)
    fu = np.array([[0, 1, 2], [3, 4, 5], [3, 5, 6]])
    tm = build_texel_map(uvs, fu, 256, gutter=4)
    lay = Layout(tm, tm)
    for size in (256, 64, 32, 100):
        for inside_only in (False, True):
            a = island_mask(tm, size, inside_only)
            b = island_mask(tm, size, inside_only, layout=lay)
            assert a.shape == (size, size) and (a == b).all(), (size, inside_only)
            assert 0.1 < a.mean() < 0.6


def test_geometry_grid_rule():
    """geometry_resolution 0 (the default) is half the texture up to 1024 (the texture
    itself without a band split, whose colours all come from the grid); an explicit
    grid is capped at the texture; other values are a config error."""
    from stages.texture import Config
    from stages.texture.frame import geometry_grid

    assert [geometry_grid(Config(resolution=r)) for r in (512, 1024, 2048, 8192)] == [256, 512, 1024, 1024]
    assert geometry_grid(Config(resolution=512, band_level=0)) == 512
    assert geometry_grid(Config(resolution=1024, geometry_resolution=300)) == 300
    assert geometry_grid(Config(resolution=1024, geometry_resolution=4096)) == 1024
    with pytest.raises(ValueError, match="geometry_resolution 0 \\(auto\\) or in 64..8192"):
        Config(resolution=1024, geometry_resolution=32)


def test_preview_marks_unseen_texels_and_background():
    """preview_png: seen island texels are the sRGB of their colour (to_srgb8's codes, at
    most one off), unobserved island texels (alpha 0) magenta, background black."""
    from capture_pipeline.exchange.png import decode_png
    from capture_pipeline.imaging.colour import to_srgb8
    from stages.texture.encode import preview_png

    rng = np.random.default_rng(4)
    small = rng.random((16, 16, 4), dtype=np.float32)
    small[:, :, 3] = 1
    small[2:5, 3:7, 3] = 0           # unseen
    island = np.ones((16, 16), bool)
    island[10:, :] = False           # background
    img = decode_png(preview_png(small, island))
    assert (img[2:5, 3:7] == (255, 0, 255)).all()
    assert (img[10:] == 0).all()
    seen = island.copy()
    seen[2:5, 3:7] = False
    ref = to_srgb8(small[:, :, :3])
    assert np.abs(img[seen].astype(int) - ref[seen]).max() <= 1


def test_full_size_preview_from_half_planes():
    """preview_png_full (half planes at their own size, one table lookup per value) gives
    to_srgb8's codes exactly, with the same unseen and background marks."""
    from capture_pipeline.exchange.png import decode_png
    from capture_pipeline.imaging.colour import to_srgb8
    from stages.texture.encode import preview_png_full

    rng = np.random.default_rng(7)
    planes = rng.random((4, 16, 16), dtype=np.float32).astype(np.float16)
    planes[3] = 1
    planes[3, 2:5, 3:7] = 0
    island = np.ones((16, 16), bool)
    island[10:, :] = False
    img = decode_png(preview_png_full(planes, island))
    assert (img[2:5, 3:7] == (255, 0, 255)).all() and (img[10:] == 0).all()
    seen = island.copy()
    seen[2:5, 3:7] = False
    ref = to_srgb8(np.moveaxis(planes[:3], 0, 2).astype(np.float32))
    assert np.array_equal(img[seen], ref[seen])


def test_flicker_means_from_the_preview_equal_direct_block_means():
    """The flicker sums' (S, S) RGB means taken as 2 x 2 means of the (2S, 2S) preview's
    block means equal the planes' own S-block means to float32 rounding."""
    from stages.texture.encode import downsample, stats_rgb

    rng = np.random.default_rng(8)
    planes = rng.random((4, 64, 64), dtype=np.float32).astype(np.float16)
    direct = stats_rgb(planes, None, 8)
    via = stats_rgb(planes, downsample(planes, 16), 8)
    assert direct.shape == via.shape == (8, 8, 3)
    np.testing.assert_allclose(via, direct, rtol=1e-6)


def test_coverage_threshold_on_half_bits_equals_the_float_compare():
    """above (a uint16 compare of half-float coverage) equals ``alpha > x`` on every
    finite non-negative half, for thresholds that are and are not halves themselves."""
    from stages.texture.qa import above

    alpha = np.arange(0x7C00, dtype=np.uint16).view(np.float16)
    for x in (0.999, 0.5, 0.99951171875, 1e-3):
        assert np.array_equal(above(alpha, x), alpha > x), x


def test_unmeasurable_seam_qa_is_null_not_a_crash(tmp_path):
    """Three cameras at 1/32 scale leave the QA frame without a fully covered texel at a
    seam: the seam measure is undefined (NaN), which JSON cannot hold.  The stage must
    still finish, with the measure stored as null (shown as not measured) and the
    texture itself written."""
    root = _synth(frames=2, scale=0.03125, cameras=3, seed=1, texture_size=256)
    view = run_stage("texture", _raws(root), Store(str(tmp_path / "store")), overrides=OV)
    m = view.manifest["qa"]["metrics"]
    assert m["seam_ratio"]["value"] is None and m["seam_ratio"]["ok"] is None
    assert view.entry("textures/000001.exr")["size"] > 0
