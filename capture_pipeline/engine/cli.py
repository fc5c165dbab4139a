"""The ``capture-pipeline`` command line.

Workspace commands: ``init``, ``run``, ``status``, ``report``; store commands: ``show``,
``checkout``, ``verify``, ``gc``; stages on their own: ``ingest``, ``calibrate``,
``texture``, ``blend``, ``align``; the simulator: ``synth``.  Every :class:`PipelineError` is caught here,
printed as one line and turned into its exit code (2 for bad config or input).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
from pathlib import Path
from typing import List, Optional

import typer

from capture_pipeline.errors import ConfigError, PipelineError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="LightStage captures -> 4D talking-head datasets (content-addressed stages).")

StoreOpt = typer.Option(None, "--store", help="store folder or s3:// URL (default: workspace's, or "
                        "$CAPTURE_PIPELINE_STORE, or ~/.cache/capture-pipeline/store)")
SetOpt = typer.Option(None, "--set", help="config KEY=VALUE (the command's stage, or the one stage it runs "
                                           "that has KEY) or STAGE.KEY=VALUE for any stage the command runs")


def _echo(msg: str) -> None:
    typer.echo(msg)


def _store(url: Optional[str]):
    from capture_pipeline.engine.standalone import default_store_url
    from capture_pipeline.store import Store

    return Store(url or default_store_url())


def _ws_store(workspace: Optional[Path], store: Optional[str]):
    if workspace is not None:
        from capture_pipeline.engine import workspace as wsmod
        from capture_pipeline.store import Store

        ws = wsmod.load(workspace, check_paths=False)
        return Store(store or ws.store_url)
    return _store(store)


# ------------------------------------------------------------------ workspace commands
@app.command()
def init(root: Path = typer.Argument(..., help="workspace folder to create"),
         session: Optional[Path] = typer.Option(None, help="a rig calibration session folder (rig 'rig01')"),
         capture: Optional[Path] = typer.Option(None, help="a subject capture folder (subject 'subj01')"),
         meshes: Optional[Path] = typer.Option(None, help="an external mesh sequence for that subject"),
         rig_dir: Optional[Path] = typer.Option(None, "--rig-dir",
                                                help="an exported rig to import instead of calibrating"),
         gt_textures: Optional[Path] = typer.Option(
             None, "--gt-textures", help="ground-truth textures <frame>.exr for that subject (a synthetic "
             "capture's OUT/gt/textures): the texture report adds error maps and PSNR/SSIM"),
         template: Optional[Path] = typer.Option(
             None, "--template", help="a template package for that subject (docs/template-format.md; "
             "default: the bundled ICT template): track, blend and align read it"),
         force: bool = typer.Option(False, help="overwrite an existing workspace.toml")):
    """Create a workspace (workspace.toml) and say what to run next."""
    from capture_pipeline.engine import workspace as wsmod

    rigs, subjects = {}, {}
    if session or rig_dir:
        rigs["rig01"] = {k: str(Path(v).absolute()) for k, v in (("session", session), ("rig_dir", rig_dir)) if v}
    if capture:
        subjects["subj01"] = {"capture": str(capture.absolute())}
        if rigs:
            subjects["subj01"]["rig"] = "rig01"
        if meshes:
            subjects["subj01"]["meshes"] = str(meshes.absolute())
        if gt_textures:
            subjects["subj01"]["gt_textures"] = str(gt_textures.absolute())
        if template:
            subjects["subj01"]["template"] = str(template.absolute())
    elif meshes or gt_textures or template:
        which = "meshes" if meshes else "gt-textures" if gt_textures else "template"
        raise ConfigError(f"init: --{which} belongs to a subject: expected --capture too")
    p = wsmod.init(root, rigs, subjects, force=force)
    _echo(f"wrote {p}\nnext: capture-pipeline run --workspace {root}")


def _runner(workspace: Path, executor: Optional[str], workers: Optional[int], scheduler: Optional[str],
            progress: bool = True):
    from capture_pipeline.engine import workspace as wsmod
    from capture_pipeline.engine.events import EventLog
    from capture_pipeline.engine.executors import NAMES, make_executor
    from capture_pipeline.engine.runner import Runner

    if executor is not None and executor not in NAMES:
        raise ConfigError(f"--executor: expected one of {', '.join(NAMES)}, found '{executor}'")
    ws = wsmod.load(workspace)
    ex = make_executor(executor or ws.executor, workers if workers is not None else ws.workers, scheduler)
    ev = EventLog(ws.log_dir / "events.jsonl", progress=None if progress else False)
    return Runner(ws, executor=ex, events=ev)


@app.command()
def run(workspace: Path = typer.Option(..., "--workspace", "-w", help="workspace folder"),
        subject: Optional[List[str]] = typer.Option(None, "--subject", "-s", help="only these subjects (repeatable)"),
        until: Optional[str] = typer.Option(None, help="run this stage and what it needs"),
        only: Optional[str] = typer.Option(None, help="run only this stage (its inputs must be done)"),
        force: Optional[List[str]] = typer.Option(None, help="recompute this stage even if cached (repeatable)"),
        executor: Optional[str] = typer.Option(None, help="serial | process | dask"),
        scheduler: Optional[str] = typer.Option(None, help="Dask scheduler address (else a LocalCluster)"),
        workers: Optional[int] = typer.Option(None, help="worker processes (0 = all cores)")):
    """Run what is missing, in topological order; cache hits are skipped."""
    r = _runner(workspace, executor, workers, scheduler)
    # validate names before anything runs
    for name in [until, only, *(force or [])]:
        if name is not None and name not in r.stages:
            raise ConfigError(f"unknown stage '{name}'; known stages: {', '.join(sorted(r.stages))}")
    try:
        done = r.run(subjects=subject or None, until=until, only=only, force=tuple(force or ()))
    finally:
        r.executor.close()
    hits = sum(1 for e in r.events.events if e["event"] == "cache_hit")
    _echo(f"{len(done)} node(s) done ({hits} cached); log: {r.events.path}")


@app.command()
def export(workspace: Path = typer.Option(..., "--workspace", "-w", help="workspace folder"),
           out: Optional[Path] = typer.Option(None, help="where the package goes (default: WORKSPACE/export)"),
           stage: str = typer.Option("export", help="the dataset-level stage whose artifact is the package"),
           executor: Optional[str] = typer.Option(None, help="serial | process | dask"),
           scheduler: Optional[str] = typer.Option(None, help="Dask scheduler address (else a LocalCluster)"),
           workers: Optional[int] = typer.Option(None, help="worker processes (0 = all cores)")):
    """Run every subject up to the dataset's export (what is missing only), then write the
    package's files to OUT, each hashed while it is written."""
    from capture_pipeline.store.checkout import checkout as do_checkout

    r = _runner(workspace, executor, workers, scheduler)
    if stage not in r.stages or r.stages[stage].level != "dataset":
        known = sorted(n for n, s in r.stages.items() if s.level == "dataset")
        raise ConfigError(f"--stage {stage}: not a dataset-level stage; expected one of {', '.join(known)}")
    try:
        r.run(until=stage)
    finally:
        r.executor.close()
    ref = f"dataset/{r.ws.dataset.id}/{stage}"
    target = (out if out is not None else r.ws.root / "export").absolute()
    # a new package replaces the old one whole: no file of an earlier export (a subject since
    # dropped) lingers beside it
    fresh, old = target.with_name(target.name + ".new"), target.with_name(target.name + ".old")
    for p in (fresh, old):
        shutil.rmtree(p, ignore_errors=True)
    files = do_checkout(r.store.view(r.store.resolve(ref)), fresh, label=ref)
    if target.exists():
        os.replace(target, old)
    os.replace(fresh, target)
    shutil.rmtree(old, ignore_errors=True)
    _echo(f"{ref}: {len(files)} file(s) written to {target}")
    for sub in ("textalker", "vocaset", "shards"):
        if (target / sub).is_dir():
            _echo(f"  {target / sub}")


