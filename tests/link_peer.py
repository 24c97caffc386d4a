"""Test helpers for the autopilot link: a MAVLink "autopilot" peer on 127.0.0.1 and what it saw.

:class:`FakeAutopilot` is a separate process that streams simulated telemetry (``SimulatedSensors``) over UDP
as ArduPilot would (sysid 1, compid 1: HEARTBEAT, SYSTEM_TIME, ATTITUDE, VFR_HUD, GPS_RAW_INT,
GLOBAL_POSITION_INT, optionally GPS_GLOBAL_ORIGIN) at ``scale`` × real time, can go silent, mix in
malformed packets, foreign systems and GCS commands, models the extnav source-set switch (it ACKs
MAV_CMD_SET_EKF_SOURCE_SET) and decodes everything fbnav sends. :func:`run_link` runs a
:class:`logs.link.Link` against it until the stream ends. Truth is known to test code only (a
``truth_ne(t_s) -> (north_m, east_m)`` callable in the link's map frame), never to the link.
"""

from __future__ import annotations

import math
import multiprocessing
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

if TYPE_CHECKING:  # the autopilot process imports this module: keep its imports light
    from fusion.config import FbnavConfig
    from fusion.geodesy import LocalTangentPlane
    from fusion.localizer import Localizer
    from logs.sim.sensors import GpsRawInt, SimulatedSensors
    from vision.maps.base import GeoMap

FBNAV_COMPONENT_ID = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY

BOOT_UNIX_S = 1_700_000_000.0
"""The fake autopilot's SYSTEM_TIME: Unix time at boot."""
TruthNE = Callable[[float], tuple[float, float]]
POSITION_TYPES = ("GPS_INPUT", "ODOMETRY", "COMMAND_LONG", "COMMAND_INT", "SET_MODE",
                  "MISSION_ITEM_INT")
ALLOWED_TYPES = {"ardupilot-gps": {"GPS_INPUT", "HEARTBEAT", "STATUSTEXT"},
                 "ardupilot-extnav": {"ODOMETRY", "COMMAND_LONG", "HEARTBEAT", "STATUSTEXT"},
                 "px4": {"ODOMETRY", "HEARTBEAT", "STATUSTEXT"}}


@dataclass
class Received:
    t_s: float  # autopilot boot time when it arrived
    msg: Any


@dataclass
class Peer:
    """What the test autopilot saw and how its switching model reacted."""

    received: list[Received] = field(default_factory=list)
    source_set: list[tuple[float, int]] = field(default_factory=list)
    errors: list[BaseException] = field(default_factory=list)

    def of(self, mtype: str) -> list[Received]:
        return [r for r in self.received if r.msg.get_type() == mtype]

    def texts(self) -> list[tuple[float, str]]:
        return [(r.t_s, r.msg.text) for r in self.of("STATUSTEXT")]


def walk_off(ltp: LocalTangentPlane, onset_s: float, speed_mps: float) -> Callable[[GpsRawInt], GpsRawInt]:
    """A spoofer dragging GPS east at ``speed_mps`` from ``onset_s`` (position and velocity),
    the fix staying 3D."""
    def mutate(raw: GpsRawInt) -> GpsRawInt:
        t = raw.time_usec / 1e6
        if t < onset_s or raw.fix_type < 3:
            return raw
        n, e, _ = ltp.ned_from_geodetic(raw.lat / 1e7, raw.lon / 1e7, raw.alt / 1e3)
        lat, lon, _ = ltp.geodetic_from_ned(float(n), float(e) + speed_mps * (t - onset_s),
                                             -(raw.alt / 1e3 - ltp.h0_m))
        cog = math.radians(raw.cog / 100.0)
        vn, ve = raw.vel / 100 * math.cos(cog), raw.vel / 100 * math.sin(cog) + speed_mps
        return replace(raw, lat=round(float(lat) * 1e7), lon=round(float(lon) * 1e7),
                       vel=round(math.hypot(vn, ve) * 100),
                       cog=round(math.degrees(math.atan2(ve, vn)) % 360 * 100) % 36000)
    return mutate


