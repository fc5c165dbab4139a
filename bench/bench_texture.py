"""Texture benchmarks (issue 5): the Open3D peer and the 8K scale run.

Inputs are rendered once by ``tests/capture_pipeline/texture_scene.py`` (the ICT head,
a solid colour texture with 2.5 mm detail, ray-cast views through the distorted rig
cameras with their per-camera colour responses) and written as a real capture folder
(8-bit sRGB PNG per camera, ``capture.json``), a rig folder (``rig.json`` with each
camera's colour correction) and a one-frame OBJ sequence, cached under
``.cache/bench_texture/<key>``.  The stage runs on them end to end through the store
exactly as ``capture-pipeline texture`` does.

(a) peer: 8 views of 1024x750, texture 1024.  Open3D's
    ``t.geometry.TriangleMesh.project_images_to_albedo`` gets the same PNGs, undistorted
    (its camera model has no distortion) and colour-corrected to the common space (it
    has no colour model); that preparation is timed apart.  Accuracy: PSNR in linear RGB
    against the ground-truth texture over the texels two or more cameras see (the
    stage's view count), eyeballs excluded (the renderer does not shade them from the
    texture either).  Target: >= 10x faster (the stage's one-time texel map, which
    Open3D rebuilds on every call, timed apart) and >= 2 dB better.
(b) scale: one frame, 24 views of 4096x3000, 8192x8192 texture, end to end (PNG decode,
    visibility, sampling, blending, EXR + preview encode) in a fresh process with the 8K
    texel map already in the store (built by a first run).  Target < 20 s wall on 2
    cores, peak RSS < 6 GB: the median of three runs, each in a fresh process (all three
    walls reported).  The split comes from the stage's own per-frame timings.

Writes bench/results/texture.json.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import peak_rss_mib, write

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / ".cache" / "bench_texture"


# ---------------------------------------------------------------- inputs

def make_inputs(n_cams: int, image_scale: float, tex_size: int, seed: int = 0) -> Path:
    """Render (once) and write capture/, rig/, meshes/ and gt.npz for a texture_scene."""
    from capture_pipeline.exchange.images import write_png
    from capture_pipeline.exchange.mesh import write_obj
    from capture_pipeline.imaging.colour import to_srgb8

    key = f"v1-c{n_cams}-s{image_scale}-t{tex_size}-seed{seed}"
    out = CACHE / key
    if (out / ".complete").exists():
        return out if (out / "capture" / "audio.wav").exists() else _add_audio(out)
    sys.path.insert(0, str(ROOT))
    from tests.capture_pipeline.texture_scene import make_scene, render

    t0 = time.perf_counter()
    sc = make_scene(n_cams=n_cams, image_scale=image_scale, tex_size=tex_size, seed=seed, detail=1.0)
    tmp = CACHE / f".tmp-{key}-{os.getpid()}"
    (tmp / "capture" / "cameras").mkdir(parents=True, exist_ok=True)
    (tmp / "rig").mkdir()
    (tmp / "meshes").mkdir()
    W, H = sc.cams[0].size
    rng = np.random.default_rng(seed)
    for c in sc.cams:
        img = render(sc, c, noise_sigma=0.002, rng=rng)
        d = tmp / "capture" / "cameras" / c.id
        d.mkdir()
        write_png(d / "000000.png", to_srgb8(img))
    cap = {"format": "lightstage-capture", "format_version": 1, "subject": "bench", "fps": 60,
           "frame_count": 1, "resolution": [W, H], "transfer": "srgb", "bit_depth": 8,
           "cameras": [{"id": c.id, "serial": f"B{i:04d}"} for i, c in enumerate(sc.cams)],
           "metadata": {"generator": "bench/bench_texture.py"}}
    (tmp / "capture" / "capture.json").write_text(json.dumps(cap, indent=2))
    _add_audio(tmp)
    rig = {"units": "mm", "cameras": {c.id: {"image_size": [W, H], "K": c.K.tolist(),
                                             "dist": c.dist.tolist(), "R": c.R.tolist(),
                                             "t": c.t.tolist(), "colour_matrix": c.colour.tolist()}
                                      for c in sc.cams}}
    (tmp / "rig" / "rig.json").write_text(json.dumps(rig))
    (tmp / "meshes" / "000000.obj").write_bytes(write_obj(sc.vertices, sc.faces, sc.uvs, sc.face_uvs))
    np.savez(tmp / "gt.npz", gt=sc.gt, valid=sc.gt_valid)
    (tmp / ".complete").write_text(json.dumps({"seconds": time.perf_counter() - t0}))
    if out.exists():
        import shutil
        shutil.rmtree(out)
    os.replace(tmp, out)
    return out


def _add_audio(d: Path) -> Path:
    """One frame of a quiet 440 Hz tone (ingest requires the capture's audio track)."""
    from capture_pipeline.exchange.audio import write_wav

    t = np.arange(800) / 48000.0
    write_wav(d / "capture" / "audio.wav", np.stack([0.01 * np.sin(2 * np.pi * 440 * t)] * 2, 1)
              .astype(np.float32), 48000, 16)
    cap = json.loads((d / "capture" / "capture.json").read_text())
    cap["audio"] = {"file": "audio.wav", "offset_samples": 0}
    (d / "capture" / "capture.json").write_text(json.dumps(cap, indent=2))
    return d


def run_texture(d: Path, st, ov: dict, force: tuple = ()):
    """Run the texture stage (and what it needs) on a bench input folder; returns the
    artifact and the stage's per-part timings (from the run's event log)."""
    from capture_pipeline.engine.events import EventLog
    from capture_pipeline.engine.standalone import run_standalone

    ev = EventLog(None, progress=False)
    view, _ = run_standalone("texture", _raws(d), store=st, overrides=ov, events=ev, force=force)
    tim: dict = {}
    for e in ev.events:
        if e.get("event") in ("chunk_done", "stage_end") and str(e.get("node", "")).endswith("/texture"):
            for k, v in (e.get("timings") or {}).items():
                tim[k] = tim.get(k, 0.0) + float(v)
    return view, tim


def _raws(d: Path) -> dict:
    return {"capture": d / "capture", "rig_dir": d / "rig", "meshes": d / "meshes"}


# ---------------------------------------------------------------- (a) peer

def _linear(srgb8: np.ndarray) -> np.ndarray:
    from capture_pipeline.imaging.colour import decode_lut

    return decode_lut(8, "srgb")[srgb8]


def _gt_metrics(tex: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> dict:
    from capture_pipeline.imaging.metrics import masked_psnr, masked_ssim

    return {"psnr_db": round(masked_psnr(tex, gt, mask), 3), "ssim": round(masked_ssim(tex, gt, mask), 4)}


def run_open3d(d: Path, tex_size: int) -> tuple[np.ndarray, dict]:
    """Open3D's baker on undistorted, colour-corrected views; ``(R, R, 3)`` linear RGB."""
    import cv2
    import open3d as o3d

    from capture_pipeline.exchange.images import read_image
    from capture_pipeline.imaging.colour import colour_correct, to_srgb8
    from capture_pipeline.schemas.rig import parse_rig

    rig = parse_rig(json.loads((d / "rig" / "rig.json").read_text()))
    t0 = time.perf_counter()
    imgs, Ks, Ts = [], [], []
    for cid, cam in rig.items():
        lin = _linear(read_image(d / "capture" / "cameras" / cid / "000000.png"))
        lin = colour_correct(lin.reshape(-1, 3), cam.colour).reshape(lin.shape)
        und = cv2.undistort(np.ascontiguousarray(to_srgb8(np.clip(lin, 0, 1))), cam.K, cam.dist)
        imgs.append(o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(und))))
        Ks.append(o3d.core.Tensor(cam.K))
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = cam.R, cam.t
        Ts.append(o3d.core.Tensor(E))
    prep = time.perf_counter() - t0
    from capture_pipeline.exchange.mesh import read_obj
    from fixtures.head import load_ict

    m = read_obj((d / "meshes" / "000000.obj").read_bytes(), "000000.obj")
    faces, fuv = np.asarray(m.faces, np.int64), np.asarray(m.face_uvs, np.int64)
    # the ICT eyeballs' UVs lie over the face tile; Open3D bakes every triangle into its
    # UVs, so the (hidden) eyeballs would paint over the face: give it the head without them
    ict = load_ict()
    eye = np.isin(np.asarray(ict["part"])[faces[:, 0]],
                  [list(ict["part_names"]).index("eyeball_left"), list(ict["part_names"]).index("eyeball_right")])
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.asarray(m.vertices, np.float32))
    mesh.triangle.indices = o3d.core.Tensor(faces[~eye])
    mesh.triangle.texture_uvs = o3d.core.Tensor(np.asarray(m.uvs, np.float32)[fuv[~eye]])
    t0 = time.perf_counter()
    alb = mesh.project_images_to_albedo(imgs, Ks, Ts, tex_size, True)
    secs = time.perf_counter() - t0
    a = np.asarray(alb.as_tensor().numpy())
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a * 255 if a.max() <= 1.0 else a), 0, 255).astype(np.uint8)
    return a[:, :, :3], {"prepare_s": round(prep, 3), "seconds": round(secs, 3)}


