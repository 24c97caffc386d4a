"""``fbnav experiment fix-rate``: fused covariance consistency with vision fixes at 1 Hz and 5 Hz.

The same simulated scenario (5 Hz camera) is replayed closed loop twice: with every frame
localised (5 Hz) and with ``replay.frame_rate_hz = 1`` (every 5th frame). Vision fixes taken close
together share errors — the attitude error (the AHRS roll/pitch bias is a Gauss–Markov process of
two minutes; it tilts the camera the same way in the fix and in the prediction's search prior) and
the ground features two overlapping frames both match — so a filter that fuses them as
independent becomes overconfident as the rate goes up. This experiment reports what the filter
actually does: the fused 95 % / 99 % ellipse coverage and the mean NEES (2 for a consistent 2-D
covariance) after GPS loss, the error, and the fixes' own NEES, per rate.

Usage::

    fbnav experiment fix-rate [--scenario alfa_turku] [--seeds 101 303 404] [--levels perturbed]
        [--rates 1 5] [--work DIR] [--fresh] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusion.config import FbnavConfig, override
from logs.experiments._fusion_common import (
    TUNING_SEEDS,
    fmt,
    get,
    markdown_table,
    replay_and_evaluate,
    run_path,
    scenario_name,
    simulated_folder,
)
from logs.experiments.closed_loop import (
    DEFAULT_SEEDS,
    add_common_arguments,
    config_from_args,
    write_json,
)


@dataclass(frozen=True, slots=True)
class FixRateRecord:
    """Consistency of one run after GPS loss at one fix rate (``None`` = not computable)."""

    scenario: str
    seed: int
    role: str
    rate_hz: float
    fixes: int | None
    mean_m: float | None
    max_m: float | None
    coverage_95: float | None
    coverage_99: float | None
    nees_mean: float | None
    median_eph_m: float | None
    fix_coverage_95: float | None
    fix_error_mean_m: float | None
    fix_median_eph_m: float | None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def config_for_rate(rate_hz: float, base: FbnavConfig | None = None) -> FbnavConfig:
    """``base`` (default configuration) with the replay localising frames at ``rate_hz``."""
    return override(base or FbnavConfig(), "replay.frame_rate_hz", float(rate_hz))


def record_from_figures(scenario: str, seed: int, family: str, rate_hz: float,
                        fig: dict[str, Any]) -> FixRateRecord:
    after = fig.get("after_gps_lost") or {}
    return FixRateRecord(
        scenario=scenario, seed=seed, role="tuning" if TUNING_SEEDS.get(family) == seed else "unseen",
        rate_hz=rate_hz, fixes=fig.get("vision_fixes"),
        mean_m=get(after, "horizontal_error_m", "mean"), max_m=get(after, "horizontal_error_m", "max"),
        coverage_95=after.get("nees_95_coverage"), coverage_99=after.get("coverage_99"),
        nees_mean=after.get("nees_mean"), median_eph_m=after.get("median_eph_m"),
        fix_coverage_95=fig.get("vision_nees_95_coverage"),
        fix_error_mean_m=get(fig, "vision_fix_error_m", "mean"),
        fix_median_eph_m=fig.get("vision_median_eph_m"))


def run_fix_rate(family: str, level: str, seed: int, rate_hz: float, work: Path,
                 base: FbnavConfig | None = None, fresh: bool = False) -> FixRateRecord:
    """One replay at ``rate_hz`` (the scenario simulated once and cached) and its record."""
    name = scenario_name(family, level)
    folder = simulated_folder(work, name, seed)
    cfg = config_for_rate(rate_hz, base)
    fig = replay_and_evaluate(folder, cfg, run_path(work, folder, cfg), fresh=fresh)
    return record_from_figures(name, seed, family, rate_hz, fig)


HEADER = ["scenario", "seed", "fix rate (Hz)", "fixes", "after GPS loss: mean / max error (m)",
          "fused 95 % / 99 % coverage", "fused mean NEES (2 dof)", "median eph (m)",
          "fixes' own 95 % coverage", "fix error mean (m)", "fix median eph (m)"]


def table(records: list[FixRateRecord]) -> str:
    rows = [[f"`{r.scenario}`", f"{r.seed} ({r.role})", fmt(r.rate_hz, 0), fmt(r.fixes),
             f"{fmt(r.mean_m)} / {fmt(r.max_m)}", f"{fmt(r.coverage_95)} / {fmt(r.coverage_99)}",
             fmt(r.nees_mean), fmt(r.median_eph_m), fmt(r.fix_coverage_95), fmt(r.fix_error_mean_m),
             fmt(r.fix_median_eph_m)] for r in records]
    return markdown_table(HEADER, rows)


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("fix-rate", help="fused covariance consistency with fixes at 1 Hz and 5 Hz "
                       "(simulated)")
    add_common_arguments(p, scenarios=("alfa_turku",))
    p.add_argument("--rates", nargs="+", type=float, default=[1.0, 5.0],
                   help="fix rates (Hz; the simulated camera runs at 5 Hz)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    records = []
    for family in args.scenario:
        for level in args.levels:
            for seed in args.seeds or DEFAULT_SEEDS[family]:
                for rate in args.rates:
                    rec = run_fix_rate(family, level, seed, rate, args.work,
                                       config_from_args(args), fresh=args.fresh)
                    print(f"# {rec.scenario} seed {seed} at {rate:g} Hz: coverage "
                          f"{fmt(rec.coverage_95)}, NEES {fmt(rec.nees_mean)}", flush=True)
                    records.append(rec)
    print("\nSimulated (closed-loop fbnav replay, default configuration except the fix rate).\n")
    print(table(records))
    write_json(args.json, records)
    return 0
