"""Facts about a map and a preview picture of it (``fbnav map info`` / ``fbnav map preview``).

:func:`map_info` returns plain, JSON-ready data (no NaN: unknowns are ``None``); it is a superset
of :meth:`GeoMap.describe`. Frames and units: ``*_ne_m`` / ``bounds_ne_m`` are metres in the map's
local NED frame (north, east; origin ``origin_lat_deg, origin_lon_deg`` at
``ground_elevation_amsl_m``); lat/lon are WGS-84 degrees; ``gsd_m`` is metres per tile pixel;
corners are the *outer* corners of the corner pixels, keyed ``top_left, top_right, bottom_right,
bottom_left`` as in a four-corner JSON (for a tile: as its image is stored; for the whole map:
the north-up NED bounding box).

Shares: a tile's ``nodata_fraction`` is the share of its pixels whose validity mask is False
(sampled with a stride on very large masks). ``coverage`` gives the share of the bounding box's
ground that is VALID / NODATA / GAP / OFF_MAP (:class:`~vision.maps.base.Coverage`, valid
imagery wins where tiles overlap), sampled at cell centres of a grid ``coverage["grid_m"]`` apart.

:func:`preview_image` draws the map north-up at a coarse ground resolution (through
:meth:`GeoMap.ground_crop`), gaps hatched red, nodata grey, off-map light grey, with a scale bar,
a north arrow and optionally a track (N, 2 north/east metres) with its 2-sigma covariance ellipses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike

from fusion.errors import InputError
from vision.maps.base import Coverage, FloatArray, GeoMap, ImageArray, MapTile

CORNER_NAMES = ("top_left", "top_right", "bottom_right", "bottom_left")
COVERAGE_SAMPLES = 600
"""Grid cells along the longer side of the bounding box when sampling the ground coverage."""
MAX_MASK_SAMPLES = 4_000_000
"""Largest number of validity-mask pixels read per tile (a stride is used above it)."""
ELLIPSE_SIGMA = 2.0
"""Covariance ellipses in the preview are drawn at this many standard deviations."""

_OFF_MAP_BGR = (232, 232, 232)
_NODATA_BGR = (128, 128, 128)
_GAP_BASE_BGR = (215, 215, 250)
_GAP_LINE_BGR = (0, 0, 210)
_TRACK_BGR = (0, 230, 255)
_ELLIPSE_BGR = (255, 0, 255)
_ELEVATION_SOURCES = {
    "argument": "given on the command line / by the caller",
    "sidecar": "stated by the map's JSON",
    "builtin": "documented elevation of the built-in map",
    "map.toml": "from map.toml beside the map",
    "default": "nothing stated, 0.0 assumed; set it in map.toml",
    "constructor": "given to the GeoMap constructor",
}


# --------------------------------------------------------------------------------------------------
# map_info
# --------------------------------------------------------------------------------------------------


def _round(x: float, nd: int) -> float:
    return float(round(float(x), nd))


def _corner_dict(latlon: FloatArray) -> dict[str, list[float]]:
    return {k: [_round(p[0], 8), _round(p[1], 8)] for k, p in zip(CORNER_NAMES, latlon, strict=True)}


def map_format(geo_map: GeoMap) -> str:
    """The map's form from its source: wildnav_csv, four_corner, geotiff, procedural or other.

    (A four-corner map's source is always its JSON, also when loaded through the image.)
    """
    src = geo_map.source.lower()
    if src.startswith("builtin:procedural"):
        return "procedural"
    return {".csv": "wildnav_csv", ".json": "four_corner", ".tif": "geotiff",
            ".tiff": "geotiff"}.get(Path(src).suffix, "other")


def _nodata_fraction(tile: MapTile) -> float | None:
    if tile.is_gap:
        return None
    if tile.valid is None:
        return 0.0
    stride = max(1, math.ceil(math.sqrt(tile.valid.size / MAX_MASK_SAMPLES)))
    return float(1.0 - tile.valid[::stride, ::stride].mean())


def tile_info(geo_map: GeoMap, tile: MapTile) -> dict[str, Any]:
    """One tile's facts: size, corners, ground resolution, rotation, nodata share (module doc)."""
    ne = tile.corners_ne()  # TL, TR, BR, BL (north, east) m
    top, bottom = float(np.linalg.norm(ne[1] - ne[0])), float(np.linalg.norm(ne[2] - ne[3]))
    left, right = float(np.linalg.norm(ne[3] - ne[0])), float(np.linalg.norm(ne[2] - ne[1]))
    up = 0.5 * (ne[0] + ne[1]) - 0.5 * (ne[3] + ne[2])  # bottom-edge middle -> top-edge middle
    rotation = math.degrees(math.atan2(up[1], up[0]))  # image "up" clockwise from north
    centre = geo_map.latlon_from_ne(ne.mean(axis=0))
    gap = tile.is_gap
    return {
        "name": tile.name,
        "gap": gap,
        "width": tile.width,
        "height": tile.height,
        "gsd_m": None if gap else _round(tile.gsd_m(), 6),
        "gsd_x_m": None if gap else _round(0.5 * (top + bottom) / tile.width, 6),
        "gsd_y_m": None if gap else _round(0.5 * (left + right) / tile.height, 6),
        "rotation_deg": _round(rotation, 4) + 0.0,  # no "-0.0"
        "nodata_fraction": _nodata_fraction(tile),
        "centre_latlon": [_round(centre[0], 8), _round(centre[1], 8)],
        "corners_latlon": _corner_dict(tile.corners_latlon),
        "corners_ne_m": _corner_dict(ne),
    }


def coverage_shares(geo_map: GeoMap, samples: int = COVERAGE_SAMPLES) -> dict[str, float]:
    """Share of the bounding box's ground per :class:`Coverage` code, plus the grid spacing used."""
    if samples < 2:
        raise InputError(f"coverage sampling: {samples} samples per side must be >= 2")
    n0, n1, e0, e1 = geo_map.bounds_ne
    step = max(n1 - n0, e1 - e0) / samples
    north = n0 + (np.arange(max(1, round((n1 - n0) / step))) + 0.5) * step
    east = e0 + (np.arange(max(1, round((e1 - e0) / step))) + 0.5) * step
    nn, ee = np.meshgrid(north, east, indexing="ij")
    codes = geo_map.coverage_at_ne(np.stack([nn, ee], axis=-1))
    counts = np.bincount(codes.ravel().astype(np.int64), minlength=len(Coverage))
    total = float(codes.size)
    return {"grid_m": _round(step, 4),
            **{c.name.lower(): _round(counts[c] / total, 6) for c in Coverage}}


def map_info(geo_map: GeoMap, coverage_samples: int = COVERAGE_SAMPLES) -> dict[str, Any]:
    """Everything ``fbnav map info`` reports about ``geo_map``, as JSON-ready data (module doc)."""
    info: dict[str, Any] = dict(geo_map.describe())
    n0, n1, e0, e1 = geo_map.bounds_ne
    box_ne = np.array([[n1, e0], [n1, e1], [n0, e1], [n0, e0]])
    lats = np.concatenate([t.corners_latlon[:, 0] for t in geo_map.tiles])
    lons = np.concatenate([t.corners_latlon[:, 1] for t in geo_map.tiles])
    tiles = [tile_info(geo_map, t) for t in geo_map.tiles]
    imaged = [t for t in geo_map.tiles if not t.is_gap]
    gsds = np.array([t.gsd_m() for t in imaged])
    pixels = np.array([t.width * t.height for t in imaged], dtype=float)
    nodata = np.array([ti["nodata_fraction"] for ti in tiles if not ti["gap"]])
    coverage = coverage_shares(geo_map, coverage_samples)
    area_km2 = (n1 - n0) * (e1 - e0) / 1e6
    info.update({
        "format": map_format(geo_map),
        "origin_h_m": geo_map.ltp.h0_m,
        "extent_north_m": _round(n1 - n0, 3),
        "extent_east_m": _round(e1 - e0, 3),
        "bounds_ne_m": [_round(v, 3) for v in (n0, n1, e0, e1)],
        "bbox_area_km2": _round(area_km2, 6),
        "bbox_latlon": {"lat_min": _round(lats.min(), 8), "lat_max": _round(lats.max(), 8),
                        "lon_min": _round(lons.min(), 8), "lon_max": _round(lons.max(), 8)},
        "corners_latlon": _corner_dict(geo_map.latlon_from_ne(box_ne)),
        "gsd_m": {"min": _round(gsds.min(), 6), "max": _round(gsds.max(), 6),
                  "median": _round(float(np.median(gsds)), 6)},
        "tile_count": len(geo_map.tiles),
        "imaged_tile_count": len(imaged),
        "gap_count": len(geo_map.gaps),
        "nodata_fraction": _round(float(np.dot(nodata, pixels) / pixels.sum()), 6),
        "coverage": coverage,
        "valid_area_km2": _round(coverage["valid"] * area_km2, 6),
        "gap_area_km2": _round(coverage["gap"] * area_km2, 6),
        "tiles": tiles,
    })
    return info


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100.0 * x:.2f} %"


