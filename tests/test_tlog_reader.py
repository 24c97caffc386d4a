"""Tests of logs.tlog_reader: synthetic tlogs (always) and the real logs in ../shared/data."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fusion.errors import InputError, MissingStreamError
from logs.tlog_reader import fit_receive_clock, read_tlog
from tests.conftest import shared_path

ALFA = ("flights", "alfa_carbonz_2018-07-18_engine_failure.tlog")
UNIX0 = 1.7e9  # Unix time of boot 0 in the synthetic logs
LINK_S = 0.05  # link latency: receive stamp = Unix time of sending + LINK_S


class TlogBuilder:
    """Writes MAVLink v2 packets, each after its 8-byte big-endian receive stamp (microseconds)."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.mavs: dict[tuple[int, int], mavlink2.MAVLink] = {}

    def add(self, recv_s: float, src: tuple[int, int], name: str, **fields: float) -> None:
        mav = self.mavs.setdefault(src, mavlink2.MAVLink(None, srcSystem=src[0],
                                                         srcComponent=src[1]))
        msg = getattr(mav, name.lower() + "_encode")(**fields)
        self.chunks.append(struct.pack(">Q", int(round(recv_s * 1e6))) + msg.pack(mav))

    def write(self, path: Path) -> Path:
        path.write_bytes(b"".join(self.chunks))
        return path


def _heartbeat(b: TlogBuilder, recv: float, src: tuple[int, int], mav_type: int,
               autopilot: int) -> None:
    b.add(recv, src, "HEARTBEAT", type=mav_type, autopilot=autopilot, base_mode=0, custom_mode=0,
          system_status=4)


def synthetic_log(path: Path, *, with_attitude: bool = True, reboot_at_s: float | None = None,
                  duration_s: float = 30.0) -> Path:
    """Autopilot (1,1) at 10 Hz plus a GCS (255,190), a companion (1,191) and a second vehicle
    (2,1) that must all be filtered out. Receive stamps = Unix send time + LINK_S."""
    b = TlogBuilder()
    boot_offset = 0.0
    for k in range(int(duration_s * 10)):
        t = k / 10.0
        if reboot_at_s is not None and t >= reboot_at_s and boot_offset == 0.0:
            boot_offset = reboot_at_s  # boot time restarts at 0
        tb = t - boot_offset
        recv = UNIX0 + t + LINK_S
        ms = int(round(tb * 1000))
        if k % 10 == 0:
            _heartbeat(b, recv, (1, 1), 1, 3)  # fixed wing, ArduPilot
            _heartbeat(b, recv, (2, 1), 1, 3)
        if k % 5 == 0:
            _heartbeat(b, recv, (255, 190), 6, 8)  # GCS: more heartbeats than the autopilot
            _heartbeat(b, recv, (1, 191), 18, 8)  # onboard controller, autopilot invalid
        if with_attitude:
            roll = math.nan if k == 7 else 0.1 * math.sin(t)
            b.add(recv, (1, 1), "ATTITUDE", time_boot_ms=ms, roll=roll, pitch=0.05,
                  yaw=math.pi - 0.01 * k % (2 * math.pi), rollspeed=0.0, pitchspeed=0.0,
                  yawspeed=0.1)
            if k == 12:  # the same sample twice (e.g. forwarded by two links)
                b.add(recv, (1, 1), "ATTITUDE", time_boot_ms=ms, roll=roll, pitch=0.05,
                      yaw=0.0, rollspeed=0.0, pitchspeed=0.0, yawspeed=0.1)
            b.add(recv, (2, 1), "ATTITUDE", time_boot_ms=ms + 3, roll=1.0, pitch=0.0, yaw=0.0,
                  rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0)
        known = k >= 3
        b.add(recv + 0.001, (1, 1), "GLOBAL_POSITION_INT", time_boot_ms=ms,
              lat=604000000 + k if known else 0, lon=224600000 if known else 0, alt=120000,
              relative_alt=100000, vx=2000, vy=0, vz=0, hdg=65535)
        b.add(recv + 0.002, (1, 1), "VFR_HUD", airspeed=15.0 + 0.1 * k, groundspeed=20.0,
              heading=90, throttle=50, alt=120.0 + tb, climb=0.0)
        if k % 2 == 0:
            b.add(recv + 0.003, (1, 1), "GPS_RAW_INT", time_usec=int(round((UNIX0 + t) * 1e6)),
                  fix_type=0 if k < 4 else 3, lat=0 if k < 4 else 604000000, lon=0 if k < 4 else
                  224600000, alt=121000, eph=65535 if k < 6 else 120, epv=65535, vel=2000,
                  cog=9000, satellites_visible=255 if k < 6 else 9, h_acc=0 if k < 10 else 1500)
    return b.write(path)


