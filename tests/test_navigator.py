"""The Navigator step API on a small seeded synthetic flight (racetrack with turns).

The helper simulates truth (true airspeed along the true yaw plus a constant wind), AHRS yaw =
true yaw + a constant bias + first-order Gauss–Markov noise (σ 2.5°, τ 1 s), measured airspeed =
true / scale + Gauss–Markov noise (σ 0.7 m/s, τ 1 s) — i.e. the error model the filter documents —
and GPS at 5 Hz (1.5 m). A fake localiser returns truth + seeded noise with its declared
covariance, or NoFix during outages / when the truth is outside the prior's search region.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy import stats

from fusion.config import FbnavConfig, override
from fusion.errors import InputError, InvalidSampleError, OutOfOrderError
from fusion.geodesy import LocalTangentPlane
from fusion.kinematics import eas_from_tas
from fusion.localizer import LocalizerPrior
from fusion.navigator import Navigator
from fusion.types import (
    AirDataSample,
    AttitudeSample,
    CameraFrame,
    GpsSample,
    NavMode,
    NoFix,
    NoFixReason,
    VisionFix,
)

LTP = LocalTangentPlane(60.4047, 22.4659, 40.0)
GROUND_M = 40.0
ALT_M = 140.0
IMAGE = np.zeros((4, 4), dtype=np.uint8)


# --------------------------------------------------------------------------------------------------
# Synthetic flight
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Truth:
    t: np.ndarray
    north: np.ndarray
    east: np.ndarray
    yaw: np.ndarray  # unwrapped

    def at(self, t_s: float) -> tuple[float, float, float]:
        k = min(max(int(t_s / 0.05), 0), self.t.size - 2)  # uniform 0.05 s grid
        f = (t_s - float(self.t[k])) / 0.05
        n, e, y = ((1 - f) * float(a[k]) + f * float(a[k + 1]) for a in (self.north, self.east, self.yaw))
        return n, e, (y + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class Flight:
    truth: Truth
    inputs: list  # attitude and air data samples
    gps: list[GpsSample]
    frames: list[CameraFrame]
    wind: tuple[float, float]
    bias_rad: float
    scale: float


def _gauss_markov(rng: np.random.Generator, n: int, dt: float, sigma: float, tau: float) -> np.ndarray:
    phi = math.exp(-dt / tau)
    out = np.empty(n)
    out[0] = sigma * rng.standard_normal()
    w = sigma * math.sqrt(1 - phi * phi) * rng.standard_normal(n)
    for k in range(1, n):
        out[k] = phi * out[k - 1] + w[k]
    return out


def racetrack(
    seed: int,
    duration_s: float,
    *,
    wind: tuple[float, float] = (4.0, -3.0),
    bias_deg: float = 4.0,
    scale: float = 1.05,
    airspeed_mps: float = 20.0,
    frame_hz: float = 1.0,
    gps_offset_rate_mps: float = 0.0,
    gps_offset_from_s: float = math.inf,
) -> Flight:
    """Seeded racetrack (400 m legs, 120 m turns) at 20 Hz attitude, 10 Hz air data, 5 Hz GPS."""
    rng = np.random.default_rng(seed)
    dt, V, leg, radius = 0.05, airspeed_mps, 400.0, 120.0
    t = np.arange(0.0, duration_s, dt)
    t_leg, t_turn = leg / V, math.pi * radius / V
    phase = t % (2 * (t_leg + t_turn))
    turning = ((phase >= t_leg) & (phase < t_leg + t_turn)) | (phase >= 2 * t_leg + t_turn)
    rate = np.where(turning, V / radius, 0.0)
    yaw = 0.3 + np.concatenate([[0.0], np.cumsum(rate[:-1] * dt)])
    vn, ve = V * np.cos(yaw) + wind[0], V * np.sin(yaw) + wind[1]
    north = np.concatenate([[0.0], np.cumsum(0.5 * (vn[1:] + vn[:-1]) * dt)])
    east = np.concatenate([[0.0], np.cumsum(0.5 * (ve[1:] + ve[:-1]) * dt)])
    roll = np.arctan(V * rate / 9.80665)
    bias = math.radians(bias_deg)
    ahrs_yaw = yaw + bias + _gauss_markov(rng, t.size, dt, math.radians(2.5), 1.0)
    tas_meas = V / scale + _gauss_markov(rng, t.size, dt, 0.7, 1.0)
    eas = eas_from_tas(tas_meas, ALT_M)
    inputs: list = []
    for k, tk in enumerate(t):
        y = (ahrs_yaw[k] + math.pi) % (2 * math.pi) - math.pi
        inputs.append(AttitudeSample(float(tk), float(roll[k]), 0.0, float(y)))
        if k % 2 == 0:
            inputs.append(AirDataSample(float(tk), float(eas[k]), ALT_M))
    g = np.arange(0, t.size, 4)
    offset = np.clip(t[g] - gps_offset_from_s, 0.0, None) * gps_offset_rate_mps
    lat, lon, _ = LTP.geodetic_from_ned(
        north[g] + 1.5 * rng.standard_normal(g.size) + offset, east[g] + 1.5 * rng.standard_normal(g.size)
    )
    gps = [
        GpsSample(
            float(t[k]),
            float(la),
            float(lo),
            ALT_M,
            fix_type=3,
            h_acc_m=1.5,
            vel_n_mps=float(vn[k] + 0.3 * rng.standard_normal() + (o > 0) * gps_offset_rate_mps),
            vel_e_mps=float(ve[k] + 0.3 * rng.standard_normal()),
        )
        for k, la, lo, o in zip(g, lat, lon, offset, strict=True)
    ]
    step = max(1, round(1.0 / (frame_hz * dt)))
    frames = [CameraFrame(float(t[k]), IMAGE, frame_index=i) for i, k in enumerate(range(0, t.size, step))]
    return Flight(Truth(t, north, east, yaw), inputs, gps, frames, wind, bias, scale)


@dataclass
class FakeLocalizer:
    """Truth + seeded noise with the declared covariance; NoFix in outages or off the search region."""

    truth: Truth
    seed: int = 0
    sigma_m: float = 3.0
    yaw_sigma_rad: float | None = None
    outages: tuple[tuple[float, float], ...] = ()
    outliers: dict[int, tuple[float, float]] = field(default_factory=dict)
    footprint_m: float = 60.0
    name: str = "fake"
    priors: list[LocalizerPrior] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        self.priors.append(prior)
        t = frame.t_s
        if any(a <= t < b for a, b in self.outages):
            return NoFix(t, NoFixReason.MAP_GAP)
        n, e, yaw = self.truth.at(t)
        d = np.array([n - prior.north_m, e - prior.east_m])
        reach = 3.0 * math.sqrt(np.linalg.eigvalsh(prior.covariance_ne).max()) + self.footprint_m
        if not prior.relocalise and np.hypot(*d) > reach:
            return NoFix(t, NoFixReason.TOO_FEW_INLIERS)
        off = self.outliers.get(frame.frame_index, (0.0, 0.0))
        noise = self.sigma_m * self.rng.standard_normal(2)
        pos = (n + noise[0] + off[0], e + noise[1] + off[1])
        if self.yaw_sigma_rad is None:
            return VisionFix(t, *pos, np.eye(2) * self.sigma_m**2)
        cov = np.diag([self.sigma_m**2, self.sigma_m**2, self.yaw_sigma_rad**2])
        return VisionFix(t, *pos, cov, yaw_rad=yaw + self.yaw_sigma_rad * self.rng.standard_normal())


@dataclass
class Run:
    t: np.ndarray
    err: np.ndarray  # (N, 2) estimate - truth
    cov: np.ndarray  # (N, 2, 2)
    x: np.ndarray  # (N, 6)
    P: np.ndarray  # (N, 6, 6)


def fly(
    nav: Navigator,
    flight: Flight,
    *,
    gps_until_s: float = math.inf,
    latency_s: float = 0.0,
    frames: bool = True,
) -> Run:
    """Feed the flight in arrival order (frames ``latency_s`` after capture); record per attitude."""
    events = [(s.t_s, 0, i, s) for i, s in enumerate(flight.inputs)]
    events += [(s.t_s, 1, i, s) for i, s in enumerate(flight.gps) if s.t_s < gps_until_s]
    if frames:
        events += [(f.t_s + latency_s, 2, i, f) for i, f in enumerate(flight.frames)]
    events.sort(key=lambda ev: ev[:3])
    rows = []
    for _, kind, _, sample in events:
        nav.push(sample)
        if kind == 0 and isinstance(sample, AttitudeSample) and nav.initialised:
            st = nav.filter_state
            n, e, _ = flight.truth.at(st.t_s)
            rows.append((st.t_s, st.x[0] - n, st.x[1] - e, st.x, st.covariance))
    return Run(
        t=np.array([r[0] for r in rows]),
        err=np.array([(r[1], r[2]) for r in rows]),
        cov=np.array([r[4][:2, :2] for r in rows]),
        x=np.array([r[3] for r in rows]),
        P=np.array([r[4] for r in rows]),
    )


MATCHED = {"filter.input_correlation_s": 1.0, "filter.vision_fix_correlation_s": 0.0,
           "sensors.turbulence_intensity": 0.0}
"""The filter settings that match this module's simulated sensors: AHRS yaw noise a Gauss–Markov
process of τ = 1 s (``racetrack``), independent fake fixes (``FakeLocalizer``) and a constant
wind (no gusts: only the slow wind random walk)."""


def matched(cfg: FbnavConfig | None = None) -> FbnavConfig:
    """``cfg`` (default configuration) with :data:`MATCHED` applied."""
    out = cfg or FbnavConfig()
    for key, value in MATCHED.items():
        out = override(out, key, value)
    return out


def make_nav(loc: FakeLocalizer | None = None, cfg: FbnavConfig | None = None, **kw) -> Navigator:
    """A navigator whose noise model matches the simulated sensors (:func:`matched`)."""
    return Navigator(matched(cfg), LTP, loc, GROUND_M, **kw)


def _within_3_sigma(est: float, truth: float, var: float) -> bool:
    return abs(est - truth) <= 3.0 * math.sqrt(var)


# --------------------------------------------------------------------------------------------------
# Estimation
# --------------------------------------------------------------------------------------------------


def test_wind_bias_and_scale_converge_with_gps_while_turning() -> None:
    # GIVEN a racetrack in a constant 5 m/s wind, a 4° AHRS bias and a 5 % airspeed scale error
    flight = racetrack(seed=1, duration_s=200.0)
    # WHEN GPS position and velocity are fused (no vision)
    run = fly(make_nav(), flight, frames=False)
    x, P = run.x[-1], run.P[-1]
    # THEN each estimate is within 3σ of the truth and σ has shrunk to a useful size
    assert _within_3_sigma(x[2], flight.wind[0], P[2, 2]) and _within_3_sigma(x[3], flight.wind[1], P[3, 3])
    assert _within_3_sigma(x[4], flight.bias_rad, P[4, 4])
    assert _within_3_sigma(x[5], flight.scale, P[5, 5])
    assert math.sqrt(P[2, 2]) < 0.3 and math.sqrt(P[4, 4]) < math.radians(1.0)
    assert math.sqrt(P[5, 5]) < 0.02


def test_heading_bias_and_wind_converge_from_vision_fixes_with_yaw_without_gps() -> None:
    # GIVEN an explicit start at the truth (±5 m), no GPS, and vision fixes with yaw at 2 Hz
    flight = racetrack(seed=2, duration_s=150.0, frame_hz=2.0)
    loc = FakeLocalizer(flight.truth, seed=2, sigma_m=3.0, yaw_sigma_rad=math.radians(1.5))
    nav = make_nav(loc)
    nav.push(flight.inputs[0])
    nav.push(flight.inputs[1])
    nav.initialise(0.0, 0.0, 5.0, t_s=0.0)
    # WHEN the flight is flown on vision alone
    run = fly(nav, flight, gps_until_s=-1.0)
    x, P = run.x[-1], run.P[-1]
    # THEN bias and wind are estimated within 3σ, with small σ
    assert _within_3_sigma(x[4], flight.bias_rad, P[4, 4]) and math.sqrt(P[4, 4]) < math.radians(1.0)
    assert _within_3_sigma(x[2], flight.wind[0], P[2, 2]) and _within_3_sigma(x[3], flight.wind[1], P[3, 3])
    assert math.sqrt(P[2, 2]) < 0.5
    # and the search prior carried the bias-corrected yaw and the height above ground
    last = loc.priors[-1]
    _, _, yaw_true = flight.truth.at(last.t_s)
    assert abs((last.yaw_rad - yaw_true + math.pi) % (2 * math.pi) - math.pi) < math.radians(10)
    assert last.height_agl_m == pytest.approx(ALT_M - GROUND_M)


def test_position_nees_over_a_seeded_gps_denied_run_is_inside_the_95_percent_band() -> None:
    """NEES at checkpoints 15 s apart (the fix-to-fix correlation decays within a few seconds, so
    the checkpoints are treated as independent): their sum is chi-square with 2K dof."""
    flight = racetrack(seed=3, duration_s=330.0)
    loc = FakeLocalizer(flight.truth, seed=3, sigma_m=3.0)
    run = fly(make_nav(loc), flight, gps_until_s=30.0)
    checkpoints = np.searchsorted(run.t, np.arange(45.0, 330.0, 15.0))
    e, C = run.err[checkpoints], run.cov[checkpoints]
    nees = np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])
    lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * len(nees))
    assert lo <= nees.sum() <= hi, f"NEES sum {nees.sum():.1f} outside [{lo:.1f}, {hi:.1f}]"
    assert np.hypot(*run.err[run.t > 40].T).max() < 15.0


def test_fusing_at_capture_time_beats_fusing_on_arrival_with_0_3_s_latency() -> None:
    """At 20 m/s a 0.3 s latency puts an arrival-time fix ~6 m behind the aircraft; fused at
    capture time it is unbiased. Margin: capture-time mean error must be below 60 % of the
    arrival-time one (measured 1.5 m vs 5.9 m; the 1σ per-fix noise is 3 m, averaged by the filter)."""
    flight = racetrack(seed=4, duration_s=120.0, frame_hz=5.0)
    means = {}
    for at_capture in (True, False):
        loc = FakeLocalizer(flight.truth, seed=4, sigma_m=3.0)
        nav = make_nav(loc, fuse_at_capture_time=at_capture)
        run = fly(nav, flight, gps_until_s=20.0, latency_s=0.3)
        means[at_capture] = float(np.hypot(*run.err[run.t > 30.0].T).mean())
    assert means[True] < 0.6 * means[False], means


# --------------------------------------------------------------------------------------------------
# Modes, gating and resets
# --------------------------------------------------------------------------------------------------


def test_mode_sequence_gps_vision_dead_reckoning_lost_relocalised() -> None:
    cfg = override(FbnavConfig(), "filter.lost_eph_m", 25.0)
    flight = racetrack(seed=5, duration_s=240.0)
    loc = FakeLocalizer(flight.truth, seed=5, outages=((60.0, 200.0),))
    nav = make_nav(loc, cfg)
    modes: dict[float, tuple[NavMode, float]] = {}
    events = sorted(
        [(s.t_s, 0, i, s) for i, s in enumerate(flight.inputs)]
        + [(s.t_s, 1, i, s) for i, s in enumerate(flight.gps) if s.t_s < 30.0]  # GPS lost at 30 s
        + [(f.t_s, 2, i, f) for i, f in enumerate(flight.frames)],
        key=lambda ev: ev[:3],
    )
    for _, kind, _, sample in events:
        nav.push(sample)
        on_half_second = abs(sample.t_s * 2 - round(sample.t_s * 2)) < 1e-9
        if kind == 0 and isinstance(sample, AttitudeSample) and on_half_second and nav.initialised:
            sol = nav.solution
            modes[round(sol.t_s, 2)] = (sol.mode, sol.eph_m)
    # GIVEN valid GPS, THEN mode GPS
    assert modes[29.5][0] is NavMode.GPS
    # WHEN GPS is lost while vision fixes fuse, THEN VISION
    assert modes[31.5][0] is NavMode.VISION and modes[59.5][0] is NavMode.VISION
    # WHEN fixes stop (last fix at 59 s), THEN VISION for dead_reckoning_after_s (3 s), then DR
    assert modes[61.5][0] is NavMode.VISION and modes[62.5][0] is NavMode.DEAD_RECKONING
    # WHEN the covariance grows past lost_eph_m, THEN LOST (exactly when eph crosses it)
    lost = [t for t, (m, _) in modes.items() if m is NavMode.LOST]
    assert lost and 62.5 < lost[0] < 200.0
    assert all((m is NavMode.LOST) == (eph > 25.0) for t, (m, eph) in modes.items() if 62.5 < t < 200)
    # WHEN fixes return, THEN the first prior asks for relocalisation and the mode is VISION again
    back = [p for p in loc.priors if p.t_s >= 200.0]
    assert back[0].relocalise
    assert modes[202.0][0] is NavMode.VISION and modes[202.0][1] < 10.0
    assert all(not p.relocalise for p in loc.priors if 40.0 < p.t_s < 60.0)


def test_injected_50_m_outlier_is_rejected_and_logged() -> None:
    flight = racetrack(seed=6, duration_s=70.0)
    bad_index = 50  # frame at t = 50 s, GPS-free by then
    loc = FakeLocalizer(flight.truth, seed=6, outliers={bad_index: (50.0, 0.0)})
    nav = make_nav(loc)
    run = fly(nav, flight, gps_until_s=30.0)
    records = [d for d in nav.diagnostics() if d.source == "vision"]
    bad = [d for d in records if d.t_s == flight.frames[bad_index].t_s]
    assert len(bad) == 1 and bad[0].rejected and not bad[0].fused and bad[0].test_ratio > 1.0
    assert bad[0].innovation[0] > 40.0
    good = [d for d in records if d.t_s != bad[0].t_s]
    assert sum(d.fused for d in good) >= len(good) - 1  # the honest fixes fuse
    after = (run.t > 50.0) & (run.t < 55.0)
    assert np.hypot(*run.err[after].T).max() < 10.0  # the state did not jump


def test_reset_after_sustained_consistent_rejection() -> None:
    # GIVEN a filter initialised 80 m off with an overconfident 2 m (and 0.5 m/s wind) sigma
    flight = racetrack(seed=7, duration_s=40.0, frame_hz=2.0)
    loc = FakeLocalizer(flight.truth, seed=7, footprint_m=500.0)
    nav = make_nav(loc, override(FbnavConfig(), "filter.initial_wind_sigma_mps", 0.5))
    nav.push(flight.inputs[0])
    nav.push(flight.inputs[1])
    nav.initialise(80.0, 0.0, 2.0, t_s=0.0)
    # WHEN consistent vision fixes keep being rejected
    run = fly(nav, flight, gps_until_s=-1.0)
    recs = nav.diagnostics()
    resets = [d for d in recs if d.source == "vision_reset"]
    first_rejected = min(d.t_s for d in recs if d.source == "vision" and d.rejected)
    # THEN exactly one reset, once reset_after_rejected_s (5 s) of rejections have passed
    assert len(resets) == 1
    assert 5.0 <= resets[0].t_s - first_rejected <= 6.0
    # and the position follows the fixes afterwards
    assert np.hypot(*run.err[run.t > resets[0].t_s + 2.0].T).max() < 12.0
    assert np.hypot(*run.err[run.t < resets[0].t_s].T).min() > 50.0  # it was off until then


def test_inconsistent_rejected_fixes_do_not_reset() -> None:
    flight = racetrack(seed=8, duration_s=40.0, frame_hz=2.0)
    wild = {i: (150.0 * (-1) ** i, 120.0 * (-1) ** (i // 2)) for i in range(20, 80)}
    loc = FakeLocalizer(flight.truth, seed=8, outliers=wild, footprint_m=1000.0)
    nav = make_nav(loc)
    fly(nav, flight, gps_until_s=10.0)
    recs = nav.diagnostics()
    assert not any(d.source.endswith("_reset") for d in recs)
    assert sum(d.rejected for d in recs if d.source == "vision") >= 55


def test_shadow_ignores_gps_and_exposes_a_slowly_spoofed_gps() -> None:
    # GIVEN GPS spoofed to drift away at 1 m/s from 40 s on (position and velocity consistent),
    # with vision fixes all along
    flight = racetrack(seed=9, duration_s=100.0, gps_offset_rate_mps=1.0, gps_offset_from_s=40.0)
    loc = FakeLocalizer(flight.truth, seed=9, footprint_m=500.0)
    nav = make_nav(loc, shadow=True)
    fly(nav, flight)
    main, shadow = nav.solution, nav.shadow_solution
    n, e, _ = flight.truth.at(main.t_s)
    # THEN the main estimate is dragged by GPS while the GPS-free shadow stays on the truth
    assert main.mode is NavMode.GPS and shadow.mode is NavMode.VISION
    assert math.hypot(main.north_m - n, main.east_m - e) > 30.0
    assert math.hypot(shadow.north_m - n, shadow.east_m - e) < 10.0
    assert shadow.last_update is not None and shadow.last_update.source.startswith("vision")


# --------------------------------------------------------------------------------------------------
# Input handling, determinism, delayed fixes
# --------------------------------------------------------------------------------------------------


def _started_nav(flight: Flight, loc: FakeLocalizer | None = None) -> Navigator:
    nav = make_nav(loc)
    for s in flight.inputs[:40]:
        nav.push(s)
    nav.push(flight.gps[4])  # t = 1.0 s
    for s in flight.inputs[40:80]:
        nav.push(s)
    return nav


def test_out_of_order_samples_are_refused_and_leave_the_state_untouched() -> None:
    flight = racetrack(seed=10, duration_s=10.0)
    nav = _started_nav(flight)
    before = nav.filter_state
    sol = nav.solution
    stale = [
        AttitudeSample(1.5, 0.0, 0.0, 0.0),  # older than the newest attitude (~1.95 s)
        AirDataSample(1.5, 20.0, ALT_M),
        GpsSample(0.5, 60.4047, 22.4659, ALT_M, fix_type=3, h_acc_m=1.0),  # older than GPS at 1 s
    ]
    for s in stale:
        with pytest.raises(OutOfOrderError, match="older than the newest"):
            nav.push(s)
    t0 = nav.filter_state.t_s
    for k in range(1, 200):  # 10 s more input, so 0.5 s is out of the 3 s history
        nav.push(AttitudeSample(t0 + 0.05 * k, 0.0, 0.0, 0.3))
    before = nav.filter_state
    with pytest.raises(OutOfOrderError, match="older than the state history"):
        nav.push(CameraFrame(0.5, IMAGE))
    after = nav.filter_state
    assert np.array_equal(before.x, after.x) and np.array_equal(before.covariance, after.covariance)
    assert sol is not None


def test_a_frame_repeating_the_previous_capture_time_is_refused_and_changes_nothing() -> None:
    # GIVEN a navigator with the default config (correlated fixes: an interval must be > 0) that
    # fused a fix with yaw at t
    flight = racetrack(seed=10, duration_s=10.0)
    loc = FakeLocalizer(flight.truth, sigma_m=2.0, yaw_sigma_rad=0.02)
    nav = Navigator(FbnavConfig(), LTP, loc, GROUND_M)
    for s in flight.inputs[:60]:
        nav.push(s)
    nav.push(flight.gps[4])
    t = nav.filter_state.t_s
    nav.push(CameraFrame(t, IMAGE, 1))
    assert any(d.source == "vision" and d.fused for d in nav.diagnostics())  # (drains them)
    before = nav.filter_state
    # WHEN the same capture time comes again THEN a clear one-line error, and nothing changed
    with pytest.raises(OutOfOrderError, match="repeats the previous frame's capture time"):
        nav.push(CameraFrame(t, IMAGE, 2))
    after = nav.filter_state
    assert np.array_equal(before.x, after.x) and np.array_equal(before.covariance, after.covariance)
    assert nav.diagnostics() == ()


def test_nan_and_inf_samples_are_refused_by_the_types_and_unknown_samples_by_the_navigator() -> None:
    flight = racetrack(seed=11, duration_s=5.0)
    nav = _started_nav(flight)
    before = nav.filter_state
    with pytest.raises(InvalidSampleError, match="yaw_rad is nan"):
        nav.push(AttitudeSample(3.0, 0.0, 0.0, math.nan))
    with pytest.raises(InvalidSampleError, match="alt_amsl_m is inf"):
        nav.push(AirDataSample(3.0, 20.0, math.inf))
    with pytest.raises(InputError, match="unsupported sample type"):
        nav.push("not a sample")  # type: ignore[arg-type]
    after = nav.filter_state
    assert np.array_equal(before.x, after.x) and np.array_equal(before.covariance, after.covariance)


def test_same_samples_give_the_same_solutions() -> None:
    flight = racetrack(seed=12, duration_s=40.0)
    runs = [
        fly(make_nav(FakeLocalizer(flight.truth, seed=1)), flight, gps_until_s=20, latency_s=0.2)
        for _ in range(2)
    ]
    assert np.array_equal(runs[0].x, runs[1].x) and np.array_equal(runs[0].P, runs[1].P)


def test_a_late_fix_inserted_at_capture_time_equals_fusing_it_on_time() -> None:
    flight = racetrack(seed=13, duration_s=30.0)
    locs = [FakeLocalizer(flight.truth, seed=2), FakeLocalizer(flight.truth, seed=2)]
    late = fly(make_nav(locs[0]), flight, gps_until_s=10, latency_s=0.45)
    on_time = fly(make_nav(locs[1]), flight, gps_until_s=10, latency_s=0.0)
    np.testing.assert_allclose(late.x[-1], on_time.x[-1], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(late.P[-1], on_time.P[-1], rtol=1e-9, atol=1e-12)
    # the late frames got the same search prior: the prediction at their capture time
    for a, b in zip(*(loc.priors for loc in locs), strict=True):
        assert a.t_s == b.t_s and (a.north_m, a.east_m) == pytest.approx((b.north_m, b.east_m))
        np.testing.assert_allclose(a.covariance_ne, b.covariance_ne, rtol=1e-9)


def test_no_solution_before_initialisation_and_gps_quality_rules() -> None:
    nav = make_nav()
    assert nav.step(AttitudeSample(0.0, 0.0, 0.0, 0.0)) is None
    # a GPS sample before any air data cannot initialise (no inputs yet)
    assert nav.step(GpsSample(0.0, 60.4047, 22.4659, ALT_M, fix_type=3, h_acc_m=1.0)) is None
    nav.push(AirDataSample(0.1, 20.0, ALT_M))
    # 2-D fix and poor accuracy are treated as no GPS
    assert nav.step(GpsSample(0.2, 60.4047, 22.4659, ALT_M, fix_type=2, h_acc_m=1.0)) is None
    assert nav.step(GpsSample(0.3, 60.4047, 22.4659, ALT_M, fix_type=3, h_acc_m=25.0)) is None
    sol = nav.step(GpsSample(0.4, 60.4048, 22.4659, ALT_M, fix_type=3, h_acc_m=2.0))
    assert sol is not None and sol.mode is NavMode.GPS
    assert sol.north_m == pytest.approx(11.1, abs=0.2) and sol.eph_m == pytest.approx(2.0)
    assert sol.lat_deg == pytest.approx(60.4048, abs=1e-9)
    # stale GPS: no more GPS for > stale_after_s (1 s) → not GPS any more
    for k in range(1, 30):
        sol = nav.step(AttitudeSample(0.4 + 0.05 * k, 0.0, 0.0, 0.0))
    assert sol.mode is NavMode.DEAD_RECKONING
    assert [d.source for d in nav.diagnostics()] == ["gps_init"]
    assert nav.diagnostics() == ()


def test_constructor_and_prior_refuse_bad_setup_with_clear_errors() -> None:
    with pytest.raises(InputError, match="is not a Localizer"):
        Navigator(FbnavConfig(), LTP, object(), GROUND_M)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="ground elevation"):
        Navigator(FbnavConfig(), LTP, None, math.nan)
    nav = make_nav()
    with pytest.raises(InputError, match="not initialised"):
        nav.search_prior(0.0)
    with pytest.raises(InputError, match="no sample seen yet"):
        nav.initialise(0.0, 0.0, 5.0)
    nav.push(AttitudeSample(0.0, 0.0, 0.0, 0.0))
    with pytest.raises(InputError, match="needs an attitude and an air-data sample"):
        nav.initialise(0.0, 0.0, 5.0)
    assert nav.shadow_solution is None and nav.solution is None


def test_the_module_docstring_example_runs() -> None:
    import doctest

    import fusion.navigator

    result = doctest.testmod(fusion.navigator, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 8 and result.failed == 0


@pytest.mark.parametrize("make", [
    lambda: GpsSample(3.0, math.nan, 22.4659, ALT_M, fix_type=3, h_acc_m=1.0),
    lambda: GpsSample(3.0, 60.4047, 22.4659, ALT_M, fix_type=3, h_acc_m=math.inf),
    lambda: GpsSample(math.inf, 60.4047, 22.4659, ALT_M, fix_type=3, h_acc_m=1.0),
    lambda: CameraFrame(math.nan, IMAGE),
    lambda: AttitudeSample(-math.inf, 0.0, 0.0, 0.0),
])
def test_non_finite_gps_frame_and_time_values_are_refused_before_touching_the_state(make) -> None:
    # GIVEN a running navigator
    nav = _started_nav(racetrack(seed=14, duration_s=5.0))
    before = nav.filter_state
    # WHEN a sample with a NaN/inf value or time is built, THEN it is refused with a clear error
    with pytest.raises(InvalidSampleError, match=r"is (nan|inf|-inf)|not finite"):
        nav.push(make())
    # AND the filter state is exactly as it was
    after = nav.filter_state
    assert np.array_equal(before.x, after.x) and np.array_equal(before.covariance, after.covariance)
