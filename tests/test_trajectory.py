"""Tests of logs.sim.trajectory and logs.sim.placement."""

from __future__ import annotations

import dataclasses
import math
import time
import warnings

import numpy as np
import pytest

from fusion.errors import InputError, MapError, MissingStreamError
from fusion.geodesy import LocalTangentPlane
from fusion.kinematics import ISA_G_MPS2, dead_reckon, eas_from_tas
from fusion.rotations import wrap_pi_array
from fusion.types import AirDataSample, AttitudeSample
from logs.sim.placement import place_on_map
from logs.sim.trajectory import Trajectory, from_log, synthetic
from logs.tlog_reader import LogReport, TelemetryLog, read_tlog
from tests.conftest import shared_path
from vision.camera import CameraModel
from vision.footprint import footprint_valid_fraction
from vision.maps.base import GeoMap, map_from_array

ALFA = ("flights", "alfa_carbonz_2018-07-18_engine_failure.tlog")
TURKU = ("maps", "turku_wildnav", "map.csv")


def dr_error_m(traj: Trajectory, every: int) -> float:
    """Largest horizontal error of dead reckoning on every ``every``-th truth sample."""
    sl = slice(None, None, every)
    n, e = dead_reckon(traj.t_s[sl], traj.tas_mps[sl], traj.yaw_rad[sl], traj.pitch_rad[sl],
                       traj.wind_n_mps[sl], traj.wind_e_mps[sl], traj.north_m[0], traj.east_m[0])
    return float(np.max(np.hypot(n - traj.north_m[sl], e - traj.east_m[sl])))


# ------------------------------------------------------------------------------------------------
# Synthetic patterns
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("pattern", ["racetrack", "lawnmower", "orbit"])
@pytest.mark.parametrize("disturbed", [False, True])
def test_patterns_are_kinematically_consistent(pattern: str, disturbed: bool) -> None:
    kw = (dict(wind_ne_mps=(3.0, -2.0), gust_sigma_mps=1.0, turbulence_deg=1.0, seed=4)
          if disturbed else {})
    traj = synthetic(pattern, 600.0, **kw)  # type: ignore[arg-type]
    assert traj.rate_hz == 50.0 and traj.duration_s == pytest.approx(600.0)
    # dead reckoning on the truth's own clock is the same trapezoid: exact to rounding
    assert dr_error_m(traj, 1) < 1e-6
    # at 5 Hz only the integration error of the coarser clock remains (measured <= 0.05 m)
    err5, err10, err25 = dr_error_m(traj, 10), dr_error_m(traj, 5), dr_error_m(traj, 2)
    assert err5 < 0.2
    assert err5 > err10 > err25 > 0.0  # converges as the step shrinks
    if not disturbed:
        assert err5 / err10 > 3.0  # second-order rule: halving the step quarters the error
    # bounding box centred on (0, 0) so placement can move it
    assert abs(traj.north_m.max() + traj.north_m.min()) < 1e-6
    assert abs(traj.east_m.max() + traj.east_m.min()) < 1e-6
    assert traj.path_length_m() == pytest.approx(20.0 * 600.0, rel=0.03)


