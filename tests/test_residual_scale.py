"""The vision fixes' residual scale: ``ConsistencyModel.residual_scale``, its quantile fit, the
wrapper applying it, and ``fbnav experiment residual-scale``'s scoring (synthetic fixes)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from fusion.errors import InputError
from fusion.localizer import LocalizerPrior
from fusion.types import CameraFrame, VisionFix
from logs.experiments.residual_scale import (
    LAWS,
    RunFixes,
    compare_laws,
    coverage,
    records,
    refit_on_tuning,
)
from vision.localize.consistency import (
    DEFAULT_MODEL,
    RESIDUAL_SCALE_LIMITS,
    ConsistencyModel,
    ConsistentLocalizer,
    fit_residual_scale,
    residual_correlation,
)


def _power_law_fixes(seed: int, n: int, reference_px: float, exponent: float,
                     gain: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2-D NEES of fixes whose true covariance is ``(rms / reference) ** exponent * exp(gain c)``
    times the claimed one (identity), RMS log-uniform over 1–8 px, residual correlation ``c``
    uniform over [-0.2, 1] (clipped to [0, 1] in the law, as the model clips it)."""
    rng = np.random.default_rng(seed)
    rms = np.exp(rng.uniform(0.0, math.log(8.0), n))
    c = rng.uniform(-0.2, 1.0, n)
    f = (rms / reference_px) ** exponent * np.exp(gain * np.clip(c, 0.0, 1.0))
    e = rng.standard_normal((n, 2)) * np.sqrt(f)[:, None]
    return np.sum(e * e, axis=1), rms, c


def test_residual_scale_is_a_clipped_power_law_and_off_at_zero_reference() -> None:
    m = ConsistencyModel(1.5, 0.8, rms_reference_px=3.0, rms_exponent=1.0)
    assert m.residual_scale(6.0) == pytest.approx(2.0)
    assert m.residual_scale(1.5) == pytest.approx(0.5)
    assert m.residual_scale(0.01) == RESIDUAL_SCALE_LIMITS[0]
    assert m.residual_scale(1e4) == RESIDUAL_SCALE_LIMITS[1]
    assert m.residual_scale(math.nan) == 1.0 and m.residual_scale(0.0) == 1.0
    assert ConsistencyModel(1.5, 0.8).residual_scale(6.0) == 1.0  # reference 0: off
    with pytest.raises(InputError, match="rms_reference_px"):
        ConsistencyModel(1.5, 0.8, rms_reference_px=-1.0)
    with pytest.raises(InputError, match="rms_exponent"):
        ConsistencyModel(1.5, 0.8, rms_reference_px=3.0, rms_exponent=math.inf)


def test_fit_recovers_the_power_law_of_synthetic_fixes() -> None:
    nees, rms, _ = _power_law_fixes(3, 1500, 3.0, 1.2)
    ref, p, g, q = fit_residual_scale(nees, rms)
    assert g == 0.0 and q == 0.0  # no correlations or inlier counts given: the one-variable law
    # 1500 fixes: over 40 seeds the fit's spread was 0.062 in p and 0.093 px in r (4 sigma here)
    assert p == pytest.approx(1.2, abs=0.25)
    assert ref == pytest.approx(3.0, abs=0.37)
    # and the scaled ellipses hold 95 % within 4 binomial sigmas, for small and large RMS alike
    m = ConsistencyModel(rms_reference_px=ref, rms_exponent=p)
    f = np.array([m.residual_scale(float(r)) for r in rms])
    chi2 = -2.0 * math.log(0.05)
    for sel in (rms < 2.8, rms >= 2.8):
        inside = float(np.mean(nees[sel] / f[sel] <= chi2))
        assert inside == pytest.approx(0.95, abs=4.0 * math.sqrt(0.95 * 0.05 / sel.sum()))
    # without the scale the large-RMS fixes are overconfident
    assert float(np.mean(nees[rms >= 4.0] <= chi2)) < 0.85


