"""Offline replay: channels, determinism, the truth-leak test, latency, open loop, no video, GPS
denial, damaged frames, and a killed replay recovered."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import importlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from fusion.config import FbnavConfig, override
from fusion.errors import InputError, MissingStreamError
from fusion.localizer import LocalizerPrior
from fusion.types import CameraFrame, NoFix, NoFixReason
from logs import mcap_io as ch
from logs.replay import ReplayInputs, replay
from logs.sim.scenario import ScenarioSpec
from logs.sim.simulate import plan_simulation, write_scenario
from logs.tlog_reader import read_tlog
from logs.tlog_writer import DEFAULT_BOOT_UNIX_TIME_S as BOOT_UNIX_TIME_S
from tests.conftest import REPO_ROOT, shared_path
from vision.maps import GeoMap, load_map

MAP = "builtin:procedural?size_m=700x700&gsd_m=0.5"
OFFSET_S = 0.25  # the simulated camera clock runs 0.25 s ahead of the autopilot's
SMALL = ScenarioSpec(
    name="logs-small", map=MAP, pattern="orbit", duration_s=6.0, agl_m=80.0, wind_n_mps=2.0,
    wind_e_mps=-1.0, gps_denied_from_s=3.0, frame_rate_hz=2.0, seed=11,
    video_clock_offset_s=OFFSET_S,
)


@functools.lru_cache(maxsize=1)
def small_map() -> GeoMap:
    return load_map(MAP)


def small_scenario(factory: pytest.TempPathFactory) -> Path:
    """The tiny simulated flight (6 s, 13 frames), written once per test session."""
    folder = factory.getbasetemp() / "logs_small_scenario"
    if not (folder / "frames.csv").is_file():
        write_scenario(plan_simulation(SMALL), folder, progress=False)
    return folder


def small_run(factory: pytest.TempPathFactory) -> Path:
    """The default closed-loop replay of the tiny scenario (real localiser), once per session."""
    out = factory.getbasetemp() / "logs_small_run.mcap"
    if not ch.is_complete(out):
        replay(ReplayInputs.scenario(small_scenario(factory), MAP, OFFSET_S), FbnavConfig(), out,
               geo_map=small_map())
    return out


def deterministic_messages(path: Path) -> list[tuple[str, int, int, int, bytes]]:
    return [(m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, m.data)
            for m in ch.read_messages(path, allow_truncated=True)
            if m.topic not in ch.NONDETERMINISTIC_TOPICS]


def decoded(path: Path, topic: str) -> list[Any]:
    return [m.decode() for m in ch.read_messages(path, [topic])]


def run_command(module: str, argv: list[str]) -> int:
    """Run one ``logs.commands`` module the way ``fbnav`` would (without logs/cli.py)."""
    parser = argparse.ArgumentParser(prog="fbnav")
    importlib.import_module(f"logs.commands.{module}").add_parser(parser.add_subparsers())
    args = parser.parse_args([module, *argv])
    return int(args.func(args))


class NoFixLocalizer:
    """A truth-free fake localiser: never a fix (optionally slow, to be killed mid-run)."""

    name = "nofix"

    def __init__(self, sleep_s: float = 0.0) -> None:
        self.sleep_s = sleep_s
        self.priors: list[LocalizerPrior] = []

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> NoFix:
        self.priors.append(prior)
        time.sleep(self.sleep_s)
        return NoFix(frame.t_s, NoFixReason.FEATURELESS, "fake")


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_scenario(tmp_path_factory)


@pytest.fixture(scope="module")
def run_a(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_run(tmp_path_factory)


def test_closed_loop_records_every_channel_on_the_autopilot_clock(scenario: Path, run_a: Path) -> None:
    log = read_tlog(scenario / "telemetry.tlog")
    counts = ch.topic_counts(run_a)
    assert counts[ch.ATTITUDE] == len(log.attitude) and counts[ch.AIR_DATA] == len(log.air_data)
    assert counts[ch.GPS] == len(log.gps) == counts[ch.GPS_FIX]  # the sim has no 0/0 GPS rows
    assert counts[ch.IMAGE] == 13
    fixes, no_fix = decoded(run_a, ch.VISION_FIX_INFO), counts.get(ch.VISION_NO_FIX, 0)
    assert len(fixes) >= 8 and len(fixes) + no_fix == counts[ch.TIMING] - 1  # + one "run" record
    assert counts[ch.VISION_FIX] == len(fixes)
    duration = log.attitude[-1].t_s - log.attitude[0].t_s
    assert abs(counts[ch.NAV_SOLUTION] - 10.0 * duration) <= 3  # 10 Hz solutions
    assert counts[ch.DR_SOLUTION] == counts[ch.NAV_SOLUTION]
    # frames: t_autopilot = t_camera - offset
    with (scenario / "frames.csv").open() as fh:
        t_cam = [float(r["t_s"]) for r in csv.DictReader(fh)]
    images = list(ch.read_messages(run_a, [ch.IMAGE]))
    assert [m.log_time_ns for m in images] == [ch.log_time_ns(t - OFFSET_S) for t in t_cam]
    jpeg = np.frombuffer(images[0].decode().data, np.uint8)
    assert cv2.imdecode(jpeg, cv2.IMREAD_COLOR).shape == (480, 640, 3)
    # a fix is stamped with its capture time and published after the processing latency
    for m in ch.read_messages(run_a, [ch.VISION_FIX_INFO]):
        assert m.publish_time_ns - m.log_time_ns == pytest.approx(0.1e9, abs=2)
    vision_diag = [d for d in decoded(run_a, ch.DIAGNOSTICS) if d["source"] == "vision"]
    assert sorted(d["t_s"] for d in vision_diag) == sorted(f["t_s"] for f in fixes)
    assert sum(f["fused"] for f in fixes) >= 0.8 * len(fixes)
    assert all(f["attempt"] == "first" or f["attempt"].startswith("retry (") for f in fixes)
    # visual odometry (default "gaps"): a record for each paired frame, none with a fused fix;
    # every displacement has its update record, every failure its reason
    odo = decoded(run_a, ch.VISION_ODOMETRY)
    fused_t = {f["t_s"] for f in fixes if f["fused"]}
    assert all(o["t_s"] not in fused_t for o in odo)
    odo_diag = {d["t_s"] for d in decoded(run_a, ch.DIAGNOSTICS) if d["source"] == "vision_odometry"}
    assert odo_diag == {o["t_s"] for o in odo if o["d_north_m"] is not None}
    assert all(o["failure"] for o in odo if o["d_north_m"] is None)
    assert all(o["height_agl_m"] > 0.0 and o["height_sigma_m"] > 0.0 for o in odo)
    sol = decoded(run_a, ch.NAV_SOLUTION)
    assert {"VISION"} <= {s["mode"] for s in sol}  # the sim denies GPS from 3 s
    fix = next(iter(ch.read_messages(run_a, [ch.NAV_FIX]))).decode()
    assert fix.position_covariance_type == fix.PositionCovarianceType.KNOWN
    assert fix.position_covariance[4] == pytest.approx(sol[0]["covariance_ne"][0])  # ENU: N 2nd
    meta = ch.read_metadata(run_a)
    assert {"fbnav", "config", "versions", "inputs", "frame"} <= set(meta)
    assert meta["config"]["replay.mode"] == "closed-loop"
    assert "truth" not in json.dumps(meta["inputs"]) and "scenario.json" not in json.dumps(meta)


def test_latency_feeds_each_fix_after_the_samples_that_arrived_before_it(run_a: Path) -> None:
    last_attitude = max(m.t_s for m in ch.read_messages(run_a, [ch.ATTITUDE]))
    newest_attitude = -math.inf
    checked = 0
    for m in ch.read_messages(run_a, [ch.ATTITUDE, ch.VISION_FIX_INFO]):
        if m.topic == ch.ATTITUDE:
            newest_attitude = max(newest_attitude, m.t_s)
        elif m.t_s + 0.1 <= last_attitude:
            # captured at t, arrives at t + 0.1 s: the 20 Hz attitude up to then came first
            assert m.t_s + 0.05 - 1e-6 <= newest_attitude <= m.t_s + 0.1 + 1e-6
            checked += 1
    assert checked >= 5


def test_same_inputs_and_config_give_identical_messages(scenario: Path, run_a: Path,
                                                        tmp_path: Path) -> None:
    run_b = tmp_path / "b.mcap"
    replay(ReplayInputs.scenario(scenario, MAP, OFFSET_S), FbnavConfig(), run_b,
           geo_map=small_map())
    a, b = deterministic_messages(run_a), deterministic_messages(run_b)
    assert len(a) > 500 and a == b
    timing = decoded(run_b, ch.TIMING)
    assert timing[-1]["kind"] == "run" and timing[-1]["wall_s"] > 0


def test_truth_leak_no_truth_and_scrambled_scenario_json_change_nothing(
        scenario: Path, run_a: Path, tmp_path: Path) -> None:
    copy = tmp_path / "scenario"
    shutil.copytree(scenario, copy)
    (copy / "truth.csv").unlink()
    record = json.loads((copy / "scenario.json").read_text())
    record["spec"].update(wind_n_mps=-30.0, wind_e_mps=25.0, gps_denied_from_s=0.5, seed=999)
    record["sensor_spec"] = {k: 1.0 for k in record["sensor_spec"]}
    (copy / "scenario.json").write_text(json.dumps(record))
    out = tmp_path / "leak.mcap"
    assert run_command("replay", [str(copy), "--map", MAP, "--out", str(out),
                                  "--video-offset", str(OFFSET_S), "--quiet"]) == 0
    assert deterministic_messages(out) == deterministic_messages(run_a)


def test_open_loop_takes_the_prior_from_the_log_gps_and_never_fuses(
        scenario: Path, tmp_path: Path) -> None:
    out = tmp_path / "open.mcap"
    fake = NoFixLocalizer()
    cfg = override(FbnavConfig(), "replay.mode", "open-loop")
    result = replay(ReplayInputs.scenario(scenario, MAP, OFFSET_S), cfg, out, geo_map=small_map(),
                    localizer=fake)
    log = read_tlog(scenario / "telemetry.tlog")
    gps = [g for g in log.gps if g.has_3d_fix]
    assert fake.priors, "the localiser was never called"
    ltp = small_map().ltp
    bracketed = 0
    for prior in fake.priors:  # between the two GPS fixes bracketing the capture time
        a = max((g for g in gps if g.t_s <= prior.t_s), key=lambda g: g.t_s)
        later = [g for g in gps if g.t_s >= prior.t_s]
        na, ea, _ = ltp.ned_from_geodetic(a.lat_deg, a.lon_deg)
        if not later:  # extrapolated with the GPS velocity for at most gps.stale_after_s
            assert prior.t_s - a.t_s <= 1.0
            assert math.hypot(prior.north_m - na, prior.east_m - ea) <= 30.0 * (prior.t_s - a.t_s)
            continue
        b = min(later, key=lambda g: g.t_s)
        bracketed += 1
        nb, eb, _ = ltp.ned_from_geodetic(b.lat_deg, b.lon_deg)
        assert min(na, nb) - 1e-6 <= prior.north_m <= max(na, nb) + 1e-6
        assert min(ea, eb) - 1e-6 <= prior.east_m <= max(ea, eb) + 1e-6
        assert prior.covariance_ne[0, 0] == pytest.approx(max(a.h_acc_m, b.h_acc_m) ** 2)
    assert bracketed >= 4
    no_fix = decoded(out, ch.VISION_NO_FIX)
    last_gps = gps[-1].t_s
    assert {r["reason"] for r in no_fix if r["t_s"] > last_gps + 1.0} == {"no_gps_prior"}
    assert all(r["loop"] == "open-loop" for r in no_fix)
    assert not [d for d in decoded(out, ch.DIAGNOSTICS) if d["source"].startswith("vision")]
    assert "VISION" not in {s["mode"] for s in decoded(out, ch.NAV_SOLUTION)}
    assert ch.DR_SOLUTION not in ch.topic_counts(out)  # the main solution is dead reckoning here
    assert result.fused == 0 and result.no_fixes == len(no_fix)


def test_frames_without_fixes_are_paired_by_the_visual_odometry_and_recorded(
        scenario: Path, tmp_path: Path) -> None:
    # GIVEN a localiser that never finds a fix (every frame is a gap), the default "gaps" odometry
    out, off = tmp_path / "odo.mcap", tmp_path / "odo_off.mcap"
    replay(ReplayInputs.scenario(scenario, MAP, OFFSET_S), FbnavConfig(), out,
           geo_map=small_map(), localizer=NoFixLocalizer())
    odo = decoded(out, ch.VISION_ODOMETRY)
    frames = decoded(out, ch.VISION_NO_FIX)
    # THEN every localised frame is paired: the first has no predecessor, most of the others give
    # a displacement of the flight's size (20 m/s at 0.5 s frame spacing: ~10 m), and each
    # displacement has its update record
    assert {o["t_s"] for o in odo} == {f["t_s"] for f in frames} and len(odo) >= 10
    assert "first frame" in odo[0]["failure"] and odo[0]["d_north_m"] is None
    moved = [o for o in odo if o["d_north_m"] is not None]
    assert len(moved) >= 0.7 * (len(odo) - 1)
    assert all(3.0 < math.hypot(o["d_north_m"], o["d_east_m"]) < 20.0 for o in moved)
    odo_diag = [d for d in decoded(out, ch.DIAGNOSTICS) if d["source"] == "vision_odometry"]
    assert sorted(d["t_s"] for d in odo_diag) == sorted(o["t_s"] for o in moved)
    assert sum(d["fused"] for d in odo_diag) >= 0.8 * len(odo_diag)
    # and with the odometry off nothing of it is recorded
    replay(ReplayInputs.scenario(scenario, MAP, OFFSET_S),
           override(FbnavConfig(), "vision.odometry", "off"), off, geo_map=small_map(),
           localizer=NoFixLocalizer())
    assert ch.VISION_ODOMETRY not in ch.topic_counts(off)
    assert not [d for d in decoded(off, ch.DIAGNOSTICS) if d["source"] == "vision_odometry"]


def test_without_video_dead_reckoning_and_gps_only_with_gps_denial(
        scenario: Path, tmp_path: Path) -> None:
    out = tmp_path / "dr.mcap"
    cfg = override(FbnavConfig(), "replay.gps_denied_from_s", 1.5)
    result = replay(ReplayInputs(scenario / "telemetry.tlog"), cfg, out)
    assert any("no video" in n for n in result.notes)
    counts = ch.topic_counts(out)
    assert not {ch.IMAGE, ch.VISION_FIX, ch.VISION_NO_FIX, ch.DR_SOLUTION} & set(counts)
    gps = decoded(out, ch.GPS)
    assert all(g["used"] == (g["t_s"] < 1.5) for g in gps) and not all(g["used"] for g in gps)
    assert result.samples["gps_ignored"] == sum(not g["used"] for g in gps)
    assert not [d for d in decoded(out, ch.DIAGNOSTICS) if d["source"] == "gps" and d["t_s"] >= 1.5]
    sol = decoded(out, ch.NAV_SOLUTION)
    assert sol[-1]["mode"] == "DEAD_RECKONING" and sol[-1]["eph_m"] > 2.0 * sol[5]["eph_m"]
    again = tmp_path / "dr_again.mcap"  # a recording without frames replays without frames
    replay(ReplayInputs.recording(out), cfg, again)
    assert deterministic_messages(again) == deterministic_messages(out)


def test_image_folder_with_a_broken_image_records_an_unreadable_frame(
        scenario: Path, tmp_path: Path) -> None:
    folder = tmp_path / "images"
    folder.mkdir()
    cap = cv2.VideoCapture(str(scenario / "video.mp4"))
    k = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        cv2.imwrite(str(folder / f"{k:04d}.png"), img)
        k += 1
    cap.release()
    (folder / "0006.png").write_bytes(b"broken")
    shutil.copy(scenario / "frames.csv", folder / "frames.csv")
    inputs = ReplayInputs(scenario / "telemetry.tlog", MAP, folder, None, scenario / "camera.toml",
                          OFFSET_S)
    out = tmp_path / "imgs.mcap"
    result = replay(inputs, FbnavConfig(), out, geo_map=small_map(), localizer=NoFixLocalizer())
    reasons = {r["frame_index"]: r["reason"] for r in decoded(out, ch.VISION_NO_FIX)}
    assert reasons[6] == "unreadable_frame"
    assert {v for i, v in reasons.items() if i != 6} == {"featureless"}
    assert result.frame_report is not None and result.frame_report.unreadable == 1
    assert any("unreadable" in w for w in result.warnings)
    assert ch.topic_counts(out)[ch.IMAGE] == k - 1


def test_unusable_inputs_are_one_line_errors(scenario: Path, tmp_path: Path) -> None:
    cam = tmp_path / "camera.toml"
    cam.write_text((scenario / "camera.toml").read_text().replace("width = 640", "width = 320"))
    inputs = ReplayInputs(scenario / "telemetry.tlog", MAP, scenario / "video.mp4",
                          scenario / "frames.csv", cam, OFFSET_S)
    with pytest.raises(InputError, match="wrong camera.toml") as info:
        replay(inputs, FbnavConfig(), tmp_path / "x.mcap", geo_map=small_map(),
               localizer=NoFixLocalizer())
    assert "\n" not in str(info.value)
    with pytest.raises(InputError, match="need a map"):
        replay(dataclasses.replace(inputs, map_spec=None), FbnavConfig(), tmp_path / "y.mcap")
    with pytest.raises(MissingStreamError, match="no valid 3D GPS fix"):
        replay(ReplayInputs(scenario / "telemetry.tlog"),
               override(FbnavConfig(), "replay.gps_denied_from_s", 0.0), tmp_path / "z.mcap")
    with pytest.raises(InputError, match="not a scenario folder"):
        ReplayInputs.scenario(tmp_path, MAP)
    with pytest.raises(InputError, match="--frame-times"):
        run_command("replay", [str(scenario / "telemetry.tlog"), "--video",
                               str(scenario / "video.mp4"), "--out", str(tmp_path / "w.mcap")])


_KILLED_RUN = """
import sys, time
from fusion.config import FbnavConfig
from fusion.types import NoFix, NoFixReason
from logs.replay import ReplayInputs, replay

