"""Pure decision logic of the autopilot link: GPS health, spoofing, the trust gate, announcements.

Nothing here does I/O or reads a clock: every function takes the times it needs (seconds on the
**autopilot's boot-time base**, ``docs/conventions.md``), so the decisions are testable without a
MAVLink peer (``tests/test_link_logic.py``). :mod:`logs.link` drives it and turns the decisions into
MAVLink messages.

GPS health (:func:`assess_gps`): GPS is *lost* when no GPS message arrived for more than
``gps.stale_after_s`` (default 1 s), the fix is below ``gps.min_fix_type`` (3 = 3D, lat/lon 0/0
counts as no fix), or its 1-σ horizontal accuracy (``h_acc``, else HDOP × UERE, as the navigator
weighs it: :func:`fusion.models.gps_horizontal_sigma_m`) is worse than ``gps.max_h_acc_m``.

Spoofing (:class:`SpoofDetector`): every valid GPS fix is compared with the **GPS-free shadow
estimate** (``Navigator(shadow=True)``: vision + dead reckoning only). The innovation
``ν = gps_ne − shadow_ne`` (the shadow moved back to the GPS time with its velocity) has covariance
``S = P_shadow + σ_gps² I``; the test ratio is ``ν' S⁻¹ ν / k²`` with ``k =``
:attr:`SpoofSettings.gate_sigma`, so ratio > 1 means "outside the k-σ gate" (the PX4 EKF2
convention of :class:`fusion.types.UpdateDiagnostics`). A ratio above 1 on every comparison for
``sustain_s`` flags spoofing; GPS is then treated as lost (and the link feeds the autopilot from the
shadow, which GPS never touched) until the ratio stays below 1 for ``clear_s``. A gap of more than
``max_gap_s`` between comparisons restarts either streak. Detection needs a shadow that vision
keeps tight: in pure dead reckoning its covariance grows and a slow walk-off stays inside the gate
(the test is honest about that rather than alarming).

Detection time of a walk-off at speed ``v``: the ratio crosses 1 when ``|ν| ≈ k·σ_S`` with
``σ_S = sqrt(eph_shadow² + σ_gps²)``, i.e. after ``k·σ_S / v`` seconds, plus ``sustain_s``. With the
defaults (k = 3.5, 3 s) and σ_S ≈ 3.5 m a 2 m/s walk-off is flagged after about 9 s; σ_S = 6 m gives
about 13.5 s (the issue's target is 15 s).

Trust gate (:class:`TrustGate`), evaluated on the estimate the link would send (main, or the shadow
while spoofing is flagged), *after* propagating it to the send time:

- it only opens while GPS is lost (or flagged) and the telemetry is fresh;
- **enter** when ``eph_m <= link.gate_m`` and an absolute fix was accepted within
  ``link.no_fix_timeout_s``;
- **leave** when ``eph_m`` stays above ``LEAVE_FACTOR × gate_m`` (1.5×) for ``LEAVE_AFTER_S``
  (1 s), when no absolute fix was accepted for ``link.no_fix_timeout_s``, or when telemetry stops;
- GPS healthy again: back to standby.

"Absolute fix" is a fused vision fix; for the main estimate the last healthy GPS fix counts too,
so the moment GPS is lost the (GPS-tight) estimate may be sent at once and then lives on vision.

Every transition is announced as a :class:`LinkEvent` whose text fits a MAVLink STATUSTEXT
(50 characters, ``"fbnav: "`` prefix), e.g. ``"fbnav: vision nav active, eph 3.2 m"``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

import numpy as np

from fusion.config import FbnavConfig, GpsConfig, LinkConfig, SensorConfig
from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.localizer import LocalizerPrior
from fusion.models import gps_horizontal_sigma_m
from fusion.types import FloatArray, GpsSample, NavSolution, horizontal_sigma_m

STATUSTEXT_MAX_CHARS = 50
"""MAVLink STATUSTEXT.text length (one message, no chunking)."""
TEXT_PREFIX = "fbnav: "
LEAVE_FACTOR = 1.5
"""The gate is left when eph stays above this multiple of ``link.gate_m`` ..."""
LEAVE_AFTER_S = 1.0
"""... for this long (seconds, autopilot time)."""
GPS_EPOCH_UNIX_S = 315_964_800
"""1980-01-06T00:00:00Z, the start of GPS week 0, as Unix seconds."""
GPS_LEAP_SECONDS = 18
"""GPS − UTC in seconds (constant since 2017-01-01; update if a leap second is ever added)."""
SECONDS_PER_WEEK = 604_800


class Severity(enum.IntEnum):
    """MAVLink MAV_SEVERITY values (kept here so the logic needs no pymavlink)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