@dataclass(frozen=True)
class PeerScript:
    """Everything the autopilot process does, precomputed (picklable): packed datagrams at boot
    times, garbage bursts, a silent window, the end time, the clock scale and the sockets."""

    entries: list[tuple[float, bytes]]
    garbage: list[tuple[float, list[bytes]]]
    silent: tuple[float, float] | None
    end_s: float
    scale: float
    port: int
    dest_port: int | None


def _peer_main(script: PeerScript, stop: Any, ready: Any, go: Any, out: Any) -> None:
    """The autopilot process: once ``go`` is set, stream ``script``, record every datagram fbnav
    sends (with the boot time it arrived), ACK the extnav source-set command; send the record back
    through ``out``."""
    import select  # noqa: PLC0415 (the child imports as little as possible)

    received: list[tuple[float, bytes]] = []
    source_set: list[tuple[float, int]] = []
    error = ""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", script.port))
        sock.setblocking(False)
        dest = ("127.0.0.1", script.dest_port) if script.dest_port else None
        ready.set()
        while not go.wait(0.05):
            if stop.is_set():
                break
        t0, wall0 = script.entries[0][0], time.monotonic()
        i = g = 0
        while not stop.is_set():
            now = t0 + (time.monotonic() - wall0) * script.scale
            if now > script.end_s:
                break
            quiet = script.silent is not None and script.silent[0] <= now < script.silent[1]
            while i < len(script.entries) and script.entries[i][0] <= now:
                if not quiet and dest is not None:
                    sock.sendto(script.entries[i][1], dest)
                i += 1
            while g < len(script.garbage) and script.garbage[g][0] <= now:
                if not quiet and dest is not None:
                    for data in script.garbage[g][1]:
                        sock.sendto(data, dest)
                g += 1
            nxt = script.entries[i][0] if i < len(script.entries) else script.end_s
            wait = min(max((nxt - now) / script.scale, 0.0), 0.005)
            if select.select([sock], [], [], wait)[0]:
                while True:
                    try:
                        data, addr = sock.recvfrom(4096)
                    except BlockingIOError:
                        break
                    at = t0 + (time.monotonic() - wall0) * script.scale
                    dest = dest or addr
                    received.append((at, data))
                    for msg in parser.parse_buffer(data) or ():
                        if (msg.get_type() == "COMMAND_LONG"
                                and msg.command == mavlink.MAV_CMD_SET_EKF_SOURCE_SET):
                            source_set.append((at, int(msg.param1)))
                            ack = mav.command_ack_encode(msg.command, mavlink.MAV_RESULT_ACCEPTED)
                            sock.sendto(ack.pack(mav), addr)
    except BaseException as exc:  # noqa: BLE001 (reported to the test)
        error = repr(exc)
    finally:
        sock.close()
        out.send((received, source_set, error))
        out.close()


