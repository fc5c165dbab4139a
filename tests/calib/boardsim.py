"""A small image-level simulator of calibration sessions for the calibrate stage's tests
(issue 15): ChArUco board views rendered through OpenCV's lens model, written as a session
folder (docs/calibration-session-format.md) with its ground truth.

Shapes and units: cameras ``K (3, 3)`` px, ``dist (5,)`` (k1, k2, p1, p2, k3), world-to-camera
``R (3, 3)``, ``t (3,)`` mm; board poses world-from-board ``(R (3, 3), t (3,))`` mm (board
frame: OpenCV's, z into the board, the print seen from -z).  Images ``(H, W)`` uint8.

Rendering: every pixel's ray (the pixel undistorted by ``cv2.undistortPoints``, checked
by re-distorting it) meets the board plane exactly; the plane's print is sampled bilinearly
from a texture of 8 texels per mm, at 2 x 2 samples per pixel (area-averaged): sharp and
antialiased.  The board is transparent (what a camera behind it sees is the print
mirrored: the seen-from-behind case) unless ``opaque``; ``inverted`` prints it white on
black.  Sensor noise: Gaussian, ``noise`` grey levels, from a seeded Generator.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.interpolate import RectBivariateSpline

from calib.targets import BoardSpec
from capture_pipeline.geometry.camera import distort, project
from capture_pipeline.geometry.rotation import look_at, rotmat

TEXELS_PER_MM = 8.0
PAPER, INK, BACKDROP = 0.85, 0.05, 0.3
MARGIN_MM = 10.0


@dataclass
class Cam:
    id: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


def board_texture(spec: BoardSpec, inverted: bool = False) -> np.ndarray:
    """``(h, w)`` float32 reflectance of the printed board with a plain margin of
    MARGIN_MM, TEXELS_PER_MM texels per mm; texel (0, 0)'s centre at board (-m, -m) mm
    plus half a texel."""
    b = spec.charuco_board()
    w = int(round(spec.squares_x * spec.square_mm * TEXELS_PER_MM))
    h = int(round(spec.squares_y * spec.square_mm * TEXELS_PER_MM))
    img = b.generateImage((w, h), marginSize=0, borderBits=1).astype(np.float32) / 255.0
    m = int(round(MARGIN_MM * TEXELS_PER_MM))
    img = cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=1.0)
    if inverted:
        img = 1.0 - img
    return (INK + (PAPER - INK) * img).astype(np.float32)


def _rays(cam: Cam, ss: int = 2, step: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame ray directions ``(H*ss, W*ss, 3)`` (z = 1) of the sub-pixel samples and
    where the lens inversion holds to 1e-6 (normalised) ``(H*ss, W*ss)`` bool: the lens
    inverted (``cv2.undistortPoints``) on every ``step``-th sample, bicubically interpolated
    between (``scipy.interpolate.RectBivariateSpline``: the map is smooth), then checked by
    re-distorting every sample."""
    W, H = cam.size
    o = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(W)[:, None] + o[None, :]).ravel()
    v = (np.arange(H)[:, None] + o[None, :]).ravel()
    iu, iv = np.arange(0, len(u) + step, step), np.arange(0, len(v) + step, step)
    cu = u[0] + iu * (u[1] - u[0])
    cv = v[0] + iv * (v[1] - v[0])
    cuu, cvv = np.meshgrid(cu, cv)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    coarse = cv2.undistortPoints(np.stack([cuu.ravel(), cvv.ravel()], 1).reshape(-1, 1, 2), cam.K, cam.dist,
                                 None, None, None, crit).reshape(len(cv), len(cu), 2)
    xn = np.stack([RectBivariateSpline(cv, cu, coarse[..., k], kx=3, ky=3)(v, u) for k in (0, 1)], -1).reshape(-1, 2)
    uu, vv = np.meshgrid(u, v)
    xd = (np.stack([uu.ravel(), vv.ravel()], 1) - cam.K[:2, 2]) / np.diag(cam.K)[:2]
    ok = np.linalg.norm(distort(xn, cam.dist) - xd, axis=1) < 1e-5
    d = np.c_[xn, np.ones(len(xn))]
    return d.reshape(H * ss, W * ss, 3), ok.reshape(H * ss, W * ss)


