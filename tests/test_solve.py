"""Ray–ground least squares (vision/localize/solve.py): exact geometry and honest covariance.

Synthetic correspondences: random pixels of a camera at a known pose are intersected with the flat
ground (``vision.camera.intersect_ground``, an independent code path), so pixel and ground point
agree exactly; the solver must recover the pose from a perturbed start. Monte-Carlo tests compare
the spread of solutions under seeded noise with the predicted covariance: the per-axis ratio
``sample variance / predicted variance`` of ``n`` trials is ``chi2(n - 1) / (n - 1)`` distributed
for an honest covariance, and the band used is its two-sided 99.9 % interval (scipy), so an honest
solver fails a single axis with probability 1e-3.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from fusion.errors import InputError
from fusion.rotations import nav_R_body_from_euler, wrap_pi
from vision.camera import CameraModel, intersect_ground
from vision.localize.solve import (
    attitude_jacobian,
    inflate,
    project_with_jacobian,
    solve_pose,
)

ROLL, PITCH, YAW = 0.06, -0.04, 0.7
NE = (12.3, -45.6)
H = 150.0
DISTORTED = CameraModel.default().with_mount(k1=-0.12, k2=0.03, p1=0.001, p2=-0.0005)


def _scene(camera: CameraModel, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random image pixels inside the horizon cut and their exact ground points."""
    rng = np.random.default_rng(seed)
    R = nav_R_body_from_euler(ROLL, PITCH, YAW)
    uv = rng.uniform([0.0, 0.0], [camera.width - 1.0, camera.height - 1.0], (4 * n, 2))
    hit = intersect_ground(camera.nav_rays_from_pixel(uv, R), NE, H)
    ground = np.stack([hit.north_m, hit.east_m], axis=1)
    return uv[hit.valid][:n], ground[hit.valid][:n]


def _band(n_trials: int) -> tuple[float, float]:
    dof = n_trials - 1
    return chi2.ppf(0.0005, dof) / dof, chi2.ppf(0.9995, dof) / dof


@pytest.mark.parametrize("camera", [CameraModel.default(), DISTORTED], ids=["pinhole", "distorted"])
def test_noiseless_correspondences_give_the_exact_pose(camera: CameraModel) -> None:
    uv, ground = _scene(camera, 40, seed=1)
    start = (NE[0] + 9.0, NE[1] - 7.0, YAW + math.radians(4.0))
    sol = solve_pose(camera, uv, ground, ROLL, PITCH, H, start)
    assert sol.converged
    assert abs(sol.north_m - NE[0]) < 1e-6 and abs(sol.east_m - NE[1]) < 1e-6
    assert abs(wrap_pi(sol.yaw_rad - YAW)) < 1e-6
    assert sol.rms_px < 1e-6
    # with the attitude priors centred on the truth the six-unknown solve is exact too
    full = solve_pose(camera, uv, ground, ROLL, PITCH, H, start,
                      attitude_sigmas=(0.01, 0.01, 2.0))
    assert full.attitude_solved
    assert np.allclose(full.x - np.array([NE[0], NE[1], YAW]), 0.0, atol=1e-6)
    assert abs(full.roll_rad - ROLL) < 1e-6 and abs(full.height_agl_m - H) < 1e-6


def test_wrong_attitude_prior_is_corrected_by_the_image() -> None:
    uv, ground = _scene(CameraModel.default(), 60, seed=2)
    start = (NE[0] + 5.0, NE[1] + 5.0, YAW - 0.03)
    fixed = solve_pose(CameraModel.default(), uv, ground, ROLL + 0.01, PITCH - 0.01, H + 2.0, start)
    full = solve_pose(CameraModel.default(), uv, ground, ROLL + 0.01, PITCH - 0.01, H + 2.0, start,
                      attitude_sigmas=(0.01, 0.01, 2.0))
    err_fixed = math.hypot(fixed.north_m - NE[0], fixed.east_m - NE[1])
    err_full = math.hypot(full.north_m - NE[0], full.east_m - NE[1])
    assert err_fixed > 1.0  # 0.6 deg of attitude error moves a 150 m high fix by metres
    assert err_full < 0.05 * err_fixed
    assert abs(full.roll_rad - ROLL) < 1e-3 and abs(full.pitch_rad - PITCH) < 1e-3


def test_analytic_jacobian_matches_central_differences() -> None:
    uv, ground = _scene(DISTORTED, 30, seed=3)
    x = np.array([NE[0], NE[1], YAW])
    _, _, J = project_with_jacobian(DISTORTED, x, ROLL, PITCH, H, ground, full=True)
    args = [NE[0], NE[1], YAW, ROLL, PITCH, H]
    for k, step in enumerate((1e-4, 1e-4, 1e-7, 1e-7, 1e-7, 1e-4)):
        plus, minus = list(args), list(args)
        plus[k] += step
        minus[k] -= step
        up, _, _ = project_with_jacobian(DISTORTED, plus[:3], *plus[3:], ground)
        um, _, _ = project_with_jacobian(DISTORTED, minus[:3], *minus[3:], ground)
        numeric = (up - um) / (2 * step)
        scale = np.abs(J[:, :, k]).max()
        assert np.abs(numeric - J[:, :, k]).max() < 1e-5 * scale + 1e-7


