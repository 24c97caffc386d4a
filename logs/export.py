"""Export an fbnav recording's navigation solution as CSV, GPX 1.1 or KML 2.2.

Input: any fbnav MCAP with a navigation-solution channel (``/nav/solution`` of ``fbnav replay`` /
``fbnav demo`` / ``fbnav link --record``, or ``/dead_reckoning/solution``), read through
:func:`logs.mcap_io.read_messages`. A truncated recording (killed writer) is read too: every
complete chunk is salvaged and an :class:`IncompleteRecordingWarning` says so.

Every point carries the solution's time, WGS-84 latitude/longitude (degrees), AMSL altitude (m,
``None`` when the recording has none), ``eph_m`` (1-sigma horizontal accuracy, m, see
docs/conventions.md) and the navigator mode (``GPS``, ``VISION``, ``DEAD_RECKONING``, ``LOST``).

Time: ``t_s`` is seconds on the autopilot's boot-time base (the MCAP's time base). When the
recording knows how boot time maps to UTC — a metadata record ``time`` with
``unix_minus_boot_s`` (written by ``fbnav link --record`` from the autopilot's SYSTEM_TIME while GPS
was trusted) — the exports also carry ISO-8601 UTC times (``2023-11-14T22:13:20.100Z``). Otherwise
there is no UTC time: CSV leaves ``time_utc`` empty, GPX and KML omit ``<time>``/``<TimeSpan>``
and keep boot seconds in their extension data (no invented 1970 dates).

Formats (the writers are pure functions of a :class:`NavTrack`):

- **csv**: ``t_s,time_utc,lat_deg,lon_deg,alt_amsl_m,eph_m,mode`` (empty cells for unknowns);
- **gpx** (GPX 1.1): one ``trk``/``trkseg``; each ``trkpt`` has ``ele``, ``time`` (UTC only),
  ``type`` = mode, ``hdop`` = the HDOP equivalent of eph (``eph_m / gps.uere_m``, the rule fbnav
  itself uses for σ = HDOP × UERE, the recording's config value) and ``extensions`` in the
  :data:`FBNAV_GPX_NS` namespace: ``t_s``, ``eph_m``, ``mode``;
- **kml** (KML 2.2): one ``Style`` per mode (line colour) and one ``Placemark`` per run of
  consecutive points with the same mode, a ``LineString`` (altitude ``absolute`` when every point
  has one, else ``clampToGround``) with ``ExtendedData`` arrays ``t_s`` and ``eph_m``
  (space-separated, one value per point of the run) and a ``TimeSpan`` when UTC is known. A run's
  coordinates end with the next run's first point (one more coordinate than its arrays) so the
  coloured line has no holes; a last run of a single point is a ``Point``.

Outputs are written to a temporary file beside the target and renamed, so a failed export never
leaves a half-written file under the final name.
"""

from __future__ import annotations

import csv
import math
import os
import tempfile
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from mcap.records import Metadata

from fusion.config import FbnavConfig
from fusion.errors import InputError
from fusion.link_logic import consistent_hdop
from logs import mcap_io

FORMATS = ("csv", "gpx", "kml")
GPX_NS = "http://www.topografix.com/GPX/1/1"
KML_NS = "http://www.opengis.net/kml/2.2"
FBNAV_GPX_NS = "https://fbnav.invalid/xmlschemas/gpx-extension/1"
"""Namespace of fbnav's GPX point extensions (an identifier, not a resolvable address)."""
CSV_COLUMNS = ("t_s", "time_utc", "lat_deg", "lon_deg", "alt_amsl_m", "eph_m", "mode")
TIME_METADATA = "time"
"""Metadata record naming the boot-time -> UTC mapping (key ``unix_minus_boot_s``, ``source``)."""
MODE_COLORS_KML = {"GPS": "ff00b400", "VISION": "ffff8c00", "DEAD_RECKONING": "ff00a5ff",
                   "LOST": "ff0000ff"}
"""KML line colours (aabbggrr): GPS green, VISION blue, DEAD_RECKONING orange, LOST red."""
OTHER_COLOR_KML = "ff9a9a9a"
TOPICS = (mcap_io.NAV_SOLUTION, mcap_io.DR_SOLUTION)
_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


class IncompleteRecordingWarning(UserWarning):
    """The MCAP had no footer (its writer was killed): only its complete chunks were exported."""


@dataclass(frozen=True, slots=True)
class ExportPoint:
    """One navigation solution: boot time (s), WGS-84 degrees, AMSL metres, 1-sigma eph (m)."""

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float | None
    eph_m: float
    mode: str


