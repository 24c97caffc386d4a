"""Visual odometry in the GTSAM fixed-lag smoother: the displacement factor (Jacobians, agreement
with the EKF's model, the cut at keyframes), and the smoother fusing a fake odometer's
displacements on the synthetic racetrack (wind convergence without fixes, the 3-sigma gate, the
``vision.odometry`` policy, covariance, determinism), and a smoother replay recording them.

The flights, the fake localiser and the feeding loop are the EKF tests' (``tests/test_navigator.py``);
the fake odometer (truth seen along the start frame's AHRS yaw plus seeded noise of its declared
covariance) is ``tests/test_odometry.py``'s, so the smoother is checked on the EKF's own cases.
"""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy import stats

from fusion.config import FbnavConfig, override
from fusion.ekf import ProcessNoise
from fusion.errors import InputError
from fusion.history import AirEvent
from fusion.models import SOURCE_ODOMETRY, DisplacementMeasurement
from fusion.smoother import FixedLagSmootherNavigator, keyframe_key
from fusion.smoother_factors import (
    DisplacementPiece,
    InputLog,
    displacement_error,
    displacement_factor,
    displacement_pieces,
)
from fusion.types import AttitudeSample, FrameMotion
from logs import mcap_io as ch
from logs.replay import ReplayInputs, replay
from tests.test_navigator import GROUND_M, LTP, FakeLocalizer, fly, make_nav, matched, racetrack
from tests.test_odometry import GPS_FREE_AFTER_S, FakeOdometer
from tests.test_replay import MAP, OFFSET_S, NoFixLocalizer, decoded, small_map, small_scenario
from tests.test_smoother import _numeric_jacobian, _random_state

CONSTANT_WIND = matched()


def make_smoother(loc=None, cfg: FbnavConfig | None = None, **kw) -> FixedLagSmootherNavigator:
    return FixedLagSmootherNavigator(cfg or CONSTANT_WIND, LTP, GROUND_M, loc, **kw)


def _odometry_records(nav) -> list:
    return [d for d in nav.diagnostics() if d.source == SOURCE_ODOMETRY]


# --------------------------------------------------------------------------------------------------
# The factor
# --------------------------------------------------------------------------------------------------


def _pieces(rng: np.random.Generator, n: int) -> list[DisplacementPiece]:
    return [DisplacementPiece(rng.normal(0.0, 3.0, 2), float(rng.uniform(0.02, 0.25))) for _ in range(n)]


@pytest.mark.parametrize("n_pieces", [1, 2, 3])
def test_displacement_factor_jacobians_match_finite_differences(n_pieces: int) -> None:
    rng = np.random.default_rng(n_pieces)
    for _ in range(10):
        xs = [_random_state(rng) for _ in range(n_pieces)]
        pieces, z = _pieces(rng, n_pieces), rng.normal(0.0, 4.0, 2)
        _, Hs = displacement_error(xs, pieces, z)
        assert len(Hs) == n_pieces
        for j in range(n_pieces):
            def f(x, j=j, xs=xs, pieces=pieces, z=z):
                return displacement_error([x if i == j else xs[i] for i in range(n_pieces)], pieces, z)[0]

            np.testing.assert_allclose(Hs[j], _numeric_jacobian(f, xs[j]), atol=1e-7)
            assert np.all(Hs[j][:, :2] == 0.0)  # it does not observe the position


def test_one_piece_is_the_ekf_displacement_model_and_more_sum_its_pieces() -> None:
    rng = np.random.default_rng(7)
    x, piece, z = _random_state(rng), _pieces(rng, 1)[0], rng.normal(0.0, 4.0, 2)
    model = DisplacementMeasurement(0.2, SOURCE_ODOMETRY, z, np.eye(2), piece.air_ne_m, piece.duration_s)
    e, (H,) = displacement_error([x], [piece], z)
    np.testing.assert_allclose(e, model.h(x, None) - z, atol=1e-12)
    np.testing.assert_allclose(H, model.jacobian(x, None), atol=1e-12)
    # equal keyframes: the pieces add up to one piece of the summed air displacement and duration
    pieces = _pieces(rng, 3)
    whole = DisplacementPiece(sum(p.air_ne_m for p in pieces), sum(p.duration_s for p in pieces))
    e3, H3 = displacement_error([x, x, x], pieces, z)
    e1, (H1,) = displacement_error([x], [whole], z)
    np.testing.assert_allclose(e3, e1, atol=1e-12)
    np.testing.assert_allclose(sum(H3), H1, atol=1e-12)


