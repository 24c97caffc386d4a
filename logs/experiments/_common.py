"""Helpers shared by the experiments: scenarios, the simulated AHRS at a frame, frame cases, tables.

Frames and units of ``docs/conventions.md``: positions are metres in the map's NED frame, angles
radians, times seconds on the autopilot's boot clock. Everything here is a pure function of its
inputs (a scenario spec, a plan, indices, a seed), so experiments built on it can be mapped over
seeds by a distributed engine (Dask, Ray) without a home-made scheduler.

What a localiser may see is kept apart from the truth: :class:`FrameCase` carries the rendered
image, the **simulated sensors'** attitude, height and airspeed at the capture time (what the AHRS
and barometer would give, never the truth), and — for scoring only — the true position, attitude
and footprint validity.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fusion.errors import InputError
from fusion.kinematics import tas_from_eas
from fusion.localizer import LocalizerPrior
from fusion.rotations import wrap_pi
from fusion.types import CameraFrame, NoFix, VisionFix
from logs.sim.placement import USABLE_VALID_FRACTION
from logs.sim.scenario import ScenarioSpec, benchmark_scenarios, load_scenario
from logs.sim.sensors import simulate_sensors
from logs.sim.simulate import (
    SimulationPlan,
    camera_source,
    render_frames,
    sensor_spec_for,
    sub_seed,
)
from vision.simcam import CameraSource

FloatArray = NDArray[np.float64]

ELIGIBLE_VALID_FRACTION = USABLE_VALID_FRACTION
"""A frame counts in the fix-rate denominator when at least this share of its **true** footprint
is on valid imagery (truth, never what the localiser reports)."""


def load_spec(name_or_path: str) -> ScenarioSpec:
    """A benchmark scenario by name (``bench/scenarios/NAME.toml``) or a scenario TOML path."""
    bench = benchmark_scenarios()
    if name_or_path in bench:
        return load_scenario(bench[name_or_path])
    p = Path(name_or_path)
    if p.is_dir():
        raise InputError(f"{p}: give a scenario TOML or a benchmark name (fbnav scenario list), "
                         "not a folder: the experiment renders its own frames")
    if not p.is_file():
        raise InputError(f"{name_or_path}: no such scenario file or benchmark name "
                         f"(known: {', '.join(bench)})")
    return load_scenario(p)


# --------------------------------------------------------------------------------------------------
# Simulated sensors at a frame
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class SensorTrack:
    """The simulated autopilot's attitude and air data as arrays (boot clock, rad, m, m/s).

    ``yaw_rad`` is unwrapped so that linear interpolation never crosses the ±pi cut.
    """

    att_t_s: FloatArray
    roll_rad: FloatArray
    pitch_rad: FloatArray
    yaw_rad: FloatArray
    air_t_s: FloatArray
    alt_amsl_m: FloatArray
    eas_mps: FloatArray

    @classmethod
    def of(cls, plan: SimulationPlan) -> SensorTrack:
        att, air = plan.sensors.attitude, plan.sensors.air
        if not att or not air:
            raise InputError(f"scenario {plan.spec.name}: simulated sensors have no attitude or "
                             "air data")
        a = np.array([(s.t_s, s.roll_rad, s.pitch_rad, s.yaw_rad) for s in att], dtype=float)
        b = np.array([(s.t_s, s.alt_amsl_m, s.airspeed_eas_mps) for s in air], dtype=float)
        return cls(a[:, 0], a[:, 1], a[:, 2], np.unwrap(a[:, 3]), b[:, 0], b[:, 1], b[:, 2])

    def at(self, t_s: float, ground_elevation_amsl_m: float) -> tuple[float, float, float, float,
                                                                      float]:
        """``(roll, pitch, yaw, height_agl_m, tas_mps)`` at ``t_s`` as replay's open loop builds it.

        Attitude is interpolated linearly between the ATTITUDE samples bracketing ``t_s`` (held at
        the ends); height and airspeed come from the last VFR_HUD at or before ``t_s`` (the first
        one before it exists), height = baro AMSL minus the map's ground elevation, true airspeed
        from the measured equivalent airspeed at that altitude.
        """
        roll = float(np.interp(t_s, self.att_t_s, self.roll_rad))
        pitch = float(np.interp(t_s, self.att_t_s, self.pitch_rad))
        yaw = wrap_pi(float(np.interp(t_s, self.att_t_s, self.yaw_rad)))
        k = max(int(np.searchsorted(self.air_t_s, t_s, side="right")) - 1, 0)
        alt = float(self.alt_amsl_m[k])
        tas = float(tas_from_eas(self.eas_mps[k], alt))
        return roll, pitch, yaw, alt - ground_elevation_amsl_m, tas


NOISE_FIELDS_SCENARIO = ("attitude_noise_deg", "yaw_noise_deg", "airspeed_noise_mps")
"""ScenarioSpec fields scaled by :func:`with_noise_scale`."""
NOISE_FIELDS_SENSOR = ("attitude_bias_sigma_deg", "baro_offset_m", "baro_drift_m_per_min",
                       "baro_noise_m")
"""SensorSpec fields (not carried by a ScenarioSpec) scaled by :func:`with_noise_scale`."""


def with_noise_scale(plan: SimulationPlan, scale: float) -> SimulationPlan:
    """``plan`` with every simulated attitude, yaw, airspeed and height error scaled by ``scale``.

    The scenario's noise fields (:data:`NOISE_FIELDS_SCENARIO`) are scaled with
    ``dataclasses.replace`` on the spec, the sensor spec's bias and baro fields
    (:data:`NOISE_FIELDS_SENSOR`) on the sensor spec, and the sensors are simulated again with the
    plan's own seed stream. Trajectory, placement and frames are unchanged (same truth). Scale 0
    is the oracle: AHRS attitude and baro height equal the truth (up to MAVLink quantisation);
    the yaw drift after GPS loss is not scaled.
    """
    if not (math.isfinite(scale) and scale >= 0.0):
        raise InputError(f"noise scale {scale} must be a number >= 0")
    if scale == 1.0:
        return plan
    spec = dataclasses.replace(plan.spec, **{f: getattr(plan.spec, f) * scale
                                             for f in NOISE_FIELDS_SCENARIO})
    sensor_spec = dataclasses.replace(sensor_spec_for(spec), **{
        f: getattr(plan.sensor_spec, f) * scale for f in NOISE_FIELDS_SENSOR})
    sensors = simulate_sensors(plan.trajectory, sensor_spec, sub_seed(spec.seed, "sensors"),
                               plan.geo_map.ltp)
    return dataclasses.replace(plan, spec=spec, sensor_spec=sensor_spec, sensors=sensors)


def with_gps_denied_from(plan: SimulationPlan, t_s: float) -> SimulationPlan:
    """``plan`` with GPS denied from ``t_s`` (the AHRS yaw starts drifting there); same seeds."""
    spec = dataclasses.replace(plan.spec, gps_denied_from_s=float(t_s))
    sensor_spec = dataclasses.replace(plan.sensor_spec, gps_denied_from_s=float(t_s))
    sensors = simulate_sensors(plan.trajectory, sensor_spec, sub_seed(spec.seed, "sensors"),
                               plan.geo_map.ltp)
    return dataclasses.replace(plan, spec=spec, sensor_spec=sensor_spec, sensors=sensors)


def with_appearance(plan: SimulationPlan, level: str) -> SimulationPlan:
    """``plan`` rendered at another appearance level (trajectory and sensors unchanged)."""
    return dataclasses.replace(plan, spec=dataclasses.replace(plan.spec, appearance=level))


# --------------------------------------------------------------------------------------------------
# Frame cases
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class FrameCase:
    """One rendered frame with the sensor inputs a localiser may use and the truth to score it.

    ``roll/pitch/yaw_rad, height_agl_m, tas_mps``: simulated AHRS / baro / airspeed at ``t_s``
    (:meth:`SensorTrack.at`). ``true_*``: the trajectory at ``t_s``. ``footprint_valid``: share
    of the true footprint on valid imagery; ``eligible`` = it is at least
    :data:`ELIGIBLE_VALID_FRACTION` (the fix-rate denominator).
    """

    index: int
    t_s: float
    image: NDArray[np.uint8]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    height_agl_m: float
    tas_mps: float
    true_north_m: float
    true_east_m: float
    true_roll_rad: float
    true_pitch_rad: float
    true_yaw_rad: float
    true_height_agl_m: float
    footprint_valid: float

    @property
    def eligible(self) -> bool:
        return self.footprint_valid >= ELIGIBLE_VALID_FRACTION

    @property
    def frame(self) -> CameraFrame:
        return CameraFrame(self.t_s, self.image, self.index)


def sensor_cases(plan: SimulationPlan, indices: Sequence[int]) -> list[FrameCase]:
    """Frame cases of ``indices`` with sensor inputs and truth but a 1×1 placeholder image."""
    idx = [int(i) for i in indices]
    if idx and (min(idx) < 0 or max(idx) >= plan.frame_t_s.size):
        raise InputError(f"scenario {plan.spec.name}: frame indices outside "
                         f"0..{plan.frame_t_s.size - 1}")
    track = SensorTrack.of(plan)
    ground = plan.geo_map.ground_elevation_amsl_m
    truth = plan.trajectory.at(plan.frame_t_s[idx])
    blank = np.zeros((1, 1), np.uint8)
    out = []
    for j, k in enumerate(idx):
        t = float(plan.frame_t_s[k])
        roll, pitch, yaw, h, tas = track.at(t, ground)
        out.append(FrameCase(k, t, blank, roll, pitch, yaw, h, tas, float(truth.north_m[j]),
                             float(truth.east_m[j]), float(truth.roll_rad[j]),
                             float(truth.pitch_rad[j]), wrap_pi(float(truth.yaw_rad[j])),
                             float(truth.height_agl_m[j]), float(plan.frame_valid[k])))
    return out


def frame_cases(plan: SimulationPlan, indices: Sequence[int],
                source: CameraSource | None = None) -> list[FrameCase]:
    """Render the frames ``indices`` of ``plan`` with their sensor inputs and truth (sorted)."""
    idx = sorted(int(i) for i in indices)
    cases = sensor_cases(plan, idx)
    if not idx:
        return cases
    wanted = set(idx)
    src = source or camera_source(plan)
    images = {}
    for lo, hi in _runs(idx):
        for k, _t, image, _valid in render_frames(plan, src, range(lo, hi + 1)):
            if k in wanted:
                images[k] = image
    return [dataclasses.replace(c, image=images[c.index]) for c in cases]


def _runs(idx: Sequence[int]) -> Iterable[tuple[int, int]]:
    """Maximal runs of consecutive integers in sorted ``idx`` as ``(first, last)``."""
    start = prev = idx[0]
    for k in idx[1:]:
        if k != prev + 1:
            yield start, prev
            start = k
        prev = k
    yield start, prev


def prior_for(case: FrameCase, north_m: float, east_m: float, sigma_m: float,
              sigma_roll_rad: float, sigma_pitch_rad: float, sigma_yaw_rad: float,
              sigma_height_m: float) -> LocalizerPrior:
    """The search prior at ``(north_m, east_m)`` (isotropic ``sigma_m``) with the frame's AHRS."""
    return LocalizerPrior(case.t_s, north_m, east_m, np.eye(2) * sigma_m**2, case.roll_rad,
                          case.pitch_rad, case.yaw_rad, case.height_agl_m, sigma_roll_rad,
                          sigma_pitch_rad, sigma_yaw_rad, sigma_height_m)


def timed_locate(locate: Callable[[CameraFrame, LocalizerPrior], VisionFix | NoFix],
                 frame: CameraFrame, prior: LocalizerPrior) -> tuple[VisionFix | NoFix, float, float]:
    """``(result, cpu_ms, wall_ms)`` of one registration (process CPU time, as the lead asks)."""
    c0, w0 = time.process_time(), time.perf_counter()
    result = locate(frame, prior)
    return result, (time.process_time() - c0) * 1e3, (time.perf_counter() - w0) * 1e3


# --------------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------------


def fmt(v: float | None, digits: int = 2) -> str:
    """A number for a table (``-`` for None / NaN)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A GitHub markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)
