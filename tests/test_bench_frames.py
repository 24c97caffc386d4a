"""The memory benchmark's cheap frame renderer (logs/bench_frames.py) shows the same scene as the
reference renderer (vision/render.py) at the same pose, and is deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.rotations import nav_R_body_from_euler
from logs.bench_frames import DirectRenderer
from vision.camera import CameraModel
from vision.maps import procedural_map
from vision.render import render_reference_view

CAMERA = CameraModel(160, 120, 138.6, 138.6, 79.5, 59.5, tilt_down_deg=45.0)
POSES = [  # (roll, pitch, yaw) rad, (north, east) m, height m: inside, across a seam, at the edge
    ((0.0, 0.0, 0.3), (40.0, -30.0), 80.0),
    ((0.1, -0.05, 2.0), (0.0, 0.0), 60.0),
    ((-0.2, 0.05, -1.2), (-60.0, 70.0), 100.0),
]


@pytest.fixture(scope="module")
def small_map():
    return procedural_map(2, size_m=(300.0, 300.0), gsd_m=0.5)


@pytest.mark.parametrize("camera", [CAMERA, CameraModel(160, 120, 138.6, 138.6, 79.5, 59.5,
                                                        k1=-0.2, k2=0.05)],
                         ids=["pinhole", "distorted"])
def test_direct_frames_match_the_reference_render(small_map, camera: CameraModel) -> None:
    render = DirectRenderer(small_map, camera)
    for (roll, pitch, yaw), ne, h in POSES:
        R = nav_R_body_from_euler(roll, pitch, yaw)
        ref = render_reference_view(small_map, camera, R, ne, h)
        img = render(R, ne, h)
        assert img.shape == (120, 160, 3) and img.dtype == np.uint8
        valid = img.any(axis=-1)
        # the same pixels are imagery (the reference erodes its crop mask: edges may differ)
        assert np.mean(valid != ref.valid) < 0.03
        both = valid & ref.valid
        assert both.mean() > 0.3
        # the same scene: one resampling fewer, a few grey levels apart on average
        diff = np.abs(img.astype(int) - ref.image.astype(int))[both]
        assert diff.mean() < 4.0
        assert np.array_equal(render(R, ne, h), img)  # deterministic


def test_no_ground_in_view_gives_a_black_frame(small_map) -> None:
    up = nav_R_body_from_euler(0.0, math.radians(80.0), 0.0)  # nose up: camera above the horizon
    img = DirectRenderer(small_map, CAMERA)(up, (0.0, 0.0), 80.0)
    assert not img.any()
