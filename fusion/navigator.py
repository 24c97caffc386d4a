"""The embedded step API: a :class:`Navigator` driven sample by sample (no I/O, no hidden clocks).

Feed it the foundation's samples in time order per stream — :class:`~fusion.types.AttitudeSample`,
:class:`~fusion.types.AirDataSample`, :class:`~fusion.types.GpsSample`,
:class:`~fusion.types.CameraFrame` — with :meth:`Navigator.step` (returns the current
:class:`~fusion.types.NavSolution`, ``None`` before initialisation) or :meth:`Navigator.push`
(the same without building a solution, for bulk replay; read :attr:`Navigator.solution` when
needed). Everything it knows comes from the samples' own timestamps, so the same samples always
give the same solutions.

Example (runnable; a straight flight north at 20 m/s, GPS at the start, then dead reckoning)::

    >>> from fusion.config import FbnavConfig
    >>> from fusion.geodesy import LocalTangentPlane
    >>> from fusion.navigator import Navigator
    >>> from fusion.types import AirDataSample, AttitudeSample, GpsSample
    >>> ltp = LocalTangentPlane(60.4047, 22.4659, 40.0)
    >>> nav = Navigator(FbnavConfig(), ltp, localizer=None, ground_elevation_amsl_m=40.0)
    >>> nav.step(AttitudeSample(0.0, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0))
    >>> nav.step(AirDataSample(0.0, airspeed_eas_mps=20.0, alt_amsl_m=140.0))
    >>> sol = nav.step(GpsSample(0.0, 60.4047, 22.4659, 140.0, fix_type=3, h_acc_m=2.0))
    >>> sol.mode.value, round(sol.north_m, 1)
    ('GPS', 0.0)
    >>> for k in range(1, 101):  # 10 s of attitude at 10 Hz, no more GPS
    ...     sol = nav.step(AttitudeSample(0.1 * k, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0))
    >>> sol.mode.value, 195.0 < sol.north_m < 215.0, sol.eph_m > 2.0
    ('DEAD_RECKONING', True, True)
    >>> [d.source for d in nav.diagnostics()]
    ['gps_init']

Frames: with a localiser, each frame's search prior is the filter's prediction at the frame's
capture time (closed loop); the fix is fused **at that time** (state history and re-propagation,
see :mod:`fusion.history`), and ``relocalise`` is set when ``eph_m > config.filter.lost_eph_m``.

A fix the matcher found on a retry (``FixQuality.attempt`` other than ``first``) is gated at
``filter.retry_gate_sigma`` instead of ``filter.gate_sigma``.

Visual odometry: with an ``odometer`` (:class:`~fusion.localizer.Odometer`), frames are also
paired with the previous frame — only those without a fused fix when
``config.vision.odometry == "gaps"``, every frame with ``"always"`` — and the displacement is
fused at the frame's capture time as a :class:`~fusion.models.DisplacementMeasurement` (it
observes the wind). Its height above ground is the baro height corrected by the mean offset of
the last fused fixes' solved heights (:meth:`Navigator.odometry_height`). docs/fusion.md.

Modes (:class:`~fusion.types.NavMode`), evaluated at the newest sample time ``t``:

- ``LOST``           ``eph_m > config.filter.lost_eph_m`` (takes precedence);
- ``GPS``            GPS is valid (fix type ≥ ``gps.min_fix_type``, σ ≤ ``gps.max_h_acc_m``, a valid
                     sample within ``gps.stale_after_s``) and a GPS fix was fused within
                     ``gps.stale_after_s``;
- ``VISION``         a vision fix was fused within ``filter.dead_reckoning_after_s``;
- ``DEAD_RECKONING`` otherwise (nothing currently holds the solution).

Sustained rejection: when vision fixes (or GPS) are rejected by the gate for more than
``filter.reset_after_rejected_s``, at least five of them, while they agree with each other (an
offset plus a constant drift, :class:`fusion.gating.RejectionMonitor`) and no *other* absolute
source was fused meanwhile, the filter is reset to them: position := the latest fix with its
covariance (cross-covariances zeroed), wind += the fitted drift with its variance re-opened to
``filter.initial_wind_sigma_mps²``. A ``vision_reset`` / ``gps_reset`` record follows the
rejected one in the diagnostics.

Initialisation: from the first valid GPS sample once an attitude and an air-data sample have
arrived, or explicitly with :meth:`Navigator.initialise`. With ``shadow=True`` a second filter is
fed everything except GPS after initialisation (:attr:`Navigator.shadow_solution`), to check GPS
against vision. Vision fixes found with the main prior are fused in both.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from fusion.config import FbnavConfig
from fusion.ekf import (
    IX_BIAS,
    Ekf,
    ProcessNoise,
    ground_velocity,
    initial_covariance,
)
from fusion.errors import InputError, OutOfOrderError
from fusion.gating import RejectedMeasurement, RejectionMonitor
from fusion.geodesy import LocalTangentPlane
from fusion.height_offset import HeightOffset
from fusion.history import AirEvent, HeldInputs, PositionReset, Timeline
from fusion.localizer import Localizer, LocalizerPrior, Odometer
from fusion.models import (
    SOURCE_GPS,
    SOURCE_VISION,
    MeasurementModel,
    correlated_inflation,
    gps_horizontal_sigma_m,
    gps_position_measurement,
    gps_velocity_measurement,
    input_velocity_covariance,
)
from fusion.rotations import wrap_pi
from fusion.types import (
    AirDataSample,
    AttitudeSample,
    CameraFrame,
    FloatArray,
    FrameMotion,
    GpsSample,
    NavMode,
    NavSolution,
    NoFix,
    Sample,
    UpdateDiagnostics,
    VisionFix,
    horizontal_sigma_m,
)
from fusion.vision_noise import VisionNoise

DIAGNOSTICS_QUEUE = 100000
"""Undrained diagnostics records kept (oldest dropped first)."""


# --------------------------------------------------------------------------------------------------
# One estimate (main or shadow) with its mode bookkeeping
# --------------------------------------------------------------------------------------------------


class _Track:
    """A timeline plus what its mode needs: last fused time and a rejection monitor per source."""

    def __init__(self, timeline: Timeline, config: FbnavConfig, t_gps_fused_s: float) -> None:
        self.timeline = timeline
        self.cfg = config
        f = config.filter
        self.last_fused_s = {SOURCE_GPS: t_gps_fused_s, SOURCE_VISION: -math.inf}
        self.monitors = {
            src: RejectionMonitor(f.reset_after_rejected_s, f.gate_sigma)
            for src in (SOURCE_GPS, SOURCE_VISION)
        }
        self.last_update: UpdateDiagnostics | None = None

    def fuse(self, model: MeasurementModel) -> list[UpdateDiagnostics]:
        """Fuse ``model`` at its own time; a due reset adds a ``<source>_reset`` record."""
        diag = self.timeline.insert(model.t_s, model)
        assert diag is not None
        records = [diag]
        src = model.source
        if src in self.monitors:
            monitor = self.monitors[src]
            if diag.fused:
                self.last_fused_s[src] = max(self.last_fused_s[src], model.t_s)
                monitor.clear()
            elif math.isfinite(diag.test_ratio):
                reset = self._track_rejection(src, model, diag)
                if reset is not None:
                    records.append(reset)
        self.last_update = records[-1]
        return records

    def _track_rejection(
        self, src: str, model: MeasurementModel, diag: UpdateDiagnostics
    ) -> UpdateDiagnostics | None:
        """Feed the source's monitor; reset (position and wind) to the streak when one is due.

        A streak only counts while no *other* absolute source is fused: if one was, the filter is
        held by it and the rejected source is the suspect, not the filter.
        """
        monitor = self.monitors[src]
        other = SOURCE_VISION if src == SOURCE_GPS else SOURCE_GPS
        z_ne = np.asarray(model.z[:2], dtype=float)
        cov = np.asarray(model.R[:2, :2], dtype=float)
        monitor.trim_until(self.last_fused_s[other])
        fit = monitor.add(RejectedMeasurement(model.t_s, z_ne, np.array(diag.innovation[:2]), cov))
        if fit is None:
            return None
        shift = (float(fit.drift_ne_mps[0]), float(fit.drift_ne_mps[1]))
        wind_var = self.cfg.filter.initial_wind_sigma_mps**2
        self.timeline.insert(model.t_s, PositionReset(float(z_ne[0]), float(z_ne[1]), cov, shift, wind_var))
        monitor.clear()
        self.last_fused_s[src] = max(self.last_fused_s[src], model.t_s)
        return UpdateDiagnostics(
            model.t_s,
            f"{src}_reset",
            diag.observation[:2],
            diag.observation_variance[:2],
            diag.innovation[:2],
            diag.innovation_variance[:2],
            diag.test_ratio,
            rejected=False,
            fused=True,
        )

    def mode(self, gps_valid: bool) -> NavMode:
        e = self.timeline.entries[-1]
        now = e.t_s
        if horizontal_sigma_m(e.P[:2, :2]) > self.cfg.filter.lost_eph_m:
            return NavMode.LOST
        if gps_valid and now - self.last_fused_s[SOURCE_GPS] <= self.cfg.gps.stale_after_s:
            return NavMode.GPS
        if now - self.last_fused_s[SOURCE_VISION] <= self.cfg.filter.dead_reckoning_after_s:
            return NavMode.VISION
        return NavMode.DEAD_RECKONING

    def solution(self, ltp: LocalTangentPlane, gps_valid: bool) -> NavSolution:
        e = self.timeline.entries[-1]
        x = e.x
        lat, lon, _ = ltp.geodetic_from_ned(float(x[0]), float(x[1]))
        vn, ve = ground_velocity(x, e.held.u) if e.held.u is not None else (x[2], x[3])
        return NavSolution(
            t_s=e.t_s,
            lat_deg=float(lat),
            lon_deg=float(lon),
            north_m=float(x[0]),
            east_m=float(x[1]),
            covariance_ne=e.P[:2, :2],
            wind_n_mps=float(x[2]),
            wind_e_mps=float(x[3]),
            heading_bias_rad=float(x[IX_BIAS]),
            mode=self.mode(gps_valid),
            alt_amsl_m=e.held.air.sample.alt_amsl_m if e.held.air is not None else math.nan,
            vel_n_mps=float(vn),
            vel_e_mps=float(ve),
            last_update=self.last_update,
        )


@dataclass(frozen=True, slots=True, eq=False)
class FilterState:
    """The full filter state at ``t_s``: ``x`` (order of :data:`fusion.ekf.STATE_NAMES`) and 6×6 ``P``."""

    t_s: float
    x: FloatArray
    covariance: FloatArray


# --------------------------------------------------------------------------------------------------
# The navigator
# --------------------------------------------------------------------------------------------------


class Navigator:
    """Sample-by-sample navigation: EKF, closed-loop vision fixes, GPS, modes (see module doc).

    ``ltp`` is the map's local tangent plane (GPS lat/lon are converted into it and solutions out
    of it); ``ground_elevation_amsl_m`` turns the baro altitude into the camera height above the
    (flat) ground for the localiser's prior. ``odometer`` adds visual odometry (module doc;
    ``None`` or ``config.vision.odometry == "off"``: none). ``shadow`` runs the GPS-free second estimate;
    ``fuse_gps_velocity`` fuses GPS ground velocity when samples carry it;
    ``fuse_at_capture_time=False`` fuses fixes as if taken on arrival (for comparison only);
    ``history_s`` bounds the state history (default: 2 × the replay latency + 1 s, at least 3 s).
    """

    def __init__(
        self,
        config: FbnavConfig,
        ltp: LocalTangentPlane,
        localizer: Localizer | None,
        ground_elevation_amsl_m: float,
        *,
        odometer: Odometer | None = None,
        shadow: bool = False,
        fuse_gps_velocity: bool = True,
        fuse_at_capture_time: bool = True,
        history_s: float | None = None,
    ) -> None:
        if not math.isfinite(ground_elevation_amsl_m):
            raise InputError(f"navigator: ground elevation {ground_elevation_amsl_m} m not finite")
        if localizer is not None and not isinstance(localizer, Localizer):
            raise InputError(f"navigator: {type(localizer).__name__} is not a Localizer")
        if odometer is not None and not isinstance(odometer, Odometer):
            raise InputError(f"navigator: {type(odometer).__name__} is not an Odometer")
        if history_s is None:
            history_s = max(3.0, 2.0 * config.replay.processing_latency_s + 1.0)
        if not (math.isfinite(history_s) and history_s > 0.0):
            raise InputError(f"navigator: history_s {history_s} must be a positive number")
        self.config = config
        self.ltp = ltp
        self.localizer = localizer
        self.odometer = odometer if config.vision.odometry != "off" else None
        self.last_motion: FrameMotion | None = None
        self.last_odometry: tuple[float, float] | None = None
        """``(height_agl_m, height_sigma_m)`` the odometer was given for the last frame it paired
        (``None`` when the last frame was not paired: a fused fix in ``gaps`` mode, or no
        odometer); :attr:`last_motion` is its result."""
        self._height_offset = HeightOffset()
        self.ground_elevation_amsl_m = float(ground_elevation_amsl_m)
        self.shadow_enabled = shadow
        self.fuse_gps_velocity = fuse_gps_velocity
        self.fuse_at_capture_time = fuse_at_capture_time
        self.history_s = float(history_s)
        self.last_localizer_result: VisionFix | NoFix | None = None
        self._tau_s = config.filter.input_correlation_s
        self._noise = ProcessNoise.from_config(config.sensors, self._tau_s)
        self._held = HeldInputs()
        self._last_t = {"attitude": -math.inf, "air data": -math.inf, "GPS": -math.inf}
        self._last_t["frame"] = -math.inf
        self._gps_ok = False
        self._last_valid_gps_s = -math.inf
        self._last_gps_velocity_s = -math.inf
        self._vision_noise = VisionNoise(config)
        self._main: _Track | None = None
        self._shadow: _Track | None = None
        self._diagnostics: deque[UpdateDiagnostics] = deque(maxlen=DIAGNOSTICS_QUEUE)
        self._solution: NavSolution | None = None
        self._shadow_solution: NavSolution | None = None

    # -- driving ---------------------------------------------------------------------------------
    def step(self, sample: Sample) -> NavSolution | None:
        """Process one sample; the current solution (``None`` before initialisation)."""
        self.push(sample)
        return self.solution

    def push(self, sample: Sample) -> None:
        """Process one sample without building a solution (OutOfOrderError leaves state as it was)."""
        if isinstance(sample, AttitudeSample):
            self._push_input("attitude", sample)
        elif isinstance(sample, AirDataSample):
            self._push_input("air data", sample)
        elif isinstance(sample, GpsSample):
            self._push_gps(sample)
        elif isinstance(sample, CameraFrame):
            self._push_frame(sample)
        else:
            raise InputError(f"navigator: unsupported sample type {type(sample).__name__}")
        self._solution = self._shadow_solution = None

    def initialise(self, north_m: float, east_m: float, sigma_m: float, t_s: float | None = None) -> None:
        """Start (or restart) the filter at ``(north_m, east_m)`` ± ``sigma_m`` (1σ, m) at ``t_s``.

        ``t_s`` defaults to the newest sample time. Needs an attitude and an air-data sample first.
        """
        if not all(math.isfinite(v) for v in (north_m, east_m, sigma_m)) or sigma_m <= 0.0:
            raise InputError(f"initialise: bad position ({north_m}, {east_m}) ± {sigma_m} m")
        if t_s is None:
            t_s = max(self._last_t.values())
        if not math.isfinite(t_s):
            raise InputError("initialise: no sample seen yet, so no time to initialise at")
        self._initialise(t_s, north_m, east_m, sigma_m, from_gps=False)
        self._solution = self._shadow_solution = None

    def diagnostics(self) -> tuple[UpdateDiagnostics, ...]:
        """Every update record of the main filter since the last call (drains the queue)."""
        out = tuple(self._diagnostics)
        self._diagnostics.clear()
        return out

    # -- outputs ---------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._main is not None

    @property
    def solution(self) -> NavSolution | None:
        """The main solution at the newest sample time (``None`` before initialisation)."""
        if self._main is None:
            return None
        if self._solution is None:
            self._solution = self._main.solution(self.ltp, self._gps_valid())
        return self._solution

    @property
    def shadow_solution(self) -> NavSolution | None:
        """The GPS-free shadow solution (``None`` unless ``shadow=True`` and initialised)."""
        if self._shadow is None:
            return None
        if self._shadow_solution is None:
            self._shadow_solution = self._shadow.solution(self.ltp, gps_valid=False)
        return self._shadow_solution

    @property
    def filter_state(self) -> FilterState | None:
        """The main filter's full state (copies), e.g. for the airspeed scale."""
        if self._main is None:
            return None
        e = self._main.timeline.entries[-1]
        return FilterState(e.t_s, e.x.copy(), e.P.copy())

    def search_prior(self, t_s: float) -> LocalizerPrior:
        """The localiser's prior for a frame captured at ``t_s`` (the filter's prediction then)."""
        if self._main is None:
            raise InputError("search prior: the navigator is not initialised")
        tl = self._main.timeline
        x, P, held, _ = tl.state_at(t_s)
        att = tl.attitude_at(t_s)
        if att is None or held.air is None:
            raise InputError(f"search prior: no attitude/air data at t={t_s} s")
        s = self.config.sensors
        cov = P[:2, :2]
        return LocalizerPrior(
            t_s=t_s,
            north_m=float(x[0]),
            east_m=float(x[1]),
            covariance_ne=cov,
            roll_rad=att.roll_rad,
            pitch_rad=att.pitch_rad,
            yaw_rad=wrap_pi(att.yaw_rad - float(x[IX_BIAS])),
            height_agl_m=held.air.sample.alt_amsl_m - self.ground_elevation_amsl_m,
            sigma_roll_rad=math.radians(s.attitude_sigma_deg),
            sigma_pitch_rad=math.radians(s.attitude_sigma_deg),
            sigma_yaw_rad=math.sqrt(float(P[IX_BIAS, IX_BIAS]) + math.radians(s.yaw_sigma_deg) ** 2),
            sigma_height_m=s.height_sigma_m,
            relocalise=horizontal_sigma_m(cov) > self.config.filter.lost_eph_m,
        )

    # -- internals -------------------------------------------------------------------------------
    def _tracks(self) -> list[_Track]:
        return [t for t in (self._main, self._shadow) if t is not None]

    def _check_order(self, stream: str, t_s: float) -> None:
        last = self._last_t[stream]
        if t_s < last:
            raise OutOfOrderError(
                f"{stream} sample at t={t_s} s is older than the newest {stream} sample ({last} s)"
            )
        if stream == "frame" and t_s == last:  # one capture time, one frame (its fix and pair)
            raise OutOfOrderError(f"frame at t={t_s} s repeats the previous frame's capture time")
        if self._main is not None and t_s < self._main.timeline.oldest_s:
            raise OutOfOrderError(
                f"{stream} sample at t={t_s} s is older than the state history "
                f"(from {self._main.timeline.oldest_s} s)"
            )

    def _gps_valid(self) -> bool:
        if self._main is None or not self._gps_ok:
            return False
        return self._main.timeline.t_s - self._last_valid_gps_s <= self.config.gps.stale_after_s

    def _push_input(self, stream: str, sample: AttitudeSample | AirDataSample) -> None:
        self._check_order(stream, sample.t_s)
        self._last_t[stream] = sample.t_s
        event = AirEvent.of(sample) if isinstance(sample, AirDataSample) else sample
        self._held = self._held.with_input(event)
        for track in self._tracks():
            track.timeline.insert(sample.t_s, event)

    def _push_gps(self, sample: GpsSample) -> None:
        self._check_order("GPS", sample.t_s)
        self._last_t["GPS"] = sample.t_s
        gps = self.config.gps
        sigma = gps_horizontal_sigma_m(sample, gps)
        self._gps_ok = (
            sample.fix_type >= gps.min_fix_type
            and not (sample.lat_deg == 0.0 and sample.lon_deg == 0.0)
            and sigma <= gps.max_h_acc_m
        )
        if not self._gps_ok:
            return
        self._last_valid_gps_s = sample.t_s
        model = gps_position_measurement(sample, self.ltp, gps)
        if self._main is None:
            if self._held.u is not None:
                n, e = (float(v) for v in model.z)
                self._initialise(sample.t_s, n, e, sigma, from_gps=True)
            return
        records = self._main.fuse(model)
        if self.fuse_gps_velocity and sample.vel_n_mps is not None:
            held = self._main.timeline.held_at(sample.t_s)
            assert held.u is not None
            inflation = correlated_inflation(sample.t_s - self._last_gps_velocity_s, self._tau_s)
            input_cov = inflation * input_velocity_covariance(held.u, self.config.sensors)
            velocity = gps_velocity_measurement(sample, input_cov)
            if velocity is not None:
                self._last_gps_velocity_s = sample.t_s
                records += self._main.fuse(velocity)
        self._diagnostics.extend(records)

    def _push_frame(self, frame: CameraFrame) -> None:
        self._check_order("frame", frame.t_s)
        if self._main is None:
            self._last_t["frame"] = frame.t_s
            if self.odometer is not None:
                self.odometer.reset()
            return
        fused = self._locate(frame) if self.localizer is not None else False
        self._last_t["frame"] = frame.t_s
        self.last_odometry = self.last_motion = None
        if self.odometer is not None:
            self._odometry(frame, measure=not fused or self.config.vision.odometry == "always")

    def _locate(self, frame: CameraFrame) -> bool:
        """Locate the frame and fuse its fix; whether a fix was fused."""
        assert self._main is not None and self.localizer is not None
        result = self.localizer.locate(frame, self.search_prior(frame.t_s))
        self.last_localizer_result = result
        if isinstance(result, NoFix):
            return False
        if not isinstance(result, VisionFix) or result.t_s != frame.t_s:
            raise InputError(
                f"localiser {self.localizer.name}: answer for frame t={frame.t_s} s is not a "
                "VisionFix/NoFix at the frame's capture time"
            )
        t_fuse = frame.t_s
        if not self.fuse_at_capture_time:
            t_fuse = max(frame.t_s, self._main.timeline.t_s)
        att = self._main.timeline.attitude_at(t_fuse)
        assert att is not None
        model, scale = self._vision_noise.fix(result, att.yaw_rad, t_fuse)
        if t_fuse != model.t_s:
            model = replace(model, t_s=t_fuse)
        records = self._main.fuse(model)
        self._vision_noise.fused(records[0], scale)
        self._diagnostics.extend(records)
        if self._shadow is not None:
            self._shadow.fuse(model)
        if records[0].fused and result.height_agl_m is not None:
            baro = self._baro_height_at(frame.t_s)
            if baro is not None:
                self._height_offset.add(baro, result.height_agl_m)
        return records[0].fused

    def _baro_height_at(self, t_s: float) -> float | None:
        assert self._main is not None
        air = self._main.timeline.held_at(t_s).air
        if air is None:
            return None
        return air.sample.alt_amsl_m - self.ground_elevation_amsl_m

    def odometry_height(self, t_s: float) -> tuple[float, float] | None:
        """The camera height above ground for the odometry's scale at ``t_s`` and its 1-sigma (m):
        the baro height corrected by the last fused vision fixes' solved heights
        (:class:`fusion.height_offset.HeightOffset`), or the baro height ±
        ``sensors.height_sigma_m`` without any; ``None`` before air data."""
        baro = self._baro_height_at(t_s)
        if baro is None:
            return None
        return self._height_offset.corrected(baro, self.config.sensors.height_sigma_m)

    def _odometry(self, frame: CameraFrame, measure: bool) -> None:
        """Pair the frame with the previous one and fuse the displacement at its capture time
        (``measure=False``: only keep the frame for the next pair)."""
        assert self._main is not None and self.odometer is not None
        tl = self._main.timeline
        att = tl.attitude_at(frame.t_s)
        height = self.odometry_height(frame.t_s)
        if att is None or height is None or not height[0] > 0.0:
            self.odometer.reset()
            return
        if not measure:
            self.odometer.remember(frame, att, height[0])
            return
        motion = self.odometer.measure(frame, att, height[0])
        self.last_motion, self.last_odometry = motion, height
        if motion is None:
            return
        air = tl.air_displacement(motion.t0_s, motion.t_s)
        held = tl.held_at(motion.t_s)
        if air is None or held.u is None:
            return
        model = self._vision_noise.displacement(motion, air, held.u, height[0], height[1])
        self._diagnostics.extend(self._main.fuse(model))
        if self._shadow is not None:
            self._shadow.fuse(model)

    def _initialise(self, t_s: float, north_m: float, east_m: float, sigma_m: float, from_gps: bool) -> None:
        if self._held.u is None:
            raise InputError("initialise: needs an attitude and an air-data sample first")
        f = self.config.filter
        x0 = np.array([north_m, east_m, 0.0, 0.0, 0.0, 1.0])
        P0 = initial_covariance(
            sigma_m,
            f.initial_wind_sigma_mps,
            math.radians(f.initial_heading_bias_sigma_deg),
            self.config.sensors.airspeed_scale_sigma,
        )
        t_gps = t_s if from_gps else -math.inf
        tracks = []
        for _ in range(2 if self.shadow_enabled else 1):
            ekf = Ekf(x0, P0, self._noise, f.gate_sigma)
            tracks.append(_Track(Timeline(ekf, t_s, self._held, self.history_s), self.config, t_gps))
        self._main = tracks[0]
        self._shadow = tracks[1] if self.shadow_enabled else None
        if self._shadow is not None:
            self._shadow.last_fused_s[SOURCE_GPS] = -math.inf
        if from_gps:
            self._main.last_update = UpdateDiagnostics(
                t_s,
                "gps_init",
                (north_m, east_m),
                (sigma_m**2, sigma_m**2),
                (0.0, 0.0),
                (sigma_m**2, sigma_m**2),
                0.0,
                rejected=False,
                fused=True,
            )
            self._diagnostics.append(self._main.last_update)
