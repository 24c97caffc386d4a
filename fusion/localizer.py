"""The ``Localizer`` protocol: one camera frame plus a search prior -> a vision fix or a reasoned no-fix.

The prior exists **only to choose the search region and render the reference view**; a conforming
localiser must not pull its solution towards the prior (the filter would fuse its own prediction
back and become overconfident).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from fusion.types import (
    AttitudeSample,
    CameraFrame,
    FloatArray,
    FrameMotion,
    NoFix,
    VisionFix,
    frozen_covariance,
)


@dataclass(frozen=True, slots=True, eq=False)
class LocalizerPrior:
    """Where to look, and the aircraft state the localiser may take as given.

    ``north_m, east_m`` and the 2×2 ``covariance_ne`` (m²) are the predicted camera position in the
    map's NED frame. Attitude is the AHRS attitude at the frame's capture time, with the yaw already
    corrected by the filter's heading-bias estimate (radians, aerospace ZYX). ``height_agl_m`` is the
    camera height above the map's reference ground elevation (the flat ground; with a DEM, heights
    are still measured from that reference, see docs/terrain.md). The ``sigma_*`` fields are the
    1-sigma uncertainties of those inputs, which an honest localiser propagates into its fix
    covariance. ``relocalise`` asks for a much wider search (the prior is lost).
    """

    t_s: float
    north_m: float
    east_m: float
    covariance_ne: FloatArray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    height_agl_m: float
    sigma_roll_rad: float = float(np.deg2rad(0.5))
    sigma_pitch_rad: float = float(np.deg2rad(0.5))
    sigma_yaw_rad: float = float(np.deg2rad(2.0))
    sigma_height_m: float = 1.0
    relocalise: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(
            self,
            "covariance_ne",
            frozen_covariance("localizer prior", "covariance_ne", self.covariance_ne, (2, 2)),
        )


@runtime_checkable
class Localizer(Protocol):
    """Anything that turns a frame and a prior into a :class:`VisionFix` or a :class:`NoFix`.

    Implementations must never raise for a bad image (return ``NoFix(UNREADABLE_FRAME)``), and the
    returned fix's ``t_s`` is the frame's capture time.
    """

    name: str

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        """Register ``frame`` against the map around ``prior``."""
        ...


@runtime_checkable
class Odometer(Protocol):
    """Anything that turns consecutive frames into the camera's displacement between them.

    Stateful: each call pairs ``frame`` with the previous one it was given and returns a
    :class:`~fusion.types.FrameMotion` from it, or ``None`` (first frame, frames too far apart,
    too little texture; ``last_failure`` says which). Never raises for a bad image. ``attitude``
    is the AHRS attitude at the frame's capture time (uncorrected), ``height_agl_m`` the camera
    height above the ground (m). Reference implementation: :class:`vision.odometry.FrameOdometer`.
    """

    name: str
    last_failure: str

    def measure(self, frame: CameraFrame, attitude: AttitudeSample,
                height_agl_m: float) -> FrameMotion | None:
        """The displacement since the previous frame (``None`` when there is none)."""
        ...

    def remember(self, frame: CameraFrame, attitude: AttitudeSample, height_agl_m: float) -> None:
        """Keep ``frame`` as the previous one without measuring (cheap; the next call pairs
        with it)."""
        ...

    def reset(self) -> None:
        """Forget the previous frame."""
        ...
