"""MAVLink I/O of the autopilot link: connections, the autopilot's clock, decoding, encoding.

Connections (:func:`open_connection`): ``udpin:HOST:PORT`` (listen; replies go to whoever sent),
``udpout:HOST:PORT`` (send to a listening peer; fbnav's 1 Hz HEARTBEAT makes it known there),
``tcp:HOST:PORT`` (client, reconnects) and ``serial:DEVICE[:BAUD]`` (needs pyserial, which is not
a dependency). pymavlink (``mavutil``) provides only the transport; fbnav parses and packs with
its own MAVLink 2 ``ardupilotmega`` objects (one to send: sequence numbers and optional signing;
one to receive: reads v1 and v2), so pymavlink's global protocol auto-switching never applies.
Signing signs what fbnav sends; incoming signatures are not verified.

Decoding (:class:`TelemetryDecoder`): only the autopilot's own ``(sysid, compid)`` is used — the
first HEARTBEAT from a vehicle (not a GCS, onboard computer, gimbal, ADS-B; autopilot not
``MAV_AUTOPILOT_INVALID``) unless given — everything else is counted and ignored. Time base
(``docs/conventions.md``): ATTITUDE, GLOBAL_POSITION_INT and SYSTEM_TIME carry ``time_boot_ms``;
**VFR_HUD has no time field and is stamped with the latest boot time seen** (from those three), so
it is late by up to one ATTITUDE period (50–100 ms). GPS_RAW_INT ``time_usec`` is boot time when
≤ 1e15 µs; Unix time (ArduPilot sends the GPS's UTC) is mapped to boot time through the newest
SYSTEM_TIME pair when that lands within [latest − 2 s, latest + 0.5 s], otherwise (and for 0) the
latest boot time is used. A backward step of ``time_boot_ms`` by more than 1 s is a reboot.
Malformed packets (bad CRC, bad prefix, truncated, parser exceptions), unknown message ids and
samples that fail validation are counted, never raised. Incoming commands (COMMAND_LONG/INT, from
any source) are counted and ignored; only COMMAND_ACK of fbnav's own source-set command is read.

Clock (:class:`BootClock`): the autopilot's boot time *now* is the local monotonic clock plus an
offset; each boot-timed message gives ``boot − local`` (= offset − link latency), and the largest
value over the last :data:`CLOCK_WINDOW_S` is taken (the least delayed message). The local clock
is injectable (:class:`ScaledClock`): with ``scale = X`` it runs X times faster than the wall, so a
test peer streaming X times faster than real time looks real-time to the link.
"""

from __future__ import annotations

import contextlib
import math
import struct
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fusion.errors import InputError, InvalidSampleError
from fusion.rotations import nav_R_body_from_euler
from fusion.types import AirDataSample, AttitudeSample, GlobalPositionSample, GpsSample
from logs.mavlink_fields import gps_sample_from_gps_raw_int

FBNAV_COMPONENT_ID = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
"""fbnav's MAVLink component id (197); its system id is the autopilot's once known (default 1)."""
CLOCK_WINDOW_S = 10.0
UNIX_USEC_THRESHOLD = 1e15
REBOOT_STEP_S = 1.0
MAX_DATAGRAMS_PER_POLL = 256
_NOT_VEHICLE_TYPES = frozenset({mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB,
                                mavlink.MAV_TYPE_CAMERA})
_COMMANDS = frozenset({"COMMAND_LONG", "COMMAND_INT"})


# --------------------------------------------------------------------------------------------------
# Clocks
# --------------------------------------------------------------------------------------------------


class Clock(Protocol):
    """A local monotonic clock in seconds; ``sleep`` waits that many of *its* seconds."""

    scale: float

    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


class ScaledClock:
    """``time.monotonic`` running ``scale`` times faster than the wall (1 = real time)."""

    def __init__(self, scale: float = 1.0) -> None:
        if not (math.isfinite(scale) and 0.01 <= scale <= 1000.0):
            raise InputError(f"--time-scale {scale} must be within 0.01..1000")
        self.scale = float(scale)
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.scale

    def sleep(self, seconds: float) -> None:
        if seconds > 0.0:
            time.sleep(seconds / self.scale)


