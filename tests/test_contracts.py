"""Contract tests for the shared types, rotations, geodesy, kinematics and metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.errors import InputError, InvalidSampleError
from fusion.geodesy import LocalTangentPlane
from fusion.kinematics import (
    air_density_kg_m3,
    dead_reckon,
    eas_from_tas,
    ground_velocity_ne,
    tas_from_eas,
)
from fusion.metrics import (
    chi2_quantile_2dof,
    ellipse_coverage,
    error_slope_mps,
    horizontal_error_stats,
    nees,
    per_axis_nees,
)
from fusion.rotations import euler_from_nav_R_body, nav_R_body_from_euler, wrap_pi
from fusion.types import (
    AirDataSample,
    AttitudeSample,
    CameraFrame,
    GpsSample,
    NavMode,
    NavSolution,
    VisionFix,
    horizontal_sigma_m,
)


# ----------------------------------------------------------------------------- types
def test_samples_refuse_nan_and_inf_with_named_field() -> None:
    with pytest.raises(InvalidSampleError, match="roll_rad"):
        AttitudeSample(1.0, math.nan, 0.0, 0.0)
    with pytest.raises(InvalidSampleError, match="airspeed_eas_mps"):
        AirDataSample(1.0, math.inf, 100.0)
    with pytest.raises(InvalidSampleError, match="t_s"):
        GpsSample(math.nan, 60.0, 22.0, 10.0, 3)
    with pytest.raises(InvalidSampleError, match="lat/lon"):
        GpsSample(1.0, 95.0, 22.0, 10.0, 3)
    with pytest.raises(InvalidSampleError, match="uint8"):
        CameraFrame(0.0, np.zeros((4, 4, 3), np.float32))


def test_gps_unknown_position_is_not_a_fix() -> None:
    assert GpsSample(1.0, 60.0, 22.0, 10.0, 3).has_3d_fix
    assert not GpsSample(1.0, 0.0, 0.0, 0.0, 3).has_3d_fix
    assert not GpsSample(1.0, 60.0, 22.0, 10.0, 2).has_3d_fix


def test_fix_covariance_validated_and_read_only() -> None:
    fix = VisionFix(1.0, 2.0, 3.0, np.diag([4.0, 9.0, 0.01]), yaw_rad=0.1)
    assert fix.covariance.shape == (3, 3)
    with pytest.raises(ValueError):
        fix.covariance[0, 0] = 1.0
    with pytest.raises(InvalidSampleError, match="shape"):
        VisionFix(1.0, 2.0, 3.0, np.eye(3))  # yaw absent -> 2x2 expected
    with pytest.raises(InvalidSampleError, match="positive definite"):
        VisionFix(1.0, 2.0, 3.0, np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(InvalidSampleError, match="symmetric"):
        VisionFix(1.0, 2.0, 3.0, np.array([[1.0, 0.5], [0.0, 1.0]]))


def test_eph_is_sigma_of_least_certain_axis() -> None:
    assert horizontal_sigma_m(np.diag([9.0, 4.0])) == pytest.approx(3.0)
    c, s = math.cos(0.3), math.sin(0.3)
    R = np.array([[c, -s], [s, c]])
    assert horizontal_sigma_m(R @ np.diag([16.0, 1.0]) @ R.T) == pytest.approx(4.0)
    sol = NavSolution(0.0, 60.0, 22.0, 0.0, 0.0, np.diag([1.0, 4.0]), 0.0, 0.0, 0.0, NavMode.GPS)
    assert sol.eph_m == pytest.approx(2.0)


# ----------------------------------------------------------------------------- rotations
def test_euler_round_trip_and_axes() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        r, p, y = rng.uniform(-3.1, 3.1), rng.uniform(-1.5, 1.5), rng.uniform(-3.1, 3.1)
        r2, p2, y2 = euler_from_nav_R_body(nav_R_body_from_euler(r, p, y))
        assert (r2, p2, y2) == pytest.approx((r, p, y), abs=1e-9)
    # yaw 90 deg: the nose (body x) points east
    assert nav_R_body_from_euler(0, 0, math.pi / 2) @ [1, 0, 0] == pytest.approx([0, 1, 0], abs=1e-12)
    # pitch up: the nose points up (negative down)
    assert (nav_R_body_from_euler(0, 0.3, 0) @ [1, 0, 0])[2] < 0
    # roll right: the right wing (body y) points down
    assert (nav_R_body_from_euler(0.3, 0, 0) @ [0, 1, 0])[2] > 0
    assert wrap_pi(3 * math.pi) == pytest.approx(-math.pi)


# ----------------------------------------------------------------------------- geodesy
def test_local_tangent_plane_round_trip_and_scale() -> None:
    ltp = LocalTangentPlane(60.4, 22.46, 30.0)
    lat, lon, alt = ltp.geodetic_from_ned(np.array([100.0, -250.0]), np.array([-50.0, 400.0]))
    n, e, d = ltp.ned_from_geodetic(lat, lon, alt)
    assert n == pytest.approx([100.0, -250.0], abs=1e-6)
    assert e == pytest.approx([-50.0, 400.0], abs=1e-6)
    # one arc-minute of latitude is ~1852 m (the nautical mile), not a hand-made constant
    n1, _, _ = ltp.ned_from_geodetic(60.4 + 1 / 60, 22.46)
    assert 1850.0 < float(n1) < 1862.0
    with pytest.raises(InputError):
        LocalTangentPlane(math.nan, 0.0)


@pytest.mark.parametrize("origin", [(60.4, 22.46, 30.0), (-33.9, 151.2, 5.0), (78.2, 15.6, 400.0)])
def test_scalar_inverse_equals_pymap3d_and_far_points_fall_back(origin) -> None:  # type: ignore[no-untyped-def]
    import pymap3d

    ltp = LocalTangentPlane(*origin)
    rng = np.random.default_rng(8)
    for n, e, d in [(0.0, 0.0, 0.0), *rng.uniform([-3e4, -3e4, -800.0], [3e4, 3e4, 50.0], (40, 3)),
                    (2e5, -1e5, -300.0)]:  # the last one is beyond the fast range
        lat, lon, alt = ltp.geodetic_from_ned(float(n), float(e), float(d))
        ref = pymap3d.ned2geodetic(n, e, d, *origin)
        back = ltp.ned_from_geodetic(lat, lon, alt)
        assert np.abs(np.array(back, dtype=float) - [n, e, d]).max() < 2e-6  # metres
        assert abs(float(lat) - ref[0]) < 1e-10 and abs(float(lon) - ref[1]) < 1e-10  # deg
        assert abs(float(alt) - ref[2]) < 1e-5
        assert np.ndim(lat) == 0
    lat, _, _ = ltp.geodetic_from_ned(math.nan, 0.0)  # non-finite: pymap3d's own answer (NaN)
    assert math.isnan(float(lat))


# ----------------------------------------------------------------------------- kinematics
def test_tas_eas_isa() -> None:
    assert air_density_kg_m3(0.0) == pytest.approx(1.225)
    assert air_density_kg_m3(1000.0) == pytest.approx(1.1116, rel=1e-3)  # ISA table
    assert tas_from_eas(20.0, 0.0) == pytest.approx(20.0)
    assert tas_from_eas(20.0, 1000.0) == pytest.approx(20.0 * math.sqrt(1.225 / 1.1116), rel=1e-3)
    assert eas_from_tas(tas_from_eas(17.0, 2500.0), 2500.0) == pytest.approx(17.0)


def test_ground_velocity_is_air_velocity_plus_wind() -> None:
    vn, ve = ground_velocity_ne(20.0, math.pi / 2, 0.0, 3.0, -4.0)
    assert (float(vn), float(ve)) == pytest.approx((3.0, 16.0))
    vn, ve = ground_velocity_ne(20.0, 0.0, math.radians(60), 0.0, 0.0)
    assert float(vn) == pytest.approx(10.0)


def test_dead_reckon_constant_turn_matches_circle() -> None:
    V, omega = 20.0, 0.1
    t = np.linspace(0.0, 2 * math.pi / omega, 20001)
    yaw = omega * t
    n, e = dead_reckon(t, np.full_like(t, V), yaw, np.zeros_like(t))
    R = V / omega
    assert n == pytest.approx(R * np.sin(yaw), abs=1e-3)
    assert e == pytest.approx(R * (1 - np.cos(yaw)), abs=1e-3)


def test_dead_reckon_refuses_time_going_backwards() -> None:
    with pytest.raises(ValueError, match="non-decreasing"):
        dead_reckon(np.array([0.0, 1.0, 0.5]), 20.0, 0.0, 0.0)


# ----------------------------------------------------------------------------- metrics
def test_error_stats_known_values() -> None:
    e = np.array([[3.0, 4.0], [0.0, 1.0], [6.0, 8.0]])
    s = horizontal_error_stats(e)
    assert (s.mean, s.median, s.max) == pytest.approx((16 / 3, 5.0, 10.0))
    with pytest.raises(ValueError):
        horizontal_error_stats(np.zeros((0, 2)))


def test_coverage_of_true_gaussian_matches_levels_within_3_sigma() -> None:
    rng = np.random.default_rng(7)
    n = 20000
    L = np.array([[3.0, 0.0], [1.5, 1.0]])
    P = L @ L.T
    err = rng.standard_normal((n, 2)) @ L.T
    cov = np.broadcast_to(P, (n, 2, 2))
    cover = ellipse_coverage(err, cov)
    for p, frac in cover.items():
        sigma = math.sqrt(p * (1 - p) / n)
        assert abs(frac - p) < 3 * sigma, (p, frac)
    assert np.mean(nees(err, cov)) == pytest.approx(2.0, abs=3 * 2.0 / math.sqrt(n))
    assert per_axis_nees(err, cov) == pytest.approx([1.0, 1.0], abs=3 * math.sqrt(2 / n))
    # an overconfident filter (covariance 4x too small) is caught
    assert ellipse_coverage(err, cov / 4)[0.95] < 0.6
    assert chi2_quantile_2dof(0.95) == pytest.approx(5.991, abs=1e-3)


def test_error_slope() -> None:
    t = np.arange(0.0, 100.0, 0.2)
    assert error_slope_mps(t, 2.0 + 0.05 * t) == pytest.approx(0.05)
    assert error_slope_mps(t[:1], t[:1]) == 0.0


def test_mavlink_wind_direction_from_becomes_air_mass_velocity() -> None:
    from fusion.kinematics import wind_ne_from_mavlink

    # a westerly (coming from the west, 270 deg) blows towards the east
    assert wind_ne_from_mavlink(270.0, 5.0) == pytest.approx((0.0, 5.0), abs=1e-12)
    assert wind_ne_from_mavlink(0.0, 3.0) == pytest.approx((-3.0, 0.0), abs=1e-12)