class Slow:
    name = "nofix"
    def locate(self, frame, prior):
        time.sleep(0.4)
        return NoFix(frame.t_s, NoFixReason.FEATURELESS, "fake")

replay(ReplayInputs.scenario(sys.argv[1], sys.argv[2], float(sys.argv[3])), FbnavConfig(),
       sys.argv[4], localizer=Slow())
"""


def test_a_killed_replay_is_recovered(scenario: Path, tmp_path: Path) -> None:
    reference = tmp_path / "reference.mcap"
    replay(ReplayInputs.scenario(scenario, MAP, OFFSET_S), FbnavConfig(), reference,
           geo_map=small_map(), localizer=NoFixLocalizer())
    out = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_RUN, str(scenario), MAP, str(OFFSET_S),
                             str(out)], cwd=REPO_ROOT, env=env, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and proc.poll() is None:
            if out.is_file() and ch.scan_mcap(out).chunks >= 2:
                break
            time.sleep(0.1)
        assert proc.poll() is None, "the replay ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not ch.is_complete(out)  # ordinary readers reject it
    fixed = tmp_path / "fixed.mcap"
    assert run_command("recover", [str(out), "--out", str(fixed)]) == 0
    assert ch.is_complete(fixed)
    got, want = deterministic_messages(fixed), deterministic_messages(reference)
    assert 0 < len(got) < len(want)
    assert got == want[: len(got)]  # everything flushed before the kill, bit for bit
    assert ch.read_metadata(fixed)["config"]["replay.mode"] == "closed-loop"


@pytest.mark.shared_data
def test_real_alfa_flight_without_video_with_gps_denial(tmp_path: Path) -> None:
    tlog = shared_path("flights", "alfa_carbonz_2018-07-18_engine_failure.tlog")
    log = read_tlog(tlog)
    denied = log.attitude[0].t_s + 60.0
    cfg = override(FbnavConfig(), "replay.gps_denied_from_s", denied)
    out = tmp_path / "alfa.mcap"
    result = replay(ReplayInputs(tlog), cfg, out)
    assert result.samples["attitude"] == len(log.attitude) and result.samples["gps_ignored"] > 0
    sol = decoded(out, ch.NAV_SOLUTION)
    before = [s for s in sol if s["t_s"] < denied]
    after = [s for s in sol if s["t_s"] > denied + 10.0]
    assert {s["mode"] for s in before[20:]} == {"GPS"}
    assert after and {s["mode"] for s in after} <= {"DEAD_RECKONING", "LOST"}
    assert after[-1]["eph_m"] > 5.0 * before[-1]["eph_m"]


# --------------------------------------------------------------------------------------------------
# Replaying an fbnav recording, and the smoother
# --------------------------------------------------------------------------------------------------


def test_a_recording_replays_again_to_the_same_messages(run_a: Path, tmp_path: Path) -> None:
    """scenario -> A; A -> B with A's own config (no --config): every output channel equals A's."""
    meta = ch.read_metadata(run_a)
    assert "640" in meta["camera"]["toml"] and meta["inputs"]["map"] == MAP
    images = list(ch.read_messages(run_a, [ch.IMAGE]))
    assert [m.sequence for m in images] == list(range(13))  # sequence = video frame index
    run_b = tmp_path / "b.mcap"
    assert run_command("replay", [str(run_a), "--out", str(run_b), "--quiet"]) == 0
    a, b = deterministic_messages(run_a), deterministic_messages(run_b)
    assert len(a) > 500 and a == b  # frames are passed through, not re-encoded
    assert ch.read_metadata(run_b)["inputs"]["telemetry"] == str(run_a)
    assert ch.read_metadata(run_b)["time"] == meta["time"]  # the UTC mapping is carried over
    with pytest.raises(InputError, match="brings its own frames"):
        run_command("replay", [str(run_a), "--out", str(tmp_path / "c.mcap"), "--video", "x.mp4"])
    with pytest.raises(InputError, match="must differ"):
        replay(ReplayInputs.recording(run_a), FbnavConfig(), run_a)


def test_a_recording_with_another_config_differs_where_expected(run_a: Path,
                                                                 tmp_path: Path) -> None:
    out = tmp_path / "denied.mcap"
    cfg = override(FbnavConfig(), "replay.gps_denied_from_s", 1.0)
    replay(ReplayInputs.recording(run_a), cfg, out)
    for topic in (ch.ATTITUDE, ch.AIR_DATA, ch.IMAGE, ch.GPS_FIX):  # inputs: unchanged
        assert [m.data for m in ch.read_messages(out, [topic])] == \
            [m.data for m in ch.read_messages(run_a, [topic])]
    used_a = [g["used"] for g in decoded(run_a, ch.GPS)]
    gps_b = decoded(out, ch.GPS)
    assert all(used_a) and [g["used"] for g in gps_b] == [g["t_s"] < 1.0 for g in gps_b]
    sol_a, sol_b = decoded(run_a, ch.NAV_SOLUTION), decoded(out, ch.NAV_SOLUTION)
    early = [(a, b) for a, b in zip(sol_a, sol_b, strict=False) if a["t_s"] < 1.0]
    assert len(early) >= 5 and all(a == b for a, b in early)  # before the change: identical
    late_a = {s["t_s"]: s for s in sol_a if s["t_s"] > 3.1}  # both GPS-denied from here on
    late_b = {s["t_s"]: s for s in sol_b if s["t_s"] > 3.1}
    assert set(late_a) == set(late_b) and len(late_a) >= 20
    assert all(late_a[t]["north_m"] != late_b[t]["north_m"] for t in late_a)


def test_smoother_runs_closed_loop_in_replay(run_a: Path, tmp_path: Path) -> None:
    out = tmp_path / "smoother.mcap"
    cfg = override(FbnavConfig(), "smoother.enabled", True)
    result = replay(ReplayInputs.recording(run_a), cfg, out)
    assert any("smoother" in n for n in result.notes)
    assert ch.read_metadata(out)["fbnav"]["navigator"] == "smoother"
    counts, counts_a = ch.topic_counts(out), ch.topic_counts(run_a)
    for topic in (ch.ATTITUDE, ch.IMAGE, ch.NAV_SOLUTION, ch.NAV_FIX, ch.DR_SOLUTION,
                  ch.DIAGNOSTICS, ch.VISION_FIX):
        assert counts[topic] > 0
    assert abs(counts[ch.NAV_SOLUTION] - counts_a[ch.NAV_SOLUTION]) <= 2
    assert result.vision_fixes >= 8 and result.fused >= 0.8 * result.vision_fixes
    # the smoother's prediction is the search prior: the prior of each fix is the smoother's
    fixes = decoded(out, ch.VISION_FIX_INFO)
    assert all(f["loop"] == "closed-loop" and f["prior_eph_m"] is not None for f in fixes)
    sol = decoded(out, ch.NAV_SOLUTION)
    assert {"VISION"} <= {s["mode"] for s in sol}
    assert all(math.isfinite(s["north_m"]) and s["eph_m"] > 0 for s in sol)
    truth = {round(s["t_s"], 1): s for s in decoded(run_a, ch.NAV_SOLUTION)}
    gaps = [math.hypot(s["north_m"] - truth[round(s["t_s"], 1)]["north_m"],
                       s["east_m"] - truth[round(s["t_s"], 1)]["east_m"])
            for s in sol if round(s["t_s"], 1) in truth]
    assert gaps and max(gaps) < 20.0  # EKF and smoother agree to a few metres on 6 s


def test_replay_records_the_logs_utc_mapping_and_exports_carry_utc(scenario: Path, run_a: Path,
                                                                   tmp_path: Path) -> None:
    from logs.export import read_nav_track

    # the simulated autopilot stamps SYSTEM_TIME with its boot instant's Unix time
    report = read_tlog(scenario / "telemetry.tlog").report
    assert report.utc_minus_boot_s == pytest.approx(BOOT_UNIX_TIME_S, abs=1e-3)
    meta = ch.read_metadata(run_a)["time"]
    assert float(meta["unix_minus_boot_s"]) == report.utc_minus_boot_s and meta["source"] == "log"
    track = read_nav_track(run_a)
    first = track.points[0]
    expected = datetime.fromtimestamp(BOOT_UNIX_TIME_S + first.t_s, UTC)
    assert track.utc(first.t_s) == expected.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"
