"""Feature detection, the per-map feature grid, gated descriptor matching, ground rectification.

Everything here works on **ground rasters** — the map's north-up ones (:class:`vision.maps.base.GroundRaster`
geometry: pixel ``(i, j)`` centred at ``north = north_max - j * gsd``, ``east = east_min + i * gsd``)
and the camera's rectified view (rotated: :class:`RectifiedView`) — and on ground points
``(north_m, east_m)`` in the map's NED frame. Pixel centres at integer coordinates (OpenCV).

* :func:`detect` — ORB (default) or SIFT keypoints and descriptors on a grey raster with a mask.
* :class:`MapFeatureGrid` — the map's features at one ground resolution, computed lazily per square
  cell (``cell_px`` core plus a margin wide enough for the coarsest ORB level, keypoints kept only
  in the core, so cells tile without duplicates or seams) and cached; a query returns the features
  inside a ground box.
* :func:`match_gated` — descriptor nearest neighbours with Lowe's ratio test, each query feature
  compared only with map features within its own search radius (the prior's uncertainty), done in
  spatial buckets — for ORB in a numba kernel (:mod:`vision.localize.kernels`, ~1 ns a pair), for
  SIFT with ``cv2.batchDistance`` (no Python objects per match).
* :func:`match_annulus` — the same for an unknown rotation about a roughly known centre
  (relocalisation).
* :func:`rectify_gray` — the camera image onto a ground grid at the prior pose.

Measured on the 2-core development VM (``cv2.setNumThreads(1)``): ``cv2.batchDistance`` costs about
12 ns per Hamming pair, so an ungated 1500 x 9000 match would take ~160 ms — gating by the prior's
search radius cuts the pairs 10-50x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.errors import InputError
from vision.localize.kernels import bucket_knn2_hamming
from vision.maps.base import GeoMap

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]

DETECTORS = ("orb", "sift")
_NOMINAL_SIZE_PX = {"orb": 31.0, "sift": 3.2}


@dataclass(frozen=True, slots=True)
class DetectorSpec:
    """Detector settings shared by the camera view and the map grid (so scales agree).

    ``kind`` "orb" or "sift"; ``n_levels`` ORB pyramid levels (factor ``scale_factor``);
    ``fast_threshold`` ORB's FAST threshold (grey levels); ``score`` how ORB ranks its FAST
    corners, ``"harris"`` (OpenCV's default) or ``"fast"`` (the FAST score: measured on the
    simulated benchmark, better-localised keypoints: fix error 0.44 -> 0.34 m, and skips the
    Harris pass).

    Measured: OpenCV 5.1's ORB reports level-1 keypoints about (-0.15, -0.26) px (x, y, level-0
    pixels) off the pixel-centre convention (found as a 0.25 m fix bias on the 'same' appearance
    level, zero with one level; the analytic ``+0.5 (s - 1)`` shift removes only a third of it), so
    the default is one level: both views are rectified to the same ground resolution, so the
    pyramid buys no scale invariance that is needed, and the single-level matcher was as accurate
    and faster. SIFT's octave-o keypoints are shifted by ``0.5 (2^o - 1)`` px in :func:`detect`
    (measured: fix bias 0.26 m -> 0.01 m, mean error 0.37 m -> 0.06 m on 'same').
    """

    kind: str = "orb"
    n_levels: int = 1
    scale_factor: float = 1.2
    fast_threshold: int = 6
    score: str = "harris"

    def __post_init__(self) -> None:
        if self.kind not in DETECTORS:
            raise InputError(f"detector {self.kind!r} is not one of {', '.join(DETECTORS)}")
        if self.score not in ("harris", "fast"):
            raise InputError(f"detector: ORB score {self.score!r} is not harris or fast")
        if not 1 <= self.n_levels <= 12 or not 1.05 <= self.scale_factor <= 2.0:
            raise InputError(f"detector: n_levels {self.n_levels} / scale_factor "
                             f"{self.scale_factor} out of range")

    @property
    def norm(self) -> int:
        """OpenCV norm of the descriptors."""
        return cv2.NORM_HAMMING if self.kind == "orb" else cv2.NORM_L2

    @property
    def border_px(self) -> int:
        """Margin (level-0 px) a cell needs so the coarsest level still sees its whole core."""
        if self.kind == "orb":
            return int(math.ceil(31 * self.scale_factor ** (self.n_levels - 1))) + 4
        return 24

    def create(self, max_features: int) -> cv2.Feature2D:
        """A fresh OpenCV detector for at most ``max_features`` keypoints."""
        n = max(int(max_features), 1)
        if self.kind == "orb":
            score = cv2.ORB_HARRIS_SCORE if self.score == "harris" else cv2.ORB_FAST_SCORE
            return cv2.ORB_create(nfeatures=n, scaleFactor=self.scale_factor,
                                  nlevels=self.n_levels, fastThreshold=self.fast_threshold,
                                  scoreType=score)
        return cv2.SIFT_create(nfeatures=n)


@dataclass(frozen=True, slots=True, eq=False)
class Features:
    """Keypoints of one raster: ``xy_px`` (N, 2) pixel coords ``(i, j)``, ``scale`` (N,) the
    localisation scale in raster pixels (ORB: size / 31, >= 1; SIFT: 2^octave, 0.5 for the
    upsampled octave), ``response`` (N,) detector strength, ``descriptors`` (N, D)."""

    xy_px: FloatArray
    scale: FloatArray
    descriptors: NDArray[np.generic]
    response: FloatArray

    def __len__(self) -> int:
        return len(self.xy_px)


@dataclass(frozen=True, slots=True, eq=False)
class GroundFeatures:
    """Map features in ground coordinates: ``ne_m`` (N, 2) north/east metres, ``scale`` (N,),
    ``descriptors`` (N, D)."""

    ne_m: FloatArray
    scale: FloatArray
    descriptors: NDArray[np.generic]

    def __len__(self) -> int:
        return len(self.ne_m)


def _empty_descriptors(spec: DetectorSpec) -> NDArray[np.generic]:
    return np.zeros((0, 32), np.uint8) if spec.kind == "orb" else np.zeros((0, 128), np.float32)


def detect(spec: DetectorSpec, detector: cv2.Feature2D, gray: NDArray[np.uint8],
           mask: NDArray[np.uint8] | None) -> Features:
    """Keypoints and descriptors of a grey uint8 raster; ``mask`` uint8 (255 = allowed) or None."""
    kps, desc = detector.detectAndCompute(gray, mask)
    if not kps or desc is None:
        return Features(np.zeros((0, 2)), np.zeros(0), _empty_descriptors(spec), np.zeros(0))
    n = len(kps)
    xy = np.asarray(cv2.KeyPoint_convert(kps), dtype=float).reshape(n, 2)
    response = np.fromiter((k.response for k in kps), float, n)
    if spec.kind == "orb" and spec.n_levels == 1:
        scale = np.ones(n)  # every level-0 ORB keypoint has size patchSize = 31 px
    else:
        size = np.fromiter((k.size for k in kps), float, n)
        scale = np.maximum(size / _NOMINAL_SIZE_PX[spec.kind], 1.0)
    if spec.kind == "sift":
        # OpenCV's SIFT reports an octave-o keypoint at pt_o * 2^o (octave -1 is the 2x upsampled
        # image); the octave-o pixel centre pt_o sits at (pt_o + 0.5) 2^o - 0.5 in input pixels.
        octave = np.array([(k.octave & 255) - 256 if (k.octave & 255) >= 128 else k.octave & 255
                           for k in kps], dtype=float)
        xy += (0.5 * (2.0**octave - 1.0))[:, None]
        scale = 2.0**octave  # localisation scale: the octave's pixel (sub-pixel refined)
    return Features(xy, scale, desc, response)


# --------------------------------------------------------------------------------------------------
# The map's feature grid
# --------------------------------------------------------------------------------------------------


@dataclass(eq=False)
class MapFeatureGrid:
    """Lazily computed, cached map features at ground resolution ``gsd_m`` (see module docstring).

    Cell ``(ci, cj)`` covers east ``[e0 + ci*C, e0 + (ci+1)*C)`` and north
    ``(n1 - (cj+1)*C, n1 - cj*C]`` with ``C = cell_px * gsd_m`` and ``(n1, e0)`` the map's
    north-west bound. Keypoints must lie on valid imagery eroded by ``valid_erode_px`` (their patch
    must not see nodata). ``features_per_cell`` is the detector budget per cell.
    """

    geo_map: GeoMap
    spec: DetectorSpec
    gsd_m: float
    features_per_cell: int
    cell_px: int = 256
    valid_erode_px: int = 12
    _cells: dict[tuple[int, int], GroundFeatures] = field(default_factory=dict, repr=False)
    _detector: cv2.Feature2D | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gsd_m) and self.gsd_m > 0):
            raise InputError(f"feature grid: gsd {self.gsd_m} m must be positive")
        if self.cell_px < 32:
            raise InputError(f"feature grid: cell_px {self.cell_px} must be at least 32")

    @property
    def cell_m(self) -> float:
        return self.cell_px * self.gsd_m

    @property
    def cells_computed(self) -> int:
        return len(self._cells)

    def computed_cells(self) -> dict[tuple[int, int], GroundFeatures]:
        """The cells computed so far (a copy of the mapping; the features are shared, read-only)."""
        return dict(self._cells)

    def adopt(self, cells: dict[tuple[int, int], GroundFeatures]) -> int:
        """Take precomputed cells (from :class:`vision.maps.index.FeatureIndex`, extracted with
        the same spec, gsd, budget, cell size and erosion); returns how many were new."""
        new = {k: v for k, v in cells.items() if k not in self._cells}
        self._cells.update(new)
        return len(new)

    def _cell(self, ci: int, cj: int) -> GroundFeatures:
        got = self._cells.get((ci, cj))
        if got is not None:
            return got
        if self._detector is None:
            self._detector = self.spec.create(self.features_per_cell)
        n1, e0 = self.geo_map.bounds_ne[1], self.geo_map.bounds_ne[2]
        g, C, b = self.gsd_m, self.cell_px, self.spec.border_px
        north_top = n1 - cj * C * g + b * g
        east_left = e0 + ci * C * g - b * g
        side = (C + 2 * b - 1) * g
        crop = self.geo_map.ground_crop(north_top - side, north_top, east_left, east_left + side, g)
        feats = _empty_ground(self.spec)
        if crop.valid.any():
            mask = np.zeros(crop.valid.shape, np.uint8)
            mask[b:b + C, b:b + C] = 255
            valid = crop.valid.view(np.uint8) * np.uint8(255)
            if self.valid_erode_px > 0:
                k = 2 * self.valid_erode_px + 1
                valid = cv2.erode(valid, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT,
                                  borderValue=0)
            mask &= valid
            if mask.any():
                gray = cv2.cvtColor(crop.image, cv2.COLOR_BGR2GRAY)
                f = detect(self.spec, self._detector, gray, mask)
                if len(f):
                    ne = crop.ne_from_pixel(f.xy_px)
                    feats = GroundFeatures(ne, f.scale, f.descriptors)
        self._cells[(ci, cj)] = feats
        return feats

    def cell_range(self, north_min_m: float, north_max_m: float, east_min_m: float,
                   east_max_m: float) -> tuple[range, range]:
        """Cell index ranges (ci over east, cj over north) overlapping the box, clipped to the map."""
        n0, n1, e0, e1 = self.geo_map.bounds_ne
        C = self.cell_m
        nci = max(int(math.ceil((e1 - e0) / C)), 1)
        ncj = max(int(math.ceil((n1 - n0) / C)), 1)
        ci0 = max(int(math.floor((east_min_m - e0) / C)), 0)
        ci1 = min(int(math.floor((east_max_m - e0) / C)), nci - 1)
        cj0 = max(int(math.floor((n1 - north_max_m) / C)), 0)
        cj1 = min(int(math.floor((n1 - north_min_m) / C)), ncj - 1)
        return range(ci0, ci1 + 1), range(cj0, cj1 + 1)

    def features_in_box(self, north_min_m: float, north_max_m: float, east_min_m: float,
                        east_max_m: float) -> GroundFeatures:
        """All map features with ground position inside the box (computing missing cells),
        ordered by north (stable)."""
        cis, cjs = self.cell_range(north_min_m, north_max_m, east_min_m, east_max_m)
        parts = [self._cell(ci, cj) for cj in cjs for ci in cis]
        parts = [p for p in parts if len(p)]
        if not parts:
            return _empty_ground(self.spec)
        ne = np.concatenate([p.ne_m for p in parts])
        keep = np.flatnonzero((ne[:, 0] >= north_min_m) & (ne[:, 0] <= north_max_m)
                              & (ne[:, 1] >= east_min_m) & (ne[:, 1] <= east_max_m))
        keep = keep[np.argsort(ne[keep, 0], kind="stable")]  # by north: match_gated's order
        return GroundFeatures(ne[keep], np.concatenate([p.scale for p in parts])[keep],
                              np.concatenate([p.descriptors for p in parts])[keep])

    def precompute(self, box: tuple[float, float, float, float] | None = None) -> int:
        """Compute every cell overlapping ``box`` (default: the whole map); returns the cell count."""
        n0, n1, e0, e1 = self.geo_map.bounds_ne if box is None else box
        cis, cjs = self.cell_range(n0, n1, e0, e1)
        for cj in cjs:
            for ci in cis:
                self._cell(ci, cj)
        return len(cis) * len(cjs)


def _empty_ground(spec: DetectorSpec) -> GroundFeatures:
    return GroundFeatures(np.zeros((0, 2)), np.zeros(0), _empty_descriptors(spec))


# --------------------------------------------------------------------------------------------------
# Matching
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class Matches:
    """Putative correspondences: indices into the query (camera) and train (map) sets, distances."""

    query: IntArray
    train: IntArray
    distance: FloatArray

    def __len__(self) -> int:
        return len(self.query)


def _knn2(q: NDArray[np.generic], t: NDArray[np.generic], norm: int) -> tuple[FloatArray, IntArray]:
    dtype = cv2.CV_32S if norm == cv2.NORM_HAMMING else cv2.CV_32F
    d, idx = cv2.batchDistance(q, t, dtype, normType=norm, K=2)
    return np.asarray(d, dtype=float), np.asarray(idx, dtype=np.intp)


def match_ratio(query: NDArray[np.generic], train: NDArray[np.generic], norm: int,
                ratio: float) -> Matches:
    """Nearest neighbours of every query descriptor in ``train`` that pass Lowe's ratio test.

    A query with a single candidate cannot be tested and is dropped.
    """
    if len(query) == 0 or len(train) < 2:
        return Matches(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0))
    d, idx = _knn2(query, train, norm)
    ok = d[:, 0] < ratio * d[:, 1]
    q = np.flatnonzero(ok)
    return Matches(q, idx[ok, 0], d[ok, 0])


def match_gated(query_ne: FloatArray, query_desc: NDArray[np.generic], radius_m: FloatArray,
                train: GroundFeatures, norm: int, ratio: float, bucket_m: float) -> Matches:
    """Ratio-test matches where query ``k`` only sees train features within about ``radius_m[k]``.

    Queries are grouped in ``bucket_m`` square buckets of their predicted ground position; a
    bucket's candidates are the train features inside its queries' bounding box grown by their
    largest radius (a superset of each query's disc by at most the bucket size). Bucket boxes and
    the train range along north are found vectorised; the loop does one ``batchDistance`` each.
    (Measured: ~50-100 us of numpy per bucket on the 2-core VM against ~12 ns per descriptor
    pair; a variant with east-column slices instead of a gather was slower.)
    """
    empty = Matches(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0))
    if len(query_ne) == 0 or len(train) < 2:
        return empty
    if not (math.isfinite(bucket_m) and bucket_m > 0):
        raise InputError(f"match: bucket size {bucket_m} m must be positive")
    key = np.floor(query_ne / bucket_m).astype(np.int64)
    order = np.lexsort((key[:, 1], key[:, 0]))
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, np.any(ks[1:] != ks[:-1], axis=1)])
    ends = np.r_[starts[1:], len(order)]
    qn, qe, qr = query_ne[order, 0], query_ne[order, 1], np.asarray(radius_m, dtype=float)[order]
    r = np.maximum.reduceat(qr, starts)
    n_lo, n_hi = np.minimum.reduceat(qn, starts) - r, np.maximum.reduceat(qn, starts) + r
    e_lo, e_hi = np.minimum.reduceat(qe, starts) - r, np.maximum.reduceat(qe, starts) + r
    tn = train.ne_m[:, 0]
    if np.all(tn[1:] >= tn[:-1]):  # already by north (features_in_box): no sort, no copy
        t_order, te, t_desc = np.arange(len(train)), train.ne_m[:, 1], train.descriptors
    else:
        t_order = np.argsort(tn, kind="stable")
        tn, te = tn[t_order], train.ne_m[t_order, 1]
        t_desc = train.descriptors[t_order]
    i_lo, i_hi = np.searchsorted(tn, n_lo, "left"), np.searchsorted(tn, n_hi, "right")
    q_desc = query_desc[order]
    if norm == cv2.NORM_HAMMING and q_desc.dtype == np.uint8 and q_desc.shape[1] % 8 == 0:
        d1, d2, best = bucket_knn2_hamming(q_desc, t_desc, te, starts, ends, i_lo, i_hi, e_lo,
                                           e_hi)
        ok = (best >= 0) & (d1 < ratio * d2)
        qi = np.flatnonzero(ok)
        return Matches(order[qi], t_order[best[qi]], d1[qi].astype(float))
    dtype = cv2.CV_32S if norm == cv2.NORM_HAMMING else cv2.CV_32F
    q_parts, t_parts, d_parts = [], [], []
    for b in range(len(starts)):
        lo, hi = int(i_lo[b]), int(i_hi[b])
        if hi - lo < 2:
            continue
        e = te[lo:hi]
        sel = np.flatnonzero((e >= e_lo[b]) & (e <= e_hi[b]))
        if len(sel) < 2:
            continue
        sel += lo
        s0, s1 = int(starts[b]), int(ends[b])
        d, idx = cv2.batchDistance(q_desc[s0:s1], t_desc[sel], dtype, normType=norm, K=2)
        q_parts.append(np.arange(s0, s1))
        t_parts.append(sel[idx[:, 0]])
        d_parts.append(d)
    if not q_parts:
        return empty
    d = np.concatenate(d_parts)  # the ratio test once over all buckets (fewer numpy calls)
    ok = d[:, 0] < ratio * d[:, 1]
    qi = np.concatenate(q_parts)[ok]
    return Matches(order[qi], t_order[np.concatenate(t_parts)[ok]], d[ok, 0].astype(float))


def match_annulus(query_rho_m: FloatArray, query_desc: NDArray[np.generic], train: GroundFeatures,
                  centre_ne: FloatArray, delta_m: float, norm: int, ratio: float,
                  ring_m: float) -> Matches:
    """Ratio-test matches for an unknown rotation about an approximately known centre.

    A query at distance ``query_rho_m[k]`` from its nadir can only match train features whose
    distance from ``centre_ne`` is within ``delta_m`` of it (any rotation, centre uncertain by
    ``delta_m``). Queries are grouped in rings ``ring_m`` wide, one ``batchDistance`` per ring.
    """
    empty = Matches(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0))
    if len(query_rho_m) == 0 or len(train) < 2:
        return empty
    t_rho = np.hypot(train.ne_m[:, 0] - centre_ne[0], train.ne_m[:, 1] - centre_ne[1])
    ring = np.floor(query_rho_m / ring_m).astype(np.int64)
    dtype = cv2.CV_32S if norm == cv2.NORM_HAMMING else cv2.CV_32F
    out_q, out_t, out_d = [], [], []
    for rk in np.unique(ring):
        members = np.flatnonzero(ring == rk)
        lo, hi = rk * ring_m - delta_m, (rk + 1) * ring_m + delta_m
        sel = np.flatnonzero((t_rho >= lo) & (t_rho <= hi))
        if len(sel) < 2:
            continue
        d, idx = cv2.batchDistance(query_desc[members], train.descriptors[sel], dtype,
                                   normType=norm, K=2)
        ok = d[:, 0] < ratio * d[:, 1]
        if ok.any():
            out_q.append(members[ok])
            out_t.append(sel[idx[ok, 0]])
            out_d.append(d[ok, 0])
    if not out_q:
        return empty
    return Matches(np.concatenate(out_q), np.concatenate(out_t),
                   np.concatenate(out_d).astype(float))


# --------------------------------------------------------------------------------------------------
# Rectification of the camera image onto the ground (grey fast path)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class RectifiedView:
    """The camera image resampled onto a ground grid at the prior pose.

    ``gray`` (H, W) uint8; ``mask`` (H, W) uint8 255 where keypoints may be detected (inside the
    valid footprint, eroded); ``gsd_m`` metres per raster pixel; ``ne_from_px`` the 3×3 map raster
    pixel ``[i, j, 1]`` -> ground ``[north, east, 1]`` (a rotation by the view's ``up_azimuth_rad``
    plus translation: the raster's "up" points along that azimuth, 0 = north);
    ``image_from_raster`` the 3×3 homography raster pixel -> **undistorted** camera pixel.
    """

    gray: NDArray[np.uint8]
    mask: NDArray[np.uint8]
    gsd_m: float
    up_azimuth_rad: float
    ne_from_px: FloatArray
    image_from_raster: FloatArray

    def image_pixels(self, ij: FloatArray) -> FloatArray:
        """Undistorted camera pixels ``(N, 2)`` of raster pixels ``ij`` (N, 2)."""
        p = np.concatenate([ij, np.ones((len(ij), 1))], axis=1) @ self.image_from_raster.T
        return p[:, :2] / p[:, 2:3]

    def ne_from_pixel(self, ij: FloatArray) -> FloatArray:
        """Ground ``(north, east)`` metres ``(N, 2)`` of raster pixels ``ij`` (N, 2)."""
        p = np.asarray(ij, dtype=float)
        M = self.ne_from_px
        return np.stack([M[0, 0] * p[:, 0] + M[0, 1] * p[:, 1] + M[0, 2],
                         M[1, 0] * p[:, 0] + M[1, 1] * p[:, 1] + M[1, 2]], axis=1)


def rectify_gray(gray: NDArray[np.uint8], image_from_ground: FloatArray,
                 footprint_ne: FloatArray, gsd_m: float, erode_px: int,
                 up_azimuth_rad: float = 0.0) -> RectifiedView:
    """Warp a grey **undistorted-geometry** camera image onto a ground grid around the footprint.

    ``image_from_ground`` maps ``[north, east, 1]`` to undistorted pixels
    (:func:`vision.footprint.image_from_ground_homography`), ``footprint_ne`` (N, 2) the valid
    ground outline (:func:`vision.footprint.footprint_polygon`, horizon cut included). The grid's
    "up" points along ``up_azimuth_rad`` (0: north-up; the camera's look azimuth makes the
    footprint fill its bounding box best) and it covers the footprint's box in that frame. Pixels
    outside the image replicate its border (no artificial black edge for the detector); the mask
    is the footprint polygon eroded by ``erode_px``. For a camera with lens distortion pass a
    grey image that was undistorted first.
    """
    c, s = math.cos(up_azimuth_rad), math.sin(up_azimuth_rad)
    right, down = np.array([-s, c]), np.array([-c, -s])
    a, b = footprint_ne @ right, footprint_ne @ down
    origin = a.min() * right + b.min() * down
    width = int(math.ceil((a.max() - a.min()) / gsd_m)) + 1
    height = int(math.ceil((b.max() - b.min()) / gsd_m)) + 1
    ne_from_px = np.array([[gsd_m * right[0], gsd_m * down[0], origin[0]],
                           [gsd_m * right[1], gsd_m * down[1], origin[1]], [0.0, 0.0, 1.0]])
    image_from_raster = image_from_ground @ ne_from_px
    out = cv2.warpPerspective(gray, image_from_raster, (width, height),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    mask = np.zeros((height, width), np.uint8)
    poly = np.stack([(a - a.min()) / gsd_m, (b - b.min()) / gsd_m], axis=1)
    cv2.fillPoly(mask, [np.rint(poly * 16).astype(np.int32).reshape(-1, 1, 2)], 255,
                 cv2.LINE_8, 4)
    if erode_px > 0:
        k = 2 * erode_px + 1
        mask = cv2.erode(mask, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT,
                         borderValue=0)
    ne_from_px.setflags(write=False)
    return RectifiedView(out, mask, gsd_m, float(up_azimuth_rad), ne_from_px, image_from_raster)


def look_azimuth(camera_R_nav_axis: FloatArray, yaw_rad: float) -> float:
    """Azimuth (rad from north) of an optical axis given in NED; ``yaw_rad`` when looking down."""
    axis = np.asarray(camera_R_nav_axis, dtype=float)
    if math.hypot(axis[0], axis[1]) < 0.05:
        return float(yaw_rad)
    return math.atan2(axis[1], axis[0])


def box_area_m2(poly_ne: FloatArray, up_azimuth_rad: float) -> float:
    """Area (m²) of the polygon's bounding box in the raster frame whose "up" is the azimuth."""
    c, s = math.cos(up_azimuth_rad), math.sin(up_azimuth_rad)
    a, b = poly_ne @ np.array([-s, c]), poly_ne @ np.array([c, s])
    return float((a.max() - a.min()) * (b.max() - b.min()))


def frame_sharpness(gray: NDArray[np.uint8]) -> float:
    """Blur measure: variance of the Laplacian over the grey variance, at half resolution.

    Contrast-free; measured about 0.2-0.8 on simulated frames, 0.05 after a 2 px Gaussian blur,
    0.005 after 8 px. Used only to tell "blurred" from "too few inliers" when a frame fails.
    """
    small = cv2.resize(gray, (max(gray.shape[1] // 2, 8), max(gray.shape[0] // 2, 8)),
                       interpolation=cv2.INTER_AREA).astype(np.float32)
    lap = cv2.Laplacian(small, cv2.CV_32F)
    _, s_img = cv2.meanStdDev(small)
    _, s_lap = cv2.meanStdDev(lap)
    return float(s_lap[0, 0] ** 2 / max(float(s_img[0, 0]) ** 2, 1e-6))
