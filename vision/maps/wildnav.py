"""WildNav tile maps: a CSV listing north-up image tiles by their corner latitudes/longitudes.

Format (as in the WildNav project, ``map.csv`` next to the tiles)::

    Filename, Top_left_lat,Top_left_lon,Bottom_right_lat,Bottom_right_long
    "sat_map_00.png",   60.403962,    22.460441,   60.402409,    22.464059

Header names are matched case-insensitively after stripping spaces (``Bottom_right_lon`` is accepted
for ``Bottom_right_long``); values may be quoted and padded; rows may come in any order. Image paths
are relative to the CSV's folder. Each tile is north-up: its corners are (top-left lat, lon),
(top-left lat, bottom-right lon), (bottom-right lat, lon), (bottom-right lat, top-left lon) and, as
everywhere in fbnav, they are the *outer* corners of the corner pixels. Every tile's transform is
built from its own pixel size (WildNav tiles differ in size).

Pixels: 8- or 16-bit grey, BGR or BGRA; with an alpha channel a pixel is valid where alpha > 0.

Gaps: a listed tile whose file is missing, **or exists but cannot be decoded** (a corrupt file),
is a map gap. Loading goes on; one :class:`MapGapWarning` per load names every such tile. A gap
keeps its footprint (queries there answer GAP rather than OFF_MAP); its nominal pixel size is the
median of the tiles that loaded (only the footprint matters). If no tile at all can be read the
load fails with a :class:`~fusion.errors.MapError`, as it does for an empty CSV, missing columns
or bad numbers.
"""

from __future__ import annotations

import csv
import math
import warnings
from pathlib import Path

import cv2
import numpy as np

from fusion.errors import MapError
from vision.maps.base import BoolArray, GeoMap, ImageArray, MapTile

_COLUMNS = {
    "filename": ("filename",),
    "top_left_lat": ("top_left_lat",),
    "top_left_lon": ("top_left_lon", "top_left_long"),
    "bottom_right_lat": ("bottom_right_lat",),
    "bottom_right_lon": ("bottom_right_long", "bottom_right_lon"),
}


class MapGapWarning(UserWarning):
    """Some tiles listed by a map could not be read; they are map gaps (no imagery there)."""


def read_map_image(path: Path) -> tuple[ImageArray, BoolArray | None] | None:
    """Decode an image file into (H×W×3 uint8 BGR, validity or None = all valid).

    Returns None when the file exists but OpenCV cannot decode it. 16-bit images are reduced to
    their top 8 bits; alpha (4th channel) > 0 marks valid pixels.
    """
    decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if decoded is None or decoded.size == 0:
        return None
    raw = np.asarray(decoded)
    if raw.dtype == np.uint16:
        raw = (raw.astype(np.uint16) >> 8).astype(np.uint8)
    elif raw.dtype != np.uint8:
        return None
    valid: BoolArray | None = None
    if raw.ndim == 2:
        bgr = cv2.cvtColor(raw, cv2.COLOR_GRAY2BGR)
    elif raw.shape[2] == 4:
        bgr = np.ascontiguousarray(raw[:, :, :3])
        alpha_ok = raw[:, :, 3] > 0
        valid = None if bool(alpha_ok.all()) else alpha_ok
    elif raw.shape[2] == 3:
        bgr = raw
    elif raw.shape[2] == 2:  # grey + alpha
        bgr = cv2.cvtColor(np.ascontiguousarray(raw[:, :, 0]), cv2.COLOR_GRAY2BGR)
        alpha_ok = raw[:, :, 1] > 0
        valid = None if bool(alpha_ok.all()) else alpha_ok
    else:
        return None
    return np.asarray(bgr, dtype=np.uint8), valid


def _column_index(header: list[str], csv_path: Path) -> dict[str, int]:
    names = [h.strip().strip('"').strip().lower() for h in header]
    index: dict[str, int] = {}
    for key, aliases in _COLUMNS.items():
        hits = [i for i, n in enumerate(names) if n in aliases]
        if not hits:
            raise MapError(
                f"{csv_path}: missing column {aliases[0]!r} (header has {', '.join(names)})"
            )
        index[key] = hits[0]
    return index


