"""TerrainLocalizer (DEM-flattened matching + terrain solve), SlopeMonitor, their config wiring.

Frames are rendered by the simulated camera over a 15 % slope (and over flat ground for the
reference error level) on a small procedural map; priors are drawn around the truth with the
LocalizerPrior's default sigmas (seeded).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import pytest

from fusion.config import FbnavConfig, override
from fusion.errors import InputError
from fusion.localizer import Localizer, LocalizerPrior
from fusion.rotations import nav_R_body_from_euler
from fusion.types import CameraFrame, NoFix, NoFixReason, VisionFix
from logs.cli import build_parser
from logs.replay_localize import make_localizer
from vision.camera import CameraModel
from vision.localize.consistency import ConsistentLocalizer
from vision.localize.robust import RobustLocalizer
from vision.localize.terrain_localizer import SlopeMonitor, TerrainLocalizer
from vision.maps.procedural import procedural_map
from vision.simcam import CameraSource, SimulatedCamera
from vision.slope_check import TerrainSlopeWarning
from vision.terrain import load_terrain

SLOPE = "builtin:slope?grade=0.15&azimuth_deg=30"
CHI2_2_999 = 13.82  # 99.9 % quantile of chi-square(2): a fix within ~3.7 sigma of the truth
ATT, YAW, HGT = math.radians(0.5), math.radians(2.0), 1.0


@dataclass(frozen=True)
class Shot:
    slope_image: np.ndarray
    flat_image: np.ndarray
    north_m: float
    east_m: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    height_m: float


@pytest.fixture(scope="module")
def world() -> dict[str, object]:
    geo_map = procedural_map(seed=3, size_m=(900.0, 900.0), gsd_m=0.5)
    terrain = load_terrain(SLOPE, geo_map)
    camera = CameraModel.default()
    source = CameraSource.build(geo_map, "perturbed", seed=5)
    sim_slope = SimulatedCamera(camera, source, supersample=1, terrain=terrain)
    sim_flat = SimulatedCamera(camera, source, supersample=1)
    rng = np.random.default_rng(7)
    shots = []
    for k in range(6):
        yaw = math.radians(60.0 * k + rng.uniform(-20, 20))  # all around the slope direction
        n, e = rng.uniform(-60.0, 60.0, 2) - 150.0 * np.array([math.cos(yaw), math.sin(yaw)])
        roll, pitch, h = rng.normal(0, 0.05), rng.normal(0, 0.03), 100.0
        R = nav_R_body_from_euler(roll, pitch, yaw)
        img_s, _ = sim_slope.render(R, (n, e), h, rng)
        img_f, _ = sim_flat.render(R, (n, e), h, rng)
        shots.append(Shot(img_s, img_f, float(n), float(e), roll, pitch, yaw, h))
    return {"map": geo_map, "terrain": terrain, "camera": camera, "shots": shots,
            "loc": RobustLocalizer(geo_map, camera)}


def _prior(s: Shot, rng: np.random.Generator) -> LocalizerPrior:
    d = rng.normal(0.0, 5.0, 2)
    return LocalizerPrior(0.0, s.north_m + d[0], s.east_m + d[1], np.eye(2) * 25.0,
                          s.roll_rad + rng.normal(0, ATT), s.pitch_rad + rng.normal(0, ATT),
                          s.yaw_rad + rng.normal(0, YAW), s.height_m + rng.normal(0, HGT))


def _err(fix: VisionFix, s: Shot) -> tuple[float, float]:
    """Horizontal error (m) and its NEES under the fix's own 2x2 covariance."""
    d = np.array([fix.north_m - s.north_m, fix.east_m - s.east_m])
    return float(np.hypot(*d)), float(d @ np.linalg.solve(fix.covariance[:2, :2], d))


def test_terrain_localizer_removes_the_slope_bias(world) -> None:
    shots, loc, cam = world["shots"], world["loc"], world["camera"]
    tl = TerrainLocalizer(loc, world["terrain"], cam)
    assert isinstance(tl, Localizer)
    rng = np.random.default_rng(11)
    flat_err, terr, robust = [], [], []
    for s in shots:
        prior = _prior(s, rng)
        f = loc.locate(CameraFrame(0.0, s.flat_image), prior)  # flat world, flat model
        t = tl.locate(CameraFrame(0.0, s.slope_image), prior)  # slope world, DEM
        r = loc.locate(CameraFrame(0.0, s.slope_image), prior)  # slope world, flat model
        assert isinstance(f, VisionFix) and isinstance(t, VisionFix), (f, t)
        assert t.quality.matcher == "robust+dem" and t.yaw_rad is not None
        assert np.all(np.linalg.eigvalsh(t.covariance) > 0)
        flat_err.append(_err(f, s))
        terr.append(_err(t, s))
        if isinstance(r, VisionFix):
            robust.append(_err(r, s))
    # with the DEM every fix is within its own 99.9 % ellipse (~3.7 sigma), as on flat ground,
    # and the error level is the flat-terrain one (mean within 2x + 0.3 m of it)
    assert max(n for _, n in terr) < CHI2_2_999, terr
    assert max(n for _, n in flat_err) < CHI2_2_999, flat_err
    mean_t, mean_f = np.mean([e for e, _ in terr]), np.mean([e for e, _ in flat_err])
    assert mean_t < 2.0 * mean_f + 0.3, (mean_t, mean_f)
    # the flat model over the slope is biased by metres, far outside its own ellipse
    assert len(robust) >= 3
    assert np.median([e for e, _ in robust]) > max(3.0, 5.0 * mean_t), robust
    assert np.median([n for _, n in robust]) > 10 * CHI2_2_999, robust


