"""Per-pixel ray-casting camera simulator (independent of the reference renderer ``vision.render``).

For every supersampled **distorted** pixel (sub-pixel centres ``u = (i_s + 0.5) / s - 0.5`` in
the OpenCV pixel-centre convention) the camera-frame ray is cached once
(``CameraModel.cam_ray_from_pixel`` undistorts it); each frame rotates the rays to NED with
``nav_R_body @ camera.body_R_cam``, intersects the flat ground ``height_agl_m`` below the camera,
converts the ground point (north, east) to the :class:`~vision.simcam.source.CameraSource`
raster, samples it with ``cv2.remap`` (bilinear, from a per-pixel mip level of a Gaussian pyramid
so the far field does not alias) and box-averages the supersampled image with ``cv2.INTER_AREA``.

The ground intersection is the same test as :func:`vision.camera.intersect_ground` (a unit ray is
valid when ``down >= sin(min_depression)`` and the slant range ``h / down <= max_slant_range``),
written in float32 for speed; ``tests/test_simcam.py`` checks the two agree.

Terrain (``terrain=`` a non-flat :class:`vision.terrain.Terrain`): every sub-pixel ray is
intersected with the terrain instead (a coarse lattice of rays is searched from the camera and
seeds a per-ray Newton refinement, :meth:`~vision.terrain.Terrain.intersect_rays`); the camera
sits ``height_agl_m`` above the map's **reference** elevation, the mip level follows the sub-pixel's
ground footprint ``range / (f sqrt(incidence))``, the horizon cut is the same depression test plus
a terrain hit within the slant range. Occlusion is handled (first hit along the ray); shading by
the slope is not modelled. Without a terrain (or with a ``FlatTerrain``) the flat projective path
runs unchanged.

Pixels whose ray fails the horizon cut get a sky gradient (haze at the cut, blue above); ground
pixels without valid source texture (off the source area, map gap, nodata) get a neutral grey
"unknown terrain" texture anchored to the ground. ``valid`` is True only where every sub-sample
saw valid source texture. Then the level's per-frame effects
(:func:`vision.simcam.appearance.apply_frame_effects`).

Frames: camera = OpenCV (x right, y down, z forward), body = FRD, nav = local NED of the source;
units metres, radians, pixels.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError
from vision.camera import CameraModel
from vision.simcam.appearance import apply_frame_effects, vignette_gain
from vision.simcam.source import CameraSource
from vision.terrain import Terrain, intersect_ray_grid

ImageArray = NDArray[np.uint8]
BoolArray = NDArray[np.bool_]
F32 = NDArray[np.float32]

SKY_HAZE_BGR = (228, 218, 206)
SKY_ZENITH_BGR = (205, 150, 95)
_UNKNOWN_CELL_M = 0.5
_UNKNOWN_SIZE = 256  # a power of two (coordinates are wrapped with a bit mask)
_TERRAIN_STRIDE = 8  # sub-pixels between the coarse ray–terrain searches that seed the rest


def _unknown_texture(seed: int) -> ImageArray:
    """Tileable low-contrast grey texture (periodic FFT-filtered noise, mean 128, std ~7)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6E0]))
    n = _UNKNOWN_SIZE
    f = np.fft.fftfreq(n)
    r2 = f[:, None] ** 2 + f[None, :] ** 2
    out = np.zeros((n, n), float)
    for sigma, amp in ((0.02, 1.0), (0.08, 0.5), (0.3, 0.25)):
        spec = np.fft.fft2(rng.standard_normal((n, n))) * np.exp(-r2 / (2 * sigma**2))
        layer = np.fft.ifft2(spec).real
        out += amp * layer / max(layer.std(), 1e-12)
    grey = np.clip(128 + 7 * out / out.std(), 0, 255)
    return np.round(np.stack([grey - 2, grey, grey + 2], -1)).clip(0, 255).astype(np.uint8)


