"""The stage contract: what a stage module declares and what it gets and returns.

A stage module holds a frozen, documented ``Config`` dataclass, a ``VERSION`` string
(bump it whenever results change) and a pure ``run(inputs, config) -> Result``; it
registers itself with :func:`capture_pipeline.engine.registry.register`.  The runner does all
I/O: stages receive :class:`Inputs` (read-only views of input artifacts and raw input
folders, addressed by member name or relative file name, never by path) and return a
:class:`Result` (arrays, JSON, encoded files, QA metrics, tables and figures) that the
runner turns into an artifact.

Chunked stages (``Chunked``) map over frame ranges: the runner calls ``run_chunk`` once
per chunk (possibly in another process or on another machine, with only artifact ids
and the range passed along) and ``finalize`` once with views of all chunk artifacts.

Bytes that depend on content alone and are costly to build (the texture stage's texel
map of a UV layout) go through ``inputs.memo`` (:class:`Memo`): built once per content
key, shared by every task and process, and referenced from a Result with
:meth:`Result.memo`.  A stage never sees the store.
"""

from __future__ import annotations

import dataclasses
import io
import json
from dataclasses import dataclass, field
from typing import Any, Callable, Literal, Protocol

import blake3
import numpy as np

from capture_pipeline.errors import ConfigError

Level = Literal["rig", "subject", "dataset"]


# ---------------------------------------------------------------- declarations

@dataclass(frozen=True)
class Input:
    """An input slot filled by the output of another stage.

    ``sources`` lists candidate stage names in order of preference; the runner takes the
    first one that can run for this rig/subject (e.g. ``("track", "import_meshes")``:
    tracked meshes when tracking exists and is configured, else an external sequence).
    A subject-level stage may name a rig-level stage: it gets the subject's rig's.

    ``per_subject`` (dataset-level stages): the slot is filled once per subject, by that
    subject's node of the first source that can run for it, as the slots
    ``<name>/<subject>`` (:meth:`Inputs.per_subject` gathers them).  The dataset's subjects
    are those for which every required per-subject slot has a source.
    """

    name: str
    sources: tuple[str, ...] = ()
    optional: bool = False
    per_subject: bool = False

    def __post_init__(self) -> None:
        if not self.sources:
            object.__setattr__(self, "sources", (self.name,))


@dataclass(frozen=True)
class Raw:
    """An input slot filled by a raw folder or file named in the workspace.

    ``kind`` is the workspace key (``capture``, ``session``, ``meshes``, ``rig_dir``,
    ``registration``, ``template``).  The runner hashes its files once (hash cache) and
    hands the stage a :class:`RawFolder`.
    """

    kind: str
    optional: bool = False

    @property
    def name(self) -> str:
        return self.kind


@dataclass(frozen=True)
class Chunked:
    """How a stage maps over frame chunks.

    ``n_frames(inputs, config)`` gives the frame count; ``run_chunk(inputs, config,
    frames)`` computes one ``range`` of frames and returns a Result whose member names
    are unique across chunks (e.g. ``textures/000123.exr``); ``finalize(inputs, config,
    chunks)`` gets :class:`ArtifactView` s of the chunk artifacts in frame order and
    returns the summary members and metrics.  The stage's artifact holds the union.

    ``carry``: the chunks run in frame order, each one given the previous chunk's
    artifact as the input slot :data:`PREVIOUS_CHUNK` (None for the first), so a chunk
    starts from the state its predecessor left (the track stage's last mesh).  That
    artifact's id is part of the chunk's action key: a killed run resumes at the first
    unfinished chunk, and the chain is the same bytes as an uninterrupted run.  Carried
    chunks of different nodes (subjects) still run in parallel.
    """

    n_frames: Callable[["Inputs", Any], int]
    run_chunk: Callable[["Inputs", Any, range], "Result"]
    finalize: Callable[["Inputs", Any, list["ArtifactView"]], "Result"] | None = None
    chunk_frames: int = 60
    carry: bool = False


#: The input slot through which a ``Chunked(carry=True)`` chunk sees its predecessor.
PREVIOUS_CHUNK = "previous_chunk"


