"""Read a MAVLink telemetry log (.tlog) into validated :mod:`fusion.types` samples.

A tlog is what a ground station records: before every MAVLink packet an 8-byte big-endian
**receive stamp** (microseconds, Unix time of the ground station's clock). Packets are parsed by
``pymavlink.mavutil.mavlink_connection(path, dialect="ardupilotmega")`` (a memory-mapped
``mavmmaplog``), switched to the dialect's MAVLink 2 parser from the first byte (it reads v1
packets too; pymavlink would otherwise pick the protocol from the first marker it meets, and a log
that starts with garbage or a v1 packet would turn every later v2 packet into BAD_DATA). When
pymavlink's indexing pass itself fails on a damaged file (it raises AttributeError when the first
packet of a type is the truncated last one), the plain sequential ``mavutil.mavlogfile`` is used.

Time base (``docs/conventions.md``): every sample's ``t_s`` is seconds of the autopilot's **boot
time**.

- ATTITUDE and GLOBAL_POSITION_INT carry ``time_boot_ms``: ``t_s = time_boot_ms / 1000``.
- VFR_HUD has no time field. It is placed on boot time through a **robust linear fit**
  ``boot = offset + slope * receive`` made from the ATTITUDE messages of the same boot segment
  (they carry both clocks; GLOBAL_POSITION_INT is used when there are fewer than 10 ATTITUDE).
  The fit starts from a median of pairwise slopes (immune to garbage receive stamps after corrupt
  packets), then iterates least squares on the points within ``max(5 * 1.4826 * MAD, 50 ms)``.
  The slope is not assumed to be 1: a replayed or simulated log can record receive stamps at
  another rate (the UAVLogViewer SITL log: 12 s of receive stamps for 300 s of boot time). A
  VFR_HUD whose fitted time falls outside its segment's boot-time span (± 2 s) is skipped.
- GPS_RAW_INT.time_usec is boot time when <= 1e15 us, else Unix time. Unix time is mapped through
  the same receive-clock fit, applied to the GPS's own Unix stamp when it agrees with the receive
  stamps (median difference within 0.5 s, i.e. the ground station's clock is synchronised: then
  the GPS measurement time is kept rather than the arrival time; the fit's offset absorbs the link
  latency, so such times are early by that latency), otherwise to the receive stamp (with a
  warning). ``time_usec == 0`` (no time yet) uses the receive stamp.

Source filtering: only the autopilot's own messages are read, i.e. the (sysid, compid) that sent
the most HEARTBEATs with ``autopilot != MAV_AUTOPILOT_INVALID`` and ``type != MAV_TYPE_GCS``
(override with ``sysid=``/``compid=``). Without such heartbeats the source with the most
ATTITUDE/VFR_HUD/GPS/GLOBAL_POSITION_INT messages (else the most messages) is used, with a warning.

Reboots: a backward step of more than 1 s in ``time_boot_ms`` (ATTITUDE, GLOBAL_POSITION_INT, in
receive order) starts a new boot segment; every message belongs to the segment it was received in.
Only the longest segment (boot-time span) is returned; the others are reported.

Damage never crashes the reader: corrupt packets (bad CRC, bad prefix: pymavlink's BAD_DATA) are
counted, an incomplete last packet (truncated file) is reported as trailing bytes, and samples that
fail validation (NaN, out of range) or carry "unknown" sentinels are skipped and counted per message
type with a reason.
"""

from __future__ import annotations

import gc
import importlib
import math
import re
import struct
import warnings
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from fusion.errors import InputError, InvalidSampleError, MissingStreamError
from fusion.types import AirDataSample, AttitudeSample, GlobalPositionSample, GpsSample
from logs.flight_log import (
    ATTITUDE,
    GLOBAL_POSITION_INT,
    GPS_RAW_INT,
    STREAMS,
    VFR_HUD,
    ClockFit,
    FlightLog,
    LogReport,
    StreamStats,
    TelemetryLog,
    check_stream_names,
    read_flight_log,
)
from logs.flight_log import sorted_unique as _sorted_unique
from logs.flight_log import stream_stats as _stats
from logs.mavlink_fields import gps_sample_from_gps_raw_int

