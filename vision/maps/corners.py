"""Four-corner maps (the paper's form): one image and the lat/lon of its four outer corners.

A JSON file describes the image::

    {
      "image": "photo.png",
      "corners": {"top_left": [60.4040, 22.4600], "top_right": [60.4045, 22.4640],
                  "bottom_right": [60.4020, 22.4650], "bottom_left": [60.4015, 22.4610]},
      "ground_elevation_amsl_m": 12.0
    }

``image`` is relative to the JSON's folder. Corners are ``[lat, lon]`` in degrees, the outer
corners of the image's corner pixels (top-left is the corner above-left of pixel (0, 0) as the
image is stored). The image need not be north-up: pixel <-> ground is the projective transform
(homography) through the four corners in the map's local NED frame, so an oblique photo that was
rectified to a plane or a rotated orthophoto both work. ``ground_elevation_amsl_m`` is optional.

Either pass the JSON itself, or the image when a *sidecar* ``<image stem>.json`` sits next to it;
a sidecar may leave out ``image`` (it then describes the image beside it). Unknown keys are
refused (a typo should not silently drop a setting).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusion.errors import MapError
from vision.maps.base import FloatArray, GeoMap, MapTile
from vision.maps.wildnav import read_map_image

CORNER_KEYS = ("top_left", "top_right", "bottom_right", "bottom_left")
_TOP_KEYS = {"image", "corners", "ground_elevation_amsl_m", "name"}


@dataclass(frozen=True, slots=True)
class CornerSpec:
    """A parsed four-corner JSON: image path, corners (TL, TR, BR, BL; lat, lon deg), elevation."""

    json_path: Path
    image_path: Path
    corners_latlon: FloatArray
    ground_elevation_amsl_m: float | None
    name: str


def _latlon(value: Any, key: str, json_path: Path) -> tuple[float, float]:
    ok = (isinstance(value, list | tuple) and len(value) == 2
          and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value))
    if not ok:
        raise MapError(f"{json_path}: corner {key} must be [lat, lon], got {value!r}")
    lat, lon = float(value[0]), float(value[1])
    if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
        raise MapError(f"{json_path}: corner {key} {value!r} is not a latitude/longitude")
    return lat, lon


def read_corner_json(json_path: str | Path, image_path: str | Path | None = None) -> CornerSpec:
    """Parse a four-corner JSON; ``image_path`` is the image when the JSON is its sidecar."""
    jp = Path(json_path)
    try:
        data = json.loads(jp.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MapError(f"{jp}: map file not found") from None
    except json.JSONDecodeError as exc:
        raise MapError(f"{jp}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"{jp}: cannot read the map JSON ({exc})") from None
    if not isinstance(data, dict):
        raise MapError(f"{jp}: a four-corner map JSON must be an object")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise MapError(f"{jp}: unknown key(s) {', '.join(unknown)}")
    named = data.get("image")
    if named is not None and not (isinstance(named, str) and named.strip()):
        raise MapError(f"{jp}: 'image' must be a file name, got {named!r}")
    if image_path is None:
        if named is None:
            raise MapError(f"{jp}: no 'image' given")
        img = jp.parent / named
    else:
        img = Path(image_path)
        if named is not None and (jp.parent / named).resolve() != img.resolve():
            raise MapError(f"{jp}: names image {named!r}, not the image {img.name} it sits beside")
    corners = data.get("corners")
    if not isinstance(corners, dict):
        raise MapError(f"{jp}: 'corners' must be an object with {', '.join(CORNER_KEYS)}")
    extra = sorted(set(corners) - set(CORNER_KEYS))
    absent = [k for k in CORNER_KEYS if k not in corners]
    if extra or absent:
        raise MapError(
            f"{jp}: corners need exactly {', '.join(CORNER_KEYS)}"
            + (f"; missing {', '.join(absent)}" if absent else "")
            + (f"; unknown {', '.join(extra)}" if extra else "")
        )
    latlon = np.array([_latlon(corners[k], k, jp) for k in CORNER_KEYS], dtype=float)
    elev = data.get("ground_elevation_amsl_m")
    if elev is not None:
        if isinstance(elev, bool) or not isinstance(elev, int | float) or not math.isfinite(elev):
            raise MapError(f"{jp}: ground_elevation_amsl_m must be a number, got {elev!r}")
        elev = float(elev)
    name = data.get("name", img.stem)
    if not isinstance(name, str):
        raise MapError(f"{jp}: 'name' must be a string")
    return CornerSpec(jp, img, latlon, elev, name)


def load_corner_map(spec: CornerSpec, ground_elevation_amsl_m: float) -> GeoMap:
    """Build the one-tile map of a parsed four-corner JSON at the given ground elevation."""
    if not spec.image_path.is_file():
        raise MapError(f"{spec.image_path}: map image not found (named by {spec.json_path})")
    decoded = read_map_image(spec.image_path)
    if decoded is None:
        raise MapError(f"{spec.image_path}: cannot be decoded as an image")
    image, valid = decoded
    tile = MapTile(name=spec.name, corners_latlon=spec.corners_latlon, width=image.shape[1],
                   height=image.shape[0], image=image, valid=valid)
    return GeoMap(spec.name, [tile], ground_elevation_amsl_m, source=spec.json_path)
