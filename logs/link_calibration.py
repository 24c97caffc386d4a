"""Online camera calibration inside ``fbnav link --calibrate-online`` (issue 7).

While GPS is trusted (healthy, not flagged as spoofed) and the calibration is not ready, the link
hands every telemetry sample (attitude, air data, GPS) to :meth:`LinkCalibration.sample` and every
camera frame to :meth:`LinkCalibration.offer_frame`; at most one frame per ``1 / rate_hz``
seconds (frame time) is kept, and frames are dropped while the calibration thread is busy
(a bounded queue), so the link's main loop and frame worker never wait for it. The calibration
thread (:data:`THREAD_NAME`, its own thread; ``threaded=False`` runs the same steps inside
:meth:`LinkCalibration.poll`, for tests) feeds a
:class:`vision.calibration.online.OnlineCalibrator`: a frame is matched once telemetry up to
:data:`LOOKAHEAD_S` past its time has arrived (the pose must be interpolated, not
extrapolated, for any clock offset the solver may find), then ``update()`` re-solves.

Main thread, :meth:`LinkCalibration.poll` returns a :class:`CalibrationUpdate`: STATUSTEXT
events (progress after every solve, the moment it is ready, "GPS lost, calib not ready" once),
records for the ``/link/calibration`` MCAP channel, and — only while GPS is trusted — the
:class:`CalibrationReady` handover: the calibrated camera, its localiser (built in the
calibration thread with the link's own ``make_localizer``) and the frame-time shift.

Clocks: the link's frames are on the autopilot boot clock, ``t_s = t_camera − applied_offset_s``
(``--video-offset``; 0 for a camera device, whose latency guess plays that role). They are given
to the calibrator as they are — a camera clock with the known part of the offset removed — so its
estimate ``d`` (±1 s search, ``CalibrationConfig.max_offset_s``) is the *residual* offset: the
camera-minus-autopilot offset is ``applied_offset_s + d`` and after the handover the link adds
``frame_shift_s = −d`` to every frame time. Nothing here sends a position: calibration changes
what is sent only through the localiser used once it is ready.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from fusion.errors import InputError
from fusion.link_logic import LinkEvent, Severity, status_text
from fusion.localizer import Localizer
from fusion.types import AirDataSample, AttitudeSample, CameraFrame, GpsSample

CALIBRATION_TOPIC = "/link/calibration"
CALIBRATION_SCHEMA: dict[str, Any] = {
    "title": "fbnav.LinkCalibration", "type": "object",
    "properties": {k: {"type": v} for k, v in {
        "t_s": "number", "kind": "string", "status": "string", "ready": "boolean",
        "frames_offered": "integer", "frames_seen": "integer", "frames_matched": "integer",
        "frames_dropped": "integer", "frames_used": "integer", "tilt_deg": "number",
        "tilt_sigma_deg": "number", "yaw_deg": "number", "yaw_sigma_deg": "number",
        "roll_deg": "number", "roll_sigma_deg": "number", "offset_s": "number",
        "offset_sigma_s": "number", "frame_shift_s": "number"}.items()}}
THREAD_NAME = "fbnav-calibration"
THREAD_NICE = 10
"""The calibration thread runs this much nicer than the link (SIFT and the solver; the link must
not wait for them)."""
LOOKAHEAD_S = 1.5
"""A frame is matched once telemetry this far past its time has arrived (s): the
solver's offset search spans ±1 s (``CalibrationConfig.max_offset_s``)."""
MAX_PENDING = 4
"""Frames waiting for the calibration thread; more are dropped (the thread is busy)."""


class Calibrator(Protocol):
    """What :class:`vision.calibration.online.OnlineCalibrator` offers the link."""

    frames_seen: int
    frames_matched: int

    @property
    def ready(self) -> bool: ...
    @property
    def result(self) -> Any: ...
    def add_sample(self, sample: object) -> None: ...
    def add_frame(self, frame: CameraFrame) -> bool: ...
    def update(self, force: bool = False) -> Any: ...
    def status(self) -> str: ...


