"""Deterministic offline replay: a log (+ video) through the :class:`~fusion.navigator.Navigator`
into an MCAP recording (channel list: :mod:`logs.mcap_io`).

Inputs are only what a real flight has: the telemetry log (a tlog or a DataFlash .bin, through
:func:`logs.flight_log.read_flight_log`), the camera frames with their capture times
(:mod:`logs.video`), the camera model and the map. A scenario folder is read through
:meth:`ReplayInputs.scenario`, which takes ``telemetry.tlog``, ``video.mp4``, ``frames.csv`` and
``camera.toml`` — never ``truth.csv`` or ``scenario.json``. An MCAP recorded earlier by a replay
is read through :meth:`ReplayInputs.recording` (its input channels and metadata only,
:mod:`logs.mcap_input`); its frames are passed through without re-encoding.

Frames: each frame is JPEG-encoded once for ``/camera/image`` and the localiser sees the decoded
JPEG's luma, so what is recorded is what was localised and a recording replays to identical
messages (:meth:`logs.replay_run.ReplayRun.record_frame`).

Navigator: the EKF :class:`~fusion.navigator.Navigator`, or with ``config.smoother.enabled`` the
GTSAM :class:`~fusion.smoother.FixedLagSmootherNavigator` (same step surface; its prediction is
the search prior). Either gets the same visual odometer (:func:`vision.odometry.make_odometer`,
``config.vision.odometry``) in closed loop, and its paired frames are recorded on
``/vision/odometry``. The dead-reckoning twin is always the EKF without vision.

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
``/timing`` (wall-clock values, and the CPU time per stage :data:`STAGES` also returned in
:attr:`ReplayResult.stage_s`). Memory is flat: frames are streamed one at a time and nothing per
sample is kept; the telemetry is held as columns (:class:`~logs.flight_log.SampleColumns`) and
its samples are rebuilt one block at a time as the event merge reaches them.
"""

from __future__ import annotations

__all__ = ["GPS_VERTICAL_FACTOR", "JPEG_QUALITY", "MIN_HEIGHT_AGL_M", "NO_GPS_PRIOR",
           "SOLUTION_RATE_HZ", "STAGES", "ReplayInputs", "ReplayResult", "make_localizer", "replay"]

import gc
import heapq
import math
import platform
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from fusion.config import FbnavConfig
from fusion.errors import InputError, MissingStreamError
from fusion.geodesy import LocalTangentPlane
from fusion.localizer import Localizer
from fusion.navigator import Navigator
from fusion.types import (
    CameraFrame,
)
from logs import mcap_io as ch
from logs.flight_log import ATTITUDE, GPS_RAW_INT, VFR_HUD, CompactLog, compact_log, read_flight_log
from logs.mcap_input import McapFrameSource, is_mcap, read_recorded_log, read_recorded_setup
from logs.replay_localize import (
    MIN_HEIGHT_AGL_M,
    NO_GPS_PRIOR,
    LogPrior,
    RecordingLocalizer,
    make_localizer,
)
from logs.replay_run import (
    GPS_VERTICAL_FACTOR,
    JPEG_QUALITY,
    SOLUTION_RATE_HZ,
    STAGES,
    ReplayRun,
    peak_rss_mb,
    write_metadata,
)
from logs.video import FrameReport, UnreadableFrame, open_frame_source
from vision.camera import CameraModel, load_camera
from vision.maps import GeoMap, load_map
from vision.odometry import make_odometer

if TYPE_CHECKING:  # gtsam (~40 MB resident) is imported only when the smoother is built
    from fusion.smoother import FixedLagSmootherNavigator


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

    @classmethod
    def recording(cls, mcap: str | Path, map_spec: str | None = None,
                  camera: str | Path | None = None) -> ReplayInputs:
        """An MCAP recorded by ``fbnav replay``: its input channels (:mod:`logs.mcap_input`).

        The map defaults to the recording's ``inputs.map`` metadata, the camera to its ``camera``
        metadata; frame times are already on the autopilot clock. A recording made without
        frames (no ``camera`` metadata) replays without frames.
        """
        p = Path(mcap)
        if not is_mcap(p):
            raise InputError(f"{p}: not an MCAP recording")
        has_frames = "camera" in ch.read_metadata(p) or camera is not None
        return cls(p, map_spec, p if has_frames else None, None,
                   Path(camera) if camera else None, 0.0)

    @property
    def is_recording(self) -> bool:
        """True when the telemetry is an fbnav MCAP recording."""
        return is_mcap(self.telemetry)


