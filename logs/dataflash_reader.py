"""Read an ArduPilot DataFlash binary log (.bin) into the same :class:`~logs.flight_log.TelemetryLog`
as :func:`logs.tlog_reader.read_tlog`, so replay and simulate take either.

Parsing is pymavlink's (``mavutil.mavlink_connection(path)`` gives a ``DFReader_binary``; its
FMT records define every other record's name, fields and units, and it scales the fields:
``L`` lat/lon to degrees, ``c``/``C`` centi-units to units). Its diagnostics (skipped bad bytes,
records that fail to unpack) go to stdout/stderr; they are captured and counted here instead.

Time base (``docs/conventions.md``): ``TimeUS`` is the autopilot's boot clock in microseconds, so
``t_s = TimeUS / 1e6`` — the same base as a tlog's ``time_boot_ms``. No fit is needed: every
record used carries TimeUS. GPS week and milliseconds (``GWk``, ``GMS``) give UTC:
``utc = 315964800 + GWk * 604800 + GMS / 1000 - 18`` (GPS epoch 1980-01-06 in Unix seconds;
18 leap seconds since 2017); ``LogReport.utc_minus_boot_s`` is the median of ``utc - t_s`` over
GPS records with ``GWk > 0``.

Stream roles (instance 0 of multi-instance sensors: GPS ``I``, ARSP ``I``, BARO ``I``, XKF1 ``C``):

- attitude    ATT ``Roll``, ``Pitch``, ``Yaw`` (degrees, yaw 0..360) -> radians, yaw wrapped to
  [-pi, pi); no body rates (ATT has none).
- air data    the airspeed sensor ARSP ``Airspeed`` (m/s, equivalent airspeed); without ARSP
  records, CTUN ``As`` (the autopilot's airspeed *estimate*, synthetic without a sensor: reported).
  The altitude AMSL is POS ``Alt`` (the autopilot's AMSL estimate, what VFR_HUD.alt carries in a
  tlog) nearest in time to the sample (within 1 s), else BARO ``Alt`` (relative to the baro's zero) +
  ORGN ``Alt`` (EKF origin, AMSL). Ground speed from the nearest GPS ``Spd`` (within 1 s).
- GPS         GPS ``Status`` (= MAVLink GPS_FIX_TYPE), ``Lat``/``Lng`` (deg), ``Alt`` (m AMSL),
  ``HDop`` (99.99 = unknown), ``NSats``, velocity from ``Spd`` (m/s) along ``GCrs`` (deg) with a
  2D fix or better; ``h_acc`` from the GPA record of the same TimeUS and instance (``HAcc`` m;
  0 or 655.35 = unknown). Lat/lon 0/0 is "no position yet" and skipped.
- global position  POS (lat, lon, AMSL alt, ``RelHomeAlt``) with the EKF velocity of the nearest
  XKF1 (core 0, ``VN``/``VE``/``VD``) within 0.5 s; without it the record is skipped.

Reboots: a backward step of TimeUS by more than 1 s that the next records confirm starts a new
segment; the longest is kept (reported). DataFlash records carry no checksum, so a corrupted
TimeUS shows as an isolated jump (backwards, or forwards by more than 60 s) that the next records
do not follow: such records are skipped as corrupt. Corrupt bytes between records are skipped by
pymavlink's resynchronisation on the record header and counted (``corrupt_packets`` counts the
skipped runs, ``bad_data_reasons`` the bytes); a truncated last record is counted as trailing
bytes; records whose values fail validation are skipped per stream with a reason. Nothing about
damage raises.

What the log lacks is reported in ``LogReport.warnings``: no airspeed sensor, no air data at all,
low rates (< 4 Hz) and gaps (> 2 s), another vehicle type than ArduPlane, a vehicle that never
moved. ``require=`` turns a missing stream into one :class:`~fusion.errors.MissingStreamError`
naming it in DataFlash terms.
"""

from __future__ import annotations

import bisect
import contextlib
import io
import math
import os
import re
import struct
import sys
import tempfile
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from fusion.errors import InputError, InvalidSampleError, MissingStreamError
from fusion.rotations import wrap_pi
from fusion.types import AirDataSample, AttitudeSample, GlobalPositionSample, GpsSample
from logs.flight_log import (
    ATTITUDE,
    GLOBAL_POSITION_INT,
    GPS_RAW_INT,
    STREAMS,
    VFR_HUD,
    LogReport,
    TelemetryLog,
    check_stream_names,
    sorted_unique,
    stream_stats,
)

