"""The paper's edge features: Canny with MATLAB threshold semantics, and 8-connected edge chains.

Pixels follow :mod:`vision.camera`: ``(u, v)`` = (column, row) with the origin at the **centre** of
the top-left pixel, so pixel ``(i, j)`` has centre ``u = i, v = j``. Lengths are in pixels.

Canny, MATLAB semantics (paper §IV.A, ``edge(I, 'canny', [T1 T2], sigma)``)
---------------------------------------------------------------------------
MATLAB smooths the image with a Gaussian of standard deviation ``sigma``, takes the gradient
(derivative-of-Gaussian filters, ``'replicate'`` borders), **divides the gradient magnitude by its
maximum over the image** and then runs non-maximum suppression and hysteresis with ``T1`` (low)
and ``T2`` (high) applied to that normalised magnitude. The thresholds are therefore *fractions of
the image's largest L2 gradient magnitude*, not absolute grey-level steps: scaling an image's
contrast does not change its edges, and a faint edge is lost when a strong one is present.

:func:`canny_matlab` maps this onto OpenCV exactly as follows:

1. ``g = GaussianBlur(gray_float32, ksize = 2 * ceil(4 * sigma) + 1, sigma, BORDER_REPLICATE)``.
2. ``dx, dy = Sobel(g, CV_32F, 1, 0 / 0, 1, ksize=3, BORDER_REPLICATE)`` (the 3x3 Sobel's
   cross-smoothing, sigma ~ 0.7 px, is small beside the "aggressive" Gaussian; the overall gain of
   the derivative is irrelevant because the thresholds are relative).
3. ``M = max(sqrt(dx**2 + dy**2))`` over the pixels that count (all pixels, or the pixels allowed by
   ``valid``, see below). If ``M <= 1e-4 x`` the image's grey-level range (a constant image,
   whose smoothed gradient is only float rounding noise) the image has no edge at all.
4. The gradients are scaled to int16 by ``s = 32000 / M`` and rounded: ``dx16 = round(s * dx)``,
   ``dy16 = round(s * dy)``. Every component is then within +-32000 (|dx| <= M), the largest L2
   magnitude is 32000 (< 32767, OpenCV's clip of L2 thresholds) and the squared magnitudes fit in
   int32, which OpenCV uses internally. Rounding changes a magnitude by at most 0.71 / 32000 of M.
5. ``cv2.Canny(dx16, dy16, T1 * 32000, T2 * 32000, L2gradient=True)`` (the dx/dy overload):
   OpenCV's thresholds are in the units of its gradient input, so ``T * 32000`` on the scaled
   gradient is ``T * M`` on the original: MATLAB's ``magGrad / max(magGrad) > T``.

OpenCV's hysteresis links weak pixels to strong ones with 8-connectivity, as MATLAB's
``bwselect(..., 8)`` does. Non-maximum suppression differs in detail (OpenCV quantises the gradient
direction into 4 sectors, MATLAB interpolates), which moves an edge by at most one pixel.

Masked images (a rendered reference view has black invalid pixels; a camera image may show sky):
with ``valid``, gradients are zeroed wherever the Gaussian's support (radius ``ceil(3 sigma) + 1``)
touches an invalid pixel, ``M`` is taken over the remaining pixels only, and edge pixels within one
more pixel of that zone are dropped, so the border of the valid area never becomes an edge and never
sets the threshold scale.

Edge features (paper §IV.B)
---------------------------
An edge *feature* is one 8-connected component of the edge map (a chain) with

* ``length_px``: its pixel count (MATLAB ``regionprops`` ``Area`` of the chain). For a one-pixel
  wide chain this is its length in pixel steps: exact for horizontal/vertical runs, and it counts
  a diagonal run of ``n`` pixels as ``n`` (true length ``n * sqrt(2)``). Both images are measured
  the same way, which is what matching needs.
* ``centroid_uv``: the mean ``(u, v)`` of its pixels (which need not lie on a curved chain).
* ``euler_number``: the Euler number of the chain as a binary object (8-connected foreground,
  4-connected background, MATLAB ``regionprops`` ``EulerNumber``): ``1 - (number of regions the
  edge encloses)``. An open chain encloses nothing and has Euler number **1**; a single closed loop
  (e.g. the outline of a rectangle) encloses one region and has **0**; a figure-eight has **-1**.
  This is "the Euler number of the area encircled by an edge" with the open-edge case defined.
  Computed for all chains at once by Gray's bit-quad counting, ``E = (n(Q1) - n(Q3) - 2 n(QD)) / 4``
  over 2x2 windows (two different 8-connected chains never share a 2x2 window).
* ``touches_boundary``: True when the chain has a pixel on the two outermost image rows/columns or
  within one pixel of the masked zone: its centroid then depends on where the view was cut, not only on
  the ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.errors import InputError

BoolArray = NDArray[np.bool_]
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

GRADIENT_SCALE = 32000.0
"""Largest L2 gradient magnitude after scaling to int16 (see step 4 of the module docstring)."""

_BORDER_PX = 2  # chains with a pixel this close to the image edge touch the boundary
_FLAT_GRADIENT = 1e-4  # max gradient / grey-level range below which an image is flat (no edges)


def to_gray_f32(image: NDArray[np.generic]) -> NDArray[np.float32]:
    """H×W float32 grey of an H×W or H×W×3 (BGR) image; one-line :class:`InputError` otherwise."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        if img.dtype != np.uint8:
            img = img.astype(np.float32)
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif img.ndim != 2:
        raise InputError(f"edges: image shape {img.shape} is not H×W or H×W×3")
    if img.shape[0] < 3 or img.shape[1] < 3:
        raise InputError(f"edges: image of {img.shape[1]}x{img.shape[0]} px is too small")
    out = img.astype(np.float32, copy=False)
    if not np.all(np.isfinite(out)):
        raise InputError("edges: image contains NaN or inf")
    return out


