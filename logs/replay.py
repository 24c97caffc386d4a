"""Deterministic offline replay: a log (+ video) through the :class:`~fusion.navigator.Navigator`
into an MCAP recording (channel list: :mod:`logs.mcap_io`).

Inputs are only what a real flight has: the telemetry log (:func:`logs.tlog_reader.read_tlog`),
the camera frames with their capture times (:mod:`logs.video`), the camera model and the map. A
scenario folder is read through :meth:`ReplayInputs.scenario`, which takes ``telemetry.tlog``,
``video.mp4``, ``frames.csv`` and ``camera.toml`` — never ``truth.csv`` or ``scenario.json``.

Time: every sample is on the autopilot's boot time (s). All samples are merged **by time** (never
by index) into one stream ordered by *arrival*: a telemetry sample arrives at its own time, a
frame captured at ``t`` arrives at ``t + config.replay.processing_latency_s`` (the modelled
processing latency), so the navigator fuses its fix at the capture time ``t`` through its state
history while newer samples have already been processed. Ties are broken by stream (attitude, air
data, GPS, frame) and then by order in the stream, so the order is fully deterministic.

Modes (``config.replay.mode``):

- ``closed-loop`` — the navigator calls the localiser itself with its own prediction as the
  search prior and fuses the fixes (the real thing).
- ``open-loop`` — the paper's open-loop test: the localiser's prior at each frame is the log's own
  GPS position (linear interpolation between the valid GPS fixes bracketing the capture time, or
  extrapolation with the GPS velocity for at most ``gps.stale_after_s``), with the AHRS attitude
  interpolated to the capture time and the baro height; fixes are recorded, **not fused**. Frames
  without a usable GPS prior get a no-fix record with reason ``no_gps_prior``. The navigator runs
  on GPS and dead reckoning only.

``config.replay.gps_denied_from_s`` (boot time, s): GPS samples at or after it are recorded (with
``used = false``) but not given to the navigator. Without frames, the replay is dead reckoning and
GPS only and says so (``ReplayResult.notes``). In closed loop with frames a second navigator
without vision (same GPS denial) records the pure dead-reckoning solution for comparison.

Determinism: the same inputs and config give identical messages on every channel except
``/timing`` (wall-clock values). Memory is flat: frames are streamed one at a time and nothing
per sample is kept (the telemetry samples themselves are held by the log reader).
"""

from __future__ import annotations

import heapq
import math
import platform
import resource
import time
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from fusion.config import FbnavConfig, config_to_mapping, config_to_toml
from fusion.errors import ConfigError, InputError, MissingStreamError
from fusion.geodesy import LocalTangentPlane
from fusion.localizer import Localizer, LocalizerPrior
from fusion.models import gps_horizontal_sigma_m
from fusion.navigator import Navigator
from fusion.rotations import wrap_pi
from fusion.types import (
    AirDataSample,
    AttitudeSample,
    CameraFrame,
    GpsSample,
    NoFix,
    NoFixReason,
    UpdateDiagnostics,
    VisionFix,
    horizontal_sigma_m,
)
from logs import mcap_io as ch
from logs.tlog_reader import ATTITUDE, GPS_RAW_INT, VFR_HUD, read_tlog
from logs.video import FrameReport, UnreadableFrame, open_frame_source
from vision.camera import CameraModel, load_camera
from vision.maps import GeoMap, load_map

SOLUTION_RATE_HZ = 10.0
"""Navigation solutions are recorded at most this often (first sample of each 0.1 s bin)."""
JPEG_QUALITY = 80
MIN_HEIGHT_AGL_M = 2.0
"""Below this camera height the localiser is not called (no fix: degenerate geometry)."""
NO_GPS_PRIOR = "no_gps_prior"
GPS_VERTICAL_FACTOR = 1.5
"""GPS LocationFix vertical sigma = this × the horizontal sigma (GPS_RAW_INT has no VDOP in m)."""


