"""Workspaces: ``workspace.toml`` parsing and validation, and ``init``.

A workspace is a folder holding ``workspace.toml``::

    [workspace]
    store = "store"          # folder (relative to this file) or s3://bucket/prefix
    executor = "process"     # serial | process | dask
    workers = 0              # 0 = all cores

    [rigs.<rig_id>]
    session = "path"         # calibration session folder (raw input "session")
    rig_dir = "path"         # or an exported rig (COLMAP text / rig.json) to import
    intrinsics = "path"      # a previous rig whose intrinsics calibrate holds fixed

    [subjects.<subject_id>]
    capture = "path"         # subject capture folder
    rig = "<rig_id>"
    meshes = "path"          # external per-frame meshes: textured from these (absent: tracked)
    registration = "path"    # first-frame registered mesh
    template = "path"        # template package folder (docs/template-format.md)
    gt_textures = "path"     # synthetic captures: true textures (texture QA only)
    gt_tracking = "path"     # synthetic captures: gt/tracking.npz (track QA only)

    [dataset]                # the dataset-level stages (export): every subject together
    name = "dataset"         # its owner id (refs dataset/<name>/<stage>)
    template = "path"        # template package for them (default: the bundled ICT)

    [stages.<stage>]         # config overrides for every subject / rig / the dataset
    key = value
    [subjects.<subject_id>.stages.<stage>]   # overrides for one subject

Every error names the file, the key, what was expected and what was found.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from capture_pipeline.errors import ConfigError

RIG_RAW_KINDS = ("session", "rig_dir", "intrinsics")
DATASET_RAW_KINDS = ("template",)
SUBJECT_RAW_KINDS = ("capture", "meshes", "registration", "template", "gt_textures", "gt_tracking")
EXECUTORS = ("serial", "process", "dask")
FILENAME = "workspace.toml"


@dataclass
class Owner:
    """A rig or a subject: its raw input locations and config overrides."""

    level: str
    id: str
    raws: dict[str, Path] = field(default_factory=dict)
    rig: str | None = None
    overrides: dict[str, dict] = field(default_factory=dict)


@dataclass
class Workspace:
    root: Path
    store_url: str
    executor: str = "process"
    workers: int = 0
    rigs: dict[str, Owner] = field(default_factory=dict)
    subjects: dict[str, Owner] = field(default_factory=dict)
    stage_overrides: dict[str, dict] = field(default_factory=dict)
    source: str = ""
    dataset: Owner = field(default_factory=lambda: Owner("dataset", "dataset"))

    @property
    def log_dir(self) -> Path:
        return self.root / "logs"

    @property
    def report_dir(self) -> Path:
        return self.root / "reports"

    def overrides_for(self, owner: Owner, stage: str) -> dict:
        out = dict(self.stage_overrides.get(stage, {}))
        out.update(owner.overrides.get(stage, {}))
        return out


def _expect_table(v, where: str) -> dict:
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: expected a table, found {type(v).__name__} {v!r}")
    return v


def _expect_str(v, where: str) -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{where}: expected a non-empty string, found {v!r}")
    return v


def load(path: str | os.PathLike, check_paths: bool = True) -> Workspace:
    """Parse and validate a workspace (a folder or its ``workspace.toml``)."""
    p = Path(path)
    if p.is_dir() or (not p.exists() and p.suffix != ".toml"):
        p = p / FILENAME
    if not p.exists():
        raise ConfigError(f"{p}: no workspace here (create one with `capture-pipeline init {p.parent}`)")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not UTF-8 text") from None
    root = p.parent.absolute()
    f = str(p)
    known = {"workspace", "rigs", "subjects", "stages", "dataset"}
    for k in data:
        if k not in known:
            raise ConfigError(f"{f}: unknown top-level key '{k}'; expected one of {sorted(known)}")
    ws_t = _expect_table(data.get("workspace", {}), f"{f} [workspace]")
    for k in ws_t:
        if k not in ("store", "executor", "workers"):
            raise ConfigError(f"{f} [workspace]: unknown key '{k}'; expected store, executor or workers")
    store = _expect_str(ws_t.get("store", "store"), f"{f} [workspace].store")
    store_url = store if "://" in store else str((root / store).absolute())
    executor = _expect_str(ws_t.get("executor", "process"), f"{f} [workspace].executor")
    if executor not in EXECUTORS:
        raise ConfigError(f"{f} [workspace].executor: expected one of {', '.join(EXECUTORS)}, found '{executor}'")
    workers = ws_t.get("workers", 0)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ConfigError(f"{f} [workspace].workers: expected an integer >= 0, found {workers!r}")
    ws = Workspace(root=root, store_url=store_url, executor=executor, workers=workers, source=f)

    def raw_path(v, where: str) -> Path:
        rp = Path(_expect_str(v, where))
        rp = rp if rp.is_absolute() else root / rp
        if check_paths and not rp.exists():
            raise ConfigError(f"{where}: path '{rp}' does not exist")
        return rp

    for rid, t in _expect_table(data.get("rigs", {}), f"{f} [rigs]").items():
        t = _expect_table(t, f"{f} [rigs.{rid}]")
        o = Owner("rig", rid)
        for k, v in t.items():
            where = f"{f} [rigs.{rid}].{k}"
            if k in RIG_RAW_KINDS:
                o.raws[k] = raw_path(v, where)
            elif k == "stages":
                o.overrides = {s: dict(_expect_table(c, f"{where}.{s}")) for s, c in _expect_table(v, where).items()}
            else:
                raise ConfigError(f"{where}: unknown key; expected one of {', '.join(RIG_RAW_KINDS)}, stages")
        if "session" not in o.raws and "rig_dir" not in o.raws:
            raise ConfigError(f"{f} [rigs.{rid}]: expected 'session' (a calibration session folder) or 'rig_dir'")
        ws.rigs[rid] = o
    for sid, t in _expect_table(data.get("subjects", {}), f"{f} [subjects]").items():
        t = _expect_table(t, f"{f} [subjects.{sid}]")
        o = Owner("subject", sid)
        for k, v in t.items():
            where = f"{f} [subjects.{sid}].{k}"
            if k in SUBJECT_RAW_KINDS:
                o.raws[k] = raw_path(v, where)
            elif k == "rig":
                o.rig = _expect_str(v, where)
                if o.rig not in ws.rigs:
                    raise ConfigError(f"{where}: expected one of the rigs {sorted(ws.rigs)}, found '{o.rig}'")
            elif k == "stages":
                o.overrides = {s: dict(_expect_table(c, f"{where}.{s}")) for s, c in _expect_table(v, where).items()}
            else:
                raise ConfigError(f"{where}: unknown key; expected one of {', '.join(SUBJECT_RAW_KINDS)}, rig, stages")
        if "capture" not in o.raws:
            raise ConfigError(f"{f} [subjects.{sid}]: missing key 'capture' (the subject's capture folder)")
        ws.subjects[sid] = o
    ds = _expect_table(data.get("dataset", {}), f"{f} [dataset]")
    for k, v in ds.items():
        where = f"{f} [dataset].{k}"
        if k == "name":
            name = _expect_str(v, where)
            if not name.replace("_", "").replace("-", "").isalnum():
                raise ConfigError(f"{where}: expected letters, digits, '_' or '-', found {v!r}")
            ws.dataset.id = name
        elif k in DATASET_RAW_KINDS:
            ws.dataset.raws[k] = raw_path(v, where)
        else:
            raise ConfigError(f"{where}: unknown key; expected name or {', '.join(DATASET_RAW_KINDS)}")
    for s, c in _expect_table(data.get("stages", {}), f"{f} [stages]").items():
        ws.stage_overrides[s] = dict(_expect_table(c, f"{f} [stages.{s}]"))
    return ws


TEMPLATE = """\
# capture-pipeline workspace (see README.md, "Workspaces")
[workspace]
store = "store"        # or s3://bucket/prefix
executor = "process"   # serial | process | dask
workers = 0            # 0 = all cores