WANTED = frozenset({"ATT", "ARSP", "BARO", "CTUN", "GPS", "GPA", "POS", "XKF1", "ORGN",
                    "MSG", "VER"})
GPS_EPOCH_UNIX_S = 315964800.0
GPS_LEAP_S = 18.0
REBOOT_STEP_S = 1.0
MAX_FORWARD_JUMP_S = 60.0
CONFIRM = 3
HOLD_S = 1.0
VELOCITY_HOLD_S = 0.5
LOW_RATE_HZ = 4.0
GAP_S = 2.0
HDOP_UNKNOWN = 99.99
HACC_UNKNOWN = 655.35
SOURCES = {ATTITUDE: "ATT", VFR_HUD: "ARSP + POS/BARO altitude", GPS_RAW_INT: "GPS + GPA",
           GLOBAL_POSITION_INT: "POS + XKF1 velocity"}
MISSING = {
    ATTITUDE: "no usable ATT records (attitude)",
    VFR_HUD: "no usable air data: needs ARSP airspeed (or CTUN.As) and an altitude (POS, or "
             "BARO with ORGN)",
    GPS_RAW_INT: "no usable GPS records (instance 0 with a position)",
    GLOBAL_POSITION_INT: "no usable POS records (with an XKF1 velocity)",
}


@dataclass(slots=True)
class _Raw:
    seq: int
    kind: str
    t_s: float
    msg: Any


@dataclass(slots=True)
class _Scan:
    raws: list[_Raw]
    counts: Counter[str]
    texts: list[str]
    skipped_runs: int
    skipped_bytes: int
    unpack_failures: int
    trailing_bytes: int


class _SkipError(Exception):
    """A record that is not usable; the message is the reason."""


@contextlib.contextmanager
def _captured_output(out: io.StringIO) -> Iterator[None]:
    """Collect pymavlink's Python prints in ``out``; silence its C indexer's (file descriptors 1, 2)."""
    sys.stdout.flush()
    sys.stderr.flush()
    with tempfile.TemporaryFile() as sink:
        saved = [os.dup(1), os.dup(2)]
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
                yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def _scan(path: Path) -> _Scan:
    from pymavlink import mavutil  # heavy import, only when a log is read

    out = io.StringIO()
    raws: list[_Raw] = []
    counts: Counter[str] = Counter()
    texts: list[str] = []
    last_end = 0
    with _captured_output(out):
        try:
            conn = mavutil.mavlink_connection(str(path))
        except OSError as exc:
            raise InputError(f"{path}: cannot open DataFlash log ({exc.strerror})") from None
        except Exception as exc:  # noqa: BLE001 - pymavlink fails in assorted ways on junk
            raise InputError(f"{path}: not a readable DataFlash log ({exc})") from None
        try:
            seq = 0
            while True:
                try:
                    msg = conn.recv_msg()
                except (struct.error, ValueError, IndexError, KeyError, TypeError,
                        UnicodeError, RecursionError):
                    break  # pymavlink gave up on damaged bytes: keep what was read
                if msg is None:
                    break
                last_end = int(conn.offset)
                kind = msg.get_type()
                counts[kind] += 1
                if kind in ("MSG", "VER"):
                    texts.append(str(getattr(msg, "Message", getattr(msg, "FWS", ""))))
                elif kind in WANTED:
                    t_us = getattr(msg, "TimeUS", None)
                    if t_us is not None:
                        raws.append(_Raw(seq, kind, float(t_us) * 1e-6, msg))
                seq += 1
            size = int(conn.data_len)
        finally:
            conn.close()
    log = out.getvalue()
    skipped = [int(n) for n in re.findall(r"Skipped (\d+) bad bytes", log)]
    return _Scan(raws, counts, texts, len(skipped), sum(skipped),
                 len(re.findall(r"Failed to parse", log)), max(size - last_end, 0))