# ------------------------------------------------------------------------------------------------
# Synthetic logs (no shared data needed)
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synthetic_log(tmp_path_factory.mktemp("tlog") / "synthetic.tlog")


def test_synthetic_source_filtering_and_counts(synth: Path) -> None:
    log = read_tlog(synth)
    r = log.report
    assert (r.sysid, r.compid) == (1, 1)  # not the GCS, whose heartbeats are more frequent
    assert set(r.other_sources) == {"2:1", "255:190", "1:191"}
    assert r.message_counts["ATTITUDE"] == 301  # 300 + one duplicate
    assert len(log.attitude) == 299  # of 301: one NaN and one duplicate dropped
    assert r.skip_reasons["ATTITUDE: duplicate time"] == 1
    assert sum(n for k, n in r.skip_reasons.items() if k.startswith("ATTITUDE: invalid")) == 1
    assert r.skipped["ATTITUDE"] == 2
    assert all(s.roll_rad != 1.0 for s in log.attitude)  # the second vehicle's attitude is out
    assert r.corrupt_packets == 0 and r.truncated_tail_bytes == 0 and r.reboots == 0
    assert math.isclose(r.streams["ATTITUDE"].rate_hz, 10.0, rel_tol=0.01)


def test_synthetic_vfr_hud_placed_on_boot_time(synth: Path) -> None:
    log = read_tlog(synth)
    clock = log.report.receive_clock
    assert clock is not None
    assert clock.slope == pytest.approx(1.0, abs=1e-6)
    assert clock.rms_s < 1e-3
    t = np.array([s.t_s for s in log.air_data])
    k = np.round((np.array([s.airspeed_eas_mps for s in log.air_data]) - 15.0) / 0.1)
    # VFR_HUD k was sent 2 ms after ATTITUDE k (boot time k / 10): placed within 1 ms of that
    np.testing.assert_allclose(t, k / 10.0 + 0.002, atol=1e-3)
    assert np.all(np.diff(t) > 0)


def test_synthetic_gps_sentinels_and_unix_time(synth: Path) -> None:
    log = read_tlog(synth)
    r = log.report
    assert r.skip_reasons["GPS_RAW_INT: lat/lon unknown (0, 0)"] == 2  # k = 0, 2
    assert "Unix" in r.gps_time_source
    gps = log.gps
    t = np.array([g.t_s for g in gps])
    # Unix time_usec -> boot through the receive-clock fit: early by the link latency only
    np.testing.assert_allclose(t, np.arange(4, 300, 2) / 10.0 - LINK_S, atol=2e-3)
    assert gps[0].hdop is None and gps[0].satellites_visible is None  # eph 65535, sats 255
    assert gps[-1].hdop == pytest.approx(1.2) and gps[-1].satellites_visible == 9
    assert gps[0].h_acc_m is None and gps[-1].h_acc_m == pytest.approx(1.5)  # h_acc 0, 1500 mm
    assert gps[-1].vel_e_mps == pytest.approx(20.0) and abs(gps[-1].vel_n_mps) < 1e-9
    assert log.global_position[0].heading_deg is None  # hdg 65535
    assert r.skip_reasons["GLOBAL_POSITION_INT: lat/lon unknown (0, 0)"] == 3


def test_sysid_override(synth: Path) -> None:
    log = read_tlog(synth, sysid=2)
    assert (log.report.sysid, log.report.compid) == (2, 1)
    assert len(log.attitude) == 300 and all(s.roll_rad == 1.0 for s in log.attitude)
    assert not log.air_data  # vehicle 2 sends no VFR_HUD
    with pytest.raises(MissingStreamError, match="VFR_HUD"):
        read_tlog(synth, sysid=2, require=("VFR_HUD",))


