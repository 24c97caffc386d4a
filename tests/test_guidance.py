"""Ground-referenced patterns (L1 guidance): bounded in wind, kinematically consistent, crabbing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.errors import InputError
from fusion.kinematics import dead_reckon
from fusion.rotations import wrap_pi_array
from logs.sim.guidance import guided, pattern_waypoints
from logs.sim.trajectory import synthetic

WIND = (-5.657, 5.657)  # 8 m/s towards the south-east


def test_lawnmower_stays_over_its_area_in_strong_wind_unlike_the_air_mass_pattern() -> None:
    g = guided("lawnmower", 600.0, wind_ne_mps=WIND, bank_deg=45.0, l1_m=60.0,
               leg_length_m=250.0, spacing_m=90.0, seed=1)
    assert np.ptp(g.north_m) < 450.0 and np.ptp(g.east_m) < 450.0
    drifting = synthetic("lawnmower", 600.0, wind_ne_mps=WIND, seed=1)
    assert max(np.ptp(drifting.north_m), np.ptp(drifting.east_m)) > 2000.0


def test_guided_truth_is_kinematically_consistent() -> None:
    g = guided("racetrack", 120.0, wind_ne_mps=(3.0, -2.0), gust_sigma_mps=0.5, turbulence_deg=1.0,
               seed=2)
    n, e = dead_reckon(g.t_s, g.tas_mps, g.yaw_rad, g.pitch_rad, g.wind_n_mps, g.wind_e_mps,
                       float(g.north_m[0]), float(g.east_m[0]))
    np.testing.assert_allclose(n, g.north_m, atol=1e-6)
    np.testing.assert_allclose(e, g.east_m, atol=1e-6)


def test_crab_angle_on_a_crosswind_leg_matches_the_wind_triangle() -> None:
    # legs along north, wind from the west (blowing east): heading must point west of north
    g = guided("racetrack", 200.0, wind_ne_mps=(0.0, 6.0), leg_length_m=600.0, spacing_m=200.0)
    vn = np.gradient(g.north_m, g.t_s)
    ve = np.gradient(g.east_m, g.t_s)
    course = np.arctan2(ve, vn)
    straight = (np.abs(g.roll_rad) < math.radians(0.5)) & (np.abs(course) < math.radians(3.0))
    assert straight.sum() > 200
    crab = np.degrees(np.median(wrap_pi_array(g.yaw_rad[straight] - course[straight])))
    assert crab == pytest.approx(-math.degrees(math.asin(6.0 / 20.0)), abs=1.5)


def test_bank_stays_within_its_limit_without_turbulence() -> None:
    g = guided("lawnmower", 300.0, wind_ne_mps=WIND, bank_deg=35.0)
    assert np.degrees(np.abs(g.roll_rad)).max() <= 35.0 + 1e-9


def test_bad_pattern_arguments_are_one_line_errors() -> None:
    with pytest.raises(InputError, match="even"):
        pattern_waypoints("lawnmower", 200.0, 80.0, 3)
    with pytest.raises(InputError, match="too strong"):
        guided("racetrack", 10.0, wind_ne_mps=(18.0, 0.0))
    with pytest.raises(InputError, match="use racetrack or lawnmower"):
        guided("orbit", 10.0)
