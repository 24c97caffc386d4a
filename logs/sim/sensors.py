"""Simulated autopilot sensors as an ArduPlane telemetry link carries them.

Clocks: the trajectory's ``t_s`` is the autopilot **boot clock** (seconds since boot, >= 0). A
sample's ``t_s`` is the time the autopilot stamped and sent it on that clock; the ``*_rx_s`` arrays
are the ground station's receive times on the same clock (send time + radio latency with jitter,
first-in first-out over all streams, so increasing in send order). Positions are metres in the
map's local NED frame (:class:`fusion.geodesy.LocalTangentPlane`); angles radians unless ``_deg``.

Every value is quantised to its MAVLink encoding (float32, ms or µs times, 1e-7 deg, mm, cm/s,
cdeg), so a tlog written from these samples carries exactly these samples. Lat/lon are chosen so
that ``ltp.ned_from_geodetic(lat, lon, alt_amsl_m)`` gives back the local north/east (Earth
curvature is solved for, not ignored).

Error models (truth = the trajectory interpolated at the sample time, yaw and roll unwrapped):

- roll/pitch = truth + first-order Gauss-Markov bias + white noise; body rates from the Euler rates
  plus white noise.
- yaw = truth + drift + white noise. The drift is 0 while GPS aids the AHRS; from
  ``gps_denied_from_s`` it is a random walk (variance grows linearly); after
  ``gps_denied_until_s`` it decays back to 0 with ``yaw_realign_tau_s``.
- VFR_HUD heading = floor of the AHRS yaw in degrees, 0..359 (ArduPilot's ``yaw_sensor / 100``).
- airspeed = EAS of the true airspeed at the true altitude x ``airspeed_scale`` + white noise.
- baro altitude = truth + offset + linear drift since boot + white noise; relative altitude is the
  baro altitude above home (the offset cancels there, the drift does not).
- GPS = truth + Gauss-Markov (N, E, D) + white noise at 5 Hz (boot time > 0: ``time_usec`` 0
  reads as "no time"); during denial no fixes (see ``gps_denied_behaviour``).
- GLOBAL_POSITION_INT = the autopilot's own estimate: a GPS-smoothed track while a fix is fresh,
  otherwise dead reckoning from its measured airspeed and AHRS yaw **without wind** (it drifts).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sized
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.errors import ConfigError, InputError
from fusion.geodesy import LocalTangentPlane
from fusion.kinematics import air_velocity_ned, eas_from_tas, tas_from_eas
from fusion.types import AirDataSample, AttitudeSample, GlobalPositionSample, GpsSample
from logs.mavlink_fields import gps_sample_from_gps_raw_int

FloatArray = NDArray[np.float64]

STREAM_ORDER = ("heartbeat", "system_time", "attitude", "air", "gps", "global_position")
"""Link order of messages sent at the same instant (ties on the FIFO radio link)."""
GPS_DENIED_BEHAVIOURS = ("no_fix", "silent")
UINT16_UNKNOWN = 65535
_MS, _US = 1e3, 1e6  # ticks per second of MAVLink ms and µs time fields


def _f(default: Any, doc: str, unit: str, **limits: Any) -> Any:
    return field(default=default, metadata={"doc": doc, "unit": unit, **limits})


@dataclass(frozen=True, slots=True)
class SensorSpec:
    """Error levels, rates and link properties of the simulated autopilot (see module docstring).

    1-sigma values throughout; each field's doc, unit and range are in its ``metadata``.
    """

    attitude_noise_deg: float = _f(0.5, "roll/pitch white noise", "deg", min=0.0)
    attitude_bias_sigma_deg: float = _f(0.5, "roll/pitch Gauss-Markov bias", "deg", min=0.0)
    attitude_bias_tau_s: float = _f(120.0, "roll/pitch bias time constant", "s", gt=0.0)
    gyro_noise_dps: float = _f(0.2, "body-rate white noise", "deg/s", min=0.0)
    yaw_noise_deg: float = _f(2.5, "AHRS yaw white noise (no compass)", "deg", min=0.0)
    yaw_drift_deg_per_min: float = _f(1.0, "yaw random walk from GPS loss: sigma after one minute "
                                      "(grows as sqrt(t))", "deg/sqrt(min)", min=0.0)
    yaw_realign_tau_s: float = _f(30.0, "decay of the yaw drift once GPS is back", "s", gt=0.0)
    airspeed_scale: float = _f(1.03, "reported airspeed / true EAS", "", gt=0.5, max=1.5)
    airspeed_noise_mps: float = _f(0.7, "airspeed white noise", "m/s", min=0.0)
    baro_offset_m: float = _f(3.0, "baro AMSL altitude offset (constant)", "m")
    baro_drift_m_per_min: float = _f(0.1, "baro drift rate since boot (weather)", "m/min")
    baro_noise_m: float = _f(0.3, "baro white noise", "m", min=0.0)
    throttle_pct: int = _f(55, "VFR_HUD throttle (no engine model)", "%", min=0, max=100)
    gps_markov_sigma_m: float = _f(1.5, "GPS Gauss-Markov error per horizontal axis", "m", min=0.0)
    gps_markov_tau_s: float = _f(30.0, "GPS Gauss-Markov time constant (N, E, D)", "s", gt=0.0)
    gps_vertical_sigma_m: float = _f(3.0, "GPS vertical Gauss-Markov error", "m", min=0.0)
    gps_white_noise_m: float = _f(0.3, "GPS white position noise per axis", "m", min=0.0)
    gps_velocity_noise_mps: float = _f(0.1, "GPS velocity noise per axis", "m/s", min=0.0)
    gps_hdop: float = _f(0.8, "HDOP (GPS_RAW_INT.eph = 100 HDOP)", "", gt=0.0, max=50.0)
    gps_vdop: float = _f(1.3, "VDOP (GPS_RAW_INT.epv = 100 VDOP)", "", gt=0.0, max=50.0)
    gps_satellites: int = _f(14, "satellites visible with a fix", "", min=4, max=60)
    gps_denied_from_s: float = _f(math.inf, "GPS denial starts (boot time; inf: never)", "s",
                                  min=0.0, inf=True)
    gps_denied_until_s: float = _f(math.inf, "GPS returns (boot time; inf: never)", "s",
                                   min=0.0, inf=True)
    gps_denied_behaviour: str = _f("no_fix", "no_fix: the receiver reports no fix at "
                                   "gps_no_fix_rate_hz (lat/lon 0, eph/epv 65535); silent: no "
                                   "GPS_RAW_INT", "", choices=GPS_DENIED_BEHAVIOURS)
    gps_no_fix_type: int = _f(1, "fix_type while denied (1 NO_FIX, as a jammed receiver; 0 NO_GPS)",
                              "", min=0, max=1)
    gps_no_fix_rate_hz: float = _f(1.0, "GPS_RAW_INT rate while denied", "Hz", gt=0.0, max=50.0)
    gps_stale_s: float = _f(1.0, "the autopilot dead-reckons when its last fix is older", "s",
                            gt=0.0)
    position_smoothing_tau_s: float = _f(2.0, "autopilot GPS smoothing time constant", "s", gt=0.0)
    attitude_rate_hz: float = _f(20.0, "ATTITUDE rate", "Hz", gt=0.0, max=200.0)
    vfr_hud_rate_hz: float = _f(10.0, "VFR_HUD rate", "Hz", gt=0.0, max=200.0)
    gps_rate_hz: float = _f(5.0, "GPS_RAW_INT rate with a fix", "Hz", gt=0.0, max=50.0)
    global_position_rate_hz: float = _f(5.0, "GLOBAL_POSITION_INT rate", "Hz", gt=0.0, max=200.0)
    system_time_rate_hz: float = _f(1.0, "SYSTEM_TIME rate", "Hz", gt=0.0, max=50.0)
    heartbeat_rate_hz: float = _f(1.0, "HEARTBEAT rate", "Hz", gt=0.0, max=50.0)
    telemetry_latency_s: float = _f(0.05, "mean radio delay, send to receive stamp", "s",
                                    min=0.0, max=10.0)
    telemetry_jitter_s: float = _f(0.02, "delay spread: delay = latency - j + Exp(mean j), "
                                   "j = min(jitter, latency) so delays stay >= 0", "s",
                                   min=0.0, max=10.0)
    telemetry_packet_time_s: float = _f(0.003, "air time of one packet: receive stamps are at least "
                                        "this far apart (a queue forms behind a late packet)", "s",
                                        min=0.0, max=1.0)
    video_clock_offset_s: float = _f(0.0, "camera clock minus autopilot clock (only carried: "
                                     "the caller stamps frames with it)", "s")

    def __post_init__(self) -> None:
        for f in fields(self):
            _check_spec_value(f.name, getattr(self, f.name), f.metadata, type(f.default))
        if math.isfinite(self.gps_denied_from_s) and (
                self.gps_denied_until_s <= self.gps_denied_from_s):
            raise ConfigError(f"sensor spec: gps_denied_until_s {self.gps_denied_until_s} is not "
                              f"after gps_denied_from_s {self.gps_denied_from_s}")


def _check_spec_value(name: str, value: Any, meta: Any, typ: type) -> None:
    where = f"sensor spec {name}"
    if "choices" in meta:
        if value not in meta["choices"]:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(meta['choices'])}")
        return
    wrong_int = typ is int and not isinstance(value, int)
    if isinstance(value, bool) or not isinstance(value, int | float) or wrong_int:
        raise ConfigError(f"{where}: expected {typ.__name__}, got {value!r}")
    if math.isnan(value) or (math.isinf(value) and not meta.get("inf")):
        raise ConfigError(f"{where}: {value} is not a finite number")
    if "min" in meta and value < meta["min"]:
        raise ConfigError(f"{where}: {value} is below the minimum {meta['min']}")
    if "gt" in meta and value <= meta["gt"]:
        raise ConfigError(f"{where}: {value} must be greater than {meta['gt']}")
    if "max" in meta and value > meta["max"]:
        raise ConfigError(f"{where}: {value} is above the maximum {meta['max']}")


# What simulate_sensors reads from a trajectory (logs.sim.trajectory.Trajectory): equal-length
# arrays on the boot clock; wind is read for completeness (positions already include it).
_TRAJ_FIELDS = ("t_s", "north_m", "east_m", "alt_amsl_m", "height_agl_m", "roll_rad", "pitch_rad",
                "yaw_rad", "tas_mps", "wind_n_mps", "wind_e_mps")


# --------------------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class GpsRawInt:
    """GPS_RAW_INT wire fields as encoded: µs (boot time), 1e-7 deg, mm, cm/s, cdeg.

    ``eph``/``epv`` are 100 x DOP (65535 = unknown); ``h_acc``/``v_acc`` mm and ``vel_acc`` mm/s
    (0 = unknown).
    """

    time_usec: int
    fix_type: int
    lat: int
    lon: int
    alt: int
    eph: int
    epv: int
    vel: int
    cog: int
    satellites_visible: int
    h_acc: int = 0
    v_acc: int = 0
    vel_acc: int = 0


def gps_sample_from_raw(raw: GpsRawInt) -> GpsSample:
    """The :class:`GpsSample` a reader decodes from these GPS_RAW_INT fields (boot-time stamp)."""
    return gps_sample_from_gps_raw_int(raw, raw.time_usec / _US)


def _frozen(a: Any) -> FloatArray:
    out = np.array(a, dtype=float, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class InjectedErrors:
    """The truth of every injected error, for evaluation (arrays read-only).

    Attitude errors (rad) are on the ATTITUDE times ``attitude_t_s``: AHRS = truth + bias (roll,
    pitch) or + ``yaw_drift_rad`` (yaw), + white noise. GPS errors (m, columns N/E/D, before
    quantisation; reported altitude = truth - D) are on the full GPS grid ``gps_grid_t_s``,
    denied instants included. Baro error = ``baro_offset_m`` + ``baro_drift_m_per_s`` t + noise.
    """

    attitude_t_s: FloatArray
    roll_bias_rad: FloatArray
    pitch_bias_rad: FloatArray
    yaw_drift_rad: FloatArray
    airspeed_scale: float
    baro_offset_m: float
    baro_drift_m_per_s: float
    gps_grid_t_s: FloatArray
    gps_markov_ned_m: FloatArray
    gps_white_ned_m: FloatArray
    gps_denied_from_s: float
    gps_denied_until_s: float
    video_clock_offset_s: float


@dataclass(frozen=True, slots=True, eq=False)
class SimulatedSensors:
    """Everything the autopilot sends, with receive times (boot clock, s) and the injected truth.

    ``gps_raw[i]`` holds the exact GPS_RAW_INT fields of ``gps[i]``; ``heartbeat_t_s`` and
    ``system_time_t_s`` are the send times of HEARTBEAT and SYSTEM_TIME.
    """

    spec: SensorSpec
    ltp: LocalTangentPlane
    seed: int
    attitude: tuple[AttitudeSample, ...]
    attitude_rx_s: FloatArray
    air: tuple[AirDataSample, ...]
    air_rx_s: FloatArray
    gps: tuple[GpsSample, ...]
    gps_raw: tuple[GpsRawInt, ...]
    gps_rx_s: FloatArray
    global_position: tuple[GlobalPositionSample, ...]
    global_position_rx_s: FloatArray
    system_time_t_s: FloatArray
    system_time_rx_s: FloatArray
    heartbeat_t_s: FloatArray
    heartbeat_rx_s: FloatArray
    errors: InjectedErrors

    def __post_init__(self) -> None:
        pairs: dict[str, tuple[Sized, Sized]] = {
                 "attitude": (self.attitude, self.attitude_rx_s), "air": (self.air, self.air_rx_s),
                 "gps": (self.gps, self.gps_rx_s), "gps_raw": (self.gps_raw, self.gps_rx_s),
                 "global_position": (self.global_position, self.global_position_rx_s),
                 "system_time": (self.system_time_t_s, self.system_time_rx_s),
                 "heartbeat": (self.heartbeat_t_s, self.heartbeat_rx_s)}
        for name, (items, rx) in pairs.items():
            if len(items) != len(rx):
                raise InputError(f"simulated sensors: {len(items)} {name} samples but "
                                 f"{len(rx)} receive times")


# --------------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------------


def source_rng(seed: int, source: str) -> np.random.Generator:
    """An independent generator per (seed, noise source name), via ``np.random.SeedSequence``."""
    key = int.from_bytes(hashlib.sha256(source.encode()).digest()[:4], "little")
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(key,)))


def wrap_pi_closed(angle_rad: Any) -> FloatArray:
    """Wrap angles (rad) into (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(angle_rad, dtype=float), 2.0 * np.pi)


