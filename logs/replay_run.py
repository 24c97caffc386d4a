"""One replay's recording side: the mutable run state that records every event of
:func:`logs.replay.replay` into the MCAP (channels: :mod:`logs.mcap_io`), the frame recording
(JPEG once; the localiser sees the decoded JPEG), the per-stage time budget and the metadata.
"""

from __future__ import annotations

import functools
import math
import platform
import resource
import time
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from fusion.config import FbnavConfig, config_to_mapping, config_to_toml
from fusion.geodesy import LocalTangentPlane
from fusion.localizer import LocalizerPrior
from fusion.models import gps_horizontal_sigma_m
from fusion.navigator import Navigator
from fusion.types import CameraFrame, NoFix, NoFixReason, UpdateDiagnostics, VisionFix, horizontal_sigma_m
from logs import mcap_io as ch
from logs.replay_localize import NO_GPS_PRIOR, LogPrior, RecordingLocalizer
from logs.video import UnreadableFrame
from vision.camera import CameraModel
from vision.maps import GeoMap

if TYPE_CHECKING:  # not at run time: gtsam is imported only when the smoother is built
    from fusion.smoother import FixedLagSmootherNavigator

SOLUTION_RATE_HZ = 10.0
"""Navigation solutions are recorded at most this often (first sample of each 0.1 s bin)."""
JPEG_QUALITY = 80
"""Quality of the JPEG frames recorded on ``/camera/image``; the localiser sees the decoded JPEG."""
STAGES = ("log_reading", "setup", "video_decode", "frame_recording", "telemetry", "navigator",
          "localiser")
"""Stages of :attr:`ReplayResult.stage_s`: CPU seconds (``time.process_time``, so a shared machine
does not inflate them); ``navigator`` excludes the localiser; ``telemetry`` is the remainder."""
GPS_VERTICAL_FACTOR = 1.5
"""GPS LocationFix vertical sigma = this × the horizontal sigma (GPS_RAW_INT has no VDOP in m)."""



def package_versions() -> dict[str, str]:
    """Versions of Python and the packages a recording depends on (looked up once a process:
    ``importlib.metadata`` scans the installed distributions, ~5 ms a call)."""
    return dict(_package_versions())


