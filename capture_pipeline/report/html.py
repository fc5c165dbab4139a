"""Static HTML QA report: one page per stage per rig/subject plus an index status grid.

Input is what the store already holds for each (level, owner, stage): the status, QA
metrics (scalars with optional thresholds), tables (lists of row dicts), PNG figures
(encoded bytes), provenance and the artifact's member listing.  Nothing is recomputed
here except formatting.  Output is plain files that open from disk (``file://``) with no
server and no external URL: HTML rendered by Jinja2 with autoescaping, one ``style.css``
and the figures as PNG files next to the pages, linked relatively.

Layout under ``out_dir``::

    index.html, style.css
    <level>/<owner>/<stage>.html            one page per Page
    <level>/<owner>/<stage>/<key>.png       its figures

``<owner>``, ``<stage>`` and ``<key>`` are :func:`slug` s of the ids.  Output is
deterministic: the same :class:`Site` gives the same bytes (no timestamps).
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
import posixpath
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable
from urllib.parse import quote

import jinja2
import numpy as np
from markupsafe import Markup

from capture_pipeline.report.player import Player, classic_three, player_files, three_version

LEVELS = ("rig", "subject", "dataset")
#: "blocked" (an input is not available yet) is not in the Page contract but the runner's
#: NodeState names it; it is rendered rather than rejected.
STATUSES = ("done", "stale", "missing", "failed", "blocked")
COMPARES = ("<=", ">=", "<", ">", "==")

#: Rows of a table rendered on a page; longer tables are cut with a note (a stage's
#: table of per-frame values would otherwise make pages of tens of MB).
MAX_TABLE_ROWS = 500
#: Members listed one by one on a page; the per-folder summary always covers all.
MAX_MEMBER_ROWS = 1000
#: Headline metrics shown in one index cell (the page shows them all).
MAX_CELL_METRICS = 4
#: Characters of an artifact id shown where the full id does not fit.
SHORT_ID = 12

_TEMPLATES = Path(__file__).with_name("templates")
_VENDOR = Path(__file__).with_name("vendor")
_JPEG_SIGNATURE = b"\xff\xd8\xff"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_SAFE = re.compile(r"[^A-Za-z0-9._-]")
_WINDOWS_RESERVED = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(1, 10)),
                     *(f"lpt{i}" for i in range(1, 10))}
_COMPARE_SIGN = {"<=": "\u2264", ">=": "\u2265", "<": "<", ">": ">", "==": "="}


@dataclass
class Page:
    """What the report shows for one stage of one rig or subject.

    ``metrics``: key -> {"value", "threshold", "compare", "unit", "label", "headline",
    "ok"}; ``tables``: key -> {"caption", "rows": [dict, ...]}; ``figures``: key ->
    {"caption", "data": PNG bytes}; ``provenance``: {"stage", "version", "params",
    "inputs": {slot: artifact id}}; ``members``: [{"name", "size", "kind"}].  A failed
    stage has ``error`` (the one-line message) and ``log`` (where the failure is recorded:
    the event log and the run).
    """

    level: str
    owner: str
    stage: str
    status: str
    artifact_id: str | None = None
    version: str = ""
    schema: str = ""
    metrics: dict = field(default_factory=dict)
    tables: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    members: list = field(default_factory=list)
    error: str = ""
    log: str = ""
    #: the frame scrubber's frames (texture, blend, track, align), or why there is none
    strip: Strip | None = None
    strip_error: str = ""
    #: on a subject's align page: the subject's 4D player
    player: Player | None = None


@dataclass
class Strip:
    """A per-frame stage's frames for the scrubber: ``frames`` capture frame numbers,
    ``images`` one JPEG each, ``series`` key -> {"label", "unit", "values": one number or
    None per frame}, ``fps`` the capture rate (timecodes)."""

    frames: list[int]
    fps: float
    images: list[bytes]
    series: dict = field(default_factory=dict)
    caption: str = ""


@dataclass
class Site:
    """All pages of a workspace's report; ``stages`` is the index's column order."""

    title: str
    stages: list[str]
    pages: list[Page]
    workspace: str = ""

    @property
    def players(self) -> list[Player]:
        """The subjects' 4D players (carried by their align pages)."""
        return [p.player for p in self.pages if p.player is not None]