@dataclass(frozen=True, slots=True)
class CalibrationReady:
    """The handover: ``camera`` (a :class:`vision.camera.CameraModel`), its ``localizer``,
    ``video_offset_s`` (camera minus autopilot clock, s) and ``frame_shift_s`` (added to the
    link's frame times from now on, s)."""

    camera: Any
    localizer: Localizer
    video_offset_s: float
    frame_shift_s: float


@dataclass(frozen=True, slots=True)
class CalibrationUpdate:
    """What the main loop must do: announce ``events``, record ``records``, apply ``ready``."""

    events: tuple[LinkEvent, ...] = ()
    records: tuple[dict[str, Any], ...] = ()
    ready: CalibrationReady | None = None


@dataclass(slots=True)
class _Outbox:
    lines: list[tuple[str, Any]] = field(default_factory=list)  # ("progress", result) ...
    ready: CalibrationReady | None = None


def _estimates(result: Any) -> dict[str, float]:
    out: dict[str, float] = {"frames_used": int(getattr(result, "frames_used", 0))}
    for key, name in (("tilt", "tilt_correction_deg"), ("yaw", "yaw_correction_deg"),
                      ("roll", "roll_correction_deg"), ("offset", "video_offset_s")):
        try:
            e = result.estimate(name)
        except KeyError:
            continue
        unit = "s" if key == "offset" else "deg"
        out[f"{key}_{unit}"], out[f"{key}_sigma_{unit}"] = float(e.value), float(e.sigma)
    return out


