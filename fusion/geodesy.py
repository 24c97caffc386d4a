"""Geodetic <-> local NED conversion through pymap3d (WGS-84), never a metres-per-degree.

A :class:`LocalTangentPlane` is the navigation frame of one map: NED axes tangent to the WGS-84
ellipsoid at its origin ``(lat0_deg, lon0_deg, h0_m)``; ``h0_m`` is the map's ground elevation
(AMSL, treated as ellipsoidal height: the geoid offset cancels because every altitude that enters
the frame is AMSL too). ``down = -(alt_amsl_m - h0_m)`` for points near the origin.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class LocalTangentPlane:
    """A local NED frame anchored at ``(lat0_deg, lon0_deg, h0_m)`` (degrees, degrees, metres AMSL)."""

    lat0_deg: float
    lon0_deg: float
    h0_m: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lat0_deg) and -90.0 < self.lat0_deg < 90.0):
            raise InputError(f"local tangent plane: latitude {self.lat0_deg} outside (-90, 90)")
        if not (np.isfinite(self.lon0_deg) and -180.0 <= self.lon0_deg <= 360.0):
            raise InputError(f"local tangent plane: longitude {self.lon0_deg} outside [-180, 360]")
        if not np.isfinite(self.h0_m):
            raise InputError("local tangent plane: origin height is not finite")

    def ned_from_geodetic(
        self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike | None = None
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(north_m, east_m, down_m)`` of geodetic points; ``alt_m`` defaults to the origin height."""
        lat = np.asarray(lat_deg, dtype=float)
        lon = np.asarray(lon_deg, dtype=float)
        alt = np.full_like(lat, self.h0_m) if alt_m is None else np.asarray(alt_m, dtype=float)
        n, e, d = pymap3d.geodetic2ned(lat, lon, alt, self.lat0_deg, self.lon0_deg, self.h0_m)
        return np.asarray(n, dtype=float), np.asarray(e, dtype=float), np.asarray(d, dtype=float)

    def geodetic_from_ned(
        self, north_m: ArrayLike, east_m: ArrayLike, down_m: ArrayLike | None = None
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(lat_deg, lon_deg, alt_m)`` of local NED points; ``down_m`` defaults to 0 (the ground).

        Arrays go through ``pymap3d.ned2geodetic``. A single point within
        :data:`FAST_INVERSE_RANGE_M` of the origin is found faster by inverting pymap3d's own
        forward conversion :meth:`ned_from_geodetic` with a fixed-Jacobian Newton iteration, to
        :data:`FAST_INVERSE_TOL_M` in the forward map (else the pymap3d call decides); a scalar
        ``ned2geodetic`` costs ~0.18 ms of CPU, the inverse ~0.045 ms (load 5). The iteration
        evaluates the forward conversion with the origin's part computed once
        (:func:`_ned_forward`, bit-identical to ``pymap3d.geodetic2ned``): ~0.021 ms against
        0.051-0.080 ms before (docs/replay.md, load 1.2-1.6).
        """
        n = np.asarray(north_m, dtype=float)
        e = np.asarray(east_m, dtype=float)
        d = np.zeros_like(n) if down_m is None else np.asarray(down_m, dtype=float)
        if n.ndim == 0 and e.ndim == 0 and d.ndim == 0:
            got = self._inverse_scalar(float(n), float(e), float(d))
            if got is not None:
                return got
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, self.lat0_deg, self.lon0_deg, self.h0_m)
        return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float), np.asarray(alt, dtype=float)

    def _inverse_scalar(self, n: float, e: float, d: float
                        ) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        """Newton inverse of the forward conversion for one point (None: not applicable)."""
        if not (math.isfinite(n) and math.isfinite(e) and math.isfinite(d)):
            return None
        if math.hypot(n, e, d) > FAST_INVERSE_RANGE_M:
            return None
        j_inv = _forward_jacobian_inverse(self.lat0_deg, self.lon0_deg, self.h0_m)
        forward = _ned_forward(self.lat0_deg, self.lon0_deg, self.h0_m)
        target = np.array([n, e, d])
        x = np.array([self.lat0_deg, self.lon0_deg, self.h0_m]) + j_inv @ target
        for _ in range(4):
            lat, lon, alt = x.tolist()  # the same doubles as Python floats (cheaper scalar maths)
            fn, fe, fd = forward(lat, lon, alt)
            r0, r1, r2 = n - fn, e - fe, d - fd  # = target - [fn, fe, fd], element by element
            if abs(r0) < FAST_INVERSE_TOL_M and abs(r1) < FAST_INVERSE_TOL_M \
                    and abs(r2) < FAST_INVERSE_TOL_M:
                return np.asarray(x[0]), np.asarray(x[1]), np.asarray(x[2])
            x = x + j_inv @ np.array([r0, r1, r2])
        return None


FAST_INVERSE_RANGE_M = 50_000.0
"""Single points closer than this to the origin use the Newton inverse (it converges at a rate of
about range / Earth radius per iteration: 3 iterations to 1e-6 m at 50 km)."""
FAST_INVERSE_TOL_M = 1e-6
"""Forward-conversion residual (m, each NED axis) at which the Newton inverse stops."""


_WGS84_A_M = 6378137.0
_WGS84_B_M = 6356752.31424518  # pymap3d's "wgs84" ellipsoid axes
_A2 = _WGS84_A_M**2
_B_OVER_A_2 = (_WGS84_B_M / _WGS84_A_M) ** 2


def _ecef_from_geodetic(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """ECEF (m) of one WGS-84 point: ``pymap3d.geodetic2ecef``'s formula with the same numpy
    functions and the same operations in the same order (so the same bits), without its
    per-call ellipsoid construction."""
    lat = np.radians(lat_deg)
    lon = np.radians(lon_deg)
    clat, slat = float(np.cos(lat)), float(np.sin(lat))
    n = _A2 / float(np.hypot(_WGS84_A_M * clat, _WGS84_B_M * slat))
    return ((n + alt_m) * clat * float(np.cos(lon)), (n + alt_m) * clat * float(np.sin(lon)),
            (n * _B_OVER_A_2 + alt_m) * slat)


NedForward = Callable[[float, float, float], tuple[float, float, float]]


@lru_cache(maxsize=32)
def _ned_forward(lat0_deg: float, lon0_deg: float, h0_m: float) -> NedForward:
    """``pymap3d.geodetic2ned(lat, lon, h, lat0, lon0, h0)`` for one point with the origin's ECEF
    position and trigonometry computed once: the same operations as pymap3d's
    ``geodetic2enu``/``uvw2enu``, so bit-identical results (``tests/test_geodesy_fast.py``), ~4x
    cheaper. Falls back to pymap3d itself if a probe point disagrees (another pymap3d)."""
    x0, y0, z0 = _ecef_from_geodetic(lat0_deg, lon0_deg, h0_m)
    lat0, lon0 = np.radians(lat0_deg), np.radians(lon0_deg)
    cl, sl = float(np.cos(lat0)), float(np.sin(lat0))
    co, so = float(np.cos(lon0)), float(np.sin(lon0))

    def forward(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        x, y, z = _ecef_from_geodetic(lat_deg, lon_deg, alt_m)
        u, v, w = x - x0, y - y0, z - z0
        t = co * u + so * v
        east = -so * u + co * v
        up = cl * t + sl * w
        north = -sl * t + cl * w
        return north, east, -up

    def reference(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        fn, fe, fd = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, lat0_deg, lon0_deg, h0_m)
        return float(fn), float(fe), float(fd)

    probes = [(lat0_deg + 0.0123456789, lon0_deg - 0.0234567891, h0_m + 123.456),
              (lat0_deg - 0.2, lon0_deg + 0.3, h0_m - 50.0)]
    if any(forward(*p) != reference(*p) for p in probes):
        return reference
    return forward


@lru_cache(maxsize=32)
def _forward_jacobian_inverse(lat0_deg: float, lon0_deg: float, h0_m: float) -> FloatArray:
    """Inverse of d(north, east, down) / d(lat_deg, lon_deg, alt_m) at the origin, by central
    differences of pymap3d's forward conversion (only the iteration's preconditioner: the
    answer's accuracy comes from the forward conversion itself)."""
    steps = np.array([1e-5, 1e-5, 1.0])
    J = np.empty((3, 3))
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = steps[k]
        plus = pymap3d.geodetic2ned(lat0_deg + dx[0], lon0_deg + dx[1], h0_m + dx[2], lat0_deg,
                                    lon0_deg, h0_m)
        minus = pymap3d.geodetic2ned(lat0_deg - dx[0], lon0_deg - dx[1], h0_m - dx[2], lat0_deg,
                                     lon0_deg, h0_m)
        J[:, k] = (np.array(plus, dtype=float) - np.array(minus, dtype=float)) / (2.0 * steps[k])
    out: FloatArray = np.asarray(np.linalg.inv(J), dtype=np.float64)
    out.setflags(write=False)
    return out
