"""Behaviour of ``fbnav bench replay`` (logs/bench_replay.py) on a tiny scenario: caching, the
child-process replay, the report's structure. Never timing assertions (speed is measured by the
command itself, not by tests)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fusion.config import FbnavConfig, override
from fusion.errors import InputError
from logs import mcap_io as ch
from logs.bench_replay import (
    bench_replay,
    cached_feature_index,
    cached_map_file,
    cached_scenario,
    long_spec,
    scenario_spec,
)
from logs.map_file import map_differences, read_map_files, write_map_files
from logs.replay import STAGES, ReplayInputs, replay
from vision.maps import load_map, map_from_array

TINY = """
name = "tiny"
map = "builtin:procedural?size_m=700x700&gsd_m=0.5"
pattern = "orbit"
duration_s = 2.0
agl_m = 80.0
frame_rate_hz = 1.0
seed = 3
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("bench") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("bench_cache")


def test_scenarios_are_simulated_once_and_cached(tiny: Path, cache: Path) -> None:
    spec = scenario_spec(tiny)
    folder = cached_scenario(spec, cache)
    stamp = (folder / "telemetry.tlog").stat().st_mtime_ns
    assert cached_scenario(spec, cache) == folder  # reused, not simulated again
    assert (folder / "telemetry.tlog").stat().st_mtime_ns == stamp
    assert (folder / "video.mp4").is_file() and not list(cache.glob("*.partial-*"))
    longer = long_spec(spec, 3.0)
    assert longer.duration_s == 3.0 and longer.name != spec.name
    with pytest.raises(InputError, match="pattern scenario"):
        long_spec(scenario_spec("alfa_turku_same"), 3600.0)
    with pytest.raises(InputError, match="unknown scenario"):
        scenario_spec("no_such_scenario")


def test_bench_report_has_speed_stages_and_a_memory_run(tiny: Path, cache: Path) -> None:
    report = bench_replay(tiny, memory_duration_s=3.0, cache_dir=cache)
    assert report["scenario"] == "tiny" and report["frames"] == 3  # 1 Hz over 2 s
    assert report["duration_s"] == pytest.approx(2.0, abs=0.3)
    assert set(report["stage_s"]) == set(STAGES)
    assert all(v >= 0.0 for v in report["stage_s"].values())
    assert sum(report["stage_s"].values()) == pytest.approx(report["cpu_s"], rel=1e-6)
    assert report["stage_s"]["localiser"] > 0.0 and report["stage_s"]["video_decode"] > 0.0
    assert 0.0 < report["map_load_cpu_s"] < report["stage_s"]["setup"]  # part of the setup
    assert report["map_file"] is not None and Path(report["map_file"]).is_file()
    assert report["map_load"].startswith("cached files")
    assert report["feature_index"] is not None and list(Path(report["feature_index"]).glob("*.npz"))
    assert report["speed_x_realtime"] == pytest.approx(report["duration_s"] / report["wall_s"])
    assert math.isfinite(report["cpu_speed_x_realtime"]) and report["cores"] == 1
    assert report["peak_rss_mb"] > 50.0  # numpy, OpenCV and the localiser are loaded in the child
    mem = report["memory"]
    assert mem["duration_s"] == pytest.approx(3.0, abs=0.3) and mem["frames"] == 4
    assert mem["one_hour"] is False and mem["rss_target_met"] is None  # too short to judge
    assert mem["peak_rss_mb"] > 50.0


def test_a_stored_map_reads_back_bit_identical(tmp_path: Path) -> None:
    # GIVEN a procedural map with a gap tile, and a one-tile map with a validity mask
    gapped = load_map("builtin:procedural?size_m=300x300&gsd_m=0.5&with_gap=1&seed=4")
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
    valid = rng.random((40, 60)) > 0.2
    masked = map_from_array(image, [[60.01, 22.0], [60.01, 22.002], [60.0, 22.002],
                                    [60.0, 22.0]], "masked", 12.5, valid=valid)
    for k, geo_map in enumerate((gapped, masked)):
        # WHEN it is written as files and read back
        back = read_map_files(write_map_files(geo_map, tmp_path / f"m{k}"))
        # THEN nothing differs, bit for bit (pixels, masks, corners, homographies, frame)
        assert map_differences(geo_map, back) == []
        assert [t.is_gap for t in back.tiles] == [t.is_gap for t in geo_map.tiles]
    assert gapped.tiles[1].is_gap and masked.tiles[0].valid is not None
    # and a changed pixel or corner is noticed
    other = read_map_files(tmp_path / "m1")
    assert other.tiles[0].image is not None
    other.tiles[0].image[0, 0, 0] ^= 1
    assert map_differences(masked, other) == ["tile masked: image differs"]
    shifted = map_from_array(image, [[60.01, 22.0], [60.01, 22.002], [60.0, 22.002],
                                     [60.0, 22.0000001]], "masked", 12.5, valid=valid)
    assert "tile masked: corners_latlon differs" in map_differences(masked, shifted)


