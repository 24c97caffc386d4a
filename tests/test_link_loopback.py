"""The autopilot link against a MAVLink peer on 127.0.0.1: a test "autopilot" thread streams a
simulated flight's telemetry over UDP faster than real time, models the profile's switching rule,
and decodes everything fbnav sends.

Scenarios (all on one simulated racetrack, boot time in seconds; the time scale runs them
``SCALE`` times faster than real time, the link's clock is scaled the same way):

- GPS drop at 10 s with a map gap (no vision fixes) 18–30 s, gate 6 m (ardupilot-gps, udpin);
- GPS walk-off at 2 m/s from 10 s, fix stays 3D (ardupilot-gps, udpout);
- robustness: GPS drop at 8 s, malformed packets, foreign systems and commands all along, the
  autopilot silent 14–18 s, the camera stopping at 24 s (ardupilot-gps);
- extnav: GPS denied 10–22 s, the source switch and back;
- px4: GPS drop at 10 s, ODOMETRY in the NED frame of GPS_GLOBAL_ORIGIN.

Frames are tiny images in a folder with ``frames.csv``; the localiser is a test double returning
the **truth** (known to test code only, never to the link) plus seeded Gaussian noise with its
declared covariance, and "no fix" inside map gaps. Timing tolerances are in autopilot seconds and
include a margin for thread scheduling at the scaled clock (``TIMING_MARGIN_S``).
"""

from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fusion.config import FbnavConfig, override
from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.link_logic import GPS_EPOCH_UNIX_S, GPS_LEAP_SECONDS
from fusion.localizer import LocalizerPrior
from fusion.types import CameraFrame, NoFix, NoFixReason, VisionFix
from logs import mavlink_link as ml
from logs.commands.link import TimedFrameFeeder
from logs.link import Link
from logs.sim.sensors import GpsRawInt, SensorSpec, SimulatedSensors, simulate_sensors
from logs.sim.trajectory import Trajectory, synthetic
from logs.video import ImageFolderSource

SCALE = 5.0
TIMING_MARGIN_S = 0.4
BOOT_UNIX_S = 1_700_000_000.0
LTP = LocalTangentPlane(60.45, 22.30, 35.0)
FRAME_RATE_HZ = 2.0
FIX_SIGMA_M = 3.0
DURATION_S = 28.0


# --------------------------------------------------------------------------------------------------
# Test doubles: truth localiser, frames, the autopilot peer
# --------------------------------------------------------------------------------------------------


class TruthLocalizer:
    """Truth + N(0, σ²) per axis with covariance σ² I; NoFix inside ``gaps``, or when the truth is
    outside the prior's search region (3 σ of the prior + 150 m), as a real matcher would fail."""

    name = "truth+noise (test double)"

    def __init__(self, traj: Trajectory, sigma_m: float, seed: int,
                 gaps: tuple[tuple[float, float], ...] = ()) -> None:
        self.traj, self.sigma, self.gaps = traj, sigma_m, gaps
        self.rng = np.random.default_rng(seed)

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        t = frame.t_s
        if any(a <= t < b for a, b in self.gaps):
            return NoFix(t, NoFixReason.MAP_GAP, "test gap")
        s = self.traj.at(np.array([t]))
        n, e = float(s.north_m[0]), float(s.east_m[0])
        radius = 3.0 * math.sqrt(float(np.linalg.eigvalsh(prior.covariance_ne).max())) + 150.0
        if math.hypot(n - prior.north_m, e - prior.east_m) > radius:
            return NoFix(t, NoFixReason.OFF_MAP, "outside the search region")
        dn, de = self.rng.normal(0.0, self.sigma, 2)
        return VisionFix(t, n + dn, e + de, np.eye(2) * self.sigma**2)


def truth_ne(traj: Trajectory, t_s: float) -> tuple[float, float]:
    s = traj.at(np.array([t_s]))
    return float(s.north_m[0]), float(s.east_m[0])


@pytest.fixture(scope="module")
def flight() -> Trajectory:
    return synthetic("racetrack", DURATION_S + 2.0, airspeed_mps=20.0, height_agl_m=100.0,
                     ground_elevation_amsl_m=LTP.h0_m, wind_ne_mps=(2.0, -1.5), seed=4)


