"""The fusion experiments (closed-loop, fix-rate, map-gap): their pure figure functions on known
series, the record logic, caching, and the map-gap mask end to end on a tiny simulated flight."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fusion.config import FbnavConfig, override
from fusion.localizer import LocalizerPrior
from fusion.types import CameraFrame, NoFix, NoFixReason, VisionFix
from logs import mcap_io as ch
from logs.experiments import closed_loop, fix_rate, map_gap
from logs.experiments._fusion_common import (
    MaskedLocalizer,
    TimeMask,
    config_tag,
    replay_and_evaluate,
    scenario_name,
)
from logs.sim.scenario import ScenarioSpec
from logs.sim.simulate import plan_simulation, write_scenario

IMAGE = np.zeros((4, 4, 3), dtype=np.uint8)


def _prior(t: float) -> LocalizerPrior:
    return LocalizerPrior(t_s=t, north_m=0.0, east_m=0.0, covariance_ne=np.eye(2), roll_rad=0.0,
                          pitch_rad=0.0, yaw_rad=0.0, height_agl_m=50.0, sigma_roll_rad=0.01,
                          sigma_pitch_rad=0.01, sigma_yaw_rad=0.01, sigma_height_m=1.0)


class _Always:
    name = "always"

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix:
        return VisionFix(frame.t_s, 1.0, 2.0, np.eye(2))


def test_masked_localizer_answers_map_gap_only_inside_its_half_open_window() -> None:
    loc = MaskedLocalizer(_Always(), TimeMask(10.0, 40.0))
    answers = {t: loc.locate(CameraFrame(t, IMAGE), _prior(t)) for t in (9.99, 10.0, 39.99, 40.0)}
    assert isinstance(answers[9.99], VisionFix) and isinstance(answers[40.0], VisionFix)
    for t in (10.0, 39.99):
        a = answers[t]
        assert isinstance(a, NoFix) and a.reason is NoFixReason.MAP_GAP and a.t_s == t


def test_config_tag_names_only_what_differs_from_the_defaults() -> None:
    base = config_tag(FbnavConfig())
    one_hz = config_tag(override(FbnavConfig(), "replay.frame_rate_hz", 1.0))
    assert base.startswith("default-") and one_hz.startswith("frame_rate_hz=1-") and base != one_hz
    assert config_tag(fix_rate.config_for_rate(5.0)) == base  # 5 Hz reuses the closed-loop run


def _series(eph_growth: float, err_scale: float, t_end: float = 100.0,
            reconverge_at: float = 74.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """10 Hz solutions; gap 40–70 s: error grows linearly to 8 m along north, sigma grows."""
    t = np.arange(0.0, t_end, 0.1)
    err = np.zeros((t.size, 2))
    err[:, 0] = 0.5
    in_gap = (t >= 40.0) & (t < 70.0)
    err[in_gap, 0] = 0.5 + 7.5 * (t[in_gap] - 40.0) / 30.0
    back = (t >= 70.0) & (t < reconverge_at)
    err[back, 0] = 8.0 * (reconverge_at - t[back]) / (reconverge_at - 70.0) + 0.5
    err *= err_scale
    sigma = np.full(t.size, 0.6)
    sigma[in_gap] = 0.6 + eph_growth * (t[in_gap] - 40.0) / 30.0
    cov = np.zeros((t.size, 2, 2))
    cov[:, 0, 0] = cov[:, 1, 1] = sigma**2
    return t, err, cov


def test_gap_figures_on_an_honest_gap_and_a_known_reconvergence_time() -> None:
    # GIVEN an error growing to 8 m while sigma grows to 6 m (NEES ≤ (8/6)² < 9.21 throughout)
    t, err, cov = _series(eph_growth=5.4, err_scale=1.0, reconverge_at=74.0)
    fig = map_gap.gap_figures(t, err, cov, 40.0, 70.0)
    # THEN the truth is inside the 99 % ellipse throughout, eph grew, the level is the pre-gap p95
    assert fig["gap_coverage_99"] == 1.0 and fig["gap_max_nees"] < 9.21
    assert fig["eph_start_m"] == pytest.approx(0.6) and fig["eph_end_m"] > 5.9
    assert fig["pre_gap_level_m"] == pytest.approx(1.0)  # floor (the pre-gap error is 0.5 m)
    # and the error falls back to 1 m when 8 (74 − t)/4 + 0.5 = 1, i.e. 3.75 s after the gap
    assert fig["reconverged_after_s"] == pytest.approx(3.8, abs=0.11)
    assert fig["error_10s_after_m"] == pytest.approx(0.5)


def test_gap_figures_flag_an_overconfident_gap_and_no_reconvergence() -> None:
    t, err, cov = _series(eph_growth=0.4, err_scale=1.0, reconverge_at=200.0)
    fig = map_gap.gap_figures(t, err, cov, 40.0, 70.0)
    assert fig["gap_coverage_99"] < 0.5 and fig["gap_max_nees"] > 50.0
    assert fig["reconverged_after_s"] is None


def _figures(mean: float, mx: float, slope: float, cov95: float) -> dict:
    return {"after_gps_lost": {"horizontal_error_m": {"mean": mean, "p95": mx, "max": mx},
                               "error_slope_mps": slope, "nees_95_coverage": cov95,
                               "coverage_99": 1.0, "nees_mean": 1.5, "median_eph_m": 0.5},
            "gps_lost_from_s": 9.8,
            "estimation_after_gps_lost": {"wind_error_mps": {"mean": 0.2, "max": 0.5},
                                          "heading_bias_error_deg": {"mean": 0.7, "max": 1.5}},
            "dead_reckoning_after_gps_lost_error_m": {"mean": 20.0, "max": 35.0}}


@pytest.mark.parametrize(("family", "fig", "met"), [
    ("alfa_turku", _figures(0.6, 2.5, 0.0, 0.97), True),
    ("alfa_turku", _figures(0.6, 10.5, 0.0, 0.97), False),  # max over 10 m
    ("alfa_turku", _figures(0.6, 2.5, 0.0, 0.995), False),  # coverage above 0.99: too conservative
    ("lawnmower_turku", _figures(0.7, 14.0, 0.005, 0.95), True),
    ("lawnmower_turku", _figures(0.7, 14.0, 0.02, 0.95), False),  # slope over 0.01 m/s
])
def test_closed_loop_record_checks_the_issue_targets(family: str, fig: dict, met: bool) -> None:
    rec = closed_loop.record_from_figures(family, "perturbed", 303, fig)
    assert rec.targets_met is met and rec.role == "unseen" and rec.scenario == f"{family}_perturbed"
    assert rec.wind_err_mean_mps == 0.2 and rec.bias_err_max_deg == 1.5 and rec.dr_max_m == 35.0
    tuning = closed_loop.record_from_figures(family, "perturbed", closed_loop.TUNING_SEEDS[family], fig)
    assert tuning.role == "tuning"
    table = closed_loop.table([rec, tuning])
    assert table.count("\n") == 3 and ("**missed**" in table) is (not met)


def test_unknown_level_is_a_one_line_error() -> None:
    from fusion.errors import InputError

    with pytest.raises(InputError, match="appearance level 'medium'"):
        scenario_name("alfa_turku", "medium")


TINY = ScenarioSpec(name="fusion-tiny", map="builtin:procedural?size_m=700x700&gsd_m=0.5",
                    pattern="orbit", duration_s=12.0, agl_m=80.0, seed=5, frame_rate_hz=2.0,
                    gps_denied_from_s=4.0, appearance="same")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("fusion_tiny") / "tiny"
    write_scenario(plan_simulation(TINY), folder, progress=False)
    return folder


def test_masked_replay_has_no_fix_inside_the_gap_and_is_cached(tiny: Path, tmp_path: Path) -> None:
    # GIVEN the tiny flight replayed closed loop with fixes masked over 6–9 s
    out = tmp_path / "runs" / "masked.mcap"
    mask = TimeMask(6.0, 9.0)
    fig = replay_and_evaluate(tiny, FbnavConfig(), out, wrap=lambda loc: MaskedLocalizer(loc, mask))
    fixes = [m.decode()["t_s"] for m in ch.read_messages(out, [ch.VISION_FIX_INFO])]
    gaps = [m.decode() for m in ch.read_messages(out, [ch.VISION_NO_FIX])]
    # THEN no fix lies in the gap, every masked frame says map_gap, and fixes exist outside it
    assert fixes and not any(mask.covers(t) for t in fixes)
    masked = [g for g in gaps if mask.covers(g["t_s"])]
    assert len(masked) == 6 and all(g["reason"] == "map_gap" for g in masked)
    assert fig["replay_cpu_s"] > 0.0 and math.isfinite(fig["after_gps_lost"]["nees_mean"])
    est = fig["estimation_after_gps_lost"]
    assert est["wind_error_mps"] is not None and est["heading_bias_error_deg"] is not None
    # and a second call reads the cached evaluation instead of replaying
    out.with_suffix(".eval.json").write_text('{"cached": true}\n')
    assert replay_and_evaluate(tiny, FbnavConfig(), out) == {"cached": True}
