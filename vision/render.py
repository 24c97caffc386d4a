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

Terrain (code in :mod:`vision.render_terrain`): with a non-flat :class:`vision.terrain.Terrain`
the reference view is ray cast instead (pixel -> ray -> first terrain point -> map texture, one
``cv2.remap`` of the crop) and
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
from typing import TYPE_CHECKING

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
from vision.terrain import Terrain

if TYPE_CHECKING:  # importable from here (module __getattr__ below; no import cycle at run time)
    from vision.render_terrain import FlattenedView, flatten_terrain_view  # noqa: F401

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
ImageArray = NDArray[np.uint8]

MAX_AUTO_GSD_M = 4.0
"""Upper clamp of the automatic crop resolution (m/px)."""

_MAX_GROUND_VIEW_PX = 25_000_000


def _ground_view_size(box: tuple[float, float, float, float], gsd_m: float) -> tuple[int, int]:
    """``(width, height)`` px of a north-up ground view of ``box`` = (n0, n1, e0, e1) m at
    ``gsd_m``; a one-line InputError beyond :data:`_MAX_GROUND_VIEW_PX`."""
    n0, n1, e0, e1 = box
    width = int(math.ceil((e1 - e0) / gsd_m)) + 1
    height = int(math.ceil((n1 - n0) / gsd_m)) + 1
    if width * height > _MAX_GROUND_VIEW_PX:
        raise InputError(f"ground view of {width}x{height} px at {gsd_m} m/px is too large; "
                         "use a coarser gsd_m")
    return width, height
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
    camera's height above the map's reference elevation (see :mod:`vision.render_terrain`); None
    or a ``FlatTerrain`` keeps the flat path (identical output).
    """
    if terrain is not None and not terrain.is_flat:
        from vision.render_terrain import render_over_terrain  # noqa: PLC0415 (cycle)

        return render_over_terrain(geo_map, camera, nav_R_body, camera_ne_m, height_agl_m,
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
        from vision.render_terrain import ground_view_over_terrain  # noqa: PLC0415 (cycle)

        return ground_view_over_terrain(image, camera, nav_R_body, camera_ne_m, height_agl_m,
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
    width, height = _ground_view_size(box, gsd)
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


_TERRAIN_NAMES = ("FlattenedView", "flatten_terrain_view")


def __getattr__(name: str) -> object:
    """The terrain-flattened view lives in :mod:`vision.render_terrain`; importable from here."""
    if name in _TERRAIN_NAMES:
        from vision import render_terrain  # noqa: PLC0415 (cycle)

        return getattr(render_terrain, name)
    raise AttributeError(f"module 'vision.render' has no attribute {name!r}")
