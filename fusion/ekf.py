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
  processes with correlation time τ (``config.filter.input_correlation_s``, default
  ``INPUT_CORRELATION_S`` = 0.1 s; docs/fusion.md says what it does to consistency). For steps
  longer than about τ the position error they cause is a random walk with spectral density
  ``2 σ² τ``: position variance grows by ``dt · 2 σ_v² τ · (s cos θ)²`` along the flight direction and by
  ``dt · 2 σ_ψ² τ · (s TAS cos θ)²`` across it. σ_v is applied to the true airspeed (the EAS→TAS
  ratio, below 1.1 under 2 km, is neglected);
- wind: random walk per axis, variance growth ``(σ_w² + 2 (I |ŵ|)² / τ_g) · dt`` (floor
  ``wind_rw_mps_per_sqrt_s``, gusts from ``turbulence_intensity`` I and ``gust_correlation_s``);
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
kernels (:mod:`fusion.ekf_kernels`): the prediction writes out ``F P Fᵀ + Q`` for the sparse ``F``,
and the two measurements whose ``H`` only selects states (2-D position fixes and GPS; joint
N/E/yaw vision fixes) write out the expanded Joseph form entry by entry (:meth:`Ekf.update`). They
are exact special cases of the general matrix update :meth:`Ekf.update_general`, which every other
model uses; ``tests/test_ekf_fast_path.py`` checks both agree to 1e-12 on random inputs.

Modules: :mod:`fusion.ekf_model` (state layout, process model, noise; the plain reference),
:mod:`fusion.ekf_guards` (covariance guards, packed ``P``), :mod:`fusion.ekf_kernels` (the fast
scalar kernels), this module (the :class:`Ekf` class; every public name of the others is
importable from here as before).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from fusion import ekf_kernels
from fusion.ekf_guards import (
    FINITE_PROBE,
    MIRROR_UPPER,
    is_pd,
    matrix,
    needs_repair,
    repair_covariance,
)
from fusion.ekf_guards import cap_variances as _cap_variances  # noqa: F401  (former private name)
from fusion.ekf_model import (
    INPUT_CORRELATION_S,
    IX_BIAS,
    IX_EAST,
    IX_NORTH,
    IX_SCALE,
    IX_WIND_E,
    IX_WIND_N,
    MAX_VARIANCE,
    MIN_VARIANCE,
    SCALE_LIMITS,
    STATE_DIM,
    STATE_NAMES,
    ProcessInputs,
    ProcessNoise,
    ground_velocity,
    initial_covariance,
    predict_state,
    process_jacobian,
    process_noise_matrix,
)
from fusion.errors import InputError
from fusion.gating import diagnostics_record, gate_test_ratio, inverse_if_pd, passes_gate
from fusion.rotations import wrap_pi
from fusion.types import FloatArray, UpdateDiagnostics

if TYPE_CHECKING:
    from fusion.models import MeasurementModel

__all__ = [
    "INPUT_CORRELATION_S", "IX_BIAS", "IX_EAST", "IX_NORTH", "IX_SCALE", "IX_WIND_E", "IX_WIND_N",
    "MAX_VARIANCE", "MIN_VARIANCE", "SCALE_LIMITS", "STATE_DIM", "STATE_NAMES", "Ekf",
    "ProcessInputs", "ProcessNoise", "ground_velocity", "initial_covariance", "predict_state",
    "process_jacobian", "process_noise_matrix", "repair_covariance",
]

_needs_repair = needs_repair  # former private names, used by tests
_is_pd = is_pd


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
        if not is_pd(P):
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
        return matrix(self._pl)

    def snapshot(self) -> tuple[FloatArray, FloatArray]:
        """Copies of ``(x, P)`` for :meth:`restore`."""
        return np.array(self._xl), matrix(self._pl)

    def restore(self, x: FloatArray, P: FloatArray) -> None:
        """Set the state to a snapshot taken earlier (copied; InputError for wrong shapes).

        ``P`` is taken as symmetric (snapshots are exactly): its upper triangle is kept, mirrored.
        """
        if x.shape != (STATE_DIM,) or P.shape != (STATE_DIM, STATE_DIM):
            raise InputError(f"EKF restore needs a 6-vector and a 6×6 matrix, got {x.shape}, {P.shape}")
        pl = P.ravel().tolist()
        self._xl = x.tolist()
        self._pl = list(MIRROR_UPPER(pl))

    # -- prediction and the fast updates: scalar kernels bound as methods ----------------------
    predict = ekf_kernels.predict
    _update_position = ekf_kernels.update_position
    _update_pose = ekf_kernels.update_pose

    # -- updates -------------------------------------------------------------------------------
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
            return self._update_pose(model)  # type: ignore[arg-type]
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
        ratio = gate_test_ratio(y, SI, getattr(model, "gate_sigma", 0.0) or self.gate_sigma)
        if SI is None or not passes_gate(ratio):
            return diagnostics_record(model.t_s, model.source, model.z, R, y, S, ratio, True, False)
        K = PHt @ SI
        # Joseph form (I-KH) P (I-KH)' + K R K', factored as A - (A H' - K R) K' with A = P - K H P.
        A = P - K @ (H @ P)
        Pn = A - (A @ H.T - K @ R) @ K.T
        fused = self._commit(Pn, x + K @ y, check_pd=True)
        return diagnostics_record(model.t_s, model.source, model.z, R, y, S, ratio, False, fused)

    def _store(self, Pn: list[float], xs: list[float], check_pd: bool) -> bool:
        """The fast paths' :meth:`_commit`: ``Pn`` (36 floats, row-major, already symmetric), ``xs``."""
        # All finite: a sum of finite numbers is finite unless it overflows (then check each).
        if not (math.isfinite(sum(Pn, sum(xs))) or all(map(math.isfinite, Pn + xs))):
            return False
        if check_pd:
            P = matrix(Pn)
            if needs_repair(P):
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
        if not math.isfinite(float(Pn.ravel() @ FINITE_PROBE)):
            return False
        if check_pd and needs_repair(Pn):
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
        if not is_pd(P):
            P = repair_covariance(P)
        x[IX_NORTH] = north_m
        x[IX_EAST] = east_m
        x[IX_WIND_N : IX_WIND_E + 1] += shift
        self._xl = x.tolist()
        self._pl = P.ravel().tolist()

