"""The texture stage's orchestration: the frame range and cameras, one chunk of frames
(:func:`run_chunk`: each frame textured, encoded and measured while the next one's images
are read) and :func:`finalize` (the QA report from the chunks)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from capture_pipeline.engine import progress
from capture_pipeline.engine.stage import Result
from capture_pipeline.errors import ConfigError, InputError
from capture_pipeline.schemas.mesh_sequence import MeshSequence
from capture_pipeline.schemas.rig import RigCamera, parse_rig
from stages.texture.encode import downsample, encode_exr, grid_stats, preview_png, preview_png_full, stats_rgb
from stages.texture.frame import FrameMesh, FrameViews, frame_views, layout_for, texel_maps, texture_frame
from stages.texture.qa import gather, island_mask, qa_frame, report

if TYPE_CHECKING:
    from stages.texture import Config


def cameras(inputs, cfg: Config, reader) -> list[RigCamera]:
    rig = parse_rig(inputs["rig"].json("rig.json"))
    ids = list(cfg.cameras) if cfg.cameras else [c for c in rig if c in reader.cameras]
    for c in ids:
        if c not in rig:
            raise ConfigError(f"texture.cameras: camera '{c}' is not in the rig ({', '.join(rig)})")
        if c not in reader.cameras:
            raise ConfigError(f"texture.cameras: camera '{c}' is not in the capture")
    if not ids:
        raise InputError("texture: no camera is in both the rig and the capture")
    W, H = reader.resolution
    out = []
    for c in ids:
        cam = rig[c]
        if (W, H) != cam.size:  # capture stored at another size than calibrated: rescale K
            s = W / cam.size[0]
            if abs(H / cam.size[1] - s) > 1e-3:
                raise InputError(f"camera {c}: capture resolution {W}x{H} is not a scaled "
                                 f"copy of the rig's {cam.size[0]}x{cam.size[1]}")
            from capture_pipeline.geometry.camera import scale_intrinsics
            cam = RigCamera(c, scale_intrinsics(cam.K, s), cam.dist, cam.R, cam.t, (W, H), cam.colour)
        out.append(cam)
    return out


def frame_range(inputs, cfg: Config) -> tuple[int, int]:
    """The frames ``[A, B)`` this run textures: ``cfg.frames`` checked against the mesh
    sequence and the capture, or all of the mesh sequence's frames."""
    from capture_pipeline.schemas.capture import FrameReader

    ms = MeshSequence(inputs["meshes"])
    n_mesh, first = ms.n_frames, ms.first_frame
    n_cap = FrameReader(inputs["ingest"]).n_frames
    if first + n_mesh > n_cap:
        raise InputError(f"meshes: frames {first}..{first + n_mesh - 1} but the capture has only {n_cap}")
    if not cfg.frames:
        return first, first + n_mesh
    a, b = (int(v) for v in cfg.frames)
    if b > first + n_mesh:
        raise ConfigError(f"texture.frames: [{a}, {b}) reaches past the last frame: the mesh sequence has "
                          f"frames {first}..{first + n_mesh - 1} (B is exclusive, at most {first + n_mesh})")
    if a < first:
        raise ConfigError(f"texture.frames: [{a}, {b}) starts before the mesh sequence's first frame {first} "
                          f"(a track run on frames {first}..{first + n_mesh - 1})")
    return a, b


def n_frames(inputs, cfg: Config) -> int:
    """The frame count, once the first frame's mesh is found where the cameras look
    (:func:`stages.texture.placement.check_placement`; the runner calls this once, before
    any chunk runs)."""
    from capture_pipeline.schemas.capture import FrameReader
    from capture_pipeline.thresholds import TEXTURE_MIN_FOOTPRINT
    from stages.texture.placement import check_placement

    a, b = frame_range(inputs, cfg)
    if cfg.min_projected > 0:
        check_placement(MeshSequence(inputs["meshes"]).vertices_at(a),
                        cameras(inputs, cfg, FrameReader(inputs["ingest"])), cfg.min_projected, a,
                        TEXTURE_MIN_FOOTPRINT)
    return b - a


