"""Footprint, homographies and reference-view rendering against analytic projection."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.rotations import nav_R_body_from_euler
from vision.camera import CameraModel, intersect_ground, pixel_from_ground
from vision.footprint import (
    footprint_bbox,
    footprint_polygon,
    footprint_valid_fraction,
    ground_from_image_homography,
    image_from_ground_homography,
)
from vision.maps.base import Coverage, GeoMap, MapTile, apply_homography, map_from_array
from vision.render import render_ground_view, render_reference_view

LTP = LocalTangentPlane(60.40, 22.46)
MAP_GSD = 0.25  # m/px of the synthetic maps
DOT_SIGMA_M = 0.8  # Gaussian dot radius on the ground
BACKGROUND = 20

PLAIN = CameraModel.default()
DISTORTED = CameraModel.from_hfov(640, 480, 60.0, k1=-0.25, k2=0.06, p1=0.001, p2=-0.001)
NADIR = CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=90.0)


def _euler(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    return nav_R_body_from_euler(*np.radians([roll_deg, pitch_deg, yaw_deg]))


def _corners(n0: float, n1: float, e0: float, e1: float) -> list[tuple[float, float]]:
    """TL, TR, BR, BL lat/lon of a north-up box given in LTP metres."""
    out = []
    for n, e in [(n1, e0), (n1, e1), (n0, e1), (n0, e0)]:
        lat, lon, _ = LTP.geodetic_from_ned(n, e)
        out.append((float(lat), float(lon)))
    return out


def _pose_rays_grid(cam: CameraModel, step: int) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(0, cam.width, step), np.arange(0, cam.height, step))
    return np.stack([uu, vv], axis=-1).reshape(-1, 2).astype(float)


@pytest.fixture(scope="module")
def dot_map() -> tuple[GeoMap, np.ndarray]:
    """A 500 m x 500 m map: dark ground with bright Gaussian dots at known lat/lon (~20 m apart)."""
    size = 2000
    half = size * MAP_GSD / 2
    corners = _corners(-half, half, -half, half)
    probe = map_from_array(np.zeros((8, 8, 3), np.uint8), corners)  # same frame, for lat/lon -> NE
    rng = np.random.default_rng(1)
    gn, ge = np.meshgrid(np.arange(-230.0, 231.0, 20.0), np.arange(-230.0, 231.0, 20.0))
    ne_guess = np.stack([gn.ravel(), ge.ravel()], -1) + rng.uniform(-3.0, 3.0, (gn.size, 2))
    latlon = probe.latlon_from_ne(ne_guess)  # the dots are defined by their lat/lon
    ne = probe.ne_from_latlon(latlon[:, 0], latlon[:, 1])
    img = np.full((size, size), float(BACKGROUND))
    tile_from_ne = map_from_array(np.zeros((size, size, 3), np.uint8), corners).tiles[0]
    tile_from_ne = tile_from_ne.pixel_from_ne
    s = DOT_SIGMA_M / MAP_GSD
    r = int(5 * s) + 1
    for u, v in apply_homography(tile_from_ne, ne):
        i0, j0 = int(u), int(v)
        jj, ii = np.mgrid[j0 - r:j0 + r + 1, i0 - r:i0 + r + 1]
        img[j0 - r:j0 + r + 1, i0 - r:i0 + r + 1] += 220.0 * np.exp(
            -((ii - u) ** 2 + (jj - v) ** 2) / (2 * s * s))
    grey = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return map_from_array(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), corners), ne


@pytest.fixture(scope="module")
def texture_map() -> GeoMap:
    """A 400 m x 400 m smooth random texture (blurred noise), valid everywhere."""
    rng = np.random.default_rng(7)
    img = cv2.GaussianBlur((rng.random((1600, 1600, 3)) * 255).astype(np.uint8), (0, 0), 3.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    return map_from_array(img, _corners(-200.0, 200.0, -200.0, 200.0))


def _dot_centroid_errors(view, cam, R, pos, h, dots_ne) -> np.ndarray:
    """Rendered dot centroid minus ``pixel_from_ground`` of each well-sampled dot (pixels).

    A dot counts when its image is a well-sampled blob: sigma between 1.2 and 4 px along both
    axes (from the ground->pixel Jacobian), its 29x29 px window inside the image and all valid.
    """
    pred, ok = pixel_from_ground(cam, R, pos, h, dots_ne)
    d = 0.01
    jac_n = (pixel_from_ground(cam, R, pos, h, dots_ne + [d, 0.0])[0] - pred) / d
    jac_e = (pixel_from_ground(cam, R, pos, h, dots_ne + [0.0, d])[0] - pred) / d
    grey = view.image[..., 1].astype(float)
    r = 14
    errors = []
    for k in np.flatnonzero(ok):
        J = np.stack([jac_n[k], jac_e[k]], axis=-1)
        sig = np.sqrt(np.linalg.eigvalsh(DOT_SIGMA_M**2 * J @ J.T))
        if sig[0] < 1.2 or sig[1] > 4.0:
            continue
        i0, j0 = int(round(pred[k, 0])), int(round(pred[k, 1]))
        if i0 - r < 0 or j0 - r < 0 or i0 + r >= cam.width or j0 + r >= cam.height:
            continue
        win = (slice(j0 - r, j0 + r + 1), slice(i0 - r, i0 + r + 1))
        if not view.valid[win].all():
            continue
        w = np.clip(grey[win] - BACKGROUND, 0.0, None)
        assert w.sum() > 500.0, f"dot {k} missing in the render near pixel {pred[k]}"
        jj, ii = np.mgrid[win]
        centroid = np.array([(w * ii).sum(), (w * jj).sum()]) / w.sum()
        errors.append(centroid - pred[k])
    return np.asarray(errors)


# --------------------------------------------------------------------------------------------------
# Homographies
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("euler", "cam"), [
    ((0, 0, 0), PLAIN), ((25, -5, 140), PLAIN), ((-50, 8, -60), PLAIN), ((3, 2, 10), NADIR),
])
def test_homographies_match_projection_and_round_trip(euler, cam) -> None:
    R = _euler(*euler)
    pos, h = (12.0, -30.0), 90.0
    H = image_from_ground_homography(cam, R, pos, h)
    G = ground_from_image_homography(cam, R, pos, h)
    rng = np.random.default_rng(5)
    ground = np.asarray(pos) + rng.uniform(-300.0, 300.0, (400, 2))
    px, in_image = pixel_from_ground(cam, R, pos, h, ground)
    in_front = (H @ np.c_[ground, np.ones(len(ground))].T)[2] > 0
    assert in_image.any() and not (in_image & ~in_front).any()
    np.testing.assert_allclose(apply_homography(H, ground)[in_front], px[in_front], atol=1e-8)
    np.testing.assert_allclose(apply_homography(G, apply_homography(H, ground)), ground, atol=1e-8)
    # Depth scale: the third coordinate is the depth along the optical axis.
    p_cam = np.c_[ground - pos, np.full(len(ground), h)] @ (R @ cam.body_R_cam)
    np.testing.assert_allclose((H @ np.c_[ground, np.ones(len(ground))].T)[2], p_cam[:, 2],
                               atol=1e-9)
    # Inverse: w > 0 exactly for pixels whose ray points down.
    uv = _pose_rays_grid(cam, 20)
    w = (G @ np.c_[uv, np.ones(len(uv))].T)[2]
    down = cam.nav_rays_from_pixel(uv, R)[:, 2]
    assert ((w > 0) == (down > 0)).all()


# --------------------------------------------------------------------------------------------------
# Footprint
# --------------------------------------------------------------------------------------------------


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _distance_to_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("pkj,kj->pk", points[:, None, :] - a, ab) / (ab**2).sum(1), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None, :] - closest, axis=-1).min(axis=1)


FOOTPRINT_CASES = {
    # name: camera, (roll, pitch, yaw) deg, height, max slant range, min depression
    "level_whole_image": (PLAIN, (0, 0, 17), 100.0, 600.0, 8.0),
    "bank55_cut": (PLAIN, (55, 0, 0), 100.0, 600.0, 8.0),
    "nadir_range_cuts_4_edges": (NADIR, (0, 0, 29), 100.0, 110.0, 8.0),
    "nadir_disc_inside": (NADIR, (0, 0, 29), 100.0, 105.0, 8.0),
    "distorted_bank": (CameraModel.from_hfov(640, 480, 70.0, k1=-0.2, k2=0.04), (-40, 5, 115),
                       120.0, 400.0, 10.0),
}


@pytest.mark.parametrize("case", sorted(FOOTPRINT_CASES))
def test_footprint_polygon_matches_brute_force_ray_casting(case: str) -> None:
    cam, euler, h, max_range, min_dep = FOOTPRINT_CASES[case]
    R = _euler(*euler)
    pos = (10.0, -5.0)
    poly = footprint_polygon(cam, R, pos, h, max_range, min_dep)
    assert poly.ndim == 2 and poly.shape[1] == 2 and len(poly) >= 16
    assert np.isfinite(poly).all()
    assert _polygon_area(poly) > 0  # seen from above the outline runs with increasing azimuth
    # Brute force: every pixel's ray; ground area of each pixel from its four edge midpoints.
    uv = _pose_rays_grid(cam, 2) + 0.5  # pixel corners-to-corners blocks of 2x2 px, centres
    hit = intersect_ground(cam.nav_rays_from_pixel(uv, R), pos, h, max_range, min_dep)
    assert hit.valid.any()
    corners = [uv + d for d in ([-1, -1], [1, -1], [1, 1], [-1, 1])]
    ground = [intersect_ground(cam.nav_rays_from_pixel(c, R), pos, h, 1e9, 0.01) for c in corners]
    quad = np.stack([np.stack([g.north_m, g.east_m], -1) for g in ground], axis=1)[hit.valid]
    block_area = 0.5 * np.abs(
        (quad[:, 2, 0] - quad[:, 0, 0]) * (quad[:, 3, 1] - quad[:, 1, 1])
        - (quad[:, 3, 0] - quad[:, 1, 0]) * (quad[:, 2, 1] - quad[:, 0, 1]))
    # The sampled outline is inscribed in the true one: the cut circle loses at most the
    # 64-gon deficit (0.16 %), the pixel-block sum errs by half a block along the outline.
    assert _polygon_area(poly) == pytest.approx(block_area.sum(), rel=5e-3)
    pts = np.stack([hit.north_m, hit.east_m], -1)[hit.valid]
    outside = ~MplPath(poly).contains_points(pts)
    radius = h / math.tan(math.asin(max(math.sin(math.radians(min_dep)), h / max_range)))
    sagitta = radius * (1.0 - math.cos(math.pi / 64))
    if outside.any():
        assert _distance_to_polygon(pts[outside], poly).max() <= sagitta + 0.05 * h / 100


def test_footprint_whole_image_corners_are_the_image_corner_rays() -> None:
    R = _euler(0, 0, 17)
    poly = footprint_polygon(PLAIN, R, (0.0, 0.0), 100.0, samples_per_edge=4)
    assert len(poly) == 16
    corner_rays = PLAIN.nav_rays_from_pixel(
        [[-0.5, -0.5], [639.5, -0.5], [639.5, 479.5], [-0.5, 479.5]], R)
    hit = intersect_ground(corner_rays, (0.0, 0.0), 100.0)
    np.testing.assert_allclose(poly[::4], np.stack([hit.north_m, hit.east_m], -1), atol=1e-9)


@pytest.mark.parametrize(("cam", "euler", "h", "max_range"), [
    (CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=0.0), (0, 25, 0), 100.0, 600.0),  # sky
    (PLAIN, (0, 0, 0), 700.0, 600.0),  # higher than the slant-range limit
    (PLAIN, (180, 0, 0), 100.0, 600.0),  # inverted: the camera looks up
])
def test_footprint_is_empty_when_nothing_valid_is_seen(cam, euler, h, max_range) -> None:
    R = _euler(*euler)
    assert footprint_polygon(cam, R, (0.0, 0.0), h, max_range).shape == (0, 2)
    assert footprint_bbox(cam, R, (0.0, 0.0), h, max_range) is None


def test_footprint_valid_fraction_counts_gap_and_off_map(texture_map: GeoMap) -> None:
    # Two tiles side by side: west has imagery, east is a gap; boundary at east = 0.
    west = texture_map.tiles[0]
    corners_w = np.asarray(_corners(-200.0, 200.0, -400.0, 0.0))
    corners_e = np.asarray(_corners(-200.0, 200.0, 0.0, 400.0))
    tiles = [MapTile("west", corners_w, west.width, west.height, image=west.image),
             MapTile("east", corners_e, west.width, west.height, image=None)]
    geo = GeoMap("half_gap", tiles, origin_latlon=(LTP.lat0_deg, LTP.lon0_deg))
    R = _euler(0, 0, 0)
    frac = footprint_valid_fraction(geo, NADIR, R, (0.0, 0.0), 100.0, 600.0, 8.0, grid=24)
    assert frac == pytest.approx(0.5, abs=1.0 / 24)  # half the lattice columns lie west
    assert footprint_valid_fraction(geo, NADIR, R, (0.0, -150.0), 100.0, 600.0, 8.0) == 1.0
    assert footprint_valid_fraction(geo, NADIR, R, (0.0, 150.0), 100.0, 600.0, 8.0) == 0.0
    assert footprint_valid_fraction(geo, NADIR, R, (5000.0, 0.0), 100.0, 600.0, 8.0) == 0.0
    sky = CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=0.0)
    assert footprint_valid_fraction(geo, sky, _euler(0, 25, 0), (0.0, -150.0), 100.0) == 0.0


def test_footprint_valid_fraction_equals_brute_force_share(texture_map: GeoMap) -> None:
    R = _euler(30, 0, 60)
    pos, h = (150.0, 120.0), 100.0  # near the map's north-east corner: partly off the map
    frac = footprint_valid_fraction(texture_map, PLAIN, R, pos, h, 600.0, 8.0, grid=64)
    hit = intersect_ground(PLAIN.nav_rays_from_pixel(_pose_rays_grid(PLAIN, 4), R), pos, h)
    ne = np.stack([hit.north_m, hit.east_m], -1)[hit.valid]
    brute = float(texture_map.valid_at_ne(ne).mean())
    assert 0.1 < brute < 0.9
    assert frac == pytest.approx(brute, abs=0.03)  # lattice vs 4-px grid sampling


@pytest.mark.parametrize("bad", [
    {"height_agl_m": 0.0}, {"height_agl_m": float("nan")},
    {"nav_R_body": np.diag([1.0, 1.0, -1.0])}, {"nav_R_body": np.ones((3, 3))},
    {"camera_ne_m": (float("inf"), 0.0)}, {"max_slant_range_m": -1.0},
    {"min_depression_deg": 0.0}, {"min_depression_deg": 95.0},
])
def test_bad_pose_or_cut_is_a_one_line_input_error(bad: dict) -> None:
    args = {"camera": PLAIN, "nav_R_body": np.eye(3), "camera_ne_m": (0.0, 0.0),
            "height_agl_m": 100.0, "max_slant_range_m": 600.0, "min_depression_deg": 8.0} | bad
    with pytest.raises(InputError) as err:
        footprint_polygon(**args)
    assert "\n" not in str(err.value)


# --------------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------------

RENDER_POSES = {
    # name: camera, (roll, pitch, yaw) deg, camera (north, east) m, height m
    "level": (PLAIN, (0, 0, 0), (-60.0, 0.0), 80.0),
    "bank_yaw": (PLAIN, (20, 0, 30), (-40.0, -20.0), 80.0),
    "pitch_yaw": (PLAIN, (0, 10, -120), (50.0, 30.0), 70.0),
    "steep_bank_back": (PLAIN, (-35, -5, 200), (0.0, 60.0), 90.0),
    "nadir": (NADIR, (4, -3, 75), (10.0, -20.0), 150.0),
    "distorted_level": (DISTORTED, (0, 0, 0), (-60.0, 0.0), 80.0),
    "distorted_bank_yaw": (DISTORTED, (-25, 4, 140), (30.0, -10.0), 80.0),
}


@pytest.mark.parametrize("pose", sorted(RENDER_POSES))
def test_rendered_dots_appear_where_the_camera_projects_them(dot_map, pose: str) -> None:
    """Sub-pixel agreement of the render with ``pixel_from_ground``.

    Tolerance 0.15 px per dot: warps quantise positions to 1/32 px, two bilinear resamplings and
    8-bit rounding move a well-sampled blob's centroid by a few hundredths, and perspective makes
    the blob slightly asymmetric (centroid ~0.03 px towards the near side, measured). A half-pixel
    convention error or a wrong axis would be >= 0.5 px.
    """
    geo, dots = dot_map
    cam, euler, pos, h = RENDER_POSES[pose]
    R = _euler(*euler)
    view = render_reference_view(geo, cam, R, pos, h)
    assert view.image.shape == (cam.height, cam.width, 3) and view.image.dtype == np.uint8
    assert view.valid.shape == (cam.height, cam.width) and view.valid.any()
    err = _dot_centroid_errors(view, cam, R, pos, h, dots)
    assert len(err) >= 10, f"only {len(err)} usable dots in view"
    assert np.abs(err).max() < 0.15
    assert np.abs(err.mean(axis=0)).max() < 0.06  # no systematic shift


def test_valid_mask_false_off_map_and_beyond_the_horizon(texture_map: GeoMap) -> None:
    R = _euler(55, 0, 45)  # steep bank: the upper-left image looks above the horizon
    pos, h = (120.0, 120.0), 100.0
    view = render_reference_view(texture_map, PLAIN, R, pos, h)
    uv = np.stack(np.meshgrid(np.arange(640.0), np.arange(480.0)), -1)
    hit = view.ground_from_pixel(uv)
    code = texture_map.coverage_at_ne(np.stack([hit.north_m, hit.east_m], -1))
    assert (~hit.valid).mean() > 0.1 and (code == Coverage.OFF_MAP).mean() > 0.1
    # Beyond the horizon cut: never valid, black, no NaN anywhere.
    assert not view.valid[~hit.valid].any()
    assert (view.image[~view.valid] == 0).all()
    # Off the map by more than 1 m: never valid; on the map by more than 1 m inside the cut: valid.
    n0, n1, e0, e1 = texture_map.bounds_ne
    inset = np.minimum.reduce(
        [hit.north_m - n0, n1 - hit.north_m, hit.east_m - e0, e1 - hit.east_m])
    far_off = hit.valid & (inset < -1.0)
    well_in = hit.valid & (inset > 1.0)
    assert far_off.any() and well_in.any()
    assert not view.valid[far_off].any()
    assert view.valid[well_in].all()


def test_slant_range_cut_inside_the_image_is_applied_per_pixel(texture_map: GeoMap) -> None:
    # Nadir from 100 m with a 105 m slant-range limit: the valid ground is a 32 m disc in the
    # middle of the image; the crop box around it still has imagery outside the disc.
    view = render_reference_view(texture_map, NADIR, _euler(0, 0, 30), (0.0, 0.0), 100.0,
                                 max_slant_range_m=105.0)
    uv = np.stack(np.meshgrid(np.arange(640.0), np.arange(480.0)), -1)
    slant = intersect_ground(NADIR.nav_rays_from_pixel(uv, _euler(0, 0, 30)), (0.0, 0.0), 100.0,
                             1e9, 0.01).slant_range_m  # no cut: the true slant of every pixel
    assert 0.1 < view.valid.mean() < 0.5
    assert view.valid[slant < 104.99].all()
    assert not view.valid[slant > 105.01].any()
    assert view.raster is not None and view.raster.valid.all()  # the crop itself is all imagery


def test_valid_pixels_never_blend_in_missing_imagery() -> None:
    flat = map_from_array(np.full((400, 400, 3), 128, np.uint8), _corners(-50.0, 50.0, -50.0, 50.0))
    for R, pos in [(_euler(0, 0, 33), (40.0, 40.0)), (_euler(-20, 5, 200), (-30.0, 45.0))]:
        view = render_reference_view(flat, NADIR, R, pos, 80.0)
        assert 0.1 < view.valid.mean() < 0.9
        vals = view.image[view.valid]
        assert vals.min() >= 127 and vals.max() <= 129  # bilinear of a constant, no black seam


def test_map_gap_is_invalid_in_the_rendered_view(texture_map: GeoMap) -> None:
    src = texture_map.tiles[0]
    tiles = [MapTile("west", np.asarray(_corners(-200.0, 200.0, -400.0, 0.0)), src.width,
                     src.height, image=src.image),
             MapTile("east_gap", np.asarray(_corners(-200.0, 200.0, 0.0, 400.0)), src.width,
                     src.height, image=None)]
    geo = GeoMap("gap", tiles, origin_latlon=(LTP.lat0_deg, LTP.lon0_deg))
    R = _euler(0, 0, 0)
    view = render_reference_view(geo, NADIR, R, (0.0, 0.0), 100.0)  # nadir over the boundary
    hit = view.ground_from_pixel(np.stack(np.meshgrid(np.arange(640.0), np.arange(480.0)), -1))
    code = geo.coverage_at_ne(np.stack([hit.north_m, hit.east_m], -1))
    assert (code == Coverage.GAP).mean() == pytest.approx(0.5, abs=0.02)
    in_gap = hit.east_m > 1.0
    on_tile = hit.east_m < -1.0
    assert not view.valid[in_gap].any()
    assert view.valid[on_tile].all()
    assert (view.image[in_gap] == 0).all()


def test_nothing_in_view_gives_an_all_invalid_render(texture_map: GeoMap) -> None:
    sky = CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=0.0)
    view = render_reference_view(texture_map, sky, _euler(0, 25, 0), (0.0, 0.0), 100.0)
    assert not view.valid.any() and not view.image.any()
    assert view.raster is None and view.crop_from_image is None and view.gsd_m is None
    far = render_reference_view(texture_map, PLAIN, _euler(0, 0, 0), (5000.0, 0.0), 100.0)
    assert not far.valid.any() and far.raster is not None


def test_default_gsd_follows_the_camera_and_is_clamped(dot_map) -> None:
    geo, _ = dot_map
    R = _euler(0, 0, 0)
    low = render_reference_view(geo, NADIR, R, (0.0, 0.0), 40.0)  # 0.07 m/px footprint < map
    assert low.gsd_m == pytest.approx(geo.gsd_m)
    high = render_reference_view(geo, NADIR, R, (0.0, 0.0), 300.0)  # 0.54 m/px footprint
    assert high.gsd_m == pytest.approx(300.0 / NADIR.fx, rel=0.05)
    forced = render_reference_view(geo, NADIR, R, (0.0, 0.0), 300.0, gsd_m=1.5)
    assert forced.gsd_m == 1.5
    with pytest.raises(InputError):
        render_reference_view(geo, NADIR, R, (0.0, 0.0), 300.0, gsd_m=0.0)


def test_render_outputs_are_read_only(dot_map) -> None:
    geo, _ = dot_map
    R = _euler(0, 0, 0)
    view = render_reference_view(geo, PLAIN, R, (-60.0, 0.0), 80.0)
    R[0, 0] = 1.0  # the caller's attitude stays writable and the view keeps its own copy
    assert view.nav_R_body[0, 0] == 1.0 and not view.nav_R_body.flags.writeable
    R[0, 1] = 5.0
    assert view.nav_R_body[0, 1] == 0.0
    with pytest.raises(ValueError):
        view.image[0, 0, 0] = 1
    with pytest.raises(ValueError):
        view.valid[0, 0] = True


# --------------------------------------------------------------------------------------------------
# Ground view (rectification)
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("pose", ["level", "bank_yaw", "nadir", "distorted_bank_yaw"])
def test_ground_view_puts_dots_back_at_their_ground_position(dot_map, pose: str) -> None:
    """Render the dot map into the camera, rectify back: dots land at their ground position.

    Tolerance 0.1 m (0.4 raster px at 0.25 m): two extra resamplings of a blob the camera saw at
    0.15-0.5 m/px.
    """
    geo, dots = dot_map
    cam, euler, pos, h = RENDER_POSES[pose]
    R = _euler(*euler)
    view = render_reference_view(geo, cam, R, pos, h)
    ground = render_ground_view(view.image, cam, R, pos, h, gsd_m=0.25, image_valid=view.valid)
    assert ground.image.shape[:2] == ground.valid.shape and ground.valid.any()
    px = ground.pixel_from_ne(dots)
    grey = ground.image[..., 1].astype(float)
    r = 12
    errs = []
    for k, (i, j) in enumerate(np.rint(px).astype(int)):
        win = (slice(j - r, j + r + 1), slice(i - r, i + r + 1))
        if j - r < 0 or i - r < 0 or j + r >= grey.shape[0] or i + r >= grey.shape[1]:
            continue
        if not ground.valid[win].all():
            continue
        w = np.clip(grey[win] - BACKGROUND, 0.0, None)
        jj, ii = np.mgrid[win]
        c_ij = np.array([(w * ii).sum() / w.sum(), (w * jj).sum() / w.sum()])
        errs.append(ground.ne_from_pixel(c_ij) - dots[k])
    err = np.asarray(errs)
    assert len(err) >= 10
    assert np.abs(err).max() < 0.1


def test_ground_view_matches_the_map_crop(texture_map: GeoMap) -> None:
    R = _euler(10, 0, 20)
    pos, h = (-80.0, -50.0), 90.0
    view = render_reference_view(texture_map, PLAIN, R, pos, h)
    ground = render_ground_view(view.image, PLAIN, R, pos, h, gsd_m=0.5, image_valid=view.valid)
    ref = texture_map.ground_crop(ground.north_max_m - (ground.image.shape[0] - 1) * 0.5,
                                  ground.north_max_m, ground.east_min_m,
                                  ground.east_min_m + (ground.image.shape[1] - 1) * 0.5, 0.5)
    both = ground.valid & ref.valid[: ground.valid.shape[0], : ground.valid.shape[1]]
    assert both.mean() > 0.3
    ref_img = ref.image[: both.shape[0], : both.shape[1]]
    diff = np.abs(ground.image.astype(int) - ref_img.astype(int))
    # Smooth texture (blur sigma 0.75 m): resampling differences stay within a few grey levels.
    assert np.median(diff[both]) <= 3
    assert np.percentile(diff[both], 99) <= 25
    # The validity follows the footprint: no valid raster pixel more than 1 m outside it.
    poly = footprint_polygon(PLAIN, R, pos, h)
    rows, cols = ground.valid.shape
    ij = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), -1)
    ne_valid = ground.ne_from_pixel(ij)[ground.valid]
    outside = ~MplPath(poly).contains_points(ne_valid)
    assert outside.mean() < 0.01
    if outside.any():
        assert _distance_to_polygon(ne_valid[outside], poly).max() < 1.0


def test_ground_view_rejects_a_mismatched_image() -> None:
    with pytest.raises(InputError, match="camera is 640x480"):
        render_ground_view(np.zeros((100, 100, 3), np.uint8), PLAIN, np.eye(3), (0.0, 0.0), 100.0)
    with pytest.raises(InputError, match="uint8"):
        render_ground_view(np.zeros((480, 640, 3)), PLAIN, np.eye(3), (0.0, 0.0), 100.0)
    sky = CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=0.0)
    empty = render_ground_view(np.zeros((480, 640), np.uint8), sky, _euler(0, 25, 0), (1.0, 2.0),
                               100.0)
    assert empty.valid.shape == (1, 1) and not empty.valid.any()


def test_footprint_survives_an_outline_grazing_the_cut() -> None:
    # Nadir camera: the cut circle of radius sqrt(range^2 - h^2) just touches the image's top and
    # bottom edges (half-height 100 * tan(vfov / 2)); sweep the radius through that tangency.
    half_height = 100.0 * 240.0 / NADIR.fy
    for dr in (-1e-3, -1e-7, 0.0, 1e-7, 1e-3):
        rng_m = math.hypot(100.0, half_height + dr)
        poly = footprint_polygon(NADIR, _euler(0, 0, 0), (0.0, 0.0), 100.0, rng_m, 8.0)
        assert np.isfinite(poly).all()
        area = _polygon_area(poly)
        full_w = 2 * 100.0 * 320.0 / NADIR.fx
        assert 0 < area <= full_w * 2 * half_height * (1 + 1e-9)
        assert np.abs(poly[:, 0]).max() <= half_height + 1e-3 + 1e-6


@pytest.mark.shared_data
@pytest.mark.slow
def test_real_turku_tiles_render_with_the_missing_tile_as_a_gap(shared_data) -> None:
    import warnings

    from vision.maps.wildnav import MapGapWarning, load_wildnav_csv

    csv_path = shared_data / "maps" / "turku_wildnav" / "map.csv"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MapGapWarning)  # sat_map_07/09/10 are missing: gaps
        geo = load_wildnav_csv(csv_path)
    R = _euler(10, 0, 5)  # looking north from tile 01 across into the gap of tile 07
    pos, h = (-200.0, 30.0), 100.0
    view = render_reference_view(geo, PLAIN, R, pos, h)
    hit = view.ground_from_pixel(np.stack(np.meshgrid(np.arange(640.0), np.arange(480.0)), -1))
    ne = np.stack([hit.north_m, hit.east_m], -1)
    codes = [geo.coverage_at_ne(ne + d) for d in ([0, 0], [1, 0], [-1, 0], [0, 1], [0, -1])]
    gap = hit.valid & np.logical_and.reduce([c == Coverage.GAP for c in codes])
    imagery = hit.valid & np.logical_and.reduce([c == Coverage.VALID for c in codes])
    assert gap.mean() > 0.1 and imagery.mean() > 0.2
    assert not view.valid[gap].any()
    assert view.valid[imagery].all()
    assert view.image[imagery].std() > 5.0  # real texture, not a blank


def test_simulated_camera_agrees_with_reference_renderer_at_appearance_same() -> None:
    """The two independent renderers (ray caster vs one homography) agree within interpolation error."""
    from fusion.rotations import nav_R_body_from_euler
    from vision.camera import CameraModel
    from vision.maps import procedural_map
    from vision.render import render_reference_view
    from vision.simcam import CameraSource, SimulatedCamera

    geo_map = procedural_map(seed=4, size_m=(600.0, 600.0), gsd_m=0.5)
    camera = CameraModel.default()
    source = CameraSource.build(geo_map, "same", seed=0)
    simcam = SimulatedCamera(camera, source, supersample=1)
    diffs = []
    for roll, pitch, yaw in ((0.0, 0.0, 0.3), (0.35, 0.05, 2.0), (-0.2, -0.08, -1.2)):
        R = nav_R_body_from_euler(roll, pitch, yaw)
        sim, sim_valid = simcam.render(R, (10.0, -20.0), 90.0, np.random.default_rng(0))
        ref = render_reference_view(geo_map, camera, R, (10.0, -20.0), 90.0, gsd_m=geo_map.gsd_m)
        both = sim_valid & ref.valid
        assert both.mean() > 0.5
        # compare on the near half of the image, where both sample the map at full resolution
        both[: camera.height // 2] = False
        d = np.abs(sim.astype(float) - ref.image.astype(float)).mean(axis=2)[both]
        diffs.append(float(np.median(d)))
        assert np.percentile(d, 90) < 6.0, (roll, pitch, yaw, np.percentile(d, 90))
    # two bilinear resamplings of a textured map differ by about a grey level; a 0.5 m pose error
    # (one map pixel here) already gives a median of 2.7 and a 90th percentile of 13
    assert max(diffs) < 1.5, diffs


# --------------------------------------------------------------------------------------------------
# Terrain (vision.terrain): rendering over a slope / hill
# --------------------------------------------------------------------------------------------------


def _dot_errors_3d(view, cam, R, pos, h, dots_ne, terrain) -> np.ndarray:
    """Rendered dot centroid minus the projection of the dot's 3-D terrain point (pixels)."""

    def project(ne):
        p = terrain.ground_points_ned(ne) - np.array([pos[0], pos[1], -h])
        return cam.pixel_from_cam_point(p @ (R @ cam.body_R_cam))

    pred, ok = project(dots_ne)
    d = 0.01
    jac_n = (project(dots_ne + [d, 0.0])[0] - pred) / d
    jac_e = (project(dots_ne + [0.0, d])[0] - pred) / d
    grey = view.image[..., 1].astype(float)
    r = 14
    errors = []
    for k in np.flatnonzero(ok):
        J = np.stack([jac_n[k], jac_e[k]], axis=-1)
        sig = np.sqrt(np.linalg.eigvalsh(DOT_SIGMA_M**2 * J @ J.T))
        if sig[0] < 1.2 or sig[1] > 4.0:
            continue
        i0, j0 = int(round(pred[k, 0])), int(round(pred[k, 1]))
        if i0 - r < 0 or j0 - r < 0 or i0 + r >= cam.width or j0 + r >= cam.height:
            continue
        win = (slice(j0 - r, j0 + r + 1), slice(i0 - r, i0 + r + 1))
        if not view.valid[win].all():
            continue
        w = np.clip(grey[win] - BACKGROUND, 0.0, None)
        assert w.sum() > 500.0, f"dot {k} missing in the render near pixel {pred[k]}"
        jj, ii = np.mgrid[win]
        errors.append(np.array([(w * ii).sum(), (w * jj).sum()]) / w.sum() - pred[k])
    return np.asarray(errors)