def _f32(x: Any) -> FloatArray:
    """Round to float32 (the MAVLink float), never away from zero (keeps ±pi and ±pi/2 in range)."""
    x = np.asarray(x, dtype=float)
    q = x.astype(np.float32)
    q = np.where(np.abs(q.astype(float)) > np.abs(x), np.nextafter(q, np.float32(0.0)), q)
    return q.astype(float)


def _ints(x: Any) -> list[int]:
    return [int(v) for v in np.round(np.asarray(x, dtype=float)).astype(np.int64)]


def _grid(t0: float, t1: float, rate_hz: float, ticks_per_s: float) -> FloatArray:
    """Times ``k / rate`` inside [t0, t1], rounded to whole ticks (1e3: ms, 1e6: µs)."""
    k = np.arange(math.ceil(t0 * rate_hz - 1e-9), math.floor(t1 * rate_hz + 1e-9) + 1)
    t = np.round(k / rate_hz * ticks_per_s) / ticks_per_s
    return t[(t >= t0) & (t <= t1)]


def _gauss_markov(rng: np.random.Generator, n: int, dt_s: float, tau_s: float) -> FloatArray:
    """Unit-variance stationary first-order Gauss-Markov series on a uniform grid of step dt."""
    phi = math.exp(-dt_s / tau_s)
    c = math.sqrt(1.0 - phi * phi)
    out = np.empty(n)
    x = 0.0
    for k, wk in enumerate(rng.standard_normal(n).tolist()):
        x = wk if k == 0 else phi * x + c * wk
        out[k] = x
    return out


