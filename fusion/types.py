"""Shared sample, fix and solution types (the contracts of every fbnav component).

All are frozen, slotted dataclasses. Times ``t_s`` are seconds on the **autopilot's time base**
(boot time, see ``docs/conventions.md``). Angles are radians unless a field name ends in ``_deg``.
Positions are metres in the map's local NED frame (``north_m``, ``east_m``); velocities m/s.
Matrices are numpy arrays made read-only on construction, so a sample cannot change after it was
validated.

Construction validates: NaN/inf or out-of-range values raise :class:`InvalidSampleError` with a
one-line message, so a bad sample never reaches an estimator.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.errors import InvalidSampleError

FloatArray = NDArray[np.float64]


def horizontal_sigma_m(cov_ne: FloatArray) -> float:
    """1-sigma horizontal accuracy of a N/E covariance: sqrt of its largest eigenvalue (metres).

    This is the ``eph_m`` convention of fbnav (``docs/conventions.md``): the standard deviation
    along the least certain horizontal axis, never smaller than either per-axis sigma.
    """
    a, b, d = float(cov_ne[0, 0]), float(cov_ne[0, 1]), float(cov_ne[1, 1])
    half_tr = 0.5 * (a + d)
    return math.sqrt(max(half_tr + math.sqrt(max(0.25 * (a - d) ** 2 + b * b, 0.0)), 0.0))


def _check_finite(kind: str, **values: float | None) -> None:
    for name, value in values.items():
        if value is not None and not math.isfinite(value):
            raise InvalidSampleError(f"{kind}: {name} is {value} (must be finite)")


def frozen_covariance(kind: str, name: str, value: Any, shape: tuple[int, int]) -> FloatArray:
    """Copy ``value`` into a read-only symmetric positive-definite matrix or raise InvalidSampleError."""
    m = np.array(value, dtype=float, copy=True)
    if m.shape != shape:
        raise InvalidSampleError(f"{kind}: {name} has shape {m.shape}, expected {shape}")
    if not np.isfinite(m).all():
        raise InvalidSampleError(f"{kind}: {name} contains NaN or inf")
    # symmetric to within rtol 1e-9 / atol 1e-12 of the largest entry (np.allclose's rule, cheaper)
    if np.abs(m - m.T).max() > 1e-12 + 1e-9 * np.abs(m).max():
        raise InvalidSampleError(f"{kind}: {name} is not symmetric")
    m = 0.5 * (m + m.T)
    if not _positive_definite(m):
        raise InvalidSampleError(f"{kind}: {name} is not positive definite")
    m.setflags(write=False)
    return m


def _positive_definite(m: FloatArray) -> bool:
    """Sylvester's criterion (all leading principal minors > 0) for 1x1..3x3, else Cholesky."""
    n = m.shape[0]
    if n > 3:
        try:
            np.linalg.cholesky(m)
        except np.linalg.LinAlgError:
            return False
        return True
    a = m.tolist()
    if a[0][0] <= 0.0:
        return False
    if n == 1:
        return True
    det2 = a[0][0] * a[1][1] - a[0][1] * a[1][0]
    if det2 <= 0.0:
        return False
    if n == 2:
        return True
    return float(np.linalg.det(m)) > 0.0


