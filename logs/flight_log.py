"""The flight-log type every log reader returns, and :func:`read_flight_log` (format dispatch).

A :class:`TelemetryLog` holds the samples of one autopilot from one log, each stream sorted by
``t_s`` on the autopilot's **boot time** (seconds; ``docs/conventions.md``). The four stream roles
are named after the MAVLink message that fills them in a telemetry log (:data:`STREAMS`); a
DataFlash log fills the same roles from its own messages (ATT, ARSP/CTUN + BARO/POS, GPS + GPA,
POS + XKF1, see :mod:`logs.dataflash_reader`) and names them in ``LogReport.stream_sources``.

:func:`read_flight_log` picks the reader from the file's first bytes (a DataFlash binary log
starts with its record header ``0xA3 0x95``; anything else is read as a tlog), so replay and
simulate accept ``.tlog`` and ``.bin`` alike.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from fusion.errors import InputError
from fusion.types import AirDataSample, AttitudeSample, GlobalPositionSample, GpsSample

ATTITUDE = "ATTITUDE"
VFR_HUD = "VFR_HUD"
GPS_RAW_INT = "GPS_RAW_INT"
GLOBAL_POSITION_INT = "GLOBAL_POSITION_INT"
STREAMS = (ATTITUDE, VFR_HUD, GPS_RAW_INT, GLOBAL_POSITION_INT)
"""The stream roles (also the names ``require=`` accepts): attitude, air data, GPS, and the
autopilot's own fused position."""
DATAFLASH_MAGIC = b"\xa3\x95"


@dataclass(frozen=True, slots=True)
class StreamStats:
    """Time range (boot seconds), mean rate (Hz) and largest gap (s) of one returned stream."""

    count: int
    t_first_s: float
    t_last_s: float
    rate_hz: float
    max_gap_s: float


@dataclass(frozen=True, slots=True)
class ClockFit:
    """``boot_s = offset_s + slope * (receive_s - receive_ref_s)`` (tlog receive stamps).

    ``rms_s`` and ``max_abs_residual_s`` are the fit residuals over the inliers: the accuracy of
    the boot times given to VFR_HUD (a non-linear receive clock, e.g. a sped-up SITL replay, shows
    up here).
    """

    receive_ref_s: float
    offset_s: float
    slope: float
    rms_s: float
    max_abs_residual_s: float
    n_inliers: int
    n_points: int

    def boot_from_receive(self, receive_s: Any) -> Any:
        """Boot time (s) of receive stamps (s, Unix); works on floats and arrays."""
        dt_s = np.asarray(receive_s, dtype=float) - self.receive_ref_s
        return self.offset_s + self.slope * dt_s


def _empty() -> Mapping[str, Any]:
    return MappingProxyType({})


@dataclass(frozen=True, slots=True)
class LogReport:
    """What the reader found and did; mappings are read-only.

    ``message_counts``: every message type of the selected source (all segments);
    ``other_sources``: ``"sysid:compid"`` -> messages ignored from other sources (tlog only);
    ``skipped``: per stream, samples dropped (validation failure, sentinel, outside the segment,
    duplicate time) with ``skip_reasons`` keyed ``"TYPE: reason"``; ``segments``: boot-time spans
    of each boot segment (a reboot starts a new one), ``kept_segment`` the index returned.
    ``log_format`` is ``"tlog"`` or ``"dataflash"``; ``stream_sources`` names the log messages
    that filled each stream role; ``vehicle`` the firmware/vehicle string when the log has one;
    ``utc_minus_boot_s`` is UTC (Unix seconds) minus boot time when the log's GPS tells it.
    The defaults describe an empty report (for logs built in memory, e.g. by the simulator).
    """

    source: str = ""
    sysid: int = 1
    compid: int = 1
    message_counts: Mapping[str, int] = field(default_factory=_empty)
    other_sources: Mapping[str, int] = field(default_factory=_empty)
    streams: Mapping[str, StreamStats] = field(default_factory=_empty)
    skipped: Mapping[str, int] = field(default_factory=_empty)
    skip_reasons: Mapping[str, int] = field(default_factory=_empty)
    corrupt_packets: int = 0
    bad_data_reasons: Mapping[str, int] = field(default_factory=_empty)
    truncated_tail_bytes: int = 0
    reboots: int = 0
    segments: tuple[tuple[float, float], ...] = ()
    kept_segment: int = 0
    receive_clock: ClockFit | None = None
    gps_time_source: str = "none"
    warnings: tuple[str, ...] = ()
    log_format: str = "tlog"
    stream_sources: Mapping[str, str] = field(default_factory=_empty)
    vehicle: str = ""
    utc_minus_boot_s: float | None = None

    def summary(self) -> str:
        """A few human-readable lines (for ``fbnav`` commands and logs)."""
        head = (f"{self.source}: system {self.sysid} component {self.compid}"
                if self.log_format == "tlog" else f"{self.source}: DataFlash log {self.vehicle}")
        lines = [head]
        for name, s in self.streams.items():
            src = self.stream_sources.get(name)
            label = f"{name} ({src})" if src else name
            lines.append(f"  {label}: {s.count} samples, {s.t_first_s:.2f}-{s.t_last_s:.2f} s, "
                         f"{s.rate_hz:.1f} Hz, largest gap {s.max_gap_s:.2f} s")
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


