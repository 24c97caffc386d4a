"""Simulation scenarios: every parameter and seed of one simulated flight, from TOML or the CLI.

A scenario file (``bench/scenarios/*.toml``) holds the keys of :class:`ScenarioSpec`. Paths are
resolved relative to the scenario file, except those starting with ``shared:``, which name a file
under the real-data folder ``../shared/data`` beside the repository (override with the environment
variable ``FBNAV_SHARED_DATA``). ``map = "builtin:procedural"`` is the built-in procedural map.
``dem`` names the terrain under the map (a GeoTIFF DEM or a ``builtin:slope?...`` /
``builtin:hill?...`` spec, ``docs/terrain.md``); with a DEM, ``agl_m`` is the height above the
map's **reference** elevation (``ground_elevation_amsl_m``), not above the local ground.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fusion.errors import ConfigError, InputError

APPEARANCE_LEVELS = ("same", "mild", "perturbed", "hard")
PATTERNS = ("racetrack", "lawnmower", "orbit")
REPO_ROOT = Path(__file__).resolve().parents[2]


def shared_data_dir() -> Path:
    """The real-data folder: ``$FBNAV_SHARED_DATA`` or ``../shared/data`` beside the repository."""
    env = os.environ.get("FBNAV_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


def resolve_path(value: str, base_dir: Path | None) -> str:
    """Resolve a scenario path (``shared:``, ``builtin:``, absolute, or relative to ``base_dir``)."""
    if value.startswith("builtin:"):
        return value
    if value.startswith("shared:"):
        return str(shared_data_dir() / value.removeprefix("shared:"))
    p = Path(value).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    return str(p)


def _f(default: Any, doc: str) -> Any:
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True, slots=True)
class ScenarioSpec:
    """One simulated flight. Units in the names; wind is the air-mass velocity (blowing towards)."""

    name: str = _f("custom", "scenario name")
    map: str = _f("builtin:procedural", "reference map (tiles CSV, image+JSON, GeoTIFF, builtin:procedural)")
    camera_map: str | None = _f(None, "optional second map used as the camera's texture source")
    dem: str | None = _f(None, "terrain under the map: GeoTIFF DEM (m AMSL), builtin:slope?... or "
                               "builtin:hill?... (docs/terrain.md); None: flat ground")
    flight: str | None = _f(None, "real tlog whose trajectory is flown (instead of a pattern)")
    pattern: str = _f("racetrack", "synthetic pattern when no flight is given: racetrack, lawnmower, orbit")
    duration_s: float = _f(120.0, "pattern duration (a real flight is used whole unless max_duration_s)")
    max_duration_s: float = _f(math.inf, "truncate a real flight to this length")
    seed: int = _f(0, "master seed; every noise source derives its own stream from it")
    agl_m: float = _f(100.0, "mean height above ground")
    flatten_altitude: bool = _f(False, "fly a real log at constant height instead of its profile")
    camera: str | None = _f(None, "camera TOML (default: 640x480, 60 deg HFOV, 45 deg tilt)")
    wind_n_mps: float = _f(0.0, "wind north (air-mass velocity)")
    wind_e_mps: float = _f(0.0, "wind east (air-mass velocity)")
    gust_sigma_mps: float = _f(0.0, "gust 1-sigma on top of the mean wind")
    airspeed_mps: float = _f(20.0, "pattern true airspeed")
    bank_deg: float = _f(30.0, "pattern bank limit (coordinated turns)")
    leg_length_m: float = _f(350.0, "racetrack / lawnmower leg length over the ground")
    spacing_m: float = _f(150.0, "racetrack / lawnmower leg spacing over the ground")
    n_legs: int = _f(4, "lawnmower legs per sweep (even)")
    l1_m: float = _f(60.0, "L1 guidance look-ahead of the simulated autopilot")
    turbulence_deg: float = _f(0.0, "pattern attitude turbulence 1-sigma")
    appearance: str = _f("perturbed", "camera vs reference appearance change: same, mild, perturbed, hard")
    gps_denied_from_s: float = _f(math.inf, "GPS denied from this time (inf: never)")
    frame_rate_hz: float = _f(5.0, "camera frame rate")
    attitude_noise_deg: float = _f(0.5, "AHRS roll/pitch noise 1-sigma")
    yaw_noise_deg: float = _f(2.0, "AHRS yaw noise 1-sigma (no compass)")
    yaw_drift_deg_per_min: float = _f(2.0, "AHRS yaw random walk after GPS loss")
    airspeed_noise_mps: float = _f(0.5, "airspeed noise 1-sigma")
    airspeed_scale: float = _f(1.03, "airspeed scale error (reported = true EAS x scale)")
    video_clock_offset_s: float = _f(0.0, "camera clock minus autopilot clock (unknown to replay)")
    telemetry_latency_s: float = _f(0.05, "mean radio latency on telemetry receive stamps")
    mount_tilt_error_deg: float = _f(0.0, "true camera tilt minus camera.toml's (unknown to replay)")
    mount_roll_error_deg: float = _f(0.0, "true camera mount roll minus camera.toml's")
    mount_yaw_error_deg: float = _f(0.0, "true camera mount yaw minus camera.toml's")
    focal_scale_error: float = _f(1.0, "true focal length / camera.toml's focal length")

    def __post_init__(self) -> None:
        if self.appearance not in APPEARANCE_LEVELS:
            raise ConfigError(f"scenario {self.name}: appearance {self.appearance!r} is not one of "
                              + ", ".join(APPEARANCE_LEVELS))
        if self.flight is None and self.pattern not in PATTERNS:
            raise ConfigError(f"scenario {self.name}: pattern {self.pattern!r} is not one of "
                              + ", ".join(PATTERNS))
        checks = {
            "duration_s": self.duration_s > 0, "agl_m": self.agl_m > 0,
            "frame_rate_hz": 0 < self.frame_rate_hz <= 60, "airspeed_mps": 5 <= self.airspeed_mps <= 80,
            "bank_deg": 0 < self.bank_deg < 70, "attitude_noise_deg": self.attitude_noise_deg >= 0,
            "leg_length_m": self.leg_length_m > 0, "spacing_m": self.spacing_m > 0,
            "n_legs": self.n_legs >= 2 and self.n_legs % 2 == 0, "l1_m": self.l1_m > 0,
            "yaw_noise_deg": self.yaw_noise_deg >= 0, "airspeed_noise_mps": self.airspeed_noise_mps >= 0,
            "airspeed_scale": 0.5 < self.airspeed_scale < 1.5, "seed": self.seed >= 0,
            "gust_sigma_mps": self.gust_sigma_mps >= 0, "gps_denied_from_s": self.gps_denied_from_s >= 0,
            "telemetry_latency_s": self.telemetry_latency_s >= 0,
            "mount_tilt_error_deg": abs(self.mount_tilt_error_deg) <= 20,
            "mount_roll_error_deg": abs(self.mount_roll_error_deg) <= 20,
            "mount_yaw_error_deg": abs(self.mount_yaw_error_deg) <= 20,
            "focal_scale_error": 0.8 <= self.focal_scale_error <= 1.25,
        }
        for key, ok in checks.items():
            value = getattr(self, key)
            if not ok or (isinstance(value, float) and math.isnan(value)):
                raise ConfigError(f"scenario {self.name}: {key} = {value} is out of range")

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def scenario_from_mapping(data: dict[str, Any], base_dir: Path | None, source: str) -> ScenarioSpec:
    """Validate a mapping into a :class:`ScenarioSpec`, resolving its paths."""
    names = {f.name: f for f in dataclasses.fields(ScenarioSpec)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{source}: unknown scenario key(s) {', '.join(unknown)}")
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        default = names[key].default
        if key in ("map", "camera_map", "flight", "camera", "dem") and value is not None:
            if not isinstance(value, str):
                raise ConfigError(f"{source}: {key} must be a path string")
            value = resolve_path(value, base_dir)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{source}: {key} must be true/false")
        elif isinstance(default, float):
            if isinstance(value, str) and value.lower() == "inf":
                value = math.inf
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{source}: {key} must be a number, got {value!r}")
            value = float(value)
        elif isinstance(default, int) and (isinstance(value, bool) or not isinstance(value, int)):
            raise ConfigError(f"{source}: {key} must be an integer, got {value!r}")
        kwargs[key] = value
    if "name" not in kwargs:
        kwargs["name"] = Path(source).stem
    try:
        return ScenarioSpec(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_scenario(path: str | Path) -> ScenarioSpec:
    """Read a scenario TOML file; one-line errors for missing or malformed files."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"{p}: cannot read scenario ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    return scenario_from_mapping(data, p.parent, str(p))


def benchmark_scenarios() -> dict[str, Path]:
    """The committed benchmark scenarios by name (``bench/scenarios/*.toml``)."""
    folder = REPO_ROOT / "bench" / "scenarios"
    return {p.stem: p for p in sorted(folder.glob("*.toml"))}
