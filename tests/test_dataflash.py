"""Tests of logs.dataflash_reader (and the read_flight_log dispatch): synthetic DataFlash logs
written here record by record (always), and the real ArduPlane log in ../shared/data."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from fusion.config import FbnavConfig
from fusion.errors import InputError, MissingStreamError
from logs import mcap_io as ch
from logs.dataflash_reader import GPS_EPOCH_UNIX_S, GPS_LEAP_S, read_dataflash
from logs.flight_log import read_flight_log
from logs.replay import ReplayInputs, replay
from tests.conftest import shared_path

REAL = ("dataflash", "arduplane_ground_pyflightcoach_0004.bin")
LAT0, LON0, ALT0 = 60.4047, 22.4659, 140.0
GWK, GMS0 = 2300, 200_000_000  # GPS week and ms of week at boot

# DataFlash format characters: (struct code, scale applied when writing physical values)
_CODES = {"B": ("B", 1), "b": ("b", 1), "H": ("H", 1), "h": ("h", 1), "I": ("I", 1),
          "i": ("i", 1), "Q": ("Q", 1), "f": ("f", None), "c": ("h", 100), "C": ("H", 100),
          "e": ("i", 100), "E": ("I", 100), "L": ("i", 1e7), "n": ("4s", None),
          "N": ("16s", None), "Z": ("64s", None)}
FORMATS = {
    "ATT": (129, "QccccCCCCB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF"),
    "ARSP": (130, "QBffcffBBfB", "TimeUS,I,Airspeed,DiffPress,Temp,RawPress,Offset,U,H,Hfp,Pri"),
    "GPS": (131, "QBBIHBcLLeffffB",
            "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U"),
    "GPA": (132, "QBCCCCfBIHf", "TimeUS,I,VDop,HAcc,VAcc,SAcc,YAcc,VV,SMS,Delta,Und"),
    "POS": (133, "QLLfff", "TimeUS,Lat,Lng,Alt,RelHomeAlt,RelOriginAlt"),
    "XKF1": (134, "QBccCfffffffccce", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH"),
    "MSG": (135, "QZ", "TimeUS,Message"),
}


class DataflashBuilder:
    """Writes FMT records and then data records in physical units (scaled like ArduPilot)."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        fmt_body = struct.pack("<BB4s16s64s", 128, 89, b"FMT", b"BBnNZ",
                               b"Type,Length,Name,Format,Columns")
        self.chunks.append(b"\xa3\x95\x80" + fmt_body)
        for name, (type_id, fmt, cols) in FORMATS.items():
            length = 3 + struct.calcsize("<" + "".join(_CODES[c][0] for c in fmt))
            self.chunks.append(b"\xa3\x95\x80" + struct.pack(
                "<BB4s16s64s", type_id, length, name.encode(), fmt.encode(), cols.encode()))

    def add(self, name: str, **values: float | str) -> None:
        type_id, fmt, cols = FORMATS[name]
        packed = []
        for code, col in zip(fmt, cols.split(","), strict=True):
            v = values.get(col, 0)
            scode, scale = _CODES[code]
            if scode.endswith("s"):
                packed.append(str(v).encode())
            elif scale is None:
                packed.append(float(v))
            else:
                packed.append(int(round(float(v) * scale)))
        body = struct.pack("<" + "".join(_CODES[c][0] for c in fmt), *packed)
        self.chunks.append(b"\xa3\x95" + bytes([type_id]) + body)

    def write(self, path: Path) -> Path:
        path.write_bytes(b"".join(self.chunks))
        return path


def straight_flight(path: Path, *, duration_s: float = 30.0, airspeed: bool = True,
                    vehicle: str = "ArduPlane V4.5.1", time_spike_at: int | None = None,
                    reboot_after_s: float | None = None) -> Path:
    """North at 20 m/s, yaw 350 deg (AHRS) then 10 deg: ATT/ARSP/POS/XKF1 10 Hz, GPS+GPA 5 Hz."""
    b = DataflashBuilder()
    b.add("MSG", TimeUS=1000, Message=vehicle)
    boot_shift = 0.0
    for k in range(int(duration_s * 10)):
        t = 1.0 + k / 10.0
        if reboot_after_s is not None and t >= 1.0 + reboot_after_s and boot_shift == 0.0:
            boot_shift = t - 0.5  # the clock restarts at 0.5 s
        tb = t - boot_shift
        us = int(round(tb * 1e6))
        att_us = us
        if time_spike_at is not None and k == time_spike_at:
            att_us += 3_000_000_000  # one ATT with a corrupted TimeUS: 50 min in the future
        north = 20.0 * (t - 1.0)
        lat = LAT0 + north / 111_400.0
        yaw = 350.0 if k < 50 else 10.0
        b.add("ATT", TimeUS=att_us, Roll=1.5, Pitch=2.0, Yaw=yaw, DesYaw=yaw)
        if airspeed:
            b.add("ARSP", TimeUS=us + 100, Airspeed=19.5, Temp=20.0)
        b.add("POS", TimeUS=us + 200, Lat=lat, Lng=LON0, Alt=ALT0 + 0.5, RelHomeAlt=100.0)
        b.add("XKF1", TimeUS=us + 300, VN=20.0, VE=0.1, VD=-0.2, Yaw=yaw)
        if k % 2 == 0:
            gms = GMS0 + int(round(t * 1000))
            b.add("GPS", TimeUS=us + 400, Status=3, GMS=gms, GWk=GWK, NSats=12, HDop=0.8,
                  Lat=lat, Lng=LON0, Alt=ALT0, Spd=20.0, GCrs=0.0)
            b.add("GPA", TimeUS=us + 400, HAcc=1.5, VAcc=2.5, SMS=gms % 60000)
    return b.write(path)


