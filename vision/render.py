"""Reference views: what the camera would see of the map (flat ground), and the inverse warp.

:func:`render_reference_view` (paper §III, flat ground): take the camera's ground footprint box,
resample the map there with :meth:`GeoMap.ground_crop` at about the ground resolution the camera
sees, then warp that north-up crop into the camera with **one** ``cv2.warpPerspective`` through the
composed homography *undistorted camera pixel -> ground -> crop pixel* (``WARP_INVERSE_MAP``,
bilinear). The crop's validity is warped the same way with nearest neighbour (after a 3x3 erosion,
so a valid rendered pixel never blends in a black nodata neighbour) and ANDed with the horizon cut,
computed per pixel from the cached unit camera rays: a pixel is valid only if its ray points at
least ``min_depression_deg`` below the horizon and meets the ground within ``max_slant_range_m``
(on flat ground one threshold on the ray's down component, see :mod:`vision.footprint`).

Lens distortion: when the camera has distortion the rendered image is the **distorted** image the
real camera records. A per-camera cached grid holds, for every (distorted) pixel centre, its
undistorted pixel coordinates ``K @ undistort(K^-1 [u, v, 1])``; each render maps that grid through
the crop-from-image homography (numpy, float32) and samples the crop with one ``cv2.remap``
(bilinear; the validity with nearest). The crop is resampled once, there is no intermediate
undistorted image.

Terrain: with a non-flat :class:`vision.terrain.Terrain` the reference view is ray cast instead
(pixel -> ray -> first terrain point -> map texture, one ``cv2.remap`` of the crop) and
:func:`render_ground_view` projects every raster pixel's 3-D terrain point into the camera; the
camera's ``height_agl_m`` is then above the map's reference elevation. No terrain, or a
``FlatTerrain``, runs the flat code unchanged.

Invalid pixels (off map, map gaps, nodata, beyond the horizon cut) are black with ``valid`` False.
No NaN ever appears. Pixels use the OpenCV centre convention of :mod:`vision.camera`.

:func:`render_ground_view` goes the other way: it rectifies a camera image onto a north-up ground
raster (a :class:`~vision.maps.base.GroundRaster`) given the pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError
from vision.camera import CameraModel, GroundHit, intersect_ground
from vision.footprint import (
    border_rays,
    check_pose,
    cut_radius_m,
    cut_sine,
    footprint_bbox,
    grid_rays,
    ground_from_image_homography,
    image_from_ground_homography,
)
from vision.maps.base import GeoMap, GroundRaster
from vision.terrain import Terrain, intersect_ray_grid

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
ImageArray = NDArray[np.uint8]

MAX_AUTO_GSD_M = 4.0
"""Upper clamp of the automatic crop resolution (m/px)."""

_MAX_GROUND_VIEW_PX = 25_000_000
_FOOTPRINT_SAMPLES = 16
_KERNEL3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True, slots=True, eq=False)
class RenderedView:
    """A rendered reference view and everything needed to map its pixels back to the ground.

    ``image`` H×W×3 uint8 BGR and ``valid`` H×W bool (read-only) are in the camera's real
    (distorted) pixel grid. ``raster`` is the north-up ground crop that was warped (None when no
    valid ground is in view). ``crop_from_image`` is the 3x3 homography from **undistorted** camera
    pixels to crop pixels that was used (None when no raster); ``image_from_ground`` maps ground
    ``[north, east, 1]`` to undistorted pixels (see :mod:`vision.footprint`).
    """

    image: ImageArray
    valid: BoolArray
    raster: GroundRaster | None
    crop_from_image: FloatArray | None
    image_from_ground: FloatArray
    camera: CameraModel
    nav_R_body: FloatArray  # noqa: N815 (frame-carrying name, fbnav convention)
    camera_ne_m: tuple[float, float]
    height_agl_m: float
    max_slant_range_m: float
    min_depression_deg: float
    terrain: Terrain | None = None  # the ground model rendered over (None: flat ground)

    @property
    def valid_fraction(self) -> float:
        """Share of pixels with valid map imagery."""
        return float(self.valid.mean())

    @property
    def gsd_m(self) -> float | None:
        """Resolution (m/px) of the crop that was warped, None when nothing was rendered."""
        return None if self.raster is None else self.raster.gsd_m

    def ground_from_pixel(self, uv: ArrayLike) -> GroundHit:
        """Ground points of (distorted) pixels ``(..., 2)`` of this view, same horizon cut.

        With a terrain, the ray–terrain intersection (invalid points carry the camera's own
        position and an infinite slant range, as :func:`vision.camera.intersect_ground` does).
        """
        rays = self.camera.nav_rays_from_pixel(uv, self.nav_R_body)
        if self.terrain is None:
            return intersect_ground(rays, self.camera_ne_m, self.height_agl_m,
                                    self.max_slant_range_m, self.min_depression_deg)
        cn, ce = self.camera_ne_m
        hit = self.terrain.intersect_rays([cn, ce, -self.height_agl_m], rays,
                                          self.max_slant_range_m)
        depression = np.arctan2(rays[..., 2], np.hypot(rays[..., 0], rays[..., 1]))
        ok = hit.valid & (depression >= math.radians(self.min_depression_deg))
        return GroundHit(np.where(ok, hit.north_m, cn), np.where(ok, hit.east_m, ce),
                         np.where(ok, hit.range_m, np.inf), depression, ok)


# --------------------------------------------------------------------------------------------------
# Per-camera caches
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class _CameraGrid:
    """Cached per-camera arrays: unit camera rays of every pixel centre (H*W, 3) float32, and for
    distorted cameras the undistorted pixel coordinates of every pixel centre (H, W, 2) float32."""

    rays_cam: NDArray[np.float32]
    undist_uv: NDArray[np.float32] | None


@lru_cache(maxsize=8)
def _camera_grid(camera: CameraModel) -> _CameraGrid:
    uu, vv = np.meshgrid(np.arange(camera.width, dtype=float),
                         np.arange(camera.height, dtype=float))
    uv = np.stack([uu, vv], axis=-1)
    rays = camera.cam_ray_from_pixel(uv)
    rays_cam = np.ascontiguousarray(rays.reshape(-1, 3), dtype=np.float32)
    rays_cam.setflags(write=False)
    if not camera.has_distortion:
        return _CameraGrid(rays_cam, None)
    undist = np.stack([camera.fx * rays[..., 0] / rays[..., 2] + camera.cx,
                       camera.fy * rays[..., 1] / rays[..., 2] + camera.cy], axis=-1)
    undist_uv = np.ascontiguousarray(undist, dtype=np.float32)
    undist_uv.setflags(write=False)
    return _CameraGrid(rays_cam, undist_uv)


def horizon_mask(
    camera: CameraModel, nav_R_body: FloatArray, height_agl_m: float,
    max_slant_range_m: float, min_depression_deg: float,
) -> BoolArray:
    """H×W bool: True where the pixel's ray is inside the horizon cut (vectorised, cached rays)."""
    sin_cut = cut_sine(height_agl_m, max_slant_range_m, min_depression_deg)
    grid = _camera_grid(camera)
    down_of_cam = (np.asarray(nav_R_body, dtype=float) @ camera.body_R_cam)[2].astype(np.float32)
    down = grid.rays_cam @ down_of_cam
    return (down >= np.float32(sin_cut)).reshape(camera.height, camera.width)


