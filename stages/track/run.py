"""The track stage's orchestration: frame range, cameras, the template, frame A's
registration and reference, the carried state, the per-frame loop, finalize.

Images enter as the capture's frames decoded to linear RGB (float32, ``(H, W, 3)``),
reduced to at most ``max_width`` by an integer factor; cameras as
:class:`capture_pipeline.schemas.rig.RigCamera` with ``K`` scaled to the images; vertices
``(V, 3)`` float64 world mm.  No random choices are made.
"""

from __future__ import annotations

import dataclasses
import io
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from capture_pipeline.engine import progress
from capture_pipeline.engine.stage import PREVIOUS_CHUNK, Result
from capture_pipeline.errors import ConfigError, InputError
from capture_pipeline.geometry.uv import pack_udim, udim_tiles
from capture_pipeline.schemas import mesh_sequence
from capture_pipeline.schemas.rig import RigCamera, parse_rig
from capture_pipeline.schemas.template import BLINK_NAMES, Template
from stages.track import blink
from stages.track import photometric as ph

if TYPE_CHECKING:
    from stages.track import Config

#: Regions whose vertices the head pose is fitted to (what expressions and speech barely move).
STABLE_REGIONS = ("forehead", "nose_bridge", "temple_L", "temple_R", "scalp")
#: Blink deltas below this (mm) leave a vertex to the optical flow.
BLINK_DELTA_MM = 0.05


# ---------------------------------------------------------------- inputs


def frame_range(inputs, cfg: Config) -> tuple[int, int]:
    from capture_pipeline.schemas.capture import FrameReader

    n = FrameReader(inputs["ingest"]).n_frames
    if not cfg.frames:
        return 0, n
    a, b = (int(v) for v in cfg.frames)
    if b > n:
        raise ConfigError(f"track.frames: [{a}, {b}) reaches past the capture's last frame {n - 1} "
                          f"(B is exclusive, at most {n})")
    return a, b


def n_frames(inputs, cfg: Config) -> int:
    a, b = frame_range(inputs, cfg)
    if b - a < 2:
        raise ConfigError(f"track.frames: [{a}, {b}) holds {b - a} frame; tracking needs at least 2")
    return b - a


def load_template(inputs) -> Template:
    """The raw ``template`` folder read and validated (the bundled ICT head when unset), and
    checked for what tracking needs: blink deltas, landmarks, identity deltas."""
    from capture_pipeline.exchange.template import template_from_raw

    raw = inputs.get("template")
    tpl = template_from_raw(raw)
    where = f"template {raw.location if raw is not None else tpl.name}"
    for name in BLINK_NAMES:
        d = tpl.blink.get(name)
        if d is None or not np.any(d):
            raise InputError(f"{where}: member 'blink': delta '{name}' missing or all zero; the blink "
                             "initialisation needs eyeBlink_L and eyeBlink_R (V, 3) deltas")
    if tpl.identity_deltas is None:
        raise InputError(f"{where}: member 'identity' missing, expected identity deltas (K, V, 3) for the "
                         "frame-A registration")
    return tpl


def blink_deltas(tpl: Template) -> tuple[list[np.ndarray], np.ndarray]:
    """The template's ``eyeBlink_L`` / ``eyeBlink_R`` deltas ``(V, 3)`` float64 and the
    blink zone ``(V,)``: the vertices either moves by more than :data:`BLINK_DELTA_MM`."""
    deltas = [np.asarray(tpl.blink[n], np.float64) for n in BLINK_NAMES]
    return deltas, (np.linalg.norm(deltas[0], axis=1) + np.linalg.norm(deltas[1], axis=1)) > BLINK_DELTA_MM


