"""Evaluate a replay's MCAP against truth: error statistics, consistency (NEES / ellipse coverage),
vision fix rate and timing, plus a picture (track over the map, error with ±3σ, NEES).

Truth is either a simulator ``truth.csv`` (columns ``t_s, lat_deg, lon_deg`` and, optionally,
``footprint_valid``) or the log's own GPS as recorded on the run's ``/gps`` channel (every valid 3D
fix, also those the replay ignored after ``gps_denied_from_s``). Truth positions are converted into
the run's navigation frame (origin from the MCAP's ``frame`` metadata, pymap3d) and **linearly
interpolated in time** to each output's time; an output counts only where truth exists: inside the
truth's time span and between two truth samples at most ``max_gap_s`` apart (default three times
the median truth spacing). Errors are estimate minus truth, (north, east) metres.

Figures (:func:`evaluate` keys; ``None`` where there is nothing to compute, never NaN):

- ``horizontal_error_m`` {mean, median, p95, max}, ``error_slope_mps`` (least-squares slope of the
  error magnitude against time), ``nees_95_coverage`` / ``coverage_50`` / ``coverage_99``
  (fraction of outputs whose truth lies inside their 95 / 50 / 99 % covariance ellipse),
  ``nees_mean`` (mean of ``eᵀ C⁻¹ e``: 2 for a consistent 2-D covariance), ``median_eph_m``,
  ``duration_s`` — over the ``/nav/solution`` outputs;
- the same over the part without GPS (``after_gps_lost``, from ``gps_lost_from_s``: the last valid
  GPS fix the navigator was given) when the run went on without GPS for more than a second;
- ``vision_fix_rate``: frames with a fix / frames that could have one. With a ``footprint_valid``
  column the denominator is the truth rows with ``footprint_valid >= 0.8`` inside the span of the
  navigation outputs (each fix is matched to the nearest truth row within half a frame period);
  otherwise all localised frames (``vision_fix_rate_denominator`` says which);
- ``vision_rejected_rate`` (fixes the filter's gate rejected / fixes offered; ``None`` in open
  loop), ``vision_time_ms`` {median, p95} (from ``/timing``), ``vision_fix_error_m`` {mean, median,
  p95, max} and ``vision_nees_95_coverage`` of the fixes alone;
- ``dead_reckoning_error_m``, ``dead_reckoning_error_slope_mps``,
  ``dead_reckoning_nees_95_coverage`` when the run recorded the pure dead-reckoning solution;
- ``estimation_after_gps_lost`` (and ``dead_reckoning_estimation_after_gps_lost``): the wind and
  heading-bias estimation errors of the solutions after GPS loss, when the truth has the columns
  for them (a simulator ``truth.csv``): ``wind_error_mps`` {mean, max} of ``|w_est − w_true|``
  (the truth wind includes the gusts, which no filter state follows), and
  ``heading_bias_error_deg`` {mean, max} of ``|b_est − b_true|``. The heading-bias truth is the
  AHRS yaw error the simulator injected: the run's recorded ``/attitude`` yaw minus the truth yaw
  (``yaw_deg``, interpolated to the attitude times), averaged over a centred
  ``BIAS_TRUTH_WINDOW_S`` window so the AHRS white noise (which the filter does not estimate)
  averages out and only the slowly drifting part (the bias) remains.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.metrics import (
    chi2_quantile_2dof,
    ellipse_coverage,
    error_slope_mps,
    horizontal_error_stats,
    nees,
)
from logs import mcap_io as ch

FloatArray = NDArray[np.float64]
USABLE_FOOTPRINT = 0.8
BIAS_TRUTH_WINDOW_S = 10.0
"""Centred averaging window (s) of the AHRS yaw error that serves as heading-bias truth: 2.5° white
noise at 10 Hz averages to about 0.25° over it, while a 1°/min random walk changes by ~0.4°."""


@dataclass(frozen=True, slots=True, eq=False)
class Truth:
    """Truth positions over time: ``t_s`` (boot s, increasing), lat/lon (deg), optional footprint."""

    t_s: FloatArray
    lat_deg: FloatArray
    lon_deg: FloatArray
    footprint_valid: FloatArray | None
    source: str
    wind_ne_mps: FloatArray | None = None
    """(N, 2) truth wind (air-mass velocity, m/s) at ``t_s``, when the truth has it."""
    yaw_rad: FloatArray | None = None
    """Truth yaw (rad, unwrapped) at ``t_s``, when the truth has it."""


@dataclass(frozen=True, slots=True, eq=False)
class _Track:
    """Outputs of one channel: times, (N, 2) NE positions, (N, 2, 2) covariances."""

    t_s: FloatArray
    ne: FloatArray
    cov: FloatArray
    eph_m: FloatArray
    extra: dict[str, Any]


def load_truth_csv(path: str | Path) -> Truth:
    """A ``truth.csv`` (``t_s, lat_deg, lon_deg[, footprint_valid, wind_n_mps, wind_e_mps,
    yaw_deg]``); one-line InputError if bad."""
    p = Path(path)
    try:
        with p.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise InputError(f"{p}: cannot read truth ({exc.strerror})") from None
    if not rows or not {"t_s", "lat_deg", "lon_deg"} <= set(rows[0]):
        raise InputError(f"{p}: truth needs columns t_s, lat_deg, lon_deg")
    try:
        cols = {k: np.array([float(r[k]) for r in rows]) for k in ("t_s", "lat_deg", "lon_deg")}
        fp = (np.array([float(r["footprint_valid"]) for r in rows])
              if "footprint_valid" in rows[0] else None)
        wind = (np.array([[float(r["wind_n_mps"]), float(r["wind_e_mps"])] for r in rows])
                if {"wind_n_mps", "wind_e_mps"} <= set(rows[0]) else None)
        yaw = (np.unwrap(np.radians([float(r["yaw_deg"]) for r in rows]))
               if "yaw_deg" in rows[0] else None)
    except (TypeError, ValueError):
        raise InputError(f"{p}: truth has a non-numeric value") from None
    if not all(np.all(np.isfinite(v)) for v in cols.values()) or np.any(np.diff(cols["t_s"]) <= 0):
        raise InputError(f"{p}: truth times must be finite and increasing, positions finite")
    if any(v is not None and not np.all(np.isfinite(v)) for v in (wind, yaw)):
        raise InputError(f"{p}: truth wind / yaw columns must be finite")
    return Truth(cols["t_s"], cols["lat_deg"], cols["lon_deg"], fp, str(p), wind, yaw)


def truth_from_gps(mcap_path: str | Path, max_h_acc_m: float | None = None) -> Truth:
    """The log's own GPS from the run's ``/gps`` channel: valid 3D fixes (all, used or ignored)."""
    meta = ch.read_metadata(mcap_path).get("config", {})
    limit = max_h_acc_m if max_h_acc_m is not None else float(meta.get("gps.max_h_acc_m", "10"))
    min_fix = int(meta.get("gps.min_fix_type", "3"))
    rows = []
    for m in ch.read_messages(mcap_path, [ch.GPS], allow_truncated=True):
        g = m.decode()
        h = g.get("h_acc_m")
        if g["fix_type"] >= min_fix and (g["lat_deg"], g["lon_deg"]) != (0.0, 0.0) and (
                h is None or h <= limit):
            rows.append((g["t_s"], g["lat_deg"], g["lon_deg"]))
    rows = sorted(set(rows))
    if len(rows) < 2:
        raise InputError(f"{mcap_path}: fewer than two valid GPS fixes to use as truth")
    a = np.array(rows, dtype=float)
    return Truth(a[:, 0], a[:, 1], a[:, 2], None, f"{mcap_path} /gps")


def run_frame(mcap_path: str | Path) -> LocalTangentPlane:
    """The run's navigation frame from its ``frame`` metadata."""
    meta = ch.read_metadata(mcap_path).get("frame")
    if meta is None:
        raise InputError(f"{mcap_path}: no 'frame' metadata (not an fbnav replay?)")
    return LocalTangentPlane(float(meta["origin_lat_deg"]), float(meta["origin_lon_deg"]),
                             float(meta["origin_h_m"]))


