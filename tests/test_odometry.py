"""Frame-to-frame visual odometry: the odometer on simulated frames, its measurement model, and the
navigator fusing it.

The odometer runs on consecutive frames of the independent ray-cast camera (``vision.simcam``,
appearance ``hard``: re-textured ground, per-frame noise, vignetting, JPEG) over the procedural map,
fed a seeded noisy AHRS attitude; its displacement is compared with the truth seen along the
frame-0 AHRS yaw (the axes it reports in). The navigator tests use the synthetic racetrack of
``tests/test_navigator.py`` with a fake odometer returning that truth plus seeded noise of its
declared covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy import stats

from fusion.config import FbnavConfig, SensorConfig, override
from fusion.ekf import STATE_DIM, Ekf, ProcessNoise, initial_covariance
from fusion.errors import InputError
from fusion.history import AirEvent, HeldInputs, Timeline
from fusion.localizer import Odometer
from fusion.models import DisplacementMeasurement, displacement_measurement
from fusion.rotations import nav_R_body_from_euler, wrap_pi
from fusion.types import AirDataSample, AttitudeSample, CameraFrame, FrameMotion, InvalidSampleError
from tests.test_navigator import FakeLocalizer, Truth, fly, make_nav, racetrack
from vision.camera import CameraModel
from vision.maps.procedural import procedural_map
from vision.odometry import FrameOdometer, OdometryParams
from vision.simcam import CameraSource, SimulatedCamera

CHI2_2_99 = stats.chi2.ppf(0.99, 2)
GPS_FREE_AFTER_S = 5.0
"""GPS only for the first seconds: long enough to initialise, too short to learn the wind."""


def _rot(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


# --------------------------------------------------------------------------------------------------
# The odometer on simulated camera frames
# --------------------------------------------------------------------------------------------------


@dataclass
class Pass:
    frames: list[CameraFrame]
    ne: np.ndarray  # (N, 2) true camera north/east
    yaw: np.ndarray  # (N,) true yaw
    ahrs: list[AttitudeSample]
    height_m: float


@pytest.fixture(scope="module")
def straight_pass() -> Pass:
    """12 frames at 5 Hz of a 20 m/s straight pass at 60 m over the procedural map (``hard``)."""
    geo_map = procedural_map(seed=2, size_m=(600.0, 600.0), gsd_m=0.5, with_gap=True)
    sim = SimulatedCamera(CameraModel.default(), CameraSource.build(geo_map, "hard", seed=4),
                          supersample=1)
    rng = np.random.default_rng(31)
    h, yaw0, v = 60.0, 0.6, np.array([20.0 * math.cos(0.6) + 3.0, 20.0 * math.sin(0.6) - 2.0])
    frames, ne, yaws, ahrs = [], [], [], []
    for k in range(12):
        t = 0.2 * k
        p = np.array([-150.0, -120.0]) + v * t
        roll, pitch, yaw = 0.02 * math.sin(t), 0.04, yaw0 + 0.01 * t
        image, _ = sim.render(nav_R_body_from_euler(roll, pitch, yaw), (p[0], p[1]), h, rng)
        frames.append(CameraFrame(t, image, frame_index=k))
        ne.append(p)
        yaws.append(yaw)
        ahrs.append(AttitudeSample(t, roll + rng.normal(0, math.radians(0.5)),
                                   pitch + rng.normal(0, math.radians(0.5)),
                                   wrap_pi(yaw + math.radians(3.0) + rng.normal(0, math.radians(2.0)))))
    return Pass(frames, np.array(ne), np.array(yaws), ahrs, h)


def test_odometer_displacements_match_the_truth_within_their_covariance(straight_pass: Pass) -> None:
    # GIVEN consecutive hard-appearance frames and a noisy AHRS (0.5° roll/pitch, 3° + 2° yaw)
    odo = FrameOdometer(CameraModel.default())
    assert isinstance(odo, Odometer)
    nees, errors = [], []
    for k, frame in enumerate(straight_pass.frames):
        # WHEN each frame is paired with the previous one
        m = odo.measure(frame, straight_pass.ahrs[k], straight_pass.height_m)
        if k == 0:
            assert m is None and "first frame" in odo.last_failure
            continue
        if m is None:
            continue
        # THEN the displacement is the truth seen along the previous frame's AHRS yaw ...
        b0 = straight_pass.ahrs[k - 1].yaw_rad - straight_pass.yaw[k - 1]
        truth = _rot(b0) @ (straight_pass.ne[k] - straight_pass.ne[k - 1])
        e = np.array([m.d_north_m, m.d_east_m]) - truth
        errors.append(e)
        nees.append(float(e @ np.linalg.solve(m.covariance, e)))
        assert m.t0_s == straight_pass.frames[k - 1].t_s and m.t_s == frame.t_s
        assert m.inliers >= odo.params.min_inliers
    # ... for most pairs, inside the 99 % ellipse of its own covariance for at least 9 in 10
    assert len(errors) >= 9, odo.last_failure
    assert np.mean(np.array(nees) < CHI2_2_99) >= 0.9, nees
    # and the errors are centimetres on a 4 m step (not the 4 m itself: a sign or axis slip)
    assert float(np.median(np.linalg.norm(errors, axis=1))) < 0.3


def _pairs(odo: FrameOdometer, frames: list[CameraFrame], ahrs: list[AttitudeSample],
           height_m: float) -> list[FrameMotion | None]:
    return [odo.measure(f, a, height_m) for f, a in zip(frames, ahrs, strict=True)][1:]


def test_the_oblique_attitude_gain_grows_the_covariance_in_a_bank_only(straight_pass: Pass) -> None:
    # GIVEN the near-level straight pass and three frames of the same ground in a 40 deg bank
    cam = CameraModel.default()
    geo_map = procedural_map(seed=2, size_m=(600.0, 600.0), gsd_m=0.5, with_gap=True)
    sim = SimulatedCamera(cam, CameraSource.build(geo_map, "hard", seed=4), supersample=1)
    rng = np.random.default_rng(5)
    banked, att = [], []
    for k in range(3):
        t, p = 0.2 * k, np.array([-150.0, -120.0]) + np.array([16.0, 12.0]) * 0.2 * k
        R = nav_R_body_from_euler(math.radians(40.0), 0.04, 0.6)
        banked.append(CameraFrame(t, sim.render(R, (p[0], p[1]), 60.0, rng)[0], frame_index=k))
        att.append(AttitudeSample(t, math.radians(40.0), 0.04, 0.6))
    plain, oblique = FrameOdometer(cam), FrameOdometer(cam, OdometryParams(oblique_attitude_gain=True))
    # WHEN both odometers measure the same pairs
    level = list(zip(_pairs(plain, straight_pass.frames, straight_pass.ahrs, 60.0),
                     _pairs(oblique, straight_pass.frames, straight_pass.ahrs, 60.0), strict=True))
    bank = list(zip(_pairs(plain, banked, att, 60.0), _pairs(oblique, banked, att, 60.0), strict=True))
    # THEN the displacements are the same and the covariance never smaller ...
    def ratios(pairs: list) -> list[float]:
        out = []
        for a, b in pairs:
            assert (a is None) == (b is None)
            if a is None or b is None:
                continue
            assert (a.d_north_m, a.d_east_m) == (b.d_north_m, b.d_east_m)
            assert np.all(np.linalg.eigvalsh(b.covariance - a.covariance) >= -1e-12)
            out.append(float(np.trace(b.covariance) / np.trace(a.covariance)))
        return out
    flat, steep = ratios(level), ratios(bank)
    # ... little changed in level flight (2.3 deg nose-up makes the axis 47.3 deg off nadir, not
    # 45: sigma x1.09, the attitude term's variance x1.18, the term that dominates here) ...
    assert len(flat) >= 9 and max(flat) < 1.3, flat
    # ... and clearly larger in the bank, where the camera looks far to the side (x1.7 in sigma)
    assert steep and min(steep) > 1.5, steep


def test_odometer_refuses_bad_pairs_without_raising(straight_pass: Pass) -> None:
    cam = CameraModel.default()
    odo = FrameOdometer(cam)
    f0, f1 = straight_pass.frames[0], straight_pass.frames[1]
    a0, a1 = straight_pass.ahrs[0], straight_pass.ahrs[1]
    assert odo.measure(f0, a0, 60.0) is None
    # frames too far apart in time
    late = CameraFrame(f0.t_s + 5.0, f1.image)
    assert odo.measure(late, a1, 60.0) is None and "apart" in odo.last_failure
    # a uniform frame is refused and breaks the pair
    grey = CameraFrame(late.t_s + 0.2, np.full((cam.height, cam.width), 128, np.uint8))
    assert odo.measure(grey, a1, 60.0) is None and "unusable" in odo.last_failure
    nxt = CameraFrame(grey.t_s + 0.2, f1.image)
    assert odo.measure(nxt, a1, 60.0) is None and "first frame" in odo.last_failure
    # a nonsense height is an input error
    with pytest.raises(InputError, match="height"):
        odo.measure(nxt, a1, float("nan"))
    odo.reset()
    assert odo.measure(f1, a1, 60.0) is None and "first frame" in odo.last_failure


def test_frame_motion_refuses_non_finite_values_and_reversed_times() -> None:
    with pytest.raises(InvalidSampleError, match="precede"):
        FrameMotion(1.0, 1.0, 0.0, 0.0, np.eye(2))
    with pytest.raises(InvalidSampleError, match="finite"):
        FrameMotion(0.0, 0.2, float("nan"), 0.0, np.eye(2))
    with pytest.raises(InvalidSampleError):
        FrameMotion(0.0, 0.2, 1.0, 0.0, -np.eye(2))


# --------------------------------------------------------------------------------------------------
# The measurement model
# --------------------------------------------------------------------------------------------------


def test_displacement_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        x = np.array([*rng.normal(0, 100, 2), *rng.normal(0, 6, 2), rng.normal(0, 0.2),
                      1.0 + rng.normal(0, 0.05)])
        model = DisplacementMeasurement(0.2, "vision_odometry", rng.normal(0, 4, 2), np.eye(2),
                                        rng.normal(0, 4, 2), 0.2)
        H = model.jacobian(x, None)
        num = np.empty((2, STATE_DIM))
        for k in range(STATE_DIM):
            dx = np.zeros(STATE_DIM)
            dx[k] = 1e-6
            num[:, k] = (model.h(x + dx, None) - model.h(x - dx, None)) / 2e-6
        np.testing.assert_allclose(H, num, atol=1e-7)
        assert np.all(H[:, :2] == 0.0)  # it does not observe the position


def test_displacement_model_predicts_the_truth_seen_along_the_ahrs_yaw() -> None:
    # GIVEN a constant wind, heading bias and airspeed scale over a straight interval
    wind, bias, scale, tas, yaw_true, dt = np.array([4.0, -3.0]), math.radians(5.0), 1.04, 20.0, \
        0.7, 0.2
    yaw_ahrs = yaw_true + bias  # true yaw = AHRS yaw - bias
    true_disp = (scale * tas * np.array([math.cos(yaw_true), math.sin(yaw_true)]) + wind) * dt
    air = tas * np.array([math.cos(yaw_ahrs), math.sin(yaw_ahrs)]) * dt
    model = DisplacementMeasurement(dt, "vision_odometry", np.zeros(2), np.eye(2), air, dt)
    x = np.array([0.0, 0.0, wind[0], wind[1], bias, scale])
    # THEN h(x) is the true displacement rotated by +bias (the AHRS axes)
    np.testing.assert_allclose(model.h(x, None), _rot(bias) @ true_disp, atol=1e-12)


def test_measurement_noise_adds_input_yaw_and_height_terms() -> None:
    # GIVEN a 4 m displacement north, a small image covariance and an input covariance
    motion = FrameMotion(0.0, 0.2, 4.0, 0.0, np.eye(2) * 1e-4)
    input_cov = np.diag([0.5, 2.0])  # (m/s)^2, along / across
    m = displacement_measurement(motion, (4.0, 0.0, 4), input_cov, math.radians(2.0), 50.0, 1.0)
    # THEN R adds dt^2 x the input covariance, the start yaw's rotation across and the height's
    # scale along
    across = (4.0 * math.radians(2.0)) ** 2
    along = (4.0 * 1.0 / 50.0) ** 2
    np.testing.assert_allclose(np.diag(m.R), [1e-4 + 0.04 * 0.5 + along, 1e-4 + 0.04 * 2.0 + across],
                               rtol=1e-9)
    assert m.source == "vision_odometry" and m.dt_s == pytest.approx(0.2)
    np.testing.assert_allclose(m.air_disp_m, [4.0, 0.0])


def test_timeline_air_displacement_integrates_the_held_inputs() -> None:
    noise = ProcessNoise.from_config(SensorConfig())
    air = AirEvent.of(AirDataSample(0.0, 20.0, 0.0))
    held = HeldInputs().with_input(AttitudeSample(0.0, 0.0, 0.0, 0.0)).with_input(air)
    P0 = initial_covariance(1.0, 1.0, 0.1, 0.05)
    tl = Timeline(Ekf(np.array([0, 0, 0, 0, 0, 1.0]), P0, noise, 5.0), 0.0, held, 10.0)
    tl.insert(0.1, AttitudeSample(0.1, 0.0, 0.0, math.pi / 2))
    n, e, k = tl.air_displacement(0.05, 0.25)
    tas = air.tas_mps
    assert (n, e) == pytest.approx((tas * 0.05, tas * 0.15)) and k == 2
    assert tl.air_displacement(-1.0, 0.2) is None  # older than the history


# --------------------------------------------------------------------------------------------------
# The navigator fusing odometry
# --------------------------------------------------------------------------------------------------


@dataclass
class FakeOdometer:
    """Truth seen along the frame-0 AHRS yaw + seeded noise of the declared sigma."""

    truth: Truth
    sigma_m: float = 0.1
    seed: int = 0
    name: str = "fake-odometer"
    last_failure: str = ""
    calls: list[float] = field(default_factory=list)
    remembered: list[float] = field(default_factory=list)
    outliers: dict[int, tuple[float, float]] = field(default_factory=dict)  # call index -> offset

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self._prev: tuple[float, float] | None = None  # (t, AHRS yaw)

    def reset(self) -> None:
        self._prev = None

    def remember(self, frame: CameraFrame, attitude: AttitudeSample, height_agl_m: float) -> None:
        self.remembered.append(frame.t_s)
        self._prev = (frame.t_s, attitude.yaw_rad)

    def measure(self, frame: CameraFrame, attitude: AttitudeSample,
                height_agl_m: float) -> FrameMotion | None:
        self.calls.append(frame.t_s)
        prev, self._prev = self._prev, (frame.t_s, attitude.yaw_rad)
        if prev is None:
            self.last_failure = "first frame of a pair"
            return None
        n0, e0, yaw0 = self.truth.at(prev[0])
        n1, e1, _ = self.truth.at(frame.t_s)
        d = _rot(prev[1] - yaw0) @ np.array([n1 - n0, e1 - e0])
        d = d + self.sigma_m * self.rng.standard_normal(2)
        d = d + np.asarray(self.outliers.get(len(self.calls) - 1, (0.0, 0.0)))
        return FrameMotion(prev[0], frame.t_s, float(d[0]), float(d[1]),
                           np.eye(2) * self.sigma_m**2)


def test_odometry_holds_the_wind_and_the_position_without_fixes() -> None:
    # GIVEN GPS for the first seconds only (the wind not yet known), then no fixes of any kind
    flight = racetrack(3, 200.0, frame_hz=5.0)
    runs = {}
    for with_odometry in (False, True):
        odo = FakeOdometer(flight.truth, seed=4) if with_odometry else None
        nav = make_nav(None, odometer=odo)
        # WHEN the navigator dead-reckons, with and without the odometer
        runs[with_odometry] = fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
        if odo is not None:
            assert len(odo.calls) == len(flight.frames)  # every frame (GPS initialises first)
            assert any(d.source == "vision_odometry" and d.fused for d in nav.diagnostics())
    dr, vo = runs[False], runs[True]
    # THEN with odometry the wind converges to the truth within 3 sigma ...
    late = vo.t > 150.0
    werr = vo.x[late, 2:4] - np.array(flight.wind)
    wsd = np.sqrt(np.stack([vo.P[late, 2, 2], vo.P[late, 3, 3]], axis=1))
    assert np.all(np.abs(werr) < 3.0 * wsd)
    assert float(np.abs(werr).max()) < 0.5
    # ... and the position error stays a fraction of dead reckoning's, truth inside 3 sigma
    err_dr = np.linalg.norm(dr.err, axis=1).max()
    err_vo = np.linalg.norm(vo.err, axis=1).max()
    assert err_vo < 0.25 * err_dr, (err_vo, err_dr)
    last = vo.err[-1]
    assert float(last @ np.linalg.solve(vo.cov[-1], last)) < stats.chi2.ppf(0.9973, 2)
    # the covariance stays symmetric positive definite and finite throughout
    assert np.all(np.isfinite(vo.P))
    assert np.all(np.linalg.eigvalsh(vo.P) > 0.0)


def test_odometry_with_no_image_texture_changes_nothing() -> None:
    # GIVEN an odometer that never finds a displacement
    class Blind(FakeOdometer):
        def measure(self, frame, attitude, height_agl_m):  # type: ignore[override]
            self.last_failure = "no texture"
            return None

    flight = racetrack(3, 60.0, frame_hz=5.0)
    a = fly(make_nav(None), flight, gps_until_s=GPS_FREE_AFTER_S)
    b = fly(make_nav(None, odometer=Blind(flight.truth)), flight, gps_until_s=GPS_FREE_AFTER_S)
    # THEN the solutions are the dead-reckoning ones, bit for bit
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)


@pytest.mark.parametrize("mode", ["gaps", "always"])
def test_gaps_mode_measures_only_frames_without_a_fused_fix(mode: str) -> None:
    # GIVEN fixes on every frame except during a 10 s outage
    flight = racetrack(3, 60.0, frame_hz=5.0)
    loc = FakeLocalizer(flight.truth, sigma_m=2.0, outages=((30.0, 40.0),))
    odo = FakeOdometer(flight.truth, seed=4)
    nav = make_nav(loc, override(FbnavConfig(), "vision.odometry", mode), odometer=odo)
    # WHEN the navigator runs with GPS lost after 5 s
    fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
    calls = np.array(odo.calls)
    if mode == "always":
        # THEN "always" pairs every frame
        assert len(odo.calls) == len(flight.frames) and not odo.remembered
    else:
        # THEN "gaps" pairs only the outage's frames and keeps the others for the next pair
        assert np.all((calls >= 30.0) & (calls < 40.0)) and len(calls) == 50
        assert len(odo.remembered) == len(flight.frames) - 50


def test_odometry_off_in_the_config_ignores_a_given_odometer() -> None:
    # GIVEN an odometer handed to a navigator whose config says vision.odometry = "off"
    flight = racetrack(3, 60.0, frame_hz=5.0)
    odo = FakeOdometer(flight.truth, seed=4)
    nav = make_nav(None, override(FbnavConfig(), "vision.odometry", "off"), odometer=odo)
    # WHEN it runs with GPS lost after 5 s
    run = fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
    # THEN the odometer is never called or fed, nothing is fused, and it dead-reckons
    assert nav.odometer is None and not odo.calls and not odo.remembered
    assert not any(d.source == "vision_odometry" for d in nav.diagnostics())
    plain = fly(make_nav(None), flight, gps_until_s=GPS_FREE_AFTER_S)
    np.testing.assert_array_equal(run.x, plain.x)


def test_an_odometry_outlier_is_rejected_by_its_3_sigma_gate_and_logged() -> None:
    # GIVEN odometry with a 2 m error on one pair (call 400, t = 80 s), no fixes after 5 s
    flight = racetrack(3, 100.0, frame_hz=5.0)
    odo = FakeOdometer(flight.truth, seed=4, outliers={400: (2.0, 0.0)})
    nav = make_nav(None, odometer=odo)
    fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
    records = [d for d in nav.diagnostics() if d.source == "vision_odometry"]
    # THEN that pair is rejected (test ratio against the 3-sigma gate above 1) and logged ...
    bad = [d for d in records if abs(d.t_s - odo.calls[400]) < 1e-9]
    assert len(bad) == 1 and bad[0].rejected and not bad[0].fused and bad[0].test_ratio > 1.0
    # ... while nearly all honest pairs pass (3 sigma keeps 98.9 % of a 2-D Gaussian)
    honest = [d for d in records if d is not bad[0]]
    assert np.mean([d.fused for d in honest]) > 0.97


def test_navigator_refuses_an_object_that_is_not_an_odometer() -> None:
    with pytest.raises(InputError, match="not an Odometer"):
        make_nav(None, odometer=object())
