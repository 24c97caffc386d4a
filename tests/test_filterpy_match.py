"""The production numpy EKF step matches the filterpy reference to 1e-9 on the same inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.bench import bench_filter
from fusion.config import SensorConfig
from fusion.ekf import Ekf, ProcessInputs, ProcessNoise, ground_velocity, initial_covariance
from fusion.filterpy_ref import FilterpyReference
from fusion.models import VelocityMeasurement, vision_fix_measurement
from fusion.types import VisionFix


def _random_run(seed: int, steps: int) -> tuple[Ekf, FilterpyReference, list[tuple[bool, bool]]]:
    """Both filters through the same seeded sequence of predictions and mixed updates.

    Updates cycle through 2-D fixes with correlated covariance, joint N/E/yaw fixes whose yaw
    straddles ±π, GPS-style velocity updates, and occasional 40 m outliers (gate rejections).
    """
    rng = np.random.default_rng(seed)
    noise = ProcessNoise.from_config(SensorConfig())
    x0 = np.array([0.0, 0.0, 1.0, -2.0, 0.02, 1.01])
    P0 = initial_covariance(8.0, 3.0, math.radians(5.0), 0.05)
    prod = Ekf(x0, P0, noise, 5.0)
    ref = FilterpyReference(x0, P0, noise, 5.0)
    flags = []
    for k in range(steps):
        yaw = math.pi - 0.3 + 0.6 * rng.random()  # around the ±π seam
        yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
        u = ProcessInputs(18.0 + 4.0 * rng.random(), 0.1 * rng.standard_normal(), yaw)
        dt = float(rng.uniform(0.01, 0.5))
        prod.predict(u, dt)
        ref.predict(u, dt)
        xs = prod.state
        kind = k % 4
        if kind == 0:
            c = np.array([[4.0, 1.5], [1.5, 9.0]])
            outlier = 40.0 if rng.random() < 0.1 else 0.0
            fix = VisionFix(
                k, xs[0] + 2 * rng.standard_normal() + outlier, xs[1] + 2 * rng.standard_normal(), c
            )
            m = vision_fix_measurement(fix, u.yaw_ahrs_rad)
        elif kind == 1:
            c = np.array([[4.0, 0.5, 0.01], [0.5, 4.0, -0.01], [0.01, -0.01, 0.003]])
            true_yaw = u.yaw_ahrs_rad - 0.02 + 0.05 * rng.standard_normal()
            fix = VisionFix(k, xs[0] + 2 * rng.standard_normal(), xs[1], c, yaw_rad=true_yaw)
            m = vision_fix_measurement(fix, u.yaw_ahrs_rad)
        elif kind == 2:
            z = np.array(ground_velocity(xs, u)) + 0.4 * rng.standard_normal(2)
            m = VelocityMeasurement(k, "gps_velocity", z, np.eye(2) * 0.25)
        else:
            continue
        da, db = prod.update(m, u), ref.update(m, u)
        assert (da.fused, da.rejected) == (db.fused, db.rejected)
        assert da.test_ratio == pytest.approx(db.test_ratio, rel=1e-9)
        flags.append((da.fused, da.rejected))
    return prod, ref, flags


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_production_matches_filterpy_over_hundreds_of_steps(seed: int) -> None:
    prod, ref, flags = _random_run(seed, steps=400)
    assert any(r for _, r in flags) and sum(f for f, _ in flags) > 200  # both paths exercised
    np.testing.assert_allclose(prod.state, ref.state, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(prod.covariance, ref.covariance, rtol=1e-9, atol=1e-12)


def test_filterpy_reference_wraps_the_yaw_residual() -> None:
    noise = ProcessNoise.from_config(SensorConfig())
    ref = FilterpyReference(np.array([0, 0, 0, 0, 0.0, 1.0]), np.eye(6) * 0.01, noise, 5.0)
    fix = VisionFix(0.0, 0.0, 0.0, np.diag([1.0, 1.0, 1e-3]), yaw_rad=math.pi - 0.01)
    d = ref.update(vision_fix_measurement(fix, -math.pi + 0.01), None)
    assert d.fused and d.innovation[2] == pytest.approx(-0.02, abs=1e-12)
    assert abs(ref.state[4]) < 0.02  # unwrapped, the bias would jump by about 2π


def test_bench_reports_both_implementations_and_that_they_agree() -> None:
    out = bench_filter(n=300)
    assert out["n"] == 300
    for key in ("production_us", "filterpy_us"):
        assert 0 < out[key]["median"] <= out[key]["p99"]
    assert out["max_state_difference"] < 1e-9
    assert out["production_us"]["median"] < out["filterpy_us"]["median"]
