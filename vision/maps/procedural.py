"""The built-in procedural map: a seeded, synthetic but plausible rural orthophoto.

Place: the image is centred on **60.6800 N, 22.0000 E** (WGS-84), farmland near Mynämäki in
south-west Finland, with a flat ground at **25.0 m AMSL** (a nominal coastal-plain value; the
procedural world is exactly flat). It is north-up in the local NED frame of that point: pixel
``(i, j)`` (column, row) is centred at ``north = ((H - 1) / 2 - j) * gsd``,
``east = (i - (W - 1) / 2) * gsd`` metres, and :func:`procedural_map` uses that point as the map's
NED origin. The texture is invented; only the geodesy is real.

Content (sizes in metres, so the look does not depend on ``gsd_m``): field parcels from recursive
splits (crop rows and tramlines at various angles, ploughed soil, stubble, meadow, all with moisture
patches and grain), hedgerows and ditches along parcel edges, a meandering river with dark banks, a
pond, one curved asphalt road with edge and dashed centre lines, gravel roads (straight and curved,
joining the asphalt road, with wheel ruts), field tracks, farmsteads (gravel yards, gable-roofed
buildings with sunlit/shaded roof halves and cast shadows), and forest parcels and tree clumps drawn
tree by tree (crown and sunlit highlight; the canopy casts one shadow). The sun is in the
south-south-west (azimuth 210 deg), so shadows fall to the north-north-east.

Everything random comes from ``numpy.random.default_rng(seed)``; the same seed and size give the
identical array. Drawing is vectorised numpy plus OpenCV primitives: about 1.5 s of CPU (one core)
for the default 4800 x 4800 px map, with a peak of about 270 MB above the interpreter's own
memory (the 69 MB image, one full-size float32 noise field, masks; the whole-image passes and the
fine noise run in strips/crops with bit-identical results).
"""

from __future__ import annotations

import math
import weakref
import zlib

import cv2
import numpy as np
from numpy.typing import ArrayLike

from fusion.errors import MapError
from fusion.geodesy import LocalTangentPlane
from vision.maps.base import FloatArray, GeoMap, ImageArray, MapTile

ORIGIN_LAT_DEG = 60.68
ORIGIN_LON_DEG = 22.00
GROUND_ELEVATION_AMSL_M = 25.0
PLACE = "farmland near Mynämäki, south-west Finland (synthetic texture)"
SUN_AZIMUTH_DEG = 210.0
TILE_OVERLAP_M = 2.0
_STRIP_ROWS = 512  # rows per strip of the whole-image passes (bounds their temporary arrays)
_NOISE_MARGIN_CELLS = {cv2.INTER_CUBIC: 2, cv2.INTER_LINEAR: 1}
"""Grid cells resized around a noise crop: the taps the interpolation reaches beyond the crop."""
_BLUR_MARGIN_ROWS = 8  # context rows around a strip of the final blur (its kernel needs 2)

_SHIFT = 4  # sub-pixel bits for cv2 drawing
_SHADOW_DIR = np.array([math.sin(math.radians(SUN_AZIMUTH_DEG - 180.0)),   # +x = east
                        -math.cos(math.radians(SUN_AZIMUTH_DEG - 180.0))])  # +y = south

# Parcel kinds: (probability, BGR colours to pick from, stripe amplitude, stripe period m, grain)
_KINDS = {
    "crop": (0.30, [(70, 150, 110), (60, 135, 95), (85, 165, 140), (60, 120, 100)], 0.12,
             (2.5, 9.0), 0.05),
    "plough": (0.12, [(75, 95, 120), (60, 80, 105), (90, 110, 135)], 0.18, (1.2, 2.5), 0.09),
    "stubble": (0.12, [(110, 170, 190), (100, 160, 185), (120, 180, 200)], 0.10, (3.0, 8.0), 0.06),
    "meadow": (0.18, [(75, 140, 105), (70, 125, 100), (90, 150, 120)], 0.0, (5.0, 5.0), 0.08),
    "forest": (0.2, [(45, 75, 55)], 0.0, (5.0, 5.0), 0.10),
}


