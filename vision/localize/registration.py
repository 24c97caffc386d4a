"""What a robust registration returns besides the fix, and the fix as plain data.

* :class:`Registration` — what the last registration saw (plots, benchmarks, stage timings).
* :class:`Correspondences` — the inlier pixel <-> ground pairs of one registration (calibration).
* :func:`result_as_dict` — everything ``fbnav locate --json`` prints.

Frames and units of ``docs/conventions.md`` (map NED metres, OpenCV pixels, radians).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.types import NoFix, VisionFix
from vision.localize.solve import PoseSolution, Similarity
from vision.maps.base import GeoMap

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class Registration:
    """What the last registration saw (plots, benchmarks, debugging; not part of the fix):
    camera pixels ``uv_px`` and map ground points ``ground_ne_m`` of the matches, the final
    ``inliers``, the rectification ``gsd_m``, keypoint counts, stage CPU times (ms), which
    ``attempt`` found it (``"first"`` or a retry's name, e.g. ``"retry (ratio 0.9)"``) and the
    factor its fix covariance was multiplied by for that (``covariance_scale``: the config's
    ``retry_covariance_scale`` for a retry, else 1; the consistency correction applies it too)."""

    uv_px: FloatArray
    ground_ne_m: FloatArray
    inliers: NDArray[np.bool_]
    gsd_m: float
    camera_keypoints: int
    map_keypoints: int
    similarity: Similarity
    solution: PoseSolution
    timing_ms: dict[str, float] = field(default_factory=dict)
    attempt: str = "first"
    covariance_scale: float = 1.0


@dataclass(frozen=True, slots=True, eq=False)
class Correspondences:
    """The inlier correspondences of one registration (for camera calibration).

    ``uv_px`` (K, 2) pixels in the **original (distorted)** camera image (OpenCV convention,
    origin at the centre of the top-left pixel); ``ground_ne_m`` (K, 2) the ground points
    (north, east metres in the map's NED frame, on the flat ground) of the matched map features;
    ``result`` the fix (or no-fix) the same call produced. Empty (0, 2) arrays unless ``result``
    is a :class:`~fusion.types.VisionFix`.
    """

    uv_px: FloatArray
    ground_ne_m: FloatArray
    result: VisionFix | NoFix


def result_as_dict(result: VisionFix | NoFix, geo_map: GeoMap) -> dict[str, Any]:
    """Everything ``fbnav locate --json`` prints, as plain data (covariance order stated)."""
    q, is_fix = result.quality, isinstance(result, VisionFix)
    out: dict[str, Any] = {
        "status": "fix" if is_fix else "no_fix",
        "reason": None if isinstance(result, VisionFix) else str(result.reason),
        "detail": "" if isinstance(result, VisionFix) else result.detail,
        "inliers": q.inliers, "matches": q.matches, "inlier_ratio": q.inlier_ratio,
        "reprojection_rms_px": None if math.isnan(q.reprojection_rms_px) else q.reprojection_rms_px,
        "valid_overlap": q.valid_overlap, "time_ms": q.time_ms, "matcher": q.matcher,
        "attempt": q.attempt, "t_s": result.t_s,
        "residual_correlation": None if math.isnan(q.residual_correlation)
        else q.residual_correlation,
    }
    if isinstance(result, VisionFix):
        lat, lon = (float(v) for v in geo_map.latlon_from_ne(np.array([result.north_m,
                                                                         result.east_m])))
        out.update({
            "lat_deg": lat, "lon_deg": lon, "north_m": result.north_m, "east_m": result.east_m,
            "yaw_deg": None if result.yaw_rad is None else math.degrees(result.yaw_rad),
            "covariance": result.covariance.tolist(),
            "covariance_order": ("north_m, east_m, yaw_rad (m^2, m*rad, rad^2)"
                                 if result.yaw_rad is not None else "north_m, east_m (m^2)"),
            "eph_m": result.eph_m,
        })
    return out
