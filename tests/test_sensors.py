"""Simulated autopilot sensors: statistics against the spec, denial behaviour, seeds, errors.

Statistical tolerances are stated in sigmas of the estimator: the standard deviation of a sample
standard deviation of N independent normals is sigma / sqrt(2 N); of a mean, sigma / sqrt(N).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from fusion.errors import ConfigError, InputError
from fusion.geodesy import LocalTangentPlane
from fusion.kinematics import eas_from_tas
from logs.sim.sensors import (
    STREAM_ORDER,
    SensorSpec,
    SimulatedSensors,
    simulate_sensors,
    wrap_pi_closed,
)

LTP = LocalTangentPlane(60.4040, 22.4650, 1200.0)
WIND_NE = (3.0, -2.0)
LOSS_S = 1805.0
K_SIGMA = 5.0


@dataclass(frozen=True)
class Traj:
    """Duck-typed stand-in of logs.sim.trajectory.Trajectory."""

    t_s: np.ndarray
    north_m: np.ndarray
    east_m: np.ndarray
    alt_amsl_m: np.ndarray
    height_agl_m: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    tas_mps: np.ndarray
    wind_n_mps: np.ndarray
    wind_e_mps: np.ndarray


def make_traj(duration_s: float, t0_s: float = 5.0, dt_s: float = 0.02) -> Traj:
    """Slow S-turns at 1500 m AMSL with varying TAS (so EAS != TAS) and yaw crossing ±pi."""
    t = t0_s + np.arange(0.0, duration_s + dt_s / 2, dt_s)
    yaw = math.pi - 0.3 + 1.2 * np.sin(2 * math.pi * (t - t0_s) / 150.0)  # crosses +pi
    tas = 22.0 + 4.0 * np.sin(2 * math.pi * (t - t0_s) / 97.0)
    pitch = 0.05 * np.sin(2 * math.pi * (t - t0_s) / 61.0)
    roll = 0.3 * np.cos(2 * math.pi * (t - t0_s) / 150.0)
    alt = 1500.0 + 20.0 * np.sin(2 * math.pi * (t - t0_s) / 300.0)
    vn = tas * np.cos(pitch) * np.cos(yaw) + WIND_NE[0]
    ve = tas * np.cos(pitch) * np.sin(yaw) + WIND_NE[1]
    north = np.concatenate([[0.0], np.cumsum(0.5 * (vn[1:] + vn[:-1]) * dt_s)])
    east = np.concatenate([[0.0], np.cumsum(0.5 * (ve[1:] + ve[:-1]) * dt_s)])
    z = np.zeros_like(t)
    return Traj(t, north, east, alt, alt - LTP.h0_m, roll, pitch, wrap_pi_closed(yaw), tas,
                z + WIND_NE[0], z + WIND_NE[1])


@pytest.fixture(scope="module")
def long_traj() -> Traj:
    return make_traj(3600.0)


@pytest.fixture(scope="module")
def long_run(long_traj: Traj) -> SimulatedSensors:
    return simulate_sensors(long_traj, SensorSpec(gps_denied_from_s=LOSS_S), 7, LTP)


def arr(samples: Sequence[Any], name: str) -> np.ndarray:
    return np.array([getattr(s, name) for s in samples], dtype=float)


def truth_at(traj: Traj, name: str, t: np.ndarray) -> np.ndarray:
    a = getattr(traj, name)
    return np.interp(t, traj.t_s, np.unwrap(a) if name in ("yaw_rad", "roll_rad") else a)


def assert_sigma(x: np.ndarray, sigma: float, what: str) -> None:
    """Sample std of white x equals sigma within K_SIGMA of its estimator; mean is ~0."""
    n = x.size
    assert abs(np.mean(x)) < K_SIGMA * sigma / math.sqrt(n), f"{what}: mean {np.mean(x)}"
    assert abs(np.std(x) - sigma) < K_SIGMA * sigma / math.sqrt(2 * n), (
        f"{what}: std {np.std(x)} vs spec {sigma} (n={n})")


# --------------------------------------------------------------------------------------------------
# Attitude
# --------------------------------------------------------------------------------------------------


def test_roll_pitch_noise_and_bias_match_spec(long_run: SimulatedSensors, long_traj: Traj) -> None:
    spec, err = long_run.spec, long_run.errors
    t = arr(long_run.attitude, "t_s")
    assert np.allclose(np.diff(t), 1.0 / spec.attitude_rate_hz, atol=1e-9)
    roll_true = truth_at(long_traj, "roll_rad", t)
    roll_err = wrap_pi_closed(arr(long_run.attitude, "roll_rad") - roll_true)
    pitch_err = arr(long_run.attitude, "pitch_rad") - truth_at(long_traj, "pitch_rad", t)
    sigma = math.radians(spec.attitude_noise_deg)
    assert_sigma(roll_err - err.roll_bias_rad, sigma, "roll white noise")
    assert_sigma(pitch_err - err.pitch_bias_rad, sigma, "pitch white noise")
    # the bias is a first-order Gauss-Markov: whitened increments b[k+1] - phi b[k] are white
    phi = math.exp(-1.0 / spec.attitude_rate_hz / spec.attitude_bias_tau_s)
    sb = math.radians(spec.attitude_bias_sigma_deg)
    for b in (err.roll_bias_rad, err.pitch_bias_rad):
        assert_sigma(b[1:] - phi * b[:-1], sb * math.sqrt(1 - phi**2), "bias innovation")


def test_yaw_drift_only_after_gps_loss_and_random_walk(long_run: SimulatedSensors,
                                                       long_traj: Traj) -> None:
    spec, err = long_run.spec, long_run.errors
    t = err.attitude_t_s
    drift = err.yaw_drift_rad
    before, after = t < LOSS_S, t >= LOSS_S
    assert np.all(drift[before] == 0.0)
    yaw_err = wrap_pi_closed(arr(long_run.attitude, "yaw_rad") - truth_at(long_traj, "yaw_rad", t))
    sigma_yaw = math.radians(spec.yaw_noise_deg)
    assert_sigma(yaw_err[before], sigma_yaw, "yaw before loss")  # GPS-aided: noise only
    # the drift reaches the output: without subtracting it the residual would not be white
    assert_sigma(wrap_pi_closed(yaw_err[after] - drift[after]), sigma_yaw, "yaw noise after loss")
    # random walk: independent increments of variance q dt, so Var(drift) grows linearly
    q = math.radians(spec.yaw_drift_deg_per_min) ** 2 / 60.0
    steps = np.diff(drift[after])
    assert_sigma(steps, math.sqrt(q / spec.attitude_rate_hz), "drift increments")
    lag1 = np.corrcoef(steps[1:], steps[:-1])[0, 1]
    assert abs(lag1) < K_SIGMA / math.sqrt(steps.size)


def test_yaw_drift_variance_grows_linearly_across_seeds() -> None:
    """Ensemble of 120 cheap runs: Var(drift) = q T at 40 s and 320 s after loss (ratio 8)."""
    traj = make_traj(365.0, t0_s=1.0, dt_s=0.5)
    spec = SensorSpec(gps_denied_from_s=41.0, attitude_rate_hz=1.0, vfr_hud_rate_hz=0.2,
                      gps_rate_hz=0.2, global_position_rate_hz=0.2, gps_no_fix_rate_hz=0.1,
                      heartbeat_rate_hz=0.1, system_time_rate_hz=0.1)
    ends = np.array([simulate_sensors(traj, spec, seed, LTP).errors.yaw_drift_rad[[80, 360]]
                     for seed in range(120)])
    q = math.radians(spec.yaw_drift_deg_per_min) ** 2 / 60.0
    var = ends.var(axis=0)
    rel = math.sqrt(2.0 / ends.shape[0])  # relative sigma of a variance estimate
    for v, horizon in zip(var, (40.0, 320.0), strict=True):
        assert abs(v / (q * horizon) - 1.0) < 4.0 * rel, (v, q * horizon)


def test_heading_is_floor_of_ahrs_yaw_in_whole_degrees(long_run: SimulatedSensors) -> None:
    heading = arr(long_run.air, "heading_deg")
    assert np.all(heading == np.round(heading)) and heading.min() >= 0 and heading.max() <= 359
    t_att = arr(long_run.attitude, "t_s")
    yaw_deg = np.degrees(np.mod(arr(long_run.attitude, "yaw_rad"), 2 * math.pi))
    idx = np.searchsorted(t_att, arr(long_run.air, "t_s"))  # VFR times are ATTITUDE times
    diff = np.mod(yaw_deg[idx] - heading + 1e-4, 360.0) - 1e-4
    assert np.all((diff >= -1e-4) & (diff < 1.0 + 1e-4))
    assert len(np.unique(heading)) > 100  # the S-turns sweep > 100 degrees


def test_outputs_wrapped_finite_and_interpolated_in_time() -> None:
    """Zero-noise spec on a coarse 3 Hz truth clock: samples are the time-interpolated truth."""
    traj = make_traj(60.0, t0_s=2.0, dt_s=1.0 / 3.0)
    zero = SensorSpec(attitude_noise_deg=0, attitude_bias_sigma_deg=0, gyro_noise_dps=0,
                      yaw_noise_deg=0, airspeed_noise_mps=0, airspeed_scale=1.0, baro_noise_m=0,
                      baro_offset_m=0, baro_drift_m_per_min=0)
    sim = simulate_sensors(traj, zero, 0, LTP)
    t = arr(sim.attitude, "t_s")
    yaw = arr(sim.attitude, "yaw_rad")
    assert np.all((yaw > -math.pi) & (yaw <= math.pi))
    assert np.any(yaw > 3.0) and np.any(yaw < -3.0)  # crossed ±pi (no spurious turn: below)
    np.testing.assert_allclose(np.unwrap(yaw), np.unwrap(truth_at(traj, "yaw_rad", t)), atol=1e-6)
    np.testing.assert_allclose(arr(sim.attitude, "roll_rad"), truth_at(traj, "roll_rad", t),
                               atol=1e-6)
    t_air = arr(sim.air, "t_s")
    eas = eas_from_tas(truth_at(traj, "tas_mps", t_air), truth_at(traj, "alt_amsl_m", t_air))
    np.testing.assert_allclose(arr(sim.air, "airspeed_eas_mps"), eas, rtol=1e-6)
    for name in ("rollspeed_rps", "pitchspeed_rps", "yawspeed_rps"):
        assert np.all(np.isfinite(arr(sim.attitude, name)))


# --------------------------------------------------------------------------------------------------
# Air data
# --------------------------------------------------------------------------------------------------


def test_airspeed_is_scaled_equivalent_airspeed(long_run: SimulatedSensors,
                                                long_traj: Traj) -> None:
    spec = long_run.spec
    t = arr(long_run.air, "t_s")
    tas = truth_at(long_traj, "tas_mps", t)
    eas_true = eas_from_tas(tas, truth_at(long_traj, "alt_amsl_m", t))
    assert np.mean(tas / eas_true) > 1.07  # at 1500 m TAS and EAS differ by ~8 %
    measured = arr(long_run.air, "airspeed_eas_mps")
    slope, intercept = np.polyfit(eas_true, measured, 1)
    resid = measured - (slope * eas_true + intercept)
    se_slope = spec.airspeed_noise_mps / (np.std(eas_true) * math.sqrt(t.size))
    assert abs(slope - spec.airspeed_scale) < K_SIGMA * se_slope, (slope, se_slope)
    assert_sigma(measured - spec.airspeed_scale * eas_true, spec.airspeed_noise_mps, "airspeed")
    sigma_of_std = spec.airspeed_noise_mps / math.sqrt(2 * t.size)
    assert abs(np.std(resid) - spec.airspeed_noise_mps) < K_SIGMA * sigma_of_std


def test_baro_altitude_offset_drift_and_relative_altitude(long_run: SimulatedSensors,
                                                          long_traj: Traj) -> None:
    spec = long_run.spec
    t = arr(long_run.air, "t_s")
    err = arr(long_run.air, "alt_amsl_m") - truth_at(long_traj, "alt_amsl_m", t)
    expected = spec.baro_offset_m + spec.baro_drift_m_per_min / 60.0 * t
    assert_sigma(err - expected, spec.baro_noise_m, "baro noise")
    gp = long_run.global_position
    home = long_traj.alt_amsl_m[0] - long_traj.height_agl_m[0]
    tg = arr(gp, "t_s")
    rel_err = arr(gp, "relative_alt_m") - (truth_at(long_traj, "alt_amsl_m", tg) - home)
    np.testing.assert_allclose(np.median(rel_err[-500:]), spec.baro_drift_m_per_min / 60 * tg[-250],
                               atol=0.1)  # the offset cancels above home, the drift does not


# --------------------------------------------------------------------------------------------------
# GPS and the autopilot's position
# --------------------------------------------------------------------------------------------------


def test_gps_errors_rate_and_accuracy_fields(long_run: SimulatedSensors, long_traj: Traj) -> None:
    spec, err = long_run.spec, long_run.errors
    fixes = [g for g in long_run.gps if g.has_3d_fix]
    t = arr(fixes, "t_s")
    assert t[-1] < LOSS_S and np.allclose(np.diff(t), 1.0 / spec.gps_rate_hz, atol=1e-9)
    n, e, _ = LTP.ned_from_geodetic(arr(fixes, "lat_deg"), arr(fixes, "lon_deg"),
                                    arr(fixes, "alt_amsl_m"))
    k = np.searchsorted(err.gps_grid_t_s, t)
    injected = err.gps_markov_ned_m[k] + err.gps_white_ned_m[k]
    # reported minus truth is the injected error, to 1e-7 deg (1 cm) encoding
    np.testing.assert_allclose(n - truth_at(long_traj, "north_m", t), injected[:, 0], atol=0.02)
    np.testing.assert_allclose(e - truth_at(long_traj, "east_m", t), injected[:, 1], atol=0.02)
    np.testing.assert_allclose(truth_at(long_traj, "alt_amsl_m", t) - arr(fixes, "alt_amsl_m"),
                               injected[:, 2], atol=0.002)
    assert_sigma(err.gps_white_ned_m[:, :2].ravel(), spec.gps_white_noise_m, "GPS white")
    phi = math.exp(-1.0 / spec.gps_rate_hz / spec.gps_markov_tau_s)
    gm = err.gps_markov_ned_m
    for col, sig in ((0, spec.gps_markov_sigma_m), (1, spec.gps_markov_sigma_m),
                     (2, spec.gps_vertical_sigma_m)):
        assert_sigma(gm[1:, col] - phi * gm[:-1, col], sig * math.sqrt(1 - phi**2), "GPS GM step")
    # whole-run spread: ~T / (2 tau) = 60 independent values per axis, 120 pooled
    n_eff = 2 * 3600.0 / (2 * spec.gps_markov_tau_s)
    sig_h = np.std(gm[:, :2])
    assert abs(sig_h - spec.gps_markov_sigma_m) < 4 * spec.gps_markov_sigma_m / math.sqrt(2 * n_eff)
    h_acc = math.hypot(spec.gps_markov_sigma_m, spec.gps_white_noise_m)
    assert {g.h_acc_m for g in fixes} == {round(h_acc, 3)}
    assert {(g.hdop, g.fix_type, g.satellites_visible) for g in fixes} == {
        (spec.gps_hdop, 3, spec.gps_satellites)}
    v_n = arr(fixes, "vel_n_mps") - np.gradient(long_traj.north_m, long_traj.t_s)[
        np.searchsorted(long_traj.t_s, t)]
    assert abs(np.std(v_n) - spec.gps_velocity_noise_mps) < 0.02  # plus cm/s and cdeg encoding


def test_gps_denial_no_fix_reports(long_run: SimulatedSensors) -> None:
    spec = long_run.spec
    denied = [(g, r) for g, r in zip(long_run.gps, long_run.gps_raw, strict=True)
              if g.t_s >= LOSS_S]
    assert denied and all(not g.has_3d_fix for g, _ in denied)
    assert {(g.fix_type, g.lat_deg, g.lon_deg, g.hdop) for g, _ in denied} == {
        (spec.gps_no_fix_type, 0.0, 0.0, None)}
    assert {(r.eph, r.epv) for _, r in denied} == {(65535, 65535)}
    assert np.allclose(np.diff([g.t_s for g, _ in denied]), 1.0 / spec.gps_no_fix_rate_hz)


def test_gps_silent_denial_and_recovery() -> None:
    traj = make_traj(300.0)
    spec = SensorSpec(gps_denied_from_s=100.0, gps_denied_until_s=200.0,
                      gps_denied_behaviour="silent")
    sim = simulate_sensors(traj, spec, 3, LTP)
    t = arr(sim.gps, "t_s")
    assert not np.any((t >= 100.0) & (t < 200.0))
    assert np.sum(t >= 200.0) == 5 * (traj.t_s[-1] - 200.0) + 1
    assert all(g.has_3d_fix for g in sim.gps)
    drift = sim.errors.yaw_drift_rad
    ta = sim.errors.attitude_t_s
    at_return = abs(drift[np.searchsorted(ta, 200.0)])
    later = abs(drift[np.searchsorted(ta, 200.0 + 3 * spec.yaw_realign_tau_s)])
    assert at_return > 0.0
    assert later == pytest.approx(at_return * math.exp(-3.0), rel=1e-6)
    gp = sim.global_position
    n, e, _ = LTP.ned_from_geodetic(arr(gp, "lat_deg"), arr(gp, "lon_deg"))
    tg = arr(gp, "t_s")
    err = np.hypot(n - truth_at(traj, "north_m", tg), e - truth_at(traj, "east_m", tg))
    assert err[np.searchsorted(tg, 199.0)] > 100.0  # dead reckoning without wind drifted
    assert err[-1] < 10.0  # GPS-smoothed again


def test_autopilot_position_smoothed_then_dead_reckons_without_wind() -> None:
    traj = make_traj(1000.0)
    loss_s = 305.0
    clean = SensorSpec(gps_denied_from_s=loss_s, attitude_noise_deg=0, attitude_bias_sigma_deg=0,
                       yaw_noise_deg=0, yaw_drift_deg_per_min=0, airspeed_noise_mps=0,
                       airspeed_scale=1.0, baro_noise_m=0, baro_offset_m=0, baro_drift_m_per_min=0)
    sim = simulate_sensors(traj, clean, 1, LTP)
    gp = sim.global_position
    tg = arr(gp, "t_s")
    n, e, _ = LTP.ned_from_geodetic(arr(gp, "lat_deg"), arr(gp, "lon_deg"), arr(gp, "alt_amsl_m"))
    dn, de = n - truth_at(traj, "north_m", tg), e - truth_at(traj, "east_m", tg)
    gps_sigma = math.hypot(clean.gps_markov_sigma_m, clean.gps_white_noise_m)
    before = tg < loss_s
    assert np.sqrt(np.mean(dn[before] ** 2 + de[before] ** 2)) < 2.0 * gps_sigma
    # it coasts on the last fix's velocity until that fix is gps_stale_s old, then ignores wind
    k0 = np.searchsorted(tg, loss_s)
    dr_from_s = loss_s - 1.0 / clean.gps_rate_hz + clean.gps_stale_s
    for dt_s in (60.0, 600.0):
        k = np.searchsorted(tg, loss_s + dt_s)
        drift = np.array([dn[k] - dn[k0], de[k] - de[k0]])
        expected = -np.array(WIND_NE) * (tg[k] - dr_from_s)
        assert np.linalg.norm(drift - expected) < 0.01 * np.linalg.norm(expected) + 1.0


# --------------------------------------------------------------------------------------------------
# Link, seeds, determinism, errors
# --------------------------------------------------------------------------------------------------


def test_receive_times_fifo_and_latency(long_run: SimulatedSensors) -> None:
    spec = long_run.spec
    pairs = [(long_run.attitude, long_run.attitude_rx_s), (long_run.air, long_run.air_rx_s),
             (long_run.gps, long_run.gps_rx_s),
             (long_run.global_position, long_run.global_position_rx_s)]
    send = np.concatenate([arr(s, "t_s") for s, _ in pairs] + [long_run.heartbeat_t_s])
    rx = np.concatenate([r for _, r in pairs] + [long_run.heartbeat_rx_s])
    rank = np.concatenate([np.full(len(r), STREAM_ORDER.index(k)) for k, r in zip(
        ("attitude", "air", "gps", "global_position", "heartbeat"),
        [r for _, r in pairs] + [long_run.heartbeat_rx_s], strict=True)])
    delay = rx - send
    assert delay.min() >= spec.telemetry_latency_s - spec.telemetry_jitter_s - 1e-9
    order = np.lexsort((rank, send))  # send order, ties in the link's stream order
    gaps = np.diff(rx[order])  # FIFO over all streams, one packet air time apart at least
    assert np.all(gaps >= spec.telemetry_packet_time_s - 1e-9)
    assert spec.telemetry_latency_s - 0.01 < np.median(delay) < spec.telemetry_latency_s + 0.05


def test_zero_latency_link_receives_at_send_time() -> None:
    spec = SensorSpec(telemetry_latency_s=0.0, telemetry_packet_time_s=0.0)  # jitter capped at 0
    sim = simulate_sensors(make_traj(20.0), spec, 2, LTP)
    assert np.array_equal(sim.attitude_rx_s, arr(sim.attitude, "t_s"))
    assert np.array_equal(sim.gps_rx_s, arr(sim.gps, "t_s"))


def test_changing_one_noise_source_leaves_the_others_identical(long_traj: Traj) -> None:
    traj = make_traj(200.0)
    base = SensorSpec(gps_denied_from_s=150.0)
    a = simulate_sensors(traj, base, 11, LTP)
    b = simulate_sensors(traj, replace(base, airspeed_noise_mps=2.0), 11, LTP)
    c = simulate_sensors(traj, replace(base, gps_markov_sigma_m=4.0), 11, LTP)
    assert a.attitude == b.attitude == c.attitude
    assert a.gps == b.gps and np.array_equal(a.gps_rx_s, b.gps_rx_s)
    assert arr(a.air, "airspeed_eas_mps").tolist() == arr(c.air, "airspeed_eas_mps").tolist()
    assert arr(a.air, "airspeed_eas_mps").tolist() != arr(b.air, "airspeed_eas_mps").tolist()
    assert a.gps != c.gps


def test_same_seed_same_samples_other_seed_differs() -> None:
    traj = make_traj(120.0)
    spec = SensorSpec(gps_denied_from_s=60.0)
    a, b = simulate_sensors(traj, spec, 5, LTP), simulate_sensors(traj, spec, 5, LTP)
    for name in ("attitude", "air", "gps", "gps_raw", "global_position"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("attitude_rx_s", "air_rx_s", "gps_rx_s", "global_position_rx_s",
                 "heartbeat_rx_s", "system_time_rx_s"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert simulate_sensors(traj, spec, 6, LTP).attitude != a.attitude


def test_bad_inputs_raise_one_line_errors() -> None:
    traj = make_traj(10.0)
    with pytest.raises(ConfigError, match="airspeed_noise_mps"):
        SensorSpec(airspeed_noise_mps=-1.0)
    with pytest.raises(ConfigError, match="gps_denied_behaviour"):
        SensorSpec(gps_denied_behaviour="off")
    with pytest.raises(ConfigError, match="yaw_noise_deg"):
        SensorSpec(yaw_noise_deg=math.nan)
    with pytest.raises(ConfigError, match="throttle_pct: expected int"):
        SensorSpec(throttle_pct=50.5)
    with pytest.raises(ConfigError, match="gps_denied_until_s"):
        SensorSpec(gps_denied_from_s=10.0, gps_denied_until_s=5.0)
    with pytest.raises(InputError, match="tas_mps has"):
        simulate_sensors(replace(traj, tas_mps=traj.tas_mps[:-1]), SensorSpec(), 0, LTP)
    with pytest.raises(InputError, match="strictly increase"):
        simulate_sensors(replace(traj, t_s=traj.t_s[::-1].copy()), SensorSpec(), 0, LTP)
    with pytest.raises(InputError, match="seed"):
        simulate_sensors(traj, SensorSpec(), -1, LTP)
    with pytest.raises(InputError, match="missing field 'wind_e_mps'"):
        simulate_sensors(SimpleNamespace(**{k: v for k, v in vars(traj).items()
                                            if k != "wind_e_mps"}), SensorSpec(), 0, LTP)
    with pytest.raises(InputError, match="wind_n_mps must be a finite"):
        simulate_sensors(replace(traj, wind_n_mps=traj.wind_n_mps * np.nan), SensorSpec(), 0, LTP)


def test_accepts_the_project_trajectory() -> None:
    trajectory = pytest.importorskip("logs.sim.trajectory")
    traj = trajectory.synthetic("orbit", 60.0, ground_elevation_amsl_m=LTP.h0_m)
    sim = simulate_sensors(traj, SensorSpec(), 0, LTP)
    assert len(sim.attitude) == pytest.approx(20 * 60, abs=2)
    assert all(g.has_3d_fix for g in sim.gps)
