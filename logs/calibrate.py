"""Reading a log + video segment into calibration inputs (:mod:`vision.calibration`).

:func:`read_segment` reads the telemetry log (attitude, air data, GPS) into a
:class:`~vision.calibration.track.NavTrack`, streams the frames of ``[t_from_s, t_to_s]`` (camera
clock) whose time the healthy GPS covers, and extracts each frame's camera-pixel <-> ground-point
pairs against the map at the pose the autopilot reports (nominal camera, no clock offset: the
offset is what the calibration solves). Frames are read with a video offset of 0, so their
``t_s`` is the camera clock. A scenario folder gives ``telemetry.tlog``, ``video.mp4``,
``frames.csv`` and ``camera.toml`` — never ``truth.csv`` or ``scenario.json``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fusion.config import FbnavConfig
from fusion.errors import InputError, MissingStreamError
from fusion.rotations import nav_R_body_from_euler
from logs.flight_log import read_flight_log
from logs.tlog_reader import ATTITUDE, GPS_RAW_INT, VFR_HUD
from logs.video import UnreadableFrame, open_frame_source
from vision.calibration.correspondences import (
    CorrespondenceExtractor,
    FrameCorrespondences,
    MatchSettings,
)
from vision.calibration.track import NavTrack, NavTrackBuilder
from vision.camera import CameraModel, load_camera
from vision.maps import GeoMap


@dataclass(frozen=True, slots=True)
class SegmentFiles:
    """The files of one calibration segment."""

    telemetry: Path
    frames: Path
    frame_times: Path | None
    camera: Path | None

    @classmethod
    def scenario(cls, folder: str | Path) -> SegmentFiles:
        """A simulator scenario folder (telemetry.tlog, video.mp4 + frames.csv, camera.toml)."""
        d = Path(folder)
        for name in ("telemetry.tlog", "video.mp4", "frames.csv"):
            if not (d / name).is_file():
                raise InputError(f"{d}: not a scenario folder with video (no {name})")
        cam = d / "camera.toml"
        return cls(d / "telemetry.tlog", d / "video.mp4", d / "frames.csv",
                   cam if cam.is_file() else None)


@dataclass(frozen=True, slots=True, eq=False)
class CalibrationSegment:
    """Calibration inputs read from files: the track, the frames' correspondences, the camera.

    ``frames_read`` counts frames in the time window with healthy GPS; ``frames_unmatched`` those
    without enough inliers; ``cpu_s`` the process CPU time spent extracting.
    """

    track: NavTrack
    frames: tuple[FrameCorrespondences, ...]
    camera: CameraModel
    frames_read: int
    frames_unmatched: int
    frames_unreadable: int
    cpu_s: float


def read_track(telemetry: Path, geo_map: GeoMap, config: FbnavConfig) -> NavTrack:
    """The log's attitude, baro height and healthy GPS as a NavTrack in the map's frame."""
    log = read_flight_log(telemetry, require=(ATTITUDE, VFR_HUD, GPS_RAW_INT))
    builder = NavTrackBuilder(geo_map.ltp, geo_map.ground_elevation_amsl_m, config.gps)
    for stream in (log.attitude, log.air_data, log.gps):
        for s in stream:
            builder.add(s)
    try:
        return builder.track()
    except MissingStreamError as exc:
        raise MissingStreamError(f"{telemetry}: {exc}") from None


def read_segment(files: SegmentFiles, geo_map: GeoMap, camera: CameraModel | None = None, *,
                 config: FbnavConfig | None = None, t_from_s: float = -math.inf,
                 t_to_s: float = math.inf, rate_hz: float = 0.0,
                 settings: MatchSettings | None = None, progress: bool = False
                 ) -> CalibrationSegment:
    """Read a segment (see the module docstring); ``rate_hz`` > 0 thins the frames."""
    config = config or FbnavConfig()
    if camera is None:
        if files.camera is None:
            raise InputError(f"{files.frames}: no camera model (give --camera CAMERA.toml)")
        camera = load_camera(files.camera)
    if not t_from_s < t_to_s:
        raise InputError(f"calibration window --from {t_from_s} --to {t_to_s} is empty")
    track = read_track(files.telemetry, geo_map, config)
    settings = settings or MatchSettings(max_slant_range_m=config.vision.max_slant_range_m,
                                         min_depression_deg=config.vision.min_depression_deg)
    extractor = CorrespondenceExtractor(geo_map, camera, settings)
    source = open_frame_source(files.frames, files.frame_times, 0.0,
                               (camera.width, camera.height))
    out: list[FrameCorrespondences] = []
    read = unmatched = unreadable = 0
    cpu0 = time.process_time()
    bar = tqdm(desc="calibration frames", unit="frame", disable=not progress)
    for frame in source.frames(rate_hz, include_unreadable=True):
        if not t_from_s <= frame.t_s <= t_to_s:
            if frame.t_s > t_to_s:
                break
            continue
        if not bool(track.covered(frame.t_s, margin_s=1.0)):
            continue
        read += 1
        bar.update(1)
        if isinstance(frame, UnreadableFrame):
            unreadable += 1
            continue
        pose = track.at(np.array([frame.t_s]))
        R = nav_R_body_from_euler(float(pose.roll_rad[0]), float(pose.pitch_rad[0]),
                                  float(pose.yaw_rad[0]))
        h = float(pose.height_agl_m[0])
        fc = None
        if h > 2.0:
            fc = extractor.extract(frame.image, frame.t_s, R, (float(pose.north_m[0]),
                                   float(pose.east_m[0])), h, frame.frame_index)
        if fc is None:
            unmatched += 1
        else:
            out.append(fc)
    bar.close()
    return CalibrationSegment(track, tuple(out), camera, read, unmatched, unreadable,
                              time.process_time() - cpu0)
