"""The geo-referenced map: tiles with per-tile projective transforms, gaps, and ground crops.

A :class:`GeoMap` is a set of :class:`MapTile` s sharing one local NED frame (its
:class:`~fusion.geodesy.LocalTangentPlane`). Each tile carries a 3x3 homography ``pixel_from_ne``
taking homogeneous ``[north_m, east_m, 1]`` to homogeneous tile pixel ``[u, v, 1]``; it is fitted
exactly through the tile's four corners (lat/lon -> NED through pymap3d), so a north-up tile, a
rotated photo with four arbitrary corners and a GeoTIFF all look the same to the rest of fbnav.

Corner convention: a tile's corner lat/lon are the **outer corners** of its corner pixels, so the
top-left pixel's centre is at pixel ``(0, 0)`` and the image spans ``[-0.5, W-0.5] x [-0.5, H-0.5]``
(the OpenCV pixel-centre convention used everywhere in fbnav).

Origin of the map's NED frame: the centre of the lat/lon bounding box of all listed tiles
(gaps included), at the map's ground elevation (AMSL). ``height_agl_m = alt_amsl_m -
ground_elevation_amsl_m``.

A listed tile whose image is missing is a **map gap**: it keeps its footprint (so a query there
answers "gap", not "off map") but has no pixels.
"""

from __future__ import annotations

import enum
import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import MapError
from fusion.geodesy import LocalTangentPlane

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
ImageArray = NDArray[np.uint8]


class Coverage(enum.IntEnum):
    """What the map has at a ground point."""

    OFF_MAP = 0
    GAP = 1
    NODATA = 2
    VALID = 3


def homography_from_points(src: ArrayLike, dst: ArrayLike) -> FloatArray:
    """Exact 3x3 projective transform mapping four ``src`` points (x, y) onto four ``dst`` points."""
    s = np.asarray(src, dtype=float).reshape(4, 2)
    d = np.asarray(dst, dtype=float).reshape(4, 2)
    A = []
    b = []
    for (x, y), (u, v) in zip(s, d, strict=True):
        A.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        b.append(u)
        A.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        b.append(v)
    try:
        h = np.linalg.solve(np.asarray(A), np.asarray(b))
    except np.linalg.LinAlgError:
        raise MapError("corners are degenerate (three of them on one line)") from None
    return np.append(h, 1.0).reshape(3, 3)


def apply_homography(H: FloatArray, xy: ArrayLike) -> FloatArray:
    """Apply ``H`` to points ``(..., 2)``; returns ``(..., 2)``."""
    p = np.asarray(xy, dtype=float)
    w = H[2, 0] * p[..., 0] + H[2, 1] * p[..., 1] + H[2, 2]
    x = (H[0, 0] * p[..., 0] + H[0, 1] * p[..., 1] + H[0, 2]) / w
    y = (H[1, 0] * p[..., 0] + H[1, 1] * p[..., 1] + H[1, 2]) / w
    return np.stack([x, y], axis=-1)


def is_convex_quad(pts: ArrayLike) -> bool:
    """True if four points (in order) form a strictly convex, non-self-intersecting quadrilateral."""
    p = np.asarray(pts, dtype=float).reshape(4, 2)
    cross = []
    for i in range(4):
        a, b, c = p[i], p[(i + 1) % 4], p[(i + 2) % 4]
        cross.append((b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]))
    cr = np.asarray(cross)
    return bool(np.all(cr > 0) or np.all(cr < 0))


@dataclass(frozen=True, slots=True, eq=False)
class GroundRaster:
    """A north-up raster of the ground in the map's NED frame.

    Pixel ``(col i, row j)`` has its centre at ``north = north_max_m - j * gsd_m``,
    ``east = east_min_m + i * gsd_m``. ``image`` is H×W×3 uint8 BGR, ``valid`` H×W bool.
    """

    image: ImageArray
    valid: BoolArray
    north_max_m: float
    east_min_m: float
    gsd_m: float

    @property
    def ne_from_pixel_h(self) -> FloatArray:
        """3x3 homogeneous map from raster pixel ``[i, j, 1]`` to ``[north, east, 1]``."""
        g = self.gsd_m
        return np.array([[0.0, -g, self.north_max_m], [g, 0.0, self.east_min_m], [0.0, 0.0, 1.0]])

    def pixel_from_ne(self, ne: ArrayLike) -> FloatArray:
        """Raster pixel ``(i, j)`` of ground points ``(..., 2)`` as (north, east)."""
        p = np.asarray(ne, dtype=float)
        return np.stack(
            [(p[..., 1] - self.east_min_m) / self.gsd_m, (self.north_max_m - p[..., 0]) / self.gsd_m],
            axis=-1,
        )

    def ne_from_pixel(self, ij: ArrayLike) -> FloatArray:
        p = np.asarray(ij, dtype=float)
        return np.stack(
            [self.north_max_m - p[..., 1] * self.gsd_m, self.east_min_m + p[..., 0] * self.gsd_m],
            axis=-1,
        )

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean()) if self.valid.size else 0.0


