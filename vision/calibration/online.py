"""Online calibration during the GPS-healthy phase of a flight (for ``fbnav link``).

:class:`OnlineCalibrator` is fed the same samples the navigator gets (attitude, air data, GPS)
and the camera frames, one by one. While GPS is healthy each frame is matched against the map at
the pose the autopilot reports (:class:`~vision.calibration.correspondences.CorrespondenceExtractor`)
and its correspondences are kept; every ``solve_every`` new frames the joint estimate
(:func:`~vision.calibration.estimate.calibrate`) is recomputed over all kept frames (at most
``max_frames``: beyond, every other frame is dropped, so the time span is kept). :attr:`ready`
says when the estimate can be relied on (:class:`ReadyCriterion`: enough frames, every unknown
observable, the mount and offset sigmas below their limits, and the last two solves agreeing
within 3 sigma). Nothing here does I/O; frames that arrive while GPS is unhealthy are ignored.

Frame times: ``CameraFrame.t_s`` is the **camera** clock here (the frame source opened with a
video offset of 0), since the offset is what is being estimated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fusion.config import GpsConfig
from fusion.errors import FbnavError
from fusion.geodesy import LocalTangentPlane
from fusion.rotations import nav_R_body_from_euler
from fusion.types import CameraFrame
from vision.calibration.correspondences import CorrespondenceExtractor, FrameCorrespondences
from vision.calibration.estimate import CalibrationConfig, CalibrationResult, calibrate
from vision.calibration.track import MAX_GPS_GAP_S, NavTrackBuilder
from vision.camera import CameraModel


@dataclass(frozen=True, slots=True)
class ReadyCriterion:
    """When an online estimate is good enough to rely on (1-sigma limits)."""

    max_mount_sigma_deg: float = 0.1
    max_offset_sigma_s: float = 0.01
    min_frames: int = 40
    agreement_sigma: float = 3.0


def is_ready(result: CalibrationResult | None, previous: CalibrationResult | None,
             criterion: ReadyCriterion) -> tuple[bool, str]:
    """``(ready, why not)`` of ``result`` given the solve before it."""
    if result is None:
        return False, "no estimate yet"
    if result.frames_used < criterion.min_frames:
        return False, f"{result.frames_used} of {criterion.min_frames} frames"
    for e in result.estimates:
        if not e.observable:
            return False, f"{e.name} not observable yet"
        limit = (criterion.max_mount_sigma_deg if e.unit == "deg"
                 else criterion.max_offset_sigma_s if e.unit == "s" else math.inf)
        if e.sigma > limit:
            return False, f"{e.name} sigma {e.sigma:.3g} {e.unit} above {limit:g}"
    if previous is None:
        return False, "waiting for a second solve to confirm"
    for e in result.estimates:
        try:
            p = previous.estimate(e.name)
        except KeyError:
            continue
        if abs(e.value - p.value) > criterion.agreement_sigma * max(e.sigma, p.sigma):
            return False, f"{e.name} moved {e.value - p.value:+.3g} {e.unit} since the last solve"
    return True, ""


class OnlineCalibrator:
    """Incremental mount / clock-offset calibration fed sample by sample (module docstring)."""

    def __init__(self, camera: CameraModel, ltp: LocalTangentPlane, ground_elevation_amsl_m: float,
                 extractor: CorrespondenceExtractor | None = None,
                 config: CalibrationConfig | None = None,
                 criterion: ReadyCriterion | None = None, gps: GpsConfig | None = None,
                 solve_every: int = 25, max_frames: int = 400) -> None:
        self.camera = camera
        self.extractor = extractor
        self.config = config or CalibrationConfig()
        self.criterion = criterion or ReadyCriterion()
        self.solve_every, self.max_frames = max(1, solve_every), max(10, max_frames)
        self._builder = NavTrackBuilder(ltp, ground_elevation_amsl_m, gps or GpsConfig())
        self._frames: list[FrameCorrespondences] = []
        self._new = 0
        self._newest_t = -math.inf
        self.result: CalibrationResult | None = None
        self.previous: CalibrationResult | None = None
        self.last_error = ""
        self.frames_seen = 0
        self.frames_matched = 0

    # ------------------------------------------------------------------ feeding
    def add_sample(self, sample: object) -> None:
        """An AttitudeSample, AirDataSample or GpsSample (others are ignored)."""
        t = getattr(sample, "t_s", None)
        if isinstance(t, float):
            self._newest_t = max(self._newest_t, t)
        self._builder.add(sample)

    def gps_healthy(self, t_s: float | None = None) -> bool:
        """Whether a healthy GPS fix is recent at ``t_s`` (default: the newest sample time)."""
        t = self._newest_t if t_s is None else t_s
        return t - self._builder.last_gps_t_s <= MAX_GPS_GAP_S

    def add_frame(self, frame: CameraFrame) -> bool:
        """Match one frame at the reported pose and keep its correspondences; True if kept."""
        self.frames_seen += 1
        if self.extractor is None or not self.gps_healthy(frame.t_s):
            return False
        try:
            track = self._builder.track()
        except FbnavError:
            return False
        pose = track.at(np.array([frame.t_s]))
        h = float(pose.height_agl_m[0])
        if h <= 2.0:
            return False
        R = nav_R_body_from_euler(float(pose.roll_rad[0]), float(pose.pitch_rad[0]),
                                  float(pose.yaw_rad[0]))
        fc = self.extractor.extract(frame.image, frame.t_s, R, (float(pose.north_m[0]),
                                    float(pose.east_m[0])), h, frame.frame_index)
        if fc is None:
            return False
        self.add_correspondences(fc)
        return True

    def add_correspondences(self, fc: FrameCorrespondences) -> None:
        """Keep one frame's correspondences (already extracted)."""
        self.frames_matched += 1
        self._frames.append(fc)
        self._new += 1
        if len(self._frames) > self.max_frames:
            self._frames = self._frames[::2]

    # ------------------------------------------------------------------ solving
    def update(self, force: bool = False) -> CalibrationResult | None:
        """Re-solve when ``solve_every`` frames arrived since the last solve (or ``force``)."""
        if not force and self._new < self.solve_every:
            return None
        self._new = 0
        try:
            result = calibrate(self._frames, self._builder.track(), self.camera, self.config)
        except FbnavError as exc:
            self.last_error = str(exc)
            return None
        self.previous, self.result = self.result, result
        self.last_error = ""
        return result

    @property
    def ready(self) -> bool:
        """True when the current estimate meets the :class:`ReadyCriterion`."""
        return is_ready(self.result, self.previous, self.criterion)[0]

    def status(self) -> str:
        """One line for a ground-station message (STATUSTEXT holds 50 characters per chunk)."""
        ok, why = is_ready(self.result, self.previous, self.criterion)
        if self.result is None:
            return f"calib: {len(self._frames)} frames, " + (self.last_error or why)
        r = self.result
        tilt, yaw = r.estimate("tilt_correction_deg"), r.estimate("yaw_correction_deg")
        off = r.estimate("video_offset_s")
        head = "calib READY" if ok else "calib"
        return (f"{head}: tilt {tilt.value:+.2f}±{tilt.sigma:.2f} yaw {yaw.value:+.2f}±"
                f"{yaw.sigma:.2f} deg dt {off.value:+.3f}±{off.sigma:.3f} s"
                + ("" if ok else f" ({why})"))

    @property
    def frames(self) -> tuple[FrameCorrespondences, ...]:
        return tuple(self._frames)