def cameras(inputs, cfg: Config, reader) -> tuple[list[RigCamera], int]:
    """The rig's cameras that are in the capture, with ``K`` scaled to the working images,
    and the integer reduction factor of the capture's frames."""
    from capture_pipeline.geometry.camera import scale_intrinsics

    rig = parse_rig(inputs["rig"].json("rig.json"))
    missing = [c for c in reader.cameras if c not in rig]
    ids = [c for c in reader.cameras if c in rig]
    if len(ids) < 3:
        raise InputError(f"rig: has {len(ids)} of the capture's cameras ({', '.join(ids) or 'none'}); "
                         f"tracking needs at least 3; the rig lacks {', '.join(missing)}")
    W, H = reader.resolution
    factor = max(1, math.ceil(W / cfg.max_width))
    out = []
    for c in ids:
        cam = rig[c]
        s = W / cam.size[0]
        if abs(H / cam.size[1] - s) > 1e-3:
            raise InputError(f"camera {c}: capture resolution {W}x{H} is not a scaled copy of the rig's "
                             f"{cam.size[0]}x{cam.size[1]}")
        w, h = W // factor, H // factor
        out.append(RigCamera(c, scale_intrinsics(cam.K, w / cam.size[0]), cam.dist, cam.R, cam.t, (w, h),
                             cam.colour))
    return out, factor


class Frames:
    """Linear working images of a capture, per frame (all cameras), the last few kept."""

    def __init__(self, reader, cams: list[RigCamera], factor: int):
        self.reader, self.cams, self.factor = reader, cams, factor
        self._cache: dict[int, list[np.ndarray]] = {}
        self.seconds = 0.0

    def raw8(self, cid: str, f: int) -> np.ndarray:
        """The view as decoded (uint8 sRGB for PNG captures), reduced."""
        img = self.reader.read_raw(cid, f)
        return _reduce(img, self.factor)

    def __call__(self, f: int) -> list[np.ndarray]:
        if f not in self._cache:
            t0 = time.perf_counter()
            for c in self.cams:
                if not self.reader.available(c.id, f):
                    raise InputError(f"camera {c.id} frame {f}: dropped by the recorder; tracking needs every "
                                     "view of a frame (drop the camera from the rig or the frame from the range)")
            self._cache[f] = [_reduce(self.reader.read(c.id, f), self.factor) for c in self.cams]
            for k in [k for k in self._cache if k < f - 1]:
                del self._cache[k]
            self.seconds += time.perf_counter() - t0
        return self._cache[f]