def status_text(body: str) -> str:
    """``"fbnav: " + body`` cut to the 50 characters a STATUSTEXT carries."""
    return (TEXT_PREFIX + body)[:STATUSTEXT_MAX_CHARS]


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """One announced transition at autopilot time ``t_s``; ``text`` is STATUSTEXT-ready."""

    t_s: float
    kind: str
    text: str
    severity: Severity


# --------------------------------------------------------------------------------------------------
# GPS health
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class GpsHealth:
    """Whether GPS can be trusted at ``t_s``; ``reason`` says why not (empty when healthy)."""

    t_s: float
    healthy: bool
    reason: str = ""


def assess_gps(latest: GpsSample | None, last_message_s: float, t_s: float, gps: GpsConfig) -> GpsHealth:
    """GPS health at ``t_s`` from the newest GPS sample and the time its message arrived.

    ``last_message_s`` is the arrival time (autopilot time) of the newest GPS message of any fix
    type, so a receiver that keeps reporting "no fix" is lost, not stale.
    """
    if latest is None or not math.isfinite(last_message_s):
        return GpsHealth(t_s, False, "no GPS message")
    age = t_s - last_message_s
    if age > gps.stale_after_s:
        return GpsHealth(t_s, False, f"stale {age:.1f} s")
    if latest.fix_type < gps.min_fix_type or not latest.has_3d_fix:
        return GpsHealth(t_s, False, f"fix type {latest.fix_type}")
    sigma = gps_horizontal_sigma_m(latest, gps)
    if sigma > gps.max_h_acc_m:
        return GpsHealth(t_s, False, f"accuracy {sigma:.1f} m")
    return GpsHealth(t_s, True)


