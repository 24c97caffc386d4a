"""``fbnav experiment residual-scale``: do the vision fixes' ellipses hold whatever their residuals?

The robust matcher's fixes are overconfident exactly where their inliers' reprojection RMS is
large (a poor registration on changed imagery) and conservative where it is small (session 7,
docs/results.md). :class:`vision.localize.consistency.ConsistencyModel` scales each fix covariance
by ``(rms / r) ** p``. This experiment replays the closed-loop benchmark runs (cached in the work
folder exactly as ``fbnav experiment closed-loop`` caches them, so both share their replays), reads
every fix of ``/vision/fix_info`` against the truth, divides out the residual scale the run applied
(when ``vision.residual_scale`` was on), and reports per run the fixes' own 95 % coverage without
the scale, with the committed model, and with the model refitted on the **tuning seeds only**
(:data:`logs.experiments._fusion_common.TUNING_SEEDS`;
:func:`vision.localize.consistency.fit_residual_scale`) — the refit checks the committed
constants, it never replaces them.

Usage::

    fbnav experiment residual-scale [--scenario alfa_turku lawnmower_turku]
        [--levels same mild perturbed hard] [--seeds ...] [--work DIR] [--config FILE]
        [--fresh] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.config import FbnavConfig
from fusion.errors import InputError
from logs import mcap_io as ch
from logs.evaluate import load_truth_csv, run_frame, truth_at
from logs.experiments._fusion_common import (
    TUNING_SEEDS,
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
from vision.localize.consistency import (
    DEFAULT_MODEL,
    INLIER_REFERENCE,
    ConsistencyModel,
    fit_residual_scale,
)

FloatArray = NDArray[np.float64]
CHI2_95_2DOF = -2.0 * math.log(0.05)


@dataclass(frozen=True, slots=True)
class RunFixes:
    """One run's fixes: 2-D NEES without the residual scale, their reprojection RMS (px),
    residual correlation (NaN where not measured or not recorded) and inlier count."""

    scenario: str
    seed: int
    family: str
    nees_raw: FloatArray
    rms_px: FloatArray
    correlation: FloatArray
    inliers: FloatArray

    @property
    def tuning(self) -> bool:
        return TUNING_SEEDS.get(self.family) == self.seed


@dataclass(frozen=True, slots=True)
class ResidualRecord:
    """Fixes' own 95 % coverage of one run without the scale, committed, refitted."""

    scenario: str
    seed: int
    role: str
    fixes: int
    median_rms_px: float | None
    coverage_raw: float | None
    coverage_committed: float | None
    coverage_refit: float | None
    median_scale_committed: float | None
    median_correlation: float | None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def fixes_of_run(mcap_path: Path, truth_csv: Path, applied: ConsistencyModel | None
                 ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """NEES (without the residual scale ``applied`` by the run, if any), RMS, residual
    correlation and inlier count of every fix."""
    truth = load_truth_csv(truth_csv)
    ltp = run_frame(mcap_path)
    rows = [m.decode() for m in ch.read_messages(mcap_path, [ch.VISION_FIX_INFO],
                                                 allow_truncated=True)]
    rows = [r for r in rows if r.get("reprojection_rms_px") is not None]
    if not rows:
        return np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0)
    t = np.array([r["t_s"] for r in rows], dtype=float)
    ne = np.array([[r["north_m"], r["east_m"]] for r in rows], dtype=float)
    rms = np.array([r["reprojection_rms_px"] for r in rows], dtype=float)
    corr = np.array([math.nan if r.get("residual_correlation") is None
                     else r["residual_correlation"] for r in rows], dtype=float)
    inl = np.array([r.get("inliers") or 0 for r in rows], dtype=float)
    true_ne, ok = truth_at(truth, ltp, t)
    nees = np.full(len(rows), np.nan)
    for i, r in enumerate(rows):
        if not ok[i]:
            continue
        c = np.asarray(r["covariance"], dtype=float)
        d = int(round(math.sqrt(c.size)))
        P = c.reshape(d, d)[:2, :2]
        if applied is not None:
            P = P / applied.residual_scale(float(rms[i]), float(corr[i]), int(inl[i]))
        e = ne[i] - true_ne[i]
        nees[i] = float(e @ np.linalg.solve(P, e))
    keep = np.isfinite(nees)
    return nees[keep], rms[keep], corr[keep], inl[keep]


def scales(model: ConsistencyModel, rms: FloatArray, correlation: FloatArray,
           inliers: FloatArray) -> FloatArray:
    """``model``'s residual scale of each fix."""
    return np.array([model.residual_scale(float(r), float(c), int(k))
                     for r, c, k in zip(rms, correlation, inliers, strict=True)])


def coverage(nees: FloatArray, rms: FloatArray, correlation: FloatArray, inliers: FloatArray,
             model: ConsistencyModel | None) -> float | None:
    """Fraction of fixes inside their 95 % ellipse under ``model``'s residual scale (None: raw)."""
    if nees.size == 0:
        return None
    f = np.ones_like(nees) if model is None else scales(model, rms, correlation, inliers)
    return float(np.mean(nees / f <= CHI2_95_2DOF))