def gps_lost_from_s(mcap_path: str | Path) -> float | None:
    """Time of the last valid GPS fix the navigator was given, if solutions go on > 1 s after it.

    This is where the run lost GPS (denied by the replay config, or absent from the log).
    """
    last_fix = -math.inf
    for m in ch.read_messages(mcap_path, [ch.GPS], allow_truncated=True):
        g = m.decode()
        if g["used"] and g["fix_type"] >= 3 and (g["lat_deg"], g["lon_deg"]) != (0.0, 0.0):
            last_fix = max(last_fix, g["t_s"])
    last_sol = max((m.t_s for m in ch.read_messages(mcap_path, [ch.NAV_SOLUTION],
                                                     allow_truncated=True)), default=-math.inf)
    return last_fix if math.isfinite(last_fix) and last_sol > last_fix + 1.0 else None


def truth_at(truth: Truth, ltp: LocalTangentPlane, t_s: FloatArray,
             max_gap_s: float | None = None) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Truth NE (m) interpolated at ``t_s`` and the mask of times where truth exists."""
    n, e, _ = ltp.ned_from_geodetic(truth.lat_deg, truth.lon_deg)
    tt = truth.t_s
    gap = max_gap_s if max_gap_s is not None else 3.0 * float(np.median(np.diff(tt)))
    t = np.asarray(t_s, dtype=float)
    k = np.clip(np.searchsorted(tt, t), 1, tt.size - 1)
    ok = (t >= tt[0]) & (t <= tt[-1]) & (tt[k] - tt[k - 1] <= gap + 1e-9)
    ne = np.column_stack([np.interp(t, tt, n), np.interp(t, tt, e)])
    return ne, ok


def _track(mcap_path: str | Path, topic: str) -> _Track | None:
    rows = [m.decode() for m in ch.read_messages(mcap_path, [topic], allow_truncated=True)]
    if not rows:
        return None
    t = np.array([r["t_s"] for r in rows], dtype=float)
    ne = np.array([[r["north_m"], r["east_m"]] for r in rows], dtype=float)
    if topic == ch.VISION_FIX_INFO:
        cov = []
        for r in rows:
            c = np.array(r["covariance"], dtype=float)
            d = int(round(math.sqrt(c.size)))
            cov.append(c.reshape(d, d)[:2, :2])
        covs = np.array(cov)
    else:
        covs = np.array([np.reshape(r["covariance_ne"], (2, 2)) for r in rows], dtype=float)
    eph = np.array([r["eph_m"] for r in rows], dtype=float)
    extra = {k: [r.get(k) for r in rows] for k in ("mode", "fused", "rejected", "frame_index",
                                                    "wind_n_mps", "wind_e_mps",
                                                    "heading_bias_rad")}
    order = np.argsort(t, kind="stable")
    return _Track(t[order], ne[order], covs[order], eph[order],
                  {k: [v[i] for i in order] for k, v in extra.items()})


def solution_errors(mcap_path: str | Path, truth: str | Path | Truth, topic: str = ch.NAV_SOLUTION,
                    max_gap_s: float | None = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(t_s, error_ne, cov_ne)`` of a recorded solution channel where truth exists.

    ``error_ne`` (N, 2) is estimate minus truth (m), ``cov_ne`` (N, 2, 2) the recorded covariance;
    for time-resolved studies (e.g. ``fbnav experiment map-gap``).
    """
    path = Path(mcap_path)
    tr = _resolve_truth(path, truth)
    track = _track(path, topic)
    if track is None:
        raise InputError(f"{path}: nothing recorded on {topic}")
    truth_ne, ok = truth_at(tr, run_frame(path), track.t_s, max_gap_s)
    return track.t_s[ok], (track.ne - truth_ne)[ok], track.cov[ok]