# --------------------------------------------------------------------------------------------------
# Sensor samples (inputs)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """AHRS attitude of the body FRD frame relative to local NED (aerospace ZYX Euler angles).

    ``yaw_rad`` is the autopilot's yaw; without a compass it drifts once GPS is gone (the filter
    estimates that drift as a heading bias). Rates are body-frame (p, q, r) in rad/s, optional.
    """

    t_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_rps: float | None = None
    pitchspeed_rps: float | None = None
    yawspeed_rps: float | None = None

    def __post_init__(self) -> None:
        _check_finite(
            "attitude sample",
            t_s=self.t_s,
            roll_rad=self.roll_rad,
            pitch_rad=self.pitch_rad,
            yaw_rad=self.yaw_rad,
            rollspeed_rps=self.rollspeed_rps,
            pitchspeed_rps=self.pitchspeed_rps,
            yawspeed_rps=self.yawspeed_rps,
        )
        if abs(self.pitch_rad) > math.pi / 2 + 1e-9:
            raise InvalidSampleError(f"attitude sample: pitch {self.pitch_rad} rad outside ±pi/2")
        if abs(self.roll_rad) > math.pi + 1e-9:
            raise InvalidSampleError(f"attitude sample: roll {self.roll_rad} rad outside ±pi")


@dataclass(frozen=True, slots=True)
class AirDataSample:
    """Air data as the autopilot reports it.

    ``airspeed_eas_mps`` is equivalent airspeed (what VFR_HUD.airspeed carries), **not** true
    airspeed; convert with :func:`fusion.kinematics.tas_from_eas`. ``alt_amsl_m`` is the barometric
    altitude above mean sea level. ``heading_deg`` is VFR_HUD's whole-degree heading (optional).
    """

    t_s: float
    airspeed_eas_mps: float
    alt_amsl_m: float
    heading_deg: float | None = None
    groundspeed_mps: float | None = None
    climb_mps: float | None = None

    def __post_init__(self) -> None:
        _check_finite(
            "air data sample",
            t_s=self.t_s,
            airspeed_eas_mps=self.airspeed_eas_mps,
            alt_amsl_m=self.alt_amsl_m,
            heading_deg=self.heading_deg,
            groundspeed_mps=self.groundspeed_mps,
            climb_mps=self.climb_mps,
        )
        if not 0.0 <= self.airspeed_eas_mps < 150.0:
            raise InvalidSampleError(
                f"air data sample: airspeed {self.airspeed_eas_mps} m/s outside [0, 150)"
            )


@dataclass(frozen=True, slots=True)
class GpsSample:
    """A GNSS fix on the autopilot time base.

    ``fix_type`` follows MAVLink GPS_FIX_TYPE (0/1 no fix, 2 = 2D, 3 = 3D, 4+ = DGPS/RTK).
    ``h_acc_m`` is the receiver's 1-sigma horizontal accuracy in metres (``None`` when the receiver
    reports 0 = unknown). ``hdop`` is unitless (GPS_RAW_INT.eph / 100; ``None`` for 65535).
    """

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    fix_type: int
    h_acc_m: float | None = None
    hdop: float | None = None
    vel_n_mps: float | None = None
    vel_e_mps: float | None = None
    satellites_visible: int | None = None

    def __post_init__(self) -> None:
        _check_finite(
            "GPS sample",
            t_s=self.t_s,
            lat_deg=self.lat_deg,
            lon_deg=self.lon_deg,
            alt_amsl_m=self.alt_amsl_m,
            h_acc_m=self.h_acc_m,
            hdop=self.hdop,
            vel_n_mps=self.vel_n_mps,
            vel_e_mps=self.vel_e_mps,
        )
        if not -90.0 <= self.lat_deg <= 90.0 or not -180.0 <= self.lon_deg <= 180.0:
            raise InvalidSampleError(
                f"GPS sample: lat/lon ({self.lat_deg}, {self.lon_deg}) outside the globe"
            )
        if self.h_acc_m is not None and self.h_acc_m <= 0.0:
            raise InvalidSampleError(f"GPS sample: h_acc_m {self.h_acc_m} must be > 0 or None")
        if self.hdop is not None and self.hdop <= 0.0:
            raise InvalidSampleError(f"GPS sample: hdop {self.hdop} must be > 0 or None")

    @property
    def has_3d_fix(self) -> bool:
        """True for a 3D (or better) fix at a real position (lat/lon 0,0 is MAVLink's "unknown")."""
        return self.fix_type >= 3 and not (self.lat_deg == 0.0 and self.lon_deg == 0.0)


@dataclass(frozen=True, slots=True)
class GlobalPositionSample:
    """GLOBAL_POSITION_INT: the autopilot's own fused position estimate (not a measurement).

    ``alt_amsl_m`` is AMSL, ``relative_alt_m`` above home; velocities NED in m/s; ``heading_deg``
    in [0, 360) or ``None`` for MAVLink's 65535 "unknown".
    """

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    vel_n_mps: float
    vel_e_mps: float
    vel_d_mps: float
    heading_deg: float | None = None

    def __post_init__(self) -> None:
        _check_finite(
            "global position sample", t_s=self.t_s, lat_deg=self.lat_deg, lon_deg=self.lon_deg,
            alt_amsl_m=self.alt_amsl_m, relative_alt_m=self.relative_alt_m,
            vel_n_mps=self.vel_n_mps, vel_e_mps=self.vel_e_mps, vel_d_mps=self.vel_d_mps,
            heading_deg=self.heading_deg,
        )
        if not (-90.0 <= self.lat_deg <= 90.0 and -180.0 <= self.lon_deg <= 180.0):
            raise InvalidSampleError(
                f"global position sample: lat/lon ({self.lat_deg}, {self.lon_deg}) outside the globe"
            )


@dataclass(frozen=True, slots=True, eq=False)
class CameraFrame:
    """One camera image with its capture time on the autopilot time base.

    ``image`` is an H×W×3 uint8 BGR array (OpenCV order) or H×W uint8 grey; ``frame_index`` counts
    frames in the source video. Equality is identity (images are large).
    """

    t_s: float
    image: NDArray[np.uint8]
    frame_index: int = -1

    def __post_init__(self) -> None:
        _check_finite("camera frame", t_s=self.t_s)
        img = self.image
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
            raise InvalidSampleError("camera frame: image must be a uint8 numpy array")
        if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3) or img.size == 0:
            raise InvalidSampleError(f"camera frame: image shape {img.shape} is not H×W or H×W×3")