__all__ = ["ATTITUDE", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "STREAMS", "VFR_HUD", "ClockFit",
           "FlightLog", "LogReport", "StreamStats", "TelemetryLog", "fit_receive_clock",
           "read_flight_log", "read_tlog"]

_BOOT_TIMED = (ATTITUDE, GLOBAL_POSITION_INT)
_SYSTEM_TIME = "SYSTEM_TIME"  # boot ms + Unix us: the log's UTC mapping (LogReport.utc_minus_boot_s)
_MAV_AUTOPILOT_INVALID = 8
_MAV_TYPE_GCS = 6
_UNIX_USEC_THRESHOLD = 1e15
_REBOOT_STEP_S = 1.0
_SEGMENT_MARGIN_S = 2.0
_UNIX_AGREE_S = 0.5


# ------------------------------------------------------------------------------------------------
# Raw pass over the file
# ------------------------------------------------------------------------------------------------


class _Fields:
    """A parsed message's type and field values only (what the conversion needs), instead of the
    pymavlink message object: the raw pass keeps every wanted message until the whole file is
    read (source choice, boot segments and the receive-clock fit need all of them), and a
    pymavlink message with its buffers and header costs several times more memory (measured on
    an hour of 20 Hz telemetry: about +200 MB of RSS with the objects). Attribute access by field
    name, as on the pymavlink message; ``get_type()`` as well."""

    __slots__ = ("_type", "_values")
    _index: dict[tuple[str, int], dict[str, int]] = {}

    def __init__(self, msg: Any) -> None:
        names = msg.get_fieldnames()
        self._type = msg.get_type()
        self._values = tuple(getattr(msg, n) for n in names)
        key = (self._type, len(names))
        if key not in _Fields._index:
            _Fields._index[key] = {n: i for i, n in enumerate(names)}

    def get_type(self) -> str:
        return self._type

    def __getattr__(self, name: str) -> Any:
        try:
            return self._values[_Fields._index[(self._type, len(self._values))][name]]
        except KeyError:
            raise AttributeError(f"{self._type} has no field {name!r}") from None


@dataclass(slots=True)
class _Raw:
    seq: int
    src: tuple[int, int]
    recv_s: float
    msg: Any  # _Fields of the message


@dataclass(slots=True)
class _Scan:
    wanted: list[_Raw]
    heartbeats: Counter[tuple[int, int]]
    counts: Counter[tuple[int, int, str]]
    bad_data: Counter[str]
    corrupt: int
    trailing_bytes: int
    parser_errors: int


def _bad_data_kind(reason: str) -> str:
    """Group pymavlink's BAD_DATA reasons ("invalid MAVLink CRC in msgID 30 0x...") by kind."""
    low = reason.lower()
    for key, kind in (("crc", "bad CRC"), ("prefix", "bad prefix"), ("incompat", "bad flags"),
                      ("length", "bad length"), ("unknown message", "unknown message id")):
        if key in low:
            return kind
    return "other: " + re.sub(r"0x[0-9a-f]+|\d+", "#", low)[:40]


