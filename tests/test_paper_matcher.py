"""The paper's edge matcher (vision/localize/paper.py) and its edge features (edges.py).

Synthetic scene: a 800 m x 800 m map at 0.5 m/px with a few high-contrast rectangles, a disc and a
curved road on a smooth background, seen by the independent ray-casting camera simulator
(``vision.simcam``) at appearance ``same`` from 100 m above ground with the default camera.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy import ndimage

from fusion.config import VisionConfig
from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.localizer import Localizer, LocalizerPrior
from fusion.rotations import nav_R_body_from_euler
from fusion.types import CameraFrame, NoFix, NoFixReason, VisionFix
from vision.camera import CameraModel
from vision.localize.edges import (
    EdgeFeatureSet,
    canny_matlab,
    edge_features,
    euler_numbers_8,
)
from vision.localize.paper import (
    PaperLocalizer,
    PaperTolerances,
    camera_ne_from_rays,
    match_features,
)
from vision.maps.base import GeoMap, MapTile, map_from_array
from vision.simcam import CameraSource, SimulatedCamera

GSD_M = 0.5
SIZE_M = 800.0
H_AGL_M = 100.0
ROLL, PITCH, YAW = 0.02, 0.03, 0.6  # rad: the true (and AHRS) attitude of the test frames
LTP = LocalTangentPlane(60.0, 22.0, 10.0)


# --------------------------------------------------------------------------------------------------
# The synthetic scene
# --------------------------------------------------------------------------------------------------


def _corners_latlon(n_max: float, n_min: float, e_min: float, e_max: float) -> np.ndarray:
    n = np.array([n_max, n_max, n_min, n_min])
    e = np.array([e_min, e_max, e_max, e_min])
    lat, lon, _ = LTP.geodetic_from_ned(n, e)
    return np.stack([lat, lon], axis=-1)


def _shapes_image() -> np.ndarray:
    n = int(SIZE_M / GSD_M)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    bg = 110 + 12 * np.sin(xx / 180.0) * np.cos(yy / 230.0)
    img = np.ascontiguousarray(np.dstack([bg * 0.9, bg, bg * 0.8]).astype(np.uint8))

    def px(north: np.ndarray | float, east: np.ndarray | float) -> np.ndarray:
        return np.stack([np.asarray((east + SIZE_M / 2) / GSD_M - 0.5),
                         np.asarray((SIZE_M / 2 - north) / GSD_M - 0.5)], axis=-1)

    def rect(n0: float, e0: float, length: float, width: float, ang_deg: float,
             col: tuple[int, int, int]) -> None:
        c, s = math.cos(math.radians(ang_deg)), math.sin(math.radians(ang_deg))
        a = np.array([-1, 1, 1, -1]) * length / 2
        b = np.array([-1, -1, 1, 1]) * width / 2
        pts = px(n0 + a * c - b * s, e0 + a * s + b * c)
        cv2.fillPoly(img, [np.round(pts * 16).astype(np.int32)], col, cv2.LINE_AA, 4)

    # Footprint of the test pose (yaw 0.6 rad): ~40..250 m ahead, i.e. north-east of the origin.
    for n0, e0, ln, wd, ang, col in [
        (70, 50, 30, 18, 10, (230, 230, 230)), (95, 110, 16, 10, -20, (30, 30, 40)),
        (150, 40, 40, 22, 35, (220, 220, 210)), (100, 170, 24, 24, 0, (40, 40, 30)),
        (170, 130, 50, 14, 60, (235, 240, 235)), (45, 60, 12, 8, 45, (20, 25, 20)),
    ]:
        rect(n0, e0, ln, wd, ang, col)
    centre = np.round(px(130.0, 0.0) * 16).astype(int)
    cv2.circle(img, (int(centre[0]), int(centre[1])), int(14 / GSD_M * 16), (25, 30, 35), -1,
               cv2.LINE_AA, 4)
    east = np.linspace(-150.0, 350.0, 300)  # a road across the far part of the view
    road = px(235.0 - 0.68 * east + 12.0 * np.sin(east / 40.0), east)
    cv2.polylines(img, [np.round(road * 16).astype(np.int32)], False, (60, 60, 60),
                  int(7 / GSD_M), cv2.LINE_AA, 4)
    return img


@pytest.fixture(scope="module")
def scene() -> tuple[GeoMap, CameraModel, SimulatedCamera]:
    h = SIZE_M / 2
    geo_map = map_from_array(_shapes_image(), _corners_latlon(h, -h, -h, h), name="shapes",
                             ground_elevation_amsl_m=LTP.h0_m)
    cam = CameraModel.default()
    src = CameraSource.build(geo_map, "same", seed=0, area_ne=(-150.0, 350.0, -250.0, 250.0))
    return geo_map, cam, SimulatedCamera(cam, src, supersample=2)


@pytest.fixture(scope="module")
def true_frame(scene: tuple[GeoMap, CameraModel, SimulatedCamera]) -> CameraFrame:
    _, _, sim = scene
    R = nav_R_body_from_euler(ROLL, PITCH, YAW)
    img, _ = sim.render(R, (0.0, 0.0), H_AGL_M, np.random.default_rng(0))
    return CameraFrame(12.5, img, 7)


def _prior(north: float, east: float, **kw: float) -> LocalizerPrior:
    att = {"roll_rad": ROLL, "pitch_rad": PITCH, "yaw_rad": YAW, **kw}
    return LocalizerPrior(12.5, north, east, np.eye(2) * 25.0, height_agl_m=H_AGL_M, **att)


# --------------------------------------------------------------------------------------------------
# Canny with MATLAB threshold semantics
# --------------------------------------------------------------------------------------------------


def _two_steps(small_step: float) -> np.ndarray:
    """Vertical step of 100 grey levels at column 80, and a second one of ``small_step`` at 240."""
    img = np.full((120, 320), 50.0)
    img[:, 80:] = 150.0
    img[:, 240:] = 150.0 + small_step
    return img


def _edge_columns(edges: np.ndarray) -> set[int]:
    return {int(c) for c in np.unique(np.nonzero(edges)[1])}


def test_canny_detects_a_step_edge_at_its_position() -> None:
    cols = _edge_columns(canny_matlab(_two_steps(0.0), sigma=3.0))
    assert cols and cols <= {79, 80}


def test_canny_thresholds_are_fractions_of_the_max_gradient() -> None:
    # Same Gaussian, so gradient peaks scale with the step: 7 % of the max is below T2 = 0.1 and
    # never seeds an edge; 15 % is above it and does.
    assert _edge_columns(canny_matlab(_two_steps(7.0), 3.0, 0.05, 0.1)) <= {79, 80}
    assert _edge_columns(canny_matlab(_two_steps(15.0), 3.0, 0.05, 0.1)) & {239, 240}
    # The same 7 % step becomes an edge with T2 = 0.06 (thresholds are relative, not absolute).
    assert _edge_columns(canny_matlab(_two_steps(7.0), 3.0, 0.03, 0.06)) & {239, 240}


def test_canny_is_invariant_to_contrast_scaling() -> None:
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (96, 128)), (0, 0), 4.0)
    e1 = canny_matlab(img, 2.0)
    e2 = canny_matlab(img * 0.2 + 30.0, 2.0)
    assert e1.sum() > 50
    assert np.count_nonzero(e1 ^ e2) <= 0.01 * e1.sum()


def test_canny_mask_keeps_the_valid_border_from_becoming_an_edge() -> None:
    img = np.full((100, 160), 120.0)
    img[:, 100:] = 0.0  # black invalid area, as in a rendered reference view
    img[30:70, 30:60] = 200.0  # one real square
    valid = np.zeros(img.shape, bool)
    valid[:, :100] = True
    unmasked = canny_matlab(img, 3.0)
    masked = canny_matlab(img, 3.0, valid=valid)
    assert _edge_columns(unmasked) & {99, 100}
    assert not _edge_columns(masked) & set(range(85, 160))
    ys, xs = np.nonzero(masked)
    assert xs.min() >= 28 and xs.max() <= 61 and ys.min() >= 28 and ys.max() <= 71
    assert np.count_nonzero(masked) > 100


def test_canny_flat_image_and_bad_arguments() -> None:
    assert not canny_matlab(np.full((50, 60), 77, np.uint8), 3.0).any()
    with pytest.raises(InputError, match="sigma"):
        canny_matlab(np.zeros((50, 60)), 0.0)
    with pytest.raises(InputError, match="thresholds"):
        canny_matlab(np.zeros((50, 60)), 3.0, 0.2, 0.1)
    with pytest.raises(InputError, match="valid mask shape"):
        canny_matlab(np.zeros((50, 60)), 3.0, valid=np.ones((5, 6), bool))


# --------------------------------------------------------------------------------------------------
# Edge features
# --------------------------------------------------------------------------------------------------


def _square_and_line() -> np.ndarray:
    e = np.zeros((100, 100), bool)
    e[20, 20:61] = e[60, 20:61] = True
    e[20:61, 20] = e[20:61, 60] = True  # closed square outline, 160 px
    e[80, 10:90] = True  # open line, 80 px
    return e


def test_edge_features_length_centroid_and_euler_number() -> None:
    f = edge_features(_square_and_line())
    assert len(f) == 2
    square, line = (0, 1) if f.centroid_uv[0, 1] < f.centroid_uv[1, 1] else (1, 0)
    assert f.length_px[line] == 80 and f.length_px[square] == 160
    np.testing.assert_allclose(f.centroid_uv[line], [49.5, 80.0])
    np.testing.assert_allclose(f.centroid_uv[square], [40.0, 40.0])
    assert f.euler_number[line] == 1  # open edge: encloses nothing
    assert f.euler_number[square] == 0  # closed loop: encloses one region
    assert not f.touches_boundary.any()


def test_euler_number_of_a_figure_eight_and_a_broken_loop() -> None:
    e = np.zeros((60, 80), np.uint8)
    cv2.circle(e, (30, 30), 8, 1)
    cv2.circle(e, (46, 30), 8, 1)
    assert edge_features(e.astype(bool)).euler_number.tolist() == [-1]
    broken = _square_and_line()
    broken[20, 40] = False  # one missing pixel opens the square
    assert sorted(edge_features(broken).euler_number.tolist()) == [1, 1]


def test_euler_numbers_agree_with_hole_counting() -> None:
    rng = np.random.default_rng(11)
    four = [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    for _ in range(3):
        blobs = rng.random((60, 80)) < 0.4
        n, labels = cv2.connectedComponents(blobs.view(np.uint8), connectivity=8)
        got = euler_numbers_8(labels, n - 1)
        for k in range(1, n):
            comp = np.pad(labels == k, 1)
            _, n_bg = ndimage.label(~comp, structure=four)
            assert got[k - 1] == 1 - (n_bg - 1)
        assert got.min() < 0  # the random blobs do contain holes


def test_edge_features_boundary_flag_and_min_length() -> None:
    e = _square_and_line()
    e[0, 5:40] = True  # on the outer image row
    e[1, 45:60] = True  # on the second row: still cut by the image edge
    e[40, 70:75] = True  # short: 5 px
    valid = np.ones(e.shape, bool)
    valid[:, 92:] = False
    e[10, 83:92] = True  # ends next to the masked area
    f = edge_features(e, min_length_px=8, valid=valid)
    assert sorted(f.length_px.tolist()) == [9, 15, 35, 80, 160]
    touching = sorted(f.length_px[f.touches_boundary].tolist())
    assert touching == [9, 15, 35]
    assert f.labels.max() == 5 and np.count_nonzero(f.labels) == 9 + 15 + 35 + 80 + 160


# --------------------------------------------------------------------------------------------------
# Matching and the position equation
# --------------------------------------------------------------------------------------------------


def _features(lengths: list[int], uv: list[tuple[float, float]], euler: list[int]) -> EdgeFeatureSet:
    n = len(lengths)
    return EdgeFeatureSet(np.array(lengths), np.array(uv, float), np.array(euler),
                          np.zeros((n, 4), int), np.zeros(n, bool), np.zeros((4, 4), np.int32))


def test_match_features_uses_euler_length_and_window_one_to_one() -> None:
    ref = _features([100, 100, 50, 60], [(100, 100), (300, 100), (200, 200), (400, 300)],
                    [1, 0, 1, 1])
    cam = _features([105, 100, 90, 58, 59], [(110, 100), (305, 100), (205, 205), (420, 300),
                                             (410, 300)], [1, 1, 1, 1, 1])
    m = match_features(ref, cam, centroid_tol_px=30.0, max_rel_length_diff=0.3)
    pairs = dict(zip(m.ref_index.tolist(), m.cam_index.tolist(), strict=True))
    assert pairs[0] == 0  # similar length, close
    assert 1 not in pairs  # Euler number 0 has no partner (the cam feature at 305 is open)
    assert 2 not in pairs  # 50 vs 90 px: length differs by 44 %
    assert pairs[3] == 4  # the closer of two candidates
    assert np.all(np.diff(m.score) >= 0)
    m2 = match_features(ref, cam, centroid_tol_px=5.0, max_rel_length_diff=0.3)
    assert len(m2) == 0  # outside a 5 px window nothing matches


def test_camera_position_from_ground_point_and_ray_is_exact() -> None:
    cam = CameraModel.default()
    R = nav_R_body_from_euler(0.1, -0.05, 2.0)
    true_ne = np.array([12.0, -7.0])
    uv = np.array([[100.0, 400.0], [500.0, 300.0]])
    rays = cam.nav_rays_from_pixel(uv, R)
    ground = true_ne + rays[:, :2] * (80.0 / rays[:, 2:3])
    np.testing.assert_allclose(camera_ne_from_rays(ground, rays, 80.0), [true_ne, true_ne],
                               atol=1e-9)


def test_centroid_window_follows_the_paper_premise() -> None:
    cam = CameraModel.default()
    loc = PaperLocalizer(map_from_array(np.zeros((8, 8, 3), np.uint8),
                                        _corners_latlon(10, -10, -10, 10)), cam)
    R = nav_R_body_from_euler(0.0, 0.0, 0.0)
    # Nearest ground: the bottom image row, 45 + 23.4 deg below the horizon.
    rho_min = H_AGL_M / math.sin(math.radians(45.0) + math.atan(239.5 / cam.fy))
    expected = cam.fx * (5.0 / rho_min + math.tan(math.radians(2.0)))
    assert loc.centroid_tolerance_px(R, H_AGL_M) == pytest.approx(expected, rel=0.02)
    assert loc.centroid_tolerance_px(R, 2 * H_AGL_M) < loc.centroid_tolerance_px(R, H_AGL_M)


# --------------------------------------------------------------------------------------------------
# The localiser on the synthetic scene
# --------------------------------------------------------------------------------------------------


def test_paper_localizer_is_a_localizer(scene: tuple[GeoMap, CameraModel, SimulatedCamera]) -> None:
    geo_map, cam, _ = scene
    loc = PaperLocalizer(geo_map, cam, VisionConfig())
    assert isinstance(loc, Localizer) and loc.name == "paper"


@pytest.mark.parametrize("offset_ne", [(3.0, -4.0), (-5.0, 2.0), (0.0, 6.0)])
def test_recovers_position_from_an_offset_prior(
    scene: tuple[GeoMap, CameraModel, SimulatedCamera], true_frame: CameraFrame,
    offset_ne: tuple[float, float],
) -> None:
    geo_map, cam, _ = scene
    fix = PaperLocalizer(geo_map, cam).locate(true_frame, _prior(*offset_ne))
    assert isinstance(fix, VisionFix), fix
    err = math.hypot(fix.north_m, fix.east_m)
    assert err < 1.0  # measured ~0.1 m at appearance "same" with the exact attitude
    assert err < 0.3 * math.hypot(*offset_ne)  # not pulled to the prior
    assert fix.t_s == true_frame.t_s and fix.yaw_rad is None
    assert fix.covariance.shape == (2, 2)
    assert 1 <= fix.quality.inliers <= 3 and fix.quality.matches >= fix.quality.inliers
    assert fix.quality.matcher == "paper" and fix.quality.time_ms > 0
    assert fix.quality.reprojection_rms_px < 3.0


def test_covariance_carries_the_attitude_uncertainty(
    scene: tuple[GeoMap, CameraModel, SimulatedCamera], true_frame: CameraFrame,
) -> None:
    geo_map, cam, _ = scene
    loc = PaperLocalizer(geo_map, cam)
    tight = loc.locate(true_frame, _prior(3.0, -4.0, sigma_yaw_rad=1e-4, sigma_roll_rad=1e-4,
                                          sigma_pitch_rad=1e-4))
    loose = loc.locate(true_frame, _prior(3.0, -4.0, sigma_yaw_rad=math.radians(3.0)))
    assert isinstance(tight, VisionFix) and isinstance(loose, VisionFix)
    assert tight.eph_m >= PaperTolerances().floor_sigma_m
    # 3 deg of yaw at the features' ~150 m ground range moves the fix by ~8 m.
    assert loose.eph_m > tight.eph_m + 4.0


def test_yaw_error_moves_the_fix_by_the_expected_amount(
    scene: tuple[GeoMap, CameraModel, SimulatedCamera], true_frame: CameraFrame,
) -> None:
    """The AHRS attitude is taken as exact (as the paper does): its error passes into the fix."""
    geo_map, cam, _ = scene
    fix = PaperLocalizer(geo_map, cam).locate(true_frame, _prior(2.0, 2.0, yaw_rad=YAW + 0.01))
    assert isinstance(fix, VisionFix)
    err = math.hypot(fix.north_m, fix.east_m)
    assert 0.5 < err < 3.0  # 0.01 rad x 50..250 m of ground range
    d = np.array([fix.north_m, fix.east_m])
    assert float(d @ np.linalg.solve(fix.covariance, d)) < 13.8  # inside the 99.9 % ellipse


# --------------------------------------------------------------------------------------------------
# No-fix answers
# --------------------------------------------------------------------------------------------------


def test_featureless_and_unreadable_frames_give_no_fix(
    scene: tuple[GeoMap, CameraModel, SimulatedCamera],
) -> None:
    geo_map, cam, _ = scene
    loc = PaperLocalizer(geo_map, cam)
    prior = _prior(0.0, 0.0)
    for image in (np.full((480, 640, 3), 128, np.uint8), np.zeros((480, 640), np.uint8)):
        r = loc.locate(CameraFrame(1.0, image), prior)
        assert isinstance(r, NoFix) and r.reason is NoFixReason.FEATURELESS, r
        assert r.t_s == 1.0
    r = loc.locate(CameraFrame(1.0, np.zeros((240, 320, 3), np.uint8)), prior)
    assert isinstance(r, NoFix) and r.reason is NoFixReason.UNREADABLE_FRAME
    assert "320x240" in r.detail


def test_no_fix_above_horizon_off_map_and_far_prior(
    scene: tuple[GeoMap, CameraModel, SimulatedCamera], true_frame: CameraFrame,
) -> None:
    geo_map, cam, _ = scene
    loc = PaperLocalizer(geo_map, cam)
    r = loc.locate(true_frame, _prior(0.0, 0.0, pitch_rad=math.radians(60.0)))
    assert isinstance(r, NoFix) and r.reason is NoFixReason.ABOVE_HORIZON
    r = loc.locate(true_frame, _prior(5000.0, 0.0))
    assert isinstance(r, NoFix) and r.reason is NoFixReason.OFF_MAP
    # A prior 60 m off is far outside the matching window: the paper's matcher cannot recover;
    # it either finds nothing or a wrong fix, never a fix near the truth by chance of the prior.
    r = loc.locate(true_frame, _prior(-60.0, 0.0))
    assert isinstance(r, NoFix) or math.hypot(r.north_m, r.east_m) > 5.0


def test_map_gap_gives_map_gap() -> None:
    img = np.full((200, 200, 3), 120, np.uint8)
    valid = MapTile("valid", _corners_latlon(-900.0, -1000.0, -50.0, 50.0), 200, 200, img)
    gap = MapTile("gap", _corners_latlon(400.0, -400.0, -400.0, 400.0), 100, 100, None)
    gappy = GeoMap("gappy", [valid, gap], LTP.h0_m, origin_latlon=(LTP.lat0_deg, LTP.lon0_deg))
    loc = PaperLocalizer(gappy, CameraModel.default())
    r = loc.locate(CameraFrame(0.0, np.full((480, 640, 3), 90, np.uint8)), _prior(0.0, 0.0))
    assert isinstance(r, NoFix) and r.reason is NoFixReason.MAP_GAP, r


def test_bad_prior_and_tolerances_raise() -> None:
    with pytest.raises(InputError, match="max_rel_length_diff"):
        PaperTolerances(max_rel_length_diff=1.5)
    with pytest.raises(InputError, match="step_m"):
        PaperTolerances(step_m=0.0)
