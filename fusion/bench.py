"""``fbnav bench filter``: time one EKF step, production numpy versus plain filterpy, in one run.

What is timed, per iteration and for each implementation, with ``time.perf_counter_ns``:

1. one prediction over the sample interval (process model, F, Q, ``P = F P Fᵀ + Q``), then
2. one gated 2-D vision-fix update: building the measurement model from an existing
   :class:`~fusion.types.VisionFix` (N/E, 2×2 covariance), innovation, ``S``, Mahalanobis gate,
   Joseph-form update with the covariance guards, and the :class:`~fusion.types.UpdateDiagnostics`
   record.

Not timed: constructing the :class:`~fusion.types.VisionFix` (the localiser's output) and the
inputs, which are precomputed from a seeded circular flight (20 m/s, 20 Hz, fixes 2 m σ) so both
filters see identical inputs. The two filters run interleaved in the same loop, so machine load
affects both alike. Results are microseconds per iteration (median, 99th percentile). Because a
shared machine's load changes these numbers several-fold, the result also carries
``reference_matmul_us``: the median time of one bare 6×6 numpy matrix product measured in the
same run, a yardstick for how fast numpy's small-array calls were at the time.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from fusion.config import FbnavConfig
from fusion.ekf import Ekf, ProcessInputs, ProcessNoise, initial_covariance
from fusion.errors import InputError
from fusion.filterpy_ref import FilterpyReference
from fusion.models import vision_fix_measurement
from fusion.types import VisionFix

TARGET_MEDIAN_US = 30.0
"""The production step's target median (issue 4)."""


def _inputs(n: int, seed: int) -> tuple[list[ProcessInputs], list[VisionFix], float]:
    rng = np.random.default_rng(seed)
    dt = 0.05
    rate = 20.0 / 300.0  # 20 m/s on a 300 m radius
    t = np.arange(n) * dt
    yaw = np.pi / 2 + rate * t
    north = 300.0 * np.sin(rate * t)
    east = 300.0 * (1.0 - np.cos(rate * t))
    cov = np.diag([4.0, 4.0])
    us = [ProcessInputs(20.0 + 0.3 * rng.standard_normal(), 0.02, float(y)) for y in yaw]
    fixes = [
        VisionFix(
            float(tk),
            float(nk + 2.0 * rng.standard_normal()),
            float(ek + 2.0 * rng.standard_normal()),
            cov,
        )
        for tk, nk, ek in zip(t, north, east, strict=True)
    ]
    return us, fixes, dt


def _stats(ns: list[int]) -> dict[str, float]:
    us = np.asarray(ns, dtype=float) / 1000.0
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99))}


def bench_filter(n: int = 20000, seed: int = 0) -> dict[str, Any]:
    """Time ``n`` iterations of predict + gated 2-D update + diagnostics for both filters.

    Returns ``{"what", "n", "production_us": {"median", "p99"}, "filterpy_us": {...},
    "speedup_median", "target_median_us", "meets_target", "max_state_difference",
    "reference_matmul_us"}``; ``max_state_difference`` is the largest absolute difference of the
    two final states (a sanity check that both ran the same filter).
    """
    if n < 10:
        raise InputError(f"bench filter: n={n} is too small (at least 10 iterations)")
    cfg = FbnavConfig()
    noise = ProcessNoise.from_config(cfg.sensors)
    x0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    P0 = initial_covariance(5.0, 3.0, math.radians(5.0), 0.05)
    prod = Ekf(x0, P0, noise, cfg.filter.gate_sigma)
    ref = FilterpyReference(x0, P0, noise, cfg.filter.gate_sigma)
    us, fixes, dt = _inputs(n, seed)
    clock = time.perf_counter_ns
    t_prod: list[int] = []
    t_ref: list[int] = []
    for u, fix in zip(us, fixes, strict=True):
        t0 = clock()
        prod.predict(u, dt)
        prod.update(vision_fix_measurement(fix, u.yaw_ahrs_rad), u)
        t1 = clock()
        ref.predict(u, dt)
        ref.update(vision_fix_measurement(fix, u.yaw_ahrs_rad), u)
        t2 = clock()
        t_prod.append(t1 - t0)
        t_ref.append(t2 - t1)
    production, filterpy = _stats(t_prod), _stats(t_ref)
    A = np.eye(6)
    t_mm = []
    for _ in range(2000):
        t0 = clock()
        A @ A
        t_mm.append(clock() - t0)
    return {
        "what": "one predict + one gated 2-D vision update with its diagnostics record",
        "n": n,
        "production_us": production,
        "filterpy_us": filterpy,
        "speedup_median": filterpy["median"] / production["median"],
        "target_median_us": TARGET_MEDIAN_US,
        "meets_target": production["median"] <= TARGET_MEDIAN_US,
        "max_state_difference": float(np.max(np.abs(prod.state - ref.state))),
        "reference_matmul_us": _stats(t_mm)["median"],
    }
