"""``fbnav export``: CSV / GPX 1.1 / KML 2.2 round trips with standard parsers, UTC mapping,
truncated recordings, and one-line errors."""

from __future__ import annotations

import csv
import math
import xml.etree.ElementTree as ET
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from fusion.errors import InputError
from fusion.types import AttitudeSample, NavMode, NavSolution
from logs import export as ex
from logs import mcap_io as ch
from logs.cli import main

GPX = {"g": ex.GPX_NS, "f": ex.FBNAV_GPX_NS}
KML = {"k": ex.KML_NS}
UERE_M = 2.5  # not the default (3 m): proves the recording's config value is used
BOOT_UNIX_S = 1_700_000_123.25
MODES = ["GPS"] * 12 + ["VISION"] * 20 + ["DEAD_RECKONING"] * 7 + ["VISION"] * 1 + ["LOST"] * 10


def _solutions(n: int = len(MODES)) -> list[NavSolution]:
    """A gently curving track near Turku, eph growing, altitude unknown for the last 5 points."""
    rng = np.random.default_rng(1)
    out = []
    for k in range(n):
        t = 3.0 + 0.1 * k
        sigma = 0.5 + 0.05 * k + rng.uniform(0.0, 0.2)
        out.append(NavSolution(t, 60.45 + 2e-5 * k, 22.30 + 3e-5 * k + 1e-7 * k * k, 18.0 * k,
                               15.0 * k, np.diag([sigma**2, (0.6 * sigma) ** 2]), 1.0, -0.5, 0.01,
                               NavMode(MODES[k]),
                               alt_amsl_m=(120.0 + 0.3 * k) if k < n - 5 else math.nan))
    return out


def _record(path: Path, *, utc: bool = False, nav: bool = True, chunk_size: int = ch.DEFAULT_CHUNK_SIZE,
            flush_interval_s: float = 1.0) -> list[NavSolution]:
    sols = _solutions()
    with ch.fbnav_recorder(path, chunk_size=chunk_size, flush_interval_s=flush_interval_s) as rec:
        rec.add_metadata("config", {"gps.uere_m": str(UERE_M)})
        if utc:
            rec.add_metadata(ex.TIME_METADATA, {"unix_minus_boot_s": repr(BOOT_UNIX_S),
                                                "source": "test SYSTEM_TIME"})
        for s in sols:
            rec.write_json(ch.ATTITUDE, ch.sample_record(AttitudeSample(s.t_s, 0.1, 0.0, 1.0)), s.t_s)
            if nav:
                rec.write_json(ch.NAV_SOLUTION, ch.solution_record(s), s.t_s)
                rec.write_json(ch.DR_SOLUTION, ch.solution_record(s), s.t_s)
    return sols


@pytest.fixture
def run(tmp_path: Path) -> tuple[Path, list[NavSolution]]:
    path = tmp_path / "run.mcap"
    return path, _record(path)


def _iso_unix(text: str) -> float:
    assert text.endswith("Z")
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def test_csv_round_trip_without_utc_keeps_boot_seconds(run: tuple[Path, list[NavSolution]],
                                                      tmp_path: Path) -> None:
    path, sols = run
    out = tmp_path / "nav.csv"
    result = ex.export(path, out)  # format from the suffix
    assert (result.format, result.count, result.complete) == ("csv", len(sols), True)
    assert "boot time" in result.time_base
    with out.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(ex.CSV_COLUMNS) and len(rows) == len(sols)
    for r, s in zip(rows, sols, strict=True):
        assert float(r["t_s"]) == pytest.approx(s.t_s, abs=5e-4)
        assert r["time_utc"] == ""
        assert float(r["lat_deg"]) == pytest.approx(s.lat_deg, abs=1e-8)
        assert float(r["lon_deg"]) == pytest.approx(s.lon_deg, abs=1e-8)
        assert float(r["eph_m"]) == pytest.approx(s.eph_m, abs=5e-4)
        assert r["mode"] == s.mode.value
        if math.isfinite(s.alt_amsl_m):
            assert float(r["alt_amsl_m"]) == pytest.approx(s.alt_amsl_m, abs=5e-3)
        else:
            assert r["alt_amsl_m"] == ""