def gaussian_ksize(sigma: float) -> int:
    """Odd Gaussian kernel size ``2 * ceil(4 sigma) + 1`` (about MATLAB's ``8 * ceil(sigma)``)."""
    return 2 * int(math.ceil(4.0 * sigma)) + 1


def mask_margin_px(sigma: float) -> int:
    """Radius (px) around invalid pixels where gradients are ignored: ``ceil(3 sigma) + 1``."""
    return int(math.ceil(3.0 * sigma)) + 1


def detectable_mask(valid: BoolArray, sigma: float) -> BoolArray:
    """Pixels where a masked :func:`canny_matlab` can report edges: ``valid`` eroded by
    ``mask_margin_px(sigma) + 1`` (square structuring element)."""
    v = np.ascontiguousarray(np.asarray(valid, dtype=bool))
    return _erode(v, mask_margin_px(sigma) + 1)


def _erode(mask: BoolArray, radius: int) -> BoolArray:
    if radius <= 0:
        return mask
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * radius + 1, 2 * radius + 1))
    return cv2.erode(mask.view(np.uint8), k, borderType=cv2.BORDER_REPLICATE).view(bool)


def canny_matlab(
    gray: NDArray[np.generic],
    sigma: float,
    t_low: float = 0.05,
    t_high: float = 0.1,
    valid: BoolArray | None = None,
) -> BoolArray:
    """Edge map (H×W bool) of MATLAB's ``edge(I, 'canny', [t_low t_high], sigma)``.

    ``gray`` is H×W (or H×W×3 BGR, converted to grey) of any real dtype; ``sigma`` the Gaussian's
    standard deviation in pixels; ``t_low < t_high`` in (0, 1] are fractions of the largest L2
    gradient magnitude of the smoothed image. ``valid`` (H×W bool, optional) marks the pixels that
    hold real image content; see the module docstring for exactly how it and the OpenCV mapping
    work. A flat image (or no valid pixel) has no edges.
    """
    if not (math.isfinite(sigma) and sigma > 0.0):
        raise InputError(f"canny: sigma {sigma} px must be positive")
    if not (0.0 <= t_low < t_high <= 1.0):
        raise InputError(f"canny: thresholds ({t_low}, {t_high}) must satisfy 0 <= low < high <= 1")
    g = to_gray_f32(gray)
    keep: BoolArray | None = None
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.shape != g.shape:
            raise InputError(f"canny: valid mask shape {v.shape} differs from the image {g.shape}")
        keep = _erode(np.ascontiguousarray(v), mask_margin_px(sigma))  # gradients counted here
        if not keep.any():
            return np.zeros(g.shape, bool)
        # Fill invalid pixels with the mean valid grey so the blur does not smear black into the
        # kept zone more than the margin allows for.
        g = np.where(v, g, np.float32(g[v].mean()) if v.any() else np.float32(0.0))
    k = gaussian_ksize(sigma)
    smooth = cv2.GaussianBlur(g, (k, k), sigma, borderType=cv2.BORDER_REPLICATE)
    dx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    dy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    if keep is not None:
        dx[~keep] = 0.0
        dy[~keep] = 0.0
    mag = cv2.magnitude(dx, dy)
    m_max = float(mag.max())
    grey_range = float(np.ptp(g))
    if grey_range == 0.0 or m_max <= _FLAT_GRADIENT * grey_range:  # flat: only rounding noise
        return np.zeros(g.shape, bool)
    s = GRADIENT_SCALE / m_max
    dx16 = np.clip(np.rint(dx * s), -32767, 32767).astype(np.int16)
    dy16 = np.clip(np.rint(dy * s), -32767, 32767).astype(np.int16)
    edges = cv2.Canny(dx16, dy16, t_low * GRADIENT_SCALE, t_high * GRADIENT_SCALE,
                      L2gradient=True) > 0
    if keep is not None:
        edges &= _erode(keep, 1)
    return edges


