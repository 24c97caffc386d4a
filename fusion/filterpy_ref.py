"""The navigation EKF run through ``filterpy.kalman.ExtendedKalmanFilter`` (the reference).

Same state, process model and measurement models as :mod:`fusion.ekf` / :mod:`fusion.models`, but
every step is filterpy's own algebra, fed from the plainly written model functions
(:func:`fusion.ekf.predict_state`, :func:`~fusion.ekf.process_jacobian`,
:func:`~fusion.ekf.process_noise_matrix`, the models' ``h`` / ``jacobian`` / ``residual``).
``tests/test_filterpy_match.py`` checks that the optimised production step matches it.

filterpy's traps, and how they are handled here:

- ``ExtendedKalmanFilter.predict()`` is linear (``x = F x``): :meth:`_Filter.predict_x` is
  overridden with the nonlinear process model, and ``F`` / ``Q`` are set from the state *before*
  the prediction;
- a 1-D ``z`` silently broadcasts ``z - h(x)`` into a matrix: ``z`` is passed as an (m, 1) column
  and ``Hx`` returns a column;
- angle residuals are not wrapped: ``residual=`` is the model's wrapping residual;
- filterpy does not gate: the gate is computed first, with plain numpy, from the same ``S``.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from fusion.ekf import (
    STATE_DIM,
    ProcessInputs,
    ProcessNoise,
    predict_state,
    process_jacobian,
    process_noise_matrix,
)
from fusion.gating import diagnostics_record, gate_test_ratio, inverse_if_pd, passes_gate
from fusion.models import MeasurementModel
from fusion.types import FloatArray, UpdateDiagnostics


class _Filter(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear state prediction plugged in."""

    def __init__(self) -> None:
        super().__init__(dim_x=STATE_DIM, dim_z=2)
        self.u_in: ProcessInputs | None = None
        self.dt_s = 0.0

    def predict_x(self, u: object = 0) -> None:
        assert self.u_in is not None
        x_col: FloatArray = np.asarray(self.x, dtype=np.float64)  # type: ignore[has-type]
        self.x = predict_state(x_col.ravel(), self.u_in, self.dt_s).reshape(-1, 1)


class FilterpyReference:
    """The reference filter: ``predict(u, dt)`` and gated ``update(model, u)`` like :class:`Ekf`."""

    def __init__(self, x0: FloatArray, P0: FloatArray, noise: ProcessNoise, gate_sigma: float) -> None:
        self._kf = _Filter()
        self._kf.x = np.array(x0, dtype=float).reshape(-1, 1)
        self._kf.P = np.array(P0, dtype=float)
        self.noise = noise
        self.gate_sigma = float(gate_sigma)

    @property
    def state(self) -> FloatArray:
        """A copy of the state vector (1-D)."""
        return np.asarray(self._kf.x, dtype=float).ravel().copy()

    @property
    def covariance(self) -> FloatArray:
        """A copy of the covariance."""
        return np.array(self._kf.P, dtype=float)

    def predict(self, u: ProcessInputs, dt_s: float) -> None:
        """One prediction over ``dt_s`` seconds with inputs ``u`` held."""
        if dt_s == 0.0:
            return
        x = self._kf.x.ravel()
        self._kf.F = process_jacobian(x, u, dt_s)
        self._kf.Q = process_noise_matrix(x, u, dt_s, self.noise)
        self._kf.u_in = u
        self._kf.dt_s = dt_s
        self._kf.predict()

    def update(self, model: MeasurementModel, u: ProcessInputs | None) -> UpdateDiagnostics:
        """Gate (plain numpy), then filterpy's Joseph-form update; returns the diagnostics record."""
        kf = self._kf
        x = kf.x.ravel()
        H = np.asarray(model.jacobian(x, u), dtype=float)
        R = np.asarray(model.R, dtype=float)
        y = model.residual(model.z, model.h(x, u))
        S = H @ kf.P @ H.T + R
        SI = inverse_if_pd(S)
        ratio = gate_test_ratio(y, SI, getattr(model, "gate_sigma", 0.0) or self.gate_sigma)
        if SI is None or not passes_gate(ratio):
            return diagnostics_record(model.t_s, model.source, model.z, R, y, S, ratio, True, False)
        kf.dim_z = len(model.z)
        kf.update(
            np.asarray(model.z, dtype=float).reshape(-1, 1),
            HJacobian=lambda xc: np.asarray(model.jacobian(xc.ravel(), u), dtype=float),
            Hx=lambda xc: model.h(xc.ravel(), u).reshape(-1, 1),
            R=R,
            residual=lambda a, b: model.residual(a.ravel(), b.ravel()).reshape(-1, 1),
        )
        return diagnostics_record(model.t_s, model.source, model.z, R, y, S, ratio, False, True)
