"""Joint robust estimation of the camera mount, the video clock offset (and height bias, focal
scale) from many frames' correspondences, with the GPS/AHRS track as truth.

:func:`calibrate` is a pure function: correspondences + track + nominal camera + settings ->
:class:`CalibrationResult`. The model is :mod:`vision.calibration.model` (pixel residuals of the
ground points; per-frame pose corrections with Gaussian priors). Solve: ``scipy.optimize.
least_squares`` (trust region, sparse finite-difference Jacobian, ``soft_l1`` loss on whitened
residuals), repeated in rounds that

1. re-estimate the pixel noise from the residuals (1.4826 x median absolute residual),
2. drop points beyond ``point_reject_sigma`` and **reject whole frames** whose pose corrections
   are implausible for the AHRS/GPS noise (chi-square of the 6 prior residuals above
   ``frame_reject_chi2``) or that keep fewer than ``min_points_per_frame`` points, or in which
   fewer than half the points fit — a wrong match, a blurred or mis-timed frame,

until nothing changes. **Uncertainty**: the per-frame unknowns are eliminated (Schur complement
of ``JᵀJ`` with the robust weights of the final Jacobian), times the a-posteriori variance
factor; correlations come from the same matrix. An unknown is reported **not observable** when
its posterior sigma is more than half its (weak) prior sigma, or above a usefulness limit
(``max_useful_*``): the data did not determine it —
e.g. the time offset in straight flight at constant speed and attitude, where a clock offset only
shifts the frames along the track, which the per-frame position correction absorbs.

GPS errors are correlated in time (``gps_correlation_s``): the per-frame position prior counts one
GPS sample per correlation time (its sigma is inflated by ``sqrt(frames per correlation time)``),
so slowly varying GPS error is not mistaken for information about the clock offset.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.config import FbnavConfig
from fusion.errors import InputError
from vision.calibration.correspondences import FrameCorrespondences
from vision.calibration.initial import initial_guess
from vision.calibration.model import GLOBAL_NAMES, Observations, Problem, corrected_camera
from vision.calibration.solver import BlockSolution, solve
from vision.calibration.track import NavTrack
from vision.camera import CameraModel

FloatArray = NDArray[np.float64]

# (reported name, unit, internal -> reported value)
_REPORT = {
    "tilt": ("tilt_correction_deg", "deg"), "roll": ("roll_correction_deg", "deg"),
    "yaw": ("yaw_correction_deg", "deg"), "offset": ("video_offset_s", "s"),
    "height": ("height_bias_m", "m"), "focal": ("focal_scale", ""),
}


@dataclass(frozen=True, slots=True)
class CalibrationConfig:
    """Settings of :func:`calibrate` (1-sigma values; angles in degrees at this edge).

    ``estimate_*`` choose the unknowns (mount tilt and yaw and the clock offset always);
    ``attitude_sigma_deg`` / ``yaw_sigma_deg`` / ``height_sigma_m`` the per-frame AHRS and baro
    noise; ``gps_correlation_s`` the GPS error correlation time; ``prior_*`` weak priors on the
    globals (they only keep an unobservable unknown finite); ``max_offset_s`` the largest clock
    offset considered (frames need the track to cover ``t ± max_offset_s``).
    """

    estimate_roll: bool = True
    estimate_height_bias: bool = True
    estimate_focal: bool = False
    pixel_sigma_px: float = 1.0
    attitude_sigma_deg: float = 0.7
    yaw_sigma_deg: float = 2.5
    height_sigma_m: float = 2.0
    gps_correlation_s: float = 30.0
    prior_mount_deg: float = 5.0
    prior_offset_s: float = 1.0
    prior_height_m: float = 10.0
    prior_focal: float = 0.1
    max_offset_s: float = 1.0
    offset_instrument_kernel_s: float = 0.4
    max_useful_mount_sigma_deg: float = 0.5
    max_useful_offset_sigma_s: float = 0.05
    max_useful_height_sigma_m: float = 3.0
    max_useful_focal_sigma: float = 0.02
    loss: str = "soft_l1"
    f_scale: float = 3.0
    point_reject_sigma: float = 5.0
    frame_reject_chi2: float = 22.5  # chi-square(6) at p = 0.999
    min_points_per_frame: int = 12
    min_frames: int = 5
    max_rounds: int = 5

    def __post_init__(self) -> None:
        positive = ("pixel_sigma_px", "attitude_sigma_deg", "yaw_sigma_deg", "height_sigma_m",
                    "prior_mount_deg", "prior_offset_s", "prior_height_m", "prior_focal",
                    "max_offset_s", "f_scale", "point_reject_sigma", "frame_reject_chi2",
                    "offset_instrument_kernel_s", "max_useful_mount_sigma_deg",
                    "max_useful_offset_sigma_s", "max_useful_height_sigma_m",
                    "max_useful_focal_sigma")
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise InputError(f"calibration setting {name} = {v} must be positive")
        if self.gps_correlation_s < 0.0:
            raise InputError(f"calibration setting gps_correlation_s = {self.gps_correlation_s} "
                             "must be >= 0")
        if self.loss not in ("linear", "soft_l1", "huber", "cauchy"):
            raise InputError(f"calibration loss {self.loss!r} is not linear, soft_l1, huber, cauchy")

    @classmethod
    def from_config(cls, config: FbnavConfig, **changes: Any) -> CalibrationConfig:
        """Noise levels from the run configuration (``sensors``, ``vision.pixel_sigma_px``)."""
        s = config.sensors
        base = {"attitude_sigma_deg": s.attitude_sigma_deg, "yaw_sigma_deg": s.yaw_sigma_deg,
                "height_sigma_m": s.height_sigma_m, "pixel_sigma_px": config.vision.pixel_sigma_px}
        return cls(**{**base, **changes})

    @property
    def free(self) -> NDArray[np.bool_]:
        return np.array([True, self.estimate_roll, True, True, self.estimate_height_bias,
                         self.estimate_focal])


@dataclass(frozen=True, slots=True)
class Estimate:
    """One estimated quantity: value ± sigma (1-sigma) in ``unit``; ``observable`` False when the
    data did not determine it (posterior sigma above half the prior sigma)."""

    name: str
    value: float
    sigma: float
    unit: str
    observable: bool


@dataclass(frozen=True, slots=True, eq=False)
class CalibrationResult:
    """What :func:`calibrate` found (see the module docstring).

    ``camera`` is the nominal camera with the corrections applied (write it with ``to_toml``);
    ``video_offset_s`` is camera clock minus autopilot clock (replay's ``--video-offset``).
    ``correlation`` is over ``estimates`` in order. RMS pixel residuals on the kept points:
    ``rms_before_px`` nominal camera and zero offset at the GPS/AHRS pose, ``rms_after_px`` the
    calibrated camera and offset at the GPS/AHRS pose (still includes each frame's AHRS/GPS noise),
    ``rms_fit_px`` the full fit (with per-frame pose corrections). ``rejected`` maps the frame
    index (or camera time when unknown) to the reason.
    """

    camera: CameraModel
    nominal: CameraModel
    video_offset_s: float
    estimates: tuple[Estimate, ...]
    correlation: FloatArray
    frames_used: int
    frames_rejected: int
    points_used: int
    pixel_sigma_px: float
    variance_factor: float
    rms_before_px: float
    rms_after_px: float
    rms_fit_px: float
    rejected: dict[str, str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def estimate(self, name: str) -> Estimate:
        """The estimate called ``name`` (e.g. ``tilt_correction_deg``); KeyError if not solved."""
        for e in self.estimates:
            if e.name == name:
                return e
        raise KeyError(name)

    @property
    def sigmas(self) -> dict[str, float]:
        return {e.name: e.sigma for e in self.estimates}

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (floats, lists, strings)."""
        return {
            "estimates": {e.name: {"value": e.value, "sigma": e.sigma, "unit": e.unit,
                                   "observable": e.observable} for e in self.estimates},
            "correlation": {"names": [e.name for e in self.estimates],
                            "matrix": np.round(self.correlation, 4).tolist()},
            "video_offset_s": self.video_offset_s,
            "camera": {k: getattr(self.camera, k) for k in ("fx", "fy", "tilt_down_deg",
                                                            "mount_roll_deg", "mount_yaw_deg")},
            "frames_used": self.frames_used, "frames_rejected": self.frames_rejected,
            "points_used": self.points_used, "pixel_sigma_px": self.pixel_sigma_px,
            "variance_factor": self.variance_factor, "rms_before_px": self.rms_before_px,
            "rms_after_px": self.rms_after_px, "rms_fit_px": self.rms_fit_px,
            "rejected": dict(self.rejected), "warnings": list(self.warnings),
        }


def observations(frames: Sequence[FrameCorrespondences]) -> Observations:
    """Stack per-frame correspondences into one :class:`Observations`."""
    tau = np.array([f.t_camera_s for f in frames], dtype=float)
    uv = np.concatenate([f.uv_px for f in frames]) if frames else np.zeros((0, 2))
    g = np.concatenate([f.ground_ne_m for f in frames]) if frames else np.zeros((0, 2))
    idx = np.concatenate([np.full(len(f), k, np.intp) for k, f in enumerate(frames)]) \
        if frames else np.zeros(0, np.intp)
    return Observations(tau, uv, g, idx)


def _problem(obs: Observations, track: NavTrack, camera: CameraModel, cfg: CalibrationConfig,
             sigma_px: float) -> Problem:
    span = float(np.ptp(obs.tau_s)) if obs.n_frames > 1 else 0.0
    rate = (obs.n_frames - 1) / span if span > 0 else 1.0
    per_corr = max(1.0, rate * cfg.gps_correlation_s)
    pose = track.at(obs.tau_s)
    sigma_ne = np.maximum(pose.gps_sigma_m, 0.1) * math.sqrt(per_corr)
    att = np.radians([cfg.attitude_sigma_deg, cfg.attitude_sigma_deg, cfg.yaw_sigma_deg])
    prior = np.array([math.radians(cfg.prior_mount_deg)] * 3
                     + [cfg.prior_offset_s, cfg.prior_height_m, cfg.prior_focal])
    return Problem(obs, track, camera, cfg.free, prior, att, sigma_ne, cfg.height_sigma_m,
                   sigma_px)


def _rms(r: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) if r.size else float("nan")


def calibrate(frames: Sequence[FrameCorrespondences], track: NavTrack, camera: CameraModel,
              config: CalibrationConfig | None = None) -> CalibrationResult:
    """Estimate mount corrections and the video offset (see the module docstring)."""
    cfg = config or CalibrationConfig()
    usable = [f for f in frames if len(f) >= cfg.min_points_per_frame
              and bool(track.covered(f.t_camera_s, cfg.max_offset_s))]
    if len(usable) < cfg.min_frames:
        raise InputError(f"calibration: {len(usable)} usable frames (with >= "
                         f"{cfg.min_points_per_frame} correspondences and GPS), need "
                         f"{cfg.min_frames}")
    usable.sort(key=lambda f: f.t_camera_s)
    full = observations(usable)
    K = full.n_frames
    keep_f = np.ones(K, bool)
    keep_p = np.ones(full.frame.size, bool)
    reasons: dict[int, str] = {}
    sigma_px = cfg.pixel_sigma_px
    prob = _problem(full, track, camera, cfg, sigma_px)
    # the smoothed ("instrument") attitude: its cost is smooth in the clock offset, so the first
    # solve on it finds the basin; the fits after it use the ordinary track
    smooth = dataclasses.replace(track, attitude_kernel_s=max(track.attitude_kernel_s,
                                                              cfg.offset_instrument_kernel_s))
    init = initial_guess(full, smooth, camera, prob.sigma_att_rad, cfg.max_offset_s,
                         f_scale=cfg.f_scale, sigma_ne_m=prob.sigma_ne_m)
    coarse = solve(_problem(full, smooth, camera, cfg, sigma_px), init.g[cfg.free], init.nuis,
                   cfg.f_scale)
    x_g = coarse.x_g
    nuis_full = coarse.nuis.copy()
    sol = None
    for round_ in range(cfg.max_rounds):
        obs = full.subset(keep_f, keep_p)
        prob = _problem(obs, track, camera, cfg, sigma_px)
        sol = solve(prob, x_g, nuis_full[keep_f], cfg.f_scale)
        x_g = sol.x_g
        nuis_full[keep_f] = sol.nuis
        changed = _reject(prob, sol, full, keep_f, keep_p, reasons, cfg, allow_frames=round_ > 0)
        new_sigma = max(0.05, 1.4826 * float(np.median(np.abs(
            prob.pixel_residuals(prob.full_globals(sol.x_g), sol.nuis)))))
        sigma_changed = abs(new_sigma - sigma_px) > 0.05 * sigma_px
        sigma_px = new_sigma
        if not changed and not sigma_changed:
            break
    else:
        obs = full.subset(keep_f, keep_p)
        prob = _problem(obs, track, camera, cfg, sigma_px)
        sol = solve(prob, x_g, nuis_full[keep_f], cfg.f_scale)
    assert sol is not None
    # final covariance linearised on the smoothed ("instrument") track
    instrument = _problem(prob.obs, smooth, camera, cfg, sigma_px)
    sol = solve(prob, sol.x_g, sol.nuis, cfg.f_scale, max_iter=1, instrument=instrument)
    return _result(prob, sol, camera, cfg, usable, reasons, sigma_px)


def _reject(prob: Problem, sol: BlockSolution, full: Observations, keep_f: NDArray[np.bool_],
            keep_p: NDArray[np.bool_], reasons: dict[int, str], cfg: CalibrationConfig,
            allow_frames: bool) -> bool:
    """Drop outlier points and (when ``allow_frames``) frames in place; True if anything changed."""
    obs, K = prob.obs, full.n_frames
    r = prob.pixel_residuals(prob.full_globals(sol.x_g), sol.nuis)
    sigma = max(0.05, 1.4826 * float(np.median(np.abs(r))))
    pts_idx = np.flatnonzero(keep_p & keep_f[full.frame])
    bad = np.hypot(r[:, 0], r[:, 1]) > cfg.point_reject_sigma * sigma * math.sqrt(2.0)
    frac_bad = np.bincount(obs.frame, bad, obs.n_frames) / np.maximum(
        np.bincount(obs.frame, minlength=obs.n_frames), 1)
    changed = bool(bad.any())
    keep_p[pts_idx[bad]] = False
    if not allow_frames:
        return changed
    chi2 = np.sum((sol.nuis / prob.prior_sigmas()) ** 2, axis=1)
    counts = np.bincount(full.frame[keep_p & keep_f[full.frame]], minlength=K)[keep_f]
    for j, k in enumerate(np.flatnonzero(keep_f)):
        why = None
        if chi2[j] > cfg.frame_reject_chi2:
            why = f"pose correction implausible for the AHRS/GPS noise (chi2 {chi2[j]:.1f})"
        elif frac_bad[j] > 0.5:
            why = f"{100 * frac_bad[j]:.0f} % of the points do not fit"
        elif counts[j] < cfg.min_points_per_frame:
            why = f"{counts[j]} points left after outlier removal"
        if why is not None and keep_f.sum() > cfg.min_frames:
            keep_f[k] = False
            reasons[int(k)] = why
            changed = True
    return changed


def _result(prob: Problem, sol: BlockSolution, camera: CameraModel, cfg: CalibrationConfig,
            frames: Sequence[FrameCorrespondences], reasons: dict[int, str],
            sigma_px: float) -> CalibrationResult:
    G, K = prob.n_global, prob.obs.n_frames
    g, nuis = prob.full_globals(sol.x_g), sol.nuis
    m = 2 * prob.obs.frame.size + 6 * K + G
    var_factor = float(2.0 * sol.cost / max(m - (G + 6 * K), 1))
    cov = sol.cov_g * max(var_factor, 1e-12)
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    corr = cov / np.maximum(np.outer(sig, sig), 1e-300)
    free_names = [nm for nm, f in zip(GLOBAL_NAMES, cfg.free, strict=True) if f]
    estimates = []
    warnings = []
    for i, nm in enumerate(free_names):
        value, sigma = float(sol.x_g[i]), float(sig[i])
        observable = sigma <= 0.5 * prob.sigma_prior_g[GLOBAL_NAMES.index(nm)]
        if nm in ("tilt", "roll", "yaw"):
            value, sigma = math.degrees(value), math.degrees(sigma)
        elif nm == "focal":
            value, sigma = math.exp(value), math.exp(value) * sigma
        prior_user = float(prob.sigma_prior_g[GLOBAL_NAMES.index(nm)])
        prior_user = math.degrees(prior_user) if nm in ("tilt", "roll", "yaw") else prior_user
        limit = {"offset": cfg.max_useful_offset_sigma_s, "height": cfg.max_useful_height_sigma_m,
                 "focal": cfg.max_useful_focal_sigma}.get(nm, cfg.max_useful_mount_sigma_deg)
        observable = bool(observable and sigma <= limit)
        name, unit = _REPORT[nm]
        estimates.append(Estimate(name, value, sigma, unit, observable))
        if not observable:
            warnings.append(f"{name} is not observable from this segment (sigma {sigma:.3g} "
                            f"{unit} is above {min(limit, 0.5 * prior_user):.3g}): the nominal "
                            "value is kept")
    for i in range(G):
        for j in range(i + 1, G):
            if abs(corr[i, j]) > 0.9:
                warnings.append(f"{estimates[i].name} and {estimates[j].name} are strongly "
                                f"correlated ({corr[i, j]:+.2f}): the segment hardly separates them")
    zeros = np.zeros_like(nuis)
    kept = ~np.any(np.abs(prob.pixel_residuals(g, nuis)) >= 0.99 * 1000.0, axis=1)
    before = prob.pixel_residuals(np.zeros_like(g), zeros)[kept]
    after = prob.pixel_residuals(g, zeros)[kept]
    fit = prob.pixel_residuals(g, nuis)[kept]
    applied = g.copy()  # an unknown the data did not determine keeps its nominal value
    for i, nm in enumerate(free_names):
        if not estimates[i].observable:
            applied[GLOBAL_NAMES.index(nm)] = 0.0
    cam = corrected_camera(camera, applied)
    rejected = {(str(frames[k].frame_index) if frames[k].frame_index >= 0
                 else f"t={frames[k].t_camera_s:.3f}"): why for k, why in sorted(reasons.items())}
    return CalibrationResult(
        cam, camera, float(applied[3]), tuple(estimates), corr, K, len(reasons), int(prob.obs.frame.size),
        float(sigma_px), var_factor, _rms(before), _rms(after), _rms(fit), rejected,
        tuple(warnings))
