"""Delayed fusion: one EKF with a bounded state history, so events can be fused at their own time.

A vision fix belongs to its image's **capture** time, which is in the past by the time the fix is
computed. :class:`Timeline` keeps, for every event time in the last ``history_s`` seconds, the
filter state right after that time's events, the inputs held from then on, and the events
themselves (attitude and air-data samples, measurement models, position resets). An event at a
past time ``t`` is inserted by restoring the latest entry at or before ``t``, predicting to ``t``,
applying the event, and re-propagating every later entry (re-applying its events: inputs,
measurements re-linearised and re-gated, resets). Only the inserted event's diagnostics are
returned; replayed updates do not emit records again. Events at the same time keep their arrival
order. Inputs are held (zero-order) from their sample time until the next sample.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

from fusion.ekf import Ekf, ProcessInputs
from fusion.errors import OutOfOrderError
from fusion.kinematics import tas_from_eas
from fusion.models import MeasurementModel
from fusion.rotations import wrap_pi
from fusion.types import AirDataSample, AttitudeSample, FloatArray, UpdateDiagnostics

MAX_HISTORY_ENTRIES = 20000
"""Upper bound of the state history (entries), whatever ``history_s`` says."""


@dataclass(frozen=True, slots=True, eq=False)
class AirEvent:
    """An air-data sample with its true airspeed (computed once, reused on every replay)."""

    sample: AirDataSample
    tas_mps: float

    @classmethod
    def of(cls, sample: AirDataSample) -> AirEvent:
        return cls(sample, float(tas_from_eas(sample.airspeed_eas_mps, sample.alt_amsl_m)))


@dataclass(frozen=True, slots=True)
class HeldInputs:
    """The latest attitude and air data at some time, and the process inputs they make."""

    attitude: AttitudeSample | None = None
    air: AirEvent | None = None
    u: ProcessInputs | None = None

    def with_input(self, event: AttitudeSample | AirEvent) -> HeldInputs:
        att = event if isinstance(event, AttitudeSample) else self.attitude
        air = event if isinstance(event, AirEvent) else self.air
        if att is None or air is None:
            return HeldInputs(att, air, None)
        return HeldInputs(att, air, ProcessInputs(air.tas_mps, att.pitch_rad, att.yaw_rad))


@dataclass(frozen=True, slots=True, eq=False)
class PositionReset:
    """A position (and wind) reset event, replayed like a measurement."""

    north_m: float
    east_m: float
    cov_ne: FloatArray
    wind_shift_ne_mps: tuple[float, float]
    wind_var_mps2: float


Event = AttitudeSample | AirEvent | MeasurementModel | PositionReset


@dataclass(slots=True, eq=False)
class HistoryEntry:
    """The filter state right after all ``events`` at ``t_s`` were applied, and the held inputs."""

    t_s: float
    x: FloatArray
    P: FloatArray
    held: HeldInputs
    events: list[Event] = field(default_factory=list)


class Timeline:
    """One EKF with a bounded history, so events can be inserted at their own (past) time.

    Inserting at time ``t`` older than the newest entry restores the latest entry at or before
    ``t``, applies the event there and re-propagates every later entry (re-applying its events:
    inputs, measurements re-linearised and re-gated, resets). Only the inserted event's
    diagnostics are returned; replayed updates do not emit records again.
    """

    def __init__(self, ekf: Ekf, t_s: float, held: HeldInputs, history_s: float) -> None:
        self.ekf = ekf
        self.history_s = history_s
        x, P = ekf.snapshot()
        self.entries: list[HistoryEntry] = [HistoryEntry(t_s, x, P, held)]
        self.times: list[float] = [t_s]

    @property
    def t_s(self) -> float:
        return self.times[-1]

    @property
    def held(self) -> HeldInputs:
        return self.entries[-1].held

    @property
    def oldest_s(self) -> float:
        return self.times[0]

    def _apply(self, event: Event, held: HeldInputs) -> tuple[HeldInputs, UpdateDiagnostics | None]:
        if isinstance(event, AttitudeSample | AirEvent):
            return held.with_input(event), None
        if isinstance(event, PositionReset):
            self.ekf.reset_position(
                event.north_m, event.east_m, event.cov_ne, event.wind_shift_ne_mps, event.wind_var_mps2
            )
            return held, None
        return held, self.ekf.update(event, held.u)

    def _predict_to(self, t_from: float, t_to: float, held: HeldInputs) -> None:
        if held.u is not None and t_to > t_from:
            self.ekf.predict(held.u, t_to - t_from)

    def insert(self, t_s: float, event: Event) -> UpdateDiagnostics | None:
        """Apply ``event`` at ``t_s`` (>= the oldest entry) and return its diagnostics, if any."""
        k = bisect.bisect_right(self.times, t_s) - 1
        if k < 0:
            raise OutOfOrderError(f"sample at t={t_s} s is older than the state history")
        base = self.entries[k]
        self.ekf.restore(base.x, base.P)
        self._predict_to(base.t_s, t_s, base.held)
        if base.t_s == t_s:
            entry, held = base, base.held
        else:
            entry = HistoryEntry(t_s, base.x, base.P, base.held)
            k += 1
            self.entries.insert(k, entry)
            self.times.insert(k, t_s)
            held = base.held
        held, diag = self._apply(event, held)
        entry.events.append(event)
        entry.x, entry.P = self.ekf.snapshot()
        entry.held = held
        for later in self.entries[k + 1 :]:
            self._predict_to(entry.t_s, later.t_s, held)
            for ev in later.events:
                held, _ = self._apply(ev, held)
            later.x, later.P = self.ekf.snapshot()
            later.held = held
            entry = later
        self._prune()
        return diag

    def _prune(self) -> None:
        cutoff = self.times[-1] - self.history_s
        if self.times[0] > cutoff - 0.5 and len(self.times) <= MAX_HISTORY_ENTRIES:
            return  # prune in batches of about half a second
        n = bisect.bisect_right(self.times, cutoff) - 1
        n = max(n, len(self.times) - MAX_HISTORY_ENTRIES)
        if n > 0:
            del self.entries[:n]
            del self.times[:n]

    def state_at(self, t_s: float) -> tuple[FloatArray, FloatArray, HeldInputs, int]:
        """Predicted ``(x, P, held, index)`` at ``t_s`` (>= the oldest entry), without changing it."""
        k = bisect.bisect_right(self.times, t_s) - 1
        if k < 0:
            raise OutOfOrderError(f"time t={t_s} s is older than the state history")
        e = self.entries[k]
        if e.held.u is None or e.t_s == t_s:
            return e.x.copy(), e.P.copy(), e.held, k
        scratch = Ekf(e.x, e.P, self.ekf.noise, self.ekf.gate_sigma)
        scratch.predict(e.held.u, t_s - e.t_s)
        x, P = scratch.snapshot()
        return x, P, e.held, k

    def held_at(self, t_s: float) -> HeldInputs:
        """The inputs held at ``t_s`` (>= the oldest entry): what :meth:`state_at` returns with the
        state, without predicting the state."""
        k = bisect.bisect_right(self.times, t_s) - 1
        if k < 0:
            raise OutOfOrderError(f"time t={t_s} s is older than the state history")
        return self.entries[k].held

    def attitude_at(self, t_s: float) -> AttitudeSample | None:
        """The AHRS attitude at ``t_s``: interpolated between the samples around it when known."""
        k = max(bisect.bisect_right(self.times, t_s) - 1, 0)
        before = self.entries[k].held.attitude
        if before is None or before.t_s >= t_s:
            return before
        after = next(
            (ev for e in self.entries[k + 1 :] for ev in e.events if isinstance(ev, AttitudeSample)),
            None,
        )
        if after is None or after.t_s <= before.t_s:
            return before
        f = (t_s - before.t_s) / (after.t_s - before.t_s)
        return AttitudeSample(
            t_s,
            wrap_pi(before.roll_rad + f * wrap_pi(after.roll_rad - before.roll_rad)),
            before.pitch_rad + f * (after.pitch_rad - before.pitch_rad),
            wrap_pi(before.yaw_rad + f * wrap_pi(after.yaw_rad - before.yaw_rad)),
        )

    def air_displacement(self, t0_s: float, t1_s: float) -> tuple[float, float, int] | None:
        """``∫ tas·cos(pitch)·(cos ψ_ahrs, sin ψ_ahrs) dt`` over ``[t0_s, t1_s]`` (m, north/east
        along the **AHRS** yaw, unscaled, no wind) with the held (zero-order) inputs the filter
        predicts with, and the number of attitude samples it spans; ``None`` when ``t0_s`` is older
        than the history or an input is missing in the interval."""
        if not (self.times[0] <= t0_s < t1_s):
            return None
        k = bisect.bisect_right(self.times, t0_s) - 1
        n_sum = e_sum = 0.0
        segments, t, last = 0, t0_s, None
        while t < t1_s:
            e = self.entries[k]
            t_next = self.times[k + 1] if k + 1 < len(self.times) else math.inf
            t_end = min(t_next, t1_s)
            u = e.held.u
            if u is None:
                return None
            if t_end > t:
                a = u.tas_mps * math.cos(u.pitch_rad) * (t_end - t)
                n_sum += a * math.cos(u.yaw_ahrs_rad)
                e_sum += a * math.sin(u.yaw_ahrs_rad)
                if e.held.attitude is not last:
                    segments, last = segments + 1, e.held.attitude
            t, k = t_end, k + 1
        return n_sum, e_sum, segments
