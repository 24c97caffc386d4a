"""``fbnav map info`` / ``fbnav map preview``: map facts, the preview picture, tracks, the CLI."""

from __future__ import annotations

import argparse
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.types import NavMode, NavSolution
from logs import cli
from logs.commands import map_cmd
from vision.maps import GeoMap, MapGapWarning, MapTile, load_map, map_from_array
from vision.maps import info as mi

PROCEDURAL = "builtin:procedural?size_m=600x600&gsd_m=0.5&with_gap=1"
LAT0, LON0 = 60.45, 22.30
GAP_BGR = np.array(mi._GAP_LINE_BGR)
GAP_BASE_BGR = np.array(mi._GAP_BASE_BGR)


@pytest.fixture(scope="module")
def proc() -> GeoMap:
    return load_map(PROCEDURAL)


@pytest.fixture(scope="module")
def turku(shared_data: Path) -> GeoMap:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MapGapWarning)
        return load_map(shared_data / "maps" / "turku_wildnav" / "map.csv")


def _rect_map(up_bearing_deg: float = 0.0, gsd_x: float = 0.5, gsd_y: float = 0.5,
              w: int = 400, h: int = 300, valid: np.ndarray | None = None,
              colour: tuple[int, int, int] = (40, 90, 40)) -> GeoMap:
    """A one-tile map centred on (LAT0, LON0) whose image "up" points at ``up_bearing_deg``."""
    ltp = LocalTangentPlane(LAT0, LON0, 0.0)
    a = math.radians(up_bearing_deg)
    up, right = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    hu, hr = 0.5 * h * gsd_y * up, 0.5 * w * gsd_x * right
    ne = np.array([hu - hr, hu + hr, -hu + hr, -hu - hr])  # TL, TR, BR, BL
    lat, lon, _ = ltp.geodetic_from_ned(ne[:, 0], ne[:, 1])
    img = np.full((h, w, 3), colour, np.uint8)
    return map_from_array(img, np.stack([lat, lon], axis=-1), name="rect", valid=valid)


# ------------------------------------------------------------------------------------ map_info


def test_procedural_map_info_extent_corners_gap_and_elevation(proc: GeoMap) -> None:
    info = mi.map_info(proc)
    json.dumps(info, allow_nan=False)  # JSON-ready, no NaN
    assert info["format"] == "procedural" and info["crs"] == "EPSG:4326"
    assert info["tile_count"] == 4 and info["imaged_tile_count"] == 3
    assert info["gaps"] == ["procedural_0_ne"] and info["gap_count"] == 1
    assert info["extent_north_m"] == pytest.approx(600.0, abs=1e-3)
    assert info["extent_east_m"] == pytest.approx(600.0, abs=1e-3)
    assert (info["origin_lat_deg"], info["origin_lon_deg"]) == (60.68, 22.0)
    assert info["ground_elevation_amsl_m"] == 25.0 and info["ground_elevation_source"] == "builtin"
    assert info["origin_h_m"] == 25.0
    assert info["gsd_m"] == {"min": 0.5, "max": 0.5, "median": 0.5}
    # The overall box corners are the NE box corners through pymap3d (TL = north max, east min).
    ltp = LocalTangentPlane(60.68, 22.0, 25.0)
    lat, lon = (float(v) for v in ltp.geodetic_from_ned(300.0, -300.0)[:2])
    assert info["corners_latlon"]["top_left"] == pytest.approx([lat, lon], abs=1e-7)
    # The north-west tile shares the map's top-left corner; every tile is north-up.
    nw = next(t for t in info["tiles"] if t["name"] == "procedural_0_nw")
    assert nw["corners_latlon"]["top_left"] == pytest.approx([lat, lon], abs=1e-7)
    assert all(abs(t["rotation_deg"]) < 0.01 for t in info["tiles"])
    gap = next(t for t in info["tiles"] if t["gap"])
    assert gap["gsd_m"] is None and gap["nodata_fraction"] is None


