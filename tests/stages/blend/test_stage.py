"""Blend stage on the texture tests' synthetic capture, and its tone transfer on three
simulated skins from light to dark.

Capture: the texture stage's test capture (12 cameras at 1/8 scale, 3 frames, seed 0,
ground-truth textures 512 x 512 in the packed ICT layout), textured at 512 through the
store, then blended with the bundled ICT template (whose albedo is a deep dark skin, tone
1.5 on the simulator's light -> dark line, 37 CIEDE2000 from this subject).

Ground truth: ``gt/textures/<frame>.exr`` is the subject's albedo x wrinkle shading in
the texture's colour space; the stage never sees it.  The tone is compared where it
matters, in a band on the template side of the blend boundary: texels whose template
alpha is 0 within 10 mm (on the template neutral's surface) of a texel the capture fills
(alpha 1), on skin in both the template and the subject (not hair: CIEDE2000 to the
skin median below 6 for the template's albedo, below 15 for the subject's ground truth;
not the mouth, eyes or eye sockets), both low-passed (Gaussian sigma 2 texels) so the
comparison is of tone, not of pores.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_pipeline.engine.testing import run_stage
from capture_pipeline.errors import InputError
from capture_pipeline.exchange.images import decode_image, read_exr
from capture_pipeline.store import Store
from capture_pipeline.thresholds import BLEND_BOUNDARY_RATIO_MAX, BLEND_TONE_DE_MAX, BLEND_UNCHANGED_MIN_PSNR_DB
from tests.conftest import ROOT, store_snapshot

RES = 512
OV = {"texture": {"resolution": RES}}
SYNTH = dict(frames=3, scale=0.125, cameras=12, seed=0, texture_size=RES)
#: Band beside the boundary (mm on the template neutral) and the low-pass (texels).
BAND_MM = 10.0
LOWPASS_TEXELS = 2.0
#: The per-texel measure's floor is measured, not assumed: two independent skins of the
#: same simulated tone (seeds 11 and 12) differ texel by texel in the band by 3.1-3.9
#: CIEDE2000 at this low-pass (their own mottling), so the per-texel mean is a texture
#: measure as much as a tone measure; the toned template must be no further from the
#: subject than such a twin, as well as within the issue's 2.5.
TWIN_SEED = 12


def _synth():
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    return cached_synth(**{**SYNTH, "audio": speech_wav()})


def _raws(root: Path, **kw) -> dict:
    return {"capture": root / "capture", "rig_dir": root / "gt" / "rig.json",
            "meshes": root / "gt" / "meshes", **kw}


def _exr(view, f: int) -> np.ndarray:
    return decode_image(view.bytes(f"textures/{f:06d}.exr"), ".exr", f"textures/{f:06d}.exr")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = _synth()
    store = Store(str(tmp_path_factory.mktemp("blend") / "store"))
    tex = run_stage("texture", _raws(root), store, overrides=OV)
    view = run_stage("blend", _raws(root), store, overrides=OV)
    return root, store, tex, view


@pytest.fixture(scope="module")
def template():
    from capture_pipeline.exchange.template import default_template

    return default_template()


def _full_alpha(tpl, tex: np.ndarray) -> np.ndarray:
    """Texels whose blend alpha is 1: inside the feathered template mask, full coverage,
    observed all around (the stage's own definition, stages/blend/kernels.py)."""
    from stages.blend import Config
    from stages.blend.kernels import feathered_mask, observed_feather

    fe = Config().feather
    fm = feathered_mask(tpl.alpha_weight(), tex.shape[0], fe)
    return (fm >= 1) & (tex[:, :, 3] >= 1) & (observed_feather(tex[:, :, 3], fe) >= 1)


def test_outputs_schema(run):
    """Per frame a half RGB EXR at the texture's resolution and a PNG preview; per chunk
    the alpha; tone.json; the report's figures."""
    import OpenImageIO as oiio

    _, store, _, view = run
    members = view.members()
    for f in range(3):
        assert f"textures/{f:06d}.exr" in members and f"previews/{f:06d}.png" in members
    inp = oiio.ImageInput.open(store.blob_path(view.entry("textures/000001.exr")["digest"]))
    spec = inp.spec()
    assert (spec.width, spec.height, spec.nchannels) == (RES, RES, 3) and spec.format == oiio.TypeDesc("half")
    inp.close()
    assert view.array("alpha/000000.npy").shape == (3, RES, RES)
    assert view.bytes("previews/000000.png").startswith(b"\x89PNG")
    for fig in ("before_after", "alpha", "tone_swatches", "crop_0", "crop_1", "crop_2"):
        assert f"qa/figures/{fig}.png" in members, fig
    tone = json.loads(view.bytes("tone.json"))
    assert tone["frames"] == [0, 1, 2] and tone["subject"]["n_texels"] > 10000


def test_alpha_one_texels_unchanged_and_no_texel_unset(run, template):
    """Every frame: texels with alpha 1 (full coverage inside the template mask) are the
    texture stage's values bit for bit (infinite PSNR >= the issue's 60 dB) over a large
    part of the layout; no texel is NaN or infinite; every island texel the input did not
    leave black has a colour (the template fills what the cameras did not see)."""
    from capture_pipeline.imaging.metrics import masked_psnr
    from stages.blend.qa import island_texels

    _, _, tex_view, view = run
    island = island_texels(template, RES)
    for f in range(3):
        tex, out = _exr(tex_view, f), _exr(view, f)
        full = _full_alpha(template, tex)
        assert full[island].mean() > 0.3, full[island].mean()
        assert np.array_equal(out[full], tex[:, :, :3][full])
        assert masked_psnr(out, tex[:, :, :3], full) >= BLEND_UNCHANGED_MIN_PSNR_DB
        assert np.isfinite(out).all()
        black = island & (out == 0).all(axis=2) & (tex[:, :, :3] > 0).any(axis=2)
        assert black.sum() == 0, black.sum()
        unseen = island & (tex[:, :, 3] == 0)
        assert unseen.sum() > 0.1 * island.sum() and (out[unseen] > 0).any(axis=1).mean() > 0.999
    m = view.manifest["qa"]["metrics"]
    assert m["unset_texels"]["value"] == 0 and m["unchanged_psnr_db"]["value"] == 999.0


def test_template_region_does_not_flicker(run, template):
    """The template region (beyond the multi-band blend's reach of the template mask) has
    per-texel std 0 over the sequence, on a good part of the layout."""
    from stages.blend import Config
    from stages.blend.kernels import auto_levels, feathered_mask, reach
    from stages.blend.qa import island_texels

    _, _, _, view = run
    fm = feathered_mask(template.alpha_weight(), RES, Config().feather)
    region = ~reach(fm, auto_levels(RES)) & island_texels(template, RES)
    assert region.sum() > 0.2 * island_texels(template, RES).sum()
    stack = np.stack([_exr(view, f)[region] for f in range(3)])
    assert float(stack.std(axis=0).max()) == 0.0
    assert view.manifest["qa"]["metrics"]["template_constant"]["value"] is True


def test_boundary_and_seams(run):
    """Colour step across the blend boundary (outer edge, middle, inner edge of the alpha)
    and across the UV seams <= 1.5 x the step beside them (the texture QA's seam measure)."""
    m = run[3].manifest["qa"]["metrics"]
    for k in ("boundary_ratio", "boundary_ratio_outer", "boundary_ratio_middle", "boundary_ratio_inner",
              "seam_ratio"):
        print(f"{k}: {m[k]['value']:.3f}")
        assert m[k]["value"] <= BLEND_BOUNDARY_RATIO_MAX, k


def _band_de(tpl, out: np.ndarray, gt: np.ndarray, alpha: np.ndarray, fm: np.ndarray, tone: dict) -> dict:
    """Mean CIEDE2000 (low-passed) between the blended texture and the ground truth in the
    band beside the boundary (module doc)."""
    from scipy.spatial import cKDTree

    from capture_pipeline.geometry.texel_map import get_texel_map, interpolate
    from stages.blend.tone import delta_e, lab_of

    R = out.shape[0]
    tm = get_texel_map(tpl.uvs, tpl.face_uvs, R, 0)
    texel = np.asarray(tm.texel)
    pos = interpolate(tm, tpl.vertices, tpl.faces)
    names = list(tpl.region_names)
    skin = np.isin(tpl.regions[tpl.faces[np.asarray(tm.tri)]],
                   [names.index(n) for n in ("scalp_neck", "face", "forehead", "temple_L", "temple_R", "scalp")]
                   ).all(axis=1)
    cap = alpha.reshape(-1)[texel] >= 0.999
    d, _ = cKDTree(pos[cap]).query(pos, k=1, distance_upper_bound=2 * BAND_MM)

    def lab(img):
        return lab_of(cv2.GaussianBlur(np.ascontiguousarray(img, np.float32), (0, 0), LOWPASS_TEXELS
                                       ).reshape(-1, 3)[texel])

    lo, lg = lab(out), lab(gt)
    la = lab(cv2.resize(tpl.albedo_linear(), (R, R), interpolation=cv2.INTER_AREA))
    no_hair = (delta_e(la, np.array(tone["template_before"]["median"])) < 6) & \
              (delta_e(lg, np.array(tone["subject"]["median"])) < 15)
    band = (fm.reshape(-1)[texel] == 0) & (d < BAND_MM) & skin & no_hair
    de = delta_e(lo[band], lg[band])
    return {"n": int(band.sum()), "mean": float(de.mean()), "of_means": float(delta_e(lo[band].mean(0),
                                                                                       lg[band].mean(0)))}


def test_toned_template_matches_the_subject_beside_the_boundary(run, template):
    """CIEDE2000 between the blended texture's template side and the subject's
    ground-truth skin in the band beside the boundary <= 2.5 (issue 13), every frame, both
    between the band's mean colours and as the mean over its texels (printed); the
    template's skin started 37 units away."""
    from stages.blend import Config
    from stages.blend.kernels import feathered_mask

    root, _, _, view = run
    tone = json.loads(view.bytes("tone.json"))
    assert tone["de2000_before"] >= 15
    fm = feathered_mask(template.alpha_weight(), RES, Config().feather)
    alphas = view.array("alpha/000000.npy").astype(np.float32)
    for f in range(3):
        gt = read_exr(root / "gt" / "textures" / f"{f:06d}.exr")[:, :, :3]
        r = _band_de(template, _exr(view, f), gt, alphas[f], fm, tone)
        print(f"frame {f}: band of {r['n']} texels, mean CIEDE2000 {r['mean']:.2f}, of the means {r['of_means']:.2f}")
        assert r["n"] > 1000 and r["of_means"] <= BLEND_TONE_DE_MAX and r["mean"] <= BLEND_TONE_DE_MAX


def test_tone_transfer_three_subjects_light_to_dark(run, template):
    """The tone transfer and blend (the stage's functions) on three simulated skins at the
    light end, middle and dark end of the simulator's line (tones 0, 0.4, 0.75; the
    template is 1.5), each >= 15 CIEDE2000 from the template: the capture is the subject's
    ground-truth albedo with frame 0's real coverage, so only the tone is under test.
    In the band beside the boundary, CIEDE2000 <= 2.5 between the band's mean colours
    (measured 0.87, 0.80, 0.74) and as the per-texel mean (2.21, 2.13, 1.93), and the
    per-texel mean below that of a second skin of the subject's own tone (TWIN_SEED:
    3.94, 3.57, 3.08): the template is toned as close as a twin could be."""
    from fixtures.skin import make_skin
    from fixtures.template_albedo import _ToneOverride, generic_head
    from stages.blend import Config
    from stages.blend.kernels import auto_levels, blend_frame, feathered_mask, log_template
    from stages.blend.tone import delta_e, lab_of, robust_stats, skin_texels, subject_tone, to_grid, tone_albedo

    cfg = Config()
    R = 256
    cov = to_grid(_exr(run[2], 0)[:, :, 3], R)
    head = generic_head()
    albedo = template.albedo_linear()
    fm = feathered_mask(template.alpha_weight(), R, cfg.feather)
    idx = skin_texels(template, R, cfg)
    for tone_value in (0.0, 0.4, 0.75):
        skin = make_skin(head, R, _ToneOverride(np.random.default_rng(11), tone_value)).albedo
        subj, used = subject_tone([(skin, cov)], idx, cfg.tone_min_coverage)
        tpl = robust_stats(lab_of(to_grid(albedo, R).reshape(-1, 3)[idx[used]]))
        before = float(delta_e(np.array(tpl["median"]), np.array(subj["median"])))
        toned, _ = tone_albedo(albedo, tpl, subj, cfg)
        tex = np.concatenate([skin, cov[:, :, None]], axis=2)
        planes, a = blend_frame(tex, fm, log_template(to_grid(toned, R)), auto_levels(R), cfg.feather)
        out = np.moveaxis(planes, 0, 2).astype(np.float32)
        stats = {"template_before": tpl, "subject": subj}
        r = _band_de(template, out, skin, a, fm, stats)
        twin = make_skin(head, R, _ToneOverride(np.random.default_rng(TWIN_SEED), tone_value)).albedo
        floor = _band_de(template, twin, skin, a, fm, stats)
        print(f"tone {tone_value}: subject L*a*b* {np.round(subj['median'], 1)}, {before:.1f} CIEDE2000 from "
              f"the template; band of {r['n']}: mean {r['mean']:.2f}, of the means {r['of_means']:.2f}; "
              f"a twin of the same tone: mean {floor['mean']:.2f}")
        assert before >= 15
        assert r["n"] > 200 and r["of_means"] <= BLEND_TONE_DE_MAX and r["mean"] <= BLEND_TONE_DE_MAX
        assert r["mean"] < floor["mean"]


def test_rerun_is_a_cache_hit(run):
    """The same inputs and config again: the same artifact, nothing new in the store."""
    root, store, _, view = run
    before = store_snapshot(Path(store.backend.root))
    again = run_stage("blend", _raws(root), store, overrides=OV)
    assert again.id == view.id
    assert store_snapshot(Path(store.backend.root)) == before


# ---------------------------------------------------------------- bad input

def _template_copy(tmp: Path, edit=None, drop: str | None = None) -> Path:
    from capture_pipeline.exchange.template import DEFAULT_TEMPLATE, default_template, write_template

    out = tmp / "tpl"
    if edit is None:
        shutil.copytree(DEFAULT_TEMPLATE, out)
    else:
        write_template(edit(default_template()), out)
    if drop:
        (out / drop).unlink()
    return out


def test_template_missing_a_file(run, tmp_path):
    """A template folder without blink.npz: one line naming the folder, member and file;
    no blend artifact stored (the refs are as they were)."""
    root, store, _, _ = run
    tpl = _template_copy(tmp_path, drop="blink.npz")
    refs = store.refs()
    with pytest.raises(InputError, match=rf"^template {tmp_path}/tpl: member 'blink': file blink.npz not found, "
                                         r"expected eyeBlink_L, eyeBlink_R"):
        run_stage("blend", _raws(root, template=tpl), store, overrides=OV)
    assert store.refs() == refs


def test_texture_of_another_layout(run, tmp_path):
    """A template whose UV layout is not the texture's (its UVs halved): one line naming
    the field and how far it is off; nothing stored for blend."""
    import dataclasses

    root, store, _, view = run
    tpl = _template_copy(tmp_path, edit=lambda t: dataclasses.replace(t, uvs=t.uvs * 0.5))
    refs = store.refs()
    with pytest.raises(InputError, match=r"^meshes: the texture's UV layout differs from template 'ict''s: uvs "
                                         r"differ by up to 0.498 \(packed UV units; expected <= 1e-5\)$"):
        run_stage("blend", _raws(root, template=tpl), store, overrides=OV)
    assert store.refs() == refs and refs["subject/adhoc/blend"] == view.id


def test_meshes_of_another_topology(run, tmp_path):
    """A template of another topology than the texture's meshes (vertices dropped): one
    line naming both vertex counts."""
    from capture_pipeline.schemas.mesh_sequence import MeshSequence
    from stages.blend.run import check_layout

    _, store, tex, _ = run
    ms = MeshSequence(store.view(store.get_ref("subject/adhoc/import_meshes")))

    class Fewer:
        name, n_vertices = "small", ms.n_vertices - 10
    with pytest.raises(InputError, match=rf"^meshes: {ms.n_vertices} vertices per frame, template 'small' has "
                                         rf"{ms.n_vertices - 10}: the texture must be in the template's topology"):
        check_layout(Fewer(), ms)


# ---------------------------------------------------------------- CLI

@pytest.mark.slow
def test_cli_end_to_end(run, tmp_path):
    """`capture-pipeline blend CAPTURE --rig RIG --meshes DIR --out OUT --resolution 512`
    exits 0 with one EXR and PNG per frame and the report; a template folder missing a
    file exits 2 with one line."""
    root, store, _, view = run
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    args = [sys.executable, "-m", "capture_pipeline.cli", "blend", str(root / "capture"),
            "--rig", str(root / "gt" / "rig.json"), "--meshes", str(root / "gt" / "meshes"),
            "--out", str(out), "--resolution", str(RES), "--store", str(store.url)]
    p = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "cache hit" in p.stdout
    exrs = sorted(x.relative_to(out).as_posix() for x in out.rglob("textures/*.exr"))
    assert exrs == [f"textures/{f:06d}.exr" for f in range(3)]
    assert (out / "report" / "index.html").exists()
    tpl = _template_copy(tmp_path, drop="alpha.png")
    p = subprocess.run(args + ["--template", str(tpl)], capture_output=True, text=True, env=env, cwd=ROOT,
                       timeout=600)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1].startswith(f"error: template {tpl}: member 'alpha': file alpha.png "
                                                        "not found")
