"""Factors of the fixed-lag smoother (:mod:`fusion.smoother`) and the input integration they need.

Variables. One gtsam ``Vector`` of 6 per keyframe ``k`` (symbol ``x k``), the EKF's state in the
order of :data:`fusion.ekf.STATE_NAMES`, local NED frame::

    x = (north_m, east_m, wind_n_mps, wind_e_mps, heading_bias_rad, airspeed_scale)
         p (2, m)          w (2, m/s: air-mass velocity)  b (rad: true yaw = AHRS yaw − b)  s (1)

Wind, bias and scale are the slowly varying part: the between factor gives them random-walk noise.
(One stacked variable rather than four per keyframe: iSAM2 runs about ten times faster with a
quarter of the keys, and one ``marginalCovariance`` call gives the full 6×6 joint marginal.)

Process factor (:func:`process_error`) on ``(x_k, x_k+1)``. Over ``[t_k, t_k+1)`` the inputs
(measured TAS, AHRS pitch and yaw, zero-order held between samples as the EKF holds them) are
integrated once into the **measured air displacement** ``A = Σ TAS_j cos θ_j [cos ψ_j, sin ψ_j] Δt_j``
(metres, along the *uncorrected* AHRS yaw). With bias and scale constant over the interval,
``[cos(ψ−b), sin(ψ−b)] = R(−b) [cos ψ, sin ψ]`` for ``R(−b) = [[cos b, sin b], [−sin b, cos b]]``,
so the EKF's Euler steps sum exactly to ``p_k+1 = p_k + s R(−b) A + w T`` (``T = t_k+1 − t_k``).
The 6-vector error and its Jacobians (``R' = dR(−b)/db = [[−sin b, cos b], [−cos b, −sin b]]``)::

    e[0:2] = p_k+1 − p_k − s_k R(−b_k) A − w_k T        e[2:6] = x_k+1[2:6] − x_k[2:6]

    ∂e/∂x_k   = [[−I₂, −T I₂, −s_k R' A, −R(−b_k) A],    ∂e/∂x_k+1 = I₆
                 [ 0,   −I₄                        ]]

Noise: block-diagonal; the position block is the airspeed and yaw input noise of
:class:`fusion.ekf.ProcessNoise` integrated over the interval, ``Σ Δt_j (q_along u uᵀ + q_cross v vᵀ)``
along/across the AHRS yaw (unit scale, uncorrected yaw: it depends on the inputs only, like
:func:`fusion.models.input_velocity_covariance`), floored at ``DR_VARIANCE_FLOOR_M2``; the others are
the random walks ``psd · T`` of wind, bias and scale. Roll and pitch errors are neglected, as in the EKF.

Absolute fixes (:func:`absolute_fix_error`). A vision or GPS fix at ``t`` inside an interval is
attached to its two keyframes by linear interpolation, ``α = (t − t_k) / T``::

    e_ne  = (1 − α) p_k + α p_k+1 − z_ne               ∂/∂p_k = (1−α) I,  ∂/∂p_k+1 = α I
    e_yaw = wrap(ψ_ahrs(t) − b_k − z_yaw)  (if solved) ∂/∂b_k = −1

The interpolation replaces the curved dead-reckoning path inside the interval by its chord (a few
centimetres at keyframe intervals up to 0.5 s) and ignores the input noise between ``t_k`` and
``t``; the caller adds the Brownian-bridge variance ``α(1−α) Q_k`` of that noise to the fix's
covariance (:func:`bridge_covariance`). The yaw residual is wrapped into [−π, π).

GPS ground velocity (:func:`ground_velocity_error`) on ``x_k``: ``e = s R(−b) a + w − z`` with the
measured air velocity ``a = TAS cos θ [cos ψ, sin ψ]`` held at ``t``; ``∂e/∂w = I``,
``∂e/∂b = s R'(−b) a``, ``∂e/∂s = R(−b) a``.

Visual-odometry displacement (:func:`displacement_error`) between two frame times
``t0 < t1``: the camera's displacement ``z`` along the axes of the AHRS yaw at ``t0``
(:class:`fusion.types.FrameMotion`), i.e. the true displacement rotated by ``+b(t0)``. The
process factors model the motion over each keyframe interval with that interval's starting
keyframe's wind, bias and scale, so ``[t0, t1)`` is cut at the keyframe times into pieces
``P_j = [t0, t1) ∩ [t_j, t_j+1)`` (one to three: frames are 0.2 s apart, keyframes ≤ 0.45 s),
each with its measured air displacement ``A_j`` (:meth:`InputLog.increment`) and duration
``T_j``, and predicted with exactly the process model's terms, seen along the AHRS axes at ``t0``
(keyframe ``j0``, the one holding ``t0``; ``R(θ)`` the rotation by ``+θ``)::

    e = Σ_j [ s_j R(b_j0 − b_j) A_j + R(b_j0) w_j T_j ] − z

    ∂e/∂w_j = T_j R(b_j0)           ∂e/∂s_j = R(b_j0 − b_j) A_j
    ∂e/∂b_j = −s_j R'(b_j0 − b_j) A_j   (j ≠ j0)
    ∂e/∂b_j0 = Σ_{j ≠ j0} s_j R'(b_j0 − b_j) A_j + R'(b_j0) Σ_j w_j T_j

With one piece this is the EKF's model (:class:`fusion.models.DisplacementMeasurement`,
``s A + R(b) w T``). It involves no position: it measures the wind, scale and bias over the
interval, and the process factors carry that to the positions. Its noise is the EKF's ``R``
(:func:`fusion.models.displacement_measurement`: the odometer's covariance, the airspeed and
yaw input noise over the interval, the start yaw, the height's scale error) in the robust kernel.

Robust noise (:func:`noise_model`): fix, velocity and displacement factors use
``gtsam.noiseModel.Robust`` with a Huber or Cauchy M-estimator on the whitened residual **norm**
(gtsam reweights by the norm of the whole whitened vector). Its threshold is
``k = sqrt(χ²_m(0.95))`` for an m-dimensional factor (:data:`ROBUST_THRESHOLD`), so 95 % of fixes
that match their declared covariance get full weight.

Every error function is pure numpy, returns ``(e, [H_key, ...])`` in key order and is tested against
finite differences; the ``*_factor`` constructors wrap them in ``gtsam.CustomFactor``.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from fusion.ekf import ProcessInputs, ProcessNoise
from fusion.errors import InputError
from fusion.history import AirEvent, HeldInputs
from fusion.rotations import wrap_pi
from fusion.types import AttitudeSample, FloatArray

ROBUST_KERNELS = ("huber", "cauchy", "none")
ROBUST_THRESHOLD = {1: 1.959964, 2: 2.447747, 3: 2.795483}
"""``sqrt(χ²_m(0.95))`` per factor dimension m: the M-estimator threshold (whitened units)."""

DR_VARIANCE_FLOOR_M2 = 1e-4
"""Variance floor (m², per axis) of the dead-reckoning block, so a very short interval stays regular."""
RANDOM_WALK_FLOOR = (1e-8, 1e-12, 1e-12)
"""Variance floors per interval of the wind ((m/s)²), bias (rad²) and scale random walks."""

_I2 = np.eye(2)
_I2.setflags(write=False)
_I6 = np.eye(6)
_I6.setflags(write=False)
_MINUS_I6 = -np.eye(6)
_MINUS_I6.setflags(write=False)


# --------------------------------------------------------------------------------------------------
# Rotation by the heading bias
# --------------------------------------------------------------------------------------------------


def rot_minus(b_rad: float) -> FloatArray:
    """``R(−b)`` (2×2): rotates an N/E vector along the AHRS yaw onto the bias-corrected yaw."""
    c, s = math.cos(b_rad), math.sin(b_rad)
    return np.array([[c, s], [-s, c]])


def rot_minus_derivative(b_rad: float) -> FloatArray:
    """``dR(−b)/db`` (2×2)."""
    c, s = math.cos(b_rad), math.sin(b_rad)
    return np.array([[-s, c], [-c, -s]])


def rot(theta_rad: float) -> FloatArray:
    """``R(θ)`` (2×2): the rotation of an N/E vector by ``+θ`` (``R(θ) = R(−θ)⁻¹``)."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, -s], [s, c]])


