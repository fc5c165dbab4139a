"""Filling undefined pixels of an image from their nearest defined ones.

``values (H, W, C)`` (any dtype) with a mask ``known (H, W)`` bool: every unknown pixel
takes the value of its nearest known pixel (Euclidean distance, ``cv2.distanceTransform``
with a 5x5 mask, Borgefors 1986), so a later bilinear or Gaussian filter never mixes in
undefined values.
"""

from __future__ import annotations

import cv2
import numpy as np


def fill_nearest(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Dense ``(H, W, C)``: each unknown pixel copied from its nearest known one
    (``values`` itself when all or none are known)."""
    if known.all() or not known.any():
        return values
    _, labels = cv2.distanceTransformWithLabels((~known).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    flat_known = np.flatnonzero(known)
    lab = labels.reshape(-1)
    lab2flat = np.zeros(int(lab.max()) + 1, dtype=np.int64)
    lab2flat[lab[flat_known]] = flat_known
    src = lab2flat[lab]
    H, W = known.shape
    return values.reshape(H * W, -1)[src].reshape(values.shape)
