"""The paper's edge matcher, reproduced as a baseline (``--matcher paper``).

Paper §III–V, step by step (frames: nav = the map's local NED, body = FRD, camera = OpenCV; pixels
follow :mod:`vision.camera`; metres, radians):

1. **Reference image** (§III): :func:`vision.render.render_reference_view` renders the map as the
   camera would see it from the *prior* pose (prior north/east, AHRS attitude with the filter's yaw,
   height above flat ground).
2. **Edges** (§IV.A): :func:`vision.localize.edges.canny_matlab` on both images, Gaussian
   ``VisionConfig.paper_gaussian_sigma_px``, thresholds ``paper_canny_t1/t2`` as fractions of the
   image's largest gradient (MATLAB semantics). The reference's invalid pixels and the camera's
   pixels beyond the horizon cut are masked, so the border of the valid area is never an edge.
3. **Features** (§IV.B): 8-connected edge chains with at least ``min_length_px`` pixels, each with
   its length, centroid and Euler number (definitions in :mod:`vision.localize.edges`).
4. **Matching** (§IV.B): a reference feature matches a camera feature when their properties are
   *similar but not necessarily identical*:

   * equal Euler number;
   * relative length difference ``|L_cam - L_ref| / max(L_cam, L_ref) <= max_rel_length_diff``
     (0.2: perspective change over one 0.2 s step alters a chain's length by a few per cent; a
     chain that broke or merged differently in the other image changes by far more and must not
     match — 0.3 let such pairs in on the synthetic test scene);
   * centroid distance ``<= centroid_tol_px``, derived from the paper's premise that features
     "move by a small amount between two 0.2 s log entries": the aircraft flies ``step_m``
     (20 m/s x 0.2 s, the paper's "approximately 5 m") and the attitude changes by up to
     ``attitude_step_deg`` (the paper's 1–2 deg). A ground point at slant range ``rho`` then moves
     by about ``f * step_m / rho`` pixels from the translation and ``f * tan(attitude_step)`` from
     the rotation, so ``centroid_tol_px = f * (step_m / rho_min + tan(attitude_step))`` with
     ``f = (fx + fy) / 2`` and ``rho_min`` the shortest slant range in the image at the prior pose
     (the nearest ground moves most). About 45 px for the default camera at 100 m.

   Candidate pairs are scored ``(d / centroid_tol_px)**2 + (rel_len / max_rel_length_diff)**2`` and
   accepted greedily from the lowest score, one-to-one. There is **no RANSAC and no geometric
   consistency check of any kind**: a wrong pair passes straight into the solution. That is the
   weakness the paper itself describes (§VI) and it is kept on purpose.
5. **Position** (§V, Fig. 2): for each pair, the reference centroid's ground point ``G`` (its
   pixel's ray at the prior pose meets the flat ground) and the camera centroid's viewing ray ``r``
   (NED, at the AHRS attitude) give the camera's north/east ``G - r_ne * h / r_down``.
6. **Average**: the ``n_average`` (3) accepted pairs with the **longest edges** (reference chain
   length; ties broken by the lower score) are averaged, as the paper averages three matches. One
   or two pairs still make a fix. Why the longest and not the lowest score: the score contains the
   centroid distance, so "most similar" prefers pairs that barely moved, i.e. pairs whose solution
   is the prior; mismatches among many short, alike edges (crop rows) are exactly those. Long edges
   are the most distinctive. Measured on the procedural map (16 frames, prior 6 m off in random
   directions, appearance ``same``, length tolerance 0.3): mean error 5.1 m for the lowest-score
   three against 2.3 m for the longest three; the regression coefficient of the fix error on the
   prior offset (1 = the fix is the prior) drops from 0.84 to 0.06.

``FixQuality``: ``matches`` = accepted pairs, ``inliers`` = pairs averaged (nothing verifies
them: ``inlier_ratio`` is just their ratio), ``reprojection_rms_px`` = RMS distance between the
used camera centroids and their ground points projected from the solved position.

Covariance (the paper has none; this is a baseline's best effort), 2×2 over (north, east) in m²,
the sum of

* the propagated attitude and height error: the Jacobian of the averaged solution with respect to
  roll, pitch, yaw and height (central differences of step 5 with the reference ground points
  held fixed) times the prior's ``sigma_*`` (fully correlated between the pairs, so averaging does
  not shrink it);
* centroid noise: ``centroid_sigma_px`` on both centroids of every used pair, propagated through
  step 5 and divided by ``K**2`` for the mean of ``K`` independent pairs;
* the spread of the used solutions: their sample covariance divided by ``K`` (``K >= 2``), or for a
  single pair, which nothing corroborates, the ground size of the matching window, ``(window)**2 /
  3`` (a uniform offset anywhere in it);
* a floor ``floor_sigma_m**2`` on each axis (centroids of edges drawn at different resolutions and
  perspectives are not the same ground point to better than about a metre).

With three samples the spread is a poor estimate: three consistent mismatches look like a good fix.
Measure coverage before trusting these ellipses (see the report of the vision issue).

The prior is used, as the paper does, to render the reference view; the solution of a correct
match does not depend on the prior's position, but the matching window does (a prior off by more
than the window finds the wrong features, the paper's closed-loop failure).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.config import VisionConfig
from fusion.errors import InputError
from fusion.localizer import LocalizerPrior
from fusion.rotations import nav_R_body_from_euler
from fusion.types import CameraFrame, FixQuality, FloatArray, NoFix, NoFixReason, VisionFix
from vision.camera import CameraModel, intersect_ground, pixel_from_ground
from vision.footprint import cut_sine, grid_rays
from vision.localize.edges import (
    EdgeFeatureSet,
    canny_matlab,
    detectable_mask,
    edge_features,
    to_gray_f32,
)
from vision.maps.base import Coverage, GeoMap
from vision.render import RenderedView, horizon_mask, render_reference_view

BoolArray = NDArray[np.bool_]

_MIN_VALID_FRACTION = 0.02  # reference views with less valid imagery than this are off the map
_STEP_PX = 0.5  # finite-difference step for the centroid Jacobians (px)
_STEP_RAD = 1e-4  # ... for attitude (rad)
_STEP_M = 0.01  # ... for height (m)


@dataclass(frozen=True, slots=True)
class PaperTolerances:
    """Tolerances of the paper matcher (see the module docstring for how each is used).

    ``step_m`` distance flown between two 0.2 s log entries (m); ``attitude_step_deg`` attitude
    change between them (deg); ``max_rel_length_diff`` relative length tolerance; ``min_length_px``
    shortest edge chain kept as a feature (px); ``n_average`` pairs averaged; ``centroid_sigma_px``
    centroid noise for the covariance (px); ``floor_sigma_m`` covariance floor per axis (m);
    ``exclude_boundary_features`` drops chains touching the image border or the masked area (their
    centroid moves with the cut, not with the ground) — on by default, see the report.
    """

    step_m: float = 5.0
    attitude_step_deg: float = 2.0
    max_rel_length_diff: float = 0.2
    min_length_px: int = 20
    n_average: int = 3
    centroid_sigma_px: float = 1.5
    floor_sigma_m: float = 1.0
    exclude_boundary_features: bool = True

    def __post_init__(self) -> None:
        for name in ("step_m", "attitude_step_deg", "max_rel_length_diff", "centroid_sigma_px",
                     "floor_sigma_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise InputError(f"paper tolerances: {name} {v} must be positive")
        if self.max_rel_length_diff >= 1.0:
            raise InputError(f"paper tolerances: max_rel_length_diff {self.max_rel_length_diff} "
                             "must be below 1")
        if self.min_length_px < 2 or self.n_average < 1:
            raise InputError("paper tolerances: min_length_px must be >= 2 and n_average >= 1")


@dataclass(frozen=True, slots=True, eq=False)
class FeatureMatches:
    """Accepted pairs, best first: indices into the reference and camera feature sets, scores."""

    ref_index: NDArray[np.int64]
    cam_index: NDArray[np.int64]
    score: FloatArray

    def __len__(self) -> int:
        return int(self.ref_index.shape[0])


def match_features(
    ref: EdgeFeatureSet,
    cam: EdgeFeatureSet,
    centroid_tol_px: float,
    max_rel_length_diff: float,
    usable_ref: BoolArray | None = None,
    usable_cam: BoolArray | None = None,
) -> FeatureMatches:
    """The paper's property matching (module docstring, step 4): greedy, one-to-one, no geometry."""
    empty = FeatureMatches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if len(ref) == 0 or len(cam) == 0:
        return empty
    d = np.linalg.norm(ref.centroid_uv[:, None, :] - cam.centroid_uv[None, :, :], axis=-1)
    lr = ref.length_px[:, None].astype(float)
    lc = cam.length_px[None, :].astype(float)
    rel = np.abs(lc - lr) / np.maximum(lr, lc)
    ok = ((ref.euler_number[:, None] == cam.euler_number[None, :])
          & (d <= centroid_tol_px) & (rel <= max_rel_length_diff))
    if usable_ref is not None:
        ok &= usable_ref[:, None]
    if usable_cam is not None:
        ok &= usable_cam[None, :]
    i, j = np.nonzero(ok)
    if i.size == 0:
        return empty
    score = (d[i, j] / centroid_tol_px) ** 2 + (rel[i, j] / max_rel_length_diff) ** 2
    order = np.lexsort((-lr[i, 0], score))  # lowest score first, longer edge on ties
    used_r = np.zeros(len(ref), bool)
    used_c = np.zeros(len(cam), bool)
    keep: list[int] = []
    for k in order:
        if not used_r[i[k]] and not used_c[j[k]]:
            used_r[i[k]] = used_c[j[k]] = True
            keep.append(int(k))
    sel = np.asarray(keep, np.int64)
    return FeatureMatches(i[sel].astype(np.int64), j[sel].astype(np.int64), score[sel])


