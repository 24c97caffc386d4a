"""The procedural map's memory-saving generation (vision/maps/procedural.py) gives the same pixels
as the whole-image computation it replaced: lazily cropped noise, strip-wise sensor look, shared
read-only tiles."""

from __future__ import annotations

import tracemalloc

import cv2
import numpy as np
import pytest

import vision.maps.procedural as pm


def _whole_noise(rng: np.random.Generator, H: int, W: int, cell_px: float) -> np.ndarray:
    """The original whole-field noise (resize the full grid, then slice)."""
    cell = max(cell_px, 1.0)
    gh, gw = int(H / cell) + 4, int(W / cell) + 4
    grid = rng.standard_normal((gh, gw)).astype(np.float32) * np.float32(1.6)
    interp = cv2.INTER_CUBIC if cell >= 16 else cv2.INTER_LINEAR
    big = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=interp)
    return big[int(cell):int(cell) + H, int(cell):int(cell) + W]


@pytest.mark.parametrize("cell", [2.0, 4.0, 36.0, 100.0, 7.5])
def test_noise_crops_are_bit_identical_to_the_whole_field(cell: float) -> None:
    H, W = 701, 523
    whole = _whole_noise(np.random.default_rng(5), H, W, cell)
    lazy = pm._LazyNoise(np.random.default_rng(5), H, W, cell)
    for y0, y1, x0, x1 in ((0, H, 0, W), (0, 1, 0, 1), (H - 3, H, W - 7, W), (123, 456, 77, 300),
                           (350, 351, 0, W)):
        assert np.array_equal(lazy.crop(y0, y1, x0, x1), whole[y0:y1, x0:x1]), (y0, y1, x0, x1)
    assert np.array_equal(lazy.above(1.0), whole > 1.0)


def _whole_sensor_look(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    grain = rng.integers(0, 11, img.shape[:2], dtype=np.uint8)
    five = np.full_like(grain, 5)
    up, down = cv2.subtract(grain, five), cv2.subtract(five, grain)
    out = cv2.subtract(cv2.add(img, cv2.merge([up, up, up])), cv2.merge([down, down, down]))
    return cv2.GaussianBlur(out, (0, 0), 0.6)


def test_strip_wise_sensor_look_equals_the_whole_image_pass(monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    img = np.random.default_rng(1).integers(0, 256, (101, 67, 3), dtype=np.uint8)
    want = _whole_sensor_look(np.random.default_rng(2), img)
    for rows in (7, 50, 512):  # strips shorter than, around and longer than the image
        monkeypatch.setattr(pm, "_STRIP_ROWS", rows)
        assert np.array_equal(pm._sensor_look(np.random.default_rng(2), img), want), rows


def test_tiles_are_writable_copies_of_slices_of_the_image() -> None:
    image = pm.procedural_image(3, 400, 300, 0.5)
    a = pm.procedural_map(3, size_m=(150.0, 200.0), gsd_m=0.5)
    b = pm.procedural_map(3, size_m=(150.0, 200.0), gsd_m=0.5, with_gap=True)
    for (r0, r1, c0, c1), ta, tb in zip(pm._cuts(400, 300, 0.5), a.tiles, b.tiles, strict=True):
        assert ta.image is not None and ta.image.flags.writeable
        assert np.array_equal(ta.image, image[r0:r1, c0:c1])
        assert tb.image is None or not np.shares_memory(tb.image, ta.image)
    assert b.tiles[1].image is None
    a.tiles[0].image[0, 0] ^= 1  # a caller may change its map without changing the next one
    assert np.array_equal(pm.procedural_map(3, size_m=(150.0, 200.0), gsd_m=0.5).tiles[0].image,
                          image[:a.tiles[0].height, :a.tiles[0].width])


def test_generation_peak_stays_a_few_images_large() -> None:
    """numpy allocations (tracemalloc sees them) peak at < 5x the image (measured 4.0x here, 3.3x
    for the default 4800 px map); the original whole-field version needed 6.7x (two float32 noise
    fields of 4/3 image each, masks, whole-image temporaries of the tree shadows and the sensor
    look)."""
    W, H = 2400, 2400
    tracemalloc.start()
    try:
        pm.procedural_image(0, W, H, 0.25)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 5.0 * W * H * 3


def test_a_live_unchanged_map_is_copied_not_generated_again(monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    calls = []
    real = pm.procedural_image
    monkeypatch.setattr(pm, "procedural_image", lambda *a: calls.append(a) or real(*a))
    args = {"size_m": (120.0, 100.0), "gsd_m": 0.5}
    a = pm.procedural_map(11, **args)
    b = pm.procedural_map(11, **args)  # a is alive and unchanged: copied
    assert len(calls) == 1
    assert all(np.array_equal(x.image, y.image) for x, y in zip(a.tiles, b.tiles, strict=True))
    b.tiles[2].image[5, 5] ^= 255  # b is now the newest map, and changed: generate again
    c = pm.procedural_map(11, **args)
    assert len(calls) == 2 and np.array_equal(c.tiles[2].image, a.tiles[2].image)
    del a, b, c  # no map alive: nothing was kept, so generate again
    pm.procedural_map(11, **args)
    assert len(calls) == 3
