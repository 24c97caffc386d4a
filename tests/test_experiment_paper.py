"""``fbnav experiment paper``: window choice, the open/closed-loop stepping, the docs block, and one
small end-to-end run on the procedural map."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fusion.config import FbnavConfig
from fusion.errors import InputError
from fusion.localizer import LocalizerPrior
from fusion.types import CameraFrame, FixQuality, NoFix, NoFixReason, VisionFix
from logs.experiments._common import FrameCase
from logs.experiments.paper import (
    BEGIN,
    END,
    paper_experiment,
    replace_block,
    results_markdown,
    run_protocol,
    select_window,
    summarise_run,
    write_docs,
    write_png,
)
from logs.sim.scenario import ScenarioSpec

SIG = (0.01, 0.01, 0.04, 2.0)


def _cases(n: int = 11, dt: float = 0.2, speed: float = 20.0) -> list[FrameCase]:
    """A straight eastward flight: truth at (5, speed t), AHRS = truth, all eligible."""
    img = np.zeros((2, 2), np.uint8)
    return [FrameCase(k, k * dt, img, 0.0, 0.0, math.pi / 2, 100.0, speed, 5.0, speed * k * dt,
                      0.0, 0.0, math.pi / 2, 100.0, 1.0) for k in range(n)]


class _Truthful:
    """A perfect localiser stub: returns the true position of the frame it is given."""

    def __init__(self, cases: list[FrameCase]) -> None:
        self.by_index = {c.index: c for c in cases}
        self.priors: list[LocalizerPrior] = []

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        self.priors.append(prior)
        c = self.by_index[frame.frame_index]
        return VisionFix(frame.t_s, c.true_north_m, c.true_east_m, np.eye(2) * 0.25, None,
                         FixQuality(inliers=10))


class _Offset:
    """Returns its prior shifted 1 m north (a biased localiser), or no fix on ``fail`` frames."""

    def __init__(self, fail: set[int] = frozenset()) -> None:  # type: ignore[assignment]
        self.fail = fail
        self.priors: list[LocalizerPrior] = []

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        self.priors.append(prior)
        if frame.frame_index in self.fail:
            return NoFix(frame.t_s, NoFixReason.TOO_FEW_INLIERS)
        return VisionFix(frame.t_s, prior.north_m + 1.0, prior.east_m, np.eye(2), None)


def test_select_window_picks_the_most_usable_stretch_before_the_cut() -> None:
    t = np.arange(0.0, 60.0, 0.2)
    valid = np.full(t.size, 0.5)
    valid[(t >= 20.0) & (t <= 30.0)] = 0.95  # the only fully usable 10 s stretch
    valid[(t >= 45.0)] = 1.0  # better, but ends after the cut
    w = select_window(t, valid, duration_s=10.0, before_s=40.0)
    assert (w.t0_s, w.t1_s) == pytest.approx((20.0, 30.0))
    assert w.last - w.first == 50 and w.usable_share == 1.0 and w.min_valid == pytest.approx(0.95)
    with pytest.raises(InputError, match="window"):
        select_window(t, valid, duration_s=10.0, before_s=5.0)


def test_open_loop_with_a_perfect_localiser_has_zero_error_and_searches_from_true_previous() -> None:
    cases = _cases()
    stub = _Truthful(cases)
    rec = run_protocol(cases, stub.locate, "open", SIG, prior_sigma_m=2.0)
    s = summarise_run(rec, "same", "stub", 0.2, "open")
    assert s.steps == 10 and s.fixes == 10 and s.fix_rate == 1.0
    assert s.max_m == pytest.approx(0.0, abs=1e-12)
    for k, p in enumerate(stub.priors, start=1):
        assert (p.north_m, p.east_m) == (cases[k - 1].true_north_m, cases[k - 1].true_east_m)
        # sigma covers the 4 m flown in one step on top of the 2 m of a known position
        assert math.sqrt(p.covariance_ne[0, 0]) == pytest.approx(math.hypot(2.0, 4.0))
        assert p.yaw_rad == pytest.approx(math.pi / 2) and p.height_agl_m == 100.0


def test_closed_loop_propagates_its_own_result_and_holds_it_after_a_failure() -> None:
    cases = _cases()
    stub = _Offset(fail={4})
    rec = run_protocol(cases, stub.locate, "closed", SIG, prior_sigma_m=2.0, carry="hold")
    # each fix is the previous result + 1 m north: the bias accumulates in closed loop
    assert [r.est_north_m for r in rec[:3]] == pytest.approx([6.0, 7.0, 8.0])
    assert stub.priors[1].north_m == pytest.approx(rec[0].est_north_m)
    # step 4 fails: the estimate is held, the next search starts there with a wider sigma
    assert not rec[3].fixed and rec[3].est_north_m == pytest.approx(rec[2].est_north_m)
    assert stub.priors[4].north_m == pytest.approx(rec[2].est_north_m)
    assert math.sqrt(stub.priors[4].covariance_ne[0, 0]) == pytest.approx(math.hypot(2.0, 8.0))
    s = summarise_run(rec, "same", "stub", 0.2, "closed")
    assert s.fix_rate == pytest.approx(0.9) and s.slope_mps > 0.0
    capped = _Offset(fail={4})
    run_protocol(cases, capped.locate, "closed", SIG, prior_sigma_m=2.0, max_prior_sigma_m=5.0,
                 carry="hold")
    assert math.sqrt(capped.priors[4].covariance_ne[0, 0]) == pytest.approx(5.0)
    # in open loop the same localiser is off by the same amount at every fix (1 m north plus the
    # 4 m flown since the true previous position): nothing accumulates; the miss has no error
    rec_open = run_protocol(cases, _Offset(fail={4}).locate, "open", SIG)
    errs = [r.error_m for r in rec_open]
    assert math.isnan(errs[3])
    assert np.nanmin(errs) == pytest.approx(math.hypot(1.0, 4.0))
    assert np.nanmax(errs) == pytest.approx(math.hypot(1.0, 4.0))


def test_closed_loop_carries_its_estimate_by_airspeed_and_heading_through_a_miss() -> None:
    # the AHRS says east at 20 m/s, but the air mass moves 3 m/s north (the truth flies
    # north-east): dead reckoning without wind leaves 3 m/s of drift, not the 20 m/s of holding
    cases = [FrameCase(**{**{f: getattr(c, f) for f in c.__dataclass_fields__},
                          "true_north_m": 5.0 + 3.0 * c.t_s}) for c in _cases()]
    perfect = _Truthful(cases)
    rec = run_protocol(cases, perfect.locate, "closed", SIG, prior_sigma_m=2.0,
                       carry_sigma_mps=5.0)
    for k, p in enumerate(perfect.priors, start=1):  # previous truth + 4 m east, no wind
        assert (p.north_m, p.east_m) == pytest.approx(
            (cases[k - 1].true_north_m, cases[k - 1].true_east_m + 4.0))
        # the sigma grows with the unknown wind (5 m/s), not with the airspeed
        assert math.sqrt(p.covariance_ne[0, 0]) == pytest.approx(math.hypot(2.0, 1.0))
    assert all(r.error_m == pytest.approx(0.0, abs=1e-12) for r in rec)

    class _FailAfter(_Truthful):
        def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
            if frame.frame_index >= 5:
                self.priors.append(prior)
                return NoFix(frame.t_s, NoFixReason.TOO_FEW_INLIERS)
            return super().locate(frame, prior)

    carried = run_protocol(cases, _FailAfter(cases).locate, "closed", SIG, carry_sigma_mps=5.0)
    held = run_protocol(cases, _FailAfter(cases).locate, "closed", SIG, carry="hold")
    for r_c, r_h in zip(carried[4:], held[4:], strict=True):
        dt = r_c.t_s - cases[4].t_s
        assert r_c.error_m == pytest.approx(3.0 * dt)  # only the wind's drift
        assert r_h.error_m == pytest.approx(math.hypot(3.0 * dt, 20.0 * dt))
    with pytest.raises(InputError, match="carry"):
        run_protocol(cases, perfect.locate, "closed", SIG, carry="wind")


def test_fix_rate_counts_rejections_on_eligible_frames_only() -> None:
    cases = [c if c.index != 3 else FrameCase(**{**{f: getattr(c, f) for f in c.__dataclass_fields__},
                                                 "footprint_valid": 0.5}) for c in _cases()]
    rec = run_protocol(cases, _Offset(fail={3, 6}).locate, "open", SIG)
    s = summarise_run(rec, "same", "stub", 0.2, "open")
    assert s.eligible == 9 and s.fix_rate == pytest.approx(8 / 9)


def test_docs_block_replacement_is_idempotent_and_keeps_the_rest_byte_identical(tmp_path: Path) -> None:
    head = "# Results\n\nsome text  \r\nwith odd bytes \u00e9\n\n"
    tail = "\n## Later\n\nmore\n"
    text = f"{head}{BEGIN}\nold table\n{END}{tail}"
    once = replace_block(text, "new table\n")
    assert once == f"{head}{BEGIN}\nnew table\n{END}{tail}"
    assert replace_block(once, "new table\n") == once
    appended = replace_block("# Results\nno block", "T")
    assert appended == f"# Results\nno block\n\n{BEGIN}\nT\n{END}\n"
    assert replace_block(appended, "T") == appended
    with pytest.raises(InputError, match="markers"):
        replace_block(f"x\n{BEGIN}\n", "T")
    p = tmp_path / "results.md"
    p.write_bytes(text.encode())
    write_docs(p, "new table")
    write_docs(p, "new table")
    assert p.read_bytes() == once.encode()


def test_paper_experiment_end_to_end_on_the_procedural_map(tmp_path: Path) -> None:
    spec = ScenarioSpec(name="tiny", map="builtin:procedural", pattern="racetrack", duration_s=8.0,
                        agl_m=100.0, seed=3, appearance="perturbed", leg_length_m=150.0,
                        spacing_m=80.0)
    result = paper_experiment(spec, FbnavConfig(), levels=("mild",), matchers=("robust",),
                              steps_s=(0.2,), duration_s=0.6, before_s=8.0)
    assert result.window.last - result.window.first == 3
    assert {(r.loop, r.steps) for r in result.runs} == {("open", 3), ("closed", 3)}
    for r in result.runs:
        assert r.fix_rate == 1.0 and r.mean_m < 2.0  # the robust matcher on a clean map
    text = results_markdown(result, "fbnav experiment paper --scenario tiny")
    assert "simulated" in text and "| mild | robust | 0.2 s | open |" in text
    png = write_png(result, tmp_path / "err.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
