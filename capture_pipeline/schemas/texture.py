"""The ``texture`` artifact as later stages read it (blend, export), and the ``blend`` stage's
(:func:`read_blended`, export): per frame
``textures/<frame:06d>.exr``, an ``(R, R, 4)`` linear half-float RGBA texture in the
template's packed UV layout, A = coverage (0 unseen .. 1 fully trusted); frames named by
capture frame number.  The texture stage's module docstring lists its other members."""

from __future__ import annotations

import re

import numpy as np

from capture_pipeline.errors import InputError

SCHEMA = "texture"
_TEX = re.compile(r"^textures/(\d{6})\.exr$")


def texture_member(frame: int) -> str:
    return f"textures/{frame:06d}.exr"


def texture_frames(view) -> list[int]:
    """The frames the texture artifact holds (``textures/<frame:06d>.exr``), in order."""
    frames = sorted(int(m.group(1)) for m in map(_TEX.match, view.members()) if m)
    if not frames:
        raise InputError("texture: the artifact holds no textures/<frame:06d>.exr "
                         "(was it run with write_exr = false?)")
    return frames


def read_texture(view, frame: int) -> np.ndarray:
    """Frame ``frame``'s texture ``(R, R, 4)`` float32 (RGB linear, A = coverage)."""
    from capture_pipeline.exchange.images import decode_exr

    name = texture_member(frame)
    img = decode_exr(view.bytes(name), f"texture {name}")
    if img.ndim != 3 or img.shape[2] != 4 or img.shape[0] != img.shape[1]:
        raise InputError(f"texture {name}: shape {img.shape}, expected a square (R, R, 4) RGBA "
                         "texture with A = coverage")
    return img


def read_texture_planes(view, frame: int, out: np.ndarray | None = None, select=None
                        ) -> tuple[np.ndarray, list[str]]:
    """Frame ``frame``'s texture as its EXR's half-float planes ``(4, R, R)`` and their
    names (``A B G R``, the file's order), decoded into ``out`` when it matches (a reader
    of many frames reuses one buffer); ``select`` names the EXR chunks to decode
    (:func:`capture_pipeline.exchange.exr.decode`), the rest of ``out`` left as it is."""
    from capture_pipeline.exchange.images import decode_exr_planes

    name = texture_member(frame)
    planes, names = decode_exr_planes(view.bytes(name), f"texture {name}", out=out, select=select)
    if (sorted(names) != ["A", "B", "G", "R"] or planes.dtype != np.float16
            or planes.shape[1] != planes.shape[2]):
        raise InputError(f"texture {name}: channels {names} {planes.dtype}, {planes.shape[1]} x "
                         f"{planes.shape[2]}, expected a square half-float RGBA texture with A = coverage")
    return planes, names


#: The ``blend`` stage's artifact (schema ``blended_texture``): the same member names,
#: ``(R, R, 3)`` linear half RGB, every texel set.
BLENDED_SCHEMA = "blended_texture"


def read_blended(view, frame: int) -> np.ndarray:
    """Frame ``frame``'s blended texture ``(R, R, 3)`` float32 linear RGB."""
    from capture_pipeline.exchange.images import decode_exr

    name = texture_member(frame)
    img = decode_exr(view.bytes(name), f"blended texture {name}")
    if img.ndim != 3 or img.shape[2] not in (3, 4) or img.shape[0] != img.shape[1]:
        raise InputError(f"blended texture {name}: shape {img.shape}, expected a square (R, R, 3) RGB texture")
    return np.ascontiguousarray(img[:, :, :3])