@dataclass(frozen=True)
class Stage:
    """A registered stage.  ``run`` is required unless ``chunked`` is given."""

    name: str
    level: Level
    inputs: tuple[Input | Raw, ...]
    config: type
    version: str
    run: Callable[["Inputs", Any], "Result"] | None = None
    chunked: Chunked | None = None
    doc: str = ""
    module: str = ""
    #: Stages that stand in for this one: where any of them can run for an owner, this
    #: one runs there only when named (``--until`` / ``--only``) or consumed through a
    #: slot that chose it (e.g. ``track`` yields to ``import_meshes``: a subject that
    #: brings its own meshes is not tracked).
    yields_to: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if (self.run is None) == (self.chunked is None):
            raise TypeError(f"stage {self.name}: give exactly one of run= or chunked=")
        if not dataclasses.is_dataclass(self.config):
            raise TypeError(f"stage {self.name}: config must be a dataclass")
        if not self.config.__dataclass_params__.frozen:  # type: ignore[attr-defined]
            raise TypeError(f"stage {self.name}: config dataclass must be frozen")


# ---------------------------------------------------------------- configs

def config_to_dict(cfg: Any) -> dict:
    """A config dataclass as plain JSON types (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(cls: type, data: dict, where: str) -> Any:
    """Build a frozen config from overrides, checking names and types.

    ``where`` names the origin (``workspace.toml [stages.texture]``) for error messages.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"{where}: unknown key '{key}'; expected one of {sorted(fields)}")
        default = _default_of(fields[key])
        kwargs[key] = _coerce(value, default, f"{where}.{key}")
    try:
        cfg = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    return cfg


