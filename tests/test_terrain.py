"""Tests of vision.terrain: height models, ray–terrain intersection, terrain specs and the DEM loader."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from fusion.errors import InputError, MapError
from vision.camera import intersect_ground
from vision.maps import load_map
from vision.terrain import (
    FlatTerrain,
    GridTerrain,
    HillTerrain,
    SlopeTerrain,
    Terrain,
    TerrainCoverageWarning,
    load_dem,
    load_terrain,
)

REF = 25.0


def _rays(n: int, seed: int, min_down: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2]) + min_down
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _grid_of(t: Terrain, half: float = 600.0, cell: float = 2.0) -> GridTerrain:
    nn = np.arange(half, -half - 1e-9, -cell)
    ee = np.arange(-half, half + 1e-9, cell)
    e, n = np.meshgrid(ee, nn)
    return GridTerrain(t.height_amsl_m(n, e), half, -half, cell, t.reference_amsl_m)


def _on_surface(t: Terrain, hit) -> np.ndarray:
    p = hit.points_ned[hit.valid]
    return np.abs(-p[:, 2] - t.height_above_reference_m(p[:, 0], p[:, 1]))


# ------------------------------------------------------------------------------------------------
# models
# ------------------------------------------------------------------------------------------------


def test_flat_terrain_matches_intersect_ground() -> None:
    rays = _rays(5000, 1, min_down=0.0)
    flat = FlatTerrain(REF)
    hit = flat.intersect_rays([30.0, -40.0, -100.0], rays, max_range_m=600.0)
    ref = intersect_ground(rays, (30.0, -40.0), 100.0, max_slant_range_m=600.0,
                           min_depression_deg=1e-9)
    np.testing.assert_array_equal(hit.valid, ref.valid)
    np.testing.assert_allclose(hit.north_m[hit.valid], ref.north_m[ref.valid], atol=1e-9)
    np.testing.assert_allclose(hit.east_m[hit.valid], ref.east_m[ref.valid], atol=1e-9)
    np.testing.assert_allclose(hit.points_ned[hit.valid][:, 2], 0.0, atol=1e-9)
    assert np.all(np.isnan(hit.range_m[~hit.valid])) and (~hit.valid).any()
    assert flat.is_flat and flat.height_amsl_m(1.0, 2.0) == REF


def test_slope_heights_and_gradient() -> None:
    s = SlopeTerrain(REF, 0.15, 30.0, north_m=10.0, east_m=-5.0)
    az = math.radians(30.0)
    assert s.height_amsl_m(10.0, -5.0) == pytest.approx(REF)
    up = s.height_amsl_m(10.0 + 100 * math.cos(az), -5.0 + 100 * math.sin(az))
    assert up == pytest.approx(REF + 15.0)
    across = s.height_amsl_m(10.0 - 100 * math.sin(az), -5.0 + 100 * math.cos(az))
    assert across == pytest.approx(REF)
    gn, ge = s.gradient(np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(np.hypot(gn, ge), 0.15)


def test_generic_intersection_agrees_with_closed_form_slope() -> None:
    s = SlopeTerrain(REF, 0.2, 120.0)
    rays = _rays(20000, 2)
    o = np.array([20.0, 10.0, -80.0])
    exact = s.intersect_rays(o, rays, max_range_m=3000.0)
    generic = Terrain.intersect_rays(s, o, rays, max_range_m=3000.0)
    np.testing.assert_array_equal(exact.valid, generic.valid)
    assert exact.valid.mean() > 0.8
    # altitude tolerance 1e-4 m over a rate >= ~0.03 per metre: range within a few mm
    np.testing.assert_allclose(generic.range_m[exact.valid], exact.range_m[exact.valid], atol=5e-3)


def test_hill_intersection_is_first_crossing_on_surface() -> None:
    hill = HillTerrain(REF, 60.0, 80.0, north_m=200.0)
    # rays from the north of the hill looking south at shallow angles: many graze the hill
    rng = np.random.default_rng(3)
    az = rng.uniform(-0.3, 0.3, 3000) + math.pi
    dep = rng.uniform(math.radians(-5), math.radians(25), 3000)
    rays = np.stack([np.cos(dep) * np.cos(az), np.cos(dep) * np.sin(az), np.sin(dep)], axis=1)
    o = np.array([500.0, 0.0, -40.0])
    hit = hill.intersect_rays(o, rays, max_range_m=2000.0)
    assert hit.valid.mean() > 0.7
    assert float(_on_surface(hill, hit).max()) < 1e-3
    # rays reported as misses really stay above the ground over the whole range (dense check)
    miss = np.linspace(0.0, 2000.0, 4000)[None, :, None] * rays[~hit.valid][:, None, :] + o
    alt_miss = -miss[..., 2] - hill.height_above_reference_m(miss[..., 0], miss[..., 1])
    assert (~hit.valid).any() and float(alt_miss.min()) > 0.0
    up = hit.valid & (rays[:, 2] < 0)
    assert up.any(), "rays above the horizon that meet the hill are valid"
    # first crossing: every ray point before the hit is above the ground (dense check)
    ts = np.linspace(0.0, 1.0, 400)[None, :] * hit.range_m[hit.valid][:, None]
    p = o + ts[..., None] * rays[hit.valid][:, None, :]
    alt = -p[..., 2] - hill.height_above_reference_m(p[..., 0], p[..., 1])
    assert float(alt[:, :-1].min()) > -1e-3


def test_grid_bilinear_gradient_and_nan() -> None:
    s = SlopeTerrain(REF, 0.1, 45.0)
    g = _grid_of(s, 100.0, 5.0)
    pts = np.random.default_rng(4).uniform(-99, 99, (500, 2))
    np.testing.assert_allclose(g.height_amsl_m(pts[:, 0], pts[:, 1]),
                               s.height_amsl_m(pts[:, 0], pts[:, 1]), atol=1e-9)
    gn, ge = g.gradient(pts[:, 0], pts[:, 1])
    np.testing.assert_allclose(gn, 0.1 * math.cos(math.pi / 4), atol=1e-9)
    np.testing.assert_allclose(ge, 0.1 * math.sin(math.pi / 4), atol=1e-9)
    assert g.max_grade >= 0.1 - 1e-12
    assert np.isnan(g.height_amsl_m(150.0, 0.0)) and np.isnan(g.gradient(0.0, -150.0)[0])
    hills = np.array(g.heights_amsl_m)
    hills[20, 20] = np.nan  # a nodata node: the four cells around it are unknown
    holed = GridTerrain(hills, 100.0, -100.0, 5.0, REF)
    assert np.isnan(holed.height_amsl_m(100.0 - 20 * 5.0 - 2.0, -100.0 + 20 * 5.0 + 2.0))
    assert np.isfinite(holed.height_amsl_m(0.0, 80.0))


def test_grid_intersection_close_to_analytic_hill() -> None:
    hill = HillTerrain(REF, 40.0, 120.0, 50.0, 50.0)
    grid = _grid_of(hill)
    rays = _rays(20000, 5)
    o = np.array([10.0, -20.0, -100.0])
    a = hill.intersect_rays(o, rays, max_range_m=1500.0)
    b = grid.intersect_rays(o, rays, max_range_m=1500.0)
    both = a.valid & b.valid
    assert both.mean() > 0.8 and float(_on_surface(grid, b).max()) < 1e-3
    # 2 m cells: bilinear height error < 0.02 m; at a 5 deg incidence that is < 0.3 m of range
    err = np.linalg.norm(a.points_ned[both] - b.points_ned[both], axis=1)
    assert float(np.percentile(err, 99)) < 0.3


def test_t_init_refinement_matches_full_search() -> None:
    hill = HillTerrain(REF, 40.0, 120.0, 50.0, 50.0)
    rays = _rays(20000, 6)
    o = np.array([0.0, 0.0, -100.0])
    full = hill.intersect_rays(o, rays, max_range_m=1500.0)
    guess = full.range_m * (1.0 + 0.1 * np.random.default_rng(7).normal(size=len(rays)))
    guess = np.where(np.isfinite(guess), guess, 100.0)
    fast = hill.intersect_rays(o, rays, max_range_m=1500.0, t_init=guess)
    np.testing.assert_array_equal(fast.valid, full.valid)
    np.testing.assert_allclose(fast.range_m[full.valid], full.range_m[full.valid], atol=0.02)


def test_misses_are_nan_with_mask() -> None:
    hill = HillTerrain(REF, 30.0, 100.0)
    up = np.array([[1.0, 0.0, -0.2], [0.0, 1.0, 0.01]])  # away from the ground / beyond range
    hit = hill.intersect_rays([0.0, 400.0, -50.0], up, max_range_m=800.0)
    assert not hit.valid.any() and np.all(np.isnan(hit.points_ned))
    below = hill.intersect_rays([0.0, 0.0, -10.0], [[0.0, 0.0, 1.0]])  # inside the hill
    assert not below.valid[0] and np.isnan(below.range_m[0])
    grid = _grid_of(hill, 100.0, 5.0)
    off = grid.intersect_rays([0.0, 0.0, -100.0], [[1.0, 0.0, 0.05]])  # leaves the grid first
    assert not off.valid[0]
    with pytest.raises(InputError):
        hill.intersect_rays([0.0, 0.0, -100.0], [[0.0, 0.0, 0.0]])
    with pytest.raises(InputError):
        hill.intersect_rays([np.nan, 0.0, -100.0], [[0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------------
# specs and DEM files
# ------------------------------------------------------------------------------------------------


def test_terrain_specs() -> None:
    geo = load_map("builtin:procedural?size_m=200&gsd_m=1")
    assert isinstance(load_terrain(None, geo), FlatTerrain)
    s = load_terrain("builtin:slope?grade=0.12&azimuth_deg=200", geo)
    assert isinstance(s, SlopeTerrain) and s.grade == 0.12 and s.reference_amsl_m == 25.0
    h = load_terrain("builtin:hill?height_m=20&sigma_m=90&north_m=5", geo)
    assert isinstance(h, HillTerrain) and h.height_amsl_m(5.0, 0.0) == pytest.approx(45.0)
    for bad in ("builtin:mountain", "builtin:slope?grade=x", "builtin:slope?tilt=3",
                "builtin:slope?grade=5", "builtin:hill?sigma_m=0"):
        with pytest.raises(InputError, match="builtin:"):
            load_terrain(bad, geo)


rasterio = pytest.importorskip("rasterio", reason="rasterio (fbnav[geotiff]) is not installed")


def _utm(lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import rasterio.warp

    x, y = rasterio.warp.transform("EPSG:4326", "EPSG:32634", list(np.atleast_1d(lon)),
                                   list(np.atleast_1d(lat)))
    return np.asarray(x), np.asarray(y)


def _write_dem(path, geo, half_m: float, res: float, fn, nodata_box=None) -> None:
    from affine import Affine

    x0, y0 = _utm(np.array([geo.ltp.lon0_deg]), np.array([geo.ltp.lat0_deg]))
    n = int(2 * half_m / res)
    rows, cols = np.mgrid[0:n, 0:n].astype(float)
    x = x0[0] - half_m + (cols + 0.5) * res
    y = y0[0] + half_m - (rows + 0.5) * res
    z = fn(x - x0[0], y - y0[0]).astype(np.float32)
    if nodata_box is not None:
        z[nodata_box] = -9999.0
    with rasterio.open(path, "w", driver="GTiff", width=n, height=n, count=1, dtype="float32",
                       crs="EPSG:32634", nodata=-9999.0,
                       transform=Affine(res, 0, x0[0] - half_m, 0, -res, y0[0] + half_m)) as ds:
        ds.write(z, 1)


def test_load_dem_in_utm(tmp_path) -> None:
    geo = load_map("builtin:procedural?size_m=400&gsd_m=1")
    path = tmp_path / "dem.tif"
    _write_dem(path, geo, 300.0, 2.0, lambda dx, dy: 40.0 + 0.1 * dy + 0.05 * dx)
    dem = load_dem(path, geo)
    assert dem.valid_fraction == 1.0 and dem.cell_m == pytest.approx(2.0, rel=0.01)
    pts = np.random.default_rng(8).uniform(-190, 190, (300, 2))
    ll = geo.latlon_from_ne(pts)
    x0, y0 = _utm(np.array([geo.ltp.lon0_deg]), np.array([geo.ltp.lat0_deg]))
    x, y = _utm(ll[:, 1], ll[:, 0])
    expected = 40.0 + 0.1 * (y - y0[0]) + 0.05 * (x - x0[0])
    np.testing.assert_allclose(dem.height_amsl_m(pts[:, 0], pts[:, 1]), expected, atol=1e-3)
    assert dem.reference_amsl_m == 25.0
    assert isinstance(load_terrain(str(path), geo), GridTerrain)


def test_load_dem_holes_coverage_and_errors(tmp_path, monkeypatch) -> None:
    geo = load_map("builtin:procedural?size_m=400&gsd_m=1")
    holed = tmp_path / "holed.tif"
    _write_dem(holed, geo, 300.0, 4.0, lambda dx, dy: 30.0 + 0 * dx,
               nodata_box=(slice(70, 80), slice(70, 80)))
    with pytest.warns(TerrainCoverageWarning, match="without heights"):
        dem = load_dem(holed, geo)
    assert 0.0 < 1.0 - dem.valid_fraction < 0.05
    assert np.isnan(dem.height_amsl_m(0.0, 0.0))  # the hole is around the map centre
    small = tmp_path / "small.tif"
    _write_dem(small, geo, 100.0, 4.0, lambda dx, dy: 30.0 + 0 * dx)
    with pytest.warns(TerrainCoverageWarning):
        part = load_dem(small, geo)
    assert np.isnan(part.height_amsl_m(190.0, 190.0)) and part.height_amsl_m(0, 0) == 30.0
    far = load_map("builtin:procedural?size_m=400&gsd_m=1")
    far.ltp = type(far.ltp)(61.5, 22.0, 25.0)  # a map 90 km away from the DEM
    with pytest.raises(MapError, match="does not cover"):
        load_dem(small, far)
    junk = tmp_path / "junk.tif"
    junk.write_bytes(b"not a tiff")
    with pytest.raises(MapError, match="junk.tif"):
        load_dem(junk, geo)
    with pytest.raises(MapError, match="not found"):
        load_dem(tmp_path / "missing.tif", geo)
    monkeypatch.setitem(sys.modules, "rasterio", None)
    with pytest.raises(MapError, match="needs rasterio"):
        load_dem(small, geo)


def test_ray_grid_intersection_equals_direct_call() -> None:
    from fusion.rotations import nav_R_body_from_euler
    from vision.camera import CameraModel
    from vision.terrain import intersect_ray_grid

    cam = CameraModel.from_hfov(160, 120, 60.0, tilt_down_deg=30.0)
    uu, vv = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    rays = cam.nav_rays_from_pixel(np.stack([uu, vv], -1), nav_R_body_from_euler(0.1, 0.0, 0.3))
    for terrain in (HillTerrain(REF, 50.0, 90.0, north_m=150.0, east_m=60.0),
                    _grid_of(HillTerrain(REF, 50.0, 90.0, north_m=150.0, east_m=60.0))):
        origin = [0.0, 0.0, -60.0]
        direct = terrain.intersect_rays(origin, rays, 600.0)
        fast = intersect_ray_grid(terrain, origin, rays, 600.0, stride=8)
        np.testing.assert_array_equal(fast.valid, direct.valid)
        assert direct.valid.mean() > 0.5 and (~direct.valid).any()  # sky in view
        np.testing.assert_allclose(fast.range_m[direct.valid], direct.range_m[direct.valid],
                                   atol=0.01)


@pytest.mark.parametrize("spec", ["builtin:slope?grade=0.15&azimuth_deg=30",
                                  "builtin:hill?height_m=30&sigma_m=150"])
def test_flatten_lattice_matches_exact_warp(spec: str) -> None:
    """The stride-8 flattened view (exact warp on a lattice, bilinear between) equals the exact
    per-pixel warp (stride 1) to a small fraction of a grey level; names stay in vision.render."""
    import cv2

    from fusion.rotations import nav_R_body_from_euler
    from vision.camera import CameraModel
    from vision.render import FlattenedView, flatten_terrain_view

    geo = load_map("builtin:procedural")
    terrain = load_terrain(spec, geo)
    cam = CameraModel.default()
    rng = np.random.default_rng(4)
    img = cv2.GaussianBlur(rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8),
                           (5, 5), 1.5)
    R = nav_R_body_from_euler(0.05, -0.02, 1.0)
    args = (img, cam, R, (-80.0, 40.0), 110.0, terrain)
    exact = flatten_terrain_view(*args, stride_px=1)
    fast = flatten_terrain_view(*args)
    assert isinstance(fast, FlattenedView) and fast.height_agl_m == exact.height_agl_m
    both = exact.valid & fast.valid
    assert both.sum() > 0.8 * exact.valid.sum() > 0
    assert np.count_nonzero(exact.valid ^ fast.valid) < 0.002 * exact.valid.size
    diff = np.abs(exact.image.astype(int) - fast.image.astype(int))[both]
    assert diff.mean() < 0.1 and np.percentile(diff, 99.9) <= 3
    grey = flatten_terrain_view(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), *args[1:])
    np.testing.assert_array_equal(grey.valid, fast.valid)
    want = cv2.cvtColor(fast.image, cv2.COLOR_BGR2GRAY).astype(int)
    assert grey.image.ndim == 2 and np.abs(grey.image.astype(int) - want)[both].mean() < 1.0
    with pytest.raises(InputError, match="stride_px"):
        flatten_terrain_view(*args, stride_px=0)