def _number(text: str, csv_path: Path, row_no: int, column: str) -> float:
    try:
        value = float(text.strip().strip('"'))
    except ValueError:
        raise MapError(
            f"{csv_path}: row {row_no}: {column} {text.strip()!r} is not a number"
        ) from None
    if not math.isfinite(value):
        raise MapError(f"{csv_path}: row {row_no}: {column} {text.strip()!r} is not finite")
    return value


def read_wildnav_rows(csv_path: Path) -> list[tuple[str, float, float, float, float]]:
    """Parse a WildNav CSV into ``(filename, top_lat, left_lon, bottom_lat, right_lon)`` rows."""
    try:
        text = csv_path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise MapError(f"{csv_path}: map file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"{csv_path}: cannot read the map CSV ({exc})") from None
    reader = csv.reader(text.splitlines(), skipinitialspace=True)
    lines = [r for r in reader if any(c.strip() for c in r)]
    if not lines:
        raise MapError(f"{csv_path}: the map CSV is empty")
    col = _column_index(lines[0], csv_path)
    rows: list[tuple[str, float, float, float, float]] = []
    seen: set[str] = set()
    for row_no, row in enumerate(lines[1:], start=2):
        if len(row) <= max(col.values()):
            raise MapError(f"{csv_path}: row {row_no} has {len(row)} fields, expected 5")
        name = row[col["filename"]].strip().strip('"').strip()
        if not name:
            raise MapError(f"{csv_path}: row {row_no} has an empty file name")
        if name in seen:
            raise MapError(f"{csv_path}: row {row_no}: tile {name} is listed twice")
        seen.add(name)
        top, left, bottom, right = (
            _number(row[col[k]], csv_path, row_no, k)
            for k in ("top_left_lat", "top_left_lon", "bottom_right_lat", "bottom_right_lon")
        )
        if not (-90.0 <= bottom < top <= 90.0):
            raise MapError(
                f"{csv_path}: row {row_no}: tile {name} top latitude {top} is not north of "
                f"bottom latitude {bottom}"
            )
        if not (-180.0 <= left < right <= 180.0):
            raise MapError(
                f"{csv_path}: row {row_no}: tile {name} left longitude {left} is not west of "
                f"right longitude {right}"
            )
        rows.append((name, top, left, bottom, right))
    if not rows:
        raise MapError(f"{csv_path}: the map CSV lists no tiles")
    return rows


def load_wildnav_csv(csv_path: str | Path, ground_elevation_amsl_m: float = 0.0) -> GeoMap:
    """Load a WildNav CSV tile map (see the module docstring); gaps warn with MapGapWarning.

    The elevation is taken as given here; :func:`vision.maps.load_map` looks it up from
    ``map.toml`` when the caller has none.
    """
    path = Path(csv_path)
    rows = read_wildnav_rows(path)
    folder = path.parent
    loaded: list[tuple[str, np.ndarray, ImageArray, BoolArray | None]] = []
    gaps: list[tuple[str, np.ndarray]] = []
    missing: list[str] = []
    corrupt: list[str] = []
    for name, top, left, bottom, right in rows:
        corners = np.array([[top, left], [top, right], [bottom, right], [bottom, left]], float)
        file = folder / name
        if not file.is_file():
            missing.append(name)
            gaps.append((name, corners))
            continue
        decoded = read_map_image(file)
        if decoded is None:
            corrupt.append(name)
            gaps.append((name, corners))
            continue
        loaded.append((name, corners, decoded[0], decoded[1]))
    if not loaded:
        raise MapError(f"{path}: none of the {len(rows)} listed map images could be read")
    if missing or corrupt:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing ({', '.join(missing)})")
        if corrupt:
            parts.append(f"{len(corrupt)} unreadable ({', '.join(corrupt)})")
        warnings.warn(
            f"{path}: tiles {'; '.join(parts)} are treated as map gaps", MapGapWarning, stacklevel=2
        )
    tiles = [MapTile(name=n, corners_latlon=c, width=img.shape[1], height=img.shape[0],
                     image=img, valid=v) for n, c, img, v in loaded]
    gap_w = int(np.median([t.width for t in tiles]))
    gap_h = int(np.median([t.height for t in tiles]))
    tiles += [MapTile(name=n, corners_latlon=c, width=gap_w, height=gap_h) for n, c in gaps]
    order = {name: i for i, (name, *_rest) in enumerate(rows)}
    tiles.sort(key=lambda t: order[t.name])
    return GeoMap(folder.name or path.stem, tiles, ground_elevation_amsl_m, source=path)