def render(cam: Cam, Rb: np.ndarray, tb: np.ndarray, tex: np.ndarray, rng: np.random.Generator,
           noise: float = 1.5, opaque: bool = False, rays=None) -> np.ndarray:
    """``(H, W)`` uint8 image of the board at world-from-board ``(Rb, tb)`` (only the
    window its outline projects to is ray traced)."""
    W, H = cam.size
    d, ok = rays if rays is not None else _rays(cam)
    ss = d.shape[0] // H
    img = np.full((H * ss, W * ss), BACKDROP, np.float32)
    m = MARGIN_MM
    x0, x1, y0, y1 = -m, spec_w(tex) - m, -m, spec_h(tex) - m
    e = np.linspace(0, 1, 33)
    edge = np.concatenate([np.c_[x0 + (x1 - x0) * e, np.full(33, y0)], np.c_[x0 + (x1 - x0) * e, np.full(33, y1)],
                           np.c_[np.full(33, x0), y0 + (y1 - y0) * e], np.c_[np.full(33, x1), y0 + (y1 - y0) * e]])
    uv, z = project(np.c_[edge, np.zeros(len(edge))] @ Rb.T + tb, cam.K, cam.dist, cam.R, cam.t)
    if (z > 0).all() and np.isfinite(uv).all():
        lo = np.floor(uv.min(axis=0)) - 3
        hi = np.ceil(uv.max(axis=0)) + 4
        c0, c1 = (int(np.clip(v, 0, W)) * ss for v in (lo[0], hi[0]))
        r0, r1 = (int(np.clip(v, 0, H)) * ss for v in (lo[1], hi[1]))
    else:
        r0, r1, c0, c1 = 0, H * ss, 0, W * ss
    if r1 > r0 and c1 > c0:
        dw = d[r0:r1, c0:c1].reshape(-1, 3).astype(np.float32)
        # board frame: X_b = Rb^T (X_w - tb), X_w = R^T (X_c - t)
        Rcb = (Rb.T @ cam.R.T).astype(np.float32)
        o = (Rb.T @ (cam.centre - tb)).astype(np.float32)
        db = dw @ Rcb.T
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -o[2] / db[:, 2]
        x = o[0] + s * db[:, 0]
        y = o[1] + s * db[:, 1]
        hit = (s > 0) & ok[r0:r1, c0:c1].ravel() & (x >= x0) & (y >= y0) & (x <= x1) & (y <= y1)
        if opaque:
            hit &= db[:, 2] > 0   # the print is seen from -z
        shape = (r1 - r0, c1 - c0)
        mx = ((x + m) * TEXELS_PER_MM - 0.5).reshape(shape)
        my = ((y + m) * TEXELS_PER_MM - 0.5).reshape(shape)
        mx[~hit.reshape(shape)] = -10
        val = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        img[r0:r1, c0:c1] = np.where(hit.reshape(shape), val, np.float32(BACKDROP))
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    img = img * 255.0 + rng.normal(0.0, noise, img.shape)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def spec_w(tex: np.ndarray) -> float:
    return tex.shape[1] / TEXELS_PER_MM


def spec_h(tex: np.ndarray) -> float:
    return tex.shape[0] / TEXELS_PER_MM


def sees(cam: Cam, Rb, tb, obj: np.ndarray, margin: float = 4.0) -> bool:
    """Every inner corner projects inside the image (markers around it too: 1/3 of the
    distance between the board's corner and the image edge would do, the whole board is
    simpler) and the board is not seen edge-on (within 65 deg of its normal)."""
    Xw = obj @ Rb.T + tb
    uv, z = project(Xw, cam.K, cam.dist, cam.R, cam.t)
    W, H = cam.size
    n = Rb[:, 2]
    v = Xw.mean(0) - cam.centre
    if abs(v @ n) / np.linalg.norm(v) < np.cos(np.radians(65)):
        return False
    return bool((z > 0).all() and np.isfinite(uv).all() and (uv[:, 0] > margin).all() and (uv[:, 1] > margin).all()
                and (uv[:, 0] < W - 1 - margin).all() and (uv[:, 1] < H - 1 - margin).all())


def board_outline(spec: BoardSpec) -> np.ndarray:
    """``(4, 3)`` the printed board's outer corners (mm, board frame)."""
    w, h = spec.squares_x * spec.square_mm, spec.squares_y * spec.square_mm
    return np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], np.float64)


