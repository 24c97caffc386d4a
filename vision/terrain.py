"""Ground height models (terrain) over a map's local tangent plane, and ray–terrain intersection.

Frames and units (``docs/conventions.md``, ``docs/terrain.md``): positions are in the map's local
NED frame in metres (``north_m, east_m``; ``down`` positive downwards), whose origin lies at the
map's reference elevation ``GeoMap.ground_elevation_amsl_m``. A :class:`Terrain` gives the ground
height in metres AMSL at ``(north_m, east_m)``; its ``reference_amsl_m`` is that map reference,
so the ground surface has NED ``down = reference_amsl_m - height_amsl_m``. The curvature of the
tangent plane (< 3 cm at 600 m) is neglected: heights are taken along the plane's normal.

Models:

* :class:`FlatTerrain` — today's model: the whole ground at the reference elevation. Every caller
  keeps its existing flat-ground code path for it (bit-identical outputs).
* :class:`SlopeTerrain` — a plane with a grade (rise over run) towards an azimuth (procedural, for
  tests and scenarios; exact closed-form intersection).
* :class:`HillTerrain` — a smooth Gaussian hill (procedural).
* :class:`GridTerrain` — a north-up height grid, bilinear; what :func:`load_dem` makes from a
  GeoTIFF DEM. Outside the grid and in nodata holes the height is NaN (unknown ground).

Spec strings (:func:`load_terrain`): a GeoTIFF path, ``builtin:flat``,
``builtin:slope?grade=0.15&azimuth_deg=30[&north_m=0&east_m=0]`` (ground rising towards azimuth
``azimuth_deg``, clockwise from north, ``grade`` metres per metre, at the reference elevation at
``(north_m, east_m)``), ``builtin:hill?height_m=30&sigma_m=150[&north_m=0&east_m=0]``.

Ray–terrain intersection (:meth:`Terrain.intersect_rays`): the altitude of the ray point above the
ground, ``a(t) = -(o_d + t r_d) - u(o_ne + t r_ne)`` (``u`` = height above the reference, ``r`` a
unit ray, ``t`` the range in metres), is driven to zero. Phase 1 is *sphere tracing* for
height fields: with ``G`` the largest grade of the terrain, ``a`` cannot fall faster than
``r_d + G |r_ne|`` per metre of range, so stepping ``a / (r_d + G |r_ne|)`` never passes the first
crossing. Phase 2 is a safeguarded Newton iteration (the local gradient gives ``da/dt``) that keeps
a bracket ``[above, below]`` and falls back to regula falsi (Illinois) inside it. A caller with a
good guess of the range per ray (``t_init``) skips phase 1; rays that do not converge from the
guess are redone from the start. Rays that never meet the ground within ``max_range_m``, leave the
known ground (NaN heights) first, start below the ground, or do not converge report NaN and
``valid`` False — never garbage.
"""

from __future__ import annotations

import math
import warnings
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import InputError, MapError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

BUILTIN_PREFIX = "builtin:"
ALT_TOLERANCE_M = 1e-4
"""Intersections are converged when the ray point is within this height of the ground (m)."""
MAX_DEM_NODES = 4_000_000
"""Largest resampled DEM grid (nodes); a finer DEM over a large map is resampled coarser."""
_SPHERE_STEPS = 400  # only rays still far above the ground keep stepping (grazing rays)
_NEWTON_STEPS = 60
_MAX_NEWTON_FACTOR = 16.0  # a Newton jump is at most this many safe (sphere) steps


class TerrainCoverageWarning(UserWarning):
    """A DEM leaves part of the map without heights (outside its extent or nodata holes)."""


@dataclass(frozen=True, slots=True, eq=False)
class TerrainHit:
    """Result of :meth:`Terrain.intersect_rays` for rays ``(..., 3)``.

    ``points_ned`` ``(..., 3)`` ground points in the map's NED frame (metres; ``down`` relative to
    the reference elevation), ``range_m`` ``(...)`` distance from the ray origin along the unit ray;
    both NaN where ``valid`` is False (no ground met within the range, unknown ground, origin below
    the ground, not converged).
    """

    points_ned: FloatArray
    range_m: FloatArray
    valid: BoolArray

    @property
    def north_m(self) -> FloatArray:
        return self.points_ned[..., 0]

    @property
    def east_m(self) -> FloatArray:
        return self.points_ned[..., 1]


