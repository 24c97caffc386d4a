"""Camera mount and video clock calibration against the map while GPS is healthy (issue 7).

Modules: :mod:`~vision.calibration.track` (the autopilot's pose history), :mod:`~vision.calibration.
correspondences` (frame <-> rendered reference matching), :mod:`~vision.calibration.model` (the
measurement model), :mod:`~vision.calibration.initial` (PnP start, offset grid search),
:mod:`~vision.calibration.solver` (robust block Levenberg-Marquardt), :mod:`~vision.calibration.
estimate` (:func:`calibrate`, the result and its uncertainty), :mod:`~vision.calibration.online`
(incremental calibration for ``fbnav link``), :mod:`~vision.calibration.output` (camera TOML,
summary). User guide: ``docs/calibration.md``.
"""

from vision.calibration.correspondences import (
    CorrespondenceExtractor,
    FrameCorrespondences,
    MatchSettings,
)
from vision.calibration.estimate import CalibrationConfig, CalibrationResult, Estimate, calibrate
from vision.calibration.online import OnlineCalibrator, ReadyCriterion
from vision.calibration.track import NavTrack, NavTrackBuilder

__all__ = ["CalibrationConfig", "CalibrationResult", "CorrespondenceExtractor", "Estimate",
           "FrameCorrespondences", "MatchSettings", "NavTrack", "NavTrackBuilder",
           "OnlineCalibrator", "ReadyCriterion", "calibrate"]
