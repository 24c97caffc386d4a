"""The EKF core: Jacobians, noise, gate, Joseph update, covariance guards, NEES, reset monitor."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from fusion.config import FbnavConfig, GpsConfig, SensorConfig
from fusion.ekf import (
    INPUT_CORRELATION_S,
    STATE_DIM,
    Ekf,
    ProcessInputs,
    ProcessNoise,
    initial_covariance,
    predict_state,
    process_jacobian,
    process_noise_matrix,
    repair_covariance,
)
from fusion.errors import InputError
from fusion.gating import RejectedMeasurement, RejectionMonitor
from fusion.models import (
    ASSUMED_HDOP,
    PoseMeasurement,
    PositionMeasurement,
    VelocityMeasurement,
    gps_horizontal_sigma_m,
    vision_fix_measurement,
)
from fusion.types import GpsSample, VisionFix

NOISE = ProcessNoise.from_config(SensorConfig())


def _filter(x0: np.ndarray | None = None, gate: float = 5.0) -> Ekf:
    x = np.array([10.0, -5.0, 2.0, -1.0, 0.03, 1.02]) if x0 is None else x0
    return Ekf(x, initial_covariance(5.0, 2.0, math.radians(4.0), 0.05), NOISE, gate)


def _assert_spd(P: np.ndarray) -> None:
    assert np.all(np.isfinite(P))
    np.testing.assert_allclose(P, P.T, rtol=0, atol=1e-12 * max(1.0, np.abs(P).max()))
    assert np.linalg.eigvalsh(P).min() > 0.0


def _numeric_jacobian(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.stack(cols, axis=1)


# -- Jacobians ---------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_process_jacobian_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = np.array([*rng.normal(0, 100, 2), *rng.normal(0, 5, 2), rng.normal(0, 0.2), 1 + 0.05 * rng.normal()])
    u = ProcessInputs(rng.uniform(10, 40), rng.uniform(-0.3, 0.3), rng.uniform(-math.pi, math.pi))
    dt = rng.uniform(0.01, 2.0)
    F = process_jacobian(x, u, dt)
    F_num = _numeric_jacobian(lambda v: predict_state(v, u, dt), x)
    np.testing.assert_allclose(F, F_num, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("seed", range(5))
def test_measurement_jacobians_match_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    x = np.array([*rng.normal(0, 100, 2), *rng.normal(0, 5, 2), rng.normal(0, 0.2), 1 + 0.05 * rng.normal()])
    u = ProcessInputs(rng.uniform(10, 40), rng.uniform(-0.3, 0.3), rng.uniform(-3.0, 3.0))
    models = [
        PositionMeasurement(0.0, "p", np.zeros(2), np.eye(2)),
        PoseMeasurement(0.0, "v", np.zeros(3), np.eye(3), ahrs_yaw_rad=u.yaw_ahrs_rad),
        VelocityMeasurement(0.0, "gv", np.zeros(2), np.eye(2)),
    ]
    for m in models:
        H_num = _numeric_jacobian(lambda v, m=m: m.h(v, u), x)
        np.testing.assert_allclose(m.jacobian(x, u), H_num, rtol=1e-6, atol=1e-7)


# -- process noise mapping ----------------------------------------------------------------------


def test_process_noise_follows_the_documented_mapping() -> None:
    sensors = SensorConfig(airspeed_sigma_mps=0.5, yaw_sigma_deg=2.0, wind_rw_mps_per_sqrt_s=0.1)
    noise = ProcessNoise.from_config(sensors)
    x = np.array([0, 0, 0, 0, 0.0, 1.0])
    u = ProcessInputs(tas_mps=25.0, pitch_rad=0.0, yaw_ahrs_rad=0.0)  # flying north
    dt = 0.5
    Q = process_noise_matrix(x, u, dt, noise)
    tau = INPUT_CORRELATION_S
    assert Q[0, 0] == pytest.approx(2 * 0.5**2 * tau * dt)  # along track: airspeed
    assert Q[1, 1] == pytest.approx(2 * math.radians(2.0) ** 2 * tau * 25.0**2 * dt)  # cross: yaw
    assert Q[0, 1] == pytest.approx(0.0, abs=1e-15)
    assert Q[2, 2] == pytest.approx(0.1**2 * dt)
    assert Q[4, 4] == pytest.approx(math.radians(sensors.heading_bias_rw_deg_per_min) ** 2 / 60 * dt)


def test_production_prediction_equals_f_p_ft_plus_q() -> None:
    ekf = _filter()
    x, P = ekf.snapshot()
    u = ProcessInputs(22.0, 0.1, 2.5)
    ekf.predict(u, 0.3)
    F = process_jacobian(x, u, 0.3)
    np.testing.assert_allclose(ekf.state, predict_state(x, u, 0.3), rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        ekf.covariance, F @ P @ F.T + process_noise_matrix(x, u, 0.3, NOISE), rtol=1e-12, atol=1e-12
    )


# -- gate and update ----------------------------------------------------------------------------


def test_gate_rejects_just_outside_and_fuses_just_inside_with_exact_test_ratio() -> None:
    for factor, expect_fused in ((0.99, True), (1.01, False)):
        ekf = _filter()
        x, P = ekf.snapshot()
        R = np.diag([4.0, 9.0])
        S = P[:2, :2] + R
        direction = np.array([1.0, 0.5])
        d_unit = float(direction @ np.linalg.solve(S, direction))
        y = direction * (5.0 / math.sqrt(d_unit)) * factor  # Mahalanobis distance 5 * factor
        diag = ekf.update(PositionMeasurement(1.0, "p", x[:2] + y, R), None)
        assert diag.test_ratio == pytest.approx(factor**2, rel=1e-9)
        assert diag.fused is expect_fused and diag.rejected is not expect_fused
        assert np.array_equal(ekf.state, x) is not expect_fused
        assert diag.innovation_variance == pytest.approx((S[0, 0], S[1, 1]))
        assert diag.observation_variance == (4.0, 9.0)


def test_update_is_joseph_form_and_equals_the_textbook_posterior() -> None:
    ekf = _filter()
    x, P = ekf.snapshot()
    u = ProcessInputs(20.0, 0.0, 1.0)
    m = PoseMeasurement(0.0, "v", np.array([12.0, -4.0, 0.97]), np.diag([4.0, 4.0, 1e-3]), 1.0)
    diag = ekf.update(m, u)
    assert diag.fused
    H = m.jacobian(x, u)
    S = H @ P @ H.T + m.R
    K = P @ H.T @ np.linalg.inv(S)
    y = m.residual(m.z, m.h(x, u))
    np.testing.assert_allclose(ekf.state, x + K @ y, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ekf.covariance, (np.eye(6) - K @ H) @ P, rtol=1e-9, atol=1e-12)
    _assert_spd(ekf.covariance)


def test_yaw_residual_is_wrapped_across_pi() -> None:
    ekf = _filter(np.array([0, 0, 0, 0, 0.0, 1.0]))
    fix = VisionFix(0.0, 0.0, 0.0, np.diag([4.0, 4.0, 1e-3]), yaw_rad=math.pi - 0.01)
    m = vision_fix_measurement(fix, ahrs_yaw_rad=-math.pi + 0.01)  # true yaw 0.02 rad away
    diag = ekf.update(m, None)
    assert diag.fused
    assert diag.innovation[2] == pytest.approx(-0.02, abs=1e-12)
    # the bias moves towards explaining the 0.02 rad, not 2π - 0.02
    assert 0.0 < ekf.state[4] < 0.02


def test_non_positive_definite_innovation_covariance_is_refused() -> None:
    ekf = _filter()
    before = ekf.snapshot()
    bad = PositionMeasurement(0.0, "p", np.array([10.0, -5.0]), np.array([[-1e6, 0.0], [0.0, 1.0]]))
    diag = ekf.update(bad, None)
    assert diag.rejected and not diag.fused and diag.test_ratio == math.inf
    assert np.array_equal(ekf.state, before[0]) and np.array_equal(ekf.covariance, before[1])


def test_reset_position_zeroes_cross_covariances() -> None:
    ekf = _filter()
    ekf.predict(ProcessInputs(20.0, 0.0, 0.7), 5.0)
    assert abs(ekf.covariance[0, 4]) > 0  # correlated with the bias before
    ekf.reset_position(1.0, 2.0, np.diag([9.0, 4.0]))
    P = ekf.covariance
    assert ekf.state[:2].tolist() == [1.0, 2.0]
    np.testing.assert_array_equal(P[:2, 2:], 0.0)
    np.testing.assert_array_equal(P[:2, :2], np.diag([9.0, 4.0]))
    _assert_spd(P)


# -- robustness ---------------------------------------------------------------------------------


def test_covariance_stays_spd_and_finite_under_adversarial_inputs() -> None:
    ekf = _filter()
    u = ProcessInputs(35.0, 0.2, 1.0)
    ekf.predict(u, 1e6)  # a huge gap
    _assert_spd(ekf.covariance)
    assert np.all(ekf.covariance.diagonal() <= np.array([1e12, 1e12, 1e4, 1e4, math.pi**2, 1.0]) * (1 + 1e-9))
    z = ekf.state[:2] + 1000.0
    for _ in range(50):  # tiny R against a huge P, repeatedly
        diag = ekf.update(PositionMeasurement(0.0, "p", z, np.eye(2) * 1e-12), u)
        _assert_spd(ekf.covariance)
    assert diag.fused
    for _ in range(200):  # many identical, perfectly certain velocity updates
        ekf.update(VelocityMeasurement(0.0, "v", np.array([30.0, 5.0]), np.eye(2) * 1e-12), u)
        _assert_spd(ekf.covariance)
    for dt in (1e-9, 1e-3, 1e3):
        ekf.predict(ProcessInputs(149.0, 1.5, -3.0), dt)
        _assert_spd(ekf.covariance)
    assert np.all(np.isfinite(ekf.state))
    assert 0.5 <= ekf.state[5] <= 2.0 and -math.pi <= ekf.state[4] < math.pi


@pytest.mark.parametrize("dt", [math.inf, -1.0, math.nan])
def test_bad_time_steps_raise_and_leave_the_filter_untouched(dt: float) -> None:
    ekf = _filter()
    x, P = ekf.snapshot()
    with pytest.raises(InputError, match="prediction step"):
        ekf.predict(ProcessInputs(20.0, 0.0, 0.0), dt)
    assert np.array_equal(ekf.state, x) and np.array_equal(ekf.covariance, P)


def test_repair_covariance_makes_an_indefinite_matrix_spd_and_keeps_a_good_one() -> None:
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    C = A @ A.T + np.eye(6)
    d = np.array([5.0, 5.0, 1.0, 1.0, 0.05, 0.03]) / np.sqrt(np.diag(C))
    good = C * np.outer(d, d)  # realistic sigmas, random correlations
    np.testing.assert_allclose(repair_covariance(good), good, rtol=1e-6)
    bad = good.copy()
    bad[0, 1] = bad[1, 0] = 10 * math.sqrt(bad[0, 0] * bad[1, 1])  # correlation 10: indefinite
    _assert_spd(repair_covariance(bad))
    with pytest.raises(InputError):
        repair_covariance(np.full((6, 6), np.nan))


# -- consistency (NEES) -------------------------------------------------------------------------


def test_position_nees_of_a_matched_model_is_inside_the_95_percent_chi_square_band() -> None:
    """Monte Carlo: M independent seeded runs of the true process model with noise drawn from Q
    and fixes drawn from R; the sum of the final position NEES is chi-square with 2M dof."""
    runs, steps, dt = 100, 150, 0.1
    P0 = initial_covariance(5.0, 1.0, math.radians(3.0), 0.03)
    nees = []
    for seed in range(runs):
        rng = np.random.default_rng(seed)
        x_true = np.array([0, 0, 2.0, -1.0, 0.0, 1.0]) + np.linalg.cholesky(P0) @ rng.normal(size=6)
        ekf = Ekf(np.array([0, 0, 2.0, -1.0, 0.0, 1.0]), P0, NOISE, 5.0)
        for k in range(steps):
            u = ProcessInputs(20.0, 0.0, 0.05 * k)  # a steady turn
            Q = process_noise_matrix(x_true, u, dt, NOISE)
            x_true = predict_state(x_true, u, dt) + np.linalg.cholesky(Q) @ rng.normal(size=6)
            ekf.predict(u, dt)
            if k % 10 == 9:
                R = np.diag([9.0, 4.0])
                z = x_true[:2] + np.sqrt(np.diag(R)) * rng.normal(size=2)
                ekf.update(PositionMeasurement(k * dt, "p", z, R), u)
        e = ekf.state[:2] - x_true[:2]
        nees.append(float(e @ np.linalg.solve(ekf.covariance[:2, :2], e)))
    total = sum(nees)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * runs)
    print(f"sum of NEES {total:.1f}, 95% band [{lo:.1f}, {hi:.1f}]")
    assert lo <= total <= hi, f"sum of NEES {total:.1f} outside [{lo:.1f}, {hi:.1f}]"


# -- models and the rejection monitor -----------------------------------------------------------


def test_gps_sigma_uses_h_acc_then_hdop_then_the_documented_assumption() -> None:
    gps = GpsConfig(uere_m=3.0)
    base = dict(t_s=0.0, lat_deg=60.0, lon_deg=22.0, alt_amsl_m=100.0, fix_type=3)
    assert gps_horizontal_sigma_m(GpsSample(**base, h_acc_m=1.5, hdop=2.0), gps) == 1.5
    assert gps_horizontal_sigma_m(GpsSample(**base, hdop=1.2), gps) == pytest.approx(3.6)
    assert gps_horizontal_sigma_m(GpsSample(**base), gps) == pytest.approx(ASSUMED_HDOP * 3.0)


def test_vision_fix_without_yaw_is_a_2d_measurement_and_with_yaw_a_joint_3d_one() -> None:
    cov3 = np.array([[4.0, 1.0, 0.01], [1.0, 5.0, 0.0], [0.01, 0.0, 0.002]])
    m3 = vision_fix_measurement(VisionFix(0.0, 1.0, 2.0, cov3, yaw_rad=0.5), ahrs_yaw_rad=0.6)
    m2 = vision_fix_measurement(VisionFix(0.0, 1.0, 2.0, cov3[:2, :2]), ahrs_yaw_rad=0.6)
    np.testing.assert_array_equal(m3.R, cov3)  # not split into independent updates
    x = np.array([0, 0, 0, 0, 0.04, 1.0])
    assert m3.h(x, None)[2] == pytest.approx(0.56)  # ahrs_yaw - bias
    assert m3.jacobian(x, None)[2, 4] == -1.0
    assert m2.z.shape == (2,) and m2.R.shape == (2, 2)


def _rejected(t: float, innov: tuple[float, float]) -> RejectedMeasurement:
    return RejectedMeasurement(t, np.zeros(2), np.array(innov), np.eye(2) * 4.0)


def test_rejection_monitor_fires_only_after_a_long_enough_consistent_streak() -> None:
    mon = RejectionMonitor(reset_after_s=5.0, gate_sigma=5.0)
    rng = np.random.default_rng(0)
    fits = [mon.add(_rejected(t, tuple(50 + 2 * rng.normal(size=2)))) for t in np.arange(0, 6, 1.0)]
    assert [f is not None for f in fits] == [False] * 5 + [True]  # span 5 s reached at t = 5
    assert np.allclose(fits[-1].offset_ne, 50.0, atol=3.0)
    assert np.allclose(fits[-1].drift_ne_mps, 0.0, atol=1.5)


def test_rejection_monitor_fits_a_drift_and_reports_it() -> None:
    """Innovations growing at 3 m/s (a wrong wind) are one consistent streak, not a restart."""
    mon = RejectionMonitor(reset_after_s=5.0, gate_sigma=5.0)
    fits = [mon.add(_rejected(t, (40.0 + 3.0 * t, -10.0))) for t in np.arange(0, 6, 0.5)]
    assert fits[-1] is not None and len(mon.streak) == 12
    np.testing.assert_allclose(fits[-1].drift_ne_mps, [3.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(fits[-1].offset_ne, [40.0 + 3.0 * 5.5, -10.0], atol=1e-9)


def test_rejection_monitor_restarts_on_disagreeing_measurements() -> None:
    mon = RejectionMonitor(reset_after_s=5.0, gate_sigma=5.0)
    fits = [mon.add(_rejected(t, (60.0 * (-1) ** int(t), 0.0))) for t in np.arange(0, 10, 1.0)]
    assert not any(f is not None for f in fits)
    assert len(mon.streak) <= 2  # two points always fit offset + drift; never min_count


def test_config_gate_is_the_default_of_5_sigma() -> None:
    assert FbnavConfig().filter.gate_sigma == 5.0
    assert STATE_DIM == 6


def test_wind_random_walk_grows_with_the_estimated_wind_as_documented() -> None:
    """Q's wind block is the slow-change floor plus the gusts of the turbulence-intensity model,
    ``2 (I |w|)^2 / tau_g`` at the state's wind, in the reference, the production step and the
    smoother's process factor alike."""
    from fusion.ekf_model import process_noise_matrix
    from fusion.smoother_factors import process_covariance

    sensors = SensorConfig(wind_rw_mps_per_sqrt_s=0.05, turbulence_intensity=0.1,
                           gust_correlation_s=10.0)
    noise = ProcessNoise.from_config(sensors)
    expected = 0.05**2 + 2.0 * (0.1 * 10.0) ** 2 / 10.0  # |w| = 10 m/s: 1 m/s gusts
    assert noise.wind_psd_at(6.0, 8.0) == pytest.approx(expected)
    assert noise.wind_psd_at(0.0, 0.0) == pytest.approx(0.05**2)
    x = np.array([0.0, 0.0, 6.0, 8.0, 0.0, 1.0])
    u = ProcessInputs(tas_mps=20.0, yaw_ahrs_rad=0.3, pitch_rad=0.0)
    Q = process_noise_matrix(x, u, 0.2, noise)
    assert Q[2, 2] == pytest.approx(expected * 0.2) and Q[3, 3] == pytest.approx(expected * 0.2)
    from fusion.smoother_factors import DeadReckoningIncrement

    inc = DeadReckoningIncrement(2.0, np.zeros(2), np.zeros((2, 2)))
    assert process_covariance(inc, noise, (6.0, 8.0))[2, 2] == pytest.approx(expected * 2.0)
    assert process_covariance(inc, noise)[2, 2] == pytest.approx(0.05**2 * 2.0)
