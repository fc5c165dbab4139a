"""Views that disagree (issue 15, item 12): the blend's per-texel outlier rejection
(:func:`stages.texture.kernels.reject_outliers`) against hand-computed cases, and the
stage on meshes that are wrong on purpose, measured against the simulator's ground truth.

Capture: the texture tests' (12 cameras at 1/8 of 4096x3000, 512 texture; frame 0).
Wrong meshes, from the exact ones: every vertex moved along its normal by Gaussian noise
of 1.5 mm std clipped to +-2 mm ("1-2 mm noise", seeded), and the whole surface pushed out
along its normals by 3 mm (every silhouette 3 mm outside the true one).
Occlusion-boundary texels: those that some camera seeing them (with the exact mesh)
sees within :data:`BOUNDARY_PX` of a silhouette or depth discontinuity; interior texels:
the other texels two or more cameras see.  Both exclude the eyeballs (shaded procedurally).

Measured (12 cameras, 512 texture, frame 0; PSNR over texels seen twice, boundary /
interior mean error), without -> with the rejection (``outlier_rel`` 0 -> 0.2):
exact 42.32 -> 42.31 dB, 1.48x -> 1.48x; noise 39.71 -> 39.59 dB, 1.46x -> 1.44x; pushed
33.66 -> 33.29 dB, 1.48x -> 1.51x (29% of the texels are boundary texels).  The boundary
bound holds with and without it: the simulator's halos are small.  The 2 dB bound does not
hold (-2.7 and -9.0 dB): a surface 1.5-3 mm off misregisters every view that is not
frontal by 1-2 texels, whatever the blend (one view only: 33.2 dB on the pushed mesh).
Per-view registration by optical flow in texture space, tried and measured (docs/texture.md,
"Views that disagree"), does not close it either, even against the ground truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from capture_pipeline.engine.testing import run_stage
from capture_pipeline.store import Store
from tests.stages.texture.test_stage import _raws, _synth, _texture, _valid_mask

RES = 512
#: Boundary band: twice the pushed silhouette's 3 mm at the capture's ~0.9 mm / px.
BOUNDARY_PX = 6.0


def _case(W, S, colour=None):
    from stages.texture.kernels import reject_outliers

    W = np.ascontiguousarray(W, np.float32)
    S = np.ascontiguousarray(S, np.float32)
    V, N = W.shape
    colour = np.tile(np.eye(3, 4, dtype=np.float32), (V, 1, 1)) if colour is None else colour
    num = np.einsum("vn,vnc->nc", W, S).astype(np.float32)
    den = W.sum(axis=0).astype(np.float32)
    kept = reject_outliers(W, S, colour, 0.2, 0.02, num, den)
    return W, num, den, kept


def test_reject_outliers_by_hand():
    """Texel 0: four views at 0.5 grey and one at 1.0 (d = 1.5 / 1.56 = 0.96 > 2 tau):
    that view loses all its weight and the low band is 0.5 again.  Texel 1: a view at
    0.54 (d = 0.12 / 1.56 = 0.077 < tau) keeps its weight and the sums stay as given.
    Texel 2: a view at 0.65 (d = 0.45 / 1.56 = 0.2885, x = (d - 0.2) / 0.2 = 0.4423)
    keeps 1 - (3x^2 - 2x^3) = 0.5861 of it.  Texel 3: only two views, 0.5 and 1.0: no
    centre to trust, nothing changes.  The colour matrices apply first: a camera
    reading half as bright with a gain of 2 agrees."""
    W = np.ones((5, 4))
    W[2:, 3] = 0
    S = np.full((5, 4, 3), 0.5)
    S[4, 0] = 1.0
    S[4, 1] = 0.54
    S[4, 2] = 0.65
    S[1, 3] = 1.0
    W0 = W.copy()
    Wk, num, den, kept = _case(W, S)
    assert Wk[4, 0] == 0 and np.allclose(num[0] / den[0], 0.5) and kept[0] == 4
    assert Wk[4, 1] == 1 and np.allclose(num[1], (4 * 0.5 + 0.54)) and den[1] == 5
    x = (0.45 / 1.56 - 0.2) / 0.2
    assert Wk[4, 2] == pytest.approx(1 - (3 * x * x - 2 * x ** 3), abs=1e-5)
    assert np.array_equal(Wk[:, 3], W0[:, 3].astype(np.float32)) and den[3] == 2
    colour = np.tile(np.eye(3, 4, dtype=np.float32), (5, 1, 1))
    colour[2, :, :3] *= 2
    S2 = np.full((5, 1, 3), 0.5)
    S2[2] = 0.25
    Wc, *_ = _case(np.ones((5, 1)), S2, colour)
    assert (Wc == 1).all()


def _wrong_meshes(root: Path, tmp: Path) -> dict[str, Path]:
    """The exact meshes and the two wrong ones (module docstring), as OBJ folders."""
    from capture_pipeline.exchange.mesh import read_obj, write_obj
    from capture_pipeline.geometry.mesh import vertex_normals

    rng = np.random.default_rng(15)
    out = {"exact": root / "gt" / "meshes"}
    files = sorted(out["exact"].glob("*.obj"))
    noise = None
    for name in ("noise", "pushed"):
        d = tmp / name
        d.mkdir()
        for p in files:
            m = read_obj(p.read_bytes(), p.name)
            v = np.asarray(m.vertices, np.float64)
            n = vertex_normals(v.astype(np.float32), np.asarray(m.faces, np.int64)).astype(np.float64)
            if noise is None:
                noise = np.clip(rng.normal(0, 1.5, len(v)), -2, 2)
            off = noise if name == "noise" else np.full(len(v), 3.0)
            (d / p.name).write_bytes(write_obj(v + off[:, None] * n, m.faces, m.uvs, m.face_uvs))
        out[name] = d
    return out


def _boundary(root: Path, cfg) -> np.ndarray:
    """``(RES, RES)`` bool: texels some camera that sees them (exact mesh) sees within
    ``cfg.fade_px`` of an occlusion edge (its faded weight below the unfaded one)."""
    import dataclasses
    import json

    from capture_pipeline.exchange.mesh import read_obj
    from capture_pipeline.geometry.texel_map import build_texel_map
    from capture_pipeline.schemas.rig import parse_rig
    from stages.texture.frame import FrameMesh, _surface, _weigh_views

    p = root / "gt" / "meshes" / "000000.obj"
    m = read_obj(p.read_bytes(), p.name)
    tm = build_texel_map(np.asarray(m.uvs), np.asarray(m.face_uvs), RES, 0)
    rig = json.loads((root / "gt" / "rig.json").read_text())
    for c in rig["cameras"].values():
        c.setdefault("colour_matrix", np.eye(3, 4).tolist())
    cams = list(parse_rig(rig).values())
    verts, faces, P, Nrm = _surface(FrameMesh(m.vertices, m.faces, m.uvs, m.face_uvs), tm)
    gt = np.ascontiguousarray(tm.texel, np.int32)
    sharp = _weigh_views(verts, faces, P, Nrm, gt, cams, dataclasses.replace(cfg, fade_px=1e-6), RES).weight
    faded = _weigh_views(verts, faces, P, Nrm, gt, cams, cfg, RES).weight
    return ((sharp > 0) & (faded < sharp * 0.999)).any(axis=0).reshape(RES, RES)


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """PSNR and boundary / interior error of frame 0 for each mesh, with and without the
    outlier rejection (``outlier_rel`` 0 = the blend before issue 15)."""
    from capture_pipeline.exchange.images import read_exr
    from capture_pipeline.imaging.metrics import masked_psnr
    from stages.texture import Config

    root = _synth()
    tmp = tmp_path_factory.mktemp("robust")
    meshes = _wrong_meshes(root, tmp)
    store = Store(str(tmp / "store"))
    gt = read_exr(root / "gt" / "textures" / "000000.exr")[:, :, :3].astype(np.float32)
    valid = _valid_mask(root, RES)
    edge = _boundary(root, Config(resolution=RES, fade_px=BOUNDARY_PX))
    out = {}
    for rel in (0.0, Config().outlier_rel):
        for name, d in meshes.items():
            ov = {"texture": {"resolution": RES, "frames": [0, 1], "outlier_rel": rel}}
            view = run_stage("texture", _raws(root, meshes=d), store, overrides=ov)
            tex = _texture(view, 0)[:, :, :3].astype(np.float32)
            seen = view.array("stats/000000.npy")[0, :, :, 0].astype(np.float32) >= 2
            m = valid & seen
            err = np.abs(tex - gt).mean(axis=2)
            out[rel, name] = (masked_psnr(tex, gt, m), float(err[m & edge].mean()),
                              float(err[m & ~edge].mean()), float((m & edge).mean()))
            print(f"outlier_rel {rel}: {name:7s} PSNR {out[rel, name][0]:.2f} dB, error boundary "
                  f"{out[rel, name][1]:.4f} / interior {out[rel, name][2]:.4f} = "
                  f"{out[rel, name][1] / out[rel, name][2]:.2f}x over {out[rel, name][3]:.1%} boundary texels")
    return out


@pytest.mark.slow
def test_wrong_meshes_keep_boundaries_within_twice_the_interior_error(measured):
    """With the wrong meshes, the mean texture error at occlusion boundaries is at most
    twice the interior's (issue 15, item 12)."""
    rel = [k for k in measured if k[0] > 0][0][0]
    for name in ("noise", "pushed"):
        p, eb, ei, _ = measured[rel, name]
        assert eb <= 2 * ei, (name, eb, ei)


