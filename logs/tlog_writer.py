"""Write simulated autopilot streams as a MAVLink 2 telemetry log (.tlog), as a ground station
records it.

File layout: for every packet, its receive time as an 8-byte big-endian unsigned integer of Unix
microseconds, then the raw MAVLink 2 packet; packets in receive-time order. The autopilot
(``sysid``/``compid``) sends HEARTBEAT (fixed wing, ArduPilot), SYSTEM_TIME, ATTITUDE, VFR_HUD,
GPS_RAW_INT and GLOBAL_POSITION_INT; with ``gcs_heartbeats`` the ground station's own 1 Hz
HEARTBEAT (sysid 255, Mission Planner component) is interleaved too, as Mission Planner logs it,
so readers must filter by system id.

Clocks: sample times of :class:`logs.sim.sensors.SimulatedSensors` are autopilot boot seconds;
``time_boot_ms``/GPS ``time_usec`` carry them, SYSTEM_TIME maps them to Unix time with
``boot_unix_time_s``, and receive stamps are ``boot_unix_time_s`` + receive time.

The bytes depend only on the inputs (no wall clock, no signing). The file is written to a
temporary file in the target directory and renamed, so a crash never leaves a partial log under
the final name.
"""

from __future__ import annotations

import io
import math
import os
import struct
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from logs.sim.sensors import STREAM_ORDER, SimulatedSensors

GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER
DEFAULT_BOOT_UNIX_TIME_S = 1_700_000_000.0
"""2023-11-14T22:13:20Z: a fixed boot time, so logs are reproducible."""
_GCS_HEARTBEAT_PHASE_S = 0.5
_ARDUPLANE_BASE_MODE = (  # armed, in AUTO: what ArduPlane reports flying a mission
    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    | mavlink.MAV_MODE_FLAG_AUTO_ENABLED)
# ties on the radio link are ordered as the simulator queued them; the GCS's own packets last
_STREAM_RANK = {name: i for i, name in enumerate((*STREAM_ORDER, "gcs"))}

_Encode = Callable[[Any], Any]  # MAVLink encoder object -> message


def write_tlog(
    path: str | Path,
    sensors: SimulatedSensors,
    ltp: LocalTangentPlane | None = None,
    boot_unix_time_s: float = DEFAULT_BOOT_UNIX_TIME_S,
    sysid: int = 1,
    compid: int = 1,
    gcs_heartbeats: bool = True,
) -> Path:
    """Write ``sensors`` as a MAVLink 2 tlog at ``path`` (atomically) and return the path.

    ``ltp`` is the map frame the sensors were simulated in; it must equal ``sensors.ltp`` when
    given (lat/lon are already geodetic, so it only guards against mixing frames).
    ``boot_unix_time_s`` is the Unix time of autopilot boot (s). Raises :class:`InputError` for a
    missing directory, bad ids or times, or a frame mismatch.
    """
    out = Path(path)
    if not isinstance(sensors, SimulatedSensors):
        raise InputError(f"tlog {out}: expected SimulatedSensors, got {type(sensors).__name__}")
    if not out.parent.is_dir():
        raise InputError(f"tlog {out}: directory {out.parent} does not exist")
    if ltp is not None and ltp != sensors.ltp:
        raise InputError(f"tlog {out}: sensors were simulated in {sensors.ltp}, not {ltp}")
    if not (math.isfinite(boot_unix_time_s) and boot_unix_time_s >= 0.0):
        raise InputError(f"tlog {out}: boot_unix_time_s {boot_unix_time_s} must be finite and >= 0")
    if not (isinstance(sysid, int) and 1 <= sysid <= 254) or sysid == GCS_SYSID:
        raise InputError(f"tlog {out}: sysid {sysid} must be 1..254 (255 is the ground station)")
    if not (isinstance(compid, int) and 0 <= compid <= 255):
        raise InputError(f"tlog {out}: compid {compid} must be 0..255")
    data = encode_tlog(sensors, boot_unix_time_s, sysid, compid, gcs_heartbeats)
    _write_atomically(out, data)
    return out


