"""A-posteriori consistency correction of the robust matcher's fix covariance.

Why. ``fbnav experiment covariance`` (``logs/experiments/covariance.py``, results in
``docs/experiments.md``) finds the robust matcher's north/east ellipses too small under appearance
change while its pixel residuals are *smaller* than the pixel noise model predicts (the solve's
a-posteriori variance factor ``chi2 / (2N - dof)`` is below 1 on almost every fix, so the existing
residual scaling never acts). Small residuals with large pose errors is the signature of
**correlated feature errors**: the scene change between the map and the camera (the simulator's
parallax displacement field has a ~3 m correlation length and is strongest exactly in the textured
areas where ORB finds its keypoints; real seasonal/building changes behave alike) moves nearby
keypoints together. The least-squares solve treats N inliers as N independent measurements, so its
information is too large by about ``N / N_eff``, where ``N_eff`` is the effective number of
independent ones.

Model. With a Gaussian correlation ``rho(d) = exp(-d^2 / (2 L^2))`` between the ground errors of
two inliers ``d`` metres apart, the mean of N equally weighted errors has the variance of
``N_eff = N^2 / sum_ij rho(d_ij)`` independent ones (:func:`effective_fraction`). The correction
keeps the solve's geometry and its attitude/height priors and scales only the image's part of the
information:

    info_px = inv(covariance_full) - D          (D = diag(0, 0, 0, 1/sigma_roll^2, 1/sigma_pitch^2,
                                                  1/sigma_height^2) when the attitude was solved)
    info'   = info_px / k + D,   k = max(alpha N / N_eff, 1)
    P'      = inv(info')[:3, :3]                 over (north_m, east_m, yaw_rad)

With the attitude held fixed (3×3 solve), ``P' = P + (k - 1) P_px`` with ``P_px`` the solve's
pixel-only covariance (the attitude inflation is kept as it was). ``alpha`` is a residual global
factor; clamping ``k`` at 1 (:func:`inflation`) means this correction never makes a fix more
confident than the solve claimed (the residual scale below can, for fixes with small residuals,
which were conservative). ``L`` and ``alpha`` are the only parameters; they were fitted
by maximum likelihood of the north/east errors on the **tuning seeds only** (:func:`fit_model`;
seeds, scenario and command in :data:`DEFAULT_MODEL`'s comment) and checked on unseen seeds.

Residual scale (session 7, ``vision.residual_scale``). After that correction the fixes were
still overconfident where their inliers' reprojection RMS is large and conservative where it is
small: on the closed-loop tuning runs (ALFA seed 101 at every appearance level, the lawnmower
seed 202 at ``perturbed`` and ``hard``) the median NEES rose about in proportion to the RMS
(0.23 of its chi-square median at 1–2 px, 1.0 at 3–4 px, 1.8 above 6 px). So each corrected
covariance is multiplied by ``(rms / rms_reference_px) ** rms_exponent`` (clipped to
:data:`RESIDUAL_SCALE_LIMITS`), fitted by :func:`fit_residual_scale` (a 95 % quantile regression)
on those tuning runs' fixes only; ``fbnav experiment residual-scale`` re-scores it on any runs
and refits it on the tuning seeds as a check (docs/results.md).

Residual correlation and inlier count (session 8). The correlated-feature correction assumes
the errors of nearby inliers are correlated on every frame; on unchanged imagery they are not,
and there the fixes were 3-5 times conservative (``same``: many inliers, independent errors) while
at ``hard`` (few inliers, correlated errors) they stayed overconfident. Two observables tell the
regimes apart: the inlier count and :func:`pair_statistics`' residual correlation ``c`` (the share
of the residual variance that inliers within ``L`` share, measured in the same sweep over close
pairs as ``N_eff``; each corrected fix carries it as ``FixQuality.residual_correlation``, recorded
in ``/vision/fix_info``). The residual scale is therefore the three-term law
``(rms / r) ** p * exp(g c) * (100 / min(inliers, 100)) ** q``, all four constants fitted
together by :func:`fit_residual_scale` on the tuning runs (:data:`DEFAULT_MODEL`;
docs/results.md, *The fixes' residual scale*).

Use: :class:`ConsistentLocalizer` wraps a :class:`~vision.localize.robust.RobustLocalizer` (it
reads the registration the localiser keeps in ``last``); :meth:`ConsistencyModel.correct` does
the same for one fix. Frames and units of ``docs/conventions.md`` (NED metres, radians).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError
from fusion.localizer import Localizer, LocalizerPrior
from fusion.types import CameraFrame, NoFix, VisionFix
from vision.localize.kernels import residual_pair_sums

FloatArray = NDArray[np.float64]

CUTOFF_SIGMAS = 5.0
"""Pairs further apart than this many ``L`` are ignored (``rho`` < 4e-6)."""


def effective_fraction(ground_ne_m: ArrayLike, correlation_m: float) -> float:
    """``N_eff / N`` of points whose errors correlate as ``exp(-d^2 / (2 L^2))`` (1 when L = 0).

    ``ground_ne_m`` (N, 2) metres. ``N_eff = N^2 / sum_ij rho(d_ij)``; the result is in (0, 1].
    Only pairs within ``CUTOFF_SIGMAS * L`` count (the compiled sweep along north of
    :func:`pair_statistics`, here without residuals): the cost grows with the number of close
    pairs, not with ``N^2``.
    """
    g = np.asarray(ground_ne_m, dtype=float).reshape(-1, 2)
    if not (math.isfinite(correlation_m) and correlation_m >= 0.0):
        raise InputError(f"consistency: correlation length {correlation_m} m must be >= 0")
    n = len(g)
    if n <= 1 or correlation_m == 0.0:
        return 1.0
    if not np.all(np.isfinite(g)):
        raise InputError("consistency: ground points contain NaN or inf")
    return pair_statistics(g, np.zeros_like(g), np.zeros(n, dtype=bool), correlation_m)[0]


MIN_PAIR_WEIGHT = 1.0
""":func:`residual_correlation` needs at least this much pair weight ``sum rho^2`` (about one pair
of inliers closer than ``L``); with less it is not measured (NaN)."""


def pair_statistics(ground_ne_m: ArrayLike, residuals_px: ArrayLike, used: ArrayLike | None,
                    correlation_m: float) -> tuple[float, float]:
    """``(N_eff / N, c)`` of one registration's inliers in one sweep over their close pairs:
    :func:`effective_fraction` of all ``ground_ne_m`` (N, 2) m, and the residual correlation of
    the ``used`` ones (default all) with residuals ``residuals_px`` (N, 2) px — the share of
    the residual variance that nearby inliers share: the least-squares ``c`` of ``r_i . r_j ~ c
    rho(d_ij) mean|r|^2`` over pairs ``i < j`` (``rho(d) = exp(-d^2 / (2 L^2))`` of their ground
    distance, pairs within ``CUTOFF_SIGMAS * L``).

    ``c`` is about 0 when the feature errors are independent (keypoint localisation on unchanged
    imagery) and towards 1 when nearby keypoints move together (appearance change: the module
    docstring's correlated errors, which the pose absorbs, so the RMS alone cannot show them);
    it can be negative by chance. It is NaN when not measurable: L = 0, fewer than two used
    points, pair weight ``sum rho^2`` below :data:`MIN_PAIR_WEIGHT`, or zero residuals.
    """
    g = np.asarray(ground_ne_m, dtype=float).reshape(-1, 2)
    r = np.asarray(residuals_px, dtype=float).reshape(-1, 2)
    n = len(g)
    if len(r) != n:
        raise InputError(f"consistency: {n} ground points for {len(r)} residuals")
    u = np.ones(n, dtype=bool) if used is None else np.asarray(used, dtype=bool).reshape(-1)
    if len(u) != n:
        raise InputError(f"consistency: {n} ground points for {len(u)} used flags")
    if not (math.isfinite(correlation_m) and correlation_m >= 0.0):
        raise InputError(f"consistency: correlation length {correlation_m} m must be >= 0")
    if not np.all(np.isfinite(g)):
        raise InputError("consistency: ground points contain NaN or inf")
    u = u & np.all(np.isfinite(r), axis=1)
    ru = np.where(u[:, None], r, 0.0)
    m2 = float(np.sum(ru * ru)) / max(int(u.sum()), 1)
    if n <= 1 or correlation_m == 0.0:
        return 1.0, math.nan
    order = np.argsort(g[:, 0], kind="stable")
    s_rho, s_rr, s_rho2 = residual_pair_sums(
        np.ascontiguousarray(g[order, 0]), np.ascontiguousarray(g[order, 1]),
        np.ascontiguousarray(ru[order, 0]), np.ascontiguousarray(ru[order, 1]),
        np.ascontiguousarray(u[order]), float(correlation_m), CUTOFF_SIGMAS * float(correlation_m))
    fraction = float(min(1.0, n / (n + 2.0 * s_rho)))
    if int(u.sum()) < 2 or not m2 > 0.0 or not s_rho2 >= MIN_PAIR_WEIGHT:
        return fraction, math.nan
    return fraction, float(s_rr / s_rho2 / m2)


def residual_correlation(ground_ne_m: ArrayLike, residuals_px: ArrayLike,
                         correlation_m: float) -> float:
    """The residual correlation ``c`` of inliers at ``ground_ne_m`` (N, 2) m with residuals
    ``residuals_px`` (N, 2) px (:func:`pair_statistics`; NaN where not measurable)."""
    return pair_statistics(ground_ne_m, residuals_px, None, correlation_m)[1]


INLIER_REFERENCE = 100
"""The residual scale's inlier term is ``(INLIER_REFERENCE / min(inliers, INLIER_REFERENCE)) **
q``: it inflates fixes with fewer inliers and is 1 from this count up (a fixed reference, so that
``rms_reference_px`` carries the law's intercept). It never shrinks a fix for having many
inliers: across appearance levels many inliers go with small errors (unchanged imagery), but
within a level they do not (at ``perturbed`` the fixes with the most inliers were the
overconfident ones, session 8)."""


def clipped_correlation(correlation: float) -> float:
    """The residual correlation the scale uses: clipped to [0, 1]; NaN (not measured) -> 1."""
    return 1.0 if not math.isfinite(correlation) else min(max(float(correlation), 0.0), 1.0)


RESIDUAL_SCALE_LIMITS = (0.25, 10.0)
"""The residual scale (:meth:`ConsistencyModel.residual_scale`) is clipped to this range: outside
the fitted data's RMS range an extrapolated power law is not evidence."""


@dataclass(frozen=True, slots=True)
class ConsistencyModel:
    """Correlated-feature-error correction (module docstring): ``correlation_m`` = L (m),
    ``alpha`` the residual global variance factor (>= 1 means inflate); ``rms_reference_px``,
    ``rms_exponent``, ``correlation_gain`` and ``inlier_exponent`` the residual scale applied to
    the corrected covariance (:meth:`residual_scale`; module docstring, *Residual scale*;
    ``rms_reference_px`` = 0: off).
    """

    correlation_m: float = 0.0
    alpha: float = 1.0
    rms_reference_px: float = 0.0
    rms_exponent: float = 1.0
    correlation_gain: float = 0.0
    inlier_exponent: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.correlation_m) and self.correlation_m >= 0.0):
            raise InputError(f"consistency model: correlation_m {self.correlation_m} must be >= 0")
        if not (math.isfinite(self.alpha) and self.alpha > 0.0):
            raise InputError(f"consistency model: alpha {self.alpha} must be > 0")
        if not (math.isfinite(self.rms_reference_px) and self.rms_reference_px >= 0.0):
            raise InputError(f"consistency model: rms_reference_px {self.rms_reference_px} "
                             "must be >= 0 (0: off)")
        if not (math.isfinite(self.rms_exponent) and 0.0 <= self.rms_exponent <= 4.0):
            raise InputError(f"consistency model: rms_exponent {self.rms_exponent} must be in "
                             "[0, 4]")
        if not (math.isfinite(self.correlation_gain) and 0.0 <= self.correlation_gain <= 10.0):
            raise InputError(f"consistency model: correlation_gain {self.correlation_gain} must "
                             "be in [0, 10]")
        if not (math.isfinite(self.inlier_exponent) and 0.0 <= self.inlier_exponent <= 4.0):
            raise InputError(f"consistency model: inlier_exponent {self.inlier_exponent} must "
                             "be in [0, 4]")

    def residual_scale(self, rms_px: float, correlation: float = math.nan,
                       inliers: int = 0) -> float:
        """The covariance factor for a fix whose inliers' reprojection RMS is ``rms_px`` (px),
        residual correlation ``correlation`` (:func:`pair_statistics`) and inlier count
        ``inliers``: ``(rms / rms_reference_px) ** rms_exponent * exp(correlation_gain * c) *
        (INLIER_REFERENCE / min(inliers, INLIER_REFERENCE)) ** inlier_exponent``, ``c`` the
        correlation clipped to [0, 1] (NaN, not measured: 1, the correlated case), the inlier
        term 1 when ``inliers`` is not positive; the product clipped to
        :data:`RESIDUAL_SCALE_LIMITS`; 1 when the scale is off or the RMS is not a positive
        finite number."""
        if self.rms_reference_px == 0.0 or not (math.isfinite(rms_px) and rms_px > 0.0):
            return 1.0
        lo, hi = RESIDUAL_SCALE_LIMITS
        f = (rms_px / self.rms_reference_px) ** self.rms_exponent
        if self.correlation_gain > 0.0:
            f *= math.exp(self.correlation_gain * clipped_correlation(correlation))
        if self.inlier_exponent > 0.0 and inliers > 0:
            f *= (INLIER_REFERENCE / min(inliers, INLIER_REFERENCE)) ** self.inlier_exponent
        return float(min(max(f, lo), hi))

    def covariance(self, covariance_full: ArrayLike, ground_ne_m: ArrayLike,
                   attitude_sigmas: tuple[float, float, float] | None,
                   pixel_covariance: ArrayLike | None = None,
                   fix_covariance: ArrayLike | None = None) -> FloatArray:
        """The corrected 3×3 (north, east, yaw) covariance of one fix.

        ``covariance_full`` is the solve's 6×6 (attitude solved with ``attitude_sigmas`` =
        roll rad, pitch rad, height m) or 3×3 inverse information; for a 3×3 solve pass the
        fix's (inflated) ``fix_covariance`` and ``pixel_covariance`` = the solve's own 3×3.
        """
        return self._covariance(effective_fraction(ground_ne_m, self.correlation_m),
                                covariance_full, attitude_sigmas, pixel_covariance, fix_covariance)

    def _covariance(self, fraction: float, covariance_full: ArrayLike,
                    attitude_sigmas: tuple[float, float, float] | None,
                    pixel_covariance: ArrayLike | None, fix_covariance: ArrayLike | None
                    ) -> FloatArray:
        return scaled_covariance(inflation(self.alpha, fraction), covariance_full, attitude_sigmas,
                                 pixel_covariance, fix_covariance)

    def correct(self, fix: VisionFix, registration: Any, prior: LocalizerPrior) -> VisionFix:
        """``fix`` with the corrected covariance, from the localiser's ``registration``
        (:class:`vision.localize.robust.Registration` of this fix) and the prior it was given."""
        if fix.yaw_rad is None:
            return fix
        sol = registration.solution
        ground = registration.ground_ne_m[registration.inliers]
        residuals = getattr(sol, "residuals_px", None)
        if residuals is not None and len(residuals) == len(ground):
            fraction, c = pair_statistics(ground, residuals, getattr(sol, "used", None),
                                          self.correlation_m)
        else:  # a registration without per-inlier residuals: the correlation is not measured
            fraction, c = effective_fraction(ground, self.correlation_m), math.nan
        sig = (prior.sigma_roll_rad, prior.sigma_pitch_rad, prior.sigma_height_m)
        if sol.attitude_solved:
            cov = self._covariance(fraction, sol.covariance_full, sig, None, None)
        else:
            cov = self._covariance(fraction, sol.covariance_full, None, sol.covariance,
                                   fix.covariance / getattr(registration, "covariance_scale", 1.0))
        cov = cov * getattr(registration, "covariance_scale", 1.0)  # a retry's (robust.py)
        cov = cov * self.residual_scale(float(getattr(sol, "rms_px", math.nan)), c,
                                        int(np.count_nonzero(registration.inliers)))
        return VisionFix(fix.t_s, fix.north_m, fix.east_m, cov, fix.yaw_rad,
                         replace(fix.quality, residual_correlation=c), fix.height_agl_m)


