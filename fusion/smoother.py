"""The optional GTSAM fixed-lag smoother behind the same step API as :class:`fusion.navigator.Navigator`.

:class:`FixedLagSmootherNavigator` takes the same samples (attitude, air data, GPS, camera frames
through a :class:`~fusion.localizer.Localizer`, or vision fixes through :meth:`add_fix`) and returns
the same :class:`~fusion.types.NavSolution`, so a replay can swap one estimator for the other.
Variables, factors, Jacobians and noise are documented in :mod:`fusion.smoother_factors`.

Example (runnable; as the Navigator's: north at 20 m/s, GPS at the start, then dead reckoning)::

    >>> from fusion.config import FbnavConfig
    >>> from fusion.geodesy import LocalTangentPlane
    >>> from fusion.smoother import FixedLagSmootherNavigator
    >>> from fusion.types import AirDataSample, AttitudeSample, GpsSample
    >>> nav = FixedLagSmootherNavigator(FbnavConfig(), LocalTangentPlane(60.4047, 22.4659, 40.0), 40.0)
    >>> nav.step(AttitudeSample(0.0, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0))
    >>> nav.step(AirDataSample(0.0, airspeed_eas_mps=20.0, alt_amsl_m=140.0))
    >>> sol = nav.step(GpsSample(0.0, 60.4047, 22.4659, 140.0, fix_type=3, h_acc_m=2.0))
    >>> sol.mode.value, round(sol.north_m, 1)
    ('GPS', 0.0)
    >>> for k in range(1, 101):  # 10 s of attitude at 10 Hz, no more GPS
    ...     sol = nav.step(AttitudeSample(0.1 * k, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0))
    >>> sol.mode.value, 195.0 < sol.north_m < 215.0, sol.eph_m > 2.0
    ('DEAD_RECKONING', True, True)
    >>> nav.variable_count  # keyframes every 0.3 s (the first 10 Hz sample 0.25 s on) over the 8 s lag
    27

Keyframes. A keyframe (one 6-vector variable: position, wind, heading bias, airspeed scale) is
created at the first sample at least ``keyframe_interval_s`` (default 0.25 s,
:data:`KEYFRAME_INTERVAL_S`) after the previous one, and at a measurement newer than the newest
keyframe (below), so intervals are at most 0.25 s plus one input period (0.2 s with 5 Hz GPS).
Each keyframe brings one process factor (dead reckoning plus the random walks of wind, bias and
scale) and the measurements of the interval it closes. The smoother keeps ``config.smoother.lag_s``
seconds of keyframes (≈ lag / interval + 1 variables) and marginalises older ones, so memory stays
bounded.

Measurements. GPS position (and ground velocity, optional), and vision fixes (N/E, or N/E/yaw with
the fix's joint 3×3 covariance) become absolute factors at their own time — for a vision fix its
image's **capture** time, which may lie up to the lag in the past — attached to the two keyframes
around that time by interpolation. A measurement reaches the estimate at once: one inside the
window is added to its interval by an immediate update, one newer than the newest keyframe by at
least ``MIN_GAP_S`` (20 ms) creates a keyframe at its own time; only one within 20 ms after the
newest keyframe waits for the next keyframe (at most one interval). Fix and velocity factors use
the robust kernel ``config.smoother.robust_kernel`` (Huber by default). A vision fix's covariance
is treated as the Navigator treats it: scaled by ``coth(Δt / 2τ_v)`` for correlated fix errors
(``filter.vision_fix_correlation_s``, Δt the interval to the previous fix; 0: not scaled) and by
the adaptive scale (:class:`~fusion.adaptive.FixNoiseScale` on the gate's innovations,
``filter.adaptive_fix_noise``); docs/fusion.md explains why both hold for a smoother. Before it
is added, each measurement is compared with the current prediction at its time and emits the same
:class:`~fusion.types.UpdateDiagnostics` record as the EKF; with ``gate=True`` (default) one beyond
``config.filter.gate_sigma`` (a retry fix: ``filter.retry_gate_sigma``, the record's ratio
relative to it) is rejected (not added), like the EKF's gate; the robust kernel then
only has to tame moderate outliers (alone it is not enough: Huber bounds but does not remove the
pull of a gross outlier; on simulated runs with 10 % outliers of 30–80 m the mean error was ~25 %
higher without the gate).

Visual odometry. With an ``odometer`` (:class:`~fusion.localizer.Odometer`, as the Navigator's)
frames are paired with the previous frame under the same ``config.vision.odometry`` policy
(``gaps``: only frames without a fix that passed the gate; ``always``; ``off``: the odometer is
ignored), with the same height correction from the fused fixes' solved heights
(:meth:`FixedLagSmootherNavigator.odometry_height`) and the EKF's noise
(:func:`~fusion.models.displacement_measurement`). The displacement becomes one factor on the
keyframes its interval spans (:func:`~fusion.smoother_factors.displacement_error`: the process
factors' dead-reckoning terms piece by piece, so it constrains their wind, bias and scale), gated
at ``filter.odometry_gate_sigma`` against the estimate at the interval's middle, in the robust
kernel, with one ``vision_odometry`` diagnostics record each. :attr:`last_motion` and
:attr:`last_odometry` are the Navigator's (replay records ``/vision/odometry`` from them).

Output. The solution at the newest sample time is the newest keyframe's estimate with its 6×6
**marginal covariance** (``marginalCovariance``; ``gtsam.Marginals`` for the batch backend),
dead-reckoned over the inputs since (at most one keyframe interval) as the EKF predicts
(:func:`~fusion.smoother_factors.extrapolate`). Estimates between keyframes (search priors of late
frames, gating of late fixes) interpolate the two keyframes with a conservative covariance
(:func:`~fusion.smoother_factors.interpolate`).

Backends: ``"incremental"`` (``gtsam.IncrementalFixedLagSmoother``, iSAM2; default, fast) and
``"batch"`` (``gtsam.BatchFixedLagSmoother``, Levenberg–Marquardt over the window at every
update; slower). Upstream reports marginalisation bugs in the incremental one; the tests compare
both against a Levenberg–Marquardt solve of the full graph (``record_graph=True``).

Modes follow :class:`~fusion.navigator.Navigator` (LOST above ``filter.lost_eph_m``, GPS while
valid and fused, VISION while fixes fuse, otherwise DEAD_RECKONING). Not implemented here: the
EKF's reset after sustained rejection and the GPS-free shadow estimate.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from fusion.config import FbnavConfig
from fusion.ekf import ProcessNoise, initial_covariance
from fusion.errors import FbnavError, InputError, OutOfOrderError
from fusion.gating import diagnostics_record, gate_test_ratio, inverse_if_pd, passes_gate
from fusion.geodesy import LocalTangentPlane
from fusion.height_offset import HeightOffset
from fusion.history import AirEvent, HeldInputs
from fusion.localizer import Localizer, LocalizerPrior, Odometer
from fusion.models import (
    SOURCE_GPS,
    SOURCE_GPS_VELOCITY,
    SOURCE_ODOMETRY,
    SOURCE_VISION,
    DisplacementMeasurement,
    correlated_inflation,
    gps_horizontal_sigma_m,
    gps_position_measurement,
    gps_velocity_measurement,
    input_velocity_covariance,
)
from fusion.navigator import FilterState
from fusion.rotations import wrap_pi
from fusion.smoother_factors import (
    DeadReckoningIncrement,
    InputLog,
    KeyframeEstimate,
    absolute_fix_error,
    absolute_fix_factor,
    air_velocity_ne,
    bridge_covariance,
    displacement_factor,
    displacement_pieces,
    extrapolate,
    ground_velocity_error,
    ground_velocity_factor,
    interpolate,
    prior_factor,
    process_error,
    process_factor,
)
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

KEYFRAME_INTERVAL_S = 0.25
"""Default largest keyframe spacing (s): at least 32 keyframes over the default 8 s lag."""
BACKENDS = ("incremental", "batch")
RELINEARIZE_THRESHOLDS = (1.0, 1.0, 0.5, 0.5, 0.01, 0.01)
"""iSAM2 relinearisation thresholds per state (m, m, m/s, m/s, rad, 1). The factors are linear in
position and wind, and nearly linear in bias and scale: a bias step δ leaves a second-order error
``|A| δ² / 2`` (1 mm for a 5 m interval and δ = 0.02 rad), far below the dead-reckoning noise.
Position is relinearised at 1 m (a third of a typical fix σ) so the robust weights follow it."""
DIAGNOSTICS_QUEUE = 100000
MIN_GAP_S = 0.02
"""A measurement at least this much newer than the newest keyframe creates a keyframe at its time."""


class SmootherError(FbnavError):
    """gtsam failed to update or marginalise (e.g. an indeterminant system); names the time."""


def keyframe_key(index: int) -> int:
    """gtsam key ``x index`` of keyframe ``index``."""
    return int(gtsam.symbol("x", index))


@dataclass(frozen=True, slots=True, eq=False)
class _Keyframe:
    index: int
    t_s: float
    increment: DeadReckoningIncrement  # from the previous keyframe (zero for the first)


@dataclass(frozen=True, slots=True, eq=False)
class _Measurement:
    """A gated measurement waiting for its interval's keyframes (``air_velocity`` for velocity;
    ``displacement`` and its start time ``t0_s`` for visual odometry, ``t_s`` its end)."""

    t_s: float
    source: str
    z: FloatArray
    R: FloatArray
    ahrs_yaw_rad: float | None = None
    air_velocity: FloatArray | None = None
    displacement: DisplacementMeasurement | None = None
    t0_s: float | None = None
    gate_sigma: float = 0.0  # a vision fix's own gate (a retry's; 0: filter.gate_sigma)

    @property
    def t_first_s(self) -> float:
        """The oldest time the measurement's factor touches."""
        return self.t_s if self.t0_s is None else self.t0_s