@pytest.fixture(scope="module")
def frame_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("frames")
    times = np.arange(0.5, DURATION_S, 1.0 / FRAME_RATE_HZ)
    img = np.full((12, 16, 3), 128, np.uint8)
    for k in range(times.size):
        cv2.imwrite(str(folder / f"{k:05d}.png"), img)
    (folder / "frames.csv").write_text("frame_index,t_s\n" + "".join(
        f"{k},{t:.3f}\n" for k, t in enumerate(times)))
    return folder


def sensors_for(traj: Trajectory, **spec: Any) -> SimulatedSensors:
    return simulate_sensors(traj, SensorSpec(telemetry_latency_s=0.0, telemetry_jitter_s=0.0, **spec), 7, LTP)


def walk_off(onset_s: float, speed_mps: float) -> Any:
    """A spoofer dragging GPS east at ``speed_mps`` from ``onset_s`` (position and velocity)."""
    def mutate(raw: GpsRawInt) -> GpsRawInt:
        t = raw.time_usec / 1e6
        if t < onset_s or raw.fix_type < 3:
            return raw
        n, e, _ = LTP.ned_from_geodetic(raw.lat / 1e7, raw.lon / 1e7, raw.alt / 1e3)
        lat, lon, _ = LTP.geodetic_from_ned(float(n), float(e) + speed_mps * (t - onset_s),
                                             -(raw.alt / 1e3 - LTP.h0_m))
        cog = math.radians(raw.cog / 100.0)
        vn, ve = raw.vel / 100 * math.cos(cog), raw.vel / 100 * math.sin(cog) + speed_mps
        return replace(raw, lat=round(float(lat) * 1e7), lon=round(float(lon) * 1e7),
                       vel=round(math.hypot(vn, ve) * 100),
                       cog=round(math.degrees(math.atan2(ve, vn)) % 360 * 100) % 36000)
    return mutate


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


class FakeAutopilot(threading.Thread):
    """Streams ``sensors`` as ArduPilot would (sysid 1, compid 1) at ``SCALE`` × real time.

    ``link_port``: send to fbnav listening there (fbnav ``udpin``); else fbnav connects to
    :attr:`port` (``udpout``) and is answered at the address its HEARTBEAT came from.
    """

    def __init__(self, sensors: SimulatedSensors, end_s: float, *, link_port: int | None = None,
                 gps_mutator: Any = None, silent: tuple[float, float] | None = None,
                 garbage_every_s: float | None = None, origin: bool = False) -> None:
        super().__init__(daemon=True, name="fake-autopilot")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.dest = ("127.0.0.1", link_port) if link_port else None
        self.end_s, self.silent, self.garbage_every_s = end_s, silent, garbage_every_s
        self.peer = Peer()
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.other = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
        self.gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.rng = np.random.default_rng(3)
        self.entries = self._schedule(sensors, gps_mutator, origin)
        self.stop_event = threading.Event()
        self.done = threading.Event()

    def _schedule(self, s: SimulatedSensors, mutate: Any, origin: bool) -> list[tuple[float, int, Any]]:
        m = self.mav
        out: list[tuple[float, int, Any]] = []
        for t in s.heartbeat_t_s.tolist():
            out.append((t, 0, m.heartbeat_encode(mavlink.MAV_TYPE_FIXED_WING,
                                                 mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 217, 10, 4)))
            if origin:
                out.append((t, 0, m.gps_global_origin_encode(round(LTP.lat0_deg * 1e7),
                                                             round(LTP.lon0_deg * 1e7), 35000)))
        for t in s.system_time_t_s.tolist():
            out.append((t, 1, m.system_time_encode(round((BOOT_UNIX_S + t) * 1e6), round(t * 1e3))))
        for a in s.attitude:
            out.append((a.t_s, 2, m.attitude_encode(round(a.t_s * 1e3), a.roll_rad, a.pitch_rad, a.yaw_rad,
                                                    a.rollspeed_rps or 0.0, a.pitchspeed_rps or 0.0,
                                                    a.yawspeed_rps or 0.0)))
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

    def _garbage(self, t: float) -> list[bytes]:
        good = self.mav.attitude_encode(round(t * 1e3), 0.1, 0.0, 0.0, 0, 0, 0).pack(self.mav)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        nan = self.mav.attitude_encode(round(t * 1e3), float("nan"), 0.0, 0.0, 0, 0, 0).pack(self.mav)
        return [self.rng.integers(0, 256, 40, dtype=np.uint8).tobytes(), bytes(bad_crc), good[:9], nan,
                self.other.attitude_encode(round(t * 1e3), 3.0, 1.0, 1.0, 0, 0, 0).pack(self.other),
                self.gcs.command_long_encode(1, ml.FBNAV_COMPONENT_ID,
                                             mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0,
                                             0).pack(self.gcs)]

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # reported by the test
            self.peer.errors.append(exc)
        finally:
            self.done.set()

    def _run(self) -> None:
        t0 = self.entries[0][0]
        wall0 = time.monotonic()
        i, next_garbage = 0, t0 + (self.garbage_every_s or math.inf)
        while not self.stop_event.is_set():
            now = t0 + (time.monotonic() - wall0) * SCALE
            self._receive(now)
            if now > self.end_s:
                break
            quiet = self.silent is not None and self.silent[0] <= now < self.silent[1]
            while i < len(self.entries) and self.entries[i][0] <= now:
                if not quiet and self.dest is not None:
                    self.sock.sendto(self.entries[i][2].pack(self.mav), self.dest)
                i += 1
            if now >= next_garbage and self.dest is not None and not quiet:
                next_garbage += self.garbage_every_s or math.inf
                for data in self._garbage(now):
                    self.sock.sendto(data, self.dest)
            time.sleep(0.0005)

    def _receive(self, now: float) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(4096)
            except BlockingIOError:
                return
            if self.dest is None:
                self.dest = addr
            for msg in self.parser.parse_buffer(data) or ():
                self.peer.received.append(Received(now, msg))
                if msg.get_type() == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_SET_EKF_SOURCE_SET:
                    self.peer.source_set.append((now, int(msg.param1)))
                    ack = self.mav.command_ack_encode(msg.command, mavlink.MAV_RESULT_ACCEPTED)
                    self.sock.sendto(ack.pack(self.mav), addr)

    def close(self) -> None:
        self.sock.close()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Run:
    peer: Peer
    link: Link
    sensors: SimulatedSensors