def inflation(alpha: float, fraction: float) -> float:
    """``k = max(alpha / (N_eff / N), 1)``: never more confident than the solve itself."""
    return max(alpha / fraction, 1.0)


def scaled_covariance(k: float, covariance_full: ArrayLike,
                      attitude_sigmas: tuple[float, float, float] | None,
                      pixel_covariance: ArrayLike | None = None,
                      fix_covariance: ArrayLike | None = None) -> FloatArray:
    """The 3×3 covariance with the image's information divided by ``k`` (module docstring)."""
    C = np.asarray(covariance_full, dtype=float)
    if C.shape == (6, 6):
        if attitude_sigmas is None:
            raise InputError("consistency: a 6x6 solve needs its attitude sigmas")
        D = np.diag(np.r_[0.0, 0.0, 0.0, 1.0 / np.square(np.asarray(attitude_sigmas))])
        info = (np.linalg.inv(C) - D) / k + D
        out = np.linalg.inv(0.5 * (info + info.T))[:3, :3]
    elif C.shape == (3, 3):
        P = np.asarray(fix_covariance if fix_covariance is not None else C, dtype=float)
        Ppx = np.asarray(pixel_covariance if pixel_covariance is not None else C, dtype=float)
        out = P + (k - 1.0) * Ppx
    else:
        raise InputError(f"consistency: solve covariance of shape {C.shape} (need 3x3 or 6x6)")
    out = 0.5 * (out + out.T)
    if not np.all(np.isfinite(out)) or np.linalg.eigvalsh(out).min() <= 0.0:
        raise InputError("consistency: corrected covariance is not positive definite")
    return out


