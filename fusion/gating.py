"""Innovation gating, the per-update diagnostics record, and detection of sustained rejection.

Gate (as PX4 EKF2 / ArduPilot EKF3): with innovation ``y`` and innovation covariance ``S``, the
squared Mahalanobis distance is ``d² = yᵀ S⁻¹ y`` and ``test_ratio = d² / gate_sigma²``; the
measurement is rejected when ``test_ratio > 1`` (default gate 5σ, ``config.filter.gate_sigma``).
An ``S`` that is not symmetric positive definite gets ``test_ratio = inf`` and is rejected.

Sustained rejection (:class:`RejectionMonitor`): when an absolute source (vision fixes, GPS) is
rejected for longer than ``reset_after_s`` **and** the rejected measurements agree with each other,
the filter, not the measurements, is most likely wrong (e.g. an overconfident dead-reckoning
drift); the navigator then resets to them. "Agree" means: the rejected innovations
(measurement − prediction at its own time, N/E metres) fit an offset plus a constant drift rate,
``o_i ≈ a + b (t_i − t_last)``, weighted least squares with each measurement's own N/E
covariance, and every residual lies within the gate. Innovations are compared rather than raw
positions, so the aircraft's motion between the fixes cancels out; the drift term ``b`` (m/s)
absorbs a wrong velocity (typically a wrong wind estimate) and is returned so the caller can
correct it. A new rejected measurement that does not fit is kept with the longest consistent
tail of the streak.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fusion.errors import InputError
from fusion.types import FloatArray, UpdateDiagnostics


def inverse_if_pd(S: FloatArray) -> FloatArray | None:
    """``S⁻¹`` when ``S`` is finite, symmetric positive definite, otherwise ``None``."""
    if S.shape == (2, 2):
        a, d = float(S[0, 0]), float(S[1, 1])
        b = 0.5 * (float(S[0, 1]) + float(S[1, 0]))
        det = a * d - b * b
        if not (a > 0.0 and det > 0.0 and math.isfinite(det)):
            return None
        return np.array([[d / det, -b / det], [-b / det, a / det]], dtype=np.float64)
    S = 0.5 * (S + S.T)
    if not math.isfinite(S.sum()):
        return None
    try:
        np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return None
    return np.asarray(np.linalg.inv(S), dtype=np.float64)


def inverse_sym3(
    s00: float, s01: float, s02: float, s11: float, s12: float, s22: float
) -> tuple[float, float, float, float, float, float] | None:
    """Upper triangle ``(00, 01, 02, 11, 12, 22)`` of ``S⁻¹`` for the symmetric 3×3 ``S`` given by
    its upper triangle, or ``None`` unless ``S`` is finite and positive definite.

    Positive definiteness by Sylvester's criterion (all leading principal minors > 0), the
    inverse as adjugate / determinant (closed form, no numpy calls; for the EKF's fast path).
    """
    c00 = s11 * s22 - s12 * s12
    c01 = s02 * s12 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    minor2 = s00 * s11 - s01 * s01
    det = s00 * c00 + s01 * c01 + s02 * c02
    if not (s00 > 0.0 and minor2 > 0.0 and det > 0.0 and math.isfinite(det)):
        return None
    c11 = s00 * s22 - s02 * s02
    c12 = s01 * s02 - s00 * s12
    return c00 / det, c01 / det, c02 / det, c11 / det, c12 / det, minor2 / det


def gate_test_ratio(innovation: FloatArray, S_inv: FloatArray | None, gate_sigma: float) -> float:
    """``d² / gate²`` (``inf`` when ``S_inv`` is ``None``: a non-PD innovation covariance)."""
    if S_inv is None:
        return math.inf
    d2 = float(innovation @ S_inv @ innovation)
    return d2 / (gate_sigma * gate_sigma) if math.isfinite(d2) else math.inf


def passes_gate(ratio: float) -> bool:
    """True when a test ratio is within the gate (NaN never passes)."""
    return ratio <= 1.0


def diagnostics_record(
    t_s: float,
    source: str,
    z: FloatArray,
    R: FloatArray,
    innovation: FloatArray,
    S: FloatArray,
    ratio: float,
    rejected: bool,
    fused: bool,
) -> UpdateDiagnostics:
    """The one record every update emits (vectors in the measurement's own order)."""
    return UpdateDiagnostics(
        t_s=t_s,
        source=source,
        observation=tuple(z.tolist()),
        observation_variance=tuple(R.diagonal().tolist()),
        innovation=tuple(innovation.tolist()),
        innovation_variance=tuple(S.diagonal().tolist()),
        test_ratio=ratio,
        rejected=rejected,
        fused=fused,
    )


@dataclass(frozen=True, slots=True, eq=False)
class RejectedMeasurement:
    """One rejected absolute measurement: time, N/E observation, innovation, covariance (m, m²)."""

    t_s: float
    z_ne: FloatArray
    innovation_ne: FloatArray
    cov_ne: FloatArray


@dataclass(frozen=True, slots=True, eq=False)
class StreakFit:
    """Offset ``offset_ne`` (m) at the latest measurement and drift ``drift_ne_mps`` of a streak."""

    offset_ne: FloatArray
    drift_ne_mps: FloatArray
    latest: RejectedMeasurement


def fit_streak(items: list[RejectedMeasurement], gate2: float) -> StreakFit | None:
    """Weighted fit of innovations to offset + drift; ``None`` when a residual exceeds the gate."""
    t_ref = items[-1].t_s
    infos = [np.linalg.inv(m.cov_ne) for m in items]
    dts = [m.t_s - t_ref for m in items]
    eye = np.eye(2)
    N = np.zeros((4, 4))
    rhs = np.zeros(4)
    for info, dt, m in zip(infos, dts, items, strict=True):
        A = np.hstack([eye, dt * eye])
        N += A.T @ info @ A
        rhs += A.T @ info @ m.innovation_ne
    sol: FloatArray = np.zeros(4)
    if len(items) >= 2 and max(dts) - min(dts) > 0.0:
        sol[:] = np.linalg.solve(N, rhs)
    else:  # a single time: offset only
        sol[:2] = np.linalg.solve(N[:2, :2], rhs[:2])
    for info, dt, m in zip(infos, dts, items, strict=True):
        r = m.innovation_ne - sol[:2] - dt * sol[2:]
        if not float(r @ info @ r) <= gate2:
            return None
    return StreakFit(sol[:2], sol[2:], items[-1])


class RejectionMonitor:
    """Tracks a streak of rejected, mutually consistent measurements of one source.

    :meth:`add` returns the streak's :class:`StreakFit` when the streak spans at least
    ``reset_after_s`` seconds and holds at least ``min_count`` measurements (default 5, so the
    four-parameter offset + drift fit has at least six redundant equations; a reset is due; the
    caller then calls :meth:`clear`), else ``None``. A fused measurement ends the streak
    (:meth:`clear`); :meth:`trim_until` drops what another source contradicted.
    """

    def __init__(self, reset_after_s: float, gate_sigma: float, min_count: int = 5) -> None:
        if not (reset_after_s > 0.0 and gate_sigma > 0.0 and min_count >= 1):
            raise InputError(
                f"rejection monitor: bad settings reset_after_s={reset_after_s}, "
                f"gate_sigma={gate_sigma}, min_count={min_count}"
            )
        self.reset_after_s = float(reset_after_s)
        self.gate2 = float(gate_sigma) ** 2
        self.min_count = int(min_count)
        self._streak: list[RejectedMeasurement] = []

    @property
    def streak(self) -> tuple[RejectedMeasurement, ...]:
        """The current streak, oldest first."""
        return tuple(self._streak)

    def clear(self) -> None:
        """Forget the streak (after a fused measurement or a reset)."""
        self._streak.clear()

    def trim_until(self, t_s: float) -> None:
        """Drop streak members at or before ``t_s`` (e.g. another source was fused then)."""
        self._streak = [m for m in self._streak if m.t_s > t_s]

    def add(self, item: RejectedMeasurement) -> StreakFit | None:
        """Add a rejected measurement; the streak's fit when a reset is due, else ``None``."""
        candidate = [*self._streak, item]
        fit = fit_streak(candidate, self.gate2)
        while fit is None:  # keep the longest consistent tail (a single item always fits)
            candidate = candidate[1:]
            fit = fit_streak(candidate, self.gate2)
        self._streak = candidate
        span = candidate[-1].t_s - candidate[0].t_s
        if len(candidate) >= self.min_count and span >= self.reset_after_s:
            return fit
        return None