def test_gap_share_of_the_ground_matches_the_tile_layout(proc: GeoMap) -> None:
    cov = mi.map_info(proc)["coverage"]
    # Only the NE tile's part not overlapped by imaged tiles is GAP: (H/2 - ov) x (W/2 - ov) px
    # of the 1200 x 1200 px image, ov = 4 px (2 m at 0.5 m/px). Sampling on a 1 m grid is off by
    # at most the boundary cells: perimeter x step / area < 0.002.
    expected = (596 / 1200) ** 2
    assert cov["grid_m"] == pytest.approx(1.0)
    assert cov["gap"] == pytest.approx(expected, abs=0.002)
    assert cov["valid"] == pytest.approx(1.0 - expected, abs=0.002)
    assert cov["nodata"] == 0.0 and cov["off_map"] == 0.0


def test_nodata_share_per_tile_and_on_the_ground() -> None:
    valid = np.ones((300, 400), bool)
    valid[:150, :200] = False  # exactly a quarter
    info = mi.map_info(_rect_map(valid=valid))
    assert info["tiles"][0]["nodata_fraction"] == 0.25
    assert info["nodata_fraction"] == 0.25
    assert info["coverage"]["nodata"] == pytest.approx(0.25, abs=0.005)
    assert info["coverage"]["off_map"] == 0.0


def test_rotated_tile_with_non_square_pixels() -> None:
    info = mi.map_info(_rect_map(up_bearing_deg=30.0, gsd_x=0.4, gsd_y=0.25))
    t = info["tiles"][0]
    assert t["rotation_deg"] == pytest.approx(30.0, abs=1e-3)
    assert t["gsd_x_m"] == pytest.approx(0.4, rel=1e-5)
    assert t["gsd_y_m"] == pytest.approx(0.25, rel=1e-5)
    assert t["gsd_m"] == pytest.approx(math.sqrt(0.4 * 0.25), rel=1e-5)
    assert t["centre_latlon"] == pytest.approx([LAT0, LON0], abs=1e-7)
    # A rotated rectangle fills only part of its north-up box: off-map corners appear.
    cos, sin = math.cos(math.radians(30)), math.sin(math.radians(30))
    w_m, h_m = 400 * 0.4, 300 * 0.25
    box = (w_m * cos + h_m * sin) * (w_m * sin + h_m * cos)
    assert info["coverage"]["valid"] == pytest.approx(w_m * h_m / box, abs=0.01)


def test_text_output_lists_everything(proc: GeoMap) -> None:
    text = mi.format_map_info(mi.map_info(proc))
    for needle in ("EPSG:4326", "procedural_0_ne", "1 gap(s)", "60.6800000 N", "25.00 m AMSL",
                   "600.0 m north x 600.0 m east", "24.6", "top_left", "builtin"):
        assert needle in text, needle
    assert "nan" not in text.lower() and "-0.00 " not in text
    assert sum(line.startswith("procedural_0_") for line in text.splitlines()) == 4


def test_elevation_source_is_explained() -> None:
    text = mi.format_map_info(mi.map_info(_rect_map()))
    assert "constructor" in text  # map_from_array: given to the constructor


# ------------------------------------------------------------------------------------ preview


def test_preview_marks_gaps_and_off_map_and_keeps_the_size(proc: GeoMap) -> None:
    img = mi.preview_image(proc, max_side_px=600)
    assert img.dtype == np.uint8 and img.ndim == 3 and max(img.shape[:2]) <= 600
    grid = mi.preview_grid(proc, 600)
    i, j = np.rint(grid.pixel_from_ne([250.0, 100.0])).astype(int)  # gap part, off its label
    patch = img[j - 10:j + 10, i - 10:i + 10].reshape(-1, 3)
    is_line = np.all(patch == GAP_BGR, axis=1)
    is_base = np.all(patch == GAP_BASE_BGR, axis=1)
    assert np.all(is_line | is_base) and 0.1 < is_line.mean() < 0.4  # hatched, 3 px in 14
    i, j = np.rint(grid.pixel_from_ne([-150.0, -150.0])).astype(int)  # imaged
    assert not np.any(np.all(img[j - 5:j + 5, i - 5:i + 5] == GAP_BGR, axis=-1))
    i, j = np.rint(grid.pixel_from_ne([0.0, 309.0])).astype(int)  # east margin: off map
    assert np.all(img[j, i] == mi._OFF_MAP_BGR)