@dataclass(frozen=True, slots=True, eq=False)
class TelemetryLog:
    """Samples of one autopilot from one log, each stream sorted by ``t_s`` (boot seconds)."""

    attitude: tuple[AttitudeSample, ...]
    air_data: tuple[AirDataSample, ...]
    gps: tuple[GpsSample, ...]
    global_position: tuple[GlobalPositionSample, ...] = ()
    report: LogReport = field(default_factory=LogReport)

    def stream(self, name: str) -> tuple[Any, ...]:
        """Samples of a stream by its role name (``"ATTITUDE"``, ``"VFR_HUD"``, ...)."""
        table = {ATTITUDE: self.attitude, VFR_HUD: self.air_data, GPS_RAW_INT: self.gps,
                 GLOBAL_POSITION_INT: self.global_position}
        if name not in table:
            raise InputError(f"unknown stream {name!r}; streams are {', '.join(STREAMS)}")
        return table[name]


FlightLog = TelemetryLog
"""The flight-log type (one name for every reader's result)."""


def check_stream_names(names: Sequence[str], who: str) -> None:
    """One-line InputError for names in ``require=`` that are not stream roles."""
    unknown = [r for r in names if r not in STREAMS]
    if unknown:
        raise InputError(f"{who}: unknown stream(s) {', '.join(unknown)}; "
                         f"streams are {', '.join(STREAMS)}")


def stream_stats(samples: Sequence[Any]) -> StreamStats:
    """Statistics of a non-empty, sorted stream."""
    t = np.array([s.t_s for s in samples], dtype=float)
    span = float(t[-1] - t[0])
    return StreamStats(int(t.size), float(t[0]), float(t[-1]),
                       (t.size - 1) / span if span > 0 else 0.0,
                       float(np.max(np.diff(t))) if t.size > 1 else 0.0)


def sorted_unique(samples: Iterable[Any], name: str, skip: Counter[str]) -> tuple[Any, ...]:
    """Samples sorted by time; a repeated time keeps the first (counted in ``skip``)."""
    out: list[Any] = []
    for s in sorted(samples, key=lambda s: s.t_s):
        if out and s.t_s == out[-1].t_s:
            skip[f"{name}: duplicate time"] += 1
            continue
        out.append(s)
    return tuple(out)


def is_dataflash(path: str | Path) -> bool:
    """True when the file starts like an ArduPilot DataFlash binary log (``0xA3 0x95``)."""
    try:
        with Path(path).open("rb") as fh:
            return fh.read(2) == DATAFLASH_MAGIC
    except OSError:
        return False


def read_flight_log(path: str | Path, *, require: Sequence[str] = ()) -> TelemetryLog:
    """Read a telemetry log (.tlog) or a DataFlash log (.bin), chosen by content.

    ``require`` names stream roles that must have samples, else MissingStreamError naming the
    missing stream (in the log's own message names).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: flight log not found")
    if is_dataflash(p):
        from logs.dataflash_reader import read_dataflash

        return read_dataflash(p, require=require)
    if p.suffix.lower() == ".bin":
        raise InputError(f"{p}: .bin file does not start with a DataFlash record header "
                         "(0xA3 0x95): not an ArduPilot DataFlash log")
    from logs.tlog_reader import read_tlog

    return read_tlog(p, require=require)
