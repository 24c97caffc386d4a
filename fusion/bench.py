"""``fbnav bench filter``: time one EKF step, production (:mod:`fusion.ekf`) versus plain filterpy.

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

More detail, timed separately and not part of the step: the production filter keeps ``x`` and
``P`` as Python floats and builds numpy arrays only in its accessors, so the result carries
``production_snapshot_us``, the time of one :meth:`~fusion.ekf.Ekf.snapshot` (both arrays, the
copy the navigator's state history takes after every event), and ``production_parts_us``, the
medians of the step's three parts (predict, building the measurement, update) timed one by one
in a second pass over the first quarter of the inputs with fresh filters and filterpy again
interleaved untimed (their sum exceeds the step by the extra clock reads).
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
    "reference_matmul_us", "production_snapshot_us", "production_parts_us"}`` (see the module
    docstring); ``max_state_difference`` is the largest absolute difference of the two final
    states (a sanity check that both ran the same filter), taken before the parts pass.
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
    t_snap: list[int] = []
    for u, fix in zip(us, fixes, strict=True):
        t0 = clock()
        prod.predict(u, dt)
        prod.update(vision_fix_measurement(fix, u.yaw_ahrs_rad), u)
        t1 = clock()
        prod.snapshot()
        t2 = clock()
        ref.predict(u, dt)
        ref.update(vision_fix_measurement(fix, u.yaw_ahrs_rad), u)
        t3 = clock()
        t_prod.append(t1 - t0)
        t_snap.append(t2 - t1)
        t_ref.append(t3 - t2)
    production, filterpy = _stats(t_prod), _stats(t_ref)
    max_state_difference = float(np.max(np.abs(prod.state - ref.state)))
    k = max(n // 4, 10)
    parts = _production_parts(
        Ekf(x0, P0, noise, cfg.filter.gate_sigma),
        FilterpyReference(x0, P0, noise, cfg.filter.gate_sigma),
        us[:k],
        fixes[:k],
        dt,
    )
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
        "max_state_difference": max_state_difference,
        "reference_matmul_us": _stats(t_mm)["median"],
        "production_snapshot_us": _stats(t_snap)["median"],
        "production_parts_us": parts,
    }


def _production_parts(
    prod: Ekf, ref: FilterpyReference, us: list[ProcessInputs], fixes: list[VisionFix], dt: float
) -> dict[str, float]:
    """Medians (µs) of predict, building the measurement and update, each timed on its own.

    Fresh filters over the first inputs; the reference steps run untimed in between, so the
    conditions (caches, branch predictors) are those of the main loop.
    """
    clock = time.perf_counter_ns
    t_pred: list[int] = []
    t_meas: list[int] = []
    t_upd: list[int] = []
    for u, fix in zip(us, fixes, strict=True):
        t0 = clock()
        prod.predict(u, dt)
        t1 = clock()
        m = vision_fix_measurement(fix, u.yaw_ahrs_rad)
        t2 = clock()
        prod.update(m, u)
        t3 = clock()
        ref.predict(u, dt)
        ref.update(vision_fix_measurement(fix, u.yaw_ahrs_rad), u)
        t_pred.append(t1 - t0)
        t_meas.append(t2 - t1)
        t_upd.append(t3 - t2)
    return {
        "predict": _stats(t_pred)["median"],
        "measurement": _stats(t_meas)["median"],
        "update": _stats(t_upd)["median"],
    }
