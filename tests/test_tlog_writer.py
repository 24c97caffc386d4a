"""The tlog writer: file layout, round trip of every message, both system ids, determinism,
atomic writes, and (when present) the project's own reader on the result."""

from __future__ import annotations

import math
import struct
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from logs.sim.sensors import SensorSpec, SimulatedSensors, simulate_sensors
from logs.tlog_writer import DEFAULT_BOOT_UNIX_TIME_S, GCS_SYSID, write_tlog

LTP = LocalTangentPlane(60.4040, 22.4650, 40.0)
BOOT_US = round(DEFAULT_BOOT_UNIX_TIME_S * 1e6)


@dataclass(frozen=True)
class Traj:
    """Duck-typed stand-in of logs.sim.trajectory.Trajectory: a 60 s circle at 20 m/s."""

    t_s: np.ndarray
    north_m: np.ndarray
    east_m: np.ndarray
    alt_amsl_m: np.ndarray
    height_agl_m: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    tas_mps: np.ndarray
    wind_n_mps: np.ndarray
    wind_e_mps: np.ndarray


def circle(duration_s: float = 60.0, t0_s: float = 3.0) -> Traj:
    t = t0_s + np.arange(0.0, duration_s + 0.01, 0.02)
    yaw = 2 * math.pi * (t - t0_s) / 60.0
    north, east = 190.0 * np.sin(yaw), 190.0 * (1 - np.cos(yaw))
    z = np.zeros_like(t)
    return Traj(t, north, east, z + 140.0, z + 100.0, z + 0.2, z + 0.02,
                np.angle(np.exp(1j * yaw)), z + 20.0, z, z)


@pytest.fixture(scope="module")
def sensors() -> SimulatedSensors:
    return simulate_sensors(circle(), SensorSpec(gps_denied_from_s=45.0), 4, LTP)