def rot_derivative(theta_rad: float) -> FloatArray:
    """``dR(θ)/dθ`` (2×2)."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[-s, -c], [c, -s]])


# --------------------------------------------------------------------------------------------------
# Input integration (pre-integrated dead reckoning)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class DeadReckoningIncrement:
    """Inputs integrated over ``duration_s`` seconds (see the module docstring).

    ``air_ne_m`` is the measured air displacement ``A`` (2,) along the uncorrected AHRS yaw;
    ``cov_ne_m2`` (2×2, m²) the position variance the airspeed and yaw input noise add over it.
    """

    duration_s: float
    air_ne_m: FloatArray
    cov_ne_m2: FloatArray

    @classmethod
    def zero(cls) -> DeadReckoningIncrement:
        return cls(0.0, np.zeros(2), np.zeros((2, 2)))


def air_velocity_ne(tas_mps: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Measured horizontal air velocity ``a = TAS cos θ [cos ψ, sin ψ]`` (m/s), uncorrected yaw."""
    vh = tas_mps * math.cos(pitch_rad)
    return np.array([vh * math.cos(yaw_rad), vh * math.sin(yaw_rad)])


class InputLog:
    """The recent attitude and air-data samples, held zero-order and integrated into increments.

    Each stream is appended in time order (the caller enforces per-stream order, and passes the
    effective time: a sample older than the newest keyframe is held from the keyframe on).
    :meth:`prune` drops what is older than a time except the sample held at that time.
    """

    def __init__(self, noise: ProcessNoise) -> None:
        self.noise = noise
        self._att_t: list[float] = []
        self._att: list[AttitudeSample] = []
        self._air_t: list[float] = []
        self._air: list[AirEvent] = []

    def add_attitude(self, t_s: float, sample: AttitudeSample) -> None:
        self._insert(self._att_t, self._att, t_s, sample)

    def add_air(self, t_s: float, event: AirEvent) -> None:
        self._insert(self._air_t, self._air, t_s, event)

    @staticmethod
    def _insert(times: list[float], items: list, t_s: float, item: object) -> None:
        if times and t_s < times[-1]:
            raise InputError(f"input log: sample at t={t_s} s is older than the newest ({times[-1]} s)")
        times.append(t_s)
        items.append(item)

    def held_at(self, t_s: float) -> HeldInputs:
        """The attitude and air data held at ``t_s`` (latest sample at or before it)."""
        i = bisect.bisect_right(self._att_t, t_s) - 1
        j = bisect.bisect_right(self._air_t, t_s) - 1
        att = self._att[i] if i >= 0 else None
        air = self._air[j] if j >= 0 else None
        if att is None or air is None:
            return HeldInputs(att, air, None)
        return HeldInputs(att, air, ProcessInputs(air.tas_mps, att.pitch_rad, att.yaw_rad))

    def attitude_at(self, t_s: float) -> AttitudeSample | None:
        i = bisect.bisect_right(self._att_t, t_s) - 1
        return self._att[i] if i >= 0 else None

    def increment(self, t0_s: float, t1_s: float) -> DeadReckoningIncrement:
        """Integrate the held inputs over ``[t0_s, t1_s)`` (no motion while no inputs are held)."""
        if not t1_s >= t0_s:
            raise InputError(f"input log: cannot integrate from {t0_s} s back to {t1_s} s")
        att_t, air_t, att, air = self._att_t, self._air_t, self._att, self._air
        i = bisect.bisect_right(att_t, t0_s) - 1
        j = bisect.bisect_right(air_t, t0_s) - 1
        n_att, n_air = len(att_t), len(air_t)
        a_psd, y_psd = self.noise.airspeed_psd, self.noise.yaw_psd
        an = ae = q_nn = q_ne = q_ee = 0.0
        t = t0_s
        while t < t1_s:
            t_att = att_t[i + 1] if i + 1 < n_att else math.inf
            t_air = air_t[j + 1] if j + 1 < n_air else math.inf
            t_next = min(t_att, t_air, t1_s)
            dt = t_next - t
            if dt > 0.0 and i >= 0 and j >= 0:
                cos_pitch = math.cos(att[i].pitch_rad)
                c, s = math.cos(att[i].yaw_rad), math.sin(att[i].yaw_rad)
                vh = air[j].tas_mps * cos_pitch
                an += vh * c * dt
                ae += vh * s * dt
                q_along = a_psd * cos_pitch * cos_pitch * dt
                q_cross = y_psd * vh * vh * dt
                q_nn += q_along * c * c + q_cross * s * s
                q_ee += q_along * s * s + q_cross * c * c
                q_ne += (q_along - q_cross) * c * s
            if t_att <= t_next:
                i += 1
            if t_air <= t_next:
                j += 1
            t = t_next
        return DeadReckoningIncrement(t1_s - t0_s, np.array([an, ae]), np.array([[q_nn, q_ne], [q_ne, q_ee]]))

    def prune(self, t_keep_s: float) -> None:
        """Forget samples older than ``t_keep_s`` except the one held at ``t_keep_s``."""
        for times, items in ((self._att_t, self._att), (self._air_t, self._air)):
            k = bisect.bisect_right(times, t_keep_s) - 1
            if k > 0:
                del times[:k]
                del items[:k]


