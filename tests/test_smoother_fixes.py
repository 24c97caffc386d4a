"""How the smoother treats vision fixes, as the EKF navigator does: the correlated-fix inflation
``coth(Δt / 2τ_v)`` (``filter.vision_fix_correlation_s``), the adaptive fix-noise scale
(``filter.adaptive_fix_noise``) and the 3σ gate of retry fixes (``filter.retry_gate_sigma``).
docs/fusion.md, *The smoother: how it treats vision fixes*."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from scipy import stats

from fusion.config import FbnavConfig, override
from fusion.localizer import LocalizerPrior
from fusion.models import SOURCE_VISION, correlated_inflation, vision_fix_measurement
from fusion.smoother import FixedLagSmootherNavigator, _Measurement
from fusion.types import CameraFrame, FixQuality, NoFix, UpdateDiagnostics, VisionFix
from tests.test_adaptive import Overconfident
from tests.test_navigator import GROUND_M, LTP, FakeLocalizer, Run, fly, matched, racetrack


def _cfg(tau_v: float, adaptive: bool = False, base: FbnavConfig | None = None) -> FbnavConfig:
    cfg = override(base or matched(), "filter.vision_fix_correlation_s", tau_v)
    return override(cfg, "filter.adaptive_fix_noise", adaptive)


def _smoother(cfg: FbnavConfig, loc: FakeLocalizer | None = None) -> FixedLagSmootherNavigator:
    return FixedLagSmootherNavigator(cfg, LTP, GROUND_M, loc)


def _vision(nav: FixedLagSmootherNavigator) -> list[UpdateDiagnostics]:
    return [d for d in nav.diagnostics() if d.source == SOURCE_VISION]


# --------------------------------------------------------------------------------------------------
# Correlated-fix inflation
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tau_v", [0.0, 0.4, 1.0])
def test_each_fix_covariance_is_inflated_by_coth_of_the_interval_to_the_previous_fix(tau_v: float) -> None:
    """Fixes every 0.2 s, then one after a 5 s gap: the factor's covariance (the record's
    observation variance) is the fix's own times coth(Δt / 2τ_v); the first fix and τ_v = 0 get
    exactly the fix's covariance."""
    flight = racetrack(seed=11, duration_s=30.0, frame_hz=5.0)
    loc = FakeLocalizer(flight.truth, seed=11, sigma_m=3.0, outages=((20.0, 25.0),))
    nav = _smoother(_cfg(tau_v), loc)
    fly(nav, flight, gps_until_s=10.0)
    records = _vision(nav)
    assert len(records) > 100 and all(d.fused for d in records)
    times = [d.t_s for d in records]
    for k, d in enumerate(records):
        factor = 1.0 if tau_v == 0.0 or k == 0 else correlated_inflation(times[k] - times[k - 1], tau_v)
        assert d.observation_variance == (9.0 * factor, 9.0 * factor), (k, d.t_s)
    if tau_v > 0.0:
        after_gap = next(k for k, t in enumerate(times) if t >= 25.0)
        assert records[after_gap].observation_variance[0] < 9.0 * 1.02  # coth(5 s / 2τ_v) ≤ 1.014
        assert records[after_gap + 1].observation_variance[0] > 9.0 * 2.0  # 0.2 s apart again


class _PreChangeSmoother(FixedLagSmootherNavigator):
    """The smoother's vision path before fixes were inflated, scaled and retry-gated: every fix
    in with its own covariance and ``filter.gate_sigma``."""

    _last_vision_yaw_s = -math.inf

    def _add_vision(self, fix: VisionFix) -> UpdateDiagnostics:
        att = self._inputs.attitude_at(fix.t_s)
        assert att is not None
        yaw_var = 0.0
        if fix.yaw_rad is not None:
            inflation = correlated_inflation(fix.t_s - self._last_vision_yaw_s, self._tau_s)
            yaw_var = inflation * math.radians(self.config.sensors.yaw_sigma_deg) ** 2
            self._last_vision_yaw_s = fix.t_s
        model = vision_fix_measurement(fix, att.yaw_rad, yaw_var)
        yaw = att.yaw_rad if fix.yaw_rad is not None else None
        diag = self._measure(_Measurement(fix.t_s, SOURCE_VISION, model.z, model.R, yaw))
        self._incorporate(fix.t_s)
        return diag