def test_reboot_keeps_longest_segment(tmp_path: Path) -> None:
    log = read_tlog(synthetic_log(tmp_path / "reboot.tlog", reboot_at_s=10.0, duration_s=35.0))
    r = log.report
    assert r.reboots == 1 and len(r.segments) == 2 and r.kept_segment == 1
    assert r.segments[1] == pytest.approx((0.0, 24.9))
    assert any("reboot" in w for w in r.warnings)
    t = np.array([s.t_s for s in log.attitude])
    assert t.min() >= 0.0 and t.max() == pytest.approx(24.9) and len(t) == 250
    t_air = np.array([s.t_s for s in log.air_data])
    assert t_air.min() >= -0.01 and t_air.max() <= 24.92 and len(t_air) == 250


def test_missing_attitude(tmp_path: Path) -> None:
    path = synthetic_log(tmp_path / "noatt.tlog", with_attitude=False)
    log = read_tlog(path)
    assert not log.attitude
    assert len(log.air_data) == 300  # placed through GLOBAL_POSITION_INT instead
    with pytest.raises(MissingStreamError, match="ATTITUDE") as err:
        read_tlog(path, require=("ATTITUDE",))
    assert "\n" not in str(err.value)


def test_truncated_and_corrupted_synthetic(synth: Path, tmp_path: Path) -> None:
    data = synth.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[:-17])
    log = read_tlog(cut)
    assert log.report.truncated_tail_bytes > 0
    assert any("truncated" in w for w in log.report.warnings)
    assert len(log.attitude) == 299
    bad = bytearray(data)
    rng = np.random.default_rng(5)
    for p in rng.choice(np.arange(200, len(bad) - 200), size=40, replace=False):
        bad[p] ^= 0x5A
    broken = tmp_path / "broken.tlog"
    broken.write_bytes(bytes(bad))
    log = read_tlog(broken)
    assert 1 <= log.report.corrupt_packets <= 80
    assert len(log.attitude) >= 299 - 40
    assert all(0.0 <= s.t_s <= 30.0 for s in log.air_data)


def test_truncated_packet_of_a_new_type(tmp_path: Path) -> None:
    """pymavlink's indexing reader raises AttributeError when the first packet of a message type
    is cut short at the end of the file; the reader falls back to the sequential reader."""
    base = synthetic_log(tmp_path / "short.tlog", duration_s=3.0)
    b = TlogBuilder()
    b.add(UNIX0 + 3.1, (1, 1), "SYSTEM_TIME", time_unix_usec=0, time_boot_ms=3100)
    path = tmp_path / "cut_new_type.tlog"
    path.write_bytes(base.read_bytes() + b.chunks[0][:-5])
    log = read_tlog(path)
    assert len(log.attitude) == 29  # 30 sent, one NaN
    assert log.report.truncated_tail_bytes > 0
    assert any("pymavlink failed" in w for w in log.report.warnings)  # fallback reader used


def test_bad_inputs(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        read_tlog(tmp_path / "absent.tlog")
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8) & 0x7F))
    with pytest.raises(InputError, match="no MAVLink packets"):
        read_tlog(junk)
    with pytest.raises(InputError, match="unknown stream"):
        read_tlog(junk, require=("ATTITUDES",))


def test_clock_fit_resists_garbage_stamps() -> None:
    rng = np.random.default_rng(2)
    boot = np.arange(0.0, 100.0, 0.1)
    recv = 1.5e9 + 3.0 + boot / 1.001 + rng.normal(0.0, 0.01, boot.size)
    recv[::37] = rng.uniform(0.0, 3e11, recv[::37].size)  # corrupt stamps
    fit = fit_receive_clock(recv, boot)
    assert fit is not None
    assert fit.slope == pytest.approx(1.001, abs=1e-3)
    assert fit.n_inliers >= boot.size - boot[::37].size
    assert fit.rms_s < 0.02  # 1-sigma jitter is 10 ms: within 2 sigma
    assert fit_receive_clock([1.0, 2.0], [1.0, 2.0]) is None


# ------------------------------------------------------------------------------------------------
# Real logs
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def alfa_path() -> Path:
    return shared_path(*ALFA)


