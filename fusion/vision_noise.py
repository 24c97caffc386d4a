"""How both navigators weigh vision: the measurement models of fixes and visual-odometry
displacements, with the noise and gates the filter gives them (pure computation; docs/fusion.md).

The EKF :class:`fusion.navigator.Navigator` and the smoother
:class:`fusion.smoother.FixedLagSmootherNavigator` treat vision the same way, so the treatment
lives here once:

- a fix's AHRS-yaw variance is inflated by ``coth(Δt / 2τ)`` (τ = ``filter.input_correlation_s``,
  Δt to the previous fix with yaw), its covariance by ``coth(Δt / 2τ_v)`` (τ_v =
  ``filter.vision_fix_correlation_s``, Δt to the previous fix; 0 = fixes independent) and by the
  adaptive fix-noise scale (:class:`fusion.adaptive.FixNoiseScale`, ``filter.adaptive_fix_noise``);
  a retry fix (``FixQuality.attempt`` not the first) is gated at ``filter.retry_gate_sigma``;
- a displacement's input-noise term is inflated by ``coth(Δt / 2τ)`` (Δt to the previous
  displacement) and it is gated at ``filter.odometry_gate_sigma``.

Each interval is measured from the previous measurement of the same kind, whether it was fused
or rejected. Times in seconds (boot clock), frames and units of ``docs/conventions.md``.
"""

from __future__ import annotations

import math
from dataclasses import replace

from fusion.adaptive import FixNoiseScale
from fusion.config import FbnavConfig
from fusion.ekf import ProcessInputs
from fusion.models import (
    DisplacementMeasurement,
    PoseMeasurement,
    PositionMeasurement,
    correlated_inflation,
    displacement_measurement,
    input_velocity_covariance,
    vision_fix_measurement,
)
from fusion.types import FrameMotion, UpdateDiagnostics, VisionFix


class VisionNoise:
    """The vision measurement models one navigator builds, with the state their noise needs (the
    previous measurement times and the adaptive scale). One instance per navigator."""

    def __init__(self, config: FbnavConfig) -> None:
        self.config = config
        f = config.filter
        self._tau_s = f.input_correlation_s
        self._last_yaw_s = -math.inf
        self._last_fix_s = -math.inf
        self._last_odometry_s = -math.inf
        self._scale = FixNoiseScale(f.adaptive_fix_window, f.adaptive_fix_max_scale,
                                    min(10, f.adaptive_fix_window), f.adaptive_fix_min_scale) \
            if f.adaptive_fix_noise else None

    def fix(self, fix: VisionFix, ahrs_yaw_rad: float, t_s: float
            ) -> tuple[PositionMeasurement | PoseMeasurement, float]:
        """The measurement of ``fix`` fused at ``t_s`` (its capture time) with the AHRS yaw there,
        and the factor its own covariance was multiplied by (the correlated-fix inflation times
        the adaptive scale; give it back to :meth:`fused` with the update's record, so that the
        adaptive scale compares the innovations with the fix's own covariance). The model's
        ``t_s`` is ``fix.t_s``; set it to ``t_s`` if they differ."""
        f, sensors = self.config.filter, self.config.sensors
        yaw_var = 0.0
        if fix.yaw_rad is not None:
            inflation = correlated_inflation(t_s - self._last_yaw_s, self._tau_s)
            yaw_var = inflation * math.radians(sensors.yaw_sigma_deg) ** 2
            self._last_yaw_s = t_s
        fix_inflation = 1.0
        if (tau_fix := f.vision_fix_correlation_s) > 0.0:
            fix_inflation = correlated_inflation(t_s - self._last_fix_s, tau_fix)
            self._last_fix_s = t_s
        scale = 1.0 if self._scale is None else self._scale.scale
        model = vision_fix_measurement(fix, ahrs_yaw_rad, yaw_var, fix_inflation * scale)
        if f.retry_gate_sigma > 0.0 and fix.quality.attempt not in ("", "first"):
            model = replace(model, gate_sigma=min(f.retry_gate_sigma, f.gate_sigma))
        return model, fix_inflation * scale

    def fused(self, record: UpdateDiagnostics, scale: float) -> None:
        """The update record of a fix :meth:`fix` built with the factor ``scale`` it returned
        (feeds the adaptive scale)."""
        if self._scale is not None:
            self._scale.add(record, scale)

    def displacement(self, motion: FrameMotion, air: tuple[float, float, int],
                     held_u: ProcessInputs, height_m: float, height_sigma_m: float
                     ) -> DisplacementMeasurement:
        """The measurement of ``motion``: ``air`` the filter's air displacement over its interval
        (north, east m along the AHRS yaw; attitude samples spanned), ``held_u`` the inputs held
        at its end, the height (and 1-sigma) it was scaled with (m)."""
        f, sensors = self.config.filter, self.config.sensors
        inflation = correlated_inflation(motion.t_s - self._last_odometry_s, self._tau_s)
        self._last_odometry_s = motion.t_s
        input_cov = inflation * input_velocity_covariance(held_u, sensors)
        gate = min(f.odometry_gate_sigma, f.gate_sigma) if f.odometry_gate_sigma > 0.0 else 0.0
        return displacement_measurement(motion, air, input_cov,
                                        math.radians(sensors.yaw_sigma_deg), height_m,
                                        height_sigma_m, gate)