def _error_figures(track: _Track | None, truth: Truth, ltp: LocalTangentPlane,
                   max_gap_s: float | None, mask: NDArray[np.bool_] | None = None
                   ) -> dict[str, Any]:
    """Error stats, slope, coverage of ``track`` where truth exists (None figures when empty)."""
    empty = {"horizontal_error_m": None, "error_slope_mps": None, "nees_95_coverage": None,
             "coverage_50": None, "coverage_99": None, "nees_mean": None, "median_eph_m": None,
             "count": 0, "duration_s": None}
    if track is None:
        return empty
    truth_ne, ok = truth_at(truth, ltp, track.t_s, max_gap_s)
    if mask is not None:
        ok &= mask
    if not np.any(ok):
        return empty
    err = track.ne[ok] - truth_ne[ok]
    cov = ellipse_coverage(err, track.cov[ok])
    t = track.t_s[ok]
    return {
        "horizontal_error_m": horizontal_error_stats(err).as_dict(),
        "error_slope_mps": error_slope_mps(t, np.hypot(err[:, 0], err[:, 1])),
        "nees_95_coverage": cov[0.95], "coverage_50": cov[0.5], "coverage_99": cov[0.99],
        "nees_mean": float(np.mean(nees(err, track.cov[ok]))),
        "median_eph_m": float(np.median(track.eph_m[ok])), "count": int(ok.sum()),
        "duration_s": float(t[-1] - t[0]),
    }


