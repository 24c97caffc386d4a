"""The autopilot link's edge cases against a MAVLink peer on 127.0.0.1, with a stand-in localiser.

The I/O pieces without sockets (boot clock, decoder, message encoding and signing, URLs, TCP), and
scenarios where exact control over the fixes matters more than the vision: the autopilot going
silent and coming back, malformed packets / foreign systems / GCS commands all along, a camera
that stops delivering frames, and a localiser that starts raising. The flight is a synthetic
racetrack; frames are tiny images in a folder with ``frames.csv``; the localiser is a test double
returning the **truth** (known to test code only, never to the link) plus seeded Gaussian noise
with its declared covariance. The main scenarios with the real vision on a simulated scenario's
video are in ``test_link_loopback.py``; the peer is :mod:`tests.link_peer`.
"""

from __future__ import annotations

import math
import socket
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fusion.config import FbnavConfig, override
from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.localizer import LocalizerPrior
from fusion.types import CameraFrame, NoFix, NoFixReason, VisionFix
from logs import mavlink_link as ml
from logs.sim.sensors import SensorSpec, SimulatedSensors, simulate_sensors
from logs.sim.trajectory import Trajectory, synthetic
from logs.video import ImageFolderSource
from tests import link_peer as lp
from tests.link_peer import BOOT_UNIX_S, free_udp_port

SCALE = 5.0
TIMING_MARGIN_S = 0.4
LTP = LocalTangentPlane(60.45, 22.30, 35.0)
FRAME_RATE_HZ = 2.0
FIX_SIGMA_M = 3.0
DURATION_S = 26.0
LOSS_S = 6.0


class TruthLocalizer:
    """Truth + N(0, σ²) per axis with covariance σ² I; NoFix inside ``gaps``, or when the truth is
    outside the prior's search region (3 σ of the prior + 150 m), as a real matcher would fail;
    raises (a crashing matcher) from ``raise_from_s`` on."""

    name = "truth+noise (test double)"

    def __init__(self, traj: Trajectory, sigma_m: float, seed: int,
                 gaps: tuple[tuple[float, float], ...] = (), raise_from_s: float = math.inf) -> None:
        self.traj, self.sigma, self.gaps, self.raise_from_s = traj, sigma_m, gaps, raise_from_s
        self.rng = np.random.default_rng(seed)

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        t = frame.t_s
        if t >= self.raise_from_s:
            raise RuntimeError("matcher crashed (test)")
        if any(a <= t < b for a, b in self.gaps):
            return NoFix(t, NoFixReason.MAP_GAP, "test gap")
        n, e = truth_ne(self.traj, t)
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
    return simulate_sensors(traj, SensorSpec(telemetry_latency_s=0.0, telemetry_jitter_s=0.0, **spec),
                            7, LTP)


def run_scenario(traj: Trajectory, frames: Path, config: FbnavConfig, *, end_s: float,
                 localizer: TruthLocalizer | None = None, **kw: Any) -> lp.Run:
    return lp.run_link(config, kw.pop("sensors"), ImageFolderSource(frames),
                       localizer or TruthLocalizer(traj, FIX_SIGMA_M, 11), LTP, LTP.h0_m,
                       end_s=end_s, scale=SCALE, **kw)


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
# Edge-case scenarios
# --------------------------------------------------------------------------------------------------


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
    assert {r.msg.get_type() for r in peer.received} <= lp.ALLOWED_TYPES["ardupilot-gps"]
    sent = lp.gps_inputs(peer)
    sent_s = [lp.boot_of_gps_input(r.msg) for r in sent]
    stops = [lp.boot_of_gps_input(r.msg) for r in lp.gps_inputs(peer, fix=0)]  # send times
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
    assert lp.share_within(lambda t: truth_ne(flight, t), lp.gps_input_rows(sent, LTP)) >= 0.9
    _, stats = run.link.report()
    assert stats.malformed > 0 and stats.other_sources > 0 and stats.commands_ignored > 0
    assert any(k.startswith("ATTITUDE") for k in stats.invalid)



def test_a_crashing_localiser_stops_the_output_and_never_stops_the_link(flight: Trajectory,
                                                                       frame_folder: Path) -> None:
    """GIVEN GPS lost at 6 s and a localiser that raises on every frame from 10 s
    WHEN the link runs
    THEN it keeps running, counts the errors, stops sending within the no-fix timeout after the
    last fix and sends nothing after that (no position it cannot stand behind)."""
    crash_s = 10.0
    cfg = override(FbnavConfig(), "link.no_fix_timeout_s", 3.0)
    loc = TruthLocalizer(flight, FIX_SIGMA_M, 12, raise_from_s=crash_s)
    run = run_scenario(flight, frame_folder, cfg, sensors=sensors_for(flight, gps_denied_from_s=LOSS_S),
                       end_s=16.0, localizer=loc)
    sent_s = [lp.boot_of_gps_input(r.msg) for r in lp.gps_inputs(run.peer)]
    stops = [lp.boot_of_gps_input(r.msg) for r in lp.gps_inputs(run.peer, fix=0)]
    assert sent_s and sent_s[0] <= LOSS_S + 1.0
    last_fix = crash_s - 1.0 / FRAME_RATE_HZ
    assert stops and crash_s < stops[0] <= last_fix + cfg.link.no_fix_timeout_s + 0.2 + TIMING_MARGIN_S
    assert not [t for t in sent_s if t > stops[0]]
    counts, _ = run.link.report()
    assert counts.localizer_errors >= 8  # 2 Hz from 10 s to about 15 s
    assert any("vision nav stopped" in text for _, text in run.peer.texts())
