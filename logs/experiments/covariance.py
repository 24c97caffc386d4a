"""``fbnav experiment covariance``: is the robust matcher's fix covariance honest? (simulated)

Protocol (issue 3 §3). For each seed and simulator noise scale, the scenario is planned with that
seed (:func:`logs.sim.simulate.plan_simulation`), every ``every``-th frame is rendered, and the
robust matcher locates it in **open loop** with the prior replay's open loop would give: the
position is the truth plus a seeded Gaussian draw of the GPS sigma replay would assign
(``gps_horizontal_sigma_m`` of the scenario's GPS samples, ``covariance_ne = sigma^2 I``), the
attitude and height are the simulated AHRS and baro at the capture time, the ``sigma_*`` fields
are the config's ``sensors`` values. Noise scale ``s`` multiplies every simulated attitude, yaw,
airspeed and height error (:func:`logs.experiments._common.with_noise_scale`); the config's claimed
sigmas are **not** changed, so at 1.5× the localiser is told less than the truth.

Per run and pooled: coverage of the fixes' 50/95/99 % north/east ellipses (2-DoF chi-square),
per-axis NEES (north, east, yaw: mean of ``e_i^2 / P_ii``, ideal 1), median ``eph_m``, median
error, fix rate (denominator from truth: frames with >= 80 % of the true footprint on valid
imagery; a rejection there is a miss). The same fixes are scored raw and with the covariance of
:mod:`vision.localize.consistency` (its committed model, fitted only on the tuning seeds), and the
diagnosis tables bin the raw 2-D NEES by inlier count, median inlier range, refined-attitude error
and a-posteriori variance factor.

Pure parts: :func:`run_case` (spec, seed, scale -> records), :func:`summarise`, :func:`diagnose`.
The CLI only prints and writes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusion.config import FbnavConfig
from fusion.errors import InputError
from fusion.metrics import chi2_quantile_2dof
from fusion.models import gps_horizontal_sigma_m
from fusion.rotations import wrap_pi
from fusion.types import VisionFix, horizontal_sigma_m
from logs.experiments._common import (
    FrameCase,
    fmt,
    frame_cases,
    load_spec,
    markdown_table,
    prior_for,
    sensor_cases,
    timed_locate,
    with_noise_scale,
)
from logs.sim.scenario import ScenarioSpec
from logs.sim.simulate import camera_source, plan_simulation
from vision.localize.consistency import (
    DEFAULT_MODEL,
    ConsistencyModel,
    FitSample,
    effective_fraction,
    residual_correlation,
)

LEVELS = (0.50, 0.95, 0.99)


@dataclass(frozen=True, slots=True)
class CovRecord:
    """One frame of a covariance run. Errors are estimate minus truth (m, rad); ``cov`` is the
    fix's 3×3 (north, east, yaw) covariance flattened (empty without a fix); ``att_*`` the solved
    roll/pitch/height minus truth and ``att_sigma`` their marginal 1-sigma (rad, rad, m);
    ``ahrs_*`` the prior's attitude/height error; ``range_m`` the median horizontal distance of
    the inliers' ground points from the solved camera."""

    seed: int
    noise_scale: float
    index: int
    t_s: float
    eligible: bool
    fixed: bool
    reason: str
    err_n_m: float = math.nan
    err_e_m: float = math.nan
    err_yaw_rad: float = math.nan
    cov: tuple[float, ...] = ()
    inliers: int = 0
    matches: int = 0
    rms_px: float = math.nan
    residual_correlation: float = math.nan
    variance_factor: float = math.nan
    gsd_m: float = math.nan
    range_m: float = math.nan
    att_err: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    att_sigma: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    ahrs_err: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    cpu_ms: float = math.nan
    cov_full: tuple[float, ...] = ()
    pixel_cov: tuple[float, ...] = ()
    ground_ne: tuple[float, ...] = ()
    prior_sigmas: tuple[float, float, float] = (math.nan, math.nan, math.nan)

    @property
    def cov3(self) -> np.ndarray:
        return np.asarray(self.cov, dtype=float).reshape(3, 3)

    def fit_sample(self) -> FitSample:
        """What :mod:`vision.localize.consistency` needs of this fix."""
        n = int(round(math.sqrt(len(self.cov_full))))
        full = np.asarray(self.cov_full, dtype=float).reshape(n, n)
        return FitSample((self.err_n_m, self.err_e_m), full,
                         np.asarray(self.ground_ne, dtype=float).reshape(-1, 2),
                         self.prior_sigmas if n == 6 else None,
                         None if n == 6 else np.asarray(self.pixel_cov).reshape(3, 3),
                         None if n == 6 else self.cov3)