def test_compiled_solve_reaches_the_minimum_an_independent_optimiser_finds() -> None:
    """The compiled Levenberg-Marquardt (kernels.lm_pose) against scipy's least_squares on the
    same whitened cost (pixel noise, per-point 2x2 covariances, attitude priors off the truth)."""
    from scipy.optimize import least_squares

    cam = DISTORTED
    uv, ground = _scene(cam, 80, seed=9)
    rng = np.random.default_rng(9)
    uv = uv + rng.normal(0.0, 0.7, uv.shape)
    A = rng.normal(0.0, 0.4, (len(uv), 2, 2))
    S = np.eye(2) * 0.5 + A @ np.transpose(A, (0, 2, 1))  # random SPD pixel covariances
    a0, sig = np.array([ROLL + 0.004, PITCH - 0.003, H + 1.5]), np.array([0.01, 0.01, 2.0])
    start = (NE[0] + 6.0, NE[1] - 4.0, YAW + 0.02)
    sol = solve_pose(cam, uv, ground, *a0, start, S, attitude_sigmas=tuple(sig), tol_m=1e-9)
    Li = np.linalg.cholesky(np.linalg.inv(S))  # Li Li^T = S^-1: whiten with Li^T

    def residuals(p: np.ndarray) -> np.ndarray:
        proj, _, _ = project_with_jacobian(cam, p[:3], p[3], p[4], p[5], ground, jacobian=False)
        r = np.einsum("nji,nj->ni", Li, proj - uv)
        return np.concatenate([r.ravel(), (p[3:] - a0) / sig])

    ref = least_squares(residuals, np.r_[start, a0], method="lm", xtol=1e-14, ftol=1e-14)
    got = np.r_[sol.x, sol.roll_rad, sol.pitch_rad, sol.height_agl_m]
    assert np.abs(got[[0, 1, 5]] - ref.x[[0, 1, 5]]).max() < 1e-5  # metres
    assert np.abs(got[2:5] - ref.x[2:5]).max() < 1e-7  # radians
    assert sol.chi2 == pytest.approx(float(np.sum(residuals(ref.x)[:-3] ** 2)), rel=1e-6)
    # the covariance is the inverse Gauss-Newton information at the optimum
    J = ref.jac
    assert np.allclose(sol.covariance_full, np.linalg.inv(J.T @ J), rtol=1e-4, atol=1e-12)


def test_attitude_jacobian_matches_re_solving() -> None:
    cam = CameraModel.default()
    uv, ground = _scene(cam, 50, seed=4)
    sol = solve_pose(cam, uv, ground, ROLL, PITCH, H, (NE[0], NE[1], YAW))
    J_a = attitude_jacobian(cam, uv, ground, sol)
    for k, step in enumerate((1e-4, 1e-4, 1e-2)):
        a_p = [ROLL, PITCH, H]
        a_m = [ROLL, PITCH, H]
        a_p[k] += step
        a_m[k] -= step
        sp = solve_pose(cam, uv, ground, *a_p, sol.x)
        sm = solve_pose(cam, uv, ground, *a_m, sol.x)
        numeric = (sp.x - sm.x) / (2 * step)
        assert np.allclose(numeric, J_a[:, k], rtol=1e-3, atol=1e-6 * np.abs(J_a[:, k]).max())


def test_covariance_matches_monte_carlo_spread_under_pixel_noise() -> None:
    cam, sigma_px, trials = DISTORTED, 0.7, 400
    uv, ground = _scene(cam, 60, seed=5)
    truth = np.array([NE[0], NE[1], YAW])
    predicted = solve_pose(cam, uv, ground, ROLL, PITCH, H, truth, sigma_px).covariance
    rng = np.random.default_rng(6)
    errs = np.array([
        solve_pose(cam, uv + rng.normal(0.0, sigma_px, uv.shape), ground, ROLL, PITCH, H,
                   truth + [3.0, -3.0, 0.01], sigma_px, tol_m=1e-7).x - truth
        for _ in range(trials)
    ])
    errs[:, 2] = [wrap_pi(v) for v in errs[:, 2]]
    lo, hi = _band(trials)
    ratio = errs.var(axis=0, ddof=1) / np.diag(predicted)
    assert np.all((ratio > lo) & (ratio < hi)), (ratio, lo, hi)
    # joint check: mean NEES of 3 dof; 400 * mean ~ chi2(1200), 99.9 % band
    nees = np.einsum("ni,ij,nj->n", errs, np.linalg.inv(predicted), errs)
    assert chi2.ppf(0.0005, 3 * trials) < nees.sum() < chi2.ppf(0.9995, 3 * trials)


