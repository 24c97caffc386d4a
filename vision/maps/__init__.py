"""Geo-referenced maps: loaders for every supported form, and the built-in procedural map.

:func:`load_map` picks the loader from the spec:

- ``*.csv`` (or a folder holding ``map.csv``): WildNav north-up tiles (:mod:`vision.maps.wildnav`);
- ``*.json``, or an image (``.png/.jpg/.jpeg/.tif/.tiff``) with a sidecar ``<stem>.json``: a
  four-corner map (:mod:`vision.maps.corners`);
- ``*.tif/*.tiff`` with a CRS: a GeoTIFF through rasterio (:mod:`vision.maps.geotiff`, optional
  extra ``pip install fbnav[geotiff]``). A ``.tif`` without a CRS falls back to its JSON sidecar;
- ``builtin:procedural`` with optional query ``?seed=3&with_gap=1&gsd_m=0.5&size_m=600x800``
  (``size_m`` is north x east, or one number for a square): :func:`procedural_map`.

Ground elevation (metres AMSL, the flat ground the map lies on), first found wins:

1. the ``ground_elevation_amsl_m`` argument;
2. the map's own statement: ``ground_elevation_amsl_m`` in a four-corner JSON, or the documented
   elevation of the built-in map;
3. a ``map.toml`` in the map's folder, a tiny optional file with a single key::

       # map.toml: facts about the map(s) in this folder
       ground_elevation_amsl_m = 12.5

4. otherwise 0.0.

``GeoMap.ground_elevation_source`` records which: ``"argument"``, ``"sidecar"``, ``"builtin"``,
``"map.toml"`` or ``"default"`` (so a caller can warn that 0.0 was assumed).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from urllib.parse import parse_qsl

from fusion.errors import MapError
from vision.maps.base import Coverage, GeoMap, GroundRaster, MapTile, map_from_array
from vision.maps.corners import load_corner_map, read_corner_json
from vision.maps.geotiff import GeoreferenceWarning, geotiff_crs, load_geotiff, rasterio_available
from vision.maps.procedural import procedural_image, procedural_map
from vision.maps.wildnav import MapGapWarning, load_wildnav_csv

__all__ = [
    "Coverage", "GeoMap", "GeoreferenceWarning", "GroundRaster", "MapGapWarning", "MapTile",
    "load_map", "map_from_array", "procedural_image", "procedural_map", "read_map_toml",
]

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff"}
MAP_TOML = "map.toml"
_BUILTIN = "builtin:"


def read_map_toml(folder: Path) -> float | None:
    """``ground_elevation_amsl_m`` from ``folder/map.toml``, or None when there is no such file."""
    path = folder / MAP_TOML
    if not path.is_file():
        return None
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise MapError(f"{path}: not a readable TOML file ({exc})") from None
    unknown = sorted(set(data) - {"ground_elevation_amsl_m"})
    if unknown:
        raise MapError(f"{path}: unknown key(s) {', '.join(unknown)}")
    value = data.get("ground_elevation_amsl_m")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise MapError(f"{path}: ground_elevation_amsl_m must be a number, got {value!r}")
    return float(value)


def _elevation(argument: float | None, own: float | None, folder: Path | None,
               default: float = 0.0, own_label: str = "sidecar") -> tuple[float, str]:
    if argument is not None:
        if not math.isfinite(argument):
            raise MapError(f"ground elevation {argument} m must be finite")
        return float(argument), "argument"
    if own is not None:
        return own, own_label
    toml_value = read_map_toml(folder) if folder is not None else None
    if toml_value is not None:
        return toml_value, MAP_TOML
    return default, "default"


def _load_builtin(spec: str, elevation: float | None) -> GeoMap:
    name, _, query = spec[len(_BUILTIN):].partition("?")
    if name != "procedural":
        raise MapError(f"{spec}: unknown built-in map {name!r} (known: procedural)")
    kwargs: dict[str, object] = {}
    try:
        for key, value in parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)):
            if key == "seed":
                kwargs["seed"] = int(value)
            elif key == "with_gap":
                if value.lower() not in ("0", "1", "true", "false"):
                    raise ValueError(value)
                kwargs["with_gap"] = value.lower() in ("1", "true")
            elif key == "gsd_m":
                kwargs["gsd_m"] = float(value)
            elif key == "size_m":
                parts = [float(v) for v in value.lower().split("x")]
                if len(parts) not in (1, 2):
                    raise ValueError(value)
                kwargs["size_m"] = (parts[0], parts[-1])
            else:
                raise MapError(f"{spec}: unknown option {key!r} (seed, with_gap, gsd_m, size_m)")
    except ValueError as exc:
        raise MapError(f"{spec}: bad option value ({exc})") from None
    if elevation is not None:  # the built-in world is flat: this only sets the frame's height
        kwargs["ground_elevation_amsl_m"] = _elevation(elevation, None, None)[0]
    gmap = procedural_map(**kwargs)  # type: ignore[arg-type]
    if elevation is not None:
        gmap.ground_elevation_source = "argument"
    return gmap


def _load_image(path: Path, elevation: float | None) -> GeoMap:
    sidecar = path.with_suffix(".json")
    if path.suffix.lower() in (".tif", ".tiff"):
        if rasterio_available():
            if geotiff_crs(path) is not None:
                value, source = _elevation(elevation, None, path.parent)
                gmap = load_geotiff(path, value)
                gmap.ground_elevation_source = source
                return gmap
        elif not sidecar.is_file():
            raise MapError(
                f"{path}: reading GeoTIFF maps needs rasterio (pip install fbnav[geotiff])"
            )
    if not sidecar.is_file():
        raise MapError(f"{path}: image has no georeference: expected a sidecar {sidecar.name} "
                       "with its four corners")
    return _load_corners(sidecar, elevation, image=path)


def _load_corners(json_path: Path, elevation: float | None, image: Path | None = None) -> GeoMap:
    spec = read_corner_json(json_path, image)
    value, source = _elevation(elevation, spec.ground_elevation_amsl_m, json_path.parent)
    gmap = load_corner_map(spec, value)
    gmap.ground_elevation_source = source
    return gmap


def load_map(spec: str | Path, ground_elevation_amsl_m: float | None = None) -> GeoMap:
    """Load a map from a file, folder or ``builtin:`` spec (see the module docstring).

    Raises :class:`~fusion.errors.MapError` (one line, naming the file) for anything unusable;
    WildNav tiles that are listed but unreadable warn with :class:`MapGapWarning` instead.
    """
    text = str(spec)
    if text.startswith(_BUILTIN):
        return _load_builtin(text, ground_elevation_amsl_m)
    path = Path(text).expanduser()
    if path.is_dir():
        if not (path / "map.csv").is_file():
            raise MapError(f"{path}: folder has no map.csv; give the map file itself")
        path = path / "map.csv"
    if not path.exists():
        raise MapError(f"{path}: map file not found")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        value, source = _elevation(ground_elevation_amsl_m, None, path.parent)
        gmap = load_wildnav_csv(path, value)
        gmap.ground_elevation_source = source
        return gmap
    if suffix == ".json":
        return _load_corners(path, ground_elevation_amsl_m)
    if suffix in IMAGE_SUFFIXES:
        return _load_image(path, ground_elevation_amsl_m)
    raise MapError(f"{path}: unknown map type {suffix or '(no extension)'!r} (use .csv, .json, "
                   ".png/.jpg/.tif with a .json sidecar, a GeoTIFF, or builtin:procedural)")
