"""The ``track`` stage (issue 12) is being built here: Topo4D-style fixed-topology 4D
tracking of an ingested capture on a calibrated rig, one mesh per frame in the
template's topology.  Its ``Config``, ``VERSION`` and ``Stage`` declaration come later.

So far: :mod:`stages.track.blink`, the blink initialisation's eye-closure measure (per
eye and frame, from Mediapipe FaceMesh's eye aspect ratio in the frontal views, with a
photometric fallback on the eyelid region), which drives the template's
``eyeBlink_L`` / ``eyeBlink_R`` blendshapes before each frame's optimisation.
"""
