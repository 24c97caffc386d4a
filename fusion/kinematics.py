"""Air data and airspeed-heading dead-reckoning kinematics (pure functions, SI units).

- Air density from the ICAO International Standard Atmosphere (troposphere, below 11 km).
- Equivalent airspeed (what the autopilot reports) -> true airspeed: ``tas = eas * sqrt(rho0 / rho)``.
- Air velocity in NED from true airspeed along the body x axis projected with yaw and pitch
  (the flight path is approximated by the attitude: no angle of attack or sideslip model).
- Ground velocity = air velocity + wind, where wind is the **air-mass velocity in NED** (the
  direction it blows towards).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

ISA_RHO0_KG_M3 = 1.225
"""Sea-level density of the standard atmosphere."""
ISA_T0_K = 288.15
ISA_LAPSE_K_PER_M = 0.0065
ISA_G_MPS2 = 9.80665
ISA_R_J_PER_KG_K = 287.05287
_ISA_EXPONENT = ISA_G_MPS2 / (ISA_R_J_PER_KG_K * ISA_LAPSE_K_PER_M) - 1.0  # ~4.2559


def air_density_kg_m3(alt_amsl_m: ArrayLike) -> FloatArray:
    """ISA air density at a pressure altitude (metres AMSL), valid from -500 m to 11 km."""
    h = np.clip(np.asarray(alt_amsl_m, dtype=float), -500.0, 11000.0)
    return ISA_RHO0_KG_M3 * (1.0 - ISA_LAPSE_K_PER_M * h / ISA_T0_K) ** _ISA_EXPONENT


def tas_from_eas(eas_mps: ArrayLike, alt_amsl_m: ArrayLike) -> FloatArray:
    """True airspeed (m/s) from equivalent airspeed (m/s) at a pressure altitude (m AMSL)."""
    return np.asarray(eas_mps, dtype=float) * np.sqrt(ISA_RHO0_KG_M3 / air_density_kg_m3(alt_amsl_m))


def eas_from_tas(tas_mps: ArrayLike, alt_amsl_m: ArrayLike) -> FloatArray:
    """Inverse of :func:`tas_from_eas`."""
    return np.asarray(tas_mps, dtype=float) * np.sqrt(air_density_kg_m3(alt_amsl_m) / ISA_RHO0_KG_M3)


def air_velocity_ned(
    tas_mps: ArrayLike, yaw_rad: ArrayLike, pitch_rad: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Air-relative velocity ``(v_n, v_e, v_d)`` in m/s: true airspeed along yaw and pitch."""
    v = np.asarray(tas_mps, dtype=float)
    psi = np.asarray(yaw_rad, dtype=float)
    theta = np.asarray(pitch_rad, dtype=float)
    horizontal = v * np.cos(theta)
    return horizontal * np.cos(psi), horizontal * np.sin(psi), -v * np.sin(theta)


def ground_velocity_ne(
    tas_mps: ArrayLike,
    yaw_rad: ArrayLike,
    pitch_rad: ArrayLike,
    wind_n_mps: ArrayLike,
    wind_e_mps: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Horizontal ground velocity ``(v_n, v_e)`` = air velocity + wind (air-mass velocity, NED)."""
    vn, ve, _ = air_velocity_ned(tas_mps, yaw_rad, pitch_rad)
    return vn + np.asarray(wind_n_mps, dtype=float), ve + np.asarray(wind_e_mps, dtype=float)


def dead_reckon(
    t_s: ArrayLike,
    tas_mps: ArrayLike,
    yaw_rad: ArrayLike,
    pitch_rad: ArrayLike,
    wind_n_mps: ArrayLike = 0.0,
    wind_e_mps: ArrayLike = 0.0,
    north0_m: float = 0.0,
    east0_m: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """Integrate ground velocity over sample times (trapezoidal rule) from ``(north0, east0)``.

    All arrays are per sample (wind may be scalar). Yaw is unwrapped before any interpolation is
    needed, so a ±pi crossing does not produce a spurious turn. Returns ``(north_m, east_m)``
    arrays of the same length as ``t_s``.
    """
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise ValueError("dead_reckon: t_s must be a non-empty 1-D array")
    if np.any(np.diff(t) < 0):
        raise ValueError("dead_reckon: t_s must be non-decreasing")
    vn, ve = ground_velocity_ne(
        tas_mps, np.unwrap(np.asarray(yaw_rad, dtype=float)), pitch_rad, wind_n_mps, wind_e_mps
    )
    vn = np.broadcast_to(vn, t.shape)
    ve = np.broadcast_to(ve, t.shape)
    dt = np.diff(t)
    north = np.concatenate([[0.0], np.cumsum(0.5 * (vn[1:] + vn[:-1]) * dt)]) + north0_m
    east = np.concatenate([[0.0], np.cumsum(0.5 * (ve[1:] + ve[:-1]) * dt)]) + east0_m
    return north, east


def wind_ne_from_mavlink(direction_from_deg: float, speed_mps: float) -> tuple[float, float]:
    """Air-mass velocity (N, E) in m/s from MAVLink's WIND message (direction it comes *from*).

    ``WIND.direction`` is the compass direction the wind blows from (degrees) and ``WIND.speed``
    its speed; fbnav's wind is the velocity the air mass moves with (towards), so the vector is
    reversed: ``(-speed cos(dir), -speed sin(dir))``.
    """
    d = np.deg2rad(direction_from_deg)
    return float(-speed_mps * np.cos(d)), float(-speed_mps * np.sin(d))