def test_tau_zero_without_the_scale_is_bit_identical_to_the_independent_fix_smoother() -> None:
    flight = racetrack(seed=12, duration_s=40.0, frame_hz=5.0)
    cfg = _cfg(0.0)
    runs = []
    for cls in (FixedLagSmootherNavigator, _PreChangeSmoother):
        loc = FakeLocalizer(flight.truth, seed=12, sigma_m=3.0, yaw_sigma_rad=math.radians(2.0))
        runs.append(fly(cls(cfg, LTP, GROUND_M, loc), flight, gps_until_s=10.0))
    new, old = runs
    assert new.t.size > 300
    np.testing.assert_array_equal(new.x, old.x)
    np.testing.assert_array_equal(new.P, old.P)


@dataclass
class _CorrelatedLocalizer(FakeLocalizer):
    """Fix errors a first-order Gauss–Markov process of correlation time ``tau_s`` (σ per axis
    ``sigma_m``, the declared covariance's), as consecutive overlapping frames give."""

    tau_s: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._err = self.sigma_m * self.rng.standard_normal(2)
        self._t: float | None = None

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        self.priors.append(prior)
        t = frame.t_s
        if self._t is not None:
            phi = math.exp(-(t - self._t) / self.tau_s)
            step = self.sigma_m * math.sqrt(1 - phi * phi)
            self._err = phi * self._err + step * self.rng.standard_normal(2)
        self._t = t
        n, e, _ = self.truth.at(t)
        return VisionFix(t, n + self._err[0], e + self._err[1], np.eye(2) * self.sigma_m**2)


def _checkpoint_nees(run: Run, times: np.ndarray) -> np.ndarray:
    idx = np.searchsorted(run.t, times)
    e, C = run.err[idx], run.cov[idx]
    return np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])


def test_inflation_makes_a_gps_denied_run_on_correlated_fixes_consistent() -> None:
    """5 Hz fixes whose errors are Gauss–Markov with τ = 1 s (σ 3 m), no GPS after 10 s, six
    seeded flights. The NEES at checkpoints 10 s apart (10 τ: treated as independent) summed is
    χ² with 2K dof. With τ_v = 1 s it lies inside the two-sided 99 % band; fused as independent
    (τ_v = 0) the smoother is overconfident, the sum far above the band. Measured: see the
    assertion messages."""
    checkpoints = np.arange(20.0, 60.0, 10.0)
    sums = {}
    for tau_v in (0.0, 1.0):
        nees = []
        for seed in range(21, 27):
            flight = racetrack(seed=seed, duration_s=61.0, frame_hz=5.0)
            loc = _CorrelatedLocalizer(flight.truth, seed=seed, sigma_m=3.0, tau_s=1.0)
            nees.append(_checkpoint_nees(fly(_smoother(_cfg(tau_v), loc), flight, gps_until_s=10.0),
                                         checkpoints))
        sums[tau_v] = float(np.concatenate(nees).sum())
    dof = 2 * 6 * checkpoints.size
    lo, hi = stats.chi2.ppf([0.005, 0.995], dof)
    assert lo <= sums[1.0] <= hi, (sums, lo, hi)
    assert sums[0.0] > 1.5 * hi, (sums, lo, hi)


# --------------------------------------------------------------------------------------------------
# Adaptive fix-noise scale
# --------------------------------------------------------------------------------------------------


def _denied_nees(run: Run, t0: float) -> float:
    m = run.t > t0
    return float(np.mean([e @ np.linalg.solve(c, e) for e, c in zip(run.err[m], run.cov[m], strict=True)]))