Sample = AttitudeSample | AirDataSample | GpsSample | CameraFrame


# --------------------------------------------------------------------------------------------------
# Vision localiser outputs
# --------------------------------------------------------------------------------------------------


class NoFixReason(enum.StrEnum):
    """Why the localiser returned no fix."""

    TOO_FEW_INLIERS = "too_few_inliers"
    DEGENERATE_GEOMETRY = "degenerate_geometry"
    OFF_MAP = "off_map"
    MAP_GAP = "map_gap"
    FEATURELESS = "featureless"
    UNREADABLE_FRAME = "unreadable_frame"
    ABOVE_HORIZON = "above_horizon"
    INCONSISTENT = "inconsistent"


@dataclass(frozen=True, slots=True)
class FixQuality:
    """Quality figures of one registration (all optional where a matcher cannot compute them).

    ``attempt`` names the registration attempt that found a fix (the robust matcher: ``first``
    or ``retry (...)``, vision/localize/robust.py; retries are less reliable); empty where it
    does not apply (no fix, or a matcher without retries). ``residual_correlation`` is the share
    of the inliers' residual variance shared by inliers close on the ground (about 0: independent
    keypoint errors, towards 1: errors moving together under appearance change;
    :func:`vision.localize.consistency.residual_correlation`); NaN where not measured."""

    inliers: int = 0
    matches: int = 0
    inlier_ratio: float = 0.0
    reprojection_rms_px: float = float("nan")
    valid_overlap: float = 0.0
    time_ms: float = float("nan")
    matcher: str = ""
    attempt: str = ""
    residual_correlation: float = float("nan")


@dataclass(frozen=True, slots=True, eq=False)
class VisionFix:
    """An absolute camera position (and, where solved, yaw) from one frame.

    ``t_s`` is the **capture time** of the image (not the time the fix was computed).
    ``north_m``/``east_m`` locate the camera (= aircraft) in the map's NED frame. ``yaw_rad`` is the
    solved body yaw (``None`` when the matcher does not solve it). ``covariance`` is 3×3 over
    ``(north_m, east_m, yaw_rad)`` in m², m·rad, rad² when yaw is solved, otherwise 2×2 over
    ``(north_m, east_m)``. ``height_agl_m`` is the camera height above the ground the registration
    solved (m; ``None`` when the matcher takes the baro height as given) — the navigator uses it to
    correct the baro height of the visual odometry's scale.
    """

    t_s: float
    north_m: float
    east_m: float
    covariance: FloatArray
    yaw_rad: float | None = None
    quality: FixQuality = field(default_factory=FixQuality)
    height_agl_m: float | None = None

    def __post_init__(self) -> None:
        _check_finite(
            "vision fix", t_s=self.t_s, north_m=self.north_m, east_m=self.east_m, yaw_rad=self.yaw_rad,
            height_agl_m=self.height_agl_m,
        )
        n = 2 if self.yaw_rad is None else 3
        object.__setattr__(
            self, "covariance", frozen_covariance("vision fix", "covariance", self.covariance, (n, n))
        )

    @property
    def eph_m(self) -> float:
        """Horizontal 1-sigma accuracy (metres), see :func:`horizontal_sigma_m`."""
        return horizontal_sigma_m(self.covariance[:2, :2])


@dataclass(frozen=True, slots=True)
class NoFix:
    """The localiser's "no fix" answer for the frame captured at ``t_s``, with a reason."""

    t_s: float
    reason: NoFixReason
    detail: str = ""
    quality: FixQuality = field(default_factory=FixQuality)



