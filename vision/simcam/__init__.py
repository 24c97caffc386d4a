"""Simulated camera: an independent ray-casting renderer of the ground with appearance change.

* :class:`CameraSource` (``source.py``): the ground texture the camera sees, built once per
  simulation from the reference map (or another map) at a different resolution, with seeded static
  scene changes for the chosen level (``same``, ``mild``, ``perturbed``, ``hard``).
* :mod:`vision.simcam.appearance`: the levels, the static scene changes and the per-frame
  photometric effects.
* :class:`SimulatedCamera` (``raycast.py``): per-pixel ray casting with lens distortion and
  supersampling along the TRUE pose; returns the BGR frame and the mask of pixels that saw valid
  map texture.

This package never imports the reference renderer (``vision.render``): the two are independent
code paths, and at level ``same`` they must agree within interpolation error.
"""

from vision.simcam.appearance import (
    LEVELS,
    AppearanceLevel,
    StaticChangeSummary,
    appearance_level,
    apply_frame_effects,
    apply_static_changes,
    motion_blur_kernel,
)
from vision.simcam.raycast import SimulatedCamera, blur_from_motion
from vision.simcam.source import MAX_SOURCE_PX, CameraSource

__all__ = [
    "LEVELS",
    "MAX_SOURCE_PX",
    "AppearanceLevel",
    "CameraSource",
    "SimulatedCamera",
    "StaticChangeSummary",
    "apply_frame_effects",
    "apply_static_changes",
    "appearance_level",
    "blur_from_motion",
    "motion_blur_kernel",
]
