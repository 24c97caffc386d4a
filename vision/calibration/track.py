"""The autopilot's own pose history (AHRS attitude, GPS position, baro height) for calibration.

A :class:`NavTrack` holds arrays on the **autopilot time base** (boot seconds): the AHRS attitude
(aerospace ZYX Euler angles, radians, yaw unwrapped so it can be interpolated), the valid GPS
positions in the map's local NED frame (metres, with their 1-sigma horizontal accuracy), and the
camera height above the flat map ground from the barometer (``alt_amsl_m - ground elevation``,
as replay computes it). :meth:`NavTrack.at` gives all of them at any times, so the calibration can
ask for the pose at ``t_camera - video_offset`` for a trial offset.

Attitude is evaluated by Gaussian kernel regression (width ``attitude_kernel_s``, by default the
median AHRS sample interval), not by linear interpolation: with white AHRS noise, a linearly
interpolated value is noisier at a sample instant than half-way between samples (variance
sigma^2 against sigma^2 / 2), so a fit over the clock offset would be pulled towards offsets that put
the frames half-way between AHRS samples (measured: 0.28 s for a true 0.30 s). A kernel at least
one sample interval wide makes the noise level independent of the phase and the cost smooth in
the offset; it preserves linear trends, and its curvature bias (``kernel^2 x'' / 2``, ~0.03 deg
for a 50 deg/s^2 roll acceleration at 20 Hz) is symmetric in time. Position and height are
interpolated linearly (their per-frame priors are weak, so their ripple does not matter).

:class:`NavTrackBuilder` accumulates :mod:`fusion.types` samples one by one (offline readers and
the online calibrator use the same code). Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.config import GpsConfig
from fusion.errors import MissingStreamError
from fusion.geodesy import LocalTangentPlane
from fusion.models import gps_horizontal_sigma_m
from fusion.types import AirDataSample, AttitudeSample, GpsSample

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

MAX_GPS_GAP_S = 1.5
"""A time is covered by GPS when valid fixes bracket it no more than this far apart (s)."""


@dataclass(frozen=True, slots=True)
class TrackPose:
    """Interpolated poses at ``K`` times: Euler angles (rad), NED position (m), height AGL (m)."""

    roll_rad: FloatArray
    pitch_rad: FloatArray
    yaw_rad: FloatArray
    north_m: FloatArray
    east_m: FloatArray
    height_agl_m: FloatArray
    gps_sigma_m: FloatArray


def _frozen(a: ArrayLike) -> FloatArray:
    out = np.array(a, dtype=float, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class NavTrack:
    """AHRS, GPS and baro histories on the autopilot clock (see the module docstring)."""

    att_t_s: FloatArray
    roll_rad: FloatArray
    pitch_rad: FloatArray
    yaw_rad: FloatArray  # unwrapped
    gps_t_s: FloatArray
    north_m: FloatArray
    east_m: FloatArray
    gps_sigma_m: FloatArray
    hgt_t_s: FloatArray
    height_agl_m: FloatArray
    attitude_kernel_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("att_t_s", "gps_t_s", "hgt_t_s"):
            t = getattr(self, name)
            if t.size < 2:
                stream = {"att_t_s": "attitude", "gps_t_s": "valid GPS", "hgt_t_s": "air data"}
                raise MissingStreamError(f"calibration track: fewer than 2 {stream[name]} samples")
            if np.any(np.diff(t) <= 0.0):
                raise MissingStreamError(f"calibration track: {name} is not strictly increasing")

    @classmethod
    def from_arrays(cls, att_t_s: ArrayLike, roll_rad: ArrayLike, pitch_rad: ArrayLike,
                    yaw_rad: ArrayLike, gps_t_s: ArrayLike, north_m: ArrayLike, east_m: ArrayLike,
                    gps_sigma_m: ArrayLike, hgt_t_s: ArrayLike, height_agl_m: ArrayLike,
                    attitude_kernel_s: float | None = None) -> NavTrack:
        """Build from arrays (copied, read-only); ``yaw_rad`` is unwrapped here.

        ``attitude_kernel_s`` None: the median AHRS sample interval (0: linear interpolation).
        """
        t_att = np.asarray(att_t_s, dtype=float)
        if attitude_kernel_s is None:
            attitude_kernel_s = float(np.median(np.diff(t_att))) if t_att.size > 1 else 0.0
        return cls(_frozen(att_t_s), _frozen(roll_rad), _frozen(pitch_rad),
                   _frozen(np.unwrap(np.asarray(yaw_rad, dtype=float))), _frozen(gps_t_s),
                   _frozen(north_m), _frozen(east_m),
                   _frozen(np.broadcast_to(np.asarray(gps_sigma_m, float),
                                           np.shape(np.asarray(gps_t_s))).copy()),
                   _frozen(hgt_t_s), _frozen(height_agl_m), float(attitude_kernel_s))

    def attitude_at(self, t_s: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Roll, pitch, unwrapped yaw (rad) at ``t_s`` (kernel regression, see module docstring)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        ta, sig = self.att_t_s, self.attitude_kernel_s
        if sig <= 0.0:
            return (np.interp(t, ta, self.roll_rad), np.interp(t, ta, self.pitch_rad),
                    np.interp(t, ta, self.yaw_rad))
        dt = float(np.median(np.diff(ta)))
        half = int(math.ceil(4.0 * sig / max(dt, 1e-9))) + 1
        i = np.searchsorted(ta, t)
        idx = i[:, None] + np.arange(-half, half)[None, :]
        inside = (idx >= 0) & (idx < ta.size)
        idx = np.clip(idx, 0, ta.size - 1)
        w = np.exp(-0.5 * ((ta[idx] - t[:, None]) / sig) ** 2) * inside
        w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
        return ((w * self.roll_rad[idx]).sum(1), (w * self.pitch_rad[idx]).sum(1),
                (w * self.yaw_rad[idx]).sum(1))

    def at(self, t_s: ArrayLike) -> TrackPose:
        """The pose at autopilot times ``t_s`` (1-D; clamped at the ends)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        roll, pitch, yaw = self.attitude_at(t)
        return TrackPose(
            roll, pitch, yaw, np.interp(t, self.gps_t_s, self.north_m),
            np.interp(t, self.gps_t_s, self.east_m), np.interp(t, self.hgt_t_s, self.height_agl_m),
            np.interp(t, self.gps_t_s, self.gps_sigma_m))

    def covered(self, t_s: ArrayLike, margin_s: float = 0.0) -> BoolArray:
        """True where attitude, height and valid GPS (gap <= MAX_GPS_GAP_S) cover ``t ± margin``."""
        t = np.asarray(t_s, dtype=float)
        ok = np.ones(t.shape, bool)
        for tt in (self.att_t_s, self.hgt_t_s, self.gps_t_s):
            ok &= (t - margin_s >= tt[0]) & (t + margin_s <= tt[-1])
        i = np.clip(np.searchsorted(self.gps_t_s, t, side="right"), 1, self.gps_t_s.size - 1)
        gap = self.gps_t_s[i] - self.gps_t_s[i - 1]
        return ok & (gap <= MAX_GPS_GAP_S)


