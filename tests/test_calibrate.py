"""Camera calibration: injected mount / clock errors recovered within their sigmas, outlier
frames rejected, an unobservable offset reported, the online accumulator's ready criterion, and
the CLI writing a camera TOML that load_camera reads (small simulated scenario)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.rotations import nav_R_body_from_euler
from fusion.types import AirDataSample, AttitudeSample, GpsSample
from logs.sim.scenario import ScenarioSpec
from logs.sim.simulate import plan_simulation, write_scenario
from vision.calibration.correspondences import FrameCorrespondences
from vision.calibration.estimate import CalibrationConfig, CalibrationResult, calibrate
from vision.calibration.online import OnlineCalibrator, ReadyCriterion
from vision.calibration.output import calibrated_camera_toml, read_video_offset
from vision.calibration.track import NavTrack
from vision.camera import CameraModel, intersect_ground, load_camera

NOMINAL = CameraModel.default()
TRUE_TILT, TRUE_ROLL, TRUE_YAW, TRUE_OFFSET = 1.5, 0.4, 1.0, 0.3  # deg, deg, deg, s
N_SIGMA = 4.0  # recovered within 4 sigma (a failure rate of ~6e-5 per estimate if sigmas are right)


@dataclasses.dataclass(frozen=True)
class Flight:
    frames: list[FrameCorrespondences]
    track: NavTrack


def synthetic_flight(seed: int, *, pattern: str = "s-turns", duration_s: float = 30.0,
                     frame_rate_hz: float = 2.0, points: int = 60, pixel_sigma: float = 1.0,
                     bad_frames: tuple[int, ...] = (), focal_scale: float = 1.0) -> Flight:
    """A flight with known truth: 20 m/s at 60 m, S-turns (or straight and level, or a steady
    12 deg/s turn), AHRS noise
    (0.4 deg roll/pitch, 1.5 deg yaw, white), GPS white noise 0.5 m, baro bias +2 m; frames taken
    by the true camera and stamped on a camera clock TRUE_OFFSET ahead; ``bad_frames`` carry a
    time stamp 1.5 s late (a frame-index glitch) and every other point of theirs moved 8 m."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s + 2.0, 0.05)
    yaw_rate = {"s-turns": np.radians(18.0) * np.sin(2 * np.pi * t / 15.0),
                "straight": np.zeros_like(t), "orbit": np.full_like(t, np.radians(12.0))}[pattern]
    yaw = 0.3 + np.cumsum(yaw_rate) * 0.05
    roll = np.arctan(20.0 * yaw_rate / 9.81)
    pitch = np.full_like(t, np.radians(2.0))
    north = np.cumsum(20.0 * np.cos(yaw)) * 0.05
    east = np.cumsum(20.0 * np.sin(yaw)) * 0.05
    height = 60.0 + 2.0 * np.sin(t / 7.0)
    att_noise = np.radians([0.4, 0.4, 1.5])
    track = NavTrack.from_arrays(
        t, roll + rng.normal(0, att_noise[0], t.size), pitch + rng.normal(0, att_noise[1], t.size),
        yaw + rng.normal(0, att_noise[2], t.size), t[::4], north[::4] + rng.normal(0, 0.5, t[::4].size),
        east[::4] + rng.normal(0, 0.5, t[::4].size), 0.5, t[::2], height[::2] + 2.0)
    true_cam = NOMINAL.with_mount(tilt_down_deg=NOMINAL.tilt_down_deg + TRUE_TILT,
                                  mount_roll_deg=TRUE_ROLL, mount_yaw_deg=TRUE_YAW,
                                  fx=NOMINAL.fx * focal_scale, fy=NOMINAL.fy * focal_scale)
    frames = []
    for k, tk in enumerate(np.arange(1.0, duration_s, 1.0 / frame_rate_hz)):
        i = np.array([tk])
        R = nav_R_body_from_euler(float(np.interp(i, t, roll)[0]), float(np.interp(i, t, pitch)[0]),
                                  float(np.interp(i, t, yaw)[0]))
        c = (float(np.interp(i, t, north)[0]), float(np.interp(i, t, east)[0]))
        h = float(np.interp(i, t, height)[0])
        uv = np.stack([rng.uniform(0, 639, 4 * points), rng.uniform(0, 479, 4 * points)], 1)
        hit = intersect_ground(true_cam.nav_rays_from_pixel(uv, R), c, h)
        keep = np.flatnonzero(hit.valid)[:points]
        ground = np.stack([hit.north_m[keep], hit.east_m[keep]], 1)
        stamp = tk + TRUE_OFFSET
        if k in bad_frames:
            stamp += 1.5
            ground[::2] += np.array([8.0, 0.0])
        obs_uv = uv[keep] + rng.normal(0, pixel_sigma, (keep.size, 2))
        frames.append(FrameCorrespondences(stamp, obs_uv, ground, k))
    return Flight(frames, track)