# ---------------------------------------------------------------- names and numbers

def slug(name: str) -> str:
    """A file-name-safe, deterministic, collision-resistant form of an id.

    Ids made only of lower-case ASCII letters, digits, ``.``, ``_`` and ``-`` (not
    starting with ``.``, not a Windows device name, at most 64 characters) are kept as
    they are.  Anything else is lower-cased with unsafe characters replaced by ``_`` and
    gets ``-`` plus 8 hex digits of the SHA-256 of the original, so ``a/b``, ``a_b``,
    ``A_b`` stay distinct even on case-insensitive file systems.
    """
    s = str(name)
    keep = (s and s == s.lower() and not _SAFE.search(s) and not s.startswith(".")
            and len(s) <= 64 and s.split(".")[0] not in _WINDOWS_RESERVED)
    if keep:
        return s
    base = _SAFE.sub("_", s.lower()).lstrip(".")[:48] or "_"
    return f"{base}-{hashlib.sha256(s.encode('utf-8')).hexdigest()[:8]}"


def fmt(value: Any) -> str:
    """A number or scalar for display: ints as ints, floats to 4 significant digits.

    Floats of magnitude 1e4..1e15 are shown rounded to an integer (more readable than
    ``1.235e+04``), below 1e-4 in scientific notation; ``None`` is an em dash.
    """
    if value is None:
        return "\u2014"
    if isinstance(value, (bool, np.bool_)):
        return "true" if bool(value) else "false"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        v = float(value)
        if math.isnan(v):
            return "NaN"
        if math.isinf(v):
            return "\u221e" if v > 0 else "\u2212\u221e"
        a = abs(v)
        if a == 0:
            return "0"
        if a >= 1e15 or a < 1e-4:
            return f"{v:.3e}"
        if a >= 1e4:
            return f"{v:.0f}"
        return f"{v:.4g}"
    if isinstance(value, str):
        return value
    return json.dumps(value, sort_keys=True, ensure_ascii=False, default=str)


def fmt_size(n: Any) -> str:
    """Bytes in binary units (``1.5 MiB``); unknown sizes as an em dash."""
    if not isinstance(n, numbers.Real) or isinstance(n, bool):
        return "\u2014"
    if abs(n) < 1024:
        return f"{int(n)} B"
    n = float(n)
    for unit in ("KiB", "MiB", "GiB", "TiB"):
        n /= 1024
        if abs(n) < 1024 or unit == "TiB":
            break
    return f"{n:.1f} {unit}"


def _natural_key(s: str) -> list:
    """Sort key putting ``S2`` before ``S10``."""
    return [(0, int(t), "") if t.isascii() and t.isdigit() else (1, 0, t)
            for t in re.split(r"([0-9]+)", s) if t]


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def _metric_ok(m: dict) -> bool | None:
    """The stored ``ok`` when given; else the same rule as ``stage.Metric.ok``."""
    if "ok" in m:
        return None if m["ok"] is None else bool(m["ok"])
    t, v = m.get("threshold"), m.get("value")
    if t is None or not _is_number(v):
        return None
    v, t = float(v), float(t)
    return {"<=": v <= t, ">=": v >= t, "<": v < t, ">": v > t, "==": v == t}[m.get("compare", "<=")]


