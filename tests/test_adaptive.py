"""The adaptive scale of the vision fixes' covariance (fusion/adaptive.py): the covariance-matching
estimate on synthetic innovations, and the navigator with an honest and an overconfident localiser.

Tolerances: the window's estimate of ``k`` from ``n`` fixes of 2 axes has a relative standard
deviation of about ``sqrt(2 / (2 n)) * (S / R0k)``; the bounds below are >= 4 of those sigmas.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from fusion.adaptive import FixNoiseScale
from fusion.config import FbnavConfig, override
from fusion.errors import InputError
from fusion.localizer import LocalizerPrior
from fusion.types import CameraFrame, NoFix, UpdateDiagnostics, VisionFix
from tests.test_navigator import FakeLocalizer, fly, make_nav, matched, racetrack


def _record(nu: tuple[float, float], hph: float, r_used: float, fused: bool = True
            ) -> UpdateDiagnostics:
    return UpdateDiagnostics(0.0, "vision", (0.0, 0.0), (r_used, r_used), nu,
                             (hph + r_used, hph + r_used), 0.1, not fused, fused)


@pytest.mark.parametrize("k_true", [1.0, 4.0])
def test_covariance_matching_recovers_the_true_scale(k_true: float) -> None:
    rng = np.random.default_rng(3)
    hph, r0, n = 0.3, 0.5, 400
    est = FixNoiseScale(window=n, max_scale=10.0)
    for _ in range(n):
        nu = rng.normal(0.0, math.sqrt(hph + k_true * r0), 2)
        est.add(_record((float(nu[0]), float(nu[1])), hph, r0), 1.0)
    # relative sigma of the estimate: sqrt(1/n) * (hph + k r0) / (k r0) <= 0.08 here
    assert est.scale == pytest.approx(k_true, rel=4 * math.sqrt(1 / n) * (hph + k_true * r0)
                                      / (k_true * r0))


def test_the_scale_used_is_divided_out_and_rejected_or_early_records_do_not_count() -> None:
    est = FixNoiseScale(window=20, min_fixes=5)
    for _ in range(4):
        est.add(_record((3.0, 3.0), 0.0, 2.0), 2.0)  # nu^2 = 9 = 9 R0 (R0 = R used / 2 = 1)
    assert est.scale == 1.0  # fewer than min_fixes
    est.add(_record((100.0, 100.0), 0.0, 2.0, fused=False), 2.0)
    assert est.scale == 1.0
    est.add(_record((3.0, 3.0), 0.0, 2.0), 2.0)
    assert est.scale == pytest.approx(9.0)
    est.add(_record((0.0, 0.0), 50.0, 1.0), 1.0)  # an innovation far below its prediction
    assert est.scale >= 1.0
    capped = FixNoiseScale(window=5, max_scale=3.0, min_fixes=1)
    capped.add(_record((30.0, 30.0), 0.0, 1.0), 1.0)
    assert capped.scale == 3.0
    for bad in (dict(window=1), dict(max_scale=0.5), dict(window=5, min_fixes=6)):
        with pytest.raises(InputError):
            FixNoiseScale(**bad)  # type: ignore[arg-type]


@dataclass
class Overconfident(FakeLocalizer):
    """Fix errors of ``sigma_m`` but a covariance claiming ``sigma_m / factor``."""

    factor: float = 3.0

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        out = super().locate(frame, prior)
        if isinstance(out, VisionFix):
            return VisionFix(out.t_s, out.north_m, out.east_m, out.covariance / self.factor**2,
                             out.yaw_rad, out.quality)
        return out


def _denied_nees(run, t0: float) -> float:  # type: ignore[no-untyped-def]
    m = run.t > t0
    return float(np.mean([e @ np.linalg.solve(c, e) for e, c in zip(run.err[m], run.cov[m],
                                                                      strict=True)]))


def test_navigator_inflates_an_overconfident_localiser_and_leaves_an_honest_one() -> None:
    flight = racetrack(seed=5, duration_s=120.0, frame_hz=5.0)
    nees = {}
    for name, loc_cls, adaptive in (("honest", FakeLocalizer, True),
                                    ("overconfident", Overconfident, False),
                                    ("overconfident+adaptive", Overconfident, True)):
        cfg = override(matched(), "filter.adaptive_fix_noise", adaptive)
        nav = make_nav(loc_cls(flight.truth, seed=5, sigma_m=3.0), cfg)
        nees[name] = _denied_nees(fly(nav, flight, gps_until_s=20.0), 40.0)
    # 2-D NEES has mean 2 when honest; the per-sample values are strongly correlated in time
    # (about one independent value per fix interval and filter memory), so the bands are wide
    assert 1.0 < nees["honest"] < 3.0, nees
    assert nees["overconfident"] > 6.0, nees  # fixes 9x overconfident in variance
    assert 1.0 < nees["overconfident+adaptive"] < 3.5, nees


def test_a_min_scale_below_1_lets_the_scale_shrink_conservative_fixes_down_to_it() -> None:
    est = FixNoiseScale(window=20, min_fixes=5, min_scale=0.25)
    for _ in range(10):  # nu^2 - HPH^T = 0.5 R0 on both axes
        est.add(_record((1.0, 1.0), 0.5, 1.0), 1.0)
    assert est.scale == pytest.approx(0.5)
    for _ in range(20):  # innovations far below their prediction: down to the floor, not below
        est.add(_record((0.0, 0.0), 0.5, 0.5), 0.5)
    assert est.scale == 0.25
    assert FixNoiseScale(window=20, min_fixes=5).scale == 1.0  # default: inflate only
    for bad in (0.0, -0.5, 1.5, math.nan):
        with pytest.raises(InputError, match="min scale"):
            FixNoiseScale(min_scale=bad)


def test_the_adaptive_scale_compares_innovations_with_the_fix_covariance_not_its_correlation_inflation(
        ) -> None:
    """Fixes 2x overconfident in variance, 5 Hz, fix correlation time 0.4 s (inflation
    coth(0.25) = 4.08): the scale must find 2, not 2 / 4.08 (clipped to 1)."""
    from fusion.models import correlated_inflation
    from fusion.vision_noise import VisionNoise

    cfg = override(override(FbnavConfig(), "filter.vision_fix_correlation_s", 0.4),
                   "filter.adaptive_fix_noise", True)
    noise = VisionNoise(cfg)
    R_fix, hph = 0.5, 0.2
    coth = correlated_inflation(0.2, 0.4)
    factor = 1.0
    for i in range(40):
        fix = VisionFix(10.0 + 0.2 * i, 0.0, 0.0, np.diag([R_fix, R_fix, 1e-4]), 0.0)
        model, factor = noise.fix(fix, 0.0, fix.t_s)
        r_used = float(model.R[0, 0])
        nu = math.sqrt(2.0 * R_fix + hph)  # the innovation a 2x-overconfident fix gives
        noise.fused(UpdateDiagnostics(fix.t_s, "vision", (0.0, 0.0), (r_used, r_used), (nu, nu),
                                      (hph + r_used, hph + r_used), 0.1, False, True), factor)
    assert factor == pytest.approx(coth * 2.0, rel=1e-9)