@dataclass(frozen=True, slots=True)
class NavTrack:
    """The solutions of one channel, sorted by time, and what is known about their time base.

    ``unix_minus_boot_s``: UTC (Unix seconds) minus boot seconds, ``None`` when unknown;
    ``uere_m``: the recording's ``gps.uere_m`` (GPX HDOP equivalent); ``complete``: the MCAP had
    its footer.
    """

    points: tuple[ExportPoint, ...]
    source: str
    topic: str
    unix_minus_boot_s: float | None
    time_source: str
    uere_m: float
    complete: bool

    def utc(self, t_s: float) -> str | None:
        """ISO-8601 UTC of boot time ``t_s`` (millisecond resolution), ``None`` when unknown."""
        if self.unix_minus_boot_s is None:
            return None
        ms = round((t_s + self.unix_minus_boot_s) * 1000.0)
        stamp = _EPOCH + timedelta(milliseconds=ms)
        return stamp.strftime("%Y-%m-%dT%H:%M:%S.") + f"{ms % 1000:03d}Z"


@dataclass(frozen=True, slots=True)
class ExportResult:
    """What :func:`export` wrote."""

    out: Path
    format: str
    count: int
    duration_s: float
    time_base: str
    complete: bool


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    v = float(value)
    return v if math.isfinite(v) else None


def _point(record: Any, path: Path, topic: str, t_msg: float) -> ExportPoint:
    try:
        t, lat, lon, eph = (_finite(record[k]) for k in ("t_s", "lat_deg", "lon_deg", "eph_m"))
        mode = str(record["mode"])
    except (KeyError, TypeError):
        raise InputError(f"{path}: {topic} message at {t_msg:.3f} s lacks t_s/lat_deg/lon_deg/"
                         "eph_m/mode (not an fbnav.NavSolution?)") from None
    if t is None or lat is None or lon is None or eph is None:
        raise InputError(f"{path}: {topic} message at {t_msg:.3f} s has a non-finite time, "
                         "position or eph_m")
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise InputError(f"{path}: {topic} message at {t_msg:.3f} s: lat/lon ({lat}, {lon}) "
                         "outside the globe")
    return ExportPoint(t, lat, lon, _finite(record.get("alt_amsl_m")), eph, mode)


def _metadata(path: Path) -> dict[str, dict[str, str]]:
    """Metadata records by name (the last wins); truncated files too."""
    return {r.name: dict(r.metadata) for r in mcap_io.walk_mcap(path, open_chunks=False)
            if isinstance(r, Metadata)}


def utc_offset_of(meta: Mapping[str, Mapping[str, str]]) -> float | None:
    """UTC (Unix seconds) minus boot seconds from a recording's metadata records (its
    :data:`TIME_METADATA` record), or None when absent, unreadable or not positive."""
    offset = _finite(_float_or_none(meta.get(TIME_METADATA, {}).get("unix_minus_boot_s")))
    return offset if offset is not None and offset > 0.0 else None


def _time_mapping(meta: dict[str, dict[str, str]]) -> tuple[float | None, str]:
    offset = utc_offset_of(meta)
    if offset is None:
        return None, "boot time (the recording has no UTC mapping)"
    return offset, f"UTC ({meta[TIME_METADATA].get('source', 'recording metadata')})"


def _float_or_none(text: str | None) -> float | None:
    try:
        return float(text) if text is not None else None
    except ValueError:
        return None


def read_nav_track(path: str | Path, topic: str = mcap_io.NAV_SOLUTION) -> NavTrack:
    """The navigation solutions of ``topic`` in ``path`` (module docstring); one-line InputError
    for a missing file, a file that is not an MCAP, or a recording without solutions."""
    p = Path(path)
    if topic not in TOPICS:
        raise InputError(f"export: topic {topic} is not a navigation-solution channel "
                         f"({', '.join(TOPICS)})")
    if not p.is_file():
        raise InputError(f"{p}: MCAP file not found")
    report = mcap_io.scan_mcap(p)
    meta = _metadata(p)
    points = [_point(m.decode(), p, topic, m.t_s)
              for m in mcap_io.read_messages(p, [topic], allow_truncated=True)]
    if not points:
        raise InputError(f"{p}: no navigation-solution messages on {topic} "
                         "(not an fbnav replay or link recording?)")
    if not report.complete:
        warnings.warn(IncompleteRecordingWarning(
            f"{p}: the recording is incomplete (no footer: writer killed?); exported the "
            f"{len(points)} solutions of its {report.chunks} complete chunk(s), "
            f"{report.trailing_bytes} trailing bytes lost"), stacklevel=2)
    points.sort(key=lambda q: q.t_s)
    unique = [q for i, q in enumerate(points) if i == 0 or q.t_s != points[i - 1].t_s]
    offset, time_source = _time_mapping(meta)
    uere = _finite(_float_or_none(meta.get("config", {}).get("gps.uere_m")))
    return NavTrack(tuple(unique), str(p), topic, offset, time_source,
                    uere if uere is not None and uere > 0 else FbnavConfig().gps.uere_m,
                    report.complete)


