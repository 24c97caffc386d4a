"""The camera side of a robust registration at the prior pose: read the frame, footprint, coverage.

Frames and units of ``docs/conventions.md``: map NED metres, ``nav_R_body`` (ZYX), OpenCV camera
frame, pixel centres at integer coordinates. Everything here depends only on the frame, the
camera and the prior; nothing looks at the map's features.

* :func:`read_gray` — the grey, undistorted camera image, or a :class:`Reject` (never raises
  anything else for a bad image).
* :func:`footprint_outline` — :func:`vision.footprint.footprint_polygon` with the horizon-cut
  crossings solved in closed form instead of 32 bisection steps (measured ~1.1 -> ~0.3 ms per
  frame on the loaded VM; same outline to ~1e-6 m, tested against it).
* :func:`valid_overlap` — share of the prior footprint on valid imagery (24 x 24 image samples).
* :func:`median_footprint_m` — the median ground size of a camera pixel inside the horizon cut.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.types import CameraFrame, NoFixReason
from vision.camera import CameraModel
from vision.footprint import (
    border_rays,
    cut_radius_m,
    cut_sine,
    footprint_polygon,
    grid_rays,
)
from vision.maps.base import Coverage, GeoMap

FloatArray = NDArray[np.float64]


class Reject(Exception):  # noqa: N818 (internal control flow, never escapes locate)
    """A frame that gives no fix: the :class:`~fusion.types.NoFixReason`, a one-line detail and
    the :class:`~fusion.types.FixQuality` fields known so far."""

    def __init__(self, reason: NoFixReason, detail: str, **quality: Any) -> None:
        super().__init__(detail)
        self.reason, self.detail, self.quality = reason, detail, quality


@lru_cache(maxsize=8)
def body_R_cam(camera: CameraModel) -> FloatArray:
    """``camera.body_R_cam`` cached per camera (the property rebuilds it on every access)."""
    out = np.array(camera.body_R_cam, dtype=float)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=4)
def _undistort_maps(camera: CameraModel) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    mx, my = cv2.initUndistortRectifyMap(camera.K, camera.dist_coeffs, None, camera.K,
                                         (camera.width, camera.height), cv2.CV_32FC1)
    return np.asarray(mx, dtype=np.float32), np.asarray(my, dtype=np.float32)


def read_gray(frame: CameraFrame, camera: CameraModel) -> NDArray[np.uint8]:
    """The frame's image as grey uint8 of the camera's size, undistorted through cached OpenCV
    maps; :class:`Reject` (UNREADABLE_FRAME / FEATURELESS) for a missing, wrongly sized, black
    or uniform image."""
    img = getattr(frame, "image", None)
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.size == 0:
        raise Reject(NoFixReason.UNREADABLE_FRAME, "image is not a non-empty uint8 array")
    if img.ndim == 3 and img.shape[2] == 3:
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif img.ndim == 2:
        gray = img
    else:
        raise Reject(NoFixReason.UNREADABLE_FRAME, f"image shape {img.shape} is not H×W(×3)")
    if gray.shape != (camera.height, camera.width):
        raise Reject(NoFixReason.UNREADABLE_FRAME, f"image is {gray.shape[1]}x"
                     f"{gray.shape[0]}, camera is {camera.width}x{camera.height}")
    mean, std = cv2.meanStdDev(gray)
    if float(gray.max()) < 12 or float(mean[0, 0]) < 4.0:
        raise Reject(NoFixReason.UNREADABLE_FRAME, "black frame")
    if float(std[0, 0]) < 2.0:
        raise Reject(NoFixReason.FEATURELESS, f"uniform frame (grey std {std[0, 0]:.2f})")
    if camera.has_distortion:
        mx, my = _undistort_maps(camera)
        gray = cv2.remap(gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(gray, dtype=np.uint8)


def footprint_outline(camera: CameraModel, nav_R_body: FloatArray, camera_ne_m: tuple[float, float],
                      height_agl_m: float, max_slant_range_m: float, min_depression_deg: float,
                      samples_per_edge: int = 16) -> FloatArray:
    """:func:`vision.footprint.footprint_polygon` (same arguments, same outline), faster.

    The valid rays form a convex cone (``down >= sin_cut |ray|``), so a straight outline chord
    from a valid to an invalid sample crosses the cut exactly once: the larger root in [0, 1] of
    ``down(t)^2 = sin_cut^2 |ray(t)|^2`` with ``down(t) >= 0``. Poses without an outline
    crossing or with a numerically doubtful root are delegated to ``footprint_polygon``.
    ``nav_R_body`` must be a rotation (callers build it from Euler angles).
    """
    h = float(height_agl_m)
    ne = (float(camera_ne_m[0]), float(camera_ne_m[1]))
    sin_cut = cut_sine(h, max_slant_range_m, min_depression_deg)
    nav_R_cam = np.asarray(nav_R_body, dtype=float) @ body_R_cam(camera)
    _, rays = border_rays(camera, samples_per_edge)
    nav = rays @ nav_R_cam.T
    ok = nav[:, 2] >= sin_cut * np.sqrt(np.einsum("ij,ij->i", nav, nav))
    if sin_cut >= 1.0 or not ok.any() or not math.isfinite(h) or h <= 0.0:
        return footprint_polygon(camera, nav_R_body, camera_ne_m, height_agl_m,
                                 max_slant_range_m, min_depression_deg, samples_per_edge)
    if ok.all():
        s = h / nav[:, 2]
        return np.stack([ne[0] + s * nav[:, 0], ne[1] + s * nav[:, 1]], axis=-1)
    n = len(ok)
    start = int(np.argmax(ok))
    order = np.roll(np.arange(n), -start)
    nav, ok = nav[order], ok[order]
    nxt = np.roll(np.arange(n), -1)
    change = np.flatnonzero(ok != ok[nxt])
    a_ok = ok[change]
    good = np.where(a_ok[:, None], nav[change], nav[nxt[change]])
    bad = np.where(a_ok[:, None], nav[nxt[change]], nav[change])
    # the outline chord is straight in the z = 1 image plane; nav is linear in it
    d = bad - good
    s2 = sin_cut * sin_cut
    A = d[:, 2] ** 2 - s2 * np.einsum("ij,ij->i", d, d)
    B = 2.0 * (good[:, 2] * d[:, 2] - s2 * np.einsum("ij,ij->i", good, d))
    C = good[:, 2] ** 2 - s2 * np.einsum("ij,ij->i", good, good)
    t = _cut_root(A, B, C, good[:, 2], d[:, 2])
    if t is None:
        return footprint_polygon(camera, nav_R_body, camera_ne_m, height_agl_m,
                                 max_slant_range_m, min_depression_deg, samples_per_edge)
    cross = good + t[:, None] * d
    cross_az = np.arctan2(cross[:, 1], cross[:, 0])
    radius = cut_radius_m(h, sin_cut)
    step = 2.0 * math.pi / (4 * samples_per_edge)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(ok, h / nav[:, 2], 0.0)
    ground = np.stack([ne[0] + s * nav[:, 0], ne[1] + s * nav[:, 1]], axis=-1)
    parts: list[FloatArray] = []
    run_start, exit_az = 0, 0.0
    for k, i in enumerate(change.tolist()):
        az = float(cross_az[k])
        if ok[i]:  # leaving the valid region: the valid run up to here, then the exit point
            parts.append(ground[run_start:i + 1])
            exit_az = az
        else:  # re-entering: the cut arc from the exit to here, then the entry point
            sweep = (az - exit_az) % (2.0 * math.pi)
            if sweep > 2.0 * math.pi - 1e-6:  # a grazing crossing: exit == entry up to noise
                sweep = 0.0
            m = max(int(math.ceil(sweep / step)) - 1, 0)
            arc = exit_az + sweep * np.arange(1, m + 1) / (m + 1)
            parts.append(np.stack([ne[0] + radius * np.cos(arc), ne[1] + radius * np.sin(arc)],
                                  axis=-1))
            run_start = i + 1
        parts.append(np.array([[ne[0] + radius * math.cos(az), ne[1] + radius * math.sin(az)]]))
    if run_start < n and ok[run_start]:
        parts.append(ground[run_start:n][ok[run_start:n]])
    return np.concatenate(parts)


def _cut_root(A: FloatArray, B: FloatArray, C: FloatArray, z0: FloatArray,
              dz: FloatArray) -> FloatArray | None:
    """The largest root in [0, 1] of ``A t^2 + B t + C`` with ``z0 + t dz >= 0`` per row, or None
    when a row has none (numerically doubtful: the caller falls back to bisection)."""
    disc = B * B - 4.0 * A * C
    if np.any(disc < 0.0):
        return None
    sq = np.sqrt(disc)
    with np.errstate(divide="ignore", invalid="ignore"):
        lin = np.abs(A) < 1e-12 * (np.abs(B) + np.abs(C) + 1e-300)
        r1 = np.where(lin, -C / B, (-B - sq) / (2.0 * A))
        r2 = np.where(lin, -C / B, (-B + sq) / (2.0 * A))
    roots = np.stack([r1, r2], axis=1)
    z = z0[:, None] + roots * dz[:, None]
    eps = 1e-9
    good = np.isfinite(roots) & (roots >= -eps) & (roots <= 1.0 + eps) & (z >= -eps)
    if not good.any(axis=1).all():
        return None
    return np.clip(np.where(good, roots, -np.inf).max(axis=1), 0.0, 1.0)


def valid_overlap(geo_map: GeoMap, camera: CameraModel, nav_R_body: FloatArray,
                  camera_ne_m: tuple[float, float], height_agl_m: float,
                  max_slant_range_m: float, min_depression_deg: float,
                  ) -> tuple[float, NDArray[np.int8]] | None:
    """``(valid share, coverage codes)`` of 24 x 24 image samples inside the horizon cut, or
    None when none is inside."""
    h = height_agl_m
    _, rays = grid_rays(camera, 24)
    nav = rays @ (nav_R_body @ body_R_cam(camera)).T
    nav = nav[nav[:, 2] >= cut_sine(h, max_slant_range_m, min_depression_deg)]
    if len(nav) == 0:
        return None
    s = h / nav[:, 2]
    codes = geo_map.coverage_at_ne(np.stack([camera_ne_m[0] + s * nav[:, 0],
                                             camera_ne_m[1] + s * nav[:, 1]], axis=1))
    return float(np.count_nonzero(codes == Coverage.VALID)) / len(codes), codes


def median_footprint_m(camera: CameraModel, nav_R_body: FloatArray, height_agl_m: float,
                       max_slant_range_m: float, min_depression_deg: float) -> float:
    """Median ``sqrt(ground area)`` of a camera pixel inside the horizon cut (m)."""
    h = height_agl_m
    _, rays = grid_rays(camera, 16)
    down = rays @ (nav_R_body @ body_R_cam(camera))[2]
    ok = down >= cut_sine(h, max_slant_range_m, min_depression_deg)
    if not ok.any():
        return h / camera.fx
    return float(np.median((h / down[ok]) / (camera.fx * rays[ok, 2] * np.sqrt(down[ok]))))
