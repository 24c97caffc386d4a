"""The run configuration: one TOML file, one frozen dataclass per section, every default documented.

Each field carries ``metadata={"doc": ..., "unit": ..., "min": ..., "max": ..., "choices": ...}``;
:func:`config_from_mapping` validates types, ranges and unknown keys with one-line errors, and
:func:`config_to_toml` prints the effective configuration with each field's documentation (this is
what ``fbnav config show`` prints). Sections are owned by the component that reads them; add a field
here (with its doc) rather than reading ad-hoc keys elsewhere.

Pure computation: parsing takes TOML *text* (``tomllib``); reading the file is the caller's job.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from typing import Any, get_type_hints

from fusion.errors import ConfigError


def _f(default: Any, doc: str, unit: str = "", **limits: Any) -> Any:
    """A documented dataclass field."""
    return field(default=default, metadata={"doc": doc, "unit": unit, **limits})


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """Assumed 1-sigma sensor errors, used by the filter's noise model and the localiser's covariance."""

    attitude_sigma_deg: float = _f(0.7, "AHRS roll/pitch error (noise plus slowly varying bias)", "deg", min=0.0, max=20.0)
    yaw_sigma_deg: float = _f(2.5, "AHRS yaw noise without a compass", "deg", min=0.0, max=45.0)
    heading_bias_rw_deg_per_min: float = _f(1.0, "random walk of the AHRS yaw error after GPS loss", "deg/min", min=0.0, max=60.0)
    airspeed_sigma_mps: float = _f(0.7, "airspeed sensor noise", "m/s", min=0.0, max=10.0)
    airspeed_scale_sigma: float = _f(0.05, "initial uncertainty of the airspeed scale factor", "", min=0.0, max=0.5)
    height_sigma_m: float = _f(2.0, "height above ground error (baro drift, flat-ground model)", "m", min=0.0, max=100.0)
    wind_rw_mps_per_sqrt_s: float = _f(0.05, "wind random walk floor (slow change of the mean wind); gusts add turbulence_intensity", "m/s/sqrt(s)", min=0.0, max=5.0)
    turbulence_intensity: float = _f(0.1, "gust 1-sigma per m/s of the estimated mean wind (MIL-F-8785C low altitude: 0.1 vertical, more horizontally); adds 2 (I |wind|)^2 / gust_correlation_s to the wind random walk's variance rate (docs/fusion.md)", "", min=0.0, max=1.0)
    gust_correlation_s: float = _f(10.0, "gust correlation time of that turbulence model", "s", min=0.1, max=1000.0)


@dataclass(frozen=True, slots=True)
class VisionConfig:
    """Vision localiser settings (owned by the vision issue)."""

    matcher: str = _f("robust", "registration method", choices=("robust", "paper"))
    detector: str = _f("orb", "feature detector of the robust matcher", choices=("orb", "sift"))
    max_features: int = _f(1000, "features detected per camera image (the map's density is map_features_per_cell)", "", min=50, max=20000)
    ratio_test: float = _f(0.8, "Lowe ratio for descriptor matches", "", min=0.1, max=1.0)
    ransac_threshold_px: float = _f(3.0, "RANSAC inlier threshold", "px", min=0.1, max=50.0)
    min_inliers: int = _f(12, "fewest inliers that make a fix", "", min=3, max=10000)
    pixel_sigma_px: float = _f(1.0, "feature position noise used for the fix covariance", "px", min=0.05, max=50.0)
    max_slant_range_m: float = _f(600.0, "rays hitting the ground beyond this range are invalid (horizon cut)", "m", min=10.0, max=100000.0)
    min_depression_deg: float = _f(8.0, "rays less steep than this below the horizon are invalid", "deg", min=0.5, max=89.0)
    search_sigma: float = _f(3.0, "search region half-size in prior sigmas (plus the footprint)", "sigma", min=1.0, max=10.0)
    paper_gaussian_sigma_px: float = _f(3.0, "the paper matcher's 'aggressive' Gaussian", "px", min=0.5, max=20.0)
    paper_canny_t1: float = _f(0.05, "paper Canny low threshold (fraction of max gradient, MATLAB semantics)", "", min=0.0, max=1.0)
    paper_canny_t2: float = _f(0.1, "paper Canny high threshold (fraction of max gradient)", "", min=0.0, max=1.0)
    max_raster_px: int = _f(200_000, "pixel budget of the robust matcher's rectified camera view (its ground resolution is coarsened until the view's box fits)", "px", min=10_000, max=20_000_000)
    min_valid_overlap: float = _f(0.3, "fewest share of the prior footprint on valid map imagery for a registration (else OFF_MAP / MAP_GAP)", "", min=0.0, max=1.0)
    min_keypoints: int = _f(0, "fewest keypoints in the camera view and in the map search region (0: max(3 x min_inliers, 40))", "", min=0, max=100000)
    map_features_per_cell: int = _f(1092, "map feature-grid keypoints per 256 x 256 px cell (map feature density, independent of max_features; 1092 = the density of a 1500-keypoint camera view)", "", min=50, max=20000)
    orb_levels: int = _f(1, "ORB pyramid levels (camera view and map grid; 1 avoids OpenCV's level-1 keypoint offset)", "", min=1, max=12)
    fast_threshold: int = _f(6, "ORB FAST corner threshold", "grey levels", min=1, max=100)
    orb_score: str = _f("fast", "how ORB ranks its corners (camera view and map grid): fast (FAST score; measured better localised than OpenCV's default harris) or harris", choices=("harris", "fast"))
    refine_attitude: bool = _f(True, "also solve roll, pitch and height with the AHRS/baro values as Gaussian priors (else: fixed, covariance inflated)")
    scale_by_residuals: bool = _f(True, "scale the fix covariance by the a-posteriori variance factor when above 1")
    coarser_retry: bool = _f(True, "robust matcher: when a registration finds too few inliers, try once more on a view one grid level (sqrt 2) coarser (multi-scale; costs time only on failing frames)")
    retry_ratio_test: float = _f(0.9, "robust matcher: when a registration finds too few inliers, match the same view again with this looser Lowe ratio before the coarser-view retry (0: off; costs time only on failing frames)", "", min=0.0, max=1.0)
    retry_max_ambiguity: float = _f(0.6, "robust matcher: a retry's registration is refused when an MSAC hypothesis placing the footprint more than 10 m elsewhere has more than this share of its support (looser matches make more coincidental registrations; measured on the tuning seeds, docs/results.md)", "", min=0.0, max=1.0)
    retry_prior_gate_sigma: float = _f(3.0, "robust matcher: a retry's fix is refused when it lies more than this many sigmas (2-DoF Mahalanobis with the prior's and the fix's north/east covariances; the fix's before the consistency correction widens it) from the prior position: looser matches make more coincidental registrations, and one far off the prediction corrupts the filter's wind (0: off)", "sigma", min=0.0, max=100.0)
    retry_covariance_scale: float = _f(2.0, "robust matcher: a retry's fix covariance is multiplied by this (retry fixes are less reliable than first attempts at the same appearance: the ratio of their median NEES, 2.0 on the tuning seeds at hard, docs/results.md)", "", min=1.0, max=100.0)
    equalize: str = _f("retry", "robust matcher: local contrast equalisation (OpenCV CLAHE, 8 x 8 tiles) of the rectified camera view before detection — retry: only in the retries of a frame that found too few inliers (default: free on frames that register at once), clahe: always (more accurate first fixes, ~1.6 ms a frame more), off: never (the map is never equalised)", choices=("clahe", "retry", "off"))
    clahe_clip_limit: float = _f(2.0, "CLAHE clip limit of that equalisation", "", min=0.5, max=40.0)
    coarse_features: int = _f(300, "strongest camera features in the wide (prior-gated) matching stage before the guided stage", "", min=20, max=20000)
    min_sharpness: float = _f(0.006, "frames below this blur measure that fail are reported FEATURELESS (blurred)", "", min=0.0, max=1.0)
    max_reloc_windows: int = _f(64, "relocalisation: most search windows tiling the search box (the whole map when lost)", "", min=1, max=100000)
    reloc_features: int = _f(400, "relocalisation: strongest camera features matched per window", "", min=20, max=20000)
    reloc_candidates: int = _f(12, "relocalisation: nearest map descriptors kept per camera feature over the whole search box, filtered per window (0: match every window exhaustively, ~5x slower)", "", min=0, max=1000)
    feature_index: str = _f("auto", "map feature index (fbnav map index): auto = use a valid cached index if present, require = build it when missing, off = never", choices=("auto", "require", "off"))
    feature_cache_dir: str = _f("", "folder of map feature indexes (empty: $XDG_CACHE_HOME/fbnav/feature-index, else ~/.cache/fbnav/feature-index)")
    dem: str = _f("", "terrain under the map: GeoTIFF DEM (m AMSL) or builtin:slope?.../builtin:hill?...; empty = flat; see docs/terrain.md")
    consistency: bool = _f(True, "robust matcher: inflate each fix covariance for correlated feature errors (vision/localize/consistency.py, fitted on tuning seeds only; docs/experiments.md); false: the raw solve covariance")
    residual_scale: bool = _f(True, "robust matcher, with vision.consistency: scale each fix covariance by its inliers' reprojection RMS, residual correlation c and inlier count, (rms / 5.28 px) ** 0.90 * exp(0.75 c) * (100 / min(inliers, 100)) ** 0.60 within [0.25, 10] (fitted on tuning seeds, session 8; vision/localize/consistency.py): fixes with large residuals, correlated residuals or few inliers are the overconfident ones")
    odometry: str = _f("gaps", "closed loop: frame-to-frame visual odometry (the camera's displacement between consecutive frames, tracked on the ground texture; vision/odometry.py) fused as a wind measurement so stretches without map fixes drift less — gaps: only on frames that gave no fused fix (costs time only there), always: every frame, off (docs/fusion.md)", choices=("off", "gaps", "always"))
    odometry_oblique: bool = _f(False, "visual odometry: scale its attitude-error term by (slant range / height)^2 along the optical axis over level flight's, never below 1 (in a bank the camera looks further, where a roll/pitch error moves the ground more; vision/odometry.py, docs/fusion.md)")
    slope_check: bool = _f(False, "without a DEM, test accepted fixes for a slope the flat ground model cannot explain and warn once (TerrainSlopeWarning; costs a re-solve per fix; docs/terrain.md)")


@dataclass(frozen=True, slots=True)
class GpsConfig:
    """How GPS samples are weighted and judged."""

    uere_m: float = _f(3.0, "user-equivalent range error; sigma = HDOP x UERE when h_acc is unknown", "m", min=0.1, max=100.0)
    min_fix_type: int = _f(3, "fix types below this are treated as no GPS", "", min=2, max=6)
    max_h_acc_m: float = _f(10.0, "GPS worse than this is treated as lost", "m", min=0.5, max=1000.0)
    stale_after_s: float = _f(1.0, "GPS is lost when no sample arrived for this long", "s", min=0.1, max=60.0)


@dataclass(frozen=True, slots=True)
class FilterConfig:
    """EKF settings (owned by the fusion issue)."""

    gate_sigma: float = _f(5.0, "innovation gate (Mahalanobis distance)", "sigma", min=1.0, max=100.0)
    odometry_gate_sigma: float = _f(3.0, "innovation gate of a visual-odometry displacement (vision.odometry): tracks on weak texture (a map gap's smooth render, a horizon in a steep bank) can be biased together, which their own covariance cannot show; odometry comes every frame, so a tight gate costs little (0: gate_sigma; never wider than gate_sigma)", "sigma", min=0.0, max=100.0)
    retry_gate_sigma: float = _f(3.0, "innovation gate of a vision fix the matcher found on a retry (FixQuality.attempt other than first): retries make rare false registrations with overconfident covariances, and 3 sigma keeps 98.9 % of honest 2-D fixes (0: gate_sigma; never wider than gate_sigma)", "sigma", min=0.0, max=100.0)
    initial_position_sigma_m: float = _f(10.0, "position sigma at start without GPS", "m", min=0.1, max=10000.0)
    initial_wind_sigma_mps: float = _f(5.0, "wind sigma at start", "m/s", min=0.0, max=50.0)
    initial_heading_bias_sigma_deg: float = _f(5.0, "heading-bias sigma at start", "deg", min=0.0, max=180.0)
    reset_after_rejected_s: float = _f(5.0, "reset to vision after this long of consistently rejected fixes", "s", min=0.5, max=600.0)
    lost_eph_m: float = _f(200.0, "mode LOST (and relocalisation) above this eph", "m", min=1.0, max=100000.0)
    dead_reckoning_after_s: float = _f(3.0, "mode DEAD_RECKONING when no fix was fused for this long", "s", min=0.1, max=600.0)
    input_correlation_s: float = _f(0.1, "correlation time of the airspeed and AHRS yaw input errors not in the heading-bias state (process noise 2 sigma^2 tau per second; 1 s before session 7; docs/fusion.md)", "s", min=0.01, max=60.0)
    vision_fix_correlation_s: float = _f(0.2, "correlation time of vision fix errors (overlapping frames, shared attitude error): a fix dt after the previous one has its covariance scaled by coth(dt / 2 tau); 0: fixes independent (0 before session 7, 0.4 s in session 7; the fixes' measured lag-1 autocorrelation gives 0.2 s; docs/fusion.md)", "s", min=0.0, max=600.0)
    adaptive_fix_noise: bool = _f(True, "scale each vision fix's covariance by the covariance-matching estimate from the last fused fixes' innovations against the fixes' own covariance (inflate only unless adaptive_fix_min_scale < 1; fusion/adaptive.py, docs/fusion.md)")
    adaptive_fix_window: int = _f(50, "fused vision fixes in the adaptive scale's window", "", min=2, max=100000)
    adaptive_fix_max_scale: float = _f(10.0, "largest adaptive scale of a vision fix's covariance", "", min=1.0, max=1000.0)
    adaptive_fix_min_scale: float = _f(1.0, "smallest adaptive scale of a vision fix's covariance (1: inflate only; below 1 the filter may also shrink fixes whose innovations look conservative: measured in session 8, not adopted, docs/fusion.md)", "", min=0.05, max=1.0)


@dataclass(frozen=True, slots=True)
class SmootherConfig:
    """GTSAM fixed-lag smoother (optional)."""

    enabled: bool = _f(False, "run the fixed-lag smoother instead of the EKF output")
    lag_s: float = _f(8.0, "smoother lag", "s", min=1.0, max=60.0)
    robust_kernel: str = _f("huber", "robust noise model of fix factors", choices=("huber", "cauchy", "none"))


@dataclass(frozen=True, slots=True)
class ReplayConfig:
    """Offline replay settings (owned by the logs issue)."""

    mode: str = _f("closed-loop", "search prior from the navigator or from the log's GPS", choices=("closed-loop", "open-loop"))
    processing_latency_s: float = _f(0.1, "modelled per-frame processing latency", "s", min=0.0, max=10.0)
    gps_denied_from_s: float = _f(math.inf, "ignore GPS after this time (inf: never)", "s", min=0.0)
    frame_rate_hz: float = _f(5.0, "frames per second used from the video (0: every frame)", "Hz", min=0.0, max=120.0)


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """Autopilot link settings (owned by the autopilot issue)."""

    profile: str = _f("ardupilot-gps", "how fbnav feeds the autopilot", choices=("ardupilot-gps", "ardupilot-extnav", "px4"))
    gate_m: float = _f(15.0, "send positions only while eph_m is at or below this", "m", min=0.5, max=1000.0)
    rate_hz: float = _f(5.0, "send rate", "Hz", min=1.0, max=50.0)
    no_fix_timeout_s: float = _f(10.0, "leave the gate when no fix was accepted for this long", "s", min=0.5, max=600.0)


@dataclass(frozen=True, slots=True)
class FbnavConfig:
    """The whole run configuration. ``seed`` seeds everything random in a run."""

    seed: int = _f(0, "seed of every random choice in a run", "", min=0)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    gps: GpsConfig = field(default_factory=GpsConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    link: LinkConfig = field(default_factory=LinkConfig)


def _coerce(section: str, name: str, value: Any, typ: Any, meta: dict[str, Any]) -> Any:
    where = f"config {section}.{name}" if section else f"config {name}"
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
    elif typ is float:
        if isinstance(value, str) and value.strip().lower() in ("inf", "+inf"):
            value = math.inf
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if math.isnan(value):
            raise ConfigError(f"{where}: NaN is not a valid value")
    elif typ is str and not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"{where}: {value!r} is not one of {', '.join(meta['choices'])}")
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and value < lo:
        raise ConfigError(f"{where}: {value} is below the minimum {lo}")
    if hi is not None and value > hi:
        raise ConfigError(f"{where}: {value} is above the maximum {hi}")
    return value


def _build(cls: Any, data: dict[str, Any], section: str) -> Any:
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"[{section}]" if section else "top level"
        raise ConfigError(f"config {where}: unknown key(s) {', '.join(unknown)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        typ = hints[name]
        if dataclasses.is_dataclass(typ):
            if not isinstance(value, dict):
                raise ConfigError(f"config [{name}] must be a table")
            kwargs[name] = _build(typ, value, name)
        else:
            kwargs[name] = _coerce(section, name, value, typ, dict(fields[name].metadata))
    return cls(**kwargs)


def config_from_mapping(data: dict[str, Any]) -> FbnavConfig:
    """Validate a parsed TOML mapping into an :class:`FbnavConfig` (missing keys take defaults)."""
    cfg: FbnavConfig = _build(FbnavConfig, data, "")
    if cfg.vision.paper_canny_t1 >= cfg.vision.paper_canny_t2:
        raise ConfigError("config vision.paper_canny_t1 must be below vision.paper_canny_t2")
    return cfg


def config_from_toml(text: str, source: str = "<config>") -> FbnavConfig:
    """Parse and validate TOML text; ``source`` names the file in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML ({exc})") from None
    try:
        return config_from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def override(cfg: FbnavConfig, dotted: str, value: Any) -> FbnavConfig:
    """Return ``cfg`` with one ``section.key`` (or top-level key) replaced, validated."""
    data = config_to_mapping(cfg)
    parts = dotted.split(".")
    target = data
    for p in parts[:-1]:
        if p not in target or not isinstance(target[p], dict):
            raise ConfigError(f"config: no section {p!r}")
        target = target[p]
    target[parts[-1]] = value
    return config_from_mapping(data)


