"""Online scale of the vision fixes' covariance from their innovations (covariance matching).

A localiser's covariance can be too small where the imagery is harder than the scenes its noise
model was fitted on (docs/results.md: at appearance ``hard`` the fixes' own 95 % coverage is
0.73-0.81). The filter can see this in its innovations: for a consistent measurement the
innovation ``nu = z - h(x)`` of a fused fix has ``E[nu nu^T] = H P H^T + R``. With the fix's own
covariance ``R0`` scaled by an unknown ``k`` (``R = k R0``), the covariance-matching estimate
(Mehra 1972; Myers & Tapley 1976) over the last ``window`` fused fixes is

    k_hat = sum_i sum_a (nu_ia^2 - (S_ia - R_ia)) / sum_i sum_a R0_ia

over the north and east axes ``a`` (``S_ia`` the innovation variance and ``R_ia`` the variance
used, both from the update's diagnostics record, so ``S - R = H P H^T``; ``R0 = R / f_used``,
``f_used`` everything the fix's own covariance was multiplied by: the correlated-fix inflation
times the scale then in force, :class:`fusion.vision_noise.VisionNoise`). The comparison is
with the fix's **own** covariance because single innovations cannot see the correlation between
fixes that the inflation ``coth(dt / 2 tau_v)`` stands for; until session 8 ``R0`` kept that
inflation, so at 5 Hz (x4.1) the scale only acted on fixes more than 4 times overconfident.
The navigator multiplies each new fix's covariance by ``clip(k_hat, min_scale, max_scale)``:
by default (``min_scale = 1``) it only ever inflates (a localiser's covariance is a floor, never
shrunk by the filter) and stays at 1 until ``min_fixes`` fixes are in the window. A
``min_scale`` below 1 (``filter.adaptive_fix_min_scale``) lets it shrink fixes whose
innovations look conservative; measured in session 8 and not adopted (docs/fusion.md: in the
closed loop the innovations of correlated fixes are small, so it shrinks them where they are
overconfident). Pure computation, deterministic.
"""

from __future__ import annotations

import math
from collections import deque

from fusion.errors import InputError
from fusion.types import UpdateDiagnostics


class FixNoiseScale:
    """Running covariance-matching scale of one source's fix covariance (module docstring)."""

    def __init__(self, window: int = 50, max_scale: float = 10.0, min_fixes: int = 10,
                 min_scale: float = 1.0) -> None:
        if not (isinstance(window, int) and window >= 2):
            raise InputError(f"adaptive fix noise: window {window!r} must be an integer >= 2")
        if not (math.isfinite(max_scale) and max_scale >= 1.0):
            raise InputError(f"adaptive fix noise: max scale {max_scale} must be >= 1")
        if not (isinstance(min_fixes, int) and 1 <= min_fixes <= window):
            raise InputError(f"adaptive fix noise: min_fixes {min_fixes!r} must be in 1..{window}")
        if not (math.isfinite(min_scale) and 0.0 < min_scale <= 1.0):
            raise InputError(f"adaptive fix noise: min scale {min_scale} must be in (0, 1]")
        self.window, self.max_scale, self.min_fixes = window, float(max_scale), min_fixes
        self.min_scale = float(min_scale)
        self._terms: deque[tuple[float, float]] = deque(maxlen=window)
        self._num = 0.0
        self._den = 0.0

    @property
    def scale(self) -> float:
        """The factor (in ``[min_scale, max_scale]``) for the next fix's covariance."""
        if len(self._terms) < self.min_fixes or self._den <= 0.0:
            return 1.0
        return min(max(self._num / self._den, self.min_scale), self.max_scale)

    def add(self, diag: UpdateDiagnostics, scale_used: float) -> None:
        """Account a *fused* update whose fix covariance was multiplied by ``scale_used`` (> 0);
        rejected or non-finite records are ignored."""
        if not diag.fused or not (math.isfinite(scale_used) and scale_used > 0.0):
            return
        nu, s, r = diag.innovation[:2], diag.innovation_variance[:2], diag.observation_variance[:2]
        if len(nu) < 2 or len(s) < 2 or len(r) < 2:
            return
        num = sum(n * n - (sv - rv) for n, sv, rv in zip(nu, s, r, strict=True))
        den = sum(rv / scale_used for rv in r)
        if not (math.isfinite(num) and math.isfinite(den) and den > 0.0):
            return
        if len(self._terms) == self.window:
            old_num, old_den = self._terms[0]
            self._num -= old_num
            self._den -= old_den
        self._terms.append((num, den))
        self._num += num
        self._den += den
        if len(self._terms) % self.window == 0:  # refresh the sums: no drift from subtraction
            self._num = math.fsum(t[0] for t in self._terms)
            self._den = math.fsum(t[1] for t in self._terms)
