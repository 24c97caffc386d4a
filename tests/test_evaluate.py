"""Evaluation: known answers on synthetic recordings, then a real replay end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from logs import mcap_io as ch
from logs.evaluate import evaluate, load_truth_csv, plot, truth_at, truth_from_gps
from tests.test_replay import run_command, small_run, small_scenario

LTP = LocalTangentPlane(60.4, 22.46, 30.0)
SIGMA_N, SIGMA_E, RHO = 3.0, 2.0, 0.5
COV = np.array([[SIGMA_N**2, RHO * SIGMA_N * SIGMA_E], [RHO * SIGMA_N * SIGMA_E, SIGMA_E**2]])


def _truth_track(t: np.ndarray) -> np.ndarray:
    """A smooth truth path (north, east) in metres: a 300 m circle flown at 15 m/s."""
    w = 15.0 / 300.0
    return np.column_stack([300.0 * np.sin(w * t), 300.0 * (1.0 - np.cos(w * t))])


def _write_truth(path: Path, t: np.ndarray, footprint: np.ndarray | None = None) -> Path:
    ne = _truth_track(t)
    lat, lon, _ = LTP.geodetic_from_ned(ne[:, 0], ne[:, 1])
    cols = ["t_s", "lat_deg", "lon_deg"] + (["footprint_valid"] if footprint is not None else [])
    lines = [",".join(cols)]
    for i in range(t.size):
        row = [f"{t[i]:.6f}", f"{lat[i]:.10f}", f"{lon[i]:.10f}"]
        if footprint is not None:
            row.append(f"{footprint[i]:.3f}")
        lines.append(",".join(row))
    path.write_text("\n".join(lines) + "\n")
    return path


def _solution(t: float, ne: np.ndarray, cov: np.ndarray, mode: str = "VISION") -> dict:
    lat, lon, _ = LTP.geodetic_from_ned(ne[0], ne[1])
    return {"t_s": t, "lat_deg": float(lat), "lon_deg": float(lon), "north_m": float(ne[0]),
            "east_m": float(ne[1]), "covariance_ne": cov.ravel(),
            "eph_m": math.sqrt(float(np.linalg.eigvalsh(cov).max())), "wind_n_mps": 0.0,
            "wind_e_mps": 0.0, "heading_bias_rad": 0.0, "heading_bias_deg": 0.0, "mode": mode,
            "alt_amsl_m": 130.0, "vel_n_mps": 0.0, "vel_e_mps": 0.0, "last_update_source": None}


def _recording(path: Path, t: np.ndarray, errors: np.ndarray, cov: np.ndarray,
               gps_until_s: float | None = None) -> Path:
    ne = _truth_track(t) + errors
    with ch.fbnav_recorder(path) as rec:
        rec.add_metadata("frame", {"origin_lat_deg": repr(LTP.lat0_deg),
                                   "origin_lon_deg": repr(LTP.lon0_deg), "origin_h_m": "30.0"})
        rec.add_metadata("config", {"replay.gps_denied_from_s": "inf", "gps.max_h_acc_m": "10.0",
                                    "gps.min_fix_type": "3"})
        for i in range(t.size):
            if gps_until_s is not None and i % 2 == 0:
                tn = _truth_track(t[i:i + 1])[0]
                lat, lon, _ = LTP.geodetic_from_ned(tn[0], tn[1])
                rec.write_json(ch.GPS, {"t_s": t[i], "lat_deg": float(lat), "lon_deg": float(lon),
                                        "alt_amsl_m": 130.0, "fix_type": 3, "h_acc_m": 1.5,
                                        "used": bool(t[i] < gps_until_s), "ignored": ""}, t[i])
            rec.write_json(ch.NAV_SOLUTION, _solution(t[i], ne[i], cov), t[i])
    return path


def test_consistent_gaussian_errors_give_the_nominal_coverages(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    n = 2000
    t = np.arange(n) * 0.1
    errors = rng.multivariate_normal([0.0, 0.0], COV, size=n)
    path = _recording(tmp_path / "g.mcap", t, errors, COV)
    truth = _write_truth(tmp_path / "truth.csv", np.arange(0.0, t[-1] + 0.2, 0.2))
    fig = evaluate(path, truth)
    for key, p in (("coverage_50", 0.50), ("nees_95_coverage", 0.95), ("coverage_99", 0.99)):
        sigma = math.sqrt(p * (1 - p) / n)  # binomial standard error (samples independent)
        assert abs(fig[key] - p) < 4 * sigma + 0.002, key  # 0.002: truth interpolation error
    mag = np.hypot(errors[:, 0], errors[:, 1])
    assert fig["horizontal_error_m"]["mean"] == pytest.approx(mag.mean(), abs=0.02)
    assert fig["horizontal_error_m"]["max"] == pytest.approx(mag.max(), abs=0.02)
    assert fig["median_eph_m"] == pytest.approx(math.sqrt(np.linalg.eigvalsh(COV).max()))
    slope_sigma = mag.std() / (math.sqrt(n) * t.std())  # least-squares slope standard error
    assert abs(fig["error_slope_mps"]) < 4 * slope_sigma  # no drift
    assert fig["solutions_with_truth"] == n and fig["duration_s"] == pytest.approx(t[-1])
    assert fig["mode_fraction"] == {"VISION": 1.0}


def test_overconfident_covariance_and_drift_are_measured(tmp_path: Path) -> None:
    t = np.arange(0.0, 100.0, 0.5)
    errors = np.column_stack([0.3 * t, np.zeros_like(t)]) + np.array([3.0, 4.0])  # 0.3 m/s drift
    path = _recording(tmp_path / "d.mcap", t, errors, np.eye(2) * 0.25)
    fig = evaluate(path, _write_truth(tmp_path / "truth.csv", np.arange(0.0, 100.1, 0.25)))
    e = np.hypot(3.0 + 0.3 * t, 4.0)
    assert fig["horizontal_error_m"]["max"] == pytest.approx(e.max(), abs=0.01)
    assert fig["horizontal_error_m"]["median"] == pytest.approx(np.median(e), abs=0.01)
    assert fig["error_slope_mps"] == pytest.approx(np.polyfit(t, e, 1)[0], abs=1e-3)
    assert fig["nees_95_coverage"] == 0.0  # 5 m errors against a 0.5 m sigma


def test_errors_count_only_where_truth_exists(tmp_path: Path) -> None:
    t = np.arange(0.0, 60.0, 0.1)
    path = _recording(tmp_path / "gap.mcap", t, np.ones((t.size, 2)), COV)
    tt = np.concatenate([np.arange(10.0, 20.01, 0.2), np.arange(30.0, 40.01, 0.2)])
    fig = evaluate(path, _write_truth(tmp_path / "truth.csv", tt))
    # truth only in [10, 20] and [30, 40]: the 10 s hole is wider than 3x the 0.2 s spacing
    assert fig["solutions_with_truth"] == pytest.approx(202, abs=2)
    assert fig["horizontal_error_m"]["mean"] == pytest.approx(math.sqrt(2.0), abs=0.01)
    tr = load_truth_csv(tmp_path / "truth.csv")
    _, ok = truth_at(tr, LTP, np.array([5.0, 15.0, 25.0, 35.0, 45.0]))
    assert ok.tolist() == [False, True, False, True, False]


def test_log_gps_as_truth_and_the_part_without_gps(tmp_path: Path) -> None:
    t = np.arange(0.0, 40.0, 0.2)
    errors = np.column_stack([np.where(t > 20.0, 0.5 * (t - 20.0), 0.0), np.zeros_like(t)])
    path = _recording(tmp_path / "gps.mcap", t, errors, COV, gps_until_s=20.0)
    tr = truth_from_gps(path)
    assert tr.t_s[0] == 0.0 and tr.t_s[-1] == pytest.approx(39.6)  # ignored fixes are truth too
    fig = evaluate(path)  # default truth: the log's own GPS
    assert fig["gps_lost_from_s"] == pytest.approx(19.6)
    after = fig["after_gps_lost"]
    assert after["error_slope_mps"] == pytest.approx(0.5, abs=0.02)
    assert after["horizontal_error_m"]["max"] == pytest.approx(0.5 * (39.8 - 20.0), abs=0.3)
    assert fig["horizontal_error_m"]["median"] < after["horizontal_error_m"]["median"]


def test_vision_figures_with_footprint_truth(tmp_path: Path) -> None:
    path = tmp_path / "v.mcap"
    frame_t = np.arange(10) * 0.5
    footprint = np.array([1, 1, 1, 1, 0.5, 1, 1, 1, 1, 0.2])  # 8 usable frames
    fixed = [0, 1, 2, 3, 4, 6]  # 5 on usable frames, 1 on an unusable one
    with ch.fbnav_recorder(path) as rec:
        rec.add_metadata("frame", {"origin_lat_deg": repr(LTP.lat0_deg),
                                   "origin_lon_deg": repr(LTP.lon0_deg), "origin_h_m": "30.0"})
        for t in np.arange(0.0, 4.61, 0.1):
            rec.write_json(ch.NAV_SOLUTION, _solution(t, _truth_track(np.array([t]))[0], COV), t)
        for k, t in enumerate(frame_t):
            rec.write_json(ch.TIMING, {"kind": "frame", "t_s": t, "localizer_ms": 10.0 * (k + 1)}, t)
            if k in fixed:
                ne = _truth_track(np.array([t]))[0] + np.array([0.0, 2.0])
                rec.write_json(ch.VISION_FIX_INFO, {
                    "t_s": t, "frame_index": k, "north_m": ne[0], "east_m": ne[1],
                    "covariance": np.diag([1.0, 1.0, 1e-4]).ravel(), "eph_m": 1.0,
                    "fused": k != 2, "rejected": k == 2}, t)
            else:
                rec.write_json(ch.VISION_NO_FIX, {"t_s": t, "frame_index": k,
                                                  "reason": "too_few_inliers"}, t)
    fig = evaluate(path, _write_truth(tmp_path / "truth.csv", frame_t, footprint))
    assert fig["usable_frames"] == 8
    assert fig["vision_fix_rate"] == pytest.approx(5 / 8)
    assert fig["vision_rejected_rate"] == pytest.approx(1 / 6)
    assert fig["vision_time_ms"]["median"] == pytest.approx(55.0)
    assert fig["vision_fix_error_m"]["mean"] == pytest.approx(2.0, abs=1e-3)
    assert fig["vision_nees_95_coverage"] == 1.0  # NEES = 4 < 5.99 for every fix
    assert fig["vision_no_fix_reasons"] == {"too_few_inliers": 4}


def test_bad_inputs_are_one_line_errors(tmp_path: Path) -> None:
    bad = tmp_path / "truth.csv"
    bad.write_text("time,x\n1,2\n")
    with pytest.raises(InputError, match="columns"):
        load_truth_csv(bad)
    with pytest.raises(InputError, match="not found"):
        evaluate(tmp_path / "none.mcap", bad)
    empty = tmp_path / "empty.mcap"
    with ch.fbnav_recorder(empty) as rec:
        rec.add_metadata("frame", {"origin_lat_deg": "60", "origin_lon_deg": "22", "origin_h_m": "0"})
    with pytest.raises(InputError, match="no navigation solutions"):
        evaluate(empty, _write_truth(tmp_path / "t.csv", np.arange(5.0)))


def test_replay_of_a_scenario_evaluated_end_to_end_with_picture(
        tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> None:
    scenario, run = small_scenario(tmp_path_factory), small_run(tmp_path_factory)
    fig = evaluate(run, scenario / "truth.csv")
    assert json.loads(json.dumps(fig)) == fig  # plain JSON, no NaN
    required = ("horizontal_error_m", "error_slope_mps", "nees_95_coverage", "coverage_50",
                "coverage_99", "median_eph_m", "vision_fix_rate", "vision_rejected_rate",
                "vision_time_ms", "duration_s", "vision_fix_error_m", "vision_nees_95_coverage",
                "dead_reckoning_error_m")
    assert all(fig[k] is not None for k in required)
    assert fig["solutions_with_truth"] > 50 and fig["usable_frames"] >= 10
    # a 6 s flight over good imagery: metre-level errors, most usable frames fixed
    assert fig["horizontal_error_m"]["max"] < 10.0 and fig["vision_fix_rate"] >= 0.6
    assert fig["vision_fix_error_m"]["median"] < 5.0
    out_json, out_png = tmp_path / "eval.json", tmp_path / "eval.png"
    assert run_command("evaluate", [str(run), "--truth", str(scenario / "truth.csv"),
                                    "--json", str(out_json), "--plot", str(out_png)]) == 0
    assert json.loads(out_json.read_text()) == fig
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out_png.stat().st_size > 20_000
    bare = plot(run, scenario / "truth.csv", tmp_path / "bare.png", geo_map=None)
    # the CLI drew the run's own map (from the MCAP metadata) under the track: a textured PNG
    assert out_png.stat().st_size > 1.5 * bare.stat().st_size


def test_a_truncated_recording_is_evaluated_from_its_complete_chunks(
        tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> None:
    scenario, run = small_scenario(tmp_path_factory), small_run(tmp_path_factory)
    data = run.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(0.6 * len(data))])
    fig = evaluate(cut, scenario / "truth.csv")
    full = evaluate(run, scenario / "truth.csv")
    assert fig["recovered"] is True and full["recovered"] is False
    assert 0 < fig["solutions_with_truth"] < full["solutions_with_truth"]