def _png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk."""
    if len(data) >= 24 and data[12:16] == b"IHDR":
        return struct.unpack(">II", data[16:24])
    return None


# ---------------------------------------------------------------- view models

def _check_page(p: Page) -> None:
    where = f"report page ({p.level!r}, {p.owner!r}, {p.stage!r})"
    if p.level not in LEVELS:
        raise ValueError(f"{where}: level must be one of {LEVELS}")
    if p.status not in STATUSES:
        raise ValueError(f"{where}: status {p.status!r} is not one of {STATUSES}")
    for key, fig in p.figures.items():
        if not bytes(fig.get("data", b"")).startswith(_PNG_SIGNATURE):
            raise ValueError(f"{where}: figure {key!r} is not PNG bytes")
    for key, m in p.metrics.items():
        if m.get("compare", "<=") not in COMPARES:
            raise ValueError(f"{where}: metric {key!r} compare must be one of {COMPARES}")
    if p.strip is not None:
        st = p.strip
        if len(st.images) != len(st.frames) or not st.frames:
            raise ValueError(f"{where}: strip has {len(st.images)} images for {len(st.frames)} frames")
        if not all(bytes(i).startswith(_JPEG_SIGNATURE) for i in st.images):
            raise ValueError(f"{where}: strip images must be JPEG bytes")
        for key, ser in st.series.items():
            if len(ser.get("values", [])) != len(st.frames):
                raise ValueError(f"{where}: strip series {key!r} has {len(ser.get('values', []))} "
                                 f"values for {len(st.frames)} frames")


def _page_path(p: Page) -> str:
    """POSIX path of a page relative to the site root."""
    return f"{p.level}/{slug(p.owner)}/{slug(p.stage)}.html"


def _figure_dir(p: Page) -> str:
    return f"{p.level}/{slug(p.owner)}/{slug(p.stage)}"


def _frame_path(p: Page, frame: int) -> str:
    return f"{_figure_dir(p)}/frames/{int(frame):06d}.jpg"


def _player_path(owner: str) -> str:
    return f"subject/{slug(owner)}/player.html"


def _player_dir(owner: str) -> str:
    return f"subject/{slug(owner)}/player"


def _thumb(p: Page) -> str | None:
    """Site-relative path of a page's thumbnail: its strip's middle frame."""
    if p.strip is None:
        return None
    return _frame_path(p, p.strip.frames[len(p.strip.frames) // 2])


def _json_script(doc: Any) -> Markup:
    """JSON safe inside ``<script type="application/json">`` (no ``</script>`` in it)."""
    return Markup(json.dumps(doc, sort_keys=True, ensure_ascii=False).replace("</", "<\\/"))


def timecode(frame: int, fps: float) -> str:
    """``HH:MM:SS:FF`` of a frame's start (frame k spans [k / fps, (k + 1) / fps)): the
    whole seconds, then the frames since the first frame starting in that second."""
    if not fps > 0:
        raise ValueError(f"timecode: fps must be > 0, got {fps}")
    frame = int(frame)
    sec = int(math.floor(frame / fps + 1e-9))
    ff = frame - int(math.ceil(sec * fps - 1e-9))
    return f"{sec // 3600:02d}:{sec // 60 % 60:02d}:{sec % 60:02d}:{ff:02d}"


def _strip_view(p: Page, page_dir: str) -> dict | None:
    st = p.strip
    if st is None:
        return None
    doc = {"frames": [int(f) for f in st.frames], "fps": float(st.fps),
           "images": [_href(_frame_path(p, f), page_dir) for f in st.frames],
           "series": [{"key": k, "label": v.get("label", k), "unit": v.get("unit", ""),
                       "values": [None if x is None or not math.isfinite(float(x)) else float(x)
                                  for x in v["values"]]} for k, v in st.series.items()]}
    return {"caption": st.caption, "json": _json_script(doc), "first": doc["images"][0],
            "n": len(st.frames), "frame0": st.frames[0], "time0": timecode(st.frames[0], st.fps),
            "js": _href("scrubber.js", page_dir)}


def _href(target: str, start_dir: str) -> str:
    """Relative URL from a directory (POSIX, site-relative) to a site-relative file."""
    return quote(posixpath.relpath(target, start_dir or "."))


def _metric_rows(p: Page) -> list[dict]:
    rows = []
    for key, m in p.metrics.items():
        ok = _metric_ok(m)
        t = m.get("threshold")
        rows.append({
            "key": key,
            "label": m.get("label") or key,
            "value": fmt(m.get("value")),
            "numeric": _is_number(m.get("value")),
            "threshold": "" if t is None else f"{_COMPARE_SIGN[m.get('compare', '<=')]} {fmt(t)}",
            "unit": m.get("unit", ""),
            "headline": bool(m.get("headline", False)),
            "ok": ok,
            "cls": {True: "ok", False: "bad", None: "na"}[ok],
        })
    return rows


def _table_view(key: str, t: dict) -> dict:
    rows = list(t.get("rows", []))
    columns: list[str] = []
    seen = set()
    for r in rows[:MAX_TABLE_ROWS]:
        for c in r:
            if c not in seen:
                seen.add(c)
                columns.append(c)
    body = [[{"text": fmt(r[c]) if c in r else "", "num": c in r and _is_number(r[c])}
             for c in columns] for r in rows[:MAX_TABLE_ROWS]]
    return {"key": key, "caption": t.get("caption", ""), "columns": columns, "rows": body,
            "total": len(rows), "cut": len(rows) > MAX_TABLE_ROWS, "max": MAX_TABLE_ROWS}


def _members_view(members: list) -> dict:
    folders: dict[str, list] = {}
    total = 0
    for m in members:
        name = str(m.get("name", ""))
        size = m.get("size")
        top = name.split("/", 1)[0] + "/" if "/" in name else "(top level)"
        f = folders.setdefault(top, [0, 0])
        f[0] += 1
        if _is_number(size):
            f[1] += size
            total += size
    listed = [{"name": str(m.get("name", "")), "size": fmt_size(m.get("size")),
               "bytes": m.get("size"), "kind": m.get("kind", "")}
              for m in members[:MAX_MEMBER_ROWS]]
    return {"count": len(members), "total": fmt_size(total), "listed": listed,
            "cut": len(members) > MAX_MEMBER_ROWS, "max": MAX_MEMBER_ROWS,
            "folders": [{"name": k, "count": v[0], "size": fmt_size(v[1])}
                        for k, v in sorted(folders.items())] if len(folders) > 1 else []}


def _provenance_view(p: Page, page_dir: str, producers: dict[str, str]) -> dict:
    prov = p.provenance or {}
    inputs = []
    for slot, aids in (prov.get("inputs") or {}).items():
        many = isinstance(aids, (list, tuple))  # e.g. one id per chunk
        for i, aid in enumerate(aids if many else [aids]):
            aid_s = "" if aid is None else str(aid)
            target = producers.get(aid_s)
            inputs.append({"slot": f"{slot}[{i}]" if many else slot, "id": aid_s,
                           "short": aid_s[:SHORT_ID] or "\u2014",
                           "href": _href(target, page_dir) if target else None})
    params = prov.get("params")
    return {
        "stage": prov.get("stage", p.stage),
        "version": prov.get("version", p.version),
        "params": None if params is None else json.dumps(params, indent=2, sort_keys=True,
                                                         ensure_ascii=False, default=str),
        "inputs": inputs,
        "extra": {k: fmt(v) for k, v in sorted(prov.items())
                  if k not in ("stage", "version", "params", "inputs")},
    }


def _page_context(p: Page, page_path: str, fig_dir: str, root: str | None,
                  producers: dict[str, str], siblings: list[dict]) -> dict:
    page_dir = posixpath.dirname(page_path)
    metrics = _metric_rows(p)
    figures = []
    for key, fig in p.figures.items():
        size = _png_size(fig["data"])
        figures.append({"key": key, "anchor": slug(key), "caption": fig.get("caption", ""),
                        "src": _href(f"{fig_dir}/{slug(key)}.png", page_dir),
                        "width": size[0] if size else None,
                        "height": size[1] if size else None})
    return {
        "page": p,
        "short_id": (p.artifact_id or "")[:SHORT_ID],
        "metrics": metrics,
        "n_failed": sum(m["ok"] is False for m in metrics),
        "n_checked": sum(m["ok"] is not None for m in metrics),
        "tables": [_table_view(k, t) for k, t in p.tables.items()],
        "figures": figures,
        "provenance": _provenance_view(p, page_dir, producers),
        "members": _members_view(p.members),
        "css": _href("style.css", page_dir),
        "index": _href(root, page_dir) if root else None,
        "siblings": [dict(s, href=_href(s["path"], page_dir)) for s in siblings],
        "strip": _strip_view(p, page_dir),
        "player": None,
    }


# ---------------------------------------------------------------- rendering

def _env() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(_TEMPLATES)),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
    )
    env.filters["fmt"] = fmt
    return env


def _write(path: Path, data: bytes) -> None:
    """Write only when the bytes differ (keeps mtimes of unchanged pages)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_file() and path.read_bytes() == data:
        return
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _write_figures(p: Page, out_dir: Path, fig_dir: str) -> None:
    """Write a page's PNGs and drop PNGs left in its figure folder by earlier renders."""
    d = out_dir / fig_dir
    wanted = {f"{slug(k)}.png": bytes(f["data"]) for k, f in p.figures.items()}
    if len(wanted) != len(p.figures):
        raise ValueError(f"report page ({p.level!r}, {p.owner!r}, {p.stage!r}): "
                         "two figure keys map to the same file name")
    if d.is_dir():
        for old in d.glob("*.png"):
            if old.name not in wanted:
                old.unlink()
    for name, data in wanted.items():
        _write(d / name, data)
    frames = {f"{int(f):06d}.jpg": bytes(i) for f, i in zip(p.strip.frames, p.strip.images)} if p.strip else {}
    if (d / "frames").is_dir():
        for old in (d / "frames").glob("*.jpg"):
            if old.name not in frames:
                old.unlink()
    for name, data in frames.items():
        _write(d / "frames" / name, data)


