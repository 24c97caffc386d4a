"""The robust real-time localiser (``--matcher robust``): rectify, match, verify, solve, covariance.

Frames and units of ``docs/conventions.md`` (map NED metres, body FRD, OpenCV camera, radians).
One frame:

1. **Read** — grey, the camera's size, not black, not uniform; else ``NoFix`` (never raises for
   a bad image).
2. **Prior footprint** (prior position, attitude, height; horizon cut) must exist
   (``ABOVE_HORIZON``) and be at least ``min_valid_overlap`` on valid imagery (``OFF_MAP`` /
   ``MAP_GAP`` by the majority of the rest).
3. **Rectify** the camera image (undistorted first through cached OpenCV maps) onto a ground grid
   at the prior pose, "up" along the camera's look azimuth (the footprint fills ~60 % of its box
   instead of ~45 % north-up), at the resolution ``g`` of a map feature-grid level
   ``g0 sqrt(2)^k`` (``g0`` = map gsd): the first level at or above both the median camera-pixel
   footprint and ``sqrt(box area / max_raster_px)``. A pose error in north/east/yaw (height) only
   moves/rotates (scales) this view, so a **similarity** relates it to the map.
4. **Detect** ORB (default, one pyramid level — see :class:`~vision.localize.features.DetectorSpec`
   for the measured level-1 coordinate bias) or SIFT; the map's features at the same ``g`` come
   from a lazily filled, cached :class:`~vision.localize.features.MapFeatureGrid`.
5. **Match** (ratio test) in two stages: the ``coarse_features`` strongest camera features, each
   only against map features within its search radius (``search_sigma`` × prior position sigma,
   root-sum-square with the displacement a yaw, roll/pitch and height error causes at its range),
   a seeded 2-point similarity MSAC; then *every* feature guided to where the similarity puts it
   (radius ``2 tau + 2 g``). The prior only chooses where to look.
6. **Solve** north, east, yaw — and by default roll, pitch and height with the prior's attitude
   and height as Gaussian priors (``refine_attitude``) — by Gauss–Newton on the **pixel**
   residuals of all inliers (:mod:`vision.localize.solve`) from the similarity's start; re-select
   inliers among all matches by their pixel residual and re-solve. The prior position never enters
   the cost, so the fix is not pulled towards it (tested).
7. **Covariance** from the solve's information with the pixel noise model of
   :func:`~vision.localize.solve.pixel_covariances` (scaled by the a-posteriori variance factor
   when above 1). With ``refine_attitude=False`` it is inflated by ``J_a diag(sigma_roll,
   sigma_pitch, sigma_height)^2 J_a^T`` (the prior's ``sigma_*`` fields); with the attitude solved
   the marginal of the 6-unknown solve already contains that term, reduced by what the image
   knows about the attitude.
8. **Reject** with a reason: too few matches/inliers, degenerate inlier spread, a solution outside
   the search region (``INCONSISTENT``); a failing blurred frame is ``FEATURELESS``.
9. **Retry ladder** (session 5) for a frame whose first attempt finds too few inliers: the same
   view level again, contrast-equalised (``equalize``: CLAHE on the rectified camera view, never
   on the map — ORB's binary tests are invariant to a locally monotonic grey-level change, its
   fixed FAST threshold is not) and matched with the looser ``retry_ratio_test`` (0.9); then
   (``coarser_retry``) the same on a view one grid level coarser. Looser matching makes more
   coincidental registrations, so a retry must also be **unique**: the MSAC's best hypothesis
   is refused when a hypothesis that puts the footprint more than
   :data:`~vision.localize.matching.UNIQUENESS_SEPARATION_M` away has more than
   ``retry_max_ambiguity`` (0.6) of its support; and a retry's fix must lie within
   ``retry_prior_gate_sigma`` (3) sigmas of the prior (2-DoF Mahalanobis distance with the
   prior's and the fix's covariance — the matcher's own, before
   :mod:`~vision.localize.consistency` widens it, so the gate is if anything stricter; a
   refusal, never a pull towards the prior; first attempts are not gated). A retry's
   covariance is multiplied by ``retry_covariance_scale`` (2: retries were twice as
   overconfident as first attempts on the tuning seeds). ``Registration.attempt`` and
   ``FixQuality.attempt`` say which attempt found a fix. The first attempt is unchanged, so
   frames that register at once cost nothing more (``equalize = "clahe"`` equalises every
   first attempt too: more accurate, ~1.6 ms a frame more). Measured on the tuning seeds in
   ``docs/results.md``.

Relocalisation (``prior.relocalise``, :mod:`vision.localize.reloc`): the ``search_sigma`` box
of the prior clipped to the map (the whole map when lost) at a ``sqrt(2)`` coarser level, tiled by
at most ``max_reloc_windows`` window centres; each window matches the ``reloc_features``
strongest camera features against the map features in an annulus at their range from the window
centre (any rotation; by default among each feature's ``reloc_candidates`` nearest descriptors
over the whole box), verified by a similarity; the best three windows seed ordinary
registrations with a tight prior. A map feature index (``fbnav map index``,
:mod:`vision.maps.index`) pre-fills the grids so the first lost frame extracts nothing.

Every setting is a :class:`fusion.config.VisionConfig` field. :meth:`RobustLocalizer.
correspondences` returns the inlier pixel <-> ground pairs of a registration (calibration).

Measured (shared 2-core VM, ``cv2.setNumThreads(1)``, 640×480, simcam ``perturbed``, unseen
seeds, 120 frames on the procedural map, session 1): fix rate 100 %, mean error 0.42 m, 50/95/99 %
ellipse coverage 0.55/0.97/0.99 (0.43/0.93/0.98 with 1.5× the claimed attitude/height errors);
with ``refine_attitude=False`` 4.5 m and 0.45/0.96/1.00 (0.31/0.69/0.85 at 1.5×). On the real
Turku tiles (2 × 40 frames) fix rate 92-98 %, mean 0.6-0.8 m, 95 % coverage 0.87-0.95. ``hard``:
mean 1.1 m, 95 % coverage 0.86 (overconfident: correlated scene errors are not modelled). Speed
(``fbnav bench vision``, thread CPU per warm frame, session 2, loaded VM): 31 ms with the session-1
settings (1500 Harris-ranked ORB features) -> 25 ms with 1000 FAST-ranked features (map density
held by ``map_features_per_cell``), mean error 0.45 -> 0.38 m; on ``alfa_turku_perturbed``
open-loop fix rate 0.93 -> 0.94, mean error 0.58 -> 0.46 m. Per stage (``Registration.timing_ms``,
loaded VM, median ms): footprint + coverage ~1.3 (was ~2.1 with the bisection footprint: now
:func:`~vision.localize.view.footprint_outline`), rectification ~2.3 (``warpPerspective`` ~1.8 of
it), ORB ~6.7, map query ~0.6, matching ~7.8 (``cv2.batchDistance`` pairs at ~13.5 ns each, see
:mod:`vision.localize.matching`), MSAC ~0.9, solve ~4.6 (numpy call overhead: 1.2 ms a
``solve_pose`` at 60 points, 1.5 at 200). Session 3 moved the two inner loops to numba
(:mod:`vision.localize.kernels`, identical results): the gated Hamming neighbours (~1 ns a pair,
vectorised, against ~14 ns in ``cv2.batchDistance``) and the solve's projection + Jacobian;
on the loaded VM (load ~5) matching 6.6 -> 2.5 ms, solve 4.3 -> 3.4 ms, total CPU median ~19 ms
(ORB detection ~6.8 ms is now the largest stage). The 10 ms target is still not met.
Fewer camera features (700) or a higher FAST
threshold (10, camera only or camera and map) cut ~1-2 ms but lose fix rate on the Turku ALFA
replay (0.94 -> 0.92).

Modules: :mod:`vision.localize.view` (frame, footprint, coverage), :mod:`~vision.localize.features`
(detection, map grid, gated matching, rectification), :mod:`~vision.localize.matching` (search
margins, the matching stages), :mod:`~vision.localize.solve`, :mod:`~vision.localize.reloc`,
:mod:`~vision.localize.registration` (registration records, JSON).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.config import SensorConfig, VisionConfig
from fusion.errors import InputError
from fusion.localizer import LocalizerPrior
from fusion.metrics import chi2_quantile_2dof
from fusion.rotations import nav_R_body_from_euler, wrap_pi
from fusion.types import CameraFrame, FixQuality, NoFix, NoFixReason, VisionFix
from vision.camera import CameraModel
from vision.footprint import footprint_polygon, image_from_ground_homography
from vision.localize.features import (
    DetectorSpec,
    Features,
    GroundFeatures,
    MapFeatureGrid,
    Matches,
    RectifiedView,
    box_area_m2,
    detect,
    frame_sharpness,
    look_azimuth,
    rectify_gray,
)
from vision.localize.matching import (
    UNIQUENESS_SEPARATION_M,
    SearchMargins,
    StageSettings,
    match_and_verify,
)
from vision.localize.registration import Correspondences, Registration
from vision.localize.registration import result_as_dict as result_as_dict  # re-export (fbnav locate)
from vision.localize.solve import (
    PoseSolution,
    Similarity,
    attitude_jacobian,
    distort_pixels,
    inflate,
    normalized_sq,
    pixel_covariances,
    solve_pose,
)
from vision.localize.view import Reject as _Reject
from vision.localize.view import (
    body_R_cam,
    footprint_outline,
    median_footprint_m,
    read_gray,
    valid_overlap,
)
from vision.maps.base import Coverage, GeoMap
from vision.maps.index import (
    ExtractionParams,
    FeatureIndex,
    build_levels,
    may_have_index,
    open_index,
    save_quietly,
)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class _View:
    """A rectified, detected camera view at a prior pose."""

    R: FloatArray
    poly: FloatArray
    view: RectifiedView
    grid: MapFeatureGrid
    feats: Features
    ne: FloatArray  # keypoints on the ground at the prior pose (N, 2)
    rho: FloatArray  # their horizontal range from the prior nadir (N,)


@dataclass(frozen=True, slots=True)
class _Attempt:
    """One registration attempt: the view ``coarsen`` grid levels coarser than the prior's,
    equalised or not, matched with Lowe ratio ``ratio``."""

    coarsen: int
    ratio: float
    equalize: bool
    first: bool = False
    equalize_differs: bool = False  # from the first attempt (named in the reasons)

    @property
    def name(self) -> str:
        if self.first:
            return "first"
        what = [f"ratio {self.ratio:g}"] + (["equalised"] if self.equalize_differs else []) + \
            (["coarser view"] if self.coarsen else [])
        return f"retry ({', '.join(what)})"


class RobustLocalizer:
    """ORB/SIFT registration of a frame against the map with an honest 3×3 covariance.

    Every setting is a :class:`fusion.config.VisionConfig` field (settable from TOML, shown by
    ``fbnav config show``): ``max_raster_px``, ``min_valid_overlap``, ``min_keypoints`` (0:
    ``max(3 min_inliers, 40)``), ``map_features_per_cell``, ``orb_levels``, ``fast_threshold``,
    ``orb_score``, ``refine_attitude``, ``scale_by_residuals``, ``coarse_features``,
    ``min_sharpness``, ``max_reloc_windows``, ``reloc_features``, ``reloc_candidates``,
    ``feature_index``, ``feature_cache_dir``. Keyword
    ``overrides`` replace single config fields (``RobustLocalizer(m, cam, refine_attitude=False)``).
    ``seed`` seeds the MSAC generator (re-seeded per frame from its time: reproducible).
    ``index`` (a :class:`vision.maps.index.FeatureIndex`) pre-fills the map feature grids from a
    cached index; without it the config's ``feature_index`` mode decides whether one is looked up
    in ``feature_cache_dir``. ``sensors`` is kept for the navigator's interface: the covariance
    uses the prior's ``sigma_*`` fields, which the navigator fills from it.
    """

    name = "robust"

    def __init__(self, geo_map: GeoMap, camera: CameraModel, config: VisionConfig | None = None,
                 sensors: SensorConfig | None = None, *, seed: int = 0,
                 index: FeatureIndex | None = None, **overrides: Any) -> None:
        if not isinstance(geo_map, GeoMap) or not isinstance(camera, CameraModel):
            raise InputError("robust localiser: needs a GeoMap and a CameraModel")
        cfg = VisionConfig() if config is None else config
        if overrides:
            unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(VisionConfig)})
            if unknown:
                raise InputError(f"robust localiser: unknown setting(s) {', '.join(unknown)}")
            cfg = dataclasses.replace(cfg, **overrides)
        if not 10_000 <= cfg.max_raster_px <= 20_000_000:
            raise InputError(f"robust localiser: max_raster_px {cfg.max_raster_px} out of range")
        if not (0.0 <= cfg.min_valid_overlap <= 1.0 and cfg.map_features_per_cell >= 1
                and cfg.max_reloc_windows >= 1 and cfg.reloc_features >= 1):
            raise InputError("robust localiser: need min_valid_overlap in [0, 1], "
                             "map_features_per_cell, max_reloc_windows, reloc_features >= 1")
        self.geo_map, self.camera, self.config = geo_map, camera, cfg
        self.sensors = SensorConfig() if sensors is None else sensors
        self.spec = DetectorSpec(cfg.detector, n_levels=cfg.orb_levels,
                                 fast_threshold=cfg.fast_threshold, score=cfg.orb_score)
        self.max_raster_px, self.min_valid_overlap = cfg.max_raster_px, cfg.min_valid_overlap
        self.min_keypoints = cfg.min_keypoints or max(3 * cfg.min_inliers, 40)
        self.refine_attitude, self.scale_by_residuals = cfg.refine_attitude, cfg.scale_by_residuals
        self.coarse_features, self.min_sharpness = cfg.coarse_features, cfg.min_sharpness
        self.max_reloc_windows, self.reloc_features = cfg.max_reloc_windows, cfg.reloc_features
        self.seed = int(seed)
        self._map_gsd_m = geo_map.gsd_m
        self._grids: dict[int, MapFeatureGrid] = {}
        self._detector = self.spec.create(cfg.max_features)
        self._clahe = (cv2.createCLAHE(cfg.clahe_clip_limit, (8, 8))
                       if cfg.equalize != "off" else None)
        self.index = index if index is not None else _lookup_index(self)
        self.last: Registration | None = None

    # ------------------------------------------------------------------------------ public API
    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        """Register ``frame`` around ``prior`` (module docstring). Never raises for a bad image;
        raises :class:`InputError` only for a prior with non-finite values or height <= 0."""
        t0 = time.thread_time()
        self.last = None
        _check_prior(prior)
        t_s = float(getattr(frame, "t_s", prior.t_s))
        gray: NDArray[np.uint8] | None = None
        try:
            gray = self._read_frame(frame)
            if prior.relocalise:
                from vision.localize.reloc import relocalise  # noqa: PLC0415 (cycle)

                fix = relocalise(self, gray, prior, t_s)
            else:
                fix = self._register(gray, prior, t_s)
        except _Reject as rej:
            if rej.reason == NoFixReason.TOO_FEW_INLIERS and gray is not None:
                sharp = frame_sharpness(gray)
                if sharp < self.min_sharpness:
                    rej = _Reject(NoFixReason.FEATURELESS, f"blurred frame (sharpness {sharp:.4f} "
                                  f"< {self.min_sharpness}); {rej.detail}", **rej.quality)
            q = FixQuality(time_ms=_lap(t0), matcher=self.name, **rej.quality)
            return NoFix(t_s, rej.reason, rej.detail, q)
        q = fix.quality
        return VisionFix(fix.t_s, fix.north_m, fix.east_m, fix.covariance, fix.yaw_rad,
                         FixQuality(q.inliers, q.matches, q.inlier_ratio, q.reprojection_rms_px,
                                    q.valid_overlap, _lap(t0), self.name, q.attempt),
                         fix.height_agl_m)

    def correspondences(self, frame: CameraFrame, prior: LocalizerPrior) -> Correspondences:
        """Locate ``frame`` (as :meth:`locate`) and return the final inliers' pixel <-> ground
        pairs with the result; no extra cost beyond the registration."""
        result = self.locate(frame, prior)
        reg = self.last
        if not isinstance(result, VisionFix) or reg is None:
            return Correspondences(np.zeros((0, 2)), np.zeros((0, 2)), result)
        return Correspondences(reg.uv_px[reg.inliers].copy(), reg.ground_ne_m[reg.inliers].copy(),
                               result)

    @property
    def extraction_params(self) -> ExtractionParams:
        """The map-grid extraction parameters (the feature index key's part from the config)."""
        s = self.spec
        return ExtractionParams(s.kind, s.n_levels, s.scale_factor, s.fast_threshold,
                                self.config.map_features_per_cell, score=s.score)

    def levels_for(self, height_agl_m: float, roll_rad: float = 0.0,
                   pitch_rad: float = 0.0) -> tuple[int, int]:
        """Grid levels ``(registration, relocalisation)`` a frame at this height and attitude
        uses (yaw does not matter); what ``fbnav map index`` builds by default."""
        cfg, cam = self.config, self.camera
        R = nav_R_body_from_euler(roll_rad, pitch_rad, 0.0)
        poly = footprint_polygon(cam, R, (0.0, 0.0), height_agl_m, cfg.max_slant_range_m,
                                 cfg.min_depression_deg)
        if len(poly) < 3:
            raise InputError(f"robust localiser: no ground in view at {height_agl_m} m")
        up = look_azimuth((R @ cam.body_R_cam)[:, 2], 0.0)
        g = max(median_footprint_m(cam, R, height_agl_m, cfg.max_slant_range_m,
                                   cfg.min_depression_deg),
                math.sqrt(box_area_m2(poly, up) / self.max_raster_px))
        level = self._level_for(g)
        return level, level + 1

    def precompute(self, box: tuple[float, float, float, float] | None = None,
                   gsd_m: float | None = None) -> int:
        """Fill the map feature grid of the level for ``gsd_m`` (default: a nadir view from
        100 m) over ``box`` (north_min, north_max, east_min, east_max; default the whole map)."""
        g = gsd_m if gsd_m is not None else 100.0 / self.camera.fx
        return self._grid(self._level_for(g)).precompute(box)

    # ------------------------------------------------------------------------------ stages
    def _read_frame(self, frame: CameraFrame) -> NDArray[np.uint8]:
        return read_gray(frame, self.camera)

    def _level_for(self, gsd_m: float) -> int:
        return max(0, int(math.ceil(2.0 * math.log2(max(gsd_m, 1e-9) / self._map_gsd_m) - 0.05)))

    def _grid(self, level: int) -> MapFeatureGrid:
        grid = self._grids.get(level)
        if grid is None:
            grid = MapFeatureGrid(self.geo_map, self.spec, self._map_gsd_m * 2.0 ** (level / 2.0),
                                  self.config.map_features_per_cell)
            index = self.index
            if index is not None and self.config.feature_index == "require" \
                    and level not in index.levels and index.params == self.extraction_params:
                build_levels(self.geo_map, index.params, [level], index)
                if index.path is not None:
                    save_quietly(index, index.path)
            if index is not None:
                index.fill(grid)
            self._grids[level] = grid
        return grid

    def _view(self, gray: NDArray[np.uint8], prior: LocalizerPrior, coarsen: int,
              timing: dict[str, float] | None = None, equalize: bool | None = None) -> _View:
        """Footprint, level, rectification, contrast equalisation (``equalize``; default: as a
        first attempt, i.e. only with the config's ``equalize = "clahe"`` — relocalisation's
        view) and detection at the prior pose (stage CPU ms added to ``timing``: footprint,
        rectify, detect; the equalisation counts as detection)."""
        cfg, cam, t = self.config, self.camera, time.thread_time()
        R = nav_R_body_from_euler(prior.roll_rad, prior.pitch_rad, prior.yaw_rad)
        ne, h = (prior.north_m, prior.east_m), prior.height_agl_m
        poly = footprint_outline(cam, R, ne, h, cfg.max_slant_range_m, cfg.min_depression_deg)
        if len(poly) < 3:
            raise _Reject(NoFixReason.ABOVE_HORIZON, "no ground inside the horizon cut in view")
        up = look_azimuth((R @ body_R_cam(cam))[:, 2], prior.yaw_rad)
        g_need = max(median_footprint_m(cam, R, h, cfg.max_slant_range_m, cfg.min_depression_deg),
                     math.sqrt(box_area_m2(poly, up) / self.max_raster_px))
        grid = self._grid(self._level_for(g_need) + coarsen)
        t1 = time.thread_time()
        view = rectify_gray(gray, image_from_ground_homography(cam, R, ne, h), poly, grid.gsd_m,
                            8, up)
        t2 = time.thread_time()
        eq = cfg.equalize == "clahe" if equalize is None else equalize
        gray_eq: NDArray[np.uint8] = (np.asarray(self._clahe.apply(view.gray), dtype=np.uint8)
                                      if eq and self._clahe is not None else view.gray)
        feats = detect(self.spec, self._detector, gray_eq, view.mask)
        if timing is not None:
            t3 = time.thread_time()
            timing["footprint"] = timing.get("footprint", 0.0) + (t1 - t) * 1e3
            timing["rectify"] = timing.get("rectify", 0.0) + (t2 - t1) * 1e3
            timing["detect"] = timing.get("detect", 0.0) + (t3 - t2) * 1e3
        if len(feats) < self.min_keypoints:
            raise _Reject(NoFixReason.FEATURELESS, f"{len(feats)} keypoints in the camera view "
                          f"(need {self.min_keypoints})")
        kp_ne = view.ne_from_pixel(feats.xy_px)
        rho = np.hypot(kp_ne[:, 0] - ne[0], kp_ne[:, 1] - ne[1])
        return _View(R, poly, view, grid, feats, kp_ne, rho)

    def _attempts(self, wide: bool) -> list[_Attempt]:
        """The registration ladder (see :meth:`_register`)."""
        cfg = self.config
        always = cfg.equalize == "clahe"
        out = [_Attempt(0, cfg.ratio_test, always, first=True)]
        if wide:
            return out
        retry_eq = cfg.equalize != "off"
        loose = max(cfg.ratio_test, cfg.retry_ratio_test) if cfg.retry_ratio_test > 0.0 \
            else cfg.ratio_test
        differs = retry_eq != always
        if loose > cfg.ratio_test or differs:
            out.append(_Attempt(0, loose, retry_eq, equalize_differs=differs))
        if cfg.coarser_retry:
            out.append(_Attempt(1, loose, retry_eq, equalize_differs=differs))
        return out

    def _register(self, gray: NDArray[np.uint8], prior: LocalizerPrior, t_s: float,
                  wide: bool = False) -> VisionFix:
        """Register at the prior's view level. A frame that finds too few inliers is retried
        (not in ``wide`` mode): on the same view level with the looser ``retry_ratio_test``
        (appearance change leaves true matches whose nearest map descriptor is barely better
        than the second) and, with ``equalize = "retry"``, contrast-equalised; then with
        ``coarser_retry`` on a view one grid level (sqrt 2) coarser (fine texture lost to
        appearance change often survives at a coarser scale). Retries' stage times are added
        to the first attempt's; a frame that fails them all reports the first attempt's reason
        with every attempt's detail."""
        t = time.thread_time()
        overlap = self._check_coverage(prior, strict=not wide)
        timing = {"footprint": _lap(t)}  # coverage check + footprint (+ the view's, below)
        views: dict[tuple[int, bool], _View] = {}
        first: _Reject | None = None
        details: list[str] = []
        for attempt in self._attempts(wide):
            try:
                return self._register_at(gray, prior, t_s, overlap, attempt, timing, views)
            except _Reject as rej:
                if first is None:
                    if rej.reason != NoFixReason.TOO_FEW_INLIERS:
                        raise
                    first = rej
                    details.append(rej.detail)
                else:
                    details.append(f"{attempt.name}: {rej.detail}")
        assert first is not None
        if len(details) == 1:
            raise first
        raise _Reject(first.reason, "; ".join(details), **first.quality)

    def _register_at(self, gray: NDArray[np.uint8], prior: LocalizerPrior, t_s: float,
                     overlap: float, attempt: _Attempt, timing: dict[str, float],
                     views: dict[tuple[int, bool], _View] | None = None) -> VisionFix:
        """One registration ``attempt``; ``views`` caches the detected views by (coarsen,
        equalize)."""
        cfg = self.config
        key = (attempt.coarsen, attempt.equalize)
        v = None if views is None else views.get(key)
        if v is None:
            try:
                v = self._view(gray, prior, attempt.coarsen, timing, attempt.equalize)
            except _Reject as rej:
                raise _Reject(rej.reason, rej.detail, valid_overlap=overlap) from None
            if views is not None:
                views[key] = v
        m = SearchMargins.of(prior, cfg.search_sigma)
        radius = m.radius(v.rho, prior.height_agl_m) + 3.0 * v.grid.gsd_m
        r = float(radius.max())
        t = time.thread_time()
        map_f = v.grid.features_in_box(float(v.ne[:, 0].min()) - r, float(v.ne[:, 0].max()) + r,
                                       float(v.ne[:, 1].min()) - r, float(v.ne[:, 1].max()) + r)
        timing["map"] = timing.get("map", 0.0) + _lap(t)
        if len(map_f) < self.min_keypoints:
            raise _Reject(NoFixReason.FEATURELESS, f"{len(map_f)} map keypoints in the search "
                          "region", valid_overlap=overlap)
        t, msac0 = time.thread_time(), timing.get("msac", 0.0)
        matches, sim, inl0 = self._match(prior, t_s, v, radius, map_f, m, overlap, timing,
                                         attempt.ratio)
        if not attempt.first and sim.runner_up_support > cfg.retry_max_ambiguity * sim.support:
            raise _Reject(NoFixReason.INCONSISTENT, f"not unique: a registration more than "
                          f"{UNIQUENESS_SEPARATION_M:g} m away has "
                          f"{sim.runner_up_support / sim.support:.2f} of its MSAC support "
                          f"(retries need <= {cfg.retry_max_ambiguity:g})", matches=len(matches),
                          valid_overlap=overlap)
        timing["match"] = timing.get("match", 0.0) + _lap(t) - (timing.get("msac", 0.0) - msac0)
        return self._solve(prior, t_s, v, map_f, matches, sim, inl0, overlap, m, timing,
                           attempt.name)

    def _match(self, prior: LocalizerPrior, t_s: float, v: _View, radius: FloatArray,
               map_f: GroundFeatures, m: SearchMargins, overlap: float,
               timing: dict[str, float], ratio: float | None = None,
               ) -> tuple[Matches, Similarity, NDArray[np.bool_]]:
        """:func:`~vision.localize.matching.match_and_verify` at this view (Lowe ``ratio``,
        default the config's); rejects when no stage verifies."""
        cfg = self.config
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(abs(t_s) * 1e3)]))
        s = StageSettings(cfg.ratio_test if ratio is None else ratio, cfg.ransac_threshold_px,
                          cfg.min_inliers, self.coarse_features, self.spec.norm)
        matches, sim, inl = match_and_verify(
            v.ne, v.feats.scale, v.feats.descriptors, v.feats.response, v.rho, radius, map_f,
            v.grid.gsd_m, prior.height_agl_m, self.camera, m, s, rng, timing, time.thread_time)
        if sim is None:
            n = len(matches)
            what = f"{n} putative matches" if n < cfg.min_inliers else \
                f"too few RANSAC inliers among {n} matches"
            raise _Reject(NoFixReason.TOO_FEW_INLIERS, f"{what} (need {cfg.min_inliers})",
                          matches=n, valid_overlap=overlap)
        return matches, sim, inl

    def _solve(self, prior: LocalizerPrior, t_s: float, v: _View, map_f: GroundFeatures,
               matches: Matches, sim: Similarity, inl: NDArray[np.bool_], overlap: float,
               m: SearchMargins, timing: dict[str, float], attempt: str = "first") -> VisionFix:
        """Pixel-space least squares from the similarity's start, inlier re-selection, covariance."""
        cfg, cam, g, h = self.config, self.camera, v.grid.gsd_m, prior.height_agl_m
        t = time.thread_time()
        n_match, q, tr = len(matches), matches.query, matches.train
        uv = distort_pixels(cam, v.view.image_pixels(v.feats.xy_px[q]))
        ground = map_f.ne_m[tr]
        c0 = sim.apply(np.array([[prior.north_m, prior.east_m]]))[0]
        x0 = np.array([c0[0], c0[1], prior.yaw_rad + sim.angle_rad])
        S = pixel_covariances(cam, x0, prior.roll_rad, prior.pitch_rad, h, ground,
                              v.feats.scale[q], map_f.scale[tr], g, cfg.pixel_sigma_px)
        sig_a = (prior.sigma_roll_rad, prior.sigma_pitch_rad, prior.sigma_height_m)
        refine = self.refine_attitude and min(sig_a) > 1e-6
        k2 = (cfg.ransac_threshold_px / cfg.pixel_sigma_px) ** 2
        sol: PoseSolution | None = None
        for rnd in range(4):
            n_in = int(np.count_nonzero(inl))
            base = dict(inliers=n_in, matches=n_match, inlier_ratio=n_in / n_match,
                        valid_overlap=overlap)
            if n_in < cfg.min_inliers:
                raise _Reject(NoFixReason.TOO_FEW_INLIERS, f"{n_in} inliers after the pixel-space "
                              f"solve (need {cfg.min_inliers})", **base)
            try:
                sol = solve_pose(cam, uv[inl], ground[inl], prior.roll_rad, prior.pitch_rad, h,
                                 x0, S[inl], scale_by_residuals=self.scale_by_residuals,
                                 tol_m=1e-3, attitude_sigmas=sig_a if refine else None)
            except InputError as exc:
                raise _Reject(NoFixReason.DEGENERATE_GEOMETRY, str(exc), **base) from None
            x0 = sol.x
            if rnd == 3:
                break
            # re-select among ALL matches by the pixel residual (robust scale of the inliers)
            nsq = normalized_sq(cam, sol, uv, ground, S)
            new = nsq <= k2 * max(1.0, float(np.median(nsq[inl])) / (2.0 * math.log(2.0)))
            if np.array_equal(new, inl):
                break
            inl = new
        assert sol is not None
        timing["solve"] = timing.get("solve", 0.0) + _lap(t)
        n_in = int(np.count_nonzero(inl))
        quality: dict[str, Any] = dict(inliers=n_in, matches=n_match, inlier_ratio=n_in / n_match,
                                       reprojection_rms_px=sol.rms_px, valid_overlap=overlap)
        scale = 1.0 if attempt == "first" else cfg.retry_covariance_scale
        self.last = Registration(uv, ground, inl, g, len(v.feats), len(map_f), sim, sol, timing,
                                 attempt, scale)
        spread = _min_spread_m(ground[inl])
        if spread < max(4.0 * g, 3.0):
            raise _Reject(NoFixReason.DEGENERATE_GEOMETRY, f"inliers nearly collinear (spread "
                          f"{spread:.1f} m)", **quality)
        if sol.attitude_solved:
            cov = sol.covariance
        else:
            cov = inflate(sol.covariance, attitude_jacobian(cam, uv[inl], ground[inl], sol, S[inl]),
                          sig_a)
        cov = cov * scale
        if attempt != "first" and cfg.retry_prior_gate_sigma > 0.0:
            d = np.array([sol.north_m - prior.north_m, sol.east_m - prior.east_m])
            d2 = float(d @ np.linalg.solve(prior.covariance_ne + cov[:2, :2], d))
            # the 2-DoF chi-square quantile of a k-sigma (two-sided 1-D) probability
            limit = chi2_quantile_2dof(math.erf(cfg.retry_prior_gate_sigma / math.sqrt(2.0)))
            if not d2 <= limit:
                raise _Reject(NoFixReason.INCONSISTENT, f"retry fix off the prior: squared "
                              f"Mahalanobis distance {d2:.1f} > {limit:.1f} (the "
                              f"{cfg.retry_prior_gate_sigma:g}-sigma 2-DoF gate)", **quality)
        off = math.hypot(sol.north_m - prior.north_m, sol.east_m - prior.east_m)
        allowed = m.position_m + 3.0 * math.sqrt(float(cov[0, 0] + cov[1, 1])) + 5.0
        if off > allowed:
            raise _Reject(NoFixReason.INCONSISTENT, f"solution {off:.0f} m from the prior, outside "
                          f"the {allowed:.0f} m search region", **quality)
        return VisionFix(t_s, sol.north_m, sol.east_m, cov, wrap_pi(sol.yaw_rad),
                         FixQuality(**quality, matcher=self.name, attempt=attempt),
                         float(sol.height_agl_m) if cfg.refine_attitude else None)

    def _check_coverage(self, prior: LocalizerPrior, strict: bool) -> float:
        """Valid share of the prior footprint (24×24 image samples inside the horizon cut)."""
        cfg = self.config
        R = nav_R_body_from_euler(prior.roll_rad, prior.pitch_rad, prior.yaw_rad)
        got = valid_overlap(self.geo_map, self.camera, R, (prior.north_m, prior.east_m),
                            prior.height_agl_m, cfg.max_slant_range_m, cfg.min_depression_deg)
        if got is None:
            raise _Reject(NoFixReason.ABOVE_HORIZON, "no ground inside the horizon cut in view")
        overlap, codes = got
        if strict and overlap < self.min_valid_overlap:
            invalid = codes[codes != Coverage.VALID]
            off = np.count_nonzero(invalid == Coverage.OFF_MAP) >= 0.5 * len(invalid)
            raise _Reject(NoFixReason.OFF_MAP if off else NoFixReason.MAP_GAP,
                          f"only {overlap:.0%} of the footprint is on valid map imagery",
                          valid_overlap=overlap)
        return overlap