def _ne(north_m: ArrayLike, east_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
    n, e = np.broadcast_arrays(np.asarray(north_m, dtype=float), np.asarray(east_m, dtype=float))
    return n, e


class Terrain(ABC):
    """A ground height model over the map's local tangent plane (see the module docstring)."""

    reference_amsl_m: float
    name: str = "terrain"

    # ------------------------------------------------------------------ the model
    @abstractmethod
    def height_above_reference_m(self, north_m: ArrayLike, east_m: ArrayLike) -> FloatArray:
        """Ground height above the reference elevation (m), NaN where unknown; vectorised."""

    @abstractmethod
    def gradient(self, north_m: ArrayLike, east_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``(d height / d north, d height / d east)`` (m/m), NaN where unknown; vectorised."""

    @property
    @abstractmethod
    def max_grade(self) -> float:
        """An upper bound of the gradient's length over the whole terrain (m/m)."""

    @property
    def is_flat(self) -> bool:
        """True only for :class:`FlatTerrain` (callers then keep their flat-ground code path)."""
        return False

    def height_amsl_m(self, north_m: ArrayLike, east_m: ArrayLike) -> FloatArray:
        """Ground height in metres AMSL at ``(north_m, east_m)`` (broadcast), NaN where unknown."""
        return self.height_above_reference_m(north_m, east_m) + self.reference_amsl_m

    def down_m(self, north_m: ArrayLike, east_m: ArrayLike) -> FloatArray:
        """NED ``down`` coordinate of the ground surface (= minus the height above reference)."""
        return -self.height_above_reference_m(north_m, east_m)

    def ground_points_ned(self, ground_ne_m: ArrayLike) -> FloatArray:
        """3-D NED points ``(..., 3)`` of ground points ``(..., 2)`` (north, east)."""
        g = np.asarray(ground_ne_m, dtype=float)
        return np.concatenate([g, self.down_m(g[..., 0], g[..., 1])[..., None]], axis=-1)

    # ------------------------------------------------------------------ intersection
    def intersect_rays(
        self,
        origin_ned: ArrayLike,
        directions_ned: ArrayLike,
        max_range_m: float = math.inf,
        t_init: ArrayLike | None = None,
    ) -> TerrainHit:
        """First intersection of rays with the ground (see the module docstring).

        ``origin_ned`` ``(3,)`` or ``(..., 3)`` broadcastable to ``directions_ned`` ``(..., 3)``
        (need not be unit length); ``max_range_m`` the longest distance searched; ``t_init``
        ``(...)`` optional guesses of the range (metres along the unit ray).
        """
        o, r, shape = _prepare_rays(origin_ned, directions_ned, max_range_m)
        n = len(r)
        t = np.full(n, np.nan)
        ok = np.zeros(n, bool)
        if n:
            todo = np.arange(n)
            if t_init is not None:
                ti = np.broadcast_to(np.asarray(t_init, dtype=float), shape).reshape(-1)
                good = np.isfinite(ti) & (ti >= 0.0)
                idx = todo[good]
                if idx.size:
                    tt, cc = self._refine(o[idx], r[idx], ti[idx], None, max_range_m)
                    t[idx], ok[idx] = tt, cc
                todo = np.flatnonzero(~ok)
            if todo.size:
                tt, cc = self._from_origin(o[todo], r[todo], max_range_m)
                t[todo], ok[todo] = tt, cc
        t = np.where(ok, t, np.nan)
        pts = np.where(ok[:, None], o + t[:, None] * r, np.nan)
        return TerrainHit(pts.reshape(*shape, 3), t.reshape(shape), ok.reshape(shape))

    def _altitude(self, o: FloatArray, r: FloatArray, t: FloatArray) -> FloatArray:
        p = o + t[:, None] * r
        return -p[:, 2] - self.height_above_reference_m(p[:, 0], p[:, 1])

    def _from_origin(self, o: FloatArray, r: FloatArray,
                     max_range: float) -> tuple[FloatArray, BoolArray]:
        """Sphere tracing from the origin, then the safeguarded Newton refinement."""
        n = len(r)
        t = np.zeros(n)
        a = self._altitude(o, r, t)
        rate_max = r[:, 2] + self.max_grade * np.hypot(r[:, 0], r[:, 1])
        alive = np.isfinite(a) & (a > 0.0) & (rate_max > 1e-12)
        for _ in range(_SPHERE_STEPS):
            step = alive & (a > 0.5)
            if not step.any():
                break
            idx = np.flatnonzero(step)
            t[idx] += a[idx] / rate_max[idx]
            a[idx] = self._altitude(o[idx], r[idx], t[idx])
            gone = ~np.isfinite(a[idx]) | (t[idx] > max_range)
            alive[idx[gone]] = False
        idx = np.flatnonzero(alive)
        out_t, out_ok = np.full(n, np.nan), np.zeros(n, bool)
        if idx.size:
            tt, cc = self._refine(o[idx], r[idx], t[idx], a[idx], max_range, from_above=True)
            out_t[idx], out_ok[idx] = tt, cc
        return out_t, out_ok

    def _refine(self, o: FloatArray, r: FloatArray, t0: FloatArray, a0: FloatArray | None,
                max_range: float, from_above: bool = False) -> tuple[FloatArray, BoolArray]:
        """Safeguarded Newton with a bracket (Illinois regula falsi inside it)."""
        t = t0.astype(float, copy=True)
        a = self._altitude(o, r, t) if a0 is None else a0.astype(float, copy=True)
        rh = np.hypot(r[:, 0], r[:, 1])
        rate_max = r[:, 2] + self.max_grade * rh
        a_origin = self._altitude(o, r, np.zeros(len(t)))
        above = a >= 0.0
        lo = np.where(above, t, 0.0)
        a_lo = np.where(above, a, a_origin)
        hi = np.where(above, np.inf, t)
        a_hi = np.where(above, np.nan, a)
        alive = np.isfinite(a) & np.isfinite(a_lo) & (a_lo >= 0.0)
        if not from_above:
            alive &= ~(above & (rate_max <= 1e-12))
        done = alive & (np.abs(a) < ALT_TOLERANCE_M)
        alive &= ~done
        side = np.zeros(len(t), np.int8)  # Illinois: which end was kept last (+1 lo, -1 hi)
        for _ in range(_NEWTON_STEPS):
            if not alive.any():
                break
            idx = np.flatnonzero(alive)
            p = o[idx] + t[idx, None] * r[idx]
            gn, ge = self.gradient(p[:, 0], p[:, 1])
            rate = r[idx, 2] + gn * r[idx, 0] + ge * r[idx, 1]  # -da/dt
            ti, ai = t[idx], a[idx]
            safe = np.where(rate_max[idx] > 1e-12, np.maximum(ai, 0.0) / rate_max[idx], np.inf)
            with np.errstate(divide="ignore", invalid="ignore"):
                newton = np.where(np.isfinite(rate) & (np.abs(rate) > 1e-9), ti + ai / rate, np.nan)
            bracketed = np.isfinite(hi[idx])
            # unbracketed (still above): Newton forward, between one and a few safe steps
            fwd = np.where(np.isfinite(newton) & (newton > ti), newton, np.inf)
            fwd = np.clip(fwd, ti + safe, ti + _MAX_NEWTON_FACTOR * safe)
            fwd = np.where(np.isfinite(safe), fwd, ti)  # cannot descend onto the ground: lost
            # bracketed: Newton if inside (lo, hi), else Illinois regula falsi
            l_i, h_i, al, ah = lo[idx], hi[idx], a_lo[idx], a_hi[idx]
            with np.errstate(divide="ignore", invalid="ignore"):
                w_lo = np.where(side[idx] == 1, 0.5, 1.0) * al
                w_hi = np.where(side[idx] == -1, 0.5, 1.0) * ah
                falsi = l_i + w_lo * (h_i - l_i) / (w_lo - w_hi)
            inside = np.isfinite(newton) & (newton > l_i) & (newton < h_i)
            brk = np.where(inside, newton, falsi)
            brk = np.where(np.isfinite(brk) & (brk > l_i) & (brk < h_i), brk, 0.5 * (l_i + h_i))
            t_new = np.where(bracketed, brk, fwd)
            a_new = self._altitude(o[idx], r[idx], t_new)
            t[idx], a[idx] = t_new, a_new
            lost = ~np.isfinite(a_new) | (~bracketed & ((t_new > max_range) | ~np.isfinite(safe)))
            conv = ~lost & (np.abs(a_new) < ALT_TOLERANCE_M)
            if bracketed.any():
                conv |= ~lost & bracketed & ((h_i - l_i) < 1e-6 * np.maximum(1.0, h_i))
            up = ~lost & (a_new > 0.0)
            lo[idx] = np.where(up, t_new, l_i)
            a_lo[idx] = np.where(up, a_new, al)
            hi[idx] = np.where(~lost & ~up, t_new, h_i)
            a_hi[idx] = np.where(~lost & ~up, a_new, ah)
            side[idx] = np.where(up, 1, -1).astype(np.int8)
            done[idx[conv]] = True
            alive[idx[conv | lost]] = False
        ok = done & np.isfinite(t) & (t >= 0.0) & (t <= max_range)
        return t, ok


def intersect_ray_grid(terrain: Terrain, origin_ned: ArrayLike, rays_ned: ArrayLike,
                       max_range_m: float = math.inf, stride: int = 8) -> TerrainHit:
    """:meth:`Terrain.intersect_rays` for an image-like ``(H, W, 3)`` grid of rays, fast.

    Rays on a lattice every ``stride`` rows/columns (plus the last row and column) are searched
    from the origin; their ranges, interpolated bilinearly (misses replaced by the flat-ground
    range under the origin), seed the refinement of every ray. A ray that does not converge from
    its seed is searched from the origin, so the result equals the direct call up to the
    convergence tolerance — except that a seed beyond a thin occluder can converge to the farther
    surface (smooth DEMs: no difference; tested).
    """
    r = np.asarray(rays_ned, dtype=float)
    if r.ndim != 3 or r.shape[2] != 3:
        raise InputError(f"terrain: ray grid must be (H, W, 3), got {r.shape}")
    if terrain.is_flat:
        return terrain.intersect_rays(origin_ned, r, max_range_m)
    height, width = r.shape[:2]
    rows = np.unique(np.r_[np.arange(0, height, stride), height - 1])
    cols = np.unique(np.r_[np.arange(0, width, stride), width - 1])
    lattice = r[np.ix_(rows, cols)]
    coarse = terrain.intersect_rays(origin_ned, lattice, max_range_m).range_m
    o = np.asarray(origin_ned, dtype=float).reshape(3)
    under = float(np.nan_to_num(terrain.height_above_reference_m(o[0], o[1]), nan=0.0))
    unit_down = lattice[..., 2] / np.linalg.norm(lattice, axis=-1)
    flat_guess = np.minimum(max(-o[2] - under, 1.0) / np.maximum(unit_down, 1e-3),
                            min(max_range_m, 1e5))
    seed = np.where(np.isfinite(coarse), coarse, flat_guess)
    # lattice cells across a depth discontinuity (a silhouette, a miss next to a hit) give no seed:
    # an interpolated range there may lie beyond an occluder; those rays are searched from the start
    c00, c01, c10, c11 = coarse[:-1, :-1], coarse[:-1, 1:], coarse[1:, :-1], coarse[1:, 1:]
    with np.errstate(invalid="ignore"):
        lo = np.minimum(np.minimum(c00, c01), np.minimum(c10, c11))
        hi = np.maximum(np.maximum(c00, c01), np.maximum(c10, c11))
        smooth = np.isfinite(lo) & np.isfinite(hi) & (hi - lo <= 0.1 * lo)
    t_init = _interp_lattice(seed, rows, cols, height, width)
    kr = np.clip(np.searchsorted(rows, np.arange(height), side="right") - 1, 0, len(rows) - 2)
    kc = np.clip(np.searchsorted(cols, np.arange(width), side="right") - 1, 0, len(cols) - 2)
    if smooth.size:
        t_init = np.where(smooth[np.ix_(kr, kc)], t_init, np.nan)
    return terrain.intersect_rays(o, r, max_range_m, t_init=t_init)


def _interp_lattice(values: FloatArray, rows: NDArray[np.intp], cols: NDArray[np.intp],
                    height: int, width: int) -> FloatArray:
    """Bilinear interpolation of lattice ``values`` (at ``rows`` × ``cols``) onto every pixel."""
    if len(rows) < 2 or len(cols) < 2:
        return np.full((height, width), float(np.mean(values)))

    def weights(nodes: NDArray[np.intp], size: int) -> tuple[NDArray[np.intp], FloatArray]:
        x = np.arange(size, dtype=float)
        k = np.clip(np.searchsorted(nodes, x, side="right") - 1, 0, len(nodes) - 2)
        return k, (x - nodes[k]) / np.maximum(nodes[k + 1] - nodes[k], 1)

    kr, fr = weights(rows, height)
    kc, fc = weights(cols, width)
    v = values[kr] * (1 - fr)[:, None] + values[kr + 1] * fr[:, None]
    return np.asarray(v[:, kc] * (1 - fc)[None, :] + v[:, kc + 1] * fc[None, :])


def _prepare_rays(origin_ned: ArrayLike, directions_ned: ArrayLike,
                  max_range_m: float) -> tuple[FloatArray, FloatArray, tuple[int, ...]]:
    d = np.asarray(directions_ned, dtype=float)
    if d.ndim < 1 or d.shape[-1] != 3:
        raise InputError(f"terrain: ray directions must be (..., 3), got {d.shape}")
    try:
        o = np.broadcast_to(np.asarray(origin_ned, dtype=float), d.shape)
    except ValueError:
        raise InputError(f"terrain: ray origins {np.shape(origin_ned)} do not broadcast to the "
                         f"directions {d.shape}") from None
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        raise InputError("terrain: ray origins and directions must be finite")
    if not (max_range_m > 0.0):
        raise InputError(f"terrain: max_range_m {max_range_m} must be positive")
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise InputError("terrain: a ray direction has zero length")
    shape = d.shape[:-1]
    return o.reshape(-1, 3).copy(), (d / norm).reshape(-1, 3), shape


# ------------------------------------------------------------------------------------------------
# Models
# ------------------------------------------------------------------------------------------------


class FlatTerrain(Terrain):
    """All ground at the reference elevation: today's flat-ground model (closed-form rays)."""

    def __init__(self, reference_amsl_m: float = 0.0) -> None:
        if not math.isfinite(reference_amsl_m):
            raise InputError(f"terrain: reference elevation {reference_amsl_m} must be finite")
        self.reference_amsl_m = float(reference_amsl_m)
        self.name = "flat"

    @property
    def is_flat(self) -> bool:
        return True

    @property
    def max_grade(self) -> float:
        return 0.0

    def height_above_reference_m(self, north_m: ArrayLike, east_m: ArrayLike) -> FloatArray:
        n, _ = _ne(north_m, east_m)
        return np.zeros(n.shape)

    def gradient(self, north_m: ArrayLike, east_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
        n, _ = _ne(north_m, east_m)
        return np.zeros(n.shape), np.zeros(n.shape)

    def intersect_rays(self, origin_ned: ArrayLike, directions_ned: ArrayLike,
                       max_range_m: float = math.inf, t_init: ArrayLike | None = None) -> TerrainHit:
        o, r, shape = _prepare_rays(origin_ned, directions_ned, max_range_m)
        return _plane_hit(o, r, -o[:, 2], r[:, 2], max_range_m, shape)


def _plane_hit(o: FloatArray, r: FloatArray, a0: FloatArray, rate: FloatArray, max_range: float,
               shape: tuple[int, ...]) -> TerrainHit:
    """Rays against a plane: altitude ``a0`` at the origin falling by ``rate`` per metre."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rate > 1e-12, a0 / rate, np.nan)
    ok = np.isfinite(t) & (a0 > 0.0) & (t <= max_range)
    t = np.where(ok, t, np.nan)
    pts = np.where(ok[:, None], o + t[:, None] * r, np.nan)
    return TerrainHit(pts.reshape(*shape, 3), t.reshape(shape), ok.reshape(shape))


class SlopeTerrain(Terrain):
    """A plane rising ``grade`` m/m towards ``azimuth_deg`` (clockwise from north), at the
    reference elevation at ``(north_m, east_m)``. Heights are unbounded (mind large maps)."""

    def __init__(self, reference_amsl_m: float, grade: float, azimuth_deg: float,
                 north_m: float = 0.0, east_m: float = 0.0) -> None:
        vals = (reference_amsl_m, grade, azimuth_deg, north_m, east_m)
        if not all(math.isfinite(v) for v in vals):
            raise InputError(f"terrain: slope parameters {vals} must be finite")
        if not 0.0 <= grade <= 2.0:
            raise InputError(f"terrain: slope grade {grade} outside [0, 2] (m/m)")
        self.reference_amsl_m = float(reference_amsl_m)
        self.grade, self.azimuth_deg = float(grade), float(azimuth_deg)
        self.anchor_ne = (float(north_m), float(east_m))
        az = math.radians(azimuth_deg)
        self._gn, self._ge = self.grade * math.cos(az), self.grade * math.sin(az)
        self.name = f"slope(grade={grade:g}, azimuth={azimuth_deg:g} deg)"

    @property
    def max_grade(self) -> float:
        return self.grade

    def height_above_reference_m(self, north_m: ArrayLike, east_m: ArrayLike) -> FloatArray:
        n, e = _ne(north_m, east_m)
        return self._gn * (n - self.anchor_ne[0]) + self._ge * (e - self.anchor_ne[1])

    def gradient(self, north_m: ArrayLike, east_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
        n, _ = _ne(north_m, east_m)
        return np.full(n.shape, self._gn), np.full(n.shape, self._ge)

    def intersect_rays(self, origin_ned: ArrayLike, directions_ned: ArrayLike,
                       max_range_m: float = math.inf, t_init: ArrayLike | None = None) -> TerrainHit:
        o, r, shape = _prepare_rays(origin_ned, directions_ned, max_range_m)
        a0 = -o[:, 2] - self.height_above_reference_m(o[:, 0], o[:, 1])
        rate = r[:, 2] + self._gn * r[:, 0] + self._ge * r[:, 1]
        return _plane_hit(o, r, a0, rate, max_range_m, shape)


class HillTerrain(Terrain):
    """A Gaussian hill ``height_m exp(-d^2 / (2 sigma_m^2))`` centred at ``(north_m, east_m)``
    (``height_m`` may be negative: a hollow) on the reference plane."""

    def __init__(self, reference_amsl_m: float, height_m: float, sigma_m: float,
                 north_m: float = 0.0, east_m: float = 0.0) -> None:
        vals = (reference_amsl_m, height_m, sigma_m, north_m, east_m)
        if not all(math.isfinite(v) for v in vals) or sigma_m <= 0:
            raise InputError(f"terrain: hill parameters {vals} must be finite with sigma_m > 0")
        self.reference_amsl_m = float(reference_amsl_m)
        self.hill_height_m, self.sigma_m = float(height_m), float(sigma_m)
        self.centre_ne = (float(north_m), float(east_m))
        self.name = f"hill(height={height_m:g} m, sigma={sigma_m:g} m)"

    @property
    def max_grade(self) -> float:
        return abs(self.hill_height_m) / self.sigma_m * math.exp(-0.5)

    def height_above_reference_m(self, north_m: ArrayLike, east_m: ArrayLike) -> FloatArray:
        n, e = _ne(north_m, east_m)
        d2 = (n - self.centre_ne[0]) ** 2 + (e - self.centre_ne[1]) ** 2
        return self.hill_height_m * np.exp(-0.5 * d2 / self.sigma_m**2)

    def gradient(self, north_m: ArrayLike, east_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
        n, e = _ne(north_m, east_m)
        u = self.height_above_reference_m(n, e)
        k = -u / self.sigma_m**2
        return k * (n - self.centre_ne[0]), k * (e - self.centre_ne[1])


class GridTerrain(Terrain):
    """A north-up height grid (metres AMSL), bilinear between node centres.

    Node ``(col i, row j)`` sits at ``north = north_max_m - j * cell_m``, ``east = east_min_m +
    i * cell_m`` (the :class:`~vision.maps.base.GroundRaster` convention). Outside the nodes'
    extent, and in any cell touching a NaN (nodata) node, the height is NaN.
    """

    def __init__(self, heights_amsl_m: ArrayLike, north_max_m: float, east_min_m: float,
                 cell_m: float, reference_amsl_m: float, name: str = "grid") -> None:
        h = np.array(heights_amsl_m, dtype=float)
        if h.ndim != 2 or min(h.shape) < 2:
            raise InputError(f"terrain: height grid must be 2-D with >= 2x2 nodes, got {h.shape}")
        if not (math.isfinite(cell_m) and cell_m > 0):
            raise InputError(f"terrain: cell size {cell_m} m must be positive")
        if not all(math.isfinite(v) for v in (north_max_m, east_min_m, reference_amsl_m)):
            raise InputError("terrain: grid origin and reference elevation must be finite")
        if np.any(np.isinf(h)):
            raise InputError("terrain: height grid holds inf")
        if not np.isfinite(h).any():
            raise InputError("terrain: height grid holds no finite height")
        self.reference_amsl_m = float(reference_amsl_m)
        self._u = h - self.reference_amsl_m
        self._u.setflags(write=False)
        self.north_max_m, self.east_min_m, self.cell_m = float(north_max_m), float(east_min_m), \
            float(cell_m)
        self.name = name
        dn = np.abs(np.diff(self._u, axis=0)) / self.cell_m
        de = np.abs(np.diff(self._u, axis=1)) / self.cell_m
        gmax_n = float(np.nanmax(dn)) if np.isfinite(dn).any() else 0.0
        gmax_e = float(np.nanmax(de)) if np.isfinite(de).any() else 0.0
        self._max_grade = math.hypot(gmax_n, gmax_e)

    @property
    def heights_amsl_m(self) -> FloatArray:
        return self._u + self.reference_amsl_m

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self._u.shape[0]), int(self._u.shape[1]))

    @property
    def bounds_ne(self) -> tuple[float, float, float, float]:
        """``(north_min, north_max, east_min, east_max)`` of the node centres (m)."""
        rows, cols = self.shape
        return (self.north_max_m - (rows - 1) * self.cell_m, self.north_max_m,
                self.east_min_m, self.east_min_m + (cols - 1) * self.cell_m)

    @property
    def valid_fraction(self) -> float:
        return float(np.isfinite(self._u).mean())

    @property
    def max_grade(self) -> float:
        return self._max_grade

    def _cells(self, north_m: ArrayLike, east_m: ArrayLike) -> tuple[Any, ...]:
        n, e = _ne(north_m, east_m)
        rows, cols = self.shape
        x = (e - self.east_min_m) / self.cell_m
        y = (self.north_max_m - n) / self.cell_m
        inside = (x >= 0.0) & (x <= cols - 1) & (y >= 0.0) & (y <= rows - 1)
        x = np.where(inside, x, 0.0)
        y = np.where(inside, y, 0.0)
        i = np.minimum(np.floor(x).astype(np.intp), cols - 2)
        j = np.minimum(np.floor(y).astype(np.intp), rows - 2)
        fx, fy = x - i, y - j
        u = self._u
        return inside, fx, fy, u[j, i], u[j, i + 1], u[j + 1, i], u[j + 1, i + 1]

    def height_above_reference_m(self, north_m: ArrayLike, east_m: ArrayLike) -> FloatArray:
        inside, fx, fy, z00, z10, z01, z11 = self._cells(north_m, east_m)
        z = (z00 * (1 - fx) + z10 * fx) * (1 - fy) + (z01 * (1 - fx) + z11 * fx) * fy
        return np.where(inside, z, np.nan)

    def gradient(self, north_m: ArrayLike, east_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
        inside, fx, fy, z00, z10, z01, z11 = self._cells(north_m, east_m)
        dz_dx = ((z10 - z00) * (1 - fy) + (z11 - z01) * fy) / self.cell_m  # d/d east
        dz_dy = ((z01 - z00) * (1 - fx) + (z11 - z10) * fx) / self.cell_m  # d/d (south)
        return np.where(inside, -dz_dy, np.nan), np.where(inside, dz_dx, np.nan)


# ------------------------------------------------------------------------------------------------
# Loading
# ------------------------------------------------------------------------------------------------


def _builtin(spec: str, reference_amsl_m: float) -> Terrain:
    name, _, query = spec[len(BUILTIN_PREFIX):].partition("?")
    allowed = {"flat": set(), "slope": {"grade", "azimuth_deg", "north_m", "east_m"},
               "hill": {"height_m", "sigma_m", "north_m", "east_m"}}
    if name not in allowed:
        raise InputError(f"{spec}: unknown built-in terrain {name!r} (flat, slope, hill)")
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
        opts = {k: float(v) for k, v in pairs}
    except ValueError as exc:
        raise InputError(f"{spec}: bad terrain option ({exc})") from None
    unknown = sorted(set(opts) - allowed[name])
    if unknown:
        raise InputError(f"{spec}: unknown option(s) {', '.join(unknown)} for {name} "
                         f"({', '.join(sorted(allowed[name])) or 'none'})")
    try:
        if name == "flat":
            return FlatTerrain(reference_amsl_m)
        if name == "slope":
            return SlopeTerrain(reference_amsl_m, opts.get("grade", 0.15),
                                opts.get("azimuth_deg", 0.0), opts.get("north_m", 0.0),
                                opts.get("east_m", 0.0))
        return HillTerrain(reference_amsl_m, opts.get("height_m", 30.0), opts.get("sigma_m", 150.0),
                           opts.get("north_m", 0.0), opts.get("east_m", 0.0))
    except InputError as exc:
        raise InputError(f"{spec}: {exc}") from None


def load_terrain(spec: str | Path | None, geo_map: Any) -> Terrain:
    """The terrain of ``geo_map`` from a spec: None -> :class:`FlatTerrain` at the map's elevation;
    ``builtin:...`` (module docstring); otherwise a GeoTIFF DEM (:func:`load_dem`)."""
    ref = float(geo_map.ground_elevation_amsl_m)
    if spec is None:
        return FlatTerrain(ref)
    text = str(spec)
    if text.startswith(BUILTIN_PREFIX):
        return _builtin(text, ref)
    return load_dem(text, geo_map)


def load_dem(path: str | Path, geo_map: Any, cell_m: float | None = None) -> GridTerrain:
    """Resample a GeoTIFF DEM (band 1, metres AMSL, any CRS) onto a grid in the map's NED frame.

    The grid covers ``geo_map.bounds_ne`` at ``cell_m`` (default: the DEM's own resolution on the
    ground, coarsened to at most :data:`MAX_DEM_NODES` nodes); each node goes NED -> lat/lon
    (pymap3d, the map's tangent plane) -> the DEM's CRS (``rasterio.warp.transform``) and is
    sampled bilinearly. Nodata (the file's mask or NaN) and nodes outside the DEM stay NaN
    (unknown ground: rays there are invalid, map points there are dropped by the solve); a DEM
    that leaves part of the map unknown warns :class:`TerrainCoverageWarning`; one that does not
    overlap the map at all, or that cannot be read, raises a one-line :class:`MapError`. Needs
    the optional rasterio (``pip install fbnav[geotiff]``).
    """
    p = Path(path)
    try:
        import rasterio  # noqa: PLC0415  (optional dependency)
        import rasterio.warp  # noqa: PLC0415
    except ImportError:
        raise MapError(f"{p}: reading a DEM needs rasterio (pip install fbnav[geotiff])") from None
    if not p.is_file():
        raise MapError(f"{p}: DEM file not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
            ds = rasterio.open(p)
        with ds:
            if ds.crs is None:
                raise MapError(f"{p}: DEM has no CRS (a georeferenced GeoTIFF is needed)")
            band = ds.read(1, masked=True)
            z = np.ma.filled(band.astype(np.float64), np.nan)
            transform, crs = ds.transform, ds.crs
    except rasterio.errors.RasterioError as exc:
        raise MapError(f"{p}: cannot be read as a DEM ({exc})") from None
    z[~np.isfinite(z)] = np.nan
    inv = ~transform
    n0, n1, e0, e1 = geo_map.bounds_ne

    def to_dem_px(north: FloatArray, east: FloatArray) -> tuple[FloatArray, FloatArray]:
        ll = geo_map.latlon_from_ne(np.stack([north, east], axis=-1))
        xs, ys = rasterio.warp.transform("EPSG:4326", crs, ll[..., 1].ravel().tolist(),
                                         ll[..., 0].ravel().tolist())
        col, row = _apply_affine(inv, np.asarray(xs), np.asarray(ys))
        return np.asarray(col).reshape(north.shape) - 0.5, np.asarray(row).reshape(north.shape) - 0.5

    if cell_m is None:  # the DEM's pixel size on the ground near the map centre
        cn, ce = np.array([0.5 * (n0 + n1)]), np.array([0.5 * (e0 + e1)])
        c0, r0 = to_dem_px(cn, ce)
        c1, r1 = to_dem_px(cn + 10.0, ce + 10.0)
        px_per_m = math.hypot(float(c1[0] - c0[0]), float(r1[0] - r0[0])) / math.hypot(10.0, 10.0)
        cell_m = 1.0 / px_per_m if px_per_m > 0 else 1.0
    cell = max(float(cell_m), math.sqrt((n1 - n0) * (e1 - e0) / MAX_DEM_NODES))
    rows = int(math.ceil((n1 - n0) / cell)) + 1
    cols = int(math.ceil((e1 - e0) / cell)) + 1
    jj, ii = np.mgrid[0:rows, 0:cols].astype(float)
    north, east = n1 - jj * cell, e0 + ii * cell
    col, row = to_dem_px(north, east)
    heights = _bilinear_nan(z, col, row)
    valid = np.isfinite(heights)
    if not valid.any():
        raise MapError(f"{p}: the DEM does not cover the map {geo_map.source or geo_map.name} "
                       "(no height over its extent)")
    if not valid.all():
        warnings.warn(f"{p}: the DEM leaves {1 - valid.mean():.1%} of the map without heights "
                      "(outside the DEM or nodata): rays there are invalid", TerrainCoverageWarning,
                      stacklevel=2)
    return GridTerrain(heights, n1, e0, cell, float(geo_map.ground_elevation_amsl_m), name=str(p))


def _bilinear_nan(z: FloatArray, col: FloatArray, row: FloatArray) -> FloatArray:
    """Bilinear sample of ``z`` at fractional (col, row) pixel-centre coordinates; NaN outside."""
    h, w = z.shape
    inside = (col >= 0) & (col <= w - 1) & (row >= 0) & (row <= h - 1)
    c = np.where(inside, col, 0.0)
    r = np.where(inside, row, 0.0)
    i = np.minimum(np.floor(c).astype(np.intp), max(w - 2, 0))
    j = np.minimum(np.floor(r).astype(np.intp), max(h - 2, 0))
    fx, fy = c - i, r - j
    i1, j1 = np.minimum(i + 1, w - 1), np.minimum(j + 1, h - 1)
    out = ((z[j, i] * (1 - fx) + z[j, i1] * fx) * (1 - fy)
           + (z[j1, i] * (1 - fx) + z[j1, i1] * fx) * fy)
    return np.where(inside, out, np.nan)


def _apply_affine(a: Any, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Apply an ``affine.Affine`` to coordinate arrays (written out: no operator deprecations)."""
    return a.a * x + a.b * y + a.c, a.d * x + a.e * y + a.f
