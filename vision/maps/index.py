"""The cached map feature index (``fbnav map index``): map keypoints and descriptors, on disk.

The robust localiser (:class:`vision.localize.robust.RobustLocalizer`) matches camera features
against the map's features on a ground grid (:class:`vision.localize.features.MapFeatureGrid`,
one grid per resolution level ``gsd = map_gsd * sqrt(2)^level``), computed lazily per 256 × 256 px
cell. Relocalisation over a whole map touches every cell of a level, so a fresh process pays the
whole extraction on its first lost frame. The index stores those cells, per level, so they are
loaded instead of extracted.

* **Key**: a BLAKE2b hash over the index format version, the extraction parameters
  (:class:`ExtractionParams`) and the map's *content* — every tile's name, lat/lon corners, size,
  pixels and validity mask, and the ground elevation (the NED origin). Any change to the map's
  imagery, georeference or the extraction settings gives another key, so a stale index is never
  used; the file name carries the key.
* **File**: ``<cache>/<map name>-<key[:24]>.npz`` (``allow_pickle=False``), where ``<cache>`` is
  ``feature_cache_dir`` or ``$XDG_CACHE_HOME/fbnav/feature-index`` (default
  ``~/.cache/fbnav/feature-index``). Written atomically: a temporary file in the same folder,
  flushed and fsynced, then ``os.replace``.
* **Corruption** (truncated or bit-flipped zip, missing arrays, inconsistent shapes, a key that
  does not match): :func:`load_index` raises :class:`IndexCorruptError`; :func:`open_index`
  warns (:class:`IndexCacheWarning`) and rebuilds — it never crashes the caller.

Frames and units: ground points ``(north_m, east_m)`` in the map's NED frame (metres); ``scale``
the detector's localisation scale in raster pixels of the level.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import tempfile
import warnings
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusion.errors import MapError
from vision.localize.features import DetectorSpec, GroundFeatures, MapFeatureGrid
from vision.maps.base import GeoMap

INDEX_FORMAT_VERSION = 1
_ARRAYS = ("cells", "counts", "ne", "scale", "desc")


class IndexCorruptError(MapError):
    """A feature index file that cannot be read back as what its name and key promise."""


class IndexCacheWarning(UserWarning):
    """A cached feature index was unusable (corrupt, unwritable) and was rebuilt or skipped."""


@dataclass(frozen=True, slots=True)
class ExtractionParams:
    """Everything that decides the features of a map grid cell (part of the index key)."""

    detector: str
    n_levels: int
    scale_factor: float
    fast_threshold: int
    features_per_cell: int
    cell_px: int = 256
    valid_erode_px: int = 12
    score: str = "harris"

    @classmethod
    def of_grid(cls, grid: MapFeatureGrid) -> ExtractionParams:
        s = grid.spec
        return cls(s.kind, s.n_levels, s.scale_factor, s.fast_threshold, grid.features_per_cell,
                   grid.cell_px, grid.valid_erode_px, s.score)

    @property
    def spec(self) -> DetectorSpec:
        return DetectorSpec(self.detector, self.n_levels, self.scale_factor, self.fast_threshold,
                            self.score)

    def grid(self, geo_map: GeoMap, level: int) -> MapFeatureGrid:
        """An empty grid of ``level`` with these parameters."""
        return MapFeatureGrid(geo_map, self.spec, level_gsd_m(geo_map, level),
                              self.features_per_cell, self.cell_px, self.valid_erode_px)


def level_gsd_m(geo_map: GeoMap, level: int) -> float:
    """Ground resolution (m) of grid level ``level``: ``map gsd * sqrt(2)^level``."""
    return geo_map.gsd_m * 2.0 ** (level / 2.0)


def level_of_gsd(geo_map: GeoMap, gsd_m: float) -> int | None:
    """The level whose resolution is ``gsd_m`` (within 1e-9 relative), else None."""
    k = int(round(2.0 * math.log2(gsd_m / geo_map.gsd_m)))
    return k if abs(level_gsd_m(geo_map, k) - gsd_m) <= 1e-9 * gsd_m else None


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/fbnav/feature-index``, else ``~/.cache/fbnav/feature-index``."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "fbnav" / "feature-index"


def map_key(geo_map: GeoMap, params: ExtractionParams) -> str:
    """Hex BLAKE2b key over the format version, ``params`` and the map's content (module doc)."""
    h = hashlib.blake2b(digest_size=20)
    head = {"format": INDEX_FORMAT_VERSION, "params": asdict(params),
            "ground_elevation_amsl_m": geo_map.ground_elevation_amsl_m,
            "origin": [geo_map.ltp.lat0_deg, geo_map.ltp.lon0_deg]}
    h.update(json.dumps(head, sort_keys=True).encode())
    for t in geo_map.tiles:
        h.update(json.dumps([t.name, t.width, t.height, t.is_gap]).encode())
        h.update(np.ascontiguousarray(t.corners_latlon, dtype=np.float64).tobytes())
        if t.image is not None:
            h.update(str(t.image.shape).encode())
            h.update(np.ascontiguousarray(t.image).data)
        if t.valid is not None:
            h.update(np.packbits(t.valid).data)
    return h.hexdigest()


