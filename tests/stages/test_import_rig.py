"""import_rig: the synthetic rig's ground truth, read as rig.json, as its COLMAP text model,
as the COLMAP model and Metashape XML that ``calibrate --out`` exports, gives back the
ground-truth cameras; bad folders fail with one line naming the file and what was
expected; a rerun is a cache hit."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from capture_pipeline.engine.testing import run_stage
from capture_pipeline.errors import ConfigError, InputError
from capture_pipeline.exchange import rig as rigio
from capture_pipeline.schemas.rig import parse_rig
from capture_pipeline.store import Store
from stages.import_rig import correction_from_response
from tests.conftest import store_snapshot

#: A small synthetic capture: only its gt/ rig is read (6 cameras, 1/16 scale).
SYNTH = dict(frames=1, scale=0.0625, cameras=6, seed=2, texture_size=64)


@pytest.fixture(scope="module")
def gt():
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    return cached_synth(**SYNTH, audio=speech_wav()) / "gt"


@pytest.fixture
def store(tmp_path):
    return Store(str(tmp_path / "store"))


def _gt_cameras(gt):
    return json.loads((gt / "rig.json").read_text())["cameras"]


def _same_cameras(rig: dict, ref: dict, rtol: float, t_atol_mm: float):
    assert list(rig["cameras"]) == list(ref), (list(rig["cameras"]), list(ref))
    for cid, c in ref.items():
        got = rig["cameras"][cid]
        assert got["image_size"] == list(c["image_size"])
        np.testing.assert_allclose(got["K"], c["K"], rtol=rtol, atol=rtol)
        np.testing.assert_allclose(got["dist"], c["dist"], rtol=max(rtol, 1e-9), atol=1e-9)
        np.testing.assert_allclose(got["R"], c["R"], atol=max(rtol, 1e-12))
        np.testing.assert_allclose(got["t"], c["t"], atol=t_atol_mm)


def test_gt_rig_json_round_trips(tmp_path, gt, store):
    """gt/rig.json -> the rig artifact: every camera's K, dist, R, t exactly, the colour
    response turned into the correction that undoes it, readable by texture's parse_rig."""
    v = run_stage("import_rig", {"rig_dir": gt}, store)
    rig = v.json("rig.json")
    ref = _gt_cameras(gt)
    _same_cameras(rig, ref, 1e-12, 1e-9)
    assert v.attrs["source"]["format"] == "rig_json" and v.attrs["cameras"] == list(ref)
    rng = np.random.default_rng(0)
    x = rng.uniform(0.05, 0.9, (50, 3))
    for cid, c in ref.items():
        r = c["colour"]
        y = np.asarray(r["gains"]) * (x @ np.asarray(r["matrix"]).T) + r["black_level"]
        M = np.asarray(rig["cameras"][cid]["colour_matrix"])
        np.testing.assert_allclose(y @ M[:, :3].T + M[:, 3], x, atol=1e-12)
    cams = parse_rig(rig)
    assert set(cams) == set(ref)
    assert {"colmap/cameras.txt", "colmap/images.txt", "metashape/cameras.xml"} <= set(v.members())


def test_gt_colmap_model_round_trips(tmp_path, gt, store):
    """gt/colmap (FULL_OPENCV, image names cam/000000.png) -> cameras named after their
    folders, K/dist to the file's 10 significant digits, poses to 1e-6 mm / rad."""
    src = tmp_path / "colmap_only"
    shutil.copytree(gt / "colmap", src)
    v = run_stage("import_rig", {"rig_dir": src}, store)
    rig = v.json("rig.json")
    assert v.attrs["source"]["format"] == "colmap"
    _same_cameras(rig, _gt_cameras(gt), 1e-8, 1e-6)
    for c in rig["cameras"].values():
        assert np.allclose(c["colour_matrix"], rigio.IDENTITY_COLOUR)


@pytest.mark.parametrize("layout", ["calibrate_out_colmap", "metashape"])
def test_calibrate_exports_round_trip(tmp_path, gt, store, layout):
    """What ``calibrate --out DIR`` writes (colmap/ and metashape/cameras.xml beside each
    other, without rig.json) comes back as the same rig; metres in Metashape -> mm."""
    ref = {"units": "mm", "cameras": {cid: rigio.camera_entry(c["image_size"], c["K"], c["dist"], c["R"], c["t"])
                                      for cid, c in _gt_cameras(gt).items()}}
    out = tmp_path / "out"
    (out / "colmap").mkdir(parents=True)
    (out / "metashape").mkdir()
    for name, data in rigio.write_colmap_text(ref).items():
        (out / "colmap" / name).write_bytes(data)
    (out / "metashape" / "cameras.xml").write_bytes(rigio.write_metashape_xml(ref))
    fmt = "colmap" if layout == "calibrate_out_colmap" else "metashape"
    v = run_stage("import_rig", {"rig_dir": out}, store, overrides={"import_rig": {"format": fmt}})
    assert v.attrs["source"]["format"] == fmt
    _same_cameras(v.json("rig.json"), ref["cameras"], 1e-9, 1e-6)