def run_chunk(inputs, cfg: Config, chunk: range) -> Result:
    """Texture one chunk; ``chunk`` counts from the range's first frame (the runner
    chunks ``0.._n_frames``), members are named by capture frame number."""
    from concurrent.futures import ThreadPoolExecutor

    from capture_pipeline.schemas.capture import FrameReader

    a, _ = frame_range(inputs, cfg)
    frames = range(a + chunk.start, a + chunk.stop)
    reader = FrameReader(inputs["ingest"])
    cams = cameras(inputs, cfg, reader)
    ms = MeshSequence(inputs["meshes"])
    res = Result(schema="texture")
    S = min(cfg.stats_size, cfg.resolution)
    stats, doms = [], []
    fsum = fsq = None
    timings = []
    memo = inputs.memo

    def start(f: int) -> FrameViews:
        avail = [c for c in cams if reader.available(c.id, f)]
        if not avail:
            raise InputError(f"frame {f}: no camera has this frame")
        # one channel order for the frame stack: OpenCV's when any file decodes that way
        bgr = any(reader.decodes_bgr(c.id, f) for c in avail)
        read = lambda cid, out=None: reader.read_raw(cid, f, bgr, out)  # noqa: E731
        return frame_views(ms.vertices_at(f), avail, read, cfg, reader.decode_table, bgr=bgr,
                           read_into=True)

    # the first frame's images decode while the texel maps, the layout and the kernels load
    pending = start(frames.start)
    encoder = ThreadPoolExecutor(max_workers=1)
    try:
        t0 = time.perf_counter()
        tm, gm = texel_maps(ms.uvs, ms.face_uvs, cfg, memo)
        res.timing("texel_map", time.perf_counter() - t0)  # build, or read from the memo
        P = min(cfg.preview_size, cfg.resolution)
        lay = layout_for(tm, gm)
        island = island_mask(tm, P, layout=lay) if cfg.write_preview else None
        first, last = frame_range(inputs, cfg)
        qa = min(max(cfg.qa_frame, first), last - 1)
        # the EXR is compressed on OpenEXR's threads (without the GIL) while this thread
        # makes the preview, the stats and the QA measures from the same planes
        for f in progress.track(frames, f"texture frames {frames.start}-{frames.stop - 1}"):
            views = pending if pending is not None else start(f)
            pending = None
            avail = views.cams
            ft = texture_frame(FrameMesh(ms.vertices_at(f), ms.faces, ms.uvs, ms.face_uvs), views, cfg,
                               memo)
            t0 = time.perf_counter()
            exr = encoder.submit(encode_exr, ft.planes) if cfg.write_exr else None
            png = small_p = None
            if cfg.write_preview:
                if P == ft.planes.shape[1]:
                    png = preview_png_full(ft.planes, island)
                else:
                    small_p = downsample(ft.planes, P)
                    png = preview_png(small_p, island)
            st, dom = grid_stats(ft, S)
            # dominant ids index the chunk's available cameras; remap to the rig camera order
            remap = np.array([cams.index(c) for c in avail] + [-1], dtype=np.int8)
            doms.append(remap[dom.astype(np.int64)])
            stats.append(st)
            small = stats_rgb(ft.planes, small_p, S)
            fsum = small if fsum is None else fsum + small
            fsq = small ** 2 if fsq is None else fsq + small ** 2
            if f == qa:  # the QA frame's full-resolution measures, while it is in memory
                qa_frame(res, ft.planes, tm, lay.inside.view(bool), ms, f)
            if exr is not None:
                res.file(f"textures/{f:06d}.exr", exr.result(), media_type="image/x-exr")
            if png is not None:
                res.file(f"previews/{f:06d}.png", png, media_type="image/png")
            ft.timings["encode"] = time.perf_counter() - t0  # with previews, stats and QA
            timings.append({"frame": f, **{k: round(v, 4) for k, v in ft.timings.items()}})
            del ft, exr  # the planes (0.5 GB at 8K) go before the next frame's are made
    finally:
        if pending is not None:  # failed before the first frame: stop its readers
            pending.close()
        encoder.shutdown(wait=True)
    start = frames.start
    res.array(f"stats/{start:06d}.npy", np.stack(stats), units="views, weight, coverage")
    res.array(f"dominant/{start:06d}.npy", np.stack(doms), units="camera index")
    res.array(f"flicker/{start:06d}.npy", np.stack([fsum, fsq]).astype(np.float32),
              units="sum, sum of squares of linear RGB")
    # wall times go to the event log (chunk_done), never into the artifact
    for t in timings:
        for k, v in t.items():
            if k != "frame":
                res.timing(k, v)
    res.attrs = {"cameras": [c.id for c in cams]}
    return res


def finalize(inputs, cfg: Config, chunks: list) -> Result:
    """The texture artifact's own members: the shared texel map's reference and the QA
    report, from the chunks' members."""
    ms = MeshSequence(inputs["meshes"])
    res = Result(schema="texture")
    first, last = frame_range(inputs, cfg)
    qa = min(max(cfg.qa_frame, first), last - 1)
    tm, gm = texel_maps(ms.uvs, ms.face_uvs, cfg, inputs.memo)
    stored = inputs.memo.lookup(tm.digest)
    if stored is not None:  # keep the shared texel map alive (GC) and visible in provenance
        res.memo("texel_map.npz", stored)
    gt_dir = inputs.get("gt_textures")
    report(res, gather(chunks, qa, want_exr=gt_dir is not None), qa, tm, layout_for(tm, gm), gt_dir)
    return res
