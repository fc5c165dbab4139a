"""Frame-A silhouettes (stages/track/silhouette.py) on the blink tests' capture (seed 100,
12 views at 1024x750; tests/stages/track/test_blink.py): the masks against the true mesh's
rasterised silhouette, and the fit from the landmark registration against the true frame-0
mesh over the tracked vertices."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.geometry.camera import project32, scale_intrinsics
from capture_pipeline.geometry.raster import depth_buffer
from stages.track import silhouette as sil
from tests.stages.track.test_photometric import SYNTH, _Capture


@pytest.fixture(scope="module")
def cap() -> _Capture:
    pytest.importorskip("mediapipe")
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    return _Capture(cached_synth(**SYNTH, audio=speech_wav()))


def test_masks_match_the_true_silhouettes(cap):
    """IoU >= 0.99 in every view (measured 0.995-0.996) at half the view's size."""
    import cv2

    faces = np.asarray(cap.template.faces)
    for cam, img in zip(cap.cameras, cap.images(0)):
        w, h = cam.size[0] // 2, cam.size[1] // 2
        m = sil.segment(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA))
        xy, z = project32(cap.vertices[0], scale_intrinsics(cam.K, w / cam.size[0]), cam.dist, cam.R, cam.t, (w, h))
        true = np.isfinite(depth_buffer(xy, z, faces, w, h))
        iou = (m & true).sum() / (m | true).sum()
        assert iou >= 0.99, (cam.id, iou)


def test_fit_from_the_landmark_registration_halves_the_error(cap):
    """Mean error over the tracked vertices at least halved (measured 7.4 -> 3.3 mm with the
    landmark fit's expressions held, the default; 4.9 mm when the 53 weights are fitted too)
    and below 4 mm; the silhouette residual's median under 1.5 px at the fit's scale."""
    from capture_pipeline.exchange.images import read_image
    from stages.track.register import register_frame

    t = cap.template
    imgs8 = {c.id: read_image(cap.root / "capture" / "cameras" / c.id / "000000.png") for c in cap.cameras}
    reg = register_frame(imgs8, {c.id: c for c in cap.cameras}, t)
    fit = sil.fit_silhouettes(t, cap.cameras, cap.images(0), reg.R, reg.t, reg.identity, reg.expressions)

    def mean_err(V):
        d = np.asarray(V, np.float64)[cap.tracked] - cap.vertices[0, cap.tracked]
        return float(np.linalg.norm(d, axis=1).mean())

    before, after = mean_err(reg.vertices), mean_err(fit.vertices)
    assert after <= 0.5 * before and after <= 4.0, (before, after)
    assert fit.history[-1][1] <= 1.5, fit.history[-1]
    assert all(m is not None for m in fit.masks)


def test_segment_checks_its_input():
    with pytest.raises(ValueError, match=r"segment: image must have shape \(H, W, 3\), got \(4, 4\)"):
        sil.segment(np.zeros((4, 4), np.float32))
