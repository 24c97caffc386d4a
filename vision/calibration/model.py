"""The calibration's measurement model: camera pixels of known ground points, as a function of the
mount corrections, the video time offset, a height bias, the focal scale and per-frame pose
corrections.

Frames: map NED (metres; the flat ground is ``down = 0``), body FRD, OpenCV camera, pixels with the
centre convention of :mod:`vision.camera`. For frame ``k`` captured at camera time ``tau_k``:

* autopilot time ``t_k = tau_k - video_offset_s`` (``docs/conventions.md``: camera clock minus
  autopilot clock);
* ``nav_R_body_k = R_ahrs(t_k) @ Exp(dtheta_k)``: the AHRS attitude interpolated at ``t_k``
  perturbed by a small body-frame rotation vector ``dtheta_k`` (the AHRS's own error at that
  frame, with a Gaussian prior of the AHRS noise);
* camera position ``(N_gps(t_k) + dN_k, E_gps(t_k) + dE_k, -(h_baro(t_k) + height_bias_m) + dD_k)``:
  GPS and baro interpolated at ``t_k``, plus per-frame corrections with Gaussian priors (GPS and
  height noise);
* ``body_R_cam`` of the nominal camera with ``tilt_down_deg``, ``mount_roll_deg`` and
  ``mount_yaw_deg`` increased by the three mount corrections, and ``fx, fy`` times ``exp(focal)``.

The per-frame corrections are nuisance parameters: the image of a plane fixes the camera's full
pose, so they soak up the AHRS and GPS noise of each frame instead of leaving it as correlated
pixel residuals; what stays common to all frames — the mount, the clock offset, the height bias —
is the estimate. Global unknowns, internal units: ``tilt, roll, yaw`` (rad), ``offset`` (s),
``height`` (m), ``focal`` (log scale).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vision.calibration.track import NavTrack
from vision.camera import CameraModel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

GLOBAL_NAMES = ("tilt", "roll", "yaw", "offset", "height", "focal")
N_FRAME = 6  # per-frame nuisance: dtheta (3, rad, body frame), dN, dE, dD (m)
BEHIND_CAMERA_PX = 1000.0
"""Residual (px) given to a ground point that falls behind the camera (never NaN)."""


def euler_matrices(roll: FloatArray, pitch: FloatArray, yaw: FloatArray) -> FloatArray:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` for arrays of angles (rad): shape ``(K, 3, 3)``."""
    cr, sr, cp, spi, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                              np.cos(yaw), np.sin(yaw))
    R = np.empty((np.size(roll), 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * spi * sr - sy * cr
    R[:, 0, 2] = cy * spi * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * spi * sr + cy * cr
    R[:, 1, 2] = sy * spi * cr - cy * sr
    R[:, 2, 0] = -spi
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def exp_so3(w: FloatArray) -> FloatArray:
    """Rotation matrices ``(K, 3, 3)`` of rotation vectors ``w`` ``(K, 3)`` (Rodrigues)."""
    w = np.asarray(w, dtype=float).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-8
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th) / safe)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th)) / safe**2)
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def corrected_camera(nominal: CameraModel, g: FloatArray) -> CameraModel:
    """The nominal camera with global corrections ``g`` (full 6-vector, internal units) applied."""
    s = math.exp(float(g[5]))
    return dataclasses.replace(
        nominal, tilt_down_deg=nominal.tilt_down_deg + math.degrees(g[0]),
        mount_roll_deg=nominal.mount_roll_deg + math.degrees(g[1]),
        mount_yaw_deg=nominal.mount_yaw_deg + math.degrees(g[2]),
        fx=nominal.fx * s, fy=nominal.fy * s)


@dataclass(frozen=True, slots=True, eq=False)
class Observations:
    """All correspondences of the frames in one solve.

    ``tau_s`` (K,) camera capture times; ``uv_px`` (P, 2) observed camera pixels; ``ground_ne_m``
    (P, 2) their ground points (north, east on the flat ground); ``frame`` (P,) the frame index
    0..K-1 of each point.
    """

    tau_s: FloatArray
    uv_px: FloatArray
    ground_ne_m: FloatArray
    frame: IntArray

    @property
    def n_frames(self) -> int:
        return int(self.tau_s.size)

    def subset(self, keep_frames: NDArray[np.bool_], keep_points: NDArray[np.bool_]) -> Observations:
        """Only the kept frames (re-indexed) and, within them, the kept points."""
        new_index = np.cumsum(keep_frames) - 1
        pts = keep_points & keep_frames[self.frame]
        return Observations(self.tau_s[keep_frames], self.uv_px[pts], self.ground_ne_m[pts],
                            new_index[self.frame[pts]])


