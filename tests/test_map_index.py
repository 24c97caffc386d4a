"""The cached map feature index (``fbnav map index``, :mod:`vision.maps.index`).

Small procedural maps (200-240 m at 0.5 m/px: a few 128 m grid cells) keep extraction to ~1 s.
Every index is written to ``tmp_path`` (never the user's cache).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from fusion.localizer import LocalizerPrior
from fusion.rotations import nav_R_body_from_euler
from fusion.types import CameraFrame, VisionFix
from logs.cli import main
from vision.camera import CameraModel
from vision.localize.robust import RobustLocalizer
from vision.maps.index import (
    ExtractionParams,
    IndexCacheWarning,
    IndexCorruptError,
    default_cache_dir,
    index_path,
    load_index,
    map_key,
    open_index,
)
from vision.maps.procedural import procedural_map
from vision.simcam import CameraSource, SimulatedCamera

PARAMS = ExtractionParams("orb", 1, 1.2, 6, 400)


@pytest.fixture(scope="module")
def small_map():  # noqa: ANN201
    return procedural_map(seed=5, size_m=(200.0, 240.0), gsd_m=0.5)


def _cells_equal(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    return all(np.array_equal(a[k].ne_m, b[k].ne_m) and np.array_equal(a[k].scale, b[k].scale)
               and np.array_equal(a[k].descriptors, b[k].descriptors) for k in a)


def test_index_round_trips_the_extracted_cells(small_map, tmp_path: Path) -> None:
    index = open_index(small_map, PARAMS, tmp_path, levels=[0], build=True)
    assert index is not None and index.path is not None and index.path.is_file()
    assert index.path.parent == tmp_path and not list(tmp_path.glob("*.tmp"))  # atomic write
    fresh = PARAMS.grid(small_map, 0)
    fresh.precompute()
    back = load_index(index.path, map_key(small_map, PARAMS))
    assert _cells_equal(back.levels[0], fresh.computed_cells())
    assert sum(len(c) for c in back.levels[0].values()) > 100
    # a grid with the same parameters adopts every cell; one with other parameters adopts none
    assert back.fill(PARAMS.grid(small_map, 0)) == len(fresh.computed_cells())
    other = ExtractionParams("orb", 1, 1.2, 9, 400).grid(small_map, 0)
    assert back.fill(other) == 0 and other.cells_computed == 0
    assert back.fill(PARAMS.grid(small_map, 1)) == 0  # level 1 was not indexed


def test_key_follows_map_content_and_parameters(small_map) -> None:
    k = map_key(small_map, PARAMS)
    assert k == map_key(procedural_map(seed=5, size_m=(200.0, 240.0), gsd_m=0.5), PARAMS)
    assert k != map_key(procedural_map(seed=6, size_m=(200.0, 240.0), gsd_m=0.5), PARAMS)
    assert k != map_key(small_map, ExtractionParams("orb", 1, 1.2, 6, 401))
    changed = procedural_map(seed=5, size_m=(200.0, 240.0), gsd_m=0.5)
    tile = next(t for t in changed.tiles if t.image is not None)
    tile.image[10, 10, 0] ^= 1  # one pixel of imagery
    assert map_key(changed, PARAMS) != k


@pytest.mark.parametrize("damage", ["truncate", "garbage", "wrong_key"])
def test_corrupt_index_is_detected_and_rebuilt_with_a_warning(small_map, tmp_path: Path,
                                                              damage: str) -> None:
    index = open_index(small_map, PARAMS, tmp_path, levels=[0], build=True)
    assert index is not None and index.path is not None
    path = index.path
    good = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(good[: len(good) // 2])
    elif damage == "garbage":
        path.write_bytes(b"not an index" * 100)
    else:
        other = open_index(procedural_map(seed=6, size_m=(200.0, 240.0), gsd_m=0.5), PARAMS,
                           tmp_path, levels=[0], build=True)
        assert other is not None and other.path is not None
        path.write_bytes(other.path.read_bytes())
    with pytest.raises(IndexCorruptError, match=path.name):
        load_index(path, map_key(small_map, PARAMS))
    with pytest.warns(IndexCacheWarning, match="rebuilding"):
        rebuilt = open_index(small_map, PARAMS, tmp_path, levels=[0])
    assert rebuilt is not None and _cells_equal(rebuilt.levels[0], index.levels[0])
    assert _cells_equal(load_index(path, map_key(small_map, PARAMS)).levels[0], index.levels[0])


def test_missing_index_is_not_built_unless_asked(small_map, tmp_path: Path) -> None:
    assert open_index(small_map, PARAMS, tmp_path, levels=[0]) is None
    assert not list(tmp_path.iterdir())


def test_unwritable_cache_warns_and_keeps_the_index_in_memory(small_map, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder should be")
    with pytest.warns(IndexCacheWarning, match="cannot write"):
        index = open_index(small_map, PARAMS, blocker / "cache", levels=[0], build=True)
    assert index is not None and 0 in index.levels


def test_default_cache_dir_follows_xdg(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "fbnav" / "feature-index"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert default_cache_dir() == Path.home() / ".cache" / "fbnav" / "feature-index"


def _frame(geo_map, camera: CameraModel):  # noqa: ANN202
    rng = np.random.default_rng(3)
    sim = SimulatedCamera(camera, CameraSource.build(geo_map, "perturbed", seed=2), supersample=1)
    R = nav_R_body_from_euler(0.0, 0.0, 0.3)
    image, _ = sim.render(R, (-70.0, 0.0), 60.0, rng)
    prior = LocalizerPrior(0.0, -68.0, 1.5, np.eye(2) * 16.0, 0.0, 0.0, 0.3 + 0.02, 60.0)
    return CameraFrame(0.0, image), prior


def test_localiser_uses_the_index_and_gives_the_same_fix(tmp_path: Path) -> None:
    geo_map = procedural_map(seed=5, size_m=(300.0, 300.0), gsd_m=0.5)
    camera = CameraModel.default()
    plain = RobustLocalizer(geo_map, camera, feature_index="off")
    frame, prior = _frame(geo_map, camera)
    level = plain.levels_for(60.0)[0]
    # "require" builds the level on first use and saves it; "auto" then finds it
    built = RobustLocalizer(geo_map, camera, feature_index="require",
                            feature_cache_dir=str(tmp_path))
    a = built.locate(frame, prior)
    assert built.index is not None and level in built.index.levels
    assert list(tmp_path.glob("*.npz"))
    auto = RobustLocalizer(geo_map, camera, feature_index="auto", feature_cache_dir=str(tmp_path))
    assert auto.index is not None and level in auto.index.levels
    assert auto._grid(level).cells_computed == len(auto.index.levels[level])  # loaded, not lazy
    b, c = auto.locate(frame, prior), plain.locate(frame, prior)
    assert isinstance(a, VisionFix) and isinstance(b, VisionFix) and isinstance(c, VisionFix)
    for f in (a, b):
        assert (f.north_m, f.east_m, f.yaw_rad) == (c.north_m, c.east_m, c.yaw_rad)
        assert np.array_equal(f.covariance, c.covariance)
    assert math.hypot(c.north_m + 70.0, c.east_m) < 3.0
    off = RobustLocalizer(geo_map, camera, feature_index="off", feature_cache_dir=str(tmp_path))
    assert off.index is None


def test_cli_map_index_builds_then_reuses(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    spec = "builtin:procedural?seed=5&size_m=200x240&gsd_m=0.5"
    cache = tmp_path / "cache"
    assert main(["map", "index", spec, "--cache", str(cache), "--levels", "0", "--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert [lv["level"] for lv in first["levels"]] == [0] and first["levels"][0]["keypoints"] > 0
    path = Path(first["path"])
    assert path.is_file() and path.parent == cache
    mtime = os.stat(path).st_mtime_ns
    assert main(["map", "index", spec, "--cache", str(cache), "--levels", "0", "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["key"] == first["key"] and os.stat(path).st_mtime_ns == mtime  # not rewritten
    assert main(["map", "index", spec, "--cache", str(cache), "--levels", "0"]) == 0
    assert "level 0" in capsys.readouterr().out


def test_cli_map_index_rejects_bad_levels(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    spec = "builtin:procedural?seed=5&size_m=200x240&gsd_m=0.5"
    assert main(["map", "index", spec, "--cache", str(tmp_path), "--levels", "-1"]) == 2
    assert "--levels" in capsys.readouterr().err


def test_index_path_is_named_after_the_map(small_map, tmp_path: Path) -> None:
    p = index_path(small_map, "ab" * 20, tmp_path)
    assert p.parent == tmp_path and p.suffix == ".npz" and "abab" in p.name