@dataclass(frozen=True, slots=True)
class ReplayInputs:
    """Files a replay reads. ``frames`` is a video file or an image folder (optional)."""

    telemetry: Path
    map_spec: str | None = None
    frames: Path | None = None
    frame_times: Path | None = None
    camera: Path | None = None
    video_offset_s: float = 0.0

    @classmethod
    def scenario(cls, folder: str | Path, map_spec: str | None,
                 video_offset_s: float = 0.0) -> ReplayInputs:
        """A simulator scenario folder: telemetry.tlog, video.mp4 + frames.csv, camera.toml.

        The video is optional (dead reckoning and GPS only without it); truth.csv and
        scenario.json are never read.
        """
        d = Path(folder)
        if not (d / "telemetry.tlog").is_file():
            raise InputError(f"{d}: not a scenario folder (no telemetry.tlog)")
        video = d / "video.mp4"
        has_video = video.is_file()
        return cls(d / "telemetry.tlog", map_spec, video if has_video else None,
                   d / "frames.csv" if has_video else None,
                   d / "camera.toml" if (d / "camera.toml").is_file() else None, video_offset_s)


@dataclass(frozen=True, slots=True)
class ReplayResult:
    """What a replay did (picklable). Counts are deterministic; ``wall_s``/speed/RSS are not.

    ``speed_x_realtime`` is log duration / wall time of the whole call (log reading, map and
    localiser set-up included); ``peak_rss_mb`` is the process's peak so far (``getrusage``).
    """

    out: Path
    mode: str
    duration_s: float
    wall_s: float
    speed_x_realtime: float
    peak_rss_mb: float
    samples: Mapping[str, int]
    frames_used: int
    vision_fixes: int
    no_fixes: int
    fused: int
    rejected: int
    solutions: int
    frame_report: FrameReport | None
    warnings: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    def summary(self) -> str:
        lines = [f"replay ({self.mode}) of {self.duration_s:.1f} s in {self.wall_s:.1f} s "
                 f"({self.speed_x_realtime:.1f}x real time, peak RSS {self.peak_rss_mb:.0f} MB)",
                 f"  frames {self.frames_used}: {self.vision_fixes} fixes ({self.fused} fused, "
                 f"{self.rejected} rejected), {self.no_fixes} no-fix; {self.solutions} solutions",
                 f"  written to {self.out}"]
        lines += [f"  note: {n}" for n in self.notes]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


class _RecordingLocalizer:
    """Wraps a localiser: remembers the last prior/result, refuses priors too low to localise."""

    def __init__(self, inner: Localizer) -> None:
        self.inner = inner
        self.name = inner.name
        self.last: tuple[LocalizerPrior, VisionFix | NoFix] | None = None

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        if not prior.height_agl_m >= MIN_HEIGHT_AGL_M:
            result: VisionFix | NoFix = NoFix(
                frame.t_s, NoFixReason.DEGENERATE_GEOMETRY,
                f"camera {prior.height_agl_m:.1f} m above the ground: too low to localise")
        else:
            result = self.inner.locate(frame, prior)
        self.last = (prior, result)
        return result


def make_localizer(config: FbnavConfig, geo_map: GeoMap, camera: CameraModel) -> Localizer:
    """The localiser ``config.vision.matcher`` names (seeded with ``config.seed``)."""
    if config.vision.matcher == "paper":
        from vision.localize.paper import PaperLocalizer

        return PaperLocalizer(geo_map, camera, config.vision)
    from vision.localize.robust import RobustLocalizer

    return RobustLocalizer(geo_map, camera, config.vision, config.sensors, seed=config.seed)