def test_flat_terrain_renders_exactly_as_without(dot_map) -> None:
    from vision.terrain import FlatTerrain

    geo, _ = dot_map
    R, pos, h = _euler(20, 0, 30), (-40.0, -20.0), 80.0
    a = render_reference_view(geo, DISTORTED, R, pos, h)
    b = render_reference_view(geo, DISTORTED, R, pos, h, terrain=FlatTerrain(0.0))
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.valid, b.valid)
    ga = render_ground_view(a.image, DISTORTED, R, pos, h, gsd_m=0.5, image_valid=a.valid)
    gb = render_ground_view(a.image, DISTORTED, R, pos, h, gsd_m=0.5, image_valid=a.valid,
                            terrain=FlatTerrain(0.0))
    np.testing.assert_array_equal(ga.image, gb.image)


@pytest.mark.parametrize(("kind", "cam"), [("slope", PLAIN), ("hill", DISTORTED)])
def test_terrain_render_dots_and_round_trip(dot_map, kind: str, cam: CameraModel) -> None:
    """Dots appear at the projection of their 3-D terrain points (0.2 px; the flat render differs),
    pixels map back onto the surface, and the terrain ground view puts the dots back at their map
    position (0.15 m)."""
    from vision.terrain import HillTerrain, SlopeTerrain

    geo, dots = dot_map
    terrain = (SlopeTerrain(0.0, 0.2, 60.0) if kind == "slope"
               else HillTerrain(0.0, 20.0, 40.0, north_m=30.0, east_m=-10.0))
    R, pos, h = _euler(5, 0, 20), (-60.0, -30.0), 80.0
    view = render_reference_view(geo, cam, R, pos, h, terrain=terrain)
    assert view.crop_from_image is None and view.terrain is terrain and view.valid.mean() > 0.5
    err = _dot_errors_3d(view, cam, R, pos, h, dots, terrain)
    assert len(err) >= 6 and np.abs(err).max() < 0.2, (len(err), np.abs(err).max())
    flat = render_reference_view(geo, cam, R, pos, h)
    both = flat.valid & view.valid
    assert np.abs(flat.image[both].astype(int) - view.image[both].astype(int)).mean() > 1.0
    # pixels back to the ground: on the terrain surface
    hit = view.ground_from_pixel(np.array([[cam.cx, cam.cy], [cam.cx, 10.0]]))
    assert hit.valid.all()
    up = terrain.height_above_reference_m(hit.north_m, hit.east_m)
    rays = cam.nav_rays_from_pixel(np.array([[cam.cx, cam.cy], [cam.cx, 10.0]]), R)
    pts = np.array([pos[0], pos[1], -h]) + hit.slant_range_m[:, None] * rays
    np.testing.assert_allclose(-pts[:, 2], up, atol=1e-3)
    ground = render_ground_view(view.image, cam, R, pos, h, gsd_m=0.25, image_valid=view.valid,
                                terrain=terrain)
    px = ground.pixel_from_ne(dots)
    grey = ground.image[..., 1].astype(float)
    r, errs = 12, []
    for k, (i, j) in enumerate(np.rint(px).astype(int)):
        win = (slice(j - r, j + r + 1), slice(i - r, i + r + 1))
        if j - r < 0 or i - r < 0 or j + r >= grey.shape[0] or i + r >= grey.shape[1]:
            continue
        if not ground.valid[win].all():
            continue
        w = np.clip(grey[win] - BACKGROUND, 0.0, None)
        jj, ii = np.mgrid[win]
        c_ij = np.array([(w * ii).sum() / w.sum(), (w * jj).sum() / w.sum()])
        errs.append(ground.ne_from_pixel(c_ij) - dots[k])
    assert len(errs) >= 10 and np.abs(np.asarray(errs)).max() < 0.15


