"""``fbnav bench vision``: time each matcher on the same simulated frames, in one run.

What is timed: one ``locate(frame, prior)`` call per frame (640×480 by default, OpenCV on one
thread, warm: every matcher first runs the frames once untimed, so map-feature caches are filled as
they would be in flight). The frames come from the simulated camera (appearance ``perturbed``) along
an orbit over the procedural map; the prior is the true pose with its position offset by a seeded
3 m error and the attitude by 0.5° / 2° (roll-pitch / yaw). Wall time per call
(``time.perf_counter``, the target's measure) and the calling thread's CPU time
(``time.thread_time``, which a loaded machine inflates much less) are both reported, and for the
robust matcher the median thread CPU of each stage (``Registration.timing_ms``: footprint,
rectify, detect, map, match, msac, solve; frames that fail early report fewer stages).

:func:`bench_reloc` times relocalisation over a whole map with and without a map feature index
(``fbnav map index MAP --measure-reloc N``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any

import cv2
import numpy as np

from fusion.config import FbnavConfig, VisionConfig, override
from fusion.localizer import LocalizerPrior
from fusion.rotations import nav_R_body_from_euler
from fusion.types import CameraFrame, VisionFix
from vision.camera import CameraModel
from vision.localize.robust import RobustLocalizer
from vision.maps import GeoMap, load_map
from vision.maps.index import FeatureIndex
from vision.simcam import CameraSource, SimulatedCamera

TARGET_MEDIAN_MS = 10.0
TARGET_P99_MS = 30.0


def _orbit_frames(geo_map: GeoMap, camera: CameraModel, n_frames: int, seed: int,
                  height_agl_m: float, radius_m: float, centre_ne: tuple[float, float] = (0.0, 0.0),
                  area_ne: tuple[float, float, float, float] | None = (-420, 420, -420, 420),
                  ) -> list[tuple[CameraFrame, LocalizerPrior, tuple[float, float]]]:
    """Simulated frames along an orbit with seeded priors (module docstring)."""
    rng = np.random.default_rng(seed)
    source = CameraSource.build(geo_map, "perturbed", seed=seed, area_ne=area_ne)
    simcam = SimulatedCamera(camera, source)
    frames: list[tuple[CameraFrame, LocalizerPrior, tuple[float, float]]] = []
    for k in range(n_frames):
        a = 2 * math.pi * k / n_frames
        ne = (centre_ne[0] + radius_m * math.cos(a), centre_ne[1] + radius_m * math.sin(a))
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
    return frames


def bench_vision(n_frames: int = 40, matchers: tuple[str, ...] = ("robust", "paper"),
                 seed: int = 0, height_agl_m: float = 100.0) -> dict[str, Any]:
    """Median / p99 milliseconds per ``locate`` for each matcher (see the module docstring)."""
    from logs.replay import make_localizer  # the same construction replay uses

    cv2.setNumThreads(1)
    geo_map = load_map("builtin:procedural?size_m=900x900&gsd_m=0.25")
    camera = CameraModel.default()
    frames = _orbit_frames(geo_map, camera, n_frames, seed, height_agl_m, 120.0)
    out: dict[str, Any] = {"what": "one locate(frame, prior) per frame, warm, one OpenCV thread",
                           "frames": n_frames, "image": [camera.width, camera.height],
                           "target_median_ms": TARGET_MEDIAN_MS, "target_p99_ms": TARGET_P99_MS,
                           "cpu_count": os.cpu_count(), "load_average_1min": os.getloadavg()[0]}
    for name in matchers:
        loc = make_localizer(override(FbnavConfig(), "vision.matcher", name), geo_map, camera)
        for frame, prior, _ in frames:  # warm-up pass (caches), untimed
            loc.locate(frame, prior)
        times, cpu, errors, fixes = [], [], [], 0
        stages: dict[str, list[float]] = {}
        for frame, prior, ne in frames:
            t0, c0 = time.perf_counter(), time.thread_time()
            result = loc.locate(frame, prior)
            times.append(1e3 * (time.perf_counter() - t0))
            cpu.append(1e3 * (time.thread_time() - c0))
            reg = getattr(loc, "last", None)  # the robust matcher's stage CPU times
            for stage, ms in getattr(reg, "timing_ms", {}).items():
                stages.setdefault(stage, []).append(ms)
            if isinstance(result, VisionFix):
                fixes += 1
                errors.append(math.hypot(result.north_m - ne[0], result.east_m - ne[1]))
        ms = np.asarray(times)
        out[name] = {
            "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "cpu_median_ms": float(np.median(cpu)), "cpu_p99_ms": float(np.percentile(cpu, 99)),
            "cpu_stage_median_ms": {k: float(np.median(v)) for k, v in stages.items()},
            "fix_rate": fixes / n_frames,
            "mean_error_m": float(np.mean(errors)) if errors else None,
            "meets_target": bool(np.median(ms) <= TARGET_MEDIAN_MS
                                 and np.percentile(ms, 99) <= TARGET_P99_MS),
        }
    return out


def bench_reloc(geo_map: GeoMap, camera: CameraModel, index: FeatureIndex | None,
                n_frames: int = 5, seed: int = 0, height_agl_m: float = 100.0,
                config: VisionConfig | None = None) -> dict[str, Any]:
    """Relocalisation time (thread CPU ms) over the whole map, without and with ``index``.

    Frames: an orbit of ``n_frames`` simulated views (appearance ``perturbed``) around the map's
    centre; each is located with ``relocalise=True`` and a prior covariance covering the map (a
    lost aircraft). For each variant a **fresh** localiser is made (what a process restarted in
    flight has): ``first_ms`` is its first relocalisation (cold: without the index it extracts
    the map features of every window it searches), ``warm_median_ms`` the median of the rest.
    """
    cv2.setNumThreads(1)
    cfg = VisionConfig() if config is None else config
    n0, n1, e0, e1 = geo_map.bounds_ne
    centre = (0.5 * (n0 + n1), 0.5 * (e0 + e1))
    half = 0.5 * max(n1 - n0, e1 - e0)
    radius = min(0.25 * min(n1 - n0, e1 - e0), 150.0)
    frames = _orbit_frames(geo_map, camera, n_frames, seed, height_agl_m, radius, centre,
                           area_ne=None)
    sigma = half / cfg.search_sigma * 1.2  # the search box covers the whole map
    out: dict[str, Any] = {"what": "relocalise=True over the whole map, fresh localiser, "
                                   "thread CPU ms", "frames": n_frames,
                           "map_bounds_ne_m": list(geo_map.bounds_ne),
                           "load_average_1min": os.getloadavg()[0]}
    variants: list[tuple[str, FeatureIndex | None]] = [("without_index", None)]
    if index is not None:
        variants.append(("with_index", index))
    for name, idx in variants:
        loc = RobustLocalizer(geo_map, camera, dataclasses.replace(cfg, feature_index="off"),
                              index=idx)
        times, errors, fixes = [], [], 0
        for frame, prior, ne in frames:
            lost = dataclasses.replace(prior, covariance_ne=np.eye(2) * sigma**2, relocalise=True)
            c0 = time.thread_time()
            result = loc.locate(frame, lost)
            times.append(1e3 * (time.thread_time() - c0))
            if isinstance(result, VisionFix):
                fixes += 1
                errors.append(math.hypot(result.north_m - ne[0], result.east_m - ne[1]))
        out[name] = {"first_ms": times[0],
                     "warm_median_ms": float(np.median(times[1:])) if len(times) > 1 else None,
                     "fix_rate": fixes / n_frames,
                     "mean_error_m": float(np.mean(errors)) if errors else None}
    return out