def _copy_css(out_dir: Path) -> None:
    _write(out_dir / "style.css", (_TEMPLATES / "style.css").read_bytes())


def _ordered_stages(site: Site) -> list[str]:
    """The site's column order, then stages only seen in pages (sorted)."""
    order = list(dict.fromkeys(site.stages))
    extra = sorted({p.stage for p in site.pages} - set(order), key=_natural_key)
    return order + extra


def _index_context(site: Site, paths: dict[tuple, str], players: dict[str, str] | None = None) -> dict:
    stages = _ordered_stages(site)
    by_key = {(p.level, p.owner, p.stage): p for p in site.pages}
    grids = []
    failures = []
    failed_pages = []
    counts = {s: 0 for s in STATUSES}
    for level in LEVELS:
        pages = [p for p in site.pages if p.level == level]
        if not pages:
            continue
        cols = [s for s in stages if any(p.stage == s for p in pages)]
        owners = sorted({p.owner for p in pages}, key=_natural_key)
        rows = []
        for owner in owners:
            cells = []
            for stage in cols:
                p = by_key.get((level, owner, stage))
                if p is None:
                    cells.append(None)
                    continue
                counts[p.status] += 1
                metrics = _metric_rows(p)
                href = _href(paths[(level, owner, stage)], "")
                if p.status == "failed":
                    failed_pages.append({"level": level, "owner": owner, "stage": stage, "href": href,
                                         "error": p.error, "log": p.log})
                failed = [m for m in metrics if m["ok"] is False]
                for m in failed:
                    failures.append({"level": level, "owner": owner, "stage": stage,
                                     "href": href, **m})
                heads = [m for m in metrics if m["headline"]]
                thumb = _thumb(p)
                cells.append({"status": p.status, "href": href, "stage": stage,
                              "thumb": _href(thumb, "") if thumb else None,
                              "metrics": heads[:MAX_CELL_METRICS],
                              "more": max(0, len(heads) - MAX_CELL_METRICS),
                              "n_failed": len(failed), "error": p.error, "log": p.log,
                              "version": p.version})
            own = [by_key.get((level, owner, s)) for s in ("blend", "texture", "align", "track")]
            thumb = next((_thumb(q) for q in own if q is not None and _thumb(q)), None)
            player = (players or {}).get(owner) if level == "subject" else None
            rows.append({"owner": owner, "cells": cells, "thumb": _href(thumb, "") if thumb else None,
                         "player": _href(player, "") if player else None})
        grids.append({"level": level, "title": {"rig": "Rigs", "subject": "Subjects", "dataset": "Dataset"}[level],
                      "stages": cols, "rows": rows})
    shown = [s for s in STATUSES if s != "blocked" or counts[s]]
    return {"site": site, "grids": grids, "failures": failures, "failed_pages": failed_pages,
            "counts": counts, "statuses": shown, "css": "style.css"}


