"""``capture-pipeline metrics`` (capture_pipeline/evaluate.py, issue 14 item 4) on tiny
VOCASET-layout and texture folders written in tmp_path: per-sequence and pooled LVE, MVE
and FDD against values worked out by hand, frame pairing (overlap, 30 vs 60 FPS, which is
an error unless --pred-fps says so), --scale, PSNR/SSIM per texture pair in TexTalker's
layout (PSNR by hand, SSIM against scikit-image), and one-line InputErrors naming the
file, turned into exit code 2 by the CLI."""

from __future__ import annotations

import json
import os
import pickle
import sys

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.evaluate import evaluate_textures, evaluate_vertices
from capture_pipeline.exchange.images import write_png

TPL = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]])  # V = 4: lips 0, 1; upper face 2, 3


def _layout(root, seqs, templates=None, lve="0, 1", fdd="2, 3", protocol=4):
    """A VOCASET-layout GT folder: vertices_npy/<name>.npy (T, 3V) float32, templates.pkl
    (protocol 4 unless told), regions/lve.txt and regions/fdd.txt."""
    (root / "vertices_npy").mkdir(parents=True)
    for name, v in seqs.items():
        np.save(root / "vertices_npy" / f"{name}.npy", v.reshape(len(v), -1).astype(np.float32))
    with open(root / "templates.pkl", "wb") as f:
        pickle.dump(templates or {"subjA": TPL.astype(np.float32)}, f, protocol=protocol)
    (root / "regions").mkdir()
    if lve is not None:
        (root / "regions" / "lve.txt").write_text(lve)
    (root / "regions" / "fdd.txt").write_text(fdd)
    return root


def _preds(root, seqs, sub=False):
    d = root / "vertices_npy" if sub else root
    d.mkdir(parents=True)
    for name, v in seqs.items():
        np.save(d / f"{name}.npy", v.reshape(len(v), -1).astype(np.float32))
    return root


def _case():
    """GT and predictions of two sequences.
    s01 (4 frames): GT upper-face v2 moves by 2 on frames 1 and 3 (squared motion
    [0, 4, 0, 4], population std 2), v3 still; the prediction keeps v2 still and moves lip
    v0 by (1, 0, 0) every frame.  Per frame: lip max d^2 = 1; vertex errors (1, 0, 0, 0) or
    (1, 0, 2, 0): mean 0.25, 0.75, 0.25, 0.75 -> 0.5; FDD = mean(2 - 0, 0 - 0) = 1.
    s02 (2 frames): GT still; the prediction moves lip v1 by (0, 0, 3): lip max d^2 9,
    mean vertex error 0.75, FDD 0.
    Pooled over the 6 frames: LVE (4 x 1 + 2 x 9) / 6 = 11/3 (the mean of the sequences'
    would be 5), MVE (4 x 0.5 + 2 x 0.75) / 6 = 7/12 (0.625); FDD over sequences 0.5
    (frame-weighted it would be 2/3)."""
    g1 = np.repeat(TPL[None], 4, axis=0)
    g1[[1, 3], 2] += [2, 0, 0]
    p1 = np.repeat(TPL[None], 4, axis=0)
    p1[:, 0] += [1, 0, 0]
    g2 = np.repeat(TPL[None], 2, axis=0)
    p2 = g2.copy()
    p2[:, 1] += [0, 0, 3]
    return {"subjA_s01": g1, "subjA_s02": g2}, {"subjA_s01": p1, "subjA_s02": p2}


def test_vertices_per_sequence_and_pooled_by_hand(tmp_path):
    """Per sequence and over the set (LVE, MVE pooled over frames, FDD over sequences, as
    CodeTalker aggregates) equal the hand values of _case; metres and CodeTalker's table
    units are mm^2 x 1e-6 / 1e-4 and / 1e-5; predictions under PRED/vertices_npy/ work."""
    gt, pred = _case()
    r = evaluate_vertices(_preds(tmp_path / "pred", pred, sub=True), _layout(tmp_path / "gt", gt))
    s1, s2 = r["sequences"]
    assert (s1["name"], s1["subject"], s1["frames"], s2["frames"]) == ("subjA_s01", "subjA", 4, 2)
    assert s1["lve_mm2"] == pytest.approx(1.0) and s1["mve_mm"] == pytest.approx(0.5)
    assert s1["fdd_mm2"] == pytest.approx(1.0)
    assert s2["lve_mm2"] == pytest.approx(9.0) and s2["mve_mm"] == pytest.approx(0.75)
    assert s2["fdd_mm2"] == pytest.approx(0.0, abs=1e-12)
    m = r["mean"]
    assert (m["sequences"], m["frames"]) == (2, 6)
    assert m["lve_mm2"] == pytest.approx(11 / 3) and m["mve_mm"] == pytest.approx(7 / 12)
    assert m["fdd_mm2"] == pytest.approx(0.5)
    assert r["mean_m"]["lve_m2"] == pytest.approx(11 / 3 * 1e-6)
    assert r["codetalker"]["lve_x1e-4_m2"] == pytest.approx(11 / 3 * 1e-2)
    assert r["codetalker"]["fdd_x1e-5_m2"] == pytest.approx(0.05)


