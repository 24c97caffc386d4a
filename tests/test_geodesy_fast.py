"""The scalar NED -> geodetic inverse's cached-origin forward conversion (fusion/geodesy.py) gives
pymap3d's bits exactly, so every solution and fix it converts is unchanged."""

from __future__ import annotations

import numpy as np
import pymap3d

from fusion.geodesy import LocalTangentPlane, _forward_jacobian_inverse, _ned_forward

TOL_M = 1e-6


def _reference_inverse(ltp: LocalTangentPlane, n: float, e: float, d: float
                       ) -> tuple[float, float, float] | None:
    """The Newton inverse as it was, with pymap3d's forward conversion in the loop."""
    j_inv = _forward_jacobian_inverse(ltp.lat0_deg, ltp.lon0_deg, ltp.h0_m)
    target = np.array([n, e, d])
    x = np.array([ltp.lat0_deg, ltp.lon0_deg, ltp.h0_m]) + j_inv @ target
    for _ in range(4):
        fn, fe, fd = pymap3d.geodetic2ned(x[0], x[1], x[2], ltp.lat0_deg, ltp.lon0_deg, ltp.h0_m)
        r = target - np.array([float(fn), float(fe), float(fd)])
        if abs(r[0]) < TOL_M and abs(r[1]) < TOL_M and abs(r[2]) < TOL_M:
            return float(x[0]), float(x[1]), float(x[2])
        x = x + j_inv @ r
    return None


def test_forward_conversion_is_bit_identical_to_pymap3d() -> None:
    rng = np.random.default_rng(11)
    for _ in range(60):
        lat0, lon0 = float(rng.uniform(-85.0, 85.0)), float(rng.uniform(-180.0, 360.0))
        h0 = float(rng.uniform(-100.0, 4000.0))
        forward = _ned_forward(lat0, lon0, h0)
        for k in range(100):
            p = (lat0 + float(rng.normal(0.0, 0.4)), lon0 + float(rng.normal(0.0, 0.4)),
                 h0 + float(rng.normal(0.0, 500.0)))
            if k % 2:  # numpy scalars, as the Newton iteration passes them
                p = tuple(np.float64(v) for v in p)
            expected = tuple(float(v) for v in pymap3d.geodetic2ned(*p, lat0, lon0, h0))
            assert forward(*p) == expected


def test_scalar_inverse_is_unchanged_bit_for_bit() -> None:
    rng = np.random.default_rng(12)
    for lat0, lon0, h0 in ((60.68, 22.0, 25.0), (-33.9, 151.2, 40.0), (47.4, 8.5, 410.0)):
        ltp = LocalTangentPlane(lat0, lon0, h0)
        for _ in range(200):
            n, e = (float(v) for v in rng.normal(0.0, 3000.0, size=2))
            d = float(rng.normal(0.0, 100.0))
            expected = _reference_inverse(ltp, n, e, d)
            got = ltp._inverse_scalar(n, e, d)
            assert expected is not None and got is not None
            assert tuple(float(v) for v in got) == expected
            lat, lon, alt = ltp.geodetic_from_ned(n, e, d)
            assert (float(lat), float(lon), float(alt)) == expected
