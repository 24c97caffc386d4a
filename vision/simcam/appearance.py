"""Appearance change between the reference map and what the simulated camera sees.

Two kinds of change, both driven by a seeded :class:`numpy.random.Generator`:

* **Static scene changes** (:func:`apply_static_changes`), applied once to the camera's north-up
  ground raster (:class:`vision.simcam.source.CameraSource`): re-textured fields/forest regions
  (colour k-means segmentation on a ~1 m downsampled copy, then a new synthetic crop/soil texture
  or a strong hue/saturation/brightness shift — "new season"), smooth local displacement fields in
  textured areas standing in for tree and building parallax, occluders (cars, new small buildings
  with cast shadows), cloud shadows, and a global gamma / white balance / contrast change.
* **Per-frame photometric effects** (:func:`apply_frame_effects`) on a rendered camera image:
  auto exposure, brightness flicker, vignetting, motion blur along the image motion direction,
  Gaussian + shot sensor noise and JPEG compression.

Levels (:data:`LEVELS`) go ``same`` (nothing at all) -> ``mild`` -> ``perturbed`` (default) ->
``hard``; every parameter is documented on :class:`AppearanceLevel`. Ground-raster units: pixels
of the raster (``gsd_m`` metres each, north-up); sizes given in metres are converted with
``gsd_m``. Memory: full-resolution work is done in row strips of at most ~4 Mpx, so building a
150 Mpx source needs only the raster itself plus a few hundred MB of temporaries.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.errors import InputError

ImageArray = NDArray[np.uint8]
BoolArray = NDArray[np.bool_]
F32 = NDArray[np.float32]

_STRIP_PX = 4_000_000
AUTO_EXPOSURE_TARGET = 115.0  # grey level the frame mean is pulled to (non-"same" levels)
AUTO_EXPOSURE_LIMITS = (0.7, 1.6)
_MAX_WARP_PX = 12.0  # displacement clip (raster px); strips are padded by this much


@dataclass(frozen=True, slots=True)
class AppearanceLevel:
    """Parameters of one appearance level (all zero / neutral for ``same``).

    Static (ground raster): ``gsd_factor`` camera-source gsd / map gsd; ``region_fraction`` target
    fraction of the valid area whose regions are changed; ``region_texture_prob`` probability that a
    changed region gets a synthetic texture (else a colour shift); ``hue_shift_deg`` largest hue
    shift; ``value_spread`` relative brightness/saturation change of shifted regions;
    ``cars_per_ha`` / ``buildings_per_ha`` occluder densities (per hectare of valid ground);
    ``cloud_cover`` fraction of the area under cloud shadow, ``cloud_shadow_gain`` brightness
    factor there; ``parallax_m`` displacement amplitude (metres) in the most textured areas;
    ``gamma_spread``, ``white_balance_spread``, ``contrast_spread`` half-widths of the global
    gamma (``1 +- s``), per-channel gain (``1 +- s``) and contrast (``1 +- s``) draws.

    Per frame: auto exposure scales the frame mean towards :data:`AUTO_EXPOSURE_TARGET` (gain
    limited to ``AUTO_EXPOSURE_LIMITS``, as a real camera would after a cloud shadow or a darker
    scene); ``flicker_sigma`` relative std of a frame-wide gain on top; ``vignetting`` relative
    brightness loss at the image corner; ``read_noise_sigma`` Gaussian noise (grey levels);
    ``shot_noise_gain`` shot-noise variance per grey level; ``jpeg_quality`` (0 = no JPEG).
    """

    name: str
    gsd_factor: float
    region_fraction: float
    region_texture_prob: float
    hue_shift_deg: float
    value_spread: float
    cars_per_ha: float
    buildings_per_ha: float
    cloud_cover: float
    cloud_shadow_gain: float
    parallax_m: float
    gamma_spread: float
    white_balance_spread: float
    contrast_spread: float
    flicker_sigma: float
    vignetting: float
    read_noise_sigma: float
    shot_noise_gain: float
    jpeg_quality: int

    @property
    def is_identity(self) -> bool:
        """True for ``same``: no appearance change of any kind."""
        return self.name == "same"


# One row per level, columns in the field order of AppearanceLevel (see its docstring):
_LEVEL_TABLE: dict[str, tuple[float, ...]] = {
    #            gsd  region tex   hue   value cars bldg cloud gain  parlx gamma wb    contr
    #            flick vign  read  shot  jpeg
    "same":      (1.0, 0.00, 0.00, 0.0, 0.00, 0.0, 0.0, 0.00, 1.00, 0.00, 0.00, 0.00, 0.00,
                  0.00, 0.00, 0.0, 0.00, 0),
    "mild":      (0.7, 0.12, 0.25, 12.0, 0.15, 1.0, 0.0, 0.00, 1.00, 0.15, 0.10, 0.03, 0.10,
                  0.01, 0.15, 1.0, 0.02, 90),
    "perturbed": (1.4, 0.30, 0.50, 25.0, 0.30, 3.0, 0.5, 0.15, 0.70, 0.40, 0.25, 0.07, 0.20,
                  0.03, 0.30, 2.0, 0.05, 75),
    "hard":      (1.4, 0.55, 0.65, 40.0, 0.45, 6.0, 1.5, 0.30, 0.55, 0.80, 0.40, 0.12, 0.30,
                  0.06, 0.45, 3.5, 0.10, 55),
}
LEVELS: dict[str, AppearanceLevel] = {
    name: AppearanceLevel(name, *row[:-1], jpeg_quality=int(row[-1]))  # type: ignore[arg-type, misc]
    for name, row in _LEVEL_TABLE.items()
}


def appearance_level(name: str) -> AppearanceLevel:
    """The :class:`AppearanceLevel` called ``name``; one-line InputError for an unknown name."""
    try:
        return LEVELS[name]
    except (KeyError, TypeError):
        raise InputError(
            f"appearance level {name!r} is not one of {', '.join(LEVELS)}"
        ) from None


@dataclass(frozen=True, slots=True)
class StaticChangeSummary:
    """What :func:`apply_static_changes` did (for logs and reports)."""

    regions_changed: int = 0
    changed_area_fraction: float = 0.0
    cars: int = 0
    buildings: int = 0
    cloud_shadow_fraction: float = 0.0
    parallax_rms_px: float = 0.0
    gamma: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    contrast: float = 1.0


# ------------------------------------------------------------------------------------------------
# helpers: coarse grids, strips
# ------------------------------------------------------------------------------------------------


def _sample_coarse(coarse: NDArray[np.float32], j0: int, j1: int, i0: int, i1: int,
                   scale: float, origin: tuple[int, int] = (0, 0)) -> NDArray[np.float32]:
    """Bilinear values of a coarse grid (``scale`` fine px per cell) at fine rows/cols j0:j1, i0:i1.

    ``origin`` is the (row, col) cell of ``coarse[0, 0]`` when ``coarse`` is a crop.
    """
    xs = (np.arange(i0, i1, dtype=np.float32) + 0.5) / scale - 0.5 - origin[1]
    ys = (np.arange(j0, j1, dtype=np.float32) + 0.5) / scale - 0.5 - origin[0]
    mx = np.repeat(xs[None, :], j1 - j0, axis=0)
    my = np.repeat(ys[:, None], i1 - i0, axis=1)
    out = cv2.remap(coarse, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.float32)


def _for_strips(image: ImageArray, rows: tuple[int, int], cols: tuple[int, int], pad: int,
                fn: Callable[[ImageArray, int, int, int], ImageArray]) -> None:
    """Replace ``image[j0:j1, i0:i1]`` strip by strip with ``fn(padded_block, j0, j1, pad_top)``.

    ``fn`` gets the block padded by up to ``pad`` rows above and below (read from the unmodified
    image: each strip is written only after the next one has been computed) and returns the
    ``j1 - j0`` core rows.
    """
    (r0, r1), (i0, i1) = rows, cols
    step = max(4 * pad + 16, _STRIP_PX // max(i1 - i0, 1))
    pending: tuple[int, int, ImageArray] | None = None
    for j0 in range(r0, r1, step):
        j1 = min(r1, j0 + step)
        a, b = max(0, j0 - pad), min(image.shape[0], j1 + pad)
        out = fn(image[a:b, i0:i1], j0, j1, j0 - a)
        if pending is not None:
            image[pending[0]:pending[1], i0:i1] = pending[2]
        pending = (j0, j1, out)
    if pending is not None:
        image[pending[0]:pending[1], i0:i1] = pending[2]


def _coarse_scale(shape: tuple[int, int], gsd_m: float, cell_m: float = 1.0,
                  max_cells: int = 1_500_000) -> float:
    """Fine pixels per coarse cell: ~``cell_m`` cells, at most ``max_cells`` of them, >= 1."""
    h, w = shape
    s = max(cell_m / gsd_m, 1.0, math.sqrt(h * w / max_cells))
    return float(s)


def _smooth_noise(shape: tuple[int, int], sigma_cells: float, rng: np.random.Generator) -> F32:
    """Zero-mean, unit-std Gaussian-smoothed white noise on a grid."""
    n = rng.standard_normal(shape).astype(np.float32)
    if sigma_cells > 0.3:
        n = np.asarray(cv2.GaussianBlur(n, (0, 0), sigma_cells, borderType=cv2.BORDER_REFLECT),
                       dtype=np.float32)
    sd = float(n.std())
    return (n - float(n.mean())) / (sd if sd > 1e-9 else 1.0)


# ------------------------------------------------------------------------------------------------
# regions
# ------------------------------------------------------------------------------------------------


def _kmeans(x: F32, k: int, rng: np.random.Generator, iters: int = 12) -> F32:
    """Lloyd k-means centres of rows of ``x`` (seeded initialisation, deterministic)."""
    centres = x[rng.choice(len(x), size=k, replace=False)].copy()
    for _ in range(iters):
        d = ((x[:, None, :] - centres[None, :, :]) ** 2).sum(-1)
        lab = d.argmin(1)
        for c in range(k):
            sel = x[lab == c]
            if len(sel):
                centres[c] = sel.mean(0)
    return centres


def segment_regions(
    image: ImageArray, valid: BoolArray, scale: float, rng: np.random.Generator, k: int = 6,
    min_cells: int = 150,
) -> tuple[NDArray[np.int32], NDArray[np.int64]]:
    """Colour regions on a coarse copy (``scale`` fine px per cell).

    Returns the coarse region-id map (-1: no region) and per-region ``(x, y, w, h, area)`` cells.
    """
    h, w = image.shape[:2]
    hc, wc = max(1, round(h / scale)), max(1, round(w / scale))
    small = cv2.resize(image, (wc, hc), interpolation=cv2.INTER_AREA)
    vsmall = cv2.resize(valid.astype(np.uint8) * 255, (wc, hc), interpolation=cv2.INTER_AREA) == 255
    small = cv2.GaussianBlur(small, (0, 0), 1.5)
    feats = cv2.cvtColor(small, cv2.COLOR_BGR2Lab).reshape(-1, 3).astype(np.float32)
    pool = np.flatnonzero(vsmall.ravel())
    ids = np.full((hc, wc), -1, np.int32)
    if len(pool) < max(k, min_cells):
        return ids, np.zeros((0, 5), np.int64)
    fit = feats[rng.choice(pool, size=min(len(pool), 40_000), replace=False)]
    centres = _kmeans(fit, k, rng)
    labels = np.empty(len(feats), np.uint8)
    for a in range(0, len(feats), 250_000):
        d = ((feats[a:a + 250_000, None, :] - centres[None]) ** 2).sum(-1)
        labels[a:a + 250_000] = d.argmin(1)
    labels2d = np.asarray(cv2.medianBlur(labels.reshape(hc, wc), 5), dtype=np.uint8)
    stats_all: list[NDArray[np.int32]] = []
    for c in range(k):
        mask = ((labels2d == c) & vsmall).astype(np.uint8)
        n, comp, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=4)
        lut = np.full(n, -1, np.int32)
        for r in range(1, n):
            if stats[r, cv2.CC_STAT_AREA] >= min_cells:
                lut[r] = len(stats_all)
                stats_all.append(stats[r, :5])
        ids = np.where(lut[comp] >= 0, lut[comp], ids)
    return ids, np.asarray(stats_all, np.int64).reshape(-1, 5)


_PALETTE_BGR = np.array([[60, 140, 80], [70, 170, 150], [90, 180, 210], [60, 90, 130],
                         [50, 65, 85], [140, 185, 200], [40, 110, 60]], np.float32)


def _low_freq(shape: tuple[int, int], j0: int, i0: int, gsd_m: float, params: F32) -> F32:
    """Sum of three plane waves (metres scale in ``params`` rows: angle, wavelength, phase)."""
    y = ((np.arange(j0, j0 + shape[0], dtype=np.float32)) * gsd_m)[:, None]
    x = ((np.arange(i0, i0 + shape[1], dtype=np.float32)) * gsd_m)[None, :]
    out = np.zeros(shape, np.float32)
    for ang, lam, ph in params:
        out += np.sin((x * math.cos(ang) + y * math.sin(ang)) * (2 * math.pi / lam) + ph)
    return (out / len(params)).astype(np.float32)


@dataclass(frozen=True, slots=True)
class _RegionChange:
    """How one region changes: ``kind`` "shift" (colour) or a synthetic "rows" / "soil" texture."""

    kind: str
    dh: float = 0.0  # hue shift, OpenCV half-degrees
    ds: float = 1.0  # saturation factor
    dv: float = 1.0  # brightness factor
    smooth: bool = False  # blur away fine texture first (mown / harvested)
    colour: tuple[float, float, float] = (0.0, 0.0, 0.0)  # BGR base colour
    waves: tuple[tuple[float, float, float], ...] = ()  # (angle rad, wavelength m, phase rad)
    angle: float = 0.0  # crop-row direction, rad
    spacing_m: float = 1.0  # crop-row spacing
    contrast: float = 0.0  # crop-row relative amplitude


def _region_texture(c: _RegionChange, block: ImageArray, j0: int, i0: int, gsd_m: float,
                    rng: np.random.Generator) -> F32:
    """New BGR float texture for one block (rows from ``j0``, cols from ``i0``) of a region."""
    shape = block.shape[:2]
    if c.kind == "shift":
        src = cv2.GaussianBlur(block, (0, 0), max(0.4 / gsd_m, 0.5)) if c.smooth else block
        hsv = cv2.cvtColor(src, cv2.COLOR_BGR2HSV).astype(np.float32)
        hsv[..., 0] = np.mod(hsv[..., 0] + c.dh, 180.0)
        hsv[..., 1] *= c.ds
        hsv[..., 2] *= c.dv
        hsv = np.clip(hsv, 0, [179, 255, 255]).astype(np.uint8)
        return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR).astype(np.float32)
    lum = 1.0 + 0.12 * _low_freq(shape, j0, i0, gsd_m, np.asarray(c.waves, np.float32))
    grain = rng.standard_normal(shape).astype(np.float32)
    lum += 0.06 * cv2.GaussianBlur(grain, (0, 0), max(0.25 / gsd_m, 0.5)) + 0.03 * grain
    if c.kind == "rows":
        y = (np.arange(j0, j0 + shape[0], dtype=np.float32) * gsd_m)[:, None]
        x = (np.arange(i0, i0 + shape[1], dtype=np.float32) * gsd_m)[None, :]
        phase = (x * math.cos(c.angle) + y * math.sin(c.angle)) * (2 * math.pi / c.spacing_m)
        lum += c.contrast * np.sin(phase)
    return lum[..., None] * np.asarray(c.colour, np.float32)[None, None, :]


def _region_change(level: AppearanceLevel, rng: np.random.Generator) -> _RegionChange:
    """Draw one region's change for ``level``."""
    if rng.random() < level.region_texture_prob:
        kind = "rows" if rng.random() < 0.6 else "soil"
        colour = _PALETTE_BGR[rng.integers(len(_PALETTE_BGR))] * rng.uniform(0.85, 1.15, 3)
        waves = tuple((float(a), float(lam), float(ph)) for a, lam, ph in zip(
            rng.uniform(0, math.pi, 3), rng.uniform(12, 60, 3), rng.uniform(0, 2 * math.pi, 3),
            strict=True))
        return _RegionChange(kind, colour=(float(colour[0]), float(colour[1]), float(colour[2])),
                             waves=waves, angle=float(rng.uniform(0, math.pi)),
                             spacing_m=float(rng.uniform(0.8, 3.0)),
                             contrast=float(rng.uniform(0.08, 0.25)))
    sign = rng.choice([-1.0, 1.0], size=3)
    mag = rng.uniform(0.5, 1.0, size=3)
    return _RegionChange(
        "shift",
        dh=float(sign[0] * mag[0] * level.hue_shift_deg / 2.0),
        ds=float(1.0 + sign[1] * mag[1] * level.value_spread),
        dv=float(1.0 + sign[2] * mag[2] * level.value_spread),
        smooth=bool(rng.random() < 0.3),
    )


