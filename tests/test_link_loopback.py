"""The autopilot link with the real vision, against a MAVLink peer on 127.0.0.1.

One short scenario is simulated once per module (``fbnav simulate``'s pipeline into tmp: a 32 s
racetrack over the procedural map, 320×240 camera at 2 Hz, "mild" appearance change). A test
"autopilot" thread (:mod:`tests.link_peer`) streams its telemetry over UDP at ``SCALE`` × real
time while the link's frames come from the scenario's **video** (released at their capture time)
and are localised by the real :class:`vision.localize.robust.RobustLocalizer`. The link knows
only what a real flight has (telemetry, video, camera.toml, the map); the truth (the simulated
trajectory) is used by the assertions only.

Scenarios (boot seconds): GPS drop at 6 s with a map gap (no imagery north of
``GAP_NORTH_M`` in the localiser's map: the turn at about 10–20 s), ardupilot-gps; GPS walking off
at 2 m/s from 6 s, the fix staying 3D; extnav with GPS denied 6–13 s; px4 with GPS lost at 6 s; and
``fbnav link`` itself recording to MCAP (exported back with UTC times); and the link's visual
odometry with a localiser that never fixes, GPS lost at 6 s (on, against off = dead reckoning),
at ``ODOMETRY_SCALE`` × real time. The edge cases (silence,
malformed packets, a camera that stops) use a stand-in localiser in ``test_link_robustness.py``.
Timing tolerances are autopilot seconds and include ``TIMING_MARGIN_S`` for thread scheduling at
the scaled clock on a loaded machine.
"""

from __future__ import annotations

import argparse
import csv
import math
import socket
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fusion.config import FbnavConfig, override
from fusion.link_logic import GPS_EPOCH_UNIX_S, GPS_LEAP_SECONDS, LEAVE_AFTER_S, LEAVE_FACTOR
from logs.sim.scenario import ScenarioSpec
from logs.sim.sensors import SimulatedSensors, simulate_sensors
from logs.sim.simulate import SimulationPlan, plan_simulation, sub_seed, write_scenario
from logs.video import open_frame_source
from tests import link_peer as lp
from tests.test_replay import NoFixLocalizer
from vision.footprint import footprint_valid_fraction
from vision.localize.robust import RobustLocalizer

SCALE = 3.0
TIMING_MARGIN_S = 0.5
LOSS_S = 6.0
DURATION_S = 32.0
FRAME_RATE_HZ = 2.0
GAP_NORTH_M = -40.0
MIN_VALID_OVERLAP = 0.3  # the robust localiser's default: below it a frame is a map-gap no-fix
MAP = "builtin:procedural?size_m=700x700&gsd_m=0.5"
CAMERA_TOML = "width = 320\nheight = 240\nhfov_deg = 60.0\ntilt_down_deg = 45.0\n"


@dataclass(frozen=True)
class Scenario:
    """The simulated flight: its folder (telemetry.tlog, video.mp4, frames.csv, camera.toml) and
    plan (truth trajectory in the map's NED frame, sensors, map, camera)."""

    folder: Path
    plan: SimulationPlan

    def truth_ne(self, t_s: float) -> tuple[float, float]:
        s = self.plan.trajectory.at(np.array([t_s]))
        return float(s.north_m[0]), float(s.east_m[0])

    def truth_alt_m(self, t_s: float) -> float:
        return float(self.plan.trajectory.at(np.array([t_s])).alt_amsl_m[0])

    def frames(self) -> Any:
        cam = self.plan.camera
        return open_frame_source(self.folder / "video.mp4", self.folder / "frames.csv", 0.0,
                                 (cam.width, cam.height))

    def sensors(self, **changes: Any) -> SimulatedSensors:
        spec = replace(self.plan.sensor_spec, telemetry_latency_s=0.0, telemetry_jitter_s=0.0,
                       **changes)
        return simulate_sensors(self.plan.trajectory, spec, sub_seed(self.plan.spec.seed, "sensors"),
                                self.plan.geo_map.ltp)


