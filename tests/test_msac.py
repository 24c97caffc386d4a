"""The 2-point similarity MSAC of the robust matcher (vision/localize/solve.ransac_similarity).

Seeded synthetic correspondences on the ground (north, east metres): inliers follow a known
similarity plus small noise, outliers are uniform over the search area. Checked: the similarity is
recovered among many outliers, and the uniqueness figures (``support``, ``runner_up_support``)
tell a unique registration from one a second, distant consensus nearly matches.
"""

from __future__ import annotations

import math

import numpy as np

from vision.localize.solve import ransac_similarity

TAU_M = 1.0


def _similar(src: np.ndarray, scale: float, angle: float, t: tuple[float, float]) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return scale * src @ np.array([[c, -s], [s, c]]).T + np.asarray(t)


def _scene(seed: int, n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n_in`` inliers of a known similarity (0.2 m noise) and ``n_out`` uniform outliers."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(-60.0, 60.0, (n_in + n_out, 2))
    dst = _similar(src, 1.03, 0.1, (5.0, -3.0))
    dst[:n_in] += rng.normal(0.0, 0.2, (n_in, 2))
    dst[n_in:] = rng.uniform(-70.0, 70.0, (n_out, 2))
    truth = np.zeros(n_in + n_out, bool)
    truth[:n_in] = True
    return src, dst, truth


def test_recovers_the_similarity_among_many_outliers() -> None:
    src, dst, truth = _scene(1, 40, 160)
    sim = ransac_similarity(src, dst, np.full(len(src), TAU_M), np.random.default_rng(2))
    assert sim is not None
    assert abs(sim.scale - 1.03) < 0.01 and abs(sim.angle_rad - 0.1) < 0.01
    np.testing.assert_allclose(sim.t_m, (5.0, -3.0), atol=0.3)
    # every true inlier kept; a uniform outlier lands within 1 m of its prediction rarely
    assert sim.inliers[truth].all() and np.count_nonzero(sim.inliers[~truth]) <= 3


def test_unique_registration_has_a_weak_runner_up() -> None:
    src, dst, _ = _scene(3, 40, 160)
    sim = ransac_similarity(src, dst, np.full(len(src), TAU_M), np.random.default_rng(4))
    assert sim is not None and sim.support > 30.0
    assert sim.runner_up_support < 0.3 * sim.support, (sim.runner_up_support, sim.support)


def test_two_equally_supported_registrations_are_flagged_ambiguous() -> None:
    # a repeated pattern: half the true matches agree with the footprint 30 m further east
    src, dst, _ = _scene(5, 60, 120)
    dst[30:60] += (0.0, 30.0)
    sim = ransac_similarity(src, dst, np.full(len(src), TAU_M), np.random.default_rng(6))
    assert sim is not None
    assert sim.runner_up_support > 0.7 * sim.support, (sim.runner_up_support, sim.support)
    # the competitor counts only when it moves the footprint beyond the separation
    near = ransac_similarity(src, dst, np.full(len(src), TAU_M), np.random.default_rng(6),
                             runner_up_separation_m=40.0)
    assert near is not None and near.runner_up_support < 0.3 * near.support


def test_too_few_points_give_no_similarity() -> None:
    assert ransac_similarity(np.zeros((1, 2)), np.zeros((1, 2)), np.ones(1),
                             np.random.default_rng(0)) is None
