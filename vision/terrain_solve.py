"""Terrain-aware ray–ground least squares: the robust solve with 3-D map points from a DEM.

Same model, unknowns, weighting and outputs as :mod:`vision.localize.solve` (read it first), with
one change: a map point ``(g_n, g_e)`` is no longer on the flat plane but at its terrain height
``u_i`` above the map's reference elevation, i.e. at NED ``(g_n, g_e, -u_i)``. The camera is
``height_agl_m`` above the **reference** elevation (barometric AMSL altitude minus
``GeoMap.ground_elevation_amsl_m`` — exactly the ``height_agl_m`` the localiser prior carries
today), so ``p_cam = cam_R_nav (g - c)`` with ``c = (north, east, -height)`` and the camera-to-point
vector ``(g_n - north, g_e - east, height - u_i)``. With every ``u_i = 0`` the projection, the
Jacobian and the solution equal :func:`vision.localize.solve.solve_pose` (tested).

* :func:`project_terrain` — distorted pixels, depths and the analytic Jacobian (pinhole and
  Brown–Conrady), columns d/d(north, east, yaw[, roll, pitch, height]).
* :func:`solve_terrain_pose` — ``solve_pose`` itself with the points' heights (its
  ``ground_up_m``), after the terrain inputs' checks; returns its
  :class:`~vision.localize.solve.PoseSolution` (``height_agl_m`` there is above the reference).
* :func:`terrain_pixel_covariances`, :func:`terrain_attitude_jacobian` — the pixel noise model and
  the attitude Jacobian of ``solve.py`` with terrain points (the ground-point Jacobian follows the
  surface: a map point moved horizontally moves along the slope).
* :func:`terrain_fix` — what ``RobustLocalizer._solve`` does after matching (solve from a start,
  re-select inliers among all matches by the pixel residual, up to 4 rounds; covariance) with the
  map points' DEM heights; map points whose height is unknown (off the DEM, nodata) are dropped.

Pure numpy; no OpenCV. One-line :class:`fusion.errors.InputError` for malformed inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError
from fusion.rotations import wrap_pi
from vision.camera import CameraModel
from vision.localize.solve import (
    _MIN_DEPTH_M,
    PoseSolution,
    _apply_lower,
    _whitener,
    inflate,
    project_with_jacobian,
    solve_pose,
)
from vision.terrain import Terrain

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def project_terrain(
    camera: CameraModel, x: ArrayLike, roll_rad: float, pitch_rad: float, height_agl_m: float,
    ground_ne_m: FloatArray, ground_up_m: FloatArray, full: bool = False, jacobian: bool = True,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Distorted pixels ``(N, 2)``, depths ``(N,)`` and Jacobian ``(N, 2, P)`` of 3-D map points.

    ``ground_up_m`` (N,) is each point's height above the reference elevation (m, up positive);
    otherwise as :func:`vision.localize.solve.project_with_jacobian`, which does the work.
    """
    return project_with_jacobian(camera, x, roll_rad, pitch_rad, height_agl_m, ground_ne_m, full,
                                 jacobian, ground_up_m=ground_up_m)


def _pixel_cov(pixel_cov: ArrayLike | float, n: int) -> FloatArray:
    S = np.asarray(pixel_cov, dtype=float)
    if S.ndim == 0:
        if not (math.isfinite(float(S)) and float(S) > 0.0):
            raise InputError(f"terrain solve: pixel sigma {float(S)} must be positive")
        return np.broadcast_to(np.eye(2) * float(S) ** 2, (n, 2, 2))
    if S.shape != (n, 2, 2):
        raise InputError(f"terrain solve: pixel covariance shape {S.shape}, expected ({n}, 2, 2)")
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    if not (np.all(np.isfinite(S)) and np.all(det > 0.0) and np.all(S[:, 0, 0] > 0.0)):
        raise InputError("terrain solve: pixel covariances must be finite and positive definite")
    return S


