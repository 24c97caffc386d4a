"""Measurement models of the navigation EKF: one per source, each giving ``(z, h(x), H, R)``.

Every model is a frozen dataclass holding its observation ``z`` and noise covariance ``R`` (in the
measurement's own order and units) and three methods over the EKF state ``x`` (order of
:data:`fusion.ekf.STATE_NAMES`) and the inputs ``u`` held at the measurement time:

- ``h(x, u)``          predicted observation,
- ``jacobian(x, u)``   ``H = dh/dx`` (m×6),
- ``residual(z, hx)``  ``z − hx`` with angle components wrapped to [−π, π).

:func:`linearise` returns the four as one tuple. ``fast_path`` (a class attribute) names the closed-form
kernel :meth:`fusion.ekf.Ekf.update` may use instead of the general matrix path: ``"position"``
(``H = [I₂ 0]``) and ``"pose"`` (``H`` rows ``e_north, e_east, −e_bias``, wrapped yaw residual); a
model that declares one promises exactly that ``h``, ``H`` and ``residual``. Sources:

===================  ================================  =====================================
 source               z                                 R
===================  ================================  =====================================
 ``vision``           (north_m, east_m[, yaw_rad])      the fix's own 2×2 or 3×3 covariance
 ``gps``              (north_m, east_m) in the map LTP  σ² I, σ = h_acc or HDOP × UERE
 ``gps_velocity``     (v_n, v_e) m/s                    σ_v² I
===================  ================================  =====================================

The vision yaw is the solved **true** yaw; the filter predicts it as ``ahrs_yaw − heading_bias``
(the AHRS yaw at the image's capture time is stored in the model), so ``H`` has −1 on the bias.

Input noise in measurements. The AHRS yaw noise and the airspeed noise are not states (see
:mod:`fusion.ekf`), so a measurement predicted from them carries their error: the vision yaw adds
the AHRS yaw variance, the GPS velocity adds the velocity error the airspeed and yaw noise cause.
Those errors are correlated over ``INPUT_CORRELATION_S``; measurements spaced ``Δt`` apart would
be fused as if independent, so that part of ``R`` is inflated by ``coth(Δt / 2τ)``
(:func:`correlated_inflation`), the variance factor under which equally spaced samples of a
first-order Gauss–Markov error average like independent ones (≈ 2τ/Δt for Δt ≪ τ, → 1 for
Δt ≫ τ). The vision fixes' own errors are correlated the same way (overlapping frames, a shared
attitude error): the navigator scales each fix's covariance by ``coth(Δt / 2τ_v)`` with
``τ_v = config.filter.vision_fix_correlation_s`` (``fix_inflation`` of
:func:`vision_fix_measurement`; docs/fusion.md).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from fusion.config import GpsConfig, SensorConfig
from fusion.ekf import INPUT_CORRELATION_S, IX_BIAS, IX_SCALE, STATE_DIM, ProcessInputs
from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.rotations import wrap_pi
from fusion.types import FloatArray, FrameMotion, GpsSample, VisionFix

ASSUMED_HDOP = 2.0
"""HDOP assumed for a GPS sample that reports neither ``h_acc_m`` nor ``hdop`` (conservative)."""
GPS_VELOCITY_SIGMA_MPS = 0.5
"""1-σ per-axis GPS velocity error (GpsSample carries no velocity accuracy)."""

SOURCE_VISION = "vision"
SOURCE_GPS = "gps"
SOURCE_GPS_VELOCITY = "gps_velocity"
SOURCE_VISION_RESET = "vision_reset"
SOURCE_GPS_RESET = "gps_reset"
SOURCE_ODOMETRY = "vision_odometry"


def _frozen(a: FloatArray) -> FloatArray:
    a.setflags(write=False)
    return a


_PACK_PAIR = struct.Struct("2d").pack


def _frozen_pair(a: float, b: float) -> FloatArray:
    """The read-only float64 vector ``(a, b)`` (one numpy call: a view of packed bytes)."""
    return np.frombuffer(_PACK_PAIR(a, b))


_H_POSITION = _frozen(np.eye(2, STATE_DIM))
_H_POSE = _frozen(np.array([[1.0, 0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0, 0], [0, 0, 0, 0, -1.0, 0]]))


class MeasurementModel(Protocol):
    """What :meth:`fusion.ekf.Ekf.update` needs from a measurement (read-only attributes)."""

    @property
    def t_s(self) -> float: ...

    @property
    def source(self) -> str: ...

    @property
    def z(self) -> FloatArray: ...

    @property
    def R(self) -> FloatArray: ...

    def h(self, x: FloatArray, u: ProcessInputs | None) -> FloatArray: ...

    def jacobian(self, x: FloatArray, u: ProcessInputs | None) -> FloatArray: ...

    def residual(self, z: FloatArray, hx: FloatArray) -> FloatArray: ...


@dataclass(frozen=True, slots=True, eq=False)
class PositionMeasurement:
    """A horizontal position ``z = (north_m, east_m)`` with 2×2 covariance ``R`` (m²).

    ``gate_sigma`` > 0 gates this measurement instead of the filter's own gate (e.g. a matcher's
    retry fix, ``filter.retry_gate_sigma``); 0: the filter's."""

    t_s: float
    source: str
    z: FloatArray
    R: FloatArray
    gate_sigma: float = 0.0
    position_only: ClassVar[bool] = True
    fast_path: ClassVar[str] = "position"

    def h(self, x: FloatArray, u: ProcessInputs | None) -> FloatArray:
        return x[:2].copy()

    def jacobian(self, x: FloatArray, u: ProcessInputs | None) -> FloatArray:
        return _H_POSITION

    def residual(self, z: FloatArray, hx: FloatArray) -> FloatArray:
        return np.subtract(z, hx)


