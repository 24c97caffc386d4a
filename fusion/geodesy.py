"""Geodetic <-> local NED conversion through pymap3d (WGS-84), never a metres-per-degree.

A :class:`LocalTangentPlane` is the navigation frame of one map: NED axes tangent to the WGS-84
ellipsoid at its origin ``(lat0_deg, lon0_deg, h0_m)``; ``h0_m`` is the map's ground elevation
(AMSL, treated as ellipsoidal height: the geoid offset cancels because every altitude that enters
the frame is AMSL too). ``down = -(alt_amsl_m - h0_m)`` for points near the origin.
"""

from __future__ import annotations

from dataclasses import dataclass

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
        """``(lat_deg, lon_deg, alt_m)`` of local NED points; ``down_m`` defaults to 0 (the ground)."""
        n = np.asarray(north_m, dtype=float)
        e = np.asarray(east_m, dtype=float)
        d = np.zeros_like(n) if down_m is None else np.asarray(down_m, dtype=float)
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, self.lat0_deg, self.lon0_deg, self.h0_m)
        return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float), np.asarray(alt, dtype=float)
