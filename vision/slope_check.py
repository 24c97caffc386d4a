"""Flat-ground slope check: does a solved fix's residual pattern show a slope the flat model misses?

Without a DEM, the robust solve places every map point on the flat reference plane. On sloped
ground the real points are ``u_i = u0 + s_n (g_n,i - north) + s_e (g_e,i - east)`` above it, and
the flat model leaves a systematic pixel residual that grows with range in the slope's direction.

:func:`slope_check` is a Lagrange-multiplier (score) test of the local plane ``(s_n, s_e)`` at the
flat solution. The whitened residuals ``r`` of the inliers plus three attitude/height prior rows are
regressed, linearised at the solution, on the nuisance columns (north, east, yaw; roll, pitch and
height tied to their priors — also when the solve held them fixed, since an attitude error looks
like a slope; and a free terrain offset ``u0``) and the two slope columns
``d pixel / d u_i * (Δn_i, Δe_i)``. With ``RSS_0`` / ``RSS_1`` the residual sums of squares without
and with the slope columns, ``F = ((RSS_0 - RSS_1) / 2) / (RSS_1 / (m - p))`` is F(2, m - p)
distributed on flat ground with Gaussian pixel noise (``m`` rows, ``p`` columns), whatever the
noise scale; its survival function has the closed form ``(1 + 2F / (m - p))^(-(m - p) / 2)``.

The check **warns** when the p-value is below ``alpha`` (default 1e-3: one false alarm per 1000
flat-ground fixes with Gaussian noise, tested) **and** the estimated grade is at least
``min_grade`` (default 0.05 = 2.9°: practical significance, so a fix with thousands of inliers does
not warn about a harmless 1 % grade). ``grade`` and ``azimuth_deg`` (direction of steepest ascent,
clockwise from north) are the fitted plane — a first-order estimate that the attitude priors
partly absorb (a tilted plane looks like a tilted camera), so it is usually smaller than the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError
from vision.camera import CameraModel
from vision.localize.solve import PoseSolution, _apply_lower, _whitener
from vision.terrain_solve import _pixel_cov, project_terrain

FloatArray = NDArray[np.float64]

DEFAULT_ALPHA = 1e-3
DEFAULT_MIN_GRADE = 0.05


class TerrainSlopeWarning(UserWarning):
    """Most recent flat-ground fixes show a slope the flat model cannot explain (no DEM given);
    issued once by :class:`vision.localize.terrain_localizer.SlopeMonitor`."""


@dataclass(frozen=True, slots=True)
class SlopeCheck:
    """Result of :func:`slope_check` (grade in m/m, azimuth in degrees clockwise from north)."""

    warn: bool
    grade: float
    azimuth_deg: float
    grade_ne: tuple[float, float]
    grade_sigma: float
    f_statistic: float
    p_value: float
    points: int
    detail: str


def f2_survival(f: float, dof: int) -> float:
    """``P(F > f)`` for an F(2, dof) variable (closed form)."""
    if dof <= 0:
        return 1.0
    return float((1.0 + 2.0 * max(f, 0.0) / dof) ** (-0.5 * dof))


def slope_check(
    camera: CameraModel, solution: PoseSolution, uv_px: ArrayLike, ground_ne_m: ArrayLike,
    attitude_sigmas: tuple[float, float, float], pixel_cov: ArrayLike | float = 1.0,
    alpha: float = DEFAULT_ALPHA, min_grade: float = DEFAULT_MIN_GRADE,
) -> SlopeCheck:
    """Test a flat-ground ``solution`` (on the inliers ``uv_px``, ``ground_ne_m``) for a slope.

    ``attitude_sigmas`` the prior 1-sigmas ``(roll_rad, pitch_rad, height_m)`` of the AHRS and
    barometer — needed also when the solve held the attitude fixed, because an attitude error
    looks like a slope (the test then allows for it); ``pixel_cov`` as given to the solve (scalar
    px or (N, 2, 2)). See the module docstring for the test; never raises on well-formed input.
    """
    uv = np.asarray(uv_px, dtype=float)
    g = np.asarray(ground_ne_m, dtype=float)
    if uv.ndim != 2 or uv.shape[1] != 2 or g.shape != uv.shape:
        raise InputError(f"slope check: pixels {uv.shape} and ground {g.shape} must be (N, 2)")
    if not (0.0 < alpha < 1.0 and min_grade >= 0.0):
        raise InputError(f"slope check: alpha {alpha} must be in (0, 1), min_grade >= 0")
    w = 1.0 / np.asarray(attitude_sigmas, dtype=float)
    if w.shape != (3,) or not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise InputError(f"slope check: attitude sigmas {attitude_sigmas!r} must be 3 values > 0")
    keep = solution.used if solution.used.shape == (len(uv),) else np.ones(len(uv), bool)
    S = _pixel_cov(pixel_cov, len(uv))[keep]
    uv, g = uv[keep], g[keep]
    proj, _, J = project_terrain(camera, solution.x, solution.roll_rad, solution.pitch_rad,
                                 solution.height_agl_m, g, np.zeros(len(g)), full=True)
    L = _whitener(S)
    r = _apply_lower(L, proj - uv).reshape(-1)
    Jw = _apply_lower(L, J)  # (N, 2, 6)
    d_up = -Jw[:, :, 5]  # d pixel / d u_i (the camera-to-point vector is (.., h - u_i))
    dn, de = g[:, 0] - solution.north_m, g[:, 1] - solution.east_m
    nuisance = Jw.reshape(len(g) * 2, 6)
    offset = d_up.reshape(-1, 1)
    slope = np.stack([d_up * dn[:, None], d_up * de[:, None]], axis=-1).reshape(-1, 2)
    # attitude/height prior rows. Solved: the prior values are not in the solution, but at the
    # optimum the prior residuals balance the pixel gradient, J_a^T r_px + W (a - a0) = 0, so
    # r_prior = -W^-1 J_a^T r_px. Held fixed: a = a0, r_prior = 0.
    r_prior = -(nuisance[:, 3:].T @ r) / w if solution.attitude_solved else np.zeros(3)
    prior_rows = np.zeros((3, 6))
    prior_rows[:, 3:] = np.diag(w)
    r = np.concatenate([r, r_prior])
    nuisance = np.vstack([nuisance, prior_rows])
    offset = np.vstack([offset, np.zeros((3, 1))])
    slope = np.vstack([slope, np.zeros((3, 2))])
    A = np.hstack([nuisance, offset])
    B = np.hstack([A, slope])
    m, p = B.shape
    dof = m - p
    # minus sign: a step that removes the residual solves B delta = -r
    coef1, *_ = np.linalg.lstsq(B, -r, rcond=None)
    coef0, *_ = np.linalg.lstsq(A, -r, rcond=None)
    rss1 = float(np.sum((r + B @ coef1) ** 2))
    rss0 = float(np.sum((r + A @ coef0) ** 2))
    if dof <= 0 or rss1 <= 0.0:
        return SlopeCheck(False, 0.0, 0.0, (0.0, 0.0), math.inf, 0.0, 1.0, len(g),
                          f"too few points ({len(g)}) to test for a slope")
    s2 = rss1 / dof
    f_stat = max(rss0 - rss1, 0.0) / 2.0 / s2
    p_value = f2_survival(f_stat, dof)
    s_n, s_e = float(coef1[-2]), float(coef1[-1])
    grade = math.hypot(s_n, s_e)
    try:
        cov = np.linalg.pinv(B.T @ B)[-2:, -2:] * s2
        grade_sigma = float(math.sqrt(max(float(np.linalg.eigvalsh(cov).max()), 0.0)))
    except np.linalg.LinAlgError:
        grade_sigma = math.inf
    azimuth = math.degrees(math.atan2(s_e, s_n)) % 360.0
    warn = p_value < alpha and grade >= min_grade
    detail = (f"flat-ground residuals imply a {grade:.0%} slope rising towards {azimuth:.0f} deg "
              f"(F = {f_stat:.1f}, p = {p_value:.1e}, {len(g)} inliers): the flat model is "
              "biased here; give the map a DEM" if warn else
              f"no significant slope (grade {grade:.1%}, p = {p_value:.2g})")
    return SlopeCheck(warn, grade, azimuth, (s_n, s_e), grade_sigma, f_stat, p_value, len(g),
                      detail)