def _check_pose(nav_R_body: ArrayLike, camera_ne_m: tuple[float, float],
                height_agl_m: float) -> tuple[NDArray[np.float64], float, float, float]:
    R = np.asarray(nav_R_body, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"simulated camera: nav_R_body must be a finite 3x3 matrix, got {R.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise InputError("simulated camera: nav_R_body is not a rotation matrix")
    cn, ce = (float(v) for v in camera_ne_m)
    if not (math.isfinite(cn) and math.isfinite(ce)):
        raise InputError(f"simulated camera: camera position {camera_ne_m} is not finite")
    h = float(height_agl_m)
    if not (math.isfinite(h) and h > 0):
        raise InputError(f"simulated camera: height above ground {height_agl_m} m must be positive")
    return R, cn, ce, h


def _check_undistortion(camera: CameraModel, uv: NDArray[np.float64],
                        rays: NDArray[np.float64]) -> None:
    """InputError if the lens model cannot be inverted over the image (checked on a subset)."""
    idx = np.unique(np.concatenate([np.arange(0, len(uv), 97), [0, len(uv) - 1]]))
    back, _ = camera.pixel_from_cam_point(rays[idx])
    err = np.abs(back - uv[idx]).max() if np.all(np.isfinite(rays[idx])) else math.inf
    if not err < 0.05:
        raise InputError(f"simulated camera: the distortion (k1={camera.k1}, k2={camera.k2}, "
                         f"k3={camera.k3}) cannot be inverted over the image (error {err:.3g} px)")


class SimulatedCamera:
    """Renders what ``camera`` sees of ``source`` from a true pose (see module docstring).

    ``supersample`` sub-samples per pixel side (1..4); ``num_threads`` is the OpenCV thread count
    used inside :meth:`render` (restored afterwards; None leaves OpenCV's setting alone — the output
    does not depend on it); ``max_mip_level`` the coarsest pyramid level used for far-field pixels.
    Memory: the source is held again as BGRA plus its pyramid (~1.8x the source raster).
    """

    def __init__(self, camera: CameraModel, source: CameraSource, supersample: int = 2,
                 num_threads: int | None = 1, max_mip_level: int = 5,
                 terrain: Terrain | None = None) -> None:
        if (isinstance(supersample, bool) or not isinstance(supersample, int)
                or not 1 <= supersample <= 4):
            raise InputError(f"simulated camera: supersample {supersample!r} must be 1, 2, 3 or 4")
        if not 0 <= int(max_mip_level) <= 10:
            raise InputError(f"simulated camera: max_mip_level {max_mip_level} outside 0..10")
        if terrain is not None and not isinstance(terrain, Terrain):
            raise InputError(f"simulated camera: terrain must be a vision.terrain.Terrain, got "
                             f"{type(terrain).__name__}")
        self.camera = camera
        self.source = source
        self.supersample = supersample
        #: ground model; None or a FlatTerrain keeps the flat-ground projective path (unchanged)
        self.terrain = None if terrain is None or terrain.is_flat else terrain
        self.num_threads = num_threads
        s = supersample
        u = (np.arange(camera.width * s) + 0.5) / s - 0.5
        v = (np.arange(camera.height * s) + 0.5) / s - 0.5
        uu, vv = np.meshgrid(u, v)
        rays = camera.cam_ray_from_pixel(np.stack([uu, vv], axis=-1)).reshape(-1, 3)
        _check_undistortion(camera, np.stack([uu, vv], axis=-1).reshape(-1, 2), rays)
        # rays scaled to camera z = 1 (undistorted normalised coordinates, Hs×Ws×2) and 1/norm
        xy1 = rays[:, :2] / rays[:, 2:3]
        self._xy_z1: F32 = np.ascontiguousarray(xy1.reshape(v.size, u.size, 2), dtype=np.float32)
        self._x_z1: F32 = np.ascontiguousarray(xy1[:, 0], dtype=np.float32)
        self._y_z1: F32 = np.ascontiguousarray(xy1[:, 1], dtype=np.float32)
        self._inv_norm: F32 = rays[:, 2].astype(np.float32)
        self._noise_bank: F32 = np.random.default_rng(
            np.random.SeedSequence([source.seed, 0xB4A])
        ).standard_normal(2 * 3 * camera.width * camera.height + 7919, dtype=np.float32)
        r = source.raster
        bgra = np.dstack([r.image, r.valid.astype(np.uint8) * 255])
        self._pyramid: list[ImageArray] = [bgra]
        while len(self._pyramid) <= max_mip_level and min(self._pyramid[-1].shape[:2]) >= 8:
            self._pyramid.append(np.asarray(cv2.pyrDown(self._pyramid[-1]), dtype=np.uint8))
        self._unknown = _unknown_texture(source.seed)
        lvl = source.level
        self._vignette = (vignette_gain(camera.width, camera.height, camera.cx, camera.cy,
                                        lvl.vignetting) if lvl.vignetting > 0 else None)
        self._f_ss = 0.5 * (camera.fx + camera.fy) * s

    def render(
        self,
        nav_R_body: ArrayLike,
        camera_ne_m: tuple[float, float],
        height_agl_m: float,
        rng: np.random.Generator,
        blur_px: float = 0.0,
        blur_angle_rad: float = 0.0,
        max_slant_range_m: float = 600.0,
        min_depression_deg: float = 8.0,
    ) -> tuple[ImageArray, BoolArray]:
        """The camera image (H×W×3 uint8 BGR) and the H×W mask of pixels that saw valid texture.

        ``camera_ne_m`` is the camera's (north, east) in the source's NED frame, ``height_agl_m``
        its height above the flat ground — with a terrain, above the map's reference elevation
        (the camera's NED down is ``-height_agl_m``; its clearance above the ground varies).
        ``rng`` drives the per-frame effects only, so equal inputs and an equally seeded ``rng``
        give identical arrays.
        """
        R, cn, ce, h = _check_pose(nav_R_body, camera_ne_m, height_agl_m)
        if not (math.isfinite(max_slant_range_m) and max_slant_range_m > 0):
            raise InputError(f"simulated camera: max_slant_range_m {max_slant_range_m} must be > 0")
        if not 0.0 <= min_depression_deg < 90.0:
            raise InputError(f"simulated camera: min_depression_deg {min_depression_deg} "
                             "outside [0, 90)")
        if not isinstance(rng, np.random.Generator):
            raise InputError("simulated camera: rng must be a numpy Generator")
        prev = cv2.getNumThreads()
        if self.num_threads is not None:
            cv2.setNumThreads(self.num_threads)
        try:
            img_ss, ok_ss = self._cast(R, cn, ce, h, max_slant_range_m, min_depression_deg)
            s = self.supersample
            W, H = self.camera.width, self.camera.height
            if s > 1:
                img = np.asarray(cv2.resize(img_ss, (W, H), interpolation=cv2.INTER_AREA),
                                 dtype=np.uint8)
                valid = cv2.resize(ok_ss.view(np.uint8) * np.uint8(255), (W, H),
                                   interpolation=cv2.INTER_AREA) == 255
            else:
                img, valid = img_ss, ok_ss
            img = apply_frame_effects(img, self.source.level, rng, blur_px, blur_angle_rad,
                                      self._vignette, self._noise_bank)
        finally:
            if self.num_threads is not None:
                cv2.setNumThreads(prev)
        return img, valid

    def _cast(self, R: NDArray[np.float64], cn: float, ce: float, h: float, max_range: float,
              min_dep_deg: float) -> tuple[ImageArray, BoolArray]:
        """Supersampled BGR image and validity (Hs×Ws) by ray casting."""
        cam = self.camera
        Hs, Ws = cam.height * self.supersample, cam.width * self.supersample
        r = self.source.raster
        g = r.gsd_m
        M = R @ cam.body_R_cam
        d_min = max(math.sin(math.radians(min_dep_deg)), h / max_range)
        if self.terrain is None:
            # ray of pixel (x, y, 1) in NED: M @ (x, y, 1) = (rn, re, rd); it meets the ground at
            # camera + (h / rd) (rn, re), i.e. source pixel = projective map A @ M of (x, y, 1)
            A = np.array([[0.0, h / g, (ce - r.east_min_m) / g],
                          [-h / g, 0.0, (r.north_max_m - cn) / g], [0.0, 0.0, 1.0]])
            xy = cv2.perspectiveTransform(self._xy_z1, A @ M)  # Hs×Ws×2 source pixel (x, y)
            rd = self._x_z1 * np.float32(M[2, 0])
            rd += self._y_z1 * np.float32(M[2, 1])
            rd += np.float32(M[2, 2])
            down = rd * self._inv_norm  # sine of the depression angle of the unit ray
            ground = down >= d_min  # == intersect_ground's valid: depression and slant-range cut
            down2, ground2 = down.reshape(Hs, Ws), ground.reshape(Hs, Ws)

            def at_level(lev: int) -> BoolArray:
                # footprint h / (f * down^1.5) >= 2^l * gsd  <=>  down <= t_l
                t = (h / (self._f_ss * g * 2.0**lev)) ** (2.0 / 3.0)
                return ground2 & (down2 <= t)
        else:
            xy, down2, ground2, footprint = self._cast_terrain(M, cn, ce, h, max_range, min_dep_deg)

            def at_level(lev: int) -> BoolArray:
                return ground2 & (footprint >= np.float32(g * 2.0**lev))
        # sky pixels sample garbage here (finite): they are painted over below
        out = cv2.remap(self._pyramid[0], xy, None, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
        # mip level per pixel: each level overwrites the pixels at or beyond it, so a pixel ends
        # at its own level
        for lev in range(1, len(self._pyramid)):
            band, mask = _row_band(at_level(lev))
            if band is None:
                break
            sc = np.float32(2.0**-lev)
            # cv2.pyrDown centres level-l pixel x on full-resolution pixel x * 2^l
            res = cv2.remap(self._pyramid[lev], xy[band] * sc, None,
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=(0, 0, 0, 0))
            cv2.copyTo(res, mask, out[band])
        alpha = np.asarray(cv2.extractChannel(out, 3), dtype=np.uint8)
        ok = ground2 & (alpha == 255)
        bgr = np.asarray(cv2.cvtColor(out, cv2.COLOR_BGRA2BGR), dtype=np.uint8)
        band, mask = _row_band(ground2 & ~ok)
        if band is not None:  # premultiplied composite over the unknown-terrain texture
            c = _UNKNOWN_CELL_M
            to_unknown = np.array([[g / c, 0.0, (r.east_min_m / c) % _UNKNOWN_SIZE],
                                   [0.0, g / c, (-r.north_max_m / c) % _UNKNOWN_SIZE]])
            # fixed-point maps wrapped with "& 255" (texture side 256) keep remap on its fast path
            m_int, m_frac = cv2.convertMaps(cv2.transform(xy[band], to_unknown), None,  # type: ignore[call-overload]
                                            cv2.CV_16SC2)
            np.bitwise_and(m_int, _UNKNOWN_SIZE - 1, out=m_int)
            unk = cv2.remap(self._unknown, m_int, m_frac, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_WRAP)
            transparency = cv2.merge([255 - alpha[band]] * 3)
            comp = cv2.add(bgr[band], cv2.multiply(unk, transparency, scale=1.0 / 255.0))
            cv2.copyTo(comp, mask, bgr[band])
        band, mask = _row_band(~ground2)
        if band is not None:  # sky gradient: haze at the cut, blue ~30 deg above the horizon
            t = np.clip((d_min - down2[band]) / (d_min + 0.5), 0.0, 1.0)[..., None]
            col = (np.asarray(SKY_HAZE_BGR, np.float32) * (1.0 - t)
                   + np.asarray(SKY_ZENITH_BGR, np.float32) * t)
            cv2.copyTo(np.clip(col + 0.5, 0, 255).astype(np.uint8), mask, bgr[band])
        return bgr, ok

    def _cast_terrain(self, M: NDArray[np.float64], cn: float, ce: float, h: float,
                      max_range: float, min_dep_deg: float) -> tuple[F32, F32, BoolArray, F32]:
        """Ray–terrain intersection of every sub-pixel (see :mod:`vision.terrain`).

        :func:`vision.terrain.intersect_ray_grid`: a coarse lattice (every
        :data:`_TERRAIN_STRIDE` sub-pixels) is searched from the camera and seeds the per-pixel
        refinement. Returns the source pixel coordinates
        (Hs×Ws×2 float32; off-source for misses), the ray's depression sine, the ground mask
        (depression cut, hit within the slant range) and the ground footprint of a sub-pixel (m):
        ``range / (f sqrt(incidence sine))``.
        """
        assert self.terrain is not None
        cam, r, g = self.camera, self.source.raster, self.source.raster.gsd_m
        Hs, Ws = cam.height * self.supersample, cam.width * self.supersample
        rays = np.stack([self._x_z1 * self._inv_norm, self._y_z1 * self._inv_norm,
                         self._inv_norm], axis=-1).astype(np.float64) @ M.T
        hit = intersect_ray_grid(self.terrain, np.array([cn, ce, -h]), rays.reshape(Hs, Ws, 3),
                                 max_range, stride=_TERRAIN_STRIDE)
        hit_pts, hit_range = hit.points_ned.reshape(-1, 3), hit.range_m.reshape(-1)
        hit_valid = hit.valid.reshape(-1)
        down = rays[:, 2]
        ground = hit_valid & (down >= math.sin(math.radians(min_dep_deg)))
        n = np.where(ground, hit_pts[:, 0], r.north_max_m + 1e4)
        e = np.where(ground, hit_pts[:, 1], r.east_min_m - 1e4)
        xy = np.stack([(e - r.east_min_m) / g, (r.north_max_m - n) / g], axis=-1)
        gn, ge = self.terrain.gradient(n, e)
        gn, ge = np.nan_to_num(gn), np.nan_to_num(ge)
        incidence = (down + gn * rays[:, 0] + ge * rays[:, 1]) / np.sqrt(1.0 + gn * gn + ge * ge)
        fp = np.where(ground, hit_range, 0.0) / (self._f_ss * np.sqrt(np.maximum(incidence,
                                                                                    0.02)))
        return (np.ascontiguousarray(xy.reshape(Hs, Ws, 2), dtype=np.float32),
                down.reshape(Hs, Ws).astype(np.float32), ground.reshape(Hs, Ws),
                fp.reshape(Hs, Ws).astype(np.float32))


def _row_band(mask: BoolArray) -> tuple[slice | None, NDArray[np.uint8]]:
    """The rows spanning the True pixels of an H×W mask and the mask over them (uint8 0/1)."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None, np.zeros((0, mask.shape[1]), np.uint8)
    band = slice(int(rows[0]), int(rows[-1]) + 1)
    return band, np.ascontiguousarray(mask[band]).view(np.uint8)


def _rotvec_matrix(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rodrigues: rotation matrix of the rotation vector ``w`` (rad)."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def blur_from_motion(
    camera: CameraModel,
    nav_R_body: ArrayLike,
    height_agl_m: float,
    vel_ned_mps: ArrayLike,
    body_rates_rps: ArrayLike = (0.0, 0.0, 0.0),
    exposure_s: float = 0.004,
) -> tuple[float, float]:
    """Motion-blur length (px) and direction (rad, from image +u towards +v) at the image centre.

    The scene point seen at the principal point (ground hit, or 1 km along the ray when it misses
    the ground) is re-projected after the camera moved by ``vel_ned_mps * exposure_s`` (NED, m/s)
    and the body turned by ``body_rates_rps * exposure_s`` (body p, q, r in rad/s).
    """
    R, _, _, h = _check_pose(nav_R_body, (0.0, 0.0), height_agl_m)
    v = np.asarray(vel_ned_mps, dtype=float).reshape(3)
    w = np.asarray(body_rates_rps, dtype=float).reshape(3)
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(w)) and math.isfinite(exposure_s)
            and exposure_s >= 0):
        raise InputError("blur_from_motion: velocity, rates and exposure must be finite (>= 0 s)")
    ray = camera.nav_rays_from_pixel(np.array([camera.cx, camera.cy]), R)
    dist = h / ray[2] if ray[2] > 1e-3 else 1000.0
    p_nav = ray * min(dist, 1000.0) - np.array([0.0, 0.0, h])  # scene point, camera at (0, 0, -h)

    def project(c_nav: NDArray[np.float64], Rb: NDArray[np.float64]) -> NDArray[np.float64]:
        p_cam = (p_nav - c_nav) @ (Rb @ camera.body_R_cam)
        uv, _ = camera.pixel_from_cam_point(p_cam)
        return np.asarray(uv, dtype=float)

    c0 = np.array([0.0, 0.0, -h])
    uv0 = project(c0, R)
    uv1 = project(c0 + v * exposure_s, R @ _rotvec_matrix(w * exposure_s))
    d = uv1 - uv0
    if not np.all(np.isfinite(d)):
        return 0.0, 0.0
    return float(math.hypot(d[0], d[1])), float(math.atan2(d[1], d[0]))