def simulate_link_scenario(out: Path) -> Scenario:
    """Plan and write the module's scenario into ``out`` (about 5 s of CPU)."""
    out.mkdir(parents=True, exist_ok=True)
    camera = out / "nominal_camera.toml"
    camera.write_text(CAMERA_TOML, encoding="utf-8")
    spec = ScenarioSpec(name="link_loopback", map=MAP, pattern="racetrack", duration_s=DURATION_S,
                        agl_m=80.0, leg_length_m=250.0, spacing_m=120.0, wind_n_mps=2.0,
                        wind_e_mps=-1.5, frame_rate_hz=FRAME_RATE_HZ, appearance="mild", seed=5,
                        camera=str(camera), telemetry_latency_s=0.0)
    plan = plan_simulation(spec)
    write_scenario(plan, out, progress=False)
    return Scenario(out, plan)


def make_localizer(scenario: Scenario, gap: bool = False) -> RobustLocalizer:
    cfg = FbnavConfig()
    geo_map = lp.masked_map(scenario.plan.geo_map, GAP_NORTH_M) if gap else scenario.plan.geo_map
    return RobustLocalizer(geo_map, scenario.plan.camera, cfg.vision, cfg.sensors, seed=cfg.seed)


def gap_window(scenario: Scenario, threshold: float = MIN_VALID_OVERLAP) -> tuple[float, float]:
    """First and last frame time whose true footprint has less than ``threshold`` of valid imagery
    on the gap map (below the localiser's minimum valid overlap the link gets no fix)."""
    plan = scenario.plan
    gmap = lp.masked_map(plan.geo_map, GAP_NORTH_M)
    st = plan.trajectory.at(plan.frame_t_s)
    valid = np.array([footprint_valid_fraction(gmap, plan.camera, st.nav_R_body(f),
                                               (float(st.north_m[f]), float(st.east_m[f])),
                                               float(st.height_agl_m[f]))
                      for f in range(plan.frame_t_s.size)])
    t = plan.frame_t_s[valid < threshold]
    return float(t[0]), float(t[-1])


def run(scenario: Scenario, localizer: RobustLocalizer, config: FbnavConfig, sensors: SimulatedSensors,
        end_s: float, scale: float = SCALE, **kw: Any) -> lp.Run:
    plan = scenario.plan
    return lp.run_link(config, sensors, scenario.frames(), localizer, plan.geo_map.ltp,
                       plan.geo_map.ground_elevation_amsl_m, end_s=end_s, scale=scale, **kw)


# The scenarios, also called by the measurement script behind docs/autopilot.md's figures --------

EXTNAV_BACK_S = 13.0
GAP_CONFIG = override(override(FbnavConfig(), "link.gate_m", 3.0), "link.no_fix_timeout_s", 30.0)


def drop_and_gap(scenario: Scenario, localizer: RobustLocalizer, scale: float = SCALE) -> lp.Run:
    return run(scenario, localizer, GAP_CONFIG, scenario.sensors(gps_denied_from_s=LOSS_S), 24.0,
               scale)


def walk_off(scenario: Scenario, localizer: RobustLocalizer, scale: float = SCALE) -> lp.Run:
    return run(scenario, localizer, FbnavConfig(), scenario.sensors(), 24.0, scale, udpin=False,
               gps_mutator=lp.walk_off(scenario.plan.geo_map.ltp, LOSS_S, 2.0))


def extnav(scenario: Scenario, localizer: RobustLocalizer, scale: float = SCALE) -> lp.Run:
    cfg = override(FbnavConfig(), "link.profile", "ardupilot-extnav")
    return run(scenario, localizer, cfg, scenario.sensors(gps_denied_from_s=LOSS_S,
                                                          gps_denied_until_s=EXTNAV_BACK_S),
               15.0, scale, origin=scenario.plan.geo_map.ltp)


def px4(scenario: Scenario, localizer: RobustLocalizer, scale: float = SCALE) -> lp.Run:
    cfg = override(FbnavConfig(), "link.profile", "px4")
    return run(scenario, localizer, cfg, scenario.sensors(gps_denied_from_s=LOSS_S), 12.0, scale,
               origin=scenario.plan.geo_map.ltp)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    return simulate_link_scenario(tmp_path_factory.mktemp("link_scenario"))


@pytest.fixture(scope="module")
def localizer(scenario: Scenario) -> RobustLocalizer:
    return make_localizer(scenario)


def rows_of(scenario: Scenario, sent: list[lp.Received]) -> list[tuple[float, float, float, float]]:
    return lp.gps_input_rows(sent, scenario.plan.geo_map.ltp)