DEFAULT_MODEL = ConsistencyModel(correlation_m=1.5, alpha=0.7937, rms_reference_px=5.28,
                                 rms_exponent=0.90, correlation_gain=0.75, inlier_exponent=0.60)
"""Maximum likelihood on the tuning seeds 1 and 2 of ``alfa_turku_perturbed`` at simulator noise
1.0 (every 10th frame: 123 fixes), grid :data:`CORRELATION_GRID_M` x :data:`ALPHA_GRID`::

    fbnav experiment covariance --tune-seeds 1 2 --seeds --noise-scale 0 1 1.5 --every 10 \
        --records cov_tune.json --fit

Checked (never fitted) on seeds 3, 4, 5 and at 0x / 1.5x noise: ``docs/experiments.md``. It was
fitted at one appearance level (``perturbed``) and 40 m AGL; at ``same`` it is conservative (no
scene change there), at ``hard`` measure before trusting it.

The residual scale ``(rms / 5.28 px) ** 0.90 * exp(0.75 c) * (100 / min(inliers, 100)) ** 0.60``
(module docstring; session 8) was fitted by :func:`fit_residual_scale` on the 7 297 fixes of the
closed-loop tuning runs at commit ``e7b1065`` (``fbnav experiment closed-loop --scenario
alfa_turku --seeds 101 --levels same mild perturbed hard`` and ``--scenario lawnmower_turku
--seeds 202 --levels perturbed hard``; the committed scale then, ``(rms / 2.74 px) ** 1.02``
fitted the same way at ``08840a3`` in session 7, divided out); ``fbnav experiment
residual-scale`` refits it on the tuning seeds as a check."""


