"""The robust matcher's matching stages: search margins from the prior, prior-gated matching,
MSAC verification, guided matching.

Ground points are ``(north_m, east_m)`` in the map's NED frame. The camera features' ground
positions come from the rectified view at the prior pose (rectified raster coordinates *are*
ground coordinates), so a camera feature ``k`` can only match map features within a radius
``radius_m[k]`` (the prior's uncertainty at its range) of its predicted position.

* :class:`SearchMargins` — the search-region sizes a prior implies.
* :func:`match_and_verify` — the two stages: the strongest features, prior-gated
  (:func:`~vision.localize.features.match_gated`), a 2-point similarity MSAC, then every feature
  guided by the similarity.

Session 3: :func:`~vision.localize.features.match_gated`'s per-bucket loop for ORB runs in
numba (:mod:`vision.localize.kernels`: same buckets, candidates and tie-breaking, so identical
matches) at ~1 ns a pair; the distractor sets below are unchanged.

Measured and rejected (session 2, ``fbnav bench vision`` frames, 300 / 1000 camera x ~4000 map
features, loaded 2-core VM, thread CPU). The matching cost is the descriptor pairs, not Python:
``cv2.batchDistance`` (K = 2) costs ~13.5 ns per Hamming pair and ~5 us per call, and the two
stages compare ~110k + ~210k pairs (the bucket boxes are ~3x / ~10x the exact search discs).

* One vectorised numpy pass per stage over the exact discs (map features in a cell grid, each
  query's cell rows gathered as slices, ``np.bitwise_count`` Hamming, grouped minima for the
  ratio test): 4.8 + 6.3 ms against 3.5 + 5.8 ms, ~115 ns per pair in numpy. The exact discs also
  weaken the ratio test (fewer distractors): more, noisier matches, bench mean error
  0.38 -> 0.43 m.
* The buckets' candidate cut done for all buckets at once (loop = slice + ``batchDistance``):
  identical matches, no measurable gain (8.2 vs 8.0 ms).
* Smaller buckets (8-32 m): slower (more calls, the box is dominated by ``2 r``) and they
  change the ratio test too.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.localizer import LocalizerPrior
from vision.camera import CameraModel
from vision.localize.features import GroundFeatures, Matches, match_gated
from vision.localize.solve import Similarity, pixel_ground_size_m, ransac_similarity

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

UNIQUENESS_SEPARATION_M = 10.0
"""How far (m) a competing MSAC hypothesis must move the footprint to count as another
registration (:attr:`~vision.localize.solve.Similarity.runner_up_support`)."""
EMPTY_MATCHES = Matches(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0))
#: bucket sizes (m) of :func:`~vision.localize.features.match_gated` in the wide and the guided
#: stage, measured best on the VM (they also set the ratio test's distractor set)
BUCKET_M = (64.0, 48.0)


@dataclass(frozen=True, slots=True)
class SearchMargins:
    """Search-region sizes from the prior: ``k``-sigma position (m), yaw, attitude (rad), height
    (m); the 1-sigma attitude; the similarity scale bounds."""

    position_m: float
    yaw_rad: float
    att_rad: float
    att_1sigma_rad: float
    height_m: float
    scale_lo: float
    scale_hi: float

    @classmethod
    def of(cls, prior: LocalizerPrior, k: float) -> SearchMargins:
        h = prior.height_agl_m
        sig = math.sqrt(max(float(np.linalg.eigvalsh(prior.covariance_ne).max()), 0.0))
        att = max(prior.sigma_roll_rad, prior.sigma_pitch_rad)
        dh = k * prior.sigma_height_m
        lo = max(0.5, (h - dh) / h - 0.1)
        hi = min(2.0, (h + dh) / max(h - dh, 0.5 * h) + 0.1)
        return cls(k * sig, min(k * prior.sigma_yaw_rad, math.pi), k * att, att, dh, 1 / hi, 1 / lo)

    def radius(self, rho: FloatArray, h: float) -> FloatArray:
        """Ground search radius (m) at horizontal range ``rho`` from the nadir: root-sum-square of
        the displacements of position, yaw (``rho dyaw``), roll/pitch (``datt (h^2 + rho^2) / h``)
        and height (``dh rho / h``) errors."""
        return np.sqrt(self.position_m**2 + (rho * min(self.yaw_rad, 1.0)) ** 2
                       + (self.att_rad * (h * h + rho**2) / h) ** 2 + (self.height_m * rho / h) ** 2)


@dataclass(frozen=True, slots=True)
class StageSettings:
    """What :func:`match_and_verify` needs from the localiser's configuration."""

    ratio_test: float
    ransac_threshold_px: float
    min_inliers: int
    coarse_features: int
    norm: int


