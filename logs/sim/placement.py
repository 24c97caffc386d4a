"""Place a simulated flight on a map so the camera sees valid imagery.

:func:`place_on_map` searches a rotation about the track's start and a translation (metres, the
map's local NED frame) that keep every camera position inside the map's bounding box and maximise
the **mean footprint valid fraction**: per camera frame, the share of the image (sampled as a pixel
grid) that sees ground inside the horizon cut *and* lands on valid imagery
(:func:`vision.footprint.footprint_valid_fraction`). Gaps matter: the Turku tiles' centroid lies in
a missing tile, so centring the track on the map is a poor placement.

Why it is fast: rotating the track about the vertical axis (yaw + rotation, see
:meth:`~logs.sim.trajectory.Trajectory.transformed`) rotates every frame's ground footprint
rigidly with it, and translating it translates the footprints. So the footprint sample points are
computed once per frame, and for one rotation the mean valid fraction over **all** translations
of a grid is a single cross-correlation (FFT) of the map's validity raster with a kernel holding
each frame's sample points weighted ``1 / (frames x valid rays of that frame)``.

Stages: (1) ``n_rotations`` rotations, every translation on a ``search_step_m`` grid (FFT on a
raster of that cell size: nearest-cell validity); (2) rotations at 1/8 steps around the two best;
(3) each of the best few re-searched over +-1 coarse step of translation on a raster three times
finer (direct point lookups, all frames); (4) those candidates scored exactly with
``geo_map.valid_at_ne`` (the definition of ``footprint_valid_fraction``, vectorised over frames);
the best one's per-frame fractions are computed with
:func:`vision.footprint.footprint_valid_fraction` itself and returned.

The camera flies ``height_agl_m`` of the trajectory above the map's (flat) ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.errors import InputError, MapError
from fusion.rotations import nav_R_body_from_euler
from logs.sim.trajectory import Trajectory
from vision.camera import CameraModel
from vision.footprint import cut_sine, footprint_valid_fraction, grid_rays
from vision.maps.base import GeoMap

FloatArray = NDArray[np.float64]

USABLE_VALID_FRACTION = 0.8
"""A frame is *usable* when at least this share of its true footprint is on valid imagery."""

_SEARCH_GRID = 12  # pixel grid per frame in the raster stages
_EXACT_GRID = 24  # pixel grid per frame in the exact re-scoring
_N_EXACT = 4  # candidates re-scored exactly


@dataclass(frozen=True, slots=True, eq=False)
class Placement:
    """Where to put a trajectory on a map: ``traj.transformed(rotation_rad, north_m, east_m)``.

    ``rotation_rad`` turns the track about its start (positive clockwise from above, like yaw);
    ``north_m, east_m`` then translate it (metres, map NED). ``per_frame_valid`` is the footprint
    valid fraction of each camera frame at ``frame_t_s`` (trajectory clock, ``frame_rate_hz``);
    ``valid_fraction_mean`` their mean; ``usable_fraction`` the share of frames with at least
    ``USABLE_VALID_FRACTION`` (80 %) of the footprint on valid imagery.
    """

    rotation_rad: float
    north_m: float
    east_m: float
    valid_fraction_mean: float
    usable_fraction: float
    per_frame_valid: FloatArray
    frame_t_s: FloatArray

    def apply(self, traj: Trajectory) -> Trajectory:
        """The placed trajectory."""
        return traj.transformed(self.rotation_rad, self.north_m, self.east_m)


@dataclass(frozen=True, slots=True)
class _Frames:
    """Camera frames of the untransformed track, relative to its start point ``start_ne``."""

    t_s: FloatArray
    track_rel: FloatArray  # (N, 2) every truth position minus start (for the bounds)
    pts_rel: FloatArray  # (F, G, 2) footprint sample points minus start
    hit: NDArray[np.bool_]  # (F, G) rays inside the horizon cut
    start_ne: tuple[float, float]


def _frames(traj: Trajectory, camera: CameraModel, frame_rate_hz: float, grid: int,
            max_slant_range_m: float, min_depression_deg: float) -> _Frames:
    t = traj.t_s[0] + np.arange(int(math.floor(traj.duration_s * frame_rate_hz + 1e-9)) + 1) \
        / frame_rate_hz
    st = traj.at(t)
    _, rays_cam = grid_rays(camera, grid)
    start = (float(traj.north_m[0]), float(traj.east_m[0]))
    cam = np.stack([st.north_m - start[0], st.east_m - start[1]], axis=-1)
    pts = np.zeros((t.size, rays_cam.shape[0], 2))
    hit = np.zeros((t.size, rays_cam.shape[0]), bool)
    for f in range(t.size):
        h = float(st.height_agl_m[f])
        nav_R_cam = nav_R_body_from_euler(float(st.roll_rad[f]), float(st.pitch_rad[f]),
                                          float(st.yaw_rad[f])) @ camera.body_R_cam
        nav = rays_cam @ nav_R_cam.T
        hit[f] = nav[:, 2] >= cut_sine(h, max_slant_range_m, min_depression_deg)
        s = h / np.where(hit[f], nav[:, 2], 1.0)
        pts[f] = cam[f] + np.where(hit[f, :, None], s[:, None] * nav[:, :2], 0.0)
    track = np.stack([traj.north_m - start[0], traj.east_m - start[1]], axis=-1)
    return _Frames(t, track, pts, hit, start)


def _rot(points: FloatArray, angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.stack([c * points[..., 0] - s * points[..., 1],
                     s * points[..., 0] + c * points[..., 1]], axis=-1)


@dataclass(frozen=True, slots=True)
class _Raster:
    """Map validity on cells of ``step`` metres; cell (i, j) centre at origin + (i, j + 0.5) step."""

    valid: FloatArray  # (Nn, Ne), 1.0 where the cell centre has valid imagery
    origin: tuple[float, float]  # north, east of the cells' lower-left corner
    step: float


def _validity_raster(geo_map: GeoMap, step: float) -> _Raster:
    n0, n1, e0, e1 = geo_map.bounds_ne
    nn = int(math.ceil((n1 - n0) / step))
    ne = int(math.ceil((e1 - e0) / step))
    cn = n0 + (np.arange(nn) + 0.5) * step
    ce = e0 + (np.arange(ne) + 0.5) * step
    grid = np.stack(np.meshgrid(cn, ce, indexing="ij"), axis=-1)
    return _Raster(geo_map.valid_at_ne(grid).astype(float), (n0, e0), step)


def _window(a: FloatArray, lo: tuple[int, int], shape: tuple[int, int]) -> FloatArray:
    """``a[lo[0]:lo[0]+shape[0], lo[1]:lo[1]+shape[1]]`` with zeros outside ``a``."""
    out = np.zeros(shape)
    i0, j0 = max(lo[0], 0), max(lo[1], 0)
    i1, j1 = min(lo[0] + shape[0], a.shape[0]), min(lo[1] + shape[1], a.shape[1])
    if i1 > i0 and j1 > j0:
        out[i0 - lo[0]:i1 - lo[0], j0 - lo[1]:j1 - lo[1]] = a[i0:i1, j0:j1]
    return out


def _best_translations(
    frames: _Frames, weights: FloatArray, raster: _Raster, bounds: tuple[float, float, float, float],
    angle: float, keep: int,
) -> list[tuple[float, float, float]]:
    """For one rotation: the ``keep`` best ``(score, u_n, u_e)`` where ``u`` is where the track's
    start goes (metres, map NED) and score the raster estimate of the mean valid fraction."""
    r = raster.step
    cam = _rot(frames.track_rel, angle)
    pts = _rot(frames.pts_rel[frames.hit], angle)
    w = weights[frames.hit]
    n0, n1, e0, e1 = bounds
    u_lo = np.array([n0 - cam[:, 0].min(), e0 - cam[:, 1].min()])
    u_hi = np.array([n1 - cam[:, 0].max(), e1 - cam[:, 1].max()])
    if np.any(u_hi < u_lo):
        return []
    q0 = np.floor(pts.min(axis=0) / r) * r
    kidx = np.floor((pts - q0) / r).astype(int)
    kshape = tuple(int(v) for v in kidx.max(axis=0) + 1)
    kernel = np.zeros(kshape)
    np.add.at(kernel, (kidx[:, 0], kidx[:, 1]), w)
    # u = V0 - Q0 + r * m puts point q into raster cell kidx(q) + m
    base = np.asarray(raster.origin) - q0
    m_lo = np.ceil((u_lo - base) / r + 1e-9).astype(int)  # strictly inside: rounding margin
    m_hi = np.floor((u_hi - base) / r - 1e-9).astype(int)
    if np.any(m_hi < m_lo):
        return []
    n_m = m_hi - m_lo + 1
    win = _window(raster.valid, (int(m_lo[0]), int(m_lo[1])),
                  (int(n_m[0]) + kshape[0] - 1, int(n_m[1]) + kshape[1] - 1))
    from scipy.signal import fftconvolve  # imported here: scipy.signal takes ~1.5 s to import

    score = fftconvolve(win, kernel[::-1, ::-1], mode="valid")  # = correlation, shape n_m
    flat = np.argsort(score, axis=None)[::-1][:keep]
    out = []
    for b in flat:
        bi, bj = np.unravel_index(b, score.shape)
        u = base + r * (m_lo + np.array([bi, bj]))
        out.append((float(score[bi, bj]), float(u[0]), float(u[1])))
    return out


def _lookup_scores(frames: _Frames, weights: FloatArray, raster: _Raster, angle: float,
                   u_candidates: FloatArray) -> FloatArray:
    """Raster estimate of the mean valid fraction for each start position ``u`` (K, 2)."""
    pts = _rot(frames.pts_rel[frames.hit], angle)
    w = weights[frames.hit]
    out = np.empty(len(u_candidates))
    nn, ne = raster.valid.shape
    for k, u in enumerate(u_candidates):
        i = np.floor((pts[:, 0] + u[0] - raster.origin[0]) / raster.step).astype(int)
        j = np.floor((pts[:, 1] + u[1] - raster.origin[1]) / raster.step).astype(int)
        ok = (i >= 0) & (i < nn) & (j >= 0) & (j < ne)
        out[k] = float(np.sum(w[ok] * raster.valid[i[ok], j[ok]]))
    return out


def _exact_mean(frames: _Frames, geo_map: GeoMap, angle: float, u: FloatArray) -> float:
    """Mean footprint valid fraction with ``geo_map.valid_at_ne`` (no raster), all frames."""
    pts = _rot(frames.pts_rel, angle) + u
    valid = np.zeros(frames.hit.shape, bool)
    valid[frames.hit] = geo_map.valid_at_ne(pts[frames.hit])
    n_hit = frames.hit.sum(axis=1)
    per_frame = np.where(n_hit > 0, valid.sum(axis=1) / np.maximum(n_hit, 1), 0.0)
    return float(per_frame.mean())


def _per_frame_valid(traj: Trajectory, geo_map: GeoMap, camera: CameraModel,
                     frame_t_s: FloatArray, angle: float, north_m: float, east_m: float,
                     max_slant_range_m: float, min_depression_deg: float) -> FloatArray:
    st = traj.transformed(angle, north_m, east_m).at(frame_t_s)
    return np.array([
        footprint_valid_fraction(
            geo_map, camera, st.nav_R_body(f), (float(st.north_m[f]), float(st.east_m[f])),
            float(st.height_agl_m[f]), max_slant_range_m, min_depression_deg, grid=_EXACT_GRID)
        for f in range(frame_t_s.size)
    ])


def place_on_map(
    traj: Trajectory,
    geo_map: GeoMap,
    camera: CameraModel,
    frame_rate_hz: float = 5.0,
    n_rotations: int = 12,
    search_step_m: float | None = None,
    max_slant_range_m: float = 600.0,
    min_depression_deg: float = 8.0,
) -> Placement:
    """Search the rotation and translation that maximise the mean footprint valid fraction.

    Camera frames are taken at ``frame_rate_hz`` on the trajectory clock. ``search_step_m`` is
    the coarse translation grid and validity-raster cell (default: 1/150 of the map's larger
    extent, clamped to [2, 40] m; the refinement works at a third of it). Raises
    :class:`~fusion.errors.MapError` when no rotation keeps the whole track inside the map's
    bounds, :class:`~fusion.errors.InputError` for bad arguments.
    """
    if not (math.isfinite(frame_rate_hz) and 0.0 < frame_rate_hz <= traj.rate_hz):
        raise InputError(f"frame_rate_hz {frame_rate_hz} must be in (0, {traj.rate_hz:g}]")
    if n_rotations < 1:
        raise InputError(f"n_rotations {n_rotations} must be at least 1")
    n0, n1, e0, e1 = geo_map.bounds_ne
    if search_step_m is None:
        search_step_m = min(max(max(n1 - n0, e1 - e0) / 150.0, 2.0), 40.0)
    if not (math.isfinite(search_step_m) and search_step_m > 0.0):
        raise InputError(f"search_step_m {search_step_m} must be positive")
    cut_sine(100.0, max_slant_range_m, min_depression_deg)  # validates both limits
    frames = _frames(traj, camera, frame_rate_hz, _SEARCH_GRID, max_slant_range_m,
                     min_depression_deg)
    n_hit = frames.hit.sum(axis=1)
    weights = np.where(frames.hit, 1.0 / (frames.t_s.size * np.maximum(n_hit, 1))[:, None], 0.0)
    coarse_raster = _validity_raster(geo_map, search_step_m)

    def search(angle: float, keep: int) -> list[tuple[float, float, float, float]]:
        return [(s, angle, un, ue) for s, un, ue in
                _best_translations(frames, weights, coarse_raster, geo_map.bounds_ne, angle, keep)]

    # (1) coarse rotations x all translations
    step = 2.0 * math.pi / n_rotations
    coarse = [c for k in range(n_rotations) for c in search(k * step, 1)]
    if not coarse:
        extent = (np.ptp(traj.north_m), np.ptp(traj.east_m))
        raise MapError(f"{geo_map.source or geo_map.name}: the {extent[0]:.0f} x {extent[1]:.0f} m "
                       f"track fits inside the map bounds ({n1 - n0:.0f} x {e1 - e0:.0f} m) at none "
                       f"of {n_rotations} rotations")
    # (2) finer rotations around the two best
    candidates = list(coarse)
    for _, angle, _, _ in sorted(coarse, reverse=True)[:2]:
        for j in (-3, -1, 1, 3):
            candidates += search(angle + j * step / 8.0, 1)
    # (3) local translation refinement on a finer raster
    fine_raster = _validity_raster(geo_map, search_step_m / 3.0)
    offsets = np.stack(np.meshgrid(*(np.linspace(-search_step_m, search_step_m, 5),) * 2,
                                   indexing="ij"), axis=-1).reshape(-1, 2)
    refined = []
    for _, angle, un, ue in sorted(candidates, reverse=True)[:_N_EXACT]:
        u = np.array([un, ue]) + offsets
        cam = _rot(frames.track_rel, angle)
        inside = ((u[:, 0] + cam[:, 0].min() >= n0) & (u[:, 0] + cam[:, 0].max() <= n1)
                  & (u[:, 1] + cam[:, 1].min() >= e0) & (u[:, 1] + cam[:, 1].max() <= e1))
        u = u[inside] if inside.any() else np.array([[un, ue]])
        k = int(np.argmax(_lookup_scores(frames, weights, fine_raster, angle, u)))
        refined.append((angle, u[k]))
    # (4) exact scores; the winner's per-frame fractions through footprint_valid_fraction
    angle, u_best = max(refined, key=lambda c: _exact_mean(frames, geo_map, c[0], c[1]))
    north_off = float(u_best[0]) - frames.start_ne[0]
    east_off = float(u_best[1]) - frames.start_ne[1]
    per_frame = _per_frame_valid(traj, geo_map, camera, frames.t_s, angle, north_off, east_off,
                                 max_slant_range_m, min_depression_deg)
    per_frame.setflags(write=False)
    t = frames.t_s.copy()
    t.setflags(write=False)
    return Placement(
        rotation_rad=float((angle + math.pi) % (2.0 * math.pi) - math.pi),
        north_m=north_off, east_m=east_off, valid_fraction_mean=float(per_frame.mean()),
        usable_fraction=float(np.mean(per_frame >= USABLE_VALID_FRACTION)),
        per_frame_valid=per_frame, frame_t_s=t,
    )