@dataclass(slots=True)
class NavTrackBuilder:
    """Accumulates attitude, air-data and GPS samples into a :class:`NavTrack`.

    GPS is kept only while healthy: a 3D fix of at least ``gps.min_fix_type`` with a 1-sigma
    horizontal accuracy within ``gps.max_h_acc_m`` (the same rules as the navigator). Samples out
    of time order are ignored (counted in ``skipped``).
    """

    ltp: LocalTangentPlane
    ground_elevation_amsl_m: float
    gps: GpsConfig = field(default_factory=GpsConfig)
    skipped: int = 0
    _att: list[tuple[float, float, float, float]] = field(default_factory=list)
    _gps: list[tuple[float, float, float, float]] = field(default_factory=list)
    _hgt: list[tuple[float, float]] = field(default_factory=list)

    def add(self, sample: object) -> None:
        """Add one AttitudeSample, AirDataSample or GpsSample (other types are ignored)."""
        if isinstance(sample, AttitudeSample):
            self._append(self._att, (sample.t_s, sample.roll_rad, sample.pitch_rad, sample.yaw_rad))
        elif isinstance(sample, AirDataSample):
            self._append(self._hgt, (sample.t_s, sample.alt_amsl_m - self.ground_elevation_amsl_m))
        elif isinstance(sample, GpsSample) and self.gps_healthy(sample):
            n, e, _ = self.ltp.ned_from_geodetic(sample.lat_deg, sample.lon_deg)
            sigma = gps_horizontal_sigma_m(sample, self.gps)
            self._append(self._gps, (sample.t_s, float(n), float(e), sigma))

    def gps_healthy(self, sample: GpsSample) -> bool:
        """Whether a GPS sample is good enough to serve as calibration truth."""
        return (sample.has_3d_fix and sample.fix_type >= self.gps.min_fix_type
                and gps_horizontal_sigma_m(sample, self.gps) <= self.gps.max_h_acc_m)

    def _append(self, rows: list[Any], row: tuple[float, ...]) -> None:
        if rows and row[0] <= rows[-1][0]:
            self.skipped += 1
            return
        if all(math.isfinite(v) for v in row):
            rows.append(row)

    @property
    def last_gps_t_s(self) -> float:
        """Time of the newest healthy GPS fix (-inf before the first)."""
        return self._gps[-1][0] if self._gps else -math.inf

    def track(self) -> NavTrack:
        """The accumulated track; MissingStreamError when a stream has fewer than 2 samples."""
        a = np.array(self._att, dtype=float).reshape(-1, 4)
        g = np.array(self._gps, dtype=float).reshape(-1, 4)
        h = np.array(self._hgt, dtype=float).reshape(-1, 2)
        return NavTrack.from_arrays(a[:, 0], a[:, 1], a[:, 2], a[:, 3], g[:, 0], g[:, 1], g[:, 2],
                                    g[:, 3], h[:, 0], h[:, 1])
