"""Tolerances and thresholds, in one place, each with its reason.

Stages import their QA thresholds from here so that a reviewer can read in one file
what "good enough" means and why.  Sections: engine, capture/ingest, calibration,
texture.  Keep each entry a constant with a comment saying where its value comes from.
"""

# ---------------------------------------------------------------- engine
#: Frames per chunk for chunked stages: one second at 60 FPS keeps a 1-minute subject
#: at 60 blobs per camera stream while a chunk still fits a worker's memory at 8K.
CHUNK_FRAMES = 60

# ---------------------------------------------------------------- capture / ingest
#: Audio may differ from frame_count / fps (after the declared offset) by at most this
#: many frames: recorders start and stop audio on their own clock.
AUDIO_SYNC_TOLERANCE_FRAMES = 1.0

# ---------------------------------------------------------------- calibration
#: Per-camera reprojection RMS (px) above which a calibration is flagged: sub-pixel
#: corner detectors reach 0.1-0.3 px on sharp boards (OpenCV's own sample calibration
#: of its left01..14 chessboards reports 0.39 px); 0.5 px means blur, bad corners or a
#: lens the 5-term model does not fit.
CALIB_RMS_MAX_PX = 0.5
#: RMS over the image of a camera's 1-sigma projection uncertainty (px, mrcal-style,
#: from the intrinsics' covariance): above this the board poses did not constrain the
#: lens well enough (too few poses, poor coverage); texture sampling wants < 0.25 px.
CALIB_UNCERTAINTY_MAX_PX = 0.25
#: Cross-validation: RMS projection difference (px) between calibrations on two halves
#: of the board poses.  mrcal's guidance is that it should be of the order of the
#: uncertainty; 0.5 px flags a model that does not fit or poses that disagree.
CALIB_CROSSVAL_MAX_PX = 0.5
#: Mean CIEDE2000 of corrected chart patches to the reference (issue 4's acceptance;
#: ~1 is the just-noticeable difference, an affine 3x4 fit of a good camera gets < 1.5).
CALIB_DE_REFERENCE_MAX = 1.5
#: Mean CIEDE2000 between any two cameras' corrected patches (issue 4): cameras must
#: agree with each other better than with the printed chart.
CALIB_DE_BETWEEN_MAX = 1.0
#: Minimum fraction of a camera's board detections that pass the checks (homography, view
#: outliers, agreement with the other cameras, a session-wide wrong spec): what it guards
#: against is images systematically wrong for one camera (blur, a moving board, a camera
#: out of sync) or a wrong board spec.  Images where the board is not found or too little
#: of it is in frame (no markers, too few corners: a board half out of frame, as an
#: operator covering the image's corners shoots) are not counted, nor is one view's marker
#: check (corner noise on small squares fails it in 45 % of the demo's right-spec views; a
#: wrong spec is judged over the whole session): the demo's session read 0.25, then 0.296.
CALIB_MIN_DETECTION_FRACTION = 0.3
#: A camera whose bundle-adjusted reprojection RMS exceeds this (px; 6 x CALIB_RMS_MAX_PX)
#: is not calibrated but failed (a lens model that cannot fit, views of another board):
#: the real four-webcam rig of issue 15 returned one camera at "RMS several px".
CALIB_FAILED_RMS_PX = 3.0
#: ...and so is one whose focal length is more than this x (or under 1/this of) the other
#: cameras' median (three or more cameras): rigs mix lenses within ~3x (a 16 mm and a 50 mm
#: on one sensor), the failed webcam of issue 15 came out at 40x its neighbours'.
CALIB_FAILED_FOCAL_RATIO = 10.0
#: Smallest board square (side, px in the image) at which ``calib.targets.detect`` finds a
#: ChArUco board (markers 2/3 of a square, DICT_5X5_250, the stage's default config).
#: Measured on the simulator's session (seed 1, 6 cameras, the 139 board views of the
#: shared poses, rendered at 1/16, 3/32, 7/64 and 1/8 scale; square size from the true
#: projection): no view with squares under 26 px was accepted (0 of 281; 1/16 scale, median
#: 14 px, and 3/32, median 21.5 px, give 0 of 139 each), 26-28 px 2 of 29, 28-30 px 21 of 42,
#: 30-32 px 17 of 19, 32 px and up 23 of 24.  OpenCV's CharucoDetector alone decodes the
#: markers from 18-20 px (10 of 24; 20-22 px 35 of 49, all from 22 px): what rejects the
#: views between 20 and 28 px is the marker-corner check (``marker_tol`` x a square, 0.74 px
#: at 21 px, below the ArUco corners' own error at that size).  At 1/8 scale, the demo's,
#: the squares' median is 28-29 px and every camera keeps >= 5 views above this.
CALIB_CHARUCO_MIN_SQUARE_PX = 28.0
#: The same for plain chessboards (``cv2.findChessboardCorners``): synthetic 12x9 boards
#: rotated by up to 20 deg, 1 % noise, 10 per size: found 7 of 10 at 7 px squares, 10 of 10
#: from 8 px.
CALIB_CHESSBOARD_MIN_SQUARE_PX = 8.0
#: A camera needs this many board views whose squares reach the size above for the
#: simulator to call its session calibratable (the calibrate stage's ``min_views``).
CALIB_MIN_VIEWS = 4
# Acceptance on the synthetic 24-camera rig at 1/4 scale, noise on (issue 4 "Must show";
# tests/calib/test_synthetic_rig.py).  The simulator's sensor noise and 2x2 supersampled
# board rendering leave sub-pixel detectors ~0.1-0.2 px of corner noise, so:
#: RMS reprojection error of every camera (px): what corner noise alone leaves.
CALIB_SYNTH_RMS_MAX_PX = 0.3
#: Camera centre error after removing the gauge by a rigid transform (mm; no scale: the
#: board's square size makes the solution metric).  1 mm at ~1 m is 1/1000 of the range.
CALIB_SYNTH_CENTRE_MAX_MM = 1.0
#: Camera orientation error after the same alignment (deg); 0.02 deg is ~0.3 px at the
#: rig's ~1000 px focal length at 1/4 scale.
CALIB_SYNTH_ANGLE_MAX_DEG = 0.02
#: Relative focal length error (fx and fy): 0.1 %.
CALIB_SYNTH_FOCAL_REL_MAX = 1e-3
#: Distortion: worst pixel displacement over the image between the estimated and the
#: true distortion (same K), < 0.2 px so that texture sampling does not smear.
CALIB_SYNTH_DISTORTION_MAX_PX = 0.2
# Real data (OpenCV's samples left01..14; tests/calib/test_realdata.py, issue 4):
#: fx, fy against OpenCV's published calibration: 0.5 % (its own run-to-run spread with
#: other corner refinements is ~0.4 %, see test_published_focal_is_pulled_up_by_left02).
CALIB_REAL_FOCAL_REL_MAX = 5e-3
#: cx, cy against the published values (px).
CALIB_REAL_PRINCIPAL_MAX_PX = 2.0
#: Reprojection RMS on left01..14 (px); OpenCV's own sample reports 0.39 px.
CALIB_REAL_RMS_MAX_PX = 0.45