@pytest.mark.slow
def test_rejection_costs_the_exact_meshes_little(measured):
    """On the exact meshes the rejection costs at most 0.1 dB (measured: 0.01 dB)."""
    rel = [k for k in measured if k[0] > 0][0][0]
    assert measured[rel, "exact"][0] >= measured[0.0, "exact"][0] - 0.1


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 15's 2 dB bound is not met: -2.7 dB (noise) and -9.0 dB "
                                       "(pushed); see the module docstring")
def test_wrong_meshes_lose_at_most_2_db(measured):
    """PSNR against the ground truth falls by at most 2 dB from the exact meshes' with each
    wrong mesh (issue 15, item 12's target; not met, strict xfail: it fails once met)."""
    rel = [k for k in measured if k[0] > 0][0][0]
    exact = measured[rel, "exact"][0]
    for name in ("noise", "pushed"):
        assert measured[rel, name][0] >= exact - 2.0, (name, measured[rel, name][0], exact)


def _ghosted(root: Path, tmp: Path) -> tuple[Path, np.ndarray]:
    """The capture with a white 48 x 48 px patch (a reflection, or an occluder none of
    the other views sees) painted over the face centre in the frame 0 of the camera
    that sees it most frontally; returns the capture and the patch's (x0, y0, x1, y1)."""
    import json
    import shutil

    import cv2

    from capture_pipeline.exchange.mesh import read_obj

    cap = tmp / "ghosted"
    shutil.copytree(root / "capture", cap)
    rig = json.loads((root / "gt" / "rig.json").read_text())
    p = root / "gt" / "meshes" / "000000.obj"
    centre = np.asarray(read_obj(p.read_bytes(), p.name).vertices, np.float64).mean(axis=0)
    best, best_d = None, np.inf
    for cid, c in rig["cameras"].items():
        R, t = np.asarray(c["R"]), np.asarray(c["t"])
        d = np.linalg.norm(-R.T @ t - centre)
        if d < best_d:
            best, best_d = cid, d
    c = rig["cameras"][best]
    K, R, t = np.asarray(c["K"]), np.asarray(c["R"]), np.asarray(c["t"])
    x = K @ (R @ centre + t)
    u, v = int(x[0] / x[2]), int(x[1] / x[2])
    box = np.array([u - 24, v - 24, u + 24, v + 24])
    f = cap / "cameras" / best / "000000.png"
    img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    img[box[1]:box[3], box[0]:box[2]] = np.iinfo(img.dtype).max
    cv2.imwrite(str(f), img)
    return cap, box