def test_alfa_streams(alfa_path: Path) -> None:
    log = read_tlog(alfa_path, require=("ATTITUDE", "VFR_HUD", "GPS_RAW_INT"))
    r = log.report
    assert (r.sysid, r.compid) == (1, 1)
    assert r.warnings == () and r.corrupt_packets == 0 and r.reboots == 0
    att = r.streams["ATTITUDE"]
    assert att.count == 2531 and 18.5 < att.rate_hz < 19.5
    assert att.t_last_s - att.t_first_s == pytest.approx(132.3, abs=0.1)
    gps = r.streams["GPS_RAW_INT"]
    assert gps.count == 662 and 4.9 < gps.rate_hz < 5.1
    assert "Unix" in r.gps_time_source  # time_usec is Unix time in this log
    assert gps.t_first_s > -0.1 and gps.t_last_s < 132.5
    airspeed = np.array([s.airspeed_eas_mps for s in log.air_data])
    assert 9.3 < airspeed.min() < 9.6 and 19.9 < airspeed.max() < 20.1
    assert r.streams["VFR_HUD"].count == 2471
    assert r.receive_clock is not None and r.receive_clock.rms_s < 0.01
    rel = np.array([s.relative_alt_m for s in log.global_position])
    assert 27.0 < rel.min() < 30.0 and 56.0 < rel.max() < 58.0
    assert all(g.has_3d_fix and g.hdop is not None and g.h_acc_m is None for g in log.gps)
    for stream in (log.attitude, log.air_data, log.gps, log.global_position):
        assert np.all(np.diff([s.t_s for s in stream]) > 0)


def test_alfa_damaged_copies(alfa_path: Path, tmp_path: Path) -> None:
    data = alfa_path.read_bytes()
    cut = tmp_path / "alfa_cut.tlog"
    cut.write_bytes(data[:-30])
    log = read_tlog(cut)
    assert log.report.truncated_tail_bytes > 0 and len(log.attitude) >= 2529
    bad = bytearray(data)
    rng = np.random.default_rng(11)
    for p in rng.choice(np.arange(100, len(bad) - 100), size=60, replace=False):
        bad[p] ^= 0xFF
    broken = tmp_path / "alfa_broken.tlog"
    broken.write_bytes(bytes(bad))
    log = read_tlog(broken)
    assert 1 <= log.report.corrupt_packets <= 120
    assert any("corrupt" in w for w in log.report.warnings)
    assert len(log.attitude) >= 2531 - 60
    assert all(-2.0 <= s.t_s <= 134.5 for s in log.air_data)


def test_alfa_without_attitude(alfa_path: Path, tmp_path: Path) -> None:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(alfa_path), dialect="ardupilotmega")
    chunks = []
    while (msg := conn.recv_match()) is not None:
        if msg.get_type() not in ("ATTITUDE", "BAD_DATA"):
            chunks.append(struct.pack(">Q", int(round(msg._timestamp * 1e6))) + msg.get_msgbuf())
    conn.close()
    path = tmp_path / "alfa_noatt.tlog"
    path.write_bytes(b"".join(chunks))
    with pytest.raises(MissingStreamError, match="no usable ATTITUDE"):
        read_tlog(path, require=("ATTITUDE",))
    assert len(read_tlog(path).air_data) == 2471


def test_sitl_log() -> None:
    log = read_tlog(shared_path("tlogs", "arduplane_sitl_uavlogviewer.tlog"))
    r = log.report
    assert (r.sysid, r.compid) == (1, 1)  # the GCS 250:250 sends ten times more heartbeats
    assert r.other_sources["250:250"] > 1000
    assert r.corrupt_packets > 100 and r.reboots == 1
    assert r.segments[r.kept_segment][1] - r.segments[r.kept_segment][0] > 290.0
    assert r.skip_reasons["GPS_RAW_INT: lat/lon unknown (0, 0)"] > 0
    assert all(g.lat_deg != 0.0 for g in log.gps)
    assert r.receive_clock is not None and r.receive_clock.slope > 10.0  # compressed stamps
    assert any("fit boot time poorly" in w for w in r.warnings)


def test_quadcopter_log() -> None:
    log = read_tlog(shared_path("tlogs", "quadcopter_real_phoenix_m1.tlog"))
    r = log.report
    assert (r.sysid, r.compid) == (1, 1)
    assert {"255:190", "51:68"} <= set(r.other_sources)
    assert r.reboots == 1 and r.kept_segment == 1
    assert r.streams["ATTITUDE"].max_gap_s > 18.0
    assert r.streams["ATTITUDE"].t_first_s > 25.0  # the pre-reboot segment was dropped
    assert r.message_counts["HEARTBEAT"] == 722