def bridge_covariance(alpha: float, increment: DeadReckoningIncrement) -> FloatArray:
    """Variance (2×2, m²) of the true position about the chord at fraction ``alpha`` of an interval."""
    return alpha * (1.0 - alpha) * increment.cov_ne_m2


# --------------------------------------------------------------------------------------------------
# State estimates between and after keyframes
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class KeyframeEstimate:
    """A state estimate at ``t_s``: ``x`` in the EKF's order (:data:`fusion.ekf.STATE_NAMES`) and its
    6×6 covariance ``covariance`` (both made read-only). ``index`` is the keyframe's, or -1 for a
    state interpolated or extrapolated from keyframes."""

    index: int
    t_s: float
    x: FloatArray
    covariance: FloatArray

    def __post_init__(self) -> None:
        self.x.setflags(write=False)
        self.covariance.setflags(write=False)

    @property
    def wind_ne_mps(self) -> FloatArray:
        return self.x[2:4]

    @property
    def heading_bias_rad(self) -> float:
        return float(self.x[4])

    @property
    def airspeed_scale(self) -> float:
        return float(self.x[5])


def extrapolate(est: KeyframeEstimate, inc: DeadReckoningIncrement) -> KeyframeEstimate:
    """Dead-reckon ``est`` over ``inc``: ``x' = f(x)``, ``P' = F P Fᵀ + Q`` (``F = −∂e/∂x0``)."""
    e, (H0, _) = process_error(est.x, est.x, inc)  # e = x − f(x), H0 = −F
    C = H0 @ est.covariance @ H0.T
    C[:2, :2] += inc.cov_ne_m2
    return KeyframeEstimate(-1, est.t_s + inc.duration_s, est.x - e, 0.5 * (C + C.T))