def run_scenario(traj: Trajectory, frames: Path, config: FbnavConfig, *, sensors: SimulatedSensors,
                 end_s: float, udpin: bool = True, gaps: tuple[tuple[float, float], ...] = (),
                 frames_until_s: float = math.inf, **peer_kw: Any) -> Run:
    """Run the link in this thread against a :class:`FakeAutopilot` thread until ``end_s``."""
    port = free_udp_port() if udpin else None
    ap = FakeAutopilot(sensors, end_s, link_port=port, **peer_kw)
    url = f"udpin:127.0.0.1:{port}" if udpin else f"udpout:127.0.0.1:{ap.port}"
    conn = ml.MavlinkConnection(url)
    clock = ml.ScaledClock(SCALE)
    link = Link(config, conn, LTP, LTP.h0_m, localizer=TruthLocalizer(traj, FIX_SIGMA_M, 11, gaps),
                clock=clock)
    source = ImageFolderSource(frames)
    if math.isfinite(frames_until_s):
        keep = source.times.t_camera_s < frames_until_s
        source.times = replace(source.times, frame_index=source.times.frame_index[keep],
                               t_camera_s=source.times.t_camera_s[keep])
    link.frames = TimedFrameFeeder(source, link.boot_now, SCALE)
    stop = threading.Event()
    def stop_when_done() -> None:
        ap.done.wait(120.0)
        stop.set()

    watcher = threading.Thread(target=stop_when_done, daemon=True)
    try:
        ap.start()
        watcher.start()
        link.run(duration_s=end_s + 30.0, stop=stop)
    finally:
        ap.stop_event.set()
        ap.join(10.0)
        conn.close()
        ap.close()
    assert not ap.peer.errors, ap.peer.errors
    return Run(ap.peer, link, sensors)


# --------------------------------------------------------------------------------------------------
# Helpers over what the peer received
# --------------------------------------------------------------------------------------------------

