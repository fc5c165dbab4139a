"""The project's training shards: WebDataset-style tar files of windows (issue 14).

A *window* is ``prev`` frames of context followed by ``window`` frames, T = prev + window
frames in all, capture frames ``start - prev .. start + window - 1`` at ``fps``, with:

- ``audio``: float32 ``(n,)`` mono PCM in [-1, 1] at ``sample_rate`` Hz, the samples of
  those T frames (:func:`audio_bounds`);
- ``offsets``: float32 ``(T, V, 3)`` mesh vertex offsets in mm, or None;
- ``motion``: float32 ``(T, S, S, 3)`` UV motion maps in mm, or None;
- ``textures``: uint8 ``(T, R, R, 3)`` RGB textures, or None.

:func:`encode_window` turns one window into WebDataset members (``<key>.<ext>`` -> bytes:
the key is everything before the first dot, e.g. ``subj01-000120.offsets.npy``),
:func:`decode_window` is its bit-exact inverse, :func:`pack_shards` writes samples into
deterministic tar shards plus ``index.json``, and :func:`iter_samples` reads a shard back
(:mod:`capture_pipeline.dataset` is the torch Dataset over them).  Everything here is pure:
bytes in, bytes out, no files.  The format for a trainer is docs/shards.md.

Audio convention (ingest's, docs/ARCHITECTURE.md): audio sample s belongs to frame
``floor(s * fps / sr)``, so frame f starts at sample ``ceil(f * sr / fps)``; computed in
integers.  A frame is not a whole number of samples in general (30 fps at 16 kHz is 533.33
samples a frame: frames hold 534, 533, 533, 534, ... samples), so windows of the same
length in frames differ in audio length by a sample; the JSON member gives each frame's
first sample.

Formats, all fixed so that the same window gives the same bytes: arrays are NPY format
version 1.0 (NumPy's ``numpy.lib.format``), little-endian, C order; textures are one PNG
(PNG Specification, 3rd edition, W3C 2025) per frame, written by
:func:`capture_pipeline.exchange.png.encode_png_up` (every row Up-filtered, one IDAT deflated
by libdeflate at a fixed level, no metadata chunks), or one NPY; the JSON member is
canonical (sorted keys, no whitespace, UTF-8, no NaN).  Tars are POSIX ustar (IEEE Std
1003.1-2017, "pax" utility, ustar Interchange Format) with mtime 0, uid/gid 0, empty
uname/gname, mode 0644, members in the given sample order and, within a sample, sorted by
name; each shard ends with the two zero blocks and is padded to a 10240-byte record.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Iterable, Iterator
from fractions import Fraction
from numbers import Integral, Rational
from typing import BinaryIO

import numpy as np

from capture_pipeline.errors import InputError

FORMAT = "capture-pipeline/window"
INDEX_FORMAT = "capture-pipeline/shards"
FORMAT_VERSION = 1
INDEX_NAME = "index.json"
#: the payloads a window can carry (besides its JSON), in member order
FIELDS = ("audio", "offsets", "motion", "textures")
#: libdeflate level of the texture PNGs: level 9 took 3.3-4.6x the time for at most 1.4% fewer
#: bytes (the template albedo + noise at 256 and 512: bench/results/shards.json, png_levels)
PNG_LEVEL = 6
TEXTURE_FORMATS = ("png", "npy")

_BLOCK = 512
_RECORD = 20 * _BLOCK  # tar's default blocking factor: the archive is padded to a record
_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_DTYPES = {"audio": "<f4", "offsets": "<f4", "motion": "<f4", "textures": "|u1"}
_UNITS = {"audio": "PCM in [-1, 1]", "offsets": "mm", "motion": "mm", "textures": "sRGB 8-bit codes"}


# ------------------------------------------------------------------ audio
def _fps(fps) -> Fraction:
    if isinstance(fps, bool) or not isinstance(fps, (Integral, Rational)) or fps <= 0:
        raise InputError(f"fps: expected a positive integer or Fraction, got {fps!r}")
    return Fraction(fps)


def audio_bounds(start_frame: int, stop_frame: int, fps, sample_rate: int) -> tuple[int, int]:
    """The audio samples ``[s0, s1)`` of frames ``[start_frame, stop_frame)``: frame f starts
    at sample ``ceil(f * sample_rate / fps)`` (sample s belongs to frame
    ``floor(s * fps / sample_rate)``), in integer arithmetic; ``fps`` an int or a Fraction
    (``Fraction(30000, 1001)``), counted from the audio of frame 0's start."""
    f = _fps(fps)
    for name, v in (("start_frame", start_frame), ("stop_frame", stop_frame), ("sample_rate", sample_rate)):
        if isinstance(v, bool) or not isinstance(v, Integral):
            raise InputError(f"{name}: expected an integer, got {v!r}")
    if start_frame < 0 or stop_frame < start_frame or sample_rate <= 0:
        raise InputError(f"audio_bounds: expected 0 <= start_frame <= stop_frame and sample_rate > 0, "
                         f"got frames [{start_frame}, {stop_frame}) at {sample_rate} Hz")
    num, den = sample_rate * f.denominator, f.numerator  # samples per frame = num / den

    def first(k: int) -> int:
        return -((-k * num) // den)  # ceil(k * num / den) in integers

    return first(int(start_frame)), first(int(stop_frame))


# ------------------------------------------------------------------ one window
def window_key(subject: str, start: int) -> str:
    """The sample key of ``subject``'s window starting at capture frame ``start``
    (``subj01-000120``): no dots, so WebDataset splits ``<key>.<ext>`` at the first dot."""
    if not isinstance(subject, str) or not _KEY.match(subject):
        raise InputError(f"subject: expected letters, digits, '_' or '-' (no dots), got {subject!r}")
    return f"{subject}-{int(start):06d}"


def _npy(a: np.ndarray, dtype: str) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a, dtype=np.dtype(dtype)), version=(1, 0),
                              allow_pickle=False)
    return buf.getvalue()


