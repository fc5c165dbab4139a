"""Compiled per-view pass over texels (numba): projection, depth test and view weight.

For one camera and the geometry grid's texels ``P (N, 3)`` float32 mm (world) with unit
normals ``Nrm (N, 3)``, :func:`view_pass` evaluates in one loop what
:func:`capture_pipeline.geometry.camera.project32`, :func:`capture_pipeline.geometry.visibility.point_visibility`
and :func:`tests.stages.texture.test_kernels.view_weight` compute with numpy (same formulas, float32,
the tests hold them equal): the cosine to the camera, the distorted pixel (NaN beyond
twice the image's half diagonal), the depth test against the camera's z-buffer at the
nearest buffer pixel with a relative epsilon, the edge distance, and

``w = cos^(k+1) * ((f / z) / ref)^(2 p) * smoothstep(edge / fade)``, 0 unless visible and
``cos > cos_limit``; ``trust += cos * smoothstep(edge / fade)`` where ``w > 0``.

Every texel is written by one iteration: results do not depend on the thread count.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.geometry.camera import distort_xy_jit
from capture_pipeline.imaging.ramp import smoothstep1
from capture_pipeline.jit import njit, prange


@njit(cache=True, inline="always")
def _pow(x, p):
    # small integer exponents (the defaults) by multiplication: powf is ~20 ns
    if p == np.float32(0):
        return np.float32(1)
    if p == np.float32(1):
        return x
    if p == np.float32(2):
        return x * x
    if p == np.float32(3):
        return x * x * x
    if p == np.float32(4):
        return (x * x) * (x * x)
    return x ** p


@njit(cache=True, parallel=True)
def _view_pass(P, Nrm, texel, C, Rm, t, K, dist, r2_max, depth, edge, scale, eps_rel, cos_limit,
               cos_power, fp2, ref, fade, focal, w_out, px_out, trust):
    n = P.shape[0]
    h, w = depth.shape
    one = np.float32(1)
    half = np.float32(0.5)
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    # one geometry texel per iteration: cosine to the camera centre C, world -> camera (Rm, t),
    # pinhole + distortion to pixels, depth test at the nearest z-buffer pixel, weight
    for j in prange(n):
        i = texel[j]
        X, Y, Z = P[j, 0], P[j, 1], P[j, 2]
        dx, dy, dz = C[0] - X, C[1] - Y, C[2] - Z
        cos = (Nrm[j, 0] * dx + Nrm[j, 1] * dy + Nrm[j, 2] * dz) / np.sqrt(dx * dx + dy * dy + dz * dz)
        if not cos > cos_limit:
            continue
        xc = Rm[0, 0] * X + Rm[0, 1] * Y + Rm[0, 2] * Z + t[0]
        yc = Rm[1, 0] * X + Rm[1, 1] * Y + Rm[1, 2] * Z + t[1]
        z = Rm[2, 0] * X + Rm[2, 1] * Y + Rm[2, 2] * Z + t[2]
        if not z > 0:
            px_out[i, 0] = np.float32(-1e6)
            px_out[i, 1] = np.float32(-1e6)
            continue
        iz = one / z
        x = xc * iz
        y = yc * iz
        r2 = x * x + y * y
        if not r2 <= r2_max:
            px_out[i, 0] = np.float32(-1e6)
            px_out[i, 1] = np.float32(-1e6)
            continue
        xd, yd, _, _ = distort_xy_jit(x, y, k1, k2, p1, p2, k3, one)
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        px_out[i, 0] = u
        px_out[i, 1] = v
        qx = np.rint((u + half) * scale - half)
        qy = np.rint((v + half) * scale - half)
        if not (qx >= 0 and qx < w and qy >= 0 and qy < h):
            continue
        xi, yi = int(qx), int(qy)
        if not z <= depth[yi, xi] * (one + eps_rel):
            continue
        ed = edge[yi, xi]
        c = min(max(cos, np.float32(0)), one)
        s = (focal / z) / ref
        fade_w = smoothstep1(ed / fade)
        wt = _pow(c, cos_power + one) * _pow(s, fp2) * fade_w
        w_out[i] = wt
        if wt > 0:
            trust[i] += c * fade_w


def view_pass(P: np.ndarray, Nrm: np.ndarray, texel: np.ndarray, cam, maps, *, eps_rel: float,
              cos_limit: float, cos_power: float, footprint_power: float, ref_scale: float,
              fade_px: float, w_out: np.ndarray, px_out: np.ndarray, trust: np.ndarray) -> None:
    """For texels ``P (N, 3)``, ``Nrm (N, 3)`` at flat grid positions ``texel (N,)``, write
    ``w_out[texel]`` (``(M,)`` weight, 0 = unseen), ``px_out[texel]`` (``(M, 2)``
    full-resolution pixel, -1e6 where the point does not project) and add to
    ``trust[texel]`` for one camera ``cam`` (:class:`capture_pipeline.schemas.rig.RigCamera`)
    with its :class:`capture_pipeline.geometry.visibility.CameraMaps` ``maps``.  Texels that face
    away (cos <= cos_limit) are left untouched."""
    N = P.shape[0]
    M = w_out.shape[0]
    if P.shape != (N, 3) or Nrm.shape != (N, 3) or texel.shape != (N,) or w_out.shape != (M,) \
            or px_out.shape != (M, 2) or trust.shape != (M,):
        raise ValueError(f"view_pass: P {P.shape}, Nrm {Nrm.shape}, texel {texel.shape}, w_out "
                         f"{w_out.shape}, px_out {px_out.shape}, trust {trust.shape} must be "
                         "(N, 3), (N, 3), (N,), (M,), (M, 2), (M,)")
    f32 = np.float32
    W, H = cam.size
    r2_max = f32((W / cam.K[0, 0]) ** 2 + (H / cam.K[1, 1]) ** 2)
    _view_pass(np.ascontiguousarray(P, f32), np.ascontiguousarray(Nrm, f32),
               np.ascontiguousarray(texel, np.int32), cam.center.astype(f32), cam.R.astype(f32),
               cam.t.astype(f32), cam.K.astype(f32),
               np.asarray(cam.dist, f32), r2_max, maps.depth, maps.edge_dist, f32(maps.scale),
               f32(eps_rel), f32(cos_limit), f32(cos_power), f32(2.0 * footprint_power),
               f32(ref_scale), f32(max(fade_px, 1e-6)), f32(cam.focal), w_out, px_out, trust)


@njit(cache=True, parallel=True)
def _top_views(W, K, topi, topw, count, wsum):
    # per texel the K largest of W[:, i] (> 0), best first, ties to the lower view
    V, n = W.shape
    for i in prange(n):
        for k in range(K):
            topi[k, i] = -1
            topw[k, i] = 0
        c = 0
        s = np.float32(0)
        for v in range(V):
            w = W[v, i]
            if not w > 0:
                continue
            c += 1
            s += w
            k = min(c, K) - 1
            if c > K and not w > topw[K - 1, i]:
                continue
            while k > 0 and w > topw[k - 1, i]:
                topi[k, i] = topi[k - 1, i]
                topw[k, i] = topw[k - 1, i]
                k -= 1
            topi[k, i] = v
            topw[k, i] = w
        count[i] = min(c, 255)
        wsum[i] = s


def top_views(W: np.ndarray, k: int):
    """``W (V, N)`` float32 weights -> ``topi (k, N) int16`` (the ``k`` largest positive
    weights' views, best first, ties to the lower view, -1 past the last), their weights
    ``(k, N)``, the view count ``(N,) uint8`` (> 0 weights) and the weight sum ``(N,)``."""
    V, n = W.shape
    topi = np.empty((k, n), np.int16)
    topw = np.empty((k, n), np.float32)
    count = np.empty(n, np.uint8)
    wsum = np.empty(n, np.float32)
    _top_views(np.ascontiguousarray(W, np.float32), k, topi, topw, count, wsum)
    return topi, topw, count, wsum


@njit(cache=True, inline="always")
def _common(colour, S, v, i, ch):
    # channel ch of view v's sample at texel i in the common space: M_v[ch] . [s; 1]
    return (colour[v, ch, 0] * S[v, i, 0] + colour[v, ch, 1] * S[v, i, 1]
            + colour[v, ch, 2] * S[v, i, 2] + colour[v, ch, 3])


@njit(cache=True, parallel=True)
def _reject_outliers(W, S, colour, tau, floor, num, den, kept):
    # per texel: the seeing views' low-band colours c_v = M_v [s_v; 1]; their weighted
    # medoid m (the view minimising sum_u w_u |c_u - c_v|_1); each view's weight times
    # 1 - smoothstep((d - tau) / tau), d = |c_v - m|_1 / (|m|_1 + 3 floor)
    V, n = W.shape
    one = np.float32(1)
    for i in prange(n):
        seen = np.empty(V, np.int32)
        c = np.empty((V, 3), np.float32)
        cnt = 0
        for v in range(V):
            if W[v, i] > 0:
                seen[cnt] = v
                for ch in range(3):
                    c[cnt, ch] = _common(colour, S, v, i, ch)
                cnt += 1
        kept[i] = cnt
        if cnt < 3:
            continue
        best = 0
        best_cost = np.float32(np.inf)
        for a in range(cnt):
            cost = np.float32(0)
            for u in range(cnt):
                if u != a:
                    cost += W[seen[u], i] * (abs(c[u, 0] - c[a, 0]) + abs(c[u, 1] - c[a, 1])
                                             + abs(c[u, 2] - c[a, 2]))
            if cost < best_cost:
                best_cost = cost
                best = a
        scale = one / (abs(c[best, 0]) + abs(c[best, 1]) + abs(c[best, 2]) + np.float32(3) * floor)
        changed = False
        for u in range(cnt):
            d = (abs(c[u, 0] - c[best, 0]) + abs(c[u, 1] - c[best, 1]) + abs(c[u, 2] - c[best, 2])) * scale
            if d > tau:
                W[seen[u], i] *= one - smoothstep1((d - tau) / tau)
                changed = True
        if not changed:
            continue
        # the low band again from the kept weights (unchanged texels keep their sums' bits)
        nr = ng = nb = s = np.float32(0)
        k = 0
        for u in range(cnt):
            w = W[seen[u], i]
            if not w > 0:
                continue
            k += 1
            s += w
            nr += w * c[u, 0]
            ng += w * c[u, 1]
            nb += w * c[u, 2]
        num[i, 0] = nr
        num[i, 1] = ng
        num[i, 2] = nb
        den[i] = s
        kept[i] = k


def reject_outliers(W: np.ndarray, S: np.ndarray, colour: np.ndarray, tau: float, floor: float,
                    num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """Views that disagree at a texel lose their weight there, in place.

    ``W (V, N)`` float32 view weights (0 = unseen), ``S (V, N, 3)`` float32 each view's
    low-band sample (camera RGB), ``colour (V, 3, 4)`` camera -> common linear RGB;
    ``num (N, 3)`` / ``den (N,)`` the low band's weighted sums, rewritten where a weight
    changed.  Per texel with three or more seeing views: the robust centre is the views'
    weighted medoid in common RGB (L1); a view whose colour is further from it than
    ``tau`` relative (L1 distance over the centre's L1 norm plus ``3 floor``) keeps
    ``1 - smoothstep((d - tau) / tau)`` of its weight (none beyond ``2 tau``).  A view that
    sees a texel through an occluder's wrongly placed silhouette, or a reflection, is
    one of few.  After the photo-consistency check of Waechter, Moehrle and Goesele, "Let
    There Be Color! Large-Scale Texturing of 3D Reconstructions" (ECCV 2014, sec. 3.1:
    views whose colour lies far from the views' mode are dropped, per face, by mean shift);
    here per texel, with the weighted medoid as the mode and a soft cut.
    Returns ``(N,)`` uint8: the views keeping weight at each texel."""
    V, N = W.shape
    if S.shape != (V, N, 3) or colour.shape != (V, 3, 4) or num.shape != (N, 3) or den.shape != (N,):
        raise ValueError(f"reject_outliers: W {W.shape}, S {S.shape}, colour {colour.shape}, num "
                         f"{num.shape}, den {den.shape} must be (V, N), (V, N, 3), (V, 3, 4), (N, 3), (N,)")
    for a in (W, S, num, den):
        if a.dtype != np.float32 or not a.flags.c_contiguous:
            raise ValueError("reject_outliers: W, S, num, den must be C-contiguous float32")
    kept = np.zeros(N, np.uint8)
    _reject_outliers(W, S, np.ascontiguousarray(colour, np.float32), np.float32(tau),
                     np.float32(floor), num, den, kept)
    return kept