def test_fit_refuses_too_few_or_mismatched_fixes() -> None:
    nees, rms, c = _power_law_fixes(4, 100, 3.0, 1.0)
    with pytest.raises(InputError, match="correlations"):
        fit_residual_scale(nees, rms, correlation=c[:-1])
    with pytest.raises(InputError, match="too few"):
        fit_residual_scale(nees[:10], rms[:10])
    with pytest.raises(InputError, match="RMS values"):
        fit_residual_scale(nees, rms[:-1])
    with pytest.raises(InputError, match="coverage"):
        fit_residual_scale(nees, rms, coverage=1.0)
    nees[:80] = np.nan  # NaN fixes are not usable
    with pytest.raises(InputError, match="too few"):
        fit_residual_scale(nees, rms)


def test_fit_recovers_the_correlation_gain_of_synthetic_fixes() -> None:
    nees, rms, c = _power_law_fixes(6, 3000, 3.0, 1.0, gain=1.5)
    ref, p, g, _ = fit_residual_scale(nees, rms, correlation=c)
    # 3000 fixes: over 20 seeds the fit's spread was 0.043 in p, 0.091 in g, 0.13 px in r (5 sigma)
    assert p == pytest.approx(1.0, abs=0.22)
    assert g == pytest.approx(1.5, abs=0.46)
    assert ref == pytest.approx(3.0, abs=0.67)
    m = ConsistencyModel(rms_reference_px=ref, rms_exponent=p, correlation_gain=g)
    f = np.array([m.residual_scale(float(r), float(k)) for r, k in zip(rms, c, strict=True)])
    chi2 = -2.0 * math.log(0.05)
    for sel in (c < 0.3, c >= 0.6):  # the ellipses hold 95 % for uncorrelated and correlated alike
        inside = float(np.mean(nees[sel] / f[sel] <= chi2))
        assert inside == pytest.approx(0.95, abs=4.0 * math.sqrt(0.95 * 0.05 / sel.sum()))
    # the one-variable law cannot: its correlated fixes fall outside more often
    r1, p1, _, _ = fit_residual_scale(nees, rms)
    m1 = ConsistencyModel(rms_reference_px=r1, rms_exponent=p1)
    f1 = np.array([m1.residual_scale(float(r)) for r in rms])
    hi = c >= 0.6
    assert float(np.mean(nees[hi] / f1[hi] <= chi2)) < 0.95 - 4.0 * math.sqrt(
        0.95 * 0.05 / hi.sum())


def test_fit_recovers_the_inlier_exponent_of_synthetic_fixes() -> None:
    """Fixes overconfident with few inliers: true covariance ``(rms / 3) * (100 / min(n, 100)) **
    0.5`` times the claimed one, n log-uniform over 15-600."""
    rng = np.random.default_rng(1008)  # not the fixes' seed: counts independent of the RMS
    nees, rms, _ = _power_law_fixes(8, 3000, 3.0, 1.0)
    n_in = np.exp(rng.uniform(math.log(15.0), math.log(600.0), nees.size)).round()
    nees = nees * (100.0 / np.minimum(n_in, 100.0)) ** 0.5
    ref, p, g, q = fit_residual_scale(nees, rms, inliers=n_in)
    assert g == 0.0
    # 3000 fixes: over 20 seeds the fit's spread was 0.054 in p and 0.052 in q (5 sigma)
    assert p == pytest.approx(1.0, abs=0.28)
    assert q == pytest.approx(0.5, abs=0.27)
    m = ConsistencyModel(rms_reference_px=ref, rms_exponent=p, inlier_exponent=q)
    f = np.array([m.residual_scale(float(r), inliers=int(k)) for r, k in zip(rms, n_in,
                                                                             strict=True)])
    chi2 = -2.0 * math.log(0.05)
    for sel in (n_in < 40, n_in >= 100):  # few inliers and many alike
        inside = float(np.mean(nees[sel] / f[sel] <= chi2))
        assert inside == pytest.approx(0.95, abs=4.0 * math.sqrt(0.95 * 0.05 / sel.sum()))
    with pytest.raises(InputError, match="inlier counts"):
        fit_residual_scale(nees, rms, inliers=n_in[:-1])


