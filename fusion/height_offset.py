"""The visual odometry's height correction: the baro height's offset from the vision fixes' solved
heights (pure computation; docs/fusion.md, *Visual odometry*).

The odometry's displacement scales with the camera height above the ground, and a baro error is
constant (the simulator's: 3 m at 40 m, a 7.5 % scale error). The robust matcher solves the height
with each fix (``VisionFix.height_agl_m``); :class:`HeightOffset` keeps the last
:data:`WINDOW` offsets ``baro − solved`` of fused fixes and corrects the baro height by their mean.
"""

from __future__ import annotations

import math
from collections import deque

WINDOW = 50
"""Fused vision fixes whose offsets make the correction (their mean)."""
FIXES_PER_SAMPLE = 5.0
"""Consecutive fixes counted as one independent height sample (their errors are correlated)."""
FLOOR_M = 0.3
"""The corrected height's 1-sigma never goes below this (flat-ground model error)."""


class HeightOffset:
    """Mean baro-minus-solved height offset of the last :data:`WINDOW` fused fixes (metres)."""

    def __init__(self) -> None:
        self._offsets: deque[float] = deque(maxlen=WINDOW)
        self._summary: tuple[float, float] | None = None  # (mean, 1-sigma), until the next add

    def add(self, baro_height_m: float, solved_height_m: float) -> None:
        """One fused fix: the baro height above ground at its time and the height it solved."""
        self._offsets.append(baro_height_m - solved_height_m)
        self._summary = None

    def corrected(self, baro_height_m: float, sigma_without_m: float) -> tuple[float, float]:
        """``(height, 1-sigma)``: the baro height minus the mean offset, its sigma from the offsets'
        scatter (fixes counted in :data:`FIXES_PER_SAMPLE` as independent) floored at
        :data:`FLOOR_M` and capped at ``sigma_without_m`` — or the baro height ±
        ``sigma_without_m`` before any fix."""
        offsets = self._offsets
        if not offsets:
            return baro_height_m, sigma_without_m
        if self._summary is None:
            mean = sum(offsets) / len(offsets)
            var = sum((o - mean) ** 2 for o in offsets) / max(len(offsets) - 1, 1)
            n_eff = max(len(offsets) / FIXES_PER_SAMPLE, 1.0)
            self._summary = mean, math.sqrt(var / n_eff + FLOOR_M**2)
        mean, sigma = self._summary
        return baro_height_m - mean, min(sigma, sigma_without_m)