def encode_tlog(
    sensors: SimulatedSensors,
    boot_unix_time_s: float = DEFAULT_BOOT_UNIX_TIME_S,
    sysid: int = 1,
    compid: int = 1,
    gcs_heartbeats: bool = True,
) -> bytes:
    """The tlog bytes of :func:`write_tlog` (no file I/O, no argument checks)."""
    boot_us = round(boot_unix_time_s * 1e6)
    entries = _autopilot_entries(sensors, boot_us)
    if gcs_heartbeats and entries:
        first, last = min(e[0] for e in entries), max(e[0] for e in entries)
        k = math.ceil(first - _GCS_HEARTBEAT_PHASE_S)
        while k + _GCS_HEARTBEAT_PHASE_S <= last:
            t = k + _GCS_HEARTBEAT_PHASE_S
            entries.append((t, t, _STREAM_RANK["gcs"], k, _gcs_heartbeat))
            k += 1
    # The radio link is FIFO: receive order == send order (ties broken as in logs.sim.sensors).
    entries.sort(key=lambda e: e[:4])
    buf = io.BytesIO()
    autopilot = mavlink.MAVLink(buf, srcSystem=sysid, srcComponent=compid)
    gcs = mavlink.MAVLink(buf, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
    for rx_s, _send, rank, _index, encode in entries:
        buf.write(struct.pack(">Q", boot_us + round(rx_s * 1e6)))
        mav = gcs if rank == _STREAM_RANK["gcs"] else autopilot
        mav.send(encode(mav))
    return buf.getvalue()


def _gcs_heartbeat(mav: Any) -> Any:
    return mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                mavlink.MAV_STATE_ACTIVE)


def _ms(t_s: float) -> int:
    return round(t_s * 1000.0)


def _autopilot_entries(
    sensors: SimulatedSensors, boot_us: int
) -> list[tuple[float, float, int, int, _Encode]]:
    """(receive s, send s, stream rank, index, encoder) of every autopilot message."""
    entries: list[tuple[float, float, int, int, _Encode]] = []

    def add(stream: str, send_s: list[float], rx_s: Any, encoders: list[_Encode]) -> None:
        rank = _STREAM_RANK[stream]
        for i, (t, rx, enc) in enumerate(zip(send_s, rx_s.tolist(), encoders, strict=True)):
            entries.append((rx, t, rank, i, enc))

    hb = [lambda m: m.heartbeat_encode(mavlink.MAV_TYPE_FIXED_WING,
                                       mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, _ARDUPLANE_BASE_MODE,
                                       mavlink.PLANE_MODE_AUTO, mavlink.MAV_STATE_ACTIVE)
          ] * len(sensors.heartbeat_t_s)
    add("heartbeat", sensors.heartbeat_t_s.tolist(), sensors.heartbeat_rx_s, hb)
    st = sensors.system_time_t_s.tolist()
    add("system_time", st, sensors.system_time_rx_s,
        [_bind(lambda m, t: m.system_time_encode(boot_us + round(t * 1e6), _ms(t)), t) for t in st])
    add("attitude", [a.t_s for a in sensors.attitude], sensors.attitude_rx_s,
        [_bind(lambda m, a: m.attitude_encode(
            _ms(a.t_s), a.roll_rad, a.pitch_rad, a.yaw_rad, a.rollspeed_rps or 0.0,
            a.pitchspeed_rps or 0.0, a.yawspeed_rps or 0.0), a) for a in sensors.attitude])
    throttle = sensors.spec.throttle_pct
    add("air", [a.t_s for a in sensors.air], sensors.air_rx_s,
        [_bind(lambda m, a: m.vfr_hud_encode(
            a.airspeed_eas_mps, a.groundspeed_mps or 0.0,
            int(a.heading_deg) if a.heading_deg is not None else 0, throttle, a.alt_amsl_m,
            a.climb_mps or 0.0), a) for a in sensors.air])
    add("gps", [r.time_usec / 1e6 for r in sensors.gps_raw], sensors.gps_rx_s,
        [_bind(lambda m, r: m.gps_raw_int_encode(
            r.time_usec, r.fix_type, r.lat, r.lon, r.alt, r.eph, r.epv, r.vel, r.cog,
            r.satellites_visible, h_acc=r.h_acc, v_acc=r.v_acc, vel_acc=r.vel_acc), r)
         for r in sensors.gps_raw])
    add("global_position", [g.t_s for g in sensors.global_position], sensors.global_position_rx_s,
        [_bind(lambda m, g: m.global_position_int_encode(
            _ms(g.t_s), round(g.lat_deg * 1e7), round(g.lon_deg * 1e7), round(g.alt_amsl_m * 1e3),
            round(g.relative_alt_m * 1e3), round(g.vel_n_mps * 100), round(g.vel_e_mps * 100),
            round(g.vel_d_mps * 100),
            65535 if g.heading_deg is None else round(g.heading_deg * 100)), g)
         for g in sensors.global_position])
    return entries


def _bind(fn: Callable[[Any, Any], Any], value: Any) -> _Encode:
    """``fn`` with its sample bound now (a closure over a loop variable would see the last one)."""
    return lambda mav: fn(mav, value)


def _write_atomically(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