class _LazyNoise:
    """Smooth value noise (float32, roughly unit spread) with features about ``cell_px`` wide,
    resampled only where it is asked for (peak memory).

    The field is a coarse standard-normal grid (x1.6), drawn at construction, resized by the cell
    size (cubic from 16 px, else linear) and cut ``cell`` pixels in. :meth:`crop` resizes only
    the grid cells under the crop, plus a margin of ``_NOISE_MARGIN_CELLS``. With an integer cell
    size the scale factor and the sub-pixel phases are those of the whole-field resize, so a crop
    is **bit-identical** to the same slice of the whole field (OpenCV's float32 linear/cubic resize
    depends only on the taps' neighbourhood; checked by the tests). A non-integer cell size falls
    back to resizing the whole field once.
    """

    def __init__(self, rng: np.random.Generator, H: int, W: int, cell_px: float) -> None:
        cell = max(cell_px, 1.0)
        self.H, self.W, self.cell = H, W, cell
        self.gh, self.gw = int(H / cell) + 4, int(W / cell) + 4
        self.grid = rng.standard_normal((self.gh, self.gw)).astype(np.float32) * np.float32(1.6)
        self.interp = cv2.INTER_CUBIC if cell >= 16 else cv2.INTER_LINEAR  # fine: speed over looks
        self._full: np.ndarray | None = None

    def crop(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """Rows ``y0:y1``, columns ``x0:x1`` of the noise field (float32, a fresh array)."""
        c = self.cell
        if not float(c).is_integer():
            if self._full is None:
                big = cv2.resize(self.grid, (int(self.gw * c), int(self.gh * c)),
                                 interpolation=self.interp)
                self._full = big[int(c):int(c) + self.H, int(c):int(c) + self.W]
            return np.array(self._full[y0:y1, x0:x1])
        k, m = int(c), _NOISE_MARGIN_CELLS[self.interp]
        Y0, Y1, X0, X1 = y0 + k, y1 + k, x0 + k, x1 + k  # rows/columns of the full resize
        g0, g1 = max(Y0 // k - m, 0), min((Y1 - 1) // k + m + 1, self.gh)
        h0, h1 = max(X0 // k - m, 0), min((X1 - 1) // k + m + 1, self.gw)
        sub = np.ascontiguousarray(self.grid[g0:g1, h0:h1])
        big = cv2.resize(sub, ((h1 - h0) * k, (g1 - g0) * k), interpolation=self.interp)
        return np.array(big[Y0 - g0 * k:Y1 - g0 * k, X0 - h0 * k:X1 - h0 * k])

    def above(self, level: float) -> np.ndarray:
        """``field > level`` (H×W bool), computed in strips of rows."""
        out = np.empty((self.H, self.W), bool)
        for r0 in range(0, self.H, _STRIP_ROWS):
            r1 = min(r0 + _STRIP_ROWS, self.H)
            np.greater(self.crop(r0, r1, 0, self.W), np.float32(level), out=out[r0:r1])
        return out


def _clip(poly: FloatArray, p0: FloatArray, n: FloatArray) -> FloatArray:
    """Part of convex polygon ``poly`` on the side ``(x - p0) . n >= 0``."""
    d = (poly - p0) @ n
    out = []
    for i in range(len(poly)):
        a, b, da, db = poly[i], poly[(i + 1) % len(poly)], d[i], d[(i + 1) % len(poly)]
        if da >= 0:
            out.append(a)
        if (da >= 0) != (db >= 0):
            out.append(a + (b - a) * (da / (da - db)))
    return np.asarray(out, float).reshape(-1, 2)


def _area(poly: FloatArray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _parcels(rng: np.random.Generator, W: int, H: int, s: float) -> list[FloatArray]:
    """Recursive splits of the image rectangle into convex field parcels (pixel coordinates)."""
    pad = 40.0 * s
    stack = [np.array([[-pad, -pad], [W + pad, -pad], [W + pad, H + pad], [-pad, H + pad]])]
    out: list[FloatArray] = []
    while stack:
        poly = stack.pop()
        area_m2 = _area(poly) / s**2
        if len(poly) < 3 or area_m2 < rng.uniform(8e3, 5e4):
            if len(poly) >= 3:
                out.append(poly)
            continue
        c = poly.mean(axis=0)
        _, evecs = np.linalg.eigh(np.cov((poly - c).T))
        axis = evecs[:, 1] if rng.random() > 0.25 else evecs[:, 0]  # mostly cut across the long way
        ang = rng.normal(0.0, math.radians(10.0))
        n = np.array([axis[0] * math.cos(ang) - axis[1] * math.sin(ang),
                      axis[0] * math.sin(ang) + axis[1] * math.cos(ang)])
        proj = (poly - c) @ n
        p0 = c + n * (proj.min() + rng.uniform(0.3, 0.7) * (proj.max() - proj.min()))
        stack += [_clip(poly, p0, n), _clip(poly, p0, -n)]
    return out


def _pts(xy: ArrayLike) -> np.ndarray:
    return np.rint(np.asarray(xy) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)


def _line(img: ImageArray, xy: ArrayLike, color: int | tuple[float, ...], width_px: float,
          closed: bool = False) -> None:
    cv2.polylines(img, [_pts(xy)], closed, color, max(1, round(width_px)), cv2.LINE_AA, _SHIFT)


def _bezier(p: FloatArray, n: int = 240) -> FloatArray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return ((1 - t) ** 3 * p[0] + 3 * (1 - t) ** 2 * t * p[1] + 3 * (1 - t) * t**2 * p[2]
            + t**3 * p[3])


def _offset(path: FloatArray, d: float | np.ndarray) -> FloatArray:
    """The path shifted sideways by ``d`` pixels (scalar or per point ``(N, 1)``)."""
    tang = np.gradient(path, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    return path + d * np.stack([-tang[:, 1], tang[:, 0]], axis=1)


def _edge_point(rng: np.random.Generator, W: int, H: int, side: int) -> FloatArray:
    m = 0.1
    f = rng.uniform(m, 1 - m)
    return np.array([[f * W, -20.0], [W + 20.0, f * H], [f * W, H + 20.0], [-20.0, f * H]][side])


def _fields(rng: np.random.Generator, img: ImageArray, parcels: list[FloatArray], s: float,
            lo: np.ndarray, mid: _LazyNoise) -> list[str]:
    """Shade each parcel in its bounding box: base colour, stripes, moisture patches, grain."""
    H, W = img.shape[:2]
    kinds = list(_KINDS)
    probs = np.array([_KINDS[k][0] for k in kinds])
    chosen: list[str] = []
    mask = np.zeros((H, W), np.uint8)
    for poly in parcels:
        kind = kinds[int(rng.choice(len(kinds), p=probs / probs.sum()))]
        chosen.append(kind)
        _, colours, amp, (per0, per1), grain = _KINDS[kind]
        base = np.array(colours[int(rng.integers(len(colours)))], np.float32)
        base *= np.float32(rng.uniform(0.88, 1.12))
        x0, y0 = np.clip(np.floor(poly.min(axis=0)).astype(int), 0, [W, H])
        x1, y1 = np.clip(np.ceil(poly.max(axis=0)).astype(int) + 1, 0, [W, H])
        if x1 <= x0 or y1 <= y0:
            continue
        sub = mask[y0:y1, x0:x1]
        sub[:] = 0
        cv2.fillPoly(sub, [_pts(poly - [x0, y0])], 255, cv2.LINE_8, _SHIFT)
        lo_sub, mid_sub = lo[y0:y1, x0:x1], mid.crop(y0, y1, x0, x1)
        lum = cv2.addWeighted(lo_sub, rng.uniform(0.04, 0.09), mid_sub, grain, 1.0)
        if amp > 0:
            theta = rng.uniform(0.0, math.pi)
            k = 2 * math.pi / (rng.uniform(per0, per1) * s)
            xx = np.arange(x0, x1, dtype=np.float32)[None, :] * np.float32(k * math.cos(theta))
            yy = np.arange(y0, y1, dtype=np.float32)[:, None] * np.float32(k * math.sin(theta))
            phase = cv2.scaleAdd(lo_sub, rng.uniform(1.0, 4.0), xx + yy)  # rows bend a little
            wave = np.sin(phase, out=phase)
            lum = cv2.scaleAdd(wave, amp, lum)
            lum = cv2.scaleAdd(cv2.multiply(wave, wave), 0.4 * amp, lum)  # 2nd harmonic
        rgb = cv2.merge([cv2.convertScaleAbs(lum, alpha=float(b)) for b in base])
        img[y0:y1, x0:x1] = cv2.copyTo(rgb, sub, img[y0:y1, x0:x1])
    for poly in parcels:  # hedgerows / ditches along the parcel edges
        _line(img, poly, (40, 85, 60), rng.uniform(0.8, 2.0) * s, closed=True)
    return chosen


def _trees(rng: np.random.Generator, img: ImageArray, where: np.ndarray, s: float,
           spacing_m: float, density: float) -> None:
    """Trees at jittered grid points where ``where`` is True: crowns with a sunlit highlight, and
    the canopy's shadow (the crown mask shifted 2.5 m away from the sun darkens the ground)."""
    H, W = img.shape[:2]
    step = spacing_m * s
    gy, gx = np.mgrid[0:H:step, 0:W:step]
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.uniform(0, step, (gx.size, 2))
    pts = pts[(pts[:, 0] < W) & (pts[:, 1] < H)]
    keep = where[pts[:, 1].astype(int), pts[:, 0].astype(int)] & (rng.random(len(pts)) < density)
    pts = pts[keep]
    radius = rng.uniform(1.3, 3.4, len(pts)) * s
    conifer = rng.random(len(pts)) < 0.6
    tone = rng.uniform(0.75, 1.25, len(pts))[:, None]
    crown = np.where(conifer[:, None], [40.0, 85.0, 45.0], [55.0, 120.0, 75.0]) * tone
    light = np.minimum(crown * 1.35, 255.0)
    fix = float(1 << _SHIFT)
    crown_c = np.rint(pts * fix).astype(int).tolist()
    light_c = np.rint((pts - _SHADOW_DIR * radius[:, None] * 0.35) * fix).astype(int).tolist()
    r_crown = np.rint(radius * fix).astype(int).tolist()
    r_light = np.rint(radius * 0.45 * fix).astype(int).tolist()
    canopy = np.zeros_like(img)
    for c, r, col in zip(crown_c, r_crown, crown.tolist(), strict=True):
        cv2.circle(canopy, c, r, col, -1, cv2.LINE_8, _SHIFT)
    mask = canopy[:, :, 1] > 0  # crown greens are never 0
    dx, dy = (int(v) for v in np.rint(_SHADOW_DIR * 2.5 * s))
    shadow = np.zeros_like(mask)
    shadow[max(dy, 0):H + min(dy, 0), max(dx, 0):W + min(dx, 0)] = \
        mask[max(-dy, 0):H - max(dy, 0), max(-dx, 0):W - max(dx, 0)]
    np.greater(shadow, mask, out=shadow)  # shadow & ~mask, without a temporary
    shadow_u8, mask_u8 = shadow.view(np.uint8), mask.view(np.uint8)
    for r0 in range(0, H, _STRIP_ROWS):  # in place, strip by strip (no whole-image temporaries)
        rows = slice(r0, min(r0 + _STRIP_ROWS, H))
        img[rows] = cv2.copyTo(cv2.convertScaleAbs(img[rows], alpha=0.4), shadow_u8[rows], img[rows])
        img[rows] = cv2.copyTo(canopy[rows], mask_u8[rows], img[rows])
    for c, r, col in zip(light_c, r_light, light.tolist(), strict=True):
        cv2.circle(img, c, r, col, -1, cv2.LINE_8, _SHIFT)


def _buildings(rng: np.random.Generator, img: ImageArray, block: ImageArray, road_paths:
               list[FloatArray], s: float, n_farms: int) -> list[FloatArray]:
    """Farmsteads beside roads; returns their centres (pixels) for surrounding trees."""
    centres = []
    roofs = [(40, 45, 150), (110, 110, 115), (60, 60, 70), (50, 80, 120), (140, 140, 135)]
    for _ in range(n_farms):
        path = road_paths[int(rng.integers(len(road_paths)))]
        i = int(rng.integers(10, len(path) - 10))
        side = 1 if rng.random() < 0.5 else -1
        c = _offset(path, side * rng.uniform(25.0, 45.0) * s)[i]
        tang = path[i + 1] - path[i - 1]
        ang0 = math.atan2(tang[1], tang[0])
        centres.append(c)
        cv2.circle(img, tuple(_pts(c).ravel()), round(rng.uniform(15, 25) * s * 16),
                   (150, 165, 175), -1, cv2.LINE_AA, _SHIFT)  # gravel yard
        cv2.circle(block, tuple(np.rint(c).astype(int)), round(22 * s), 255, -1)
        for _b in range(int(rng.integers(2, 6))):
            L, Wd = rng.uniform(10, 30) * s, rng.uniform(7, 13) * s
            ang = ang0 + (math.pi / 2 if rng.random() < 0.5 else 0.0) + rng.normal(0, 0.03)
            u = np.array([math.cos(ang), math.sin(ang)])
            v = np.array([-u[1], u[0]])
            ctr = c + rng.uniform(-14, 14, 2) * s
            quad = np.array([ctr - u * L / 2 - v * Wd / 2, ctr + u * L / 2 - v * Wd / 2,
                             ctr + u * L / 2 + v * Wd / 2, ctr - u * L / 2 + v * Wd / 2])
            shadow = rng.uniform(4, 9) * s * _SHADOW_DIR
            hull = cv2.convexHull(np.vstack([quad, quad + shadow]).astype(np.float32))[:, 0]
            cv2.fillPoly(img, [_pts(hull)], (35, 45, 45), cv2.LINE_AA, _SHIFT)
            roof = np.array(roofs[int(rng.integers(len(roofs)))], float)
            lit = 1.15 if float(v @ _SHADOW_DIR) < 0 else 0.8  # the half facing the sun is lit
            half_a = np.array([quad[0], quad[1], (quad[1] + quad[2]) / 2, (quad[0] + quad[3]) / 2])
            half_b = np.array([(quad[0] + quad[3]) / 2, (quad[1] + quad[2]) / 2, quad[2], quad[3]])
            for half, f in ((half_a, lit), (half_b, 1.95 - lit)):
                cv2.fillPoly(img, [_pts(half)], tuple(np.clip(roof * f, 0, 255).tolist()),
                             cv2.LINE_AA, _SHIFT)
            _line(img, half_b[:2], tuple(np.clip(roof * 0.6, 0, 255).tolist()), 0.3 * s)
    return centres


def _dashes(img: ImageArray, path: FloatArray, s: float) -> None:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)]) / s
    on = (arc % 12.0) < 3.0
    for i in range(len(path) - 1):
        if on[i] and on[i + 1]:
            _line(img, path[i:i + 2], (215, 220, 220), 0.15 * s)


def _water(rng: np.random.Generator, img: ImageArray, block: ImageArray, forest: ImageArray,
           s: float, area_km2: float) -> None:
    """A meandering river with dark banks across the map, and ponds with a ring of trees."""
    H, W = img.shape[:2]
    side = int(rng.integers(4))
    river = _bezier(np.array([_edge_point(rng, W, H, side),
                              rng.uniform(0.1, 0.9, 2) * [W, H], rng.uniform(0.1, 0.9, 2) * [W, H],
                              _edge_point(rng, W, H, (side + 2) % 4)]), 400)
    meander = np.sin(np.linspace(0, rng.uniform(6, 14), len(river))) * rng.uniform(8, 20) * s
    river = _offset(river, meander[:, None])
    river_w = rng.uniform(8.0, 15.0) * s
    _line(img, river, (35, 70, 50), river_w + 6 * s)
    _line(img, river, (70, 75, 45), river_w)
    _line(block, river, 255, river_w + 2 * s)
    for _ in range(max(1, int(rng.poisson(area_km2)))):
        c, r = rng.uniform(0.1, 0.9, 2) * [W, H], rng.uniform(12.0, 35.0) * s
        ang = np.linspace(0, 2 * math.pi, 48, endpoint=False)
        wobble = np.convolve(np.tile(rng.standard_normal(48), 3), np.ones(5) / 5, "same")[48:96]
        rad = r * (1 + 0.18 * wobble)
        pond = c + np.stack([np.cos(ang) * rad * 1.4, np.sin(ang) * rad], axis=1)
        _line(img, pond, (35, 70, 50), 4 * s, closed=True)
        cv2.fillPoly(img, [_pts(pond)], (75, 70, 40), cv2.LINE_AA, _SHIFT)
        cv2.fillPoly(block, [_pts(pond)], 255, cv2.LINE_8, _SHIFT)
        _line(forest, pond, 255, 14 * s, closed=True)


def _road_paths(rng: np.random.Generator, W: int, H: int, s: float, area_km2: float
                ) -> tuple[FloatArray, list[FloatArray], list[FloatArray]]:
    """Centre lines (pixels) of the asphalt road, the gravel roads and the field tracks."""
    side = int(rng.integers(4))
    main = _bezier(np.array([_edge_point(rng, W, H, side), rng.uniform(0.2, 0.8, 2) * [W, H],
                             rng.uniform(0.2, 0.8, 2) * [W, H],
                             _edge_point(rng, W, H, (side + 2) % 4)]))
    gravel: list[FloatArray] = []
    for g in range(max(2, round(2.5 * area_km2))):
        if g % 2 == 0:  # every other gravel road branches off the asphalt road
            start = main[int(rng.integers(20, len(main) - 20))]
        else:
            start = _edge_point(rng, W, H, int(rng.integers(4)))
        end = _edge_point(rng, W, H, int(rng.integers(4)))
        if rng.random() < 0.5:
            ctrl = [start + (end - start) / 3, start + 2 * (end - start) / 3]  # straight
        else:
            ctrl = [rng.uniform(0.1, 0.9, 2) * [W, H], rng.uniform(0.1, 0.9, 2) * [W, H]]
        gravel.append(_bezier(np.array([start, *ctrl, end])))
    tracks: list[FloatArray] = []
    for _ in range(round(6 * area_km2) + 1):
        along = gravel[int(rng.integers(len(gravel)))]
        p0 = along[int(rng.integers(len(along)))]
        ang, length = rng.uniform(0, 2 * math.pi), rng.uniform(80, 300) * s
        p3 = p0 + length * np.array([math.cos(ang), math.sin(ang)])
        bend = rng.normal(0, 0.15 * length, 2)
        tracks.append(_bezier(np.array([p0, p0 + (p3 - p0) / 3 + bend, p0 + 2 * (p3 - p0) / 3,
                                        p3]), 80))
    return main, gravel, tracks


def _draw_roads(img: ImageArray, block: ImageArray, main: FloatArray, gravel: list[FloatArray],
                s: float) -> None:
    """Gravel roads with wheel ruts, then the asphalt road with shoulders and markings."""
    for g in gravel:
        _line(img, g, (140, 160, 172), 4.0 * s)
        for d in (-0.9, 0.9):
            _line(img, _offset(g, d * s), (118, 135, 148), 0.5 * s)
        _line(block, g, 255, 5.0 * s)
    _line(img, main, (120, 130, 130), 8.0 * s)  # shoulders
    _line(img, main, (78, 80, 82), 6.5 * s)
    for d in (-2.9, 2.9):
        _line(img, _offset(main, d * s), (200, 205, 205), 0.15 * s)
    _dashes(img, main, s)
    _line(block, main, 255, 9.0 * s)


def _sensor_look(rng: np.random.Generator, img: ImageArray) -> ImageArray:
    """Pixel grain (+-5 grey levels, saturating) and a slight optical blur.

    Computed in strips of rows with ``_BLUR_MARGIN_ROWS`` of context on each side (the sigma-0.6
    blur's kernel reaches 2 rows), so the result is identical to the whole-image computation
    while the temporaries stay strip-sized.
    """
    H = img.shape[0]
    grain = rng.integers(0, 11, img.shape[:2], dtype=np.uint8)  # one draw: the same stream
    out = np.empty_like(img)
    for r0 in range(0, H, _STRIP_ROWS):
        r1 = min(r0 + _STRIP_ROWS, H)
        a0, a1 = max(r0 - _BLUR_MARGIN_ROWS, 0), min(r1 + _BLUR_MARGIN_ROWS, H)
        g = grain[a0:a1]
        five = np.full_like(g, 5)
        up, down = cv2.subtract(g, five), cv2.subtract(five, g)
        noisy = cv2.subtract(cv2.add(img[a0:a1], cv2.merge([up, up, up])),
                             cv2.merge([down, down, down]))
        out[r0:r1] = cv2.GaussianBlur(noisy, (0, 0), 0.6)[r0 - a0:r1 - a0]
    return out


def procedural_image(seed: int = 0, width_px: int = 4800, height_px: int = 4800,
                     gsd_m: float = 0.25) -> ImageArray:
    """A ``height_px`` x ``width_px`` BGR uint8 synthetic rural orthophoto at ``gsd_m`` m/pixel."""
    if not (isinstance(width_px, int) and isinstance(height_px, int)
            and 16 <= width_px <= 20000 and 16 <= height_px <= 20000):
        raise MapError(f"procedural map: size {width_px}x{height_px} px outside 16..20000")
    if not (math.isfinite(gsd_m) and 0.02 <= gsd_m <= 5.0):
        raise MapError(f"procedural map: gsd {gsd_m} m/px outside [0.02, 5]")
    rng = np.random.default_rng(seed)
    W, H, s = width_px, height_px, 1.0 / gsd_m
    area_km2 = W * H * gsd_m**2 / 1e6
    lo = _LazyNoise(rng, H, W, 25.0 * s)
    lo_full = lo.crop(0, H, 0, W)  # coarse: whole (per-parcel crops would resize 7x the area)
    mid = _LazyNoise(rng, H, W, 1.0 * s)  # fine: never whole, cropped per parcel (peak memory)
    img = np.zeros((H, W, 3), np.uint8)
    parcels = _parcels(rng, W, H, s)
    kinds = _fields(rng, img, parcels, s, lo_full, mid)
    del lo, lo_full, mid
    forest = np.zeros((H, W), np.uint8)  # where trees grow
    for poly, kind in zip(parcels, kinds, strict=True):
        if kind == "forest":
            cv2.fillPoly(forest, [_pts(poly)], 255, cv2.LINE_8, _SHIFT)
    clumps = _LazyNoise(rng, H, W, 18.0 * s).above(1.9)
    block = np.zeros((H, W), np.uint8)  # where no tree may stand (water, roads, buildings)
    _water(rng, img, block, forest, s, area_km2)
    main, gravel, tracks = _road_paths(rng, W, H, s, area_km2)
    for t in tracks:
        for d in (-0.9, 0.9):
            _line(img, _offset(t, d * s), (85, 110, 130), 0.45 * s)
    farms = _buildings(rng, img, block, gravel + [main], s, max(1, round(4 * area_km2)))
    _draw_roads(img, block, main, gravel, s)
    for centre in farms:  # a few tree groups around each farmstead
        for _ in range(int(rng.integers(3, 7))):
            ang, dist = rng.uniform(0, 2 * math.pi), rng.uniform(25.0, 45.0) * s
            at = centre + dist * np.array([math.cos(ang), math.sin(ang)])
            radius = round(rng.uniform(6, 14) * s)
            cv2.circle(forest, tuple(np.rint(at).astype(int).tolist()), radius, 255, -1)
    tree_zone = ((forest > 0) | clumps) & (block == 0)
    del forest, clumps, block  # full-size masks no longer needed: free them first (peak memory)
    _trees(rng, img, tree_zone, s, spacing_m=3.4, density=0.85)
    return _sensor_look(rng, img)


def _cuts(W: int, H: int, gsd_m: float) -> list[tuple[int, int, int, int]]:
    """``(r0, r1, c0, c1)`` of the 2x2 overlapping tiles, row-major from the north-west."""
    ov = max(2, round(TILE_OVERLAP_M / gsd_m))
    cuts_c, cuts_r = [(0, W // 2 + ov), (W // 2 - ov, W)], [(0, H // 2 + ov), (H // 2 - ov, H)]
    return [(r0, r1, c0, c1) for r0, r1 in cuts_r for c0, c1 in cuts_c]


_LIVE: dict[tuple[int, int, int, float], tuple[list[weakref.ref[ImageArray]], tuple[int, ...]]] = {}
"""Per (seed, size, gsd): weak references to the tile images of the newest map built, and their
CRC-32 when built (a changed image is never copied into a new map)."""


def _tile_images(seed: int, width_px: int, height_px: int, gsd_m: float) -> list[ImageArray]:
    """Fresh, writable 2x2 tile images of one procedural image.

    Copied from the newest map of the same parameters while that map is alive and its tiles are
    unchanged (CRC-32), otherwise generated again. Nothing is kept besides the maps themselves:
    an earlier version cached the whole image, which doubled a replay's map memory (~70 MB).
    """
    key = (seed, width_px, height_px, gsd_m)
    tiles: list[ImageArray] | None = None
    if key in _LIVE:
        refs, crcs = _LIVE[key]
        live = [r() for r in refs]
        if all(a is not None for a in live) and tuple(zlib.crc32(a) for a in live) == crcs:
            tiles = [np.array(a) for a in live]
    if tiles is None:
        img = procedural_image(seed, width_px, height_px, gsd_m)
        tiles = [np.array(img[r0:r1, c0:c1]) for r0, r1, c0, c1 in _cuts(width_px, height_px, gsd_m)]
        del img
        crcs = tuple(zlib.crc32(a) for a in tiles)
    _LIVE[key] = ([weakref.ref(a) for a in tiles], crcs)
    return tiles


def procedural_map(seed: int = 0, size_m: tuple[float, float] = (1200.0, 1200.0),
                   gsd_m: float = 0.25, with_gap: bool = False,
                   ground_elevation_amsl_m: float = GROUND_ELEVATION_AMSL_M) -> GeoMap:
    """The procedural map as 2x2 overlapping tiles (see the module docstring for the place).

    ``size_m`` is ``(extent_north_m, extent_east_m)``. Neighbouring tiles overlap by
    ``TILE_OVERLAP_M`` metres on each side of the cut. With ``with_gap`` the north-east tile has no
    imagery (a map gap with its footprint). Each map owns writable tile images; building the same
    map again while one is alive copies its (unchanged) tiles instead of generating them again.
    """
    size_n, size_e = (float(v) for v in size_m)
    if not (math.isfinite(size_n) and math.isfinite(size_e) and size_n > 0 and size_e > 0):
        raise MapError(f"procedural map: size {size_m} m must be positive")
    W, H = round(size_e / gsd_m), round(size_n / gsd_m)
    images = _tile_images(int(seed), W, H, float(gsd_m))
    ltp = LocalTangentPlane(ORIGIN_LAT_DEG, ORIGIN_LON_DEG, ground_elevation_amsl_m)
    north_max, east_min = (H - 1) / 2 * gsd_m, -(W - 1) / 2 * gsd_m
    tiles = []
    for k, (r0, r1, c0, c1) in enumerate(_cuts(W, H, gsd_m)):
        ri, ci = divmod(k, 2)
        px = np.array([[c0 - 0.5, r0 - 0.5], [c1 - 0.5, r0 - 0.5], [c1 - 0.5, r1 - 0.5],
                       [c0 - 0.5, r1 - 0.5]])
        lat, lon, _ = ltp.geodetic_from_ned(north_max - px[:, 1] * gsd_m,
                                            east_min + px[:, 0] * gsd_m)
        name = f"procedural_{seed}_{'ns'[ri]}{'we'[ci]}"
        gap = with_gap and ri == 0 and ci == 1
        tiles.append(MapTile(name=name, corners_latlon=np.stack([lat, lon], axis=-1),
                             width=c1 - c0, height=r1 - r0,
                             image=None if gap else images[k]))
    gmap = GeoMap(f"procedural_{seed}", tiles, ground_elevation_amsl_m,
                  source=f"builtin:procedural?seed={seed}",
                  origin_latlon=(ORIGIN_LAT_DEG, ORIGIN_LON_DEG))
    gmap.ground_elevation_source = "builtin"
    return gmap