def solve_terrain_pose(
    camera: CameraModel, uv_px: ArrayLike, ground_ne_m: ArrayLike, ground_up_m: ArrayLike,
    roll_rad: float, pitch_rad: float, height_agl_m: float, initial: ArrayLike,
    pixel_cov: ArrayLike | float = 1.0, max_iterations: int = 15,
    scale_by_residuals: bool = False, tol_m: float = 1e-10,
    attitude_sigmas: tuple[float, float, float] | None = None,
) -> PoseSolution:
    """:func:`vision.localize.solve.solve_pose` with map points at heights ``ground_up_m`` (N,)
    above the reference elevation; ``height_agl_m`` is the camera's height above the reference."""
    uv = np.asarray(uv_px, dtype=float)
    g = np.asarray(ground_ne_m, dtype=float)
    up = np.asarray(ground_up_m, dtype=float)
    if uv.ndim != 2 or uv.shape[1] != 2 or g.shape != uv.shape or up.shape != (len(uv),):
        raise InputError(f"terrain solve: pixels {uv.shape}, ground points {g.shape} and heights "
                         f"{up.shape} must be (N, 2), (N, 2), (N,)")
    if len(uv) < 2:
        raise InputError(f"terrain solve: {len(uv)} correspondence(s); at least 2 are needed")
    if not (np.all(np.isfinite(uv)) and np.all(np.isfinite(g)) and np.all(np.isfinite(up))):
        raise InputError("terrain solve: pixels, ground points or heights contain NaN or inf")
    if not math.isfinite(height_agl_m):
        raise InputError(f"terrain solve: camera height {height_agl_m} m must be finite")
    S = _pixel_cov(pixel_cov, len(uv))
    x0 = np.asarray(initial, dtype=float)
    if x0.shape != (3,) or not np.all(np.isfinite(x0)):
        raise InputError(f"terrain solve: initial pose {initial!r} must be (north, east, yaw)")
    return solve_pose(camera, uv, g, roll_rad, pitch_rad, height_agl_m, x0, S, max_iterations,
                      scale_by_residuals, tol_m, attitude_sigmas, ground_up_m=up)


def terrain_attitude_jacobian(camera: CameraModel, uv_px: FloatArray, ground_ne_m: FloatArray,
                              ground_up_m: FloatArray, solution: PoseSolution,
                              pixel_cov: ArrayLike | float = 1.0) -> FloatArray:
    """``d (north, east, yaw) / d (roll, pitch, height)`` (3×3) at a fixed-attitude solution."""
    keep = solution.used
    S = _pixel_cov(pixel_cov, len(uv_px))[keep]
    _, _, J = project_terrain(camera, solution.x, solution.roll_rad, solution.pitch_rad,
                              solution.height_agl_m, np.asarray(ground_ne_m)[keep],
                              np.asarray(ground_up_m)[keep], full=True)
    Jw = _apply_lower(_whitener(S), J).reshape(-1, 6)
    Jx, Ja = Jw[:, :3], Jw[:, 3:]
    return -np.asarray(np.linalg.solve(Jx.T @ Jx, Jx.T @ Ja), dtype=float)


