"""Per-frame free-vertex refinement of the track stage (issue 12): the tracked vertices of
the template, started from the previous frame's mesh, moved so that their colours in every
view that sees them match the subject's reference appearance (frame 0's), under
scale-free, region-weighted regularisers against the previous frame.

**Energy** over the tracked vertices ``x_v`` (``T`` of them; the rest of the mesh, eyeballs
and the mouth socket, stays where the previous frame put it and only occludes):

    E(x) = sum_v p_v sum_c w_cv rho(|g_c * I_c(pi_c(x_v)) - a_v|)                  (data)
         + lambda_L / l^2 sum_v r_v |(L (x - (R x_prev + t)))_v|^2                  (rigidity)
         + lambda_E sum_(ij) r_ij ((|x_i - x_j| - l_ij) / l_ij)^2                    (isometry)
         + 1 / l^2 sum_v mu_v |x_v - m_v|^2                                          (prior)

- ``I_c`` the view's linear RGB image at the current pyramid level, sampled bilinearly at
  the vertex's projection ``pi_c`` (:func:`capture_pipeline.geometry.camera.pinhole_pixels`,
  the camera model's core, with its point Jacobian; a level-``k`` position is the capture
  pixel divided by ``2^k``, :mod:`capture_pipeline.imaging.pyramid`); vertex samples (the
  issue measured them as accurate as four samples per triangle at a quarter of the cost);
- ``a_v`` the reference appearance (:func:`reference_appearance`: frame 0's colours, the
  visibility-weighted mean over the views, sampled at the same pyramid level), so every
  frame is matched to frame 0, not to its predecessor: that is the drift control;
- ``g_c`` per-camera RGB gains, solved in closed form each iteration (weighted least
  squares ``g = sum w I a / sum w I^2`` per channel, from the previous iteration's
  samples), absorbing exposure and white-balance differences between views and frames;
- ``w_cv`` visibility weights, recomputed at the start of each pyramid level from the
  current mesh (:mod:`capture_pipeline.geometry.visibility`: z-buffer depth test, faded
  within ``edge_fade_px`` of silhouettes and depth discontinuities, times the cosine
  between the vertex normal and the line of sight above ``min_cos``);
- ``rho`` Huber's function ``n^2`` below ``huber`` and ``2 huber n - huber^2`` above
  (P. J. Huber, "Robust estimation of a location parameter", 1964), on the RGB residual's
  norm: shading changes and occlusion errors do not pull the mesh;
- ``L`` libigl's cotangent Laplacian of the tracked sub-mesh at the previous frame
  (:func:`capture_pipeline.geometry.mesh.cotmatrix`; dimensionless weights) acting on the
  displacement from the previous frame carried by the frame's rigid motion ``(R, t)`` (the
  least-squares rigid fit of the previous tracked vertices to the start after the rigid
  steps, :func:`stages.track.register.umeyama`): ``L`` of a rotated surface is not ``L``
  of the surface, so against the unmoved previous frame the term resisted every rotation
  (on a +-15 deg sway the head fell behind by 4 % of its rotation, 0.84 deg after 21 deg);
  ``l`` the mean edge length: the term penalises
  non-smooth motion (Laplacian / rigidity over the one-rings, O. Sorkine et al., "Laplacian
  surface editing", SGP 2004) and, being divided by ``l^2``, is the same for a mesh in mm
  or in m; the isometry term keeps edge lengths ``l_ij`` of the previous frame, relatively;
- ``m_v`` a model prediction of the frame and ``mu_v`` its weight per vertex
  (:func:`refine`'s ``prior`` and ``prior_weight``; the track stage predicts the lips and
  eyelids from the template's expressions, :func:`stages.track.run.model_prediction`):
  an absolute pull where the data term is weak, which the Laplacian (a pull on shape only)
  is not;
- ``p_v``, ``r_v`` region weights (:func:`region_weights`): rigidity strongest on the
  eyelids (seen by few views, where the issue's p99 came from), lighter on the lips (see
  :data:`RIGIDITY_REGIONS`), the inner mouth's data term down-weighted.

**Targets**: ``a_cv`` is camera ``c``'s own frame-0 colour of vertex ``v`` (the mean over
the views, mapped into the camera's colours, where that camera did not see it at frame 0):
one colour per vertex for all views left the cameras' colour responses and vignetting in
the residual and biased the fit (median error 0.39 mm instead of 0.14 on a speech frame).
With the previous frame's images (:func:`refine`'s ``previous_images``) the target is
``(1 - temporal_weight) a_cv + temporal_weight b_cv``, ``b_cv`` the vertex's colour in the
previous frame at the previous mesh: the appearance of frame 0 changes with pose and
expression (from the true mesh, matching frame 0 alone drifted 0.11 mm on a speech frame
late in the take, 0.05 mm on frame 2), the previous frame's does not, and frame 0's share
keeps the track anchored.

**Optimiser**: first ``rigid_iterations`` Gauss-Newton steps of one rigid motion of all
tracked vertices (the head's motion reaches the weakly textured skin at once), then
Gauss-Newton (Levenberg-damped) on all tracked vertices at once.  One
compiled kernel (:func:`_data_kernel`, parallel over vertices, each vertex's samples in
one iteration, so the result does not depend on the thread count) does the forward pass
(sample, residual, Huber weight, energy) and the backward pass (the analytic gradient
``2 w h r^T diag(g) dI/dq dq/dx``: bilinear image gradient times the projection's point
Jacobian) and the 3x3 Gauss-Newton block of every vertex; the regularisers add their own
(constant, sparse) terms and the step solves the coupled system by block-Jacobi
preconditioned conjugate gradients, each step clamped to ``max_step_px`` pixels of the
level.  Coarse to fine over the pyramid (``levels``, default levels 1 then 0: 1/8 then 1/4
of a 4096x3000 sensor from 1024x750 captures).  No Python loop runs over vertices, views
or pixels: only over levels and iterations.

Inputs: cameras as :class:`capture_pipeline.schemas.rig.RigCamera` (``id``, ``K``, ``dist``,
``R``, ``t``, ``size``), images ``(H, W, 3)`` float32 linear RGB at the cameras' size, one
per camera in the same order, vertices ``(V, 3)`` mm world of the whole template mesh,
``faces (F, 3)``, ``tracked (V,)`` bool.  A frame with fewer than ``min_cameras`` views
seeing at least ``min_view_fraction`` of the tracked vertices is an InputError naming the
frame and the cameras.  No random choices are made here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from capture_pipeline.errors import InputError
from capture_pipeline.geometry.camera import camera_center, pinhole_pixels, project32
from capture_pipeline.geometry.mesh import cotmatrix, vertex_normals
from capture_pipeline.geometry.visibility import camera_maps, point_visibility
from capture_pipeline.imaging.pyramid import lowpass_pyramid
from capture_pipeline.imaging.sampling import clampi, tap
from capture_pipeline.jit import njit, prange

#: Region -> rigidity multiplier (``r_v``); other regions 1.  The lips' is below 1: their
#: speech motion (up to 3 mm a frame, lip against lip) is not smooth against the skin
#: around them, and a stronger Laplacian held them at the previous frame (measured on the
#: seed-100 capture: lips' 95th percentile 1.34 mm with 1.0, 1.25 with 0.3).
RIGIDITY_REGIONS = (("eyelid_L", 2.0), ("eyelid_R", 2.0), ("lips", 0.5))
#: Region -> data-term multiplier (``p_v``); other regions 1.
PHOTOMETRIC_REGIONS = (("inner_mouth", 0.25),)


@dataclass(frozen=True)
class PhotometricConfig:
    """Refinement settings (the stage's config will carry them).

    ``levels``: ``(pyramid level, Gauss-Newton iterations)`` coarse to fine;
    ``rigid_iterations``: Gauss-Newton steps of one rigid motion of all tracked vertices
    (the data term only) before the free-vertex steps of the first level: the head's motion
    reaches the weakly textured skin, where the free steps alone would leave it behind (on
    a +-15 deg sway, 24 frames reaching 21 deg, the head's rotation relative to frame 0 fell
    behind by 0.44 deg on average with 2 steps, 0.105 deg with 8, 0.110 with 16; weighting
    the stable regions up in these steps made it 0.167 deg and the lips' motion worse);
    ``temporal_weight``: share of the previous frame's appearance in the target
    (:func:`refine`'s ``previous_images``);
    ``huber``: Huber threshold on the RGB residual's norm (linear RGB, 1 = white);
    ``rigidity``, ``isometry``: ``lambda_L``, ``lambda_E`` of the module docstring;
    ``damping``: Levenberg factor on the data term's diagonal blocks;
    ``max_step_px``: largest vertex step per iteration, pixels of the level;
    ``cg_iterations``: conjugate-gradient iterations per step;
    ``visibility_scale``: depth-buffer resolution relative to the images;
    ``edge_fade_px``, ``min_cos``: visibility weight fades (capture pixels; cosine);
    ``min_cameras``, ``min_view_fraction``: the bad-input rule; ``rigid_anchor``: the
    rigidity holds the motion against the previous frame moved by the frame's rigid motion
    (module docstring; False: the unmoved previous frame)."""

    levels: tuple[tuple[int, int], ...] = ((1, 24), (0, 4))
    rigid_iterations: int = 8
    temporal_weight: float = 0.8
    huber: float = 0.05
    rigidity: float = 1e-1
    isometry: float = 2e-2
    damping: float = 0.1
    max_step_px: float = 1.0
    cg_iterations: int = 40
    visibility_scale: float = 0.5
    edge_fade_px: float = 4.0
    min_cos: float = 0.15
    min_cameras: int = 3
    min_view_fraction: float = 0.05
    rigid_anchor: bool = True
    rigidity_regions: tuple[tuple[str, float], ...] = RIGIDITY_REGIONS
    photometric_regions: tuple[tuple[str, float], ...] = PHOTOMETRIC_REGIONS


# ---------------------------------------------------------------- compiled kernel


@njit(cache=True, inline="always")
def _bilinear_grad(img, lut, c, x, y, H, W):
    """Bilinear value ``(3,)`` and gradient ``d/dx, d/dy`` ``(3,)`` each, float64, of camera
    ``c``'s plane stack ``img (C, Hmax, Wmax, 3)`` at ``(x, y)``, border replicated at the
    camera's own ``(H, W)`` (:mod:`capture_pipeline.imaging.sampling`'s ``tap``, ``clampi``)."""
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    xi, yi = int(x0), int(y0)
    xa, xb = clampi(xi, W), clampi(xi + 1, W)
    ya, yb = clampi(yi, H), clampi(yi + 1, H)
    im = img[c]
    val = np.empty(3)
    gx = np.empty(3)
    gy = np.empty(3)
    for k in range(3):
        v00 = np.float64(tap(im, lut, ya, xa, k))
        v01 = np.float64(tap(im, lut, ya, xb, k))
        v10 = np.float64(tap(im, lut, yb, xa, k))
        v11 = np.float64(tap(im, lut, yb, xb, k))
        top = v00 + fx * (v01 - v00)
        bot = v10 + fx * (v11 - v10)
        val[k] = top + fy * (bot - top)
        gx[k] = (v01 - v00) * (1.0 - fy) + (v11 - v10) * fy
        gy[k] = bot - top
    return val, gx, gy


@njit(cache=True, parallel=True)
def _data_kernel(img, lut, sizes, offsets, cam, q, G, Rc, w, ref, pw, gains, huber,
                 colour, hub, energy, grad, hess):
    """Forward and backward pass of the data term, one vertex per iteration.

    Samples ``s`` of vertex ``v`` are ``offsets[v]:offsets[v + 1]``: camera ``cam[s]``,
    level pixel ``q[s]``, ``G[s] (2, 3)`` d(level pixel)/d(camera-frame point), weight
    ``w[s]`` (0 = skip), target colour ``ref[s]``; ``Rc (C, 3, 3)``.  Writes per sample the colour ``colour (N, 3)``
    and Huber weight ``hub (N,)``; per vertex the energy, gradient ``(3,)`` and 3x3
    Gauss-Newton block."""
    T = offsets.shape[0] - 1
    for v in prange(T):
        e = 0.0
        g0 = 0.0
        g1 = 0.0
        g2 = 0.0
        h = np.zeros((3, 3))
        for s in range(offsets[v], offsets[v + 1]):
            c = cam[s]
            ws = w[s] * pw[v]
            x = q[s, 0]
            y = q[s, 1]
            W = sizes[c, 0]
            H = sizes[c, 1]
            if not (ws > 0 and x >= 0 and y >= 0 and x <= W - 1 and y <= H - 1):
                hub[s] = 0.0
                colour[s, 0] = colour[s, 1] = colour[s, 2] = 0.0
                continue
            val, gx, gy = _bilinear_grad(img, lut, c, x, y, H, W)
            r0 = gains[c, 0] * val[0] - ref[s, 0]
            r1 = gains[c, 1] * val[1] - ref[s, 1]
            r2 = gains[c, 2] * val[2] - ref[s, 2]
            n = np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            if n <= huber:
                hw = 1.0
                e += ws * n * n
            else:
                hw = huber / n
                e += ws * (2.0 * huber * n - huber * huber)
            hub[s] = hw
            colour[s, 0] = val[0]
            colour[s, 1] = val[1]
            colour[s, 2] = val[2]
            # d(level pixel)/d(world point) = G R_c   (2 x 3)
            j00 = G[s, 0, 0] * Rc[c, 0, 0] + G[s, 0, 1] * Rc[c, 1, 0] + G[s, 0, 2] * Rc[c, 2, 0]
            j01 = G[s, 0, 0] * Rc[c, 0, 1] + G[s, 0, 1] * Rc[c, 1, 1] + G[s, 0, 2] * Rc[c, 2, 1]
            j02 = G[s, 0, 0] * Rc[c, 0, 2] + G[s, 0, 1] * Rc[c, 1, 2] + G[s, 0, 2] * Rc[c, 2, 2]
            j10 = G[s, 1, 0] * Rc[c, 0, 0] + G[s, 1, 1] * Rc[c, 1, 0] + G[s, 1, 2] * Rc[c, 2, 0]
            j11 = G[s, 1, 0] * Rc[c, 0, 1] + G[s, 1, 1] * Rc[c, 1, 1] + G[s, 1, 2] * Rc[c, 2, 1]
            j12 = G[s, 1, 0] * Rc[c, 0, 2] + G[s, 1, 1] * Rc[c, 1, 2] + G[s, 1, 2] * Rc[c, 2, 2]
            f = 2.0 * ws * hw
            rr = (r0, r1, r2)
            for k in range(3):
                gk = gains[c, k]
                # row k of M = diag(g) dI/dq J   (1 x 3)
                m0 = gk * (gx[k] * j00 + gy[k] * j10)
                m1 = gk * (gx[k] * j01 + gy[k] * j11)
                m2 = gk * (gx[k] * j02 + gy[k] * j12)
                fr = f * rr[k]
                g0 += fr * m0
                g1 += fr * m1
                g2 += fr * m2
                h[0, 0] += f * m0 * m0
                h[0, 1] += f * m0 * m1
                h[0, 2] += f * m0 * m2
                h[1, 1] += f * m1 * m1
                h[1, 2] += f * m1 * m2
                h[2, 2] += f * m2 * m2
        energy[v] = e
        grad[v, 0] = g0
        grad[v, 1] = g1
        grad[v, 2] = g2
        h[1, 0] = h[0, 1]
        h[2, 0] = h[0, 2]
        h[2, 1] = h[1, 2]
        for a in range(3):
            for b in range(3):
                hess[v, a, b] = h[a, b]


@njit(cache=True)
def _system_matvec(D, Hd, damp, Kp, Ki, Kx, Ep, Ee, Es, we, u, edges, out):
    """``out = (blockdiag(Hd) + diag(damp (T, 3)) + K (x) I3 + B^T diag(we) (u u^T) B) D`` on
    ``(T, 3)`` arrays, one vertex per iteration: ``K`` CSR ``(Kp, Ki, Kx)``, the vertex's
    edges CSR ``(Ep, Ee, Es)`` (edge id, sign +1 at its first vertex, -1 at its second)."""
    T = D.shape[0]
    for v in range(T):
        o0 = Hd[v, 0, 0] * D[v, 0] + Hd[v, 0, 1] * D[v, 1] + Hd[v, 0, 2] * D[v, 2] + damp[v, 0] * D[v, 0]
        o1 = Hd[v, 1, 0] * D[v, 0] + Hd[v, 1, 1] * D[v, 1] + Hd[v, 1, 2] * D[v, 2] + damp[v, 1] * D[v, 1]
        o2 = Hd[v, 2, 0] * D[v, 0] + Hd[v, 2, 1] * D[v, 1] + Hd[v, 2, 2] * D[v, 2] + damp[v, 2] * D[v, 2]
        for k in range(Kp[v], Kp[v + 1]):
            j = Ki[k]
            o0 += Kx[k] * D[j, 0]
            o1 += Kx[k] * D[j, 1]
            o2 += Kx[k] * D[j, 2]
        for k in range(Ep[v], Ep[v + 1]):
            e = Ee[k]
            a = edges[e, 0]
            b = edges[e, 1]
            sdot = we[e] * (u[e, 0] * (D[a, 0] - D[b, 0]) + u[e, 1] * (D[a, 1] - D[b, 1])
                            + u[e, 2] * (D[a, 2] - D[b, 2])) * Es[k]
            o0 += sdot * u[e, 0]
            o1 += sdot * u[e, 1]
            o2 += sdot * u[e, 2]
        out[v, 0] = o0
        out[v, 1] = o1
        out[v, 2] = o2


@njit(cache=True)
def _pcg_kernel(b, Minv, Hd, damp, Kp, Ki, Kx, Ep, Ee, Es, we, u, edges, iters, tol):
    """Block-Jacobi preconditioned conjugate gradients on ``(T, 3)`` arrays for the system
    of :func:`_system_matvec` (``Minv (T, 3, 3)`` the inverted diagonal blocks), from 0."""
    T = b.shape[0]
    x = np.zeros((T, 3))
    r = b.copy()
    z = np.empty((T, 3))
    Ap = np.empty((T, 3))
    for v in range(T):
        for a in range(3):
            z[v, a] = Minv[v, a, 0] * r[v, 0] + Minv[v, a, 1] * r[v, 1] + Minv[v, a, 2] * r[v, 2]
    p = z.copy()
    rz = np.sum(r * z)
    b2 = np.sum(b * b)
    for _ in range(iters):
        _system_matvec(p, Hd, damp, Kp, Ki, Kx, Ep, Ee, Es, we, u, edges, Ap)
        pAp = np.sum(p * Ap)
        alpha = rz / max(pAp, 1e-300)
        x += alpha * p
        r -= alpha * Ap
        if np.sum(r * r) <= tol * tol * b2:
            break
        for v in range(T):
            for a in range(3):
                z[v, a] = Minv[v, a, 0] * r[v, 0] + Minv[v, a, 1] * r[v, 1] + Minv[v, a, 2] * r[v, 2]
        rz_new = np.sum(r * z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x


# ---------------------------------------------------------------- inputs


def _check_inputs(images: Sequence[np.ndarray], cameras: Sequence, frame: int) -> None:
    if len(images) != len(cameras):
        raise InputError(f"frame {frame}: {len(images)} images for {len(cameras)} cameras")
    for img, cam in zip(images, cameras):
        W, H = cam.size
        if img.shape != (H, W, 3):
            raise InputError(f"camera {cam.id} frame {frame}: image has shape {img.shape}, expected ({H}, {W}, 3)")
        if img.dtype.kind != "f":
            raise InputError(f"camera {cam.id} frame {frame}: image dtype {img.dtype}, expected float linear RGB")


def image_stack(images: Sequence[np.ndarray], level: int) -> tuple[np.ndarray, np.ndarray]:
    """Pyramid level ``level`` of every view, ``(C, Hmax, Wmax, 3) float32`` (zero-padded
    where a view is smaller) and the views' level sizes ``(C, 2)`` int64 ``(W, H)``."""
    levels = [np.ascontiguousarray(lowpass_pyramid(np.asarray(im, np.float32), level)) for im in images]
    sizes = np.array([(im.shape[1], im.shape[0]) for im in levels], dtype=np.int64)
    if (sizes == sizes[0]).all():
        return np.stack(levels), sizes
    out = np.zeros((len(levels), sizes[:, 1].max(), sizes[:, 0].max(), 3), dtype=np.float32)
    for c, im in enumerate(levels):
        out[c, : im.shape[0], : im.shape[1]] = im
    return out, sizes


def region_weights(regions: np.ndarray, region_names: Sequence[str], tracked: np.ndarray,
                   config: PhotometricConfig = PhotometricConfig()) -> tuple[np.ndarray, np.ndarray]:
    """``(p, r)``: data-term and rigidity multipliers ``(T,)`` float64 of the tracked
    vertices from the template's region labels (``Template.regions``, ``region_names``)."""
    reg = np.asarray(regions)[np.asarray(tracked, bool)]
    names = list(region_names)

    def mult(pairs):
        m = np.ones(len(reg))
        for name, k in pairs:
            if name in names:
                m[reg == names.index(name)] = k
        return m

    return mult(config.photometric_regions), mult(config.rigidity_regions)


@dataclass(frozen=True)
class Samples:
    """The (vertex, camera) pairs of one level, sorted by vertex then camera."""

    offsets: np.ndarray   # (T + 1,) int64
    vert: np.ndarray      # (N,) int64 tracked-vertex index
    cam: np.ndarray       # (N,) int64
    w: np.ndarray         # (N,) float64 visibility weight
    seen: np.ndarray      # (C,) int64 tracked vertices each camera sees


def visibility_samples(full_vertices: np.ndarray, faces: np.ndarray, tracked: np.ndarray, cameras: Sequence,
                       config: PhotometricConfig = PhotometricConfig()) -> Samples:
    """Visibility weights of the tracked vertices in every camera from the whole mesh
    (module docstring), as a vertex-sorted sample list."""
    X = np.asarray(full_vertices, np.float64)
    tidx = np.flatnonzero(tracked)
    P = X[tidx]
    n = vertex_normals(X, faces)[tidx].astype(np.float64)
    T = len(tidx)
    verts, cams, ws, seen = [], [], [], []
    for c, cam in enumerate(cameras):
        maps = camera_maps(X, faces, cam, scale=config.visibility_scale)
        px, z = project32(P, cam.K, cam.dist, cam.R, cam.t, cam.size)
        vis, edge = point_visibility(maps, px, z)
        view = camera_center(cam.R, cam.t)[None] - P
        cos = np.einsum("ij,ij->i", n, view) / np.linalg.norm(view, axis=1)
        w = (vis * np.clip(edge / config.edge_fade_px, 0.0, 1.0)
             * np.clip((cos - config.min_cos) / (1.0 - config.min_cos), 0.0, 1.0))
        keep = np.flatnonzero(w > 0)
        verts.append(keep)
        cams.append(np.full(len(keep), c, np.int64))
        ws.append(w[keep])
        seen.append(len(keep))
    vert = np.concatenate(verts)
    cam = np.concatenate(cams)
    w = np.concatenate(ws)
    order = np.lexsort((cam, vert))
    vert, cam, w = vert[order], cam[order], w[order]
    offsets = np.zeros(T + 1, np.int64)
    np.cumsum(np.bincount(vert, minlength=T), out=offsets[1:])
    return Samples(offsets, vert, cam, w, np.array(seen, np.int64))


def check_views(samples: Samples, cameras: Sequence, n_tracked: int, frame: int,
                config: PhotometricConfig = PhotometricConfig()) -> None:
    """InputError when fewer than ``min_cameras`` cameras see ``min_view_fraction`` of the
    tracked vertices: one line naming the frame, the cameras that see the face and those
    that do not."""
    frac = samples.seen / max(1, n_tracked)
    ok = frac >= config.min_view_fraction
    if ok.sum() < config.min_cameras:
        seeing = [f"{cam.id} ({100 * f:.0f}%)" for cam, f, o in zip(cameras, frac, ok) if o]
        not_seeing = [cam.id for cam, o in zip(cameras, ok) if not o]
        raise InputError(
            f"frame {frame}: {int(ok.sum())} camera(s) see the face ({', '.join(seeing) or 'none'}), at least "
            f"{config.min_cameras} needed; not seeing it (< {100 * config.min_view_fraction:g}% of the tracked "
            f"vertices): {', '.join(not_seeing) or 'none'}")


# ---------------------------------------------------------------- projection of the samples


class _Projector:
    """World points of the samples -> level pixels and d(level pixel)/d(camera point),
    through :func:`capture_pipeline.geometry.camera.pinhole_pixels` (elementwise over all
    samples at once, each with its camera's intrinsics)."""

    def __init__(self, cameras: Sequence, cam: np.ndarray, level: int):
        for c in cameras:
            if c.K[0, 1] != 0:
                raise InputError(f"camera {c.id}: K has skew; the photometric refinement assumes none")
        intr = np.array([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2],
                          *np.pad(np.asarray(c.dist, np.float64).ravel()[:5], (0, max(0, 5 - len(c.dist))))]
                         for c in cameras])
        self.intr = tuple(intr[cam, k] for k in range(9))
        self.R = np.stack([np.asarray(c.R, np.float64) for c in cameras])
        self.t = np.stack([np.asarray(c.t, np.float64) for c in cameras])
        self.cam = cam
        self.s = 0.5 ** level

    def __call__(self, Xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = self.R[self.cam]
        Xc = np.einsum("nij,nj->ni", R, Xs) + self.t[self.cam]
        with np.errstate(divide="ignore", invalid="ignore"):
            iz = np.where(Xc[:, 2] > 0, 1.0 / Xc[:, 2], np.nan)
        u, v, _, G = pinhole_pixels(Xc[:, 0] * iz, Xc[:, 1] * iz, self.intr, iz)
        q = np.stack([u, v], axis=1) * self.s
        Gm = np.empty((len(Xs), 2, 3))
        for i in range(2):
            for k in range(3):
                Gm[:, i, k] = G[i][k]
        Gm *= self.s
        q = np.nan_to_num(q, nan=-1.0)
        return np.ascontiguousarray(q), np.nan_to_num(Gm)


# ---------------------------------------------------------------- reference appearance


def sample_colours(images: Sequence[np.ndarray], cameras: Sequence, vertices: np.ndarray, samples: Samples,
                   level: int) -> np.ndarray:
    """Colours ``(N, 3)`` of the tracked vertices ``vertices (T, 3)`` at ``samples``' pairs,
    at pyramid level ``level`` (0 where a sample falls off its image)."""
    stack, sizes = image_stack(images, level)
    return _sample_stack(stack, sizes, cameras, vertices, samples, level)


def _sample_stack(stack, sizes, cameras, vertices, samples, level):
    proj = _Projector(cameras, samples.cam, level)
    q, G = proj(np.asarray(vertices, np.float64)[samples.vert])
    T = len(samples.offsets) - 1
    N = len(samples.vert)
    colour = np.zeros((N, 3))
    hub = np.zeros(N)
    _data_kernel(stack, _LUT, sizes, samples.offsets, samples.cam, q, G, proj.R, samples.w, np.zeros((N, 3)),
                 np.ones(T), np.ones((len(cameras), 3)), 1e9, colour, hub, np.zeros(T), np.zeros((T, 3)),
                 np.zeros((T, 3, 3)))
    colour[hub == 0] = 0.0
    return colour


@dataclass(frozen=True)
class Reference:
    """Reference appearance of the tracked vertices at pyramid ``levels (L,)``:
    ``view (L, C, T, 3)`` each camera's own colour of each vertex (linear RGB, 0 where the
    camera did not see it: ``seen (C, T)``), ``mean (L, T, 3)`` the visibility-weighted
    mean over the views, and ``maps (L, C, 3, 3)`` each camera's least-squares colour map
    from the mean to its own colours (``view ~ mean @ maps[c]``) for the pairs the
    reference frame did not see."""

    levels: tuple[int, ...]
    view: np.ndarray
    seen: np.ndarray
    mean: np.ndarray
    maps: np.ndarray

    def per_sample(self, level: int, samples: Samples) -> np.ndarray:
        """Target colour ``(N, 3)`` of every (vertex, camera) sample at ``level``: the
        camera's own reference colour where it saw the vertex, else the mean mapped into
        the camera's colours."""
        if level not in self.levels:
            raise ValueError(f"reference: no level {level}; has {list(self.levels)}")
        li = self.levels.index(level)
        own = self.view[li, samples.cam, samples.vert]
        mapped = np.einsum("nj,njk->nk", self.mean[li, samples.vert], self.maps[li, samples.cam])
        return np.where(self.seen[samples.cam, samples.vert][:, None], own, mapped)


def reference_appearance(images: Sequence[np.ndarray], cameras: Sequence, vertices: np.ndarray, faces: np.ndarray,
                         tracked: np.ndarray, frame: int = 0, config: PhotometricConfig = PhotometricConfig()
                         ) -> Reference:
    """The subject's appearance at frame ``frame`` (0 in the stage) from the frame's images
    and mesh ``vertices (V, 3)``, at each pyramid level of ``config.levels``
    (:class:`Reference`).  Matching each view against its own frame-0 colours cancels the
    cameras' colour responses, vignetting and view-dependent shading, which a single
    colour per vertex would leave in the residual (biasing the fit); the mean is the
    fallback for views that did not see a vertex at frame 0."""
    _check_inputs(images, cameras, frame)
    tracked = np.asarray(tracked, bool)
    samples = visibility_samples(vertices, faces, tracked, cameras, config)
    check_views(samples, cameras, int(tracked.sum()), frame, config)
    P = np.asarray(vertices, np.float64)[tracked]
    T, C = len(P), len(cameras)
    levels = tuple(sorted({lv for lv, _ in config.levels}))
    views, means, maps = [], [], []
    seen = np.zeros((C, T), bool)
    for lv in levels:
        col = sample_colours(images, cameras, P, samples, lv)
        ok = col.any(axis=1)
        seen[samples.cam[ok], samples.vert[ok]] = True
        view = np.zeros((C, T, 3), np.float64)
        view[samples.cam[ok], samples.vert[ok]] = col[ok]
        w = samples.w * ok
        acc = np.stack([np.bincount(samples.vert, weights=w * col[:, k], minlength=T) for k in range(3)], axis=1)
        den = np.bincount(samples.vert, weights=w, minlength=T)
        mean = np.where(den[:, None] > 0, acc / np.maximum(den, 1e-12)[:, None], 0.0)
        M = np.tile(np.eye(3), (C, 1, 1))
        for c in range(C):
            sel = ok & (samples.cam == c)
            if sel.sum() >= 10:
                M[c] = np.linalg.lstsq(mean[samples.vert[sel]], col[sel], rcond=None)[0]
        views.append(view)
        means.append(mean)
        maps.append(M)
    return Reference(levels, np.stack(views), seen, np.stack(means), np.stack(maps))


# ---------------------------------------------------------------- regularisers


@dataclass(frozen=True)
class Regulariser:
    """Rigidity and isometry of the tracked sub-mesh against the previous frame."""

    prev: np.ndarray       # (T, 3) previous frame's tracked vertices
    K: sp.csr_matrix       # (T, T) Hessian of the rigidity term, per coordinate
    edges: np.ndarray      # (E, 2) tracked-vertex indices
    rest: np.ndarray       # (E,) previous edge lengths
    we: np.ndarray         # (E,) 2 lambda_E r_e / l_e^2
    B: sp.csr_matrix       # (E, T) incidence: +1 at i, -1 at j
    Bt: sp.csr_matrix      # (T, E) its transpose, CSR (each vertex's edges)

    @staticmethod
    def build(full_prev: np.ndarray, faces: np.ndarray, tracked: np.ndarray, rigidity_weight: np.ndarray,
              config: PhotometricConfig = PhotometricConfig()) -> Regulariser:
        tracked = np.asarray(tracked, bool)
        remap = np.full(len(tracked), -1, np.int64)
        remap[tracked] = np.arange(tracked.sum())
        f = remap[np.asarray(faces, np.int64)]
        f = f[(f >= 0).all(axis=1)]
        prev = np.asarray(full_prev, np.float64)[tracked]
        T = len(prev)
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e = np.unique(np.sort(e, axis=1), axis=0)
        rest = np.linalg.norm(prev[e[:, 0]] - prev[e[:, 1]], axis=1)
        ell = float(rest.mean())
        L = cotmatrix(prev, f).tocsr()
        if L.shape[0] < T:
            L = sp.block_diag([L, sp.csr_matrix((T - L.shape[0], T - L.shape[0]))]).tocsr()
        r = np.asarray(rigidity_weight, np.float64)
        K = (L.T @ sp.diags(r) @ L) * (2.0 * config.rigidity / ell ** 2)
        re = 0.5 * (r[e[:, 0]] + r[e[:, 1]])
        we = 2.0 * config.isometry * re / np.maximum(rest, 1e-12) ** 2
        ne = len(e)
        B = sp.csr_matrix((np.r_[np.ones(ne), -np.ones(ne)], (np.r_[np.arange(ne), np.arange(ne)],
                                                             np.r_[e[:, 0], e[:, 1]])), shape=(ne, T))
        K = K.tocsr()
        K.sort_indices()
        Bt = B.T.tocsr()
        Bt.sort_indices()
        for m in (K, Bt):  # index arrays once as int64 (the compiled matvec's types)
            m.indptr = m.indptr.astype(np.int64)
            m.indices = m.indices.astype(np.int64)
        return Regulariser(prev, K, e, rest, we, B, Bt)

    def evaluate(self, X: np.ndarray):
        """Energy, gradient ``(T, 3)``, the edges' unit directions ``(E, 3)`` (for the
        Gauss-Newton blocks) at ``X (T, 3)``."""
        d = X - self.prev
        Kd = self.K @ d
        e_lap = 0.5 * float(np.sum(d * Kd))
        diff = self.B @ X
        length = np.linalg.norm(diff, axis=1)
        u = diff / np.maximum(length, 1e-12)[:, None]
        res = length - self.rest                        # we = 2 lambda r / l^2: E = we/2 res^2
        e_iso = 0.5 * float(np.sum(self.we * res * res))
        g = Kd + self.B.T @ ((self.we * res)[:, None] * u)
        return e_lap + e_iso, g, u

    def matvec(self, D: np.ndarray, u: np.ndarray, Hd: np.ndarray | None = None, damp: np.ndarray | None = None,
               out: np.ndarray | None = None) -> np.ndarray:
        """Gauss-Newton Hessian of the regularisers, plus ``blockdiag(Hd) + diag(damp)``
        when given, times ``D (T, 3)`` (compiled: :func:`_system_matvec`)."""
        T = len(D)
        Hd = np.zeros((T, 3, 3)) if Hd is None else Hd
        damp = np.zeros((T, 3)) if damp is None else damp
        out = np.empty((T, 3)) if out is None else out
        _system_matvec(np.ascontiguousarray(D), Hd, damp, self.K.indptr, self.K.indices, self.K.data,
                       self.Bt.indptr, self.Bt.indices, self.Bt.data, self.we, np.ascontiguousarray(u),
                       self.edges, out)
        return out

    def solve(self, b: np.ndarray, u: np.ndarray, Hd: np.ndarray, damp: np.ndarray, Minv: np.ndarray,
              iters: int, tol: float = 1e-4) -> np.ndarray:
        """``(blockdiag(Hd) + diag(damp) + regularisers' Gauss-Newton Hessian)^-1 b`` by
        :func:`_pcg_kernel`."""
        return _pcg_kernel(np.ascontiguousarray(b), np.ascontiguousarray(Minv), np.ascontiguousarray(Hd),
                           np.ascontiguousarray(damp), self.K.indptr, self.K.indices, self.K.data, self.Bt.indptr,
                           self.Bt.indices, self.Bt.data, self.we, np.ascontiguousarray(u), self.edges, int(iters),
                           float(tol))

    def diag_blocks(self, u: np.ndarray) -> np.ndarray:
        """``(T, 3, 3)`` diagonal blocks of the Gauss-Newton Hessian."""
        T = len(self.prev)
        out = np.zeros((T, 3, 3))
        out[:, np.arange(3), np.arange(3)] = self.K.diagonal()[:, None]
        uu = self.we[:, None, None] * u[:, :, None] * u[:, None, :]
        for k in range(2):
            idx = self.edges[:, k]
            flat = np.stack([np.bincount(idx, weights=uu[:, a, b], minlength=T) for a in range(3) for b in range(3)],
                            axis=1)
            out += flat.reshape(T, 3, 3)
        return out


# ---------------------------------------------------------------- the objective


class Objective:
    """Energy, gradient and Gauss-Newton blocks of one level at fixed visibility and
    gains (what :func:`refine` iterates, what the gradient check differentiates)."""

    def __init__(self, stack, sizes, cameras, samples: Samples, level: int, ref: np.ndarray, pw: np.ndarray,
                 reg: Regulariser, huber: float):
        """``ref (N, 3)``: the samples' target colours (:meth:`Reference.per_sample`)."""
        self.stack, self.sizes, self.samples, self.ref, self.pw, self.reg = stack, sizes, samples, ref, pw, reg
        self.huber = float(huber)
        self.proj = _Projector(cameras, samples.cam, level)
        self.gains = np.ones((len(cameras), 3))
        self._target = ref
        N = len(samples.vert)
        T = len(pw)
        self.colour = np.zeros((N, 3))
        self.hub = np.zeros(N)
        self.energy_v = np.zeros(T)
        self.grad_v = np.zeros((T, 3))
        self.hess_v = np.zeros((T, 3, 3))

    def data(self, X: np.ndarray) -> float:
        q, G = self.proj(X[self.samples.vert])
        _data_kernel(self.stack, _LUT, self.sizes, self.samples.offsets, self.samples.cam, q, G, self.proj.R,
                     self.samples.w, self._target, self.pw, self.gains, self.huber, self.colour, self.hub,
                     self.energy_v, self.grad_v, self.hess_v)
        return float(self.energy_v.sum())

    def __call__(self, X: np.ndarray) -> tuple[float, np.ndarray]:
        """Total energy and gradient ``(T, 3)`` at ``X (T, 3)``."""
        ed = self.data(X)
        er, gr, self._u = self.reg.evaluate(X)
        return ed + er, self.grad_v + gr

    def solve_gains(self) -> None:
        """Closed-form per-camera gains from the last pass's samples (Huber-weighted)."""
        s = self.samples
        w = s.w * self.hub * self.pw[s.vert]
        a = self._target
        C = len(self.gains)
        for k in range(3):
            num = np.bincount(s.cam, weights=w * self.colour[:, k] * a[:, k], minlength=C)
            den = np.bincount(s.cam, weights=w * self.colour[:, k] ** 2, minlength=C)
            self.gains[:, k] = np.where(den > 0, num / np.maximum(den, 1e-30), 1.0)


_LUT = np.zeros(1, np.float32)


def _rigid_step(X: np.ndarray, g: np.ndarray, H: np.ndarray, damping: float) -> np.ndarray:
    """One damped Gauss-Newton step of a rigid motion ``x -> R(w) (x - c) + c + tau`` of all
    of ``X (T, 3)`` from the data term's per-vertex gradient ``g`` and blocks ``H``:
    ``dx_v = [-(x_v - c)]_x w + tau``."""
    from capture_pipeline.geometry.rotation import rotmats

    c = X.mean(axis=0)
    p = X - c
    A = np.zeros((len(X), 3, 6))
    A[:, 0, 1], A[:, 0, 2] = p[:, 2], -p[:, 1]
    A[:, 1, 0], A[:, 1, 2] = -p[:, 2], p[:, 0]
    A[:, 2, 0], A[:, 2, 1] = p[:, 1], -p[:, 0]
    A[:, :, 3:] = np.eye(3)
    g6 = np.einsum("nki,nk->i", A, g)
    H6 = np.einsum("nki,nkl,nlj->ij", A, H, A)
    H6[np.arange(6), np.arange(6)] *= 1.0 + damping
    H6[np.arange(6), np.arange(6)] += 1e-12
    d = -np.linalg.solve(H6, g6)
    R = rotmats(d[None, :3])[0][0]
    return p @ R.T + c + d[3:]


@dataclass(frozen=True)
class RefineResult:
    """``vertices (V, 3)`` mm (untracked ones copied from the start), the last level's
    ``gains (C, 3)``, the data energy per unit visibility weight at the start (first
    level) and the end (last level), the Gauss-Newton iterations run (rigid steps not
    counted) and the total energy before each; ``view_fraction (C,)`` the share of the
    tracked vertices each camera saw at the last level (the views the frame chose)."""

    vertices: np.ndarray
    gains: np.ndarray
    residual_start: float
    residual_end: float
    iterations: int
    history: tuple[float, ...]
    view_fraction: np.ndarray | None = None


def refine(start: np.ndarray, reference: Reference, images: Sequence[np.ndarray], cameras: Sequence,
           faces: np.ndarray, tracked: np.ndarray, weights: tuple[np.ndarray, np.ndarray] | None = None,
           frame: int = 0, config: PhotometricConfig = PhotometricConfig(), callback=None,
           previous: np.ndarray | None = None, previous_images: Sequence[np.ndarray] | None = None,
           anchor: np.ndarray | None = None, prior: np.ndarray | None = None,
           prior_weight=0.0) -> RefineResult:
    """Refine the tracked vertices of frame ``frame`` from ``start (V, 3)`` (the previous
    frame's mesh) against ``reference`` in ``images`` (module docstring).  ``weights``:
    :func:`region_weights` ``(p, r)``; all ones when None.  ``previous (V, 3)``: the
    previous frame's mesh the regularisers hold the motion against, when ``start`` is
    another guess (:func:`stages.track.flow.flow_displacements` added to it); ``start``
    itself when None.  ``previous_images``: the previous frame's views; when given, each
    sample's target is ``(1 - temporal_weight)`` x its frame-0 reference plus
    ``temporal_weight`` x its colour in the previous frame at the previous mesh (the
    squared residuals to both, summed: frame 0 anchors against drift, the previous frame's
    appearance, nearer in pose and expression, removes most of the reference's bias).
    ``callback(level, iteration, energy, X (T, 3))`` after each step (iteration 0: the
    rigid steps; QA, tests).  ``anchor (V, 3)``: the mesh the regularisers hold the motion
    against instead of ``previous`` (the track stage passes the previous mesh with the
    blink-initialised eyelids, so the rigidity does not pull the lids back).  ``prior (V,
    3)`` and ``prior_weight`` (a scalar or ``(T,)`` per tracked vertex): the prior term of
    the module docstring (none when ``prior`` is None)."""
    _check_inputs(images, cameras, frame)
    if previous_images is not None:
        _check_inputs(previous_images, cameras, frame - 1)
    tracked = np.asarray(tracked, bool)
    full = np.asarray(start, np.float64).copy()
    T = int(tracked.sum())
    pw, rw = weights if weights is not None else (np.ones(T), np.ones(T))
    base = anchor if anchor is not None else (full if previous is None else previous)
    reg = Regulariser.build(base, faces, tracked, rw, config)
    reg_ell2 = float(np.mean(reg.rest)) ** 2
    P_t = None if prior is None else np.asarray(prior, np.float64)[tracked]
    X = full[tracked].copy()
    history = []
    it = 0
    res0 = res1 = float("nan")
    for li, (level, n_iter) in enumerate(config.levels):
        full[tracked] = X
        samples = visibility_samples(full, faces, tracked, cameras, config)
        if li == 0:
            check_views(samples, cameras, T, frame, config)
        stack, sizes = image_stack(images, level)
        target = reference.per_sample(level, samples)
        if previous_images is not None and config.temporal_weight > 0:
            pstack, psizes = image_stack(previous_images, level)
            prev_t = np.asarray(start if previous is None else previous, np.float64)[tracked]
            a_prev = _sample_stack(pstack, psizes, cameras, prev_t, samples, level)
            ok = a_prev.any(axis=1)[:, None]
            b = config.temporal_weight
            target = np.where(ok, (1.0 - b) * target + b * a_prev, target)
        obj = Objective(stack, sizes, cameras, samples, level, target, pw, reg, config.huber)
        wsum = max(float(np.sum(samples.w * pw[samples.vert])), 1e-12)
        e_first = obj.data(X)
        if li == 0:
            res0 = e_first / wsum
        obj.solve_gains()
        # step limit: max_step_px level pixels in mm, from the projection's scale per vertex
        _, G = obj.proj(X[samples.vert])
        pxmm = np.sqrt(np.einsum("nij,nij->n", G, G) / 2.0)
        scale = np.bincount(samples.vert, weights=pxmm * samples.w, minlength=T) / np.maximum(
            np.bincount(samples.vert, weights=samples.w, minlength=T), 1e-12)
        max_step = config.max_step_px / np.where(scale > 0, scale, np.median(scale[scale > 0]))
        if li == 0:
            for _ in range(config.rigid_iterations):
                obj.data(X)
                X = _rigid_step(X, obj.grad_v, obj.hess_v, config.damping)
                obj.solve_gains()
                if callback is not None:
                    callback(level, 0, float(obj.energy_v.sum()), X)
            if config.rigid_anchor:
                from stages.track.register import umeyama

                _, Rk, tk = umeyama(reg.prev, X, with_scale=False)
                reg = dataclasses.replace(reg, prev=reg.prev @ Rk.T + tk)
                obj.reg = reg
        for _ in range(n_iter):
            E, g = obj(X)
            history.append(E)
            Hd = obj.hess_v
            u = obj._u
            damp = config.damping * Hd[:, np.arange(3), np.arange(3)]
            if prior is not None:
                mu = 2.0 * np.broadcast_to(np.asarray(prior_weight, np.float64), (len(X),)) / reg_ell2
                g = g + mu[:, None] * (X - P_t)
                Hd = Hd.copy()
                Hd[:, np.arange(3), np.arange(3)] += mu[:, None]
            blocks = Hd + reg.diag_blocks(u)
            blocks[:, np.arange(3), np.arange(3)] += damp + 1e-9
            Minv = np.linalg.inv(blocks)

            step = reg.solve(-g, u, Hd, damp, Minv, config.cg_iterations)
            n = np.linalg.norm(step, axis=1)
            step *= np.minimum(1.0, max_step / np.maximum(n, 1e-30))[:, None]
            X = X + step
            obj.solve_gains()
            it += 1
            if callback is not None:
                callback(level, it, E, X)
        res1 = obj.data(X) / wsum
        last_gains = obj.gains.copy()
        seen = samples.seen / max(T, 1)
    full[tracked] = X
    return RefineResult(full, last_gains, res0, res1, it, tuple(history), seen)