@app.command()
def status(workspace: Path = typer.Option(..., "--workspace", "-w"),
           subject: Optional[List[str]] = typer.Option(None, "--subject", "-s")):
    """Per rig/subject and stage: done (cache hit), stale, corrupt (its manifest) or missing, with ids."""
    from rich.console import Console
    from rich.table import Table

    r = _runner(workspace, "serial", 1, None, progress=False)
    t = Table(title=f"status of {workspace}")
    for c in ("owner", "stage", "status", "artifact"):
        t.add_column(c)
    colours = {"done": "green", "stale": "yellow", "corrupt": "red", "failed": "red", "missing": "red"}
    for s in r.status(subject or None):
        t.add_row(f"{s.node.level}/{s.node.owner}", s.node.stage,
                  f"[{colours.get(s.status, 'white')}]{s.status}[/]", (s.artifact_id or "-")[:16])
    Console(width=120).print(t)


# ------------------------------------------------------------------ store commands
@app.command()
def show(ref: str = typer.Argument(..., help="ref name (subject/<id>/<stage>) or artifact id"),
         workspace: Optional[Path] = typer.Option(None, "--workspace", "-w"), store: Optional[str] = StoreOpt):
    """Print an artifact's manifest."""
    st = _ws_store(workspace, store)
    aid = st.resolve(ref)
    m = st.get_manifest(aid)
    _echo(json.dumps({"id": aid, **m}, indent=2, sort_keys=True))