# --------------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------------


def _num(value: float | None, digits: int) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def csv_text_rows(track: NavTrack) -> list[list[str]]:
    """The CSV rows (header first) of ``track``."""
    rows = [list(CSV_COLUMNS)]
    for q in track.points:
        rows.append([f"{q.t_s:.3f}", track.utc(q.t_s) or "", f"{q.lat_deg:.8f}", f"{q.lon_deg:.8f}",
                     _num(q.alt_amsl_m, 2), f"{q.eph_m:.3f}", q.mode])
    return rows


def write_csv(track: NavTrack, fh: Any) -> None:
    """CSV (:data:`CSV_COLUMNS`) to the text file object ``fh``."""
    csv.writer(fh, lineterminator="\n").writerows(csv_text_rows(track))


def _sub(parent: ET.Element, tag: str, text: str | None = None, **attrib: str) -> ET.Element:
    el = ET.SubElement(parent, tag, attrib)
    if text is not None:
        el.text = text
    return el


def gpx_tree(track: NavTrack, creator: str = "fbnav") -> ET.ElementTree[ET.Element]:
    """The GPX 1.1 document of ``track`` (module docstring)."""
    g, f = f"{{{GPX_NS}}}", f"{{{FBNAV_GPX_NS}}}"
    ET.register_namespace("", GPX_NS)
    ET.register_namespace("fbnav", FBNAV_GPX_NS)
    root = ET.Element(f"{g}gpx", {"version": "1.1", "creator": creator})
    meta = _sub(root, f"{g}metadata")
    _sub(meta, f"{g}name", f"fbnav {track.topic}")
    _sub(meta, f"{g}desc", f"fbnav navigation solution from {Path(track.source).name}; "
                           f"time base: {track.time_source}; hdop = eph_m / {track.uere_m:g} m")
    trk = _sub(root, f"{g}trk")
    _sub(trk, f"{g}name", track.topic)
    _sub(trk, f"{g}src", "fbnav")
    seg = _sub(trk, f"{g}trkseg")
    for q in track.points:
        pt = _sub(seg, f"{g}trkpt", lat=f"{q.lat_deg:.8f}", lon=f"{q.lon_deg:.8f}")
        if q.alt_amsl_m is not None:
            _sub(pt, f"{g}ele", f"{q.alt_amsl_m:.2f}")
        utc = track.utc(q.t_s)
        if utc is not None:
            _sub(pt, f"{g}time", utc)
        _sub(pt, f"{g}type", q.mode)
        _sub(pt, f"{g}hdop", f"{consistent_hdop(q.eph_m, track.uere_m):.3f}")
        ext = _sub(pt, f"{g}extensions")
        _sub(ext, f"{f}t_s", f"{q.t_s:.3f}")
        _sub(ext, f"{f}eph_m", f"{q.eph_m:.3f}")
        _sub(ext, f"{f}mode", q.mode)
    ET.indent(root, space=" ")
    return ET.ElementTree(root)


def mode_runs(points: Iterable[ExportPoint]) -> list[list[ExportPoint]]:
    """Consecutive points grouped by mode, in time order."""
    runs: list[list[ExportPoint]] = []
    for q in points:
        if runs and runs[-1][-1].mode == q.mode:
            runs[-1].append(q)
        else:
            runs.append([q])
    return runs


def _kml_coords(points: list[ExportPoint], with_alt: bool) -> str:
    if with_alt:
        return " ".join(f"{q.lon_deg:.8f},{q.lat_deg:.8f},{q.alt_amsl_m:.2f}" for q in points)
    return " ".join(f"{q.lon_deg:.8f},{q.lat_deg:.8f}" for q in points)


