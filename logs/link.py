"""The autopilot link runner: telemetry + camera -> Navigator -> covariance-gated MAVLink output.

:class:`Link` drives a :class:`fusion.navigator.Navigator` (with its GPS-free shadow) sample by
sample on the autopilot's boot time (:mod:`logs.mavlink_link`), localises camera frames in a worker
thread (:mod:`logs.link_frames`), decides with :mod:`fusion.link_logic`, sends the profile's
messages (:mod:`logs.link_output`) and records when asked (:mod:`logs.link_record`):

- ``ardupilot-gps``: GPS_INPUT (second GPS) at ``max(rate_hz, 5)`` Hz while the gate is active;
  ``fix_type 0`` once when it closes, then nothing.
- ``ardupilot-extnav``: ODOMETRY at ``rate_hz`` whenever the estimate is usable, and
  ``MAV_CMD_SET_EKF_SOURCE_SET`` 2 when the gate opens, 1 when it closes (retried every second,
  three times, until COMMAND_ACK). That command is the only one fbnav ever sends.
- ``px4``: ODOMETRY at ``max(rate_hz, 10)`` Hz while the gate is active; one message with
  ``quality -1`` when it closes.

Every profile: outputs are propagated from the navigator's newest sample to the send time with the
covariance inflated (:func:`fusion.link_logic.propagate`); frames are fused at their capture time;
incoming commands are ignored; nothing else that changes the flight is sent (besides the profile's
messages, fbnav sends only its own 1 Hz HEARTBEAT and STATUSTEXT announcements). Nothing is sent
from a navigator whose newest sample is more than :data:`MAX_PROPAGATION_S` old (autopilot silent).

``calibration`` (:mod:`logs.link_calibration`, ``--calibrate-online``): fed while GPS is trusted;
once ready the link switches to the calibrated camera's localiser, odometer and frame-time shift.

Visual odometry (``camera`` given and ``vision.odometry`` not ``off``): the navigator pairs
consecutive frames exactly as in ``fbnav replay`` (:class:`vision.odometry.FrameOdometer`;
``gaps``: only frames without a fused fix) and fuses the displacements, so the estimate drifts
less between fixes; recorded on ``/vision/odometry``.

Threads: the main loop owns the navigator; the frame worker takes a frame from the camera, reads
the search prior under the navigator lock, localises outside it and hands the result back; the
main loop fuses it (:class:`logs.link_frames.PrecomputedLocalizer` answers the navigator's
localiser call). The worker first waits (at most :data:`TELEMETRY_WAIT_S`) for an attitude at
or after the frame's time, so prior, fix and odometry use the attitude at the frame time. The
navigator's odometer runs in the main loop, inside that fusion (the worker never touches it): it
sees the frames in the worker's order, which is capture order, and costs the main loop about what
replay's navigator stage costs per paired frame (tracking and pose solve, ~10 ms at 320×240; a
grey conversion for a frame it only keeps). Each result carries the camera setup
(localiser, frame-time shift, odometry camera, generation) the worker used for it; the first
result of a new generation (the online calibration's handover) rebuilds the odometer for its
camera, so no pair spans two calibrations.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from fusion.config import FbnavConfig
from fusion.errors import FbnavError, InputError
from fusion.geodesy import LocalTangentPlane
from fusion.link_logic import (
    GateState,
    GpsTimeReference,
    LinkDecision,
    LinkEvent,
    LinkSupervisor,
    SendableEstimate,
    Severity,
    SpoofDetector,
    SpoofSettings,
    assess_gps,
    gps_innovation,
    ground_velocity_variance,
    prior_covering_shadow,
    propagate,
    status_text,
)
from fusion.localizer import Localizer
from fusion.models import SOURCE_ODOMETRY, gps_horizontal_sigma_m
from fusion.navigator import Navigator
from fusion.types import (
    AirDataSample,
    AttitudeSample,
    CameraFrame,
    GlobalPositionSample,
    GpsSample,
    NavSolution,
    NoFix,
    VisionFix,
)
from logs import mavlink_link as ml
from logs.link_calibration import wait_for_telemetry, write_calibration_record
from logs.link_frames import MAX_FRAME_AGE_S, FrameFeeder, PrecomputedLocalizer
from logs.link_output import OdometryPose, ProfileEncoder
from vision.odometry import make_odometer

__all__ = ["MAX_FRAME_AGE_S", "FrameFeeder", "Link", "LinkCounts"]

MAX_PROPAGATION_S = 1.0
"""Longest extrapolation beyond the navigator's newest sample that may still be sent (s)."""
SILENT_AFTER_S = 1.5
"""The autopilot is silent after this long without any of its messages (s, its time base)."""
CAMERA_SILENT_S = 2.0
LINK_HISTORY_S = 5.0
"""Navigator state history: frames may be fused up to this long after capture."""
FRESH_S = 2.0
GPS_FLOOR_S = 30.0
"""For this long after its last trusted GPS fix the main estimate is not reported better than
that fix's accuracy (:func:`fusion.link_logic.propagate`, ``floor_sigma_m``)."""
DECISION_PERIOD_S = 0.05
"""Decisions run at least this often (and at twice the send rate, and on every GPS fix change)."""
TELEMETRY_WAIT_S = 0.25
"""The frame worker waits up to this long (autopilot time) for an ATTITUDE at or after a frame's
capture time before localising it, so the prior and then the navigator's fusion and odometry use
the attitude interpolated at the frame time, as in replay (whose telemetry is read ahead by the
processing latency), not the sample before it, whichever of frame and message came first."""
SOURCE_SET_RETRY_S = 1.0
SOURCE_SET_TRIES = 3
_VISION_SOURCES = ("vision", "vision_reset")
_FIX_SOURCES = (*_VISION_SOURCES, "gps", "gps_reset")


