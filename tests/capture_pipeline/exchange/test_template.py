"""The template package (docs/template-format.md): write/read round trip, the bundled ICT
default, every bad-input case as one InputError line, the one ICT conversion shared with
the simulator, and the derived regions."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange.template import (
    DEFAULT_TEMPLATE,
    ICT_ASSET,
    ICT_REGION_NAMES,
    derive_ict_regions,
    ict_alpha,
    load_ict,
    main,
    read_template,
    write_template,
)
from capture_pipeline.schemas.template import Template


def _small(rng: np.random.Generator, float_albedo: bool = False, optional: bool = True) -> Template:
    V, F, T = 90, 120, 100
    e = 4
    return Template(
        name="small", vertices=rng.normal(size=(V, 3)).astype(np.float32) * 50,
        faces=rng.integers(0, V, size=(F, 3)).astype(np.int32), uvs=rng.uniform(0, 1, size=(T, 2)).astype(np.float32),
        face_uvs=rng.integers(0, T, size=(F, 3)).astype(np.int32), tracked_mask=np.arange(V) < 80,
        regions=rng.integers(0, 3, size=V).astype(np.int16), region_names=("face", "lips", "eyelid_L"),
        landmarks68=np.arange(68, dtype=np.int32)[::-1].copy(),
        blink={k: rng.normal(size=(V, 3)).astype(np.float32) for k in ("eyeBlink_L", "eyeBlink_R")},
        albedo=(rng.uniform(0, 1, size=(16, 16, 3)).astype(np.float32) if float_albedo
                else rng.integers(0, 256, size=(16, 16, 3)).astype(np.uint8)),
        alpha=rng.integers(0, 256, size=(8, 8)).astype(np.uint8),
        expression_names=tuple(f"e{i}" for i in range(e)) if optional else None,
        expression_deltas=rng.normal(size=(e, V, 3)).astype(np.float32) if optional else None,
        identity_deltas=rng.normal(size=(3, V, 3)).astype(np.float32) if optional else None,
        provenance={"generator": "test", "seed": 1})


def _same(a: Template, b: Template) -> None:
    for f in ("vertices", "faces", "uvs", "face_uvs", "tracked_mask", "regions", "landmarks68", "albedo", "alpha",
              "expression_deltas", "identity_deltas"):
        x, y = getattr(a, f), getattr(b, f)
        if x is None or y is None:
            assert x is None and y is None, f
            continue
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), f
    assert a.blink.keys() == b.blink.keys()
    for k in a.blink:
        assert a.blink[k].dtype == b.blink[k].dtype and a.blink[k].tobytes() == b.blink[k].tobytes()
    assert (a.name, a.region_names, a.expression_names, a.provenance) == \
        (b.name, b.region_names, b.expression_names, b.provenance)


@pytest.mark.parametrize("float_albedo, optional", [(False, True), (True, False)])
def test_round_trip_bit_exact(tmp_path, float_albedo, optional):
    t = _small(np.random.default_rng(3), float_albedo, optional)
    write_template(t, tmp_path / "a")
    back = read_template(tmp_path / "a")
    _same(t, back)
    write_template(back, tmp_path / "b")  # same template, same bytes
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir())
    assert ("expressions.npz" in names) == optional and ("albedo.exr" in names) == float_albedo
    for n in names:
        assert (tmp_path / "a" / n).read_bytes() == (tmp_path / "b" / n).read_bytes(), n


@pytest.fixture(scope="module")
def ict() -> Template:
    return read_template(DEFAULT_TEMPLATE)


def test_bundled_default_validates(ict):
    assert ict.name == "ict" and ict.n_vertices == 17202 and ict.n_tracked == 11248
    assert ict.faces.shape == (34332, 3) and ict.uvs.min() >= 0 and ict.uvs.max() <= 1
    assert ict.landmarks68.shape == (68,) and ict.landmarks68.min() >= 0 and ict.landmarks68.max() < ict.n_vertices
    assert ict.tracked_mask[ict.landmarks68].all()
    assert ict.albedo.shape == (1024, 1024, 3) and ict.albedo.dtype == np.uint8
    assert ict.alpha.shape == (1024, 1024) and set(np.unique(ict.alpha)) <= {0, 255}
    assert 0.3 < (ict.alpha > 0).mean() < 0.6
    assert len(ict.expression_names) == 53 and ict.expression_deltas.shape == (53, 17202, 3)
    assert ict.identity_deltas.shape == (20, 17202, 3)
    assert ict.provenance["albedo"]["seed"] and ict.provenance["albedo"]["tone"] == 1.5
    # the template is the simulator's generic head, in the same frame to the bit
    d = load_ict()
    assert ict.vertices.tobytes() == d["vertices"].tobytes() and ict.uvs.tobytes() == d["uvs"].tobytes()
    for k in ("eyeBlink_L", "eyeBlink_R"):
        assert ict.blink[k].tobytes() == ict.expression(k).tobytes()
        assert ict.blink[k].tobytes() == ict.expression_deltas[ict.expression_names.index(k)].tobytes()


@pytest.mark.parametrize("side", ["L", "R"])
def test_blink_deltas_on_the_eyelids(ict, side):
    D = np.linalg.norm(ict.blink[f"eyeBlink_{side}"], axis=1)
    lid = ict.region_mask(f"eyelid_{side}")
    tr = ict.tracked_mask
    assert D.max() > 5.0  # mm: the lid closes
    assert (D[tr & lid] ** 2).sum() > 0.95 * (D[tr] ** 2).sum()
    big = tr & (D > 0.5)
    assert (big & lid).sum() > 0.9 * big.sum()
    assert lid[np.argmax(np.where(tr, D, 0.0))]  # the largest tracked motion is on the lid
    assert not ict.region_mask("eyelid_R" if side == "L" else "eyelid_L")[D > 1.0].any()


def test_regions_reproducible_and_plausible(ict):
    d = load_ict()
    args = (d["vertices"], d["part"], [str(s) for s in d["part_names"]], d["landmarks68"])
    r1, r2 = derive_ict_regions(*args), derive_ict_regions(*args)
    assert r1.dtype == np.int16 and np.array_equal(r1, r2)
    assert np.array_equal(r1, ict.regions) and ict.region_names == ICT_REGION_NAMES  # stored = derived
    lm = ict.landmarks68
    assert ict.region_mask("lips")[lm[48:68]].all()
    assert ict.region_mask("eyelid_L")[lm[42:48]].all() and ict.region_mask("eyelid_R")[lm[36:42]].all()
    assert ict.region_mask("nose_bridge")[lm[27:30]].all() and ict.region_mask("nose")[lm[31:36]].all()
    for n in ICT_REGION_NAMES:
        assert ict.region_mask(n).any(), n
    x = ict.vertices[:, 0]
    assert (x[ict.region_mask("temple_L")] > 0).all() and (x[ict.region_mask("temple_R")] < 0).all()
    assert (ict.vertices[ict.region_mask("forehead"), 1] > ict.vertices[lm[17:27], 1].max()).all()
    a = ict_alpha(ict.uvs, ict.faces, ict.face_uvs, r1, 256)
    assert np.array_equal(a, ict_alpha(ict.uvs, ict.faces, ict.face_uvs, r1, 256))


def test_load_ict_unchanged():
    """fixtures.head.load_ict is the hand conversion of the raw npz (cm -> mm, origin
    (0, -1.5, 2) cm, u -> u / 2), bit for bit."""
    from fixtures.assets import ict_head_npz
    from fixtures.head import load_ict as fixtures_load_ict

    assert ict_head_npz() == ICT_ASSET and ICT_ASSET.is_file()
    assert (ICT_ASSET.parent / "LICENSE").is_file() and (ICT_ASSET.parent / "README.md").is_file()
    with np.load(ICT_ASSET) as z:
        raw = {k: z[k] for k in z.files}
    got = fixtures_load_ict()
    want = dict(raw)
    want["vertices"] = ((raw["vertices"].astype(np.float64) - np.array([0.0, -1.5, 2.0])) * 10.0).astype(np.float32)
    want["expression_deltas"] = (raw["expression_deltas"] * np.float32(10.0)).astype(np.float32)
    want["identity_deltas"] = (raw["identity_deltas"] * np.float32(10.0)).astype(np.float32)
    want["uvs_udim"] = raw["uvs"]
    uv = raw["uvs"].astype(np.float64).copy()
    uv[:, 0] = uv[:, 0] / 2.0  # two UDIM tiles side by side (v spans one tile)
    want["uvs"] = uv.astype(np.float32)
    assert sorted(got) == sorted(want)
    for k in want:
        assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape, k
        assert got[k].tobytes() == want[k].tobytes(), k


# ---------------------------------------------------------------- bad input

@pytest.fixture()
def folder(tmp_path):
    write_template(_small(np.random.default_rng(5)), tmp_path / "tpl")
    return tmp_path / "tpl"


def _npz_edit(path, **changes):
    with np.load(path) as z:
        arrs = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrs.pop(k)
        else:
            arrs[k] = v
    np.savez(path, **arrs)


def _json_edit(folder, fn):
    p = folder / "template.json"
    doc = json.loads(p.read_text())
    fn(doc)
    p.write_text(json.dumps(doc))


def test_missing_blink_file(folder):
    (folder / "blink.npz").unlink()
    with pytest.raises(InputError, match=r"template .*tpl: member 'blink': file blink.npz not found, expected "
                                         r"eyeBlink_L, eyeBlink_R \(V, 3\) float32"):
        read_template(folder)


def test_missing_one_blink_delta(folder):
    _npz_edit(folder / "blink.npz", eyeBlink_R=None)
    with pytest.raises(InputError, match=r"member 'blink': blink.npz has no array 'eyeBlink_R'"):
        read_template(folder)


def test_missing_landmarks_member(folder):
    _json_edit(folder, lambda d: d["members"].pop("landmarks"))
    with pytest.raises(InputError, match=r"tpl: member 'landmarks': missing from template.json 'members', "
                                         r"expected landmarks68 \(68,\) int32"):
        read_template(folder)


def test_missing_landmarks_file(folder):
    (folder / "landmarks.npz").unlink()
    with pytest.raises(InputError, match=r"member 'landmarks': file landmarks.npz not found"):
        read_template(folder)


def test_wrong_shape(folder):
    with np.load(folder / "mesh.npz") as z:
        v = z["vertices"]
    _npz_edit(folder / "mesh.npz", vertices=v[:, :2].copy())
    with pytest.raises(InputError, match=r"member 'mesh': 'vertices' has shape \(90, 2\), expected \(\*, 3\)"):
        read_template(folder)


def test_wrong_shape_blink(folder):
    _npz_edit(folder / "blink.npz", eyeBlink_L=np.ones((89, 3), np.float32))
    with pytest.raises(InputError, match=r"member 'blink': 'eyeBlink_L' has shape \(89, 3\), expected \(90, 3\)"):
        read_template(folder)


def test_wrong_dtype(folder):
    _npz_edit(folder / "regions.npz", labels=np.zeros(90, np.float32))
    with pytest.raises(InputError, match=r"member 'regions': 'labels' has dtype float32, expected int16"):
        read_template(folder)


def test_landmark_out_of_range(folder):
    lm = np.arange(68, dtype=np.int32)
    lm[5] = 90
    _npz_edit(folder / "landmarks.npz", landmarks68=lm)
    with pytest.raises(InputError, match=r"member 'landmarks': 'landmarks68' indexes vertices 0..90, expected 0..89"):
        read_template(folder)


def test_face_index_out_of_range(folder):
    with np.load(folder / "mesh.npz") as z:
        f = z["faces"].copy()
    f[0, 0] = 1000
    _npz_edit(folder / "mesh.npz", faces=f)
    with pytest.raises(InputError, match=r"member 'mesh': 'faces' indexes vertices 0..1000, expected 0..89"):
        read_template(folder)


def test_uvs_outside_layout(folder):
    with np.load(folder / "mesh.npz") as z:
        uv = z["uvs"].copy()
    uv[0, 0] = 1.7
    _npz_edit(folder / "mesh.npz", uvs=uv)
    with pytest.raises(InputError, match=r"member 'mesh': 'uvs' span .*expected one square layout in \[0, 1\]\^2"):
        read_template(folder)


def test_region_label_out_of_range(folder):
    _npz_edit(folder / "regions.npz", labels=np.full(90, 3, np.int16))
    with pytest.raises(InputError, match=r"member 'regions': 'labels' indexes region names 3..3, expected 0..2"):
        read_template(folder)


def test_missing_albedo_and_bad_alpha(folder, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(folder, other)
    (folder / "albedo.png").unlink()
    with pytest.raises(InputError, match=r"member 'albedo': file albedo.png not found, expected a square RGB"):
        read_template(folder)
    from capture_pipeline.exchange.images import write_png

    write_png(other / "alpha.png", np.zeros((8, 4), np.uint8))
    with pytest.raises(InputError, match=r"member 'alpha': image of shape \(8, 4\), expected a square"):
        read_template(other)


def test_not_a_template(tmp_path):
    with pytest.raises(InputError, match=r"template .*: not a folder"):
        read_template(tmp_path / "nothing")
    with pytest.raises(InputError, match=r"template .*: no template.json"):
        read_template(tmp_path)
    (tmp_path / "template.json").write_text(json.dumps({"format": "x"}))
    with pytest.raises(InputError, match=r"format 'x', expected 'capture-pipeline-template'"):
        read_template(tmp_path)


def test_optional_members_checked_when_present(folder):
    _json_edit(folder, lambda d: d["members"]["expressions"].update(names=["a", "b"]))
    with pytest.raises(InputError, match=r"member 'expressions': 'deltas' has shape \(4, 90, 3\), "
                                         r"expected \(2, 90, 3\)"):
        read_template(folder)


def test_validate_on_write(tmp_path):
    t = _small(np.random.default_rng(1))
    bad = replace(t, blink={"eyeBlink_L": t.blink["eyeBlink_L"]})
    with pytest.raises(InputError, match=r"member 'blink': missing delta 'eyeBlink_R'"):
        write_template(bad, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_cli_check(folder, capsys):
    assert main(["--check", str(folder)]) == 0
    (folder / "blink.npz").unlink()
    assert main(["--check", str(folder)]) == 2
    assert "member 'blink'" in capsys.readouterr().err