ODOMETRY_END_S = 31.0
"""The odometry runs: GPS lost at ``LOSS_S``, then 25 s without any fix (the scenario ends at 32 s)."""
ODOMETRY_SCALE = 5.0


@dataclass(frozen=True)
class NoFixRun:
    """A link run whose localiser never fixes: the run, and its recording's ``/nav/solution`` and
    ``/vision/odometry`` records."""

    run: lp.Run
    solutions: list[dict[str, Any]]
    odometry: list[dict[str, Any]]

    def errors(self, scenario: Scenario) -> np.ndarray:
        """(t_s, |error| m, eph m) of every recorded solution from the GPS loss on."""
        rows = [(s["t_s"], math.dist((s["north_m"], s["east_m"]), scenario.truth_ne(s["t_s"])),
                 s["eph_m"]) for s in self.solutions if s["t_s"] >= LOSS_S]
        return np.array(rows)


def no_fix_run(scenario: Scenario, odometry: str, out: Path) -> NoFixRun:
    """The link with ``vision.odometry = odometry``, the scenario's camera, a localiser that never
    fixes and GPS lost at ``LOSS_S``, recording to ``out``."""
    from logs.mcap_io import fbnav_recorder, read_messages

    cfg = override(FbnavConfig(), "vision.odometry", odometry)
    r = run(scenario, NoFixLocalizer(), cfg, scenario.sensors(gps_denied_from_s=LOSS_S),  # type: ignore[arg-type]
            ODOMETRY_END_S, ODOMETRY_SCALE, camera=scenario.plan.camera, recorder=fbnav_recorder(out))
    by_topic: dict[str, list[dict[str, Any]]] = {"/nav/solution": [], "/vision/odometry": []}
    for m in read_messages(out, list(by_topic)):
        by_topic[m.topic].append(m.decode())
    return NoFixRun(r, by_topic["/nav/solution"], by_topic["/vision/odometry"])


@pytest.fixture(scope="module")
def odometry_on(scenario: Scenario, tmp_path_factory: pytest.TempPathFactory) -> NoFixRun:
    return no_fix_run(scenario, "gaps", tmp_path_factory.mktemp("odometry") / "on.mcap")


@pytest.fixture(scope="module")
def odometry_off(scenario: Scenario, tmp_path_factory: pytest.TempPathFactory) -> NoFixRun:
    return no_fix_run(scenario, "off", tmp_path_factory.mktemp("odometry") / "off.mcap")


# --------------------------------------------------------------------------------------------------
# Tests
# --------------------------------------------------------------------------------------------------