# --------------------------------------------------------------------------------------------------
# Open-loop prior from the log's own GPS
# --------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class _LogPrior:
    """Recent valid GPS (NED), attitude and air data, to build open-loop priors."""

    ltp: LocalTangentPlane
    config: FbnavConfig
    ground_m: float
    gps: deque[tuple[float, float, float, float, float | None, float | None]] = field(
        default_factory=lambda: deque(maxlen=64))
    att: deque[AttitudeSample] = field(default_factory=lambda: deque(maxlen=256))
    air: deque[AirDataSample] = field(default_factory=lambda: deque(maxlen=256))

    def add_gps(self, g: GpsSample) -> None:
        sigma = gps_horizontal_sigma_m(g, self.config.gps)
        if g.fix_type < self.config.gps.min_fix_type or not g.has_3d_fix:
            return
        if sigma > self.config.gps.max_h_acc_m:
            return
        n, e, _ = self.ltp.ned_from_geodetic(g.lat_deg, g.lon_deg)
        self.gps.append((g.t_s, float(n), float(e), sigma, g.vel_n_mps, g.vel_e_mps))

    def position(self, t: float) -> tuple[float, float, float] | None:
        stale = self.config.gps.stale_after_s
        before = [g for g in self.gps if g[0] <= t]
        after = [g for g in self.gps if g[0] >= t]
        if before and after and after[0][0] - before[-1][0] <= 2.0 * stale:
            a, b = before[-1], after[0]
            w = 0.0 if b[0] == a[0] else (t - a[0]) / (b[0] - a[0])
            return a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]), max(a[3], b[3])
        if before and t - before[-1][0] <= stale:
            a = before[-1]
            dt = t - a[0]
            return a[1] + (a[4] or 0.0) * dt, a[2] + (a[5] or 0.0) * dt, a[3]
        return None

    def prior(self, t: float) -> LocalizerPrior | None:
        pos = self.position(t)
        before = [a for a in self.att if a.t_s <= t]
        after = [a for a in self.att if a.t_s >= t]
        airs = [a for a in self.air if a.t_s <= t] or list(self.air)[:1]
        if pos is None or not (before or after) or not airs:
            return None
        a = before[-1] if before else after[0]
        b = after[0] if after else a
        w = 0.0 if b.t_s == a.t_s else (t - a.t_s) / (b.t_s - a.t_s)
        s = self.config.sensors
        return LocalizerPrior(
            t_s=t, north_m=pos[0], east_m=pos[1], covariance_ne=np.eye(2) * pos[2] ** 2,
            roll_rad=a.roll_rad + w * (b.roll_rad - a.roll_rad),
            pitch_rad=a.pitch_rad + w * (b.pitch_rad - a.pitch_rad),
            yaw_rad=wrap_pi(a.yaw_rad + w * wrap_pi(b.yaw_rad - a.yaw_rad)),
            height_agl_m=airs[-1].alt_amsl_m - self.ground_m,
            sigma_roll_rad=math.radians(s.attitude_sigma_deg),
            sigma_pitch_rad=math.radians(s.attitude_sigma_deg),
            sigma_yaw_rad=math.radians(s.yaw_sigma_deg), sigma_height_m=s.height_sigma_m)


# --------------------------------------------------------------------------------------------------
# The replay
# --------------------------------------------------------------------------------------------------


def _events(log: Any, frames: Iterator[Any] | None, latency_s: float) -> Iterator[tuple[Any, ...]]:
    """``(arrival_s, stream, seq, sample)`` of every sample, merged by arrival time."""
    def stream(k: int, samples: Any, delay_s: float) -> Iterator[tuple[Any, ...]]:
        for i, s in enumerate(samples):
            yield s.t_s + delay_s, k, i, s

    streams = [stream(k, samples, 0.0)
               for k, samples in enumerate((log.attitude, log.air_data, log.gps))]
    if frames is not None:
        streams.append(stream(3, frames, latency_s))
    return heapq.merge(*streams)