def _percentiles(values: list[float]) -> dict[str, float] | None:
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return None
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}


def _resolve_truth(mcap_path: str | Path, truth: str | Path | Truth | None) -> Truth:
    if isinstance(truth, Truth):
        return truth
    if truth is None or str(truth) == "gps":
        return truth_from_gps(mcap_path)
    return load_truth_csv(truth)


def evaluate(mcap_path: str | Path, truth: str | Path | Truth | None = None, *,
             max_gap_s: float | None = None) -> dict[str, Any]:
    """The evaluation figures of a replay (module docstring); ``truth`` None / "gps": log GPS.

    Reads truncated (killed) recordings too, and then sets ``"recovered": true``.
    """
    path = Path(mcap_path)
    if not path.is_file():
        raise InputError(f"{path}: MCAP file not found")
    tr = _resolve_truth(path, truth)
    ltp = run_frame(path)
    nav = _track(path, ch.NAV_SOLUTION)
    if nav is None:
        raise InputError(f"{path}: no navigation solutions recorded (/nav/solution is empty)")
    out: dict[str, Any] = {"truth_source": tr.source, "recovered": not ch.is_complete(path)}
    main = _error_figures(nav, tr, ltp, max_gap_s)
    out.update({k: main[k] for k in ("horizontal_error_m", "error_slope_mps", "nees_95_coverage",
                                      "coverage_50", "coverage_99", "nees_mean", "median_eph_m")})
    out["solutions_with_truth"] = main["count"]
    out["duration_s"] = float(nav.t_s[-1] - nav.t_s[0])
    modes = nav.extra["mode"]
    out["mode_fraction"] = {m: modes.count(m) / len(modes) for m in sorted(set(modes))}
    config = ch.read_metadata(path).get("config", {})
    denied = float(config.get("replay.gps_denied_from_s", "inf"))
    out["gps_denied_from_s"] = denied if math.isfinite(denied) else None
    lost = gps_lost_from_s(path)
    out["gps_lost_from_s"] = lost
    if lost is not None:
        out["after_gps_lost"] = _error_figures(nav, tr, ltp, max_gap_s, nav.t_s > lost)
    out.update(_vision_figures(path, tr, ltp, nav, max_gap_s))
    dr = _track(path, ch.DR_SOLUTION)
    if dr is not None:
        d = _error_figures(dr, tr, ltp, max_gap_s)
        out["dead_reckoning_error_m"] = d["horizontal_error_m"]
        out["dead_reckoning_error_slope_mps"] = d["error_slope_mps"]
        out["dead_reckoning_nees_95_coverage"] = d["nees_95_coverage"]
        if lost is not None:
            d = _error_figures(dr, tr, ltp, max_gap_s, dr.t_s > lost)
            out["dead_reckoning_after_gps_lost_error_m"] = d["horizontal_error_m"]
            out["dead_reckoning_after_gps_lost_slope_mps"] = d["error_slope_mps"]
    if lost is not None:
        bias_truth = heading_bias_truth(path, tr)
        out["estimation_after_gps_lost"] = estimation_errors(nav, tr, bias_truth, lost)
        if dr is not None:
            out["dead_reckoning_estimation_after_gps_lost"] = estimation_errors(
                dr, tr, bias_truth, lost)
    return ch.clean_json(out)