def test_gps_drop_and_map_gap_ardupilot_gps(scenario: Scenario) -> None:
    """GIVEN GPS healthy until 6 s, the real localiser on the scenario's video over a map whose
    imagery ends north of -40 m (no fixes in the turn), gate 3 m
    WHEN the link runs against the peer (udpin)
    THEN nothing before the loss, GPS_INPUT within 1 s of it with the fields ArduPilot needs,
    >= 90 % of positions within 3 sigma of the truth, a stop within the hysteresis time once eph
    passes 1.5 x gate in the gap, and output again after the gap."""
    gap = gap_window(scenario)  # no fix possible: footprints with < 30 % valid imagery
    poor_until = gap_window(scenario, 0.5)[1]  # footprints half in the gap: fixes unlikely
    assert gap[0] > LOSS_S + 2.0 and poor_until < 21.0, gap  # the scenario is what the test needs
    r = drop_and_gap(scenario, make_localizer(scenario, gap=True))
    peer, cfg = r.peer, GAP_CONFIG
    assert {m.msg.get_type() for m in peer.received} <= lp.ALLOWED_TYPES["ardupilot-gps"]
    assert not [m for m in peer.received if m.msg.get_type() in lp.POSITION_TYPES and m.t_s < LOSS_S]
    sent = lp.gps_inputs(peer)
    assert sent and lp.boot_of_gps_input(sent[0].msg) <= LOSS_S + 1.0  # within 1 s of the loss
    week_now, _ = divmod(round((lp.BOOT_UNIX_S + LOSS_S - GPS_EPOCH_UNIX_S + GPS_LEAP_SECONDS) * 1000),
                         604_800_000)
    for m in (s.msg for s in sent):
        assert m.time_week == week_now and m.time_week_ms > 0
        assert not m.ignore_flags & (mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
                                     | mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY)
        assert m.speed_accuracy > 0.0 and m.horiz_accuracy > 0.0 and m.yaw == 0
        assert math.hypot(m.vn, m.ve) > 5.0  # the filter's velocity, not a stale zero
        assert m.hdop == pytest.approx(m.horiz_accuracy / cfg.gps.uere_m, rel=1e-5)
        assert m.satellites_visible >= 6
    for s in sent:
        t = lp.boot_of_gps_input(s.msg)
        assert abs(t - s.t_s) < TIMING_MARGIN_S  # GPS time follows the autopilot clock
        assert abs(s.msg.alt - scenario.truth_alt_m(t)) < 10.0
    assert lp.share_within(scenario.truth_ne, rows_of(scenario, sent)) >= 0.9
    active = [lp.boot_of_gps_input(s.msg) for s in sent if s.t_s < gap[0]]
    # 5 Hz nominal (sends on a fixed grid, late ones caught up); at least 4.5 Hz here, as the
    # link's loop runs at SCALE x real time next to the localiser on a shared machine
    assert (len(active) - 1) / (active[-1] - active[0]) >= 4.5
    # the map gap: eph grows, the output stops within the hysteresis time, then resumes
    over = [lp.boot_of_gps_input(s.msg) for s in sent
            if s.msg.horiz_accuracy > LEAVE_FACTOR * cfg.link.gate_m]
    stops = [lp.boot_of_gps_input(s.msg) for s in lp.gps_inputs(peer, fix=0)]
    assert stops and gap[0] < stops[0] < gap[1], (stops, gap)
    t_over = over[0] if over else stops[0]
    assert stops[0] <= t_over + LEAVE_AFTER_S + 1.0 / 5.0 + TIMING_MARGIN_S
    assert not [s for s in sent if stops[0] < lp.boot_of_gps_input(s.msg) < gap[1]]
    assert any("stopped, eph" in text for _, text in peer.texts())
    resumed = [t for t in (lp.boot_of_gps_input(s.msg) for s in sent) if t >= gap[1]]
    assert resumed and resumed[0] <= poor_until + 2.0 / FRAME_RATE_HZ + TIMING_MARGIN_S


def test_walk_off_is_flagged_and_the_shadow_is_sent(scenario: Scenario,
                                                   localizer: RobustLocalizer) -> None:
    """GIVEN GPS walking off east at 2 m/s from 6 s while still reporting a 3D fix, real vision
    WHEN the link runs (udpout: fbnav connects to the listening peer)
    THEN spoofing is announced within 15 s of the onset, nothing is sent before that, and the
    positions sent afterwards come from the GPS-free shadow (within 3 sigma of the truth)."""
    r = walk_off(scenario, localizer)
    flags = [t for t, text in r.peer.texts() if "spoofing" in text]
    assert flags and LOSS_S < flags[0] <= LOSS_S + 15.0
    sent = lp.gps_inputs(r.peer)
    assert sent and not [s for s in sent if s.t_s < flags[0] - TIMING_MARGIN_S]
    assert lp.boot_of_gps_input(sent[0].msg) <= flags[0] + 1.0
    assert lp.share_within(scenario.truth_ne, rows_of(scenario, sent)) >= 0.9
    t_end = lp.boot_of_gps_input(sent[-1].msg)
    _, e, _ = scenario.plan.geo_map.ltp.ned_from_geodetic(sent[-1].msg.lat / 1e7, sent[-1].msg.lon / 1e7)
    assert abs(float(e) - scenario.truth_ne(t_end)[1]) < 2.0 * (t_end - LOSS_S) / 3  # not dragged