def check_recovered(r: CalibrationResult) -> None:
    truth = {"tilt_correction_deg": TRUE_TILT, "roll_correction_deg": TRUE_ROLL,
             "yaw_correction_deg": TRUE_YAW, "video_offset_s": TRUE_OFFSET, "height_bias_m": -2.0}
    for name, true in truth.items():
        e = r.estimate(name)
        assert e.observable, name
        assert abs(e.value - true) < N_SIGMA * e.sigma, (name, e.value, e.sigma)


@pytest.fixture(scope="module")
def turning() -> Flight:
    return synthetic_flight(1)


@pytest.fixture(scope="module")
def turning_result(turning: Flight) -> CalibrationResult:
    return calibrate(turning.frames, turning.track, NOMINAL)


def test_injected_mount_and_offset_are_recovered_within_their_sigmas(
        turning_result: CalibrationResult) -> None:
    r = turning_result
    check_recovered(r)
    assert r.estimate("tilt_correction_deg").sigma < 0.1
    assert r.estimate("video_offset_s").sigma < 0.02
    assert r.frames_rejected == 0
    # the nominal camera leaves large residuals, the calibrated one removes the systematic part
    assert r.rms_before_px > 3 * r.rms_after_px
    assert r.rms_fit_px < 1.5 * math.sqrt(2) * 1.0
    assert r.camera.tilt_down_deg == pytest.approx(45.0 + r.estimate("tilt_correction_deg").value)
    assert abs(r.pixel_sigma_px - 1.0) < 0.15


def test_sigmas_match_the_scatter_over_seeds() -> None:
    """Across seeds the errors' spread agrees with the reported sigma (chi-square test)."""
    z = []
    for seed in range(10, 15):
        f = synthetic_flight(seed, duration_s=15.0, points=30)
        r = calibrate(f.frames, f.track, NOMINAL)
        for name, true in (("tilt_correction_deg", TRUE_TILT), ("yaw_correction_deg", TRUE_YAW),
                           ("video_offset_s", TRUE_OFFSET)):
            e = r.estimate(name)
            z.append((e.value - true) / e.sigma)
    chi2 = float(np.sum(np.square(z)))
    # 15 normalised errors: chi-square(15) is below 37.7 with probability 0.999, above 3.5 at 0.995
    assert 3.5 < chi2 < 37.7, z


def test_outlier_frames_are_rejected_and_do_not_bias_the_estimate() -> None:
    bad = (3, 11, 20, 31, 40, 50)
    f = synthetic_flight(2, bad_frames=bad)
    r = calibrate(f.frames, f.track, NOMINAL)
    assert sorted(int(k) for k in r.rejected) == list(bad)
    check_recovered(r)
    loose = calibrate(f.frames, f.track, NOMINAL,
                      CalibrationConfig(frame_reject_chi2=1e9, point_reject_sigma=1e9))
    assert loose.frames_rejected == 0  # without rejection the wrong frames stay in