def test_coordinated_turn_and_roll_rate_limit() -> None:
    v, bank = 20.0, 25.0
    traj = synthetic("racetrack", 300.0, airspeed_mps=v, bank_deg=bank, roll_rate_deg_s=30.0)
    dt = 1.0 / traj.rate_hz
    rate = ISA_G_MPS2 * np.tan(traj.roll_rad) / v
    # yaw increments are the integral of g tan(roll) / V: the trapezoid matches to O(dt^3) per
    # step inside a roll segment, to O(dt^2) on a step across a kink of the roll profile
    d_yaw = np.diff(traj.yaw_rad)
    trapezoid = 0.5 * dt * (rate[1:] + rate[:-1])
    np.testing.assert_allclose(d_yaw, trapezoid, atol=3e-5)
    kink = np.abs(np.diff(traj.roll_rad, 2)) > 1e-9
    smooth = ~(np.concatenate([kink, [False]]) | np.concatenate([[False], kink]))
    assert smooth.sum() > 0.99 * smooth.size
    np.testing.assert_allclose(d_yaw[smooth], trapezoid[smooth], atol=1e-6)
    held = np.abs(traj.roll_rad - math.radians(bank)) < 1e-12
    assert held.sum() > 1000  # most of each turn is flown at the full bank
    mid = np.flatnonzero(held[1:-1] & held[:-2] & held[2:]) + 1
    yaw_rate = (traj.yaw_rad[mid + 1] - traj.yaw_rad[mid - 1]) / (2 * dt)
    np.testing.assert_allclose(yaw_rate, ISA_G_MPS2 * math.tan(math.radians(bank)) / v,
                               rtol=1e-9)
    assert np.max(np.abs(np.diff(traj.roll_rad))) / dt <= math.radians(30.0) * (1 + 1e-9)
    assert np.max(traj.roll_rad) == pytest.approx(math.radians(bank))
    assert np.min(traj.roll_rad) >= 0.0  # racetrack: right turns only


def test_orbit_radius_matches_bank() -> None:
    v, bank = 22.0, 30.0
    traj = synthetic("orbit", 200.0, airspeed_mps=v, bank_deg=bank)
    steady = traj.t_s > 20.0
    radius = v * v / (ISA_G_MPS2 * math.tan(math.radians(bank)))
    centre_n = 0.5 * (traj.north_m[steady].max() + traj.north_m[steady].min())
    centre_e = 0.5 * (traj.east_m[steady].max() + traj.east_m[steady].min())
    r = np.hypot(traj.north_m[steady] - centre_n, traj.east_m[steady] - centre_e)
    np.testing.assert_allclose(r, radius, rtol=2e-3)


def test_lawnmower_geometry() -> None:
    traj = synthetic("lawnmower", 900.0, leg_length_m=500.0, spacing_m=250.0, n_legs=3)
    # legs run north-south; three leg positions 250 m apart (500 m east-west) plus turn bulges
    assert 500.0 < np.ptp(traj.north_m) < 500.0 + 2 * 100.0
    assert np.ptp(traj.east_m) == pytest.approx(500.0, abs=1.0)
    roll = traj.roll_rad
    assert roll.max() > 0.4 and roll.min() < -0.4  # turns both ways
    with pytest.raises(InputError, match="spacing_m"):
        synthetic("lawnmower", 100.0, spacing_m=50.0)


def test_gusts_and_turbulence_statistics_and_seeding() -> None:
    sigma_w, sigma_deg = 1.5, 2.0
    traj = synthetic("orbit", 3600.0, wind_ne_mps=(2.0, -1.0), gust_sigma_mps=sigma_w,
                     gust_tau_s=2.0, turbulence_deg=sigma_deg, turbulence_tau_s=0.5, seed=7)
    # about 600 independent stretches: the sample std is within 10 % (about 3 sigma) of sigma
    for w, mean in ((traj.wind_n_mps, 2.0), (traj.wind_e_mps, -1.0)):
        assert np.std(w) == pytest.approx(sigma_w, rel=0.1)
        assert np.mean(w) == pytest.approx(mean, abs=0.3)
    steady = traj.t_s > 10.0
    d_roll = traj.roll_rad[steady] - math.radians(25.0)
    assert np.degrees(np.std(d_roll)) == pytest.approx(sigma_deg, rel=0.1)
    assert np.degrees(np.std(traj.pitch_rad)) == pytest.approx(sigma_deg, rel=0.1)
    # smooth (second-order) turbulence: bounded roll rate, no sample-to-sample jumps
    assert np.degrees(np.max(np.abs(np.diff(d_roll)))) * traj.rate_hz < 60.0
    again = synthetic("orbit", 3600.0, wind_ne_mps=(2.0, -1.0), gust_sigma_mps=sigma_w,
                      gust_tau_s=2.0, turbulence_deg=sigma_deg, turbulence_tau_s=0.5, seed=7)
    np.testing.assert_array_equal(again.north_m, traj.north_m)
    other = synthetic("orbit", 60.0, gust_sigma_mps=sigma_w, seed=8)
    assert not np.allclose(other.wind_n_mps, traj.wind_n_mps[: len(other)])