def _retexture_regions(image: ImageArray, valid: BoolArray, gsd_m: float, level: AppearanceLevel,
                       rng: np.random.Generator) -> tuple[int, float]:
    scale = _coarse_scale(image.shape[:2], gsd_m)
    ids, stats = segment_regions(image, valid, scale, rng)
    total = float((ids >= 0).sum())
    if total == 0:
        return 0, 0.0
    target = level.region_fraction * float(valid.mean()) * ids.size
    changed, area = 0, 0.0
    h, w = image.shape[:2]
    for r in rng.permutation(len(stats)):
        x, y, bw, bh, cells = (int(v) for v in stats[r])
        if area >= target:
            break
        if area + cells > 1.3 * target and area > 0:
            continue
        cy0, cx0 = max(0, y - 1), max(0, x - 1)
        crop = (ids[cy0:y + bh + 1, cx0:x + bw + 1] == r).astype(np.float32)
        j0, j1 = max(0, int(cy0 * scale)), min(h, int(math.ceil((y + bh + 1) * scale)))
        i0, i1 = max(0, int(cx0 * scale)), min(w, int(math.ceil((x + bw + 1) * scale)))
        change = _region_change(level, rng)

        def fn(block: ImageArray, a: int, b: int, top: int, crop: F32 = crop,
               change: _RegionChange = change, i0: int = i0, i1: int = i1,
               origin: tuple[int, int] = (cy0, cx0)) -> ImageArray:
            core = block[top:top + b - a]
            m = _sample_coarse(crop, a, b, i0, i1, scale, origin) * valid[a:b, i0:i1]
            new = _region_texture(change, block, a - top, i0, gsd_m, rng)[top:top + b - a]
            out = core.astype(np.float32) * (1.0 - m[..., None]) + new * m[..., None]
            return np.clip(out + 0.5, 0, 255).astype(np.uint8)

        _for_strips(image, (j0, j1), (i0, i1), 8, fn)
        changed += 1
        area += cells
    return changed, area / ids.size


