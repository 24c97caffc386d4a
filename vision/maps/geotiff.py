"""GeoTIFF maps through rasterio (optional extra: ``pip install fbnav[geotiff]``), in any CRS.

Pixels:

- one band: grey, or a palette (colour table) which is applied; two bands: grey + alpha;
  three or more: the bands whose colour interpretation is red/green/blue (else bands 1-3);
- 8-bit data is used as is; other types are stretched to 8 bits per band between the 0.5 and 99.5
  percentiles of the valid pixels;
- validity is rasterio's dataset mask (``dataset_mask()``: nodata value, alpha band or internal
  mask, whichever the file has), and in addition **black borders** — pixels that are zero in every
  colour band and 4-connected to the image border, as rotated mosaics have — are nodata. (A truly
  black object touching the edge of the image is lost with them.)

Georeference: the four outer pixel corners are transformed to WGS-84 lat/lon with
``rasterio.warp.transform`` and become one :class:`~vision.maps.base.MapTile`, whose pixel <->
ground map is the homography through those corners. That is exact for an affine raster in a CRS
that is linear in the local tangent plane, and an approximation otherwise (a large raster in
EPSG:4326 or a UTM zone far from its meridian): the loader measures it on a 5x5 grid of pixels
(corners, edge midpoints, centre and between) against rasterio's exact pixel -> lat/lon, records
the largest error in tile pixels as ``GeoMap.georef_max_error_px`` and warns
(:class:`GeoreferenceWarning`) above 0.5 pixel. Rasters georeferenced only by ground control
points (no CRS transform) are refused.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fusion.errors import MapError
from vision.maps.base import BoolArray, GeoMap, ImageArray, MapTile, apply_homography

MAX_GEOREF_ERROR_PX = 0.5
_INSTALL_HINT = "pip install fbnav[geotiff]"


class GeoreferenceWarning(UserWarning):
    """The 4-corner homography of a GeoTIFF misses its exact georeference by more than 0.5 pixel."""


def _rasterio() -> Any:
    try:
        import rasterio  # noqa: PLC0415  (optional dependency, imported on use)
        import rasterio.warp  # noqa: F401, PLC0415
    except ImportError:
        return None
    return rasterio


@contextlib.contextmanager
def _open(path: Path) -> Iterator[Any]:
    rio = _rasterio()
    if rio is None:
        raise MapError(f"{path}: reading GeoTIFF maps needs rasterio ({_INSTALL_HINT})")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rio.errors.NotGeoreferencedWarning)
        try:
            ds = rio.open(path)
        except rio.errors.RasterioIOError as exc:
            raise MapError(f"{path}: cannot be opened as a raster ({exc})") from None
    with ds:
        yield ds


def rasterio_available() -> bool:
    """True if the optional rasterio dependency is installed."""
    return _rasterio() is not None


def geotiff_crs(path: str | Path) -> str | None:
    """The CRS of a raster file as a string, or None when it has no georeference."""
    with _open(Path(path)) as ds:
        return None if ds.crs is None else str(ds.crs.to_string())


def _to_uint8(band: np.ndarray, valid: BoolArray) -> ImageArray:
    if band.dtype == np.uint8:
        return band
    data = band.astype(np.float64)
    sample = data[valid & np.isfinite(data)]
    if sample.size == 0:
        return np.zeros(band.shape, np.uint8)
    lo, hi = np.percentile(sample, [0.5, 99.5])
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    out = np.clip((np.nan_to_num(data, nan=lo) - lo) * scale, 0.0, 255.0)
    return np.rint(out).astype(np.uint8)


def black_border_mask(bgr: ImageArray) -> BoolArray:
    """True for pixels that are zero in all channels and 4-connected to the image border."""
    zero = np.all(bgr == 0, axis=2).astype(np.uint8)
    if not zero.any():
        return np.zeros(zero.shape, bool)
    _, labels = cv2.connectedComponents(zero, connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    touching = border[border > 0]  # label 0 is the non-zero pixels
    if touching.size == 0:
        return np.zeros(zero.shape, bool)
    return np.isin(labels, touching)


def _read_pixels(ds: Any, path: Path) -> tuple[ImageArray, BoolArray]:
    """Colour image (BGR uint8) and validity of an open rasterio dataset."""
    rio = _rasterio()
    ci = rio.enums.ColorInterp
    valid = ds.dataset_mask() > 0
    interp = list(ds.colorinterp)
    count = ds.count
    if count == 1 and interp[0] == ci.palette:
        band = ds.read(1)
        try:
            cmap = ds.colormap(1)
        except ValueError:
            raise MapError(f"{path}: palette band without a colour table") from None
        lut = np.zeros((max(256, int(band.max()) + 1), 3), np.uint8)
        for index, rgba in cmap.items():
            if index < lut.shape[0]:
                lut[index] = rgba[:3]
        rgb = lut[band]
        return np.ascontiguousarray(rgb[:, :, ::-1]), valid
    if count <= 2:
        grey = _to_uint8(ds.read(1), valid)
        return np.asarray(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), dtype=np.uint8), valid
    want = [ci.red, ci.green, ci.blue]
    idx = [interp.index(c) + 1 for c in want] if all(c in interp for c in want) else [1, 2, 3]
    bands = [_to_uint8(ds.read(i), valid) for i in idx]
    return np.ascontiguousarray(np.stack(bands[::-1], axis=-1)), valid


def load_geotiff(path: str | Path, ground_elevation_amsl_m: float = 0.0) -> GeoMap:
    """Load a georeferenced raster as a one-tile map (see the module docstring)."""
    p = Path(path)
    if not p.is_file():
        raise MapError(f"{p}: map file not found")
    rio = _rasterio()
    with _open(p) as ds:
        if ds.crs is None:
            hint = " (georeferenced by GCPs only; warp it to a CRS first)" if ds.gcps[0] else ""
            raise MapError(f"{p}: the raster has no CRS{hint}")
        if ds.width < 2 or ds.height < 2:
            raise MapError(f"{p}: raster of {ds.width}x{ds.height} px is too small for a map")
        bgr, valid = _read_pixels(ds, p)
        valid &= ~black_border_mask(bgr)
        W, H = ds.width, ds.height
        # Outer pixel corners TL, TR, BR, BL in rasterio's (col, row) corner coordinates.
        cols = np.array([0.0, W, W, 0.0])
        rows = np.array([0.0, 0.0, H, H])
        grid_c, grid_r = np.meshgrid(np.linspace(0.0, W, 5), np.linspace(0.0, H, 5))
        all_c = np.concatenate([cols, grid_c.ravel()])
        all_r = np.concatenate([rows, grid_r.ravel()])
        t = ds.transform  # affine: x = a*col + b*row + c, y = d*col + e*row + f
        xs, ys = t.a * all_c + t.b * all_r + t.c, t.d * all_c + t.e * all_r + t.f
        lon, lat = rio.warp.transform(ds.crs, "EPSG:4326", list(xs), list(ys))
        crs = str(ds.crs.to_string())
    lat = np.asarray(lat, float)
    lon = np.asarray(lon, float)
    if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon))):
        raise MapError(f"{p}: the raster's corners do not transform to latitude/longitude")
    tile = MapTile(name=p.stem, corners_latlon=np.stack([lat[:4], lon[:4]], axis=-1), width=W,
                   height=H, image=bgr, valid=None if bool(valid.all()) else valid)
    gmap = GeoMap(p.stem, [tile], ground_elevation_amsl_m, source=p, crs=crs)
    # fbnav pixel centres: rasterio corner coordinate (c, r) is fbnav pixel (c - 0.5, r - 0.5).
    uv_exact = np.stack([all_c[4:] - 0.5, all_r[4:] - 0.5], axis=-1)
    uv_homog = apply_homography(tile.pixel_from_ne, gmap.ne_from_latlon(lat[4:], lon[4:]))
    err = float(np.max(np.linalg.norm(uv_homog - uv_exact, axis=-1)))
    gmap.georef_max_error_px = err
    if err > MAX_GEOREF_ERROR_PX:
        warnings.warn(
            f"{p}: the 4-corner homography misses the {crs} georeference by up to {err:.2f} px "
            f"(> {MAX_GEOREF_ERROR_PX} px); cut the raster into smaller pieces for exact positions",
            GeoreferenceWarning, stacklevel=2,
        )
    return gmap