def _check(name: str, a, shape: tuple, dtype: str) -> np.ndarray:
    """``a`` as an array of ``dtype`` and ``shape`` (None entries: any size >= 1)."""
    a = np.asarray(a)
    if a.dtype != np.dtype(dtype):
        raise InputError(f"{name}: expected dtype {np.dtype(dtype).name}, got {a.dtype.name}")
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)) or 0 in a.shape:
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise InputError(f"{name}: expected shape {want}, got {a.shape}")
    return a


def encode_window(*, subject: str, start: int, prev: int, window: int, fps, sample_rate: int,
                  audio: np.ndarray, offsets: np.ndarray | None = None, motion: np.ndarray | None = None,
                  textures: np.ndarray | None = None, texture_format: str = "png",
                  extra: dict | None = None) -> dict[str, bytes]:
    """One window -> its WebDataset members ``{"<key>.<ext>": bytes}`` (module docstring).

    ``audio`` must hold exactly the samples :func:`audio_bounds` gives for frames
    ``[start - prev, start + window)``; ``texture_format`` ``"png"`` (one ``tex.<t:03d>.png``
    per frame, lossless) or ``"npy"`` (one ``textures.npy``); ``extra``: JSON-able metadata
    of the caller's (e.g. the template and what the offsets are relative to), stored under
    ``"extra"`` in the JSON member.
    """
    key = window_key(subject, start)
    for name, v, lo in (("start", start, 0), ("prev", prev, 0), ("window", window, 1)):
        if isinstance(v, bool) or not isinstance(v, Integral) or v < lo:
            raise InputError(f"{key}: {name}: expected an integer >= {lo}, got {v!r}")
    if start < prev:
        raise InputError(f"{key}: start {start} < prev {prev}: the context would begin before frame 0")
    if texture_format not in TEXTURE_FORMATS:
        raise InputError(f"{key}: texture_format: expected one of {TEXTURE_FORMATS}, got {texture_format!r}")
    f = _fps(fps)
    T = prev + window
    f0, f1 = start - prev, start + window
    s0, s1 = audio_bounds(f0, f1, f, sample_rate)
    audio = _check(f"{key}: audio", audio, (s1 - s0,), "float32")
    arrays = {"audio": audio}
    if offsets is not None:
        arrays["offsets"] = _check(f"{key}: offsets", offsets, (T, None, 3), "float32")
    if motion is not None:
        m = _check(f"{key}: motion", motion, (T, None, None, 3), "float32")
        if m.shape[1] != m.shape[2]:
            raise InputError(f"{key}: motion: expected square (T, S, S, 3) maps, got {m.shape}")
        arrays["motion"] = m
    if textures is not None:
        tx = _check(f"{key}: textures", textures, (T, None, None, 3), "uint8")
        if tx.shape[1] != tx.shape[2]:
            raise InputError(f"{key}: textures: expected square (T, R, R, 3) images, got {tx.shape}")
        arrays["textures"] = tx

    starts = [audio_bounds(0, k, f, sample_rate)[1] - s0 for k in range(f0, f1 + 1)]
    fields = {}
    out: dict[str, bytes] = {}
    for name, a in arrays.items():
        desc = {"dtype": np.dtype(_DTYPES[name]).name, "shape": list(a.shape), "unit": _UNITS[name]}
        if name == "textures" and texture_format == "png":
            from capture_pipeline.exchange.png import encode_png_up

            desc.update(encoding="png", members="tex.{:03d}.png", filter="up", deflate="libdeflate",
                        level=PNG_LEVEL)
            for t in range(T):
                out[f"{key}.tex.{t:03d}.png"] = encode_png_up(a[t], PNG_LEVEL)
        else:
            desc.update(encoding="npy", member=f"{name}.npy")
            out[f"{key}.{name}.npy"] = _npy(a, _DTYPES[name])
        fields[name] = desc
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "key": key, "subject": subject,
            "fps": [f.numerator, f.denominator], "start": int(start), "prev": int(prev), "window": int(window),
            "frames": [f0, f1], "sample_rate": int(sample_rate), "audio_samples": [s0, s1],
            "audio_frame_starts": starts, "fields": fields, "extra": extra if extra is not None else {}}
    try:
        out[f"{key}.json"] = canonical_json(meta)
    except (TypeError, ValueError) as e:
        raise InputError(f"{key}: extra: not canonical JSON ({e})") from None
    return dict(sorted(out.items()))