def _scan(path: Path, dialect: str) -> _Scan:
    from pymavlink import mavutil  # heavy import, only when a log is read

    scan = _Scan([], Counter(), Counter(), Counter(), 0, 0, 0)
    try:
        v2 = importlib.import_module(f"pymavlink.dialects.v20.{dialect}")
    except ImportError:
        raise InputError(f"unknown MAVLink dialect {dialect!r}") from None
    conn: Any = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResourceWarning)
        try:
            conn = mavutil.mavlink_connection(str(path), dialect=dialect, robust_parsing=True)
        except OSError as exc:
            raise InputError(f"{path}: cannot open telemetry log ({exc.strerror})") from None
        except Exception:  # noqa: BLE001 - pymavlink's indexing pass fails on some damage
            pass
        if conn is None:
            scan.parser_errors += 1
            conn = mavutil.mavlogfile(str(path), robust_parsing=True)
            # the half-built reader stayed referenced (mavutil.mavfile_global, a reference
            # cycle) until the line above; free it and its open file now, warning silenced
            gc.collect()
    # Parse with the MAVLink 2 parser from the first byte (it reads v1 packets too). pymavlink
    # would otherwise pick the protocol from the first packet marker it meets; a log that starts
    # with garbage or a v1 packet then turns every later v2 packet into BAD_DATA.
    conn.first_byte = False
    conn.mav = v2.MAVLink(conn, srcSystem=conn.source_system, srcComponent=conn.source_component)
    conn.mav.robust_parsing = True
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    filesize = path.stat().st_size
    last_end, seq, stuck = 0, 0, 0
    try:
        while True:
            pos = conn.f.tell()
            try:
                msg = conn.recv_match()
            except (struct.error, ValueError, IndexError, TypeError, KeyError, UnicodeError,
                    v2.MAVError):
                # pymavlink can still raise on some malformed packets; skip, never loop forever
                scan.parser_errors += 1
                stuck = stuck + 1 if conn.f.tell() == pos else 0
                if stuck > 3:
                    break
                continue
            if msg is None:
                break
            last_end = conn.f.tell()
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                scan.bad_data[_bad_data_kind(str(getattr(msg, "reason", "")))] += 1
                continue
            src = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
            scan.counts[(src[0], src[1], mtype)] += 1
            if mtype == "HEARTBEAT":
                if msg.autopilot != _MAV_AUTOPILOT_INVALID and msg.type != _MAV_TYPE_GCS:
                    scan.heartbeats[src] += 1
            elif mtype in STREAMS or mtype == _SYSTEM_TIME:
                scan.wanted.append(_Raw(seq, src, float(msg._timestamp), _Fields(msg)))
            seq += 1
        scan.corrupt = max(int(conn.mav.total_receive_errors), sum(scan.bad_data.values()))
    finally:
        conn.close()
        # pymavlink keeps the last connection it opened in ``mavutil.mavfile_global`` (for its
        # expression helpers, unused here), and with it the reader's index of every packet: let
        # it go, and break the parser <-> connection cycle so that it is freed at once rather
        # than at the next full collection. After an hour of 20 Hz telemetry: -6 MB of RSS.
        if mavutil.mavfile_global is conn:
            mavutil.mavfile_global = None
        conn.mav = None
    scan.trailing_bytes = max(filesize - last_end, 0)
    return scan


def _choose_source(
    scan: _Scan, sysid: int | None, compid: int | None, notes: list[str]
) -> tuple[int, int]:
    """Most autopilot HEARTBEATs; else most telemetry; else most messages (matching overrides)."""
    def wanted(s: tuple[int, int]) -> bool:
        return (sysid is None or s[0] == sysid) and (compid is None or s[1] == compid)

    any_msgs: Counter[tuple[int, int]] = Counter()
    for (s, c, _t), n in scan.counts.items():
        any_msgs[(s, c)] += n
    for what, counter in (("", scan.heartbeats), ("the most telemetry", Counter(
            r.src for r in scan.wanted)), ("the most messages", any_msgs)):
        matching = {s: n for s, n in counter.items() if wanted(s)}
        if matching:
            src = max(matching.items(), key=lambda kv: (kv[1], -kv[0][0], -kv[0][1]))[0]
            if what:
                notes.append(f"no autopilot HEARTBEAT from the requested source; using system "
                             f"{src[0]} component {src[1]}, which sent {what}")
            return src
    src = (sysid if sysid is not None else 1, compid if compid is not None else 1)
    notes.append(f"no messages at all from system {src[0]} component {src[1]}")
    return src


# ------------------------------------------------------------------------------------------------
# Boot segments and the receive-clock fit
# ------------------------------------------------------------------------------------------------


