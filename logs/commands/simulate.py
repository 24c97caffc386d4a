"""``fbnav simulate``: a seeded simulated flight with ground truth (see logs/sim/simulate.py)."""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any

from fusion.errors import InputError
from logs.sim.scenario import APPEARANCE_LEVELS, PATTERNS, ScenarioSpec, load_scenario
from logs.sim.simulate import simulate


def parse_pair(text: str, flag: str) -> tuple[float, float]:
    """``"N,E"`` -> two finite floats, or a one-line InputError naming the flag."""
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise InputError(f"{flag} expects two numbers as N,E (got {text!r})") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise InputError(f"{flag} values must be finite (got {text!r})")
    return a, b


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """The simulator's flags (shared by ``simulate`` and ``demo``); unset flags keep the scenario's."""
    p.add_argument("--scenario", help="scenario TOML to start from (bench/scenarios/*.toml)")
    p.add_argument("--map", help="reference map: tiles CSV, image+JSON, GeoTIFF or builtin:procedural")
    p.add_argument("--camera-map", help="a second map used as the camera's texture source")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--flight", help="real tlog whose trajectory is flown")
    src.add_argument("--pattern", choices=PATTERNS, help="synthetic pattern")
    p.add_argument("--duration", type=float, help="pattern duration, s")
    p.add_argument("--seed", type=int, help="master seed")
    p.add_argument("--agl", type=float, help="mean height above ground, m")
    p.add_argument("--flatten-altitude", action="store_true", default=None,
                   help="fly a real log at constant height")
    p.add_argument("--camera", help="camera TOML (default 640x480, 60 deg HFOV, 45 deg tilt)")
    p.add_argument("--wind", help="wind N,E in m/s: the air-mass velocity (direction it blows towards)")
    p.add_argument("--gusts", type=float, help="gust 1-sigma, m/s")
    p.add_argument("--appearance", choices=APPEARANCE_LEVELS, help="camera vs map appearance change")
    p.add_argument("--gps-denied-from", type=float, help="GPS denied from this time, s")
    p.add_argument("--frame-rate", type=float, help="camera frame rate, Hz")
    p.add_argument("--attitude-noise-deg", type=float, help="AHRS roll/pitch noise 1-sigma, deg")
    p.add_argument("--yaw-noise-deg", type=float, help="AHRS yaw noise 1-sigma, deg")
    p.add_argument("--yaw-drift-deg-per-min", type=float, help="AHRS yaw random walk after GPS loss")
    p.add_argument("--airspeed-noise-mps", type=float, help="airspeed noise 1-sigma, m/s")
    p.add_argument("--video-offset", type=float,
                   help="simulated camera clock minus autopilot clock, s (unknown to replay)")


_FLAG_TO_FIELD = {
    "map": "map", "camera_map": "camera_map", "flight": "flight", "pattern": "pattern",
    "duration": "duration_s", "seed": "seed", "agl": "agl_m", "flatten_altitude": "flatten_altitude",
    "camera": "camera", "gusts": "gust_sigma_mps", "appearance": "appearance",
    "gps_denied_from": "gps_denied_from_s", "frame_rate": "frame_rate_hz",
    "attitude_noise_deg": "attitude_noise_deg", "yaw_noise_deg": "yaw_noise_deg",
    "yaw_drift_deg_per_min": "yaw_drift_deg_per_min", "airspeed_noise_mps": "airspeed_noise_mps",
    "video_offset": "video_clock_offset_s", "dem": "dem",
}


def spec_from_args(args: argparse.Namespace, base: ScenarioSpec | None = None) -> ScenarioSpec:
    """The scenario given by ``--scenario`` (or ``base``) with every explicitly set flag applied."""
    spec = load_scenario(args.scenario) if args.scenario else (base or ScenarioSpec())
    changes: dict[str, Any] = {}
    for flag, name in _FLAG_TO_FIELD.items():
        value = getattr(args, flag, None)
        if value is not None:
            changes[name] = value
    if getattr(args, "pattern", None) is not None:
        changes["flight"] = None  # an explicit pattern replaces the scenario's real flight
    if getattr(args, "wind", None):
        changes["wind_n_mps"], changes["wind_e_mps"] = parse_pair(args.wind, "--wind")
    if changes and "name" not in changes and not args.scenario:
        changes["name"] = "custom"
    return dataclasses.replace(spec, **changes)


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("simulate", help="simulate a flight with ground truth, telemetry and video")
    add_scenario_arguments(p)
    p.add_argument("--dem", metavar="SPEC", help="terrain the camera sees (ScenarioSpec.dem): "
                   "GeoTIFF DEM or builtin:slope?.../builtin:hill?... (docs/terrain.md)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-video", action="store_true", help="skip rendering the camera video")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    spec = spec_from_args(args)
    if spec.flight is None and args.scenario is None and args.pattern is None:
        raise InputError("simulate needs --scenario, --flight TLOG or --pattern NAME")
    plan, out = simulate(spec, args.out, progress=not args.quiet, video=not args.no_video)
    print(f"scenario {spec.name}: {plan.frame_t_s.size} frames over {plan.trajectory.duration_s:.1f} s, "
          f"path {plan.trajectory.path_length_m():.0f} m")
    print(f"placement: rotation {math.degrees(plan.placement.rotation_rad):.1f} deg, offset "
          f"({plan.placement.north_m:.1f}, {plan.placement.east_m:.1f}) m; frames with >= 80 % "
          f"valid footprint: {100 * plan.usable_fraction:.1f} %"
          + ("" if plan.usable_fraction >= 0.9 else "  (below the 90 % usable rule)"))
    print(f"written to {out}")
    return 0
