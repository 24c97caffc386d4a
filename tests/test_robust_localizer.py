"""The robust localiser on the procedural map seen by the simulated camera (appearance 'perturbed').

The camera image comes from ``vision.simcam`` (an independent ray caster over a re-textured,
re-sampled, occluded, parallax-warped copy of the map, with per-frame noise, vignetting and JPEG),
so the picture differs from the map the localiser matches against. Frames are drawn with seeded
poses whose TRUE footprint is at least 80 % on valid imagery (the issue's fix-rate denominator);
priors carry seeded errors of the stated sigmas. "Within 3 sigma" means the 3-dof NEES of
(north, east, yaw) is below chi2_3(0.9973) = 14.16.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from fusion.localizer import Localizer, LocalizerPrior
from fusion.rotations import nav_R_body_from_euler, wrap_pi
from fusion.types import CameraFrame, NoFix, NoFixReason, VisionFix
from vision.camera import CameraModel
from vision.footprint import footprint_valid_fraction
from vision.localize.features import frame_sharpness
from vision.localize.robust import RobustLocalizer, result_as_dict
from vision.maps.procedural import procedural_map
from vision.simcam import CameraSource, SimulatedCamera

CHI2_3_3SIGMA = 14.16
ATT_SIGMA = math.radians(0.5)
YAW_SIGMA = math.radians(2.0)
H_SIGMA = 1.0


@dataclass(frozen=True)
class Shot:
    image: np.ndarray
    north_m: float
    east_m: float
    yaw_rad: float
    roll_rad: float
    pitch_rad: float
    height_m: float


@pytest.fixture(scope="module")
def world() -> dict[str, object]:
    geo_map = procedural_map(seed=2, size_m=(600.0, 600.0), gsd_m=0.5, with_gap=True)
    source = CameraSource.build(geo_map, "perturbed", seed=4)
    camera = CameraModel.default()
    sim = SimulatedCamera(camera, source, supersample=1)
    rng = np.random.default_rng(20)
    shots: list[Shot] = []
    while len(shots) < 10:
        n, e = rng.uniform(-260.0, 260.0, 2)
        yaw, roll, pitch = rng.uniform(-math.pi, math.pi), rng.normal(0, 0.15), rng.normal(0, 0.05)
        h = rng.uniform(80.0, 140.0)
        R = nav_R_body_from_euler(roll, pitch, yaw)
        if footprint_valid_fraction(geo_map, camera, R, (n, e), h) < 0.8:
            continue
        image, _ = sim.render(R, (n, e), h, rng)
        shots.append(Shot(image, n, e, yaw, roll, pitch, h))
    loc = RobustLocalizer(geo_map, camera)
    return {"map": geo_map, "camera": camera, "sim": sim, "shots": shots, "loc": loc}


def _prior(shot: Shot, rng: np.random.Generator, offset_ne: tuple[float, float] | None = None,
           sigma_m: float = 8.0, relocalise: bool = False) -> LocalizerPrior:
    d = rng.normal(0.0, sigma_m, 2) if offset_ne is None else np.asarray(offset_ne)
    return LocalizerPrior(
        0.0, shot.north_m + d[0], shot.east_m + d[1], np.eye(2) * sigma_m**2,
        shot.roll_rad + rng.normal(0.0, ATT_SIGMA), shot.pitch_rad + rng.normal(0.0, ATT_SIGMA),
        shot.yaw_rad + rng.normal(0.0, YAW_SIGMA), shot.height_m + rng.normal(0.0, H_SIGMA),
        ATT_SIGMA, ATT_SIGMA, YAW_SIGMA, H_SIGMA, relocalise=relocalise)


def _error(fix: VisionFix, shot: Shot) -> np.ndarray:
    assert fix.yaw_rad is not None
    return np.array([fix.north_m - shot.north_m, fix.east_m - shot.east_m,
                     wrap_pi(fix.yaw_rad - shot.yaw_rad)])


def _nees(fix: VisionFix, shot: Shot) -> float:
    d = _error(fix, shot)
    return float(d @ np.linalg.solve(fix.covariance, d))


def test_is_a_localizer(world: dict) -> None:
    assert isinstance(world["loc"], Localizer)
    assert world["loc"].name == "robust"


def test_fixes_are_accurate_and_within_three_sigma(world: dict) -> None:
    loc: RobustLocalizer = world["loc"]
    rng = np.random.default_rng(30)
    fixes = [(loc.locate(CameraFrame(0.0, s.image), _prior(s, rng)), s) for s in world["shots"]]
    good = [(f, s) for f, s in fixes if isinstance(f, VisionFix)]
    assert len(good) >= 9, [f for f, _ in fixes if isinstance(f, NoFix)]
    horiz = [math.hypot(*_error(f, s)[:2]) for f, s in good]
    assert np.mean(horiz) < 1.5 and max(horiz) < 4.0, horiz
    inside = [_nees(f, s) < CHI2_3_3SIGMA for f, s in good]
    assert np.mean(inside) >= 0.8, [_nees(f, s) for f, s in good]
    for f, _ in good:
        assert f.quality.inliers >= 12 and 0.0 < f.quality.inlier_ratio <= 1.0
        assert 0.0 < f.quality.reprojection_rms_px < 10.0 and f.quality.valid_overlap >= 0.3
        assert f.quality.matcher == "robust" and f.quality.time_ms > 0.0
        assert 0.02 < f.eph_m < 5.0  # neither overconfident to nothing nor a huge ellipse


def test_prior_offset_does_not_pull_the_fix(world: dict) -> None:
    """A prior 30 m off (2 sigma) must give the same fix as a good prior, not one moved towards it."""
    loc: RobustLocalizer = world["loc"]
    rng = np.random.default_rng(31)
    along = []
    for s in world["shots"][:8]:
        angle = rng.uniform(0.0, 2.0 * math.pi)
        u = np.array([math.cos(angle), math.sin(angle)])
        seed = int(rng.integers(1 << 30))
        near = loc.locate(CameraFrame(0.0, s.image), _prior(s, np.random.default_rng(seed),
                                                            (0.0, 0.0), sigma_m=15.0))
        far = loc.locate(CameraFrame(0.0, s.image), _prior(s, np.random.default_rng(seed),
                                                           tuple(30.0 * u), sigma_m=15.0))
        if not (isinstance(near, VisionFix) and isinstance(far, VisionFix)):
            continue
        shift = np.array([far.north_m - near.north_m, far.east_m - near.east_m])
        assert np.linalg.norm(shift) < max(0.3, 0.5 * near.eph_m), shift
        along.append(float(_error(far, s)[:2] @ u))
    assert len(along) >= 6
    assert abs(np.mean(along)) < 0.5, along  # a pulled fix would sit metres towards the prior


def test_fixed_attitude_mode_inflates_the_covariance(world: dict) -> None:
    geo_map, camera = world["map"], world["camera"]
    fixed = RobustLocalizer(geo_map, camera, refine_attitude=False)
    rng = np.random.default_rng(32)
    ratios, inside = [], []
    for s in world["shots"][:6]:
        seed = int(rng.integers(1 << 30))
        a = fixed.locate(CameraFrame(0.0, s.image), _prior(s, np.random.default_rng(seed)))
        b = world["loc"].locate(CameraFrame(0.0, s.image), _prior(s, np.random.default_rng(seed)))
        if isinstance(a, VisionFix) and isinstance(b, VisionFix):
            ratios.append(a.eph_m / b.eph_m)
            inside.append(_nees(a, s) < CHI2_3_3SIGMA)
    assert len(ratios) >= 5
    assert np.median(ratios) > 2.0  # the AHRS error passed through into the fix, and is declared
    assert np.mean(inside) >= 0.8


def test_relocalisation_finds_a_lost_aircraft(world: dict) -> None:
    loc: RobustLocalizer = world["loc"]
    s = world["shots"][0]
    rng = np.random.default_rng(33)
    prior = _prior(s, rng, (120.0, -90.0), sigma_m=200.0, relocalise=True)
    fix = loc.locate(CameraFrame(0.0, s.image), prior)
    assert isinstance(fix, VisionFix), fix
    assert math.hypot(*_error(fix, s)[:2]) < 3.0
    # the same prior without relocalisation searches only its 3-sigma region and finds nothing
    normal = loc.locate(CameraFrame(0.0, s.image), _prior(s, rng, (120.0, -90.0), sigma_m=8.0))
    assert isinstance(normal, NoFix)


def test_relocalisation_view_is_equalised_only_when_every_attempt_is(world: dict) -> None:
    # equalize = "retry" equalises the retries of a normal search, not the relocalisation view:
    # the same fix as with equalisation off; "clahe" equalises it too (a different fix)
    import dataclasses

    from fusion.config import VisionConfig

    s = world["shots"][0]
    prior = _prior(s, np.random.default_rng(33), (120.0, -90.0), sigma_m=200.0, relocalise=True)
    fixes = {mode: RobustLocalizer(world["map"], world["camera"],
                                   dataclasses.replace(VisionConfig(), equalize=mode))
             .locate(CameraFrame(0.0, s.image), prior) for mode in ("retry", "off", "clahe")}
    assert all(isinstance(f, VisionFix) for f in fixes.values()), fixes
    assert (fixes["retry"].north_m, fixes["retry"].east_m) == (fixes["off"].north_m,
                                                               fixes["off"].east_m)
    np.testing.assert_array_equal(fixes["retry"].covariance, fixes["off"].covariance)
    assert fixes["clahe"].north_m != fixes["off"].north_m


def test_exhaustive_relocalisation_agrees_with_the_candidate_shortcut(world: dict) -> None:
    """``reloc_candidates=0`` (every window matched in full) finds the same aircraft."""
    s = world["shots"][2]
    prior = _prior(s, np.random.default_rng(34), (-100.0, 110.0), sigma_m=200.0, relocalise=True)
    fixes = [RobustLocalizer(world["map"], world["camera"], reloc_candidates=k).locate(
        CameraFrame(0.0, s.image), prior) for k in (0, 12)]
    for fix in fixes:
        assert isinstance(fix, VisionFix), fix
        assert math.hypot(*_error(fix, s)[:2]) < 3.0


def test_same_inputs_give_the_same_fix(world: dict) -> None:
    loc: RobustLocalizer = world["loc"]
    s = world["shots"][1]
    a = loc.locate(CameraFrame(0.0, s.image), _prior(s, np.random.default_rng(5)))
    b = loc.locate(CameraFrame(0.0, s.image), _prior(s, np.random.default_rng(5)))
    assert isinstance(a, VisionFix) and isinstance(b, VisionFix)
    assert (a.north_m, a.east_m, a.yaw_rad) == (b.north_m, b.east_m, b.yaw_rad)
    assert np.array_equal(a.covariance, b.covariance)
    # the registration record carries the CPU time of every stage (what bench vision reports)
    timing = loc.last.timing_ms if loc.last is not None else {}
    stages = ("footprint", "rectify", "detect", "map", "match", "msac", "solve")
    assert set(stages) <= set(timing) and all(timing[k] >= 0.0 for k in stages)


def test_result_dict_has_everything_locate_json_needs(world: dict) -> None:
    loc: RobustLocalizer = world["loc"]
    s = world["shots"][2]
    fix = loc.locate(CameraFrame(3.5, s.image), _prior(s, np.random.default_rng(6)))
    d = result_as_dict(fix, world["map"])
    json.dumps(d)
    for key in ("lat_deg", "lon_deg", "north_m", "east_m", "yaw_deg", "covariance",
                "covariance_order", "eph_m", "inliers", "inlier_ratio", "reprojection_rms_px",
                "time_ms", "status", "reason"):
        assert key in d
    assert d["status"] == "fix" and d["reason"] is None and d["t_s"] == 3.5
    assert d["attempt"] == "first"  # this frame registers at once
    back = world["map"].ne_from_latlon(d["lat_deg"], d["lon_deg"])
    assert np.allclose(back, [d["north_m"], d["east_m"]], atol=1e-3)
    nofix = result_as_dict(loc.locate(CameraFrame(3.5, np.zeros_like(s.image)), _prior(
        s, np.random.default_rng(6))), world["map"])
    assert nofix["status"] == "no_fix" and nofix["reason"] == "unreadable_frame"


# ------------------------------------------------------------------------------------- rejections
def _locate(world: dict, image: np.ndarray, prior: LocalizerPrior) -> VisionFix | NoFix:
    return world["loc"].locate(CameraFrame(0.0, image), prior)


def test_uniform_frame_is_featureless(world: dict) -> None:
    s = world["shots"][0]
    out = _locate(world, np.full_like(s.image, 127), _prior(s, np.random.default_rng(1)))
    assert isinstance(out, NoFix) and out.reason == NoFixReason.FEATURELESS


def test_black_frame_is_unreadable(world: dict) -> None:
    s = world["shots"][0]
    out = _locate(world, np.zeros_like(s.image), _prior(s, np.random.default_rng(1)))
    assert isinstance(out, NoFix) and out.reason == NoFixReason.UNREADABLE_FRAME


def test_heavily_blurred_frame_is_featureless(world: dict) -> None:
    s = world["shots"][0]
    blurred = cv2.GaussianBlur(s.image, (0, 0), 10.0)
    assert frame_sharpness(cv2.cvtColor(blurred, cv2.COLOR_BGR2GRAY)) < 0.006
    out = _locate(world, blurred, _prior(s, np.random.default_rng(1)))
    assert isinstance(out, NoFix) and out.reason == NoFixReason.FEATURELESS, out


def test_coarser_view_retry_recovers_a_frame_whose_fine_texture_is_gone(world: dict) -> None:
    # a 4 px blur leaves too few inliers at the prior's grid level; one level (sqrt 2) coarser
    # the ground texture still matches (seeded scene: shot 8 of the module's world; without
    # contrast equalisation, which alone recovers this frame)
    import dataclasses

    from fusion.config import VisionConfig

    s = world["shots"][8]
    frame = CameraFrame(0.0, cv2.GaussianBlur(s.image, (0, 0), 4.0))
    prior = _prior(s, np.random.default_rng(1))
    off = RobustLocalizer(world["map"], world["camera"],
                          dataclasses.replace(VisionConfig(), coarser_retry=False,
                                              retry_ratio_test=0.0, equalize="off"))
    miss = off.locate(frame, prior)
    assert isinstance(miss, NoFix) and miss.reason == NoFixReason.TOO_FEW_INLIERS, miss
    assert "coarser" not in miss.detail
    coarser = RobustLocalizer(world["map"], world["camera"],
                              dataclasses.replace(VisionConfig(), retry_ratio_test=0.0,
                                                  equalize="off"))
    fix = coarser.locate(frame, prior)
    assert isinstance(fix, VisionFix), fix
    assert math.hypot(*_error(fix, s)[:2]) < 3.0 and _nees(fix, s) < CHI2_3_3SIGMA
    # when every retry fails too, the reason keeps each attempt's detail
    flat = CameraFrame(0.0, cv2.GaussianBlur(s.image, (0, 0), 7.0))
    every = world["loc"].locate(flat, prior)
    assert isinstance(every, NoFix), every
    assert "retry (ratio 0.9, equalised)" in every.detail
    assert "retry (ratio 0.9, equalised, coarser view)" in every.detail


def _low_contrast(image: np.ndarray, gain: float) -> np.ndarray:
    """Grey levels compressed ``1 / gain`` times (a hazy or shadowed frame)."""
    return (image.astype(np.float32) * gain + 20.0).astype(np.uint8)


def test_looser_ratio_retry_recovers_a_frame_with_too_few_unambiguous_matches(world: dict) -> None:
    # at 8x compressed contrast (no equalisation) shot 4's nearest map descriptors are rarely
    # 0.8x closer than the second nearest; at the 0.9 retry enough true matches pass
    import dataclasses

    from fusion.config import VisionConfig

    s = world["shots"][4]
    frame = CameraFrame(0.0, _low_contrast(s.image, 0.12))
    prior = _prior(s, np.random.default_rng(1))
    cfg = dataclasses.replace(VisionConfig(), coarser_retry=False, equalize="off")
    strict = RobustLocalizer(world["map"], world["camera"],
                             dataclasses.replace(cfg, retry_ratio_test=0.0))
    miss = strict.locate(frame, prior)
    assert isinstance(miss, NoFix) and miss.reason == NoFixReason.TOO_FEW_INLIERS, miss
    loose = RobustLocalizer(world["map"], world["camera"], cfg)
    fix = loose.locate(frame, prior)
    assert isinstance(fix, VisionFix), fix
    assert math.hypot(*_error(fix, s)[:2]) < 3.0 and _nees(fix, s) < CHI2_3_3SIGMA
    assert loose.last is not None and loose.last.attempt == "retry (ratio 0.9)"
    assert fix.quality.attempt == "retry (ratio 0.9)"  # what replay records and locate prints
    sim = loose.last.similarity
    assert sim.runner_up_support <= cfg.retry_max_ambiguity * sim.support
    # a retry's covariance carries retry_covariance_scale, with or without the consistency model
    from vision.localize.consistency import ConsistentLocalizer

    plain = dataclasses.replace(cfg, retry_covariance_scale=1.0)
    unscaled = RobustLocalizer(world["map"], world["camera"], plain).locate(frame, prior)
    assert isinstance(unscaled, VisionFix) and loose.last.covariance_scale == 2.0
    np.testing.assert_allclose(fix.covariance, 2.0 * unscaled.covariance, rtol=1e-12)
    corrected = [ConsistentLocalizer(RobustLocalizer(world["map"], world["camera"], c))
                 .locate(frame, prior) for c in (cfg, plain)]
    assert all(isinstance(c, VisionFix) for c in corrected)
    np.testing.assert_allclose(corrected[0].covariance, 2.0 * corrected[1].covariance, rtol=1e-12)
    # a retry must be unique: with no competing MSAC support allowed, the same frame is refused
    strict_unique = RobustLocalizer(world["map"], world["camera"],
                                    dataclasses.replace(cfg, retry_max_ambiguity=0.0))
    refused = strict_unique.locate(frame, prior)
    assert isinstance(refused, NoFix) and "not unique" in refused.detail, refused


def test_retry_fix_far_from_the_prior_is_refused_but_a_first_attempt_is_not(world: dict) -> None:
    # shot 1 at 10x compressed contrast registers only at the 0.9 ratio retry; the prior is
    # 30 m off at 8 m sigma: squared Mahalanobis distance ~ 900 / 64 = 14 > 11.8 (the 3-sigma
    # 2-DoF gate)
    import dataclasses

    from fusion.config import VisionConfig

    s = world["shots"][1]
    frame = CameraFrame(0.0, _low_contrast(s.image, 0.1))
    far = _prior(s, np.random.default_rng(1), offset_ne=(30.0, 0.0), sigma_m=8.0)
    cfg = dataclasses.replace(VisionConfig(), coarser_retry=False, equalize="off")
    refused = RobustLocalizer(world["map"], world["camera"], cfg).locate(frame, far)
    # the frame's reason stays the first attempt's; the detail says why the retry was refused
    assert isinstance(refused, NoFix) and refused.reason == NoFixReason.TOO_FEW_INLIERS, refused
    assert "retry (ratio 0.9): retry fix off the prior" in refused.detail, refused.detail
    assert "(the 3-sigma 2-DoF gate)" in refused.detail, refused.detail
    ungated = RobustLocalizer(world["map"], world["camera"],
                              dataclasses.replace(cfg, retry_prior_gate_sigma=0.0))
    fix = ungated.locate(frame, far)
    assert isinstance(fix, VisionFix) and ungated.last is not None, fix
    assert ungated.last.attempt == "retry (ratio 0.9)" and math.hypot(*_error(fix, s)[:2]) < 3.0
    # a first-attempt fix of the normal-contrast frame is never gated on the prior
    first = RobustLocalizer(world["map"], world["camera"], cfg)
    fix = first.locate(CameraFrame(0.0, s.image), far)
    assert isinstance(fix, VisionFix) and first.last is not None and first.last.attempt == "first"
    assert math.hypot(*_error(fix, s)[:2]) < 3.0


def test_contrast_equalisation_finds_more_inliers_in_low_contrast_frames(world: dict) -> None:
    # 5x compressed grey levels: CLAHE on the rectified view restores the corners ORB's fixed
    # FAST threshold misses; the map is not equalised (ORB's binary tests are invariant to a
    # locally monotonic grey-level change)
    import dataclasses

    from fusion.config import VisionConfig

    cfg = dataclasses.replace(VisionConfig(), coarser_retry=False, retry_ratio_test=0.0,
                              equalize="clahe")
    on = RobustLocalizer(world["map"], world["camera"], cfg)
    off = RobustLocalizer(world["map"], world["camera"], dataclasses.replace(cfg, equalize="off"))
    gains = []
    for i, s in enumerate(world["shots"]):
        frame = CameraFrame(0.0, _low_contrast(s.image, 0.2))
        prior = _prior(s, np.random.default_rng(100 + i))
        a, b = on.locate(frame, prior), off.locate(frame, prior)
        assert isinstance(a, VisionFix), (i, a)
        assert math.hypot(*_error(a, s)[:2]) < 3.0
        gains.append(a.quality.inliers / b.quality.inliers if isinstance(b, VisionFix) else math.inf)
    assert sum(g >= 1.5 for g in gains) >= 8, gains


def test_wrong_size_or_type_of_image_is_unreadable(world: dict) -> None:
    s = world["shots"][0]
    prior = _prior(s, np.random.default_rng(1))
    out = _locate(world, s.image[:200, :300], prior)
    assert isinstance(out, NoFix) and out.reason == NoFixReason.UNREADABLE_FRAME

    class NotAFrame:  # bypasses CameraFrame's own validation: a float image must not raise
        t_s = 0.0
        image = s.image.astype(np.float32)

    out = world["loc"].locate(NotAFrame(), prior)  # type: ignore[arg-type]
    assert isinstance(out, NoFix) and out.reason == NoFixReason.UNREADABLE_FRAME


def test_frame_over_the_map_gap_is_rejected(world: dict) -> None:
    geo_map, camera, sim = world["map"], world["camera"], world["sim"]
    # the procedural map's gap is its north-east tile; look into it from above its middle
    R = nav_R_body_from_euler(0.0, 0.0, math.radians(45.0))
    image, _ = sim.render(R, (130.0, 130.0), 90.0, np.random.default_rng(2))
    shot = Shot(image, 130.0, 130.0, math.radians(45.0), 0.0, 0.0, 90.0)
    assert footprint_valid_fraction(geo_map, camera, R, (130.0, 130.0), 90.0) < 0.3
    out = _locate(world, image, _prior(shot, np.random.default_rng(2)))
    assert isinstance(out, NoFix) and out.reason == NoFixReason.MAP_GAP, out


def test_off_map_prior_is_rejected(world: dict) -> None:
    s = world["shots"][0]
    out = _locate(world, s.image, _prior(s, np.random.default_rng(3), (2000.0, -1500.0)))
    assert isinstance(out, NoFix) and out.reason == NoFixReason.OFF_MAP, out
    assert out.quality.valid_overlap == 0.0


def test_camera_looking_above_the_horizon_is_rejected(world: dict) -> None:
    s = world["shots"][0]
    prior = _prior(s, np.random.default_rng(4))
    prior = LocalizerPrior(0.0, prior.north_m, prior.east_m, prior.covariance_ne, 0.0,
                           math.radians(70.0), prior.yaw_rad, prior.height_agl_m)
    out = _locate(world, s.image, prior)
    assert isinstance(out, NoFix) and out.reason == NoFixReason.ABOVE_HORIZON


# ------------------------------------------------------------------------------ other cameras
def test_lens_distortion_and_sift(world: dict) -> None:
    geo_map = world["map"]
    camera = CameraModel.default().with_mount(k1=-0.15, k2=0.04, tilt_down_deg=55.0)
    sim = SimulatedCamera(camera, world["sim"].source, supersample=1)
    s0 = world["shots"][3]
    R = nav_R_body_from_euler(s0.roll_rad, s0.pitch_rad, s0.yaw_rad)
    image, _ = sim.render(R, (s0.north_m, s0.east_m), s0.height_m, np.random.default_rng(7))
    shot = Shot(image, s0.north_m, s0.east_m, s0.yaw_rad, s0.roll_rad, s0.pitch_rad, s0.height_m)
    fix = RobustLocalizer(geo_map, camera).locate(CameraFrame(0.0, image),
                                                  _prior(shot, np.random.default_rng(8)))
    assert isinstance(fix, VisionFix), fix
    assert math.hypot(*_error(fix, shot)[:2]) < 2.0 and _nees(fix, shot) < CHI2_3_3SIGMA
    from fusion.config import VisionConfig

    sift = RobustLocalizer(geo_map, world["camera"], VisionConfig(detector="sift", max_features=800))
    s1 = world["shots"][4]
    fix = sift.locate(CameraFrame(0.0, s1.image), _prior(s1, np.random.default_rng(9)))
    assert isinstance(fix, VisionFix), fix
    assert math.hypot(*_error(fix, s1)[:2]) < 2.0


# ------------------------------------------------------------------------------ correspondences
def test_correspondences_are_the_fix_inliers(world: dict) -> None:
    """Pixel <-> ground pairs of the inliers reproject within a few pixels at the TRUE pose."""
    from vision.footprint import image_from_ground_homography

    loc: RobustLocalizer = world["loc"]
    camera: CameraModel = world["camera"]
    s = world["shots"][2]
    corr = loc.correspondences(CameraFrame(0.0, s.image), _prior(s, np.random.default_rng(40)))
    assert isinstance(corr.result, VisionFix)
    assert corr.uv_px.shape == corr.ground_ne_m.shape and len(corr.uv_px) == corr.result.quality.inliers
    H = image_from_ground_homography(camera, nav_R_body_from_euler(s.roll_rad, s.pitch_rad, s.yaw_rad),
                                     (s.north_m, s.east_m), s.height_m)
    p = np.c_[corr.ground_ne_m, np.ones(len(corr.ground_ne_m))] @ H.T
    err = np.hypot(*(p[:, :2] / p[:, 2:3] - corr.uv_px).T)  # default camera: no distortion
    assert np.median(err) < 2.0 and np.mean(err < 6.0) > 0.9, np.percentile(err, [50, 90])
    bad = loc.correspondences(CameraFrame(0.0, np.zeros((480, 640), np.uint8)),
                              _prior(s, np.random.default_rng(41)))
    assert isinstance(bad.result, NoFix) and bad.uv_px.shape == (0, 2)


# ------------------------------------------------------------------------------ configuration
def test_constructor_knobs_live_in_the_config(world: dict) -> None:
    from fusion.config import FbnavConfig, VisionConfig, config_from_toml, config_to_toml
    from fusion.errors import InputError

    text = config_to_toml(FbnavConfig())
    for name in ("min_valid_overlap", "map_features_per_cell", "max_reloc_windows",
                 "reloc_features", "coarse_features", "refine_attitude", "feature_index"):
        assert f"\n{name} = " in text
    cfg = config_from_toml("[vision]\nmin_valid_overlap = 0.95\ncoarse_features = 150\n"
                           "feature_index = \"off\"\n")
    loc = RobustLocalizer(world["map"], world["camera"], cfg.vision)
    assert loc.min_valid_overlap == 0.95 and loc.coarse_features == 150 and loc.index is None
    s = world["shots"][0]  # footprint >= 80 % valid, below the 95 % asked for
    out = loc.locate(CameraFrame(0.0, s.image), _prior(s, np.random.default_rng(42)))
    overlap = out.quality.valid_overlap
    assert isinstance(out, NoFix) == (overlap < 0.95), (out, overlap)
    assert RobustLocalizer(world["map"], world["camera"], refine_attitude=False).refine_attitude is False
    with pytest.raises(InputError, match="unknown setting"):
        RobustLocalizer(world["map"], world["camera"], no_such_knob=1)
    with pytest.raises(InputError, match="max_raster_px"):
        RobustLocalizer(world["map"], world["camera"], VisionConfig(max_raster_px=5))


# ------------------------------------------------------------------------------ speed rewrites
# The fast paths must reproduce what they replace: the closed-form footprint outline against
# vision.footprint.footprint_polygon, the vectorised bucket preparation of match_gated against a
# plain per-bucket loop with the same candidate sets.


def test_footprint_outline_matches_footprint_polygon() -> None:
    from vision.footprint import footprint_polygon
    from vision.localize.view import footprint_outline

    cam = CameraModel.default()
    rng = np.random.default_rng(7)
    crossings = 0
    for _ in range(400):
        roll, pitch, yaw = rng.uniform(-0.9, 0.9), rng.uniform(-0.9, 0.9), rng.uniform(-3.1, 3.1)
        h = float(rng.uniform(5.0, 500.0))
        R = nav_R_body_from_euler(roll, pitch, yaw)
        ne = (float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50)))
        ref = footprint_polygon(cam, R, ne, h, 600.0, 8.0)
        got = footprint_outline(cam, R, ne, h, 600.0, 8.0)
        assert got.shape == ref.shape
        if len(ref):
            np.testing.assert_allclose(got, ref, atol=1e-6)
            # an outline with cut-circle points: some vertex at the cut radius from the nadir
            crossings += int(len(ref) != 64)
    assert crossings > 50  # the horizon-cut path was exercised, not only the all-valid one


def _match_gated_reference(q_ne, q_desc, radius, train, ratio, bucket_m):  # type: ignore[no-untyped-def]
    """The per-bucket loop match_gated replaced (same buckets, boxes and candidate order)."""
    key = np.floor(q_ne / bucket_m).astype(np.int64)
    out_q, out_t, out_d = [], [], []
    t_order = np.argsort(train.ne_m[:, 0], kind="stable")
    for k in np.unique(key, axis=0):
        qs = np.flatnonzero(np.all(key == k, axis=1))
        r = radius[qs].max()
        n_lo, n_hi = q_ne[qs, 0].min() - r, q_ne[qs, 0].max() + r
        e_lo, e_hi = q_ne[qs, 1].min() - r, q_ne[qs, 1].max() + r
        tn, te = train.ne_m[t_order, 0], train.ne_m[t_order, 1]
        sel = t_order[(tn >= n_lo) & (tn <= n_hi) & (te >= e_lo) & (te <= e_hi)]
        if len(sel) < 2:
            continue
        d, idx = cv2.batchDistance(q_desc[qs], train.descriptors[sel], cv2.CV_32S,
                                   normType=cv2.NORM_HAMMING, K=2)
        ok = d[:, 0] < ratio * d[:, 1]
        out_q += qs[ok].tolist()
        out_t += sel[idx[ok, 0]].tolist()
        out_d += d[ok, 0].tolist()
    order = np.argsort(out_q)
    return np.asarray(out_q)[order], np.asarray(out_t)[order], np.asarray(out_d, float)[order]


def test_match_gated_equals_the_per_bucket_loop() -> None:
    from vision.localize.features import GroundFeatures, match_gated

    rng = np.random.default_rng(11)
    base = rng.integers(0, 256, (600, 32), dtype=np.uint8)
    train = GroundFeatures(rng.uniform(-200, 200, (600, 2)), np.ones(600), base)
    # queries: noisy copies of some map features (a few bits flipped) near their positions
    pick = rng.choice(600, 250, replace=False)
    q_desc = base[pick].copy()
    flips = rng.integers(0, 256, (250, 32), dtype=np.uint8) & rng.integers(0, 256, (250, 32),
                                                                           dtype=np.uint8)
    q_desc ^= flips & np.uint8(0x11)
    q_ne = train.ne_m[pick] + rng.normal(0, 3.0, (250, 2))
    radius = rng.uniform(8.0, 40.0, 250)
    got = match_gated(q_ne, q_desc, radius, train, cv2.NORM_HAMMING, 0.8, 48.0)
    order = np.argsort(got.query)
    ref_q, ref_t, ref_d = _match_gated_reference(q_ne, q_desc, radius, train, 0.8, 48.0)
    assert len(ref_q) > 100  # most noisy copies find their original
    np.testing.assert_array_equal(got.query[order], ref_q)
    np.testing.assert_array_equal(got.train[order], ref_t)
    np.testing.assert_array_equal(got.distance[order], ref_d)
    assert np.mean(got.train == pick[got.query]) > 0.9  # and they are the right ones


def test_match_gated_kernel_breaks_ties_like_opencv_on_sorted_and_unsorted_maps() -> None:
    """The numba kernel (vision/localize/kernels.py) must pick the same (first) train feature as
    cv2.batchDistance when descriptors repeat, whether or not the map comes sorted by north (the
    order features_in_box returns)."""
    from vision.localize.features import GroundFeatures, match_gated

    rng = np.random.default_rng(5)
    few = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    desc = few[rng.integers(0, 40, 500)]  # every descriptor appears ~12 times: many exact ties
    ne = rng.uniform(-150, 150, (500, 2))
    q_pick = rng.choice(500, 200, replace=False)
    q_ne, q_desc = ne[q_pick] + rng.normal(0, 2.0, (200, 2)), desc[q_pick].copy()
    q_desc[:, 0] ^= np.uint8(1)  # one bit off: the best distance is 1, often tied
    radius = rng.uniform(5.0, 30.0, 200)
    by_north = np.argsort(ne[:, 0], kind="stable")
    for train in (GroundFeatures(ne, np.ones(500), desc),
                  GroundFeatures(ne[by_north], np.ones(500), desc[by_north])):
        got = match_gated(q_ne, q_desc, radius, train, cv2.NORM_HAMMING, 1.01, 48.0)
        ref_q, ref_t, ref_d = _match_gated_reference(q_ne, q_desc, radius, train, 1.01, 48.0)
        order = np.argsort(got.query)
        assert len(ref_q) > 20
        np.testing.assert_array_equal(got.query[order], ref_q)
        np.testing.assert_array_equal(got.train[order], ref_t)
        np.testing.assert_array_equal(got.distance[order], ref_d)