def prior_sigma_m(spec_plan: Any, config: FbnavConfig) -> float:
    """The GPS sigma replay's open loop would give its prior: median over the valid GPS samples."""
    sig = [gps_horizontal_sigma_m(g, config.gps) for g in spec_plan.sensors.gps if g.has_3d_fix]
    if not sig:
        raise InputError(f"scenario {spec_plan.spec.name}: no valid simulated GPS sample")
    return float(np.median(sig))


def run_case(spec: ScenarioSpec, seed: int, noise_scales: Sequence[float], config: FbnavConfig,
             every: int = 6, max_frames: int | None = None) -> list[CovRecord]:
    """Locate every ``every``-th frame of ``spec`` with ``seed`` at each noise scale (open loop).

    The frames (truth, appearance) are rendered once per seed; only the sensors differ between
    noise scales. Deterministic for given inputs.
    """
    from logs.replay import make_localizer

    plan0 = plan_simulation(dataclasses.replace(spec, seed=int(seed)))
    idx = list(range(0, plan0.frame_t_s.size, max(int(every), 1)))[:max_frames]
    source = camera_source(plan0)
    loc = make_localizer(dataclasses.replace(
        config, vision=dataclasses.replace(config.vision, matcher="robust", consistency=False)),
        plan0.geo_map, plan0.camera)
    images = [c.image for c in frame_cases(plan0, idx, source)]
    out: list[CovRecord] = []
    for scale in noise_scales:
        plan = with_noise_scale(plan0, float(scale))
        sigma = prior_sigma_m(plan, config)
        for c, img in zip(sensor_cases(plan, idx), images, strict=True):
            out.append(_locate_one(loc, dataclasses.replace(c, image=img), seed, float(scale),
                                   sigma, config))
    return out


def _locate_one(loc: Any, c: FrameCase, seed: int, scale: float, sigma_m: float,
                config: FbnavConfig) -> CovRecord:
    s = config.sensors
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), c.index, 3301]))
    dn, de = rng.normal(0.0, sigma_m, 2)
    prior = prior_for(c, c.true_north_m + dn, c.true_east_m + de, sigma_m,
                      math.radians(s.attitude_sigma_deg), math.radians(s.attitude_sigma_deg),
                      math.radians(s.yaw_sigma_deg), s.height_sigma_m)
    result, cpu_ms, _ = timed_locate(loc.locate, c.frame, prior)
    ahrs = (wrap_pi(c.roll_rad - c.true_roll_rad), wrap_pi(c.pitch_rad - c.true_pitch_rad),
            c.height_agl_m - c.true_height_agl_m)
    base: dict[str, Any] = dict(seed=int(seed), noise_scale=scale, index=c.index, t_s=c.t_s,
                                eligible=c.eligible, ahrs_err=ahrs, cpu_ms=cpu_ms)
    if not isinstance(result, VisionFix) or result.yaw_rad is None:
        return CovRecord(fixed=False, reason=str(getattr(result, "reason", "no_yaw")), **base)
    reg = getattr(loc, "last", None)
    extra: dict[str, Any] = {}
    if reg is not None:
        sol, inl = reg.solution, reg.inliers
        g = reg.ground_ne_m[inl]
        rng_m = np.hypot(g[:, 0] - sol.north_m, g[:, 1] - sol.east_m)
        full = sol.covariance_full
        used = np.asarray(sol.used, dtype=bool)
        corr = residual_correlation(g[used], np.asarray(sol.residuals_px)[used],
                                    DEFAULT_MODEL.correlation_m)
        extra = dict(variance_factor=sol.variance_factor, gsd_m=reg.gsd_m,
                     residual_correlation=corr,
                     range_m=float(np.median(rng_m)) if len(rng_m) else math.nan,
                     cov_full=tuple(float(v) for v in full.ravel()),
                     pixel_cov=tuple(float(v) for v in sol.covariance.ravel()),
                     ground_ne=tuple(round(float(v), 3) for v in g.ravel()),
                     prior_sigmas=(prior.sigma_roll_rad, prior.sigma_pitch_rad,
                                   prior.sigma_height_m))
        if sol.attitude_solved:
            extra["att_err"] = (wrap_pi(sol.roll_rad - c.true_roll_rad),
                                wrap_pi(sol.pitch_rad - c.true_pitch_rad),
                                sol.height_agl_m - c.true_height_agl_m)
            extra["att_sigma"] = tuple(float(math.sqrt(full[i, i])) for i in (3, 4, 5))
    q = result.quality
    return CovRecord(fixed=True, reason="fix", err_n_m=result.north_m - c.true_north_m,
                     err_e_m=result.east_m - c.true_east_m,
                     err_yaw_rad=wrap_pi(result.yaw_rad - c.true_yaw_rad),
                     cov=tuple(float(v) for v in result.covariance.ravel()), inliers=q.inliers,
                     matches=q.matches, rms_px=q.reprojection_rms_px, **extra, **base)


