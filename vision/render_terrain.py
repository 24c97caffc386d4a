"""Rendering over a terrain (:mod:`vision.terrain`): ray-cast reference views, camera images onto
the 3-D ground, and the DEM-flattened camera view a flat-ground matcher can register.

Split from :mod:`vision.render` (which dispatches here when given a non-flat terrain and
re-exports :class:`FlattenedView` and :func:`flatten_terrain_view`). Frames and units as there and
in ``docs/terrain.md``: positions in the map's NED frame (m), ``height_agl_m`` the camera's height
above the map's **reference elevation**, pixels in the OpenCV centre convention of the real
(distorted) camera.

* :func:`render_over_terrain` — the reference view, pixel -> ray -> terrain point -> map texture.
* :func:`ground_view_over_terrain` — a camera image onto a north-up raster of the 3-D ground.
* :func:`flatten_terrain_view` — the camera image as the same camera would see **flat** ground;
  the warp is evaluated exactly on a lattice of every ``stride_px``-th pixel (cached camera rays
  per camera and stride) and interpolated bilinearly in between (one float ``cv2.remap``), then
  the image is sampled with one ``cv2.remap``. On smooth terrain the interpolation error is far
  below a pixel (tested against ``stride_px=1``, the exact per-pixel warp).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError
from vision.camera import CameraModel
from vision.footprint import border_rays, check_pose, cut_sine, grid_rays, image_from_ground_homography
from vision.maps.base import GeoMap, GroundRaster
from vision.render import (
    _KERNEL3,
    MAX_AUTO_GSD_M,
    RenderedView,
    _camera_grid,
    _check_camera_image,
    _ground_view_size,
)
from vision.terrain import Terrain, intersect_ray_grid

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
ImageArray = NDArray[np.uint8]

DEFAULT_FLATTEN_STRIDE_PX = 8
"""Lattice step (px) of :func:`flatten_terrain_view`'s exact warp (bilinear in between)."""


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