def _latlon_text(p: list[float]) -> str:
    return f"{abs(p[0]):.7f} {'N' if p[0] >= 0 else 'S'}, {abs(p[1]):.7f} {'E' if p[1] >= 0 else 'W'}"


def format_map_info(info: dict[str, Any]) -> str:
    """The readable text of ``fbnav map info`` for a :func:`map_info` result."""
    cov, gsd, box = info["coverage"], info["gsd_m"], info["bbox_latlon"]
    gaps = info["gaps"]
    elev_src = info["ground_elevation_source"]
    lines = [
        f"map            {info['name']} ({info['format']})",
        f"source         {info['source']}",
        f"CRS            {info['crs']}",
        f"NED origin     {_latlon_text([info['origin_lat_deg'], info['origin_lon_deg']])}, "
        f"h0 {info['origin_h_m']:.2f} m AMSL",
        f"ground         {info['ground_elevation_amsl_m']:.2f} m AMSL ({elev_src}: "
        f"{_ELEVATION_SOURCES.get(elev_src, 'unknown source')})",
        f"extent         {info['extent_north_m']:.1f} m north x {info['extent_east_m']:.1f} m east "
        f"({info['bbox_area_km2']:.3f} km² bounding box)",
        f"lat/lon box    lat {box['lat_min']:.7f} .. {box['lat_max']:.7f}, "
        f"lon {box['lon_min']:.7f} .. {box['lon_max']:.7f}",
    ]
    for key in CORNER_NAMES:
        lines.append(f"  {key:<13}{_latlon_text(info['corners_latlon'][key])}")
    lines += [
        f"resolution     {gsd['min']:.4f} .. {gsd['max']:.4f} m/px (median {gsd['median']:.4f}) "
        f"over {info['imaged_tile_count']} imaged tile(s)",
        f"tiles          {info['tile_count']} listed, {info['imaged_tile_count']} with imagery, "
        f"{info['gap_count']} gap(s)" + (f": {', '.join(gaps)}" if gaps else ""),
        f"coverage       of the bounding box: {_pct(cov['valid'])} valid, {_pct(cov['nodata'])} "
        f"nodata, {_pct(cov['gap'])} gap, {_pct(cov['off_map'])} off map (grid {cov['grid_m']:.2f} m)",
        f"nodata         {_pct(info['nodata_fraction'])} of the imaged tiles' pixels",
        f"georef error   {info['georef_max_error_px']:.3f} px (4-corner transform vs the source's "
        "georeference; 0 when the corners are the georeference)",
        "",
        f"{'tile':<24}{'size px':>12}{'gsd m/px':>10}{'rot deg':>9}{'nodata':>9}  centre"
        "   (a gap's size is nominal)",
    ]
    for t in info["tiles"]:
        size = f"{t['width']}x{t['height']}"
        if t["gap"]:
            lines.append(f"{t['name']:<24}{size:>12}  {'GAP: no imagery':<26}  "
                         f"{_latlon_text(t['centre_latlon'])}")
        else:
            rot = round(t["rotation_deg"], 2) + 0.0  # never "-0.00"
            lines.append(f"{t['name']:<24}{size:>12}{t['gsd_m']:>10.4f}{rot:>9.2f}"
                         f"{_pct(t['nodata_fraction']):>9}  {_latlon_text(t['centre_latlon'])}")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------------