def test_residual_scale_uses_the_clipped_correlation_and_assumes_correlated_when_unmeasured(
        ) -> None:
    m = ConsistencyModel(1.5, 0.8, rms_reference_px=3.0, rms_exponent=1.0, correlation_gain=1.0)
    assert m.residual_scale(3.0, 0.0) == pytest.approx(1.0)
    assert m.residual_scale(3.0, 0.5) == pytest.approx(math.exp(0.5))
    assert m.residual_scale(3.0, -0.4) == pytest.approx(1.0)  # negative: independent
    assert m.residual_scale(3.0, 1.7) == pytest.approx(math.e)  # above 1: fully correlated
    assert m.residual_scale(3.0, math.nan) == pytest.approx(math.e)  # not measured: correlated
    with pytest.raises(InputError, match="correlation_gain"):
        ConsistencyModel(1.5, 0.8, correlation_gain=-1.0)
    mi = ConsistencyModel(1.5, 0.8, rms_reference_px=3.0, rms_exponent=1.0, inlier_exponent=0.5)
    assert mi.residual_scale(3.0, inliers=400) == pytest.approx(1.0)  # many: never shrunk
    assert mi.residual_scale(3.0, inliers=25) == pytest.approx(2.0)
    assert mi.residual_scale(3.0, inliers=0) == pytest.approx(1.0)  # count unknown: no term
    with pytest.raises(InputError, match="inlier_exponent"):
        ConsistencyModel(1.5, 0.8, inlier_exponent=-0.1)