# ----------------------------------------------------------------------------------------- helpers


def _lookup_index(loc: RobustLocalizer) -> FeatureIndex | None:
    """The cached feature index the config asks for (``feature_index``: auto / require / off)."""
    cfg = loc.config
    cache = cfg.feature_cache_dir or None
    if cfg.feature_index == "off":
        return None
    if cfg.feature_index == "auto":
        if not may_have_index(loc.geo_map, cache):  # no file named after the map: skip hashing
            return None
        return open_index(loc.geo_map, loc.extraction_params, cache)
    return open_index(loc.geo_map, loc.extraction_params, cache, build=True)


def _lap(t: float) -> float:
    return (time.thread_time() - t) * 1e3


def _check_prior(prior: LocalizerPrior) -> None:
    vals = (prior.north_m, prior.east_m, prior.roll_rad, prior.pitch_rad, prior.yaw_rad,
            prior.height_agl_m)
    if not all(math.isfinite(v) for v in vals):
        raise InputError("robust localiser: prior position/attitude/height must be finite")
    if prior.height_agl_m <= 0.0:
        raise InputError(f"robust localiser: prior height {prior.height_agl_m} m must be positive")


def _min_spread_m(ne: FloatArray) -> float:
    """Standard deviation of points along their least spread direction (m)."""
    if len(ne) < 3:
        return 0.0
    d = ne - ne.mean(axis=0)
    a, c = float(d[:, 0] @ d[:, 0]), float(d[:, 1] @ d[:, 1])
    b = float(d[:, 0] @ d[:, 1])
    k = 1.0 / (len(ne) - 1)  # the smaller eigenvalue of the sample covariance, closed form
    smallest = 0.5 * (a + c) * k - math.hypot(0.5 * (a - c) * k, b * k)
    return math.sqrt(max(smallest, 0.0))