@app.command()
def checkout(ref: str, out: Path, workspace: Optional[Path] = typer.Option(None, "--workspace", "-w"),
             store: Optional[str] = StoreOpt,
             repair: bool = typer.Option(False, help="when a member is corrupt or missing: delete it (and the"
                                         " action entries that would serve it), rerun the workspace (-w) and"
                                         " check out again")):
    """Write an artifact's members out as ordinary files (EXR, PNG, OBJ, JSON, npy), each one
    hashed while it is written; nothing is written when any member is corrupt."""
    from capture_pipeline.errors import CorruptError, StoreError
    from capture_pipeline.store.checkout import checkout as do_checkout
    from capture_pipeline.store.checkout import repair_artifact

    st = _ws_store(workspace, store)
    aid = st.resolve(ref)
    label = ref if ref != aid else None
    try:
        files = do_checkout(st.view(aid), out, label=label)
    except CorruptError as exc:
        if not repair:
            msg = str(exc) if label is None or label in str(exc) else f"{label}: {exc}"
            hint = "'checkout --repair -w WORKSPACE'" if workspace is None else "'checkout --repair'"
            raise CorruptError(f"{msg}; {hint} recomputes it") from None
        for line in repair_artifact(st, aid, label):
            _echo(line)
        if workspace is None:
            raise StoreError(f"checkout {ref}: deleted what was corrupt; rerun the workspace that made it"
                             " (or pass --workspace) to recompute it, then check out again") from None
        r = _runner(workspace, None, None, None)
        try:
            done = r.run()
        finally:
            r.executor.close()
        _echo(f"recomputed: {len(done)} node(s) done; log: {r.events.path}")
        aid = st.resolve(ref)
        files = do_checkout(st.view(aid), out, label=label)
    _echo(f"{len(files)} file(s) written to {out}")