def heading_bias_truth(mcap_path: str | Path, truth: Truth,
                       window_s: float = BIAS_TRUTH_WINDOW_S) -> tuple[FloatArray, FloatArray] | None:
    """``(t_s, bias_rad)``: the AHRS yaw error the run saw (module docstring), or ``None``.

    ``None`` when the truth has no yaw or the run recorded no ``/attitude``. The recorded AHRS yaw
    minus the truth yaw interpolated to the attitude times, wrapped, then a centred moving mean
    over ``window_s`` (only attitude samples inside the truth's time span count).
    """
    if truth.yaw_rad is None:
        return None
    rows = [m.decode() for m in ch.read_messages(mcap_path, [ch.ATTITUDE], allow_truncated=True)]
    if not rows:
        return None
    t = np.array([r["t_s"] for r in rows], dtype=float)
    yaw = np.array([r["yaw_rad"] for r in rows], dtype=float)
    inside = (t >= truth.t_s[0]) & (t <= truth.t_s[-1])
    if inside.sum() < 2:
        return None
    t, yaw = t[inside], yaw[inside]
    err = np.angle(np.exp(1j * (yaw - np.interp(t, truth.t_s, truth.yaw_rad))))
    # Centred moving mean on the (possibly uneven) attitude times, via cumulative sums.
    csum = np.concatenate([[0.0], np.cumsum(err)])
    lo = np.searchsorted(t, t - 0.5 * window_s, side="left")
    hi = np.searchsorted(t, t + 0.5 * window_s, side="right")
    return t, (csum[hi] - csum[lo]) / (hi - lo)


def _abs_stats(values: FloatArray) -> dict[str, float] | None:
    return None if values.size == 0 else {"mean": float(values.mean()), "max": float(values.max())}


def estimation_errors(track: _Track, truth: Truth, bias_truth: tuple[FloatArray, FloatArray] | None,
                      after_s: float) -> dict[str, Any]:
    """Wind (m/s) and heading-bias (deg) errors of ``track``'s outputs after ``after_s``.

    ``wind_error_mps`` / ``heading_bias_error_deg``: {mean, max} of the error magnitude, ``None``
    when the truth lacks the columns (or the track the fields). Only outputs inside the truth's
    time span count.
    """
    t = track.t_s
    sel = (t > after_s) & (t >= truth.t_s[0]) & (t <= truth.t_s[-1])
    out: dict[str, Any] = {"wind_error_mps": None, "heading_bias_error_deg": None,
                           "count": int(sel.sum())}
    wn, we, b = (track.extra[k] for k in ("wind_n_mps", "wind_e_mps", "heading_bias_rad"))
    if truth.wind_ne_mps is not None and None not in wn and None not in we:
        est = np.column_stack([np.array(wn, dtype=float), np.array(we, dtype=float)])[sel]
        tw = np.column_stack([np.interp(t[sel], truth.t_s, truth.wind_ne_mps[:, k])
                              for k in (0, 1)])
        out["wind_error_mps"] = _abs_stats(np.hypot(*(est - tw).T))
    if bias_truth is not None and None not in b:
        tb, vb = bias_truth
        ok = sel & (t >= tb[0]) & (t <= tb[-1])
        err = np.array(b, dtype=float)[ok] - np.interp(t[ok], tb, vb)
        out["heading_bias_error_deg"] = _abs_stats(np.degrees(np.abs(np.angle(np.exp(1j * err)))))
    return out