def test_flatten_terrain_view_looks_like_flat_ground(dot_map) -> None:
    """A view over a slope, flattened at its pose, shows the dots where a flat-ground camera at
    the clearance would (0.25 px), and real_from_virtual maps them back onto the 3-D projection."""
    from vision.render import flatten_terrain_view
    from vision.terrain import SlopeTerrain

    geo, dots = dot_map
    terrain = SlopeTerrain(0.0, 0.15, 120.0, north_m=20.0)
    R, pos, h = _euler(-5, 2, 40), (-50.0, -40.0), 90.0
    view = render_reference_view(geo, PLAIN, R, pos, h, terrain=terrain)
    flat = flatten_terrain_view(view.image, PLAIN, R, pos, h, terrain, image_valid=view.valid)
    axis = PLAIN.nav_rays_from_pixel(np.array([PLAIN.cx, PLAIN.cy]), R)
    hit = terrain.intersect_rays([pos[0], pos[1], -h], axis)
    assert flat.plane_up_m == pytest.approx(float(-hit.points_ned[2]))
    assert flat.height_agl_m == pytest.approx(h - flat.plane_up_m)
    assert flat.valid.mean() > 0.5
    ref = render_reference_view(geo, PLAIN, R, pos, flat.height_agl_m)
    err = _dot_centroid_errors(flat, PLAIN, R, pos, flat.height_agl_m, dots)
    assert len(err) >= 6 and np.abs(err).max() < 0.25, (len(err), np.abs(err).max())
    both = ref.valid & flat.valid
    assert np.median(np.abs(ref.image[both].astype(int) - flat.image[both].astype(int))) <= 2
    virtual, ok = pixel_from_ground(PLAIN, R, pos, flat.height_agl_m, dots)
    real = flat.real_from_virtual(virtual[ok])
    p = terrain.ground_points_ned(dots[ok]) - np.array([pos[0], pos[1], -h])
    want, _ = PLAIN.pixel_from_cam_point(p @ (R @ PLAIN.body_R_cam))
    np.testing.assert_allclose(real, want, atol=1e-6)