@app.command()
def verify(workspace: Optional[Path] = typer.Option(None, "--workspace", "-w"), store: Optional[str] = StoreOpt,
           sample: Optional[int] = typer.Option(None, help="re-hash only N randomly chosen blobs"),
           repair: bool = typer.Option(False, help="delete corrupt blobs and the action entries that would serve"
                                       " an incomplete artifact, so the next run recomputes them")):
    """Re-hash blobs and report every corrupt or missing one with the artifact and member it
    belongs to (exit 1 if any, or with --repair if something could not be repaired)."""
    from capture_pipeline.store.verify import repair as do_repair
    from capture_pipeline.store.verify import verify as do_verify

    st = _ws_store(workspace, store)
    rep = do_verify(st, sample=sample)
    for p in rep.problems:
        _echo(p.line())
    _echo(f"checked {rep.checked} blob(s): {len(rep.missing)} missing, {len(rep.corrupt)} corrupt,"
          f" {len(rep.changed_raw)} raw file(s) changed")
    if rep.ok:
        return
    if not repair:
        raise typer.Exit(1)
    fixed = do_repair(st, rep)
    for line in fixed.deleted:
        _echo(line)
    for line in fixed.failed:
        _echo(line)
    if not fixed.ok:
        raise typer.Exit(1)
    _echo(f"repaired: deleted {len(fixed.deleted)} item(s); the next run recomputes what needed them")


@app.command()
def gc(workspace: Optional[Path] = typer.Option(None, "--workspace", "-w"), store: Optional[str] = StoreOpt,
       yes: bool = typer.Option(False, "--yes", help="really delete (default: dry run)")):
    """Mark from refs, sweep the rest (dry run unless --yes)."""
    from capture_pipeline.store.gc import gc as do_gc

    st = _ws_store(workspace, store)
    r = do_gc(st, dry_run=not yes)
    verb = "would delete" if r.dry_run else "deleted"
    _echo(f"{verb} {r.objects} object(s) ({r.bytes} bytes), {r.actions} action entr(ies),"
          f" {r.temp_files} temp file(s)")


@app.command("stages")
def list_stages():
    """List the registered stages, their inputs and config fields."""
    import dataclasses

    from capture_pipeline.engine import registry

    for name, st in registry.all_stages().items():
        ins = ", ".join(getattr(i, "kind", None) and f"raw:{i.kind}" or f"{i.name}<-{'|'.join(i.sources)}"
                        for i in st.inputs)
        _echo(f"{name} (v{st.version}, {st.level}{', chunked' if st.chunked else ''}): {ins}")
        for f in dataclasses.fields(st.config):
            _echo(f"    {f.name} = {f.default!r}  {f.metadata.get('doc', '')}")


# ------------------------------------------------------------------ stages on their own
def _parse_set(items: Optional[List[str]], stage: str) -> dict:
    """``--set KEY=VALUE`` / ``--set STAGE.KEY=VALUE`` items (TOML values, else strings),
    kept as given for :func:`capture_pipeline.engine.standalone.resolve_settings`, which
    places each in the stage it configures once the command's stages are known."""
    from capture_pipeline.engine.standalone import COMMAND_LINE

    out: dict = {}
    for it in items or []:
        if "=" not in it:
            raise ConfigError(f"--set {it}: expected KEY=VALUE or STAGE.KEY=VALUE")
        k, v = it.split("=", 1)
        try:
            import tomllib

            val = tomllib.loads(f"x = {v}")["x"]
        except Exception:
            val = v
        out[k.strip()] = val
    return {COMMAND_LINE: out} if out else {}