def test_terrain_fixes_get_the_correlated_feature_correction(world) -> None:
    """Over a DEM the correction reads the terrain solve's registration: same position, a
    covariance never smaller than the solve's and larger where the inliers cluster; the residual
    scale then multiplies it by the terrain solve's own reprojection RMS factor."""
    import dataclasses

    from vision.localize.consistency import DEFAULT_MODEL

    shots, loc, cam = world["shots"], world["loc"], world["camera"]
    tl = TerrainLocalizer(loc, world["terrain"], cam)
    no_rms = dataclasses.replace(DEFAULT_MODEL, rms_reference_px=0.0)
    corrected = ConsistentLocalizer(tl, no_rms, source=tl)
    full = ConsistentLocalizer(tl, DEFAULT_MODEL, source=tl)
    grew = 0
    for k, s in enumerate(shots[:4]):
        prior = _prior(s, np.random.default_rng(100 + k))
        raw = tl.locate(CameraFrame(0.0, s.slope_image), prior)
        got = corrected.locate(CameraFrame(0.0, s.slope_image), prior)
        assert isinstance(raw, VisionFix) and isinstance(got, VisionFix)
        assert tl.last is not None and tl.last.solution.north_m == pytest.approx(raw.north_m)
        assert (got.north_m, got.east_m, got.yaw_rad) == (raw.north_m, raw.east_m, raw.yaw_rad)
        assert np.linalg.eigvalsh(got.covariance - raw.covariance).min() > -1e-12
        grew += int(np.trace(got.covariance[:2, :2]) > 1.01 * np.trace(raw.covariance[:2, :2]))
        scaled = full.locate(CameraFrame(0.0, s.slope_image), prior)
        assert isinstance(scaled, VisionFix)
        factor = DEFAULT_MODEL.residual_scale(float(tl.last.solution.rms_px),
                                              scaled.quality.residual_correlation,
                                              int(np.count_nonzero(tl.last.inliers)))
        assert scaled.covariance == pytest.approx(factor * got.covariance, rel=1e-9)
    assert grew >= 1


def test_a_retry_keeps_its_covariance_scale_over_terrain(world) -> None:
    # a 0.3 Lowe ratio leaves the first attempt too few matches, so frames register in the
    # retry (ratio 0.9); its covariance carries retry_covariance_scale through the terrain
    # solve and the correlated-feature correction, exactly
    import dataclasses

    from fusion.config import VisionConfig
    from vision.localize.consistency import DEFAULT_MODEL

    strict = dataclasses.replace(VisionConfig(), ratio_test=0.3)
    retried = 0
    for k, s in enumerate(world["shots"][:4]):
        prior = _prior(s, np.random.default_rng(200 + k))
        got = {}
        for scale in (2.0, 1.0):
            inner = RobustLocalizer(world["map"], world["camera"],
                                    dataclasses.replace(strict, retry_covariance_scale=scale))
            tl = TerrainLocalizer(inner, world["terrain"], world["camera"])
            raw = tl.locate(CameraFrame(0.0, s.slope_image), prior)
            corrected = ConsistentLocalizer(tl, DEFAULT_MODEL, source=tl).locate(
                CameraFrame(0.0, s.slope_image), prior)
            got[scale] = (raw, corrected, inner.last)
        (raw2, cor2, reg2), (raw1, cor1, _) = got[2.0], got[1.0]
        if not (isinstance(raw2, VisionFix) and reg2 is not None and reg2.attempt != "first"):
            continue
        retried += 1
        assert isinstance(raw1, VisionFix) and isinstance(cor1, VisionFix)
        assert isinstance(cor2, VisionFix)
        assert (raw2.north_m, raw2.east_m) == (raw1.north_m, raw1.east_m)
        np.testing.assert_allclose(raw2.covariance, 2.0 * raw1.covariance, rtol=1e-12)
        np.testing.assert_allclose(cor2.covariance, 2.0 * cor1.covariance, rtol=1e-12)
    assert retried >= 2, retried


