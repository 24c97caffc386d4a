"""``fbnav simulate``: one seeded simulated flight with ground truth, written as a scenario folder.

The work is split so that each stage is a pure function of its inputs (and therefore testable and
mappable over seeds by a distributed engine):

1. :func:`plan_simulation` — map, camera, trajectory (pattern or real log), placement on the map,
   sensors, frame times, per-frame footprint validity (truth). No files written.
2. :func:`render_frames` — a generator of camera frames along the **true** pose, rendered by the
   independent ray caster (:mod:`vision.simcam`) over a copy of the map with appearance change.
3. :func:`write_scenario` — the output folder:

   - ``telemetry.tlog``: MAVLink 2 telemetry as an ArduPilot ground station records it;
   - ``video.mp4`` (OpenCV ``mp4v``) + ``frames.csv`` (``frame_index,t_s``; ``t_s`` is the capture
     time as the camera's clock stamps it, i.e. the true autopilot time plus the scenario's
     ``video_clock_offset_s``, which replay does not know);
   - ``camera.toml``; ``truth.csv`` (one row per frame, columns in :data:`TRUTH_COLUMNS`);
   - ``scenario.json``: every parameter, seed, the placement and the usable-footprint figures.

Seeds: every random stage draws from its own stream derived from the master seed and the stage
name (:func:`sub_seed`), so changing one noise level never changes another stage's draws.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import platform
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from fusion.errors import InputError
from fusion.rotations import nav_R_body_from_euler
from logs.flight_log import read_flight_log
from logs.sim.guidance import guided
from logs.sim.placement import USABLE_VALID_FRACTION, Placement, place_on_map
from logs.sim.scenario import ScenarioSpec
from logs.sim.sensors import SensorSpec, SimulatedSensors, simulate_sensors
from logs.sim.trajectory import Trajectory, TruthState, from_log, synthetic
from logs.tlog_writer import write_tlog
from vision.camera import CameraModel, load_camera
from vision.maps import GeoMap, load_map
from vision.simcam import CameraSource, SimulatedCamera, blur_from_motion
from vision.terrain import Terrain, load_terrain

TRUTH_COLUMNS = (
    "t_s", "lat_deg", "lon_deg", "alt_amsl_m", "height_agl_m", "north_m", "east_m", "roll_deg",
    "pitch_deg", "yaw_deg", "airspeed_true_mps", "wind_n_mps", "wind_e_mps", "footprint_valid",
)
EXPOSURE_S = {"same": 0.0, "mild": 0.002, "perturbed": 0.004, "hard": 0.008}
"""Exposure time per appearance level, which sets the motion-blur length."""
SOURCE_MARGIN_M = 450.0
"""Camera-texture margin around the track (covers the footprint at the default horizon cut)."""


def sub_seed(seed: int, stage: str) -> int:
    """A 32-bit seed for one stage, derived from the master seed and the stage's name."""
    digest = hashlib.sha256(f"fbnav:{int(seed)}:{stage}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


@dataclass(frozen=True, slots=True, eq=False)
class SimulationPlan:
    """Everything of a simulated flight except the rendered pixels."""

    spec: ScenarioSpec
    geo_map: GeoMap
    camera_map: GeoMap | None
    camera: CameraModel  # what camera.toml says (nominal mount)
    trajectory: Trajectory
    placement: Placement
    sensor_spec: SensorSpec
    sensors: SimulatedSensors
    frame_t_s: NDArray[np.float64]
    frame_valid: NDArray[np.float64]
    true_camera: CameraModel  # the camera that takes the pictures (mount/focal errors applied)
    terrain: Terrain | None = None  # the scenario's DEM (None: flat ground at the map elevation)

    @property
    def usable_fraction(self) -> float:
        """Share of frames with at least 80 % of the true footprint on valid imagery."""
        return float(np.mean(self.frame_valid >= USABLE_VALID_FRACTION))


def _trajectory(spec: ScenarioSpec, ground_elevation_amsl_m: float) -> Trajectory:
    wind = (spec.wind_n_mps, spec.wind_e_mps)
    if spec.flight is not None:
        log = read_flight_log(spec.flight, require=("ATTITUDE", "VFR_HUD"))
        t_end = None
        if math.isfinite(spec.max_duration_s):
            t_end = log.attitude[0].t_s + spec.max_duration_s
        return from_log(
            log, wind, spec.gust_sigma_mps, sub_seed(spec.seed, "trajectory"),
            height_agl_m=spec.agl_m, flatten=spec.flatten_altitude,
            ground_elevation_amsl_m=ground_elevation_amsl_m, t_end_s=t_end,
        )
    if spec.pattern in ("racetrack", "lawnmower"):
        return guided(
            spec.pattern, spec.duration_s, airspeed_mps=spec.airspeed_mps, height_agl_m=spec.agl_m,
            ground_elevation_amsl_m=ground_elevation_amsl_m, bank_deg=spec.bank_deg,
            wind_ne_mps=wind, gust_sigma_mps=spec.gust_sigma_mps, turbulence_deg=spec.turbulence_deg,
            leg_length_m=spec.leg_length_m, spacing_m=spec.spacing_m, n_legs=spec.n_legs,
            seed=sub_seed(spec.seed, "trajectory"), l1_m=spec.l1_m,
        )
    return synthetic(  # orbit: a constant-bank turn in the air mass
        spec.pattern,  # type: ignore[arg-type]
        spec.duration_s, airspeed_mps=spec.airspeed_mps, height_agl_m=spec.agl_m,
        ground_elevation_amsl_m=ground_elevation_amsl_m, bank_deg=spec.bank_deg,
        wind_ne_mps=wind, gust_sigma_mps=spec.gust_sigma_mps, turbulence_deg=spec.turbulence_deg,
        seed=sub_seed(spec.seed, "trajectory"),
    )


def sensor_spec_for(spec: ScenarioSpec) -> SensorSpec:
    """The simulated autopilot's sensor errors for a scenario (other fields keep their defaults)."""
    return SensorSpec(
        attitude_noise_deg=spec.attitude_noise_deg,
        yaw_noise_deg=spec.yaw_noise_deg,
        yaw_drift_deg_per_min=spec.yaw_drift_deg_per_min,
        airspeed_noise_mps=spec.airspeed_noise_mps,
        airspeed_scale=spec.airspeed_scale,
        gps_denied_from_s=spec.gps_denied_from_s,
        telemetry_latency_s=spec.telemetry_latency_s,
        telemetry_jitter_s=min(0.02, spec.telemetry_latency_s),
        video_clock_offset_s=spec.video_clock_offset_s,
    )


def plan_simulation(spec: ScenarioSpec) -> SimulationPlan:
    """Load inputs, build and place the trajectory, simulate the sensors (no pixels, no files)."""
    geo_map = load_map(spec.map)
    camera_map = load_map(spec.camera_map) if spec.camera_map else None
    camera = load_camera(spec.camera) if spec.camera else CameraModel.default()
    traj = _trajectory(spec, geo_map.ground_elevation_amsl_m)
    placement = place_on_map(traj, geo_map, camera, frame_rate_hz=min(spec.frame_rate_hz, traj.rate_hz))
    traj = placement.apply(traj)
    sensor_spec = sensor_spec_for(spec)
    sensors = simulate_sensors(traj, sensor_spec, sub_seed(spec.seed, "sensors"), geo_map.ltp)
    # placement already scored every frame's true footprint (footprint_valid_fraction, same cut)
    frame_t = np.asarray(placement.frame_t_s, dtype=float)
    valid = np.asarray(placement.per_frame_valid, dtype=float)
    terrain = load_terrain(spec.dem, geo_map) if spec.dem else None
    if terrain is not None:
        check_terrain_clearance(spec, traj, terrain)
    return SimulationPlan(spec, geo_map, camera_map, camera, traj, placement, sensor_spec, sensors,
                          frame_t, valid, true_camera_for(spec, camera), terrain)


MIN_TERRAIN_CLEARANCE_M = 10.0
"""Refuse a DEM scenario whose track comes closer than this to the ground (or leaves the DEM)."""


def terrain_clearance_m(traj: Trajectory | TruthState, terrain: Terrain) -> NDArray[np.float64]:
    """Height of the trajectory above the terrain at every truth sample (m; NaN off the DEM).

    The trajectory's ``height_agl_m`` is above the map's reference elevation (its AMSL altitude
    minus ``ground_elevation_amsl_m``), so the clearance is that minus the terrain's height above
    the reference.
    """
    return np.asarray(traj.height_agl_m - terrain.height_above_reference_m(traj.north_m,
                                                                           traj.east_m))


def check_terrain_clearance(spec: ScenarioSpec, traj: Trajectory, terrain: Terrain) -> None:
    """One-line InputError when the placed track leaves the DEM or flies too close to the ground."""
    clear = terrain_clearance_m(traj, terrain)
    if not np.all(np.isfinite(clear)):
        k = int(np.flatnonzero(~np.isfinite(clear))[0])
        raise InputError(f"scenario {spec.name}: the track leaves the DEM {spec.dem} at "
                         f"t = {traj.t_s[k]:.1f} s")
    k = int(np.argmin(clear))
    if clear[k] < MIN_TERRAIN_CLEARANCE_M:
        raise InputError(f"scenario {spec.name}: the track is {clear[k]:.1f} m above the terrain "
                         f"at t = {traj.t_s[k]:.1f} s (< {MIN_TERRAIN_CLEARANCE_M:.0f} m); raise "
                         "agl_m (it is above the map's reference elevation) or flatten the DEM")


def true_camera_for(spec: ScenarioSpec, camera: CameraModel) -> CameraModel:
    """The camera as actually mounted: ``camera`` with the scenario's mount and focal errors added.

    ``camera.toml`` holds the nominal camera (what the user believes); frames are rendered with this
    one, so a calibration can be tested against a known answer.
    """
    return dataclasses.replace(
        camera,
        tilt_down_deg=camera.tilt_down_deg + spec.mount_tilt_error_deg,
        mount_roll_deg=camera.mount_roll_deg + spec.mount_roll_error_deg,
        mount_yaw_deg=camera.mount_yaw_deg + spec.mount_yaw_error_deg,
        fx=camera.fx * spec.focal_scale_error, fy=camera.fy * spec.focal_scale_error,
    )


def camera_source(plan: SimulationPlan) -> CameraSource:
    """The camera's ground texture around the track (appearance change applied, seeded)."""
    traj = plan.trajectory
    n0, n1, e0, e1 = plan.geo_map.bounds_ne
    area = (
        max(n0, float(traj.north_m.min()) - SOURCE_MARGIN_M),
        min(n1, float(traj.north_m.max()) + SOURCE_MARGIN_M),
        max(e0, float(traj.east_m.min()) - SOURCE_MARGIN_M),
        min(e1, float(traj.east_m.max()) + SOURCE_MARGIN_M),
    )
    return CameraSource.build(plan.geo_map, plan.spec.appearance, sub_seed(plan.spec.seed, "scene"),
                              area_ne=area, camera_map=plan.camera_map)


def render_frames(
    plan: SimulationPlan, source: CameraSource | None = None, indices: range | None = None
) -> Iterator[tuple[int, float, NDArray[np.uint8], NDArray[np.bool_]]]:
    """Yield ``(frame_index, true_capture_t_s, image_bgr, valid_mask)`` along the true pose."""
    cv2.setNumThreads(1)
    cv2.setRNGSeed(sub_seed(plan.spec.seed, "cv2") & 0x7FFFFFFF)
    source = source or camera_source(plan)
    simcam = SimulatedCamera(plan.true_camera, source, terrain=plan.terrain)
    traj = plan.trajectory
    exposure = EXPOSURE_S[plan.spec.appearance]
    dt = 1.0 / traj.rate_hz
    for k in indices if indices is not None else range(plan.frame_t_s.size):
        t = float(plan.frame_t_s[k])
        s = traj.at(np.array([t, t + dt]))
        R = nav_R_body_from_euler(float(s.roll_rad[0]), float(s.pitch_rad[0]), float(s.yaw_rad[0]))
        pos = (float(s.north_m[0]), float(s.east_m[0]))
        h = float(s.height_agl_m[0])
        blur_px, blur_angle = 0.0, 0.0
        if exposure > 0:
            vel = [(s.north_m[1] - s.north_m[0]) / dt, (s.east_m[1] - s.east_m[0]) / dt,
                   -(s.height_agl_m[1] - s.height_agl_m[0]) / dt]
            R1 = nav_R_body_from_euler(float(s.roll_rad[1]), float(s.pitch_rad[1]), float(s.yaw_rad[1]))
            rates = _body_rates(R, R1, dt)
            h_blur = h if plan.terrain is None else max(float(terrain_clearance_m(
                traj.at(np.array([t])), plan.terrain)[0]), 1.0)  # nadir clearance
            blur_px, blur_angle = blur_from_motion(plan.true_camera, R, h_blur, vel, rates,
                                                   exposure)
        rng = np.random.default_rng(np.random.SeedSequence([sub_seed(plan.spec.seed, "frames"), k]))
        image, valid = simcam.render(R, pos, h, rng, blur_px=blur_px, blur_angle_rad=blur_angle)
        yield k, t, image, valid


def _body_rates(R0: NDArray[np.float64], R1: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
    """Body angular rates (p, q, r) rad/s turning ``R0`` into ``R1`` over ``dt``."""
    dR = R0.T @ R1
    rvec, _ = cv2.Rodrigues(dR)
    return np.asarray(rvec, dtype=float).ravel() / dt


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("fbnav", "numpy", "opencv-python-headless", "pymavlink", "pymap3d"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def scenario_record(plan: SimulationPlan, n_frames: int) -> dict[str, Any]:
    """The ``scenario.json`` content: parameters, seeds, placement, usable-footprint figures."""
    spec = plan.spec
    sensor = {k: getattr(plan.sensor_spec, k) for k in plan.sensor_spec.__dataclass_fields__}
    return {
        "fbnav_scenario_version": 1,
        "spec": {k: (None if isinstance(v, float) and math.isinf(v) else v)
                 for k, v in spec.to_dict().items()},
        "seeds": {stage: sub_seed(spec.seed, stage)
                  for stage in ("trajectory", "sensors", "scene", "frames", "cv2")},
        "sensor_spec": {k: (None if isinstance(v, float) and math.isinf(v) else v)
                        for k, v in sensor.items()},
        "map": {"source": plan.geo_map.source, "origin_lat_deg": plan.geo_map.ltp.lat0_deg,
                "origin_lon_deg": plan.geo_map.ltp.lon0_deg,
                "ground_elevation_amsl_m": plan.geo_map.ground_elevation_amsl_m},
        "trajectory": {"source": plan.trajectory.source, "duration_s": plan.trajectory.duration_s,
                       "path_length_m": plan.trajectory.path_length_m()},
        "placement": {"rotation_deg": math.degrees(plan.placement.rotation_rad),
                      "north_m": plan.placement.north_m, "east_m": plan.placement.east_m,
                      "valid_fraction_mean": float(np.mean(plan.frame_valid))},
        "terrain": None if plan.terrain is None else _terrain_record(plan),
        "frames": n_frames,
        "usable_footprint_rule": {"frame_valid_at_least": USABLE_VALID_FRACTION,
                                  "usable_fraction": plan.usable_fraction,
                                  "usable": plan.usable_fraction >= 0.9},
        "versions": _versions(),
    }


def _terrain_record(plan: SimulationPlan) -> dict[str, Any]:
    """The DEM and the track's clearance above it (``scenario.json``; truth.csv is unchanged)."""
    assert plan.terrain is not None
    clear = terrain_clearance_m(plan.trajectory.at(plan.frame_t_s), plan.terrain)
    return {"dem": plan.spec.dem, "model": plan.terrain.name,
            "reference_amsl_m": plan.terrain.reference_amsl_m,
            "max_grade": plan.terrain.max_grade,
            "height_agl_m_is_above": "the map's reference elevation (ground_elevation_amsl_m)",
            "clearance_m": {"min": float(np.min(clear)), "mean": float(np.mean(clear)),
                            "max": float(np.max(clear))}}


def _write_truth(path: Path, plan: SimulationPlan) -> None:
    truth = plan.trajectory.at(plan.frame_t_s)
    lat, lon, _ = plan.geo_map.ltp.geodetic_from_ned(truth.north_m, truth.east_m)
    cols = {
        "t_s": plan.frame_t_s, "lat_deg": lat, "lon_deg": lon, "alt_amsl_m": truth.alt_amsl_m,
        "height_agl_m": truth.height_agl_m, "north_m": truth.north_m, "east_m": truth.east_m,
        "roll_deg": np.degrees(truth.roll_rad), "pitch_deg": np.degrees(truth.pitch_rad),
        "yaw_deg": np.degrees((truth.yaw_rad + math.pi) % (2 * math.pi) - math.pi),
        "airspeed_true_mps": truth.tas_mps, "wind_n_mps": truth.wind_n_mps,
        "wind_e_mps": truth.wind_e_mps, "footprint_valid": plan.frame_valid,
    }
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRUTH_COLUMNS)
        for i in range(plan.frame_t_s.size):
            w.writerow([f"{cols[c][i]:.9f}" if c in ("lat_deg", "lon_deg") else f"{cols[c][i]:.6f}"
                        for c in TRUTH_COLUMNS])


def write_scenario(plan: SimulationPlan, out_dir: str | Path, progress: bool = True,
                   video: bool = True, source: CameraSource | None = None) -> Path:
    """Write the scenario folder (see the module docstring); returns its path.

    Files are written under temporary names and renamed when complete, so an interrupted run never
    leaves a truncated file under a final name.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot create output folder ({exc.strerror})") from None
    write_tlog(out / "telemetry.tlog", plan.sensors, plan.geo_map.ltp)
    (out / "camera.toml").write_text(plan.camera.to_toml(), encoding="utf-8")
    _write_truth(out / "truth.csv", plan)
    n_frames = 0
    if video:
        n_frames = _write_video(plan, out, progress, source)
    record = scenario_record(plan, n_frames)
    (out / "scenario.json").write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    return out


def _write_video(plan: SimulationPlan, out: Path, progress: bool,
                 source: CameraSource | None) -> int:
    cam = plan.camera
    fd, tmp_video = tempfile.mkstemp(suffix=".mp4", dir=out, prefix=".video-")
    os.close(fd)
    writer = cv2.VideoWriter(tmp_video, cv2.VideoWriter.fourcc(*"mp4v"), plan.spec.frame_rate_hz,
                             (cam.width, cam.height))
    if not writer.isOpened():
        os.unlink(tmp_video)
        raise InputError(f"{out}: OpenCV cannot write mp4v video here")
    offset = plan.spec.video_clock_offset_s
    rows: list[tuple[int, float]] = []
    try:
        frames = render_frames(plan, source)
        bar = tqdm(frames, total=plan.frame_t_s.size, desc="rendering frames", unit="frame",
                   disable=not progress)
        for k, t, image, _valid in bar:
            writer.write(image)
            rows.append((k, t + offset))
    finally:
        writer.release()
    os.replace(tmp_video, out / "video.mp4")
    with (out / "frames.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame_index", "t_s"])
        w.writerows((k, f"{t:.6f}") for k, t in rows)
    return len(rows)


def simulate(spec: ScenarioSpec, out_dir: str | Path, progress: bool = True,
             video: bool = True) -> tuple[SimulationPlan, Path]:
    """Plan and write one simulated flight; returns the plan and the output folder."""
    plan = plan_simulation(spec)
    return plan, write_scenario(plan, out_dir, progress=progress, video=video)

