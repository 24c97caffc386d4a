"""``fbnav map info|preview|index``: facts, a picture, and the cached feature index of a map.

``fbnav map info MAP [--json]``, ``fbnav map preview MAP --out PNG [--track RUN.mcap|CSV]`` and
``fbnav map index MAP [--cache DIR] [--json]`` (:mod:`vision.maps.index`; docs/maps.md).

``info`` prints the map's extent, corners, per-tile ground resolution, gaps and nodata shares,
ground elevation (and where it came from), CRS and NED origin (:func:`vision.maps.info.map_info`);
``--json`` prints the same as JSON instead. ``preview`` writes a downsampled north-up picture with
gaps hatched, nodata grey, a scale bar and a north arrow, optionally a track:

- ``RUN.mcap``: a replay recording; the navigation solution ``/nav/solution`` (lat/lon, converted
  into this map's NED frame, and its 2x2 covariance for the 2-sigma ellipses);
- ``TRACK.csv``: columns ``t_s`` and ``lat_deg, lon_deg`` (preferred: frame-independent) or
  ``north_m, east_m`` (metres in *this* map's NED frame), e.g. a scenario's ``truth.csv``; with an
  ``eph_m`` column the ellipses are circles of radius 2 x eph_m (eph is the largest 1-sigma axis).

Map gaps are part of what both commands report, so the loader's MapGapWarning is not repeated.
"""

from __future__ import annotations

import argparse
import csv
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fusion.errors import InputError
from vision.maps import GeoMap, MapGapWarning, load_map
from vision.maps.base import FloatArray
from vision.maps.info import format_map_info, map_info, preview_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True, slots=True, eq=False)
class Track:
    """A track in a map's NED frame: ``t_s`` (N,), ``ne_m`` (N, 2) metres, ``cov_ne_m2`` (N, 2, 2)
    or None, and ``source`` (file and channel) for messages."""

    t_s: FloatArray
    ne_m: FloatArray
    cov_ne_m2: FloatArray | None
    source: str


def _load(spec: str, elevation: float | None) -> GeoMap:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MapGapWarning)
        return load_map(spec, elevation)


def _sorted_track(t: list[float], ne: FloatArray, cov: FloatArray | None, source: str) -> Track:
    ts = np.asarray(t, dtype=float)
    if ts.size == 0:
        raise InputError(f"{source}: the track has no points")
    if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(ne))):
        raise InputError(f"{source}: the track has a non-finite time or position")
    order = np.argsort(ts, kind="stable")
    return Track(ts[order], ne[order], None if cov is None else cov[order], source)


def track_from_mcap(path: str | Path, geo_map: GeoMap) -> Track:
    """The navigation solution of a replay MCAP (``/nav/solution``) in ``geo_map``'s NED frame.

    Positions go through lat/lon, so a run recorded in another frame lands correctly; the
    covariance is used as recorded (the frames' axes differ by a negligible rotation nearby).
    """
    from logs import mcap_io  # noqa: PLC0415  (only needed for MCAP tracks)

    t, latlon, cov = [], [], []
    for m in mcap_io.read_messages(path, [mcap_io.NAV_SOLUTION], allow_truncated=True):
        rec = m.decode()
        try:
            t.append(float(rec["t_s"]))
            latlon.append((float(rec["lat_deg"]), float(rec["lon_deg"])))
            cov.append(np.asarray(rec["covariance_ne"], dtype=float).reshape(2, 2))
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{path}: {mcap_io.NAV_SOLUTION} message at {m.t_s:.3f} s lacks "
                             "t_s / lat_deg / lon_deg / a 2x2 covariance_ne") from None
    if not t:
        raise InputError(f"{path}: no navigation solutions recorded ({mcap_io.NAV_SOLUTION} is empty)")
    ll = np.asarray(latlon)
    return _sorted_track(t, geo_map.ne_from_latlon(ll[:, 0], ll[:, 1]), np.asarray(cov),
                         f"{path} {mcap_io.NAV_SOLUTION}")