def test_offset_in_straight_flight_with_biased_gps_is_reported_unobservable() -> None:
    """Straight, level, constant speed: a clock offset only slides frames along the track, which a
    slowly varying GPS error also does; with the GPS error correlated over the whole segment the
    offset is not observable (and not applied), while the mount still is."""
    cfg = CalibrationConfig(gps_correlation_s=1e5)
    f = synthetic_flight(3, pattern="straight")
    r = calibrate(f.frames, f.track, NOMINAL, cfg)
    off = r.estimate("video_offset_s")
    assert not off.observable
    assert r.video_offset_s == 0.0
    assert any("video_offset_s is not observable" in w for w in r.warnings)
    assert abs(r.estimate("tilt_correction_deg").value - TRUE_TILT) < N_SIGMA * r.estimate(
        "tilt_correction_deg").sigma
    t = synthetic_flight(3)
    assert calibrate(t.frames, t.track, NOMINAL, cfg).estimate("video_offset_s").observable


def test_offset_in_a_steady_turn_is_confounded_with_the_mount() -> None:
    """At constant turn rate and bank a clock offset rotates every frame by the same body-frame
    rotation, which a mount rotation also does; with GPS error correlated over the segment the
    positions do not help either: reported as a strong correlation, not applied."""
    f = synthetic_flight(5, pattern="orbit")
    r = calibrate(f.frames, f.track, NOMINAL, CalibrationConfig(gps_correlation_s=1e5))
    assert not r.estimate("video_offset_s").observable
    assert any("strongly correlated" in w and "video_offset_s" in w for w in r.warnings)
    assert r.video_offset_s == 0.0


def test_a_focal_length_error_is_recovered_when_asked_for() -> None:
    f = synthetic_flight(4, focal_scale=1.03)
    r = calibrate(f.frames, f.track, NOMINAL, CalibrationConfig(estimate_focal=True))
    e = r.estimate("focal_scale")
    assert e.observable and abs(e.value - 1.03) < N_SIGMA * e.sigma and e.sigma < 0.005
    check_recovered(r)
    assert r.camera.fx == pytest.approx(NOMINAL.fx * e.value)
    assert r.correlation.shape == (6, 6) and np.allclose(np.diag(r.correlation), 1.0)
    assert np.allclose(r.correlation, r.correlation.T) and np.all(np.abs(r.correlation) <= 1 + 1e-9)


def test_too_few_frames_is_a_one_line_error(turning: Flight) -> None:
    with pytest.raises(InputError, match="usable frames"):
        calibrate(turning.frames[:3], turning.track, NOMINAL)
    with pytest.raises(InputError, match="must be positive"):
        CalibrationConfig(pixel_sigma_px=0.0)


def _samples(track: NavTrack, ltp: LocalTangentPlane) -> list[object]:
    """The synthetic track as the autopilot's samples (ground at 0 m AMSL)."""
    out: list[tuple[float, int, object]] = []
    for t, r, p, y in zip(track.att_t_s, track.roll_rad, track.pitch_rad, track.yaw_rad,
                          strict=True):
        out.append((t, 0, AttitudeSample(float(t), float(r), float(p),
                                          float(math.remainder(y, 2 * math.pi)))))
    for t, h in zip(track.hgt_t_s, track.height_agl_m, strict=True):
        out.append((t, 1, AirDataSample(float(t), 20.0, float(h))))
    lat, lon, _ = ltp.geodetic_from_ned(track.north_m, track.east_m)
    for t, la, lo in zip(track.gps_t_s, lat, lon, strict=True):
        out.append((t, 2, GpsSample(float(t), float(la), float(lo), 60.0, 3, h_acc_m=0.5)))
    return [s for _, _, s in sorted(out, key=lambda x: (x[0], x[1]))]


