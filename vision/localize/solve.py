"""Ray–ground least squares: camera north, east and yaw from pixel ↔ ground correspondences.

Model (frames of ``docs/conventions.md``): the camera sits ``height_agl_m`` above flat ground at
``(north_m, east_m)`` in the map's NED frame with body attitude
``nav_R_body = Rz(yaw) Ry(pitch) Rx(roll)``. A ground point ``g = (g_n, g_e, 0)`` is seen in the
camera frame at ``p_cam = cam_R_nav (g - c)`` with ``c = (north, east, -height)`` and projected with
the full lens model (pinhole + Brown–Conrady distortion, :class:`vision.camera.CameraModel`) to a
**distorted** pixel ``(u, v)``. Each correspondence contributes the 2-vector residual
``r_i = project(g_i; x) - uv_i`` in pixels.

Unknowns: ``x = (north_m, east_m, yaw_rad)``; roll, pitch and height are taken as given (the AHRS
and barometer). Optionally (``attitude_sigmas``) roll, pitch and height become unknowns too, tied
to the given values by Gaussian priors with those sigmas (PnP with the AHRS attitude as a prior).

Solve: Gauss–Newton with Levenberg damping on ``sum_i r_i^T S_i^-1 r_i`` (+ prior terms), ``S_i``
the 2×2 pixel covariance of correspondence ``i`` (a scalar sigma means ``S_i = sigma^2 I``);
analytic Jacobian (pinhole and distortion). Far features need no special weighting: a fixed pixel
error at slant range ``rho`` is a ground error ``~ rho^2 / (f h)``, so residuals weighted in pixels
give far ground points automatically the small weight their large ground uncertainty deserves.

Covariance over ``(north_m, east_m, yaw_rad)`` (m², m·rad, rad²): ``(J^T S^-1 J)^-1``, the pixel
information optionally divided by the a-posteriori variance factor ``chi2 / (2N - dof)`` when that
exceeds 1. With fixed attitude, :func:`attitude_jacobian` gives ``d x / d (roll, pitch, height)``
by the implicit-function theorem (``-(J^T W J)^-1 J^T W dr/da``; the first-order limit of
re-solving with perturbed inputs) and :func:`inflate` adds ``J_a Sigma_a J_a^T``. With the
attitude priors the 3×3 block of the 6×6 inverse is the covariance: it equals
``Sigma_px + J_a Sigma_a J_a^T`` when the image carries no attitude information and is smaller
when it does.

:func:`ransac_similarity` is the robust verification before it: a seeded MSAC over 2-point
similarities (rotation, uniform scale, translation — what a pose error in north/east/yaw and
height does to a flat-ground view rectified at the prior pose) with per-point thresholds.

Pure numpy; no OpenCV. Errors: one-line :class:`fusion.errors.InputError` for malformed inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError
from fusion.rotations import wrap_pi
from vision.camera import CameraModel
from vision.localize.kernels import lm_pose, pose_matrices, project_points

FloatArray = NDArray[np.float64]

_MIN_DEPTH_M = 1e-3


@dataclass(frozen=True, slots=True, eq=False)
class PoseSolution:
    """Result of :func:`solve_pose`.

    ``north_m, east_m`` camera position (NED metres), ``yaw_rad`` body yaw wrapped to [-pi, pi);
    ``roll_rad, pitch_rad, height_agl_m`` the attitude and height used (solved with priors, or
    given). ``covariance`` 3×3 over (north, east, yaw) from the pixel noise (and the attitude
    priors when solved; not yet inflated otherwise); ``covariance_full`` the 3×3 or 6×6 inverse
    information over ``(north, east, yaw[, roll, pitch, height])``. ``residuals_px`` (N, 2) final
    pixel residuals (projected minus observed; zero rows where ``used`` is False: ground point
    behind the camera); ``normalized_sq`` (N,) squared Mahalanobis residuals; ``rms_px`` the RMS
    2-D residual length over used points; ``chi2`` the sum of ``normalized_sq``;
    ``variance_factor`` ``max(chi2 / (2N - dof), 1)``.
    """

    north_m: float
    east_m: float
    yaw_rad: float
    roll_rad: float
    pitch_rad: float
    height_agl_m: float
    covariance: FloatArray
    covariance_full: FloatArray
    residuals_px: FloatArray
    normalized_sq: FloatArray
    used: NDArray[np.bool_]
    rms_px: float
    chi2: float
    variance_factor: float
    iterations: int
    converged: bool
    attitude_solved: bool

    @property
    def x(self) -> FloatArray:
        """``(north_m, east_m, yaw_rad)`` as an array."""
        return np.array([self.north_m, self.east_m, self.yaw_rad])


def project_with_jacobian(
    camera: CameraModel,
    x: ArrayLike,
    roll_rad: float,
    pitch_rad: float,
    height_agl_m: float,
    ground_ne_m: FloatArray,
    full: bool = False,
    jacobian: bool = True,
    ground_up_m: ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Distorted pixels ``(N, 2)``, depths ``(N,)`` and the Jacobian ``(N, 2, P)``.

    ``ground_up_m`` (N,), optional: each point's height above the map's reference elevation (m, up
    positive; a DEM's 3-D map points), default 0 (flat ground).

    ``x = (north_m, east_m, yaw_rad)`` of the camera; the Jacobian columns are d/d(north, east,
    yaw) (``P = 3``), and with ``full`` also d/d(roll, pitch, height) (``P = 6``); with
    ``jacobian=False`` it is an empty ``(N, 2, 0)`` array. Depth is along the optical axis (m);
    pixels of points with depth below 1 mm are not meaningful (callers mask them).
    """
    n, e, yaw = (float(v) for v in np.asarray(x, dtype=float))
    g = np.ascontiguousarray(ground_ne_m, dtype=float).reshape(-1, 2)
    N = len(g)
    # a writeable copy: a read-only view (broadcast_to) would compile another numba
    # specialisation of the kernel on first use (seconds, and LLVM's memory, mid-flight)
    up = np.zeros(N) if ground_up_m is None else np.broadcast_to(
        np.asarray(ground_up_m, dtype=float), (N,)).copy()
    P = (6 if full else 3) if jacobian else 0
    B, intr, dist, has_dist = _camera_arrays(camera)
    M = np.zeros((4, 3, 3))
    pose_matrices(B, yaw, float(roll_rad), float(pitch_rad), M)
    uv, z, J = np.empty((N, 2)), np.empty(N), np.empty((N, 2, P))
    project_points(M, g, up, n, e, float(height_agl_m), intr, dist, has_dist, P, _MIN_DEPTH_M,
                   uv, z, J)
    return uv, z, J