def test_the_interval_is_cut_at_the_keyframes_and_integrates_the_held_inputs() -> None:
    flight = racetrack(seed=1, duration_s=3.0)
    inputs = InputLog(ProcessNoise.from_config(CONSTANT_WIND.sensors))
    for sample in flight.inputs:
        if isinstance(sample, AttitudeSample):
            inputs.add_attitude(sample.t_s, sample)
        else:
            inputs.add_air(sample.t_s, AirEvent.of(sample))
    times = [0.0, 0.25, 0.5, 0.75]
    j0, pieces = displacement_pieces(times, 0.3, 0.8, inputs)
    assert j0 == 1 and [p.duration_s for p in pieces] == pytest.approx([0.2, 0.25, 0.05])
    np.testing.assert_allclose(sum(p.air_ne_m for p in pieces), inputs.increment(0.3, 0.8).air_ne_m,
                               atol=1e-12)
    j0, pieces = displacement_pieces(times, 0.8, 1.0, inputs)  # after the newest keyframe
    assert j0 == 3 and len(pieces) == 1 and pieces[0].duration_s == pytest.approx(0.2)
    with pytest.raises(InputError, match="outside the keyframes"):
        displacement_pieces(times, -0.1, 0.2, inputs)


def test_gtsam_displacement_factor_carries_the_numpy_error() -> None:
    rng = np.random.default_rng(3)
    xs, pieces, z = [_random_state(rng) for _ in range(2)], _pieces(rng, 2), rng.normal(0, 4, 2)
    cov = np.array([[0.04, 0.01], [0.01, 0.09]])
    keys = [gtsam.symbol("x", 1), gtsam.symbol("x", 2)]
    values = gtsam.Values()
    for k, x in zip(keys, xs, strict=True):
        values.insert(k, x)
    e, _ = displacement_error(xs, pieces, z)
    gaussian = displacement_factor(keys, pieces, z, cov, "none")
    assert gaussian.error(values) == pytest.approx(0.5 * e @ np.linalg.solve(cov, e), rel=1e-9)
    assert list(gaussian.keys()) == keys
    robust = displacement_factor(keys, pieces, z, cov, "huber")
    assert robust.error(values) <= gaussian.error(values) + 1e-12


# --------------------------------------------------------------------------------------------------
# The smoother fusing odometry
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def without_fixes() -> dict:
    """GPS for the first 5 s only (the wind not yet known), then no fixes; the smoother with and
    without a fake odometer (every frame at 5 Hz), and the EKF with it."""
    flight = racetrack(3, 120.0, frame_hz=5.0)
    out: dict = {"flight": flight}
    for name in ("dr", "vo"):
        odo = FakeOdometer(flight.truth, seed=4) if name == "vo" else None
        nav = make_smoother(odometer=odo)
        out[name] = fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
        out[name + "_records"] = _odometry_records(nav)
        out[name + "_odometer"] = odo
    out["ekf"] = fly(make_nav(None, odometer=FakeOdometer(flight.truth, seed=4)), flight,
                     gps_until_s=GPS_FREE_AFTER_S)
    return out


