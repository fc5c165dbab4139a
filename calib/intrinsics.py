"""Per-camera intrinsics from planar board views (OpenCV pinhole + k1, k2, p1, p2, k3).

Inputs per view: ``object (n, 3)`` board corners in mm (z = 0) and ``image (n, 2)``
pixels.  Outputs: ``K (3, 3)``, ``dist (5,)``, per-view board poses (``rvec (3,)``,
``tvec (3,)`` mm, camera-from-board) and per-view RMS in pixels.

Method: Zhang, "A flexible new technique for camera calibration", PAMI 2000, as
implemented by ``cv2.calibrateCameraExtended``; views whose RMS is far above the
others (a mislabelled or blurred detection) are dropped and the fit repeated.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

#: Distortion models: name -> which of (k1, k2, p1, p2, k3) are free.
MODELS: dict[str, tuple[bool, bool, bool, bool, bool]] = {
    "k1k2p1p2k3": (True, True, True, True, True),
    "k1k2p1p2": (True, True, True, True, False),
    "k1k2k3": (True, True, False, False, True),
    "k1k2": (True, True, False, False, False),
    "k1": (True, False, False, False, False),
    "none": (False, False, False, False, False),
}
#: What ``distortion_model = "auto"`` tries, richest first (:func:`choose_model`).
LADDER = ("k1k2p1p2k3", "k1k2p1p2", "k1k2", "k1")


def model_flags(model: str) -> int:
    """OpenCV calibration flags fixing the coefficients ``model`` leaves out."""
    free = MODELS[model]
    flags = 0
    if not free[0]:
        flags |= cv2.CALIB_FIX_K1
    if not free[1]:
        flags |= cv2.CALIB_FIX_K2
    if not (free[2] or free[3]):
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if not free[4]:
        flags |= cv2.CALIB_FIX_K3
    return flags


@dataclass
class IntrinsicsFit:
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    used: list[int]                      # indices into the input views
    rvecs: dict[int, np.ndarray]         # view index -> camera-from-board rotation vector
    tvecs: dict[int, np.ndarray]         # view index -> translation, mm
    view_rms: dict[int, float]                                 # RMS corner error of each view used, px
    rejected: dict[int, str] = field(default_factory=dict)  # view index -> reason
    model: str = ""                                          # the distortion model fitted
    why: str = ""                                            # why this model (auto), for the report
    cv_px: float | None = None                               # its two-halves difference, RMS over the image


def _calibrate(objs, imgs, size, model, K0=None):
    """``cv2.calibrateCamera`` (not ``...Extended``: its standard deviations, which
    nothing here uses, took 2/3 of the time: 0.43 s against 0.15 s on 98 views)."""
    flags = model_flags(model)
    if K0 is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    K = np.eye(3) if K0 is None else K0.copy()
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rv, tv = cv2.calibrateCamera(
        [o.astype(np.float32) for o in objs], [i.astype(np.float32) for i in imgs],
        tuple(int(v) for v in size), K, np.zeros(5), flags=flags, criteria=crit)
    return float(rms), K, np.asarray(dist, np.float64).ravel()[:5], rv, tv


def calibrate_intrinsics(objects: list[np.ndarray], images: list[np.ndarray], image_size: tuple[int, int],
                         model: str = "k1k2p1p2k3", outlier_factor: float = 3.0,
                         outlier_floor_px: float = 1.0, min_views: int = 3,
                         corner_outlier_px: float = 3.0) -> IntrinsicsFit:
    """Calibrate one camera; drop views whose median corner error exceeds
    ``outlier_factor`` x the median over views (and ``outlier_floor_px``), then refit.  Raises ValueError if fewer than
    ``min_views`` views are usable (the caller names the camera)."""
    if model not in MODELS:
        raise ValueError(f"unknown distortion model {model!r}; expected one of {sorted(MODELS)}")
    idx = list(range(len(objects)))
    if len(idx) < min_views:
        raise ValueError(f"{len(idx)} usable board views, need at least {min_views}")
    rejected: dict[int, str] = {}
    keep = [np.ones(len(o), bool) for o in objects]  # corners used for this initial fit
    def fit(idx):
        rms, K, dist, rv, tv = _calibrate([objects[i][keep[i]] for i in idx],
                                          [images[i][keep[i]] for i in idx], image_size, model)
        errs = {i: np.linalg.norm(cv2.projectPoints(objects[i].astype(np.float64), r, t, K, dist)[0].reshape(-1, 2)
                                  - images[i], axis=1) for i, r, t in zip(idx, rv, tv)}
        return rms, K, dist, rv, tv, errs

    for _ in range(6):
        fit_idx = list(idx)
        rms, K, dist, rv, tv, errs = fit(idx)
        # Isolated bad corners are trimmed here (and again, one by one, by the bundle
        # adjustment); a view whose median corner error is far above the others'
        # (mislabelled, blurred, moving board) is dropped as a whole.
        allerr = np.concatenate([errs[i] for i in idx])
        corner_limit = max(corner_outlier_px, 5 * 1.4826 * float(np.median(allerr)))
        new_keep = {i: errs[i] <= corner_limit for i in idx}
        med_view = np.array([np.median(errs[i]) for i in idx])
        limit = max(outlier_factor * float(np.median(med_view)), outlier_floor_px)
        bad = [i for i, e in zip(idx, med_view) if e > limit]
        changed = any(not np.array_equal(new_keep[i], keep[i]) for i in idx)
        for i in idx:
            keep[i] = new_keep[i]
        if changed:
            continue  # judge views on a fit without the trimmed corners
        if not bad or len(idx) - len(bad) < min_views:
            break
        for i, e in zip(idx, med_view):
            if e > limit:
                rejected[i] = (f"median corner error {e:.2f} px > {limit:.2f} px "
                               f"({outlier_factor:g} x the camera's median)")
        idx = [i for i in idx if i not in rejected]
    if idx != fit_idx:  # the last round rejected views: the poses returned are of a fit without them
        rms, K, dist, rv, tv, errs = fit(idx)
    return IntrinsicsFit(K=K, dist=dist, rms_px=rms, used=idx, model=model,
                         rvecs={i: np.asarray(r, np.float64).ravel() for i, r in zip(idx, rv)},
                         tvecs={i: np.asarray(t, np.float64).ravel() for i, t in zip(idx, tv)},
                         view_rms={i: float(np.sqrt(np.mean(errs[i][keep[i]] ** 2))) for i in idx},
                         rejected=rejected)


def known_intrinsics_fit(objects: list[np.ndarray], images: list[np.ndarray], K: np.ndarray, dist: np.ndarray
                         ) -> IntrinsicsFit:
    """Per-view board poses of a camera whose intrinsics are known (``cv2.solvePnP``,
    iterative, on every view), in :class:`IntrinsicsFit` form (``K``, ``dist`` as given)."""
    K = np.asarray(K, np.float64)
    dist = np.asarray(dist, np.float64).ravel()[:5]
    rv, tv, vr, sq = {}, {}, {}, []
    for i, (o, im) in enumerate(zip(objects, images)):
        ok, r, t = cv2.solvePnP(o.astype(np.float64), im.astype(np.float64), K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            continue
        e = cv2.projectPoints(o.astype(np.float64), r, t, K, dist)[0].reshape(-1, 2) - im
        rv[i], tv[i] = r.ravel(), t.ravel()
        vr[i] = float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
        sq.append(np.sum(e * e, axis=1))
    rms = float(np.sqrt(np.mean(np.concatenate(sq)))) if sq else float("inf")
    return IntrinsicsFit(K=K, dist=dist, rms_px=rms, used=sorted(rv), rvecs=rv, tvecs=tv, view_rms=vr,
                         model="known", why="known intrinsics (held fixed)")


def halves_difference(objects, images, fit: IntrinsicsFit, image_size, model: str, grid=(16, 12)) -> float | None:
    """Cross-validation of one camera's lens model (mrcal's, per camera): Zhang's method on
    the even and on the odd ones of the views ``fit`` used, and the RMS over a ``grid`` of
    the whole image of the projection difference between the two (after the implied
    rotation, :func:`calib.uncertainty.projection_difference_implied`) at the board's
    median distance, px; None with fewer than 3 views a half.  A model the views do not
    support (a board covering a patch of the image) extrapolates differently from each
    half: the difference is large away from where the board was."""
    from calib.uncertainty import projection_difference_implied

    idx = list(fit.used)
    halves = [idx[0::2], idx[1::2]]
    if min(len(h) for h in halves) < 3:
        return None
    out = []
    for h in halves:
        _, K, d, _, _ = _calibrate([objects[i] for i in h], [images[i] for i in h], image_size, model, K0=fit.K)
        out.append((K, d))
    depth = float(np.median([fit.tvecs[i][2] for i in idx]))
    diff = projection_difference_implied(out[0], out[1], image_size, depth, *grid)
    return float(np.sqrt(np.mean(diff ** 2))) if np.isfinite(diff).all() else float("inf")


def choose_model(objects: list[np.ndarray], images: list[np.ndarray], image_size: tuple[int, int], *,
                 cv_max_px: float, cv_fail_px: float | None = None, rms_slack: float = 1.15,
                 ladder: tuple[str, ...] = LADDER, **kw) -> IntrinsicsFit:
    """The richest distortion model of ``ladder`` that the views support: one whose
    reprojection RMS is within ``rms_slack`` x (+ 0.02 px) of the richest model's (it fits
    the data) and whose two-halves difference (:func:`halves_difference`, RMS over the
    whole image) is at most ``cv_max_px`` (the views pin it down over the image, not only
    where the board was).  Fewer terms where the board covers a patch of the image: a
    5-term model fitted there explodes outside it.  When none passes, the one whose halves
    agree best, if within ``cv_fail_px`` (its ``why`` says "not supported"); else ValueError
    naming every model's figures.  ``kw``: :func:`calibrate_intrinsics`'s options."""
    cv_fail_px = cv_max_px if cv_fail_px is None else cv_fail_px
    notes, tried = [], []
    best = None
    for m in ladder:
        fit = calibrate_intrinsics(objects, images, image_size, model=m, **kw)
        best = fit.rms_px if best is None else best
        if fit.rms_px > rms_slack * best + 0.02:
            notes.append(f"{m}: RMS {fit.rms_px:.2f} px against {best:.2f} px (does not fit)")
            continue
        cv = halves_difference(objects, images, fit, image_size, m)
        fit.model, fit.cv_px = m, cv
        if cv is None or cv <= cv_max_px:
            fit.why = "; ".join(notes + [f"{m}: " + ("fewer than 6 views, not cross-validated" if cv is None else
                                                     f"halves agree to {cv:.2f} px RMS over the image")])
            return fit
        notes.append(f"{m}: halves differ by {cv:.3g} px RMS over the image")
        tried.append(fit)
    ok = [f for f in tried if f.cv_px <= cv_fail_px]
    if ok:
        fit = min(ok, key=lambda f: f.cv_px)
        fit.why = "; ".join(notes) + f"; NOT SUPPORTED (> {cv_max_px:g} px): kept {fit.model}, whose halves agree best"
        return fit
    raise ValueError("no distortion model is supported by its views (" + "; ".join(notes)
                     + f"; need <= {cv_max_px:g} px, {cv_fail_px:g} px at worst): cover more of the image with the "
                       "board")