def bench_peer(store_dir: Path) -> dict:
    from capture_pipeline.engine.testing import run_stage
    from capture_pipeline.exchange.images import decode_image
    from capture_pipeline.store import Store

    R = 1024
    d = make_inputs(8, 0.25, R)
    gtz = np.load(d / "gt.npz")
    gt, valid = gtz["gt"], gtz["valid"]
    st = Store(str(store_dir / "peer"))
    ov = {"texture": {"resolution": R, "stats_size": R}}
    run_stage("import_meshes", {"meshes": d / "meshes"}, st)
    run_stage("ingest", {"capture": d / "capture"}, st)
    run_stage("import_rig", {"rig_dir": d / "rig"}, st)
    import capture_pipeline.geometry.texel_map as tmod
    tmod._MEMO.clear()
    t0 = time.perf_counter()
    v, tim1 = run_texture(d, st, ov)  # builds (and stores) the texel map
    first = time.perf_counter() - t0
    tmod._MEMO.clear()
    t0 = time.perf_counter()
    v, tim = run_texture(d, st, ov, force=("texture",))
    ours = time.perf_counter() - t0
    tex = decode_image(v.bytes("textures/000000.exr"), ".exr", "t")[:, :, :3].astype(np.float32)
    mask = valid & (v.array("stats/000000.npy")[0, :, :, 0] >= 2)
    o3d_tex8, o3d_t = run_open3d(d, R)
    o3d_lin = _linear(o3d_tex8)  # its albedo has our orientation (row 0 = top, v = 1)
    m_ours, m_o3d = _gt_metrics(tex, gt, mask), _gt_metrics(o3d_lin, gt, mask)
    from capture_pipeline.exchange.mesh import read_obj
    from capture_pipeline.geometry.texel_map import build_texel_map

    mo = read_obj((d / "meshes" / "000000.obj").read_bytes(), "000000.obj")
    t0 = time.perf_counter()
    build_texel_map(mo.uvs, mo.face_uvs, R, 4)
    texel_map_s = time.perf_counter() - t0
    return {
        "inputs": {"views": 8, "image": [1024, 750], "texture": R, "mask_fraction": round(float(mask.mean()), 4)},
        "stage": {"seconds_end_to_end": round(ours, 3), "first_run_seconds": round(first, 3),
                  "texel_map_build_s": round(texel_map_s, 3),
                  "texel_map_read_s": round(tim.get("texel_map", 0.0), 3),
                  "split_s": {k: tim[k] for k in ("decode", "visibility", "sampling", "blending", "encode")
                              if k in tim},
                  "decode_threads_busy_s": round(tim.get("decode_threads", 0.0), 3),
                  **m_ours},
        "open3d": {**o3d_t, **m_o3d, "note": "eyeball triangles removed (their UVs overlap the face tile)"},
        "speedup": round(o3d_t["seconds"] / ours, 2),
        "speedup_per_frame_work": round(o3d_t["seconds"] / max(1e-9, sum(
            tim[k] for k in ("decode", "visibility", "sampling", "blending", "encode") if k in tim)), 2),
        "speedup_note": "speedup: Open3D's call vs the stage's whole rerun (runner, per-frame "
                        "work, finalize QA); per_frame_work: vs the chunk's decode + visibility + "
                        "sampling + blending + encode (what Open3D's call does)",
        "texel_map_note": "the stage times are a rerun with the texel map read from the store; "
                          f"the one-time build took {texel_map_s:.2f} s more",
        "psnr_gain_db": round(m_ours["psnr_db"] - m_o3d["psnr_db"], 3),
        "targets": {"speedup_min": 10, "psnr_gain_min_db": 2},
    }


