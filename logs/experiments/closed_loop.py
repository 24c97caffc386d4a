"""``fbnav experiment closed-loop``: the closed-loop benchmark table of issue 4 (simulated).

For each (scenario family, appearance level, seed): simulate the benchmark scenario
``<family>_<level>`` with that seed (cached), replay it closed loop with the default configuration
(vision + EKF, GPS denied as the scenario says), evaluate it against the simulator's truth, and
return one :class:`ClosedLoopRecord`. The pure dead-reckoning figures come from the same replay's
vision-free navigator (see :mod:`logs.experiments._fusion_common`). Seeds equal to the committed
scenario's own seed (101 ALFA, 202 lawnmower) are the **tuning** rows: the filter was developed
on them; every other seed is unseen.

Usage::

    fbnav experiment closed-loop [--scenario alfa_turku lawnmower_turku] [--seeds 101 303 404]
        [--levels same mild perturbed hard] [--work DIR] [--fresh] [--json OUT.json]
        [--config RUN.toml]

Targets (issue 4), checked per record in ``targets_met``: ALFA mean ≤ 3 m and max ≤ 10 m after GPS
loss; lawnmower mean ≤ 3 m, max ≤ 15 m, slope ≤ 0.01 m/s; both 0.90 ≤ 95 % coverage ≤ 0.99.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusion.config import FbnavConfig
from logs.experiments._fusion_common import (
    BASES,
    LEVELS,
    TUNING_SEEDS,
    fmt,
    get,
    markdown_table,
    replay_and_evaluate,
    run_path,
    scenario_name,
    simulated_folder,
)

DEFAULT_WORK = Path("out/experiments/fusion")
DEFAULT_SEEDS = {"alfa_turku": (101, 303, 404), "lawnmower_turku": (202, 303, 404)}
TARGETS: dict[str, dict[str, float | None]] = {
    "alfa_turku": {"mean_m": 3.0, "max_m": 10.0, "slope_mps": None},
    "lawnmower_turku": {"mean_m": 3.0, "max_m": 15.0, "slope_mps": 0.01},
}
COVERAGE_BAND = (0.90, 0.99)


@dataclass(frozen=True, slots=True)
class ClosedLoopRecord:
    """One closed-loop run's figures after GPS loss (metres, m/s, degrees; ``None`` = not computable)."""

    scenario: str
    family: str
    level: str
    seed: int
    role: str
    gps_lost_s: float | None
    mean_m: float | None
    p95_m: float | None
    max_m: float | None
    slope_mps: float | None
    coverage_95: float | None
    coverage_99: float | None
    nees_mean: float | None
    median_eph_m: float | None
    dr_mean_m: float | None
    dr_max_m: float | None
    wind_err_mean_mps: float | None
    wind_err_max_mps: float | None
    bias_err_mean_deg: float | None
    bias_err_max_deg: float | None
    dr_wind_err_mean_mps: float | None
    dr_bias_err_mean_deg: float | None
    fix_rate: float | None
    fix_error_mean_m: float | None
    fix_coverage_95: float | None
    replay_cpu_s: float | None
    targets_met: bool | None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def targets_met(family: str, mean_m: float | None, max_m: float | None, slope_mps: float | None,
                coverage_95: float | None) -> bool | None:
    """Whether a run meets its family's targets (``None`` when a figure is missing)."""
    t = TARGETS.get(family)
    if t is None or None in (mean_m, max_m, coverage_95):
        return None
    assert mean_m is not None and max_m is not None and coverage_95 is not None
    mean_max, max_max, slope_max = t["mean_m"], t["max_m"], t["slope_mps"]
    assert mean_max is not None and max_max is not None
    ok = mean_m <= mean_max and max_m <= max_max
    ok = ok and COVERAGE_BAND[0] <= coverage_95 <= COVERAGE_BAND[1]
    if slope_max is not None:
        ok = ok and slope_mps is not None and slope_mps <= slope_max
    return bool(ok)


def record_from_figures(family: str, level: str, seed: int, fig: dict[str, Any]) -> ClosedLoopRecord:
    """The :class:`ClosedLoopRecord` of one evaluation (``fbnav evaluate`` figures)."""
    after = fig.get("after_gps_lost") or {}
    est = fig.get("estimation_after_gps_lost") or {}
    dr_est = fig.get("dead_reckoning_estimation_after_gps_lost") or {}
    rec = {
        "mean_m": get(after, "horizontal_error_m", "mean"),
        "max_m": get(after, "horizontal_error_m", "max"),
        "slope_mps": after.get("error_slope_mps"),
        "coverage_95": after.get("nees_95_coverage"),
    }
    return ClosedLoopRecord(
        scenario=scenario_name(family, level), family=family, level=level, seed=int(seed),
        role="tuning" if TUNING_SEEDS.get(family) == seed else "unseen",
        gps_lost_s=fig.get("gps_lost_from_s"),
        p95_m=get(after, "horizontal_error_m", "p95"),
        coverage_99=after.get("coverage_99"), nees_mean=after.get("nees_mean"),
        median_eph_m=after.get("median_eph_m"),
        dr_mean_m=get(fig, "dead_reckoning_after_gps_lost_error_m", "mean"),
        dr_max_m=get(fig, "dead_reckoning_after_gps_lost_error_m", "max"),
        wind_err_mean_mps=get(est, "wind_error_mps", "mean"),
        wind_err_max_mps=get(est, "wind_error_mps", "max"),
        bias_err_mean_deg=get(est, "heading_bias_error_deg", "mean"),
        bias_err_max_deg=get(est, "heading_bias_error_deg", "max"),
        dr_wind_err_mean_mps=get(dr_est, "wind_error_mps", "mean"),
        dr_bias_err_mean_deg=get(dr_est, "heading_bias_error_deg", "mean"),
        fix_rate=fig.get("vision_fix_rate"), fix_error_mean_m=get(fig, "vision_fix_error_m", "mean"),
        fix_coverage_95=fig.get("vision_nees_95_coverage"), replay_cpu_s=fig.get("replay_cpu_s"),
        targets_met=targets_met(family, **rec), **rec)