class BootClock:
    """The autopilot's boot time now, from boot-timed messages and the local clock (module doc)."""

    def __init__(self, window_s: float = CLOCK_WINDOW_S) -> None:
        self.window_s = window_s
        self._samples: deque[tuple[float, float]] = deque()
        self._offset = math.nan
        self._last_now = -math.inf

    @property
    def synchronised(self) -> bool:
        return math.isfinite(self._offset)

    def observe(self, boot_s: float, local_s: float) -> None:
        """A message stamped ``boot_s`` arrived at local time ``local_s``."""
        candidate = boot_s - local_s
        samples = self._samples
        samples.append((local_s, candidate))
        while samples and samples[0][0] < local_s - self.window_s:
            samples.popleft()
        self._offset = max(c for _, c in samples)

    def reset(self) -> None:
        """Forget everything (the autopilot rebooted)."""
        self._samples.clear()
        self._offset = math.nan
        self._last_now = -math.inf

    def now(self, local_s: float) -> float | None:
        """Boot time (s) at local time ``local_s``, never decreasing; ``None`` before any message."""
        if not self.synchronised:
            return None
        self._last_now = max(local_s + self._offset, self._last_now)
        return self._last_now


# --------------------------------------------------------------------------------------------------
# Connections
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LinkStats:
    """Counters of one connection and decoder (read-only snapshot)."""

    received: int
    sent: Counter[str]
    by_type: Counter[str]
    malformed: int
    unknown: int
    other_sources: int
    before_heartbeat: int
    invalid: Counter[str]
    commands_ignored: int
    reboots: int