def track_from_csv(path: str | Path, geo_map: GeoMap) -> Track:
    """A CSV track (module doc) in ``geo_map``'s NED frame."""
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            columns = {c.strip() for c in reader.fieldnames or []}
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: cannot read the track CSV ({exc})") from None
    if "t_s" not in columns or not ({"lat_deg", "lon_deg"} <= columns
                                    or {"north_m", "east_m"} <= columns):
        raise InputError(f"{p}: a track CSV needs columns t_s and lat_deg, lon_deg or north_m, east_m")
    rows = [{k.strip(): v for k, v in r.items() if k is not None} for r in rows]
    use_ll = {"lat_deg", "lon_deg"} <= columns
    a, b = ("lat_deg", "lon_deg") if use_ll else ("north_m", "east_m")
    names = ("t_s", a, b) + (("eph_m",) if "eph_m" in columns else ())
    try:
        data = np.array([[float(r[c]) for c in names] for r in rows], dtype=float).reshape(-1, len(names))
    except (TypeError, ValueError):
        raise InputError(f"{p}: the track has a missing or non-numeric value in {', '.join(names)}") from None
    if not np.all(np.isfinite(data)):
        raise InputError(f"{p}: the track has a NaN or inf value")
    ne = geo_map.ne_from_latlon(data[:, 1], data[:, 2]) if use_ll else data[:, 1:3]
    cov = None
    if "eph_m" in columns:
        if np.any(data[:, 3] < 0):
            raise InputError(f"{p}: eph_m must be >= 0")
        cov = data[:, 3, None, None] ** 2 * np.eye(2)
    return _sorted_track(list(data[:, 0]), ne, cov, str(p))