def _reduce(img: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return img
    import cv2

    h, w = img.shape[0] // factor, img.shape[1] // factor
    return cv2.resize(img[:h * factor, :w * factor], (w, h), interpolation=cv2.INTER_AREA)


def photometric_config(cfg: Config, levels=None) -> ph.PhotometricConfig:
    return dataclasses.replace(ph.PhotometricConfig(), levels=tuple(tuple(int(x) for x in lv)
                                                                     for lv in (levels or cfg.levels)),
                               temporal_weight=cfg.temporal_weight, rigidity=cfg.rigidity,
                               isometry=cfg.isometry)


# ---------------------------------------------------------------- frame A


def refine_reference(start: np.ndarray, images: list[np.ndarray], cams: list[RigCamera], tpl: Template,
                     weights, frame: int, cfg: Config) -> tuple[np.ndarray, list[float]]:
    """Frame A's free vertices moved towards multi-view consensus: each round takes every
    vertex's colour mean over the views that see it (mapped into each camera's colours,
    :class:`stages.track.photometric.Reference` with no own-view colours) as the target and
    refines towards it, the registration holding the motion (its shape is the prior)."""
    pc = photometric_config(cfg, cfg.reference_levels)
    pc = dataclasses.replace(pc, temporal_weight=0.0)
    V = np.asarray(start, np.float64)
    residuals = []
    for _ in range(cfg.reference_rounds):
        ref = ph.reference_appearance(images, cams, V, tpl.faces, tpl.tracked_mask, frame, pc)
        ref = dataclasses.replace(ref, seen=np.zeros_like(ref.seen))
        res = ph.refine(V, ref, images, cams, tpl.faces, tpl.tracked_mask, weights, frame, config=pc,
                        previous=start)
        V = res.vertices
        residuals.append(res.residual_end)
    return V, residuals


def measure_closure(frames: Frames, cams: list[RigCamera], R: np.ndarray, t: np.ndarray, a: int, b: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Eye closure weight ``(F, 2)`` of capture frames ``[a, b)`` (stages.track.blink: the
    frontal views' FaceMesh eye aspect ratio, normalised per camera, fused, calibrated on
    the take's blinks), NaN where no view found the eye; and the same with those frames
    filled from their neighbours."""

    class _Seq:
        def __init__(self, cid):
            self.cid = cid

        def __len__(self):
            return b - a

        def __getitem__(self, k):
            return frames.raw8(self.cid, a + k)

    F = b - a
    cmap = {c.id: c for c in cams}
    vc = blink.closure_from_views({c.id: _Seq(c.id) for c in cams}, cmap, np.broadcast_to(R, (F, 3, 3)),
                                  np.broadcast_to(t, (F, 3)))
    wm = blink.calibrate_weight_map(vc.fused)
    raw = blink.closure_weight(vc.fused, wm)
    w = raw.copy()
    for e in range(2):
        ok = np.isfinite(w[:, e])
        w[:, e] = np.interp(np.arange(F), np.flatnonzero(ok), w[ok, e]) if ok.any() else 0.0
    return raw, w


#: Eye-opening sample points: eyeball vertices within this angle of the eyeball's forward
#: axis (what tests/stages/track/test_blink.py measured the photometric closure with).
EYE_CONE_DEG = 25.0
#: Landmark weights below / above which a frame's eye patches become the open / closed
#: photometric reference (blink.patch_references' defaults).
OPEN_BELOW, CLOSED_ABOVE = 0.05, 0.9


def eye_points(tpl: Template, rest: np.ndarray) -> np.ndarray:
    """``(2, N, 3)`` head-frame points on each eye's opening (left, right), from ``rest (V,
    3)`` (frame A's mesh in the head frame)."""
    pts = []
    for name in ("eyeball_L", "eyeball_R"):
        v = rest[tpl.region_mask(name)]
        d = v - v.mean(axis=0)
        pts.append(v[d[:, 2] / np.maximum(np.linalg.norm(d, axis=1), 1e-12) > np.cos(np.radians(EYE_CONE_DEG))])
    n = min(len(p) for p in pts)
    return np.stack([p[:n] for p in pts])


def photometric_closure(images: list[np.ndarray], cams: list[RigCamera], pose: np.ndarray, points: np.ndarray,
                        st: State, landmark_raw: np.ndarray) -> np.ndarray:
    """This frame's closure ``(2,)`` from the landmark weight (``landmark_raw``, NaN where no
    view found the eye) and the photometric closure of the eye openings (``points`` posed
    by ``pose``, the previous frame's head pose) against the open and closed references in
    ``st`` (updated in place from the first frame the landmarks call open / closed): their
    mean where both exist (blink.combine_closure), else whichever does (the fallback)."""
    R, t = pose[:, :3], pose[:, 3]
    P = points @ R.T + t                                                      # (2, N, 3)
    angle, side = blink.view_angles(cams, R[None], t[None])
    use = blink.select_views(angle, side)[0]                                  # (C, 2)
    patches = np.full((len(cams), 2, P.shape[1], 3), np.nan, np.float32)
    for c, cam in enumerate(cams):
        for e in range(2):
            if use[c, e]:
                patches[c, e] = blink.eye_samples(images[c], cam, P[e])
    for e in range(2):
        lw = landmark_raw[e]
        if np.isfinite(lw) and lw < OPEN_BELOW and not np.isfinite(st.open_ref[:, e]).any():
            st.open_ref[:, e] = patches[:, e]
        if np.isfinite(lw) and lw > CLOSED_ABOVE and not np.isfinite(st.closed_ref[:, e]).any():
            st.closed_ref[:, e] = patches[:, e]
    photo = blink.photometric_closure_from_patches(patches[None], st.open_ref, st.closed_ref)[0]
    return blink.combine_closure(np.asarray(landmark_raw, np.float64)[None], photo[None])[0]


# ---------------------------------------------------------------- state


@dataclass
class State:
    """What a chunk leaves the next: the last frame's mesh and closure, frame A's mesh (the
    reference appearance is sampled from it), the take's closure weights, the residuals so
    far (the divergence test's median), the registration's head pose and rest shape, the
    photometric eye references."""

    last: np.ndarray          # (V, 3) float64
    last_frame: int
    reference: np.ndarray     # (V, 3) float64, frame A's mesh
    closure: np.ndarray       # (F, 2) landmark closure weight of frames A..B-1, gaps filled
    residuals: np.ndarray     # (n,) final residual of every frame so far
    rest: np.ndarray          # (V, 3) frame A's mesh in the head frame (pose fits)
    closure_raw: np.ndarray   # (F, 2) the same, NaN where no view found the eye
    weight: np.ndarray        # (2,) the closure the last frame's eyelids were set to
    eyes: np.ndarray          # (2, N, 3) head-frame points on the eye openings
    open_ref: np.ndarray      # (C, 2, N, 3) photometric references, NaN until seen
    closed_ref: np.ndarray
    expressions: np.ndarray   # (E,) frame A's expression weights (the model prior's origin)

    def npz(self) -> bytes:
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in dataclasses.asdict(self).items()})
        return buf.getvalue()

    @staticmethod
    def load(view) -> State:
        (name,) = [m for m in view.members() if m.startswith("state/")]
        with np.load(io.BytesIO(view.bytes(name))) as d:
            kw = {f.name: d[f.name] for f in dataclasses.fields(State)}
        kw["last_frame"] = int(kw["last_frame"])
        return State(**kw)


@dataclass(frozen=True)
class ExpressionModel:
    """The template's expressions as the model prior fits them, made once per chunk:
    ``deltas (E, V, 3)`` float64, ``tracked (3T, E)`` their tracked rows, ``chol (E, E)`` the
    Cholesky factor of ``tracked^T tracked`` (the bounded fit's normal equations)."""

    deltas: np.ndarray
    tracked: np.ndarray
    chol: np.ndarray

    @staticmethod
    def of(tpl: Template, tracked: np.ndarray) -> ExpressionModel:
        D = np.asarray(tpl.expression_deltas, np.float64)
        A = D[:, tracked].reshape(len(D), -1).T
        return ExpressionModel(D, A, np.linalg.cholesky(A.T @ A + 1e-6 * np.eye(A.shape[1])))


def model_prediction(start: np.ndarray, st: State, model: ExpressionModel, tracked: np.ndarray,
                     stable: np.ndarray) -> np.ndarray:
    """``(V, 3)``: frame A's mesh moved by the template's expressions and a rigid motion
    fitted to ``start`` (the flow-initialised frame): the pose from the stable regions, then
    the bounded least-squares expression weights ``e`` in [0, 1] of ``rest + X (e - e_A)``
    against ``start`` in the head frame."""
    from scipy.linalg import solve_triangular
    from scipy.optimize import lsq_linear

    pose = head_pose(st.rest, start, stable)
    R, t = pose[:, :3], pose[:, 3]
    Sh = (start - t) @ R
    b = (Sh - st.rest)[tracked].ravel() + model.tracked @ st.expressions
    rhs = solve_triangular(model.chol, model.tracked.T @ b, lower=True)
    e = lsq_linear(model.chol.T, rhs, bounds=(0.0, 1.0)).x
    return (st.rest + np.tensordot(e - st.expressions, model.deltas, 1)) @ R.T + t


def head_pose(rest: np.ndarray, V: np.ndarray, stable: np.ndarray) -> np.ndarray:
    """``[R | t] (3, 4)``: the rigid motion taking the head-frame ``rest`` to ``V`` over
    the ``stable`` vertices (Kabsch / Umeyama without scale)."""
    from stages.track.register import umeyama

    _, R, t = umeyama(rest[stable], V[stable], with_scale=False)
    return np.concatenate([R, t[:, None]], axis=1)


# ---------------------------------------------------------------- chunks


def run_chunk(inputs, cfg: Config, chunk: range) -> Result:
    from capture_pipeline.schemas.capture import FrameReader
    from stages.track import TrackDivergence
    from stages.track.flow import flow_displacements
    from stages.track.register import register_frame
    from stages.track.silhouette import SilhouetteConfig, fit_silhouettes

    a, b = frame_range(inputs, cfg)
    frames = range(a + chunk.start, a + chunk.stop)
    reader = FrameReader(inputs["ingest"])
    cams, factor = cameras(inputs, cfg, reader)
    tpl = load_template(inputs)
    tracked = np.asarray(tpl.tracked_mask, bool)
    weights = ph.region_weights(tpl.regions, tpl.region_names, tracked)
    stable = tracked & np.isin(tpl.regions, [tpl.region_names.index(n) for n in STABLE_REGIONS
                                             if n in tpl.region_names])
    deltas, blink_zone = blink_deltas(tpl)
    imgs = Frames(reader, cams, factor)
    pc = photometric_config(cfg)
    t_phase = {"register": 0.0, "flow": 0.0, "optimise": 0.0, "io": 0.0}
    out_v, out_pose, out_blink, out_res, out_views = [], [], [], [], []

    prev_view = inputs.get(PREVIOUS_CHUNK)
    if prev_view is None:
        t0 = time.perf_counter()
        f = frames.start
        lin = imgs(f)
        reg = register_frame({c.id: imgs.raw8(c.id, f) for c in cams}, {c.id: c for c in cams}, tpl, frame=f)
        Rh, th, e_a = reg.R, reg.t, reg.expressions
        V0 = reg.vertices.astype(np.float64)
        if cfg.silhouette_iterations:
            sil = fit_silhouettes(tpl, cams, lin, reg.R, reg.t, reg.identity, reg.expressions,
                                  SilhouetteConfig(iterations=cfg.silhouette_iterations,
                                                   fit_expressions=cfg.silhouette_expressions))
            Rh, th, V0, e_a = sil.R, sil.t, sil.vertices, sil.expressions
        V0, _ = refine_reference(V0, lin, cams, tpl, weights, f, cfg)
        raw, closure = measure_closure(imgs, cams, Rh, th, a, b)
        rest = (V0 - th) @ Rh
        ref_samples = ph.visibility_samples(V0, tpl.faces, tracked, cams, pc)
        eyes = eye_points(tpl, rest)
        nan = np.full((len(cams), 2) + eyes.shape[1:], np.nan, np.float32)
        st = State(V0, f, V0, closure, np.zeros(0), rest, raw, np.zeros(2), eyes, nan, nan.copy(),
                   np.asarray(e_a, np.float64))
        pose0 = head_pose(rest, V0, stable)
        w0 = photometric_closure(lin, cams, pose0, eyes, st, raw[0])
        st.weight = np.where(np.isfinite(w0), w0, closure[0])
        t_phase["register"] = time.perf_counter() - t0
        out_v.append(V0)
        out_pose.append(pose0)
        out_blink.append(st.weight.copy())
        out_res.append([np.nan, np.nan])
        out_views.append(ref_samples.seen / max(1, int(tracked.sum())))
        todo = frames[1:]
    else:
        st = State.load(prev_view)
        if st.last_frame != frames.start - 1:
            raise InputError(f"track: chunk from frame {frames.start} got the state of frame {st.last_frame}")
        todo = frames
    reference = ph.reference_appearance(imgs(a), cams, st.reference, tpl.faces, tracked, a, pc)
    pulled = np.zeros(tpl.n_vertices, bool)
    for name in cfg.prior_regions:
        if name in tpl.region_names:
            pulled |= tpl.region_mask(name)
    prior_w = cfg.prior_weight * pulled[tracked]
    expr_model = ExpressionModel.of(tpl, tracked) if prior_w.any() else None
    prev = st.last
    pose_prev = head_pose(st.rest, prev, stable)
    residuals = list(st.residuals)
    for f in progress.track(todo, f"track frames {frames.start}-{frames.stop - 1}", every_s=30.0):
        prev_imgs, cur = imgs(f - 1), imgs(f)
        t0 = time.perf_counter()
        start = prev.copy()
        if cfg.flow_init:
            d = flow_displacements(prev, tpl.faces, tracked, cams, prev_imgs, cur, config=pc)
            start[tracked] += d
        w = photometric_closure(cur, cams, pose_prev, st.eyes, st, st.closure_raw[f - a])
        w = np.where(np.isfinite(w), w, st.closure[f - a])
        anchor = prev
        if cfg.blink_init:
            dw = w - st.weight
            move = (dw[0] * deltas[0] + dw[1] * deltas[1]) @ pose_prev[:, :3].T
            start[blink_zone] = prev[blink_zone] + move[blink_zone]
            # the regularisers hold the motion against the blink-initialised lids, not the
            # previous frame's (which pulled them back: ablation ratio 1.00 on the lids' motion)
            anchor = prev.copy()
            anchor[blink_zone] += move[blink_zone]
        st.weight = w
        prior = None if expr_model is None else model_prediction(start, st, expr_model, tracked, stable)
        t1 = time.perf_counter()
        res = ph.refine(start, reference, cur, cams, tpl.faces, tracked, weights, f, config=pc, previous=prev,
                        previous_images=prev_imgs, anchor=anchor, prior=prior, prior_weight=prior_w)
        t2 = time.perf_counter()
        t_phase["flow"] += t1 - t0
        t_phase["optimise"] += t2 - t1
        if len(residuals) >= max(1, cfg.divergence_min_frames):
            med = float(np.median(residuals))
            if not np.isfinite(res.residual_end) or res.residual_end > cfg.divergence_ratio * med:
                raise TrackDivergence(
                    f"track: frame {f} diverged: photometric residual {res.residual_end:.3g} is "
                    f"{res.residual_end / med:.1f}x the median {med:.3g} of frames {a}..{f - 1} (limit "
                    f"{cfg.divergence_ratio:g}x; track.divergence_ratio); nothing of this chunk was stored")
        residuals.append(res.residual_end)
        prev = res.vertices
        pose_prev = head_pose(st.rest, prev, stable)
        out_v.append(prev)
        out_pose.append(pose_prev)
        out_blink.append(w)
        out_res.append([res.residual_start, res.residual_end])
        out_views.append(res.view_fraction)
    t_phase["io"] = imgs.seconds
    st = dataclasses.replace(st, last=prev, last_frame=frames.stop - 1, residuals=np.asarray(residuals))

    res = Result(schema=mesh_sequence.SCHEMA)
    s = f"{frames.start - a:06d}"
    mesh_sequence.write_vertices(res, frames.start - a, np.stack(out_v))
    res.array(f"pose/{s}.npy", np.stack(out_pose), units="template-to-world [R | t], mm")
    res.array(f"blink/{s}.npy", np.asarray(out_blink, np.float64), units="closure weight (left, right)")
    res.array(f"residual/{s}.npy", np.asarray(out_res, np.float64), units="per unit visibility weight")
    res.array(f"views/{s}.npy", np.asarray(out_views, np.float32), units="share of tracked vertices seen")
    res.file(f"state/{s}.npz", st.npz(), "application/x-npz")
    for k, v in t_phase.items():
        res.timing(k, v)
    return res


# ---------------------------------------------------------------- finalize


def finalize(inputs, cfg: Config, chunks: list) -> Result:
    from capture_pipeline.schemas.capture import FrameReader
    from stages.track.qa import report

    a, b = frame_range(inputs, cfg)
    reader = FrameReader(inputs["ingest"])
    cams, factor = cameras(inputs, cfg, reader)
    tpl = load_template(inputs)
    res = Result(schema=mesh_sequence.SCHEMA)
    u0, v0, nu, nv = udim_tiles(tpl.uvs)
    uvs = pack_udim(tpl.uvs) if (nu, nv) != (1, 1) or (u0, v0) != (0, 0) else tpl.uvs.astype(np.float32)
    mesh_sequence.write_topology(res, tpl.faces, uvs, tpl.face_uvs, n_frames=b - a, n_vertices=tpl.n_vertices,
                                 chunk_frames=cfg.chunk_frames, udim_tiles=[nu, nv], first_frame=a,
                                 cameras=[c.id for c in cams], template=tpl.name)
    report(res, inputs, cfg, chunks, Frames(reader, cams, factor), tpl, a, b)
    return res
