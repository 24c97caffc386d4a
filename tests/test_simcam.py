"""Tests of the simulated camera (vision.simcam): geometry, distortion, determinism, appearance.

Geometry tests use analytic, smooth test maps (built with ``map_from_array``) so the expected
intensity at any ground point is known exactly; tolerances are in grey levels (uint8) and pixels.
"""

from __future__ import annotations

import csv
import dataclasses
import math

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from fusion.errors import InputError, MapError
from fusion.geodesy import LocalTangentPlane
from fusion.rotations import nav_R_body_from_euler
from vision.camera import CameraModel, intersect_ground, pixel_from_ground
from vision.maps.base import GeoMap, apply_homography, map_from_array
from vision.simcam import (
    LEVELS,
    CameraSource,
    SimulatedCamera,
    appearance_level,
    apply_frame_effects,
    blur_from_motion,
    motion_blur_kernel,
)
from vision.simcam.appearance import AUTO_EXPOSURE_TARGET

LAT0, LON0 = 60.4, 22.46


# ------------------------------------------------------------------------------------------------
# analytic test maps
# ------------------------------------------------------------------------------------------------


def _corners(n0: float, n1: float, e0: float, e1: float) -> np.ndarray:
    """Outer corners (TL, TR, BR, BL) lat/lon of a NE box in a tangent plane at (LAT0, LON0)."""
    ltp = LocalTangentPlane(LAT0, LON0, 0.0)
    ne = np.array([[n1, e0], [n1, e1], [n0, e1], [n0, e0]])
    lat, lon, _ = ltp.geodetic_from_ned(ne[:, 0], ne[:, 1])
    return np.stack([lat, lon], -1)


def _analytic_map(fn, box: tuple[float, float, float, float], gsd: float,
                  valid_fn=None, frame: GeoMap | None = None) -> GeoMap:
    """A one-tile map whose pixel (i, j) holds ``fn(north, east)`` (BGR) at its centre.

    North/east are in the frame of ``frame`` (default: the map's own frame).
    """
    n0, n1, e0, e1 = box
    w, h = int(round((e1 - e0) / gsd)), int(round((n1 - n0) / gsd))
    corners = _corners(n0, n1, e0, e1)
    probe = map_from_array(np.zeros((h, w, 3), np.uint8), corners)
    jj, ii = np.mgrid[0:h, 0:w].astype(float)
    ne = apply_homography(probe.tiles[0].ne_from_pixel, np.stack([ii, jj], -1))
    if frame is not None:
        ll = probe.latlon_from_ne(ne)
        ne = frame.ne_from_latlon(ll[..., 0], ll[..., 1])
    img = np.clip(np.round(fn(ne[..., 0], ne[..., 1])), 0, 255).astype(np.uint8)
    valid = None if valid_fn is None else valid_fn(ne[..., 0], ne[..., 1])
    return map_from_array(img, corners, valid=valid)


