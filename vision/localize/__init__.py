"""Vision localisers: one camera frame plus a prior -> a fix with its covariance, or a reasoned no-fix.

* :class:`~vision.localize.robust.RobustLocalizer` (``--matcher robust``, the default): rectified
  ORB/SIFT matching against a cached map feature grid, similarity MSAC, ray–ground least squares
  (:mod:`vision.localize.solve`) with an honest 3×3 covariance over (north, east, yaw).
* :mod:`vision.localize.paper` (``--matcher paper``): the paper's edge matcher (separate module).

Import the concrete modules directly; this package module stays import-light.
"""

from vision.localize.features import frame_sharpness
from vision.localize.robust import Correspondences, Registration, RobustLocalizer, result_as_dict
from vision.localize.solve import PoseSolution, attitude_jacobian, inflate, solve_pose

__all__ = [
    "Correspondences",
    "PoseSolution",
    "Registration",
    "RobustLocalizer",
    "attitude_jacobian",
    "frame_sharpness",
    "inflate",
    "result_as_dict",
    "solve_pose",
]