def config_to_mapping(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config dataclass."""
    return {
        f.name: config_to_mapping(getattr(cfg, f.name))
        if dataclasses.is_dataclass(getattr(cfg, f.name))
        else getattr(cfg, f.name)
        for f in dataclasses.fields(cfg)
    }


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def _field_comment(f: dataclasses.Field[Any]) -> str:
    meta = f.metadata
    bits = [str(meta.get("doc", ""))]
    if meta.get("unit"):
        bits.append(f"[{meta['unit']}]")
    if "choices" in meta:
        bits.append("one of: " + ", ".join(meta["choices"]))
    return "# " + " ".join(b for b in bits if b)


def config_to_toml(cfg: FbnavConfig) -> str:
    """The effective configuration as commented TOML (``fbnav config show``); parses back equal."""
    lines = ["# fbnav effective configuration", ""]
    sections = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            sections.append((f.name, value))
        else:
            lines += [_field_comment(f), f"{f.name} = {_toml_value(value)}"]
    for name, section in sections:
        lines += ["", f"[{name}]"]
        doc = (type(section).__doc__ or "").strip().splitlines()[0]
        lines.append(f"# {doc}")
        for sf in dataclasses.fields(section):
            lines += [_field_comment(sf), f"{sf.name} = {_toml_value(getattr(section, sf.name))}"]
    return "\n".join(lines) + "\n"