def test_odometry_converges_the_wind_and_holds_the_position_without_fixes(without_fixes) -> None:
    flight, dr, vo = without_fixes["flight"], without_fixes["dr"], without_fixes["vo"]
    odo, records = without_fixes["vo_odometer"], without_fixes["vo_records"]
    # GIVEN every frame paired (no fix is ever fused) and one record per displacement
    assert len(odo.calls) == len(flight.frames)  # GPS initialises before the first frame
    assert len(records) == len(odo.calls) - 1  # the first call has no predecessor
    assert sum(d.fused for d in records) >= 0.97 * len(records)
    # THEN the wind converges to the truth within 3 sigma, its error below 0.5 m/s and its sigma
    # below 0.3 m/s (measured 0.15 m/s and 0.25-0.27 m/s, as the EKF's; 1.2-1.6 m/s without odometry)
    late = vo.t > 60.0
    werr = vo.x[late, 2:4] - np.array(flight.wind)
    wsd = np.sqrt(np.stack([vo.P[late, 2, 2], vo.P[late, 3, 3]], axis=1))
    assert np.all(np.abs(werr) < 3.0 * wsd), (np.abs(werr / wsd).max())
    assert float(np.abs(werr).max()) < 0.5 and float(wsd.max()) < 0.3
    # ... and the position error stays a small fraction of dead reckoning's (measured 19.7 m
    # against 176 m over 115 s), the truth inside 3 sigma at the end
    err_dr = np.linalg.norm(dr.err, axis=1).max()
    err_vo = np.linalg.norm(vo.err, axis=1).max()
    assert err_vo < 0.25 * err_dr, (err_vo, err_dr)
    last = vo.err[-1]
    assert float(last @ np.linalg.solve(vo.cov[-1], last)) < stats.chi2.ppf(0.9973, 2)
    # ... as the EKF fed the same displacements does (measured 19.8 m)
    err_ekf = np.linalg.norm(without_fixes["ekf"].err, axis=1).max()
    assert abs(err_vo - err_ekf) < 0.25 * err_ekf, (err_vo, err_ekf)


def test_the_marginal_covariance_stays_finite_and_positive_definite(without_fixes) -> None:
    P = without_fixes["vo"].P
    assert np.all(np.isfinite(P))
    np.testing.assert_allclose(P, np.swapaxes(P, 1, 2), atol=1e-9)
    assert np.all(np.linalg.eigvalsh(P) > 0.0)
    # the position sigma grows without fixes, the wind's does not once odometry holds it
    eph = np.sqrt(np.linalg.eigvalsh(P[:, :2, :2])[:, -1])
    assert eph[-1] > eph[0]
    assert P[-1, 2, 2] < P[len(P) // 4, 2, 2] * 1.5


def test_an_odometry_outlier_is_rejected_by_the_3_sigma_gate_and_logged() -> None:
    # GIVEN odometry with a 2 m error on one pair (call 300, t = 61 s), no fixes after 5 s
    flight = racetrack(3, 70.0, frame_hz=5.0)
    odo = FakeOdometer(flight.truth, seed=4, outliers={300: (2.0, 0.0)})
    nav = make_smoother(odometer=odo)
    run = fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
    records = _odometry_records(nav)
    # THEN that pair's record says rejected (test ratio against the 3-sigma gate above 1) ...
    bad = [d for d in records if abs(d.t_s - odo.calls[300]) < 1e-9]
    assert len(bad) == 1 and bad[0].rejected and not bad[0].fused and bad[0].test_ratio > 1.0
    assert bad[0].innovation[0] > 1.5
    # ... nearly all honest pairs pass, and the wind is not pushed off by the outlier
    honest = [d for d in records if d is not bad[0]]
    assert np.mean([d.fused for d in honest]) > 0.97
    after = run.t > odo.calls[300]
    assert float(np.abs(run.x[after, 2:4] - np.array(flight.wind)).max()) < 0.5


def test_the_gate_can_be_widened_to_the_general_gate() -> None:
    flight = racetrack(3, 70.0, frame_hz=5.0)
    cfg = override(CONSTANT_WIND, "filter.odometry_gate_sigma", 0.0)  # 0: filter.gate_sigma (5)
    odo = FakeOdometer(flight.truth, seed=4, outliers={300: (2.0, 0.0)})
    nav = make_smoother(cfg=cfg, odometer=odo)
    fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
    bad = [d for d in _odometry_records(nav) if abs(d.t_s - odo.calls[300]) < 1e-9]
    assert len(bad) == 1 and bad[0].fused and 9.0 / 25.0 < bad[0].test_ratio <= 1.0


@pytest.mark.parametrize("mode", ["gaps", "always", "off"])
def test_the_odometry_policy_is_the_ekfs(mode: str) -> None:
    # GIVEN fixes on every frame except during a 10 s outage, GPS lost after 5 s
    flight = racetrack(3, 50.0, frame_hz=5.0)
    loc = FakeLocalizer(flight.truth, sigma_m=2.0, outages=((30.0, 40.0),))
    odo = FakeOdometer(flight.truth, seed=4)
    nav = make_smoother(loc, override(CONSTANT_WIND, "vision.odometry", mode), odometer=odo)
    fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
    calls = np.array(odo.calls)
    records = _odometry_records(nav)
    if mode == "always":
        # THEN "always" pairs every frame after initialisation
        assert len(calls) == len(flight.frames) and not odo.remembered
        assert len(records) == len(calls) - 1
    elif mode == "gaps":
        # THEN "gaps" pairs only the outage's frames and keeps the others for the next pair
        assert np.all((calls >= 30.0) & (calls < 40.0)) and len(calls) == 50
        assert len(odo.remembered) == len(flight.frames) - 50
        assert len(records) == 50 and all(30.0 <= d.t_s < 40.0 for d in records)
    else:
        # THEN "off" never calls the odometer and fuses nothing, whatever object is passed
        assert nav.odometer is None and not odo.calls and not odo.remembered and not records


def test_off_gives_the_smoother_without_an_odometer_bit_for_bit() -> None:
    flight = racetrack(3, 30.0, frame_hz=5.0)
    loc_a, loc_b = (FakeLocalizer(flight.truth, sigma_m=2.0, outages=((15.0, 25.0),)) for _ in range(2))
    a = fly(make_smoother(loc_a), flight, gps_until_s=GPS_FREE_AFTER_S)
    cfg = override(CONSTANT_WIND, "vision.odometry", "off")
    b = fly(make_smoother(loc_b, cfg, odometer=FakeOdometer(flight.truth)), flight,
            gps_until_s=GPS_FREE_AFTER_S)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)