@pytest.mark.slow
def test_a_view_that_disagrees_is_left_out(tmp_path):
    """One camera's frame carries a white patch over the face (module docstring of
    _ghosted): without the rejection the texture's PSNR against the ground truth drops by
    more than 1 dB from the clean capture's; with it, by at most 0.3 dB."""
    from capture_pipeline.exchange.images import read_exr
    from capture_pipeline.imaging.metrics import masked_psnr

    root = _synth()
    cap, _ = _ghosted(root, tmp_path)
    store = Store(str(tmp_path / "store"))
    gt = read_exr(root / "gt" / "textures" / "000000.exr")[:, :, :3].astype(np.float32)
    valid = _valid_mask(root, RES)
    psnr = {}
    for name, c in (("clean", root / "capture"), ("ghosted", cap)):
        for rel in (0.0, 0.2):
            ov = {"texture": {"resolution": RES, "frames": [0, 1], "outlier_rel": rel}}
            view = run_stage("texture", _raws(root, capture=c), store, overrides=ov)
            tex = _texture(view, 0)[:, :, :3].astype(np.float32)
            m = valid & (view.array("stats/000000.npy")[0, :, :, 0].astype(np.float32) >= 2)
            psnr[name, rel] = masked_psnr(tex, gt, m)
            print(f"{name} outlier_rel {rel}: {psnr[name, rel]:.2f} dB")
    assert psnr["ghosted", 0.0] < psnr["clean", 0.0] - 1.0
    assert psnr["ghosted", 0.2] >= psnr["clean", 0.2] - 0.3
