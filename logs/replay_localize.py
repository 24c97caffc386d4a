"""The localiser side of a replay: the localiser a config names, a wrapper that records each call
(prior, result, time), and the open-loop search prior built from the log's own GPS.

Used by :mod:`logs.replay` (see its docstring for the open-loop rule).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from fusion.config import FbnavConfig
from fusion.errors import InputError
from fusion.geodesy import LocalTangentPlane
from fusion.localizer import Localizer, LocalizerPrior
from fusion.models import gps_horizontal_sigma_m
from fusion.rotations import wrap_pi
from fusion.types import AirDataSample, AttitudeSample, CameraFrame, GpsSample, NoFix, NoFixReason, VisionFix
from vision.camera import CameraModel
from vision.maps import GeoMap

MIN_HEIGHT_AGL_M = 2.0
"""Below this camera height the localiser is not called (no fix: degenerate geometry)."""
NO_GPS_PRIOR = "no_gps_prior"


class RecordingLocalizer:
    """Wraps a localiser: remembers the last prior/result, refuses priors too low to localise."""

    def __init__(self, inner: Localizer) -> None:
        self.inner = inner
        self.name = inner.name
        self.last: tuple[LocalizerPrior, VisionFix | NoFix] | None = None
        self.time_s = 0.0

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        started = time.process_time()
        try:
            return self._locate(frame, prior)
        finally:
            self.time_s += time.process_time() - started

    def _locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        if not prior.height_agl_m >= MIN_HEIGHT_AGL_M:
            result: VisionFix | NoFix = NoFix(
                frame.t_s, NoFixReason.DEGENERATE_GEOMETRY,
                f"camera {prior.height_agl_m:.1f} m above the ground: too low to localise")
        else:
            result = self.inner.locate(frame, prior)
        self.last = (prior, result)
        return result


def make_localizer(config: FbnavConfig, geo_map: GeoMap, camera: CameraModel) -> Localizer:
    """The localiser ``config.vision.matcher`` names (seeded with ``config.seed``).

    ``vision.dem`` (a terrain spec, :func:`vision.terrain.load_terrain`) wraps the robust
    localiser in a :class:`~vision.localize.terrain_localizer.TerrainLocalizer`; without a DEM,
    ``vision.slope_check`` wraps it in a :class:`~vision.localize.terrain_localizer.SlopeMonitor`
    (docs/terrain.md). Both need the robust matcher (one-line :class:`InputError` otherwise).
    ``vision.consistency`` (default on) wraps the result (flat-ground or terrain) in a
    :class:`~vision.localize.consistency.ConsistentLocalizer` (correlated-feature covariance).
    """
    v = config.vision
    if v.matcher == "paper":
        if v.dem or v.slope_check:
            raise InputError("vision.dem and vision.slope_check need vision.matcher = robust "
                             "(the paper matcher has no terrain support)")
        from vision.localize.paper import PaperLocalizer

        return PaperLocalizer(geo_map, camera, v)
    from vision.localize.robust import RobustLocalizer

    robust = RobustLocalizer(geo_map, camera, v, config.sensors, seed=config.seed)
    inner: Localizer = robust
    source: object = robust  # what keeps the registration the covariance correction reads
    terrain = None
    if v.dem:
        from vision.terrain import load_terrain

        terrain = load_terrain(v.dem, geo_map)
    if terrain is not None and not terrain.is_flat:
        from vision.localize.terrain_localizer import TerrainLocalizer

        inner = source = TerrainLocalizer(robust, terrain, camera)
    elif v.slope_check:
        from vision.localize.terrain_localizer import SlopeMonitor

        inner = SlopeMonitor(robust)
    if v.consistency:
        from vision.localize.consistency import DEFAULT_MODEL, ConsistentLocalizer

        model = DEFAULT_MODEL if v.residual_scale else replace(DEFAULT_MODEL, rms_reference_px=0.0)
        inner = ConsistentLocalizer(inner, model, source=source)
    return inner


# --------------------------------------------------------------------------------------------------
# Open-loop prior from the log's own GPS
# --------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class LogPrior:
    """Recent valid GPS (NED), attitude and air data, to build open-loop priors."""

    ltp: LocalTangentPlane
    config: FbnavConfig
    ground_m: float
    gps: deque[tuple[float, float, float, float, float | None, float | None]] = field(
        default_factory=lambda: deque(maxlen=64))
    att: deque[AttitudeSample] = field(default_factory=lambda: deque(maxlen=256))
    air: deque[AirDataSample] = field(default_factory=lambda: deque(maxlen=256))

    def add_gps(self, g: GpsSample) -> None:
        sigma = gps_horizontal_sigma_m(g, self.config.gps)
        if g.fix_type < self.config.gps.min_fix_type or not g.has_3d_fix:
            return
        if sigma > self.config.gps.max_h_acc_m:
            return
        n, e, _ = self.ltp.ned_from_geodetic(g.lat_deg, g.lon_deg)
        self.gps.append((g.t_s, float(n), float(e), sigma, g.vel_n_mps, g.vel_e_mps))

    def position(self, t: float) -> tuple[float, float, float] | None:
        stale = self.config.gps.stale_after_s
        before = [g for g in self.gps if g[0] <= t]
        after = [g for g in self.gps if g[0] >= t]
        if before and after and after[0][0] - before[-1][0] <= 2.0 * stale:
            a, b = before[-1], after[0]
            w = 0.0 if b[0] == a[0] else (t - a[0]) / (b[0] - a[0])
            return a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]), max(a[3], b[3])
        if before and t - before[-1][0] <= stale:
            a = before[-1]
            dt = t - a[0]
            return a[1] + (a[4] or 0.0) * dt, a[2] + (a[5] or 0.0) * dt, a[3]
        return None

    def prior(self, t: float) -> LocalizerPrior | None:
        pos = self.position(t)
        before = [a for a in self.att if a.t_s <= t]
        after = [a for a in self.att if a.t_s >= t]
        airs = [a for a in self.air if a.t_s <= t] or list(self.air)[:1]
        if pos is None or not (before or after) or not airs:
            return None
        a = before[-1] if before else after[0]
        b = after[0] if after else a
        w = 0.0 if b.t_s == a.t_s else (t - a.t_s) / (b.t_s - a.t_s)
        s = self.config.sensors
        return LocalizerPrior(
            t_s=t, north_m=pos[0], east_m=pos[1], covariance_ne=np.eye(2) * pos[2] ** 2,
            roll_rad=a.roll_rad + w * (b.roll_rad - a.roll_rad),
            pitch_rad=a.pitch_rad + w * (b.pitch_rad - a.pitch_rad),
            yaw_rad=wrap_pi(a.yaw_rad + w * wrap_pi(b.yaw_rad - a.yaw_rad)),
            height_agl_m=airs[-1].alt_amsl_m - self.ground_m,
            sigma_roll_rad=math.radians(s.attitude_sigma_deg),
            sigma_pitch_rad=math.radians(s.attitude_sigma_deg),
            sigma_yaw_rad=math.radians(s.yaw_sigma_deg), sigma_height_m=s.height_sigma_m)
