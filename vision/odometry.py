"""Frame-to-frame visual odometry over flat ground: the camera's horizontal displacement between
two consecutive frames, with its covariance (a velocity source for the filter).

The cross-appearance registration against the map (:mod:`vision.localize`) fails where the ground
is featureless *in the map's appearance* — a ploughed field, an old reference. Two consecutive
camera frames share one appearance and overlap by most of the footprint, so their ground texture
can still be tracked: the displacement they give observes the ground velocity, hence the wind, and
bounds dead reckoning's drift until the next absolute fix.

Method (frames of ``docs/conventions.md``; one call per frame, the previous frame kept; the grey
image halved once by default, ``half_resolution``):

1. Shi–Tomasi corners in the previous frame (``cv2.goodFeaturesToTrack``, low quality level),
   kept where the ray hits the ground within ``max_slant_range_m`` and below
   ``min_depression_deg``;
2. pyramidal Lucas–Kanade tracking into the current frame with a forward–backward check
   (``fb_max_px``);
3. inliers by RANSAC on the homography the ground plane induces between the two images
   (``ransac_px``; independent of the AHRS attitude — a PnP RANSAC on the back-projected points
   lost most frames: measured 23 of 64 pairs against 60 of 64 on the tuning seed's featureless
   field);
4. each inlier of the previous frame back-projected onto flat ground with the previous frame's
   AHRS attitude and height: ground points in local NED metres relative to the previous camera
   (camera at ``(0, 0, -h)``);
5. the current camera's pose from those ground points and their tracked pixels
   (``cv2.solvePnP`` from the AHRS attitude, then Levenberg–Marquardt): its centre's north/east
   is the displacement.

The displacement is expressed in the axes the previous frame's **AHRS yaw** defines — a heading
bias ``b`` (true yaw = AHRS yaw − b) rotates it by ``+b``;
:class:`fusion.models.DisplacementMeasurement` models that. Covariance: the pose solve's (residual
variance × ``(JᵀJ)⁻¹``, propagated to the camera centre) plus the previous frame's roll/pitch
error: the ground it back-projects is shifted and stretched, which moves the solved displacement
by about ``k |d| σ_att`` per axis, ``k = ATTITUDE_ERROR_GAIN`` (docs/fusion.md says where it comes
from). The AHRS yaw noise, the airspeed noise and the height's scale error are the navigator's to
add (:func:`fusion.models.displacement_measurement`): they depend on its inputs.

Failures return ``None`` with :attr:`FrameOdometer.last_failure` saying why (first frame, frames
too far apart in time, too few corners or tracks, PnP failed, implausible motion); they never raise
for a bad image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.errors import InputError, InvalidSampleError
from fusion.rotations import nav_R_body_from_euler
from fusion.types import AttitudeSample, CameraFrame, FrameMotion
from vision.camera import CameraModel
from vision.localize.view import Reject, body_R_cam, read_gray

if TYPE_CHECKING:
    from fusion.config import FbnavConfig

FloatArray = NDArray[np.float64]

ATTITUDE_ERROR_GAIN = 3.0
"""Displacement error per unit displacement and radian of the previous frame's roll/pitch error
(1-sigma, per axis; see the module doc)."""


@dataclass(frozen=True, slots=True)
class OdometryParams:
    """Tuning of :class:`FrameOdometer` (pixels of the camera image, metres, seconds)."""

    max_corners: int = 250
    """Corners detected in the previous frame."""
    min_inliers: int = 25
    """Fewest PnP inliers that make a displacement."""
    max_interval_s: float = 0.6
    """Frames further apart in time are not paired (the overlap and the linear model degrade)."""
    fb_max_px: float = 0.3
    """Forward–backward Lucas–Kanade disagreement above which a track is dropped."""
    ransac_px: float = 1.0
    """PnP RANSAC inlier threshold."""
    max_slant_range_m: float = 200.0
    """Corners whose ground point is further than this from the camera are not used."""
    min_depression_deg: float = 10.0
    """Corners whose ray is less steep than this below the horizon are not used."""
    max_speed_mps: float = 80.0
    """A displacement faster than this over the interval is refused as implausible."""
    attitude_sigma_rad: float = math.radians(0.7)
    """The previous frame's roll/pitch error (the ground stretch it causes enters the covariance)."""
    oblique_attitude_gain: bool = False
    """Scale the attitude term by ``(ρ / h)²`` along the optical axis over its value in level
    flight, ``cos²θ_level / cos²θ`` with ``θ`` the axis' off-nadir angle (a roll/pitch error moves
    a ground point by about ``δ ρ² / h``), never below 1: ×1.7 in a 40° bank, ×4 in 60° with the
    45° camera (docs/fusion.md, *steep banks*)."""
    half_resolution: bool = True
    """Track on the image halved once (``cv2.pyrDown``): ~3x cheaper; the pixel thresholds above
    are in that image's pixels. The filter's input-noise terms dominate the measurement's
    variance either way (docs/fusion.md)."""

    def __post_init__(self) -> None:
        ok = (self.max_corners >= 10 and self.min_inliers >= 6
              and all(math.isfinite(v) and v > 0.0 for v in (
                  self.max_interval_s, self.fb_max_px, self.ransac_px, self.max_slant_range_m,
                  self.max_speed_mps))
              and 0.0 < self.min_depression_deg < 90.0
              and math.isfinite(self.attitude_sigma_rad) and self.attitude_sigma_rad >= 0.0)
        if not ok:
            raise InputError(f"odometry parameters out of range: {self}")