@lru_cache(maxsize=16)
def _camera_arrays(camera: CameraModel) -> tuple[FloatArray, FloatArray, FloatArray, bool]:
    """``(body_R_cam, [fx, fy, cx, cy], [k1, k2, k3, p1, p2], has_distortion)`` for the kernels
    (cached, read-only)."""
    B = np.ascontiguousarray(camera.body_R_cam, dtype=float)
    intr = np.array([camera.fx, camera.fy, camera.cx, camera.cy], dtype=float)
    dist = np.array([camera.k1, camera.k2, camera.k3, camera.p1, camera.p2], dtype=float)
    for m in (B, intr, dist):
        m.setflags(write=False)
    return B, intr, dist, bool(camera.has_distortion)


def _check_inputs(
    uv_px: ArrayLike, ground_ne_m: ArrayLike, pixel_cov: ArrayLike | float, height_agl_m: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    uv = np.asarray(uv_px, dtype=float)
    g = np.asarray(ground_ne_m, dtype=float)
    if uv.ndim != 2 or uv.shape[1] != 2 or g.shape != uv.shape:
        raise InputError(f"solve: pixels {uv.shape} and ground points {g.shape} must both be (N, 2)")
    if len(uv) < 2:
        raise InputError(f"solve: {len(uv)} correspondence(s); at least 2 are needed")
    if not (np.isfinite(uv).all() and np.isfinite(g).all()):
        raise InputError("solve: pixels or ground points contain NaN or inf")
    if not (math.isfinite(height_agl_m) and height_agl_m > 0.0):
        raise InputError(f"solve: height above ground {height_agl_m} m must be positive")
    S = np.asarray(pixel_cov, dtype=float)
    if S.ndim == 0:
        if not (math.isfinite(float(S)) and float(S) > 0.0):
            raise InputError(f"solve: pixel sigma {float(S)} must be positive")
        S = np.broadcast_to(np.eye(2) * float(S) ** 2, (len(uv), 2, 2))
    elif S.shape != (len(uv), 2, 2):
        raise InputError(f"solve: pixel covariance shape {S.shape}, expected ({len(uv)}, 2, 2)")
    else:
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        # (det > 0 and S00 > 0 are False for NaN; inf entries fail the finiteness check)
        if not ((det > 0.0).all() and (S[:, 0, 0] > 0.0).all() and np.isfinite(S).all()):
            raise InputError("solve: pixel covariances must be finite and positive definite")
    return uv, g, S


def _whitener(S: FloatArray) -> FloatArray:
    """``L_i`` with ``L_i^T L_i = S_i^-1`` (inverse of the lower Cholesky factor), (N, 2, 2)."""
    a = np.sqrt(S[:, 0, 0])
    b = S[:, 1, 0] / a
    c = np.sqrt(np.maximum(S[:, 1, 1] - b * b, 1e-300))
    L = np.zeros(S.shape)
    L[:, 0, 0] = 1.0 / a
    L[:, 1, 0] = -b / (a * c)
    L[:, 1, 1] = 1.0 / c
    return L


def _apply_lower(L: FloatArray, v: FloatArray) -> FloatArray:
    """``L_i @ v_i`` for lower-triangular 2×2 ``L`` (N, 2, 2) and ``v`` (N, 2) or (N, 2, K)."""
    return _apply_lower_cols(L[:, 0, 0], L[:, 1, 0], L[:, 1, 1], v)


def _apply_lower_cols(a: FloatArray, b: FloatArray, c: FloatArray, v: FloatArray) -> FloatArray:
    """:func:`_apply_lower` with the factor given by its columns ``a = L00, b = L10, c = L11``."""
    out = np.empty(v.shape)
    if v.ndim == 2:
        out[:, 0] = a * v[:, 0]
        out[:, 1] = b * v[:, 0] + c * v[:, 1]
        return out
    out[:, 0] = a[:, None] * v[:, 0]
    out[:, 1] = b[:, None] * v[:, 0] + c[:, None] * v[:, 1]
    return out


def solve_pose(
    camera: CameraModel,
    uv_px: ArrayLike,
    ground_ne_m: ArrayLike,
    roll_rad: float,
    pitch_rad: float,
    height_agl_m: float,
    initial: ArrayLike,
    pixel_cov: ArrayLike | float = 1.0,
    max_iterations: int = 15,
    scale_by_residuals: bool = False,
    tol_m: float = 1e-10,
    attitude_sigmas: tuple[float, float, float] | None = None,
    ground_up_m: ArrayLike | None = None,
) -> PoseSolution:
    """Least-squares camera ``(north_m, east_m, yaw_rad)`` from distorted pixels and ground points.

    ``uv_px`` (N, 2) observed pixels in the original (distorted) image; ``ground_ne_m`` (N, 2)
    the matching ground points (north, east metres, flat ground); ``initial`` the starting
    ``(north, east, yaw)``; ``pixel_cov`` a pixel sigma (scalar, px) or per-point 2×2 covariances
    (N, 2, 2) in px². ``attitude_sigmas`` ``(sigma_roll_rad, sigma_pitch_rad, sigma_height_m)``,
    all > 0, also solves roll, pitch and height with priors at the given values. Converges when
    the step is below ``tol_m`` metres (``tol_m / 100`` rad). Points whose ground point is behind
    the camera at the current estimate get zero weight (``used`` False). ``ground_up_m`` (N,),
    optional: the points' heights above the map's reference elevation (3-D map points from a DEM,
    :mod:`vision.terrain_solve`; ``height_agl_m`` is then above the reference and only needs to
    be finite), default flat ground.
    """
    if ground_up_m is None:
        uv, g, S = _check_inputs(uv_px, ground_ne_m, pixel_cov, height_agl_m)
    else:
        uv, g, S = _check_inputs(uv_px, ground_ne_m, pixel_cov, 1.0)
        if not math.isfinite(height_agl_m):
            raise InputError(f"solve: camera height {height_agl_m} m must be finite")
    up = None if ground_up_m is None else np.asarray(ground_up_m, dtype=float)
    if up is not None and (up.shape != (len(uv),) or not np.all(np.isfinite(up))):
        raise InputError(f"solve: ground heights {up.shape} must be ({len(uv)},) and finite")
    x0 = np.asarray(initial, dtype=float)
    if x0.shape != (3,) or not np.all(np.isfinite(x0)):
        raise InputError(f"solve: initial pose {initial!r} must be a finite (north, east, yaw)")
    a0 = np.array([roll_rad, pitch_rad, height_agl_m], dtype=float)
    full = attitude_sigmas is not None
    if full:
        sig_a = np.asarray(attitude_sigmas, dtype=float)
        if sig_a.shape != (3,) or not np.all(np.isfinite(sig_a)) or np.any(sig_a <= 0):
            raise InputError(f"solve: attitude sigmas {attitude_sigmas!r} must be 3 values > 0")
        x = np.concatenate([x0, a0])
        prior_w = 1.0 / sig_a
    else:
        x = x0.copy()
        prior_w = np.zeros(0)
    P = len(x)
    L = _whitener(S)
    la, lb, lc = L[:, 0, 0].copy(), L[:, 1, 0].copy(), L[:, 1, 1].copy()
    up_c = np.zeros(len(g)) if up is None else np.ascontiguousarray(up)
    prior_w2 = prior_w**2
    N = len(g)
    info_px, rw, res = np.empty((P, P)), np.empty((N, 2)), np.empty((N, 2))
    ok = np.empty(N, dtype=np.bool_)
    # Levenberg-Marquardt, compiled (kernels.lm_pose): damping lam * (diag H + 1e-12) starting at
    # 1e-9; a step is taken when it does not raise the cost (lam / 10, else lam * 10, up to 12
    # tries); converged when a step is below tol_m metres and tol_m / 100 rad — that last tiny step
    # is taken without re-evaluating, so residuals, chi2 and the information stay those of the
    # previous iterate (a second-order difference; saves one evaluation per solve) — or when no
    # descent direction is left (at the minimum to machine precision)
    B, intr, dist, has_dist = _camera_arrays(camera)
    iterations, converged = lm_pose(
        B, intr, dist, has_dist, np.ascontiguousarray(g), up_c, np.ascontiguousarray(uv), la, lb, lc, x, a0,
        prior_w2 if full else np.zeros(3), full, int(max_iterations), float(tol_m), _MIN_DEPTH_M,
        info_px, rw, res, ok)
    n_used = int(np.count_nonzero(ok))
    chi2 = float(np.sum(rw * rw))
    factor = max(chi2 / max(2 * n_used - P, 1), 1.0)
    info = info_px
    if scale_by_residuals:
        info = info / factor
    if full:
        info = info.copy()
        info.flat[3 * P + 3:: P + 1] += prior_w2
    if n_used < 2 or not np.isfinite(info).all():
        raise InputError(f"solve: geometry is degenerate ({n_used} usable correspondences)")
    ev, V = np.linalg.eigh(info)
    if ev[0] <= 1e-14 * ev[-1]:
        raise InputError(f"solve: geometry is degenerate ({n_used} usable correspondences)")
    cov_full = (V / ev) @ V.T  # the inverse information, from the same decomposition
    cov_full = 0.5 * (cov_full + cov_full.T)
    a = x[3:] if full else a0
    rms = float(math.sqrt(np.sum(res * res) / max(n_used, 1)))
    return PoseSolution(float(x[0]), float(x[1]), wrap_pi(float(x[2])), wrap_pi(float(a[0])),
                        float(a[1]), float(a[2]), cov_full[:3, :3].copy(), cov_full, res,
                        np.sum(rw * rw, axis=1), ok, rms, chi2, factor, iterations, converged,
                        full)


def attitude_jacobian(
    camera: CameraModel,
    uv_px: ArrayLike,
    ground_ne_m: ArrayLike,
    solution: PoseSolution,
    pixel_cov: ArrayLike | float = 1.0,
) -> FloatArray:
    """``d (north, east, yaw) / d (roll, pitch, height)`` (3×3) at a fixed-attitude ``solution``.

    Implicit-function theorem on the normal equations, ``-(J^T W J)^-1 J^T W dr/da``, with the
    analytic ``dr/da``; only the points ``solution.used`` enter.
    """
    uv, g, S = _check_inputs(uv_px, ground_ne_m, pixel_cov, solution.height_agl_m)
    keep = solution.used
    L = _whitener(S[keep])
    _, _, J = project_with_jacobian(camera, solution.x, solution.roll_rad, solution.pitch_rad,
                                    solution.height_agl_m, g[keep], full=True)
    Jw = _apply_lower(L, J).reshape(-1, 6)
    Jx, Ja = Jw[:, :3], Jw[:, 3:]
    return -np.asarray(np.linalg.solve(Jx.T @ Jx, Jx.T @ Ja), dtype=float)


def inflate(covariance: FloatArray, J_a: FloatArray, sigmas: ArrayLike) -> FloatArray:
    """``Sigma + J_a diag(sigmas^2) J_a^T`` (symmetrised); ``sigmas`` in rad, rad, m."""
    s = np.asarray(sigmas, dtype=float)
    if s.shape != (J_a.shape[1],) or not np.all(np.isfinite(s)) or np.any(s < 0):
        raise InputError(f"inflate: sigmas {sigmas!r} must be {J_a.shape[1]} finite values >= 0")
    out = covariance + (J_a * s**2) @ J_a.T
    return 0.5 * (out + out.T)


# --------------------------------------------------------------------------------------------------
# The pixel noise model of a rectified-view correspondence, and helpers on pixels
# --------------------------------------------------------------------------------------------------


def pixel_covariances(camera: CameraModel, x: ArrayLike, roll_rad: float, pitch_rad: float,
                      height_agl_m: float, ground_ne_m: FloatArray, scale_cam: FloatArray,
                      scale_map: FloatArray, gsd_m: float, sigma_px: float) -> FloatArray:
    """Per-correspondence 2×2 pixel covariances ``sigma^2 (I + g^2 (s_cam^2 + s_map^2) J_g J_g^T)``.

    A keypoint found on a ground raster of ``gsd_m`` metres per pixel is uncertain by about
    ``sigma * s * g`` metres on the ground (``s`` its detector scale), on both the camera's
    rectified view and the map; ``J_g = d pixel / d ground`` (at pose ``x``) turns that into camera
    pixels. The identity term is the camera's own pixel floor (far away, where one camera pixel
    covers more ground than a raster pixel). Result (N, 2, 2) in px².
    """
    _, _, J = project_with_jacobian(camera, x, roll_rad, pitch_rad, height_agl_m, ground_ne_m)
    Jg = -J[:, :, :2]  # d pixel / d ground point = - d pixel / d camera position
    k = (gsd_m * gsd_m) * (np.asarray(scale_cam) ** 2 + np.asarray(scale_map) ** 2)
    S = np.einsum("nij,nkj->nik", Jg, Jg) * k[:, None, None]
    S[:, 0, 0] += 1.0
    S[:, 1, 1] += 1.0
    return S * sigma_px**2


def normalized_sq(camera: CameraModel, solution: PoseSolution, uv_px: FloatArray,
                  ground_ne_m: FloatArray, pixel_cov: FloatArray) -> FloatArray:
    """Squared Mahalanobis pixel residual of every correspondence at ``solution`` (inf behind)."""
    proj, depth, _ = project_with_jacobian(camera, solution.x, solution.roll_rad,
                                           solution.pitch_rad, solution.height_agl_m, ground_ne_m,
                                           jacobian=False)
    r = proj - uv_px
    a, b, d = pixel_cov[:, 0, 0], pixel_cov[:, 0, 1], pixel_cov[:, 1, 1]
    nsq = (d * r[:, 0] ** 2 - 2 * b * r[:, 0] * r[:, 1] + a * r[:, 1] ** 2) / (a * d - b * b)
    return np.where(depth > _MIN_DEPTH_M, nsq, np.inf)


def distort_pixels(camera: CameraModel, undistorted_px: FloatArray) -> FloatArray:
    """Real (distorted) pixels of ideal-pinhole pixels ``(N, 2)`` with the same ``K``."""
    if not camera.has_distortion:
        return np.asarray(undistorted_px, dtype=float)
    xn = (undistorted_px[:, 0] - camera.cx) / camera.fx
    yn = (undistorted_px[:, 1] - camera.cy) / camera.fy
    uv, _ = camera.pixel_from_cam_point(np.stack([xn, yn, np.ones_like(xn)], axis=1))
    return np.asarray(uv, dtype=float)


def pixel_ground_size_m(rho_m: FloatArray, height_agl_m: float, camera: CameraModel) -> FloatArray:
    """About ``sqrt(ground area)`` of one camera pixel at horizontal range ``rho_m`` (m).

    ``slant^1.5 / (f sqrt(h))``: ``slant / f`` across the ray, divided by ``sqrt(sin depression)``
    along it (off-axis obliquity ignored).
    """
    slant = np.hypot(rho_m, height_agl_m)
    return slant**1.5 / (0.5 * (camera.fx + camera.fy) * math.sqrt(height_agl_m))


# --------------------------------------------------------------------------------------------------
# Robust verification: 2-point similarity MSAC on ground points
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class Similarity:
    """``dst ≈ scale * Rot(angle) * src + t`` on ground points (north, east); ``inliers`` mask."""

    scale: float
    angle_rad: float
    t_m: FloatArray
    inliers: NDArray[np.bool_]
    hypotheses: int
    support: float = math.nan
    runner_up_support: float = math.nan

    def apply(self, ne: FloatArray) -> FloatArray:
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        R = self.scale * np.array([[c, -s], [s, c]])
        return np.asarray(ne, dtype=float) @ R.T + self.t_m


def _fit_similarity(z: NDArray[np.complex128], w: NDArray[np.complex128],
                    weight: FloatArray) -> tuple[complex, complex]:
    """Weighted least squares ``w ≈ a z + b`` (complex a, b)."""
    sw = float(weight.sum())
    zm = complex(np.sum(weight * z) / sw)
    wm = complex(np.sum(weight * w) / sw)
    dz, dw = z - zm, w - wm
    den = float(np.sum(weight * np.abs(dz) ** 2))
    a = complex(np.sum(weight * np.conj(dz) * dw) / den) if den > 0 else 1.0 + 0j
    return a, wm - a * zm




def ransac_similarity(src_ne: FloatArray, dst_ne: FloatArray, threshold_m: FloatArray,
                      rng: np.random.Generator, scale_range: tuple[float, float] = (0.75, 1.33),
                      max_rotation_rad: float = math.pi, confidence: float = 0.999,
                      max_hypotheses: int = 2000, batch: int = 256,
                      min_separation_m: float = 5.0,
                      runner_up_separation_m: float = 10.0) -> Similarity | None:
    """MSAC over 2-point similarities with per-point thresholds ``threshold_m`` (metres).

    Score: ``sum_i min(e_i^2 / tau_i^2, 1)`` (lower is better). Hypotheses whose scale is outside
    ``scale_range`` or whose rotation exceeds ``max_rotation_rad`` are discarded. Stops once the
    standard RANSAC count for ``confidence`` at the best inlier ratio is reached (at most
    ``max_hypotheses``). The winner is refitted by weighted least squares on its inliers twice.
    Returns None when fewer than 2 points or no valid hypothesis.

    Uniqueness: ``support`` is the winner's ``n - score``, ``runner_up_support`` the best
    support among the tried hypotheses that put the points' centroid more than
    ``runner_up_separation_m`` from where the winner puts it (0 when there is none) — a
    runner-up nearly as good as the winner marks a registration that could be a repeated
    pattern or a coincidental consensus.
    """
    n = len(src_ne)
    if n < 2:
        return None
    z = src_ne[:, 0] + 1j * src_ne[:, 1]
    w = dst_ne[:, 0] + 1j * dst_ne[:, 1]
    tau2 = np.asarray(threshold_m, dtype=float) ** 2
    best_score, best = math.inf, None
    needed, tried = max_hypotheses, 0
    zc = complex(np.mean(z))
    supports: list[FloatArray] = []
    centres: list[NDArray[np.complex128]] = []
    lo, hi = scale_range
    cos_max = math.cos(min(max_rotation_rad, math.pi))
    while tried < min(needed, max_hypotheses):
        k = min(batch, max_hypotheses - tried)
        i = rng.integers(0, n, k)
        j = rng.integers(0, n, k)
        dz = z[i] - z[j]
        ok = (i != j) & (np.abs(dz) >= min_separation_m)
        tried += k
        if not ok.any():
            continue
        i, j, dz = i[ok], j[ok], dz[ok]
        a = (w[i] - w[j]) / dz
        mag = np.abs(a)
        ok = (mag >= lo) & (mag <= hi) & (a.real >= cos_max * mag)
        if not ok.any():
            continue
        a, i = a[ok], i[ok]
        b = w[i] - a * z[i]
        e2 = np.abs(a[:, None] * z[None, :] + b[:, None] - w[None, :]) ** 2
        score = np.minimum(e2 / tau2[None, :], 1.0).sum(axis=1)
        supports.append(n - score)
        centres.append(a * zc + b)
        kbest = int(np.argmin(score))
        if score[kbest] < best_score:
            best_score, best = float(score[kbest]), (complex(a[kbest]), complex(b[kbest]))
            ratio = float(np.count_nonzero(e2[kbest] < tau2)) / n
            if ratio >= 1.0:
                needed = tried
            elif ratio > 0.0:
                needed = int(math.ceil(math.log(1 - confidence) / math.log(1 - ratio * ratio)))
    if best is None:
        return None
    a, b = best
    sup, cen = np.concatenate(supports), np.concatenate(centres)
    far = np.abs(cen - (a * zc + b)) > runner_up_separation_m
    runner_up = float(sup[far].max()) if far.any() else 0.0
    inl = np.abs(a * z + b - w) ** 2 < tau2
    for _ in range(2):
        if np.count_nonzero(inl) < 2:
            break
        a, b = _fit_similarity(z[inl], w[inl], 1.0 / tau2[inl])
        inl = np.abs(a * z + b - w) ** 2 < tau2
    return Similarity(abs(a), math.atan2(a.imag, a.real), np.array([b.real, b.imag]), inl, tried,
                      n - best_score, runner_up)
