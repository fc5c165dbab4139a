"""Gaussian pyramids: low-pass levels of ``(H, W[, C])`` float32 images.

Each level is a 5-tap binomial blur followed by 2x decimation (Burt & Adelson, "The
Laplacian pyramid as a compact image code", IEEE Trans. Communications 1983), computed
by ``cv2.pyrDown`` (border reflected, the even pixels kept, output ``((W + 1) // 2,
(H + 1) // 2)``).  Level pixel ``i`` is centred on full-resolution pixel ``2^level i``,
so a full-resolution position ``p`` (pixel centres at integers) is ``p / 2^level`` in the
level.
"""

from __future__ import annotations

import cv2
import numpy as np


def lowpass_pyramid(img: np.ndarray, level: int) -> np.ndarray:
    """Gaussian pyramid level ``level`` (>= 0; 0 returns ``img`` itself) of ``img``."""
    out = img
    for _ in range(level):
        out = cv2.pyrDown(out)
    return out
