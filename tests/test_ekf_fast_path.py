"""The EKF's closed-form fast paths are exact special cases of the general matrix path.

``Ekf.update`` sends 2-D position fixes and joint N/E/yaw fixes through scalar kernels and the
prediction writes out ``F P Fᵀ + Q``; here both are compared with the general path
(``Ekf.update_general``, and ``process_jacobian`` / ``process_noise_matrix``) on seeded random
inputs. "Identical" means agreement to 1e-12 in each state's own units: covariance differences
divided by ``sqrt(P_ii P_jj)`` and state differences divided by the prior σ. Random covariances
keep correlations within ±0.7, so rounding is not amplified by ill-conditioning.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.config import SensorConfig
from fusion.ekf import (
    MAX_VARIANCE,
    STATE_DIM,
    Ekf,
    ProcessInputs,
    ProcessNoise,
    _needs_repair,
    ground_velocity,
    predict_state,
    process_jacobian,
    process_noise_matrix,
)
from fusion.errors import InputError
from fusion.gating import inverse_sym3
from fusion.models import (
    MeasurementModel,
    PoseMeasurement,
    PositionMeasurement,
    VelocityMeasurement,
    vision_fix_measurement,
)
from fusion.rotations import wrap_pi
from fusion.types import UpdateDiagnostics, VisionFix

NOISE = ProcessNoise.from_config(SensorConfig())
SIGMAS = np.array([6.0, 6.0, 2.0, 2.0, 0.05, 0.03])
TOL = 1e-12


def _random_cov(rng: np.random.Generator, sigmas: np.ndarray) -> np.ndarray:
    """A random covariance with the given 1-σ values and correlations within ±0.7."""
    n = len(sigmas)
    while True:
        A = rng.normal(size=(n, n))
        C = A @ A.T + n * np.eye(n)
        d = np.sqrt(np.diag(C))
        C = C / np.outer(d, d)
        off = C - np.diag(np.diag(C))
        if np.abs(off).max() <= 0.7:
            P = C * np.outer(sigmas, sigmas)
            return 0.5 * (P + P.T)


def _random_filter(rng: np.random.Generator, bias_near_pi: bool = False) -> tuple[Ekf, Ekf]:
    """Two identical filters at a random state (heading bias optionally next to ±π)."""
    bias = math.pi - 0.002 * rng.random() if bias_near_pi else rng.normal(0.0, 0.05)
    x = np.array([*rng.normal(0, 300, 2), *rng.normal(0, 5, 2), bias, 1 + 0.05 * rng.normal()])
    P = _random_cov(rng, SIGMAS * rng.uniform(0.3, 3.0, STATE_DIM))
    return Ekf(x, P, NOISE, 5.0), Ekf(x, P, NOISE, 5.0)


def _assert_same_filter(fast: Ekf, general: Ekf, prior_P: np.ndarray) -> None:
    xf, Pf = fast.snapshot()
    xg, Pg = general.snapshot()
    sig_prior = np.sqrt(np.diag(prior_P))
    d = np.sqrt(np.diag(Pg))
    np.testing.assert_array_less(np.abs(xf - xg) / sig_prior, TOL)
    np.testing.assert_array_less(np.abs(Pf - Pg) / np.outer(d, d), TOL)
    assert np.array_equal(Pf, Pf.T)  # the kernels write mirrored entries


def _assert_same_record(a: UpdateDiagnostics, b: UpdateDiagnostics) -> None:
    assert (a.fused, a.rejected, a.source, a.t_s) == (b.fused, b.rejected, b.source, b.t_s)
    assert a.observation == b.observation and a.observation_variance == b.observation_variance
    np.testing.assert_allclose(a.innovation, b.innovation, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.innovation_variance, b.innovation_variance, rtol=TOL)
    assert a.test_ratio == pytest.approx(b.test_ratio, rel=TOL, abs=1e-15)


def _position(rng: np.random.Generator, ekf: Ekf, outlier: bool) -> PositionMeasurement:
    R = _random_cov(rng, rng.uniform(0.5, 8.0, 2))
    x = ekf.state
    z = x[:2] + rng.normal(0, 3, 2) + (rng.normal(0, 200, 2) if outlier else 0.0)
    return PositionMeasurement(1.0, "vision", z, R)


def _pose(rng: np.random.Generator, ekf: Ekf, outlier: bool) -> PoseMeasurement:
    """A joint N/E/yaw fix whose AHRS and solved yaws straddle the ±π seam."""
    x = ekf.state
    ahrs = wrap_pi(math.pi + rng.normal(0, 0.05))
    yaw = wrap_pi(ahrs - x[4] + rng.normal(0, 0.03) + (1.0 if outlier else 0.0))
    sig = np.array([rng.uniform(0.5, 8.0), rng.uniform(0.5, 8.0), rng.uniform(0.005, 0.1)])
    fix = VisionFix(2.0, x[0] + rng.normal(0, 3), x[1] + rng.normal(0, 3), _random_cov(rng, sig), yaw)
    m = vision_fix_measurement(fix, ahrs, ahrs_yaw_var_rad2=rng.uniform(0.0, 1e-4))
    assert isinstance(m, PoseMeasurement)
    return m


# -- update kernels ------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["position", "pose"])
@pytest.mark.parametrize("seed", range(4))
def test_fast_update_equals_the_general_update_on_random_inputs(kind: str, seed: int) -> None:
    rng = np.random.default_rng(1000 * seed + len(kind))
    outcomes = set()
    for k in range(60):
        fast, general = _random_filter(rng, bias_near_pi=(k % 3 == 0))
        prior_P = fast.covariance
        make = _position if kind == "position" else _pose
        m = make(rng, fast, outlier=(k % 5 == 4))
        a = fast.update(m, None)
        _assert_same_record(a, general.update_general(m, None))
        _assert_same_filter(fast, general, prior_P)
        outcomes.add(a.rejected)
    assert outcomes == {True, False}  # both the gate's reject and the fusion were compared


def test_pose_fast_path_wraps_the_yaw_and_the_bias_across_pi() -> None:
    """Small bias: the solved and predicted yaws straddle ±π. Bias just below +π: the predicted
    yaw wraps and the updated bias crosses the seam."""
    rng = np.random.default_rng(7)
    wrapped = 0
    for k in range(40):
        near_pi = k % 2 == 0
        fast, general = _random_filter(rng, bias_near_pi=near_pi)
        prior_P = fast.covariance
        m = _pose(rng, fast, outlier=False)
        a, b = fast.update(m, None), general.update_general(m, None)
        _assert_same_record(a, b)
        assert a.fused and abs(a.innovation[2]) < 0.5  # the 2π-wrapped residual, not ~2π
        _assert_same_filter(fast, general, prior_P)
        bias = fast.state[4]
        assert -math.pi <= bias < math.pi
        wrapped += near_pi and bias < 0.0  # started just below +π, crossed the seam
    assert wrapped > 0


def test_fast_paths_are_taken_only_for_their_models(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    fast, _ = _random_filter(rng)
    calls: list[MeasurementModel] = []
    general = Ekf.update_general

    def spy(self: Ekf, m: MeasurementModel, u: ProcessInputs | None) -> UpdateDiagnostics:
        calls.append(m)
        return general(self, m, u)

    monkeypatch.setattr(Ekf, "update_general", spy)
    u = ProcessInputs(20.0, 0.0, 0.3)
    fast.update(_position(rng, fast, False), u)
    fast.update(_pose(rng, fast, False), u)
    assert calls == []
    v = VelocityMeasurement(0.0, "gps_velocity", np.array([18.0, 8.0]), np.eye(2))
    fast.update(v, u)
    assert calls == [v]


@pytest.mark.parametrize("kind", ["position", "pose"])
def test_fast_paths_refuse_a_non_pd_innovation_covariance_and_leave_the_state(kind: str) -> None:
    rng = np.random.default_rng(11)
    fast, general = _random_filter(rng)
    x, P = fast.snapshot()
    m: MeasurementModel
    if kind == "position":
        m = PositionMeasurement(0.0, "p", x[:2], np.diag([-1e9, 1.0]))
    else:
        m = PoseMeasurement(0.0, "v", np.array([x[0], x[1], 0.1]), np.diag([1.0, 1.0, -1.0]), 0.1 + x[4])
    a = fast.update(m, None)
    _assert_same_record(a, general.update_general(m, None))
    assert a.rejected and not a.fused and a.test_ratio == math.inf
    assert np.array_equal(fast.state, x) and np.array_equal(fast.covariance, P)


def test_a_nan_observation_is_rejected_with_an_infinite_not_nan_ratio() -> None:
    fast, _ = _random_filter(np.random.default_rng(12))
    x, P = fast.snapshot()
    d = fast.update(PositionMeasurement(0.0, "p", np.array([math.nan, 0.0]), np.eye(2)), None)
    assert d.rejected and d.test_ratio == math.inf
    assert np.array_equal(fast.state, x) and np.array_equal(fast.covariance, P)


def test_a_long_mixed_run_stays_with_the_general_path() -> None:
    """300 predictions and updates (2-D, 3-D across ±π, velocity, outliers): fast vs general."""

    class GeneralEkf(Ekf):
        __slots__ = ()

        def update(self, model: MeasurementModel, u: ProcessInputs | None) -> UpdateDiagnostics:
            return self.update_general(model, u)

    rng = np.random.default_rng(5)
    x0 = np.array([0.0, 0.0, 1.0, -2.0, 0.02, 1.01])
    P0 = np.diag(SIGMAS**2)
    fast, general = Ekf(x0, P0, NOISE, 5.0), GeneralEkf(x0, P0, NOISE, 5.0)
    fused = 0
    for k in range(300):
        u = ProcessInputs(18 + 4 * rng.random(), 0.1 * rng.normal(), wrap_pi(math.pi + rng.normal(0, 0.3)))
        dt = float(rng.uniform(0.01, 0.5))
        fast.predict(u, dt)
        general.predict(u, dt)
        m: MeasurementModel
        if k % 3 == 0:
            m = _position(rng, fast, outlier=rng.random() < 0.1)
        elif k % 3 == 1:
            m = _pose(rng, fast, outlier=rng.random() < 0.1)
        else:
            z = np.array(ground_velocity(fast.state, u))
            m = VelocityMeasurement(float(k), "gps_velocity", z + rng.normal(0, 0.5, 2), np.eye(2) * 0.25)
        a, b = fast.update(m, u), general.update(m, u)
        assert (a.fused, a.rejected) == (b.fused, b.rejected)
        fused += a.fused
    assert fused > 150
    np.testing.assert_allclose(fast.state, general.state, rtol=1e-10, atol=1e-10)
    d = np.sqrt(np.diag(general.covariance))
    np.testing.assert_array_less(np.abs(fast.covariance - general.covariance) / np.outer(d, d), 1e-10)


# -- prediction -----------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_scalar_prediction_equals_f_p_ft_plus_q_on_random_inputs(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    for _ in range(40):
        ekf, _ = _random_filter(rng, bias_near_pi=rng.random() < 0.3)
        x, P = ekf.snapshot()
        u = ProcessInputs(rng.uniform(8, 45), rng.uniform(-0.4, 0.4), rng.uniform(-math.pi, math.pi))
        dt = float(rng.uniform(1e-3, 3.0))
        ekf.predict(u, dt)
        F = process_jacobian(x, u, dt)
        expected = F @ P @ F.T + process_noise_matrix(x, u, dt, NOISE)
        d = np.sqrt(np.diag(expected))
        np.testing.assert_allclose(ekf.state, predict_state(x, u, dt), rtol=TOL, atol=TOL)
        np.testing.assert_array_less(np.abs(ekf.covariance - expected) / np.outer(d, d), TOL)
        assert np.array_equal(ekf.covariance, ekf.covariance.T)


def test_scalar_prediction_caps_variances_over_a_huge_gap() -> None:
    ekf, _ = _random_filter(np.random.default_rng(9))
    x, P = ekf.snapshot()
    u = ProcessInputs(35.0, 0.2, 1.0)
    ekf.predict(u, 1e7)
    F = process_jacobian(x, u, 1e7)
    raw = F @ P @ F.T + process_noise_matrix(x, u, 1e7, NOISE)
    assert raw[0, 0] > MAX_VARIANCE[0]  # the cap was needed
    Pc = ekf.covariance
    assert np.all(Pc.diagonal() <= MAX_VARIANCE * (1 + 1e-12))
    d = np.sqrt(np.diag(Pc))
    # capping scales rows/columns: correlations are kept
    np.testing.assert_allclose(Pc / np.outer(d, d), raw / np.outer(*[np.sqrt(np.diag(raw))] * 2), atol=1e-9)


@pytest.mark.parametrize("i", range(STATE_DIM))
def test_each_variance_ceiling_is_enforced_on_its_own(i: int) -> None:
    """Variance ``i`` alone ends 1 ppm above its ceiling: only it is capped."""
    u = ProcessInputs(30.0, 0.1, 0.7)
    x = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 1.0])
    base = np.array([1.0, 1.0, 0.5, 0.5, 1e-3, 1e-3])
    F = process_jacobian(x, u, 1.0)
    P = np.diag(base)
    added = np.diag(F @ P @ F.T + process_noise_matrix(x, u, 1.0, NOISE)) - base
    base[i] = MAX_VARIANCE[i] * (1 + 1e-6) - added[i]
    ekf = Ekf(x, np.diag(base), NOISE, 5.0)
    P = np.diag(base)
    expected = F @ P @ F.T + process_noise_matrix(x, u, 1.0, NOISE)
    ekf.predict(u, 1.0)
    got = ekf.covariance.diagonal()
    assert got[i] <= MAX_VARIANCE[i] * (1 + 1e-12)
    others = np.arange(STATE_DIM) != i
    np.testing.assert_allclose(got[others], expected.diagonal()[others], rtol=1e-12)


def test_prediction_to_a_non_finite_covariance_raises_and_leaves_the_filter() -> None:
    ekf, _ = _random_filter(np.random.default_rng(10))
    x, P = ekf.snapshot()
    with pytest.raises(InputError, match="non-finite covariance"):
        ekf.predict(ProcessInputs(1e-100, 0.0, 0.5), 1e200)  # finite position, P overflows
    with pytest.raises(InputError, match="finite range"):
        ekf.predict(ProcessInputs(1e150, 0.0, 0.5), 1e160)
    assert np.array_equal(ekf.state, x) and np.array_equal(ekf.covariance, P)


# -- representation and helpers ----------------------------------------------------------------------


def test_accessors_return_independent_writable_copies_and_restore_checks_shapes() -> None:
    ekf, _ = _random_filter(np.random.default_rng(13))
    x, P = ekf.snapshot()
    for a in (ekf.state, ekf.covariance, *ekf.snapshot()):
        assert a.flags.writeable and a.dtype == np.float64
        a[...] = 0.0
    assert np.array_equal(ekf.state, x) and np.array_equal(ekf.covariance, P)
    with pytest.raises(InputError, match="restore"):
        ekf.restore(x[:5], P)
    lower_changed = P.copy()
    lower_changed[3, 1] += 1.0
    ekf.restore(x + 1.0, lower_changed)  # the upper triangle is kept, mirrored
    assert np.array_equal(ekf.state, x + 1.0) and np.array_equal(ekf.covariance, P)


def test_inverse_sym3_matches_numpy_and_refuses_what_is_not_positive_definite() -> None:
    rng = np.random.default_rng(14)
    for _ in range(50):
        S = _random_cov(rng, rng.uniform(0.01, 10.0, 3))
        inv = inverse_sym3(S[0, 0], S[0, 1], S[0, 2], S[1, 1], S[1, 2], S[2, 2])
        assert inv is not None
        i00, i01, i02, i11, i12, i22 = inv
        M = np.array([[i00, i01, i02], [i01, i11, i12], [i02, i12, i22]])
        np.testing.assert_allclose(M @ S, np.eye(3), atol=1e-12)
    assert inverse_sym3(1.0, 2.0, 0.0, 1.0, 0.0, 1.0) is None  # indefinite (|corr| > 1)
    assert inverse_sym3(-1.0, 0.0, 0.0, 1.0, 0.0, 1.0) is None
    assert inverse_sym3(1.0, 0.0, 0.0, 1.0, 0.0, math.nan) is None
    assert inverse_sym3(1.0, 0.0, 0.0, 1.0, 0.0, math.inf) is None


def test_repair_guard_flags_a_cholesky_passing_but_collapsed_covariance() -> None:
    """Cholesky accepts a covariance whose correlation matrix has a 1e-14 eigenvalue (rounding
    then decides its sign); the pivot test flags it, and a healthy one not."""
    rng = np.random.default_rng(15)
    P = _random_cov(rng, SIGMAS)
    assert not _needs_repair(P)
    d = np.sqrt(np.diag(P))
    C = P / np.outer(d, d)
    v = rng.normal(size=STATE_DIM)
    Cv = C @ v
    C_collapsed = C - (1 - 1e-14) * np.outer(Cv, Cv) / (v @ Cv)  # variance along v nearly removed
    collapsed = 0.5 * (C_collapsed + C_collapsed.T) * np.outer(d, d)
    assert np.linalg.eigvalsh(C_collapsed).min() < 1e-12
    np.linalg.cholesky(collapsed)  # Cholesky accepts it (raises otherwise)
    assert _needs_repair(collapsed)