def test_builtin_maps_are_stored_once_in_the_cache(tmp_path: Path) -> None:
    spec = "builtin:procedural?size_m=300x300&gsd_m=0.5"
    path = cached_map_file(spec, tmp_path)
    assert path is not None and map_differences(load_map(spec), read_map_files(path)) == []
    stamp = path.stat().st_mtime_ns
    assert cached_map_file(spec, tmp_path) == path and path.stat().st_mtime_ns == stamp
    assert cached_map_file(str(tmp_path / "map.csv"), tmp_path) is None  # already a file
    with pytest.raises(InputError, match="must be empty"):
        write_map_files(load_map(spec), path.parent)


def test_the_bench_feature_index_leaves_every_message_unchanged(tiny: Path, cache: Path,
                                                                tmp_path: Path) -> None:
    # GIVEN the tiny scenario, its map from the cached files and the bench's feature index
    spec = scenario_spec(tiny)
    folder = cached_scenario(spec, cache)
    map_file = cached_map_file(spec.map, cache)
    index_dir = cached_feature_index(spec, folder, FbnavConfig(), map_file, cache)
    assert index_dir is not None and list(index_dir.glob("*.npz"))
    geo_map = read_map_files(map_file) if map_file else None
    # WHEN it is replayed with the index and without any
    outs = []
    for name, cfg in (("index", override(FbnavConfig(), "vision.feature_cache_dir",
                                         str(index_dir))),
                      ("none", override(FbnavConfig(), "vision.feature_index", "off"))):
        out = tmp_path / f"{name}.mcap"
        result = replay(ReplayInputs.scenario(folder, spec.map), cfg, out, geo_map=geo_map)
        assert result.vision_fixes > 0
        outs.append([(m.topic, m.log_time_ns, m.data) for m in ch.read_messages(out)
                     if m.topic not in ch.NONDETERMINISTIC_TOPICS])
    # THEN every message is the same
    assert outs[0] == outs[1] and len(outs[0]) > 20


def test_cli_runs_the_speed_run_as_before_session_5_on_request(tiny: Path, cache: Path,
                                                               capsys: pytest.CaptureFixture[str]
                                                               ) -> None:
    import json

    from logs.cli import main

    assert main(["bench", "replay", "--scenario", str(tiny), "--cache", str(cache),
                 "--no-memory", "--generate-map", "--no-feature-index", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["map_load"] == "generated" and report["map_file"] is None
    assert report["feature_index"] is None and "memory" not in report
    assert report["frames"] == 3


def _report_peak(conn) -> None:  # type: ignore[no-untyped-def]
    from logs.replay_run import peak_rss_mb

    conn.send(peak_rss_mb())
    conn.close()


@pytest.mark.skipif(not Path("/proc/self/status").exists(),
                    reason="VmHWM is Linux's; elsewhere the peak is ru_maxrss")
def test_a_spawned_child_reports_its_own_peak_not_its_parents() -> None:
    # GIVEN a parent holding 1.5 GB (as the bench's parent after simulating the hour scenario)
    import multiprocessing

    held = np.ones(1536 * 2**20 // 8)
    ctx = multiprocessing.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_report_peak, args=(child_conn,))
    proc.start()
    peak = parent_conn.recv()
    proc.join()
    # THEN the child's peak is its own (its imports: 55 MB in a warm environment, 210 MB in a fresh
    # clone), not the parent's (ru_maxrss reports >= 1.5 GB there: Linux keeps it across the
    # spawn's execve), and the parent's memory was really held
    assert 0.0 < peak < 700.0
    assert float(held[-1]) == 1.0