def median_pixel_footprint_m(
    camera: CameraModel, nav_R_body: FloatArray, camera_ne_m: tuple[float, float],
    height_agl_m: float, max_slant_range_m: float, min_depression_deg: float, grid: int = 16,
) -> float | None:
    """Median over a ``grid x grid`` pixel lattice of ``sqrt(ground area of one pixel)`` in metres.

    Only pixels inside the horizon cut count (None if none). The area is the Jacobian determinant
    of the undistorted pixel -> ground homography (lens distortion ignored for this estimate).
    """
    sin_cut = cut_sine(height_agl_m, max_slant_range_m, min_depression_deg)
    uv, rays_cam = grid_rays(camera, grid)
    down = rays_cam @ (np.asarray(nav_R_body) @ camera.body_R_cam)[2]
    ok = down >= sin_cut
    if not ok.any():
        return None
    G = ground_from_image_homography(camera, nav_R_body, camera_ne_m, height_agl_m)
    und = rays_cam[ok] / rays_cam[ok, 2:3]
    pu = camera.fx * und[:, 0] + camera.cx
    pv = camera.fy * und[:, 1] + camera.cy
    w = G[2, 0] * pu + G[2, 1] * pv + G[2, 2]
    area = abs(float(np.linalg.det(G))) / w**3
    return float(np.median(np.sqrt(area)))


# --------------------------------------------------------------------------------------------------
# Camera view of the map
# --------------------------------------------------------------------------------------------------