def interpolate(
    est0: KeyframeEstimate, est1: KeyframeEstimate, t_s: float, inc: DeadReckoningIncrement
) -> KeyframeEstimate:
    """The state at ``t_s`` between two keyframes (``inc`` is the interval's increment).

    ``x = (1−α) x0 + α x1``; covariance ``(1−α) P0 + α P1`` (exceeds the covariance of the
    interpolation by ``α(1−α) Cov(x1 − x0)``, whatever the keyframes' correlation) plus the bridge
    variance of the input noise on the position block.
    """
    a = (t_s - est0.t_s) / (est1.t_s - est0.t_s)
    C = (1.0 - a) * est0.covariance + a * est1.covariance
    C[:2, :2] += bridge_covariance(a, inc)
    return KeyframeEstimate(-1, t_s, (1.0 - a) * est0.x + a * est1.x, C)


# --------------------------------------------------------------------------------------------------
# Error functions (pure numpy; return the error and the Jacobians in key order)
# --------------------------------------------------------------------------------------------------


def process_error(
    x0: FloatArray, x1: FloatArray, inc: DeadReckoningIncrement
) -> tuple[FloatArray, list[FloatArray]]:
    """Process residual of one keyframe interval (6,) and ``[∂e/∂x0, ∂e/∂x1]`` (6×6 each)."""
    a_n, a_e = float(inc.air_ne_m[0]), float(inc.air_ne_m[1])
    T, b, s = inc.duration_s, float(x0[4]), float(x0[5])
    c, sn = math.cos(b), math.sin(b)
    ra_n, ra_e = c * a_n + sn * a_e, -sn * a_n + c * a_e  # R(−b) A
    e = x1 - x0
    e[0] -= s * ra_n + x0[2] * T
    e[1] -= s * ra_e + x0[3] * T
    H0 = _MINUS_I6.copy()
    H0[0, 2] = H0[1, 3] = -T
    H0[0, 4], H0[1, 4] = -s * (-sn * a_n + c * a_e), -s * (-c * a_n - sn * a_e)  # −s R'(−b) A
    H0[0, 5], H0[1, 5] = -ra_n, -ra_e
    return e, [H0, _I6]


