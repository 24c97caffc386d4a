"""Pinhole camera with Brown-Conrady distortion, its body mount, and ray-ground geometry.

Frames (``docs/conventions.md``): the camera frame is OpenCV's (x right, y down, z along the optical
axis); body is FRD; nav is local NED. Pixel coordinates ``(u, v)`` have their origin at the
**centre** of the top-left pixel (OpenCV convention): pixel ``(i, j)`` (column, row) covers
``[i - 0.5, i + 0.5] x [j - 0.5, j + 0.5]``. The principal point ``(cx, cy)`` defaults to
``((width - 1) / 2, (height - 1) / 2)``.

Mount: start from the camera looking along body x with image-right along body y (right wing) and
image-down along body z; then tilt the optical axis down by ``tilt_down_deg`` (a rotation about the
camera x axis), then roll about the optical axis by ``mount_roll_deg``, then yaw about the body z
axis by ``mount_yaw_deg``::

    body_R_cam = Rz(mount_yaw) @ M @ Rx_cam(-tilt) @ Rz_cam(mount_roll)

with ``M = [[0,0,1],[1,0,0],[0,1,0]]`` (camera z -> body x, camera x -> body y, camera y -> body z).
With tilt 90 the optical axis is body +z (straight down) and image-up (camera -y) is body +x (nose).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError
from fusion.rotations import rot_x, rot_z

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_CAM0_TO_BODY = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Intrinsics (pixels), distortion (OpenCV k1, k2, p1, p2, k3) and body mount (degrees)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    tilt_down_deg: float = 45.0
    mount_roll_deg: float = 0.0
    mount_yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3",
                     "tilt_down_deg", "mount_roll_deg", "mount_yaw_deg"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"camera: {name} must be finite")
        if self.width < 8 or self.height < 8:
            raise InputError(f"camera: image size {self.width}x{self.height} is too small")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError("camera: fx and fy must be positive")
        if not -90.0 <= self.tilt_down_deg <= 90.0:
            raise InputError(f"camera: tilt_down_deg {self.tilt_down_deg} outside [-90, 90]")

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_hfov(
        cls, width: int, height: int, hfov_deg: float, tilt_down_deg: float = 45.0, **kw: float
    ) -> CameraModel:
        """Square pixels, principal point at the image centre, focal length from the horizontal FOV."""
        if not 1.0 < hfov_deg < 179.0:
            raise InputError(f"camera: hfov_deg {hfov_deg} outside (1, 179)")
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width=width, height=height, fx=f, fy=f, cx=(width - 1) / 2.0,
                   cy=(height - 1) / 2.0, tilt_down_deg=tilt_down_deg, **kw)  # type: ignore[arg-type]

    @classmethod
    def default(cls) -> CameraModel:
        """The benchmark camera: 640x480, 60 deg horizontal FOV, 45 deg tilt, no distortion."""
        return cls.from_hfov(640, 480, 60.0, tilt_down_deg=45.0)

    @property
    def K(self) -> FloatArray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> FloatArray:
        """OpenCV distortion vector ``(k1, k2, p1, p2, k3)``."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    @property
    def has_distortion(self) -> bool:
        return any(getattr(self, n) != 0.0 for n in ("k1", "k2", "p1", "p2", "k3"))

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.fx))

    @property
    def body_R_cam(self) -> FloatArray:
        """Rotation taking camera-frame vectors into body FRD (see module docstring)."""
        tilt = math.radians(self.tilt_down_deg)
        return (
            rot_z(math.radians(self.mount_yaw_deg))
            @ _CAM0_TO_BODY
            @ rot_x(-tilt)
            @ rot_z(math.radians(self.mount_roll_deg))
        )

    def with_mount(self, **changes: float) -> CameraModel:
        """A copy with other mount angles (or intrinsics)."""
        return replace(self, **changes)  # type: ignore[arg-type]

    # ---------------------------------------------------------------- projection
    def _distort_normalised(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return xd, yd

    def _undistort_normalised(self, xd: FloatArray, yd: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Invert :meth:`_distort_normalised` by Newton's method (analytic 2x2 Jacobian).

        Converges quadratically inside the lens's monotonic zone (round trip < 1e-9 normalised
        units for ordinary lenses); a singular Jacobian (beyond the fold of a strong lens) takes no
        step instead of producing NaN.
        """
        if not self.has_distortion:
            return xd, yd
        k1, k2, k3, p1, p2 = self.k1, self.k2, self.k3, self.p1, self.p2
        x, y = np.array(xd, dtype=float, copy=True), np.array(yd, dtype=float, copy=True)
        for _ in range(12):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            d_radial = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3)  # d radial / d r2
            ex = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
            ey = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
            j11 = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
            j22 = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
            j12 = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y  # = j21
            det = j11 * j22 - j12 * j12
            ok = np.abs(det) > 1e-12
            safe = np.where(ok, det, 1.0)
            x = x - np.where(ok, (j22 * ex - j12 * ey) / safe, 0.0)
            y = y - np.where(ok, (j11 * ey - j12 * ex) / safe, 0.0)
            if float(np.max(np.abs(ex), initial=0.0)) < 1e-13 and float(
                np.max(np.abs(ey), initial=0.0)
            ) < 1e-13:
                break
        return x, y

    def pixel_from_cam_point(self, p_cam: ArrayLike) -> tuple[FloatArray, BoolArray]:
        """Project camera-frame points ``(..., 3)`` to pixels ``(..., 2)``.

        ``valid`` is False for points behind the camera (z <= 0) or outside the image; the pixel
        of an invalid point is NaN only when z <= 0.
        """
        p = np.asarray(p_cam, dtype=float)
        z = p[..., 2]
        in_front = z > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(in_front, p[..., 0] / np.where(in_front, z, 1.0), np.nan)
            y = np.where(in_front, p[..., 1] / np.where(in_front, z, 1.0), np.nan)
        xd, yd = self._distort_normalised(x, y)
        u = self.fx * xd + self.cx
        v = self.fy * yd + self.cy
        uv = np.stack([u, v], axis=-1)
        valid = in_front & self.pixel_in_image(uv)
        return uv, valid

    def pixel_in_image(self, uv: ArrayLike) -> BoolArray:
        """True for pixels inside the image area ``[-0.5, width-0.5) x [-0.5, height-0.5)``."""
        uv = np.asarray(uv, dtype=float)
        with np.errstate(invalid="ignore"):
            return (
                (uv[..., 0] >= -0.5) & (uv[..., 0] < self.width - 0.5)
                & (uv[..., 1] >= -0.5) & (uv[..., 1] < self.height - 0.5)
            )

    def cam_ray_from_pixel(self, uv: ArrayLike) -> FloatArray:
        """Unit viewing rays ``(..., 3)`` in the camera frame for pixels ``(..., 2)`` (distortion removed)."""
        uv = np.asarray(uv, dtype=float)
        xd = (uv[..., 0] - self.cx) / self.fx
        yd = (uv[..., 1] - self.cy) / self.fy
        x, y = self._undistort_normalised(xd, yd)
        rays = np.stack([x, y, np.ones_like(x)], axis=-1)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)

    def nav_rays_from_pixel(self, uv: ArrayLike, nav_R_body: FloatArray) -> FloatArray:
        """Unit viewing rays in NED for pixels, given the body attitude ``nav_R_body``."""
        nav_R_cam = np.asarray(nav_R_body, dtype=float) @ self.body_R_cam
        return self.cam_ray_from_pixel(uv) @ nav_R_cam.T

    # ---------------------------------------------------------------- TOML
    def to_toml(self) -> str:
        """The camera as a camera TOML file (parses back equal with :func:`camera_from_toml`)."""
        keys = ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3",
                "tilt_down_deg", "mount_roll_deg", "mount_yaw_deg")
        lines = ["# fbnav camera model (pixels; mount angles in degrees; docs/conventions.md)"]
        for k in keys:
            v = getattr(self, k)
            lines.append(f"{k} = {v!r}" if isinstance(v, float) else f"{k} = {v}")
        return "\n".join(lines) + "\n"


@dataclass(frozen=True, slots=True)
class GroundHit:
    """Result of intersecting viewing rays with a horizontal ground plane.

    ``north_m, east_m`` are the ground points in NED (NaN never appears: invalid rays carry the
    camera's own position). ``slant_range_m`` is the distance camera->point (inf when invalid);
    ``valid`` is False for rays that point above the horizon cut (depression angle below the limit)
    or hit the ground beyond the maximum slant range.
    """

    north_m: FloatArray
    east_m: FloatArray
    slant_range_m: FloatArray
    depression_rad: FloatArray
    valid: BoolArray


def intersect_ground(
    rays_nav: ArrayLike,
    camera_ne_m: tuple[float, float],
    height_agl_m: float,
    max_slant_range_m: float = 600.0,
    min_depression_deg: float = 8.0,
) -> GroundHit:
    """Intersect unit NED rays ``(..., 3)`` from a camera ``height_agl_m`` above flat ground.

    The horizon cut: a ray is valid only if it points at least ``min_depression_deg`` below the
    horizon and meets the ground within ``max_slant_range_m``.
    """
    if not (math.isfinite(height_agl_m) and height_agl_m > 0.0):
        raise InputError(f"height above ground {height_agl_m} m must be positive")
    r = np.asarray(rays_nav, dtype=float)
    down = r[..., 2]
    horiz = np.hypot(r[..., 0], r[..., 1])
    depression = np.arctan2(down, horiz)
    steep_enough = depression >= math.radians(min_depression_deg)
    safe_down = np.where(down > 1e-12, down, 1.0)
    s = np.where(down > 1e-12, height_agl_m / safe_down, np.inf)
    valid = steep_enough & (s <= max_slant_range_m)
    s_used = np.where(valid, s, 0.0)
    north = camera_ne_m[0] + s_used * r[..., 0]
    east = camera_ne_m[1] + s_used * r[..., 1]
    return GroundHit(north, east, np.where(valid, s, np.inf), depression, valid)


def pixel_from_ground(
    camera: CameraModel,
    nav_R_body: FloatArray,
    camera_ne_m: tuple[float, float],
    height_agl_m: float,
    ground_ne_m: ArrayLike,
) -> tuple[FloatArray, BoolArray]:
    """Project ground points ``(..., 2)`` (north, east on the flat ground) into the image."""
    g = np.asarray(ground_ne_m, dtype=float)
    p_nav = np.stack(
        [g[..., 0] - camera_ne_m[0], g[..., 1] - camera_ne_m[1], np.full(g.shape[:-1], height_agl_m)],
        axis=-1,
    )
    nav_R_cam = np.asarray(nav_R_body, dtype=float) @ camera.body_R_cam
    return camera.pixel_from_cam_point(p_nav @ nav_R_cam)


_TOML_KEYS = {"width", "height", "fx", "fy", "cx", "cy", "hfov_deg", "k1", "k2", "k3", "p1", "p2",
              "tilt_down_deg", "mount_roll_deg", "mount_yaw_deg"}


def camera_from_toml(text: str, source: str = "<camera>") -> CameraModel:
    """Parse a camera TOML (``fx, fy, cx, cy`` or ``hfov_deg``; see ``docs/conventions.md``)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML ({exc})") from None
    unknown = sorted(set(data) - _TOML_KEYS)
    if unknown:
        raise InputError(f"{source}: unknown camera key(s) {', '.join(unknown)}")
    for k, v in data.items():
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise InputError(f"{source}: camera key {k} must be a number, got {v!r}")
    if "width" not in data or "height" not in data:
        raise InputError(f"{source}: camera needs width and height")
    w, h = data.pop("width"), data.pop("height")
    if not isinstance(w, int) or not isinstance(h, int):
        raise InputError(f"{source}: width and height must be integers")
    mount = {k: float(data.pop(k)) for k in ("tilt_down_deg", "mount_roll_deg", "mount_yaw_deg")
             if k in data}
    dist = {k: float(data.pop(k)) for k in ("k1", "k2", "k3", "p1", "p2") if k in data}
    try:
        if "hfov_deg" in data:
            if "fx" in data or "fy" in data:
                raise InputError(f"{source}: give either hfov_deg or fx/fy, not both")
            cam = CameraModel.from_hfov(w, h, float(data["hfov_deg"]), **mount, **dist)
            centre = {k: float(data[k]) for k in ("cx", "cy") if k in data}
            return replace(cam, **centre) if centre else cam  # type: ignore[arg-type]
        missing = [k for k in ("fx", "fy") if k not in data]
        if missing:
            raise InputError(f"{source}: camera needs fx and fy, or hfov_deg")
        return CameraModel(
            width=w, height=h, fx=float(data["fx"]), fy=float(data["fy"]),
            cx=float(data.get("cx", (w - 1) / 2.0)), cy=float(data.get("cy", (h - 1) / 2.0)),
            **mount, **dist,
        )
    except InputError as exc:
        msg = str(exc)
        raise InputError(msg if msg.startswith(source) else f"{source}: {msg}") from None


def load_camera(path: str | Path) -> CameraModel:
    """Read a camera TOML file; one-line :class:`InputError` if missing or malformed."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{p}: cannot read camera file ({exc.strerror})") from None
    return camera_from_toml(text, str(p))
