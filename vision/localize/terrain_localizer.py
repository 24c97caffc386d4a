"""Terrain-aware localisation: the robust matcher on a DEM-flattened view, solved over the DEM;
and the flat-model slope monitor for maps without a DEM (``docs/terrain.md``).

Both are :class:`fusion.localizer.Localizer` wrappers around a
:class:`~vision.localize.robust.RobustLocalizer` (anything with its ``correspondences(frame,
prior)`` method, ``camera``, ``config`` and ``name``); neither changes the matcher.

:class:`TerrainLocalizer` — one pure per-frame computation:

1. flatten the (grey) camera image over the terrain at the prior pose
   (:func:`vision.render_terrain.flatten_terrain_view`: the image the same camera would record
   over **flat** ground at the terrain height under the optical axis; exact warp on a
   ``stride_px`` lattice, bilinear in between);
2. the inner localiser registers the flattened view with the prior's height replaced by the
   virtual clearance (``FlattenedView.height_agl_m``) and returns its inlier pixel <-> map ground
   pairs (:meth:`RobustLocalizer.correspondences`);
3. the virtual pixels go back to real-image pixels (``FlattenedView.real_from_virtual``, exact);
4. :func:`vision.terrain_solve.terrain_fix` solves north, east, yaw (and roll, pitch, height tied
   to the AHRS/baro priors when the config refines the attitude) with every map point at its DEM
   height, re-selecting inliers by the pixel residual, with the robust solve's noise model;
5. the fix is refused (``INCONSISTENT``) when it lies outside the prior's search region, as the
   robust localiser does.

Frames and units: the map's NED frame in metres, yaw in radians (aerospace ZYX), the prior's
``height_agl_m`` above the map's **reference elevation** (``GeoMap.ground_elevation_amsl_m``); the
returned covariance is 3×3 over (north, east, yaw) in m², m·rad, rad². A flat terrain delegates
to the inner localiser unchanged (identical output). ``last_timing_ms`` holds the stage CPU times
of the last call and ``last`` its accepted fix's :class:`TerrainRegistration` (diagnostics and
the correlated-feature covariance correction, which ``make_localizer`` applies on top as for the
flat-ground matcher; no state carries between frames).

:class:`SlopeMonitor` — without a DEM: for every accepted fix, re-solves the inliers with
:func:`vision.localize.solve.solve_pose` and runs :func:`vision.slope_check.slope_check`; when
more than ``share`` of the last ``window`` fixes (at least ``min_fixes``) warn, it issues one
:class:`~vision.slope_check.TerrainSlopeWarning` naming the estimated grade and azimuth. Fixes are
returned unchanged. Opt-in (``vision.slope_check = true``): it costs a re-solve and the test per fix.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections import deque
from typing import TYPE_CHECKING, Any, Protocol

import cv2
import numpy as np

from fusion.errors import InputError
from fusion.localizer import LocalizerPrior
from fusion.rotations import nav_R_body_from_euler
from fusion.types import CameraFrame, FixQuality, NoFix, NoFixReason, VisionFix
from vision.camera import CameraModel
from vision.localize.solve import pixel_covariances, solve_pose
from vision.render_terrain import DEFAULT_FLATTEN_STRIDE_PX, flatten_terrain_view
from vision.slope_check import (
    DEFAULT_ALPHA,
    DEFAULT_MIN_GRADE,
    SlopeCheck,
    TerrainSlopeWarning,
    slope_check,
)
from vision.terrain import Terrain
from vision.terrain_solve import terrain_fix, terrain_pixel_covariances

if TYPE_CHECKING:
    from vision.localize.robust import Correspondences


class CorrespondenceLocalizer(Protocol):
    """What the wrappers need of the inner localiser (:class:`RobustLocalizer` has it)."""

    name: str
    camera: CameraModel
    config: Any

    def correspondences(self, frame: CameraFrame, prior: LocalizerPrior) -> Correspondences:
        """Locate and return the final inliers' pixel <-> ground pairs with the result."""
        ...


def _ms(t0: float) -> float:
    return 1e3 * (time.thread_time() - t0)


def _with_time(result: VisionFix | NoFix, time_ms: float, matcher: str) -> VisionFix | NoFix:
    q = dataclasses.replace(result.quality, time_ms=time_ms, matcher=matcher)
    return dataclasses.replace(result, quality=q)


def _gsd_of(inner: CorrespondenceLocalizer, height_m: float) -> float:
    """Ground resolution (m/px) of the inner localiser's last rectified view (the keypoint
    noise scale of its covariance model); fallback: a nadir pixel at ``height_m``."""
    gsd = getattr(getattr(inner, "last", None), "gsd_m", None)
    if isinstance(gsd, float) and math.isfinite(gsd) and gsd > 0.0:
        return gsd
    return max(height_m, 1.0) / inner.camera.fx