def _smooth_bgr(n, e):
    """Smooth colour texture: wavelengths 11-23 m, i.e. >= 44 map pixels at 0.25 m (bilinear
    errors ~0.1 grey level) yet steep enough (up to ~25 grey levels per metre) that a 0.3 px
    geometric error is visible."""
    b = 128 + 45 * np.sin(2 * np.pi * n / 13 + 0.3) + 30 * np.sin(2 * np.pi * e / 17 + 1.1)
    g = 120 + 40 * np.sin(2 * np.pi * (n + e) / 23) + 35 * np.cos(2 * np.pi * e / 11)
    r = 125 + 50 * np.cos(2 * np.pi * (n - 0.5 * e) / 19 + 0.7)
    return np.stack([b, g, r], -1)


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Own bilinear interpolation of an H×W×C image at pixel-centre coordinates (u, v)."""
    i0, j0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = (u - i0)[..., None], (v - j0)[..., None]
    i0 = np.clip(i0, 0, img.shape[1] - 2)
    j0 = np.clip(j0, 0, img.shape[0] - 2)
    a = img.astype(float)
    return ((1 - fu) * (1 - fv) * a[j0, i0] + fu * (1 - fv) * a[j0, i0 + 1]
            + (1 - fu) * fv * a[j0 + 1, i0] + fu * fv * a[j0 + 1, i0 + 1])


@pytest.fixture(scope="module")
def smooth_map() -> GeoMap:
    return _analytic_map(_smooth_bgr, (-150, 150, -150, 150), 0.25)


CAM = CameraModel.from_hfov(320, 240, 60.0, tilt_down_deg=50.0)
POSE = nav_R_body_from_euler(0.05, 0.03, 0.4)


# ------------------------------------------------------------------------------------------------
# (a) level "same", no distortion: agreement with independent expectations
# ------------------------------------------------------------------------------------------------


def test_same_level_matches_map_texture_at_projected_ground_points(smooth_map):
    src = CameraSource.build(smooth_map, "same", seed=0)
    assert src.gsd_m == pytest.approx(smooth_map.gsd_m)
    sim = SimulatedCamera(CAM, src, supersample=1, max_mip_level=0)
    img, valid = sim.render(POSE, (3.0, -7.0), 50.0, np.random.default_rng(0))
    nn, ee = np.meshgrid(np.linspace(-90, 90, 61), np.linspace(-90, 90, 61), indexing="ij")
    ground = np.stack([nn, ee], -1).reshape(-1, 2)
    uv, ok = pixel_from_ground(CAM, POSE, (3.0, -7.0), 50.0, ground)
    inside = ok & (uv[:, 0] > 1) & (uv[:, 0] < CAM.width - 2) & (uv[:, 1] > 1) \
        & (uv[:, 1] < CAM.height - 2)
    assert inside.sum() > 300  # the grid really covers the image
    want = _smooth_bgr(ground[inside, 0], ground[inside, 1])
    err = np.abs(_bilinear(img, uv[inside, 0], uv[inside, 1]) - want)
    # two uint8 roundings (map, image) and three bilinear resamplings of a smooth texture
    assert err.max() <= 2.0, err.max()
    assert err.mean() <= 0.6, err.mean()
    # the check is sensitive: a 0.3 px geometric error fails it
    shifted = np.abs(_bilinear(img, uv[inside, 0] + 0.3, uv[inside, 1]) - want)
    assert shifted.mean() > 0.6 and shifted.max() > 2.0
    assert valid[np.round(uv[inside, 1]).astype(int), np.round(uv[inside, 0]).astype(int)].all()


def test_same_level_matches_own_ray_cast_of_ground_crop(smooth_map):
    """Independent path: own pinhole rays, own plane intersection, own bilinear of ground_crop."""
    crop = smooth_map.ground_crop(-150, 150, -150, 150, 0.4)  # another resolution than the map's
    sim = SimulatedCamera(CAM, CameraSource.build(smooth_map, "same", seed=0), supersample=1,
                          max_mip_level=0)
    cam_ne, h = (-10.0, 5.0), 55.0
    img, valid = sim.render(POSE, cam_ne, h, np.random.default_rng(0))
    vv, uu = np.mgrid[0:CAM.height, 0:CAM.width].astype(float)
    d_cam = np.stack([(uu - CAM.cx) / CAM.fx, (vv - CAM.cy) / CAM.fy, np.ones_like(uu)], -1)
    d_nav = d_cam @ (POSE @ CAM.body_R_cam).T
    d_nav /= np.linalg.norm(d_nav, axis=-1, keepdims=True)
    t = h / d_nav[..., 2]
    north, east = cam_ne[0] + t * d_nav[..., 0], cam_ne[1] + t * d_nav[..., 1]
    i, j = (east - crop.east_min_m) / crop.gsd_m, (crop.north_max_m - north) / crop.gsd_m
    own_ok = (np.degrees(np.arcsin(d_nav[..., 2])) >= 8.0) & (t <= 600.0) \
        & (i >= 0) & (i <= crop.valid.shape[1] - 1) & (j >= 0) & (j <= crop.valid.shape[0] - 1)
    expected = _bilinear(crop.image, i, j)
    both = own_ok & valid
    assert both.sum() > 0.9 * own_ok.sum() > 0.5 * valid.size
    diff = np.abs(img.astype(float) - expected)[both]
    # measured: median 0.29, p99 1.0; moving the camera by 0.1 m gives median 1.03, p99 2.6
    assert np.median(diff) <= 0.6 and np.percentile(diff, 99) <= 1.8, (np.median(diff), diff.max())
    assert (valid & ~own_ok).sum() == 0


def test_fast_ground_test_equals_intersect_ground():
    """The renderer's float32 horizon/range cut is vision.camera.intersect_ground's test."""
    big = _analytic_map(lambda n, e: np.full(n.shape + (3,), 120.0), (-800, 800, -800, 800), 4.0)
    sim = SimulatedCamera(CAM.with_mount(tilt_down_deg=15.0), CameraSource.build(big, "same"),
                          supersample=1)
    R = nav_R_body_from_euler(0.2, 0.05, 1.0)
    _, valid = sim.render(R, (0.0, 0.0), 120.0, np.random.default_rng(0))
    vv, uu = np.mgrid[0:CAM.height, 0:CAM.width].astype(float)
    rays = sim.camera.nav_rays_from_pixel(np.stack([uu, vv], -1), R)
    hit = intersect_ground(rays, (0.0, 0.0), 120.0)
    assert 0.2 < hit.valid.mean() < 0.9  # the cut crosses the image
    assert not (valid & ~hit.valid).any()
    assert (hit.valid & ~valid).sum() <= 2 * CAM.width  # at most rounding at the cut line


# ------------------------------------------------------------------------------------------------
# (b) lens distortion
# ------------------------------------------------------------------------------------------------

DIST_CAM = CameraModel(width=320, height=240, fx=277.0, fy=277.0, cx=159.5, cy=119.5,
                       k1=-0.25, k2=0.06, tilt_down_deg=90.0)
LINE_E, DOTS = 30.0, np.array([[22.0, -36.0], [-22.0, -36.0], [0.0, 0.0], [20.0, 12.0],
                                [-24.0, 15.0]])


def _marks(n, e):
    """Grey 200 ground with a dark north-south line at east = LINE_E and dark Gaussian dots."""
    dark = 150 * np.exp(-((e - LINE_E) ** 2) / (2 * 0.5**2))
    for dn, de in DOTS:
        dark = dark + 150 * np.exp(-((n - dn) ** 2 + (e - de) ** 2) / (2 * 0.4**2))
    return np.repeat((200 - np.minimum(dark, 180))[..., None], 3, axis=-1)


@pytest.fixture(scope="module")
def marks_source() -> CameraSource:
    return CameraSource.build(_analytic_map(_marks, (-60, 60, -60, 60), 0.2), "same")


def _line_centres(img: np.ndarray, u_guess: np.ndarray) -> np.ndarray:
    grey = img[..., 1].astype(float)
    cols = np.arange(img.shape[1])
    out = np.full(img.shape[0], np.nan)
    for v in range(img.shape[0]):
        w = np.clip(200 - grey[v], 0, None) * (np.abs(cols - u_guess[v]) <= 8)
        if w.sum() > 100:
            out[v] = (w * cols).sum() / w.sum()
    return out


def test_straight_ground_line_renders_curved_as_the_lens_predicts(marks_source):
    R = nav_R_body_from_euler(0.0, 0.0, 0.0)
    ns = np.linspace(-60, 60, 2001)
    results = {}
    for name, cam in (("distorted", DIST_CAM), ("pinhole", DIST_CAM.with_mount(k1=0.0, k2=0.0))):
        img, _ = SimulatedCamera(cam, marks_source).render(R, (0.0, 0.0), 80.0,
                                                           np.random.default_rng(0))
        uv, ok = pixel_from_ground(cam, R, (0.0, 0.0), 80.0,
                                   np.stack([ns, np.full_like(ns, LINE_E)], -1))
        order = np.argsort(uv[ok, 1])
        rows = np.arange(cam.height)
        u_model = np.interp(rows, uv[ok, 1][order], uv[ok, 0][order])
        u_meas = _line_centres(img, u_model)
        sel = np.isfinite(u_meas) & (rows > 5) & (rows < cam.height - 6)
        assert sel.sum() > 200
        assert np.abs(u_meas[sel] - u_model[sel]).max() < 0.5
        fit = np.polyfit(rows[sel], u_meas[sel], 1)
        results[name] = np.abs(np.polyval(fit, rows[sel]) - u_meas[sel]).max()
    assert results["distorted"] > 3.0  # visibly curved (k1 = -0.25 near the image edge)
    assert results["pinhole"] < 0.3  # straight without distortion


def test_dot_appears_at_distorted_projection(marks_source):
    R = nav_R_body_from_euler(0.0, 0.0, 0.0)
    img, valid = SimulatedCamera(DIST_CAM, marks_source).render(R, (0.0, 0.0), 80.0,
                                                                np.random.default_rng(0))
    grey = img[..., 1].astype(float)
    uv, ok = pixel_from_ground(DIST_CAM, R, (0.0, 0.0), 80.0, DOTS)
    assert ok.all()
    vv, uu = np.mgrid[0:DIST_CAM.height, 0:DIST_CAM.width]
    for (u, v) in uv:
        win = (np.abs(uu - u) <= 6) & (np.abs(vv - v) <= 6)
        assert valid[win].all()
        w = np.clip(200 - grey, 0, None) * win
        c = np.array([(w * uu).sum(), (w * vv).sum()]) / w.sum()
        assert np.hypot(*(c - (u, v))) < 0.5, (c, (u, v))
    undist = pixel_from_ground(DIST_CAM.with_mount(k1=0.0, k2=0.0), R, (0.0, 0.0), 80.0, DOTS)[0]
    assert np.hypot(*(undist - uv).T).max() > 5.0  # the distortion is not negligible there


# ------------------------------------------------------------------------------------------------
# (c) determinism
# ------------------------------------------------------------------------------------------------


def test_deterministic_for_equal_seeds(fields_map):
    area = (-60.0, 60.0, -60.0, 60.0)
    a = CameraSource.build(fields_map, "hard", seed=7, area_ne=area)
    b = CameraSource.build(fields_map, "hard", seed=7, area_ne=area)
    c = CameraSource.build(fields_map, "hard", seed=8, area_ne=area)
    assert np.array_equal(a.raster.image, b.raster.image)
    assert not np.array_equal(a.raster.image, c.raster.image)
    sa, sb = SimulatedCamera(CAM, a), SimulatedCamera(CAM, b)
    kw = {"blur_px": 2.5, "blur_angle_rad": 0.4}
    i1, v1 = sa.render(POSE, (-30.0, 0.0), 40.0, np.random.default_rng(3), **kw)
    i2, v2 = sb.render(POSE, (-30.0, 0.0), 40.0, np.random.default_rng(3), **kw)
    i3, v3 = sa.render(POSE, (-30.0, 0.0), 40.0, np.random.default_rng(4), **kw)
    assert 0.3 < v1.mean() < 1.0
    assert np.array_equal(i1, i2) and np.array_equal(v1, v2)
    assert np.array_equal(v1, v3) and not np.array_equal(i1, i3)  # only the noise differs


# ------------------------------------------------------------------------------------------------
# (d) appearance levels
# ------------------------------------------------------------------------------------------------


def _fields_image(size_m: float, gsd: float, seed: int) -> np.ndarray:
    """Voronoi 'fields' with crop-row textures, tree blobs and roads (BGR uint8, north-up)."""
    rng = np.random.default_rng(seed)
    n = int(round(size_m / gsd))
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    pts = rng.uniform(0, n, (30, 2))
    lab = cKDTree(pts).query(np.stack([xx.ravel(), yy.ravel()], -1))[1].reshape(n, n)
    img = np.zeros((n, n, 3), np.float32)
    for k in range(len(pts)):
        ang, sp = rng.uniform(0, np.pi), rng.uniform(1.0, 4.0) / gsd
        m = lab == k
        tex = 1 + 0.15 * np.sin((xx[m] * np.cos(ang) + yy[m] * np.sin(ang)) * 2 * np.pi / sp)
        img[m] = rng.uniform(40, 200, 3) * tex[:, None]
    img *= (1 + 0.3 * cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32),
                                       (0, 0), 2.0))[..., None]
    for _ in range(150):
        c = rng.uniform(0, n, 2).astype(int)
        cv2.circle(img, (int(c[0]), int(c[1])), int(rng.uniform(1.5, 4) / gsd), (30, 70, 40), -1)
    for _ in range(3):
        p = rng.uniform(0, n, (2, 2)).astype(int)
        cv2.line(img, (int(p[0, 0]), int(p[0, 1])), (int(p[1, 0]), int(p[1, 1])),
                 (150, 160, 170), int(5 / gsd))
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def fields_map() -> GeoMap:
    return map_from_array(_fields_image(240.0, 0.3, 1), _corners(-120, 120, -120, 120))


def _ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    x = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY).astype(float)[mask]
    y = cv2.cvtColor(b, cv2.COLOR_BGR2GRAY).astype(float)[mask]
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / math.sqrt((x * x).sum() * (y * y).sum()))


def test_levels_differ_structurally_but_keep_texture(fields_map):
    poses = [(nav_R_body_from_euler(0.05, 0.0, 0.3), (-30.0, -20.0)),
             (nav_R_body_from_euler(-0.1, 0.05, 2.0), (20.0, 10.0)),
             (nav_R_body_from_euler(0.0, -0.05, -2.5), (10.0, -35.0))]
    sources = {lv: CameraSource.build(fields_map, lv, seed=5) for lv in LEVELS}
    assert sources["mild"].gsd_m < sources["same"].gsd_m < sources["perturbed"].gsd_m
    frames = {lv: [SimulatedCamera(CAM, s).render(R, ne, 60.0, np.random.default_rng(1),
                                                  blur_px=1.0)
                   for R, ne in poses] for lv, s in sources.items()}
    orb = cv2.ORB_create(1000, fastThreshold=10)  # low-contrast aerial setting
    ncc = {}
    for lv in ("mild", "perturbed", "hard"):
        vals = []
        for (ref, vref), (img, v) in zip(frames["same"], frames[lv], strict=True):
            vals.append(_ncc(ref, img, vref & v))
            n_kp = len(orb.detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), None))
            n_ref = len(orb.detect(cv2.cvtColor(ref, cv2.COLOR_BGR2GRAY), None))
            assert n_kp >= max(150, 0.4 * n_ref), (lv, n_kp, n_ref)
        ncc[lv] = float(np.mean(vals))
    # over seeds 5..9 (measured): mild 0.80-0.98, perturbed 0.51-0.82, hard 0.33-0.41, ordered
    assert ncc["mild"] > ncc["perturbed"] > ncc["hard"], ncc
    assert ncc["mild"] < 0.99 and ncc["perturbed"] < 0.9 and ncc["hard"] < 0.6, ncc
    # the static scene itself changed (not only per-frame photometry): compare the sources
    ref = sources["same"].raster
    static = {}
    for lv in ("mild", "perturbed", "hard"):
        r = sources[lv].raster
        img = cv2.resize(r.image, ref.image.shape[1::-1], interpolation=cv2.INTER_AREA)
        static[lv] = _ncc(ref.image, img, ref.valid)
        assert sources[lv].summary.regions_changed >= 1
    # seeds 5..9: mild 0.86-0.97, perturbed 0.33-0.82, hard 0.36-0.59 (not always ordered)
    assert static["mild"] < 0.995 and static["perturbed"] < 0.9 and static["hard"] < 0.8, static
    assert static["hard"] < static["mild"], static
    assert sources["perturbed"].summary.cars > 0 and sources["hard"].summary.buildings > 0


# ------------------------------------------------------------------------------------------------
# (e) horizon cut, invalid ground, no NaN
# ------------------------------------------------------------------------------------------------


def test_horizon_cut_and_invalid_ground_are_invalid_and_never_nan():
    hole = lambda n, e: ~((np.abs(n - 20) < 15) & (np.abs(e) < 15))  # noqa: E731 - a map gap
    gmap = _analytic_map(_smooth_bgr, (-100, 100, -100, 100), 0.5, valid_fn=hole)
    src = CameraSource.build(gmap, "perturbed", seed=2)
    # static changes never paint nodata, and the parallax warp only trims its border
    assert not src.raster.image[~src.raster.valid].any()
    n0, n1, e0, e1 = src.area_ne
    h, w = src.raster.valid.shape
    crop_valid = gmap.ground_crop(n0, n1, e0, e1, src.gsd_m).valid[:h, :w]
    assert not (src.raster.valid & ~crop_valid).any()
    assert 0.0 < (crop_valid & ~src.raster.valid).mean() < 0.01
    cam = CAM.with_mount(tilt_down_deg=20.0)
    R = nav_R_body_from_euler(0.0, 0.08, 0.0)  # looking north, horizon in the image
    img, valid = SimulatedCamera(cam, src).render(R, (-60.0, 0.0), 40.0, np.random.default_rng(0))
    assert img.dtype == np.uint8 and img.shape == (240, 320, 3) and valid.shape == (240, 320)
    vv, uu = np.mgrid[0:240, 0:320].astype(float)
    rays = cam.nav_rays_from_pixel(np.stack([uu, vv], -1), R)
    depression = np.degrees(np.arcsin(rays[..., 2]))
    assert (depression < 0).mean() > 0.1 and valid.mean() > 0.2
    assert not valid[depression < 8.5].any()
    sky = img[depression < -1].astype(int)
    assert (sky[:, 0] - sky[:, 2] > 10).all()  # blue-ish sky gradient, not black
    hit = intersect_ground(rays, (-60.0, 0.0), 40.0)
    ground_ne = np.stack([hit.north_m, hit.east_m], -1)
    in_hole = hit.valid & ~hole(ground_ne[..., 0], ground_ne[..., 1]) & (depression > 9)
    off_map = hit.valid & ((np.abs(ground_ne) > 101).any(-1))
    assert in_hole.sum() > 100 and off_map.sum() > 100
    assert not valid[in_hole].any() and not valid[off_map].any()
    grey = img[off_map].astype(float)
    assert np.abs(grey[:, 0] - grey[:, 2]).mean() < 25 and 60 < grey.mean() < 200
    # degenerate views: straight up and exactly level rays
    for R2 in (nav_R_body_from_euler(0.0, math.pi / 2, 0.0), nav_R_body_from_euler(0, 0.349, 0)):
        img2, valid2 = SimulatedCamera(cam, src).render(R2, (0.0, 0.0), 40.0,
                                                        np.random.default_rng(0))
        assert img2.dtype == np.uint8 and not valid2[: 240 // 3].any()


# ------------------------------------------------------------------------------------------------
# camera_map, mip levels, frame effects, motion blur, errors
# ------------------------------------------------------------------------------------------------


def test_camera_map_with_another_origin_gives_the_same_ground(smooth_map):
    other = _analytic_map(_smooth_bgr, (-60, 240, -100, 260), 0.45, frame=smooth_map)
    assert abs(other.ltp.lat0_deg - smooth_map.ltp.lat0_deg) > 1e-4  # another NED origin
    area = (-50, 100, -80, 120)
    a = CameraSource.build(smooth_map, "same", area_ne=area)
    b = CameraSource.build(smooth_map, "same", area_ne=area, camera_map=other)
    both = a.raster.valid & b.raster.valid
    assert both.mean() > 0.95
    diff = np.abs(a.raster.image.astype(float) - b.raster.image.astype(float))[both]
    assert np.percentile(diff, 99) <= 2.0 and diff.mean() < 0.6, (diff.mean(), diff.max())


def test_far_field_mip_levels_keep_the_mean(fields_map):
    src = CameraSource.build(fields_map, "same")
    cam = CAM.with_mount(tilt_down_deg=25.0)
    R = nav_R_body_from_euler(0.0, 0.0, 0.5)
    mip, v1 = SimulatedCamera(cam, src).render(R, (-60.0, -60.0), 40.0, np.random.default_rng(0))
    flat, v2 = SimulatedCamera(cam, src, max_mip_level=0).render(R, (-60.0, -60.0), 40.0,
                                                                 np.random.default_rng(0))
    assert (v1 != v2).mean() < 0.02  # coarse levels only widen the invalid border at map edges
    v1 &= v2
    top = np.zeros_like(v1)
    top[: 60] = True
    bottom = np.zeros_like(v1)
    bottom[-40:] = True
    m_top, m_bot = v1 & top, v1 & bottom
    assert m_top.sum() > 1000
    d = mip.astype(float) - flat.astype(float)
    assert abs(d[m_top].mean()) < 2.0  # filtering keeps the local mean ...
    assert mip[m_top].std() < flat[m_top].std()  # ... and removes aliasing detail far away
    assert np.abs(d[m_bot]).max() <= 1.0  # near field uses level 0


def test_frame_effects_noise_matches_its_model():
    lvl = dataclasses.replace(appearance_level("hard"), jpeg_quality=0, vignetting=0.0,
                              flicker_sigma=0.0)
    level = AUTO_EXPOSURE_TARGET  # so the auto-exposure gain is 1
    flat = np.full((200, 300, 3), level, np.uint8)
    want = math.sqrt(lvl.read_noise_sigma**2 + lvl.shot_noise_gain * level + 1 / 12)
    bank = np.random.default_rng(9).standard_normal(2 * flat.size + 11, dtype=np.float32)
    for kw in ({}, {"noise_bank": bank}):
        out = apply_frame_effects(flat, lvl, np.random.default_rng(1), **kw).astype(float)
        # std of a std estimate from 180000 samples ~ 0.17 %; allow 5 sigma
        assert out.std() == pytest.approx(want, rel=0.01), kw
        assert abs(out.mean() - level) < 0.1
    assert apply_frame_effects(flat, LEVELS["same"], np.random.default_rng(1), 5.0) is flat
    img = cv2.resize(_fields_image(30.0, 0.3, 2), (320, 240))
    jpg = apply_frame_effects(img, appearance_level("hard"), np.random.default_rng(1))
    assert 2.0 < np.abs(jpg.astype(float) - img).mean() < 30.0


def test_motion_blur_kernel_and_blur_from_motion():
    k = motion_blur_kernel(9.0, 0.0)
    assert k.sum() == pytest.approx(1.0, abs=1e-6)
    c = (k.shape[1] - 1) / 2
    x = np.arange(k.shape[1]) - c
    var = (k.sum(0) * x**2).sum()
    assert var == pytest.approx(9.0**2 / 12, rel=0.1)  # box of length 9 (+ bilinear splat)
    assert np.allclose(k.sum(1)[np.arange(k.shape[0]) != k.shape[0] // 2], 0.0)
    kd = motion_blur_kernel(6.0, math.pi / 4)
    assert np.allclose(kd, kd.T, atol=1e-6)
    nadir = CameraModel.from_hfov(320, 240, 60.0, tilt_down_deg=90.0)
    R = nav_R_body_from_euler(0.0, 0.0, 0.0)
    length, ang = blur_from_motion(nadir, R, 100.0, (20.0, 0.0, 0.0), exposure_s=0.01)
    assert length == pytest.approx(nadir.fx * 0.2 / 100.0, rel=1e-3)
    assert ang == pytest.approx(math.pi / 2, abs=1e-3)  # ground moves down the image
    length_r, _ = blur_from_motion(nadir, R, 100.0, (0, 0, 0), (0.0, 0.5, 0.0), exposure_s=0.01)
    assert length_r == pytest.approx(nadir.fx * math.tan(0.005), rel=1e-2)


def test_bad_inputs_raise_one_line_errors(smooth_map):
    with pytest.raises(InputError, match="appearance level"):
        CameraSource.build(smooth_map, "extreme")
    with pytest.raises(MapError, match="no valid imagery"):
        CameraSource.build(smooth_map, "same", area_ne=(500, 600, 500, 600))
    with pytest.raises(MapError, match="too large; use gsd_m >="):
        CameraSource.build(smooth_map, "same", area_ne=(-5000, 5000, -5000, 5000), gsd_m=0.5)
    with pytest.raises(InputError, match="seed"):
        CameraSource.build(smooth_map, "same", seed=-1)
    src = CameraSource.build(smooth_map, "same", area_ne=(-20, 20, -20, 20))
    with pytest.raises(InputError, match="supersample"):
        SimulatedCamera(CAM, src, supersample=0)
    wild = CameraModel(width=320, height=240, fx=150.0, fy=150.0, cx=159.5, cy=119.5, k1=-0.9)
    with pytest.raises(InputError, match="cannot be inverted"):
        SimulatedCamera(wild, src)
    sim = SimulatedCamera(CAM, src, supersample=1)
    rng = np.random.default_rng(0)
    with pytest.raises(InputError, match="height above ground"):
        sim.render(POSE, (0.0, 0.0), 0.0, rng)
    with pytest.raises(InputError, match="not a rotation"):
        sim.render(2 * POSE, (0.0, 0.0), 50.0, rng)
    with pytest.raises(InputError, match="finite 3x3"):
        sim.render(np.full((3, 3), np.nan), (0.0, 0.0), 50.0, rng)
    with pytest.raises(InputError, match="camera position"):
        sim.render(POSE, (math.nan, 0.0), 50.0, rng)


# ------------------------------------------------------------------------------------------------
# real map (skipped without ../shared/data)
# ------------------------------------------------------------------------------------------------


@pytest.mark.shared_data
def test_real_tile_renders_with_texture_at_every_level(shared_data):
    folder = shared_data / "maps" / "turku_wildnav"
    if not (folder / "sat_map_00.png").exists():
        pytest.skip(f"{folder / 'sat_map_00.png'} is absent")
    with open(folder / "map.csv", newline="") as fh:
        rows = {r[0].strip(): [float(x) for x in r[1:5]]
                for r in csv.reader(fh, skipinitialspace=True) if r[0].strip().endswith(".png")}
    lat0, lon0, lat1, lon1 = rows["sat_map_00.png"]
    raw = cv2.imread(str(folder / "sat_map_00.png"), cv2.IMREAD_UNCHANGED)
    gmap = map_from_array(np.ascontiguousarray(raw[..., :3]),
                          [[lat0, lon0], [lat0, lon1], [lat1, lon1], [lat1, lon0]],
                          valid=raw[..., 3] > 0 if raw.shape[2] == 4 else None)
    R = nav_R_body_from_euler(0.1, 0.0, 0.3)
    orb = cv2.ORB_create(1000)
    n_kp = {}
    for lv in ("same", "hard"):
        sim = SimulatedCamera(CAM, CameraSource.build(gmap, lv, seed=1))
        img, valid = sim.render(R, (-40.0, -30.0), 70.0, np.random.default_rng(0), blur_px=1.5)
        assert valid.mean() > 0.5
        n_kp[lv] = len(orb.detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), None))
    # measured (seed 1): same 634, hard 158 (hard draws contrast 0.72 and 30 % cloud shadow)
    assert n_kp["hard"] >= 100 and n_kp["same"] >= 300, n_kp


# ------------------------------------------------------------------------------------------------
# terrain (vision.terrain): ray casting onto a slope / hill instead of the flat plane
# ------------------------------------------------------------------------------------------------


def test_flat_terrain_renders_identically(smooth_map):
    from vision.terrain import FlatTerrain

    src = CameraSource.build(smooth_map, "mild", seed=1, area_ne=(-100.0, 100.0, -100.0, 100.0))
    a = SimulatedCamera(CAM, src).render(POSE, (3.0, -7.0), 50.0, np.random.default_rng(2))
    b = SimulatedCamera(CAM, src, terrain=FlatTerrain(0.0)).render(POSE, (3.0, -7.0), 50.0,
                                                                  np.random.default_rng(2))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    with pytest.raises(InputError, match="terrain"):
        SimulatedCamera(CAM, src, terrain="builtin:slope")  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["slope", "hill"])
def test_terrain_render_matches_texture_at_projected_3d_points(smooth_map, kind):
    from vision.terrain import HillTerrain, SlopeTerrain

    terrain = (SlopeTerrain(0.0, 0.2, 150.0) if kind == "slope"
               else HillTerrain(0.0, 15.0, 25.0, north_m=30.0, east_m=10.0))
    src = CameraSource.build(smooth_map, "same", seed=0)
    sim = SimulatedCamera(CAM, src, supersample=1, max_mip_level=0, terrain=terrain)
    cam_ne, h = (3.0, -7.0), 50.0
    img, valid = sim.render(POSE, cam_ne, h, np.random.default_rng(0))
    nn, ee = np.meshgrid(np.linspace(-90, 90, 61), np.linspace(-90, 90, 61), indexing="ij")
    ground = np.stack([nn, ee], -1).reshape(-1, 2)
    p_nav = terrain.ground_points_ned(ground) - np.array([cam_ne[0], cam_ne[1], -h])
    uv, ok = CAM.pixel_from_cam_point(p_nav @ (POSE @ CAM.body_R_cam))
    # keep ground points the camera really sees (not hidden behind the hill): the pixel's own
    # ray meets the terrain at that point
    rays = CAM.nav_rays_from_pixel(np.where(ok[:, None], uv, 0.0), POSE)
    hit = terrain.intersect_rays([cam_ne[0], cam_ne[1], -h], rays)
    seen = ok & hit.valid & (np.linalg.norm(hit.points_ned[:, :2] - ground, axis=1) < 0.05)
    inside = seen & (uv[:, 0] > 1) & (uv[:, 0] < CAM.width - 2) & (uv[:, 1] > 1) \
        & (uv[:, 1] < CAM.height - 2)
    assert inside.sum() > 300
    want = _smooth_bgr(ground[inside, 0], ground[inside, 1])
    err = np.abs(_bilinear(img, uv[inside, 0], uv[inside, 1]) - want)
    assert err.max() <= 3.0, err.max()
    assert err.mean() <= 0.7, err.mean()
    # the flat model would see something else: the same check fails on the flat render
    flat, _ = SimulatedCamera(CAM, src, supersample=1, max_mip_level=0).render(
        POSE, cam_ne, h, np.random.default_rng(0))
    assert np.abs(_bilinear(flat, uv[inside, 0], uv[inside, 1]) - want).mean() > 3.0
    assert valid[np.round(uv[inside, 1]).astype(int), np.round(uv[inside, 0]).astype(int)].all()