def kml_tree(track: NavTrack) -> ET.ElementTree[ET.Element]:
    """The KML 2.2 document of ``track``: a line coloured by mode (module docstring)."""
    k = f"{{{KML_NS}}}"
    ET.register_namespace("", KML_NS)
    root = ET.Element(f"{k}kml")
    doc = _sub(root, f"{k}Document")
    _sub(doc, f"{k}name", f"fbnav {track.topic} ({Path(track.source).name})")
    _sub(doc, f"{k}description", f"time base: {track.time_source}; colour = navigator mode")
    runs = mode_runs(track.points)
    for mode in sorted({r[0].mode for r in runs}):
        style = _sub(doc, f"{k}Style", id=f"mode-{mode}")
        line = _sub(style, f"{k}LineStyle")
        _sub(line, f"{k}color", MODE_COLORS_KML.get(mode, OTHER_COLOR_KML))
        _sub(line, f"{k}width", "3")
        icon = _sub(style, f"{k}IconStyle")
        _sub(icon, f"{k}color", MODE_COLORS_KML.get(mode, OTHER_COLOR_KML))
    folder = _sub(doc, f"{k}Folder")
    _sub(folder, f"{k}name", "track by mode")
    for i, run in enumerate(runs):
        drawn = run + ([runs[i + 1][0]] if i + 1 < len(runs) else [])
        pm = _sub(folder, f"{k}Placemark")
        t0, t1 = run[0].t_s, run[-1].t_s
        _sub(pm, f"{k}name", f"{run[0].mode} {t0:.1f}-{t1:.1f} s")
        ephs = [q.eph_m for q in run]
        _sub(pm, f"{k}description", f"{len(run)} solutions, boot time {t0:.3f}-{t1:.3f} s, eph "
                                    f"{min(ephs):.2f}-{max(ephs):.2f} m")
        u0, u1 = track.utc(t0), track.utc(t1)
        if u0 is not None and u1 is not None:
            span = _sub(pm, f"{k}TimeSpan")
            _sub(span, f"{k}begin", u0)
            _sub(span, f"{k}end", u1)
        _sub(pm, f"{k}styleUrl", f"#mode-{run[0].mode}")
        data = _sub(pm, f"{k}ExtendedData")
        for name, values in (("mode", run[0].mode), ("t_s", " ".join(f"{q.t_s:.3f}" for q in run)),
                             ("eph_m", " ".join(f"{e:.3f}" for e in ephs))):
            _sub(_sub(data, f"{k}Data", name=name), f"{k}value", values)
        with_alt = all(q.alt_amsl_m is not None for q in drawn)
        geom = _sub(pm, f"{k}LineString" if len(drawn) > 1 else f"{k}Point")
        _sub(geom, f"{k}altitudeMode", "absolute" if with_alt else "clampToGround")
        _sub(geom, f"{k}coordinates", _kml_coords(drawn, with_alt))
    ET.indent(root, space=" ")
    return ET.ElementTree(root)


def _write_xml(tree: ET.ElementTree[ET.Element]) -> Callable[[Any], None]:
    def write(fh: Any) -> None:
        tree.write(fh, encoding="unicode", xml_declaration=True)
        fh.write("\n")
    return write


# --------------------------------------------------------------------------------------------------
# The command's job
# --------------------------------------------------------------------------------------------------


def format_for(out: str | Path, fmt: str | None) -> str:
    """The export format: ``fmt`` if given, else the output's suffix; one-line InputError if
    neither names one of :data:`FORMATS`."""
    name = (fmt if fmt is not None else Path(out).suffix.lstrip(".")).lower()
    if name not in FORMATS:
        what = f"--format {fmt}" if fmt is not None else f"{out}: the suffix"
        raise InputError(f"{what}: unknown export format; choose one of {', '.join(FORMATS)}")
    return name


def _atomic_write(out: Path, write: Callable[[Any], None]) -> None:
    parent = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise InputError(f"{out}: is a folder; give the export file's name")
    try:
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{out.name}.", suffix=".tmp")
    except OSError as exc:
        raise InputError(f"{out}: cannot write export ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            write(fh)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise InputError(f"{out}: cannot write export ({exc.strerror})") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def export(path: str | Path, out: str | Path, fmt: str | None = None,
           topic: str = mcap_io.NAV_SOLUTION) -> ExportResult:
    """Export ``topic`` of the MCAP ``path`` to ``out`` as ``fmt`` (default: from ``out``'s suffix)."""
    name = format_for(out, fmt)
    src, dst = Path(path), Path(out)
    if dst.exists() and src.exists() and dst.resolve() == src.resolve():
        raise InputError(f"{dst}: the export would overwrite its input recording")
    track = read_nav_track(src, topic)
    writer: Callable[[Any], None]
    if name == "csv":
        def writer(fh: Any) -> None:
            write_csv(track, fh)
    elif name == "gpx":
        writer = _write_xml(gpx_tree(track))
    else:
        writer = _write_xml(kml_tree(track))
    _atomic_write(dst, writer)
    pts = track.points
    return ExportResult(dst, name, len(pts), pts[-1].t_s - pts[0].t_s, track.time_source,
                        track.complete)