def test_preview_paints_nodata_grey() -> None:
    valid = np.ones((300, 400), bool)
    valid[100:200, 150:250] = False
    m = _rect_map(valid=valid)
    img = mi.preview_image(m, max_side_px=400)
    grid = mi.preview_grid(m, 400)
    i, j = np.rint(grid.pixel_from_ne([0.0, 0.0])).astype(int)  # the hole is at the centre
    assert np.all(img[j - 5:j + 5, i - 5:i + 5] == mi._NODATA_BGR)
    i, j = np.rint(grid.pixel_from_ne([0.0, -70.0])).astype(int)  # imagery left of the hole
    assert np.all(img[j, i] == (40, 90, 40))


def _magenta(img: np.ndarray) -> np.ndarray:
    return np.all(img == mi._ELLIPSE_BGR, axis=-1) | (
        (img[..., 0] > 200) & (img[..., 2] > 200) & (img[..., 1] < 80))


def _magenta_ne(img: np.ndarray, grid: mi.PreviewGrid, centre_ne: np.ndarray, radius_m: float
                ) -> np.ndarray:
    """North/east offsets (m) from ``centre_ne`` of ellipse-coloured pixels within ``radius_m``."""
    jj, ii = np.nonzero(_magenta(img))
    ne = np.stack([grid.north_max_m - jj * grid.gsd_m, grid.east_min_m + ii * grid.gsd_m], -1)
    ne -= centre_ne
    return ne[np.hypot(ne[:, 0], ne[:, 1]) < radius_m]  # not the legend's swatch


def test_ellipses_are_two_sigma_and_oriented() -> None:
    m = _rect_map(w=800, h=800, gsd_x=0.5, gsd_y=0.5)
    # One point east of the centre with sigma_n = 40 m, sigma_e = 20 m; ellipse only at it.
    track = np.array([[0.0, 60.0], [0.0, 60.0]])
    cov = np.array([np.diag([40.0**2, 20.0**2])] * 2)
    img = mi.preview_image(m, 800, track, cov)
    grid = mi.preview_grid(m, 800, track, cov)
    ne = _magenta_ne(img, grid, track[0], 120.0)
    tol = 2.5 * grid.gsd_m  # line width plus rounding
    assert np.abs(ne[:, 0]).max() == pytest.approx(2 * 40.0, abs=tol)
    assert np.abs(ne[:, 1]).max() == pytest.approx(2 * 20.0, abs=tol)
    # Rotated: major axis along bearing 45 deg (north-east), semi-axes 2 x 40 m and 2 x 10 m.
    r = np.array([[1.0, -1.0], [1.0, 1.0]]) / math.sqrt(2)
    cov45 = r @ np.diag([40.0**2, 10.0**2]) @ r.T
    img = mi.preview_image(m, 800, track, np.array([cov45] * 2))
    ne = _magenta_ne(img, grid, track[0], 120.0)
    far = ne[np.argmax(np.hypot(ne[:, 0], ne[:, 1]))]
    assert np.hypot(*far) == pytest.approx(80.0, abs=tol)
    assert math.degrees(math.atan2(far[1], far[0])) % 180.0 == pytest.approx(45.0, abs=3.0)