def test_transformed_rotates_track_and_wind() -> None:
    traj = synthetic("racetrack", 300.0, wind_ne_mps=(4.0, 1.0), gust_sigma_mps=0.5, seed=2)
    rot = math.radians(70.0)
    moved = traj.transformed(rot, 120.0, -40.0)
    assert moved.path_length_m() == pytest.approx(traj.path_length_m(), rel=1e-12)
    assert moved.north_m[0] == pytest.approx(traj.north_m[0] + 120.0)
    assert moved.east_m[0] == pytest.approx(traj.east_m[0] - 40.0)
    np.testing.assert_allclose(moved.yaw_rad, traj.yaw_rad + rot)
    np.testing.assert_allclose(np.hypot(moved.wind_n_mps, moved.wind_e_mps),
                               np.hypot(traj.wind_n_mps, traj.wind_e_mps))
    np.testing.assert_allclose(
        wrap_pi_array(np.arctan2(moved.wind_e_mps, moved.wind_n_mps)
                      - np.arctan2(traj.wind_e_mps, traj.wind_n_mps) - rot), 0.0, atol=1e-12)
    # still kinematically consistent: the rotated wind is what makes this hold
    assert dr_error_m(moved, 1) < 1e-6
    unrotated_wind = dataclasses.replace(moved, wind_n_mps=traj.wind_n_mps,
                                         wind_e_mps=traj.wind_e_mps)
    assert dr_error_m(unrotated_wind, 1) > 100.0
    np.testing.assert_array_equal(moved.roll_rad, traj.roll_rad)


def test_trajectory_validation() -> None:
    traj = synthetic("orbit", 10.0)
    with pytest.raises(InputError, match="uniform"):
        dataclasses.replace(traj, t_s=traj.t_s * 1.01)
    with pytest.raises(InputError, match="NaN"):
        dataclasses.replace(traj, roll_rad=np.full(len(traj), np.nan))
    with pytest.raises(InputError, match="samples"):
        dataclasses.replace(traj, tas_mps=traj.tas_mps[:-1])
    assert not traj.north_m.flags.writeable
    with pytest.raises(InputError, match="pattern"):
        synthetic("figure8", 10.0)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="duration_s"):
        synthetic("orbit", -1.0)
    st = traj.at([2.0, 2.01])
    assert st.north_m[0] == pytest.approx(traj.north_m[100])
    assert st.north_m[1] == pytest.approx(0.5 * (traj.north_m[100] + traj.north_m[101]))


# ------------------------------------------------------------------------------------------------
# from_log
# ------------------------------------------------------------------------------------------------


def log_of(traj: Trajectory, alt_amsl_m: float, seed: int = 0) -> TelemetryLog:
    """What an autopilot would log of ``traj``: ATTITUDE at ~19 Hz and VFR_HUD at ~18.7 Hz on
    jittered, different clocks, wrapped yaw, equivalent airspeed."""
    rng = np.random.default_rng(seed)
    t_att = np.arange(traj.t_s[0], traj.t_s[-1], 1 / 19.0) + rng.uniform(0, 0.02, 1)
    t_att = np.sort(np.clip(t_att + rng.uniform(-0.01, 0.01, t_att.size), *traj.t_s[[0, -1]]))
    t_air = np.arange(traj.t_s[0] + 0.013, traj.t_s[-1], 1 / 18.7)
    a = traj.at(t_att)
    b = traj.at(t_air)
    att = tuple(AttitudeSample(float(t), float(r), float(p), float(y)) for t, r, p, y in
                zip(t_att, a.roll_rad, a.pitch_rad, wrap_pi_array(a.yaw_rad), strict=True))
    eas = eas_from_tas(b.tas_mps, alt_amsl_m)
    air = tuple(AirDataSample(float(t), float(v), alt_amsl_m) for t, v in
                zip(t_air, eas, strict=True))
    return TelemetryLog(att, air, (), report=LogReport(source="in-memory log"))