@dataclass(frozen=True, slots=True)
class _Kept:
    """The previous frame: grey image, capture time, nav_R_body, height above ground."""

    gray: NDArray[np.uint8]
    t_s: float
    nav_R_body: FloatArray  # noqa: N815 (the conventions' frame name)
    height_agl_m: float


_LK: dict[str, Any] = dict(winSize=(21, 21), maxLevel=3,
                          criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))


def _corners(gray: NDArray[np.uint8], max_corners: int) -> NDArray[np.float64] | None:
    """Shi–Tomasi corners (a low quality level: the weak texture of a field is what there is)."""
    pts = cv2.goodFeaturesToTrack(gray, max_corners, 0.001, 5, blockSize=5)
    return None if pts is None else np.asarray(pts.reshape(-1, 2), dtype=np.float64)


def half_resolution_K(K: FloatArray) -> FloatArray:
    """The intrinsic matrix of an image halved by ``cv2.pyrDown`` (pixel centres at integer
    coordinates: ``x_half = (x + 0.5) / 2 − 0.5``)."""
    out = np.array(K, dtype=float, copy=True)
    out[0, 0] *= 0.5
    out[1, 1] *= 0.5
    out[0, 2] = (K[0, 2] + 0.5) * 0.5 - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * 0.5 - 0.5
    return out