@dataclass(frozen=True, slots=True, eq=False)
class Problem:
    """One least-squares problem: observations, track, nominal camera and the noise model.

    ``free`` (6,) bool selects the estimated globals (the others stay at 0); ``sigma_prior_g`` (6,)
    their weak Gaussian priors (internal units); ``sigma_att_rad`` (3,) the per-frame body-rotation
    prior (roll, pitch, yaw axes); ``sigma_ne_m`` (K,) and ``sigma_d_m`` the per-frame position
    priors; ``sigma_px`` the pixel noise.
    """

    obs: Observations
    track: NavTrack
    nominal: CameraModel
    free: NDArray[np.bool_]
    sigma_prior_g: FloatArray
    sigma_att_rad: FloatArray
    sigma_ne_m: FloatArray
    sigma_d_m: float
    sigma_px: float

    @property
    def n_global(self) -> int:
        return int(self.free.sum())

    @property
    def n_params(self) -> int:
        return self.n_global + N_FRAME * self.obs.n_frames

    def full_globals(self, xg: FloatArray) -> FloatArray:
        """The full global 6-vector from the free ones (the others are 0)."""
        g = np.zeros(len(GLOBAL_NAMES))
        g[self.free] = xg
        return g

    def split(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(g, nuisance)``: the full global 6-vector and the ``(K, 6)`` per-frame corrections."""
        g = np.zeros(len(GLOBAL_NAMES))
        g[self.free] = x[: self.n_global]
        return g, x[self.n_global:].reshape(-1, N_FRAME)

    def camera_poses(self, g: FloatArray, nuis: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``nav_R_cam`` (K, 3, 3) and the camera position in NED ``(K, 3)`` for every frame."""
        cam = corrected_camera(self.nominal, g)
        pose = self.track.at(self.obs.tau_s - g[3])
        nav_R_body = euler_matrices(pose.roll_rad, pose.pitch_rad, pose.yaw_rad) @ exp_so3(
            nuis[:, :3])
        c = np.stack([pose.north_m + nuis[:, 3], pose.east_m + nuis[:, 4],
                      -(pose.height_agl_m + g[4]) + nuis[:, 5]], axis=1)
        return nav_R_body @ cam.body_R_cam, c

    def predicted_px(self, g: FloatArray, nuis: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Predicted pixels (P, 2) of every ground point and whether it is in front of the camera."""
        nav_R_cam, c = self.camera_poses(g, nuis)
        f = self.obs.frame
        d = np.concatenate([self.obs.ground_ne_m, np.zeros((f.size, 1))], axis=1) - c[f]
        p_cam = np.einsum("pji,pj->pi", nav_R_cam[f], d)  # nav_R_cam^T d
        front = p_cam[:, 2] > 1e-3
        p_cam[~front, 2] = 1.0
        uv, _ = corrected_camera(self.nominal, g).pixel_from_cam_point(p_cam)
        return uv, front

    def pixel_residuals(self, g: FloatArray, nuis: FloatArray) -> FloatArray:
        """Predicted minus observed pixels (P, 2); BEHIND_CAMERA_PX for points behind the camera."""
        uv, front = self.predicted_px(g, nuis)
        r = uv - self.obs.uv_px
        r[~front] = BEHIND_CAMERA_PX
        return r

    def prior_sigmas(self) -> FloatArray:
        """Per-frame prior sigmas ``(K, 6)``: body rotation (rad) then N, E, D position (m)."""
        K = self.obs.n_frames
        return np.concatenate([np.broadcast_to(self.sigma_att_rad, (K, 3)),
                               np.stack([self.sigma_ne_m, self.sigma_ne_m,
                                         np.full(K, self.sigma_d_m)], axis=1)], axis=1)