def render_over_terrain(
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


def ground_view_over_terrain(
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
    width, height = _ground_view_size(box, gsd)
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
        rays = self.camera.nav_rays_from_pixel(np.asarray(uv, dtype=float), self.nav_R_body)
        return self.real_from_nav_rays(rays)

    def real_from_nav_rays(self, rays: FloatArray) -> FloatArray:
        """Real-image pixels ``(..., 2)`` of the virtual view's unit NED rays ``(..., 3)``."""
        cam, R, (cn, ce) = self.camera, self.nav_R_body, self.camera_ne_m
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


@lru_cache(maxsize=8)
def _lattice_rays(camera: CameraModel, stride: int) -> FloatArray:
    """Unit camera rays ``(Hc, Wc, 3)`` of the lattice pixels ``u_k = stride k - stride / 2 -
    1 / 2`` (same in v), cached per camera and stride. The lattice starts half a stride before
    the first pixel and ends after the last, so that ``cv2.resize`` by exactly ``stride``
    interpolates it bilinearly at every pixel ``u`` (resized column ``u + stride``; see
    :func:`_densify`)."""
    a = -0.5 * stride - 0.5
    nu = (camera.width + 2 * stride) // stride + 1
    nv = (camera.height + 2 * stride) // stride + 1
    uu, vv = np.meshgrid(a + stride * np.arange(nu, dtype=float),
                         a + stride * np.arange(nv, dtype=float))
    rays = camera.cam_ray_from_pixel(np.stack([uu, vv], axis=-1))
    rays.setflags(write=False)
    return rays


def _densify(lattice: NDArray[np.float32], stride: int, shape: tuple[int, int]
             ) -> NDArray[np.float32]:
    """Bilinear interpolation of lattice values ``(Hc, Wc, C)`` (:func:`_lattice_rays`' nodes) at
    every pixel of an image of ``shape`` (H, W): ``cv2.resize`` maps resized column ``x`` to
    lattice coordinate ``(x + 1/2) / stride - 1/2``, i.e. pixel ``u = x - stride``."""
    hc, wc = lattice.shape[:2]
    big = cv2.resize(lattice, (wc * stride, hc * stride), interpolation=cv2.INTER_LINEAR)
    h, w = shape
    return np.asarray(big[stride:stride + h, stride:stride + w], np.float32)


def flatten_terrain_view(
    image: ImageArray, camera: CameraModel, nav_R_body: ArrayLike,
    camera_ne_m: tuple[float, float], height_agl_m: float, terrain: Terrain,
    image_valid: BoolArray | None = None, max_slant_range_m: float = 600.0,
    min_depression_deg: float = 8.0, stride_px: int = DEFAULT_FLATTEN_STRIDE_PX,
) -> FlattenedView:
    """Warp a camera image taken over ``terrain`` into the view the same camera would have over
    **flat** ground, at the pose ``(nav_R_body, camera_ne_m, height_agl_m)`` (``height_agl_m``
    above the map's reference elevation; typically the localiser's prior).

    The virtual flat ground lies at the terrain height ``plane_up_m`` where the optical axis meets
    the terrain (so the virtual height is the clearance there); each virtual pixel's ray meets it
    at ``(north, east)``, whose **terrain** point is projected into the real camera and sampled
    (bilinear, one ``cv2.remap``). A map feature at ``(north, east)`` then appears in the virtual
    view where a flat-ground matcher expects it, up to the prior's pose error — so an unmodified
    flat-ground localiser can register it; :meth:`FlattenedView.real_from_virtual` (exact, per
    point) turns its matched pixels back into real-image pixels for
    :func:`vision.terrain_solve.terrain_fix`. The warp is exact on every ``stride_px``-th pixel
    and bilinear in between (module docstring; 1 = exact everywhere). A virtual pixel is valid
    when its ray is inside the horizon cut of the virtual view, its terrain point is known and
    lands on (valid) real-image pixels. Occlusion is not modelled (smooth terrain). ``image``
    H×W×3 BGR gives a BGR view; H×W grey uint8 a grey view (a third of the sampling cost).
    """
    R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
    if isinstance(image, np.ndarray) and image.ndim == 2:  # kept grey: a third of the warp
        if image.dtype != np.uint8 or image.shape != (camera.height, camera.width):
            raise InputError(f"flatten view: grey image {image.dtype} {image.shape}, camera is "
                             f"{camera.width}x{camera.height} uint8")
        img = image
        if image_valid is not None and np.asarray(image_valid).shape != image.shape:
            raise InputError(f"flatten view: image_valid shape {np.asarray(image_valid).shape} "
                             f"differs from the image {image.shape}")
    else:
        img = _check_camera_image(image, camera, image_valid)
    if not (isinstance(stride_px, int) and 1 <= stride_px <= 64):
        raise InputError(f"flatten view: stride_px {stride_px!r} must be an integer in [1, 64]")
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
    R = R.copy()
    R.setflags(write=False)
    view = FlattenedView(np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), bool), h_v, plane,
                         camera, R, ne, h, terrain)
    rays = _lattice_rays(camera, stride_px) @ (R @ camera.body_R_cam).T
    real = view.real_from_nav_rays(rays)
    known = np.isfinite(real).all(axis=-1)
    sin_cut = cut_sine(h_v, max_slant_range_m, min_depression_deg)
    lattice = np.stack([np.where(known, real[..., 0], 0.0), np.where(known, real[..., 1], 0.0),
                        rays[..., 2] - sin_cut, known.astype(float)], axis=-1).astype(np.float32)
    dense = _densify(lattice, stride_px, img.shape[:2])
    ok = (dense[..., 2] >= 0.0) & (dense[..., 3] >= 0.999)
    off = np.float32(-10.0)
    map_x = np.where(ok, dense[..., 0], off)
    map_y = np.where(ok, dense[..., 1], off)
    out = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    if image_valid is None:  # the pixel nearest to the sample point is in the image
        w, hh = np.float32(img.shape[1] - 0.5), np.float32(img.shape[0] - 0.5)
        valid = ok & (map_x >= -0.5) & (map_x < w) & (map_y >= -0.5) & (map_y < hh)
    else:
        m = cv2.remap(np.asarray(image_valid, dtype=np.uint8), map_x, map_y, cv2.INTER_NEAREST,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid = ok & (m > 0)
    out = np.asarray(cv2.bitwise_and(out, out, mask=valid.view(np.uint8)), np.uint8)
    return FlattenedView(out, valid, h_v, plane, camera, R, ne, h, terrain)