class ConsistentLocalizer:
    """A localiser whose fixes carry the :class:`ConsistencyModel`'s covariance.

    ``source`` (default ``inner``) must keep its last registration in ``source.last`` (the robust
    matcher does; pass it explicitly when ``inner`` wraps it); a fix without a matching
    registration (e.g. from another matcher) is returned unchanged.
    """

    def __init__(self, inner: Localizer, model: ConsistencyModel = DEFAULT_MODEL,
                 source: object | None = None) -> None:
        self.inner, self.model = inner, model
        self.source = inner if source is None else source
        self.name = inner.name

    @property
    def last(self) -> object | None:
        """The wrapped localiser's last registration (stage timings, calibration pairs)."""
        return getattr(self.source, "last", None)

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        result = self.inner.locate(frame, prior)
        reg = getattr(self.source, "last", None)
        if isinstance(result, VisionFix) and reg is not None and hasattr(reg, "solution") \
                and math.isclose(reg.solution.north_m, result.north_m, abs_tol=1e-6) \
                and math.isclose(reg.solution.east_m, result.east_m, abs_tol=1e-6):
            try:
                return self.model.correct(result, reg, prior)
            except (InputError, np.linalg.LinAlgError):
                return result  # a degenerate correction keeps the solve's own covariance
        return result


