"""Levenberg-Marquardt with a robust loss for the calibration problem, exploiting its structure.

Unknowns: ``G`` globals (shared by every frame) and 6 nuisance values per frame. The normal
matrix is block-arrow shaped: a 6x6 block per frame, the ``G x G`` globals block and the frame-
global coupling. Each iteration eliminates the frame blocks (Schur complement), solves the small
global system and back-substitutes — the bundle-adjustment scheme, linear in the number of
frames. The Jacobian is by forward differences with the frame columns grouped (perturbing the
same nuisance component of *every* frame at once is exact, since a point depends only on its own
frame): ``G + 6`` residual evaluations per iteration.

Loss: pixel residuals are whitened by ``sigma_px`` and robustified per point with the
``soft_l1`` loss ``rho(s) = 2 c^2 (sqrt(1 + s / c^2) - 1)`` on ``s = |z|^2`` (IRLS weight
``1 / sqrt(1 + s / c^2)``); the Gaussian priors (per frame and global) stay quadratic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from vision.calibration.model import N_FRAME, Problem

FloatArray = NDArray[np.float64]

_STEP_FRAME = np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4])
_STEP_GLOBAL = np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-6])


@dataclass(frozen=True, slots=True, eq=False)
class BlockSolution:
    """Solution of :func:`solve`: free globals ``x_g``, per-frame ``nuis`` (K, 6), the unscaled
    covariance of the free globals (per-frame unknowns eliminated, robust weights of the last
    iteration), the final robust ``cost`` (0.5 x sum of rho + priors), per-point weights, the
    number of iterations and whether the relative cost change fell below the tolerance."""

    x_g: FloatArray
    nuis: FloatArray
    cov_g: FloatArray
    cost: float
    weights: FloatArray
    iterations: int
    converged: bool


def _cost(z: FloatArray, c: float, prior_terms: float) -> tuple[float, FloatArray]:
    s = np.sum(z * z, axis=1)
    rho = 2.0 * c * c * (np.sqrt(1.0 + s / (c * c)) - 1.0)
    return 0.5 * float(np.sum(rho)) + prior_terms, 1.0 / np.sqrt(1.0 + s / (c * c))


def _prior_terms(prob: Problem, x_g: FloatArray, nuis: FloatArray, sig_f: FloatArray) -> float:
    sg = prob.sigma_prior_g[prob.free]
    return 0.5 * float(np.sum((nuis / sig_f) ** 2) + np.sum((x_g / sg) ** 2))


def _z(prob: Problem, x_g: FloatArray, nuis: FloatArray) -> FloatArray:
    return prob.pixel_residuals(prob.full_globals(x_g), nuis) / prob.sigma_px


def _jacobians(prob: Problem, x_g: FloatArray, nuis: FloatArray, z0: FloatArray
               ) -> tuple[FloatArray, FloatArray]:
    """``J_g`` (P, 2, G) and ``J_f`` (P, 2, 6) of the whitened pixel residuals."""
    G = x_g.size
    J_g = np.empty((*z0.shape, G))
    steps_g = _STEP_GLOBAL[prob.free]
    for j in range(G):
        xp = x_g.copy()
        xp[j] += steps_g[j]
        J_g[..., j] = (_z(prob, xp, nuis) - z0) / steps_g[j]
    J_f = np.empty((*z0.shape, N_FRAME))
    for j in range(N_FRAME):
        npert = nuis.copy()
        npert[:, j] += _STEP_FRAME[j]
        J_f[..., j] = (_z(prob, x_g, npert) - z0) / _STEP_FRAME[j]
    return J_g, J_f


def _normal(prob: Problem, z: FloatArray, w: FloatArray, J_g: FloatArray, J_f: FloatArray,
            x_g: FloatArray, nuis: FloatArray, sig_f: FloatArray
            ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Normal-equation blocks: H_gg, H_ff (K,6,6), H_fg (K,6,G), b_g, b_f (K,6)."""
    K, P = prob.obs.n_frames, z.shape[0]
    G = x_g.size
    S = sp.csr_matrix((np.ones(P), (prob.obs.frame, np.arange(P))), shape=(K, P))
    wJf = J_f * w[:, None, None]
    H_gg = np.einsum("pag,pah->gh", J_g * w[:, None, None], J_g)
    H_ff = np.asarray(S @ np.einsum("pai,paj->pij", wJf, J_f).reshape(P, -1)).reshape(K, 6, 6)
    H_fg = np.asarray(S @ np.einsum("pai,pag->pig", wJf, J_g).reshape(P, -1)).reshape(K, 6, G)
    b_g = np.einsum("pag,pa->g", J_g * w[:, None, None], z)
    b_f = np.asarray(S @ np.einsum("pai,pa->pi", wJf, z)).reshape(K, 6)
    inv_var_f = 1.0 / sig_f**2
    H_ff = H_ff + inv_var_f[:, :, None] * np.eye(6)[None]
    b_f = b_f + nuis * inv_var_f
    sg = prob.sigma_prior_g[prob.free]
    H_gg = H_gg + np.diag(1.0 / sg**2)
    b_g = b_g + x_g / sg**2
    return H_gg, H_ff, H_fg, b_g, b_f


