"""``fbnav bench vision``: time each matcher on the same simulated frames, in one run.

What is timed: one ``locate(frame, prior)`` call per frame (640×480 by default, OpenCV on one
thread, warm: every matcher first runs the frames once untimed, so map-feature caches are filled as
they would be in flight). The frames come from the simulated camera (appearance ``perturbed``) along
an orbit over the procedural map; the prior is the true pose with its position offset by a seeded
3 m error and the attitude by 0.5° / 2° (roll-pitch / yaw). Wall time per call
(``time.perf_counter``, the target's measure) and the calling thread's CPU time
(``time.thread_time``, which a loaded machine inflates much less) are both reported.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import cv2
import numpy as np

from fusion.config import FbnavConfig, override
from fusion.localizer import LocalizerPrior
from fusion.rotations import nav_R_body_from_euler
from fusion.types import CameraFrame, VisionFix
from vision.camera import CameraModel
from vision.maps import load_map
from vision.simcam import CameraSource, SimulatedCamera

TARGET_MEDIAN_MS = 10.0
TARGET_P99_MS = 30.0


def bench_vision(n_frames: int = 40, matchers: tuple[str, ...] = ("robust", "paper"),
                 seed: int = 0, height_agl_m: float = 100.0) -> dict[str, Any]:
    """Median / p99 milliseconds per ``locate`` for each matcher (see the module docstring)."""
    from logs.replay import make_localizer  # the same construction replay uses

    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    geo_map = load_map("builtin:procedural?size_m=900x900&gsd_m=0.25")
    camera = CameraModel.default()
    source = CameraSource.build(geo_map, "perturbed", seed=seed, area_ne=(-420, 420, -420, 420))
    simcam = SimulatedCamera(camera, source)
    frames: list[tuple[CameraFrame, LocalizerPrior, tuple[float, float]]] = []
    radius = 120.0
    for k in range(n_frames):
        a = 2 * math.pi * k / n_frames
        ne = (radius * math.cos(a), radius * math.sin(a))
        yaw, roll, pitch = a + math.pi / 2, math.radians(20.0), math.radians(2.0)
        image, _ = simcam.render(nav_R_body_from_euler(roll, pitch, yaw), ne, height_agl_m, rng)
        prior = LocalizerPrior(
            t_s=0.2 * k, north_m=ne[0] + 3.0 * rng.standard_normal(),
            east_m=ne[1] + 3.0 * rng.standard_normal(), covariance_ne=np.eye(2) * 25.0,
            roll_rad=roll + math.radians(0.5) * rng.standard_normal(),
            pitch_rad=pitch + math.radians(0.5) * rng.standard_normal(),
            yaw_rad=yaw + math.radians(2.0) * rng.standard_normal(), height_agl_m=height_agl_m,
        )
        frames.append((CameraFrame(0.2 * k, image, k), prior, ne))
    out: dict[str, Any] = {"what": "one locate(frame, prior) per frame, warm, one OpenCV thread",
                           "frames": n_frames, "image": [camera.width, camera.height],
                           "target_median_ms": TARGET_MEDIAN_MS, "target_p99_ms": TARGET_P99_MS,
                           "cpu_count": os.cpu_count(), "load_average_1min": os.getloadavg()[0]}
    for name in matchers:
        loc = make_localizer(override(FbnavConfig(), "vision.matcher", name), geo_map, camera)
        for frame, prior, _ in frames:  # warm-up pass (caches), untimed
            loc.locate(frame, prior)
        times, cpu, errors, fixes = [], [], [], 0
        for frame, prior, ne in frames:
            t0, c0 = time.perf_counter(), time.thread_time()
            result = loc.locate(frame, prior)
            times.append(1e3 * (time.perf_counter() - t0))
            cpu.append(1e3 * (time.thread_time() - c0))
            if isinstance(result, VisionFix):
                fixes += 1
                errors.append(math.hypot(result.north_m - ne[0], result.east_m - ne[1]))
        ms = np.asarray(times)
        out[name] = {
            "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "cpu_median_ms": float(np.median(cpu)), "cpu_p99_ms": float(np.percentile(cpu, 99)),
            "fix_rate": fixes / n_frames,
            "mean_error_m": float(np.mean(errors)) if errors else None,
            "meets_target": bool(np.median(ms) <= TARGET_MEDIAN_MS
                                 and np.percentile(ms, 99) <= TARGET_P99_MS),
        }
    return out