def render_reference_view(
    geo_map: GeoMap,
    camera: CameraModel,
    nav_R_body: ArrayLike,
    camera_ne_m: tuple[float, float],
    height_agl_m: float,
    max_slant_range_m: float = 600.0,
    min_depression_deg: float = 8.0,
    gsd_m: float | None = None,
    terrain: Terrain | None = None,
) -> RenderedView:
    """The map as the camera would see it from this pose over flat ground (see module docstring).

    ``gsd_m`` is the crop resolution (m/px); default: the median ground footprint of a pixel,
    clamped to ``[geo_map.gsd_m, 4 m]`` (never finer than the map). ``terrain`` (a non-flat
    :class:`vision.terrain.Terrain`) renders over it instead: ``height_agl_m`` is then the
    camera's height above the map's reference elevation (see :func:`_render_over_terrain`); None
    or a ``FlatTerrain`` keeps the flat path (identical output).
    """
    if terrain is not None and not terrain.is_flat:
        return _render_over_terrain(geo_map, camera, nav_R_body, camera_ne_m, height_agl_m,
                                    max_slant_range_m, min_depression_deg, gsd_m, terrain)
    R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
    R = R.copy()  # kept in the view, read-only: never freeze the caller's array
    R.setflags(write=False)
    mask_cut = horizon_mask(camera, R, h, max_slant_range_m, min_depression_deg)
    H_img_ground = image_from_ground_homography(camera, R, ne, h)
    H_img_ground.setflags(write=False)
    shape = (camera.height, camera.width)

    def view(image: ImageArray, valid: BoolArray, raster: GroundRaster | None,
             crop_from_image: FloatArray | None) -> RenderedView:
        image.setflags(write=False)
        valid.setflags(write=False)
        return RenderedView(image, valid, raster, crop_from_image, H_img_ground, camera, R, ne, h,
                            float(max_slant_range_m), float(min_depression_deg))

    box = footprint_bbox(camera, R, ne, h, max_slant_range_m, min_depression_deg,
                         _FOOTPRINT_SAMPLES)
    if box is None or not mask_cut.any():
        return view(np.zeros((*shape, 3), np.uint8), np.zeros(shape, bool), None, None)
    if gsd_m is None:
        med = median_pixel_footprint_m(camera, R, ne, h, max_slant_range_m, min_depression_deg)
        gsd = max(geo_map.gsd_m, min(med if med is not None else geo_map.gsd_m, MAX_AUTO_GSD_M))
    else:
        if not (math.isfinite(gsd_m) and gsd_m > 0.0):
            raise InputError(f"render: gsd_m {gsd_m} must be positive")
        gsd = float(gsd_m)
    radius = cut_radius_m(h, cut_sine(h, max_slant_range_m, min_depression_deg))
    pad = 2.0 * gsd + radius * (1.0 - math.cos(math.pi / (4 * _FOOTPRINT_SAMPLES)))
    n0, n1, e0, e1 = box
    raster = geo_map.ground_crop(n0 - pad, n1 + pad, e0 - pad, e1 + pad, gsd)
    g = raster.gsd_m
    crop_from_ground = np.array([[0.0, 1.0 / g, -raster.east_min_m / g],
                                 [-1.0 / g, 0.0, raster.north_max_m / g],
                                 [0.0, 0.0, 1.0]])
    crop_from_image = crop_from_ground @ ground_from_image_homography(camera, R, ne, h)
    crop_from_image.setflags(write=False)
    crop_valid = cv2.erode(raster.valid.view(np.uint8), _KERNEL3, borderType=cv2.BORDER_CONSTANT,
                           borderValue=0)
    grid = _camera_grid(camera)
    if grid.undist_uv is None:
        size = (camera.width, camera.height)
        flags = cv2.WARP_INVERSE_MAP
        image = cv2.warpPerspective(raster.image, crop_from_image, size,
                                    flags=cv2.INTER_LINEAR | flags,
                                    borderMode=cv2.BORDER_CONSTANT)
        valid_u8 = cv2.warpPerspective(crop_valid, crop_from_image, size,
                                       flags=cv2.INTER_NEAREST | flags,
                                       borderMode=cv2.BORDER_CONSTANT)
    else:
        # Pixels whose undistorted ray points above the horizon map to garbage crop coordinates;
        # the horizon mask removes them below.
        crop_xy = cv2.perspectiveTransform(grid.undist_uv, crop_from_image)
        image = cv2.remap(raster.image, crop_xy, None, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT)
        valid_u8 = cv2.remap(crop_valid, crop_xy, None, cv2.INTER_NEAREST,
                             borderMode=cv2.BORDER_CONSTANT)
    valid_u8 = cv2.bitwise_and(valid_u8, mask_cut.view(np.uint8))
    rendered: ImageArray = np.asarray(cv2.bitwise_and(image, image, mask=valid_u8), np.uint8)
    return view(rendered, valid_u8.view(bool), raster, crop_from_image)