def _standalone(stage: str, raws: dict, out: Optional[Path], store: Optional[str],
                overrides: dict, force: bool = False, exclude: tuple[str, ...] = ()) -> None:
    from capture_pipeline.engine.events import EventLog
    from capture_pipeline.engine.executors import make_executor
    from capture_pipeline.engine.standalone import run_standalone
    from capture_pipeline.report.data import page_for
    from capture_pipeline.store.checkout import checkout as do_checkout

    st = _store(store)
    ex = make_executor("process")
    try:
        view, runner = run_standalone(stage, raws, store=st, overrides=overrides, executor=ex,
                                      events=EventLog(None), force=(stage,) if force else ())
    finally:
        ex.close()
    hit = any(e["event"] == "cache_hit" and e["node"].endswith("/" + stage) for e in runner.events.events)
    m = view.manifest
    for k, mt in m.get("qa", {}).get("metrics", {}).items():
        if mt.get("headline") or mt.get("ok") is False:
            flag = "" if mt.get("ok") is not False else "  <-- exceeds threshold"
            _echo(f"  {k}: {mt['value']} {mt.get('unit', '')}{flag}")
    _echo(f"{stage}: artifact {view.id[:16]} ({'cache hit' if hit else 'computed'}), store {st.url}")
    if out is not None:
        from capture_pipeline.report.html import render_single

        files = do_checkout(view, out, exclude=exclude)
        page = page_for(st, "subject" if runner.stages[stage].level == "subject" else "rig",
                        "adhoc", stage, "done", view.id)
        idx = render_single(page, out / "report")
        _echo(f"{len(files)} file(s) written to {out}; report: {idx}")


@app.command()
def ingest(capture_dir: Path, out: Optional[Path] = typer.Option(None, help="write the artifact's files here"),
           store: Optional[str] = StoreOpt, set_: Optional[List[str]] = SetOpt):
    """Validate a capture folder and index it (report; cache hit the second time)."""
    _standalone("ingest", {"capture": capture_dir}, out, store, _parse_set(set_, "ingest"))


@app.command()
def calibrate(session_dir: Path, out: Path = typer.Option(..., help="write the rig's exports and report here"),
              intrinsics: Optional[Path] = typer.Option(
                  None, help="a previous rig (rig.json, a COLMAP text model or a Metashape cameras.xml, as "
                  "import_rig reads) whose cameras' intrinsics are held fixed: only the poses are solved"),
              store: Optional[str] = StoreOpt, set_: Optional[List[str]] = SetOpt):
    """Calibrate a rig from a calibration session folder."""
    raws = {"session": session_dir, **({"intrinsics": intrinsics} if intrinsics is not None else {})}
    _standalone("calibrate", raws, out, store, _parse_set(set_, "calibrate"))


@app.command()
def texture(capture_dir: Path, rig: Path = typer.Option(..., help="rig folder (COLMAP text model or rig.json)"),
            meshes: Path = typer.Option(..., help="folder of per-frame OBJ/PLY meshes in the template topology"),
            out: Path = typer.Option(..., help="output folder (one EXR + PNG preview per frame)"),
            resolution: Optional[int] = typer.Option(None, help="texture size (512 ... 8192)"),
            frames: Optional[str] = typer.Option(None, help="frame range A:B (B exclusive)"),
            gt_textures: Optional[Path] = typer.Option(
                None, "--gt-textures", help="ground-truth textures <frame>.exr (synthetic captures' gt/textures):"
                " adds an error map and PSNR/SSIM to the report"),
            texel_map: bool = typer.Option(False, "--texel-map", help="also write the shared texel map "
                                           "texel_map.npz under OUT (55 MB at 2048, 207 MB at 4096; it "
                                           "stays in the store either way)"),
            store: Optional[str] = StoreOpt, set_: Optional[List[str]] = SetOpt):
    """Project the views into the template's UV layout for every frame."""
    ov = _parse_set(set_, "texture")
    t = ov.setdefault("texture", {})
    if resolution is not None:
        t["resolution"] = resolution
    if frames is not None:
        t["frames"] = _frames(frames)
    raws = {"capture": capture_dir, "rig_dir": rig, "meshes": meshes, "gt_textures": gt_textures}
    _standalone("texture", raws, out, store, ov, exclude=() if texel_map else ("texel_map.npz",))


def _frames(frames: Optional[str]) -> Optional[list]:
    if frames is None:
        return None
    try:
        a, b = (int(x) for x in frames.split(":"))
    except ValueError:
        raise ConfigError(f"--frames {frames}: expected A:B with integers") from None
    return [a, b]