def test_extnav_switches_source_set_on_loss_and_back(scenario: Scenario,
                                                    localizer: RobustLocalizer) -> None:
    """GIVEN GPS denied 6-13 s (profile ardupilot-extnav, GPS_GLOBAL_ORIGIN known), real vision
    WHEN the link runs
    THEN ODOMETRY streams all along (LOCAL_FRD, body FRD velocity) within 3 sigma of the truth,
    no source switch while GPS is healthy, set 2 within 1 s of the loss, set 1 after GPS returns."""
    r = extnav(scenario, localizer)
    peer = r.peer
    assert {m.msg.get_type() for m in peer.received} <= lp.ALLOWED_TYPES["ardupilot-extnav"]
    odo = peer.of("ODOMETRY")
    assert [m for m in odo if m.t_s < LOSS_S], "ODOMETRY should stream while GPS is healthy"
    assert all(m.msg.frame_id == mavlink.MAV_FRAME_LOCAL_FRD
               and m.msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD for m in odo)
    assert lp.share_within(scenario.truth_ne, lp.odometry_rows(odo)) >= 0.9
    switches = peer.source_set
    assert [s for _, s in switches] == [2, 1]  # acknowledged, so each sent once
    assert LOSS_S <= switches[0][0] <= LOSS_S + 1.0
    assert EXTNAV_BACK_S <= switches[1][0] <= EXTNAV_BACK_S + 1.0


def test_px4_odometry_in_the_origin_frame_at_10_hz(scenario: Scenario,
                                                  localizer: RobustLocalizer) -> None:
    """GIVEN GPS lost at 6 s (profile px4, GPS_GLOBAL_ORIGIN at the map origin), real vision
    WHEN the link runs
    THEN ODOMETRY (LOCAL_NED) starts within 1 s of the loss, is sent at >= 10 Hz, lies within
    3 sigma of the truth, carries a quality in 1..100 and a constant reset counter."""
    r = px4(scenario, localizer)
    odo = r.peer.of("ODOMETRY")
    assert not [m for m in odo if m.t_s < LOSS_S]
    assert odo and odo[0].msg.time_usec / 1e6 <= LOSS_S + 1.0
    sent_s = [m.msg.time_usec / 1e6 for m in odo]
    # 10 Hz nominal; the loop runs at SCALE x real time next to the localiser, so an overloaded
    # machine stretches the intervals: at least 8 Hz here, and no gap EKF2 would time out on
    assert (len(sent_s) - 1) / (sent_s[-1] - sent_s[0]) >= 8.0
    assert max(np.diff(sent_s)) < 0.4
    assert all(m.msg.frame_id == mavlink.MAV_FRAME_LOCAL_NED for m in odo)
    assert lp.share_within(scenario.truth_ne, lp.odometry_rows(odo)) >= 0.9
    assert all(1 <= m.msg.quality <= 100 for m in odo)
    assert len({m.msg.reset_counter for m in odo}) == 1
    ground = scenario.plan.geo_map.ground_elevation_amsl_m
    for m in odo:
        alt = scenario.truth_alt_m(m.msg.time_usec / 1e6)
        assert abs(m.msg.z + (alt - ground)) < 10.0


