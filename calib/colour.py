"""Per-camera colour correction from a 24-patch ColorChecker.

Patch values are ``(24, 3)`` float64 linear RGB, patch order of the X-Rite chart
(dark skin ... black, row by row).  The common space is linear sRGB (ITU-R BT.709
primaries, D65 white); the reference is the chart's published CIE xyY (colour-science,
"ColorChecker24 - After November 2014", D50) adapted to D65 with the Bradford
transform.  A correction is a ``(3, 4)`` matrix ``M``: ``out = M[:, :3] @ rgb + M[:, 3]``.

Chart finding: OpenCV's MCC detector (``cv2.mcc``, Tomas et al. 2019) gives the 24
patch quadrilaterals; patch means are taken over the inner half of each quad.
CIEDE2000 follows Sharma, Wu and Dalal, "The CIEDE2000 colour-difference formula",
2005, as implemented by ``colour.delta_E(method="CIE 2000")``.
"""

from __future__ import annotations

import cv2
import numpy as np

from capture_pipeline.imaging.colour import import_colour_science

REFERENCE = "ColorChecker24 - After November 2014"


def reference_linear_srgb(name: str = REFERENCE) -> np.ndarray:
    """The chart's 24 patches as linear sRGB (D65), ``(24, 3)``; white patch ~0.9."""
    colour = import_colour_science()
    if name not in colour.CCS_COLOURCHECKERS:
        raise KeyError(name)
    cc = colour.CCS_COLOURCHECKERS[name]
    xyY = np.array(list(cc.data.values()), np.float64)
    XYZ = colour.xyY_to_XYZ(xyY)
    return np.asarray(colour.XYZ_to_RGB(XYZ, "sRGB", illuminant=cc.illuminant,
                                        chromatic_adaptation_transform="Bradford",
                                        apply_cctf_encoding=False), np.float64)


def linear_srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    colour = import_colour_science()
    cs = colour.RGB_COLOURSPACES["sRGB"]
    XYZ = colour.RGB_to_XYZ(np.asarray(rgb, np.float64), "sRGB", apply_cctf_decoding=False)
    return colour.XYZ_to_Lab(XYZ, cs.whitepoint)


def delta_e2000(rgb_a: np.ndarray, rgb_b: np.ndarray) -> np.ndarray:
    """CIEDE2000 between two ``(N, 3)`` linear sRGB arrays (per row)."""
    colour = import_colour_science()
    return np.asarray(colour.delta_E(linear_srgb_to_lab(rgb_a), linear_srgb_to_lab(rgb_b), method="CIE 2000"))


def find_chart(bgr8: np.ndarray) -> np.ndarray | None:
    """Patch quads ``(24, 4, 2)`` pixels of the best ColorChecker in a BGR 8-bit image,
    or None when MCC finds none."""
    det = cv2.mcc.CCheckerDetector.create()
    if not det.process(bgr8, 1):
        return None
    charts = det.getListColorChecker()
    if not charts:
        return None
    best = min(charts, key=lambda c: c.getCost())
    quads = np.asarray(best.getColorCharts(), np.float64)
    if quads.shape != (96, 2):
        return None
    return quads.reshape(24, 4, 2)


def patch_means(img: np.ndarray, quads: np.ndarray, shrink: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std ``(24, 3)`` of ``img (H, W, 3)`` inside each quad shrunk about its
    centre by ``shrink`` (keeps away from patch borders and blur)."""
    H, W = img.shape[:2]
    means, stds = [], []
    for q in quads:
        c = q.mean(0)
        poly = np.round((c + shrink * (q - c)) * 16).astype(np.int32)  # 4 fractional bits
        mask = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(mask, poly, 1, lineType=cv2.LINE_8, shift=4)
        sel = mask.astype(bool)
        if not sel.any():
            means.append(np.full(3, np.nan))
            stds.append(np.full(3, np.nan))
            continue
        v = img[sel].astype(np.float64)
        means.append(v.mean(0))
        stds.append(v.std(0))
    return np.array(means), np.array(stds)


def fit_correction(measured: np.ndarray, reference: np.ndarray, affine: bool = True,
                   valid: np.ndarray | None = None) -> np.ndarray:
    """Least-squares ``(3, 4)`` correction mapping ``measured (24, 3)`` onto
    ``reference (24, 3)`` (offset column zero when ``affine`` is False); ``valid`` masks
    patches to use (e.g. unsaturated ones)."""
    m = np.ones(len(measured), bool) if valid is None else np.asarray(valid, bool)
    A = measured[m]
    if affine:
        A = np.c_[A, np.ones(len(A))]
    X, *_ = np.linalg.lstsq(A, reference[m], rcond=None)
    M = np.zeros((3, 4))
    M[:, :A.shape[1]] = X.T
    return M


def apply_correction(M: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    return np.asarray(rgb, np.float64) @ M[:, :3].T + M[:, 3]