def test_a_blind_odometer_changes_nothing_and_the_same_samples_give_the_same_solutions() -> None:
    class Blind(FakeOdometer):
        def measure(self, frame, attitude, height_agl_m):  # type: ignore[override]
            self.last_failure = "no texture"
            return None

    flight = racetrack(3, 30.0, frame_hz=5.0)
    plain = fly(make_smoother(), flight, gps_until_s=GPS_FREE_AFTER_S)
    blind = fly(make_smoother(odometer=Blind(flight.truth)), flight, gps_until_s=GPS_FREE_AFTER_S)
    np.testing.assert_array_equal(plain.x, blind.x)
    np.testing.assert_array_equal(plain.P, blind.P)
    runs = [fly(make_smoother(FakeLocalizer(flight.truth, seed=1, outages=((10.0, 20.0),)),
                              odometer=FakeOdometer(flight.truth, seed=2)),
                flight, gps_until_s=GPS_FREE_AFTER_S, latency_s=0.2) for _ in range(2)]
    assert np.array_equal(runs[0].x, runs[1].x) and np.array_equal(runs[0].P, runs[1].P)


def test_late_frames_with_odometry_match_the_on_time_run() -> None:
    """Frames 0.3 s late (their displacement lands inside closed keyframe intervals, cut into
    pieces) give the on-time run's end state to iSAM2's linearisation order (bound 0.1 sigma)."""
    flight = racetrack(3, 40.0, frame_hz=5.0)
    runs = [fly(make_smoother(odometer=FakeOdometer(flight.truth, seed=2)), flight,
                gps_until_s=GPS_FREE_AFTER_S, latency_s=latency) for latency in (0.0, 0.3)]
    sigma = np.sqrt(np.diag(runs[0].P[-1]))
    assert np.all(np.abs(runs[1].x[-1] - runs[0].x[-1]) <= 0.1 * sigma), \
        (runs[1].x[-1] - runs[0].x[-1]) / sigma


def test_the_fixed_lag_result_with_odometry_matches_a_full_batch_solve() -> None:
    """As the smoother's own test: marginalisation with displacement factors across keyframes
    leaves the newest state within a small fraction of its sigma of Levenberg–Marquardt on the
    full graph (bound 0.15 sigma), and its sigma within 2 %."""
    flight = racetrack(3, 16.0, frame_hz=5.0)
    nav = make_smoother(odometer=FakeOdometer(flight.truth, seed=2), record_graph=True)
    fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
    nav.flush()
    assert nav.keyframe_times[0] > GPS_FREE_AFTER_S  # the GPS part was marginalised
    graph, values = nav.full_graph()
    full = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    kf = nav.keyframe_estimate()
    key = keyframe_key(kf.index)
    sigma = np.sqrt(np.diag(kf.covariance))
    sigma_full = np.sqrt(np.diag(gtsam.Marginals(graph, full).marginalCovariance(key)))
    assert np.all(np.abs(kf.x - full.atVector(key)) <= 0.15 * sigma), (kf.x - full.atVector(key)) / sigma
    np.testing.assert_allclose(sigma, sigma_full, rtol=0.02)