def test_the_adaptive_scale_inflates_an_overconfident_localiser_and_leaves_an_honest_one() -> None:
    """As the EKF's test (tests/test_adaptive.py): fixes 3× worse than their covariance (9× in
    variance) make the smoother overconfident without the scale, honest with it; honest fixes
    stay honest with it on. 2-D NEES has mean 2 when honest (correlated in time: wide bands)."""
    flight = racetrack(seed=5, duration_s=120.0, frame_hz=5.0)
    nees = {}
    for name, loc_cls, adaptive in (("honest", FakeLocalizer, True),
                                    ("overconfident", Overconfident, False),
                                    ("overconfident+adaptive", Overconfident, True)):
        nav = _smoother(_cfg(0.0, adaptive), loc_cls(flight.truth, seed=5, sigma_m=3.0))
        nees[name] = _denied_nees(fly(nav, flight, gps_until_s=20.0), 40.0)
    assert 1.0 < nees["honest"] < 3.0, nees
    assert nees["overconfident"] > 4.0, nees  # (the Huber kernel tempers it: measured 5.9)
    assert 1.0 < nees["overconfident+adaptive"] < 3.5, nees


# --------------------------------------------------------------------------------------------------
# The retry gate
# --------------------------------------------------------------------------------------------------


@dataclass
class _OffsetFixes(FakeLocalizer):
    """Frames in ``offsets`` get a fix offset north by that many metres with ``attempt``."""

    offset_frames: tuple[int, ...] = ()
    offset_m: float = 0.0
    attempt: str = "first"

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        out = super().locate(frame, prior)
        if isinstance(out, VisionFix) and frame.frame_index in self.offset_frames:
            return replace(out, north_m=out.north_m + self.offset_m, quality=FixQuality(attempt=self.attempt))
        return out


def test_a_retry_fix_beyond_3_sigma_is_rejected_and_recorded() -> None:
    """A fix 4σ north of the prediction (σ of its innovation): as a first attempt it passes the
    5σ gate, as a retry the 3σ gate rejects it and records it; each record's test ratio is
    relative to its own gate (same flight and noise draws: ratio × gate² equal)."""
    flight = racetrack(seed=13, duration_s=40.0)
    frame = 30  # t = 30 s, no GPS after 20 s
    t_frame = flight.frames[frame].t_s
    # the innovation at that frame from a clean run (same seed: the same noise draws)
    clean = _smoother(_cfg(0.0), FakeLocalizer(flight.truth, seed=13, sigma_m=3.0))
    fly(clean, flight, gps_until_s=20.0)
    ref = next(d for d in _vision(clean) if d.t_s == t_frame)
    offset = 4.0 * math.sqrt(ref.innovation_variance[0]) - ref.innovation[0]
    out = {}
    for attempt in ("first", "retry (ratio 0.9)"):
        loc = _OffsetFixes(flight.truth, seed=13, sigma_m=3.0, offset_frames=(frame,),
                           offset_m=offset, attempt=attempt)
        nav = _smoother(_cfg(0.0), loc)
        fly(nav, flight, gps_until_s=20.0)
        out[attempt] = next(d for d in _vision(nav) if d.t_s == t_frame)
    first, retry = out["first"], out["retry (ratio 0.9)"]
    for d in (first, retry):
        assert d.innovation_variance == ref.innovation_variance
        assert d.innovation[0] == pytest.approx(4.0 * math.sqrt(ref.innovation_variance[0]), abs=1e-9)
    assert retry.test_ratio * 9.0 == pytest.approx(first.test_ratio * 25.0, rel=1e-12)
    assert 9.0 < first.test_ratio * 25.0 < 25.0, first  # between 3 and 5 sigma (Mahalanobis)
    assert first.fused and not first.rejected and first.test_ratio < 1.0
    assert retry.rejected and not retry.fused and retry.test_ratio > 1.0


def test_a_retry_gate_of_zero_falls_back_to_the_main_gate() -> None:
    flight = racetrack(seed=13, duration_s=40.0)
    cfg = override(_cfg(0.0), "filter.retry_gate_sigma", 0.0)
    loc = _OffsetFixes(flight.truth, seed=13, sigma_m=3.0, offset_frames=tuple(range(25, 40)),
                       attempt="retry (coarser view)")
    nav = _smoother(cfg, loc)
    fly(nav, flight, gps_until_s=20.0)
    assert all(d.fused for d in _vision(nav))
