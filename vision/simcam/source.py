"""The ground texture the simulated camera sees (built once per simulation).

A :class:`CameraSource` is a north-up :class:`~vision.maps.base.GroundRaster` in the **reference
map's** local NED frame, resampled from the map with :meth:`GeoMap.ground_crop` at a resolution
different from the map's own (``gsd_factor`` of the level: 0.7x for ``mild``, 1.4x for ``perturbed``
and ``hard``, 1.0x for ``same``) and then changed by the level's static scene changes
(:func:`vision.simcam.appearance.apply_static_changes`, seeded).

A ``camera_map`` (e.g. imagery of another date) replaces the reference map as the texture source;
it may have its own NED origin: its crop is taken in its own frame and warped into the reference
frame through lat/lon (pymap3d) with a four-corner homography. Both maps are taken as the same flat
ground (the reference map's elevation).

Memory: the raster is built in strips of ground crops; more than :data:`MAX_SOURCE_PX` pixels
(or a side over 32767 px, OpenCV's remap limit) is refused with a one-line :class:`MapError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fusion.errors import InputError, MapError
from vision.maps.base import GeoMap, GroundRaster, homography_from_points
from vision.simcam.appearance import (
    AppearanceLevel,
    StaticChangeSummary,
    appearance_level,
    apply_static_changes,
)

MAX_SOURCE_PX = 150_000_000
_MAX_SIDE_PX = 32_000
_CROP_STRIP_PX = 8_000_000


@dataclass(frozen=True, slots=True, eq=False)
class CameraSource:
    """The camera's ground texture: ``raster`` (BGR uint8 + valid mask, north-up, reference NED).

    ``level`` is the appearance level, ``seed`` the seed of the static changes, ``map_gsd_m`` the
    reference map's gsd (m/px), ``summary`` what the static changes did.
    """

    raster: GroundRaster
    level: AppearanceLevel
    seed: int
    map_gsd_m: float
    summary: StaticChangeSummary

    @property
    def gsd_m(self) -> float:
        """Metres per source pixel."""
        return self.raster.gsd_m

    @property
    def area_ne(self) -> tuple[float, float, float, float]:
        """``(north_min, north_max, east_min, east_max)`` of the pixel centres, metres."""
        r = self.raster
        h, w = r.valid.shape
        return (r.north_max_m - (h - 1) * r.gsd_m, r.north_max_m,
                r.east_min_m, r.east_min_m + (w - 1) * r.gsd_m)

    @classmethod
    def build(
        cls,
        geo_map: GeoMap,
        level: str = "perturbed",
        seed: int = 0,
        area_ne: tuple[float, float, float, float] | None = None,
        gsd_m: float | None = None,
        camera_map: GeoMap | None = None,
    ) -> CameraSource:
        """Crop ``area_ne`` at the level's gsd and apply the level's static changes (``seed``).

        ``area_ne`` is ``(north_min, north_max, east_min, east_max)`` metres in ``geo_map``'s NED
        frame of the first and last pixel centres (default: the map's bounds inset by half a map
        pixel); ``gsd_m`` overrides ``level.gsd_factor * geo_map.gsd_m``. ``level`` is one of
        ``same``, ``mild``, ``perturbed``, ``hard``.
        """
        lvl = appearance_level(level)
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise InputError(f"camera source: seed {seed!r} must be a non-negative integer")
        if area_ne is None:  # the whole map; pixel centres on the map's own when north-up
            b, half = geo_map.bounds_ne, 0.5 * geo_map.gsd_m
            area_ne = (b[0] + half, b[1] - half, b[2] + half, b[3] - half)
        n0, n1, e0, e1 = area_ne
        if not all(math.isfinite(v) for v in (n0, n1, e0, e1)) or n1 <= n0 or e1 <= e0:
            raise InputError(f"camera source: area {area_ne} is not (n_min, n_max, e_min, e_max)")
        gsd = lvl.gsd_factor * geo_map.gsd_m if gsd_m is None else float(gsd_m)
        if not (math.isfinite(gsd) and gsd > 0):
            raise InputError(f"camera source: gsd {gsd_m} m must be positive")
        width = int(math.ceil((e1 - e0) / gsd)) + 1
        height = int(math.ceil((n1 - n0) / gsd)) + 1
        if width * height > MAX_SOURCE_PX or max(width, height) > _MAX_SIDE_PX:
            coarser = gsd * math.sqrt(width * height / MAX_SOURCE_PX)
            coarser = max(coarser, gsd * max(width, height) / _MAX_SIDE_PX)
            raise MapError(f"camera source of {width}x{height} px at {gsd:.3f} m is too large; "
                           f"use gsd_m >= {coarser:.3f} or a smaller area_ne")
        texture_map = geo_map if camera_map is None else camera_map
        image = np.zeros((height, width, 3), np.uint8)
        valid = np.zeros((height, width), bool)
        rows = max(1, _CROP_STRIP_PX // width)
        for j0 in range(0, height, rows):
            j1 = min(height, j0 + rows)
            north_top = n1 - j0 * gsd
            north_bot = n1 - (j1 - 1) * gsd
            if camera_map is None:
                crop = geo_map.ground_crop(north_bot - 0.5 * gsd, north_top, e0,
                                           e0 + (width - 0.5) * gsd, gsd)
                img, val = crop.image[: j1 - j0, :width], crop.valid[: j1 - j0, :width]
            else:
                img, val = _crop_other_map(geo_map, texture_map, north_top, e0, j1 - j0, width, gsd)
            image[j0:j1, : img.shape[1]] = img
            valid[j0:j1, : val.shape[1]] = val
        if not valid.any():
            raise MapError(f"camera source: area {(n0, n1, e0, e1)} m has no valid imagery in "
                           f"{texture_map.source or texture_map.name}")
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x51C4]))
        summary = apply_static_changes(image, valid, gsd, lvl, rng)
        image.setflags(write=False)
        valid.setflags(write=False)
        raster = GroundRaster(image, valid, n1, e0, gsd)
        return cls(raster, lvl, int(seed), float(geo_map.gsd_m), summary)


def _crop_other_map(ref: GeoMap, other: GeoMap, north_top: float, east_left: float, rows: int,
                    cols: int, gsd: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference-frame grid rows (top-left pixel centre north_top, east_left) from ``other``.

    The grid's corner pixel centres go reference NED -> lat/lon -> ``other``'s NED; a crop of
    ``other`` around them is warped back with the homography through those four points.
    """
    corners_ref = np.array([[north_top, east_left], [north_top, east_left + (cols - 1) * gsd],
                            [north_top - (rows - 1) * gsd, east_left + (cols - 1) * gsd],
                            [north_top - (rows - 1) * gsd, east_left]])
    if rows == 1 or cols == 1:  # degenerate quad: pad the box by a pixel
        corners_ref = corners_ref + np.array([[gsd, -gsd], [gsd, gsd], [-gsd, gsd], [-gsd, -gsd]])
    ll = ref.latlon_from_ne(corners_ref)
    corners_other = other.ne_from_latlon(ll[:, 0], ll[:, 1])
    margin = 2 * gsd
    on0, on1 = corners_other[:, 0].min() - margin, corners_other[:, 0].max() + margin
    oe0, oe1 = corners_other[:, 1].min() - margin, corners_other[:, 1].max() + margin
    crop = other.ground_crop(on0, on1, oe0, oe1, gsd)
    # grid pixel (i, j) -> reference NE -> other NE (homography fitted on the corners) -> crop px
    grid_px = np.array([[0, 0], [cols - 1, 0], [cols - 1, rows - 1], [0, rows - 1]], float)
    if rows == 1 or cols == 1:
        grid_px = grid_px + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    crop_px = crop.pixel_from_ne(corners_other)
    H = homography_from_points(grid_px, crop_px)
    flags = cv2.WARP_INVERSE_MAP
    img = cv2.warpPerspective(crop.image, H, (cols, rows), flags=cv2.INTER_LINEAR | flags,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    val = cv2.warpPerspective(crop.valid.astype(np.uint8), H, (cols, rows),
                              flags=cv2.INTER_NEAREST | flags, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0) > 0
    return img, val
