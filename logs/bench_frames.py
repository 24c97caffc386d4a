"""Cheap camera frames for the long memory run of ``fbnav bench replay``: the map seen at the true
pose over flat ground, resampled **once** straight from a map tile's pyramid level into the camera.

Why not :func:`vision.render.render_reference_view`: it first resamples the map onto a north-up
:meth:`GeoMap.ground_crop` of the whole footprint box (up to ``max_slant_range_m`` = 600 m away,
at the median pixel footprint: millions of pixels, zeroed, warped per tile, masked and composited),
then warps that crop into the 640×480 camera. About 95 ms of CPU per frame, 96 % of it on the crop,
so an hour of 5 Hz frames took over half an hour to render. :func:`direct_view` warps each tile's
pyramid level directly into the camera through the composed homography *undistorted camera pixel
→ ground (flat) → tile level pixel* (``WARP_INVERSE_MAP``, bilinear; validity nearest-neighbour,
first valid tile wins where tiles overlap), ANDed with the horizon cut of
:func:`vision.render.horizon_mask`. The pyramid level is chosen from the median ground footprint
of a pixel exactly as the reference renderer chooses its crop resolution (clamped to ``[map gsd,
4 m]``, level ``floor(log2(gsd / tile gsd))``). With lens distortion the distorted image is
rendered through a cached undistorted-pixel grid and ``cv2.remap``, like the reference.

The result is a real camera image of the map at the pose (what the localiser needs to find
fixes); it differs from the reference render by one resampling fewer (slightly sharper, equally
geometrically placed). It is deterministic: same map and pose give the same bytes.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from vision.camera import CameraModel
from vision.footprint import check_pose, ground_from_image_homography
from vision.maps.base import GeoMap
from vision.render import MAX_AUTO_GSD_M, horizon_mask, median_pixel_footprint_m

__all__ = ["DirectRenderer"]


@lru_cache(maxsize=4)
def _undistorted_grid(camera: CameraModel) -> NDArray[np.float32] | None:
    """(H, W, 2) float32 undistorted pixel coordinates of every pixel centre; None without
    distortion (the camera image is then the undistorted one)."""
    if not camera.has_distortion:
        return None
    uu, vv = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    rays = camera.cam_ray_from_pixel(np.stack([uu, vv], axis=-1))
    grid = np.stack([camera.fx * rays[..., 0] / rays[..., 2] + camera.cx,
                     camera.fy * rays[..., 1] / rays[..., 2] + camera.cy], axis=-1)
    out = np.ascontiguousarray(grid, dtype=np.float32)
    out.setflags(write=False)
    return out


class DirectRenderer:
    """Renders camera frames of one map (module doc); keeps each tile's BGRA pyramid levels
    (colour + validity as alpha) as they are first needed."""

    def __init__(self, geo_map: GeoMap, camera: CameraModel, max_slant_range_m: float = 600.0,
                 min_depression_deg: float = 8.0) -> None:
        self.geo_map, self.camera = geo_map, camera
        self.max_slant_range_m, self.min_depression_deg = max_slant_range_m, min_depression_deg
        self._gsd = {i: t.gsd_m() for i, t in enumerate(geo_map.tiles) if not t.is_gap}
        self._levels: dict[int, list[NDArray[np.uint8]]] = {}
        self._map_gsd = min(self._gsd.values())

    def _level(self, i: int, k: int) -> tuple[NDArray[np.uint8], int]:
        """Tile ``i``'s level ``k`` (or the last one for tiny tiles) as BGRA, and its level."""
        levels = self._levels.get(i)
        if levels is None:
            tile = self.geo_map.tiles[i]
            assert tile.image is not None
            alpha = (np.full(tile.image.shape[:2], 255, np.uint8) if tile.valid is None
                     else tile.valid.astype(np.uint8) * np.uint8(255))
            levels = self._levels[i] = [cv2.merge([*cv2.split(tile.image), alpha])]
        while len(levels) <= k and min(levels[-1].shape[:2]) >= 4:
            levels.append(cv2.pyrDown(levels[-1]))  # level-k pixel x = full-res x * 2**k
        k = min(k, len(levels) - 1)
        return levels[k], k

    def __call__(self, nav_R_body: ArrayLike, camera_ne_m: tuple[float, float],
                 height_agl_m: float) -> NDArray[np.uint8]:
        """The H×W×3 BGR camera image at this pose (module doc); black where invalid.

        ``nav_R_body``: body attitude in NED; ``camera_ne_m``: the camera's (north, east) in the
        map's NED frame (m); ``height_agl_m``: its height above the flat ground (m).
        """
        camera = self.camera
        R, ne, h = check_pose(nav_R_body, camera_ne_m, height_agl_m)
        shape, size = (camera.height, camera.width), (camera.width, camera.height)
        cut = horizon_mask(camera, R, h, self.max_slant_range_m, self.min_depression_deg)
        out = np.zeros((*shape, 3), np.uint8)
        if not cut.any():
            return out
        med = median_pixel_footprint_m(camera, R, ne, h, self.max_slant_range_m,
                                       self.min_depression_deg)
        gsd = max(self._map_gsd, min(med if med is not None else self._map_gsd, MAX_AUTO_GSD_M))
        ground_from_image = ground_from_image_homography(camera, R, ne, h)
        grid = _undistorted_grid(camera)
        valid = np.zeros(shape, np.uint8)
        for i, tile_gsd in self._gsd.items():
            k = max(0, int(math.floor(math.log2(max(gsd / tile_gsd, 1.0)))))
            bgra, k = self._level(i, k)
            S = np.diag([0.5**k, 0.5**k, 1.0])
            H = S @ self.geo_map.tiles[i].pixel_from_ne @ ground_from_image  # image px -> level px
            # Constant (transparent) border: a pixel is taken only where alpha stays 255, i.e. all
            # four bilinear neighbours are valid (never blended with black), and the warp of
            # pixels off the tile costs nothing (a replicated border costs 3x a real warp).
            if grid is None:
                warped = cv2.warpPerspective(bgra, H, size,
                                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            else:
                warped = cv2.remap(bgra, cv2.perspectiveTransform(grid, H), None,
                                   cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                   borderValue=0)
            take = cv2.compare(warped[:, :, 3], 255, cv2.CMP_EQ)
            cv2.bitwise_and(take, cv2.bitwise_not(valid), take)
            cv2.copyTo(cv2.cvtColor(warped, cv2.COLOR_BGRA2BGR), take, out)
            cv2.bitwise_or(valid, take, valid)
        cv2.bitwise_and(valid, cut.view(np.uint8) * np.uint8(255), valid)
        return np.asarray(cv2.bitwise_and(out, out, mask=valid), np.uint8)