@dataclass(frozen=True, slots=True, eq=False)
class PoseMeasurement:
    """Position and true yaw ``z = (north_m, east_m, yaw_rad)`` with a joint 3×3 ``R``.

    ``ahrs_yaw_rad`` is the AHRS yaw at the measurement time; ``h = (n, e, ahrs_yaw − bias)``.
    ``gate_sigma`` as for :class:`PositionMeasurement`.
    """

    t_s: float
    source: str
    z: FloatArray
    R: FloatArray
    ahrs_yaw_rad: float
    gate_sigma: float = 0.0
    fast_path: ClassVar[str] = "pose"

    def h(self, x: FloatArray, u: ProcessInputs | None) -> FloatArray:
        return np.array([x[0], x[1], wrap_pi(self.ahrs_yaw_rad - x[IX_BIAS])])

    def jacobian(self, x: FloatArray, u: ProcessInputs | None) -> FloatArray:
        return _H_POSE

    def residual(self, z: FloatArray, hx: FloatArray) -> FloatArray:
        r = np.subtract(z, hx)
        r[2] = wrap_pi(r[2])
        return r


@dataclass(frozen=True, slots=True, eq=False)
class VelocityMeasurement:
    """A horizontal ground velocity ``z = (v_n, v_e)`` (m/s), predicted from airspeed, yaw, wind."""

    t_s: float
    source: str
    z: FloatArray
    R: FloatArray

    @staticmethod
    def _need(u: ProcessInputs | None) -> ProcessInputs:
        if u is None:
            raise InputError("velocity measurement: no attitude/air-data inputs to predict it")
        return u

    def h(self, x: FloatArray, u: ProcessInputs | None) -> FloatArray:
        u = self._need(u)
        psi = u.yaw_ahrs_rad - x[IX_BIAS]
        a = x[IX_SCALE] * u.tas_mps * math.cos(u.pitch_rad)
        return np.array([a * math.cos(psi) + x[2], a * math.sin(psi) + x[3]])

    def jacobian(self, x: FloatArray, u: ProcessInputs | None) -> FloatArray:
        u = self._need(u)
        psi = u.yaw_ahrs_rad - x[IX_BIAS]
        vh = u.tas_mps * math.cos(u.pitch_rad)
        c, s = math.cos(psi), math.sin(psi)
        H = np.zeros((2, STATE_DIM))
        H[0, 2] = H[1, 3] = 1.0
        H[0, IX_BIAS] = x[IX_SCALE] * vh * s
        H[1, IX_BIAS] = -x[IX_SCALE] * vh * c
        H[0, IX_SCALE] = vh * c
        H[1, IX_SCALE] = vh * s
        return H

    def residual(self, z: FloatArray, hx: FloatArray) -> FloatArray:
        return np.subtract(z, hx)