class FixedLagSmootherNavigator:
    """Sample-by-sample navigation with a GTSAM fixed-lag smoother (see the module docstring).

    Arguments mirror :class:`~fusion.navigator.Navigator` (``odometer``: visual odometry as there,
    with the same ``config.vision.odometry`` policy; ignored when that is ``"off"``); ``backend``
    is ``"incremental"`` or ``"batch"``; ``gate=False`` adds every measurement (only the robust
    kernel limits outliers);
    ``record_graph=True`` also keeps every factor and initial value ever added (for tests: see
    :meth:`full_graph`; memory then grows with the run).
    """

    def __init__(
        self,
        config: FbnavConfig,
        ltp: LocalTangentPlane,
        ground_elevation_amsl_m: float,
        localizer: Localizer | None = None,
        *,
        odometer: Odometer | None = None,
        keyframe_interval_s: float = KEYFRAME_INTERVAL_S,
        backend: str = "incremental",
        gate: bool = True,
        fuse_gps_velocity: bool = True,
        record_graph: bool = False,
    ) -> None:
        if not math.isfinite(ground_elevation_amsl_m):
            raise InputError(f"smoother: ground elevation {ground_elevation_amsl_m} m not finite")
        if localizer is not None and not isinstance(localizer, Localizer):
            raise InputError(f"smoother: {type(localizer).__name__} is not a Localizer")
        if odometer is not None and not isinstance(odometer, Odometer):
            raise InputError(f"smoother: {type(odometer).__name__} is not an Odometer")
        if backend not in BACKENDS:
            raise InputError(f"smoother: backend {backend!r} is not one of {', '.join(BACKENDS)}")
        lag = config.smoother.lag_s
        if not (math.isfinite(keyframe_interval_s) and 0.0 < keyframe_interval_s <= lag / 4.0):
            raise InputError(f"smoother: keyframe interval {keyframe_interval_s} s must be in (0, lag/4]")
        self.config = config
        self.ltp = ltp
        self.localizer = localizer
        self.odometer = odometer if config.vision.odometry != "off" else None
        self.last_motion: FrameMotion | None = None
        self.last_odometry: tuple[float, float] | None = None
        """As :attr:`fusion.navigator.Navigator.last_odometry`: ``(height_agl_m, height_sigma_m)``
        the odometer was given for the last frame it paired (``None`` when it did not pair it);
        :attr:`last_motion` is its result."""
        self._height_offset = HeightOffset()
        self.ground_elevation_amsl_m = float(ground_elevation_amsl_m)
        self.keyframe_interval_s = float(keyframe_interval_s)
        self.backend = backend
        self.gate = gate
        self.fuse_gps_velocity = fuse_gps_velocity
        self.kernel = config.smoother.robust_kernel
        self.last_localizer_result: VisionFix | NoFix | None = None
        self.dropped_measurements = 0
        self._tau_s = config.filter.input_correlation_s
        self._noise = ProcessNoise.from_config(config.sensors, self._tau_s)
        self._inputs = InputLog(self._noise)
        self._last_t = dict.fromkeys(("attitude", "air data", "GPS", "frame"), -math.inf)
        self._gps_ok = False
        self._last_valid_gps_s = -math.inf
        self._last_gps_velocity_s = -math.inf
        self._vision_noise = VisionNoise(config)
        self._last_fused = {SOURCE_GPS: -math.inf, SOURCE_VISION: -math.inf}
        self._last_update: UpdateDiagnostics | None = None
        self._diagnostics: deque[UpdateDiagnostics] = deque(maxlen=DIAGNOSTICS_QUEUE)
        self._keyframes: list[_Keyframe] = []
        self._times: list[float] = []
        self._pending: list[_Measurement] = []
        self._smoother: gtsam.IncrementalFixedLagSmoother | gtsam.BatchFixedLagSmoother
        self._smoother = self._make_smoother(lag)
        self._estimate = gtsam.Values()
        self._estimate_cache: dict[int, KeyframeEstimate] = {}
        self._solution: NavSolution | None = None
        self._record = record_graph
        self._graph_all = gtsam.NonlinearFactorGraph()
        self._values_all = gtsam.Values()

    def _make_smoother(self, lag: float) -> gtsam.IncrementalFixedLagSmoother | gtsam.BatchFixedLagSmoother:
        if self.backend == "batch":
            return gtsam.BatchFixedLagSmoother(lag)
        params = gtsam.ISAM2Params()
        thresholds = gtsam.ISAM2ThresholdMap()
        thresholds.insert(("x", np.array(RELINEARIZE_THRESHOLDS)))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = 1
        params.findUnusedFactorSlots = True  # reuse the slots of marginalised factors
        return gtsam.IncrementalFixedLagSmoother(lag, params)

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
            raise InputError(f"smoother: unsupported sample type {type(sample).__name__}")
        self._solution = None

    def add_fix(self, fix: VisionFix) -> UpdateDiagnostics | None:
        """Add a vision fix found by the caller's localiser (at its capture time ``fix.t_s``).

        Returns its diagnostics record (``None`` before initialisation).
        """
        if not isinstance(fix, VisionFix):
            raise InputError(f"smoother: add_fix needs a VisionFix, got {type(fix).__name__}")
        self._check_order("frame", fix.t_s)
        self._last_t["frame"] = fix.t_s
        self._solution = None
        return self._add_vision(fix) if self.initialised else None

    def initialise(self, north_m: float, east_m: float, sigma_m: float, t_s: float | None = None) -> None:
        """(Re)start at ``(north_m, east_m)`` ± ``sigma_m`` (1σ, m) at ``t_s`` (default: newest sample)."""
        if not all(math.isfinite(v) for v in (north_m, east_m, sigma_m)) or sigma_m <= 0.0:
            raise InputError(f"initialise: bad position ({north_m}, {east_m}) ± {sigma_m} m")
        if t_s is None:
            t_s = max(self._last_t.values())
        if not math.isfinite(t_s):
            raise InputError("initialise: no sample seen yet, so no time to initialise at")
        self._initialise(t_s, north_m, east_m, sigma_m, from_gps=False)
        self._solution = None

    def flush(self) -> None:
        """Run a smoother update with every queued measurement whose interval is already closed."""
        if self.initialised:
            self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, self._times[-1])

    def diagnostics(self) -> tuple[UpdateDiagnostics, ...]:
        """Every measurement record since the last call (drains the queue)."""
        out = tuple(self._diagnostics)
        self._diagnostics.clear()
        return out

    # -- outputs ---------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return bool(self._keyframes)

    @property
    def now_s(self) -> float:
        return max(self._last_t.values())

    @property
    def solution(self) -> NavSolution | None:
        """The solution at the newest sample time (``None`` before initialisation)."""
        if not self.initialised:
            return None
        if self._solution is None:
            self._solution = self._make_solution()
        return self._solution

    @property
    def filter_state(self) -> FilterState | None:
        """State and 6×6 covariance at the newest sample time, in EKF order (module doc)."""
        if not self.initialised:
            return None
        t = max(self.now_s, self._times[-1])
        est, _ = self._predict(t)
        return FilterState(t, est.x.copy(), est.covariance.copy())

    @property
    def variable_count(self) -> int:
        """Variables currently held by the gtsam smoother (bounded by the lag)."""
        return len(self._smoother.timestamps())

    @property
    def factor_count(self) -> int:
        """Non-empty factors currently held by the gtsam smoother."""
        return int(self._smoother.getFactors().nrFactors())

    @property
    def keyframe_times(self) -> tuple[float, ...]:
        """Times of the keyframes in the window (s)."""
        return tuple(self._times)

    def keyframe_estimate(self, position: int = -1) -> KeyframeEstimate:
        """Estimate of a live keyframe (``position`` indexes the live keyframes; -1 the newest)."""
        if not self.initialised:
            raise InputError("smoother: not initialised")
        return self._keyframe_estimate(self._keyframes[position])

    def full_graph(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """Every factor and initial value added so far (needs ``record_graph=True``)."""
        if not self._record:
            raise InputError("smoother: full_graph needs record_graph=True")
        return self._graph_all, self._values_all

    def search_prior(self, t_s: float) -> LocalizerPrior:
        """The localiser's prior for a frame captured at ``t_s`` (the estimate there)."""
        if not self.initialised:
            raise InputError("search prior: the smoother is not initialised")
        self._check_window("frame", t_s)
        est, held = self._predict(t_s)
        att = self._inputs.attitude_at(t_s)
        if att is None or held.air is None:
            raise InputError(f"search prior: no attitude/air data at t={t_s} s")
        s, cov = self.config.sensors, est.covariance[:2, :2]
        return LocalizerPrior(
            t_s=t_s,
            north_m=float(est.x[0]),
            east_m=float(est.x[1]),
            covariance_ne=cov,
            roll_rad=att.roll_rad,
            pitch_rad=att.pitch_rad,
            yaw_rad=wrap_pi(att.yaw_rad - est.heading_bias_rad),
            height_agl_m=held.air.sample.alt_amsl_m - self.ground_elevation_amsl_m,
            sigma_roll_rad=math.radians(s.attitude_sigma_deg),
            sigma_pitch_rad=math.radians(s.attitude_sigma_deg),
            sigma_yaw_rad=math.sqrt(float(est.covariance[4, 4]) + math.radians(s.yaw_sigma_deg) ** 2),
            sigma_height_m=s.height_sigma_m,
            relocalise=horizontal_sigma_m(cov) > self.config.filter.lost_eph_m,
        )

    # -- sample handling -------------------------------------------------------------------------
    def _check_order(self, stream: str, t_s: float) -> None:
        last = self._last_t[stream]
        if t_s < last:
            raise OutOfOrderError(
                f"{stream} sample at t={t_s} s is older than the newest {stream} sample ({last} s)"
            )
        if stream == "frame" and t_s == last:  # one capture time, one frame (its fix and pair)
            raise OutOfOrderError(f"frame at t={t_s} s repeats the previous frame's capture time")
        if self.initialised:
            self._check_window(stream, t_s)

    def _check_window(self, stream: str, t_s: float) -> None:
        if t_s < self._times[0]:
            raise OutOfOrderError(
                f"{stream} sample at t={t_s} s is older than the smoother window (from {self._times[0]} s)"
            )

    def _push_input(self, stream: str, sample: AttitudeSample | AirDataSample) -> None:
        self._check_order(stream, sample.t_s)
        self._last_t[stream] = sample.t_s
        if self.initialised and sample.t_s >= self._times[-1] + self.keyframe_interval_s:
            self._close_keyframe(sample.t_s)
        t_eff = max(sample.t_s, self._times[-1]) if self.initialised else sample.t_s
        if isinstance(sample, AttitudeSample):
            self._inputs.add_attitude(t_eff, sample)
        else:
            self._inputs.add_air(t_eff, AirEvent.of(sample))
        if not self.initialised:
            self._inputs.prune(sample.t_s - self.config.smoother.lag_s)

    def _push_gps(self, sample: GpsSample) -> None:
        self._check_order("GPS", sample.t_s)
        self._last_t["GPS"] = sample.t_s
        gps = self.config.gps
        sigma = gps_horizontal_sigma_m(sample, gps)
        self._gps_ok = sample.has_3d_fix and sample.fix_type >= gps.min_fix_type and sigma <= gps.max_h_acc_m
        if not self._gps_ok:
            return
        self._last_valid_gps_s = sample.t_s
        model = gps_position_measurement(sample, self.ltp, gps)
        if not self.initialised:
            if self._inputs.held_at(sample.t_s).u is not None:
                self._initialise(sample.t_s, float(model.z[0]), float(model.z[1]), sigma, from_gps=True)
                self._record_diag(
                    diagnostics_record(
                        sample.t_s, "gps_init", model.z, model.R, np.zeros(2), model.R, 0.0, False, True
                    )
                )
            return
        self._measure(_Measurement(sample.t_s, SOURCE_GPS, model.z, model.R))
        held = self._inputs.held_at(sample.t_s)
        if self.fuse_gps_velocity and sample.vel_n_mps is not None and held.u is not None:
            inflation = correlated_inflation(sample.t_s - self._last_gps_velocity_s, self._tau_s)
            velocity = gps_velocity_measurement(
                sample, inflation * input_velocity_covariance(held.u, self.config.sensors)
            )
            if velocity is not None:
                self._last_gps_velocity_s = sample.t_s
                u = held.u
                a = air_velocity_ne(u.tas_mps, u.pitch_rad, u.yaw_ahrs_rad)
                self._measure(_Measurement(sample.t_s, SOURCE_GPS_VELOCITY, velocity.z, velocity.R, None, a))
        self._incorporate(sample.t_s)

    def _push_frame(self, frame: CameraFrame) -> None:
        self._check_order("frame", frame.t_s)
        if not self.initialised:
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
        """Locate the frame and add its fix; whether the fix passed the gate."""
        assert self.localizer is not None
        result = self.localizer.locate(frame, self.search_prior(frame.t_s))
        self.last_localizer_result = result
        if isinstance(result, NoFix):
            return False
        if not isinstance(result, VisionFix) or result.t_s != frame.t_s:
            raise InputError(
                f"localiser {self.localizer.name}: answer for frame t={frame.t_s} s is not a "
                "VisionFix/NoFix at the frame's capture time"
            )
        return self._add_vision(result).fused

    def _add_vision(self, fix: VisionFix) -> UpdateDiagnostics:
        att = self._inputs.attitude_at(fix.t_s)
        if att is None:
            raise InputError(f"vision fix at t={fix.t_s} s: no attitude sample at or before it")
        model, scale = self._vision_noise.fix(fix, att.yaw_rad, fix.t_s)
        yaw = att.yaw_rad if fix.yaw_rad is not None else None
        diag = self._measure(_Measurement(fix.t_s, SOURCE_VISION, model.z, model.R, yaw,
                                          gate_sigma=model.gate_sigma))
        self._vision_noise.fused(diag, scale)
        self._incorporate(fix.t_s)
        if diag.fused and fix.height_agl_m is not None:
            baro = self._baro_height_at(fix.t_s)
            if baro is not None:
                self._height_offset.add(baro, fix.height_agl_m)
        return diag

    # -- visual odometry -------------------------------------------------------------------------
    def _baro_height_at(self, t_s: float) -> float | None:
        air = self._inputs.held_at(t_s).air
        if air is None:
            return None
        return air.sample.alt_amsl_m - self.ground_elevation_amsl_m

    def odometry_height(self, t_s: float) -> tuple[float, float] | None:
        """As :meth:`fusion.navigator.Navigator.odometry_height`: the baro height at ``t_s``
        corrected by the fused vision fixes' solved heights, and its 1-sigma (m); ``None``
        before air data."""
        baro = self._baro_height_at(t_s)
        if baro is None:
            return None
        return self._height_offset.corrected(baro, self.config.sensors.height_sigma_m)

    def _odometry(self, frame: CameraFrame, measure: bool) -> None:
        """Pair the frame with the previous one and add the displacement between their capture
        times (``measure=False``: only keep the frame for the next pair). As the Navigator's."""
        assert self.odometer is not None
        att = self._inputs.attitude_at(frame.t_s)
        height = self.odometry_height(frame.t_s)
        if att is None or height is None or not height[0] > 0.0:
            self.odometer.reset()
            return
        if not measure:
            self.odometer.remember(frame, att, height[0])
            return
        motion = self.odometer.measure(frame, att, height[0])
        self.last_motion, self.last_odometry = motion, height
        if motion is None or motion.t0_s < self._times[0]:
            return  # (as the EKF: a pair older than the window is not measured)
        held = self._inputs.held_at(motion.t_s)
        if held.u is None or self._inputs.held_at(motion.t0_s).u is None:
            return
        air = self._inputs.increment(motion.t0_s, motion.t_s).air_ne_m
        model = self._vision_noise.displacement(motion, (float(air[0]), float(air[1]), 0), held.u,
                                                height[0], height[1])
        diag = self._measure(_Measurement(motion.t_s, SOURCE_ODOMETRY, model.z, model.R,
                                          displacement=model, t0_s=motion.t0_s))
        if diag.fused:  # (a rejected one leaves nothing to add)
            self._incorporate(motion.t_s)

    def _incorporate(self, t_s: float) -> None:
        """Bring the measurements just queued at ``t_s`` into the smoother (module docstring)."""
        if t_s >= self._times[-1] + MIN_GAP_S:
            self._close_keyframe(t_s)
        elif t_s <= self._times[-1]:
            self.flush()

    # -- gating and diagnostics ------------------------------------------------------------------
    def _measure(self, m: _Measurement) -> UpdateDiagnostics:
        """Compare ``m`` with the prediction at its time; queue it unless the gate rejects it."""
        gate_sigma = self.config.filter.gate_sigma
        if m.displacement is not None:  # at the interval's middle (its wind, bias and scale)
            assert m.t0_s is not None
            est, _ = self._predict(0.5 * (m.t0_s + m.t_s))
            h, H = m.displacement.h(est.x, None), m.displacement.jacobian(est.x, None)
            gate_sigma = m.displacement.gate_sigma or gate_sigma
        elif m.air_velocity is not None:
            est, _ = self._predict(m.t_s)
            h, (H,) = ground_velocity_error(est.x, m.air_velocity, np.zeros(2))
        else:
            est, _ = self._predict(m.t_s)
            gate_sigma = m.gate_sigma or gate_sigma
            z0 = np.zeros(m.z.shape[0])  # h − 0 = h (the yaw component comes wrapped)
            h, (H,) = absolute_fix_error(est.x, None, 0.0, z0, m.ahrs_yaw_rad)
        y = np.subtract(m.z, h)
        if y.shape[0] == 3:
            y[2] = wrap_pi(y[2])
        S = H @ est.covariance @ H.T + m.R
        ratio = gate_test_ratio(y, inverse_if_pd(S), gate_sigma)
        rejected = self.gate and not passes_gate(ratio)
        diag = diagnostics_record(m.t_s, m.source, m.z, m.R, y, S, ratio, rejected, not rejected)
        if not rejected:
            self._pending.append(m)
            if m.source in self._last_fused:
                self._last_fused[m.source] = max(self._last_fused[m.source], m.t_s)
        self._record_diag(diag)
        return diag

    def _record_diag(self, diag: UpdateDiagnostics) -> None:
        self._last_update = diag
        self._diagnostics.append(diag)

    # -- graph building --------------------------------------------------------------------------
    def _initialise(self, t_s: float, north_m: float, east_m: float, sigma_m: float, from_gps: bool) -> None:
        if self._inputs.held_at(t_s).u is None:
            raise InputError("initialise: needs an attitude and an air-data sample first")
        if self.initialised:  # restart: a fresh smoother (the old window is forgotten)
            self._smoother = self._make_smoother(self.config.smoother.lag_s)
            self._keyframes, self._times, self._pending = [], [], []
            self._graph_all, self._values_all = gtsam.NonlinearFactorGraph(), gtsam.Values()
        f, s = self.config.filter, self.config.sensors
        key = keyframe_key(0)
        x0 = np.array([north_m, east_m, 0.0, 0.0, 0.0, 1.0])
        bias_sigma = math.radians(f.initial_heading_bias_sigma_deg)
        P0 = initial_covariance(sigma_m, f.initial_wind_sigma_mps, bias_sigma, s.airspeed_scale_sigma)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(prior_factor(key, x0, P0))
        values.insert(key, x0)
        self._keyframes.append(_Keyframe(0, t_s, DeadReckoningIncrement.zero()))
        self._times.append(t_s)
        self._last_fused[SOURCE_GPS] = t_s if from_gps else -math.inf
        self._update(graph, values, {key: t_s}, t_s)

    def _close_keyframe(self, t_s: float) -> None:
        """Create the keyframe at ``t_s`` (dead reckoning and random walks from the newest one)."""
        prev = self._keyframes[-1]
        inc = self._inputs.increment(prev.t_s, t_s)
        k0, k1 = keyframe_key(prev.index), keyframe_key(prev.index + 1)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        x = self._estimate.atVector(k0)
        graph.add(process_factor(k0, k1, inc, self._noise, (float(x[2]), float(x[3]))))
        values.insert(k1, x - process_error(x, x, inc)[0])  # x dead-reckoned over the interval
        self._keyframes.append(_Keyframe(prev.index + 1, t_s, inc))
        self._times.append(t_s)
        self._update(graph, values, {k1: t_s}, t_s)

    def _measurement_factor(self, m: _Measurement) -> gtsam.NonlinearFactor:
        if m.displacement is not None:
            assert m.t0_s is not None
            j0, pieces = displacement_pieces(self._times, m.t0_s, m.t_s, self._inputs)
            keys = [keyframe_key(kf.index) for kf in self._keyframes[j0:j0 + len(pieces)]]
            return displacement_factor(keys, pieces, m.z, m.R, self.kernel)
        k = bisect.bisect_right(self._times, m.t_s) - 1
        kf = self._keyframes[k]
        k0 = keyframe_key(kf.index)
        if m.air_velocity is not None:
            return ground_velocity_factor(k0, m.air_velocity, m.z, m.R, self.kernel)
        cov = np.array(m.R, dtype=float)
        k1, alpha = None, 0.0
        if m.t_s > kf.t_s:
            nxt = self._keyframes[k + 1]
            alpha = (m.t_s - kf.t_s) / (nxt.t_s - kf.t_s)
            k1 = keyframe_key(nxt.index)
            cov[:2, :2] += bridge_covariance(alpha, nxt.increment)
        return absolute_fix_factor(k0, k1, alpha, m.z, cov, m.ahrs_yaw_rad, self.kernel)

    def _update(
        self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: Mapping[Any, float], t_s: float
    ) -> None:
        """One smoother update with ``graph`` plus every pending measurement whose interval is closed."""
        cutoff = t_s - self.config.smoother.lag_s
        keep: list[_Measurement] = []
        for m in self._pending:
            if m.t_s > self._times[-1]:
                keep.append(m)
            elif (k := bisect.bisect_right(self._times, m.t_first_s) - 1) < 0 or self._times[k] < cutoff:
                self.dropped_measurements += 1  # its keyframe leaves the window in this update
            else:
                graph.add(self._measurement_factor(m))
        self._pending = keep
        if graph.size() == 0 and values.size() == 0:
            return
        if self._record:
            self._graph_all.push_back(graph)
            self._values_all.insert(values)
        try:
            self._smoother.update(graph, values, stamps)
            self._estimate = self._smoother.calculateEstimate()
        except RuntimeError as exc:
            raise SmootherError(f"smoother: gtsam update at t={t_s} s failed: {exc}") from None
        self._estimate_cache.clear()
        alive = self._smoother.timestamps()
        while len(self._keyframes) > 1 and keyframe_key(self._keyframes[0].index) not in alive:
            self._keyframes.pop(0)
            self._times.pop(0)
        self._inputs.prune(self._times[0])

    # -- estimates -------------------------------------------------------------------------------
    def _keyframe_estimate(self, kf: _Keyframe) -> KeyframeEstimate:
        """A keyframe's estimate and 6×6 marginal (cached until the next update; read-only arrays)."""
        est = self._estimate_cache.get(kf.index)
        if est is None:
            key = keyframe_key(kf.index)
            try:
                if isinstance(self._smoother, gtsam.IncrementalFixedLagSmoother):
                    cov = np.asarray(self._smoother.marginalCovariance(key), dtype=float)
                else:
                    marginals = gtsam.Marginals(self._smoother.getFactors(), self._estimate)
                    cov = np.asarray(marginals.marginalCovariance(key), dtype=float)
            except RuntimeError as exc:
                raise SmootherError(f"smoother: marginal covariance failed: {exc}") from None
            x = np.array(self._estimate.atVector(key), dtype=float)
            if cov.shape != (6, 6) or not (np.all(np.isfinite(cov)) and np.all(np.isfinite(x))):
                raise SmootherError(f"smoother: estimate of keyframe {kf.index} (t={kf.t_s} s) is not finite")
            est = KeyframeEstimate(kf.index, kf.t_s, x, 0.5 * (cov + cov.T))
            self._estimate_cache[kf.index] = est
        return est

    def _predict(self, t_s: float) -> tuple[KeyframeEstimate, HeldInputs]:
        """State and covariance at ``t_s`` (interpolated or extrapolated, module doc), held inputs."""
        k = max(bisect.bisect_right(self._times, t_s) - 1, 0)
        kf = self._keyframe_estimate(self._keyframes[k])
        held = self._inputs.held_at(t_s)
        if k + 1 < len(self._keyframes) and t_s > kf.t_s:
            nxt = self._keyframes[k + 1]
            return interpolate(kf, self._keyframe_estimate(nxt), t_s, nxt.increment), held
        if t_s <= kf.t_s:
            return kf, held
        return extrapolate(kf, self._inputs.increment(kf.t_s, t_s)), held

    def _mode(self, t_s: float, eph_m: float) -> NavMode:
        cfg = self.config
        if eph_m > cfg.filter.lost_eph_m:
            return NavMode.LOST
        gps_valid = self._gps_ok and t_s - self._last_valid_gps_s <= cfg.gps.stale_after_s
        if gps_valid and t_s - self._last_fused[SOURCE_GPS] <= cfg.gps.stale_after_s:
            return NavMode.GPS
        if t_s - self._last_fused[SOURCE_VISION] <= cfg.filter.dead_reckoning_after_s:
            return NavMode.VISION
        return NavMode.DEAD_RECKONING

    def _make_solution(self) -> NavSolution:
        t = max(self.now_s, self._times[-1])
        kf, held = self._predict(t)
        P = kf.covariance[:2, :2]
        lat, lon, _ = self.ltp.geodetic_from_ned(float(kf.x[0]), float(kf.x[1]))
        vel = kf.wind_ne_mps
        if held.u is not None:
            u = held.u
            a = air_velocity_ne(u.tas_mps, u.pitch_rad, u.yaw_ahrs_rad)
            vel = ground_velocity_error(kf.x, a, np.zeros(2))[0]
        return NavSolution(
            t_s=t,
            lat_deg=float(lat),
            lon_deg=float(lon),
            north_m=float(kf.x[0]),
            east_m=float(kf.x[1]),
            covariance_ne=P,
            wind_n_mps=float(kf.wind_ne_mps[0]),
            wind_e_mps=float(kf.wind_ne_mps[1]),
            heading_bias_rad=float(kf.heading_bias_rad),
            mode=self._mode(t, horizontal_sigma_m(P)),
            alt_amsl_m=held.air.sample.alt_amsl_m if held.air is not None else math.nan,
            vel_n_mps=float(vel[0]),
            vel_e_mps=float(vel[1]),
            last_update=self._last_update,
        )