def render_site(site: Site, out_dir: Path) -> Path:
    """Write the whole report under ``out_dir``; return the path of ``index.html``.

    Writes ``index.html``, ``style.css``, ``<level>/<owner>/<stage>.html`` per page and
    its figures under ``<level>/<owner>/<stage>/<key>.png`` (slugged names).  Same Site,
    same bytes.  Pages of earlier renders that are not in ``site`` are left alone.
    """
    out_dir = Path(out_dir)
    paths: dict[tuple, str] = {}
    by_path: dict[str, tuple] = {}
    for p in site.pages:
        _check_page(p)
        key = (p.level, p.owner, p.stage)
        if key in paths:
            raise ValueError(f"report: two pages for {key}")
        path = _page_path(p)
        if path in by_path:
            raise ValueError(f"report: pages {by_path[path]} and {key} map to the same file {path}")
        paths[key] = path
        by_path[path] = key
    producers: dict[str, str] = {}  # artifact id -> page of the stage that made it
    for p in site.pages:
        if p.artifact_id and p.status in ("done", "stale"):
            path = paths[(p.level, p.owner, p.stage)]
            producers[p.artifact_id] = min(path, producers.get(p.artifact_id, path))

    stages = _ordered_stages(site)
    env = _env()
    page_t = env.get_template("page.html")
    for p in site.pages:
        path = paths[(p.level, p.owner, p.stage)]
        siblings = [{"stage": q.stage, "status": q.status, "path": paths[(q.level, q.owner, q.stage)],
                     "current": q is p}
                    for s in stages for q in site.pages
                    if q.stage == s and q.level == p.level and q.owner == p.owner]
        ctx = _page_context(p, path, _figure_dir(p), "index.html", producers, siblings)
        ctx["site_title"] = site.title
        ctx["workspace"] = site.workspace
        _write(out_dir / path, page_t.render(ctx).encode("utf-8"))
        _write_figures(p, out_dir, _figure_dir(p))

    players = {}
    for pl in site.players:
        players[pl.owner] = _write_player(pl, site, out_dir, env, paths)
    if any(p.strip is not None for p in site.pages):
        _write(out_dir / "scrubber.js", (_TEMPLATES / "scrubber.js").read_bytes())
    index = out_dir / "index.html"
    _write(index, env.get_template("index.html").render(_index_context(site, paths, players)).encode("utf-8"))
    _copy_css(out_dir)
    return index