def test_terrain_localizer_no_fix_paths_and_flat_terrain(world) -> None:
    shots, loc, cam = world["shots"], world["loc"], world["camera"]
    tl = TerrainLocalizer(loc, world["terrain"], cam)
    prior = _prior(shots[0], np.random.default_rng(3))
    bad = tl.locate(CameraFrame(2.5, np.zeros((10, 10, 3), np.uint8)), prior)
    assert isinstance(bad, NoFix) and bad.reason == NoFixReason.UNREADABLE_FRAME
    assert bad.t_s == 2.5
    low = tl.locate(CameraFrame(0.0, shots[0].slope_image),
                    LocalizerPrior(0.0, 0.0, 0.0, np.eye(2), 0.0, 0.0, 0.0, -30.0))
    assert isinstance(low, NoFix) and low.reason == NoFixReason.DEGENERATE_GEOMETRY
    flat = TerrainLocalizer(loc, load_terrain(None, world["map"]), cam)
    a = flat.locate(CameraFrame(0.0, shots[0].flat_image), prior)
    b = loc.locate(CameraFrame(0.0, shots[0].flat_image), prior)
    assert isinstance(a, VisionFix) and isinstance(b, VisionFix)
    assert (a.north_m, a.east_m, a.yaw_rad) == (b.north_m, b.east_m, b.yaw_rad)
    with pytest.raises(InputError, match="camera differs"):
        TerrainLocalizer(loc, world["terrain"], CameraModel.from_hfov(320, 240, 60.0, tilt_down_deg=45.0))


def test_slope_monitor_warns_on_slope_only(world) -> None:
    shots, loc = world["shots"], world["loc"]
    rng = np.random.default_rng(5)
    flat_mon = SlopeMonitor(loc, window=6, min_fixes=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error", TerrainSlopeWarning)
        for s in shots:
            flat_mon.locate(CameraFrame(0.0, s.flat_image), _prior(s, rng))
    assert len(flat_mon.checks) >= 5 and not flat_mon.warned
    assert not any(c.warn for c in flat_mon.checks)
    mon = SlopeMonitor(loc, window=6, min_fixes=3)
    with pytest.warns(TerrainSlopeWarning, match=r"imply a \d+% slope rising towards \d+ deg") as rec:
        for s in shots:
            out = mon.locate(CameraFrame(0.0, s.slope_image), _prior(s, rng))
            assert isinstance(out, VisionFix | NoFix)
    assert len(rec) == 1 and mon.warned  # one-time
    warned = [c for c in mon.checks if c.warn]
    s_n, s_e = np.mean([c.grade_ne for c in warned], axis=0)
    azimuth = math.degrees(math.atan2(s_e, s_n))
    assert abs(azimuth - 30.0) < 25.0 and 0.07 < math.hypot(s_n, s_e) < 0.2, (azimuth, s_n, s_e)


def test_make_localizer_picks_the_class(world) -> None:
    geo_map, cam = world["map"], world["camera"]
    base = FbnavConfig()
    assert base.vision.dem == "" and base.vision.slope_check is False
    default = make_localizer(base, geo_map, cam)
    assert isinstance(default, ConsistentLocalizer) and type(default.inner) is RobustLocalizer
    raw = override(base, "vision.consistency", False)
    assert type(make_localizer(raw, geo_map, cam)) is RobustLocalizer
    dem = make_localizer(override(raw, "vision.dem", SLOPE), geo_map, cam)
    assert isinstance(dem, TerrainLocalizer) and dem.terrain.max_grade == pytest.approx(0.15)
    dem_c = make_localizer(override(base, "vision.dem", SLOPE), geo_map, cam)
    assert isinstance(dem_c, ConsistentLocalizer) and isinstance(dem_c.inner, TerrainLocalizer)
    assert dem_c.source is dem_c.inner  # the terrain solve's registration, not the flat one
    flat = make_localizer(override(raw, "vision.dem", "builtin:flat"), geo_map, cam)
    assert type(flat) is RobustLocalizer
    mon = make_localizer(override(raw, "vision.slope_check", True), geo_map, cam)
    assert isinstance(mon, SlopeMonitor)
    mon_c = make_localizer(override(base, "vision.slope_check", True), geo_map, cam)
    assert isinstance(mon_c, ConsistentLocalizer) and isinstance(mon_c.inner, SlopeMonitor)
    assert mon_c.source is mon_c.inner.inner  # the registration is read from the robust matcher
    both = override(override(raw, "vision.slope_check", True), "vision.dem", SLOPE)
    assert isinstance(make_localizer(both, geo_map, cam), TerrainLocalizer)
    with pytest.raises(InputError, match="need vision.matcher = robust"):
        make_localizer(override(override(base, "vision.matcher", "paper"), "vision.dem", SLOPE),
                       geo_map, cam)


def test_dem_flags_parse() -> None:
    parser = build_parser()
    a = parser.parse_args(["replay", "DIR", "--out", "r.mcap", "--dem", SLOPE])
    assert a.dem == SLOPE
    from logs.commands.replay import _OVERRIDES

    assert ("dem", "vision.dem") in _OVERRIDES
    a = parser.parse_args(["locate", "--map", "m", "--image", "i.png", "--camera", "c.toml",
                           "--attitude", "0,0,0", "--agl", "100", "--prior", "1,2", "--dem", SLOPE])
    assert a.dem == SLOPE
    from logs.commands.simulate import spec_from_args

    a = parser.parse_args(["simulate", "--pattern", "racetrack", "--out", "o", "--dem", SLOPE])
    assert spec_from_args(a).dem == SLOPE
    a = parser.parse_args(["simulate", "--pattern", "racetrack", "--out", "o"])
    assert spec_from_args(a).dem is None
