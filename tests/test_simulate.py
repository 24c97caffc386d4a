"""The simulator end to end: determinism, the output folder, and the benchmark scenarios' usability."""

from __future__ import annotations

import csv
import dataclasses
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from logs.sim.scenario import ScenarioSpec, benchmark_scenarios, load_scenario
from logs.sim.simulate import TRUTH_COLUMNS, camera_source, plan_simulation, render_frames, write_scenario
from logs.tlog_reader import read_tlog
from tests.conftest import shared_path
from vision.maps import MapGapWarning

SMALL = ScenarioSpec(
    name="small", map="builtin:procedural?size_m=700x700&gsd_m=0.5", pattern="orbit",
    duration_s=6.0, agl_m=80.0, wind_n_mps=2.0, wind_e_mps=-1.0, gps_denied_from_s=3.0,
    frame_rate_hz=2.0, seed=11,
)


@pytest.fixture(scope="module")
def small_plan():  # type: ignore[no-untyped-def]
    return plan_simulation(SMALL)


def test_same_seed_gives_identical_truth_sensors_and_frames(small_plan) -> None:  # type: ignore[no-untyped-def]
    again = plan_simulation(SMALL)
    for name in ("t_s", "north_m", "east_m", "yaw_rad", "tas_mps", "wind_n_mps"):
        np.testing.assert_array_equal(getattr(small_plan.trajectory, name), getattr(again.trajectory, name))
    assert small_plan.sensors.attitude == again.sensors.attitude
    assert small_plan.sensors.gps == again.sensors.gps
    src_a, src_b = camera_source(small_plan), camera_source(again)
    np.testing.assert_array_equal(src_a.raster.image, src_b.raster.image)
    frames_a = [img for _, _, img, _ in render_frames(small_plan, src_a, range(0, 3))]
    frames_b = [img for _, _, img, _ in render_frames(again, src_b, range(0, 3))]
    for a, b in zip(frames_a, frames_b, strict=True):
        np.testing.assert_array_equal(a, b)


def test_another_seed_changes_sensors_and_frames(small_plan) -> None:  # type: ignore[no-untyped-def]
    other = plan_simulation(dataclasses.replace(SMALL, seed=12))
    assert other.sensors.attitude != small_plan.sensors.attitude
    a = next(render_frames(small_plan, indices=range(1)))[2]
    b = next(render_frames(other, indices=range(1)))[2]
    assert np.mean(np.abs(a.astype(int) - b.astype(int))) > 1.0


def test_scenario_folder_contents(small_plan, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = write_scenario(small_plan, tmp_path / "run", progress=False)
    names = {p.name for p in out.iterdir()}
    assert {"telemetry.tlog", "video.mp4", "frames.csv", "camera.toml", "truth.csv",
            "scenario.json"} <= names
    assert not [n for n in names if n.startswith(".")], "temporary files left behind"
    with (out / "truth.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0].keys()) == TRUTH_COLUMNS
    assert len(rows) == small_plan.frame_t_s.size
    with (out / "frames.csv").open() as fh:
        frames = list(csv.DictReader(fh))
    assert [int(r["frame_index"]) for r in frames] == list(range(len(rows)))
    np.testing.assert_allclose([float(r["t_s"]) for r in frames], small_plan.frame_t_s, atol=1e-6)
    record = json.loads((out / "scenario.json").read_text())
    assert record["spec"]["seed"] == 11 and record["frames"] == len(rows)
    assert 0.0 <= record["usable_footprint_rule"]["usable_fraction"] <= 1.0
    log = read_tlog(out / "telemetry.tlog")
    assert len(log.attitude) == len(small_plan.sensors.attitude)
    # GPS is denied from 3 s: no valid 3D fix after that in the written log
    assert all(not g.has_3d_fix for g in log.gps if g.t_s > 3.05)
    assert any(g.has_3d_fix for g in log.gps)


def test_every_benchmark_scenario_parses() -> None:
    scenarios = benchmark_scenarios()
    for level in ("same", "mild", "perturbed", "hard"):
        assert f"alfa_turku_{level}" in scenarios
        assert f"lawnmower_turku_{level}" in scenarios
    for path in scenarios.values():
        spec = load_scenario(path)
        assert spec.seed >= 0


@pytest.mark.shared_data
def test_alfa_over_turku_meets_the_usable_footprint_rule() -> None:
    shared_path("maps", "turku_wildnav", "map.csv")
    shared_path("flights", "alfa_carbonz_2018-07-18_engine_failure.tlog")
    spec = load_scenario(benchmark_scenarios()["alfa_turku_perturbed"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MapGapWarning)
        plan = plan_simulation(spec)
    assert plan.usable_fraction >= 0.9
    assert plan.trajectory.duration_s > 120.0


def test_dem_scenario_renders_over_the_terrain_and_records_clearance(small_plan,  # type: ignore[no-untyped-def]
                                                                     tmp_path: Path) -> None:
    from fusion.errors import InputError
    from logs.sim.simulate import terrain_clearance_m

    sloped = dataclasses.replace(SMALL, dem="builtin:slope?grade=0.1&azimuth_deg=45")
    plan = plan_simulation(sloped)
    assert plan.terrain is not None and small_plan.terrain is None
    # truth is unchanged by the DEM (agl_m is above the map's reference elevation)
    np.testing.assert_array_equal(plan.trajectory.height_agl_m, small_plan.trajectory.height_agl_m)
    clear = terrain_clearance_m(plan.trajectory, plan.terrain)
    assert np.ptp(clear) > 5.0  # the orbit flies over ground of varying height
    src = camera_source(small_plan)
    a = next(render_frames(small_plan, src, range(1)))[2]
    b = next(render_frames(plan, src, range(1)))[2]
    assert np.mean(np.abs(a.astype(int) - b.astype(int))) > 5.0
    out = write_scenario(plan, tmp_path / "run", progress=False, video=False)
    record = json.loads((out / "scenario.json").read_text())
    assert record["spec"]["dem"] == sloped.dem
    assert record["terrain"]["clearance_m"]["min"] == pytest.approx(float(np.min(
        terrain_clearance_m(plan.trajectory.at(plan.frame_t_s), plan.terrain))))
    with (out / "truth.csv").open() as fh:
        assert tuple(next(csv.DictReader(fh)).keys()) == TRUTH_COLUMNS
    # a hill centred under the placed track's start rises to within 10 m of the 80 m track
    n0, e0 = small_plan.trajectory.north_m[0], small_plan.trajectory.east_m[0]
    steep = dataclasses.replace(
        SMALL, dem=f"builtin:hill?height_m=150&sigma_m=200&north_m={n0:.1f}&east_m={e0:.1f}")
    with pytest.raises(InputError, match="above the terrain"):
        plan_simulation(steep)


def test_scenario_dem_key_is_resolved(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text('map = "builtin:procedural"\ndem = "dem.tif"\n')
    spec = load_scenario(tmp_path / "s.toml")
    assert spec.dem == str(tmp_path / "dem.tif")
    (tmp_path / "b.toml").write_text('dem = "builtin:slope?grade=0.1"\n')
    assert load_scenario(tmp_path / "b.toml").dem == "builtin:slope?grade=0.1"
    assert "terrain_slope_procedural" in benchmark_scenarios()