def test_scale_and_overlapping_frames(tmp_path):
    """--scale 10 (coordinates in cm) gives LVE and FDD x 100, MVE x 10; a prediction one
    frame longer than its GT (garbage in the extra frame) is compared on the overlap only,
    CodeTalker's <name>_condition_<subject>.npy is paired with <name>, and a protocol-2
    templates.pkl (Python 3 writes the array bytes through _codecs.encode there) reads."""
    gt, pred = _case()
    p1 = np.concatenate([pred["subjA_s01"], np.full((1, 4, 3), 99.0)])
    preds = {"subjA_s01_condition_subjB": p1, "subjA_s02": pred["subjA_s02"]}
    r = evaluate_vertices(_preds(tmp_path / "pred", preds), _layout(tmp_path / "gt", gt, protocol=2), scale=10.0)
    s1 = r["sequences"][0]
    assert (s1["name"], s1["gt"], s1["frames"], s1["frames_pred"]) == ("subjA_s01_condition_subjB", "subjA_s01", 4, 5)
    assert r["mean"]["lve_mm2"] == pytest.approx(1100 / 3) and r["mean"]["mve_mm"] == pytest.approx(70 / 12)
    assert r["mean"]["fdd_mm2"] == pytest.approx(50.0)


def test_thirty_fps_prediction_against_sixty_is_an_error_unless_declared(tmp_path):
    """GT at 60 FPS (12 frames, lip v0 oscillating), a prediction at 30 FPS (6 frames: GT's
    every second frame, v0 moved by (1, 0, 0)): with the default --pred-fps 60 it is an
    InputError naming the file and 30 FPS; with --pred-fps 30 it is compared with GT[::2]:
    LVE 1 exactly (against GT's first 6 frames it would not be)."""
    t = np.arange(12)
    g = np.repeat(TPL[None], 12, axis=0)
    g[:, 0, 1] = 3.0 * np.sin(t)
    p = g[::2].copy()
    p[:, 0] += [1, 0, 0]
    gt = _layout(tmp_path / "gt", {"subjA_s01": g})
    pred = _preds(tmp_path / "pred", {"subjA_s01": p})
    with pytest.raises(InputError, match=r"subjA_s01\.npy: 6 frames at --pred-fps 60 against 12 at 60 FPS in .*"
                                         r"its length says 30\.0 FPS.*pass --pred-fps 30$"):
        evaluate_vertices(pred, gt)
    r = evaluate_vertices(pred, gt, pred_fps=30)
    assert r["settings"]["compared_fps"] == 30 and r["sequences"][0]["frames"] == 6
    assert r["mean"]["lve_mm2"] == pytest.approx(1.0, rel=1e-6)


def test_bad_vertex_inputs_name_the_file(tmp_path):
    """A prediction without its GT sequence, a prediction with 5 vertices against 4, a GT
    without regions/lve.txt, a lip index past the templates' vertices and a templates.pkl
    that would run code are each one-line InputErrors naming the file."""
    gt, pred = _case()
    g = _layout(tmp_path / "gt", gt)
    p = _preds(tmp_path / "p1", {**pred, "subjA_s03": pred["subjA_s02"]})
    with pytest.raises(InputError, match=r"gt/vertices_npy/subjA_s03\.npy: missing \(the ground truth of"):
        evaluate_vertices(p, g)
    p = _preds(tmp_path / "p2", {"subjA_s01": np.zeros((4, 5, 3))})
    with pytest.raises(InputError, match=r"p2/subjA_s01\.npy: 5 vertices a frame, expected 4"):
        evaluate_vertices(p, g)
    p = _preds(tmp_path / "p3", pred)
    with pytest.raises(InputError, match=r"g2/regions/lve\.txt: missing"):
        evaluate_vertices(p, _layout(tmp_path / "g2", gt, lve=None))
    with pytest.raises(InputError, match=r"g3/regions/lve\.txt: vertex indices must lie in \[0, 4\)"):
        evaluate_vertices(p, _layout(tmp_path / "g3", gt, lve="0, 4"))

    class Evil:
        def __reduce__(self):
            return (os.getpid, ())

    with pytest.raises(InputError, match=r"g4/templates\.pkl: not a readable templates pickle \(it holds a "
                                         r"(posix|nt)\.getpid object\)"):
        evaluate_vertices(p, _layout(tmp_path / "g4", gt, templates={"subjA": Evil()}))