{rigs}{subjects}{stages}"""


def init(root: str | os.PathLike, rigs: dict[str, dict] | None = None,
         subjects: dict[str, dict] | None = None, force: bool = False,
         stages: dict[str, dict] | None = None) -> Path:
    """Create ``root/workspace.toml`` (refusing to overwrite unless ``force``); ``stages``
    gives per-stage config overrides (``{"texture": {"resolution": 1024}}``).  Every raw
    path must exist (a workspace that cannot run is not written)."""
    root = Path(root)
    p = root / FILENAME
    if p.exists() and not force:
        raise ConfigError(f"{p}: already exists (use --force to overwrite)")
    for level, owners, kinds in (("rigs", rigs, RIG_RAW_KINDS), ("subjects", subjects, SUBJECT_RAW_KINDS)):
        for oid, t in (owners or {}).items():
            for k, v in t.items():
                if k in kinds and not Path(v).exists():
                    raise ConfigError(f"{p}: not written: [{level}.{oid}].{k} (--{k.replace('_', '-')}):"
                                      f" path '{v}' does not exist")
    root.mkdir(parents=True, exist_ok=True)

    def q(v: str) -> str:
        return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'

    rtxt = ""
    for rid, t in (rigs or {}).items():
        rtxt += f"[rigs.{rid}]\n" + "".join(f"{k} = {q(v)}\n" for k, v in t.items()) + "\n"
    if not rigs:
        rtxt = '# [rigs.rig01]\n# session = "path/to/calibration_session"\n\n'
    stxt = ""
    for sid, t in (subjects or {}).items():
        stxt += f"[subjects.{sid}]\n" + "".join(f"{k} = {q(v)}\n" for k, v in t.items()) + "\n"
    if not subjects:
        stxt = ('# [subjects.subj01]\n# capture = "path/to/capture"\n# rig = "rig01"\n'
                '# meshes = "path/to/meshes"\n# gt_textures = "path/to/gt/textures"\n\n')
    def val(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return q(v)

    gtxt = ""
    for name, t in (stages or {}).items():
        gtxt += f"[stages.{name}]\n" + "".join(f"{k} = {val(v)}\n" for k, v in t.items()) + "\n"
    if not stages:
        gtxt = "# [stages.texture]\n# resolution = 2048\n"
    p.write_text(TEMPLATE.format(rigs=rtxt, subjects=stxt, stages=gtxt))
    return p
