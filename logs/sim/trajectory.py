"""Simulator truth trajectories: synthetic flight patterns and real-log attitude histories.

A :class:`Trajectory` is the truth of one simulated flight on a uniform clock ``t_s`` (seconds,
autopilot boot time) at ``rate_hz``. Frames (``docs/conventions.md``): positions ``north_m``,
``east_m`` in a local NED frame (metres), attitude ``roll_rad, pitch_rad, yaw_rad`` is the true
``nav_R_body = Rz(yaw) Ry(pitch) Rx(roll)`` (aerospace ZYX, body FRD), ``tas_mps`` true airspeed,
``wind_n_mps, wind_e_mps`` the air-mass velocity in NED (the direction it blows **towards**).

Kinematic consistency: the horizontal position is the trapezoidal integral, on the truth clock
itself, of :func:`fusion.kinematics.ground_velocity_ne` (true airspeed along yaw and pitch plus
wind). The trapezoid is the rule :func:`fusion.kinematics.dead_reckon` uses, so dead reckoning on
the truth's own samples reproduces the truth to rounding, and on a coarser clock (e.g. 5 Hz) to the
integration error of that clock (``tests/test_trajectory.py`` states the bounds). Finer truth is a
matter of ``rate_hz``. The vertical channel is prescribed (constant height for patterns, the logged
altitude profile for logs), not integrated from pitch: small pitch perturbations would otherwise
random-walk the altitude.

``yaw_rad`` is continuous (unwrapped, may leave [-pi, pi)); wrap it with
:func:`fusion.rotations.wrap_pi_array` where a wrapped angle is needed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError, MissingStreamError
from fusion.kinematics import ISA_G_MPS2, ground_velocity_ne, tas_from_eas
from fusion.rotations import nav_R_body_from_euler

if TYPE_CHECKING:
    from logs.tlog_reader import TelemetryLog

FloatArray = NDArray[np.float64]
Pattern = Literal["racetrack", "lawnmower", "orbit"]

_ARRAYS = ("t_s", "north_m", "east_m", "alt_amsl_m", "height_agl_m", "roll_rad", "pitch_rad",
           "yaw_rad", "tas_mps", "wind_n_mps", "wind_e_mps")
_MIN_HEIGHT_M = 5.0


@dataclass(frozen=True, slots=True)
class TruthState:
    """Truth interpolated at times ``t_s`` (arrays of the query's shape; yaw continuous)."""

    t_s: FloatArray
    north_m: FloatArray
    east_m: FloatArray
    alt_amsl_m: FloatArray
    height_agl_m: FloatArray
    roll_rad: FloatArray
    pitch_rad: FloatArray
    yaw_rad: FloatArray
    tas_mps: FloatArray
    wind_n_mps: FloatArray
    wind_e_mps: FloatArray

    def nav_R_body(self, i: int = 0) -> FloatArray:  # noqa: N802 (frame name)
        """``nav_R_body`` of query ``i`` (flat index)."""
        return nav_R_body_from_euler(float(np.ravel(self.roll_rad)[i]),
                                     float(np.ravel(self.pitch_rad)[i]),
                                     float(np.ravel(self.yaw_rad)[i]))


@dataclass(frozen=True, slots=True, eq=False)
class Trajectory:
    """Truth of a simulated flight: equally long read-only arrays on a uniform clock.

    See the module docstring for frames and units. ``source`` says where it came from
    ("synthetic racetrack", a log path). Construction validates lengths, finiteness, the uniform
    clock (``1 / rate_hz`` steps), positive height and non-negative airspeed.
    """

    t_s: FloatArray
    north_m: FloatArray
    east_m: FloatArray
    alt_amsl_m: FloatArray
    height_agl_m: FloatArray
    roll_rad: FloatArray
    pitch_rad: FloatArray
    yaw_rad: FloatArray
    tas_mps: FloatArray
    wind_n_mps: FloatArray
    wind_e_mps: FloatArray
    rate_hz: float = 50.0
    source: str = ""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise InputError(f"trajectory: rate_hz {self.rate_hz} must be positive")
        n = None
        for name in _ARRAYS:
            a = np.array(getattr(self, name), dtype=float, copy=True)
            if a.ndim != 1 or a.size < 2:
                raise InputError(f"trajectory: {name} must be a 1-D array of at least 2 samples")
            if n is not None and a.size != n:
                raise InputError(f"trajectory: {name} has {a.size} samples, t_s has {n}")
            if not np.all(np.isfinite(a)):
                raise InputError(f"trajectory: {name} contains NaN or inf")
            n = a.size
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        step = np.diff(self.t_s)
        if np.max(np.abs(step - 1.0 / self.rate_hz)) > 1e-6:
            raise InputError(f"trajectory: t_s is not a uniform {self.rate_hz} Hz clock")
        if np.min(self.height_agl_m) <= 0.0:
            raise InputError(f"trajectory: height above ground {np.min(self.height_agl_m):.1f} m "
                             "must stay positive")
        if np.min(self.tas_mps) < 0.0:
            raise InputError("trajectory: true airspeed must not be negative")

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    @property
    def ground_elevation_amsl_m(self) -> float:
        """Ground elevation the heights refer to: ``alt_amsl_m - height_agl_m`` (median)."""
        return float(np.median(self.alt_amsl_m - self.height_agl_m))

    def path_length_m(self) -> float:
        """Horizontal length of the ground track (metres)."""
        return float(np.sum(np.hypot(np.diff(self.north_m), np.diff(self.east_m))))

    def nav_R_body(self, i: int) -> FloatArray:  # noqa: N802 (frame name)
        """True ``nav_R_body`` at sample ``i``."""
        return nav_R_body_from_euler(float(self.roll_rad[i]), float(self.pitch_rad[i]),
                                     float(self.yaw_rad[i]))

    def at(self, t_s: ArrayLike) -> TruthState:
        """Truth linearly interpolated at times ``t_s`` (clamped to the clock's ends)."""
        t = np.asarray(t_s, dtype=float)
        vals = {name: np.interp(t, self.t_s, getattr(self, name)) for name in _ARRAYS[1:]}
        return TruthState(t_s=t, **vals)

    def transformed(
        self, rotation_rad: float, north_offset_m: float = 0.0, east_offset_m: float = 0.0
    ) -> Trajectory:
        """The same flight rotated by ``rotation_rad`` (positive clockwise seen from above, like
        yaw) about its start point, then translated by the offsets (metres).

        Yaw gains ``rotation_rad`` and the wind vector is rotated by the same angle: ground
        velocity is air velocity (along yaw) plus wind, so only when both turn together is the
        rotated track still the integral of the rotated kinematics (and the wind keeps its
        direction relative to the flight). Path length, attitude relative to the track, airspeed
        and heights are unchanged.
        """
        for name, v in (("rotation_rad", rotation_rad), ("north_offset_m", north_offset_m),
                        ("east_offset_m", east_offset_m)):
            if not math.isfinite(v):
                raise InputError(f"trajectory.transformed: {name} {v} must be finite")
        c, s = math.cos(rotation_rad), math.sin(rotation_rad)
        n0, e0 = float(self.north_m[0]), float(self.east_m[0])
        dn, de = self.north_m - n0, self.east_m - e0
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(
            north_m=n0 + c * dn - s * de + north_offset_m,
            east_m=e0 + s * dn + c * de + east_offset_m,
            yaw_rad=self.yaw_rad + rotation_rad,
            wind_n_mps=c * self.wind_n_mps - s * self.wind_e_mps,
            wind_e_mps=s * self.wind_n_mps + c * self.wind_e_mps,
        )
        return Trajectory(**values)


# ------------------------------------------------------------------------------------------------
# Shared pieces
# ------------------------------------------------------------------------------------------------


def integrate_ne(
    t_s: FloatArray, tas_mps: FloatArray, yaw_rad: FloatArray, pitch_rad: FloatArray,
    wind_n_mps: FloatArray, wind_e_mps: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Trapezoidal integral of the ground velocity from ``(0, 0)``: ``(north_m, east_m)``."""
    vn, ve = ground_velocity_ne(tas_mps, yaw_rad, pitch_rad, wind_n_mps, wind_e_mps)
    dt = np.diff(t_s)
    north = np.concatenate([[0.0], np.cumsum(0.5 * (vn[1:] + vn[:-1]) * dt)])
    east = np.concatenate([[0.0], np.cumsum(0.5 * (ve[1:] + ve[:-1]) * dt)])
    return north, east


def gauss_markov(n: int, dt_s: float, sigma: float, tau_s: float,
                 rng: np.random.Generator) -> FloatArray:
    """Smooth stationary noise: white noise through two cascaded first-order lags (time constant
    ``tau_s`` each), scaled to standard deviation ``sigma``.

    A second-order process has finite rates (a first-order one would jump every sample, i.e.
    an unbounded attitude rate), like the Dryden turbulence filters. A burn-in of 10 ``tau_s`` is
    discarded so the first sample is already stationary.
    """
    if sigma == 0.0 or n == 0:
        return np.zeros(n)
    from scipy.signal import lfilter  # imported here: scipy.signal takes ~1.5 s to import

    a = math.exp(-dt_s / tau_s)
    burn = int(math.ceil(10.0 * tau_s / dt_s))
    w = rng.standard_normal(n + burn) * sigma * math.sqrt((1.0 - a * a) ** 3 / (1.0 + a * a))
    x = lfilter([1.0], [1.0, -2.0 * a, a * a], w)  # 1 / (1 - a z^-1)^2
    return np.asarray(x[burn:], dtype=float)


def _wind(n: int, dt_s: float, wind_ne_mps: Sequence[float], gust_sigma_mps: float,
          gust_tau_s: float, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    if len(wind_ne_mps) != 2 or not all(math.isfinite(w) for w in wind_ne_mps):
        raise InputError(f"wind_ne_mps {tuple(wind_ne_mps)} must be two finite numbers (N, E)")
    _check_nonneg("gust_sigma_mps", gust_sigma_mps)
    _check_positive("gust_tau_s", gust_tau_s)
    return (wind_ne_mps[0] + gauss_markov(n, dt_s, gust_sigma_mps, gust_tau_s, rng),
            wind_ne_mps[1] + gauss_markov(n, dt_s, gust_sigma_mps, gust_tau_s, rng))


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise InputError(f"{name} {value} must be positive")


def _check_nonneg(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise InputError(f"{name} {value} must be zero or positive")


def _centred(north: FloatArray, east: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Shift a track so the centre of its bounding box is at (0, 0)."""
    return (north - 0.5 * (north.min() + north.max()), east - 0.5 * (east.min() + east.max()))


# ------------------------------------------------------------------------------------------------
# Synthetic patterns: a schedule of linear roll segments with coordinated-turn yaw
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Segment:
    duration_s: float
    roll0_rad: float
    roll1_rad: float


class _Schedule:
    """Roll varies linearly inside each segment; yaw rate is ``g tan(roll) / V`` throughout."""

    def __init__(self, airspeed_mps: float, roll_rate_rps: float, bank_rad: float) -> None:
        self.v = airspeed_mps
        self.p = roll_rate_rps
        self.bank = bank_rad
        self.segments: list[_Segment] = []

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.segments)

    def straight(self, length_m: float) -> None:
        if length_m > 0.0:
            self.segments.append(_Segment(length_m / self.v, 0.0, 0.0))

    def turn(self, angle_rad: float, hold_s: float | None = None) -> None:
        """A turn by ``angle_rad`` (positive right): roll ramp in, hold, ramp out.

        The hold is chosen so the heading change is exact; a turn too small for a full ramp to
        ``bank`` peaks at a lower bank. ``hold_s`` forces the hold (orbit: no ramp out).
        """
        sign = 1.0 if angle_rad >= 0.0 else -1.0
        k = ISA_G_MPS2 / self.v
        ramp_dpsi = k / self.p * -math.log(math.cos(self.bank))  # heading change of one ramp
        peak = self.bank
        if hold_s is None:
            if 2.0 * ramp_dpsi <= abs(angle_rad):
                hold_s = (abs(angle_rad) - 2.0 * ramp_dpsi) / (k * math.tan(self.bank))
            else:
                peak = math.acos(math.exp(-abs(angle_rad) * self.p / (2.0 * k)))
                hold_s = 0.0
            ramp_out = True
        else:
            ramp_out = False
        ramp_s = peak / self.p
        self.segments.append(_Segment(ramp_s, 0.0, sign * peak))
        if hold_s > 0.0:
            self.segments.append(_Segment(hold_s, sign * peak, sign * peak))
        if ramp_out:
            self.segments.append(_Segment(ramp_s, sign * peak, 0.0))

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(roll_rad, yaw_rad)`` at times ``t_s`` (yaw from 0, analytic per segment)."""
        starts = np.concatenate([[0.0], np.cumsum([s.duration_s for s in self.segments])])
        k = ISA_G_MPS2 / self.v
        yaw0 = [0.0]
        for s in self.segments:
            yaw0.append(yaw0[-1] + float(self._dyaw(s, s.duration_s, k)))
        idx = np.clip(np.searchsorted(starts, t_s, side="right") - 1, 0, len(self.segments) - 1)
        roll = np.empty_like(t_s)
        yaw = np.empty_like(t_s)
        for i, s in enumerate(self.segments):
            sel = idx == i
            if not np.any(sel):
                continue
            tau = np.clip(t_s[sel] - starts[i], 0.0, s.duration_s)
            rate = (s.roll1_rad - s.roll0_rad) / s.duration_s
            roll[sel] = s.roll0_rad + rate * tau
            yaw[sel] = yaw0[i] + self._dyaw(s, tau, k)
        return roll, yaw

    @staticmethod
    def _dyaw(s: _Segment, tau: FloatArray | float, k: float) -> FloatArray:
        rate = (s.roll1_rad - s.roll0_rad) / s.duration_s
        tau = np.asarray(tau, dtype=float)
        if abs(rate) < 1e-12:
            return k * math.tan(s.roll0_rad) * tau
        return k * (np.log(math.cos(s.roll0_rad)) - np.log(np.cos(s.roll0_rad + rate * tau))) / rate


def _quarter_turn_offsets(v: float, roll_rate_rps: float, bank_rad: float) -> tuple[float, float]:
    """(along, across) displacement of a 90 deg right turn in still air, from heading north."""
    sch = _Schedule(v, roll_rate_rps, bank_rad)
    sch.turn(math.pi / 2.0)
    t = np.linspace(0.0, sch.duration_s, 4001)
    _, yaw = sch.evaluate(t)
    return (float(np.trapezoid(v * np.cos(yaw), t)), float(np.trapezoid(v * np.sin(yaw), t)))


def synthetic(
    pattern: Pattern,
    duration_s: float,
    airspeed_mps: float = 20.0,
    height_agl_m: float = 100.0,
    ground_elevation_amsl_m: float = 0.0,
    bank_deg: float = 25.0,
    wind_ne_mps: Sequence[float] = (0.0, 0.0),
    gust_sigma_mps: float = 0.0,
    turbulence_deg: float = 0.0,
    leg_length_m: float | None = None,
    spacing_m: float | None = None,
    seed: int = 0,
    *,
    rate_hz: float = 50.0,
    roll_rate_deg_s: float = 30.0,
    n_legs: int = 4,
    gust_tau_s: float = 10.0,
    turbulence_tau_s: float = 1.0,
    start_yaw_deg: float = 0.0,
) -> Trajectory:
    """A synthetic level flight at constant true airspeed ``airspeed_mps`` and height.

    Patterns (flown in the air mass; wind drifts the ground track), all turns coordinated
    (yaw rate ``g tan(roll) / V``) with the roll ramping at ``roll_rate_deg_s`` to ``bank_deg``:

    - ``racetrack``: two straight legs of ``leg_length_m`` (default 400 m) joined by right 180 deg
      turns;
    - ``lawnmower``: parallel legs of ``leg_length_m`` (default 500 m, 25 s at 20 m/s) ``spacing_m``
      apart (default and minimum: two back-to-back 90 deg turns, about two turn radii), joined by
      90 deg turn + straight + 90 deg turn; after ``n_legs`` legs it sweeps back over the same legs;
    - ``orbit``: a continuous right turn at ``bank_deg`` (radius ``V^2 / (g tan bank)``).

    The track's bounding box is centred on (0, 0); the first heading is ``start_yaw_deg``.
    ``gust_sigma_mps`` adds smooth Gauss-Markov gusts (:func:`gauss_markov`, time constant
    ``gust_tau_s``) to each wind component; ``turbulence_deg`` adds independent ones (time
    constant ``turbulence_tau_s``) to roll, pitch and yaw; position integrates the perturbed
    attitude. ``seed`` seeds both (independent streams).
    """
    _check_positive("duration_s", duration_s)
    _check_positive("airspeed_mps", airspeed_mps)
    _check_positive("height_agl_m", height_agl_m)
    _check_positive("rate_hz", rate_hz)
    _check_positive("roll_rate_deg_s", roll_rate_deg_s)
    _check_nonneg("turbulence_deg", turbulence_deg)
    _check_positive("turbulence_tau_s", turbulence_tau_s)
    if not math.isfinite(ground_elevation_amsl_m):
        raise InputError(f"ground_elevation_amsl_m {ground_elevation_amsl_m} must be finite")
    if not 1.0 <= bank_deg <= 60.0:
        raise InputError(f"bank_deg {bank_deg} outside [1, 60]")
    if pattern not in ("racetrack", "lawnmower", "orbit"):
        raise InputError(f"unknown pattern {pattern!r}; use racetrack, lawnmower or orbit")
    v, bank, p = airspeed_mps, math.radians(bank_deg), math.radians(roll_rate_deg_s)
    sch = _Schedule(v, p, bank)
    if pattern == "orbit":
        sch.turn(1.0, hold_s=duration_s + 1.0)
    elif pattern == "racetrack":
        leg = 400.0 if leg_length_m is None else leg_length_m
        _check_positive("leg_length_m", leg)
        while sch.duration_s <= duration_s:
            sch.straight(leg)
            sch.turn(math.pi)
    else:
        leg = 500.0 if leg_length_m is None else leg_length_m
        _check_positive("leg_length_m", leg)
        if n_legs < 2:
            raise InputError(f"n_legs {n_legs} must be at least 2")
        along, across = _quarter_turn_offsets(v, p, bank)
        min_spacing = along + across
        spacing = min_spacing if spacing_m is None else spacing_m
        if not (math.isfinite(spacing) and spacing >= min_spacing - 1e-6):
            raise InputError(f"lawnmower spacing_m {spacing_m} is below the {min_spacing:.0f} m "
                             f"two turns need at {v:g} m/s and {bank_deg:g} deg bank")
        sign, k = 1.0, 0
        while sch.duration_s <= duration_s:
            sch.straight(leg)
            if k > 0 and k % (n_legs - 1) != 0:
                sign = -sign  # alternate; repeating the sign at a sweep's end flies it back
            sch.turn(sign * math.pi / 2.0)
            sch.straight(max(spacing - min_spacing, 0.0))
            sch.turn(sign * math.pi / 2.0)
            k += 1
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    t = np.arange(n) / rate_hz
    roll, yaw = sch.evaluate(t)
    yaw = yaw + math.radians(start_yaw_deg)
    pitch = np.zeros(n)
    gust_ss, turb_ss = np.random.SeedSequence(seed).spawn(2)
    rng_turb = np.random.default_rng(turb_ss)
    sig = math.radians(turbulence_deg)
    roll = roll + gauss_markov(n, 1.0 / rate_hz, sig, turbulence_tau_s, rng_turb)
    pitch = pitch + gauss_markov(n, 1.0 / rate_hz, sig, turbulence_tau_s, rng_turb)
    yaw = yaw + gauss_markov(n, 1.0 / rate_hz, sig, turbulence_tau_s, rng_turb)
    wn, we = _wind(n, 1.0 / rate_hz, wind_ne_mps, gust_sigma_mps, gust_tau_s,
                   np.random.default_rng(gust_ss))
    tas = np.full(n, float(v))
    north, east = _centred(*integrate_ne(t, tas, yaw, pitch, wn, we))
    height = np.full(n, float(height_agl_m))
    return Trajectory(t, north, east, ground_elevation_amsl_m + height, height, roll, pitch, yaw,
                      tas, wn, we, rate_hz=rate_hz, source=f"synthetic {pattern}")


# ------------------------------------------------------------------------------------------------
# A real log's attitude and airspeed history
# ------------------------------------------------------------------------------------------------


def _check_gaps(name: str, t: FloatArray, t0: float, t1: float, max_gap_s: float,
                source: str) -> None:
    inside = t[(t >= t0) & (t <= t1)]
    edges = np.concatenate([[t0], inside, [t1]])
    gaps = np.diff(edges)
    i = int(np.argmax(gaps))
    if gaps[i] > max_gap_s:
        raise InputError(f"{source}: {name} has a {gaps[i]:.1f} s gap at t = {edges[i]:.1f} s "
                         f"(max_gap_s {max_gap_s:g}); crop with t_start_s/t_end_s")


def from_log(
    log: TelemetryLog,
    wind_ne_mps: Sequence[float] = (0.0, 0.0),
    gust_sigma_mps: float = 0.0,
    seed: int = 0,
    *,
    gust_tau_s: float = 10.0,
    height_agl_m: float = 100.0,
    flatten: bool = False,
    ground_elevation_amsl_m: float = 0.0,
    rate_hz: float = 50.0,
    t_start_s: float | None = None,
    t_end_s: float | None = None,
    max_gap_s: float = 2.0,
    min_airspeed_mps: float = 3.0,
) -> Trajectory:
    """The real flight of ``log`` as simulator truth, with the position rebuilt in simulated wind.

    Attitude is the logged ATTITUDE (roll, pitch, yaw; yaw and roll unwrapped before
    interpolation), true airspeed is VFR_HUD's equivalent airspeed through
    :func:`~fusion.kinematics.tas_from_eas` at the logged AMSL altitude. Both are interpolated
    **by time** onto a uniform ``rate_hz`` clock over the time both streams cover (optionally
    cropped to ``[t_start_s, t_end_s]``, boot seconds); a gap above ``max_gap_s`` in either stream
    is an error rather than a fabricated straight line. The position is integrated with the
    simulated wind (``wind_ne_mps`` plus ``gust_sigma_mps`` Gauss-Markov gusts), so truth is
    kinematically consistent whatever the wind was on the day, and centred on (0, 0). Gusts are
    :func:`gauss_markov` noise (time constant ``gust_tau_s``) seeded by ``seed``.

    Height: the log's altitude profile shifted so its mean height above ground is
    ``height_agl_m``, or constant ``height_agl_m`` with ``flatten=True``.

    Raises :class:`~fusion.errors.MissingStreamError` naming ATTITUDE or VFR_HUD when the log
    lacks them (or VFR_HUD airspeed never exceeds ``min_airspeed_mps``: no airspeed sensor).
    """
    source = log.report.source or "telemetry log"
    if not log.attitude:
        raise MissingStreamError(f"{source}: no ATTITUDE samples; a log trajectory needs the "
                                 "logged attitude")
    if not log.air_data:
        raise MissingStreamError(f"{source}: no VFR_HUD samples; a log trajectory needs the "
                                 "logged airspeed")
    for name, value in (("height_agl_m", height_agl_m), ("rate_hz", rate_hz),
                        ("max_gap_s", max_gap_s)):
        _check_positive(name, value)
    if not math.isfinite(ground_elevation_amsl_m):
        raise InputError(f"ground_elevation_amsl_m {ground_elevation_amsl_m} must be finite")
    t_att = np.array([s.t_s for s in log.attitude])
    att = np.array([(s.roll_rad, s.pitch_rad, s.yaw_rad) for s in log.attitude])
    t_air = np.array([s.t_s for s in log.air_data])
    eas = np.array([s.airspeed_eas_mps for s in log.air_data])
    alt = np.array([s.alt_amsl_m for s in log.air_data])
    if float(eas.max()) <= min_airspeed_mps:
        raise MissingStreamError(f"{source}: VFR_HUD airspeed never exceeds {min_airspeed_mps:g} "
                                 "m/s (no airspeed sensor?); a log trajectory needs airspeed")
    t0 = max(t_att[0], t_air[0], -math.inf if t_start_s is None else t_start_s)
    t1 = min(t_att[-1], t_air[-1], math.inf if t_end_s is None else t_end_s)
    if not t1 - t0 >= 1.0:
        raise InputError(f"{source}: ATTITUDE and VFR_HUD overlap for less than 1 s in the "
                         "requested time range")
    _check_gaps("ATTITUDE", t_att, t0, t1, max_gap_s, source)
    _check_gaps("VFR_HUD", t_air, t0, t1, max_gap_s, source)
    n = int(math.floor((t1 - t0) * rate_hz + 1e-9)) + 1
    t = t0 + np.arange(n) / rate_hz
    roll = np.interp(t, t_att, np.unwrap(att[:, 0]))
    roll = (roll + math.pi) % (2.0 * math.pi) - math.pi
    pitch = np.interp(t, t_att, att[:, 1])
    yaw = np.interp(t, t_att, np.unwrap(att[:, 2]))
    alt_t = np.interp(t, t_air, alt)
    tas = tas_from_eas(np.interp(t, t_air, eas), alt_t)
    height = (np.full(n, float(height_agl_m)) if flatten
              else height_agl_m + alt_t - float(np.mean(alt_t)))
    if float(height.min()) < _MIN_HEIGHT_M:
        raise InputError(f"{source}: height_agl_m {height_agl_m:g} puts the flight "
                         f"{height.min():.1f} m above ground (the log's altitude varies by "
                         f"{np.ptp(alt_t):.0f} m); raise it or use flatten=True")
    wn, we = _wind(n, 1.0 / rate_hz, wind_ne_mps, gust_sigma_mps, gust_tau_s,
                   np.random.default_rng(seed))
    north, east = _centred(*integrate_ne(t, tas, yaw, pitch, wn, we))
    return Trajectory(t, north, east, ground_elevation_amsl_m + height, height, roll, pitch, yaw,
                      tas, wn, we, rate_hz=rate_hz, source=source)