class FakeAutopilot:
    """A test autopilot **process** streaming ``sensors`` as ArduPilot would (sysid 1, compid 1)
    at ``scale`` × real time over UDP on 127.0.0.1 (a separate process, so its timing does not
    compete with the link for the interpreter lock).

    ``link_port``: send to fbnav listening there (fbnav ``udpin``); else fbnav connects to
    :attr:`port` (``udpout``) and is answered at the address its first datagram came from.
    ``origin``: also send GPS_GLOBAL_ORIGIN (that plane's origin) with every HEARTBEAT.
    ``garbage_every_s``: random bytes, a bad CRC, a truncated packet, a NaN ATTITUDE, a foreign
    system's ATTITUDE and a GCS arm command. After :meth:`finish`, :attr:`peer` holds everything
    fbnav sent, decoded, stamped with the autopilot boot time it arrived at.
    """

    def __init__(self, sensors: SimulatedSensors, end_s: float, *, scale: float,
                 link_port: int | None = None, gps_mutator: Any = None,
                 silent: tuple[float, float] | None = None, garbage_every_s: float | None = None,
                 origin: LocalTangentPlane | None = None) -> None:
        self.port = free_udp_port()
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        entries = [(t, m.pack(self.mav)) for t, _, m in _schedule(self.mav, sensors, gps_mutator, origin)]
        garbage = []
        if garbage_every_s:
            rng = np.random.default_rng(3)
            t = entries[0][0] + garbage_every_s
            while t < end_s:
                garbage.append((t, _garbage(self.mav, rng, t)))
                t += garbage_every_s
        self.script = PeerScript(entries, garbage, silent, end_s, scale, self.port, link_port)
        ctx = multiprocessing.get_context("spawn")
        self._stop, self._ready, self._go = ctx.Event(), ctx.Event(), ctx.Event()
        self._rx, tx = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_peer_main, args=(self.script, self._stop, self._ready, self._go, tx),
                                 daemon=True, name="fake-autopilot")
        self._tx = tx
        self.peer = Peer()
        self._result: tuple[list[tuple[float, bytes]], list[tuple[float, int]], str] | None = None

    def start(self, timeout_s: float = 60.0, hold: bool = False) -> None:
        """Start the process and wait until its socket is bound; it streams at once, or (``hold``)
        when :meth:`release` is called."""
        self._proc.start()
        self._tx.close()
        if not self._ready.wait(timeout_s):
            raise RuntimeError("the fake autopilot process did not start")
        if not hold:
            self.release()

    def release(self) -> None:
        """Start streaming (boot time runs from the first scheduled message from now on)."""
        self._go.set()

    def wait_done(self, timeout_s: float) -> bool:
        """True once the process has streamed everything (or stopped)."""
        return bool(self._rx.poll(timeout_s))

    def finish(self, timeout_s: float = 30.0) -> Peer:
        """Stop the process, collect and decode what it received (idempotent)."""
        if self._result is None and self._proc.pid is not None:
            self._stop.set()
            if self._rx.poll(timeout_s):
                self._result = self._rx.recv()
            self._proc.join(timeout_s)
            if self._result is None:
                self._proc.kill()
                self.peer.errors.append(RuntimeError("the fake autopilot process sent no result"))
                return self.peer
            received, self.peer.source_set, error = self._result
            if error:
                self.peer.errors.append(RuntimeError(error))
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            for at, data in received:
                for msg in parser.parse_buffer(data) or ():
                    if msg.get_type() != "BAD_DATA":
                        self.peer.received.append(Received(at, msg))
        return self.peer


def _schedule(m: Any, s: SimulatedSensors, mutate: Any,
              origin: LocalTangentPlane | None) -> list[tuple[float, int, Any]]:
    out: list[tuple[float, int, Any]] = []
    for t in s.heartbeat_t_s.tolist():
        out.append((t, 0, m.heartbeat_encode(mavlink.MAV_TYPE_FIXED_WING,
                                             mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 217, 10, 4)))
        if origin is not None:
            out.append((t, 0, m.gps_global_origin_encode(round(origin.lat0_deg * 1e7),
                                                         round(origin.lon0_deg * 1e7),
                                                         round(origin.h0_m * 1e3))))
    for t in s.system_time_t_s.tolist():
        out.append((t, 1, m.system_time_encode(round((BOOT_UNIX_S + t) * 1e6), round(t * 1e3))))
    for a in s.attitude:
        out.append((a.t_s, 2, m.attitude_encode(round(a.t_s * 1e3), a.roll_rad, a.pitch_rad,
                                                a.yaw_rad, a.rollspeed_rps or 0.0,
                                                a.pitchspeed_rps or 0.0, a.yawspeed_rps or 0.0)))
    for h in s.air:
        out.append((h.t_s, 3, m.vfr_hud_encode(h.airspeed_eas_mps, h.groundspeed_mps or 0.0,
                                               int(h.heading_deg or 0), 55, h.alt_amsl_m,
                                               h.climb_mps or 0.0)))
    for r in s.gps_raw:
        r = mutate(r) if mutate else r
        out.append((r.time_usec / 1e6, 4, m.gps_raw_int_encode(
            r.time_usec, r.fix_type, r.lat, r.lon, r.alt, r.eph, r.epv, r.vel, r.cog,
            r.satellites_visible, h_acc=r.h_acc, v_acc=r.v_acc, vel_acc=r.vel_acc)))
    for g in s.global_position:
        out.append((g.t_s, 5, m.global_position_int_encode(
            round(g.t_s * 1e3), round(g.lat_deg * 1e7), round(g.lon_deg * 1e7),
            round(g.alt_amsl_m * 1e3), round(g.relative_alt_m * 1e3), round(g.vel_n_mps * 100),
            round(g.vel_e_mps * 100), round(g.vel_d_mps * 100), 0)))
    out.sort(key=lambda e: (e[0], e[1]))
    return out