# --------------------------------------------------------------------------------------------------
# Fitting (tuning seeds only)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FitSample:
    """What a fit needs of one fix: N/E error (m), the solve's full covariance, the inliers'
    ground points (m), the prior's attitude sigmas (rad, rad, m) — or, for a 3×3 solve, the fix
    and pixel covariances."""

    err_ne_m: tuple[float, float]
    covariance_full: FloatArray
    ground_ne_m: FloatArray
    attitude_sigmas: tuple[float, float, float] | None
    pixel_covariance: FloatArray | None = None
    fix_covariance: FloatArray | None = None


CORRELATION_GRID_M = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)
ALPHA_GRID = tuple(float(a) for a in np.round(np.geomspace(0.5, 8.0, 25), 4))


def negative_log_likelihood(model: ConsistencyModel, samples: Sequence[FitSample]) -> float:
    """Gaussian NLL of the samples' north/east errors under ``model`` (constants dropped)."""
    fr = [effective_fraction(s.ground_ne_m, model.correlation_m) for s in samples]
    return _nll(model.alpha, fr, samples)


def _nll(alpha: float, fractions: Sequence[float], samples: Sequence[FitSample]) -> float:
    total = 0.0
    for f, s in zip(fractions, samples, strict=True):
        P = scaled_covariance(inflation(alpha, f), s.covariance_full, s.attitude_sigmas,
                              s.pixel_covariance, s.fix_covariance)[:2, :2]
        e = np.asarray(s.err_ne_m, dtype=float)
        total += 0.5 * (float(e @ np.linalg.solve(P, e)) + math.log(float(np.linalg.det(P))))
    return total