def _correlated_residuals(rng: np.random.Generator, n: int, share: float, length_m: float
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Ground points uniform on 60 m x 60 m and residuals: a Gaussian-correlated field
    (variance ``share``, correlation length ``length_m``) plus white noise (``1 - share``)."""
    g = rng.uniform(0.0, 60.0, (n, 2))
    d2 = np.sum((g[:, None, :] - g[None, :, :]) ** 2, axis=-1)
    K = share * np.exp(-d2 / (2.0 * length_m ** 2)) + 1e-9 * np.eye(n)
    L = np.linalg.cholesky(K)
    r = L @ rng.standard_normal((n, 2)) + math.sqrt(1.0 - share) * rng.standard_normal((n, 2))
    return g, r


def test_residual_correlation_measures_the_shared_share_of_the_residual_variance() -> None:
    rng = np.random.default_rng(11)
    for share in (0.0, 0.5):
        est = np.array([residual_correlation(*_correlated_residuals(rng, 600, share, 1.5), 1.5)
                        for _ in range(40)])
        se = float(np.std(est, ddof=1)) / math.sqrt(len(est))
        # unbiased within 4 standard errors of the 40 draws' mean (plus 0.01: over 100 draws its
        # mean was within 0.005 of the share at 0, 0.5 and 0.9; per-draw spread 0.04-0.07)
        assert float(np.mean(est)) == pytest.approx(share, abs=4.0 * se + 0.01)
    g, r = _correlated_residuals(rng, 50, 0.5, 1.5)
    assert math.isnan(residual_correlation(g, r, 0.0))  # L = 0: not measured
    assert math.isnan(residual_correlation(g[:1], r[:1], 1.5))  # one point
    assert math.isnan(residual_correlation(np.array([[0.0, 0.0], [100.0, 0.0]]),
                                           np.ones((2, 2)), 1.5))  # no close pair
    assert math.isnan(residual_correlation(g, np.zeros_like(r), 1.5))  # zero residuals
    with pytest.raises(InputError, match="residuals"):
        residual_correlation(g, r[:-1], 1.5)


class _Robust:
    """Keeps a registration in ``last`` like the robust matcher (attitude held: 3×3 solve)."""

    name = "robust"

    def __init__(self, rms_px: float) -> None:
        self.rms_px = rms_px
        self.last: object | None = None

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix:
        cov = np.diag([0.04, 0.09, 1e-5])
        sol = SimpleNamespace(north_m=1.0, east_m=2.0, attitude_solved=False,
                              covariance_full=cov, covariance=cov, rms_px=self.rms_px)
        self.last = SimpleNamespace(solution=sol, ground_ne_m=np.array([[0.0, 0.0], [50.0, 0.0]]),
                                    inliers=np.ones(2, bool))
        return VisionFix(frame.t_s, 1.0, 2.0, cov, 0.1)


def test_consistent_localizer_multiplies_the_fix_covariance_by_the_residual_scale() -> None:
    prior = LocalizerPrior(0.0, 0.0, 0.0, np.eye(2), 0.0, 0.0, 0.0, 100.0, 0.01, 0.01, 0.05, 2.0)
    frame = CameraFrame(0.0, np.zeros((4, 4), np.uint8))
    base = ConsistencyModel(correlation_m=0.0, alpha=1.0)  # no correlated-feature inflation
    scaled = ConsistencyModel(0.0, 1.0, rms_reference_px=2.0, rms_exponent=1.0)
    plain = ConsistentLocalizer(_Robust(6.0), base).locate(frame, prior)
    fix = ConsistentLocalizer(_Robust(6.0), scaled).locate(frame, prior)
    assert isinstance(plain, VisionFix) and isinstance(fix, VisionFix)
    assert fix.covariance == pytest.approx(3.0 * plain.covariance, rel=1e-12)
    assert (fix.north_m, fix.east_m, fix.yaw_rad) == (plain.north_m, plain.east_m, plain.yaw_rad)


def test_experiment_scores_raw_committed_and_refitted_coverage() -> None:
    nees, rms, c = _power_law_fixes(5, 1200, DEFAULT_MODEL.rms_reference_px,
                                    DEFAULT_MODEL.rms_exponent, DEFAULT_MODEL.correlation_gain)
    n_in = np.exp(np.random.default_rng(6).uniform(math.log(15.0), math.log(600.0), 1200)).round()
    nees = nees * (100.0 / np.minimum(n_in, 100.0)) ** DEFAULT_MODEL.inlier_exponent  # the law's
    runs = [RunFixes("alfa_turku_hard", 101, "alfa_turku", nees[:600], rms[:600], c[:600],
                     n_in[:600]),
            RunFixes("alfa_turku_hard", 303, "alfa_turku", nees[600:], rms[600:], c[600:],
                     n_in[600:])]
    refit = refit_on_tuning(runs)
    assert refit is not None
    recs = records(runs, refit)
    assert [r.role for r in recs] == ["tuning", "unseen"]
    tol = 4.0 * math.sqrt(0.95 * 0.05 / 600)
    for r in recs:
        assert r.fixes == 600
        assert r.coverage_committed == pytest.approx(0.95, abs=tol)
        assert r.coverage_refit == pytest.approx(0.95, abs=tol)
        assert r.coverage_raw is not None and r.coverage_raw < r.coverage_committed
    assert coverage(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), None) is None
    assert refit_on_tuning(runs[1:]) is None  # no tuning seed: nothing is refitted
    laws = compare_laws(runs).splitlines()
    assert len(laws) == 2 + len(LAWS) and all(f"| {name} |" in "\n".join(laws) for name in LAWS)
    assert compare_laws(runs[1:]) == ""


def test_pair_statistics_gives_n_eff_of_all_inliers_and_the_correlation_of_the_used_ones() -> None:
    from vision.localize.consistency import effective_fraction, pair_statistics

    rng = np.random.default_rng(21)
    g, r = _correlated_residuals(rng, 300, 0.5, 1.5)
    used = rng.uniform(size=300) > 0.2
    r_bad = r.copy()
    r_bad[~used] = 1e6  # an unused point's residual must not count
    fraction, c = pair_statistics(g, r_bad, used, 1.5)
    assert fraction == effective_fraction(g, 1.5)
    assert c == residual_correlation(g[used], r[used], 1.5)
    with pytest.raises(InputError, match="used flags"):
        pair_statistics(g, r, used[:-1], 1.5)
