"""``fbnav experiment map-gap``: a 30 s stretch without vision fixes, then fixes again.

Scenario: a benchmark scenario (default the ALFA flight over Turku, GPS denied from 10 s) replayed
closed loop with the localiser masked for ``--gap-s`` seconds from ``--start-s``
(:class:`~logs.experiments._fusion_common.MaskedLocalizer`: every frame in the stretch gets a
``map_gap`` no-fix, as over a hole in the map or featureless ground; nothing else changes). Two
questions, answered per seed:

1. **Does the covariance grow honestly?** Over the gap the filter dead-reckons; the truth must
   stay inside the 99 % ellipse throughout: ``gap_coverage_99`` is the fraction of outputs in the
   gap whose truth is inside their 99 % ellipse, ``gap_max_nees`` the largest NEES there (the
   99 % bound of a 2-dof NEES is 9.21), and ``eph`` / error at the end of the gap show the growth.
2. **Does the error re-converge within 10 s of fixes returning?** ``reconverged_after_s`` is the
   time from the end of the gap to the first output from which the error stays at or below the
   *pre-gap level* for ``HOLD_S`` seconds; the pre-gap level is the 95th percentile of the error
   over the 30 s before the gap (at least ``MIN_LEVEL_M``). ``None`` if it never does.

Usage::

    fbnav experiment map-gap [--scenario alfa_turku] [--seeds 101 303 404] [--levels perturbed]
        [--start-s 40] [--gap-s 30] [--work DIR] [--fresh] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusion.config import FbnavConfig
from fusion.localizer import Localizer
from fusion.metrics import chi2_quantile_2dof, nees
from logs.evaluate import solution_errors
from logs.experiments._fusion_common import (
    TUNING_SEEDS,
    MaskedLocalizer,
    TimeMask,
    fmt,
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
from logs.mcap_io import DR_SOLUTION, NAV_SOLUTION

HOLD_S = 5.0
"""How long the error must stay at or below the pre-gap level to count as re-converged (s)."""
MIN_LEVEL_M = 1.0
"""Floor of the pre-gap error level (m)."""
TARGET_RECONVERGE_S = 10.0


@dataclass(frozen=True, slots=True)
class MapGapRecord:
    """Figures of one masked run (metres, seconds; ``None`` = not computable)."""

    scenario: str
    seed: int
    role: str
    gap_start_s: float
    gap_end_s: float
    gap_coverage_99: float | None
    gap_coverage_95: float | None
    gap_max_nees: float | None
    eph_start_m: float | None
    eph_end_m: float | None
    error_end_m: float | None
    dr_error_end_m: float | None
    pre_gap_level_m: float | None
    reconverged_after_s: float | None
    error_10s_after_m: float | None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def honest(self) -> bool | None:
        return None if self.gap_coverage_99 is None else self.gap_coverage_99 == 1.0

    @property
    def reconverged(self) -> bool | None:
        if self.gap_coverage_99 is None:
            return None
        return self.reconverged_after_s is not None and self.reconverged_after_s <= TARGET_RECONVERGE_S


def _eph(cov: np.ndarray) -> np.ndarray:
    return np.sqrt(np.linalg.eigvalsh(cov)[:, -1])


def gap_figures(t: np.ndarray, err: np.ndarray, cov: np.ndarray, start_s: float, end_s: float,
                pre_s: float = 30.0) -> dict[str, float | None]:
    """The figures of :class:`MapGapRecord` from a solution error series (pure; see module doc).

    ``t`` (N,) times, ``err`` (N, 2) estimate − truth (m), ``cov`` (N, 2, 2) the covariances.
    """
    mag = np.hypot(err[:, 0], err[:, 1])
    out: dict[str, float | None] = {k: None for k in (
        "gap_coverage_99", "gap_coverage_95", "gap_max_nees", "eph_start_m", "eph_end_m",
        "error_end_m", "pre_gap_level_m", "reconverged_after_s", "error_10s_after_m")}
    gap = (t >= start_s) & (t < end_s)
    if gap.any():
        n = nees(err[gap], cov[gap])
        out["gap_coverage_99"] = float(np.mean(n <= chi2_quantile_2dof(0.99)))
        out["gap_coverage_95"] = float(np.mean(n <= chi2_quantile_2dof(0.95)))
        out["gap_max_nees"] = float(n.max())
        eph = _eph(cov[gap])
        out["eph_start_m"], out["eph_end_m"] = float(eph[0]), float(eph[-1])
        out["error_end_m"] = float(mag[gap][-1])
    pre = (t >= start_s - pre_s) & (t < start_s)
    if not pre.any():
        return out
    level = max(MIN_LEVEL_M, float(np.percentile(mag[pre], 95)))
    out["pre_gap_level_m"] = level
    after = t >= end_s
    idx = np.flatnonzero(after)
    for i in idx:
        window = (t >= t[i]) & (t <= t[i] + HOLD_S)
        if t[idx[-1]] < t[i] + HOLD_S:
            break  # not enough run left to confirm
        if np.all(mag[window] <= level):
            out["reconverged_after_s"] = float(t[i] - end_s)
            break
    k = np.searchsorted(t, end_s + TARGET_RECONVERGE_S)
    if k < t.size:
        out["error_10s_after_m"] = float(mag[k])
    return out


def run_map_gap(family: str, level: str, seed: int, start_s: float, gap_s: float, work: Path,
                config: FbnavConfig | None = None, fresh: bool = False) -> MapGapRecord:
    """Replay one scenario with fixes masked over ``[start_s, start_s + gap_s)`` and measure it."""
    name = scenario_name(family, level)
    folder = simulated_folder(work, name, seed)
    cfg = config or FbnavConfig()
    mask = TimeMask(start_s, start_s + gap_s)

    def wrap(loc: Localizer) -> Localizer:
        return MaskedLocalizer(loc, mask)

    out = run_path(work, folder, cfg, extra=f"gap{start_s:g}+{gap_s:g}")
    replay_and_evaluate(folder, cfg, out, wrap=wrap, fresh=fresh)
    truth = folder / "truth.csv"
    fig = gap_figures(*solution_errors(out, truth, NAV_SOLUTION), mask.start_s, mask.end_s)
    t_dr, e_dr, _ = solution_errors(out, truth, DR_SOLUTION)
    k = int(np.searchsorted(t_dr, mask.end_s)) - 1
    dr_end = float(np.hypot(*e_dr[k])) if 0 <= k < t_dr.size else None
    return MapGapRecord(scenario=name, seed=seed,
                        role="tuning" if TUNING_SEEDS.get(family) == seed else "unseen",
                        gap_start_s=mask.start_s, gap_end_s=mask.end_s, dr_error_end_m=dr_end,
                        **fig)


HEADER = ["scenario", "seed", "gap (s)", "inside 99 % / 95 % ellipse during the gap",
          "max NEES in the gap (99 % bound 9.21)", "eph at gap start → end (m)",
          "error at gap end (m) [pure DR]", "pre-gap error level (m)",
          "re-converged after (s)", "error 10 s after (m)", "honest / re-converged ≤ 10 s"]


def table(records: list[MapGapRecord]) -> str:
    yn = {True: "yes", False: "**no**", None: "n/a"}
    rows = [[f"`{r.scenario}`", f"{r.seed} ({r.role})", f"{r.gap_start_s:g}–{r.gap_end_s:g}",
             f"{fmt(r.gap_coverage_99)} / {fmt(r.gap_coverage_95)}", fmt(r.gap_max_nees),
             f"{fmt(r.eph_start_m)} → {fmt(r.eph_end_m)}",
             f"{fmt(r.error_end_m)} [{fmt(r.dr_error_end_m, 1)}]", fmt(r.pre_gap_level_m),
             fmt(r.reconverged_after_s, 1), fmt(r.error_10s_after_m),
             f"{yn[r.honest]} / {yn[r.reconverged]}"] for r in records]
    return markdown_table(HEADER, rows)


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("map-gap", help="30 s without fixes: honest covariance growth and "
                       "re-convergence (simulated)")
    add_common_arguments(p, scenarios=("alfa_turku",))
    p.add_argument("--start-s", type=float, default=40.0, help="gap start (boot time, s)")
    p.add_argument("--gap-s", type=float, default=30.0, help="gap length (s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.start_s) and math.isfinite(args.gap_s) and args.gap_s > 0):
        from fusion.errors import InputError

        raise InputError(f"map-gap: --start-s {args.start_s} / --gap-s {args.gap_s} must be finite, "
                         "the gap positive")
    records = []
    for family in args.scenario:
        for level in args.levels:
            for seed in args.seeds or DEFAULT_SEEDS[family]:
                rec = run_map_gap(family, level, seed, args.start_s, args.gap_s, args.work,
                                  config_from_args(args), fresh=args.fresh)
                print(f"# {rec.scenario} seed {seed}: inside 99 % {fmt(rec.gap_coverage_99)}, "
                      f"re-converged after {fmt(rec.reconverged_after_s, 1)} s", flush=True)
                records.append(rec)
    print("\nSimulated (closed-loop fbnav replay, default configuration, fixes masked over the gap)."
          "\n")
    print(table(records))
    write_json(args.json, records)
    return 0
