"""Does the mesh sit where the rig's cameras look?  The check the texture stage runs before
texturing, so that a unit or frame slip between the mesh and the rig fails with one line
naming its likely cause instead of a texture that no camera saw.

Shapes and units: vertices ``(V, 3)`` float world millimetres (the mesh sequence's frame);
cameras :class:`capture_pipeline.schemas.rig.RigCamera` (world-to-camera ``R``, ``t`` in
mm, ``K``, ``dist``, image size ``(W, H)`` px).  A vertex *projects into a view* when it
lies in front of the camera (``z_cam > 0``) and its distorted pixel falls inside
``[0, W) x [0, H)``; no occlusion test (a back-facing vertex counts), so a mesh that sits
where the rig looks has nearly every vertex inside two or more views, and spans a
visible part of at least one image (its *footprint*).

When too few do, the mesh is tried under the slips real data shows, and the one that
brings it inside the views is named: a unit factor (mm vs m, cm, inch: the whole mesh
multiplied about the world origin, which is what ``import_meshes.scale_to_mm`` does),
camera-to-world poses given as world-to-camera, and OpenGL camera axes (y up, z back).
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.schemas.rig import RigCamera

#: Unit factors tried on the mesh (multiplied into its vertices): the mesh in metres,
#: centimetres or inches read as mm, and the rig in those units with the mesh in mm.
UNIT_FACTORS = (1000.0, 100.0, 10.0, 25.4, 0.1, 0.01, 0.001, 1 / 25.4)
#: A mesh spanning this fraction of an image diagonal in its best view is fully
#: plausible as placed (candidates spanning less are scored down in proportion).
FULL_FOOTPRINT = 0.1
#: The vertices checked: every k-th, at most this many (deterministic).
MAX_POINTS = 20000
_GL = np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes -> OpenCV's


def views_per_vertex(P: np.ndarray, cams: list[RigCamera]) -> tuple[np.ndarray, np.ndarray, float]:
    """``(V, 3)`` world mm -> ``(V,)`` int32 number of views each vertex projects into,
    ``(V,)`` int32 number of cameras it lies in front of, and the mesh's footprint: the
    largest, over the views, diagonal of the box holding the 2nd..98th percentile of its
    pixels inside that view, as a fraction of the image diagonal (0 when none is inside)."""
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"views_per_vertex: vertices must have shape (V, 3), got {P.shape}")
    inside = np.zeros(len(P), np.int32)
    front = np.zeros(len(P), np.int32)
    foot = 0.0
    for c in cams:
        px, z = c.project(P)
        W, H = c.size
        with np.errstate(invalid="ignore"):
            ok = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
        inside += ok
        front += np.asarray(z > 0)
        if ok.sum() >= 2:
            lo, hi = np.percentile(px[ok].astype(np.float64), [2, 98], axis=0)
            foot = max(foot, float(np.hypot(*(hi - lo)) / np.hypot(W, H)))
    return inside, front, foot


def placement(P: np.ndarray, cams: list[RigCamera], min_views: int = 2) -> tuple[float, float]:
    """``(fraction, footprint)``: the share of the finite vertices ``(V, 3)`` that project
    into ``min_views`` or more views (all views when there are fewer) and the mesh's
    footprint (:func:`views_per_vertex`); ``(0, 0)`` when no vertex is finite."""
    P = np.asarray(P, dtype=np.float64)
    P = P[np.isfinite(P).all(axis=1)]
    if not len(P):
        return 0.0, 0.0
    inside, _, foot = views_per_vertex(P, cams)
    return float((inside >= min(min_views, len(cams))).mean()), foot


def _score(frac: float, foot: float) -> float:
    """How well a candidate places the mesh: the projected share, discounted when the
    mesh spans less than FULL_FOOTPRINT of an image diagonal in its best view (a mesh
    shrunk about the origin still projects, into a few pixels)."""
    return frac * min(1.0, foot / FULL_FOOTPRINT)


def _inverted(c: RigCamera) -> RigCamera:
    return RigCamera(c.id, c.K, c.dist, c.R.T, -c.R.T @ c.t, c.size, c.colour)


def _opengl(c: RigCamera) -> RigCamera:
    return RigCamera(c.id, c.K, c.dist, _GL @ c.R, _GL @ c.t, c.size, c.colour)


def diagnose(P: np.ndarray, cams: list[RigCamera]) -> tuple[str, float, float] | None:
    """The slip (a one-line cause and fix) that places the mesh best (:func:`_score`),
    with the fraction and footprint it gives; None when no candidate beats the mesh as
    given."""
    P = np.asarray(P, dtype=np.float64)
    P = P[np.isfinite(P).all(axis=1)]
    if not len(P):
        return None
    best: tuple = (None, *placement(P, cams))
    for s in UNIT_FACTORS:
        f = placement(P * s, cams)
        if _score(*f) > _score(*best[1:]):
            big = "larger" if s < 1 else "smaller"
            ratio = f"{1 / s:g}" if s < 1 else f"{s:g}"
            best = (f"the mesh lies {ratio}x outside the rig's scale ({big} than the rig): set "
                    f"import_meshes.scale_to_mm={s:g} (times its current value) or give the rig "
                    f"in the mesh's units", *f)
    for fix, why in ((_inverted, "the rig's poses look camera-to-world: rig.json's R, t must map world to "
                                 "camera (x_cam = R x_world + t)"),
                     (_opengl, "the rig's cameras look down -z (OpenGL / Blender axes): rig.json expects "
                               "OpenCV's (x right, y down, z forward)")):
        f = placement(P, [fix(c) for c in cams])
        if _score(*f) > _score(*best[1:]):
            best = (why, *f)
    return None if best[0] is None else best


def check_placement(P: np.ndarray, cams: list[RigCamera], min_fraction: float, frame: int,
                    min_footprint: float = 0.02) -> float:
    """Raise :class:`InputError` (one line: what was measured, the likely cause and its
    fix) when fewer than ``min_fraction`` of frame ``frame``'s vertices ``(V, 3)`` project
    into two or more views (the view, with one camera), or the mesh spans less than
    ``min_footprint`` of an image diagonal in every view; return the fraction."""
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"check_placement: vertices must have shape (V, 3), got {P.shape}")
    P = P[::max(1, -(-len(P) // MAX_POINTS))]
    frac, foot = placement(P, cams)
    if frac >= min_fraction and foot >= min_footprint:
        return frac
    need = "two views" if len(cams) > 1 else "the view"
    if frac < min_fraction:
        head = (f"meshes: frame {frame}: only {frac:.2%} of the mesh's vertices project into {need} "
                f"(expected >= {min_fraction:.0%}; texture.min_projected)")
    else:
        head = (f"meshes: frame {frame}: the mesh spans only {foot:.2%} of an image diagonal in its "
                f"best view (expected >= {min_footprint:.0%})")
    d = diagnose(P, cams)
    if d is not None and d[1] >= min_fraction and d[2] >= min_footprint:
        raise InputError(f"{head}: {d[0]} ({d[1]:.0%} of the vertices would project)")
    ok = P[np.isfinite(P).all(axis=1)]
    if not len(ok):
        raise InputError(f"{head}: its vertices are not finite")
    _, front, _ = views_per_vertex(ok, cams)
    centres = np.stack([c.center for c in cams])
    lo, hi = ok.min(axis=0), ok.max(axis=0)
    radius = float(np.median(np.linalg.norm(centres - centres.mean(axis=0), axis=1)))
    raise InputError(
        f"{head}: the mesh and the rig do not share a frame or units ({float((front > 0).mean()):.0%} of "
        f"the vertices in front of any camera; mesh centre {np.round((lo + hi) / 2).tolist()} mm, "
        f"{float(np.linalg.norm(hi - lo)):.0f} mm across; cameras {radius:.0f} mm from their centre "
        f"{np.round(centres.mean(axis=0)).tolist()})")
