"""``fbnav link --calibrate-online``: the link's calibration hook (logs/link_calibration.py).

The :class:`logs.link.Link` is driven synchronously — a fake MAVLink connection fed the messages a
simulated autopilot would send (:func:`tests.link_peer._schedule` on a synthetic racetrack), a
manual clock, frames handed to the link's frame step directly — with a stub calibrator (ready
after a set number of frames, fixed estimates) so that only the glue is under test: what reaches
the calibrator and when, the announcements, the localiser switch and the frame-time shift, and
that nothing is sent while GPS is healthy. The real calibrator is tested in test_calibrate.py.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fusion.config import FbnavConfig, override
from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.localizer import LocalizerPrior
from fusion.types import AirDataSample, AttitudeSample, CameraFrame, GpsSample, NoFix, NoFixReason
from logs.link import Link
from logs.link_calibration import LinkCalibration, write_calibration_record
from logs.sim.sensors import SensorSpec, simulate_sensors
from logs.sim.trajectory import synthetic
from tests import link_peer as lp
from vision.calibration.estimate import Estimate

LTP = LocalTangentPlane(60.45, 22.30, 35.0)
FRAME_RATE_HZ = 5.0
CALIB_RATE_HZ = 1.0
OFFSET_S = 0.3


# --------------------------------------------------------------------------------------------------
# Test doubles
# --------------------------------------------------------------------------------------------------

@dataclass
class StubResult:
    frames_used: int
    camera: str = "calibrated camera"
    video_offset_s: float = OFFSET_S

    def estimate(self, name: str) -> Estimate:
        values = {"tilt_correction_deg": (1.52, 0.05, "deg"), "yaw_correction_deg": (0.27, 0.08, "deg"),
                  "roll_correction_deg": (0.1, 0.06, "deg"), "video_offset_s": (OFFSET_S, 0.007, "s")}
        v, s, u = values[name]
        return Estimate(name, v, s, u, True)


@dataclass
class StubCalibrator:
    """Keeps every sample / frame it is given; solves every 2 frames, ready after ``ready_after``."""

    ready_after: int
    samples: list[Any] = field(default_factory=list)
    frame_times: list[float] = field(default_factory=list)
    frames_seen: int = 0
    frames_matched: int = 0
    result: StubResult | None = None
    add_frame_delay_s: float = 0.0
    camera: Any = "calibrated camera"

    @property
    def ready(self) -> bool:
        return self.result is not None and self.result.frames_used >= self.ready_after

    def add_sample(self, sample: object) -> None:
        self.samples.append(sample)

    def add_frame(self, frame: CameraFrame) -> bool:
        time.sleep(self.add_frame_delay_s)
        self.frames_seen += 1
        self.frames_matched += 1
        self.frame_times.append(frame.t_s)
        return True

    def update(self, force: bool = False) -> StubResult | None:
        if self.frames_matched % 2:
            return None
        self.result = StubResult(self.frames_matched, self.camera)
        return self.result

    def status(self) -> str:
        return f"stub: {self.frames_matched} frames"


class RecordingLocalizer:
    """Never fixes (so nothing vision-driven is ever sent); remembers the frame times it saw."""

    def __init__(self, name: str) -> None:
        self.name, self.times = name, list[float]()

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> NoFix:
        self.times.append(frame.t_s)
        return NoFix(frame.t_s, NoFixReason.TOO_FEW_INLIERS, "test double")


class SpyOdometer:
    """An :class:`fusion.localizer.Odometer` that never measures; keeps which frames it was given."""

    name = "spy"

    def __init__(self, camera: Any) -> None:
        self.camera, self.last_failure = camera, "spy"
        self.calls: list[tuple[str, float]] = []

    def measure(self, frame: CameraFrame, attitude: AttitudeSample, height_agl_m: float) -> None:
        self.calls.append(("measure", frame.t_s))

    def remember(self, frame: CameraFrame, attitude: AttitudeSample, height_agl_m: float) -> None:
        self.calls.append(("remember", frame.t_s))

    def reset(self) -> None:
        self.calls.append(("reset", -1.0))


class ManualClock:
    scale = 1.0

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds


class FakeConnection:
    """Returns the queued messages; keeps what the link sends as (local time, message)."""

    def __init__(self, clock: ManualClock) -> None:
        self.out = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        self.clock = clock
        self.inbox: list[Any] = []
        self.sent: list[tuple[float, Any]] = []

    @property
    def source_system(self) -> int:
        return int(self.out.srcSystem)

    @source_system.setter
    def source_system(self, sysid: int) -> None:
        self.out.srcSystem = sysid

    def receive(self) -> list[Any]:
        msgs, self.inbox = self.inbox, []
        return msgs

    def send(self, msg: Any) -> None:
        self.sent.append((self.clock.t, msg))

    def texts(self) -> list[tuple[float, str]]:
        return [(t, m.text) for t, m in self.sent if m.get_type() == "STATUSTEXT"]


class Recorder:
    def __init__(self) -> None:
        self.records: list[tuple[str, dict[str, Any]]] = []

    def write_json(self, topic: str, record: dict[str, Any], log_time_s: float, **_: Any) -> None:
        self.records.append((topic, record))


@dataclass
class Run:
    link: Link
    conn: FakeConnection
    calibrator: StubCalibrator
    nominal: RecordingLocalizer
    built: list[RecordingLocalizer]
    frame_times: np.ndarray


def run_link(loss_s: float, end_s: float, ready_after: int, camera: Any = None,
             calibrated_camera: Any = "calibrated camera", odometry: str = "gaps") -> Run:
    traj = synthetic("racetrack", end_s + 2.0, airspeed_mps=20.0, height_agl_m=100.0,
                     ground_elevation_amsl_m=LTP.h0_m, wind_ne_mps=(2.0, -1.5), seed=4)
    sensors = simulate_sensors(traj, SensorSpec(telemetry_latency_s=0.0, telemetry_jitter_s=0.0,
                                                gps_denied_from_s=loss_s), 7, LTP)
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mavlink.MAVLink(None)
    schedule = [(t, parser.parse_buffer(m.pack(ap))[0]) for t, _, m in lp._schedule(ap, sensors, None, None)
                if t <= end_s]
    clock = ManualClock()
    conn = FakeConnection(clock)
    calibrator = StubCalibrator(ready_after, camera=calibrated_camera)
    nominal, built = RecordingLocalizer("nominal"), []

    def make_localizer(camera: Any) -> RecordingLocalizer:
        built.append(RecordingLocalizer(str(camera)))
        return built[-1]

    cal = LinkCalibration(lambda: calibrator, make_localizer, rate_hz=CALIB_RATE_HZ, threaded=False)
    cfg = override(override(FbnavConfig(), "link.profile", "ardupilot-gps"), "vision.odometry", odometry)
    link = Link(cfg, conn, LTP, LTP.h0_m, localizer=nominal, clock=clock, calibration=cal,  # type: ignore[arg-type]
                camera=camera)
    frame_times = np.arange(0.5, end_s, 1.0 / FRAME_RATE_HZ)
    image = np.full((12, 16, 3), 128, np.uint8)
    k = 0
    for t, msg in schedule:
        while k < frame_times.size and frame_times[k] <= t:
            clock.t = float(frame_times[k])
            link._frame_in(CameraFrame(float(frame_times[k]), image, k))
            link.poll()
            k += 1
        clock.t = t
        conn.inbox.append(msg)
        link.poll()
    link.close()
    return Run(link, conn, calibrator, nominal, built, frame_times)


# --------------------------------------------------------------------------------------------------
# Tests
# --------------------------------------------------------------------------------------------------

LOSS_S, END_S = 16.0, 20.0


@pytest.fixture(scope="module")
def ready_run() -> Run:
    return run_link(LOSS_S, END_S, ready_after=6)


def test_only_gps_healthy_samples_and_rate_limited_frames_reach_the_calibrator(ready_run: Run) -> None:
    c = ready_run.calibrator
    kinds = {type(s) for s in c.samples}
    assert kinds == {AttitudeSample, AirDataSample, GpsSample}
    assert all(s.has_3d_fix for s in c.samples if isinstance(s, GpsSample))
    ready_t = next(t for t, text in ready_run.conn.texts() if "calibration ready" in text)
    # samples stop once ready (fed only until then) and never come from after the GPS loss
    assert max(s.t_s for s in c.samples) <= min(ready_t, LOSS_S) + 0.05
    gaps = np.diff(c.frame_times)
    assert c.frame_times and np.all(gaps >= 1.0 / CALIB_RATE_HZ - 1e-6)  # 5 Hz frames, 1 Hz kept
    assert len(c.frame_times) == c.ready_after
    assert len(ready_run.frame_times[ready_run.frame_times < c.frame_times[-1]]) > 3 * len(c.frame_times)


def test_readiness_is_announced_and_the_localiser_switched_before_gps_loss(ready_run: Run) -> None:
    texts = ready_run.conn.texts()
    ready = [(t, s) for t, s in texts if "calibration ready" in s]
    assert len(ready) == 1 and ready[0][0] < LOSS_S
    assert any("tilt +1.52+-0.05" in s for _, s in texts)
    assert any("frame offset +0.300+-0.007 s" in s for _, s in texts)
    assert any(s.startswith("fbnav: calib 2 fr") for _, s in texts)  # progress after each solve
    assert all(len(s) <= 50 and s.isascii() for _, s in texts)
    assert not any("nominal camera" in s for _, s in texts)
    assert len(ready_run.built) == 1 and ready_run.link.localizer is ready_run.built[0]
    assert ready_run.built[0].name == "calibrated camera"
    # the calibrated localiser sees frames moved by the calibrated offset (applied offset 0)
    seen = np.array(ready_run.built[0].times)
    assert seen.size > 10
    shifted = ready_run.frame_times - OFFSET_S
    assert np.all(np.min(np.abs(seen[:, None] - shifted[None, :]), axis=1) < 1e-9)
    assert max(ready_run.nominal.times) < ready[0][0] + 1e-9


def test_nothing_is_sent_while_gps_is_healthy(ready_run: Run) -> None:
    types = {m.get_type() for t, m in ready_run.conn.sent if t < LOSS_S}
    assert types <= {"HEARTBEAT", "STATUSTEXT"}
    assert {m.get_type() for _, m in ready_run.conn.sent} >= {"HEARTBEAT", "STATUSTEXT"}


def test_calibration_status_is_recorded_on_its_channel(ready_run: Run) -> None:
    rec = Recorder()
    link = ready_run.link
    cal = link.calibration
    update = cal._record(1.0, "progress", "stub", StubResult(4))  # the record the link writes
    write_calibration_record(rec, update)
    topic, record = rec.records[0]
    assert topic == "/link/calibration"
    assert record["tilt_deg"] == pytest.approx(1.52) and record["offset_sigma_s"] == pytest.approx(0.007)
    assert record["frames_used"] == 4 and record["frames_offered"] >= ready_run.calibrator.ready_after


def test_gps_lost_before_ready_keeps_the_nominal_camera_and_says_so_once() -> None:
    run = run_link(8.0, 14.0, ready_after=1000)
    texts = [s for _, s in run.conn.texts()]
    assert sum("calib not ready: nominal camera" in s for s in texts) == 1
    assert not any("calibration ready" in s for s in texts)
    assert run.link.localizer is run.nominal and not run.built
    assert run.link.frame_shift_s == 0.0
    assert run.calibrator.frame_times and max(run.calibrator.frame_times) < 8.0
    assert max(s.t_s for s in run.calibrator.samples) < 8.0 + 0.05
    assert max(run.nominal.times) > 12.0  # the nominal localiser keeps working after the loss


def test_a_busy_calibration_thread_drops_frames_and_never_blocks_the_caller() -> None:
    calibrator = StubCalibrator(1000, add_frame_delay_s=0.2)
    cal = LinkCalibration(lambda: calibrator, RecordingLocalizer, rate_hz=50.0)
    cal.start()
    try:
        image = np.zeros((4, 4), np.uint8)
        for k in range(200):  # telemetry well ahead of every frame, GPS trusted
            cal.sample(AttitudeSample(k * 0.1, 0.0, 0.0, 0.0), True)
        wall = []
        for k in range(40):
            t0 = time.perf_counter()
            cal.offer_frame(CameraFrame(k * 0.1, image, k))
            wall.append(time.perf_counter() - t0)
            threading.Event().wait(0.005)
        assert max(wall) < 0.05  # 0.2 s per frame in the calibrator, never in the caller
        assert cal.frames_dropped > 20 and cal.frames_offered + cal.frames_dropped == 40
    finally:
        cal.close()
    assert 1 <= len(calibrator.frame_times) <= cal.frames_offered


def test_the_production_hook_builds_an_online_calibrator_and_the_links_localiser() -> None:
    from logs.link_calibration import online_calibration
    from vision.calibration.online import OnlineCalibrator
    from vision.camera import CameraModel
    from vision.maps import load_map

    geo_map = load_map("builtin:procedural?size_m=300x300")
    cal = online_calibration(FbnavConfig(), geo_map, CameraModel.default(), rate_hz=2.0,
                             applied_offset_s=0.25)
    assert isinstance(cal.calibrator, OnlineCalibrator) and cal.calibrator.extractor is not None
    assert cal.period_s == pytest.approx(0.5) and cal.applied_offset_s == 0.25
    assert cal.calibrator.status().startswith("calib: 0 frames")
    assert callable(getattr(cal._make_localizer(CameraModel.default()), "locate", None))
    # the real calibrator through the hook: a featureless frame is matched (and not kept)
    traj = synthetic("racetrack", 8.0, airspeed_mps=20.0, height_agl_m=100.0,
                     ground_elevation_amsl_m=geo_map.ground_elevation_amsl_m, seed=4)
    sensors = simulate_sensors(traj, SensorSpec(telemetry_latency_s=0.0, telemetry_jitter_s=0.0),
                               7, geo_map.ltp)
    items: list[Any] = [*sensors.attitude, *sensors.air, *sensors.gps]
    for item in sorted(items, key=lambda x: x.t_s):
        cal.sample(item, True)
    cam = CameraModel.default()
    extractor, calls = cal.calibrator.extractor, list[float]()
    real_extract = extractor.extract

    def counting(*a: Any, **k: Any) -> Any:
        calls.append(a[1])
        return real_extract(*a, **k)

    extractor.extract = counting  # type: ignore[method-assign]
    assert cal.offer_frame(CameraFrame(2.0, np.zeros((cam.height, cam.width, 3), np.uint8), 0))
    cal._step()  # what the calibration thread does
    assert cal.calibrator.frames_seen == 1 and cal.calibrator.frames_matched == 0 and calls == [2.0]
    assert cal.calibrator.gps_healthy(2.0)
    with pytest.raises(InputError, match="calibration-rate"):
        LinkCalibration(lambda: cal.calibrator, RecordingLocalizer, rate_hz=0.0)


def test_an_autopilot_reboot_restarts_an_unfinished_calibration() -> None:
    made: list[StubCalibrator] = []

    def factory() -> StubCalibrator:
        made.append(StubCalibrator(1000))
        return made[-1]

    cal = LinkCalibration(factory, RecordingLocalizer, threaded=False)
    cal.reset()  # nothing fed yet (the link's start): no new calibrator
    cal.poll(0.0, True)
    assert len(made) == 1
    for k in range(30):
        cal.sample(AttitudeSample(k * 0.1, 0.0, 0.0, 0.0), True)
    cal.poll(3.0, True)
    assert len(made[0].samples) == 30
    cal.reset()  # the autopilot rebooted: its clock restarts
    cal.sample(AttitudeSample(0.05, 0.0, 0.0, 0.0), True)
    cal.poll(0.1, True)
    assert len(made) == 2 and [s.t_s for s in made[1].samples] == [0.05]


def test_a_failing_calibrator_ends_the_calibration_with_one_announcement() -> None:
    calibrator = StubCalibrator(2)

    def broken_localizer(camera: Any) -> RecordingLocalizer:
        raise RuntimeError("cannot build (test)")

    cal = LinkCalibration(lambda: calibrator, broken_localizer, threaded=False)
    image = np.zeros((4, 4), np.uint8)
    for k in range(60):
        cal.sample(AttitudeSample(k * 0.1, 0.0, 0.0, 0.0), True)
    for k in range(3):
        cal.offer_frame(CameraFrame(float(k), image, k))
    update = cal.poll(6.0, True)
    assert cal.failed and update.ready is None
    assert [e.text for e in update.events if e.kind == "calibration_failed"] == [
        "fbnav: calibration failed: nominal camera"]
    assert "cannot build" in next(r["status"] for r in update.records if r["kind"] == "error")
    assert not cal.offer_frame(CameraFrame(5.0, image, 5))
    assert not cal.poll(7.0, False).events  # no "GPS lost" message after a failure


def test_the_calibrated_camera_gets_a_fresh_odometer_and_no_pair_spans_the_handover(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """GIVEN the link with a nominal camera (visual odometry on, a spy odometer per camera) and a
    calibration that becomes ready before GPS is lost
    WHEN the calibrated camera is handed over
    THEN the odometer is rebuilt once, for the calibrated camera, at the first frame localised with
    it: the nominal camera's odometer saw only unshifted frames, the calibrated one only frames
    moved by the calibrated offset, each in capture order; with ``vision.odometry = "off"`` no
    odometer is ever built."""
    import logs.link

    made: list[SpyOdometer] = []

    def spy(config: FbnavConfig, camera: Any) -> SpyOdometer | None:
        if config.vision.odometry == "off":
            return None
        made.append(SpyOdometer(camera))
        return made[-1]

    monkeypatch.setattr(logs.link, "make_odometer", spy)
    run = run_link(LOSS_S, END_S, ready_after=6, camera="nominal camera",
                   calibrated_camera="calibrated camera")
    assert [o.camera for o in made] == ["nominal camera", "calibrated camera"]
    assert run.link.nav.odometer is made[1]
    before, after = ([t for kind, t in o.calls if kind != "reset"] for o in made)
    assert len(before) > 10 and len(after) > 10
    assert before == sorted(before) and after == sorted(after)
    on_grid = np.min(np.abs(np.array(before)[:, None] - run.frame_times[None, :]), axis=1)
    shifted = np.min(np.abs(np.array(after)[:, None] - (run.frame_times - OFFSET_S)[None, :]), axis=1)
    assert np.all(on_grid < 1e-9) and np.all(shifted < 1e-9)
    assert np.all(np.min(np.abs(np.array(after)[:, None] - run.frame_times[None, :]), axis=1) > 1e-3)
    # each localiser saw the frames its camera's odometer was given; the first shifted frame
    # (6.8 s) is older than the last nominal one (6.9 s): the navigator refuses it as late
    assert before == run.nominal.times
    assert after == [t for t in run.built[0].times if t > before[-1]]
    assert len(after) >= len(run.built[0].times) - 1 and run.link.counts.frames_late <= 1
    made.clear()
    off = run_link(LOSS_S, END_S, ready_after=6, camera="nominal camera", odometry="off")
    assert not made and off.link.nav.odometer is None and len(off.built[0].times) > 10