def terrain_pixel_covariances(
    camera: CameraModel, x: ArrayLike, roll_rad: float, pitch_rad: float, height_agl_m: float,
    ground_ne_m: FloatArray, ground_up_m: FloatArray, scale_cam: ArrayLike, scale_map: ArrayLike,
    gsd_m: float, sigma_px: float, ground_gradient: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """:func:`vision.localize.solve.pixel_covariances` for 3-D map points (N, 2, 2) px².

    ``ground_gradient`` ``(du/dnorth, du/deast)`` per point makes a horizontal keypoint error move
    the point along the surface (default: flat locally).
    """
    _, _, J = project_terrain(camera, x, roll_rad, pitch_rad, height_agl_m, ground_ne_m,
                              ground_up_m, full=True)
    Jg = -J[:, :, :2].copy()  # d pixel / d horizontal ground point at fixed height
    if ground_gradient is not None:  # d pixel / d u = - d pixel / d height (vector (.., h - u))
        gn, ge = (np.asarray(v, dtype=float) for v in ground_gradient)
        Jg[:, :, 0] -= J[:, :, 5] * gn[:, None]
        Jg[:, :, 1] -= J[:, :, 5] * ge[:, None]
    k = (gsd_m * gsd_m) * (np.asarray(scale_cam) ** 2 + np.asarray(scale_map) ** 2)
    S = np.einsum("nij,nkj->nik", Jg, Jg) * k[:, None, None]
    S[:, 0, 0] += 1.0
    S[:, 1, 1] += 1.0
    return S * sigma_px**2


def normalized_sq_terrain(camera: CameraModel, solution: PoseSolution, uv_px: FloatArray,
                          ground_ne_m: FloatArray, ground_up_m: FloatArray,
                          pixel_cov: FloatArray) -> FloatArray:
    """Squared Mahalanobis pixel residual of every correspondence (inf behind the camera)."""
    proj, depth, _ = project_terrain(camera, solution.x, solution.roll_rad, solution.pitch_rad,
                                     solution.height_agl_m, ground_ne_m, ground_up_m,
                                     jacobian=False)
    r = proj - uv_px
    a, b, d = pixel_cov[:, 0, 0], pixel_cov[:, 0, 1], pixel_cov[:, 1, 1]
    nsq = (d * r[:, 0] ** 2 - 2 * b * r[:, 0] * r[:, 1] + a * r[:, 1] ** 2) / (a * d - b * b)
    return np.where(depth > _MIN_DEPTH_M, nsq, np.inf)


@dataclass(frozen=True, slots=True, eq=False)
class TerrainFix:
    """Result of :func:`terrain_fix`: camera ``north_m, east_m`` (NED m), ``yaw_rad``, the 3×3
    ``covariance`` over (north, east, yaw) (m², m·rad, rad²) — with the attitude solved the
    marginal of the 6-unknown solve, else inflated by ``J_a Sigma_a J_a^T`` as ``robust.py`` does;
    ``inliers`` over all given matches, ``known_height`` which map points had a DEM height,
    ``solution`` the final :class:`~vision.localize.solve.PoseSolution` (on the inliers)."""

    north_m: float
    east_m: float
    yaw_rad: float
    covariance: FloatArray
    inliers: BoolArray
    known_height: BoolArray
    ground_up_m: FloatArray
    solution: PoseSolution


def terrain_fix(
    camera: CameraModel, uv_px: ArrayLike, ground_ne_m: ArrayLike, inliers: ArrayLike,
    terrain: Terrain, roll_rad: float, pitch_rad: float, height_agl_m: float, initial: ArrayLike,
    attitude_sigmas: tuple[float, float, float], pixel_cov: ArrayLike | float = 1.0,
    refine_attitude: bool = True, scale_by_residuals: bool = True,
    ransac_threshold_px: float = 3.0, pixel_sigma_px: float = 1.0, min_inliers: int = 12,
    rounds: int = 4,
) -> TerrainFix:
    """The robust localiser's solve stage with the map points at their DEM heights.

    ``uv_px`` (N, 2) distorted camera pixels of **all** matches, ``ground_ne_m`` (N, 2) their map
    ground points, ``inliers`` (N,) the starting inlier mask (the similarity's), ``initial`` the
    start ``(north, east, yaw)``; ``attitude_sigmas`` ``(roll, pitch, height)`` 1-sigma of the
    prior. Re-selects inliers as ``RobustLocalizer._solve``: ``nsq <= k^2 max(1, median(nsq_in) /
    (2 ln 2))``, ``k = ransac_threshold_px / pixel_sigma_px``. Raises :class:`InputError` with a
    reason when fewer than ``min_inliers`` remain or the geometry is degenerate.
    """
    uv = np.asarray(uv_px, dtype=float)
    g = np.asarray(ground_ne_m, dtype=float)
    inl = np.asarray(inliers, dtype=bool).copy()
    if uv.shape != g.shape or uv.ndim != 2 or inl.shape != (len(uv),):
        raise InputError(f"terrain fix: pixels {uv.shape}, ground {g.shape}, inliers {inl.shape}")
    up = terrain.height_above_reference_m(g[:, 0], g[:, 1])
    known = np.isfinite(up)
    up = np.where(known, up, 0.0)
    S = _pixel_cov(pixel_cov, len(uv)).copy()
    inl &= known
    refine = refine_attitude and min(attitude_sigmas) > 1e-6
    k2 = (ransac_threshold_px / pixel_sigma_px) ** 2
    x0 = np.asarray(initial, dtype=float)
    sol: PoseSolution | None = None
    for rnd in range(rounds):
        if int(np.count_nonzero(inl)) < min_inliers:
            raise InputError(f"terrain fix: {int(np.count_nonzero(inl))} inliers (need "
                             f"{min_inliers})")
        sol = solve_terrain_pose(camera, uv[inl], g[inl], up[inl], roll_rad, pitch_rad,
                                 height_agl_m, x0, S[inl], scale_by_residuals=scale_by_residuals,
                                 tol_m=1e-4, attitude_sigmas=attitude_sigmas if refine else None)
        x0 = sol.x
        if rnd == rounds - 1:
            break
        nsq = normalized_sq_terrain(camera, sol, uv, g, up, S)
        new = known & (nsq <= k2 * max(1.0, float(np.median(nsq[inl])) / (2.0 * math.log(2.0))))
        if np.array_equal(new, inl):
            break
        inl = new
    assert sol is not None
    if sol.attitude_solved:
        cov = sol.covariance
    else:
        cov = inflate(sol.covariance, terrain_attitude_jacobian(camera, uv[inl], g[inl], up[inl],
                                                                sol, S[inl]), attitude_sigmas)
    return TerrainFix(sol.north_m, sol.east_m, wrap_pi(sol.yaw_rad), cov, inl, known, up, sol)