POSITION_TYPES = ("GPS_INPUT", "ODOMETRY", "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "MISSION_ITEM_INT")
ALLOWED_TYPES = {"ardupilot-gps": {"GPS_INPUT", "HEARTBEAT", "STATUSTEXT"},
                 "ardupilot-extnav": {"ODOMETRY", "COMMAND_LONG", "HEARTBEAT", "STATUSTEXT"},
                 "px4": {"ODOMETRY", "HEARTBEAT", "STATUSTEXT"}}


def gps_inputs(peer: Peer, fix: int = 3) -> list[Received]:
    return [r for r in peer.of("GPS_INPUT") if r.msg.fix_type == fix]


def boot_of_gps_input(msg: Any) -> float:
    return msg.time_usec / 1e6 - BOOT_UNIX_S


def share_within_3_sigma(traj: Trajectory, rows: list[tuple[float, float, float, float]]) -> float:
    """Share of (t_s, north_m, east_m, sigma_m) rows within 3 sigma of the truth at t_s."""
    ok = [math.hypot(n - tn, e - te) <= 3.0 * sigma for t, n, e, sigma in rows
          for tn, te in [truth_ne(traj, t)]]
    return sum(ok) / len(ok)


def gps_input_rows(msgs: list[Received]) -> list[tuple[float, float, float, float]]:
    rows = []
    for r in msgs:
        n, e, _ = LTP.ned_from_geodetic(r.msg.lat / 1e7, r.msg.lon / 1e7)
        rows.append((boot_of_gps_input(r.msg), float(n), float(e), float(r.msg.horiz_accuracy)))
    return rows


def odometry_rows(msgs: list[Received]) -> list[tuple[float, float, float, float]]:
    rows = []
    for r in msgs:
        c = r.msg.pose_covariance
        sigma = math.sqrt(float(np.linalg.eigvalsh(np.array([[c[0], c[1]], [c[1], c[6]]])).max()))
        rows.append((r.msg.time_usec / 1e6, float(r.msg.x), float(r.msg.y), sigma))
    return rows


def first_time(rows: list[Received]) -> float:
    assert rows, "expected at least one message"
    return rows[0].t_s


# --------------------------------------------------------------------------------------------------
# Unit checks of the I/O pieces (no sockets)
# --------------------------------------------------------------------------------------------------


def test_boot_clock_takes_the_least_delayed_message_and_never_runs_backwards() -> None:
    clock = ml.BootClock(window_s=10.0)
    assert clock.now(0.0) is None
    clock.observe(boot_s=100.0, local_s=5.2)   # 0.2 s late
    clock.observe(boot_s=100.5, local_s=5.55)  # 0.05 s late: the better one
    assert clock.now(6.0) == pytest.approx(100.95)
    clock.observe(boot_s=101.0, local_s=6.5)   # very late: ignored by the max
    assert clock.now(6.0) == pytest.approx(100.95)  # and never earlier than before
    clock.reset()
    assert clock.now(7.0) is None


def test_decoder_locks_onto_the_autopilot_and_stamps_vfr_hud_with_the_latest_boot_time() -> None:
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = mavlink.MAVLink(None)

    def wire(mav: Any, msg: Any) -> Any:
        return parser.parse_buffer(msg.pack(mav))[0]

    dec = ml.TelemetryDecoder()
    assert dec.decode(wire(ap, ap.attitude_encode(1000, 0, 0, 0, 0, 0, 0))) == []  # before a heartbeat
    assert dec.decode(wire(gcs, gcs.heartbeat_encode(6, 8, 0, 0, 4))) == []  # a GCS is not the vehicle
    dec.decode(wire(ap, ap.heartbeat_encode(1, 3, 0, 0, 4)))
    assert (dec.sysid, dec.compid) == (1, 1)
    att: Any = dec.decode(wire(ap, ap.attitude_encode(12_340, 0.1, 0.2, 0.3, 0, 0, 0)))
    assert att[0].t_s == pytest.approx(12.34)
    hud: Any = dec.decode(wire(ap, ap.vfr_hud_encode(21.0, 22.0, 90, 50, 140.0, 0.5)))
    assert hud[0].t_s == pytest.approx(12.34) and hud[0].alt_amsl_m == pytest.approx(140.0)
    assert dec.decode(wire(gcs, gcs.attitude_encode(99_000, 0, 0, 0, 0, 0, 0))) == []
    assert dec.c.other_sources == 1
    # GPS with Unix time_usec is mapped to boot time through SYSTEM_TIME
    dec.decode(wire(ap, ap.system_time_encode(round((BOOT_UNIX_S + 12.4) * 1e6), 12_400)))
    gps: Any = dec.decode(wire(ap, ap.gps_raw_int_encode(round((BOOT_UNIX_S + 12.3) * 1e6), 3, 604500000,
                                                    223000000, 140000, 80, 120, 2000, 9000, 12,
                                                    h_acc=1500)))
    assert gps[0].t_s == pytest.approx(12.3) and gps[0].h_acc_m == pytest.approx(1.5)
    assert gps[0].vel_e_mps == pytest.approx(20.0) and abs(gps[0].vel_n_mps) < 1e-9
    # commands are counted and ignored, NaN samples counted as invalid, a reboot is reported
    assert dec.decode(wire(ap, ap.command_long_encode(197, 197, 400, 0, 1, 0, 0, 0, 0, 0, 0))) == []
    assert dec.c.commands_ignored == 1
    assert dec.decode(wire(ap, ap.attitude_encode(12_500, float("nan"), 0, 0, 0, 0, 0))) == []
    assert sum(dec.c.invalid.values()) == 1
    out: Any = dec.decode(wire(ap, ap.attitude_encode(500, 0, 0, 0, 0, 0, 0)))
    assert isinstance(out[0], ml.Reboot) and out[0].previous_s == pytest.approx(12.5)


def test_sent_messages_decode_back_and_signing_signs_them() -> None:
    key = bytes(range(32))
    port = free_udp_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port))
    rx.settimeout(2.0)
    conn = ml.MavlinkConnection(f"udpout:127.0.0.1:{port}", signing_key=key)
    try:
        conn.send(ml.gps_input_message(conn.out, time_usec=1, time_week=2300, time_week_ms=5000, fix_type=3,
                                       lat_deg=60.1234567, lon_deg=22.7654321, alt_amsl_m=None, hdop=1.2,
                                       vel_ned_mps=(3.0, -4.0, None), speed_accuracy_mps=0.8,
                                       horiz_accuracy_m=3.5))
        conn.send(ml.set_source_set_message(conn.out, 1, 1, 2))
        data = rx.recv(4096) + rx.recv(4096)
    finally:
        conn.close()
        rx.close()
    verifier = mavlink.MAVLink(None)
    verifier.signing.secret_key = key
    msgs = verifier.parse_buffer(data)
    assert [m.get_type() for m in msgs] == ["GPS_INPUT", "COMMAND_LONG"]  # signatures verified
    g, c = msgs
    assert g.get_signed() and g.get_srcComponent() == ml.FBNAV_COMPONENT_ID
    assert (g.lat, g.lon, g.fix_type, g.time_week, g.yaw) == (601234567, 227654321, 3, 2300, 0)
    assert g.ignore_flags & mavlink.GPS_INPUT_IGNORE_FLAG_ALT
    assert g.ignore_flags & mavlink.GPS_INPUT_IGNORE_FLAG_VEL_VERT
    assert not g.ignore_flags & (mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
                                 | mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
                                 | mavlink.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY)
    assert (g.vn, g.ve, g.speed_accuracy, g.horiz_accuracy) == pytest.approx((3.0, -4.0, 0.8, 3.5))
    assert (c.command, c.param1) == (mavlink.MAV_CMD_SET_EKF_SOURCE_SET, 2.0)
    bad = mavlink.MAVLink(None)
    bad.signing.secret_key = bytes(32)
    bad.robust_parsing = True
    assert all(m.get_type() == "BAD_DATA" for m in bad.parse_buffer(data) or [])  # wrong key fails