def select_longest(length_px: NDArray[np.integer], usable: BoolArray, n: int) -> NDArray[np.int64]:
    """Indices of the ``n`` usable pairs with the longest reference edges (ties: earlier = better
    score first), longest first. Pairs must be given in score order (as :func:`match_features`)."""
    cand = np.flatnonzero(usable)
    order = np.argsort(-np.asarray(length_px)[cand], kind="stable")
    return cand[order[:n]].astype(np.int64)


def camera_ne_from_rays(
    ground_ne_m: FloatArray, rays_nav: FloatArray, height_agl_m: float
) -> FloatArray:
    """Paper §V: camera (north, east) = ground - ray_ne * height / ray_down, per row ``(K, 2)``.

    ``ground_ne_m`` (K, 2) metres, ``rays_nav`` (K, 3) NED viewing rays (any length, down > 0).
    """
    s = height_agl_m / rays_nav[:, 2]
    return ground_ne_m - rays_nav[:, :2] * s[:, None]


class PaperLocalizer:
    """The paper's matcher as a :class:`fusion.localizer.Localizer` (no yaw: 2×2 covariance)."""

    name = "paper"

    def __init__(self, geo_map: GeoMap, camera: CameraModel, config: VisionConfig | None = None,
                 tolerances: PaperTolerances | None = None) -> None:
        self.geo_map = geo_map
        self.camera = camera
        self.config = VisionConfig() if config is None else config
        self.tol = PaperTolerances() if tolerances is None else tolerances
        c = self.config
        if c.paper_canny_t1 >= c.paper_canny_t2:
            raise InputError(f"paper matcher: canny t1 {c.paper_canny_t1} must be below t2 "
                             f"{c.paper_canny_t2}")

    # ------------------------------------------------------------------ helpers
    def centroid_tolerance_px(self, nav_R_body: FloatArray, height_agl_m: float) -> float:
        """Matching window radius (px) at this attitude and height (module docstring, step 4)."""
        cam = self.camera
        _, rays = grid_rays(cam, 16)
        down = float(np.max(rays @ (nav_R_body @ cam.body_R_cam)[2]))
        rho_min = height_agl_m / max(down, 1e-6)
        f = 0.5 * (cam.fx + cam.fy)
        return f * (self.tol.step_m / rho_min + math.tan(math.radians(self.tol.attitude_step_deg)))

    def _camera_valid(self, nav_R_body: FloatArray, h: float) -> BoolArray:
        """H×W mask of camera pixels inside the horizon cut at the AHRS attitude.

        Without distortion the valid pixels form a convex set of the image plane (a plane section
        of the convex cone of rays at least the cut angle below the horizon), so when the four
        corner pixels are valid every pixel is, and the per-pixel test is skipped.
        """
        cam, c = self.camera, self.config
        if not cam.has_distortion:
            w, hh = cam.width - 1.0, cam.height - 1.0
            corners = np.array([[0.0, 0.0], [w, 0.0], [w, hh], [0.0, hh]])
            down = cam.nav_rays_from_pixel(corners, nav_R_body)[:, 2]
            if np.all(down >= cut_sine(h, c.max_slant_range_m, c.min_depression_deg)):
                return np.ones((cam.height, cam.width), bool)
        return horizon_mask(cam, nav_R_body, h, c.max_slant_range_m, c.min_depression_deg)

    def _features(self, image: NDArray[np.generic], valid: BoolArray) -> EdgeFeatureSet:
        c = self.config
        sigma = c.paper_gaussian_sigma_px
        edges = canny_matlab(image, sigma, c.paper_canny_t1, c.paper_canny_t2, valid=valid)
        return edge_features(edges, self.tol.min_length_px, detectable_mask(valid, sigma))

    def _no_fix(self, t_s: float, reason: NoFixReason, detail: str, t0: float, matches: int = 0,
                valid_overlap: float = 0.0) -> NoFix:
        q = FixQuality(matches=matches, valid_overlap=valid_overlap,
                       time_ms=(time.perf_counter() - t0) * 1e3, matcher=self.name)
        return NoFix(t_s, reason, detail, q)

    def _off_map_reason(self, nav_R_body: FloatArray, ne: tuple[float, float],
                        h: float) -> NoFixReason:
        c = self.config
        _, rays = grid_rays(self.camera, 12)
        hit = intersect_ground(rays @ (nav_R_body @ self.camera.body_R_cam).T, ne, h,
                               c.max_slant_range_m, c.min_depression_deg)
        pts = np.stack([hit.north_m[hit.valid], hit.east_m[hit.valid]], axis=-1)
        codes = self.geo_map.coverage_at_ne(pts)
        return NoFixReason.MAP_GAP if np.any(codes == Coverage.GAP) else NoFixReason.OFF_MAP

    # ------------------------------------------------------------------ the protocol
    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        """Register ``frame`` against the reference view rendered at ``prior`` (see module doc)."""
        t0 = time.perf_counter()
        t_s = frame.t_s
        cam, c = self.camera, self.config
        img = frame.image
        if img.shape[:2] != (cam.height, cam.width):
            return self._no_fix(t_s, NoFixReason.UNREADABLE_FRAME,
                                f"frame is {img.shape[1]}x{img.shape[0]} px, camera is "
                                f"{cam.width}x{cam.height}", t0)
        try:
            gray = to_gray_f32(img)
        except InputError as exc:
            return self._no_fix(t_s, NoFixReason.UNREADABLE_FRAME, str(exc), t0)
        h = float(prior.height_agl_m)
        if not (math.isfinite(h) and h > 0.0):
            raise InputError(f"paper matcher: prior height above ground {h} m must be positive")
        pose = (prior.north_m, prior.east_m, prior.roll_rad, prior.pitch_rad, prior.yaw_rad)
        if not all(math.isfinite(v) for v in pose):
            raise InputError(f"paper matcher: prior position/attitude {pose} is not finite")
        R = nav_R_body_from_euler(prior.roll_rad, prior.pitch_rad, prior.yaw_rad)
        ne = (float(prior.north_m), float(prior.east_m))
        if cut_sine(h, c.max_slant_range_m, c.min_depression_deg) >= 1.0:
            return self._no_fix(t_s, NoFixReason.ABOVE_HORIZON,
                                f"height {h:.0f} m exceeds the slant range limit", t0)
        cam_valid = self._camera_valid(R, h)
        if not cam_valid.any():
            return self._no_fix(t_s, NoFixReason.ABOVE_HORIZON,
                                "no pixel sees the ground inside the horizon cut", t0)
        ref = render_reference_view(self.geo_map, cam, R, ne, h, c.max_slant_range_m,
                                    c.min_depression_deg)
        overlap = ref.valid_fraction
        if overlap < _MIN_VALID_FRACTION:
            return self._no_fix(t_s, self._off_map_reason(R, ne, h),
                                f"reference view has {100 * overlap:.1f} % valid imagery", t0,
                                valid_overlap=overlap)
        f_cam = self._features(gray, cam_valid)
        if len(f_cam) == 0:
            return self._no_fix(t_s, NoFixReason.FEATURELESS, "no edge features in the frame", t0,
                                valid_overlap=overlap)
        f_ref = self._features(ref.image, ref.valid)
        if len(f_ref) == 0:
            return self._no_fix(t_s, NoFixReason.FEATURELESS,
                                "no edge features in the reference view", t0, valid_overlap=overlap)
        tol_px = self.centroid_tolerance_px(R, h)
        excl = self.tol.exclude_boundary_features
        m = match_features(f_ref, f_cam, tol_px, self.tol.max_rel_length_diff,
                           ~f_ref.touches_boundary if excl else None,
                           ~f_cam.touches_boundary if excl else None)
        # Ground points of the reference centroids, viewing rays of the camera centroids.
        uv_ref = f_ref.centroid_uv[m.ref_index]
        uv_cam = f_cam.centroid_uv[m.cam_index]
        g = ref.ground_from_pixel(uv_ref)
        rays = cam.nav_rays_from_pixel(uv_cam, R)
        usable = g.valid & (rays[:, 2] >= cut_sine(h, c.max_slant_range_m, c.min_depression_deg))
        if len(m) > 0 and not usable.any():
            return self._no_fix(t_s, NoFixReason.DEGENERATE_GEOMETRY,
                                f"{len(m)} matches, none with a usable ground ray", t0,
                                matches=len(m), valid_overlap=overlap)
        idx = select_longest(f_ref.length_px[m.ref_index], usable, self.tol.n_average)
        if idx.size == 0:
            return self._no_fix(t_s, NoFixReason.TOO_FEW_INLIERS,
                                f"no feature pair matched ({len(f_ref)} reference, {len(f_cam)} "
                                f"camera features, window {tol_px:.0f} px)", t0,
                                valid_overlap=overlap)
        ground = np.stack([g.north_m[idx], g.east_m[idx]], axis=-1)
        sols = camera_ne_from_rays(ground, rays[idx], h)
        p = sols.mean(axis=0)
        cov = self._covariance(prior, R, h, ground, uv_ref[idx], uv_cam[idx], sols, tol_px, ref)
        uv_hat, _ = pixel_from_ground(cam, R, (float(p[0]), float(p[1])), h, ground)
        resid = np.nan_to_num(uv_hat - uv_cam[idx], nan=float(tol_px))
        rms = float(np.sqrt(np.mean(np.sum(resid**2, axis=-1))))
        ms = (time.perf_counter() - t0) * 1e3
        q = FixQuality(inliers=int(idx.size), matches=len(m), inlier_ratio=idx.size / len(m),
                       reprojection_rms_px=rms, valid_overlap=overlap, time_ms=ms,
                       matcher=self.name)
        return VisionFix(t_s, float(p[0]), float(p[1]), cov, None, q)

    # ------------------------------------------------------------------ covariance
    def _solve_mean(self, ground: FloatArray, uv_cam: FloatArray, roll: float, pitch: float,
                    yaw: float, h: float) -> FloatArray:
        R = nav_R_body_from_euler(roll, pitch, yaw)
        rays = self.camera.nav_rays_from_pixel(uv_cam, R)
        rays[:, 2] = np.maximum(rays[:, 2], 1e-6)
        return camera_ne_from_rays(ground, rays, h).mean(axis=0)

    def _covariance(self, prior: LocalizerPrior, R: FloatArray, h: float, ground: FloatArray,
                    uv_ref: FloatArray, uv_cam: FloatArray, sols: FloatArray, tol_px: float,
                    ref: RenderedView) -> FloatArray:
        """2×2 covariance of the averaged fix (module docstring, "Covariance")."""
        K = ground.shape[0]
        att = (prior.roll_rad, prior.pitch_rad, prior.yaw_rad, h)
        sig = (prior.sigma_roll_rad, prior.sigma_pitch_rad, prior.sigma_yaw_rad,
               prior.sigma_height_m)
        steps = (_STEP_RAD, _STEP_RAD, _STEP_RAD, _STEP_M)
        J = np.zeros((2, 4))
        for k in range(4):
            hi, lo = list(att), list(att)
            hi[k] += steps[k]
            lo[k] -= steps[k]
            J[:, k] = (self._solve_mean(ground, uv_cam, *hi) - self._solve_mean(ground, uv_cam, *lo)
                       ) / (2 * steps[k])
        cov = J @ np.diag(np.square(sig)) @ J.T
        # Centroid noise on both images, per pair, independent between pairs.
        s_px = self.tol.centroid_sigma_px
        pix = np.zeros((2, 2))
        win = np.zeros(K)
        for k in range(K):
            for du in (np.array([_STEP_PX, 0.0]), np.array([0.0, _STEP_PX])):
                g_k, u_k = ground[k:k + 1], uv_cam[k:k + 1]
                jc = (self._solve_mean(g_k, u_k + du, *att)
                      - self._solve_mean(g_k, u_k - du, *att)) / (2 * _STEP_PX)
                hit = ref.ground_from_pixel(np.stack([uv_ref[k] + du, uv_ref[k] - du]))
                jr = np.array([hit.north_m[0] - hit.north_m[1], hit.east_m[0] - hit.east_m[1]]) / (
                    2 * _STEP_PX)
                pix += s_px**2 * (np.outer(jc, jc) + np.outer(jr, jr))
                win[k] = max(win[k], float(np.linalg.norm(jc)))
        cov += pix / K**2
        if K >= 2:
            cov += np.cov(sols.T, ddof=1) / K
        else:
            w = float(win[0]) * tol_px  # ground size of the matching window (m)
            cov += np.eye(2) * w**2 / 3.0
        cov += np.eye(2) * self.tol.floor_sigma_m**2
        return 0.5 * (cov + cov.T)