def _default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def _coerce(value: Any, default: Any, where: str) -> Any:
    if default is None:
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, found {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, found {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, found {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, found {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, found {value!r}")
        return tuple(value)
    return value


def field_doc(default: Any, doc: str, **kw: Any) -> Any:
    """``dataclasses.field`` with a ``doc`` string that the CLI and docs show."""
    return field(default=default, metadata={"doc": doc}, **kw)


# ---------------------------------------------------------------- what stages read

class ArtifactView(Protocol):
    """Read-only view of a stored artifact."""

    id: str
    manifest: dict

    @property
    def attrs(self) -> dict: ...
    def members(self) -> list[str]: ...
    def bytes(self, name: str) -> bytes: ...
    def array(self, name: str) -> np.ndarray: ...
    def json(self, name: str) -> Any: ...
    def blob(self, digest: str) -> bytes: ...


class RawFolder(Protocol):
    """Read-only view of a raw input folder (a capture, a session, a mesh sequence).

    Files are addressed by their POSIX path relative to the folder.  ``location`` is a
    human-readable origin used only in error messages.
    """

    id: str
    location: str

    def files(self) -> list[str]: ...
    def exists(self, rel: str) -> bool: ...
    def read_bytes(self, rel: str) -> bytes: ...
    def digest(self, rel: str) -> str: ...
    def size(self, rel: str) -> int: ...


@dataclass(frozen=True)
class Memoised:
    """Bytes a :class:`Memo` holds for a content key: their digest and size (what
    :meth:`Result.memo` references), a local file holding them when there is one (for
    memory-mapping), and :meth:`bytes`."""

    key: str
    digest: str
    size: int
    path: str | None = None
    read: Callable[[], bytes] = field(default=lambda: b"", repr=False, compare=False)

    def bytes(self) -> bytes:
        return self.read()


class Memo(Protocol):
    """Content-keyed bytes shared by every task, process and subject (``inputs.memo``).

    ``get(key, build, schema=, name=)`` returns the bytes stored for ``key`` (a 64-hex
    content digest that names everything they depend on, versions included), calling
    ``build()`` to make them only when they are not there yet; the runner's memo keeps
    them in the store as an artifact of ``schema`` with the one member ``name``.
    ``lookup(key)`` is the same without building.
    """

    def get(self, key: str, build: Callable[[], bytes], *, schema: str, name: str,
            attrs: dict | None = None, media_type: str = "") -> Memoised: ...
    def lookup(self, key: str) -> Memoised | None: ...


class LocalMemo:
    """Memoised bytes kept in this object (implements :class:`Memo`): the memo of Inputs
    built by hand, outside the runner (whose memo keeps them in the store)."""

    def __init__(self) -> None:
        self._held: dict[str, Memoised] = {}

    def lookup(self, key: str) -> Memoised | None:
        return self._held.get(key)

    def get(self, key: str, build: Callable[[], bytes], *, schema: str, name: str,
            attrs: dict | None = None, media_type: str = "") -> Memoised:
        m = self._held.get(key)
        if m is None:
            data = bytes(build())
            digest = blake3.blake3(data).hexdigest()  # the store's digest (store.hashing)
            m = self._held[key] = Memoised(key, digest, len(data), None, lambda: data)
        return m


class Inputs(dict):
    """``name -> ArtifactView | RawFolder | None`` for each declared slot, and the
    :class:`Memo` (the runner's; an in-process one for Inputs built by hand)."""

    rig_id: str | None = None
    subject_id: str | None = None

    def per_subject(self, name: str) -> dict[str, Any]:
        """A ``per_subject`` slot's views by subject id, in sorted order."""
        pre = name + "/"
        return {k[len(pre):]: self[k] for k in sorted(self) if k.startswith(pre)}

    @property
    def memo(self) -> Memo:
        m = self.__dict__.get("_memo")
        if m is None:
            m = self.__dict__["_memo"] = LocalMemo()
        return m

    @memo.setter
    def memo(self, memo: Memo) -> None:
        self.__dict__["_memo"] = memo


# ---------------------------------------------------------------- what stages return

@dataclass
class Metric:
    value: float | int | str | bool
    threshold: float | None = None
    compare: Literal["<=", ">=", "<", ">", "=="] = "<="
    unit: str = ""
    label: str = ""
    headline: bool = False

    @property
    def ok(self) -> bool | None:
        if self.threshold is None or not isinstance(self.value, (int, float)):
            return None
        v, t = float(self.value), self.threshold
        return {"<=": v <= t, ">=": v >= t, "<": v < t, ">": v > t, "==": v == t}[self.compare]


@dataclass
class Result:
    """What a stage returns.  Build it with the methods; the runner stores it."""

    schema: str
    schema_version: int = 1
    attrs: dict = field(default_factory=dict)
    _members: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    tables: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    def _add(self, name: str, entry: dict) -> None:
        if name in self._members:
            raise ValueError(f"member '{name}' added twice")
        if name.startswith("/") or ".." in name.split("/") or not name:
            raise ValueError(f"bad member name '{name}'")
        self._members[name] = entry

    def array(self, name: str, arr: np.ndarray, units: str = "") -> None:
        """Store an array (as ``.npy`` bytes; checked out as ``name.npy``)."""
        arr = np.ascontiguousarray(arr)
        if arr.dtype == object:
            raise TypeError(f"member '{name}': object arrays cannot be stored")
        buf = io.BytesIO()
        np.save(buf, arr, allow_pickle=False)
        self._add(name, {"kind": "array", "data": buf.getvalue(), "shape": list(arr.shape),
                         "dtype": arr.dtype.str, "units": units})

    def json(self, name: str, obj: Any) -> None:
        """Store a JSON document (canonical: sorted keys, no whitespace)."""
        data = json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                          allow_nan=False).encode()
        self._add(name, {"kind": "json", "data": data})

    def file(self, name: str, data: bytes, media_type: str = "") -> None:
        """Store encoded bytes (EXR, PNG, OBJ, WAV...); ``name`` carries the extension."""
        self._add(name, {"kind": "file", "data": bytes(data), "media_type": media_type})

    def ref(self, name: str, digest: str, size: int) -> None:
        """Reference a blob already known to the store (e.g. a raw file) without copying."""
        self._add(name, {"kind": "ref", "digest": digest, "size": int(size)})

    def memo(self, name: str, m: Memoised) -> None:
        """Reference memoised bytes (``inputs.memo.get``): a ``ref`` member, which keeps
        them (and their memo artifact) alive for ``gc`` while this artifact lives."""
        self.ref(name, m.digest, m.size)

    def metric(self, key: str, value: Any, *, threshold: float | None = None,
               compare: str = "<=", unit: str = "", label: str = "",
               headline: bool = False) -> None:
        if isinstance(value, (np.floating, np.integer, np.bool_)):
            value = value.item()
        self.metrics[key] = Metric(value, threshold, compare, unit, label, headline)  # type: ignore[arg-type]

    def table(self, key: str, rows: list[dict], caption: str = "") -> None:
        self.tables[key] = {"caption": caption, "rows": rows}

    def timing(self, key: str, seconds: float) -> None:
        """Record how long a part took.  Timings go to the run's event log (``chunk_done``
        / ``stage_end`` events), never into the artifact: artifacts must be the same bytes
        on every run, and wall time is not."""
        self.timings[key] = round(float(self.timings.get(key, 0.0)) + float(seconds), 4)

    def figure(self, key: str, png: bytes, caption: str = "") -> None:
        if not png.startswith(b"\x89PNG"):
            raise ValueError(f"figure '{key}' is not PNG bytes")
        self.figures[key] = {"caption": caption, "data": bytes(png)}
