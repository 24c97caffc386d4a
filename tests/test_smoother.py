"""The GTSAM fixed-lag smoother: factors, agreement with a full batch solve, robustness, bounded
memory, wind/bias convergence, covariance consistency, modes and input handling.

Synthetic flights, the fake localiser and the feeding loop are the EKF tests' helpers
(``tests/test_navigator.py``: seeded racetrack, AHRS bias and Gauss–Markov input noise, GPS at
5 Hz, fixes = truth + declared noise); ``fly`` works unchanged because the smoother offers the
same ``push`` / ``initialised`` / ``filter_state`` interface as the Navigator.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from scipy import stats

from fusion.config import FbnavConfig, SensorConfig, override
from fusion.ekf import ProcessInputs, ProcessNoise, predict_state, process_noise_matrix
from fusion.errors import InputError, InvalidSampleError, OutOfOrderError
from fusion.history import AirEvent
from fusion.metrics import ellipse_coverage
from fusion.smoother import FixedLagSmootherNavigator, keyframe_key
from fusion.smoother_factors import (
    DeadReckoningIncrement,
    InputLog,
    absolute_fix_error,
    absolute_fix_factor,
    ground_velocity_error,
    ground_velocity_factor,
    noise_model,
    process_covariance,
    process_error,
    process_factor,
)
from fusion.types import AirDataSample, AttitudeSample, CameraFrame, GpsSample, NavMode, VisionFix
from tests.test_navigator import (
    ALT_M,
    GROUND_M,
    IMAGE,
    LTP,
    FakeLocalizer,
    Flight,
    fly,
    matched,
    racetrack,
)

#: the noise model that matches this module's flights (tests.test_navigator.MATCHED: AHRS yaw and
#: airspeed errors Gauss-Markov with tau = 1 s, a constant wind without gusts)
CONSTANT_WIND = matched()
NOISE = ProcessNoise.from_config(SensorConfig(), CONSTANT_WIND.filter.input_correlation_s)


def make_smoother(
    loc: FakeLocalizer | None = None, cfg: FbnavConfig | None = None, **kw
) -> FixedLagSmootherNavigator:
    return FixedLagSmootherNavigator(cfg or CONSTANT_WIND, LTP, GROUND_M, loc, **kw)


def _within_3_sigma(est: float, truth: float, var: float) -> bool:
    return abs(est - truth) <= 3.0 * math.sqrt(var)


# --------------------------------------------------------------------------------------------------
# Factors
# --------------------------------------------------------------------------------------------------


def _numeric_jacobian(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = h
        cols.append((f(x + d) - f(x - d)) / (2 * h))
    return np.stack(cols, axis=1)


def _random_state(rng: np.random.Generator) -> np.ndarray:
    return np.array(
        [*rng.normal(0, 100, 2), *rng.normal(0, 5, 2), rng.uniform(-0.5, 0.5), rng.uniform(0.9, 1.1)]
    )


def _check_process_jacobians(x0: np.ndarray, x1: np.ndarray, inc: DeadReckoningIncrement) -> None:
    _, (H0, H1) = process_error(x0, x1, inc)
    np.testing.assert_allclose(H0, _numeric_jacobian(lambda x: process_error(x, x1, inc)[0], x0), atol=1e-6)
    np.testing.assert_allclose(H1, _numeric_jacobian(lambda x: process_error(x0, x, inc)[0], x1), atol=1e-6)


def test_process_factor_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        x0, x1 = _random_state(rng), _random_state(rng)
        u = ProcessInputs(rng.uniform(15.0, 30.0), rng.uniform(-0.2, 0.2), rng.uniform(-math.pi, math.pi))
        T = rng.uniform(0.1, 0.5)
        air = (
            u.tas_mps * math.cos(u.pitch_rad) * np.array([math.cos(u.yaw_ahrs_rad), math.sin(u.yaw_ahrs_rad)])
        )
        inc = DeadReckoningIncrement(T, air * T, np.eye(2))
        _check_process_jacobians(x0, x1, inc)
        # the error is the EKF's process model: zero for the EKF's prediction, not for a random x1
        np.testing.assert_allclose(process_error(x0, predict_state(x0, u, T), inc)[0], 0.0, atol=1e-9)
        assert np.abs(process_error(x0, x1, inc)[0]).max() > 1.0


@pytest.mark.parametrize("with_yaw", [False, True])
@pytest.mark.parametrize("alpha", [0.0, 0.35])
def test_fix_factor_jacobians_match_finite_differences(with_yaw: bool, alpha: float) -> None:
    rng = np.random.default_rng(1)
    x0, x1 = _random_state(rng), _random_state(rng)
    z = np.array([10.0, -20.0, -3.1]) if with_yaw else np.array([10.0, -20.0])
    yaw = 3.0 if with_yaw else None  # ψ − b − z = 6.1 − b: only the wrap brings it into [−π, π)
    if alpha == 0.0:
        e, (H0,) = absolute_fix_error(x0, None, 0.0, z, yaw)
        np.testing.assert_allclose(
            H0, _numeric_jacobian(lambda x: absolute_fix_error(x, None, 0.0, z, yaw)[0], x0), atol=1e-6
        )
        np.testing.assert_allclose(e[:2], x0[:2] - z[:2])
    else:
        e, (H0, H1) = absolute_fix_error(x0, x1, alpha, z, yaw)
        np.testing.assert_allclose(
            H0, _numeric_jacobian(lambda x: absolute_fix_error(x, x1, alpha, z, yaw)[0], x0), atol=1e-6
        )
        np.testing.assert_allclose(
            H1, _numeric_jacobian(lambda x: absolute_fix_error(x0, x, alpha, z, yaw)[0], x1), atol=1e-6
        )
        np.testing.assert_allclose(e[:2], (1 - alpha) * x0[:2] + alpha * x1[:2] - z[:2])
    if with_yaw:
        assert -math.pi <= e[2] < math.pi


def test_ground_velocity_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(2)
    x, a, z = _random_state(rng), np.array([18.0, -7.0]), np.array([20.0, -4.0])
    e, (H,) = ground_velocity_error(x, a, z)
    np.testing.assert_allclose(
        H, _numeric_jacobian(lambda v: ground_velocity_error(v, a, z)[0], x), atol=1e-6
    )
    assert H[:, :2].any() == 0.0  # position does not enter a velocity


def test_gtsam_factors_carry_the_numpy_errors_and_their_whitened_jacobians() -> None:
    rng = np.random.default_rng(3)
    k0, k1 = keyframe_key(0), keyframe_key(1)
    x0, x1 = _random_state(rng), _random_state(rng)
    values = gtsam.Values()
    values.insert(k0, x0)
    values.insert(k1, x1)
    inc = DeadReckoningIncrement(0.3, np.array([5.0, 1.0]), np.array([[0.2, 0.05], [0.05, 0.3]]))
    R3 = np.diag([9.0, 4.0, 1e-3])
    cases = [
        (process_factor(k0, k1, inc, NOISE), process_error(x0, x1, inc), process_covariance(inc, NOISE)),
        (
            absolute_fix_factor(k0, k1, 0.4, np.array([1.0, 2.0, 0.3]), R3, 0.5, "none"),
            absolute_fix_error(x0, x1, 0.4, np.array([1.0, 2.0, 0.3]), 0.5),
            R3,
        ),
        (
            ground_velocity_factor(k0, np.array([15.0, 3.0]), np.array([14.0, 1.0]), np.eye(2), "none"),
            ground_velocity_error(x0, np.array([15.0, 3.0]), np.array([14.0, 1.0])),
            np.eye(2),
        ),
    ]
    for factor, (e, Hs), cov in cases:
        np.testing.assert_allclose(factor.unwhitenedError(values), e, atol=1e-12)
        A, _ = factor.linearize(values).jacobian()
        H = np.hstack(Hs)
        np.testing.assert_allclose(A.T @ A, H.T @ np.linalg.solve(cov, H), rtol=1e-9, atol=1e-9)


def test_input_integration_equals_the_ekf_euler_steps() -> None:
    # GIVEN attitude at 20 Hz and air data at 7 Hz (unaligned), integrated over 0.43 s
    log = InputLog(NOISE)
    for k in range(12):
        t = 0.05 * k
        log.add_attitude(t, AttitudeSample(t, 0.1, 0.05 * math.sin(k), 0.3 + 0.02 * k))
    for k in range(5):
        t = 0.01 + k / 7.0
        log.add_air(t, AirEvent.of(AirDataSample(t, 18.0 + k, ALT_M)))
    t0, t1 = 0.02, 0.45
    inc = log.increment(t0, t1)
    x = np.array([3.0, -2.0, 4.0, -3.0, 0.07, 1.04])
    # WHEN the EKF steps the same held inputs from event to event
    cuts = sorted(
        {
            t0,
            t1,
            *[0.05 * k for k in range(12) if t0 < 0.05 * k < t1],
            *[0.01 + k / 7 for k in range(5) if t0 < 0.01 + k / 7 < t1],
        }
    )
    x_ekf, Q_ekf = x.copy(), np.zeros((2, 2))
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        u = log.held_at(a).u
        x_ekf = predict_state(x_ekf, u, b - a)
        Q_ekf += process_noise_matrix(np.array([0, 0, 0, 0, 0.0, 1.0]), u, b - a, NOISE)[:2, :2]
    # THEN the pre-integrated increment gives the same position and (at unit scale, zero bias) noise
    x1 = x.copy()
    x1[:2] += x[5] * (
        np.array([[math.cos(x[4]), math.sin(x[4])], [-math.sin(x[4]), math.cos(x[4])]]) @ inc.air_ne_m
    )
    x1[:2] += x[2:4] * inc.duration_s
    np.testing.assert_allclose(x1, x_ekf, atol=1e-9)
    np.testing.assert_allclose(inc.cov_ne_m2, Q_ekf, rtol=1e-9, atol=1e-15)
    assert inc.duration_s == pytest.approx(0.43) and len(cuts) > 8


def test_noise_model_wraps_the_selected_m_estimator() -> None:
    cov = np.diag([4.0, 9.0])
    assert isinstance(noise_model(cov, "none"), gtsam.noiseModel.Gaussian)
    for kernel in ("huber", "cauchy"):
        model = noise_model(cov, kernel)
        assert isinstance(model, gtsam.noiseModel.Robust) and kernel in str(model).lower()
    with pytest.raises(InputError, match="robust kernel 'tukey'"):
        noise_model(cov, "tukey")
    with pytest.raises(InputError, match="not finite positive definite"):
        noise_model(np.diag([1.0, -1.0]), "huber")


# --------------------------------------------------------------------------------------------------
# Fixed lag versus a batch solve of the whole graph
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["incremental", "batch"])
def test_fixed_lag_newest_state_matches_a_full_batch_solve(backend: str) -> None:
    """Marginalisation freezes the linearisation point of the marginalised keyframes; with this
    nearly linear model the newest state must agree with Levenberg–Marquardt on the full graph to
    a small fraction of its own σ (measured ≤ 0.05σ; bound 0.15σ), and so must its σ (measured
    ≤ 0.6 %; bound 2 %)."""
    flight = racetrack(seed=21, duration_s=16.0, frame_hz=2.0)
    loc = FakeLocalizer(flight.truth, seed=21, sigma_m=3.0, yaw_sigma_rad=math.radians(1.5))
    nav = make_smoother(loc, backend=backend, record_graph=True)
    fly(nav, flight, gps_until_s=6.0)
    nav.flush()
    assert nav.keyframe_times[0] > 6.0  # the run is longer than the lag: something was marginalised
    graph, values = nav.full_graph()
    full = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    kf = nav.keyframe_estimate()
    key = keyframe_key(kf.index)
    sigma = np.sqrt(np.diag(kf.covariance))
    sigma_full = np.sqrt(np.diag(gtsam.Marginals(graph, full).marginalCovariance(key)))
    assert np.all(np.abs(kf.x - full.atVector(key)) <= 0.15 * sigma), (kf.x - full.atVector(key)) / sigma
    np.testing.assert_allclose(sigma, sigma_full, rtol=0.02)


# --------------------------------------------------------------------------------------------------
# Outliers: robust kernel and gate
# --------------------------------------------------------------------------------------------------


def test_robust_kernel_down_weights_an_outlier_fix() -> None:
    """Outliers of 50 and 100 m north (≈ 14σ and 27σ of the innovation) with the gate off; the
    effect is the end state's shift against the same run without the outlier. A Gaussian factor
    pulls linearly, ≈ P/(P+R) · offset (P ≈ 4.3 m², R = 9 m²: 0.33 · offset). Huber caps the
    whitened residual at k = 2.45, so its pull is bounded by ≈ k P / σ_R ≈ 3.5 m whatever the
    offset: doubling the outlier must change it by less than 5 % of the Gaussian change, and it
    stays below 0.3 of the Gaussian effect (measured 2.6 m against 34 m). Cauchy likewise (1.0 m)."""
    flight = racetrack(seed=6, duration_s=16.6)  # the outlier is frame 16 (t = 16 s), GPS until 8 s
    effects: dict[str, dict[float, float]] = {}
    for kernel, offsets in (("none", (50.0, 100.0)), ("huber", (50.0, 100.0)), ("cauchy", (100.0,))):
        cfg = override(CONSTANT_WIND, "smoother.robust_kernel", kernel)
        ends = {}
        for off in (0.0, *offsets):
            loc = FakeLocalizer(flight.truth, seed=6, outliers={16: (off, 0.0)})
            ends[off] = fly(make_smoother(loc, cfg, gate=False), flight, gps_until_s=8.0).x[-1, :2]
        effects[kernel] = {off: float(np.hypot(*(ends[off] - ends[0.0]))) for off in offsets}
    gauss = effects["none"]
    assert 1.8 <= gauss[100.0] / gauss[50.0] <= 2.2 and gauss[100.0] > 25.0, effects
    change = gauss[100.0] - gauss[50.0]
    assert abs(effects["huber"][100.0] - effects["huber"][50.0]) < 0.05 * change, effects
    assert effects["huber"][100.0] < 0.3 * gauss[100.0], effects
    assert effects["cauchy"][100.0] < 0.3 * gauss[100.0], effects


def test_gate_rejects_and_logs_a_50_m_outlier() -> None:
    flight = racetrack(seed=6, duration_s=60.0)
    loc = FakeLocalizer(flight.truth, seed=6, outliers={50: (50.0, 0.0)})
    nav = make_smoother(loc)
    run = fly(nav, flight, gps_until_s=30.0)
    records = [d for d in nav.diagnostics() if d.source == "vision"]
    bad = [d for d in records if d.t_s == flight.frames[50].t_s]
    assert len(bad) == 1 and bad[0].rejected and not bad[0].fused and bad[0].test_ratio > 1.0
    assert bad[0].innovation[0] > 40.0
    good = [d for d in records if d is not bad[0]]
    assert sum(d.fused for d in good) >= len(good) - 1
    after = (run.t > 50.0) & (run.t < 55.0)
    assert np.hypot(*run.err[after].T).max() < 10.0


# --------------------------------------------------------------------------------------------------
# Long runs: convergence, memory, consistency
# --------------------------------------------------------------------------------------------------


class _Recorder:
    """Passes samples to the smoother and records its variable/factor counts once a second."""

    def __init__(self, nav: FixedLagSmootherNavigator) -> None:
        self.nav = nav
        self.counts: list[tuple[float, int, int]] = []

    def push(self, sample) -> None:
        self.nav.push(sample)
        if isinstance(sample, AttitudeSample) and self.nav.initialised and abs(sample.t_s % 1.0) < 1e-9:
            self.counts.append((sample.t_s, self.nav.variable_count, self.nav.factor_count))

    @property
    def initialised(self) -> bool:
        return self.nav.initialised

    @property
    def filter_state(self):
        return self.nav.filter_state


@pytest.fixture(scope="module")
def gps_racetrack() -> tuple[Flight, object, _Recorder]:
    flight = racetrack(seed=1, duration_s=200.0)
    rec = _Recorder(make_smoother())
    return flight, fly(rec, flight, frames=False), rec


def test_wind_bias_and_scale_converge_with_gps_while_turning(gps_racetrack) -> None:
    flight, run, _ = gps_racetrack
    x, P = run.x[-1], run.P[-1]
    assert _within_3_sigma(x[2], flight.wind[0], P[2, 2]) and _within_3_sigma(x[3], flight.wind[1], P[3, 3])
    assert _within_3_sigma(x[4], flight.bias_rad, P[4, 4])
    assert _within_3_sigma(x[5], flight.scale, P[5, 5])
    assert math.sqrt(P[2, 2]) < 0.3 and math.sqrt(P[4, 4]) < math.radians(1.0) and math.sqrt(P[5, 5]) < 0.02
    assert np.hypot(*run.err[run.t > 20].T).max() < 5.0


def test_memory_stays_bounded_by_the_lag(gps_racetrack) -> None:
    _, _, rec = gps_racetrack
    t, nvars, nfactors = (np.array(c) for c in zip(*rec.counts, strict=True))
    lag, gps_period = FbnavConfig().smoother.lag_s, 0.2
    late = t > 2 * lag
    # one variable per keyframe; each 5 Hz GPS sample creates one (sooner than the 0.25 s
    # interval), so the window holds lag / 0.2 s keyframes, + the newest, +1 while updating
    assert nvars[late].max() <= lag / gps_period + 2 and nvars[late].min() >= lag / gps_period - 1
    # factors: per keyframe one process factor and one GPS position and velocity, plus the
    # marginal factor; constant once the window is full
    assert nfactors[late].max() <= (lag / gps_period + 2) * 3 + 2
    assert nfactors[late].max() - nfactors[late].min() <= 6
    assert len(rec.counts) > 150  # counted over the whole run


def test_heading_bias_and_wind_converge_from_vision_fixes_with_yaw_without_gps() -> None:
    flight = racetrack(seed=2, duration_s=150.0, frame_hz=2.0)
    loc = FakeLocalizer(flight.truth, seed=2, sigma_m=3.0, yaw_sigma_rad=math.radians(1.5))
    nav = make_smoother(loc)
    nav.push(flight.inputs[0])
    nav.push(flight.inputs[1])
    nav.initialise(0.0, 0.0, 5.0, t_s=0.0)
    run = fly(nav, flight, gps_until_s=-1.0)
    x, P = run.x[-1], run.P[-1]
    assert _within_3_sigma(x[4], flight.bias_rad, P[4, 4]) and math.sqrt(P[4, 4]) < math.radians(1.0)
    assert _within_3_sigma(x[2], flight.wind[0], P[2, 2]) and _within_3_sigma(x[3], flight.wind[1], P[3, 3])
    # closed loop: the localiser's prior is the smoother's estimate, with the bias-corrected yaw
    last = loc.priors[-1]
    n, e, yaw_true = flight.truth.at(last.t_s)
    assert math.hypot(last.north_m - n, last.east_m - e) < 4.0 * math.sqrt(
        last.covariance_ne.diagonal().max()
    )
    assert abs((last.yaw_rad - yaw_true + math.pi) % (2 * math.pi) - math.pi) < math.radians(10)


def test_position_nees_and_coverage_on_a_gps_denied_vision_run() -> None:
    """As the EKF's test: NEES at checkpoints 15 s apart (treated as independent) summed is χ² with
    2K dof, inside its 95 % band. Coverage of the 95 % ellipse over every output (autocorrelated,
    so only a loose band): between 0.90 and 0.995 (measured 0.987; the EKF gives 0.990). NEES sum
    measured 28.9 (EKF 28.3) in the band [22.9, 56.9]: both are on the conservative side."""
    flight = racetrack(seed=3, duration_s=330.0)
    run = fly(make_smoother(FakeLocalizer(flight.truth, seed=3, sigma_m=3.0)), flight, gps_until_s=30.0)
    checkpoints = np.searchsorted(run.t, np.arange(45.0, 330.0, 15.0))
    e, C = run.err[checkpoints], run.cov[checkpoints]
    nees = np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])
    lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * len(nees))
    assert lo <= nees.sum() <= hi, f"NEES sum {nees.sum():.1f} outside [{lo:.1f}, {hi:.1f}]"
    denied = run.t > 40.0
    coverage = ellipse_coverage(run.err[denied], run.cov[denied])[0.95]
    assert 0.90 <= coverage <= 0.995, coverage
    assert np.hypot(*run.err[denied].T).max() < 15.0


# --------------------------------------------------------------------------------------------------
# Modes, step API and input handling
# --------------------------------------------------------------------------------------------------


def test_mode_sequence_gps_vision_dead_reckoning_lost_relocalised() -> None:
    cfg = override(CONSTANT_WIND, "filter.lost_eph_m", 15.0)
    flight = racetrack(seed=5, duration_s=130.0)
    loc = FakeLocalizer(flight.truth, seed=5, outages=((50.0, 120.0),))
    nav = make_smoother(loc, cfg)
    events = sorted(
        [(s.t_s, 0, i, s) for i, s in enumerate(flight.inputs)]
        + [(s.t_s, 1, i, s) for i, s in enumerate(flight.gps) if s.t_s < 30.0]
        + [(f.t_s, 2, i, f) for i, f in enumerate(flight.frames)],
        key=lambda ev: ev[:3],
    )
    modes = {}
    for _, kind, _, sample in events:
        nav.push(sample)
        if kind == 0 and nav.initialised and abs(sample.t_s * 2 - round(sample.t_s * 2)) < 1e-9:
            sol = nav.solution
            modes[round(sol.t_s, 2)] = (sol.mode, sol.eph_m)
    assert modes[29.5][0] is NavMode.GPS
    assert modes[31.5][0] is NavMode.VISION and modes[49.5][0] is NavMode.VISION
    assert modes[51.5][0] is NavMode.VISION and modes[52.5][0] is NavMode.DEAD_RECKONING  # last fix 49 s
    lost = [t for t, (m, _) in modes.items() if m is NavMode.LOST]
    assert lost and 52.5 < lost[0] < 120.0
    assert all((m is NavMode.LOST) == (eph > 15.0) for t, (m, eph) in modes.items() if 52.5 < t < 120)
    back = [p for p in loc.priors if p.t_s >= 120.0]
    assert back[0].relocalise and not any(p.relocalise for p in loc.priors if 35.0 < p.t_s < 50.0)
    assert modes[123.0][0] is NavMode.VISION and modes[123.0][1] < 10.0


def _started(flight: Flight) -> FixedLagSmootherNavigator:
    nav = make_smoother()
    for s in flight.inputs[:40]:
        nav.push(s)
    nav.push(flight.gps[4])  # t = 1.0 s initialises
    for s in flight.inputs[40:120]:
        nav.push(s)
    return nav


def test_bad_samples_are_refused_and_leave_the_state_untouched() -> None:
    flight = racetrack(seed=10, duration_s=20.0)
    nav = _started(flight)
    before = nav.filter_state
    stale = [
        AttitudeSample(1.5, 0.0, 0.0, 0.0),
        AirDataSample(1.5, 20.0, ALT_M),
        GpsSample(0.5, 60.4047, 22.4659, ALT_M, fix_type=3, h_acc_m=1.0),
    ]
    for s in stale:
        with pytest.raises(OutOfOrderError, match="older than the newest"):
            nav.push(s)
    with pytest.raises(InvalidSampleError, match="yaw_rad is nan"):
        nav.push(AttitudeSample(3.0, 0.0, 0.0, math.nan))
    with pytest.raises(InputError, match="unsupported sample type"):
        nav.push("not a sample")  # type: ignore[arg-type]
    for s in flight.inputs[120:]:  # 14 s more: t = 0.5 s falls out of the 8 s window
        nav.push(s)
    mid = nav.filter_state
    with pytest.raises(OutOfOrderError, match="older than the smoother window"):
        nav.push(CameraFrame(0.5, IMAGE))
    with pytest.raises(OutOfOrderError, match="older than the smoother window"):
        nav.add_fix(VisionFix(0.5, 0.0, 0.0, np.eye(2)))
    after = nav.filter_state
    assert np.array_equal(mid.x, after.x) and np.array_equal(mid.covariance, after.covariance)
    t = flight.inputs[-1].t_s
    nav.add_fix(VisionFix(t, 0.0, 0.0, np.eye(2) * 4.0))
    mid = nav.filter_state
    with pytest.raises(OutOfOrderError, match="repeats the previous frame's capture time"):
        nav.add_fix(VisionFix(t, 0.0, 0.0, np.eye(2) * 4.0))
    after = nav.filter_state
    assert np.array_equal(mid.x, after.x) and np.array_equal(mid.covariance, after.covariance)
    assert before.t_s < mid.t_s


def test_same_samples_give_the_same_solutions() -> None:
    flight = racetrack(seed=12, duration_s=25.0)
    runs = [
        fly(make_smoother(FakeLocalizer(flight.truth, seed=1)), flight, gps_until_s=12, latency_s=0.2)
        for _ in range(2)
    ]
    assert np.array_equal(runs[0].x, runs[1].x) and np.array_equal(runs[0].P, runs[1].P)


def test_a_late_fix_is_fused_at_its_capture_time() -> None:
    """With 0.45 s latency every fix still lands on its capture time: the final state equals the
    on-time run up to iSAM2's linearisation order (bound 0.05σ)."""
    flight = racetrack(seed=13, duration_s=30.0)
    late = fly(make_smoother(FakeLocalizer(flight.truth, seed=2)), flight, gps_until_s=10, latency_s=0.45)
    on_time = fly(make_smoother(FakeLocalizer(flight.truth, seed=2)), flight, gps_until_s=10)
    sigma = np.sqrt(np.diag(on_time.P[-1]))
    assert np.all(np.abs(late.x[-1] - on_time.x[-1]) <= 0.05 * sigma)


