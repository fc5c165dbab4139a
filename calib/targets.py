"""Calibration targets: board specs, their corner geometry, and corner detection.

A board is planar; its corners live at ``z = 0`` in the board frame, in millimetres.
Corner ids are row-major indices over the board's inner-corner grid
(``(squares_x - 1) * (squares_y - 1)`` of them), for ChArUco boards (the ids OpenCV's
``CharucoDetector`` returns) and plain chessboards alike.  A :class:`Detection` holds
``ids (n,) int32`` and ``corners (n, 2) float64`` pixels (OpenCV convention: pixel
centres at integer coordinates), or ``None`` plus the reason the image was rejected.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from capture_pipeline import thresholds as TH
from capture_pipeline.errors import InputError


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board or a plain chessboard (``squares_*`` count squares, not corners)."""

    type: str
    squares_x: int
    squares_y: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = "DICT_5X5_250"
    legacy_pattern: bool = False
    #: printed white-on-black (the markers' and squares' polarity inverted)
    inverted: bool = False
    #: a transparent or two-sided board, whose back shows the print mirrored (with the
    #: corners at the same places): a camera behind it reads mirrored markers
    two_sided: bool = False

    @staticmethod
    def from_json(d: dict, where: str = "session.json board") -> "BoardSpec":
        """Parse the session's ``board`` object; raises InputError naming the bad field."""
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected an object, found {d!r}")
        btype = d.get("type")
        if btype not in ("charuco", "chessboard"):
            raise InputError(f"{where}.type: expected 'charuco' or 'chessboard', found {btype!r}")

        def number(key: str, integer: bool):
            if key not in d:
                raise InputError(f"{where}.{key}: required field is missing")
            v = d[key]
            ok = isinstance(v, int) if integer else isinstance(v, (int, float)) and math.isfinite(v)
            if isinstance(v, bool) or not ok:
                raise InputError(f"{where}.{key}: expected {'an integer' if integer else 'a number'},"
                                 f" found {v!r} ({type(v).__name__})")
            return v

        sx, sy = number("squares_x", True), number("squares_y", True)
        sq = float(number("square_mm", False))
        for key, v in (("squares_x", sx), ("squares_y", sy)):
            if v < 3:
                raise InputError(f"{where}.{key}: expected an integer >= 3 (squares, not corners), found {v!r}")
        if sq <= 0:
            raise InputError(f"{where}.square_mm: expected a number > 0, found {d['square_mm']!r}")
        marker = d.get("marker_mm")
        marker = 0.0 if marker is None else float(number("marker_mm", False))
        dictionary = d.get("dictionary", "DICT_5X5_250")
        if not isinstance(dictionary, str):
            raise InputError(f"{where}.dictionary: expected an ArUco dictionary name, found {dictionary!r}")
        flags = {}
        for key in ("legacy_pattern", "inverted", "two_sided"):
            flags[key] = d.get(key, False)
            if not isinstance(flags[key], bool):
                raise InputError(f"{where}.{key}: expected true or false, found {flags[key]!r}")
        legacy = flags["legacy_pattern"]
        if btype == "charuco":
            if not 0 < marker < sq:
                raise InputError(f"{where}.marker_mm: expected 0 < marker_mm < square_mm ({sq}), found {marker}")
            if not hasattr(cv2.aruco, dictionary):
                raise InputError(f"{where}.dictionary: unknown ArUco dictionary {dictionary!r}")
        return BoardSpec(btype, sx, sy, sq, marker, dictionary, legacy, flags["inverted"], flags["two_sided"])

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def object_points(self) -> np.ndarray:
        """``(n_corners, 3)`` corner positions in mm, row-major over the inner grid."""
        nx, ny = self.squares_x - 1, self.squares_y - 1
        j, i = np.meshgrid(np.arange(nx), np.arange(ny))
        pts = np.stack([(j.ravel() + 1) * self.square_mm, (i.ravel() + 1) * self.square_mm,
                        np.zeros(nx * ny)], axis=1)
        if self.type == "chessboard":  # origin at the first inner corner, as OpenCV's samples
            pts[:, :2] -= self.square_mm
        return pts

    def charuco_board(self) -> "cv2.aruco.CharucoBoard":
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm,
                                       self.marker_mm, d)
        board.setLegacyPattern(self.legacy_pattern)
        return board

    def to_json(self) -> dict:
        return {"type": self.type, "squares_x": self.squares_x, "squares_y": self.squares_y,
                "square_mm": self.square_mm, "marker_mm": self.marker_mm,
                "dictionary": self.dictionary, "legacy_pattern": self.legacy_pattern,
                "inverted": self.inverted, "two_sided": self.two_sided}