def collect(families: list[str], levels: list[str], seeds: list[int] | None, work: Path,
            config: FbnavConfig, fresh: bool = False) -> list[RunFixes]:
    """Replay (or reuse) every (family, level, seed) closed loop and read its fixes."""
    if config.vision.matcher != "robust" or not config.vision.consistency:
        raise InputError("residual-scale: needs vision.matcher = robust with vision.consistency")
    applied = DEFAULT_MODEL if config.vision.residual_scale else None
    out = []
    for family in families:
        for level in levels:
            for seed in seeds or DEFAULT_SEEDS[family]:
                name = scenario_name(family, level)
                folder = simulated_folder(work, name, seed)
                mcap = run_path(work, folder, config)
                replay_and_evaluate(folder, config, mcap, fresh=fresh)
                nees, rms, corr, inl = fixes_of_run(mcap, folder / "truth.csv", applied)
                out.append(RunFixes(name, seed, family, nees, rms, corr, inl))
    return out


def records(runs: list[RunFixes], refit: ConsistencyModel | None) -> list[ResidualRecord]:
    out = []
    for r in runs:
        scale = scales(DEFAULT_MODEL, r.rms_px, r.correlation, r.inliers)
        args = (r.nees_raw, r.rms_px, r.correlation, r.inliers)
        out.append(ResidualRecord(
            r.scenario, r.seed, "tuning" if r.tuning else "unseen", int(r.nees_raw.size),
            float(np.median(r.rms_px)) if r.rms_px.size else None,
            coverage(*args, None), coverage(*args, DEFAULT_MODEL),
            coverage(*args, refit) if refit is not None else None,
            float(np.median(scale)) if scale.size else None,
            float(np.nanmedian(r.correlation)) if np.isfinite(r.correlation).any() else None))
    return out


LAWS = {"rms": (False, False), "rms + inliers": (False, True), "rms + correlation": (True, False),
        "rms + correlation + inliers": (True, True)}
"""The residual scale's laws compared (which of the correlation and inlier terms they have); the
last is the committed law's form."""


def refit_on_tuning(runs: list[RunFixes], correlation: bool = True, inliers: bool = True
                    ) -> ConsistencyModel | None:
    """The residual scale (with the terms asked for) refitted on the tuning seeds' fixes (None
    when there are none)."""
    tune = [r for r in runs if r.tuning]
    if not tune:
        return None
    fit = fit_residual_scale(
        np.concatenate([r.nees_raw for r in tune]), np.concatenate([r.rms_px for r in tune]),
        correlation=np.concatenate([r.correlation for r in tune]) if correlation else None,
        inliers=np.concatenate([r.inliers for r in tune]) if inliers else None)
    return dataclasses.replace(DEFAULT_MODEL, **fit._asdict())


def compare_laws(runs: list[RunFixes], refit: ConsistencyModel | None = None) -> str:
    """Markdown: each law of :data:`LAWS` refitted on the tuning seeds, and every run's fixes' own
    95 % coverage under it (empty when no tuning seed is among ``runs``). ``refit``: the last
    (committed) law's refit when already computed (:func:`refit_on_tuning`'s default)."""
    rows = []
    for name, (corr, inl) in LAWS.items():
        m = refit if refit is not None and corr and inl else refit_on_tuning(runs, corr, inl)
        if m is None:
            return ""
        rows.append([name, f"`{law(m)}`"] + [
            fmt(coverage(r.nees_raw, r.rms_px, r.correlation, r.inliers, m)) for r in runs])
    return markdown_table(["law (refitted on the tuning seeds)", "constants"]
                          + [f"`{r.scenario}` {r.seed}" for r in runs], rows)


HEADER = ["scenario", "seed", "fixes", "median RMS (px)", "fixes' own 95 % coverage: no scale",
          "committed scale", "refitted scale", "median committed scale",
          "median residual correlation"]


def table(recs: list[ResidualRecord]) -> str:
    rows = [[f"`{r.scenario}`", f"{r.seed} ({r.role})", str(r.fixes), fmt(r.median_rms_px),
             fmt(r.coverage_raw), fmt(r.coverage_committed), fmt(r.coverage_refit),
             fmt(r.median_scale_committed), fmt(r.median_correlation)] for r in recs]
    return markdown_table(HEADER, rows)


def law(m: ConsistencyModel) -> str:
    """The residual scale's law of ``m``, as printed."""
    return (f"(rms / {m.rms_reference_px:.3g} px) ** {m.rms_exponent:.3g} * "
            f"exp({m.correlation_gain:.3g} c) * ({INLIER_REFERENCE} / min(inliers, "
            f"{INLIER_REFERENCE})) ** {m.inlier_exponent:.3g}")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("residual-scale", help="the vision fixes' own coverage against their "
                       "reprojection RMS, the residual scale refitted on tuning seeds (simulated)")
    add_common_arguments(p, scenarios=("alfa_turku", "lawnmower_turku"))
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    runs = collect(args.scenario, args.levels, args.seeds, args.work, config_from_args(args),
                   fresh=args.fresh)
    refit = refit_on_tuning(runs)
    recs = records(runs, refit)
    m = DEFAULT_MODEL
    print(f"\nSimulated (closed-loop fbnav replay). Committed residual scale: {law(m)}" + (
        f"; refitted on the tuning seeds: {law(refit)}" if refit is not None
        else "; no tuning seed given") + "\n")
    print(table(recs))
    laws = compare_laws(runs, refit)
    if laws:
        print("\nThe laws compared: fixes' own 95 % coverage per run under each law refitted on "
              "the tuning seeds only\n")
        print(laws)
    write_json(args.json, recs)
    return 0