def test_from_log_rebuilds_the_flight() -> None:
    truth = synthetic("orbit", 120.0, airspeed_mps=20.0, bank_deg=30.0, wind_ne_mps=(2.0, 1.0))
    log = log_of(truth, alt_amsl_m=1500.0)
    rebuilt = from_log(log, wind_ne_mps=(2.0, 1.0), height_agl_m=100.0)
    # TAS recovered from EAS at the logged altitude
    np.testing.assert_allclose(rebuilt.tas_mps, 20.0, rtol=1e-9)
    # the orbit crosses yaw = +-pi about every 4.3 s: without unwrapping it would be garbage
    assert np.ptp(rebuilt.yaw_rad) > 10 * math.pi
    # the same ground track (both centred on their bounding box)
    st = truth.at(rebuilt.t_s)
    assert np.max(np.hypot(rebuilt.north_m - st.north_m, rebuilt.east_m - st.east_m)) < 2.0
    assert rebuilt.path_length_m() == pytest.approx(truth.path_length_m(), rel=0.005)
    assert dr_error_m(rebuilt, 1) < 1e-6
    np.testing.assert_allclose(rebuilt.height_agl_m, 100.0)  # the log's altitude is constant
    assert rebuilt.source == "in-memory log"


def test_from_log_height_profile_and_errors() -> None:
    truth = synthetic("racetrack", 60.0)
    log = log_of(truth, alt_amsl_m=300.0)
    air = tuple(dataclasses.replace(s, alt_amsl_m=300.0 + 10.0 * math.sin(s.t_s / 5.0))
                for s in log.air_data)
    log = dataclasses.replace(log, air_data=air)
    traj = from_log(log, height_agl_m=80.0, ground_elevation_amsl_m=40.0)
    assert np.mean(traj.height_agl_m) == pytest.approx(80.0)
    alt_log = np.interp(traj.t_s, [s.t_s for s in air], [s.alt_amsl_m for s in air])
    np.testing.assert_allclose(traj.height_agl_m - alt_log, 80.0 - np.mean(alt_log), atol=1e-9)
    np.testing.assert_allclose(traj.alt_amsl_m - traj.height_agl_m, 40.0)
    flat = from_log(log, height_agl_m=80.0, flatten=True)
    np.testing.assert_allclose(flat.height_agl_m, 80.0)
    with pytest.raises(InputError, match="above ground"):
        from_log(log, height_agl_m=10.0)
    with pytest.raises(MissingStreamError, match="ATTITUDE"):
        from_log(dataclasses.replace(log, attitude=()))
    with pytest.raises(MissingStreamError, match="VFR_HUD"):
        from_log(dataclasses.replace(log, air_data=()))
    no_sensor = tuple(dataclasses.replace(s, airspeed_eas_mps=0.0) for s in air)
    with pytest.raises(MissingStreamError, match="VFR_HUD airspeed"):
        from_log(dataclasses.replace(log, air_data=no_sensor))
    gappy = tuple(s for s in log.attitude if not 20.0 < s.t_s < 25.0)
    with pytest.raises(InputError, match="gap"):
        from_log(dataclasses.replace(log, attitude=gappy))
    cropped = from_log(dataclasses.replace(log, attitude=gappy), t_start_s=26.0)
    assert cropped.t_s[0] == pytest.approx(26.0)


@pytest.fixture(scope="module")
def alfa_log() -> TelemetryLog:
    return read_tlog(shared_path(*ALFA))