def parse_url(url: str) -> tuple[str, str, int]:
    """``(kind, host_or_device, port_or_baud)`` of an ``--autopilot`` URL (InputError if bad)."""
    kind, _, rest = url.partition(":")
    if kind in ("udpin", "udpout", "tcp"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise InputError(f"--autopilot {url!r}: expected {kind}:HOST:PORT")
        return kind, host, int(port)
    if kind == "serial":
        device, _, baud = rest.partition(":")
        if not device or (baud and not baud.isdigit()):
            raise InputError(f"--autopilot {url!r}: expected serial:DEVICE[:BAUD]")
        return kind, device, int(baud) if baud else 57600
    raise InputError(f"--autopilot {url!r}: use udpin:, udpout:, tcp: or serial:")


class MavlinkConnection:
    """One MAVLink transport with fbnav's own MAVLink 2 packer and parser (module docstring)."""

    def __init__(self, url: str, *, source_system: int = 1, signing_key: bytes | None = None) -> None:
        kind, where, number = parse_url(url)
        self.url = url
        self._datagrams = kind.startswith("udp")
        from pymavlink import mavutil

        try:
            if kind == "serial":
                self.transport: Any = mavutil.mavlink_connection(where, baud=number, autoreconnect=True)
            elif kind == "tcp":
                self.transport = mavutil.mavlink_connection(f"tcp:{where}:{number}", autoreconnect=True,
                                                            retries=1, reconnect_delay=0.2)
            else:
                self.transport = mavutil.mavlink_connection(f"{kind}:{where}:{number}")
        except ImportError as exc:
            raise InputError(f"--autopilot {url}: {exc.name} is not installed (serial ports need "
                             "pyserial)") from None
        except OSError as exc:
            raise InputError(f"--autopilot {url}: cannot open ({exc.strerror or exc})") from None
        self.out = mavlink.MAVLink(self.transport, srcSystem=source_system,
                                   srcComponent=FBNAV_COMPONENT_ID)
        self._new_parser()
        if signing_key is not None:
            if len(signing_key) != 32:
                raise InputError("MAVLink2 signing key must be 32 bytes")
            sig = self.out.signing
            sig.secret_key, sig.sign_outgoing, sig.link_id = signing_key, True, 1
            sig.timestamp = int((max(time.time(), 1420070400) - 1420070400) * 100_000)
        self.sent: Counter[str] = Counter()
        self.malformed = 0
        self.transport_errors = 0

    def _new_parser(self) -> None:
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True

    @property
    def source_system(self) -> int:
        return int(self.out.srcSystem)

    @source_system.setter
    def source_system(self, sysid: int) -> None:
        self.out.srcSystem = int(sysid)

    def receive(self, max_datagrams: int = MAX_DATAGRAMS_PER_POLL) -> list[Any]:
        """Every message available now (non-blocking); malformed data counted and dropped."""
        out: list[Any] = []
        for _ in range(max_datagrams):
            try:
                data = self.transport.recv(4096)
            except OSError:
                self.transport_errors += 1
                break
            if not data:
                break
            try:
                msgs = self._parser.parse_buffer(bytes(data, "latin-1") if isinstance(data, str)
                                                 else bytes(data))
            except (struct.error, ValueError, IndexError, TypeError, KeyError, UnicodeError,
                    mavlink.MAVError):
                self.malformed += 1
                self._new_parser()
                continue
            for m in msgs or ():
                if m.get_type() == "BAD_DATA":
                    self.malformed += 1
                else:
                    out.append(m)
            if self._datagrams and self._parser.buf_len() > 0:
                self.malformed += 1  # a datagram ends mid-packet: never let it eat the next one
                self._new_parser()
        return out

    def wait(self, timeout_s: float) -> None:
        """Block up to ``timeout_s`` wall seconds for incoming data."""
        if timeout_s > 0.0:
            try:
                self.transport.select(timeout_s)
            except (OSError, ValueError):
                time.sleep(timeout_s)

    def send(self, msg: Any) -> None:
        """Pack (sequence, signature) and write one message; transport errors are counted."""
        try:
            self.out.send(msg)
        except OSError:
            self.transport_errors += 1
            return
        self.sent[msg.get_type()] += 1

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.transport.close()


# --------------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SystemTime:
    """SYSTEM_TIME: Unix time ``unix_s`` (``None`` if the autopilot has none) at boot ``t_s``."""

    t_s: float
    unix_s: float | None


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """The autopilot's HEARTBEAT, received at boot time ``t_s`` (latest boot time seen, or NaN)."""

    t_s: float
    mav_type: int
    autopilot: int
    system_status: int


@dataclass(frozen=True, slots=True)
class GlobalOrigin:
    """GPS_GLOBAL_ORIGIN: the autopilot's EKF origin (degrees, metres AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


@dataclass(frozen=True, slots=True)
class CommandAck:
    """COMMAND_ACK addressed to fbnav."""

    command: int
    result: int


@dataclass(frozen=True, slots=True)
class Reboot:
    """``time_boot_ms`` stepped back from ``previous_s`` to ``t_s``: the autopilot rebooted."""

    t_s: float
    previous_s: float


Decoded = (AttitudeSample | AirDataSample | GpsSample | GlobalPositionSample | SystemTime | Heartbeat
           | GlobalOrigin | CommandAck | Reboot)


@dataclass(slots=True)
class _Counts:
    received: int = 0
    by_type: Counter[str] = field(default_factory=Counter)
    unknown: int = 0
    other_sources: int = 0
    before_heartbeat: int = 0
    invalid: Counter[str] = field(default_factory=Counter)
    commands_ignored: int = 0
    reboots: int = 0


class TelemetryDecoder:
    """Messages of the autopilot -> :mod:`fusion.types` samples on its boot time (module doc).

    ``sysid``/``compid`` fix the autopilot; otherwise the first vehicle HEARTBEAT decides.
    ``own`` is fbnav's ``(sysid, compid)``, used to accept COMMAND_ACKs addressed to it.
    """

    def __init__(self, sysid: int | None = None, compid: int | None = None) -> None:
        self.sysid, self.compid = sysid, compid
        self.latest_boot_s = -math.inf
        self.unix_minus_boot_s: float | None = None
        self.c = _Counts()

    @property
    def locked(self) -> bool:
        return self.sysid is not None and self.compid is not None

    def decode(self, msg: Any) -> list[Decoded]:
        """Samples and events of one message (empty when ignored); never raises for bad content."""
        c = self.c
        c.received += 1
        mtype = msg.get_type()
        if mtype.startswith("UNKNOWN"):
            c.unknown += 1
            return []
        if mtype in _COMMANDS:
            c.commands_ignored += 1
            return []
        src = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
        if not self.locked:
            if mtype == "HEARTBEAT" and self._is_vehicle(msg, src):
                self.sysid, self.compid = src
            else:
                c.before_heartbeat += 1
                return []
        if src != (self.sysid, self.compid):
            c.other_sources += 1
            return []
        c.by_type[mtype] += 1
        try:
            return self._convert(mtype, msg)
        except (InvalidSampleError, ValueError, TypeError, OverflowError, AttributeError) as exc:
            c.invalid[f"{mtype}: {str(exc).split(':')[-1].strip()[:40]}"] += 1
            return []

    def _is_vehicle(self, msg: Any, src: tuple[int, int]) -> bool:
        if self.sysid is not None and src[0] != self.sysid:
            return False
        if self.compid is not None and src[1] != self.compid:
            return False
        return msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.type not in _NOT_VEHICLE_TYPES

    def _boot(self, time_boot_ms: int) -> list[Decoded]:
        """Track the latest boot time; a Reboot event when it steps back by more than 1 s."""
        t = time_boot_ms / 1000.0
        if t < self.latest_boot_s - REBOOT_STEP_S:
            previous = self.latest_boot_s
            self.latest_boot_s, self.unix_minus_boot_s = t, None
            self.c.reboots += 1
            return [Reboot(t, previous)]
        self.latest_boot_s = max(self.latest_boot_s, t)
        return []

    def _convert(self, mtype: str, m: Any) -> list[Decoded]:
        if mtype == "ATTITUDE":
            out = self._boot(m.time_boot_ms)
            return [*out, AttitudeSample(m.time_boot_ms / 1000.0, float(m.roll), float(m.pitch),
                                         float(m.yaw), float(m.rollspeed), float(m.pitchspeed),
                                         float(m.yawspeed))]
        if mtype == "GLOBAL_POSITION_INT":
            out = self._boot(m.time_boot_ms)
            if m.lat == 0 and m.lon == 0:
                return out
            return [*out, GlobalPositionSample(
                m.time_boot_ms / 1000.0, m.lat * 1e-7, m.lon * 1e-7, m.alt / 1000.0,
                m.relative_alt / 1000.0, m.vx / 100.0, m.vy / 100.0, m.vz / 100.0,
                None if m.hdg == 65535 else m.hdg / 100.0)]
        if mtype == "SYSTEM_TIME":
            out = self._boot(m.time_boot_ms)
            t = m.time_boot_ms / 1000.0
            unix = m.time_unix_usec * 1e-6 if m.time_unix_usec > UNIX_USEC_THRESHOLD else None
            if unix is not None:
                self.unix_minus_boot_s = unix - t
            return [*out, SystemTime(t, unix)]
        if mtype == "HEARTBEAT":
            return [Heartbeat(self.latest_boot_s, int(m.type), int(m.autopilot), int(m.system_status))]
        if mtype == "GPS_GLOBAL_ORIGIN":
            return [GlobalOrigin(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude / 1000.0)]
        if mtype == "COMMAND_ACK":
            return [CommandAck(int(m.command), int(m.result))]
        if mtype not in ("VFR_HUD", "GPS_RAW_INT"):
            return []
        if not math.isfinite(self.latest_boot_s):
            self.c.invalid[f"{mtype}: before any boot time"] += 1
            return []
        if mtype == "VFR_HUD":
            return [AirDataSample(self.latest_boot_s, float(m.airspeed), float(m.alt),
                                  float(m.heading), float(m.groundspeed), float(m.climb))]
        return [self._gps(m)]

    def _gps_time(self, time_usec: int) -> float:
        latest = self.latest_boot_s
        if 0 < time_usec <= UNIX_USEC_THRESHOLD:
            return time_usec * 1e-6
        if time_usec > UNIX_USEC_THRESHOLD and self.unix_minus_boot_s is not None:
            t = time_usec * 1e-6 - self.unix_minus_boot_s
            if latest - 2.0 <= t <= latest + 0.5:
                return t
        return latest

    def _gps(self, m: Any) -> GpsSample:
        if not 0 <= m.fix_type <= 8:
            raise ValueError(f"fix_type {m.fix_type} is not a GPS_FIX_TYPE")
        return gps_sample_from_gps_raw_int(m, self._gps_time(int(m.time_usec)))

    def stats(self, connection: MavlinkConnection | None = None) -> LinkStats:
        c = self.c
        return LinkStats(c.received, Counter(connection.sent) if connection else Counter(),
                         Counter(c.by_type), connection.malformed if connection else 0, c.unknown,
                         c.other_sources, c.before_heartbeat, Counter(c.invalid), c.commands_ignored,
                         c.reboots)


# --------------------------------------------------------------------------------------------------
# Encoding (everything fbnav ever sends)
# --------------------------------------------------------------------------------------------------

GPS_INPUT_SATELLITES = 10
"""satellites_visible of GPS_INPUT: a constant (fbnav sees no satellites; ArduPilot wants >= 6)."""
GPS_INPUT_ID = 1
"""GPS_INPUT.gps_id: the second receiver (GPS_TYPE2 = 14)."""
_IGNORE_VERTICAL = (mavlink.GPS_INPUT_IGNORE_FLAG_VDOP | mavlink.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY)


def gps_input_message(
    mav: Any, *, time_usec: int, time_week: int, time_week_ms: int, fix_type: int, lat_deg: float,
    lon_deg: float, alt_amsl_m: float | None, hdop: float, vel_ned_mps: tuple[float, float, float | None],
    speed_accuracy_mps: float, horiz_accuracy_m: float,
    satellites_visible: int = GPS_INPUT_SATELLITES,
) -> Any:
    """GPS_INPUT with velocity **and** speed accuracy; VDOP/vertical accuracy flagged unknown,
    altitude and vertical velocity flagged when ``None``; yaw 0 = not provided."""
    flags = _IGNORE_VERTICAL
    if alt_amsl_m is None:
        flags |= mavlink.GPS_INPUT_IGNORE_FLAG_ALT
    vn, ve, vd = vel_ned_mps
    if vd is None:
        flags |= mavlink.GPS_INPUT_IGNORE_FLAG_VEL_VERT
    return mav.gps_input_encode(
        int(time_usec), GPS_INPUT_ID, flags, int(time_week_ms), int(time_week), int(fix_type),
        round(lat_deg * 1e7), round(lon_deg * 1e7), float(alt_amsl_m or 0.0), float(hdop), 0.0,
        float(vn), float(ve), float(vd or 0.0), float(speed_accuracy_mps), float(horiz_accuracy_m), 0.0,
        int(satellites_visible), 0)


def gps_input_no_fix(mav: Any, *, time_usec: int, time_week: int, time_week_ms: int) -> Any:
    """GPS_INPUT with fix_type 0 (no GPS): what fbnav sends once when it stops."""
    flags = 0xFF
    return mav.gps_input_encode(int(time_usec), GPS_INPUT_ID, flags, int(time_week_ms), int(time_week),
                                0, 0, 0, 0.0, 99.99, 99.99, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0)


def odometry_message(
    mav: Any, *, time_usec: int, frame_id: int, position_m: tuple[float, float, float],
    q_wxyz: tuple[float, float, float, float], velocity_body_mps: tuple[float, float, float],
    pose_covariance: list[float], velocity_covariance: list[float], reset_counter: int, quality: int,
) -> Any:
    """ODOMETRY (child frame body FRD, estimator type VISION); angular rates unknown (NaN)."""
    nan = float("nan")
    return mav.odometry_encode(
        int(time_usec), int(frame_id), mavlink.MAV_FRAME_BODY_FRD, *map(float, position_m),
        [float(v) for v in q_wxyz], *map(float, velocity_body_mps), nan, nan, nan,
        [float(v) for v in pose_covariance], [float(v) for v in velocity_covariance],
        int(reset_counter) % 256, mavlink.MAV_ESTIMATOR_TYPE_VISION, int(quality))


def quaternion_wxyz(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of ``nav_R_body = Rz(yaw) Ry(pitch) Rx(roll)`` (aerospace ZYX)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def odometry_pose_message(
    mav: Any, *, t_s: float, frame_id: int, position_ned_m: tuple[float, float, float],
    attitude: AttitudeSample, yaw_rad: float, vel_ned_mps: tuple[float, float, float], cov_ne: Any,
    height_var: float, attitude_var: float, yaw_var: float, velocity_var: float, reset_counter: int,
    quality: int,
) -> Any:
    """ODOMETRY of an estimate: NED position (m), attitude from the AHRS roll/pitch and the given
    (bias-corrected) yaw, velocity rotated into body FRD, covariances as 6×6 upper triangles
    (pose: N, E, D, roll, pitch, yaw; velocity: the three axes, angular rates NaN = unknown)."""
    R = nav_R_body_from_euler(attitude.roll_rad, attitude.pitch_rad, yaw_rad)
    v_body = R.T @ np.asarray(vel_ned_mps, dtype=float)
    pose = np.zeros((6, 6))
    pose[:2, :2] = cov_ne
    pose[2, 2], pose[3, 3], pose[4, 4], pose[5, 5] = height_var, attitude_var, attitude_var, yaw_var
    vel = np.diag([velocity_var] * 3 + [math.nan] * 3)
    return odometry_message(
        mav, time_usec=round(t_s * 1e6), frame_id=frame_id, position_m=position_ned_m,
        q_wxyz=quaternion_wxyz(attitude.roll_rad, attitude.pitch_rad, yaw_rad),
        velocity_body_mps=(float(v_body[0]), float(v_body[1]), float(v_body[2])),
        pose_covariance=covariance_upper_triangle(pose), velocity_covariance=covariance_upper_triangle(vel),
        reset_counter=reset_counter, quality=quality)


def odometry_failed_message(mav: Any, t_s: float, frame_id: int, reset_counter: int) -> Any:
    """ODOMETRY with ``quality = -1`` (MAVLink: "odometry has failed") and NaN everywhere."""
    nan = math.nan
    return odometry_message(mav, time_usec=round(t_s * 1e6), frame_id=frame_id, position_m=(nan, nan, nan),
                            q_wxyz=(nan, nan, nan, nan), velocity_body_mps=(nan, nan, nan),
                            pose_covariance=[nan] * 21, velocity_covariance=[nan] * 21,
                            reset_counter=reset_counter, quality=-1)


def statustext_message(mav: Any, severity: int, text: str) -> Any:
    """STATUSTEXT (≤ 50 ASCII characters; longer text is cut)."""
    return mav.statustext_encode(int(severity), text.encode("ascii", "replace")[:50])


def set_source_set_message(mav: Any, target_system: int, target_component: int, source_set: int) -> Any:
    """COMMAND_LONG MAV_CMD_SET_EKF_SOURCE_SET (42007) selecting EKF3 source set 1..3."""
    if source_set not in (1, 2, 3):
        raise InputError(f"EKF source set {source_set} must be 1, 2 or 3")
    return mav.command_long_encode(int(target_system), int(target_component),
                                   mavlink.MAV_CMD_SET_EKF_SOURCE_SET, 0, float(source_set),
                                   0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def heartbeat_message(mav: Any) -> Any:
    """fbnav's own HEARTBEAT (onboard controller, no autopilot): lets routers learn its address."""
    return mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                0, 0, mavlink.MAV_STATE_ACTIVE)


def covariance_upper_triangle(matrix6: Any) -> list[float]:
    """The 21 upper-triangle elements (row-major) of a 6×6 covariance, as MAVLink ODOMETRY wants."""
    return [float(matrix6[i][j]) for i in range(6) for j in range(i, 6)]