def absolute_fix_error(
    x0: FloatArray, x1: FloatArray | None, alpha: float, z: FloatArray, ahrs_yaw_rad: float | None
) -> tuple[FloatArray, list[FloatArray]]:
    """Interpolated position (and yaw) residual ``h − z``; Jacobians for ``x0[, x1]`` (m×6).

    ``x1`` is ``None`` for a fix exactly at keyframe ``x0`` (``alpha`` = 0). ``z`` is
    ``(north_m, east_m)`` or ``(north_m, east_m, yaw_rad)``; with yaw, ``ahrs_yaw_rad`` (the
    uncorrected AHRS yaw at the fix time) is required.
    """
    m = z.shape[0]
    w0 = 1.0 if x1 is None else 1.0 - alpha
    e = np.empty(m)
    e[:2] = w0 * x0[:2] - z[:2]
    if x1 is not None:
        e[:2] += alpha * x1[:2]
    H0 = np.zeros((m, 6))
    H0[0, 0] = H0[1, 1] = w0
    if m == 3:
        if ahrs_yaw_rad is None:
            raise InputError("fix factor: a yaw observation needs the AHRS yaw at the fix time")
        e[2] = wrap_pi(ahrs_yaw_rad - float(x0[4]) - z[2])
        H0[2, 4] = -1.0
    if x1 is None:
        return e, [H0]
    H1 = np.zeros((m, 6))
    H1[0, 0] = H1[1, 1] = alpha
    return e, [H0, H1]


def ground_velocity_error(
    x: FloatArray, air_velocity: FloatArray, z: FloatArray
) -> tuple[FloatArray, list[FloatArray]]:
    """``e = s R(−b) a + w − z`` (m/s) and ``[∂e/∂x]`` (2×6)."""
    b, s = float(x[4]), float(x[5])
    Ra = rot_minus(b) @ air_velocity
    e = s * Ra + x[2:4] - z
    H = np.zeros((2, 6))
    H[0, 2] = H[1, 3] = 1.0
    H[:, 4] = s * (rot_minus_derivative(b) @ air_velocity)
    H[:, 5] = Ra
    return e, [H]


@dataclass(frozen=True, slots=True, eq=False)
class DisplacementPiece:
    """The part of a displacement's interval inside one keyframe interval: its measured air
    displacement ``air_ne_m`` (2,, m, along the uncorrected AHRS yaw) and ``duration_s``."""

    air_ne_m: FloatArray
    duration_s: float