# ---------------------------------------------------------------- texture
# (used by stages/texture.py's QA and tests/stages/test_texture.py; docs/texture.md)
#: Accuracy on the synthetic capture over texels two or more cameras see (issue 5): below
#: ~38 dB errors of a few 8-bit codes become visible in the skin's low-contrast detail.
TEXTURE_MIN_PSNR_DB = 38.0
#: Structural similarity over the same texels (issue 5).
TEXTURE_MIN_SSIM = 0.97
#: Seams: mean colour step across UV seams at most this multiple of the step between
#: neighbouring texels inside islands at the same places (issue 5; seams.seam_ratio);
#: a visible seam line is several times it.
TEXTURE_SEAM_RATIO_MAX = 1.5
#: Temporal consistency: texel std over time of a static head at most this multiple of
#: the std that sensor noise alone leaves after averaging the views (issue 5; measured
#: against a plain weighted average of all views of the same frames).
TEXTURE_FLICKER_RATIO_MAX = 1.2
#: QA warning: a LightStage head should leave fewer than 40% of the template's island
#: texels unseen (back of the head under hair, mouth interior, eyeball leftovers).
TEXTURE_MIN_OBSERVED = 0.6
#: Placement check before texturing (issue 15, stages/texture/placement.py): the share of
#: a frame's mesh vertices that must project into two or more views (in front of the
#: cameras, inside the images, no occlusion test).  A mesh where the rig looks has nearly
#: all (1.0 on the synthetic heads); the unit slip of issue 15 (mesh in mm, rig in scene
#: units) left 0.18% of the texels observed.  0.25 leaves room for meshes reaching beyond
#: the views (a ground plane, a whole body under a face rig).
TEXTURE_MIN_PROJECTED = 0.25
#: ... and the mesh must span at least this fraction of an image diagonal in its best
#: view: a mesh in metres read as mm shrinks about the world origin, which a rig often
#: centres on the subject, so it still "projects", into a few pixels (the synthetic head
#: spans 0.44 of the diagonal of its nearest camera; 0.02 is 70 px of a 2832 x 2128 photo).
TEXTURE_MIN_FOOTPRINT = 0.02