def test_fbnav_link_command_records_and_the_recording_exports_with_utc(
        scenario: Scenario, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """GIVEN ``fbnav link`` with the scenario's map, camera.toml, video and --record
    WHEN it runs for 6 s of autopilot time against the peer with GPS healthy throughout
    THEN it exits 0, announces itself, sends no position, records inputs, solutions and events,
    and ``fbnav export`` turns the recording into CSV with UTC times from SYSTEM_TIME."""
    from logs.commands import link as link_cmd
    from logs.export import export
    from logs.mcap_io import read_messages

    parser = argparse.ArgumentParser()
    link_cmd.add_parser(parser.add_subparsers())
    port = lp.free_udp_port()
    record = tmp_path / "run.mcap"
    folder = scenario.folder
    args = parser.parse_args([
        "link", "--autopilot", f"udpin:127.0.0.1:{port}", "--map", MAP,
        "--camera", str(folder / "camera.toml"), "--video", str(folder / "video.mp4"),
        "--frame-times", str(folder / "frames.csv"), "--record", str(record),
        "--time-scale", str(SCALE), "--duration", "6"])
    ap = lp.FakeAutopilot(scenario.sensors(), 30.0, scale=SCALE, link_port=port)

    def release_when_listening() -> None:  # the command loads the map and the localiser first
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
                try:
                    probe.bind(("127.0.0.1", port))
                except OSError:
                    break
            time.sleep(0.01)
        ap.release()

    ap.start(hold=True)
    starter = threading.Thread(target=release_when_listening, daemon=True)
    starter.start()
    try:
        assert args.func(args) == 0
    finally:
        starter.join(60.0)
        peer = ap.finish()
    assert not peer.errors
    assert not [m for m in peer.received if m.msg.get_type() in lp.POSITION_TYPES]
    captured = capsys.readouterr()
    assert "fbnav link: ardupilot-gps" in captured.out and " odometry displacements," in captured.err
    topics: dict[str, int] = {}
    for m in read_messages(record):
        topics[m.topic] = topics.get(m.topic, 0) + 1
    assert topics.get("/attitude", 0) > 50 and topics.get("/link/event", 0) >= 1
    assert topics.get("/nav/solution", 0) > 20
    out = tmp_path / "nav.csv"
    result = export(record, out)
    assert result.time_base.startswith("UTC") and result.count == topics["/nav/solution"]
    with out.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    from datetime import datetime

    for row in rows:
        unix = datetime.fromisoformat(row["time_utc"].replace("Z", "+00:00")).timestamp()
        assert unix == pytest.approx(lp.BOOT_UNIX_S + float(row["t_s"]), abs=2e-3)


def test_without_fixes_the_links_odometry_holds_the_estimate_better_than_dead_reckoning(
        scenario: Scenario, odometry_on: NoFixRun, odometry_off: NoFixRun) -> None:
    """GIVEN the scenario's video and camera, a localiser that never fixes (every frame is a gap),
    GPS lost at 6 s, the default ``vision.odometry = "gaps"``
    WHEN the link runs for 25 s after the loss (recording), and the same with the odometry off
    (which is dead reckoning: no fix, no odometry)
    THEN the link's navigator pairs the frames and fuses their displacements (diagnostics source
    "vision_odometry"; each one recorded on /vision/odometry, about the 10 m a 0.5 s frame
    interval flies); 25 s after the loss its error is at most 80 % of dead reckoning's and its
    eph at most a quarter, its largest error after the loss below dead reckoning's final one, and
    the error stays within 3 eph. Measured with ``filter.input_correlation_s`` 1 s / 0.1 s: error
    11.7 / 10.1 m against 24.6 / 13.8 m (dead reckoning's depends on what 6 s of GPS on one
    straight leg taught it), eph 10.3 / 6.5 m against 55 / 49 m. Without a fix the heading bias
    is not observable, so the odometry slows the drift but cannot stop it."""
    c = odometry_on.run.link.counts
    assert c.fixes == 0 and c.frames_late == 0
    moved = [o for o in odometry_on.odometry if o["d_north_m"] is not None]
    # every frame after the first is paired (a few pairs fail: in the banked turn the tilted camera
    # keeps too few tracks on the ground); measured 58 displacements of 62-63 frames
    assert c.odometry_fused >= 0.7 * c.frames
    assert c.odometry_fused + c.odometry_rejected == len(moved)  # one record per displacement
    assert c.odometry_rejected <= 0.1 * len(moved)
    assert all(5.0 < math.hypot(o["d_north_m"], o["d_east_m"]) < 15.0 for o in moved)
    assert all(o["height_agl_m"] > 70.0 and o["frame_index"] >= 0 for o in odometry_on.odometry)
    on, off = odometry_on.errors(scenario), odometry_off.errors(scenario)
    assert on[-1, 0] > ODOMETRY_END_S - 1.0 and off[-1, 0] > ODOMETRY_END_S - 1.0
    assert off[-1, 1] > 10.0  # dead reckoning really drifts here
    assert on[-1, 1] <= 0.8 * off[-1, 1]
    assert on[:, 1].max() <= off[-1, 1]
    assert on[-1, 2] <= 0.25 * off[-1, 2]
    assert np.all(on[:, 1] <= 3.0 * on[:, 2])


def test_with_the_odometry_off_the_link_fuses_and_records_none(odometry_off: NoFixRun) -> None:
    """GIVEN the same link run with ``vision.odometry = "off"`` (camera given, no fixes)
    WHEN it runs for 25 s after the GPS loss
    THEN its navigator has no odometer, fuses no displacement and records no /vision/odometry,
    while it did take the frames and recorded its solution (dead reckoning)."""
    link = odometry_off.run.link
    c = link.counts
    assert link.nav.odometer is None
    assert c.odometry_fused == 0 and c.odometry_rejected == 0 and not odometry_off.odometry
    assert c.frames > 50 and len(odometry_off.solutions) > 200
    assert {s["mode"] for s in odometry_off.solutions if s["t_s"] > LOSS_S + 2.0} == {"DEAD_RECKONING"}