def _geodetic(ltp: LocalTangentPlane, north_m: FloatArray, east_m: FloatArray,
              alt_amsl_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Lat/lon (deg) such that ``ltp.ned_from_geodetic(lat, lon, alt_amsl_m)`` gives back the
    north/east: the tangent-plane ``down`` is solved for (Earth curvature: ~8 m at 10 km)."""
    down = -(np.asarray(alt_amsl_m, dtype=float) - ltp.h0_m)
    for _ in range(3):
        lat, lon, h = ltp.geodetic_from_ned(north_m, east_m, down)
        down = down + (h - alt_amsl_m)
    return lat, lon


def _cdeg(yaw_rad: FloatArray) -> FloatArray:
    """Centidegrees 0..35999 as ArduPilot's ``yaw_sensor`` (truncated, wrapped positive)."""
    return np.mod(np.floor(np.degrees(np.mod(yaw_rad, 2.0 * np.pi)) * 100.0), 36000.0)


class _Truth:
    """The validated trajectory with derived ground velocity, climb and body rates (SI, NED)."""

    def __init__(self, traj: Any) -> None:
        a: dict[str, FloatArray] = {}
        for name in _TRAJ_FIELDS:
            if not hasattr(traj, name):
                raise InputError(f"trajectory: missing field {name!r}")
            a[name] = np.asarray(getattr(traj, name), dtype=float)
            if a[name].ndim != 1 or a[name].size < 2 or not np.all(np.isfinite(a[name])):
                raise InputError(f"trajectory: {name} must be a finite 1-D array of >= 2 samples")
            if a[name].size != a["t_s"].size:
                raise InputError(f"trajectory: {name} has {a[name].size} samples, "
                                 f"t_s has {a['t_s'].size}")
        t = self.t = a["t_s"]
        if t[0] < 0.0 or np.any(np.diff(t) <= 0.0):
            raise InputError("trajectory: t_s must start at >= 0 s (boot) and strictly increase")
        if np.any(np.abs(a["pitch_rad"]) > math.pi / 2) or np.any(a["tas_mps"] < 0.0):
            raise InputError("trajectory: pitch outside ±pi/2 or negative true airspeed")
        a["roll_u"], a["yaw_u"] = np.unwrap(a["roll_rad"]), np.unwrap(a["yaw_rad"])
        a["vn"], a["ve"] = np.gradient(a["north_m"], t), np.gradient(a["east_m"], t)
        a["climb"] = np.gradient(a["alt_amsl_m"], t)
        phi, theta = a["roll_u"], a["pitch_rad"]
        dphi, dtheta, dpsi = (np.gradient(a[k], t) for k in ("roll_u", "pitch_rad", "yaw_u"))
        a["p"] = dphi - dpsi * np.sin(theta)
        a["q"] = dtheta * np.cos(phi) + dpsi * np.cos(theta) * np.sin(phi)
        a["r"] = -dtheta * np.sin(phi) + dpsi * np.cos(theta) * np.cos(phi)
        self.a = a
        self.home_alt_m = float(a["alt_amsl_m"][0] - a["height_agl_m"][0])

    def at(self, name: str, t: FloatArray) -> FloatArray:
        """Linear interpolation in time (never by index); angles use their unwrapped series."""
        return np.interp(t, self.t, self.a[name])


# --------------------------------------------------------------------------------------------------
# Simulation
# --------------------------------------------------------------------------------------------------


def simulate_sensors(
    traj: Any, spec: SensorSpec, seed: int, ltp: LocalTangentPlane
) -> SimulatedSensors:
    """Simulate every autopilot stream over the trajectory's time span (see the module docstring).

    ``seed`` (int >= 0) seeds one independent generator per noise source (:func:`source_rng`), so
    changing one source's level or sample count leaves the other sources' draws unchanged.
    ``ltp`` is the map's frame in which the trajectory's north/east are expressed.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InputError(f"simulate_sensors: seed {seed!r} must be an integer >= 0")
    if not isinstance(spec, SensorSpec):
        raise InputError(f"simulate_sensors: spec must be a SensorSpec, not {type(spec).__name__}")
    seed, s, truth = int(seed), spec, _Truth(traj)
    t0, t1 = float(truth.t[0]), float(truth.t[-1])

    # attitude (AHRS)
    t_att = _grid(t0, t1, s.attitude_rate_hz, _MS)
    n_att, dt_att = t_att.size, 1.0 / s.attitude_rate_hz
    rng = source_rng(seed, "attitude_bias")
    bias = [math.radians(s.attitude_bias_sigma_deg)
            * _gauss_markov(rng, n_att, dt_att, s.attitude_bias_tau_s) for _ in range(2)]
    noise = math.radians(s.attitude_noise_deg) * source_rng(
        seed, "attitude_noise").standard_normal((n_att, 2))
    yaw_noise = math.radians(s.yaw_noise_deg) * source_rng(seed, "yaw_noise").standard_normal(n_att)
    gyro = math.radians(s.gyro_noise_dps) * source_rng(seed, "gyro_noise").standard_normal(
        (n_att, 3))
    yaw_drift = _yaw_drift(source_rng(seed, "yaw_drift"), t_att, s)
    yaw_ahrs = truth.at("yaw_u", t_att) + yaw_drift + yaw_noise  # unwrapped
    pitch_ahrs = np.clip(truth.at("pitch_rad", t_att) + bias[1] + noise[:, 1], -np.pi / 2,
                         np.pi / 2)
    roll = _f32(wrap_pi_closed(truth.at("roll_u", t_att) + bias[0] + noise[:, 0]))
    rates = [_f32(truth.at(k, t_att) + gyro[:, i]).tolist() for i, k in enumerate("pqr")]
    attitude = tuple(map(AttitudeSample, t_att.tolist(), roll.tolist(), _f32(pitch_ahrs).tolist(),
                         _f32(wrap_pi_closed(yaw_ahrs)).tolist(), *rates))

    # air data (VFR_HUD): EAS x scale + noise, baro altitude, AHRS heading
    t_air = _grid(t0, t1, s.vfr_hud_rate_hz, _MS)
    alt_air = truth.at("alt_amsl_m", t_air)
    eas = s.airspeed_scale * eas_from_tas(truth.at("tas_mps", t_air), alt_air)
    eas = np.clip(eas + s.airspeed_noise_mps * source_rng(seed, "airspeed_noise").standard_normal(
        t_air.size), 0.0, 149.0)
    drift_mps = s.baro_drift_m_per_min / 60.0
    baro_err = s.baro_offset_m + drift_mps * t_air + s.baro_noise_m * source_rng(
        seed, "baro_noise").standard_normal(t_air.size)

    # GPS (GPS_RAW_INT) on the full grid; denied instants report no fix or nothing
    t_gps = _grid(t0, t1, s.gps_rate_hz, _US)
    t_gps = t_gps[t_gps > 0.0]  # time_usec 0 means "no time yet" to log readers
    rng = source_rng(seed, "gps_markov")
    markov = np.column_stack([_gauss_markov(rng, t_gps.size, 1.0 / s.gps_rate_hz,
                                            s.gps_markov_tau_s) for _ in range(3)])
    markov *= np.array([s.gps_markov_sigma_m, s.gps_markov_sigma_m, s.gps_vertical_sigma_m])
    white = s.gps_white_noise_m * source_rng(seed, "gps_white").standard_normal((t_gps.size, 3))
    vel_noise = s.gps_velocity_noise_mps * source_rng(seed, "gps_velocity").standard_normal(
        (t_gps.size, 2))
    ok = ~((t_gps >= s.gps_denied_from_s) & (t_gps < s.gps_denied_until_s))
    fix_t = t_gps[ok]
    fix_ne = np.column_stack([truth.at("north_m", fix_t), truth.at("east_m", fix_t)])
    fix_ne += (markov + white)[ok, :2]
    fix_alt = truth.at("alt_amsl_m", fix_t) - (markov + white)[ok, 2]
    fix_v = np.column_stack([truth.at("vn", fix_t), truth.at("ve", fix_t)]) + vel_noise[ok]
    gps_raw = _gps_records(fix_t, fix_ne, fix_alt, fix_v, t0, t1, s, ltp)

    # the autopilot's estimate (GLOBAL_POSITION_INT)
    t_gpi = _grid(t0, t1, s.global_position_rate_hz, _MS)
    baro_gpi = truth.at("alt_amsl_m", t_gpi) + np.interp(t_gpi, t_air, baro_err)
    dr_v = air_velocity_ned(tas_from_eas(np.interp(t_gpi, t_air, eas), baro_gpi),
                            np.interp(t_gpi, t_att, yaw_ahrs), np.interp(t_gpi, t_att, pitch_ahrs))
    start_ne = (float(truth.at("north_m", t_gpi[:1])[0]), float(truth.at("east_m", t_gpi[:1])[0]))
    est = _autopilot_track(t_gpi, fix_t, fix_ne, fix_v, np.column_stack(dr_v[:2]), start_ne, s)
    lat, lon = _geodetic(ltp, est[:, 0], est[:, 1], baro_gpi)
    cols = [_ints(lat * 1e7), _ints(lon * 1e7), _ints(baro_gpi * 1000.0),
            _ints((baro_gpi - truth.home_alt_m - s.baro_offset_m) * 1000.0),
            _ints(est[:, 2] * 100.0), _ints(est[:, 3] * 100.0),
            _ints(-(truth.at("climb", t_gpi) + drift_mps) * 100.0),
            _ints(_cdeg(np.interp(t_gpi, t_att, yaw_ahrs)))]
    global_position = tuple(
        GlobalPositionSample(t, la / 1e7, lo / 1e7, al / 1e3, re / 1e3, vn / 100, ve / 100, vd / 100,
                       h / 100)
        for t, la, lo, al, re, vn, ve, vd, h in zip(t_gpi.tolist(), *cols, strict=True))

    heading = (_cdeg(np.interp(t_air, t_att, yaw_ahrs)) // 100).tolist()
    ground_speed = _f32(np.interp(t_air, t_gpi, np.hypot(est[:, 2], est[:, 3])))
    climb = _f32(truth.at("climb", t_air) + drift_mps)
    air = tuple(map(AirDataSample, t_air.tolist(), _f32(eas).tolist(),
                    _f32(alt_air + baro_err).tolist(), heading, ground_speed.tolist(),
                    climb.tolist()))

    send = {"heartbeat": _grid(t0, t1, s.heartbeat_rate_hz, _MS),
            "system_time": _grid(t0, t1, s.system_time_rate_hz, _MS), "attitude": t_att,
            "air": t_air, "gps": np.array([r.time_usec / _US for r in gps_raw]),
            "global_position": t_gpi}
    rx = _receive_times(send, seed, s)
    errors = InjectedErrors(
        attitude_t_s=_frozen(t_att), roll_bias_rad=_frozen(bias[0]),
        pitch_bias_rad=_frozen(bias[1]),
        yaw_drift_rad=_frozen(yaw_drift), airspeed_scale=s.airspeed_scale,
        baro_offset_m=s.baro_offset_m, baro_drift_m_per_s=drift_mps, gps_grid_t_s=_frozen(t_gps),
        gps_markov_ned_m=_frozen(markov), gps_white_ned_m=_frozen(white),
        gps_denied_from_s=s.gps_denied_from_s, gps_denied_until_s=s.gps_denied_until_s,
        video_clock_offset_s=s.video_clock_offset_s)
    return SimulatedSensors(
        spec=s, ltp=ltp, seed=seed, attitude=attitude, attitude_rx_s=rx["attitude"], air=air,
        air_rx_s=rx["air"], gps=tuple(map(gps_sample_from_raw, gps_raw)), gps_raw=gps_raw,
        gps_rx_s=rx["gps"], global_position=global_position,
        global_position_rx_s=rx["global_position"], system_time_t_s=_frozen(send["system_time"]),
        system_time_rx_s=rx["system_time"], heartbeat_t_s=_frozen(send["heartbeat"]),
        heartbeat_rx_s=rx["heartbeat"], errors=errors)


def _yaw_drift(rng: np.random.Generator, t: FloatArray, s: SensorSpec) -> FloatArray:
    """AHRS yaw drift (rad): 0 while GPS aids, random walk while denied, then decays to 0."""
    w = rng.standard_normal(t.size)
    lo, hi = s.gps_denied_from_s, s.gps_denied_until_s
    if not math.isfinite(lo):
        return np.zeros(t.size)
    q = math.radians(s.yaw_drift_deg_per_min) ** 2 / 60.0  # rad^2 per second
    # time spent denied since the previous sample (first sample: since lo, if lo is before it)
    exposure = np.diff(np.clip(t, lo, hi), prepend=lo)
    drift = np.cumsum(np.sqrt(q * np.maximum(exposure, 0.0)) * w)
    return drift * np.exp(-np.maximum(t - hi, 0.0) / s.yaw_realign_tau_s)


def _gps_records(fix_t: FloatArray, fix_ne: FloatArray, fix_alt: FloatArray, fix_v: FloatArray,
                 t0: float, t1: float, s: SensorSpec, ltp: LocalTangentPlane
                 ) -> tuple[GpsRawInt, ...]:
    """GPS_RAW_INT records: 3D fixes at local N/E (m) and AMSL altitudes, plus no-fix reports."""
    lat, lon = _geodetic(ltp, fix_ne[:, 0], fix_ne[:, 1], fix_alt)
    speed = np.minimum(np.hypot(fix_v[:, 0], fix_v[:, 1]) * 100.0, UINT16_UNKNOWN - 1)
    cog = np.mod(np.round(np.degrees(np.mod(np.arctan2(fix_v[:, 1], fix_v[:, 0]), 2 * np.pi))
                          * 100.0), 36000.0)
    sigmas = (math.hypot(s.gps_markov_sigma_m, s.gps_white_noise_m),
              math.hypot(s.gps_vertical_sigma_m, s.gps_white_noise_m), s.gps_velocity_noise_mps)
    acc = [max(1, round(1000.0 * v)) for v in sigmas]  # h_acc, v_acc (mm), vel_acc (mm/s)
    eph, epv = round(100.0 * s.gps_hdop), round(100.0 * s.gps_vdop)
    raws = [GpsRawInt(tu, 3, la, lo, al, eph, epv, v, c, s.gps_satellites, *acc)
            for tu, la, lo, al, v, c in zip(_ints(fix_t * _US), _ints(lat * 1e7), _ints(lon * 1e7),
                                            _ints(fix_alt * 1000.0), _ints(speed), _ints(cog),
                                            strict=True)]
    if s.gps_denied_behaviour == "no_fix":
        t_nf = _grid(t0, t1, s.gps_no_fix_rate_hz, _US)
        t_nf = t_nf[(t_nf > 0.0) & (t_nf >= s.gps_denied_from_s) & (t_nf < s.gps_denied_until_s)]
        raws += [GpsRawInt(tu, s.gps_no_fix_type, 0, 0, 0, UINT16_UNKNOWN, UINT16_UNKNOWN, 0, 0, 0)
                 for tu in _ints(t_nf * _US)]
        raws.sort(key=lambda r: r.time_usec)
    return tuple(raws)


def _autopilot_track(t: FloatArray, fix_t: FloatArray, fix_ne: FloatArray, fix_v: FloatArray,
                     dr_v: FloatArray, start_ne: tuple[float, float], s: SensorSpec) -> FloatArray:
    """The autopilot's horizontal estimate at times ``t``: rows (north_m, east_m, vn_mps, ve_mps).

    With a fix at most ``gps_stale_s`` old: predict with the fix velocity and pull towards each
    new fix with gain ``1 - exp(-dt / position_smoothing_tau_s)``. Otherwise dead reckon with
    ``dr_v`` (measured airspeed along AHRS yaw, no wind). Starts at the first fix, or at
    ``start_ne`` (the truth) when the log starts without GPS (aligned before the log).
    """
    idx = np.searchsorted(fix_t, t, side="right") - 1
    out = np.empty((t.size, 4))
    p, v = np.array(start_ne, dtype=float), np.zeros(2)
    last_fix = -1
    for k in range(t.size):
        i = int(idx[k])
        fresh = i >= 0 and t[k] - fix_t[i] <= s.gps_stale_s
        v_new = fix_v[i] if fresh else dr_v[k]
        if k == 0:
            p = fix_ne[i].copy() if fresh else p
        else:
            dt = float(t[k] - t[k - 1])
            p = p + 0.5 * (v + v_new) * dt
            if fresh and i != last_fix:
                p = p + (1.0 - math.exp(-dt / s.position_smoothing_tau_s)) * (fix_ne[i] - p)
        last_fix = i if fresh else last_fix
        v = v_new
        out[k, :2], out[k, 2:] = p, v
    return out


def _receive_times(send: dict[str, FloatArray], seed: int, s: SensorSpec) -> dict[str, FloatArray]:
    """Ground-station receive times: send + delay, FIFO in (send time, STREAM_ORDER) order.

    delay = latency + j (Exp(1) - 1), j = min(jitter, latency), one generator per stream; no
    packet arrives sooner than ``telemetry_packet_time_s`` after the one before it.
    """
    t_send = np.concatenate([send[k] for k in STREAM_ORDER])
    rank = np.concatenate([np.full(send[k].size, i) for i, k in enumerate(STREAM_ORDER)])
    index = np.concatenate([np.arange(send[k].size) for k in STREAM_ORDER])
    jitter = min(s.telemetry_jitter_s, s.telemetry_latency_s)
    delay = np.concatenate([
        s.telemetry_latency_s + jitter
        * (source_rng(seed, f"latency_{k}").standard_exponential(send[k].size) - 1.0)
        for k in STREAM_ORDER])
    order = np.lexsort((index, rank, t_send))
    rx = np.empty_like(t_send)
    if order.size:  # rx[i] = max(send[i] + delay[i], rx[i-1] + gap), solved with a running max
        gap = s.telemetry_packet_time_s * np.arange(order.size)
        rx[order] = np.maximum.accumulate(t_send[order] + delay[order] - gap) + gap
    out, start = {}, 0
    for k in STREAM_ORDER:
        out[k] = _frozen(rx[start:start + send[k].size])
        start += send[k].size
    return out