class TerrainLocalizer:
    """The inner localiser's matching on the DEM-flattened view, solved over the terrain.

    ``inner`` a :class:`~vision.localize.robust.RobustLocalizer` (its config gives the solve's
    thresholds, pixel sigma, attitude refinement, horizon cut and search region); ``terrain`` the
    map's :class:`~vision.terrain.Terrain` (:func:`vision.terrain.load_terrain`); ``camera`` the
    camera model (must be the inner localiser's); ``stride_px`` the flattening lattice step.
    See the module docstring.
    """

    def __init__(self, inner: CorrespondenceLocalizer, terrain: Terrain, camera: CameraModel, *,
                 stride_px: int = DEFAULT_FLATTEN_STRIDE_PX) -> None:
        if not callable(getattr(inner, "correspondences", None)):
            raise InputError(f"terrain localiser: the {getattr(inner, 'name', '?')!r} localiser "
                             "has no correspondences(); the DEM needs the robust matcher")
        if not isinstance(terrain, Terrain) or not isinstance(camera, CameraModel):
            raise InputError("terrain localiser: needs a Terrain and a CameraModel")
        if camera != inner.camera:
            raise InputError("terrain localiser: camera differs from the inner localiser's")
        if not (isinstance(stride_px, int) and 1 <= stride_px <= 64):
            raise InputError(f"terrain localiser: stride_px {stride_px!r} must be in [1, 64]")
        self.inner, self.terrain, self.camera, self.stride_px = inner, terrain, camera, stride_px
        self.name = f"{inner.name}+dem"
        self.last_timing_ms: dict[str, float] = {}
        self.last: TerrainRegistration | None = None

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        """Register ``frame`` around ``prior`` over the terrain (module docstring). Never raises
        for a bad image; raises :class:`InputError` only for a malformed prior (as the inner)."""
        self.last = None
        if self.terrain.is_flat:
            return self.inner.correspondences(frame, prior).result
        t0 = time.thread_time()
        t_s = float(getattr(frame, "t_s", prior.t_s))
        cfg, cam = self.inner.config, self.camera
        img = getattr(frame, "image", None)
        if (not isinstance(img, np.ndarray) or img.dtype != np.uint8
                or img.shape[:2] != (cam.height, cam.width)):
            shape = getattr(img, "shape", None)
            return NoFix(t_s, NoFixReason.UNREADABLE_FRAME,
                         f"image {shape} is not a {cam.width}x{cam.height} uint8 array",
                         FixQuality(time_ms=_ms(t0), matcher=self.name))
        if not (math.isfinite(prior.height_agl_m) and math.isfinite(prior.north_m)
                and math.isfinite(prior.east_m)):
            raise InputError("terrain localiser: prior position/height must be finite")
        R = nav_R_body_from_euler(prior.roll_rad, prior.pitch_rad, prior.yaw_rad)
        if img.ndim == 3 and img.shape[2] == 3:  # the matcher is grey: warp a third of the data
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif img.ndim != 2:
            return NoFix(t_s, NoFixReason.UNREADABLE_FRAME, f"image shape {img.shape} is not "
                         "H×W×3 or H×W", FixQuality(time_ms=_ms(t0), matcher=self.name))
        try:
            fv = flatten_terrain_view(img, cam, R, (prior.north_m, prior.east_m),
                                      prior.height_agl_m, self.terrain,
                                      max_slant_range_m=cfg.max_slant_range_m,
                                      min_depression_deg=cfg.min_depression_deg,
                                      stride_px=self.stride_px)
        except InputError as exc:
            return NoFix(t_s, NoFixReason.DEGENERATE_GEOMETRY, str(exc),
                         FixQuality(time_ms=_ms(t0), matcher=self.name))
        timing = {"flatten": _ms(t0)}
        t1 = time.thread_time()
        virtual_prior = dataclasses.replace(prior, height_agl_m=fv.height_agl_m)
        virtual = CameraFrame(t_s, fv.image, getattr(frame, "frame_index", -1))
        corr = self.inner.correspondences(virtual, virtual_prior)
        timing["match"] = _ms(t1)
        self.last_timing_ms = timing
        fix = corr.result
        if not isinstance(fix, VisionFix):
            return _with_time(fix, _ms(t0), self.name)
        t2 = time.thread_time()
        result = self._solve(t_s, prior, fv.real_from_virtual(corr.uv_px), corr.ground_ne_m, fix,
                             fv.height_agl_m)
        timing["solve"] = _ms(t2)
        return _with_time(result, _ms(t0), self.name)

    def _solve(self, t_s: float, prior: LocalizerPrior, uv_real: np.ndarray,
               ground: np.ndarray, fix: VisionFix, clearance_m: float) -> VisionFix | NoFix:
        cfg, cam, terrain = self.inner.config, self.camera, self.terrain
        have = np.isfinite(uv_real).all(axis=1)
        uv, g = uv_real[have], ground[have]
        q = fix.quality
        base: dict[str, Any] = dict(matches=q.matches, valid_overlap=q.valid_overlap,
                                    matcher=self.name)
        if len(g) < cfg.min_inliers:
            return NoFix(t_s, NoFixReason.TOO_FEW_INLIERS, f"{len(g)} inliers map back to the "
                         f"real image (need {cfg.min_inliers})", FixQuality(len(g), **base))
        up = np.nan_to_num(terrain.height_above_reference_m(g[:, 0], g[:, 1]))
        grad = tuple(np.nan_to_num(v) for v in terrain.gradient(g[:, 0], g[:, 1]))
        x0 = np.array([fix.north_m, fix.east_m, fix.yaw_rad if fix.yaw_rad is not None
                       else prior.yaw_rad])
        ones = np.ones(len(g))
        S = terrain_pixel_covariances(cam, x0, prior.roll_rad, prior.pitch_rad,
                                      prior.height_agl_m, g, up, ones, ones,
                                      _gsd_of(self.inner, clearance_m), cfg.pixel_sigma_px,
                                      (grad[0], grad[1]))
        sig_a = (prior.sigma_roll_rad, prior.sigma_pitch_rad, prior.sigma_height_m)
        try:
            tf = terrain_fix(cam, uv, g, np.ones(len(g), bool), terrain, prior.roll_rad,
                             prior.pitch_rad, prior.height_agl_m, x0, sig_a, S,
                             refine_attitude=bool(cfg.refine_attitude),
                             scale_by_residuals=bool(cfg.scale_by_residuals),
                             ransac_threshold_px=cfg.ransac_threshold_px,
                             pixel_sigma_px=cfg.pixel_sigma_px, min_inliers=cfg.min_inliers)
        except InputError as exc:
            reason = (NoFixReason.TOO_FEW_INLIERS if "inliers" in str(exc)
                      else NoFixReason.DEGENERATE_GEOMETRY)
            return NoFix(t_s, reason, str(exc), FixQuality(len(g), **base))
        n_in = int(np.count_nonzero(tf.inliers))
        quality = FixQuality(n_in, q.matches, n_in / max(q.matches, 1), tf.solution.rms_px,
                             q.valid_overlap, matcher=self.name, attempt=q.attempt)
        # a retry's registration carries the robust matcher's retry_covariance_scale (robust.py)
        scale = float(getattr(getattr(self.inner, "last", None), "covariance_scale", 1.0))
        cov = tf.covariance * scale
        if not (np.all(np.isfinite(cov)) and math.isfinite(tf.north_m + tf.east_m + tf.yaw_rad)):
            return NoFix(t_s, NoFixReason.DEGENERATE_GEOMETRY, "terrain solve is not finite",
                         quality)
        if not prior.relocalise:
            sig = math.sqrt(max(float(np.linalg.eigvalsh(prior.covariance_ne).max()), 0.0))
            off = math.hypot(tf.north_m - prior.north_m, tf.east_m - prior.east_m)
            allowed = cfg.search_sigma * sig + 3.0 * math.sqrt(float(cov[0, 0] + cov[1, 1])) + 5.0
            if off > allowed:
                return NoFix(t_s, NoFixReason.INCONSISTENT, f"terrain solution {off:.0f} m from "
                             f"the prior, outside the {allowed:.0f} m search region", quality)
        self.last = TerrainRegistration(tf.solution, g, tf.inliers, scale)
        return VisionFix(t_s, tf.north_m, tf.east_m, cov, tf.yaw_rad, quality)


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class TerrainRegistration:
    """What :class:`TerrainLocalizer` keeps of its last accepted fix (``last``), in the form the
    correlated-feature correction (:class:`~vision.localize.consistency.ConsistentLocalizer`)
    reads: the terrain solve's ``solution``, every match's map ``ground_ne_m`` (N, 2, NED m),
    which are the final ``inliers``, and the ``covariance_scale`` of a retry's registration
    (the robust matcher's ``retry_covariance_scale``; 1 for a first attempt)."""

    solution: Any
    ground_ne_m: np.ndarray
    inliers: np.ndarray
    covariance_scale: float = 1.0