# --------------------------------------------------------------------------------------------------
# Spoofing
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SpoofSettings:
    """Thresholds of :class:`SpoofDetector` (module docstring). Times in seconds."""

    gate_sigma: float = 3.5
    sustain_s: float = 3.0
    clear_s: float = 10.0
    max_gap_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("gate_sigma", "sustain_s", "clear_s", "max_gap_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise InputError(f"spoof settings: {name} {value} must be a positive number")


@dataclass(frozen=True, slots=True)
class GpsInnovation:
    """GPS minus shadow at the GPS time: ``innovation_ne`` (m) and its covariance ``S`` (m²)."""

    t_s: float
    innovation_ne: FloatArray
    covariance: FloatArray

    @property
    def test_ratio(self) -> float:
        """``ν' S⁻¹ ν`` (squared Mahalanobis distance, not yet divided by the gate)."""
        nu = self.innovation_ne
        return float(nu @ np.linalg.solve(self.covariance, nu))


def gps_innovation(sample: GpsSample, shadow: NavSolution, ltp: LocalTangentPlane,
                   gps: GpsConfig) -> GpsInnovation:
    """Innovation of a GPS fix against the shadow solution, the shadow moved to the GPS time.

    The shadow solution is at its newest sample time; it is moved back by its own ground velocity
    over ``shadow.t_s − sample.t_s`` (a GPS fix is typically 0.05–0.2 s older than the newest
    attitude sample: 1–4 m at cruise speed, not negligible against a 1.5 m receiver).
    """
    n, e, _ = ltp.ned_from_geodetic(sample.lat_deg, sample.lon_deg)
    dt = shadow.t_s - sample.t_s
    shadow_ne = np.array([shadow.north_m - shadow.vel_n_mps * dt, shadow.east_m - shadow.vel_e_mps * dt])
    nu = np.array([float(n), float(e)]) - shadow_ne
    sigma = gps_horizontal_sigma_m(sample, gps)
    S = np.asarray(shadow.covariance_ne, dtype=float) + sigma * sigma * np.eye(2)
    if not (np.all(np.isfinite(nu)) and np.all(np.isfinite(S))):
        raise InputError(f"GPS sample at t={sample.t_s}: innovation against the shadow not finite")
    return GpsInnovation(sample.t_s, nu, S)


@dataclass(frozen=True, slots=True)
class SpoofStatus:
    """The detector after one comparison: ``test_ratio`` (1 = on the gate), ``flagged``."""

    t_s: float
    test_ratio: float
    flagged: bool
    high_for_s: float
    low_for_s: float


class SpoofDetector:
    """Sustained-test-ratio spoofing flag (module docstring); feed it :class:`GpsInnovation`."""

    def __init__(self, settings: SpoofSettings | None = None) -> None:
        self.settings = settings or SpoofSettings()
        self.flagged = False
        self._last_t = -math.inf
        self._high_since = math.nan
        self._low_since = math.nan
        self.status: SpoofStatus | None = None

    def update(self, innovation: GpsInnovation) -> tuple[SpoofStatus, LinkEvent | None]:
        """One comparison; returns the status and the event of a flag/clear transition, if any."""
        s = self.settings
        t = innovation.t_s
        ratio = innovation.test_ratio / (s.gate_sigma * s.gate_sigma)
        if t - self._last_t > s.max_gap_s:
            self._high_since = self._low_since = math.nan
        self._last_t = t
        if ratio > 1.0:
            self._low_since = math.nan
            if math.isnan(self._high_since):
                self._high_since = t
        else:
            self._high_since = math.nan
            if math.isnan(self._low_since):
                self._low_since = t
        high_for = 0.0 if math.isnan(self._high_since) else t - self._high_since
        low_for = 0.0 if math.isnan(self._low_since) else t - self._low_since
        event = None
        if not self.flagged and high_for >= s.sustain_s:
            self.flagged = True
            event = LinkEvent(t, "spoofing", status_text(f"GPS spoofing suspected, ratio {ratio:.1f}"),
                              Severity.CRITICAL)
        elif self.flagged and low_for >= s.clear_s:
            self.flagged = False
            event = LinkEvent(t, "spoofing_cleared", status_text("GPS agrees with vision again"),
                              Severity.NOTICE)
        self.status = SpoofStatus(t, ratio, self.flagged, high_for, low_for)
        return self.status, event


# --------------------------------------------------------------------------------------------------
# Estimates: propagation to send time and what the autopilot is told about them
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class SendableEstimate:
    """A horizontal estimate propagated to send time ``t_s`` (map NED, metres, m/s).

    ``velocity_var_m2ps2`` is the per-axis ground-velocity variance used for the propagation and
    for the speed accuracy; ``t_last_fix_s`` the newest accepted absolute fix behind it.
    """

    t_s: float
    north_m: float
    east_m: float
    covariance_ne: FloatArray
    vel_n_mps: float
    vel_e_mps: float
    velocity_var_m2ps2: float
    t_last_fix_s: float
    propagated_s: float

    @property
    def eph_m(self) -> float:
        return horizontal_sigma_m(self.covariance_ne)

    @property
    def speed_accuracy_mps(self) -> float:
        return math.sqrt(self.velocity_var_m2ps2)


def ground_velocity_variance(wind_var_m2ps2: float, airspeed_mps: float, sensors: SensorConfig) -> float:
    """Per-axis ground-velocity variance (m²/s²): wind + airspeed noise + heading noise × speed."""
    yaw_sigma = math.radians(sensors.yaw_sigma_deg)
    return float(max(wind_var_m2ps2, 0.0) + sensors.airspeed_sigma_mps**2 + (airspeed_mps * yaw_sigma) ** 2)


def propagate(sol: NavSolution, t_s: float, velocity_var_m2ps2: float, t_last_fix_s: float,
              floor_sigma_m: float = 0.0) -> SendableEstimate:
    """``sol`` moved to ``t_s`` along its ground velocity, covariance inflated by ``σ_v² dt² I``.

    The velocity error over a short horizon (< 1 s) is a bias, so the position error it adds grows
    with ``dt²``; ``dt < 0`` (a send time a little older than the solution) is treated as 0.
    ``floor_sigma_m`` lifts the smallest eigenvalue to ``floor_sigma_m²``: an estimate held by GPS
    is never reported better than the receiver (GPS errors are correlated over tens of seconds,
    and a filter fusing them at 5 Hz as if independent becomes overconfident).
    """
    if not (math.isfinite(t_s) and math.isfinite(velocity_var_m2ps2) and velocity_var_m2ps2 >= 0.0):
        raise InputError(f"propagate: send time {t_s} / velocity variance {velocity_var_m2ps2} invalid")
    dt = max(t_s - sol.t_s, 0.0)
    cov = np.asarray(sol.covariance_ne, dtype=float) + velocity_var_m2ps2 * dt * dt * np.eye(2)
    lift = floor_sigma_m * floor_sigma_m - float(np.linalg.eigvalsh(cov).min())
    if math.isfinite(lift) and lift > 0.0:
        cov = cov + lift * np.eye(2)
    cov.setflags(write=False)
    return SendableEstimate(
        t_s=max(t_s, sol.t_s), north_m=sol.north_m + sol.vel_n_mps * dt,
        east_m=sol.east_m + sol.vel_e_mps * dt, covariance_ne=cov, vel_n_mps=sol.vel_n_mps,
        vel_e_mps=sol.vel_e_mps, velocity_var_m2ps2=velocity_var_m2ps2, t_last_fix_s=t_last_fix_s,
        propagated_s=dt)


def prior_covering_shadow(prior: LocalizerPrior, main: NavSolution | None,
                          shadow: NavSolution | None) -> LocalizerPrior:
    """The localiser's prior (from the main, GPS-fed filter) widened to also cover the GPS-free
    shadow: covariance ``P + d dᵀ`` with ``d`` = shadow − main (m, NED, at their newest time).

    A spoofer walking GPS off drags the main filter and with it the search region; the fixes the
    shadow needs to see the walk-off would then be searched for in the wrong place. Widening along
    the disagreement keeps the truth (which the shadow follows) inside the search region; when the
    two agree (healthy GPS, or GPS lost) ``d`` is small and the prior is nearly unchanged.
    """
    if main is None or shadow is None:
        return prior
    d = np.array([shadow.north_m - main.north_m, shadow.east_m - main.east_m])
    if not np.all(np.isfinite(d)):
        return prior
    cov = np.asarray(prior.covariance_ne, dtype=float) + np.outer(d, d)
    return replace(prior, covariance_ne=cov)


def consistent_hdop(eph_m: float, uere_m: float) -> float:
    """The HDOP that ``eph_m`` implies under the navigator's own rule σ = HDOP × UERE."""
    return max(eph_m / uere_m, 0.01)


def odometry_quality(eph_m: float, gate_m: float) -> int:
    """MAVLink ODOMETRY.quality 1..100: 100 at eph 0, falling linearly to 1 at 1.5 × gate."""
    q = 100.0 * (1.0 - eph_m / (LEAVE_FACTOR * gate_m))
    return int(min(max(round(q), 1), 100))


def gps_week_time(unix_s: float) -> tuple[int, int]:
    """``(week, milliseconds into the week)`` of GPS time for a Unix time (UTC seconds)."""
    if not (math.isfinite(unix_s) and unix_s > GPS_EPOCH_UNIX_S):
        raise InputError(f"GPS week: Unix time {unix_s} is not after the GPS epoch")
    gps_ms = round((unix_s - GPS_EPOCH_UNIX_S + GPS_LEAP_SECONDS) * 1000.0)
    week, ms = divmod(gps_ms, SECONDS_PER_WEEK * 1000)
    return int(week), int(ms)


@dataclass(frozen=True, slots=True)
class GpsTimeReference:
    """The last valid GPS (UTC) time ``unix_s`` seen at autopilot time ``boot_s``.

    Later times are that plus the autopilot's monotonic boot clock (:meth:`unix_at`).
    """

    unix_s: float
    boot_s: float

    def unix_at(self, boot_s: float) -> float:
        return self.unix_s + (boot_s - self.boot_s)


# --------------------------------------------------------------------------------------------------
# The trust gate and the supervisor that combines everything
# --------------------------------------------------------------------------------------------------


class GateState(enum.StrEnum):
    """``STANDBY``: GPS healthy, nothing sent; ``ACTIVE``: sending; ``OUT``: GPS lost, not trusted."""

    STANDBY = "standby"
    ACTIVE = "active"
    OUT = "out"


class TrustGate:
    """The hysteresis gate on the sent estimate's ``eph_m`` (module docstring)."""

    def __init__(self, link: LinkConfig) -> None:
        self.link = link
        self.state = GateState.STANDBY
        self._above_since = math.nan

    def update(self, t_s: float, gps_lost: bool, telemetry_fresh: bool,
               estimate: SendableEstimate | None, stale_reason: str = "no telemetry") -> LinkEvent | None:
        """Advance to ``t_s``; the transition event, if the state changed (``stale_reason`` is
        announced when ``telemetry_fresh`` is false)."""
        gate = self.link.gate_m
        previous = self.state
        if not gps_lost:
            self.state, self._above_since = GateState.STANDBY, math.nan
            if previous is GateState.STANDBY:
                return None
            return LinkEvent(t_s, "standby", status_text("GPS healthy, vision nav standby"), Severity.INFO)
        if not telemetry_fresh or estimate is None:
            return self._out(t_s, previous, stale_reason if not telemetry_fresh else "no estimate")
        eph = estimate.eph_m
        fix_age = t_s - estimate.t_last_fix_s
        if self.state is GateState.ACTIVE:
            if eph > LEAVE_FACTOR * gate:
                if math.isnan(self._above_since):
                    self._above_since = t_s
                if t_s - self._above_since >= LEAVE_AFTER_S:
                    return self._out(t_s, previous, f"eph {eph:.1f} m > {LEAVE_FACTOR * gate:.1f} m")
            else:
                self._above_since = math.nan
            if fix_age > self.link.no_fix_timeout_s:
                return self._out(t_s, previous, f"no fix for {fix_age:.0f} s")
            return None
        if eph <= gate and fix_age <= self.link.no_fix_timeout_s:
            self.state, self._above_since = GateState.ACTIVE, math.nan
            return LinkEvent(t_s, "active", status_text(f"vision nav active, eph {eph:.1f} m"),
                             Severity.NOTICE)
        why = f"eph {eph:.1f} m" if eph > gate else f"no fix for {fix_age:.0f} s"
        return self._out(t_s, previous, why)

    def _out(self, t_s: float, previous: GateState, why: str) -> LinkEvent | None:
        self.state, self._above_since = GateState.OUT, math.nan
        if previous is GateState.ACTIVE:
            return LinkEvent(t_s, "stopped", status_text(f"vision nav stopped, {why}"), Severity.WARNING)
        if previous is GateState.STANDBY:
            return LinkEvent(t_s, "unavailable", status_text(f"vision nav unavailable, {why}"),
                             Severity.WARNING)
        return None


@dataclass(frozen=True, slots=True)
class LinkDecision:
    """What the link does at ``t_s``: gate ``state``, which estimate (``"main"``/``"shadow"``)."""

    t_s: float
    state: GateState
    source: str
    gps_lost: bool
    spoofed: bool
    events: tuple[LinkEvent, ...]

    @property
    def sending(self) -> bool:
        return self.state is GateState.ACTIVE


class LinkSupervisor:
    """GPS health + spoofing flag + trust gate, announcing GPS transitions too."""

    def __init__(self, config: FbnavConfig) -> None:
        self.config = config
        self.gate = TrustGate(config.link)
        self._gps_was_healthy: bool | None = None

    def decide(self, t_s: float, gps: GpsHealth, spoofed: bool, telemetry_fresh: bool,
               main: SendableEstimate | None, shadow: SendableEstimate | None,
               stale_reason: str = "no telemetry") -> LinkDecision:
        """The decision at ``t_s``; the estimate used is the shadow while ``spoofed``."""
        events: list[LinkEvent] = []
        healthy = gps.healthy and not spoofed
        if self._gps_was_healthy is None or healthy != self._gps_was_healthy:
            if not healthy and not spoofed:
                events.append(LinkEvent(t_s, "gps_lost", status_text(f"GPS lost, {gps.reason}"),
                                        Severity.WARNING))
            elif healthy and self._gps_was_healthy is not None:
                events.append(LinkEvent(t_s, "gps_healthy", status_text("GPS healthy"), Severity.INFO))
            self._gps_was_healthy = healthy
        source = "shadow" if spoofed else "main"
        estimate = shadow if spoofed else main
        event = self.gate.update(t_s, not healthy, telemetry_fresh, estimate, stale_reason)
        if event is not None:
            events.append(event)
        return LinkDecision(t_s, self.gate.state, source, not healthy, spoofed, tuple(events))