def test_colmap_units_are_scaled(tmp_path, gt, store):
    """A COLMAP model in metres with colmap_units_mm=1000 gives the same camera centres in mm."""
    src = tmp_path / "m"
    src.mkdir()
    shutil.copy(gt / "colmap" / "cameras.txt", src / "cameras.txt")
    lines = (gt / "colmap" / "images.txt").read_text().splitlines()
    out, k = [], 0
    for ln in lines:
        if ln.startswith("#"):
            out.append(ln)
            continue
        if k % 2 == 0:
            f = ln.split()
            f[5:8] = [repr(float(v) / 1000.0) for v in f[5:8]]
            ln = " ".join(f)
        out.append(ln)
        k += 1
    (src / "images.txt").write_text("\n".join(out) + "\n")
    v = run_stage("import_rig", {"rig_dir": src}, store, overrides={"import_rig": {"colmap_units_mm": 1000.0}})
    _same_cameras(v.json("rig.json"), _gt_cameras(gt), 1e-8, 1e-6)


def test_rerun_is_a_cache_hit(tmp_path, gt, store):
    a = run_stage("import_rig", {"rig_dir": gt}, store)
    before = store_snapshot(tmp_path / "store")
    b = run_stage("import_rig", {"rig_dir": gt}, store)
    assert a.id == b.id
    assert store_snapshot(tmp_path / "store") == before


def test_folder_without_a_rig(tmp_path, store):
    d = tmp_path / "empty"
    d.mkdir()
    (d / "notes.txt").write_text("nothing here")
    with pytest.raises(InputError, match=r"empty: no rig found: expected rig.json, a COLMAP text model"):
        run_stage("import_rig", {"rig_dir": d}, store)
    assert not store.refs()


def test_malformed_cameras_txt_line(tmp_path, gt, store):
    src = tmp_path / "bad"
    shutil.copytree(gt / "colmap", src)
    lines = (src / "cameras.txt").read_text().splitlines()
    lines[4] = "2 FULL_OPENCV 256 oops 1 2 3"
    (src / "cameras.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"bad/cameras.txt line 5: expected 'ID MODEL W H PARAMS...'"):
        run_stage("import_rig", {"rig_dir": src}, store)


def test_unsupported_colmap_model_and_wrong_format(tmp_path, gt, store):
    src = tmp_path / "fish"
    shutil.copytree(gt / "colmap", src)
    lines = (src / "cameras.txt").read_text().splitlines()
    lines[3] = "1 OPENCV_FISHEYE 256 188 500 500 128 94 0 0 0 0"
    (src / "cameras.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"fish/cameras.txt line 4: camera model OPENCV_FISHEYE is not representable"):
        run_stage("import_rig", {"rig_dir": src}, store)
    with pytest.raises(InputError, match=r"import_rig.format is 'metashape' but no cameras.xml is there"):
        run_stage("import_rig", {"rig_dir": src}, store, overrides={"import_rig": {"format": "metashape"}})


def test_bad_config(tmp_path, gt, store):
    with pytest.raises(ConfigError, match=r"import_rig.format: 'ply' is not one of auto, rig_json, colmap, metashape"):
        run_stage("import_rig", {"rig_dir": gt}, store, overrides={"import_rig": {"format": "ply"}})


def test_rig_json_missing_field_names_camera(tmp_path, gt, store):
    d = tmp_path / "r"
    d.mkdir()
    doc = json.loads((gt / "rig.json").read_text())
    del doc["cameras"]["cam03"]["K"]
    (d / "rig.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"r/rig.json: camera cam03: missing 'K'"):
        run_stage("import_rig", {"rig_dir": d}, store)


def test_correction_from_response_rejects_singular():
    with pytest.raises(InputError, match=r"cam9: 'colour' must be"):
        correction_from_response({"matrix": np.zeros((3, 3)).tolist()}, "cam9")