def _garbage(mav: Any, rng: np.random.Generator, t: float) -> list[bytes]:
    other = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    good = mav.attitude_encode(round(t * 1e3), 0.1, 0.0, 0.0, 0, 0, 0).pack(mav)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    nan = mav.attitude_encode(round(t * 1e3), float("nan"), 0.0, 0.0, 0, 0, 0).pack(mav)
    return [rng.integers(0, 256, 40, dtype=np.uint8).tobytes(), bytes(bad_crc), good[:9], nan,
            other.attitude_encode(round(t * 1e3), 3.0, 1.0, 1.0, 0, 0, 0).pack(other),
            gcs.command_long_encode(1, FBNAV_COMPONENT_ID, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                    0, 1, 0, 0, 0, 0, 0, 0).pack(gcs)]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Run:
    """A finished run: what the peer received, the link (counts, stats), its frame feeder, and the
    wall and CPU time (this process: link, frame worker, localiser) the run took."""

    peer: Peer
    link: Any
    feeder: Any
    wall_s: float
    cpu_s: float


def run_link(config: FbnavConfig, sensors: SimulatedSensors, frames: Any, localizer: Localizer,
             ltp: LocalTangentPlane, ground_elevation_amsl_m: float, *, end_s: float, scale: float,
             udpin: bool = True, frames_until_s: float = math.inf, camera: Any = None,
             recorder: Any = None, **peer_kw: Any) -> Run:
    """Run a :class:`logs.link.Link` in this thread against a :class:`FakeAutopilot` process until
    ``end_s`` (boot seconds); ``frames`` (a :class:`logs.video.FrameSource`) are released at their
    capture time, none after ``frames_until_s``. ``camera`` (the frames' camera model) turns on the
    link's visual odometry, ``recorder`` (an MCAP recorder) its recording."""
    from logs import mavlink_link as ml  # noqa: PLC0415 (the autopilot process must not import these)
    from logs.link import Link  # noqa: PLC0415
    from logs.link_frames import TimedFrameFeeder  # noqa: PLC0415

    port = free_udp_port() if udpin else None
    ap = FakeAutopilot(sensors, end_s, scale=scale, link_port=port, **peer_kw)
    url = f"udpin:127.0.0.1:{port}" if udpin else f"udpout:127.0.0.1:{ap.port}"
    conn = ml.MavlinkConnection(url)
    link = Link(config, conn, ltp, ground_elevation_amsl_m, localizer=localizer,
                clock=ml.ScaledClock(scale), camera=camera, recorder=recorder)
    if math.isfinite(frames_until_s):
        keep = frames.times.t_camera_s < frames_until_s
        frames.times = replace(frames.times, frame_index=frames.times.frame_index[keep],
                               t_camera_s=frames.times.t_camera_s[keep])
    feeder = TimedFrameFeeder(frames, link.boot_now, scale)
    link.frames = feeder
    stop = threading.Event()

    def stop_when_done() -> None:
        ap.wait_done(end_s / scale + 120.0)
        stop.set()

    watcher = threading.Thread(target=stop_when_done, daemon=True)
    try:
        ap.start()
        wall0, cpu0 = time.monotonic(), time.process_time()
        watcher.start()
        link.run(duration_s=end_s + 30.0, stop=stop)
        wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
    finally:
        peer = ap.finish()
        conn.close()
    assert not peer.errors, peer.errors
    return Run(peer, link, feeder, wall, cpu)