def _segments(times: Sequence[float]) -> tuple[list[int], int]:
    """Boot segment index per record (-1: corrupt time) and the number of reboots (module doc)."""
    seg_of: list[int] = []
    seg, ref = 0, -math.inf
    n = len(times)

    def fits(t: float, base: float) -> bool:
        return base - REBOOT_STEP_S <= t <= base + MAX_FORWARD_JUMP_S

    for i, t in enumerate(times):
        if not math.isfinite(t) or t < 0.0:
            seg_of.append(-1)
            continue
        if ref == -math.inf or fits(t, ref):
            ref = max(ref, t)
            seg_of.append(seg)
            continue
        ahead = [times[j] for j in range(i + 1, min(i + 1 + CONFIRM, n))]
        if len(ahead) == CONFIRM and all(fits(a, t) for a in ahead) and not any(
                fits(a, ref) for a in ahead):
            if t < ref:
                seg += 1  # a reboot: the clock restarted
            ref = t
            seg_of.append(seg)
        else:
            seg_of.append(-1)
    return seg_of, seg


class _Held:
    """The value of a series nearest in time to ``t`` (within ``hold_s``; ties: the earlier)."""

    def __init__(self, items: Sequence[tuple[float, Any]], hold_s: float) -> None:
        items = sorted(items, key=lambda kv: kv[0])
        self.t = [kv[0] for kv in items]
        self.v = [kv[1] for kv in items]
        self.hold_s = hold_s

    def at(self, t_s: float) -> Any:
        k = bisect.bisect_right(self.t, t_s)
        best = min((j for j in (k - 1, k) if 0 <= j < len(self.t)),
                   key=lambda j: (abs(self.t[j] - t_s), j), default=None)
        if best is None or abs(self.t[best] - t_s) > self.hold_s:
            return None
        return self.v[best]

    def __bool__(self) -> bool:
        return bool(self.t)


def _instance(m: Any, field_name: str = "I") -> int:
    return int(getattr(m, field_name, 0) or 0)


def _attitude(r: _Raw) -> AttitudeSample:
    m = r.msg
    return AttitudeSample(r.t_s, math.radians(m.Roll), math.radians(m.Pitch),
                          wrap_pi(math.radians(m.Yaw)))


def _gps(r: _Raw, gpa: dict[tuple[int, int], Any]) -> GpsSample:
    m = r.msg
    if m.Lat == 0 and m.Lng == 0:
        raise _SkipError("lat/lon unknown (0, 0)")
    fix = int(m.Status)
    vel_n = vel_e = None
    if fix >= 2:
        crs = math.radians(float(m.GCrs))
        vel_n, vel_e = float(m.Spd) * math.cos(crs), float(m.Spd) * math.sin(crs)
    acc = gpa.get((_instance(m), int(m.TimeUS)))
    h_acc = float(acc.HAcc) if acc is not None else 0.0
    hdop = float(m.HDop)
    return GpsSample(r.t_s, float(m.Lat), float(m.Lng), float(m.Alt), fix,
                     h_acc_m=h_acc if 0.0 < h_acc < HACC_UNKNOWN - 0.005 else None,
                     hdop=hdop if 0.0 < hdop < HDOP_UNKNOWN - 0.005 else None,
                     vel_n_mps=vel_n, vel_e_mps=vel_e, satellites_visible=int(m.NSats))


def _utc_minus_boot(gps: Sequence[_Raw]) -> float | None:
    d = [GPS_EPOCH_UNIX_S + m.msg.GWk * 604800.0 + m.msg.GMS / 1000.0 - GPS_LEAP_S - m.t_s
         for m in gps if getattr(m.msg, "GWk", 0) > 0]
    return float(np.median(d)) if d else None


def _vehicle(texts: Sequence[str]) -> str:
    for t in texts:
        if re.match(r"Ardu\w+|Rover|Blimp|AntennaTracker|ArduSub", t):
            return t.strip()
    return ""