def _segment_starts(raws: Sequence[_Raw]) -> list[int]:
    """Receive-order sequence numbers at which a new boot segment starts (the first is implicit)."""
    starts: list[int] = []
    running_max = -math.inf
    for r in raws:
        if r.msg.get_type() not in _BOOT_TIMED:
            continue
        t = r.msg.time_boot_ms / 1000.0
        if t < running_max - _REBOOT_STEP_S:
            starts.append(r.seq)
            running_max = t
        else:
            running_max = max(running_max, t)
    return starts


def fit_receive_clock(receive_s: Any, boot_s: Any) -> ClockFit | None:
    """Robust linear fit ``boot = offset + slope * receive`` (see the module docstring).

    Returns ``None`` with fewer than 3 points or when the fit is not increasing.
    """
    x_all = np.asarray(receive_s, dtype=float)
    y_all = np.asarray(boot_s, dtype=float)
    ok = np.isfinite(x_all) & np.isfinite(y_all)
    x_all, y_all = x_all[ok], y_all[ok]
    n = x_all.size
    if n < 3:
        return None
    ref = float(np.median(x_all))
    x = x_all - ref
    half = n // 2
    dx = x[half:half * 2] - x[:half]
    dy = y_all[half:half * 2] - y_all[:half]
    good = np.abs(dx) > 1e-6
    if not np.any(good):
        return None
    slope = float(np.median(dy[good] / dx[good]))
    offset = float(np.median(y_all - slope * x))
    keep = np.ones(n, bool)
    for _ in range(8):
        r = y_all - (offset + slope * x)
        mad = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        new_keep = np.abs(r) <= max(5.0 * mad, 0.05)
        if new_keep.sum() < 3:
            break
        if np.ptp(x[new_keep]) <= 1e-6:
            break
        slope, offset = (float(v) for v in np.polyfit(x[new_keep], y_all[new_keep], 1))
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    if not (math.isfinite(slope) and slope > 0.0):
        return None
    r = y_all - (offset + slope * x)
    rk = r[keep] if keep.any() else r
    rms = float(np.sqrt(np.mean(rk**2)))
    return ClockFit(ref, offset, slope, rms, float(np.max(np.abs(rk))), int(keep.sum()), int(n))


# ------------------------------------------------------------------------------------------------
# Conversion of messages into samples
# ------------------------------------------------------------------------------------------------


class _SkipError(Exception):
    """A sample that is not usable (sentinel, outside the segment); the message is the reason."""


def _utc_minus_boot(system_time: Sequence[_Raw]) -> float | None:
    """Median of Unix time minus boot time over the kept segment's SYSTEM_TIME messages whose
    Unix time is set (an autopilot without a GPS time sends 0); ``None`` without any."""
    d = [r.msg.time_unix_usec * 1e-6 - r.msg.time_boot_ms / 1000.0 for r in system_time
         if r.msg.time_unix_usec > _UNIX_USEC_THRESHOLD and r.msg.time_boot_ms > 0]
    return float(np.median(d)) if d else None


def _attitude(m: Any) -> AttitudeSample:
    return AttitudeSample(m.time_boot_ms / 1000.0, float(m.roll), float(m.pitch), float(m.yaw),
                          float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed))


def _air_data(m: Any, t_s: float) -> AirDataSample:
    return AirDataSample(t_s, float(m.airspeed), float(m.alt), float(m.heading),
                         float(m.groundspeed), float(m.climb))


def _gps(m: Any, t_s: float) -> GpsSample:
    if m.lat == 0 and m.lon == 0:
        raise _SkipError("lat/lon unknown (0, 0)")
    return gps_sample_from_gps_raw_int(m, t_s)


def _global_position(m: Any) -> GlobalPositionSample:
    if m.lat == 0 and m.lon == 0:
        raise _SkipError("lat/lon unknown (0, 0)")
    return GlobalPositionSample(
        m.time_boot_ms / 1000.0, m.lat * 1e-7, m.lon * 1e-7, m.alt / 1000.0,
        m.relative_alt / 1000.0, m.vx / 100.0, m.vy / 100.0, m.vz / 100.0,
        None if m.hdg == 65535 else m.hdg / 100.0,
    )