def _versions() -> dict[str, str]:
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


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Run:
    """One replay's mutable state (counts, recorder, navigators); see :func:`replay`."""

    def __init__(self, rec: ch.McapRecorder, config: FbnavConfig, nav: Navigator,
                 dr: Navigator | None, loc: _RecordingLocalizer | None,
                 log_prior: _LogPrior | None, ground_m: float) -> None:
        self.rec, self.cfg, self.nav, self.dr, self.loc = rec, config, nav, dr, loc
        self.log_prior, self.ground_m = log_prior, ground_m
        self.next_solution_s = {"nav": -math.inf, "dr": -math.inf}
        self.counts = {"attitude": 0, "air_data": 0, "gps": 0, "gps_ignored": 0, "frames": 0,
                       "fixes": 0, "no_fixes": 0, "fused": 0, "rejected": 0, "solutions": 0,
                       "before_boot": 0}
        self.loop = config.replay.mode
        self.var_up = config.sensors.height_sigma_m ** 2

    def push(self, sample: Any) -> None:
        self.nav.push(sample)
        if self.dr is not None:
            self.dr.push(sample)
            self.dr.diagnostics()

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

    def frame(self, frame: CameraFrame | UnreadableFrame, arrival_s: float) -> None:
        self.counts["frames"] += 1
        if isinstance(frame, UnreadableFrame):
            self._no_fix(NoFix(frame.t_s, NoFixReason.UNREADABLE_FRAME, frame.detail),
                         frame.frame_index, arrival_s, None)
            return
        ok, jpeg = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if ok:
            self.rec.write_proto(ch.IMAGE, ch.compressed_image(frame.t_s, jpeg.tobytes()),
                                 frame.t_s, arrival_s)
        if self.loc is None:
            return
        self.loc.last = None
        diags: tuple[UpdateDiagnostics, ...] = ()
        if self.log_prior is None:  # closed loop: the navigator calls the localiser
            self.nav.push(frame)
            diags = self.nav.diagnostics()
            self._diagnostics(diags)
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
                "matcher": q.matcher}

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
                  "covariance": fix.covariance.ravel(), "eph_m": fix.eph_m,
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