def test_smoother_refuses_an_object_that_is_not_an_odometer() -> None:
    with pytest.raises(InputError, match="not an Odometer"):
        make_smoother(odometer=object())


def test_odometry_height_is_the_baro_height_without_fixes() -> None:
    flight = racetrack(3, 6.0, frame_hz=5.0)
    nav = make_smoother()
    assert nav.odometry_height(0.0) is None
    fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
    h, sigma = nav.odometry_height(5.0)
    assert h == pytest.approx(flight.inputs[1].alt_amsl_m - GROUND_M, abs=5.0)
    assert sigma == CONSTANT_WIND.sensors.height_sigma_m


def test_a_motion_older_than_the_window_is_not_measured() -> None:
    flight = racetrack(3, 12.0, frame_hz=5.0)

    class Stale(FakeOdometer):
        def measure(self, frame, attitude, height_agl_m):  # type: ignore[override]
            self.calls.append(frame.t_s)
            self.last_failure = ""
            return FrameMotion(frame.t_s - 20.0, frame.t_s, 1.0, 0.0, np.eye(2) * 0.01)

    nav = make_smoother(odometer=Stale(flight.truth))
    fly(nav, flight, gps_until_s=GPS_FREE_AFTER_S)
    assert not _odometry_records(nav) and nav.last_motion is not None and nav.last_odometry is not None


# --------------------------------------------------------------------------------------------------
# A smoother replay
# --------------------------------------------------------------------------------------------------


def test_a_smoother_replay_pairs_frames_without_fixes_and_records_them(
        tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> None:
    # GIVEN a localiser that never finds a fix (every frame is a gap), the default "gaps" odometry
    scenario = small_scenario(tmp_path_factory)
    cfg = override(FbnavConfig(), "smoother.enabled", True)
    out, again, off = tmp_path / "odo.mcap", tmp_path / "odo_again.mcap", tmp_path / "off.mcap"
    result = replay(ReplayInputs.scenario(scenario, MAP, OFFSET_S), cfg, out, geo_map=small_map(),
                    localizer=NoFixLocalizer())
    assert any(n.startswith("visual odometry: frame-to-frame") for n in result.notes)
    assert not any("not used by the smoother" in n for n in result.notes)
    odo, frames = decoded(out, ch.VISION_ODOMETRY), decoded(out, ch.VISION_NO_FIX)
    # THEN every localised frame is paired and each displacement has its update record
    assert {o["t_s"] for o in odo} == {f["t_s"] for f in frames} and len(odo) >= 10
    assert "first frame" in odo[0]["failure"] and odo[0]["d_north_m"] is None
    moved = [o for o in odo if o["d_north_m"] is not None]
    assert len(moved) >= 0.7 * (len(odo) - 1)
    odo_diag = [d for d in decoded(out, ch.DIAGNOSTICS) if d["source"] == "vision_odometry"]
    assert sorted(d["t_s"] for d in odo_diag) == sorted(o["t_s"] for o in moved)
    assert sum(d["fused"] for d in odo_diag) >= 0.8 * len(odo_diag)
    # the same inputs give the same messages
    replay(ReplayInputs.scenario(scenario, MAP, OFFSET_S), cfg, again, geo_map=small_map(),
           localizer=NoFixLocalizer())
    from tests.test_replay import deterministic_messages

    assert deterministic_messages(out) == deterministic_messages(again)
    # and with the odometry off nothing of it is recorded
    replay(ReplayInputs.scenario(scenario, MAP, OFFSET_S), override(cfg, "vision.odometry", "off"),
           off, geo_map=small_map(), localizer=NoFixLocalizer())
    assert ch.VISION_ODOMETRY not in ch.topic_counts(off)
    assert not [d for d in decoded(off, ch.DIAGNOSTICS) if d["source"] == "vision_odometry"]