def _folder_and_stem(geo_map: GeoMap, cache_dir: str | Path | None) -> tuple[Path, str]:
    folder = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
    return folder, re.sub(r"[^A-Za-z0-9_.-]+", "_", geo_map.name or "map")[:40] or "map"


def index_path(geo_map: GeoMap, key: str, cache_dir: str | Path | None = None) -> Path:
    """Where the index of ``geo_map`` with ``key`` lives (module doc)."""
    folder, stem = _folder_and_stem(geo_map, cache_dir)
    return folder / f"{stem}-{key[:24]}.npz"


def may_have_index(geo_map: GeoMap, cache_dir: str | Path | None = None) -> bool:
    """Whether any index file named after this map exists (a cheap test before hashing)."""
    folder, stem = _folder_and_stem(geo_map, cache_dir)
    try:
        return any(folder.glob(f"{stem}-*.npz"))  # the stem has no glob metacharacters
    except OSError:
        return False


class FeatureIndex:
    """Map features of whole grid levels: ``levels[level][(ci, cj)] -> GroundFeatures``."""

    def __init__(self, key: str, params: ExtractionParams,
                 levels: dict[int, dict[tuple[int, int], GroundFeatures]] | None = None,
                 path: Path | None = None) -> None:
        self.key, self.params, self.path = key, params, path
        self.levels: dict[int, dict[tuple[int, int], GroundFeatures]] = dict(levels or {})

    def fill(self, grid: MapFeatureGrid) -> int:
        """Give ``grid`` this index's cells of its level when its parameters match; returns the
        number of cells adopted (0 when the level is not indexed or the parameters differ)."""
        if ExtractionParams.of_grid(grid) != self.params:
            return 0
        level = level_of_gsd(grid.geo_map, grid.gsd_m)
        cells = self.levels.get(level) if level is not None else None
        return grid.adopt(cells) if cells else 0

    def add(self, level: int, grid: MapFeatureGrid) -> None:
        """Store every computed cell of ``grid`` as level ``level``."""
        self.levels.setdefault(level, {}).update(grid.computed_cells())

    def summary(self) -> dict[str, Any]:
        """Levels with their cell and keypoint counts, key, path and parameters (for the CLI)."""
        levels = [{"level": lv, "cells": len(self.levels[lv]),
                   "keypoints": int(sum(len(c) for c in self.levels[lv].values()))}
                  for lv in sorted(self.levels)]
        return {"key": self.key, "format": INDEX_FORMAT_VERSION,
                "path": str(self.path) if self.path else None, "params": asdict(self.params),
                "levels": levels}

    def save(self, path: Path) -> Path:
        """Write atomically (temp file in the same folder, fsync, rename); returns ``path``."""
        arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(
            {"format": INDEX_FORMAT_VERSION, "key": self.key, "params": asdict(self.params),
             "levels": sorted(self.levels)}))}
        for lv, cells in self.levels.items():
            keys = sorted(cells)
            parts = [cells[k] for k in keys]
            arrays[f"L{lv}_cells"] = np.array(keys, dtype=np.int32).reshape(-1, 2)
            arrays[f"L{lv}_counts"] = np.array([len(p) for p in parts], dtype=np.int64)
            d = self.params.spec
            empty_desc = np.zeros((0, 32 if d.kind == "orb" else 128),
                                  np.uint8 if d.kind == "orb" else np.float32)
            arrays[f"L{lv}_ne"] = np.concatenate([p.ne_m for p in parts] or [np.zeros((0, 2))])
            arrays[f"L{lv}_scale"] = np.concatenate([p.scale for p in parts] or [np.zeros(0)])
            arrays[f"L{lv}_desc"] = np.concatenate([p.descriptors for p in parts] or [empty_desc])
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)  # type: ignore[arg-type]
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self.path = path
        return path