def read_track(path: str | Path, geo_map: GeoMap) -> Track:
    """A track from a replay ``.mcap`` or a ``.csv`` (module doc), in ``geo_map``'s NED frame."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: track file not found")
    suffix = p.suffix.lower()
    if suffix == ".mcap":
        return track_from_mcap(p, geo_map)
    if suffix == ".csv":
        return track_from_csv(p, geo_map)
    raise InputError(f"{p}: unknown track type {suffix or '(no extension)'!r} (use .mcap or .csv)")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("map", help="inspect a map: facts (info) and a picture (preview)")
    msub = p.add_subparsers(dest="map_command", metavar="ACTION", required=True)
    info = msub.add_parser("info", help="extent, corners, resolution, gaps, nodata, elevation, CRS")
    info.add_argument("map", help="map.csv, four-corner JSON / image, GeoTIFF, or builtin:procedural")
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.add_argument("--ground-elevation", type=float, metavar="M",
                      help="ground elevation AMSL (m), overriding what the map states")
    info.set_defaults(func=run_info)
    prev = msub.add_parser("preview", help="write a downsampled picture with gaps and a track")
    prev.add_argument("map", help="map.csv, four-corner JSON / image, GeoTIFF, or builtin:procedural")
    prev.add_argument("--out", required=True, help="picture to write (.png or .jpg)")
    prev.add_argument("--track", help="replay RUN.mcap (navigation solution) or track CSV")
    prev.add_argument("--max-side", type=int, default=1600, metavar="PX",
                      help="longest side of the picture (default 1600)")
    prev.add_argument("--ellipse-every", type=int, metavar="N",
                      help="draw a 2-sigma ellipse every N track points (default: about 25)")
    prev.add_argument("--no-ellipses", action="store_true", help="draw the track without ellipses")
    prev.set_defaults(func=run_preview)
    idx = msub.add_parser("index", help="build (or check) the cached map feature index used by "
                                        "the robust matcher's relocalisation")
    idx.add_argument("map", help="map.csv, four-corner JSON / image, GeoTIFF, or builtin:procedural")
    idx.add_argument("--cache", metavar="DIR", help="index folder (default: the config's "
                     "vision.feature_cache_dir, else $XDG_CACHE_HOME/fbnav/feature-index)")
    idx.add_argument("--agl", type=float, nargs="+", default=[40.0, 100.0], metavar="M",
                     help="flight heights above ground whose grid levels are indexed (default "
                          "40 100; each adds its registration and relocalisation level)")
    idx.add_argument("--levels", type=int, nargs="+", metavar="K",
                     help="index exactly these grid levels (gsd = map gsd x sqrt(2)^K) instead")
    idx.add_argument("--camera", help="camera TOML (default: the benchmark camera)")
    idx.add_argument("--config", help="run configuration TOML (extraction settings)")
    idx.add_argument("--rebuild", action="store_true", help="discard an existing index first")
    idx.add_argument("--measure-reloc", type=int, metavar="N", default=0,
                     help="also time N relocalisations over the whole map without and with "
                          "the index (simulated frames at the first --agl; thread CPU ms)")
    idx.add_argument("--json", action="store_true", help="print JSON instead of text")
    idx.set_defaults(func=run_index)


def run_info(args: argparse.Namespace) -> int:
    info = map_info(_load(args.map, args.ground_elevation))
    if args.json:
        print(json.dumps(info, indent=2, allow_nan=False))
    else:
        print(format_map_info(info), end="")
    return 0


def run_preview(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix.lower() not in IMAGE_SUFFIXES:
        raise InputError(f"{out}: the preview must be a .png or .jpg file")
    if not out.parent.is_dir():
        raise InputError(f"{out}: folder {out.parent} does not exist")
    geo_map = _load(args.map, None)
    track = read_track(args.track, geo_map) if args.track else None
    img = preview_image(
        geo_map, args.max_side,
        track_ne=None if track is None else track.ne_m,
        cov_ne=None if track is None or args.no_ellipses else track.cov_ne_m2,
        ellipse_every=args.ellipse_every,
    )
    if not cv2.imwrite(str(out), img):
        raise InputError(f"{out}: cannot write the preview image")
    what = "" if track is None else f", track of {len(track.t_s)} points from {track.source}"
    print(f"wrote {out} ({img.shape[1]}x{img.shape[0]} px{what})")
    return 0


def run_index(args: argparse.Namespace) -> int:
    import time

    from logs.commands.config_cmd import load_config_file  # noqa: PLC0415
    from vision.camera import CameraModel, load_camera  # noqa: PLC0415
    from vision.localize.robust import RobustLocalizer  # noqa: PLC0415
    from vision.maps.index import index_path, map_key, open_index  # noqa: PLC0415

    config = load_config_file(args.config)
    cfg = config.vision
    if cfg.detector != "orb" and cfg.detector != "sift":
        raise InputError(f"map index: unknown detector {cfg.detector!r}")
    for h in args.agl:
        if not (h > 0 and h < 100_000):
            raise InputError(f"map index: --agl {h} m must be positive")
    geo_map = _load(args.map, None)
    camera = load_camera(args.camera) if args.camera else CameraModel.default()
    cache = args.cache or cfg.feature_cache_dir or None
    import dataclasses  # noqa: PLC0415

    probe = RobustLocalizer(geo_map, camera, dataclasses.replace(cfg, feature_index="off"))
    if args.levels:
        if any(k < 0 or k > 30 for k in args.levels):
            raise InputError(f"map index: --levels {args.levels} must be in 0..30")
        levels = sorted(set(args.levels))
    else:
        levels = sorted({lv for h in args.agl for lv in probe.levels_for(h)})
    params = probe.extraction_params
    path = index_path(geo_map, map_key(geo_map, params), cache)
    if args.rebuild and path.exists():
        path.unlink()
    t0 = time.perf_counter()
    index = open_index(geo_map, params, cache, levels, build=True)
    assert index is not None
    summary = index.summary()
    summary["map"] = geo_map.source or geo_map.name
    summary["requested_levels"] = levels
    summary["seconds"] = time.perf_counter() - t0
    summary["size_bytes"] = path.stat().st_size if path.exists() else None
    if args.measure_reloc:
        from vision.localize.bench import bench_reloc  # noqa: PLC0415

        summary["relocalisation"] = bench_reloc(geo_map, camera, index, args.measure_reloc,
                                                height_agl_m=args.agl[0], config=cfg)
    if args.json:
        print(json.dumps(summary, indent=2, allow_nan=False))
        return 0
    print(f"feature index of {summary['map']}: {summary['path']}")
    print(f"  key {index.key[:24]}, {summary['size_bytes'] or 0} bytes, {summary['seconds']:.1f} s")
    for lv in summary["levels"]:
        print(f"  level {lv['level']} (gsd {geo_map.gsd_m * 2 ** (lv['level'] / 2):.2f} m): "
              f"{lv['cells']} cells, {lv['keypoints']} keypoints")
    if args.measure_reloc:
        for name, rec in summary["relocalisation"].items():
            if isinstance(rec, dict):
                print(f"  relocalisation {name}: first {rec['first_ms']:.0f} ms, warm median "
                      f"{rec['warm_median_ms'] or 0:.0f} ms, fix rate {rec['fix_rate']:.2f}")
    return 0