class SlopeMonitor:
    """Runs the flat-model slope check on the inner localiser's accepted fixes (no DEM).

    ``window`` recent checks are kept; when at least ``min_fixes`` are kept and more than
    ``share`` of them warn, one :class:`TerrainSlopeWarning` is issued (``warnings.warn``, one
    line: the share, the estimated grade and azimuth, the remedy). ``alpha`` and ``min_grade`` are
    :func:`vision.slope_check.slope_check`'s. ``checks`` holds the recent :class:`SlopeCheck`
    results, ``warned`` whether the warning was issued, ``checked`` and ``time_s`` the number of
    checks and their CPU time. Results are returned unchanged.
    """

    def __init__(self, inner: CorrespondenceLocalizer, *, window: int = 10, min_fixes: int = 5,
                 share: float = 0.5, alpha: float = DEFAULT_ALPHA,
                 min_grade: float = DEFAULT_MIN_GRADE) -> None:
        if not callable(getattr(inner, "correspondences", None)):
            raise InputError(f"slope monitor: the {getattr(inner, 'name', '?')!r} localiser has "
                             "no correspondences(); the slope check needs the robust matcher")
        if not (1 <= min_fixes <= window and 0.0 <= share < 1.0):
            raise InputError(f"slope monitor: need 1 <= min_fixes ({min_fixes}) <= window "
                             f"({window}) and share ({share}) in [0, 1)")
        self.inner, self.name = inner, inner.name
        self.min_fixes, self.share, self.alpha, self.min_grade = min_fixes, share, alpha, min_grade
        self.checks: deque[SlopeCheck] = deque(maxlen=window)
        self.warned = False
        self.checked = 0  # fixes checked so far
        self.time_s = 0.0  # CPU seconds spent in the checks (time.process_time)

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        """The inner localiser's result for ``frame``; checks it for a slope when it is a fix."""
        corr = self.inner.correspondences(frame, prior)
        fix = corr.result
        if isinstance(fix, VisionFix) and len(corr.uv_px) >= 8:
            t0 = time.process_time()
            chk = self.check(corr.uv_px, corr.ground_ne_m, fix, prior)
            self.time_s += time.process_time() - t0
            if chk is not None:
                self.checked += 1
                self.checks.append(chk)
                self._maybe_warn()
        return fix

    def check(self, uv_px: np.ndarray, ground_ne_m: np.ndarray, fix: VisionFix,
              prior: LocalizerPrior) -> SlopeCheck | None:
        """Re-solve the fix's inliers on flat ground and test them for a slope (None when the
        re-solve fails)."""
        cfg, cam = self.inner.config, self.inner.camera
        x0 = np.array([fix.north_m, fix.east_m,
                       fix.yaw_rad if fix.yaw_rad is not None else prior.yaw_rad])
        ones = np.ones(len(uv_px))
        S = pixel_covariances(cam, x0, prior.roll_rad, prior.pitch_rad, prior.height_agl_m,
                              ground_ne_m, ones, ones, _gsd_of(self.inner, prior.height_agl_m),
                              cfg.pixel_sigma_px)
        sig_a = (prior.sigma_roll_rad, prior.sigma_pitch_rad, prior.sigma_height_m)
        refine = bool(cfg.refine_attitude) and min(sig_a) > 1e-6
        try:
            sol = solve_pose(cam, uv_px, ground_ne_m, prior.roll_rad, prior.pitch_rad,
                             prior.height_agl_m, x0, S,
                             scale_by_residuals=bool(cfg.scale_by_residuals), tol_m=1e-3,
                             attitude_sigmas=sig_a if refine else None)
        except InputError:
            return None
        return slope_check(cam, sol, uv_px, ground_ne_m, sig_a, S, self.alpha, self.min_grade)

    def _maybe_warn(self) -> None:
        n = len(self.checks)
        warned = [c for c in self.checks if c.warn]
        if self.warned or n < self.min_fixes or len(warned) <= self.share * n:
            return
        s_n = float(np.mean([c.grade_ne[0] for c in warned]))
        s_e = float(np.mean([c.grade_ne[1] for c in warned]))
        grade, azimuth = math.hypot(s_n, s_e), math.degrees(math.atan2(s_e, s_n)) % 360.0
        self.warned = True
        warnings.warn(TerrainSlopeWarning(
            f"terrain slope: {len(warned)} of the last {n} vision fixes imply a {grade:.0%} "
            f"slope rising towards {azimuth:.0f} deg that the flat ground model cannot explain "
            "(fixes biased by metres); give the map a DEM (vision.dem, docs/terrain.md)"),
            stacklevel=2)