def _write_vendor(out_dir: Path) -> None:
    """three.js as one classic script, with its licence and version, under ``vendor/three/``."""
    _write(out_dir / "vendor" / "three" / "three.js", classic_three().encode("utf-8"))
    for name in ("LICENSE", "VERSION.json"):
        _write(out_dir / "vendor" / "three" / name, (_VENDOR / "three" / name).read_bytes())
    _write(out_dir / "player.js", (_TEMPLATES / "player.js").read_bytes())


def _write_player(pl: Player, site: Site, out_dir: Path, env, paths: dict) -> str:
    """A subject's ``player.html`` and its data folder; returns the page's site path."""
    path, data_dir = _player_path(pl.owner), _player_dir(pl.owner)
    files, sizes = player_files(pl)
    d = out_dir / data_dir
    if d.is_dir():
        for old in d.iterdir():
            if old.is_file() and old.name not in files and old.name != "sizes.json":
                old.unlink()
    for name, data in files.items():
        _write(d / name, data)
    _write(d / "sizes.json", (json.dumps(sizes, indent=2, sort_keys=True) + "\n").encode("utf-8"))
    _write_vendor(out_dir)
    page_dir = posixpath.dirname(path)
    stages = [{"stage": s, "href": _href(paths[("subject", pl.owner, s)], page_dir)}
              for s in _ordered_stages(site) if ("subject", pl.owner, s) in paths]
    ctx = {"pl": pl, "site_title": site.title, "workspace": site.workspace,
           "css": _href("style.css", page_dir), "index": _href("index.html", page_dir),
           "three": _href("vendor/three/three.js", page_dir), "js": _href("player.js", page_dir),
           "licence": _href("vendor/three/LICENSE", page_dir), "three_version": three_version(),
           "meta": _href(f"{data_dir}/meta.js", page_dir), "audio": _href(f"{data_dir}/audio.wav", page_dir)
           if pl.audio else None, "base": _href(data_dir, page_dir) + "/", "stages": stages,
           "sizes": {k: fmt_size(v) if k not in ("n_frames", "fps", "n_vertices") else fmt(v)
                     for k, v in sizes.items()},
           "duration": fmt(pl.n_frames / pl.fps), "last_frame": pl.first_frame + pl.n_frames - 1}
    _write(out_dir / path, env.get_template("player.html").render(ctx).encode("utf-8"))
    return path