def front_rig(n: int, size=(640, 480), f: float = 700.0, dist=(-0.05, 0.02, 0, 0, 0), radius: float = 900.0,
              arc_deg: float = 50.0, back: int = 0, seed: int = 0) -> list[Cam]:
    """``n`` cameras on an arc in front of the board (world z < 0, looking at the origin)
    and ``back`` more behind it (z > 0), focal ``f`` px (x 1 +- 1 %), lens ``dist``."""
    rng = np.random.default_rng(seed)
    W, H = size
    cams = []
    for i in range(n + back):
        a = np.radians(-arc_deg / 2 + arc_deg * (i if i < n else i - n) / max((n if i < n else back) - 1, 1))
        z = -1.0 if i < n else 1.0
        c = np.array([radius * np.sin(a), rng.uniform(-60, 60), z * radius * np.cos(a)])
        R, t = look_at(c, rng.normal(0, 10, 3))
        fx = f * rng.uniform(0.99, 1.01)
        K = np.array([[fx, 0, W / 2 - 0.5 + rng.normal(0, 4)], [0, fx, H / 2 - 0.5 + rng.normal(0, 4)], [0, 0, 1]])
        cams.append(Cam(f"cam{i:02d}", K, np.asarray(dist, np.float64), R, t, (W, H)))
    return cams


def board_poses(spec: BoardSpec, n: int, seed: int = 1, spread=(90.0, 70.0, 80.0), tilt_deg: float = 30.0,
                facing: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` world-from-board poses, the board's centre uniform in +-``spread`` mm around
    the origin, its print facing -z (or ``facing``'s camera centre), tilted up to ``tilt_deg``."""
    rng = np.random.default_rng(seed)
    half = np.array([spec.squares_x * spec.square_mm / 2, spec.squares_y * spec.square_mm / 2, 0.0])
    out = []
    for _ in range(n):
        at = rng.uniform(-1, 1, 3) * np.asarray(spread)
        R0 = np.eye(3)
        if facing is not None:
            R0, _ = look_at(facing, at)
            R0 = R0.T   # board z along the camera's view direction: its print faces the camera
        tilt = rotmat(np.radians(np.r_[rng.uniform(-tilt_deg, tilt_deg, 2), rng.uniform(-15, 15)]))
        Rb = R0 @ tilt
        out.append((Rb, at - Rb @ half))
    return out


def write_session(out: Path, cams: list[Cam], poses, spec: BoardSpec, *, inverted: bool = False,
                  seed: int = 7, min_views: int = 0, board_json: dict | None = None, noise: float = 1.5) -> dict:
    """Render every pose each camera sees (:func:`sees`) to ``charuco/<cam>/<pose>.png`` and
    write ``session.json``; returns the ground-truth rig (rig.json-like, with
    ``"views": {cam: [poses]}``)."""
    out.mkdir(parents=True, exist_ok=True)
    tex = board_texture(spec, inverted)
    obj = spec.object_points()
    views = {}
    for ci, cam in enumerate(cams):
        rays = _rays(cam)
        folder = out / "charuco" / cam.id
        folder.mkdir(parents=True, exist_ok=True)
        views[cam.id] = []
        for k, (Rb, tb) in enumerate(poses):
            if not sees(cam, Rb, tb, np.r_[obj, board_outline(spec)]):
                continue
            img = render(cam, Rb, tb, tex, np.random.default_rng([seed, ci, k]), noise=noise, rays=rays)
            cv2.imwrite(str(folder / f"{k:06d}.png"), img)
            views[cam.id].append(k)
        assert len(views[cam.id]) >= min_views, (cam.id, len(views[cam.id]))
    board = board_json or spec.to_json()
    (out / "session.json").write_text(json.dumps({
        "format": "lightstage-calibration-session", "format_version": 1, "cameras": [c.id for c in cams],
        "resolution": list(cams[0].size), "transfer": "srgb", "bit_depth": 8, "board": board}))
    return {"units": "mm", "views": views,
            "cameras": {c.id: {"K": c.K.tolist(), "dist": c.dist.tolist(), "R": c.R.tolist(), "t": c.t.tolist(),
                               "image_size": list(c.size)} for c in cams}}
