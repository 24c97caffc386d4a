"""The camera's ground footprint on flat ground, and the ground <-> image homographies.

Frames and units: ground points are ``(north_m, east_m)`` in the map's local NED frame on the flat
ground plane (``down = 0``); the camera is ``height_agl_m`` metres above it at ``camera_ne_m``;
``nav_R_body`` is the body (FRD) attitude in NED; pixels follow :mod:`vision.camera` (OpenCV
camera frame, origin at the centre of the top-left pixel).

The horizon cut (as :func:`vision.camera.intersect_ground`): a ray is valid when it points at least
``min_depression_deg`` below the horizon **and** meets the ground within ``max_slant_range_m``.
On flat ground both conditions are one depression threshold,
``sin(cut) = max(sin(min_depression), height / max_slant_range)``, so the valid ground is the disc
of radius ``height / tan(cut)`` around the camera's nadir, intersected with what the image sees.

The homographies ignore lens distortion: they map ground points to **undistorted** pixels (the
pixel an ideal pinhole with the same ``K`` would see). Footprints and valid fractions do account
for distortion, because they start from real (distorted) pixels and use
:meth:`~vision.camera.CameraModel.cam_ray_from_pixel`.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError
from vision.camera import CameraModel
from vision.maps.base import GeoMap

FloatArray = NDArray[np.float64]

_EMPTY = np.zeros((0, 2))
_EMPTY.setflags(write=False)
_EYE3 = np.eye(3)


# --------------------------------------------------------------------------------------------------
# Input checks and the horizon cut
# --------------------------------------------------------------------------------------------------


def check_pose(
    nav_R_body: ArrayLike, camera_ne_m: tuple[float, float], height_agl_m: float
) -> tuple[FloatArray, tuple[float, float], float]:
    """Validated ``(nav_R_body 3x3, (north, east), height)`` or a one-line :class:`InputError`."""
    R = np.asarray(nav_R_body, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"nav_R_body must be a finite 3x3 matrix, got shape {R.shape}")
    if float(np.abs(R @ R.T - _EYE3).max()) > 1e-6 or np.linalg.det(R) < 0.0:
        raise InputError("nav_R_body is not a rotation matrix (not orthonormal or det != +1)")
    try:
        ne = (float(camera_ne_m[0]), float(camera_ne_m[1]))
    except (TypeError, IndexError, ValueError):
        raise InputError(f"camera_ne_m {camera_ne_m!r} must be a (north, east) pair") from None
    if not (math.isfinite(ne[0]) and math.isfinite(ne[1])):
        raise InputError(f"camera position {ne} m is not finite")
    if not (math.isfinite(height_agl_m) and height_agl_m > 0.0):
        raise InputError(f"height above ground {height_agl_m} m must be positive")
    return R, ne, float(height_agl_m)


def cut_sine(height_agl_m: float, max_slant_range_m: float, min_depression_deg: float) -> float:
    """Sine of the effective depression cut (>= 1 means no ray is valid).

    A unit NED ray ``r`` is valid exactly when ``r_down >= cut_sine``.
    """
    if not (math.isfinite(max_slant_range_m) and max_slant_range_m > 0.0):
        raise InputError(f"max_slant_range_m {max_slant_range_m} must be positive")
    if not (math.isfinite(min_depression_deg) and 0.0 < min_depression_deg < 90.0):
        raise InputError(f"min_depression_deg {min_depression_deg} must be in (0, 90)")
    return max(math.sin(math.radians(min_depression_deg)), height_agl_m / max_slant_range_m)


def cut_radius_m(height_agl_m: float, sin_cut: float) -> float:
    """Horizontal radius (m) of the valid ground disc for a cut sine below 1."""
    cos_cut = math.sqrt(max(1.0 - sin_cut * sin_cut, 0.0))
    return height_agl_m * cos_cut / sin_cut


# --------------------------------------------------------------------------------------------------
# Homographies
# --------------------------------------------------------------------------------------------------


def image_from_ground_homography(
    camera: CameraModel,
    nav_R_body: ArrayLike,
    camera_ne_m: tuple[float, float],
    height_agl_m: float,
) -> FloatArray:
    """3x3 ``H`` with ``[u, v, 1] ~ H @ [north, east, 1]`` (undistorted pixels; distortion ignored).

    Scaled so that the third homogeneous coordinate of ``H @ [n, e, 1]`` is the ground point's
    depth along the optical axis in metres: positive for points in front of the camera.
    """
    R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
    cam_R_nav = (R @ camera.body_R_cam).T
    T = np.array([[1.0, 0.0, -ne[0]], [0.0, 1.0, -ne[1]], [0.0, 0.0, h]])
    return camera.K @ cam_R_nav @ T


def ground_from_image_homography(
    camera: CameraModel,
    nav_R_body: ArrayLike,
    camera_ne_m: tuple[float, float],
    height_agl_m: float,
) -> FloatArray:
    """Inverse of :func:`image_from_ground_homography`: undistorted pixel -> ground ``(n, e)``.

    The third homogeneous coordinate of ``H @ [u, v, 1]`` is positive exactly for pixels whose ray
    points below the horizon; other pixels have no ground point (the result is on the far side).
    """
    R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
    nav_R_cam = R @ camera.body_R_cam
    T_inv = np.array([[1.0, 0.0, ne[0] / h], [0.0, 1.0, ne[1] / h], [0.0, 0.0, 1.0 / h]])
    return T_inv @ nav_R_cam @ np.linalg.inv(camera.K)


# --------------------------------------------------------------------------------------------------
# Cached per-camera sample rays
# --------------------------------------------------------------------------------------------------


@lru_cache(maxsize=32)
def border_rays(camera: CameraModel, samples_per_edge: int) -> tuple[FloatArray, FloatArray]:
    """Image outline (outer pixel edges, TL -> TR -> BR -> BL) and its camera rays with z = 1.

    Returns ``(uv (4n, 2), rays_cam (4n, 3))``, read-only and cached per camera.
    """
    n = samples_per_edge
    t = np.arange(n) / n
    w, h = float(camera.width), float(camera.height)
    lo = -0.5
    top = np.stack([lo + t * w, np.full(n, lo)], axis=-1)
    right = np.stack([np.full(n, lo + w), lo + t * h], axis=-1)
    bottom = np.stack([lo + w - t * w, np.full(n, lo + h)], axis=-1)
    left = np.stack([np.full(n, lo), lo + h - t * h], axis=-1)
    uv = np.concatenate([top, right, bottom, left])
    rays = camera.cam_ray_from_pixel(uv)
    rays = rays / rays[:, 2:3]
    uv.setflags(write=False)
    rays.setflags(write=False)
    return uv, rays


@lru_cache(maxsize=32)
def grid_rays(camera: CameraModel, grid: int) -> tuple[FloatArray, FloatArray]:
    """A ``grid x grid`` lattice of pixel centres spread over the image and their unit camera rays.

    Returns ``(uv (grid*grid, 2), rays_cam (grid*grid, 3))``, read-only and cached per camera.
    """
    if grid < 2:
        raise InputError(f"grid {grid} must be at least 2")
    u = (np.arange(grid) + 0.5) * camera.width / grid - 0.5
    v = (np.arange(grid) + 0.5) * camera.height / grid - 0.5
    uu, vv = np.meshgrid(u, v)
    uv = np.stack([uu.ravel(), vv.ravel()], axis=-1)
    rays = camera.cam_ray_from_pixel(uv)
    uv.setflags(write=False)
    rays.setflags(write=False)
    return uv, rays


# --------------------------------------------------------------------------------------------------
# Footprint
# --------------------------------------------------------------------------------------------------


def footprint_polygon(
    camera: CameraModel,
    nav_R_body: ArrayLike,
    camera_ne_m: tuple[float, float],
    height_agl_m: float,
    max_slant_range_m: float = 600.0,
    min_depression_deg: float = 8.0,
    samples_per_edge: int = 16,
) -> FloatArray:
    """Ground outline ``(N, 2)`` as (north, east) metres of the valid part of the image.

    The image outline (outer pixel edges, ``samples_per_edge`` points per edge) is walked in order
    TL -> TR -> BR -> BL; stretches beyond the horizon cut are replaced by the arc of the cut
    circle (radius ``height / tan(cut)`` around the nadir) between the exit and re-entry points,
    found by bisection along the outline. Looking from above, the outline always runs with
    increasing ``atan2(east, north)`` (ground seen from above keeps the image's orientation).
    Returns an empty ``(0, 2)`` array when no part of the image sees valid ground; when the whole
    cut disc lies inside the image, the disc itself. Slivers of valid ground thinner than the
    outline's sample spacing can be missed.
    """
    if samples_per_edge < 2:
        raise InputError(f"samples_per_edge {samples_per_edge} must be at least 2")
    R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
    sin_cut = cut_sine(h, max_slant_range_m, min_depression_deg)
    if sin_cut >= 1.0:
        return _EMPTY
    radius = cut_radius_m(h, sin_cut)
    nav_R_cam = R @ camera.body_R_cam
    _, rays = border_rays(camera, samples_per_edge)  # camera frame, z = 1, not unit
    nav = rays @ nav_R_cam.T
    ok = nav[:, 2] >= sin_cut * np.linalg.norm(nav, axis=1)
    n_circle = 4 * samples_per_edge
    if not ok.any():
        nadir_cam = nav_R_cam[2]  # nav down (0, 0, 1) in the camera frame
        _, inside = camera.pixel_from_cam_point(nadir_cam)
        if not bool(inside):
            return _EMPTY
        around = np.arange(n_circle) * (2.0 * math.pi / n_circle)
        return np.stack([ne[0] + radius * np.cos(around), ne[1] + radius * np.sin(around)], axis=-1)
    if ok.all():
        s = h / nav[:, 2]
        return np.stack([ne[0] + s * nav[:, 0], ne[1] + s * nav[:, 1]], axis=-1)

    start = int(np.argmax(ok))  # walk from a valid sample so every exit has its later entry
    order = np.roll(np.arange(len(ok)), -start)
    rays, nav, ok = rays[order], nav[order], ok[order]
    nxt = np.roll(np.arange(len(ok)), -1)
    change = np.flatnonzero(ok != ok[nxt])
    cross_az = _crossing_azimuths(rays[change], rays[nxt[change]], ok[change], nav_R_cam, sin_cut)
    step = 2.0 * math.pi / n_circle
    points: list[FloatArray] = []
    exit_az = 0.0
    k = 0
    for i in range(len(ok)):
        if ok[i]:
            t = h / nav[i, 2]
            points.append(np.array([[ne[0] + t * nav[i, 0], ne[1] + t * nav[i, 1]]]))
        if k < len(change) and change[k] == i:
            az = float(cross_az[k])
            if ok[i]:  # leaving the valid region
                exit_az = az
            else:  # re-entering: the cut arc from the exit to here, then the entry point
                sweep = (az - exit_az) % (2.0 * math.pi)
                if sweep > 2.0 * math.pi - 1e-6:  # a grazing crossing: exit == entry up to noise
                    sweep = 0.0
                m = max(int(math.ceil(sweep / step)) - 1, 0)
                arc = exit_az + sweep * np.arange(1, m + 1) / (m + 1)
                points.append(np.stack([np.cos(arc), np.sin(arc)], axis=-1) * radius + ne)
            points.append(np.array([[ne[0] + radius * math.cos(az),
                                     ne[1] + radius * math.sin(az)]]))
            k += 1
    return np.concatenate(points)


def _crossing_azimuths(
    a: FloatArray, b: FloatArray, a_ok: NDArray[np.bool_], nav_R_cam: FloatArray, sin_cut: float
) -> FloatArray:
    """Ground azimuths ``atan2(east, north)`` where the outline segment ``a -> b`` crosses the cut.

    ``a``, ``b`` are camera rays (z = 1); the segment is straight in the undistorted image plane
    (between outline samples the outline is approximated by that chord). Bisection: 32 halvings
    leave the crossing within 2**-32 of a chord.
    """
    good = np.where(a_ok[:, None], a, b)
    bad = np.where(a_ok[:, None], b, a)
    for _ in range(32):
        mid = 0.5 * (good + bad)
        nav = mid @ nav_R_cam.T
        m_ok = (nav[:, 2] >= sin_cut * np.linalg.norm(nav, axis=1))[:, None]
        good = np.where(m_ok, mid, good)
        bad = np.where(m_ok, bad, mid)
    nav = good @ nav_R_cam.T
    return np.arctan2(nav[:, 1], nav[:, 0])


def footprint_bbox(
    camera: CameraModel,
    nav_R_body: ArrayLike,
    camera_ne_m: tuple[float, float],
    height_agl_m: float,
    max_slant_range_m: float = 600.0,
    min_depression_deg: float = 8.0,
    samples_per_edge: int = 16,
) -> tuple[float, float, float, float] | None:
    """``(north_min, north_max, east_min, east_max)`` metres of :func:`footprint_polygon`, or None.

    The box of the sampled outline: arcs of the cut circle bulge outside it by at most
    ``radius * (1 - cos(pi / (4 * samples_per_edge)))``; pad the box if that matters.
    """
    poly = footprint_polygon(camera, nav_R_body, camera_ne_m, height_agl_m, max_slant_range_m,
                             min_depression_deg, samples_per_edge)
    if len(poly) == 0:
        return None
    return (float(poly[:, 0].min()), float(poly[:, 0].max()),
            float(poly[:, 1].min()), float(poly[:, 1].max()))


def footprint_valid_fraction(
    geo_map: GeoMap,
    camera: CameraModel,
    nav_R_body: ArrayLike,
    camera_ne_m: tuple[float, float],
    height_agl_m: float,
    max_slant_range_m: float = 600.0,
    min_depression_deg: float = 8.0,
    grid: int = 24,
) -> float:
    """Share (0..1) of the footprint on valid map imagery, sampled as ``grid x grid`` image pixels.

    Only pixels whose rays meet the ground inside the horizon cut count (the fraction is over those,
    weighted per image pixel, not per square metre); 0.0 when no pixel does. A point is on valid
    imagery when ``geo_map.valid_at_ne`` says so (off map, gaps and nodata are not).
    """
    R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
    sin_cut = cut_sine(h, max_slant_range_m, min_depression_deg)
    if sin_cut >= 1.0:
        return 0.0
    _, rays_cam = grid_rays(camera, grid)
    nav = rays_cam @ (R @ camera.body_R_cam).T
    hit = nav[:, 2] >= sin_cut
    n_hit = int(np.count_nonzero(hit))
    if n_hit == 0:
        return 0.0
    nav = nav[hit]
    s = h / nav[:, 2]
    pts = np.stack([ne[0] + s * nav[:, 0], ne[1] + s * nav[:, 1]], axis=-1)
    n0, n1, e0, e1 = geo_map.bounds_ne
    inside = (pts[:, 0] >= n0) & (pts[:, 0] <= n1) & (pts[:, 1] >= e0) & (pts[:, 1] <= e1)
    if not inside.any():
        return 0.0
    return float(np.count_nonzero(geo_map.valid_at_ne(pts[inside]))) / n_hit
