"""Camera-pixel <-> ground-point correspondences for one frame, by matching it to a rendered view.

The reference view is rendered (:func:`vision.render.render_reference_view`) at the pose the
autopilot reports for the frame — GPS position, AHRS attitude, baro height, the *nominal* camera.
The camera image and the rendered view are two perspective images of the same flat ground, so
they are related by a homography whatever the mount or clock error: SIFT (or ORB) features are
matched with Lowe's ratio test and verified by a RANSAC homography; every inlier's reference pixel
is mapped to the ground through the render's exact pixel -> ground mapping
(:meth:`vision.render.RenderedView.ground_from_pixel`). The pose error of the render moves
*where* the ground points appear, never *which* ground point a reference pixel shows, so the
pairs are unbiased by the errors the calibration is after.

Outputs are :class:`FrameCorrespondences`: observed camera pixels (distorted, centre convention)
and ground north/east in the map's NED frame (metres).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.errors import InputError
from vision.camera import CameraModel
from vision.maps.base import GeoMap
from vision.render import render_reference_view

FloatArray = NDArray[np.float64]
DETECTORS = ("sift", "orb")
_SEED = 7_000_001


@dataclass(frozen=True, slots=True, eq=False)
class FrameCorrespondences:
    """Inlier pairs of one frame: ``uv_px`` (N, 2) camera pixels, ``ground_ne_m`` (N, 2) metres.

    ``t_camera_s`` is the capture time on the **camera** clock (the calibration solves the offset
    to the autopilot's); ``frame_index`` the frame's index in its video (-1 if unknown).
    """

    t_camera_s: float
    uv_px: FloatArray
    ground_ne_m: FloatArray
    frame_index: int = -1

    def __post_init__(self) -> None:
        uv, g = np.asarray(self.uv_px, float), np.asarray(self.ground_ne_m, float)
        if uv.ndim != 2 or uv.shape[1] != 2 or uv.shape != g.shape:
            raise InputError(f"frame {self.frame_index}: uv_px {uv.shape} and ground_ne_m "
                             f"{g.shape} must both be (N, 2)")
        if not (np.all(np.isfinite(uv)) and np.all(np.isfinite(g)) and np.isfinite(self.t_camera_s)):
            raise InputError(f"frame {self.frame_index}: correspondences contain NaN or inf")
        object.__setattr__(self, "uv_px", uv)
        object.__setattr__(self, "ground_ne_m", g)

    def __len__(self) -> int:
        return int(self.uv_px.shape[0])


@dataclass(frozen=True, slots=True)
class MatchSettings:
    """Feature matching settings: detector ``sift`` or ``orb``, features per image, Lowe ratio,
    RANSAC reprojection threshold (px), fewest inliers that make a usable frame, horizon cut."""

    detector: str = "sift"
    max_features: int = 1500
    ratio: float = 0.8
    ransac_px: float = 3.0
    min_inliers: int = 20
    max_slant_range_m: float = 600.0
    min_depression_deg: float = 8.0

    def __post_init__(self) -> None:
        if self.detector not in DETECTORS:
            raise InputError(f"calibration detector {self.detector!r} is not one of "
                             + ", ".join(DETECTORS))


class CorrespondenceExtractor:
    """Matches camera frames to reference views rendered from the map (see the module docstring)."""

    def __init__(self, geo_map: GeoMap, camera: CameraModel, settings: MatchSettings | None = None
                 ) -> None:
        self.geo_map, self.camera = geo_map, camera
        self.settings = settings or MatchSettings()
        s = self.settings
        if s.detector == "sift":
            self._det: cv2.Feature2D = cv2.SIFT.create(nfeatures=s.max_features)
            self._norm = cv2.NORM_L2
        else:
            self._det = cv2.ORB.create(nfeatures=s.max_features, nlevels=1, fastThreshold=6)
            self._norm = cv2.NORM_HAMMING
        self._matcher = cv2.BFMatcher(self._norm)

    def _points(self, kps: Sequence[cv2.KeyPoint], idx: list[int]) -> FloatArray:
        """Keypoint positions in the pixel-centre convention.

        OpenCV's SIFT reports an octave-o keypoint at ``pt_o 2^o``; its centre sits at
        ``(pt_o + 0.5) 2^o - 0.5`` (the shift :func:`vision.localize.features.detect` applies too).
        """
        xy = np.array([kps[i].pt for i in idx], dtype=float).reshape(-1, 2)
        if self.settings.detector == "sift":
            octave = np.array([_sift_octave(kps[i].octave) for i in idx], dtype=float)
            xy += (0.5 * (2.0**octave - 1.0))[:, None]
        return xy

    def extract(self, image: NDArray[np.uint8], t_camera_s: float, nav_R_body: FloatArray,
                camera_ne_m: tuple[float, float], height_agl_m: float, frame_index: int = -1
                ) -> FrameCorrespondences | None:
        """Correspondences of one frame at the reported pose; None when too few inliers."""
        s = self.settings
        view = render_reference_view(self.geo_map, self.camera, nav_R_body, camera_ne_m,
                                     height_agl_m, s.max_slant_range_m, s.min_depression_deg)
        if view.valid_fraction < 0.05:
            return None
        ref_mask = cv2.erode(view.valid.astype(np.uint8) * 255, np.ones((9, 9), np.uint8))
        cam_gray = _gray(image)
        cam_mask = (cam_gray > 0).astype(np.uint8) * 255
        kr, dr = self._det.detectAndCompute(_gray(view.image), ref_mask)
        kc, dc = self._det.detectAndCompute(cam_gray, cam_mask)
        if dr is None or dc is None or len(kr) < s.min_inliers or len(kc) < s.min_inliers:
            return None
        pairs = self._matcher.knnMatch(dc, dr, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < s.ratio * p[1].distance]
        if len(good) < s.min_inliers:
            return None
        uv_cam = self._points(kc, [m.queryIdx for m in good])
        uv_ref = self._points(kr, [m.trainIdx for m in good])
        cv2.setRNGSeed(_SEED + max(frame_index, 0))  # RANSAC sampling: same frame, same pairs
        H, inl = cv2.findHomography(uv_cam, uv_ref, cv2.USAC_MAGSAC, s.ransac_px,
                                    maxIters=2000, confidence=0.999)
        if H is None or inl is None or int(inl.sum()) < s.min_inliers:
            return None
        ok = inl.ravel().astype(bool)
        hit = view.ground_from_pixel(uv_ref[ok])
        keep = hit.valid
        if int(keep.sum()) < s.min_inliers:
            return None
        ground = np.stack([hit.north_m[keep], hit.east_m[keep]], axis=1)
        return FrameCorrespondences(float(t_camera_s), uv_cam[ok][keep], ground, frame_index)


def _sift_octave(octave: int) -> int:
    o = octave & 255
    return o - 256 if o >= 128 else o


def _gray(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    img = np.asarray(image)
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img, np.uint8)