class FrameOdometer:
    """Stateful frame-to-frame odometer (implements :class:`fusion.localizer.Odometer`).

    :meth:`measure` takes each frame with its AHRS attitude and height above ground and returns
    the displacement since the previous frame (:class:`fusion.types.FrameMotion`) or ``None``.
    """

    name = "lk-pnp"

    def __init__(self, camera: CameraModel, params: OdometryParams | None = None) -> None:
        self.camera = camera
        self.params = params or OdometryParams()
        self.last_failure = ""
        self._prev: _Kept | None = None
        K = np.array(camera.K, dtype=float)
        self._K = half_resolution_K(K) if self.params.half_resolution else K
        self._K_inv = np.linalg.inv(self._K)
        self._level_axis_down = float((body_R_cam(self.camera) @ np.array([0.0, 0.0, 1.0]))[2])

    def reset(self) -> None:
        """Forget the previous frame (the next call starts a new pair)."""
        self._prev = None

    def remember(self, frame: CameraFrame, attitude: AttitudeSample, height_agl_m: float) -> None:
        """Keep ``frame`` as the previous frame without measuring (grey conversion only)."""
        self._keep(frame, attitude, height_agl_m)

    def measure(self, frame: CameraFrame, attitude: AttitudeSample,
                height_agl_m: float) -> FrameMotion | None:
        """The displacement from the previous frame to ``frame`` (``None``: see ``last_failure``).

        ``attitude`` is the AHRS attitude at the frame's capture time (radians, ZYX), uncorrected;
        ``height_agl_m`` the camera height above the ground (m, > 0).
        """
        prev = self._prev
        cur = self._keep(frame, attitude, height_agl_m)
        if cur is None:
            return None
        if prev is None:
            return self._fail("first frame of a pair")
        dt = cur.t_s - prev.t_s
        if not (0.0 < dt <= self.params.max_interval_s):
            return self._fail(f"frames {dt:.3f} s apart (pairs need 0 < dt <= "
                              f"{self.params.max_interval_s} s)")
        return self._pair(prev, cur)

    # -- internals -------------------------------------------------------------------------------
    def _keep(self, frame: CameraFrame, attitude: AttitudeSample, height_agl_m: float) -> _Kept | None:
        """Make ``frame`` the previous frame (``None`` and no previous frame if unusable)."""
        if not (math.isfinite(height_agl_m) and height_agl_m > 0.0):
            raise InputError(f"odometry: height above ground {height_agl_m} m must be positive")
        try:
            gray = read_gray(frame, self.camera)
        except Reject as exc:
            self._prev = None
            self._fail(f"frame t={frame.t_s} s unusable: {exc}")
            return None
        if self.params.half_resolution:
            gray = np.asarray(cv2.pyrDown(gray), dtype=np.uint8)
        R = nav_R_body_from_euler(attitude.roll_rad, attitude.pitch_rad, attitude.yaw_rad)
        self._prev = _Kept(gray, frame.t_s, R, float(height_agl_m))
        return self._prev

    def _fail(self, why: str) -> FrameMotion | None:
        """Record why no displacement came out (``last_failure``); ``None``."""
        self.last_failure = why
        return None

    def _ground(self, uv: FloatArray, kept: _Kept) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Ground points (N, 3) NED relative to the camera's nadir, and which pixels hit usable
        ground (below ``min_depression_deg``, within ``max_slant_range_m``)."""
        p = self.params
        rays = (kept.nav_R_body @ body_R_cam(self.camera)
                @ (self._K_inv @ np.column_stack([uv, np.ones(len(uv))]).T)).T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        down = rays[:, 2]
        ok = down > math.sin(math.radians(p.min_depression_deg))
        s = np.where(ok, kept.height_agl_m / np.where(ok, down, 1.0), np.inf)
        ok &= s <= p.max_slant_range_m
        g = rays * s[:, None]
        g[:, 2] = 0.0
        return g, ok

    def _pair(self, prev: _Kept, cur: _Kept) -> FrameMotion | None:
        p = self.params
        uv0 = _corners(prev.gray, p.max_corners)
        if uv0 is None or len(uv0) < p.min_inliers:
            return self._fail(f"{0 if uv0 is None else len(uv0)} corners in the previous frame "
                              f"(need {p.min_inliers})")
        g, ok = self._ground(uv0, prev)
        uv0, g = uv0[ok], g[ok]
        if len(uv0) < p.min_inliers:
            return self._fail(f"{len(uv0)} corners on usable ground (need {p.min_inliers})")
        p0 = uv0.astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev.gray, cur.gray, p0, None, **_LK)
        if p1 is None:
            return self._fail("optical flow failed")
        pb, st_b, _ = cv2.calcOpticalFlowPyrLK(cur.gray, prev.gray, p1, None, **_LK)
        fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
        keep = (st.ravel() == 1) & (st_b.ravel() == 1) & (fb <= p.fb_max_px)
        uv1 = p1.reshape(-1, 2)[keep].astype(np.float64)
        g = g[keep]
        if len(uv1) < p.min_inliers:
            return self._fail(f"{len(uv1)} consistent tracks (need {p.min_inliers})")
        # ground points relative to the previous camera: the previous camera is at (0, 0, -h0)
        obj = np.ascontiguousarray(g)  # the ground plane is z = 0 (NED, down positive)
        cam_R_nav = (cur.nav_R_body @ body_R_cam(self.camera)).T
        c_guess = np.array([0.0, 0.0, -cur.height_agl_m])
        rvec0, _ = cv2.Rodrigues(cam_R_nav)
        tvec0 = -cam_R_nav @ c_guess
        # inliers: the ground plane induces a homography between the two images (RANSAC on it is
        # independent of the AHRS attitude); the pose is then solved on those inliers
        Hm, mask = cv2.findHomography(uv0[keep], uv1, cv2.RANSAC, p.ransac_px)
        if Hm is None or mask is None or int(mask.sum()) < p.min_inliers:
            return self._fail(f"{0 if mask is None else int(mask.sum())} homography inliers among "
                              f"{len(uv1)} tracks (need {p.min_inliers})")
        inl = np.flatnonzero(mask.ravel())
        obj_i, uv_i = obj[inl], uv1[inl]
        try:
            ok_pnp, rvec, tvec = cv2.solvePnP(obj_i, uv_i, self._K, None, rvec0.copy(),
                                              tvec0.reshape(3, 1).copy(), useExtrinsicGuess=True,
                                              flags=cv2.SOLVEPNP_ITERATIVE)
            if not ok_pnp:
                return self._fail("PnP failed")
            rvec, tvec = cv2.solvePnPRefineLM(obj_i, uv_i, self._K, None, rvec, tvec)
            proj, J = cv2.projectPoints(obj_i, rvec, tvec, self._K, None)
        except cv2.error as exc:
            return self._fail(f"PnP failed: {str(exc).strip().splitlines()[-1][:80]}")
        res = (proj.reshape(-1, 2) - uv_i).ravel()
        n = len(inl)
        dof = max(2 * n - 6, 1)
        s2 = float(res @ res) / dof
        Jp = J[:, :6]
        try:
            cov_pose = s2 * np.linalg.inv(Jp.T @ Jp)
        except np.linalg.LinAlgError:
            return self._fail("degenerate PnP geometry")
        centre, Jc = _centre_and_jacobian(np.asarray(rvec, dtype=float).ravel(),
                                          np.asarray(tvec, dtype=float).ravel())
        cov_c = Jc @ cov_pose @ Jc.T
        d = centre[:2]
        dt = cur.t_s - prev.t_s
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(cov_c))):
            return self._fail("PnP gave a non-finite pose")
        if float(np.hypot(d[0], d[1])) > p.max_speed_mps * dt:
            return self._fail(f"implausible displacement {np.hypot(d[0], d[1]):.1f} m in "
                              f"{dt:.3f} s")
        gain = ATTITUDE_ERROR_GAIN
        if p.oblique_attitude_gain:  # (rho / h)^2 along the optical axis over level flight's
            down = float((prev.nav_R_body @ body_R_cam(self.camera) @ np.array([0.0, 0.0, 1.0]))[2])
            if down > 1e-3 and self._level_axis_down > 1e-3:
                gain *= max((self._level_axis_down / down) ** 2, 1.0)
        stretch = (gain * float(np.hypot(d[0], d[1])) * p.attitude_sigma_rad) ** 2
        cov = cov_c[:2, :2] + stretch * np.eye(2)
        cov = 0.5 * (cov + cov.T)
        try:
            motion = FrameMotion(prev.t_s, cur.t_s, float(d[0]), float(d[1]), cov, tracks=len(uv1),
                                 inliers=n, rms_px=math.sqrt(float(res @ res) / n))
        except InvalidSampleError as exc:
            return self._fail(f"degenerate displacement: {exc}")
        self.last_failure = ""
        return motion


def make_odometer(config: FbnavConfig, camera: CameraModel) -> FrameOdometer | None:
    """The odometer ``config.vision.odometry`` asks for, ``None`` when it is ``off``: the default
    :class:`OdometryParams` with the AHRS roll/pitch sigma of ``config.sensors`` (what
    ``fbnav replay`` and ``fbnav link`` both use)."""
    if config.vision.odometry == "off":
        return None
    return FrameOdometer(camera, OdometryParams(
        attitude_sigma_rad=math.radians(config.sensors.attitude_sigma_deg),
        oblique_attitude_gain=config.vision.odometry_oblique))


def _centre(rvec: FloatArray, tvec: FloatArray) -> FloatArray:
    R, _ = cv2.Rodrigues(rvec)
    return np.asarray(-R.T @ tvec, dtype=float)


def _centre_and_jacobian(rvec: FloatArray, tvec: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Camera centre ``-Rᵀ t`` and its 3×6 Jacobian over ``(rvec, tvec)`` (central differences)."""
    c = _centre(rvec, tvec)
    J = np.empty((3, 6))
    h = 1e-6
    for k in range(6):
        dp = np.zeros(6)
        dp[k] = h
        J[:, k] = (_centre(rvec + dp[:3], tvec + dp[3:]) - _centre(rvec - dp[:3], tvec - dp[3:])) \
            / (2 * h)
    return c, J