# preview_image
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PreviewGrid:
    """The preview's north-up raster: pixel (col i, row j) centre at
    ``north = north_max_m - j * gsd_m``, ``east = east_min_m + i * gsd_m`` (map NED, metres)."""

    north_min_m: float
    north_max_m: float
    east_min_m: float
    east_max_m: float
    gsd_m: float

    def pixel_from_ne(self, ne: ArrayLike) -> FloatArray:
        """Preview pixel ``(i, j)`` of ground points ``(..., 2)`` (north, east) m."""
        p = np.asarray(ne, dtype=float)
        return np.stack([(p[..., 1] - self.east_min_m) / self.gsd_m,
                         (self.north_max_m - p[..., 0]) / self.gsd_m], axis=-1)


def _check_track(track_ne: ArrayLike | None, cov_ne: ArrayLike | None
                 ) -> tuple[FloatArray | None, FloatArray | None]:
    if track_ne is None:
        if cov_ne is not None:
            raise InputError("preview: covariances given without a track")
        return None, None
    track = np.asarray(track_ne, dtype=float)
    if track.ndim != 2 or track.shape[1] != 2 or track.shape[0] < 1:
        raise InputError(f"preview: track must be N x 2 (north, east) m, got shape {track.shape}")
    if not np.all(np.isfinite(track)):
        raise InputError("preview: track contains NaN or inf")
    if cov_ne is None:
        return track, None
    cov = np.asarray(cov_ne, dtype=float)
    if cov.shape != (track.shape[0], 2, 2):
        raise InputError(f"preview: covariances must be {track.shape[0]} x 2 x 2, got {cov.shape}")
    if not np.all(np.isfinite(cov)) or not np.allclose(cov, cov.transpose(0, 2, 1), atol=1e-9):
        raise InputError("preview: covariances must be finite and symmetric")
    if np.linalg.eigvalsh(cov).min() < -1e-9 * max(1.0, float(np.abs(cov).max())):
        raise InputError("preview: a covariance is not positive semi-definite")
    return track, cov