def displacement_pieces(
    keyframe_times: Sequence[float], t0_s: float, t1_s: float, inputs: InputLog
) -> tuple[int, list[DisplacementPiece]]:
    """Cut ``[t0_s, t1_s)`` at the keyframe times (module docstring): the position of the
    keyframe holding ``t0_s`` in ``keyframe_times`` (ascending) and one piece per keyframe from
    it on whose interval overlaps (``t0_s`` must not precede the first keyframe)."""
    if not (keyframe_times and keyframe_times[0] <= t0_s < t1_s):
        raise InputError(f"displacement from {t0_s} s to {t1_s} s: outside the keyframes "
                         f"(from {keyframe_times[0] if keyframe_times else math.nan} s)")
    j0 = bisect.bisect_right(keyframe_times, t0_s) - 1
    pieces = []
    n = len(keyframe_times)
    for j in range(j0, n):
        start = max(t0_s, keyframe_times[j])
        if start >= t1_s:
            break
        end = min(t1_s, keyframe_times[j + 1]) if j + 1 < n else t1_s
        inc = inputs.increment(start, end)
        pieces.append(DisplacementPiece(inc.air_ne_m, inc.duration_s))
    return j0, pieces


def displacement_error(
    xs: Sequence[FloatArray], pieces: Sequence[DisplacementPiece], z: FloatArray
) -> tuple[FloatArray, list[FloatArray]]:
    """Displacement residual ``h − z`` (2,) over keyframes ``xs`` (one per piece, the first
    holding ``t0``) and ``[∂e/∂x_j]`` (2×6 each); see the module docstring."""
    if len(xs) != len(pieces) or not pieces:
        raise InputError(f"displacement factor: {len(xs)} keyframes for {len(pieces)} pieces")
    b0 = float(xs[0][4])
    R0, dR0 = rot(b0), rot_derivative(b0)
    e = -np.asarray(z, dtype=float)
    wind_t = np.zeros(2)
    Hs = [np.zeros((2, 6)) for _ in xs]
    for x, piece, H in zip(xs, pieces, Hs, strict=True):
        T, A, s, theta = piece.duration_s, piece.air_ne_m, float(x[5]), b0 - float(x[4])
        RA = rot(theta) @ A
        w = np.asarray(x[2:4], dtype=float)
        e = e + s * RA + T * (R0 @ w)
        wind_t = wind_t + T * w
        H[:, 2:4] = T * R0
        H[:, 5] = RA
        dA = s * (rot_derivative(theta) @ A)  # ∂/∂θ of s R(θ) A; θ = b0 − b_j (cancels for j0)
        Hs[0][:, 4] += dA
        H[:, 4] -= dA
    Hs[0][:, 4] += dR0 @ wind_t
    return e, Hs


# --------------------------------------------------------------------------------------------------
# gtsam wrappers
# --------------------------------------------------------------------------------------------------


def noise_model(cov: FloatArray, kernel: str = "none") -> gtsam.noiseModel.Base:
    """Gaussian noise of covariance ``cov``, wrapped in a Huber/Cauchy M-estimator unless ``none``."""
    if kernel not in ROBUST_KERNELS:
        raise InputError(f"smoother: robust kernel {kernel!r} is not one of {', '.join(ROBUST_KERNELS)}")
    cov = np.asarray(cov, dtype=float)
    if not np.all(np.isfinite(cov)) or np.linalg.eigvalsh(0.5 * (cov + cov.T)).min() <= 0.0:
        raise InputError(f"smoother: noise covariance {cov.tolist()} is not finite positive definite")
    gaussian = gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T))
    if kernel == "none":
        return gaussian
    k = ROBUST_THRESHOLD[cov.shape[0]]
    est = gtsam.noiseModel.mEstimator
    m_estimator = est.Huber.Create(k) if kernel == "huber" else est.Cauchy.Create(k)
    return gtsam.noiseModel.Robust.Create(m_estimator, gaussian)


def _custom(
    noise: gtsam.noiseModel.Base,
    keys: Sequence[int],
    fn: Callable[[gtsam.Values], tuple[FloatArray, list[FloatArray]]],
) -> gtsam.CustomFactor:
    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> FloatArray:
        e, jac = fn(values)
        if H is not None:
            for i, Hi in enumerate(jac):
                H[i] = Hi
        return e

    return gtsam.CustomFactor(noise, list(keys), error)


