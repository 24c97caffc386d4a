"""The autopilot link's outgoing position messages, per profile (no I/O: messages are returned).

:class:`ProfileEncoder` turns a :class:`fusion.link_logic.SendableEstimate` (already propagated to
the send time ``t_s``, boot seconds; NED metres in the **map's** frame ``ltp``) into the profile's
MAVLink message:

- ``ardupilot-gps``: GPS_INPUT with lat/lon, the autopilot's own AMSL altitude, fix 3,
  ``horiz_accuracy = eph_m``, ``hdop = eph_m / gps.uere_m``, velocity N/E(/D) **with**
  ``speed_accuracy``, ``time_week``/``time_week_ms`` from the last valid GPS time plus the boot
  clock (:func:`gps_time`); on stop one GPS_INPUT with fix type 0.
- ``ardupilot-extnav`` / ``px4``: ODOMETRY in the NED frame of the autopilot's GPS_GLOBAL_ORIGIN
  (frame ``LOCAL_FRD`` for ArduPilot, which only accepts that, ``LOCAL_NED`` for PX4), attitude
  from the AHRS roll/pitch and bias-corrected yaw, pose covariance, ``quality`` from eph and the
  ``reset_counter``; on stop (px4) one ODOMETRY with ``quality -1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from fusion.config import FbnavConfig
from fusion.geodesy import LocalTangentPlane
from fusion.link_logic import (
    GpsTimeReference,
    SendableEstimate,
    consistent_hdop,
    gps_week_time,
    odometry_quality,
)
from fusion.rotations import wrap_pi
from fusion.types import AttitudeSample
from logs import mavlink_link as ml


def gps_time(t_s: float, ref: GpsTimeReference | None) -> tuple[int, int, int]:
    """(time_usec, week, week_ms) at boot time ``t_s``: the last valid GPS time + the boot clock;
    without one, boot microseconds and week 0 (ArduPilot then skips its jitter correction)."""
    if ref is None:
        return round(t_s * 1e6), 0, 0
    unix = ref.unix_at(t_s)
    week, ms = gps_week_time(unix)
    return round(unix * 1e6), week, ms


@dataclass(frozen=True, slots=True)
class OdometryPose:
    """What ODOMETRY needs beyond the estimate: the AHRS attitude, the estimated heading bias
    (rad, true yaw = AHRS yaw − bias) and its variance (rad²), the autopilot's origin."""

    attitude: AttitudeSample
    heading_bias_rad: float
    heading_bias_var_rad2: float
    origin: ml.GlobalOrigin


class ProfileEncoder:
    """Builds the messages of ``config.link.profile``; ``mav`` is the connection's MAVLink encoder
    (system/component id, sequence numbers, signing)."""

    def __init__(self, config: FbnavConfig, ltp: LocalTangentPlane,
                 ground_elevation_amsl_m: float) -> None:
        self.cfg, self.profile = config, config.link.profile
        self.ltp, self.ground_m = ltp, float(ground_elevation_amsl_m)

    def geodetic(self, est: SendableEstimate, alt_amsl_m: float | None) -> tuple[float, float]:
        """(lat, lon) degrees of the estimate (the altitude only sets the NED down coordinate)."""
        down = -((alt_amsl_m if alt_amsl_m is not None else self.ground_m) - self.ltp.h0_m)
        lat, lon, _ = (float(v) for v in self.ltp.geodetic_from_ned(est.north_m, est.east_m, down))
        return lat, lon

    def gps_input(self, mav: Any, t_s: float, est: SendableEstimate, alt_amsl_m: float | None,
                  vel_d_mps: float | None, ref: GpsTimeReference | None) -> Any:
        """GPS_INPUT (fix 3) for ``ardupilot-gps``."""
        lat, lon = self.geodetic(est, alt_amsl_m)
        usec, week, week_ms = gps_time(t_s, ref)
        return ml.gps_input_message(
            mav, time_usec=usec, time_week=week, time_week_ms=week_ms, fix_type=3,
            lat_deg=lat, lon_deg=lon, alt_amsl_m=alt_amsl_m,
            hdop=consistent_hdop(est.eph_m, self.cfg.gps.uere_m),
            vel_ned_mps=(est.vel_n_mps, est.vel_e_mps, vel_d_mps),
            speed_accuracy_mps=est.speed_accuracy_mps, horiz_accuracy_m=est.eph_m)

    def odometry(self, mav: Any, t_s: float, est: SendableEstimate, alt_amsl_m: float | None,
                 vel_d_mps: float | None, pose: OdometryPose, reset_counter: int) -> Any:
        """ODOMETRY in the origin's NED frame for ``ardupilot-extnav`` / ``px4``."""
        lat, lon = self.geodetic(est, alt_amsl_m)
        alt = alt_amsl_m if alt_amsl_m is not None else self.ground_m
        o, att, s = pose.origin, pose.attitude, self.cfg.sensors
        ned = LocalTangentPlane(o.lat_deg, o.lon_deg, o.alt_amsl_m).ned_from_geodetic(lat, lon, alt)
        return ml.odometry_pose_message(
            mav, t_s=t_s, frame_id=self.frame_id,
            position_ned_m=(float(ned[0]), float(ned[1]), float(ned[2])), attitude=att,
            yaw_rad=wrap_pi(att.yaw_rad - pose.heading_bias_rad),
            vel_ned_mps=(est.vel_n_mps, est.vel_e_mps, vel_d_mps or 0.0), cov_ne=est.covariance_ne,
            height_var=s.height_sigma_m**2, attitude_var=math.radians(s.attitude_sigma_deg) ** 2,
            yaw_var=pose.heading_bias_var_rad2 + math.radians(s.yaw_sigma_deg) ** 2,
            velocity_var=est.velocity_var_m2ps2, reset_counter=reset_counter,
            quality=odometry_quality(est.eph_m, self.cfg.link.gate_m))

    @property
    def frame_id(self) -> int:
        return (ml.mavlink.MAV_FRAME_LOCAL_NED if self.profile == "px4"
                else ml.mavlink.MAV_FRAME_LOCAL_FRD)

    def stop(self, mav: Any, t_s: float, ref: GpsTimeReference | None, have_origin: bool,
             reset_counter: int) -> Any:
        """The profile's one "stop" message, or ``None`` (extnav streams and has none)."""
        if self.profile == "ardupilot-gps":
            usec, week, week_ms = gps_time(t_s, ref)
            return ml.gps_input_no_fix(mav, time_usec=usec, time_week=week,
                                       time_week_ms=week_ms)
        if self.profile == "px4" and have_origin:
            return ml.odometry_failed_message(mav, t_s, self.frame_id, reset_counter)
        return None
