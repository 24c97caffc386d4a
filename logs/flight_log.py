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

import dataclasses
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, TypeVar, overload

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


S = TypeVar("S")
_INT64 = (-(2**63), 2**63 - 1)
_BLOCK = 1024


class SampleColumns(Sequence[S]):
    """One stream's samples held column by column, rebuilt as sample objects when read.

    A frozen sample dataclass costs ~250 bytes with its float objects; a column costs 8 bytes a
    value, so an hour of 20 Hz attitude is 4 MB here instead of ~20 MB. Reading a tlog also
    leaves the samples' float objects scattered over the parser's memory, which the interpreter
    then cannot give back; once the objects are dropped for columns it can (measured on an hour
    of telemetry: RSS after the read +133 MB with the objects, +50 MB with columns).

    Exact: a column is float64 only when every value is a Python ``float`` (or ``None``, kept in
    a mask), int64 only when every value is a Python ``int`` in range (``bool`` is not), else the
    values are kept as they are; so every rebuilt sample equals the original, field types
    included (a JSON record of it is byte-identical). Samples are rebuilt through their class
    (validation included) on every access, in blocks of 1024 when iterating.
    """

    __slots__ = ("_cls", "_columns", "_n")

    def __init__(self, samples: Sequence[S]) -> None:
        self._n = len(samples)
        self._cls: Any = type(samples[0]) if samples else None
        self._columns: list[tuple[Any, Any]] = []
        if not samples:
            return
        if any(type(s) is not self._cls for s in samples):
            raise TypeError("SampleColumns: samples of one class only")
        for f in dataclasses.fields(self._cls):
            values = [getattr(s, f.name) for s in samples]
            none = [v is None for v in values]
            present = [v for v in values if v is not None]
            mask = np.array(none, bool) if any(none) else None
            if all(type(v) is float for v in present):
                col: Any = np.array([0.0 if v is None else v for v in values], np.float64)
            elif all(type(v) is int and _INT64[0] <= v <= _INT64[1] for v in present):
                col = np.array([0 if v is None else v for v in values], np.int64)
            else:  # anything else (bool, numpy scalars, strings): kept as it is
                col, mask = tuple(values), None
            self._columns.append((col, mask))

    def __len__(self) -> int:
        return self._n

    def _rows(self, start: int, stop: int) -> Iterator[S]:
        parts = []
        for col, mask in self._columns:
            vals = list(col[start:stop]) if isinstance(col, tuple) else col[start:stop].tolist()
            if mask is not None:
                vals = [None if m else v for v, m in zip(vals, mask[start:stop].tolist(),
                                                          strict=True)]
            parts.append(vals)
        cls = self._cls
        for row in zip(*parts, strict=True):
            yield cls(*row)

    def __iter__(self) -> Iterator[S]:
        for start in range(0, self._n, _BLOCK):
            yield from self._rows(start, min(start + _BLOCK, self._n))

    @overload
    def __getitem__(self, index: int) -> S: ...

    @overload
    def __getitem__(self, index: slice) -> tuple[S, ...]: ...

    def __getitem__(self, index: int | slice) -> S | tuple[S, ...]:
        if isinstance(index, slice):
            return tuple(self[i] for i in range(*index.indices(self._n)))
        i = int(index)
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError("SampleColumns index out of range")
        return next(self._rows(i, i + 1))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sequence) or isinstance(other, str | bytes):
            return NotImplemented
        return len(other) == self._n and all(a == b for a, b in zip(self, other, strict=True))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        name = self._cls.__name__ if self._cls is not None else "sample"
        return f"SampleColumns({self._n} {name})"


@dataclass(frozen=True, slots=True, eq=False)
class CompactLog:
    """What a replay keeps of a :class:`TelemetryLog`: the attitude, air data and GPS streams as
    :class:`SampleColumns` (same samples, a fraction of the memory) and the report."""

    attitude: SampleColumns[AttitudeSample]
    air_data: SampleColumns[AirDataSample]
    gps: SampleColumns[GpsSample]
    report: LogReport


def compact_log(log: TelemetryLog) -> CompactLog:
    """``log``'s attitude, air data and GPS streams as columns (its fused position is dropped)."""
    return CompactLog(SampleColumns(log.attitude), SampleColumns(log.air_data),
                      SampleColumns(log.gps), log.report)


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
