"""A loaded map stored as files and read back bit-identically (used by ``fbnav bench replay`` to
load the built-in procedural map from a file, the way a flight loads its map, instead of
generating it in every run).

Layout of a *tile set* folder (written by :func:`write_map_files`):

- one standard **four-corner map** per tile (:mod:`vision.maps.corners`): ``<tile>.json`` with the
  tile's four corner lat/lons (JSON floats written with ``repr``, so they read back exactly), its
  name and the ground elevation, next to ``<tile>.tif``, the tile's pixels as an uncompressed TIFF
  (lossless; BGR, or BGRA with alpha 255 where the tile's validity mask is set). Each such JSON
  loads on its own with ``vision.maps.load_map`` like any four-corner map;
- ``tileset.json``: what one four-corner file cannot say — the map's name, ``source`` string, NED
  origin, ground elevation and its source, CRS, and the tiles in order (a map gap: its corners
  and nominal size, no image).

:func:`read_map_files` loads every tile through ``vision.maps.load_map`` and rebuilds the
:class:`~vision.maps.GeoMap` with the stored origin, so the result equals the map that was
written: same tiles in the same order, identical pixels, corners, homographies and NED frame.
:func:`map_differences` lists what differs between two maps (empty: bit-identical); the writer
checks it before a folder is used.

Uncompressed TIFF because it is the cheapest lossless form to read (the procedural map's four
2408² tiles: 70 MB on disk, ~0.1 s to read, against ~0.85 s for PNG and ~1.5 s to generate).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fusion.errors import InputError
from vision.maps import GeoMap, MapTile, load_map
from vision.maps.corners import CORNER_KEYS

TILESET = "tileset.json"
FORMAT = "fbnav.tileset/1"


def write_map_files(geo_map: GeoMap, folder: str | Path) -> Path:
    """Write ``geo_map`` into ``folder`` (created, must be empty or absent); returns the
    ``tileset.json`` path. Raises :class:`InputError` if the files do not read back identical."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    if any(out.iterdir()):
        raise InputError(f"{out}: map folder must be empty")
    tiles: list[dict[str, Any]] = []
    for k, t in enumerate(geo_map.tiles):
        stem = f"tile{k:03d}"
        corners = {key: [float(lat), float(lon)]
                   for key, (lat, lon) in zip(CORNER_KEYS, t.corners_latlon.tolist(),
                                              strict=True)}
        entry: dict[str, Any] = {"name": t.name, "width": int(t.width), "height": int(t.height),
                                 "corners": corners}
        if t.image is not None:
            image = np.asarray(t.image)
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise InputError(f"{t.name}: only BGR uint8 tiles can be stored")
            if t.valid is not None:
                alpha = np.where(np.asarray(t.valid, bool), 255, 0).astype(np.uint8)
                image = np.dstack([image, alpha])
            if not cv2.imwrite(str(out / f"{stem}.tif"), image,
                               [cv2.IMWRITE_TIFF_COMPRESSION, 1]):
                raise InputError(f"{out / stem}.tif: OpenCV cannot write a TIFF here")
            (out / f"{stem}.json").write_text(json.dumps(
                {"image": f"{stem}.tif", "corners": corners, "name": t.name,
                 "ground_elevation_amsl_m": geo_map.ground_elevation_amsl_m}, indent=1))
            entry["json"] = f"{stem}.json"
        tiles.append(entry)
    manifest = {"format": FORMAT, "name": geo_map.name, "source": geo_map.source,
                "crs": geo_map.crs, "origin_latlon": [geo_map.ltp.lat0_deg, geo_map.ltp.lon0_deg],
                "ground_elevation_amsl_m": geo_map.ground_elevation_amsl_m,
                "ground_elevation_source": geo_map.ground_elevation_source,
                "georef_max_error_px": geo_map.georef_max_error_px, "tiles": tiles}
    path = out / TILESET
    path.write_text(json.dumps(manifest, indent=1))
    problems = map_differences(geo_map, read_map_files(path))
    if problems:
        raise InputError(f"{path}: the stored map does not read back identical "
                         f"({'; '.join(problems[:3])})")
    return path


def read_map_files(path: str | Path) -> GeoMap:
    """The map of a ``tileset.json`` (or its folder) written by :func:`write_map_files`."""
    p = Path(path)
    if p.is_dir():
        p = p / TILESET
    try:
        manifest = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{p}: not a readable tile set ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise InputError(f"{p}: not an {FORMAT} file")
    elevation = float(manifest["ground_elevation_amsl_m"])
    tiles: list[MapTile] = []
    for entry in manifest["tiles"]:
        corners = np.array([entry["corners"][k] for k in CORNER_KEYS], dtype=float)
        if "json" in entry:
            one = load_map(p.parent / entry["json"], elevation)
            tile = one.tiles[0]
            if tile.name != entry["name"] or not np.array_equal(tile.corners_latlon, corners):
                raise InputError(f"{p}: tile {entry['json']} does not match the tile set")
            tiles.append(MapTile(name=tile.name, corners_latlon=tile.corners_latlon,
                                 width=tile.width, height=tile.height, image=tile.image,
                                 valid=tile.valid))
        else:  # a map gap: footprint only
            tiles.append(MapTile(name=entry["name"], corners_latlon=corners,
                                 width=int(entry["width"]), height=int(entry["height"])))
    lat0, lon0 = (float(v) for v in manifest["origin_latlon"])
    gmap = GeoMap(manifest["name"], tiles, elevation, source=manifest["source"],
                  crs=manifest["crs"], origin_latlon=(lat0, lon0))
    gmap.ground_elevation_source = manifest["ground_elevation_source"]
    gmap.georef_max_error_px = float(manifest["georef_max_error_px"])
    return gmap


def _same_array(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))


def map_differences(a: GeoMap, b: GeoMap) -> list[str]:
    """What differs between two maps, bit for bit (empty list: identical)."""
    out = [f"{name}: {getattr(a, name)!r} != {getattr(b, name)!r}"
           for name in ("name", "source", "crs", "ground_elevation_amsl_m",
                        "ground_elevation_source", "georef_max_error_px", "ltp", "bounds_ne")
           if getattr(a, name) != getattr(b, name)]
    if len(a.tiles) != len(b.tiles):
        return [*out, f"{len(a.tiles)} tiles != {len(b.tiles)}"]
    for ta, tb in zip(a.tiles, b.tiles, strict=True):
        for name in ("name", "width", "height"):
            if getattr(ta, name) != getattr(tb, name):
                out.append(f"tile {ta.name}: {name} differs")
        for name in ("corners_latlon", "pixel_from_ne", "image", "valid"):
            if not _same_array(getattr(ta, name), getattr(tb, name)):
                out.append(f"tile {ta.name}: {name} differs")
    return out


def cached_map_files(geo_map: GeoMap, folder: str | Path) -> Path:
    """``folder/tileset.json`` holding ``geo_map``, written (and checked) on first use under a
    temporary name, then renamed; an existing complete folder is reused as it is."""
    final = Path(folder)
    if (final / TILESET).is_file():
        return final / TILESET
    tmp = final.with_name(final.name + f".partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    write_map_files(geo_map, tmp)
    try:
        tmp.rename(final)
    except OSError:  # another process finished first: use its copy
        shutil.rmtree(tmp, ignore_errors=True)
    return final / TILESET