@dataclass(frozen=True, slots=True, eq=False)
class FrameMotion:
    """The camera's horizontal displacement between two frames (frame-to-frame visual odometry).

    From the frame captured at ``t0_s`` to the one captured at ``t_s`` (s, ``t0_s < t_s``):
    ``d_north_m``/``d_east_m`` in metres along the local NED axes **as the AHRS yaw at ``t0_s``
    defines them** (no heading-bias correction: a bias ``b``, true yaw = AHRS yaw − b, rotates the
    true displacement by ``+b``). ``covariance`` 2×2 (m²) holds the image-measurement error only
    (the AHRS yaw noise and the height's scale error are added by the filter's measurement model).
    ``tracks``/``inliers`` count the tracked corners and the pose solve's inliers, ``rms_px`` its
    reprojection RMS.
    """

    t0_s: float
    t_s: float
    d_north_m: float
    d_east_m: float
    covariance: FloatArray
    tracks: int = 0
    inliers: int = 0
    rms_px: float = float("nan")

    def __post_init__(self) -> None:
        _check_finite("frame motion", t0_s=self.t0_s, t_s=self.t_s, d_north_m=self.d_north_m,
                      d_east_m=self.d_east_m)
        if not self.t0_s < self.t_s:
            raise InvalidSampleError(f"frame motion: t0_s {self.t0_s} must precede t_s {self.t_s}")
        object.__setattr__(
            self, "covariance", frozen_covariance("frame motion", "covariance", self.covariance, (2, 2))
        )

# --------------------------------------------------------------------------------------------------
# Navigator outputs
# --------------------------------------------------------------------------------------------------


class NavMode(enum.StrEnum):
    """What currently holds the navigation solution."""

    GPS = "GPS"
    VISION = "VISION"
    DEAD_RECKONING = "DEAD_RECKONING"
    LOST = "LOST"


@dataclass(frozen=True, slots=True)
class UpdateDiagnostics:
    """The one diagnostics record every measurement update emits, fused or rejected.

    Modelled on PX4 EKF2's ``EstimatorAidSource``: vectors are in the measurement's own order
    (e.g. ``(north_m, east_m, yaw_rad)`` for a vision fix). ``test_ratio`` is the squared
    Mahalanobis distance of the innovation divided by the squared gate (> 1 means rejected by the
    gate). ``t_s`` is the measurement time.
    """

    t_s: float
    source: str
    observation: tuple[float, ...]
    observation_variance: tuple[float, ...]
    innovation: tuple[float, ...]
    innovation_variance: tuple[float, ...]
    test_ratio: float
    rejected: bool
    fused: bool


@dataclass(frozen=True, slots=True, eq=False)
class NavSolution:
    """The navigator's output at ``t_s``.

    ``covariance_ne`` is the 2×2 horizontal position covariance (m²) over (north, east);
    ``eph_m`` its 1-sigma horizontal accuracy (sqrt of the largest eigenvalue). Wind is the air-mass
    velocity in NED (the direction it blows towards), m/s. ``heading_bias_rad`` is the estimated
    AHRS yaw error (true yaw = AHRS yaw - bias).
    """

    t_s: float
    lat_deg: float
    lon_deg: float
    north_m: float
    east_m: float
    covariance_ne: FloatArray
    wind_n_mps: float
    wind_e_mps: float
    heading_bias_rad: float
    mode: NavMode
    alt_amsl_m: float = float("nan")
    vel_n_mps: float = 0.0
    vel_e_mps: float = 0.0
    last_update: UpdateDiagnostics | None = None

    def __post_init__(self) -> None:
        _check_finite(
            "navigation solution",
            t_s=self.t_s,
            lat_deg=self.lat_deg,
            lon_deg=self.lon_deg,
            north_m=self.north_m,
            east_m=self.east_m,
            wind_n_mps=self.wind_n_mps,
            wind_e_mps=self.wind_e_mps,
            heading_bias_rad=self.heading_bias_rad,
        )
        object.__setattr__(
            self,
            "covariance_ne",
            frozen_covariance("navigation solution", "covariance_ne", self.covariance_ne, (2, 2)),
        )

    @property
    def eph_m(self) -> float:
        """Horizontal 1-sigma accuracy (metres), see :func:`horizontal_sigma_m`."""
        return horizontal_sigma_m(self.covariance_ne)