def _main(monkeypatch, *args):
    from capture_pipeline import cli

    monkeypatch.setattr(sys, "argv", ["capture-pipeline", "metrics", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        cli.main()
        raise SystemExit(0)
    return e.value.code


def test_cli_table_json_and_exit_code(tmp_path, monkeypatch, capsys):
    """The command prints a table (rows and the pooled mean) and writes the JSON result;
    a GT without lve.txt exits 2 with one stderr line naming it."""
    gt, pred = _case()
    g, p = _layout(tmp_path / "gt", gt), _preds(tmp_path / "pred", pred)
    out = tmp_path / "res" / "m.json"
    assert _main(monkeypatch, p, g, "--json", out) == 0
    table = capsys.readouterr().out
    assert "subjA_s02" in table and "9.0000" in table and "3.6667" in table
    r = json.loads(out.read_text())
    assert r["kind"] == "vertices" and r["mean"]["lve_mm2"] == pytest.approx(11 / 3, rel=1e-6)
    assert _main(monkeypatch, p, _layout(tmp_path / "g2", gt, lve=None)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and err[-1].endswith("g2/regions/lve.txt: missing (0-based vertex "
                                                              "indices, \", \"-separated)")


# ------------------------------------------------------------------ textures

def _png(path, arr):
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(path, arr)


def test_textures_textalker_layout(tmp_path, monkeypatch, capsys):
    """<ID>/Textures_512/<f>/face.png pairs by relative path: a +5-code copy has PSNR
    20 log10(255 / 5) = 34.151 dB and scikit-image's SSIM (Gaussian, sigma 1.5, population
    covariances); an identical pair (alpha differing only) PSNR inf (null in the JSON) and
    SSIM 1; means per ID and over all; --kind auto picks textures."""
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(0)
    a = rng.integers(20, 200, (24, 20, 3), dtype=np.uint8)
    b = rng.integers(20, 200, (24, 20, 3), dtype=np.uint8)
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    _png(gt / "ID1/Textures_512/000/face.png", a)
    _png(pred / "ID1/Textures_512/000/face.png", a + 5)
    _png(gt / "ID2/Textures_512/000/face.png", np.dstack([b, np.full((24, 20), 255, np.uint8)]))
    _png(pred / "ID2/Textures_512/000/face.png", np.dstack([b, np.full((24, 20), 7, np.uint8)]))
    r = evaluate_textures(pred, gt)
    i1, i2 = r["images"]
    assert i1["path"] == "ID1/Textures_512/000/face.png"
    assert i1["psnr_db"] == pytest.approx(20 * np.log10(255 / 5), rel=1e-9)
    sk = structural_similarity(a / 255.0, (a + 5) / 255.0, gaussian_weights=True, sigma=1.5,
                               use_sample_covariance=False, data_range=1.0, channel_axis=2)
    assert i1["ssim"] == pytest.approx(sk, abs=1e-9) and sk < 1
    assert i2["psnr_db"] == float("inf") and i2["ssim"] == pytest.approx(1.0)
    assert r["groups"]["ID1"]["psnr_db"] == pytest.approx(i1["psnr_db"])
    assert r["mean"]["ssim"] == pytest.approx((sk + 1) / 2)
    out = tmp_path / "t.json"
    assert _main(monkeypatch, pred, gt, "--json", out) == 0
    j = json.loads(out.read_text())
    assert j["kind"] == "textures" and j["images"][1]["psnr_db"] is None and j["mean"]["psnr_db"] is None
    assert "34.151" in capsys.readouterr().out


def test_bad_texture_inputs_name_the_file(tmp_path):
    """A prediction without its GT image, images of different sizes and a 16-bit PNG are
    one-line InputErrors naming the file."""
    img = np.full((16, 16, 3), 100, np.uint8)
    _png(tmp_path / "p1/x/face.png", img)
    _png(tmp_path / "g1/y/face.png", img)
    with pytest.raises(InputError, match=r"g1/x/face\.png: missing \(the ground truth of .*p1/x/face\.png\)"):
        evaluate_textures(tmp_path / "p1", tmp_path / "g1")
    _png(tmp_path / "p2/face.png", img)
    _png(tmp_path / "g2/face.png", np.full((16, 18, 3), 100, np.uint8))
    with pytest.raises(InputError, match=r"p2/face\.png: \(16, 16, 3\) .* but .*g2/face\.png is \(16, 18, 3\)"):
        evaluate_textures(tmp_path / "p2", tmp_path / "g2")
    _png(tmp_path / "p3/face.png", img.astype(np.uint16) * 257)
    _png(tmp_path / "g3/face.png", img)
    with pytest.raises(InputError, match=r"p3/face\.png: a uint16 image, expected 8-bit sRGB"):
        evaluate_textures(tmp_path / "p3", tmp_path / "g3")
