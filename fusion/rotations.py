"""Aerospace ZYX Euler angles and rotation matrices.

``nav_R_body`` maps a vector expressed in body FRD (x nose, y right wing, z down) into the local
NED navigation frame: ``v_nav = nav_R_body @ v_body``. The Euler sequence is yaw (about z),
then pitch (about the new y), then roll (about the new x): ``nav_R_body = Rz(yaw) Ry(pitch) Rx(roll)``.
Positive pitch is nose up, positive roll is right wing down, positive yaw is nose right (east of north).
All angles in radians.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def rot_x(angle_rad: float) -> FloatArray:
    """Rotation about x by ``angle_rad`` (right-handed, active)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> FloatArray:
    """Rotation about y by ``angle_rad`` (right-handed, active)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> FloatArray:
    """Rotation about z by ``angle_rad`` (right-handed, active)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def nav_R_body_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """``nav_R_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (aerospace ZYX)."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


def euler_from_nav_R_body(nav_R_body: FloatArray) -> tuple[float, float, float]:
    """Inverse of :func:`nav_R_body_from_euler`: ``(roll, pitch, yaw)`` in radians.

    Pitch is returned in [-pi/2, pi/2], roll and yaw in (-pi, pi].
    """
    R = np.asarray(nav_R_body, dtype=float)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle into [-pi, pi)."""
    return (float(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi


def wrap_pi_array(angle_rad: FloatArray) -> FloatArray:
    """Element-wise :func:`wrap_pi` for arrays."""
    return (np.asarray(angle_rad, dtype=float) + math.pi) % (2.0 * math.pi) - math.pi
