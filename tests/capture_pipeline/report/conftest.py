"""A small report Site covering every case the renderer must handle.

Rig ``lightstage-A`` (calibrate: one passing and one failing headline threshold, a
24-row table with a column only some rows have, two matplotlib figures), subject ``S01``
(ingest done, track stale, texture failed, blend missing, an over-long table) and a
subject whose id and metric label are full of characters unfit for paths and HTML.
"""

from __future__ import annotations

import io
from html.parser import HTMLParser

import numpy as np
import pytest

from capture_pipeline.report.html import Page, Site

ODD_ID = 'S/02 <b>&"ü\\..'
SCRIPT_LABEL = '<script>alert("x")</script>'
RIG_ARTIFACT = "b3" + "0123456789abcdef" * 4
INGEST_ARTIFACT = "b3" + "fedcba9876543210" * 4


def png_figure(seed: int, kind: str = "line") -> bytes:
    """A small PNG made with matplotlib's Agg backend (deterministic for a seed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    fig, ax = plt.subplots(figsize=(3, 2), dpi=60)
    if kind == "line":
        ax.plot(np.arange(24), rng.normal(0.3, 0.05, 24), marker="o")
        ax.set_xlabel("camera")
        ax.set_ylabel("RMS [px]")
    else:
        ax.imshow(rng.random((16, 16)), cmap="viridis")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def metric(value, threshold=None, compare="<=", unit="", label="", headline=False, ok=None):
    return {"value": value, "threshold": threshold, "compare": compare, "unit": unit,
            "label": label, "headline": headline, "ok": ok}


@pytest.fixture(scope="session")
def figures() -> dict:
    return {"reprojection": png_figure(1, "line"), "coverage": png_figure(2, "image")}


def build_site(figures: dict) -> Site:
    cams = [f"cam{i:02d}" for i in range(24)]
    calib_rows = [{"camera": c, "rms_px": 0.25 + 0.01 * i, "n_poses": 30 + i} for i, c in enumerate(cams)]
    calib_rows[3]["note"] = "refocused"
    calibrate = Page(
        level="rig", owner="lightstage-A", stage="calibrate", status="done",
        artifact_id=RIG_ARTIFACT, version="1", schema="rig",
        metrics={
            "rms_px": metric(0.31234, 0.5, "<=", "px", "reprojection RMS", True, True),
            "delta_e": metric(4.2, 3.0, "<=", "\u0394E00", "colour error", True, False),
            "n_cameras": metric(24, label="cameras"),
            "converged": metric(True),
        },
        tables={"per_camera": {"caption": "Per-camera calibration", "rows": calib_rows}},
        figures={"reprojection": {"caption": "Reprojection RMS per camera", "data": figures["reprojection"]},
                 "board coverage": {"caption": "Board coverage <all cameras>", "data": figures["coverage"]}},
        provenance={"stage": "calibrate", "version": "1",
                    "params": {"board": {"squares_x": 11, "square_mm": 20.0}, "refine": True},
                    "inputs": {"session": "b3" + "aa" * 32}},
        members=[{"name": "rig.json", "size": 10432, "kind": "json"},
                 {"name": "colmap/cameras.txt", "size": 2210, "kind": "file"},
                 {"name": "colmap/images.txt", "size": 3100, "kind": "file"},
                 {"name": "opencv/cam00.yml", "size": 900, "kind": "file"}],
    )
    ingest = Page(
        level="subject", owner="S01", stage="ingest", status="done", artifact_id=INGEST_ARTIFACT,
        version="1", schema="capture_index",
        metrics={"n_frames": metric(3600, 1, ">=", "frames", "frames", True, True),
                 "audio_drift": metric(0.4, 2.0, "<=", "frames", "audio drift", True, True)},
        tables={"frames": {"caption": "Per-frame index", "rows": [
            {"frame": i, "t_s": i / 60.0, "dropped": i % 97 == 0} for i in range(600)]}},
        provenance={"stage": "ingest", "version": "1", "params": {}, "inputs": {"capture": "b3" + "cc" * 32}},
        members=[{"name": "index.json", "size": 120000, "kind": "json"},
                 {"name": "audio/original.wav", "size": 5760044, "kind": "ref"},
                 {"name": "audio/audio_16k.npy", "size": 3840128, "kind": "array"}],
    )
    track = Page(
        level="subject", owner="S01", stage="track", status="stale", artifact_id="b3" + "dd" * 32,
        version="2", schema="mesh_sequence",
        metrics={"photo_rmse": metric(0.021, 0.05, "<=", "", "photometric RMSE", True, True)},
        provenance={"stage": "track", "version": "2", "params": {"iterations": 50},
                    "inputs": {"ingest": INGEST_ARTIFACT, "rig": RIG_ARTIFACT}},
    )
    texture = Page(level="subject", owner="S01", stage="texture", status="failed",
                   error="StageError: texture: frame 12 camera cam03: no visible texels <here>")
    blend = Page(level="subject", owner="S01", stage="blend", status="missing")
    odd = Page(
        level="subject", owner=ODD_ID, stage="ingest", status="done", artifact_id="b3" + "ee" * 32,
        version="1", schema="capture_index",
        metrics={"odd": metric(1.5, 1.0, ">=", "<mm>", SCRIPT_LABEL, True, True)},
        figures={"a/b": {"caption": "slash key", "data": figures["coverage"]}},
        tables={"t": {"caption": "html <i>in</i> cells", "rows": [{"<k>": "<v>&", "n": None}]}},
    )
    return Site(title="Report <test>", stages=["calibrate", "ingest", "track", "texture", "blend"],
                pages=[calibrate, ingest, track, texture, blend, odd], workspace="/data/ws <1>")


@pytest.fixture()
def site(figures) -> Site:
    return build_site(figures)


class Elements(HTMLParser):
    """Flat list of (tag, attrs, text inside) for every element of a document."""

    VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta",
            "source", "track", "wbr"}

    def __init__(self, html: str):
        super().__init__(convert_charrefs=True)
        self.items: list[list] = []
        self._open: list[int] = []
        self.feed(html)
        self.close()

    def handle_starttag(self, tag, attrs):
        self.items.append([tag, dict(attrs), ""])
        if tag not in self.VOID:
            self._open.append(len(self.items) - 1)

    def handle_endtag(self, tag):
        while self._open:
            i = self._open.pop()
            if self.items[i][0] == tag:
                break

    def handle_data(self, data):
        for i in self._open:
            self.items[i][2] += data

    def find(self, tag: str | None = None, cls: set[str] | None = None) -> list[tuple]:
        out = []
        for t, a, text in self.items:
            if tag and t != tag:
                continue
            if cls and not cls <= set((a.get("class") or "").split()):
                continue
            out.append((t, a, text.strip()))
        return out