def test_inflated_covariance_matches_spread_under_attitude_and_height_noise() -> None:
    cam, trials = CameraModel.default(), 300
    sig_a = np.array([math.radians(0.5), math.radians(0.5), 1.5])
    uv, ground = _scene(cam, 60, seed=7)
    truth = np.array([NE[0], NE[1], YAW])
    sigma_px = 0.5
    base = solve_pose(cam, uv, ground, ROLL, PITCH, H, truth, sigma_px)
    predicted = inflate(base.covariance, attitude_jacobian(cam, uv, ground, base, sigma_px), sig_a)
    assert np.all(np.diag(predicted) > 2.0 * np.diag(base.covariance))  # attitude dominates
    rng = np.random.default_rng(8)
    errs = []
    for _ in range(trials):
        a = np.array([ROLL, PITCH, H]) + rng.normal(0.0, 1.0, 3) * sig_a
        noisy = uv + rng.normal(0.0, sigma_px, uv.shape)
        errs.append(solve_pose(cam, noisy, ground, *a, truth, sigma_px, tol_m=1e-7).x - truth)
    e = np.array(errs)
    lo, hi = _band(trials)
    ratio = e.var(axis=0, ddof=1) / np.diag(predicted)
    # first-order propagation: allow 5 % beyond the statistical band for the linearisation
    assert np.all((ratio > 0.95 * lo) & (ratio < 1.05 * hi)), ratio


def test_six_unknown_covariance_matches_spread_with_noisy_attitude_priors() -> None:
    cam, trials = CameraModel.default(), 300
    sig_a = (math.radians(0.7), math.radians(0.7), 2.0)
    uv, ground = _scene(cam, 40, seed=9)
    truth = np.array([NE[0], NE[1], YAW])
    rng = np.random.default_rng(10)
    errs, covs = [], []
    for _ in range(trials):
        a = np.array([ROLL, PITCH, H]) + rng.normal(0.0, 1.0, 3) * sig_a
        noisy = uv + rng.normal(0.0, 1.5, uv.shape)
        s = solve_pose(cam, noisy, ground, *a, truth + [2.0, 2.0, -0.01], 1.5, tol_m=1e-7,
                       attitude_sigmas=sig_a)
        errs.append(s.x - truth)
        covs.append(s.covariance)
    e, predicted = np.array(errs), np.mean(covs, axis=0)
    lo, hi = _band(trials)
    ratio = e.var(axis=0, ddof=1) / np.diag(predicted)
    assert np.all((ratio > 0.95 * lo) & (ratio < 1.05 * hi)), ratio


def test_variance_factor_scales_only_when_residuals_exceed_the_model() -> None:
    cam = CameraModel.default()
    uv, ground = _scene(cam, 50, seed=11)
    noisy = uv + np.random.default_rng(12).normal(0.0, 3.0, uv.shape)  # 3 px noise, 1 px model
    plain = solve_pose(cam, noisy, ground, ROLL, PITCH, H, (NE[0], NE[1], YAW), 1.0)
    scaled = solve_pose(cam, noisy, ground, ROLL, PITCH, H, (NE[0], NE[1], YAW), 1.0,
                        scale_by_residuals=True)
    assert 6.0 < plain.variance_factor < 14.0  # ~9 = (3 px / 1 px)^2
    assert np.allclose(scaled.covariance, plain.covariance * plain.variance_factor)


def test_bad_inputs_raise_one_line_input_errors() -> None:
    cam = CameraModel.default()
    uv, ground = _scene(cam, 10, seed=13)
    start = (NE[0], NE[1], YAW)
    with pytest.raises(InputError, match="must both be"):
        solve_pose(cam, uv, ground[:5], ROLL, PITCH, H, start)
    with pytest.raises(InputError, match="NaN"):
        solve_pose(cam, np.where(np.arange(10)[:, None] == 3, np.nan, uv), ground, ROLL, PITCH,
                   H, start)
    with pytest.raises(InputError, match="height"):
        solve_pose(cam, uv, ground, ROLL, PITCH, -5.0, start)
    with pytest.raises(InputError, match="sigma"):
        solve_pose(cam, uv, ground, ROLL, PITCH, H, start, 0.0)
    with pytest.raises(InputError, match="attitude sigmas"):
        solve_pose(cam, uv, ground, ROLL, PITCH, H, start, attitude_sigmas=(0.01, 0.0, 1.0))
    with pytest.raises(InputError, match="degenerate"):
        solve_pose(cam, np.repeat(uv[:1], 5, 0), np.repeat(ground[:1], 5, 0), ROLL, PITCH, H,
                   start)
