"""The EKF's fast path: closed-form scalar kernels for the 6-state model of :mod:`fusion.ekf_model`.

At 6 states numpy's per-call overhead (about 1–2 µs per small-array call) dominates, so the
filter holds ``x`` as a list of 6 Python floats and ``P`` as a row-major list of 36 (exactly
symmetric; the kernels read only its upper triangle) and these kernels write the algebra out:

- :func:`predict`: ``P' = F P Fᵀ + Q`` for the sparse ``F`` of :func:`~fusion.ekf_model.process_jacobian`
  (only the position rows/columns change besides the diagonal of ``Q``);
- :func:`update_position` (``H = [I₂ 0]``: GPS and 2-D vision fixes) and :func:`update_pose`
  (joint north/east/yaw vision fix): the expanded Joseph form ``P − K B − E Kᵀ`` with
  ``B = H P``, ``E = P Hᵀ − K S``, entry by entry, and the gate test.

They are exact special cases of :meth:`fusion.ekf.Ekf.update_general` (``tests/test_ekf_fast_path.py``
checks agreement to 1e-12 on random inputs). Each kernel is a plain function of the filter
object (:class:`KernelHost`); :class:`fusion.ekf.Ekf` binds them as its methods.

:func:`diagnostics` builds the :class:`~fusion.types.UpdateDiagnostics` record by setting its slots
directly (a third of the cost of the frozen dataclass's ``__init__``, which is most of a fast
update); ``tests/test_ekf_split.py`` checks it equals the constructor's record and that the
record type still has exactly these fields and no ``__post_init__``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol

from fusion.ekf_guards import COLLAPSE_RATIO, MAX_VARIANCE_TUPLE, cap_variances, matrix
from fusion.ekf_model import ProcessInputs, ProcessNoise
from fusion.errors import InputError
from fusion.gating import inverse_sym3
from fusion.rotations import wrap_pi
from fusion.types import UpdateDiagnostics

if TYPE_CHECKING:
    from fusion.models import MeasurementModel, PoseMeasurement


class KernelHost(Protocol):
    """What the kernels read and write on the filter (see :class:`fusion.ekf.Ekf`)."""

    _xl: list[float]
    _pl: list[float]
    noise: ProcessNoise
    gate_sigma: float

    def _store(self, Pn: list[float], xs: list[float], check_pd: bool) -> bool: ...


_NEW = object.__new__
DIAGNOSTICS_FIELDS = ("t_s", "source", "observation", "observation_variance", "innovation",
                      "innovation_variance", "test_ratio", "rejected", "fused")
"""The record's fields in order; :func:`diagnostics` relies on exactly these (tested)."""
(_s_t, _s_src, _s_obs, _s_obsvar, _s_inn, _s_innvar, _s_ratio, _s_rej, _s_fused) = (
    getattr(UpdateDiagnostics, name).__set__ for name in DIAGNOSTICS_FIELDS)


def diagnostics(t_s: float, source: str, observation: tuple[float, ...],
                observation_variance: tuple[float, ...], innovation: tuple[float, ...],
                innovation_variance: tuple[float, ...], test_ratio: float, rejected: bool,
                fused: bool) -> UpdateDiagnostics:
    """``UpdateDiagnostics(...)`` with the same fields, built by setting its slots directly."""
    d = _NEW(UpdateDiagnostics)
    _s_t(d, t_s)
    _s_src(d, source)
    _s_obs(d, observation)
    _s_obsvar(d, observation_variance)
    _s_inn(d, innovation)
    _s_innvar(d, innovation_variance)
    _s_ratio(d, test_ratio)
    _s_rej(d, rejected)
    _s_fused(d, fused)
    return d


def finite_or_inf(ratio: float) -> float:
    """A gate test ratio, ``inf`` when not finite (as :func:`fusion.gating.gate_test_ratio`)."""
    return ratio if math.isfinite(ratio) else math.inf