def canonical_json(obj) -> bytes:
    """Sorted keys, no whitespace, UTF-8, no NaN."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False).encode("utf-8")


def sample_key(member: str) -> str:
    """``subj01-000120.tex.004.png`` -> ``subj01-000120`` (WebDataset: up to the first dot
    of the base name)."""
    base = member.rsplit("/", 1)[-1]
    return member[: len(member) - len(base)] + base.split(".", 1)[0]


def decode_window(members: dict[str, bytes], fields: Iterable[str] | None = None,
                  where: str = "<window>") -> dict:
    """The inverse of :func:`encode_window`: ``{"key", "meta" (the JSON member), "audio",
    and "offsets" / "motion" / "textures" where present}`` as numpy arrays, bit-exact.
    ``fields``: the payloads to decode (default: all present; ``"audio"`` included only when
    named or by default).  Bad or missing members raise :class:`InputError` naming
    ``where`` (the shard) and the member."""
    jsons = [n for n in members if n == sample_key(n) + ".json"]
    if len(jsons) != 1:
        keys = sorted({sample_key(n) for n in members}) or ["?"]
        raise InputError(f"{where}: sample {keys[0]}: missing member {keys[0]}.json "
                         f"(found {sorted(members) or 'no members'})")
    jname = jsons[0]
    key = jname[:-5]
    try:
        meta = json.loads(members[jname])
        declared = meta["fields"]
        if meta.get("format") != FORMAT or not isinstance(declared, dict):
            raise ValueError(f"format {meta.get('format')!r}, expected {FORMAT!r}")
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"{where}: member {jname}: not a window's JSON ({e})") from None
    want = list(declared) if fields is None else list(fields)
    for name in want:
        if name not in FIELDS:
            raise InputError(f"{where}: fields: unknown field {name!r}, expected some of {FIELDS}")
        if name not in declared:
            raise InputError(f"{where}: sample {key}: has no {name} (it holds {sorted(declared)})")
    out = {"key": key, "meta": meta}
    for name in FIELDS:
        if name not in want:
            continue
        desc = declared[name]
        shape, dtype = tuple(desc["shape"]), _DTYPES[name]
        if desc.get("encoding") == "png":
            out[name] = _decode_pngs(members, key, shape, where)
            continue
        mname = f"{key}.{name}.npy"
        if mname not in members:
            raise InputError(f"{where}: sample {key}: missing member {mname}")
        try:
            a = npy_array(members[mname])
        except (ValueError, OSError, EOFError) as e:
            raise InputError(f"{where}: member {mname}: not a readable NPY array ({e})") from None
        if a.dtype != np.dtype(dtype) or a.shape != shape:
            raise InputError(f"{where}: member {mname}: expected {np.dtype(dtype).name} {shape}, "
                             f"got {a.dtype.name} {a.shape}")
        out[name] = a
    return out


def npy_array(buf: bytes | bytearray) -> np.ndarray:
    """An NPY file's array viewing ``buf`` (no copy: writable when ``buf`` is a bytearray);
    C order and no pickles only, as :func:`encode_window` writes them."""
    head = io.BytesIO(bytes(memoryview(buf)[:_BLOCK * 128]))  # NPY v1/v2 headers are far shorter
    version = np.lib.format.read_magic(head)
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read(head)
    if fortran or dtype.hasobject:
        raise ValueError("Fortran order or object arrays are not written by encode_window")
    n = int(np.prod(shape, dtype=np.int64))
    if len(buf) - head.tell() != n * dtype.itemsize:
        raise ValueError(f"{len(buf) - head.tell()} data bytes, expected {n * dtype.itemsize} for {shape}")
    return np.frombuffer(buf, dtype, n, head.tell()).reshape(shape)


def _decode_pngs(members: dict[str, bytes], key: str, shape: tuple, where: str) -> np.ndarray:
    from capture_pipeline.exchange.png import decode_png

    T = shape[0]
    out = np.empty(shape, np.uint8)
    for t in range(T):
        mname = f"{key}.tex.{t:03d}.png"
        if mname not in members:
            raise InputError(f"{where}: sample {key}: missing member {mname}")
        img = decode_png(members[mname], f"{where}: member {mname}", out=out[t])
        if img is None or img.shape != shape[1:] or img.dtype != np.uint8:
            got = "an unsupported PNG kind" if img is None else f"{img.dtype.name} {img.shape}"
            raise InputError(f"{where}: member {mname}: expected uint8 {shape[1:]}, got {got}")
        if img is not out[t]:
            out[t] = img
    return out


# ------------------------------------------------------------------ tar shards
def _header(name: str, size: int, where: str) -> bytes:
    """A ustar header block: regular file, mode 0644, uid/gid 0, mtime 0, no owner names."""
    raw = name.encode("utf-8")
    if len(raw) > 100:  # the name field; ustar's 155-byte prefix is not used
        raise InputError(f"{where}: member name {name!r}: longer than ustar's 100 bytes")
    if size >= 8 ** 11:
        raise InputError(f"{where}: member {name}: {size} bytes, ustar holds at most 8 GiB a member")
    h = bytearray(_BLOCK)
    h[0:len(raw)] = raw
    h[100:108] = b"0000644\0"
    h[108:116] = b"0000000\0"
    h[116:124] = b"0000000\0"
    h[124:136] = b"%011o\0" % size
    h[136:148] = b"00000000000\0"
    h[148:156] = b" " * 8
    h[156:157] = b"0"
    h[257:265] = b"ustar\x0000"
    h[329:337] = b"0000000\0"  # devmajor
    h[337:345] = b"0000000\0"  # devminor
    h[148:156] = b"%06o\0 " % sum(h)
    return bytes(h)


def _padded(n: int) -> int:
    return -(-n // _BLOCK) * _BLOCK


def sample_tar_bytes(members: dict[str, bytes]) -> int:
    """Bytes a sample takes in a shard: a 512-byte header per member plus its data padded
    to 512 bytes."""
    return sum(_BLOCK + _padded(len(b)) for b in members.values())


def shard_size(content: int) -> int:
    """A shard's size holding ``content`` bytes of samples: plus the two zero end blocks,
    padded to a 10240-byte record."""
    return -(-(content + 2 * _BLOCK) // _RECORD) * _RECORD


def _tar(samples: list[tuple[str, dict[str, bytes]]]) -> bytes:
    parts = []
    for key, members in samples:
        for name in sorted(members):
            data = members[name]
            parts += [_header(name, len(data), key), data, b"\0" * (_padded(len(data)) - len(data))]
    body = b"".join(parts)
    return body + b"\0" * (shard_size(len(body)) - len(body))


def pack_shards(samples: Iterable[tuple[str, dict[str, bytes]]], shard_bytes: int = 1_000_000_000,
                pattern: str = "shard-{:06d}.tar") -> Iterator[tuple[str, bytes]]:
    """Samples ``(key, members)`` -> ``(name, tar bytes)`` shards, then, last,
    ``("index.json", bytes)``.

    Samples go in the given order, a sample's members sorted by name; a new shard starts
    when the next sample would make this one larger than ``shard_bytes`` (a sample is never
    split: one larger than ``shard_bytes`` is a shard of its own).  The index (canonical
    JSON) is ``{"format", "version", "samples": total, "shards": {name: {"bytes", "keys",
    "sample_bytes", "offsets"}}}`` (offsets: where each sample's first header starts in its
    tar), for :class:`capture_pipeline.dataset.WindowDataset`'s splitting.
    """
    if isinstance(shard_bytes, bool) or not isinstance(shard_bytes, Integral) or shard_bytes < _RECORD:
        raise InputError(f"shard_bytes: expected an integer >= {_RECORD}, got {shard_bytes!r}")
    index: dict[str, dict] = {}
    seen: set[str] = set()
    current: list[tuple[str, dict[str, bytes]]] = []
    content = 0

    def flush() -> tuple[str, bytes]:
        name = pattern.format(len(index))
        if name in index or name == INDEX_NAME:
            raise InputError(f"pattern: {pattern!r} gives the name {name!r} twice; it needs a {{}} field")
        sizes = [sample_tar_bytes(m) for _, m in current]
        data = _tar(current)
        index[name] = {"bytes": len(data), "keys": [k for k, _ in current], "sample_bytes": sizes,
                       "offsets": [int(x) for x in np.cumsum([0] + sizes[:-1])]}
        return name, data

    for key, members in samples:
        if not _KEY.match(key) or key in seen:
            raise InputError(f"sample key {key!r}: expected a unique key of letters, digits, '_' or '-'")
        seen.add(key)
        for name in members:
            if sample_key(name) != key or name == key:
                raise InputError(f"sample {key}: member {name!r} is not named '{key}.<ext>'")
            if not isinstance(members[name], (bytes, bytearray)):
                raise InputError(f"sample {key}: member {name}: expected bytes, got {type(members[name]).__name__}")
        size = sample_tar_bytes(members)
        if current and shard_size(content + size) > shard_bytes:
            yield flush()
            current, content = [], 0
        current.append((key, members))
        content += size
    if current:
        yield flush()
    yield INDEX_NAME, canonical_json({"format": INDEX_FORMAT, "version": FORMAT_VERSION,
                                      "samples": len(seen), "shards": index})


def read_index(data: bytes, where: str = INDEX_NAME) -> dict:
    """Parse and check an ``index.json`` (see :func:`pack_shards`)."""
    try:
        idx = json.loads(data)
        if idx.get("format") != INDEX_FORMAT:
            raise ValueError(f"format {idx.get('format')!r}, expected {INDEX_FORMAT!r}")
        for name, s in idx["shards"].items():
            n = len(s["keys"])
            if len(s["sample_bytes"]) != n or len(s["offsets"]) != n or not isinstance(s["bytes"], int):
                raise ValueError(f"shard {name}: keys, sample_bytes and offsets differ in length")
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise InputError(f"{where}: not a shard index ({e})") from None
    return idx


def _read_exact(f: BinaryIO, n: int) -> bytearray:
    """Up to ``n`` bytes (fewer only at the end of ``f``), into a bytearray: the arrays
    decoded from it are writable views (torch.from_numpy takes them without a copy)."""
    out = bytearray(n)
    view, got = memoryview(out), 0
    while got < n:
        k = f.readinto(view[got:])
        if not k:
            view.release()
            del out[got:]
            break
        got += k
    return out


def iter_members(f: BinaryIO, where: str, limit: int | None = None) -> Iterator[tuple[str, bytes]]:
    """``(name, bytes)`` of the regular-file members of a ustar stream read from ``f``'s
    position, until the end blocks (or, with ``limit``, after ``limit`` bytes of members).
    A damaged or truncated tar raises :class:`InputError` naming ``where`` and the member."""
    used, last = 0, None
    while limit is None or used < limit:
        h = _read_exact(f, _BLOCK)
        after = f"after member {last}" if last else "at its first member"
        if len(h) < _BLOCK:
            raise InputError(f"{where}: truncated {after}: a tar header is cut short "
                             f"({len(h)} of {_BLOCK} bytes), the file ends early")
        if not any(h):
            if limit is not None:
                raise InputError(f"{where}: the tar ends {after}, the index expects more members")
            return
        name = h[0:100].split(b"\0", 1)[0].decode("utf-8", "replace")
        try:
            size = int(h[124:136].split(b"\0", 1)[0].strip() or b"0", 8)
            chk = int(h[148:156].split(b"\0", 1)[0].strip(), 8)
        except ValueError:
            raise InputError(f"{where}: damaged tar header {after} (size or checksum not octal)") from None
        if chk != sum(h[:148]) + 8 * 32 + sum(h[156:]):
            raise InputError(f"{where}: damaged tar header {after} (checksum mismatch)")
        if h[156:157] not in (b"0", b"\0"):
            raise InputError(f"{where}: member {name}: tar entry type {h[156:157]!r}, expected a regular file")
        data = _read_exact(f, size)
        pad = _padded(size) - size
        if len(data) < size or len(_read_exact(f, pad)) < pad:
            raise InputError(f"{where}: member {name}: truncated ({len(data)} of {size} bytes), the file ends early")
        used += _BLOCK + size + pad
        last = name
        yield name, data


def iter_samples(f: BinaryIO, where: str, limit: int | None = None) -> Iterator[tuple[str, dict[str, bytes]]]:
    """``(key, members)`` of consecutive members sharing a key (WebDataset grouping), read
    by :func:`iter_members`."""
    key, members = None, {}
    for name, data in iter_members(f, where, limit):
        k = sample_key(name)
        if k != key and members:
            yield key, members
            members = {}
        key = k
        members[name] = data
    if members:
        yield key, members