@dataclass(eq=False)
class MapTile:
    """One image of a map (or a gap when ``image`` is None).

    ``corners_latlon`` are the outer corners in the order top-left, top-right, bottom-right,
    bottom-left of the image (degrees). ``valid`` is the per-pixel validity mask (alpha > 0, not
    nodata, not a black mosaic border); None means every pixel is valid.
    """

    name: str
    corners_latlon: FloatArray
    width: int
    height: int
    image: ImageArray | None = None
    valid: BoolArray | None = None
    pixel_from_ne: FloatArray = field(default_factory=lambda: np.eye(3))
    _pyramid: list[tuple[ImageArray, NDArray[np.uint8]]] = field(default_factory=list, repr=False)

    @property
    def is_gap(self) -> bool:
        return self.image is None

    @property
    def ne_from_pixel(self) -> FloatArray:
        return np.linalg.inv(self.pixel_from_ne)

    @property
    def pixel_corners(self) -> FloatArray:
        w, h = self.width, self.height
        return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])

    def corners_ne(self) -> FloatArray:
        return apply_homography(self.ne_from_pixel, self.pixel_corners)

    def gsd_m(self) -> float:
        """Mean ground sample distance (m per pixel) from the footprint area."""
        c = self.corners_ne()
        x, y = c[:, 0], c[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        return math.sqrt(area / (self.width * self.height))

    def level(self, k: int) -> tuple[ImageArray, NDArray[np.uint8]]:
        """Pyramid level ``k`` (0 = full resolution) of image and validity (uint8 0/255)."""
        if self.image is None:
            raise MapError(f"tile {self.name} is a gap")
        if not self._pyramid:
            mask = (_all_valid(self.image.shape[:2]) if self.valid is None
                    else self.valid.astype(np.uint8) * 255)
            self._pyramid.append((self.image, mask))
        while len(self._pyramid) <= k:
            img, m = self._pyramid[-1]
            if min(img.shape[:2]) < 4:
                break
            # pyrDown keeps the even pixels: level-k pixel x sits at full-resolution x * 2**k.
            # The mask goes through the same kernel: a pixel whose colour mixes in nodata is nodata.
            img2 = cv2.pyrDown(img)
            # An all-valid tile's mask stays all 255 (the kernel's weights sum to one).
            m2 = (_all_valid(img2.shape[:2]) if self.valid is None
                  else np.where(cv2.pyrDown(m) == 255, 255, 0).astype(np.uint8))
            self._pyramid.append((img2, m2))
        return self._pyramid[min(k, len(self._pyramid) - 1)]


_ALL_VALID: weakref.WeakValueDictionary[tuple[int, ...], NDArray[np.uint8]] = (
    weakref.WeakValueDictionary())


def _all_valid(shape: tuple[int, ...]) -> NDArray[np.uint8]:
    """A read-only all-255 validity mask of ``shape``, shared by every tile without a ``valid``
    mask while any of them holds it (a map's equal-sized tiles then keep one full-resolution mask
    instead of one each: 4 × 5.8 MB for the built-in procedural map's pyramid level 0)."""
    mask = _ALL_VALID.get(shape)
    if mask is None:
        mask = np.full(shape, 255, np.uint8)
        mask.setflags(write=False)
        _ALL_VALID[shape] = mask
    return mask


class GeoMap:
    """A geo-referenced orthophoto (one or more tiles) with a ground elevation.

    Use the loaders in :mod:`vision.maps` (``load_map``) rather than this constructor.
    """

    def __init__(
        self,
        name: str,
        tiles: Sequence[MapTile],
        ground_elevation_amsl_m: float = 0.0,
        source: str | Path = "",
        crs: str = "EPSG:4326",
        origin_latlon: tuple[float, float] | None = None,
    ) -> None:
        if not tiles:
            raise MapError(f"{source or name}: the map lists no tiles")
        if not all(t.is_gap for t in tiles) and not math.isfinite(ground_elevation_amsl_m):
            raise MapError(f"{source or name}: ground elevation must be finite")
        if all(t.is_gap for t in tiles):
            raise MapError(f"{source or name}: none of the map's images could be read")
        self.name = name
        self.source = str(source)
        self.crs = crs
        self.tiles = list(tiles)
        self.ground_elevation_amsl_m = float(ground_elevation_amsl_m)
        #: Where ``ground_elevation_amsl_m`` came from: "constructor" (given here), and from
        #: :func:`vision.maps.load_map` "argument", "sidecar" (the map's JSON), "map.toml",
        #: "builtin" (a documented built-in map) or "default" (nothing said: 0.0 assumed).
        self.ground_elevation_source: str = "constructor"
        #: Largest error (tile pixels) of the 4-corner homographies against the source's exact
        #: georeference where a loader measured it (GeoTIFF in a non-conformal/rotated CRS), else 0.
        self.georef_max_error_px: float = 0.0
        lats = np.concatenate([t.corners_latlon[:, 0] for t in self.tiles])
        lons = np.concatenate([t.corners_latlon[:, 1] for t in self.tiles])
        if origin_latlon is None:
            origin_latlon = (0.5 * (lats.min() + lats.max()), 0.5 * (lons.min() + lons.max()))
        self.ltp = LocalTangentPlane(
            float(origin_latlon[0]), float(origin_latlon[1]), self.ground_elevation_amsl_m
        )
        for t in self.tiles:
            for c in t.corners_latlon:
                if not (-90 <= c[0] <= 90 and -180 <= c[1] <= 180):
                    raise MapError(f"{source or name}: tile {t.name} corner {tuple(c)} is not a lat/lon")
            n, e, _ = self.ltp.ned_from_geodetic(t.corners_latlon[:, 0], t.corners_latlon[:, 1])
            ne = np.stack([n, e], axis=-1)
            if not is_convex_quad(ne):
                raise MapError(f"{source or name}: tile {t.name} corners do not form a convex quadrilateral")
            t.pixel_from_ne = homography_from_points(ne, t.pixel_corners)
        all_ne = np.concatenate([t.corners_ne() for t in self.tiles])
        self.bounds_ne = (
            float(all_ne[:, 0].min()), float(all_ne[:, 0].max()),
            float(all_ne[:, 1].min()), float(all_ne[:, 1].max()),
        )

    # ---------------------------------------------------------------- geodesy
    def ne_from_latlon(self, lat_deg: ArrayLike, lon_deg: ArrayLike) -> FloatArray:
        """Ground points (north, east) in metres of lat/lon (degrees) on the map's ground."""
        n, e, _ = self.ltp.ned_from_geodetic(lat_deg, lon_deg)
        return np.stack([n, e], axis=-1)

    def latlon_from_ne(self, ne: ArrayLike) -> FloatArray:
        p = np.asarray(ne, dtype=float)
        lat, lon, _ = self.ltp.geodetic_from_ned(p[..., 0], p[..., 1])
        return np.stack([lat, lon], axis=-1)

    @property
    def gsd_m(self) -> float:
        """Finest ground sample distance over the map's tiles (m/px)."""
        return min(t.gsd_m() for t in self.tiles if not t.is_gap)

    @property
    def gaps(self) -> list[MapTile]:
        return [t for t in self.tiles if t.is_gap]

    # ---------------------------------------------------------------- queries
    def coverage_at_ne(self, ne: ArrayLike) -> NDArray[np.int8]:
        """:class:`Coverage` code per ground point ``(..., 2)`` (VALID beats GAP where tiles overlap)."""
        p = np.asarray(ne, dtype=float)
        out = np.full(p.shape[:-1], Coverage.OFF_MAP, dtype=np.int8)
        for t in self.tiles:
            uv = apply_homography(t.pixel_from_ne, p)
            inside = ((uv[..., 0] >= -0.5) & (uv[..., 0] < t.width - 0.5)
                      & (uv[..., 1] >= -0.5) & (uv[..., 1] < t.height - 0.5))
            if t.is_gap:
                code = np.where(inside, Coverage.GAP, Coverage.OFF_MAP)
            else:
                if t.valid is None:
                    ok = inside
                else:
                    i = np.clip(np.rint(uv[..., 0]), 0, t.width - 1).astype(int)
                    j = np.clip(np.rint(uv[..., 1]), 0, t.height - 1).astype(int)
                    ok = inside & t.valid[j, i]
                code = np.where(ok, Coverage.VALID, np.where(inside, Coverage.NODATA, Coverage.OFF_MAP))
            out = np.maximum(out, code.astype(np.int8))
        return out

    def valid_at_ne(self, ne: ArrayLike) -> BoolArray:
        """True where the map has valid imagery."""
        return self.coverage_at_ne(ne) == Coverage.VALID

    def ground_crop(
        self, north_min_m: float, north_max_m: float, east_min_m: float, east_max_m: float,
        gsd_m: float,
    ) -> GroundRaster:
        """Resample the map onto a north-up grid covering the given box at ``gsd_m`` metres/pixel.

        Tiles are warped with their own homography (bilinear; a Gaussian pyramid level is picked
        when the crop is much coarser than the tile, so downsampling does not alias). Where tiles
        overlap the first valid one wins. Pixels without imagery (off map, gap, nodata) are black
        with ``valid`` False.
        """
        if not (gsd_m > 0 and math.isfinite(gsd_m)):
            raise MapError(f"ground crop: gsd {gsd_m} must be positive")
        if not (north_max_m > north_min_m and east_max_m > east_min_m):
            raise MapError("ground crop: empty box")
        width = int(math.ceil((east_max_m - east_min_m) / gsd_m)) + 1
        height = int(math.ceil((north_max_m - north_min_m) / gsd_m)) + 1
        if width * height > 60_000_000:
            raise MapError(f"ground crop of {width}x{height} px is too large; use a coarser gsd")
        out = np.zeros((height, width, 3), np.uint8)
        valid = np.zeros((height, width), bool)
        raster = GroundRaster(out, valid, north_max_m, east_min_m, gsd_m)
        ne_from_crop = raster.ne_from_pixel_h
        for t in self.tiles:
            if t.is_gap:
                continue
            # Warp only the tile's own bounding box inside the crop (the rest would be border).
            ij = raster.pixel_from_ne(t.corners_ne())
            i0 = max(int(math.floor(ij[:, 0].min())) - 1, 0)
            i1 = min(int(math.ceil(ij[:, 0].max())) + 2, width)
            j0 = max(int(math.floor(ij[:, 1].min())) - 1, 0)
            j1 = min(int(math.ceil(ij[:, 1].max())) + 2, height)
            if i0 >= i1 or j0 >= j1:
                continue
            k = max(0, int(math.floor(math.log2(max(gsd_m / t.gsd_m(), 1.0)))))
            img, mask = t.level(k)
            k = min(k, len(t._pyramid) - 1)  # level() stops early for tiny tiles
            scale = 0.5**k  # pyrDown: level-k pixel x (centre) is full-resolution pixel x * 2**k
            S = np.array([[scale, 0.0, 0.0], [0.0, scale, 0.0], [0.0, 0.0, 1.0]])
            T = np.array([[1.0, 0.0, i0], [0.0, 1.0, j0], [0.0, 0.0, 1.0]])
            H = S @ t.pixel_from_ne @ ne_from_crop @ T
            size = (i1 - i0, j1 - j0)
            # Replicate the edge so pixels in the outer half-pixel of a tile are not blended with
            # black (a dark line along every seam); the mask decides what is valid.
            warped = cv2.warpPerspective(
                img, H, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
            wmask = cv2.warpPerspective(
                mask, H, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_CONSTANT, borderValue=0,
            ) > 0
            sub_valid = valid[j0:j1, i0:i1]
            take = wmask & ~sub_valid
            np.copyto(out[j0:j1, i0:i1], warped, where=take[..., None])
            sub_valid |= take
        return raster

    def describe(self) -> dict[str, object]:
        """Extent, origin, tiles and gaps as plain data (for ``fbnav map info``)."""
        n0, n1, e0, e1 = self.bounds_ne
        return {
            "name": self.name,
            "source": self.source,
            "crs": self.crs,
            "origin_lat_deg": self.ltp.lat0_deg,
            "origin_lon_deg": self.ltp.lon0_deg,
            "ground_elevation_amsl_m": self.ground_elevation_amsl_m,
            "ground_elevation_source": self.ground_elevation_source,
            "georef_max_error_px": self.georef_max_error_px,
            "extent_north_m": n1 - n0,
            "extent_east_m": e1 - e0,
            "bounds_ne_m": [n0, n1, e0, e1],
            "tiles": [
                {"name": t.name, "gap": t.is_gap, "width": t.width, "height": t.height,
                 "gsd_m": None if t.is_gap else t.gsd_m()}
                for t in self.tiles
            ],
            "gaps": [t.name for t in self.gaps],
        }


def map_from_array(
    image: ImageArray,
    corners_latlon: ArrayLike,
    name: str = "array",
    ground_elevation_amsl_m: float = 0.0,
    valid: BoolArray | None = None,
) -> GeoMap:
    """A one-tile map from an in-memory BGR image and its four outer corners (TL, TR, BR, BL lat/lon)."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise MapError(f"{name}: map image must be H×W×3 uint8")
    tile = MapTile(name=name, corners_latlon=np.asarray(corners_latlon, dtype=float).reshape(4, 2),
                   width=img.shape[1], height=img.shape[0], image=img, valid=valid)
    return GeoMap(name, [tile], ground_elevation_amsl_m, source=name)