@functools.cache
def _package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("fbnav", "numpy", "opencv-python-headless", "pymavlink", "mcap",
                "mcap-protobuf-support", "foxglove-schemas-protobuf", "pymap3d"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def _flat(mapping: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in mapping.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def peak_rss_mb() -> float:
    """This process's peak resident set size (MB).

    On Linux the high-water mark of the process's own address space (``VmHWM`` of
    ``/proc/self/status``): ``ru_maxrss`` is preserved across ``execve``, so a process started by
    fork + exec (multiprocessing's ``spawn``, as ``fbnav bench replay`` does) reports at least the
    parent's RSS at the fork — the source of the 634–636 MB "spikes" of first bench runs, whose
    parent had just simulated the hour scenario (docs/replay.md). Elsewhere ``ru_maxrss``.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class ReplayRun:
    """One replay's mutable state (counts, recorder, navigators); see :func:`replay`."""

    def __init__(self, rec: ch.McapRecorder, config: FbnavConfig,
                 nav: Navigator | FixedLagSmootherNavigator,
                 dr: Navigator | None, loc: RecordingLocalizer | None,
                 log_prior: LogPrior | None, ground_m: float) -> None:
        self.rec, self.cfg, self.nav, self.dr, self.loc = rec, config, nav, dr, loc
        self.log_prior, self.ground_m = log_prior, ground_m
        self.next_solution_s = {"nav": -math.inf, "dr": -math.inf}
        self.counts = {"attitude": 0, "air_data": 0, "gps": 0, "gps_ignored": 0, "frames": 0,
                       "fixes": 0, "no_fixes": 0, "fused": 0, "rejected": 0, "solutions": 0,
                       "before_boot": 0}
        self.loop = config.replay.mode
        self.var_up = config.sensors.height_sigma_m ** 2
        self.stage_s = dict.fromkeys(STAGES, 0.0)

    def push(self, sample: Any) -> None:
        started = time.process_time()
        self.nav.push(sample)
        if self.dr is not None:
            self.dr.push(sample)
            self.dr.diagnostics()
        self.stage_s["navigator"] += time.process_time() - started

    def record_frame(self, frame: CameraFrame, arrival_s: float,
                     encoded: tuple[bytes, str] | None) -> CameraFrame:
        """Record the frame's image; return the frame the localiser sees.

        ``encoded`` (bytes and format already stored, from a recording) is written as it is and
        ``frame`` is already its decoded luma. Otherwise the image is JPEG-encoded once and the
        localiser gets the JPEG's decoded **luma** (both localisers work on grey images, and
        libjpeg decodes the Y channel alone at about half the cost of a colour decode): what is
        recorded is exactly what was localised, so a re-replay of the MCAP reproduces it.
        """
        started = time.process_time()
        if encoded is None:
            ok, buf = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if ok:
                encoded = (buf.tobytes(), "jpeg")
                image = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
                if image is not None and image.shape[:2] == frame.image.shape[:2]:
                    frame = CameraFrame(frame.t_s, np.asarray(image, np.uint8), frame.frame_index)
        if encoded is not None:
            self.rec.write_proto(ch.IMAGE, ch.compressed_image(frame.t_s, encoded[0],
                                                               fmt=encoded[1]),
                                 frame.t_s, arrival_s, sequence=frame.frame_index)
        self.stage_s["frame_recording"] += time.process_time() - started
        return frame

    def telemetry(self, stream: int, s: Any) -> None:
        rec = self.rec
        if stream == 0:
            self.counts["attitude"] += 1
            rec.write_json(ch.ATTITUDE, ch.sample_record(s), s.t_s)
        elif stream == 1:
            self.counts["air_data"] += 1
            rec.write_json(ch.AIR_DATA, ch.sample_record(s), s.t_s)
        else:
            used = s.t_s < self.cfg.replay.gps_denied_from_s
            self.counts["gps" if used else "gps_ignored"] += 1
            rec.write_json(ch.GPS, ch.sample_record(s, used=used,
                                                    ignored="" if used else "gps_denied_from_s"),
                           s.t_s)
            if s.has_3d_fix:
                sigma = gps_horizontal_sigma_m(s, self.cfg.gps)
                rec.write_proto(ch.GPS_FIX, ch.location_fix(
                    s.t_s, "gps", s.lat_deg, s.lon_deg, s.alt_amsl_m, np.eye(2) * sigma**2,
                    (GPS_VERTICAL_FACTOR * sigma) ** 2), s.t_s)
            if self.log_prior is not None:
                self.log_prior.add_gps(s)
            if not used:
                return
        if self.log_prior is not None and stream < 2:
            (self.log_prior.att if stream == 0 else self.log_prior.air).append(s)
        self.push(s)

    def frame(self, frame: CameraFrame | UnreadableFrame, arrival_s: float,
              encoded: tuple[bytes, str] | None = None) -> None:
        self.counts["frames"] += 1
        if isinstance(frame, UnreadableFrame):
            self._no_fix(NoFix(frame.t_s, NoFixReason.UNREADABLE_FRAME, frame.detail),
                         frame.frame_index, arrival_s, None)
            return
        frame = self.record_frame(frame, arrival_s, encoded)
        if self.loc is None:
            return
        self.loc.last = None
        diags: tuple[UpdateDiagnostics, ...] = ()
        if self.log_prior is None:  # closed loop: the navigator calls the localiser
            started, loc_before = time.process_time(), self.loc.time_s
            self.nav.push(frame)
            self.stage_s["navigator"] += (time.process_time() - started
                                          - (self.loc.time_s - loc_before))
            diags = self.nav.diagnostics()
            self._diagnostics(diags)
            self._odometry(frame.t_s, frame.frame_index)
            if self.loc.last is None:
                return  # navigator not initialised yet: the frame was not localised
            prior, result = self.loc.last
        else:
            maybe_prior = self.log_prior.prior(frame.t_s)
            if maybe_prior is None:
                self._no_fix(NoFix(frame.t_s, NoFixReason.OFF_MAP, "no valid GPS at this frame"),
                             frame.frame_index, arrival_s, None, reason=NO_GPS_PRIOR)
                return
            prior, result = maybe_prior, self.loc.locate(frame, maybe_prior)
        self.rec.write_json(ch.TIMING, {"kind": "frame", "t_s": frame.t_s,
                                        "frame_index": frame.frame_index,
                                        "localizer_ms": result.quality.time_ms}, frame.t_s)
        if isinstance(result, NoFix):
            self._no_fix(result, frame.frame_index, arrival_s, prior)
        else:
            self._fix(result, frame.frame_index, arrival_s, prior, diags)

    def _odometry(self, t_s: float, index: int) -> None:
        """The navigator's visual-odometry result for the frame just pushed, if it paired it."""
        height = getattr(self.nav, "last_odometry", None)
        if height is None:
            return
        odometer = getattr(self.nav, "odometer", None)
        record = ch.odometry_record(t_s, index, height, getattr(self.nav, "last_motion", None),
                                    getattr(odometer, "last_failure", ""))
        self.rec.write_json(ch.VISION_ODOMETRY, record, t_s)

    def _prior_fields(self, prior: LocalizerPrior | None) -> dict[str, Any]:
        if prior is None:
            return {"prior_north_m": None, "prior_east_m": None, "prior_eph_m": None,
                    "prior_yaw_rad": None, "relocalise": None}
        return {"prior_north_m": prior.north_m, "prior_east_m": prior.east_m,
                "prior_eph_m": horizontal_sigma_m(prior.covariance_ne),
                "prior_yaw_rad": prior.yaw_rad, "relocalise": prior.relocalise}

    @staticmethod
    def _quality(q: Any) -> dict[str, Any]:
        return {"inliers": q.inliers, "matches": q.matches, "inlier_ratio": q.inlier_ratio,
                "reprojection_rms_px": q.reprojection_rms_px, "valid_overlap": q.valid_overlap,
                "matcher": q.matcher, "attempt": q.attempt,
                "residual_correlation": q.residual_correlation}

    def _no_fix(self, nf: NoFix, index: int, arrival_s: float, prior: LocalizerPrior | None,
                reason: str | None = None) -> None:
        self.counts["no_fixes"] += 1
        if nf.t_s < 0.0:
            return
        record = {"t_s": nf.t_s, "frame_index": index, "arrival_t_s": arrival_s,
                  "reason": reason or str(nf.reason.value), "detail": nf.detail, "loop": self.loop,
                  **self._quality(nf.quality), **self._prior_fields(prior)}
        self.rec.write_json(ch.VISION_NO_FIX, record, nf.t_s, arrival_s)

    def _fix(self, fix: VisionFix, index: int, arrival_s: float, prior: LocalizerPrior,
             diags: tuple[UpdateDiagnostics, ...]) -> None:
        self.counts["fixes"] += 1
        vision = next((d for d in diags if d.source == "vision"), None)
        if vision is not None:
            self.counts["fused" if vision.fused else "rejected"] += 1
        lat, lon, _ = self.nav.ltp.geodetic_from_ned(fix.north_m, fix.east_m)
        alt = self.ground_m + prior.height_agl_m
        self.rec.write_proto(ch.VISION_FIX, ch.location_fix(
            fix.t_s, "vision", float(lat), float(lon), alt, fix.covariance[:2, :2],
            prior.sigma_height_m ** 2), fix.t_s, arrival_s)
        record = {"t_s": fix.t_s, "frame_index": index, "arrival_t_s": arrival_s,
                  "north_m": fix.north_m, "east_m": fix.east_m, "yaw_rad": fix.yaw_rad,
                  "covariance": np.asarray(fix.covariance).ravel().tolist(), "eph_m": fix.eph_m,
                  "fused": None if vision is None else vision.fused,
                  "rejected": None if vision is None else vision.rejected,
                  "test_ratio": None if vision is None else vision.test_ratio, "loop": self.loop,
                  **self._quality(fix.quality), **self._prior_fields(prior)}
        self.rec.write_json(ch.VISION_FIX_INFO, record, fix.t_s, arrival_s)

    def _diagnostics(self, diags: tuple[UpdateDiagnostics, ...]) -> None:
        for d in diags:
            self.rec.write_json(ch.DIAGNOSTICS, {
                "t_s": d.t_s, "source": d.source, "observation": d.observation,
                "observation_variance": d.observation_variance, "innovation": d.innovation,
                "innovation_variance": d.innovation_variance, "test_ratio": d.test_ratio,
                "rejected": d.rejected, "fused": d.fused}, d.t_s)

    def after_event(self, t_newest_s: float) -> None:
        """Record diagnostics, and the solutions when ``t_newest_s`` (newest sample) starts a bin."""
        self._diagnostics(self.nav.diagnostics())
        for key, nav, fix_topic, sol_topic in (("nav", self.nav, ch.NAV_FIX, ch.NAV_SOLUTION),
                                               ("dr", self.dr, ch.DR_FIX, ch.DR_SOLUTION)):
            if nav is None or not nav.initialised or t_newest_s < self.next_solution_s[key]:
                continue
            sol = nav.solution
            assert sol is not None
            self.next_solution_s[key] = (math.floor(sol.t_s * SOLUTION_RATE_HZ + 1e-9) + 1) \
                / SOLUTION_RATE_HZ
            self.counts["solutions"] += key == "nav"
            self.rec.write_proto(fix_topic, ch.location_fix(
                sol.t_s, "fbnav" if key == "nav" else "dead_reckoning", sol.lat_deg, sol.lon_deg,
                sol.alt_amsl_m, sol.covariance_ne, self.var_up), sol.t_s)
            self.rec.write_json(sol_topic, ch.solution_record(sol), sol.t_s)


def write_metadata(rec: ch.McapRecorder, inputs: Any, config: FbnavConfig,
                    notes: list[str], loc: RecordingLocalizer | None, geo_map: GeoMap | None,
                    map_spec: str | None, ltp: LocalTangentPlane, ground_m: float,
                    camera: CameraModel | None) -> None:
    """The metadata records (``docs/mcap.md``): nothing run-specific, so outputs stay equal."""
    rec.add_metadata("fbnav", {"version": package_versions()["fbnav"], "mode": config.replay.mode,
                               "config_toml": config_to_toml(config), "notes": "; ".join(notes),
                               "localizer": loc.name if loc is not None else "none",
                               "navigator": "smoother" if config.smoother.enabled else "ekf"})
    rec.add_metadata("config", {k: str(v) for k, v in _flat(config_to_mapping(config)).items()})
    rec.add_metadata("versions", package_versions())
    rec.add_metadata("inputs", {"telemetry": str(inputs.telemetry),
                                "frames": str(inputs.frames or ""),
                                "frame_times": str(inputs.frame_times or ""),
                                "camera": str(inputs.camera or ""),
                                "map": map_spec or (geo_map.source if geo_map is not None else ""),
                                "map_source": geo_map.source if geo_map is not None else "",
                                "video_offset_s": repr(inputs.video_offset_s)})
    rec.add_metadata("frame", {"origin_lat_deg": repr(ltp.lat0_deg),
                               "origin_lon_deg": repr(ltp.lon0_deg), "origin_h_m": repr(ltp.h0_m),
                               "ground_elevation_amsl_m": repr(ground_m)})
    if camera is not None:
        rec.add_metadata("camera", {"toml": camera.to_toml()})
