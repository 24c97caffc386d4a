"""Evaluation metrics: horizontal error statistics, NEES and covariance-ellipse coverage.

All inputs are arrays over time: errors ``(N, 2)`` as (north, east) metres (estimate − truth),
covariances ``(N, 2, 2)`` in m². A 2-D Gaussian's ``p`` ellipse is ``NEES <= chi2_2(p)`` with the
closed form ``chi2_2(p) = -2 ln(1 - p)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

COVERAGE_LEVELS = (0.50, 0.95, 0.99)


def chi2_quantile_2dof(p: float) -> float:
    """Quantile of the chi-square distribution with 2 degrees of freedom."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability {p} outside (0, 1)")
    return -2.0 * math.log1p(-p)


@dataclass(frozen=True, slots=True)
class ErrorStats:
    """Horizontal error magnitude statistics (metres)."""

    mean: float
    median: float
    p95: float
    max: float
    count: int

    def as_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "median": self.median, "p95": self.p95, "max": self.max}


def horizontal_error_stats(errors_ne_m: ArrayLike) -> ErrorStats:
    """Mean / median / 95th percentile / max of ``|error|`` over the rows of an (N, 2) array.

    Raises ``ValueError`` on an empty input (a statistic of nothing is not zero).
    """
    e = np.asarray(errors_ne_m, dtype=float).reshape(-1, 2)
    if e.shape[0] == 0:
        raise ValueError("horizontal_error_stats: no errors to summarise")
    mag = np.hypot(e[:, 0], e[:, 1])
    return ErrorStats(
        mean=float(mag.mean()),
        median=float(np.median(mag)),
        p95=float(np.percentile(mag, 95)),
        max=float(mag.max()),
        count=int(mag.size),
    )


def nees(errors: ArrayLike, covariances: ArrayLike) -> FloatArray:
    """Normalised estimation error squared ``e^T P^-1 e`` per row (any state dimension)."""
    e = np.asarray(errors, dtype=float)
    P = np.asarray(covariances, dtype=float)
    if e.ndim == 1:
        e = e[:, None]
        P = P.reshape(-1, 1, 1)
    sol = np.linalg.solve(P, e[..., None])[..., 0]
    return np.einsum("ni,ni->n", e, sol)


def per_axis_nees(errors: ArrayLike, covariances: ArrayLike) -> FloatArray:
    """Mean of ``e_i^2 / P_ii`` over time for each axis (ideal value 1 per axis)."""
    e = np.asarray(errors, dtype=float)
    P = np.asarray(covariances, dtype=float)
    diag = np.diagonal(P, axis1=1, axis2=2)
    return np.mean(e**2 / diag, axis=0)


def ellipse_coverage(
    errors_ne_m: ArrayLike, covariances_ne: ArrayLike, levels: tuple[float, ...] = COVERAGE_LEVELS
) -> dict[float, float]:
    """Fraction of samples whose truth lies inside their ``p`` covariance ellipse, per level."""
    n2 = nees(np.asarray(errors_ne_m, dtype=float).reshape(-1, 2), covariances_ne)
    if n2.size == 0:
        raise ValueError("ellipse_coverage: no samples")
    return {p: float(np.mean(n2 <= chi2_quantile_2dof(p))) for p in levels}


def error_slope_mps(t_s: ArrayLike, error_m: ArrayLike) -> float:
    """Least-squares slope of the error magnitude against time (m/s); 0 for fewer than 2 samples."""
    t = np.asarray(t_s, dtype=float)
    err = np.asarray(error_m, dtype=float)
    if t.size < 2 or np.ptp(t) == 0.0:
        return 0.0
    return float(np.polyfit(t, err, 1)[0])