def _gps_clock(gps: Sequence[_Raw], notes: list[str]) -> tuple[bool, str]:
    """Whether Unix GPS stamps agree with the receive clock (then they are used), and a label."""
    unix = [r.msg.time_usec * 1e-6 - r.recv_s for r in gps
            if r.msg.time_usec > _UNIX_USEC_THRESHOLD]
    if not unix:
        return False, "boot time (time_usec)" if gps else "none"
    lag = float(np.median(unix))
    if abs(lag) <= _UNIX_AGREE_S:
        return True, f"Unix time_usec via the receive-clock fit (GPS minus receive {lag:+.3f} s)"
    notes.append(f"GPS_RAW_INT Unix time differs from the receive stamps by {lag:+.1f} s; "
                 "GPS samples are placed at their receive time")
    return False, "receive stamps via the receive-clock fit"


def read_tlog(
    path: str | Path,
    *,
    sysid: int | None = None,
    compid: int | None = None,
    require: Sequence[str] = (),
    dialect: str = "ardupilotmega",
) -> TelemetryLog:
    """Read ``path`` into a :class:`TelemetryLog` (see the module docstring for every rule).

    ``sysid``/``compid`` override the autopilot source; ``require`` names streams
    (``"ATTITUDE"``, ``"VFR_HUD"``, ``"GPS_RAW_INT"``, ``"GLOBAL_POSITION_INT"``) that must have
    at least one sample, else :class:`~fusion.errors.MissingStreamError`. A missing or unreadable
    file, or one without any MAVLink packet, raises :class:`~fusion.errors.InputError`.
    """
    p = Path(path)
    check_stream_names(require, "read_tlog")
    if not p.is_file():
        raise InputError(f"{p}: telemetry log not found")
    scan = _scan(p, dialect)
    if not scan.counts:
        raise InputError(f"{p}: no MAVLink packets found (not a telemetry log?)")
    notes: list[str] = []
    src = _choose_source(scan, sysid, compid, notes)
    mine = [r for r in scan.wanted if r.src == src]

    # boot segments ---------------------------------------------------------------------------
    starts = _segment_starts(mine)
    seg_of = np.searchsorted(np.asarray(starts, dtype=float), [r.seq for r in mine], side="right")
    segments: list[tuple[float, float]] = []
    for k in range(len(starts) + 1):
        tb = [r.msg.time_boot_ms / 1000.0 for r, s in zip(mine, seg_of, strict=True)
              if s == k and r.msg.get_type() in _BOOT_TIMED]
        segments.append((min(tb), max(tb)) if tb else (math.nan, math.nan))
    spans = [b - a if math.isfinite(a) else -1.0 for a, b in segments]
    kept = int(np.argmax(spans)) if spans else 0
    if len(segments) > 1:
        dropped = int(np.sum(seg_of != kept))
        notes.append(f"boot time steps backwards {len(starts)} time(s) (autopilot reboot): kept "
                     f"segment {kept} ({segments[kept][0]:.1f}-{segments[kept][1]:.1f} s boot), "
                     f"dropped {dropped} messages of the other segment(s)")
    seg = [r for r, s in zip(mine, seg_of, strict=True) if s == kept]
    by_type: dict[str, list[_Raw]] = defaultdict(list)
    for r in seg:
        by_type[r.msg.get_type()].append(r)
    seg_lo, seg_hi = segments[kept] if segments else (math.nan, math.nan)

    # receive clock ---------------------------------------------------------------------------
    fit_src = by_type[ATTITUDE] if len(by_type[ATTITUDE]) >= 10 else by_type[GLOBAL_POSITION_INT]
    clock = fit_receive_clock([r.recv_s for r in fit_src],
                              [r.msg.time_boot_ms / 1000.0 for r in fit_src])
    if clock is not None and clock.rms_s > 0.5:
        notes.append(f"receive stamps fit boot time poorly (rms {clock.rms_s:.2f} s, max "
                     f"{clock.max_abs_residual_s:.2f} s): VFR_HUD times are that uncertain")
    use_gps_unix, gps_time_source = _gps_clock(by_type[GPS_RAW_INT], notes)

    def placed(recv_or_unix_s: float) -> float:
        if clock is None:
            raise _SkipError("no ATTITUDE/GLOBAL_POSITION_INT to place receive stamps on boot time")
        t = float(clock.boot_from_receive(recv_or_unix_s))
        if not seg_lo - _SEGMENT_MARGIN_S <= t <= seg_hi + _SEGMENT_MARGIN_S:
            raise _SkipError("receive stamp outside the boot segment")
        return t

    def gps_time(r: _Raw) -> float:
        tu = r.msg.time_usec
        if tu > _UNIX_USEC_THRESHOLD:
            return placed(tu * 1e-6 if use_gps_unix else r.recv_s)
        return tu * 1e-6 if tu > 0 else placed(r.recv_s)

    converters: dict[str, Callable[[Any, _Raw], Any]] = {
        ATTITUDE: lambda m, r: _attitude(m),
        VFR_HUD: lambda m, r: _air_data(m, placed(r.recv_s)),
        GPS_RAW_INT: lambda m, r: _gps(m, gps_time(r)),
        GLOBAL_POSITION_INT: lambda m, r: _global_position(m),
    }
    skip_reasons: Counter[str] = Counter()
    out: dict[str, tuple[Any, ...]] = {}
    for name in STREAMS:
        conv = converters[name]
        samples = []
        for r in by_type[name]:
            try:
                samples.append(conv(r.msg, r))
            except _SkipError as why:
                skip_reasons[f"{name}: {why}"] += 1
            except (InvalidSampleError, ValueError, TypeError, OverflowError) as exc:
                skip_reasons[f"{name}: invalid ({str(exc).split(':')[-1].strip()[:50]})"] += 1
        out[name] = _sorted_unique(samples, name, skip_reasons)

    if scan.corrupt:
        notes.append(f"{scan.corrupt} corrupt packet(s) skipped (bad CRC or framing)")
    if scan.parser_errors:
        notes.append(f"pymavlink failed {scan.parser_errors} time(s) on damaged data; "
                     "reading went on")
    if scan.trailing_bytes:
        notes.append(f"the last {scan.trailing_bytes} byte(s) are an incomplete packet "
                     "(truncated log)")
    for reason, n in sorted(skip_reasons.items()):
        notes.append(f"skipped {n} {reason}")
    skipped = Counter({name: sum(n for k, n in skip_reasons.items() if k.startswith(name + ":"))
                       for name in STREAMS})
    counts = Counter({t: n for (s, c, t), n in scan.counts.items() if (s, c) == src})
    others: Counter[str] = Counter()
    for (s, c, _t), n in scan.counts.items():
        if (s, c) != src:
            others[f"{s}:{c}"] += n
    report = LogReport(
        utc_minus_boot_s=_utc_minus_boot(by_type[_SYSTEM_TIME]),
        source=str(p), sysid=src[0], compid=src[1],
        message_counts=MappingProxyType(dict(sorted(counts.items()))),
        other_sources=MappingProxyType(dict(sorted(others.items()))),
        streams=MappingProxyType({n: _stats(out[n]) for n in STREAMS if out[n]}),
        skipped=MappingProxyType(dict(skipped)),
        skip_reasons=MappingProxyType(dict(sorted(skip_reasons.items()))),
        corrupt_packets=scan.corrupt,
        bad_data_reasons=MappingProxyType(dict(scan.bad_data)),
        truncated_tail_bytes=scan.trailing_bytes,
        reboots=len(starts), segments=tuple(segments), kept_segment=kept,
        receive_clock=clock, gps_time_source=gps_time_source, warnings=tuple(notes),
        stream_sources=MappingProxyType({n: n for n in STREAMS if out[n]}),
    )
    log = TelemetryLog(out[ATTITUDE], out[VFR_HUD], out[GPS_RAW_INT], out[GLOBAL_POSITION_INT],
                       report)
    for name in require:
        if not log.stream(name):
            raise MissingStreamError(
                f"{p}: no usable {name} messages from system {src[0]} component {src[1]} "
                f"({counts.get(name, 0)} received)"
            )
    return log