def test_from_log_alfa(alfa_log: TelemetryLog) -> None:
    traj = from_log(alfa_log, wind_ne_mps=(1.0, -1.0), seed=3)
    assert traj.duration_s == pytest.approx(132.3, abs=0.1)
    # README: about 2.2 km of track; rebuilt without the day's wind it is 2.1 km (measured)
    assert 1.9e3 < traj.path_length_m() < 2.5e3
    g = alfa_log.gps
    ltp = LocalTangentPlane(g[0].lat_deg, g[0].lon_deg)
    n, e, _ = ltp.ned_from_geodetic([s.lat_deg for s in g], [s.lon_deg for s in g])
    gps_length = float(np.sum(np.hypot(np.diff(n), np.diff(e))))
    assert traj.path_length_m() == pytest.approx(gps_length, rel=0.1)
    assert np.mean(traj.height_agl_m) == pytest.approx(100.0)
    alt = np.array([s.alt_amsl_m for s in alfa_log.air_data])
    assert np.ptp(traj.height_agl_m) == pytest.approx(np.ptp(alt), abs=1.0)
    # logged EAS 9.4-20 m/s at about 340 m AMSL: TAS is 1.7 % higher
    assert 20.2 < traj.tas_mps.max() < 20.5
    assert dr_error_m(traj, 1) < 1e-6
    # 5 Hz dead reckoning on a real attitude history (55 deg banks): measured 1.8 m in 2.1 km
    assert dr_error_m(traj, 10) < 0.002 * traj.path_length_m()


# ------------------------------------------------------------------------------------------------
# Placement
# ------------------------------------------------------------------------------------------------


def square_map(half_m: float, valid_fn, gsd_m: float = 4.0) -> GeoMap:  # type: ignore[no-untyped-def]
    """A north-up one-tile map of 2 * half_m square near Turku; ``valid_fn(north, east)`` -> bool."""
    ltp = LocalTangentPlane(60.40, 22.46)
    corners_ne = [(half_m, -half_m), (half_m, half_m), (-half_m, half_m), (-half_m, -half_m)]
    lat, lon, _ = ltp.geodetic_from_ned(*np.array(corners_ne).T)
    n_px = int(round(2 * half_m / gsd_m))
    centres = -half_m + (np.arange(n_px) + 0.5) * gsd_m
    east, north = np.meshgrid(centres, centres[::-1])
    img = np.random.default_rng(0).integers(0, 255, (n_px, n_px, 3), dtype=np.uint8)
    return map_from_array(img, np.stack([lat, lon], axis=-1), valid=valid_fn(north, east))


def test_placement_moves_track_onto_valid_imagery() -> None:
    geo_map = square_map(800.0, lambda n, e: e > 0.0)  # only the eastern half has imagery
    traj = synthetic("orbit", 60.0)
    cam = CameraModel.default()
    p = place_on_map(traj, geo_map, cam)
    assert p.usable_fraction >= 0.95 and p.valid_fraction_mean > 0.97
    placed = p.apply(traj)
    n0, n1, e0, e1 = geo_map.bounds_ne
    assert placed.north_m.min() >= n0 and placed.north_m.max() <= n1
    assert placed.east_m.min() >= e0 and placed.east_m.max() <= e1
    assert len(p.frame_t_s) == 301  # 5 Hz over 60 s
    st = placed.at(p.frame_t_s[::10])
    again = [footprint_valid_fraction(geo_map, cam, st.nav_R_body(f),
                                      (st.north_m[f], st.east_m[f]), st.height_agl_m[f], grid=24)
             for f in range(len(st.t_s))]
    np.testing.assert_allclose(p.per_frame_valid[::10], again, atol=1e-12)
    st = traj.at(p.frame_t_s[::10])  # the track as generated: centred on the map's boundary
    naive_mean = np.mean([footprint_valid_fraction(geo_map, cam, st.nav_R_body(f),
                                                   (st.north_m[f], st.east_m[f]), 100.0)
                          for f in range(len(st.t_s))])
    assert p.valid_fraction_mean > naive_mean + 0.3