# ---------------------------------------------------------------- track: blink closure
# (stages/track/blink.py; tests/stages/track/test_blink.py, issue 12)
#: |correlation| of the fused eye-closure measure with the true blink weight, per eye
#: (issue 12 measured -0.91..-0.96 with four frontal cameras; 0.85 leaves room for a take
#: whose only blinks are the fastest, 7-8 frames).
TRACK_BLINK_MIN_CORRELATION = 0.85
#: A closure weight at or above this counts as a detected closure (half closed).
TRACK_BLINK_CLOSED_WEIGHT = 0.5
#: Every frame whose true blink weight is at least this must be detected closed (issue 12
#: measured detection from true weights 0.5-0.7; the combined measure on the tests' one-second,
#: two-blink capture detects from 0.59 (left) and 0.71 (right): a frame caught mid-closure at
#: 0.70-0.71 reads 0.43-0.5, so 0.75 leaves that one frame's margin, not more).
TRACK_BLINK_DETECT_FROM_WEIGHT = 0.75
#: Largest closure weight allowed on an open frame (true weight 0): below
#: TRACK_BLINK_CLOSED_WEIGHT, so no false closure, with room for the landmarks' noise.
TRACK_BLINK_OPEN_MAX_WEIGHT = 0.3

# ---------------------------------------------------------------- track: the stage
#: A frame whose final photometric residual (per unit visibility weight) exceeds this
#: multiple of the median of the take's frames so far has diverged (the run stops, naming
#: the frame).  Measured on the seed-100 capture: a blink frame reaches 4.0x the median
#: (the closed lids against the open-eyed reference), a frame whose views are noise (a fit
#: that has lost the face) 411x; 20 sits between them with room on both sides.
TRACK_DIVERGENCE_RATIO = 20.0
#: Frames tracked before the divergence test applies (the median needs a few).
TRACK_DIVERGENCE_MIN_FRAMES = 5

# ---------------------------------------------------------------- blend
# (stages/blend; tests/stages/blend, issue 13)
#: Texels with alpha 1 (full coverage inside the template's mask) against the input texture:
#: the issue's 60 dB (the stage copies their half floats, so it measures bit for bit).
BLEND_UNCHANGED_MIN_PSNR_DB = 60.0
#: Colour step across the blend boundary (and across UV seams of the blended texture) at
#: most this multiple of the step beside it: the texture QA's seam bound (issue 13).
BLEND_BOUNDARY_RATIO_MAX = 1.5
#: CIEDE2000 between the toned template's skin and the subject's (issue 13: 2.5 in a band
#: beside the boundary; ~1 is the just-noticeable difference).
BLEND_TONE_DE_MAX = 2.5

# ---------------------------------------------------------------- align
# (stages/align; tests/stages/align, issue 13)
#: Weighted RMS residual (mm) of a frame's stable region after its rigid fit to the
#: subject's reference above which the QA flags the frame: the simulator's ground-truth
#: meshes leave 0.05-0.09 mm (expressions and soft tissue on the stable region; a tracker's
#: noise adds its own, ~0.1-0.2 mm on the issue-12 measurements).
ALIGN_RESIDUAL_MAX_MM = 1.0
