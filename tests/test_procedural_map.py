"""The built-in procedural map: determinism, place, tiling and gaps, and texture for matching."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from fusion.errors import MapError
from vision.maps import Coverage, GeoMap, load_map, procedural_image, procedural_map
from vision.maps.base import apply_homography
from vision.maps.procedural import (
    GROUND_ELEVATION_AMSL_M,
    ORIGIN_LAT_DEG,
    ORIGIN_LON_DEG,
    TILE_OVERLAP_M,
)


@pytest.fixture(scope="module")
def default_map() -> tuple[GeoMap, float]:
    """The default 1200 m map (seed 0) and the CPU seconds its generation took.

    CPU time rather than wall time, so a busy test machine does not fail the speed check.
    """
    t0 = time.process_time()
    gmap = procedural_map()
    return gmap, time.process_time() - t0


def test_same_seed_same_array_other_seed_differs() -> None:
    a = procedural_image(7, 640, 480, 0.25)
    b = procedural_image(7, 640, 480, 0.25)
    c = procedural_image(8, 640, 480, 0.25)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert np.mean(np.abs(a.astype(int) - c.astype(int))) > 10.0


def test_default_map_place_size_tiles_and_speed(default_map: tuple[GeoMap, float]) -> None:
    gmap, seconds = default_map
    assert seconds < 6.0  # about 1.5 s CPU here; a loose bound that still catches a 4x slowdown
    assert (gmap.ltp.lat0_deg, gmap.ltp.lon0_deg) == (ORIGIN_LAT_DEG, ORIGIN_LON_DEG)
    assert gmap.ground_elevation_amsl_m == GROUND_ELEVATION_AMSL_M
    assert gmap.ground_elevation_source == "builtin"
    n0, n1, e0, e1 = gmap.bounds_ne
    assert n1 - n0 == pytest.approx(1200.0, abs=1e-3)
    assert e1 - e0 == pytest.approx(1200.0, abs=1e-3)
    assert abs(n0 + n1) < 1e-3 and abs(e0 + e1) < 1e-3  # centred on the documented place
    assert len(gmap.tiles) == 4 and not gmap.gaps
    assert gmap.gsd_m == pytest.approx(0.25, rel=1e-6)
    nw = gmap.tiles[0]
    ne_tile = gmap.tiles[1]
    overlap_m = nw.corners_ne()[1, 1] - ne_tile.corners_ne()[0, 1]
    assert overlap_m == pytest.approx(2 * TILE_OVERLAP_M, abs=0.01)


def test_pixels_follow_the_documented_grid(default_map: tuple[GeoMap, float]) -> None:
    """Full-image pixel (i, j) is at north = ((H-1)/2 - j) gsd, east = (i - (W-1)/2) gsd."""
    gmap, _ = default_map
    H = W = 4800
    rng = np.random.default_rng(0)
    ij = rng.uniform(0, 4799, (300, 2))
    ne = np.stack([((H - 1) / 2 - ij[:, 1]) * 0.25, (ij[:, 0] - (W - 1) / 2) * 0.25], axis=-1)
    latlon = gmap.latlon_from_ne(ne)
    ne_back = gmap.ne_from_latlon(latlon[:, 0], latlon[:, 1])
    assert np.max(np.abs(ne_back - ne)) < 1e-4  # sub-millimetre through lat/lon
    se = gmap.tiles[3]  # its first pixel is full-image pixel (W/2 - ov, H/2 - ov)
    ov = round(TILE_OVERLAP_M / 0.25)
    uv = apply_homography(se.pixel_from_ne, ne) + [W // 2 - ov, H // 2 - ov]
    assert np.max(np.abs(uv - ij)) < 1e-4


def test_crop_across_tile_cuts_equals_source_image(default_map: tuple[GeoMap, float]) -> None:
    """Overlapping tiles agree, and a pixel-aligned ground crop over the 2x2 cut reproduces the
    image pasted together from them: no seam, no gap."""
    gmap, _ = default_map
    ov = round(TILE_OVERLAP_M / 0.25)
    offsets = [(0, 0), (0, 2400 - ov), (2400 - ov, 0), (2400 - ov, 2400 - ov)]  # (row, col)
    image = np.zeros((4800, 4800, 3), np.uint8)
    for k, (tile, (r0, c0)) in enumerate(zip(gmap.tiles, offsets, strict=True)):
        assert tile.image is not None
        image[r0:r0 + tile.height, c0:c0 + tile.width] = tile.image
        for other, (q0, d0) in zip(gmap.tiles[:k], offsets[:k], strict=True):
            assert other.image is not None  # the overlap of two tiles holds the same pixels
            rows = slice(max(r0, q0), min(r0 + tile.height, q0 + other.height))
            cols = slice(max(c0, d0), min(c0 + tile.width, d0 + other.width))
            a = tile.image[rows.start - r0:rows.stop - r0, cols.start - c0:cols.stop - c0]
            b = other.image[rows.start - q0:rows.stop - q0, cols.start - d0:cols.stop - d0]
            assert a.size > 0 and np.array_equal(a, b)
    j0, i0, n = 2300, 2300, 200  # full-image rows/cols around the centre (cuts at 2400)
    north_max, east_min = (2399.5 - j0) * 0.25, (i0 - 2399.5) * 0.25
    crop = gmap.ground_crop(north_max - (n - 1) * 0.25, north_max, east_min,
                            east_min + (n - 1) * 0.25, 0.25)
    assert crop.valid.all()
    diff = np.abs(crop.image.astype(int) - image[j0:j0 + n, i0:i0 + n].astype(int))
    assert diff.max() <= 1


def test_with_gap_marks_north_east_tile(default_map: tuple[GeoMap, float]) -> None:
    gmap_full, _ = default_map
    gmap = procedural_map(with_gap=True)
    assert [t.name for t in gmap.gaps] == ["procedural_0_ne"]
    cov = gmap.coverage_at_ne(np.array([[300.0, 300.0], [300.0, -300.0], [-300.0, 300.0],
                                        [0.0, 1.0], [700.0, 0.0]]))
    assert list(cov) == [Coverage.GAP, Coverage.VALID, Coverage.VALID, Coverage.VALID,
                         Coverage.OFF_MAP]  # (0, 1) is in the overlap: VALID beats GAP
    crop = gmap.ground_crop(100.0, 200.0, 100.0, 200.0, 1.0)
    assert not crop.valid.any()
    assert np.array_equal(gmap_full.tiles[0].image, gmap.tiles[0].image)


def test_texture_is_matchable(default_map: tuple[GeoMap, float]) -> None:
    """ORB finds plenty of keypoints in 640x480 views at the map gsd and at twice it."""
    gmap, _ = default_map
    orb = cv2.ORB_create(nfeatures=2000)
    rng = np.random.default_rng(1)
    counts = []
    for gsd in (0.25, 0.5):
        for _ in range(4):
            n0, e0 = rng.uniform(-550, 550 - 480 * gsd), rng.uniform(-550, 550 - 640 * gsd)
            crop = gmap.ground_crop(n0, n0 + 479 * gsd, e0, e0 + 639 * gsd, gsd)
            grey = cv2.cvtColor(crop.image, cv2.COLOR_BGR2GRAY)
            counts.append(len(orb.detect(grey, None)))
    assert min(counts) > 300, counts


def test_map_contains_fields_forest_water_roads_and_roofs() -> None:
    """Colour classes of the content are all present in a 500 m map (three seeds).

    Roofs are left out: a 500 m map holds a single farmstead, too few pixels to count on.
    """
    refs = {  # BGR as drawn, before grain and blur
        "asphalt": (78, 80, 82), "gravel": (140, 160, 172), "water": (70, 75, 45),
        "tree_shadow": (25, 40, 30),
    }
    for seed in (0, 1, 2):
        img = procedural_image(seed, 1000, 1000, 0.5).astype(np.int16)
        for name, bgr in refs.items():
            share = np.mean(np.all(np.abs(img - np.array(bgr, np.int16)) <= 12, axis=-1))
            assert share > 1e-3, (seed, name, share)
        b, g, r = img[..., 0], img[..., 1], img[..., 2]
        assert np.mean((g > r) & (g > b)) > 0.3, seed  # vegetation dominates
        assert np.mean(r > g) > 0.1, seed  # bare soil and stubble fields are there too


def test_bad_arguments() -> None:
    with pytest.raises(MapError, match="gsd"):
        procedural_image(0, 100, 100, 0.0)
    with pytest.raises(MapError, match="size"):
        procedural_image(0, 4, 100, 0.25)
    with pytest.raises(MapError, match="size"):
        procedural_map(size_m=(-1.0, 100.0))
    assert load_map("builtin:procedural?seed=5&size_m=100&gsd_m=1").name == "procedural_5"
