"""The link's pure decisions (fusion.link_logic): GPS health, spoofing, the trust gate's hysteresis."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.config import FbnavConfig, GpsConfig, LinkConfig
from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.link_logic import (
    GateState,
    GpsHealth,
    GpsInnovation,
    LinkSupervisor,
    SendableEstimate,
    SpoofDetector,
    SpoofSettings,
    TrustGate,
    assess_gps,
    consistent_hdop,
    gps_innovation,
    gps_week_time,
    odometry_quality,
    prior_covering_shadow,
    propagate,
    status_text,
)
from fusion.localizer import LocalizerPrior
from fusion.types import GpsSample, NavMode, NavSolution

LTP = LocalTangentPlane(60.45, 22.30, 35.0)
GPS = GpsConfig()
LINK = LinkConfig(gate_m=15.0, no_fix_timeout_s=10.0)


def gps(t_s: float = 10.0, fix: int = 3, h_acc: float | None = 1.5, hdop: float | None = 0.8,
        lat: float = 60.45, lon: float = 22.30) -> GpsSample:
    return GpsSample(t_s, lat, lon, 140.0, fix, h_acc_m=h_acc, hdop=hdop)


def estimate(t_s: float, eph_m: float, t_last_fix_s: float) -> SendableEstimate:
    cov = np.eye(2) * eph_m**2
    return SendableEstimate(t_s, 0.0, 0.0, cov, 20.0, 0.0, 1.0, t_last_fix_s, 0.0)


def solution(t_s: float, north: float, east: float, sigma: float, vel_n: float = 0.0) -> NavSolution:
    lat, lon, _ = LTP.geodetic_from_ned(north, east)
    return NavSolution(t_s, float(lat), float(lon), north, east, np.eye(2) * sigma**2, 0.0, 0.0, 0.0,
                       NavMode.VISION, vel_n_mps=vel_n)


# --------------------------------------------------------------------------------------------------
# GPS health
# --------------------------------------------------------------------------------------------------


def test_gps_with_a_fresh_3d_fix_and_good_accuracy_is_healthy() -> None:
    assert assess_gps(gps(), last_message_s=10.0, t_s=10.5, gps=GPS).healthy


@pytest.mark.parametrize(("sample", "arrival", "now", "reason"), [
    (None, -math.inf, 5.0, "no GPS message"),
    (gps(), 10.0, 11.01, "stale 1.0 s"),
    (gps(fix=2), 10.0, 10.1, "fix type 2"),
    (gps(lat=0.0, lon=0.0), 10.0, 10.1, "fix type 3"),  # MAVLink's "unknown position"
    (gps(h_acc=12.0), 10.0, 10.1, "accuracy 12.0 m"),
    (gps(h_acc=None, hdop=4.0), 10.0, 10.1, "accuracy 12.0 m"),  # HDOP 4 x UERE 3 m
])
def test_gps_loss_reasons(sample: GpsSample | None, arrival: float, now: float, reason: str) -> None:
    """GIVEN a GPS sample that is missing, stale, below 3D, at 0/0 or too inaccurate
    WHEN its health is assessed THEN it is lost, with the reason in words."""
    health = assess_gps(sample, arrival, now, GPS)
    assert not health.healthy and health.reason == reason


def test_gps_exactly_at_the_stale_limit_is_still_healthy() -> None:
    assert assess_gps(gps(), 10.0, 10.0 + GPS.stale_after_s, GPS).healthy


# --------------------------------------------------------------------------------------------------
# The trust gate
# --------------------------------------------------------------------------------------------------


def active_gate(t_s: float = 0.0) -> TrustGate:
    gate = TrustGate(LINK)
    event = gate.update(t_s, True, True, estimate(t_s, 3.2, t_s))
    assert gate.state is GateState.ACTIVE and event is not None
    assert event.text == "fbnav: vision nav active, eph 3.2 m"
    return gate


def test_gate_stays_active_inside_the_hysteresis_band() -> None:
    """GIVEN an active gate WHEN eph sits between the gate (15 m) and 1.5 x gate for 9 s
    THEN the gate stays active."""
    gate = active_gate()
    for k in range(1, 91):
        t = 0.1 * k
        assert gate.update(t, True, True, estimate(t, 20.0, t)) is None
    assert gate.state is GateState.ACTIVE


def test_gate_leaves_after_eph_stays_above_one_and_a_half_gates_for_one_second() -> None:
    """GIVEN an active gate WHEN eph is above 22.5 m THEN it leaves only once that lasted 1 s."""
    gate = active_gate()
    assert gate.update(1.0, True, True, estimate(1.0, 23.0, 1.0)) is None
    assert gate.update(1.95, True, True, estimate(1.95, 23.0, 1.95)) is None
    event = gate.update(2.0, True, True, estimate(2.0, 23.0, 2.0))
    assert gate.state is GateState.OUT and event is not None and event.kind == "stopped"
    assert "eph 23.0 m" in event.text


def test_a_dip_below_the_band_restarts_the_leave_timer() -> None:
    gate = active_gate()
    gate.update(1.0, True, True, estimate(1.0, 23.0, 1.0))
    gate.update(1.6, True, True, estimate(1.6, 21.0, 1.6))  # back inside the band
    assert gate.update(2.5, True, True, estimate(2.5, 23.0, 2.5)) is None
    assert gate.update(3.4, True, True, estimate(3.4, 23.0, 3.4)) is None
    assert gate.state is GateState.ACTIVE
    assert gate.update(3.5, True, True, estimate(3.5, 23.0, 3.5)) is not None


def test_gate_reenters_only_at_or_below_the_gate() -> None:
    """GIVEN a gate that left WHEN eph comes back to 16 m THEN it stays out; at 15 m it enters."""
    gate = active_gate()
    gate.update(1.0, True, True, estimate(1.0, 30.0, 1.0))
    gate.update(2.0, True, True, estimate(2.0, 30.0, 2.0))
    assert gate.state is GateState.OUT
    assert gate.update(3.0, True, True, estimate(3.0, 16.0, 3.0)) is None
    assert gate.state is GateState.OUT
    assert gate.update(4.0, True, True, estimate(4.0, 15.0, 4.0)) is not None
    assert gate.state is GateState.ACTIVE


def test_gate_leaves_when_no_fix_was_accepted_for_the_timeout() -> None:
    """GIVEN an active gate with a small eph WHEN the last fix gets older than 10 s THEN it leaves."""
    gate = active_gate()
    assert gate.update(10.0, True, True, estimate(10.0, 5.0, 0.0)) is None
    event = gate.update(10.1, True, True, estimate(10.1, 5.0, 0.0))
    assert gate.state is GateState.OUT and event is not None and "no fix for 10 s" in event.text
    assert gate.update(11.0, True, True, estimate(11.0, 5.0, 0.0)) is None  # no entry without a fix


def test_gate_leaves_at_once_without_telemetry_and_returns_to_standby_with_gps() -> None:
    gate = active_gate()
    event = gate.update(1.0, True, False, estimate(1.0, 3.0, 1.0))
    assert gate.state is GateState.OUT and event is not None and "no telemetry" in event.text
    gate.update(2.0, True, True, estimate(2.0, 3.0, 2.0))
    event = gate.update(3.0, False, True, estimate(3.0, 3.0, 3.0))
    assert gate.state is GateState.STANDBY and event is not None and event.kind == "standby"
    assert gate.update(4.0, False, True, estimate(4.0, 3.0, 4.0)) is None


def test_gps_loss_with_an_untrusted_estimate_is_announced_once() -> None:
    """GIVEN GPS healthy (standby) WHEN GPS is lost while eph is 40 m THEN "unavailable" is
    announced once and nothing more while it stays so."""
    gate = TrustGate(LINK)
    first = gate.update(0.0, True, True, estimate(0.0, 40.0, 0.0))
    assert first is not None and first.kind == "unavailable" and gate.state is GateState.OUT
    assert all(gate.update(0.1 * k, True, True, estimate(0.1 * k, 40.0, 0.0)) is None
               for k in range(1, 20))


# --------------------------------------------------------------------------------------------------
# Spoofing
# --------------------------------------------------------------------------------------------------

SIGMA_S = 3.5  # per-axis innovation sigma (shadow 3.2 m, GPS 1.5 m)


def innovation(t_s: float, nu: tuple[float, float], sigma: float = SIGMA_S) -> GpsInnovation:
    return GpsInnovation(t_s, np.array(nu), np.eye(2) * sigma**2)


def test_consistent_gps_is_never_flagged() -> None:
    """GIVEN 10 min of innovations drawn from their own covariance (5 Hz, seeded)
    WHEN fed to the detector THEN spoofing is never flagged: a false alarm needs 15 consecutive
    exceedances of a 3.5-sigma gate, each with p = exp(-3.5²/2) = 0.2 % for independent draws."""
    rng = np.random.default_rng(5)
    det = SpoofDetector()
    for k in range(3000):
        status, event = det.update(innovation(0.2 * k, tuple(rng.normal(0.0, SIGMA_S, 2))))
        assert event is None and not status.flagged


def test_walk_off_at_2_mps_is_flagged_when_the_theory_says() -> None:
    """GIVEN GPS walking off at 2 m/s (plus seeded noise) against a shadow with sigma 3.5 m
    WHEN fed at 5 Hz THEN it is flagged after about k sigma / v + sustain = 6.1 + 3 = 9.1 s
    (within ±2 s for the noise), well inside the 15 s target."""
    rng = np.random.default_rng(6)
    det, settings = SpoofDetector(), SpoofSettings()
    flagged_at = None
    for k in range(200):
        t = 0.2 * k
        noise = rng.normal(0.0, 1.0, 2)
        _, event = det.update(innovation(t, (noise[0], 2.0 * t + noise[1])))
        if event is not None:
            assert event.kind == "spoofing" and "spoofing" in event.text
            flagged_at = t
            break
    expected = settings.gate_sigma * SIGMA_S / 2.0 + settings.sustain_s
    assert flagged_at is not None and abs(flagged_at - expected) <= 2.0


def test_a_single_dip_restarts_the_sustain_streak_and_clearing_needs_a_quiet_period() -> None:
    det, s = SpoofDetector(), SpoofSettings()
    far = (0.0, 20.0)  # ratio (20/3.5)^2 / 3.5^2 = 2.7
    for k in range(10):
        det.update(innovation(0.2 * k, far))
    det.update(innovation(2.0, (0.0, 0.0)))  # one consistent fix
    for k in range(11, 25):
        _, event = det.update(innovation(0.2 * k, far))
        assert event is None  # 2.2..4.8 s: under 3 s since the dip
    _, event = det.update(innovation(5.2, far))
    assert event is not None and det.flagged
    for k in range(27, 27 + round(s.clear_s / 0.2)):
        _, event = det.update(innovation(0.2 * k, (0.0, 0.0)))
        assert event is None
    _, event = det.update(innovation(0.2 * (27 + round(s.clear_s / 0.2)), (0.0, 0.0)))
    assert event is not None and event.kind == "spoofing_cleared" and not det.flagged


def test_a_gap_in_the_comparisons_restarts_the_streak() -> None:
    det = SpoofDetector()
    for k in range(10):
        det.update(innovation(0.2 * k, (0.0, 30.0)))
    status, _ = det.update(innovation(4.0, (0.0, 30.0)))  # 2.2 s after the previous one
    assert status.high_for_s == 0.0 and not status.flagged


def test_innovation_moves_the_shadow_back_to_the_gps_time() -> None:
    """GIVEN a shadow at t = 10.1 s, 2 m north, flying north at 20 m/s, and GPS taken at 10.0 s
    at the origin WHEN the innovation is formed THEN it is about zero (not -2 m)."""
    shadow = solution(10.1, 2.0, 0.0, 3.0, vel_n=20.0)
    nu = gps_innovation(gps(t_s=10.0), shadow, LTP, GPS)
    np.testing.assert_allclose(nu.innovation_ne, [0.0, 0.0], atol=0.05)
    np.testing.assert_allclose(nu.covariance, np.eye(2) * (9.0 + 1.5**2))


def test_spoof_settings_reject_nonsense() -> None:
    with pytest.raises(InputError, match="sustain_s"):
        SpoofSettings(sustain_s=0.0)


# --------------------------------------------------------------------------------------------------
# The supervisor
# --------------------------------------------------------------------------------------------------


def test_supervisor_announces_gps_transitions_and_uses_the_shadow_while_spoofed() -> None:
    sup = LinkSupervisor(FbnavConfig())
    main, shadow = estimate(0.0, 2.0, 0.0), estimate(0.0, 4.0, 0.0)
    d = sup.decide(0.0, GpsHealth(0.0, True), False, True, main, shadow)
    assert d.state is GateState.STANDBY and not d.events and not d.sending
    d = sup.decide(1.0, GpsHealth(1.0, False, "fix type 1"), False, True, estimate(1.0, 2.0, 1.0), None)
    assert [e.text for e in d.events] == ["fbnav: GPS lost, fix type 1",
                                          "fbnav: vision nav active, eph 2.0 m"]
    assert d.sending and d.source == "main"
    d = sup.decide(2.0, GpsHealth(2.0, True), False, True, estimate(2.0, 2.0, 2.0), None)
    assert [e.kind for e in d.events] == ["gps_healthy", "standby"]
    d = sup.decide(3.0, GpsHealth(3.0, True), True, True, estimate(3.0, 2.0, 3.0), estimate(3.0, 4.0, 3.0))
    assert d.source == "shadow" and d.gps_lost and d.sending
    assert [e.kind for e in d.events] == ["active"]  # the spoofing event comes from the detector
    assert "eph 4.0 m" in d.events[0].text


# --------------------------------------------------------------------------------------------------
# What is sent
# --------------------------------------------------------------------------------------------------


def test_propagation_moves_along_the_velocity_and_inflates_the_covariance() -> None:
    sol = solution(10.0, 100.0, 50.0, 3.0, vel_n=20.0)
    est = propagate(sol, 10.5, velocity_var_m2ps2=4.0, t_last_fix_s=9.0)
    assert (est.north_m, est.east_m, est.propagated_s) == pytest.approx((110.0, 50.0, 0.5))
    np.testing.assert_allclose(est.covariance_ne, np.eye(2) * (9.0 + 4.0 * 0.25))
    assert est.speed_accuracy_mps == pytest.approx(2.0)
    early = propagate(sol, 9.9, 4.0, 9.0)  # a send time before the solution: no extrapolation
    assert early.north_m == 100.0 and early.eph_m == pytest.approx(3.0)
    floored = propagate(sol, 10.0, 4.0, 9.0, floor_sigma_m=5.0)
    np.testing.assert_allclose(floored.covariance_ne, np.eye(2) * 25.0)


def test_hdop_quality_and_gps_time_conversions() -> None:
    assert consistent_hdop(6.0, 3.0) == pytest.approx(2.0)
    q = [odometry_quality(e, 10.0) for e in (0.0, 5.0, 10.0, 15.0, 40.0)]
    assert q == [100, 67, 33, 1, 1] and q == sorted(q, reverse=True)
    # 2024-01-01T00:00:00Z is Monday of GPS week 2295; GPS runs 18 s ahead of UTC
    assert gps_week_time(1_704_067_200.0) == (2295, 86_418_000)
    with pytest.raises(InputError):
        gps_week_time(0.0)


def test_status_text_fits_a_statustext() -> None:
    text = status_text("vision nav stopped, " + "x" * 80)
    assert text.startswith("fbnav: ") and len(text) == 50


def test_search_prior_widens_to_cover_a_shadow_the_main_filter_disagrees_with() -> None:
    """GIVEN a GPS-tight main prior (sigma 1.5 m) and a GPS-free shadow 20 m east of it (a walk-off)
    WHEN the prior is widened
    THEN the shadow lies within 1 sigma along the disagreement, the other axis is unchanged and
    the centre and attitude are the main prior's; with no disagreement nothing changes."""
    prior = LocalizerPrior(12.0, 100.0, -50.0, np.eye(2) * 1.5**2, 0.1, 0.05, 1.2, 80.0)
    main, shadow = solution(12.0, 100.0, -50.0, 1.5), solution(12.0, 100.0, -30.0, 2.0)
    wide = prior_covering_shadow(prior, main, shadow)
    d = np.array([0.0, 20.0])
    assert float(d @ np.linalg.solve(wide.covariance_ne, d)) <= 1.0  # Mahalanobis distance <= 1
    assert wide.covariance_ne[0, 0] == pytest.approx(1.5**2)
    assert (wide.north_m, wide.east_m, wide.yaw_rad, wide.t_s) == (100.0, -50.0, 1.2, 12.0)
    same = prior_covering_shadow(prior, main, solution(12.0, 100.0, -50.0, 2.0))
    np.testing.assert_allclose(same.covariance_ne, prior.covariance_ne)
    assert prior_covering_shadow(prior, main, None) is prior