def _schur(H_gg: FloatArray, H_ff: FloatArray, H_fg: FloatArray, b_g: FloatArray,
           b_f: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Gauss-Newton step ``(dg, df)`` and the reduced globals matrix."""
    G = b_g.size
    X = np.linalg.solve(H_ff, np.concatenate([H_fg, b_f[:, :, None]], axis=2))
    X_H, X_b = X[:, :, :G], X[:, :, G]
    S = H_gg - np.einsum("kig,kih->gh", H_fg, X_H)
    S = 0.5 * (S + S.T)
    rhs = -b_g + np.einsum("kig,ki->g", H_fg, X_b)
    dg = np.linalg.solve(S, rhs) if G else np.zeros(0)
    df = -(X_b + np.einsum("kig,g->ki", X_H, dg))
    return dg, df, S


def solve(prob: Problem, x_g0: FloatArray, nuis0: FloatArray, f_scale: float = 3.0,
          max_iter: int = 40, rtol: float = 1e-7, instrument: Problem | None = None
          ) -> BlockSolution:
    """Robust LM from ``(x_g0, nuis0)`` (see the module docstring).

    ``instrument`` (the same problem on a track with a more smoothed attitude): the
    **covariance** is linearised on it (with this solution's robust weights). The time derivative
    of a noisy AHRS series is mostly noise; counted as information it makes a clock offset look
    determined in straight flight where it is not. The smoothed series keeps only the real
    attitude rates, and every Jacobian column is taken at the same (smoothed) attitude, so the
    per-frame corrections still span what they span in the fit.
    """
    sig_f = prob.prior_sigmas()
    x_g, nuis = np.asarray(x_g0, float).copy(), np.asarray(nuis0, float).copy()
    z = _z(prob, x_g, nuis)
    cost, w = _cost(z, f_scale, _prior_terms(prob, x_g, nuis, sig_f))
    lam, converged, it = 1e-3, False, 0
    for it in range(1, max_iter + 1):  # noqa: B007 (iteration count is reported)
        J_g, J_f = _jacobians(prob, x_g, nuis, z)
        H_gg, H_ff, H_fg, b_g, b_f = _normal(prob, z, w, J_g, J_f, x_g, nuis, sig_f)
        improved = False
        for _ in range(12):
            d_ff = H_ff + lam * np.einsum("kii->ki", H_ff)[:, :, None] * np.eye(6)[None]
            d_gg = H_gg + lam * np.diag(np.diag(H_gg))
            dg, df, _ = _schur(d_gg, d_ff, H_fg, b_g, b_f)
            x_new, n_new = x_g + dg, nuis + df
            z_new = _z(prob, x_new, n_new)
            c_new, w_new = _cost(z_new, f_scale, _prior_terms(prob, x_new, n_new, sig_f))
            if c_new < cost:
                improved = True
                rel = (cost - c_new) / max(cost, 1e-300)
                x_g, nuis, z, w, cost = x_new, n_new, z_new, w_new, c_new
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved or rel < rtol:
            converged = True
            break
    lin = prob if instrument is None else instrument
    z_lin = z if instrument is None else _z(lin, x_g, nuis)
    J_g, J_f = _jacobians(lin, x_g, nuis, z_lin)
    H_gg, H_ff, H_fg, b_g, b_f = _normal(prob, z, w, J_g, J_f, x_g, nuis, sig_f)
    _, _, S = _schur(H_gg, H_ff, H_fg, b_g, b_f)
    cov = np.linalg.pinv(S, hermitian=True) if x_g.size else np.zeros((0, 0))
    return BlockSolution(x_g, nuis, np.asarray(cov, float), cost, w, it, converged)