class LinkCalibration:
    """The link's calibration hook (module docstring).

    ``make_calibrator()`` builds a fresh calibrator (at start and after an autopilot reboot);
    ``make_localizer(camera)`` the localiser for the calibrated camera; ``rate_hz`` the most
    frames per second (frame time) given to the calibrator; ``applied_offset_s`` the clock offset
    the frame source already subtracts (``--video-offset``).
    """

    def __init__(self, make_calibrator: Callable[[], Calibrator],
                 make_localizer: Callable[[Any], Localizer], *, rate_hz: float = 1.0,
                 applied_offset_s: float = 0.0, threaded: bool = True) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise InputError(f"--calibration-rate {rate_hz} Hz must be positive")
        if not math.isfinite(applied_offset_s):
            raise InputError(f"video offset {applied_offset_s} s must be finite")
        self._make_calibrator, self._make_localizer = make_calibrator, make_localizer
        self.period_s, self.applied_offset_s, self.threaded = 1.0 / rate_hz, applied_offset_s, threaded
        self._lock = threading.Lock()
        self._frames: queue.Queue[CameraFrame] = queue.Queue(MAX_PENDING)
        self._wake, self._stop = threading.Event(), threading.Event()
        self._thread: threading.Thread | None = None
        self.calibrator: Calibrator = make_calibrator()
        self._samples: list[object] = []
        self._newest_sample_s = -math.inf
        self._out = _Outbox()
        self._gps_ok = False
        self._last_frame_s = -math.inf
        self.done = False  # the handover happened: nothing more is fed
        self.failed = False  # an exception ended the calibration (nominal camera kept)
        self._pending: CameraFrame | None = None
        self._reset_wanted = False
        self._lost_said = self._started_said = self._fed = False
        self.frames_offered = self.frames_dropped = 0

    # -- main thread ------------------------------------------------------------------------------
    def sample(self, item: object, gps_trusted: bool) -> None:
        """A decoded telemetry item; kept (for the calibrator) only while GPS is trusted."""
        if not isinstance(item, AttitudeSample | AirDataSample | GpsSample):
            return
        self._gps_ok = gps_trusted
        if self.done or self.failed or not gps_trusted:
            return
        with self._lock:
            self._samples.append(item)
            self._newest_sample_s = max(self._newest_sample_s, item.t_s)
        self._fed = True
        self._wake.set()

    def reset(self) -> None:
        """The autopilot rebooted (its clock restarted): start over unless already handed over."""
        if self.done or not self._fed:
            return
        self._reset_wanted, self._fed = True, False
        with self._lock:
            self._samples.clear()
            self._newest_sample_s = -math.inf
        self._last_frame_s = -math.inf
        self._wake.set()

    def poll(self, t_s: float, gps_trusted: bool) -> CalibrationUpdate:
        """What to announce / record / apply now (``t_s`` autopilot time)."""
        self._gps_ok = gps_trusted
        if not self.threaded:
            self._step()
        with self._lock:
            lines, self._out.lines = self._out.lines, []
            ready = self._out.ready
            if ready is not None and gps_trusted:
                self._out.ready = None
            else:
                ready = None
        events: list[LinkEvent] = []
        records: list[dict[str, Any]] = []
        if not self._started_said and gps_trusted and not self.done:
            self._started_said = True
            events.append(LinkEvent(t_s, "calibration_start", status_text(
                "calibrating camera online (GPS healthy)"), Severity.INFO))
        for kind, (status, result) in lines:
            records.append(self._record(t_s, kind, status, result))
            if kind == "error":
                events.append(LinkEvent(t_s, "calibration_failed", status_text(
                    "calibration failed: nominal camera"), Severity.WARNING))
            if kind == "progress" and result is not None:
                est = _estimates(result)
                events.append(LinkEvent(t_s, "calibration_progress", status_text(
                    f"calib {est['frames_used']} fr: tilt {est.get('tilt_deg', math.nan):+.2f} "
                    f"dt {est.get('offset_s', math.nan):+.3f} s"), Severity.INFO))
        if ready is not None:
            self.done = True
            result = self.calibrator.result
            est = _estimates(result)
            records.append(self._record(t_s, "ready", self.calibrator.status(), result,
                                        frame_shift_s=ready.frame_shift_s))
            events += [
                LinkEvent(t_s, "calibration_ready", status_text(
                    "calibration ready, using calibrated camera"), Severity.NOTICE),
                LinkEvent(t_s, "calibration_mount", status_text(
                    f"tilt {est.get('tilt_deg', 0.0):+.2f}+-{est.get('tilt_sigma_deg', 0.0):.2f} "
                    f"yaw {est.get('yaw_deg', 0.0):+.2f}+-{est.get('yaw_sigma_deg', 0.0):.2f} deg"),
                    Severity.NOTICE),
                LinkEvent(t_s, "calibration_offset", status_text(
                    f"frame offset {ready.video_offset_s:+.3f}+-{est.get('offset_sigma_s', 0.0):.3f} s"),
                    Severity.NOTICE)]
        elif (not gps_trusted and self._started_said and not self.done and not self.failed
              and not self._lost_said):
            self._lost_said = True
            records.append(self._record(t_s, "gps_lost", self.calibrator.status(),
                                        self.calibrator.result))
            events.append(LinkEvent(t_s, "calibration_not_ready", status_text(
                "GPS lost, calib not ready: nominal camera"), Severity.WARNING))
        return CalibrationUpdate(tuple(events), tuple(records), ready)

    def _record(self, t_s: float, kind: str, status: str, result: Any, **extra: float) -> dict[str, Any]:
        c = self.calibrator
        rec: dict[str, Any] = {"t_s": t_s, "kind": kind, "status": status, "ready": bool(c.ready),
                               "frames_offered": self.frames_offered, "frames_seen": c.frames_seen,
                               "frames_matched": c.frames_matched,
                               "frames_dropped": self.frames_dropped}
        if result is not None:
            rec.update({k: v for k, v in _estimates(result).items() if math.isfinite(v)})
        return {**rec, **extra}

    # -- frame worker -----------------------------------------------------------------------------
    def offer_frame(self, frame: CameraFrame) -> bool:
        """A frame on the autopilot clock; True if it was taken (GPS trusted, due, room)."""
        if (self.done or self.failed or not self._gps_ok
                or frame.t_s - self._last_frame_s < self.period_s - 1e-6):
            return False
        try:
            self._frames.put_nowait(frame)
        except queue.Full:
            self.frames_dropped += 1
            return False
        self._last_frame_s = frame.t_s
        self.frames_offered += 1
        self._wake.set()
        return True

    # -- calibration thread -----------------------------------------------------------------------
    def start(self) -> None:
        if self.threaded and self._thread is None:
            self._thread = threading.Thread(target=self._run, name=THREAD_NAME, daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def _run(self) -> None:
        with contextlib.suppress(AttributeError, OSError):  # Linux: per-thread nice; best effort
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, min(os.getpriority(os.PRIO_PROCESS, tid) + THREAD_NICE, 19))
        while not self._stop.is_set() and not self.done and not self.failed:
            self._wake.wait(0.2)
            self._wake.clear()
            self._step()

    def _step(self) -> None:
        """:meth:`_feed`; an exception (a bad frame, a localiser that cannot be built) ends the
        calibration with the nominal camera kept, announced once."""
        if self.failed:
            return
        try:
            self._feed()
        except Exception as exc:  # noqa: BLE001 - the calibration must never stop the link
            with self._lock:
                self.failed = True
                self._out.lines.append(("error", (f"{type(exc).__name__}: {exc}", None)))

    def _feed(self) -> None:
        """Feed buffered samples, match every frame whose telemetry has arrived, re-solve."""
        if self._reset_wanted:
            self._reset_wanted, self._pending = False, None
            self.calibrator = self._make_calibrator()
            while not self._frames.empty():
                self._frames.get_nowait()
        while not self.done and self._out.ready is None:
            with self._lock:
                samples, self._samples = self._samples, []
                newest = self._newest_sample_s
            for s in samples:
                self.calibrator.add_sample(s)
            if self._pending is None:
                try:
                    self._pending = self._frames.get_nowait()
                except queue.Empty:
                    return
            if self._pending.t_s + LOOKAHEAD_S > newest:
                return  # its telemetry has not arrived yet
            frame, self._pending = self._pending, None
            self.calibrator.add_frame(frame)
            result = self.calibrator.update()
            if result is None:
                continue
            ready = self._handover() if self.calibrator.ready else None
            with self._lock:
                self._out.lines.append(("progress", (self.calibrator.status(), result)))
                self._out.ready = ready

    def _handover(self) -> CalibrationReady:
        result = self.calibrator.result
        residual = float(result.video_offset_s)
        return CalibrationReady(result.camera, self._make_localizer(result.camera),
                                self.applied_offset_s + residual, -residual)


