"""Tests of the terrain-aware solve (vision.terrain_solve) and the flat-ground slope check
(vision.slope_check), on correspondences simulated over flat and sloped terrain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.errors import InputError
from fusion.rotations import nav_R_body_from_euler
from vision.camera import CameraModel
from vision.localize.solve import project_with_jacobian, solve_pose
from vision.slope_check import f2_survival, slope_check
from vision.terrain import FlatTerrain, HillTerrain, SlopeTerrain, Terrain
from vision.terrain_solve import (
    project_terrain,
    solve_terrain_pose,
    terrain_fix,
    terrain_pixel_covariances,
)

CAM = CameraModel.default()
DIST = CameraModel.from_hfov(640, 480, 70.0, tilt_down_deg=40.0, k1=-0.12, k2=0.03, p1=1e-3)
TRUE = dict(north=12.0, east=-30.0, yaw=0.7, roll=0.04, pitch=0.02, h=100.0)
SIG_A = (math.radians(0.5), math.radians(0.5), 1.0)


def _correspondences(terrain: Terrain, rng: np.random.Generator, n: int = 150,
                     sigma_px: float = 1.0, cam: CameraModel = CAM, pose=TRUE):
    """Random pixels of the true view, their terrain points, and noisy observed pixels."""
    R = nav_R_body_from_euler(pose["roll"], pose["pitch"], pose["yaw"])
    uv = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], (4 * n, 2))
    rays = cam.nav_rays_from_pixel(uv, R)
    hit = terrain.intersect_rays([pose["north"], pose["east"], -pose["h"]], rays, 600.0)
    ok = hit.valid & (rays[:, 2] > math.sin(math.radians(8.0)))
    uv, pts = uv[ok][:n], hit.points_ned[ok][:n]
    obs = uv + rng.normal(0.0, sigma_px, uv.shape)
    return obs, pts[:, :2], -pts[:, 2]


def _x_true() -> np.ndarray:
    return np.array([TRUE["north"], TRUE["east"], TRUE["yaw"]])


def test_projection_equals_flat_solve_model_and_jacobian_is_exact() -> None:
    rng = np.random.default_rng(0)
    g = rng.uniform(-150, 150, (50, 2)) + [150.0, 0.0]
    x = _x_true()
    for cam in (CAM, DIST):
        a = project_with_jacobian(cam, x, 0.04, 0.02, 100.0, g, full=True)
        b = project_terrain(cam, x, 0.04, 0.02, 100.0, g, np.zeros(len(g)), full=True)
        for u, v in zip(a, b, strict=True):
            np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-9)
    # finite differences with non-zero heights (all six columns)
    up = rng.uniform(-20, 30, len(g))
    p0 = np.array([*x, 0.04, 0.02, 100.0])
    _, _, J = project_terrain(DIST, x, 0.04, 0.02, 100.0, g, up, full=True)
    for k in range(6):
        dp = np.zeros(6)
        dp[k] = 1e-6
        hi = project_terrain(DIST, (p0 + dp)[:3], *(p0 + dp)[3:], g, up, jacobian=False)[0]
        lo = project_terrain(DIST, (p0 - dp)[:3], *(p0 - dp)[3:], g, up, jacobian=False)[0]
        np.testing.assert_allclose((hi - lo) / 2e-6, J[:, :, k], rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("refine", [False, True])
def test_zero_heights_reproduce_solve_pose(refine: bool) -> None:
    rng = np.random.default_rng(1)
    uv, g, _ = _correspondences(FlatTerrain(0.0), rng, cam=DIST)
    x0 = _x_true() + [5.0, -4.0, 0.03]
    sig = SIG_A if refine else None
    a = solve_pose(DIST, uv, g, 0.05, 0.01, 101.0, x0, 1.0, attitude_sigmas=sig)
    b = solve_terrain_pose(DIST, uv, g, np.zeros(len(g)), 0.05, 0.01, 101.0, x0, 1.0,
                           attitude_sigmas=sig)
    np.testing.assert_allclose(b.x, a.x, atol=1e-7)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-6)
    assert b.height_agl_m == pytest.approx(a.height_agl_m, abs=1e-7)


def test_terrain_solve_recovers_pose_where_flat_model_is_biased() -> None:
    rng = np.random.default_rng(2)
    slope = SlopeTerrain(25.0, 0.15, 30.0)
    uv, g, up = _correspondences(slope, rng, sigma_px=0.0)
    x0 = _x_true() + [6.0, 5.0, -0.04]
    sol = solve_terrain_pose(CAM, uv, g, up, TRUE["roll"], TRUE["pitch"], TRUE["h"], x0)
    np.testing.assert_allclose(sol.x, _x_true(), atol=1e-6)
    flat = solve_pose(CAM, uv, g, TRUE["roll"], TRUE["pitch"], TRUE["h"], x0)
    assert math.hypot(flat.north_m - TRUE["north"], flat.east_m - TRUE["east"]) > 5.0
    with pytest.raises(InputError, match="NaN"):
        solve_terrain_pose(CAM, uv, g, np.full(len(g), np.nan), 0.0, 0.0, 100.0, x0)


@pytest.mark.parametrize("refine", [False, True])
def test_terrain_fix_rejects_outliers_and_covariance_is_consistent(refine: bool) -> None:
    """NEES of (north, east) over seeded trials on a hill: mean 2 for an honest covariance."""
    hill = HillTerrain(25.0, 35.0, 120.0, north_m=120.0, east_m=-20.0)
    rng = np.random.default_rng(3)
    nees = []
    for _ in range(60):
        uv, g, _ = _correspondences(hill, rng, n=120)
        out = rng.choice(len(uv), 12, replace=False)
        uv[out] += rng.uniform(15, 40, (12, 2)) * rng.choice([-1, 1], (12, 2))
        start = np.ones(len(uv), bool)
        start[out[:4]] = False  # the similarity missed some outliers, caught others
        sig = SIG_A if refine else (1e-9, 1e-9, 1e-9)
        roll = TRUE["roll"] + (rng.normal(0, SIG_A[0]) if refine else 0.0)
        fix = terrain_fix(CAM, uv, g, start, hill, roll, TRUE["pitch"], TRUE["h"],
                          _x_true() + [4.0, -3.0, 0.02], sig, refine_attitude=refine,
                          scale_by_residuals=False)
        # 2-D residuals beyond 3 sigma: 1.1 % of 108 good points (mean 1.2, 99.9 % quantile 6)
        assert not fix.inliers[out].any() and fix.inliers.sum() >= len(uv) - 12 - 6
        e = np.array([fix.north_m - TRUE["north"], fix.east_m - TRUE["east"]])
        nees.append(float(e @ np.linalg.solve(fix.covariance[:2, :2], e)))
    # chi2(2) mean 2, sd of the mean of 60 = 2 / sqrt(60) = 0.26: 3-sigma band
    assert 2.0 - 0.8 < float(np.mean(nees)) < 2.0 + 0.8, np.mean(nees)


def test_terrain_fix_drops_points_without_height_and_pixel_covariances() -> None:
    rng = np.random.default_rng(4)
    slope = SlopeTerrain(25.0, 0.1, 200.0)
    uv, g, up = _correspondences(slope, rng, n=100)
    grid_like = _Holes(slope, g[:10])
    fix = terrain_fix(CAM, uv, g, np.ones(len(uv), bool), grid_like, TRUE["roll"], TRUE["pitch"],
                      TRUE["h"], _x_true(), SIG_A)
    assert not fix.known_height[:10].any() and not fix.inliers[:10].any()
    assert math.hypot(fix.north_m - TRUE["north"], fix.east_m - TRUE["east"]) < 1.5
    S0 = terrain_pixel_covariances(CAM, _x_true(), 0.0, 0.0, 100.0, g, up, np.ones(len(g)),
                                   np.ones(len(g)), 0.3, 1.0)
    gn, ge = slope.gradient(g[:, 0], g[:, 1])
    S1 = terrain_pixel_covariances(CAM, _x_true(), 0.0, 0.0, 100.0, g, up, np.ones(len(g)),
                                   np.ones(len(g)), 0.3, 1.0, ground_gradient=(gn, ge))
    assert np.all(np.linalg.eigvalsh(S0)[:, 0] >= 1.0 - 1e-9)
    assert not np.allclose(S0, S1)


class _Holes(Terrain):
    """A terrain with unknown height (NaN) at a few points (like DEM nodata)."""

    def __init__(self, base: Terrain, holes: np.ndarray) -> None:
        self.base, self.holes, self.reference_amsl_m = base, holes, base.reference_amsl_m

    @property
    def max_grade(self) -> float:
        return self.base.max_grade

    def height_above_reference_m(self, north_m, east_m):
        u = self.base.height_above_reference_m(north_m, east_m)
        p = np.stack(np.broadcast_arrays(north_m, east_m), -1)
        near = (np.linalg.norm(p[..., None, :] - self.holes, axis=-1) < 1e-6).any(-1)
        return np.where(near, np.nan, u)

    def gradient(self, north_m, east_m):
        return self.base.gradient(north_m, east_m)


# ------------------------------------------------------------------------------------------------
# slope check
# ------------------------------------------------------------------------------------------------


def _flat_solve(terrain: Terrain, rng: np.random.Generator, refine: bool):
    uv, g, _ = _correspondences(terrain, rng, n=120)
    roll = TRUE["roll"] + rng.normal(0, SIG_A[0])
    pitch = TRUE["pitch"] + rng.normal(0, SIG_A[1])
    h = TRUE["h"] + rng.normal(0, SIG_A[2])
    sol = solve_pose(CAM, uv, g, roll, pitch, h, _x_true() + [3.0, 3.0, 0.01], 1.0,
                     attitude_sigmas=SIG_A if refine else None)
    return sol, uv, g


def test_f2_survival_closed_form() -> None:
    from scipy.special import betainc

    for f, dof in ((0.5, 10), (3.0, 100), (9.2, 400)):  # F(2, d) sf = I_{d / (d + 2 f)}(d / 2, 1)
        want = float(betainc(dof / 2.0, 1.0, dof / (dof + 2.0 * f)))
        assert f2_survival(f, dof) == pytest.approx(want, rel=1e-9)


@pytest.mark.parametrize("refine", [False, True])
def test_slope_check_false_alarm_rate_on_flat_ground(refine: bool) -> None:
    """Flat ground, Gaussian noise: F ~ F(2, d) (mean ~1), alarms at the stated alpha."""
    rng = np.random.default_rng(5)
    flat = FlatTerrain(25.0)
    fs, alarms_raw, alarms = [], 0, 0
    trials = 200
    for _ in range(trials):
        sol, uv, g = _flat_solve(flat, rng, refine)
        raw = slope_check(CAM, sol, uv, g, SIG_A, 1.0, alpha=0.01, min_grade=0.0)
        fs.append(raw.f_statistic)
        alarms_raw += raw.warn
        alarms += raw.p_value < 1e-3 and raw.grade >= 0.05  # the defaults' decision
    # mean of F(2, ~230) is ~1.01, sd ~1.0 per trial: 200 trials -> sd of the mean 0.07 (3.5 sd)
    assert 0.75 < float(np.mean(fs)) < 1.25, np.mean(fs)
    # alpha 0.01 over 200 trials: binomial mean 2, 99.9 % upper quantile 8
    assert alarms_raw <= 8
    assert alarms <= 2  # alpha 1e-3: mean 0.2


@pytest.mark.parametrize("refine", [False, True])
def test_slope_check_fires_on_sloped_ground(refine: bool) -> None:
    rng = np.random.default_rng(6)
    fired, az_err = 0, []
    trials = 40
    for k in range(trials):
        azimuth = 360.0 * k / trials
        slope = SlopeTerrain(25.0, 0.15, azimuth, north_m=TRUE["north"], east_m=TRUE["east"])
        sol, uv, g = _flat_solve(slope, rng, refine)
        chk = slope_check(CAM, sol, uv, g, SIG_A)
        fired += chk.warn
        if chk.warn:
            az_err.append(abs((chk.azimuth_deg - azimuth + 180.0) % 360.0 - 180.0))
            assert "slope" in chk.detail
    assert fired >= 0.95 * trials, fired
    if not refine:  # with the attitude free a tilted camera absorbs part of the slope
        assert float(np.median(az_err)) < 20.0, np.median(az_err)