def _terrain_footprint(
    camera: CameraModel, R: FloatArray, ne: tuple[float, float], h: float, terrain: Terrain,
    max_slant_range_m: float, min_depression_deg: float, grid: int = 32,
) -> tuple[tuple[float, float, float, float] | None, float | None]:
    """Box ``(n0, n1, e0, e1)`` of the terrain points seen by a ``grid x grid`` pixel lattice
    (plus the image border) and the median pixel footprint ``range / (f sqrt(incidence))`` (m);
    ``(None, None)`` when no sampled pixel sees the ground."""
    _, rays_in = grid_rays(camera, grid)
    _, rays_border = border_rays(camera, 4 * grid)
    cam_rays = np.concatenate([rays_in, rays_border])
    cam_rays = cam_rays / np.linalg.norm(cam_rays, axis=1, keepdims=True)
    rays = cam_rays @ (R @ camera.body_R_cam).T
    hit = terrain.intersect_rays([ne[0], ne[1], -h], rays, max_slant_range_m)
    ok = hit.valid & (rays[:, 2] >= math.sin(math.radians(min_depression_deg)))
    if not ok.any():
        return None, None
    n, e = hit.north_m[ok], hit.east_m[ok]
    box = (float(n.min()), float(n.max()), float(e.min()), float(e.max()))
    inner = ok[: len(rays_in)]
    if not inner.any():
        inner = ok
    r = rays[: len(inner)][inner]
    gn, ge = terrain.gradient(hit.north_m[: len(inner)][inner], hit.east_m[: len(inner)][inner])
    inc = (r[:, 2] + gn * r[:, 0] + ge * r[:, 1]) / np.sqrt(1.0 + gn * gn + ge * ge)
    f = 0.5 * (camera.fx + camera.fy)
    rng_m = hit.range_m[: len(inner)][inner]
    return box, float(np.median(rng_m / (f * np.sqrt(np.clip(inc, 0.02, 1.0)))))