def preview_grid(geo_map: GeoMap, max_side_px: int = 1600, track_ne: ArrayLike | None = None,
                 cov_ne: ArrayLike | None = None) -> PreviewGrid:
    """The raster :func:`preview_image` draws on: the map's box grown to hold the track and its
    2-sigma ellipses, plus a 3 % margin; never finer than the map's own finest gsd."""
    if not (isinstance(max_side_px, int | np.integer) and 200 <= max_side_px <= 10000):
        raise InputError(f"preview: max side {max_side_px} px must be an integer in [200, 10000]")
    track, cov = _check_track(track_ne, cov_ne)
    n0, n1, e0, e1 = geo_map.bounds_ne
    if track is not None:
        reach = np.zeros(len(track)) if cov is None else ELLIPSE_SIGMA * np.sqrt(
            np.linalg.eigvalsh(cov).max(axis=1).clip(0.0))
        n0, n1 = min(n0, float((track[:, 0] - reach).min())), max(n1, float((track[:, 0] + reach).max()))
        e0, e1 = min(e0, float((track[:, 1] - reach).min())), max(e1, float((track[:, 1] + reach).max()))
    side = max(n1 - n0, e1 - e0)
    margin = 0.03 * side
    gsd = max((side + 2 * margin) / (max_side_px - 2), geo_map.gsd_m)
    return PreviewGrid(n0 - margin, n1 + margin, e0 - margin, e1 + margin, gsd)


def _text(img: ImageArray, text: str, org: tuple[int, int], scale: float,
          color: tuple[int, int, int] = (0, 0, 0)) -> None:
    th = max(1, round(1.6 * scale))
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), th + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, th, cv2.LINE_AA)


def nice_length_m(target_m: float) -> float:
    """The largest 1, 2 or 5 x 10^k metres not above ``target_m`` (a scale bar's length)."""
    if not (target_m > 0 and math.isfinite(target_m)):
        raise InputError(f"scale bar: target length {target_m} m must be positive")
    k = math.floor(math.log10(target_m))
    for m in (5.0, 2.0, 1.0):
        if m * 10.0**k <= target_m * (1 + 1e-12):
            return m * 10.0**k
    return 10.0**k  # pragma: no cover  (1 * 10^k <= target always holds)


def _scale_bar(img: ImageArray, gsd_m: float, scale: float) -> None:
    h, w = img.shape[:2]
    length_m = nice_length_m(0.25 * w * gsd_m)
    length_px = round(length_m / gsd_m)
    pad, bar_h = round(12 * scale), max(4, round(8 * scale))
    x0, y0 = pad * 2, h - pad * 2
    label = f"{length_m:g} m" if length_m < 1000 else f"{length_m / 1000:g} km"
    cv2.rectangle(img, (x0 - pad, y0 - bar_h - round(34 * scale)), (x0 + length_px + pad, y0 + pad),
                  (255, 255, 255), -1)
    for s in range(4):  # alternating black/white quarters
        xa, xb = x0 + s * length_px // 4, x0 + (s + 1) * length_px // 4
        cv2.rectangle(img, (xa, y0 - bar_h), (xb, y0), (0, 0, 0) if s % 2 == 0 else (255, 255, 255), -1)
    cv2.rectangle(img, (x0, y0 - bar_h), (x0 + length_px, y0), (0, 0, 0), 1)
    _text(img, label, (x0, y0 - bar_h - round(8 * scale)), 0.6 * scale)