# ------------------------------------------------------------------------------------------------
# parallax, occluders, clouds, global colour
# ------------------------------------------------------------------------------------------------


def _parallax_warp(image: ImageArray, valid: BoolArray, gsd_m: float, level: AppearanceLevel,
                   rng: np.random.Generator) -> float:
    """Smooth random displacement (strongest where textured) applied with cv2.remap; RMS in px.

    ``valid`` is warped alike and updated in place (a pixel that took texture from nodata is
    invalid).
    """
    scale = _coarse_scale(image.shape[:2], gsd_m)
    h, w = image.shape[:2]
    hc, wc = max(1, round(h / scale)), max(1, round(w / scale))
    grey = cv2.cvtColor(cv2.resize(image, (wc, hc), interpolation=cv2.INTER_AREA),
                        cv2.COLOR_BGR2GRAY).astype(np.float32)
    tex = cv2.GaussianBlur(np.hypot(cv2.Sobel(grey, -1, 1, 0), cv2.Sobel(grey, -1, 0, 1)),
                           (0, 0), 2.0)
    vsmall = cv2.resize(valid.view(np.uint8), (wc, hc), interpolation=cv2.INTER_AREA) == 1
    weight = np.clip(tex / max(float(np.percentile(tex, 90)), 1e-3), 0.0, 1.0) * vsmall
    amp_px = level.parallax_m / gsd_m
    sigma_cells = max(3.0 / (scale * gsd_m), 1.0)  # ~3 m correlation length
    d = np.stack([_smooth_noise((hc, wc), sigma_cells, rng) for _ in range(2)], axis=-1)
    d = np.clip(d * (amp_px * weight)[..., None], -_MAX_WARP_PX, _MAX_WARP_PX).astype(np.float32)
    pad = int(_MAX_WARP_PX) + 2

    def fn(block: ImageArray, a: int, b: int, top: int) -> ImageArray:
        disp = _sample_coarse(d, a, b, 0, w, scale)
        mx = np.arange(w, dtype=np.float32)[None, :] + disp[..., 0]
        my = np.arange(b - a, dtype=np.float32)[:, None] + top + disp[..., 1]
        return np.asarray(cv2.remap(block, mx, my, cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REFLECT), dtype=np.uint8)

    _for_strips(image, (0, h), (0, w), pad, fn)
    valid_u8 = valid.astype(np.uint8) * np.uint8(255)
    _for_strips(valid_u8, (0, h), (0, w), pad, fn)
    np.logical_and(valid, valid_u8 == 255, out=valid)
    return float(np.sqrt(np.mean(d**2) * 2.0))


