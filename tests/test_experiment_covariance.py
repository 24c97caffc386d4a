"""``fbnav experiment covariance`` and ``vision.localize.consistency``: noise scaling, the
consistency statistics, the correlated-error correction, its fit, the wrapper, one tiny run."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from fusion.config import FbnavConfig
from fusion.errors import InputError
from fusion.localizer import LocalizerPrior
from fusion.types import CameraFrame, NoFix, NoFixReason, VisionFix
from logs.experiments._common import with_noise_scale
from logs.experiments.covariance import CovRecord, report, run_case, summarise
from logs.sim.scenario import ScenarioSpec
from logs.sim.simulate import plan_simulation
from vision.localize.consistency import (
    ConsistencyModel,
    ConsistentLocalizer,
    FitSample,
    effective_fraction,
    fit_model,
    scaled_covariance,
)

SPEC = ScenarioSpec(name="tiny", map="builtin:procedural", pattern="racetrack", duration_s=8.0,
                    agl_m=100.0, seed=5, appearance="mild", leg_length_m=150.0, spacing_m=80.0)


def _block6(A: np.ndarray, sig: tuple[float, float, float]) -> np.ndarray:
    """A 6×6 solve covariance whose pixel information is block-diagonal (no attitude coupling)."""
    info = np.zeros((6, 6))
    info[:3, :3] = np.linalg.inv(A)
    info[3:, 3:] = np.eye(3) * 50.0 + np.diag(1.0 / np.square(sig))
    return np.linalg.inv(info)


def test_noise_scale_multiplies_the_simulated_attitude_and_height_errors() -> None:
    plan = plan_simulation(SPEC)
    p15, p0 = with_noise_scale(plan, 1.5), with_noise_scale(plan, 0.0)
    assert p15.trajectory is plan.trajectory and p15.spec.attitude_noise_deg == pytest.approx(0.75)

    def errors(p: object) -> tuple[np.ndarray, np.ndarray]:
        att = p.sensors.attitude  # type: ignore[attr-defined]
        t = np.array([a.t_s for a in att])
        truth = p.trajectory.at(t)  # type: ignore[attr-defined]
        roll = np.array([a.roll_rad for a in att]) - truth.roll_rad
        air = p.sensors.air  # type: ignore[attr-defined]
        ta = np.array([a.t_s for a in air])
        h = np.array([a.alt_amsl_m for a in air]) - p.trajectory.at(ta).alt_amsl_m  # type: ignore[attr-defined]
        return roll, h

    r1, h1 = errors(plan)
    r15, h15 = errors(p15)
    r0, h0 = errors(p0)
    assert np.sqrt(np.mean(r15**2)) / np.sqrt(np.mean(r1**2)) == pytest.approx(1.5, rel=0.01)
    assert np.sqrt(np.mean(h15**2)) / np.sqrt(np.mean(h1**2)) == pytest.approx(1.5, rel=0.02)
    assert np.abs(r0).max() < 1e-6 and np.abs(h0).max() < 0.01  # the oracle (float32 / mm)
    with pytest.raises(InputError, match="noise scale"):
        with_noise_scale(plan, -1.0)


def _record(err: np.ndarray, cov: np.ndarray, eligible: bool = True, fixed: bool = True) -> CovRecord:
    return CovRecord(0, 1.0, 0, 0.0, eligible, fixed, "fix" if fixed else "too_few_inliers",
                     float(err[0]), float(err[1]), float(err[2]),
                     tuple(float(v) for v in cov.ravel()) if fixed else ())


def test_summary_coverage_and_nees_of_consistent_and_overconfident_fixes() -> None:
    rng = np.random.default_rng(11)
    n = 4000
    P = np.array([[0.5, 0.2, 0.0], [0.2, 0.3, 0.0], [0.0, 0.0, 1e-4]])
    errs = rng.multivariate_normal(np.zeros(3), P, n)
    recs = [_record(e, P) for e in errs]
    s = summarise(recs)
    for got, p in zip(s.coverage, (0.5, 0.95, 0.99), strict=True):
        assert abs(got - p) < 4 * math.sqrt(p * (1 - p) / n)  # 4 binomial sigmas
    for v in (s.nees_n, s.nees_e, s.nees_yaw):
        assert v == pytest.approx(1.0, abs=4 * math.sqrt(2 / n))
    half = summarise(recs, [P / 2.0] * n)  # claiming half the variance: NEES 2, coverage drops
    assert half.nees_n == pytest.approx(2.0, abs=0.15) and half.coverage[1] < 0.85


def test_fix_rate_denominator_comes_from_truth() -> None:
    P = np.eye(3) * 0.1
    z = np.zeros(3)
    recs = [_record(z, P), _record(z, P), _record(z, P, fixed=False),
            _record(z, P, eligible=False), _record(z, P, eligible=False, fixed=False)]
    s = summarise(recs)
    assert s.eligible == 3 and s.fix_rate == pytest.approx(2 / 3) and s.fixes == 3


def test_effective_fraction_equals_the_brute_force_pair_sum() -> None:
    rng = np.random.default_rng(4)
    g = np.concatenate([rng.uniform(0.0, 40.0, (150, 2)), rng.normal(20.0, 0.5, (30, 2))])
    L = 1.5
    d2 = np.sum((g[:, None, :] - g[None, :, :]) ** 2, axis=2)
    rho = np.where(d2 <= (5.0 * L) ** 2, np.exp(-0.5 * d2 / L**2), 0.0)  # the cutoff at 5 L
    assert effective_fraction(g, L) == pytest.approx(len(g) ** 2 / rho.sum() / len(g), rel=1e-12)
    with pytest.raises(InputError, match="NaN"):
        effective_fraction(np.array([[0.0, 0.0], [np.nan, 1.0]]), L)


def test_effective_fraction_of_clustered_and_spread_points() -> None:
    rng = np.random.default_rng(2)
    clustered = rng.normal(0.0, 0.01, (40, 2))  # one spot: 40 points are one measurement
    spread = np.stack(np.meshgrid(np.arange(8) * 50.0, np.arange(5) * 50.0), -1).reshape(-1, 2)
    assert effective_fraction(clustered, 3.0) == pytest.approx(1 / 40, rel=1e-3)
    assert effective_fraction(spread, 3.0) == pytest.approx(1.0, abs=1e-6)
    assert effective_fraction(clustered, 0.0) == 1.0
    with pytest.raises(InputError):
        effective_fraction(spread, -1.0)


def test_scaled_covariance_scales_only_the_image_information() -> None:
    A = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 1e-5]])
    sig = (0.01, 0.01, 2.0)
    C = _block6(A, sig)
    assert scaled_covariance(1.0, C, sig) == pytest.approx(A, rel=1e-9)
    assert scaled_covariance(3.0, C, sig) == pytest.approx(3.0 * A, rel=1e-9)
    # 3×3 solve: the attitude inflation is kept, the pixel part is scaled
    infl = np.diag([0.5, 0.5, 0.0])
    out = scaled_covariance(3.0, A, None, pixel_covariance=A, fix_covariance=A + infl)
    assert out == pytest.approx(3.0 * A + infl, rel=1e-9)


def test_fit_recovers_an_inflation_factor_from_synthetic_errors() -> None:
    rng = np.random.default_rng(7)
    sig = (0.01, 0.01, 2.0)
    spread = np.stack(np.meshgrid(np.arange(6) * 40.0, np.arange(4) * 40.0), -1).reshape(-1, 2)
    samples = []
    for _ in range(300):
        s1, s2 = rng.uniform(0.1, 0.5, 2)
        A = np.diag([s1**2, s2**2, 1e-5])
        e = rng.multivariate_normal(np.zeros(2), 2.0 * A[:2, :2])
        samples.append(FitSample((float(e[0]), float(e[1])), _block6(A, sig), spread, sig))
    grid = tuple(float(a) for a in np.geomspace(1.0, 4.0, 13))  # steps of 12 %
    m = fit_model(samples, correlation_grid_m=(0.0, 3.0), alpha_grid=grid)
    # 300 2-D samples: the ML alpha is within ~7 % (3 sigma) of 2, plus half a grid step
    assert m.alpha == pytest.approx(2.0, rel=0.15)
    with pytest.raises(InputError, match="too few"):
        fit_model(samples[:3])


class _FakeRobust:
    """A localiser stub that keeps a registration in ``last`` like the robust matcher."""

    name = "robust"

    def __init__(self, cov_full: np.ndarray, ground: np.ndarray, fail: bool = False) -> None:
        self.cov_full, self.ground, self.fail = cov_full, ground, fail
        self.last: object | None = None

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        if self.fail:
            return NoFix(frame.t_s, NoFixReason.TOO_FEW_INLIERS)
        sol = SimpleNamespace(north_m=1.0, east_m=2.0, attitude_solved=True,
                              covariance_full=self.cov_full, covariance=self.cov_full[:3, :3])
        self.last = SimpleNamespace(solution=sol, ground_ne_m=self.ground,
                                    inliers=np.ones(len(self.ground), bool))
        return VisionFix(frame.t_s, 1.0, 2.0, self.cov_full[:3, :3], 0.1)


def test_consistent_localizer_wraps_fixes_and_passes_no_fixes_through() -> None:
    sig = (math.radians(0.7), math.radians(0.7), 2.0)
    A = np.diag([0.04, 0.09, 1e-5])
    C = _block6(A, sig)
    ground = np.array([[0.0, 0.0], [0.1, 0.0], [100.0, 0.0], [100.1, 0.0]])  # two tight pairs
    prior = LocalizerPrior(0.0, 0.0, 0.0, np.eye(2), 0.0, 0.0, 0.0, 100.0, *sig[:2], 0.05, sig[2])
    frame = CameraFrame(0.0, np.zeros((4, 4), np.uint8))
    model = ConsistencyModel(correlation_m=2.0, alpha=1.5)
    fix = ConsistentLocalizer(_FakeRobust(C, ground), model).locate(frame, prior)
    assert isinstance(fix, VisionFix) and (fix.north_m, fix.east_m, fix.yaw_rad) == (1.0, 2.0, 0.1)
    # two independent pairs: N_eff/N = 1/2, times alpha 1.5 -> 3x the variance
    assert fix.covariance == pytest.approx(3.0 * A, rel=1e-3)
    nf = ConsistentLocalizer(_FakeRobust(C, ground, fail=True), model).locate(frame, prior)
    assert isinstance(nf, NoFix)


def test_run_case_end_to_end_gives_scored_fixes_and_a_report() -> None:
    cfg = FbnavConfig()
    recs = run_case(SPEC, 5, (1.0,), cfg, every=15, max_frames=2)
    assert len(recs) == 2 and all(r.fixed for r in recs)
    r = recs[0]
    assert len(r.cov_full) == 36 and len(r.ground_ne) >= 2 * r.inliers > 0
    assert math.hypot(r.err_n_m, r.err_e_m) < 2.0
    model = ConsistencyModel(2.0, 1.0)
    s = r.fit_sample()
    cov = model.covariance(s.covariance_full, s.ground_ne_m, s.attitude_sigmas)
    assert np.all(np.linalg.eigvalsh(cov - r.cov3) >= -1e-12)  # correction never shrinks
    text = report(recs, [5], model)
    assert "| tune | 5 | 1x | 2 |" in text
    assert dataclasses.asdict(r)["seed"] == 5
