"""Map loaders: WildNav CSV tiles, four-corner JSON maps, GeoTIFFs, load_map dispatch and errors."""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion.errors import MapError
from fusion.geodesy import LocalTangentPlane
from vision.maps import (
    Coverage,
    GeoMap,
    GeoreferenceWarning,
    MapGapWarning,
    load_map,
    map_from_array,
)
from vision.maps.base import apply_homography

LAT0, LON0 = 60.50, 22.50
HEADER = "Filename, Top_left_lat,Top_left_lon,Bottom_right_lat,Bottom_right_long"
LTP = LocalTangentPlane(LAT0, LON0, 0.0)


def _texture(rng: np.random.Generator, h: int, w: int, grey: bool = False) -> np.ndarray:
    """Smooth random texture (uint8), grey H×W or colour H×W×3."""
    small = rng.integers(40, 216, (h // 8 + 2, w // 8 + 2, 1 if grey else 3), dtype=np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return img if grey else img.reshape(h, w, 3)


def _latlon(north_m: float, east_m: float) -> tuple[float, float]:
    lat, lon, _ = LTP.geodetic_from_ned(np.array(north_m), np.array(east_m))
    return float(lat), float(lon)


# ------------------------------------------------------------------------------------ WildNav
def _write_wildnav(folder: Path) -> dict[str, tuple[float, float, float, float]]:
    """Four tiles in a 2x2 block (each about 100 m), different sizes, overlapping by ~0.3 m.

    a: RGBA 410x300 (alpha 0 in a corner square), b: BGR 400x290, c: listed but missing,
    d: grey 420x310. Returns name -> (top lat, left lon, bottom lat, right lon).
    """
    rng = np.random.default_rng(1)
    boxes_ne = {  # (north_max, east_min, north_min, east_max) in LTP metres
        "tile_a.png": (100.0, -100.0, -0.3, 0.3),
        "tile_b.png": (100.0, 0.0, 0.0, 100.0),
        "tile_c.png": (0.3, -100.0, -100.0, 0.3),
        "tile_d.png": (0.0, -0.3, -100.0, 100.0),
    }
    corners = {}
    for name, (n1, e0, n0, e1) in boxes_ne.items():
        top, left = _latlon(n1, e0)
        bottom, right = _latlon(n0, e1)
        corners[name] = (top, left, bottom, right)
    a = np.dstack([_texture(rng, 300, 410), np.full((300, 410), 255, np.uint8)])
    a[:50, :60, 3] = 0
    cv2.imwrite(str(folder / "tile_a.png"), a)
    cv2.imwrite(str(folder / "tile_b.png"), _texture(rng, 290, 400))
    cv2.imwrite(str(folder / "tile_d.png"), _texture(rng, 310, 420, grey=True))
    lines = [HEADER]
    for name in ("tile_d.png", "tile_b.png", "tile_c.png", "tile_a.png"):  # not in order
        t, left, b, r = corners[name]
        lines.append(f'"{name}",   {t:.9f},  {left:.9f},   {b:.9f},  {r:.9f}')
    (folder / "map.csv").write_text("\n".join(lines) + "\n")
    return corners


def _load_warned(spec: Path | str, **kw: float) -> GeoMap:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gmap = load_map(spec, **kw)
    gap_warnings = [w for w in caught if issubclass(w.category, MapGapWarning)]
    others = [w for w in caught if not issubclass(w.category, MapGapWarning)]
    assert not others, [str(w.message) for w in others]
    assert len(gap_warnings) == 1, "exactly one MapGapWarning per load"
    return gmap


def test_wildnav_tiles_sizes_gap_and_alpha(tmp_path: Path) -> None:
    _write_wildnav(tmp_path)
    with pytest.warns(MapGapWarning, match="tile_c.png"):
        gmap = load_map(tmp_path / "map.csv")
    by_name = {t.name: t for t in gmap.tiles}
    assert [t.name for t in gmap.gaps] == ["tile_c.png"]
    assert (by_name["tile_a.png"].width, by_name["tile_a.png"].height) == (410, 300)
    assert (by_name["tile_d.png"].width, by_name["tile_d.png"].height) == (420, 310)
    # each tile's transform comes from its own size: 100 m over 410 px vs 400 px
    assert by_name["tile_a.png"].gsd_m() == pytest.approx(100.3 / math.sqrt(410 * 300), rel=1e-3)
    assert by_name["tile_b.png"].gsd_m() == pytest.approx(math.sqrt(1e4 / (400 * 290)), rel=1e-3)
    ne = gmap.ne_from_latlon(*_latlon(-50.0, -50.0))  # centre of the missing tile
    assert gmap.coverage_at_ne(ne) == Coverage.GAP
    assert gmap.coverage_at_ne(gmap.ne_from_latlon(*_latlon(50.0, 50.0))) == Coverage.VALID
    assert gmap.coverage_at_ne(gmap.ne_from_latlon(*_latlon(50.0, 300.0))) == Coverage.OFF_MAP
    ne_alpha0 = apply_homography(by_name["tile_a.png"].ne_from_pixel, np.array([10.0, 10.0]))
    assert gmap.coverage_at_ne(ne_alpha0) == Coverage.NODATA  # alpha == 0 there
    assert gmap.ground_elevation_amsl_m == 0.0 and gmap.ground_elevation_source == "default"


def test_wildnav_pixel_latlon_ned_round_trip(tmp_path: Path) -> None:
    corners = _write_wildnav(tmp_path)
    gmap = _load_warned(tmp_path / "map.csv")
    rng = np.random.default_rng(2)
    for tile in gmap.tiles:
        if tile.is_gap:
            continue
        top, left, bottom, right = corners[tile.name]
        uv = rng.uniform(-0.5, [tile.width - 0.5, tile.height - 0.5], (200, 2))
        # WildNav's definition: north-up, lat/lon linear across the outer pixel edges
        lat = top + (uv[:, 1] + 0.5) / tile.height * (bottom - top)
        lon = left + (uv[:, 0] + 0.5) / tile.width * (right - left)
        ne = gmap.ne_from_latlon(lat, lon)
        uv_back = apply_homography(tile.pixel_from_ne, ne)
        assert np.max(np.abs(uv_back - uv)) < 0.05, tile.name  # sub-pixel against the format
        ne_exact = apply_homography(tile.ne_from_pixel, uv)
        latlon = gmap.latlon_from_ne(ne_exact)
        assert np.max(np.abs(gmap.ne_from_latlon(latlon[:, 0], latlon[:, 1]) - ne_exact)) < 1e-4
        assert np.max(np.abs(apply_homography(tile.pixel_from_ne, ne_exact) - uv)) < 1e-6


def test_wildnav_seam_is_neither_gap_nor_dark_line(tmp_path: Path) -> None:
    _write_wildnav(tmp_path)
    gmap = _load_warned(tmp_path / "map.csv")
    a = next(t for t in gmap.tiles if t.name == "tile_a.png")
    seam_e = float(a.corners_ne()[:, 1].max())  # tiles a and b overlap between east 0 and here
    north_lo = float(gmap.ne_from_latlon(*_latlon(20.0, 0.0))[0])
    gsd = a.gsd_m() / 2  # finer than the tiles, so the outer half pixel of a tile gets sampled
    crop = gmap.ground_crop(north_lo, north_lo + 60.0, seam_e - 10.0, seam_e + 10.0, gsd)
    assert crop.valid.all()
    profile = cv2.cvtColor(crop.image, cv2.COLOR_BGR2GRAY).astype(float).mean(axis=0)
    # The texture is smooth over a few crop columns, so a seam blended with black would show
    # as a dip of tens of grey levels against the columns two to either side.
    dip = profile[2:-2] - 0.5 * (profile[:-4] + profile[4:])
    assert dip.min() > -8.0, (int(np.argmin(dip)), dip.min())


def test_wildnav_bad_csv_inputs(tmp_path: Path) -> None:
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(MapError, match="empty.csv"):
        load_map(empty)
    header_only = tmp_path / "header.csv"
    header_only.write_text(HEADER + "\n")
    with pytest.raises(MapError, match="header.csv.*no tiles"):
        load_map(header_only)
    cols = tmp_path / "cols.csv"
    cols.write_text('Filename, Top_left_lat,Top_left_lon,Bottom_right_lat\n"a.png", 1, 2, 3\n')
    with pytest.raises(MapError, match="cols.csv.*bottom_right_long"):
        load_map(cols)
    text = tmp_path / "text.csv"
    text.write_text(HEADER + '\n"a.png", 60.1, 22.0, sixty, 22.1\n')
    with pytest.raises(MapError, match="text.csv: row 2.*'sixty'"):
        load_map(text)
    flipped = tmp_path / "flipped.csv"
    flipped.write_text(HEADER + '\n"a.png", 60.0, 22.0, 60.1, 22.1\n')
    with pytest.raises(MapError, match="flipped.csv.*north"):
        load_map(flipped)


def test_wildnav_corrupt_tile_is_a_gap_and_all_missing_is_an_error(tmp_path: Path) -> None:
    _write_wildnav(tmp_path)
    (tmp_path / "tile_b.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    with pytest.warns(MapGapWarning, match=r"unreadable \(tile_b.png\)"):
        gmap = load_map(tmp_path / "map.csv")
    assert sorted(t.name for t in gmap.gaps) == ["tile_b.png", "tile_c.png"]
    for name in ("tile_a.png", "tile_b.png", "tile_d.png"):
        (tmp_path / name).unlink()
    with pytest.raises(MapError, match="map.csv: none of the 4"):
        load_map(tmp_path / "map.csv")


# ------------------------------------------------------------------------------- real tiles
def test_turku_tiles(shared_data: Path) -> None:
    csv_path = shared_data / "maps" / "turku_wildnav" / "map.csv"
    if not csv_path.exists():
        pytest.skip(f"real data not available: {csv_path} is absent")
    with pytest.warns(MapGapWarning) as record:
        gmap = load_map(csv_path)
    assert len([w for w in record if issubclass(w.category, MapGapWarning)]) == 1
    present = [t for t in gmap.tiles if not t.is_gap]
    assert len(gmap.tiles) == 15 and len(present) == 12
    gaps = sorted(Path(t.name).stem for t in gmap.gaps)
    assert gaps == ["sat_map_07", "sat_map_09", "sat_map_10"]
    gsds = [t.gsd_m() for t in present]
    assert min(gsds) > 0.13 and max(gsds) < 0.145
    assert len({(t.width, t.height) for t in present}) > 1  # sizes differ: each its own transform
    n0, n1, e0, e1 = gmap.bounds_ne
    centroid = np.array([(n0 + n1) / 2, (e0 + e1) / 2])
    assert gmap.coverage_at_ne(centroid) == Coverage.GAP
    # seam between sat_map_00 (west) and sat_map_01 (east): no invalid pixel on the seam line
    t00 = next(t for t in gmap.tiles if t.name.startswith("sat_map_00"))
    c = t00.corners_ne()
    seam_e = float(c[1:3, 1].mean())
    mid_n = float(c[:, 0].mean())
    crop = gmap.ground_crop(mid_n - 30.0, mid_n + 30.0, seam_e - 5.0, seam_e + 5.0, 0.1)
    assert crop.valid.all()


# -------------------------------------------------------------------------- four-corner maps
def _write_corner_map(folder: Path, rotation_deg: float = 30.0, sidecar: bool = False,
                      elevation: float | None = 12.0) -> tuple[Path, tuple[float, float]]:
    """A 400x300 photo at 0.5 m/px rotated by ``rotation_deg`` with a white marker at (250, 90).

    Returns the spec path and the marker's lat/lon.
    """
    rng = np.random.default_rng(3)
    img = (_texture(rng, 300, 400) // 2 + 20).astype(np.uint8)  # darker than the marker
    cv2.circle(img, (250, 90), 6, (255, 255, 255), -1)
    th = math.radians(rotation_deg)
    east_axis = np.array([math.sin(th), math.cos(th)])   # image +x, as (north, east)
    south_axis = np.array([-math.cos(th), math.sin(th)])  # image +y

    def ne_of(uv: tuple[float, float]) -> np.ndarray:
        return 0.5 * (uv[0] - 199.5) * east_axis + 0.5 * (uv[1] - 149.5) * south_axis

    corners = {k: list(_latlon(*ne_of(uv))) for k, uv in (
        ("top_left", (-0.5, -0.5)), ("top_right", (399.5, -0.5)),
        ("bottom_right", (399.5, 299.5)), ("bottom_left", (-0.5, 299.5)))}
    cv2.imwrite(str(folder / "photo.png"), img)
    doc: dict[str, object] = {"corners": corners}
    if not sidecar:
        doc["image"] = "photo.png"
    if elevation is not None:
        doc["ground_elevation_amsl_m"] = elevation
    spec = folder / ("photo.json" if sidecar else "map.json")
    spec.write_text(json.dumps(doc))
    return (folder / "photo.png" if sidecar else spec), _latlon(*ne_of((250.0, 90.0)))


def test_four_corner_rotated_marker_lands_on_its_pixel(tmp_path: Path) -> None:
    spec, (lat, lon) = _write_corner_map(tmp_path)
    gmap = load_map(spec)
    assert gmap.ground_elevation_amsl_m == 12.0 and gmap.ground_elevation_source == "sidecar"
    tile = gmap.tiles[0]
    ne = gmap.ne_from_latlon(lat, lon)
    assert np.max(np.abs(apply_homography(tile.pixel_from_ne, ne) - [250.0, 90.0])) < 0.01
    crop = gmap.ground_crop(ne[0] - 20, ne[0] + 20, ne[1] - 20, ne[1] + 20, 0.25)
    grey = cv2.cvtColor(crop.image, cv2.COLOR_BGR2GRAY).astype(float)
    weights = np.clip(grey - 160.0, 0.0, None)  # the marker is the only bright thing
    jj, ii = np.indices(grey.shape)
    centre_ij = np.array([(weights * ii).sum(), (weights * jj).sum()]) / weights.sum()
    found_ne = crop.ne_from_pixel(centre_ij)
    assert np.linalg.norm(found_ne - ne) < 0.1  # < 1/5 of a source pixel (0.5 m)


def test_four_corner_round_trip_and_sidecar(tmp_path: Path) -> None:
    spec, _ = _write_corner_map(tmp_path, rotation_deg=-70.0, sidecar=True, elevation=None)
    (tmp_path / "map.toml").write_text("ground_elevation_amsl_m = 33.5\n")
    gmap = load_map(spec)  # the image, with photo.json beside it
    assert gmap.ground_elevation_amsl_m == 33.5 and gmap.ground_elevation_source == "map.toml"
    assert load_map(spec, ground_elevation_amsl_m=5.0).ground_elevation_source == "argument"
    tile = gmap.tiles[0]
    uv = np.random.default_rng(4).uniform(-0.5, [399.5, 299.5], (100, 2))
    ne = apply_homography(tile.ne_from_pixel, uv)
    latlon = gmap.latlon_from_ne(ne)
    ne2 = gmap.ne_from_latlon(latlon[:, 0], latlon[:, 1])
    assert np.max(np.abs(ne2 - ne)) < 1e-4  # sub-millimetre
    assert np.max(np.abs(apply_homography(tile.pixel_from_ne, ne2) - uv)) < 1e-3


def test_four_corner_bad_inputs(tmp_path: Path) -> None:
    spec, _ = _write_corner_map(tmp_path)
    doc = json.loads(spec.read_text())
    bad = tmp_path / "bad.json"
    bad.write_text('{"image": "photo.png", "corners": ')
    with pytest.raises(MapError, match="bad.json: not valid JSON"):
        load_map(bad)
    twisted = dict(doc)
    c = dict(doc["corners"])
    c["top_right"], c["bottom_right"] = c["bottom_right"], c["top_right"]  # self-intersecting
    twisted["corners"] = c
    (tmp_path / "twisted.json").write_text(json.dumps(twisted))
    with pytest.raises(MapError, match="twisted.json.*convex"):
        load_map(tmp_path / "twisted.json")
    missing_corner = dict(doc)
    missing_corner["corners"] = {k: v for k, v in doc["corners"].items() if k != "bottom_left"}
    (tmp_path / "three.json").write_text(json.dumps(missing_corner))
    with pytest.raises(MapError, match="three.json.*missing bottom_left"):
        load_map(tmp_path / "three.json")
    (tmp_path / "noimg.json").write_text(json.dumps({**doc, "image": "nothere.png"}))
    with pytest.raises(MapError, match="nothere.png"):
        load_map(tmp_path / "noimg.json")
    (tmp_path / "broken.png").write_bytes(b"garbage")
    (tmp_path / "broken.json").write_text(json.dumps({**doc, "image": "broken.png"}))
    with pytest.raises(MapError, match="broken.png"):
        load_map(tmp_path / "broken.json")
    cv2.imwrite(str(tmp_path / "lonely.png"), np.zeros((20, 20, 3), np.uint8))
    with pytest.raises(MapError, match="lonely.png.*lonely.json"):
        load_map(tmp_path / "lonely.png")


# ------------------------------------------------------------------------------ load_map misc
def test_load_map_dispatch_errors(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="nowhere.csv: map file not found"):
        load_map(tmp_path / "nowhere.csv")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(MapError, match="notes.txt: unknown map type"):
        load_map(tmp_path / "notes.txt")
    with pytest.raises(MapError, match="builtin:nothing"):
        load_map("builtin:nothing")
    with pytest.raises(MapError, match="colour"):
        load_map("builtin:procedural?colour=red")
    with pytest.raises(MapError, match="bad option"):
        load_map("builtin:procedural?seed=one")
    (tmp_path / "map.toml").write_text("ground_elevation = 3.0\n")
    _write_wildnav(tmp_path)
    with pytest.raises(MapError, match="map.toml: unknown key"):
        load_map(tmp_path / "map.csv")
    (tmp_path / "nested").mkdir()
    with pytest.raises(MapError, match="nested: folder has no map.csv"):
        load_map(tmp_path / "nested")


def test_load_map_folder_and_map_toml(tmp_path: Path) -> None:
    _write_wildnav(tmp_path)
    (tmp_path / "map.toml").write_text("# facts\nground_elevation_amsl_m = 41.0\n")
    gmap = _load_warned(tmp_path)  # the folder holding map.csv
    assert gmap.ground_elevation_amsl_m == 41.0 and gmap.ground_elevation_source == "map.toml"
    assert gmap.ltp.h0_m == 41.0
    gmap = _load_warned(tmp_path / "map.csv", ground_elevation_amsl_m=7.0)
    assert gmap.ground_elevation_amsl_m == 7.0 and gmap.ground_elevation_source == "argument"


def test_builtin_spec_options() -> None:
    gmap = load_map("builtin:procedural?seed=3&size_m=200x300&gsd_m=0.5&with_gap=1")
    assert gmap.name == "procedural_3" and len(gmap.gaps) == 1
    n0, n1, e0, e1 = gmap.bounds_ne
    assert (n1 - n0, e1 - e0) == (pytest.approx(200.0, abs=0.01), pytest.approx(300.0, abs=0.01))
    assert gmap.ground_elevation_source == "builtin"
    other = load_map("builtin:procedural?seed=3&size_m=200&gsd_m=0.5", ground_elevation_amsl_m=2.0)
    assert other.ground_elevation_amsl_m == 2.0 and other.ground_elevation_source == "argument"


# --------------------------------------------------------------------------- ground_crop fix
def test_coarse_ground_crop_is_not_shifted() -> None:
    """A crop at 4x the tile gsd (pyramid level 2) lines up with the full-resolution crop."""
    rng = np.random.default_rng(5)
    img = _texture(rng, 800, 800)
    corners = [_latlon(100.0, -100.0), _latlon(100.0, 100.0), _latlon(-100.0, 100.0),
               _latlon(-100.0, -100.0)]
    gmap = map_from_array(img, corners)  # 0.25 m/px
    fine = gmap.ground_crop(-60, 60, -60, 60, 0.25)
    coarse = gmap.ground_crop(-60, 60, -60, 60, 1.0)
    g_fine = cv2.cvtColor(fine.image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    # reference: blur and sample the fine crop at the coarse crop's pixel centres
    ref = cv2.GaussianBlur(g_fine, (0, 0), 1.5)[::4, ::4]
    g_coarse = cv2.cvtColor(coarse.image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    h = min(ref.shape[0], g_coarse.shape[0]) - 4
    (dx, dy), _ = cv2.phaseCorrelate(ref[4:h, 4:h], g_coarse[4:h, 4:h])
    assert math.hypot(dx, dy) < 0.1, (dx, dy)  # coarse pixels; the old offset was 0.375


# ---------------------------------------------------------------------------------- GeoTIFF
@pytest.fixture
def rio():  # noqa: ANN201
    """rasterio, or skip: GeoTIFF maps are the optional extra fbnav[geotiff]."""
    return pytest.importorskip("rasterio", reason="rasterio (fbnav[geotiff]) is not installed")


def _affine(x0: float, y0: float, px: float, rot_deg: float = 0.0):  # noqa: ANN202
    from affine import Affine

    c, s = math.cos(math.radians(rot_deg)), math.sin(math.radians(rot_deg))
    return Affine(px * c, px * s, x0, px * s, -px * c, y0)


def _write_tif(path: Path, bands: np.ndarray, crs: str, transform, **kw) -> None:  # noqa: ANN001
    import rasterio

    with rasterio.open(path, "w", driver="GTiff", width=bands.shape[2], height=bands.shape[1],
                       count=bands.shape[0], dtype=bands.dtype, crs=crs, transform=transform,
                       **kw) as ds:
        ds.write(bands)


def _utm_origin() -> tuple[float, float]:
    from rasterio.warp import transform

    xs, ys = transform("EPSG:4326", "EPSG:32634", [22.46], [60.40])
    return round(xs[0]), round(ys[0])


@pytest.mark.parametrize("crs,rot", [("EPSG:32634", 0.0), ("EPSG:32634", 25.0), ("EPSG:4326", 0.0)])
def test_geotiff_round_trip_against_rasterio(tmp_path: Path, crs: str, rot: float,
                                             rio: object) -> None:
    from rasterio.warp import transform

    rng = np.random.default_rng(6)
    bands = np.moveaxis(_texture(rng, 300, 400), 2, 0).copy()
    t = _affine(*_utm_origin(), 0.5, rot) if crs != "EPSG:4326" else _affine(22.46, 60.40, 1e-5)
    path = tmp_path / "ortho.tif"
    _write_tif(path, bands, crs, t)
    gmap = load_map(path)
    assert gmap.crs == crs and gmap.georef_max_error_px < 0.05
    tile = gmap.tiles[0]
    assert np.array_equal(tile.image[:, :, ::-1], np.moveaxis(bands, 0, 2))  # RGB bands -> BGR
    uv = rng.uniform(-0.5, [399.5, 299.5], (200, 2))
    col, row = uv[:, 0] + 0.5, uv[:, 1] + 0.5  # rasterio's corner-based pixel coordinates
    x, y = t.a * col + t.b * row + t.c, t.d * col + t.e * row + t.f
    lon, lat = transform(crs, "EPSG:4326", list(x), list(y))
    ne = gmap.ne_from_latlon(np.array(lat), np.array(lon))
    assert np.max(np.abs(apply_homography(tile.pixel_from_ne, ne) - uv)) < 0.05
    latlon = gmap.latlon_from_ne(ne)
    assert np.max(np.abs(gmap.ne_from_latlon(latlon[:, 0], latlon[:, 1]) - ne)) < 1e-4


def test_geotiff_single_band_nodata_share(tmp_path: Path, rio: object) -> None:
    grey = _texture(np.random.default_rng(7), 200, 200, grey=True)
    grey[:, :50] = 0  # a quarter is nodata (touches the border, but it is nodata anyway)
    grey[100, 120] = 0  # an interior zero would also be nodata: it is the nodata value
    path = tmp_path / "grey.tif"
    _write_tif(path, grey[None], "EPSG:32634", _affine(*_utm_origin(), 1.0), nodata=0)
    tile = load_map(path).tiles[0]
    assert tile.valid is not None
    assert tile.valid.mean() == pytest.approx(0.75 - 1 / 200**2)
    assert np.array_equal(tile.image[:, :, 0], tile.image[:, :, 2])  # grey -> BGR
    assert np.array_equal(tile.image[:, 60:, 1], grey[:, 60:])


def test_geotiff_palette(tmp_path: Path, rio: object) -> None:
    idx = np.zeros((1, 64, 64), np.uint8)
    idx[0, :, 32:] = 1
    idx[0, 32:, :] = 2
    path = tmp_path / "palette.tif"
    _write_tif(path, idx, "EPSG:32634", _affine(*_utm_origin(), 1.0), photometric="palette")
    with rio.open(path, "r+") as ds:  # type: ignore[attr-defined]
        ds.write_colormap(1, {0: (200, 10, 10, 255), 1: (10, 200, 10, 255), 2: (10, 10, 200, 255)})
    img = load_map(path).tiles[0].image
    assert tuple(img[5, 5]) == (10, 10, 200)  # BGR of RGB (200, 10, 10)
    assert tuple(img[5, 40]) == (10, 200, 10)
    assert tuple(img[40, 5]) == (200, 10, 10)


def test_geotiff_rgba_alpha_and_black_mosaic_border(tmp_path: Path, rio: object) -> None:
    rng = np.random.default_rng(8)
    rgb = np.moveaxis(_texture(rng, 200, 240), 2, 0).copy()
    alpha = np.full((1, 200, 240), 255, np.uint8)
    alpha[0, 150:, 200:] = 0
    path = tmp_path / "rgba.tif"
    _write_tif(path, np.concatenate([rgb, alpha]), "EPSG:32634", _affine(*_utm_origin(), 0.5),
               photometric="rgb", alpha="YES")
    tile = load_map(path).tiles[0]
    assert tile.valid is not None and tile.valid.mean() == pytest.approx(1 - 50 * 40 / (200 * 240))
    # a rotated mosaic: black outside a rotated square, no nodata declared; one black pixel inside
    mosaic = np.zeros((3, 200, 200), np.uint8)
    square = np.zeros((200, 200), np.uint8)
    cv2.fillPoly(square, [cv2.boxPoints(((100, 100), (120, 120), 30)).astype(np.int32)], 1)
    mosaic[:, square > 0] = rng.integers(30, 250, (3, int(square.sum())), dtype=np.uint8)
    mosaic[:, 100, 100] = 0
    path = tmp_path / "mosaic.tif"
    _write_tif(path, mosaic, "EPSG:32634", _affine(*_utm_origin(), 0.5))
    tile = load_map(path).tiles[0]
    assert tile.valid is not None
    assert np.array_equal(tile.valid[square == 0], np.zeros(int((square == 0).sum()), bool))
    assert tile.valid[100, 100]  # not connected to the border: a real black pixel
    assert tile.valid.sum() == square.sum()


def test_geotiff_large_4326_raster_warns_and_records_error(tmp_path: Path, rio: object) -> None:
    bands = np.full((3, 100, 100), 120, np.uint8)
    path = tmp_path / "wide.tif"
    _write_tif(path, bands, "EPSG:4326", _affine(20.0, 61.0, 0.01))  # 1 degree square
    with pytest.warns(GeoreferenceWarning, match="wide.tif"):
        gmap = load_map(path)
    assert gmap.georef_max_error_px > 0.5


def test_tif_without_crs_uses_sidecar_or_fails(tmp_path: Path, rio: object) -> None:
    spec, _ = _write_corner_map(tmp_path, sidecar=True)
    img = cv2.imread(str(spec))
    plain = tmp_path / "plain.tif"
    cv2.imwrite(str(plain), img)
    with pytest.raises(MapError, match="plain.tif.*plain.json"):
        load_map(plain)
    (tmp_path / "plain.json").write_text((tmp_path / "photo.json").read_text())
    gmap = load_map(plain)
    assert gmap.tiles[0].width == 400 and gmap.ground_elevation_source == "sidecar"


def test_geotiff_without_rasterio_says_how_to_install(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "ortho.tif"  # a GeoTIFF or not: without rasterio it cannot be told
    cv2.imwrite(str(path), np.zeros((8, 8, 3), np.uint8))
    monkeypatch.setitem(sys.modules, "rasterio", None)
    monkeypatch.setitem(sys.modules, "rasterio.warp", None)
    with pytest.raises(MapError, match=r"ortho.tif.*pip install fbnav\[geotiff\]"):
        load_map(path)