def _vision_figures(path: Path, tr: Truth, ltp: LocalTangentPlane, nav: _Track,
                    max_gap_s: float | None) -> dict[str, Any]:
    fixes = _track(path, ch.VISION_FIX_INFO)
    no_fix = [m.decode() for m in ch.read_messages(path, [ch.VISION_NO_FIX], allow_truncated=True)]
    timing = [m.decode() for m in ch.read_messages(path, [ch.TIMING], allow_truncated=True)]
    n_fix = 0 if fixes is None else int(fixes.t_s.size)
    out: dict[str, Any] = {"vision_fixes": n_fix, "vision_no_fixes": len(no_fix)}
    reasons: dict[str, int] = {}
    for r in no_fix:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    out["vision_no_fix_reasons"] = dict(sorted(reasons.items()))
    if tr.footprint_valid is not None:
        span = (tr.t_s >= nav.t_s[0]) & (tr.t_s <= nav.t_s[-1])
        usable = span & (tr.footprint_valid >= USABLE_FOOTPRINT)
        has_fix = np.zeros(tr.t_s.size, dtype=bool)
        if fixes is not None:
            half = 0.5 * float(np.median(np.diff(tr.t_s)))
            k = np.clip(np.searchsorted(tr.t_s, fixes.t_s), 1, tr.t_s.size - 1)
            nearest = np.where(np.abs(tr.t_s[k - 1] - fixes.t_s) <= np.abs(tr.t_s[k] - fixes.t_s),
                               k - 1, k)
            close = np.abs(tr.t_s[nearest] - fixes.t_s) <= half
            has_fix[nearest[close]] = True
        n_usable = int(usable.sum())
        out["vision_fix_rate"] = float((has_fix & usable).sum() / n_usable) if n_usable else None
        out["vision_fix_rate_denominator"] = f"truth frames with footprint_valid >= {USABLE_FOOTPRINT}"
        out["usable_frames"] = n_usable
    else:
        total = n_fix + len(no_fix)
        out["vision_fix_rate"] = n_fix / total if total else None
        out["vision_fix_rate_denominator"] = "localised frames (no footprint truth)"
    fused = [] if fixes is None else [f for f in fixes.extra["fused"] if f is not None]
    rejected = [] if fixes is None else [r for r in fixes.extra["rejected"] if r is not None]
    out["vision_rejected_rate"] = (sum(bool(r) for r in rejected) / len(fused)) if fused else None
    out["vision_time_ms"] = _percentiles([r.get("localizer_ms") for r in timing
                                          if r.get("kind") == "frame"])
    v = _error_figures(fixes, tr, ltp, max_gap_s)
    out["vision_fix_error_m"] = v["horizontal_error_m"]
    out["vision_nees_95_coverage"] = v["nees_95_coverage"]
    out["vision_median_eph_m"] = v["median_eph_m"]
    return out


# --------------------------------------------------------------------------------------------------
# Picture
# --------------------------------------------------------------------------------------------------


def _ellipse_xy(mean_ne: FloatArray, cov_ne: FloatArray, chi2: float) -> FloatArray:
    """(east, north) outline of the ``chi2`` ellipse of a 2×2 NE covariance."""
    w, v = np.linalg.eigh(cov_ne)
    a = np.linspace(0.0, 2.0 * math.pi, 48)
    pts = (v @ (np.sqrt(np.maximum(w, 0.0) * chi2)[:, None] * np.vstack([np.cos(a), np.sin(a)])))
    return np.column_stack([mean_ne[1] + pts[1], mean_ne[0] + pts[0]])


