"""The calibrated camera TOML (with the clock offset as a comment) and a human-readable summary.

The camera TOML is :meth:`vision.camera.CameraModel.to_toml` of the corrected camera, preceded by
comment lines; one of them is machine-readable::

    # video_offset_s = 0.2914

(camera clock minus autopilot clock, seconds — what ``fbnav replay --video-offset`` takes).
:func:`read_video_offset` reads it back. The camera parser ignores comments, so the file is an
ordinary camera TOML for ``--camera``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from fusion.errors import InputError
from vision.calibration.estimate import CalibrationResult

_OFFSET_RE = re.compile(r"^#\s*video_offset_s\s*=\s*([-+0-9.eE]+)\s*$", re.MULTILINE)


def calibrated_camera_toml(result: CalibrationResult, source: str = "") -> str:
    """The corrected camera as TOML text with the estimates and the offset in comments."""
    lines = ["# fbnav calibrate" + (f" ({source})" if source else "")
             + f": {result.frames_used} frames, {result.points_used} points",
             f"# video_offset_s = {result.video_offset_s:.4f}",
             "#   (camera clock minus autopilot clock, s: pass to replay as --video-offset)"]
    for e in result.estimates:
        lines.append(f"#   {e.name} = {e.value:+.4f} +- {e.sigma:.4f} {e.unit}".rstrip()
                     + ("" if e.observable else "  (NOT observable: not applied)"))
    lines.append(f"#   residual RMS before {result.rms_before_px:.2f} px, after "
                 f"{result.rms_after_px:.2f} px, fit {result.rms_fit_px:.2f} px")
    return "\n".join(lines) + "\n" + result.camera.to_toml()


def read_video_offset(path: str | Path) -> float | None:
    """The ``# video_offset_s = X`` comment of a calibrated camera TOML (None if absent)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{p}: cannot read camera file ({exc.strerror})") from None
    m = _OFFSET_RE.search(text)
    return float(m.group(1)) if m else None


def summary(result: CalibrationResult) -> str:
    """Multi-line text report: each estimate ± 1 sigma, residuals, frames, correlations."""
    out = [f"calibration: {result.frames_used} frames used, {result.frames_rejected} rejected, "
           f"{result.points_used} points (pixel sigma {result.pixel_sigma_px:.2f} px, variance "
           f"factor {result.variance_factor:.2f})"]
    for e in result.estimates:
        flag = "" if e.observable else "   NOT OBSERVABLE"
        out.append(f"  {e.name:<22} {e.value:+10.4f} ± {e.sigma:.4f} {e.unit}{flag}")
    c = result.camera
    out.append(f"  corrected mount: tilt_down_deg {c.tilt_down_deg:.3f}, mount_roll_deg "
               f"{c.mount_roll_deg:.3f}, mount_yaw_deg {c.mount_yaw_deg:.3f}, fx {c.fx:.2f}")
    out.append(f"  replay with: --video-offset {result.video_offset_s:.4f}")
    out.append(f"  residual RMS: before {result.rms_before_px:.2f} px (nominal camera, no offset), "
               f"after {result.rms_after_px:.2f} px (calibrated, GPS/AHRS pose), fit "
               f"{result.rms_fit_px:.2f} px (with per-frame pose corrections)")
    names = [e.name for e in result.estimates]
    pairs = [(abs(result.correlation[i, j]), names[i], names[j], result.correlation[i, j])
             for i in range(len(names)) for j in range(i + 1, len(names))]
    strong = [f"{a} / {b} {r:+.2f}" for m, a, b, r in sorted(pairs, reverse=True) if m >= 0.5]
    out.append("  correlations |r| >= 0.5: " + (", ".join(strong) if strong else "none"))
    for k, why in list(result.rejected.items())[:10]:
        out.append(f"  rejected frame {k}: {why}")
    if len(result.rejected) > 10:
        out.append(f"  ... and {len(result.rejected) - 10} more rejected frames")
    out += [f"  warning: {w}" for w in result.warnings]
    return "\n".join(out)


def max_abs_correlation(result: CalibrationResult) -> float:
    """Largest off-diagonal |correlation| among the estimates (0 for a single unknown)."""
    c = np.abs(result.correlation - np.diag(np.diag(result.correlation)))
    return float(c.max()) if c.size else 0.0