@app.command()
def track(capture_dir: Path, rig: Path = typer.Option(..., help="rig folder (COLMAP text model or rig.json)"),
          out: Path = typer.Option(..., help="output folder (the mesh sequence, poses, blink weights, report)"),
          frames: Optional[str] = typer.Option(None, help="frame range A:B (B exclusive)"),
          template: Optional[Path] = typer.Option(None, help="template package folder (default: the bundled "
                                                               "ICT head; docs/template-format.md)"),
          gt: Optional[Path] = typer.Option(None, "--gt", help="synthetic captures: the simulator's gt/ folder "
                                                                "(or its tracking.npz): adds the error per frame "
                                                                "and on the template to the report"),
          store: Optional[str] = StoreOpt, set_: Optional[List[str]] = SetOpt):
    """Track the capture: one mesh per frame in the template's topology."""
    ov = _parse_set(set_, "track")
    fr = _frames(frames)
    if fr is not None:
        ov.setdefault("track", {})["frames"] = fr
    if gt is not None and gt.is_dir():
        gt = gt / "tracking.npz"
    _standalone("track", {"capture": capture_dir, "rig_dir": rig, "template": template, "gt_tracking": gt},
                out, store, ov)


TemplateOpt = typer.Option(None, "--template", help="template package folder (docs/template-format.md; "
                           "default: the bundled ICT template)")


@app.command()
def blend(capture_dir: Path, rig: Path = typer.Option(..., help="rig folder (COLMAP text model or rig.json)"),
          meshes: Optional[Path] = typer.Option(None, help="folder of per-frame OBJ/PLY meshes in the template "
                                                "topology (default: the track stage's meshes of the capture)"),
          out: Path = typer.Option(..., help="output folder (one complete EXR + PNG preview per frame)"),
          template: Optional[Path] = TemplateOpt,
          resolution: Optional[int] = typer.Option(None, help="texture size (512 ... 8192)"),
          frames: Optional[str] = typer.Option(None, help="frame range A:B (B exclusive)"),
          store: Optional[str] = StoreOpt, set_: Optional[List[str]] = SetOpt):
    """Complete every frame's texture: template alpha x coverage, the template albedo toned to
    the subject, multi-band blended (textures the frames first, or reuses them from the store)."""
    ov = _parse_set(set_, "blend")
    t = {}
    if resolution is not None:
        t["resolution"] = resolution
    if frames is not None:
        t["frames"] = _frames(frames)
    if t:
        ov["texture"] = t
    raws = {"capture": capture_dir, "rig_dir": rig, "meshes": meshes, "template": template}
    _standalone("blend", raws, out, store, ov)


@app.command()
def align(capture_dir: Optional[Path] = typer.Argument(None, help="a capture to track (with --rig) when no "
                                                               "--meshes are given"),
          meshes: Optional[Path] = typer.Option(None, help="folder of per-frame OBJ/PLY meshes in the template "
                                                "topology"),
          rig: Optional[Path] = typer.Option(None, help="rig folder, to track the capture"),
          out: Path = typer.Option(..., help="output folder (aligned mesh sequence, head pose, residuals)"),
          template: Optional[Path] = TemplateOpt,
          scale: bool = typer.Option(False, "--scale", help="fit a scale per frame too (similarity)"),
          store: Optional[str] = StoreOpt, set_: Optional[List[str]] = SetOpt):
    """Align every frame's mesh rigidly to the template's canonical frame; keep the head pose."""
    ov = _parse_set(set_, "align")
    if scale:
        ov.setdefault("align", {})["scale"] = True
    if meshes is None and (capture_dir is None or rig is None):
        raise ConfigError("align: give --meshes DIR, or a CAPTURE_DIR with --rig RIG to track it")
    raws = {"meshes": meshes, "template": template, "capture": capture_dir, "rig_dir": rig if meshes is None else None}
    _standalone("align", raws, out, store, ov)


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    try:
        app()  # click handles usage errors itself (exit status 2)
    except PipelineError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(exc.exit_code)


if __name__ == "__main__":
    main()