def _north_arrow(img: ImageArray, scale: float) -> None:
    w = img.shape[1]
    size = round(46 * scale)
    cx, top = w - round(40 * scale), round(20 * scale)
    tip, base = (cx, top + round(22 * scale)), top + round(22 * scale) + size
    half = size // 3
    cv2.fillConvexPoly(img, np.array([tip, (cx - half, base), (cx, base - size // 3)]), (0, 0, 0))
    cv2.fillConvexPoly(img, np.array([tip, (cx + half, base), (cx, base - size // 3)]), (255, 255, 255))
    cv2.polylines(img, [np.array([tip, (cx + half, base), (cx, base - size // 3), (cx - half, base)])],
                  True, (0, 0, 0), 1, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize("N", cv2.FONT_HERSHEY_SIMPLEX, 0.7 * scale, max(1, round(2 * scale)))
    _text(img, "N", (cx - tw // 2, top + round(16 * scale)), 0.7 * scale)


def _footprint(grid: PreviewGrid, tiles: list[MapTile], shape: tuple[int, ...]) -> np.ndarray:
    """Preview pixels inside any of ``tiles``' footprints (their NE quadrilaterals, filled)."""
    mask = np.zeros(shape[:2], np.uint8)
    for t in tiles:  # one call per tile: a multi-contour fillPoly would XOR the overlaps
        poly = np.rint(grid.pixel_from_ne(t.corners_ne()) * 16).astype(np.int32)
        cv2.fillPoly(mask, [poly], 255, cv2.LINE_8, shift=4)
    return mask > 0


def _paint_coverage(geo_map: GeoMap, grid: PreviewGrid, img: ImageArray, valid: np.ndarray) -> None:
    """Colour every pixel without imagery by what the map has there (off map, gap, nodata).

    Same precedence as :meth:`GeoMap.coverage_at_ne` (imaged tile beats gap beats off map), but
    with the footprints rasterised as polygons (a tile's footprint is a quadrilateral in NE).
    """
    imaged = _footprint(grid, [t for t in geo_map.tiles if not t.is_gap], img.shape)
    gap = _footprint(grid, geo_map.gaps, img.shape) & ~imaged & ~valid
    img[~valid & imaged] = _NODATA_BGR  # also edge pixels the coarse crop lost
    img[~valid & ~imaged & ~gap] = _OFF_MAP_BGR
    jj, ii = np.nonzero(gap)
    hatch = ((ii + jj) % 14) < 3
    img[jj, ii] = _GAP_BASE_BGR
    img[jj[hatch], ii[hatch]] = _GAP_LINE_BGR


def _outline_gaps(geo_map: GeoMap, grid: PreviewGrid, img: ImageArray, scale: float) -> None:
    for t in geo_map.gaps:
        px = grid.pixel_from_ne(t.corners_ne())
        cv2.polylines(img, [np.rint(px * 16).astype(np.int32)], True, _GAP_LINE_BGR,
                      max(1, round(2 * scale)), cv2.LINE_AA, shift=4)
        label = f"gap {Path(t.name).stem}"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, 1)
        if tw < 0.8 * np.ptp(px[:, 0]):
            c = px.mean(axis=0)
            _text(img, label, (round(c[0] - tw / 2), round(c[1] + th / 2)), 0.5 * scale, _GAP_LINE_BGR)


def _ellipse_px(grid: PreviewGrid, centre_ne: FloatArray, cov: FloatArray) -> FloatArray:
    """The ``ELLIPSE_SIGMA`` ellipse of ``cov`` (m²) around ``centre_ne`` as preview pixels (72, 2)."""
    lam, vec = np.linalg.eigh(cov)
    a = np.linspace(0.0, 2 * math.pi, 72, endpoint=False)
    unit = np.stack([np.cos(a), np.sin(a)], axis=-1)
    ne = centre_ne + ELLIPSE_SIGMA * (unit * np.sqrt(lam.clip(0.0))) @ vec.T
    return grid.pixel_from_ne(ne)


def default_ellipse_every(n_points: int) -> int:
    """Ellipse spacing (points) that draws about 25 ellipses along a track of ``n_points``."""
    return max(1, n_points // 25)


def _draw_track(grid: PreviewGrid, img: ImageArray, track: FloatArray, cov: FloatArray | None,
                every: int | None, scale: float) -> None:
    px = np.rint(grid.pixel_from_ne(track) * 16).astype(np.int32)
    lw = max(1, round(2 * scale))
    if cov is not None:
        step = every if every is not None else default_ellipse_every(len(track))
        for k in sorted(set(range(0, len(track), step)) | {len(track) - 1}):
            e = np.rint(_ellipse_px(grid, track[k], cov[k]) * 16).astype(np.int32)
            cv2.polylines(img, [e], True, _ELLIPSE_BGR, lw, cv2.LINE_AA, shift=4)
    if len(track) > 1:
        cv2.polylines(img, [px], False, (0, 0, 0), lw + 2, cv2.LINE_AA, shift=4)
        cv2.polylines(img, [px], False, _TRACK_BGR, lw, cv2.LINE_AA, shift=4)
    r = round(6 * scale) * 16
    cv2.circle(img, tuple(px[0]), r, (0, 170, 0), -1, cv2.LINE_AA, shift=4)
    cv2.circle(img, tuple(px[-1]), r, (0, 0, 0), lw, cv2.LINE_AA, shift=4)


def _legend(img: ImageArray, geo_map: GeoMap, grid: PreviewGrid, scale: float, track: bool,
            cov: bool, every: int | None) -> None:
    items: list[tuple[str, tuple[int, int, int] | None]] = [
        (f"{geo_map.name}  ({grid.gsd_m:.2f} m/px preview, map {geo_map.gsd_m:.3f} m/px)", None)]
    if geo_map.gaps:
        items.append(("map gap (no imagery)", _GAP_LINE_BGR))
    items.append(("nodata", _NODATA_BGR))
    if track:
        items.append(("track (green dot: start)", _TRACK_BGR))
    if cov:
        items.append((f"{ELLIPSE_SIGMA:g}-sigma ellipse" + (f" every {every} points" if every else ""),
                      _ELLIPSE_BGR))
    line_h, x0, y = round(22 * scale), round(12 * scale), round(12 * scale)
    width = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, 1)[0][0] for t, _ in items)
    cv2.rectangle(img, (x0 - 6, y - 4), (x0 + width + round(30 * scale), y + line_h * len(items) + 4),
                  (255, 255, 255), -1)
    for k, (text, colour) in enumerate(items):
        yy = y + line_h * (k + 1) - round(6 * scale)
        xt = x0
        if colour is not None:
            cv2.rectangle(img, (x0, yy - round(12 * scale)), (x0 + round(16 * scale), yy), colour, -1)
            xt = x0 + round(24 * scale)
        cv2.putText(img, text, (xt, yy), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (0, 0, 0),
                    max(1, round(scale)), cv2.LINE_AA)


def preview_image(geo_map: GeoMap, max_side_px: int = 1600, track_ne: ArrayLike | None = None,
                  cov_ne: ArrayLike | None = None, ellipse_every: int | None = None) -> ImageArray:
    """A north-up BGR picture of the map, at most ``max_side_px`` on its longer side (module doc).

    ``track_ne`` is (N, 2) north/east metres in the map's NED frame, ``cov_ne`` (N, 2, 2) their
    horizontal covariances (m²); a 2-sigma ellipse is drawn every ``ellipse_every`` points (default
    about 25 ellipses) and at the last one. Use :func:`preview_grid` to locate ground points in it.
    """
    if ellipse_every is not None and not (isinstance(ellipse_every, int) and ellipse_every >= 1):
        raise InputError(f"preview: ellipse spacing {ellipse_every} must be a positive integer")
    grid = preview_grid(geo_map, max_side_px, track_ne, cov_ne)
    track, cov = _check_track(track_ne, cov_ne)
    raster = geo_map.ground_crop(grid.north_min_m, grid.north_max_m, grid.east_min_m,
                                 grid.east_max_m, grid.gsd_m)
    img = np.ascontiguousarray(raster.image[:max_side_px, :max_side_px])
    valid = raster.valid[:max_side_px, :max_side_px]
    _paint_coverage(geo_map, grid, img, valid)
    scale = max(0.75, max(img.shape[:2]) / 1400.0)  # annotation size
    _outline_gaps(geo_map, grid, img, scale)
    if track is not None:
        _draw_track(grid, img, track, cov, ellipse_every, scale)
    every = None if track is None else ellipse_every or default_ellipse_every(len(track))
    _legend(img, geo_map, grid, scale, track is not None, cov is not None, every)
    _scale_bar(img, grid.gsd_m, scale)
    _north_arrow(img, scale)
    return img