@dataclass(frozen=True, slots=True)
class ReplayResult:
    """What a replay did (picklable). Counts are deterministic; ``wall_s``/speed/RSS are not.

    ``speed_x_realtime`` is log duration / wall time of the whole call (log reading, map and
    localiser set-up included); ``peak_rss_mb`` is the process's peak so far (``getrusage``);
    ``cpu_s`` the CPU time of the call and ``stage_s`` its split by stage (:data:`STAGES`, CPU
    seconds, summing to ``cpu_s``).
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
    stage_s: Mapping[str, float] = field(default_factory=dict)
    cpu_s: float = math.nan

    def summary(self) -> str:
        lines = [f"replay ({self.mode}) of {self.duration_s:.1f} s in {self.wall_s:.1f} s "
                 f"({self.speed_x_realtime:.1f}x real time, CPU {self.cpu_s:.1f} s, "
                 f"peak RSS {self.peak_rss_mb:.0f} MB)",
                 f"  frames {self.frames_used}: {self.vision_fixes} fixes ({self.fused} fused, "
                 f"{self.rejected} rejected), {self.no_fixes} no-fix; {self.solutions} solutions",
                 f"  written to {self.out}"]
        lines += [f"  note: {n}" for n in self.notes]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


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


def _read_log(inputs: ReplayInputs) -> CompactLog:
    """The telemetry of a tlog, a DataFlash log or an fbnav recording, with the needed streams,
    held as columns (:class:`~logs.flight_log.SampleColumns`: the same samples in a fraction of
    the memory). The reader's sample objects are freed here, and for a long log
    (:data:`FULL_COLLECTION_MIN_SAMPLES`) a full collection then empties the interpreter's free
    lists, whose cached tuples would otherwise keep the parser's memory arenas (~25 MB after an
    hour's tlog) from going back to the system; a short log's hold little, and the collection
    (~25-50 ms, mostly walking the loaded modules' objects) is not worth it."""
    if not inputs.is_recording:
        log = read_flight_log(inputs.telemetry, require=(ATTITUDE, VFR_HUD, GPS_RAW_INT))
    else:
        log = read_recorded_log(inputs.telemetry)
        for stream, topic in ((log.attitude, ch.ATTITUDE), (log.air_data, ch.AIR_DATA),
                              (log.gps, ch.GPS)):
            if not stream:
                raise MissingStreamError(f"{inputs.telemetry}: recording has no {topic} messages")
    compact = compact_log(log)
    del log
    if len(compact.attitude) + len(compact.air_data) + len(compact.gps) \
            >= FULL_COLLECTION_MIN_SAMPLES:
        gc.collect()
    return compact


FULL_COLLECTION_MIN_SAMPLES = 20_000
"""Telemetry samples from which reading a log ends with a full collection (:func:`_read_log`):
about 11 minutes of 20 Hz attitude + 10 Hz air data."""


def _open_frames(inputs: ReplayInputs, camera: CameraModel) -> Any:
    size = (camera.width, camera.height)
    if inputs.frames is not None and is_mcap(inputs.frames):
        return McapFrameSource(inputs.frames, size)
    assert inputs.frames is not None
    return open_frame_source(inputs.frames, inputs.frame_times, inputs.video_offset_s, size)


def _timed(frames: Iterator[Any], stage_s: dict[str, float]) -> Iterator[Any]:
    """``frames`` with the CPU time spent producing each (decoding) added to ``video_decode``."""
    while True:
        started = time.process_time()
        try:
            frame = next(frames)
        except StopIteration:
            stage_s["video_decode"] += time.process_time() - started
            return
        stage_s["video_decode"] += time.process_time() - started
        yield frame


def replay(inputs: ReplayInputs, config: FbnavConfig, out: str | Path, *,
           geo_map: GeoMap | None = None, localizer: Localizer | None = None,
           progress: bool = False, flush_interval_s: float = 1.0) -> ReplayResult:
    """Replay ``inputs`` with ``config`` into the MCAP ``out`` (see the module docstring).

    ``geo_map`` (an already loaded map) replaces ``inputs.map_spec``; ``localizer`` replaces the
    one ``config.vision.matcher`` names (e.g. a test double). ``config.smoother.enabled`` runs the
    GTSAM fixed-lag smoother (:class:`~fusion.smoother.FixedLagSmootherNavigator`) in place of the
    EKF navigator (its prediction is then the search prior). Raises a one-line InputError for
    unusable inputs; a log without the streams a replay needs raises MissingStreamError.
    """
    started, cpu_started = time.perf_counter(), time.process_time()
    log = _read_log(inputs)
    log_read_s = time.process_time() - cpu_started
    gps_first = next((g for g in log.gps
                      if g.has_3d_fix and g.t_s < config.replay.gps_denied_from_s), None)
    if gps_first is None:
        raise MissingStreamError(f"{inputs.telemetry}: no valid 3D GPS fix before GPS denial to "
                                 "initialise the navigator from")
    recorded = read_recorded_setup(inputs.telemetry) if inputs.is_recording else None
    map_spec = inputs.map_spec or (recorded.map_spec if recorded is not None else None) or None
    if geo_map is None and map_spec is not None:
        geo_map = load_map(map_spec)
    notes: list[str] = []
    camera = source = None
    if inputs.frames is not None:
        if geo_map is None:
            raise InputError(f"{inputs.frames}: frames need a map (--map) to localise against")
        if inputs.camera is not None:
            camera = load_camera(inputs.camera)
        elif recorded is not None and recorded.camera is not None:
            camera = recorded.camera
        else:
            raise InputError(f"{inputs.frames}: frames need a camera model (camera.toml / --camera)")
        source = _open_frames(inputs, camera)
    else:
        notes.append("no video: dead reckoning and GPS only")
    if geo_map is not None:
        ltp, ground_m = geo_map.ltp, geo_map.ground_elevation_amsl_m
    else:
        ltp, ground_m = LocalTangentPlane(gps_first.lat_deg, gps_first.lon_deg, 0.0), 0.0
        notes.append("no map: navigation frame anchored at the first GPS fix")
    loc = None
    if source is not None:
        assert geo_map is not None and camera is not None
        loc = RecordingLocalizer(localizer or make_localizer(config, geo_map, camera))
    open_loop = config.replay.mode == "open-loop"
    nav: Navigator | FixedLagSmootherNavigator
    odometer = None
    if config.vision.odometry != "off" and loc is not None and not open_loop:
        assert camera is not None
        odometer = make_odometer(config, camera)
    if config.smoother.enabled:
        from fusion.smoother import FixedLagSmootherNavigator

        nav = FixedLagSmootherNavigator(config, ltp, ground_m, None if open_loop else loc,
                                        odometer=odometer)
        notes.append(f"navigator: GTSAM fixed-lag smoother (lag {config.smoother.lag_s:g} s)")
    else:
        nav = Navigator(config, ltp, None if open_loop else loc, ground_m, odometer=odometer)
    if odometer is not None:
        notes.append(f"visual odometry: frame-to-frame displacements fused "
                     f"(vision.odometry = {config.vision.odometry})")
    dr = Navigator(config, ltp, None, ground_m) if (loc is not None and not open_loop) else None
    log_prior = LogPrior(ltp, config, ground_m) if (open_loop and loc is not None) else None

    t0, t1 = log.attitude[0].t_s, max(log.attitude[-1].t_s, log.air_data[-1].t_s, log.gps[-1].t_s)
    out_path = Path(out)
    if out_path.exists() and inputs.is_recording and out_path.resolve() == inputs.telemetry.resolve():
        raise InputError(f"{out_path}: the output must differ from the recording being replayed")
    if out_path.parent and not out_path.parent.exists():
        out_path.parent.mkdir(parents=True, exist_ok=True)
    with ch.fbnav_recorder(out_path, flush_interval_s=flush_interval_s) as rec:
        write_metadata(rec, inputs, config, notes, loc, geo_map, map_spec, ltp, ground_m, camera)
        utc = log.report.utc_minus_boot_s
        if utc is not None:  # boot time -> UTC (the log's SYSTEM_TIME / GPS time), for exports
            rec.add_metadata("time", {"unix_minus_boot_s": repr(float(utc)), "source": "log"})
        run = ReplayRun(rec, config, nav, dr, loc, log_prior, ground_m)
        run.stage_s["log_reading"] = log_read_s
        run.stage_s["setup"] = time.process_time() - cpu_started - log_read_s
        frames = None
        if source is not None:
            frames = _timed(source.frames(config.replay.frame_rate_hz, include_unreadable=True),
                            run.stage_s)
        encoded = getattr(source, "encoded", None)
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
                run.frame(sample, arrival, encoded(sample) if encoded is not None and
                          isinstance(sample, CameraFrame) else None)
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
        rss = peak_rss_mb()
        stage_s = dict(run.stage_s)
        stage_s["localiser"] = loc.time_s if loc is not None else 0.0
        cpu = time.process_time() - cpu_started
        stage_s["telemetry"] = max(cpu - sum(v for k, v in stage_s.items() if k != "telemetry"),
                                   0.0)
        rec.write_json(ch.TIMING, {"kind": "run", "t_s": t1, "wall_s": wall,
                                   "speed_x_realtime": speed, "peak_rss_mb": rss,
                                   "host": platform.node(), "cpu_s": cpu,
                                   **{f"{k}_s": v for k, v in stage_s.items()}}, t1)
    c = run.counts
    warnings = list(log.report.warnings) + (list(source.report.warnings) if source else [])
    return ReplayResult(
        out_path, config.replay.mode, duration, wall, speed, rss,
        {k: c[k] for k in ("attitude", "air_data", "gps", "gps_ignored", "before_boot")},
        c["frames"],
        c["fixes"], c["no_fixes"], c["fused"], c["rejected"], c["solutions"],
        source.report if source is not None else None, tuple(warnings), tuple(notes),
        stage_s, cpu)


def _check_first_frame(frame: Any, source: Any) -> None:
    """A first frame of the wrong size means the camera model does not fit the video: say so."""
    if (isinstance(frame, UnreadableFrame) and frame.detail.startswith("size")
            and source.report.delivered == 0):
        raise InputError(f"{source.source}: frame {frame.frame_index} has {frame.detail}; "
                         "wrong camera.toml for this video?")