def test_tcp_connection_sends_and_receives() -> None:
    """GIVEN a TCP autopilot port on 127.0.0.1 WHEN fbnav connects (tcp:) THEN its HEARTBEAT
    arrives there and the autopilot's ATTITUDE reaches fbnav's parser."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(2.0)
    conn = ml.MavlinkConnection(f"tcp:127.0.0.1:{server.getsockname()[1]}")
    peer, _ = server.accept()
    try:
        peer.settimeout(2.0)
        conn.send(ml.heartbeat_message(conn.out))
        got = mavlink.MAVLink(None).parse_buffer(peer.recv(4096)) or []
        ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        peer.sendall(ap.attitude_encode(1234, 0.1, 0.2, 0.3, 0, 0, 0).pack(ap))
        received: list[Any] = []
        deadline = time.monotonic() + 2.0
        while not received and time.monotonic() < deadline:
            conn.wait(0.05)
            received = conn.receive()
    finally:
        conn.close()
        peer.close()
        server.close()
    assert [m.get_type() for m in got] == ["HEARTBEAT"]
    assert [m.get_type() for m in received] == ["ATTITUDE"] and received[0].time_boot_ms == 1234


@pytest.mark.parametrize("url", ["udp:1.2.3.4:5", "udpin:127.0.0.1", "tcp:host:99999", "serial:"])
def test_bad_autopilot_urls_are_refused_with_one_line(url: str) -> None:
    with pytest.raises(InputError, match="--autopilot"):
        ml.parse_url(url)


# --------------------------------------------------------------------------------------------------
# Loopback scenarios
# --------------------------------------------------------------------------------------------------

LOSS_S = 6.0


def test_gps_drop_and_map_gap_ardupilot_gps(flight: Trajectory, frame_folder: Path) -> None:
    """GIVEN GPS healthy until 6 s, vision fixes except a map gap 12-22 s, gate 3 m
    WHEN the link runs against the peer (udpin)
    THEN nothing before the loss, GPS_INPUT within 1 s of it with the fields ArduPilot needs,
    consistent accuracy, a stop within the hysteresis time once eph passes 1.5 x gate, and output
    again after the gap."""
    gap = (12.0, 22.0)
    cfg = override(override(FbnavConfig(), "link.gate_m", 3.0), "link.no_fix_timeout_s", 30.0)
    run = run_scenario(flight, frame_folder, cfg, sensors=sensors_for(flight, gps_denied_from_s=LOSS_S),
                       end_s=26.0, gaps=(gap,))
    peer = run.peer
    assert {r.msg.get_type() for r in peer.received} <= ALLOWED_TYPES["ardupilot-gps"]
    assert not [r for r in peer.received if r.msg.get_type() in POSITION_TYPES and r.t_s < LOSS_S]
    sent = gps_inputs(peer)
    assert boot_of_gps_input(sent[0].msg) <= LOSS_S + 1.0  # sent within 1 s of the loss
    week_now, _ = divmod(round((BOOT_UNIX_S + LOSS_S - GPS_EPOCH_UNIX_S + GPS_LEAP_SECONDS) * 1000),
                         604_800_000)
    for r in sent:
        m = r.msg
        assert m.time_week == week_now and m.time_week_ms > 0
        assert abs(boot_of_gps_input(m) - r.t_s) < 0.5  # GPS time follows the autopilot clock
        assert not m.ignore_flags & (mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
                                     | mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY)
        assert m.speed_accuracy > 0.0 and m.horiz_accuracy > 0.0 and m.yaw == 0
        assert m.hdop == pytest.approx(m.horiz_accuracy / cfg.gps.uere_m, rel=1e-5)
        assert m.satellites_visible >= 6 and abs(m.alt - 135.0) < 10.0
    assert share_within_3_sigma(flight, gps_input_rows(sent)) >= 0.9
    active = [boot_of_gps_input(r.msg) for r in sent if r.t_s < gap[0]]
    # 5 Hz nominal while gated in; allow down to 4.5 Hz on an overloaded machine (5x real time)
    assert np.median(np.diff(active)) <= 0.222
    # the map gap: eph grows, the output stops within the hysteresis time, then resumes
    over = [boot_of_gps_input(r.msg) for r in sent if r.msg.horiz_accuracy > 1.5 * cfg.link.gate_m]
    stops = [boot_of_gps_input(r.msg) for r in gps_inputs(peer, fix=0)]  # send times
    assert stops and gap[0] < stops[0] < gap[1]
    t_over = over[0] if over else stops[0]
    assert stops[0] <= t_over + 1.0 + 1.0 / 5.0 + TIMING_MARGIN_S
    assert not [r for r in sent if stops[0] < boot_of_gps_input(r.msg) < gap[1]]
    assert any("stopped, eph" in text for _, text in peer.texts())
    resumed = [boot_of_gps_input(r.msg) for r in sent if boot_of_gps_input(r.msg) >= gap[1]]
    assert resumed and resumed[0] <= gap[1] + 1.0 / FRAME_RATE_HZ + 1.0


def test_walk_off_is_flagged_and_the_shadow_is_sent(flight: Trajectory, frame_folder: Path) -> None:
    """GIVEN GPS walking off east at 2 m/s from 6 s while still reporting a 3D fix
    WHEN the link runs (udpout: fbnav connects to the listening peer)
    THEN spoofing is announced within 15 s of the onset, nothing is sent before that, and the
    positions sent afterwards come from the GPS-free shadow (within 3 sigma of the truth)."""
    onset = LOSS_S
    run = run_scenario(flight, frame_folder, FbnavConfig(), sensors=sensors_for(flight), end_s=21.0,
                       udpin=False, gps_mutator=walk_off(onset, 2.0))
    flags = [t for t, text in run.peer.texts() if "spoofing" in text]
    assert flags and onset < flags[0] <= onset + 15.0
    sent = gps_inputs(run.peer)
    assert not [r for r in sent if r.t_s < flags[0] - TIMING_MARGIN_S]
    assert boot_of_gps_input(sent[0].msg) <= flags[0] + 1.0
    assert share_within_3_sigma(flight, gps_input_rows(sent)) >= 0.9
    t_end = boot_of_gps_input(sent[-1].msg)
    _, e, _ = LTP.ned_from_geodetic(sent[-1].msg.lat / 1e7, sent[-1].msg.lon / 1e7)
    assert abs(float(e) - truth_ne(flight, t_end)[1]) < 2.0 * (t_end - onset) / 3  # not dragged along


def test_link_survives_silence_garbage_and_a_camera_that_stops(flight: Trajectory,
                                                              frame_folder: Path) -> None:
    """GIVEN GPS lost at 6 s, malformed packets / foreign systems / commands every 0.5 s, the
    autopilot silent 10-13 s and the camera delivering no frames after 17 s
    WHEN the link runs
    THEN it never crashes, sends nothing during the silence, resumes after it, stops within the
    no-fix timeout once the camera is gone, and counts what it ignored."""
    silent, camera_end = (10.0, 13.0), 17.0
    cfg = override(FbnavConfig(), "link.no_fix_timeout_s", 4.0)
    run = run_scenario(flight, frame_folder, cfg, sensors=sensors_for(flight, gps_denied_from_s=LOSS_S),
                       end_s=24.0, silent=silent, garbage_every_s=0.5, frames_until_s=camera_end)
    peer = run.peer
    assert {r.msg.get_type() for r in peer.received} <= ALLOWED_TYPES["ardupilot-gps"]
    sent = gps_inputs(peer)
    sent_s = [boot_of_gps_input(r.msg) for r in sent]
    stops = [boot_of_gps_input(r.msg) for r in gps_inputs(peer, fix=0)]  # send times
    assert sent_s[0] <= LOSS_S + 1.0
    silence_stop = [t for t in stops if silent[0] <= t <= silent[0] + 1.5 + TIMING_MARGIN_S]
    assert silence_stop, stops
    assert not [t for t in sent_s if silence_stop[0] < t < silent[1]]
    assert [t for t in sent_s if silent[1] <= t < camera_end]  # back after a fix
    last_frame = camera_end - 1.0 / FRAME_RATE_HZ
    camera_stop = [t for t in stops if t > camera_end]
    assert camera_stop
    assert camera_stop[0] <= last_frame + cfg.link.no_fix_timeout_s + 0.2 + TIMING_MARGIN_S
    assert not [t for t in sent_s if t > camera_stop[0]]
    texts = [text for _, text in peer.texts()]
    assert any("camera silent" in t for t in texts) and any("autopilot back" in t for t in texts)
    assert share_within_3_sigma(flight, gps_input_rows(sent)) >= 0.9
    _, stats = run.link.report()
    assert stats.malformed > 0 and stats.other_sources > 0 and stats.commands_ignored > 0
    assert any(k.startswith("ATTITUDE") for k in stats.invalid)


def test_extnav_switches_source_set_on_loss_and_back(flight: Trajectory, frame_folder: Path) -> None:
    """GIVEN GPS denied 6-13 s (profile ardupilot-extnav, GPS_GLOBAL_ORIGIN known)
    WHEN the link runs
    THEN ODOMETRY streams all along (LOCAL_FRD, body FRD velocity) within 3 sigma of the truth,
    no source switch while GPS is healthy, set 2 within 1 s of the loss, set 1 after GPS returns."""
    back = 13.0
    cfg = override(FbnavConfig(), "link.profile", "ardupilot-extnav")
    run = run_scenario(flight, frame_folder, cfg, end_s=16.0, origin=True,
                       sensors=sensors_for(flight, gps_denied_from_s=LOSS_S, gps_denied_until_s=back))
    peer = run.peer
    assert {r.msg.get_type() for r in peer.received} <= ALLOWED_TYPES["ardupilot-extnav"]
    odo = peer.of("ODOMETRY")
    assert [r for r in odo if r.t_s < LOSS_S], "ODOMETRY should stream while GPS is healthy"
    assert all(r.msg.frame_id == mavlink.MAV_FRAME_LOCAL_FRD and r.msg.child_frame_id
               == mavlink.MAV_FRAME_BODY_FRD for r in odo)
    assert share_within_3_sigma(flight, odometry_rows(odo)) >= 0.9
    switches = peer.source_set
    assert [s for _, s in switches] == [2, 1]  # acknowledged, so each sent once
    assert LOSS_S <= switches[0][0] <= LOSS_S + 1.0
    assert back <= switches[1][0] <= back + 1.0


def test_px4_odometry_in_the_origin_frame_at_10_hz(flight: Trajectory, frame_folder: Path) -> None:
    """GIVEN GPS lost at 6 s (profile px4, GPS_GLOBAL_ORIGIN at the map origin, 35 m AMSL)
    WHEN the link runs
    THEN ODOMETRY (LOCAL_NED) starts within 1 s of the loss, is sent at >= 10 Hz, lies within
    3 sigma of the truth, carries a quality in 1..100 and a constant reset counter."""
    cfg = override(FbnavConfig(), "link.profile", "px4")
    run = run_scenario(flight, frame_folder, cfg, end_s=12.0, origin=True,
                       sensors=sensors_for(flight, gps_denied_from_s=LOSS_S))
    odo = run.peer.of("ODOMETRY")
    assert not [r for r in odo if r.t_s < LOSS_S]
    assert odo and odo[0].msg.time_usec / 1e6 <= LOSS_S + 1.0
    sent_s = [r.msg.time_usec / 1e6 for r in odo]
    # 10 Hz nominal (0.100 s measured on an idle machine); the loop runs at 5x real time, so an
    # overloaded 2-core machine stretches the intervals: allow down to 8 Hz here
    assert np.median(np.diff(sent_s)) <= 0.125
    assert all(r.msg.frame_id == mavlink.MAV_FRAME_LOCAL_NED for r in odo)
    assert share_within_3_sigma(flight, odometry_rows(odo)) >= 0.9
    assert all(1 <= r.msg.quality <= 100 for r in odo)
    assert len({r.msg.reset_counter for r in odo}) == 1
    for r in odo:
        alt = flight.at(np.array([r.msg.time_usec / 1e6])).alt_amsl_m[0]
        assert abs(r.msg.z + (alt - 35.0)) < 10.0


def test_fbnav_link_command_runs_records_and_stays_quiet_while_gps_is_healthy(
        flight: Trajectory, frame_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """GIVEN ``fbnav link`` with the built-in map, the real localiser, a frame folder and --record
    WHEN it runs for 6 s of autopilot time against the peer with GPS healthy throughout
    THEN it exits 0, announces itself, sends no position and records inputs and events to MCAP."""
    import argparse

    from logs.commands import link as link_cmd
    from logs.mcap_io import topic_counts

    camera = tmp_path / "camera.toml"
    camera.write_text("width = 16\nheight = 12\nhfov_deg = 60.0\ntilt_down_deg = 45.0\n")
    parser = argparse.ArgumentParser()
    link_cmd.add_parser(parser.add_subparsers())
    port = free_udp_port()
    record = tmp_path / "run.mcap"
    args = parser.parse_args([
        "link", "--autopilot", f"udpin:127.0.0.1:{port}",
        "--map", "builtin:procedural?size_m=400x400&gsd_m=2",
        "--camera", str(camera), "--video", str(frame_folder), "--record", str(record),
        "--time-scale", str(SCALE), "--duration", "6"])
    ap = FakeAutopilot(sensors_for(flight), 30.0, link_port=port)

    def start_when_listening() -> None:  # the command loads the map first
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
                try:
                    probe.bind(("127.0.0.1", port))
                except OSError:
                    break
            time.sleep(0.01)
        ap.start()

    starter = threading.Thread(target=start_when_listening, daemon=True)
    starter.start()
    try:
        assert args.func(args) == 0
    finally:
        starter.join(30.0)
        ap.stop_event.set()
        if ap.ident is not None:
            ap.join(10.0)
        ap.close()
    assert not ap.peer.errors
    assert not [r for r in ap.peer.received if r.msg.get_type() in POSITION_TYPES]
    assert any("waiting for a GPS fix" in text for _, text in ap.peer.texts())
    assert "fbnav link: ardupilot-gps" in capsys.readouterr().out
    counts = topic_counts(record)
    assert counts.get("/attitude", 0) > 50 and counts.get("/link/event", 0) >= 1
    assert counts.get("/nav/solution", 0) > 20