def _render_over_terrain(
    geo_map: GeoMap, camera: CameraModel, nav_R_body: ArrayLike, camera_ne_m: tuple[float, float],
    height_agl_m: float, max_slant_range_m: float, min_depression_deg: float,
    gsd_m: float | None, terrain: Terrain,
) -> RenderedView:
    """Reference view over a terrain: pixel -> ray -> terrain point -> map texture.

    Every (distorted) pixel centre's cached camera ray is rotated to NED and intersected with the
    terrain (:func:`vision.terrain.intersect_ray_grid`, first hit along the ray, so hills occlude);
    the crop of the map over the hits' box is sampled at the hit points with one ``cv2.remap``
    (bilinear; validity nearest after the same 3x3 erosion). A pixel is valid when its ray is at
    least ``min_depression_deg`` below the horizon, meets the known terrain within
    ``max_slant_range_m`` and lands on valid imagery. The view's ``crop_from_image`` is None (no
    homography relates image and crop) and ``image_from_ground`` is the flat-ground homography of
    the pose (an approximation); ``ground_from_pixel`` intersects the terrain.
    """
    R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
    cut_sine(h, max_slant_range_m, min_depression_deg)  # validates the cut parameters
    R = R.copy()
    R.setflags(write=False)
    H_img_ground = image_from_ground_homography(camera, R, ne, h)
    H_img_ground.setflags(write=False)
    shape = (camera.height, camera.width)
    grid = _camera_grid(camera)
    rays = grid.rays_cam.astype(np.float64) @ (R @ camera.body_R_cam).T
    hit = intersect_ray_grid(terrain, np.array([ne[0], ne[1], -h]), rays.reshape(*shape, 3),
                             max_slant_range_m)
    ok = hit.valid & (rays[:, 2].reshape(shape) >= math.sin(math.radians(min_depression_deg)))

    def view(image: ImageArray, valid: BoolArray, raster: GroundRaster | None) -> RenderedView:
        image.setflags(write=False)
        valid.setflags(write=False)
        return RenderedView(image, valid, raster, None, H_img_ground, camera, R, ne, h,
                            float(max_slant_range_m), float(min_depression_deg), terrain)

    if not ok.any():
        return view(np.zeros((*shape, 3), np.uint8), np.zeros(shape, bool), None)
    north, east = hit.north_m[ok], hit.east_m[ok]
    if gsd_m is None:
        _, med = _terrain_footprint(camera, R, ne, h, terrain, max_slant_range_m,
                                    min_depression_deg)
        gsd = max(geo_map.gsd_m, min(med if med is not None else geo_map.gsd_m, MAX_AUTO_GSD_M))
    else:
        if not (math.isfinite(gsd_m) and gsd_m > 0.0):
            raise InputError(f"render: gsd_m {gsd_m} must be positive")
        gsd = float(gsd_m)
    pad = 3.0 * gsd
    raster = geo_map.ground_crop(float(north.min()) - pad, float(north.max()) + pad,
                                 float(east.min()) - pad, float(east.max()) + pad, gsd)
    g = raster.gsd_m
    map_x = np.where(ok, (hit.east_m - raster.east_min_m) / g, -10.0).astype(np.float32)
    map_y = np.where(ok, (raster.north_max_m - hit.north_m) / g, -10.0).astype(np.float32)
    crop_valid = cv2.erode(raster.valid.view(np.uint8), _KERNEL3, borderType=cv2.BORDER_CONSTANT,
                           borderValue=0)
    image = cv2.remap(raster.image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    valid_u8 = cv2.remap(crop_valid, map_x, map_y, cv2.INTER_NEAREST,
                         borderMode=cv2.BORDER_CONSTANT)
    valid_u8 = cv2.bitwise_and(valid_u8, ok.view(np.uint8))
    rendered: ImageArray = np.asarray(cv2.bitwise_and(image, image, mask=valid_u8), np.uint8)
    return view(rendered, valid_u8.view(bool), raster)


# --------------------------------------------------------------------------------------------------
# Camera image onto the ground
# --------------------------------------------------------------------------------------------------


def _max_undistorted_r2(camera: CameraModel) -> float:
    """Largest squared normalised radius of the image outline after undistortion."""
    _, rays = border_rays(camera, 64)  # cached, z = 1
    return float(np.max(rays[:, 0] ** 2 + rays[:, 1] ** 2))


def render_ground_view(
    image: ImageArray,
    camera: CameraModel,
    nav_R_body: ArrayLike,
    camera_ne_m: tuple[float, float],
    height_agl_m: float,
    gsd_m: float | None = None,
    max_slant_range_m: float = 600.0,
    min_depression_deg: float = 8.0,
    image_valid: BoolArray | None = None,
    bounds_ne_m: tuple[float, float, float, float] | None = None,
    terrain: Terrain | None = None,
) -> GroundRaster:
    """Rectify a camera image (H×W×3 BGR or H×W grey uint8) onto a north-up ground raster.

    The raster covers the footprint box (intersected with ``bounds_ne_m`` = ``(north_min,
    north_max, east_min, east_max)`` if given) at ``gsd_m`` m/px (default: the median ground
    footprint of a pixel, at most 4 m). A raster pixel is valid when its ground point lies inside
    the horizon cut, in front of the camera, inside the image and (if given) on ``image_valid``
    (eroded by one pixel so bilinear sampling never mixes in invalid pixels). Distortion: the
    ground grid is projected to undistorted pixels by homography, distorted with the lens model and
    sampled with ``cv2.remap``; without distortion one ``cv2.warpPerspective``. When no valid ground
    is in view, returns a 1×1 invalid raster at the nadir.

    ``terrain`` (non-flat): each raster pixel's ground point is lifted to its terrain height and
    projected into the camera with the full lens model (``height_agl_m`` above the map's reference
    elevation); valid also needs a known height, the depression and slant-range cut on the 3-D
    point. Occlusion is not tested (a point hidden behind a hill takes the hill's colour).
    """
    if terrain is not None and not terrain.is_flat:
        return _ground_view_over_terrain(image, camera, nav_R_body, camera_ne_m, height_agl_m,
                                         gsd_m, max_slant_range_m, min_depression_deg,
                                         image_valid, bounds_ne_m, terrain)
    R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
    img = _check_camera_image(image, camera, image_valid)
    sin_cut = cut_sine(h, max_slant_range_m, min_depression_deg)
    if gsd_m is not None and not (math.isfinite(gsd_m) and gsd_m > 0.0):
        raise InputError(f"ground view: gsd_m {gsd_m} must be positive")
    box = footprint_bbox(camera, R, ne, h, max_slant_range_m, min_depression_deg,
                         _FOOTPRINT_SAMPLES)
    if box is not None and bounds_ne_m is not None:
        b = bounds_ne_m
        box = (max(box[0], b[0]), min(box[1], b[1]), max(box[2], b[2]), min(box[3], b[3]))
        if box[0] >= box[1] or box[2] >= box[3]:
            box = None
    gsd = gsd_m
    if gsd is None:
        med = median_pixel_footprint_m(camera, R, ne, h, max_slant_range_m, min_depression_deg)
        gsd = min(med, MAX_AUTO_GSD_M) if med is not None else 1.0
    if box is None:
        return GroundRaster(np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1), bool), ne[0], ne[1],
                            gsd)
    n0, n1, e0, e1 = box
    width = int(math.ceil((e1 - e0) / gsd)) + 1
    height = int(math.ceil((n1 - n0) / gsd)) + 1
    if width * height > _MAX_GROUND_VIEW_PX:
        raise InputError(f"ground view of {width}x{height} px at {gsd} m/px is too large; "
                         "use a coarser gsd_m")
    raster_box = GroundRaster(np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), bool), n1, e0, gsd)
    image_from_crop = image_from_ground_homography(camera, R, ne, h) @ raster_box.ne_from_pixel_h
    # Raster-grid quantities that are cheap by broadcasting: depth (linear) and the cut disc.
    ii = np.arange(width, dtype=np.float64)[None, :]
    jj = np.arange(height, dtype=np.float64)[:, None]
    depth = image_from_crop[2, 0] * ii + image_from_crop[2, 1] * jj + image_from_crop[2, 2]
    radius = cut_radius_m(h, sin_cut)
    dn = (n1 - jj * gsd) - ne[0]
    de = (e0 + ii * gsd) - ne[1]
    ok = (depth > 1e-9) & (dn * dn + de * de <= radius * radius)
    in_img: ImageArray
    if image_valid is None:
        in_img = np.full(img.shape[:2], 255, np.uint8)
    else:
        in_img = np.asarray(cv2.erode(np.asarray(image_valid, dtype=np.uint8) * 255, _KERNEL3,
                                      borderType=cv2.BORDER_CONSTANT, borderValue=255), np.uint8)
    size = (width, height)
    if not camera.has_distortion:
        flags = cv2.WARP_INVERSE_MAP
        out = cv2.warpPerspective(img, image_from_crop, size, flags=cv2.INTER_LINEAR | flags,
                                  borderMode=cv2.BORDER_REPLICATE)
        m = cv2.warpPerspective(in_img, image_from_crop, size, flags=cv2.INTER_NEAREST | flags,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    else:
        map_x, map_y, inside_fold = _distorted_maps(camera, image_from_crop, width, height)
        ok &= inside_fold
        out = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        m = cv2.remap(in_img, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=0)
    valid = ok & (m > 0)
    out = np.asarray(out, dtype=np.uint8) * valid[..., None].view(np.uint8)
    return GroundRaster(out, valid, n1, e0, gsd)


def _ground_view_over_terrain(
    image: ImageArray, camera: CameraModel, nav_R_body: ArrayLike,
    camera_ne_m: tuple[float, float], height_agl_m: float, gsd_m: float | None,
    max_slant_range_m: float, min_depression_deg: float, image_valid: BoolArray | None,
    bounds_ne_m: tuple[float, float, float, float] | None, terrain: Terrain,
) -> GroundRaster:
    """:func:`render_ground_view` over a terrain (see its docstring)."""
    R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
    img = _check_camera_image(image, camera, image_valid)
    cut_sine(h, max_slant_range_m, min_depression_deg)  # validates the cut parameters
    if gsd_m is not None and not (math.isfinite(gsd_m) and gsd_m > 0.0):
        raise InputError(f"ground view: gsd_m {gsd_m} must be positive")
    box, med = _terrain_footprint(camera, R, ne, h, terrain, max_slant_range_m,
                                  min_depression_deg)
    gsd = gsd_m if gsd_m is not None else (min(med, MAX_AUTO_GSD_M) if med is not None else 1.0)
    if box is not None:
        pad = 3.0 * gsd
        box = (box[0] - pad, box[1] + pad, box[2] - pad, box[3] + pad)
        if bounds_ne_m is not None:
            b = bounds_ne_m
            box = (max(box[0], b[0]), min(box[1], b[1]), max(box[2], b[2]), min(box[3], b[3]))
            if box[0] >= box[1] or box[2] >= box[3]:
                box = None
    if box is None:
        return GroundRaster(np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1), bool), ne[0], ne[1],
                            gsd)
    n0, n1, e0, e1 = box
    width = int(math.ceil((e1 - e0) / gsd)) + 1
    height = int(math.ceil((n1 - n0) / gsd)) + 1
    if width * height > _MAX_GROUND_VIEW_PX:
        raise InputError(f"ground view of {width}x{height} px at {gsd} m/px is too large; "
                         "use a coarser gsd_m")
    north = (n1 - np.arange(height, dtype=float) * gsd)[:, None] * np.ones((1, width))
    east = (e0 + np.arange(width, dtype=float) * gsd)[None, :] * np.ones((height, 1))
    up = terrain.height_above_reference_m(north, east)
    known = np.isfinite(up)
    p_nav = np.stack([north - ne[0], east - ne[1], h - np.where(known, up, 0.0)], axis=-1)
    slant = np.linalg.norm(p_nav, axis=-1)
    depression = np.arctan2(p_nav[..., 2], np.hypot(p_nav[..., 0], p_nav[..., 1]))
    uv, in_view = camera.pixel_from_cam_point(p_nav @ (R @ camera.body_R_cam))
    ok = (known & in_view & (slant <= max_slant_range_m)
          & (depression >= math.radians(min_depression_deg)))
    map_x = np.where(ok, uv[..., 0], -10.0).astype(np.float32)
    map_y = np.where(ok, uv[..., 1], -10.0).astype(np.float32)
    if image_valid is None:
        in_img = np.full(img.shape[:2], 255, np.uint8)
    else:
        in_img = np.asarray(cv2.erode(np.asarray(image_valid, dtype=np.uint8) * 255, _KERNEL3,
                                      borderType=cv2.BORDER_CONSTANT, borderValue=255), np.uint8)
    out = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    m = cv2.remap(in_img, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=0)
    valid = ok & (m > 0)
    out = np.asarray(out, dtype=np.uint8) * valid[..., None].view(np.uint8)
    return GroundRaster(out, valid, n1, e0, gsd)


