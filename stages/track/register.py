"""Frame-1 registration of the track stage (issue 12): the template's rigid pose, identity
and expression weights fitted to the subject from multi-view landmarks, before the free
per-vertex refinement (stages/track/photometric.py) takes over.

Steps (:func:`register_frame`):

1. **Landmarks**: Mediapipe FaceMesh (478 refined landmarks) in every view
   (:func:`stages.track.landmarks.detect_landmarks`, the blink measure's detector); the
   landmarks with a template vertex (the correspondence asset,
   :func:`stages.track.landmarks.load_correspondence`) are triangulated across the views
   (:func:`stages.track.landmarks.triangulate`: two-view MSAC hypotheses, linear DLT on the
   undistorted rays, Gauss-Newton on the reprojection error with the camera model's
   Jacobians, per-point reprojection RMS).
2. **Similarity Procrustes** (:func:`umeyama`; S. Umeyama, "Least-squares estimation of
   transformation parameters between two point patterns", IEEE TPAMI 13(4), 1991) of the
   template's landmark vertices to the triangulated points: the initial rotation and
   translation (its scale is reported, ``procrustes_scale``, but not applied: millimetres
   are millimetres, the identity basis explains the subject's size).
3. **Pose + identity (+ expression) fit**, alternating ``rounds`` times:
   - *shape*: with the pose fixed, the points brought into the template frame, a bounded,
     Tikhonov-regularised linear least squares for the weights ``c = (identity (K,),
     expression (E,))`` of ``X(c) = neutral + sum_k c_k D_k`` at the landmark vertices:
     ``min sum_i w_i |X_i(c) - R^T (Y_i - t)|^2 + lambda_id |c_id|^2 + lambda_exp |c_exp|^2``
     with identity weights in ``[-identity_bound, identity_bound]`` (one mode = one
     standard deviation of the ICT's scans) and expressions in ``[0, 1]``
     (``scipy.optimize.lsq_linear``).  As a MAP estimate with unit-variance identity
     modes, ``lambda_id`` is the landmarks' noise variance (mm^2);
   - *pose*: with the shape fixed, ``pose_steps`` Gauss-Newton steps on
     ``sum_i w_i |R X_i + t - Y_i|^2`` (left-multiplied rotation increment,
     ``d(R X) / d omega = -[R X]_x``);
   - *weights*: Huber (``huber_mm``) IRLS weights from the 3-D residuals, so a landmark
     whose meaning differs on this subject (or a bad triangulation) stops pulling.
4. **Output** (:class:`Registration`): pose ``R (3, 3)`` template-to-world (the template's
   rest frame is the head frame: +X the subject's left, +Y up, +Z out of the face) and
   ``t (3,)`` mm, weights, the fitted vertices ``R X(c) + t`` ``(V, 3)`` world mm, and the
   landmarks' triangulation and residuals (the QA).

The subject's shape outside the identity basis cannot be reached here; that is the free
refinement's job.

Bad input: each one :class:`capture_pipeline.errors.InputError` line naming the frame (and
cameras): fewer than ``min_views`` cameras in which the face is found; the corresponded
landmarks missing in all views (fewer than ``min_points`` seen twice); a degenerate
triangulation (inlier rays too close to parallel: cameras without baseline); landmarks that
do not agree between views.  No random choices are made here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.geometry.mesh import vertex_normals
from capture_pipeline.geometry.rotation import fit_rotation, rotmat
from capture_pipeline.schemas.template import Template
from stages.track import landmarks as lmk
from stages.track.blink import Detector


@dataclass(frozen=True)
class RegisterConfig:
    """Frame-1 registration settings (module doc).

    ``min_views``: cameras that must find the face; ``min_points``: triangulated,
    corresponded landmarks the fit needs; ``tau_px``, ``huber_px``, ``min_angle_deg``: the
    triangulation's (:func:`stages.track.landmarks.triangulate`); ``fit_expressions``: fit
    the 53 expression weights too (frame 1 need not be neutral); ``lambda_identity``,
    ``lambda_expression``: Tikhonov weights (mm^2 per unit weight^2); ``identity_bound``;
    ``rounds`` of the alternation, ``pose_steps`` Gauss-Newton steps per round;
    ``huber_mm`` the IRLS scale on 3-D residuals."""

    min_views: int = 3
    min_points: int = 10
    tau_px: float = lmk.TAU_PX
    huber_px: float = lmk.HUBER_PX
    min_angle_deg: float = lmk.MIN_ANGLE_DEG
    fit_expressions: bool = True
    lambda_identity: float = 50.0
    lambda_expression: float = 10.0
    identity_bound: float = 3.0
    rounds: int = 12
    pose_steps: int = 2
    huber_mm: float = 2.0
    tangent_weight: float = 0.2


@dataclass(frozen=True)
class Registration:
    """:func:`register_frame`'s result (module doc, "Output").  ``landmark_ids (M,)``
    FaceMesh indices and ``landmark_vertices (M,)`` their template vertices; ``points (M,
    3)`` triangulated world mm (NaN: not triangulated), ``rms_px (M,)``, ``n_views (M,)``;
    ``residual_mm (M,)`` the fitted landmark vertices' distance to the points; ``weight
    (M,)`` the final IRLS weights; ``cameras_with_face``; ``procrustes_scale``."""

    R: np.ndarray
    t: np.ndarray
    identity: np.ndarray
    expressions: np.ndarray
    vertices: np.ndarray
    landmark_ids: np.ndarray
    landmark_vertices: np.ndarray
    points: np.ndarray
    rms_px: np.ndarray
    n_views: np.ndarray
    residual_mm: np.ndarray
    weight: np.ndarray
    cameras_with_face: tuple[str, ...]
    procrustes_scale: float
    info: dict = field(default_factory=dict)


# ---------------------------------------------------------------- Procrustes


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, with_scale: bool = True
            ) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama (1991): ``(s, R, t)`` minimising ``sum_i w_i |dst_i - (s R src_i + t)|^2`` over
    ``src, dst (N, 3)`` (``with_scale=False``: ``s = 1``, the rigid Kabsch fit)."""
    a = np.asarray(src, np.float64)
    b = np.asarray(dst, np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape or len(a) < 3:
        raise ValueError(f"umeyama: expected two (N >= 3, 3) point sets, got {a.shape} and {b.shape}")
    w = np.ones(len(a)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    ma, mb = w @ a, w @ b
    A, B = a - ma, b - mb
    R = fit_rotation(A * np.sqrt(w)[:, None], B * np.sqrt(w)[:, None])
    s = 1.0
    if with_scale:
        var = float(w @ (A * A).sum(1))
        s = float(np.sum((B @ R) * A * w[:, None])) / var if var > 0 else 1.0
    return s, R, mb - s * R @ ma


# ---------------------------------------------------------------- fit


def _skew(v: np.ndarray) -> np.ndarray:
    """``(N, 3)`` -> ``(N, 3, 3)`` cross-product matrices ``[v]_x``."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], 1), np.stack([v[:, 2], z, -v[:, 0]], 1),
                     np.stack([-v[:, 1], v[:, 0], z], 1)], 1)


def _huber(r: np.ndarray, delta: float) -> np.ndarray:
    return np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-12))


def fit_pose_shape(X0: np.ndarray, basis: np.ndarray, Y: np.ndarray, lam: np.ndarray, lower: np.ndarray,
                   upper: np.ndarray, R: np.ndarray, t: np.ndarray, *, rounds: int = 12, pose_steps: int = 2,
                   huber_mm: float = 2.0, normals: np.ndarray | None = None, tangent_weight: float = 1.0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The alternation of the module doc, step 3.  ``X0 (M, 3)`` the neutral at the landmark
    vertices, ``basis (P, M, 3)`` the deltas there, ``Y (M, 3)`` the points (finite), ``lam
    (P,)`` Tikhonov weights, ``lower``/``upper (P,)`` bounds, ``R, t`` the initial pose ->
    ``(R, t, c (P,), weights (M,))``.  With ``normals (M, 3)`` (template frame, unit) a
    residual's component along the surface counts ``tangent_weight`` times its normal one
    (metric ``W = a I + (1 - a) n n^T``): a landmark may slide along the skin."""
    from scipy.optimize import lsq_linear

    P, M = basis.shape[:2]
    if normals is None:
        Wt = np.broadcast_to(np.eye(3), (M, 3, 3))
        Ws = Wt
    else:
        n = np.asarray(normals, np.float64)
        nn = n[:, :, None] * n[:, None, :]
        a = float(tangent_weight)
        Wt = a * np.eye(3) + (1.0 - a) * nn                             # metric, template frame
        Ws = np.sqrt(a) * np.eye(3) + (1.0 - np.sqrt(a)) * nn           # its square root
    A = basis.transpose(1, 2, 0).reshape(3 * M, P)                    # d X / d c, rows (i, xyz)
    c = np.clip(np.zeros(P), lower, upper)
    w = np.ones(M)
    reg = np.sqrt(lam)
    for _ in range(rounds):
        # shape: bounded ridge in the template frame
        Yt = (Y - t) @ R                                                # R^T (Y - t)
        S = np.sqrt(w)[:, None, None] * Ws                              # (M, 3, 3)
        SA = np.einsum("mij,mjp->mip", S, A.reshape(M, 3, P)).reshape(3 * M, P)
        lhs = np.vstack([SA, np.diag(reg)])
        rhs = np.concatenate([np.einsum("mij,mj->mi", S, Yt - X0).ravel(), np.zeros(P)])
        c = lsq_linear(lhs, rhs, bounds=(lower, upper), method="bvls").x
        X = X0 + np.tensordot(c, basis, axes=1)
        # pose: Gauss-Newton on the rigid motion
        for _ in range(pose_steps):
            RX = X @ R.T
            r = RX + t - Y                                              # (M, 3)
            J = np.concatenate([-_skew(RX), np.broadcast_to(np.eye(3), (M, 3, 3))], axis=2)   # (M, 3, 6)
            Ww = np.einsum("ij,mjk,lk->mil", R, Wt, R)                  # metric, world frame
            H = np.einsum("m,mki,mkl,mlj->ij", w, J, Ww, J)
            g = np.einsum("m,mki,mkl,ml->i", w, J, Ww, r)
            d = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
            R = rotmat(d[:3]) @ R
            t = t + d[3:]
        q = X @ R.T + t - Y
        Ww = np.einsum("ij,mjk,lk->mil", R, Wt, R)
        w = _huber(np.sqrt(np.einsum("mi,mij,mj->m", q, Ww, q)), huber_mm)
    return R, t, c, w


# ---------------------------------------------------------------- registration


def _bases(template: Template, fit_expressions: bool) -> tuple[np.ndarray, int, int]:
    ids = template.identity_deltas
    if ids is None:
        raise InputError(f"template {template.name}: member 'identity' missing, expected identity deltas "
                         "(K, V, 3) for the frame-1 registration")
    parts = [np.asarray(ids, np.float64)]
    E = 0
    if fit_expressions and template.expression_deltas is not None:
        parts.append(np.asarray(template.expression_deltas, np.float64))
        E = len(template.expression_deltas)
    return np.concatenate(parts), len(ids), E


def register_frame(images: Mapping, cameras: Mapping, template: Template, *, frame: int = 0,
                   config: RegisterConfig = RegisterConfig(), detector: Detector | None = None,
                   correspondence: lmk.Correspondence | None = None,
                   landmarks: np.ndarray | None = None) -> Registration:
    """Register ``template`` to one frame (module doc).

    ``images {camera id: (H, W, 3)}`` uint8 sRGB or float linear (views without an image
    are skipped); ``cameras {camera id: RigCamera}``; ``frame`` names the frame in errors;
    ``detector`` image -> ``(478, 2)`` or None (default FaceMesh); ``correspondence``
    (default the ICT asset); ``landmarks (C, 478, 2)`` pixels in ``cameras``' order instead
    of detecting them (NaN = missing)."""
    ids = list(cameras)
    corr = correspondence or lmk.load_correspondence(n_vertices=template.n_vertices,
                                                     tracked_mask=template.tracked_mask)
    if landmarks is None:
        missing = [cid for cid in ids if cid not in images]
        if len(missing) == len(ids):
            raise InputError(f"frame {frame}: no images given for any of the {len(ids)} cameras")
        landmarks = lmk.detect_landmarks(images, cameras, detector)
    lm = np.asarray(landmarks, np.float64)
    if lm.shape != (len(ids), lmk.N_LANDMARKS, 2):
        raise ValueError(f"register_frame: landmarks must have shape ({len(ids)}, {lmk.N_LANDMARKS}, 2), "
                         f"got {lm.shape}")
    found = np.isfinite(lm).all(axis=2).any(axis=1)
    with_face = tuple(cid for cid, f in zip(ids, found) if f)
    if len(with_face) < config.min_views:
        raise InputError(f"frame {frame}: the face was found in {len(with_face)} of {len(ids)} cameras "
                         f"({', '.join(with_face) or 'none'}); registration needs at least {config.min_views}")
    sel = np.flatnonzero(found)
    cams = [cameras[ids[j]] for j in sel]
    px = lm[sel][:, corr.facemesh]                                               # (C', M, 2)
    seen = np.isfinite(px).all(axis=2).sum(axis=0)                               # (M,)
    M = len(corr.facemesh)
    if (seen >= 2).sum() < config.min_points:
        gone = corr.facemesh[seen == 0]
        raise InputError(f"frame {frame}: {len(gone)} of {M} corresponded FaceMesh landmarks are missing in all "
                         f"views (e.g. {', '.join(map(str, gone[:5]))}) and {(seen >= 2).sum()} are seen in two "
                         f"or more of {', '.join(with_face)}; registration needs {config.min_points}")
    tri = lmk.triangulate(px, cams, tau_px=config.tau_px, huber_px=config.huber_px,
                          min_angle_deg=config.min_angle_deg)
    ok = tri.ok
    if ok.sum() < config.min_points:
        deg = int((tri.status == lmk.DEGENERATE).sum())
        if deg >= (tri.status != lmk.OK).sum() / 2:
            raise InputError(f"frame {frame}: degenerate triangulation: {deg} of {M} landmarks' rays from "
                             f"{', '.join(with_face)} meet at less than {config.min_angle_deg:g} deg "
                             f"(widest {np.nanmax(tri.max_angle_deg):.2f} deg; cameras without baseline?)")
        raise InputError(f"frame {frame}: only {int(ok.sum())} of {M} landmarks agree within {config.tau_px:g} px "
                         f"in two or more of {', '.join(with_face)}; registration needs {config.min_points}")
    basis_all, K, E = _bases(template, config.fit_expressions)
    L = corr.vertex[ok]
    X0 = np.asarray(template.vertices, np.float64)[L]
    Y = tri.points[ok]
    s, R0, _ = umeyama(X0, Y)
    t0 = Y.mean(0) - R0 @ X0.mean(0)
    lam = np.r_[np.full(K, config.lambda_identity), np.full(E, config.lambda_expression)]
    lower = np.r_[np.full(K, -config.identity_bound), np.zeros(E)]
    upper = np.r_[np.full(K, config.identity_bound), np.ones(E)]
    normals = vertex_normals(np.asarray(template.vertices, np.float64), template.faces)[L]
    R, t, c, w = fit_pose_shape(X0, basis_all[:, L], Y, lam, lower, upper, R0, t0, rounds=config.rounds,
                                pose_steps=config.pose_steps, huber_mm=config.huber_mm, normals=normals,
                                tangent_weight=config.tangent_weight)
    shape = np.asarray(template.vertices, np.float64) + np.tensordot(c, basis_all, axes=1)
    verts = shape @ R.T + t
    res = np.full(M, np.nan)
    res[ok] = np.linalg.norm(verts[L] - Y, axis=1)
    wt = np.zeros(M)
    wt[ok] = w
    expr = c[K:] if E else np.zeros(0 if template.expression_deltas is None else len(template.expression_deltas))
    return Registration(R=R, t=t, identity=c[:K], expressions=expr, vertices=verts.astype(np.float32),
                        landmark_ids=corr.facemesh.copy(), landmark_vertices=corr.vertex.copy(),
                        points=tri.points, rms_px=tri.rms, n_views=tri.n_views, residual_mm=res, weight=wt,
                        cameras_with_face=with_face, procrustes_scale=s,
                        info={"triangulated": int(ok.sum()), "landmarks": M,
                              "residual_median_mm": float(np.nanmedian(res)),
                              "rms_median_px": float(np.nanmedian(tri.rms))})