# ------------------------------------------------------------------------------------------------
# Synthetic logs
# ------------------------------------------------------------------------------------------------


def test_streams_units_and_timeline(tmp_path: Path) -> None:
    log = read_flight_log(straight_flight(tmp_path / "flight.bin"), require=(
        "ATTITUDE", "VFR_HUD", "GPS_RAW_INT", "GLOBAL_POSITION_INT"))
    r = log.report
    assert r.log_format == "dataflash" and r.vehicle.startswith("ArduPlane")
    assert r.warnings == () and r.corrupt_packets == 0 and r.truncated_tail_bytes == 0
    att = r.streams["ATTITUDE"]
    assert (att.count, att.t_first_s, att.t_last_s) == (300, 1.0, pytest.approx(30.9))
    assert r.streams["GPS_RAW_INT"].count == 150 and 4.9 < r.streams["GPS_RAW_INT"].rate_hz < 5.1
    assert r.stream_sources["VFR_HUD"].startswith("ARSP")
    yaw = np.array([a.yaw_rad for a in log.attitude])
    assert yaw[0] == pytest.approx(math.radians(-10.0)) and yaw[-1] == pytest.approx(
        math.radians(10.0))
    assert log.attitude[0].roll_rad == pytest.approx(math.radians(1.5))
    air = log.air_data[0]
    assert air.airspeed_eas_mps == pytest.approx(19.5) and air.t_s == pytest.approx(1.0001)
    assert air.alt_amsl_m == pytest.approx(ALT0 + 0.5, abs=1e-3)  # POS altitude (AMSL)
    g = log.gps[3]
    assert g.h_acc_m == pytest.approx(1.5) and g.hdop == pytest.approx(0.8)
    assert g.vel_n_mps == pytest.approx(20.0) and abs(g.vel_e_mps) < 1e-9
    assert g.fix_type == 3 and g.satellites_visible == 12
    assert log.global_position[0].vel_n_mps == pytest.approx(20.0)
    expected_utc = GPS_EPOCH_UNIX_S + GWK * 604800.0 + GMS0 / 1000.0 - GPS_LEAP_S
    assert r.utc_minus_boot_s == pytest.approx(expected_utc, abs=2e-3)  # GMS in whole ms


def test_missing_airspeed_and_other_vehicle(tmp_path: Path) -> None:
    path = straight_flight(tmp_path / "copter.bin", airspeed=False, vehicle="ArduCopter V4.5.1")
    log = read_dataflash(path)
    assert not log.air_data
    assert any("no airspeed at all" in w for w in log.report.warnings)
    assert any("ArduCopter" in w and "fixed-wing" in w for w in log.report.warnings)
    with pytest.raises(MissingStreamError, match="ARSP") as info:
        read_flight_log(path, require=("VFR_HUD",))
    assert "\n" not in str(info.value)
    with pytest.raises(MissingStreamError, match="ARSP"):
        replay(ReplayInputs(path), FbnavConfig(), tmp_path / "x.mcap")


def test_reboot_and_corrupt_time(tmp_path: Path) -> None:
    log = read_dataflash(straight_flight(tmp_path / "reboot.bin", reboot_after_s=10.0))
    r = log.report
    assert r.reboots == 1 and r.kept_segment == 1
    assert r.streams["ATTITUDE"].count == 200 and r.streams["ATTITUDE"].t_first_s == 0.5
    log = read_dataflash(straight_flight(tmp_path / "spike.bin", time_spike_at=120))
    assert log.report.reboots == 0 and len(log.attitude) == 299
    assert any("implausible TimeUS" in w for w in log.report.warnings)
    assert max(a.t_s for a in log.attitude) < 31.0