def read_dataflash(path: str | Path, *, require: Sequence[str] = ()) -> TelemetryLog:
    """Read the DataFlash log ``path`` into a :class:`TelemetryLog` (rules: module docstring).

    ``require`` names stream roles (``"ATTITUDE"``, ``"VFR_HUD"``, ``"GPS_RAW_INT"``,
    ``"GLOBAL_POSITION_INT"``) that must have samples, else MissingStreamError naming the missing
    DataFlash records. A missing file or one pymavlink cannot open raises InputError.
    """
    p = Path(path)
    check_stream_names(require, "read_dataflash")
    if not p.is_file():
        raise InputError(f"{p}: DataFlash log not found")
    scan = _scan(p)
    if not scan.counts:
        raise InputError(f"{p}: no DataFlash records found (not a DataFlash log?)")
    notes: list[str] = []
    skip: Counter[str] = Counter()

    seg_of, reboots = _segments([r.t_s for r in scan.raws])
    corrupt_time = sum(1 for s in seg_of if s < 0)
    spans: dict[int, list[float]] = defaultdict(list)
    for r, s in zip(scan.raws, seg_of, strict=True):
        if s >= 0:
            spans[s].append(r.t_s)
    segments = [(min(spans[k]), max(spans[k])) if spans[k] else (math.nan, math.nan)
                for k in range(reboots + 1)]
    lengths = [b - a if math.isfinite(a) else -1.0 for a, b in segments]
    kept = int(np.argmax(lengths)) if lengths else 0
    if reboots:
        notes.append(f"TimeUS steps backwards {reboots} time(s) (autopilot reboot): kept segment "
                     f"{kept} ({segments[kept][0]:.1f}-{segments[kept][1]:.1f} s boot)")
    by_kind: dict[str, list[_Raw]] = defaultdict(list)
    for r, s in zip(scan.raws, seg_of, strict=True):
        if s == kept:
            by_kind[r.kind].append(r)

    gps_raw = [r for r in by_kind["GPS"] if _instance(r.msg) == 0]
    gpa = {(_instance(r.msg), int(r.msg.TimeUS)): r.msg for r in by_kind["GPA"]}
    pos_alt = _Held([(r.t_s, float(r.msg.Alt)) for r in by_kind["POS"]], HOLD_S)
    origin = next((float(r.msg.Alt) for r in by_kind["ORGN"]
                   if int(getattr(r.msg, "Type", 0)) == 0), None)
    gps_speed = _Held([(r.t_s, float(r.msg.Spd)) for r in gps_raw if r.msg.Status >= 2], HOLD_S)
    baro = _Held([(r.t_s, float(r.msg.Alt)) for r in by_kind["BARO"]
                  if _instance(r.msg) == 0], HOLD_S)
    velocity = _Held([(r.t_s, (float(r.msg.VN), float(r.msg.VE), float(r.msg.VD)))
                      for r in by_kind["XKF1"] if _instance(r.msg, "C") == 0], VELOCITY_HOLD_S)

    air_src = "ARSP"
    air_raw = [r for r in by_kind["ARSP"] if _instance(r.msg) == 0]
    if not air_raw:
        air_raw = by_kind["CTUN"]
        air_src = "CTUN.As"
        if air_raw:
            notes.append("no airspeed sensor (no ARSP records): air data uses CTUN.As, the "
                         "autopilot's airspeed estimate (synthetic without a sensor)")
        else:
            notes.append("no airspeed at all (neither ARSP nor CTUN records): no air data")

    def altitude(t_s: float) -> float:
        alt = pos_alt.at(t_s)
        if alt is not None:
            return float(alt)
        b = baro.at(t_s)
        if b is not None and origin is not None:
            return float(b) + origin
        raise _SkipError("no altitude (POS, or BARO with ORGN) within 1 s")

    def air(r: _Raw) -> AirDataSample:
        m = r.msg
        speed = float(m.Airspeed) if air_src == "ARSP" else float(
            getattr(m, "As", getattr(m, "Aspd", math.nan)))
        return AirDataSample(r.t_s, speed, altitude(r.t_s), None, gps_speed.at(r.t_s), None)

    def global_position(r: _Raw) -> GlobalPositionSample:
        m = r.msg
        if m.Lat == 0 and m.Lng == 0:
            raise _SkipError("lat/lon unknown (0, 0)")
        v = velocity.at(r.t_s)
        if v is None:
            raise _SkipError("no XKF1 velocity within 0.5 s")
        return GlobalPositionSample(r.t_s, float(m.Lat), float(m.Lng), float(m.Alt),
                                    float(m.RelHomeAlt), v[0], v[1], v[2], None)

    jobs: dict[str, tuple[list[_Raw], Callable[[_Raw], Any]]] = {
        ATTITUDE: (by_kind["ATT"], _attitude),
        VFR_HUD: (air_raw, air),
        GPS_RAW_INT: (gps_raw, lambda r: _gps(r, gpa)),
        GLOBAL_POSITION_INT: (by_kind["POS"], global_position),
    }
    out: dict[str, tuple[Any, ...]] = {}
    for name, (raws, convert) in jobs.items():
        samples = []
        for r in raws:
            try:
                samples.append(convert(r))
            except _SkipError as why:
                skip[f"{name}: {why}"] += 1
            except (InvalidSampleError, ValueError, TypeError, OverflowError,
                    AttributeError) as exc:
                skip[f"{name}: invalid ({str(exc).split(':')[-1].strip()[:50]})"] += 1
        out[name] = sorted_unique(samples, name, skip)

    streams = {n: stream_stats(out[n]) for n in STREAMS if out[n]}
    _lacks(notes, scan, streams, out, corrupt_time)
    for reason, n in sorted(skip.items()):
        notes.append(f"skipped {n} {reason}")
    sources = dict(SOURCES)
    sources[VFR_HUD] = f"{air_src} + POS/BARO altitude"
    report = LogReport(
        source=str(p), sysid=0, compid=0,
        message_counts=MappingProxyType(dict(sorted(scan.counts.items()))),
        streams=MappingProxyType(streams),
        skipped=MappingProxyType({n: sum(v for k, v in skip.items() if k.startswith(n + ":"))
                                  for n in STREAMS}),
        skip_reasons=MappingProxyType(dict(sorted(skip.items()))),
        corrupt_packets=scan.skipped_runs + scan.unpack_failures + corrupt_time,
        bad_data_reasons=MappingProxyType({"skipped bytes": scan.skipped_bytes,
                                           "records that failed to unpack": scan.unpack_failures,
                                           "records with a corrupt TimeUS": corrupt_time}),
        truncated_tail_bytes=scan.trailing_bytes, reboots=reboots, segments=tuple(segments),
        kept_segment=kept, gps_time_source="TimeUS (boot time); GPS week/ms gives UTC",
        warnings=tuple(notes), log_format="dataflash",
        stream_sources=MappingProxyType({n: sources[n] for n in STREAMS if out[n]}),
        vehicle=_vehicle(scan.texts), utc_minus_boot_s=_utc_minus_boot(gps_raw),
    )
    log = TelemetryLog(out[ATTITUDE], out[VFR_HUD], out[GPS_RAW_INT], out[GLOBAL_POSITION_INT],
                       report)
    for name in require:
        if not log.stream(name):
            raise MissingStreamError(f"{p}: {MISSING[name]}")
    return log