def fit_model(samples: Sequence[FitSample],
              correlation_grid_m: Sequence[float] = CORRELATION_GRID_M,
              alpha_grid: Sequence[float] = ALPHA_GRID) -> ConsistencyModel:
    """Maximum-likelihood ``(correlation_m, alpha)`` on a grid (fit on tuning seeds only)."""
    if len(samples) < 10:
        raise InputError(f"consistency fit: {len(samples)} fixes is too few (need >= 10)")
    best: tuple[float, ConsistencyModel] | None = None
    for L in correlation_grid_m:
        fr = [effective_fraction(s.ground_ne_m, float(L)) for s in samples]
        for a in alpha_grid:
            nll = _nll(float(a), fr, samples)
            if best is None or nll < best[0]:
                best = (nll, ConsistencyModel(float(L), float(a)))
    assert best is not None
    return best[1]


RESIDUAL_EXPONENT_GRID = tuple(float(p) for p in np.round(np.arange(0.05, 2.5001, 0.01), 2))
CORRELATION_GAIN_GRID = tuple(float(g) for g in np.round(np.arange(0.0, 4.0001, 0.25), 2))
INLIER_EXPONENT_GRID = tuple(float(q) for q in np.round(np.arange(0.0, 1.5001, 0.05), 2))


class ResidualFit(NamedTuple):
    """:func:`fit_residual_scale`'s law (the :class:`ConsistencyModel` fields of that name)."""

    rms_reference_px: float
    rms_exponent: float
    correlation_gain: float
    inlier_exponent: float