def match_and_verify(cam_ne: FloatArray, cam_scale: FloatArray, cam_desc: NDArray[np.generic],
                     cam_response: FloatArray, rho: FloatArray, radius: FloatArray,
                     map_f: GroundFeatures, gsd_m: float, height_agl_m: float, camera: CameraModel,
                     m: SearchMargins, s: StageSettings, rng: np.random.Generator,
                     timing: dict[str, float], clock: Callable[[], float],
                     ) -> tuple[Matches, Similarity | None, NDArray[np.bool_]]:
    """The wide stage (the ``coarse_features`` strongest camera features; all of them if that
    fails) + a 2-point similarity MSAC, then the guided stage (every feature near where the
    similarity puts it, radius ``2 tau + 2 g``). Returns the matches, the similarity (None when
    no stage verified: the matches are then the last wide stage's) and which matches it explains.
    ``cam_ne`` are the camera features on the ground at the prior pose, ``rho`` their range from
    the prior nadir, ``radius`` their search radii (m); ``timing['msac']`` accumulates the MSAC
    CPU ms (``clock`` in seconds)."""
    g, h = gsd_m, height_agl_m
    f_cam = pixel_ground_size_m(rho, h, camera)
    tilt = 0.5 * m.att_1sigma_rad * (h * h + rho**2) / h

    def tau_of(mt: Matches) -> FloatArray:  # MSAC threshold (m): both detections + tilt slack
        q, tr = mt.query, mt.train
        return s.ransac_threshold_px * np.hypot(np.maximum(g * cam_scale[q], f_cam[q]),
                                                g * map_f.scale[tr]) + tilt[q]

    stages = [np.arange(len(cam_ne))]
    if s.coarse_features < len(cam_ne):
        stages.insert(0, np.argsort(-cam_response)[: s.coarse_features])
    sim, first = None, EMPTY_MATCHES
    for sel in stages:
        mt = match_gated(cam_ne[sel], cam_desc[sel], radius[sel], map_f, s.norm, s.ratio_test,
                         BUCKET_M[0])
        first = Matches(sel[mt.query], mt.train, mt.distance)
        if len(first) >= s.min_inliers:
            t = clock()
            sim = ransac_similarity(cam_ne[first.query], map_f.ne_m[first.train], tau_of(first),
                                    rng, (m.scale_lo, m.scale_hi), m.yaw_rad + 0.05,
                                    min_separation_m=max(5.0 * g, 2.0),
                                    runner_up_separation_m=UNIQUENESS_SEPARATION_M)
            timing["msac"] = timing.get("msac", 0.0) + (clock() - t) * 1e3
            if sim is not None and np.count_nonzero(sim.inliers) >= s.min_inliers:
                break
            sim = None
    if sim is None:
        return first, None, np.zeros(len(first), bool)
    pred = sim.apply(cam_ne)
    reach = 2.0 * (s.ransac_threshold_px * math.sqrt(2.0) * np.maximum(g * cam_scale, f_cam)
                   + tilt) + 2.0 * g
    guided = match_gated(pred, cam_desc, reach, map_f, s.norm, s.ratio_test, BUCKET_M[1])
    if len(guided) < len(first):
        return first, sim, sim.inliers
    err = np.hypot(*(pred[guided.query] - map_f.ne_m[guided.train]).T)
    return guided, sim, err < tau_of(guided)