@dataclass(frozen=True, slots=True, eq=False)
class DisplacementMeasurement:
    """The camera's horizontal displacement over ``[t_s − dt_s, t_s]`` from visual odometry.

    ``z = (d_n, d_e)`` (m) along the axes of the AHRS yaw at the interval's start
    (:class:`fusion.types.FrameMotion`). ``air_disp_m`` is the filter's air displacement over the
    interval along the AHRS yaw, unscaled (:meth:`fusion.history.Timeline.air_displacement`).
    The true ground displacement is ``s·Rot(ψ_ahrs − b)·air + w·dt``; seen along the AHRS axes it
    is rotated by ``+b``, so ``h(x) = s·air_disp + Rot(b)·w·dt`` — it observes the wind (and the
    airspeed scale and heading bias through it), not the position. ``gate_sigma`` as for
    :class:`PositionMeasurement` (``filter.odometry_gate_sigma``).
    """

    t_s: float
    source: str
    z: FloatArray
    R: FloatArray
    air_disp_m: FloatArray
    dt_s: float
    gate_sigma: float = 0.0

    def h(self, x: FloatArray, u: ProcessInputs | None) -> FloatArray:
        c, s = math.cos(x[IX_BIAS]), math.sin(x[IX_BIAS])
        wn, we = x[2] * self.dt_s, x[3] * self.dt_s
        a = self.air_disp_m * x[IX_SCALE]
        return np.array([a[0] + c * wn - s * we, a[1] + s * wn + c * we])

    def jacobian(self, x: FloatArray, u: ProcessInputs | None) -> FloatArray:
        c, s = math.cos(x[IX_BIAS]), math.sin(x[IX_BIAS])
        dt, wn, we = self.dt_s, x[2], x[3]
        H = np.zeros((2, STATE_DIM))
        H[0, 2], H[0, 3] = c * dt, -s * dt
        H[1, 2], H[1, 3] = s * dt, c * dt
        H[0, IX_BIAS] = (-s * wn - c * we) * dt
        H[1, IX_BIAS] = (c * wn - s * we) * dt
        H[0, IX_SCALE], H[1, IX_SCALE] = self.air_disp_m[0], self.air_disp_m[1]
        return H

    def residual(self, z: FloatArray, hx: FloatArray) -> FloatArray:
        return np.subtract(z, hx)


AnyMeasurement = PositionMeasurement | PoseMeasurement | VelocityMeasurement | DisplacementMeasurement

_NEW = object.__new__
_PM_SET = tuple(getattr(PositionMeasurement, f).__set__
                for f in ("t_s", "source", "z", "R", "gate_sigma"))


def position_measurement(t_s: float, source: str, z: FloatArray, R: FloatArray) -> PositionMeasurement:
    """``PositionMeasurement(t_s, source, z, R)`` built by setting its slots directly.

    The frozen dataclass ``__init__`` costs about twice as much, a tenth of a filter step
    (``fbnav bench filter``); ``tests/test_ekf_split.py`` checks both give equal fields.
    """
    m = _NEW(PositionMeasurement)
    st, ss, sz, sr, sg = _PM_SET
    st(m, t_s)
    ss(m, source)
    sz(m, z)
    sr(m, R)
    sg(m, 0.0)
    return m