# --------------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CovStats:
    """Consistency figures of a set of records (see the module docstring)."""

    fixes: int
    eligible: int
    fix_rate: float
    coverage: tuple[float, float, float]
    nees_n: float
    nees_e: float
    nees_yaw: float
    nees2_mean: float
    median_eph_m: float
    median_err_m: float
    mean_err_m: float


def summarise(records: Sequence[CovRecord], covs: Sequence[np.ndarray] | None = None) -> CovStats:
    """Stats of ``records``; ``covs`` replaces the fixes' 3×3 covariances (same order as the fixes)."""
    fixes = [r for r in records if r.fixed]
    elig = [r for r in records if r.eligible]
    rate = sum(r.fixed for r in elig) / len(elig) if elig else math.nan
    if not fixes:
        nan = math.nan
        return CovStats(0, len(elig), rate, (nan, nan, nan), nan, nan, nan, nan, nan, nan, nan)
    P = np.array([r.cov3 for r in fixes]) if covs is None else np.asarray(covs, dtype=float)
    e = np.array([(r.err_n_m, r.err_e_m, r.err_yaw_rad) for r in fixes])
    n2 = nees2(e[:, :2], P[:, :2, :2])
    cov = tuple(float(np.mean(n2 <= chi2_quantile_2dof(p))) for p in LEVELS)
    diag = np.diagonal(P, axis1=1, axis2=2)
    per = np.mean(e**2 / diag, axis=0)
    eph = [horizontal_sigma_m(p[:2, :2]) for p in P]
    mag = np.hypot(e[:, 0], e[:, 1])
    return CovStats(len(fixes), len(elig), rate, (cov[0], cov[1], cov[2]), float(per[0]),
                    float(per[1]), float(per[2]), float(np.mean(n2)), float(np.median(eph)),
                    float(np.median(mag)), float(np.mean(mag)))