def test_a_track_off_the_map_grows_the_picture(proc: GeoMap) -> None:
    track = np.array([[0.0, 0.0], [0.0, 800.0]])
    grid = mi.preview_grid(proc, 800, track)
    assert grid.east_max_m > 800.0 and grid.north_max_m > 300.0
    img = mi.preview_image(proc, 800, track)
    i, j = np.rint(grid.pixel_from_ne([0.0, 600.0])).astype(int)  # on the track, off the map
    assert np.all(img[j, i] == mi._TRACK_BGR)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"max_side_px": 50}, "max side"),
        ({"track_ne": [[0.0, math.nan]]}, "NaN"),
        ({"track_ne": [[0.0, 1.0, 2.0]]}, "N x 2"),
        ({"track_ne": [[0.0, 0.0]], "cov_ne": np.eye(2)}, "1 x 2 x 2"),
        ({"track_ne": [[0.0, 0.0]], "cov_ne": [[[1.0, 0.0], [0.0, -4.0]]]}, "semi-definite"),
        ({"cov_ne": [np.eye(2)]}, "without a track"),
        ({"track_ne": [[0.0, 0.0]], "ellipse_every": 0}, "ellipse spacing"),
    ],
)
def test_preview_bad_inputs(proc: GeoMap, kwargs: dict, needle: str) -> None:
    with pytest.raises(InputError, match=needle):
        mi.preview_image(proc, **kwargs)


@pytest.mark.parametrize(("target", "length"),
                         [(0.9, 0.5), (1.0, 1.0), (260.0, 200.0), (4999.0, 2000.0), (5000.0, 5000.0)])
def test_scale_bar_length(target: float, length: float) -> None:
    assert mi.nice_length_m(target) == pytest.approx(length)


# ------------------------------------------------------------------------------------ tracks


def _nav_record(sol: NavSolution) -> dict:
    from logs import mcap_io  # noqa: PLC0415

    return mcap_io.solution_record(sol)


def test_track_from_mcap_and_csv_agree(proc: GeoMap, tmp_path: Path) -> None:
    from logs import mcap_io  # noqa: PLC0415

    rng = np.random.default_rng(7)
    ne = np.cumsum(rng.normal(0.0, 5.0, (30, 2)), axis=0)
    ll = proc.latlon_from_ne(ne)
    covs = [np.array([[4.0 + k, 1.0], [1.0, 9.0]]) for k in range(30)]
    path = tmp_path / "run.mcap"
    with mcap_io.fbnav_recorder(path) as rec:
        for k in range(30):
            sol = NavSolution(t_s=10.0 + k, lat_deg=float(ll[k, 0]), lon_deg=float(ll[k, 1]),
                              north_m=float(ne[k, 0]), east_m=float(ne[k, 1]), covariance_ne=covs[k],
                              wind_n_mps=0.0, wind_e_mps=0.0, heading_bias_rad=0.0, mode=NavMode.VISION)
            rec.write_json(mcap_io.NAV_SOLUTION, _nav_record(sol), sol.t_s)
    tr = map_cmd.read_track(path, proc)
    assert tr.ne_m == pytest.approx(ne, abs=1e-4)
    assert tr.cov_ne_m2 == pytest.approx(np.array(covs))
    assert tr.t_s[0] == 10.0 and len(tr.t_s) == 30
    # A CSV with lat/lon (e.g. truth.csv) and one with north/east give the same track.
    (tmp_path / "ll.csv").write_text("t_s,lat_deg,lon_deg,eph_m\n" + "".join(
        f"{10 + k},{ll[k, 0]:.10f},{ll[k, 1]:.10f},3.0\n" for k in range(30)))
    (tmp_path / "ne.csv").write_text("t_s, north_m, east_m\n" + "".join(
        f"{10 + k},{ne[k, 0]:.6f},{ne[k, 1]:.6f}\n" for k in range(30)))
    a, b = map_cmd.read_track(tmp_path / "ll.csv", proc), map_cmd.read_track(tmp_path / "ne.csv", proc)
    assert a.ne_m == pytest.approx(ne, abs=1e-3) and b.ne_m == pytest.approx(ne, abs=1e-5)
    assert a.cov_ne_m2 == pytest.approx(np.array([9.0 * np.eye(2)] * 30)) and b.cov_ne_m2 is None


@pytest.mark.parametrize(
    ("name", "text", "needle"),
    [
        ("a.csv", "t_s,x,y\n1,2,3\n", "needs columns"),
        ("b.csv", "t_s,north_m,east_m\n1,2,\n", "non-numeric"),
        ("c.csv", "t_s,north_m,east_m\n", "no points"),
        ("d.txt", "", "unknown track type"),
    ],
)
def test_bad_tracks(proc: GeoMap, tmp_path: Path, name: str, text: str, needle: str) -> None:
    (tmp_path / name).write_text(text)
    with pytest.raises(InputError, match=needle):
        map_cmd.read_track(tmp_path / name, proc)