# --------------------------------------------------------------------------------------------------
# The link
# --------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class LinkCounts:
    """What the link did (mutable counters; :meth:`Link.report` returns a copy)."""

    samples: int = 0
    rejected_samples: int = 0
    frames: int = 0
    fixes: int = 0
    frames_late: int = 0
    localizer_errors: int = 0
    frames_without_attitude: int = 0
    outputs: int = 0
    statustexts: int = 0
    odometry_fused: int = 0
    """Visual-odometry displacements fused by the main filter."""
    odometry_rejected: int = 0
    """Visual-odometry displacements its gate rejected."""
    events: list[LinkEvent] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class FrameSetup:
    """What a frame is processed with: the ``localizer``, the ``frame_shift_s`` added to its time,
    the ``camera`` of the visual odometry (``None``: no odometry) and the setup's ``generation``
    (incremented by the calibration's handover). Replaced as a whole, so the frame worker reads
    one consistent setup per frame."""

    localizer: Localizer | None
    frame_shift_s: float = 0.0
    camera: Any = None
    generation: int = 0


class Link:
    """The runner (module docstring). ``ltp``/``ground_elevation_amsl_m`` are the map's frame;
    ``camera`` (a :class:`vision.camera.CameraModel`, the frames' camera) turns on the visual
    odometry that ``config.vision.odometry`` asks for (``None``: none)."""

    def __init__(self, config: FbnavConfig, connection: ml.MavlinkConnection, ltp: LocalTangentPlane,
                 ground_elevation_amsl_m: float, *, localizer: Localizer | None = None,
                 frames: FrameFeeder | None = None, clock: ml.Clock | None = None,
                 sysid: int | None = None, compid: int | None = None, recorder: Any = None,
                 spoof: SpoofSettings | None = None, calibration: Any = None,
                 on_event: Callable[[LinkEvent], None] | None = None, camera: Any = None) -> None:
        self.cfg, self.profile = config, config.link.profile
        self.conn, self.ltp, self.ground_m = connection, ltp, float(ground_elevation_amsl_m)
        self.decoder = ml.TelemetryDecoder(sysid, compid)
        self.clock = clock or ml.ScaledClock(1.0)
        self.boot = ml.BootClock()
        odometry_camera = camera if config.vision.odometry != "off" else None
        self._setup = FrameSetup(localizer, 0.0, odometry_camera)
        self._odometry_generation = 0
        self.frames, self.on_event = frames, on_event
        self.recorder: Any = None
        if recorder is not None:
            from logs.link_record import LinkRecorder

            self.recorder = LinkRecorder(recorder, config)
        self._spoof_settings = spoof
        self.calibration = calibration
        self.counts = LinkCounts()
        self._lock = threading.Lock()
        self._results: queue.Queue[tuple[CameraFrame, VisionFix | NoFix, FrameSetup]] = queue.Queue()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._last_frame_boot_s = -math.inf
        rate = config.link.rate_hz
        self.encoder = ProfileEncoder(config, ltp, self.ground_m)
        self.rate_hz = {"ardupilot-gps": max(rate, 5.0), "px4": max(rate, 10.0)}.get(self.profile, rate)
        self._decision_period_s = min(DECISION_PERIOD_S, 0.5 / self.rate_hz)
        self._restart()

    # -- state -----------------------------------------------------------------------------------
    @property
    def localizer(self) -> Localizer | None:
        """The localiser frames are localised with now (the calibrated one after the handover)."""
        return self._setup.localizer

    @property
    def frame_shift_s(self) -> float:
        """Added to every frame's capture time (the calibrated clock offset after the handover)."""
        return self._setup.frame_shift_s

    def _restart(self) -> None:
        """Fresh navigator and decisions (start, or the autopilot rebooted)."""
        setup = self._setup
        self._pre = PrecomputedLocalizer(setup.localizer.name if setup.localizer else "none")
        odometer = make_odometer(self.cfg, setup.camera) if setup.camera is not None else None
        with self._lock:
            self.nav = Navigator(self.cfg, self.ltp, self._pre if setup.localizer else None,
                                 self.ground_m, odometer=odometer, shadow=True,
                                 history_s=LINK_HISTORY_S)
            self._odometry_generation = setup.generation
        self.supervisor = LinkSupervisor(self.cfg)
        self.spoof = SpoofDetector(self._spoof_settings)
        self.decision: LinkDecision | None = None
        self.latest_gps: GpsSample | None = None
        self.gps_arrival_s = -math.inf
        self.latest_gpi: GlobalPositionSample | None = None
        self.latest_air: AirDataSample | None = None
        self.latest_att: AttitudeSample | None = None
        self.origin: ml.GlobalOrigin | None = None
        self.time_ref: GpsTimeReference | None = None
        self.t_fix_main = self.t_fix_shadow = -math.inf
        self._gap_end_s = self._last_input_s = -math.inf
        self._gps_floor = (0.0, -math.inf)
        self._last_msg_local = -math.inf
        self._silent = self._camera_silent = False
        self._sending = False
        self._next_send_s = -math.inf
        self._next_heartbeat_local = self._next_record_s = self._next_decision_s = -math.inf
        self._gps_changed = False
        self._source: str | None = None
        self.reset_counter = 0
        self._source_set, self._set_wanted, self._set_tries, self._set_next_s = 1, 1, 0, math.inf
        self._no_origin_said = self._waiting_said = False
        if self.calibration is not None:
            self.calibration.reset()

    def boot_now(self) -> float | None:
        """The autopilot's boot time now (s), ``None`` before its first boot-timed message."""
        return self.boot.now(self.clock.now())

    def report(self) -> tuple[LinkCounts, ml.LinkStats]:
        c = self.counts
        copy = replace(c, events=list(c.events))
        return copy, self.decoder.stats(self.conn)

    # -- running ---------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Poll until ``stop`` is set or ``duration_s`` (local clock seconds) passed; cleans up."""
        stop = stop or threading.Event()
        end = math.inf if duration_s is None else self.clock.now() + duration_s
        self.start_worker()
        try:
            while not stop.is_set() and self.clock.now() < end:
                self.poll()
                self.conn.wait(0.01 / self.clock.scale)
        finally:
            self.close()

    def start_worker(self) -> None:
        if self.frames is not None and self.localizer is not None and self._worker is None:
            self._worker = threading.Thread(target=self._work, name="fbnav-frames", daemon=True)
            self._worker.start()
        if self.calibration is not None:
            self.calibration.start()

    def close(self) -> None:
        """Stop the workers, close an open output (no-fix / quality -1) and the recorder."""
        self._stop.set()
        if self.calibration is not None:
            self.calibration.close()
        if self._worker is not None:
            self._worker.join(timeout=5.0)
            self._worker = None
        t = self.boot.now(self.clock.now())
        if self._sending and t is not None:
            self._send_stop(t)
        if self.recorder is not None:
            self.recorder.finish()

    def poll(self) -> None:
        """One iteration: receive, fuse finished frames, decide, send (decided at the time after
        the fusion: the time it took, a few milliseconds with the odometry, is not sent stale)."""
        local = self.clock.now()
        for msg in self.conn.receive():
            self._handle(msg, local)
        if not self._results.empty():
            self._drain_frames()
            local = self.clock.now()
        t = self.boot.now(local)
        if self.calibration is not None and t is not None:
            self._calibration_step(t)
        streaming = self._sending or self.profile == "ardupilot-extnav"
        if t is not None and (t >= self._next_decision_s or self._gps_changed
                              or (streaming and t >= self._next_send_s)):
            self._next_decision_s = t + self._decision_period_s
            self._gps_changed = False
            self._decide_and_send(t, local)
        if local >= self._next_heartbeat_local:
            self._next_heartbeat_local = local + 1.0
            self.conn.send(ml.heartbeat_message(self.conn.out))

    # -- inputs ----------------------------------------------------------------------------------
    def _handle(self, msg: Any, local: float) -> None:
        items = self.decoder.decode(msg)
        if self.decoder.locked and (msg.get_srcSystem(), msg.get_srcComponent()) == (
                self.decoder.sysid, self.decoder.compid):
            self._last_msg_local = local
            if self.conn.source_system != self.decoder.sysid:
                self.conn.source_system = self.decoder.sysid or 1
        for item in items:
            if isinstance(item, ml.Reboot):
                self._announce(LinkEvent(item.t_s, "reboot", status_text("autopilot rebooted, restarting"),
                                         Severity.WARNING))
                if self._sending:
                    self._send_stop(item.t_s)
                self.boot.reset()
                self._restart()
                self._last_msg_local = local
            elif isinstance(item, AttitudeSample | AirDataSample):
                self._input_gap(item.t_s)
                if isinstance(item, AttitudeSample):
                    self.boot.observe(item.t_s, local)
                    self.latest_att = item
                else:
                    self.latest_air = item
                self._push(item)
            elif isinstance(item, GpsSample):
                self._gps(item, local)
            elif isinstance(item, GlobalPositionSample):
                self.boot.observe(item.t_s, local)
                self.latest_gpi = item
            elif isinstance(item, ml.SystemTime):
                self.boot.observe(item.t_s, local)
                if item.unix_s is not None and self._gps_trusted(item.t_s):
                    self.time_ref = GpsTimeReference(item.unix_s, item.t_s)
                    if self.recorder is not None:
                        self.recorder.time_reference(self.time_ref, "SYSTEM_TIME while GPS was trusted")
            elif isinstance(item, ml.GlobalOrigin):
                if self.origin is not None and self.origin != item:
                    self.reset_counter += 1
                self.origin = item
            elif (isinstance(item, ml.CommandAck) and item.result == ml.mavlink.MAV_RESULT_ACCEPTED
                  and item.command == ml.mavlink.MAV_CMD_SET_EKF_SOURCE_SET):
                self._source_set, self._set_next_s = self._set_wanted, math.inf
            if self.recorder is not None:
                self.recorder.sample(item, gps_used=not self.spoof.flagged)
            if self.calibration is not None and isinstance(item, AttitudeSample | AirDataSample | GpsSample):
                self.calibration.sample(item, self._gps_trusted(item.t_s))

    def _input_gap(self, t_s: float) -> None:
        """After a gap in the navigator's inputs it dead-reckoned on held inputs: trust nothing
        (no output, no spoofing test) until a fix taken after the gap is fused."""
        last, self._last_input_s = self._last_input_s, max(self._last_input_s, t_s)
        if self.nav.initialised and t_s - last > MAX_PROPAGATION_S:
            self._gap_end_s = t_s
            self._announce(LinkEvent(t_s, "telemetry_gap", status_text(
                f"telemetry gap {t_s - last:.1f} s, need a fix"), Severity.WARNING))

    def _gps_trusted(self, t_s: float) -> bool:
        health = assess_gps(self.latest_gps, self.gps_arrival_s, t_s, self.cfg.gps)
        return health.healthy and not self.spoof.flagged

    def _gps(self, sample: GpsSample, local: float) -> None:
        arrival = self.boot.now(local)
        self.gps_arrival_s = arrival if arrival is not None else sample.t_s
        self._gps_changed = self._gps_changed or (self.latest_gps is None
                                                  or sample.has_3d_fix != self.latest_gps.has_3d_fix)
        self.latest_gps = sample
        shadow = self.nav.shadow_solution
        g = self.cfg.gps
        if (shadow is not None and sample.has_3d_fix and sample.fix_type >= g.min_fix_type
                and gps_horizontal_sigma_m(sample, g) <= g.max_h_acc_m
                and self.t_fix_shadow >= self._gap_end_s):
            try:
                _, event = self.spoof.update(gps_innovation(sample, shadow, self.ltp, g))
            except InputError:
                event = None
            if event is not None:
                self._announce(event)
        if not self.spoof.flagged and self._push(sample) and self._gps_trusted(sample.t_s):
            self._gps_floor = (gps_horizontal_sigma_m(sample, g), sample.t_s)

    def _push(self, sample: AttitudeSample | AirDataSample | GpsSample | CameraFrame) -> bool:
        with self._lock:
            try:
                self.nav.push(sample)
            except FbnavError:
                self.counts.rejected_samples += 1
                return False
            diagnostics = self.nav.diagnostics()
        self.counts.samples += 1
        for d in diagnostics:
            if d.source == SOURCE_ODOMETRY:
                if d.fused:
                    self.counts.odometry_fused += 1
                else:
                    self.counts.odometry_rejected += 1
            elif d.fused and d.source in _FIX_SOURCES:
                self.t_fix_main = max(self.t_fix_main, d.t_s)
                if d.source.endswith("_reset") and self._sending:
                    self.reset_counter += 1
        return True

    # -- frames (worker thread and its hand-back) --------------------------------------------------
    def _work(self) -> None:
        assert self.frames is not None and self.localizer is not None
        while not self._stop.is_set():
            frame = self.frames.next_frame(self._stop)
            if frame is None:
                continue
            setup = self._setup  # one consistent setup for this frame (the handover replaces it)
            # telemetry up to the frame's time first (TELEMETRY_WAIT_S); longer when a calibrated
            # offset moved the frame ahead
            wait_s = 2.0 if setup.frame_shift_s > 0.0 else TELEMETRY_WAIT_S / self.clock.scale
            wait_for_telemetry(lambda: self.latest_att, frame.t_s + setup.frame_shift_s, self._stop,
                               wait_s)
            self._frame_in(frame, setup)

    def _frame_in(self, frame: CameraFrame, setup: FrameSetup | None = None) -> None:
        """One camera frame (autopilot clock, before the calibrated shift): localise, hand back
        (``setup``: the one the frame is processed with, default the current one)."""
        setup = setup or self._setup
        localizer = setup.localizer
        assert localizer is not None
        self._last_frame_boot_s = frame.t_s
        self.counts.frames += 1
        if self.calibration is not None:
            self.calibration.offer_frame(frame)
        if setup.frame_shift_s != 0.0:
            frame = CameraFrame(frame.t_s + setup.frame_shift_s, frame.image, frame.frame_index)
        att = self.latest_att
        if att is None or frame.t_s - att.t_s > MAX_PROPAGATION_S:
            self.counts.frames_without_attitude += 1  # the autopilot is silent: no pose prior
            return
        with self._lock:
            try:
                prior = self.nav.search_prior(frame.t_s) if self.nav.initialised else None
                if prior is not None:
                    prior = prior_covering_shadow(prior, self.nav.solution, self.nav.shadow_solution)
            except FbnavError:
                prior = None
        if prior is None:
            return
        try:
            result = localizer.locate(frame, prior)
        except Exception:  # noqa: BLE001 - a crashing localiser must not stop the link
            self.counts.localizer_errors += 1
            return
        self._results.put((frame, result, setup))

    def _drain_frames(self) -> None:
        """Fuse the worker's results in its order (capture order): fix, then odometry."""
        while True:
            try:
                frame, result, setup = self._results.get_nowait()
            except queue.Empty:
                return
            if setup.generation != self._odometry_generation:
                self._new_odometer(setup)
            self._pre.set(frame, result)
            if not self._push(frame):
                self.counts.frames_late += 1
                continue
            if self.recorder is not None:
                self._record_odometry(frame)
            shadow = self.nav.shadow_solution
            lu = shadow.last_update if shadow is not None else None
            if isinstance(result, VisionFix):
                self.counts.fixes += 1
                if lu is not None and lu.fused and lu.source in _VISION_SOURCES:
                    self.t_fix_shadow = max(self.t_fix_shadow, lu.t_s)

    def _new_odometer(self, setup: FrameSetup) -> None:
        """A frame of a new camera setup: a fresh odometer for its camera (no pair across it)."""
        odometer = make_odometer(self.cfg, setup.camera) if setup.camera is not None else None
        with self._lock:
            self.nav.odometer = odometer
            self._odometry_generation = setup.generation

    def _record_odometry(self, frame: CameraFrame) -> None:
        """``/vision/odometry`` for the frame just fused, if the odometer paired it (as replay)."""
        nav = self.nav
        if nav.last_odometry is None or frame.t_s < 0.0:
            return
        failure = nav.odometer.last_failure if nav.odometer is not None else ""
        self.recorder.odometry(frame.t_s, frame.frame_index, nav.last_odometry, nav.last_motion,
                               failure)

    # -- decisions and outputs -------------------------------------------------------------------
    def _estimate(self, sol: NavSolution | None, t_s: float, shadow: bool) -> SendableEstimate | None:
        if sol is None:
            return None
        fs = self.nav.filter_state
        if shadow or fs is None:
            wind_var = self.cfg.filter.initial_wind_sigma_mps ** 2  # shadow P is not exposed
        else:
            wind_var = float(np.linalg.eigvalsh(fs.covariance[2:4, 2:4]).max())
        airspeed = math.hypot(sol.vel_n_mps - sol.wind_n_mps, sol.vel_e_mps - sol.wind_e_mps)
        vvar = ground_velocity_variance(wind_var, airspeed, self.cfg.sensors)
        sigma, t_gps = self._gps_floor
        floor = sigma if not shadow and t_s - t_gps <= GPS_FLOOR_S else 0.0
        return propagate(sol, t_s, vvar, self.t_fix_shadow if shadow else self.t_fix_main, floor)

    def _decide_and_send(self, t: float, local: float) -> None:
        silent = local - self._last_msg_local > SILENT_AFTER_S
        if silent != self._silent:
            self._silent = silent
            kind, text = ("autopilot_silent", "autopilot silent") if silent else ("autopilot_back",
                                                                               "autopilot back")
            self._announce(LinkEvent(t, kind, status_text(text), Severity.WARNING))
        self._camera_check(t)
        sol = self.nav.solution
        if sol is None:
            if not self._waiting_said:
                self._waiting_said = True
                self._announce(LinkEvent(t, "waiting", status_text("waiting for a GPS fix to start"),
                                         Severity.INFO))
            return
        fresh = not silent and t - sol.t_s <= MAX_PROPAGATION_S
        needs_origin = self.profile != "ardupilot-gps"
        if needs_origin and self.origin is None and not self._no_origin_said:
            self._no_origin_said = True
            self._announce(LinkEvent(t, "no_origin", status_text("waiting for GPS_GLOBAL_ORIGIN"),
                                     Severity.WARNING))
        usable = not (needs_origin and self.origin is None)
        main = self._estimate(sol, t, False) if usable else None
        shadow = self._estimate(self.nav.shadow_solution, t, True) if usable and self.spoof.flagged else None
        health = assess_gps(self.latest_gps, self.gps_arrival_s, t, self.cfg.gps)
        if fresh and (self.t_fix_shadow if self.spoof.flagged else self.t_fix_main) < self._gap_end_s:
            fresh, why = False, "telemetry gap, no fix since"
        else:
            why = "no telemetry"
        d = self.decision = self.supervisor.decide(t, health, self.spoof.flagged, fresh, main, shadow, why)
        if self.recorder is not None and t >= self._next_record_s:
            self._next_record_s = t + 0.1
            self.recorder.solution(sol)
        for event in d.events:
            self._announce(event)
        estimate = shadow if d.source == "shadow" else main
        if d.sending and self._source is not None and d.source != self._source:
            self.reset_counter += 1
        if self.profile == "ardupilot-extnav":
            self._extnav(t, d, estimate, fresh)
            return
        if d.sending and estimate is not None:
            if not self._sending:
                self._sending, self._next_send_s = True, t
                self.reset_counter += 1
            if t >= self._next_send_s:
                self._send_position(t, estimate, d.source)
        elif self._sending:
            self._send_stop(t)
        self._source = d.source if d.sending else None

    def _extnav(self, t: float, d: LinkDecision, estimate: SendableEstimate | None, fresh: bool) -> None:
        wanted = 2 if d.state is GateState.ACTIVE else 1
        if wanted != self._set_wanted:
            self._set_wanted, self._set_tries, self._set_next_s = wanted, 0, t
        if wanted != self._source_set and t >= self._set_next_s and self._set_tries < SOURCE_SET_TRIES:
            self._set_tries += 1
            self._set_next_s = t + SOURCE_SET_RETRY_S
            self.conn.send(ml.set_source_set_message(self.conn.out, self.decoder.sysid or 1,
                                                     self.decoder.compid or 1, wanted))
            self._record_output(t, "source_set", {"source_set": wanted})
        if (fresh and estimate is not None and estimate.propagated_s <= MAX_PROPAGATION_S
                and estimate.eph_m <= self.cfg.filter.lost_eph_m and t >= self._next_send_s):
            self._send_position(t, estimate, d.source)
        self._sending = False  # ODOMETRY streams; there is no "stop" message in this profile

    def _schedule(self, t: float) -> None:
        """Next send time on a fixed grid: a late send is caught up, a stall over 1 s is not."""
        period = 1.0 / self.rate_hz
        self._next_send_s = self._next_send_s + period if t - self._next_send_s < 1.0 else t + period

    def _altitude(self, t: float) -> tuple[float | None, float | None]:
        """(AMSL altitude, down velocity) from the autopilot's own estimate, if fresh."""
        gpi, air = self.latest_gpi, self.latest_air
        if gpi is not None and t - gpi.t_s <= FRESH_S:
            return gpi.alt_amsl_m, gpi.vel_d_mps
        if air is not None and t - air.t_s <= FRESH_S:
            return air.alt_amsl_m, None
        return None, None

    def _send_position(self, t: float, est: SendableEstimate, source: str) -> None:
        self._schedule(t)
        alt, vd = self._altitude(t)
        enc, mav = self.encoder, self.conn.out
        if self.profile == "ardupilot-gps":
            msg = enc.gps_input(mav, t, est, alt, vd, self.time_ref)
        else:
            o, att = self.origin, self.latest_att
            if o is None or att is None:
                return
            sol = self.nav.shadow_solution if source == "shadow" else self.nav.solution
            fs = self.nav.filter_state
            bias_var = float(fs.covariance[4, 4]) if fs is not None and source == "main" else \
                math.radians(self.cfg.filter.initial_heading_bias_sigma_deg) ** 2
            pose = OdometryPose(att, sol.heading_bias_rad if sol is not None else 0.0, bias_var, o)
            msg = enc.odometry(mav, t, est, alt, vd, pose, self.reset_counter)
        self.conn.send(msg)
        self.counts.outputs += 1
        lat, lon = enc.geodetic(est, alt)
        self._record_output(t, "position", {"source": source, "eph_m": est.eph_m, "lat_deg": lat,
                                            "lon_deg": lon, "north_m": est.north_m,
                                            "east_m": est.east_m, "propagated_s": est.propagated_s})

    def _send_stop(self, t: float) -> None:
        """What the profile sends once when it stops feeding the autopilot."""
        self._sending = False
        msg = self.encoder.stop(self.conn.out, t, self.time_ref, self.origin is not None,
                                self.reset_counter)
        if msg is not None:
            self.conn.send(msg)
        self._record_output(t, "stop", {})

    def _camera_check(self, t: float) -> None:
        if self.frames is None or not math.isfinite(self._last_frame_boot_s):
            return
        silent = t - self._last_frame_boot_s > CAMERA_SILENT_S
        if silent != self._camera_silent:
            self._camera_silent = silent
            text = "camera silent" if silent else "camera back"
            self._announce(LinkEvent(t, "camera_silent" if silent else "camera_back", status_text(text),
                                     Severity.WARNING if silent else Severity.INFO))

    def _calibration_step(self, t: float) -> None:
        """Announce / record the calibration's news; switch to the calibrated camera when ready."""
        update = self.calibration.poll(t, self._gps_trusted(t))
        if update.ready is not None:
            old = self._setup
            camera = update.ready.camera if old.camera is not None else None  # odometry stays off
            self._setup = FrameSetup(update.ready.localizer, update.ready.frame_shift_s, camera,
                                     old.generation + 1)
        for record in update.records:
            if self.recorder is not None:
                write_calibration_record(self.recorder.rec, record)
        for event in update.events:
            self._announce(event)

    def _announce(self, event: LinkEvent) -> None:
        self.counts.events.append(event)
        self.conn.send(ml.statustext_message(self.conn.out, int(event.severity), event.text))
        self.counts.statustexts += 1
        if self.recorder is not None:
            self.recorder.event(event)
        if self.on_event is not None:
            self.on_event(event)

    def _record_output(self, t: float, kind: str, record: dict[str, Any]) -> None:
        if self.recorder is not None:
            self.recorder.output(t, kind, record)