def test_add_fix_solution_and_setup_errors() -> None:
    with pytest.raises(InputError, match="backend 'fast'"):
        make_smoother(backend="fast")
    with pytest.raises(InputError, match="keyframe interval"):
        make_smoother(keyframe_interval_s=5.0)
    with pytest.raises(InputError, match="is not a Localizer"):
        FixedLagSmootherNavigator(FbnavConfig(), LTP, GROUND_M, object())  # type: ignore[arg-type]
    nav = make_smoother()
    assert nav.solution is None and nav.filter_state is None
    with pytest.raises(InputError, match="not initialised"):
        nav.search_prior(0.0)
    with pytest.raises(InputError, match="needs record_graph"):
        nav.full_graph()
    flight = racetrack(seed=14, duration_s=8.0)
    events = sorted(
        [(s.t_s, 0, i, s) for i, s in enumerate(flight.inputs)]
        + [(g.t_s, 1, i, g) for i, g in enumerate(flight.gps)]
    )
    later = [s for t, _, _, s in events if t >= 6.0 and isinstance(s, AttitudeSample)]
    for _, _, _, s in (ev for ev in events if ev[0] < 6.0):
        nav.push(s)
    with pytest.raises(InputError, match="needs a VisionFix"):
        nav.add_fix("fix")  # type: ignore[arg-type]
    # an add_fix'ed fix (the caller ran the localiser) is gated, logged and fused at its time
    n, e, _ = flight.truth.at(5.0)
    diag = nav.add_fix(VisionFix(5.0, n + 1.0, e, np.eye(2) * 4.0))
    assert diag is not None and diag.fused and diag.innovation[0] == pytest.approx(1.0, abs=4.0)
    sol = nav.step(later[0])
    assert sol is not None and sol.last_update is diag and sol.mode is NavMode.GPS
    assert [d.source for d in nav.diagnostics()][:1] == ["gps_init"]
    lat, lon, _ = LTP.geodetic_from_ned(sol.north_m, sol.east_m)
    assert (sol.lat_deg, sol.lon_deg) == pytest.approx((float(lat), float(lon)), abs=1e-12)
    assert math.hypot(sol.vel_n_mps, sol.vel_e_mps) == pytest.approx(20.0 * 1.0 + 0.0, abs=6.0)


def test_the_smoother_runs_with_gps_position_only_samples_and_processes_inputs_between() -> None:
    # GPS without velocity, inputs only: the velocity factor is optional
    flight = racetrack(seed=15, duration_s=30.0)
    gps = [GpsSample(g.t_s, g.lat_deg, g.lon_deg, g.alt_amsl_m, 3, h_acc_m=1.5) for g in flight.gps]
    nav = make_smoother(fuse_gps_velocity=False)
    run = fly(
        nav,
        Flight(flight.truth, flight.inputs, gps, [], flight.wind, flight.bias_rad, flight.scale),
        frames=False,
    )
    assert {d.source for d in nav.diagnostics()} == {"gps_init", "gps"}
    assert np.hypot(*run.err[run.t > 10].T).max() < 5.0


def test_the_module_docstring_example_runs() -> None:
    import doctest

    import fusion.smoother

    result = doctest.testmod(fusion.smoother, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 8 and result.failed == 0
