"""A starting point for the joint solve: per-frame camera poses by PnP, then the clock offset by a
grid search and the mount by rotation averaging.

Each frame's correspondences (ground points on the plane ``down = 0``) give the camera's own
attitude ``nav_R_cam_k`` and position by planar PnP (``cv2.SOLVEPNP_IPPE`` on the nominal
intrinsics). For a trial offset ``d`` the mount each frame implies is
``D_k(d) = R_ahrs(tau_k - d)^T nav_R_cam_k``; the true offset makes them agree best. The cost is
the robust (soft-L1) sum of the body-frame angles between ``D_k`` and their chordal mean, each
axis scaled by the AHRS noise, plus (optionally) the PnP positions against the GPS track; the
offset is the grid minimum (``step_s``) refined by a parabola.
The mount corrections then follow from the mean ``D`` and the per-frame nuisance from each frame's
PnP pose. Frames whose PnP fails are flagged (the joint solve starts them at zero).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from vision.calibration.model import Observations, corrected_camera, euler_matrices
from vision.calibration.track import NavTrack
from vision.camera import CameraModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class InitialGuess:
    """Full global 6-vector ``g`` (internal units), per-frame nuisance ``(K, 6)``, PnP success
    per frame, and the offset-grid cost curve (``offsets_s``, ``cost``) for diagnostics."""

    g: FloatArray
    nuis: FloatArray
    pnp_ok: NDArray[np.bool_]
    offsets_s: FloatArray
    cost: FloatArray


def _vee_log(R: FloatArray) -> FloatArray:
    """Rotation vectors of matrices ``(K, 3, 3)`` (exact log map, angles below pi)."""
    tr = np.clip((np.einsum("kii->k", R) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(tr)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = np.sin(th)
    scale = np.where(s > 1e-9, th / (2.0 * np.where(s > 1e-9, s, 1.0)), 0.5)
    return v * scale[:, None]


def _mean_rotation(R: FloatArray, w: FloatArray) -> FloatArray:
    U, _, Vt = np.linalg.svd(np.einsum("k,kij->ij", w, R))
    M = U @ Vt
    if np.linalg.det(M) < 0:
        U[:, -1] *= -1
        M = U @ Vt
    return np.asarray(M, float)


def pnp_poses(obs: Observations, track: NavTrack, camera: CameraModel
              ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Per-frame ``nav_R_cam`` (K, 3, 3), camera NED position (K, 3) and success flags."""
    K = obs.n_frames
    R_out = np.tile(np.eye(3), (K, 1, 1))
    c_out = np.zeros((K, 3))
    ok = np.zeros(K, bool)
    pose = track.at(obs.tau_s)
    for k in range(K):
        sel = obs.frame == k
        if sel.sum() < 6:
            continue
        ref = np.array([pose.north_m[k], pose.east_m[k], 0.0])
        obj = np.concatenate([obs.ground_ne_m[sel], np.zeros((int(sel.sum()), 1))], 1) - ref
        good, rvec, tvec = cv2.solvePnP(obj, obs.uv_px[sel], camera.K, camera.dist_coeffs,
                                        flags=cv2.SOLVEPNP_IPPE)
        if not good or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            continue
        cam_R_nav, _ = cv2.Rodrigues(rvec)
        c = -cam_R_nav.T @ tvec.ravel() + ref
        if not (np.all(np.isfinite(cam_R_nav)) and np.all(np.isfinite(c))) or c[2] >= 0.0:
            continue  # degenerate, or the camera below the ground
        R_out[k], c_out[k], ok[k] = cam_R_nav.T, c, True
    return R_out, c_out, ok


def _soft_l1(s: FloatArray, f_scale: float) -> float:
    return float(np.sum(2.0 * f_scale**2 * (np.sqrt(1.0 + s / f_scale**2) - 1.0)))


def initial_guess(obs: Observations, track: NavTrack, camera: CameraModel,
                  sigma_att_rad: FloatArray, max_offset_s: float, step_s: float = 0.01,
                  f_scale: float = 3.0, sigma_ne_m: FloatArray | None = None) -> InitialGuess:
    """The starting point (see the module docstring).

    With ``sigma_ne_m`` (K,) the grid cost also counts the PnP camera positions against the GPS
    track at ``tau - d`` (the same information the joint model has from its position priors).
    """
    nav_R_cam, c, ok = pnp_poses(obs, track, camera)
    offsets = np.arange(-max_offset_s, max_offset_s + 0.5 * step_s, step_s)
    K = obs.n_frames
    cost = np.full(offsets.size, np.inf)
    use = np.flatnonzero(ok)
    if use.size >= 2:
        for i, d in enumerate(offsets):
            p = track.at(obs.tau_s[use] - d)
            D = np.einsum("kji,kjl->kil", euler_matrices(p.roll_rad, p.pitch_rad, p.yaw_rad),
                          nav_R_cam[use])
            B = _mean_rotation(D, np.ones(use.size))
            e = _vee_log(D @ B.T) / sigma_att_rad
            cost[i] = _soft_l1(np.sum(e * e, axis=1), f_scale)
            if sigma_ne_m is not None:
                dn = (c[use, 0] - p.north_m) / sigma_ne_m[use]
                de = (c[use, 1] - p.east_m) / sigma_ne_m[use]
                cost[i] += _soft_l1(dn * dn + de * de, f_scale)
    i = int(np.argmin(cost))
    d_best = float(offsets[i]) if np.isfinite(cost[i]) else 0.0
    if 0 < i < offsets.size - 1 and np.all(np.isfinite(cost[i - 1:i + 2])):
        c0, c1, c2 = cost[i - 1], cost[i], cost[i + 1]
        den = c0 - 2.0 * c1 + c2
        if den > 0:
            d_best += float(np.clip(0.5 * (c0 - c2) / den, -1.0, 1.0)) * step_s
    g = np.zeros(6)
    g[3] = d_best
    nuis = np.zeros((K, 6))
    if use.size >= 2:
        p = track.at(obs.tau_s - d_best)
        R_ahrs = euler_matrices(p.roll_rad, p.pitch_rad, p.yaw_rad)
        D = np.einsum("kji,kjl->kil", R_ahrs[use], nav_R_cam[use])
        B = _mean_rotation(D, np.ones(use.size))

        def mount_fit(a: FloatArray) -> FloatArray:
            gg = g.copy()
            gg[:3] = a
            return np.asarray((corrected_camera(camera, gg).body_R_cam - B).ravel())

        g[:3] = least_squares(mount_fit, np.zeros(3)).x
        B_fit = corrected_camera(camera, g).body_R_cam
        g[4] = float(np.median(-c[use, 2] - p.height_agl_m[use]))
        nuis[use, :3] = _vee_log(D @ B_fit.T)
        nuis[use, 3] = c[use, 0] - p.north_m[use]
        nuis[use, 4] = c[use, 1] - p.east_m[use]
        nuis[use, 5] = c[use, 2] + p.height_agl_m[use] + g[4]
    if not math.isfinite(float(np.sum(nuis))):
        nuis = np.zeros((K, 6))
    return InitialGuess(g, nuis, ok, offsets, cost)