def fit_residual_scale(nees: ArrayLike, rms_px: ArrayLike, coverage: float = 0.95,
                       exponent_grid: Sequence[float] = RESIDUAL_EXPONENT_GRID,
                       correlation: ArrayLike | None = None,
                       gain_grid: Sequence[float] = CORRELATION_GAIN_GRID,
                       inliers: ArrayLike | None = None,
                       inlier_grid: Sequence[float] = INLIER_EXPONENT_GRID) -> ResidualFit:
    """The residual scale's law that puts ``coverage`` of the fixes inside their ``coverage``
    ellipse *whatever their RMS, residual correlation and inlier count*: a linear quantile
    regression of ``log NEES`` on ``log rms``, the clipped correlation ``c``
    (:func:`clipped_correlation`) and ``log(min(inliers, INLIER_REFERENCE) / INLIER_REFERENCE)``
    (fit on tuning seeds only).

    ``nees`` are the fixes' 2-D north/east NEES under the covariance *without* the residual
    scale, ``rms_px`` their reprojection RMS, ``correlation`` their residual correlations and
    ``inliers`` their inlier counts (None: that term is left out, its coefficient 0). The scale
    ``f = (rms / r) ** p * exp(g c) * (INLIER_REFERENCE / min(n, INLIER_REFERENCE)) ** q`` makes
    ``NEES / f`` have its ``coverage`` quantile at the 2-DoF chi-square quantile. For each
    ``(p, g, q)`` on the grids the intercept is that quantile of ``log NEES - log f`` without
    ``r`` (exact for fixed slopes);
    the slopes minimise the pinball loss. Why a quantile and not maximum likelihood: the errors
    are heavy-tailed (a few false registrations), and the Gaussian likelihood chases them; the
    filter needs the ellipses' coverage right.
    """
    n = np.asarray(nees, dtype=float).ravel()
    r = np.asarray(rms_px, dtype=float).ravel()
    if n.shape != r.shape:
        raise InputError(f"residual fit: {n.size} NEES values for {r.size} RMS values")
    gains: tuple[float, ...] = (0.0,)
    qs: tuple[float, ...] = (0.0,)
    if correlation is None:
        c_all = np.zeros_like(r)
    else:
        c_raw = np.asarray(correlation, dtype=float).ravel()
        if c_raw.shape != r.shape:
            raise InputError(f"residual fit: {c_raw.size} correlations for {r.size} RMS values")
        c_all, gains = np.array([clipped_correlation(float(v)) for v in c_raw]), tuple(gain_grid)
    if inliers is None:
        k_all = np.full_like(r, float(INLIER_REFERENCE))
    else:
        k_all = np.asarray(inliers, dtype=float).ravel()
        if k_all.shape != r.shape:
            raise InputError(f"residual fit: {k_all.size} inlier counts for {r.size} RMS values")
        qs = tuple(inlier_grid)
    if not 0.5 <= coverage < 1.0:
        raise InputError(f"residual fit: coverage {coverage} must be in [0.5, 1)")
    ok = np.isfinite(n) & (n > 0.0) & np.isfinite(r) & (r > 0.0) & np.isfinite(k_all) \
        & (k_all > 0.0)
    if int(ok.sum()) < 30:
        raise InputError(f"residual fit: {int(ok.sum())} usable fixes is too few (need >= 30)")
    if not gains or any(g < 0.0 for g in gains) or not qs or any(q < 0.0 for q in qs):
        raise InputError(f"residual fit: correlation gains {gains} and inlier exponents {qs} "
                         "must be >= 0")
    y, x, c_ok = np.log(n[ok]), np.log(r[ok]), c_all[ok]
    k_ok = np.log(np.minimum(k_all[ok], INLIER_REFERENCE) / INLIER_REFERENCE)
    target = math.log(-2.0 * math.log(1.0 - coverage))  # 2-DoF chi-square quantile
    best: tuple[float, float, float, float, float] | None = None
    for p in exponent_grid:
        if p <= 0.0:
            raise InputError(f"residual fit: exponent grid value {p} must be > 0")
        for g in gains:
            for q_in in qs:
                z = y - p * x - g * c_ok + q_in * k_ok
                icpt = float(np.quantile(z, coverage))
                res = z - icpt
                loss = float(np.sum(np.maximum(coverage * res, (coverage - 1.0) * res)))
                if best is None or loss < best[0]:
                    best = (loss, float(p), float(g), float(q_in), icpt)
    assert best is not None
    _, p, g, q_in, icpt = best
    return ResidualFit(float(math.exp((target - icpt) / p)), p, g, q_in)
