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

Updates are Joseph form, symmetrised; after every operation the covariance is checked to be finite,
and after updates that can collapse a variance positive definite with margin (:func:`_needs_repair`:
Cholesky pivots) and repaired with an eigenvalue floor on its correlation matrix if not; a
measurement whose innovation covariance S is not positive definite is refused; a prediction that
would produce a non-finite state raises :class:`fusion.errors.InputError` and leaves the filter
untouched. Everything is pure Python floats / numpy.

Speed (``fbnav bench filter``). At 6 states numpy's per-call overhead (about 1–2 µs per small-array
call) dominates, so :class:`Ekf` holds ``x`` and ``P`` as Python floats and runs closed-form scalar
kernels: the prediction writes out ``F P Fᵀ + Q`` for the sparse ``F``, and the two measurements
whose ``H`` only selects states (2-D position fixes and GPS; joint N/E/yaw vision fixes) write out
the expanded Joseph form entry by entry (:meth:`Ekf.update`). They are exact special cases of the
general matrix update :meth:`Ekf.update_general`, which every other model uses;
``tests/test_ekf_fast_path.py`` checks both agree to 1e-12 on random inputs.
"""

from __future__ import annotations

import math
import operator
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import numpy as np

from fusion.config import SensorConfig
from fusion.errors import InputError
from fusion.gating import (
    diagnostics_record,
    gate_test_ratio,
    inverse_if_pd,
    inverse_sym3,
    passes_gate,
)
from fusion.kinematics import ground_velocity_ne
from fusion.rotations import wrap_pi
from fusion.types import FloatArray, UpdateDiagnostics

if TYPE_CHECKING:
    from fusion.models import MeasurementModel, PoseMeasurement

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
_MAX_VARIANCE_TUPLE = tuple(MAX_VARIANCE.tolist())
_FINITE_PROBE = np.diag(1.0 / MAX_VARIANCE).ravel()
"""``P.ravel() @ _FINITE_PROBE`` is NaN if any entry of P is not finite (0·inf)."""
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


def _needs_repair(P: FloatArray) -> bool:
    """True unless ``P`` is safely positive definite for the filter.

    Repair is due when a variance is below ``MIN_VARIANCE``, the Cholesky factorisation fails, or
    a pivot ratio ``L_ii² / P_ii`` (the share of a state's variance not explained by the states
    before it; never below the smallest eigenvalue of the correlation matrix) is below the
    repair's eigenvalue floor: then rounding decides the sign of the smallest eigenvalue.
    """
    d = P.diagonal()
    if bool((d < MIN_VARIANCE).any()):
        return True
    try:
        L = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return True
    return bool((np.square(L.diagonal()) < _CORRELATION_EIG_FLOOR * d).any())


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


_PACK_MATRIX = struct.Struct(f"{STATE_DIM * STATE_DIM}d").pack
_MIRROR_UPPER = operator.itemgetter(
    *[min(i, j) * STATE_DIM + max(i, j) for i in range(STATE_DIM) for j in range(STATE_DIM)]
)
"""Row-major 36 values → their upper triangle mirrored below the diagonal (a tuple)."""


def _matrix(pl: list[float]) -> FloatArray:
    """A new, writable 6×6 float64 array of 36 row-major floats (packing beats ``np.array``)."""
    return np.frombuffer(bytearray(_PACK_MATRIX(*pl))).reshape(STATE_DIM, STATE_DIM)


def _finite_or_inf(ratio: float) -> float:
    """A gate test ratio, ``inf`` when not finite (as :func:`fusion.gating.gate_test_ratio`)."""
    return ratio if math.isfinite(ratio) else math.inf


def _gain_row3(
    b0: float, b1: float, b2: float, inv: tuple[float, ...], s: tuple[float, ...]
) -> tuple[float, float, float, float, float, float]:
    """Row ``(k0, k1, k2, e0, e1, e2)`` of ``K = Bᵀ S⁻¹`` and ``E = Bᵀ − K S`` for a 3-row ``B``.

    ``(b0, b1, b2)`` is the row of ``Bᵀ``; ``inv`` and ``s`` are the upper triangles
    ``(00, 01, 02, 11, 12, 22)`` of ``S⁻¹`` and ``S``.
    """
    i00, i01, i02, i11, i12, i22 = inv
    s00, s01, s02, s11, s12, s22 = s
    k0 = b0 * i00 + b1 * i01 + b2 * i02
    k1 = b0 * i01 + b1 * i11 + b2 * i12
    k2 = b0 * i02 + b1 * i12 + b2 * i22
    e0 = b0 - (k0 * s00 + k1 * s01 + k2 * s02)
    e1 = b1 - (k0 * s01 + k1 * s11 + k2 * s12)
    e2 = b2 - (k0 * s02 + k1 * s12 + k2 * s22)
    return k0, k1, k2, e0, e1, e2


class Ekf:
    """The production EKF (closed-form scalar kernels for this 6-state model; matches filterpy_ref).

    ``x0`` is the initial state (order of ``STATE_NAMES``), ``P0`` its 6×6 covariance,
    ``gate_sigma`` the Mahalanobis gate of every update.

    Representation: the filter works on Python floats (the kernels are scalar code), so it holds
    ``x`` as a list ``_xl`` of 6 floats and ``P`` as a row-major list ``_pl`` of 36 floats; the
    accessors (:attr:`state`, :attr:`covariance`, :meth:`snapshot`) build fresh numpy arrays
    from them. ``P`` is kept exactly symmetric (every operation writes mirrored entries), so the
    kernels read only its upper triangle.
    """

    __slots__ = ("_xl", "_pl", "noise", "gate_sigma")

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
        self._xl: list[float] = x.tolist()
        self._pl: list[float] = P.ravel().tolist()
        self.noise = noise
        self.gate_sigma = float(gate_sigma)

    # -- state access ------------------------------------------------------------------------
    @property
    def state(self) -> FloatArray:
        """A copy of the state vector ``x`` (order of ``STATE_NAMES``)."""
        return np.array(self._xl)

    @property
    def covariance(self) -> FloatArray:
        """A copy of the 6×6 state covariance ``P``."""
        return _matrix(self._pl)

    def snapshot(self) -> tuple[FloatArray, FloatArray]:
        """Copies of ``(x, P)`` for :meth:`restore`."""
        return np.array(self._xl), _matrix(self._pl)

    def restore(self, x: FloatArray, P: FloatArray) -> None:
        """Set the state to a snapshot taken earlier (copied; InputError for wrong shapes).

        ``P`` is taken as symmetric (snapshots are exactly): its upper triangle is kept, mirrored.
        """
        if x.shape != (STATE_DIM,) or P.shape != (STATE_DIM, STATE_DIM):
            raise InputError(f"EKF restore needs a 6-vector and a 6×6 matrix, got {x.shape}, {P.shape}")
        pl = P.ravel().tolist()
        self._xl = x.tolist()
        self._pl = list(_MIRROR_UPPER(pl))

    # -- prediction ----------------------------------------------------------------------------
    def predict(self, u: ProcessInputs, dt_s: float) -> None:
        """Propagate over ``dt_s`` ≥ 0 seconds with inputs ``u`` held (InputError for bad dt).

        ``P' = F P Fᵀ + Q`` written out in scalars: ``F = I + A`` where ``A`` is non-zero only in
        the position rows (``A[0, 2] = A[1, 3] = dt`` and the bias and scale columns, see
        :func:`process_jacobian`), so only the position rows/columns of ``P`` change besides the
        diagonal of ``Q`` (:func:`process_noise_matrix`).
        """
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise InputError(f"EKF prediction step {dt_s} s must be finite and >= 0")
        if dt_s == 0.0:
            return
        x_n, x_e, w_n, w_e, b, s = self._xl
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
        # The non-trivial entries of F (rows north, east), as in process_jacobian.
        f04, f05 = a * sn * dt_s, vh_dt * c
        f14, f15 = -a * c * dt_s, vh_dt * sn
        # Q as in process_noise_matrix: along/cross-track position noise, random-walk diagonal.
        noise = self.noise
        q_along = noise.airspeed_psd * s_cos * s_cos * dt_s
        q_cross = noise.yaw_psd * a * a * dt_s
        (p00, p01, p02, p03, p04, p05, _, p11, p12, p13, p14, p15,
         _, _, p22, p23, p24, p25, _, _, _, p33, p34, p35,
         _, _, _, _, p44, p45, _, _, _, _, _, p55) = self._pl  # fmt: skip
        # T = F P, rows north (t0j) and east (t1j); the other rows of T are those of P.
        t00 = p00 + dt_s * p02 + f04 * p04 + f05 * p05
        t01 = p01 + dt_s * p12 + f04 * p14 + f05 * p15
        t02 = p02 + dt_s * p22 + f04 * p24 + f05 * p25
        t03 = p03 + dt_s * p23 + f04 * p34 + f05 * p35
        t04 = p04 + dt_s * p24 + f04 * p44 + f05 * p45
        t05 = p05 + dt_s * p25 + f04 * p45 + f05 * p55
        t11 = p11 + dt_s * p13 + f14 * p14 + f15 * p15
        t12 = p12 + dt_s * p23 + f14 * p24 + f15 * p25
        t13 = p13 + dt_s * p33 + f14 * p34 + f15 * p35
        t14 = p14 + dt_s * p34 + f14 * p44 + f15 * p45
        t15 = p15 + dt_s * p35 + f14 * p45 + f15 * p55
        # T Fᵀ changes only columns north/east: the 2×2 position block (+ its Q).
        n00 = t00 + dt_s * t02 + f04 * t04 + f05 * t05 + (q_along * c * c + q_cross * sn * sn)
        n01 = t01 + dt_s * t03 + f14 * t04 + f15 * t05 + (q_along - q_cross) * c * sn
        n11 = t11 + dt_s * t13 + f14 * t14 + f15 * t15 + (q_along * sn * sn + q_cross * c * c)
        n22 = p22 + noise.wind_psd * dt_s
        n33 = p33 + noise.wind_psd * dt_s
        n44 = p44 + noise.heading_bias_psd * dt_s
        n55 = p55 + noise.airspeed_scale_psd * dt_s
        pl = [
            n00, n01, t02, t03, t04, t05, n01, n11, t12, t13, t14, t15,
            t02, t12, n22, p23, p24, p25, t03, t13, p23, n33, p34, p35,
            t04, t14, p24, p34, n44, p45, t05, t15, p25, p35, p45, n55,
        ]  # fmt: skip
        # All finite: a sum of finite numbers is finite unless it overflows (then check each).
        if not (math.isfinite(sum(pl)) or all(map(math.isfinite, pl))):
            raise InputError(f"EKF prediction over {dt_s} s gives a non-finite covariance")
        hi = _MAX_VARIANCE_TUPLE
        if n00 > hi[0] or n11 > hi[1] or n22 > hi[2] or n33 > hi[3] or n44 > hi[4] or n55 > hi[5]:
            pl = _cap_variances(_matrix(pl)).ravel().tolist()
        self._xl = [n_new, e_new, w_n, w_e, b, s]
        self._pl = pl

    # -- updates ----------------------------------------------------------------------------
    def update(self, model: MeasurementModel, u: ProcessInputs | None) -> UpdateDiagnostics:
        """Gate and (if accepted) fuse one measurement in Joseph form; always returns its record.

        ``u`` are the inputs held at the measurement time (needed by models that predict a
        velocity). A measurement with a non-PD innovation covariance, or one whose fusion would
        give a non-finite result, is refused (``fused=False``) and the state is left untouched.
        Models whose class declares ``fast_path = "position"`` (``H = [I₂ 0]``) or ``"pose"``
        (``H`` rows ``e_north, e_east, −e_bias``, wrapped yaw residual) go through closed-form
        kernels that are exact special cases of :meth:`update_general`; others go through it.
        """
        kind = getattr(model, "fast_path", None)
        if kind == "position":
            return self._update_position(model)
        if kind == "pose":
            return self._update_pose(cast("PoseMeasurement", model))
        return self.update_general(model, u)

    def update_general(self, model: MeasurementModel, u: ProcessInputs | None) -> UpdateDiagnostics:
        """The general update (any model, numpy matrices): the reference of the fast paths.

        Joseph form ``(I−KH) P (I−KH)ᵀ + K R Kᵀ`` factored as ``A − (A Hᵀ − K R) Kᵀ`` with
        ``A = P − K H P``; expanded, that is ``P − K B − E Kᵀ`` with ``B = H P`` and
        ``E = P Hᵀ − K S`` (exact for any ``K``), the form the fast paths write out.
        """
        x, P = self.snapshot()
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
        """:meth:`update_general` for ``H = [I₂ 0]``, written out in scalars.

        ``B = H P`` is rows north/east of ``P`` (so ``Bᵀ`` row ``i`` is ``(p_i0, p_i1)``),
        ``S = P[:2, :2] + R`` with its closed-form 2×2 inverse. R's symmetric part is used.
        """
        z0, z1 = model.z.tolist()
        (r00, r01), (r10, r11) = model.R.tolist()
        r01 = 0.5 * (r01 + r10)
        x0, x1, x2, x3, x4, x5 = self._xl
        (p00, p01, p02, p03, p04, p05, _, p11, p12, p13, p14, p15,
         _, _, p22, p23, p24, p25, _, _, _, p33, p34, p35,
         _, _, _, _, p44, p45, _, _, _, _, _, p55) = self._pl  # fmt: skip
        y0, y1 = z0 - x0, z1 - x1
        s00, s01, s11 = p00 + r00, p01 + r01, p11 + r11
        det = s00 * s11 - s01 * s01
        t_s, source = model.t_s, model.source
        obs, obs_var, innov, innov_var = (z0, z1), (r00, r11), (y0, y1), (s00, s11)
        if not (s00 > 0.0 and det > 0.0 and math.isfinite(det)):
            return UpdateDiagnostics(t_s, source, obs, obs_var, innov, innov_var, math.inf, True, False)
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        w0, w1 = i00 * y0 + i01 * y1, i01 * y0 + i11 * y1  # S⁻¹ y
        ratio = (y0 * w0 + y1 * w1) / (self.gate_sigma * self.gate_sigma)
        if not ratio <= 1.0:  # NaN never passes
            ratio = _finite_or_inf(ratio)
            return UpdateDiagnostics(t_s, source, obs, obs_var, innov, innov_var, ratio, True, False)
        # K = B^T S^-1 and E = B^T - K S, one row per state.
        k00, k01 = p00 * i00 + p01 * i01, p00 * i01 + p01 * i11
        k10, k11 = p01 * i00 + p11 * i01, p01 * i01 + p11 * i11
        k20, k21 = p02 * i00 + p12 * i01, p02 * i01 + p12 * i11
        k30, k31 = p03 * i00 + p13 * i01, p03 * i01 + p13 * i11
        k40, k41 = p04 * i00 + p14 * i01, p04 * i01 + p14 * i11
        k50, k51 = p05 * i00 + p15 * i01, p05 * i01 + p15 * i11
        e00, e01 = p00 - (k00 * s00 + k01 * s01), p01 - (k00 * s01 + k01 * s11)
        e10, e11 = p01 - (k10 * s00 + k11 * s01), p11 - (k10 * s01 + k11 * s11)
        e20, e21 = p02 - (k20 * s00 + k21 * s01), p12 - (k20 * s01 + k21 * s11)
        e30, e31 = p03 - (k30 * s00 + k31 * s01), p13 - (k30 * s01 + k31 * s11)
        e40, e41 = p04 - (k40 * s00 + k41 * s01), p14 - (k40 * s01 + k41 * s11)
        e50, e51 = p05 - (k50 * s00 + k51 * s01), p15 - (k50 * s01 + k51 * s11)
        # Joseph form expanded: P' = P - K B - E K^T (upper triangle; mirrored below).
        n00 = p00 - (k00 * p00 + k01 * p01 + e00 * k00 + e01 * k01)
        n01 = p01 - (k00 * p01 + k01 * p11 + e00 * k10 + e01 * k11)
        n02 = p02 - (k00 * p02 + k01 * p12 + e00 * k20 + e01 * k21)
        n03 = p03 - (k00 * p03 + k01 * p13 + e00 * k30 + e01 * k31)
        n04 = p04 - (k00 * p04 + k01 * p14 + e00 * k40 + e01 * k41)
        n05 = p05 - (k00 * p05 + k01 * p15 + e00 * k50 + e01 * k51)
        n11 = p11 - (k10 * p01 + k11 * p11 + e10 * k10 + e11 * k11)
        n12 = p12 - (k10 * p02 + k11 * p12 + e10 * k20 + e11 * k21)
        n13 = p13 - (k10 * p03 + k11 * p13 + e10 * k30 + e11 * k31)
        n14 = p14 - (k10 * p04 + k11 * p14 + e10 * k40 + e11 * k41)
        n15 = p15 - (k10 * p05 + k11 * p15 + e10 * k50 + e11 * k51)
        n22 = p22 - (k20 * p02 + k21 * p12 + e20 * k20 + e21 * k21)
        n23 = p23 - (k20 * p03 + k21 * p13 + e20 * k30 + e21 * k31)
        n24 = p24 - (k20 * p04 + k21 * p14 + e20 * k40 + e21 * k41)
        n25 = p25 - (k20 * p05 + k21 * p15 + e20 * k50 + e21 * k51)
        n33 = p33 - (k30 * p03 + k31 * p13 + e30 * k30 + e31 * k31)
        n34 = p34 - (k30 * p04 + k31 * p14 + e30 * k40 + e31 * k41)
        n35 = p35 - (k30 * p05 + k31 * p15 + e30 * k50 + e31 * k51)
        n44 = p44 - (k40 * p04 + k41 * p14 + e40 * k40 + e41 * k41)
        n45 = p45 - (k40 * p05 + k41 * p15 + e40 * k50 + e41 * k51)
        n55 = p55 - (k50 * p05 + k51 * p15 + e50 * k50 + e51 * k51)
        Pn = [
            n00, n01, n02, n03, n04, n05, n01, n11, n12, n13, n14, n15,
            n02, n12, n22, n23, n24, n25, n03, n13, n23, n33, n34, n35,
            n04, n14, n24, n34, n44, n45, n05, n15, n25, n35, n45, n55,
        ]  # fmt: skip
        xs = [
            x0 + (p00 * w0 + p01 * w1), x1 + (p01 * w0 + p11 * w1), x2 + (p02 * w0 + p12 * w1),
            x3 + (p03 * w0 + p13 * w1), x4 + (p04 * w0 + p14 * w1), x5 + (p05 * w0 + p15 * w1),
        ]  # fmt: skip
        # Smallest possible variance ratio posterior/prior: r_min / (r_min + lambda_max(P_ne)).
        half_tr_r, half_tr_p = 0.5 * (r00 + r11), 0.5 * (p00 + p11)
        r_min = half_tr_r - math.sqrt(0.25 * (r00 - r11) ** 2 + r01 * r01)
        p_max = half_tr_p + math.sqrt(0.25 * (p00 - p11) ** 2 + p01 * p01)
        risky = not r_min > _COLLAPSE_RATIO * (r_min + p_max)
        fused = self._store(Pn, xs, check_pd=risky)
        return UpdateDiagnostics(t_s, source, obs, obs_var, innov, innov_var, ratio, False, fused)

    def _update_pose(self, model: PoseMeasurement) -> UpdateDiagnostics:
        """:meth:`update_general` for the joint north/east/yaw fix, written out in scalars.

        ``H`` rows are ``e_north, e_east, −e_bias``. With ``D = diag(1, 1, −1)`` the kernel uses
        ``H' = D H`` (rows ``e_north, e_east, e_bias``: ``Bᵀ`` row ``i`` is ``(p_i0, p_i1, p_i4)``),
        ``y' = D y``, ``R' = D R D``; then ``S' = D S D``, ``K' = K D``, so ``K' y' = K y``, the
        Joseph covariance and ``y'ᵀ S'⁻¹ y'`` are unchanged. The yaw residual is wrapped exactly
        as :class:`~fusion.models.PoseMeasurement` does. R's symmetric part is used.
        """
        z0, z1, z2 = model.z.tolist()
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = model.R.tolist()
        x0, x1, x2, x3, x4, x5 = self._xl
        (p00, p01, p02, p03, p04, p05, _, p11, p12, p13, p14, p15,
         _, _, p22, p23, p24, p25, _, _, _, p33, p34, p35,
         _, _, _, _, p44, p45, _, _, _, _, _, p55) = self._pl  # fmt: skip
        y0, y1 = z0 - x0, z1 - x1
        y2 = wrap_pi(z2 - wrap_pi(model.ahrs_yaw_rad - x4))
        v2 = -y2  # the yaw innovation of H'
        s = (p00 + r00, p01 + 0.5 * (r01 + r10), p04 - 0.5 * (r02 + r20),
             p11 + r11, p14 - 0.5 * (r12 + r21), p44 + r22)  # fmt: skip
        t_s, source = model.t_s, model.source
        obs, obs_var, innov, innov_var = (z0, z1, z2), (r00, r11, r22), (y0, y1, y2), (s[0], s[3], s[5])
        inv = inverse_sym3(*s)
        if inv is None:
            return UpdateDiagnostics(t_s, source, obs, obs_var, innov, innov_var, math.inf, True, False)
        i00, i01, i02, i11, i12, i22 = inv
        w0 = i00 * y0 + i01 * y1 + i02 * v2  # S'⁻¹ y'
        w1 = i01 * y0 + i11 * y1 + i12 * v2
        w2 = i02 * y0 + i12 * y1 + i22 * v2
        ratio = (y0 * w0 + y1 * w1 + v2 * w2) / (self.gate_sigma * self.gate_sigma)
        if not ratio <= 1.0:  # NaN never passes
            ratio = _finite_or_inf(ratio)
            return UpdateDiagnostics(t_s, source, obs, obs_var, innov, innov_var, ratio, True, False)
        # K = B'ᵀ S'⁻¹ and E = B'ᵀ − K S', one row per state.
        k00, k01, k02, e00, e01, e02 = _gain_row3(p00, p01, p04, inv, s)
        k10, k11, k12, e10, e11, e12 = _gain_row3(p01, p11, p14, inv, s)
        k20, k21, k22, e20, e21, e22 = _gain_row3(p02, p12, p24, inv, s)
        k30, k31, k32, e30, e31, e32 = _gain_row3(p03, p13, p34, inv, s)
        k40, k41, k42, e40, e41, e42 = _gain_row3(p04, p14, p44, inv, s)
        k50, k51, k52, e50, e51, e52 = _gain_row3(p05, p15, p45, inv, s)
        # Joseph form expanded: P' = P - K B' - E Kᵀ (upper triangle; mirrored below).
        n00 = p00 - (k00 * p00 + k01 * p01 + k02 * p04 + e00 * k00 + e01 * k01 + e02 * k02)
        n01 = p01 - (k00 * p01 + k01 * p11 + k02 * p14 + e00 * k10 + e01 * k11 + e02 * k12)
        n02 = p02 - (k00 * p02 + k01 * p12 + k02 * p24 + e00 * k20 + e01 * k21 + e02 * k22)
        n03 = p03 - (k00 * p03 + k01 * p13 + k02 * p34 + e00 * k30 + e01 * k31 + e02 * k32)
        n04 = p04 - (k00 * p04 + k01 * p14 + k02 * p44 + e00 * k40 + e01 * k41 + e02 * k42)
        n05 = p05 - (k00 * p05 + k01 * p15 + k02 * p45 + e00 * k50 + e01 * k51 + e02 * k52)
        n11 = p11 - (k10 * p01 + k11 * p11 + k12 * p14 + e10 * k10 + e11 * k11 + e12 * k12)
        n12 = p12 - (k10 * p02 + k11 * p12 + k12 * p24 + e10 * k20 + e11 * k21 + e12 * k22)
        n13 = p13 - (k10 * p03 + k11 * p13 + k12 * p34 + e10 * k30 + e11 * k31 + e12 * k32)
        n14 = p14 - (k10 * p04 + k11 * p14 + k12 * p44 + e10 * k40 + e11 * k41 + e12 * k42)
        n15 = p15 - (k10 * p05 + k11 * p15 + k12 * p45 + e10 * k50 + e11 * k51 + e12 * k52)
        n22 = p22 - (k20 * p02 + k21 * p12 + k22 * p24 + e20 * k20 + e21 * k21 + e22 * k22)
        n23 = p23 - (k20 * p03 + k21 * p13 + k22 * p34 + e20 * k30 + e21 * k31 + e22 * k32)
        n24 = p24 - (k20 * p04 + k21 * p14 + k22 * p44 + e20 * k40 + e21 * k41 + e22 * k42)
        n25 = p25 - (k20 * p05 + k21 * p15 + k22 * p45 + e20 * k50 + e21 * k51 + e22 * k52)
        n33 = p33 - (k30 * p03 + k31 * p13 + k32 * p34 + e30 * k30 + e31 * k31 + e32 * k32)
        n34 = p34 - (k30 * p04 + k31 * p14 + k32 * p44 + e30 * k40 + e31 * k41 + e32 * k42)
        n35 = p35 - (k30 * p05 + k31 * p15 + k32 * p45 + e30 * k50 + e31 * k51 + e32 * k52)
        n44 = p44 - (k40 * p04 + k41 * p14 + k42 * p44 + e40 * k40 + e41 * k41 + e42 * k42)
        n45 = p45 - (k40 * p05 + k41 * p15 + k42 * p45 + e40 * k50 + e41 * k51 + e42 * k52)
        n55 = p55 - (k50 * p05 + k51 * p15 + k52 * p45 + e50 * k50 + e51 * k51 + e52 * k52)
        Pn = [
            n00, n01, n02, n03, n04, n05, n01, n11, n12, n13, n14, n15,
            n02, n12, n22, n23, n24, n25, n03, n13, n23, n33, n34, n35,
            n04, n14, n24, n34, n44, n45, n05, n15, n25, n35, n45, n55,
        ]  # fmt: skip
        xs = [
            x0 + (p00 * w0 + p01 * w1 + p04 * w2), x1 + (p01 * w0 + p11 * w1 + p14 * w2),
            x2 + (p02 * w0 + p12 * w1 + p24 * w2), x3 + (p03 * w0 + p13 * w1 + p34 * w2),
            x4 + (p04 * w0 + p14 * w1 + p44 * w2), x5 + (p05 * w0 + p15 * w1 + p45 * w2),
        ]  # fmt: skip
        fused = self._store(Pn, xs, check_pd=True)
        return UpdateDiagnostics(t_s, source, obs, obs_var, innov, innov_var, ratio, False, fused)

    def _store(self, Pn: list[float], xs: list[float], check_pd: bool) -> bool:
        """The fast paths' :meth:`_commit`: ``Pn`` (36 floats, row-major, already symmetric), ``xs``."""
        # All finite: a sum of finite numbers is finite unless it overflows (then check each).
        if not (math.isfinite(sum(Pn, sum(xs))) or all(map(math.isfinite, Pn + xs))):
            return False
        if check_pd:
            P = _matrix(Pn)
            if _needs_repair(P):
                Pn = repair_covariance(P).ravel().tolist()
        if not -math.pi <= xs[IX_BIAS] < math.pi:
            xs[IX_BIAS] = wrap_pi(xs[IX_BIAS])
        if not SCALE_LIMITS[0] <= xs[IX_SCALE] <= SCALE_LIMITS[1]:
            xs[IX_SCALE] = min(max(xs[IX_SCALE], SCALE_LIMITS[0]), SCALE_LIMITS[1])
        self._xl = xs
        self._pl = Pn
        return True

    def _commit(self, Pn: FloatArray, xn: FloatArray, check_pd: bool) -> bool:
        """Symmetrise, guard and store an updated ``(x, P)``; False (nothing stored) if not finite.

        Joseph form keeps P positive semi-definite up to rounding, which can only break it when a
        variance collapses by many orders of magnitude (tiny R against huge P); ``check_pd`` asks
        for :func:`_needs_repair` (and the eigenvalue-floor repair when it says so).
        """
        Pn += Pn.T
        Pn *= 0.5
        # A non-finite gain shows in Pn (K R Kᵀ), so probing Pn covers x as well.
        if not math.isfinite(float(Pn.ravel() @ _FINITE_PROBE)):
            return False
        if check_pd and _needs_repair(Pn):
            Pn = repair_covariance(Pn)
        if not -math.pi <= xn[IX_BIAS] < math.pi:
            xn[IX_BIAS] = wrap_pi(xn[IX_BIAS])
        if not SCALE_LIMITS[0] <= xn[IX_SCALE] <= SCALE_LIMITS[1]:
            xn[IX_SCALE] = min(max(xn[IX_SCALE], SCALE_LIMITS[0]), SCALE_LIMITS[1])
        self._xl = xn.tolist()
        self._pl = Pn.ravel().tolist()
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
        x, P = self.snapshot()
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
        x[IX_NORTH] = north_m
        x[IX_EAST] = east_m
        x[IX_WIND_N : IX_WIND_E + 1] += shift
        self._xl = x.tolist()
        self._pl = P.ravel().tolist()


def initial_covariance(
    position_sigma_m: float, wind_sigma_mps: float, bias_sigma_rad: float, scale_sigma: float
) -> FloatArray:
    """Diagonal initial covariance from 1-σ values (zeros are floored to ``MIN_VARIANCE``)."""
    sigmas = [position_sigma_m, position_sigma_m, wind_sigma_mps, wind_sigma_mps]
    var = np.array([*sigmas, bias_sigma_rad, scale_sigma]) ** 2
    return np.diag(np.maximum(var, MIN_VARIANCE))