def _lacks(notes: list[str], scan: _Scan, streams: dict[str, Any], out: dict[str, Any],
           corrupt_time: int) -> None:
    """Warnings for what the log lacks or what was damaged (module docstring)."""
    if scan.skipped_runs:
        notes.append(f"{scan.skipped_bytes} corrupt byte(s) in {scan.skipped_runs} run(s) skipped "
                     "(no record header)")
    if scan.unpack_failures:
        notes.append(f"{scan.unpack_failures} corrupt record(s) failed to unpack and were skipped")
    if corrupt_time:
        notes.append(f"{corrupt_time} corrupt record(s) with an implausible TimeUS skipped")
    if scan.trailing_bytes:
        notes.append(f"the last {scan.trailing_bytes} byte(s) are an incomplete record "
                     "(truncated log)")
    vehicle = _vehicle(scan.texts)
    if vehicle and not vehicle.startswith("ArduPlane"):
        notes.append(f"vehicle is {vehicle.split()[0]}, not a fixed-wing ArduPlane: airspeed "
                     "dead reckoning assumes a fixed wing")
    for name, s in streams.items():
        if s.rate_hz < LOW_RATE_HZ:
            notes.append(f"{name} ({SOURCES[name].split()[0]}) at {s.rate_hz:.1f} Hz: low rate")
        if s.max_gap_s > GAP_S:
            notes.append(f"{name} ({SOURCES[name].split()[0]}) has gaps up to {s.max_gap_s:.1f} s")
    for name in STREAMS:
        if not out[name]:
            notes.append(f"{name}: {MISSING[name]}")
    speeds = [g.vel_n_mps ** 2 + g.vel_e_mps ** 2 for g in out[GPS_RAW_INT]
              if g.vel_n_mps is not None and g.vel_e_mps is not None]
    if speeds and max(speeds) < 1.0:
        notes.append("GPS speed never exceeds 1 m/s: the vehicle did not move (a ground log)")
