"""Ground-referenced patterns flown by a simulated autopilot (L1 path following in wind).

:func:`logs.sim.trajectory.synthetic` flies its patterns in the air mass, so a steady wind carries
the whole pattern downwind (4.8 km in 10 minutes at 8 m/s). A real autopilot flies waypoints over
the ground: it crabs into the wind and widens or tightens its turns. :func:`guided` does that:

- the pattern is a closed polyline of ground waypoints (north, east metres), repeated;
- lateral guidance is the L1 law (Park, Deyst & How 2004): the reference point lies ``l1_m`` ahead
  along the path, the commanded lateral acceleration is ``a = 2 Vg² sin(eta) / L1`` where ``eta``
  is the angle from the ground velocity to the reference point, and the bank command
  ``atan(a / g)`` is limited to ``bank_deg`` and slewed at ``roll_rate_deg_s``;
- turns are coordinated in the air mass: ``yaw_rate = g tan(roll) / V``;
- position is the trapezoidal integral of true airspeed along yaw plus wind (mean + gusts), exactly
  as :func:`logs.sim.trajectory.integrate_ne`, so truth stays kinematically consistent.

Patterns: ``racetrack`` (two legs ``leg_length_m`` long, ``spacing_m`` apart) and ``lawnmower``
(an even number ``n_legs`` of parallel north/south legs ``spacing_m`` apart, then a transit west
along the south edge back to the first leg, repeated). Both are centred on (0, 0).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from fusion.errors import InputError
from fusion.kinematics import ISA_G_MPS2
from logs.sim.trajectory import Trajectory, _centred, _wind, gauss_markov, integrate_ne

FloatArray = NDArray[np.float64]


def pattern_waypoints(pattern: str, leg_length_m: float, spacing_m: float, n_legs: int) -> FloatArray:
    """The closed waypoint loop (N, 2) of a pattern, legs along north, first leg northbound."""
    if pattern == "racetrack":
        pts = [(0.0, 0.0), (leg_length_m, 0.0), (leg_length_m, spacing_m), (0.0, spacing_m)]
    elif pattern == "lawnmower":
        if n_legs < 2 or n_legs % 2:
            raise InputError(f"lawnmower n_legs {n_legs} must be even and at least 2")
        pts = []
        for k in range(n_legs):
            ends = (0.0, leg_length_m) if k % 2 == 0 else (leg_length_m, 0.0)
            pts += [(ends[0], k * spacing_m), (ends[1], k * spacing_m)]
        # the last (southbound) leg ends on the south edge; the loop closes by flying west along it
    else:
        raise InputError(f"guided pattern {pattern!r}: use racetrack or lawnmower")
    return np.asarray(pts, dtype=float)


class _PathFollower:
    """L1 reference point on a closed polyline, with monotone progress along it."""

    def __init__(self, waypoints: FloatArray) -> None:
        self.p = waypoints
        self.n = len(waypoints)
        self.seg = 0

    def _segment(self, k: int) -> tuple[FloatArray, FloatArray]:
        return self.p[k % self.n], self.p[(k + 1) % self.n]

    def reference(self, pos: FloatArray, l1_m: float) -> FloatArray:
        a, b = self._segment(self.seg)
        d = b - a
        length = float(np.hypot(*d))
        s = float(np.dot(pos - a, d) / (length * length)) if length > 0 else 1.0
        if s >= 1.0:  # passed the end of the segment: move on
            self.seg += 1
            return self.reference(pos, l1_m)
        s = max(s, 0.0)
        # walk l1 ahead along the path from the projection
        remaining = l1_m
        point, k = a + s * d, self.seg
        while True:
            a, b = self._segment(k)
            left = float(np.hypot(*(b - point)))
            if left >= remaining:
                return point + (b - point) * (remaining / max(left, 1e-9))
            remaining -= left
            point, k = b, k + 1


def guided(
    pattern: str,
    duration_s: float,
    airspeed_mps: float = 20.0,
    height_agl_m: float = 100.0,
    ground_elevation_amsl_m: float = 0.0,
    bank_deg: float = 30.0,
    wind_ne_mps: Sequence[float] = (0.0, 0.0),
    gust_sigma_mps: float = 0.0,
    turbulence_deg: float = 0.0,
    leg_length_m: float = 350.0,
    spacing_m: float = 150.0,
    n_legs: int = 4,
    seed: int = 0,
    *,
    rate_hz: float = 50.0,
    roll_rate_deg_s: float = 30.0,
    l1_m: float = 80.0,
    gust_tau_s: float = 10.0,
    turbulence_tau_s: float = 1.0,
) -> Trajectory:
    """Fly ``pattern`` over the ground for ``duration_s`` (see the module docstring)."""
    for name, value in (("duration_s", duration_s), ("airspeed_mps", airspeed_mps),
                        ("height_agl_m", height_agl_m), ("leg_length_m", leg_length_m),
                        ("spacing_m", spacing_m), ("rate_hz", rate_hz), ("l1_m", l1_m)):
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"guided pattern: {name} {value} must be positive")
    if not 1.0 <= bank_deg <= 60.0:
        raise InputError(f"guided pattern: bank_deg {bank_deg} outside [1, 60]")
    wind_speed = math.hypot(*wind_ne_mps) if len(wind_ne_mps) == 2 else math.inf
    if not wind_speed < 0.8 * airspeed_mps:
        raise InputError(f"guided pattern: wind {tuple(wind_ne_mps)} m/s is too strong for "
                         f"{airspeed_mps} m/s airspeed")
    waypoints = pattern_waypoints(pattern, leg_length_m, spacing_m, n_legs)
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    dt = 1.0 / rate_hz
    t = np.arange(n) * dt
    gust_ss, turb_ss = np.random.SeedSequence(seed).spawn(2)
    wn, we = _wind(n, dt, wind_ne_mps, gust_sigma_mps, gust_tau_s, np.random.default_rng(gust_ss))
    rng_turb = np.random.default_rng(turb_ss)
    sig = math.radians(turbulence_deg)
    turb_roll = gauss_markov(n, dt, sig, turbulence_tau_s, rng_turb)
    turb_pitch = gauss_markov(n, dt, sig, turbulence_tau_s, rng_turb)
    turb_yaw = gauss_markov(n, dt, sig, turbulence_tau_s, rng_turb)

    v = float(airspeed_mps)
    bank_max = math.radians(bank_deg)
    roll_step = math.radians(roll_rate_deg_s) * dt
    follower = _PathFollower(waypoints)
    roll_cmd = np.zeros(n)
    yaw = np.zeros(n)
    pos = waypoints[0].astype(float).copy()
    first = waypoints[1] - waypoints[0]
    psi = math.atan2(first[1], first[0])
    phi = 0.0
    vg_prev = np.array([v * math.cos(psi) + wn[0], v * math.sin(psi) + we[0]])
    for k in range(n):
        yaw[k] = psi
        roll_cmd[k] = phi
        vg = np.array([v * math.cos(psi + turb_yaw[k]) + wn[k], v * math.sin(psi + turb_yaw[k]) + we[k]])
        if k > 0:
            pos = pos + 0.5 * dt * (vg + vg_prev)
        vg_prev = vg
        ref = follower.reference(pos, l1_m)
        to_ref = ref - pos
        speed = float(np.hypot(*vg))
        eta = math.atan2(vg[0] * to_ref[1] - vg[1] * to_ref[0], float(np.dot(vg, to_ref)))
        a_cmd = 2.0 * speed * speed * math.sin(eta) / l1_m
        phi_target = max(-bank_max, min(bank_max, math.atan(a_cmd / ISA_G_MPS2)))
        phi += max(-roll_step, min(roll_step, phi_target - phi))
        psi += ISA_G_MPS2 * math.tan(phi) / v * dt
    roll = roll_cmd + turb_roll
    pitch = turb_pitch
    yaw = yaw + turb_yaw
    tas = np.full(n, v)
    north, east = _centred(*integrate_ne(t, tas, yaw, pitch, wn, we))
    height = np.full(n, float(height_agl_m))
    return Trajectory(t, north, east, ground_elevation_amsl_m + height, height, roll, pitch, yaw,
                      tas, wn, we, rate_hz=rate_hz, source=f"guided {pattern}")