def linearise(
    model: MeasurementModel, x: FloatArray, u: ProcessInputs | None
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(z, h(x), H, R)`` of ``model`` at state ``x``."""
    return model.z, model.h(x, u), model.jacobian(x, u), model.R


# --------------------------------------------------------------------------------------------------
# Constructors per source
# --------------------------------------------------------------------------------------------------


def correlated_inflation(interval_s: float, correlation_s: float = INPUT_CORRELATION_S) -> float:
    """``coth(Δt / 2τ)`` (≥ 1; 1 for the first sample, ``interval_s = inf``), see module doc."""
    if not interval_s > 0.0:
        raise InputError(f"measurement interval {interval_s} s must be positive")
    r = interval_s / (2.0 * correlation_s)
    return 1.0 if r > 20.0 else 1.0 / math.tanh(r)


def input_velocity_covariance(u: ProcessInputs, sensors: SensorConfig) -> FloatArray:
    """2×2 covariance (m²/s²) of the predicted ground velocity from airspeed and AHRS yaw noise.

    Evaluated along the uncorrected AHRS yaw with unit airspeed scale, so it depends on the inputs
    only (a few degrees of bias or percent of scale do not matter for a noise level, and the
    measurement stays the same when it is re-applied on a replay).
    """
    along = np.array([math.cos(u.yaw_ahrs_rad), math.sin(u.yaw_ahrs_rad)])
    cross = np.array([-along[1], along[0]])
    cos_pitch = math.cos(u.pitch_rad)
    var_along = (cos_pitch * sensors.airspeed_sigma_mps) ** 2
    var_cross = (cos_pitch * u.tas_mps * math.radians(sensors.yaw_sigma_deg)) ** 2
    return var_along * np.outer(along, along) + var_cross * np.outer(cross, cross)


def vision_fix_measurement(
    fix: VisionFix, ahrs_yaw_rad: float, ahrs_yaw_var_rad2: float = 0.0, fix_inflation: float = 1.0
) -> PositionMeasurement | PoseMeasurement:
    """The joint N/E/yaw measurement of a fix (3×3 ``R``) or its N/E measurement when yaw is absent.

    ``ahrs_yaw_rad`` is the (uncorrected) AHRS yaw at the fix's capture time ``fix.t_s``;
    ``ahrs_yaw_var_rad2`` its error variance (already inflated for correlation), added to the
    yaw variance of ``R`` because ``h`` is computed from it. ``fix_inflation`` (> 0) scales the
    fix's own covariance first: :func:`correlated_inflation` of the interval to the previous fix
    when fix errors are modelled as correlated (``filter.vision_fix_correlation_s``) times the
    adaptive scale (below 1 only with ``filter.adaptive_fix_min_scale`` < 1).
    """
    if not (math.isfinite(fix_inflation) and fix_inflation > 0.0):
        raise InputError(f"vision fix at t={fix.t_s}: covariance factor {fix_inflation} must be > 0")
    cov = fix.covariance if fix_inflation == 1.0 else fix.covariance * fix_inflation
    if fix.yaw_rad is None:
        return position_measurement(fix.t_s, SOURCE_VISION, _frozen_pair(fix.north_m, fix.east_m),
                                    cov)
    if not (math.isfinite(ahrs_yaw_rad) and math.isfinite(ahrs_yaw_var_rad2)):
        raise InputError(f"vision fix at t={fix.t_s}: AHRS yaw {ahrs_yaw_rad} is not finite")
    if ahrs_yaw_var_rad2 < 0.0:
        raise InputError(f"vision fix at t={fix.t_s}: negative AHRS yaw variance")
    z = np.array([fix.north_m, fix.east_m, wrap_pi(fix.yaw_rad)])
    R = np.array(cov, dtype=float)
    R[2, 2] += ahrs_yaw_var_rad2
    return PoseMeasurement(fix.t_s, SOURCE_VISION, _frozen(z), _frozen(R), float(ahrs_yaw_rad))


def gps_horizontal_sigma_m(sample: GpsSample, gps: GpsConfig) -> float:
    """1-σ horizontal GPS error (m): ``h_acc_m`` when reported, else HDOP × UERE.

    Without either, ``ASSUMED_HDOP`` × UERE (a documented, conservative assumption).
    """
    if sample.h_acc_m is not None:
        return float(sample.h_acc_m)
    hdop = sample.hdop if sample.hdop is not None else ASSUMED_HDOP
    return float(hdop * gps.uere_m)


def gps_position_measurement(
    sample: GpsSample, ltp: LocalTangentPlane, gps: GpsConfig
) -> PositionMeasurement:
    """GPS lat/lon converted to the map's NED frame (pymap3d), ``R = σ² I`` (see above)."""
    n, e, _ = ltp.ned_from_geodetic(sample.lat_deg, sample.lon_deg)
    z = np.array([float(n), float(e)])
    if not np.all(np.isfinite(z)):
        raise InputError(f"GPS sample at t={sample.t_s}: position not convertible to the map frame")
    sigma = gps_horizontal_sigma_m(sample, gps)
    return PositionMeasurement(sample.t_s, SOURCE_GPS, _frozen(z), _frozen(np.eye(2) * sigma * sigma))


def gps_velocity_measurement(
    sample: GpsSample,
    input_cov: FloatArray | None = None,
    sigma_mps: float = GPS_VELOCITY_SIGMA_MPS,
) -> VelocityMeasurement | None:
    """The GPS ground velocity as a measurement, or ``None`` when the sample carries none.

    ``R = σ² I + input_cov``; pass :func:`input_velocity_covariance` (times
    :func:`correlated_inflation`) as ``input_cov`` for the prediction's own input noise.
    """
    if sample.vel_n_mps is None or sample.vel_e_mps is None:
        return None
    if not (math.isfinite(sigma_mps) and sigma_mps > 0.0):
        raise InputError(f"GPS velocity sigma {sigma_mps} m/s must be positive")
    z = np.array([sample.vel_n_mps, sample.vel_e_mps])
    R = np.eye(2) * sigma_mps * sigma_mps
    if input_cov is not None:
        R = R + np.asarray(input_cov, dtype=float)
    return VelocityMeasurement(sample.t_s, SOURCE_GPS_VELOCITY, _frozen(z), _frozen(R))


def displacement_measurement(
    motion: FrameMotion,
    air: tuple[float, float, int],
    input_cov: FloatArray,
    yaw_sigma_rad: float,
    height_agl_m: float,
    height_sigma_m: float,
    gate_sigma: float = 0.0,
) -> DisplacementMeasurement:
    """The visual odometry's displacement as a measurement, with the noise its prediction adds.

    ``air`` is :meth:`fusion.history.Timeline.air_displacement` over the motion's interval.
    ``R`` = the odometer's image-measurement covariance, plus:

    - ``dt² · input_cov``: the airspeed and AHRS yaw noise in the predicted air displacement —
      pass :func:`input_velocity_covariance` times :func:`correlated_inflation` (those errors
      are correlated over ``τ``, so consecutive displacements must not average them away, as
      for the GPS velocity);
    - ``(|d| σ_yaw)²`` across the displacement: the start frame's AHRS yaw noise, which orients
      it;
    - ``d dᵀ (σ_h / h)²``: the height's relative error scales the whole displacement (a baro
      error is constant, so the navigator corrects the height from the vision fixes and passes
      what is left as ``height_sigma_m``).
    """
    n_air, e_air, _ = air
    dt = motion.t_s - motion.t0_s
    z = np.array([motion.d_north_m, motion.d_east_m])
    a = np.array([n_air, e_air])
    R = np.array(motion.covariance, dtype=float, copy=True) + dt * dt * np.asarray(input_cov)
    norm = math.hypot(z[0], z[1])
    if norm > 0.0:
        across = np.array([-z[1], z[0]]) / norm
        R += np.outer(across, across) * (norm * yaw_sigma_rad) ** 2
    R += np.outer(z, z) * (height_sigma_m / height_agl_m) ** 2
    R = 0.5 * (R + R.T)
    return DisplacementMeasurement(motion.t_s, SOURCE_ODOMETRY, _frozen(z), _frozen(R),
                                   _frozen(a), dt, gate_sigma)