# ---------------------------------------------------------------- (b) scale

_CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {root!r})
from capture_pipeline.store import Store
from bench.bench_texture import run_texture
from pathlib import Path
d = Path({d!r})
st = Store({store!r})
ov = {{"texture": {{"resolution": 8192}}}}
t0 = time.perf_counter()
v, tim = run_texture(d, st, ov, force=({force}))
wall = time.perf_counter() - t0
print(json.dumps({{"wall_s": wall, "timings": tim,
                  "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "exr_bytes": v.entry("textures/000000.exr")["size"]}}))
"""


def _child(d: Path, store: Path, force: str) -> dict:
    code = _CHILD.format(root=str(ROOT), d=str(d), store=str(store), force=force)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=3600)
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-4000:])
    return json.loads(p.stdout.strip().splitlines()[-1])


#: Fresh-process runs of the 8K frame (the median is reported).
SCALE_RUNS = 3


def bench_scale(store_dir: Path) -> dict:
    from capture_pipeline.engine.testing import run_stage
    from capture_pipeline.exchange.mesh import read_obj
    from capture_pipeline.store import Store
    from stages.texture import Config
    from stages.texture.frame import texel_maps

    t0 = time.perf_counter()
    d = make_inputs(24, 1.0, 2048)
    gen = time.perf_counter() - t0
    store = CACHE / "store-scale"   # persistent: the 8K texel map is built once, ever
    st = Store(str(store))
    for name, raws in (("ingest", {"capture": d / "capture"}), ("import_rig", {"rig_dir": d / "rig"}),
                       ("import_meshes", {"meshes": d / "meshes"})):
        run_stage(name, raws, st)
    m = read_obj((d / "meshes" / "000000.obj").read_bytes(), "000000.obj")
    t0 = time.perf_counter()
    from capture_pipeline.engine.memo import StoreMemo

    texel_maps(m.uvs, m.face_uvs, Config(resolution=8192), memo=StoreMemo(st))  # build or read
    build = time.perf_counter() - t0
    # three fresh processes (each reads the map back): this 2-core VM's speed drifts by
    # 15-20 % within minutes, so the median run is reported, with all three walls
    runs = sorted((_child(d, store, '"texture",') for _ in range(SCALE_RUNS)), key=lambda r: r["wall_s"])
    timed = runs[len(runs) // 2]
    tim = timed["timings"]
    split = {k: round(tim[k], 3) for k in ("decode", "visibility", "sampling", "blending", "encode") if k in tim}
    threads = round(tim.get("decode_threads", 0.0), 3)
    return {"inputs": {"views": 24, "image": [4096, 3000], "texture": 8192, "frames": 1,
                       "input_generation_s": round(gen, 1)},
            "wall_s": round(timed["wall_s"], 3), "split_s": split,
            "wall_s_runs": [round(r["wall_s"], 3) for r in runs],
            "peak_rss_mib_runs": [round(r["peak_rss_mib"], 1) for r in runs],
            "wall_note": f"the median of {SCALE_RUNS} fresh-process runs; its split and peak memory",
            "decode_threads_busy_s": threads,
            "split_note": "split: the main thread's time in each part; 'decode' is its wait for the "
                          "images, which two reader threads decode (PNG, sRGB table, Gaussian "
                          "level) while visibility runs: decode_threads_busy_s is their summed time",
            "texel_map_read_s": round(tim.get("texel_map", 0.0), 3),
            "texel_map_build_or_read_in_parent_s": round(build, 3),
            "peak_rss_mib": round(timed["peak_rss_mib"], 1), "exr_mib": round(timed["exr_bytes"] / 2**20, 1),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "targets": {"wall_s_max": 20, "peak_rss_mib_max": 6144}}


def main() -> None:
    which = sys.argv[1:] or ["peer", "scale"]
    res: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench_texture_") as td:
        if "peer" in which:
            res["peer"] = bench_peer(Path(td))
        if "scale" in which:
            res["scale"] = bench_scale(Path(td))
    res["peak_rss_mib_parent"] = round(peak_rss_mib(), 1)
    write("texture", res)


if __name__ == "__main__":
    main()