def load_index(path: str | Path, key: str | None = None) -> FeatureIndex:
    """Read an index file; :class:`IndexCorruptError` (one line, naming the file) for anything
    that does not check out, including a stored key different from ``key``."""
    p = Path(path)
    try:
        with p.open("rb") as fh, np.load(fh, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"][()]))
            if meta.get("format") != INDEX_FORMAT_VERSION:
                raise IndexCorruptError(f"{p}: index format {meta.get('format')!r}, expected "
                                        f"{INDEX_FORMAT_VERSION}")
            if key is not None and meta.get("key") != key:
                raise IndexCorruptError(f"{p}: index key does not match the map and settings")
            params = ExtractionParams(**meta["params"])
            levels = {int(lv): _cells_of(p, lv, *(z[f"L{lv}_{a}"] for a in _ARRAYS))
                      for lv in meta["levels"]}
    except IndexCorruptError:
        raise
    except FileNotFoundError:
        raise IndexCorruptError(f"{p}: index file not found") from None
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile,
            json.JSONDecodeError) as exc:
        raise IndexCorruptError(f"{p}: unreadable feature index ({type(exc).__name__}: "
                                f"{exc})") from None
    return FeatureIndex(str(meta["key"]), params, levels, p)


def _cells_of(p: Path, lv: int, cells: np.ndarray, counts: np.ndarray, ne: np.ndarray,
              scale: np.ndarray, desc: np.ndarray) -> dict[tuple[int, int], GroundFeatures]:
    n = int(counts.sum()) if counts.size else 0
    if (cells.ndim != 2 or cells.shape[1] != 2 or counts.shape != (len(cells),)
            or np.any(counts < 0) or ne.shape != (n, 2) or scale.shape != (n,)
            or desc.ndim != 2 or len(desc) != n or not np.all(np.isfinite(ne))):
        raise IndexCorruptError(f"{p}: level {lv} arrays are inconsistent")
    out: dict[tuple[int, int], GroundFeatures] = {}
    ends = np.cumsum(counts)
    for (ci, cj), a, b in zip(cells.tolist(), (ends - counts).tolist(), ends.tolist(),
                              strict=True):
        out[(int(ci), int(cj))] = GroundFeatures(ne[a:b], scale[a:b], desc[a:b])
    return out


def build_levels(geo_map: GeoMap, params: ExtractionParams, levels: Iterable[int],
                 index: FeatureIndex, progress: Callable[[int, int], None] | None = None) -> None:
    """Extract every cell of each level missing from ``index`` (in place)."""
    todo = [lv for lv in sorted(set(levels)) if lv not in index.levels]
    for k, lv in enumerate(todo):
        grid = params.grid(geo_map, lv)
        grid.precompute()
        index.add(lv, grid)
        if progress is not None:
            progress(k + 1, len(todo))


def open_index(geo_map: GeoMap, params: ExtractionParams, cache_dir: str | Path | None = None,
               levels: Iterable[int] = (), build: bool = False,
               progress: Callable[[int, int], None] | None = None) -> FeatureIndex | None:
    """The cached index of ``geo_map`` for ``params``, adding ``levels`` that are missing.

    Without ``build``: None when no index file exists. A corrupt file warns and is rebuilt (its
    levels are unknown then: ``levels`` are built; with none given, it is removed and None is
    returned). An unwritable cache folder warns and the in-memory index is still returned.
    """
    key = map_key(geo_map, params)
    path = index_path(geo_map, key, cache_dir)
    index: FeatureIndex | None = None
    if path.is_file():
        try:
            index = load_index(path, key)
        except IndexCorruptError as exc:
            warnings.warn(f"{exc}; rebuilding it", IndexCacheWarning, stacklevel=2)
            build = True
            with contextlib.suppress(OSError):
                path.unlink()
    if index is None and not build:
        return None
    index = index or FeatureIndex(key, params, path=path)
    wanted = list(levels)
    if any(lv not in index.levels for lv in wanted):
        build_levels(geo_map, params, wanted, index, progress)
        save_quietly(index, path)
    if not index.levels and not build:
        return None
    return index


def save_quietly(index: FeatureIndex, path: Path) -> None:
    """:meth:`FeatureIndex.save`, warning instead of raising when the folder is unwritable."""
    try:
        index.save(path)
    except OSError as exc:
        warnings.warn(f"{path}: cannot write the feature index ({exc}); using it in memory",
                      IndexCacheWarning, stacklevel=2)