# --------------------------------------------------------------------------------------------------
# What the peer received
# --------------------------------------------------------------------------------------------------


def gps_inputs(peer: Peer, fix: int = 3) -> list[Received]:
    return [r for r in peer.of("GPS_INPUT") if r.msg.fix_type == fix]


def boot_of_gps_input(msg: Any) -> float:
    """The autopilot boot time a GPS_INPUT is stamped with (its GPS time minus the boot epoch)."""
    return msg.time_usec / 1e6 - BOOT_UNIX_S


def gps_input_rows(msgs: list[Received], ltp: LocalTangentPlane) -> list[tuple[float, float, float, float]]:
    """(t_s, north_m, east_m, sigma_m) of GPS_INPUT messages in ``ltp``'s frame."""
    rows = []
    for r in msgs:
        n, e, _ = ltp.ned_from_geodetic(r.msg.lat / 1e7, r.msg.lon / 1e7)
        rows.append((boot_of_gps_input(r.msg), float(n), float(e), float(r.msg.horiz_accuracy)))
    return rows


def odometry_rows(msgs: list[Received]) -> list[tuple[float, float, float, float]]:
    """(t_s, north_m, east_m, sigma_m) of ODOMETRY messages (origin frame; sigma: the largest
    axis of the pose covariance's horizontal block)."""
    rows = []
    for r in msgs:
        c = r.msg.pose_covariance
        sigma = math.sqrt(float(np.linalg.eigvalsh(np.array([[c[0], c[1]], [c[1], c[6]]])).max()))
        rows.append((r.msg.time_usec / 1e6, float(r.msg.x), float(r.msg.y), sigma))
    return rows


def error_over_sigma(truth_ne: TruthNE, rows: list[tuple[float, float, float, float]]) -> np.ndarray:
    """|sent − truth| / sigma for each (t_s, north_m, east_m, sigma_m) row."""
    out = []
    for t, n, e, sigma in rows:
        tn, te = truth_ne(t)
        out.append(math.hypot(n - tn, e - te) / sigma)
    return np.array(out)


def share_within(truth_ne: TruthNE, rows: list[tuple[float, float, float, float]], k: float = 3.0) -> float:
    """Share of rows within ``k`` sigma of the truth (0 when there are none)."""
    r = error_over_sigma(truth_ne, rows)
    return float(np.mean(r <= k)) if r.size else 0.0


# --------------------------------------------------------------------------------------------------
# Maps
# --------------------------------------------------------------------------------------------------


def masked_map(geo_map: GeoMap, north_above_m: float) -> GeoMap:
    """A copy of ``geo_map`` without imagery north of ``north_above_m`` (its NED frame): a map
    gap as a localiser sees one (nodata pixels), in the same frame (same origin)."""
    from vision.maps.base import GeoMap, MapTile, apply_homography  # noqa: PLC0415
    tiles = []
    for t in geo_map.tiles:
        if t.image is None:
            tiles.append(t)
            continue
        jj, ii = np.mgrid[0:t.height, 0:t.width]
        ne = apply_homography(t.ne_from_pixel, np.stack([ii.ravel(), jj.ravel()], -1).astype(float))
        keep = (ne[:, 0] <= north_above_m).reshape(t.height, t.width)
        tiles.append(MapTile(t.name, t.corners_latlon, t.width, t.height, t.image,
                             keep if t.valid is None else (t.valid & keep)))
    out = GeoMap(f"{geo_map.name} (no imagery north of {north_above_m:g} m)", tiles,
                 geo_map.ground_elevation_amsl_m, source=geo_map.source,
                 origin_latlon=(geo_map.ltp.lat0_deg, geo_map.ltp.lon0_deg))
    return out