def gain_row3(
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



def predict(ekf: KernelHost, u: ProcessInputs, dt_s: float) -> None:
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
    x_n, x_e, w_n, w_e, b, s = ekf._xl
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
    noise = ekf.noise
    q_along = noise.airspeed_psd * s_cos * s_cos * dt_s
    q_cross = noise.yaw_psd * a * a * dt_s
    (p00, p01, p02, p03, p04, p05, _, p11, p12, p13, p14, p15,
     _, _, p22, p23, p24, p25, _, _, _, p33, p34, p35,
     _, _, _, _, p44, p45, _, _, _, _, _, p55) = ekf._pl  # fmt: skip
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
    q_wind = (noise.wind_psd + noise.gust_psd_per_wind2 * (w_n * w_n + w_e * w_e)) * dt_s
    n22 = p22 + q_wind
    n33 = p33 + q_wind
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
    hi = MAX_VARIANCE_TUPLE
    if n00 > hi[0] or n11 > hi[1] or n22 > hi[2] or n33 > hi[3] or n44 > hi[4] or n55 > hi[5]:
        pl = cap_variances(matrix(pl)).ravel().tolist()
    ekf._xl = [n_new, e_new, w_n, w_e, b, s]
    ekf._pl = pl



def update_position(ekf: KernelHost, model: MeasurementModel) -> UpdateDiagnostics:
    """:meth:`update_general` for ``H = [I₂ 0]``, written out in scalars.

    ``B = H P`` is rows north/east of ``P`` (so ``Bᵀ`` row ``i`` is ``(p_i0, p_i1)``),
    ``S = P[:2, :2] + R`` with its closed-form 2×2 inverse. R's symmetric part is used.
    """
    z0, z1 = model.z.tolist()
    (r00, r01), (r10, r11) = model.R.tolist()
    r01 = 0.5 * (r01 + r10)
    x0, x1, x2, x3, x4, x5 = ekf._xl
    (p00, p01, p02, p03, p04, p05, _, p11, p12, p13, p14, p15,
     _, _, p22, p23, p24, p25, _, _, _, p33, p34, p35,
     _, _, _, _, p44, p45, _, _, _, _, _, p55) = ekf._pl  # fmt: skip
    y0, y1 = z0 - x0, z1 - x1
    s00, s01, s11 = p00 + r00, p01 + r01, p11 + r11
    det = s00 * s11 - s01 * s01
    t_s, source = model.t_s, model.source
    obs, obs_var, innov, innov_var = (z0, z1), (r00, r11), (y0, y1), (s00, s11)
    if not (s00 > 0.0 and det > 0.0 and math.isfinite(det)):
        return diagnostics(t_s, source, obs, obs_var, innov, innov_var, math.inf, True, False)
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    w0, w1 = i00 * y0 + i01 * y1, i01 * y0 + i11 * y1  # S⁻¹ y
    gate = model.gate_sigma or ekf.gate_sigma  # type: ignore[attr-defined]
    ratio = (y0 * w0 + y1 * w1) / (gate * gate)
    if not ratio <= 1.0:  # NaN never passes
        ratio = finite_or_inf(ratio)
        return diagnostics(t_s, source, obs, obs_var, innov, innov_var, ratio, True, False)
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
    risky = not r_min > COLLAPSE_RATIO * (r_min + p_max)
    fused = ekf._store(Pn, xs, check_pd=risky)
    return diagnostics(t_s, source, obs, obs_var, innov, innov_var, ratio, False, fused)


def update_pose(ekf: KernelHost, model: PoseMeasurement) -> UpdateDiagnostics:
    """:meth:`update_general` for the joint north/east/yaw fix, written out in scalars.

    ``H`` rows are ``e_north, e_east, −e_bias``. With ``D = diag(1, 1, −1)`` the kernel uses
    ``H' = D H`` (rows ``e_north, e_east, e_bias``: ``Bᵀ`` row ``i`` is ``(p_i0, p_i1, p_i4)``),
    ``y' = D y``, ``R' = D R D``; then ``S' = D S D``, ``K' = K D``, so ``K' y' = K y``, the
    Joseph covariance and ``y'ᵀ S'⁻¹ y'`` are unchanged. The yaw residual is wrapped exactly
    as :class:`~fusion.models.PoseMeasurement` does. R's symmetric part is used.
    """
    z0, z1, z2 = model.z.tolist()
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = model.R.tolist()
    x0, x1, x2, x3, x4, x5 = ekf._xl
    (p00, p01, p02, p03, p04, p05, _, p11, p12, p13, p14, p15,
     _, _, p22, p23, p24, p25, _, _, _, p33, p34, p35,
     _, _, _, _, p44, p45, _, _, _, _, _, p55) = ekf._pl  # fmt: skip
    y0, y1 = z0 - x0, z1 - x1
    y2 = wrap_pi(z2 - wrap_pi(model.ahrs_yaw_rad - x4))
    v2 = -y2  # the yaw innovation of H'
    s = (p00 + r00, p01 + 0.5 * (r01 + r10), p04 - 0.5 * (r02 + r20),
         p11 + r11, p14 - 0.5 * (r12 + r21), p44 + r22)  # fmt: skip
    t_s, source = model.t_s, model.source
    obs, obs_var, innov, innov_var = (z0, z1, z2), (r00, r11, r22), (y0, y1, y2), (s[0], s[3], s[5])
    inv = inverse_sym3(*s)
    if inv is None:
        return diagnostics(t_s, source, obs, obs_var, innov, innov_var, math.inf, True, False)
    i00, i01, i02, i11, i12, i22 = inv
    w0 = i00 * y0 + i01 * y1 + i02 * v2  # S'⁻¹ y'
    w1 = i01 * y0 + i11 * y1 + i12 * v2
    w2 = i02 * y0 + i12 * y1 + i22 * v2
    gate = model.gate_sigma or ekf.gate_sigma
    ratio = (y0 * w0 + y1 * w1 + v2 * w2) / (gate * gate)
    if not ratio <= 1.0:  # NaN never passes
        ratio = finite_or_inf(ratio)
        return diagnostics(t_s, source, obs, obs_var, innov, innov_var, ratio, True, False)
    # K = B'ᵀ S'⁻¹ and E = B'ᵀ − K S', one row per state.
    k00, k01, k02, e00, e01, e02 = gain_row3(p00, p01, p04, inv, s)
    k10, k11, k12, e10, e11, e12 = gain_row3(p01, p11, p14, inv, s)
    k20, k21, k22, e20, e21, e22 = gain_row3(p02, p12, p24, inv, s)
    k30, k31, k32, e30, e31, e32 = gain_row3(p03, p13, p34, inv, s)
    k40, k41, k42, e40, e41, e42 = gain_row3(p04, p14, p44, inv, s)
    k50, k51, k52, e50, e51, e52 = gain_row3(p05, p15, p45, inv, s)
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
    fused = ekf._store(Pn, xs, check_pd=True)
    return diagnostics(t_s, source, obs, obs_var, innov, innov_var, ratio, False, fused)
