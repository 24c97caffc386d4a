"""Covariance guards of the navigation EKF and the packed representation of ``P``.

The filter keeps ``P`` as a row-major list of 36 Python floats (see :class:`fusion.ekf.Ekf`);
:func:`matrix` turns such a list into a fresh writable 6×6 array and :data:`MIRROR_UPPER` mirrors
its upper triangle below the diagonal. The guards keep ``P`` symmetric positive definite and finite:
:func:`needs_repair` (Cholesky pivots against a floor), :func:`repair_covariance` (eigenvalue
floor on the correlation matrix, so mixed units do not matter) and :func:`cap_variances`
(per-state ceiling ``MAX_VARIANCE``).
"""

from __future__ import annotations

import operator
import struct

import numpy as np

from fusion.ekf_model import MAX_VARIANCE, MIN_VARIANCE, STATE_DIM
from fusion.errors import InputError
from fusion.types import FloatArray

MAX_VARIANCE_TUPLE = tuple(MAX_VARIANCE.tolist())
FINITE_PROBE = np.diag(1.0 / MAX_VARIANCE).ravel()
"""``P.ravel() @ FINITE_PROBE`` is NaN if any entry of P is not finite (0·inf)."""
CORRELATION_EIG_FLOOR = 1e-9
COLLAPSE_RATIO = 1e-6
"""An update whose smallest possible posterior/prior variance ratio is below this gets the
Cholesky check (rounding can break positive definiteness only then)."""


def is_pd(P: FloatArray) -> bool:
    """True when the Cholesky factorisation of ``P`` succeeds."""
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


def needs_repair(P: FloatArray) -> bool:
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
    return bool((np.square(L.diagonal()) < CORRELATION_EIG_FLOOR * d).any())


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
    C = (V * np.maximum(w, CORRELATION_EIG_FLOOR)) @ V.T
    c = np.sqrt(np.diag(C))
    C = C / np.outer(c, c)
    out = C * np.outer(d, d)
    return 0.5 * (out + out.T)


def cap_variances(P: FloatArray) -> FloatArray:
    """Scale rows/columns whose variance exceeds ``MAX_VARIANCE`` (keeps correlations and PSD)."""
    diag = np.diag(P)
    if np.all(diag <= MAX_VARIANCE):
        return P
    c = np.sqrt(np.minimum(1.0, MAX_VARIANCE / np.maximum(diag, MIN_VARIANCE)))
    return P * np.outer(c, c)


PACK_MATRIX = struct.Struct(f"{STATE_DIM * STATE_DIM}d").pack
MIRROR_UPPER = operator.itemgetter(
    *[min(i, j) * STATE_DIM + max(i, j) for i in range(STATE_DIM) for j in range(STATE_DIM)]
)
"""Row-major 36 values → their upper triangle mirrored below the diagonal (a tuple)."""


def matrix(pl: list[float]) -> FloatArray:
    """A new, writable 6×6 float64 array of 36 row-major floats (packing beats ``np.array``)."""
    return np.frombuffer(bytearray(PACK_MATRIX(*pl))).reshape(STATE_DIM, STATE_DIM)