def _random_points(valid: BoolArray, n: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """Up to ``n`` uniform raster points (x, y) on valid pixels (rejection sampling)."""
    h, w = valid.shape
    pts = np.column_stack([rng.uniform(0, w - 1, 4 * n + 8), rng.uniform(0, h - 1, 4 * n + 8)])
    ok = valid[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    return pts[ok][:n]


def _rect(cx: float, cy: float, length: float, width: float, ang: float) -> NDArray[np.float64]:
    c, s = math.cos(ang), math.sin(ang)
    u, v = np.array([c, s]) * length / 2, np.array([-s, c]) * width / 2
    return np.array([[cx, cy] + u + v, [cx, cy] + u - v, [cx, cy] - u - v, [cx, cy] - u + v])


def _draw_object(image: ImageArray, foot: NDArray[np.float64], shadow_px: NDArray[np.float64],
                 colours: list[NDArray[np.float64]], split: bool) -> None:
    """Darken the cast shadow of a box footprint (raster px), then paint its roof."""
    hull = cv2.convexHull(np.vstack([foot, foot + shadow_px]).astype(np.float32))[:, 0, :]
    allp = np.vstack([hull, foot])
    i0, j0 = (np.floor(allp.min(0)) - 2).astype(int)
    i1, j1 = (np.ceil(allp.max(0)) + 3).astype(int)
    h, w = image.shape[:2]
    i0, j0, i1, j1 = max(i0, 0), max(j0, 0), min(i1, w), min(j1, h)
    if i1 <= i0 or j1 <= j0:
        return
    off = np.array([i0, j0], float)
    block = image[j0:j1, i0:i1].astype(np.float32)
    sh = np.zeros(block.shape[:2], np.uint8)
    cv2.fillConvexPoly(sh, np.round((hull - off) * 16).astype(np.int32), 255, cv2.LINE_AA, 4)
    block *= 1.0 - 0.5 * (sh.astype(np.float32) / 255.0)[..., None]
    parts = [foot] if not split else [np.array([foot[0], foot[1], (foot[1] + foot[2]) / 2,
                                                (foot[0] + foot[3]) / 2]),
                                      np.array([(foot[0] + foot[3]) / 2, (foot[1] + foot[2]) / 2,
                                                foot[2], foot[3]])]
    for poly, col in zip(parts, colours, strict=False):
        m = np.zeros(block.shape[:2], np.uint8)
        cv2.fillConvexPoly(m, np.round((poly - off) * 16).astype(np.int32), 255, cv2.LINE_AA, 4)
        a = (m.astype(np.float32) / 255.0)[..., None]
        block = block * (1.0 - a) + a * np.asarray(col, np.float32)
    image[j0:j1, i0:i1] = np.clip(block + 0.5, 0, 255).astype(np.uint8)


_CAR_BGR = [(235, 235, 235), (30, 30, 30), (170, 170, 165), (40, 40, 180), (150, 80, 30)]
_ROOF_BGR = [(90, 90, 95), (50, 60, 140), (170, 170, 170), (60, 80, 110)]


def _occluders(image: ImageArray, valid: BoolArray, gsd_m: float, level: AppearanceLevel,
               rng: np.random.Generator) -> tuple[int, int]:
    area_ha = float(valid.sum()) * gsd_m**2 / 1e4
    sun_az, sun_el = rng.uniform(0, 2 * math.pi), rng.uniform(math.radians(25), math.radians(60))
    away = -np.array([math.sin(sun_az), -math.cos(sun_az)])  # raster (x east, y south), from sun
    n_cars = int(rng.poisson(level.cars_per_ha * area_ha))
    n_bld = int(rng.poisson(level.buildings_per_ha * area_ha))
    for x, y in _random_points(valid, n_cars, rng):
        foot = _rect(x, y, rng.uniform(4.2, 5.0) / gsd_m, rng.uniform(1.7, 1.9) / gsd_m,
                     rng.uniform(0, 2 * math.pi))
        col = np.asarray(_CAR_BGR[rng.integers(len(_CAR_BGR))], float) * rng.uniform(0.9, 1.1)
        _draw_object(image, foot, away * 1.5 / math.tan(sun_el) / gsd_m, [col], False)
    for x, y in _random_points(valid, n_bld, rng):
        foot = _rect(x, y, rng.uniform(7, 15) / gsd_m, rng.uniform(5, 10) / gsd_m,
                     rng.uniform(0, 2 * math.pi))
        col = np.asarray(_ROOF_BGR[rng.integers(len(_ROOF_BGR))], float) * rng.uniform(0.9, 1.1)
        height = rng.uniform(3.0, 7.0)
        _draw_object(image, foot, away * height / math.tan(sun_el) / gsd_m,
                     [col * 1.12, col * 0.82], True)
    return n_cars, n_bld


def _global_and_clouds(
    image: ImageArray, valid: BoolArray, gsd_m: float, level: AppearanceLevel,
    rng: np.random.Generator,
) -> tuple[float, float, tuple[float, float, float], float]:
    """Cloud shadows (smooth soft-thresholded noise, ~60 m blobs) then a per-channel colour LUT."""
    h, w = image.shape[:2]
    cloud: F32 | None = None
    cloud_frac = 0.0
    scale = max(15.0 / gsd_m, 1.0)  # 15 m cells
    if level.cloud_cover > 0:
        n = _smooth_noise((max(2, round(h / scale)), max(2, round(w / scale))), 3.0, rng)
        thr = float(np.quantile(n, 1.0 - level.cloud_cover))
        t = np.clip((n - thr) / 0.6 + 0.5, 0.0, 1.0)
        t = t * t * (3 - 2 * t)
        cloud = (1.0 - (1.0 - level.cloud_shadow_gain) * t).astype(np.float32)
        cloud_frac = float((t > 0.5).mean())
    gamma = float(1.0 + rng.uniform(-level.gamma_spread, level.gamma_spread))
    wb = tuple(float(g) for g in 1.0 + rng.uniform(-level.white_balance_spread,
                                                   level.white_balance_spread, 3))
    contrast = float(1.0 + rng.uniform(-level.contrast_spread, level.contrast_spread))
    x = np.arange(256, dtype=np.float64) / 255.0
    lut = np.stack([np.clip(128 + contrast * (255 * g * x**gamma - 128), 0, 255) for g in wb], -1)
    lut8 = np.round(lut).astype(np.uint8).reshape(1, 256, 3)

    def fn(block: ImageArray, a: int, b: int, top: int) -> ImageArray:
        core = block[top:top + b - a]
        if cloud is not None:
            f = _sample_coarse(cloud, a, b, 0, w, scale)
            core = np.clip(core.astype(np.float32) * f[..., None] + 0.5, 0, 255).astype(np.uint8)
        # invalid pixels are zeroed at the end
        return np.asarray(cv2.LUT(np.ascontiguousarray(core), lut8), dtype=np.uint8)

    _for_strips(image, (0, h), (0, w), 0, fn)
    return cloud_frac, gamma, (wb[0], wb[1], wb[2]), contrast


def apply_static_changes(image: ImageArray, valid: BoolArray, gsd_m: float,
                         level: AppearanceLevel, rng: np.random.Generator) -> StaticChangeSummary:
    """Apply the level's static scene changes to a north-up ground raster **in place**.

    ``image`` H×W×3 uint8 BGR, ``valid`` H×W bool (changes are drawn on valid ground only; the
    parallax warp may shrink ``valid`` by a few pixels at nodata borders, in place),
    ``gsd_m`` metres per raster pixel. Order: regions, parallax warp, occluders, clouds + colour.
    """
    if level.is_identity:
        return StaticChangeSummary()
    if not (math.isfinite(gsd_m) and gsd_m > 0):
        raise InputError(f"static changes: gsd {gsd_m} m must be positive")
    regions, frac = _retexture_regions(image, valid, gsd_m, level, rng)
    rms = _parallax_warp(image, valid, gsd_m, level, rng) if level.parallax_m > 0 else 0.0
    cars, buildings = _occluders(image, valid, gsd_m, level, rng)
    cloud_frac, gamma, wb, contrast = _global_and_clouds(image, valid, gsd_m, level, rng)
    np.multiply(image, valid[..., None], out=image)  # no texture where the map has none
    return StaticChangeSummary(regions, frac, cars, buildings, cloud_frac, rms, gamma, wb, contrast)


# ------------------------------------------------------------------------------------------------
# per-frame effects
# ------------------------------------------------------------------------------------------------


def motion_blur_kernel(length_px: float, angle_rad: float) -> F32:
    """Normalised line kernel of ``length_px`` along ``angle_rad`` (from image +u towards +v)."""
    if not (math.isfinite(length_px) and math.isfinite(angle_rad)) or length_px < 0:
        raise InputError(f"motion blur: length {length_px} px / angle {angle_rad} rad invalid")
    half = int(math.ceil(length_px / 2.0)) + 1
    k = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    n = max(2, int(math.ceil(length_px * 4)) + 1)
    t = np.linspace(-length_px / 2.0, length_px / 2.0, n)
    xs, ys = half + t * math.cos(angle_rad), half + t * math.sin(angle_rad)
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = xs - x0, ys - y0
    for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                        (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (y0 + dy, x0 + dx), wgt.astype(np.float32))
    return k / k.sum()


def vignette_gain(width: int, height: int, cx: float, cy: float, strength: float) -> F32:
    """Per-pixel gain ``1 - strength * (r / r_corner)^2 * (2 - (r / r_corner)^2)`` (1 at centre)."""
    u = np.arange(width, dtype=np.float32)[None, :] - cx
    v = np.arange(height, dtype=np.float32)[:, None] - cy
    rc2 = max(cx, width - 1 - cx) ** 2 + max(cy, height - 1 - cy) ** 2
    q = (u * u + v * v) / max(rc2, 1.0)
    return (1.0 - strength * q * (2.0 - q)).astype(np.float32)


def apply_frame_effects(image: ImageArray, level: AppearanceLevel, rng: np.random.Generator,
                        blur_px: float = 0.0, blur_angle_rad: float = 0.0,
                        vignette: F32 | None = None,
                        noise_bank: F32 | None = None) -> ImageArray:
    """Per-frame photometric effects on a rendered BGR uint8 image (returns a new image).

    Order: auto-exposure and flicker gain, vignetting (``vignette`` an H×W gain), motion blur of
    ``blur_px`` pixels along ``blur_angle_rad``, sensor noise (variance ``read_noise_sigma^2 +
    shot_noise_gain * I``), rounding to uint8, JPEG at ``jpeg_quality``. ``same`` returns the
    image unchanged. ``noise_bank`` (optional, 1-D standard normals longer than the image) makes
    the noise a slice at an ``rng``-drawn offset instead of fresh draws (much faster; the noise of
    two frames is then the same sequence at different offsets).
    """
    if level.is_identity:
        return image
    img = image.astype(np.float32)
    mean = float(cv2.mean(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))[0])
    gain = float(np.clip(AUTO_EXPOSURE_TARGET / max(mean, 1.0), *AUTO_EXPOSURE_LIMITS))
    gain *= float(np.clip(1.0 + level.flicker_sigma * rng.standard_normal(), 0.5, 1.5))
    img *= gain if vignette is None else (gain * vignette)[..., None]
    if blur_px >= 0.5:
        img = np.asarray(cv2.filter2D(img, -1, motion_blur_kernel(blur_px, blur_angle_rad),
                                      borderType=cv2.BORDER_REFLECT), dtype=np.float32)
    if level.read_noise_sigma > 0 or level.shot_noise_gain > 0:
        sigma = np.sqrt(level.read_noise_sigma**2 + level.shot_noise_gain * np.maximum(img, 0.0))
        if noise_bank is not None and noise_bank.size > img.size:
            o = int(rng.integers(0, noise_bank.size - img.size))
            img += sigma * noise_bank[o:o + img.size].reshape(img.shape)
        else:
            img += sigma * rng.standard_normal(img.shape, dtype=np.float32)
    out = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    if level.jpeg_quality > 0:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(level.jpeg_quality)])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out