def run_closed_loop(family: str, level: str, seed: int, work: Path,
                    config: FbnavConfig | None = None, fresh: bool = False) -> ClosedLoopRecord:
    """Simulate (cached), replay closed loop and evaluate one (family, level, seed)."""
    name = scenario_name(family, level)
    folder = simulated_folder(work, name, seed)
    cfg = config or FbnavConfig()
    fig = replay_and_evaluate(folder, cfg, run_path(work, folder, cfg), fresh=fresh)
    return record_from_figures(family, level, seed, fig)


HEADER = ["scenario", "level", "seed", "after GPS loss: mean / p95 / max error (m)", "slope (m/s)",
          "95 % / 99 % coverage", "mean NEES (2 dof)", "median eph (m)",
          "dead reckoning: mean / max (m)", "wind error mean / max (m/s) [DR mean]",
          "heading-bias error mean / max (deg) [DR mean]", "fix rate", "fix error mean (m)",
          "fixes' own 95 % coverage", "replay CPU (s)", "targets"]


def table(records: list[ClosedLoopRecord]) -> str:
    """The markdown table of ``records`` (one row each, in the given order)."""
    rows = []
    for r in records:
        met = {True: "met", False: "**missed**", None: "n/a"}[r.targets_met]
        rows.append([
            f"`{r.family}`", r.level, f"{r.seed} ({r.role})",
            f"{fmt(r.mean_m)} / {fmt(r.p95_m)} / {fmt(r.max_m)}", fmt(r.slope_mps, 4),
            f"{fmt(r.coverage_95)} / {fmt(r.coverage_99)}", fmt(r.nees_mean), fmt(r.median_eph_m),
            f"{fmt(r.dr_mean_m, 1)} / {fmt(r.dr_max_m, 1)}",
            f"{fmt(r.wind_err_mean_mps)} / {fmt(r.wind_err_max_mps)} [{fmt(r.dr_wind_err_mean_mps)}]",
            f"{fmt(r.bias_err_mean_deg)} / {fmt(r.bias_err_max_deg)} [{fmt(r.dr_bias_err_mean_deg)}]",
            fmt(r.fix_rate), fmt(r.fix_error_mean_m), fmt(r.fix_coverage_95),
            fmt(r.replay_cpu_s, 0), met])
    return markdown_table(HEADER, rows)


def add_common_arguments(p: argparse.ArgumentParser, scenarios: tuple[str, ...] = BASES) -> None:
    """``--scenario``, ``--seeds``, ``--levels``, ``--work``, ``--fresh``, ``--json``."""
    p.add_argument("--scenario", nargs="+", choices=BASES, default=list(scenarios),
                   help="scenario families (each exists at every appearance level)")
    p.add_argument("--seeds", nargs="+", type=int,
                   help="simulation seeds (default: the family's own seed plus 303 and 404)")
    p.add_argument("--levels", nargs="+", choices=LEVELS, default=["perturbed"],
                   help="appearance levels")
    p.add_argument("--work", type=Path, default=DEFAULT_WORK,
                   help="cache folder for simulated scenarios and runs")
    p.add_argument("--fresh", action="store_true", help="replay and evaluate again even if cached")
    p.add_argument("--json", type=Path, help="write the records as JSON here")
    p.add_argument("--config", help="run configuration TOML (default: the defaults, fbnav config show)")


def config_from_args(args: argparse.Namespace) -> FbnavConfig:
    """The run configuration ``--config`` names (the defaults without it)."""
    from logs.commands.config_cmd import load_config_file

    return load_config_file(getattr(args, "config", None))


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("closed-loop", help="closed-loop benchmark table per appearance level "
                       "(simulated; vision + EKF vs pure dead reckoning)")
    add_common_arguments(p)
    p.set_defaults(func=run)


def write_json(path: Path | None, records: list[Any]) -> None:
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps([r.as_dict() for r in records], indent=1) + "\n", encoding="utf-8")


def run(args: argparse.Namespace) -> int:
    records = []
    for family in args.scenario:
        for level in args.levels:
            for seed in args.seeds or DEFAULT_SEEDS[family]:
                rec = run_closed_loop(family, level, seed, args.work, config_from_args(args),
                                      fresh=args.fresh)
                print(f"# {rec.scenario} seed {seed}: mean {fmt(rec.mean_m)} m, max {fmt(rec.max_m)} m,"
                      f" coverage {fmt(rec.coverage_95)}", flush=True)
                records.append(rec)
    what = f"configuration {args.config}" if args.config else "default configuration"
    print(f"\nSimulated (fbnav simulate + closed-loop fbnav replay, {what}).\n")
    print(table(records))
    write_json(args.json, records)
    return 0
