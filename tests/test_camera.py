"""Camera model: projection round trips, mount geometry, ray-ground intersection, camera TOML."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fusion.errors import InputError
from fusion.rotations import nav_R_body_from_euler, rot_x
from vision.camera import (
    CameraModel,
    camera_from_toml,
    intersect_ground,
    load_camera,
    pixel_from_ground,
)

LENSES = {
    "pinhole": {},
    "barrel+tangential": {"k1": -0.3, "k2": 0.08, "p1": 0.001, "p2": -0.0005},
    "pincushion+k3": {"k1": 0.2, "k2": -0.05, "k3": 0.01, "p1": -0.002, "p2": 0.003},
}


def _pixel_grid(cam: CameraModel, step: float) -> np.ndarray:
    """Pixels from the outer corner (-0.5, -0.5) to the far outer edges, every ``step`` pixels."""
    u = np.append(np.arange(-0.5, cam.width - 0.5, step), cam.width - 0.5)
    v = np.append(np.arange(-0.5, cam.height - 0.5, step), cam.height - 0.5)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def _optical_axis_body(cam: CameraModel) -> np.ndarray:
    return cam.body_R_cam @ np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------------------------------
# Projection round trips
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("lens", sorted(LENSES))
def test_pixel_ray_pixel_round_trip_is_sub_micro_pixel(lens: str) -> None:
    cam = CameraModel.from_hfov(640, 480, 60.0, **LENSES[lens])
    uv = _pixel_grid(cam, 5.0)
    rays = cam.cam_ray_from_pixel(uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    back, valid = cam.pixel_from_cam_point(rays * 37.0)  # any positive depth
    assert np.abs(back - uv).max() < 1e-6
    inner = (np.abs(uv[..., 0] - cam.cx) < cam.width / 2 - 1e-3) & (
        np.abs(uv[..., 1] - cam.cy) < cam.height / 2 - 1e-3)
    assert valid[inner].all() and inner.mean() > 0.9


@pytest.mark.parametrize("lens", sorted(LENSES))
def test_point_pixel_ray_round_trip_recovers_direction(lens: str) -> None:
    cam = CameraModel.from_hfov(800, 600, 70.0, **LENSES[lens])
    rng = np.random.default_rng(3)
    uv = rng.uniform([0.0, 0.0], [cam.width - 1.0, cam.height - 1.0], size=(500, 2))
    rays = cam.cam_ray_from_pixel(uv)
    points = rays * rng.uniform(1.0, 500.0, size=(500, 1))
    px, valid = cam.pixel_from_cam_point(points)
    assert valid.all()
    np.testing.assert_allclose(cam.cam_ray_from_pixel(px), points / np.linalg.norm(
        points, axis=-1, keepdims=True), atol=1e-10)


def test_principal_point_is_pixel_centre_convention() -> None:
    cam = CameraModel.from_hfov(640, 480, 60.0)
    assert (cam.cx, cam.cy) == (319.5, 239.5)
    np.testing.assert_allclose(cam.cam_ray_from_pixel([319.5, 239.5]), [0.0, 0.0, 1.0], atol=1e-15)
    # The outer left edge of the image is at half the horizontal FOV.
    ray = cam.cam_ray_from_pixel([-0.5, 239.5])
    assert math.degrees(math.atan2(-ray[0], ray[2])) == pytest.approx(30.0, abs=1e-9)


def test_points_behind_the_camera_are_invalid() -> None:
    cam = CameraModel.default()
    _, valid = cam.pixel_from_cam_point([[0.0, 0.0, -5.0], [1.0, 1.0, 0.0], [0.0, 0.0, 5.0]])
    assert valid.tolist() == [False, False, True]


# --------------------------------------------------------------------------------------------------
# Mount geometry
# --------------------------------------------------------------------------------------------------


def test_tilt_90_looks_straight_down_with_image_up_towards_the_nose() -> None:
    cam = CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=90.0)
    np.testing.assert_allclose(_optical_axis_body(cam), [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(cam.body_R_cam @ [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(cam.body_R_cam @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    # In flight, heading 30 deg: a ground point ahead along the nose is straight up in the image,
    # one off the right wing is straight right of the centre.
    yaw = math.radians(30.0)
    R = nav_R_body_from_euler(0.0, 0.0, yaw)
    nose = np.array([math.cos(yaw), math.sin(yaw)])
    wing = np.array([-math.sin(yaw), math.cos(yaw)])
    px, valid = pixel_from_ground(cam, R, (5.0, 7.0), 100.0,
                                  [(5.0, 7.0), (5.0, 7.0) + 20 * nose, (5.0, 7.0) + 20 * wing])
    assert valid.all()
    np.testing.assert_allclose(px[0], [cam.cx, cam.cy], atol=1e-9)
    assert px[1, 0] == pytest.approx(cam.cx, abs=1e-9) and px[1, 1] < cam.cy - 50
    assert px[2, 1] == pytest.approx(cam.cy, abs=1e-9) and px[2, 0] > cam.cx + 50


def test_tilt_0_looks_along_the_nose() -> None:
    cam = CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=0.0)
    np.testing.assert_allclose(_optical_axis_body(cam), [1.0, 0.0, 0.0], atol=1e-15)
    R = nav_R_body_from_euler(0.0, math.radians(5.0), math.radians(-100.0))
    ray = cam.nav_rays_from_pixel([cam.cx, cam.cy], R)
    np.testing.assert_allclose(ray, R[:, 0], atol=1e-12)  # the body x axis in NED


@pytest.mark.parametrize("tilt", [0.0, 30.0, 60.0])
def test_mount_yaw_turns_the_optical_axis_towards_the_right_wing(tilt: float) -> None:
    cam = CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=tilt, mount_yaw_deg=40.0)
    axis = _optical_axis_body(cam)
    assert math.degrees(math.atan2(axis[1], axis[0])) == pytest.approx(40.0, abs=1e-9)
    assert math.degrees(math.asin(axis[2])) == pytest.approx(tilt, abs=1e-9)  # depression kept


def test_mount_yaw_applies_after_tilt_about_the_body_z_axis() -> None:
    cam = CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=90.0, mount_yaw_deg=90.0)
    np.testing.assert_allclose(_optical_axis_body(cam), [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(cam.body_R_cam @ [0.0, -1.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("tilt", [0.0, 45.0, 90.0])
def test_mount_roll_rotates_the_image_about_the_optical_axis(tilt: float) -> None:
    level = CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=tilt)
    rolled = level.with_mount(mount_roll_deg=25.0)
    np.testing.assert_allclose(_optical_axis_body(rolled), _optical_axis_body(level), atol=1e-15)
    right0 = level.body_R_cam @ [1.0, 0.0, 0.0]
    down0 = level.body_R_cam @ [0.0, 1.0, 0.0]
    right = rolled.body_R_cam @ [1.0, 0.0, 0.0]
    c, s = math.cos(math.radians(25.0)), math.sin(math.radians(25.0))
    np.testing.assert_allclose(right, c * right0 + s * down0, atol=1e-15)  # image-right -> down


def test_mount_roll_at_tilt_0_has_the_sense_of_a_body_roll() -> None:
    cam = CameraModel.from_hfov(640, 480, 60.0, tilt_down_deg=0.0)
    rolled = cam.with_mount(mount_roll_deg=12.0)
    np.testing.assert_allclose(rolled.body_R_cam, rot_x(math.radians(12.0)) @ cam.body_R_cam,
                               atol=1e-15)


# --------------------------------------------------------------------------------------------------
# Ray-ground intersection and the horizon cut
# --------------------------------------------------------------------------------------------------


def test_45_deg_tilt_in_55_deg_bank_optical_axis_is_24_deg_below_horizon() -> None:
    cam = CameraModel.default()  # 45 deg tilt, 60 deg HFOV
    R = nav_R_body_from_euler(math.radians(55.0), 0.0, 0.0)
    uv = _pixel_grid(cam, 8.0)
    hit = intersect_ground(cam.nav_rays_from_pixel(uv, R), (3.0, 4.0), 100.0, 600.0, 8.0)
    centre = intersect_ground(cam.nav_rays_from_pixel([cam.cx, cam.cy], R), (3.0, 4.0), 100.0)
    expected = math.degrees(math.asin(math.sin(math.radians(45.0)) * math.cos(math.radians(55.0))))
    assert expected == pytest.approx(23.93, abs=0.01)
    assert math.degrees(float(centre.depression_rad)) == pytest.approx(expected, abs=1e-9)
    assert bool(centre.valid)
    # Part of the image looks above the cut (the banked upper-left corner looks above the horizon).
    assert 0.05 < hit.valid.mean() < 0.95
    assert (np.degrees(hit.depression_rad) < 0.0).any()
    for arr in (hit.north_m, hit.east_m, hit.depression_rad):
        assert np.isfinite(arr).all()
    assert np.isinf(hit.slant_range_m[~hit.valid]).all()
    assert (hit.north_m[~hit.valid] == 3.0).all() and (hit.east_m[~hit.valid] == 4.0).all()
    ok = hit.valid
    assert (np.degrees(hit.depression_rad[ok]) >= 8.0).all()
    assert (hit.slant_range_m[ok] <= 600).all()
    slant = np.hypot(np.hypot(hit.north_m[ok] - 3.0, hit.east_m[ok] - 4.0), 100.0)
    np.testing.assert_allclose(slant, hit.slant_range_m[ok], rtol=1e-12)


def test_intersect_ground_cut_by_depression_and_range() -> None:
    dep = np.radians([90.0, 30.0, 8.5, 7.5, 0.0, -20.0])
    rays = np.stack([np.cos(dep), np.zeros_like(dep), np.sin(dep)], axis=-1)
    hit = intersect_ground(rays, (0.0, 0.0), 50.0, 600.0, 8.0)
    assert hit.valid.tolist() == [True, True, True, False, False, False]
    np.testing.assert_allclose(hit.north_m[:3], 50.0 / np.tan(dep[:3]), atol=1e-9)
    short = intersect_ground(rays, (0.0, 0.0), 50.0, 200.0, 8.0)  # 30 deg -> 100 m, 8.5 -> 338 m
    assert short.valid.tolist() == [True, True, False, False, False, False]
    assert np.isfinite(short.north_m).all()


@pytest.mark.parametrize("height", [0.0, -1.0, float("nan")])
def test_intersect_ground_rejects_bad_height(height: float) -> None:
    with pytest.raises(InputError, match="height"):
        intersect_ground([0.0, 0.0, 1.0], (0.0, 0.0), height)


# --------------------------------------------------------------------------------------------------
# Camera TOML
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cam", [
    CameraModel.default(),
    CameraModel(width=1280, height=720, fx=900.25, fy=901.5, cx=641.3, cy=355.7, k1=-0.21, k2=0.043,
                p1=1e-05, p2=-0.0003, k3=0.002, tilt_down_deg=62.5, mount_roll_deg=-1.5,
                mount_yaw_deg=3.0),
])
def test_camera_toml_round_trip(tmp_path: Path, cam: CameraModel) -> None:
    assert camera_from_toml(cam.to_toml()) == cam
    path = tmp_path / "cam.toml"
    path.write_text(cam.to_toml(), encoding="utf-8")
    assert load_camera(path) == cam


def test_camera_toml_hfov_form() -> None:
    cam = camera_from_toml("width = 640\nheight = 480\nhfov_deg = 60\ntilt_down_deg = 30\n")
    assert cam.hfov_deg == pytest.approx(60.0, abs=1e-12)
    assert cam.tilt_down_deg == 30.0 and cam.cx == 319.5
    shifted = camera_from_toml("width = 640\nheight = 480\nhfov_deg = 60\ncx = 300.0\n")
    assert shifted.cx == 300.0 and shifted.cy == 239.5  # an explicit principal point is kept


@pytest.mark.parametrize(("text", "needle"), [
    ("height = 480\nfx = 500.0\nfy = 500.0\n", "width"),
    ("width = 640\nheight = 480\nhfov_deg = 60\nfx = 500.0\n", "not both"),
    ("width = 640\nheight = 480\nfx = 'five hundred'\nfy = 500.0\n", "must be a number"),
    ("width = 640\nheight = 480\nfx = 500.0\nfy = 500.0\nfocal = 3\n", "unknown camera key"),
    ("width = 640\nheight = 480\nfx = 500.0\n", "fx and fy"),
    ("width = 640.5\nheight = 480\nhfov_deg = 60\n", "integers"),
    ("width = 640\nheight = 480\nhfov_deg = 60\ntilt_down_deg = 120\n", "tilt_down_deg"),
    ("width = 640\nheight = 480\nfx = -5.0\nfy = 500.0\n", "positive"),
    ("width = 640\nheight = \n", "not valid TOML"),
])
def test_bad_camera_toml_is_a_one_line_error_naming_the_file(
    tmp_path: Path, text: str, needle: str
) -> None:
    path = tmp_path / "bad_camera.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InputError) as err:
        load_camera(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert str(path) in msg
    assert needle in msg


@pytest.mark.parametrize("kind", ["missing", "directory"])
def test_unreadable_camera_file_is_a_one_line_error(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "nowhere.toml"
    if kind == "directory":
        path.mkdir()
    with pytest.raises(InputError) as err:
        load_camera(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg and "cannot read" in msg