def _distorted_maps(
    camera: CameraModel, image_from_crop: FloatArray, width: int, height: int
) -> tuple[NDArray[np.float32], NDArray[np.float32], BoolArray]:
    """Distorted pixel coordinates of every raster pixel, and where the lens model is one-to-one."""
    ii, jj = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    H = image_from_crop
    w = H[2, 0] * ii + H[2, 1] * jj + H[2, 2]
    w = np.where(w > 1e-9, w, 1.0)
    x = ((H[0, 0] * ii + H[0, 1] * jj + H[0, 2]) / w - camera.cx) / camera.fx
    y = ((H[1, 0] * ii + H[1, 1] * jj + H[1, 2]) / w - camera.cy) / camera.fy
    r2 = x * x + y * y
    inside_fold = r2 <= 1.02 * _max_undistorted_r2(camera)
    x = np.where(inside_fold, x, 0.0)
    y = np.where(inside_fold, y, 0.0)
    radial = 1.0 + r2 * (camera.k1 + r2 * (camera.k2 + r2 * camera.k3))
    xd = x * radial + 2.0 * camera.p1 * x * y + camera.p2 * (r2 + 2.0 * x * x)
    yd = y * radial + camera.p1 * (r2 + 2.0 * y * y) + 2.0 * camera.p2 * x * y
    map_x = (camera.fx * xd + camera.cx).astype(np.float32)
    map_y = (camera.fy * yd + camera.cy).astype(np.float32)
    return map_x, map_y, inside_fold