# ------------------------------------------------------------------------------------ CLI


@pytest.fixture()
def fbnav():  # noqa: ANN201
    """``logs.cli.main`` (the map command is registered in ``logs.cli.COMMANDS``)."""
    assert "map_cmd" in cli.COMMANDS
    return cli.main


def test_cli_info_text_and_json(fbnav, capsys: pytest.CaptureFixture[str]) -> None:  # noqa: ANN001
    assert fbnav(["map", "info", PROCEDURAL]) == 0
    assert "procedural_0_ne" in capsys.readouterr().out
    assert fbnav(["map", "info", PROCEDURAL, "--json", "--ground-elevation", "12.5"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["ground_elevation_source"] == "argument" and data["origin_h_m"] == 12.5


def test_cli_preview_with_track(fbnav, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # noqa: ANN001
    track = tmp_path / "truth.csv"
    track.write_text("t_s,north_m,east_m,eph_m\n0,0,0,5\n1,50,20,6\n2,90,80,8\n")
    out = tmp_path / "p.png"
    assert fbnav(["map", "preview", PROCEDURAL, "--out", str(out), "--track", str(track),
                  "--max-side", "500"]) == 0
    assert "track of 3 points" in capsys.readouterr().out
    import cv2  # noqa: PLC0415

    img = cv2.imread(str(out))
    assert img is not None and max(img.shape[:2]) <= 500
    assert _magenta(img).any() and np.all(img == mi._TRACK_BGR, axis=-1).any()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["map", "info", "/nonexistent/map.csv"], "map file not found"),
        (["map", "info", "builtin:procedural?size_m=-5"], "must be positive"),
        (["map", "preview", PROCEDURAL, "--out", "x.bmp"], ".png or .jpg"),
        (["map", "preview", PROCEDURAL, "--out", "/nonexistent/dir/x.png"], "does not exist"),
        (["map", "preview", PROCEDURAL, "--out", "{tmp}/x.png", "--track", "/no/run.mcap"],
         "track file not found"),
    ],
)
def test_cli_bad_input_is_one_line(fbnav, tmp_path: Path, argv: list[str], needle: str,  # noqa: ANN001
                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert fbnav([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("fbnav: error:")]
    assert len(err) == 1 and needle in err[0], err


def test_add_parser_registers_both_actions() -> None:
    parser = argparse.ArgumentParser()
    map_cmd.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["map", "preview", "M", "--out", "o.png", "--track", "t.csv"])
    assert args.func is map_cmd.run_preview and args.track == "t.csv" and args.max_side == 1600
    assert parser.parse_args(["map", "info", "M", "--json"]).func is map_cmd.run_info


# ------------------------------------------------------------------------------------ real tiles


def test_turku_info(turku: GeoMap) -> None:
    info = mi.map_info(turku)
    json.dumps(info, allow_nan=False)
    assert info["tile_count"] == 15 and info["imaged_tile_count"] == 12
    assert info["gaps"] == ["sat_map_07.png", "sat_map_09.png", "sat_map_10.png"]
    gsd = [t["gsd_m"] for t in info["tiles"] if not t["gap"]]
    assert 0.133 < min(gsd) < 0.136 and 0.140 < max(gsd) < 0.142  # README: 0.135-0.141 m/px
    assert info["extent_north_m"] == pytest.approx(865.0, abs=5.0)  # README: ~ 860 x 600 m
    assert info["extent_east_m"] == pytest.approx(598.0, abs=5.0)
    box = info["bbox_latlon"]
    assert box["lat_min"] == pytest.approx(60.4009, abs=2e-4) and box["lon_max"] == pytest.approx(
        22.4713, abs=2e-4)
    cov = info["coverage"]
    assert cov["gap"] == pytest.approx(3 / 15, abs=0.01)  # three of fifteen ~equal tiles
    assert cov["off_map"] < 0.005 and info["nodata_fraction"] == 0.0
    assert info["ground_elevation_source"] == "default"
    assert "0.0 assumed" in mi.format_map_info(info)


def test_turku_preview_hatches_the_three_gaps(turku: GeoMap) -> None:
    img = mi.preview_image(turku, max_side_px=700)
    grid = mi.preview_grid(turku, 700)
    for t in turku.gaps:
        i, j = np.rint(grid.pixel_from_ne(t.corners_ne().mean(axis=0) + [30.0, 30.0])).astype(int)
        patch = img[j - 6:j + 6, i - 6:i + 6].reshape(-1, 3)
        assert np.all(patch == GAP_BGR, axis=1).any(), t.name
    for t in turku.tiles[:3]:
        i, j = np.rint(grid.pixel_from_ne(t.corners_ne().mean(axis=0))).astype(int)
        assert not np.all(img[j - 6:j + 6, i - 6:i + 6] == GAP_BGR, axis=-1).any(), t.name


def test_geotiff_and_four_corner_maps_are_described(tmp_path: Path) -> None:
    rasterio = pytest.importorskip("rasterio")
    import cv2  # noqa: PLC0415
    from affine import Affine  # noqa: PLC0415

    img = np.random.default_rng(3).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    tif = tmp_path / "ortho.tif"
    with rasterio.open(tif, "w", driver="GTiff", width=160, height=120, count=3, dtype="uint8",
                       crs="EPSG:32634", transform=Affine(0.5, 0.0, 500000.0, 0.0, -0.5, 6700000.0)) as ds:
        ds.write(img.transpose(2, 0, 1))
    info = mi.map_info(load_map(tif))
    assert info["format"] == "geotiff" and "32634" in info["crs"]
    assert info["tiles"][0]["gsd_m"] == pytest.approx(0.5, rel=2e-3)  # UTM scale factor ~0.9996
    assert info["georef_max_error_px"] < 0.5
    png = tmp_path / "photo.png"
    cv2.imwrite(str(png), img)
    png.with_suffix(".json").write_text(json.dumps({"corners": {
        "top_left": [60.4045, 22.4600], "top_right": [60.4045, 22.4610],
        "bottom_right": [60.4040, 22.4610], "bottom_left": [60.4040, 22.4600]},
        "ground_elevation_amsl_m": 12.0}))
    info = mi.map_info(load_map(png))
    assert info["format"] == "four_corner" and info["ground_elevation_source"] == "sidecar"
    assert info["tiles"][0]["corners_latlon"]["bottom_right"] == [60.404, 22.461]


def test_nodata_where_two_tiles_overlap_is_grey_not_off_map() -> None:
    """Both tiles lack data in their 40 m overlap: the preview must say nodata there."""
    ltp = LocalTangentPlane(LAT0, LON0, 0.0)
    tiles = []
    for name, e0 in (("west", -100.0), ("east", -20.0)):
        ne = np.array([[50.0, e0], [50.0, e0 + 120.0], [-50.0, e0 + 120.0], [-50.0, e0]])
        lat, lon, _ = ltp.geodetic_from_ned(ne[:, 0], ne[:, 1])
        valid = np.ones((200, 240), bool)  # 0.5 m/px; the overlap is east -20..20 m
        if name == "west":
            valid[:, 160:] = False
        else:
            valid[:, :80] = False
        tiles.append(MapTile(name, np.stack([lat, lon], -1), 240, 200,
                             np.full((200, 240, 3), 90, np.uint8), valid))
    m = GeoMap("two", tiles, 0.0, origin_latlon=(LAT0, LON0))
    assert mi.map_info(m)["coverage"]["nodata"] == pytest.approx(40 / 200, abs=0.01)
    img = mi.preview_image(m, 400)
    i, j = np.rint(mi.preview_grid(m, 400).pixel_from_ne([0.0, 0.0])).astype(int)
    assert np.all(img[j - 3:j + 3, i - 3:i + 3] == mi._NODATA_BGR)
