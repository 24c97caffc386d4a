"""The navigation EKF: airspeed-heading dead reckoning with wind, heading bias and airspeed scale.

State (indices are the ``IX_*`` constants), all in the map's local NED frame:

====  ======================  =====  ==========================================================
 ix   name                    unit   meaning
====  ======================  =====  ==========================================================
 0    ``north_m``             m      aircraft (= camera) north position
 1    ``east_m``              m      aircraft east position
 2    ``wind_n_mps``          m/s    air-mass velocity north (the direction it blows towards)
 3    ``wind_e_mps``          m/s    air-mass velocity east
 4    ``heading_bias_rad``    rad    AHRS yaw error: true yaw = AHRS yaw − bias
 5    ``airspeed_scale``      1      true airspeed = scale × ``tas_from_eas(EAS, alt)``
====  ======================  =====  ==========================================================

Process model (Euler step over ``dt`` seconds, inputs held constant over the step)::

    psi   = yaw_ahrs − b                      (bias-corrected yaw)
    v_air = s · TAS · cos(pitch) · [cos psi, sin psi]
    p'    = p + (v_air + w) · dt,   w' = w,   b' = b,   s' = s

Observability. Position is observable only through absolute fixes (GPS, vision). Wind, heading
bias and airspeed scale all show up as a slowly growing position drift; on a straight leg a
cross-wind and a heading bias produce the same drift (and a head-wind the same as a scale error),
so **bias and scale are separable from wind only with absolute fixes while the heading changes**
(turns). They are kept with small, honest random-walk process noise instead of being frozen, so
their variances never collapse to zero and they stay free to follow a real slow drift.

Process noise (:class:`ProcessNoise`, from :class:`fusion.config.SensorConfig`):

- airspeed noise σ_v and AHRS yaw noise σ_ψ are input errors modelled as first-order Gauss–Markov
  processes with correlation time τ (``INPUT_CORRELATION_S`` = 1 s). For steps longer than about
  τ the position error they cause is a random walk with spectral density ``2 σ² τ``: position
  variance grows by ``dt · 2 σ_v² τ · (s cos θ)²`` along the flight direction and by
  ``dt · 2 σ_ψ² τ · (s TAS cos θ)²`` across it. σ_v is applied to the true airspeed (the EAS→TAS
  ratio, below 1.1 under 2 km, is neglected);
- wind: random walk ``wind_rw_mps_per_sqrt_s`` per axis, variance growth σ_w² · dt;
- heading bias: ``heading_bias_rw_deg_per_min`` is the 1-σ change over one minute, so the variance
  grows by ``rw² / 60 s`` per second;
- airspeed scale: a random walk of ``airspeed_scale_sigma / 10`` per √minute (a slow calibration
  drift, so the scale never becomes infinitely certain).

Roll and pitch errors are neglected in the prediction (they enter only through cos θ).

Updates are Joseph form, symmetrised; after every operation the covariance is checked to be finite
and positive definite (Cholesky) and repaired with an eigenvalue floor on its correlation matrix if
not; a measurement whose innovation covariance S is not positive definite is refused; a prediction
that would produce a non-finite state raises :class:`fusion.errors.InputError` and leaves the filter
untouched. Everything is pure numpy / math.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from fusion.config import SensorConfig
from fusion.errors import InputError
from fusion.gating import diagnostics_record, gate_test_ratio, inverse_if_pd, passes_gate
from fusion.kinematics import ground_velocity_ne
from fusion.rotations import wrap_pi
from fusion.types import FloatArray, UpdateDiagnostics

if TYPE_CHECKING:
    from fusion.models import MeasurementModel

IX_NORTH, IX_EAST, IX_WIND_N, IX_WIND_E, IX_BIAS, IX_SCALE = range(6)
STATE_DIM = 6
STATE_NAMES = (
    "north_m",
    "east_m",
    "wind_n_mps",
    "wind_e_mps",
    "heading_bias_rad",
    "airspeed_scale",
)

INPUT_CORRELATION_S = 1.0
"""Correlation time τ of the airspeed and yaw input errors (seconds), see the module docstring."""

MIN_VARIANCE = np.array([1e-6, 1e-6, 1e-8, 1e-8, 1e-12, 1e-12])
"""Per-state variance floor of the covariance repair (m², m², (m/s)², (m/s)², rad², 1)."""
MAX_VARIANCE = np.array([1e12, 1e12, 1e4, 1e4, math.pi**2, 1.0])
"""Per-state variance ceiling: rows/columns above it are scaled down (keeps P finite)."""
SCALE_LIMITS = (0.5, 2.0)
"""The airspeed scale is clamped into this range after an update (a physical sanity limit)."""
_CORRELATION_EIG_FLOOR = 1e-9
_COLLAPSE_RATIO = 1e-6


@dataclass(frozen=True, slots=True)
class ProcessInputs:
    """The inputs held over one prediction step.

    ``tas_mps`` is the measured true airspeed (already converted from EAS with the baro altitude),
    ``pitch_rad`` and ``yaw_ahrs_rad`` the AHRS attitude (radians, aerospace ZYX, yaw uncorrected).
    """

    tas_mps: float
    pitch_rad: float
    yaw_ahrs_rad: float


@dataclass(frozen=True, slots=True)
class ProcessNoise:
    """Continuous-time noise densities of the process model (see the module docstring).

    ``airspeed_psd`` (m/s)²·s and ``yaw_psd`` rad²·s are the input-error densities ``2 σ² τ``;
    ``wind_psd`` (m/s)²/s, ``heading_bias_psd`` rad²/s and ``airspeed_scale_psd`` 1/s are random
    walk densities of the states.
    """

    airspeed_psd: float
    yaw_psd: float
    wind_psd: float
    heading_bias_psd: float
    airspeed_scale_psd: float

    @classmethod
    def from_config(cls, sensors: SensorConfig, correlation_s: float = INPUT_CORRELATION_S) -> ProcessNoise:
        """The documented mapping from the configured 1-σ sensor errors."""
        yaw_sigma = math.radians(sensors.yaw_sigma_deg)
        return cls(
            airspeed_psd=2.0 * sensors.airspeed_sigma_mps**2 * correlation_s,
            yaw_psd=2.0 * yaw_sigma**2 * correlation_s,
            wind_psd=sensors.wind_rw_mps_per_sqrt_s**2,
            heading_bias_psd=math.radians(sensors.heading_bias_rw_deg_per_min) ** 2 / 60.0,
            airspeed_scale_psd=(sensors.airspeed_scale_sigma / 10.0) ** 2 / 60.0,
        )


# --------------------------------------------------------------------------------------------------
# The process model, written plainly (the reference that tests and filterpy_ref use)
# --------------------------------------------------------------------------------------------------


def ground_velocity(x: FloatArray, u: ProcessInputs) -> tuple[float, float]:
    """Predicted ground velocity ``(v_n, v_e)`` in m/s of state ``x`` under inputs ``u``."""
    vn, ve = ground_velocity_ne(
        x[IX_SCALE] * u.tas_mps,
        u.yaw_ahrs_rad - x[IX_BIAS],
        u.pitch_rad,
        x[IX_WIND_N],
        x[IX_WIND_E],
    )
    return float(vn), float(ve)


def predict_state(x: FloatArray, u: ProcessInputs, dt_s: float) -> FloatArray:
    """The state after ``dt_s`` seconds (Euler step of the module's process model)."""
    vn, ve = ground_velocity(x, u)
    out = np.array(x, dtype=float, copy=True)
    out[IX_NORTH] += vn * dt_s
    out[IX_EAST] += ve * dt_s
    return out


def process_jacobian(x: FloatArray, u: ProcessInputs, dt_s: float) -> FloatArray:
    """``F = d predict_state / d x`` (6×6, analytic)."""
    psi = u.yaw_ahrs_rad - x[IX_BIAS]
    vh = u.tas_mps * math.cos(u.pitch_rad)
    F = np.eye(STATE_DIM)
    F[IX_NORTH, IX_WIND_N] = dt_s
    F[IX_EAST, IX_WIND_E] = dt_s
    F[IX_NORTH, IX_BIAS] = x[IX_SCALE] * vh * math.sin(psi) * dt_s
    F[IX_EAST, IX_BIAS] = -x[IX_SCALE] * vh * math.cos(psi) * dt_s
    F[IX_NORTH, IX_SCALE] = vh * math.cos(psi) * dt_s
    F[IX_EAST, IX_SCALE] = vh * math.sin(psi) * dt_s
    return F


def process_noise_matrix(x: FloatArray, u: ProcessInputs, dt_s: float, noise: ProcessNoise) -> FloatArray:
    """``Q`` (6×6) of one step: ``dt · G Qc Gᵀ``, the along/cross-track mapping documented above."""
    psi = u.yaw_ahrs_rad - x[IX_BIAS]
    along = np.array([math.cos(psi), math.sin(psi)])
    cross = np.array([-math.sin(psi), math.cos(psi)])
    s_cos = x[IX_SCALE] * math.cos(u.pitch_rad)
    q_along = noise.airspeed_psd * s_cos**2
    q_cross = noise.yaw_psd * (s_cos * u.tas_mps) ** 2
    Q = np.zeros((STATE_DIM, STATE_DIM))
    Q[:2, :2] = q_along * np.outer(along, along) + q_cross * np.outer(cross, cross)
    Q[IX_WIND_N, IX_WIND_N] = Q[IX_WIND_E, IX_WIND_E] = noise.wind_psd
    Q[IX_BIAS, IX_BIAS] = noise.heading_bias_psd
    Q[IX_SCALE, IX_SCALE] = noise.airspeed_scale_psd
    return Q * dt_s


# --------------------------------------------------------------------------------------------------
# Covariance guards
# --------------------------------------------------------------------------------------------------


def _is_pd(P: FloatArray) -> bool:
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


def repair_covariance(P: FloatArray) -> FloatArray:
    """A symmetric positive-definite version of ``P`` (InputError if ``P`` is not finite).

    Variances are clipped into [``MIN_VARIANCE``, ``MAX_VARIANCE``]; the correlation matrix gets an
    eigenvalue floor, so mixed units (m², rad²) do not matter.
    """
    if not np.all(np.isfinite(P)):
        raise InputError("EKF covariance is not finite")
    P = 0.5 * (P + P.T)
    d = np.sqrt(np.clip(np.diag(P), MIN_VARIANCE, MAX_VARIANCE))
    raw = np.sqrt(np.maximum(np.diag(P), MIN_VARIANCE))
    C = P / np.outer(raw, raw)
    np.fill_diagonal(C, 1.0)
    w, V = np.linalg.eigh(C)
    C = (V * np.maximum(w, _CORRELATION_EIG_FLOOR)) @ V.T
    c = np.sqrt(np.diag(C))
    C = C / np.outer(c, c)
    out = C * np.outer(d, d)
    return 0.5 * (out + out.T)


def _cap_variances(P: FloatArray) -> FloatArray:
    """Scale rows/columns whose variance exceeds ``MAX_VARIANCE`` (keeps correlations and PSD)."""
    diag = np.diag(P)
    if np.all(diag <= MAX_VARIANCE):
        return P
    c = np.sqrt(np.minimum(1.0, MAX_VARIANCE / np.maximum(diag, MIN_VARIANCE)))
    return P * np.outer(c, c)


# --------------------------------------------------------------------------------------------------
# The production filter
# --------------------------------------------------------------------------------------------------


class Ekf:
    """The production EKF (numpy, optimised for this 6-state model; matches filterpy_ref).

    ``x0`` is the initial state (order of ``STATE_NAMES``), ``P0`` its 6×6 covariance,
    ``gate_sigma`` the Mahalanobis gate of every update.
    """

    __slots__ = ("_x", "_P", "noise", "gate_sigma", "_F", "_Ft", "_Q", "_M23", "_finite_probe")

    def __init__(self, x0: FloatArray, P0: FloatArray, noise: ProcessNoise, gate_sigma: float) -> None:
        x = np.array(x0, dtype=float).reshape(-1)
        if x.shape != (STATE_DIM,) or not np.all(np.isfinite(x)):
            raise InputError(f"EKF initial state must be 6 finite numbers, got {x0!r}")
        P = np.array(P0, dtype=float)
        if P.shape != (STATE_DIM, STATE_DIM) or not np.all(np.isfinite(P)):
            raise InputError("EKF initial covariance must be a finite 6×6 matrix")
        P = 0.5 * (P + P.T)
        if not _is_pd(P):
            raise InputError("EKF initial covariance is not positive definite")
        if not (math.isfinite(gate_sigma) and gate_sigma > 0.0):
            raise InputError(f"EKF gate_sigma {gate_sigma} must be a positive number")
        self._x = x
        self._P = P
        self.noise = noise
        self.gate_sigma = float(gate_sigma)
        self._F = np.eye(STATE_DIM)
        self._Ft = self._F.T  # a view: follows the entries written into _F
        self._M23 = np.zeros((2, 3))
        self._Q = np.zeros((STATE_DIM, STATE_DIM))
        self._finite_probe = np.diag(1.0 / MAX_VARIANCE).ravel()

    # -- state access ------------------------------------------------------------------------
    @property
    def state(self) -> FloatArray:
        """A copy of the state vector ``x`` (order of ``STATE_NAMES``)."""
        return self._x.copy()

    @property
    def covariance(self) -> FloatArray:
        """A copy of the 6×6 state covariance ``P``."""
        return self._P.copy()

    def snapshot(self) -> tuple[FloatArray, FloatArray]:
        """Copies of ``(x, P)`` for :meth:`restore`."""
        return self._x.copy(), self._P.copy()

    def restore(self, x: FloatArray, P: FloatArray) -> None:
        """Set the state to a snapshot taken earlier (copied)."""
        self._x = x.copy()
        self._P = P.copy()

    # -- prediction ----------------------------------------------------------------------------
    def predict(self, u: ProcessInputs, dt_s: float) -> None:
        """Propagate over ``dt_s`` ≥ 0 seconds with inputs ``u`` held (InputError for bad dt)."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise InputError(f"EKF prediction step {dt_s} s must be finite and >= 0")
        if dt_s == 0.0:
            return
        x, P = self._x, self._P
        x_n, x_e, w_n, w_e, b, s = x.tolist()
        psi = u.yaw_ahrs_rad - b
        c, sn = math.cos(psi), math.sin(psi)
        cos_pitch = math.cos(u.pitch_rad)
        s_cos = s * cos_pitch
        vh_dt = u.tas_mps * cos_pitch * dt_s  # measured horizontal air distance
        a = s_cos * u.tas_mps  # horizontal air speed (scaled)
        n_new = x_n + (a * c + w_n) * dt_s
        e_new = x_e + (a * sn + w_e) * dt_s
        if not (math.isfinite(n_new) and math.isfinite(e_new)):
            raise InputError(f"EKF prediction over {dt_s} s leaves the finite range")
        # F = I + A; A is non-zero only in the two position rows (see process_jacobian).
        F = self._F
        F[0, 2] = dt_s
        F[1, 3] = dt_s
        F[0, 4] = a * sn * dt_s
        F[1, 4] = -a * c * dt_s
        F[0, 5] = vh_dt * c
        F[1, 5] = vh_dt * sn
        noise = self.noise
        q_along = noise.airspeed_psd * s_cos * s_cos * dt_s
        q_cross = noise.yaw_psd * a * a * dt_s
        q_ne = (q_along - q_cross) * c * sn
        Q = self._Q
        Q[0, 0] = q_along * c * c + q_cross * sn * sn
        Q[1, 1] = q_along * sn * sn + q_cross * c * c
        Q[0, 1] = Q[1, 0] = q_ne
        Q[2, 2] = Q[3, 3] = noise.wind_psd * dt_s
        Q[4, 4] = noise.heading_bias_psd * dt_s
        Q[5, 5] = noise.airspeed_scale_psd * dt_s
        Pn = F @ P @ self._Ft + Q
        # One dot product: non-finite if any element is (0·inf = NaN), > 1 if a variance is
        # above its ceiling (variances are >= 0).
        probe = float(Pn.ravel() @ self._finite_probe)
        if not math.isfinite(probe):
            raise InputError(f"EKF prediction over {dt_s} s gives a non-finite covariance")
        if probe > 1.0:
            Pn = _cap_variances(Pn)
        xn = x.copy()
        xn[IX_NORTH] = n_new
        xn[IX_EAST] = e_new
        self._x = xn
        self._P = Pn

    # -- updates ----------------------------------------------------------------------------
    def update(self, model: MeasurementModel, u: ProcessInputs | None) -> UpdateDiagnostics:
        """Gate and (if accepted) fuse one measurement in Joseph form; always returns its record.

        ``u`` are the inputs held at the measurement time (needed by models that predict a
        velocity). A measurement with a non-PD innovation covariance, or one whose fusion would
        give a non-finite result, is refused (``fused=False``) and the state is left untouched.
        """
        if getattr(model, "position_only", False):
            return self._update_position(model)
        x, P = self._x, self._P
        H = model.jacobian(x, u)
        R = model.R
        y = model.residual(model.z, model.h(x, u))
        PHt = P @ H.T
        S = H @ PHt + R
        SI = inverse_if_pd(S)
        ratio = gate_test_ratio(y, SI, self.gate_sigma)
        if SI is None or not passes_gate(ratio):
            return diagnostics_record(model.t_s, model.source, model.z, R, y, S, ratio, True, False)
        K = PHt @ SI
        # Joseph form (I-KH) P (I-KH)' + K R K', factored as A - (A H' - K R) K' with A = P - K H P.
        A = P - K @ (H @ P)
        Pn = A - (A @ H.T - K @ R) @ K.T
        fused = self._commit(Pn, x + K @ y, check_pd=True)
        return diagnostics_record(model.t_s, model.source, model.z, R, y, S, ratio, False, fused)

    def _update_position(self, model: MeasurementModel) -> UpdateDiagnostics:
        """The same update specialised for ``H = [I₂ 0]`` (scalar 2×2 algebra, no H products)."""
        x, P = self._x, self._P
        R = model.R
        z0, z1 = model.z.tolist()
        (r00, r01), (r10, r11) = R.tolist()
        (p00, p01), (p10, p11) = P[:2, :2].tolist()
        x0, x1 = x[:2].tolist()
        y0, y1 = z0 - x0, z1 - x1
        r01 = 0.5 * (r01 + r10)
        s00, s01, s11 = p00 + r00, 0.5 * (p01 + p10) + r01, p11 + r11
        det = s00 * s11 - s01 * s01
        obs, obs_var, innov, innov_var = (z0, z1), (r00, r11), (y0, y1), (s00, s11)
        if not (s00 > 0.0 and det > 0.0 and math.isfinite(det)):
            return UpdateDiagnostics(
                model.t_s, model.source, obs, obs_var, innov, innov_var, math.inf, True, False
            )
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        w0, w1 = i00 * y0 + i01 * y1, i01 * y0 + i11 * y1  # S⁻¹ y
        ratio = (y0 * w0 + y1 * w1) / (self.gate_sigma**2)
        if not ratio <= 1.0:
            return UpdateDiagnostics(
                model.t_s, model.source, obs, obs_var, innov, innov_var, ratio, True, False
            )
        # One product gives the gain K = P Hᵀ S⁻¹ (columns 0, 1) and the correction K y (column 2).
        M = self._M23
        M[0, 0], M[0, 1], M[0, 2], M[1, 0], M[1, 1], M[1, 2] = i00, i01, w0, i01, i11, w1
        KW = P[:, :2] @ M
        K = KW[:, :2]
        A = P - K @ P[:2]
        Pn = A - (A[:, :2] - K @ R) @ K.T
        # Smallest possible variance ratio posterior/prior: r_min / (r_min + lambda_max(P_ne)).
        half_tr_r, half_tr_p = 0.5 * (r00 + r11), 0.5 * (p00 + p11)
        r_min = half_tr_r - math.sqrt(0.25 * (r00 - r11) ** 2 + r01 * r01)
        p_max = half_tr_p + math.sqrt(0.25 * (p00 - p11) ** 2 + p01 * p10)
        risky = not r_min > _COLLAPSE_RATIO * (r_min + p_max)
        fused = self._commit(Pn, x + KW[:, 2], check_pd=risky)
        return UpdateDiagnostics(model.t_s, model.source, obs, obs_var, innov, innov_var, ratio, False, fused)

    def _commit(self, Pn: FloatArray, xn: FloatArray, check_pd: bool) -> bool:
        """Symmetrise, guard and store an updated ``(x, P)``; False (nothing stored) if not finite.

        Joseph form keeps P positive semi-definite up to rounding, which can only break it when a
        variance collapses by many orders of magnitude (tiny R against huge P); ``check_pd`` asks
        for the Cholesky test (and the eigenvalue-floor repair when it fails).
        """
        Pn += Pn.T
        Pn *= 0.5
        # A non-finite gain shows in Pn (K R Kᵀ), so probing Pn covers x as well.
        if not math.isfinite(float(Pn.ravel() @ self._finite_probe)):
            return False
        if check_pd and (not _is_pd(Pn) or bool((Pn.diagonal() < MIN_VARIANCE).any())):
            Pn = repair_covariance(Pn)
        if not -math.pi <= xn[IX_BIAS] < math.pi:
            xn[IX_BIAS] = wrap_pi(xn[IX_BIAS])
        if not SCALE_LIMITS[0] <= xn[IX_SCALE] <= SCALE_LIMITS[1]:
            xn[IX_SCALE] = min(max(xn[IX_SCALE], SCALE_LIMITS[0]), SCALE_LIMITS[1])
        self._x = xn
        self._P = Pn
        return True

    def reset_position(
        self,
        north_m: float,
        east_m: float,
        cov_ne: FloatArray,
        wind_shift_ne_mps: tuple[float, float] = (0.0, 0.0),
        wind_var_mps2: float = 0.0,
    ) -> None:
        """Replace the position by ``(north_m, east_m)`` with covariance ``cov_ne`` (2×2, m²).

        The cross-covariances of position with the other states are zeroed (the reset forgets
        how the old position error was correlated with wind and bias). ``wind_shift_ne_mps`` is
        added to the wind; a positive ``wind_var_mps2`` re-opens the wind: its cross-covariances
        are zeroed and each wind variance raised to at least that value.
        """
        cov = np.asarray(cov_ne, dtype=float)
        shift = np.asarray(wind_shift_ne_mps, dtype=float)
        finite = math.isfinite(north_m) and math.isfinite(east_m) and math.isfinite(wind_var_mps2)
        if not finite or cov.shape != (2, 2) or shift.shape != (2,) or not np.isfinite(shift).all():
            raise InputError("EKF position reset needs finite north/east/wind and a 2×2 covariance")
        P = self._P.copy()
        P[:2, :] = 0.0
        P[:, :2] = 0.0
        P[:2, :2] = 0.5 * (cov + cov.T)
        if wind_var_mps2 > 0.0:
            var = np.maximum(P.diagonal()[IX_WIND_N : IX_WIND_E + 1], wind_var_mps2)
            P[IX_WIND_N : IX_WIND_E + 1, :] = 0.0
            P[:, IX_WIND_N : IX_WIND_E + 1] = 0.0
            P[IX_WIND_N, IX_WIND_N], P[IX_WIND_E, IX_WIND_E] = var
        if not _is_pd(P):
            P = repair_covariance(P)
        x = self._x.copy()
        x[IX_NORTH] = north_m
        x[IX_EAST] = east_m
        x[IX_WIND_N : IX_WIND_E + 1] += shift
        self._x = x
        self._P = P


def initial_covariance(
    position_sigma_m: float, wind_sigma_mps: float, bias_sigma_rad: float, scale_sigma: float
) -> FloatArray:
    """Diagonal initial covariance from 1-σ values (zeros are floored to ``MIN_VARIANCE``)."""
    sigmas = [position_sigma_m, position_sigma_m, wind_sigma_mps, wind_sigma_mps]
    var = np.array([*sigmas, bias_sigma_rad, scale_sigma]) ** 2
    return np.diag(np.maximum(var, MIN_VARIANCE))
