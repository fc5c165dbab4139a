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
# (filled by calib/: RMS, uncertainty, colour ΔE thresholds)

# ---------------------------------------------------------------- texture
# (filled by stages/texture.py: PSNR/SSIM, seam, flicker thresholds)
