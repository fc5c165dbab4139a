"""The ``rig`` artifact (schema "rig" v1) as the stages that consume it see it.

``rig.json`` (written by ``calibrate`` and ``import_rig``; layout and conventions in
:mod:`capture_pipeline.exchange.rig`, which holds the one reader, writer and validator,
:func:`capture_pipeline.exchange.rig.validate_rig`) -> ``{camera id: RigCamera}``.
Per camera: ``K (3, 3)`` px, ``dist (5,)`` = (k1, k2, p1, p2, k3), world-to-camera
``R (3, 3)``, ``t (3,)`` mm, ``size (W, H)`` px and ``colour (3, 4)``, the linear camera
RGB -> common linear RGB correction.  Both producers always write ``colour_matrix``
(identity when the source has none), so a document without one is refused like any
other missing field: one line naming the file, the camera and the field.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture_pipeline.exchange.rig import validate_rig
from capture_pipeline.geometry.camera import camera_center, project32


@dataclass(frozen=True)
class RigCamera:
    id: str
    K: np.ndarray          # (3, 3) float64
    dist: np.ndarray       # (5,) float64
    R: np.ndarray          # (3, 3) float64
    t: np.ndarray          # (3,) float64
    size: tuple[int, int]  # (W, H) pixels
    colour: np.ndarray     # (3, 4) linear camera RGB -> common linear RGB

    @property
    def center(self) -> np.ndarray:
        return camera_center(self.R, self.t)

    @property
    def focal(self) -> float:
        return float(np.sqrt(self.K[0, 0] * self.K[1, 1]))

    def project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, 3)`` world points -> float32 ``(N, 2)`` pixels, ``(N,)`` depths
        (:func:`capture_pipeline.geometry.camera.project32`)."""
        return project32(P, self.K, self.dist, self.R, self.t, self.size)


def parse_rig(rig: dict, where: str = "rig.json") -> dict[str, RigCamera]:
    """``rig.json`` document -> ``{camera id: RigCamera}``, after
    :func:`capture_pipeline.exchange.rig.validate_rig` (shapes, finiteness, rotations;
    InputError naming ``where``, the camera and the field)."""
    validate_rig(rig, where)
    out = {}
    for cid, c in rig["cameras"].items():
        W, H = (int(v) for v in c["image_size"])
        out[cid] = RigCamera(cid, np.asarray(c["K"], np.float64), np.asarray(c["dist"], np.float64),
                             np.asarray(c["R"], np.float64), np.asarray(c["t"], np.float64), (W, H),
                             np.asarray(c["colour_matrix"], np.float64))
    return out