@dataclass(frozen=True, slots=True, eq=False)
class EdgeFeatureSet:
    """The edge features of one image as parallel read-only arrays (N features).

    ``length_px`` (N,) int pixel counts; ``centroid_uv`` (N, 2) float pixel coordinates (u, v);
    ``euler_number`` (N,) int; ``bbox`` (N, 4) int ``(u0, v0, width, height)`` in pixels;
    ``touches_boundary`` (N,) bool. See the module docstring for the definitions. ``labels`` is
    the H×W int32 label image (0 = no feature, ``k + 1`` = feature ``k``).
    """

    length_px: IntArray
    centroid_uv: FloatArray
    euler_number: IntArray
    bbox: IntArray
    touches_boundary: BoolArray
    labels: NDArray[np.int32]

    def __len__(self) -> int:
        return int(self.length_px.shape[0])


def euler_numbers_8(labels: NDArray[np.integer], n_labels: int) -> IntArray:
    """Euler number (8-connectivity) of each label ``1..n_labels`` of a label image, by bit quads.

    Labels must be 8-connected components (no two labels in one 2x2 window). Returns an
    ``(n_labels,)`` int array; entry ``k`` is the Euler number of label ``k + 1``.
    """
    L = np.pad(np.asarray(labels, dtype=np.int32), 1)
    F = (L > 0).view(np.uint8)
    a, b, c, d = F[:-1, :-1], F[:-1, 1:], F[1:, :-1], F[1:, 1:]
    count = a + b + c + d  # uint8, 0..4
    odd = (count & 1).view(bool)  # Q1 or Q3
    diag = (count == 2) & (a == d)  # two pixels on a diagonal
    sel = np.flatnonzero(odd | diag)
    lab = np.maximum(np.maximum(L[:-1, :-1], L[:-1, 1:]), np.maximum(L[1:, :-1], L[1:, 1:]))
    cnt = count.ravel()[sel]
    # Gray 1971, 8-connectivity: 4E = n(Q1) - n(Q3) - 2 n(QD)
    weight = np.where(cnt == 1, 1.0, np.where(cnt == 3, -1.0, -2.0))
    four_e = np.bincount(lab.ravel()[sel], weights=weight, minlength=n_labels + 1)
    return np.rint(four_e[1:] / 4.0).astype(np.int64)


def edge_features(
    edges: BoolArray, min_length_px: int = 1, valid: BoolArray | None = None
) -> EdgeFeatureSet:
    """The 8-connected chains of an edge map with at least ``min_length_px`` pixels.

    ``valid`` (optional, H×W bool) marks where edges could be detected (for a masked
    :func:`canny_matlab` call, the valid mask eroded by :func:`mask_margin_px` + 1); chains with a
    pixel within one pixel of its complement are flagged ``touches_boundary``, as are chains on the
    two outermost image rows/columns.
    """
    e = np.ascontiguousarray(np.asarray(edges, dtype=bool))
    if e.ndim != 2:
        raise InputError(f"edge features: edge map shape {e.shape} is not H×W")
    if min_length_px < 1:
        raise InputError(f"edge features: min_length_px {min_length_px} must be at least 1")
    n, lab_cv, stats, cents = cv2.connectedComponentsWithStats(e.view(np.uint8), connectivity=8,
                                                               ltype=cv2.CV_32S)
    labels = np.asarray(lab_cv, dtype=np.int32)
    n_lab = n - 1
    area = stats[1:, cv2.CC_STAT_AREA].astype(np.int64)
    bbox = stats[1:, :4].astype(np.int64)
    euler = euler_numbers_8(labels, n_lab) if n_lab else np.zeros(0, np.int64)
    H, W = e.shape
    border = np.ones((H, W), bool)
    border[_BORDER_PX:H - _BORDER_PX, _BORDER_PX:W - _BORDER_PX] = False
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.shape != e.shape:
            raise InputError(f"edge features: valid mask shape {v.shape} differs from {e.shape}")
        border |= ~_erode(np.ascontiguousarray(v), 1)
    touch = np.bincount(labels[border & e].ravel(), minlength=n)[1:] > 0
    keep = area >= min_length_px
    index = np.flatnonzero(keep)
    remap = np.zeros(n, np.int32)
    remap[index + 1] = np.arange(1, index.size + 1, dtype=np.int32)
    out_labels = remap[labels]
    arrays = (area[keep], np.asarray(cents[1:][keep], dtype=float), euler[keep], bbox[keep],
              touch[keep], out_labels)
    for arr in arrays:
        arr.setflags(write=False)
    return EdgeFeatureSet(*arrays)
