"""Relocalisation of the robust matcher: a lost prior's whole search box, window by window.

See :mod:`vision.localize.robust` ("Relocalisation"): the ``search_sigma`` box of the prior clipped
to the map (the whole map when lost) at a ``sqrt(2)`` coarser grid level, tiled by at most
``max_reloc_windows`` window centres; each window matches the ``reloc_features`` strongest camera
features against the map features in an annulus at their range from the window centre (any
rotation), verified by a similarity; the best three windows seed ordinary registrations with a
tight prior. With a map feature index (:mod:`vision.maps.index`) the windows' map features are
loaded, not extracted, on the first lost frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.localizer import LocalizerPrior
from fusion.rotations import wrap_pi
from fusion.types import NoFixReason, VisionFix
from vision.localize.features import GroundFeatures, Matches, match_annulus
from vision.localize.matching import EMPTY_MATCHES as _EMPTY
from vision.localize.matching import SearchMargins
from vision.localize.robust import FloatArray, RobustLocalizer, _Reject
from vision.localize.solve import ransac_similarity

IntArray = NDArray[np.intp]


def relocalise(loc: RobustLocalizer, gray: NDArray[np.uint8], prior: LocalizerPrior,
               t_s: float) -> VisionFix:
    """The wide search of ``prior.relocalise`` (the robust module docstring, "Relocalisation")."""
    cfg, h = loc.config, prior.height_agl_m
    v = loc._view(gray, prior, 1)
    g, ne = v.grid.gsd_m, np.array([prior.north_m, prior.east_m])
    top = np.argsort(-v.feats.response)[: loc.reloc_features]
    rel, rho, desc = v.ne[top] - ne, v.rho[top], v.feats.descriptors[top]
    r_fp = float(np.hypot(*(v.poly - ne).T).max())
    half = cfg.search_sigma * math.sqrt(float(np.linalg.eigvalsh(prior.covariance_ne).max()))
    b = loc.geo_map.bounds_ne
    box = (max(b[0], ne[0] - half), min(b[1], ne[0] + half), max(b[2], ne[1] - half),
           min(b[3], ne[1] + half))
    if box[0] >= box[1] or box[2] >= box[3]:
        raise _Reject(NoFixReason.OFF_MAP, "the relocalisation region misses the map")
    step = max(30.0, math.sqrt((box[1] - box[0]) * (box[3] - box[2]) / loc.max_reloc_windows))
    centres = np.array([(n, e) for n in np.arange(box[0] + step / 2, box[1] + step / 2, step)
                        for e in np.arange(box[2] + step / 2, box[3] + step / 2, step)])
    centres = centres[np.argsort(np.hypot(*(centres - ne).T))][: loc.max_reloc_windows]
    m = SearchMargins.of(prior, cfg.search_sigma)
    delta = step * math.sqrt(0.5) + 0.05 * r_fp + m.att_rad * (h * h + r_fp**2) / h + 5.0
    tau = cfg.ransac_threshold_px * 2.0 * g + 0.5 * m.att_1sigma_rad * (h * h + rho**2) / h
    need = max(6, cfg.min_inliers // 2)  # a window only proposes; the registration verifies
    found: list[tuple[int, float, float, float]] = []
    reach = r_fp + delta
    top_k = None
    if cfg.reloc_candidates > 0:  # one global k-NN, then each window keeps its annulus
        map_all = v.grid.features_in_box(box[0] - reach, box[1] + reach, box[2] - reach,
                                         box[3] + reach)
        top_k = _TopK.of(desc, map_all, cfg.reloc_candidates, loc.spec.norm)
    for c in centres:
        if top_k is not None:
            map_f, mt = top_k.map_f, top_k.annulus_matches(rho, c, delta, cfg.ratio_test, 20.0)
        else:
            map_f = v.grid.features_in_box(c[0] - reach, c[0] + reach, c[1] - reach, c[1] + reach)
            mt = _EMPTY if len(map_f) < need else match_annulus(
                rho, desc, map_f, c, delta, loc.spec.norm, cfg.ratio_test, 20.0)
        if len(mt) < need:
            continue
        rng = np.random.default_rng(np.random.SeedSequence([loc.seed, len(mt), 7]))
        sim = ransac_similarity(rel[mt.query] + c, map_f.ne_m[mt.train], tau[mt.query], rng,
                                (m.scale_lo, m.scale_hi), min_separation_m=5 * g)
        if sim is not None and np.count_nonzero(sim.inliers) >= need:
            nadir = sim.apply(c[None, :])[0]
            found.append((int(np.count_nonzero(sim.inliers)), float(nadir[0]),
                          float(nadir[1]), sim.angle_rad))
    if not found:
        raise _Reject(NoFixReason.TOO_FEW_INLIERS, f"relocalisation found no window with "
                      f"{need} inliers ({len(centres)} windows)")
    last = _Reject(NoFixReason.TOO_FEW_INLIERS, "relocalisation failed")
    for _, fn, fe, angle in sorted(found, reverse=True)[:3]:
        seed_prior = LocalizerPrior(
            prior.t_s, fn, fe, np.eye(2) * (4.0 * g + 5.0) ** 2, prior.roll_rad,
            prior.pitch_rad, wrap_pi(prior.yaw_rad + angle), h, prior.sigma_roll_rad,
            prior.sigma_pitch_rad, math.radians(3.0), prior.sigma_height_m)
        try:
            return loc._register(gray, seed_prior, t_s, wide=True)
        except _Reject as rej:
            last = rej
    raise last




@dataclass(frozen=True, slots=True, eq=False)
class _TopK:
    """Each camera feature's ``k`` nearest map descriptors over the whole search box (one
    ``batchDistance``), so a window only filters them by its annulus instead of re-matching.

    The window's ratio test runs over the candidates inside its annulus; when only one of the
    ``k`` is inside, the ``k``-th distance bounds the true second best from below, so a match
    that passes is one the exact per-window test would pass too (a few it would pass are missed).
    Measured on the Turku tiles (64 windows, 400 features, shared VM): ~1.1 s -> ~0.2 s per
    relocalisation.
    """

    map_f: GroundFeatures
    dist: FloatArray  # (Q, k) ascending
    idx: IntArray  # (Q, k) into map_f
    exhaustive: bool  # k covers every map feature: a lone candidate cannot be ratio-tested

    @classmethod
    def of(cls, desc: NDArray[np.generic], map_f: GroundFeatures, k: int, norm: int) -> _TopK:
        kk = min(int(k), len(map_f))
        if kk < 2 or len(desc) == 0:
            z = np.zeros((len(desc), 0))
            return cls(map_f, z, z.astype(np.intp), True)
        dtype = cv2.CV_32S if norm == cv2.NORM_HAMMING else cv2.CV_32F
        d, i = cv2.batchDistance(desc, map_f.descriptors, dtype, normType=norm, K=kk)
        return cls(map_f, np.asarray(d, dtype=float), np.asarray(i, dtype=np.intp),
                   kk == len(map_f))

    def annulus_matches(self, rho: FloatArray, centre: FloatArray, delta_m: float, ratio: float,
                        ring_m: float) -> Matches:
        """:func:`~vision.localize.features.match_annulus` semantics on the k candidates."""
        if self.idx.shape[1] < 2:
            return _EMPTY
        ne = self.map_f.ne_m[self.idx]  # (Q, k, 2)
        t_rho = np.hypot(ne[..., 0] - centre[0], ne[..., 1] - centre[1])
        lo = np.floor(rho / ring_m)[:, None] * ring_m - delta_m
        inside = (t_rho >= lo) & (t_rho <= lo + ring_m + 2.0 * delta_m)
        rows = np.arange(len(rho))
        first = np.argmax(inside, axis=1)
        has1 = inside[rows, first]
        inside[rows, first] = False
        second = np.argmax(inside, axis=1)
        has2 = inside[rows, second]
        d1 = self.dist[rows, first]
        d2 = np.where(has2, self.dist[rows, second], self.dist[:, -1])
        ok = has1 & (has2 | (not self.exhaustive)) & (d1 < ratio * d2)
        q = np.flatnonzero(ok)
        return Matches(q, self.idx[q, first[q]], d1[q])