def nees2(err_ne: np.ndarray, cov_ne: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis north/east error per fix."""
    return np.einsum("ni,ni->n", err_ne, np.linalg.solve(cov_ne, err_ne[..., None])[..., 0])


def corrected_covs(records: Sequence[CovRecord], model: ConsistencyModel) -> list[np.ndarray]:
    """The fixes' 3×3 covariances after ``model`` (as :class:`ConsistentLocalizer` gives them)."""
    out = []
    for r in records:
        if r.fixed:
            s = r.fit_sample()
            out.append(model.covariance(s.covariance_full, s.ground_ne_m, s.attitude_sigmas,
                                        s.pixel_covariance, s.fix_covariance)
                       * model.residual_scale(r.rms_px, r.residual_correlation, r.inliers))
    return out


def diagnose(records: Sequence[CovRecord], covs: Sequence[np.ndarray] | None = None
             ) -> list[tuple[str, str, int, float, float, float, float]]:
    """Raw 2-D NEES binned by candidate error sources: ``(factor, bin, n, mean NEES/2, 95 %
    coverage, median |e| / eph, mean NEES/2 with ``covs``)``. Bins are quartiles of each factor
    over the fixes; ``covs`` (e.g. the corrected covariances, fix order) gives the last column."""
    fixes = [r for r in records if r.fixed]
    if len(fixes) < 8:
        return []
    e = np.array([(r.err_n_m, r.err_e_m) for r in fixes])
    P = np.array([r.cov3[:2, :2] for r in fixes])
    n2 = nees2(e, P)
    n2c = nees2(e, np.asarray(covs)[:, :2, :2]) if covs is not None else np.full(len(e), np.nan)
    ratio = np.hypot(e[:, 0], e[:, 1]) / np.array([horizontal_sigma_m(p) for p in P])
    att = np.array([r.att_err for r in fixes])
    sig = np.array([r.att_sigma for r in fixes])
    with np.errstate(invalid="ignore", divide="ignore"):
        att_z = np.sqrt(np.nanmean((att / sig) ** 2, axis=1))
    factors = {
        "inliers": np.array([r.inliers for r in fixes], dtype=float),
        "median inlier range m": np.array([r.range_m for r in fixes]),
        "refined attitude z (rms of roll/pitch/height err/sigma)": att_z,
        "variance factor": np.array([r.variance_factor for r in fixes]),
        "inliers' N_eff/N at L = 3 m": np.array([
            effective_fraction(np.asarray(r.ground_ne).reshape(-1, 2), 3.0) if r.ground_ne
            else math.nan for r in fixes]),
        "eph m": np.array([horizontal_sigma_m(p) for p in P]),
    }
    out = []
    q95 = chi2_quantile_2dof(0.95)
    for name, v in factors.items():
        ok = np.isfinite(v)
        if ok.sum() < 8:
            continue
        edges = np.quantile(v[ok], [0.0, 0.25, 0.5, 0.75, 1.0])
        for b in range(4):
            m = ok & (v >= edges[b]) & ((v <= edges[b + 1]) if b == 3 else (v < edges[b + 1]))
            if m.sum() == 0:
                continue
            out.append((name, f"{edges[b]:.3g}-{edges[b + 1]:.3g}", int(m.sum()),
                        float(np.mean(n2[m]) / 2.0), float(np.mean(n2[m] <= q95)),
                        float(np.median(ratio[m])), float(np.mean(n2c[m]) / 2.0)))
    return out


def attitude_consistency(records: Sequence[CovRecord]) -> dict[str, float]:
    """Mean ``(err / sigma)^2`` of the solved roll, pitch, height and of the AHRS prior inputs."""
    fixes = [r for r in records if r.fixed and math.isfinite(r.att_sigma[0])]
    if not fixes:
        return {}
    att = np.array([r.att_err for r in fixes])
    sig = np.array([r.att_sigma for r in fixes])
    ahrs = np.array([r.ahrs_err for r in fixes])
    out = {f"solved {k} NEES": float(np.mean((att[:, i] / sig[:, i]) ** 2))
           for i, k in enumerate(("roll", "pitch", "height"))}
    out.update({f"AHRS {k} rms": float(np.sqrt(np.mean(ahrs[:, i] ** 2))) * (
        180.0 / math.pi if i < 2 else 1.0) for i, k in enumerate(("roll deg", "pitch deg",
                                                                  "height m"))})
    out.update({f"solved {k} rms": float(np.sqrt(np.mean(att[:, i] ** 2))) * (
        180.0 / math.pi if i < 2 else 1.0) for i, k in enumerate(("roll deg", "pitch deg",
                                                                  "height m"))})
    return out


# --------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("covariance", help="consistency of the robust matcher's fix covariance "
                       "on tuning vs unseen seeds, at 1x / 1.5x simulator noise (simulated)")
    p.add_argument("--scenario", default="alfa_turku_perturbed",
                   help="benchmark name or scenario TOML (default alfa_turku_perturbed)")
    p.add_argument("--tune-seeds", type=int, nargs="*", default=[1, 2],
                   help="seeds the correction was fitted on (reported separately; default 1 2)")
    p.add_argument("--seeds", type=int, nargs="*", default=[3, 4, 5, 6],
                   help="unseen seeds (default 3 4 5 6)")
    p.add_argument("--noise-scale", type=float, nargs="+", default=[1.0, 1.5],
                   help="simulator noise scales (default 1.0 1.5)")
    p.add_argument("--every", type=int, default=6, help="use every N-th frame (default 6)")
    p.add_argument("--max-frames", type=int, default=None, help="at most this many frames per seed")
    p.add_argument("--config", help="run configuration TOML")
    p.add_argument("--records", help="write every record as JSON here, updated after each seed "
                   "(re-score with --from)")
    p.add_argument("--from", dest="from_records", nargs="+", metavar="JSON",
                   help="score records written earlier (one or more files) instead of running "
                   "the localiser")
    p.add_argument("--fit", action="store_true", help="also print a model refitted on the tune "
                   "seeds at noise 1.0 (to check the committed one)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from logs.commands.config_cmd import load_config_file
    from vision.localize.consistency import fit_model

    if args.every < 1:
        raise InputError(f"--every {args.every} must be >= 1")
    if args.from_records:
        records = [r for path in args.from_records for r in load_records(path)]
    else:
        config = load_config_file(args.config)
        spec = load_spec(args.scenario)
        records = []
        for seed in list(dict.fromkeys(list(args.tune_seeds) + list(args.seeds))):
            records += run_case(spec, seed, args.noise_scale, config, args.every, args.max_frames)
            print(f"seed {seed}: done", flush=True)
            if args.records:  # after every seed, so an interrupted study keeps what it measured
                Path(args.records).write_text(json.dumps([dataclasses.asdict(r) for r in records]),
                                              encoding="utf-8")
    print(report(records, args.tune_seeds, DEFAULT_MODEL))
    if args.fit:
        tune = [r.fit_sample() for r in records
                if r.fixed and r.seed in args.tune_seeds and r.noise_scale == 1.0]
        print(f"\nrefitted on tune seeds {args.tune_seeds} at noise 1.0: {fit_model(tune)}")
    return 0


def load_records(path: str) -> list[CovRecord]:
    """Records written by ``--records``."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read covariance records ({exc})") from None
    out = []
    for d in data:
        for k in ("cov", "att_err", "att_sigma", "ahrs_err", "cov_full", "pixel_cov", "ground_ne",
                  "prior_sigmas"):
            d[k] = tuple(d[k])
        out.append(CovRecord(**d))
    return out


def report(records: Sequence[CovRecord], tune_seeds: Sequence[int], model: ConsistencyModel) -> str:
    """The study's tables (markdown), raw and corrected, per run and pooled."""
    header = ["set", "seed", "noise", "fixes", "fix rate", "cov 50/95/99", "NEES N/E/yaw",
              "median eph m", "median err m", "corrected: cov 50/95/99", "corrected NEES N/E/yaw",
              "corrected median eph m"]
    rows = []
    seeds = sorted({r.seed for r in records}, key=lambda s: (s not in tune_seeds, s))
    scales = sorted({r.noise_scale for r in records})

    def row(label: str, seed: str, scale: float, rs: list[CovRecord]) -> list[str]:
        raw = summarise(rs)
        cor = summarise(rs, corrected_covs(rs, model)) if raw.fixes else raw
        return [label, seed, f"{scale:g}x", str(raw.fixes), fmt(raw.fix_rate),
                "/".join(fmt(c) for c in raw.coverage),
                "/".join(fmt(v) for v in (raw.nees_n, raw.nees_e, raw.nees_yaw)),
                fmt(raw.median_eph_m), fmt(raw.median_err_m),
                "/".join(fmt(c) for c in cor.coverage),
                "/".join(fmt(v) for v in (cor.nees_n, cor.nees_e, cor.nees_yaw)),
                fmt(cor.median_eph_m)]

    for scale in scales:
        for seed in seeds:
            rs = [r for r in records if r.seed == seed and r.noise_scale == scale]
            rows.append(row("tune" if seed in tune_seeds else "unseen", str(seed), scale, rs))
        for label, pick in (("tune", True), ("unseen", False)):
            rs = [r for r in records if r.noise_scale == scale and (r.seed in tune_seeds) == pick]
            if rs:
                rows.append(row(f"**{label} pooled**", "all", scale, rs))
    parts = ["Covariance consistency of the robust matcher's fixes (simulated; open loop, prior "
             "from truth + GPS sigma)", "", markdown_table(header, rows), ""]
    unseen = [r for r in records if r.seed not in tune_seeds]
    for scale in scales:
        rs = [r for r in unseen if r.noise_scale == scale]
        diag = diagnose(rs, corrected_covs(rs, model)) if any(r.fixed for r in rs) else []
        if diag:
            parts += [f"Diagnosis, unseen seeds, noise {scale:g}x: raw NEES by candidate error "
                      "source (ideal: NEES/2 = 1, coverage 0.95, |e|/eph ~0.8)", "",
                      markdown_table(["factor", "bin", "fixes", "NEES/2", "95 % coverage",
                                      "median |e|/eph", "corrected NEES/2"],
                                     [[a, b, str(n), fmt(x), fmt(y), fmt(z), fmt(c)]
                                      for a, b, n, x, y, z, c in diag]), ""]
        att = attitude_consistency(rs)
        if att:
            parts += [f"Refined attitude, unseen seeds, noise {scale:g}x: "
                      + ", ".join(f"{k} {fmt(v)}" for k, v in att.items()), ""]
    return "\n".join(parts)