def _check_camera_image(
    image: ImageArray, camera: CameraModel, image_valid: BoolArray | None
) -> ImageArray:
    """The image as H×W×3 uint8 BGR, or a one-line InputError naming the mismatch."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise InputError(f"ground view: image must be H×W×3 or H×W uint8, got {img.dtype} "
                         f"{img.shape}")
    if img.shape[:2] != (camera.height, camera.width):
        raise InputError(f"ground view: image is {img.shape[1]}x{img.shape[0]}, camera is "
                         f"{camera.width}x{camera.height}")
    if image_valid is not None and np.asarray(image_valid).shape != img.shape[:2]:
        raise InputError(f"ground view: image_valid shape {np.asarray(image_valid).shape} differs "
                         f"from the image {img.shape[:2]}")
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img, np.uint8)


# --------------------------------------------------------------------------------------------------
# Terrain-flattened camera view (what a flat-ground matcher can register)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class FlattenedView:
    """A camera image re-rendered as if the ground were flat, at a pose (see
    :func:`flatten_terrain_view`). ``image``/``valid`` are in the same camera's pixel grid;
    ``height_agl_m`` is the virtual camera's height above the virtual flat ground (give it to a
    flat-ground localiser as the prior height); :meth:`real_from_virtual` maps virtual pixels
    back to pixels of the real image (NaN where the terrain point is unknown or behind)."""

    image: ImageArray
    valid: BoolArray
    height_agl_m: float
    plane_up_m: float
    camera: CameraModel
    nav_R_body: FloatArray  # noqa: N815
    camera_ne_m: tuple[float, float]
    camera_height_m: float
    terrain: Terrain

    def real_from_virtual(self, uv: ArrayLike) -> FloatArray:
        """Real-image pixels ``(..., 2)`` of virtual pixels ``(..., 2)`` (NaN where undefined)."""
        cam, R, (cn, ce) = self.camera, self.nav_R_body, self.camera_ne_m
        rays = cam.nav_rays_from_pixel(np.asarray(uv, dtype=float), R)
        down = rays[..., 2]
        ok = down > 1e-6
        s = np.where(ok, self.height_agl_m / np.where(ok, down, 1.0), 0.0)
        north, east = cn + s * rays[..., 0], ce + s * rays[..., 1]
        up = self.terrain.height_above_reference_m(north, east)
        ok &= np.isfinite(up)
        p = np.stack([north - cn, east - ce, self.camera_height_m - np.where(ok, up, 0.0)], -1)
        px, _ = cam.pixel_from_cam_point(p @ (R @ cam.body_R_cam))
        z_ok = np.isfinite(px).all(axis=-1)
        return np.where((ok & z_ok)[..., None], px, np.nan)


def flatten_terrain_view(
    image: ImageArray, camera: CameraModel, nav_R_body: ArrayLike,
    camera_ne_m: tuple[float, float], height_agl_m: float, terrain: Terrain,
    image_valid: BoolArray | None = None, max_slant_range_m: float = 600.0,
    min_depression_deg: float = 8.0,
) -> FlattenedView:
    """Warp a camera image taken over ``terrain`` into the view the same camera would have over
    **flat** ground, at the pose ``(nav_R_body, camera_ne_m, height_agl_m)`` (``height_agl_m``
    above the map's reference elevation; typically the localiser's prior).

    The virtual flat ground lies at the terrain height ``plane_up_m`` where the optical axis meets
    the terrain (so the virtual height is the clearance there); each virtual pixel's ray meets it
    at ``(north, east)``, whose **terrain** point is projected into the real camera and sampled
    (bilinear, one ``cv2.remap``). A map feature at ``(north, east)`` then appears in the virtual
    view where a flat-ground matcher expects it, up to the prior's pose error — so an unmodified
    flat-ground localiser can register it; :meth:`FlattenedView.real_from_virtual` turns its
    matched pixels back into real-image pixels for :func:`vision.terrain_solve.terrain_fix`.
    Occlusion is not modelled (smooth terrain).
    """
    R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
    img = _check_camera_image(image, camera, image_valid)
    axis = camera.nav_rays_from_pixel(np.array([camera.cx, camera.cy]), R)
    hit = terrain.intersect_rays([ne[0], ne[1], -h], axis, max_slant_range_m)
    if hit.valid:
        plane = float(-hit.points_ned[2])
    else:
        under = terrain.height_above_reference_m(ne[0], ne[1])
        plane = float(under) if np.isfinite(under) else 0.0
    h_v = h - plane
    if not h_v > 1.0:
        raise InputError(f"flatten view: the camera is {h_v:.1f} m above the terrain at its "
                         "optical axis")
    view = FlattenedView(np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), bool), h_v, plane,
                         camera, R.copy(), ne, h, terrain)
    uu, vv = np.meshgrid(np.arange(camera.width, dtype=float),
                         np.arange(camera.height, dtype=float))
    real = view.real_from_virtual(np.stack([uu, vv], axis=-1))
    rays = camera.nav_rays_from_pixel(np.stack([uu, vv], axis=-1), R)
    cut = rays[..., 2] >= cut_sine(h_v, max_slant_range_m, min_depression_deg)
    ok = cut & np.isfinite(real).all(axis=-1)
    map_x = np.where(ok, real[..., 0], -10.0).astype(np.float32)
    map_y = np.where(ok, real[..., 1], -10.0).astype(np.float32)
    out = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    src_valid = (np.full(img.shape[:2], 255, np.uint8) if image_valid is None
                 else np.asarray(image_valid, dtype=np.uint8) * 255)
    m = cv2.remap(src_valid, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=0)
    valid = ok & (m > 0)
    out = np.asarray(out, np.uint8) * valid[..., None].view(np.uint8)
    return FlattenedView(out, valid, h_v, plane, camera, view.nav_R_body, ne, h, terrain)
