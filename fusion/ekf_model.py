"""The navigation EKF's state layout and process model, written plainly (no speed tricks).

State (indices are the ``IX_*`` constants; local NED frame of the map) and the process model are
documented in :mod:`fusion.ekf`. This module is the reference the fast scalar kernels
(:mod:`fusion.ekf_kernels`), the filterpy reference and the smoother are checked against:
:func:`predict_state`, its analytic Jacobian :func:`process_jacobian`, and the process noise
:func:`process_noise_matrix` built from :class:`ProcessNoise` (continuous-time densities derived
from the documented sensor errors in :class:`fusion.config.SensorConfig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fusion.config import SensorConfig
from fusion.kinematics import ground_velocity_ne
from fusion.types import FloatArray

IX_NORTH, IX_EAST, IX_WIND_N, IX_WIND_E, IX_BIAS, IX_SCALE = range(6)
STATE_DIM = 6
STATE_NAMES = (
    "north_m",
    "east_m",
    "wind_n_mps",
    "wind_e_mps",
    "heading_bias_rad",
    "airspeed_scale",
)

INPUT_CORRELATION_S = 0.1
"""Correlation time τ of the airspeed and yaw input errors (seconds), see :mod:`fusion.ekf`: the
default of ``config.filter.input_correlation_s`` (the navigator and the smoother pass the
configured value)."""

MIN_VARIANCE = np.array([1e-6, 1e-6, 1e-8, 1e-8, 1e-12, 1e-12])
"""Per-state variance floor of the covariance repair (m², m², (m/s)², (m/s)², rad², 1)."""
MAX_VARIANCE = np.array([1e12, 1e12, 1e4, 1e4, math.pi**2, 1.0])
"""Per-state variance ceiling: rows/columns above it are scaled down (keeps P finite)."""
SCALE_LIMITS = (0.5, 2.0)
"""The airspeed scale is clamped into this range after an update (a physical sanity limit)."""


@dataclass(frozen=True, slots=True)
class ProcessInputs:
    """The inputs held over one prediction step.

    ``tas_mps`` is the measured true airspeed (already converted from EAS with the baro altitude),
    ``pitch_rad`` and ``yaw_ahrs_rad`` the AHRS attitude (radians, aerospace ZYX, yaw uncorrected).
    """

    tas_mps: float
    pitch_rad: float
    yaw_ahrs_rad: float


@dataclass(frozen=True, slots=True)
class ProcessNoise:
    """Continuous-time noise densities of the process model (see :mod:`fusion.ekf`).

    ``airspeed_psd`` (m/s)²·s and ``yaw_psd`` rad²·s are the input-error densities ``2 σ² τ``;
    ``wind_psd`` (m/s)²/s, ``heading_bias_psd`` rad²/s and ``airspeed_scale_psd`` 1/s are random
    walk densities of the states; ``gust_psd_per_wind2`` (1/s) adds the gusts' density
    ``2 (I |w|)² / τ_g`` for a mean wind ``|w|`` (turbulence intensity ``I``, gust correlation
    time ``τ_g``): :meth:`wind_psd_at`.
    """

    airspeed_psd: float
    yaw_psd: float
    wind_psd: float
    heading_bias_psd: float
    airspeed_scale_psd: float
    gust_psd_per_wind2: float = 0.0

    def wind_psd_at(self, wind_n_mps: float, wind_e_mps: float) -> float:
        """Wind random-walk density (m/s)²/s at the estimated wind (m/s, NED)."""
        return self.wind_psd + self.gust_psd_per_wind2 * (wind_n_mps * wind_n_mps
                                                          + wind_e_mps * wind_e_mps)

    @classmethod
    def from_config(cls, sensors: SensorConfig, correlation_s: float = INPUT_CORRELATION_S) -> ProcessNoise:
        """The documented mapping from the configured 1-σ sensor errors."""
        yaw_sigma = math.radians(sensors.yaw_sigma_deg)
        return cls(
            airspeed_psd=2.0 * sensors.airspeed_sigma_mps**2 * correlation_s,
            yaw_psd=2.0 * yaw_sigma**2 * correlation_s,
            wind_psd=sensors.wind_rw_mps_per_sqrt_s**2,
            heading_bias_psd=math.radians(sensors.heading_bias_rw_deg_per_min) ** 2 / 60.0,
            airspeed_scale_psd=(sensors.airspeed_scale_sigma / 10.0) ** 2 / 60.0,
            gust_psd_per_wind2=2.0 * sensors.turbulence_intensity**2 / sensors.gust_correlation_s,
        )


# --------------------------------------------------------------------------------------------------
# The process model, written plainly (the reference that tests and filterpy_ref use)
# --------------------------------------------------------------------------------------------------


def ground_velocity(x: FloatArray, u: ProcessInputs) -> tuple[float, float]:
    """Predicted ground velocity ``(v_n, v_e)`` in m/s of state ``x`` under inputs ``u``."""
    vn, ve = ground_velocity_ne(
        x[IX_SCALE] * u.tas_mps,
        u.yaw_ahrs_rad - x[IX_BIAS],
        u.pitch_rad,
        x[IX_WIND_N],
        x[IX_WIND_E],
    )
    return float(vn), float(ve)


def predict_state(x: FloatArray, u: ProcessInputs, dt_s: float) -> FloatArray:
    """The state after ``dt_s`` seconds (Euler step of the module's process model)."""
    vn, ve = ground_velocity(x, u)
    out = np.array(x, dtype=float, copy=True)
    out[IX_NORTH] += vn * dt_s
    out[IX_EAST] += ve * dt_s
    return out


def process_jacobian(x: FloatArray, u: ProcessInputs, dt_s: float) -> FloatArray:
    """``F = d predict_state / d x`` (6×6, analytic)."""
    psi = u.yaw_ahrs_rad - x[IX_BIAS]
    vh = u.tas_mps * math.cos(u.pitch_rad)
    F = np.eye(STATE_DIM)
    F[IX_NORTH, IX_WIND_N] = dt_s
    F[IX_EAST, IX_WIND_E] = dt_s
    F[IX_NORTH, IX_BIAS] = x[IX_SCALE] * vh * math.sin(psi) * dt_s
    F[IX_EAST, IX_BIAS] = -x[IX_SCALE] * vh * math.cos(psi) * dt_s
    F[IX_NORTH, IX_SCALE] = vh * math.cos(psi) * dt_s
    F[IX_EAST, IX_SCALE] = vh * math.sin(psi) * dt_s
    return F


def process_noise_matrix(x: FloatArray, u: ProcessInputs, dt_s: float, noise: ProcessNoise) -> FloatArray:
    """``Q`` (6×6) of one step: ``dt · G Qc Gᵀ``, the along/cross-track mapping documented above."""
    psi = u.yaw_ahrs_rad - x[IX_BIAS]
    along = np.array([math.cos(psi), math.sin(psi)])
    cross = np.array([-math.sin(psi), math.cos(psi)])
    s_cos = x[IX_SCALE] * math.cos(u.pitch_rad)
    q_along = noise.airspeed_psd * s_cos**2
    q_cross = noise.yaw_psd * (s_cos * u.tas_mps) ** 2
    Q = np.zeros((STATE_DIM, STATE_DIM))
    Q[:2, :2] = q_along * np.outer(along, along) + q_cross * np.outer(cross, cross)
    Q[IX_WIND_N, IX_WIND_N] = Q[IX_WIND_E, IX_WIND_E] = noise.wind_psd_at(x[IX_WIND_N], x[IX_WIND_E])
    Q[IX_BIAS, IX_BIAS] = noise.heading_bias_psd
    Q[IX_SCALE, IX_SCALE] = noise.airspeed_scale_psd
    return Q * dt_s


def initial_covariance(
    position_sigma_m: float, wind_sigma_mps: float, bias_sigma_rad: float, scale_sigma: float
) -> FloatArray:
    """Diagonal initial covariance from 1-σ values (zeros are floored to ``MIN_VARIANCE``)."""
    sigmas = [position_sigma_m, position_sigma_m, wind_sigma_mps, wind_sigma_mps]
    var = np.array([*sigmas, bias_sigma_rad, scale_sigma]) ** 2
    return np.diag(np.maximum(var, MIN_VARIANCE))