def render_single(page: Page, out_dir: Path) -> Path:
    """Render one stage's page standalone into the folder ``out_dir``.

    Writes ``out_dir/index.html`` (the stage page itself, no site index to link to),
    ``out_dir/style.css`` and figures under ``out_dir/figures/<key>.png``; returns the
    ``index.html`` path.  For ``capture-pipeline calibrate SESSION --out DIR`` pass
    ``DIR / "report"``.
    """
    out_dir = Path(out_dir)
    _check_page(page)
    env = _env()
    ctx = _page_context(page, "index.html", "figures", None, {}, [])
    ctx["site_title"] = f"{page.stage} \u2014 {page.owner}"
    ctx["workspace"] = ""
    index = out_dir / "index.html"
    _write(index, env.get_template("page.html").render(ctx).encode("utf-8"))
    _write_figures(page, out_dir, "figures")
    _copy_css(out_dir)
    return index


def page_files(site: Site) -> Iterable[str]:
    """Site-relative POSIX paths of every file :func:`render_site` writes, sorted."""
    out = {"index.html", "style.css"}
    for p in site.pages:
        out.add(_page_path(p))
        out.update(f"{_figure_dir(p)}/{slug(k)}.png" for k in p.figures)
        if p.strip is not None:
            out.add("scrubber.js")
            out.update(_frame_path(p, f) for f in p.strip.frames)
    for pl in site.players:
        out.update({_player_path(pl.owner), "player.js", "vendor/three/three.js", "vendor/three/LICENSE",
                    "vendor/three/VERSION.json", f"{_player_dir(pl.owner)}/sizes.json"})
        out.update(f"{_player_dir(pl.owner)}/{n}" for n in player_files(pl)[0])
    return sorted(out)


def player_sizes(out_dir: Path, owner: str) -> dict:
    """The sizes :func:`render_site` measured for a subject's player (``sizes.json``)."""
    return json.loads((Path(out_dir) / _player_dir(owner) / "sizes.json").read_text("utf-8"))


def player_page(out_dir: Path, owner: str) -> Path:
    """Where :func:`render_site` wrote a subject's player page."""
    return Path(out_dir) / _player_path(owner)