@dataclass
class Detection:
    """Corners found in one image, or why it was rejected (``ids``/``corners`` then None)."""

    ids: np.ndarray | None
    corners: np.ndarray | None
    reason: str | None = None
    n_markers: int = 0
    #: found in the horizontally flipped image (a two-sided board seen from behind); the
    #: corners are given in the image as it is, with the ids of the same physical corners
    mirrored: bool = False

    @property
    def ok(self) -> bool:
        return self.reason is None


def to_grey8(img: np.ndarray) -> np.ndarray:
    """Any decoded image (grey/BGR/BGRA, 8/16-bit/float) -> 8-bit grey for detection."""
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(np.asarray(img, np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return img


def _homography_residual(obj_xy: np.ndarray, img_xy: np.ndarray) -> float:
    """RMS pixel residual of the least-squares board->image homography."""
    H, _ = cv2.findHomography(obj_xy.astype(np.float64), img_xy.astype(np.float64), 0)
    if H is None:
        return np.inf
    p = np.c_[obj_xy, np.ones(len(obj_xy))] @ H.T
    pred = p[:, :2] / p[:, 2:3]
    return float(np.sqrt(np.mean(np.sum((pred - img_xy) ** 2, axis=1))))


def _pixels_per_mm(obj_xy: np.ndarray, img_xy: np.ndarray) -> float:
    """Median image scale of the board (px per mm) from the corner cloud's spread."""
    so = np.sqrt(np.linalg.det(np.cov(obj_xy.T)) + 1e-12) ** 0.5
    si = np.sqrt(abs(np.linalg.det(np.cov(img_xy.T))) + 1e-12) ** 0.5
    return si / so


def check_detection(spec: BoardSpec, ids: np.ndarray, corners: np.ndarray, *, min_corners: int,
                    homography_tol: float, marker_tol: float = 0.035, marker_obj: np.ndarray | None = None,
                    marker_img: np.ndarray | None = None) -> str | None:
    """Reason to reject a detection, or None.

    Rejected: fewer than ``min_corners`` corners; corners (nearly) collinear (no
    constraint on the focal length); a board->image homography whose RMS residual
    exceeds ``homography_tol`` times the imaged square size (mislabelled corners, or a
    board spec that does not match the printed board; lens distortion bends a board by
    far less than that over the part one image sees).
    """
    n = 0 if ids is None else len(ids)
    if n < min_corners:
        return f"too few corners ({n} < {min_corners})"
    obj = spec.object_points()[ids, :2]
    sv = np.linalg.svd(obj - obj.mean(0), compute_uv=False)
    if sv[1] < 0.5 * spec.square_mm * np.sqrt(n) / 4:
        return "corners nearly collinear"
    px_per_mm = _pixels_per_mm(obj, corners)
    tol = homography_tol * spec.square_mm * px_per_mm
    res = _homography_residual(obj, corners)
    if res > tol:
        return f"inconsistent homography (corner RMS {res:.2f} px > {tol:.2f} px)"
    if marker_obj is not None and marker_img is not None and len(marker_obj) >= 8:
        # Marker corners predicted from the board->image map: one homography of all the
        # corners averages their noise (small squares) but a wide lens bends the board away
        # from it; the local ones follow the lens but carry more noise.  A wrong
        # square_mm / marker_mm ratio misses by a fraction of a square under both, so the
        # view is rejected only when both miss.
        Hg, _ = cv2.findHomography(obj.astype(np.float64), corners.astype(np.float64), 0)
        p = np.c_[marker_obj, np.ones(len(marker_obj))] @ Hg.T
        res_g = float(np.sqrt(np.mean(np.sum((p[:, :2] / p[:, 2:3] - marker_img) ** 2, axis=1))))
        res_m = min(res_g, _marker_residual(obj, corners, marker_obj, marker_img))
        tol_m = marker_tol * spec.square_mm * px_per_mm
        if res_m > tol_m:
            return (f"marker corners disagree with the board spec (RMS {res_m:.2f} px > "
                    f"{tol_m:.2f} px from the corners' homographies, global and local: check square_mm/marker_mm)")
    return None


#: Chessboard corners nearest (on the board) to a marker whose homography predicts the
#: marker's corners in :func:`_marker_residual`: the 3 x 3 corners around a marker's
#: square span two squares, over which a wide lens (k1 = -0.35) bends the image by
#: < 0.01 of a square, where one homography over the whole board misses by 0.05.
MARKER_NEIGHBOURS = 9


def _marker_residual(obj: np.ndarray, corners: np.ndarray, marker_obj: np.ndarray, marker_img: np.ndarray
                     ) -> float:
    """RMS pixel distance between the detected marker corners ``marker_img (4m, 2)`` and
    where the board spec puts them (``marker_obj (4m, 2)`` mm, the board frame), each
    marker predicted by the homography of the :data:`MARKER_NEIGHBOURS` chessboard corners
    (``obj (n, 2)`` mm, ``corners (n, 2)`` px) nearest to it on the board: local, so lens
    distortion cancels (it is smooth over two squares) while a wrong square/marker ratio,
    which moves every marker corner by a fraction of a square within its own square, does
    not."""
    k = min(MARKER_NEIGHBOURS, len(obj))
    mo = marker_obj.reshape(-1, 4, 2)
    mi = marker_img.reshape(-1, 4, 2)
    centres = mo.mean(axis=1)                                               # (m, 2)
    d = np.linalg.norm(centres[:, None, :] - obj[None, :, :], axis=2)       # (m, n)
    near = np.argsort(d, axis=1, kind="stable")[:, :k]
    err = []
    for j in range(len(mo)):                                                # one small fit per marker
        H, _ = cv2.findHomography(obj[near[j]].astype(np.float64), corners[near[j]].astype(np.float64), 0)
        if H is None:
            continue
        p = np.c_[mo[j], np.ones(4)] @ H.T
        err.append(np.sum((p[:, :2] / p[:, 2:3] - mi[j]) ** 2, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(err)))) if err else np.inf


def detect(img: np.ndarray, spec: BoardSpec, *, min_corners: int = 8, subpix_half_window: int = 11,
           homography_tol: float = 0.12, marker_tol: float = 0.035) -> Detection:
    """Find the board's corners in one decoded image (any depth / channel count).

    ``spec.inverted``: the image is inverted first (a white-on-black print).
    ``spec.two_sided``: where the board is not found as it is, it is looked for in the
    horizontally flipped image (a camera behind a transparent or two-sided board sees the
    print mirrored); corners found there are flipped back (``x = W - 1 - x'``, OpenCV's
    pixel centres) and keep their ids: the mirrored print's corner ``i`` is the physical
    corner ``i`` seen from the other side."""
    grey = to_grey8(img)
    if spec.inverted:
        grey = 255 - grey
    d = _detect_grey(grey, spec, min_corners, subpix_half_window, homography_tol, marker_tol)
    if d.ok or not spec.two_sided:
        return d
    W = grey.shape[1]
    m = _detect_grey(np.ascontiguousarray(grey[:, ::-1]), spec, min_corners, subpix_half_window,
                     homography_tol, marker_tol)
    if not m.ok:
        return d if d.n_markers >= m.n_markers else m
    c = m.corners.copy()
    c[:, 0] = W - 1 - c[:, 0]
    return Detection(m.ids, c, None, m.n_markers, mirrored=True)


def _detect_grey(grey, spec, min_corners, subpix_half_window, homography_tol, marker_tol) -> Detection:
    if spec.type == "chessboard":
        return _detect_chessboard(grey, spec, subpix_half_window, homography_tol)
    return _detect_charuco(grey, spec, min_corners, subpix_half_window, homography_tol, marker_tol)


def polarity_hint(img: np.ndarray, spec: BoardSpec) -> str | None:
    """Why ``img`` shows no board under ``spec`` when the print's polarity or side is the
    only thing wrong: the board found in the inverted image ("inverted") or in the
    mirrored one ("mirrored", seen from behind), or both; None when neither finds it."""
    grey = to_grey8(img)
    tries = [("inverted", dict(inverted=not spec.inverted, two_sided=spec.two_sided)),
             ("mirrored", dict(inverted=spec.inverted, two_sided=True)),
             ("inverted and mirrored", dict(inverted=not spec.inverted, two_sided=True))]
    for name, kw in tries:
        s2 = dataclasses.replace(spec, **kw)
        d = detect(grey, s2, marker_tol=np.inf)
        if d.ok and (name == "inverted" or d.mirrored):
            return name
    return None


def min_square_px(spec: BoardSpec, image_size: tuple[int, int]) -> float:
    """Smallest board square (side, px) that :func:`detect` finds in ``image_size`` (W, H)
    images: the measured limit (thresholds.CALIB_CHARUCO_MIN_SQUARE_PX /
    CALIB_CHESSBOARD_MIN_SQUARE_PX), and for ChArUco boards OpenCV's own: marker candidates
    whose perimeter is under ``minMarkerPerimeterRate`` (0.03) x the image's larger side are
    skipped (it binds on large images: 46 px squares at 4096 px for 2/3-square markers)."""
    if spec.type == "chessboard":
        return float(TH.CALIB_CHESSBOARD_MIN_SQUARE_PX)
    rate = cv2.aruco.DetectorParameters().minMarkerPerimeterRate
    return float(max(TH.CALIB_CHARUCO_MIN_SQUARE_PX,
                     rate * max(image_size) / 4.0 * spec.square_mm / spec.marker_mm))


#: Upscaling factors :func:`square_px` tries in turn (on the simulator's 1/16-scale session,
#: 13-18 px squares, 1x, 2x or 3x found the board in 9 of 12 images, within 1 px of the
#: true square size).  A chessboard is not retried as it is (nothing was skipped: no marker
#: check), and a failing findChessboardCorners takes ~1 s on a 2x 640x480 image.
SQUARE_PX_UPSCALE = {"charuco": (1, 2, 3, 4), "chessboard": (2,)}
#: ...as long as the upscaled image stays under this many pixels (a 1/8-scale 512x375
#: image is tried up to 4x, a 1/4-scale one up to 2x, larger ones as they are: a detection
#: attempt on 4 MP takes ~0.3 s, and a board whose squares are under 28 px in a large
#: image is a small board, not a low resolution).
SQUARE_PX_MAX_PIXELS = 4_000_000


def square_px(img: np.ndarray, spec: BoardSpec) -> float | None:
    """Side (px) of the board's squares in ``img``, or None when no board is found: the
    corners' image scale x ``square_mm``, from :func:`detect` without the marker-corner
    check on the image upscaled (bicubic) by the first of :data:`SQUARE_PX_UPSCALE` that
    finds it, so that boards too small to calibrate with are still measured."""
    grey = to_grey8(img)
    for k in SQUARE_PX_UPSCALE[spec.type]:
        if k > 1 and k * k * grey.size > SQUARE_PX_MAX_PIXELS:
            break
        g = grey if k == 1 else cv2.resize(grey, None, fx=k, fy=k, interpolation=cv2.INTER_CUBIC)
        d = detect(g, spec, marker_tol=np.inf)
        if d.ok:
            return imaged_square_px(spec, d.ids, d.corners) / k
    return None


def imaged_square_px(spec: BoardSpec, ids: np.ndarray, corners: np.ndarray) -> float:
    """Mean side (px) of the board's squares in a detection (``ids``, ``corners``)."""
    return float(_pixels_per_mm(spec.object_points()[ids, :2], corners) * spec.square_mm)


#: Largest cornerSubPix half window as a fraction of the clear distance from a corner to
#: the nearest other edge (the next corner on a chessboard, a marker's border on a
#: ChArUco board): gradients of any edge not through the corner bias the estimate.  On
#: the synthetic rig's ChArUco board a window reaching the markers gave 0.47 px RMS
#: corner error (max 2.9 px) against the truth; with each corner's window sized from its
#: own spacing, 0.6 of the clear margin gave 0.064 px (std per axis, noise-free renders),
#: 0.75 gave 0.054 px.
SUBPIX_REACH = 0.75


def subpix_half_window(spec: "BoardSpec", spacing_px: float, half_window: int) -> int:
    """cornerSubPix half window (px) for corners ``spacing_px`` apart on ``spec``'s board."""
    if spec.type == "charuco" and spec.marker_mm > 0:
        clear = spacing_px * (spec.square_mm - spec.marker_mm) / (2.0 * spec.square_mm)
        return int(max(2, min(half_window, np.floor(SUBPIX_REACH * clear))))
    # Plain chessboard: the only other edges are the neighbouring corners' squares; 0.4 x
    # the spacing keeps the window inside the four squares around the corner.
    return int(max(2, min(half_window, np.floor(0.4 * spacing_px))))


def _subpix(grey: np.ndarray, corners: np.ndarray, hw) -> np.ndarray:
    """cornerSubPix of every corner with its own half window ``hw`` (int, or ``(n,)``),
    one OpenCV call per distinct window size."""
    c = corners.astype(np.float32).reshape(-1, 1, 2).copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    hw = np.broadcast_to(np.asarray(hw, dtype=np.int64), (len(c),))
    for w in np.unique(hw):
        sel = np.flatnonzero(hw == w)
        part = np.ascontiguousarray(c[sel])
        cv2.cornerSubPix(grey, part, (int(w), int(w)), (-1, -1), crit)
        c[sel] = part
    return c.reshape(-1, 2).astype(np.float64)


def _min_spacing(corners: np.ndarray) -> float:
    return float(np.min(_local_spacing(corners))) if len(corners) > 1 else 10.0


def _local_spacing(corners: np.ndarray) -> np.ndarray:
    """``(n,)`` distance (px) from each corner to its nearest other corner."""
    if len(corners) < 2:
        return np.full(len(corners), 10.0)
    d = np.linalg.norm(corners[:, None, :] - corners[None, :, :], axis=2)
    d[np.arange(len(d)), np.arange(len(d))] = np.inf
    return d.min(axis=1)


def _detect_chessboard(grey, spec, half_window, homography_tol) -> Detection:
    pattern = (spec.squares_x - 1, spec.squares_y - 1)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, c = cv2.findChessboardCorners(grey, pattern, flags=flags)
    if not found:
        return Detection(None, None, f"no {pattern[0]}x{pattern[1]} chessboard found")
    c = c.reshape(-1, 2).astype(np.float64)
    c = _subpix(grey, c, subpix_half_window(spec, _min_spacing(c), half_window))
    ids = np.arange(spec.n_corners, dtype=np.int32)
    reason = check_detection(spec, ids, c, min_corners=spec.n_corners, homography_tol=homography_tol)
    if reason:
        return Detection(None, None, reason)
    return Detection(ids, c)


def _detect_charuco(grey, spec, min_corners, half_window, homography_tol, marker_tol) -> Detection:
    board = spec.charuco_board()
    det = cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), cv2.aruco.DetectorParameters())
    cc, ci, mc, mi = det.detectBoard(grey)
    n_markers = 0 if mi is None else len(mi)
    if ci is None or len(ci) == 0:
        why = "no ChArUco markers found" if n_markers == 0 else f"{n_markers} markers but no corners"
        return Detection(None, None, f"{why} ({spec.dictionary}, {spec.squares_x}x{spec.squares_y})",
                         n_markers)
    ids = ci.ravel().astype(np.int32)
    c = cc.reshape(-1, 2).astype(np.float64)
    if len(c) >= 2:
        # each corner's window from its own spacing: on a tilted board the far side's
        # squares are smaller than the near side's
        hw = [subpix_half_window(spec, s, half_window) for s in _local_spacing(c)]
        c = _subpix(grey, c, hw)
    marker_obj = marker_img = None
    if mi is not None and len(mi):
        objs = board.getObjPoints()
        bids = list(board.getIds().ravel())
        pos = {int(b): k for k, b in enumerate(bids)}
        keep = [k for k, m in enumerate(mi.ravel()) if int(m) in pos]
        if keep:
            marker_obj = np.concatenate([np.asarray(objs[pos[int(mi.ravel()[k])]])[:, :2] for k in keep])
            marker_img = np.concatenate([np.asarray(mc[k]).reshape(4, 2) for k in keep]).astype(np.float64)
    reason = check_detection(spec, ids, c, min_corners=min_corners, homography_tol=homography_tol,
                             marker_tol=marker_tol, marker_obj=marker_obj, marker_img=marker_img)
    if reason:
        return Detection(None, None, reason, n_markers)
    return Detection(ids, c, None, n_markers)