def test_placement_finds_the_rotation() -> None:
    geo_map = square_map(900.0, lambda n, e: np.abs(e) < 250.0)  # a north-south strip
    traj = synthetic("racetrack", 100.0, leg_length_m=700.0, start_yaw_deg=90.0)
    assert np.ptp(traj.east_m) > 3 * np.ptp(traj.north_m)  # generated east-west
    p = place_on_map(traj, geo_map, CameraModel.default(), frame_rate_hz=2.0, n_rotations=8)
    placed = p.apply(traj)
    assert np.ptp(placed.north_m) > 3 * np.ptp(placed.east_m)  # turned north-south
    assert abs(math.cos(p.rotation_rad)) < math.sin(math.radians(10.0))
    assert p.valid_fraction_mean > 0.85


def test_placement_fft_scores_match_direct_lookups() -> None:
    """White box: the FFT correlation scores every translation exactly as looking each sample
    point up in the validity raster would."""
    from logs.sim import placement as pl

    rng = np.random.default_rng(3)
    geo_map = square_map(700.0, lambda n, e: rng.random(n.shape) < 0.5, gsd_m=20.0)
    traj = synthetic("racetrack", 80.0, turbulence_deg=3.0, seed=1)
    frames = pl._frames(traj, CameraModel.default(), 1.0, 6, 600.0, 8.0)
    n_hit = frames.hit.sum(axis=1)
    weights = np.where(frames.hit, 1.0 / (len(frames.t_s) * np.maximum(n_hit, 1))[:, None], 0.0)
    raster = pl._validity_raster(geo_map, 7.0)
    for angle in (0.0, 1.0, -2.5):
        best = pl._best_translations(frames, weights, raster, geo_map.bounds_ne, angle, keep=5)
        assert len(best) == 5 and best[0][0] >= best[-1][0]
        u = np.array([[b[1], b[2]] for b in best])
        direct = pl._lookup_scores(frames, weights, raster, angle, u + 1e-6)  # off cell edges
        np.testing.assert_allclose([b[0] for b in best], direct, atol=1e-9)


def test_placement_errors() -> None:
    geo_map = square_map(150.0, lambda n, e: np.ones_like(n, bool))
    traj = synthetic("lawnmower", 200.0)
    with pytest.raises(MapError, match="fits inside the map bounds"):
        place_on_map(traj, geo_map, CameraModel.default())
    with pytest.raises(InputError, match="frame_rate_hz"):
        place_on_map(traj, geo_map, CameraModel.default(), frame_rate_hz=0.0)


@pytest.fixture(scope="module")
def alfa_on_turku(alfa_log: TelemetryLog):  # type: ignore[no-untyped-def]
    try:
        from vision.maps import load_map
    except ImportError:
        pytest.skip("vision.maps.load_map is not available yet")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # three listed tiles are missing: MapGapWarning
        geo_map = load_map(shared_path(*TURKU))
    traj = from_log(alfa_log, height_agl_m=100.0)
    t0 = time.perf_counter()
    placement = place_on_map(traj, geo_map, CameraModel.default())
    return geo_map, traj, placement, time.perf_counter() - t0


def test_alfa_placement_on_turku(alfa_on_turku) -> None:  # type: ignore[no-untyped-def]
    geo_map, traj, p, elapsed_s = alfa_on_turku
    assert elapsed_s < 20.0
    placed = p.apply(traj)
    n0, n1, e0, e1 = geo_map.bounds_ne
    assert n0 <= placed.north_m.min() and placed.north_m.max() <= n1
    assert e0 <= placed.east_m.min() and placed.east_m.max() <= e1
    cam = CameraModel.default()
    st = traj.at(p.frame_t_s[::5])  # naive: the track centred on the map's origin (in a gap)
    naive = np.mean([footprint_valid_fraction(geo_map, cam, st.nav_R_body(f),
                                              (st.north_m[f], st.east_m[f]), st.height_agl_m[f])
                     for f in range(len(st.t_s))])
    # measured: placed 0.79 (usable 0.61), naive 0.62; an exhaustive 10 deg x 6 m search
    # finds at best 0.79 mean / 0.62 usable
    assert p.valid_fraction_mean > naive + 0.1
    assert p.valid_fraction_mean > 0.75 and p.usable_fraction > 0.55