def replay(inputs: ReplayInputs, config: FbnavConfig, out: str | Path, *,
           geo_map: GeoMap | None = None, localizer: Localizer | None = None,
           progress: bool = False, flush_interval_s: float = 1.0) -> ReplayResult:
    """Replay ``inputs`` with ``config`` into the MCAP ``out`` (see the module docstring).

    ``geo_map`` (an already loaded map) replaces ``inputs.map_spec``; ``localizer`` replaces the
    one ``config.vision.matcher`` names (e.g. a test double). Raises a one-line InputError for
    unusable inputs; a log without the streams a replay needs raises MissingStreamError.
    """
    if config.smoother.enabled:
        raise ConfigError("smoother.enabled: the fixed-lag smoother is not wired into replay yet")
    started = time.perf_counter()
    log = read_tlog(inputs.telemetry, require=(ATTITUDE, VFR_HUD, GPS_RAW_INT))
    gps_ok = [g for g in log.gps if g.has_3d_fix and g.t_s < config.replay.gps_denied_from_s]
    if not gps_ok:
        raise MissingStreamError(f"{inputs.telemetry}: no valid 3D GPS fix before GPS denial to "
                                 "initialise the navigator from")
    if geo_map is None and inputs.map_spec is not None:
        geo_map = load_map(inputs.map_spec)
    notes: list[str] = []
    camera = source = None
    if inputs.frames is not None:
        if geo_map is None:
            raise InputError(f"{inputs.frames}: frames need a map (--map) to localise against")
        if inputs.camera is None:
            raise InputError(f"{inputs.frames}: frames need a camera model (camera.toml / --camera)")
        camera = load_camera(inputs.camera)
        source = open_frame_source(inputs.frames, inputs.frame_times, inputs.video_offset_s,
                                   (camera.width, camera.height))
    else:
        notes.append("no video: dead reckoning and GPS only")
    if geo_map is not None:
        ltp, ground_m = geo_map.ltp, geo_map.ground_elevation_amsl_m
    else:
        ltp, ground_m = LocalTangentPlane(gps_ok[0].lat_deg, gps_ok[0].lon_deg, 0.0), 0.0
        notes.append("no map: navigation frame anchored at the first GPS fix")
    loc = None
    if source is not None:
        assert geo_map is not None and camera is not None
        loc = _RecordingLocalizer(localizer or make_localizer(config, geo_map, camera))
    open_loop = config.replay.mode == "open-loop"
    nav = Navigator(config, ltp, None if open_loop else loc, ground_m)
    dr = Navigator(config, ltp, None, ground_m) if (loc is not None and not open_loop) else None
    log_prior = _LogPrior(ltp, config, ground_m) if (open_loop and loc is not None) else None

    t0, t1 = log.attitude[0].t_s, max(log.attitude[-1].t_s, log.air_data[-1].t_s, log.gps[-1].t_s)
    out_path = Path(out)
    if out_path.parent and not out_path.parent.exists():
        out_path.parent.mkdir(parents=True, exist_ok=True)
    with ch.fbnav_recorder(out_path, flush_interval_s=flush_interval_s) as rec:
        rec.add_metadata("fbnav", {"version": _versions()["fbnav"], "mode": config.replay.mode,
                                   "config_toml": config_to_toml(config),
                                   "notes": "; ".join(notes),
                                   "localizer": loc.name if loc is not None else "none"})
        rec.add_metadata("config", {k: str(v) for k, v in _flat(config_to_mapping(config)).items()})
        rec.add_metadata("versions", _versions())
        rec.add_metadata("inputs", {"telemetry": str(inputs.telemetry),
                                    "frames": str(inputs.frames or ""),
                                    "frame_times": str(inputs.frame_times or ""),
                                    "camera": str(inputs.camera or ""),
                                    "map": inputs.map_spec or (geo_map.source if geo_map
                                                               is not None else ""),
                                    "map_source": geo_map.source if geo_map is not None else "",
                                    "video_offset_s": repr(inputs.video_offset_s)})
        rec.add_metadata("frame", {"origin_lat_deg": repr(ltp.lat0_deg),
                                   "origin_lon_deg": repr(ltp.lon0_deg),
                                   "origin_h_m": repr(ltp.h0_m),
                                   "ground_elevation_amsl_m": repr(ground_m)})
        run = _Run(rec, config, nav, dr, loc, log_prior, ground_m)
        frames = None
        if source is not None:
            frames = source.frames(config.replay.frame_rate_hz, include_unreadable=True)
        bar = tqdm(total=round(t1 - t0, 3), unit="s", desc="replay", disable=not progress,
                   dynamic_ncols=True, mininterval=0.5,
                   bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s of log "
                              "[{elapsed}<{remaining}, {rate_fmt} = log s per wall s]")
        last_t = t_newest = t0
        for arrival, stream, _seq, sample in _events(log, frames, config.replay.processing_latency_s):
            if sample.t_s < 0.0:  # placed before boot by a clock fit: no MCAP time for it
                run.counts["before_boot"] += 1
                continue
            if stream == 3:
                if sample.t_s > t1:
                    continue  # after the log ended: nothing to place it on
                _check_first_frame(sample, source)
                run.frame(sample, arrival)
            else:
                if stream < 2 or sample.t_s < config.replay.gps_denied_from_s:
                    t_newest = max(t_newest, sample.t_s)
                run.telemetry(stream, sample)
            run.after_event(t_newest)
            if arrival > last_t:
                now = min(arrival, t1)
                bar.update(max(0.0, min(round(now - last_t, 3), bar.total - bar.n)))
                last_t = now
        bar.close()
        wall = time.perf_counter() - started
        duration = t1 - t0
        speed = duration / wall if wall > 0 else math.inf
        rss = _peak_rss_mb()
        rec.write_json(ch.TIMING, {"kind": "run", "t_s": t1, "wall_s": wall,
                                   "speed_x_realtime": speed, "peak_rss_mb": rss,
                                   "host": platform.node()}, t1)
    c = run.counts
    warnings = list(log.report.warnings) + (list(source.report.warnings) if source else [])
    return ReplayResult(
        out_path, config.replay.mode, duration, wall, speed, rss,
        {k: c[k] for k in ("attitude", "air_data", "gps", "gps_ignored", "before_boot")},
        c["frames"],
        c["fixes"], c["no_fixes"], c["fused"], c["rejected"], c["solutions"],
        source.report if source is not None else None, tuple(warnings), tuple(notes))


def _check_first_frame(frame: Any, source: Any) -> None:
    """A first frame of the wrong size means the camera model does not fit the video: say so."""
    if (isinstance(frame, UnreadableFrame) and frame.detail.startswith("size")
            and source.report.delivered == 0):
        raise InputError(f"{source.source}: frame {frame.frame_index} has {frame.detail}; "
                         "wrong camera.toml for this video?")