def process_covariance(inc: DeadReckoningIncrement, noise: ProcessNoise,
                       wind_ne_mps: tuple[float, float] = (0.0, 0.0)) -> FloatArray:
    """6×6 noise of the process factor over ``inc`` (module docstring), floors applied; the wind
    random walk at the interval's starting wind estimate ``wind_ne_mps`` (m/s, NED)."""
    T = inc.duration_s
    Q = np.zeros((6, 6))
    Q[:2, :2] = inc.cov_ne_m2 + DR_VARIANCE_FLOOR_M2 * _I2
    Q[2, 2] = Q[3, 3] = max(noise.wind_psd_at(*wind_ne_mps) * T, RANDOM_WALK_FLOOR[0])
    Q[4, 4] = max(noise.heading_bias_psd * T, RANDOM_WALK_FLOOR[1])
    Q[5, 5] = max(noise.airspeed_scale_psd * T, RANDOM_WALK_FLOOR[2])
    return Q


def process_factor(k0: int, k1: int, inc: DeadReckoningIncrement, noise: ProcessNoise,
                   wind_ne_mps: tuple[float, float] = (0.0, 0.0)) -> gtsam.CustomFactor:
    """Between factor of one keyframe interval (dead reckoning plus random walks; the wind's at
    the starting estimate ``wind_ne_mps``)."""

    def fn(v: gtsam.Values) -> tuple[FloatArray, list[FloatArray]]:
        return process_error(v.atVector(k0), v.atVector(k1), inc)

    return _custom(gtsam.noiseModel.Gaussian.Covariance(process_covariance(inc, noise, wind_ne_mps)),
                   (k0, k1), fn)


def absolute_fix_factor(
    k0: int,
    k1: int | None,
    alpha: float,
    z: FloatArray,
    cov: FloatArray,
    ahrs_yaw_rad: float | None,
    kernel: str,
) -> gtsam.CustomFactor:
    """Vision/GPS fix factor (see :func:`absolute_fix_error`; ``cov`` includes any bridge variance)."""
    z = np.array(z, dtype=float)
    if k1 is None:

        def fn(v: gtsam.Values) -> tuple[FloatArray, list[FloatArray]]:
            return absolute_fix_error(v.atVector(k0), None, 0.0, z, ahrs_yaw_rad)

        return _custom(noise_model(cov, kernel), (k0,), fn)

    def fn2(v: gtsam.Values) -> tuple[FloatArray, list[FloatArray]]:
        return absolute_fix_error(v.atVector(k0), v.atVector(k1), alpha, z, ahrs_yaw_rad)

    return _custom(noise_model(cov, kernel), (k0, k1), fn2)


def ground_velocity_factor(
    key: int, air_velocity: FloatArray, z: FloatArray, cov: FloatArray, kernel: str
) -> gtsam.CustomFactor:
    """GPS ground-velocity factor on the keyframe at or before the sample."""
    a = np.array(air_velocity, dtype=float)
    z = np.array(z, dtype=float)

    def fn(v: gtsam.Values) -> tuple[FloatArray, list[FloatArray]]:
        return ground_velocity_error(v.atVector(key), a, z)

    return _custom(noise_model(cov, kernel), (key,), fn)


def displacement_factor(
    keys: Sequence[int], pieces: Sequence[DisplacementPiece], z: FloatArray, cov: FloatArray,
    kernel: str,
) -> gtsam.CustomFactor:
    """Visual-odometry displacement factor on the keyframes ``keys`` (one per piece, see
    :func:`displacement_error`) with the robust kernel ``kernel``."""
    z = np.array(z, dtype=float)
    pieces = tuple(pieces)
    keys = tuple(keys)

    def fn(v: gtsam.Values) -> tuple[FloatArray, list[FloatArray]]:
        return displacement_error([v.atVector(k) for k in keys], pieces, z)

    return _custom(noise_model(cov, kernel), keys, fn)


def prior_factor(key: int, mean: FloatArray, cov: FloatArray) -> gtsam.PriorFactorVector:
    """Gaussian prior on a vector variable."""
    return gtsam.PriorFactorVector(key, np.asarray(mean, dtype=float), noise_model(cov))
