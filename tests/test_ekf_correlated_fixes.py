"""Correlated vision-fix errors: the documented coth(Δt / 2τ) inflation keeps the fused covariance
honest where fusing the fixes as independent makes it overconfident."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.config import override
from fusion.ekf import Ekf, ProcessInputs, ProcessNoise, initial_covariance
from fusion.errors import InputError
from fusion.models import correlated_inflation, vision_fix_measurement
from fusion.types import VisionFix

TAU_S, SIGMA_M, DT_S, N_FIXES = 1.0, 1.0, 0.2, 25


def _final_error_and_variance(inflate: bool, rng: np.random.Generator) -> tuple[float, float]:
    """A hovering filter (zero airspeed, no process noise) fusing N fixes whose north error is a
    first-order Gauss–Markov process (τ = 1 s, σ = 1 m) sampled every 0.2 s."""
    noise = ProcessNoise(0.0, 0.0, 0.0, 0.0, 0.0)
    f = Ekf(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), initial_covariance(30.0, 0.0, 0.0, 0.0), noise, 50.0)
    phi = math.exp(-DT_S / TAU_S)
    e = SIGMA_M * rng.standard_normal()
    u = ProcessInputs(0.0, 0.0, 0.0)
    cov = np.eye(2) * SIGMA_M**2
    for k in range(N_FIXES):
        if k:
            f.predict(u, DT_S)
            e = phi * e + SIGMA_M * math.sqrt(1.0 - phi * phi) * rng.standard_normal()
        k_inf = correlated_inflation(DT_S if k else math.inf, TAU_S) if inflate else 1.0
        fix = VisionFix(k * DT_S, e, 0.0, cov)
        diag = f.update(vision_fix_measurement(fix, 0.0, 0.0, k_inf), u)
        assert diag.fused
    return float(f.state[0]), float(f.covariance[0, 0])


def _theory_ratio(inflate: bool) -> float:
    """Actual / claimed variance of the final estimate, exactly: the filter (huge prior, no process
    noise) is the weighted mean with weights 1/R_k, whose true variance is wᵀ C w / (Σw)² with the
    Gauss–Markov correlations C_ij = exp(−|i−j| Δt / τ)."""
    k = correlated_inflation(DT_S, TAU_S) if inflate else 1.0
    w = np.r_[1.0, np.full(N_FIXES - 1, 1.0 / k)]  # the first fix has no predecessor: not inflated
    idx = np.arange(N_FIXES)
    C = np.exp(-np.abs(idx[:, None] - idx[None, :]) * DT_S / TAU_S)
    return float(w @ C @ w / w.sum())


@pytest.mark.parametrize("inflate", [False, True])
def test_coth_inflation_makes_the_fused_variance_match_the_actual_error(inflate: bool) -> None:
    # GIVEN 600 seeded runs of 25 correlated fixes 0.2 s apart
    rng = np.random.default_rng(42)
    runs = [_final_error_and_variance(inflate, rng) for _ in range(600)]
    err = np.array([r[0] for r in runs])
    var = np.mean([r[1] for r in runs])
    ratio = float(np.mean(err**2) / var)  # mean NEES of the final estimate (1 if honest)
    theory = _theory_ratio(inflate)
    # THEN the Monte Carlo ratio is the exact one within 4 standard errors (sqrt(2/600) = 5.8 %
    # relative), and that is ~8 (overconfident) fused as independent, ~1.1 inflated
    assert abs(ratio / theory - 1.0) < 4 * math.sqrt(2.0 / 600), (ratio, theory)
    if inflate:
        assert 0.9 < theory < 1.2
    else:
        assert theory > 7.0


def test_inflation_scales_the_whole_fix_covariance_and_refuses_values_below_one() -> None:
    R = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.0], [0.0, 0.0, 1e-4]])
    fix = VisionFix(1.0, 5.0, 6.0, R, yaw_rad=0.2)
    m = vision_fix_measurement(fix, 0.25, 1e-5, 3.0)
    expected = 3.0 * R
    expected[2, 2] += 1e-5
    assert np.allclose(m.R, expected, rtol=1e-15)
    assert np.allclose(vision_fix_measurement(fix, 0.25, 0.0, 0.5).R[:2, :2], 0.5 * R[:2, :2])
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(InputError, match="covariance factor .* must be > 0"):
            vision_fix_measurement(fix, 0.25, 0.0, bad)


def test_navigator_applies_the_configured_fix_correlation_to_consecutive_fixes() -> None:
    from fusion.navigator import Navigator
    from tests.test_navigator import GROUND_M, LTP, FakeLocalizer, fly, matched, racetrack

    flight = racetrack(seed=21, duration_s=30.0, frame_hz=5.0)
    records = {}
    for name, tau in (("independent", 0.0), ("correlated", 0.4)):
        cfg = override(override(matched(), "filter.vision_fix_correlation_s", tau),
                       "filter.adaptive_fix_noise", False)  # the correlation model alone
        nav = Navigator(cfg, LTP, FakeLocalizer(flight.truth, seed=21, sigma_m=2.0), GROUND_M)
        fly(nav, flight, gps_until_s=10.0)
        records[name] = [d for d in nav.diagnostics() if d.source == "vision"]
    a, b = records["independent"], records["correlated"]
    assert len(a) == len(b) > 50
    # the fixes' N/E variance in the records is scaled by coth(0.2 / 0.8) ≈ 4.08 after the first
    ratios = np.array([rb.observation_variance[0] / ra.observation_variance[0]
                       for ra, rb in zip(a, b, strict=True)])
    assert ratios[0] == pytest.approx(1.0)
    assert np.allclose(ratios[1:], 1.0 / math.tanh(0.25), rtol=1e-9)