def test_csv_carries_iso_utc_when_the_recording_maps_boot_time(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    sols = _record(path, utc=True)
    out = tmp_path / "nav.csv"
    assert ex.export(path, out, "csv").time_base.startswith("UTC")
    with out.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r, s in zip(rows, sols, strict=True):
        assert _iso_unix(r["time_utc"]) == pytest.approx(BOOT_UNIX_S + s.t_s, abs=1e-3)
    assert rows[0]["time_utc"].startswith("2023-11-14T22:")


def test_gpx_round_trip_with_hdop_equivalent_and_eph_extension(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    sols = _record(path, utc=True)
    out = tmp_path / "nav.gpx"
    ex.export(path, out, "gpx")
    root = ET.parse(out).getroot()
    assert root.tag == f"{{{ex.GPX_NS}}}gpx" and root.get("version") == "1.1"
    pts = root.findall("g:trk/g:trkseg/g:trkpt", GPX)
    assert len(pts) == len(sols)
    for p, s in zip(pts, sols, strict=True):
        assert float(p.get("lat", "nan")) == pytest.approx(s.lat_deg, abs=1e-8)
        assert float(p.get("lon", "nan")) == pytest.approx(s.lon_deg, abs=1e-8)
        ele = p.find("g:ele", GPX)
        assert (ele is None) == (not math.isfinite(s.alt_amsl_m))
        if ele is not None:
            assert float(ele.text or "nan") == pytest.approx(s.alt_amsl_m, abs=5e-3)
        assert _iso_unix(p.findtext("g:time", "", GPX)) == pytest.approx(BOOT_UNIX_S + s.t_s, abs=1e-3)
        assert float(p.findtext("g:hdop", "nan", GPX)) == pytest.approx(s.eph_m / UERE_M, abs=1e-3)
        assert p.findtext("g:type", "", GPX) == s.mode.value
        assert float(p.findtext("g:extensions/f:eph_m", "nan", GPX)) == pytest.approx(s.eph_m, abs=5e-4)
        assert p.findtext("g:extensions/f:mode", "", GPX) == s.mode.value
        assert float(p.findtext("g:extensions/f:t_s", "nan", GPX)) == pytest.approx(s.t_s, abs=5e-4)
        # GPX 1.1 element order inside wptType: ele, time, ..., type, ..., hdop, ..., extensions
        order = [c.tag.split("}")[1] for c in p]
        assert order == [t for t in ("ele", "time", "type", "hdop", "extensions") if t in order]


def test_gpx_without_utc_has_no_invented_times(run: tuple[Path, list[NavSolution]],
                                               tmp_path: Path) -> None:
    path, _ = run
    out = tmp_path / "nav.gpx"
    ex.export(path, out)
    root = ET.parse(out).getroot()
    assert root.findall(".//g:time", GPX) == []
    assert "boot time" in root.findtext("g:metadata/g:desc", "", GPX)


def test_gpx_reads_back_with_gpxpy_when_installed(tmp_path: Path) -> None:
    gpxpy = pytest.importorskip("gpxpy", reason="gpxpy is not installed (optional cross-check)")
    path = tmp_path / "run.mcap"
    sols = _record(path, utc=True)
    out = tmp_path / "nav.gpx"
    ex.export(path, out)
    gpx = gpxpy.parse(out.read_text(encoding="utf-8"))
    pts = gpx.tracks[0].segments[0].points
    assert len(pts) == len(sols)
    assert pts[3].latitude == pytest.approx(sols[3].lat_deg, abs=1e-8)
    assert pts[3].horizontal_dilution == pytest.approx(sols[3].eph_m / UERE_M, abs=1e-3)
    assert pts[3].time.timestamp() == pytest.approx(BOOT_UNIX_S + sols[3].t_s, abs=1e-3)


def test_kml_round_trip_colours_runs_by_mode(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    sols = _record(path, utc=True)
    out = tmp_path / "nav.kml"
    ex.export(path, out, "KML")
    doc = ET.parse(out).getroot().find("k:Document", KML)
    assert doc is not None
    colours = {s.get("id"): s.findtext("k:LineStyle/k:color", "", KML)
               for s in doc.findall("k:Style", KML)}
    assert set(colours) == {f"mode-{m}" for m in set(MODES)}
    assert len(set(colours.values())) == len(colours)  # every mode its own colour
    placemarks = doc.findall("k:Folder/k:Placemark", KML)
    expected_runs = ["GPS", "VISION", "DEAD_RECKONING", "VISION", "LOST"]
    assert [p.findtext("k:styleUrl", "", KML) for p in placemarks] == [f"#mode-{m}" for m in expected_runs]
    times: list[float] = []
    coords_own: list[tuple[float, ...]] = []
    ends: list[tuple[float, ...]] = []
    for i, p in enumerate(placemarks):
        data = {d.get("name"): d.findtext("k:value", "", KML)
                for d in p.findall("k:ExtendedData/k:Data", KML)}
        assert data["mode"] == expected_runs[i]
        t = [float(v) for v in data["t_s"].split()]
        eph = [float(v) for v in data["eph_m"].split()]
        geom = p.find("k:LineString", KML)
        if geom is None:
            geom = p.find("k:Point", KML)
        assert geom is not None
        coords = [tuple(float(x) for x in c.split(","))
                  for c in geom.findtext("k:coordinates", "", KML).split()]
        last = i == len(placemarks) - 1
        assert len(coords) == len(t) + (0 if last else 1) == len(eph) + (0 if last else 1)
        assert geom.findtext("k:altitudeMode", "", KML) == ("clampToGround" if last else "absolute")
        begin = _iso_unix(p.findtext("k:TimeSpan/k:begin", "", KML))
        assert begin == pytest.approx(BOOT_UNIX_S + t[0], abs=1e-3)
        times += t
        coords_own += coords[:len(t)]
        ends.append(coords[-1])
    assert times == pytest.approx([s.t_s for s in sols], abs=5e-4)
    for (lon, lat, *alt), s in zip(coords_own, sols, strict=True):
        assert (lat, lon) == pytest.approx((s.lat_deg, s.lon_deg), abs=1e-8)
        if alt:  # runs with an unknown altitude are clamped to the ground and carry none
            assert alt[0] == pytest.approx(s.alt_amsl_m, abs=5e-3)
    # the coloured line has no holes: each run ends where the next one starts
    starts = [c for i, c in enumerate(coords_own) if i > 0 and MODES[i] != MODES[i - 1]]
    assert [e[:2] for e in ends[:-1]] == [s[:2] for s in starts]


def test_a_single_point_run_in_the_middle_is_still_a_line(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _record(path)
    out = tmp_path / "nav.kml"
    ex.export(path, out)
    pm = ET.parse(out).getroot().findall(".//k:Placemark", KML)[3]  # the one-point VISION run
    assert pm.find("k:LineString", KML) is not None and pm.find("k:TimeSpan", KML) is None


def test_truncated_recording_is_exported_with_a_warning(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    sols = _record(path, chunk_size=2048, flush_interval_s=0.0)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    out = tmp_path / "cut.csv"
    with pytest.warns(ex.IncompleteRecordingWarning, match="incomplete"):
        result = ex.export(cut, out)
    assert not result.complete and 0 < result.count < len(sols)
    with out.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["t_s"]) for r in rows] == pytest.approx([s.t_s for s in sols[:len(rows)]], abs=5e-4)


def test_dead_reckoning_channel_through_the_command(run: tuple[Path, list[NavSolution]], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    path, sols = run
    out = tmp_path / "dr.gpx"
    assert main(["export", str(path), "--out", str(out), "--dead-reckoning"]) == 0
    assert f"exported {len(sols)} solutions" in capsys.readouterr().out
    root = ET.parse(out).getroot()
    assert root.findtext("g:trk/g:name", "", GPX) == ch.DR_SOLUTION


def test_recording_without_nav_solution_is_a_one_line_error(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "att.mcap"
    _record(path, nav=False)
    with pytest.raises(InputError, match="no navigation-solution messages on /nav/solution"):
        ex.export(path, tmp_path / "x.csv")
    assert main(["export", str(path), "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no navigation-solution" in err
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize("args, message", [
    (["--format", "shp"], "--format shp: unknown export format"),
    ([], "the suffix: unknown export format"),
])
def test_unknown_format_is_a_one_line_error(run: tuple[Path, list[NavSolution]], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str], args: list[str],
                                            message: str) -> None:
    path, _ = run
    assert main(["export", str(path), "--out", str(tmp_path / "nav.txt"), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_unwritable_output_is_a_one_line_error_and_leaves_nothing(run: tuple[Path, list[NavSolution]],
                                                                 tmp_path: Path) -> None:
    path, _ = run
    with pytest.raises(InputError, match="cannot write export"):
        ex.export(path, tmp_path / "missing" / "nav.csv")
    with pytest.raises(InputError, match="is a folder"):
        ex.export(path, tmp_path, "csv")
    with pytest.raises(InputError, match="overwrite its input"):
        ex.export(path, path, "csv")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    with pytest.raises(InputError, match="MCAP file not found"):
        ex.export(tmp_path / "nope.mcap", tmp_path / "nav.csv")