def test_online_calibrator_becomes_ready_as_frames_accumulate(turning: Flight) -> None:
    ltp = LocalTangentPlane(60.0, 22.0)
    online = OnlineCalibrator(NOMINAL, ltp, 0.0, solve_every=15,
                              criterion=ReadyCriterion(max_mount_sigma_deg=0.5,
                                                       max_offset_sigma_s=0.01, min_frames=20))
    samples = iter(_samples(turning.track, ltp))
    pending = next(samples)
    states = []
    for fc in turning.frames:
        while pending is not None and pending.t_s <= fc.t_camera_s + 1.5:  # type: ignore[attr-defined]
            online.add_sample(pending)
            pending = next(samples, None)
        assert online.gps_healthy()
        online.add_correspondences(fc)
        if online.update() is not None:
            states.append((online.result.frames_used, online.ready))  # type: ignore[union-attr]
    assert states[0] == (15, False)  # first solve: too few frames, and nothing to confirm yet
    assert states[-1][1], online.status()
    assert "READY" in online.status()
    check_recovered(online.result)  # type: ignore[arg-type]
    online.add_sample(GpsSample(40.0, 0.0, 0.0, 0.0, 1))  # no fix: the healthy phase is over
    online.add_sample(AttitudeSample(45.0, 0.0, 0.0, 0.0))
    assert not online.gps_healthy()


def test_calibrated_toml_round_trips_and_carries_the_offset(turning_result: CalibrationResult,
                                                             tmp_path: Path) -> None:
    p = tmp_path / "cal.toml"
    p.write_text(calibrated_camera_toml(turning_result), encoding="utf-8")
    cam = load_camera(p)
    assert cam == turning_result.camera
    assert read_video_offset(p) == pytest.approx(turning_result.video_offset_s, abs=1e-4)


# --------------------------------------------------------------------------------------------------
# The CLI on a small simulated scenario (real rendering and matching)
# --------------------------------------------------------------------------------------------------

MAP = "builtin:procedural?size_m=900x900&gsd_m=0.5"
SMALL = ScenarioSpec(name="calib-small", map=MAP, pattern="racetrack", duration_s=30.0, agl_m=60.0,
                     leg_length_m=120.0, spacing_m=120.0, bank_deg=35.0,
                     frame_rate_hz=1.0, seed=5, appearance="mild", mount_tilt_error_deg=1.5,
                     mount_yaw_error_deg=1.0, video_clock_offset_s=0.3)


def test_cli_writes_a_camera_toml_that_load_camera_reads(tmp_path_factory: pytest.TempPathFactory,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    from logs.commands import calibrate as cmd

    folder = tmp_path_factory.mktemp("calib") / "scenario"
    write_scenario(plan_simulation(SMALL), folder, progress=False)
    out = folder / "cal.toml"
    parser = argparse.ArgumentParser(prog="fbnav")
    cmd.add_parser(parser.add_subparsers())
    args = parser.parse_args(["calibrate", str(folder), "--map", MAP, "--out", str(out), "--json"])
    assert args.func(args) == 0
    record = json.loads(capsys.readouterr().out)
    cam = load_camera(out)
    assert read_video_offset(out) == pytest.approx(record["video_offset_s"], abs=1e-4)
    est = record["estimates"]
    assert record["frames_used"] >= 20
    off = est["video_offset_s"]
    assert off["observable"] and abs(off["value"] - 0.3) < N_SIGMA * off["sigma"]
    tilt = est["tilt_correction_deg"]
    # the simulated AHRS's own roll/pitch bias (0.5 deg sigma) is part of what is measured
    assert tilt["observable"] and abs(tilt["value"] - 1.5) < 1.5 + N_SIGMA * tilt["sigma"]
    for key, name in (("tilt_down_deg", "tilt_correction_deg"), ("mount_yaw_deg",
                                                                 "yaw_correction_deg")):
        e = est[name]
        nominal = 45.0 if key == "tilt_down_deg" else 0.0
        assert getattr(cam, key) == pytest.approx(nominal + (e["value"] if e["observable"]
                                                             else 0.0))
    assert record["rms_after_px"] < 0.5 * record["rms_before_px"]
    bad = parser.parse_args(["calibrate", str(folder / "telemetry.tlog"), "--map", MAP])
    with pytest.raises(InputError, match="--video"):
        bad.func(bad)