@pytest.fixture(scope="module")
def tlog(sensors: SimulatedSensors, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tlog(tmp_path_factory.mktemp("tlog") / "sim.tlog", sensors, LTP)


def records(data: bytes) -> list[tuple[int, Any, bytes]]:
    """(receive µs, decoded message, raw packet) of every record; asserts the exact layout."""
    parser = mavlink.MAVLink(None)
    out, pos = [], 0
    while pos < len(data):
        (stamp,) = struct.unpack(">Q", data[pos:pos + 8])
        packet_start = pos + 8
        assert data[packet_start] == 0xFD, "not a MAVLink 2 packet"
        length, incompat = data[packet_start + 1], data[packet_start + 2]
        end = packet_start + 12 + length + (13 if incompat & 1 else 0)
        packet = data[packet_start:end]
        out.append((stamp, parser.decode(bytearray(packet)), packet))
        pos = end
    assert pos == len(data)
    return out


@pytest.fixture(scope="module")
def parsed(tlog: Path) -> list[tuple[int, Any, bytes]]:
    return records(tlog.read_bytes())


def by_type(parsed: list, name: str, sysid: int = 1) -> list[tuple[int, Any]]:
    return [(s, m) for s, m, _ in parsed if m.get_type() == name and m.get_srcSystem() == sysid]


def test_layout_counts_and_both_system_ids(parsed: list, sensors: SimulatedSensors) -> None:
    stamps = [s for s, _, _ in parsed]
    assert stamps == sorted(stamps)
    counts = Counter((m.get_type(), m.get_srcSystem()) for _, m, _ in parsed)
    assert counts[("ATTITUDE", 1)] == len(sensors.attitude)
    assert counts[("VFR_HUD", 1)] == len(sensors.air)
    assert counts[("GPS_RAW_INT", 1)] == len(sensors.gps)
    assert counts[("GLOBAL_POSITION_INT", 1)] == len(sensors.global_position)
    assert counts[("SYSTEM_TIME", 1)] == len(sensors.system_time_t_s)
    assert counts[("HEARTBEAT", 1)] == len(sensors.heartbeat_t_s)
    assert abs(counts[("HEARTBEAT", GCS_SYSID)] - len(sensors.heartbeat_t_s)) <= 1
    assert set(counts) == {(k, 1) for k in ("ATTITUDE", "VFR_HUD", "GPS_RAW_INT",
                                             "GLOBAL_POSITION_INT", "SYSTEM_TIME", "HEARTBEAT")} | {
        ("HEARTBEAT", GCS_SYSID)}
    _, hb = by_type(parsed, "HEARTBEAT")[0]
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_FIXED_WING,
                                       mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    _, gcs = by_type(parsed, "HEARTBEAT", GCS_SYSID)[0]
    assert (gcs.type, gcs.autopilot) == (mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID)
    # the autopilot's sequence numbers run on in file order: receive order is send order
    seq = [m.get_seq() for _, m, _ in parsed if m.get_srcSystem() == 1]
    assert all((b - a) % 256 == 1 for a, b in zip(seq, seq[1:], strict=False))


def test_receive_stamps_are_boot_unix_plus_receive_time(parsed: list,
                                                        sensors: SimulatedSensors) -> None:
    streams = {"ATTITUDE": sensors.attitude_rx_s, "VFR_HUD": sensors.air_rx_s,
               "GPS_RAW_INT": sensors.gps_rx_s, "GLOBAL_POSITION_INT": sensors.global_position_rx_s,
               "SYSTEM_TIME": sensors.system_time_rx_s, "HEARTBEAT": sensors.heartbeat_rx_s}
    for name, rx in streams.items():
        stamps = [s for s, _ in by_type(parsed, name)]
        assert stamps == [BOOT_US + round(r * 1e6) for r in rx.tolist()], name
    for _, m in by_type(parsed, "SYSTEM_TIME"):
        assert m.time_unix_usec == BOOT_US + m.time_boot_ms * 1000


def test_values_round_trip_to_encoding_precision(parsed: list, sensors: SimulatedSensors) -> None:
    for (_, m), a in zip(by_type(parsed, "ATTITUDE"), sensors.attitude, strict=True):
        assert m.time_boot_ms / 1000.0 == a.t_s
        assert (m.roll, m.pitch, m.yaw, m.yawspeed) == (a.roll_rad, a.pitch_rad, a.yaw_rad,
                                                        a.yawspeed_rps)
    for (_, m), air in zip(by_type(parsed, "VFR_HUD"), sensors.air, strict=True):
        assert (m.airspeed, m.groundspeed, float(m.heading), m.alt, m.climb) == (
            air.airspeed_eas_mps, air.groundspeed_mps, air.heading_deg, air.alt_amsl_m,
            air.climb_mps)
        assert m.throttle == sensors.spec.throttle_pct
    for (_, m), r in zip(by_type(parsed, "GPS_RAW_INT"), sensors.gps_raw, strict=True):
        assert (m.time_usec, m.fix_type, m.lat, m.lon, m.alt, m.eph, m.epv, m.vel, m.cog,
                m.satellites_visible, m.h_acc, m.v_acc, m.vel_acc) == (
            r.time_usec, r.fix_type, r.lat, r.lon, r.alt, r.eph, r.epv, r.vel, r.cog,
            r.satellites_visible, r.h_acc, r.v_acc, r.vel_acc)
    no_fix = [m for _, m in by_type(parsed, "GPS_RAW_INT") if m.fix_type < 2]
    assert no_fix and {(m.lat, m.lon, m.eph) for m in no_fix} == {(0, 0, 65535)}
    for (_, m), g in zip(by_type(parsed, "GLOBAL_POSITION_INT"), sensors.global_position,
                         strict=True):
        got = (m.time_boot_ms / 1e3, m.lat / 1e7, m.lon / 1e7, m.alt / 1e3, m.relative_alt / 1e3,
               m.vx / 100, m.vy / 100, m.vz / 100, m.hdg / 100)
        assert g.heading_deg is not None
        want = (g.t_s, g.lat_deg, g.lon_deg, g.alt_amsl_m, g.relative_alt_m, g.vel_n_mps,
                g.vel_e_mps, g.vel_d_mps, g.heading_deg)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_pymavlink_reads_it_as_a_tlog(tlog: Path, sensors: SimulatedSensors) -> None:
    conn = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    counts: Counter[str] = Counter()
    first_stamp = None
    while (msg := conn.recv_match(type="ATTITUDE")) is not None:
        counts[msg.get_type()] += 1
        first_stamp = first_stamp or msg._timestamp
    conn.close()
    assert counts["ATTITUDE"] == len(sensors.attitude)
    assert first_stamp == pytest.approx(DEFAULT_BOOT_UNIX_TIME_S + sensors.attitude_rx_s[0],
                                        abs=1e-6)


def test_same_inputs_same_bytes(sensors: SimulatedSensors, tlog: Path, tmp_path: Path) -> None:
    again = write_tlog(tmp_path / "again.tlog", sensors, LTP)
    assert again.read_bytes() == tlog.read_bytes()
    resimulated = simulate_sensors(circle(), sensors.spec, sensors.seed, LTP)
    assert write_tlog(tmp_path / "re.tlog", resimulated, LTP).read_bytes() == tlog.read_bytes()
    other = write_tlog(tmp_path / "other.tlog", sensors, LTP, boot_unix_time_s=1.8e9)
    assert other.read_bytes() != tlog.read_bytes()
    quiet = write_tlog(tmp_path / "quiet.tlog", sensors, LTP, gcs_heartbeats=False)
    assert all(m.get_srcSystem() == 1 for _, m, _ in records(quiet.read_bytes()))


def test_write_is_atomic_and_inputs_are_checked(sensors: SimulatedSensors, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "crash.tlog"

    def crash(*_: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr("logs.tlog_writer.os.replace", crash)
    with pytest.raises(OSError, match="disk full"):
        write_tlog(target, sensors, LTP)
    assert list(tmp_path.iterdir()) == []  # neither the log nor its temporary file
    monkeypatch.undo()
    with pytest.raises(InputError, match="does not exist"):
        write_tlog(tmp_path / "missing" / "x.tlog", sensors, LTP)
    with pytest.raises(InputError, match="simulated in"):
        write_tlog(target, sensors, LocalTangentPlane(10.0, 10.0))
    with pytest.raises(InputError, match="sysid 255"):
        write_tlog(target, sensors, LTP, sysid=GCS_SYSID)
    assert not target.exists()


def test_project_reader_round_trip(tlog: Path, sensors: SimulatedSensors) -> None:
    reader = pytest.importorskip("logs.tlog_reader")
    log = reader.read_tlog(tlog)
    assert (log.report.sysid, log.report.compid) == (1, 1)
    assert len(log.attitude) == len(sensors.attitude)
    for got, want in zip(log.attitude, sensors.attitude, strict=True):
        assert got.t_s == want.t_s and got.yaw_rad == want.yaw_rad
    fixes = [g for g in sensors.gps if g.has_3d_fix]
    got_fixes = [g for g in log.gps if g.has_3d_fix]
    np.testing.assert_allclose([(g.t_s, g.lat_deg, g.lon_deg) for g in got_fixes],
                               [(g.t_s, g.lat_deg, g.lon_deg) for g in fixes], rtol=0, atol=1e-9)
    assert len(log.global_position) == len(sensors.global_position)
    assert len(log.air_data) == len(sensors.air)
    assert [a.airspeed_eas_mps for a in log.air_data] == [a.airspeed_eas_mps for a in sensors.air]
    # VFR_HUD has no time field: the reader places it from its receive stamp (within the jitter)
    dt = np.array([a.t_s - b.t_s for a, b in zip(log.air_data, sensors.air, strict=True)])
    assert np.max(np.abs(dt)) < 0.2