def write_calibration_record(mcap: Any, record: dict[str, Any]) -> None:
    """One ``/link/calibration`` record into an :class:`logs.mcap_io.McapRecorder`."""
    mcap.write_json(CALIBRATION_TOPIC, record, max(float(record["t_s"]), 0.0),
                    schema_name="fbnav.LinkCalibration", schema=CALIBRATION_SCHEMA)


def wait_for_telemetry(latest: Callable[[], Any], due_s: float, stop: threading.Event,
                       max_wait_s: float = 2.0) -> None:
    """Wait (at most ``max_wait_s`` wall seconds) until ``latest()`` (a sample or ``None``) has
    reached autopilot time ``due_s``: a frame moved ahead by the calibrated offset is not
    localised before the navigator has telemetry at its time."""
    for _ in range(int(max_wait_s / 0.01)):
        s = latest()
        if stop.is_set() or (s is not None and s.t_s >= due_s):
            return
        stop.wait(0.01)


def online_calibration(config: Any, geo_map: Any, camera: Any, *, rate_hz: float = 1.0,
                       applied_offset_s: float = 0.0) -> LinkCalibration:
    """The production hook: an :class:`~vision.calibration.online.OnlineCalibrator` matching
    frames against ``geo_map`` with the nominal ``camera``, and the link's ``make_localizer``."""
    from logs.replay_localize import make_localizer
    from vision.calibration.correspondences import CorrespondenceExtractor
    from vision.calibration.estimate import CalibrationConfig
    from vision.calibration.online import OnlineCalibrator

    def calibrator() -> Calibrator:
        return OnlineCalibrator(camera, geo_map.ltp, geo_map.ground_elevation_amsl_m,
                                extractor=CorrespondenceExtractor(geo_map, camera),
                                config=CalibrationConfig.from_config(config), gps=config.gps)

    return LinkCalibration(calibrator, lambda cam: make_localizer(config, geo_map, cam),
                           rate_hz=rate_hz, applied_offset_s=applied_offset_s)