def test_damaged_synthetic_copies(tmp_path: Path) -> None:
    data = straight_flight(tmp_path / "f.bin").read_bytes()
    cut = tmp_path / "cut.bin"
    cut.write_bytes(data[:-7])
    log = read_flight_log(cut)
    assert log.report.truncated_tail_bytes > 0 and len(log.attitude) >= 299
    assert any("truncated" in w for w in log.report.warnings)
    bad = bytearray(data)
    header = data.index(b"\xa3\x95\x81", 2000)  # an ATT record's header
    bad[header] ^= 0xFF
    broken = tmp_path / "broken.bin"
    broken.write_bytes(bytes(bad))
    log = read_flight_log(broken)
    assert log.report.corrupt_packets >= 1 and len(log.attitude) == 299
    assert any("corrupt byte" in w for w in log.report.warnings)


def test_dispatch_and_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        read_flight_log(tmp_path / "absent.bin")
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(InputError, match="DataFlash"):
        read_flight_log(junk)
    with pytest.raises(InputError, match="unknown stream"):
        read_dataflash(straight_flight(tmp_path / "f.bin"), require=("ATT",))


def test_replay_accepts_dataflash(tmp_path: Path) -> None:
    """A .bin replays like a tlog (GPS and dead reckoning, no video)."""
    path = straight_flight(tmp_path / "flight.bin")
    result = replay(ReplayInputs(path), FbnavConfig(), tmp_path / "run.mcap")
    assert result.samples["attitude"] == 300 and result.samples["gps"] == 150
    sols = [m.decode() for m in ch.read_messages(tmp_path / "run.mcap", [ch.NAV_SOLUTION])]
    assert len(sols) > 200 and sols[-1]["mode"] == "GPS"
    north_true = 20.0 * (sols[-1]["t_s"] - 1.0)  # metres north of the first GPS fix
    assert sols[-1]["north_m"] == pytest.approx(north_true, abs=3.0 * sols[-1]["eph_m"] + 0.5)


# ------------------------------------------------------------------------------------------------
# The real ArduPlane DataFlash log
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_path() -> Path:
    return shared_path(*REAL)


def test_real_log_streams(real_path: Path) -> None:
    log = read_flight_log(real_path)
    r = log.report
    assert r.vehicle.startswith("ArduPlane V4.2.3") and r.reboots == 0
    att, gps, pos = (r.streams[k] for k in ("ATTITUDE", "GPS_RAW_INT", "GLOBAL_POSITION_INT"))
    assert att.count == 2375 and att.t_first_s == pytest.approx(4.856, abs=1e-3)
    assert att.t_last_s == pytest.approx(104.299, abs=1e-3) and 23.0 < att.rate_hz < 25.0
    assert gps.count == 350 and gps.t_first_s == pytest.approx(33.56, abs=0.01)
    assert gps.t_last_s == pytest.approx(104.26, abs=0.01)
    assert r.skip_reasons["GPS_RAW_INT: lat/lon unknown (0, 0)"] == 111
    assert pos.count == 362 and pos.t_first_s == pytest.approx(87.54, abs=0.01)
    assert not log.air_data and any("no airspeed at all" in w for w in r.warnings)
    assert any("did not move" in w for w in r.warnings)
    assert all(abs(g.lat_deg - 51.6416) < 1e-3 and abs(g.lon_deg + 2.5257) < 1e-3
               for g in log.gps if g.fix_type >= 3)
    assert r.utc_minus_boot_s is not None  # 2025-01-03 (GPS week/ms)
    assert 1735862400.0 < r.utc_minus_boot_s < 1735948800.0
    with pytest.raises(MissingStreamError, match="air data"):
        read_flight_log(real_path, require=("VFR_HUD",))


def test_real_log_damaged_copies(real_path: Path, tmp_path: Path) -> None:
    data = real_path.read_bytes()
    cut = tmp_path / "cut.bin"
    cut.write_bytes(data[: len(data) // 2 + 17])  # ends inside a record
    log = read_flight_log(cut)
    assert log.report.truncated_tail_bytes > 0
    assert any("truncated" in w for w in log.report.warnings)
    assert 1000 < len(log.attitude) < 2375
    bad = bytearray(data)
    rng = np.random.default_rng(5)
    for q in rng.choice(np.arange(5000, len(bad) - 100), size=80, replace=False):
        bad[q] ^= 0xFF
    broken = tmp_path / "broken.bin"
    broken.write_bytes(bytes(bad))
    log = read_flight_log(broken)
    assert log.report.corrupt_packets >= 1
    assert any("corrupt" in w for w in log.report.warnings)
    assert len(log.attitude) >= 2375 - 80
    assert all(4.0 < a.t_s < 105.0 for a in log.attitude)