def plot(mcap_path: str | Path, truth: str | Path | Truth | None, out_png: str | Path, *,
         geo_map: Any = None, max_gap_s: float | None = None, n_ellipses: int = 25) -> Path:
    """Write the evaluation picture: track over the map with 95 % covariance ellipses, error vs
    time with the ±3σ envelope (3 × eph), NEES vs time with its 95 % bound. Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(mcap_path)
    tr = _resolve_truth(path, truth)
    ltp = run_frame(path)
    nav = _track(path, ch.NAV_SOLUTION)
    if nav is None:
        raise InputError(f"{path}: no navigation solutions recorded")
    fixes = _track(path, ch.VISION_FIX_INFO)
    dr = _track(path, ch.DR_SOLUTION)
    n, e, _ = ltp.ned_from_geodetic(tr.lat_deg, tr.lon_deg)
    fig = plt.figure(figsize=(13, 7), dpi=100)
    grid = fig.add_gridspec(2, 2, width_ratios=(1.1, 1.0))
    ax_map, ax_err, ax_nees = fig.add_subplot(grid[:, 0]), fig.add_subplot(grid[0, 1]), \
        fig.add_subplot(grid[1, 1])
    pts = np.vstack([nav.ne, np.column_stack([n, e])])
    lo, hi = pts.min(axis=0) - 60.0, pts.max(axis=0) + 60.0
    if geo_map is not None:
        gsd = max(float(np.max(hi - lo)) / 1200.0, geo_map.gsd_m)
        crop = geo_map.ground_crop(lo[0], hi[0], lo[1], hi[1], gsd)
        img = crop.image[..., ::-1].copy()
        img[~crop.valid] = 200
        ax_map.imshow(img, extent=(lo[1], lo[1] + img.shape[1] * gsd, hi[0] - img.shape[0] * gsd,
                                   hi[0]), origin="upper", interpolation="bilinear")
    ax_map.plot(e, n, "-", color="lime", lw=1.5, label="truth")
    ax_map.plot(nav.ne[:, 1], nav.ne[:, 0], "-", color="red", lw=1.2, label="fbnav")
    if dr is not None:
        ax_map.plot(dr.ne[:, 1], dr.ne[:, 0], "--", color="orange", lw=1.0,
                    label="dead reckoning")
    if fixes is not None:
        ax_map.plot(fixes.ne[:, 1], fixes.ne[:, 0], ".", color="cyan", ms=4, label="vision fixes")
    chi95 = chi2_quantile_2dof(0.95)
    for i in np.linspace(0, nav.t_s.size - 1, min(n_ellipses, nav.t_s.size)).astype(int):
        xy = _ellipse_xy(nav.ne[i], nav.cov[i], chi95)
        ax_map.plot(xy[:, 0], xy[:, 1], "-", color="yellow", lw=0.8)
    ax_map.set(xlabel="east (m)", ylabel="north (m)", title="track, 95 % ellipses (yellow)",
               aspect="equal", xlim=(lo[1], hi[1]), ylim=(lo[0], hi[0]))
    ax_map.legend(loc="upper right", fontsize=8)
    truth_ne, ok = truth_at(tr, ltp, nav.t_s, max_gap_s)
    err = nav.ne - truth_ne
    mag = np.where(ok, np.hypot(err[:, 0], err[:, 1]), np.nan)
    ax_err.plot(nav.t_s, mag, "-", color="red", lw=1.0, label="|error|")
    ax_err.fill_between(nav.t_s, 0.0, 3.0 * nav.eph_m, color="red", alpha=0.15,
                        label="±3σ (3 × eph)")
    if dr is not None:
        dr_ne, dr_ok = truth_at(tr, ltp, dr.t_s, max_gap_s)
        ax_err.plot(dr.t_s, np.where(dr_ok, np.hypot(*(dr.ne - dr_ne).T), np.nan), "--",
                    color="orange", lw=1.0, label="dead reckoning |error|")
    ax_err.set(ylabel="horizontal error (m)", title="error vs time")
    ax_err.legend(fontsize=8)
    nees_v = np.full(nav.t_s.size, np.nan)
    if np.any(ok):
        nees_v[ok] = nees(err[ok], nav.cov[ok])
    ax_nees.semilogy(nav.t_s, np.maximum(nees_v, 1e-3), "-", color="purple", lw=1.0, label="NEES")
    ax_nees.axhline(chi95, color="k", ls="--", lw=0.8, label="95 % bound (5.99)")
    ax_nees.set(xlabel="boot time (s)", ylabel="NEES (2 dof)", title="consistency")
    ax_nees.legend(fontsize=8)
    lost = gps_lost_from_s(path)
    if lost is not None:
        for ax in (ax_err, ax_nees):
            ax.axvline(lost, color="grey", ls=":", lw=1.0)
        ax_err.annotate("GPS lost", (lost, 0.95), xycoords=("data", "axes fraction"),
                        fontsize=8, color="grey")
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
